"""Obstacle shapes and their signed distances (§3), written once for the Python backends.

An :class:`Obstacle` is a sphere, a box, a plane or a mesh in solver coordinates, in its body
frame (where it is at time 0 when it moves), read by name: ``centre``/``radius``,
``lower``/``upper``, ``point``/``normal``, or ``sdf`` for a mesh.

The formulas are plain arithmetic and ``np.sqrt``/``np.abs``/``np.maximum``/``np.minimum`` of
components, so one source serves NumPy arrays (:func:`obstacle_distance`, used by the NumPy
backend and the initial lattice) and Numba's scalars (the Numba backend compiles the same
functions with ``numba.njit``). What the array libraries force apart is only the choice of a
normal's branch: NumPy selects with masks, a scalar loop branches. CUDA has its own copy in
kernels/common.cuh.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .mesh import MeshSDF
from .motion import IDENTITY, Motion, Pose


@dataclass(frozen=True)
class Obstacle:
    """An obstacle in solver coordinates (its body frame: where it is at time 0, when moving).

    ``a`` and ``b`` are the two vectors of the obstacle's record (pbfcli.backends.abi); code
    reads them through the named accessors of its shape. Build one with :meth:`sphere`,
    :meth:`box`, :meth:`plane` or :meth:`mesh`.
    """

    kind: str  # "sphere" | "box" | "plane" | "mesh"
    a: tuple[float, float, float]  # sphere centre | box lower | plane point | mesh grid origin
    b: tuple[float, float, float]  # (radius, 0, 0) | box upper | unit normal | (grid spacing, 0, 0)
    motion: Motion | None = None  # prescribed motion (pbfcli.motion); None = static
    sdf: MeshSDF | None = field(default=None, compare=False)  # mesh: its distance field

    @classmethod
    def sphere(cls, centre, radius: float, motion: Motion | None = None) -> "Obstacle":
        return cls("sphere", as_vec3(centre), (float(radius), 0.0, 0.0), motion)

    @classmethod
    def box(cls, lower, upper, motion: Motion | None = None) -> "Obstacle":
        return cls("box", as_vec3(lower), as_vec3(upper), motion)

    @classmethod
    def plane(cls, point, normal, motion: Motion | None = None) -> "Obstacle":
        """A half-space; ``normal`` (unit) points out of it, towards the fluid."""
        return cls("plane", as_vec3(point), as_vec3(normal), motion)

    @classmethod
    def mesh(cls, sdf: MeshSDF, motion: Motion | None = None) -> "Obstacle":
        return cls("mesh", sdf.origin, (sdf.spacing, 0.0, 0.0), motion, sdf)

    def _of(self, kind: str, value):
        if self.kind != kind:
            raise AttributeError(f"a {self.kind} obstacle has no {kind}'s fields")
        return value

    @property
    def centre(self) -> tuple[float, float, float]:
        """A sphere's centre."""
        return self._of("sphere", self.a)

    @property
    def radius(self) -> float:
        """A sphere's radius."""
        return self._of("sphere", self.b[0])

    @property
    def lower(self) -> tuple[float, float, float]:
        """A box's lower corner."""
        return self._of("box", self.a)

    @property
    def upper(self) -> tuple[float, float, float]:
        """A box's upper corner."""
        return self._of("box", self.b)

    @property
    def point(self) -> tuple[float, float, float]:
        """A point on a plane."""
        return self._of("plane", self.a)

    @property
    def normal(self) -> tuple[float, float, float]:
        """A plane's unit normal, towards the fluid."""
        return self._of("plane", self.b)

    def pose(self, t: float) -> Pose:
        """Body -> solver pose and its velocity at time t (the identity when static)."""
        return IDENTITY if self.motion is None else self.motion.pose(t)


def as_vec3(a) -> tuple[float, float, float]:
    """Three numbers as a tuple of Python floats (how parameters hold a vector)."""
    return tuple(float(x) for x in a)


# ------------------------------------------------- one source for NumPy arrays and Numba scalars
def sphere_distance(rx, ry, rz, radius):
    """(signed distance, |r|) of a sphere at r = p - centre: d = |r| - radius."""
    length = np.sqrt(rx * rx + ry * ry + rz * rz)
    return length - radius, length


def plane_distance(rx, ry, rz, nx, ny, nz):
    """Signed distance of a plane at r = p - point, n its unit normal: d = r . n."""
    return rx * nx + ry * ny + rz * nz


def box_excess(rx, ry, rz, hx, hy, hz):
    """e = |r| - half extent per axis, r = p - centre: how far p is beyond each face pair."""
    return np.abs(rx) - hx, np.abs(ry) - hy, np.abs(rz) - hz


def box_distance(ex, ey, ez, largest, zero):
    """Signed distance of a box from its excess e (:func:`box_excess`) and ``largest`` = max_a
    e_a: d = |max(e, 0)| + min(max_a e_a, 0); ``zero`` is 0 in the working precision."""
    ox, oy, oz = np.maximum(ex, zero), np.maximum(ey, zero), np.maximum(ez, zero)
    return np.sqrt(ox * ox + oy * oy + oz * oz) + np.minimum(largest, zero)


def rotate(m, x, y, z):
    """R (x, y, z), R given row by row (m = R.flat: m[0..2] its first row)."""
    return (m[0] * x + m[1] * y + m[2] * z, m[3] * x + m[4] * y + m[5] * z,
            m[6] * x + m[7] * y + m[8] * z)


def rotate_back(m, x, y, z):
    """R^T (x, y, z), R given row by row as in :func:`rotate`."""
    return (m[0] * x + m[3] * y + m[6] * z, m[1] * x + m[4] * y + m[7] * z,
            m[2] * x + m[5] * y + m[8] * z)


def rigid_velocity(vx, vy, vz, wx, wy, wz, rx, ry, rz):
    """v + omega x r: a rigid body's velocity at r = p - t from its pose."""
    return vx + (wy * rz - wz * ry), vy + (wz * rx - wx * rz), vz + (wx * ry - wy * rx)


# ------------------------------------------------------------------------------ NumPy arrays
def obstacle_distance(obs: Obstacle, p: np.ndarray,
                      pose: Pose | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (negative inside) and outward unit normal of an obstacle at p [3, K]
    (p's dtype); a moving one's at its ``pose`` (body -> solver, :mod:`pbfcli.motion`): the
    distance is evaluated in its body frame, at R^T (p - t), and the normal turned back by R."""
    if obs.motion is None or pose is None:
        return shape_distance(obs, p)
    rot = pose.rotation.astype(p.dtype).reshape(-1)
    rel = p - pose.translation.astype(p.dtype)[:, None]
    dist, n = shape_distance(obs, np.stack(rotate_back(rot, rel[0], rel[1], rel[2])))
    n = np.broadcast_to(n, p.shape)
    return dist, np.stack(rotate(rot, n[0], n[1], n[2]))


def surface_velocity(pose: Pose, p: np.ndarray) -> np.ndarray:
    """v + omega x (p - t) of a moving obstacle at p [3, K] (p's dtype), as the kernels."""
    v, w = pose.velocity.astype(p.dtype), pose.omega.astype(p.dtype)
    r = p - pose.translation.astype(p.dtype)[:, None]
    return np.stack(rigid_velocity(v[0], v[1], v[2], w[0], w[1], w[2], r[0], r[1], r[2]))


def shape_distance(obs: Obstacle, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance and outward normal of an obstacle's shape at p [3, K], body frame."""
    f = p.dtype.type
    if obs.kind == "mesh":
        return obs.sdf.distance(p)
    if obs.kind == "sphere":
        rel = p - np.asarray(obs.centre, dtype=p.dtype)[:, None]
        dist, length = sphere_distance(rel[0], rel[1], rel[2], f(obs.radius))
        up = np.zeros_like(p)
        up[1] = 1  # a point exactly at the centre leaves upwards
        normal = np.where(length > 0, rel / np.where(length > 0, length, 1), up)
        return dist, normal
    if obs.kind == "plane":
        rel = p - np.asarray(obs.point, dtype=p.dtype)[:, None]
        n = np.asarray(obs.normal, dtype=p.dtype)
        return plane_distance(rel[0], rel[1], rel[2], n[0], n[1], n[2]), \
            np.broadcast_to(n[:, None], p.shape)
    lower = np.asarray(obs.lower, dtype=p.dtype)[:, None]
    upper = np.asarray(obs.upper, dtype=p.dtype)[:, None]
    centre, half = (lower + upper) / 2, (upper - lower) / 2
    rel = p - centre
    excess = np.stack(box_excess(rel[0], rel[1], rel[2], half[0], half[1], half[2]))
    axis = np.argmax(excess, axis=0)  # the face nearest to (or the most outside) the point
    cols = np.arange(p.shape[1])
    normal = np.zeros_like(p)
    normal[axis, cols] = np.where(rel[axis, cols] >= 0, 1, -1)
    return box_distance(excess[0], excess[1], excess[2], excess.max(axis=0), f(0)), normal
