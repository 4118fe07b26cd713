"""The GPU backend: every stage a CUDA kernel of ``kernels/``, launched on a device.

The device (:mod:`pbfcli.backends.device`) is CuPy's CUDA device; the tests swap in the same
kernels built for the host. This module holds the stages only: which kernel each launches, on
which buffers, and how the buffers rotate.

All particle state lives on the GPU in ``params.dtype`` as [N, 4] arrays (xyz + padding, one
16- or 32-byte access per particle). Each step sorts the particles by grid cell (cell size h,
a counting sort that is deterministic: ties inside a cell are ordered by the particle's original
id, so the sorted order depends on the positions alone) and keeps the state in that order; ``id``
maps a storage slot to the particle's original index, and host transfers undo the permutation.

The step's pair set is fixed at ``find_neighbors`` by keeping the predicted positions ``p0``:
every neighbour loop visits the 27 cells of ``p0_i`` and takes j when ``|p0_i - p0_j| <= h``
(tested in double exactly as SciPy's cKDTree does), while the kernels are evaluated at the current
positions: the same semantics as the NumPy reference (:mod:`pbfcli.backends.base`), without a
neighbour list and its capacity. Sums are per-particle loops in registers: no float atomics.

``run_steps`` captures the stage launches of a whole interval in a graph and replays it: no host
round trip inside the interval, no per-kernel launch cost.

Emitters and sinks change the state on the device (:class:`DeviceParticles`, kernels/inflow.cu):
a removal or an emission leaves the state in original order with ids 0..n-1, as
:meth:`GpuBackend.set_state` of the host's result would, so both give the same bits.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..inflow import Particles
from ..metrics import FRAME_SUMS, reduce_sums
from ..params import SimParams
from .base import READABLE, Backend, FrameBuffers
from .abi import (MOTION_STRIDE, RESIDUAL_CHUNK, SCAN_TILE, SOLVER_SLOTS, Grid,
                  frame_sum_threads, motion_rows, motion_start, pack_consts, pack_obstacles)
from .device import Device
from .kernels import DEFAULT_BLOCK, KernelVariant, lanes_for

#: Relative margin of the cell size over h: a pair at distance <= h is always in adjacent cells,
#: whatever the rounding of p / cell (computed in double).
CELL_MARGIN = 1e-6
#: A dense cell table is used while it has at most this many cells per particle (or 2^18 cells);
#: beyond that (a domain large relative to h) cells are hashed into a power-of-two table.
DENSE_CELLS_PER_PARTICLE = 2
DENSE_CELLS_MIN = 1 << 18
#: Fraction of the free device memory a simulation may take.
MEMORY_FRACTION = 0.9
SPEED2_MAX = FRAME_SUMS.index("speed2_max")
#: Rows of the state uploaded at a time by set_state.
UPLOAD_ROWS = 1 << 22
#: Shortest interval worth capturing in a CUDA graph (a capture costs about one eager run).
GRAPH_MIN_STEPS = 2
#: Rows first allocated for the particles near an inlet (pbf_inlet_near; grown when more come).
NEAR_ROWS = 256
#: The arrays allocated for the capacity (see GpuBackend.resize) and what their rows count:
#: particles, frame-sum threads, or the residual's partial sums
CAPACITY_ARRAYS = {name: "particle" for name in (
    "x", "v", "spare_x", "spare_v", "p0", "p_a", "p_b", "omega", "lam", "rho", "id",
    "spare_id", "key", "unsorted", "order", "lam_sum", "lam_warm",
    "frame_rho")}
CAPACITY_ARRAYS.update(_speed_sums="sums", parts_a="parts", parts_b="parts_of_parts")


def grid_layout(params: SimParams, n_particles: int) -> Grid:
    """The cell table (cells per axis, size, hashed?, 1/cell size) for a scene and count."""
    cell = params.h * (1.0 + CELL_MARGIN)
    dims = tuple(int(min(max(1, math.ceil(s / cell)), 1 << 30)) for s in params.domain_size)
    cells = dims[0] * dims[1] * dims[2]
    if cells <= max(DENSE_CELLS_PER_PARTICLE * n_particles, DENSE_CELLS_MIN):
        return Grid(dims, cells, False, 1.0 / cell)
    buckets = 1 << max(12, (max(1, n_particles) - 1).bit_length())
    return Grid(dims, buckets, True, 1.0 / cell)


def bytes_needed(params: SimParams, n_particles: int, frames: bool = False) -> int:
    """Device bytes the backend allocates for a scene: state, scratch and cell tables; with
    ``frames`` what writing frames adds (the frame density and the export arrays, allocated at
    the first frame)."""
    real = params.dtype.itemsize
    chebyshev = params.solver is not None and params.solver.chebyshev
    vectors = 6 + (1 if params.vorticity_epsilon is not None else 0) \
        + (1 if chebyshev else 0)  # [N, 4] arrays; Chebyshev keeps one more iterate
    warm = params.solver is not None and params.solver.warm_start
    scalars_real = 2 + (2 if warm else 0)  # lambda, rho (+ warm start's two)
    scalars_int = 5  # id, spare id, key, unsorted, order
    if params.varying_count:
        scalars_int += 2  # emitters and sinks: the compaction's keep flags and ranks
    if frames:
        scalars_real += 1 + 3 * 3 + 1  # frame density; exported state, world, velocity, density
    _, buckets, _, _ = grid_layout(params, n_particles)
    tiles = -(-(buckets + 1) // SCAN_TILE)
    residual_parts = 2 * 8 * (n_particles // RESIDUAL_CHUNK + 1) if chebyshev else 0
    return (n_particles * (vectors * 4 * real + scalars_real * real + scalars_int * 4)
            + (2 * buckets + 1 + tiles) * 4 + residual_parts + (1 << 16))


def check_device_memory(params: SimParams, capacity: int, dev) -> None:
    """Refuse a scene whose ``capacity`` particles need more of the device's free memory than
    the backend may take."""
    free, total = dev.memory()
    need = bytes_needed(params, capacity)
    if need > MEMORY_FRACTION * free:
        raise InputError(
            f"{capacity:,} particles need about {need / 2**30:.2f} GiB on the GPU "
            f"({need / max(1, capacity):.0f} B/particle), more than the "
            f"{free / 2**30:.2f} GiB free of {total / 2**30:.1f} GiB on {dev.name}; "
            "use a larger fluid.spacing")


def largest_count(params: SimParams, free_bytes: int, frames: bool = False) -> int:
    """The most particles of this scene's kind that ``free_bytes`` of device memory hold (the
    backend takes at most MEMORY_FRACTION of what is free)."""
    budget = MEMORY_FRACTION * free_bytes
    low, high = 0, 1 << 31  # int32 particle indices
    while low < high:  # bytes_needed grows with the count
        mid = (low + high + 1) // 2
        if bytes_needed(params, mid, frames) <= budget:
            low = mid
        else:
            high = mid - 1
    return low


class GpuBackend(Backend):
    """All stages as CUDA kernels (kernels/*.cu) on one device, in float32 or float64."""

    name = "gpu"

    def __init__(self, params: SimParams, n_particles: int, block: int = DEFAULT_BLOCK,
                 lanes: int | None = None, device: Device | None = None,
                 capacity: int | None = None):
        """``lanes``: threads per particle in the neighbour loops; None picks them from the
        particle count and the device (kernels.lanes_for). ``device``: where the kernels run
        (None: the one :func:`pbfcli.backends.kernel_device` gives, CuPy's by default).
        ``capacity``: the most particles :meth:`resize` may give it (emitters, sinks): every
        array is allocated for that many once, and the stages run on the first ``n`` rows
        (None: ``n_particles``)."""
        super().__init__(params, n_particles)
        self.capacity = self.n if capacity is None else max(self.n, int(capacity))
        if device is None:
            from . import kernel_device
            device = kernel_device()
        self.dev = device
        self._choose_kernels(block, lanes)
        self._allocate_state()
        self._upload_scene()
        self._allocate_solver()
        self._allocate_inflow()
        self._frame_out: FrameBuffers | None = None  # the device side of export_frame (on use)
        self._frame_out_copied = None  # the mark of its last copies to the host
        self._speed_sums = None  # max_speed's rows (on use)
        self._delta_source = None  # positions the last apply_delta started from, while intact
        self._grid_valid = False
        self._graphs: dict[tuple, object] = {}
        self._own_capacity_arrays()
        # p: the current predicted / corrected positions (one of p0, p_a, spare_x, p_b);
        # p_prev: the iterate before it (Chebyshev reads both)
        self.p = self.p_prev = self.p0
        self._bind()
        self.place_boundaries(0.0)  # the moving obstacles' motion records at t = 0
        self.dev.synchronize()

    def _choose_kernels(self, block: int, lanes: int | None) -> None:
        """The cell table, the memory check, the kernel variant, and its kernels compiled and
        loaded (before any capture)."""
        self.grid = grid_layout(self.params, self.capacity)
        self.dims, self.n_buckets = self.grid.dims, self.grid.n_buckets
        check_device_memory(self.params, self.capacity, self.dev)
        if lanes is None:
            lanes = lanes_for(self.capacity, self.dev.resident_threads)
        self.variant = KernelVariant.for_params(self.params, hashed_grid=self.grid.hashed,
                                                block=block, lanes=lanes)
        self._kernels = self.dev.load(self.variant)
        self.block = block

    def _allocate_state(self) -> None:
        """The particle arrays ([capacity, 4] vectors, per-particle scalars) and the cell
        table's."""
        dev, dt, n = self.dev, self.params.dtype, self.capacity
        vec = lambda: dev.zeros((n, 4), dt)  # noqa: E731
        self.x, self.v, self.spare_x, self.spare_v, self.p0, self.p_a = (
            vec(), vec(), vec(), vec(), vec(), vec())
        self.omega = vec() if self.params.vorticity_epsilon is not None else None
        self.lam, self.rho = dev.zeros(n, dt), dev.zeros(n, dt)
        self.id, self.spare_id = dev.zeros(n, np.int32), dev.zeros(n, np.int32)
        self.key, self.unsorted, self.order = (dev.zeros(n, np.int32) for _ in range(3))
        self.count = dev.zeros(self.n_buckets, np.int32)  # zero between uses
        self.start = dev.zeros(self.n_buckets + 1, np.int32)
        self.tiles = -(-self.n_buckets // SCAN_TILE)
        self.tile_sums = dev.zeros(self.tiles, np.int32)
        self.frame_rho = None

    def _upload_scene(self) -> None:
        """The scene's constants and obstacle buffer on the device, the ids in original order,
        and where the moving obstacles' motion records are: the interval's records, a row per
        step, which pbf_move_boundaries copies into the obstacle buffer at the start of each
        step (motion_table, uploaded per interval)."""
        dev, params = self.dev, self.params
        host_consts, host_obstacles = pack_consts(params, self.grid), pack_obstacles(params)
        self.consts = dev.zeros(host_consts.shape, host_consts.dtype)
        self.obstacles = dev.zeros(host_obstacles.shape, host_obstacles.dtype)
        dev.upload(self.consts, host_consts)
        dev.upload(self.obstacles, host_obstacles)
        self._upload_identity(self.id)
        self._motion_first = motion_start(params)
        self._motion_width = MOTION_STRIDE * sum(
            obs.motion is not None for obs in params.obstacles)
        self.motion_table = None
        self._motion_row = self._motion_rows = 0

    def _allocate_solver(self) -> None:
        """The solver options' arrays (pbfcli.solver): for Chebyshev, the iterate before p
        (p_b: a fourth position buffer), the residual's partial sums and the iteration's state;
        for the warm start, this step's summed lambda (storage order) and the previous step's,
        sorted."""
        dev, dt, n = self.dev, self.params.dtype, self.capacity
        self.p_b = self.parts_a = self.parts_b = self.solver_state = None
        self._fallbacks_reported = 0
        if self.variant.chebyshev:
            self.p_b = dev.zeros((n, 4), dt)
            self.parts_a = dev.zeros(-(-n // RESIDUAL_CHUNK), np.float64)
            self.parts_b = dev.zeros(-(-self.parts_a.shape[0] // RESIDUAL_CHUNK), np.float64)
            self.solver_state = dev.zeros(len(SOLVER_SLOTS), np.float64)
        self.lam_sum = self.lam_warm = None
        if self.variant.warm_start:
            self.lam_sum, self.lam_warm = dev.zeros(n, dt), dev.zeros(n, dt)

    def _allocate_inflow(self) -> None:
        """Emitters and sinks (DeviceParticles): keep flags and their ranks, indexed by original
        id (the capacity's rows, not cut by resize), the scan's tile sums, the sink boxes, and
        the particles near an inlet (allocated on use)."""
        dev, n = self.dev, self.capacity
        self.keep = self.rank = self.rank_tiles = self.sinks = None
        self.near_place = self.near_found = self.near_x = self.near_v = None
        if not self.variant.inflow:
            return
        self.keep, self.rank = dev.zeros(n, np.int32), dev.zeros(n + 1, np.int32)
        self.rank_tiles = dev.zeros(max(1, -(-n // SCAN_TILE)), np.int32)
        boxes = np.array([[*lo, *hi] for lo, hi in self.params.sinks], np.float64).reshape(-1)
        self.sinks = dev.zeros(max(1, boxes.size), np.float64)
        dev.upload(self.sinks[:boxes.size], boxes)
        self.near_place, self.near_found = dev.zeros(4, np.float64), dev.zeros(1, np.int32)

    def _own_capacity_arrays(self) -> None:
        """The capacity's arrays kept behind the views the stages use (see resize)."""
        self._full: dict[int, tuple[object, str]] = {}
        for name, kind in CAPACITY_ARRAYS.items():
            if getattr(self, name) is not None:
                setattr(self, name, self._owned(getattr(self, name), kind))

    def _bind(self) -> None:
        """Argument checks and launch shapes, with the arguments every launch shares bound
        once (a launch names only those it adds)."""
        dev = self.dev
        self._bound = self.variant.bind(null=dev.null, common={
            "n": self.n, "consts": self.consts, "obstacles": self.obstacles, "start": self.start,
            "count": self.count, "m": self.n_buckets, "tiles": self.tiles,
            "tile_sums": self.tile_sums})

    # ------------------------------------------------------------------ capacity
    def _rows(self, kind: str, n: int) -> int:
        """Rows of an array of ``kind`` (CAPACITY_ARRAYS) that ``n`` particles use."""
        if kind == "particle":
            return n
        if kind == "sums":
            return frame_sum_threads(n)
        parts = -(-n // RESIDUAL_CHUNK)  # the residual's partial sums
        return parts if kind == "parts" else -(-parts // RESIDUAL_CHUNK)

    def _owned(self, full, kind: str):
        """The rows of capacity array ``full`` that the present count uses (``full`` itself
        where that is all of it), remembered for :meth:`resize`."""
        rows = self._rows(kind, self.n)
        view = full if rows == full.shape[0] else full[:rows]
        self._full[id(view)] = (full, kind)
        return view

    def resize(self, n_particles):
        """Run on the first ``n_particles`` rows of the arrays allocated for the capacity:
        every view is cut anew (nothing is allocated), launches are bound to the new count."""
        n = int(n_particles)
        if n > self.capacity:
            raise ValueError(f"{n} particles: more than the capacity of {self.capacity}")
        self.n = n
        old, self._full, views = self._full, {}, {}
        for key, (full, kind) in old.items():
            views[key] = self._owned(full, kind)
        for name in (*CAPACITY_ARRAYS, "p", "p_prev"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, views[id(value)])
        if self._frame_out is not None:
            for name in ("state", "world", "velocity", "density", "sums"):
                setattr(self._frame_out, name, views[id(getattr(self._frame_out, name))])
        self._delta_source = None
        self._grid_valid = False
        self._graphs.clear()  # captured with the old count
        self._bind()

    # ------------------------------------------------------------------ description
    @property
    def device(self) -> str:
        return self.dev.name

    @property
    def stream(self):
        """The CUDA stream every launch is queued on (CuPy's device; for tools and timing)."""
        return self.dev.stream

    def memory_bytes(self) -> int:
        """Device bytes held by this backend's arrays."""
        arrays = [self.x, self.v, self.spare_x, self.spare_v, self.p0, self.p_a, self.omega,
                  self.motion_table,
                  self.p_b, self.parts_a, self.parts_b, self.solver_state, self.lam_sum,
                  self.lam_warm,
                  self.lam, self.rho, self.id, self.spare_id, self.key, self.unsorted, self.order,
                  self.count, self.start, self.tile_sums, self.consts, self.obstacles,
                  self.frame_rho, self._speed_sums,
                  self.keep, self.rank, self.rank_tiles, self.sinks, self.near_place,
                  self.near_found, self.near_x, self.near_v]
        if self._frame_out is not None:
            arrays += vars(self._frame_out).values()
        return sum(a.nbytes for a in arrays if a is not None)

    # ------------------------------------------------------------------ launching
    def _launch(self, name: str, **args) -> None:
        """Launch a kernel with named arguments (abi.KERNELS), checked before they reach the
        device."""
        self._kernels[name](*self._bound[name].prepare(args))

    def _buffer_state(self) -> tuple:
        return tuple(id(a) for a in (self.x, self.v, self.spare_x, self.spare_v, self.id,
                                     self.spare_id, self.p, self.p_prev, self.motion_table))

    def _require_grid(self) -> None:
        if not self._grid_valid:
            raise RuntimeError("find_neighbors must run before this stage (the cell tables "
                               "were rebuilt by frame_density or not built yet)")

    # ------------------------------------------------------------------ state transfer
    def _upload_identity(self, dest) -> None:
        """dest[i] = i (the original order), a chunk at a time."""
        for start in range(0, self.n, UPLOAD_ROWS):
            stop = min(self.n, start + UPLOAD_ROWS)
            self.dev.upload(dest[start:stop], np.arange(start, stop, dtype=np.int32))

    def _upload(self, dest, values: np.ndarray, first: int = 0) -> None:
        """[N, 3] host rows into rows ``first``.. of a [.., 4] device array, a chunk at a time
        (the host never holds a padded copy of the whole state)."""
        for start in range(0, len(values), UPLOAD_ROWS):
            rows = values[start:start + UPLOAD_ROWS]
            host = np.zeros((len(rows), 4), dtype=self.params.dtype)
            host[:, :3] = rows
            self.dev.upload(dest[first + start:first + start + len(rows)], host)

    def _download(self, array, width: int | None = 3, ids=None,
                  host_ids: np.ndarray | None = None) -> np.ndarray:
        """A storage-order device array on the host, in original particle order (``ids``: the
        original index of each slot, ``id`` unless given; ``host_ids``: those already
        downloaded)."""
        sorted_host = self.dev.download(array)
        if host_ids is None:
            host_ids = self.dev.download(self.id if ids is None else ids)
        ids = host_ids
        if width is not None:
            sorted_host = sorted_host[:, :width]
        out = np.empty_like(sorted_host)
        out[ids] = sorted_host
        return out

    def set_state(self, positions, velocities):
        self._upload(self.x, positions)
        self._upload(self.v, velocities)
        self._upload_identity(self.id)
        self._state_replaced()
        self.dev.synchronize()

    def _state_replaced(self) -> None:
        """After x, v and id were replaced (in original order): p = p0 = x, no grid."""
        self.dev.copy(self.p0, self.x)
        self.p = self.p_prev = self.p0
        self._grid_valid = False
        self._delta_source = None

    def inflow_particles(self):
        return DeviceParticles(self) if self.variant.inflow else None

    def get_state(self):
        ids = self.dev.download(self.id)  # once for both arrays
        return self._download(self.x, host_ids=ids), self._download(self.v, host_ids=ids)

    def carried_state(self):
        if self.lam_sum is None:
            return {}
        return {"lambda_sum": self._download(self.lam_sum, None)}

    def set_carried_state(self, arrays):
        if self.lam_sum is None:
            return super().set_carried_state(arrays)
        # set_state leaves storage order = original order: the sum goes in as it is
        self.dev.upload(self.lam_sum, np.ascontiguousarray(arrays["lambda_sum"],
                                                           dtype=self.params.dtype))

    def read(self, name):
        if name == "position":
            return self._download(self.x)
        if name == "velocity":
            return self._download(self.v)
        if name == "predicted":
            return self._download(self.p)
        if name == "lambda":
            return self._download(self.lam, None)
        if name == "density":
            return self._download(self.rho, None)
        if name == "delta":
            return self._download(self._recompute_delta())
        raise KeyError(f"unknown array {name!r}; readable: {', '.join(READABLE)}")

    def _recompute_delta(self):
        """Δp of the last apply_delta, recomputed (same kernel, same inputs, so the same bits)
        from the positions it started from; the step itself never stores Δp."""
        if self._delta_source is None or not self._grid_valid:
            raise RuntimeError("delta is readable only right after apply_delta")
        delta = self.dev.zeros((self.n, 4), self.params.dtype)
        self._launch("pbf_delta", p0=self.p0, p=self._delta_source, lambdas=self.lam,
                     p_out=None, delta_out=delta, p_prev=None, solver=None, lambda_sum=None)
        return delta

    def _sort_frame_density(self) -> None:
        """frame_rho = rho (E1) at x with a grid of its own, in that grid's order (spare_id:
        the original index of each of its slots); the state's order is left as it is."""
        if self.frame_rho is None:
            self.frame_rho = self._owned(self.dev.zeros(self.capacity, self.params.dtype),
                                         "particle")
        scratch = self.p_a if self.p is not self.p_a else self.spare_x
        self._launch("pbf_cell_keys", pos=self.x, key=self.key)
        self._sort_by_key(self.id)
        self._launch("pbf_gather_positions", order=self.order, pos=self.x, id=self.id,
                     pos_out=scratch, id_out=self.spare_id)
        self._launch("pbf_density", pos=scratch, rho_out=self.frame_rho)
        self._grid_valid = False
        self._delta_source = None

    def frame_density(self):
        """rho (E1) at x with a grid of its own; the state's order is left as it is."""
        self._sort_frame_density()
        return self._download(self.frame_rho, None, ids=self.spare_id)

    # ------------------------------------------------------------------ frames
    def frame_buffers(self) -> FrameBuffers:
        """Page-locked host buffers: the copies into them run beside the next steps."""
        n, real, host = self.n, self.params.dtype, self.dev.host_array
        return FrameBuffers(state=host((n, 3), real), world=host((n, 3), real),
                            velocity=host((n, 3), real), density=host(n, real),
                            sums=host((frame_sum_threads(n), len(FRAME_SUMS)), np.float64))

    def export_frame(self, into: FrameBuffers):
        """Queue the frame: its density, the arrays in original order (world positions added in
        double on the device), the metric sums, and their copies into ``into`` beside the
        stream. Returns at once; the mark says when ``into`` is filled."""
        out = self._frame_out
        if out is None:
            n, real, zeros, own = self.capacity, self.params.dtype, self.dev.zeros, self._owned
            try:
                out = FrameBuffers(
                    state=own(zeros((n, 3), real), "particle"),
                    world=own(zeros((n, 3), real), "particle"),
                    velocity=own(zeros((n, 3), real), "particle"),
                    density=own(zeros(n, real), "particle"),
                    sums=own(zeros((frame_sum_threads(n), len(FRAME_SUMS)), np.float64),
                             "sums"))
            except MemoryError:  # CuPy's OutOfMemoryError: the card is full with the state
                return super().export_frame(into)  # the frame through the host, at once
            self._frame_out = out
        else:
            self.dev.wait_for(self._frame_out_copied)  # the last frame's copies have read it
        self._sort_frame_density()
        self._launch("pbf_frame_export", x=self.x, v=self.v, id=self.id, rho=self.frame_rho,
                     rho_id=self.spare_id, state_out=out.state, world_out=out.world,
                     velocity_out=out.velocity, density_out=out.density)
        self._launch("pbf_frame_sums", threads=len(out.sums), x=self.x, v=self.v,
                     rho=self.frame_rho, sums_out=out.sums)
        self._frame_out_copied = self.dev.download_async(
            [(out.state, into.state), (out.world, into.world), (out.velocity, into.velocity),
             (out.density, into.density), (out.sums, into.sums)])
        return self._frame_out_copied

    def max_speed(self) -> float:
        """The fastest particle's speed, reduced on the device (one row per sum thread)."""
        if self._speed_sums is None:
            self._speed_sums = self._owned(self.dev.zeros(
                (frame_sum_threads(self.capacity), len(FRAME_SUMS)), np.float64), "sums")
        self._launch("pbf_frame_sums", threads=len(self._speed_sums), x=self.x, v=self.v,
                     rho=self.rho, sums_out=self._speed_sums)
        return float(np.sqrt(reduce_sums(self.dev.download(self._speed_sums))[SPEED2_MAX]))

    # ------------------------------------------------------------------ moving boundaries
    def place_boundaries_at(self, t):
        super().place_boundaries_at(t)
        if self._motion_width:
            self.dev.upload(self.obstacles[self._motion_first:
                                           self._motion_first + self._motion_width],
                            motion_rows(self.params, self.poses))

    def schedule_motion(self, t0, dt, steps):
        """Upload the interval's motion records (struct PbfMotion), one row per step (the
        steps' end times t0 + k dt, as the base class's schedule): a captured interval replays
        them."""
        if not self._motion_width or steps <= 0:
            return
        obstacles = self.params.obstacles
        table = np.stack([motion_rows(self.params, [None if o.motion is None else o.pose(t)
                                                    for o in obstacles])
                          for t in (t0 + k * dt for k in range(1, steps + 1))]).reshape(-1)
        if self.motion_table is None or self.motion_table.shape[0] < table.shape[0]:
            self.motion_table = self.dev.zeros(table.shape, table.dtype)
        self.dev.upload(self.motion_table[:table.shape[0]], table)
        self._motion_row, self._motion_rows = 0, steps

    def move_boundaries(self):
        if not self._motion_width or self._motion_row >= self._motion_rows:
            return  # no step scheduled (a step outside Simulation.advance): the poses stay
        self._launch("pbf_move_boundaries", width=self._motion_width, first=self._motion_first,
                     row=self._motion_row, table=self.motion_table, obstacles_out=self.obstacles)
        self._motion_row += 1

    # ------------------------------------------------------------------ stages
    def predict(self):
        # v += dt g; p = x + dt v; cell keys and histogram of p (the grid's first pass, fused)
        self._launch("pbf_predict", x=self.x, v=self.v, p=self.p_a, key=self.key)
        self.p = self.p_a
        self._grid_valid = False
        self._delta_source = None

    def _sort_by_key(self, ids) -> None:
        """start (cell ranges) and order (storage slot of each sorted slot) from key and count."""
        self._launch("pbf_scan_tiles")
        self._launch("pbf_scan_totals")
        self._launch("pbf_scan_add")
        self._launch("pbf_scatter", key=self.key, unsorted=self.unsorted)
        self._launch("pbf_rank", key=self.key, id=ids, unsorted=self.unsorted, order=self.order)

    def find_neighbors(self):
        # keys and the cell histogram were computed by pbf_predict at p (fused, docs/design.md §2)
        self._sort_by_key(self.id)
        self._launch("pbf_gather", order=self.order, x=self.x, v=self.v, p=self.p, id=self.id,
                     x_out=self.spare_x, v_out=self.spare_v, p0_out=self.p0,
                     id_out=self.spare_id)
        self.x, self.spare_x = self.spare_x, self.x
        self.v, self.spare_v = self.spare_v, self.v
        self.id, self.spare_id = self.spare_id, self.id
        self.p = self.p_prev = self.p0
        self._grid_valid = True

    def compute_lambda(self):
        self._require_grid()
        self._launch("pbf_lambda", p0=self.p0, p=self.p, lambda_out=self.lam, rho_out=self.rho)

    def _next_positions(self):
        """The buffer an iteration writes: never p (Jacobi), nor the iterate before it when
        Chebyshev reads that too, nor p0 (the step's pair set)."""
        if self.p_b is None:
            return self.p_a if self.p is not self.p_a else self.spare_x
        return next(b for b in (self.p_a, self.spare_x, self.p_b)
                    if b is not self.p and b is not self.p_prev)

    def apply_delta(self):
        self._require_grid()
        dest = self._next_positions()
        self._launch("pbf_delta", p0=self.p0, p=self.p, lambdas=self.lam, p_out=dest,
                     delta_out=None, p_prev=self.p_prev, solver=self.solver_state,
                     lambda_sum=self.lam_sum)
        self._delta_source = self.p
        self.p_prev, self.p = self.p, dest

    def warm_start(self):
        self._require_grid()
        self._launch("pbf_gather_lambda", order=self.order, lambda_sum=self.lam_sum,
                     lambda_out=self.lam_warm)
        dest = self._next_positions()
        self._launch("pbf_delta", p0=self.p0, p=self.p, lambdas=self.lam_warm, p_out=dest,
                     delta_out=None, p_prev=None, solver=None, lambda_sum=None)
        self._delta_source = None  # "delta" is readable after an iteration's apply_delta only
        self.p_prev, self.p = self.p, dest

    def solver_check(self, iteration):
        self._launch("pbf_residual_parts", rho=self.rho,
                     parts=self.parts_a.shape[0], parts_out=self.parts_a)
        parts, spare, count = self.parts_a, self.parts_b, self.parts_a.shape[0]
        while count > RESIDUAL_CHUNK:
            outputs = -(-count // RESIDUAL_CHUNK)
            self._launch("pbf_sum_parts", n_parts=count, outputs=outputs, parts=parts,
                         parts_out=spare)
            parts, spare, count = spare, parts, outputs
        self._launch("pbf_solver_check", n_parts=count, iteration=iteration, parts=parts,
                     solver=self.solver_state)

    def solver_fallbacks(self):
        if self.solver_state is None:
            return 0
        total = int(self.dev.download(self.solver_state)[SOLVER_SLOTS.index("fallbacks")])
        new, self._fallbacks_reported = total - self._fallbacks_reported, total
        return new

    def enforce_boundaries(self):
        dest = self.p_a if self.p is not self.p_a else self.spare_x  # p0 keeps the pair set
        self._launch("pbf_collide", p=self.p, p_out=dest)
        self.p = dest

    def update_velocity(self):
        self._launch("pbf_update_velocity", x=self.x, p=self.p, v_out=self.v)

    def apply_vorticity(self):
        if self.omega is None:
            return  # the scene has no vorticity term: nothing compiled, nothing launched
        self._require_grid()
        self._launch("pbf_vorticity_omega", p0=self.p0, p=self.p, v=self.v, omega_out=self.omega)
        self._launch("pbf_vorticity_apply", p0=self.p0, p=self.p, omega=self.omega, v=self.v)

    def apply_viscosity(self):
        if not self.variant.viscosity:
            return
        self._require_grid()
        self._launch("pbf_viscosity", p0=self.p0, p=self.p, v=self.v, v_out=self.spare_v)
        self.v, self.spare_v = self.spare_v, self.v

    def commit_positions(self):
        self._launch("pbf_commit", x=self.x, p=self.p)

    # ------------------------------------------------------------------ execution
    def set_time_step(self, dt):
        """New solver step (dt = "auto"): rewrite the constants in place, on the stream.

        The constants keep their device address, so captured graphs stay valid and read the new
        dt on their next replay.
        """
        super().set_time_step(dt)
        self.dev.upload(self.consts, pack_consts(self.params, self.grid))
        self.dev.synchronize()

    def run_steps(self, count, step):
        """Run ``count`` steps as one graph (captured once per interval and buffer state)."""
        if count < GRAPH_MIN_STEPS:
            for _ in range(count):
                step()
            return
        key = (count, self._buffer_state())
        entry = self._graphs.get(key)
        if entry is None:
            def steps():
                for _ in range(count):
                    step()
            graph = self.dev.capture(steps)
            after = self._host_state()
            self._graphs[key] = (graph, after)
        else:
            graph, after = entry
            self._set_host_state(after)
        self.dev.replay(graph)

    def _host_state(self) -> dict:
        names = ("x", "v", "spare_x", "spare_v", "id", "spare_id", "p", "p_prev",
                 "_delta_source")
        state = {name: getattr(self, name) for name in names}
        state["_grid_valid"] = self._grid_valid
        return state

    def _set_host_state(self, state: dict) -> None:
        for name, value in state.items():
            setattr(self, name, value)

    def synchronize(self):
        self.dev.synchronize()


class DeviceParticles(Particles):
    """A :class:`GpuBackend`'s state as :meth:`pbfcli.inflow.Inflow.exchange` changes it, on
    the device: a sink's removal is a stream compaction (pbf_sink_keep, the scan, pbf_compact),
    the particles near an inlet come to the host (pbf_inlet_near), emitted rows go up after
    the state. One per exchange (it knows what that exchange did to the storage order).

    Host round trips (each a wait for the stream): per step with a sink, the survivors' count
    (one integer); per layer due, the count and the rows of the particles near the inlet. The
    state itself stays on the device."""

    def __init__(self, backend: GpuBackend):
        self.b, self.dtype = backend, backend.params.dtype
        self._ordered = False  # the state in original order with ids 0..n-1 (compacted)
        self._ranked = False  # rank is the identity (a removal ran and kept every particle)

    @property
    def count(self) -> int:
        return self.b.n

    def remove_inside(self, sinks) -> int:
        """(``sinks``: the scene's boxes, which the backend uploaded when it was built.)"""
        b = self.b
        n = b.n
        kept = self._rank(len(b.params.sinks))
        if kept < n:
            self._compact(kept)
        else:
            self._ranked = True
        return n - kept

    def _rank(self, n_sinks: int) -> int:
        """keep (by original id) and its exclusive scan rank, of the present count: the
        survivors' count, read back."""
        b = self.b
        n = b.n
        b._launch("pbf_sink_keep", x=b.x, id=b.id, n_sinks=n_sinks, sinks=b.sinks,
                  keep_out=b.keep)
        b._launch("pbf_scan_tiles", m=n, count=b.keep, start=b.rank, tile_sums=b.rank_tiles)
        b._launch("pbf_scan_totals", tiles=-(-n // SCAN_TILE), m=n, tile_sums=b.rank_tiles,
                  start=b.rank)
        b._launch("pbf_scan_add", m=n, start=b.rank, tile_sums=b.rank_tiles)
        return int(b.dev.download(b.rank[n:n + 1])[0])

    def _compact(self, kept: int) -> None:
        """The particles rank keeps, in original order (ids 0..kept-1), ``kept`` of them."""
        b = self.b
        b._launch("pbf_compact", rank=b.rank, id=b.id, x=b.x, v=b.v, x_out=b.spare_x,
                  v_out=b.spare_v, id_out=b.spare_id)
        b.x, b.spare_x = b.spare_x, b.x
        b.v, b.spare_v = b.spare_v, b.v
        b.id, b.spare_id = b.spare_id, b.id
        if kept != b.n:
            b.resize(kept)
        b._state_replaced()
        self._ordered = True

    def near(self, point, reach):
        b, dev = self.b, self.b.dev
        if b.n == 0:
            empty = np.zeros((0, 3), self.dtype)
            return empty, empty
        dev.upload(b.near_place, np.array([*point, reach * reach], np.float64))
        while True:
            if b.near_x is None:
                b.near_x, b.near_v = dev.zeros((NEAR_ROWS, 4), self.dtype), \
                    dev.zeros((NEAR_ROWS, 4), self.dtype)
            room = b.near_x.shape[0]
            dev.upload(b.near_found, np.zeros(1, np.int32))
            b._launch("pbf_inlet_near", x=b.x, v=b.v, place=b.near_place, room=room,
                      found=b.near_found, x_out=b.near_x, v_out=b.near_v)
            found = int(dev.download(b.near_found)[0])
            if found <= room:
                break
            rows = 1 << (found - 1).bit_length()  # more than room: all of them, again
            b.near_x, b.near_v = dev.zeros((rows, 4), self.dtype), dev.zeros((rows, 4),
                                                                              self.dtype)
        return dev.download(b.near_x[:found])[:, :3], dev.download(b.near_v[:found])[:, :3]

    def append(self, x, v):
        b = self.b
        if not self._ordered and b.n:  # the storage order of the last step: back to original
            if not self._ranked:
                self._rank(0)
            self._compact(b.n)
        first = b.n
        b.resize(first + len(x))
        b._upload(b.x, x, first)
        b._upload(b.v, v, first)
        b.dev.upload(b.id[first:], np.arange(first, b.n, dtype=np.int32))
        b._state_replaced()
        self._ordered = True
