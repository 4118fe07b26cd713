"""The CPU backend on every core: the GPU's stages as loops compiled by Numba, parallel over
particles.

The same grid and the same loops as the CUDA kernels (``kernels/*.cu``, ``common.cuh``), with the
scene's constants in the same ``struct PbfConsts`` record (:mod:`pbfcli.backends.abi`): every
step sorts the particles by grid cell (cell size h (1 + 1e-6), the GPU's ``grid_layout``), ties
ordered by the particle's original index, and keeps the state in that order; then one pass per
particle walks the 9 rows of 3 cells around its predicted position p0 and takes each j (in sorted
order) with ``|p0_i - p0_j| <= h``, tested in double as SciPy's cKDTree does. That walk counts
every particle's neighbours, and a second one writes them into the step's neighbour lists (sized
by the count: no capacity to overflow), so that the iterations' loops, which the GPU runs over
the cells again, visit the ~30 neighbours instead of the ~200 candidates of 27 cells; the kernels
are evaluated at the current positions.

Deterministic: the loops run in parallel over particles (``numba.prange``) and every particle
writes only its own outputs; no sum crosses particles, so each sum has one fixed order and the
bits do not depend on the thread count or the schedule. No fast-math: no fused multiply-add, no
reassociation. A domain too large for a dense cell table (the GPU hashes it) is looked up by
binary search over the particles' sorted cell numbers instead.

Compiled on first use for the precision and the terms a scene has (a term that is off is never
compiled nor run) and cached on disk where Numba has a folder it can write (``cache=True``:
``NUMBA_CACHE_DIR`` when set, else next to this module, else the user's cache folder), so a second
process starts in a fraction of a second. Where none of them can be written (a read-only install
and home) the loops are compiled in every process; importing this module changes no setting of
Numba's (the ``pbf`` command sets ``NUMBA_CACHE_DIR`` there, under the temporary folder).
``CpuBackend.jit_seconds`` is the time the construction spent compiling or loading.
"""

from __future__ import annotations

import platform
import time
from functools import partial

import numba
import numpy as np
from numba import prange

from .. import boundary_akinci2012, shapes
from ..errors import InputError
from ..params import SimParams
from .abi import (MESH_HEADER, OBSTACLE_FIELDS, OBSTACLE_KINDS, OBSTACLE_STRIDE, Grid,
                  consts_dtype, motion_rows, motion_start, pack_consts, pack_obstacles)
from .base import READABLE, Backend
from .gpu_backend import grid_layout  # a pure function: CuPy is not imported


def _cache_probe():
    """Never called: :func:`_disk_cache_works` asks Numba to cache it."""


def _disk_cache_works() -> bool:
    """Whether Numba has a folder it can write to cache this module's loops in (it refuses
    ``cache=True`` where it has none), asked without changing its settings."""
    try:
        numba.njit(cache=True)(_cache_probe)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return False
    return True


#: numba.njit for the helpers and the serial passes, and for the loops over particles, cached on
#: disk where Numba can. The numpy error model: a float division by zero gives inf/nan as in C,
#: no check in the loops.
_DISK_CACHE = _disk_cache_works()
_jit = partial(numba.njit, cache=_DISK_CACHE, nogil=True, error_model="numpy")
_parallel = partial(numba.njit, cache=_DISK_CACHE, nogil=True, error_model="numpy",
                    parallel=True)

# the shapes' signed distances and rigid motion (pbfcli.shapes), compiled for scalars
_sphere_distance, _plane_distance = _jit(shapes.sphere_distance), _jit(shapes.plane_distance)
_box_excess, _box_distance = _jit(shapes.box_excess), _jit(shapes.box_distance)
_rotate, _rotate_back = _jit(shapes.rotate), _jit(shapes.rotate_back)
_rigid_velocity = _jit(shapes.rigid_velocity)
# the fluid continued beyond walls and obstacles (pbfcli.boundary_akinci2012)
_wall_fraction = _jit(boundary_akinci2012.wall_fraction)
_wall_strength = _jit(boundary_akinci2012.wall_strength)

_OFFSET = dict(zip([name for name, _ in OBSTACLE_FIELDS],
                   np.cumsum([0] + [width for _, width in OBSTACLE_FIELDS[:-1]]).tolist()))
_OB_KIND, _OB_A, _OB_B, _OB_PAD = _OFFSET["kind"], _OFFSET["a"], _OFFSET["b"], _OFFSET["motion"]
_SPHERE, _PLANE, _MESH = OBSTACLE_KINDS["sphere"], OBSTACLE_KINDS["plane"], OBSTACLE_KINDS["mesh"]
_MESH_HEADER = MESH_HEADER
#: Fewest particles per thread: below it a parallel loop's start and join cost more than the work
#: they share (and a busy machine can make each join wait a whole time slice).
PARTICLES_PER_THREAD = 1000
#: largest cell number of the sorted cell numbers (sparse grid): int64 must hold nx * ny * nz
_MAX_CELLS = 1 << 62


# ---------------------------------------------------------------------------------- helpers
@_jit
def _poly6(c, r2):
    """K1 poly6 of r^2: W = 315/(64 pi h^9) (h^2 - r^2)^3 for r <= h, else 0."""
    q = c.h2 - r2
    if q > 0:
        return c.poly6 * q * q * q
    return type(c.h)(0)


@_jit
def _spiky_scale(c, r2):
    """K2 spiky gradient as a factor of d = p_i - p_j: grad W = s d, s = -45/(pi h^6) (h - r)^2
    / r for 0 < r <= h, exactly 0 otherwise."""
    real = type(c.h)
    r = np.sqrt(r2)
    if not (r > 0 and r <= c.h):
        return real(0)
    hr = c.h - r
    return c.spiky * (hr * hr) / r


@_jit
def _limit_speed(c, vx, vy, vz):
    """Velocities faster than speed_limit scaled down to it, direction kept (as the kernels'
    limit_speed): the direction comes from v over its largest component, so that finite
    components whose |v|^2 overflows keep |v| = limit; an infinite one gives NaN."""
    limit = c.speed_limit
    if not vx * vx + vy * vy + vz * vz > limit * limit:  # NaN passes unchanged
        return vx, vy, vz
    ax, ay, az = abs(vx), abs(vy), abs(vz)
    axy = ax if ax > ay else ay
    largest = axy if axy > az else az
    ux, uy, uz = vx / largest, vy / largest, vz / largest  # |u| in [1, sqrt 3]
    scale = limit / np.sqrt(ux * ux + uy * uy + uz * uz)
    return ux * scale, uy * scale, uz * scale


@_jit
def _cell_axis(x, inv_cell, n):
    """floor(x / cell) in double, clamped to the domain's cells (1-Lipschitz: particles outside
    the box still find every neighbour in the 27 cells); NaN gives cell 0."""
    f = np.floor(np.float64(x) * inv_cell)
    if not f >= 0.0:  # below the box, or NaN: cell 0 (a NaN must not index the tables)
        f = 0.0
    if f > n - 1:
        f = np.float64(n - 1)
    return np.int64(f)


@_jit
def _cell_of(c, pos, i):
    return (_cell_axis(pos[i, 0], c.inv_cell, c.nx), _cell_axis(pos[i, 1], c.inv_cell, c.ny),
            _cell_axis(pos[i, 2], c.inv_cell, c.nz))


@_jit
def _first_above(sorted_values, value):
    """The first index whose value is greater than ``value`` (binary search)."""
    lo, hi = 0, sorted_values.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if sorted_values[mid] <= value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@_jit
def _row_range(start, cell_numbers, sparse, row, x0, x1):
    """Sorted slots [b, e) of the cells row + x0 .. row + x1 (contiguous along x): from the
    dense cell table, or by binary search over the sorted cell numbers."""
    if sparse:
        return (_first_above(cell_numbers, row + x0 - 1),
                _first_above(cell_numbers, row + x1))
    return start[row + x0], start[row + x1 + 1]


@_jit
def _is_pair(pos, j, xi, yi, zi, pair_h2):
    """|p0_i - p0_j|^2 <= h^2 in double, ((dx^2 + dy^2) + dz^2), exactly as cKDTree tests it."""
    dx = xi - np.float64(pos[j, 0])
    dy = yi - np.float64(pos[j, 1])
    dz = zi - np.float64(pos[j, 2])
    return dx * dx + dy * dy + dz * dz <= pair_h2


@_jit
def _obstacle_distance(obstacles, k, px, py, pz):
    """Signed distance (negative inside) and outward unit normal of obstacle k at p (the
    record layout of abi.pack_obstacles; as pbfcli.shapes.obstacle_distance): a moving
    obstacle's (its record's motion field names its motion record) in its body frame,
    R^T (p - t), normal turned back by R."""
    o = k * OBSTACLE_STRIDE
    f = int(obstacles[o + _OB_PAD])
    if f == 0:
        return _shape_distance(obstacles, o, px, py, pz)
    r = obstacles[f:f + 9]
    bx, by, bz = _rotate_back(r, px - obstacles[f + 9], py - obstacles[f + 10],
                              pz - obstacles[f + 11])
    d, nx, ny, nz = _shape_distance(obstacles, o, bx, by, bz)
    nx, ny, nz = _rotate(r, nx, ny, nz)
    return d, nx, ny, nz


@_jit
def _surface_velocity(obstacles, k, px, py, pz):
    """(whether obstacle k moves, its surface velocity v + omega x (p - t) at p)."""
    f = int(obstacles[k * OBSTACLE_STRIDE + _OB_PAD])
    real = type(px)
    if f == 0:
        return False, real(0), real(0), real(0)
    vx, vy, vz = _rigid_velocity(obstacles[f + 12], obstacles[f + 13], obstacles[f + 14],
                                 obstacles[f + 15], obstacles[f + 16], obstacles[f + 17],
                                 px - obstacles[f + 9], py - obstacles[f + 10],
                                 pz - obstacles[f + 11])
    return True, vx, vy, vz


@_jit
def _mesh_distance(obstacles, o, px, py, pz):
    """Trilinear distance and normalised gradient of a mesh's grid at p (body frame; as
    pbfcli.mesh.MeshSDF.distance)."""
    real = type(px)
    zero, one = real(0), real(1)
    dx = obstacles[o + _OB_B]
    head = int(obstacles[o + _OB_B + 1])
    nx, ny, nz = int(obstacles[head]), int(obstacles[head + 1]), int(obstacles[head + 2])
    base = head + _MESH_HEADER
    inv = one / dx
    ux = (px - obstacles[o + _OB_A]) * inv
    uy = (py - obstacles[o + _OB_A + 1]) * inv
    uz = (pz - obstacles[o + _OB_A + 2]) * inv
    cx, cy, cz = min(max(ux, zero), real(nx - 1)), min(max(uy, zero), real(ny - 1)), \
        min(max(uz, zero), real(nz - 1))
    ix, iy, iz = min(int(np.floor(cx)), nx - 2), min(int(np.floor(cy)), ny - 2), \
        min(int(np.floor(cz)), nz - 2)
    fx, fy, fz = cx - real(ix), cy - real(iy), cz - real(iz)
    gx, gy, gz = one - fx, one - fy, one - fz
    i00 = base + (ix * ny + iy) * nz + iz
    i01, i10 = i00 + nz, i00 + ny * nz
    i11 = i10 + nz
    c000, c001, c010, c011 = obstacles[i00], obstacles[i00 + 1], obstacles[i01], obstacles[i01 + 1]
    c100, c101, c110, c111 = obstacles[i10], obstacles[i10 + 1], obstacles[i11], obstacles[i11 + 1]
    z00, z01 = c000 * gz + c001 * fz, c010 * gz + c011 * fz
    z10, z11 = c100 * gz + c101 * fz, c110 * gz + c111 * fz
    y0, y1 = z00 * gy + z01 * fy, z10 * gy + z11 * fy
    dist = y0 * gx + y1 * fx
    ax = y1 - y0
    ay = (z01 - z00) * gx + (z11 - z10) * fx
    az = ((c001 - c000) * gy + (c011 - c010) * fy) * gx + ((c101 - c100) * gy
                                                           + (c111 - c110) * fy) * fx
    ox, oy, oz = (ux - cx) * dx, (uy - cy) * dx, (uz - cz) * dx
    out = np.sqrt(ox * ox + oy * oy + oz * oz)
    if out > 0:
        return dist + out, ox / out, oy / out, oz / out
    length = np.sqrt(ax * ax + ay * ay + az * az)
    if length > 0:
        return dist + out, ax / length, ay / length, az / length
    return dist + out, zero, one, zero  # a flat spot of the field: leave upwards


@_jit
def _shape_distance(obstacles, o, px, py, pz):
    """Signed distance and outward unit normal of the shape of the record at o, body frame
    (the distances of pbfcli.shapes; a box's record holds its centre and half extent)."""
    real = type(px)
    kind = int(obstacles[o + _OB_KIND])
    if kind == _MESH:
        return _mesh_distance(obstacles, o, px, py, pz)
    ax, ay, az = obstacles[o + _OB_A], obstacles[o + _OB_A + 1], obstacles[o + _OB_A + 2]
    bx, by, bz = obstacles[o + _OB_B], obstacles[o + _OB_B + 1], obstacles[o + _OB_B + 2]
    rx, ry, rz = px - ax, py - ay, pz - az
    if kind == _SPHERE:
        dist, length = _sphere_distance(rx, ry, rz, bx)
        if length > 0:
            return dist, rx / length, ry / length, rz / length
        return dist, real(0), real(1), real(0)  # the centre leaves upwards
    if kind == _PLANE:
        return _plane_distance(rx, ry, rz, bx, by, bz), bx, by, bz
    dx, dy, dz = _box_excess(rx, ry, rz, bx, by, bz)
    axis, dmax = 0, dx  # the face nearest to (or the most outside) the point; first on ties
    if dy > dmax:
        axis, dmax = 1, dy
    if dz > dmax:
        axis, dmax = 2, dz
    rel = rx if axis == 0 else (ry if axis == 1 else rz)
    sign = real(1) if rel >= 0 else real(-1)
    zero = real(0)
    return (_box_distance(dx, dy, dz, dmax, zero), sign if axis == 0 else zero,
            sign if axis == 1 else zero, sign if axis == 2 else zero)


@_jit
def _boundary_distance(c, obstacles, k, px, py, pz):
    """Distance and unit normal (into the fluid) of boundary k: the six domain walls -x, +x, -y,
    +y, -z, +z, then the obstacles."""
    real = type(px)
    if k < 6:
        axis, upper = k // 2, k % 2
        s = real(-1) if upper else real(1)
        zero = real(0)
        x = px if axis == 0 else (py if axis == 1 else pz)
        top = c.upper_x if axis == 0 else (c.upper_y if axis == 1 else c.upper_z)
        return (top - x if upper else x, s if axis == 0 else zero, s if axis == 1 else zero,
                s if axis == 2 else zero)
    return _obstacle_distance(obstacles, k - 6, px, py, pz)


@_jit
def _wall_terms(c, obstacles, px, py, pz):
    """Density and sum_j grad W that fluid continued beyond the walls and obstacles adds at p
    (E1, E3): boundaries within h combined as independent, 1 - prod_k (1 - F_k); the gradient
    points towards each wall (as boundary_akinci2012.wall_terms and common.cuh's wall_terms)."""
    real = type(px)
    n_bounds = 6 + c.n_obstacles
    free = real(1)
    for k in range(n_bounds):
        d, _, _, _ = _boundary_distance(c, obstacles, k, px, py, pz)
        if d < c.h:
            free *= real(1) - _wall_fraction(c, d)
    gx = gy = gz = real(0)
    if free < 1:
        for k in range(n_bounds):
            d, nx, ny, nz = _boundary_distance(c, obstacles, k, px, py, pz)
            if d < c.h:
                others = free / (real(1) - _wall_fraction(c, d))
                s = -c.wall_number * _wall_strength(c, d) * others
                gx += s * nx
                gy += s * ny
                gz += s * nz
    return c.wall_density * (real(1) - free), gx, gy, gz


@_jit
def _collide(c, obstacles, px, py, pz):
    """Collision response of a position: obstacles in scene order push p out along their
    normal, then the domain box [0, upper] has the last word."""
    real = type(px)
    for k in range(c.n_obstacles):
        dist, nx, ny, nz = _obstacle_distance(obstacles, k, px, py, pz)
        if dist < 0:
            px, py, pz = px - dist * nx, py - dist * ny, pz - dist * nz
    zero = real(0)
    return (min(max(px, zero), c.upper_x), min(max(py, zero), c.upper_y),
            min(max(pz, zero), c.upper_z))


# ---------------------------------------------------------------------------------- the grid
@_parallel
def _cell_numbers(consts, pos, number):
    """number_i = (z ny + y) nx + x of the cell of pos_i."""
    for i in prange(pos.shape[0]):
        c = consts[0]
        cx, cy, cz = _cell_of(c, pos, i)
        number[i] = (cz * c.ny + cy) * c.nx + cx


@_jit
def _sort_dense(number, ids, start, by_id, cursor, order):
    """Counting sort by cell, ties by original id: order[t] = the storage slot of sorted slot t;
    start[k] .. start[k + 1] the sorted range of cell k. Serial, O(n + cells)."""
    for k in range(start.shape[0]):
        start[k] = 0
    for s in range(number.shape[0]):
        start[number[s] + 1] += 1
    for k in range(1, start.shape[0]):
        start[k] += start[k - 1]
    for s in range(ids.shape[0]):
        by_id[ids[s]] = s
    for k in range(cursor.shape[0]):
        cursor[k] = start[k]
    for o in range(by_id.shape[0]):  # particles in original order: the sort is stable by id
        s = by_id[o]
        k = number[s]
        order[cursor[k]] = s
        cursor[k] += 1


@_parallel
def _gather(order, src, dst):
    """dst[t] = src[order[t]] for [N, 3] arrays."""
    for t in prange(order.shape[0]):
        s = order[t]
        dst[t, 0] = src[s, 0]
        dst[t, 1] = src[s, 1]
        dst[t, 2] = src[s, 2]


@_parallel
def _gather_ids(order, src, dst):
    for t in prange(order.shape[0]):
        dst[t] = src[order[t]]


@_parallel
def _gather_predicted(order, p, p0, rows):
    """p0[t] = p[order[t]], and the same positions in double as rows ([3, N], one contiguous
    array per axis, so that the neighbour walks' pair tests run several candidates at once)."""
    for t in prange(order.shape[0]):
        s = order[t]
        for a in range(3):
            p0[t, a] = p[s, a]
            rows[a, t] = np.float64(p[s, a])


@_parallel
def _count_neighbors(consts, start, cells, sparse, p0, rows, counts):
    """counts[i + 1] = the number of j != i with |p0_i - p0_j| <= h: the 9 rows of 3 cells
    around p0_i, as the GPU's for_each_pair walks them (``rows``: p0 in double, [3, N])."""
    for i in prange(p0.shape[0]):
        c = consts[0]
        qx, qy, qz = rows[0], rows[1], rows[2]
        xi, yi, zi = qx[i], qy[i], qz[i]
        cx, cy, cz = _cell_of(c, p0, i)
        found = 0
        for z in range(max(cz - 1, 0), min(cz + 2, c.nz)):
            for y in range(max(cy - 1, 0), min(cy + 2, c.ny)):
                b, e = _row_range(start, cells, sparse, (z * c.ny + y) * c.nx,
                                  max(cx - 1, 0), min(cx + 1, c.nx - 1))
                for j in range(b, e):
                    dx, dy, dz = xi - qx[j], yi - qy[j], zi - qz[j]
                    found += (j != i) * (dx * dx + dy * dy + dz * dz <= c.pair_h2)
        counts[i + 1] = found


@_parallel
def _fill_neighbors(consts, start, cells, sparse, p0, rows, first, neighbors):
    """neighbors[first[i] .. first[i + 1]] = those j, in sorted order (the same walk). Every
    candidate is written to the next free slot, which only a neighbour keeps (no branch to
    mispredict); the last slot is never passed, so no particle writes into another's list."""
    for i in prange(p0.shape[0]):
        c = consts[0]
        qx, qy, qz = rows[0], rows[1], rows[2]
        xi, yi, zi = qx[i], qy[i], qz[i]
        cx, cy, cz = _cell_of(c, p0, i)
        k, end = first[i], first[i + 1]
        for z in range(max(cz - 1, 0), min(cz + 2, c.nz)):
            for y in range(max(cy - 1, 0), min(cy + 2, c.ny)):
                b, e = _row_range(start, cells, sparse, (z * c.ny + y) * c.nx,
                                  max(cx - 1, 0), min(cx + 1, c.nx - 1))
                for j in range(b, e):
                    dx, dy, dz = xi - qx[j], yi - qy[j], zi - qz[j]
                    if k < end:
                        neighbors[k] = j
                    k += (j != i) * (dx * dx + dy * dy + dz * dz <= c.pair_h2)


# ---------------------------------------------------------------------------------- stages
@_parallel
def _predict(consts, x, v, p):
    """v_i += dt g; p_i = x_i + dt v_i (lines 1-4)."""
    for i in prange(x.shape[0]):
        c = consts[0]
        gx, gy, gz = c.dt * c.gravity_x, c.dt * c.gravity_y, c.dt * c.gravity_z
        v[i, 0] += gx
        v[i, 1] += gy
        v[i, 2] += gz
        p[i, 0] = x[i, 0] + c.dt * v[i, 0]
        p[i, 1] = x[i, 1] + c.dt * v[i, 1]
        p[i, 2] = x[i, 2] + c.dt * v[i, 2]


@_parallel
def _lambda(consts, obstacles, first, neighbors, p, lambda_out, rho_out):
    """rho_i = m (W(0) + sum_j W(p_i - p_j)) + walls                        (E1, K1)
    C_i = max(rho_i / rho0 - 1, 0)                                           (E2, unilateral)
    grad_i = (m/rho0) (sum_j gradW(p_i - p_j) + walls), grad_j = -(m/rho0) gradW  (E3, K2)
    lambda_i = -C_i / (|grad_i|^2 + sum_j |grad_j|^2 + eps)                  (E4)"""
    for i in prange(p.shape[0]):
        c = consts[0]
        real = type(c.h)
        pix, piy, piz = p[i, 0], p[i, 1], p[i, 2]
        w_sum = grad_sq = gx = gy = gz = real(0)
        for k in range(first[i], first[i + 1]):
            j = neighbors[k]
            dx, dy, dz = pix - p[j, 0], piy - p[j, 1], piz - p[j, 2]
            r2 = dx * dx + dy * dy + dz * dz
            w_sum += _poly6(c, r2)
            s = _spiky_scale(c, r2)
            gx += s * dx
            gy += s * dy
            gz += s * dz
            grad_sq += (s * dx) * (s * dx) + (s * dy) * (s * dy) + (s * dz) * (s * dz)
        wall_rho, wx, wy, wz = _wall_terms(c, obstacles, pix, piy, piz)
        gx += wx  # the wall does not move: it adds to i's own gradient only
        gy += wy
        gz += wz
        rho = c.mass * (c.w_self + w_sum) + wall_rho
        constraint = max(rho / c.rest_density - real(1), real(0))
        denom = c.volume * c.volume * ((gx * gx + gy * gy + gz * gz) + grad_sq)
        rho_out[i] = rho
        lambda_out[i] = -constraint / (denom + c.relaxation)


@_parallel
def _delta(consts, obstacles, first, neighbors, p, lambdas, p_out, delta_out):
    """s_corr_ij = -k (W(p_i - p_j) / W(dq))^n                              (E5, if enabled)
    dp_i = (m/rho0) [sum_j (lambda_i + lambda_j + s_corr_ij) gradW + lambda_i wall_grad_i]  (E6)
    p_out_i = collide(p_i + dp_i). Jacobi: every dp from the same p, p_out never aliases p."""
    for i in prange(p.shape[0]):
        c = consts[0]
        real = type(c.h)
        tensile = c.tensile_n > 0
        pix, piy, piz = p[i, 0], p[i, 1], p[i, 2]
        lambda_i = lambdas[i]
        sx = sy = sz = real(0)
        for k in range(first[i], first[i + 1]):
            j = neighbors[k]
            dx, dy, dz = pix - p[j, 0], piy - p[j, 1], piz - p[j, 2]
            r2 = dx * dx + dy * dy + dz * dz
            weight = lambda_i + lambdas[j]
            if tensile:
                ratio = _poly6(c, r2) * c.tensile_inv_wdq
                power = real(1)
                for _ in range(c.tensile_n):
                    power *= ratio
                weight += -c.tensile_k * power
            s = _spiky_scale(c, r2)
            sx += weight * (s * dx)
            sy += weight * (s * dy)
            sz += weight * (s * dz)
        _, wx, wy, wz = _wall_terms(c, obstacles, pix, piy, piz)
        sx += lambda_i * wx
        sy += lambda_i * wy
        sz += lambda_i * wz
        dpx, dpy, dpz = c.volume * sx, c.volume * sy, c.volume * sz
        delta_out[i, 0], delta_out[i, 1], delta_out[i, 2] = dpx, dpy, dpz
        p_out[i, 0], p_out[i, 1], p_out[i, 2] = _collide(c, obstacles, pix + dpx, piy + dpy,
                                                         piz + dpz)


@_parallel
def _collide_all(consts, obstacles, p, p_out):
    """p_out_i = collide(p_i): the collision response alone."""
    for i in prange(p.shape[0]):
        c = consts[0]
        p_out[i, 0], p_out[i, 1], p_out[i, 2] = _collide(c, obstacles, p[i, 0], p[i, 1], p[i, 2])


@_parallel
def _update_velocity(consts, obstacles, x, p, v_out):
    """v_i = (p_i - x_i) / dt; at a wall or obstacle touched (within contact_tol) and moved into:
    normal component x (-restitution), tangential x (1 - friction); |v| <= speed_limit."""
    for i in prange(p.shape[0]):
        c = consts[0]
        v0 = (p[i, 0] - x[i, 0]) / c.dt
        v1 = (p[i, 1] - x[i, 1]) / c.dt
        v2 = (p[i, 2] - x[i, 2]) / c.dt
        for a in range(3):
            pos = p[i, a]
            va = v0 if a == 0 else (v1 if a == 1 else v2)
            top = c.upper_x if a == 0 else (c.upper_y if a == 1 else c.upper_z)
            # both tests read v before this axis changes it (as the NumPy reference does)
            hits = int(pos <= c.contact_tol and va <= 0) + int(pos >= top - c.contact_tol
                                                              and va >= 0)
            for _ in range(hits):
                v0 *= c.keep_normal if a == 0 else c.keep_tangent
                v1 *= c.keep_normal if a == 1 else c.keep_tangent
                v2 *= c.keep_normal if a == 2 else c.keep_tangent
        for k in range(c.n_obstacles):
            dist, nx, ny, nz = _obstacle_distance(obstacles, k, p[i, 0], p[i, 1], p[i, 2])
            moves, sx, sy, sz = _surface_velocity(obstacles, k, p[i, 0], p[i, 1], p[i, 2])
            if moves:  # restitution and friction relative to the moving surface
                rx, ry, rz = v0 - sx, v1 - sy, v2 - sz
                vn = rx * nx + ry * ny + rz * nz
                if dist <= c.contact_tol and vn <= 0:
                    tx, ty, tz = rx - vn * nx, ry - vn * ny, rz - vn * nz
                    kn = c.keep_normal * vn
                    v0 = sx + (c.keep_tangent * tx + kn * nx)
                    v1 = sy + (c.keep_tangent * ty + kn * ny)
                    v2 = sz + (c.keep_tangent * tz + kn * nz)
                continue
            vn = v0 * nx + v1 * ny + v2 * nz
            if dist <= c.contact_tol and vn <= 0:
                tx, ty, tz = v0 - vn * nx, v1 - vn * ny, v2 - vn * nz
                kn = c.keep_normal * vn
                v0, v1, v2 = c.keep_tangent * tx + kn * nx, c.keep_tangent * ty + kn * ny, \
                    c.keep_tangent * tz + kn * nz
        v_out[i, 0], v_out[i, 1], v_out[i, 2] = _limit_speed(c, v0, v1, v2)


@_parallel
def _vorticity_omega(consts, first, neighbors, p, v, omega_out, omega_norm):
    """omega_i = (m/rho0) sum_j gradW(p_i - p_j) x (v_j - v_i), |omega_i|          (E7)"""
    for i in prange(p.shape[0]):
        c = consts[0]
        real = type(c.h)
        pix, piy, piz = p[i, 0], p[i, 1], p[i, 2]
        vix, viy, viz = v[i, 0], v[i, 1], v[i, 2]
        ox = oy = oz = real(0)
        for k in range(first[i], first[i + 1]):
            j = neighbors[k]
            dx, dy, dz = pix - p[j, 0], piy - p[j, 1], piz - p[j, 2]
            s = _spiky_scale(c, dx * dx + dy * dy + dz * dz)
            gx, gy, gz = s * dx, s * dy, s * dz
            ux, uy, uz = v[j, 0] - vix, v[j, 1] - viy, v[j, 2] - viz
            ox += gy * uz - gz * uy
            oy += gz * ux - gx * uz
            oz += gx * uy - gy * ux
        ox, oy, oz = c.volume * ox, c.volume * oy, c.volume * oz
        omega_out[i, 0], omega_out[i, 1], omega_out[i, 2] = ox, oy, oz
        omega_norm[i] = np.sqrt(ox * ox + oy * oy + oz * oz)


@_parallel
def _vorticity_apply(consts, first, neighbors, p, omega, omega_norm, v):
    """eta_i = (m/rho0) sum_j (|omega_j| - |omega_i|) gradW(p_i - p_j) (SPH difference form of
    grad |omega|); N = eta / |eta| (no force where |eta| <= eta_floor max(1, |omega_i|));
    v_i += dt eps (N x omega_i), |v_i| <= speed_limit                                   (E7)
    v is updated in place: only v_i is read."""
    for i in prange(p.shape[0]):
        c = consts[0]
        real = type(c.h)
        pix, piy, piz = p[i, 0], p[i, 1], p[i, 2]
        mag_i = omega_norm[i]
        ex = ey = ez = real(0)
        for k in range(first[i], first[i + 1]):
            j = neighbors[k]
            dx, dy, dz = pix - p[j, 0], piy - p[j, 1], piz - p[j, 2]
            s = _spiky_scale(c, dx * dx + dy * dy + dz * dz)
            w = omega_norm[j] - mag_i
            ex += w * (s * dx)
            ey += w * (s * dy)
            ez += w * (s * dz)
        ex, ey, ez = c.volume * ex, c.volume * ey, c.volume * ez
        eta_len = np.sqrt(ex * ex + ey * ey + ez * ez)
        vx, vy, vz = v[i, 0], v[i, 1], v[i, 2]
        if eta_len > c.eta_floor * max(real(1), mag_i):
            nx, ny, nz = ex / eta_len, ey / eta_len, ez / eta_len
            wx, wy, wz = omega[i, 0], omega[i, 1], omega[i, 2]
            vx = vx + c.vort_scale * (ny * wz - nz * wy)
            vy = vy + c.vort_scale * (nz * wx - nx * wz)
            vz = vz + c.vort_scale * (nx * wy - ny * wx)
        v[i, 0], v[i, 1], v[i, 2] = _limit_speed(c, vx, vy, vz)


@_parallel
def _viscosity(consts, first, neighbors, p, v, v_out):
    """v_out_i = v_i + c (m/rho0) sum_j (v_j - v_i) W(p_i - p_j), |v_out_i| <= speed_limit (E8)"""
    for i in prange(p.shape[0]):
        c = consts[0]
        real = type(c.h)
        pix, piy, piz = p[i, 0], p[i, 1], p[i, 2]
        vix, viy, viz = v[i, 0], v[i, 1], v[i, 2]
        sx = sy = sz = real(0)
        for k in range(first[i], first[i + 1]):
            j = neighbors[k]
            dx, dy, dz = pix - p[j, 0], piy - p[j, 1], piz - p[j, 2]
            w = _poly6(c, dx * dx + dy * dy + dz * dz)
            sx += w * (v[j, 0] - vix)
            sy += w * (v[j, 1] - viy)
            sz += w * (v[j, 2] - viz)
        v_out[i, 0], v_out[i, 1], v_out[i, 2] = _limit_speed(
            c, vix + c.xsph_scale * sx, viy + c.xsph_scale * sy, viz + c.xsph_scale * sz)


@_parallel
def _density(consts, obstacles, start, cells, sparse, pos, rho_out):
    """rho_i = m (W(0) + sum_{j: |x_i - x_j| <= h} W(x_i - x_j)) + walls (E1, K1), at positions
    sorted by their own grid."""
    for i in prange(pos.shape[0]):
        c = consts[0]
        real = type(c.h)
        xi, yi, zi = np.float64(pos[i, 0]), np.float64(pos[i, 1]), np.float64(pos[i, 2])
        pix, piy, piz = pos[i, 0], pos[i, 1], pos[i, 2]
        w_sum = real(0)
        cx, cy, cz = _cell_of(c, pos, i)
        for z in range(max(cz - 1, 0), min(cz + 2, c.nz)):
            for y in range(max(cy - 1, 0), min(cy + 2, c.ny)):
                b, e = _row_range(start, cells, sparse, (z * c.ny + y) * c.nx,
                                  max(cx - 1, 0), min(cx + 1, c.nx - 1))
                for j in range(b, e):
                    if j == i or not _is_pair(pos, j, xi, yi, zi, c.pair_h2):
                        continue
                    dx, dy, dz = pix - pos[j, 0], piy - pos[j, 1], piz - pos[j, 2]
                    w_sum += _poly6(c, dx * dx + dy * dy + dz * dz)
        wall_rho, _, _, _ = _wall_terms(c, obstacles, pix, piy, piz)
        rho_out[i] = c.mass * (c.w_self + w_sum) + wall_rho


# ---------------------------------------------------------------------------------- the backend
def threading_layer() -> str:
    """Numba's threading layer (tbb, omp or workqueue), once a parallel loop has run."""
    try:
        return numba.threading_layer()
    except ValueError:  # no parallel function has run yet
        return "not started"


class _Grid:
    """The sorted grid of one set of positions: cell numbers, the order and the cell ranges."""

    def __init__(self, n: int, layout: Grid):
        self.sparse = layout.hashed
        self.number = np.zeros(n, dtype=np.int64)  # cell number of each storage slot
        self.order = np.zeros(n, dtype=np.int64)  # storage slot of each sorted slot
        self.by_id = np.zeros(n, dtype=np.int64)
        if self.sparse:  # binary search over the sorted cell numbers
            self.start = np.zeros(1, dtype=np.int64)
            self.cursor = np.zeros(1, dtype=np.int64)
            self.sorted_numbers = np.zeros(n, dtype=np.int64)
        else:
            cells = layout.dims[0] * layout.dims[1] * layout.dims[2]
            self.start = np.zeros(cells + 1, dtype=np.int64)
            self.cursor = np.zeros(cells, dtype=np.int64)
            self.sorted_numbers = np.zeros(1, dtype=np.int64)

    def sort(self, consts: np.ndarray, pos: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Sort the storage slots of ``pos`` by (cell, original id); returns ``order``."""
        _cell_numbers(consts, pos, self.number)
        if self.sparse:
            self.by_id[ids] = np.arange(len(ids))
            self.order[:] = self.by_id[np.argsort(self.number[self.by_id], kind="stable")]
            self.sorted_numbers[:] = self.number[self.order]
        else:
            _sort_dense(self.number, ids, self.start, self.by_id, self.cursor, self.order)
        return self.order

    def arrays(self) -> tuple:
        """(start, sorted cell numbers, sparse) as the neighbour loops take them."""
        return self.start, self.sorted_numbers, self.sparse


def check_grid(params: SimParams, n_particles: int):
    """The cell layout of a scene, refused where the domain has more cells than the cpu
    backend numbers (2^62)."""
    layout = grid_layout(params, n_particles)
    if layout.hashed and np.prod(layout.dims, dtype=float) >= _MAX_CELLS:
        raise InputError(f"the domain has {np.prod(layout.dims, dtype=float):.3g} cells "
                         f"of h = {params.h:g} m, more than the cpu backend numbers (2^62); "
                         "use a smaller domain or a larger fluid.spacing")
    return layout


class CpuBackend(Backend):
    """All stages as Numba-compiled loops over the GPU's sorted grid, in float32 or float64,
    on ``numba.get_num_threads()`` threads."""

    name = "cpu"

    def __init__(self, params: SimParams, n_particles: int, threads: int | None = None,
                 capacity: int | None = None):
        """``threads``: Numba threads for the parallel loops (None: numba.get_num_threads(),
        NUMBA_NUM_THREADS or every core; at most NUMBA_NUM_THREADS); fewer where the scene has
        less than PARTICLES_PER_THREAD particles a thread. ``capacity``: the most particles
        :meth:`resize` gives it (host arrays follow the count, so it is only kept)."""
        super().__init__(params, n_particles)
        self.capacity = capacity
        if threads is not None and not 1 <= int(threads) <= numba.config.NUMBA_NUM_THREADS:
            raise InputError(f"threads = {threads}: 1 to {numba.config.NUMBA_NUM_THREADS} "
                             "(NUMBA_NUM_THREADS, this machine's cores unless set)")
        self._asked_threads = numba.get_num_threads() if threads is None else int(threads)
        n, dt = self.n, params.dtype
        self.layout = check_grid(params, n)
        self.consts = pack_consts(params, self.layout).view(consts_dtype(dt))
        self.obstacles = pack_obstacles(params)
        self.vorticity = params.vorticity_epsilon is not None
        self.viscosity = params.xsph is not None
        self._motion_start = motion_start(params)
        self.place_boundaries(0.0)  # the moving obstacles' motion records at t = 0
        self._allocate(n)
        self.jit_seconds, self.jit_compiled = self._warm_up()

    def _allocate(self, n: int) -> None:
        """The particle arrays, the sorted grid and the neighbour lists for ``n`` particles."""
        self.n, dt = int(n), self.params.dtype
        #: threads the loops run on (set before each stage: Numba's count is per calling thread)
        self.threads = max(1, min(self._asked_threads, self.n // PARTICLES_PER_THREAD))
        vec = lambda: np.zeros((n, 3), dtype=dt)  # noqa: E731
        self.x, self.v, self.p0, self._pa, self._pb, self._delta = (vec() for _ in range(6))
        self.p = self.p0  # current predicted / corrected positions (p0, _pa or _pb)
        self._spare_x, self._spare_v = vec(), vec()
        self.ids = np.arange(n, dtype=np.int64)  # original index of each storage slot
        self._spare_ids = np.zeros(n, dtype=np.int64)
        self.lam, self.rho = np.zeros(n, dtype=dt), np.zeros(n, dtype=dt)
        self._grid = _Grid(n, self.layout)
        # the step's neighbour lists (CSR): built from the sorted grid by find_neighbors
        self._first = np.zeros(n + 1, dtype=np.int64)
        self._p0_rows = np.zeros((3, n), dtype=np.float64)
        self._neighbor_list = np.zeros(0, dtype=np.int32 if n < 2**31 else np.int64)
        self._frame = None  # the frame density's own grid and scratch, made when first asked
        if self.vorticity:
            self._omega, self._omega_norm = vec(), np.zeros(n, dtype=dt)
        self._grid_valid = False

    def resize(self, n_particles):
        self._allocate(n_particles)

    # ------------------------------------------------------------------ description
    @property
    def device(self) -> str:
        from . import cpu_path
        return (f"CPU ({platform.processor() or platform.machine()}, {cpu_path(self.threads)}, "
                f"{threading_layer()} layer)")

    def _kernels(self) -> list:
        """The compiled functions this scene runs (a term that is off: not among them; the
        collision response alone, for a solve of zero iterations, compiles when first used)."""
        out = [_cell_numbers, _sort_dense, _gather, _gather_ids, _gather_predicted,
               _count_neighbors,
               _fill_neighbors, _predict, _lambda, _delta, _update_velocity, _density]
        if self.vorticity:
            out += [_vorticity_omega, _vorticity_apply]
        if self.viscosity:
            out.append(_viscosity)
        return out

    def _warm_up(self) -> tuple[float, bool]:
        """Compile (or load from the cache) every function the scene runs, on empty arrays of
        the real types; (seconds taken, whether anything was compiled rather than loaded)."""
        before = sum(sum(k.stats.cache_misses.values()) for k in self._kernels())
        t0 = time.perf_counter()
        dt = self.params.dtype
        e3, e1 = np.zeros((0, 3), dtype=dt), np.zeros(0, dtype=dt)
        ei = np.zeros(0, dtype=np.int64)
        grid = _Grid(0, self.layout)
        start, cells, sparse = grid.arrays()
        c, ob = self.consts, self.obstacles
        _cell_numbers(c, e3, ei)
        _sort_dense(ei, ei, np.zeros(1, dtype=np.int64), ei, np.zeros(0, dtype=np.int64), ei)
        _gather(ei, e3, e3)
        _gather_ids(ei, ei, ei)
        _predict(c, e3, e3, e3)
        first, listed = np.zeros(1, dtype=np.int64), self._neighbor_list[:0]
        rows = np.zeros((3, 0), dtype=np.float64)
        _gather_predicted(ei, e3, e3, rows)
        _count_neighbors(c, start, cells, sparse, e3, rows, first)
        _fill_neighbors(c, start, cells, sparse, e3, rows, first, listed)
        _lambda(c, ob, first, listed, e3, e1, e1)
        _delta(c, ob, first, listed, e3, e1, e3, e3)
        _update_velocity(c, ob, e3, e3, e3)
        _density(c, ob, start, cells, sparse, e3, e1)
        if self.vorticity:
            _vorticity_omega(c, first, listed, e3, e3, e3, e1)
            _vorticity_apply(c, first, listed, e3, e3, e1, e3)
        if self.viscosity:
            _viscosity(c, first, listed, e3, e3, e3)
        after = sum(sum(k.stats.cache_misses.values()) for k in self._kernels())
        return time.perf_counter() - t0, after > before

    # ------------------------------------------------------------------ state transfer
    def _original_order(self, array: np.ndarray) -> np.ndarray:
        out = np.empty_like(array)
        out[self.ids] = array
        return out

    def set_state(self, positions, velocities):
        self.x[:] = np.asarray(positions)
        self.v[:] = np.asarray(velocities)
        self.ids[:] = np.arange(self.n)
        self.p0[:] = self.x
        self.p = self.p0
        self._grid_valid = False

    def get_state(self):
        return self._original_order(self.x), self._original_order(self.v)

    def read(self, name):
        arrays = {"position": self.x, "velocity": self.v, "predicted": self.p,
                  "lambda": self.lam, "density": self.rho, "delta": self._delta}
        if name not in arrays:
            raise KeyError(f"unknown array {name!r}; readable: {', '.join(READABLE)}")
        return self._original_order(arrays[name])

    def frame_density(self):
        """rho (E1) at x with a grid of its own; the state's order is left as it is."""
        if self._frame is None:
            self._frame = (_Grid(self.n, self.layout), np.zeros((self.n, 3), self.params.dtype),
                           np.zeros(self.n, self.params.dtype), np.zeros(self.n, np.int64))
        grid, pos, rho, ids = self._frame
        self._threads_on()
        order = grid.sort(self.consts, self.x, self.ids)
        _gather(order, self.x, pos)
        _gather_ids(order, self.ids, ids)
        _density(self.consts, self.obstacles, *grid.arrays(), pos, rho)
        out = np.empty_like(rho)
        out[ids] = rho
        return out

    def _threads_on(self) -> None:
        if numba.get_num_threads() != self.threads:
            numba.set_num_threads(self.threads)

    def _require_grid(self) -> None:
        self._threads_on()
        if not self._grid_valid:
            raise RuntimeError("find_neighbors must run before this stage")

    def _neighbors(self) -> tuple:
        """(first, neighbour list) of the step, as the neighbour loops take them."""
        self._require_grid()
        return self._first, self._neighbor_list

    # ------------------------------------------------------------------ stages
    def predict(self):
        self._threads_on()
        dest = self._pa
        _predict(self.consts, self.x, self.v, dest)
        self.p = dest
        self._grid_valid = False

    def find_neighbors(self):
        self._threads_on()
        order = self._grid.sort(self.consts, self.p, self.ids)
        # the state in sorted order; p0 keeps the predicted positions (the step's pair set)
        _gather(order, self.x, self._spare_x)
        _gather(order, self.v, self._spare_v)
        _gather_predicted(order, self.p, self.p0, self._p0_rows)
        _gather_ids(order, self.ids, self._spare_ids)
        self.x, self._spare_x = self._spare_x, self.x
        self.v, self._spare_v = self._spare_v, self.v
        self.ids, self._spare_ids = self._spare_ids, self.ids
        self.p = self.p0
        # every particle's neighbours j (j in sorted order), counted, then written: no capacity
        grid = self._grid.arrays()
        _count_neighbors(self.consts, *grid, self.p0, self._p0_rows, self._first)
        np.cumsum(self._first[1:], out=self._first[1:])
        total = int(self._first[-1])
        if len(self._neighbor_list) < total or len(self._neighbor_list) > 2 * total + 1024:
            self._neighbor_list = np.empty(total + total // 8, dtype=self._neighbor_list.dtype)
        _fill_neighbors(self.consts, *grid, self.p0, self._p0_rows, self._first,
                        self._neighbor_list)
        self._grid_valid = True

    def compute_lambda(self):
        _lambda(self.consts, self.obstacles, *self._neighbors(), self.p, self.lam, self.rho)

    def _next_positions(self) -> np.ndarray:
        """A positions buffer that is neither p0 (the pair set) nor the current p (Jacobi)."""
        return self._pb if self.p is self._pa else self._pa

    def apply_delta(self):
        dest = self._next_positions()
        _delta(self.consts, self.obstacles, *self._neighbors(), self.p, self.lam, dest,
               self._delta)
        self.p = dest

    def enforce_boundaries(self):
        self._threads_on()
        dest = self._next_positions()
        _collide_all(self.consts, self.obstacles, self.p, dest)
        self.p = dest

    def update_velocity(self):
        self._threads_on()
        _update_velocity(self.consts, self.obstacles, self.x, self.p, self.v)

    def apply_vorticity(self):
        if not self.vorticity:
            return
        grid = self._neighbors()
        _vorticity_omega(self.consts, *grid, self.p, self.v, self._omega, self._omega_norm)
        _vorticity_apply(self.consts, *grid, self.p, self._omega, self._omega_norm, self.v)

    def apply_viscosity(self):
        if not self.viscosity:
            return
        _viscosity(self.consts, *self._neighbors(), self.p, self.v, self._spare_v)
        self.v, self._spare_v = self._spare_v, self.v

    def commit_positions(self):
        self._threads_on()
        self.x[:] = self.p

    def place_boundaries_at(self, t):
        super().place_boundaries_at(t)
        rows = motion_rows(self.params, self.poses)
        self.obstacles[self._motion_start:self._motion_start + len(rows)] = rows

    def set_time_step(self, dt):
        super().set_time_step(dt)
        self.consts[:] = pack_consts(self.params, self.layout).view(consts_dtype(self.params.dtype))
