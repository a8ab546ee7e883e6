import math
import subprocess
import sys

import numpy as np
import pytest
import torch

import pebble_uniform as pu
from common import metrics, speed
from common.teacher import EQUAL, Teacher
from conftest import ROOT

CPU = torch.device("cpu")


def test_preference_loss_matches_hand_computation():
    logits = torch.tensor([[1.0, 3.0], [2.0, 0.5], [0.2, 0.2], [1.0, -1.0]])
    labels = torch.tensor([1, 0, 1, EQUAL])

    def p2(r1, r2):  # Bradley-Terry P(segment 2 preferred)
        return math.exp(r2) / (math.exp(r1) + math.exp(r2))

    expected = [
        -math.log(p2(1, 3)),
        -math.log(1 - p2(2, 0.5)),
        -math.log(p2(0.2, 0.2)),
        -0.5 * math.log(p2(1, -1)) - 0.5 * math.log(1 - p2(1, -1)),
    ]
    assert pu.preference_loss(logits, labels).item() == pytest.approx(np.mean(expected), rel=1e-6)


def test_pebble_ensemble_architecture():
    args = pu.resolve(pu.Args())
    model = pu.RewardEnsemble(30, args, CPU)
    assert len(model.members) == 3
    for m in model.members:
        linears = [x for x in m if isinstance(x, torch.nn.Linear)]
        assert [(x.in_features, x.out_features) for x in linears] == [(30, 256), (256, 256), (256, 256), (256, 1)]
        assert sum(isinstance(x, torch.nn.LeakyReLU) for x in m) == 3 and isinstance(m[-1], torch.nn.Tanh)


def test_diverse_ensemble_has_three_architectures_with_nonlinearities():
    model = pu.RewardEnsemble(30, pu.resolve(pu.Args(ensemble="diverse")), CPU)
    wn, drop, deep = model.members
    assert sum(isinstance(x, torch.nn.PReLU) for x in wn) == 3
    assert all(
        torch.nn.utils.parametrize.is_parametrized(x)
        for x in wn
        if isinstance(x, torch.nn.Linear) and x.out_features == 256
    )
    assert (
        sum(isinstance(x, torch.nn.Dropout) for x in drop) == 3
        and sum(isinstance(x, torch.nn.LeakyReLU) for x in drop) == 3
    )
    assert (
        sum(isinstance(x, torch.nn.Linear) for x in deep) == 10
        and sum(isinstance(x, torch.nn.LeakyReLU) for x in deep) == 9
    )
    # prediction is deterministic (dropout off) and is the member mean
    x = torch.randn(7, 30)
    r = model.predict(x)
    assert torch.equal(r, model.predict(x))
    with torch.no_grad():
        model.eval()
        assert torch.allclose(r, torch.stack([m(x).squeeze(-1) for m in model.members]).mean(0))


def test_diverse_literal_is_figure_17_as_written():
    """Nets 2 and 3 have no nonlinearity before their output layer's activation (linear models of (s, a)), and
    dropout stays on when the ensemble predicts, so two predictions of the same input differ."""
    plain = pu.RewardEnsemble(30, pu.resolve(pu.Args(ensemble="diverse-literal")), CPU)
    assert [type(x).__name__ for x in plain.members[2]] == ["FP32Sequential", "Tanh"]  # as the script defines it
    model = speed.fast_kernels(plain)  # what main() runs
    wn, drop, deep = model.members
    assert sum(isinstance(x, torch.nn.PReLU) for x in wn) == 3
    assert [type(x).__name__ for x in drop] == ["Linear", "Dropout"] * 3 + ["FP32Linear", "Tanh"]
    assert [type(x).__name__ for x in deep] == ["AffineStack", "Tanh"]
    assert all(isinstance(x, torch.nn.Linear) for x in deep[0]) and len(deep[0]) == 10
    assert deep[0][-1].out_features == 1
    with torch.no_grad():  # linear: the pre-activation output of a mix is the mix of the outputs
        a, b = torch.randn(5, 30), torch.randn(5, 30)
        deep.eval()
        f = deep[:-1]  # the member without its output activation
        assert torch.allclose(f(0.3 * a + 0.7 * b), 0.3 * f(a) + 0.7 * f(b), atol=1e-5)
        with torch.autocast("cpu", dtype=torch.bfloat16):  # the whole affine map runs in fp32: no bf16 in it
            r = deep(a)
        assert r.dtype == torch.float32 and torch.equal(r, deep(a))
    x = torch.randn(7, 30)
    assert not torch.equal(model.predict(x), model.predict(x))
    sa = np.random.default_rng(0).normal(size=(4, 5, 30)).astype(np.float32)
    assert not np.array_equal(model.segment_returns(sa), model.segment_returns(sa))
    corrected = pu.RewardEnsemble(30, pu.resolve(pu.Args(ensemble="diverse")), CPU)
    assert np.array_equal(corrected.segment_returns(sa), corrected.segment_returns(sa))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_affine_stack_is_its_layers_applied_one_by_one(precision):
    """The literal deep net's nine linear layers, applied as one affine map, give the outputs and the gradients of
    every layer's parameters that applying them one by one gives (fp32: to rounding; bf16: to its 8-bit mantissa)."""
    torch.manual_seed(0)
    stack = speed.AffineStack(*(torch.nn.Linear(d, 256) for d in [30] + [256] * 8))
    x = torch.randn(4, 50, 30)
    g = torch.randn(4, 50, 256)
    results = []
    for forward in (stack, lambda x: torch.nn.Sequential.forward(stack, x)):
        stack.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            y = forward(x)
        (y.float() * g).sum().backward()
        results.append([y.detach().float()] + [p.grad.clone() for p in stack.parameters()])
    rtol = 1e-4 if precision == "fp32" else 2e-2
    for got, want in zip(*results):
        scale = want.abs().max()
        assert (got - want).abs().max() <= rtol * scale, (got - want).abs().max() / scale


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_prelu_is_torchs_bit_for_bit(precision):
    """The scripts' PReLU (leaky_relu's backward on CPU) gives nn.PReLU's outputs and gradients, bit for bit, for
    the input and for the slope, zeros and both signs of the slope included, under autocast as in training."""
    torch.manual_seed(0)
    linear = torch.nn.Linear(30, 256)
    x = torch.randn(64, 50, 30)
    x[0, 0] = 0  # pre-activations exactly at the kink
    g = torch.randn(64, 50, 256)
    for slope in (0.25, -0.7):
        results = []
        for prelu in (speed.PReLU(init=slope), torch.nn.PReLU(init=slope)):
            linear.zero_grad()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                y = prelu(linear(x))
            (y.float() * g).sum().backward()
            results.append([y.detach(), prelu.weight.grad, linear.weight.grad.clone(), linear.bias.grad.clone()])
        assert all(torch.equal(got, want) for got, want in zip(*results)), slope


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_dropout_keeps_each_element_with_probability_1_minus_p(dtype):
    """The scripts' Dropout on CPU: each output is 0 or x / (1 - p); the kept fraction is 1 - p within five
    standard errors in each of the four 16-bit lanes of a 64-bit draw (a draw whose top bit is never set fails
    the fourth); the gradient is the same mask; seeded, it repeats; evaluation mode and p = 0 are the identity."""
    drop = speed.Dropout(0.2)
    x = (torch.rand(1001, 999) + 0.5).to(dtype).requires_grad_()  # 999,999 elements: not a multiple of 4
    torch.manual_seed(1)
    y = drop(x)
    kept = y.detach() != 0
    assert torch.equal(y.detach()[kept], (x.detach() * 1.25)[kept])
    lanes = kept.flatten()[: 4 * (x.numel() // 4)].view(-1, 4).double().mean(0)
    assert ((lanes - 0.8).abs() < 5 * math.sqrt(0.8 * 0.2 / (x.numel() / 4))).all(), lanes
    y.backward(torch.ones_like(y))
    assert torch.equal(x.grad, kept.to(dtype) * 1.25)
    torch.manual_seed(1)
    assert torch.equal(drop(x).detach(), y.detach()) and not torch.equal(drop(x).detach(), y.detach())
    assert torch.equal(drop.eval()(x), x) and torch.equal(speed.Dropout(0.0)(x), x)


def test_segment_returns_sum_member_rewards_over_the_segment():
    model = pu.RewardEnsemble(4, pu.resolve(pu.Args()), CPU)
    sa = np.random.default_rng(0).normal(size=(5, 6, 4)).astype(np.float32)
    got = model.segment_returns(sa)
    with torch.no_grad():
        want = torch.stack([m(torch.from_numpy(sa)).squeeze(-1).sum(-1) for m in model.members]).numpy()
    assert got.shape == (3, 5)
    np.testing.assert_allclose(got, want, rtol=1e-5)


def synthetic_pairs(n, rng, w, segment=10):
    sa1 = rng.normal(size=(n, segment, len(w))).astype(np.float32)
    sa2 = rng.normal(size=(n, segment, len(w))).astype(np.float32)
    return sa1, sa2, sa1 @ w, sa2 @ w


@pytest.mark.parametrize("ensemble", ["pebble", pytest.param("diverse", marks=pytest.mark.slow)])
def test_reward_model_learns_a_synthetic_preference_task(ensemble):
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    w = rng.normal(size=8) * 0.1  # true reward linear in (s, a)
    args = pu.resolve(pu.Args(reward_update=50, ensemble=ensemble, max_feedback=200, segment=10))
    model = pu.RewardEnsemble(8, args, CPU)
    prefs = pu.PreferenceBuffer(200, 10, 8, CPU)
    sa1, sa2, r1, r2 = synthetic_pairs(200, rng, w)
    kept, labels = Teacher().label(r1, r2, rng)
    prefs.add(sa1[kept], sa2[kept], labels)
    train_acc, epochs = pu.train_reward(model, prefs, args, rng)
    assert 1 <= epochs <= 50 and (train_acc > 0.97 or epochs == 50)
    t1, t2, q1, q2 = synthetic_pairs(1000, rng, w)
    pred = model.segment_returns(t2).mean(0) > model.segment_returns(t1).mean(0)
    accuracy = (pred == (q2.sum(1) > q1.sum(1))).mean()
    assert accuracy > 0.8, accuracy  # held-out pairs; chance is 0.5


def test_train_epoch_takes_ceil_n_over_128_adam_steps_and_stops_early():
    args = pu.resolve(pu.Args(reward_update=3, max_feedback=300, segment=5))
    model = pu.RewardEnsemble(4, args, CPU)
    prefs = pu.PreferenceBuffer(300, 5, 4, CPU)
    rng = np.random.default_rng(0)
    prefs.add(rng.normal(size=(300, 5, 4)), rng.normal(size=(300, 5, 4)), rng.integers(0, 2, 300))
    pu.train_reward_epoch(model, prefs, rng)
    steps = {model.opt.state[p]["step"].item() for p in model.parameters()}
    assert steps == {3.0}  # ceil(300 / 128) minibatches, one Adam step each
    acc, epochs = pu.train_reward(model, prefs, args, rng)  # random labels: never 97%, runs all epochs
    assert epochs == 3 and acc < 0.97
    empty = pu.PreferenceBuffer(10, 5, 4, CPU)
    acc, epochs = pu.train_reward(model, empty, args, rng)
    assert epochs == 0 and math.isnan(acc)


def test_pearson_and_average_ranks_match_scipy():
    from scipy import stats

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=200), rng.normal(size=200)
    ties = np.round(rng.normal(size=200), 1)  # many ties
    assert metrics.pearson(a, b) == pytest.approx(stats.pearsonr(a, b)[0], abs=1e-12)
    np.testing.assert_allclose(metrics.average_ranks(ties), stats.rankdata(ties) - 1)
    rho = metrics.pearson(metrics.average_ranks(ties), metrics.average_ranks(b))
    assert rho == pytest.approx(stats.spearmanr(ties, b)[0], abs=1e-12)
    assert math.isnan(metrics.pearson(np.ones(5), np.arange(5.0)))


def test_reward_correlation_is_over_the_pools_complete_episodes():
    class Monotone:  # r_hat = tanh(2 x_0): monotone in the true reward x_0, not linear
        device = CPU

        def predict(self, x):
            return torch.tanh(2 * x[:, 0])

    pool = pu.QueryPool(100, 4, 2, 1)
    rng = np.random.default_rng(1)
    for e in range(3):
        for t in range(4):
            obs = rng.normal(size=2).astype(np.float32)
            pool.add(obs, np.array([0.5], np.float32), float(obs[0]), t == 3)
    pool.add(np.array([9.0, 9.0], np.float32), np.array([0.5], np.float32), -9.0, False)  # in progress: left out
    pearson, spearman = pu.reward_correlation(Monotone(), pool)
    true = pool.rewards[pool.episodes()].reshape(-1).astype(np.float64)
    assert len(true) == 12 and spearman == pytest.approx(1.0)
    assert pearson == pytest.approx(np.corrcoef(np.tanh(2 * true), true)[0, 1], abs=1e-6) and pearson < 0.999


@pytest.mark.slow
def test_reward_epoch_benchmark_times_every_variant_side_by_side():
    command = [sys.executable, str(ROOT / "benchmarks" / "reward_epoch.py"), "--reps", "1", "--labels", "20"]
    command += ["--epochs", "1", "--ensembles", "diverse-literal"]
    out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300, check=True).stdout
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| diverse-literal")]
    assert [r[1] for r in rows] == ["now", "layer by layer", "torch dropout", "torch PReLU", "glibc malloc"]
    assert rows[0][3] == "1.00x |" and all(float(r[2].split()[0]) > 0 for r in rows)
