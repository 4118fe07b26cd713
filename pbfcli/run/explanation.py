"""``pbf run --explain``: the resolved scene in words, before anything runs."""

from __future__ import annotations

import math
import time

from ..backends import kernel_device, resolve_backend_name
from ..inflow import emitted_capacity, inlets
from ..lattice import estimate_particle_count, initial_particles
from ..memory import HOST_BYTES_PER_PARTICLE
from ..params import SimParams
from ..scene import Scene


def explain(scene: Scene, backend: str | None = None, started: float | None = None) -> str:
    """The resolved scene in words: particle count, h, mass, dt, memory, stages; with
    ``started`` (a :func:`time.perf_counter` time, :func:`process_started` for ``pbf run``),
    the seconds from it to this report."""
    params = SimParams.from_scene(scene)
    name, reason = resolve_backend_name(backend or scene.get("simulation.backend"), params)
    count = len(initial_particles(scene, params, name)[0])
    capacity = None
    if name != "gpu":
        per_particle = HOST_BYTES_PER_PARTICLE[name]
        memory = f"about {count * per_particle / 2**20:.1f} MiB ({per_particle} B/particle)"
    else:  # the GPU backend's own allocation plan (no CuPy import needed)
        from ..backends.gpu_backend import bytes_needed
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
    from ..backends.gpu_backend import largest_count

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
