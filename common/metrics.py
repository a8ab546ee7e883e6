"""Correlations the logs report (r_hat against the true reward), in float64."""

import numpy as np

CHUNK_ROWS = 10_000  # (s, a) rows per prediction


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson's correlation in float64; NaN when either side is constant."""
    a, b = a - a.mean(), b - b.mean()
    denom = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denom) if denom > 0 else float("nan")


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0 .. n-1, tied values sharing their mean rank (what Spearman's rho ranks with)."""
    ranks = np.empty(len(x))
    ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    return (np.bincount(inverse, weights=ranks) / counts)[inverse]


def reward_correlation(model, pool) -> tuple:
    """(Pearson, Spearman) of the reward model's r_hat(s, a) (model.predict) with the true reward over every
    transition of the query pool's complete episodes: whether the feedback is working, before the returns move."""
    import torch

    episodes = pool.episodes()
    x = pool.inputs[episodes].reshape(-1, pool.inputs.shape[-1])
    true = pool.rewards[episodes].reshape(-1).astype(np.float64)
    chunks = (torch.as_tensor(x[s : s + CHUNK_ROWS], device=model.device) for s in range(0, len(x), CHUNK_ROWS))
    pred = np.concatenate([model.predict(c).cpu().numpy() for c in chunks]).astype(np.float64)
    return pearson(pred, true), pearson(average_ranks(pred), average_ranks(true))
