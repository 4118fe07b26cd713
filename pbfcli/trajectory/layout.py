"""The trajectory file's layout: VTKHDF 2.2 PolyData with time steps, plus pbf's own group.

This module is the only code that knows the layout. ``/VTKHDF`` is what VTK's ``vtkHDFReader``
(and so ParaView and ``pyvista.read``) reads: every frame's points appended to one ``Points``
dataset, chunked by frame; one vertex per particle stored once and reused by every step
(``Steps/PartOffsets``, ``CellOffsets`` and ``ConnectivityIdOffsets`` all 0, ``PointOffsets`` =
frame x N). ``/pbf`` holds the scene as given and as resolved, the software version, backend,
device and precision, per-frame metrics, and the exact solver state of the last complete frame
(for ``--resume``): only the part of it that the frame's own rows do not hold exactly (see
:func:`saved_state_parts`), so a frame that holds its state costs no second copy of it.

Live reading (HDF5 SWMR): the writer creates every dataset and attribute first, then switches the
file to single-writer/multiple-reader mode; from then on it only grows datasets and rewrites
fixed-size values in place, so readers (``Trajectory``, h5py with ``swmr=True``, ``pbf info``,
``pbf render``) can open the file while a run writes it. A frame is complete once the scalar
dataset ``/pbf/frames_complete`` counts it: each frame's data is written (:func:`append_frame`)
and flushed first, then ``frames_complete`` and VTK's ``Steps`` attribute ``NSteps`` are set in
place (:func:`count_frame`) and flushed again. A reader counts ``min(frames_complete, rows
stored)``, so a frame in flight is never shown.

Checksums: every dataset except the scalar ``frames_complete`` is chunked with HDF5's
Fletcher-32 filter, so a damaged chunk fails its read instead of returning wrong numbers (the
filter changes how values are stored, never the values); HDF5's own metadata carries checksums
too. Rows are written at their frame's place (:func:`put_rows`), not after whatever is stored:
``--resume`` writes the frame that was in flight again over its partial rows, and the file
becomes the one an uninterrupted run writes without ever being cut.

Writing a frame costs what its bytes cost: a writer opens the datasets a frame writes once
(:class:`FrameDatasets`), and writes every chunk whole (``H5Dwrite_chunk``) with the checksum
HDF5's filter would store, computed by :mod:`.checksum` (:class:`Appendable`): a frame's points
and fields are each one chunk, and the datasets that grow a row a frame have small chunks
(:data:`FRAME_ROW_CHUNK`) kept in memory. The stored bytes are those of HDF5's filter, so every
reader checks them as it checks any Fletcher-32 chunk. A frame is two flushes, the data's and
its count's: one flush gives no order between its writes, and the count must never reach the
disk before the frame's data does.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import struct
import time

import h5py
import numpy as np
from h5py import h5a, h5s

from .. import __version__
from ..metrics import COUNT_METRICS, FRAME_METRICS, OPTIONAL_FRAME_METRICS, FrameMetrics
from . import checksum, hdf5

FORMAT_VERSION = 1
POINT_FIELDS = ("velocity", "density")
TOPOLOGIES = ("Vertices", "Lines", "Polygons", "Strips")
STATUS_LEN = 16  # fixed-length status attribute, rewritten in place under SWMR
MESSAGE_LEN = 512
HOST_LEN = 256

VTKHDF = "VTKHDF"
PBF = "pbf"
POINTS = "VTKHDF/Points"
POINT_DATA = "VTKHDF/PointData"
STEPS = "VTKHDF/Steps"
TIMES = "VTKHDF/Steps/Values"
METRICS = "pbf/metrics"
RESUME = "pbf/resume"
FRAMES_COMPLETE = "frames_complete"  # a dataset of /pbf: the complete-frame marker


def ascii_text(text: str) -> np.bytes_:
    """A fixed-length ASCII string attribute, the kind VTK's reader expects."""
    return np.bytes_(text.encode("ascii", "replace"))


def fixed_text(text: str, length: int) -> np.ndarray:
    """A fixed-length UTF-8 string (cut to ``length`` bytes) that can be rewritten in place."""
    raw = text.encode("utf-8", "replace")[:length]
    return np.array(raw.decode("utf-8", "ignore").encode("utf-8"), dtype=f"S{length}")


def attr_value(value):
    """Attributes as Python values: bytes and 0-d string arrays to str."""
    if isinstance(value, np.ndarray) and value.dtype.kind == "S" and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", "replace")
    return value


def appendable(group: h5py.Group, name: str, shape_tail: tuple, dtype, chunk_rows: int):
    """A dataset that grows by rows along its first axis, chunked ``chunk_rows`` rows at a time,
    each chunk checksummed."""
    return group.create_dataset(name, shape=(0, *shape_tail), maxshape=(None, *shape_tail),
                                dtype=dtype, chunks=(max(1, chunk_rows), *shape_tail),
                                fletcher32=True)


def checksummed(group: h5py.Group, name: str, data=None, *, shape=None, dtype=None):
    """A dataset written once, stored as one checksummed chunk (an empty one holds nothing to
    check, and HDF5 cannot chunk it). Its first axis is declared resizable, as the growing
    datasets' are: HDF5 2 stores a fixed-size chunked dataset in a layout that the HDF5 inside
    VTK 9 cannot read ("bad version number for layout message")."""
    if data is not None:
        data = np.asarray(data)
        shape, dtype = data.shape, data.dtype
    if 0 in shape:
        return group.create_dataset(name, shape=shape, dtype=dtype, data=data)
    return group.create_dataset(name, shape=shape, dtype=dtype, data=data, chunks=shape,
                                maxshape=(None, *shape[1:]), fletcher32=True)


#: rows per chunk of the datasets that grow by one row a frame (times, VTK's step offsets,
#: metrics): each frame rewrites its row's chunk whole, so a small chunk (512 bytes of float64)
#: keeps that write small; files written with other chunks are written in theirs
FRAME_ROW_CHUNK = 64


class Appendable:
    """A dataset of :func:`appendable` as a writer holds it open: its extent, chunking and type
    read once, and the chunk it last wrote part of kept, so that every write is of whole
    chunks (``H5Dwrite_chunk``, checksummed by :mod:`.checksum`) where the dataset's only
    filter is Fletcher-32, and goes through HDF5's filter pipeline where not (files of
    earlier versions)."""

    def __init__(self, dataset: h5py.Dataset):
        self.dataset = dataset
        self.id = dataset.id
        self.name = dataset.name
        self.dtype = dataset.dtype
        self.rows = dataset.shape[0]
        self.row_shape = tuple(dataset.shape[1:])
        self.chunk_rows = dataset.chunks[0] if dataset.chunks is not None else 0
        self.whole_chunks = (dataset.chunks is not None and dataset.fletcher32
                             and dataset.compression is None and not dataset.shuffle
                             and dataset.scaleoffset is None
                             and tuple(dataset.chunks[1:]) == self.row_shape
                             and self.dtype.byteorder in "=<|")
        self._stored: np.ndarray | None = None  # a chunk's stored bytes, 4 for the checksum
        self._chunk: np.ndarray | None = None  # its rows, a view of those bytes
        self._chunk_start = -1  # its first row
        self._chunk_stored = False  # whether the file holds that copy
        self._sums: tuple[int, int] | None = None  # its checksum's sums, where kept
        self._whole: np.ndarray | None = None  # see _whole_buffer
        self._row_origin = (0,) * len(self.row_shape)  # a chunk's offset past its first axis

    def _whole_buffer(self) -> np.ndarray:
        """A whole chunk's stored bytes, the buffer reused for every whole chunk written."""
        if self._whole is None:
            rows = (self.chunk_rows, *self.row_shape)
            self._whole = np.empty(int(np.prod(rows)) * self.dtype.itemsize + 4, dtype=np.uint8)
        return self._whole

    def grow(self, rows: int) -> None:
        """Extend the dataset to at least ``rows`` rows."""
        if rows > self.rows:
            self.id.set_extent((rows, *self.row_shape))
            self.rows = rows

    def put(self, start: int, rows: np.ndarray) -> None:
        """Write ``rows`` (in the dataset's type) at row ``start``, growing it to hold them."""
        end = start + len(rows)
        before = self.rows
        self.grow(end)
        if not self.whole_chunks:
            self.dataset[start:end] = rows
            return
        size = self.chunk_rows
        while start < end:
            first = start - start % size
            stop = min(end, first + size)
            part = rows[:stop - start]
            rows = rows[stop - start:]
            if start == first and stop - first == size:  # a whole chunk: written as it is
                if first == self._chunk_start:
                    self._chunk_start = -1
                self.id.write_direct_chunk((first, *self._row_origin),
                                           checksum.chunk_bytes(part, self._whole_buffer()))
            else:
                self._put_in_chunk(first, start, part, before)
            start = stop

    def _put_in_chunk(self, first: int, start: int, rows: np.ndarray, before: int) -> None:
        """Write rows that fill part of the chunk from row ``first``: the chunk is rewritten
        whole, the rows before them as stored, those after them the fill value, 0 (what the
        chunk holds when its rows are written in order; rows there of a frame a killed run
        left in flight are written again after these). The chunk's checksum follows its rows' changes
        (:func:`.checksum.word_sums`) while the chunk is small; a chunk the rows leave as
        it is stored (a row of zeros, of a constant) is not written again."""
        if self._chunk_start != first:
            if self._stored is None:
                shape = (self.chunk_rows, *self.row_shape)
                nbytes = int(np.prod(shape)) * self.dtype.itemsize
                self._stored = np.zeros(nbytes + 4, dtype=np.uint8)
                self._chunk = self._stored[:nbytes].view(self.dtype).reshape(shape)
            self._chunk[...] = 0
            kept = min(before, start) - first  # rows after these: a frame in flight, or none
            if kept > 0:
                self._chunk[:kept] = read_rows(self.dataset, first, first + kept)
            self._chunk_start = first
            self._chunk_stored = False  # the file's chunk may hold more (a frame in flight)
            words = (len(self._stored) - 4) // 2
            self._sums = checksum.word_sums(self._stored[:-4], 0, words) \
                if words <= RUNNING_SUM_WORDS and len(self._stored) % 2 == 0 else None
        place = self._chunk[start - first:start - first + len(rows)]
        if self._chunk_stored and rows.nbytes <= 256 and place.tobytes() == rows.tobytes():
            return
        if self._sums is not None:
            words = (len(self._stored) - 4) // 2
            at = (start - first) * (place.nbytes // max(1, len(rows))) // 2
            old = checksum.word_sums(place, at, words)
            place[...] = rows
            new = checksum.word_sums(place, at, words)
            self._sums = (self._sums[0] + new[0] - old[0], self._sums[1] + new[1] - old[1])
            value = checksum.from_sums(*self._sums)
        else:
            place[...] = rows
            value = checksum.fletcher32(self._stored[:-4])
        struct.pack_into("<I", self._stored, len(self._stored) - 4, value)
        self.id.write_direct_chunk((first, *self._row_origin), self._stored)
        self._chunk_stored = True


#: chunks of up to this many 16-bit words keep a running checksum (:meth:`Appendable.put`)
RUNNING_SUM_WORDS = 1 << 16


def put_rows(dataset: Appendable | h5py.Dataset, start: int, rows) -> None:
    """Write one row (or several) of an :func:`appendable` dataset at row ``start``, growing it
    to hold them (rows already there, of a frame a killed run left in flight, are replaced).

    Every chunk is written whole with its Fletcher-32 checksum computed here: the same stored
    bytes as HDF5's filter writes, at a fraction of its cost (see :class:`Appendable`)."""
    if isinstance(dataset, h5py.Dataset):
        dataset = Appendable(dataset)
    rows = np.asarray(rows, dtype=dataset.dtype)
    if rows.ndim == len(dataset.row_shape):
        rows = rows[None]
    dataset.put(start, rows)


def resume_names(frame: int) -> tuple[str, str]:
    """Names in ``/pbf/resume`` of frame ``frame``'s positions and velocities.

    Two slots alternate, so a kill mid-write never spoils the last good state.
    """
    slot = frame % 2
    return f"positions_{slot}", f"velocities_{slot}"


STATE_PARTS = ("positions", "velocities")
#: what a solver carries from step to step besides x and v, saved where the scene has it:
#: the summed lambda of a warm-started solve (pbfcli.solver), one value per particle
SOLVER_PARTS = ("lambda_sum",)


def solver_names(frame: int) -> dict[str, str]:
    """Names in ``/pbf/resume`` of frame ``frame``'s solver state (the slots of
    :func:`resume_names`)."""
    return {part: f"{part}_{frame % 2}" for part in SOLVER_PARTS}


def solver_parts(params) -> tuple[str, ...]:
    """The solver state a run of ``params`` carries between steps."""
    return ("lambda_sum",) if params.solver is not None and params.solver.warm_start else ()


def saved_state_parts(fields: tuple, origin: np.ndarray,
                      solver: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The parts of the solver state a resume slot must hold: those the frame's rows do not.

    Velocities are the frame's ``velocity`` field when it is written (same values, same
    precision). Positions are the frame's points when the solver's origin is zero: the writer
    adds the origin in float64 and rounds once, and adding zero is exact, so the points are the
    solver positions bit for bit. A float32 dam break written with its velocity thus saves
    nothing twice.
    """
    parts = []
    if np.any(np.asarray(origin, dtype=np.float64) != 0.0):
        parts.append("positions")
    if "velocity" not in fields:
        parts.append("velocities")
    return tuple(parts) + tuple(solver)  # no frame holds those


def state_parts_saved(file: h5py.File) -> tuple[str, ...]:
    """The parts of the state this file's resume slots hold (files written before the slots
    held only what the frame lacks hold both)."""
    saved = file[RESUME].attrs.get("saved")
    if saved is None:
        return STATE_PARTS
    return tuple(part for part in attr_value(saved).split(",") if part)


# --------------------------------------------------------------------------- varying counts
# A run with emitters or sinks has a particle count of its own in every frame. VTKHDF holds that
# as one part per step: ``NumberOfPoints`` and each topology's ``NumberOfCells`` and
# ``NumberOfConnectivityIds`` grow by one row per frame (``Steps/PartOffsets`` = frame), and
# ``Steps/PointOffsets`` says where the frame's points start. The ``Vertices`` topology is
# stored once for the capacity (one vertex per particle, ``Offsets`` 0..capacity) and every
# step reads its first N vertices (``CellOffsets`` and ``ConnectivityIdOffsets`` all 0): seen
# with VTK 9.7.2's vtkHDFReader, which returns each step's own count, empty steps included
# (a per-step topology after an empty step is misread there). Each frame's points start on
# a chunk of their own (``PointOffsets`` rounded up to the chunk), so that writing a frame
# never rewrites a chunk of the frame before it.

def inflow_name(frame: int) -> str:
    """Name in ``/pbf/resume`` of frame ``frame``'s count and emitter state (varying files)."""
    return f"inflow_{frame % 2}"


def point_chunk(capacity: int) -> int:
    """Rows of a point chunk of a file whose count varies (up to 65,536)."""
    return max(1, min(int(capacity), 1 << 16))


def aligned(row: int, chunk: int) -> int:
    """The first chunk boundary at or after ``row``."""
    return -(-int(row) // chunk) * chunk


def capacity_of(file: h5py.File) -> int | None:
    """The capacity of a file whose particle count varies; None for a fixed count."""
    value = file[PBF].attrs.get("capacity")
    return None if value is None else int(value)


def varying_layout(root: h5py.Group, capacity: int, dtype) -> None:
    """The point count and topology datasets of a file whose count varies."""
    appendable(root, "NumberOfPoints", (), np.int64, FRAME_ROW_CHUNK)
    appendable(root, "Points", (3,), dtype, point_chunk(capacity))
    for topo in TOPOLOGIES:
        g = root.create_group(topo)
        cells = capacity if topo == "Vertices" else 0
        appendable(g, "NumberOfCells", (), np.int64, FRAME_ROW_CHUNK)
        appendable(g, "NumberOfConnectivityIds", (), np.int64, FRAME_ROW_CHUNK)
        checksummed(g, "Offsets", np.arange(cells + 1, dtype=np.int64))
        checksummed(g, "Connectivity", np.arange(cells, dtype=np.int64))


def frame_points(file: h5py.File, frame: int, n_particles: int) -> tuple[int, int]:
    """(first row, count) of frame ``frame``'s points in ``Points`` and the point fields."""
    capacity = capacity_of(file)
    if capacity is None:
        return frame * n_particles, n_particles
    start = int(read_rows(file[f"{STEPS}/PointOffsets"], frame, frame + 1)[0])
    count = int(read_rows(file[f"{VTKHDF}/NumberOfPoints"], frame, frame + 1)[0])
    if not (0 <= count <= capacity and start >= 0):
        raise ValueError(f"frame {frame} says {count} points from row {start} (capacity "
                         f"{capacity})")
    return start, count


def next_point_row(file: h5py.File, frames: int) -> int:
    """Where the points of frame ``frames`` start in a file whose count varies (after the
    first ``frames`` frames, on a chunk boundary)."""
    if frames == 0:
        return 0
    start, count = frame_points(file, frames - 1, 0)
    return aligned(start + count, point_chunk(capacity_of(file)))


def create_layout(file: h5py.File, *, scene, params, n_particles: int, fields: tuple,
                  dtype: np.dtype, origin: np.ndarray, backend: str, device: str,
                  frames_expected: int | None, capacity: int | None = None) -> None:
    """Create every group, dataset and attribute of a new trajectory (no frame yet) and flush.

    ``capacity``: a run whose particle count varies (emitters, sinks) holds at most this
    many; its frames then carry their own counts (see :func:`varying_layout`)."""
    _create_vtkhdf(file, n_particles, fields, dtype, capacity)
    pbf = file.create_group(PBF)
    _write_run_attributes(pbf, scene=scene, params=params, n_particles=n_particles,
                          origin=origin, backend=backend, device=device,
                          frames_expected=frames_expected, capacity=capacity)
    pbf.create_dataset(FRAMES_COMPLETE, data=np.int64(0))
    metrics = pbf.create_group("metrics")
    for name in FRAME_METRICS:
        appendable(metrics, name, (), np.int64 if name in COUNT_METRICS else np.float64,
                   FRAME_ROW_CHUNK)
    _create_resume(pbf, params, fields, origin, dtype,
                   rows=n_particles if capacity is None else capacity,  # varying: the capacity
                   varying=capacity is not None)
    file.flush()


def _create_vtkhdf(file: h5py.File, n: int, fields: tuple, dtype: np.dtype,
                   capacity: int | None) -> None:
    """The VTKHDF PolyData group: points, vertex cells (or the varying count's datasets), the
    point data of ``fields`` and the Steps group's per-frame offsets, every one empty."""
    root = file.create_group(VTKHDF)
    root.attrs["Version"] = np.array([2, 2], dtype=np.int64)
    root.attrs["Type"] = ascii_text("PolyData")
    if capacity is None:
        checksummed(root, "NumberOfPoints", np.array([n], dtype=np.int64))
        appendable(root, "Points", (3,), dtype, n)
        for topo in TOPOLOGIES:
            g = root.create_group(topo)
            cells = n if topo == "Vertices" else 0
            checksummed(g, "NumberOfCells", np.array([cells], dtype=np.int64))
            checksummed(g, "NumberOfConnectivityIds", np.array([cells], dtype=np.int64))
            checksummed(g, "Offsets", np.arange(cells + 1, dtype=np.int64))
            checksummed(g, "Connectivity", np.arange(cells, dtype=np.int64))
    else:
        varying_layout(root, capacity, dtype)
    point_rows_chunk = n if capacity is None else point_chunk(capacity)
    pdata = root.create_group("PointData")
    for name in fields:
        appendable(pdata, name, (3,) if name == "velocity" else (), dtype, point_rows_chunk)
    steps = root.create_group("Steps")
    steps.attrs["NSteps"] = np.int64(0)
    for name in ("Values",):
        appendable(steps, name, (), np.float64, FRAME_ROW_CHUNK)
    for name in ("PartOffsets", "NumberOfParts", "PointOffsets"):
        appendable(steps, name, (), np.int64, FRAME_ROW_CHUNK)
    for name in ("CellOffsets", "ConnectivityIdOffsets"):
        appendable(steps, name, (4,), np.int64, FRAME_ROW_CHUNK)
    offsets = steps.create_group("PointDataOffsets")
    for name in fields:
        appendable(offsets, name, (), np.int64, FRAME_ROW_CHUNK)


def _write_run_attributes(pbf: h5py.Group, *, scene, params, n_particles: int,
                          origin: np.ndarray, backend: str, device: str,
                          frames_expected: int | None, capacity: int | None) -> None:
    """The pbf group's attributes: format and software, backend, the scene as given and as
    resolved, the derived parameters, and the run's status (running, no frame yet)."""
    pbf.attrs["format_version"] = FORMAT_VERSION
    pbf.attrs["software_version"] = __version__
    pbf.attrs["backend"] = backend
    pbf.attrs["device"] = device
    pbf.attrs["precision"] = params.precision
    pbf.attrs["n_particles"] = n_particles
    if capacity is not None:
        pbf.attrs["capacity"] = np.int64(capacity)
    pbf.attrs["origin"] = origin
    pbf.attrs["scene_given"] = scene.given_text
    pbf.attrs["scene_given_format"] = scene.given_format
    pbf.attrs["scene_source"] = scene.source
    pbf.attrs["scene_overrides"] = json.dumps(list(scene.overrides))
    pbf.attrs["scene_resolved"] = scene.resolved_json()
    pbf.attrs["params"] = json.dumps(_params_dict(params), sort_keys=True)
    pbf.attrs["frames_expected"] = np.int64(-1 if frames_expected is None else frames_expected)
    mark_running(pbf, resumed=0)
    pbf.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _create_resume(pbf: h5py.Group, params, fields: tuple, origin: np.ndarray,
                   dtype: np.dtype, rows: int, varying: bool) -> None:
    """The resume group: two slots of the saved state (``rows`` rows each), the solver's parts
    and, for a ``varying`` count, the emitters' state; slot 0, step 0."""
    resume = pbf.create_group("resume")
    saved = saved_state_parts(fields, origin, solver_parts(params))
    resume.attrs["saved"] = ascii_text(",".join(saved))
    for frame in (0, 1):
        for part, name in zip(STATE_PARTS, resume_names(frame)):
            if part in saved:
                checksummed(resume, name, shape=(rows, 3), dtype=dtype)
        for part, name in solver_names(frame).items():
            if part in saved:  # its step says which frame's it is: no frame row to check it by
                checksummed(resume, name, shape=(rows,), dtype=dtype).attrs["step"] = \
                    np.int64(-1)
        if varying:  # the frame's count, then the emitters' state (pbfcli.inflow)
            checksummed(resume, inflow_name(frame), shape=(1 + len(params.emitters), 3),
                        dtype=np.float64)
    resume.attrs["slot"] = np.int64(0)
    resume.attrs["step"] = np.int64(0)


class WriteFailed(OSError):
    """A write to the trajectory's object ``obj`` (a dataset, or a group's attributes) failed;
    ``cause`` is what HDF5 or the system raised."""

    def __init__(self, obj: str, cause: BaseException):
        text = str(cause).splitlines()[0] if str(cause) else type(cause).__name__
        super().__init__(f"{obj}: {text}")
        self.obj, self.cause = obj, cause


#: what a failed write raises: h5py's errors of HDF5 (KeyError for an object that does not
#: open), and the system's
WRITE_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)


@contextlib.contextmanager
def writing(obj: str):
    """Within: a failed write is a :class:`WriteFailed` naming ``obj``."""
    try:
        yield
    except WriteFailed:
        raise
    except WRITE_ERRORS as exc:
        raise WriteFailed(obj, exc) from exc


def _modify(file: h5py.File, group: str, values) -> None:
    """Rewrite attributes of ``group`` in place: ``values`` of (name, value)."""
    with writing(f"/{group} (its attributes)"):
        attrs = file[group].attrs
        for name, value in values:
            attrs.modify(name, value)


def mark_running(pbf: h5py.Group, resumed: int) -> None:
    """Record that this process writes the file now: fixed-size values, created with the layout
    and rewritten in place (which SWMR allows) when a run resumes it."""
    _modify(pbf.file, PBF, (("status", fixed_text("running", STATUS_LEN)),
                            ("message", fixed_text("", MESSAGE_LEN)),
                            ("writer_pid", np.int64(os.getpid())),
                            ("writer_host", fixed_text(socket.gethostname(), HOST_LEN)),
                            ("resumed", np.int64(resumed))))


def mark_status(file: h5py.File, status: str, message: str) -> None:
    """Rewrite the run's status (running, complete, interrupted) and message in place."""
    _modify(file, PBF, (("status", fixed_text(status, STATUS_LEN)),
                        ("message", fixed_text(message, MESSAGE_LEN))))


class FrameDatasets:
    """What a writer writes every frame, opened once: the datasets a frame appends rows to (as
    :class:`Appendable`), the resume slots and the complete-frame marker."""

    def __init__(self, file: h5py.File, fields: tuple):
        self.file = file
        self.varying = capacity_of(file) is not None
        self.fields = fields  # the point fields written, of POINT_FIELDS
        present = file[METRICS]
        #: the metrics this file stores (a file written before an optional metric existed,
        #: resumed, is left without it)
        self.metrics = tuple(name for name in FRAME_METRICS
                             if name not in OPTIONAL_FRAME_METRICS or name in present)
        self.pbf, self.resume, self.steps = file[PBF], file[RESUME], file[STEPS]
        self.marker = self.pbf[FRAMES_COMPLETE]
        self._open: dict[str, Appendable] = {}
        self._points: tuple[int, int, int] | None = None  # (frame, first row, count) written
        self._count_attributes: tuple | None = None

    def __getitem__(self, name: str) -> Appendable:
        table = self._open.get(name)
        if table is None:
            table = self._open[name] = Appendable(self.file[name])
        return table

    def open_every(self) -> None:
        """Open now every dataset a frame writes (the growing ones and the resume slots) and the
        attributes its count rewrites: the writer's set-up, so that its first frame costs what
        the later ones do."""
        for dataset, _ in growing_datasets(self.file, 0):  # the rows per frame unused here
            self[dataset.name.lstrip("/")]
        for name, obj in self.resume.items():
            if isinstance(obj, h5py.Dataset) and obj.chunks is not None:
                self[f"{RESUME}/{name}"]
        self.count_attributes()

    def count_attributes(self) -> tuple:
        """The attributes :func:`count_frame` rewrites (the resume slot and its step, VTK's
        ``NSteps``), opened once."""
        if self._count_attributes is None:
            self._count_attributes = (h5a.open(self.resume.id, b"slot"),
                                      h5a.open(self.resume.id, b"step"),
                                      h5a.open(self.steps.id, b"NSteps"))
        return self._count_attributes

    def next_point_row(self, frame: int) -> int:
        """Where the points of ``frame`` start (a file whose count varies)."""
        if self._points is not None and self._points[0] == frame - 1:
            _, start, count = self._points
            return aligned(start + count, point_chunk(capacity_of(self.file)))
        return next_point_row(self.file, frame)


def append_frame(datasets: FrameDatasets, frame: int, n_particles: int, world: np.ndarray,
                 values: dict, metrics: FrameMetrics) -> None:
    """Append frame ``frame``'s rows: points in world coordinates, the file's point fields
    taken from ``values``, VTK's step rows and the metrics. It counts only once
    :func:`count_frame` marks it, after a flush."""
    k, n = frame, n_particles
    start, part = k * n, 0
    rows = []
    if datasets.varying:  # this frame's count, its points from the next chunk
        n, start, part = len(world), datasets.next_point_row(k), k
        rows += [(f"{VTKHDF}/NumberOfPoints", k, n)]
        for topo in TOPOLOGIES:
            cells = n if topo == "Vertices" else 0
            rows += [(f"{VTKHDF}/{topo}/NumberOfCells", k, cells),
                     (f"{VTKHDF}/{topo}/NumberOfConnectivityIds", k, cells)]
    rows += [(POINTS, start, world)]
    rows += [(f"{POINT_DATA}/{name}", start, values[name]) for name in datasets.fields]
    rows += [(TIMES, k, metrics.time), (f"{STEPS}/PartOffsets", k, part),
             (f"{STEPS}/NumberOfParts", k, 1), (f"{STEPS}/PointOffsets", k, start),
             (f"{STEPS}/CellOffsets", k, _NO_OFFSETS),
             (f"{STEPS}/ConnectivityIdOffsets", k, _NO_OFFSETS)]
    rows += [(f"{STEPS}/PointDataOffsets/{name}", k, start) for name in datasets.fields]
    rows += [(f"{METRICS}/{name}", k, getattr(metrics, name)) for name in datasets.metrics]
    name = ""
    try:  # as writing() does for each dataset, at one try's cost for the frame
        for name, first, data in rows:
            put_rows(datasets[name], first, data)
    except WriteFailed:
        raise
    except WRITE_ERRORS as exc:
        raise WriteFailed(f"/{name}", exc) from exc
    if datasets.varying:
        datasets._points = (k, start, n)


_NO_OFFSETS = np.zeros(4, dtype=np.int64)


def write_resume_state(datasets: FrameDatasets, frame: int, positions: np.ndarray,
                       velocities: np.ndarray, saved: tuple[str, ...] = STATE_PARTS,
                       solver_state: dict | None = None, step: int = -1,
                       inflow: np.ndarray | None = None) -> None:
    """Store the ``saved`` parts of frame ``frame``'s exact solver state (solver coordinates)
    in its resume slot (the other parts are the frame's rows); ``solver_state``: the
    backend's :meth:`~pbfcli.backends.base.Backend.carried_state`, marked with ``step``;
    ``inflow``: the emitters' state (:meth:`pbfcli.inflow.Inflow.state`) of a file whose count
    varies, saved with the frame's count (its slots hold the capacity's rows, zeros after
    the count)."""
    count = len(positions)
    values = {"positions": positions, "velocities": velocities, **(solver_state or {})}
    names = dict(zip(STATE_PARTS, resume_names(frame)), **solver_names(frame))
    for part in saved:
        name = f"{RESUME}/{names[part]}"
        dataset, rows = datasets[name], np.asarray(values[part], dtype=datasets[name].dtype)
        if len(rows) != dataset.rows:
            rows = np.concatenate([rows, np.zeros((dataset.rows - len(rows),
                                                   *dataset.row_shape), dtype=dataset.dtype)])
        with writing(f"/{name}"):
            dataset.put(0, rows)
        if part in SOLVER_PARTS:
            _modify(datasets.file, name, (("step", np.int64(step)),))
    if datasets.varying:
        name = f"{RESUME}/{inflow_name(frame)}"
        table = np.zeros((datasets[name].rows, *datasets[name].row_shape), dtype=np.float64)
        table[0, 0] = count
        if inflow is not None and len(inflow):
            table[1:] = inflow
        with writing(f"/{name}"):
            datasets[name].put(0, table)


def read_solver_state(file: h5py.File, frame: int) -> dict[str, np.ndarray]:
    """Frame ``frame``'s saved solver state (empty for a run that carries none)."""
    saved = state_parts_saved(file)
    return {part: read_rows(file[RESUME][name])
            for part, name in solver_names(frame).items() if part in saved}


def read_state(file: h5py.File, frame: int, n_particles: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (solver coordinates) of frame ``frame``'s state: from its
    resume slot, or from the frame's rows for a part the slot does not hold (a file whose
    count varies: the frame's count of either)."""
    k = frame
    start, count = frame_points(file, k, n_particles)
    saved = state_parts_saved(file)
    resume = file[RESUME]
    x_name, v_name = resume_names(k)
    x = read_rows(resume[x_name]) if "positions" in saved else \
        read_rows(file[POINTS], start, start + count)
    v = read_rows(resume[v_name]) if "velocities" in saved else \
        read_rows(file[POINT_DATA]["velocity"], start, start + count)
    if capacity_of(file) is not None:
        x, v = x[:count], v[:count]
    return x, v


def count_frame(datasets: FrameDatasets, frame: int, step: int) -> None:
    """Mark frame ``frame`` (and every one before it) complete, in place."""
    slot, step_attr, steps_attr = datasets.count_attributes()
    with writing(f"{datasets.resume.name} (its attributes)"):
        slot.write(np.asarray(frame % 2, dtype=np.int64))
        step_attr.write(np.asarray(step, dtype=np.int64))
    frames = np.asarray(frame + 1, dtype=np.int64)  # counts from here on, and VTK's readers see it
    with writing(f"/{PBF}/{FRAMES_COMPLETE}"):
        datasets.marker.id.write(h5s.ALL, h5s.ALL, frames)
    with writing(f"{datasets.steps.name} (its attributes)"):
        steps_attr.write(frames)


def set_frame_count(file: h5py.File, frames: int) -> None:
    """Set the complete-frame marker and VTK's step count in place (a resume that writes frame
    ``frames`` again: it and those after it stop counting)."""
    with writing(f"/{PBF}/{FRAMES_COMPLETE}"):
        file[PBF][FRAMES_COMPLETE][()] = np.int64(frames)
    _modify(file, STEPS, (("NSteps", np.int64(frames)),))


def frames_counted(file: h5py.File) -> int:
    """The complete frames the file counts: the marker and VTK's step count, the smaller (a
    writer killed while it counted a frame may have left only one of the two on disk). Both
    are read afresh from a file a writer may be writing."""
    if file.swmr_mode:
        hdf5.refresh(file[STEPS])
    steps = int(file[STEPS].attrs["NSteps"])
    marker = file[PBF].get(FRAMES_COMPLETE)
    if marker is None:  # files of the first layout
        return steps
    if file.swmr_mode:
        marker.refresh()
    return min(int(marker[()]), steps)


def growing_datasets(file: h5py.File,
                     n_particles: int) -> list[tuple[h5py.Dataset, int | None]]:
    """(dataset, rows per frame) of every dataset of a trajectory that grows by frame; rows
    per frame None: the frame's points (:func:`frame_points`, in a file whose count varies)."""
    root, pbf = file[VTKHDF], file[PBF]
    per_point = n_particles if capacity_of(file) is None else None
    out = [(root["Points"], per_point)]
    out += [(root["PointData"][name], per_point) for name in root["PointData"]]
    if per_point is None:
        out += [(root["NumberOfPoints"], 1)]
        out += [(root[topo][name], 1) for topo in TOPOLOGIES
                for name in ("NumberOfCells", "NumberOfConnectivityIds")]
    steps = root["Steps"]
    out += [(steps[name], 1) for name in steps if isinstance(steps[name], h5py.Dataset)]
    out += [(steps["PointDataOffsets"][name], 1) for name in steps["PointDataOffsets"]]
    out += [(pbf["metrics"][name], 1) for name in pbf["metrics"]]
    return out


def counted_datasets(file: h5py.File, fields: tuple,
                     n_particles: int) -> list[tuple[h5py.Dataset, int]]:
    """(dataset, rows per frame) of the datasets a reader counts stored frames by: times,
    points, the point fields and the metrics."""
    if capacity_of(file) is not None:  # the points are counted by the frames' own counts
        out = [(file[TIMES], 1), (file[f"{VTKHDF}/NumberOfPoints"], 1),
               (file[f"{STEPS}/PointOffsets"], 1)]
    else:
        out = [(file[TIMES], 1), (file[POINTS], n_particles)]
        out += [(file[POINT_DATA][name], n_particles) for name in fields]
    out += [(file[METRICS][m], 1) for m in FRAME_METRICS
            if m not in OPTIONAL_FRAME_METRICS or m in file[METRICS]]
    return out


def points_stored(file: h5py.File, fields: tuple, frames: int) -> int:
    """Of the first ``frames`` frames of a file whose count varies, how many have all their
    points and point fields stored (a frame in flight may have its counts, not its rows)."""
    datasets = [file[POINTS], *(file[POINT_DATA][name] for name in fields)]
    while frames > 0:
        start, count = frame_points(file, frames - 1, 0)
        if all(ds.shape[0] >= start + count for ds in datasets):
            return frames
        frames -= 1
    return 0


#: what reading a damaged dataset raises (h5py and HDF5's errors of a failed read)
READ_ERRORS = (OSError, RuntimeError, ValueError, KeyError, TypeError, IndexError)


def read_problem(name: str, exc: BaseException) -> str:
    """A failed read of ``name`` in words (a failed checksum is HDF5's filter failure)."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if isinstance(exc, Truncated):
        return text
    if "filter returned failure" in text:
        return f"{name} fails its checksum"
    return f"{name} does not read ({text})"


def file_size(file: h5py.File) -> int | None:
    """The bytes the open file holds on disk (None where the driver does not say)."""
    try:
        return os.fstat(file.id.get_vfd_handle()).st_size
    except (OSError, ValueError, TypeError, RuntimeError):
        return None


class Truncated(OSError):
    """Rows of a dataset stored (in part) past the end of the file."""


def read_rows(dataset: h5py.Dataset, start: int | None = None, stop: int | None = None):
    """Rows ``start:stop`` of a dataset (all of it by default), read as a live file allows
    (:func:`.hdf5.read`), refused (:class:`Truncated`) where a chunk of them is missing or
    lies, whole or in part, past the end of the file: the missing bytes of a truncated file
    read back as zeros, and zeros, their checksum zero too, pass Fletcher-32."""
    start = 0 if start is None else start
    stop = dataset.shape[0] if stop is None else min(stop, dataset.shape[0])
    size = file_size(dataset.file)
    if size is not None and dataset.chunks is not None and stop > start:
        step, tail = dataset.chunks[0], (0,) * (len(dataset.shape) - 1)
        for row in range(start - start % step, stop, step):
            info = dataset.id.get_chunk_info_by_coord((row, *tail))
            if info.byte_offset is None or info.byte_offset + info.size > size:
                raise Truncated(f"{dataset.name}: rows from {row} lie past the end of the file "
                                "(truncated)")
    return hdf5.read(dataset, np.s_[start:stop])


def fixed_problem(file: h5py.File, n_particles: int) -> str | None:
    """What is wrong with the datasets written once with the layout (VTK's point count and
    topology), read whole so that their checksums are verified; None if nothing."""
    root, n = file[VTKHDF], n_particles
    capacity = capacity_of(file)
    want = {"NumberOfPoints": [n]} if capacity is None else {}
    for topo in TOPOLOGIES:
        cells = (n if capacity is None else capacity) if topo == "Vertices" else 0
        if capacity is None:  # a file whose count varies has these per frame
            want.update({f"{topo}/NumberOfCells": [cells],
                         f"{topo}/NumberOfConnectivityIds": [cells]})
        want.update({f"{topo}/Offsets": np.arange(cells + 1), f"{topo}/Connectivity":
                     np.arange(cells)})
    for name, values in want.items():
        try:
            stored = read_rows(root[name])
        except READ_ERRORS as exc:
            return read_problem(f"/{VTKHDF}/{name}", exc)
        if not np.array_equal(stored, values):
            return f"/{VTKHDF}/{name} does not hold what the layout writes"
    return None


def frame_problem(file: h5py.File, frame: int, n_particles: int,
                  before: tuple[float, int] | None,
                  datasets: list | None = None) -> tuple[str | None, tuple[float, int]]:
    """(what is wrong with frame ``frame``'s rows, None if nothing; its (time, step)).

    Every row of the frame is read, which verifies its chunks' checksums; then what the writer
    never writes is damage too: points or point fields not finite, a time not finite or not
    after the frame ``before``'s, a step not after it, VTK step rows other than the layout's.
    A failed read (a checksum that does not match) is damage, said with the dataset's name.
    ``datasets``: what
    :func:`growing_datasets` gives, when the caller has it already.
    """
    k, n = frame, n_particles
    varying = capacity_of(file) is not None
    if varying:
        try:
            start, n = frame_points(file, k, n)
            expected_start = next_point_row(file, k)
        except READ_ERRORS as exc:
            return f"{read_problem(f'the point count of frame {k}', exc)}", (math.nan, -1)
        if start != expected_start:
            return f"/{STEPS}/PointOffsets of frame {k} is not the layout's", (math.nan, -1)
    else:
        start = k * n
    rows = {}
    for dataset, per_frame in datasets or growing_datasets(file, n):
        first, count = (start, n) if per_frame is None else (k * per_frame, per_frame)
        try:
            got = read_rows(dataset, first, first + count)
        except READ_ERRORS as exc:
            return f"{read_problem(dataset.name, exc)} in frame {k}", (math.nan, -1)
        if len(got) < count:
            return f"{dataset.name} holds no rows of frame {k}", (math.nan, -1)
        rows[dataset.name] = got
    root, steps, metrics = f"/{VTKHDF}", f"/{STEPS}", f"/{METRICS}"
    time, step = float(rows[f"{metrics}/time"][0]), int(rows[f"{metrics}/step"][0])
    point_data = [name for name in rows if name.startswith(f"{root}/PointData/")]
    for name in [f"{root}/Points", *point_data]:
        if not np.isfinite(rows[name]).all():
            return f"{name} holds values that are not finite in frame {k}", (time, step)
    # a block of the file zeroed, checksum and all, passes Fletcher-32: zeros where the writer
    # never writes them (every point at the origin, no density, no motion with kinetic energy)
    velocity = rows.get(f"{root}/PointData/velocity")
    density = rows.get(f"{root}/PointData/density")
    if (n > 1 and not rows[f"{root}/Points"].any()) or \
            (density is not None and not density.all()) or \
            (velocity is not None and not velocity.any()
             and rows[f"{metrics}/kinetic_energy"][0] > 0):
        return f"frame {k} holds zeros where its data should be (a zeroed block of the " \
               "file)", (time, step)
    expected = {f"{steps}/PartOffsets": k if varying else 0, f"{steps}/NumberOfParts": 1,
                f"{steps}/PointOffsets": start, f"{steps}/CellOffsets": 0,
                f"{steps}/ConnectivityIdOffsets": 0}
    expected.update({name: start for name in rows
                     if name.startswith(f"{steps}/PointDataOffsets/")})
    if varying:
        for topo in TOPOLOGIES:
            for name in ("NumberOfCells", "NumberOfConnectivityIds"):
                expected[f"{root}/{topo}/{name}"] = n if topo == "Vertices" else 0
    for name, value in expected.items():
        if name in rows and not np.all(rows[name] == value):
            return f"{name} of frame {k} is not the layout's", (time, step)
    if not math.isfinite(time) or time != float(rows[f"{steps}/Values"][0]):
        return f"the time of frame {k} is {time!r}, its step time " \
               f"{float(rows[f'{steps}/Values'][0])!r}", (time, step)
    if (before is not None and not (time > before[0] and step > before[1])) or step < 0:
        return f"frame {k} (t = {time!r}, step {step}) does not come after the frame " \
               "before it", (time, step)
    return None, (time, step)


def state_problem(file: h5py.File, frame: int, n_particles: int,
                  origin: np.ndarray) -> str | None:
    """What is wrong with the saved solver state of frame ``frame`` (its resume slot), None if
    nothing: it must read (checksums) and be the frame's written data, positions converted to
    world coordinates as the writer converts them and velocities as written."""
    k, n = frame, n_particles
    resume = file[RESUME]
    try:
        x, v = read_state(file, k, n)
        solver = read_solver_state(file, k)  # checksums only: no frame holds it
    except READ_ERRORS as exc:
        return f"{read_problem(f'the saved state of frame {k}', exc)}"
    if any(values.shape != (n,) for values in solver.values()):
        return f"the saved solver state of frame {k} does not hold {n} values"
    written = int(read_rows(file[METRICS]["step"], k, k + 1)[0])
    for part, name in solver_names(k).items():
        if part in solver and int(resume[name].attrs["step"]) != written:
            return (f"the saved {part} of frame {k} is of step {int(resume[name].attrs['step'])}"
                    f", the frame's is {written}")
    start, count = k * n, n
    if capacity_of(file) is not None:
        try:
            saved_count = read_rows(resume[inflow_name(k)])
            start, count = frame_points(file, k, n)
        except READ_ERRORS as exc:
            return f"{read_problem(f'the saved emitter state of frame {k}', exc)}"
        if saved_count.ndim != 2 or saved_count.shape[1:] != (3,) \
                or not np.isfinite(saved_count).all() or saved_count[0, 0] != count:
            return f"the saved count of frame {k} is not its point count {count}"
        n = count
    if x.shape != (n, 3) or v.shape != (n, 3):
        return f"the saved state of frame {k} has shape {x.shape}, expected ({n}, 3)"
    points = file[POINTS]
    world = (x.astype(np.float64) + origin).astype(points.dtype)
    if not np.array_equal(world, read_rows(points, start, start + count)):
        return f"the saved positions of frame {k} are not its written points"
    velocity = file[POINT_DATA].get("velocity")
    if velocity is not None and not np.array_equal(v, read_rows(velocity, start,
                                                                start + count)):
        return f"the saved velocities of frame {k} are not its written velocity field"
    slot, step = int(resume.attrs["slot"]), int(resume.attrs["step"])
    written = int(read_rows(file[METRICS]["step"], k, k + 1)[0])
    if slot == k % 2 and step != written:
        return f"the saved step of frame {k} is {step}, its metrics say {written}"
    return None


def rows_beyond(file: h5py.File, frames: int, n_particles: int) -> str | None:
    """A growing dataset holding more rows than ``frames`` complete frames and one in flight
    (which a writer never leaves), None if none."""
    capacity = capacity_of(file)
    point_end = None if capacity is None else next_point_row(file, frames) + capacity
    for dataset, per_frame in growing_datasets(file, n_particles):
        limit = point_end if per_frame is None else (frames + 1) * per_frame
        if dataset.shape[0] > limit:
            return f"{dataset.name} holds {dataset.shape[0]} rows, more than its {frames} " \
                   "frames and one in flight"
    return None


def checksums(file: h5py.File) -> bool:
    """Whether the file's frame data carry checksums (files of earlier versions do not)."""
    return bool(file[POINTS].fletcher32)


def _params_dict(params) -> dict:
    from dataclasses import asdict
    return json.loads(json.dumps(asdict(params), default=str))
