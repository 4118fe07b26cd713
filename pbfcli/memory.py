"""Host memory: what a scene's particles need on each backend, refused before any work."""

from __future__ import annotations

import os

import numpy as np

from .errors import SceneError
from .scene import Scene

# Host bytes one particle needs on the NumPy backend: ~20 per-particle float64 arrays of 3 and
# ~40 neighbour pairs of (two int64 indices + distance + W + 3 gradient components + scratch).
CPU_BYTES_PER_PARTICLE = 20 * 3 * 8 + 40 * 120
# Host bytes one particle needs on the Numba cpu backend: about 12 arrays of 3 reals (state,
# sorted copies, scratch) and 12 of one index or real (grid, lambda, density), in float64, the
# step's neighbour lists (~40 int32 indices) and the initial lattice's float64 temporaries.
NUMBA_BYTES_PER_PARTICLE = 12 * 3 * 8 + 12 * 8 + 45 * 4 + 200
#: the host bytes per particle of each CPU backend, by resolved name
HOST_BYTES_PER_PARTICLE = {"numpy": CPU_BYTES_PER_PARTICLE, "cpu": NUMBA_BYTES_PER_PARTICLE}
# Host bytes to build the initial lattice and hand it to the GPU: x and v in the working
# precision (the lattice is made and uploaded in chunks), plus the ids uploaded with them.
SETUP_VALUES_PER_PARTICLE = 6
SETUP_INT_BYTES_PER_PARTICLE = 4


def available_memory() -> int:
    """Bytes of host memory available now (MemAvailable), or total physical memory."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def setup_bytes_per_particle(precision: str) -> int:
    """Host bytes a particle needs while a GPU simulation is set up."""
    return SETUP_VALUES_PER_PARTICLE * np.dtype(precision).itemsize + SETUP_INT_BYTES_PER_PARTICLE


def check_memory(scene: Scene, count: int, backend: str = "cpu") -> None:
    """Refuse a scene whose ``count`` particles (the lattice's estimate,
    :func:`pbfcli.lattice.estimate_particle_count`) need more host memory than the machine has.

    ``backend`` is the resolved one ("cpu", "numpy" or "gpu"); the GPU backend checks device
    memory itself.
    """
    per_particle = HOST_BYTES_PER_PARTICLE.get(backend) or setup_bytes_per_particle(
        scene.get("simulation.precision"))
    need, have = count * per_particle, available_memory()
    if need > have:
        raise SceneError("fluid.spacing", scene.get("fluid.spacing"),
                         f"{count:,} particles need about {need / 2**30:,.1f} GiB of host memory "
                         f"on the {backend} backend, more than the {have / 2**30:.1f} GiB "
                         "available; use a larger spacing", scene.source)


def check_capacity_memory(scene: Scene, capacity: int, backend: str = "cpu") -> None:
    """Refuse a scene with emitters or sinks whose particle capacity needs more host memory
    than the machine has (``backend`` as in :func:`check_memory`)."""
    per_particle = HOST_BYTES_PER_PARTICLE.get(backend) or setup_bytes_per_particle(
        scene.get("simulation.precision"))
    need, have = capacity * per_particle, available_memory()
    if need <= have:
        return
    declared = scene.get("simulation.capacity") is not None
    raise SceneError("simulation.capacity", capacity if declared else f"{capacity} (derived)",
                     f"{capacity:,} particles need about {need / 2**30:,.1f} GiB of host "
                     f"memory on the {backend} backend, more than the {have / 2**30:.1f} GiB "
                     "available; give a smaller simulation.capacity or shorter emitter "
                     "windows", scene.source)
