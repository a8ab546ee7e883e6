"""QPA, SURF, RUNE and RIME: each mechanism pinned against a hand computation (docs/rivals.md)."""

import dataclasses
import math
import os
import re
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import ROOT, run_script

# scripts/mutants.py points this at a folder of mutated copies of the four scripts
sys.path.insert(0, os.environ.get("CLEANPEBBLE_RIVALS_DIR", str(ROOT)))
import pebble_qpa as qpa  # noqa: E402
import pebble_rime as rime  # noqa: E402
import pebble_rune as rune  # noqa: E402
import pebble_surf as surf  # noqa: E402

CPU = torch.device("cpu")
OBS, ACT, T = 3, 2, 20  # a toy task: 3-d observations, 2-d actions, episodes of 20 steps


def toy_env(length: int = T):
    return SimpleNamespace(episode_length=length, obs_dim=OBS, act_dim=ACT, state_dim=0)


def args_of(module, **flags):
    return module.resolve(module.Args(**{"segment": 8, "max_feedback": 100, "num_train_steps": 1000, **flags}))


def fill(pool, buffer, episodes: int, length: int = T) -> None:
    """Runs `episodes` toy episodes into the pool and the buffer in lockstep, as main() does; obs[0] is the global step
    and obs[1] the episode number, so every row says where it came from."""
    for step in range(episodes * length):
        obs = np.array([step, step // length, 0.5], dtype=np.float32)
        act = np.array([0.1, -0.1], dtype=np.float32)
        pool.add(obs, act, float(step % 7), (step + 1) % length == 0)
        buffer.add(obs, act, 0.0, obs, 1.0)


def buffers(module, args, capacity: int = 1000):
    buffer = module.ReplayBuffer(capacity, OBS, ACT, CPU)
    pool, prefs = module.reward_data(toy_env(), buffer, 100, False, args, CPU)
    return buffer, pool, prefs


# -------- QPA -------------------------------------------------------------------------------------------------------
def test_qpa_pool_holds_exactly_the_last_max_reward_buffer_size_episodes_and_queries_come_from_them():
    args = args_of(qpa, max_reward_buffer_size=3)
    buffer, pool, _ = buffers(qpa, args)
    fill(pool, buffer, 7)
    held = sorted({int(e) for e in pool.inputs[pool.episodes(), :, 1].ravel()})
    assert held == [4, 5, 6]
    q = qpa.sample_uniform(pool, 500, args, np.random.default_rng(0))
    assert {int(e) for e in np.concatenate([q.sa1[:, :, 1].ravel(), q.sa2[:, :, 1].ravel()])} == {4, 5, 6}
    baseline_pool = qpa.QueryPool(qpa.QUERY_POOL_EPISODES, T, OBS, ACT)  # PEBBLE's pool keeps all seven
    fill(baseline_pool, qpa.ReplayBuffer(1000, OBS, ACT, CPU), 7)
    assert len(baseline_pool.episodes()) == 7


def sac_batch(module, args, buffer, pool, total_feedback, reset=False, seed=0, model=None):
    progress = SimpleNamespace(total_feedback=total_feedback, step=buffer.size)
    return module.sac_batch(buffer, model, pool, progress, args, np.random.default_rng(seed), reset)


def test_qpa_hybrid_batch_mixes_uniform_and_recent_transitions_while_the_budget_lasts():
    args = args_of(qpa, max_reward_buffer_size=2, batch_size=64, her_ratio=0.25)
    buffer, pool, _ = buffers(qpa, args)
    fill(pool, buffer, 10)
    buffer.add(np.full(OBS, 200, np.float32), np.zeros(ACT, np.float32), 0.0, np.zeros(OBS, np.float32), 1.0)
    obs = sac_batch(qpa, args, buffer, pool, total_feedback=10)[0][:, 0].numpy()
    assert len(obs) == 64
    # the recent share: uniform over the last 2 * 20 transitions (rows 161..200: the step in progress counts)
    recent = obs[48:]
    assert len(recent) == 16 and recent.min() >= 161 and recent.max() <= 200
    assert obs[:48].min() < 161  # the rest is uniform over all 201 rows (48 draws: one below 161 for sure)
    rng = np.random.default_rng(0)  # the draw order: the uniform share first, then the recent one
    first = rng.integers(0, buffer.size, size=48)
    second = (buffer.idx - 40 + rng.integers(0, 40, size=16)) % buffer.capacity
    assert np.array_equal(obs, np.r_[first, second].astype(np.float32))
    # after the budget, and in the reset updates: the uniform batch
    for kwargs in (dict(total_feedback=100), dict(total_feedback=10, reset=True)):
        obs = sac_batch(qpa, args, buffer, pool, **kwargs)[0][:, 0].numpy()
        assert np.array_equal(obs, np.random.default_rng(0).integers(0, buffer.size, size=64).astype(np.float32))


def test_qpa_crops_are_contiguous_35_to_45_of_50_steps_the_same_length_for_both_segments():
    m1, m2 = qpa.crop_masks(7, 50, 20, np.random.default_rng(1), CPU)
    assert m1.shape == m2.shape == (140, 50)
    for mask in (m1, m2):
        ones = mask.numpy().astype(bool)
        lengths = ones.sum(1)
        assert lengths.min() >= 35 and lengths.max() <= 45
        first, last = ones.argmax(1), 49 - ones[:, ::-1].argmax(1)
        assert np.array_equal(last - first + 1, lengths)  # one window, no holes
    assert torch.equal(m1.sum(1), m2.sum(1))  # a pair's two windows are equally long
    assert not torch.equal(m1[:7], m1[7:14])  # each copy is cropped anew


def contradictory_prefs(module, n: int, segment: int = 8):
    """n labelled pairs, each twice with opposite labels: no model gets above 50%."""
    prefs = module.PreferenceBuffer(2 * n, segment, OBS + ACT, CPU)
    sa = np.random.default_rng(0).normal(size=(n, segment, OBS + ACT)).astype(np.float32)
    sb = np.random.default_rng(1).normal(size=(n, segment, OBS + ACT)).astype(np.float32)
    prefs.add(np.r_[sa, sa], np.r_[sb, sb], np.r_[np.zeros(n, int), np.ones(n, int)])
    return prefs


def count_steps(model) -> list:
    steps, step = [], model.opt.step

    def counted(*a, **k):
        steps.append(1)
        return step(*a, **k)

    model.opt.step = counted
    return steps


@pytest.mark.parametrize("copies", [0, 3])
def test_qpa_trains_ceil_iters_times_labels_over_128_steps_and_stops_at_98_percent(copies):
    args = args_of(qpa, reward_update_iters=100, data_aug_ratio=copies, ensemble_size=1)
    torch.manual_seed(0)
    model = qpa.RewardEnsemble(OBS + ACT, args, CPU)
    prefs, steps = contradictory_prefs(qpa, 100), count_steps(model)
    accuracy, epochs = qpa.train_reward(model, prefs, args, np.random.default_rng(0))
    assert len(steps) == math.ceil(100 * 200 / 128) == 157 and epochs == math.ceil(157 / 2)
    assert accuracy < 0.98
    # consistent labels: the running accuracy reaches 98% and training stops long before
    consistent = qpa.PreferenceBuffer(200, 8, OBS + ACT, CPU)
    sa = np.random.default_rng(2).normal(size=(200, 8, OBS + ACT)).astype(np.float32)
    consistent.add(sa + 3, sa, np.ones(200, int) * 0)
    steps.clear()
    args = dataclasses.replace(args, reward_update_iters=2000)
    accuracy, _ = qpa.train_reward(model, consistent, args, np.random.default_rng(0))
    assert accuracy >= 0.98 and len(steps) < math.ceil(2000 * 200 / 128)


def test_qpa_defaults_are_run_qpa_sh_s():
    a = qpa.resolve(qpa.Args(env="walker_walk"))
    assert (a.ensemble_size, a.max_reward_buffer_size, a.her_ratio, a.data_aug_ratio, a.reward_update_iters) == (
        1,
        10,
        0.5,
        20,
        2000,
    )


def test_qpa_on_meta_world_follows_its_meta_world_path():
    """run_QPA.sh: pools of 30 episodes (60 on door-open), reward_update 200; train_QPA.py's Meta-world branch:
    PEBBLE's reward epochs until the accuracy exceeds 97%, no augmentation."""
    for env, pool in (("metaworld_drawer-open-v3", 30), ("metaworld_door-open-v3", 60), ("walker_walk", 10)):
        a = qpa.resolve(qpa.Args(env=env))
        assert (a.max_reward_buffer_size, a.reward_epochs) == (pool, 0 if env == "walker_walk" else 200), env
    args = args_of(qpa, reward_epochs=7, ensemble_size=1)
    torch.manual_seed(0)
    model = qpa.RewardEnsemble(OBS + ACT, args, CPU)
    prefs, steps = contradictory_prefs(qpa, 150), count_steps(model)  # 300 pairs: 3 minibatches an epoch
    accuracy, epochs = qpa.train_reward(model, prefs, args, np.random.default_rng(0))
    assert epochs == 7 and len(steps) == 7 * math.ceil(300 / 128) and accuracy < 0.97  # whole epochs, to the cap
    consistent = qpa.PreferenceBuffer(200, 8, OBS + ACT, CPU)
    sa = np.random.default_rng(2).normal(size=(200, 8, OBS + ACT)).astype(np.float32)
    consistent.add(sa + 3, sa, np.zeros(200, int))
    steps.clear()
    args = dataclasses.replace(args, reward_epochs=200)
    accuracy, epochs = qpa.train_reward(model, consistent, args, np.random.default_rng(0))
    assert accuracy > 0.97 and epochs < 200 and len(steps) == epochs * 2  # stopped by PEBBLE's 97%, per epoch
    # no crops: the epochs see the pairs whole (a crop mask would change the logits and draw from the rng)
    rng = np.random.default_rng(5)
    qpa.train_reward(model, consistent, dataclasses.replace(args, reward_epochs=1, data_aug_ratio=20), rng)
    fresh = np.random.default_rng(5)
    fresh.permutation(200)  # one epoch's draw: PEBBLE's shuffle, nothing else
    assert rng.integers(1 << 30) == fresh.integers(1 << 30)


# -------- RUNE ------------------------------------------------------------------------------------------------------
def test_rune_bonus_weight_decays_as_in_its_code():
    a = args_of(rune)
    assert rune.bonus_weight(a, 0) == 0.05
    assert rune.bonus_weight(a, 100_000) == pytest.approx(0.05 * math.exp(100_000 * math.log1p(-1e-5)), rel=1e-12)
    assert rune.bonus_weight(a, 100_000) == pytest.approx(0.018394, abs=1e-6)
    assert rune.bonus_weight(dataclasses.replace(a, beta_schedule="constant"), 100_000) == 0.05


def test_rune_batch_reward_is_r_hat_plus_beta_times_the_members_population_std():
    args = args_of(rune, batch_size=32, ensemble_size=3)
    buffer, pool, _ = buffers(rune, args)
    fill(pool, buffer, 3)
    buffer.reward[: buffer.size] = torch.linspace(-1, 1, buffer.size).unsqueeze(-1)
    torch.manual_seed(0)
    model = rune.RewardEnsemble(OBS + ACT, args, CPU)
    progress = SimpleNamespace(total_feedback=0, step=40_000)
    for reset in (False, True):
        obs, act, reward, *_ = rune.sac_batch(buffer, model, pool, progress, args, np.random.default_rng(3), reset)
        stored = buffer.sample(32, np.random.default_rng(3))[2]
        members = np.stack([m(torch.cat([obs, act], -1)).detach().numpy()[:, 0] for m in model.members])
        expected = stored.numpy()[:, 0] + 0.05 * (1 - 1e-5) ** 40_000 * members.std(0)  # numpy: ddof 0
        assert np.allclose(reward.numpy()[:, 0], expected, rtol=1e-5, atol=1e-7)
        assert (reward - stored).min() > 0  # three different members disagree everywhere


# -------- SURF ------------------------------------------------------------------------------------------------------
def test_surf_unlabelled_pairs_read_from_the_replay_buffer_are_the_pool_segments():
    args = args_of(surf)
    buffer, pool, prefs = buffers(surf, args)
    fill(pool, buffer, 5)
    for _ in range(7):  # an episode in progress
        buffer.add(np.zeros(OBS, np.float32), np.zeros(ACT, np.float32), 0.0, np.zeros(OBS, np.float32), 1.0)
        pool.add(np.zeros(OBS, np.float32), np.zeros(ACT, np.float32), 0.0, False)
    q = surf.sample_uniform(pool, 40, surf.widened(args), np.random.default_rng(0))
    assert q.sa1.shape == (40, 8 + 2 * 5, OBS + ACT)
    prefs.add_unlabeled(q, pool, step=5 * T + 7)
    s1, s2 = prefs.unlabeled_pairs(torch.arange(40))
    assert np.array_equal(s1.numpy(), q.sa1) and np.array_equal(s2.numpy(), q.sa2)


def test_surf_unlabelled_store_is_a_ring_of_its_capacity_that_overwrites_the_oldest(monkeypatch):
    """reward_model_semi_dataaug.py capacity=5e5: past it, new pairs overwrite the oldest, wrapping round."""
    assert surf.UNLABELED_CAPACITY == 500_000
    monkeypatch.setattr(surf, "UNLABELED_CAPACITY", 10)
    args = args_of(surf)
    buffer, pool, prefs = buffers(surf, args)
    fill(pool, buffer, 5)
    drawn = []
    for n in (4, 4, 4, 7):  # 4, 8, then 12 (wraps by 2), then 19 (wraps again, past the ring's start)
        q = surf.sample_uniform(pool, n, surf.widened(args), np.random.default_rng(n + len(drawn)))
        prefs.add_unlabeled(q, pool, step=5 * T)
        drawn += list(zip(q.sa1[:, 0, 0], q.sa2[:, 0, 0]))  # obs[0] of a segment's first step is its global step
        s1, s2 = prefs.unlabeled_pairs(torch.arange(len(prefs.unlabeled)))
        ring = [None] * min(len(drawn), 10)
        for i, pair in enumerate(drawn):
            ring[i % 10] = pair  # SURF's copy into u_buffer_index, wrapping round
        assert list(zip(s1[:, 0, 0].tolist(), s2[:, 0, 0].tolist())) == [tuple(map(float, p)) for p in ring]
    assert prefs.written == 19 and len(prefs.unlabeled) == 10


def test_surf_crops_are_segment_plus_or_minus_crop_range_inside_the_widened_segment():
    args = args_of(surf, segment=20, dataaug_window=5, crop_range=5)
    ones = torch.ones(500, 30)
    logits = surf.crop(ones, 2 * ones, args, np.random.default_rng(0))
    lengths = logits[:, 0]
    assert lengths.min() >= 15 and lengths.max() <= 25 and len(set(lengths.tolist())) > 5
    assert torch.equal(logits[:, 1], 2 * lengths)  # both segments of a pair get windows of the same length
    ramp = torch.arange(30.0).expand(500, 30)
    starts = surf.crop(ramp, ramp, args, np.random.default_rng(0))  # the sum of a ramp's window says where it starts
    assert not torch.equal(starts[:, 0], starts[:, 1])  # each segment its own place


def test_surf_pseudo_labels_come_from_the_middle_steps_and_only_above_the_threshold():
    args = args_of(surf, segment=10, dataaug_window=5, threshold_u=0.99)
    v1, v2 = torch.zeros(3, 20), torch.zeros(3, 20)
    v1[0, :5] = 10.0  # pair 0: segment 1 is better in its margin only; the middle says segment 2 by 5
    v2[0, 5:15] = 0.5
    v1[1, 5:15] = 0.5  # pair 1: the middle says segment 1 by 5 (p = 0.993)
    v1[2, 5:15] = 0.3  # pair 2: by 3 (p = 0.95): below the threshold
    labels, confident = surf.pseudo_labels(v1, v2, args)
    assert labels[:2].tolist() == [1, 0] and confident.tolist() == [True, True, False]


def test_surf_session_shows_the_teacher_the_middle_and_keeps_widened_and_unlabelled_pairs():
    args = args_of(surf, segment=8, dataaug_window=3, inv_label_ratio=4, reward_update_iters=10)
    buffer, pool, prefs = buffers(surf, args)
    fill(pool, buffer, 4)
    seen = []

    class Labeller:
        def label(self, queries, pool, session, step, teacher, rng):
            seen.append(queries)
            return np.arange(len(queries.r1)), (queries.r1.sum(1) < queries.r2.sum(1)).astype(int)

    model = surf.RewardEnsemble(OBS + ACT, args, CPU)
    progress = SimpleNamespace(sessions=0, recent_true_returns=[1.0], step=4 * T, total_feedback=0, labeled_feedback=0)
    teacher = surf.Teacher(-1, 1, 0, 0, 0)
    row = surf.feedback_session(progress, 5, pool, model, prefs, teacher, Labeller(), args, np.random.default_rng(0))
    shown = seen[0]
    assert shown.sa1.shape == (5, 8, OBS + ACT) and prefs.seg1.shape[1] == 8 + 2 * 3
    assert np.array_equal(prefs.seg1[:5, 3:11].numpy(), shown.sa1)  # the stored pair is the shown one plus margins
    assert np.array_equal(shown.at1[:, 1], prefs.seg1[:5, 3, 0].numpy() % T)  # a clip starts where the middle starts
    assert len(prefs.unlabeled) == 5 * 4 and row["labeled"] == 5


def test_surf_trains_ceil_iters_times_labels_over_128_steps_without_early_stop():
    args = args_of(surf, segment=8, dataaug_window=2, crop_range=2, reward_update_iters=100, inv_label_ratio=2)
    buffer, pool, prefs = buffers(surf, args)
    fill(pool, buffer, 4)
    q = surf.sample_uniform(pool, 20, surf.widened(args), np.random.default_rng(0))
    prefs.add(q.sa1 + 5, q.sa1, np.zeros(20, int))  # easy labels: PEBBLE's 97% stop would end after a few epochs
    prefs.add_unlabeled(q, pool, 4 * T)
    model = surf.RewardEnsemble(OBS + ACT, args, CPU)
    steps = count_steps(model)
    surf.train_reward(model, prefs, args, np.random.default_rng(0))
    assert len(steps) == math.ceil(100 * 20 / 128) == 16


def test_surf_defaults_are_its_readme_and_config():
    a = surf.resolve(surf.Args(env="walker_walk"))
    assert (a.inv_label_ratio, a.threshold_u, a.mu, a.lambda_u, a.dataaug_window, a.crop_range) == (
        100,
        0.99,
        4,
        1,
        5,
        5,
    )
    assert (a.reward_update_iters, a.sampling, a.ensemble_size) == (1000, "disagreement", 3)


# -------- RIME ------------------------------------------------------------------------------------------------------
def rime_prefs(labels, segment: int = 8, seed: int = 0, wrong=None):
    """RIME's buffer holding len(labels) random pairs with those labels (`wrong`: which are wrong, None: unknown)."""
    n, rng = len(labels), np.random.default_rng(seed)
    prefs = rime.RimePreferences(n, segment, OBS + ACT, CPU)
    sa, sb = (rng.normal(size=(n, segment, OBS + ACT)).astype(np.float32) for _ in range(2))
    prefs.add(sa, sb, np.array(labels), wrong)
    return prefs


def test_rime_defaults_are_its_scripts():
    a = args_of(rime, env="walker_walk")  # run_parallel.sh's DMC command, train_RIME.py's k and tau
    assert (a.rime_alpha, a.rime_beta_init, a.rime_beta_min, a.rime_k, a.flip_tau) == (0.5, 3.0, 1.0, 60, 0.001)
    assert (a.least_reward_update, a.threshold_variance, a.sampling, a.warm_start_steps) == (
        15,
        "kl",
        "disagreement",
        5,
    )
    assert (a.trust, a.flipping, a.reward_update) == (True, True, 50)
    m = rime.resolve(rime.Args(env="metaworld_button-press-v3"))
    assert (m.rime_k, m.least_reward_update, m.reward_update) == (600, 5, 10)


@pytest.mark.parametrize(
    "flags, warmup",
    [(dict(max_feedback=1000, reward_batch=100), 50), (dict(preset="small"), 45), (dict(reward_warmup=7), 7)],
)
def test_rime_learning_rate_warms_up_over_train_rime_s_count_of_epochs(flags, warmup):
    """int(1/3 * max_feedback / reward_batch * least_reward_update + 0.5): 1000 / 100 * 15 / 3 = 50 on walker_walk,
    180 / 20 * 15 / 3 = 45 at --preset small."""
    assert rime.warmup_epochs(rime.resolve(rime.Args(env="walker_walk", **flags))) == warmup
    assert rime.warmup_epochs(rime.resolve(rime.Args(env="metaworld_button-press-v3"))) == 333  # 10000 / 50 * 5 / 3


def test_rime_trusts_below_its_threshold_and_flips_labels_above_minus_ln_tau():
    args, prefs = args_of(rime), rime_prefs([0, 1, 0, rime.EQUAL, 1, 0])
    prefs.loss_max, prefs.loss_var = 0.5, 0.2
    losses = np.array([0.1, 1.54, 1.55, 7.0, 8.0, 6.0])
    labels = prefs.label[:6].numpy()
    trusted, flipped, threshold = rime.discriminate(losses, None, labels, prefs, args)
    assert threshold == pytest.approx(-math.log(0.5) + 0.5 * 0.5 + 3.0 * 0.2)  # 1.543 at beta_0 = 3
    assert list(trusted) == [0, 1] and list(flipped) == [4]  # 7.0 is an 'equal' label: no flip; 6.0 < 6.908
    prefs.loss_var = 5.0  # beta var = 15: capped at 3
    assert rime.discriminate(losses, None, labels, prefs, args)[2] == pytest.approx(-math.log(0.5) + 0.25 + 3.0)
    p1 = np.array([0.1, 0.5, 0.9, 0.2, 0.3, 0.4])  # --threshold-variance prob: beta times the std of P(segment 1)
    prob = dataclasses.replace(args, threshold_variance="prob")
    assert rime.discriminate(losses, p1, labels, prefs, prob)[2] == pytest.approx(0.943147 + 3.0 * np.std(p1, ddof=1))


def test_rime_beta_falls_linearly_over_k_epochs_to_its_floor():
    args, prefs = args_of(rime), rime_prefs([0])
    prefs.loss_max, prefs.loss_var = 1.0, 0.1
    betas = []
    for epochs in (0, 30, 60, 90, 600):
        prefs.epochs = epochs
        threshold = rime.discriminate(np.zeros(1), None, np.zeros(1), prefs, args)[2]
        betas.append((threshold - 0.5) / 0.1)  # -ln 1 + 0.5 * 1 + beta * 0.1
    assert betas == pytest.approx([3.0, 2.0, 1.0, 1.0, 1.0])


def test_rime_loss_statistics_are_its_fixed_mode_running_mean_std():
    prefs = rime_prefs([0])
    prefs.track(np.array([1.0, 2.0, 3.0]))  # from max 0, mean 0, var 1, count 0
    assert (prefs.loss_max, prefs.loss_mean, prefs.loss_var, prefs.loss_count) == pytest.approx((0.3, 0.2, 2 / 3, 3))
    prefs.track(np.array([4.0]))  # delta 3.8: var (2/3 * 3 + 0 + 3.8^2 * 3 / 4) / 4; mean and max a tenth of the way
    assert (prefs.loss_max, prefs.loss_mean, prefs.loss_var) == pytest.approx((0.67, 0.58, (2 + 3.8**2 * 0.75) / 4))
    prefs.track(np.array([]))  # an epoch without a trusted pair changes nothing
    assert (prefs.loss_max, prefs.loss_count) == pytest.approx((0.67, 4))


def test_rime_pair_losses_are_the_cross_entropy_of_the_ensembles_mean_preference():
    args = args_of(rime, activation="relu")  # relu: returns of either sign and size, not only near 0
    model = rime.RewardEnsemble(OBS + ACT, args, CPU)
    prefs = rime_prefs([0, 1, rime.EQUAL, 1, 0])
    losses, p1 = rime.pair_losses(model, prefs)
    with torch.no_grad():
        r = torch.stack([torch.stack([m(s).sum((1, 2)) for s in (prefs.seg1, prefs.seg2)], -1) for m in model.members])
        mean = torch.softmax(r.double(), -1).mean(0)  # (n, 2): the members' mean P(segment j preferred)
    target = torch.tensor([[1, 0], [0, 1], [0.5, 0.5], [0, 1], [1, 0]], dtype=torch.float64)
    assert np.allclose(losses, -(target * mean.log()).sum(-1).numpy(), rtol=1e-5)
    assert np.allclose(p1, mean[:, 0].numpy(), rtol=1e-5)


def recorded_epochs(monkeypatch, accuracy: float) -> list:
    """Replaces the epoch with a recorder of what it was given: (rows, labels at the rows, learning rate)."""
    seen = []

    def epoch(model, prefs, rng, rows=None):
        seen.append((rows.tolist(), prefs.label[rows].tolist(), model.opt.param_groups[0]["lr"]))
        return accuracy

    monkeypatch.setattr(rime, "train_reward_epoch", epoch)
    return seen


def test_rime_trains_each_epoch_on_the_trusted_and_the_flipped_pairs_with_flipped_labels(monkeypatch):
    args, prefs = args_of(rime), rime_prefs([0, 1, 0, 1, 0], wrong=np.array([True, False, True, False, True]))
    model = rime.RewardEnsemble(OBS + ACT, args, CPU)
    losses = np.array([0.1, 0.2, 8.0, 9.0, 3.0])
    monkeypatch.setattr(rime, "pair_losses", lambda model, prefs: (losses, np.full(5, 0.5)))
    seen = recorded_epochs(monkeypatch, accuracy=0.5)
    acc, epochs, counts = rime.train_reward(model, prefs, dataclasses.replace(args, reward_update=2), None)
    # epoch 1: the threshold from max 0 is -ln(1e-8) + min(3 * 1, 3) = 21.4, every pair trusted; 8 and 9 > 6.91 flip
    assert seen[0][:2] == ([0, 1, 2, 3, 4, 2, 3], [0, 1, 1, 0, 0, 1, 0])
    # epoch 2: max 0.9 and var 14.3 (the five losses'): -ln 0.9 + 0.5 * 0.9 + beta var capped at 3; 8, 9 not trusted
    threshold = -math.log(0.9) + 0.5 * 0.9 + 3.0
    assert counts == dict(trusted=3, flipped=2, trust_threshold=pytest.approx(threshold), wrong=3, wrong_trusted=2,
                          wrong_flipped=1)  # fmt: skip  # trusted 0, 1, 4 and flipped 2, 3 of the wrong 0, 2, 4
    assert seen[1][:2] == ([0, 1, 4, 2, 3], [0, 1, 0, 1, 0])
    assert prefs.label[:5].tolist() == [0, 1, 0, 1, 0]  # the flips last one epoch
    assert prefs.loss_max == pytest.approx(0.9 + 0.1 * (3.0 - 0.9))  # epoch 2's trusted maximum: 3
    assert (acc, epochs, prefs.epochs) == (0.5, 2, 2)
    for trust, flipping, rows, labels in (
        (False, True, [0, 1, 2, 3, 4], [0, 1, 1, 0, 0]),
        (True, False, [0, 1, 4], [0, 1, 0]),
    ):
        seen.clear()
        rime.train_reward(
            model, prefs, dataclasses.replace(args, trust=trust, flipping=flipping, reward_update=1), None
        )
        assert seen[0][:2] == (rows, labels)


def test_rimes_witness_answers_as_the_teacher_and_marks_the_labels_the_exact_teacher_gives_otherwise():
    rng = np.random.default_rng(3)
    r1, r2 = rng.normal(size=(400, 10)), rng.normal(size=(400, 10))
    r2[:80] = r1[:80] + 1e-3  # "equal" under the threshold below: never wrong, whatever the mistake draw says
    teacher = rime.Teacher(gamma=0.9, eps_mistake=0.3, eps_skip=0.2, eps_equal=0.1)
    teacher.set_thresholds(1.0, True, True)
    witness, run_rng, bare_rng = rime.Witness(teacher), np.random.default_rng(7), np.random.default_rng(7)
    kept, labels = witness.label(r1, r2, run_rng)
    assert all(np.array_equal(a, b) for a, b in zip((kept, labels), teacher.label(r1, r2, bare_rng)))
    assert run_rng.random() == bare_rng.random()  # the run's draws are the teacher's alone
    g = 0.9 ** np.arange(9, -1, -1)
    g1, g2 = r1[kept] @ g, r2[kept] @ g
    equal = np.abs(r1[kept].sum(1) - r2[kept].sum(1)) < 0.1
    assert equal.sum() > 20 and 0 < len(kept) < 400  # some skipped
    assert np.array_equal(witness.wrong, ~equal & (labels != (g1 < g2)))
    assert 0.2 < witness.wrong[~equal].mean() < 0.4  # the teacher's eps 0.3


def test_rime_counts_its_wrong_labels_only_while_every_label_was_witnessed():
    prefs = rime_prefs([0, 1, 0], wrong=np.array([True, False, True]))
    state = prefs.state_dict()
    assert rime.discriminated_mistakes(np.array([0, 1]), np.array([2]), prefs) == dict(
        wrong=2, wrong_trusted=1, wrong_flipped=1
    )
    resumed = rime.RimePreferences(3, 8, OBS + ACT, CPU)
    resumed.load_state_dict(state)
    assert resumed.wrong.tolist() == [True, False, True] and resumed.witnessed
    prefs = rime.RimePreferences(4, 8, OBS + ACT, CPU)
    sa = np.zeros((2, 8, OBS + ACT), np.float32)
    prefs.add(sa, sa, np.array([0, 1]), np.array([True, False]))
    prefs.add(sa, sa, np.array([0, 1]))  # a person's or a store's labels: their mistakes are not known
    resumed = rime.RimePreferences(4, 8, OBS + ACT, CPU)
    resumed.load_state_dict(prefs.state_dict())  # not witnessed stays so across a resume (the default is witnessed)
    for buffer in (prefs, resumed):
        assert all(math.isnan(v) for v in rime.discriminated_mistakes(np.arange(4), np.arange(0), buffer).values())


def test_rime_warms_the_learning_rate_up_from_0_and_stops_after_least_reward_update_epochs(monkeypatch):
    args, prefs = args_of(rime, max_feedback=100, reward_batch=10), rime_prefs([0, 1])  # warm-up 50 epochs
    model = rime.RewardEnsemble(OBS + ACT, args, CPU)
    seen = recorded_epochs(monkeypatch, accuracy=1.0)
    assert rime.train_reward(model, prefs, args, None)[1] == 17  # accuracy 1 stops it after 15 + 1 epochs, not 15
    assert [lr for *_, lr in seen] == pytest.approx([3e-4 * e / 50 for e in range(17)])  # the first epoch at lr 0
    seen.clear()
    assert rime.train_reward(model, prefs, args, None)[1] == 17  # the clock runs on over the sessions
    assert seen[0][2] == pytest.approx(3e-4 * 17 / 50)
    prefs.epochs = 60
    seen.clear()
    rime.train_reward(model, prefs, dataclasses.replace(args, least_reward_update=100, reward_warmup=50), None)
    assert len(seen) == args.reward_update and seen[0][2] == 3e-4  # warm: lr as given; no early stop before 101


def test_rime_warm_start_target_is_the_state_entropy_reward_scaled_into_the_tanh_range():
    buffer = rime.ReplayBuffer(100, 1, 1, CPU)
    points = np.array([0.0, 1.0, 3.0, 7.0, 15.0], dtype=np.float32)
    for x in points:
        buffer.add(np.array([x]), np.zeros(1, np.float32), 0.0, np.array([x]), 1.0)
    stats = rime.RunningStd(CPU, bpref_quirks=True)
    stats.mean, stats.var = torch.tensor(2.0), torch.tensor(4.0)
    obs = torch.tensor([[0.0], [7.0]])
    target = rime.warm_start_target(obs, buffer, stats, torch.tensor([1.0, 9.0]), k=1)
    nearest = np.array([1.0, 4.0])  # the nearest other point: 1 for 0, 4 for 7 (3)
    assert target.numpy() == pytest.approx((nearest - 2.0) / 2.0 / 3.5)  # extremes' |z|: 0.5 and 3.5


def test_rime_warm_start_fits_the_ensemble_to_the_target_and_keeps_the_extremes(monkeypatch):
    args = args_of(rime, batch_size=32, top_k=2)
    buffer, pool, prefs = buffers(rime, args)
    fill(pool, buffer, 5)
    stats, model = rime.RunningStd(CPU, True), rime.RewardEnsemble(OBS + ACT, args, CPU)
    rng = np.random.default_rng(0)
    sac = dict(critic_entropy_min=torch.tensor(0.5), critic_entropy_max=torch.tensor(3.0))
    stats.update(torch.tensor([1.0, 2.0, 4.0]))
    first = rime.pretrain_reward(model, prefs, buffer, stats, sac, args, rng)["reward_warm_start_loss"]
    steps = count_steps(model)
    for _ in range(20):
        last = rime.pretrain_reward(
            model, prefs, buffer, stats, dict(sac, critic_entropy_min=torch.tensor(0.7)), args, rng
        )
    assert len(steps) == 20 * 5 and last["reward_warm_start_loss"] < 0.5 * first
    assert prefs.entropy_range.tolist() == [0.5, 3.0]
    state = rng.bit_generator.state
    assert (
        rime.pretrain_reward(model, prefs, buffer, stats, sac, dataclasses.replace(args, warm_start_steps=0), rng) == {}
    )
    assert rng.bit_generator.state == state and len(steps) == 100


def test_rime_state_travels_in_a_checkpoint():
    prefs = rime_prefs([0, 1, 1])
    prefs.track(np.array([0.3, 0.9]))
    prefs.epochs, prefs.entropy_range = 12, torch.tensor([0.25, 4.0])
    other = rime_prefs([1, 0, 0], seed=1)
    other.load_state_dict(prefs.state_dict())
    for name in ("loss_max", "loss_mean", "loss_var", "loss_count", "epochs", "size"):
        assert getattr(other, name) == getattr(prefs, name), name
    assert torch.equal(other.entropy_range, prefs.entropy_range) and torch.equal(other.label[:3], prefs.label[:3])


@pytest.mark.parametrize(
    "script,flags,message",
    [
        (qpa, dict(her_ratio=1.5), "--her-ratio must be in [0, 1]"),
        (qpa, dict(segment=15), "--segment must be above 15"),
        (surf, dict(crop_range=11), "--crop-range must be in [0, 2 * --dataaug-window]"),
        (surf, dict(threshold_u=0.0), "--threshold-u must be in (0, 1]"),
        (surf, dict(replay_buffer_capacity=10), "--replay-buffer-capacity must be at least"),
        (rune, dict(beta_decay=1.0), "--beta-decay in [0, 1)"),
        (rime, dict(rime_beta_min=4.0), "RIME needs --rime-beta-init >= --rime-beta-min >= 0"),
        (rime, dict(flip_tau=1.0), "--flip-tau in (0, 1), got 3.0, 1.0, 60, 1.0"),
        (rime, dict(rime_k=0), "--rime-k >= 1"),
        (rime, dict(reward_warmup=-1), "--reward-warmup must be >= 0"),
    ],
)
def test_bad_flags_of_the_rivals_fail_in_one_line(script, flags, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        script.validate_selection(args_of(script, **flags))


def test_the_sweep_knows_the_rivals():
    proc = run_script("scripts/sweep.py", "list", "--variants", "qpa", "surf", "rune", "rime", "--seeds", "1")
    assert [line.split("\t")[1].split()[1] for line in proc.stdout.splitlines()] == [
        "pebble_qpa.py",
        "pebble_surf.py",
        "pebble_rune.py",
        "pebble_rime.py",
    ]
