"""Every query selector: exact counts, hand-made ensembles, wiring, and each script end to end."""

import importlib
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import SMALL, argv, read_csv, run_script

SELECTORS = [
    "pebble_uniform",
    "pebble_disagreement",
    "pebble_entropy",
    "pebble_extreme_disagreement",
    "pebble_fixed_centroids",
    "pebble_minmax_kmeans",
    "pebble_kcenter",
]


class FakeEnsemble:
    """segment_returns from a table: the segment's tag (its first feature at step 0) indexes the rows."""

    def __init__(self, table):
        self.table = np.asarray(table, dtype=np.float64)  # (n_tags, E)

    def segment_returns(self, sa):
        return self.table[sa[:, 0, 0].astype(int)].T


def tagged_queries(module, tags1, tags2, segment=3, dim=2):
    sa1, sa2 = np.zeros((len(tags1), segment, dim), np.float32), np.zeros((len(tags2), segment, dim), np.float32)
    sa1[:, 0, 0], sa2[:, 0, 0] = tags1, tags2
    r1, r2, at1, at2 = (
        np.zeros((len(tags1), segment)),
        np.zeros((len(tags2), segment)),
        np.zeros((len(tags1), 2)),
        np.zeros((len(tags2), 2)),
    )
    return module.Queries(sa1, sa2, r1, r2, at1, at2)


def test_disagreement_and_entropy_scores_by_hand():
    ln3 = math.log(3)
    # members' returns: tag 0 -> (0, 0, 0); tag 1 -> (ln3, -ln3, 0); second segments all tag 0
    model = FakeEnsemble([[0, 0, 0], [ln3, -ln3, 0]])
    for name in ("pebble_disagreement", "pebble_extreme_disagreement"):
        mod = importlib.import_module(name)
        q = tagged_queries(mod, [0, 1], [0, 0])
        # P = (0.5, 0.5, 0.5) and (0.75, 0.25, 0.5): population std 0 and sqrt(0.125 / 3)
        np.testing.assert_allclose(mod.disagreement(model, q), [0.0, math.sqrt(0.125 / 3)], atol=1e-12)
    mod = importlib.import_module("pebble_entropy")
    q = tagged_queries(mod, [0, 1], [0, 0])
    h75 = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    np.testing.assert_allclose(
        mod.mean_member_entropy(model, q), [math.log(2), (2 * h75 + math.log(2)) / 3], atol=1e-12
    )


def test_extreme_pairs_takes_top_and_bottom_by_disagreement():
    mod = importlib.import_module("pebble_extreme_disagreement")
    first, second = mod.extreme_pairs(np.array([0.3, 0.9, 0.1, 0.5, 0.7, 0.0]), 2)
    assert first.tolist() == [1, 4] and second.tolist() == [5, 2]


@settings(max_examples=100, deadline=None)
@given(n=st.integers(1, 30), extra=st.integers(0, 60), levels=st.integers(1, 4), seed=st.integers(0, 10**6))
def test_property_extreme_groups_are_disjoint_even_with_ties(n, extra, levels, seed):
    mod = importlib.import_module("pebble_extreme_disagreement")
    score = np.random.default_rng(seed).integers(0, levels, size=2 * n + extra).astype(float)
    first, second = mod.extreme_pairs(score, n)
    assert len(first) == len(second) == n and not set(first) & set(second)
    assert score[first].min() >= score[second].max()


def make_pool(module, episodes=6, horizon=40, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    pool = module.QueryPool(100, horizon, obs_dim, act_dim)
    for _ in range(episodes):
        for t in range(horizon):
            pool.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), rng.uniform(), t == horizon - 1)
    return pool


@pytest.mark.parametrize("name", ["pebble_disagreement", "pebble_entropy", "pebble_extreme_disagreement"])
def test_ranking_selectors_pick_the_top_of_the_candidates_they_draw(name):
    mod = importlib.import_module(name)
    pool, n = make_pool(mod), 7
    args = mod.resolve(mod.Args(segment=5, large_batch=4))
    model = mod.RewardEnsemble(5, args, mod.torch.device("cpu"))
    chosen = mod.select_queries(pool, model, None, n, args, np.random.default_rng(3))
    candidates = mod.sample_uniform(pool, n * 4, args, np.random.default_rng(3))  # the same draws
    score = (mod.mean_member_entropy if name == "pebble_entropy" else mod.disagreement)(model, candidates)
    order = np.argsort(-score, kind="stable")
    np.testing.assert_array_equal(chosen.sa1, candidates.sa1[order[:n]])
    np.testing.assert_array_equal(chosen.r1, candidates.r1[order[:n]])
    second = order[::-1][:n] if name == "pebble_extreme_disagreement" else order[:n]
    np.testing.assert_array_equal(chosen.sa2, candidates.sa2[second])
    np.testing.assert_array_equal(chosen.r2, candidates.r2[second])


def pair_rows(q, idx, features=slice(None)) -> np.ndarray:
    """Both segments of the pairs idx of q, flattened into one row per pair (only `features` of each step)."""
    sa1, sa2 = q.sa1[idx][:, :, features], q.sa2[idx][:, :, features]
    return np.concatenate([sa1.reshape(len(sa1), -1), sa2.reshape(len(sa2), -1)], 1)


@pytest.mark.parametrize("features", ["first", "pair"])
@pytest.mark.parametrize("name", ["pebble_minmax_kmeans", "pebble_fixed_centroids"])
def test_clustering_selectors_keep_candidate_pairs_intact(name, features):
    mod = importlib.import_module(name)
    pool, n = make_pool(mod), 9
    args = mod.resolve(mod.Args(segment=5, large_batch=5, cluster_features=features))
    chosen = mod.select_queries(pool, None, None, n, args, np.random.default_rng(1))
    candidates = mod.sample_uniform(pool, n * 5, args, np.random.default_rng(1))
    rows = {row.tobytes(): i for i, row in enumerate(pair_rows(candidates, slice(None)))}
    picked = [
        rows[row.tobytes()] for row in pair_rows(chosen, slice(None))
    ]  # every chosen pair is one candidate, whole
    assert len(set(picked)) == n
    np.testing.assert_array_equal(chosen.r1, candidates.r1[picked])


@pytest.mark.parametrize("name", ["pebble_minmax_kmeans", "pebble_fixed_centroids"])
def test_cluster_features_first_clusters_the_first_segments_only(name):
    """The chosen pairs are cluster_select's picks on the first segments alone ('first') or on the whole pairs
    ('pair'), and the two readings choose differently here."""
    mod = importlib.import_module(name)
    pool, n = make_pool(mod), 6
    picked = {}
    for features in ("first", "pair"):
        args = mod.resolve(mod.Args(segment=5, large_batch=5, cluster_features=features))
        rng = np.random.default_rng(4)
        candidates = mod.sample_uniform(pool, n * 5, args, rng)
        first = candidates.sa1.reshape(len(candidates.sa1), -1)
        x = first if features == "first" else np.concatenate([first, candidates.sa2.reshape(len(first), -1)], 1)
        expected = mod.cluster_select(x, n, args, rng)  # the rng continues exactly as select_queries' does
        chosen = mod.select_queries(pool, None, None, n, args, np.random.default_rng(4))
        np.testing.assert_array_equal(chosen.sa1, candidates.sa1[expected])
        np.testing.assert_array_equal(chosen.sa2, candidates.sa2[expected])
        picked[features] = sorted(expected.tolist())
    assert picked["first"] != picked["pair"] and mod.Args().cluster_features == "first"


@settings(max_examples=25, deadline=None)
@given(
    name=st.sampled_from(SELECTORS),
    n=st.integers(1, 20),
    large_batch=st.integers(1, 6),
    segment=st.integers(1, 10),
    episodes=st.integers(1, 4),
    seed=st.integers(0, 10**6),
)
def test_property_every_selector_returns_exactly_reward_batch_pairs(name, n, large_batch, segment, episodes, seed):
    mod = importlib.import_module(name)
    pool = make_pool(mod, episodes=episodes, horizon=12, seed=seed)
    args = mod.resolve(mod.Args(segment=segment, large_batch=large_batch, ensemble="pebble"))
    model = mod.RewardEnsemble(5, args, mod.torch.device("cpu"))
    prefs = mod.PreferenceBuffer(10, segment, 5, mod.torch.device("cpu"))  # empty: every label skipped so far
    q = mod.select_queries(pool, model, prefs, n, args, np.random.default_rng(seed))
    assert q.sa1.shape == q.sa2.shape == (n, segment, 5) and q.r1.shape == q.r2.shape == (n, segment)


@pytest.mark.parametrize(
    "name,default",
    [
        ("pebble_uniform", "pebble"),
        ("pebble_disagreement", "pebble"),
        ("pebble_entropy", "pebble"),
        ("pebble_extreme_disagreement", "diverse"),
        ("pebble_fixed_centroids", "diverse"),
        ("pebble_minmax_kmeans", "diverse"),
        ("pebble_kcenter", "pebble"),
    ],
)
def test_default_ensembles(name, default):
    assert importlib.import_module(name).Args().ensemble == default


def test_minmax_and_fixed_centroid_defaults():
    mm, fc = (importlib.import_module(n).Args() for n in ("pebble_minmax_kmeans", "pebble_fixed_centroids"))
    assert (
        mm.init,
        mm.select,
        mm.distance,
        mm.pca_variance,
        mm.pca_components,
        mm.attempts,
        mm.score,
        mm.n_clusters,
        mm.max_iter,
        mm.tol,
    ) == ("minmax", "minmax", "euclidean", 0.95, None, 5, "combined", 2, 1000, 1e-5)
    assert (fc.init, fc.select, fc.distance, fc.pca_components, fc.attempts, fc.score, fc.n_clusters, fc.max_iter) == (
        "kmeans++",
        "random",
        "manhattan",
        50,
        5,
        "silhouette",
        2,
        0,
    )


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--pca-variance", "1.5"], "--pca-variance must be in (0, 1]"),
        (["--n-clusters", "0"], "--n-clusters and --attempts must be >= 1"),
        (["--pca-components", "0"], "--pca-components must be >= 1"),
    ],
)
def test_variant_flags_are_validated(argv, message, tmp_path):
    proc = run_script("pebble_minmax_kmeans.py", *argv, "--output-dir", str(tmp_path), check=False)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and message in err[0] and not any(tmp_path.iterdir())


def brute_force_kcenter(candidates, labelled, n):
    """Greedy k-center the slow way: every round, every unpicked candidate's distance to every reference row."""
    picks = []
    for _ in range(n):
        reference = list(labelled) + [candidates[i] for i in picks]
        best, best_i = -1.0, None
        for i, c in enumerate(candidates):
            if i in picks:
                continue
            d = min((math.dist(c, r) for r in reference), default=math.inf)
            if d > best:  # strictly larger: the first index wins a tie
                best, best_i = d, i
        picks.append(best_i)
    return picks


def test_kcenter_greedy_on_a_hand_made_example():
    kc = importlib.import_module("pebble_kcenter")
    candidates = np.array([[1.0], [5.0], [2.0], [10.0], [9.0]])
    # farthest from the labelled 0 is 10; then 5 (distances 1, 5, 2, -, 1); then 2 (1, -, 2, -, 1)
    assert kc.kcenter_greedy(candidates, np.array([[0.0]]), 3).tolist() == [3, 1, 2]
    assert kc.kcenter_greedy(candidates, np.zeros((0, 1)), 2).tolist() == [0, 3]  # nothing labelled: first, farthest
    ties = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # all at distance 1 from the origin
    assert kc.kcenter_greedy(ties, np.zeros((1, 2)), 1).tolist() == [0]


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 12), labelled=st.integers(0, 6), dim=st.integers(1, 5), seed=st.integers(0, 10**6))
def test_kcenter_greedy_matches_a_brute_force_greedy(n, labelled, dim, seed):
    kc = importlib.import_module("pebble_kcenter")
    rng = np.random.default_rng(seed)
    candidates, ref = rng.normal(size=(n + 8, dim)), rng.normal(size=(labelled, dim))
    assert kc.kcenter_greedy(candidates, ref, n).tolist() == brute_force_kcenter(candidates, ref, n)


@pytest.mark.parametrize("prefilter", ["none", "disagreement", "entropy"])
def test_kcenter_selects_whole_candidate_pairs_by_their_states_against_the_labelled_ones(prefilter):
    kc = importlib.import_module("pebble_kcenter")
    pool, n = make_pool(kc), 6
    args = kc.resolve(kc.Args(segment=5, large_batch=4, prefilter=prefilter))
    model = kc.RewardEnsemble(5, args, kc.torch.device("cpu"))
    prefs = kc.PreferenceBuffer(50, 5, 5, kc.torch.device("cpu"))
    first = kc.sample_uniform(pool, 5, args, np.random.default_rng(9))
    prefs.add(first.sa1, first.sa2, np.zeros(5, dtype=np.int64))
    chosen = kc.select_queries(pool, model, prefs, n, args, np.random.default_rng(3))
    candidates = kc.sample_uniform(pool, n * 4, args, np.random.default_rng(3))  # the same draws
    keep = np.arange(n * 4)
    if prefilter != "none":
        score = (kc.disagreement if prefilter == "disagreement" else kc.mean_member_entropy)(model, candidates)
        keep = np.argsort(-score, kind="stable")[: n * 2]
    obs = slice(None, pool.obs_dim)
    expected = keep[brute_force_kcenter(pair_rows(candidates, keep, obs), pair_rows(first, np.arange(5), obs), n)]
    for part, name in zip(chosen, chosen._fields):
        np.testing.assert_array_equal(part, getattr(candidates, name)[expected], err_msg=name)


# the small flag set without pre-training (the variants share it verbatim; test_pretrain and test_timeline cover
# it): sessions at 1000, 1500 and 2000, the last two by the variant's selector
VARIANT_FLAGS = argv({**SMALL, "--num-seed-steps": "1000", "--num-unsup-steps": "0", "--num-train-steps": "2500"})


@pytest.mark.parametrize("name", SELECTORS[1:])
def test_variant_runs_end_to_end_and_writes_what_the_baseline_writes(name, small_runs, tmp_path):
    run_script(f"{name}.py", "--env", "walker_walk", "--seed", "7", *VARIANT_FLAGS, "--output-dir", str(tmp_path))
    run = tmp_path / "walker_walk" / name / "feedback30" / "seed7"
    baseline = small_runs[0]
    assert {p.name for p in run.iterdir()} == {p.name for p in baseline.iterdir()}
    for table in ("train.csv", "eval.csv", "sessions.csv"):
        assert list(read_csv(run / table)[0]) == list(read_csv(baseline / table)[0])
    sessions = read_csv(run / "sessions.csv")
    assert [int(r["step"]) for r in sessions] == [1000, 1500, 2000] and [int(r["queries"]) for r in sessions] == [
        10
    ] * 3
