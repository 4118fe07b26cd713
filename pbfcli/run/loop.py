"""A run from its checks to its summary: :func:`run_scene`, the API under ``pbf run``."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from ..params import SimParams
from ..scene import Scene
from ..simulation import Simulation
from ..trajectory import OutputLock, TrajectoryWriter
from .checks import RunPlan, check_run, warn
from .frames import FramePipeline
from .out_of_memory import advance_frame, build_simulation, queue_frame
from .output import check_output_folder, output_path
from .resume import ResumeState, dropped_note, resume_state
from .summary import RunSummary, summarize


def run_scene(scene: Scene, output: str | Path | None = None, **options) -> RunSummary:
    """Simulate ``scene`` and stream its trajectory to ``output`` (see :func:`output_path`).

    With ``resume``, an existing trajectory of the same scene is continued from its last complete
    frame, giving the file an uninterrupted run gives (a missing file, with a warning, or one
    without a complete frame, is started afresh; a complete one is left as it is, not one byte
    changed). Every failure mid-run is a :class:`RunError` naming the step and the
    likely cause; the complete frames stay readable and the file is marked interrupted. What
    makes the run's numbers worth less (:func:`run_warnings`) goes to ``on_warning(line)`` before
    the first step, or to Python's warnings as a :class:`RunWarning`.

    ``stop`` (a :class:`threading.Event`, or anything with ``is_set()``) asks the run to stop:
    once it is set, the run ends at the next frame boundary as Ctrl-C ends it, with
    KeyboardInterrupt, the file marked interrupted and resumable. Installs no signal handler:
    a program that owns its process (``pbf run`` does, for SIGTERM) sets ``stop`` from its own.

    Options: ``overwrite``, ``backend``, ``progress``, ``resume``, ``stop``, ``on_warning``,
    ``started`` (a :func:`time.perf_counter` time the summary's start-up and first frame count
    from: ``pbf run`` gives :func:`process_started`; by default, this call). The run holds its
    output's :class:`~.trajectory.OutputLock` from start to end: a second run against the same
    file, with ``--overwrite`` or ``--resume`` or neither, is refused.
    """
    options.setdefault("started", time.perf_counter())
    path = output_path(scene, output)
    check_output_folder(path)
    with OutputLock(path):
        return _run_locked(scene, output, **options)


def _run_locked(scene: Scene, output: str | Path | None, *, overwrite: bool = False,
                backend: str | None = None, progress: bool = False, resume: bool = False,
                stop: threading.Event | None = None, on_warning=None,
                started: float | None = None) -> RunSummary:
    """:func:`run_scene` holding its output's lock: the checks, the simulation (at the state
    a resume continues from), the frames streamed to the file, the summary."""
    started = time.perf_counter() if started is None else started
    plan = check_run(scene, output, overwrite=overwrite, backend=backend, resume=resume)
    resumed = _resumed_state(plan, on_warning)
    sim = build_simulation(scene, backend, plan.setup)
    for warning in plan.warnings:  # the scene runs: now say what it is worth
        warn(on_warning, warning)
    params = sim.params  # the run's parameters as built (a resumed state may refit dt)
    frames_total = params.n_frames + 1  # frame 0 is the initial state
    if resumed is not None:
        resumed.restore(sim)
        if plan.finished and resumed.frames >= frames_total:  # nothing to run: the file stays
            return summarize(scene, plan.path, sim, sim.metrics(), started, on_warning,
                             already_complete=True)
    _check_stop(stop)  # asked to stop while setting up: nothing written yet
    bar = _ProgressBar(sim, params) if progress else None
    writer = _open_writer(scene, plan, sim, params, resumed, frames_total)
    frames_before, steps_before = writer.frames, sim.step_count
    with writer, FramePipeline(writer) as frames:
        try:
            first_step = _stream_frames(sim, frames, frames_total, stop, on_warning, bar)
        finally:
            if bar is not None:
                bar.close()
        final = frames.last
    already_complete = final is None  # resumed a file that held every frame
    if already_complete:
        final = sim.metrics()
    if first_step is None:  # no step ran
        times = dict(stepping_time=0.0, startup_time=None, first_frame_time=None)
    else:  # the first frame a step made follows frame 0 where this call wrote that
        first_stepped_frame = 1 if frames_before == 0 else 0
        times = dict(stepping_time=frames.written_at[-1] - first_step,
                     startup_time=first_step - started,
                     first_frame_time=frames.written_at[first_stepped_frame] - started)
    return summarize(scene, plan.path, sim, final, started, on_warning,
                     already_complete=already_complete,
                     frames_written=writer.frames - frames_before,
                     steps_run=sim.step_count - steps_before, **times)


def _resumed_state(plan: RunPlan, on_warning) -> ResumeState | None:
    """The state a ``--resume`` continues from, None for a run from frame 0; first says where
    the file's last counted frame is written again."""
    if plan.resume_point is None:
        return None
    note = dropped_note(plan.path, plan.resume_point)
    if note:
        warn(on_warning, note)
    return resume_state(plan.path, plan.resume_point)


def _open_writer(scene: Scene, plan: RunPlan, sim: Simulation, params: SimParams,
                 resumed: ResumeState | None, frames_total: int) -> TrajectoryWriter:
    """The trajectory's writer: a new file, or the resumed one reopened after the frames it
    keeps (at most ``frames_total``)."""
    common = dict(scene=scene, params=params, n_particles=sim.n_particles,
                  backend=sim.backend_name, device=sim.backend.device,
                  capacity=sim.capacity if sim.inflow is not None else None)
    if resumed is None:
        return TrajectoryWriter(plan.path, overwrite=plan.overwrite,
                                frames_expected=frames_total, **common)
    return TrajectoryWriter.reopen(plan.path, min(resumed.frames, frames_total), **common)


def _stream_frames(sim: Simulation, frames: FramePipeline, frames_total: int, stop,
                   on_warning, bar: _ProgressBar | None) -> float | None:
    """Queue frame 0 where the file holds none, then step and queue frames until the file
    holds ``frames_total``, and wait until every one is written. Returns when the first step
    began (:func:`time.perf_counter`), None where no step ran."""
    submitted = frames.writer.frames
    if submitted == 0:
        queue_frame(frames, sim)
        submitted = 1
    if submitted < frames_total:
        frames.reserve(sim)
    first_step = None
    while submitted < frames_total:
        _check_stop(stop)
        if first_step is None:
            first_step = time.perf_counter()
        try:
            advance_frame(sim)
        except Exception:  # a frame already queued may have failed first (NaN)
            frames.drain()
            raise
        if sim.inflow is not None:  # an emitter held back: capacity, a full tank
            for line in sim.inflow.take_messages():
                warn(on_warning, line)
        _check_stop(stop)
        queue_frame(frames, sim)  # waits while every buffer set is in use
        submitted += 1
        if bar is not None:
            bar.frame_queued(frames)
    frames.drain()
    return first_step


class _ProgressBar:
    """``progress``'s bar (tqdm): the steps run, and the density error of the newest frame
    written."""

    def __init__(self, sim: Simulation, params: SimParams):
        from tqdm import tqdm

        self.steps_per_frame = params.steps_per_frame
        self.bar = tqdm(total=params.steps_per_frame * params.n_frames, unit="step",
                        dynamic_ncols=True, initial=sim.step_count,
                        desc=f"{sim.n_particles:,} particles ({sim.backend_name})")

    def frame_queued(self, frames: FramePipeline) -> None:
        self.bar.update(self.steps_per_frame)
        if frames.last is not None:
            self.bar.set_postfix(refresh=False,
                                 density_err=f"{100 * frames.last.avg_density_error:.2f}%")

    def close(self) -> None:
        self.bar.close()


def _check_stop(stop) -> None:
    """Stop (as an interrupt: the writer marks the file) once ``stop`` is set; the stop's
    ``reason``, if it has one, becomes the file's message (``interrupted (SIGTERM)``)."""
    if stop is not None and stop.is_set():
        raise KeyboardInterrupt(getattr(stop, "reason", "interrupted (stop requested)"))
