"""Backends behind one stage interface (:class:`~pbfcli.backends.base.Backend`), chosen once.

Names: ``gpu`` (CUDA kernels through CuPy), ``cpu`` (the same stages compiled by Numba, on every
core; NumPy/SciPy where Numba cannot be imported), ``numpy`` (the NumPy/SciPy reference, asked
for by name), ``auto`` (gpu where CuPy sees a device, else cpu). CuPy is imported only when the
GPU backend is asked for or probed (``auto``), Numba only when the cpu backend is, so a machine
needs neither installed. The GPU backend's kernels run on a :class:`~pbfcli.backends.device.Device`:
the one passed to :class:`~pbfcli.backends.gpu_backend.GpuBackend`, or within a
:func:`use_kernel_device` block the one its factory builds (the tests run the same kernels built
for the host that way), else CuPy's CUDA device.
"""

from __future__ import annotations

import contextlib
from contextvars import ContextVar
from typing import Callable, Iterator

from ..errors import BackendUnavailable, plural
from ..params import SimParams
from .base import Backend

BACKEND_NAMES = ("auto", "gpu", "cpu", "numpy")

#: The kernel devices' factory of the innermost use_kernel_device block (None: CuPy's device).
_DEVICE_FACTORY: ContextVar[Callable[[], object] | None] = ContextVar("pbf_kernel_device",
                                                                     default=None)


@contextlib.contextmanager
def use_kernel_device(factory: Callable[[], object] | None) -> Iterator[None]:
    """Within the block, the gpu backend builds its devices with ``factory()`` (None: CuPy's
    CUDA device), in this thread and context only; the previous choice is back after it."""
    token = _DEVICE_FACTORY.set(factory)
    try:
        yield
    finally:
        _DEVICE_FACTORY.reset(token)


def kernel_device():
    """A device for the gpu backend's kernels (see :func:`use_kernel_device`)."""
    factory = _DEVICE_FACTORY.get()
    if factory is not None:
        return factory()
    from .device import CupyDevice
    return CupyDevice()


def gpu_available() -> tuple[bool, str]:
    """Whether the gpu backend can run: CuPy importable and seeing a CUDA device (or another
    kernel device in use); with the reason when not."""
    if _DEVICE_FACTORY.get() is not None:
        return True, ""
    try:
        import cupy
    except Exception as exc:  # ImportError, or a broken CUDA install raising at import
        return False, f"CuPy cannot be imported ({type(exc).__name__}: {exc})".splitlines()[0]
    try:
        count = cupy.cuda.runtime.getDeviceCount()
    except Exception as exc:
        return False, f"CuPy sees no CUDA device ({exc})".splitlines()[0]
    if count < 1:
        return False, "CuPy sees no CUDA device"
    return True, ""


def nvidia_driver_present() -> bool:
    """Whether this machine has an NVIDIA driver (a GPU that CuPy could use once installed)."""
    import os
    import shutil

    return os.path.exists("/proc/driver/nvidia/version") or shutil.which("nvidia-smi") is not None


def gpu_fallback_warning(requested: str) -> str | None:
    """For ``auto`` on a machine with an NVIDIA driver but no usable CuPy: the line that says
    the run will take the CPU, and what gives it the GPU."""
    if requested != "auto" or not nvidia_driver_present():
        return None
    ok, why = gpu_available()
    if ok:
        return None
    return (f"this machine has an NVIDIA driver but the run takes the CPU: {why}; for the GPU: "
            "pip install 'pbfcli[gpu]' (in a checkout: pip install '.[gpu]')")


def numba_available() -> tuple[bool, str]:
    """Whether the Numba cpu backend can run (Numba importable), with the reason when not."""
    try:
        import numba  # noqa: F401
    except Exception as exc:  # ImportError, or a broken llvmlite raising at import
        return False, f"Numba cannot be imported ({type(exc).__name__}: {exc})".splitlines()[0]
    return True, ""


def cpu_path(threads: int | None = None) -> str:
    """Which CPU path the cpu backend takes here, and on how many threads (``threads``, or
    Numba's count for this thread), in words."""
    ok, why = numba_available()
    if not ok:
        return f"NumPy/SciPy on one core: {why}; pip install numba for every core"
    import os

    import numba

    source = "NUMBA_NUM_THREADS" if os.environ.get("NUMBA_NUM_THREADS") else "the cores"
    threads = numba.get_num_threads() if threads is None else threads
    return (f"Numba {numba.__version__} parallel JIT, {plural(threads, 'thread')} "
            f"(of {numba.config.NUMBA_NUM_THREADS}, from {source})")


def _resolve_cpu(prefix: str) -> tuple[str, str]:
    ok, _ = numba_available()
    return ("cpu" if ok else "numpy"), f"{prefix} ({cpu_path()})"


def resolve_backend_name(requested: str, params=None) -> tuple[str, str]:
    """Map auto|gpu|cpu|numpy to the backend that will run ("gpu", "cpu" for the Numba path,
    "numpy"), and a line saying why. With the scene's ``params``, a scene the Numba path
    cannot run (``[simulation.solver]`` options) goes to the numpy backend, which can."""
    name, reason = _resolve(requested)
    if name == "cpu" and params is not None and getattr(params, "solver", None) is not None:
        return "numpy", (f"{reason}; the Numba path has no [simulation.solver] options, so the "
                         "numpy backend (the reference) runs this scene")
    return name, reason


def _resolve(requested: str) -> tuple[str, str]:
    if requested not in BACKEND_NAMES:
        raise BackendUnavailable(f"backend = {requested!r}: one of {', '.join(BACKEND_NAMES)}")
    if requested == "numpy":
        return "numpy", "numpy backend (NumPy/SciPy, the reference), as asked"
    if requested == "cpu":
        return _resolve_cpu("cpu backend, as asked")
    ok, why = gpu_available()
    if requested == "gpu":
        if not ok:
            raise BackendUnavailable(f"backend = 'gpu': no usable GPU on this machine: {why}")
        return "gpu", "gpu backend (CUDA through CuPy), as asked"
    if ok:
        return "gpu", "auto: took the gpu backend (CuPy sees a CUDA device)"
    return _resolve_cpu(f"auto: took the cpu backend ({why})")


def check_backend(name: str, params: SimParams, n_particles: int,
                  capacity: int | None = None) -> None:
    """The refusals the constructor of backend ``name`` makes for a scene (a grid too large to
    number, device memory, obstacle grids past their buffer), made without building it."""
    if name == "cpu":
        from .cpu_backend import check_grid
        check_grid(params, n_particles)
    elif name == "gpu":
        from .gpu_backend import check_device_memory
        check_device_memory(params, max(n_particles, capacity or 0), kernel_device())
    if name in ("cpu", "gpu"):
        from .abi import pack_obstacles
        pack_obstacles(params)


def create_backend(name: str, params: SimParams, n_particles: int, **options) -> Backend:
    """Build the backend called ``name`` ("cpu", "numpy" or "gpu") for ``n_particles``
    particles; ``options`` are the backend's own keywords (the GPU backend's ``lanes``, the cpu
    backend's ``threads``)."""
    if name == "cpu":
        from .cpu_backend import CpuBackend
        return CpuBackend(params, n_particles, **options)
    if name == "numpy":
        from .numpy_backend import NumpyBackend
        return NumpyBackend(params, n_particles, **options)
    if name == "gpu":
        from .gpu_backend import GpuBackend
        return GpuBackend(params, n_particles, **options)
    raise BackendUnavailable(f"backend = {name!r}: one of cpu, numpy, gpu")
