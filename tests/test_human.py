"""Human labelling: the label store, the page's HTTP API, a real run labelled over HTTP (killed mid-session and
resumed, then replayed from its store), a real headless Chromium labelling a session by keys and clicks, the oracle's
--show-queries, --preload-labels, the export, and --capture-video."""

import json
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections import namedtuple
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
import tyro
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from common.harness import load_preload
from common.human import Labeller, LabelStore, Session, digest, export_npz
from conftest import ROOT, SMALL, argv, read_csv, run_script, until
from test_end_to_end import strip_timing

sys.path.insert(0, str(ROOT))
import pebble_uniform as pu  # noqa: E402

# two sessions of 3 queries (steps 1500 and 2000): little to render, every path taken
FLAGS = {**SMALL, "--max-feedback": "6", "--reward-batch": "3", "--num-train-steps": "2500", "--eval-frequency": "2500"}
HUMAN_FLAGS = argv({**FLAGS, "--checkpoint-every": "1000"})
RUN = ("walker_walk", "pebble_uniform", "feedback6", "seed7")
Q = namedtuple("Q", "sa1 sa2 r1 r2 at1 at2")


class Page:
    """An HTTP client of a labelling page."""

    def __init__(self, url: str, token: str):
        self.url, self.token = url, token

    def get(self, path: str):
        with urllib.request.urlopen(f"{self.url}{path}?token={self.token}", timeout=30) as reply:
            return json.loads(reply.read())

    def post(self, query: str, answer: str) -> int:
        body = json.dumps({"query": query, "answer": answer, "seconds": 0.5}).encode()
        request = urllib.request.Request(f"{self.url}/api/label?token={self.token}", data=body, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=30) as reply:
                return reply.status
        except urllib.error.HTTPError as err:
            return err.code


class HumanRun(Page):
    """A script (pebble_uniform.py by default) with --teacher human in a subprocess, and a client of its page."""

    def __init__(self, out: Path, *flags, script: str = "pebble_uniform.py", base=HUMAN_FLAGS):
        cmd = [sys.executable, str(ROOT / script), "--seed", "7", *base, *flags]
        self.proc = subprocess.Popen(
            [*cmd, "--teacher", "human", "--output-dir", str(out)],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines = queue.Queue()
        threading.Thread(target=lambda: [self.lines.put(line) for line in self.proc.stderr], daemon=True).start()
        self.stderr, url = [], None
        end = time.time() + 300
        while url is None:
            try:
                line = self.lines.get(timeout=1)
            except queue.Empty:
                assert self.proc.poll() is None and time.time() < end, "no URL printed: " + "".join(self.stderr)[-3000:]
                continue
            self.stderr.append(line)
            match = re.search(r"(http://127\.0\.0\.1:\d+)/\?token=(\S+)", line)
            if match:
                url = match.groups()
        super().__init__(*url)

    def next_open(self, session: int, deadline: float = 300):
        """The next unanswered query of `session` once its clips are ready (waits for the session to open)."""
        end = time.time() + deadline
        while time.time() < end and self.proc.poll() is None:
            state = self.get("/api/state")
            if state["open"] and state["session"] == session:
                todo = [q for q in state["queries"] if not q["answered"]]
                if not todo:
                    return None
                if todo[0]["ready"]:
                    return todo[0]["id"]
            time.sleep(0.2)
        raise AssertionError(f"session {session} did not open: {''.join(self.stderr)[-2000:]}")

    def answer(self, session: int, answers) -> list:
        ids = []
        for answer in answers:
            query = self.next_open(session)
            assert self.post(query, answer) == 200
            ids.append(query)
        return ids

    def wait(self) -> int:
        status = self.proc.wait(timeout=600)
        while not self.lines.empty():
            self.stderr.append(self.lines.get())
        return status


def test_the_store_keeps_the_first_answer_and_survives_a_line_cut_short(tmp_path):
    store = LabelStore(tmp_path / "labels.jsonl")
    record = dict(session=1, index=0, digest="d", answer="left", label=0)
    assert store.add(record) and not store.add(dict(record, answer="right"))  # a second answer is refused
    with open(tmp_path / "labels.jsonl", "a") as f:
        f.write('{"session": 1, "index": 1, "dig')  # killed while writing
    store = LabelStore(tmp_path / "labels.jsonl")
    assert [r["answer"] for r in store.records] == ["left"]
    assert store.add(dict(record, index=1, answer="skip", label=None))
    lines = (tmp_path / "labels.jsonl").read_text().splitlines()
    assert [json.loads(line)["answer"] for line in lines if line.endswith("}") and line.startswith("{")] == [
        "left",
        "skip",
    ]
    with pytest.raises(ValueError, match="another query"):
        LabelStore(tmp_path / "labels.jsonl").get(1, 0, "other digest")


@pytest.fixture
def page(tmp_path):
    """A real labeller's server with a hand-made open session of 3 queries, the first 2 rendered."""
    lab = Labeller("human", tmp_path, "walker_walk", 0, False, "127.0.0.1", 0, [])
    rng = np.random.default_rng(0)
    q = Q(*(rng.normal(size=(3, 4, 5)).astype(np.float32) for _ in range(2)), np.ones((3, 4)), np.zeros((3, 4)), 0, 0)
    keys = [digest(a, b) for a, b in zip(q.sa1, q.sa2)]
    session = Session(2, 1500, keys, {}, tmp_path)
    for i in (1, 2):
        for side in ("left", "right"):
            (tmp_path / f"{i}_{side}.mp4").write_bytes(b"mp4 of query %d" % i)
    session.ready = 2
    lab.pending = dict(queries=q, obs_dim=3)
    lab.server.session = session
    client = Page(*lab.server.url.split("/?token="))
    yield client, lab, session
    lab.close()


def status(url: str, data: bytes = None) -> int:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, data=data), timeout=10) as reply:
            return reply.status
    except urllib.error.HTTPError as err:
        return err.code


def test_the_page_refuses_what_it_should_and_the_store_stays_consistent(page):
    client, lab, session = page
    base, token = client.url, client.token
    html = urllib.request.urlopen(f"{base}/?token={token}").read().decode()
    assert html.count("<video") == 2 and "answer-left" in html and "ArrowLeft" in html
    assert status(f"{base}/?token=wrong") == 403 and status(f"{base}/api/state") == 403
    assert status(f"{base}/clips/2-1/left.mp4?token={token}") == 200
    assert status(f"{base}/clips/2-3/left.mp4?token={token}") == 404  # not rendered yet
    assert status(f"{base}/clips/1-1/left.mp4?token={token}") == 409  # another session's
    label = f"{base}/api/label?token={token}"
    for bad in (
        b"not json",
        b'{"query": "2-1"}',
        b'{"query": "2-1", "answer": "up"}',
        b'{"query": "2-1", "answer": "left", "seconds": -1}',
        b'{"query": 7, "answer": "left"}',
    ):
        assert status(label, bad) == 400, bad
    assert status(label, b'{"query": "2-9", "answer": "left"}') == 404  # unknown
    assert status(label, b'{"query": "1-1", "answer": "left"}') == 409  # closed: not this session
    assert status(label, b'{"query": "2-3", "answer": "left"}') == 409  # not shown yet
    assert status(f"{base}/api/label?token=wrong", b'{"query": "2-1", "answer": "left"}') == 403
    assert client.post("2-1", "right") == 200
    assert client.post("2-1", "left") == 409  # a second tab answering the same query
    records = LabelStore(lab.store.path).records
    assert [(r["query_id"], r["answer"], r["label"]) for r in records] == [("2-1", "right", 1)]
    assert records[0]["seg1"]["obs"] == np.asarray(lab.pending["queries"].sa1[0][:, :3]).tolist()
    assert client.get("/api/state")["queries"][0]["answered"] and not session.done.is_set()


def test_a_person_labels_a_run_over_http_killed_mid_session_and_the_store_replays_it(tmp_path):
    run = tmp_path.joinpath("human", *RUN)
    first = HumanRun(tmp_path / "human")
    first.answer(1, ["left", "equal"])
    first.proc.send_signal(signal.SIGKILL)
    first.wait()
    kept = LabelStore(run / "labels.jsonl").records
    assert [r["answer"] for r in kept] == ["left", "equal"]

    again = HumanRun(tmp_path / "human")  # the same command: resumes and reopens the session where it stopped
    ids = again.answer(1, ["skip"])
    assert ids == ["1-3"], "the resumed session asked an answered query again"
    assert again.post("1-1", "right") == 409
    again.answer(2, ["right", "left", "right"])
    assert again.wait() == 0, "".join(again.stderr)[-3000:]
    records = LabelStore(run / "labels.jsonl").records
    assert [(r["query_id"], r["answer"]) for r in records] == [
        ("1-1", "left"),
        ("1-2", "equal"),
        ("1-3", "skip"),
        ("2-1", "right"),
        ("2-2", "left"),
        ("2-3", "right"),
    ]
    assert records[:2] == kept  # nothing lost, nothing rewritten
    sessions = read_csv(run / "sessions.csv")
    assert [int(r["labeled"]) for r in sessions] == [2, 3]

    store = str(run / "labels.jsonl")
    run_script(
        "pebble_uniform.py",
        "--seed",
        "7",
        *HUMAN_FLAGS,
        "--teacher",
        "replay",
        "--labels",
        store,
        "--output-dir",
        str(tmp_path / "replay"),
    )
    for table in ("train.csv", "eval.csv", "sessions.csv"):
        replayed = read_csv(tmp_path.joinpath("replay", *RUN, table))
        assert strip_timing(replayed) == strip_timing(read_csv(run / table)), table


def browser():
    """A headless Chromium driven by Selenium, or a skip saying what is missing."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not (chromium and driver):
        pytest.skip("Debian's chromium and chromium-driver are not installed (.ci/run installs them)")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = chromium
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--window-size=900,700",
        "--autoplay-policy=no-user-gesture-required",
    ):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=options)


# what the page shows and what it says, read in one script: two reads can straddle the page's own update (the old
# query's clips still playing, the progress line already the next query's), and a click acted on them answers nothing
PAGE = """const videos = [...document.querySelectorAll('video')].map(v => ({paused: v.paused, ready: v.readyState,
    time: v.currentTime, width: v.videoWidth, rect: v.getBoundingClientRect().toJSON()}));
return {videos: videos, progress: document.getElementById('progress').textContent,
    enabled: [...document.querySelectorAll('#buttons button')].map(b => !b.disabled)};"""


def query_shown(driver, progress: str = "", played: float = 0.1):
    """The two videos' states if a query is up, all read at one moment: both clips playing (past `played` s), the
    buttons enabled and the progress line holding `progress`; else None."""
    page = driver.execute_script(PAGE)
    videos = page["videos"]
    playing = len(videos) == 2 and all(not v["paused"] and v["ready"] >= 2 and v["time"] > played for v in videos)
    return videos if playing and all(page["enabled"]) and progress in page["progress"] else None


def test_a_real_browser_labels_every_query_by_keys_and_clicks(tmp_path):
    driver = browser()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    run = HumanRun(tmp_path)
    try:
        driver.get(f"{run.url}/?token={run.token}")
        given = []
        for session, actions in (
            (1, [Keys.ARROW_LEFT, "answer-equal", "s"]),
            (2, [Keys.ARROW_RIGHT, "answer-right", "answer-skip"]),
        ):
            for n, action in enumerate(actions):
                query = run.next_open(session)
                videos = until(
                    lambda n=n: query_shown(driver, f"query {n + 1} of 3", 0.2), 60, f"query {n + 1} playing"
                )
                assert all(v["width"] == 200 for v in videos), videos
                if session == 1 and n == 0:
                    shot = tmp_path / "page.png"
                    driver.save_screenshot(str(shot))
                    check_screenshot(shot, videos)
                if action.startswith("answer-"):
                    driver.find_element(By.ID, action).click()
                else:
                    driver.find_element(By.TAG_NAME, "body").send_keys(action)
                given.append(query)
                until(
                    lambda q=query: q not in [o["id"] for o in run.get("/api/state")["queries"] if not o["answered"]],
                    30,
                    f"{query} answered",
                )
        assert run.wait() == 0, "".join(run.stderr)[-3000:]
    finally:
        driver.quit()
        run.proc.kill()
    records = LabelStore(tmp_path.joinpath(*RUN, "labels.jsonl")).records
    assert [(r["query_id"], r["answer"]) for r in records] == list(
        zip(given, ["left", "equal", "skip", "right", "right", "skip"])
    )
    assert all(r["seconds"] > 0 for r in records)


def check_screenshot(path: Path, videos) -> None:
    """Both video elements show a picture (not a blank box): varied pixels inside each element's rectangle."""
    from PIL import Image

    image = np.asarray(Image.open(path).convert("RGB")).astype(float)
    for v in videos:
        r = v["rect"]
        box = image[int(r["top"]) + 5 : int(r["bottom"]) - 5, int(r["left"]) + 5 : int(r["right"]) - 5]
        assert box.size and box.std() > 10, f"the video at {r} looks blank"


def oracle_runs(out: Path, seed: int, **arms) -> dict:
    """Runs of pebble_uniform.py side by side, one thread each (the machine's two cores): {name: run directory}."""
    procs = {
        name: subprocess.Popen(
            [
                sys.executable,
                str(ROOT / "pebble_uniform.py"),
                "--seed",
                str(seed),
                *HUMAN_FLAGS,
                *flags,
                "--num-threads",
                "1",
                "--output-dir",
                str(out / name),
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, flags in arms.items()
    }
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"{name}: {err[-2000:]}"
    return {name: out.joinpath(name, *RUN[:3], f"seed{seed}") for name in arms}


def test_show_queries_and_capture_video_render_without_changing_the_run(tmp_path):
    runs = oracle_runs(tmp_path, 7, shown=["--show-queries", "--capture-video"], plain=[])
    run, plain = runs["shown"], runs["plain"]
    for table in ("train.csv", "eval.csv", "sessions.csv"):  # the same run as without the two flags
        assert strip_timing(read_csv(run / table)) == strip_timing(read_csv(plain / table)), table
    records = LabelStore(run / "labels.jsonl").records
    assert len(records) == 6 and {r["labeller"] for r in records} == {"oracle"}
    for r in records:  # the oracle teacher: the segment with the larger true return
        better = "right" if sum(r["seg2"]["reward"]) > sum(r["seg1"]["reward"]) else "left"
        assert r["answer"] == better
        clips = [
            run / "queries" / f"session{r['session']}" / f"{r['index'] + 1}_{side}.mp4" for side in ("left", "right")
        ]
        assert all(c.stat().st_size > 1000 for c in clips)

    reader = imageio_ffmpeg.read_frames(str(run / "videos" / "eval_step2500.mp4"))  # the one evaluation, at the end
    assert next(reader)["size"] == (320, 240) and sum(1 for _ in reader) == 1000
    acc = EventAccumulator(str(run / "tb"), size_guidance={"images": 0})
    acc.Reload()
    (gif,) = acc.Images("eval/video")  # TensorBoard's preview: half the size, every second frame
    assert gif.step == 2500 and (gif.width, gif.height) == (160, 120)

    out = tmp_path / "labels.npz"
    assert export_npz(run / "labels.jsonl", out) == 6
    data = np.load(out)
    assert data["seg1_obs"].shape == (6, 50, 24) and data["seg1_act"].shape == (6, 50, 6)
    assert list(data["answer"]) == [r["answer"] for r in records]
    assert np.array_equal(data["seg2_reward"][5], records[5]["seg2"]["reward"])

    # --preload-labels: what main() puts into the preference buffer before the first session
    args = pu.resolve(tyro.cli(pu.Args, args=[*HUMAN_FLAGS, "--preload-labels", str(run / "labels.jsonl")]))
    sa1, sa2, labels = load_preload(args, 24, 6)
    assert np.array_equal(sa1, np.concatenate([data["seg1_obs"], data["seg1_act"]], 2))
    assert list(labels) == [r["label"] for r in records]
    with pytest.raises(ValueError, match="holds segments of shape"):  # segments of another length
        other = [*HUMAN_FLAGS, "--segment", "40", "--preload-labels", str(run / "labels.jsonl")]
        load_preload(pu.resolve(tyro.cli(pu.Args, args=other)), 24, 6)
