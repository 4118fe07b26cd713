"""The frame pipeline: each frame taken from the solver, checked (NaN, runaway, speed limit),
measured and written to the trajectory on a thread of its own."""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..backends.base import FrameBuffers
from ..errors import RunError
from ..metrics import FRAME_SUMS, FrameMetrics, metrics_from_sums, reduce_sums
from ..params import SimParams
from ..simulation import Simulation
from ..trajectory import TrajectoryWriter
from ..trajectory.writer import failure_cause

NONFINITE = FRAME_SUMS.index("nonfinite")

#: a solver step moving a particle farther than this many smoothing lengths is a blow-up
#: (checked at every frame: the fastest particle's speed times the dt of the steps taken)
RUNAWAY_H_PER_STEP = 10.0
#: a frame with more than this fraction of its particles held at the speed limit (h / dt, the
#: metric at_speed_limit) stops the run: the motion is the limiter's. Seen on the numpy backend:
#: none in any shipped scene at coarse spacing; 1-26 % in the dam break at 1-2x its CFL limit
#: (dt = 0.025-0.04 s at spacing 0.04); 65-95 % once vorticity (E7) blows up (epsilon >= 100)
SPEED_LIMIT_FAIL_FRACTION = 0.5
#: more than this fraction held at the speed limit in some frame is said after the run
SPEED_LIMIT_WARN_FRACTION = 0.01


@dataclass(frozen=True)
class FrameRecord:
    """One frame as taken from the solver: host buffers the backend fills (perhaps still being
    filled: ``ready`` says when they are) and what its metrics need."""

    buffers: FrameBuffers
    ready: object  # a mark: ready.synchronize() returns once the buffers are filled
    step: int
    time: float
    iterations: float
    params: SimParams  # the step's parameters at this frame (dt varies under dt = "auto")
    solver_fallbacks: int = 0  # steps since the previous frame whose acceleration fell back
    solver_state: dict = field(default_factory=dict)  # carried to the next step (warm start)
    inflow: np.ndarray | None = None  # the emitters' state at this frame (pbfcli.inflow)


def take_frame(sim: Simulation, buffers: FrameBuffers | None = None) -> FrameRecord:
    """The current frame, exported into ``buffers`` (new ones if None). On a GPU this queues
    the work and the copies and returns at once: the solver goes on while they run."""
    if buffers is None:
        buffers = sim.backend.frame_buffers()
    iterations = sim.mean_iterations()
    ready = sim.backend.export_frame(buffers)
    return FrameRecord(buffers=buffers, ready=ready, step=sim.step_count, time=sim.time,
                       iterations=iterations, params=sim.params,
                       solver_fallbacks=sim.backend.solver_fallbacks(),
                       solver_state=sim.backend.carried_state(),
                       inflow=None if sim.inflow is None else sim.inflow.state())


def write_frame(frame: FrameRecord, writer: TrajectoryWriter) -> FrameMetrics:
    """Check one frame (NaN, runaway speed), compute its metrics and append it to the file."""
    frame.ready.synchronize()
    buffers, params = frame.buffers, frame.params
    sums = reduce_sums(buffers.sums)
    if sums[NONFINITE]:
        raise RunError(f"step {frame.step}: NaN or Inf in the particle state; likely cause: "
                       "dt too large for the speeds reached, or relaxation too small; "
                       f"the {writer.frames} complete frames are kept")
    metrics = metrics_from_sums(params, sums, frame.step, frame.time, frame.iterations,
                                frame.solver_fallbacks)
    if not (math.isfinite(metrics.kinetic_energy) and math.isfinite(metrics.potential_energy)):
        raise RunError(f"step {frame.step}: the energy is not finite (kinetic "
                       f"{metrics.kinetic_energy:.3g} J, potential {metrics.potential_energy:.3g} "
                       "J); likely cause: dt too large, or relaxation too small; "
                       f"the {writer.frames} complete frames are kept")
    if metrics.max_speed * params.dt > RUNAWAY_H_PER_STEP * params.h:
        raise RunError(f"step {frame.step}: runaway velocity ({metrics.max_speed:.3g} m/s, "
                       f"{metrics.max_speed * params.dt / params.h:.0f} h per step); likely "
                       "cause: dt too large, or relaxation too small; "
                       f"the {writer.frames} complete frames are kept")
    held = metrics.at_speed_limit / max(1, len(buffers.density))
    if held > SPEED_LIMIT_FAIL_FRACTION:
        raise RunError(f"step {frame.step}: {100 * held:.0f} % of the particles are held at the "
                       f"speed limit (one smoothing radius per step, {params.speed_limit:.3g} "
                       "m/s), a blow-up; likely cause: physics.vorticity.epsilon or "
                       "physics.viscosity.xsph too large, dt too large, or relaxation too "
                       f"small; the {writer.frames} complete frames are kept")
    try:
        writer.write_frame(buffers.state, buffers.velocity, buffers.density, metrics,
                           world=buffers.world, solver_state=frame.solver_state,
                           inflow=frame.inflow)
    except (OSError, RuntimeError, KeyError) as exc:  # h5py: KeyError for a damaged object
        errno_text = getattr(exc, "strerror", None) or str(exc).splitlines()[0] or \
            type(exc).__name__
        cause = getattr(exc, "cause", None) or failure_cause(exc)
        raise RunError(f"step {frame.step}: writing frame {writer.frames} to "
                       f"{str(writer.path)!r} failed ({errno_text}); {cause}; the "
                       f"{writer.frames} complete frames are kept") from None
    return metrics


class FramePipeline:
    """Frames checked, measured and written on a thread of their own, in order, while the
    solver computes the next ones.

    Frames are exported into at most ``depth`` sets of host buffers, reused once written: host
    memory stays bounded, and when every set is in use :meth:`take` waits (a slow disk slows
    the run, never drops or reorders a frame). The first failure of a frame (NaN, runaway, a
    write error) is raised in the solver's thread at its next :meth:`take` or at :meth:`drain`;
    no frame after it is written. Leaving the ``with`` block writes what is queued, so an
    interrupt keeps every frame taken before it.
    """

    def __init__(self, writer: TrajectoryWriter, depth: int = 2):
        self.writer = writer
        self.depth = depth
        self.last: FrameMetrics | None = None  # the metrics of the newest frame written
        self.written_at: list[float] = []  # when each frame was in the file (perf_counter)
        self._queue: queue.Queue = queue.Queue()  # frames taken, not yet written
        self._free: queue.Queue = queue.Queue()  # buffer sets written and free again
        self._buffer_sets = 0
        self._error: BaseException | None = None  # a failure not yet raised to the solver
        self._failed = False  # once a frame failed, none after it is written
        self._thread = threading.Thread(target=self._work, name="pbf-frame-writer",
                                        daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def _work(self) -> None:
        while True:
            frame = self._queue.get()
            try:
                if frame is None:
                    return
                if not self._failed:
                    self.last = write_frame(frame, self.writer)
                    self.written_at.append(time.perf_counter())
            except BaseException as exc:  # handed to the solver's thread
                self._failed, self._error = True, exc
            finally:
                if frame is not None:
                    self._free.put(frame.buffers)
                self._queue.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _buffers(self, sim: Simulation) -> FrameBuffers:
        """A free set of host buffers: a new one while fewer than ``depth`` exist, else the
        next one the writer frees."""
        try:
            return self._free.get_nowait()
        except queue.Empty:
            pass
        if self._buffer_sets < self.depth:
            self._buffer_sets += 1
            return sim.backend.frame_buffers()
        return self._free.get()

    def reserve(self, sim: Simulation) -> None:
        """Make every buffer set now, before the first step (page-locked host memory on a
        GPU takes its time to allocate: set-up, not stepping)."""
        while self._buffer_sets < self.depth:
            self._buffer_sets += 1
            self._free.put(sim.backend.frame_buffers())

    def _sized(self, buffers: FrameBuffers, sim: Simulation) -> FrameBuffers:
        """``buffers``, or a new set in their place where the particle count changed since
        they were made (emitters, sinks)."""
        if len(buffers.density) == sim.backend.n:
            return buffers
        return sim.backend.frame_buffers()

    def take(self, sim: Simulation) -> None:
        """Export the solver's current frame and queue it for writing (waits while every
        buffer set is in use); raises an earlier frame's failure."""
        self._raise()
        buffers = self._buffers(sim)
        if sim.inflow is not None:
            buffers = self._sized(buffers, sim)
        self._raise()
        self._queue.put(take_frame(sim, buffers))

    def drain(self) -> None:
        """Wait until every queued frame is written; raises a failure of one of them."""
        self._queue.join()
        self._raise()

    def __exit__(self, exc_type, exc, tb):
        self._queue.put(None)
        self._thread.join()
        if exc_type is None:
            self._raise()
        return False
