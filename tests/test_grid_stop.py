"""benchmarks/learning.py stopped in any way leaves no run going on: each run it started gets exactly one stop signal
(it checkpoints and exits), whether the tool gets SIGTERM (`kill <pid>`), a Ctrl-C or a SIGHUP to its process group,
or SIGKILL. And a run's harness takes one stop delivered twice at once (Slurm signals every process of a job) as one."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import checkpoint

from conftest import ROOT, until

# A stand-in for a script: records its pid and every signal it gets, "checkpoints" for a moment after the first,
# then exits as a stopped run does (75); unstopped it would run for a minute.
CHILD = """
import os, signal, sys, time
record = sys.argv[1]
got = []
def on_signal(signum, frame):
    got.append(signum)
    with open(record, "a") as f:
        f.write(signal.Signals(signum).name + "\\n")
for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1):
    signal.signal(sig, on_signal)
with open(record + ".pid", "w") as f:  # once it listens: the test stops the tool then
    f.write(str(os.getpid()))
end = time.time() + 60
while time.time() < end and not got:
    time.sleep(0.02)
time.sleep(1.0)  # the checkpoint
sys.exit(75 if got else 0)
"""
# The grid tool's machinery (Children.run, run_one) over the stand-in, as main() runs its plan.
PARENT = """
import sys
sys.path.insert(0, "benchmarks")
from pathlib import Path
import learning
child, record, log = sys.argv[1:4]
codes = learning.CHILDREN.run([record], 1, lambda r: learning.run_one([sys.executable, child, r], Path(log)))
print(codes, learning.CHILDREN.stopped_by, flush=True)
sys.exit(learning.EXIT_PREEMPTED if learning.CHILDREN.stopped_by else 0)
"""


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
@pytest.mark.parametrize(
    "how",
    ["kill <pid> (SIGTERM to the tool)", "Ctrl-C (SIGINT to its process group)", "SIGHUP to its group", "kill -9"],
)
def test_a_stopped_grid_tool_stops_each_run_with_exactly_one_signal(how, tmp_path):
    child, record = tmp_path / "child.py", tmp_path / "signals"
    child.write_text(CHILD)
    argv = [sys.executable, "-c", PARENT, str(child), str(record), str(tmp_path / "run.log")]
    parent = subprocess.Popen(argv, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, text=True)
    try:
        until(lambda: Path(f"{record}.pid").exists(), 15, "the run never started", every=0.05)
        pid = int(Path(f"{record}.pid").read_text())
        if how.startswith("kill <pid>"):
            parent.send_signal(signal.SIGTERM)
        elif how.startswith("Ctrl-C"):
            os.killpg(parent.pid, signal.SIGINT)
        elif how.startswith("SIGHUP"):
            os.killpg(parent.pid, signal.SIGHUP)
        else:
            parent.kill()
        until(lambda: not alive(pid), 15, f"the run goes on after {how}", every=0.05)
        time.sleep(0.3)
        assert record.read_text().split() == ["SIGTERM"]  # exactly one stop, and a checkpointing one
        code = parent.wait(timeout=15)
        if how != "kill -9":
            assert code == 75  # the tool says it stopped, resumable
            assert "[75]" in parent.stdout.read()  # the run's own exit: checkpointed and stopped
    finally:
        parent.kill()
        parent.wait()


def test_one_stop_delivered_twice_at_once_is_one_stop_and_a_late_second_stops_at_once(monkeypatch):
    monkeypatch.setattr(checkpoint, "REPEAT_S", 0.3)
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1)}
    try:
        stop = checkpoint.catch_stop_signals()
        os.kill(os.getpid(), signal.SIGUSR1)
        os.kill(os.getpid(), signal.SIGTERM)  # the same stop, a second time at once: no KeyboardInterrupt
        assert stop == [signal.SIGUSR1]
        time.sleep(0.4)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)  # the handler runs at the next bytecode
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
