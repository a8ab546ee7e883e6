import numpy as np
import pytest

from common.teacher import EQUAL, Teacher


def pairs():
    # three pairs of 4-step segments with returns (1, 2), (3, 1), (2, 2)
    r1 = np.array([[0.25] * 4, [0.75] * 4, [0.5] * 4])
    r2 = np.array([[0.5] * 4, [0.25] * 4, [0.5] * 4])
    return r1, r2


def test_oracle_prefers_higher_return_and_ties_go_to_segment_one():
    kept, labels = Teacher().label(*pairs(), np.random.default_rng(0))
    assert kept.tolist() == [0, 1, 2]
    assert labels.tolist() == [1, 0, 0]


def test_myopic_weights_the_last_steps_most():
    # segment 1 has the larger return (2.0 vs 1.5) but segment 2 earns late
    r1 = np.array([[1.0, 1.0, 0.0, 0.0]])
    r2 = np.array([[0.0, 0.0, 0.5, 1.0]])
    gamma = 0.5
    g1 = 1.0 * gamma**3 + 1.0 * gamma**2  # weights gamma^(H-1-t)
    g2 = 0.5 * gamma**1 + 1.0
    assert g2 > g1
    assert Teacher(gamma=gamma).label(r1, r2, np.random.default_rng(0))[1].tolist() == [1]
    assert Teacher(gamma=1.0).label(r1, r2, np.random.default_rng(0))[1].tolist() == [0]


def test_stochastic_teacher_follows_bradley_terry():
    n, beta = 40000, 0.8
    r1 = np.tile([[0.25] * 4], (n, 1))  # return 1
    r2 = np.tile([[0.5] * 4], (n, 1))  # return 2
    labels = Teacher(beta=beta).label(r1, r2, np.random.default_rng(1))[1]
    expected = 1 / (1 + np.exp(-beta * (2 - 1)))
    assert abs(labels.mean() - expected) < 0.01


def test_mistakes_flip_labels_at_the_given_rate():
    r1, r2 = pairs()
    assert Teacher(eps_mistake=1.0).label(r1, r2, np.random.default_rng(0))[1].tolist() == [0, 1, 1]
    n = 40000
    labels = Teacher(eps_mistake=0.3).label(np.zeros((n, 4)), np.ones((n, 4)), np.random.default_rng(2))[1]
    assert abs((labels == 0).mean() - 0.3) < 0.01


def test_mistake_draw_is_consumed_even_without_mistakes():
    rng, ref = np.random.default_rng(5), np.random.default_rng(5)
    Teacher().label(*pairs(), rng)
    ref.random(3)
    assert rng.random() == ref.random()


def test_skip_drops_pairs_whose_both_returns_are_at_most_the_threshold():
    t = Teacher(eps_skip=1.0)
    t.thres_skip = 2.0  # pair 0: max 2 -> skipped; pair 1: 3 -> kept; pair 2: 2 -> skipped
    kept, labels = t.label(*pairs(), np.random.default_rng(0))
    assert kept.tolist() == [1] and labels.tolist() == [0]
    t.thres_skip = 5.0
    kept, labels = t.label(*pairs(), np.random.default_rng(0))
    assert kept.size == 0 and labels.size == 0


def test_equal_marks_close_returns_and_overrides_mistakes():
    t = Teacher(eps_equal=1.0, eps_mistake=1.0)
    t.thres_equal = 1.5  # |diff|: 1, 2, 0 -> pairs 0 and 2 equal
    labels = t.label(*pairs(), np.random.default_rng(0))[1]
    assert labels.tolist() == [EQUAL, 1, EQUAL]


@pytest.mark.parametrize("quirks,later", [(True, 0.1 * 0.1 * 10), (False, 0.1 * 10)])
def test_thresholds_first_session_and_later(quirks, later):
    t = Teacher(eps_skip=0.1, eps_equal=0.1)
    t.set_thresholds(10.0, first_session=True, bpref_quirks=quirks)
    assert t.thres_skip == pytest.approx(1.0) and t.thres_equal == pytest.approx(1.0)
    t.set_thresholds(10.0, first_session=False, bpref_quirks=quirks)
    assert t.thres_skip == pytest.approx(later) and t.thres_equal == pytest.approx(later)
