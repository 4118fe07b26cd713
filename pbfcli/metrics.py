"""Accuracy metrics: one definition used by the trajectory, ``pbf bench`` and ``pbf sweep``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Per-frame metric names, in the order the trajectory stores them.
FRAME_METRICS = ("time", "step", "avg_density_error", "max_density_error", "kinetic_energy",
                 "potential_energy", "outside_domain", "max_speed", "iterations",
                 "solver_fallbacks", "at_speed_limit")
#: Metrics a file written before they existed may lack (readers give zeros for them).
OPTIONAL_FRAME_METRICS = ("solver_fallbacks", "at_speed_limit")
#: Metrics that count particles or steps (stored as integers).
COUNT_METRICS = ("step", "outside_domain", "solver_fallbacks", "at_speed_limit")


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
    # particles held at the speed limit h / dt (SimParams.limited_speed2): the limiter clamps
    # them, so their speed says nothing about the flow (a blow-up, or dt too large)
    at_speed_limit: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


#: The sums a frame's metrics are made of, in the order a row of partial sums holds them. A
#: backend reduces its particles to rows of these (the GPU one row per thread of a fixed
#: grid-stride split, so the order of the additions is fixed); :func:`reduce_sums` combines the
#: rows and :func:`metrics_from_sums` turns them into :class:`FrameMetrics`. Only these cross to
#: the host for the metrics, whatever the particle count.
FRAME_SUMS = (
    "excess_sum",  # sum of rho/rho0 - 1 over particles with rho > rho0
    "excess_count",  # how many particles have rho > rho0
    "excess_max",  # the largest rho/rho0 - 1 (0 if none)
    "speed2_sum",  # sum of |v|^2
    "speed2_max",  # the largest |v|^2
    "x_sum", "y_sum", "z_sum",  # sum of the positions (solver coordinates)
    "outside",  # particles outside [0, domain size] or not finite
    "nonfinite",  # particles with a NaN or Inf in x or v
    "at_speed_limit",  # particles with |v|^2 >= params.limited_speed2
)
#: Columns combined by max, not by sum.
MAX_SUMS = frozenset({"excess_max", "speed2_max"})
_MAX_COLUMNS = np.array([name in MAX_SUMS for name in FRAME_SUMS])


def frame_sums(positions, velocities, density, params) -> np.ndarray:
    """One row of :data:`FRAME_SUMS` for a state on the host (float64)."""
    x, v = np.asarray(positions), np.asarray(velocities, dtype=np.float64)
    excess = np.asarray(density, dtype=np.float64) / params.rest_density - 1.0
    excess = excess[excess > 0]
    speed2 = np.einsum("ij,ij->i", v, v)
    upper = np.asarray(params.domain_size, dtype=x.dtype)
    finite = np.isfinite(x).all(axis=1) & np.isfinite(v).all(axis=1)
    outside = np.any((x < 0) | (x > upper), axis=1) | ~np.isfinite(x).all(axis=1)
    row = dict(
        excess_sum=excess.sum(), excess_count=len(excess),
        excess_max=excess.max() if len(excess) else 0.0,
        speed2_sum=speed2.sum(), speed2_max=speed2.max() if len(speed2) else 0.0,
        x_sum=0.0, y_sum=0.0, z_sum=0.0,
        outside=np.count_nonzero(outside), nonfinite=np.count_nonzero(~finite),
        at_speed_limit=np.count_nonzero(speed2 >= params.limited_speed2))
    row["x_sum"], row["y_sum"], row["z_sum"] = np.asarray(x, dtype=np.float64).sum(axis=0) \
        if len(x) else (0.0, 0.0, 0.0)
    return np.array([row[name] for name in FRAME_SUMS], dtype=np.float64)


def reduce_sums(partials: np.ndarray) -> np.ndarray:
    """Rows of partial :data:`FRAME_SUMS` combined into one (sums added, maxima taken)."""
    partials = np.asarray(partials, dtype=np.float64).reshape(-1, len(FRAME_SUMS))
    if not len(partials):
        return np.zeros(len(FRAME_SUMS))
    # NaN in a max column means a non-finite particle, which `nonfinite` counts
    return np.where(_MAX_COLUMNS, np.nanmax(np.where(np.isnan(partials), -np.inf, partials),
                                            axis=0), partials.sum(axis=0))


def metrics_from_sums(params, sums: np.ndarray, step: int, time: float,
                      iterations: float, solver_fallbacks: int = 0) -> FrameMetrics:
    """A frame's metrics from its :data:`FRAME_SUMS` (one definition for every backend)."""
    s = dict(zip(FRAME_SUMS, (float(value) for value in sums)))
    count = s["excess_count"]
    position_sum = np.array([s["x_sum"], s["y_sum"], s["z_sum"]])
    return FrameMetrics(
        time=float(time),
        step=int(step),
        avg_density_error=s["excess_sum"] / count if count else 0.0,
        max_density_error=s["excess_max"] if count else 0.0,
        kinetic_energy=0.5 * params.mass * s["speed2_sum"],
        # -m sum g . x, x in solver coordinates (relative to the domain's lower corner)
        potential_energy=-params.mass * float(position_sum @ np.asarray(params.gravity,
                                                                        dtype=np.float64)),
        outside_domain=int(s["outside"]),
        max_speed=float(np.sqrt(max(s["speed2_max"], 0.0))),
        iterations=float(iterations),
        solver_fallbacks=int(solver_fallbacks),
        at_speed_limit=int(s["at_speed_limit"]),
    )


def density_error(density: np.ndarray, rest_density: float) -> tuple[float, float]:
    """Average and maximum of rho/rho0 - 1 over compressed particles (SPH practice); 0 if none."""
    excess = np.asarray(density, dtype=np.float64) / rest_density - 1.0
    excess = excess[excess > 0]
    if not len(excess):
        return 0.0, 0.0
    return float(excess.mean()), float(excess.max())


def frame_metrics(params, step: int, positions, velocities, density,
                  time: float | None = None, iterations: float | None = None,
                  solver_fallbacks: int = 0) -> FrameMetrics:
    """All per-frame metrics of one state on the host (solver coordinates)."""
    return metrics_from_sums(
        params, frame_sums(positions, velocities, density, params), step,
        step * params.dt if time is None else time,
        params.iterations if iterations is None else iterations, solver_fallbacks)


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

