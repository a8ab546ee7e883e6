"""The GPU path: runs only where torch sees a CUDA device (skipped elsewhere, with the reason).

Where one is present the other test files run on it too (--cuda is the default): test_resume's resumed runs and
test_end_to_end's determinism are then GPU checks. This file adds what only a GPU can show.
"""

import signal
import subprocess
import sys

import pytest
import torch
import tyro

from common.checkpoint import EXIT_PREEMPTED
from conftest import ROOT, SMALL_FLAGS, read_csv, run_script
from test_resume import RUN, assert_same_run, command, interrupt

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device visible to torch here")
sys.path.insert(0, str(ROOT))
import pebble_uniform as pu  # noqa: E402
from common import harness  # noqa: E402


def test_the_small_runs_of_this_machine_ran_on_the_gpu(small_runs):
    config = (small_runs[0] / "config.json").read_text()
    assert '"device": "cuda' in config, config
    assert (small_runs[0] / "DONE").exists()


def test_a_run_stopped_on_the_gpu_resumes_on_the_gpu_identical(tmp_path, small_runs):
    status, err = interrupt(tmp_path, signal.SIGTERM, 0.0, once=tmp_path.joinpath(*RUN, "checkpoint.pt"))
    assert status == EXIT_PREEMPTED, err[-2000:]
    proc = subprocess.run(command(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "resuming" in proc.stderr, proc.stderr[-2000:]
    assert_same_run(tmp_path.joinpath(*RUN), small_runs[0])


def test_a_checkpoint_written_on_the_gpu_resumes_on_the_cpu(tmp_path, small_runs):
    status, err = interrupt(tmp_path, signal.SIGTERM, 0.0, once=tmp_path.joinpath(*RUN, "checkpoint.pt"))
    assert status == EXIT_PREEMPTED, err[-2000:]
    proc = subprocess.run([*command(tmp_path), "--no-cuda"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "resuming" in proc.stderr, proc.stderr[-2000:]
    assert '"device": "cpu"' in proc.stdout
    run = tmp_path.joinpath(*RUN)
    assert (run / "DONE").exists()
    for table in ("train", "eval", "sessions"):  # the whole run is logged; its numbers are the CPU's from the resume
        assert len(read_csv(run / f"{table}.csv")) == len(read_csv(small_runs[0] / f"{table}.csv")), table


def unchecked(fn):
    """fn with CUDA's sync debug mode off while it runs: the places allowed to read the device."""

    def wrapper(*args, **kwargs):
        mode = torch.cuda.get_sync_debug_mode()
        torch.cuda.set_sync_debug_mode(0)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.cuda.set_sync_debug_mode(mode)

    return wrapper


@pytest.mark.parametrize("flags", [[], ["--compile"]], ids=["eager", "compile"])
def test_no_host_sync_in_the_env_step_loop(flags, tmp_path, monkeypatch):
    """Sync debug mode "error" (stricter than "warn": a sync raises, with its traceback) over the whole run, off only
    in the action (the env needs it), feedback sessions, episode ends, evaluations and checkpoints."""
    for name in ("feedback_session", "reward_correlation", "evaluate"):
        monkeypatch.setattr(pu, name, unchecked(getattr(pu, name)))
    for name in ("log_session", "log_episode", "log_eval", "save_checkpoint", "finish", "start"):
        monkeypatch.setattr(harness.Run, name, unchecked(getattr(harness.Run, name)))
    monkeypatch.setattr(pu.SAC, "act", unchecked(pu.SAC.act))
    monkeypatch.setattr(pu.SAC, "reset_critic", unchecked(pu.SAC.reset_critic))  # new networks, once per run
    args = tyro.cli(pu.Args, args=["--seed", "7", *SMALL_FLAGS, *flags, "--output-dir", str(tmp_path)])
    torch.cuda.set_sync_debug_mode("error")
    try:
        pu.main(args)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert tmp_path.joinpath(*RUN, "DONE").exists()


@pytest.mark.parametrize("flags", [["--compile"], ["--compile", "--cudagraphs"]], ids=["compile", "graphs"])
def test_compiled_runs_finish_on_the_gpu(flags, tmp_path, small_runs):
    run_script("pebble_uniform.py", "--seed", "7", *SMALL_FLAGS, *flags, "--output-dir", str(tmp_path))
    run = tmp_path.joinpath(*RUN)
    for table in ("train", "eval", "sessions"):
        assert len(read_csv(run / f"{table}.csv")) == len(read_csv(small_runs[0] / f"{table}.csv")), table
