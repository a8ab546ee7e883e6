"""benchmarks/feedback_efficiency.py: a paired, deterministic protocol over the scripts' own selectors."""
import importlib
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT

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
    return fe.parse_args(["--segment", "10", "--reward-update", "20", *argv])


@pytest.mark.parametrize("selector", fe.SELECTORS)
def test_every_selector_learns_a_linear_reward_above_90_percent(linear_pool, selector):
    rows = fe.protocol(selector, linear_pool, budget=100, seed=0, opts=opts())
    acc = [r["accuracy"] for r in rows]
    assert len(rows) == 10 and rows[-1]["labels_used"] == 100
    assert acc[-1] > 0.9 and acc[-1] > acc[0], acc


def test_protocol_is_deterministic_and_paired_across_selectors(linear_pool):
    timing = {"select_time"}
    strip = lambda rows: [{k: v for k, v in r.items() if k not in timing} for r in rows]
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
    for name in ("select_queries", "cluster_select", "disagreement", "mean_member_entropy", "extreme_pairs",
                 "train_reward", "sample_uniform", "pca", "kmeans"):
        assert not hasattr(fe, name), f"the benchmark carries its own {name}"
    module = importlib.import_module("pebble_minmax_kmeans")
    calls = []
    original = module.select_queries
    monkeypatch.setattr(module, "select_queries", lambda *a, **k: calls.append(1) or original(*a, **k))
    fe.protocol("minmax_kmeans", linear_pool, budget=100, seed=0, opts=opts())
    assert len(calls) == 9  # every session after the first


def test_quick_mode_end_to_end(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "feedback_efficiency.py"), "--quick", "--out",
                           str(out), "--data", str(tmp_path / "data")], cwd=ROOT, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    csvs = sorted((out / "walker_walk").glob("*.csv"))
    assert len(csvs) == len(fe.SELECTORS) * 2 and all(len(p.read_text().splitlines()) == 11 for p in csvs)
    table = (out / "results.md").read_text()
    assert (out / "accuracy.png").stat().st_size > 10000 and "labels to reach target" in table
    rows = [line.split(" | ") for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [r[0] for r in rows] == ["| " + s for s in fe.SELECTORS]
    assert rows[0][5] == "-" and all(r[5].startswith(("+", "-0")) for r in rows[1:])  # paired deltas vs uniform
    assert all(float(r[10]) > 0 for r in rows)  # return gap of the chosen pairs
    provenance = json.loads((tmp_path / "data" / "quick" / "walker_walk" / "provenance.json").read_text())
    assert "sac_true_reward.py" in " ".join(provenance["command"]) and provenance["pretrained_step"] == 1500
    assert sorted(set(provenance["sources"])) == ["actor_3000", "pretrained_actor_1500", "random"]
    assert len(provenance["episode_returns"]) == 3 * 2
