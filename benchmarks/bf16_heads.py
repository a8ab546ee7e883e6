"""What keeping the output layers in fp32 costs under --precision bf16: one SAC update at the paper
configuration with the heads in fp32 (the scripts) against the same update with the whole networks in bf16
(before the fix), interleaved in one run so machine noise hits both alike.

    python benchmarks/bf16_heads.py --reps 15
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import pebble_uniform as pu  # noqa: E402


def output_layers(agent) -> list:
    """(module, its fp32 class) of every layer the scripts mark with common.speed.fp32 (the actor's and critics')."""
    nets = (agent.actor, agent.critic, agent.critic_target)
    return [(m, type(m)) for net in nets for m in net.modules() if getattr(type(m), "runs_in_fp32", False)]


def set_heads(layers: list, fp32_heads: bool) -> None:
    """The marked output layers in fp32 (the scripts), or under autocast like every other layer (before the fix:
    the output rounded to bf16)."""
    for module, fp32_class in layers:
        module.__class__ = fp32_class if fp32_heads else fp32_class.__base__


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=15)
    p.add_argument("--obs-dim", type=int, default=78)  # quadruped_walk
    p.add_argument("--act-dim", type=int, default=12)
    opts = p.parse_args()
    torch.manual_seed(0)
    args = pu.resolve(pu.Args(env="quadruped_walk", precision="bf16"))
    agent = pu.SAC(opts.obs_dim, opts.act_dim, args, torch.device("cpu"))
    n = args.batch_size
    layers = output_layers(agent)
    batch = (
        torch.randn(n, opts.obs_dim),
        torch.rand(n, opts.act_dim) * 2 - 1,
        torch.rand(n, 1),
        torch.randn(n, opts.obs_dim),
        torch.ones(n, 1),
    )
    heads = {"fp32 heads": True, "bf16 throughout": False}
    times = {k: [] for k in heads}
    for rep in range(opts.reps + 2):  # two warm-up rounds
        for name, fp32_heads in heads.items():
            set_heads(layers, fp32_heads)
            t = time.perf_counter()
            agent.update(*batch, update_target=True)
            if rep >= 2:
                times[name].append(time.perf_counter() - t)
    set_heads(layers, True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, hidden {args.hidden_dim}x{args.hidden_depth}, "
        f"batch {n}, bf16 autocast, medians of {opts.reps}"
    )
    for k, v in med.items():
        print(f"  SAC update, {k}: {v * 1e3:.1f} ms")
    print(f"  fp32 heads / bf16 throughout: {med['fp32 heads'] / med['bf16 throughout']:.3f}x")


if __name__ == "__main__":
    main()
