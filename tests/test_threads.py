"""The default thread count (--num-threads 0, common/threads.py): one thread beside a busy core or another run, every
core only on an idle machine, and a drop to one thread once a neighbour appears mid-run."""

import os
import subprocess
import sys
import time

import pytest
import torch

from common import seeding, threads

from conftest import ROOT

STAT = "cpu  1 2 3 4 5 6 7 8 0 0\ncpu0 {0} 0 0 {1} 0 0 0 0 0 0\ncpu1 {2} 0 0 {3} 0 0 0 0 0 0\nintr 5\n"


def stat(tmp_path, name, busy0, idle0, busy1, idle1):
    path = tmp_path / name
    path.write_text(STAT.format(busy0, idle0, busy1, idle1))
    return str(path)


def test_a_core_is_busy_when_over_half_its_time_between_two_samples_was_not_idle(tmp_path):
    before = threads.core_times(stat(tmp_path, "a", 100, 100, 100, 100))
    assert before == [(100, 200), (100, 200)]
    after = threads.core_times(stat(tmp_path, "b", 190, 110, 110, 190))  # core 0: 90 of 100 busy; core 1: 10 of 100
    assert threads.busy_cores(before, after) == 1
    assert threads.busy_cores(before, threads.core_times(stat(tmp_path, "c", 140, 160, 140, 160))) == 0  # 40%
    assert threads.core_times(str(tmp_path / "missing")) == []


def fake_process(proc, pid, argv, state="R", parent=1):
    d = proc / str(pid)
    d.mkdir()
    (d / "cmdline").write_bytes(b"\0".join(a.encode() for a in argv) + b"\0")
    (d / "stat").write_text(f"{pid} (python) {state} {parent} 0 0")


def test_other_runs_are_the_running_cleanpebble_scripts_but_this_one(tmp_path):
    fake_process(tmp_path, 11, ["python", "pebble_uniform.py", "--seed", "1"])
    fake_process(tmp_path, 12, ["/venv/bin/python", "/x/sac_true_reward.py"])
    fake_process(tmp_path, 13, ["python", "pebble_qpa.py"], state="T")  # stopped (kill -STOP): not computing
    fake_process(tmp_path, 14, ["python", "benchmarks/learning.py"])  # the grid tool itself computes nothing
    fake_process(tmp_path, 15, ["bash", "-c", "sleep 1"])
    fake_process(tmp_path, os.getpid(), ["python", "pebble_uniform.py"])  # this process
    assert sorted(threads.other_runs(str(tmp_path))) == [11, 12]


@pytest.fixture
def machine(monkeypatch):
    """A two-core machine whose busy cores and other runs the test sets; OMP/MKL thread variables unset."""
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(name, raising=False)
    state = dict(busy=0, runs=[])
    monkeypatch.setattr(threads.torch, "get_num_threads", lambda: 2)
    monkeypatch.setattr(threads, "SAMPLE_S", 0.0)
    monkeypatch.setattr(threads, "core_times", lambda: [(0, 0), (0, 0)])
    monkeypatch.setattr(threads, "busy_cores", lambda a, b: state["busy"])
    monkeypatch.setattr(threads, "other_runs", lambda: state["runs"])
    monkeypatch.setattr(threads, "watch", threads.Watch())
    return state


def test_the_default_is_one_thread_with_a_warning_beside_a_busy_core_or_another_run(machine, capsys):
    assert threads.choose(0) == 2 and threads.watch.last is not None  # idle: every core, and the watch armed
    machine["busy"] = 1
    assert threads.choose(0) == 1
    assert "warning: another process keeps 1 of the cores busy: computing on 1 thread" in capsys.readouterr().err
    machine.update(busy=0, runs=[123])
    assert threads.choose(0) == 1
    assert "1 other CleanPEBBLE run(s)" in capsys.readouterr().err
    assert threads.choose(3) == 3  # --num-threads wins


def test_a_thread_variable_set_by_the_user_is_taken_as_it_is(machine, monkeypatch):
    machine["busy"] = 1
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert threads.choose(0) == 2


def test_the_watch_drops_to_one_thread_once_others_keep_a_core_busy(monkeypatch, capsys):
    samples = iter([[(0, 0), (0, 0)], [(100, 100), (100, 100)], [(150, 200), (200, 200)]])
    own = iter([0, 200, 250])  # first interval: all the busy time is ours; second: 150 of it is another's
    monkeypatch.setattr(threads, "core_times", lambda: next(samples))
    monkeypatch.setattr(threads, "own_jiffies", lambda: next(own))
    set_to = []
    monkeypatch.setattr(threads.torch, "set_num_threads", set_to.append)
    watch = threads.Watch()
    watch()  # not armed: nothing read
    watch.arm()
    watch()
    assert set_to == [] and watch.last is not None
    watch()
    assert set_to == [1] and watch.last is None
    assert "another process now keeps a core busy: computing on 1 thread" in capsys.readouterr().err


def test_seeding_sets_the_chosen_count(monkeypatch):
    monkeypatch.setattr(threads, "choose", lambda n: 1 if n == 0 else n)
    before = torch.get_num_threads()
    try:
        seeding.seed_everything(1, False, 0)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores")
def test_a_real_busy_neighbour_gives_one_thread():
    busy = subprocess.Popen(
        [sys.executable, "-c", "import time\nend = time.time() + 20\nwhile time.time() < end: pass"]
    )
    try:
        time.sleep(0.5)
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        code = "from common import threads; print(threads.choose(0))"
        proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    finally:
        busy.kill()
        busy.wait()
    assert proc.stdout.strip() == "1", proc.stderr
    assert "warning:" in proc.stderr and "computing on 1 thread" in proc.stderr
