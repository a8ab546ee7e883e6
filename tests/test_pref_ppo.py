"""pref_ppo.py: its defaults (BPref's PrefPPO scripts), schedule, GAE, gSDE, observation normaliser and PPO loss
against hand computations; one-line errors; and, slow, a run killed twice that resumes bit for bit, a person who
labels it on the page, and king-of-the-hill feedback."""

import dataclasses
import importlib.util
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import ROOT, argv, read_csv, run_script
from test_resume import assert_same_run, first_session_logged, interrupt

sys.path.insert(0, str(ROOT))
# scripts/mutants.py tests a broken copy of the script through CLEANPEBBLE_PPO_SCRIPT
_spec = importlib.util.spec_from_file_location(
    "pref_ppo", os.environ.get("CLEANPEBBLE_PPO_SCRIPT", ROOT / "pref_ppo.py")
)
pp = sys.modules["pref_ppo"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pp)

# six envs of 100-step rollouts: the first episodes end, and the first session is, at timestep 6000
TINY = {"--n-envs": "6", "--n-steps": "100", "--num-unsup-steps": "6000", "--num-train-steps": "18000"}
TINY.update({"--max-feedback": "10", "--reward-batch": "5", "--num-interact": "6000", "--n-epochs": "2"})
TINY.update({"--unsup-epochs": "2", "--hidden-dim": "64", "--reward-update": "20", "--eval-frequency": "6000"})
TINY.update({"--num-eval-episodes": "1", "--num-threads": "1", "--checkpoint-every": "3000"})


def args(**kw) -> pp.Args:
    return pp.resolve(pp.Args(**kw))


def test_meta_world_takes_bprefs_run_prefppo_sh_values():
    a = args(env="metaworld_button-press-v3")
    assert (a.n_envs, a.n_steps, a.batch_size, a.learning_rate, a.hidden_dim, a.num_layers, a.gae_lambda) == (
        16,
        250,
        128,
        3e-4,
        256,
        3,
        0.92,
    )
    assert (a.num_train_steps, a.max_feedback, a.reward_batch, a.reward_update) == (3_000_000, 10_000, 50, 50)
    w = args(env="walker_walk")  # the DMC scripts' values stay
    assert (w.n_steps, w.reward_update, w.learning_rate, w.n_envs) == (500, 100, 5e-5, 32)


def test_the_defaults_are_bprefs_prefppo_scripts_and_its_argparse_elsewhere():
    w = args(env="walker_walk")
    assert (w.n_envs, w.batch_size, w.gae_lambda, w.learning_rate, w.hidden_dim, w.num_layers) == (
        32,
        64,
        0.92,
        5e-5,
        256,
        3,
    )
    assert (w.num_train_steps, w.max_feedback, w.reward_batch, w.n_steps, w.n_epochs) == (4_000_000, 1000, 100, 500, 20)
    assert (w.num_unsup_steps, w.unsup_epochs, w.clip_init, w.use_sde, w.sde_sample_freq) == (32000, 50, 0.4, True, 4)
    q = args(env="quadruped_walk")
    assert (q.n_envs, q.batch_size, q.gae_lambda, q.learning_rate, q.hidden_dim) == (16, 128, 0.9, 5e-5, 256)
    c = args(env="cheetah_run")
    assert (c.n_envs, c.learning_rate, c.hidden_dim, c.num_layers, c.num_train_steps) == (16, 3e-4, 1024, 2, 2_000_000)
    assert (c.max_feedback, c.reward_batch, c.batch_size) == (1400, 128, 64)
    s = args(env="walker_walk", preset="small", n_envs=8)
    assert (s.n_envs, s.num_train_steps, s.max_feedback, s.reward_batch, s.hidden_dim) == (8, 960_000, 180, 20, 256)
    assert (s.num_interact, s.eval_frequency, w.eval_frequency) == (48_000, 32_000, 10_000)


def test_the_session_schedule_by_hand():
    a = args(n_envs=6, n_steps=100, num_unsup_steps=6000, num_train_steps=24000, max_feedback=20, reward_batch=5)
    a = dataclasses.replace(a, num_interact=6000)
    assert pp.session_schedule(a, 1000) == [(6000, 5), (12000, 5), (18000, 5)]  # none at the last timestep
    assert pp.session_schedule(dataclasses.replace(a, num_interact=7000), 1000) == [(6000, 5), (18000, 5)]
    assert pp.session_schedule(dataclasses.replace(a, max_feedback=12), 1000) == [(6000, 5), (12000, 5), (18000, 2)]
    assert pp.first_session(dataclasses.replace(a, num_unsup_steps=6500)) == 6600  # the next rollout boundary
    assert pp.session_schedule(dataclasses.replace(a, num_unsup_steps=6500), 1000) == [(6600, 5), (18000, 5)]


def test_gae_against_the_sum_of_discounted_td_errors():
    a = args(n_envs=3, n_steps=7, discount=0.9, gae_lambda=0.8)
    ro, g = pp.Rollout(a, 2, 1, torch.device("cpu")), torch.Generator().manual_seed(0)
    start = torch.zeros(7, 3)
    start[0], start[3, 1], start[5, 2] = 1, 1, 1
    for t in range(7):
        ro.add(
            torch.zeros(3, 2),
            torch.zeros(3, 1),
            torch.rand(3, generator=g),
            start[t],
            torch.rand(3, generator=g),
            torch.zeros(3),
        )
    last_value, last_start = torch.tensor([0.5, -1.0, 2.0]), torch.tensor([0.0, 1.0, 0.0])
    ro.finish(last_value, last_start)
    r, v = ro.reward.double().numpy(), ro.values.double().numpy()
    v_next = np.vstack([v[1:], last_value.numpy()[None]])
    live = 1 - np.vstack([start[1:].numpy(), last_start.numpy()[None]])  # 0 where the next obs starts an episode
    delta = r + 0.9 * live * v_next - v
    expected = np.zeros((7, 3))
    for t in range(7):
        for e in range(3):
            weight = 1.0
            for k in range(t, 7):
                expected[t, e] += weight * delta[k, e]
                if not live[k, e]:
                    break
                weight *= 0.9 * 0.8
    assert np.allclose(ro.adv.numpy(), expected, atol=1e-5)
    assert np.allclose(ro.ret.numpy(), expected + v, atol=1e-5)


@pytest.mark.parametrize("sde", [True, False])
def test_the_action_and_its_log_probability(sde):
    a = args(n_envs=4, hidden_dim=8, num_layers=2, use_sde=sde, log_std_init=-0.5)
    torch.manual_seed(0)
    agent = pp.PPO(3, 2, a, torch.device("cpu"))
    with torch.no_grad():
        agent.policy.log_std.add_(0.1 * torch.randn_like(agent.policy.log_std))
    agent.reset_noise()
    obs = torch.randn(4, 3)
    action, value, logp = agent.step(obs)
    with torch.no_grad():
        latent = agent.policy.pi(obs).double().numpy()
        mean = agent.policy.mean(agent.policy.pi(obs)).double().numpy()
        std_param = agent.policy.log_std.exp().double().numpy()
        assert np.allclose(value.numpy(), agent.policy.value(agent.policy.vf(obs)).squeeze(-1).numpy())
    if sde:  # gSDE: a per-env noise matrix times the policy features; variance features^2 @ std^2
        noise = agent.noise.double().numpy()
        assert np.allclose(action.numpy(), mean + np.einsum("eh,eha->ea", latent, noise), atol=1e-5)
        sigma = np.sqrt(latent**2 @ std_param**2 + 1e-6)
    else:
        sigma = np.broadcast_to(std_param, mean.shape)
    x = action.double().numpy()
    expected = (-0.5 * ((x - mean) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)).sum(-1)
    assert np.allclose(logp.numpy(), expected, atol=1e-4)
    _, entropy, _ = agent.policy.evaluate(obs, action)
    assert np.allclose(entropy.detach().numpy(), (0.5 + 0.5 * np.log(2 * np.pi) + np.log(sigma)).sum(-1), atol=1e-4)
    with torch.no_grad():  # the evaluation's action: the mean at the normalised observation, clipped
        seen = torch.from_numpy(agent.obs_norm(obs[:1].numpy()))
        expected = agent.policy.mean(agent.policy.pi(seen))[0].clamp(-1, 1).numpy()
    assert np.allclose(agent.act(obs[0].numpy(), True), expected)
    with torch.no_grad():
        agent.policy.mean.weight.mul_(1e4)  # means far outside the action range: the evaluation clips them
    assert np.abs(agent.act(obs[0].numpy(), True)).max() == 1.0


def test_the_observation_normaliser_is_the_running_mean_and_variance_of_every_row():
    rng = np.random.default_rng(0)
    norm = pp.ObsNormaliser(3, enabled=True)
    rows = [rng.normal(2.0, 3.0, size=(n, 3)) for n in (5, 1, 17, 8)]
    for x in rows:
        norm.update(x)
    every = np.concatenate(rows)
    assert np.allclose(norm.mean, every.mean(0), rtol=1e-4) and np.allclose(norm.var, every.var(0), rtol=1e-4)
    x = np.array([[2.0, 100.0, -100.0]])
    expected = np.clip((x - norm.mean) / np.sqrt(norm.var + 1e-8), -10, 10)
    assert np.allclose(norm(x), expected) and norm(x)[0, 1] == 10.0 and norm(x)[0, 2] == -10.0
    assert np.array_equal(pp.ObsNormaliser(3, enabled=False)(x), x.astype(np.float32))


def test_the_ppo_losses_are_the_clipped_surrogate_and_the_value_error():
    a = args(n_envs=2, n_steps=8, hidden_dim=8, num_layers=1, batch_size=16, use_sde=False)
    torch.manual_seed(1)
    agent, ro = pp.PPO(3, 2, a, torch.device("cpu")), pp.Rollout(a, 3, 2, torch.device("cpu"))
    for t in range(8):
        obs = torch.randn(2, 3)
        action, value, logp = agent.step(obs)
        ro.add(obs, action, torch.randn(2), torch.zeros(2), value, logp + 0.3 * torch.randn(2))  # ratios away from 1
    ro.finish(torch.zeros(2), torch.zeros(2))
    obs, act, logp_old, adv, ret = (x.double() for x in ro.flat())
    with torch.no_grad():
        logp, _, value = agent.policy.evaluate(*ro.flat()[:2])
    ratio = np.exp(logp.double().numpy() - logp_old.numpy())
    z = (adv.numpy() - adv.numpy().mean()) / (adv.numpy().std(ddof=1) + 1e-8)
    clip = 0.1
    expected = -np.minimum(z * ratio, z * np.clip(ratio, 1 - clip, 1 + clip)).mean()
    out = agent.update(ro, clip, 1, np.random.default_rng(0))  # one minibatch of all 16: the losses before the step
    assert np.isclose(out["policy_loss"].item(), expected, atol=1e-5)
    assert np.isclose(out["value_loss"].item(), ((ret.numpy() - value.double().numpy()) ** 2).mean(), atol=1e-4)
    assert np.isclose(out["clip_fraction"].item(), (np.abs(ratio - 1) > clip).mean())


def command(out, *extra) -> list:
    return [sys.executable, str(ROOT / "pref_ppo.py"), "--seed", "3", *argv(TINY), "--output-dir", str(out), *extra]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--num-train-steps", "17000"], "not a whole number of rollouts"),
        (["--num-unsup-steps", "3000"], "comes before the first episodes end"),
        (["--precision", "bf16"], "fp32 and eager mode only"),
        (["--n-envs", "5"], "--top-k 5 needs more than 5 states"),
        (["--gae-lambda", "1.5"], "--gae-lambda must be in [0, 1]"),
    ],
)
def test_bad_flags_fail_in_one_line_before_anything_runs(tmp_path, flags, message):
    proc = subprocess.run(command(tmp_path, *flags), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "walker_walk").exists()


def run_dir(out, budget: int = 10):
    return out / "walker_walk" / "pref_ppo" / f"feedback{budget}" / "seed3"


@pytest.mark.slow
def test_a_run_killed_twice_and_resumed_ends_as_the_uninterrupted_run(tmp_path):
    whole = subprocess.run(command(tmp_path / "whole"), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-3000:]
    sessions = read_csv(run_dir(tmp_path / "whole") / "sessions.csv")
    assert [(int(r["step"]), int(r["queries"])) for r in sessions] == [(6000, 5), (12000, 5)]
    train = read_csv(run_dir(tmp_path / "whole") / "train.csv")
    assert [int(r["step"]) for r in train] == [6000, 12000, 18000] and [int(r["episode"]) for r in train] == [6, 12, 18]
    # stopped by its progress, not by the clock (a fast machine ran the resumed 5k steps inside 5 s): a SIGTERM
    # between the two sessions, then a SIGKILL of the resumed run after the second, before its end
    cut = tmp_path / "cut"
    status, err = interrupt(cut, signal.SIGTERM, 0.0, cmd=command(cut), ready=first_session_logged(run_dir(cut)))
    assert status == 75 and "checkpoint written" in err, err[-3000:]
    status, err = interrupt(cut, signal.SIGKILL, 0.0, cmd=command(cut), ready=first_session_logged(run_dir(cut), 2))
    assert status == -signal.SIGKILL and "resuming" in err, (status, err[-3000:])
    last = subprocess.run(command(cut), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert last.returncode == 0 and "resuming" in last.stderr, last.stderr[-3000:]
    assert_same_run(run_dir(cut), run_dir(tmp_path / "whole"), parts=("policy", "reward_model"))
    # the learning benchmark scores the reward model on pairs normalised as the run's model read them
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import learning

    done = run_dir(tmp_path / "whole")
    stats = torch.load(done / "model_final.pt")["obs_norm"]
    sa = np.random.default_rng(0).normal(size=(2, 3, 24 + 6)).astype(np.float32)
    test = learning.seen_by_pref_ppo(done, pp.Queries(sa, sa + 1, None, None, None, None))
    scale = np.sqrt(stats["var"].numpy() + 1e-8)
    assert np.allclose(test.sa1[..., :24], np.clip((sa[..., :24] - stats["mean"].numpy()) / scale, -10, 10), atol=1e-5)
    assert np.array_equal(test.sa2[..., 24:], sa[..., 24:] + 1)


@pytest.mark.slow
def test_king_of_the_hill_feedback_runs_on_pref_ppo(tmp_path):
    proc = subprocess.run(
        command(tmp_path, "--feedback-mode", "king"), cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = read_csv(run_dir(tmp_path) / "sessions.csv")
    assert [int(r["labeled"]) for r in rows] == [5, 5]
    assert all(0 <= int(r["inferred"]) <= 5 for r in rows) and sum(int(r["inferred"]) for r in rows) > 0


@pytest.mark.slow
def test_a_person_labels_pref_ppo_over_the_page(tmp_path):
    from test_human import HumanRun

    flags = argv({**TINY, "--max-feedback": "6", "--reward-batch": "3", "--num-train-steps": "12000"})
    run = HumanRun(tmp_path, base=flags, script="pref_ppo.py")
    run.answer(1, ["left", "right", "equal"])
    assert run.wait() == 0, "".join(run.stderr)[-3000:]
    out = tmp_path / "walker_walk" / "pref_ppo" / "feedback6" / "seed7"
    assert [int(r["labeled"]) for r in read_csv(out / "sessions.csv")] == [3]
    assert (out / "labels.jsonl").read_text().count("\n") == 3


def test_the_sweep_runs_pref_ppo_with_its_budget():
    proc = run_script("scripts/sweep.py", "list", "--variants", "pref_ppo", "--budgets", "180", "--seeds", "2")
    log, cmd = proc.stdout.strip().split("\t")
    assert (
        cmd.split()[:2] == ["python", "pref_ppo.py"] and "--max-feedback 180" in cmd and "pref_ppo_feedback180" in log
    )
