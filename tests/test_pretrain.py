import numpy as np
import pytest
import torch

import pebble_uniform as pu


def brute_force_kth(x, ref, k):
    d = np.sqrt(((x[:, None, :] - ref[None, :, :]) ** 2).sum(-1))
    return np.sort(d, axis=1)[:, k]


@pytest.mark.parametrize("chunk", [32768, 7])
def test_knn_distance_matches_brute_force(chunk):
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(300, 6)).astype(np.float32)
    x = ref[rng.integers(0, 300, size=50)]  # sampled from the buffer, as in pre-training: self at distance 0
    got = pu.knn_distance(torch.from_numpy(x), torch.from_numpy(ref), k=5, chunk=chunk).numpy()
    np.testing.assert_allclose(got, brute_force_kth(x, ref, 5), rtol=1e-4, atol=1e-4)


def bpref_running_std(batches):
    """BPref's TorchRunningMeanStd update, written out in numpy (spec 3.1)."""
    mean, var, count = 0.0, 1.0, 1e-4
    for x in batches:
        b = len(x)
        b_mean, b_var = x.mean(), x.var(ddof=1)
        delta, n = b_mean - mean, count + b
        mean = mean + delta + b / n
        var = (var * count + b_var * b + delta**2 * count * b / n) / n
        count = n
    return np.sqrt(var)


def test_running_std_reproduces_bpref_bug():
    rng = np.random.default_rng(1)
    batches = [rng.normal(loc=i, size=64) for i in range(5)]  # drifting mean
    stats = pu.RunningStd(torch.device("cpu"), bpref_quirks=True)
    for x in batches:
        stats.update(torch.tensor(x, dtype=torch.float64))
    assert stats.std.item() == pytest.approx(bpref_running_std(batches), rel=1e-9)


def test_running_std_without_quirks_is_the_std_of_everything_seen():
    rng = np.random.default_rng(2)
    batches = [rng.normal(loc=i, size=64) for i in range(5)]
    stats = pu.RunningStd(torch.device("cpu"), bpref_quirks=False)
    for x in batches:
        stats.update(torch.tensor(x, dtype=torch.float64))
    everything = np.concatenate(batches)
    assert stats.mean.item() == pytest.approx(everything.mean(), rel=1e-5)
    assert stats.std.item() == pytest.approx(everything.std(), rel=1e-5)
    # the BPref bug ignores the drift: a clearly smaller std
    assert bpref_running_std(batches) < 0.8 * everything.std()


def test_pretrain_update_uses_intrinsic_reward_over_all_stored_states():
    args = pu.resolve(pu.Args(hidden_dim=16, batch_size=32, top_k=3))
    agent = pu.SAC(4, 2, args, torch.device("cpu"))
    buf = pu.ReplayBuffer(100, 4, 2, torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(60):
        buf.add(
            rng.normal(size=4).astype(np.float32),
            rng.uniform(-1, 1, 2).astype(np.float32),
            0.5,
            rng.normal(size=4).astype(np.float32),
            1.0,
        )
    stats = pu.RunningStd(torch.device("cpu"), bpref_quirks=True)
    out = pu.pretrain_update(agent, buf, stats, args, np.random.default_rng(3), update_target=True)
    obs = buf.obs[:60][torch.from_numpy(np.random.default_rng(3).integers(0, 60, size=32))].numpy()
    dist = brute_force_kth(obs, buf.obs[:60].numpy(), 3)
    assert out["critic_entropy"].item() == pytest.approx(dist.mean(), rel=1e-4)
    assert out["critic_norm_entropy"].item() == pytest.approx(dist.mean() / stats.std.item(), rel=1e-4)
    assert out["batch_reward"].item() == pytest.approx(0.5)
