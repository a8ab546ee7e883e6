"""The B-Pref simulated teacher (BPref reward_model.py, RewardModel.get_label): oracle, stochastic, myopic,
mistake, skip, equal; thresholds as train_PEBBLE.py:237-239 and 274-276 set them."""

import dataclasses
from dataclasses import dataclass

import numpy as np

EQUAL = -1  # label of an 'equally preferable' pair; 0: segment 1 preferred, 1: segment 2 preferred


@dataclass
class Teacher:
    beta: float = -1.0  # rationality; <= 0: a perfectly rational (deterministic) teacher
    gamma: float = 1.0  # myopic discount: the last step weighs 1, the first gamma**(H-1)
    eps_mistake: float = 0.0  # probability of flipping a label
    eps_skip: float = 0.0  # skip a pair when both segment returns are <= eps * mean segment return
    eps_equal: float = 0.0  # 'equal' when the returns differ by < eps * mean segment return
    thres_skip: float = 0.0
    thres_equal: float = 0.0

    @classmethod
    def from_args(cls, args) -> "Teacher":
        """The teacher of the --teacher-* flags."""
        return cls(
            args.teacher_beta,
            args.teacher_gamma,
            args.teacher_eps_mistake,
            args.teacher_eps_skip,
            args.teacher_eps_equal,
        )

    def set_thresholds(self, mean_segment_return: float, first_session: bool, bpref_quirks: bool) -> None:
        """BPref multiplies by eps twice after the first session (train_PEBBLE.py:274-276 with reward_model.py:152-156);
        the quirk is kept by default."""
        twice = bpref_quirks and not first_session
        self.thres_skip = mean_segment_return * self.eps_skip * (self.eps_skip if twice else 1.0)
        self.thres_equal = mean_segment_return * self.eps_equal * (self.eps_equal if twice else 1.0)

    def state_dict(self) -> dict:
        return dataclasses.asdict(self)

    def load_state_dict(self, state: dict) -> None:
        vars(self).update(state)

    def label(self, r1: np.ndarray, r2: np.ndarray, rng: np.random.Generator):
        """Labels pairs of segments from their true per-step rewards r1, r2 of shape (n, H).

        Returns (kept, labels): indices of the pairs that were not skipped, and their labels in {0, 1, EQUAL}.
        The steps run in BPref's order; the mistake draw happens even when eps_mistake is 0.
        """
        kept = np.arange(len(r1))
        if self.thres_skip > 0:
            kept = np.flatnonzero(np.maximum(r1.sum(1), r2.sum(1)) > self.thres_skip)
            r1, r2 = r1[kept], r2[kept]
        if len(kept) == 0:
            return kept, np.zeros(0, dtype=np.int64)
        equal = np.abs(r1.sum(1) - r2.sum(1)) < self.thres_equal
        weights = self.gamma ** np.arange(r1.shape[1] - 1, -1, -1, dtype=np.float64)
        g1, g2 = r1.astype(np.float64) @ weights, r2.astype(np.float64) @ weights
        if self.beta > 0:
            p_second = 0.5 * (1.0 + np.tanh(0.5 * self.beta * (g2 - g1)))  # sigmoid(beta * (g2 - g1))
            labels = (rng.random(len(kept)) < p_second).astype(np.int64)
        else:
            labels = (g1 < g2).astype(np.int64)  # exact ties: segment 1 (BPref)
        flip = rng.random(len(kept)) < self.eps_mistake
        labels[flip] = 1 - labels[flip]
        labels[equal] = EQUAL
        return kept, labels
