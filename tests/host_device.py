"""The GPU backend's device on the CPU: the kernels' own translation unit built with g++.

:class:`HostDevice` implements :class:`pbfcli.backends.device.Device` with NumPy arrays. It
compiles the very source the loader hands NVRTC (:func:`pbfcli.backends.kernels.variant_source`)
as C++, after a prelude that supplies what CUDA would (vector types, the rounding intrinsics, a
threadIdx, integer atomics, and for lane groups the warp shuffle: each lane of a group is a
std::thread and a shuffle a store, a barrier and a load). Every kernel the variant exports gets a
C wrapper taking CUDA's own argument array (``void** kernelParams``) and running every thread of
the grid, split over the cores; its arguments come from the same :class:`~pbfcli.backends.abi.BoundKernel`
as on the GPU. The two block-cooperative scans of grid.cu, whose threads exchange values through
shuffles and barriers, are done in NumPy exactly as their comments define them. The stream runs
a launch at once, or records it while capturing; a graph replays the recorded launches with the
arrays of capture time, as a CUDA graph does with their pointers.

So the GPU backend (its buffers and their rotation, the sorting passes, graphs, the in-place dt
update, the frame-density grid) and the kernels' arithmetic run in CI against the NumPy backend.
What it cannot show: races, a device's memory, fused multiply-adds, NVRTC itself.

``python -m tests.host_device ARGS`` is ``pbf ARGS`` with the gpu backend on this device.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pbfcli.backends import abi, use_kernel_device
from pbfcli.backends.device import Device
from pbfcli.backends.kernels import variant_source

GXX = shutil.which("g++")

PRELUDE = r"""
#include <algorithm>
#include <barrier>
#include <cmath>
#include <cstddef>
#include <cstring>
#include <thread>
#include <type_traits>
#include <utility>
#include <vector>
#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(x)
#define __shared__ static
#define __syncthreads() ((void)0)
using std::fabs; using std::floor; using std::isfinite; using std::max; using std::min; using std::sqrt;
struct alignas(16) float4 { float x, y, z, w; };
struct alignas(16) double4 { double x, y, z, w; };
struct int3 { int x, y, z; };
inline int3 make_int3(int x, int y, int z) { int3 r = {x, y, z}; return r; }
inline double __dsub_rn(double a, double b) { return a - b; }
inline double __dadd_rn(double a, double b) { return a + b; }
inline double __dmul_rn(double a, double b) { return a * b; }
inline int atomicAdd(int* address, int value) { return __atomic_fetch_add(address, value, __ATOMIC_RELAXED); }
inline int atomicSub(int* address, int value) { return __atomic_fetch_sub(address, value, __ATOMIC_RELAXED); }
inline int __shfl_up_sync(unsigned, int value, int) { return value; }  // the scans run in NumPy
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

// Run f as threads 0 .. threads-1. One thread per particle: the range split over the cores
// (each kernel thread writes only its own outputs, and the atomics are real ones, so the result
// is the same whatever the split, as on the GPU). Lane groups (lanes > 1): the lanes of each
// group run together, one std::thread each; the groups run one after another.
// host_workers: the threads a grid is split over (0: the cores, at most 4). Built with -fopenmp,
// the same split is one OpenMP parallel-for over its pool of threads.
static unsigned int host_workers = 0;
extern "C" void pbf_host_set_workers(unsigned int n) { host_workers = n; }
template <class F>
void host_launch(int threads, int lanes, F f) {
    if (lanes == 1) {
        const unsigned int cores = std::max(1u, std::thread::hardware_concurrency());
        const unsigned int most = host_workers ? host_workers : std::min(4u, cores);
        const int workers = threads < 4096 ? 1 : (int)most;
#ifdef _OPENMP
        #pragma omp parallel for schedule(static) num_threads(workers)
        for (int t = 0; t < threads; ++t) { threadIdx.x = (unsigned int)t; f(); }
#else
        const int chunk = (threads + workers - 1) / workers;
        auto run = [&](int begin, int end) {
            for (int t = begin; t < end; ++t) { threadIdx.x = (unsigned int)t; f(); }
        };
        std::vector<std::thread> pool;
        for (int w = 1; w < workers; ++w)
            pool.emplace_back(run, w * chunk, std::min(threads, (w + 1) * chunk));
        run(0, std::min(threads, chunk));
        for (auto& t : pool) t.join();
#endif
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

# A kernel called with CUDA's argument array: one pointer to each argument, typed by the
# kernel's own parameter list.
LAUNCHER = r"""
template <typename... A, std::size_t... I>
static void pbf_call(void (*kernel)(A...), void** args, std::index_sequence<I...>) {
    kernel(*static_cast<typename std::remove_reference<A>::type*>(args[I])...);
}
template <typename... A>
static void pbf_run_grid(void (*kernel)(A...), int threads, int lanes, void** args) {
    host_launch(threads, lanes, [&] { pbf_call(kernel, args, std::index_sequence_for<A...>{}); });
}
"""

SCANS = ("pbf_scan_tiles", "pbf_scan_totals")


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


@functools.cache
def _loaded_library(source: str, name: str, flags: tuple[str, ...]) -> ctypes.CDLL:
    """``source`` built with ``flags`` (:func:`compile_library`) and loaded, once per source
    and flags in a process."""
    return ctypes.CDLL(str(compile_library(source, name, ("-w", *flags))))


#: g++ flags of each build of the kernels (a :class:`HostDevice` option; "openmp" is what
#: scripts/host_kernels_bench.py times against Numba)
HOST_BUILDS = {"default": (), "openmp": ("-O3", "-march=native", "-fopenmp")}


def host_library(variant, flags: tuple[str, ...] = ()
                 ) -> tuple[ctypes.CDLL, tuple[abi.Kernel, ...]]:
    """The variant's translation unit built for the host (with g++ ``flags`` added), with
    ``pbf_host_<kernel>(threads, args)`` for every kernel it exports but the two scans (built
    once per source and flags)."""
    kernels = tuple(k for k in abi.kernels_of(variant) if k.name not in SCANS)
    wrappers = [f'extern "C" void pbf_host_{k.name}(int threads, void** args) '
                f'{{ pbf_run_grid({k.name}, threads, {"PBF_LANES" if k.shape.lanes else 1}, args); }}'
                for k in kernels]
    source = "\n".join([PRELUDE, LAUNCHER, variant_source(variant), *wrappers])
    return _loaded_library(source, variant.tag, tuple(flags)), kernels


def _holder(value):
    """A C object holding one kernel argument (its address goes into kernelParams)."""
    if isinstance(value, np.ndarray):
        return ctypes.c_void_p(value.__array_interface__["data"][0])
    if isinstance(value, np.int32):
        return ctypes.c_int32(int(value))
    if value is None:
        return ctypes.c_void_p(None)
    raise TypeError(f"kernel argument of type {type(value).__name__}")


def _scan(name: str, args: tuple) -> None:
    """grid.cu's block scans, as their comments define them."""
    if name == "pbf_scan_tiles":
        m, count, start, tile_sums = int(args[0]), args[1], args[2], args[3]
        tile = abi.SCAN_TILE
        for t in range(len(tile_sums)):
            part = count[t * tile:min(m, (t + 1) * tile)].astype(np.int64)
            start[t * tile:t * tile + len(part)] = np.cumsum(part) - part
            tile_sums[t] = part.sum()
    else:
        tiles, m, tile_sums, start = int(args[0]), int(args[1]), args[2], args[3]
        sums = tile_sums[:tiles].astype(np.int64)
        start[m] = sums.sum()
        tile_sums[:tiles] = np.cumsum(sums) - sums


class _Mark:
    def record(self):
        self.at = time.perf_counter()

    def synchronize(self):
        pass


class HostDevice(Device):
    """The kernels as host C++ on NumPy arrays; launches run at once, or are recorded while
    capturing."""

    null = None

    def __init__(self, threads: int | None = None, build: str = "default"):
        """``threads``: how many a grid is split over (None: the cores, at most 4; a setting
        of the loaded library, so the last device to load in a process sets it); ``build``: a key
        of HOST_BUILDS."""
        self._recording: list | None = None
        self.threads, self.build = threads, build

    @property
    def name(self) -> str:
        return "host CPU (the CUDA kernels built with g++)"

    @property
    def resident_threads(self) -> int:
        # 32: kernels.lanes_for picks 1 lane but for a handful of particles (lane groups are
        # std::threads here, slow; tests that want them ask GpuBackend(lanes=...))
        return 32

    def memory(self):
        pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        return free, pages

    def load(self, variant):
        if GXX is None:
            raise RuntimeError("g++ is needed to build the kernels for the host")
        lib, kernels = host_library(variant, HOST_BUILDS[self.build])
        lib.pbf_host_set_workers(ctypes.c_uint(self.threads or 0))
        launches = {name: self._launcher(name, None) for name in SCANS}
        for k in kernels:
            entry = getattr(lib, f"pbf_host_{k.name}")
            entry.restype = None
            launches[k.name] = self._launcher(k.name, entry)
        return launches

    def _launcher(self, name, entry):
        def launch(blocks, threads, args):
            work = (name, entry, blocks * threads, args)
            if self._recording is not None:
                self._recording.append(work)
            else:
                _run(*work)
        return launch

    def zeros(self, shape, dtype):
        return np.zeros(shape, dtype=dtype)

    def upload(self, dest, values):
        dest[...] = values

    def download(self, array):
        return np.array(array)

    def copy(self, dest, source):
        dest[...] = source

    def synchronize(self):
        pass

    def capture(self, work):
        self._recording = []
        try:
            work()
        finally:
            graph, self._recording = self._recording, None
        return graph

    def replay(self, graph):
        for work in graph:
            _run(*work)

    def event(self):
        return _Mark()

    def elapsed_ms(self, begin, end):
        return 1e3 * (end.at - begin.at)


def _run(name, entry, threads, args) -> None:
    if entry is None:
        return _scan(name, args)
    holders = [_holder(a) for a in args]
    params = (ctypes.c_void_p * len(holders))(*[ctypes.addressof(h) for h in holders])
    entry(threads, params)


def use_host_device():
    """The block within which the gpu backend runs on :class:`HostDevice`."""
    return use_kernel_device(HostDevice)


if __name__ == "__main__":  # `python -m tests.host_device ARGS`: `pbf ARGS` on the host device
    from pbfcli.cli import main

    sys.argv = ["pbf", *sys.argv[1:]]
    with use_host_device():
        main()
