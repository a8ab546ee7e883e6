"""Launching many runs: the cell table, scripts/run_seeds.sh, and a real Slurm array with a pre-emption."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, SMALL, SMALL_FLAGS, argv, read_csv, run_script, until
from test_resume import assert_same_run

sys.path.insert(0, str(ROOT / "scripts"))
import sweep  # noqa: E402

ENV = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", PYTHON=sys.executable)


def test_cells_commands_and_run_directories():
    cells = sweep.cells(["walker_walk", "quadruped_walk"], ["uniform", "sac_true_reward"], [500, 1000], [1, 2])
    assert len(cells) == 2 * (2 * 2 + 2)  # sac_true_reward: one cell per env and seed, whatever the budgets
    cell = sweep.Cell("quadruped_walk", "minmax_kmeans", 500, 3)
    assert sweep.command(cell, "out", ["--tag", "bf16"]) == [
        "python",
        "pebble_minmax_kmeans.py",
        "--env",
        "quadruped_walk",
        "--seed",
        "3",
        "--output-dir",
        "out",
        "--max-feedback",
        "500",
        "--tag",
        "bf16",
    ]
    assert sweep.run_dir(cell, "out", ["--tag", "bf16"]) == Path(
        "out/quadruped_walk/pebble_minmax_kmeans_bf16/feedback500/seed3"
    )
    sac = sweep.Cell("walker_walk", "sac_true_reward", 0, 1)
    assert "--max-feedback" not in sweep.command(sac, "out") and sweep.run_dir(sac, "out").parts[-2] == "feedback0"


def test_unknown_variants_are_refused():
    proc = run_script("scripts/sweep.py", "list", "--variants", "kmeans", check=False)
    assert proc.returncode == 2 and "unknown variants ['kmeans']" in proc.stderr


def test_the_slurm_script_writes_its_logs_to_a_folder_that_exists(tmp_path, capsys):
    out = tmp_path / "fresh-clone-runs"
    sweep.main(["slurm", "--seeds", "1", "--output-dir", str(out)])
    assert f"#SBATCH --output={out / 'logs'}/slurm_%A_%a.out" in capsys.readouterr().out and (out / "logs").is_dir()


def run_seeds(*args):
    return subprocess.run(
        ["bash", "scripts/run_seeds.sh", *args], cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=600
    )


def test_run_seeds_skips_finished_cells_and_runs_the_rest_in_parallel(tmp_path, small_runs):
    done = tmp_path / "walker_walk" / "pebble_uniform" / "feedback30" / "seed7"
    shutil.copytree(small_runs[0], done)
    # the runs to make are short: seed 7 is skipped by its DONE, whatever its flags
    short = argv({**SMALL, "--num-unsup-steps": "500", "--num-train-steps": "1200", "--num-interact": "200"})
    args = ["--output-dir", str(tmp_path), "--seeds", "7", "8", "9", "--budgets", "30", "--", *short]
    dry = run_seeds("--dry-run", *args)
    assert dry.returncode == 0 and len(dry.stdout.splitlines()) == 2 and "--seed 7 " not in dry.stdout
    assert not (tmp_path / "walker_walk" / "pebble_uniform" / "feedback30" / "seed8").exists()
    proc = run_seeds("--jobs", "2", *args)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count("start:") == 2 and proc.stdout.count("exit 0:") == 2
    for seed in (8, 9):
        assert (tmp_path / "walker_walk" / "pebble_uniform" / "feedback30" / f"seed{seed}" / "DONE").exists()
        assert (tmp_path / "logs" / f"walker_walk_uniform_feedback30_seed{seed}.log").exists()
    again = run_seeds("--jobs", "2", *args)
    assert again.returncode == 0 and "every cell is finished" in again.stdout


SLURM_CONF = """ClusterName=cleanpebble-test
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmdSpoolDir={d}/spool
StateSaveLocation={d}/state
SlurmctldLogFile={d}/slurmctld.log
SlurmdLogFile={d}/slurmd.log
ReturnToService=2
MpiDefault=none
NodeName=localhost CPUs={cpus} RealMemory=4000 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
"""


@pytest.fixture
def slurm(tmp_path):
    """A single-node Slurm cluster on this machine (Debian's slurmctld, slurmd, munge; installed by .ci/run)."""
    if not all(shutil.which(b) for b in ("slurmctld", "slurmd", "munged", "sbatch")) or os.geteuid() != 0:
        pytest.skip("needs root and Debian's slurmctld, slurmd, slurm-client and munge (.ci/run installs them)")
    d = tmp_path / "slurm"
    (d / "spool").mkdir(parents=True)
    (d / "state").mkdir()
    conf = d / "slurm.conf"
    # one CPU: the array's tasks run one after the other, as with --cpus 2 before. Side by side under `pytest -n`,
    # task 0's batch shell once died of a SIGTERM 7 s in (slurmd logged no launch of it; cause not found).
    conf.write_text(SLURM_CONF.format(d=d, cpus=1))
    env = dict(ENV, SLURM_CONF=str(conf))
    Path("/run/munge").mkdir(exist_ok=True)
    if subprocess.run(["pgrep", "-x", "munged"], capture_output=True).returncode != 0:
        subprocess.run(["munged", "--force"], check=True)
    subprocess.run(["slurmctld", "-i"], env=env, check=True)
    subprocess.run(["slurmd"], env=env, check=True)
    try:
        sinfo = ["sinfo", "-h", "-o", "%T"]
        until(
            lambda: "idle" in subprocess.run(sinfo, env=env, capture_output=True, text=True).stdout,
            30,
            lambda: "the test Slurm node never became idle:\n" + (d / "slurmctld.log").read_text()[-2000:],
            every=0.5,
        )
        yield env
    finally:
        subprocess.run(["scancel", "-u", "root"], env=env, capture_output=True)
        for pid_file in ("slurmd.pid", "slurmctld.pid"):
            if (d / pid_file).exists():
                os.kill(int((d / pid_file).read_text()), signal.SIGTERM)


def sweep_slurm(out, *options):
    """`scripts/sweep.py slurm` for seeds 7 and 8 at budget 30 of the small flag set, checkpointing every 400 steps."""
    sweep = [sys.executable, "scripts/sweep.py", "slurm", "--seeds", "7", "8", "--budgets", "30", *options]
    sweep += ["--output-dir", str(out), "--", *SMALL_FLAGS, "--checkpoint-every", "400"]
    return subprocess.run(sweep, cwd=ROOT, capture_output=True, text=True, check=True)


def squeue(env, job, fmt="%i %T"):
    out = subprocess.run(["squeue", "-h", "-r", "-j", job, "-o", fmt], env=env, capture_output=True, text=True).stdout
    return dict(line.split() for line in out.splitlines())


def test_slurm_array_runs_every_cell_and_a_preempted_task_resumes_where_it_stopped(slurm, tmp_path, small_runs):
    out = tmp_path / "runs"
    script = tmp_path / "sweep.sbatch"
    # --cpus 1: one thread a task, as small_runs
    gen = sweep_slurm(out, "--cpus", "1", "--mem", "1G", "--time", "10:00")
    script.write_text(gen.stdout)
    assert (out / "logs").is_dir()  # made by sweep.py: Slurm needs the --output folder before the task starts
    job = subprocess.run(
        ["sbatch", "--parsable", str(script)], env=slurm, capture_output=True, text=True, check=True
    ).stdout.strip()
    first = out / "walker_walk" / "pebble_uniform" / "feedback30" / "seed7"
    deadline = time.time() + 480
    until((first / "checkpoint.pt").exists, 480, "task 0 never checkpointed", every=0.5)  # running: pre-empt it
    # what Slurm does at --signal=B:USR1@T: the signal goes to the batch shell, which passes it to its runs
    subprocess.run(["scancel", "--batch", "--signal=USR1", f"{job}_0"], env=slurm, check=True)
    requeued = []

    def finished():
        if not squeue(slurm, job):
            return True
        if squeue(slurm, job, "%i %r").get(f"{job}_0") == "BeginTime":  # Slurm holds a requeued job about two
            requeued.append(True)  # minutes; release it now
            subprocess.run(["scontrol", "update", f"JobId={job}_0", "StartTime=now"], env=slurm, check=True)
        return False

    until(finished, max(1.0, deadline - time.time()), lambda: f"the array never ended: {squeue(slurm, job)}", every=1)
    log0 = (out / "logs" / f"slurm_{job}_0.out").read_text()
    assert requeued and "stopped by SIGUSR1" in log0 and "restart 1" in log0 and "resuming" in log0, log0[-3000:]
    assert_same_run(first, small_runs[0])  # pre-empted through Slurm and resumed: nothing lost, nothing changed
    second = out / "walker_walk" / "pebble_uniform" / "feedback30" / "seed8"
    assert (second / "DONE").exists() and [int(r["step"]) for r in read_csv(second / "eval.csv")] == [1000, 2000, 3000]


def test_a_packed_task_runs_its_cells_side_by_side_and_requeues_them_together(tmp_path):
    """--jobs-per-gpu 2: the array task's shell (run here without Slurm, scontrol faked) starts both runs, passes
    USR1 on to both, requeues itself once both have checkpointed, and the rerun task resumes and finishes both."""
    out = tmp_path / "runs"
    gen = sweep_slurm(out, "--cpus", "1", "--jobs-per-gpu", "2")
    assert "#SBATCH --array=0-0" in gen.stdout and "#SBATCH --cpus-per-task=2" in gen.stdout
    assert "#SBATCH --signal=B:USR1@300" in gen.stdout
    script = tmp_path / "task.sh"
    script.write_text(gen.stdout)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "scontrol.log"}\n')
    (bin_dir / "scontrol").chmod(0o755)
    env = dict(ENV, PATH=f"{bin_dir}:{ENV['PATH']}", SLURM_ARRAY_TASK_ID="0", SLURM_ARRAY_JOB_ID="41")
    runs = [out / "walker_walk" / "pebble_uniform" / "feedback30" / f"seed{s}" for s in (7, 8)]
    task = subprocess.Popen(["bash", str(script)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ready = lambda: all((r / "checkpoint.pt").exists() for r in runs) or task.poll() is not None  # noqa: E731
    until(ready, 300, "the packed runs never checkpointed", every=0.5)
    assert task.poll() is None, task.communicate()[0][-3000:]
    task.send_signal(signal.SIGUSR1)
    log = task.communicate(timeout=300)[0]
    assert task.returncode == sweep.EXIT_PREEMPTED, log[-3000:]
    assert log.count("stopped by SIGUSR1") == 2, log[-3000:]
    assert (tmp_path / "scontrol.log").read_text() == "requeue 41_0\n"
    assert not any((r / "DONE").exists() for r in runs)
    again = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.count("resuming") + again.stderr.count("resuming") == 2
    for r in runs:
        assert (r / "DONE").exists() and [int(x["step"]) for x in read_csv(r / "eval.csv")] == [1000, 2000, 3000]
