"""How many CPU threads a run computes on when --num-threads is 0 (the default): torch's own count (the cores) only
where nothing else computes on the machine. Two threads beside a busy core run several times slower than one: each
parallel region of a matrix product waits for the thread the scheduler took away (docs/speed.md measures it). So the
default is one thread whenever another process keeps a core busy, or another CleanPEBBLE run is on the machine (jobs
started side by side all see idle cores at their start), with a one-line warning; and a run that kept every core
drops to one thread, with a warning, at the first episode's end after another process kept a core busy (watch, which
the harness calls). OMP_NUM_THREADS or MKL_NUM_THREADS set by the user, or --num-threads N, are taken as they are.
The chosen count is in config.json ("threads"); give --num-threads for logs that must not depend on the machine's
load (a thread count can change a matrix product's rounding)."""

import os
import sys
import time
from pathlib import Path

import torch

SCRIPTS = ("pebble_", "sac_true_reward.py", "pref_ppo.py")  # a CleanPEBBLE run's command line names one of these
BUSY = 0.5  # a core whose share of non-idle time over the sample exceeds this is busy
SAMPLE_S = 0.25


def core_times(stat: str = "/proc/stat") -> list:
    """(busy, total) jiffies of each core (the cpuN lines of /proc/stat); [] where there is no such file."""
    try:
        lines = Path(stat).read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        name, *values = line.split()
        if name.startswith("cpu") and name != "cpu":
            v = [int(x) for x in values[:8]]
            idle = v[3] + v[4]  # idle, iowait
            out.append((sum(v) - idle, sum(v)))
    return out


def busy_cores(before: list, after: list) -> int:
    """Cores busier than BUSY between two core_times samples."""
    return sum((b1 - b0) > BUSY * max(t1 - t0, 1) for (b0, t0), (b1, t1) in zip(before, after))


def other_runs(proc: str = "/proc") -> list:
    """Pids of other processes running a CleanPEBBLE script (not this one, nor its parents)."""
    mine, pid = set(), os.getpid()
    while pid > 1:  # this process and its ancestors (a shell or sweep.py that started it)
        mine.add(pid)
        try:
            pid = int(Path(proc, str(pid), "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
    found = []
    for entry in Path(proc).iterdir() if Path(proc).is_dir() else ():
        if not entry.name.isdigit() or int(entry.name) in mine:
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state in "TtZX":  # stopped or finished: not computing
            continue
        if any(Path(a.decode(errors="replace")).name.startswith(SCRIPTS) for a in argv[1:3]):
            found.append(int(entry.name))
    return found


def choose(requested: int) -> int:
    """The CPU threads of a run: `requested` if > 0; torch's count where the user set OMP_NUM_THREADS or
    MKL_NUM_THREADS, or the machine has one core; else one thread, with a warning, when a core is busy or another
    run is on the machine, and torch's count when neither."""
    if requested > 0:
        return requested
    cores = torch.get_num_threads()
    if cores == 1 or "OMP_NUM_THREADS" in os.environ or "MKL_NUM_THREADS" in os.environ:
        return cores
    before = core_times()
    time.sleep(SAMPLE_S)
    busy, runs = busy_cores(before, core_times()), other_runs()
    if not busy and not runs:
        watch.arm()
        return cores
    why = f"{len(runs)} other CleanPEBBLE run(s)" if runs else f"another process keeps {busy} of the cores busy"
    print(
        f"warning: {why}: computing on 1 thread, not {cores} (beside a busy core {cores} threads crawl; "
        "--num-threads N to choose)",
        file=sys.stderr,
    )
    return 1


def own_jiffies() -> float:
    """This process's CPU time (all its threads), in /proc/stat's clock ticks."""
    t = os.times()
    return (t.user + t.system) * os.sysconf("SC_CLK_TCK")


class Watch:
    """Armed by choose() when it kept several threads; each call (the harness's, at an episode's end) then compares
    the machine's busy time since the last call with this process's own: once other processes kept a core busy, the
    run goes on on one thread, with a warning, and the watch disarms."""

    def __init__(self):
        self.last = None

    def arm(self) -> None:
        self.last = (core_times(), own_jiffies())

    def __call__(self) -> None:
        if self.last is None:
            return
        cores, own = core_times(), own_jiffies()
        (before, own_before), self.last = self.last, (cores, own)
        if not cores or len(cores) != len(before):
            return
        busy = sum(b1 - b0 for (b0, _), (b1, _) in zip(before, cores))
        elapsed = sum(t1 - t0 for (_, t0), (_, t1) in zip(before, cores)) / len(cores)  # ticks of one core
        if busy - (own - own_before) > BUSY * max(elapsed, 1):
            self.last = None
            print(
                f"warning: another process now keeps a core busy: computing on 1 thread, not "
                f"{torch.get_num_threads()} (--num-threads N to choose)",
                file=sys.stderr,
            )
            torch.set_num_threads(1)


watch = Watch()
