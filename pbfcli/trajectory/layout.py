"""The trajectory file's layout: VTKHDF 2.2 PolyData with time steps, plus pbf's own group.

This module is the only code that knows the layout. ``/VTKHDF`` is what VTK's ``vtkHDFReader``
(and so ParaView and ``pyvista.read``) reads: every frame's points appended to one ``Points``
dataset, chunked by frame; one vertex per particle stored once and reused by every step
(``Steps/PartOffsets``, ``CellOffsets`` and ``ConnectivityIdOffsets`` all 0, ``PointOffsets`` =
frame x N). ``/pbf`` holds the scene as given and as resolved, the software version, backend,
device and precision, per-frame metrics, and the exact solver state of the last complete frame
(for ``--resume``).

Live reading (HDF5 SWMR): the writer creates every dataset and attribute first, then switches the
file to single-writer/multiple-reader mode; from then on it only grows datasets and rewrites
fixed-size values in place, so readers (``Trajectory``, h5py with ``swmr=True``, ``pbf info``,
``pbf render``) can open the file while a run writes it. A frame is complete once the scalar
dataset ``/pbf/frames_complete`` counts it: each frame's data is written (:func:`append_frame`)
and flushed first, then ``frames_complete`` and VTK's ``Steps`` attribute ``NSteps`` are set in
place (:func:`count_frame`) and flushed again. A reader counts ``min(frames_complete, rows
stored)``, so a frame in flight is never shown.
"""

from __future__ import annotations

import json
import os
import socket
import time

import h5py
import numpy as np

from .. import __version__
from ..metrics import FRAME_METRICS, FrameMetrics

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
    """A dataset that grows by rows along its first axis, chunked ``chunk_rows`` rows at a time."""
    return group.create_dataset(name, shape=(0, *shape_tail), maxshape=(None, *shape_tail),
                                dtype=dtype, chunks=(max(1, chunk_rows), *shape_tail))


def append_rows(dataset: h5py.Dataset, rows) -> None:
    """Append one row (or several) to an :func:`appendable` dataset."""
    rows = np.asarray(rows, dtype=dataset.dtype)
    if rows.ndim == len(dataset.shape) - 1:
        rows = rows[None]
    start = dataset.shape[0]
    dataset.resize(start + len(rows), axis=0)
    dataset[start:] = rows


def resume_names(frame: int) -> tuple[str, str]:
    """Names in ``/pbf/resume`` of frame ``frame``'s positions and velocities.

    Two slots alternate, so a kill mid-write never spoils the last good state.
    """
    slot = frame % 2
    return f"positions_{slot}", f"velocities_{slot}"


def create_layout(file: h5py.File, *, scene, params, n_particles: int, fields: tuple,
                  dtype: np.dtype, origin: np.ndarray, backend: str, device: str,
                  frames_expected: int | None) -> None:
    """Create every group, dataset and attribute of a new trajectory (no frame yet) and flush."""
    n, f = n_particles, file
    root = f.create_group(VTKHDF)
    root.attrs["Version"] = np.array([2, 2], dtype=np.int64)
    root.attrs["Type"] = ascii_text("PolyData")
    root.create_dataset("NumberOfPoints", data=np.array([n], dtype=np.int64))
    appendable(root, "Points", (3,), dtype, n)
    for topo in TOPOLOGIES:
        g = root.create_group(topo)
        cells = n if topo == "Vertices" else 0
        g.create_dataset("NumberOfCells", data=np.array([cells], dtype=np.int64))
        g.create_dataset("NumberOfConnectivityIds", data=np.array([cells], dtype=np.int64))
        g.create_dataset("Offsets", data=np.arange(cells + 1, dtype=np.int64))
        g.create_dataset("Connectivity", data=np.arange(cells, dtype=np.int64))
    pdata = root.create_group("PointData")
    for name in fields:
        appendable(pdata, name, (3,) if name == "velocity" else (), dtype, n)
    steps = root.create_group("Steps")
    steps.attrs["NSteps"] = np.int64(0)
    for name in ("Values",):
        appendable(steps, name, (), np.float64, 1024)
    for name in ("PartOffsets", "NumberOfParts", "PointOffsets"):
        appendable(steps, name, (), np.int64, 1024)
    for name in ("CellOffsets", "ConnectivityIdOffsets"):
        appendable(steps, name, (4,), np.int64, 1024)
    offsets = steps.create_group("PointDataOffsets")
    for name in fields:
        appendable(offsets, name, (), np.int64, 1024)

    pbf = f.create_group(PBF)
    pbf.attrs["format_version"] = FORMAT_VERSION
    pbf.attrs["software_version"] = __version__
    pbf.attrs["backend"] = backend
    pbf.attrs["device"] = device
    pbf.attrs["precision"] = params.precision
    pbf.attrs["n_particles"] = n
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
    pbf.create_dataset(FRAMES_COMPLETE, data=np.int64(0))
    metrics = pbf.create_group("metrics")
    for name in FRAME_METRICS:
        appendable(metrics, name, (), np.int64 if name in ("step", "outside_domain")
                   else np.float64, 1024)
    resume = pbf.create_group("resume")
    for frame in (0, 1):
        for name in resume_names(frame):
            resume.create_dataset(name, shape=(n, 3), dtype=dtype)
    resume.attrs["slot"] = np.int64(0)
    resume.attrs["step"] = np.int64(0)
    f.flush()


def mark_running(pbf: h5py.Group, resumed: int) -> None:
    """Record that this process writes the file now (fixed-size values, rewritable under SWMR)."""
    pbf.attrs["status"] = fixed_text("running", STATUS_LEN)
    pbf.attrs["message"] = fixed_text("", MESSAGE_LEN)
    pbf.attrs["writer_pid"] = np.int64(os.getpid())
    pbf.attrs["writer_host"] = fixed_text(socket.gethostname(), HOST_LEN)
    pbf.attrs["resumed"] = np.int64(resumed)


def mark_status(file: h5py.File, status: str, message: str) -> None:
    """Rewrite the run's status (running, complete, interrupted) and message in place."""
    pbf = file[PBF]
    pbf.attrs.modify("status", fixed_text(status, STATUS_LEN))
    pbf.attrs.modify("message", fixed_text(message, MESSAGE_LEN))


def append_frame(file: h5py.File, frame: int, n_particles: int, fields: tuple,
                 world: np.ndarray, values: dict, metrics: FrameMetrics) -> None:
    """Append frame ``frame``'s rows: points in world coordinates, the ``fields`` taken from
    ``values``, VTK's step rows and the metrics. It counts only once :func:`count_frame` marks
    it, after a flush."""
    root, k, n = file[VTKHDF], frame, n_particles
    append_rows(root["Points"], world)
    for name in fields:
        append_rows(root["PointData"][name], values[name])
    steps = root["Steps"]
    append_rows(steps["Values"], metrics.time)
    append_rows(steps["PartOffsets"], 0)
    append_rows(steps["NumberOfParts"], 1)
    append_rows(steps["PointOffsets"], k * n)
    append_rows(steps["CellOffsets"], np.zeros(4))
    append_rows(steps["ConnectivityIdOffsets"], np.zeros(4))
    for name in fields:
        append_rows(steps["PointDataOffsets"][name], k * n)
    for name, value in metrics.as_dict().items():
        append_rows(file[METRICS][name], value)


def write_resume_state(file: h5py.File, frame: int, positions: np.ndarray,
                       velocities: np.ndarray) -> None:
    """Store frame ``frame``'s exact solver state (solver coordinates) in its resume slot."""
    x_name, v_name = resume_names(frame)
    file[RESUME][x_name][...] = positions
    file[RESUME][v_name][...] = velocities


def count_frame(file: h5py.File, frame: int, step: int) -> None:
    """Mark frame ``frame`` (and every one before it) complete, in place."""
    pbf = file[PBF]
    pbf["resume"].attrs.modify("slot", np.int64(frame % 2))
    pbf["resume"].attrs.modify("step", np.int64(step))
    pbf[FRAMES_COMPLETE][()] = np.int64(frame + 1)  # the frame counts from here on
    file[STEPS].attrs.modify("NSteps", np.int64(frame + 1))  # and VTK's readers see it


def set_frame_count(file: h5py.File, frames: int) -> None:
    """Set the complete-frame marker and VTK's step count (a file cut back to ``frames``)."""
    file[PBF][FRAMES_COMPLETE][()] = np.int64(frames)
    file[STEPS].attrs["NSteps"] = np.int64(frames)


def growing_datasets(file: h5py.File, n_particles: int) -> list[tuple[h5py.Dataset, int]]:
    """(dataset, rows per frame) of every dataset of a trajectory that grows by frame."""
    root, pbf = file[VTKHDF], file[PBF]
    out = [(root["Points"], n_particles)]
    out += [(root["PointData"][name], n_particles) for name in root["PointData"]]
    steps = root["Steps"]
    out += [(steps[name], 1) for name in steps if isinstance(steps[name], h5py.Dataset)]
    out += [(steps["PointDataOffsets"][name], 1) for name in steps["PointDataOffsets"]]
    out += [(pbf["metrics"][name], 1) for name in pbf["metrics"]]
    return out


def counted_datasets(file: h5py.File, fields: tuple,
                     n_particles: int) -> list[tuple[h5py.Dataset, int]]:
    """(dataset, rows per frame) of the datasets a reader counts stored frames by: times,
    points, the point fields and the metrics."""
    out = [(file[TIMES], 1), (file[POINTS], n_particles)]
    out += [(file[POINT_DATA][name], n_particles) for name in fields]
    out += [(file[METRICS][m], 1) for m in FRAME_METRICS]
    return out


def _params_dict(params) -> dict:
    from dataclasses import asdict
    return json.loads(json.dumps(asdict(params), default=str))
