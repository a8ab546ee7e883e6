"""RIME (Cheng et al., ICML 2024, CJReinforce/RIME_ICML2024): PEBBLE with a denoising discriminator, for teachers
who make mistakes.

    python pebble_rime.py --env walker_walk --seed 1 --teacher-eps-mistake 0.3

At every reward epoch each labelled pair's loss is the cross-entropy of its label under the ensemble's mean
preference. A pair is trusted if its loss is below -ln(x) + alpha x + min(beta_t var, 3), where x and var are the
running maximum and variance of the trusted pairs' losses and beta_t falls linearly from beta_init to beta_min
over k epochs; its label is flipped for the epoch if its loss is above -ln(flip_tau). The ensemble trains on the
trusted and the flipped pairs. During pre-training the ensemble is warm-started on the normalised state-entropy
reward, and after it the reward's learning rate warms up linearly from 0. Queries after the first session are
BPref's disagreement sampling, as RIME's scripts run it (docs/rivals.md: sources, defaults and deviations).
"""

import math
import time
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import common  # noqa: F401  (sets MKL_CBWR before torch is imported)
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

from common import speed
from common.checkpoint import Stateful
from common.config import FeedbackArgs, from_preset, pretrain_end, resolve
from common.env import EVAL_SEED_OFFSET, Env, evaluate, make_env
from common.feedback import Queries, ask, label_capacity
from common.harness import Progress, Run
from common.logger import UpdateMetrics
from common.metrics import reward_correlation
from common.seeding import seed_everything
from common.speed import adam, fp32, to_device
from common.teacher import EQUAL, Teacher

# Numbers BPref hard-codes (docs/algorithm.md), named once
QUERY_POOL_EPISODES = 100  # reward_model.py max_size: queries come from the last 100 complete episodes (a FIFO)
REWARD_MINIBATCH = 128  # reward_model.py train_batch_size, whatever reward_batch is
REWARD_STOP_ACCURACY = 0.97  # train_PEBBLE.py learn_reward: reward training stops once the mean accuracy exceeds it
DROPOUT = 0.2  # the dissertation's listing (figure 17): the dropout net's rate
# Rows per pass (memory bounds, not maths; BPref's are 200 and 500; docs/speed.md measured these on the CPU)
RELABEL_CHUNK, KNN_CHUNK, SEGMENT_CHUNK_ROWS = 4096, 32768, 10_000


@dataclass
class Args(FeedbackArgs):
    """PEBBLE's flags; the run's own (env, seed, run directory, device, teacher) are FeedbackArgs' (docs/flags.md)."""

    num_seed_steps: int = 1000
    """steps of uniformly random actions at the start"""
    num_unsup_steps: Annotated[Optional[int], from_preset("num_unsup_steps")] = None
    """steps of state-entropy pre-training after the seed steps"""
    num_train_steps: Annotated[Optional[int], from_preset("num_train_steps")] = None
    """total environment steps"""
    num_interact: Annotated[Optional[int], from_preset("num_interact")] = None
    """environment steps between feedback sessions after the first"""
    max_feedback: Annotated[Optional[int], from_preset("max_feedback")] = None
    """query budget: total number of queries asked, skipped ones included"""
    reward_batch: Annotated[Optional[int], from_preset("reward_batch", "max_feedback // 10")] = None
    """queries per feedback session; BPref's scripts scale it with the budget (max_feedback //
    10, ten sessions): --reward-batch 50 for 500 labels"""
    reward_update: Annotated[Optional[int], from_preset("reward_update")] = None
    """maximum reward-training epochs per session, early stop at 97% training accuracy"""
    reward_lr: float = 3e-4
    """Adam learning rate of the reward ensemble"""
    segment: int = 50
    """steps per query segment"""
    large_batch: int = 10
    """candidate pool multiplier: selectors that rank candidates draw large_batch * reward_batch pairs"""
    ensemble_size: int = 3
    """members of the reward ensemble"""
    activation: Literal["tanh", "sig", "relu"] = "tanh"
    """output activation of every reward-ensemble member"""
    actor_lr: Annotated[Optional[float], from_preset("actor_lr")] = None
    """actor Adam learning rate"""
    critic_lr: Annotated[Optional[float], from_preset("critic_lr")] = None
    """critic Adam learning rate"""
    alpha_lr: float = 1e-4
    """temperature Adam learning rate"""
    batch_size: Annotated[Optional[int], from_preset("batch_size")] = None
    """SAC minibatch size"""
    hidden_dim: Annotated[Optional[int], from_preset("hidden_dim")] = None
    """hidden units of the actor and critic MLPs"""
    hidden_depth: Annotated[Optional[int], from_preset("hidden_depth")] = None
    """hidden layers of the actor and critic MLPs"""
    init_temperature: float = 0.1
    """initial SAC temperature alpha"""
    critic_tau: float = 0.005
    """soft target-update rate"""
    critic_target_update_frequency: int = 2
    """environment steps between target-critic updates"""
    discount: float = 0.99
    """discount factor"""
    top_k: int = 5
    """k of the k-nearest-neighbour state-entropy reward"""
    reset_update: int = 100
    """SAC updates right after the critic reset at the first feedback session"""
    eval_frequency: int = 10000
    """environment steps between evaluations (at episode boundaries); a last one runs at the end"""
    num_eval_episodes: int = 10
    """episodes per evaluation, deterministic policy, on a separate env"""
    replay_buffer_capacity: Annotated[Optional[int], from_preset("replay_buffer_capacity", "num_train_steps")] = None
    """replay buffer size (by default it never wraps)"""
    bpref_quirks: bool = True
    """reproduce BPref's behaviour-changing quirks (docs/algorithm.md); --no-bpref-quirks for the corrected behaviour"""
    # ============================== VARIANT ARGS: begin ==============================
    ensemble: Literal["pebble", "diverse", "diverse-literal"] = "pebble"
    """reward ensemble: pebble (identical members), diverse (the dissertation's three
    architectures, corrected) or diverse-literal (its figure 17 as written: nets 2 and 3
    linear, dropout also on when predicting)"""
    sampling: Literal["disagreement", "uniform"] = "disagreement"
    """query selection after the first session: disagreement (RIME's run_parallel.sh: feed_type=1) or uniform"""
    rime_alpha: float = 0.5
    """alpha of the trust threshold -ln(x) + alpha x + min(beta_t var, 3) (run_parallel.sh:103; config/RIME.py:30
    has 1.0)"""
    rime_beta_init: float = 3.0
    """beta_t at the first reward epoch (run_parallel.sh:103; config/RIME.py:33 has 2.0)"""
    rime_beta_min: float = 1.0
    """beta_t's floor, reached after rime_k reward epochs (run_parallel.sh:103; config/RIME.py:34 has 0.1)"""
    rime_k: Annotated[Optional[int], from_preset("rime_k")] = None
    """reward epochs over which beta_t falls linearly to rime_beta_min (train_RIME.py:37, 42)"""
    flip_tau: float = 0.001
    """a label is flipped for the epoch where its loss is above -ln(flip_tau) (train_RIME.py:38, 43)"""
    threshold_variance: Literal["kl", "prob"] = "kl"
    """the threshold's uncertainty term: kl, beta_t times the trusted losses' running variance, capped at 3; prob,
    beta_t times the std over the pairs of the ensemble's P(segment 1 preferred) (reward_model_RIME.py:89-92)"""
    least_reward_update: Annotated[Optional[int], from_preset("least_reward_update")] = None
    """reward epochs a session trains before accuracy > 0.98 may stop it (train_RIME.py:183), and the warm-up's
    scale (run_parallel.sh:100, 103)"""
    reward_warmup: Optional[int] = None
    """reward epochs of the learning rate's linear warm-up from 0 (default: train_RIME.py:77,
    int(max_feedback / reward_batch * least_reward_update / 3 + 0.5))"""
    warm_start_steps: int = 5
    """per pre-training step, Adam steps of the ensemble on the normalised state-entropy reward (train_RIME.py:321);
    0: no warm start"""
    trust: bool = True
    """train on the trusted pairs only (with the flipped ones); --no-trust: on every pair (reward_model_RIME.py:53)"""
    flipping: bool = True
    """flip the labels of the pairs above the flipping threshold; --no-flipping: RIME without it"""
    extra_columns = dict(
        train=("reward_warm_start_loss",),
        sessions=("trusted", "flipped", "trust_threshold", "wrong", "wrong_trusted", "wrong_flipped"),
    )
    # ============================== VARIANT ARGS: end ================================


def session_schedule(args: Args) -> list:
    """(step, queries) of every feedback session the run will hold: the first when pre-training ends (never clipped),
    then every num_interact steps while the budget lasts, the last one clipped to what is left."""
    step, total = pretrain_end(args), args.reward_batch
    sessions = [(step, args.reward_batch)]
    while total < args.max_feedback and step + args.num_interact < args.num_train_steps:
        step += args.num_interact
        sessions.append((step, min(args.reward_batch, args.max_feedback - total)))
        total += sessions[-1][1]
    return sessions


# -------- SAC networks ------------------------------------------------------------------------------------------------
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def mlp(in_dim: int, hidden: int, depth: int, out_dim: int) -> nn.Sequential:
    """ReLU MLP (ReLUs in place: no gradient needs a layer's output); its output layer fp32 under bf16 autocast."""
    layers, d = [], in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    layers.append(fp32(nn.Linear(d, out_dim)))
    return nn.Sequential(*layers)


def orthogonal_init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        nn.init.zeros_(m.bias)


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian; log-std squashed into [LOG_STD_MIN, LOG_STD_MAX]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int):
        super().__init__()
        self.net = mlp(obs_dim, hidden, depth, 2 * act_dim)
        self.apply(orthogonal_init)

    def forward(self, obs):
        mu, raw = self.net(obs).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1)
        return mu, log_std

    def sample(self, obs):
        """Reparameterised action and its log-probability (exact tanh Jacobian), shape (B, 1)."""
        mu, log_std = self(obs)
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1, keepdim=True)
        return torch.tanh(u), log_prob


class DoubleQ(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int):
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, depth, 1)
        self.q2 = mlp(obs_dim + act_dim, hidden, depth, 1)
        self.apply(orthogonal_init)

    def forward(self, obs, act):
        x = torch.cat([obs, act], dim=-1)
        return self.q1(x), self.q2(x)


def optimise(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One gradient step of `opt` on `loss`."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


# -------- SAC ---------------------------------------------------------------------------------------------------------
class SAC(Stateful):
    STATE = ("actor", "critic", "critic_target", "actor_opt", "critic_opt", "alpha_opt", "log_alpha")

    def __init__(self, obs_dim: int, act_dim: int, args: Args, device: torch.device):
        self.args, self.device = args, device
        self.dims = (obs_dim, act_dim, args.hidden_dim, args.hidden_depth)
        self.actor = Actor(*self.dims).to(device)
        self.reset_critic()
        self.log_alpha = torch.tensor(math.log(args.init_temperature), device=device, requires_grad=True)
        self.target_entropy = -float(act_dim)
        self.actor_opt = adam(self.actor.parameters(), args.actor_lr)
        self.alpha_opt = adam([self.log_alpha], args.alpha_lr)
        self.autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.precision == "bf16")

    def reset_critic(self) -> None:
        """New critic, target critic (a copy) and critic optimiser; the actor and alpha are kept (BPref)."""
        self.critic = DoubleQ(*self.dims).to(self.device)
        self.critic_target = DoubleQ(*self.dims).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic_opt = adam(self.critic.parameters(), self.args.critic_lr)

    def networks(self) -> dict:
        """What model_final.pt keeps of the agent: the networks and the temperature, no optimiser."""
        nets = dict(actor=self.actor, critic=self.critic, critic_target=self.critic_target)
        return dict({k: v.state_dict() for k, v in nets.items()}, log_alpha=self.log_alpha.detach().cpu())

    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        x = to_device(obs, self.device).unsqueeze(0)  # batch 1: fp32 always, autocast only costs here
        return self.policy(x, deterministic)[0].cpu().numpy()

    def policy(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """The action of each row: tanh(mu(s)), or a sample of pi(.|s); clamped to [-1, 1]."""
        a = torch.tanh(self.actor(obs)[0]) if deterministic else self.actor.sample(obs)[0]
        return a.clamp(-1, 1)

    @torch.no_grad()
    def target_value(self, reward, next_obs, not_done):
        """y = r + discount * not_done * (min(Q1', Q2')(s', a') - alpha * log pi(a'|s')), a' ~ pi(.|s')."""
        with self.autocast:
            next_act, next_logp = self.actor.sample(next_obs)
            tq1, tq2 = self.critic_target(next_obs, next_act)
        v = torch.min(tq1, tq2) - self.log_alpha.exp() * next_logp
        return reward + self.args.discount * not_done * v

    def critic_loss(self, obs, act, reward, next_obs, not_done) -> torch.Tensor:
        """Both heads' squared error to the target y."""
        target = self.target_value(reward, next_obs, not_done)
        with self.autocast:
            q1, q2 = self.critic(obs, act)
        return F.mse_loss(q1, target) + F.mse_loss(q2, target)

    def actor_loss(self, obs) -> tuple:
        """mean(alpha * log pi(a|s) - min(Q1, Q2)(s, a)), a ~ pi(.|s) reparameterised; also log pi and alpha."""
        with self.autocast:
            new_act, logp = self.actor.sample(obs)
            pq1, pq2 = self.critic(obs, new_act)
        alpha = self.log_alpha.exp().detach()
        return (alpha * logp - torch.min(pq1, pq2)).mean(), logp, alpha

    def update(self, obs, act, reward, next_obs, not_done, update_target: bool) -> dict:
        """One critic step, one actor step, one temperature step; returns 0-d tensors to log."""
        critic_loss = self.critic_loss(obs, act, reward, next_obs, not_done)
        optimise(self.critic_opt, critic_loss)
        self.critic.requires_grad_(False)  # the actor step needs dQ/da only, not the critic's weight gradients
        actor_loss, logp, alpha = self.actor_loss(obs)
        optimise(self.actor_opt, actor_loss)
        self.critic.requires_grad_(True)
        alpha_loss = (self.log_alpha.exp() * (-logp.detach() - self.target_entropy)).mean()
        optimise(self.alpha_opt, alpha_loss)
        if update_target:
            with torch.no_grad():
                torch._foreach_lerp_(
                    list(self.critic_target.parameters()), list(self.critic.parameters()), self.args.critic_tau
                )
        out = dict(critic_loss=critic_loss.detach(), actor_loss=actor_loss.detach(), alpha_loss=alpha_loss.detach())
        return dict(out, alpha_value=alpha, actor_entropy=-logp.detach().mean(), batch_reward=reward.mean())


class ReplayBuffer(Stateful):
    """Transitions as tensors on the training device; `size` valid entries, written at `idx` (a ring). A checkpoint
    holds next_obs only where it is not the next slot's obs (at episode ends)."""

    STATE, ROWS, SHIFTED = ("idx", "size"), ("obs", "act", "reward", "not_done"), dict(next_obs="obs")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device):
        self.capacity, self.device = capacity, device
        self.idx, self.size = 0, 0  # where the next transition goes, how many are stored
        self.obs = torch.zeros((capacity, obs_dim), device=device)
        self.next_obs = torch.zeros((capacity, obs_dim), device=device)
        self.act = torch.zeros((capacity, act_dim), device=device)
        self.reward = torch.zeros((capacity, 1), device=device)
        self.not_done = torch.ones((capacity, 1), device=device)  # DMC: time limits only, always bootstrapped

    def add(self, obs, act, reward, next_obs, not_done: float) -> None:
        """One transition; reward a float or a device tensor (r_hat: written on the device, never read back)."""
        i, o, a = self.idx, self.obs.shape[1], self.act.shape[1]
        row = to_device(np.concatenate([obs, act, next_obs]), self.device)  # one upload per step
        self.obs[i], self.act[i], self.next_obs[i] = row[:o], row[o : o + a], row[o + a :]
        self.reward[i], self.not_done[i] = reward, not_done
        self.idx, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator):
        """Uniform with replacement over every stored transition."""
        i = to_device(rng.integers(0, self.size, size=batch), self.device)
        return self.obs[i], self.act[i], self.reward[i], self.next_obs[i], self.not_done[i]

    @torch.inference_mode()
    def relabel(self, reward_model: nn.Module, chunk: int = RELABEL_CHUNK) -> None:
        """Overwrites the reward of every stored transition (also after the buffer wrapped) with r_hat(s, a)."""
        for s in range(0, self.size, chunk):
            e = min(s + chunk, self.size)
            self.reward[s:e] = reward_model.predict(torch.cat([self.obs[s:e], self.act[s:e]], dim=-1)).unsqueeze(-1)


# -------- Unsupervised pre-training: k-NN state-entropy reward --------------------------------------------------------
def knn_distance(x: torch.Tensor, ref: torch.Tensor, k: int, chunk: int = KNN_CHUNK) -> torch.Tensor:
    """Distance from each row of x to its (k+1)-th nearest row of ref (x itself counts, at distance 0): cdist's,
    selected as squares where cdist takes its product path (common.speed); a column view (RunningStd's rounding)."""
    few = len(x) <= speed.MM_ROWS  # cdist may then compute a chunk's distances directly, not through a product
    best = None
    for s in range(0, len(ref), chunk):
        d = torch.cdist(x, ref[s : s + chunk]) if few else speed.squared_cdist(x, ref[s : s + chunk])
        d = d if best is None else torch.cat([best, d], dim=1)
        best = speed.smallest(d, min(k + 1, d.shape[1]))
    return (best if few else best.sqrt_())[:, k]


class RunningStd(Stateful):
    """Running mean / variance of the intrinsic reward. With bpref_quirks the mean update is BPref's
    (mean + delta + B/n instead of mean + delta * B/n: BPref utils.py:211-247, TorchRunningMeanStd) and the batch
    variance is unbiased."""

    STATE = ("mean", "var", "count")

    def __init__(self, device: torch.device, bpref_quirks: bool):
        self.quirks = bpref_quirks
        self.mean = torch.zeros((), device=device)
        self.var = torch.ones((), device=device)
        self.count = 1e-4

    def update(self, x: torch.Tensor) -> None:
        b = x.numel()
        b_mean, b_var = x.mean(), x.var(unbiased=self.quirks)
        delta, n = b_mean - self.mean, self.count + b
        self.mean = self.mean + delta + b / n if self.quirks else self.mean + delta * b / n
        self.var = (self.var * self.count + b_var * b + delta.pow(2) * self.count * b / n) / n
        self.count = n

    @property
    def std(self) -> torch.Tensor:
        return self.var.sqrt()


def pretrain_update(agent: SAC, buffer: ReplayBuffer, stats: RunningStd, args: Args, rng, update_target: bool) -> dict:
    """One SAC update on the intrinsic reward r = d_k(s) / running std, d_k over every stored state."""
    obs, act, reward, next_obs, not_done = buffer.sample(args.batch_size, rng)
    with torch.no_grad():
        dist = knn_distance(obs, buffer.obs[: buffer.size], args.top_k).unsqueeze(-1)
        stats.update(dist)
        intrinsic = dist / stats.std
    metrics = dict(agent.update(obs, act, intrinsic, next_obs, not_done, update_target), batch_reward=reward.mean())
    for name, x in (("critic_entropy", dist), ("critic_norm_entropy", intrinsic)):  # the raw and normalised rewards
        metrics.update({name: x.mean(), f"{name}_max": x.max(), f"{name}_min": x.min()})
    return metrics


# -------- Reward model: ensemble of MLPs on (s, a), Bradley-Terry preference predictor over segment returns -----------
REWARD_HIDDEN, REWARD_DEPTH = 256, 3
# Member architectures, cycled over the ensemble. The dissertation's listing (fig. 17) leaves its second and third
# nets without a nonlinearity, which makes them linear models: "diverse" puts the activation between their layers
# (the corrected reading), "diverse-literal" builds the listing as written.
ENSEMBLES = {
    "pebble": ("leaky_relu",),
    "diverse": ("weight_norm_prelu", "dropout", "deep"),
    "diverse-literal": ("weight_norm_prelu", "dropout_linear", "deep_linear"),
}


def reward_member(in_dim: int, arch: str, activation: str) -> nn.Sequential:
    layers, d = [], in_dim
    for _ in range(REWARD_DEPTH * (3 if arch.startswith("deep") else 1)):
        if arch == "weight_norm_prelu":
            layers += [nn.utils.parametrizations.weight_norm(nn.Linear(d, REWARD_HIDDEN)), nn.PReLU()]
        elif arch.endswith("_linear"):  # the listing as written: no nonlinearity between the layers
            layers += [nn.Linear(d, REWARD_HIDDEN)] + ([nn.Dropout(DROPOUT)] if arch == "dropout_linear" else [])
        else:
            layers += [nn.Linear(d, REWARD_HIDDEN), nn.LeakyReLU()]
            if arch == "dropout":
                layers.append(nn.Dropout(DROPOUT))
        d = REWARD_HIDDEN
    layers.append(fp32(nn.Linear(d, 1)))  # the output layer and its activation in fp32 under bf16 autocast
    if arch == "deep_linear":  # ten linear layers and nothing between them: one affine map of (s, a), in fp32
        layers = [fp32(nn.Sequential(*layers))]
    out = {"tanh": nn.Tanh, "sig": nn.Sigmoid, "relu": nn.ReLU}[activation]()
    return nn.Sequential(*layers, out)


class RewardEnsemble(nn.Module):
    def __init__(self, in_dim: int, args: Args, device: torch.device):
        super().__init__()
        archs = ENSEMBLES[args.ensemble]
        self.members = nn.ModuleList(
            reward_member(in_dim, archs[i % len(archs)], args.activation) for i in range(args.ensemble_size)
        ).to(device)
        self.device = device
        # BPref's reward model never leaves train mode: the listing's dropout net was stochastic when it predicted
        self.dropout_when_predicting = args.ensemble == "diverse-literal"
        self.autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.precision == "bf16")
        self.opt = torch.optim.Adam(self.parameters(), lr=args.reward_lr)

    def member_rewards(self, x: torch.Tensor) -> torch.Tensor:
        """Per-member reward of each (s, a) row: shape (E, *x.shape[:-1])."""
        with self.autocast:
            return torch.stack([m(x).squeeze(-1) for m in self.members])

    @torch.inference_mode()
    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """r_hat(s, a): the mean of the members, in eval mode (no dropout) unless dropout_when_predicting (set once)."""
        if self.training != self.dropout_when_predicting:
            self.train(self.dropout_when_predicting)
        return self.member_rewards(x).mean(0)

    @torch.inference_mode()
    def segment_returns(self, sa: np.ndarray) -> np.ndarray:
        """Per-member predicted return of each segment: sa (n, H, D) -> (E, n), in chunks of about
        SEGMENT_CHUNK_ROWS (s, a) rows (faster on CPU than one pass over all rows: docs/speed.md)."""
        self.train(self.dropout_when_predicting)
        step = max(1, SEGMENT_CHUNK_ROWS // max(1, sa.shape[1]))
        chunks = [torch.as_tensor(sa[i : i + step], device=self.device) for i in range(0, max(1, len(sa)), step)]
        return torch.cat([self.member_rewards(x).sum(-1) for x in chunks], 1).cpu().numpy()


def preference_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry cross-entropy of logits [R_hat(seg1), R_hat(seg2)] (B, 2); label 1 = seg2 preferred,
    EQUAL = soft target [0.5, 0.5]. Mean over the batch."""
    p2 = torch.where(labels == EQUAL, 0.5, labels.float())
    target = torch.stack([1 - p2, p2], dim=-1)
    return -(target * F.log_softmax(logits, dim=-1)).sum(-1).mean()


class PreferenceBuffer(Stateful):
    """Labelled pairs (capacity = the query budget, which bounds the number of labels)."""

    STATE, ROWS = ("size",), ("seg1", "seg2", "label")

    def __init__(self, capacity: int, segment: int, in_dim: int, device: torch.device):
        self.seg1, self.seg2 = (torch.zeros((capacity, segment, in_dim), device=device) for _ in range(2))
        self.label = torch.zeros(capacity, dtype=torch.long, device=device)
        self.size = 0

    def add(self, sa1: np.ndarray, sa2: np.ndarray, labels: np.ndarray) -> None:
        s, e = self.size, self.size + len(labels)
        self.seg1[s:e], self.seg2[s:e], self.label[s:e] = (torch.as_tensor(v) for v in (sa1, sa2, labels))
        self.size = e


def train_reward_epoch(model: RewardEnsemble, prefs: PreferenceBuffer, rng, rows=None) -> float:
    """One epoch over the stored pairs (or those at `rows`, an index tensor): per-member permutations, member losses
    summed, one Adam step per minibatch. Returns the members' mean training accuracy ('equal' counted as label 0)."""
    model.train()
    rows = torch.arange(prefs.size, device=model.device) if rows is None else rows
    n = len(rows)
    perms = [rows[torch.from_numpy(rng.permutation(n)).to(model.device)] for _ in model.members]
    correct = torch.zeros(len(model.members), device=model.device)
    for s in range(0, n, REWARD_MINIBATCH):
        loss = 0.0
        for e, member in enumerate(model.members):
            idx = perms[e][s : s + REWARD_MINIBATCH]
            x = torch.cat([prefs.seg1[idx], prefs.seg2[idx]])
            with model.autocast:
                r = member(x).sum(dim=(1, 2))
            logits = torch.stack(r.chunk(2), dim=-1)
            labels = prefs.label[idx]
            loss = loss + preference_loss(logits, labels)
            correct[e] += (logits.argmax(-1) == labels.clamp(min=0)).sum()
        optimise(model.opt, loss)
    return (correct / n).mean().item()


class QueryPool(Stateful):
    """The last `max_episodes` complete episodes: inputs concat(s, a) (T, D) and true rewards (T,); with state_dim,
    also MuJoCo's state at each step (T, state_dim), from which the clips a person labels are rendered."""

    STATE, ROWS = ("slot", "t", "complete"), ("inputs", "rewards", "states")

    def __init__(self, max_episodes: int, episode_length: int, obs_dim: int, act_dim: int, state_dim: int = 0):
        self.slots = max_episodes + 1  # one more slot for the episode in progress
        self.inputs = np.zeros((self.slots, episode_length, obs_dim + act_dim), dtype=np.float32)
        self.rewards = np.zeros((self.slots, episode_length), dtype=np.float32)
        self.states = np.zeros((self.slots, episode_length, state_dim))
        self.obs_dim = obs_dim
        self.slot, self.t, self.complete = 0, 0, 0  # the episode in progress, its next step, complete episodes

    def add(self, obs, act, reward: float, done: bool, state=None) -> None:
        self.inputs[self.slot, self.t, : self.obs_dim] = obs
        self.inputs[self.slot, self.t, self.obs_dim :] = act
        self.rewards[self.slot, self.t] = reward
        if self.states.shape[2]:
            self.states[self.slot, self.t] = state
        self.t += 1
        if done:
            if self.t != self.inputs.shape[1]:
                raise RuntimeError(f"episode ended after {self.t} steps; the query pool needs fixed-length episodes")
            self.complete = min(self.complete + 1, self.slots - 1)
            self.slot, self.t = (self.slot + 1) % self.slots, 0

    def rows_in_use(self) -> int:
        """The slots written so far (they fill in order until the ring wraps)."""
        return min(self.complete + 1, self.slots)

    def segments(self, episodes: np.ndarray, steps: np.ndarray) -> tuple:
        """Inputs (n, H, D), true rewards (n, H) and (episode, first step) (n, 2) of the segments at those episode
        slots (n,) and steps (n, H)."""
        e = episodes[:, None]
        return self.inputs[e, steps], self.rewards[e, steps], np.stack([episodes, steps[:, 0]], 1)

    def episodes(self) -> np.ndarray:
        """Slot indices of the complete episodes, oldest first."""
        return (self.slot - self.complete + np.arange(self.complete)) % self.slots


def sample_uniform(pool: QueryPool, n: int, args: Args, rng) -> Queries:
    """n pairs of segments, episodes and start offsets uniform with replacement (BPref's draw order:
    episodes of segment 2, of segment 1, offsets of segment 2, of segment 1). With bpref_quirks a segment
    never contains an episode's last step (offsets in [0, T - H)); else offsets are in [0, T - H]."""
    episodes, horizon = pool.episodes(), pool.inputs.shape[1]
    ep2, ep1 = (episodes[rng.integers(0, len(episodes), size=n)] for _ in range(2))
    high = horizon - args.segment + (0 if args.bpref_quirks else 1)
    t2, t1 = (rng.integers(0, high, size=n)[:, None] + np.arange(args.segment) for _ in range(2))
    (sa1, r1, at1), (sa2, r2, at2) = (pool.segments(ep, t) for ep, t in ((ep1, t1), (ep2, t2)))
    return Queries(sa1, sa2, r1, r2, at1, at2)


# ==================================== VARIANT: QUERY SELECTION: begin ====================================
def validate_selection(args: Args) -> None:
    """RIME's flags."""
    if not args.rime_beta_init >= args.rime_beta_min >= 0 or args.rime_k < 1 or not 0 < args.flip_tau < 1:
        raise ValueError(
            "RIME needs --rime-beta-init >= --rime-beta-min >= 0, --rime-k >= 1 and --flip-tau in (0, 1), got "
            f"{args.rime_beta_init}, {args.rime_beta_min}, {args.rime_k}, {args.flip_tau}"
        )
    if min(args.least_reward_update, args.warm_start_steps, warmup_epochs(args)) < 0:
        raise ValueError("--least-reward-update, --warm-start-steps and --reward-warmup must be >= 0")


def disagreement(model: RewardEnsemble, q: Queries) -> np.ndarray:
    """Population std over members of P_e(segment 1 preferred), one value per pair."""
    diff = model.segment_returns(q.sa1) - model.segment_returns(q.sa2)  # (E, n)
    return (0.5 * (1.0 + np.tanh(0.5 * diff))).std(0)


def select_queries(pool: QueryPool, model: RewardEnsemble, prefs: PreferenceBuffer, n: int, args: Args, rng) -> Queries:
    """--sampling disagreement: the n most disputed of large_batch * n uniform candidates (BPref feed_type 1);
    uniform: n pairs drawn uniformly."""
    if args.sampling == "uniform":
        return sample_uniform(pool, n, args, rng)
    candidates = sample_uniform(pool, n * args.large_batch, args, rng)
    chosen = np.argsort(-disagreement(model, candidates), kind="stable")[:n]
    return Queries(*(part[chosen] for part in candidates))


# ==================================== VARIANT: QUERY SELECTION: end ======================================


# ==================================== VARIANT: REWARD LEARNING: begin ====================================
RIME_STOP_ACCURACY = 0.98  # train_RIME.py:183: a session's reward training may stop once the accuracy exceeds it


class RimePreferences(PreferenceBuffer):
    """The labelled pairs and RIME's statistics of them: the running maximum, mean and variance of the trusted pairs'
    losses (utils.py:195-224, RunningMeanStd(mode='fixed', lr=0.1): the maximum and the mean move a tenth of the way
    to the batch's, the variance pools every batch; they start at 0, 0 and 1, count 0), the reward epochs trained so
    far (the clock of beta_t and of the warm-up: reward_model_RIME.py:174, 181), and the least and largest k-NN
    distances of SAC's pre-training batches (sac_RIME.py:47, 188-191). Not RIME's, to measure its discriminator:
    which stored labels are wrong (`wrong`, Witness's), known while every label so far came from the simulated
    teacher one pair at a time (`witnessed`)."""

    STATE = PreferenceBuffer.STATE + ("loss_max", "loss_mean", "loss_var", "loss_count", "epochs", "entropy_range")
    STATE += ("witnessed",)
    ROWS = PreferenceBuffer.ROWS + ("wrong",)

    def __init__(self, capacity: int, segment: int, in_dim: int, device: torch.device):
        super().__init__(capacity, segment, in_dim, device)
        self.loss_max, self.loss_mean, self.loss_var, self.loss_count, self.epochs = 0.0, 0.0, 1.0, 0, 0
        self.entropy_range = torch.tensor([math.inf, -math.inf], device=device)
        self.wrong, self.witnessed = np.zeros(capacity, dtype=bool), True

    def add(self, sa1: np.ndarray, sa2: np.ndarray, labels: np.ndarray, wrong=None) -> None:
        """Stores the labelled pairs; `wrong`: which of their labels are wrong (None: not known)."""
        self.wrong[self.size : self.size + len(labels)] = False if wrong is None else wrong
        self.witnessed &= wrong is not None
        super().add(sa1, sa2, labels)

    def track(self, losses: np.ndarray) -> None:
        """Folds in one epoch's trusted losses (none: no change, where RIME's np.max raises)."""
        if len(losses) == 0:
            return
        n, delta = len(losses), losses.mean() - self.loss_mean
        total = self.loss_count + n
        pooled = self.loss_var * self.loss_count + losses.var() * n + delta**2 * self.loss_count * n / total
        self.loss_var, self.loss_count = pooled / total, total
        self.loss_mean += 0.1 * delta
        self.loss_max += 0.1 * (losses.max() - self.loss_max)


def reward_data(env: Env, buffer: ReplayBuffer, size: int, renders: bool, args: Args, device) -> tuple:
    """The query pool (the last QUERY_POOL_EPISODES complete episodes; with `renders` also MuJoCo's states, for the
    clips a person labels) and RIME's buffer of `size` labelled pairs."""
    pool = QueryPool(QUERY_POOL_EPISODES, env.episode_length, env.obs_dim, env.act_dim, env.state_dim if renders else 0)
    return pool, RimePreferences(size, args.segment, env.obs_dim + env.act_dim, device)


def warm_start_target(obs: torch.Tensor, buffer: ReplayBuffer, stats: RunningStd, extremes, k: int) -> torch.Tensor:
    """The warm start's target for the states obs (train_RIME.py:323-328): their k-NN state-entropy reward over the
    stored states, standardised by SAC's running mean and std and divided by the largest |z| of the extremes (the
    least and largest distance SAC's pre-training batches have had), so that it lies in about [-1, 1], the range of
    the members' tanh."""
    z = (knn_distance(obs, buffer.obs[: buffer.size], k) - stats.mean) / stats.std
    return z / ((extremes - stats.mean) / stats.std).abs().max()


def pretrain_reward(model: RewardEnsemble, prefs, buffer, stats, sac: dict, args: Args, rng) -> dict:
    """RIME's warm start (train_RIME.py:319-336), after each SAC pre-training update (`sac`: its metrics, whose
    extreme distances it keeps): warm_start_steps Adam steps of the members' summed squared error to
    warm_start_target on a fresh batch of the replay buffer."""
    low, high = prefs.entropy_range
    prefs.entropy_range = torch.stack([low.minimum(sac["critic_entropy_min"]), high.maximum(sac["critic_entropy_max"])])
    losses = []
    for _ in range(args.warm_start_steps):
        obs, act, *_ = buffer.sample(args.batch_size, rng)
        with torch.no_grad():
            target = warm_start_target(obs, buffer, stats, prefs.entropy_range, args.top_k)
        model.train()
        x = torch.cat([obs, act], dim=-1)
        with model.autocast:
            loss = sum(F.mse_loss(member(x).squeeze(-1), target) for member in model.members)
        optimise(model.opt, loss)
        losses.append(loss.detach())
    return dict(reward_warm_start_loss=torch.stack(losses).mean()) if losses else {}


def warmup_epochs(args: Args) -> int:
    """Reward epochs of the learning rate's warm-up: --reward-warmup, or train_RIME.py:77's count."""
    if args.reward_warmup is not None:
        return args.reward_warmup
    return int(1 / 3 * args.max_feedback / args.reward_batch * args.least_reward_update + 0.5)


def pair_losses(model: RewardEnsemble, prefs: PreferenceBuffer) -> tuple:
    """Each stored pair's loss under the ensemble's mean preference, -sum_j y_j ln(mean_e P_e(segment j preferred)),
    y the label ([0.5, 0.5] for 'equal'; reward_model_RIME.py:58-84, in log space), and the mean P(segment 1)."""
    n = prefs.size
    diff = (model.segment_returns(prefs.seg1[:n]) - model.segment_returns(prefs.seg2[:n])).astype(np.float64)
    log_p1, log_p2 = (np.logaddexp.reduce(-np.logaddexp(0, s * diff), axis=0) - np.log(len(diff)) for s in (-1, 1))
    labels = prefs.label[:n].cpu().numpy()
    y2 = np.where(labels == EQUAL, 0.5, labels)
    return -((1 - y2) * log_p1 + y2 * log_p2), np.exp(log_p1)


def discriminate(losses: np.ndarray, p1: np.ndarray, labels: np.ndarray, prefs, args: Args) -> tuple:
    """(trusted, flipped, threshold) at this epoch: the indices of the pairs whose loss is below the trust threshold
    -ln(x + 1e-8) + alpha x + uncertainty, those (labelled, not 'equal') whose loss is above -ln(flip_tau), and the
    threshold (reward_model_RIME.py:50-98)."""
    span = args.rime_beta_init - args.rime_beta_min
    beta = max(args.rime_beta_min, args.rime_beta_init - span / args.rime_k * prefs.epochs)
    spread = beta * p1.std(ddof=1) if args.threshold_variance == "prob" else min(beta * prefs.loss_var, 3.0)
    threshold = -math.log(prefs.loss_max + 1e-8) + args.rime_alpha * prefs.loss_max + spread
    flipped = np.flatnonzero((losses > -math.log(args.flip_tau)) & (labels != EQUAL))
    return np.flatnonzero(losses < threshold), flipped, threshold


class Witness:
    """The simulated teacher as RIME's session asks it (not RIME's: to count what its discriminator does with the
    teacher's mistakes): it answers as the teacher does and keeps, for its last call's labels, which of them are
    wrong, those that differ from the deterministic teacher's (the order of the true discounted returns, "equal"
    alike). With --teacher-eps-mistake they are its mistakes; with --teacher-beta, its irrational answers too."""

    def __init__(self, teacher: Teacher):
        self.teacher, self.wrong = teacher, None

    def __getattr__(self, name: str):  # the rest is the teacher's: its thresholds, its flags
        return getattr(self.teacher, name)

    def label(self, r1: np.ndarray, r2: np.ndarray, rng) -> tuple:
        kept, labels = self.teacher.label(r1, r2, rng)
        exact = Teacher(gamma=self.teacher.gamma, thres_equal=self.teacher.thres_equal)  # its own draws: not the run's
        self.wrong = labels != exact.label(r1[kept], r2[kept], np.random.default_rng(0))[1]
        return kept, labels


def discriminated_mistakes(trusted: np.ndarray, flipped: np.ndarray, prefs: RimePreferences) -> dict:
    """How many stored labels are wrong, and how many of those the discriminator trusts and flips (NaN where a label
    came from elsewhere than the witnessed teacher)."""
    if not prefs.witnessed:
        return dict(wrong=math.nan, wrong_trusted=math.nan, wrong_flipped=math.nan)
    wrong = prefs.wrong[: prefs.size]
    return dict(wrong=wrong.sum(), wrong_trusted=wrong[trusted].sum(), wrong_flipped=wrong[flipped].sum())


def train_reward(model: RewardEnsemble, prefs: PreferenceBuffer, args: Args, rng) -> tuple:
    """RIME's session (train_RIME.py:171-185, reward_model_RIME.py:53-181): up to reward_update epochs, each on the
    pairs trusted at that epoch and those whose label it flips (flipped for that epoch only), at the warmed-up rate
    reward_lr * min(1, e / warm-up) of the run's e-th epoch; it stops once the accuracy exceeds RIME_STOP_ACCURACY
    after more than least_reward_update epochs. Returns (accuracy, epochs, the last epoch's counts)."""
    acc, epochs, counts, warmup = float("nan"), 0, {}, warmup_epochs(args)
    while prefs.size > 0 and epochs < args.reward_update:
        losses, p1 = pair_losses(model, prefs)
        labels = prefs.label[: prefs.size].cpu().numpy()
        trusted, flipped, threshold = discriminate(losses, p1, labels, prefs, args)
        prefs.track(losses[trusted])
        flipped = flipped if args.flipping else flipped[:0]
        rows = np.concatenate([trusted, flipped]) if args.trust else np.arange(prefs.size)
        model.opt.param_groups[0]["lr"] = args.reward_lr * (1.0 if prefs.epochs >= warmup else prefs.epochs / warmup)
        at = torch.as_tensor(flipped, device=model.device)
        prefs.label[at] = 1 - prefs.label[at]
        acc = train_reward_epoch(model, prefs, rng, torch.as_tensor(rows, device=model.device))
        prefs.label[at] = 1 - prefs.label[at]
        prefs.epochs, epochs = prefs.epochs + 1, epochs + 1
        counts = dict(trusted=len(trusted), flipped=len(flipped), trust_threshold=threshold)
        counts.update(discriminated_mistakes(trusted, flipped, prefs))
        if acc > RIME_STOP_ACCURACY and epochs > args.least_reward_update + 1:
            break
    return acc, epochs, counts


def feedback_session(progress, n: int, pool, reward_model, prefs, teacher, labeller, args: Args, rng) -> dict:
    """Selects the session's n queries (the first session uniformly, BPref), has them labelled (the simulated teacher,
    a person or a label store: the labeller) and trains the reward ensemble on every label so far as RIME does
    (train_reward). Returns the session's row of sessions.csv, with the last epoch's trusted and flipped counts; the
    loop relabels the buffer."""
    first = progress.sessions == 0
    mean_segment_return = np.mean(progress.recent_true_returns) * args.segment / pool.inputs.shape[1]
    teacher.set_thresholds(mean_segment_return, first, args.bpref_quirks)
    t0 = time.time()
    queries = sample_uniform(pool, n, args, rng) if first else select_queries(pool, reward_model, prefs, n, args, rng)
    t1 = time.time()
    teacher = Witness(teacher) if args.feedback_mode == "pairs" else teacher  # a chain's answers are not its labels
    sa1, sa2, labels, inferred = ask(queries, queries, pool, progress, teacher, labeller, args, rng)
    prefs.add(sa1, sa2, labels, getattr(teacher, "wrong", None))
    progress.total_feedback += n
    progress.labeled_feedback += len(labels) - inferred  # answers that gave a label
    progress.sessions += 1
    accuracy, epochs, discrimination = train_reward(reward_model, prefs, args, rng)
    row = dict(step=progress.step, session=progress.sessions, queries=n, labeled=len(labels) - inferred)
    row.update(reward_epochs=epochs, **(dict(inferred=inferred) if args.feedback_mode != "pairs" else {}))
    row.update(total_feedback=progress.total_feedback, labeled_feedback=progress.labeled_feedback)
    row.update(reward_accuracy=accuracy, thres_skip=teacher.thres_skip, thres_equal=teacher.thres_equal)
    return dict(row, **discrimination, select_time=t1 - t0, train_time=time.time() - t1)


# ==================================== VARIANT: REWARD LEARNING: end ======================================


# -------- Main loop: PEBBLE's timeline --------------------------------------------------------------------------------
# ==================================== VARIANT: SAC BATCH: begin ==========================================
def sac_batch(buffer: ReplayBuffer, model: RewardEnsemble, pool: QueryPool, progress, args: Args, rng, reset: bool):
    """The minibatch of one SAC update on the learned reward (`reset`: one of the reset_update updates right after
    the critic reset): batch_size transitions uniform over the replay buffer, with the r_hat they hold."""
    return buffer.sample(args.batch_size, rng)


# ==================================== VARIANT: SAC BATCH: end ============================================


def main(args: Args) -> dict:
    args = resolve(args)
    run = Run(args, __file__, validate_selection)  # every flag is checked (one-line errors) before anything runs
    if run.finished:
        return run.summary
    env = run.env
    rngs = seed_everything(args.seed, args.torch_deterministic, args.num_threads)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    schedule = session_schedule(args)  # (step, queries) of every feedback session
    run.open(device, schedule)  # config.json; a resumed run's checkpoint is loaded, a new run's directory made

    eval_env = make_env(args.env, args.seed + EVAL_SEED_OFFSET)  # a separate env: evaluation never perturbs training
    agent = SAC(env.obs_dim, env.act_dim, args, device)
    buffer = ReplayBuffer(args.replay_buffer_capacity, env.obs_dim, env.act_dim, device)
    entropy_stats = RunningStd(device, args.bpref_quirks)  # normalises the k-NN state-entropy reward
    reward_model = RewardEnsemble(env.obs_dim + env.act_dim, args, device)
    speed.apply(args, agent, reward_model)  # fast CPU kernels of the reward nets; --compile (common/speed.py)
    preload = run.preload_labels(env.obs_dim, env.act_dim)  # labelled pairs of earlier runs, or None
    size = label_capacity(args) + (0 if preload is None else len(preload[2]))
    renders = args.teacher == "human" or args.show_queries  # the pool keeps MuJoCo's states for the clips
    pool, prefs = reward_data(env, buffer, size, renders, args, device)  # the query pool, the labelled pairs
    teacher = Teacher.from_args(args)  # the simulated B-Pref teacher (--teacher-*)
    progress = Progress()  # the loop's counters and the episode in progress
    metrics = UpdateMetrics(device)  # SAC's losses and entropies of the episode in progress
    # what a checkpoint saves and a resume restores: each part has state_dict and load_state_dict
    parts = dict(progress=progress, metrics=metrics, agent=agent, buffer=buffer, entropy_stats=entropy_stats)
    parts.update(reward_model=reward_model, reward_opt=reward_model.opt, prefs=prefs, pool=pool, teacher=teacher)
    parts.update(env=env, eval_env=eval_env)
    if not run.start(parts, rngs) and preload is not None:  # a resumed run continues bit for bit
        prefs.add(*preload)
    labeller = run.labeller()  # the teacher, a person on the labelling page, or a label store
    episode_start = time.time()
    unsup_end, queries_at = pretrain_end(args), dict(schedule)  # {step: queries} of the feedback sessions

    while progress.step < args.num_train_steps:
        if progress.done:
            progress.new_episode(env.reset())
            episode_start = time.time()

        if progress.step < args.num_seed_steps:
            action = rngs["actions"].uniform(-1.0, 1.0, size=env.act_dim).astype(np.float32)
        else:
            action = agent.act(progress.obs, deterministic=False)

        update_target = progress.step % args.critic_target_update_frequency == 0
        if args.num_seed_steps < progress.step < unsup_end:  # pre-training: SAC on the k-NN state-entropy reward
            out = pretrain_update(agent, buffer, entropy_stats, args, rngs["replay"], update_target)
            metrics.add(out)
            metrics.add(pretrain_reward(reward_model, prefs, buffer, entropy_stats, out, args, rngs["replay"]))
        elif progress.step >= unsup_end:
            if progress.step in queries_at:
                # a feedback session (the first right after pre-training, then every num_interact steps)
                n = queries_at[progress.step]
                session = feedback_session(
                    progress, n, pool, reward_model, prefs, teacher, labeller, args, rngs["queries"]
                )
                t = time.time()
                buffer.relabel(reward_model)  # the replay buffer relabelled with the new reward
                session["relabel_time"] = time.time() - t
                session["reward_pearson"], session["reward_spearman"] = reward_correlation(reward_model, pool)
                run.log_session(session)
            if progress.step == unsup_end:
                agent.reset_critic()  # Q reset after the unsupervised exploration, then reset_update updates on r_hat
                out = None  # the last update's metrics are the step's (none with --reset-update 0)
                for i in range(args.reset_update):
                    batch = sac_batch(buffer, reward_model, pool, progress, args, rngs["replay"], reset=True)
                    out = agent.update(*batch, update_target=i % args.critic_target_update_frequency == 0)
                metrics.add(out)
            else:  # update the agent: SAC on the learned reward r_hat
                batch = sac_batch(buffer, reward_model, pool, progress, args, rngs["replay"], reset=False)
                metrics.add(agent.update(*batch, update_target))

        next_obs, reward, progress.done = env.step(action)
        sa = to_device(np.concatenate([progress.obs, action]), device)
        reward_hat = reward_model.predict(sa.unsqueeze(0))[0]  # stays on the device: no host round trip per step
        progress.episode_reward += reward_hat.double()  # a device tensor, read once per episode (log_episode)
        progress.true_episode_reward += reward
        pool.add(progress.obs, action, reward, progress.done, env.previous_state)
        buffer.add(progress.obs, action, reward_hat, next_obs, 1.0)  # time-limit ends are bootstrapped (BPref)
        progress.obs = next_obs
        progress.step += 1
        progress.episode_step += 1
        run.tick()

        if progress.done:
            run.log_episode(metrics.means(), agent.target_entropy, time.time() - episode_start)
            progress.recent_true_returns = (progress.recent_true_returns + [progress.true_episode_reward])[-10:]
            if progress.step // args.eval_frequency > (progress.step - progress.episode_step) // args.eval_frequency:
                run.log_eval(*evaluate(eval_env, agent, args.num_eval_episodes, args.capture_video))
        run.checkpoint_if_due()  # every checkpoint_every steps; on SIGTERM, SIGINT or SIGUSR1 a checkpoint, then exit

    run.console.close()
    if progress.last_eval_step != progress.step:  # BPref's last evaluation is at num_train_steps - eval_frequency
        run.log_eval(*evaluate(eval_env, agent, args.num_eval_episodes, args.capture_video))
    labeller.close()
    return run.finish(dict(agent.networks(), reward_model=reward_model.state_dict()))


if __name__ == "__main__":
    main(tyro.cli(Args))
