"""The trajectory file: VTKHDF 2.2 PolyData with time steps, plus pbf's own group.

This module is the only code that knows the layout. ``/VTKHDF`` is what VTK's ``vtkHDFReader``
(and so ParaView and ``pyvista.read``) reads: every frame's points appended to one ``Points``
dataset, chunked by frame; one vertex per particle stored once and reused by every step
(``Steps/PartOffsets``, ``CellOffsets`` and ``ConnectivityIdOffsets`` all 0, ``PointOffsets`` =
frame x N). ``/pbf`` holds the scene as given and as resolved, the software version, backend,
device and precision, per-frame metrics, and the exact solver state of the last complete frame
(for ``--resume``).

A frame is complete once ``/VTKHDF/Steps`` counts it (attribute ``NSteps``, written last and
flushed). A killed run leaves a file whose complete frames all read back.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .errors import InputError
from .metrics import FRAME_METRICS, FrameMetrics

FORMAT_VERSION = 1
POINT_FIELDS = ("velocity", "density")
_TOPOLOGIES = ("Vertices", "Lines", "Polygons", "Strips")


def _ascii(text: str) -> np.bytes_:
    """A fixed-length ASCII string attribute, the kind VTK's reader expects."""
    return np.bytes_(text.encode("ascii", "replace"))


def _appendable(group: h5py.Group, name: str, shape_tail: tuple, dtype, chunk_rows: int):
    return group.create_dataset(name, shape=(0, *shape_tail), maxshape=(None, *shape_tail),
                                dtype=dtype, chunks=(max(1, chunk_rows), *shape_tail))


def _append(dataset: h5py.Dataset, rows) -> None:
    rows = np.asarray(rows, dtype=dataset.dtype)
    if rows.ndim == len(dataset.shape) - 1:
        rows = rows[None]
    start = dataset.shape[0]
    dataset.resize(start + len(rows), axis=0)
    dataset[start:] = rows


class TrajectoryWriter:
    """Streams frames of one run into a new trajectory file, flushing after each frame."""

    def __init__(self, path: str | Path, *, scene, params, n_particles: int, backend: str,
                 device: str, overwrite: bool = False):
        self.path = Path(path)
        self.params = params
        self.n = int(n_particles)
        self.fields = tuple(f for f in scene.get("output.fields") if f in POINT_FIELDS)
        self.dtype = np.dtype(params.precision)
        self.origin = np.asarray(params.origin, dtype=np.float64)
        self.file = h5py.File(self.path, "w" if overwrite else "w-", libver="latest")
        try:
            self._create_layout(scene, backend, device)
        except BaseException:
            self.file.close()
            raise
        self.frames = 0

    # ------------------------------------------------------------------ layout
    def _create_layout(self, scene, backend: str, device: str) -> None:
        n, f = self.n, self.file
        root = f.create_group("VTKHDF")
        root.attrs["Version"] = np.array([2, 2], dtype=np.int64)
        root.attrs["Type"] = _ascii("PolyData")
        root.create_dataset("NumberOfPoints", data=np.array([n], dtype=np.int64))
        _appendable(root, "Points", (3,), self.dtype, n)
        for topo in _TOPOLOGIES:
            g = root.create_group(topo)
            cells = n if topo == "Vertices" else 0
            g.create_dataset("NumberOfCells", data=np.array([cells], dtype=np.int64))
            g.create_dataset("NumberOfConnectivityIds", data=np.array([cells], dtype=np.int64))
            g.create_dataset("Offsets", data=np.arange(cells + 1, dtype=np.int64))
            g.create_dataset("Connectivity", data=np.arange(cells, dtype=np.int64))
        pdata = root.create_group("PointData")
        for name in self.fields:
            _appendable(pdata, name, (3,) if name == "velocity" else (), self.dtype, n)
        steps = root.create_group("Steps")
        steps.attrs["NSteps"] = np.int64(0)
        for name in ("Values",):
            _appendable(steps, name, (), np.float64, 1024)
        for name in ("PartOffsets", "NumberOfParts", "PointOffsets"):
            _appendable(steps, name, (), np.int64, 1024)
        for name in ("CellOffsets", "ConnectivityIdOffsets"):
            _appendable(steps, name, (4,), np.int64, 1024)
        offsets = steps.create_group("PointDataOffsets")
        for name in self.fields:
            _appendable(offsets, name, (), np.int64, 1024)

        pbf = f.create_group("pbf")
        pbf.attrs["format_version"] = FORMAT_VERSION
        pbf.attrs["software_version"] = __version__
        pbf.attrs["backend"] = backend
        pbf.attrs["device"] = device
        pbf.attrs["precision"] = self.params.precision
        pbf.attrs["n_particles"] = n
        pbf.attrs["origin"] = self.origin
        pbf.attrs["scene_given"] = scene.given_text
        pbf.attrs["scene_given_format"] = scene.given_format
        pbf.attrs["scene_source"] = scene.source
        pbf.attrs["scene_overrides"] = json.dumps(list(scene.overrides))
        pbf.attrs["scene_resolved"] = scene.resolved_json()
        pbf.attrs["params"] = json.dumps(_params_dict(self.params), sort_keys=True)
        pbf.attrs["status"] = "running"
        pbf.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        metrics = pbf.create_group("metrics")
        for name in FRAME_METRICS:
            _appendable(metrics, name, (), np.int64 if name in ("step", "outside_domain")
                        else np.float64, 1024)
        resume = pbf.create_group("resume")
        for slot in (0, 1):  # alternate, so a kill mid-write never spoils the last good state
            resume.create_dataset(f"positions_{slot}", shape=(n, 3), dtype=self.dtype)
            resume.create_dataset(f"velocities_{slot}", shape=(n, 3), dtype=self.dtype)
        f.flush()

    # ------------------------------------------------------------------ frames
    def write_frame(self, positions: np.ndarray, velocities: np.ndarray,
                    density: np.ndarray | None, metrics: FrameMetrics) -> None:
        """Append one complete frame (positions in solver coordinates) and flush."""
        root, k = self.file["VTKHDF"], self.frames
        world = (np.asarray(positions, dtype=np.float64) + self.origin).astype(self.dtype)
        _append(root["Points"], world)
        values = {"velocity": velocities, "density": density}
        for name in self.fields:
            _append(root["PointData"][name], values[name])
        steps = root["Steps"]
        _append(steps["Values"], metrics.time)
        _append(steps["PartOffsets"], 0)
        _append(steps["NumberOfParts"], 1)
        _append(steps["PointOffsets"], k * self.n)
        _append(steps["CellOffsets"], np.zeros(4))
        _append(steps["ConnectivityIdOffsets"], np.zeros(4))
        for name in self.fields:
            _append(steps["PointDataOffsets"][name], k * self.n)
        pbf = self.file["pbf"]
        for name, value in metrics.as_dict().items():
            _append(pbf["metrics"][name], value)
        slot = k % 2
        pbf["resume"][f"positions_{slot}"][...] = positions
        pbf["resume"][f"velocities_{slot}"][...] = velocities
        pbf["resume"].attrs["slot"] = slot
        pbf["resume"].attrs["step"] = metrics.step
        steps.attrs["NSteps"] = np.int64(k + 1)  # the frame counts from here on
        self.frames = k + 1
        self.file.flush()

    def close(self, status: str = "complete", message: str = "") -> None:
        """Mark the run complete or interrupted and close the file."""
        if not self.file.id.valid:
            return
        try:
            self.file["pbf"].attrs["status"] = status
            if message:
                self.file["pbf"].attrs["message"] = message
            self.file.flush()
        finally:
            self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close("complete" if exc_type is None else "interrupted",
                   "" if exc is None else str(exc).splitlines()[0] if str(exc) else
                   type(exc).__name__)
        return False


def _params_dict(params) -> dict:
    from dataclasses import asdict
    return json.loads(json.dumps(asdict(params), default=str))


class Trajectory:
    """Read a pbf trajectory: frames, fields, scene and metrics (a context manager)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.file = h5py.File(self.path, "r")
        except FileNotFoundError:
            raise InputError(f"{str(path)!r} does not exist") from None
        except (OSError, ValueError) as exc:
            raise InputError(f"{str(path)!r} is not a readable HDF5 file "
                             f"({str(exc).splitlines()[0] if str(exc) else 'unreadable'})") from None
        try:
            self._check()
        except BaseException:
            self.file.close()
            raise

    def _check(self) -> None:
        f = self.file
        if "pbf" not in f or "VTKHDF" not in f:
            raise InputError(f"{str(self.path)!r} is an HDF5 file but not a pbf trajectory "
                             "(no /pbf and /VTKHDF groups)")
        try:
            self.n_particles = int(f["pbf"].attrs["n_particles"])
            self.origin = np.asarray(f["pbf"].attrs["origin"], dtype=np.float64)
            steps = f["VTKHDF/Steps"]
            counted = int(steps.attrs["NSteps"])
            stored = [steps["Values"].shape[0], f["VTKHDF/Points"].shape[0] // max(1, self.n_particles)]
            stored += [f["pbf/metrics"][m].shape[0] for m in FRAME_METRICS]
            self.fields = tuple(k for k in f["VTKHDF/PointData"].keys())
        except (KeyError, TypeError, ValueError, OSError) as exc:
            raise InputError(f"{str(self.path)!r}: damaged pbf trajectory "
                             f"({str(exc).splitlines()[0] if str(exc) else 'missing data'})") from None
        self.n_frames = max(0, min([counted, *stored]))

    # ------------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict:
        return {k: (v.decode() if isinstance(v, bytes) else v)
                for k, v in self.file["pbf"].attrs.items()}

    @property
    def scene(self) -> dict:
        """The resolved scene the run used."""
        return json.loads(self.file["pbf"].attrs["scene_resolved"])

    @property
    def status(self) -> str:
        return str(self.file["pbf"].attrs.get("status", "unknown"))

    @property
    def times(self) -> np.ndarray:
        return self.file["VTKHDF/Steps/Values"][: self.n_frames]

    def metrics(self) -> dict[str, np.ndarray]:
        """Per-frame metrics of the complete frames."""
        return {name: self.file["pbf/metrics"][name][: self.n_frames] for name in FRAME_METRICS}

    # ------------------------------------------------------------------ frames
    def _check_frame(self, k: int) -> int:
        if not -self.n_frames <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range: the trajectory has {self.n_frames} frames")
        return k % self.n_frames

    def positions(self, k: int) -> np.ndarray:
        """World positions of frame k [N, 3]."""
        k, n = self._check_frame(k), self.n_particles
        return self.file["VTKHDF/Points"][k * n:(k + 1) * n]

    def field(self, name: str, k: int) -> np.ndarray:
        """A point field ("velocity" [N, 3] or "density" [N]) of frame k."""
        if name not in self.fields:
            raise KeyError(f"field {name!r} was not written; written: {', '.join(self.fields)}")
        k, n = self._check_frame(k), self.n_particles
        return self.file["VTKHDF/PointData"][name][k * n:(k + 1) * n]

    def resume_state(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(step, positions, velocities) in solver coordinates of the last complete frame."""
        resume = self.file["pbf/resume"]
        slot = (self.n_frames - 1) % 2
        step = int(self.file["pbf/metrics/step"][self.n_frames - 1])
        return step, resume[f"positions_{slot}"][...], resume[f"velocities_{slot}"][...]

    def close(self) -> None:
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
