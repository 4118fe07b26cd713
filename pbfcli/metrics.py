"""Accuracy metrics: one definition used by the trajectory, ``pbf bench`` and ``pbf sweep``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Per-frame metric names, in the order the trajectory stores them.
FRAME_METRICS = ("time", "step", "avg_density_error", "max_density_error", "kinetic_energy",
                 "potential_energy", "outside_domain", "max_speed", "iterations",
                 "solver_fallbacks")
#: Metrics a file written before they existed may lack (readers give zeros for them).
OPTIONAL_FRAME_METRICS = ("solver_fallbacks",)


@dataclass(frozen=True)
class FrameMetrics:
    """What one frame's state is worth (SI units; errors as fractions, not percent)."""

    time: float
    step: int
    avg_density_error: float  # mean of rho/rho0 - 1 over particles with rho > rho0
    max_density_error: float
    kinetic_energy: float  # J
    potential_energy: float  # J, relative to the domain's lower corner
    outside_domain: int  # particles outside the domain box
    max_speed: float  # m/s
    iterations: float  # constraint iterations per step since the previous frame (mean)
    solver_fallbacks: int = 0  # steps since the previous frame whose acceleration fell back

    def as_dict(self) -> dict:
        return asdict(self)


def density_error(density: np.ndarray, rest_density: float) -> tuple[float, float]:
    """Average and maximum of rho/rho0 - 1 over compressed particles (SPH practice); 0 if none."""
    excess = np.asarray(density, dtype=np.float64) / rest_density - 1.0
    excess = excess[excess > 0]
    if not len(excess):
        return 0.0, 0.0
    return float(excess.mean()), float(excess.max())


def kinetic_energy(velocities: np.ndarray, mass: float) -> float:
    v = np.asarray(velocities, dtype=np.float64)
    return 0.5 * mass * float(np.einsum("ij,ij->", v, v))


def potential_energy(positions: np.ndarray, mass: float, gravity) -> float:
    """-m sum g . x, with x in solver coordinates (relative to the domain's lower corner)."""
    return -mass * float(np.asarray(positions, dtype=np.float64).sum(axis=0)
                         @ np.asarray(gravity, dtype=np.float64))


def count_outside(positions: np.ndarray, domain_size) -> int:
    x = np.asarray(positions)
    upper = np.asarray(domain_size, dtype=x.dtype)
    return int(np.count_nonzero(np.any((x < 0) | (x > upper) | ~np.isfinite(x), axis=1)))


def frame_metrics(params, step: int, positions, velocities, density,
                  time: float | None = None, iterations: float | None = None,
                  solver_fallbacks: int = 0) -> FrameMetrics:
    """All per-frame metrics of one state (solver coordinates)."""
    avg, peak = density_error(density, params.rest_density)
    v = np.asarray(velocities, dtype=np.float64)
    speed = float(np.sqrt(np.einsum("ij,ij->i", v, v).max())) if len(v) else 0.0
    return FrameMetrics(
        time=step * params.dt if time is None else float(time),
        step=int(step),
        avg_density_error=avg,
        max_density_error=peak,
        kinetic_energy=kinetic_energy(v, params.mass),
        potential_energy=potential_energy(positions, params.mass, params.gravity),
        outside_domain=count_outside(positions, params.domain_size),
        max_speed=speed,
        iterations=float(params.iterations if iterations is None else iterations),
        solver_fallbacks=int(solver_fallbacks),
    )


def surge_front(positions: np.ndarray, spacing: float) -> float:
    """Dam-break surge front: the largest x (solver coordinates) of fluid on the floor.

    The floor layer is the particles within two spacings of the lowest one, so that the leading
    edge is measured where Martin & Moyce (1952) measured it, not at a lone droplet above it.
    """
    x = np.asarray(positions, dtype=np.float64)
    if not len(x):
        return 0.0
    floor = x[:, 1] <= x[:, 1].min() + 2.0 * spacing
    return float(x[floor, 0].max())

