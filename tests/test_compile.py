"""--compile: the compiled SAC update, acting path and reward ensemble give eager's numbers within float rounding,
and a whole run of the small flag set compiles and finishes. (On CUDA, --cudagraphs: tests/test_cuda.py.)"""

import sys

import pytest
import torch
import tyro

from conftest import ROOT, SMALL_FLAGS, read_csv

sys.path.insert(0, str(ROOT))
import pebble_uniform as pu  # noqa: E402
from common import speed  # noqa: E402

OBS, ACT, BATCH = 24, 6, 64  # walker_walk's sizes and the small flag set's batch: one inductor cache for all tests
CLOSE = dict(rtol=1e-4, atol=1e-5)  # float rounding of a reordered sum, not a different computation


def twins(*flags):
    """An eager and a compiled copy of (args, SAC, RewardEnsemble), with equal weights."""
    made = []
    for extra in ([], ["--compile"]):
        args = pu.resolve(tyro.cli(pu.Args, args=["--hidden-dim", "64", *flags, *extra]))
        torch.manual_seed(0)
        cpu = torch.device("cpu")
        agent, model = pu.SAC(OBS, ACT, args, cpu), pu.RewardEnsemble(OBS + ACT, args, cpu)
        speed.apply(args, agent, model)  # as main() does
        made.append((args, agent, model))
    return made


def batch(i: int):
    g = torch.Generator().manual_seed(i)
    obs, next_obs = torch.randn(BATCH, OBS, generator=g), torch.randn(BATCH, OBS, generator=g)
    act = torch.rand(BATCH, ACT, generator=g) * 2 - 1
    return obs, act, torch.randn(BATCH, 1, generator=g), next_obs, torch.ones(BATCH, 1)


@pytest.fixture(autouse=True)
def dynamo_counters():
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    yield torch._dynamo.utils.counters


def test_compiled_sac_update_and_policy_equal_eager(dynamo_counters):
    (_, eager, _), (_, comp, _) = twins()
    for i in range(6):  # the target update on and off, as the loop alternates it
        torch.manual_seed(100 + i)
        want = eager.update(*batch(i), update_target=i % 2 == 0)
        torch.manual_seed(100 + i)
        got = comp.update(*batch(i), update_target=i % 2 == 0)
        torch.testing.assert_close(got, want, **CLOSE)
    for part in ("actor", "critic", "critic_target"):
        torch.testing.assert_close(getattr(comp, part).state_dict(), getattr(eager, part).state_dict(), **CLOSE)
    torch.testing.assert_close(comp.log_alpha, eager.log_alpha, **CLOSE)
    obs = batch(99)[0][:1].numpy()
    for deterministic in (True, False):
        torch.manual_seed(7)
        want = eager.act(obs, deterministic)
        torch.manual_seed(7)
        torch.testing.assert_close(comp.act(obs, deterministic), want, **CLOSE)
    assert dynamo_counters["stats"]["unique_graphs"] >= 3, "--compile compiled nothing"
    assert not dynamo_counters["graph_break"], f"graph breaks: {dict(dynamo_counters['graph_break'])}"


def test_compiled_reward_ensemble_equals_eager_on_any_batch_shape(dynamo_counters):
    (_, _, eager), (_, _, comp) = twins("--ensemble", "diverse")  # weight norm, PReLU, dropout, a deep net
    for shape in [(1,), (37,), (5, 50)]:  # a step, a relabelling chunk, segments
        x = torch.randn(*shape, OBS + ACT)
        torch.testing.assert_close(comp.predict(x), eager.predict(x), **CLOSE)
    eager.train(), comp.train()
    torch.manual_seed(3)  # dropout draws the same mask: random draws stay eager's
    want = eager.member_rewards(x)
    torch.manual_seed(3)
    torch.testing.assert_close(comp.member_rewards(x), want, **CLOSE)
    assert dynamo_counters["stats"]["unique_graphs"] >= 1, "--compile compiled nothing"


def test_a_compiled_run_of_the_small_flag_set_finishes_like_an_eager_one(tmp_path, small_runs, dynamo_counters):
    pu.main(tyro.cli(pu.Args, args=["--seed", "7", *SMALL_FLAGS, "--compile", "--output-dir", str(tmp_path)]))
    run = tmp_path / "walker_walk" / "pebble_uniform" / "feedback30" / "seed7"
    assert {p.name for p in run.iterdir()} == {p.name for p in small_runs[0].iterdir()}
    for table in ("train", "eval", "sessions"):
        eager, comp = read_csv(small_runs[0] / f"{table}.csv"), read_csv(run / f"{table}.csv")
        assert [list(r) for r in comp] == [list(r) for r in eager]  # the same rows and columns
    assert dynamo_counters["stats"]["unique_graphs"] >= 3
    assert max(dynamo_counters["recompiles"].values(), default=0) < 8, "recompiled at every step"
