"""Never lose a run: killed at arbitrary points and resumed, a run ends exactly as if never stopped."""

import json
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

import common
from common.checkpoint import EXIT_PREEMPTED
from common.rundir import write_json
from conftest import ROOT, SAC_FLAGS, SMALL_FLAGS, read_csv, run_script, until
from test_end_to_end import strip_timing

RUN = ("walker_walk", "pebble_uniform", "feedback30", "seed7")


def small_run(out, *extra, check=True):
    """The baseline on the small flag set, seed 7 (small_runs' run), into `out`, with `extra` flags."""
    flags = ["--env", "walker_walk", "--seed", "7", *SMALL_FLAGS, "--output-dir", str(out), *extra]
    return run_script("pebble_uniform.py", *flags, check=check)


def command(out):
    return [
        sys.executable,
        str(ROOT / "pebble_uniform.py"),
        "--env",
        "walker_walk",
        "--seed",
        "7",
        *SMALL_FLAGS,
        "--checkpoint-every",
        "400",
        "--output-dir",
        str(out),
    ]


def stamp(path):
    """Which version of a file is there (None: none): a rewrite (atomic_write's rename) changes it."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def started(out, once=None, cmd=None, ready=None) -> subprocess.Popen:
    """Starts the run (`cmd`, by default the baseline's `command`) and returns it once it has (re)written the file
    `once` (by default train.csv, which a run opens, and a resumed run rewrites, just before it catches stop signals:
    a loaded machine takes seconds to import), or once `ready()` is true, or once it has ended."""
    once = once or out.joinpath(*RUN, "train.csv")
    before = stamp(once)
    ready = ready or (lambda: stamp(once) != before)
    proc = subprocess.Popen(cmd or command(out), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    until(lambda: ready() or proc.poll() is not None, 300, "the run never got going", every=0.02)
    return proc


def interrupt(out, sig, after, once=None, cmd=None, ready=None):
    """`started`'s run, sent `sig` `after` seconds later; returns its exit status and stderr."""
    proc = started(out, once, cmd, ready)
    time.sleep(after)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


def first_session_logged(run_dir, sessions: int = 1):
    """For interrupt's `until`: the run has logged its first feedback session, or its first `sessions` of them
    (sessions.csv is written from the start, its header first, then a row a session)."""
    path = run_dir / "sessions.csv"
    return lambda: path.exists() and len(path.read_text().splitlines()) > sessions


def assert_same_run(a, b, parts=("actor", "critic", "critic_target", "reward_model")):
    for name in ("train.csv", "eval.csv", "sessions.csv"):
        assert strip_timing(read_csv(a / name)) == strip_timing(read_csv(b / name)), name
    wa, wb = (torch.load(d / "model_final.pt") for d in (a, b))
    for part in parts:
        assert all(torch.equal(wa[part][k], wb[part][k]) for k in wa[part]), part
    assert (
        json.loads((a / "DONE").read_text())["total_feedback"] == json.loads((b / "DONE").read_text())["total_feedback"]
    )


def test_killed_and_resumed_runs_end_identical_to_the_uninterrupted_run(tmp_path, small_runs):
    run = tmp_path.joinpath(*RUN)
    statuses, resumed = [], 0
    for sig, after in ((signal.SIGTERM, 1.0), (signal.SIGKILL, 2.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 1.5)):
        if (run / "DONE").exists():  # a fast machine may finish during the later attempts
            break
        status, err = interrupt(tmp_path, sig, after)
        statuses.append(status)
        resumed += "resuming" in err
        if sig == signal.SIGTERM and status != 0:
            assert status == EXIT_PREEMPTED and "checkpoint written" in err, err[-2000:]
    assert statuses[:2] == [EXIT_PREEMPTED, -signal.SIGKILL], statuses
    proc = subprocess.run(command(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    resumed += "resuming" in proc.stderr
    assert resumed >= 1 and (run / "DONE").exists()
    assert_same_run(run, small_runs[0])
    # tensorboard holds one value per step after the resumes (purged and re-emitted, not duplicated)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("eval/episode_reward")]
    assert steps == [1000, 2000, 3000]


def test_a_corrupt_checkpoint_is_named_and_the_previous_one_is_used(tmp_path, small_runs):
    run = tmp_path.joinpath(*RUN)
    status, _ = interrupt(tmp_path, signal.SIGTERM, 0.0, once=run / "checkpoint.prev.pt")
    assert status == EXIT_PREEMPTED and (run / "checkpoint.prev.pt").exists()
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 3])  # truncated
    config = json.loads((run / "config.json").read_text())
    assert config["cpu"] == common.cpu_kind() == json.loads((small_runs[0] / "config.json").read_text())["cpu"]
    write_json(run / "config.json", {**config, "cpu": "Other CPU (AVX-512)"})  # as if it had started on another kind
    proc = subprocess.run(command(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"checkpoint {run / 'checkpoint.pt'} is unreadable" in proc.stderr
    assert f"started on Other CPU (AVX-512) and resumes on {common.cpu_kind()}" in proc.stderr  # said, not refused
    assert json.loads((run / "config.json").read_text())["cpu"] == "Other CPU (AVX-512)"  # the start's, kept
    assert_same_run(run, small_runs[0])


def test_finished_runs_are_left_alone(small_runs, tmp_path):
    out = small_runs[0].parents[3]
    before = (small_runs[0] / "eval.csv").read_text()
    proc = small_run(out)
    assert "holds a finished run (DONE); nothing to do" in proc.stderr
    proc = small_run(out, "--resume", "never", check=False)
    assert proc.returncode == 2 and "already holds a finished run" in proc.stderr
    assert (small_runs[0] / "eval.csv").read_text() == before


def test_a_run_with_other_flags_is_never_resumed_into(small_runs):
    out = small_runs[0].parents[3]
    proc = small_run(out, "--teacher-beta", "2", check=False)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and "holds a run with other flags (teacher_beta)" in err[0]


def test_settings_that_do_not_change_results_are_not_part_of_a_runs_identity(small_runs, tmp_path):
    """Threads, checkpoint interval, progress lines, keep-checkpoints, the device and a moved output dir."""
    moved = tmp_path / "moved"
    shutil.copytree(small_runs[0].parents[3], moved)
    proc = small_run(
        moved,
        "--num-threads",
        "1",
        "--checkpoint-every",
        "7",
        "--progress-every",
        "5",
        "--keep-checkpoints",
        "--no-cuda",
    )
    assert "holds a finished run (DONE); nothing to do" in proc.stderr


def test_an_unreadable_checkpoint_without_a_previous_one_says_what_to_do(small_runs, tmp_path):
    run = tmp_path.joinpath(*RUN)
    shutil.copytree(small_runs[0], run)
    (run / "DONE").unlink()
    (run / "checkpoint.pt").write_bytes(b"")  # empty: a disk that filled up
    proc = small_run(tmp_path, check=False)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1, err
    assert "no readable checkpoint" in err[0] and "checkpoint.pt is unreadable" in err[0] and "--overwrite" in err[0]
    assert (run / "eval.csv").read_text() == (small_runs[0] / "eval.csv").read_text()  # nothing touched


def test_a_checkpoint_of_another_code_version_is_refused_in_one_line(tmp_path):
    run = tmp_path.joinpath(*RUN)
    status, _ = interrupt(tmp_path, signal.SIGTERM, 0.0, once=run / "checkpoint.pt")
    assert status == EXIT_PREEMPTED
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    del state["progress"]["obs"]  # as a version that kept the observation elsewhere wrote it
    torch.save(state, run / "checkpoint.pt")
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    proc = subprocess.run(command(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=300)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1, err
    assert "cannot resume: the checkpoint's 'progress' lacks obs" in err[0] and "--overwrite" in err[0]
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # nothing touched


def test_sac_true_reward_resumes_exactly_too(tmp_path):
    cmd = [sys.executable, str(ROOT / "sac_true_reward.py"), "--seed", "3", *SAC_FLAGS, "--checkpoint-every", "300"]
    subprocess.run(
        [*cmd, "--output-dir", str(tmp_path / "a"), "--keep-checkpoints"], cwd=ROOT, check=True, capture_output=True
    )
    log = tmp_path / "b" / "walker_walk" / "sac_true_reward" / "feedback0" / "seed3" / "train.csv"
    code, err = interrupt(tmp_path / "b", signal.SIGINT, 2, once=log, cmd=[*cmd, "--output-dir", str(tmp_path / "b")])
    assert code == EXIT_PREEMPTED, err[-2000:]
    resumed = subprocess.run([*cmd, "--output-dir", str(tmp_path / "b")], cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode == 0 and "resuming" in resumed.stderr, resumed.stderr[-2000:]
    a, b = (tmp_path / x / "walker_walk" / "sac_true_reward" / "feedback0" / "seed3" for x in "ab")
    assert (a / "checkpoint.pt").exists() and (a / "checkpoint.prev.pt").exists()  # --keep-checkpoints
    assert not any(p.name.startswith("checkpoint") for p in b.iterdir())  # deleted once DONE is written
    for name in ("train.csv", "eval.csv"):
        assert strip_timing(read_csv(a / name)) == strip_timing(read_csv(b / name)), name
    wa, wb = (torch.load(d / "model_final.pt") for d in (a, b))
    assert all(torch.equal(wa["actor"][k], wb["actor"][k]) for k in wa["actor"])


def test_a_second_process_on_a_running_run_fails_in_one_line_and_a_killed_run_frees_it(tmp_path):
    from common.rundir import lock_run_dir

    run = tmp_path.joinpath(*RUN)
    first = started(tmp_path)
    try:
        assert first.poll() is None, first.stderr.read()[-2000:]
        second = subprocess.run(command(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=120)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1, second.stderr
        assert f"is in use by another process (pid {first.pid})" in lines[0], lines[0]
        assert first.poll() is None  # the first run goes on
    finally:
        first.kill()
        first.communicate(timeout=60)
    lock = lock_run_dir(run)  # the kernel dropped the SIGKILLed run's lock: the next process takes it
    assert lock is not None
    lock.close()


def test_a_run_directory_that_changed_between_the_plan_and_the_lock_fails_in_one_line(tmp_path, capsys):
    """Run plans in its constructor and locks in open(): a run that another process finished in between (DONE and
    its config.json appear) is not resumed or overwritten on the first plan's word."""
    import dataclasses

    import tyro

    import pebble_uniform as pu
    from common.harness import Run

    args = pu.resolve(tyro.cli(pu.Args, args=[*SMALL_FLAGS, "--output-dir", str(tmp_path)]))
    run = Run(args, pu.__file__, pu.validate_selection)
    assert run.plan == "fresh"
    run.dir.mkdir(parents=True)
    write_json(run.dir / "config.json", dataclasses.asdict(args))
    (run.dir / "DONE").write_text("{}")
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        run.open(torch.device("cpu"), pu.session_schedule(args))
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "changed as this run started" in err[0], err
    assert sorted(p.name for p in run.dir.iterdir()) == ["DONE", "config.json"]
    run.lock.close()


def test_a_lock_taken_before_its_pid_is_written_is_refused_saying_so(tmp_path):
    """The holder flocks, then writes its pid: a second process in between finds the lock file empty."""
    import fcntl

    from common.rundir import lock_run_dir

    with open(tmp_path / ".seed1.lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ValueError, match=r"in use by another process \(which has just taken the lock and not"):
            lock_run_dir(tmp_path / "seed1")
        held.write("4242\n")
        held.flush()
        with pytest.raises(ValueError, match=r"in use by another process \(pid 4242\)"):
            lock_run_dir(tmp_path / "seed1")


def test_a_filesystem_without_flock_runs_unlocked(tmp_path, monkeypatch):
    """Some cluster mounts refuse flock (ENOLCK): the run goes on unlocked rather than failing to start."""
    import errno

    from common import rundir

    def refused(*_):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(rundir.fcntl, "flock", refused)
    assert rundir.lock_run_dir(tmp_path / "seed1") is None
    assert (tmp_path / ".seed1.lock").exists() and not (tmp_path / "seed1").exists()
