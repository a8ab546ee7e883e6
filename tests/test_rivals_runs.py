"""QPA, SURF, RUNE and RIME end to end: the small flag set runs, a run stopped and resumed ends bit for bit as the
uninterrupted one, and a person labels every session over the labelling page where a rival shows the labeller
something else than the baseline does (SURF: the middle steps of its widened segments)."""

import re
import signal
import subprocess
import sys

import imageio_ffmpeg
import pytest

from conftest import ROOT, SMALL, argv, read_csv
from test_human import HumanRun
from test_resume import assert_same_run, first_session_logged, interrupt

# per script, what keeps its reward training small here (the mechanisms are all on)
RIVALS = {
    "pebble_qpa.py": {"--reward-update-iters": "200"},
    "pebble_surf.py": {"--reward-update-iters": "50", "--inv-label-ratio": "3"},
    "pebble_rune.py": {},
    "pebble_rime.py": {"--teacher-eps-mistake": "0.3"},
}
FLAGS = {**SMALL, "--num-train-steps": "2200", "--checkpoint-every": "400"}  # sessions at steps 1500 and 2000


def command(script: str, out) -> list:
    flags = argv({**FLAGS, **RIVALS[script]})
    return [sys.executable, str(ROOT / script), "--env", "walker_walk", "--seed", "7", *flags, "--output-dir", str(out)]


def run_dir(script: str, out):
    return out / "walker_walk" / script[:-3] / "feedback30" / "seed7"


def stopped_after_the_first_session(script: str, out) -> tuple:
    """test_resume.interrupt for a rival: a SIGTERM once the first session has written sessions.csv (step 1500),
    so the checkpoint holds the rival's state after a session and the resumed run makes the second one."""
    ready = first_session_logged(run_dir(script, out))
    return interrupt(out, signal.SIGTERM, 0.2, cmd=command(script, out), ready=ready)


def ask_call(script: str) -> str:
    """The line of the script's feedback session that hands the queries to the labeller (the teacher or a person)."""
    (line,) = re.findall(r"^ +sa1, sa2, labels, inferred = ask\(.*$", (ROOT / script).read_text(), re.M)
    return line.strip()


# The rivals whose session shows the labeller other segments than the baseline's does. The page and the labeller are
# shared code (tests/test_variant_structure.py), so a rival that calls them as the baseline does is the baseline's
# labelling path, which tests/test_human.py runs over HTTP; the others get a page test of their own here.
OWN_LABELLING = [s for s in RIVALS if ask_call(s) != ask_call("pebble_uniform.py")]


def test_only_surf_shows_the_labeller_other_segments_than_its_queries():
    assert OWN_LABELLING == ["pebble_surf.py"] and "ask(queries, shown," in ask_call("pebble_surf.py")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """A rival's uninterrupted run directory, made once a script for the module (RIME's two stops share one)."""
    made = {}

    def whole(script: str):
        if script not in made:
            out = tmp_path_factory.mktemp("whole")
            done = subprocess.run(command(script, out), cwd=ROOT, capture_output=True, text=True, timeout=600)
            assert done.returncode == 0, done.stderr[-3000:]
            made[script] = run_dir(script, out)
        return made[script]

    return whole


@pytest.mark.parametrize("script", list(RIVALS))
def test_a_rival_stopped_and_resumed_ends_as_the_uninterrupted_run(script, tmp_path, uninterrupted):
    """A SIGTERM between the two sessions, then a resume: the rival's own state (QPA's, SURF's, RUNE's) travels
    in the checkpoint. Recovery after a SIGKILL from the periodic checkpoint is the harness's, shared
    line for line, and is tested on the baseline (tests/test_resume.py)."""
    whole = uninterrupted(script)
    assert [int(r["step"]) for r in read_csv(whole / "sessions.csv")] == [1500, 2000]
    status, err = stopped_after_the_first_session(script, tmp_path / "cut")
    assert status == 75 and "checkpoint written" in err, err[-3000:]
    cut = read_csv(run_dir(script, tmp_path / "cut") / "sessions.csv")
    assert [int(r["step"]) for r in cut] == [1500], cut  # stopped between the sessions
    last = subprocess.run(command(script, tmp_path / "cut"), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert last.returncode == 0 and "resuming" in last.stderr, last.stderr[-3000:]
    assert_same_run(run_dir(script, tmp_path / "cut"), whole)


def test_rime_stopped_in_its_warm_start_ends_as_the_uninterrupted_run(tmp_path, uninterrupted):
    """A SIGTERM in pre-training (after the episode that ends at step 1000, of 500-1500): the warm-started reward
    model, its Adam and the extremes the warm start keeps travel in the checkpoint."""
    script = "pebble_rime.py"
    whole = uninterrupted(script)
    train = run_dir(script, tmp_path / "cut") / "train.csv"
    ready = lambda: train.exists() and len(train.read_text().splitlines()) > 1  # noqa: E731
    status, err = interrupt(tmp_path / "cut", signal.SIGTERM, 0.2, cmd=command(script, tmp_path / "cut"), ready=ready)
    assert status == 75 and "checkpoint written" in err, err[-3000:]
    assert not (run_dir(script, tmp_path / "cut") / "sessions.csv").read_text().splitlines()[1:]  # before session 1
    last = subprocess.run(command(script, tmp_path / "cut"), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert last.returncode == 0 and "resuming" in last.stderr, last.stderr[-3000:]
    assert_same_run(run_dir(script, tmp_path / "cut"), whole)


@pytest.mark.parametrize("script", OWN_LABELLING)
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
