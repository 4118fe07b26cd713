"""The seam between the GPU backend's stages and the device its kernels run on.

A :class:`Device` allocates arrays, moves them to and from the host, launches a variant's kernels
by name (with the argument tuple :class:`~pbfcli.backends.abi.BoundKernel` ordered and checked),
queues everything on one stream in order, and captures a run of launches as a graph to replay.
:class:`CupyDevice` is a CUDA GPU through CuPy; the tests' host device (tests/host_device.py)
builds the same translation unit with g++ and runs it on the CPU, so the backend's own code (its
buffers and their rotation, the sorting passes, graphs, the in-place dt update) runs everywhere.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

import numpy as np


class Device(ABC):
    """Memory, kernel launches, one in-order stream and graphs, on one device."""

    #: what a kernel's null pointer argument is on this device
    null: object = None

    @property
    @abstractmethod
    def name(self) -> str:
        """Human-readable name of the device."""

    @property
    @abstractmethod
    def resident_threads(self) -> int:
        """Threads the device keeps resident at once (SMs x threads per SM)."""

    @abstractmethod
    def memory(self) -> tuple[int, int]:
        """(free, total) bytes of device memory."""

    @abstractmethod
    def load(self, variant) -> dict[str, Callable[[int, int, tuple], None]]:
        """name -> launch(blocks, threads per block, ordered arguments) for every kernel of a
        :class:`~pbfcli.backends.kernels.KernelVariant`, compiled and loaded now (before any
        capture); a launch is queued on the stream."""

    @abstractmethod
    def zeros(self, shape, dtype):
        """A device array of zeros."""

    @abstractmethod
    def upload(self, dest, values: np.ndarray) -> None:
        """dest[...] = values (from the host), on the stream."""

    @abstractmethod
    def download(self, array) -> np.ndarray:
        """The array on the host, after the stream's queued work."""

    @abstractmethod
    def copy(self, dest, source) -> None:
        """dest[...] = source, device to device, on the stream."""

    @abstractmethod
    def synchronize(self) -> None:
        """Wait for the stream's queued work."""

    @abstractmethod
    def capture(self, work: Callable[[], None]) -> object:
        """The launches ``work`` queues, recorded (not run) as a graph for :meth:`replay`; the
        graph keeps the arrays it was recorded with, as a CUDA graph keeps their pointers."""

    @abstractmethod
    def replay(self, graph) -> None:
        """Queue a captured graph on the stream."""

    @abstractmethod
    def event(self):
        """A timing mark: ``record()`` queues it, ``synchronize()`` waits for it."""

    @abstractmethod
    def elapsed_ms(self, begin, end) -> float:
        """Device time between two recorded events."""

    def pool_bytes(self) -> int:
        """Bytes the device's allocator holds (0 where there is no pool)."""
        return 0

    # Frames: copies to the host that overlap the work queued after them. These defaults copy
    # at once (a device without a second stream loses only the overlap).
    def host_array(self, shape, dtype) -> np.ndarray:
        """A host array :meth:`download_async` can fill while the stream goes on (page-locked
        memory on a GPU)."""
        return np.empty(shape, dtype=dtype)

    def download_async(self, copies) -> object:
        """Queue ``host[...] = device`` for each (device, host) pair of ``copies``, after the
        work queued so far, beside the stream; returns a mark whose ``synchronize()`` waits for
        the copies. Work queued later that overwrites those device arrays must first
        :meth:`wait_for` the mark."""
        for device_array, host_array in copies:
            host_array[...] = self.download(device_array)
        return DONE

    def wait_for(self, mark) -> None:
        """Make work queued from now on wait for ``mark`` (a mark of :meth:`download_async`)."""


class CupyDevice(Device):
    """The current CUDA device through CuPy, with one non-blocking stream."""

    null = np.uint64(0)

    def __init__(self):
        import cupy

        self._cp = cupy
        self.id = cupy.cuda.Device().id
        self._props = cupy.cuda.runtime.getDeviceProperties(self.id)
        self.stream = cupy.cuda.Stream(non_blocking=True)
        self._copy_stream = None  # frames' copies to the host, beside the stream (made on use)
        self._async_copies = True

    @property
    def name(self) -> str:
        name = self._props["name"]
        name = name.decode() if isinstance(name, bytes) else str(name)
        return f"{name} (CUDA device {self.id})"

    @property
    def resident_threads(self) -> int:
        return self._props["multiProcessorCount"] * self._props["maxThreadsPerMultiProcessor"]

    def memory(self):
        return self._cp.cuda.runtime.memGetInfo()

    def load(self, variant):
        from .kernels import load_kernels

        stream = self.stream

        def launcher(kernel):
            def launch(blocks, threads, args):
                with stream:
                    kernel((blocks,), (threads,), args)
            return launch

        return {name: launcher(k) for name, k in load_kernels(variant).items()}

    def zeros(self, shape, dtype):
        with self.stream:
            return self._cp.zeros(shape, dtype=dtype)

    def upload(self, dest, values):
        dest.set(np.ascontiguousarray(values, dtype=dest.dtype), stream=self.stream)

    def download(self, array):
        host = array.get(stream=self.stream)
        self.stream.synchronize()
        return host

    def copy(self, dest, source):
        with self.stream:
            dest[...] = source

    def synchronize(self):
        self.stream.synchronize()

    def capture(self, work):
        self.stream.begin_capture()
        try:
            work()
        finally:
            graph = self.stream.end_capture()
        return graph

    def replay(self, graph):
        graph.launch(stream=self.stream)

    def event(self):
        return _CupyMark(self._cp.cuda.Event(), self.stream)

    def elapsed_ms(self, begin, end):
        return self._cp.cuda.get_elapsed_time(begin.event, end.event)

    def pool_bytes(self):
        return self._cp.get_default_memory_pool().total_bytes()

    def host_array(self, shape, dtype):
        # cupyx.empty_pinned's own two lines: importing cupyx would load cupyx.scipy and SciPy
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        try:
            memory = self._cp.cuda.alloc_pinned_memory(nbytes)
        except self._cp.cuda.runtime.CUDARuntimeError:  # no page-locked memory left
            return np.empty(shape, dtype=dtype)
        return np.ndarray(shape, dtype=dtype, buffer=memory)

    def download_async(self, copies):
        if not self._async_copies:
            return super().download_async(copies)
        try:
            if self._copy_stream is None:
                self._copy_stream = self._cp.cuda.Stream(non_blocking=True)
            copy_stream = self._copy_stream
            copy_stream.wait_event(self.stream.record())
            for device_array, host_array in copies:
                # a page-locked destination (host_array's) is copied asynchronously, any other
                # at once
                pinned = isinstance(host_array.base, self._cp.cuda.PinnedMemoryPointer)
                device_array.get(stream=copy_stream, out=host_array, blocking=not pinned)
            return _CupyMark(copy_stream.record(), copy_stream)
        except (TypeError, AttributeError, self._cp.cuda.runtime.CUDARuntimeError):
            # a CuPy without asynchronous copies into a given array: copy at once from now on
            self._async_copies = False
            self.stream.synchronize()
            return super().download_async(copies)

    def wait_for(self, mark):
        if isinstance(mark, _CupyMark):
            self.stream.wait_event(mark.event)


class _Done:
    """The mark of work already done."""

    def synchronize(self) -> None:
        pass


DONE = _Done()


class _CupyMark:
    def __init__(self, event, stream):
        self.event, self._stream = event, stream

    def record(self):
        self.event.record(self._stream)

    def synchronize(self):
        self.event.synchronize()
