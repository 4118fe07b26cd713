"""The CUDA kernel loader: reads ``kernels/*.cu``, prepends the variant's ``#define``s, compiles.

One :class:`KernelVariant` names what a scene enables (precision, tensile, vorticity, viscosity,
obstacles, hashed grid) and how it is launched (block size, lanes per particle).
:func:`variant_source` assembles its translation unit (the variant's switches, the declarations
generated from :mod:`pbfcli.backends.abi`, ``common.cuh`` once, then every stage's ``.cu``);
:func:`load_module` compiles it through NVRTC (``cupy.RawModule``), one module per variant and
device (``cupy.memoize``). A stage whose term is off is preprocessed away, so a scene without
vorticity has no vorticity code at all.
Across processes CuPy keeps the compiled module in its disk cache (``CUPY_CACHE_DIR``, by default
``~/.cupy/kernel_cache``), keyed by the source text, the options and the compiler: a later run of
the same variant loads it instead of compiling, so the source holds nothing that varies between
processes (no paths, times or set order).

Nothing here imports CuPy at import time: the CI machine (no GPU) uses :func:`variant_source`
to compile every variant with nvcc (tests/test_kernel_compile.py).
"""

from __future__ import annotations

import functools
import itertools
import re
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from . import abi

#: Stage sources, in the order they are concatenated; each exports ``pbf_<stage>...`` kernels.
STAGE_SOURCES = ("predict.cu", "grid.cu", "lambda.cu", "delta.cu", "velocity.cu", "commit.cu",
                 "vorticity.cu", "viscosity.cu", "density.cu", "frame.cu", "motion.cu",
                 "inflow.cu")
HEADER = "common.cuh"
DEFAULT_BLOCK = 128
#: NVRTC options of every module (CuPy adds the device's ``-arch`` and ``-ftz=true``); CI compiles
#: each variant with these through NVRTC as well as with nvcc (tests/test_kernel_compile.py).
NVRTC_OPTIONS = ("--std=c++17", "-default-device")
LANE_CHOICES = (1, 2, 4, 8, 16, 32)
_INCLUDE = re.compile(r'^\s*#\s*include\s+"common\.cuh"\s*$', re.MULTILINE)


@dataclass(frozen=True)
class KernelVariant:
    """The compile-time switches of one module (each becomes a ``PBF_*`` #define)."""

    double: bool = False
    tensile: bool = False
    vorticity: bool = False
    viscosity: bool = False
    obstacles: bool = False
    hashed_grid: bool = False
    solver_scale: bool = False  # Δp scaled by omega (over-relaxation, pbfcli.solver)
    solver_average: bool = False  # ... and divided by the constraint count n_i
    chebyshev: bool = False  # Chebyshev semi-iteration: pbf_solver_check and its sums exist
    warm_start: bool = False  # lambda summed per step and carried to the next (pbf_gather_lambda)
    motion: bool = False  # moving obstacles: motion records, surface velocity, pbf_move_boundaries
    mesh: bool = False  # mesh obstacles: trilinear signed distance fields
    inflow: bool = False  # emitters or sinks: the compaction's kernels exist (inflow.cu)
    block: int = DEFAULT_BLOCK
    lanes: int = 1  # threads per particle in the neighbour loops (common.cuh, lane groups)

    @classmethod
    def for_params(cls, params, hashed_grid: bool, block: int = DEFAULT_BLOCK,
                   lanes: int = 1) -> "KernelVariant":
        """The variant a scene needs (its SimParams), chosen once when the backend is built."""
        return cls(double=params.precision == "float64",
                   tensile=params.tensile is not None,
                   vorticity=params.vorticity_epsilon is not None,
                   viscosity=params.xsph is not None,
                   obstacles=bool(params.obstacles),
                   hashed_grid=hashed_grid,
                   solver_scale=params.solver is not None and params.solver.scaled,
                   solver_average=params.solver is not None and params.solver.average,
                   chebyshev=params.solver is not None and params.solver.chebyshev,
                   warm_start=params.solver is not None and params.solver.warm_start,
                   motion=params.moving, mesh=params.has_mesh, inflow=params.varying_count,
                   block=block, lanes=lanes)

    def __post_init__(self):
        if self.lanes not in LANE_CHOICES:
            raise ValueError(f"lanes = {self.lanes}: one of {', '.join(map(str, LANE_CHOICES))}")
        if self.block % 32:
            raise ValueError(f"block = {self.block}: a multiple of 32 (whole warps)")

    def defines(self) -> str:
        lines = [f"#define PBF_{f.name.upper()} {int(getattr(self, f.name))}"
                 for f in fields(self) if f.name not in ("block", "lanes")]
        lines.append(f"#define PBF_BLOCK {int(self.block)}")
        lines.append(f"#define PBF_LANES {int(self.lanes)}")
        return "\n".join(lines) + "\n"

    def kernel_names(self) -> tuple[str, ...]:
        """The kernels this variant exports (abi.KERNELS whose term is on)."""
        return tuple(k.name for k in abi.kernels_of(self))

    def bind(self, null=None, common: dict | None = None) -> dict[str, abi.BoundKernel]:
        """name -> :class:`abi.BoundKernel` (argument checks and launch shape) of every
        kernel of the variant; ``null`` is what a device takes for a null pointer, ``common``
        the arguments every launch of a backend shares."""
        real = np.float64 if self.double else np.float32
        return {k.name: abi.BoundKernel(k, real, self.block, self.lanes, null, common)
                for k in abi.kernels_of(self)}

    @property
    def tag(self) -> str:
        on = [f.name for f in fields(self) if f.name not in ("double", "block", "lanes")
              and getattr(self, f.name)]
        return "-".join(["f64" if self.double else "f32", *on, f"b{self.block}", f"l{self.lanes}"])


#: The switches of the physics' terms and the grid, of which :func:`all_variants` builds every
#: combination; the others (KernelVariant's remaining booleans) extend a stage or add kernels.
TERM_SWITCHES = ("double", "tensile", "vorticity", "viscosity", "obstacles", "hashed_grid")


def all_variants(block: int = DEFAULT_BLOCK, lanes: int = 1) -> list[KernelVariant]:
    """A covering set of the switches, not every combination (what the compile check in CI
    builds): every combination of :data:`TERM_SWITCHES`; then, in float32 with every other term
    on, each remaining switch on its own, and every switch at once. The remaining switches are
    not compiled in float64 here."""
    others = [f.name for f in fields(KernelVariant)
              if f.type in (bool, "bool") and f.name not in TERM_SWITCHES]
    terms = [dict(zip(TERM_SWITCHES, bits))
             for bits in itertools.product((False, True), repeat=len(TERM_SWITCHES))]
    every_term = {**dict.fromkeys(TERM_SWITCHES, True), "double": False}
    extended = [{**every_term, name: True} for name in others]
    everything = {**every_term, **dict.fromkeys(others, True)}
    return [KernelVariant(**switches, block=block, lanes=lanes)
            for switches in (*terms, *extended, everything)]


#: (largest particle count as a fraction of the card's resident threads, lanes), from the lane
#: sweep on an H100 (BENCHMARKS.md, 2026-12-15: best 32 lanes at 2k, 8 at 12.8k, 4 at 27.7k and
#: 80.8k, 1 from 250k up); 2 and 16 lanes were never the fastest.
LANE_STEPS = ((1 / 64, 32), (1 / 16, 8), (1 / 2, 4))


def lanes_for(n_particles: int, resident_threads: int) -> int:
    """Threads per particle for the neighbour loops, from the particle count relative to the
    GPU's ``resident_threads`` (SMs x threads per SM).

    One thread per particle is the cheapest per candidate, so large counts keep it; below that
    the card would sit mostly idle while each thread walks its ~216 candidates in a dependent
    chain, and splitting the walk over lanes turns latency into parallelism. Filling the card
    exactly is not the optimum: the shuffle reduction and the short per-lane walks cost more
    than the idle threads save, so the steps are measured ones (LANE_STEPS)."""
    for fraction, lanes in LANE_STEPS:
        if n_particles <= fraction * resident_threads:
            return lanes
    return 1


def read_source(name: str) -> str:
    """The text of one file of ``pbfcli.kernels`` (the repo's kernels/).

    A checkout's own ``kernels/`` comes first (on ``PYTHONPATH``, as on the GPU test machine,
    even where another checkout is installed in editable mode: its ``pbfcli.kernels`` would be
    the other tree's sources); installed, the sources are package data of ``pbfcli.kernels``.
    """
    checkout = Path(__file__).resolve().parents[2] / "kernels"
    folder = checkout if (checkout / HEADER).is_file() else resources.files("pbfcli.kernels")
    return folder.joinpath(name).read_text(encoding="utf-8")


def stage_source(name: str) -> str:
    """One stage's ``.cu`` text with its ``#include "common.cuh"`` taken out (the header is
    placed once, ahead of every stage)."""
    return _INCLUDE.sub("// (common.cuh included above)", read_source(name))


def variant_source(variant: KernelVariant) -> str:
    """The whole translation unit of a variant: its switches, the ABI's declarations,
    common.cuh once, every stage."""
    parts = [f"// pbf kernels, variant {variant.tag} (generated by pbfcli/backends/kernels.py)\n",
             variant.defines(), abi.cuda_header(), read_source(HEADER)]
    for name in STAGE_SOURCES:
        parts.append(f"\n// ---- {name}\n")
        parts.append(stage_source(name))
    return "".join(parts)


@functools.cache
def _module_compiler():
    """``variant -> compiled cupy.RawModule``, memoized by CuPy once per variant and device
    (``cupy.memoize(for_each_device=True)``, as CuPy's own ``_pba_3d`` does); made on first use,
    so that importing this module imports no CuPy."""
    import cupy

    @cupy.memoize(for_each_device=True)
    def compile_module(variant: KernelVariant):
        module = cupy.RawModule(code=variant_source(variant), backend="nvrtc",
                                options=NVRTC_OPTIONS)
        module.compile()
        return module

    return compile_module


def load_module(variant: KernelVariant):
    """The compiled ``cupy.RawModule`` of a variant on the current device (compiled once per
    variant and device)."""
    return _module_compiler()(variant)


def load_kernels(variant: KernelVariant) -> dict[str, object]:
    """name -> ``cupy.RawKernel`` for every kernel of the variant, loaded now (before capture)."""
    module = load_module(variant)
    return {name: module.get_function(name) for name in variant.kernel_names()}
