"""Run directories: a pure function of the arguments, never overwritten by accident; atomic writes."""
import json
import os
import shutil
from pathlib import Path

DONE = "DONE"  # marker file a finished run writes last (JSON with its final metrics)


def run_dir_for(output_dir: str, env: str, variant: str, max_feedback: int, seed: int) -> Path:
    return Path(output_dir) / env / variant / f"feedback{max_feedback}" / f"seed{seed}"


def check_writable(path: Path) -> None:
    """Raises ValueError unless `path` could be created: its nearest existing ancestor is a writable directory."""
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"cannot create output directory {path}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"cannot create output directory {path}: {probe} is not writable")


def check_run_dir(path: Path, overwrite: bool) -> None:
    """Raises ValueError if `path` holds a run (finished or not) and --overwrite was not given."""
    check_writable(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"run directory {path} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        state = "a finished run" if (path / DONE).exists() else "an unfinished run"
        raise ValueError(f"run directory {path} already holds {state}; pass --overwrite to replace it")


def create_run_dir(path: Path, overwrite: bool) -> None:
    """Empties (with overwrite) and creates the run directory; call check_run_dir first."""
    if overwrite and path.is_dir():
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def write_json(path: Path, obj) -> None:
    """Writes JSON atomically (temp file, fsync, rename): a reader never sees half a file."""
    _atomic(path, lambda f: f.write((json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()))


def save_torch(path: Path, obj) -> None:
    """torch.save, atomically."""
    import torch

    _atomic(path, lambda f: torch.save(obj, f))
