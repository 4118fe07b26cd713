"""SimParams: everything derived once from a validated scene.

Mass, smoothing radius, kernel normalisations, W(dq), time steps, grid extents and the obstacle
list in solver coordinates are computed here and nowhere else; backends and kernels receive them.

Solver coordinates: positions are stored relative to ``origin`` (the domain's lower corner), so
that float32 keeps its resolution for a tank far from the world origin. The domain in solver
coordinates is ``[0, domain_size]``.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .boundary_akinci2012 import wall_lattice_scale
from .mesh import MeshSDF, mesh_sdf, resolve_mesh_path
from .motion import Motion
from .scene import Scene, piston_position, smoothing_radius
from .shapes import Obstacle, as_vec3
from .solver import SolverSettings
from .sph_kernels import POLY6, SPIKY, lattice_offsets, poly6

JITTER_FRACTION = 0.01  # initial lattice jitter, as a fraction of spacing, when seed != 0
VORTICITY_ETA_FLOOR = 1e-12  # E7: |eta| / max(1, |omega|) below this is no direction
#: a particle with |v|^2 >= (1 - this) x speed_limit^2 counts as held at the speed limit: the
#: limiter leaves |v| within a few roundings of float32 (about 1e-7) of the limit
SPEED_LIMIT_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Tensile:
    """s_corr = -k (W(r)/W(dq))^n (E5)."""

    k: float  # the scene's k expressed in lambda's unit: k / D0 (see SimParams.from_scene)
    n: int
    inv_w_dq: float  # 1 / W(|dq|, h), precomputed


@dataclass(frozen=True)
class Emitter:
    """An inlet in solver coordinates (pbfcli.inflow resolves its lattice and speed)."""

    shape: str  # "disc" | "rectangle"
    center: tuple[float, float, float]
    direction: tuple[float, float, float]  # as given (pbfcli.inflow normalises it)
    radius: float | None  # disc
    size: tuple[float, float] | None  # rectangle: (width, height)
    speed: float | None  # m/s, or None where the rate sets it
    rate: float | None  # m^3/s
    start: float
    stop: float | None


@dataclass(frozen=True)
class SimParams:
    """Derived, immutable parameters of one simulation (see module docstring)."""

    precision: str
    origin: tuple[float, float, float]
    domain_size: tuple[float, float, float]
    spacing: float
    h: float
    mass: float
    rest_density: float
    relaxation: float  # epsilon of E4 in 1/m^2: the scene's relative relaxation x D0
    resting_gradient_sum: float  # D0 = sum_k |grad_pk C_i|^2 of an interior lattice particle
    wall_scale: float  # lattice / continuum ratio of a wall's density at spacing / 2 (see below)
    dt: float  # one solver step: scene dt / substeps; under dt = "auto" the step of the last frame
    substeps: int
    iterations: int
    steps_per_frame: int  # solver steps between two written frames
    n_frames: int  # frames after the initial one
    frame_dt: float  # simulated time between two written frames (fixed, also under dt = "auto")
    gravity: tuple[float, float, float]
    restitution: float
    friction: float
    poly6_coeff: float  # POLY6 / h^9
    spiky_coeff: float  # SPIKY / h^6
    target_density_error: float | None = None  # adaptive solve target (fraction), None = off
    max_iterations: int = 100
    cfl: float | None = None  # dt = "auto": Courant number; None = fixed dt
    tensile: Tensile | None = None
    vorticity_epsilon: float | None = None
    xsph: float | None = None
    solver: SolverSettings | None = None  # accelerated iterations (pbfcli.solver); None = plain
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)
    # inflow and outflow (pbfcli.inflow); empty: the particle count never changes
    emitters: tuple[Emitter, ...] = field(default_factory=tuple)
    sinks: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = \
        field(default_factory=tuple)  # (min, max) boxes in solver coordinates
    capacity: int | None = None  # simulation.capacity as declared (None: derived)

    @property
    def varying_count(self) -> bool:
        """Whether emitters or sinks change the particle count during the run."""
        return bool(self.emitters or self.sinks)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self.precision)

    @property
    def volume(self) -> float:
        """SPH particle volume m / rho0, used by E7 and E8 (the paper's unit-mass forms)."""
        return self.mass / self.rest_density

    @property
    def h2(self) -> float:
        """h^2 in double: the bound of the pair test |p_i - p_j|^2 <= h^2 (as cKDTree's)."""
        return self.h * self.h

    @property
    def kernel_h2(self) -> np.floating:
        """h^2 as K1 evaluates it: h rounded to the working precision, squared in it."""
        h = self.dtype.type(self.h)
        return h * h

    @property
    def w_self(self) -> float:
        """W(0, h) (K1): a particle's own term of the density sum E1."""
        return self.poly6_coeff * self.h ** 6

    @property
    def wall_rest_density(self) -> float:
        """rho0 x wall_scale: density of the fluid continued beyond a wall or obstacle (E1)."""
        return self.rest_density * self.wall_scale

    @property
    def wall_number_density(self) -> float:
        """rho0 / m x wall_scale: its number density, which turns sum_j grad W into the
        integral of grad W beyond the wall (boundary_akinci2012.wall_gradient, E3)."""
        return self.rest_density / self.mass * self.wall_scale

    @property
    def keep_normal(self) -> float:
        """-restitution: the normal velocity kept (reflected) at a contact."""
        return -self.restitution

    @property
    def keep_tangent(self) -> float:
        """1 - friction: the tangential velocity kept at a contact."""
        return 1 - self.friction

    @property
    def vorticity_scale(self) -> float | None:
        """dt x epsilon of E7 (the force applied as a velocity change dt f); None when off."""
        return None if self.vorticity_epsilon is None else self.dt * self.vorticity_epsilon

    @property
    def eta_floor(self) -> float:
        """E7: |eta| below this times max(1, |omega|) has no direction (no force)."""
        return VORTICITY_ETA_FLOOR

    @property
    def xsph_scale(self) -> float | None:
        """c x m / rho0 of E8 (the particle volume in the XSPH sum); None when off."""
        return None if self.xsph is None else self.xsph * self.volume

    @property
    def contact_tolerance(self) -> float:
        """Distance within which a particle counts as touching a wall or obstacle."""
        return 1e-4 * self.h

    @property
    def speed_limit(self) -> float:
        """Largest speed kept: one smoothing radius per solver step.

        Beyond it a particle would cross its whole neighbourhood in one step and the step's
        neighbour set (fixed at the predicted positions) no longer describes it; runs within the
        usual CFL limit (0.4 h / dt) never reach it. Clamping keeps the extremes finite.
        """
        return self.h / self.dt

    def auto_steps(self, max_speed: float) -> int:
        """dt = "auto": the solver steps of one frame interval starting from a state whose
        fastest particle moves at ``max_speed``: the CFL rule dt <= cfl h / v_max, with v_max
        that speed plus what gravity adds over the interval, and at least ``substeps``."""
        v_max = max_speed + float(np.linalg.norm(self.gravity)) * self.frame_dt
        return max(self.substeps, int(np.ceil(self.frame_dt * v_max / (self.cfl * self.h))))

    @property
    def limited_speed2(self) -> float:
        """|v|^2 from which a frame counts a particle as held at the speed limit (the metric
        at_speed_limit): (1 - SPEED_LIMIT_TOLERANCE) x speed_limit^2, in double."""
        return (1.0 - SPEED_LIMIT_TOLERANCE) * self.speed_limit * self.speed_limit

    @property
    def grid_dims(self) -> tuple[int, int, int]:
        """Cells of size h covering the domain (at least one per axis)."""
        return tuple(max(1, int(math.ceil(s / self.h))) for s in self.domain_size)

    @property
    def moving(self) -> bool:
        """Whether an obstacle or wall moves (the step then starts with move_boundaries)."""
        return any(obs.motion is not None for obs in self.obstacles)

    @property
    def has_mesh(self) -> bool:
        return any(obs.kind == "mesh" for obs in self.obstacles)

    def stages(self) -> list[str]:
        """The stages one step runs, in order (what ``pbf run --explain`` lists)."""
        out = ["move_boundaries (obstacle poses at the step's end)"] if self.moving else []
        out += ["predict", "find_neighbors"]
        if self.solver is not None and self.solver.warm_start:
            out.append("warm_start (E6 with the previous step's summed lambda)")
        if self.target_density_error is not None:
            out.append(f"until avg density error < {100 * self.target_density_error:g} % (at most "
                       f"{self.max_iterations}) x [compute_lambda (E1-E4), "
                       f"{self._solver_check()}apply_delta{self._solver_options(' (', ')')}]")
        elif self.iterations:
            delta = "apply_delta (E5 s_corr, E6" if self.tensile else "apply_delta (E6"
            delta += ", walls" + (", obstacles" if self.obstacles else "") \
                + self._solver_options("; ", "") + ")"
            out.append(f"{self.iterations} x [compute_lambda (E1-E4), "
                       f"{self._solver_check()}{delta}]")
        out.append("update_velocity")
        if self.vorticity_epsilon is not None:
            out.append("apply_vorticity (E7)")
        if self.xsph is not None:
            out.append("apply_viscosity (E8)")
        out.append("commit_positions")
        return out

    def _solver_check(self) -> str:
        """The stage the Chebyshev iteration adds before each apply_delta (none otherwise)."""
        on = self.solver is not None and self.solver.chebyshev
        return "solver_check (Chebyshev weight, fallback), " if on else ""

    def _solver_options(self, before: str, after: str) -> str:
        """The accelerated iterations' options, for apply_delta's description."""
        return "" if self.solver is None else f"{before}{self.solver.describe()}{after}"

    @classmethod
    def from_scene(cls, scene: Scene) -> "SimParams":
        """Derive every parameter of the solver from a validated scene."""
        g = scene.get
        spacing = g("fluid.spacing")
        h = smoothing_radius(g("fluid"))
        rest_density = g("fluid.rest_density")
        origin = np.array(g("domain.min"), dtype=np.float64)
        size = np.array(g("domain.max"), dtype=np.float64) - origin
        substeps = g("simulation.substeps")
        dt, dt_per_frame, n_frames, cfl = _frame_steps(scene)
        target = g("simulation.max_density_error")
        mass = calibrated_mass(spacing, h, rest_density)
        # D0 sets the scale of lambda (E4). Relaxation and s_corr are given relative to it, so
        # that one value behaves the same at every resolution (D0 grows as 1/spacing^2).
        resting = lattice_gradient_sum(spacing, h, mass / rest_density)
        tensile = _tensile(scene, h, resting)
        obstacles = _obstacles(scene, origin, size, h)
        return cls(
            precision=g("simulation.precision"),
            origin=as_vec3(origin),
            domain_size=as_vec3(size),
            spacing=spacing,
            h=h,
            mass=mass,
            rest_density=rest_density,
            relaxation=g("physics.relaxation") * resting,
            resting_gradient_sum=resting,
            wall_scale=wall_lattice_scale(spacing, h, mass, rest_density),
            dt=dt / substeps,
            substeps=substeps,
            iterations=g("simulation.iterations"),
            steps_per_frame=dt_per_frame * substeps,
            n_frames=n_frames,
            frame_dt=dt / substeps * (dt_per_frame * substeps),
            gravity=as_vec3(g("physics.gravity")),
            restitution=g("domain.restitution"),
            friction=g("domain.friction"),
            poly6_coeff=POLY6 / h**9,
            spiky_coeff=SPIKY / h**6,
            target_density_error=None if target is None else target / 100.0,
            max_iterations=g("simulation.max_iterations"),
            cfl=cfl,
            tensile=tensile,
            vorticity_epsilon=g("physics.vorticity.epsilon") if scene.enabled(
                "physics.vorticity") else None,
            xsph=g("physics.viscosity.xsph") if scene.enabled("physics.viscosity") else None,
            solver=SolverSettings.from_scene(scene),
            obstacles=obstacles,
            **_inflow_params(scene, origin),
        )


def _frame_steps(scene: Scene) -> tuple[float, int, int, float | None]:
    """(dt of one frame step, those steps per frame, frames, the Courant number under
    dt = "auto", else None). Under "auto" the frame interval is fixed and its steps are chosen
    per frame (CFL); dt is the interval until Simulation fits the steps to the initial state."""
    g = scene.get
    dt = g("simulation.dt")
    if dt == "auto":
        n_frames = math.ceil(g("simulation.duration") * g("output.fps") - 1e-9)
        return 1.0 / g("output.fps"), 1, n_frames, g("simulation.cfl")
    total_dt_steps = g("simulation.steps") or max(1, round(g("simulation.duration") / dt))
    dt_per_frame = max(1, round(1.0 / (g("output.fps") * dt)))
    return dt, dt_per_frame, math.ceil(total_dt_steps / dt_per_frame), None


def _tensile(scene: Scene, h: float, resting: float) -> Tensile | None:
    """s_corr's parameters (E5), None when the scene has no [physics.tensile]."""
    if not scene.enabled("physics.tensile"):
        return None
    g = scene.get
    w_dq = poly6(g("physics.tensile.dq") * h, h)
    # E5 adds s_corr to lambda_i + lambda_j; the paper's k is a constraint value (like C), so
    # it enters in lambda's unit as k / D0, the lambda that C = k would give.
    return Tensile(g("physics.tensile.k") / resting, g("physics.tensile.n"), 1.0 / w_dq)


def _obstacles(scene: Scene, origin: np.ndarray, size: np.ndarray,
               h: float) -> tuple[Obstacle, ...]:
    """The scene's obstacles in solver coordinates, then the piston's plane (if any)."""
    obstacles = []
    for i, obs in enumerate(scene.get("obstacle") or []):
        motion = Motion.from_table(obs["motion"], origin) if "motion" in obs else None
        if obs["type"] == "mesh":
            sdf = _mesh_field(str(resolve_mesh_path(obs["path"], scene.source)),
                              f"obstacle[{i}].path", scene.source, h, as_vec3(origin),
                              obs.get("scale", 1.0), as_vec3(obs.get("rotate", (0, 0, 0))),
                              as_vec3(obs.get("translate", (0, 0, 0))))
            obstacles.append(Obstacle.mesh(sdf, motion))
        elif obs["type"] == "sphere":
            obstacles.append(Obstacle.sphere(np.array(obs["center"]) - origin, obs["radius"],
                                             motion))
        elif obs["type"] == "box":
            obstacles.append(Obstacle.box(np.array(obs["min"]) - origin,
                                          np.array(obs["max"]) - origin, motion))
        else:
            n = np.array(obs["normal"], dtype=np.float64)
            obstacles.append(Obstacle.plane(np.array(obs["point"]) - origin,
                                            n / np.linalg.norm(n), motion))
    if scene.enabled("domain.piston"):
        obstacles.append(piston_obstacle(scene.get("domain.piston"), size, origin, h))
    return tuple(obstacles)


def _mesh_field(path: str, key: str, source: str, h: float, origin: tuple, scale: float,
                rotate: tuple, translate: tuple) -> MeshSDF:
    """A mesh obstacle's distance field (pbfcli.mesh.mesh_sdf), read once per process for a
    file as it is on disk now: a run derives its parameters more than once."""
    try:
        info = os.stat(path)
        stamp = (info.st_mtime_ns, info.st_size)
    except OSError:
        stamp = None  # mesh_sdf says what is wrong with the path
    return _mesh_field_of(path, stamp, key, source, h, origin, scale, rotate, translate)


@functools.lru_cache(maxsize=4)
def _mesh_field_of(path, stamp, key, source, h, origin, scale, rotate, translate) -> MeshSDF:
    return mesh_sdf(Path(path), key, source, h, np.asarray(origin), scale=scale, rotate=rotate,
                    translate=translate)


def piston_obstacle(piston: dict, size: np.ndarray, origin: np.ndarray, h: float) -> Obstacle:
    """A moving tank face as a plane obstacle (always the last obstacle): at ``position``
    from the face (scene.piston_position), normal into the tank, moving with the piston's
    motion. The fixed face stays behind it, out of the fluid's reach by default."""
    axis = "xyz".index(piston["face"][1])
    lower = piston["face"][0] == "-"
    normal = np.zeros(3)
    normal[axis] = 1.0 if lower else -1.0
    position = piston_position(piston, h)
    point = np.zeros(3)
    point[axis] = position if lower else size[axis] - position
    return Obstacle.plane(point, normal, Motion.from_table(piston["motion"], origin))


def _inflow_params(scene: Scene, origin: np.ndarray) -> dict:
    """The emitters, sinks and capacity of a scene, in solver coordinates."""
    emitters = tuple(
        Emitter(shape=em["shape"], center=as_vec3(np.array(em["center"]) - origin),
                direction=as_vec3(em["direction"]), radius=em.get("radius"),
                size=tuple(em["size"]) if "size" in em else None, speed=em.get("speed"),
                rate=em.get("rate"), start=float(em["start"]), stop=em.get("stop"))
        for em in scene.get("emitter") or [])
    sinks = tuple((as_vec3(np.array(b["min"]) - origin),
                   as_vec3(np.array(b["max"]) - origin)) for b in scene.get("sink") or [])
    return {"emitters": emitters, "sinks": sinks, "capacity": scene.get("simulation.capacity")}


def lattice_density_sum(spacing: float, h: float) -> float:
    """Sum of poly6 over an infinite cubic lattice of the given spacing, seen from a lattice point."""
    return float(np.sum(poly6(np.linalg.norm(lattice_offsets(spacing, h), axis=1), h)))


def lattice_gradient_sum(spacing: float, h: float, volume: float) -> float:
    """D0 = sum_k |grad_pk C_i|^2 (E3, E4) of a particle inside a resting cubic lattice.

    On the lattice sum_j grad W_ij = 0 by symmetry, so only the neighbours' terms remain:
    sum_j |(m / rho0) grad W(x_i - x_j)|^2.
    """
    r = np.linalg.norm(lattice_offsets(spacing, h), axis=1)
    r = r[(r > 0) & (r <= h)]
    grad = volume * -SPIKY / h**6 * (h - r) ** 2
    return float(np.sum(grad * grad))


def calibrated_mass(spacing: float, h: float, rest_density: float) -> float:
    """Mass for which an interior lattice particle has rho = rho0 exactly (E1 on the lattice)."""
    return rest_density / lattice_density_sum(spacing, h)
