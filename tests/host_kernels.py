"""The CUDA stage kernels compiled as plain C++ for the CPU, to check their arithmetic without a GPU.

The per-particle kernels (kernels/*.cu except the grid build, whose scan needs block-wide
barriers) are plain C++ once the CUDA keywords are defined away. A small prelude supplies what
CUDA's headers would (vector types, the rounding intrinsics, a sequential atomicAdd, threadIdx)
and, for lane groups (PBF_LANES > 1), the warp shuffle: each lane of a group is a std::thread,
and a shuffle is a store, a std::barrier and a load. g++ builds a shared library of one
KernelVariant with a generated launcher per kernel; the cell table and the sorted order, which
the GPU builds with grid.cu, are built here in NumPy the way grid.cu defines them (stable by
cell key, then id).

This checks the kernels' formulas (the wall terms, collision response, every optional term)
against the NumPy backend in CI. It does not replace the GPU tests: no races, no memory
layout of a real device, no fused multiply-add.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from pbfcli.backends import abi
from pbfcli.backends.kernels import HEADER, KernelVariant, read_source, stage_source

GXX = shutil.which("g++")
HOST_SOURCES = ("predict.cu", "lambda.cu", "delta.cu", "velocity.cu", "commit.cu",
                "vorticity.cu", "viscosity.cu", "density.cu")

PRELUDE = r"""
#include <algorithm>
#include <barrier>
#include <cmath>
#include <cstring>
#include <thread>
#include <vector>
#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(x)
using std::fabs; using std::floor; using std::max; using std::min; using std::sqrt;
struct alignas(16) float4 { float x, y, z, w; };
struct alignas(16) double4 { double x, y, z, w; };
struct int3 { int x, y, z; };
inline int3 make_int3(int x, int y, int z) { int3 r = {x, y, z}; return r; }
inline double __dsub_rn(double a, double b) { return a - b; }
inline double __dadd_rn(double a, double b) { return a + b; }
inline double __dmul_rn(double a, double b) { return a * b; }
inline int atomicAdd(int* address, int value) { const int old = *address; *address += value; return old; }
struct HostDim { unsigned int x, y, z; };
static thread_local HostDim threadIdx = {0, 0, 0};
static HostDim blockIdx = {0, 0, 0}, blockDim = {1, 1, 1};  // thread_index() = threadIdx.x

// One lane group at a time: its lanes are threads that meet at host_barrier in every shuffle.
static std::barrier<>* host_barrier = nullptr;
static unsigned char host_slots[32][8];
template <class T>
inline T __shfl_xor_sync(unsigned int, T value, int lane_mask, int) {
    const unsigned int slot = threadIdx.x & 31u;
    std::memcpy(host_slots[slot], &value, sizeof(T));
    host_barrier->arrive_and_wait();
    T other;
    std::memcpy(&other, host_slots[slot ^ (unsigned int)lane_mask], sizeof(T));
    host_barrier->arrive_and_wait();
    return other;
}

// Run f as threads 0 .. threads-1. Lane groups (lanes > 1): the lanes of each group run
// together, one std::thread each; the groups run one after another.
template <class F>
void host_launch(int threads, int lanes, F f) {
    if (lanes == 1) {
        for (int t = 0; t < threads; ++t) { threadIdx.x = (unsigned int)t; f(); }
        return;
    }
    std::barrier<> group_start(lanes);
    std::barrier<> shuffle(lanes);
    host_barrier = &shuffle;
    std::vector<std::thread> pool;
    for (int lane = 0; lane < lanes; ++lane) {
        pool.emplace_back([&, lane] {
            for (int base = 0; base < threads; base += lanes) {
                group_start.arrive_and_wait();
                threadIdx.x = (unsigned int)(base + lane);
                f();
            }
        });
    }
    for (auto& t : pool) t.join();
}
"""

_BUILT: dict[KernelVariant, ctypes.CDLL] = {}


def threads_per_particle(variant: KernelVariant, kernel: str) -> int:
    """A lane group per particle for the neighbour loops, one thread for every other kernel
    (as the GPU backend launches them)."""
    return variant.threads_per_item(kernel)


def host_source(variant: KernelVariant) -> str:
    """Defines, prelude, common.cuh, the stage files, and ``host_<kernel>(threads, args...)``
    for every kernel the variant exports."""
    parts = [variant.defines(), PRELUDE, abi.cuda_header(), read_source(HEADER)]
    parts += [stage_source(name) for name in HOST_SOURCES]
    for kernel in abi.kernels_of(variant):
        if kernel.name.startswith(("pbf_scan", "pbf_scatter", "pbf_rank", "pbf_gather")):
            continue  # grid.cu's, not built here
        name = kernel.name
        params = ", ".join(a.c_decl() for a in kernel.args)
        names = [a.name for a in kernel.args]
        lanes = threads_per_particle(variant, name)
        parts.append(f'extern "C" void host_{name}(int threads, {params}) {{\n'
                     f'    host_launch(threads, {lanes}, [&] {{ {name}({", ".join(names)}); }});\n}}')
    return "\n".join(parts)


def compile_library(source: str, name: str, flags: tuple[str, ...] = ()) -> Path:
    """``source`` built by g++ into a shared library named by ``name`` and the source's hash
    (built once: every later call, in any test process, finds it)."""
    tag = hashlib.sha1(" ".join((source, *flags)).encode()).hexdigest()[:12]
    folder = Path(tempfile.gettempdir()) / "pbf_host_kernels"
    folder.mkdir(exist_ok=True)
    lib = folder / f"{name}-{tag}.so"
    if not lib.exists():
        src = folder / f"{name}-{tag}.{os.getpid()}.cpp"
        src.write_text(source)
        partial = folder / f"{name}-{tag}.{os.getpid()}.so"
        # no contraction into fused multiply-adds: the NumPy reference rounds every operation
        result = subprocess.run([GXX, "-std=c++20", "-pthread", "-O2", "-fPIC", "-shared",
                                 "-ffp-contract=off", *flags, str(src), "-o", str(partial)],
                                capture_output=True, text=True, timeout=300)
        if result.returncode != 0:
            raise RuntimeError(result.stderr[-4000:])
        os.replace(partial, lib)  # another test process never loads a half-written library
    return lib


def build(variant: KernelVariant) -> ctypes.CDLL:
    """The variant's kernels as a host shared library (built once per variant and source)."""
    if variant not in _BUILT:
        lib = compile_library(host_source(variant), variant.tag,
                              ("-Wall", "-Wno-unknown-pragmas", "-Wno-unused-function",
                               "-Wno-unused-variable"))
        _BUILT[variant] = ctypes.CDLL(str(lib))
    return _BUILT[variant]


def _arg(value):
    if isinstance(value, np.ndarray):
        return ctypes.c_void_p(value.ctypes.data)
    if value is None:
        return ctypes.c_void_p(0)
    return ctypes.c_int(int(value))


class HostKernels:
    """Launch a kernel of the variant on the host, as the GPU backend launches it: ``n`` is the
    particle count; a neighbour-loop kernel gets n * lanes threads, the others n."""

    def __init__(self, variant: KernelVariant):
        self.variant = variant
        self.lib = build(variant)

    def launch(self, name: str, n: int, *args) -> None:
        kernel = getattr(self.lib, f"host_{name}")
        kernel.restype = None
        threads = n * threads_per_particle(self.variant, name)
        kernel(ctypes.c_int(threads), *[_arg(a) for a in args])


def cell_keys(positions: np.ndarray, dims, n_buckets: int, hashed: bool,
              inv_cell: float) -> np.ndarray:
    """grid.cu's cell key of each position: floor(p / cell) in double, clamped, then linear
    (x fastest) or hashed into the power-of-two table."""
    cell = np.floor(positions[:, :3].astype(np.float64) * inv_cell)
    cell = np.clip(cell, 0, np.asarray(dims) - 1).astype(np.int64)
    if not hashed:
        return ((cell[:, 2] * dims[1] + cell[:, 1]) * dims[0] + cell[:, 0]).astype(np.int32)
    c = cell.astype(np.uint32)
    h = (c[:, 0] * np.uint32(73856093)) ^ (c[:, 1] * np.uint32(19349663)) ^ \
        (c[:, 2] * np.uint32(83492791))
    return (h & np.uint32(n_buckets - 1)).astype(np.int32)


def sorted_grid(keys: np.ndarray, ids: np.ndarray, n_buckets: int):
    """(order, start): the stable sort by (cell key, id) and the cell ranges (grid.cu)."""
    order = np.lexsort((ids, keys))
    start = np.zeros(n_buckets + 1, dtype=np.int32)
    np.cumsum(np.bincount(keys, minlength=n_buckets), out=start[1:])
    return order, start


def as4(a: np.ndarray, dtype) -> np.ndarray:
    """[N, 3] -> the kernels' [N, 4] (xyz, padding)."""
    out = np.zeros((len(a), 4), dtype=dtype)
    out[:, :3] = a
    return out


class HostSimulation:
    """CupyBackend's step (the same kernels, in the same order, on the same sorted grid) run on
    the host kernels: a whole GPU run, on the CPU."""

    def __init__(self, params, positions: np.ndarray, velocities: np.ndarray):
        from pbfcli.backends.cupy_backend import grid_layout

        self.params, self.n = params, len(positions)
        self.dims, self.n_buckets, self.hashed, inv_cell = grid_layout(params, self.n)
        self.kernels = HostKernels(KernelVariant.for_params(params, hashed_grid=self.hashed))
        self.consts = abi.pack_consts(params, grid_layout(params, self.n))
        self.obstacles = abi.pack_obstacles(params)
        self.x, self.v = as4(positions, params.dtype), as4(velocities, params.dtype)
        self.ids = np.arange(self.n)

    def step(self) -> None:
        prm, n, launch, c, obs = self.params, self.n, self.kernels.launch, self.consts, \
            self.obstacles
        p = np.zeros_like(self.x)
        key = np.zeros(n, dtype=np.int32)
        count = np.zeros(self.n_buckets, dtype=np.int32)
        launch("pbf_predict", n, n, c, self.x, self.v, p, key, count)
        order, start = sorted_grid(key, self.ids, self.n_buckets)  # grid.cu
        self.x, self.v, self.ids = self.x[order], self.v[order], self.ids[order]
        p0 = p[order]
        p = p0.copy()
        lam, rho = np.zeros(n, dtype=prm.dtype), np.zeros(n, dtype=prm.dtype)
        for _ in range(prm.iterations):
            launch("pbf_lambda", n, n, c, obs, p0, p, start, lam, rho)
            p_out = np.zeros_like(p)
            launch("pbf_delta", n, n, c, obs, p0, p, start, lam, p_out, None)
            p = p_out
        if not prm.iterations:
            p_out = np.zeros_like(p)
            launch("pbf_collide", n, n, c, obs, p, p_out)
            p = p_out
        launch("pbf_update_velocity", n, n, c, obs, self.x, p, self.v)
        if prm.vorticity_epsilon is not None:
            omega = np.zeros_like(p)
            launch("pbf_vorticity_omega", n, n, c, p0, p, start, self.v, omega)
            launch("pbf_vorticity_apply", n, n, c, p0, p, start, omega, self.v)
        if prm.xsph is not None:
            v_out = np.zeros_like(self.v)
            launch("pbf_viscosity", n, n, c, p0, p, start, self.v, v_out)
            self.v = v_out
        launch("pbf_commit", n, n, self.x, p)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, v) [N, 3] in the particles' original order."""
        x, v = np.empty((self.n, 3), self.params.dtype), np.empty((self.n, 3), self.params.dtype)
        x[self.ids], v[self.ids] = self.x[:, :3], self.v[:, :3]
        return x, v
