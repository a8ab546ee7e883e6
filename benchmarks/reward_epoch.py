"""What each speed-up of reward training buys: one epoch of the scripts' train_reward_epoch over --labels
stored pairs, one thread, bf16, side by side with each speed-up taken out in turn.

    python benchmarks/reward_epoch.py --reps 3

Variants (each timed in a fresh process, interleaved over the repetitions so that machine drift hits all alike):
  now             the scripts as they are
  layer by layer  the literal deep net's ten linear layers one by one, in fp32 (AffineStack's layers, not its map)
  torch dropout   nn.Dropout's own CPU mask (bernoulli_, one generator draw per element) instead of the scripts'
  torch PReLU     nn.PReLU's own backward instead of the scripts' (leaky_relu's backward with the slope)
  glibc malloc    CLEANPEBBLE_MALLOC=default: glibc hands freed megabyte tensors back to the system
"""

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = {
    "pebble": ["now", "glibc malloc"],
    "diverse": ["now", "torch dropout", "torch PReLU", "glibc malloc"],
    "diverse-literal": ["now", "layer by layer", "torch dropout", "torch PReLU", "glibc malloc"],
}


def child(ensemble: str, variant: str, labels: int, dim: int, epochs: int) -> float:
    """Seconds per epoch (the mean of `epochs` after one warm-up epoch) in this process."""
    sys.path.insert(0, str(ROOT))
    import numpy as np
    import torch

    import pebble_uniform as pu
    from common import speed

    torch.set_num_threads(1)
    undo = {"torch dropout": speed.Dropout, "torch PReLU": speed.PReLU}
    if variant in undo:  # the speed-up's module runs its torch base class's forward
        undo[variant].forward = undo[variant].__base__.forward
    if variant == "layer by layer":  # the stack of linear layers stays the plain (fp32) layers
        speed.is_linear_stack = lambda module: False
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    args = pu.resolve(pu.Args(ensemble=ensemble, precision="bf16"))
    model = speed.fast_kernels(pu.RewardEnsemble(dim, args, torch.device("cpu")))
    prefs = pu.PreferenceBuffer(labels, args.segment, dim, torch.device("cpu"))
    shape = (labels, args.segment, dim)
    prefs.add(
        rng.normal(size=shape).astype(np.float32), rng.normal(size=shape).astype(np.float32), rng.integers(0, 2, labels)
    )
    pu.train_reward_epoch(model, prefs, rng)
    t = time.perf_counter()
    for _ in range(epochs):
        pu.train_reward_epoch(model, prefs, rng)
    return (time.perf_counter() - t) / epochs


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--labels", type=int, default=1000, help="stored pairs (the grid's largest budget)")
    p.add_argument("--dim", type=int, default=30, help="(s, a) width: walker_walk 30, quadruped_walk 90")
    p.add_argument("--epochs", type=int, default=2, help="timed epochs per process, after one warm-up")
    p.add_argument("--ensembles", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--child", nargs=2, metavar=("ENSEMBLE", "VARIANT"), help=argparse.SUPPRESS)
    opts = p.parse_args()
    if opts.child:
        print(child(*opts.child, opts.labels, opts.dim, opts.epochs))
        return 0
    times = {(e, v): [] for e in opts.ensembles for v in VARIANTS[e]}
    for _ in range(opts.reps):
        for ensemble, variant in times:
            env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
            if variant == "glibc malloc":
                env["CLEANPEBBLE_MALLOC"] = "default"
            command = [sys.executable, __file__, "--child", ensemble, variant]
            command += ["--labels", str(opts.labels), "--dim", str(opts.dim), "--epochs", str(opts.epochs)]
            out = subprocess.run(command, env=env, capture_output=True, text=True, check=True).stdout
            times[ensemble, variant].append(float(out.split()[-1]))
    print(f"one epoch over {opts.labels} labels, (s, a) width {opts.dim}, bf16, one thread, medians of {opts.reps}\n")
    print("| ensemble | variant | epoch | variant / now |\n|---|---|---|---|")
    for (ensemble, variant), seconds in times.items():
        ms, ratio = (
            statistics.median(seconds) * 1e3,
            statistics.median(seconds) / statistics.median(times[ensemble, "now"]),
        )
        print(f"| {ensemble} | {variant} | {ms:.0f} ms | {ratio:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
