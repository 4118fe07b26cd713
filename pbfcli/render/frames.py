"""Reading a trajectory for drawing: opening it (a live run's too), the caption, the playback
rate, and each frame's surface with its colour field."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError
from .coloring import FIELD_SOURCE, Coloring, speed

if TYPE_CHECKING:  # h5py loads when a trajectory is opened, not with the scene's size checks
    from ..trajectory import Trajectory


def open_trajectory(path: Path) -> Trajectory:
    """Open for reading; a file that a live run holds locked is opened without HDF5's lock."""
    from ..trajectory import Trajectory

    try:
        return Trajectory(path)
    except InputError as exc:
        if "unable to lock" not in str(exc).lower():
            raise
        return Trajectory(path, locking=False)


def scene_source(traj: Trajectory) -> str:
    """The path of the scene file the run read ("" where it was not a file)."""
    return str(traj.attrs.get("scene_source", "") or "")


def caption(traj: Trajectory, path: Path) -> str:
    """The scene's name and its particle count: "dam_break · 12,000 particles"."""
    source = scene_source(traj)
    name = Path(source).stem if source and not source.startswith("<") else path.stem
    if not traj.varying:
        return f"{name} \u00b7 {traj.n_particles:,} particles"
    return f"{name} \u00b7 up to {int(traj.counts.max()) if traj.n_frames else 0:,} particles"


def default_fps(traj: Trajectory, frames: range) -> float:
    """Real-time playback: the trajectory's frames per simulated second over the step taken."""
    times = traj.times
    if len(times) >= 2 and times[-1] > times[0]:
        rate = (len(times) - 1) / float(times[-1] - times[0])
    else:
        rate = float(traj.scene.get("output", {}).get("fps", 30.0))
    return float(min(60.0, max(1.0, round(rate / abs(frames.step), 3))))


def frame_surface(traj: Trajectory, k: int, positions, params, coloring: Coloring):
    """Frame k's surface, with the colour field interpolated onto it under its own name."""
    from ..surface import domain_of, reconstruct

    source = FIELD_SOURCE.get(coloring.name)
    data = {source: traj.field(source, k)} if source else None
    mesh = reconstruct(positions, params, domain=domain_of(traj.scene), point_data=data)
    if coloring.name == "speed" and "velocity" in mesh.point_data:
        mesh.point_data["speed"] = speed(mesh.point_data["velocity"])
    return mesh
