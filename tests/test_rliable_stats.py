"""plots/rliable_stats.py: the project's statistics come from rliable; checked against independent computations
(scipy's trimmed mean, a count of pairs, a plain NumPy percentile bootstrap) and for being seeded."""

import sys

import numpy as np
import scipy.stats

from conftest import ROOT

sys.path.insert(0, str(ROOT / "plots"))
import rliable_stats as st  # noqa: E402


def test_iqm_is_the_25_percent_trimmed_mean():
    assert st.iqm([1, 2, 3, 4, 100]) == scipy.stats.trim_mean([1, 2, 3, 4, 100], 0.25)
    assert st.iqm([1, 2, 3, 4, 5, 6, 7, 80]) == 4.5  # cut two from each end
    assert st.iqm([5.0]) == 5.0
    x = np.random.default_rng(3).normal(size=37)
    assert np.isclose(st.iqm(x), scipy.stats.trim_mean(x, 0.25))


def test_interval_matches_a_plain_percentile_bootstrap_and_is_seeded():
    x = np.random.default_rng(0).normal(100, 10, size=10)
    np.random.seed(123)
    lo, hi = st.interval(x, st.iqm)
    np.random.seed(456)  # whatever numpy's global state is before (another process, another caller): the same CI
    assert lo < st.iqm(x) < hi and (lo, hi) == st.interval(x, st.iqm)
    rng = np.random.default_rng(1)
    means = x[rng.integers(0, len(x), size=(20000, len(x)))].mean(1)
    ref = np.percentile(means, [2.5, 97.5])
    mlo, mhi = st.interval(x)
    assert abs(mlo - ref[0]) < 0.6 and abs(mhi - ref[1]) < 0.6  # 2000 replications against 20000
    assert st.interval(np.full(6, 7.0), st.iqm) == (7.0, 7.0)
    assert st.interval([3.0]) == (3.0, 3.0)


def test_a_vector_statistic_gives_one_interval_per_column():
    y = np.random.default_rng(2).normal(size=(8, 3)) + np.array([0.0, 10.0, 20.0])
    lo, hi = st.interval(y, st.column_means)
    assert lo.shape == hi.shape == (3,)
    assert np.all(lo < y.mean(0)) and np.all(y.mean(0) < hi) and np.all(np.diff(lo) > 5)
    for j in range(3):  # each column bootstrapped on its own (stratified): its CI as the column alone gives
        a, b = st.interval(y[:, j])
        assert abs(a - lo[j]) < 0.5 and abs(b - hi[j]) < 0.5


def test_probability_of_improvement_counts_pairs_with_ties_a_half():
    x, y = np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 2.0, 0.0])
    by_hand = np.mean([(a > b) + 0.5 * (a == b) for a in x for b in y])
    p, lo, hi = st.probability_of_improvement(x, y)
    assert np.isclose(p, by_hand) and lo <= p <= hi
    assert st.probability_of_improvement(x + 100, y)[:2] == (1.0, 1.0)  # every run beats every run
    assert np.isclose(st.probability_of_improvement(y, x)[0], 1 - by_hand)


def test_performance_profiles_are_the_fraction_of_runs_above_tau():
    scores = {"a": np.array([1.0, 5.0, 9.0, 9.0]), "b": np.array([0.0, 0.0, 2.0, 10.0])}
    taus = [0.5, 4.0, 9.0]
    profiles, cis = st.performance_profiles(scores, taus)
    np.testing.assert_allclose(profiles["a"], [1.0, 0.75, 0.0])  # strictly above tau
    np.testing.assert_allclose(profiles["b"], [0.5, 0.25, 0.25])
    assert cis["a"].shape == (2, 3) and np.all(cis["a"][0] <= profiles["a"]) and np.all(profiles["a"] <= cis["a"][1])


def test_the_estimates_leave_numpys_global_random_state_as_it_was():
    np.random.seed(7)
    expected = np.random.random_sample()
    np.random.seed(7)
    st.interval(np.arange(5.0))
    st.probability_of_improvement(np.arange(5.0), np.arange(4.0))
    st.performance_profiles({"a": np.arange(5.0)}, [1.0])
    assert np.random.random_sample() == expected
