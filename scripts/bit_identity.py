"""Is a change of the code behaviour-preserving? Runs every script's small flag set (README, 'Quick check') at a git
revision and in the working tree, on this CPU, one thread a run, and compares what the runs computed: train.csv,
eval.csv and sessions.csv without their timing columns, and every tensor of model_final.pt, bit for bit.

    python scripts/bit_identity.py --before HEAD            # the working tree against the last commit
    python scripts/bit_identity.py --before 7df392f --cases pebble_uniform pebble_minmax_kmeans

The revision's outputs are kept under bench-out/bit-identity/<commit>/ (computed once per commit and CPU). Exit
status 0 when every case is identical, 1 otherwise (each difference named). Runs on one CPU kind only compare with
runs on the same kind: a Xeon's and an EPYC's fp32 kernels round differently.
"""

import argparse
import csv
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SMALL = (
    "--num-seed-steps 500 --num-unsup-steps 1000 --num-train-steps 3000 --num-interact 500 --max-feedback 30 "
    "--reward-batch 10 --hidden-dim 64 --batch-size 64 --reset-update 10 --reward-update 20 --eval-frequency 1000 "
    "--num-eval-episodes 1"
).split()
FEEDBACK = {"--num-interact", "--max-feedback", "--reward-batch", "--reward-update"}
PPO_SMALL = (  # pref_ppo.py's: six envs, rollouts of 100 steps, sessions at 6000 and 12000 (tests/test_pref_ppo.py's)
    "--n-envs 6 --n-steps 100 --num-unsup-steps 6000 --num-train-steps 18000 --max-feedback 10 --reward-batch 5 "
    "--num-interact 6000 --n-epochs 2 --unsup-epochs 2 --hidden-dim 64 --reward-update 20 --eval-frequency 6000 "
    "--num-eval-episodes 1"
).split()
# what each case runs: its script and the flags beyond the small set (the ensembles and bf16 cover the speed kernels)
CASES = {
    "pebble_uniform": ("pebble_uniform.py", []),
    "pebble_minmax_kmeans": ("pebble_minmax_kmeans.py", []),
    "pebble_fixed_centroids": ("pebble_fixed_centroids.py", []),
    "pebble_extreme_disagreement": ("pebble_extreme_disagreement.py", []),
    "pebble_disagreement": ("pebble_disagreement.py", []),
    "pebble_entropy": ("pebble_entropy.py", []),
    "pebble_kcenter": ("pebble_kcenter.py", []),
    "sac_true_reward": ("sac_true_reward.py", []),
    "uniform_literal": ("pebble_uniform.py", ["--ensemble", "diverse-literal"]),
    "uniform_bf16": ("pebble_uniform.py", ["--precision", "bf16", "--ensemble", "diverse"]),
    "uniform_king": ("pebble_uniform.py", ["--feedback-mode", "king"]),
    "pebble_qpa": ("pebble_qpa.py", []),
    "pebble_surf": ("pebble_surf.py", ["--reward-update-iters", "50", "--inv-label-ratio", "3"]),  # as its tests
    "pebble_rune": ("pebble_rune.py", []),
    "pref_ppo": ("pref_ppo.py", []),
}
TIMING = {"duration", "sps", "wall_time", "select_time", "train_time", "relabel_time"}
TABLES = ("train.csv", "eval.csv", "sessions.csv")


def flags(script: str) -> list:
    if script == "pref_ppo.py":
        return list(PPO_SMALL)
    if script != "sac_true_reward.py":
        return list(SMALL)
    pairs = zip(SMALL[::2], SMALL[1::2])
    return [x for k, v in pairs if k not in FEEDBACK for x in (k, v)]


def run_case(tree: Path, case: str, out: Path) -> Path:
    """Runs one case in `tree` (a checkout) into out/case; returns its run directory."""
    script, extra = CASES[case]
    argv = [sys.executable, script, "--seed", "1", *flags(script), *extra, "--num-threads", "1"]
    argv += ["--output-dir", str(out / case), "--overwrite", "--progress-every", "0"]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run(argv, cwd=tree, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"{case} in {tree} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    done = list((out / case).rglob("DONE"))
    assert len(done) == 1, f"{case}: expected one finished run under {out / case}"
    return done[0].parent


def table(path: Path) -> list:
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def differences(a: Path, b: Path) -> list:
    """What differs between two run directories (empty: identical)."""
    import torch

    found = []
    for name in TABLES:
        if (a / name).exists() != (b / name).exists():
            found.append(f"{name} exists in only one run")
            continue
        if not (a / name).exists():
            continue
        ta, tb = table(a / name), table(b / name)
        if len(ta) != len(tb):
            found.append(f"{name}: {len(ta)} rows against {len(tb)}")
        for i, (ra, rb) in enumerate(zip(ta, tb)):
            cols = [k for k in sorted(set(ra) | set(rb)) if ra.get(k) != rb.get(k)]
            if cols:
                found.append(f"{name} row {i}: {', '.join(cols[:6])} differ ({ra.get(cols[0])} vs {rb.get(cols[0])})")
                break
    ma, mb = (flatten(torch.load(d / "model_final.pt", weights_only=False)) for d in (a, b))
    if set(ma) != set(mb):
        found.append(f"model_final.pt keys differ: {sorted(set(ma) ^ set(mb))[:6]}")
    for k in sorted(set(ma) & set(mb)):
        va, vb = ma[k], mb[k]
        same = torch.equal(va, vb) if torch.is_tensor(va) and torch.is_tensor(vb) else va == vb
        if not same:
            found.append(f"model_final.pt {k} differs")
    return found


def flatten(obj, prefix: str = "") -> dict:
    if isinstance(obj, dict):
        return {k: v for key, val in obj.items() for k, v in flatten(val, f"{prefix}{key}/").items()}
    return {prefix.rstrip("/"): obj}


def checkout(rev: str, into: Path) -> None:
    """The files of commit `rev` in `into` (git archive: no worktree bookkeeping left behind); rev None: a copy of the
    working tree's files (tracked and untracked, not ignored), so that edits during the runs do not reach them."""
    into.mkdir(parents=True)
    if rev is None:
        files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True)
        archive = subprocess.run(["tar", "-c", "--null", "-T", "-"], cwd=ROOT, input=files.stdout, capture_output=True)
    else:
        archive = subprocess.run(["git", "archive", rev], cwd=ROOT, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", default="HEAD", help="the git revision to compare the working tree with")
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side (one thread each)")
    parser.add_argument("--out", default="bench-out/bit-identity")
    args = parser.parse_args()
    commit = subprocess.run(["git", "rev-parse", args.before], cwd=ROOT, capture_output=True, text=True, check=True)
    commit = commit.stdout.strip()
    out = (ROOT / args.out).resolve()
    before_out, after_out = out / commit[:12], out / "working-tree"
    with tempfile.TemporaryDirectory() as tmp:
        tree, now = Path(tmp) / "before", Path(tmp) / "after"
        checkout(commit, tree)
        checkout(None, now)
        todo = [("before", tree, c, before_out) for c in args.cases if not list((before_out / c).rglob("DONE"))]
        todo += [("after", now, c, after_out) for c in args.cases]
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(lambda t: run_case(*t[1:]), todo))
    failed = 0
    for case in args.cases:
        a, b = (next((root / case).rglob("DONE")).parent for root in (before_out, after_out))
        found = differences(a, b)
        failed += bool(found)
        print(f"{case}: {'identical' if not found else 'DIFFERS'}")
        for line in found[:10]:
            print(f"    {line}")
    print(f"{len(args.cases) - failed} identical, {failed} differ (against {commit[:12]})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
