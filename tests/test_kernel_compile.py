"""Every kernel variant compiles for sm_90 with nvcc, and through NVRTC with the options the GPU
backend uses (issue 3, item 6): no GPU needed.

The ptxas resource report (registers, stack, spills per kernel) of each variant is written to
``<pytest tmp>/ptxas/<variant>.txt`` and checked against a small bound. Seen with nvcc 13.0: most
kernels have no local memory at all; a few keep 4-20 bytes (the registers that the IEEE
division / sqrt slow-path subroutine saves across its call, and in the hashed-grid loops a few
spilled values). With tensile correction and obstacles both on, the float32 pbf_delta spills
40 bytes (nvcc 13.0, sm_90): ten values kept in L1-cached local memory, not yet measured on the
GPU. The bound catches a regression to real spilling (arrays in local memory).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from pbfcli.backends.kernels import (LANE_CHOICES, NVRTC_OPTIONS, KernelVariant, all_variants,
                                     lanes_for, variant_source)
from tests import nvrtc

NVCC = shutil.which("nvcc")
NVRTC_LIBRARY = nvrtc.find_library()
#: What CuPy's RawModule appends to the loader's options on an H100 (cupy.cuda.compiler).
CUPY_ADDED_OPTIONS = ("-arch=compute_90", "-ftz=true")
MAX_SPILL_BYTES = 64
_PROPS = re.compile(r"Function properties for (\w+)\s*\n\s*(\d+) bytes stack frame, "
                    r"(\d+) bytes spill stores, (\d+) bytes spill loads")


def test_variant_sources_exclude_disabled_terms():
    variant = all_variants()[0]
    plain = variant_source(variant)
    assert variant.defines() in plain
    assert "#define PBF_VORTICITY 0" in variant.defines()
    assert "pbf_vorticity_omega" not in variant.kernel_names()


# every switch combination with one thread per particle, and lane groups (their shuffles and
# strided loops) with everything off and everything on, dense and hashed
VARIANTS = all_variants() + [
    KernelVariant(lanes=lanes, **dict.fromkeys(switches, True))
    for lanes in (4, 8, 32)
    for switches in ((), ("hashed_grid",), ("double", "tensile", "vorticity", "viscosity",
                                            "obstacles", "solver_scale", "solver_average",
                                            "chebyshev", "warm_start"))] + [
    KernelVariant(inflow=True, **dict.fromkeys(switches, True))  # emitters and sinks
    for switches in ((), ("double", "hashed_grid", "tensile", "viscosity"))]


def test_a_variant_is_compiled_once_per_device(monkeypatch):
    """load_module compiles a variant's module once for each device it is asked on (CuPy's
    memoize for each device, here a stand-in CuPy with two devices)."""
    import sys
    import types

    from pbfcli.backends import kernels

    compiled = []

    class RawModule:
        def __init__(self, code, backend, options):
            self.code, self.backend, self.options = code, backend, options

        def compile(self):
            compiled.append((current["device"], self.code))

    def memoize(for_each_device=False):
        def decorate(func):
            memo = {}

            def memoized(*args):
                key = (current["device"] if for_each_device else -1, args)
                if key not in memo:
                    memo[key] = func(*args)
                return memo[key]
            return memoized
        return decorate

    current = {"device": 0}
    monkeypatch.setitem(sys.modules, "cupy", types.SimpleNamespace(RawModule=RawModule,
                                                                   memoize=memoize))
    kernels._module_compiler.cache_clear()
    try:
        plain, double = KernelVariant(), KernelVariant(double=True)
        first = kernels.load_module(plain)
        assert kernels.load_module(plain) is first and len(compiled) == 1
        assert first.code == variant_source(plain) and first.backend == "nvrtc"
        assert first.options == NVRTC_OPTIONS
        kernels.load_module(double)
        current["device"] = 1
        assert kernels.load_module(plain) is not first
        assert [(device, code == variant_source(plain)) for device, code in compiled] == \
            [(0, True), (0, False), (1, True)]
    finally:
        kernels._module_compiler.cache_clear()  # the stand-in's memo goes with the test


def test_lanes_follow_the_measured_steps():
    resident = 132 * 2048  # an H100 SXM: 132 SMs of 2048 threads
    measured_best = {2_057: 32, 12_800: 8, 27_716: 4, 80_771: 4, 250_776: 1, 989_825: 1}
    for n, lanes in measured_best.items():  # the lane sweep, BENCHMARKS.md 2026-12-15
        assert lanes_for(n, resident) == lanes, n
    previous = 32
    for n in range(1, 400_000, 997):
        lanes = lanes_for(n, resident)
        assert lanes in LANE_CHOICES and lanes <= previous  # fewer lanes as the count grows
        previous = lanes
    assert lanes_for(1, 32) == 8 and lanes_for(100, 32) == 1  # a tiny card (tests/host_device.py)


@pytest.mark.skipif(NVCC is None, reason="nvcc not on PATH")
@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: v.tag)
def test_variant_compiles_for_sm90(variant, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ptxas", numbered=False) if not hasattr(
        test_variant_compiles_for_sm90, "folder") else test_variant_compiles_for_sm90.folder
    test_variant_compiles_for_sm90.folder = folder
    source = folder / f"{variant.tag}.cu"
    source.write_text(variant_source(variant))
    result = subprocess.run(
        [NVCC, "-std=c++17", "-arch=sm_90", "-Xptxas", "-v", "-c", str(source),
         "-o", str(folder / f"{variant.tag}.o")],
        capture_output=True, text=True, timeout=300)
    report = result.stdout + result.stderr
    (folder / f"{variant.tag}.txt").write_text(report)
    assert result.returncode == 0, report[-3000:]
    assert "warning" not in report.lower(), report[-3000:]
    props = {m.group(1): tuple(int(g) for g in m.groups()[1:]) for m in _PROPS.finditer(report)}
    exported = set(variant.kernel_names())
    assert exported <= set(props), f"missing kernels: {exported - set(props)}"
    assert not set(props) - exported, "a disabled term's kernel was compiled"
    for name, (stack, spill_st, spill_ld) in props.items():
        assert spill_st <= MAX_SPILL_BYTES and spill_ld <= MAX_SPILL_BYTES, (name, report)


@pytest.mark.skipif(NVRTC_LIBRARY is None, reason="libnvrtc not found (nvidia-cuda-nvrtc wheel)")
def test_every_variant_compiles_through_nvrtc():
    """The GPU backend compiles with NVRTC, not nvcc: NVRTC has no host headers (no math.h
    macros, no <cstdint>) and its own option set, so each variant goes through it too, with the
    loader's options and the ones CuPy adds, and must compile without a warning."""
    compiler = nvrtc.Nvrtc(NVRTC_LIBRARY)
    assert compiler.version() >= (12, 0)
    options = (*NVRTC_OPTIONS, *CUPY_ADDED_OPTIONS)
    for variant in VARIANTS:
        rc, log, ptx_bytes = compiler.compile(variant_source(variant), options,
                                              name=f"{variant.tag}.cu")
        assert rc == 0, (variant.tag, log[-3000:])
        assert not log, (variant.tag, log[-3000:])  # NVRTC logs only warnings and errors
        assert ptx_bytes > 1000, variant.tag


@pytest.mark.skipif(NVRTC_LIBRARY is None, reason="libnvrtc not found (nvidia-cuda-nvrtc wheel)")
def test_nvrtc_reports_a_broken_kernel():
    """The check above can fail: a source NVRTC rejects gives a non-zero code and a log."""
    compiler = nvrtc.Nvrtc(NVRTC_LIBRARY)
    rc, log, _ = compiler.compile('extern "C" __global__ void k(float* a) { a[0] = INFINITY; }',
                                  (*NVRTC_OPTIONS, *CUPY_ADDED_OPTIONS))
    assert rc != 0 and "INFINITY" in log
