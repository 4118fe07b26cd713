"""How the particles and the surface are coloured: a field (speed, density or none), its label
with units, a range fixed for the whole movie from a sample of frames, and a colour map."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from .steps import nice_ceiling

if TYPE_CHECKING:  # h5py loads when a trajectory is opened, not with the scene's size checks
    from ..trajectory import Trajectory

COLOR_FIELDS = ("speed", "density", "none")
FIELD_SOURCE = {"speed": "velocity", "density": "density"}  # the trajectory field of each
_LABELS = {"speed": "speed (m/s)", "density": "density (kg/m\u00b3)"}
# Sequential "water" map for speed: still water deep blue, fast water foaming white.
SPEED_MAP = ((0.00, (0.03, 0.13, 0.42)), (0.30, (0.07, 0.36, 0.80)),
             (0.60, (0.20, 0.68, 0.95)), (0.85, (0.62, 0.90, 0.98)),
             (1.00, (0.97, 0.99, 1.00)))
# Diverging map for density, white at the rest density: blue below, red above.
DENSITY_MAP = ((0.00, (0.19, 0.30, 0.75)), (0.25, (0.40, 0.60, 0.95)),
               (0.50, (0.93, 0.93, 0.93)), (0.75, (0.96, 0.55, 0.42)),
               (1.00, (0.70, 0.05, 0.15)))


def speed(velocity) -> np.ndarray:
    """|v| of each row of ``velocity`` [N, 3] (float32), [N]."""
    v = np.asarray(velocity, dtype=np.float32)
    return np.sqrt(np.einsum("ij,ij->i", v, v))


@dataclass(frozen=True)
class Coloring:
    """How particles are coloured: a field name, its label with units, a fixed range, a map."""

    name: str                                   # "speed", "density" or "none"
    label: str = ""
    range: tuple[float, float] | None = None
    stops: tuple = ()

    def values(self, traj: Trajectory, k: int) -> np.ndarray | None:
        """The colour field of frame k [N] (float32), or None for a single colour."""
        if self.name == "none":
            return None
        if self.name == "speed":
            return speed(traj.field("velocity", k))
        return np.asarray(traj.field("density", k), dtype=np.float32)

    def table(self, n: int = 256) -> np.ndarray:
        """The map as n RGBA rows of uint8, the stops interpolated linearly."""
        xs = np.array([s[0] for s in self.stops])
        rgb = np.array([s[1] for s in self.stops])
        t = np.linspace(0.0, 1.0, n)
        table = np.stack([np.interp(t, xs, rgb[:, c]) for c in range(3)], axis=1)
        return np.c_[np.round(255 * table), np.full(n, 255)].astype(np.uint8)



def choose_coloring(traj: Trajectory, color_by: str, frames: range) -> Coloring:
    """The colouring for ``color_by`` with a range fixed over the movie (from up to 12 frames)."""
    if color_by not in COLOR_FIELDS:
        raise InputError(f"--color-by {color_by!r}: unknown colour field; allowed: "
                         f"{', '.join(COLOR_FIELDS)}")
    if color_by == "none":
        return Coloring("none")
    source = FIELD_SOURCE[color_by]
    if source not in traj.fields:
        written = ", ".join(traj.fields) or "positions only"
        raise InputError(f"--color-by {color_by}: the trajectory has no {source} field "
                         f"(written: {written}; see output.fields); use --color-by none")
    picks = sorted({frames[int(i)] for i in np.linspace(0, len(frames) - 1, min(12, len(frames)))})
    coloring = Coloring(color_by, _LABELS[color_by])
    samples = [coloring.values(traj, k) for k in picks]
    samples = [s[np.isfinite(s)] for s in samples]
    samples = [s for s in samples if s.size]
    pooled = np.concatenate(samples) if samples else np.zeros(1, dtype=np.float32)
    if color_by == "speed":  # pooled, so a few runaway particles do not wash the colours out
        top = float(np.percentile(pooled, 99.5))
        return Coloring("speed", _LABELS["speed"], (0.0, nice_ceiling(max(top, 1e-3))),
                        SPEED_MAP)
    rho0 = float(traj.scene.get("fluid", {}).get("rest_density", 1000.0))
    dev = float(np.percentile(np.abs(pooled / rho0 - 1.0), 99.0))
    dev = min(max(nice_ceiling(max(dev, 1e-3)), 0.005), 1.0)
    return Coloring("density", _LABELS["density"], (rho0 * (1 - dev), rho0 * (1 + dev)),
                    DENSITY_MAP)

