"""Throughput of each PEBBLE phase at the paper configuration, side by side in one run.

    python benchmarks/throughput.py                      # walker_walk and quadruped_walk, fp32 and bf16
    python benchmarks/throughput.py --envs walker_walk --reps 5 --out bench-out/throughput.md

Phases: env step, acting, r_hat per step, SAC phase step (minibatch + update + act + env step + r_hat +
buffer writes), pre-training step (the same with the k-NN intrinsic reward over 10k stored states), and a
feedback session (uniform sampling of reward_batch pairs, reward training epoch over 1000 labels, relabelling
of a full 1M buffer). The reference is a bare fp32 SAC update of the same networks written independently
below (plain MLPs, default Adam), timed interleaved with ours so machine noise hits both alike.
A separate process measures the peak memory of a quadruped_walk run with a 1M-transition buffer.
"""

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

import pebble_uniform as pu  # noqa: E402
from common.env import DMCEnv  # noqa: E402
from common.teacher import Teacher  # noqa: E402

CPU = torch.device("cpu")


class BareSAC:
    """The textbook SAC update of the same sizes, no tricks: the yardstick for our update."""

    def __init__(self, obs_dim, act_dim, hidden, depth, lr=5e-4):
        def net(i, o):
            layers = []
            for _ in range(depth):
                layers += [nn.Linear(i, hidden), nn.ReLU()]
                i = hidden
            return nn.Sequential(*layers, nn.Linear(i, o))

        self.actor, self.q1, self.q2 = net(obs_dim, 2 * act_dim), net(obs_dim + act_dim, 1), net(obs_dim + act_dim, 1)
        self.q1t, self.q2t = net(obs_dim + act_dim, 1), net(obs_dim + act_dim, 1)
        self.q1t.load_state_dict(self.q1.state_dict())
        self.q2t.load_state_dict(self.q2.state_dict())
        self.log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.opt_q = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=lr)
        self.opt_t = torch.optim.Adam([self.log_alpha], lr=1e-4)
        self.target_entropy, self.calls = -act_dim, 0

    def _pi(self, o):
        mu, raw = self.actor(o).chunk(2, -1)
        std = (-5 + 3.5 * (torch.tanh(raw) + 1)).exp()
        dist = torch.distributions.Normal(mu, std)
        u = dist.rsample()
        a = torch.tanh(u)
        return a, (dist.log_prob(u) - torch.log(1 - a.pow(2) + 1e-6)).sum(-1, keepdim=True)

    def update(self, o, a, r, o2, nd):
        with torch.no_grad():
            a2, lp2 = self._pi(o2)
            x2 = torch.cat([o2, a2], -1)
            y = r + 0.99 * nd * (torch.min(self.q1t(x2), self.q2t(x2)) - self.log_alpha.exp() * lp2)
        x = torch.cat([o, a], -1)
        lq = ((self.q1(x) - y) ** 2).mean() + ((self.q2(x) - y) ** 2).mean()
        self.opt_q.zero_grad()
        lq.backward()
        self.opt_q.step()
        an, lp = self._pi(o)
        xn = torch.cat([o, an], -1)
        la = (self.log_alpha.exp().detach() * lp - torch.min(self.q1(xn), self.q2(xn))).mean()
        self.opt_a.zero_grad()
        la.backward()
        self.opt_a.step()
        lt = (self.log_alpha.exp() * (-lp.detach() - self.target_entropy)).mean()
        self.opt_t.zero_grad()
        lt.backward()
        self.opt_t.step()
        self.calls += 1
        if self.calls % 2 == 0:
            with torch.no_grad():
                for net, tgt in ((self.q1, self.q1t), (self.q2, self.q2t)):
                    for p, pt in zip(net.parameters(), tgt.parameters()):
                        pt.mul_(0.995).add_(0.005 * p)
        return lq.item()


def timed(fn, reps, warmup=2):
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def interleaved(fns: dict, reps: int, warmup: int = 2) -> dict:
    """Median seconds per call of each function, timed round-robin."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def fill_buffer(buf, n, rng):
    """Fills n transitions at once (the benchmark does not need real dynamics in the buffer)."""
    obs_dim, act_dim = buf.obs.shape[1], buf.act.shape[1]
    for s in range(0, n, 100_000):
        e = min(s + 100_000, n)
        buf.obs[s:e] = torch.from_numpy(rng.normal(size=(e - s, obs_dim)).astype(np.float32))
        buf.next_obs[s:e] = buf.obs[s:e]
        buf.act[s:e] = torch.from_numpy(rng.uniform(-1, 1, size=(e - s, act_dim)).astype(np.float32))
    buf.size, buf.idx = n, n % buf.capacity


def bench_env(env_name: str, reps: int) -> list:
    rows = []
    rng = np.random.default_rng(0)
    env = DMCEnv(env_name, 0)
    obs_dim, act_dim = env.obs_dim, env.act_dim
    env.reset()
    n = 2000
    t = time.perf_counter()
    for i in range(n):
        if env.step(rng.uniform(-1, 1, act_dim).astype(np.float32))[2]:
            env.reset()
    env_step = (time.perf_counter() - t) / n
    rows.append((env_name, "env step (random actions)", env_step, None))

    results = {}
    for precision in ("fp32", "bf16"):
        args = pu.resolve(pu.Args(env=env_name, precision=precision))
        torch.manual_seed(0)
        agent = pu.SAC(obs_dim, act_dim, args, CPU)
        model = pu.RewardEnsemble(obs_dim + act_dim, args, CPU)
        buf = pu.ReplayBuffer(200_000, obs_dim, act_dim, CPU)
        fill_buffer(buf, 200_000, rng)
        pre_buf = pu.ReplayBuffer(10_000, obs_dim, act_dim, CPU)
        fill_buffer(pre_buf, 10_000, rng)
        stats = pu.RunningStd(CPU, True)
        obs = env.reset()
        pool = pu.QueryPool(100, env.episode_length, obs_dim, act_dim)
        state = {"obs": obs, "step": 0}

        def per_step_extras(a):
            next_obs, r, done = env.step(a)
            sa = torch.as_tensor(np.concatenate([state["obs"], a]))
            r_hat = model.predict(sa.unsqueeze(0)).item()
            pool.add(state["obs"], a, r, done)
            buf.add(state["obs"], a, r_hat, next_obs, 1.0)
            state["obs"] = env.reset() if done else next_obs

        def sac_phase_step():
            a = agent.act(state["obs"], deterministic=False)
            agent.update(*buf.sample(args.batch_size, rng), update_target=state["step"] % 2 == 0)
            per_step_extras(a)
            state["step"] += 1

        def pretrain_step():
            a = agent.act(state["obs"], deterministic=False)
            pu.pretrain_update(agent, pre_buf, stats, args, rng, update_target=state["step"] % 2 == 0)
            per_step_extras(a)
            state["step"] += 1

        fns = {
            "sac": sac_phase_step,
            "pretrain": pretrain_step,
            "act": lambda: agent.act(state["obs"], deterministic=False),
            "r_hat": lambda: model.predict(torch.zeros(1, obs_dim + act_dim)).item(),
        }
        if precision == "fp32":
            bare = BareSAC(obs_dim, act_dim, args.hidden_dim, args.hidden_depth)
            fns["bare"] = lambda: bare.update(*buf.sample(args.batch_size, rng))
            fns["update"] = lambda: float(
                agent.update(*buf.sample(args.batch_size, rng), update_target=True)["critic_loss"]
            )
        results[precision] = interleaved(fns, reps)
        for _ in range(1000):  # fill the query pool with one real episode at least
            per_step_extras(rng.uniform(-1, 1, act_dim).astype(np.float32))
        while pool.complete < 1:
            per_step_extras(rng.uniform(-1, 1, act_dim).astype(np.float32))
        pool.complete = pool.slots - 1  # pretend the pool is full (100 episodes): sampling cost does not depend on it

        def session_sampling():
            q = pu.sample_uniform(pool, args.reward_batch, args, rng)
            Teacher().label(q.r1, q.r2, rng)

        prefs = pu.PreferenceBuffer(1000, args.segment, obs_dim + act_dim, CPU)
        prefs.add(
            rng.normal(size=(1000, args.segment, obs_dim + act_dim)).astype(np.float32),
            rng.normal(size=(1000, args.segment, obs_dim + act_dim)).astype(np.float32),
            rng.integers(0, 2, 1000),
        )
        big = pu.ReplayBuffer(1_000_000, obs_dim, act_dim, CPU)
        fill_buffer(big, 1_000_000, rng)
        relabel = statistics.median(timed(lambda: big.relabel(model), 2, 1))
        big = None  # free the 1M buffer before the next precision
        results[precision].update(
            sampling=statistics.median(timed(session_sampling, reps)),
            reward_epoch=statistics.median(
                timed(lambda: pu.train_reward_epoch(model, prefs, rng), max(2, reps // 3), 1)
            ),
            relabel=relabel,
        )

    f, b = results["fp32"], results["bf16"]
    bare = f["bare"]
    rows += [
        (env_name, "acting, stochastic, batch 1", f["act"], b["act"]),
        (env_name, "r_hat per env step, batch 1", f["r_hat"], b["r_hat"]),
        (env_name, "bare fp32 SAC update (reference)", bare, None),
        (env_name, "our SAC update alone", f["update"], None),
        (env_name, "SAC phase, one env step", f["sac"], b["sac"]),
        (env_name, "pre-training, one env step (k-NN over 10k)", f["pretrain"], b["pretrain"]),
        (env_name, "session: sample 100 pairs + teacher", f["sampling"], b["sampling"]),
        (env_name, "session: reward epoch over 1000 labels", f["reward_epoch"], b["reward_epoch"]),
        (env_name, "session: relabel 1M transitions", f["relabel"], b["relabel"]),
    ]
    return rows, {
        "sac_ratio": f["sac"] / bare,
        "pretrain_ratio": f["pretrain"] / bare,
        "update_ratio": f["update"] / bare,
        "sac_ratio_bf16": b["sac"] / bare,
        "relabel_1m_s": f["relabel"],
    }


def peak_memory(env_name: str, capacity: int) -> float:
    """Peak RSS (GiB) of the objects of a run with a full buffer, a full query pool and 2000 labels."""
    rng = np.random.default_rng(0)
    env = DMCEnv(env_name, 0)
    args = pu.resolve(pu.Args(env=env_name, max_feedback=2000))
    od, ad = env.obs_dim, env.act_dim
    agent = pu.SAC(od, ad, args, CPU)
    model = pu.RewardEnsemble(od + ad, args, CPU)
    buf = pu.ReplayBuffer(capacity, od, ad, CPU)
    fill_buffer(buf, capacity, rng)
    pool = pu.QueryPool(100, env.episode_length, od, ad)
    pool.inputs[:] = 1.0  # touch every page
    prefs = pu.PreferenceBuffer(args.max_feedback, args.segment, od + ad, CPU)
    prefs.seg1.fill_(1.0)
    prefs.seg2.fill_(1.0)
    buf.relabel(model)
    for _ in range(3):
        agent.update(*buf.sample(args.batch_size, rng), update_target=True)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def duration(t) -> str:
    """A measured time per operation as ms and a rate, or seconds; blank where not measured."""
    if t is None:
        return ""
    return f"{t * 1e3:.1f} ms ({1 / t:,.0f}/s)" if t < 1 else f"{t:.2f} s"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["walker_walk", "quadruped_walk"])
    p.add_argument("--reps", type=int, default=9, help="timed repetitions per phase (median reported)")
    p.add_argument("--out", type=Path, help="also write the Markdown table here (and a .json beside it)")
    p.add_argument("--memory-only", metavar="ENV", help=argparse.SUPPRESS)
    opts = p.parse_args()
    if opts.memory_only:
        print(json.dumps({"peak_gib": peak_memory(opts.memory_only, 1_000_000)}))
        return
    lines = [
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, hidden 1024x2, batch 1024",
        "",
        "| env | phase | fp32 | bf16 |",
        "|---|---|---|---|",
    ]
    summary = {}
    for env_name in opts.envs:
        rows, ratios = bench_env(env_name, opts.reps)
        summary[env_name] = ratios
        for env, phase, t32, t16 in rows:
            lines.append(f"| {env} | {phase} | {duration(t32)} | {duration(t16)} |")
        proc = subprocess.run([sys.executable, __file__, "--memory-only", env_name], capture_output=True, text=True)
        summary[env_name]["peak_gib_1m"] = json.loads(proc.stdout.strip().splitlines()[-1])["peak_gib"]
    lines += [
        "",
        "| env | SAC phase / bare update | pre-training / bare | our update / bare | SAC phase bf16 / bare fp32 "
        "| relabel 1M (fp32) | peak memory, 1M buffer |",
        "|---|---|---|---|---|---|---|",
    ]
    for env, s in summary.items():
        lines.append(
            f"| {env} | {s['sac_ratio']:.2f}x | {s['pretrain_ratio']:.2f}x | {s['update_ratio']:.2f}x | "
            f"{s['sac_ratio_bf16']:.2f}x | {s['relabel_1m_s']:.2f} s | {s['peak_gib_1m']:.2f} GiB |"
        )
    text = "\n".join(lines)
    print(text)
    if opts.out:
        opts.out.parent.mkdir(parents=True, exist_ok=True)
        opts.out.write_text(text + "\n")
        opts.out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
