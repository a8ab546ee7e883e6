"""The labelling page as a person meets it, in headless Chromium, for a pairs-mode and a king-mode run: where the
answer stands in the session and the run, the champion and the challenger marked (king), one terminal line per
session, a run killed mid-session noticed within seconds, the stale tab of the run restarted on its fixed port told
so, the answers reused on resume not rendered again, the end of labelling said as such (docs/human-labelling.md)."""

import hashlib
import os
import re
import shutil
import signal
import socket
import time

import pytest

from common.human import LabelStore
from conftest import until
from test_human import RUN, HumanRun, browser, check_screenshot, query_shown

STOPPED = "The run has stopped"
DONE = "Labelling is done"
LEFT = "after it, {} and {} answers left in the run."


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Tab:
    """One browser tab on the page: what it says and what can be clicked."""

    def __init__(self, driver):
        from selenium.webdriver.common.by import By

        self.driver, self.by = driver, By

    def text(self, element: str) -> str:
        return self.driver.find_element(self.by.ID, element).text

    def status_class(self) -> str:
        return self.driver.find_element(self.by.ID, "status").get_attribute("class")

    def buttons_enabled(self) -> list:
        return [b.is_enabled() for b in self.driver.find_elements(self.by.CSS_SELECTOR, "#buttons button")]

    def showing(self, progress: str = ""):
        """A query is up whose progress line holds `progress` (read at one moment: test_human.query_shown)."""
        return query_shown(self.driver, progress)

    def click(self, answer: str) -> None:
        self.driver.find_element(self.by.ID, f"answer-{answer}").click()


def stderr_lines(run: HumanRun, pattern: str) -> list:
    while not run.lines.empty():
        run.stderr.append(run.lines.get())
    return [line for line in run.stderr if re.search(pattern, line)]


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("mode", ["pairs", "king"])
def test_the_page_through_a_run_killed_resumed_and_finished(mode, tmp_path):
    king = mode == "king"
    driver = browser()
    tab = Tab(driver)
    port = free_port()
    flags = ["--label-port", str(port), *(["--feedback-mode", "king"] if king else [])]
    run_dir = tmp_path.joinpath(*RUN)
    first = HumanRun(tmp_path, *flags)
    second = None
    try:
        driver.get(f"{first.url}/?token={first.token}")
        # --- session 1: where the answer stands, the captions, the champion kept or replaced
        videos = until(tab.showing, 90, "the first query shown")
        unit = "answer 1 of 3 in this session's chain" if king else "query 1 of 3"
        assert tab.text("progress") == f"Session 1 of 2 (step 1500): {unit}"
        assert (
            tab.text("budget") == "3 answers left in this session; after it, 1 session and 3 answers left in the run."
        )
        left, right = tab.text("caption-left"), tab.text("caption-right")
        if king:
            assert left.startswith("Current best (the champion)") and "stays if you prefer it" in left
            assert right.startswith("Challenger") and "becomes the current best" in right
            shots = os.environ.get("CLEANPEBBLE_SCREENSHOTS")  # docs/human-labelling.md's screenshot is made so
            shot = tmp_path / "king.png"
            driver.save_screenshot(str(shot))
            check_screenshot(shot, videos)
            if shots:
                shutil.copy(shot, os.path.join(shots, "human-labelling-king.png"))
        else:
            assert left.startswith("left") and right.startswith("right")
        for n, answer in enumerate(["right", "left", "left"]):
            until(lambda n=n: tab.showing(f"{n + 1} of 3"), 60, f"query {n + 1}")
            assert tab.text("budget").startswith(f"{3 - n} answer")
            tab.click(answer)
        clips = run_dir / "queries" / "session1"
        if king:  # the challenger preferred in answer 1 is answer 2's champion: the same clip
            assert sha(clips / "2_left.mp4") == sha(clips / "1_right.mp4")
            assert sha(clips / "3_left.mp4") == sha(clips / "1_right.mp4")  # kept: "left" was preferred
        # a query answered twice (a second tab, a double click): the page shows the server's refusal
        # in one script: the page's own poll (every second) may set current back to null between two of them
        driver.execute_script("current = '1-1'; busy = false; answer('left');")
        refused = ("answered already", "is not open", "unknown query")
        until(lambda: any(r in tab.text("status") for r in refused), 10, "the server's refusal on the page")
        # the terminal: one line per session, none per chain query
        assert len(stderr_lines(first, r"^session 1: ")) == 1
        assert stderr_lines(first, r"^session 1: 3 queries to label at http://")
        # --- session 2: one answer, then the run is killed
        until(lambda: tab.showing("Session 2 of 2"), 90, "session 2")
        assert (
            tab.text("budget") == "3 answers left in this session; after it, 0 sessions and 0 answers left in the run."
        )
        tab.click("left")
        until(lambda: any(r["session"] == 2 for r in LabelStore(run_dir / "labels.jsonl").records), 10, "stored")
        first.proc.send_signal(signal.SIGKILL)
        first.wait()
        start = time.time()
        until(lambda: STOPPED in tab.text("status"), 8, "the dead run noticed")
        assert time.time() - start < 8 and tab.status_class() == "stopped" and not any(tab.buttons_enabled())
        assert "labels.jsonl" in tab.text("status") and "same command" in tab.text("status")
        # --- the same command again, on the same port: the old tab is told its token is stale
        shutil.rmtree(run_dir / "queries")  # what a resume renders shows here
        second = HumanRun(tmp_path, *flags)
        until(lambda: "wrong or missing token" in tab.text("status"), 15, "the stale tab")
        assert not any(tab.buttons_enabled())
        until(lambda: stderr_lines(second, r"^session 2: 2 queries to label at http://"), 120, "session 2 reopened")
        assert len(stderr_lines(second, r"^session 2: 1 answers reused from labels\.jsonl$")) == 1
        assert len(stderr_lines(second, r"^session 2: ")) == 2  # reused, then to label: nothing per query
        driver.get(f"{second.url}/?token={second.token}")
        for n in (1, 2):
            until(lambda n=n: tab.showing(f"{n + 1} of 3"), 90, f"resumed query {n + 1}")
            tab.click("right")
        assert not (run_dir / "queries" / "session2" / "1_left.mp4").exists()  # answered before: not rendered
        assert (run_dir / "queries" / "session2" / "3_left.mp4").exists()
        # --- the end: labelling done, said as such, also once the run (and its page's server) is gone
        until(lambda: DONE in tab.text("status"), 30, "the last session's end")
        assert tab.status_class() == "done" and not any(tab.buttons_enabled())
        assert "trains on" in tab.text("status") and "next session" not in tab.text("status")
        assert second.wait() == 0, "".join(second.stderr)[-3000:]
        time.sleep(6)  # the server is gone with the run: the page keeps saying labelling is done
        assert DONE in tab.text("status") and STOPPED not in tab.text("status")
    finally:
        driver.quit()
        for run in (first, second):
            if run is not None:
                run.proc.kill()
    assert len((run_dir / "labels.jsonl").read_text().splitlines()) >= 6
