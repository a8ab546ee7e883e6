"""PEBBLE learns: pebble_uniform.py with the oracle teacher on cheetah_run, 10k steps, against a random policy.

The task and its numbers are in docs/learning.md ('The learning test'). Pre-training is off here (it is tested
on its own in test_pretrain.py and test_timeline.py): a pre-trained cheetah already runs about, which would let
a run with broken feedback pass. Two runs go side by side, one thread each: the real one, and a control with
every label flipped (--teacher-eps-mistake 1), which must fail the same bar, so the bar is shown to separate
learning from not learning. `CLEANPEBBLE_LEARNING_SCRIPT=path/to/copy.py` runs another file in place of the
script (docs/testing.md: the sign of the reward SAC sees, flipped in a copy, fails this test).
"""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest

from common.env import random_policy_returns
from conftest import ROOT

SEED = 2
FLAGS = (
    "--env cheetah_run --num-seed-steps 1000 --num-unsup-steps 0 --num-train-steps 10000 --num-interact 1000 "
    "--max-feedback 180 --reward-batch 20 --reward-update 50 --hidden-dim 128 --batch-size 128 "
    "--actor-lr 1e-3 --critic-lr 1e-3 --critic-tau 0.01 --critic-target-update-frequency 1 "
    "--eval-frequency 2000 --num-eval-episodes 2 --num-threads 1 --progress-every 0"
).split()
LAST_EVALS = 3  # the bar is on the mean of the last three evaluations (steps 6000, 8000, 10000)


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    script = os.environ.get("CLEANPEBBLE_LEARNING_SCRIPT", str(ROOT / "pebble_uniform.py"))
    out = tmp_path_factory.mktemp("learning")
    arms = {"oracle": [], "flipped": ["--teacher-eps-mistake", "1", "--tag", "flipped"]}
    procs = {
        name: subprocess.Popen(
            [sys.executable, script, "--seed", str(SEED), *FLAGS, "--output-dir", str(out), *extra],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
        )
        for name, extra in arms.items()
    }
    logs = {name: p.communicate()[0] for name, p in procs.items()}
    for name, p in procs.items():
        assert p.returncode == 0, f"{name} run failed:\n{logs[name][-3000:]}"
    base = out / "cheetah_run"
    dirs = {
        "oracle": base / "pebble_uniform" / "feedback180" / f"seed{SEED}",
        "flipped": base / "pebble_uniform_flipped" / "feedback180" / f"seed{SEED}",
    }
    if script != str(ROOT / "pebble_uniform.py"):  # a copy names its run directory after itself
        stem = os.path.splitext(os.path.basename(script))[0]
        dirs = {
            k: base / d.parts[-3].replace("pebble_uniform", stem) / d.parts[-2] / d.parts[-1] for k, d in dirs.items()
        }
    results = {}
    for name, d in dirs.items():
        evals = rows(d / "eval.csv")
        results[name] = dict(
            final=float(np.mean([float(r["episode_reward"]) for r in evals[-LAST_EVALS:]])),
            pearson=float(rows(d / "sessions.csv")[-1]["reward_pearson"]),
            steps=[int(r["step"]) for r in evals],
        )
    random_mean = float(np.mean(random_policy_returns("cheetah_run", [SEED], 2)))
    print(f"random policy {random_mean:.1f}, bar {bar(random_mean):.1f}, runs {results}")  # pytest -s shows it
    return results, random_mean


def bar(random_mean: float) -> float:
    """Far above random: ten times a random policy's return on the same evaluation env, and at least 40."""
    return max(40.0, 10.0 * random_mean)


def test_pebble_with_the_oracle_teacher_runs_far_above_a_random_policy(runs):
    results, random_mean = runs
    oracle = results["oracle"]
    assert oracle["steps"][-LAST_EVALS:] == [6000, 8000, 10000]
    assert random_mean < 10  # cheetah_run: a random policy barely moves (about 3.6 per episode)
    assert oracle["final"] > bar(random_mean), (oracle, random_mean)
    assert oracle["pearson"] > 0.3, oracle  # the learned reward follows the true one on the pool's transitions


def test_flipped_labels_do_not_pass_the_same_bar(runs):
    results, random_mean = runs
    flipped = results["flipped"]
    assert flipped["final"] < bar(random_mean), (flipped, random_mean)
    assert flipped["pearson"] < 0, flipped  # it learns the opposite reward
