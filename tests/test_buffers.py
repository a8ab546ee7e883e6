import numpy as np
import pytest
import torch

import pebble_uniform as pu

CPU = torch.device("cpu")


def filled_buffer(capacity, n, rng):
    buf = pu.ReplayBuffer(capacity, 3, 2, CPU)
    for i in range(n):
        buf.add(
            rng.normal(size=3).astype(np.float32),
            rng.uniform(-1, 1, 2).astype(np.float32),
            float(i),
            rng.normal(size=3).astype(np.float32),
            1.0,
        )
    return buf


@pytest.mark.parametrize("capacity,n", [(50, 20), (10, 25)])
def test_relabel_overwrites_every_stored_reward_also_after_wrapping(capacity, n):
    rng = np.random.default_rng(0)
    buf = filled_buffer(capacity, n, rng)
    assert buf.size == min(capacity, n) and buf.idx == n % capacity
    model = pu.RewardEnsemble(5, pu.resolve(pu.Args()), CPU)
    buf.relabel(model, chunk=3)
    expected = model.predict(torch.cat([buf.obs[: buf.size], buf.act[: buf.size]], -1))
    assert torch.allclose(buf.reward[: buf.size, 0], expected, atol=1e-6)


def test_replay_sample_is_uniform_over_stored_transitions():
    buf = filled_buffer(10, 25, np.random.default_rng(0))
    _, _, r, _, nd = buf.sample(20000, np.random.default_rng(1))
    counts = np.bincount(r[:, 0].numpy().astype(int) - 15, minlength=10)
    assert set(r[:, 0].int().tolist()) == set(range(15, 25))  # the 10 newest transitions
    assert counts.min() > 1700 and counts.max() < 2300
    assert torch.all(nd == 1)


def make_pool(episodes, horizon=20, max_episodes=100, partial=7):
    pool = pu.QueryPool(max_episodes, horizon, 2, 1)
    for e in range(episodes):
        for t in range(horizon):
            pool.add(np.array([e, t], np.float32), np.array([0.5], np.float32), float(e * 1000 + t), t == horizon - 1)
    for t in range(min(partial, horizon - 1)):  # an episode in progress: never queried
        pool.add(np.array([-1, t], np.float32), np.array([0.5], np.float32), -1.0, False)
    return pool


def test_query_pool_keeps_the_last_complete_episodes_in_order():
    pool = make_pool(105, horizon=3)
    eps = pool.episodes()
    assert len(eps) == 100
    assert pool.inputs[eps, 0, 0].tolist() == list(range(5, 105))


@pytest.mark.parametrize("quirks", [True, False])
def test_uniform_sampling_returns_exactly_n_contiguous_segments_of_complete_episodes(quirks):
    pool, segment, n = make_pool(4), 5, 3000
    args = pu.resolve(pu.Args(segment=segment, bpref_quirks=quirks))
    q = pu.sample_uniform(pool, n, args, np.random.default_rng(0))
    assert q.sa1.shape == q.sa2.shape == (n, segment, 3) and q.r1.shape == q.r2.shape == (n, segment)
    for sa, r in ((q.sa1, q.r1), (q.sa2, q.r2)):
        ep, t = sa[:, :, 0], sa[:, :, 1]
        assert np.all(ep == ep[:, :1]) and set(np.unique(ep)) == {0, 1, 2, 3}
        assert np.all(np.diff(t, axis=1) == 1)
        np.testing.assert_array_equal(r, ep * 1000 + t)
        last = t.max()
        assert last == (18 if quirks else 19)  # BPref never includes an episode's final step


def test_uniform_sampling_pair_counts_for_many_sizes():
    pool = make_pool(3)
    args = pu.resolve(pu.Args(segment=4))
    for n in (1, 2, 17, 128):
        q = pu.sample_uniform(pool, n, args, np.random.default_rng(n))
        assert len(q.sa1) == len(q.sa2) == len(q.r1) == len(q.r2) == n


def test_preference_buffer_appends():
    prefs = pu.PreferenceBuffer(10, 2, 3, CPU)
    prefs.add(np.ones((4, 2, 3)), np.zeros((4, 2, 3)), np.array([0, 1, -1, 1]))
    prefs.add(np.ones((2, 2, 3)), np.zeros((2, 2, 3)), np.array([1, 1]))
    assert prefs.size == 6 and prefs.label[:6].tolist() == [0, 1, -1, 1, 1, 1]


def checkpoint_bytes(tmp_path, name, state) -> int:
    from common import checkpoint

    (tmp_path / name).mkdir()
    return checkpoint.save(tmp_path / name, state)


def test_a_checkpoint_grows_with_the_steps_taken_not_the_capacity(tmp_path):
    """On the CPU buffer[:n].cpu() is a view and torch.save would write the whole capacity."""
    rng = np.random.default_rng(0)
    small, large = (filled_buffer(capacity, 40, rng) for capacity in (50, 500_000))
    prefs = pu.PreferenceBuffer(1000, 50, 5, CPU)
    prefs.add(np.ones((3, 50, 5), np.float32), np.zeros((3, 50, 5), np.float32), np.array([0, 1, 0]))
    pools = [make_pool(1, horizon=100), make_pool(100, horizon=100)]
    sizes = [
        checkpoint_bytes(
            tmp_path, f"{i}", dict(buffer=b.state_dict(), prefs=prefs.state_dict(), pool=pools[0].state_dict())
        )
        for i, b in enumerate((small, large))
    ]
    assert sizes[1] == sizes[0] < 40_000  # 40 transitions, 3 pairs and two pool slots: kilobytes, whatever the capacity
    full_pool = checkpoint_bytes(tmp_path, "full", dict(pool=pools[1].state_dict()))
    assert full_pool > 30 * checkpoint_bytes(tmp_path, "one", dict(pool=pools[0].state_dict()))
    restored = pu.QueryPool(100, 100, 2, 1)
    restored.load_state_dict(pools[0].state_dict())
    assert np.array_equal(restored.inputs, pools[0].inputs) and restored.complete == pools[0].complete == 1
    other = pu.ReplayBuffer(500_000, 3, 2, CPU)
    other.load_state_dict(large.state_dict())
    assert torch.equal(other.obs[:40], large.obs[:40]) and torch.equal(other.next_obs[:40], large.next_obs[:40])
