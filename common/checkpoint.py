"""Checkpoint files: atomic writes, the previous good checkpoint kept, random-generator state."""
import os
import random
import sys
from pathlib import Path

import numpy as np
import torch

LATEST, PREVIOUS = "checkpoint.pt", "checkpoint.prev.pt"
EXIT_PREEMPTED = 75  # exit status after a stop signal: checkpoint written, rerun the same command to resume


def rng_state(generators: dict) -> dict:
    state = dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state(),
                 generators={k: g.bit_generator.state for k, g in generators.items()})
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict, generators: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    for k, g in generators.items():
        g.bit_generator.state = state["generators"][k]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save(run_dir: Path, state: dict) -> int:
    """Writes run_dir/checkpoint.pt atomically; the one it replaces becomes checkpoint.prev.pt. Returns bytes."""
    tmp, latest = run_dir / (LATEST + ".tmp"), run_dir / LATEST
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    if latest.exists():
        latest.replace(run_dir / PREVIOUS)
    tmp.replace(latest)
    _fsync_dir(run_dir)
    return latest.stat().st_size


def exists(run_dir: Path) -> bool:
    return (run_dir / LATEST).exists() or (run_dir / PREVIOUS).exists()


def load(run_dir: Path) -> dict:
    """The latest readable checkpoint. An unreadable one is reported by name and the previous one is used;
    raises ValueError when none can be read."""
    errors = []
    for name in (LATEST, PREVIOUS):
        path = run_dir / name
        if not path.exists():
            continue
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as err:  # truncated or corrupt file: any unpickling error
            errors.append(f"{path}: {type(err).__name__}")
            print(f"warning: checkpoint {path} is unreadable ({type(err).__name__}: {err}); trying the previous one",
                  file=sys.stderr)
    raise ValueError("no readable checkpoint: " + "; ".join(errors))
