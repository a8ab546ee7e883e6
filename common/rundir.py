"""Run directories: a pure function of the arguments, never overwritten by accident; atomic writes."""

import dataclasses
import fcntl
import json
import math
import os
import re
import shutil
from pathlib import Path

from common import checkpoint
from common.env import EVAL_SEED_OFFSET
from common.files import atomic_write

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


# Flags that do not change what a run computes: not part of its identity, free to change between a run and its
# resume (another core count, a moved output directory, a longer checkpoint interval, a GPU run resumed on a CPU).
IGNORED_FLAGS = (
    "cuda",
    "resume",
    "overwrite",
    "checkpoint_every",
    "keep_checkpoints",
    "num_threads",
    "output_dir",
    "progress_every",
    "show_queries",
    "label_host",
    "label_port",
    "capture_video",
    "track",
    "wandb_project_name",
    "wandb_entity",
    "wandb_group",
)
MAX_SEED = 2**32 - 1 - EVAL_SEED_OFFSET  # dm_control seeds are 32-bit; the evaluation env uses seed + the offset
TAG = re.compile(r"[A-Za-z0-9._-]*")


def check_flags(args) -> None:
    """Raises ValueError, naming the flag, for what no script accepts: a NaN or infinite float, a seed outside
    dm_control's range, a tag that would leave the output layout (letters, digits, '.', '_', '-'; no '..')."""
    for field in dataclasses.fields(args):
        value = getattr(args, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"--{field.name.replace('_', '-')} must be a finite number, got {value}")
    if not 0 <= args.seed <= MAX_SEED:
        raise ValueError(f"--seed must be in [0, {MAX_SEED}], got {args.seed}")
    if not TAG.fullmatch(args.tag) or ".." in args.tag:
        raise ValueError(f"--tag may hold only letters, digits, '.', '_' and '-' (and no '..'), got {args.tag!r}")


# Flags added after runs were made, with the value every run before them had: a config.json without the flag is
# the same run as one with it at this value (so a run made before a flag existed resumes under the code after).
ADDED_FLAGS = {"feedback_mode": "pairs", "king_inferred_per_answer": 1.0}


def config_differences(path: Path, args: dict) -> list:
    """Flags whose value differs from the run recorded in path/config.json (all of them if it is unreadable)."""
    try:
        saved = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return ["config.json missing or unreadable"]
    args = json.loads(json.dumps(args))  # as config.json holds them (tuples become lists)
    missing = object()
    return sorted(
        k for k, v in args.items() if k not in IGNORED_FLAGS and saved.get(k, ADDED_FLAGS.get(k, missing)) != v
    )


def plan_run_dir(path: Path, overwrite: bool, resume: str, args: dict) -> str:
    """What to do with the run directory: 'fresh' (empty or --overwrite), 'resume' (a checkpoint of the same
    run), 'restart' (the same run died before its first checkpoint), 'finished' (DONE: nothing to do).
    Raises ValueError rather than touching another run."""
    check_writable(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"run directory {path} exists and is not a directory")
    if not path.is_dir() or not any(path.iterdir()) or overwrite:
        return "fresh"
    finished = (path / DONE).exists()
    if resume == "never":
        state = "a finished run" if finished else "an unfinished run"
        raise ValueError(f"run directory {path} already holds {state}; pass --overwrite to replace it")
    differs = config_differences(path, args)
    if differs:
        raise ValueError(
            f"run directory {path} holds a run with other flags ({', '.join(differs[:5])}); "
            f"pass --tag to keep both or --overwrite to replace it"
        )
    if finished:
        return "finished"
    return "resume" if checkpoint.exists(path) else "restart"


def lock_run_dir(path: Path):
    """An exclusive lock on the run directory for the life of the process, on a hidden file beside it (`.seed3.lock`,
    which --overwrite and a restart never delete): a second process on the same run, whose logs and checkpoints
    would interleave with the first's, fails instead. The kernel drops the lock when its process ends, SIGKILL
    included, so a killed run resumes as before. Returns the open lock file (keep it open), or None on a filesystem
    without locks. Raises ValueError, naming the holder's pid, while another process holds it."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = open(path.parent / f".{path.name}.lock", "a+")
    except OSError as err:
        raise ValueError(f"cannot create run directory {path}: {err.strerror}") from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        pid = lock.read().strip()  # empty in the moment between the holder's flock and its write of its pid
        lock.close()
        holder = f"pid {pid}" if pid else "which has just taken the lock and not yet written its pid"
        raise ValueError(
            f"run directory {path} is in use by another process ({holder}): two runs in one directory would "
            "corrupt it; wait for it, stop it, or pass --tag"
        ) from None
    except OSError:  # a filesystem without flock (some cluster mounts): run unlocked, as before
        lock.close()
        return None
    lock.seek(0)
    lock.truncate()
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    return lock


KEPT_ON_RESTART = ("labels.jsonl",)  # a person's answers: a restarted run asks only the queries not answered yet


def create_run_dir(path: Path, clear: bool, keep: tuple = ()) -> None:
    """Creates the run directory, first emptying it when `clear` (--overwrite, or a restart), but for the files
    named in `keep`."""
    if clear and path.is_dir():
        for entry in path.iterdir():
            if entry.name in keep:
                continue
            shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    path.mkdir(parents=True, exist_ok=True)


def write_json(path: Path, obj) -> None:
    """Writes JSON atomically (temp file, fsync, rename): a reader never sees half a file."""
    atomic_write(path, lambda f: f.write((json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()))


def save_torch(path: Path, obj) -> None:
    """torch.save, atomically."""
    import torch

    atomic_write(path, lambda f: torch.save(obj, f))
