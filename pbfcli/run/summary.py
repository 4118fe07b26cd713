"""What a finished run did: :class:`RunSummary`, made from the file the run left, and its
summary line."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import plural
from ..metrics import FrameMetrics
from ..scene import Scene
from ..simulation import Simulation
from ..trajectory import Trajectory
from .checks import accuracy_warning, warn
from .frames import SPEED_LIMIT_WARN_FRACTION


@dataclass(frozen=True)
class RunSummary:
    """What a finished run did. ``frames`` and ``steps`` are the file's (a resumed run's
    included); ``frames_written`` and ``steps_run`` this call's, over ``stepping_time``."""

    path: Path
    frames: int
    steps: int
    n_particles: int
    wall_time: float  # this call, from its start (or ``started``) to its end
    backend: str
    device: str
    backend_reason: str
    final: FrameMetrics
    mean_density_error: float = 0.0  # the frames' average density error, averaged over the run
    accuracy_warning: str | None = None  # set when mean_density_error is above the scene's limit
    already_complete: bool = False  # a --resume of a file that held every frame: nothing run
    frames_written: int = 0  # frames this call wrote
    steps_run: int = 0  # steps this call ran
    stepping_time: float = 0.0  # s from this call's first step to its last frame in the file
    startup_time: float | None = None  # s from the start (``started``) to the first step
    first_frame_time: float | None = None  # s from the start to the first frame a step made

    @property
    def ms_per_step(self) -> float:
        """The stepping rate of this call: its steps (frames included) over ``stepping_time``,
        start-up left out."""
        return 1e3 * self.stepping_time / max(1, self.steps_run)

    @property
    def resumed(self) -> bool:
        return self.frames_written < self.frames


def process_started() -> float:
    """When this process started, on the :func:`time.perf_counter` clock (Linux: its start
    time in ``/proc/self/stat``, to the kernel's clock tick; elsewhere: now)."""
    now = time.perf_counter()
    try:
        with open("/proc/self/stat", "rb") as fh:  # the name (field 2) may hold spaces: after ')'
            start_ticks = int(fh.read().rsplit(b")", 1)[1].split()[19])
        with open("/proc/uptime", "rb") as fh:
            uptime = float(fh.read().split()[0])
        age = uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return now
    return now - max(0.0, age)


def summarize(scene: Scene, path: Path, sim: Simulation, final: FrameMetrics, started: float,
              on_warning, **work) -> RunSummary:
    """The :class:`RunSummary` of a run over the file it left at ``path``; ``work`` is what
    this call itself did (the fields of RunSummary after ``already_complete``)."""
    with Trajectory(path) as traj:
        metrics, counts = traj.metrics(), traj.counts
    errors = metrics["avg_density_error"]
    mean_error = float(np.mean(errors)) if len(errors) else 0.0
    held = metrics["at_speed_limit"] / np.maximum(1, counts)
    if work.get("frames_written") and len(held) and held.max() > SPEED_LIMIT_WARN_FRACTION:
        worst = int(np.argmax(held))
        warn(on_warning, f"the speed limiter held {100 * held[worst]:.2g} % of the particles at "
                         f"one smoothing radius per step (frame {worst}; "
                         f"{int(np.count_nonzero(held > SPEED_LIMIT_WARN_FRACTION))} frame(s) "
                         f"above {100 * SPEED_LIMIT_WARN_FRACTION:g} %): their speeds are the "
                         "limit's, not the flow's; dt is too large for the flow (a smaller "
                         "simulation.dt, more simulation.substeps or dt = \"auto\"), or a term "
                         "blows up (physics.vorticity.epsilon, physics.viscosity.xsph)")
    return RunSummary(path=path, frames=len(errors), steps=sim.step_count,
                      n_particles=sim.n_particles, wall_time=time.perf_counter() - started,
                      backend=sim.backend_name, device=sim.backend.device,
                      backend_reason=sim.backend_reason, final=final,
                      mean_density_error=mean_error,
                      accuracy_warning=accuracy_warning(scene, mean_error), **work)


def format_summary(summary: RunSummary) -> str:
    """The run's summary line: what this run wrote and its stepping rate, the file's total
    where it resumed one, its start-up and first frame, the density error. The accuracy warning
    (``summary.accuracy_warning``) is the caller's to give, as the run's other warnings are."""
    f = summary.final
    particles = plural(summary.n_particles, "particle")
    if summary.already_complete:
        return (f"{summary.path} is already complete ({plural(summary.frames, 'frame')} of "
                f"{particles}); nothing to resume")
    first = summary.frames - summary.frames_written  # the first frame this run wrote
    which = f" ({first} to {summary.frames - 1})" if summary.resumed else ""
    text = (f"wrote {plural(summary.frames_written, 'frame')}{which} of {particles} "
            f"to {summary.path}: {plural(summary.steps_run, 'step')} in "
            f"{summary.stepping_time:.2f} s ({summary.ms_per_step:.2f} ms/step, "
            f"{summary.backend} on {summary.device})")
    if summary.resumed:
        text += (f"; the file holds {plural(summary.frames, 'frame')}, "
                 f"{plural(summary.steps, 'step')}")
    if summary.startup_time is not None:
        text += (f"; start-up {summary.startup_time:.2f} s, first frame at "
                 f"{summary.first_frame_time:.2f} s, {summary.wall_time:.2f} s in all")
    text += (f"; density error avg {100 * f.avg_density_error:.2f} % max "
             f"{100 * f.max_density_error:.2f} % at the end, avg "
             f"{100 * summary.mean_density_error:.2f} % over the run")
    return text
