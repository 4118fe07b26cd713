"""Just enough of CuPy, on the CPU, to run the GPU backend's own Python code without a GPU.

``cupy.RawModule`` compiles the very translation unit the backend hands NVRTC
(:func:`pbfcli.backends.kernels.variant_source`) as C++ with g++ (the prelude of
:mod:`tests.host_kernels`, plus what grid.cu needs), and a launch runs every thread of the grid
in turn (the lanes of a lane group together, as std::threads), through one exported C wrapper
per kernel that takes CUDA's own argument array
(``void** kernelParams``). The two block-cooperative scans of grid.cu, whose threads exchange
values through shuffles and barriers, are done here in NumPy exactly as their comments define
them. Streams run launches at once, or record them while capturing; a captured graph replays the
recorded launches with the pointers of capture time, as a CUDA graph does.

So :class:`~pbfcli.backends.cupy_backend.CupyBackend` (its buffers, their rotation, the graph
capture and replay, the in-place dt update, the frame-density grid) runs in CI against the NumPy
backend. What it cannot show: races, a device's memory, fused multiply-adds, NVRTC itself.
"""

from __future__ import annotations

import ctypes
import re
import subprocess
import sys
import types

import numpy as np

from pbfcli.backends import abi
from tests.host_kernels import GXX, PRELUDE, compile_library

GRID_PRELUDE = r"""
#define __shared__ static
#define __syncthreads() ((void)0)
inline int __shfl_up_sync(unsigned, int value, int) { return value; }  // scans run in NumPy
inline int atomicSub(int* address, int value) { const int old = *address; *address -= value; return old; }
"""

# Every thread of a launch, through host_launch of tests.host_kernels (lane groups together,
# as std::threads), the arguments given as CUDA passes them (one pointer each).
LAUNCHER = r"""
#include <cstddef>
#include <type_traits>
#include <utility>
template <typename... A, std::size_t... I>
static void pbf_call(void (*kernel)(A...), void** args, std::index_sequence<I...>) {
    kernel(*static_cast<typename std::remove_reference<A>::type*>(args[I])...);
}
template <typename... A>
static void pbf_run_grid(void (*kernel)(A...), int threads, int lanes, void** args) {
    host_launch(threads, lanes, [&] { pbf_call(kernel, args, std::index_sequence_for<A...>{}); });
}
"""

KERNEL_NAME = re.compile(r'extern "C" __global__ void(?:\s+__launch_bounds__\([^)]*\))?\s+(\w+)\s*\(')
SCANS = ("pbf_scan_tiles", "pbf_scan_totals")
SCAN_TILE = abi.SCAN_TILE
DEVICE_BYTES = 80 << 30


class DeviceArray(np.ndarray):
    """A host array with the device-array surface the backend uses (``get``, ``set``,
    ``data.ptr``)."""

    @property
    def data(self):
        return types.SimpleNamespace(ptr=self.__array_interface__["data"][0])

    def get(self, stream=None):
        return np.array(self)

    def set(self, values, stream=None):
        self[...] = values


def _device(a) -> DeviceArray:
    return np.ascontiguousarray(a).view(DeviceArray)


class _Library:
    """One translation unit built for the host, with a launcher per kernel."""

    _built: dict[str, ctypes.CDLL] = {}

    def __init__(self, code: str):
        self.names = KERNEL_NAME.findall(_preprocessed(code))  # a variant's kernels only
        lanes = {name: "PBF_LANES" if abi.KERNELS[name].shape.lanes else "1"
                 for name in self.names}
        wrappers = [f'extern "C" void pbf_host_launch_{name}(int threads, void** args) '
                    f"{{ pbf_run_grid({name}, threads, {lanes[name]}, args); }}"
                    for name in self.names]
        source = "\n".join([PRELUDE, GRID_PRELUDE, LAUNCHER, code, *wrappers])
        if source not in self._built:
            self._built[source] = ctypes.CDLL(str(compile_library(source, "emulated", ("-w",))))
        self.lib = self._built[source]


def _preprocessed(code: str) -> str:
    result = subprocess.run([GXX, "-E", "-P", "-x", "c++", "-"], input=GRID_PRELUDE + code,
                            capture_output=True, text=True, timeout=120)
    if result.returncode != 0:
        raise RuntimeError(result.stderr[-4000:])
    return result.stdout


def _holder(value):
    """A C object holding one kernel argument (its address goes into kernelParams)."""
    if isinstance(value, np.ndarray):
        return ctypes.c_void_p(value.__array_interface__["data"][0])
    if isinstance(value, np.uint64):
        return ctypes.c_uint64(int(value))
    if isinstance(value, (np.int32, int)):
        return ctypes.c_int32(int(value))
    raise TypeError(f"kernel argument of type {type(value).__name__}")


class RawKernel:
    def __init__(self, library: _Library, name: str):
        self.library, self.name = library, name
        self._launch = getattr(library.lib, f"pbf_host_launch_{name}")
        self._launch.restype = None

    def __call__(self, grid, block, args):
        launch = (self, int(np.prod(grid)) * int(np.prod(block)), tuple(args))
        stream = Stream.current()
        if stream is not None and stream.recording is not None:
            stream.recording.append(launch)
        else:
            _run(*launch)


def _run(kernel: RawKernel, threads: int, args: tuple) -> None:
    if kernel.name in SCANS:
        return _scan(kernel.name, args)
    holders = [_holder(a) for a in args]
    params = (ctypes.c_void_p * len(holders))(*[ctypes.addressof(h) for h in holders])
    kernel._launch(threads, params)


def _scan(name: str, args: tuple) -> None:
    """grid.cu's block scans, as their comments define them."""
    if name == "pbf_scan_tiles":
        m, count, start, tile_sums = int(args[0]), args[1], args[2], args[3]
        for t in range(len(tile_sums)):
            tile = count[t * SCAN_TILE:min(m, (t + 1) * SCAN_TILE)].astype(np.int64)
            start[t * SCAN_TILE:t * SCAN_TILE + len(tile)] = np.cumsum(tile) - tile
            tile_sums[t] = tile.sum()
    else:
        tiles, m, tile_sums, start = int(args[0]), int(args[1]), args[2], args[3]
        sums = tile_sums[:tiles].astype(np.int64)
        start[m] = sums.sum()
        tile_sums[:tiles] = np.cumsum(sums) - sums


class RawModule:
    def __init__(self, code: str, backend: str = "nvrtc", options=()):
        self.code = code
        self._library = None

    def compile(self):
        self._library = _Library(self.code)

    def get_function(self, name: str) -> RawKernel:
        if self._library is None:
            self.compile()
        if name not in self._library.names:
            raise AttributeError(f"no kernel {name!r} in the module")
        return RawKernel(self._library, name)


class Graph:
    def __init__(self, launches: list):
        self.launches = launches

    def launch(self, stream=None):
        for launch in self.launches:
            _run(*launch)


class Stream:
    _stack: list["Stream"] = []

    def __init__(self, non_blocking: bool = False):
        self.recording: list | None = None

    @classmethod
    def current(cls) -> "Stream | None":
        return cls._stack[-1] if cls._stack else None

    def __enter__(self):
        self._stack.append(self)
        return self

    def __exit__(self, *exc):
        self._stack.pop()
        return False

    def synchronize(self):
        pass

    def begin_capture(self):
        self.recording = []

    def end_capture(self) -> Graph:
        graph, self.recording = Graph(self.recording or []), None
        return graph


class Event:
    def record(self, stream=None):
        import time
        self.at = time.perf_counter()

    def synchronize(self):
        pass


class Device:
    def __init__(self, id: int = 0):
        self.id = id


class MemoryPool:
    def used_bytes(self):
        return 0

    def total_bytes(self):
        return 0

    def free_all_blocks(self):
        pass


def _module() -> types.ModuleType:
    cupy = types.ModuleType("cupy")
    cupy.__emulated__ = True
    cupy.zeros = lambda shape, dtype=float: _device(np.zeros(shape, dtype=dtype))
    cupy.empty = lambda shape, dtype=float: _device(np.empty(shape, dtype=dtype))
    cupy.arange = lambda *a, dtype=None: _device(np.arange(*a, dtype=dtype))
    cupy.asarray = lambda a, dtype=None: _device(np.array(a, dtype=dtype))
    cupy.RawModule = RawModule
    pool = MemoryPool()
    cupy.get_default_memory_pool = lambda: pool
    runtime = types.SimpleNamespace(
        getDeviceCount=lambda: 1,
        memGetInfo=lambda: (DEVICE_BYTES, DEVICE_BYTES),
        getDeviceProperties=lambda i: {"name": b"emulated CUDA device (host C++)",
                                       # 32 resident threads: lanes_for picks 1 lane (lane
                                       # groups are std::threads here, slow; tests that want
                                       # them ask CupyBackend(lanes=...))
                                       "multiProcessorCount": 1,
                                       "maxThreadsPerMultiProcessor": 32})
    cupy.cuda = types.SimpleNamespace(
        Stream=Stream, Device=Device, Event=Event, runtime=runtime,
        get_elapsed_time=lambda a, b: 1e3 * (b.at - a.at))
    return cupy


def install(monkeypatch) -> types.ModuleType:
    """Put the emulation in ``sys.modules["cupy"]`` for one test (undone after it), with the
    kernel module cache emptied so that every variant is built through it."""
    from pbfcli.backends import kernels

    cupy = _module()
    monkeypatch.setitem(sys.modules, "cupy", cupy)
    monkeypatch.setattr(kernels, "_MODULES", {})
    return cupy


if __name__ == "__main__":  # `python -m tests.emulated_cupy ARGS`: `pbf ARGS` on the emulated GPU
    sys.modules["cupy"] = _module()
    from pbfcli.cli import main

    sys.argv = ["pbf", *sys.argv[1:]]
    main()
