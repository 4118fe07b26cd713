"""The boundary model of Akinci et al. 2012 (§3): walls and obstacles as fluid at rest continued
beyond their surface, which completes the density (E1) and the constraint gradient (E3) of a
particle near them.

Per boundary at distance d < h: F(d), the fraction of the kernel support beyond it
(:func:`wall_density`), and S(d), the size of the integral of grad W over it
(:func:`wall_gradient`); boundaries combine as independent, 1 - prod_k (1 - F_k). Here are the
parameter they need (:func:`wall_lattice_scale`), the NumPy backend's terms
(:func:`wall_terms`, float64 integrals) and the scalar forms the Numba backend compiles
(:func:`wall_fraction`, :func:`wall_strength`, in the working precision as common.cuh's).
"""

from __future__ import annotations

import math

import numpy as np

from .sph_kernels import POLY6, lattice_offsets, poly6


def wall_density(d, h):
    """Fraction of a particle's kernel support (K1) that lies beyond a plane at distance d.

    F(d) = integral of W over the half-space beyond the plane
         = (pi c / 4) integral_d^h (h^2 - z^2)^4 dz with c = 315 / (64 pi h^9); F(0) = 1/2.
    Walls are treated as fluid at rest continuing beyond them (a continuum of boundary
    particles, after Akinci et al. 2012), so that a particle at a wall sees a full neighbourhood
    and resists compression there as it does inside the fluid.
    """
    d = np.clip(np.asarray(d, dtype=np.float64), 0.0, h)

    def antiderivative(z):
        return (h**8 * z - 4 * h**6 * z**3 / 3 + 6 * h**4 * z**5 / 5 - 4 * h**2 * z**7 / 7
                + z**9 / 9)

    return (math.pi / 4) * (POLY6 / h**9) * (antiderivative(h) - antiderivative(d))


def wall_gradient(d, h):
    """|integral of grad W (K2) over the half-space beyond a plane at distance d|.

    By the divergence theorem it is the spiky kernel integrated over the plane:
    S(d) = (30 / h^6) [h (h - d)^4 / 4 - (h - d)^5 / 5]; the vector points towards the wall.
    """
    reach = np.clip(h - np.asarray(d, dtype=np.float64), 0.0, h)
    return 30.0 / h**6 * (h * reach**4 / 4 - reach**5 / 5)


def wall_lattice_scale(spacing: float, h: float, mass: float, rest_density: float) -> float:
    """The lattice's missing density over the continuum's, for a particle s/2 from a wall.

    Scaling the wall terms by it puts the initial lattice at rest next to a wall too.
    """
    offsets = lattice_offsets(spacing, h)
    beyond = offsets[offsets[:, 1] < 0]  # the layers a particle half a spacing above lacks
    missing = mass * float(np.sum(poly6(np.linalg.norm(beyond, axis=1), h)))
    return missing / (rest_density * float(wall_density(spacing / 2, h)))


def wall_terms(boundaries, p: np.ndarray, h: float, rest_density: float,
               number_density: float) -> tuple[np.ndarray, np.ndarray]:
    """Density [N] and sum_j grad W [3, N] that the fluid beyond the boundaries adds at p [3, N]
    (E1, E3), in p's dtype; ``boundaries`` yields (distance [N], unit normal into the fluid,
    [3, 1] or [3, N]) of each, ``rest_density`` and ``number_density`` are rho0 and rho0 / m
    times the wall scale.

    The wall does not move: it adds to particle i's own gradient only and so pushes with
    lambda_i alone in E6. Only particles within h of a boundary are evaluated.
    """
    free = np.ones(p.shape[1], dtype=np.float64)
    touching = []
    for dist, normal in boundaries:
        near = np.flatnonzero(dist < h)
        if not len(near):
            continue
        d = dist[near].astype(np.float64)
        covered = wall_density(d, h)
        free[near] *= 1.0 - covered
        touching.append((near, covered, wall_gradient(d, h),
                         normal if normal.shape[1] == 1 else normal[:, near]))
    rho = (rest_density * (1.0 - free)).astype(p.dtype)
    grad = np.zeros_like(p)
    for near, covered, strength, normal in touching:
        others = free[near] / (1.0 - covered)  # F <= 1/2: never a division by zero
        grad[:, near] -= (number_density * strength * others).astype(p.dtype) * normal
    return rho, grad


# ------------------------------------------- scalars in the working precision (Numba compiles)
def wall_fraction(c, d):
    """F(d), the fraction of the kernel support (K1) beyond a plane at distance d, as
    :func:`wall_density` in d's precision with the constants record ``c``
    (pbfcli.backends.abi): F = (pi c / 4) int_d^h (h^2 - z^2)^4 dz, c = 315 / (64 pi h^9)."""
    real = type(d)
    d = min(max(d, real(0)), c.h)
    h, h2 = c.h, c.h2
    h4 = h2 * h2
    h6, h8 = h4 * h2, h4 * h4
    d2 = d * d
    at_d = d * (h8 + d2 * (real(-4) / real(3) * h6 + d2 * (real(6) / real(5) * h4
                + d2 * (real(-4) / real(7) * h2 + d2 / real(9)))))
    at_h = h * h8 * real(128.0 / 315.0)
    return real(np.pi / 4) * c.poly6 * (at_h - at_d)


def wall_strength(c, d):
    """|integral of grad W (K2) beyond a plane at distance d|, as :func:`wall_gradient` in
    d's precision: S = (30 / h^6) [h (h - d)^4 / 4 - (h - d)^5 / 5]."""
    real = type(d)
    reach = min(max(c.h - d, real(0)), c.h)
    r4 = reach * reach * reach * reach
    h6 = c.h2 * c.h2 * c.h2
    return real(30) / h6 * (c.h * r4 / real(4) - r4 * reach / real(5))
