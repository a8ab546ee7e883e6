"""Precision that fits the CPU: bf16 only where the CPU computes it natively (AMX or AVX512-BF16), tested on faked
CPU flags (CLEANPEBBLE_CPUINFO)."""

import os
import subprocess
import sys

import pytest
import torch

import common
from common.harness import precision_warning
from conftest import ROOT, SMALL_FLAGS

FLAGS = {
    "xeon_amx": "fpu sse2 avx2 avx512f avx512_bf16 amx_bf16 amx_tile",
    "avx512_bf16_only": "fpu sse2 avx2 avx512f avx512_bf16",
    "epyc_avx2": "fpu sse2 avx avx2 fma",
    "avx512_no_bf16": "fpu sse2 avx2 avx512f avx512bw",
}
NATIVE = {"xeon_amx": True, "avx512_bf16_only": True, "epyc_avx2": False, "avx512_no_bf16": False}
KIND = {"xeon_amx": "AVX-512, AMX", "avx512_bf16_only": "AVX-512", "epyc_avx2": "AVX2", "avx512_no_bf16": "AVX-512"}


@pytest.fixture(params=sorted(FLAGS))
def fake_cpu(request, tmp_path, monkeypatch):
    path = tmp_path / "cpuinfo"
    path.write_text(f"processor\t: 0\nmodel name\t: fake\nflags\t\t: {FLAGS[request.param]}\n")
    monkeypatch.setenv("CLEANPEBBLE_CPUINFO", str(path))
    return request.param


def test_native_bf16_reads_the_cpu_flags(fake_cpu):
    assert common.native_bf16() == NATIVE[fake_cpu]


def test_the_cpu_kind_names_the_model_and_its_widest_vector_units(fake_cpu, tmp_path, monkeypatch):
    assert common.cpu_kind() == f"fake ({KIND[fake_cpu]})"  # what config.json records as `cpu`
    bare = tmp_path / "bare"
    bare.write_text("processor\t: 0\nmodel name\t: Some CPU @ 2.0GHz\nflags\t\t: fpu sse2\n")
    monkeypatch.setenv("CLEANPEBBLE_CPUINFO", str(bare))
    assert common.cpu_kind() == "Some CPU @ 2.0GHz"


def test_a_bf16_run_warns_only_on_a_cpu_without_native_bf16(fake_cpu):
    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    warning = precision_warning("bf16", cpu)
    assert (warning is None) == NATIVE[fake_cpu]
    if warning:
        assert "no native bf16" in warning and "--precision fp32" in warning
    assert precision_warning("fp32", cpu) is None and precision_warning("bf16", gpu) is None


def test_the_feedback_efficiency_benchmark_defaults_to_the_cpus_precision(fake_cpu):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import feedback_efficiency

    assert feedback_efficiency.parse_args([]).precision == ("bf16" if NATIVE[fake_cpu] else "fp32")
    assert feedback_efficiency.parse_args(["--precision", "bf16"]).precision == "bf16"


@pytest.mark.slow
def test_a_real_bf16_run_prints_the_warning_before_training(tmp_path):
    fake = tmp_path / "cpuinfo"
    fake.write_text(f"flags\t\t: {FLAGS['epyc_avx2']}\n")
    argv = [sys.executable, "pebble_uniform.py", *SMALL_FLAGS, "--precision", "bf16", "--output-dir", str(tmp_path)]
    env = dict(os.environ, CLEANPEBBLE_CPUINFO=str(fake))
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()
    finally:
        proc.kill()
        proc.wait()
    assert first.startswith("warning: --precision bf16: this CPU has no native bf16"), first
