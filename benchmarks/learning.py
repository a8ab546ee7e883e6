"""Does PEBBLE here learn, and do the dissertation's claims hold in the RL loop? Arms x seeds at a preset, then
rliable's statistics, the curves and the profiles.

    python benchmarks/learning.py                                    # the default grid (GRID; docs/learning.md)
    python benchmarks/learning.py --env walker_walk --arms uniform pref_ppo --seeds 1 2 --workers 2
    python benchmarks/learning.py --report                           # the tables and figures of what has finished

Runs every (arm, seed) cell with the scripts' own CLI in parallel workers of one thread each (never more workers
than cores), each writing its log to {output-dir}/logs/. Resumable: a rerun skips the cells whose run directory
holds DONE, and an unfinished cell resumes from its checkpoint. Each finished run's small files and its reward
model's held-out scores are kept in --archive (committed), so a report, and the skip, need only the archive. An arm
is a sweep variant (scripts/sweep.py) or one of ARMS (a variant with other flags or a fraction of the budget). A
random policy (uniform actions) is evaluated on the scripts' evaluation env seeds for the reference line. Then
plots/compare.py writes the curves and its results table to --out/{env}, and this script adds summary.md there:
rliable's IQM of the final return and of the AUC with CIs, the probability of improvement over uniform, claims (a)
and (b) paired by seed, each run's reward model scored on the fixed-pool benchmark's held-out pairs, per-seed tables
and the wall time; and profiles.png.
"""

import argparse
import csv
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
sys.path.insert(0, str(ROOT / "plots"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import sweep  # noqa: E402
from common.env import random_policy_returns  # noqa: E402
from common.rundir import DONE  # noqa: E402
from compare import colours, counted, save  # noqa: E402
from rliable_stats import interval, iqm, performance_profiles, plot_profiles, probability_of_improvement  # noqa: E402

ONE_THREAD = dict(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


class Arm(NamedTuple):
    """One line of the figure: a sweep cell's variant at a fraction of the preset's budget, plus extra flags (a tag
    keeps a run directory apart when the flags change what the variant computes)."""

    variant: str
    extra: tuple = ()
    budget_fraction: float = 1.0


# The arms by name; any other name in sweep.KNOWN is that variant as it is.
ARMS = {
    "minmax_kmeans_half": Arm("minmax_kmeans", budget_fraction=0.5),  # claim (b): half the labels
    # SURF's 1000 reward iterations per session cost 5-8 h of a run at --preset small (docs/rivals.md)
    "surf": Arm("surf", ("--reward-update-iters", "100", "--tag", "iters100")),
    "uniform_bf16": Arm("uniform", ("--precision", "bf16", "--tag", "bf16")),
    # king-of-the-hill feedback (docs/king-of-the-hill.md), not in the grid: --arms uniform uniform_king
    "uniform_king": Arm("uniform", ("--feedback-mode", "king", "--tag", "king")),
    # SeqRank's sequential pairwise beside it (each new segment meets the one before): --arms uniform_sequential
    "uniform_sequential": Arm("uniform", ("--feedback-mode", "sequential", "--tag", "sequential")),
}
# Teachers who make mistakes (RIME's setting, eps 0.3, and a milder one): uniform, disagreement and RIME under each,
# e.g. --arms uniform_mistake0.3 disagreement_mistake0.3 rime_mistake0.3 (docs/rivals.md)
MISTAKES = (0.3, 0.1)
# The arm a report sets each arm against (P(> uniform), the other arms' table): uniform, or uniform under the same
# teacher for a noisy-teacher arm (disagreement_mistake0.3 meets uniform_mistake0.3, not the oracle's uniform)
BASELINE = {}
for _eps in MISTAKES:
    for _variant in ("uniform", "disagreement", "rime"):
        ARMS[f"{_variant}_mistake{_eps}"] = Arm(
            _variant, ("--teacher-eps-mistake", str(_eps), "--tag", f"mistake{_eps}")
        )
        BASELINE[f"{_variant}_mistake{_eps}"] = f"uniform_mistake{_eps}"
# RIME's ablation where its gain reproduces (eps 0.1, docs/rivals.md): without its label filter (every pair trained on,
# none flipped), or without its warm start; --arms rime_mistake0.1 rime_mistake0.1_nofilter rime_mistake0.1_nowarm
ABLATIONS = {"nofilter": ("--no-trust", "--no-flipping"), "nowarm": ("--warm-start-steps", "0")}
for _what, _flags in ABLATIONS.items():
    ARMS[f"rime_mistake0.1_{_what}"] = Arm(
        "rime", ("--teacher-eps-mistake", "0.1", *_flags, "--tag", f"mistake0.1_{_what}")
    )
    BASELINE[f"rime_mistake0.1_{_what}"] = "uniform_mistake0.1"
# The default grid: per task, its arms and seeds (docs/learning.md). Seed by seed, the tasks interleaved.
GRID = {
    "walker_walk": (
        ["uniform", "minmax_kmeans", "minmax_kmeans_half", "sac_true_reward", "disagreement", "qpa", "rune", "surf"],
        list(range(1, 11)),
    ),
    "cheetah_run": (["uniform", "minmax_kmeans", "sac_true_reward", "surf"], list(range(1, 6))),
    # the dissertation's own task, at --preset cpu (TASK_PRESET): the claims' arms on 10 seeds, the rest on fewer
    "quadruped_walk": (
        ["uniform", "minmax_kmeans", "minmax_kmeans_half", "sac_true_reward", "disagreement", "qpa"],
        list(range(1, 11)),
    ),
}
# In the default grid (no --seeds), an arm named here runs only the first n of its task's seeds
FEWER_SEEDS = {"quadruped_walk": {"sac_true_reward": 3, "disagreement": 5, "qpa": 5}}
# A task's preset where --preset is not given (small elsewhere): quadruped_walk's pilot-chosen scale (docs/learning.md)
TASK_PRESET = {"quadruped_walk": "cpu"}
# Tasks whose runs are scored on a pool of the grid's own walking policies (benchmarks/walking_pool.py), where the
# fixed-pool benchmark's 30k-step pool holds none; a run that finishes before that pool exists keeps its reward model
# in the archive until a report scores it there. Their sac_true_reward runs save the actor every SNAPSHOT_EVERY steps
# (archived: the pool's policies; 0.4 MB each at 256 x 2; a flag that changes nothing computed, so no --tag).
WALKING_TASKS = ("quadruped_walk",)
SNAPSHOT_EVERY = 50000


def preset_of(opts, env: str) -> str:
    """--preset, or the task's own (TASK_PRESET), or small."""
    return opts.preset or TASK_PRESET.get(env, "small")


def arm(name: str) -> Arm:
    return ARMS.get(name, Arm(name))


def resolved(env: str, preset: str):
    """The baseline's resolved flags at an env and preset (budget, run length)."""
    import pebble_uniform

    return pebble_uniform.resolve(pebble_uniform.Args(env=env, preset=preset))


class Planned(NamedTuple):
    cell: sweep.Cell
    name: str  # the arm's name: its line in the tables
    command: list
    run_dir: Path
    log: Path
    kept: Path = None  # its archived copy (--archive): the small files, committed, that a report reads


# What the archive keeps of a finished run (kilobytes; DONE last, so a copy cut short is not finished), and the
# held-out scores of its final reward model (model_final.pt is megabytes and stays behind).
KEPT = ("config.json", "eval.csv", "sessions.csv", DONE)
MODEL = "model_final.pt"
SNAPSHOTS = "snapshots"  # sac_true_reward's saved actors (snapshots/actor_{step}.pt), kept whole
HELDOUT = "heldout.json"


def tasks(opts) -> dict:
    """{env: (arm names, seeds)}: the default grid, or the one task of --env with --arms and --seeds."""
    if opts.env is None:
        return {env: (opts.arms or arms, opts.seeds or seeds) for env, (arms, seeds) in GRID.items()}
    arms, seeds = GRID.get(opts.env, GRID["walker_walk"])
    return {opts.env: (opts.arms or arms, opts.seeds or seeds)}


def planned(opts) -> list:
    """Every run of the plan, seed by seed (a cut-short benchmark stays balanced), the tasks interleaved."""
    out = []
    for env, (names, seeds) in tasks(opts).items():
        base = ["--preset", preset_of(opts, env), "--num-threads", "1", "--progress-every", "120", *opts.flags]
        budget = resolved(env, preset_of(opts, env)).max_feedback
        for name in names:
            a = arm(name)
            own = seeds if opts.seeds else seeds[: FEWER_SEEDS.get(env, {}).get(name, len(seeds))]
            for cell in sweep.cells([env], [a.variant], [round(budget * a.budget_fraction)], own):
                extra = base + list(a.extra)
                if a.variant == sweep.SAC and env in WALKING_TASKS:
                    extra += ["--snapshot-every", str(SNAPSHOT_EVERY)]
                run_dir = sweep.run_dir(cell, opts.output_dir, extra)
                log = Path(opts.output_dir) / "logs" / f"{env}_{name}_seed{cell.seed}.log"
                kept = opts.archive / run_dir.relative_to(opts.output_dir) if opts.archive else None
                out.append(Planned(cell, name, sweep.command(cell, opts.output_dir, extra), run_dir, log, kept))
    return sorted(out, key=lambda r: r.cell.seed)  # stable: within a seed, the tasks and arms keep their order


# ---------------------------------------------------------------------------------------------- the runs, and stops
EXIT_PREEMPTED = sweep.EXIT_PREEMPTED  # a run stopped by a signal: checkpointed, the same command resumes it
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1)
# A run starts under this supervisor, in a session of its own: it passes the first stop signal it gets on to the
# run as one SIGTERM and ignores the rest, and it asks the kernel for a SIGTERM when this tool dies (PR_SET_PDEATHSIG:
# kill -9 too; the kernel may send it once per thread of the tool, hence the supervisor). It exits as the run did.
LAUNCH = """
import ctypes, os, signal, subprocess, sys
run, told = None, []
def tell(*_):
    if not told:
        told.append(1)
        if run is not None:
            run.send_signal(signal.SIGTERM)
for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1):
    signal.signal(sig, tell)
run = subprocess.Popen(sys.argv[2:])
prctl = getattr(ctypes.CDLL(None), "prctl", None)
if prctl is not None:
    prctl(1, int(signal.SIGTERM))
if told or os.getppid() != int(sys.argv[1]):  # told before the run started, or the tool already gone
    told.clear()
    tell()
code = run.wait()
sys.exit(code if code >= 0 else 128 - code)
"""


class Children:
    """The runs in progress, each under its supervisor (LAUNCH) in a session of its own: a Ctrl-C, a SIGHUP or a
    signal to this tool's process group reaches this tool alone, and this tool tells each run to stop exactly once
    (SIGTERM: it checkpoints and exits with EXIT_PREEMPTED), whatever stopped it (SIGTERM, SIGINT, SIGHUP, SIGUSR1;
    SIGKILL through the kernel's parent-death signal to the supervisor). Once stopping, no run starts; further
    signals are answered with a line, not sent on (the scripts take a second signal as 'stop at once, no
    checkpoint'). A job-wide signal (Slurm's scancel signals every process of the job) reaches a run twice within
    milliseconds: its harness takes that as one stop (common/checkpoint.py)."""

    def __init__(self):
        self.running, self.told, self.stopped_by = {}, set(), None

    def tell(self, proc: subprocess.Popen) -> None:
        if proc.pid not in self.told:
            self.told.add(proc.pid)
            try:
                proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass

    def on_signal(self, signum, frame) -> None:
        if self.stopped_by is not None:
            print(f"already stopping: waiting for {len(self.running)} runs to checkpoint", file=sys.stderr)
            return
        self.stopped_by = signum
        name = signal.Signals(signum).name
        print(f"{name}: telling {len(self.running)} runs to checkpoint and stop; none starts", file=sys.stderr)
        for proc in list(self.running.values()):
            self.tell(proc)

    def start(self, command: list, log) -> int:
        """Runs `command` to its end and returns its exit status; None if stopping (not started)."""
        if self.stopped_by is not None:
            return None
        argv = [sys.executable, "-c", LAUNCH, str(os.getpid()), *command]
        env = {**os.environ, **ONE_THREAD}
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self.running[proc.pid] = proc
        if self.stopped_by is not None:  # a signal came between the check above and the start
            self.tell(proc)
        try:
            return proc.wait()
        finally:
            self.running.pop(proc.pid, None)

    def run(self, jobs: list, workers: int, fn) -> list:
        """fn(job) for every job in `workers` threads, with the stop signals caught meanwhile (in the main thread)."""
        main = threading.current_thread() is threading.main_thread()
        before = {sig: signal.signal(sig, self.on_signal) for sig in STOP_SIGNALS} if main else {}
        try:
            with ThreadPoolExecutor(workers) as pool:
                return list(pool.map(fn, jobs))
        finally:
            for sig, handler in before.items():
                signal.signal(sig, handler)


CHILDREN = Children()


def run_one(command: list, log: Path) -> int:
    """Runs one command of the grid (its output appended to `log`) to its end: its exit status, None if not started
    (stopping)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"$ {shlex.join(command)}\n")
        f.flush()
        return CHILDREN.start(command, f)


def evaluations(run_dir: Path) -> tuple:
    """(steps, scores) of a run's evaluations: the returns, or on a Meta-world task (eval.csv's success column) the
    success rates in %, which its final and AUC scores then are."""
    with open(run_dir / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    scale, column = (100.0, "success") if rows and "success" in rows[0] else (1.0, "episode_reward")
    return np.array([float(r["step"]) for r in rows]), np.array([scale * float(r[column]) for r in rows])


def eval_at(run_dir: Path, step: int) -> float:
    """Evaluation return at the first evaluation at or after `step` (evaluations wait for an episode's end)."""
    steps, returns = evaluations(run_dir)
    later = np.flatnonzero(steps >= step)
    return float(returns[later[0]]) if len(later) else float("nan")


def auc(run_dir: Path) -> float:
    """The area under a run's evaluation curve over its steps, as a mean return (trapezoid rule)."""
    steps, returns = evaluations(run_dir)
    return float(np.trapezoid(returns, steps) / (steps[-1] - steps[0])) if len(steps) > 1 else float(returns[0])


def last_session(run_dir: Path) -> dict:
    path = run_dir / "sessions.csv"
    if not path.exists():
        return {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return rows[-1] if rows else {}


def finished(run: Planned) -> Planned:
    """The run as its report reads it: its run directory if it holds DONE, else its archived copy if that does
    (a fresh clone); None if neither (not finished)."""
    if (run.run_dir / DONE).exists():
        return run
    if run.kept is not None and (run.kept / DONE).exists():
        return run._replace(run_dir=run.kept)
    return None


def expected_minutes(done: list):
    """A run's expected wall time in minutes, from the finished ones: the median of its arm's on its task, else of
    its task's, else of every finished run's, else 0 (nothing known yet: it starts)."""
    walls = {}
    for r in done:
        minutes = json.loads((r.run_dir / DONE).read_text())["wall_time"] / 60
        for key in ((r.cell.env, r.name), r.cell.env, None):
            walls.setdefault(key, []).append(minutes)
    return lambda r: float(np.median(walls.get((r.cell.env, r.name)) or walls.get(r.cell.env) or walls.get(None, [0])))


def known(opts, runs: list) -> list:
    """The finished runs that --hours expects a run's wall time from: the whole grid's, whatever --env, --arms and
    --seeds pick (a sitting that names one arm's next seed knows its earlier seeds), and this invocation's."""
    grid = planned(argparse.Namespace(**{**vars(opts), "env": None, "arms": None, "seeds": None}))
    return [f for f in map(finished, {r.run_dir: r for r in grid + runs}.values()) if f is not None]


def archive(run: Planned, scores: dict) -> None:
    """Copies a finished run's small files and its held-out scores to its archived copy, once, and its reward model
    while its scores wait for its task's walking pool ({"pool": None}). An archived run scored anew (on its walking
    pool, made since) gets its new scores, and its kept model goes."""
    if run.kept is None:
        return
    held, model = run.kept / HELDOUT, run.kept / MODEL
    if (run.kept / DONE).exists():
        if scores.get("pool") and scores != json.loads(held.read_text()):
            held.write_text(json.dumps(scores, indent=1) + "\n")
            model.unlink(missing_ok=True)
        return
    run.kept.mkdir(parents=True, exist_ok=True)
    held.write_text(json.dumps(scores, indent=1) + "\n")
    if "pool" in scores and scores["pool"] is None:
        keep_model(run.run_dir / MODEL, model)
    if (run.run_dir / SNAPSHOTS).is_dir():
        shutil.copytree(run.run_dir / SNAPSHOTS, run.kept / SNAPSHOTS, dirs_exist_ok=True)
    for name in KEPT:
        if (run.run_dir / name).exists():
            shutil.copyfile(run.run_dir / name, run.kept / name)


def keep_model(src: Path, dst: Path) -> None:
    """Of a run's model_final.pt, what a report scores (the reward model; pref_ppo's observation statistics): a
    quadruped run's 1.9 of its 3.7 MB."""
    import torch

    saved = torch.load(src, map_location="cpu")
    torch.save({k: saved[k] for k in ("reward_model", "obs_norm") if k in saved}, dst)


# ---------------------------------------------------------------------------------------------- held-out reward
def walking_pool(env: str, opts):
    """The folder of env's walking pool where the task has one by default (no --data given), else None."""
    import walking_pool as wp

    return wp.WALKING / env if env in WALKING_TASKS and opts.data is None else None


def pool_of(env: str, opts):
    """The fingerprint of the pool env's runs are scored on where that is a walking pool: its own, or None while it is
    not made yet; "" where the task uses the fixed-pool benchmark's pool (scores not checked against it)."""
    d = walking_pool(env, opts)
    if d is None:
        return ""
    return json.loads((d / "provenance.json").read_text())["fingerprint"] if (d / "pool.npz").exists() else None


@lru_cache(maxsize=None)
def heldout_set(env: str, data_root: Path, pairs: int, walking: Path = None) -> tuple:
    """The held-out segment pairs for env: from its walking pool if given, else the fixed-pool benchmark's (the same
    pairs its selectors are scored on, from its pool under data_root, by default the benchmark's committed pools;
    made once if missing); the pool's obs_dim + act_dim and its fingerprint."""
    import feedback_efficiency as fe

    data_root = data_root or fe.DATA
    if walking is None and not (fe.pool_dir(env, data_root, False) / "pool.npz").exists():
        fe.make_pool((env, data_root, False))
    data = fe.read_pool(walking) if walking is not None else fe.load_data(env, data_root, False)
    return (
        fe.test_pairs(data, resolved(env, "small").segment, pairs),
        data["obs_dim"] + data["act_dim"],
        fe.fingerprint(data),
    )


def script_args(run_dir: Path, script: str) -> tuple:
    """(the run's script as a module, its resolved Args from config.json)."""
    import dataclasses
    import importlib

    module = importlib.import_module(Path(script).stem)
    config = json.loads((run_dir / "config.json").read_text())
    fields = {f.name for f in dataclasses.fields(module.Args)}
    return module, module.resolve(module.Args(**{k: v for k, v in config.items() if k in fields}))


def reward_model(run_dir: Path, script: str, dim: int):
    """A finished run's reward ensemble (model_final.pt), built by its own script from its config.json."""
    import torch

    module, args = script_args(run_dir, script)
    model = module.RewardEnsemble(dim, args, torch.device("cpu"))
    model.load_state_dict(torch.load(run_dir / MODEL, map_location="cpu")["reward_model"])
    return model.eval()


def seen_by_pref_ppo(run_dir: Path, test):
    """The held-out pairs as a pref_ppo.py run's reward model reads them: with --bpref-quirks and --normalize its
    inputs are observations normalised by the running statistics, here the run's final ones (model_final.pt)."""
    import torch

    module, args = script_args(run_dir, "pref_ppo.py")
    if not (args.bpref_quirks and args.normalize):
        return test
    stats = torch.load(run_dir / MODEL, map_location="cpu")["obs_norm"]
    norm = module.ObsNormaliser(len(stats["mean"]), True)
    norm.load_state_dict({k: v.numpy() for k, v in stats.items()})
    d = len(norm.mean)
    seen = lambda sa: np.concatenate([norm(sa[..., :d].reshape(-1, d)).reshape(*sa.shape[:-1], d), sa[..., d:]], -1)  # noqa: E731
    return test._replace(sa1=seen(test.sa1), sa2=seen(test.sa2))


def heldout(run: Planned, test, dim: int) -> dict:
    """The fixed-pool benchmark's metrics (preference accuracy, Pearson, Spearman, log-loss) of the run's final
    reward model on the held-out pairs; {} for SAC on the true reward or a run without model_final.pt."""
    import feedback_efficiency as fe

    if run.cell.variant == sweep.SAC or not (run.run_dir / MODEL).exists():
        return {}
    if run.cell.variant == sweep.PPO:
        test = seen_by_pref_ppo(run.run_dir, test)
    return fe.metrics(reward_model(run.run_dir, sweep.script(run.cell), dim), test)


def reward_scores(run: Planned, opts) -> dict:
    """A finished run's held-out scores: its archived ones (heldout.json) unless they are not on its task's walking
    pool and its reward model is at hand, else computed from model_final.pt on the task's held-out pairs (the pool
    made once if missing; {"pool": None} while a walking pool is not made yet); {} where it has no reward model."""
    saved, model = run.run_dir / HELDOUT, run.run_dir / MODEL
    own = pool_of(run.cell.env, opts)
    if saved.exists():
        scores = json.loads(saved.read_text())
        if not (own and model.exists() and scores.get("pool") != own):
            return scores
    if run.cell.variant == sweep.SAC or not model.exists():
        return {}
    if own is None:
        return dict(pool=None)
    test, dim, pool = heldout_set(run.cell.env, opts.data, opts.test_pairs, walking_pool(run.cell.env, opts))
    return dict({k: float(v) for k, v in heldout(run, test, dim).items()}, pool=pool)


# ---------------------------------------------------------------------------------------------- report
class Scores(NamedTuple):
    """Per arm, seed by seed: final return, AUC, held-out metrics, the last session's Pearson."""

    seeds: list
    final: np.ndarray
    auc: np.ndarray
    accuracy: np.ndarray  # nan where the arm has no reward model
    spearman: np.ndarray
    pearson: np.ndarray
    pools: list  # the fingerprint of the pool of each seed's held-out pairs ("unrecorded": kept before 2026-12-20)


def run_end(run_dir: Path, end: int) -> int:
    """The run's own last step (its config's num_train_steps; pref_ppo.py runs longer than PEBBLE), else `end`."""
    config = run_dir / "config.json"
    return json.loads(config.read_text()).get("num_train_steps", end) if config.exists() else end


def scores(runs: list, end: int, metrics: dict) -> dict:
    by_arm = {}
    for r in runs:
        by_arm.setdefault(r.name, []).append(r)
    out = {}
    for name, rs in by_arm.items():
        held = [metrics.get(r.run_dir, {}) for r in rs]
        sessions = [last_session(r.run_dir) for r in rs]
        out[name] = Scores(
            [r.cell.seed for r in rs],
            np.array([eval_at(r.run_dir, run_end(r.run_dir, end)) for r in rs]),
            np.array([auc(r.run_dir) for r in rs]),
            np.array([h.get("accuracy", np.nan) for h in held]),
            np.array([h.get("spearman", np.nan) for h in held]),
            np.array([float(s["reward_pearson"]) if s else np.nan for s in sessions]),
            [h.get("pool", "unrecorded") for h in held],
        )
    return out


def ci(values: np.ndarray, stat=np.mean, digits: int = 0) -> str:
    values = values[~np.isnan(values)]
    if not len(values):
        return "n/a"
    lo, hi = interval(values, stat)
    return f"{stat(values):.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def paired(a: Scores, b: Scores, field: str, digits: int) -> str:
    """Mean of a - b over the seeds both have, its 95% CI, and a's wins. A held-out score pairs only where the seed's
    two runs were scored on one pool (the unrecorded pools, of the runs kept before 2026-12-20, count as one)."""
    both = sorted(set(a.seeds) & set(b.seeds))

    def apart_pools(s: int) -> bool:  # both runs of the seed scored, on two pools
        i, j = a.seeds.index(s), b.seeds.index(s)
        return not (np.isnan(a.accuracy[i]) or np.isnan(b.accuracy[j])) and a.pools[i] != b.pools[j]

    common = [s for s in both if field != "accuracy" or not apart_pools(s)]
    left = len(both) - len(common)
    apart = f"{counted(left, 'seed')} on two pools left out" if left else ""
    if not common:
        return f"n/a ({apart})" if apart else "n/a"
    x = np.array([getattr(a, field)[a.seeds.index(s)] for s in common])
    y = np.array([getattr(b, field)[b.seeds.index(s)] for s in common])
    d = x - y
    if np.isnan(d).any():
        return "n/a"
    lo, hi = interval(d)
    wins = f"{int((d > 0).sum())}/{len(d)} seeds higher" + (f"; {apart}" if apart else "")
    return f"{d.mean():+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}], {wins}"


def scored_pools(table: dict) -> list:
    """The pool of each run with a reward model (one entry a run)."""
    return [p for t in table.values() for p, a in zip(t.pools, t.accuracy) if not np.isnan(a)]


def main_pool(held: list):
    """The pool the statistics table and the correlation keep (held-out scores compare only on one): the recorded
    pool most runs were scored on, the unrecorded ones only where none was recorded; None where no run was scored."""
    return max(sorted(set(held)), key=lambda p: (p != "unrecorded", held.count(p))) if held else None


CLAIMS = {
    "(a) minmax k-means beats uniform at the same labels": ("minmax_kmeans", "uniform"),
    "(b) minmax k-means with half the labels matches uniform": ("minmax_kmeans_half", "uniform"),
    # not a claim but the dissertation's proposal (sections 3.8 and 6), outside the grid: --arms uniform uniform_king
    "(c) king-of-the-hill feedback beats uniform pairs at the same answers": ("uniform_king", "uniform"),
    "(d) sequential pairwise (SeqRank) beats uniform pairs at the same answers": ("uniform_sequential", "uniform"),
    # RIME's: its discriminator against the same teacher's uniform and disagreement (RIME queries by disagreement)
    **{
        f"({letter}) RIME beats {other} under the mistake teacher at eps {eps}": (
            f"rime_mistake{eps}",
            f"{other}_mistake{eps}",
        )
        for letters, eps in zip(("ef", "gh"), MISTAKES)
        for letter, other in zip(letters, ("uniform", "disagreement"))
    },
    # its ablation: what RIME's gain at eps 0.1 loses without each part (ABLATIONS)
    "(i) RIME beats itself without its label filter, at eps 0.1": ("rime_mistake0.1", "rime_mistake0.1_nofilter"),
    "(j) RIME beats itself without its warm start, at eps 0.1": ("rime_mistake0.1", "rime_mistake0.1_nowarm"),
}


def baseline(name: str) -> str:
    """The arm `name` is set against (BASELINE)."""
    return BASELINE.get(name, "uniform")


def summary(
    env, table: dict, random_returns: list, runs: list, missing: list, end: int, invocation: str, preset="small"
):
    """summary.md of one task: the rliable table, both claims paired by seed, the two benchmarks' link, per-seed
    values and the cost."""
    longer = sorted({f"{r.name} at {run_end(r.run_dir, end) // 1000}k" for r in runs if run_end(r.run_dir, end) != end})
    at = f"{end // 1000}k steps" + (f" ({', '.join(longer)}: its own last step)" if longer else "")
    lines = [
        f"# {env}, --preset {preset}",
        "",
        "IQM and mean: over seeds, with 95% stratified-bootstrap CIs (rliable, 2000 replications, seeded). "
        + ("Every score is the success rate in % (a Meta-world task). " if env.startswith("metaworld_") else "")
        + f"Final: the evaluation at {at}; AUC: the area under the evaluation curve as a mean return; "
        "P(> uniform): rliable's probability of improvement over uniform. Held-out: the final reward model's "
        "preference accuracy on the fixed-pool benchmark's held-out pairs, of one pool (k of n seeds: the arm's "
        "other runs were scored on another); Pearson: r_hat against the true reward "
        "over the query pool at the last session (sessions.csv).",
        "",
        "| arm | seeds | final: IQM | final: mean | AUC: IQM | P(> uniform), final | P(> uniform), AUC "
        "| held-out accuracy | held-out Spearman | last-session Pearson |",
        "|---" * 10 + "|",
    ]
    if any(baseline(name) != "uniform" for name in table):
        lines[2] += " A noisy-teacher arm is set against uniform under the same teacher (uniform_mistake{eps})."
    held = scored_pools(table)
    main = main_pool(held)

    def on_main(t: Scores, field: str) -> np.ndarray:
        return np.array([v if p == main else np.nan for v, p in zip(getattr(t, field), t.pools)])

    def held_out(t: Scores, field: str, digits: int) -> str:
        values = on_main(t, field)
        kept, scored = (~np.isnan(values)).sum(), (~np.isnan(getattr(t, field))).sum()
        return ci(values, digits=digits) + (f" ({kept} of {counted(scored, 'seed')})" if kept < scored else "")

    for name, t in table.items():
        base = table.get(baseline(name)) if baseline(name) != name else None
        poi = [
            "{:.2f} [{:.2f}, {:.2f}]".format(*probability_of_improvement(getattr(t, f), getattr(base, f)))
            if base is not None
            else "-"
            for f in ("final", "auc")
        ]
        lines.append(
            f"| {name} | {len(t.seeds)} | {ci(t.final, iqm)} | {ci(t.final)} | {ci(t.auc, iqm)} | {poi[0]} | {poi[1]} "
            f"| {held_out(t, 'accuracy', 3)} | {held_out(t, 'spearman', 2)} | {ci(t.pearson, digits=2)} |"
        )

    def row(first: str, a: Scores, b: Scores) -> str:
        cells = [paired(a, b, f, d) for f, d in (("final", 0), ("auc", 0), ("accuracy", 3))]
        return f"| {first} | " + " | ".join(cells) + " |"

    claims = [row(claim, table[a], table[b]) for claim, (a, b) in CLAIMS.items() if a in table and b in table]
    lines += [
        "",
        "The claims where both arms ran: the dissertation's (a, b), its proposal king-of-the-hill (c), SeqRank's (d), "
        "RIME's under a noisy teacher (e-h) and RIME's ablation (i, j), paired by seed (first arm minus second, mean "
        "[95% CI], seeds where higher)" + (":" if claims else ": none here."),
    ]
    if claims:
        lines += ["", "| claim | final return | AUC | held-out accuracy |", "|---|---|---|---|", *claims]
    claimed = {a for a, _ in CLAIMS.values()}
    others = [n for n in table if baseline(n) != n and baseline(n) in table and n not in claimed]
    if others:  # the rivals, disagreement and SAC on the true reward, on the claims' terms
        against = "uniform" + (" under the same teacher" if any(baseline(n) != "uniform" for n in others) else "")
        lines += ["", f"The other arms against {against}, paired by seed (arm minus {against}, as above):", ""]
        lines += ["| arm | final return | AUC | held-out accuracy |", "|---|---|---|---|"]
        lines += [row(name, table[name], table[baseline(name)]) for name in others]
    learned = [(a, f) for t in table.values() for a, f in zip(on_main(t, "accuracy"), t.final)]
    learned = np.array([p for p in learned if not np.isnan(p[0])])
    if len(learned) > 2:
        import scipy.stats

        rho, p = scipy.stats.spearmanr(learned[:, 0], learned[:, 1])
        lines += [
            "",
            f"Held-out accuracy against final return over the {len(learned)} PEBBLE runs scored on the pool {main}: "
            f"Spearman {rho:.2f} (p = {p:.3f}).",
        ]
    if held:
        counts = ", ".join(f"{p} ({counted(held.count(p), 'run')})" for p in sorted(set(held)))
        differ = (
            f": the pools differ, so held-out scores compare only within one (the first table and the correlation"
            f" keep the runs on {main}; the claims pair a seed's two runs only where they share a pool)"
            if len(set(held)) > 1
            else ""
        )
        lines += ["", f"Held-out pairs from the pool {counts}{differ}."]
    waiting = sum(p is None for t in table.values() for p in t.pools)
    if waiting:
        lines += [
            "",
            f"{counted(waiting, 'run')} not scored yet: the task's walking pool is not made "
            "(benchmarks/walking_pool.py); the archive keeps their reward models until a report scores them on it.",
        ]
    lines += ["", "Per seed (final return; held-out accuracy):", ""]
    seeds = sorted({s for t in table.values() for s in t.seeds})
    lines += ["| arm | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---" * (len(seeds) + 1) + "|"]
    for name, t in table.items():
        cells = []
        for s in seeds:
            if s not in t.seeds:
                cells.append("")
                continue
            i = t.seeds.index(s)
            acc = "" if np.isnan(t.accuracy[i]) else f"; {t.accuracy[i]:.3f}"
            cells.append(f"{t.final[i]:.0f}{acc}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Random policy (uniform actions, {len(random_returns)} episodes on the evaluation envs): "
        f"{np.mean(random_returns):.1f} +- {np.std(random_returns):.1f}.",
        "",
        "| run | seed | wall time (min) | steps/s | CPU |",
        "|---|---|---|---|---|",
    ]
    total = 0.0
    for r in runs:
        done = json.loads((r.run_dir / DONE).read_text())
        config = r.run_dir / "config.json"
        cpu = (json.loads(config.read_text()) if config.exists() else {}).get("cpu", "not recorded")
        total += done["wall_time"]
        lines.append(
            f"| {r.name} | {r.cell.seed} | {done['wall_time'] / 60:.1f} | {done['step'] / done['wall_time']:.0f} "
            f"| {cpu} |"
        )
    if missing:
        lines += ["", f"Not finished, left out: {', '.join(missing)}."]
    lines += [
        "",
        f"Cost: {total / 3600:.1f} core-hours of one-thread runs for the {len(runs)} finished runs "
        f"({total / 60 / max(1, len(runs)):.0f} min a run on average).",
        "",
        "Command:",
        "",
        "    " + invocation,
        "",
    ]
    return "\n".join(lines)


def profiles_figure(env: str, table: dict, colours: dict, path: Path) -> None:
    """rliable's performance profiles of the final return, one line per arm, with 95% CI bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    top = max(float(np.nanmax(t.final)) for t in table.values())
    taus = np.linspace(0.0, top * 1.02, 81)
    profiles, cis = performance_profiles({k: t.final for k, t in table.items()}, taus)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_profiles(ax, profiles, cis, taus, colours, "final return (tau)")
    ax.set_title(f"{env}: performance profiles of the final return")
    fig.tight_layout()
    save(fig, path, ("png", "pdf"), dpi=130)
    plt.close(fig)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--env", default=None, help="one task (default: the grid's tasks: walker_walk, cheetah_run, quadruped_walk)"
    )
    p.add_argument("--preset", choices=["small", "cpu", "paper"], help="default: the task's (TASK_PRESET), else small")
    p.add_argument(
        "--arms", "--variants", nargs="+", default=None, help=f"arms (default: the grid's); named: {sorted(ARMS)}"
    )
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="default: the grid's (GRID, FEWER_SEEDS)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel runs, 1 thread each")
    p.add_argument("--output-dir", default="runs/learning")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "learning")
    p.add_argument("--random-episodes", type=int, default=10, help="random-policy episodes per seed")
    p.add_argument(
        "--data",
        type=Path,
        default=None,
        help="the fixed-pool benchmark's pools, by default its --data (committed; made here once if missing): the "
        "held-out pairs",
    )
    p.add_argument("--test-pairs", type=int, default=1000, help="held-out pairs (the fixed-pool benchmark's 1000)")
    p.add_argument(
        "--archive",
        type=Path,
        default=ROOT / "docs" / "learning" / "archive",
        help="where each finished run's small files and held-out scores are kept (committed: a report reads a "
        "run from there when its run directory is gone, and a kept run is not run again); '' for none",
    )
    p.add_argument(
        "--hours",
        type=float,
        default=None,
        help="this sitting's length: start no run that would end after it (expected: the median wall time of the "
        "arm's finished runs on the task, else of the task's, else of all), so that no run is cut short and lost",
    )
    p.add_argument("--dry-run", action="store_true", help="print the commands and stop")
    p.add_argument(
        "--report",
        action="store_true",
        help="run nothing: the figure and tables from the runs finished so far (the others are listed)",
    )
    p.add_argument("flags", nargs="*", help="after --: flags for every run")
    opts = p.parse_args(argv)
    opts.archive = opts.archive if str(opts.archive) not in ("", ".") else None
    if opts.workers < 1:
        p.error("--workers must be >= 1")
    if opts.hours is not None and opts.hours <= 0:
        p.error("--hours must be > 0")
    unknown = sorted({arm(a).variant for a in opts.arms or []} - sweep.KNOWN)
    if unknown:
        p.error(f"unknown arms {unknown} (known: {sorted(sweep.KNOWN | set(ARMS))})")
    return opts


def main(argv=None) -> int:
    opts = parse_args(argv)
    runs = planned(opts)
    todo = [r for r in runs if finished(r) is None]
    invocation = shlex.join(["python", "benchmarks/learning.py", *(sys.argv[1:] if argv is None else argv)])
    print(f"{len(runs)} runs, {len(runs) - len(todo)} already finished, {len(todo)} to run in {opts.workers} workers")
    if opts.dry_run:
        for r in todo:
            print(f"{r.log}\t{shlex.join(r.command)}")
        return 0
    start = time.time()
    if not opts.report:
        lock = threading.Lock()  # one pool made, one archive written at a time
        deadline = None if opts.hours is None else start + 3600 * opts.hours

        def run_and_keep(r: Planned):
            took = expected_minutes(known(opts, runs))
            if deadline is not None and time.time() + 60 * took(r) > deadline:
                return None  # it would not finish in this sitting: left for the next, not started and lost
            code = run_one(r.command, r.log)
            if code == 0:
                with lock:
                    archive(r, reward_scores(r, opts))
            return code

        codes = CHILDREN.run(todo, opts.workers, run_and_keep)
        stopped = CHILDREN.stopped_by is not None
        failed = [
            (r.log, c) for r, c in zip(todo, codes) if c not in (0, None) and not (stopped and c == EXIT_PREEMPTED)
        ]
        for log, code in failed:
            print(f"failed (exit {code}): see {log}", file=sys.stderr)
        if stopped:
            kept = sum(c == EXIT_PREEMPTED for c in codes)
            name = signal.Signals(CHILDREN.stopped_by).name
            print(f"stopped by {name}: {kept} runs checkpointed; the same command resumes them", file=sys.stderr)
            return EXIT_PREEMPTED
        if failed:
            return 1
        if None in codes:
            print(f"{codes.count(None)} runs not started: they would end after --hours {opts.hours}")
        todo = [r for r, c in zip(todo, codes) if c is None]
    wall = None if opts.report else time.time() - start
    done = [finished(r) for r in runs if r not in todo]
    if not done:
        print("no finished run to report", file=sys.stderr)
        return 1
    opts.out.mkdir(parents=True, exist_ok=True)
    for env, (_, seeds) in tasks(opts).items():
        ran = [r for r in done if r.cell.env == env]
        if ran:
            report_task(opts, env, seeds, ran, [r for r in todo if r.cell.env == env], wall, invocation)
    return 0


def report_task(opts, env, seeds, ran, todo, wall, invocation):
    args = resolved(env, preset_of(opts, env))
    out = opts.out / env
    out.mkdir(parents=True, exist_ok=True)
    random_returns = random_policy_returns(env, seeds, opts.random_episodes)
    reference = out / "random_policy.csv"
    with open(reference, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env", "label", "step", "return"])
        mean = sum(random_returns) / len(random_returns)
        w.writerows([[env, "random policy", 0, mean], [env, "random policy", args.num_train_steps, mean]])
    compare = [sys.executable, str(ROOT / "plots" / "compare.py"), *[str(r.run_dir) for r in ran]]
    compare += ["--out", str(out), "--per-seed", "--band", "ci95", "--last-k", "1", "--reference", str(reference)]
    subprocess.run(compare, cwd=ROOT, check=True)
    metrics = {r.run_dir: reward_scores(r, opts) for r in ran}
    for r in ran:
        archive(r, metrics[r.run_dir])  # the runs finished before the archive was (or elsewhere)
    table = scores(ran, args.num_train_steps, metrics)
    missing = [f"{r.name} seed {r.cell.seed}" for r in todo]
    text = summary(env, table, random_returns, ran, missing, args.num_train_steps, invocation, preset_of(opts, env))
    (out / "summary.md").write_text(text + ("" if wall is None else f"\nThis invocation took {wall / 60:.1f} min.\n"))
    shared = colours(r.run_dir.parts[-3] for r in ran)  # as compare.py colours the curves
    profiles_figure(env, table, {r.name: shared[r.run_dir.parts[-3]] for r in ran}, out / "profiles")
    print(f"wrote {out / 'summary.md'}, the curves and the profiles in {out}")


if __name__ == "__main__":
    sys.exit(main())
