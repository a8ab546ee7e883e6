"""The project's statistics over seeds, from the rliable library (Agarwal et al., "Deep RL at the edge of the
statistical precipice", NeurIPS 2021), not written by hand: the interquartile mean, stratified-bootstrap
percentile confidence intervals, the probability of improvement and performance profiles.

Every interval is seeded, so a table made twice from the same runs is the same table. rliable 1.2.0's
StratifiedBootstrap draws its indices from numpy's global random state, not from the random_state it is given, so
each estimate runs with the global state seeded (and then restored, so nothing else sees it).
Scores are per run: a 1-D array (one task) or (runs x tasks); rliable's bootstrap resamples runs within each
task (stratified), and for the probability of improvement it resamples both arms independently.
"""

import contextlib
import warnings

import numpy as np
from rliable import library as rly
from rliable import metrics

REPS = 2000  # bootstrap replications (rliable's default for profiles; its 50000 for intervals cost 25x more)
SEED = 0
SIZE = 0.95


@contextlib.contextmanager
def seeded():
    """numpy's global random state at SEED for the block, then back to what it was."""
    saved = np.random.get_state()
    np.random.seed(SEED)
    try:
        with warnings.catch_warnings():  # arch deprecates the RandomState rliable passes on; the draws are the same
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            yield np.random.RandomState(SEED)
    finally:
        np.random.set_state(saved)


def runs_by_tasks(scores) -> np.ndarray:
    """rliable's layout: (runs x tasks); a 1-D array is one task."""
    x = np.asarray(scores, dtype=np.float64)
    return x[:, None] if x.ndim == 1 else x


def iqm(scores) -> float:
    """Interquartile mean over all runs (and tasks): rliable's aggregate_iqm, a 25% trimmed mean."""
    return float(metrics.aggregate_iqm(runs_by_tasks(scores)))


def interval(scores, stat=np.mean, reps: int = REPS) -> tuple:
    """(lo, hi): the 95% stratified-bootstrap percentile CI of stat over runs. stat takes the (runs x tasks)
    array; a vector stat (e.g. the mean of each column) gives vector bounds. One run has no spread: (value, value).
    """
    x = runs_by_tasks(scores)
    scalar = np.ndim(stat(x)) == 0
    if len(x) < 2:
        lo = hi = np.atleast_1d(stat(x)).astype(np.float64)
    else:
        with seeded() as state:
            _, ci = rly.get_interval_estimates(
                {"x": x}, lambda s: np.atleast_1d(stat(s)), reps=reps, confidence_interval_size=SIZE, random_state=state
            )
        lo, hi = ci["x"]
    return (float(lo[0]), float(hi[0])) if scalar else (lo, hi)


def column_means(x: np.ndarray) -> np.ndarray:
    """The mean of each task's column: a curve's mean at each of its points."""
    return x.mean(0)


def probability_of_improvement(x, y, reps: int = REPS) -> tuple:
    """(P(X > Y), lo, hi): rliable's probability that a run of X beats a run of Y (ties count a half), averaged
    over tasks, with its 95% CI from resampling X's and Y's runs independently."""
    pair = (runs_by_tasks(x), runs_by_tasks(y))
    with seeded() as state:
        point, ci = rly.get_interval_estimates(
            {"xy": pair},
            metrics.probability_of_improvement,
            reps=reps,
            confidence_interval_size=SIZE,
            random_state=state,
        )
    lo, hi = np.ravel(ci["xy"])
    return float(point["xy"]), float(lo), float(hi)


def performance_profiles(score_dict: dict, taus, reps: int = REPS) -> tuple:
    """({arm: fraction of runs with a score above each tau}, {arm: (2 x taus) CI}): rliable's score distributions
    (run_score_deviation over taus), with seeded stratified-bootstrap bands."""
    taus = np.asarray(taus, dtype=np.float64)
    with seeded() as state:
        profiles, cis = rly.get_interval_estimates(
            {k: runs_by_tasks(v) for k, v in score_dict.items()},
            lambda s: rly.score_distributions(s, taus),
            reps=reps,
            confidence_interval_size=SIZE,
            random_state=state,
        )
    return profiles, cis


def plot_profiles(ax, profiles: dict, cis: dict, taus, colors: dict, xlabel: str) -> None:
    """rliable's performance-profile plot on ax."""
    from rliable import plot_utils

    plot_utils.plot_performance_profiles(
        profiles,
        np.asarray(taus),
        performance_profile_cis=cis,
        colors=colors,
        xlabel=xlabel,
        ylabel="fraction of runs with return > tau",
        ax=ax,
        legend=True,
    )
