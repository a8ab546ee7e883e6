"""benchmarks/feedback_efficiency.py: a paired, deterministic protocol over the scripts' own selectors."""

import importlib
import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from common import cpu_kind
from conftest import ROOT, until

sys.path.insert(0, str(ROOT / "benchmarks"))
import feedback_efficiency as fe  # noqa: E402


@pytest.fixture(scope="module")
def linear_pool():
    """Episodes of mixed quality (each its own feature mean) whose true reward is linear in (s, a)."""
    rng = np.random.default_rng(0)
    inputs = (rng.normal(size=(20, 60, 3)) + rng.normal(scale=1.5, size=(20, 1, 3))).astype(np.float32)
    w = rng.normal(size=3).astype(np.float32) * 0.15
    return dict(inputs=inputs, rewards=inputs @ w, obs_dim=2, act_dim=1)


def opts(*argv):
    return fe.parse_args(["--segment", "10", "--reward-update", "20", "--reward-batch", "10", *argv])


# the rivals' reward training made small here: fewer steps per label, fewer unlabelled pairs for SURF, and fewer
# reward steps per label for SURF, whose steps never stop early (at 50 it took ten times another arm's seconds)
RIVAL_FLAGS = {"qpa": {}, "surf": dict(inv_label_ratio=2, mu=1)}
ITERS = {"surf": "20"}  # --reward-update-iters; every other arm 50


@pytest.mark.parametrize("arm", [a for a in fe.ARMS if a not in fe.KING])  # king's: its own test below
def test_every_arm_learns_a_linear_reward_above_90_percent(linear_pool, arm, monkeypatch):
    if arm in RIVAL_FLAGS:
        monkeypatch.setitem(fe.ARMS, arm, (arm, RIVAL_FLAGS[arm]))
    rows = fe.protocol(arm, linear_pool, budget=100, seed=0, opts=opts("--reward-update-iters", ITERS.get(arm, "50")))
    acc = [r["accuracy"] for r in rows]
    assert len(rows) == 10 and rows[-1]["labels_used"] == 100
    if arm == "qpa":  # its queries come from the last 10 of the 20 episodes, the test pairs from all 20
        assert min(acc) > 0.8, acc
    else:
        assert acc[-1] > 0.9 and acc[-1] > acc[0], acc


@pytest.mark.parametrize(
    "budget,reward_batch,sizes",
    [(500, 100, [100] * 5), (1000, 100, [100] * 10), (500, 0, [50] * 10), (250, 100, [100, 100, 50]), (50, 100, [50])],
)
def test_sessions_follow_the_dissertation_and_bprefs_protocol_is_one_flag_away(budget, reward_batch, sizes):
    assert fe.session_sizes(budget, reward_batch) == sizes


def test_default_protocol_is_sessions_of_100(linear_pool):
    assert fe.parse_args([]).reward_batch == 100 and fe.parse_args(["--reward-batch", "0"]).reward_batch == 0
    rows = fe.protocol(
        "uniform", linear_pool, budget=300, seed=0, opts=fe.parse_args(["--segment", "10", "--reward-update", "5"])
    )
    assert [r["labels_used"] for r in rows] == [100, 200, 300]


def test_arms_pass_their_flags_to_the_scripts(linear_pool, monkeypatch):
    module = importlib.import_module("pebble_minmax_kmeans")
    seen = []
    original = module.select_queries
    monkeypatch.setattr(
        module,
        "select_queries",
        lambda pool, model, prefs, n, args, rng: (
            seen.append((args.cluster_features, args.ensemble, model.dropout_when_predicting))
            or original(pool, model, prefs, n, args, rng)
        ),
    )
    for arm in ("minmax_kmeans", "minmax_kmeans_pair", "minmax_kmeans_diverse", "minmax_kmeans_literal"):
        fe.protocol(arm, linear_pool, budget=20, seed=0, opts=opts())
    assert seen == [
        ("first", "pebble", False),
        ("pair", "pebble", False),
        ("first", "diverse", False),
        ("first", "diverse-literal", True),
    ]


def test_default_grid_runs_every_arm_at_1000_and_the_claims_arms_at_500():
    cells = fe.grid(fe.parse_args([]))
    at500 = sorted({arm for _, arm, budget, _ in cells if budget == 500})
    assert at500 == sorted(
        ["uniform", "minmax_kmeans", "minmax_kmeans_pair", "minmax_kmeans_diverse", "minmax_kmeans_literal"]
    )
    assert (
        {arm for _, arm, budget, _ in cells if budget == 1000}
        == set(fe.DEFAULT_ARMS)
        == set(fe.ARMS) - {"qpa", "surf", *fe.KING}
    )
    assert len(cells) == 2 * 5 * (len(fe.DEFAULT_ARMS) + 5) and len(set(cells)) == len(cells)
    assert [c[2] for c in cells] == sorted((c[2] for c in cells), reverse=True)  # the longest first
    assert len(fe.grid(fe.parse_args(["--every-budget"]))) == 2 * 5 * 2 * len(fe.DEFAULT_ARMS)


def cell(accs, seeds=None) -> dict:
    """A cell's results: {seed: its one session's row}, for the given final accuracies."""
    return {seed: [{"accuracy": a}] for seed, a in zip(seeds or range(len(accs)), accs)}


def test_claims_are_paired_differences_against_uniform_at_1000():
    results = {
        ("walker_walk", "uniform", 1000): cell([0.80, 0.90, 0.85]),
        ("walker_walk", "minmax_kmeans", 1000): cell([0.82, 0.93, 0.86]),
        ("walker_walk", "minmax_kmeans", 500): cell([0.70, 0.80, 0.75]),
    }
    text = "\n".join(fe.claims(results, ["walker_walk"]))
    line = next(x for x in text.splitlines() if x.startswith("| walker_walk | minmax_kmeans |"))
    a, b = line.split(" | ")[2:4]
    assert a.startswith("+0.020 [+0.010, +0.030]") and b.startswith("-0.100 [-0.100, -0.100]")


def test_a_paired_difference_pairs_seeds_by_name_and_counts_them_where_cells_differ():
    results = {
        ("walker_walk", "uniform", 100): cell([0.80, 0.90, 0.70], seeds=[0, 1, 2]),
        ("walker_walk", "disagreement", 100): cell([0.95, 0.85, 0.60], seeds=[1, 2, 3]),
    }
    # seeds 1 and 2 only: 0.95 - 0.90 and 0.85 - 0.70, not position by position (0.95 - 0.80, ...)
    assert fe.paired(results, *[("walker_walk", arm, 100) for arm in ("disagreement", "uniform")]).startswith(
        "+0.100 [+0.050, +0.150] (2 seeds)"
    )
    assert fe.paired(results, ("walker_walk", "uniform", 100), ("walker_walk", "uniform", 40)) == "-"


def test_king_arms_get_their_paired_table_and_other_grids_none():
    results = {
        ("walker_walk", "uniform", 1000): cell([0.90, 0.80]),
        ("walker_walk", "uniform_king", 1000): cell([0.70, 0.75]),
        ("walker_walk", "uniform_king_cap0", 1000): cell([0.60, 0.75]),
    }
    lines = fe.king_comparisons(results, ["walker_walk"], [500, 1000])
    header = "| env | answers | uniform_king - uniform | uniform_king - uniform_king_cap0 | uniform_king_cap3 - "
    assert lines[4] == header + "uniform_king |" and len(lines) == 8  # one row (the budget with king cells), then ""
    assert lines[6].startswith("| walker_walk | 1000 | -0.125 [-0.200, -0.050] | +0.050 [+0.000, +0.100] | - |")
    del results[("walker_walk", "uniform_king", 1000)], results[("walker_walk", "uniform_king_cap0", 1000)]
    assert fe.king_comparisons(results, ["walker_walk"], [1000]) == []


def test_a_report_covers_every_cell_in_out_not_only_the_invocations(tmp_path):
    """A second task run into the same --out keeps the first task's tables (results.md once had only the second)."""
    out, header = tmp_path / "out", "session,labels_used,accuracy,pearson,spearman,logloss,diversity,return_gap"
    for env, accs in (("walker_walk", (0.9, 0.8, 0.7, 0.7)), ("quadruped_walk", (0.6, 0.7, 0.6, 0.5))):
        (out / env).mkdir(parents=True)
        for arm, seed, acc in zip(("uniform", "uniform", "uniform_king", "uniform_king"), (0, 1, 0, 1), accs):
            row = dict(zip(header.split(","), (1, 1000, acc, 0.5, 0.5, 0.6, 40.0, 9.0)), select_time=0.0)
            fe.write_cell(fe.cell_path(out, env, arm, 1000, seed), [row])
            fe.write_cell(fe.cell_path(out, env, arm, 500, seed), [dict(row, labels_used=500)])  # another budget
    argv = ["--env", "quadruped_walk", "--arms", "uniform", "--budgets", "1000", "--seeds", "2", "--report"]
    assert fe.main([*argv, "--out", str(out), "--data", str(tmp_path / "data")]) == 0
    text = (out / "results.md").read_text()
    assert text.index("| uniform | 1000 | 2 |") < text.index("| uniform | 500 | 2 |")  # the invocation's first
    assert "### walker_walk" in text and "| uniform_king | 1000 | 2 |" in text.split("### walker_walk")[1]
    assert "| walker_walk | 1000 | -0.150 [-0.200, -0.100] |" in text  # king - uniform: 0.7 - 0.9, 0.7 - 0.8
    assert "| quadruped_walk | 1000 | -0.100 [-0.200, +0.000] |" in text
    assert text.count("| 0.600 | - | - | - |") == 8  # cells of one session: no later sessions to average (not nan)


def test_out_keeps_each_tasks_pool_and_refuses_cells_of_another(tmp_path):
    data = dict(inputs=np.arange(12, dtype=np.float32).reshape(2, 3, 2), rewards=np.ones((2, 3), np.float32))
    np.savez_compressed(tmp_path / "pool.npz", **data, obs_dim=1, act_dim=1)
    saved = dict(np.load(tmp_path / "pool.npz"))
    assert fe.fingerprint(saved) == fe.fingerprint(dict(data, obs_dim=np.array(1), act_dim=np.array(1)))
    assert fe.fingerprint(dict(saved, rewards=saved["rewards"] * 2)) != fe.fingerprint(saved)
    opts = fe.parse_args(["--out", str(tmp_path / "out"), "--data", str(tmp_path / "data")])
    opts.out.mkdir()
    fe.check_pools(opts, fe.check_out_dir(opts), {"walker_walk": saved})  # a new --out records the pool
    options = opts.out / "options.json"
    assert json.loads(options.read_text())["pools"] == {"walker_walk": fe.fingerprint(saved)}
    fe.check_pools(opts, fe.check_out_dir(opts), {"walker_walk": saved, "quadruped_walk": data})  # another task: added
    assert sorted(json.loads(options.read_text())["pools"]) == ["quadruped_walk", "walker_walk"]
    cheetah, hopper = fe.check_out_dir(opts), fe.check_out_dir(opts)  # two grids read options.json, then record
    fe.check_pools(opts, cheetah, {"cheetah_run": data})
    fe.check_pools(opts, hopper, {"hopper_hop": data})  # keeps the pool the other grid recorded since
    assert sorted(json.loads(options.read_text())["pools"]) == [
        "cheetah_run",
        "hopper_hop",
        "quadruped_walk",
        "walker_walk",
    ]
    with pytest.raises(SystemExit, match="holds walker_walk cells made on pool"):
        fe.check_pools(opts, fe.check_out_dir(opts), {"walker_walk": dict(saved, rewards=saved["rewards"] * 2)})
    # written before pools had fingerprints: the --data it names holds its cells' pool; another folder is refused
    options.write_text(json.dumps(dict(fe.options(opts), data=str(opts.data.resolve()))))
    assert fe.check_out_dir(opts) == {}
    options.write_text(json.dumps(dict(fe.options(opts), data="/elsewhere")))
    with pytest.raises(SystemExit, match="other options or pools"):
        fe.check_out_dir(opts)
    opts.report = True  # a --report reads the cells, whatever they were made on
    assert fe.check_out_dir(opts) is None


def test_protocol_is_deterministic_and_paired_across_selectors(linear_pool):
    timing = {"select_time"}

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in timing} for r in rows]

    a = fe.protocol("minmax_kmeans", linear_pool, budget=100, seed=3, opts=opts())
    b = fe.protocol("minmax_kmeans", linear_pool, budget=100, seed=3, opts=opts())
    assert strip(a) == strip(b)
    u = fe.protocol("uniform", linear_pool, budget=100, seed=3, opts=opts())
    assert strip(u)[0] == strip(a)[0]  # the same first (uniform) session and initial model for every selector
    assert strip(u)[1:] != strip(a)[1:]


def test_return_gap_is_the_mean_absolute_difference_of_true_segment_returns():
    from types import SimpleNamespace

    queries = SimpleNamespace(r1=np.array([[1.0, 2.0], [0.0, 0.5]]), r2=np.array([[0.0, 0.0], [3.0, 1.5]]))
    assert fe.return_gap(queries) == pytest.approx((3.0 + 4.0) / 2)


def test_the_benchmark_runs_the_scripts_own_selection_functions(linear_pool, monkeypatch):
    for name in (
        "select_queries",
        "cluster_select",
        "disagreement",
        "mean_member_entropy",
        "extreme_pairs",
        "train_reward",
        "sample_uniform",
        "pca",
        "kmeans",
    ):
        assert not hasattr(fe, name), f"the benchmark carries its own {name}"
    module = importlib.import_module("pebble_minmax_kmeans")
    calls = []
    original = module.select_queries
    monkeypatch.setattr(module, "select_queries", lambda *a, **k: calls.append(1) or original(*a, **k))
    fe.protocol("minmax_kmeans", linear_pool, budget=100, seed=0, opts=opts())
    assert len(calls) == 9  # every session after the first


def test_quick_mode_end_to_end(tmp_path):
    out = tmp_path / "out"
    quick = [sys.executable, str(ROOT / "benchmarks" / "feedback_efficiency.py"), "--quick"]
    quick += ["--data", str(tmp_path / "data")]  # a grid of the quick pools, into the --out given after it
    # three arms, not the 11 of the default grid (test_default_grid_runs_every_arm_... pins that one): a claims arm
    # with uniform, and one that is not in the claims (no cells at 40)
    grid_arms = ["uniform", "disagreement", "minmax_kmeans_literal"]
    command = [*quick, "--arms", *grid_arms, "--budgets", "40", "60", "--out", str(out)]  # quick's 100 is 5 sessions
    proc = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    claims_arms = [arm for arm in grid_arms if fe.in_claims(arm)]  # also at 40 labels: the first 2 of 5 sessions
    assert claims_arms == ["uniform", "minmax_kmeans_literal"]
    csvs = sorted((out / "walker_walk").glob("*.csv"))
    assert len(csvs) == (len(grid_arms) + len(claims_arms)) * 2
    assert all(len(p.read_text().splitlines()) == (3 if "feedback40_" in p.name else 4) for p in csvs)  # sessions of 20
    assert f"{len(claims_arms) * 2} the first sessions of a larger budget's cell" in proc.stderr
    assert " 40 seed " not in proc.stderr  # those cells were not run again
    alone = tmp_path / "alone"  # the derived cells are what running them on their own gives
    arms = ["--arms", "uniform", "minmax_kmeans_literal", "--budgets", "40", "--seeds", "2"]
    proc = subprocess.run([*quick, "--out", str(alone), *arms], cwd=ROOT, capture_output=True)
    assert proc.returncode == 0 and b"walker_walk minmax_kmeans_literal 40 seed 1" in proc.stderr
    for arm, seed in [(arm, seed) for arm in ("uniform", "minmax_kmeans_literal") for seed in (0, 1)]:
        derived, run = (fe.read_cell(fe.cell_path(d, "walker_walk", arm, 40, seed)) for d in (out, alone))
        strip = [{k: v for k, v in r.items() if k != "select_time"} for r in derived + run]
        assert strip[:2] == strip[2:]
    table = (out / "results.md").read_text()
    assert (out / "accuracy.png").stat().st_size > 10000 and "labels to reach target" in table
    rows = [line.split(" | ") for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    rows = [r for r in rows if r[1] in ("40", "60")]  # the per-arm tables, not the claims
    assert [r[0] for r in rows] == ["| " + s for s in claims_arms + grid_arms]
    for r in rows:  # paired deltas vs uniform at the same budget
        assert r[5] == "-" if r[0] == "| uniform" else r[5].startswith(("+", "-0")), r
    assert all(float(r[10]) > 0 for r in rows)  # return gap of the chosen pairs
    provenance = json.loads((tmp_path / "data" / "quick" / "walker_walk" / "provenance.json").read_text())
    assert "sac_true_reward.py" in " ".join(provenance["command"]) and provenance["pretrained_step"] == 1500
    assert sorted(set(provenance["sources"])) == ["actor_3000", "pretrained_actor_1500", "random"]
    assert len(provenance["episode_returns"]) == 3 * 2 and provenance["cpu"] == cpu_kind()  # pools differ by CPU kind
    # a rerun into the same --out keeps the finished cells and writes the same tables; other options are refused
    again = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and f"{len(csvs)} already in" in again.stderr and " 0 to run" in again.stderr
    assert (out / "results.md").read_text() == table
    (out / "walker_walk" / "uniform_feedback60_seed1.csv").unlink()  # --report: the finished cells only, runs nothing
    report = subprocess.run([*command, "--report"], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert report.returncode == 0 and " 1 to run" in report.stderr
    assert not (out / "walker_walk" / "uniform_feedback60_seed1.csv").exists()
    assert "| uniform | 60 | 1 |" in (out / "results.md").read_text()
    other = subprocess.run([*command, "--reward-batch", "10"], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert other.returncode != 0 and "holds cells run with other options" in other.stderr
    # a grid killed by SIGTERM to its parent alone takes its workers with it: no orphan keeps the cores busy. A worker
    # killed in its cell dies by its PDEATHSIG, one killed while it still imports the script exits at worker_start
    # after the import (up to ~15 s on loaded cores; test_worker_start_... pins each way), so the orphans get 60 s;
    # the cells outlive that by far (1000 answers, a teacher whose 30% mistakes keep each session's training from
    # its 97% stop, so all 500 epochs run: minutes a cell), or an orphan that went on with its cell would pass
    killed = [*quick, "--out", str(tmp_path / "killed"), "--arms", "uniform", "--budgets", "1000"]
    grid = subprocess.Popen(
        [*killed, "--reward-update", "500", "--teacher-eps-mistake", "0.3"], cwd=ROOT, stderr=subprocess.DEVNULL
    )
    until(lambda: len(children(grid.pid)) >= 2, 60, "the grid's two workers", every=0.2)
    time.sleep(3)  # the workers import the scripts and start their cells
    workers = children(grid.pid)
    grid.send_signal(signal.SIGTERM)
    grid.wait(timeout=30)
    try:
        until(lambda: not any(running(w) for w in workers), 60, lambda: f"workers {workers} orphaned", every=0.2)
    finally:
        for w in filter(running, workers):
            os.kill(w, signal.SIGKILL)
    assert len(workers) >= 2, workers


def test_worker_start_ties_a_worker_to_its_grid():
    """A worker asks Linux for SIGTERM when its parent dies (a grid killed in the middle of its cells leaves no orphan),
    and one whose parent died before that, while it imported the script, exits at once."""
    if fe.glibc() is None:
        pytest.skip("PR_SET_PDEATHSIG is Linux's")

    def in_child(parent: int) -> tuple:  # worker_start in a forked child: (its exit status, its PDEATHSIG)
        read, write = os.pipe()
        if (pid := os.fork()) == 0:
            try:
                fe.worker_start(parent)
                sig = ctypes.c_int(0)
                fe.glibc().prctl(2, ctypes.byref(sig))  # 2: PR_GET_PDEATHSIG
                os.write(write, str(sig.value).encode())
            finally:
                os._exit(0)
        os.close(write)
        with os.fdopen(read) as pipe:
            sent = pipe.read()
        return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), sent

    assert in_child(os.getpid()) == (0, str(int(signal.SIGTERM)))
    assert in_child(os.getpid() + 1_000_000) == (1, "")  # not its parent: the grid is gone


def running(pid: int) -> bool:
    """The process exists and is not a zombie (Linux /proc)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def children(pid: int) -> list:
    """The pids whose parent is pid (Linux /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def test_the_rivals_run_their_own_pool_and_label_buffer(linear_pool):
    """QPA's arm asks about the data's last 10 episodes only; SURF's stores widened pairs and unlabelled ones, which
    its buffer reads back as the pool's segments."""
    qpa, surf = (importlib.import_module(f"pebble_{m}") for m in ("qpa", "surf"))
    args = qpa.resolve(qpa.Args(segment=10, max_feedback=100))
    pool, prefs, step = fe.reward_store(qpa, linear_pool, 100, args)
    assert pool.complete == 10 and np.array_equal(pool.inputs[pool.episodes()], linear_pool["inputs"][-10:])
    args = surf.resolve(surf.Args(segment=10, max_feedback=100, num_train_steps=1000))
    pool, prefs, step = fe.reward_store(surf, linear_pool, 100, args)
    q = surf.sample_uniform(pool, 30, surf.widened(args), np.random.default_rng(0))
    prefs.add_unlabeled(q, pool, step)
    s1, s2 = prefs.unlabeled_pairs(torch.arange(30))
    assert np.array_equal(s1.numpy(), q.sa1) and np.array_equal(s2.numpy(), q.sa2) and q.sa1.shape[1] == 20
    rows = fe.protocol("surf", linear_pool, budget=20, seed=0, opts=opts("--reward-update-iters", "10"))
    assert [r["labels_used"] for r in rows] == [10, 20]


def test_king_arms_count_answers_and_log_what_the_chain_inferred(linear_pool):
    rows = {arm: fe.protocol(arm, linear_pool, budget=100, seed=0, opts=opts()) for arm in fe.KING}
    for arm, cap in (("uniform_king", 1.0), ("uniform_king_cap0", 0.0), ("uniform_king_cap3", 3.0)):
        assert [r["labels_used"] for r in rows[arm]] == list(range(10, 101, 10))  # the budget counts answers
        assert all(0 <= r["inferred"] <= cap * 10 for r in rows[arm]), rows[arm]
    assert sum(r["inferred"] for r in rows["uniform_king_cap3"]) > sum(r["inferred"] for r in rows["uniform_king"]) > 0
    assert all(r["inferred"] == 0 for r in rows["uniform_king_cap0"])
    assert min(r["accuracy"] for arm in rows for r in rows[arm]) > 0.8  # every label is right: the oracle's order
