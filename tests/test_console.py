"""What a person watching a run sees: progress lines off a terminal, a steady per-phase ETA, session and eval lines."""

import math
import re

import pytest

from common import logger
from common.logger import Console, clock

PHASES = dict(seed=1000, pretrain=10_000, train=500_000)


@pytest.fixture
def fake_time(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(logger.time, "time", lambda: now[0])
    return now


def run(console, now, steps, rate, start):
    for step in range(start + 1, start + steps + 1):
        now[0] += 1.0 / rate
        console.tick(step, math.nan, 0)
    return start + steps


def test_the_eta_is_per_phase_from_a_moving_window(fake_time, capsys):
    console = Console(PHASES, 0, every=600, max_feedback=100)
    step = run(console, fake_time, 999, 2000.0, 0)  # the random seed steps: fast, and no estimate from them
    assert console.eta(step) is None and "eta=-" in console.status(step, math.nan, 0)
    step = run(console, fake_time, 1000, 5.0, step)  # pre-training at 5 steps/s
    assert console.rate == pytest.approx(5.0, rel=1e-6)
    assert console.eta(step) == pytest.approx((500_000 - step) / 5.0, rel=1e-6)  # the seed phase's speed forgotten
    fake_time[0] += 20.0  # a feedback session: 20 s without steps
    step = run(console, fake_time, 10, 5.0, step)
    assert console.eta(step) == pytest.approx((500_000 - step) / 5.0, rel=0.25)  # moves, but does not jump
    step = run(console, fake_time, 700, 5.0, step)  # the pause has left the 120 s window
    assert console.eta(step) == pytest.approx((500_000 - step) / 5.0, rel=1e-6)
    assert capsys.readouterr().out == ""  # every=600: not a line yet


def test_a_resumed_run_estimates_from_its_own_speed(fake_time):
    console = Console(PHASES, 250_000, every=300, max_feedback=100)  # tqdm would divide by steps since 0
    step = run(console, fake_time, 20, 4.0, 250_000)
    assert console.eta(step) == pytest.approx((500_000 - step) / 4.0, rel=1e-6)
    assert clock(console.eta(step)) == "17:21:35"  # 249,980 steps at 4 steps/s


def test_progress_lines_off_a_terminal_every_few_seconds(fake_time, capsys):
    console = Console(PHASES, 0, every=60, max_feedback=100)
    assert console.bar.disable  # pytest's stdout is no terminal
    run(console, fake_time, 2000, 5.0, 0)  # 400 s
    lines = capsys.readouterr().out.splitlines()
    assert 6 <= len(lines) <= 7 and all(
        re.fullmatch(
            r"step \d+/500000 (seed|pretrain) (-|[\d.]+) steps/s "
            r"eta=(-|\d+:\d\d:\d\d) eval=- feedback=0/100",
            x,
        )
        for x in lines
    )
    assert console.status(2000, 123.45, 30).endswith("eval=123.5 feedback=30/100")
    assert "feedback" not in Console(PHASES, 0, every=60, max_feedback=0).status(5, 1.0, 0)


def test_a_run_off_a_terminal_shows_its_progress_sessions_and_evaluations(small_runs):
    """The small run with --progress-every 0 (a line every second at most), output captured (no terminal)."""
    out = (small_runs[0].parents[3] / "stdout.txt").read_text()
    progress = [x for x in out.splitlines() if x.startswith("step ")]
    assert {x.split()[2] for x in progress} >= {"pretrain", "train"}
    first_eval = out.index("eval at step 1000:")
    assert "eval=-" in out[:first_eval] and "nan" not in out
    assert re.findall(r"^session (\d) at step (\d+): 10 queries, 10 labelled, feedback (\d+)/30", out, re.M) == [
        ("1", "1500", "10"),
        ("2", "2000", "20"),
        ("3", "2500", "30"),
    ]
    assert re.findall(r"^eval at step (\d+): return [\d.]+ \+- [\d.]+ over 1 episodes$", out, re.M) == [
        "1000",
        "2000",
        "3000",
    ]


def test_tensorboards_evaluation_video_is_a_preview_of_every_second_frame_at_half_size(tmp_path):
    import io

    import numpy as np
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    frames = np.zeros((10, 6, 8, 3), np.uint8)
    for t in range(10):
        frames[t, :, t % 8] = 25 * t  # every frame its own: a GIF merges repeated ones
    log = logger.RunLogger(tmp_path, {})
    log.video("eval/video", frames, 7, fps=30)
    log.tb.close()
    acc = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0})
    acc.Reload()
    (event,) = acc.Images("eval/video")
    gif = Image.open(io.BytesIO(event.encoded_image_string))
    assert event.step == 7 and (event.width, event.height) == gif.size == (4, 3) and gif.n_frames == 5
    assert abs(gif.info["duration"] - 2000 / 30) <= 10  # 15 frames a second, the episode's pace (GIF: in 10 ms)
    for k in range(5):  # frames 0, 2, 4, ...: each the 2x2 mean of its pixels
        gif.seek(k)
        shown = np.asarray(gif.convert("RGB"), dtype=float)
        assert np.allclose(shown, frames[2 * k].reshape(3, 2, 4, 2, 3).mean((1, 3)), atol=2)
