"""Throughput of each PEBBLE phase at the paper configuration, side by side in one run, on the CPU or a GPU.

    python benchmarks/throughput.py                      # walker_walk and quadruped_walk, fp32 and bf16
    python benchmarks/throughput.py --envs walker_walk --reps 5 --out bench-out/throughput.md
    python benchmarks/throughput.py --envs walker_walk --skip-phases --share 1 2 4   # compile and sharing only
    python benchmarks/throughput.py --preset small --threads 1 --out bench-out/floors.md  # each phase beside its floor
    python benchmarks/throughput.py --preset small --crawl --envs quadruped_walk      # threads beside a busy core

--preset: every phase of a run at that preset (SAC step, update, pre-training step and its k-NN, acting, r_hat,
env step, an evaluation episode, a session's sampling, reward epoch and relabelling) beside its floor: the same
matrix products timed bare on the same thread, interleaved with it (benchmarks/floor.py); then a torch.profiler
breakdown of the SAC-phase step and the eager/compile table at that preset. --crawl: SAC updates/s on one thread,
on every core and on the scripts' default thread count, alone and beside a process that keeps one core busy.

Phases: env step, acting, r_hat per step, SAC phase step (minibatch + update + act + env step + r_hat +
buffer writes), pre-training step (the same with the k-NN intrinsic reward over 10k stored states), and a
feedback session (uniform sampling of reward_batch pairs, reward training epoch over 1000 labels, relabelling
of a full 1M buffer). The reference is a bare fp32 SAC update of the same networks written independently
below (plain MLPs, default Adam), timed interleaved with ours so machine noise hits both alike.
A separate process measures the peak memory of a quadruped_walk run with a 1M-transition buffer.
Then the SAC phase and pre-training step eager, with --compile and (on CUDA) with --compile --cudagraphs,
interleaved; and, with --share (default 1 2 4 on CUDA), the aggregate env steps/s of that many runs started
together on the device, as a seed sweep with --jobs-per-gpu runs them. On a GPU every timed call ends with a
device synchronisation."""

import argparse
import csv
import json
import math
import os
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

import pebble_uniform as pu  # noqa: E402
import common  # noqa: E402
from common import speed, threads  # noqa: E402
from common.env import DMCEnv, evaluate  # noqa: E402
from common.teacher import Teacher  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
import floor  # noqa: E402

CPU = torch.device("cpu")


class BareSAC:
    """The textbook SAC update of the same sizes, no tricks: the yardstick for our update."""

    def __init__(self, obs_dim, act_dim, hidden, depth, device, lr=5e-4):
        def net(i, o):
            layers = []
            for _ in range(depth):
                layers += [nn.Linear(i, hidden), nn.ReLU()]
                i = hidden
            return nn.Sequential(*layers, nn.Linear(i, o))

        self.actor, self.q1, self.q2 = net(obs_dim, 2 * act_dim), net(obs_dim + act_dim, 1), net(obs_dim + act_dim, 1)
        self.q1t, self.q2t = net(obs_dim + act_dim, 1), net(obs_dim + act_dim, 1)
        for m in (self.actor, self.q1, self.q2, self.q1t, self.q2t):
            m.to(device)
        self.q1t.load_state_dict(self.q1.state_dict())
        self.q2t.load_state_dict(self.q2.state_dict())
        self.log_alpha = torch.tensor(math.log(0.1), device=device, requires_grad=True)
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
        return lq.detach()


def sync(device: torch.device) -> None:
    """Waits for the device's queued work: a GPU step is only timed once it has run."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, reps, device=CPU, warmup=2):
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        out.append(time.perf_counter() - t)
    return out


def interleaved(fns: dict, reps: int, device=CPU, warmup: int = 2) -> dict:
    """Median seconds per call of each function, timed round-robin."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            sync(device)
            t = time.perf_counter()
            fn()
            sync(device)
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


def workload(env_name: str, args, device: torch.device, rng) -> SimpleNamespace:
    """A run's objects at args' configuration (a 200k replay buffer, 10k states for the k-NN) and one env step of
    each phase as the loop takes it: act, update, env step, r_hat and the writes into the buffer and pool."""
    env = DMCEnv(env_name, 0)
    od, ad = env.obs_dim, env.act_dim
    torch.manual_seed(0)
    w = SimpleNamespace(env=env, args=args, step=0, obs=env.reset())
    w.agent, w.model = pu.SAC(od, ad, args, device), pu.RewardEnsemble(od + ad, args, device)
    speed.apply(args, w.agent, w.model)  # as main() does: the fast kernels, --compile
    w.buf, w.pre_buf = pu.ReplayBuffer(200_000, od, ad, device), pu.ReplayBuffer(10_000, od, ad, device)
    fill_buffer(w.buf, 200_000, rng)
    fill_buffer(w.pre_buf, 10_000, rng)
    w.stats = pu.RunningStd(device, True)
    w.pool = pu.QueryPool(100, env.episode_length, od, ad)

    def extras(a):  # the loop's per-step work after the update, as main() does it (r_hat stays on the device)
        next_obs, r, done = env.step(a)
        r_hat = w.model.predict(pu.to_device(np.concatenate([w.obs, a]), device).unsqueeze(0))[0]
        w.pool.add(w.obs, a, r, done)
        w.buf.add(w.obs, a, r_hat, next_obs, 1.0)
        w.obs = env.reset() if done else next_obs

    def sac():
        a = w.agent.act(w.obs, deterministic=False)
        w.agent.update(*w.buf.sample(args.batch_size, rng), update_target=w.step % 2 == 0)
        extras(a)
        w.step += 1

    def pretrain():
        a = w.agent.act(w.obs, deterministic=False)
        pu.pretrain_update(w.agent, w.pre_buf, w.stats, args, rng, update_target=w.step % 2 == 0)
        extras(a)
        w.step += 1

    w.extras, w.sac, w.pretrain = extras, sac, pretrain
    return w


def bench_env(env_name: str, reps: int, device: torch.device) -> tuple:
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
        w = workload(env_name, pu.resolve(pu.Args(env=env_name, precision=precision)), device, rng)
        args, model = w.args, w.model
        fns = {
            "sac": w.sac,
            "pretrain": w.pretrain,
            "act": lambda: w.agent.act(w.obs, deterministic=False),
            "r_hat": lambda: model.predict(torch.zeros(1, obs_dim + act_dim, device=device)),
        }
        if precision == "fp32":
            bare = BareSAC(obs_dim, act_dim, args.hidden_dim, args.hidden_depth, device)
            fns["bare"] = lambda: bare.update(*w.buf.sample(args.batch_size, rng))
            fns["update"] = lambda: w.agent.update(*w.buf.sample(args.batch_size, rng), update_target=True)
        results[precision] = interleaved(fns, reps, device)
        for _ in range(1000):  # fill the query pool with one real episode at least
            w.extras(rng.uniform(-1, 1, act_dim).astype(np.float32))
        while w.pool.complete < 1:
            w.extras(rng.uniform(-1, 1, act_dim).astype(np.float32))
        # pretend the pool is full (100 episodes): sampling cost does not depend on it
        w.pool.complete = w.pool.slots - 1

        def session_sampling():
            q = pu.sample_uniform(w.pool, args.reward_batch, args, rng)
            Teacher().label(q.r1, q.r2, rng)

        prefs = pu.PreferenceBuffer(1000, args.segment, obs_dim + act_dim, device)
        prefs.add(
            rng.normal(size=(1000, args.segment, obs_dim + act_dim)).astype(np.float32),
            rng.normal(size=(1000, args.segment, obs_dim + act_dim)).astype(np.float32),
            rng.integers(0, 2, 1000),
        )
        big = pu.ReplayBuffer(1_000_000, obs_dim, act_dim, device)
        fill_buffer(big, 1_000_000, rng)
        relabel = statistics.median(timed(lambda: big.relabel(model), 2, device, 1))
        big = None  # free the 1M buffer before the next precision
        results[precision].update(
            sampling=statistics.median(timed(session_sampling, reps, device)),
            reward_epoch=statistics.median(
                timed(lambda: pu.train_reward_epoch(model, prefs, rng), max(2, reps // 3), device, 1)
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


def bench_modes(env_name: str, reps: int, device: torch.device, preset: str = "paper") -> dict:
    """Seconds per env step of the SAC phase and of pre-training, fp32, eager against --compile (and, on CUDA,
    --compile --cudagraphs), interleaved in one run; the first calls, which compile, are warm-up."""
    rng = np.random.default_rng(0)
    modes = {"eager": {}, "compile": dict(compile=True)}
    if device.type == "cuda":
        modes["cudagraphs"] = dict(compile=True, cudagraphs=True)
    args = {m: pu.resolve(pu.Args(env=env_name, preset=preset, **flags)) for m, flags in modes.items()}
    ws = {m: workload(env_name, a, device, rng) for m, a in args.items()}
    t = time.perf_counter()
    for w in ws.values():
        w.sac(), w.pretrain()
    warm = time.perf_counter() - t
    fns = {(m, phase): getattr(w, phase) for m, w in ws.items() for phase in ("sac", "pretrain")}
    return dict(times=interleaved(fns, reps, device, warmup=3), first_calls_s=warm)


def share(n_runs: int, flags: list, device: torch.device, out: Path) -> dict:
    """Aggregate env steps/s of n_runs runs started together on one device (a seed sweep with --jobs-per-gpu):
    each run's steps/s over its last episode, when all of them are in the SAC phase, summed."""
    threads = max(1, (os.cpu_count() or 1) // n_runs) if device.type == "cpu" else 0
    procs = []
    for i in range(n_runs):
        cmd = [sys.executable, str(ROOT / "pebble_uniform.py"), "--seed", str(i + 1), *flags]
        cmd += ["--num-threads", str(threads), "--output-dir", str(out / f"share{n_runs}"), "--overwrite"]
        cmd += [] if device.type == "cuda" else ["--no-cuda"]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    sps = []
    for proc in procs:
        _, err = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"a shared run failed: {err[-2000:]}")
    for train in sorted((out / f"share{n_runs}").rglob("train.csv")):
        with open(train) as f:
            sps.append(float(list(csv.DictReader(f))[-1]["sps"]))
    return dict(runs=n_runs, threads_each=threads, per_run=sps, aggregate=sum(sps))


def peak_memory(env_name: str, capacity: int, device: torch.device) -> float:
    """Peak memory (GiB) of the objects of a run with a full buffer, a full query pool and 2000 labels: the
    process's RSS on the CPU, the allocator's peak on a GPU."""
    rng = np.random.default_rng(0)
    env = DMCEnv(env_name, 0)
    args = pu.resolve(pu.Args(env=env_name, max_feedback=2000))
    od, ad = env.obs_dim, env.act_dim
    agent = pu.SAC(od, ad, args, device)
    model = pu.RewardEnsemble(od + ad, args, device)
    buf = pu.ReplayBuffer(capacity, od, ad, device)
    fill_buffer(buf, capacity, rng)
    pool = pu.QueryPool(100, env.episode_length, od, ad)
    pool.inputs[:] = 1.0  # touch every page
    prefs = pu.PreferenceBuffer(args.max_feedback, args.segment, od + ad, device)
    prefs.seg1.fill_(1.0)
    prefs.seg2.fill_(1.0)
    buf.relabel(model)
    for _ in range(3):
        agent.update(*buf.sample(args.batch_size, rng), update_target=True)
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


# ---------------------------------------------------------------------------------------------- floors (--preset)
def old_knn(x: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """The k-NN distance as the scripts computed it before 2026-12-22: torch.cdist, then topk over every distance."""
    return torch.cdist(x, ref).topk(k + 1, dim=1, largest=False).values[:, k]


def old_agent(obs_dim: int, act_dim: int, args, device: torch.device):
    """The SAC agent as the scripts made it before 2026-12-22: torch's own Adam step, ReLUs out of place."""
    agent = pu.SAC(obs_dim, act_dim, args, device)
    for net in (agent.actor, agent.critic, agent.critic_target):
        for m in net.modules():
            if isinstance(m, nn.ReLU):
                m.inplace = False
    fused = lambda params, lr: torch.optim.Adam(params, lr=lr, fused=True)  # noqa: E731
    agent.actor_opt, agent.critic_opt = (
        fused(agent.actor.parameters(), args.actor_lr),
        fused(agent.critic.parameters(), args.critic_lr),
    )
    agent.alpha_opt = fused([agent.log_alpha], args.alpha_lr)
    return agent


def phases(env_name: str, args, device: torch.device, rng) -> dict:
    """{name: one call} of each phase of a run at args' configuration, as the loop takes it."""
    w = workload(env_name, args, device, rng)
    od, ad = w.env.obs_dim, w.env.act_dim
    eval_env = DMCEnv(env_name, 1)
    states = w.pre_buf.obs[: w.pre_buf.size]
    batch = states[torch.from_numpy(rng.integers(0, len(states), args.batch_size))]
    big = pu.ReplayBuffer(args.replay_buffer_capacity, od, ad, device)
    fill_buffer(big, args.replay_buffer_capacity, rng)
    prefs = pu.PreferenceBuffer(args.max_feedback, args.segment, od + ad, device)
    shape = (args.max_feedback, args.segment, od + ad)
    prefs.add(*(rng.normal(size=shape).astype(np.float32) for _ in range(2)), rng.integers(0, 2, args.max_feedback))
    for _ in range(2 * w.env.episode_length):  # two real episodes in the query pool
        w.extras(rng.uniform(-1, 1, ad).astype(np.float32))

    def session_sampling():
        q = pu.sample_uniform(w.pool, args.reward_batch, args, rng)
        Teacher().label(q.r1, q.r2, rng)

    sa = torch.zeros(1, od + ad, device=device)
    before = old_agent(od, ad, args, device)
    return {
        "SAC phase, one env step": w.sac,
        "SAC update alone": lambda: w.agent.update(*w.buf.sample(args.batch_size, rng), update_target=True),
        "SAC update before: torch's Adam step, ReLU out of place": lambda: before.update(
            *w.buf.sample(args.batch_size, rng), update_target=True
        ),
        f"pre-training, one env step (k-NN over {len(states) // 1000}k states)": w.pretrain,
        f"k-NN over {len(states) // 1000}k states, batch {args.batch_size}": lambda: pu.knn_distance(
            batch, states, args.top_k
        ),
        "k-NN before: cdist, topk over every distance": lambda: old_knn(batch, states, args.top_k),
        "acting, stochastic, batch 1": lambda: w.agent.act(w.obs, deterministic=False),
        "r_hat per env step, batch 1": lambda: w.model.predict(sa),
        "env step (random actions)": lambda: w.env.step(rng.uniform(-1, 1, ad).astype(np.float32))[2] and w.env.reset(),
        "evaluation, one episode": lambda: evaluate(eval_env, w.agent, 1),
        f"session: sample {args.reward_batch} pairs + teacher": session_sampling,
        f"session: reward epoch over {args.max_feedback} labels": lambda: pu.train_reward_epoch(w.model, prefs, rng),
        f"session: relabel {args.replay_buffer_capacity // 1000}k transitions": lambda: big.relabel(w.model),
    }


def bench_floors(env_name: str, preset: str, reps: int, device: torch.device) -> list:
    """(phase, seconds, floor seconds or None, floor GFLOP) of every phase at the preset: each phase timed
    interleaved with its floor (benchmarks/floor.py: its matrix products alone), medians of reps."""
    rng = np.random.default_rng(0)
    args = pu.resolve(pu.Args(env=env_name, preset=preset))
    rows = []
    for name, fn in phases(env_name, args, device, rng).items():
        fn()  # warm: first calls allocate
        products = floor.record(fn)
        few = max(3, reps // 5) if name.startswith(("evaluation", "session: r")) else reps
        if not products:
            rows.append((name, statistics.median(timed(fn, few, device, 1)), None, 0.0))
            continue
        t = interleaved({"phase": fn, "floor": floor.replay(products, device)}, few, device, warmup=1)
        rows.append((name, t["phase"], t["floor"], floor.flops(products) / 1e9))
    return rows


def floors_table(env_name: str, preset: str, rows: list) -> list:
    lines = ["", f"{env_name}, --preset {preset}", ""]
    lines += [
        "| phase | time | floor: its matrix products alone | phase / floor | floor GFLOP/s |",
        "|---|---|---|---|---|",
    ]
    for name, t, f, gflop in rows:
        ratio = f"{t / f:.2f}x" if f else "-"
        rate = f"{gflop / f:.0f}" if f else "-"
        lines.append(f"| {name} | {duration(t)} | {duration(f) or 'no products'} | {ratio} | {rate} |")
    return lines


OPTIMISER = "update: optimiser (three fused Adam steps, zero_grad)"


def breakdown(env_name: str, preset: str, steps: int, device: torch.device) -> list:
    """The SAC phase's env step under torch.profiler, in parts: acting, sampling, the update's forward, backward and
    optimiser (each as its matrix products and the rest), env step with r_hat and the buffer writes, and what no
    profiled op accounts for (Python, the dispatcher). Milliseconds per step, profiled (the profiler adds its own)."""
    from torch.profiler import ProfilerActivity, profile, record_function

    rng = np.random.default_rng(0)
    args = pu.resolve(pu.Args(env=env_name, preset=preset))
    w = workload(env_name, args, device, rng)

    def step():
        with record_function("acting"):
            a = w.agent.act(w.obs, deterministic=False)
        with record_function("sampling"):
            batch = w.buf.sample(args.batch_size, rng)
        with record_function("update"):
            w.agent.update(*batch, update_target=w.step % 2 == 0)
        with record_function("env step, r_hat, buffer writes"):
            w.extras(a)
        w.step += 1

    for _ in range(5):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        with record_function("STEPS"):
            for _ in range(steps):
                step()
    events = prof.events()
    total = next(e for e in events if e.name == "STEPS").cpu_time_total
    parts = {}

    def add(key: str, us: float) -> None:
        parts[key] = parts.get(key, 0.0) + us

    def products(e) -> float:
        return (
            e.cpu_time_total
            if e.name in ("aten::mm", "aten::addmm", "aten::bmm")
            else sum(map(products, e.cpu_children))
        )

    for region in (e for e in events if e.name in ("acting", "sampling", "update", "env step, r_hat, buffer writes")):
        if region.name != "update":
            add(region.name, region.cpu_time_total)
            continue
        for child in region.cpu_children:
            if child.name.startswith("Optimizer"):
                add(OPTIMISER, child.cpu_time_total)
                continue
            kind = "backward" if "autograd" in child.name or "Backward" in child.name else "forward"
            gemm = products(child)
            add(f"update: {kind}, matrix products", gemm)
            add(f"update: {kind}, other ops", child.cpu_time_total - gemm)
        outside = region.cpu_time_total - sum(c.cpu_time_total for c in region.cpu_children)
        add("update: Python and dispatch between ops", outside)
    add("loop Python between the parts", total - sum(parts.values()))
    order = ["acting", "sampling"]
    order += [f"update: {k}, {m}" for k in ("forward", "backward") for m in ("matrix products", "other ops")]
    order += [OPTIMISER, "update: Python and dispatch between ops", "env step, r_hat, buffer writes"]
    lines = ["", f"{env_name}, --preset {preset}: one SAC-phase env step under torch.profiler, {steps} steps", ""]
    lines += ["| part | ms per step | share |", "|---|---|---|"]
    for key in order + ["loop Python between the parts"]:
        us = parts.get(key, 0.0) / steps
        lines.append(f"| {key} | {us / 1e3:.2f} | {100 * us * steps / total:.0f}% |")
    lines.append(f"| the step, profiled | {total / steps / 1e3:.2f} | 100% |")
    return lines + dispatch_floor(w, args, rng)


def dispatch_floor(w, args, rng) -> list:
    """What the SAC update's ops other than its products cost at the least: their count (aten ops dispatched, views
    included) times the time of the cheapest op there is (a one-element add), measured here."""
    update = lambda: w.agent.update(*w.buf.sample(args.batch_size, rng), update_target=True)  # noqa: E731
    rec = floor.recording(update)
    one = torch.ones(1)
    each = statistics.median(timed(lambda: [one.add_(1) for _ in range(100)], 9)) / 100
    others = rec.ops - len(rec.products)
    return [
        "",
        f"The SAC update dispatches {rec.ops} aten ops, {len(rec.products)} of them matrix products. The cheapest op "
        f"(an in-place add to a one-element tensor) costs {each * 1e6:.1f} us here, so the other {others} cost at "
        f"least {others * each * 1e3:.1f} ms per update whatever their size: eager PyTorch's floor above the products.",
    ]


BUSY_LOOP = "import time\nend = time.time() + {s}\nwhile time.time() < end: pass"


def update_rate(env_name: str, preset: str, seconds: float) -> float:
    """SAC updates per second at the preset over `seconds`, on the threads this process has."""
    rng = np.random.default_rng(0)
    args = pu.resolve(pu.Args(env=env_name, preset=preset))
    w = workload(env_name, args, CPU, rng)
    update = lambda: w.agent.update(*w.buf.sample(args.batch_size, rng), update_target=True)  # noqa: E731
    for _ in range(5):
        update()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        update()
        n += 1
    return n / (time.perf_counter() - start)


def crawl(env_name: str, preset: str, seconds: float) -> list:
    """SAC updates/s at the preset on 1 thread, on every core, and on the default (--num-threads 0, common.threads),
    alone and beside a process that keeps one core busy: each in a fresh process (torch's thread pool is made once)."""
    cores = os.cpu_count() or 1
    lines = ["", f"{env_name}, --preset {preset}: SAC updates/s, alone and beside one busy core", ""]
    lines += ["| threads | alone | beside a busy core | slowdown |", "|---|---|---|---|"]
    for label, count in (("1", 1), (str(cores), cores), ("default (--num-threads 0)", 0)):
        rates = []
        for neighbour in (False, True):
            busy = None
            if neighbour:
                code = BUSY_LOOP.format(s=seconds + 30)
                busy = subprocess.Popen([sys.executable, "-c", code])
                time.sleep(0.5)
            env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
            cmd = [sys.executable, __file__, "--update-rate", env_name, "--preset", preset, "--seconds", str(seconds)]
            proc = subprocess.run(cmd + ["--threads", str(count)], capture_output=True, text=True, env=env)
            if busy is not None:
                busy.kill()
                busy.wait()
            if proc.returncode != 0:
                raise SystemExit(f"the update-rate process failed: {proc.stderr[-2000:]}")
            got = json.loads(proc.stdout.strip().splitlines()[-1])
            rates.append(f"{got['rate']:.0f} on {got['threads']}")
        a, b = (float(r.split()[0]) for r in rates)
        lines.append(f"| {label} | {rates[0]} | {rates[1]} | {a / b:.1f}x |")
    return lines


def duration(t) -> str:
    """A measured time per operation as ms and a rate, or seconds; blank where not measured."""
    if t is None:
        return ""
    return f"{t * 1e3:.1f} ms ({1 / t:,.0f}/s)" if t < 1 else f"{t:.2f} s"


SHARE_FLAGS = (  # the paper configuration (walker_walk), one session at step 2000, the last episode all SAC phase
    "--env walker_walk --num-seed-steps 1000 --num-unsup-steps 1000 --num-train-steps 4000 --num-interact 100000 "
    "--max-feedback 100 --eval-frequency 4000 --num-eval-episodes 1 --checkpoint-every 100000 --progress-every 0"
)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["walker_walk", "quadruped_walk"])
    p.add_argument("--reps", type=int, default=9, help="timed repetitions per phase (median reported)")
    p.add_argument("--out", type=Path, help="also write the Markdown table here (and a .json beside it)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="default: cuda if seen")
    p.add_argument("--skip-phases", action="store_true", help="only the eager/compile table and the sharing runs")
    p.add_argument("--no-modes", action="store_true", help="leave out the eager / compile / cudagraphs table")
    p.add_argument(
        "--share",
        type=int,
        nargs="*",
        help="numbers of runs to start together on the device (default 1 2 4 on CUDA, none on the CPU)",
    )
    p.add_argument("--share-flags", default=SHARE_FLAGS, help="the shared runs' flags (default: %(default)s)")
    p.add_argument(
        "--preset",
        choices=["small", "paper"],
        help="each phase at this preset beside its floor (its matrix products alone), and the SAC step's breakdown",
    )
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: the scripts' default, common.threads)")
    p.add_argument("--crawl", action="store_true", help="with --preset: SAC updates/s alone and beside a busy core")
    p.add_argument("--seconds", type=float, default=10.0, help="--crawl: seconds each rate is measured over")
    p.add_argument("--memory-only", metavar="ENV", help=argparse.SUPPRESS)
    p.add_argument("--update-rate", metavar="ENV", help=argparse.SUPPRESS)
    opts = p.parse_args()
    device = torch.device(opts.device)
    torch.set_num_threads(threads.choose(opts.threads))
    if opts.update_rate:
        rate = update_rate(opts.update_rate, opts.preset or "small", opts.seconds)
        print(json.dumps({"rate": rate, "threads": torch.get_num_threads()}))
        return
    if opts.crawl:
        return write(
            [f"{common.cpu_kind()}, {os.cpu_count()} cores"]
            + crawl(opts.envs[0], opts.preset or "small", opts.seconds),
            opts.out,
        )
    if opts.memory_only:
        print(json.dumps({"peak_gib": peak_memory(opts.memory_only, 1_000_000, device)}))
        return
    if opts.preset:
        return write(floors(opts, device), opts.out)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    lines = [f"torch {torch.__version__}, {name}, hidden 1024x2, batch 1024"]
    summary = {}
    if not opts.skip_phases:
        lines += ["", "| env | phase | fp32 | bf16 |", "|---|---|---|---|"]
        for env_name in opts.envs:
            rows, ratios = bench_env(env_name, opts.reps, device)
            summary[env_name] = ratios
            for env, phase, t32, t16 in rows:
                lines.append(f"| {env} | {phase} | {duration(t32)} | {duration(t16)} |")
            cmd = [sys.executable, __file__, "--memory-only", env_name, "--device", opts.device]
            proc = subprocess.run(cmd, capture_output=True, text=True)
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
    if not opts.no_modes:
        lines += modes_table(opts.envs, opts.reps, device, "paper", summary)
    counts = opts.share if opts.share is not None else ([1, 2, 4] if device.type == "cuda" else [])
    if counts:
        lines += ["", f"Runs sharing the {device.type.upper()}: `{opts.share_flags}`", ""]
        lines += ["| runs | threads each | steps/s of each (last episode) | aggregate steps/s |", "|---|---|---|---|"]
        with tempfile.TemporaryDirectory() as tmp:
            for n in counts:
                r = share(n, shlex.split(opts.share_flags), device, Path(tmp))
                summary.setdefault("share", []).append(r)
                each = " / ".join(f"{x:.0f}" for x in r["per_run"])
                lines.append(f"| {n} | {r['threads_each'] or 'default'} | {each} | {r['aggregate']:.0f} |")
    write(lines, opts.out, summary)


def modes_table(envs: list, reps: int, device: torch.device, preset: str, summary: dict) -> list:
    """The SAC phase's and pre-training's env step, eager against --compile (and --cudagraphs on CUDA)."""
    lines = ["", "| env | phase (fp32, one env step) | eager | compile | cudagraphs | compile / eager |"]
    lines.append("|---|---|---|---|---|---|")
    for env_name in envs:
        m = bench_modes(env_name, reps, device, preset)
        summary.setdefault(env_name, {})["modes"] = {f"{k[0]} {k[1]}": v for k, v in m["times"].items()}
        summary[env_name]["first_calls_s"] = m["first_calls_s"]
        for phase, label in (("sac", "SAC phase"), ("pretrain", "pre-training")):
            t = {mode: m["times"].get((mode, phase)) for mode in ("eager", "compile", "cudagraphs")}
            lines.append(
                f"| {env_name} | {label} | {duration(t['eager'])} | {duration(t['compile'])} | "
                f"{duration(t['cudagraphs'])} | {t['compile'] / t['eager']:.2f}x |"
            )
        lines.append(f"| {env_name} | first calls of every mode (compilation) | {m['first_calls_s']:.0f} s | | | |")
    return lines


def floors(opts, device: torch.device) -> list:
    """The --preset report: per env the phases beside their floors, then the SAC step's breakdown."""
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{common.cpu_kind()}"
    lines = [f"torch {torch.__version__}, {where}, {torch.get_num_threads()} threads, --reps {opts.reps}"]
    for env_name in opts.envs:
        lines += floors_table(env_name, opts.preset, bench_floors(env_name, opts.preset, opts.reps, device))
    for env_name in opts.envs:
        lines += breakdown(env_name, opts.preset, max(10, opts.reps), device)
    return lines + ([] if opts.no_modes else modes_table(opts.envs, opts.reps, device, opts.preset, {}))


def write(lines: list, out: Path, summary: dict = None) -> None:
    """Prints the report; with --out also writes it there (and the summary as .json beside it)."""
    text = "\n".join(lines)
    print(text)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
        if summary is not None:
            out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
