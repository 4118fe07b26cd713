"""The kernels' contract, declared once: constants, obstacle record, tile sizes, kernels.

The host and the CUDA sources both read what is declared here, so they cannot disagree:

* CUDA: :func:`cuda_header` generates the precision types, ``struct PbfConsts``, the obstacle
  and motion records (``struct PbfObstacle``, ``struct PbfMotion``), the scan's ``#define``s and
  one ``PBF_KERNEL_<name>`` signature per kernel; the loader (:mod:`pbfcli.backends.kernels`)
  puts it ahead of ``common.cuh``, and a kernel's definition is ``PBF_KERNEL(pbf_name) { ... }``.
  No ``.cu`` file writes these by hand.
* Host: :func:`pack_consts` fills the struct from :class:`~pbfcli.params.SimParams` (a
  numpy record with the struct's layout), :func:`pack_obstacles` and :func:`motion_rows` the
  obstacle and motion records (numpy records of the same :class:`Field` declarations), and
  :class:`BoundKernel` turns a launch's named arguments into the ordered tuple a device
  launches, checking names, count, dtypes and particle rows first.

A new constant is one line in :data:`CONSTS` (plus its use in a kernel); a new kernel argument is
one line in its :data:`KERNELS` entry (plus its use in the kernel and its launch).
``python -m pbfcli.backends.abi`` prints the generated header.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

from ..metrics import FRAME_SUMS
from ..solver import RHO_AUTO_MAX


class Grid(NamedTuple):
    """The cell table of the GPU's sorted grid (see ``gpu_backend.grid_layout``)."""

    dims: tuple[int, int, int]  # cells per axis (clamped)
    n_buckets: int  # cell-table size: nx*ny*nz, or a power of two when hashed
    hashed: bool
    inv_cell: float  # 1 / cell size


# ---------------------------------------------------------------------------------- constants
@dataclass(frozen=True)
class Const:
    """One field of ``struct PbfConsts``: its C type, its value, what it is."""

    name: str
    ctype: str  # "double", "real" (the variant's precision) or "int"
    value: Callable[[Any, Grid], float]  # (SimParams, Grid) -> value, before the cast
    doc: str


def _tensile(attr: str):
    return lambda p, g: getattr(p.tensile, attr) if p.tensile else 0


def _solver(attr: str, off):
    return lambda p, g: getattr(p.solver, attr) if p.solver is not None else off


def _chebyshev_rho(p, g) -> float:
    """rho of the Chebyshev iteration; -1 for "auto" (measured per step on the device)."""
    return -1.0 if p.solver is None or p.solver.rho is None else p.solver.rho


#: The fields of ``struct PbfConsts``, in order. Doubles first, then reals, then ints: numpy's
#: aligned record (:func:`consts_dtype`) and the C struct then have the same layout.
CONSTS = (
    Const("pair_h2", "double", lambda p, g: p.h2,
          "h*h in double: the pair test |p0_i - p0_j|^2 <= h^2 (as cKDTree)"),
    Const("inv_cell", "double", lambda p, g: g.inv_cell,
          "1 / cell size; cell size = h (1 + 1e-6), so a pair <= h is adjacent"),
    Const("origin_x", "double", lambda p, g: p.origin[0],
          "domain.min: world = solver coordinates + origin, added in double (frames)"),
    Const("origin_y", "double", lambda p, g: p.origin[1], "domain.min"),
    Const("origin_z", "double", lambda p, g: p.origin[2], "domain.min"),
    Const("rest_density_exact", "double", lambda p, g: p.rest_density,
          "rho0 in double, for the frame's density error (metrics.FRAME_SUMS)"),
    Const("limited_speed2", "double", lambda p, g: p.limited_speed2,
          "|v|^2 from which a frame counts a particle at the speed limit (FRAME_SUMS)"),
    Const("cheb_rho", "double", _chebyshev_rho,
          "Chebyshev rho (pbfcli.solver); -1: auto, measured per step"),
    Const("cheb_rho_max", "double", lambda p, g: RHO_AUTO_MAX, "the most rho = auto takes"),
    Const("h", "real", lambda p, g: p.h, "smoothing radius"),
    Const("h2", "real", lambda p, g: p.kernel_h2,
          "h*h in the working precision (K1)"),
    Const("poly6", "real", lambda p, g: p.poly6_coeff, "315 / (64 pi h^9)      (K1)"),
    Const("spiky", "real", lambda p, g: p.spiky_coeff, "-45 / (pi h^6)         (K2)"),
    Const("mass", "real", lambda p, g: p.mass, "particle mass m        (E1)"),
    Const("rest_density", "real", lambda p, g: p.rest_density, "rho0                   (E2)"),
    Const("volume", "real", lambda p, g: p.volume, "m / rho0               (E3, E6, E7, E8)"),
    Const("relaxation", "real", lambda p, g: p.relaxation, "epsilon of E4"),
    Const("w_self", "real", lambda p, g: p.w_self,
          "W(0, h): the particle's own term of E1"),
    Const("dt", "real", lambda p, g: p.dt, "solver step"),
    Const("gravity_x", "real", lambda p, g: p.gravity[0], "gravity"),
    Const("gravity_y", "real", lambda p, g: p.gravity[1], "gravity"),
    Const("gravity_z", "real", lambda p, g: p.gravity[2], "gravity"),
    Const("upper_x", "real", lambda p, g: p.domain_size[0],
          "domain size: the box is [0, upper] in solver coordinates"),
    Const("upper_y", "real", lambda p, g: p.domain_size[1], "domain size"),
    Const("upper_z", "real", lambda p, g: p.domain_size[2], "domain size"),
    Const("keep_normal", "real", lambda p, g: p.keep_normal,
          "-restitution: normal velocity kept (reflected) at a contact"),
    Const("keep_tangent", "real", lambda p, g: p.keep_tangent, "1 - friction"),
    Const("contact_tol", "real", lambda p, g: p.contact_tolerance,
          "distance within which a particle touches a wall"),
    Const("tensile_k", "real", _tensile("k"), "E5 k"),
    Const("tensile_inv_wdq", "real", _tensile("inv_w_dq"), "E5 1 / W(dq, h)"),
    Const("vort_scale", "real", lambda p, g: p.vorticity_scale or 0.0,
          "dt * epsilon_vorticity (E7, velocity change dt f)"),
    Const("xsph_scale", "real", lambda p, g: p.xsph_scale or 0.0, "c * m / rho0 (E8)"),
    Const("eta_floor", "real", lambda p, g: p.eta_floor,
          "|eta| below this (times max(1, |omega|)) means no direction (E7)"),
    Const("speed_limit", "real", lambda p, g: p.speed_limit,
          "h / dt: faster velocities are scaled down to it (SimParams.speed_limit)"),
    Const("wall_density", "real", lambda p, g: p.wall_rest_density,
          "rho0 * wall_scale: density of the fluid continued beyond a wall"),
    Const("wall_number", "real", lambda p, g: p.wall_number_density,
          "rho0 / m * wall_scale: its number density (sum_j grad W -> integral)"),
    Const("solver_omega", "real", _solver("omega", 1.0),
          "scale of the Jacobi correction (over-relaxation, pbfcli.solver)"),
    Const("tensile_n", "int", _tensile("n"), "E5 n"),
    Const("cheb_delay", "int", _solver("delay", 1),
          "Chebyshev: plain iterations before the first accelerated one"),
    Const("n_obstacles", "int", lambda p, g: len(p.obstacles), "obstacle records"),
    Const("nx", "int", lambda p, g: g.dims[0], "cells along x (clamped)"),
    Const("ny", "int", lambda p, g: g.dims[1], "cells along y"),
    Const("nz", "int", lambda p, g: g.dims[2], "cells along z"),
    Const("n_buckets", "int", lambda p, g: g.n_buckets,
          "cell-table size: nx*ny*nz, or a power of two when hashed"),
)
_CONST_ORDER = {"double": 0, "real": 1, "int": 2}
assert [_CONST_ORDER[c.ctype] for c in CONSTS] == sorted(_CONST_ORDER[c.ctype] for c in CONSTS), \
    "PbfConsts: doubles, then reals, then ints"


def consts_dtype(real: np.dtype) -> np.dtype:
    """The numpy record with the layout of ``struct PbfConsts`` for a working precision."""
    kinds = {"double": np.float64, "real": np.dtype(real), "int": np.int32}
    return np.dtype([(c.name, kinds[c.ctype]) for c in CONSTS], align=True)


def pack_consts(params, grid: Grid) -> np.ndarray:
    """``struct PbfConsts`` of a scene as bytes (uint8), ready to upload."""
    record = np.zeros(1, dtype=consts_dtype(params.dtype))
    for c in CONSTS:
        record[c.name] = c.value(params, grid)
    return record.view(np.uint8)


# ---------------------------------------------------------------------------------- obstacles
@dataclass(frozen=True)
class Field:
    """One field of a record of reals (an obstacle's, a moving obstacle's motion): its name,
    its width in reals (a C array where more than one) and what it is."""

    name: str
    width: int = 1
    doc: str = ""


def record_dtype(fields: tuple[Field, ...], real) -> np.dtype:
    """The numpy record with the layout of the C struct of ``fields`` (reals, no padding)."""
    return np.dtype([(f.name, real) if f.width == 1 else (f.name, real, (f.width,))
                     for f in fields])


def pack_record(fields: tuple[Field, ...], real, **values) -> np.ndarray:
    """One record of ``fields`` as its reals (the fields not given are 0); values are cast to
    ``real`` as a whole array's astype casts them."""
    record = np.zeros(1, dtype=record_dtype(fields, real))
    for name, value in values.items():
        record[name] = value
    return record.view(real)


OBSTACLE_KINDS = {"sphere": 0, "box": 1, "plane": 2, "mesh": 3}
#: What an obstacle record's six reals after its kind hold, by kind (computed on the host as
#: NumPy does); the kernels read them by these names (``o->box.half_extent``).
OBSTACLE_SHAPES = {
    "sphere": (Field("centre", 3), Field("radius"), Field("unused", 2)),
    "box": (Field("centre", 3), Field("half_extent", 3)),
    "plane": (Field("point", 3), Field("normal", 3, "unit, towards the fluid")),
    "mesh": (Field("origin", 3, "its distance grid's first point"),
             Field("spacing", 1, "of the grid"),
             Field("grid", 1, "offset of the grid's block: [nx, ny, nz, 0], the values"),
             Field("unused")),
}
#: One obstacle record (``struct PbfObstacle``): its kind code, its shape's reals, and the
#: offset of its motion record for a moving obstacle (0 for a static one); both offsets (grid,
#: motion) in reals from the buffer's start, exact in float32 below 2^24.
OBSTACLE_KIND = Field("kind", 1, "OBSTACLE_KINDS code")
OBSTACLE_MOTION = Field("motion", 1, "offset of its PbfMotion record; 0: static")
#: The same record as two 3-vectors: a and b are each kind's first and last three shape reals.
OBSTACLE_FIELDS = (("kind", 1), ("a", 3), ("b", 3), ("motion", 1))
OBSTACLE_STRIDE = sum(width for _, width in OBSTACLE_FIELDS)
assert all(sum(f.width for f in shape) == 6 and 3 in np.cumsum([f.width for f in shape])
           for shape in OBSTACLE_SHAPES.values()), "each shape fills a and b"


def obstacle_fields(kind: str) -> tuple[Field, ...]:
    """The fields of the record of an obstacle of ``kind``, in order."""
    return (OBSTACLE_KIND, *OBSTACLE_SHAPES[kind], OBSTACLE_MOTION)


#: A moving obstacle's motion record (``struct PbfMotion``; after every obstacle record, moving
#: obstacles in scene order, so that one step's records are one contiguous row: motion_rows):
#: its pose and velocity (pbfcli.motion.Pose).
MOTION_FIELDS = (
    Field("rotation", 9, "R, body -> solver, row-major: rotation[3 * row + column]"),
    Field("translation", 3, "t: solver = R body + t"),
    Field("velocity", 3, "of t"),
    Field("omega", 3, "angular velocity"),
)
MOTION_STRIDE = sum(f.width for f in MOTION_FIELDS)
#: A mesh's grid block: [nx, ny, nz, 0] then the nx*ny*nz distances, z fastest.
MESH_HEADER = 4
#: the most reals an obstacle buffer may hold (its offsets are reals, exact in float32 below)
OBSTACLE_BUFFER_MAX = 1 << 24


def motion_start(params) -> int:
    """Offset of the first motion record (the obstacle records end there)."""
    return len(params.obstacles) * OBSTACLE_STRIDE


def motion_rows(params, poses) -> np.ndarray:
    """The motion records of the moving obstacles at their ``poses`` (one per obstacle, None
    for a static one), concatenated: [n_moving * MOTION_STRIDE] reals."""
    rows = [pack_record(MOTION_FIELDS, params.dtype, rotation=pose.rotation.reshape(9),
                        translation=pose.translation, velocity=pose.velocity, omega=pose.omega)
            for obs, pose in zip(params.obstacles, poses) if obs.motion is not None]
    return np.concatenate(rows) if rows else np.zeros(0, params.dtype)


def _shape_values(obs, grid: int) -> dict:
    """An obstacle's shape reals by field name (OBSTACLE_SHAPES), in double; ``grid``: the
    offset of a mesh's grid block."""
    a, b = np.asarray(obs.a, dtype=np.float64), np.asarray(obs.b, dtype=np.float64)
    if obs.kind == "sphere":
        return {"centre": a, "radius": b[0]}
    if obs.kind == "box":  # min and max on the host
        return {"centre": (a + b) / 2, "half_extent": (b - a) / 2}
    if obs.kind == "plane":
        return {"point": a, "normal": b}
    return {"origin": a, "spacing": obs.sdf.spacing, "grid": grid}


def pack_obstacles(params, poses=None) -> np.ndarray:
    """The obstacle buffer: [n_obstacles * OBSTACLE_STRIDE] records, then (only when an
    obstacle moves or is a mesh) the motion records at ``poses`` (their pose at time 0 unless
    given) and the meshes' grid blocks; one zero record when there are none."""
    from ..errors import InputError

    dt = params.dtype
    if poses is None:
        poses = [obs.pose(0.0) if obs.motion is not None else None for obs in params.obstacles]
    moving = [i for i, obs in enumerate(params.obstacles) if obs.motion is not None]
    motions = motion_rows(params, poses)
    tail = [motions]
    offset = motion_start(params) + len(motions)
    rows = []
    for i, obs in enumerate(params.obstacles):
        values = _shape_values(obs, offset)
        if obs.kind == "mesh":
            grid = obs.sdf.values
            tail.append(np.concatenate([[*grid.shape, 0], grid.reshape(-1)]).astype(dt))
            offset += MESH_HEADER + grid.size
        motion = motion_start(params) + MOTION_STRIDE * moving.index(i) if i in moving else 0
        rows.append(pack_record(obstacle_fields(obs.kind), dt, kind=OBSTACLE_KINDS[obs.kind],
                                motion=motion, **values))
    if offset > OBSTACLE_BUFFER_MAX:
        raise InputError(f"the obstacles' distance grids hold {offset:,} values, more than "
                         f"{OBSTACLE_BUFFER_MAX:,}; use a larger fluid.spacing or fewer meshes")
    if not rows:
        return np.zeros(OBSTACLE_STRIDE, dtype=dt)
    return np.concatenate(rows + tail)


# ---------------------------------------------------------------------------------- tile sizes
SCAN_THREADS = 256  # threads per block of the cell-table scan (grid.cu)
SCAN_ITEMS = 4  # cell keys per scan thread
SCAN_TILE = SCAN_THREADS * SCAN_ITEMS  # keys per scan block
#: Threads of the frame-sums kernel (at most): each sums a fixed grid-stride subset of the
#: particles, so the rows the host combines, and their order, depend on the count alone.
FRAME_SUM_THREADS = 16384


def frame_sum_threads(n_particles: int) -> int:
    """Rows of partial frame sums for a particle count (one per thread of pbf_frame_sums)."""
    return max(1, min(int(n_particles), FRAME_SUM_THREADS))
RESIDUAL_CHUNK = 32  # values each thread of the residual sums adds, in order (lambda.cu)
#: The Chebyshev iteration's state on the device (doubles, pbf_solver_check), slot by slot
SOLVER_SLOTS = ("residual", "weight", "rho", "plain", "fallbacks")


# ---------------------------------------------------------------------------------- kernels
@dataclass(frozen=True)
class Arg:
    """One kernel parameter: an int value or a pointer to ``elem`` items."""

    name: str
    elem: str  # "int" value, or the pointee: "PbfConsts", "real", "real4", "int", "double"
    access: str = "value"  # "value", "in" (const pointer), "out" or "inout"
    per_particle: bool = False  # one row per particle: checked against the launch's n
    nullable: bool = False  # None may be passed (a null pointer: the output is not wanted)

    def c_decl(self) -> str:
        if self.access == "value":
            return f"{self.elem} {self.name}"
        const = "const " if self.access == "in" else ""
        return f"{const}{self.elem}* __restrict__ {self.name}"


@dataclass(frozen=True)
class Shape:
    """How a kernel is launched: ``count`` items (an int argument), each ``lanes`` threads
    (PBF_LANES when ``lanes``), ``items`` per thread, in blocks of ``block`` threads."""

    count: str | None  # None: one block
    lanes: bool = False
    block: str = "PBF_BLOCK"  # or "PBF_SCAN_THREADS"
    items: int = 1


PER_PARTICLE = Shape("n")
#: The neighbour loops: a lane group (PBF_LANES threads of one warp) per particle.
PER_PARTICLE_GROUP = Shape("n", lanes=True)
PER_KEY = Shape("m")
SCAN_BLOCKS = Shape("m", block="PBF_SCAN_THREADS", items=SCAN_ITEMS)
ONE_SCAN_BLOCK = Shape(None, block="PBF_SCAN_THREADS")


@dataclass(frozen=True)
class Kernel:
    """A kernel: its name, launch shape, parameters in order, and the term it needs."""

    name: str
    shape: Shape
    args: tuple[Arg, ...]
    term: str | None = None  # KernelVariant switch without which the kernel does not exist

    def __post_init__(self):
        names = [a.name for a in self.args]
        # a launch checks rows per particle against the first argument, n
        assert names[0] == "n" or not any(a.per_particle for a in self.args), self.name
        assert self.shape.count is None or self.shape.count in names, self.name
        assert len(set(names)) == len(names), self.name

    def c_signature(self) -> str:
        params = ", ".join(a.c_decl() for a in self.args)
        return (f'extern "C" __global__ void __launch_bounds__({self.shape.block}) '
                f"{self.name}({params})")


def _in(name, elem, per_particle=True):
    return Arg(name, elem, "in", per_particle)


def _out(name, elem, per_particle=True, nullable=False):
    return Arg(name, elem, "out", per_particle, nullable)


def _inout(name, elem, per_particle=True):
    return Arg(name, elem, "inout", per_particle)


N = Arg("n", "int")  # particles
CONSTS_ARG = _in("consts", "PbfConsts", False)
OBSTACLES_ARG = _in("obstacles", "real", False)  # [n_obstacles * OBSTACLE_STRIDE]
START = _in("start", "int", False)  # [n_buckets + 1] cell ranges of the sorted order
M = Arg("m", "int")  # cell-table size

KERNELS: dict[str, Kernel] = {k.name: k for k in (
    Kernel("pbf_predict", PER_PARTICLE, (
        N, CONSTS_ARG, _in("x", "real4"), _inout("v", "real4"), _out("p", "real4"),
        _out("key", "int"), _inout("count", "int", False))),
    Kernel("pbf_cell_keys", PER_PARTICLE, (
        N, CONSTS_ARG, _in("pos", "real4"), _out("key", "int"),
        _inout("count", "int", False))),
    Kernel("pbf_scan_tiles", SCAN_BLOCKS, (
        M, _in("count", "int", False), _out("start", "int", False),
        _out("tile_sums", "int", False))),
    Kernel("pbf_scan_totals", ONE_SCAN_BLOCK, (
        Arg("tiles", "int"), M, _inout("tile_sums", "int", False),
        _out("start", "int", False))),
    Kernel("pbf_scan_add", PER_KEY, (
        M, _inout("start", "int", False), _in("tile_sums", "int", False))),
    Kernel("pbf_scatter", PER_PARTICLE, (
        N, _in("key", "int"), _inout("count", "int", False), START, _out("unsorted", "int"))),
    Kernel("pbf_rank", PER_PARTICLE, (
        N, _in("key", "int"), _in("id", "int"), START, _in("unsorted", "int"),
        _out("order", "int"))),
    Kernel("pbf_gather", PER_PARTICLE, (
        N, _in("order", "int"), _in("x", "real4"), _in("v", "real4"), _in("p", "real4"),
        _in("id", "int"), _out("x_out", "real4"), _out("v_out", "real4"),
        _out("p0_out", "real4"), _out("id_out", "int"))),
    Kernel("pbf_gather_positions", PER_PARTICLE, (
        N, _in("order", "int"), _in("pos", "real4"), _in("id", "int"),
        _out("pos_out", "real4"), _out("id_out", "int"))),
    Kernel("pbf_lambda", PER_PARTICLE_GROUP, (
        N, CONSTS_ARG, OBSTACLES_ARG, _in("p0", "real4"), _in("p", "real4"), START,
        _out("lambda_out", "real"), _out("rho_out", "real"))),
    Kernel("pbf_delta", PER_PARTICLE_GROUP, (
        N, CONSTS_ARG, OBSTACLES_ARG, _in("p0", "real4"), _in("p", "real4"), START,
        _in("lambdas", "real"), _out("p_out", "real4", nullable=True),
        _out("delta_out", "real4", nullable=True),
        Arg("p_prev", "real4", "in", True, True), Arg("solver", "double", "in", False, True),
        Arg("lambda_sum", "real", "inout", True, True))),
    Kernel("pbf_gather_lambda", PER_PARTICLE, (
        N, _in("order", "int"), _inout("lambda_sum", "real"), _out("lambda_out", "real")),
        term="warm_start"),
    Kernel("pbf_residual_parts", Shape("parts"), (
        N, CONSTS_ARG, Arg("parts", "int"), _in("rho", "real"),
        _out("parts_out", "double", False)), term="chebyshev"),
    Kernel("pbf_sum_parts", Shape("outputs"), (
        Arg("n_parts", "int"), Arg("outputs", "int"), _in("parts", "double", False),
        _out("parts_out", "double", False)), term="chebyshev"),
    Kernel("pbf_solver_check", Shape(None), (
        Arg("n_parts", "int"), Arg("iteration", "int"), CONSTS_ARG, _in("parts", "double", False),
        _inout("solver", "double", False)), term="chebyshev"),
    Kernel("pbf_collide", PER_PARTICLE, (
        N, CONSTS_ARG, OBSTACLES_ARG, _in("p", "real4"), _out("p_out", "real4"))),
    Kernel("pbf_update_velocity", PER_PARTICLE, (
        N, CONSTS_ARG, OBSTACLES_ARG, _in("x", "real4"), _in("p", "real4"),
        _out("v_out", "real4"))),
    Kernel("pbf_commit", PER_PARTICLE, (N, _out("x", "real4"), _in("p", "real4"))),
    # ---- moving obstacles (pbfcli.motion)
    Kernel("pbf_move_boundaries", Shape("width"), (
        Arg("width", "int"), Arg("first", "int"), Arg("row", "int"),
        _in("table", "real", False), _out("obstacles_out", "real", False)), term="motion"),
    # ---- emitters and sinks (pbfcli.inflow): the state compacted and extended on the device
    Kernel("pbf_sink_keep", PER_PARTICLE, (
        N, _in("x", "real4"), _in("id", "int"), Arg("n_sinks", "int"),
        _in("sinks", "double", False), _out("keep_out", "int", False)), term="inflow"),
    Kernel("pbf_compact", PER_PARTICLE, (
        N, _in("rank", "int", False), _in("id", "int"), _in("x", "real4"), _in("v", "real4"),
        _out("x_out", "real4"), _out("v_out", "real4"), _out("id_out", "int")), term="inflow"),
    Kernel("pbf_inlet_near", PER_PARTICLE, (
        N, _in("x", "real4"), _in("v", "real4"), _in("place", "double", False),
        Arg("room", "int"), _inout("found", "int", False), _out("x_out", "real4", False),
        _out("v_out", "real4", False)), term="inflow"),
    Kernel("pbf_density", PER_PARTICLE_GROUP, (
        N, CONSTS_ARG, OBSTACLES_ARG, _in("pos", "real4"), START, _out("rho_out", "real"))),
    Kernel("pbf_frame_export", PER_PARTICLE, (
        N, CONSTS_ARG, _in("x", "real4"), _in("v", "real4"), _in("id", "int"),
        _in("rho", "real"), _in("rho_id", "int"), _out("state_out", "real"),
        _out("world_out", "real"), _out("velocity_out", "real"), _out("density_out", "real"))),
    Kernel("pbf_frame_sums", Shape("threads"), (
        N, CONSTS_ARG, Arg("threads", "int"), _in("x", "real4"), _in("v", "real4"),
        _in("rho", "real"), _out("sums_out", "double", False))),
    Kernel("pbf_vorticity_omega", PER_PARTICLE_GROUP, (
        N, CONSTS_ARG, _in("p0", "real4"), _in("p", "real4"), START, _in("v", "real4"),
        _out("omega_out", "real4")), term="vorticity"),
    Kernel("pbf_vorticity_apply", PER_PARTICLE_GROUP, (
        N, CONSTS_ARG, _in("p0", "real4"), _in("p", "real4"), START, _in("omega", "real4"),
        _inout("v", "real4")), term="vorticity"),
    Kernel("pbf_viscosity", PER_PARTICLE_GROUP, (
        N, CONSTS_ARG, _in("p0", "real4"), _in("p", "real4"), START, _in("v", "real4"),
        _out("v_out", "real4")), term="viscosity"),
)}


# ---------------------------------------------------------------------------------- CUDA text
_PRECISION = """\
#if PBF_DOUBLE
typedef double real;
#if defined(__CUDACC_VER_MAJOR__) && __CUDACC_VER_MAJOR__ >= 13
typedef double4_32a real4;  // xyz used, w padding: one 32-byte access per particle
#else
typedef double4 real4;
#endif
#else
typedef float real;
typedef float4 real4;  // xyz used, w padding: one 16-byte access per particle
#endif
"""


def _c_fields(fields: tuple[Field, ...]) -> list[str]:
    decls = [f"real {f.name};" if f.width == 1 else f"real {f.name}[{f.width}];" for f in fields]
    return [f"    {decl:<24}  // {f.doc}".rstrip() if f.doc else f"    {decl}"
            for decl, f in zip(decls, fields)]


def _c_struct(name: str, fields: tuple[Field, ...]) -> list[str]:
    return [f"struct {name} {{", *_c_fields(fields), "};"]


def cuda_header() -> str:
    """The generated declarations every stage is compiled with (after the variant's switches,
    before common.cuh): precision types, ``struct PbfConsts``, the obstacle and motion records
    (``struct PbfObstacle``, ``struct PbfMotion``), the scan's tile sizes and every kernel's
    ``PBF_KERNEL_<name>`` signature."""
    width = max(len(f"{c.ctype} {c.name};") for c in CONSTS)
    fields = "\n".join(f"    {f'{c.ctype} {c.name};':<{width}}  // {c.doc}" for c in CONSTS)
    kinds = [f"#define PBF_OBSTACLE_{kind.upper()} {code}" for kind, code in OBSTACLE_KINDS.items()]
    shapes = [line for kind, shape in OBSTACLE_SHAPES.items()
              for line in _c_struct(f"PbfObstacle_{kind}", shape)]
    union = [f"        PbfObstacle_{kind} {kind};" for kind in OBSTACLE_SHAPES]
    signatures = [f"#define PBF_KERNEL_{k.name} {k.c_signature()}" for k in KERNELS.values()]
    return "\n".join([
        "// ---- generated from pbfcli/backends/abi.py: do not edit",
        "#define PBF_ABI 1",
        _PRECISION,
        "// Everything a kernel needs that is derived once per scene (SimParams), uploaded once",
        "// into device memory and read through one pointer.",
        "struct PbfConsts {", fields, "};",
        "",
        "// an obstacle record (pack_obstacles): kind code, the kind's shape, motion offset",
        *kinds, *shapes,
        "struct PbfObstacle {",
        *_c_fields((OBSTACLE_KIND,)),
        "    union {  // the kind's", *union, "    };",
        *_c_fields((OBSTACLE_MOTION,)),
        "};",
        "// a moving obstacle's pose and velocity at the step (motion_rows)",
        *_c_struct("PbfMotion", MOTION_FIELDS),
        f"#define PBF_MESH_HEADER {MESH_HEADER}",
        "",
        "// a row of the frame's sums (frame.cu; pbfcli/metrics.py FRAME_SUMS): column indices",
        f"#define PBF_FRAME_SUMS {len(FRAME_SUMS)}",
        *[f"#define PBF_SUM_{name.upper()} {i}" for i, name in enumerate(FRAME_SUMS)],
        "",
        "// the cell-table scan (grid.cu): threads per block, keys per thread, keys per block",
        f"#define PBF_SCAN_THREADS {SCAN_THREADS}",
        f"#define PBF_SCAN_ITEMS {SCAN_ITEMS}",
        f"#define PBF_SCAN_TILE {SCAN_TILE}",
        "",
        "// the residual sums of the Chebyshev iteration (lambda.cu): values per thread, and the",
        "// slots of its state array (doubles)",
        f"#define PBF_RESIDUAL_CHUNK {RESIDUAL_CHUNK}",
        *[f"#define PBF_SOLVER_{name.upper()} {k}" for k, name in enumerate(SOLVER_SLOTS)],
        f"#define PBF_SOLVER_SLOTS {len(SOLVER_SLOTS)}",
        "",
        "// kernel signatures: a kernel is defined as PBF_KERNEL(pbf_name) { body }",
        "#define PBF_KERNEL(name) PBF_KERNEL_##name",
        *signatures,
        "// ---- end of generated declarations",
        "",
    ])


# ---------------------------------------------------------------------------------- launching
class LaunchError(TypeError):
    """A launch whose arguments do not match the kernel's declaration."""


_MISSING = object()


class BoundKernel:
    """A kernel of one variant, ready to launch: named arguments -> (blocks, threads, args).

    ``common`` holds the arguments a backend's launches share (scene constants, cell tables),
    bound once; a launch names the others. The check is cheap (names, count, dtype, rows per
    particle) and runs before anything reaches a device; ints become int32, None the device's
    ``null`` pointer.
    """

    def __init__(self, kernel: Kernel, real: np.dtype, block: int, lanes: int, null=None,
                 common: dict | None = None):
        self.kernel = kernel
        self.names = frozenset(a.name for a in kernel.args)
        shape = kernel.shape
        self.block = block if shape.block == "PBF_BLOCK" else SCAN_THREADS
        self.lanes = lanes if shape.lanes else 1  # threads per counted item
        self._per_block = self.block * shape.items
        names = [a.name for a in kernel.args]
        self._count = None if shape.count is None else names.index(shape.count)
        self._null = null
        common = common or {}
        elem = {"real": np.dtype(real), "real4": np.dtype(real), "int": np.dtype(np.int32),
                "double": np.dtype(np.float64), "PbfConsts": np.dtype(np.uint8)}
        def shared(arg):  # a bound int is converted once
            value = common.get(arg.name, _MISSING)
            return np.int32(value) if arg.access == "value" and value is not _MISSING else value

        self._checks = tuple((a.name, shared(a), a.access == "value", elem[a.elem],
                              a.elem == "real4", a.per_particle, a.nullable) for a in kernel.args)

    def prepare(self, args: dict) -> tuple[int, int, tuple]:
        """(blocks, threads per block, arguments in order) of a launch, after checking them."""
        if not self.names.issuperset(args):
            self._wrong_names(args)
        values = []
        for name, default, is_value, dtype, is_vec4, per_particle, nullable in self._checks:
            value = args.get(name, default)
            if is_value:
                if value is _MISSING:
                    self._wrong_names(args)
                values.append(value if value is default else np.int32(value))
            elif value is None:
                if not nullable:
                    raise LaunchError(f"{self.kernel.name}: argument {name!r} may not be None")
                values.append(self._null)
            elif value is _MISSING:
                self._wrong_names(args)
            elif (value.dtype != dtype or (is_vec4 and value.shape[1:] != (4,))
                  or (per_particle and value.shape[0] != values[0])):
                want = "[n, 4]" if is_vec4 else "[n]" if per_particle else ""
                raise LaunchError(f"{self.kernel.name}: argument {name!r} is {value.dtype}"
                                  f"{list(value.shape)}, expected {dtype}{want}"
                                  + (f" (n = {values[0]})" if per_particle else ""))
            else:
                values.append(value)
        blocks = 1
        if self._count is not None:
            blocks = max(1, -(-int(values[self._count]) * self.lanes // self._per_block))
        return blocks, self.block, tuple(values)

    def _wrong_names(self, args: dict):
        order = [c[0] for c in self._checks]
        missing = [c[0] for c in self._checks if c[0] not in args and c[1] is _MISSING]
        unknown = sorted(set(args) - self.names)
        problems = ([f"missing {', '.join(missing)}"] if missing else []) + \
                   ([f"unknown {', '.join(unknown)}"] if unknown else [])
        raise LaunchError(f"{self.kernel.name}({', '.join(order)}): {'; '.join(problems)}")


def kernels_of(variant) -> tuple[Kernel, ...]:
    """The kernels a variant exports (a kernel of a term that is off does not exist)."""
    return tuple(k for k in KERNELS.values() if k.term is None or getattr(variant, k.term))


if __name__ == "__main__":  # pragma: no cover - a reader's tool
    print(cuda_header())
