"""--feedback-mode king (king-of-the-hill, the dissertation's sections 3.8 and 6): the transitive closure of a
session's chain on hand-made chains with known closures, skips, equals and the cap, the budget accounting, and
the runs: a teacher's, a person's over HTTP, and the replay of the person's store."""

import dataclasses
import importlib.util
import math
import os
import signal
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from common import feedback
from common.harness import Progress
from common.human import LabelStore
from common.teacher import EQUAL
from conftest import ROOT, read_csv, run_script, until

sys.path.insert(0, str(ROOT))
# CLEANPEBBLE_KING_SCRIPT=path/to/mutant.py: scripts/mutants.py checks that breaks of the chain fail these tests
spec = importlib.util.spec_from_file_location(
    "king_script", os.environ.get("CLEANPEBBLE_KING_SCRIPT", ROOT / "pebble_uniform.py")
)
pu = importlib.util.module_from_spec(spec)
spec.loader.exec_module(pu)

ANSWER = {"left": 0, "right": 1, "equal": EQUAL}


def test_the_closure_of_hand_made_chains():
    assert feedback.chain_closure([(0, 1), (0, 2), (0, 3)], 4) == []  # the champion always wins: a star, no inference
    # every challenger wins: 3 > 2 > 1 > 0, so every pair is ordered; fewest answers first
    assert feedback.chain_closure([(1, 0), (2, 1), (3, 2)], 4) == [(2, 0, 2), (3, 1, 2), (3, 0, 3)]
    # 0 beats 1, then 2 beats 0 and 3: 2 > 1 through 0; 3 and 1 stay unordered
    assert feedback.chain_closure([(0, 1), (2, 0), (2, 3)], 4) == [(2, 1, 2)]
    assert feedback.chain_closure([], 3) == []


class Scripted:
    """A labeller that answers a session's chain from a list ('left', 'right', 'equal', 'skip'), one query a call,
    and keeps what it was shown and what it was told was inferred."""

    def __init__(self, answers):
        self.answers, self.shown, self.firsts, self.inferred = list(answers), [], [], None

    def label(self, queries, pool, session, step, teacher, rng, first=0, total=None):
        self.shown.append(queries)
        self.firsts.append((first, total))
        answer = self.answers[first]
        return (np.zeros(0, np.int64), np.zeros(0, np.int64)) if answer == "skip" else (np.array([0]), [ANSWER[answer]])

    def record_inferred(self, queries, pool, session, step, first):
        self.inferred = (queries, first)


def chain_queries(n):
    """n pairs whose segments say who they are: segment 1 of pair k is all 100 + k, segment 2 all k."""
    sa1 = np.stack([np.full((3, 2), 100.0 + k, np.float32) for k in range(n)])
    sa2 = np.stack([np.full((3, 2), float(k), np.float32) for k in range(n)])
    at = np.zeros((n, 2), np.int64)
    return pu.Queries(sa1, sa2, np.zeros((n, 3)), np.zeros((n, 3)), at, at)


def name(sa):
    """The chain's name of a segment: 'c' the first champion (segment 1 of pair 0), k the k-th challenger."""
    v = float(sa[0, 0])
    return "c" if v == 100.0 else int(v) + 1


def ask(answers, per_answer=1.0, mode="king"):
    args = SimpleNamespace(feedback_mode=mode, king_inferred_per_answer=per_answer)
    labeller, q = Scripted(answers), chain_queries(len(answers))
    progress = Progress()
    sa1, sa2, labels, inferred = pu.ask(q, q, None, progress, None, labeller, args, None)
    pairs = [(name(a), name(b), int(label)) for a, b, label in zip(sa1, sa2, labels)]
    asked = [(name(s.sa1[0]), name(s.sa2[0])) for s in labeller.shown]
    return pairs, inferred, asked, labeller


def test_the_winner_meets_the_next_challenger_and_the_chain_adds_what_it_implies():
    pairs, inferred, asked, labeller = ask(["right", "left", "right", "right"])
    # c vs 1: 1 wins; 1 vs 2: 1 stays; 1 vs 3: 3 wins; 3 vs 4: 4 wins. The champion is always on the left.
    assert asked == [("c", 1), (1, 2), (1, 3), (3, 4)]
    assert labeller.firsts == [(0, 4), (1, 4), (2, 4), (3, 4)]
    assert pairs[:4] == [("c", 1, 1), (1, 2, 0), (1, 3, 1), (3, 4, 1)]
    # 4 > 3 > 1 > {c, 2}: implied 4 > 1, 3 > c, 3 > 2 (two answers), 4 > c, 4 > 2 (three); the cap of 4 keeps 4
    assert pairs[4:] == [(3, "c", 0), (3, 2, 0), (4, 1, 0), (4, "c", 0)] and inferred == 4
    queries, first = labeller.inferred
    assert first == 4 and [(name(a), name(b)) for a, b in zip(queries.sa1, queries.sa2)] == [
        (3, "c"),
        (3, 2),
        (4, 1),
        (4, "c"),
    ]


def test_skips_and_equals_keep_the_champion_and_order_nothing():
    pairs, inferred, asked, _ = ask(["right", "skip", "equal", "left", "right"])
    assert asked == [("c", 1), (1, 2), (1, 3), (1, 4), (1, 5)]  # champion 1 stays through the skip and the equal
    assert pairs[:4] == [("c", 1, 1), (1, 3, EQUAL), (1, 4, 0), (1, 5, 1)]  # the skip gives no label
    assert pairs[4:] == [(5, "c", 0), (5, 4, 0)] and inferred == 2  # 5 > 1 > {c, 4}; 2 and 3 stay unordered


def test_the_cap_keeps_the_inferences_resting_on_the_fewest_answers():
    answers = ["right"] * 6  # 6 > 5 > ... > 1 > c: 15 implied pairs
    assert ask(answers, per_answer=10)[1] == 15
    pairs, inferred, _, _ = ask(answers, per_answer=0.5)
    assert inferred == 3 and pairs[6:] == [(2, "c", 0), (3, 1, 0), (4, 2, 0)]  # two answers each
    pairs, inferred, _, labeller = ask(answers, per_answer=0)
    assert inferred == 0 and len(pairs) == 6 and labeller.inferred is None


def test_sequential_each_new_segment_meets_the_one_before_whatever_the_answer():
    """SeqRank's sequential pairwise: the defender is the most recent segment, not the winner."""
    pairs, inferred, asked, _ = ask(["right", "left", "left", "right"], mode="sequential")
    assert asked == [("c", 1), (1, 2), (2, 3), (3, 4)]
    assert pairs[:4] == [("c", 1, 1), (1, 2, 0), (2, 3, 0), (3, 4, 1)]
    assert pairs[4:] == [(1, 3, 0)] and inferred == 1  # 1 > 2 > 3; 4 > 3 orders nothing more
    assert ask(["skip", "equal", "right"], mode="sequential")[2] == [("c", 1), (1, 2), (2, 3)]
    assert ask(["right", "left", "left", "right"], mode="king")[2] == [("c", 1), (1, 2), (1, 3), (1, 4)]


class Oracle(Scripted):
    """Answers each chain query by hidden i.i.d. returns of the segments (by their chain names)."""

    def __init__(self, returns):
        super().__init__([])
        self.returns = returns

    def label(self, queries, pool, session, step, teacher, rng, first=0, total=None):
        a, b = (self.returns[name(q[0])] for q in (queries.sa1, queries.sa2))
        return np.array([0]), np.array([0 if a > b else 1])


def root_pairwise_orders(r: dict, n: int) -> int:
    """Pairs a root-pairwise chain orders, counted independently: the champion is the root of a tree; a loser hangs
    below it, a winner becomes the new root above everything; the ordered pairs are the ancestor-descendant ones."""
    depth, champion = {"c": 0}, "c"
    for k in range(1, n + 1):
        if r[k] > r[champion]:
            depth = {v: d + 1 for v, d in depth.items()}
            depth[k], champion = 0, k
        else:
            depth[k] = depth[champion] + 1
    return sum(depth.values())


def sequential_orders(r: dict, n: int) -> int:
    """Pairs a sequential chain orders: i and j are ordered when every comparison between them goes one way."""
    names = ["c", *range(1, n + 1)]
    up = [r[names[i + 1]] > r[names[i]] for i in range(n)]
    return sum(1 for i in range(n) for j in range(i + 1, n + 1) if len(set(up[i:j])) == 1)


@pytest.mark.parametrize(
    "mode,count,expected",
    [("king", root_pairwise_orders, (1.7, 1.95)), ("sequential", sequential_orders, (1.38, 1.48))],
)
def test_labels_per_answer_on_iid_returns_match_an_independent_count(mode, count, expected):
    """With i.i.d. returns and no cap, a chain of n answers gives n + its closure labels; the closure's size equals an
    independent count on every chain. Labels per answer at n = 50: about 1.8 for root pairwise (king), about 1.43 for
    sequential (analytically 1 + 2 (e - 5/2) (1 - O(1/n)) = 1.44 as n grows: a monotone run of g + 1 has
    probability 2 / (g + 1)!). docs/king-of-the-hill.md quotes these."""
    rng, n, per_answer = np.random.default_rng(0), 50, []
    for _ in range(300):  # the king count is heavy-tailed: a low first champion orders much
        r = {"c": rng.normal(), **{k: rng.normal() for k in range(1, n + 1)}}
        args = SimpleNamespace(feedback_mode=mode, king_inferred_per_answer=1000.0)
        _, _, labels, inferred = pu.ask(
            chain_queries(n), chain_queries(n), None, Progress(), None, Oracle(r), args, None
        )
        assert len(labels) == count(r, n), "the chain's labels differ from the independent count"
        per_answer.append(len(labels) / n)
    assert expected[0] < np.mean(per_answer) < expected[1], np.mean(per_answer)
    if mode == "sequential":
        exact = 1 + sum((n + 1 - g) * 2 / math.factorial(g + 1) for g in range(2, n + 1)) / n
        assert abs(np.mean(per_answer) - exact) < 0.03  # the sample mean against the expectation


def test_pairs_mode_asks_the_queries_as_they_are():
    class Batch(Scripted):
        def label(self, queries, pool, session, step, teacher, rng, first=0, total=None):
            self.shown.append(queries)
            return np.array([0, 2]), np.array([1, 0])

    q, labeller = chain_queries(3), Batch([])
    sa1, sa2, labels, inferred = pu.ask(
        q, q, None, Progress(), None, labeller, SimpleNamespace(feedback_mode="pairs"), None
    )
    assert len(labeller.shown) == 1 and labeller.shown[0] is q and inferred == 0
    assert np.array_equal(sa1, q.sa1[[0, 2]]) and np.array_equal(sa2, q.sa2[[0, 2]]) and labels.tolist() == [1, 0]


def test_the_budget_counts_answers_asked_and_the_buffer_holds_the_inferred_labels_too():
    env = SimpleNamespace(episode_length=20, obs_dim=1, act_dim=1, state_dim=0)
    args = pu.resolve(pu.Args(env="walker_walk", segment=3, max_feedback=8, feedback_mode="king"))
    args = dataclasses.replace(args, king_inferred_per_answer=1.0, reward_update=1)
    pairs = dataclasses.replace(args, feedback_mode="pairs")
    assert feedback.label_capacity(args) == 16 and feedback.label_capacity(pairs) == 8
    pool, prefs = pu.reward_data(env, None, feedback.label_capacity(args), False, args, pu.torch.device("cpu"))
    for t in range(40):
        pool.add(np.array([t % 7]), np.array([0.0]), float(t % 5), t % 20 == 19)
    model = pu.RewardEnsemble(2, args, pu.torch.device("cpu"))
    progress = Progress(recent_true_returns=[1.0])
    teacher = SimpleNamespace(set_thresholds=lambda *a: None, thres_skip=0.0, thres_equal=0.0)
    labeller = Scripted(["right", "skip", "right", "right"])
    rng = np.random.default_rng(0)
    row = pu.feedback_session(progress, 4, pool, model, prefs, teacher, labeller, args, rng)
    # answers: c<1, skip, 1<3, 3<4 -> 3 labels given; implied 3 > c, 4 > 1 (two answers), 4 > c (three): 3, cap 4
    assert (progress.total_feedback, progress.labeled_feedback) == (4, 3)
    assert (row["queries"], row["labeled"], row["inferred"], prefs.size) == (4, 3, 3, 6)


# ---------------------------------------------------------------------------------------------- runs
KING_FLAGS = ["--feedback-mode", "king"]


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["king", "sequential"])
def test_a_chain_run_logs_its_inferred_labels_and_resumes_bit_for_bit(mode, tmp_path):
    from test_end_to_end import strip_timing
    from test_resume import RUN, command, first_session_logged, interrupt

    flags = ["--feedback-mode", mode]
    full = tmp_path / "full"
    run_script(*command(full)[1:], *flags)
    sessions = read_csv(full.joinpath(*RUN, "sessions.csv"))
    assert all(int(r["inferred"]) >= 0 for r in sessions) and sum(int(r["inferred"]) for r in sessions) > 0
    assert all(int(r["queries"]) == int(r["labeled"]) for r in sessions)  # the oracle answers every query

    cut = tmp_path / "cut"
    between = first_session_logged(cut.joinpath(*RUN))  # the chain's labels and counts cross the resume
    code, err = interrupt(cut, signal.SIGTERM, 0.2, cmd=[*command(cut), *flags], ready=between)
    assert code == 75 and len(read_csv(cut.joinpath(*RUN, "sessions.csv"))) < len(sessions), err[-2000:]
    run_script(*command(cut)[1:], *flags)
    for table in ("train.csv", "eval.csv", "sessions.csv"):
        assert strip_timing(read_csv(cut.joinpath(*RUN, table))) == strip_timing(read_csv(full.joinpath(*RUN, table)))


def answer_chain(person, session: int, answers) -> list:
    """A person's answers to a king session: each query opens once the one before is answered."""
    ids = []

    def fresh():  # the open query not yet answered (its id, never empty), else None
        query = person.next_open(session)
        return None if query in ids else query

    for answer in answers:
        query = until(fresh, 300, lambda: "".join(person.stderr)[-2000:], every=0.2)
        assert person.post(query, answer) == 200
        ids.append(query)
    return ids


@pytest.mark.slow
def test_a_person_labels_a_king_run_over_http_and_its_store_replays_it(tmp_path):
    from test_end_to_end import strip_timing
    from test_human import HUMAN_FLAGS, RUN, HumanRun

    run = tmp_path.joinpath("human", *RUN)
    person = HumanRun(tmp_path / "human", *KING_FLAGS)
    assert answer_chain(person, 1, ["right", "left", "right"]) == ["1-1", "1-2", "1-3"]
    assert answer_chain(person, 2, ["equal", "skip", "right"]) == ["2-1", "2-2", "2-3"]
    assert person.wait() == 0, "".join(person.stderr)[-3000:]
    records = LabelStore(run / "labels.jsonl").records
    given = [r for r in records if r["labeller"] == "human"]
    assert [(r["query_id"], r["answer"]) for r in given] == [
        ("1-1", "right"),
        ("1-2", "left"),
        ("1-3", "right"),
        ("2-1", "equal"),
        ("2-2", "skip"),
        ("2-3", "right"),
    ]
    # the champion stays on the left: query 2 shows query 1's winner (its right clip) on the left, and so on
    assert given[1]["seg1"] == given[0]["seg2"] and given[2]["seg1"] == given[1]["seg1"]
    assert given[4]["seg1"] == given[3]["seg1"] == given[5]["seg1"]
    # session 1: 3 > 1 > {c, 2}, so 3 > c and 3 > 2 are inferred; session 2: c ~ 1, 3 > c: nothing
    inferred = [r for r in records if r["labeller"] == "inferred"]
    assert [r["query_id"] for r in inferred] == ["1-inferred-1", "1-inferred-2"]
    assert inferred[0]["seg1"] == given[2]["seg2"] and inferred[0]["seg2"] == given[0]["seg1"]
    sessions = read_csv(run / "sessions.csv")
    assert [(int(r["labeled"]), int(r["inferred"])) for r in sessions] == [(3, 2), (2, 0)]

    store = str(run / "labels.jsonl")
    replay = tmp_path / "replay"
    run_script("pebble_uniform.py", "--seed", "7", *HUMAN_FLAGS, *KING_FLAGS, "--teacher", "replay", "--labels", store,
               "--output-dir", str(replay))  # fmt: skip
    for table in ("train.csv", "eval.csv", "sessions.csv"):
        assert strip_timing(read_csv(replay.joinpath(*RUN, table))) == strip_timing(read_csv(run / table)), table
    assert LabelStore(run / "labels.jsonl").records == records  # a replay writes nothing into the store it reads
