"""The CPU-floor kernels of common/speed.py compute what they replace bit for bit: the k-NN's squared distances and
row selection (pre-training's state-entropy reward) and the lean fused Adam step (every SAC update)."""

import copy

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common import speed


@pytest.mark.parametrize("rows, n, d", [(256, 10_000, 78), (64, 3000, 24), (26, 7, 5), (3, 40, 17)])
def test_the_root_of_squared_cdist_is_torch_cdist_bit_for_bit(rows, n, d):
    g = torch.Generator().manual_seed(rows + n)
    ref = torch.randn(n, d, generator=g)
    x = torch.cat([ref[:1], torch.randn(rows - 1, d, generator=g)])  # a row of x in ref: distance 0 (the clamp)
    assert torch.equal(speed.squared_cdist(x, ref).sqrt(), torch.cdist(x, ref))


@settings(max_examples=60, deadline=None)
@given(
    rows=st.integers(1, 6),
    n=st.integers(1, 700),
    k=st.integers(1, 8),
    block=st.sampled_from([2, 4, 16, 64]),
    levels=st.sampled_from([3, 50, 0]),  # few distinct values (ties everywhere), some, or continuous
    seed=st.integers(0, 2**31 - 1),
)
def test_smallest_is_topk_bit_for_bit_ties_included(rows, n, k, block, levels, seed):
    rng = np.random.default_rng(seed)
    d = rng.integers(0, levels, (rows, n)) if levels else rng.standard_normal((rows, n))
    d = torch.from_numpy(d.astype(np.float32))
    k = min(k, n)
    assert torch.equal(speed.smallest(d, k, block), d.topk(k, dim=1, largest=False).values)


def test_smallest_finds_the_k_smallest_when_they_share_one_block():
    d = torch.arange(1000.0).flip(0).repeat(2, 1)  # descending: the six smallest are the last six columns
    d[1, 128:134] = -torch.arange(6.0)  # row 1: all six in one block, the block's neighbours larger
    assert torch.equal(speed.smallest(d, 6, 64)[0], torch.arange(6.0))
    assert torch.equal(speed.smallest(d, 6, 64)[1], -torch.arange(6.0).flip(0))


def nets(seed: int):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(7, 32), torch.nn.ReLU(), torch.nn.Linear(32, 3))


def test_lean_adam_steps_as_torch_fused_adam_bit_for_bit_and_keeps_its_state_dict():
    ours, theirs = nets(0), nets(0)
    opt = speed.adam(ours.parameters(), 3e-4)
    ref = torch.optim.Adam(theirs.parameters(), lr=3e-4, fused=True)
    g = torch.Generator().manual_seed(1)
    for _ in range(25):
        x = torch.randn(16, 7, generator=g)
        for net, o in ((ours, opt), (theirs, ref)):
            o.zero_grad(set_to_none=True)
            net(x).pow(2).mean().backward()
            o.step()
    assert all(torch.equal(a, b) for a, b in zip(ours.parameters(), theirs.parameters()))
    mine, torchs = opt.state_dict(), ref.state_dict()
    assert mine["param_groups"] == torchs["param_groups"]
    for i, state in torchs["state"].items():
        assert all(torch.equal(state[key], mine["state"][i][key]) for key in ("step", "exp_avg", "exp_avg_sq"))
    assert all(p.grad is not None for p in ours.parameters())
    opt.zero_grad()
    assert all(p.grad is None for p in ours.parameters())


def test_lean_adam_after_a_resume_steps_as_an_uninterrupted_one():
    """A checkpoint's state_dict (a copy, as torch.load gives) loaded into a new optimiser: the lean path reads the
    loaded state, not a stale one."""
    a, b = nets(2), nets(2)
    opt_a = speed.adam(a.parameters(), 1e-3)
    x = torch.randn(8, 7)
    steps = lambda net, o, n: [(o.zero_grad(), net(x).sum().backward(), o.step()) for _ in range(n)]  # noqa: E731
    steps(a, opt_a, 5)
    b.load_state_dict(a.state_dict())
    opt_b = speed.adam(b.parameters(), 1e-3)
    opt_b.load_state_dict(copy.deepcopy(opt_a.state_dict()))
    steps(a, opt_a, 3)
    steps(b, opt_b, 3)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


@pytest.mark.parametrize("rows", [64, 6])  # cdist's matrix-product path, and its direct one (pref_ppo's 6 envs)
@pytest.mark.parametrize("chunk", [32768, 700, 20])  # one pass; chunks whose k+1 best are carried over; tiny chunks
def test_knn_distance_is_cdist_then_topk_bit_for_bit_and_a_column_view_as_before(chunk, rows):
    """The k-NN of pre-training (every script's copy is the baseline's): the values of torch.cdist + topk, and the
    same layout, a column of the k+1 selected (a contiguous copy rounds RunningStd's mean differently: a whole
    run's logs moved when it was one)."""
    import pebble_uniform as pu

    g = torch.Generator().manual_seed(0)
    ref = torch.randn(2000, 24, generator=g)
    x = ref[torch.randint(0, 2000, (rows,), generator=g)]
    best = None
    for s in range(0, len(ref), chunk):  # the scripts' k-NN before 2026-12-22
        d = torch.cdist(x, ref[s : s + chunk])
        best = (d if best is None else torch.cat([best, d], dim=1)).topk(6, dim=1, largest=False).values
    before = best[:, 5]
    got = pu.knn_distance(x, ref, 5, chunk)
    assert torch.equal(got, before) and got.stride() == before.stride() == (6,)
