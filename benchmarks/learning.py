"""Does PEBBLE here learn? Scripts x seeds at a preset, side by side, then the figure and the table.

    python benchmarks/learning.py                       # walker_walk, --preset small, 4 scripts x 3 seeds + bf16
    python benchmarks/learning.py --workers 1 --seeds 1 --variants uniform --no-bf16

Runs every (variant, seed) cell with the scripts' own CLI in parallel workers of one thread each (never more
workers than cores), each writing its log to {output-dir}/logs/. Resumable: a rerun skips the cells whose run
directory holds DONE, and an unfinished cell resumes from its checkpoint. With --bf16 (the default) pebble_uniform
also runs in bf16 (--precision bf16 --tag bf16) on the same seeds. A random policy (uniform actions) is evaluated
on the scripts' evaluation env seeds for the reference line. Then plots/compare.py writes the curves and its
results table to --out, and this script adds summary.md there: the return at the middle and the end of the
run (mean, IQM and per seed), the reward correlation of the last feedback session and the wall time of each run.
"""

import argparse
import csv
import json
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
sys.path.insert(0, str(ROOT / "plots"))

import sweep  # noqa: E402
from common.env import random_policy_returns  # noqa: E402
from common.rundir import DONE  # noqa: E402
from compare import iqm  # noqa: E402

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
}
# The default grid: per task, its arms and seeds (docs/learning.md). Seed by seed, the tasks interleaved.
GRID = {
    "walker_walk": (
        ["uniform", "minmax_kmeans", "minmax_kmeans_half", "sac_true_reward", "disagreement", "qpa", "rune", "surf"],
        list(range(1, 11)),
    ),
    "cheetah_run": (["uniform", "minmax_kmeans", "sac_true_reward", "surf"], list(range(1, 6))),
}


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


def tasks(opts) -> dict:
    """{env: (arm names, seeds)}: the default grid, or the one task of --env with --arms and --seeds."""
    if opts.env is None:
        return {env: (opts.arms or arms, opts.seeds or seeds) for env, (arms, seeds) in GRID.items()}
    arms, seeds = GRID.get(opts.env, GRID["walker_walk"])
    return {opts.env: (opts.arms or arms, opts.seeds or seeds)}


def planned(opts) -> list:
    """Every run of the plan, seed by seed (a cut-short benchmark stays balanced), the tasks interleaved."""
    base = ["--preset", opts.preset, "--num-threads", "1", "--progress-every", "120", *opts.flags]
    out = []
    for env, (names, seeds) in tasks(opts).items():
        budget = resolved(env, opts.preset).max_feedback
        for name in names:
            a = arm(name)
            for cell in sweep.cells([env], [a.variant], [round(budget * a.budget_fraction)], seeds):
                extra = base + list(a.extra)
                run_dir = sweep.run_dir(cell, opts.output_dir, extra)
                log = Path(opts.output_dir) / "logs" / f"{env}_{name}_seed{cell.seed}.log"
                out.append(Planned(cell, name, sweep.command(cell, opts.output_dir, extra), run_dir, log))
    return sorted(out, key=lambda r: r.cell.seed)  # stable: within a seed, the tasks and arms keep their order


def run_one(command: list, log: Path) -> int:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"$ {shlex.join(command)}\n")
        f.flush()
        return subprocess.run(
            command, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env={**os.environ, **ONE_THREAD}
        ).returncode


def eval_at(run_dir: Path, step: int) -> float:
    """Evaluation return at the first evaluation at or after `step` (evaluations wait for an episode's end)."""
    with open(run_dir / "eval.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) >= step]
    return float(rows[0]["episode_reward"]) if rows else float("nan")


def last_session(run_dir: Path) -> dict:
    path = run_dir / "sessions.csv"
    if not path.exists():
        return {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return rows[-1] if rows else {}


def fmt(x: float) -> str:
    return "n/a" if x != x else f"{x:.0f}"


def table(runs: list, steps: list, random_returns: list, wall: float, commands: str, missing=()) -> str:
    """summary.md: per arm, the return at each of `steps` (mean, IQM, per seed) and the last session's
    reward correlation; then every run's wall time."""
    import numpy as np

    by_arm = {}
    for cell, name, _, run_dir, _ in runs:
        by_arm.setdefault(name, []).append((cell.seed, run_dir))
    head = "| script | " + " | ".join(f"return at {s // 1000}k: mean (IQM) | per seed" for s in steps)
    lines = [
        head + " | r_hat vs true reward, last session: Pearson / Spearman |",
        "|---" * (1 + 2 * len(steps) + 1) + "|",
    ]
    for name, cells in by_arm.items():
        cols = []
        for s in steps:
            values = np.array([eval_at(d, s) for _, d in cells])
            cols += [f"{fmt(values.mean())} ({fmt(iqm(values))})", " / ".join(fmt(v) for v in values)]
        sessions = [last_session(d) for _, d in cells]
        corr = (
            " ; ".join(f"{float(s['reward_pearson']):.2f} / {float(s['reward_spearman']):.2f}" for s in sessions if s)
            or "no feedback"
        )
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {corr} |")
    lines += [
        "",
        f"Random policy (uniform actions, {len(random_returns)} episodes on the evaluation envs): "
        f"{np.mean(random_returns):.1f} +- {np.std(random_returns):.1f}.",
        "",
        "| run | seed | wall time (min) | steps/s |",
        "|---|---|---|---|",
    ]
    total = 0.0
    for cell, name, _, run_dir, _ in runs:
        done = json.loads((run_dir / DONE).read_text())
        total += done["wall_time"] / 60
        lines.append(
            f"| {name} | {cell.seed} | {done['wall_time'] / 60:.1f} | {done['step'] / done['wall_time']:.0f} |"
        )
    if missing:
        lines += ["", f"Not finished, left out: {', '.join(missing)}."]
    lines += [
        "",
        f"Runs: {total:.0f} min of one-thread run time in all"
        + (f"; this invocation took {wall / 60:.1f} min wall time" if wall is not None else "")
        + ".",
        "",
        "Command:",
        "",
        "    " + commands,
        "",
    ]
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default=None, help="one task (default: the grid's tasks, walker_walk and cheetah_run)")
    p.add_argument("--preset", default="small", choices=["small", "paper"])
    p.add_argument(
        "--arms", "--variants", nargs="+", default=None, help=f"arms (default: the grid's); named: {sorted(ARMS)}"
    )
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="default: the grid's (10 walker, 5 cheetah)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel runs, 1 thread each")
    p.add_argument("--output-dir", default="runs/learning")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "learning")
    p.add_argument("--random-episodes", type=int, default=10, help="random-policy episodes per seed")
    p.add_argument("--dry-run", action="store_true", help="print the commands and stop")
    p.add_argument(
        "--report",
        action="store_true",
        help="run nothing: the figure and tables from the runs finished so far (the others are listed)",
    )
    p.add_argument("flags", nargs="*", help="after --: flags for every run")
    opts = p.parse_args(argv)
    if opts.workers < 1:
        p.error("--workers must be >= 1")
    unknown = sorted({arm(a).variant for a in opts.arms or []} - sweep.KNOWN)
    if unknown:
        p.error(f"unknown arms {unknown} (known: {sorted(sweep.KNOWN | set(ARMS))})")
    return opts


def main(argv=None) -> int:
    opts = parse_args(argv)
    runs = planned(opts)
    todo = [r for r in runs if not (r.run_dir / DONE).exists()]
    invocation = shlex.join(["python", "benchmarks/learning.py", *(sys.argv[1:] if argv is None else argv)])
    print(f"{len(runs)} runs, {len(runs) - len(todo)} already finished, {len(todo)} to run in {opts.workers} workers")
    if opts.dry_run:
        for r in todo:
            print(f"{r.log}\t{shlex.join(r.command)}")
        return 0
    start = time.time()
    if not opts.report:
        with ThreadPoolExecutor(opts.workers) as pool:
            codes = list(pool.map(lambda r: run_one(r.command, r.log), todo))
        failed = [(r.log, c) for r, c in zip(todo, codes) if c != 0]
        for log, code in failed:
            print(f"failed (exit {code}): see {log}", file=sys.stderr)
        if failed:
            return 1
        todo = []
    wall = None if opts.report else time.time() - start
    finished = [r for r in runs if r not in todo]
    if not finished:
        print("no finished run to report", file=sys.stderr)
        return 1
    opts.out.mkdir(parents=True, exist_ok=True)
    for env, (_, seeds) in tasks(opts).items():
        done = [r for r in finished if r.cell.env == env]
        if done:
            report_task(opts, env, seeds, done, [r for r in todo if r.cell.env == env], wall, invocation)
    return 0


def report_task(opts, env, seeds, finished, todo, wall, invocation):
    args = resolved(env, opts.preset)
    random_returns = random_policy_returns(env, seeds, opts.random_episodes)
    reference = opts.out / f"{env}_random_policy.csv"
    with open(reference, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env", "label", "step", "return"])
        mean = sum(random_returns) / len(random_returns)
        w.writerows([[env, "random policy", 0, mean], [env, "random policy", args.num_train_steps, mean]])
    compare = [
        sys.executable,
        str(ROOT / "plots" / "compare.py"),
        *[str(r.run_dir) for r in finished],
        "--out",
        str(opts.out / env),
        "--per-seed",
        "--band",
        "ci95",
        "--last-k",
        "1",
        "--reference",
        str(reference),
    ]
    subprocess.run(compare, cwd=ROOT, check=True)
    steps = [args.num_train_steps // 2, args.num_train_steps]
    missing = [f"{r.name} seed {r.cell.seed}" for r in todo]
    (opts.out / f"{env}_summary.md").write_text(table(finished, steps, random_returns, wall, invocation, missing))
    print(f"wrote {opts.out / f'{env}_summary.md'} and the figures in {opts.out / env}")


if __name__ == "__main__":
    sys.exit(main())
