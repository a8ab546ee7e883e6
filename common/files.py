"""Atomic file writes: a reader (or a resume after a crash) never sees half a file."""

import os
from pathlib import Path


def atomic_write(path: Path, write, previous: Path = None) -> None:
    """Calls write(f) on a binary temp file beside `path`, fsyncs it and renames it onto `path`; with `previous`,
    the file it replaces is first renamed to `previous` (the last good one is kept), and the directory is fsynced,
    so that the renames survive a crash too."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    if previous is not None and path.exists():
        path.replace(previous)
    tmp.replace(path)
    if previous is not None:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
