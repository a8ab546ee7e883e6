"""Checkpoints: a run's parts and random generators, written atomically with the previous good one kept; stop
signals turned into a checkpoint at the next step."""

import random
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

from common.files import atomic_write

LATEST, PREVIOUS = "checkpoint.pt", "checkpoint.prev.pt"
EXIT_PREEMPTED = 75  # exit status after a stop signal: checkpoint written, rerun the same command to resume


def rng_state(generators: dict) -> dict:
    state = dict(
        python=random.getstate(),
        numpy=np.random.get_state(),
        torch=torch.get_rng_state(),
        generators={k: g.bit_generator.state for k, g in generators.items()},
    )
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


def snapshot(parts: dict, generators: dict, log_rows: dict) -> dict:
    """Everything the rest of a run depends on: each part's state_dict, the random generators, the log lengths."""
    return dict({name: part.state_dict() for name, part in parts.items()}, rng=rng_state(generators), log_rows=log_rows)


def restore(parts: dict, generators: dict, state: dict) -> None:
    """The inverse of snapshot: a restored run continues bit for bit. Raises ValueError, before changing anything,
    for a checkpoint that lacks what a part saves (one written by another version of the code)."""
    for name, part in parts.items():
        missing = sorted(set(part.state_dict()) - set(state.get(name, {})))
        if name not in state or missing:
            raise ValueError(
                f"the checkpoint's {name!r} lacks {', '.join(missing) or 'everything'} (written by another version of "
                f"the script?): resume it with the version that wrote it, or pass --overwrite to start the run over"
            )
    for name, part in parts.items():
        part.load_state_dict(state[name])
    set_rng_state(state["rng"], generators)


class Stateful:
    """state_dict / load_state_dict from declared names, for a run's stateful parts.
    STATE: attributes saved as they are (numbers, arrays, tensors, and parts with a state_dict of their own, saved as
    theirs); a tensor is restored on the device of the one it replaces, in place where it requires grad.
    ROWS: fixed-capacity arrays or tensors of which only the first rows_in_use() rows are saved (`size` by default).
    SHIFTED: {name: of}: rows of `name` saved only where they differ from the next row of `of` (a ring of consecutive
    transitions, whose next observation is the next row's observation but at an episode's end)."""

    STATE: tuple = ()
    ROWS: tuple = ()
    SHIFTED: dict = {}

    def rows_in_use(self) -> int:
        return self.size

    def following(self, name: str, n: int):
        """Row i + 1 of `name` (modulo its length) for each i < n."""
        rows = getattr(self, name)
        return rows[(torch.arange(n, device=rows.device) + 1) % len(rows)]

    def state_dict(self) -> dict:
        n = self.rows_in_use() if self.ROWS or self.SHIFTED else 0
        state = {k: getattr(self, k) for k in self.STATE}
        state = {k: v.state_dict() if hasattr(v, "state_dict") else v for k, v in state.items()}
        state = {k: v.detach().clone() if torch.is_tensor(v) and v.requires_grad else v for k, v in state.items()}
        for k in self.ROWS:
            rows = getattr(self, k)[:n]
            state[k] = rows.cpu() if torch.is_tensor(rows) else rows
        for k, of in self.SHIFTED.items():
            differs = (getattr(self, k)[:n] != self.following(of, n)).any(1)
            state.update({f"{k}_at": differs.nonzero()[:, 0].cpu(), k: getattr(self, k)[:n][differs].cpu()})
        return state

    def load_state_dict(self, state: dict) -> None:
        for k in self.STATE:
            current = getattr(self, k)
            if hasattr(current, "load_state_dict"):
                current.load_state_dict(state[k])
            elif torch.is_tensor(current) and current.requires_grad:
                with torch.no_grad():
                    current.copy_(state[k])
            else:
                setattr(self, k, state[k].to(current.device) if torch.is_tensor(current) else state[k])
        for k in self.ROWS:
            rows = getattr(self, k)
            rows[: len(state[k])] = state[k].to(rows.device) if torch.is_tensor(rows) else state[k]
        n = self.rows_in_use() if self.SHIFTED else 0
        for k, of in self.SHIFTED.items():
            rows = getattr(self, k)
            rows[:n] = self.following(of, n)
            rows[state[f"{k}_at"].to(rows.device)] = state[k].to(rows.device)


REPEAT_S = 2.0  # a second stop signal this soon after the first is the same stop, delivered twice


def catch_stop_signals() -> list:
    """SIGTERM, SIGINT and SIGUSR1 (Slurm's warning before the time limit) append their number to the returned list,
    which the loop checks at every step boundary; a second signal stops at once (KeyboardInterrupt), unless it comes
    within REPEAT_S of the first: that is one stop reaching the run twice (Slurm's scancel signals every process of
    a job, and a parent such as benchmarks/learning.py passes its own stop on)."""
    stop, since = [], []

    def on_signal(signum, frame):
        if not stop:
            stop.append(signum)
            since.append(time.monotonic())
        elif time.monotonic() - since[0] > REPEAT_S:
            raise KeyboardInterrupt

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
        signal.signal(sig, on_signal)
    return stop


def compact(obj):
    """obj with every tensor that is a view into a larger storage replaced by a copy of its own elements: on the
    CPU `buffer[:n].cpu()` is a view, and torch.save writes a view's whole storage (the buffer's capacity)."""
    if isinstance(obj, dict):
        return {k: compact(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)) and not hasattr(obj, "_fields"):
        return type(obj)(compact(v) for v in obj)
    if torch.is_tensor(obj) and obj.untyped_storage().nbytes() > obj.numel() * obj.element_size():
        return obj.clone()
    return obj


def save(run_dir: Path, state: dict) -> int:
    """Writes run_dir/checkpoint.pt atomically; the one it replaces becomes checkpoint.prev.pt. Returns bytes.
    Tensors are written compactly (compact), so a checkpoint grows with the steps taken, not the capacity."""
    latest = run_dir / LATEST
    atomic_write(latest, lambda f: torch.save(compact(state), f), previous=run_dir / PREVIOUS)
    return latest.stat().st_size


def exists(run_dir: Path) -> bool:
    return (run_dir / LATEST).exists() or (run_dir / PREVIOUS).exists()


def remove(run_dir: Path) -> None:
    """Deletes both checkpoints (a finished run keeps model_final.pt; --keep-checkpoints keeps them too)."""
    for name in (LATEST, PREVIOUS):
        (run_dir / name).unlink(missing_ok=True)


def load(run_dir: Path) -> dict:
    """The latest readable checkpoint. An unreadable latest one is reported by name and the previous one is used;
    raises ValueError, saying what to do, when none can be read."""
    errors = []
    for name in (LATEST, PREVIOUS):
        path = run_dir / name
        if not path.exists():
            continue
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as err:  # empty, truncated or corrupt file: any unpickling error
            errors.append(f"{name} is unreadable ({type(err).__name__})")
            if name == LATEST and (run_dir / PREVIOUS).exists():
                print(
                    f"warning: checkpoint {path} is unreadable ({type(err).__name__}: {err}); trying the previous one",
                    file=sys.stderr,
                )
    raise ValueError(
        f"no readable checkpoint in {run_dir}: {', '.join(errors)}; restore a good checkpoint file there, "
        f"or pass --overwrite to run it again from step 0 (its logs are replaced)"
    )
