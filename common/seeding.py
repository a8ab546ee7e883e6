"""Seeding: one seed drives every random stream of a run, each stream its own generator."""

import random

import numpy as np
import torch

from common import threads

STREAMS = (
    "replay",
    "queries",
    "actions",
)  # SAC minibatches | query sampling, teacher, reward training | seed-phase actions


def seed_everything(seed: int, deterministic: bool, num_threads: int = 0) -> dict:
    """Seeds python, numpy and torch (CPU and CUDA), sets torch's CPU threads (common.threads.choose: --num-threads,
    0 for the safe default) and returns one numpy Generator per stream in STREAMS."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)  # also seeds every CUDA device
    torch.set_num_threads(threads.choose(num_threads))
    if deterministic:
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
        torch.use_deterministic_algorithms(True, warn_only=True)
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(STREAMS, children)}
