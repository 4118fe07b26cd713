"""An out-of-memory error while a run builds its simulation, steps or takes a frame becomes a
:class:`RunError` of one line with its likely cause, the complete frames kept."""

from __future__ import annotations

import contextlib

from ..errors import PbfError, RunError
from ..scene import Scene
from ..simulation import Setup, Simulation
from .frames import FramePipeline


def is_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` says that the host or the GPU ran out of memory."""
    if isinstance(exc, MemoryError):  # cupy's OutOfMemoryError is one
        return True
    text = f"{type(exc).__name__} {exc}".lower()
    return "out of memory" in text or "outofmemory" in text or "memoryallocation" in text


@contextlib.contextmanager
def out_of_memory_stops(sim: Simulation, doing: str, advice: str):
    """An out-of-memory error of the solver or its frames becomes a RunError (one line)."""
    try:
        yield
    except PbfError:
        raise
    except Exception as exc:
        if is_out_of_memory(exc):
            where = "GPU" if sim.backend_name == "gpu" else "host"
            raise RunError(f"step {sim.step_count}: {where} out of memory{doing} "
                           f"({type(exc).__name__}); likely cause: {advice}; complete frames "
                           "are kept") from None
        raise


def build_simulation(scene: Scene, backend: str | None, setup: Setup) -> Simulation:
    """The run's :class:`Simulation`, built from ``setup``; out of memory becomes a RunError."""
    try:
        return Simulation(scene, backend=backend, setup=setup)
    except PbfError:
        raise
    except Exception as exc:
        if is_out_of_memory(exc):
            raise RunError(f"out of memory setting up the simulation ({type(exc).__name__}); "
                           "likely cause: too many particles for the card; use a larger "
                           "fluid.spacing or --backend cpu") from None
        raise


def advance_frame(sim: Simulation) -> None:
    """One frame interval of solver steps; a GPU out of memory becomes a RunError."""
    with out_of_memory_stops(sim, "", "too many particles or neighbours for the card; use a "
                                      "larger fluid.spacing or --backend cpu"):
        sim.advance_frame()


def queue_frame(frames: FramePipeline, sim: Simulation) -> None:
    """Export the current frame into the pipeline; a GPU out of memory becomes a RunError."""
    with out_of_memory_stops(sim, " taking a frame", "too many particles for the card with "
                             "frames (`pbf run --explain` says how many fit); use a larger "
                             "fluid.spacing"):
        frames.take(sim)
