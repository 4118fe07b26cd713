"""The NumPy/SciPy backend: the readable reference the CUDA kernels are tested against.

Every neighbour sum is a sparse matrix-vector product over the step's pair list
(:class:`pbfcli.neighbors.NeighborPairs`); there is no Python loop over particles or pairs.
Pair quantities are computed once per unordered pair (i < j) and used for both particles.
"""

from __future__ import annotations

import platform

import numpy as np

from ..boundary_akinci2012 import wall_terms
from ..neighbors import NeighborPairs
from ..params import SimParams
from ..shapes import obstacle_distance, surface_velocity
from ..solver import ChebyshevSchedule
from .base import READABLE, Backend


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two [3, K] arrays."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _norm(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->j", a, a))


class PairKernels:
    """poly6 W (K1) and spiky grad W (K2) of every pair at the current positions.

    Component arrays are stored as rows ([3, M]) so that each is contiguous for the sparse sums.
    """

    def __init__(self, params: SimParams, pairs: NeighborPairs, p_rows: np.ndarray):
        f = p_rows.dtype.type
        h = f(params.h)
        # r_ij = p_i - p_j, [3, M]; np.take is several times faster than fancy indexing here
        self.d = np.take(p_rows, pairs.first, axis=1) - np.take(p_rows, pairs.second, axis=1)
        r2 = np.einsum("ij,ij->j", self.d, self.d)
        q = np.maximum(f(params.kernel_h2) - r2, 0)
        self.w = f(params.poly6_coeff) * q * q * q  # K1, zero beyond h
        r = np.sqrt(r2)
        reach = np.maximum(h - r, 0)
        # K2; exactly 0 at r = 0 (d = 0 there) and beyond h (reach = 0)
        scale = f(params.spiky_coeff) * reach * reach / np.where(r > 0, r, 1)
        self.grad = self.d * scale  # [3, M]


class NumpyBackend(Backend):
    """All stages in NumPy/SciPy, in ``params.dtype`` (float32 or float64).

    Particle arrays are stored as components in rows ([3, N], structure of arrays) so that the
    gathers and sparse sums run over contiguous memory.
    """

    name = "numpy"

    def __init__(self, params: SimParams, n_particles: int, capacity: int | None = None):
        """``capacity``: the most particles :meth:`resize` gives it (host arrays follow the
        count, so it is only kept)."""
        super().__init__(params, n_particles)
        self.capacity = capacity
        dt = params.dtype
        self._allocate(self.n)
        self._gravity = np.asarray(params.gravity, dtype=dt)[:, None]
        self._upper = np.asarray(params.domain_size, dtype=dt)[:, None]
        self._f = dt.type  # scalar constructor in the working precision
        solver = params.solver
        self._scaled = solver is not None and solver.scaled
        self._schedule = ChebyshevSchedule(solver) if solver and solver.chebyshev else None
        self._weight = 1.0  # Chebyshev weight of the coming apply_delta (1: plain)
        self.p_prev = self.p  # positions of the iteration before (Chebyshev)
        self._fallbacks_reported = 0
        # warm start: the lambda this step's apply_delta used, summed (handed to the next step)
        self.lam_sum = np.zeros(self.n, dtype=dt) if solver and solver.warm_start else None
        self.place_boundaries(0.0)

    def _allocate(self, n: int) -> None:
        """The particle arrays for ``n`` particles (state, lambda, density, delta)."""
        dt = self.params.dtype
        self.n = int(n)
        self.x = np.zeros((3, self.n), dtype=dt)
        self.v = np.zeros((3, self.n), dtype=dt)
        self.p = np.zeros((3, self.n), dtype=dt)
        self.p_prev = self.p
        self.lam = np.zeros(self.n, dtype=dt)
        self.rho = np.zeros(self.n, dtype=dt)
        self.delta = np.zeros((3, self.n), dtype=dt)
        self.pairs: NeighborPairs | None = None

    def resize(self, n_particles):
        # (a warm start's summed lambda is per particle: scenes that resize have none)
        self._allocate(n_particles)

    @property
    def device(self) -> str:
        return f"CPU ({platform.processor() or platform.machine()}, NumPy {np.__version__})"

    # ------------------------------------------------------------------ state transfer
    def set_state(self, positions, velocities):
        self.x[:] = np.asarray(positions).T
        self.v[:] = np.asarray(velocities).T
        self.p[:] = self.x

    def get_state(self):
        return self.x.T.copy(), self.v.T.copy()

    def carried_state(self):
        return {} if self.lam_sum is None else {"lambda_sum": self.lam_sum.copy()}

    def set_carried_state(self, arrays):
        if self.lam_sum is None:
            return super().set_carried_state(arrays)
        self.lam_sum[:] = arrays["lambda_sum"]

    def read(self, name):
        arrays = {"position": self.x, "velocity": self.v, "predicted": self.p,
                  "lambda": self.lam, "density": self.rho, "delta": self.delta}
        if name not in arrays:
            raise KeyError(f"unknown array {name!r}; readable: {', '.join(READABLE)}")
        return arrays[name].T.copy()

    def frame_density(self):
        return self._density(NeighborPairs(self.x.T, self.params.h), self.x)

    def _density(self, pairs: NeighborPairs, p: np.ndarray) -> np.ndarray:
        prm, f = self.params, self._f
        k = PairKernels(prm, pairs, p)
        wall_rho, _ = self._wall_terms(p)
        return f(prm.mass) * (f(prm.w_self) + pairs.symmetric_sum(k.w)) + wall_rho  # E1

    def _boundaries(self, p: np.ndarray):
        """(distance, unit normal into the fluid) of every wall and obstacle at points p.

        A domain wall's normal is one [3, 1] column; an obstacle's is [3, N].
        """
        upper = self._upper[:, 0]
        for a in range(3):
            normal = np.zeros((3, 1), dtype=p.dtype)
            normal[a] = 1
            yield p[a], normal  # lower wall: normal +e_a
            yield upper[a] - p[a], -normal
        for obs, pose in zip(self.params.obstacles, self.poses):
            yield obstacle_distance(obs, p, pose)

    def _wall_terms(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Density and sum_j grad W that the fluid beyond walls and obstacles adds (E1, E3;
        pbfcli.boundary_akinci2012)."""
        prm = self.params
        return wall_terms(self._boundaries(p), p, prm.h, prm.wall_rest_density,
                          prm.wall_number_density)

    # ------------------------------------------------------------------ stages
    def predict(self):
        f = self._f
        self.v += f(self.params.dt) * self._gravity
        self.p[:] = self.x + f(self.params.dt) * self.v

    def find_neighbors(self):
        self.pairs = NeighborPairs(self.p.T, self.params.h)

    def compute_lambda(self):
        prm, f, pairs = self.params, self._f, self.pairs
        k = PairKernels(prm, pairs, self.p)
        wall_rho, wall_grad = self._wall_terms(self.p)
        self.rho = f(prm.mass) * (f(prm.w_self) + pairs.symmetric_sum(k.w)) + wall_rho  # E1
        constraint = np.maximum(self.rho / f(prm.rest_density) - 1, 0)  # E2, unilateral
        scale = f(prm.volume)  # grad_pk C_i = (m / rho0) grad W (E3 with E1's mass)
        grad_i = np.stack([pairs.antisymmetric_sum(k.grad[a]) for a in range(3)]) + wall_grad
        grad_sq = np.einsum("ij,ij->j", k.grad, k.grad)
        denom = scale * scale * (np.einsum("ij,ij->j", grad_i, grad_i)
                                 + pairs.symmetric_sum(grad_sq))
        self.lam = -constraint / (denom + f(prm.relaxation))  # E4
        self._grad_i = grad_i
        self._kernels = k

    def apply_delta(self):
        prm, f, pairs, k = self.params, self._f, self.pairs, self._kernels
        weight = None
        if prm.tensile is not None:  # E5
            weight = -f(prm.tensile.k) * (k.w * f(prm.tensile.inv_w_dq)) ** prm.tensile.n
        delta = np.empty_like(self.p)
        for a in range(3):  # E6: sum_j (lambda_i + lambda_j + s_corr) grad W_ij
            g = k.grad[a]
            total = self.lam * self._grad_i[a] + pairs.antisymmetric_sum(g, self.lam)
            if weight is not None:
                total += pairs.antisymmetric_sum(weight * g)
            delta[a] = total
        delta *= f(prm.volume)
        if self._scaled:  # over-relaxation (pbfcli.solver)
            delta *= f(prm.solver.omega)
            if prm.solver.average:
                delta *= f(1) / self._constraint_counts()
        self.delta = delta
        corrected = self.p + delta
        self._collide(corrected)
        if self._weight != 1.0:  # Chebyshev: p_prev + w (p̂ - p_prev) (pbfcli.solver)
            corrected = self.p_prev + f(self._weight) * (corrected - self.p_prev)
            self._collide(corrected)
        self.p_prev, self.p = self.p, corrected
        self._weight = 1.0
        if self.lam_sum is not None:
            self.lam_sum += self.lam

    def warm_start(self):
        previous, self.lam_sum = self.lam_sum, None  # the warm pass is not summed
        self.compute_lambda()  # the pair kernels at p; its lambda is replaced
        self.lam = previous
        self.apply_delta()
        self.lam_sum = np.zeros_like(previous)

    def _constraint_counts(self) -> np.ndarray:
        """n_i: the density constraints that move particle i, its own and its neighbours'."""
        pairs = self.pairs
        counts = np.bincount(pairs.first, minlength=self.n) \
            + np.bincount(pairs.second, minlength=self.n) + 1
        return counts.astype(self.p.dtype)

    def solver_check(self, iteration):
        excess = self.rho.astype(np.float64) / self.params.rest_density - 1.0
        residual = float(np.sum(np.maximum(excess, 0.0)))
        self._weight = self._schedule.weight(iteration, residual)

    def solver_fallbacks(self):
        if self._schedule is None:
            return 0
        total = self._schedule.fallbacks
        new, self._fallbacks_reported = total - self._fallbacks_reported, total
        return new

    def enforce_boundaries(self):
        self._collide(self.p)

    def _collide(self, p: np.ndarray) -> None:
        for obs, pose in zip(self.params.obstacles, self.poses):
            dist, normal = obstacle_distance(obs, p, pose)
            inside = dist < 0
            p[:, inside] -= dist[inside] * normal[:, inside]
        np.clip(p, 0, self._upper, out=p)

    def update_velocity(self):
        prm, f = self.params, self._f
        v = (self.p - self.x) / f(prm.dt)
        keep_normal, keep_tangent = f(prm.keep_normal), f(prm.keep_tangent)
        tol = f(prm.contact_tolerance)
        for a in range(3):  # domain walls, normal +e_a at the lower wall, -e_a at the upper
            others = [b for b in range(3) if b != a]
            for touching, into in ((self.p[a] <= tol, v[a] <= 0),
                                   (self.p[a] >= self._upper[a, 0] - tol, v[a] >= 0)):
                hit = touching & into
                if hit.any():
                    v[a, hit] *= keep_normal
                    v[np.ix_(others, np.flatnonzero(hit))] *= keep_tangent
        for obs, pose in zip(prm.obstacles, self.poses):
            dist, normal = obstacle_distance(obs, self.p, pose)
            if obs.motion is not None:  # restitution and friction act relative to the surface
                moving = surface_velocity(pose, self.p)
                rel = v - moving
                vn = rel[0] * normal[0] + rel[1] * normal[1] + rel[2] * normal[2]
                hit = (dist <= tol) & (vn <= 0)
                if hit.any():
                    vn_hit, n_hit = vn[hit], normal[:, hit]
                    tangent = rel[:, hit] - vn_hit * n_hit
                    v[:, hit] = moving[:, hit] + (keep_tangent * tangent
                                                  + keep_normal * vn_hit * n_hit)
                continue
            vn = np.einsum("ij,ij->j", v, normal)
            hit = (dist <= tol) & (vn <= 0)
            if hit.any():
                vn_hit, n_hit = vn[hit], normal[:, hit]
                tangent = v[:, hit] - vn_hit * n_hit
                v[:, hit] = keep_tangent * tangent + keep_normal * vn_hit * n_hit
        self.v = self._limit_speed(v)

    def _limit_speed(self, v: np.ndarray) -> np.ndarray:
        """Scale down velocities faster than params.speed_limit, direction kept (as the
        kernels' limit_speed): the direction comes from v over its largest component, so that
        finite components whose |v|^2 overflows keep |v| = limit; an infinite one gives NaN."""
        limit = self._f(self.params.speed_limit)
        with np.errstate(over="ignore", invalid="ignore"):  # the overflow this handles
            fast = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > limit * limit
            if fast.any():
                u = v[:, fast] / np.abs(v[:, fast]).max(axis=0)  # |u| in [1, sqrt 3]
                v[:, fast] = u * (limit / np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]))
        return v

    def apply_vorticity(self):
        prm, f, pairs = self.params, self._f, self.pairs
        k = PairKernels(prm, pairs, self.p)
        vol = f(prm.volume)
        # E7: omega_i = sum_j v_ij x grad_pj W(p_i - p_j) = sum_j grad W_ij x (v_j - v_i);
        # the pair term is the same for i and j, so one symmetric sum per component.
        rel_v = np.take(self.v, pairs.second, axis=1) - np.take(self.v, pairs.first, axis=1)
        curl = _cross(k.grad, rel_v)
        omega = vol * np.stack([pairs.symmetric_sum(curl[a]) for a in range(3)])
        # eta = grad |omega|, SPH difference form: sum_j (|w_j| - |w_i|) grad W_ij (symmetric).
        mag = _norm(omega)
        diff = (mag[pairs.second] - mag[pairs.first]) * k.grad
        eta = vol * np.stack([pairs.symmetric_sum(diff[a]) for a in range(3)])
        eta_len = _norm(eta)
        has_dir = eta_len > f(prm.eta_floor) * np.maximum(f(1), mag)  # |eta| = 0: no force
        direction = np.where(has_dir, eta / np.where(has_dir, eta_len, 1), 0)
        self.v = self._limit_speed(
            self.v + f(prm.vorticity_scale) * _cross(direction, omega))

    def apply_viscosity(self):
        prm, f, pairs = self.params, self._f, self.pairs
        k = PairKernels(prm, pairs, self.p)
        # E8: v_i += c sum_j (m / rho0) (v_j - v_i) W_ij; the pair term flips sign for j.
        rel_v = (np.take(self.v, pairs.second, axis=1) - np.take(self.v, pairs.first, axis=1)) * k.w
        change = np.stack([pairs.antisymmetric_sum(rel_v[a]) for a in range(3)])
        self.v = self._limit_speed(self.v + f(prm.xsph_scale) * change)

    def commit_positions(self):
        self.x[:] = self.p
