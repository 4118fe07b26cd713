"""Initial particles: fluid blocks and balls on a cubic lattice, minus what obstacles cover."""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .errors import SceneError
from .memory import check_memory
from .params import JITTER_FRACTION, SimParams
from .scene import Scene
from .shapes import Obstacle, obstacle_distance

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
    """Signed distance of points p [N, 3] to an obstacle (negative inside), where it is at
    time 0 (float64)."""
    return obstacle_distance(obs, np.ascontiguousarray(p.T, dtype=np.float64), obs.pose(0.0))[0]


#: Lattice sites made at a time: the float64 temporaries of one chunk stay small (about
#: 100 B a site), so a scene's host memory at setup is its particles in the working precision.
CHUNK_SITES = 1 << 22


def _block_chunks(block: dict, s: float):
    """The block's lattice sites (world, float64), in meshgrid order, a few x-rows at a time."""
    axes = [_block_axis(a, b, s) for a, b in zip(block["min"], block["max"])]
    rows = max(1, CHUNK_SITES // (len(axes[1]) * len(axes[2])))
    for i in range(0, len(axes[0]), rows):
        yield np.stack(np.meshgrid(axes[0][i:i + rows], axes[1], axes[2], indexing="ij"),
                       axis=-1).reshape(-1, 3)


def _ball_chunks(ball: dict, s: float):
    """The ball's lattice sites (world, float64), a few x-rows at a time."""
    c, r = np.asarray(ball["center"], float), ball["radius"]
    k = s * np.arange(-math.floor(r / s), math.floor(r / s) + 1)
    rows = max(1, CHUNK_SITES // (len(k) * len(k)))
    for i in range(0, len(k), rows):
        grid = np.stack(np.meshgrid(k[i:i + rows], k, k, indexing="ij"), axis=-1).reshape(-1, 3)
        yield c + grid[np.linalg.norm(grid, axis=1) <= r + 1e-9 * s]


def _shapes(scene: Scene):
    """(bounding box, velocity, chunks of sites) of every fluid block and ball, in scene order."""
    s = scene.get("fluid.spacing")
    for block in scene.get("fluid.block") or []:
        yield ((np.asarray(block["min"], float), np.asarray(block["max"], float)),
               np.asarray(block["velocity"], float), _block_chunks(block, s))
    for ball in scene.get("fluid.sphere") or []:
        c, r = np.asarray(ball["center"], float), ball["radius"]
        yield (c - r, c + r), np.asarray(ball["velocity"], float), _ball_chunks(ball, s)


def _any_overlap(boxes, margin: float) -> bool:
    """Whether two of the boxes (lo, hi) come within ``margin`` of each other."""
    for i, (lo_a, hi_a) in enumerate(boxes):
        for lo_b, hi_b in boxes[:i]:
            if np.all(lo_a <= hi_b + margin) and np.all(lo_b <= hi_a + margin):
                return True
    return False


def initial_particles(scene: Scene, params: SimParams,
                      backend: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Positions (solver coordinates) and velocities of the initial lattice, [N, 3] in the
    working precision (each site computed in float64 and rounded once).

    ``backend`` (resolved: "cpu" or "gpu") sets the memory check made before any allocation.
    The lattice is made in chunks, so the host holds little more than the result.
    """
    check_memory(scene, estimate_particle_count(scene), backend)
    s = params.spacing
    shapes = list(_shapes(scene))
    if _any_overlap([box for box, _, _ in shapes], s):
        sites = [(np.concatenate(list(chunks)), velocity) for _, velocity, chunks in shapes]
        x = np.concatenate([x for x, _ in sites])
        v = np.concatenate([np.broadcast_to(velocity, x.shape) for x, velocity in sites])
        # overlapping shapes would put two particles on one lattice site: keep the first
        _, first = np.unique(np.round(x / (1e-6 * s)).astype(np.int64), axis=0,
                             return_index=True)
        first.sort()
        chunks_of = [(x[first], v[first])]
    elif not params.obstacles and not scene.get("simulation.seed") and \
            not scene.get("fluid.sphere"):
        return _blocks_in_place(scene, params)
    else:
        chunks_of = ((x, np.broadcast_to(velocity, x.shape))
                     for _, velocity, chunks in shapes for x in chunks)
    return _place(scene, params, chunks_of, estimate_particle_count(scene))


def _blocks_in_place(scene: Scene, params: SimParams):
    """Blocks alone, nothing removed or moved: each lattice site written straight into the
    result from its three axes (the same float64 subtraction of the origin, rounded once)."""
    s, origin = params.spacing, np.asarray(params.origin)
    blocks = scene.get("fluid.block") or []  # none: a tank that emitters fill
    sizes = [[len(_block_axis(a, b, s)) for a, b in zip(block["min"], block["max"])]
             for block in blocks]
    total = sum(math.prod(size) for size in sizes)
    x_out = np.empty((total, 3), dtype=params.dtype)
    v_out = np.empty((total, 3), dtype=params.dtype)
    start = 0
    for block, size in zip(blocks, sizes):
        axes = [_block_axis(a, b, s) - o for a, b, o in zip(block["min"], block["max"], origin)]
        count = math.prod(size)
        sites = x_out[start:start + count].reshape(*size, 3)
        velocities = v_out[start:start + count].reshape(*size, 3)
        velocity = np.asarray(block["velocity"], dtype=np.float64)

        def fill(rows: slice) -> None:
            sites[rows, :, :, 0] = axes[0][rows, None, None]
            sites[rows, :, :, 1] = axes[1][None, :, None]
            sites[rows, :, :, 2] = axes[2][None, None, :]
            velocities[rows] = velocity

        # NumPy's copies let go of the GIL: slabs of x-rows fill in parallel on a large block
        slabs = min(os.cpu_count() or 1, max(1, count // CHUNK_SITES), size[0])
        bounds = np.linspace(0, size[0], slabs + 1).astype(int)
        with ThreadPoolExecutor(slabs) as pool:
            list(pool.map(fill, [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]))
        start += count
    return x_out, v_out


def _place(scene: Scene, params: SimParams, chunks, capacity: int):
    """The chunks' sites in solver coordinates, minus what obstacles cover, jittered if the
    scene has a seed, rounded into [N, 3] arrays of the working precision."""
    s, origin = params.spacing, np.asarray(params.origin)
    upper = np.asarray(params.domain_size)
    x_out = np.empty((capacity, 3), dtype=params.dtype)
    v_out = np.empty((capacity, 3), dtype=params.dtype)
    covers_all = [True] * len(params.obstacles)
    seed = scene.get("simulation.seed")
    rng = np.random.default_rng(seed) if seed else None
    count = 0
    for world, velocity in chunks:
        x = world - origin
        keep = np.ones(len(x), dtype=bool)
        for i, obs in enumerate(params.obstacles):
            inside = obstacle_sdf(obs, x) < 0.0
            covers_all[i] &= bool(inside.all())
            keep &= ~inside
        x, velocity = x[keep], velocity[keep]
        if rng is not None:  # one stream over the kept sites in order, whatever the chunks
            x = np.clip(x + rng.uniform(-1.0, 1.0, size=x.shape) * JITTER_FRACTION * s,
                        0.0, upper)
        if count + len(x) > len(x_out):  # more than estimated (ball rounding): grow
            grow = max(len(x), len(x_out) // 2)
            x_out = np.concatenate([x_out, np.empty((grow, 3), x_out.dtype)])
            v_out = np.concatenate([v_out, np.empty((grow, 3), v_out.dtype)])
        x_out[count:count + len(x)] = x
        v_out[count:count + len(x)] = velocity
        count += len(x)
    listed = scene.get("obstacle") or []
    for i, covers in enumerate(covers_all):
        if covers:  # beyond the scene's obstacles: the piston (params.piston_obstacle)
            key, value = ((f"obstacle[{i}]", listed[i]) if i < len(listed)
                          else ("domain.piston", scene.get("domain.piston")))
            raise SceneError(key, value, "covers all the fluid; no particle would be left",
                             scene.source)
    if not count:
        raise SceneError("obstacle", scene.get("obstacle"),
                         "together the obstacles cover all the fluid; no particle would be left",
                         scene.source)
    if count < len(x_out) // 2:  # most of the estimate was covered: give the rest back
        return x_out[:count].copy(), v_out[:count].copy()
    return x_out[:count], v_out[:count]
