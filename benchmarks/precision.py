"""fp32 against bf16 on this CPU, side by side in one run: a 1024-cube matmul and one forward and backward of a
256-wide, 2-hidden-layer MLP at batch 256 (the --preset small SAC's size), interleaved, medians.

    python benchmarks/precision.py --reps 20

Prints the CPU's model and whether it has native bf16 (AMX or AVX512-BF16: common.native_bf16), then each timing
and the bf16 / fp32 ratio. Where bf16 is not native, torch emulates it and bf16 is far slower (docs/speed.md).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import common  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402


def cpu_model() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        return next(line.split(":", 1)[1].strip() for line in lines if line.startswith("model name"))
    except (OSError, StopIteration):
        return "unknown CPU"


def timed(fn, autocast: bool) -> float:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        t = time.perf_counter()
        fn()
        return time.perf_counter() - t


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    opts = p.parse_args()
    torch.set_num_threads(opts.threads)
    torch.manual_seed(0)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    mlp = nn.Sequential(nn.Linear(24, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 12))
    x = torch.randn(256, 24)

    def step():
        mlp.zero_grad()
        mlp(x).float().square().mean().backward()

    work = {"matmul 1024^3": lambda: a @ b, "MLP 256x2 batch 256, forward + backward": step}
    times = {(name, prec): [] for name in work for prec in ("fp32", "bf16")}
    for rep in range(opts.reps + 2):  # two warm-up rounds
        for name, fn in work.items():
            for prec in ("fp32", "bf16"):
                t = timed(fn, prec == "bf16")
                if rep >= 2:
                    times[name, prec].append(t)
    print(f"{cpu_model()}: native bf16 {common.native_bf16()}; torch {torch.__version__}, {opts.threads} threads")
    for name in work:
        f32, b16 = (statistics.median(times[name, prec]) for prec in ("fp32", "bf16"))
        extra = f", {2 * 1024**3 / f32 / 1e9:.1f} / {2 * 1024**3 / b16 / 1e9:.1f} GFLOP/s" if "matmul" in name else ""
        print(f"  {name}: fp32 {f32 * 1e3:.2f} ms, bf16 {b16 * 1e3:.2f} ms, bf16 / fp32 {b16 / f32:.1f}x{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
