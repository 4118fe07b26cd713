"""Running a scene into a trajectory file: the API under ``pbf run``."""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .emitters import CPU_BYTES_PER_PARTICLE, GPU_BYTES_PER_PARTICLE, estimate_particle_count
from .errors import InputError, RunError
from .metrics import FrameMetrics
from .params import SimParams
from .scene import Scene
from .simulation import Simulation
from .trajectory import TrajectoryWriter


@dataclass(frozen=True)
class RunSummary:
    """What a finished run did."""

    path: Path
    frames: int
    steps: int
    n_particles: int
    wall_time: float
    backend: str
    device: str
    backend_reason: str
    final: FrameMetrics

    @property
    def ms_per_step(self) -> float:
        return 1e3 * self.wall_time / max(1, self.steps)


def output_path(scene: Scene, output: str | Path | None = None) -> Path:
    """-o if given, else ``output.path``, else the scene's name + .h5 in the current folder."""
    chosen = output or scene.get("output.path") or f"{scene.name}.h5"
    return Path(chosen)


def check_output_path(path: Path, overwrite: bool) -> Path:
    """Refuse, before any work, an output the run could not write or would clobber."""
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
    try:  # a real probe: os.access says yes to root even on a read-only file system
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise InputError(f"output {str(path)!r}: folder {str(folder)!r} is not writable "
                         f"({exc.strerror or exc})") from None
    if path.is_dir():
        raise InputError(f"output {str(path)!r} is a folder; give a file name such as out.h5")
    if path.exists() and not overwrite:
        raise InputError(f"output {str(path)!r} exists; pass --overwrite to replace it")
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"output {str(path)!r} exists and is not writable")
    return path


def explain(scene: Scene, backend: str | None = None) -> str:
    """The resolved scene in words: particle count, h, mass, dt, memory, stages."""
    from .backends import resolve_backend_name
    from .emitters import initial_particles

    params = SimParams.from_scene(scene)
    name, reason = resolve_backend_name(backend or scene.get("simulation.backend"))
    count = len(initial_particles(scene, params, name)[0])
    per_particle = CPU_BYTES_PER_PARTICLE if name == "cpu" else GPU_BYTES_PER_PARTICLE
    total_steps = params.steps_per_frame * params.n_frames
    lines = [
        f"scene        {scene.source}",
        f"backend      {name} ({reason})",
        f"precision    {params.precision}",
        f"particles    {count:,} (lattice estimate {estimate_particle_count(scene):,})",
        f"spacing      {params.spacing:g} m, h = {params.h:g} m, mass = {params.mass:.6g} kg",
        f"rest density {params.rest_density:g} kg/m^3, relaxation epsilon = {params.relaxation:.4g} 1/m^2 "
        f"({params.relaxation / params.resting_gradient_sum:g} of D0 = {params.resting_gradient_sum:.4g})",
        f"time step    {params.dt:g} s ({params.substeps} substep(s) of dt), "
        f"{params.iterations} iteration(s)",
        f"frames       {params.n_frames} + initial, every {params.steps_per_frame} step(s) "
        f"= {params.frame_dt:g} s; {total_steps} steps, {total_steps * params.dt:g} s simulated",
        f"grid         {params.grid_dims[0]} x {params.grid_dims[1]} x {params.grid_dims[2]} "
        f"cells of {params.h:g} m",
        f"memory       about {count * per_particle / 2**20:.1f} MiB ({per_particle} B/particle)",
        f"obstacles    {len(params.obstacles)}",
        "stages       " + "\n             ".join(params.stages()),
    ]
    return "\n".join(lines)


def run_scene(scene: Scene, output: str | Path | None = None, *, overwrite: bool = False,
              backend: str | None = None, progress: bool = False) -> RunSummary:
    """Simulate ``scene`` and stream its trajectory to ``output`` (see :func:`output_path`)."""
    path = check_output_path(output_path(scene, output), overwrite)
    sim = Simulation(scene, backend=backend)
    params = sim.params
    total_steps = params.steps_per_frame * params.n_frames
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=total_steps, unit="step", dynamic_ncols=True,
                   desc=f"{sim.n_particles:,} particles ({sim.backend_name})")
    start = time.perf_counter()
    final: FrameMetrics
    with TrajectoryWriter(path, scene=scene, params=params, n_particles=sim.n_particles,
                          backend=sim.backend_name, device=sim.backend.device,
                          overwrite=overwrite) as writer:
        final = _write_frame(sim, writer)
        try:
            for _ in range(params.n_frames):
                sim.advance_frame()
                final = _write_frame(sim, writer)
                if bar is not None:
                    bar.update(params.steps_per_frame)
                    bar.set_postfix(density_err=f"{100 * final.avg_density_error:.2f}%",
                                    refresh=False)
        finally:
            if bar is not None:
                bar.close()
    return RunSummary(path=path, frames=writer.frames, steps=sim.step_count,
                      n_particles=sim.n_particles, wall_time=time.perf_counter() - start,
                      backend=sim.backend_name, device=sim.backend.device,
                      backend_reason=sim.backend_reason, final=final)


def _write_frame(sim: Simulation, writer: TrajectoryWriter) -> FrameMetrics:
    x, v = sim.state()
    density = sim.backend.frame_density()
    if not (np.isfinite(x).all() and np.isfinite(v).all()):
        raise RunError(f"step {sim.step_count}: NaN or Inf in the particle state; likely cause: "
                       "dt too large for the speeds reached, or relaxation too small")
    metrics = sim.metrics(density=density, state=(x, v))
    writer.write_frame(x, v, density, metrics)
    return metrics


def format_summary(summary: RunSummary) -> str:
    f = summary.final
    return (f"wrote {summary.frames} frames of {summary.n_particles:,} particles to "
            f"{summary.path} in {summary.wall_time:.1f} s ({summary.ms_per_step:.2f} ms/step, "
            f"{summary.backend} on {summary.device}); final density error avg "
            f"{100 * f.avg_density_error:.2f} % max {100 * f.max_density_error:.2f} %")
