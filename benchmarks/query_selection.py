"""Time of one feedback session's query selection, every selector, at the paper sizes, side by side.

    python benchmarks/query_selection.py                    # walker_walk and quadruped_walk
    python benchmarks/query_selection.py --reps 3 --out bench-out/query_selection.md

Paper sizes: reward_batch 100 from large_batch 10 -> 1000 candidate pairs of 50 steps (walker: 1500
features per segment, quadruped: 4500; a pair is both segments), 5 k-means attempts. Candidates are real
segments of random-action episodes. Each selector is the script's own select_queries (reward models
untrained, default ensembles). The clustering core is also timed on fixed features against the same
pipeline done by scikit-learn (StandardScaler, PCA(0.95, svd_solver='full'), 5 x KMeans(k=2, n_init=1,
k-means++, max_iter=1000, tol=1e-5) each scored by silhouette, Davies-Bouldin and Calinski-Harabasz).
"""

import argparse
import importlib
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from common import speed  # noqa: E402
from common.env import DMCEnv  # noqa: E402
from feedback_efficiency import SELECTORS  # noqa: E402  (the variant scripts' selectors, listed once)


def rollout_pool(module, env_name: str, episodes: int, seed: int = 0):
    env = DMCEnv(env_name, seed)
    rng = np.random.default_rng(seed)
    pool = module.QueryPool(100, env.episode_length, env.obs_dim, env.act_dim)
    for _ in range(episodes):
        obs, done = env.reset(), False
        while not done:
            a = rng.uniform(-1, 1, env.act_dim).astype(np.float32)
            next_obs, r, done = env.step(a)
            pool.add(obs, a, r, done)
            obs = next_obs
    return pool, env.obs_dim + env.act_dim


def median_time(fn, reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def sklearn_pipeline(features: np.ndarray, seed: int) -> np.ndarray:
    from sklearn.cluster import KMeans
    from sklearn.decomposition import PCA
    from sklearn.metrics import calinski_harabasz_score, davies_bouldin_score, silhouette_score
    from sklearn.preprocessing import StandardScaler

    x = PCA(n_components=0.95, svd_solver="full").fit_transform(StandardScaler().fit_transform(features))
    runs, scores = [], []
    for attempt in range(5):
        labels = KMeans(
            2, n_init=1, init="k-means++", max_iter=1000, tol=1e-5, random_state=seed + attempt
        ).fit_predict(x)
        runs.append(labels)
        scores.append(
            (silhouette_score(x, labels), davies_bouldin_score(x, labels), calinski_harabasz_score(x, labels))
        )
    return runs[importlib.import_module("pebble_minmax_kmeans").best_attempt(scores, "combined")]


def bench(env_name: str, reps: int, episodes: int) -> list:
    rows = []
    base = importlib.import_module("pebble_uniform")
    pool, dim = rollout_pool(base, env_name, episodes)
    for name in SELECTORS:
        mod = importlib.import_module(f"pebble_{name}")
        args = mod.resolve(mod.Args(env=env_name))
        model = speed.fast_kernels(mod.RewardEnsemble(dim, args, torch.device("cpu")))
        rng = np.random.default_rng(0)
        prefs = mod.PreferenceBuffer(args.max_feedback, args.segment, dim, torch.device("cpu"))
        first = mod.sample_uniform(
            pool, args.reward_batch, args, rng
        )  # the first session's labels (k-center's reference)
        prefs.add(first.sa1, first.sa2, np.zeros(args.reward_batch, dtype=np.int64))
        t = median_time(lambda: mod.select_queries(pool, model, prefs, args.reward_batch, args, rng), reps)
        rows.append((env_name, f"pebble_{name}.select_queries (100 of 1000)", t))
    mm = importlib.import_module("pebble_minmax_kmeans")
    args = mm.resolve(mm.Args(env=env_name))
    cand = mm.sample_uniform(pool, 1000, args, np.random.default_rng(1))
    features = np.concatenate([cand.sa1.reshape(1000, -1), cand.sa2.reshape(1000, -1)], 1).astype(np.float64)
    components = mm.pca(mm.zscore(features), 0.95)[0].shape[1]
    rng = np.random.default_rng(0)
    ours = median_time(lambda: mm.cluster_select(features, 100, args, rng), reps)
    theirs = median_time(lambda: sklearn_pipeline(features, 0), reps)
    rows += [
        (env_name, f"minmax core on fixed features ({features.shape[1]} features, {components} PCA components)", ours),
        (env_name, "scikit-learn pipeline on the same features", theirs),
    ]
    return rows, ours / theirs


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["walker_walk", "quadruped_walk"])
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--episodes", type=int, default=20, help="random-action episodes in the query pool")
    p.add_argument("--out", type=Path)
    opts = p.parse_args()
    lines = [
        f"torch {torch.__version__}, numpy {np.__version__}, {torch.get_num_threads()} threads",
        "",
        "| env | what | median time |",
        "|---|---|---|",
    ]
    ratios = {}
    for env_name in opts.envs:
        rows, ratios[env_name] = bench(env_name, opts.reps, opts.episodes)
        lines += [f"| {e} | {what} | {t * 1e3:.0f} ms |" for e, what, t in rows]
    lines += [""] + [f"{env}: hand-written core / scikit-learn = {r:.2f}x" for env, r in ratios.items()]
    text = "\n".join(lines)
    print(text)
    if opts.out:
        opts.out.parent.mkdir(parents=True, exist_ok=True)
        opts.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
