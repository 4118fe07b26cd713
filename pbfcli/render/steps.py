"""Round numbers for the picture's scales: colour ranges, the floor's grid, the ruler."""

from __future__ import annotations

import math

import numpy as np


def nice_ceiling(x: float) -> float:
    """The smallest of 1, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10 x 10^k that is >= x."""
    if not np.isfinite(x) or x <= 0:
        return 1.0
    e = math.floor(math.log10(x))
    for m in (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0):
        if m * 10.0 ** e >= x * (1 - 1e-9):
            return m * 10.0 ** e
    return 10.0 ** (e + 1)


def ruler_step(x: float) -> float:
    """The smallest of 1, 2, 5 x 10^k that is >= x."""
    e = math.floor(math.log10(x)) if np.isfinite(x) and x > 0 else 0
    return next((m * 10.0**e for m in (1.0, 2.0, 5.0) if m * 10.0**e >= x * (1 - 1e-9)),
                10.0 ** (e + 1))


def metres_label(value: float, step: float) -> str:
    """A ruler label with the decimals its step needs: 0.0, 0.5, 1.0 or 0.00, 0.25, 0.50."""
    digits = next((d for d in range(7) if abs(round(step * 10**d) - step * 10**d) < 1e-6), 6)
    return f"{value:.{digits}f}"

