"""Running a scene into a trajectory file: the API under ``pbf run``."""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError, PbfError, RunError, plural
from .lattice import estimate_particle_count
from .memory import HOST_BYTES_PER_PARTICLE
from .backends.base import FrameBuffers
from .metrics import FRAME_SUMS, FrameMetrics, metrics_from_sums, reduce_sums
from .params import SimParams
from .scene import Scene
from .simulation import Setup, Simulation, prepare
from .backends import check_backend
from .files import refuse_link
from .trajectory import (IsolationFailed, OutputLock, ResumePoint, Trajectory, TrajectoryWriter,
                         isolated, writer_alive)
from .trajectory import repair
from .trajectory.writer import failure_cause


class RunWarning(UserWarning):
    """A run whose settings cannot be accurate (see :func:`run_warnings`)."""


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


def output_path(scene: Scene, output: str | Path | None = None) -> Path:
    """-o if given, else ``output.path``, else the scene's name + .h5 in the current folder.

    ``-o`` and ``--set output.path=...`` are the user's own choice and may name any file. An
    ``output.path`` written inside the scene file is content (scenes get shared): it must be a
    relative path without ``..``, and it is taken relative to the current folder, never to the
    scene's folder, so a scene cannot make pbf write outside where it is run.
    """
    if output:
        return _trajectory_suffix(_no_nul(Path(output), "-o"), "-o")
    chosen = scene.get("output.path")
    if chosen:
        from_user = any(o.split("=", 1)[0].strip() == "output.path" for o in scene.overrides)
        path = _trajectory_suffix(_no_nul(Path(chosen), "output.path"), "output.path")
        if not from_user:
            inside_current_folder(path, f"output.path = {chosen!r}", "pass -o to write "
                                  "elsewhere")
        return path
    return Path(f"{scene.name}.h5")


#: the suffixes of a trajectory file (HDF5; .vtkhdf is the one ParaView gives VTKHDF)
TRAJECTORY_SUFFIXES = (".h5", ".hdf5", ".hdf", ".vtkhdf")


def _trajectory_suffix(path: Path, what: str) -> Path:
    if path.suffix.lower() not in TRAJECTORY_SUFFIXES:
        shown = repr(path.suffix) if path.suffix else "no suffix"
        raise InputError(f"{what} {str(path)!r}: {shown} is not an HDF5 trajectory's suffix; "
                         f"use {', '.join(TRAJECTORY_SUFFIXES)}")
    return path


def _no_nul(path: Path, what: str) -> Path:
    if "\0" in str(path):
        raise InputError(f"{what} {str(path)!r}: a path may not hold a NUL byte")
    return path


def inside_current_folder(path: Path, what: str, hint: str) -> Path:
    """Refuse a path, named by a file's content (a scene, a sweep), that leads outside the
    current folder: absolute, through '..', or through a symbolic link that points away."""
    here = Path.cwd().resolve()
    if path.is_absolute() or ".." in path.parts or here not in (here / path).resolve().parents:
        raise InputError(f"{what}: a file may only name a path inside the current folder (no "
                         f"absolute path, no '..', no link out of it); {hint}")
    return path


def check_output_path(path: Path, overwrite: bool) -> Path:
    """Refuse, before any work, an output the run could not write or would clobber."""
    check_output_folder(path)
    if path.is_dir():
        raise InputError(f"output {str(path)!r} is a folder; give a file name such as out.h5")
    if path.exists() and not overwrite:
        raise InputError(f"output {str(path)!r} exists; pass --overwrite to replace it")
    refuse_link(path)  # --overwrite replaces this file, never the one a link points to
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"output {str(path)!r} exists and is not writable")
    return path


def check_output_folder(path: Path) -> None:
    """Refuse an output whose folder is missing or not writable."""
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
    try:  # a real probe: os.access says yes to root even on a read-only file system
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise InputError(f"output {str(path)!r}: folder {str(folder)!r} is not writable "
                         f"({exc.strerror or exc})") from None


def particle_count(scene: Scene, backend: str | None = None) -> int:
    """The particles of the run's first frame on the backend that would run it (obstacles
    and sinks have taken theirs), as :func:`check_run` counts them."""
    return prepare(scene, backend).n_particles


@dataclass(frozen=True)
class RunPlan:
    """What the checks before a run's first step settled (:func:`check_run`)."""

    path: Path  # the trajectory file
    overwrite: bool  # whether the file is written afresh over one that exists
    resume_point: ResumePoint | None  # where a --resume continues an existing file
    finished: bool  # the file to resume is complete: nothing to run, the file left as it is
    setup: Setup  # the backend and the initial particles
    warnings: tuple[str, ...]  # what makes the run's numbers worth less (run_warnings)

    @property
    def n_particles(self) -> int:
        return self.setup.n_particles


def check_run(scene: Scene, output: str | Path | None = None, *, overwrite: bool = False,
              backend: str | None = None, resume: bool = False) -> RunPlan:
    """Every check :func:`run_scene` makes before its first step, in its order, without
    simulating: the output path and file (with ``resume``, the file to continue), the backend,
    the initial particles, the backend's limits. A refusal is the :class:`InputError`
    the run gives. ``pbf validate`` is this; ``run_scene`` calls it holding the output's lock.
    """
    if resume and overwrite:
        raise InputError("--resume and --overwrite exclude each other")
    path = output_path(scene, output)
    check_output_folder(path)
    refuse_link(path)  # --resume writes into the file itself, never into one a link points to
    point, finished, notes = None, False, []
    if resume and path.exists():
        point, finished = _recover(scene, path)
    elif resume:
        notes.append(f"--resume: {str(path)!r} does not exist; starting a new run")
    if point is None or point.frames == 0:  # a file without a complete frame starts afresh
        overwrite = overwrite or point is not None
        check_output_path(path, overwrite)
    setup = prepare(scene, backend)
    check_backend(setup.backend_name, setup.params, setup.n_particles, setup.capacity)
    if point is not None and point.frames:
        _check_same_run(path, setup)
    return RunPlan(path=path, overwrite=overwrite, resume_point=point, finished=finished,
                   setup=setup, warnings=(*notes, *run_warnings(scene, backend)))


def expected_speed(scene: Scene, params: SimParams) -> float:
    """An upper estimate of the fastest speed the run reaches, m/s.

    Energy: a particle starting at speed v0 and falling the whole height it can fall in the
    tank (from the fluid's highest point to the domain's lowest, along gravity) reaches
    sqrt(v0^2 + 2 g H); it cannot exceed v0 + g T in the run's simulated time T either.
    """
    g = np.asarray(params.gravity, dtype=np.float64)
    g_norm = float(np.linalg.norm(g))
    v0, near = 0.0, math.inf  # fastest initial speed; the fluid's least depth along gravity
    down = g / g_norm if g_norm else np.zeros(3)
    for block in scene.get("fluid.block") or []:
        v0 = max(v0, float(np.linalg.norm(block["velocity"])))
        corners = np.array(np.meshgrid(*zip(block["min"], block["max"]))).reshape(3, -1).T
        near = min(near, float((corners @ down).min()))
    for ball in scene.get("fluid.sphere") or []:
        v0 = max(v0, float(np.linalg.norm(ball["velocity"])))
        near = min(near, float(np.asarray(ball["center"]) @ down) - ball["radius"])
    if params.emitters:  # inflow: as fast as the fastest inlet, from as high as the highest
        from .inflow import inlets
        for inlet in inlets(params):
            v0 = max(v0, inlet.speed)
            near = min(near, float((inlet.center + np.asarray(params.origin)) @ down))
    lo, hi = scene.get("domain.min"), scene.get("domain.max")
    domain = np.array(np.meshgrid(*zip(lo, hi))).reshape(3, -1).T
    drop = max(0.0, float((domain @ down).max()) - near) if math.isfinite(near) else 0.0
    duration = params.n_frames * params.frame_dt
    return min(math.sqrt(v0 * v0 + 2.0 * g_norm * drop), v0 + g_norm * duration)


def run_warnings(scene: Scene, backend: str | None = None) -> list[str]:
    """What makes a run's numbers worth less, said before it starts (one line each)."""
    from .backends import gpu_fallback_warning

    params = SimParams.from_scene(scene)
    lines = []
    fallback = gpu_fallback_warning(backend or scene.get("simulation.backend"))
    if fallback:
        lines.append(fallback)
    if params.emitters and params.tensile is not None:
        lines.append(
            "physics.tensile with an [[emitter]]: the tensile correction (E5) pulls the layers "
            "of a thin jet together, the emitter then waits for room and emits less than asked "
            "(it warns when it does); a jet keeps its rate without it")
    if params.cfl is None:
        speed = expected_speed(scene, params)
        courant = speed * params.dt / params.h
        if courant > 1.0:
            lines.append(
                f"expected CFL number {courant:.2g} > 1 (fastest expected speed {speed:.3g} m/s "
                f"x step {params.dt:g} s / h {params.h:g} m): particles would cross a smoothing "
                "radius per step and the density error grows; lower simulation.dt, raise "
                "simulation.substeps, or set simulation.dt = \"auto\"")
        fps = scene.get("output.fps")
        if abs(params.frame_dt * fps - 1.0) > 1e-9:
            lines.append(
                f"output.fps = {fps:g} is not a whole number of steps of dt = "
                f"{params.dt * params.substeps:g} s: a frame every {params.steps_per_frame} "
                f"step(s), {1 / params.frame_dt:g} frames/s in the file")
        asked = scene.get("simulation.duration")
        simulated = params.n_frames * params.frame_dt
        if scene.get("simulation.steps") is None and abs(simulated - asked) > 1e-9 * asked:
            lines.append(
                f"simulation.duration = {asked:g} s is not a whole number of frames: the run "
                f"simulates {params.n_frames} frames of {params.frame_dt:g} s = {simulated:g} s")
    lines += _motion_warnings(scene, params)
    return lines


def _reach(obs, params: SimParams) -> float:
    """The farthest an obstacle's surface lies from its rotation centre (a bound; a plane's is
    the domain's diagonal)."""
    centre = np.asarray(obs.motion.center)
    if obs.kind == "sphere":
        return float(np.linalg.norm(np.asarray(obs.a) - centre)) + obs.b[0]
    if obs.kind in ("box", "mesh"):
        lo = np.asarray(obs.a)
        hi = np.asarray(obs.b) if obs.kind == "box" else \
            lo + obs.sdf.spacing * (np.asarray(obs.sdf.dims) - 1)
        corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
        return float(np.linalg.norm(corners - centre, axis=1).max())
    return float(np.linalg.norm(params.domain_size))


def _motion_warnings(scene: Scene, params: SimParams) -> list[str]:
    """A moving obstacle whose surface crosses more than a smoothing radius per step: the fluid
    cannot follow it, and particles it sweeps past are pushed out of it only where they end."""
    lines = []
    listed = scene.get("obstacle") or []
    for i, obs in enumerate(params.obstacles):
        if obs.motion is None:
            continue
        speed = obs.motion.max_speed(_reach(obs, params))
        if speed * params.dt > params.h:
            key = f"obstacle[{i}].motion" if i < len(listed) else "domain.piston.motion"
            lines.append(f"{key}: the surface moves up to {speed:.3g} m/s, more than a smoothing "
                         f"radius per step (h / dt = {params.h / params.dt:.3g} m/s): the fluid "
                         "cannot follow it; lower simulation.dt or raise simulation.substeps")
    return lines


def accuracy_warning(scene: Scene, mean_density_error: float) -> str | None:
    """After the run: the line that says its average density error was high, and what lowers it."""
    limit = scene.get("simulation.density_error_warning") / 100.0
    if not mean_density_error > limit:
        return None
    return (f"the average density error over the run was {100 * mean_density_error:.2f} % "
            f"(above simulation.density_error_warning = {100 * limit:g} %); more "
            "simulation.iterations, more simulation.substeps, a smaller simulation.dt or "
            "dt = \"auto\" lower it")


def explain(scene: Scene, backend: str | None = None, started: float | None = None) -> str:
    """The resolved scene in words: particle count, h, mass, dt, memory, stages; with
    ``started`` (a :func:`time.perf_counter` time, :func:`process_started` for ``pbf run``),
    the seconds from it to this report."""
    from .backends import resolve_backend_name
    from .lattice import initial_particles

    params = SimParams.from_scene(scene)
    name, reason = resolve_backend_name(backend or scene.get("simulation.backend"), params)
    count = len(initial_particles(scene, params, name)[0])
    capacity = None
    if name != "gpu":
        per_particle = HOST_BYTES_PER_PARTICLE[name]
        memory = f"about {count * per_particle / 2**20:.1f} MiB ({per_particle} B/particle)"
    else:  # the GPU backend's own allocation plan (no CuPy import needed)
        from .backends.cupy_backend import bytes_needed
        need, with_frames = bytes_needed(params, count), bytes_needed(params, count, frames=True)
        memory = (f"about {with_frames / 2**20:.1f} MiB on the GPU "
                  f"({with_frames / max(1, count):.0f} B/particle; "
                  f"{need / max(1, count):.0f} B/particle without frames, as `pbf bench`)")
        capacity = _card_capacity(params)
    lines = [
        f"scene        {scene.source}",
        f"backend      {name} ({reason})",
        f"precision    {params.precision}",
        f"particles    {count:,} (lattice estimate {estimate_particle_count(scene):,})",
        f"spacing      {params.spacing:g} m, h = {params.h:g} m, mass = {params.mass:.6g} kg",
        f"rest density {params.rest_density:g} kg/m^3, relaxation epsilon = {params.relaxation:.4g} 1/m^2 "
        f"({params.relaxation / params.resting_gradient_sum:g} of D0 = {params.resting_gradient_sum:.4g})",
        f"time step    {_time_step_text(params)}, {params.iterations} iteration(s)",
        f"frames       {_frames_text(params)}",
        f"grid         {params.grid_dims[0]} x {params.grid_dims[1]} x {params.grid_dims[2]} "
        f"cells of {params.h:g} m",
        f"memory       {memory}",
        *([f"card holds   {capacity}"] if capacity else []),
        f"obstacles    {len(params.obstacles)}{_obstacles_text(params)}",
        *_inflow_text(params, count),
        "stages       " + "\n             ".join(params.stages()),
    ]
    if started is not None:
        lines.append(f"start-up     {time.perf_counter() - started:.2f} s to this report (imports, "
                     "scene, initial lattice); a run adds its backend's set-up before the "
                     "first step, and its summary says both")
    return "\n".join(lines)


def _inflow_text(params: SimParams, count: int) -> list[str]:
    """``--explain``'s lines on emitters, sinks and the capacity (none without them)."""
    if not params.varying_count:
        return []
    from .inflow import emitted_capacity, inlets

    declared = "simulation.capacity" if params.capacity is not None else \
        "derived: the initial fluid and the emitters' flow over the run"
    lines = [f"capacity     {emitted_capacity(params, count):,} particles ({declared})"]
    s3 = params.spacing ** 3
    for i, inlet in enumerate(inlets(params)):
        window = f"{inlet.start:g} s to " + ("the end" if math.isinf(inlet.stop)
                                             else f"{inlet.stop:g} s")
        lines.append(f"emitter[{i}]   {inlet.per_layer} particles a layer, {inlet.speed:.4g} "
                     f"m/s, {inlet.speed * inlet.per_layer * s3 / params.spacing:.4g} m^3/s, "
                     f"{window}")
    if params.sinks:
        lines.append(f"sinks        {len(params.sinks)} (particles inside are removed)")
    return lines


def _card_capacity(params: SimParams) -> str | None:
    """The largest particle count of this scene's precision and terms that the present GPU's
    free memory holds, with frames and without; None where no GPU answers."""
    from .backends import kernel_device
    from .backends.cupy_backend import largest_count

    try:
        device = kernel_device()
        free, total = device.memory()
    except Exception:  # noqa: BLE001 (no GPU to ask: the line is left out)
        return None
    return (f"{largest_count(params, free, frames=True):,} particles with frames, "
            f"{largest_count(params, free):,} without ({free / 2**30:.1f} GiB free of "
            f"{total / 2**30:.1f} GiB on {device.name})")


def _obstacles_text(params: SimParams) -> str:
    """What the obstacles are: each kind, a mesh's distance grid, whether it moves."""
    if not params.obstacles:
        return ""
    parts = []
    for obs in params.obstacles:
        text = obs.kind
        if obs.sdf is not None:
            text += " (grid " + "x".join(map(str, obs.sdf.dims)) + f" of {obs.sdf.spacing:.3g} m)"
        if obs.motion is not None:
            text += f", {obs.motion.kind}"
        parts.append(text)
    return ": " + "; ".join(parts)


def _time_step_text(params: SimParams) -> str:
    if params.cfl is not None:
        return (f"auto: CFL {params.cfl:g} (dt = {params.cfl:g} h / v_max, chosen per frame, "
                f"at least {params.substeps} step(s) a frame)")
    return f"{params.dt:g} s ({params.substeps} substep(s) of dt)"


def _frames_text(params: SimParams) -> str:
    simulated = params.n_frames * params.frame_dt
    if params.cfl is not None:
        return (f"{params.n_frames} + initial, every {params.frame_dt:g} s; "
                f"{simulated:g} s simulated")
    total_steps = params.steps_per_frame * params.n_frames
    return (f"{params.n_frames} + initial, every {params.steps_per_frame} step(s) "
            f"= {params.frame_dt:g} s ({1 / params.frame_dt:g} frames/s); {total_steps} steps, "
            f"{simulated:g} s simulated")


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
    started = time.perf_counter() if started is None else started
    plan = check_run(scene, output, overwrite=overwrite, backend=backend, resume=resume)
    path, overwrite = plan.path, plan.overwrite
    start_frame, state = 0, None
    if plan.resume_point is not None:
        start_frame, state = _resume_point(path, plan.resume_point, on_warning)
    sim = _build(scene, backend, plan.setup)
    for warning in plan.warnings:  # the scene runs: now say what it is worth
        _warn(on_warning, warning)
    params = sim.params
    frames_total = params.n_frames + 1  # frame 0 is the initial state
    if state is not None:
        step, x, v, t, solver_state, inflow = state
        sim.set_state(x, v, step, time=t, solver_state=solver_state)
        if sim.inflow is not None:
            sim.inflow.set_state(inflow)
        if plan.finished and start_frame >= frames_total:  # nothing to run: the file stays
            return _summary(scene, path, sim, sim.metrics(), started, on_warning,
                            already_complete=True)
    _check_stop(stop)  # asked to stop while setting up: nothing written yet
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=params.steps_per_frame * params.n_frames, unit="step",
                   dynamic_ncols=True, initial=sim.step_count,
                   desc=f"{sim.n_particles:,} particles ({sim.backend_name})")
    common = dict(scene=scene, params=params, n_particles=sim.n_particles,
                  backend=sim.backend_name, device=sim.backend.device,
                  capacity=sim.capacity if sim.inflow is not None else None)
    if state is not None:
        if start_frame >= frames_total:
            writer = TrajectoryWriter.reopen(path, frames_total, **common)
        else:
            writer = TrajectoryWriter.reopen(path, start_frame, **common)
    else:
        writer = TrajectoryWriter(path, overwrite=overwrite, frames_expected=frames_total,
                                  **common)
    final: FrameMetrics | None = None
    frames_before, steps_before = writer.frames, sim.step_count
    first_step = None  # when this call's first step began (perf_counter)
    with writer, FramePipeline(writer) as frames:
        try:
            submitted = writer.frames
            if submitted == 0:
                _take(frames, sim)
                submitted = 1
            first_stepped_frame = submitted - frames_before  # its index in frames.written_at
            while submitted < frames_total:
                _check_stop(stop)
                if first_step is None:
                    first_step = time.perf_counter()
                try:
                    _advance(sim)
                except Exception:  # a frame already queued may have failed first (NaN)
                    frames.drain()
                    raise
                if sim.inflow is not None:  # an emitter held back: capacity, a full tank
                    for line in sim.inflow.take_messages():
                        _warn(on_warning, line)
                _check_stop(stop)
                _take(frames, sim)  # waits while every buffer set is in use
                submitted += 1
                if bar is not None:
                    bar.update(params.steps_per_frame)
                    if frames.last is not None:
                        bar.set_postfix(refresh=False, density_err=f"{100 * frames.last.avg_density_error:.2f}%")
            frames.drain()
        finally:
            if bar is not None:
                bar.close()
        final = frames.last
    stepped = first_step is not None
    stepping_end = frames.written_at[-1] if stepped else time.perf_counter()
    already_complete = final is None  # resumed a file that held every frame
    if already_complete:
        final = sim.metrics()
    return _summary(scene, path, sim, final, started, on_warning,
                    already_complete=already_complete,
                    frames_written=writer.frames - frames_before,
                    steps_run=sim.step_count - steps_before,
                    stepping_time=stepping_end - first_step if stepped else 0.0,
                    startup_time=first_step - started if stepped else None,
                    first_frame_time=(frames.written_at[first_stepped_frame] - started
                                      if stepped else None))


def _summary(scene: Scene, path: Path, sim: Simulation, final: FrameMetrics, started: float,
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
        _warn(on_warning, f"the speed limiter held {100 * held[worst]:.2g} % of the particles at "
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


def _warn(on_warning, line: str) -> None:
    if on_warning is not None:
        on_warning(line)
    else:
        warnings.warn(line, RunWarning, stacklevel=4)  # the caller of run_scene


def _recover(scene: Scene, path: Path) -> tuple[ResumePoint, bool]:
    """Where the trajectory at ``path`` continues, and whether it is marked complete, checked
    in a helper process first (read only), so that a file whose damage crashes the HDF5
    library or makes it loop is reported, not the crash or the hang of this process, and a
    refused file is left as it was."""
    try:
        return isolated(_check_resumable, scene, path)
    except IsolationFailed as exc:
        raise InputError(f"--resume: {str(path)!r} is damaged past repair ({exc}); pass "
                         "--overwrite (without --resume) to start afresh") from None


def _check_resumable(scene: Scene, path: Path) -> tuple[ResumePoint, bool]:
    """Refuse a trajectory written from another scene, still being written, or damaged where
    a resume would build on it; else where it continues (:meth:`Trajectory.resume_point`) and
    whether it is marked complete."""
    try:
        traj = Trajectory(path)
    except InputError as exc:
        raise InputError(f"--resume: {exc}; pass --overwrite (without --resume) to start "
                         "afresh") from None
    with traj:
        attrs = traj.attrs
        # only a writer known alive is refused: one on another host cannot be told from a job
        # killed there and resubmitted here, the usual way a batch run is resumed
        if traj.status == "running" and writer_alive(attrs, elsewhere=False):
            raise InputError(f"--resume: {str(path)!r} is being written by a run that is still "
                             f"going (pid {attrs.get('writer_pid', '?')} on "
                             f"{attrs.get('writer_host', '?')}); let it finish or stop it first")
        ours = json.loads(scene.resolved_json())
        theirs = traj.scene
        if ours != theirs:
            keys = _differences(ours, theirs)
            shown = ", ".join(keys[:3]) + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")
            raise InputError(f"--resume: {str(path)!r} was written from a different scene "
                             f"(differs in {shown}); give the same scene and --set overrides, or "
                             "another -o")
        try:
            point = traj.resume_point(progress=repair.progress)
        except InputError as exc:
            raise InputError(f"--resume: {exc}; pass --overwrite (without --resume) to start "
                             "afresh") from None
        expected = traj.frames_expected
        finished = traj.status == "complete" and expected is not None and \
            point.frames >= expected
        problem = repair.resume_write_problem(path, point.frames) \
            if point.frames and not finished else None
        if problem:  # refused before anything is written: the file stays as it was
            raise InputError(f"--resume: {str(path)!r}: damaged pbf trajectory (its frames "
                             f"read, but continuing it fails: {problem}); pass --overwrite "
                             "(without --resume) to start afresh")
        return point, finished


def _resume_point(path: Path, point: ResumePoint, on_warning):
    """(complete frames kept, (step, x, v, time) of the last of them) of a checked trajectory."""
    if point.dropped:
        then = (f"continuing from frame {point.frames - 1} and writing frame {point.frames} "
                "again") if point.frames else "starting afresh"
        _warn(on_warning, f"--resume: {str(path)!r}: {point.dropped}; {then}")
    if point.frames == 0:
        return 0, None
    with Trajectory(path) as traj:
        k = point.frames - 1
        return point.frames, (*traj.resume_state(k), float(traj.times[k]), traj.solver_state(k),
                              traj.resume_inflow(k))


def _check_same_run(path: Path, sim: Simulation) -> None:
    with Trajectory(path) as traj:
        attrs = traj.attrs
        if attrs.get("backend") != sim.backend_name:
            raise InputError(f"--resume: {str(path)!r} was written on the {attrs.get('backend')} "
                             f"backend, this run would use {sim.backend_name}; "
                             f"{_backend_advice(attrs.get('backend'), sim)}")
        if traj.capacity != (sim.capacity if sim.inflow is not None else None):
            raise InputError(f"--resume: {str(path)!r} was written with a capacity of "
                             f"{traj.capacity} particles, this run has {sim.capacity}")
        if traj.n_particles != sim.n_particles:
            raise InputError(f"--resume: {str(path)!r} holds {traj.n_particles} particles, the "
                             f"scene gives {sim.n_particles}")


def _backend_advice(written_on, sim: Simulation) -> str:
    """How to continue a file on the backend it was written on."""
    if written_on == "cpu" and sim.backend_name == "numpy" and "Numba" in sim.backend_reason:
        return ("install Numba (pip install numba) to continue it identically on the cpu "
                "backend")
    return f"pass --backend {written_on} to continue it identically"


def _differences(a, b, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                out.append(name)
            else:
                out += _differences(a[key], b[key], name)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and \
            all(isinstance(x, dict) for x in a + b):
        out = []
        for i, (x, y) in enumerate(zip(a, b)):
            out += _differences(x, y, f"{prefix}[{i}]")
        return out
    return [] if a == b else [prefix or "the scene"]


def _is_out_of_memory(exc: BaseException) -> bool:
    if isinstance(exc, MemoryError):  # cupy's OutOfMemoryError is one
        return True
    text = f"{type(exc).__name__} {exc}".lower()
    return "out of memory" in text or "outofmemory" in text or "memoryallocation" in text


def _build(scene: Scene, backend: str | None, setup: Setup) -> Simulation:
    try:
        return Simulation(scene, backend=backend, setup=setup)
    except PbfError:
        raise
    except Exception as exc:
        if _is_out_of_memory(exc):
            raise RunError(f"out of memory setting up the simulation ({type(exc).__name__}); "
                           "likely cause: too many particles for the card; use a larger "
                           "fluid.spacing or --backend cpu") from None
        raise


@contextlib.contextmanager
def _out_of_memory_stops(sim: Simulation, doing: str, advice: str):
    """An out-of-memory error of the solver or its frames becomes a RunError (one line)."""
    try:
        yield
    except PbfError:
        raise
    except Exception as exc:
        if _is_out_of_memory(exc):
            where = "GPU" if sim.backend_name == "gpu" else "host"
            raise RunError(f"step {sim.step_count}: {where} out of memory{doing} "
                           f"({type(exc).__name__}); likely cause: {advice}; complete frames "
                           "are kept") from None
        raise


def _advance(sim: Simulation) -> None:
    """One frame interval of solver steps; a GPU out of memory becomes a RunError."""
    with _out_of_memory_stops(sim, "", "too many particles or neighbours for the card; use a "
                                       "larger fluid.spacing or --backend cpu"):
        sim.advance_frame()


def _take(frames: "FramePipeline", sim: Simulation) -> None:
    """Export the current frame into the pipeline; a GPU out of memory becomes a RunError."""
    with _out_of_memory_stops(sim, " taking a frame", "too many particles for the card with "
                              "frames (`pbf run --explain` says how many fit); use a larger "
                              "fluid.spacing"):
        frames.take(sim)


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


def _check_stop(stop) -> None:
    """Stop (as an interrupt: the writer marks the file) once ``stop`` is set; the stop's
    ``reason``, if it has one, becomes the file's message (``interrupted (SIGTERM)``)."""
    if stop is not None and stop.is_set():
        raise KeyboardInterrupt(getattr(stop, "reason", "interrupted (stop requested)"))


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
