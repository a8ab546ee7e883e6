import csv
import fcntl
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# Every test, and every script a test starts, computes on one thread: `pytest -n auto` (the README's command, through
# pytest-xdist) runs one test per core, so the cores are filled without being oversubscribed, and runs compared
# with each other (a resumed run against an uninterrupted one, a Slurm task against small_runs) use the same
# arithmetic whichever worker made them. Set before any test module imports torch.
os.environ.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")

# The documented small flag set (README, 'Quick check'): seed steps, pre-training, three feedback sessions
# (steps 1500, 2000, 2500) and evaluations at 1000, 2000, 3000, in well under a minute on 2 CPU cores.
SMALL_FLAGS = (
    "--num-seed-steps 500 --num-unsup-steps 1000 --num-train-steps 3000 --num-interact 500 "
    "--max-feedback 30 --reward-batch 10 --hidden-dim 64 --batch-size 64 --reset-update 10 "
    "--reward-update 20 --eval-frequency 1000 --num-eval-episodes 1"
).split()
SMALL = dict(zip(SMALL_FLAGS[::2], SMALL_FLAGS[1::2]))  # {flag: value}: a test's variant is {**SMALL, ...}
FEEDBACK_FLAGS = ("--num-interact", "--max-feedback", "--reward-batch", "--reward-update")


# The fast tier (`pytest -m "not slow"`) leaves out these modules, which run scripts or benchmarks end to end, and
# every test that uses the small_runs fixture; a test elsewhere that runs a script carries @pytest.mark.slow itself.
SLOW_MODULES = {
    "test_compile",
    "test_cuda",
    "test_end_to_end",
    "test_feedback_efficiency",
    "test_host_syncs",
    "test_human",
    "test_label_page",
    "test_learning",
    "test_learning_benchmark",
    "test_resume",
    "test_rivals_runs",
    "test_sweep",
    "test_timeline",
    "test_track",
}


# The modules that take longest, longest first (docs/testing.md has their times). Under -n (with
# --no-loadscope-reorder in pytest.ini) xdist hands modules to the workers in collection order, so these start first
# and the short modules fill the end, rather than one long module running alone on one core while the other idles.
# The first two make no small_runs, so neither worker starts by waiting on the other's lock.
LONGEST_FIRST = [
    "test_rivals_runs",
    "test_human",
    "test_label_page",
    "test_feedback_efficiency",
    "test_king",
    "test_learning",
    "test_sweep",
    "test_resume",
    "test_pref_ppo",
    "test_selectors",
    "test_track",
]
STALE = (SLOW_MODULES | set(LONGEST_FIRST)) - {p.stem for p in Path(__file__).parent.glob("test_*.py")}
assert not STALE, f"tests/conftest.py names test modules that do not exist: {sorted(STALE)}"


def pytest_collection_modifyitems(items):
    for item in items:
        if item.module.__name__ in SLOW_MODULES or "small_runs" in item.fixturenames:
            item.add_marker(pytest.mark.slow)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__, len(rank)))  # stable: the rest keep their order


def argv(flags: dict) -> list:
    """{flag: value} as a command line."""
    return [x for kv in flags.items() for x in kv]


def without_feedback(flags: dict) -> dict:
    """flags without the feedback ones: what sac_true_reward.py, which asks for no feedback, takes."""
    return {k: v for k, v in flags.items() if k not in FEEDBACK_FLAGS}


SAC_FLAGS = argv(without_feedback(SMALL))  # the small flag set of sac_true_reward.py


def run_script(script: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, str(ROOT / script), *args], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def until(condition, seconds: float = 30.0, what="", every: float = 0.1):
    """condition()'s first true value, polled every `every` s; fails the test after `seconds`, saying `what` (a
    string, or a function called then: a log's tail)."""
    end = time.time() + seconds
    while time.time() < end:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"not within {seconds} s: {what() if callable(what) else what}")


def read_csv(path: Path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="session")
def small_runs(tmp_path_factory) -> list:
    """Two identical small runs of the baseline (for the end-to-end and determinism tests), made once per session:
    under pytest-xdist the first worker that needs them makes them, under a lock, in the session's shared temporary
    folder, and the others read them (the tests only read them)."""
    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent  # this session's folder, above each worker's own
    with open(shared / "small_runs.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return make_small_runs(shared / "small_runs")


def make_small_runs(root: Path) -> list:
    """The two runs under root, unless a finished copy is there already (root/complete)."""
    dirs = [root / f"small{i}" / "walker_walk" / "pebble_uniform" / "feedback30" / "seed7" for i in range(2)]
    if (root / "complete").exists():
        return dirs
    shutil.rmtree(root, ignore_errors=True)  # a copy cut short by a failure
    for i in range(2):
        out = root / f"small{i}"
        out.mkdir(parents=True)
        progress = ["--progress-every", "0"] if i == 0 else []  # not part of the run's identity: same run either way
        proc = run_script(
            "pebble_uniform.py",
            "--env",
            "walker_walk",
            "--seed",
            "7",
            *SMALL_FLAGS,
            *progress,
            "--output-dir",
            str(out),
        )
        (out / "stdout.txt").write_text(proc.stdout)
    (root / "complete").touch()
    return dirs
