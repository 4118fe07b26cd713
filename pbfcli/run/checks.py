"""The checks before a run's first step (``pbf validate`` is these), and the warnings that say
what makes a run's numbers worth less."""

from __future__ import annotations

import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..backends import check_backend, gpu_fallback_warning
from ..errors import InputError
from ..files import refuse_link
from ..inflow import inlets
from ..params import SimParams
from ..scene import Scene
from ..simulation import Setup, prepare
from ..trajectory import ResumePoint
from .output import check_output_folder, check_output_path, output_path
from .resume import check_same_run, recover


class RunWarning(UserWarning):
    """A run whose settings cannot be accurate (see :func:`run_warnings`)."""


_PACKAGE = __name__.rpartition(".")[0] + "."  # "pbfcli.run."


def warn(on_warning, line: str) -> None:
    """Give a warning to ``on_warning(line)``, or without one to Python's warnings as a
    :class:`RunWarning` of the first caller outside this package (the caller of run_scene)."""
    if on_warning is not None:
        on_warning(line)
        return
    frame, level = sys._getframe(1), 2
    while frame.f_back is not None and frame.f_globals.get("__name__", "").startswith(_PACKAGE):
        frame, level = frame.f_back, level + 1
    warnings.warn(line, RunWarning, stacklevel=level)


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
        point, finished = recover(scene, path)
    elif resume:
        notes.append(f"--resume: {str(path)!r} does not exist; starting a new run")
    if point is None or point.frames == 0:  # a file without a complete frame starts afresh
        overwrite = overwrite or point is not None
        check_output_path(path, overwrite)
    setup = prepare(scene, backend)
    check_backend(setup.backend_name, setup.params, setup.n_particles, setup.capacity)
    if point is not None and point.frames:
        check_same_run(path, setup)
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
