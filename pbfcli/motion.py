"""Kinematic motion of obstacles and walls: a rigid pose and its velocity as a function of time.

A motion is prescribed, never computed from the fluid: the pose of a moving obstacle at time t
is a pure function of t (so ``--resume`` continues bit for bit). The host evaluates it once per
solver step, for the step's end time, and every backend reads the same numbers.

Pose: body coordinates x_b map to solver coordinates as x = R x_b + t (R a rotation). At a
point x the surface moves with

    v_s(x) = v + omega x (x - t)          (rigid-body velocity; v = dt/dt, omega from dR/dt R^T)

The body frame is the solver frame at time 0 for ``oscillate`` and ``rotate`` (their pose at
t = 0 is the identity); ``keyframes`` give displacements and angles relative to the obstacle as
the scene states it.

Motions (scene keys ``motion = { type = ..., ... }``):

* ``oscillate``: x(t) = axis A sin(2 pi t / T), a translation along the unit axis;
* ``rotate``: rotation by angular_velocity t (rad) about the axis through center;
* ``keyframes``: displacements ``positions`` and/or angles ``angles`` (degrees, about ``axis``
  through ``center``) at ``times``, held before the first and after the last key, interpolated
  linearly or by smoothstep (3u^2 - 2u^3, velocity continuous, zero at each key).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose:
    """A rigid pose (body -> solver coordinates) and its velocity at one time."""

    rotation: np.ndarray  # [3, 3] R
    translation: np.ndarray  # [3] t
    velocity: np.ndarray  # [3] dt/dt
    omega: np.ndarray  # [3] angular velocity

    def to_solver(self, x_body: np.ndarray) -> np.ndarray:
        """Body points [3, K] in solver coordinates."""
        return self.rotation @ x_body + self.translation[:, None]

    def to_body(self, x: np.ndarray) -> np.ndarray:
        """Solver points [3, K] in body coordinates: R^T (x - t)."""
        return self.rotation.T @ (x - self.translation[:, None])

    def surface_velocity(self, x: np.ndarray) -> np.ndarray:
        """v + omega x (x - t) at solver points [3, K]."""
        r = x - self.translation[:, None]
        return self.velocity[:, None] + np.cross(self.omega, r.T).T


IDENTITY = Pose(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3))


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix by ``angle`` (rad) about the unit ``axis``."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def euler_degrees(angles) -> np.ndarray:
    """Rotation of ``rotate = [rx, ry, rz]`` (degrees): about x, then y, then z (fixed axes)."""
    rx, ry, rz = (math.radians(a) for a in angles)
    ex, ey, ez = np.eye(3)
    return rotation_about(ez, rz) @ rotation_about(ey, ry) @ rotation_about(ex, rx)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class Motion:
    """A prescribed motion in solver coordinates (see the module docstring)."""

    kind: str  # "oscillate" | "rotate" | "keyframes"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)  # unit
    amplitude: float = 0.0
    period: float = 1.0
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)  # solver coordinates
    angular_velocity: float = 0.0
    times: tuple[float, ...] = ()
    positions: tuple[tuple[float, float, float], ...] = ()  # displacements (m)
    angles: tuple[float, ...] = ()  # radians
    smooth: bool = False

    @classmethod
    def from_table(cls, table: dict, origin: np.ndarray) -> "Motion":
        """A validated scene table (``motion = {...}``) with world ``center`` made solver."""
        kind = table["type"]
        axis = tuple(_unit(table.get("axis", [0.0, 0.0, 1.0])))
        center = tuple(np.asarray(table.get("center", origin), dtype=np.float64) - origin)
        if kind == "oscillate":
            return cls(kind, axis, amplitude=table["amplitude"], period=table["period"])
        if kind == "rotate":
            return cls(kind, axis, center=center, angular_velocity=table["angular_velocity"])
        return cls(kind, axis, center=center, times=tuple(table["times"]),
                   positions=tuple(tuple(p) for p in table.get("positions", [])),
                   angles=tuple(math.radians(a) for a in table.get("angles", [])),
                   smooth=table.get("interpolation", "linear") == "smooth")

    def pose(self, t: float) -> Pose:
        """The pose and its velocity at time t (s)."""
        axis = np.asarray(self.axis)
        if self.kind == "oscillate":
            w = 2.0 * math.pi / self.period
            return Pose(np.eye(3), axis * (self.amplitude * math.sin(w * t)),
                        axis * (self.amplitude * w * math.cos(w * t)), np.zeros(3))
        if self.kind == "rotate":
            return self._about_center(self.angular_velocity * t, self.angular_velocity,
                                      np.zeros(3), np.zeros(3))
        shift, speed = self._interpolate(self.positions, t, 3)
        angle, spin = self._interpolate(self.angles, t, 0)
        return self._about_center(float(angle), float(spin), shift, speed)

    def _about_center(self, angle, spin, shift, speed) -> Pose:
        """Rotation by ``angle`` about the axis through center, then a displacement."""
        axis, c = np.asarray(self.axis), np.asarray(self.center)
        rot = rotation_about(axis, angle)
        omega = axis * spin
        # x = c + R (x_b - c) + shift: t = c - R c + shift; dt/dt = -omega x (R c) + speed
        return Pose(rot, c - rot @ c + shift, speed - np.cross(omega, rot @ c), omega)

    def _interpolate(self, values, t: float, width: int):
        """(value, rate) of keyframe values at t; zeros when there are none."""
        zero = np.zeros(width) if width else 0.0
        if not values:
            return zero, zero
        times, vals = self.times, np.asarray(values, dtype=np.float64)
        if t <= times[0]:
            return vals[0], zero
        if t >= times[-1]:
            return vals[-1], zero
        k = int(np.searchsorted(times, t, side="right")) - 1
        span = times[k + 1] - times[k]
        u = (t - times[k]) / span
        if self.smooth:  # smoothstep: s = 3u^2 - 2u^3, ds/du = 6u (1 - u)
            s, ds = u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u)
        else:
            s, ds = u, 1.0
        step = vals[k + 1] - vals[k]
        return vals[k] + s * step, step * (ds / span)

    def max_speed(self, extent: float) -> float:
        """An upper bound of the surface speed within ``extent`` (m) of the rotation centre
        (or anywhere, for a translation)."""
        if self.kind == "oscillate":
            return abs(self.amplitude) * 2.0 * math.pi / self.period
        if self.kind == "rotate":
            return abs(self.angular_velocity) * extent
        top = 0.0
        for k in range(len(self.times) - 1):
            span = self.times[k + 1] - self.times[k]
            peak = 1.5 if self.smooth else 1.0  # smoothstep's largest ds/du
            if self.positions:
                step = np.subtract(self.positions[k + 1], self.positions[k])
                top = max(top, peak * float(np.linalg.norm(step)) / span)
            if self.angles:
                top = max(top, peak * abs(self.angles[k + 1] - self.angles[k]) / span * extent)
        return top
