"""Initial particles: fluid blocks and balls on a cubic lattice, minus what obstacles cover."""

from __future__ import annotations

import math

import numpy as np

from .errors import SceneError
from .memory import check_memory
from .params import JITTER_FRACTION, Obstacle, SimParams
from .scene import Scene

def _block_axis(lo: float, hi: float, s: float) -> np.ndarray:
    n = max(1, int(math.floor((hi - lo) / s + 1e-6)))
    start = lo + ((hi - lo) - (n - 1) * s) / 2.0  # centre the lattice in the block
    return start + s * np.arange(n)


def estimate_particle_count(scene: Scene) -> int:
    """Particles the scene's fluid makes before obstacles remove any (no allocation)."""
    s = scene.get("fluid.spacing")
    count = 0
    for block in scene.get("fluid.block") or []:
        count += math.prod(max(1, int(math.floor((b - a) / s + 1e-6)))
                           for a, b in zip(block["min"], block["max"]))
    for ball in scene.get("fluid.sphere") or []:
        count += int(4.0 / 3.0 * math.pi * (ball["radius"] / s + 0.5) ** 3) + 1
    return count


def obstacle_sdf(obs: Obstacle, p: np.ndarray) -> np.ndarray:
    """Signed distance of points p [N, 3] to an obstacle (negative inside)."""
    a = np.asarray(obs.a)
    if obs.kind == "sphere":
        return np.linalg.norm(p - a, axis=1) - obs.b[0]
    if obs.kind == "plane":
        return (p - a) @ np.asarray(obs.b)
    b = np.asarray(obs.b)
    centre, half = (a + b) / 2, (b - a) / 2
    d = np.abs(p - centre) - half
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    return outside + np.minimum(d.max(axis=1), 0.0)


def initial_particles(scene: Scene, params: SimParams,
                      backend: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Positions (solver coordinates) and velocities of the initial lattice, float64 [N, 3].

    ``backend`` (resolved: "cpu" or "gpu") sets the memory check made before any allocation.
    """
    check_memory(scene, backend)
    s = params.spacing
    origin = np.asarray(params.origin)
    pos, vel = [], []
    for block in scene.get("fluid.block") or []:
        axes = [_block_axis(a, b, s) for a, b in zip(block["min"], block["max"])]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        pos.append(grid)
        vel.append(np.broadcast_to(np.asarray(block["velocity"], float), grid.shape))
    for ball in scene.get("fluid.sphere") or []:
        c, r = np.asarray(ball["center"], float), ball["radius"]
        k = s * np.arange(-math.floor(r / s), math.floor(r / s) + 1)
        grid = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
        grid = c + grid[np.linalg.norm(grid, axis=1) <= r + 1e-9 * s]
        pos.append(grid)
        vel.append(np.broadcast_to(np.asarray(ball["velocity"], float), grid.shape))
    x = np.concatenate(pos) - origin
    v = np.ascontiguousarray(np.concatenate(vel))
    # Overlapping blocks would put two particles on one lattice site: keep one.
    _, first = np.unique(np.round(x / (1e-6 * s)).astype(np.int64), axis=0, return_index=True)
    first.sort()
    x, v = x[first], v[first]
    keep = np.ones(len(x), dtype=bool)
    for i, obs in enumerate(params.obstacles):
        inside = obstacle_sdf(obs, x) < 0.0
        if inside.all():
            raise SceneError(f"obstacle[{i}]", scene.get("obstacle")[i],
                             "covers all the fluid; no particle would be left", scene.source)
        keep &= ~inside
    if not keep.any():
        raise SceneError("obstacle", scene.get("obstacle"),
                         "together the obstacles cover all the fluid; no particle would be left",
                         scene.source)
    x, v = x[keep], v[keep]
    seed = scene.get("simulation.seed")
    if seed:
        rng = np.random.default_rng(seed)
        x = x + rng.uniform(-1.0, 1.0, size=x.shape) * JITTER_FRACTION * s
        x = np.clip(x, 0.0, np.asarray(params.domain_size))
    return np.ascontiguousarray(x), v.copy()
