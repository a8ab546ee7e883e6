"""The hand-written NumPy clustering core of the clustering variants, against scikit-learn and by hand."""

import importlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA
from sklearn.metrics import calinski_harabasz_score, davies_bouldin_score, pairwise_distances, silhouette_score
from sklearn.preprocessing import StandardScaler

CLUSTER_SCRIPTS = ["pebble_minmax_kmeans", "pebble_fixed_centroids"]  # the same core, other defaults


@pytest.fixture(params=CLUSTER_SCRIPTS)
def core(request):
    return importlib.import_module(request.param)


def blobs(n=300, d=6, centres=3, seed=0):
    rng = np.random.default_rng(seed)
    c = rng.normal(scale=6, size=(centres, d))
    labels = rng.integers(0, centres, size=n)
    return c[labels] + rng.normal(size=(n, d)), labels


def test_zscore_matches_standard_scaler_and_keeps_constant_features_finite(core):
    x, _ = blobs()
    x[:, 2] = 4.0
    z = core.zscore(x)
    np.testing.assert_allclose(z, StandardScaler().fit_transform(x), atol=1e-12)
    assert np.all(z[:, 2] == 0)


@pytest.mark.parametrize("n,d", [(40, 120), (200, 15)])  # Gram path (n <= d) and covariance path
def test_pca_matches_sklearn_up_to_sign(core, n, d):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(n, 5)) @ rng.normal(size=(5, d)) + 0.1 * rng.normal(size=(n, d))
    for kwargs, sk_components in ((dict(variance=0.95), 0.95), (dict(components=7), 7)):
        proj, ratio = core.pca(x, **kwargs)
        ref = PCA(n_components=sk_components, svd_solver="full").fit(x)
        assert proj.shape[1] == ref.n_components_
        np.testing.assert_allclose(ratio, ref.explained_variance_ratio_, rtol=1e-8, atol=1e-12)
        want = ref.transform(x)
        signs = np.sign((proj * want).sum(0))
        np.testing.assert_allclose(proj * signs, want, atol=1e-8)


def test_pca_of_constant_data_keeps_one_zero_component(core):
    proj, _ = core.pca(np.ones((10, 4)))
    assert proj.shape == (10, 1) and np.all(proj == 0)


@pytest.mark.parametrize("metric", ["euclidean", "manhattan", "cosine"])
def test_pairwise_distance_matches_sklearn(core, metric):
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(50, 9)), rng.normal(size=(20, 9))
    y[0] = 0.0  # a zero vector (cosine)
    np.testing.assert_allclose(core.pairwise_distance(x, y, metric), pairwise_distances(x, y, metric=metric), atol=1e-9)


def test_kmeans_matches_sklearn_from_the_same_initial_centres(core):
    x, _ = blobs(d=4, centres=4, seed=3)
    init = x[[0, 1, 2, 3]]
    labels, centres, _ = core.kmeans(x, init, "euclidean", max_iter=1000, tol=0.0)
    ref = KMeans(n_clusters=4, init=init, n_init=1, max_iter=1000, tol=0.0, algorithm="lloyd").fit(x)
    np.testing.assert_array_equal(labels, ref.labels_)
    inertia = ((x - centres[labels]) ** 2).sum()
    assert inertia == pytest.approx(ref.inertia_, rel=1e-9)
    np.testing.assert_allclose(centres, ref.cluster_centers_, atol=1e-9)


def test_kmeans_without_updates_assigns_once_to_the_initial_centres(core):
    x = np.array([[0.0, 0.0], [1.0, 0.0], [9.0, 0.0], [10.0, 0.0]])
    init = np.array([[0.0, 0.0], [6.0, 0.0]])
    labels, centres, updates = core.kmeans(x, init, "manhattan", max_iter=0, tol=1e-5)
    assert labels.tolist() == [0, 0, 1, 1] and updates == 0 and np.array_equal(centres, init)


def test_kmeans_stops_when_the_centres_move_at_most_tol(core):
    x, _ = blobs(seed=4)
    _, _, updates = core.kmeans(x, x[:3], "euclidean", max_iter=1000, tol=1e-5)
    _, _, capped = core.kmeans(x, x[:3], "euclidean", max_iter=1, tol=1e-5)
    assert 1 < updates < 1000 and capped == 1


@pytest.mark.parametrize("metric", ["euclidean", "manhattan", "cosine"])
def test_cluster_scores_match_sklearn(core, metric):
    x, true = blobs(seed=5)
    for labels in (true, np.random.default_rng(0).integers(0, 4, size=len(x))):
        assert core.silhouette(x, labels, metric) == pytest.approx(silhouette_score(x, labels, metric=metric), abs=1e-6)
        assert core.davies_bouldin(x, labels) == pytest.approx(davies_bouldin_score(x, labels), abs=1e-6)
        assert core.calinski_harabasz(x, labels) == pytest.approx(calinski_harabasz_score(x, labels), rel=1e-6)


def test_scores_are_undefined_for_a_single_cluster(core):
    x, _ = blobs()
    labels = np.zeros(len(x), dtype=int)
    assert np.isnan(core.silhouette(x, labels, "euclidean")) and np.isnan(core.davies_bouldin(x, labels))
    assert np.isnan(core.calinski_harabasz(x, labels))


def test_best_attempt_combines_the_three_scores_by_their_range(core):
    # (silhouette, DB, CH): attempt 1 is best on all three; attempt 2 has an undefined score
    scores = [(0.2, 1.5, 100.0), (0.5, 0.8, 300.0), (float("nan"), float("nan"), float("nan")), (0.4, 0.7, 150.0)]
    assert core.best_attempt(scores, "combined") == 1
    assert core.best_attempt(scores, "davies-bouldin") == 3
    assert core.best_attempt(scores, "silhouette") == 1
    # normalised: attempt 0 -> 1 + 0 + 0 = 1; attempt 1 -> 0 + 1 + 1 = 2; attempt 2 -> 0.5 + 0.5 + 0.5 = 1.5
    assert core.best_attempt([(0.9, 2.0, 10.0), (0.1, 1.0, 30.0), (0.5, 1.5, 20.0)], "combined") == 1
    assert core.best_attempt([(0.3, 1.0, 5.0)] * 3, "combined") == 0  # ties: the earliest


def first_pick_seed(n, want):
    return next(s for s in range(1000) if np.random.default_rng(s).integers(n) == want)


def test_minmax_selection_is_the_farthest_point_sequence(core):
    x = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 1.0], [5.0, 5.0], [10.0, 10.0]])
    rng = np.random.default_rng(first_pick_seed(5, 0))
    picks = core.pick_in_cluster(x, np.arange(5), x.mean(0), 5, "minmax", "euclidean", rng)
    assert picks.tolist() == [0, 4, 1, 3, 2]


def test_minmax_initialisation_alternates_largest_and_smallest_norms(core):
    x = np.array([[3.0, 0.0], [0.5, 0.0], [10.0, 0.0], [0.0, 2.0], [0.0, 7.0]])  # norms 3, .5, 10, 2, 7
    rng = np.random.default_rng(first_pick_seed(5, 0))
    centres = core.init_centroids(x, 4, "minmax", "euclidean", rng)
    np.testing.assert_array_equal(centres, x[[0, 2, 1, 4]])


def test_kmeans_plus_plus_draws_proportionally_to_squared_distance(core):
    x = np.array([[0.0], [1.0], [3.0]])
    second = []
    for seed in range(4000):
        c = core.init_centroids(x, 2, "kmeans++", "euclidean", np.random.default_rng(seed))
        if c[0, 0] == 0.0:
            second.append(c[1, 0])
    assert abs(np.mean(np.array(second) == 3.0) - 0.9) < 0.03  # 9 / (1 + 9)


def test_distance_selection_takes_the_points_closest_to_the_centre(core):
    x = np.array([[0.0], [4.0], [1.0], [2.5]])
    picks = core.pick_in_cluster(x, np.arange(4), np.array([2.0]), 2, "distance", "euclidean", np.random.default_rng(0))
    assert sorted(picks.tolist()) == [2, 3]


@pytest.mark.parametrize(
    "sizes,n,want",
    [([5, 5], 5, [3, 2]), ([1, 9], 6, [1, 5]), ([0, 4, 4], 3, [0, 2, 1]), ([2, 2, 7], 11, [2, 2, 7]), ([3], 2, [2])],
)
def test_split_budget(core, sizes, n, want):
    assert core.split_budget(np.array(sizes), n).tolist() == want


def test_split_budget_refuses_more_picks_than_candidates(core):
    with pytest.raises(ValueError):
        core.split_budget(np.array([2, 1]), 4)


def selection_args(core, **kw):
    return core.resolve(core.Args(**kw))


@pytest.mark.parametrize("case", ["constant", "duplicates", "two distinct", "more clusters than points"])
def test_degenerate_candidates_still_give_exactly_n_distinct_picks(core, case):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 30))
    n, k = 12, 2
    if case == "constant":
        x[:, :] = 1.0
    elif case == "duplicates":
        x[30:] = x[:30]
        x[:, 5] = 0.0  # and a constant feature
    elif case == "two distinct":
        x[:30], x[30:] = x[0], x[1]
        k = 5
    else:
        x, n, k = x[:4], 3, 9
    args = selection_args(core, n_clusters=k)
    picks = core.cluster_select(x, n, args, rng)
    assert len(picks) == n and len(set(picks.tolist())) == n and picks.max() < len(x)


def test_non_finite_candidates_are_a_clear_error(core):
    x = np.random.default_rng(0).normal(size=(20, 5))
    x[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        core.cluster_select(x, 5, selection_args(core), np.random.default_rng(0))


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 25),
    extra=st.integers(0, 40),
    d=st.integers(1, 40),
    k=st.integers(1, 5),
    attempts=st.integers(1, 4),
    init=st.sampled_from(["random", "kmeans++", "minmax"]),
    select=st.sampled_from(["random", "distance", "minmax"]),
    distance=st.sampled_from(["euclidean", "manhattan", "cosine"]),
    score=st.sampled_from(["silhouette", "davies-bouldin", "calinski-harabasz", "combined"]),
    per_attempt=st.sampled_from(["fixed", "random"]),
    max_iter=st.sampled_from([0, 1, 1000]),
    duplicates=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_property_every_option_gives_exactly_n_distinct_picks(
    n, extra, d, k, attempts, init, select, distance, score, per_attempt, max_iter, duplicates, seed
):
    core = importlib.import_module("pebble_minmax_kmeans")
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n + extra, d))
    if duplicates:
        x[len(x) // 2 :] = x[0]
    args = core.resolve(
        core.Args(
            n_clusters=k,
            attempts=attempts,
            init=init,
            select=select,
            distance=distance,
            score=score,
            init_per_attempt=per_attempt,
            max_iter=max_iter,
        )
    )
    picks = core.cluster_select(x, n, args, rng)
    assert len(picks) == n and len(np.unique(picks)) == n
