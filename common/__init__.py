"""Tiny helpers shared by the PEBBLE scripts: environment, seeding, teacher, logging, run-directory I/O.

Algorithm code (SAC, pre-training, reward model, query selection, the loop) lives in the scripts.
Importing this package sets environment variables that must be set before torch and
dm_control are imported (a user's own values win):
  MUJOCO_GL=disable      no rendering (import of dm_control.suite otherwise looks for a display); a run that
                         renders (--teacher human, --show-queries, --capture-video) sets egl (use_renderer)
  CUBLAS_WORKSPACE_CONFIG  deterministic cuBLAS kernels on a GPU
  MKL_CBWR=AVX512        bitwise-reproducible multi-threaded fp32 MKL kernels on AVX-512 CPUs (same speed)
and, on glibc, tells malloc to keep freed memory for reuse: a reward-model batch allocates tensors of megabytes,
which glibc otherwise hands back to the system and page-faults in again at the next batch (docs/speed.md);
CLEANPEBBLE_MALLOC=default leaves glibc's own settings.
"""

import ctypes
import os
import platform


def _cpuinfo(key: str) -> str:
    """The first value of `key` in /proc/cpuinfo (CLEANPEBBLE_CPUINFO: another file, e.g. a test's fake CPU); ''
    where there is none."""
    try:
        with open(os.environ.get("CLEANPEBBLE_CPUINFO", "/proc/cpuinfo")) as f:
            for line in f:
                name, _, value = line.partition(":")
                if name.strip() == key:
                    return value.strip()
    except OSError:
        pass
    return ""


def _cpu_has(flag: str) -> bool:
    """Whether the CPU's flags in /proc/cpuinfo list the flag."""
    return flag in _cpuinfo("flags").split()


def cpu_kind() -> str:
    """The CPU's model and its widest vector units, e.g. 'AMD EPYC (AVX2)': what a run's fp32 arithmetic depends on
    (kernels of different CPU kinds round differently, so only runs of one kind are bit for bit comparable)."""
    units = [name for flag, name in (("avx512f", "AVX-512"), ("amx_bf16", "AMX")) if _cpu_has(flag)]
    units = units or [name for flag, name in (("avx2", "AVX2"), ("sse4_2", "SSE4.2")) if _cpu_has(flag)][:1]
    model = _cpuinfo("model name") or platform.processor() or platform.machine()
    return f"{model} ({', '.join(units)})" if units else model


def native_bf16() -> bool:
    """Whether the CPU computes bf16 matmuls natively (AMX or AVX512-BF16). Without either, torch emulates them and
    bf16 is far slower than fp32 (measured on a 2-core AVX2 EPYC: a 256-wide MLP step 41 ms against 2.1 ms,
    docs/speed.md)."""
    return _cpu_has("amx_bf16") or _cpu_has("avx512_bf16")


BF16_SLOW = (
    "this CPU has no native bf16 (no AMX, no AVX512-BF16 in its flags): torch emulates bf16 matmuls, far slower than "
    "fp32 here (docs/speed.md)"
)


os.environ.setdefault("MUJOCO_GL", "disable")


def use_renderer(renders: bool) -> None:
    """Call before the first environment of a run that renders frames (the harness does): MUJOCO_GL=egl, where it is
    'disable' (this package's default, or a parent's such as pytest's)."""
    if renders and os.environ["MUJOCO_GL"] == "disable":
        os.environ["MUJOCO_GL"] = "egl"


if _cpu_has("avx512f"):
    os.environ.setdefault("MKL_CBWR", "AVX512")
os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # needed by deterministic cuBLAS kernels


def glibc():
    """The C library through ctypes, or None where it is not glibc (macOS, musl)."""
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


# glibc's mallopt: M_TRIM_THRESHOLD (-1) 1 GiB, M_TOP_PAD (-2) 64 MiB, M_MMAP_THRESHOLD (-3) its 32 MiB maximum
if os.environ.get("CLEANPEBBLE_MALLOC") != "default" and (libc := glibc()) is not None:
    for option, value in ((-1, 1 << 30), (-2, 64 << 20), (-3, 32 << 20)):
        libc.mallopt(option, value)
