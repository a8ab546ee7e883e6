"""QPA, SURF and RUNE end to end: the small flag set runs, a run killed and resumed ends bit for bit as the
uninterrupted one, and a person labels every session over the labelling page (SURF shows the middle steps)."""

import signal
import subprocess
import sys

import imageio_ffmpeg
import pytest

from conftest import ROOT, SMALL, argv, read_csv
from test_human import HumanRun
from test_resume import assert_same_run, interrupt

# per script, what keeps its reward training small here (the mechanisms are all on)
RIVALS = {
    "pebble_qpa.py": {"--reward-update-iters": "200"},
    "pebble_surf.py": {"--reward-update-iters": "50", "--inv-label-ratio": "3"},
    "pebble_rune.py": {},
}
FLAGS = {**SMALL, "--num-train-steps": "2200", "--checkpoint-every": "400"}  # sessions at steps 1500 and 2000


def command(script: str, out) -> list:
    flags = argv({**FLAGS, **RIVALS[script]})
    return [sys.executable, str(ROOT / script), "--env", "walker_walk", "--seed", "7", *flags, "--output-dir", str(out)]


def run_dir(script: str, out):
    return out / "walker_walk" / script[:-3] / "feedback30" / "seed7"


def stopped(script: str, out, sig, after: float) -> tuple:
    """test_resume.interrupt for a rival: `sig` `after` seconds once the run has (re)opened its train.csv."""
    return interrupt(out, sig, after, once=run_dir(script, out) / "train.csv", cmd=command(script, out))


@pytest.mark.parametrize("script", list(RIVALS))
def test_a_rival_killed_twice_and_resumed_ends_as_the_uninterrupted_run(script, tmp_path):
    whole = subprocess.run(command(script, tmp_path / "whole"), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-3000:]
    assert [int(r["step"]) for r in read_csv(run_dir(script, tmp_path / "whole") / "sessions.csv")] == [1500, 2000]
    status, err = stopped(script, tmp_path / "cut", signal.SIGTERM, 3.0)
    assert status == 75 and "checkpoint written" in err, err[-3000:]
    status, err = stopped(script, tmp_path / "cut", signal.SIGKILL, 4.0)
    assert status == -signal.SIGKILL and "resuming" in err, (status, err[-3000:])
    last = subprocess.run(command(script, tmp_path / "cut"), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert last.returncode == 0 and "resuming" in last.stderr, last.stderr[-3000:]
    assert_same_run(run_dir(script, tmp_path / "cut"), run_dir(script, tmp_path / "whole"))


@pytest.mark.parametrize("script", list(RIVALS))
def test_a_person_labels_a_rival_over_the_page(script, tmp_path):
    flags = argv(RIVALS[script])
    run = HumanRun(tmp_path, *flags, script=script)
    run.answer(1, ["left", "right", "equal"])
    run.answer(2, ["skip", "right", "left"])
    assert run.wait() == 0, "".join(run.stderr)[-3000:]
    out = tmp_path / "walker_walk" / script[:-3] / "feedback6" / "seed7"
    assert [int(r["labeled"]) for r in read_csv(out / "sessions.csv")] == [3, 2]
    clip = out / "queries" / "session1" / "1_left.mp4"
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(clip))
    assert frames == 50  # SURF: the middle segment steps, not the widened 60
