"""The SPH kernels K1 (poly6) and K2 (spiky gradient) on the host, and the cubic lattice's
neighbourhood that the derived parameters sum them over (float64)."""

from __future__ import annotations

import math

import numpy as np

POLY6 = 315.0 / (64.0 * math.pi)  # K1: W = POLY6 / h^9 * (h^2 - r^2)^3
SPIKY = -45.0 / math.pi  # K2: grad W = SPIKY / h^6 * (h - r)^2 * r/|r|


def poly6(r, h):
    """K1 poly6 kernel W(r, h) of a distance (scalar or array), zero outside h."""
    r = np.asarray(r, dtype=np.float64)
    q = np.clip(h * h - r * r, 0.0, None)
    return POLY6 / h**9 * q**3


def lattice_offsets(spacing: float, h: float) -> np.ndarray:
    """Offsets [K, 3] from a point of a cubic lattice to every lattice point within reach of h
    along each axis (the neighbourhood every lattice sum below runs over)."""
    reach = int(math.floor(h / spacing))
    k = np.arange(-reach, reach + 1, dtype=np.float64) * spacing
    return np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
