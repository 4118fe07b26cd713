"""The trajectory file: VTKHDF 2.2 PolyData with time steps, plus pbf's own group.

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
dataset ``/pbf/frames_complete`` counts it: each frame's data is written and flushed first, then
``frames_complete`` and VTK's ``Steps`` attribute ``NSteps`` are set (in place) and flushed again.
A reader counts ``min(frames_complete, rows stored)``, so a frame in flight is never shown.

A killed run leaves a file whose complete frames all read back (HDF5 leaves its "open for SWMR
write" flags set; :class:`Trajectory` reads such a file in SWMR mode and ``--resume`` clears the
flags, as ``h5clear -s`` does, before appending).
"""

from __future__ import annotations

import json
import os
import socket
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
STATUS_LEN = 16  # fixed-length status attribute, rewritten in place under SWMR
MESSAGE_LEN = 512
#: read errors of a damaged file: all become one InputError line
_READ_ERRORS = (KeyError, TypeError, ValueError, OSError, RuntimeError, AttributeError,
                IndexError, UnicodeDecodeError, json.JSONDecodeError)


def _ascii(text: str) -> np.bytes_:
    """A fixed-length ASCII string attribute, the kind VTK's reader expects."""
    return np.bytes_(text.encode("ascii", "replace"))


def _fixed(text: str, length: int) -> np.ndarray:
    """A fixed-length UTF-8 string (cut to ``length`` bytes) that can be rewritten in place."""
    raw = text.encode("utf-8", "replace")[:length]
    return np.array(raw.decode("utf-8", "ignore").encode("utf-8"), dtype=f"S{length}")


def _first_line(exc: BaseException, default: str = "unreadable") -> str:
    text = str(exc)
    return text.splitlines()[0] if text else default


# --------------------------------------------------------------------------- SWMR flags
_M32 = 0xFFFFFFFF
_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & _M32


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``: the checksum HDF5 puts on its metadata."""
    length, i = len(data), 0
    a = b = c = (0xDEADBEEF + length + initval) & _M32
    while length > 12:
        a = (a + int.from_bytes(data[i:i + 4], "little")) & _M32
        b = (b + int.from_bytes(data[i + 4:i + 8], "little")) & _M32
        c = (c + int.from_bytes(data[i + 8:i + 12], "little")) & _M32
        a = (a - c) & _M32; a ^= _rot(c, 4); c = (c + b) & _M32  # noqa: E702 (mix)
        b = (b - a) & _M32; b ^= _rot(a, 6); a = (a + c) & _M32  # noqa: E702
        c = (c - b) & _M32; c ^= _rot(b, 8); b = (b + a) & _M32  # noqa: E702
        a = (a - c) & _M32; a ^= _rot(c, 16); c = (c + b) & _M32  # noqa: E702
        b = (b - a) & _M32; b ^= _rot(a, 19); a = (a + c) & _M32  # noqa: E702
        c = (c - b) & _M32; c ^= _rot(b, 4); b = (b + a) & _M32  # noqa: E702
        length -= 12
        i += 12
    if length == 0:
        return c
    tail = data[i:i + length] + bytes(12 - length)
    a = (a + int.from_bytes(tail[0:4], "little")) & _M32
    b = (b + int.from_bytes(tail[4:8], "little")) & _M32
    c = (c + int.from_bytes(tail[8:12], "little")) & _M32
    c ^= b; c = (c - _rot(b, 14)) & _M32  # noqa: E702 (final)
    a ^= c; a = (a - _rot(c, 11)) & _M32  # noqa: E702
    b ^= a; b = (b - _rot(a, 25)) & _M32  # noqa: E702
    c ^= b; c = (c - _rot(b, 16)) & _M32  # noqa: E702
    a ^= c; a = (a - _rot(c, 4)) & _M32  # noqa: E702
    b ^= a; b = (b - _rot(a, 14)) & _M32  # noqa: E702
    c ^= b; c = (c - _rot(b, 24)) & _M32  # noqa: E702
    return c


def clear_write_flags(path: str | Path) -> bool:
    """Clear the "open for (SWMR) write" flags a killed writer leaves (``h5clear -s``).

    Only superblock versions 2 and 3 (``libver="latest"`` files, which pbf writes) carry the
    flags; the superblock checksum is recomputed. Returns whether anything was changed.
    """
    with open(path, "r+b") as fh:
        head = fh.read(64)
        if head[:8] != _SIGNATURE or len(head) < 12 or head[8] not in (2, 3):
            return False
        size = head[9]
        end = 12 + 4 * size
        if size not in (2, 4, 8) or len(head) < end + 4 or head[11] == 0:
            return False
        if lookup3(head[:end]) != int.from_bytes(head[end:end + 4], "little"):
            raise InputError(f"{str(path)!r}: damaged HDF5 superblock (bad checksum)")
        block = head[:11] + b"\x00" + head[12:end]
        fh.seek(0)
        fh.write(block + lookup3(block).to_bytes(4, "little"))
        fh.flush()
        os.fsync(fh.fileno())
    return True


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
    """Streams frames of one run into a trajectory file (SWMR), flushing after each frame.

    ``TrajectoryWriter(path, ...)`` creates a new file; :meth:`reopen` appends to the complete
    frames of an existing one (``--resume``).
    """

    def __init__(self, path: str | Path, *, scene, params, n_particles: int, backend: str,
                 device: str, overwrite: bool = False, frames_expected: int | None = None,
                 _reopen: bool = False):
        self.path = Path(path)
        self.params = params
        self.n = int(n_particles)
        self.fields = tuple(f for f in scene.get("output.fields") if f in POINT_FIELDS)
        self.dtype = np.dtype(params.precision)
        self.origin = np.asarray(params.origin, dtype=np.float64)
        self.frames = 0
        _quiet_dealloc_errors(True)
        if _reopen:
            return
        self.file = h5py.File(self.path, "w" if overwrite else "w-", libver="latest")
        try:
            self._create_layout(scene, backend, device, frames_expected)
            self.file.swmr_mode = True  # readers may open the file from here on
        except BaseException:
            self.file.close()
            raise

    @classmethod
    def reopen(cls, path: str | Path, frames: int, *, scene, params, n_particles: int,
               backend: str, device: str) -> "TrajectoryWriter":
        """Open an existing trajectory to append after its first ``frames`` complete frames.

        Rows of a frame that was in flight when the writer died are cut off, so the file
        continues exactly as an uninterrupted run would have written it.
        """
        self = cls(path, scene=scene, params=params, n_particles=n_particles, backend=backend,
                   device=device, _reopen=True)
        clear_write_flags(self.path)
        self.file = h5py.File(self.path, "r+", libver="latest")
        try:
            _truncate(self.file, frames, self.n, self.path)
            pbf = self.file["pbf"]
            pbf.attrs["status"] = _fixed("running", STATUS_LEN)
            pbf.attrs["message"] = _fixed("", MESSAGE_LEN)
            pbf.attrs["writer_pid"] = np.int64(os.getpid())
            pbf.attrs["writer_host"] = _fixed(socket.gethostname(), 256)
            pbf.attrs["resumed"] = np.int64(int(pbf.attrs.get("resumed", 0)) + 1)
            self.file.flush()
            self.file.swmr_mode = True
        except BaseException:
            self.file.close()
            raise
        self.frames = frames
        return self

    # ------------------------------------------------------------------ layout
    def _create_layout(self, scene, backend: str, device: str, frames_expected) -> None:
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
        pbf.attrs["frames_expected"] = np.int64(-1 if frames_expected is None else frames_expected)
        # Rewritten in place (fixed size) while the file is in SWMR mode:
        pbf.attrs["status"] = _fixed("running", STATUS_LEN)
        pbf.attrs["message"] = _fixed("", MESSAGE_LEN)
        pbf.attrs["writer_pid"] = np.int64(os.getpid())
        pbf.attrs["writer_host"] = _fixed(socket.gethostname(), 256)
        pbf.attrs["resumed"] = np.int64(0)
        pbf.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        pbf.create_dataset("frames_complete", data=np.int64(0))  # the complete-frame marker
        metrics = pbf.create_group("metrics")
        for name in FRAME_METRICS:
            _appendable(metrics, name, (), np.int64 if name in ("step", "outside_domain")
                        else np.float64, 1024)
        resume = pbf.create_group("resume")
        for slot in (0, 1):  # alternate, so a kill mid-write never spoils the last good state
            resume.create_dataset(f"positions_{slot}", shape=(n, 3), dtype=self.dtype)
            resume.create_dataset(f"velocities_{slot}", shape=(n, 3), dtype=self.dtype)
        resume.attrs["slot"] = np.int64(0)
        resume.attrs["step"] = np.int64(0)
        f.flush()

    # ------------------------------------------------------------------ frames
    def _check_space(self) -> None:
        """Refuse a frame the file system has no room for, before HDF5 tries to write it.

        HDF5 does not always report a full disk: seen on a full tmpfs, its flushes went on
        returning while the file's new chunks never reached the disk, and the run claimed
        success over frames of zeros. Checking the free space first keeps every counted frame
        real; the frame is refused with ENOSPC, which the runner reports as a full disk.
        """
        itemsize = self.dtype.itemsize
        frame_bytes = self.n * itemsize * (3 + sum(3 if f == "velocity" else 1
                                                   for f in self.fields))
        need = 2 * frame_bytes + (256 << 10)  # the frame, its chunk metadata and some slack
        try:
            stats = os.statvfs(self.path.parent if str(self.path.parent) else ".")
        except OSError:
            return  # nothing to check against: let HDF5 report what it can
        if stats.f_bavail * stats.f_frsize < need:
            raise OSError(28, f"No space left on device: frame {self.frames} needs about "
                              f"{need / 2**20:.1f} MiB", str(self.path))

    def write_frame(self, positions: np.ndarray, velocities: np.ndarray,
                    density: np.ndarray | None, metrics: FrameMetrics) -> None:
        """Append one complete frame (positions in solver coordinates) and flush."""
        self._check_space()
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
        self.file.flush()  # the frame's data is on disk before it is counted
        pbf["resume"].attrs.modify("slot", np.int64(slot))
        pbf["resume"].attrs.modify("step", np.int64(metrics.step))
        pbf["frames_complete"][()] = np.int64(k + 1)  # the frame counts from here on
        steps.attrs.modify("NSteps", np.int64(k + 1))  # and VTK's readers see it
        self.frames = k + 1
        self.file.flush()

    def close(self, status: str = "complete", message: str = "") -> None:
        """Mark the run complete or interrupted and close the file.

        Best effort when the run failed (a full disk may refuse even this): the file's complete
        frames are counted by ``frames_complete`` whatever happens here.
        """
        if not getattr(self, "file", None) or not self.file.id.valid:
            return
        failed = False
        try:
            pbf = self.file["pbf"]
            pbf.attrs.modify("status", _fixed(status, STATUS_LEN))
            pbf.attrs.modify("message", _fixed(message, MESSAGE_LEN))
            self.file.flush()
        except Exception:
            if status == "complete":
                raise
            failed = True
        if not failed:
            self.file.close()
            _quiet_dealloc_errors(False)
            return
        _abandon(self.file)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close("complete")
        else:
            text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self.close("interrupted", text)
        return False


_HOOK: dict = {}


def _quiet_dealloc_errors(on: bool) -> None:
    """While a writer is open, h5py's "Can't decrement id ref count" reports (objects freed
    after HDF5 failed to write, e.g. a full disk) are dropped: the failure itself is reported
    once, as a RunError. Everything else still reaches the usual hook."""
    import sys

    if on and "old" not in _HOOK:
        old = _HOOK["old"] = sys.unraisablehook

        def hook(unraisable):
            if "decrement id ref count" in str(unraisable.exc_value):
                return
            old(unraisable)
        sys.unraisablehook = hook
        old_except = _HOOK["old_except"] = sys.excepthook

        def excepthook(kind, value, tb):  # Cython prints unraisables through this one
            if "decrement id ref count" in str(value):
                return
            old_except(kind, value, tb)
        sys.excepthook = excepthook
    elif not on and "old" in _HOOK:
        sys.unraisablehook = _HOOK.pop("old")
        sys.excepthook = _HOOK.pop("old_except")


def _abandon(file: h5py.File) -> None:
    """Give up a file HDF5 can no longer write (disk full, file too large).

    Its complete frames are already on disk; what HDF5 still holds dirty cannot be written, and
    closing it (now, or when the interpreter ends) only repeats the write error, or crashes in
    HDF5's own shutdown. So: close what can be closed, silence the repeats, and end the process
    at exit (status 1, a failed run's) without running HDF5's shutdown.
    """
    import atexit
    import gc
    import sys

    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        try:
            file.close()
        except Exception:
            pass
        gc.collect()
    finally:
        sys.unraisablehook = hook
    _ABANDONED.append(file)  # keep it referenced: no more dealloc attempts

    if len(_ABANDONED) == 1:
        def leave_quietly():  # only a failed run abandons a file: its exit status is 1
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(1)
        atexit.register(leave_quietly)


_ABANDONED: list = []


def _params_dict(params) -> dict:
    from dataclasses import asdict
    return json.loads(json.dumps(asdict(params), default=str))


class Trajectory:
    """Read a pbf trajectory: frames, fields, scene and metrics (a context manager).

    Opens in SWMR mode where the file allows it, so a run may be writing it; :meth:`refresh`
    then picks up the frames completed since. Every problem with the file (not HDF5, not a
    trajectory, damaged, truncated) is an :class:`InputError`, one line.
    """

    def __init__(self, path: str | Path, *, locking: bool | None = None):
        self.path = Path(path)
        self.file = _open_hdf5(self.path, locking)
        try:
            self._check()
        except BaseException:
            self.file.close()
            raise

    def _damaged(self, exc: BaseException) -> InputError:
        return InputError(f"{str(self.path)!r}: damaged pbf trajectory "
                          f"({_first_line(exc, 'missing data')})")

    def _check(self) -> None:
        f = self.file
        try:
            is_pbf = isinstance(f.get("pbf"), h5py.Group) and isinstance(f.get("VTKHDF"),
                                                                         h5py.Group)
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None
        if not is_pbf:
            raise InputError(f"{str(self.path)!r} is an HDF5 file but not a pbf trajectory "
                             "(no /pbf and /VTKHDF groups)")
        try:
            pbf = f["pbf"]
            self.n_particles = int(pbf.attrs["n_particles"])
            if self.n_particles < 0:
                raise ValueError(f"n_particles = {self.n_particles}")
            self.origin = np.asarray(pbf.attrs["origin"], dtype=np.float64).reshape(3)
            self.fields = tuple(k for k in f["VTKHDF/PointData"].keys())
            self._scene = json.loads(_text(pbf.attrs["scene_resolved"]))
            if not isinstance(self._scene, dict):
                raise ValueError("scene_resolved is not a table")
            self._count_frames()
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None

    def _growing(self):
        f = self.file
        out = [f["VTKHDF/Steps/Values"], f["VTKHDF/Points"]]
        out += [f["VTKHDF/PointData"][name] for name in self.fields]
        out += [f["pbf/metrics"][m] for m in FRAME_METRICS]
        return out

    def _count_frames(self) -> None:
        f = self.file
        marker = f["pbf"].get("frames_complete")
        if marker is not None:  # SWMR files: the dataset is the marker
            if self.file.swmr_mode:
                marker.refresh()
            counted = int(marker[()])
        else:  # files of the first layout
            counted = int(f["VTKHDF/Steps"].attrs["NSteps"])
        n = max(1, self.n_particles)
        stored = []
        for ds in self._growing():
            if self.file.swmr_mode:
                ds.refresh()
            per = n if ds.name.startswith(("/VTKHDF/Points", "/VTKHDF/PointData")) else 1
            stored.append(ds.shape[0] // per)
        self.n_frames = max(0, min([counted, *stored]))

    def refresh(self) -> int:
        """Re-read the frame count (a live run may have completed frames since); returns it."""
        try:
            if self.file.swmr_mode:
                self.file["pbf"].get("frames_complete").refresh()
            self._count_frames()
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None
        return self.n_frames

    # ------------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict:
        try:
            return {k: _text(v) for k, v in self.file["pbf"].attrs.items()}
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None

    @property
    def scene(self) -> dict:
        """The resolved scene the run used."""
        return json.loads(json.dumps(self._scene))

    @property
    def status(self) -> str:
        """What the writer last recorded: running, complete or interrupted."""
        return str(self.attrs.get("status", "unknown"))

    @property
    def frames_expected(self) -> int | None:
        """Frames an uninterrupted run writes (None if the file does not say)."""
        value = int(self.attrs.get("frames_expected", -1))
        return None if value < 0 else value

    @property
    def times(self) -> np.ndarray:
        return self._read(lambda: self.file["VTKHDF/Steps/Values"][: self.n_frames])

    def metrics(self) -> dict[str, np.ndarray]:
        """Per-frame metrics of the complete frames."""
        return self._read(lambda: {name: self.file["pbf/metrics"][name][: self.n_frames]
                                   for name in FRAME_METRICS})

    def _read(self, fetch):
        try:
            return fetch()
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None

    # ------------------------------------------------------------------ frames
    def _check_frame(self, k: int) -> int:
        if not -self.n_frames <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range: the trajectory has {self.n_frames} frames")
        return k % self.n_frames

    def positions(self, k: int) -> np.ndarray:
        """World positions of frame k [N, 3]."""
        k, n = self._check_frame(k), self.n_particles
        return self._read(lambda: self.file["VTKHDF/Points"][k * n:(k + 1) * n])

    def field(self, name: str, k: int) -> np.ndarray:
        """A point field ("velocity" [N, 3] or "density" [N]) of frame k."""
        if name not in self.fields:
            raise KeyError(f"field {name!r} was not written; written: {', '.join(self.fields)}")
        k, n = self._check_frame(k), self.n_particles
        return self._read(lambda: self.file["VTKHDF/PointData"][name][k * n:(k + 1) * n])

    def resume_state(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(step, positions, velocities) in solver coordinates of the last complete frame."""
        if self.n_frames == 0:
            raise InputError(f"{str(self.path)!r} holds no complete frame to resume from")

        def fetch():
            resume = self.file["pbf/resume"]
            slot = (self.n_frames - 1) % 2
            step = int(self.file["pbf/metrics/step"][self.n_frames - 1])
            x, v = resume[f"positions_{slot}"][...], resume[f"velocities_{slot}"][...]
            if x.shape != (self.n_particles, 3) or v.shape != (self.n_particles, 3):
                raise ValueError(f"resume state of shape {x.shape}, expected "
                                 f"({self.n_particles}, 3)")
            return step, x, v
        return self._read(fetch)

    @property
    def resume_time(self) -> float:
        """Simulated time of the last complete frame, exactly as the solver accumulated it."""
        if self.n_frames == 0:
            raise InputError(f"{str(self.path)!r} holds no complete frame to resume from")
        return self._read(lambda: float(self.file["pbf/metrics/time"][self.n_frames - 1]))

    def close(self) -> None:
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _appendables(file: h5py.File, n_particles: int):
    """(dataset, rows per frame) of every dataset of a trajectory that grows by frame."""
    root, pbf = file["VTKHDF"], file["pbf"]
    out = [(root["Points"], n_particles)]
    out += [(root["PointData"][name], n_particles) for name in root["PointData"]]
    steps = root["Steps"]
    out += [(steps[name], 1) for name in steps if isinstance(steps[name], h5py.Dataset)]
    out += [(steps["PointDataOffsets"][name], 1) for name in steps["PointDataOffsets"]]
    out += [(pbf["metrics"][name], 1) for name in pbf["metrics"]]
    return out


def _truncate(file: h5py.File, frames: int, n_particles: int, path: Path) -> None:
    """Cut every growing dataset back to its first ``frames`` complete frames."""
    for dataset, rows in _appendables(file, n_particles):
        if dataset.shape[0] < frames * rows:
            raise InputError(f"{str(path)!r}: {dataset.name} holds fewer rows than "
                             f"its {frames} complete frames; the file is damaged")
        dataset.resize(frames * rows, axis=0)
    file["pbf/frames_complete"][()] = np.int64(frames)
    file["VTKHDF/Steps"].attrs["NSteps"] = np.int64(frames)


def cut_to_complete_frames(path: str | Path, frames: int, n_particles: int) -> None:
    """Clear a killed writer's flags and cut off the rows of the frame it was writing: what
    :meth:`TrajectoryWriter.reopen` does first, without touching anything that counts."""
    path = Path(path)
    clear_write_flags(path)
    with h5py.File(path, "r+", libver="latest") as file:
        _truncate(file, frames, n_particles, path)


def hdf5_crash_signal(work) -> int | None:
    """Run ``work()`` in a forked child; the number of the signal that killed it, or None.

    HDF5's C library can crash (SIGSEGV) on a file that a writer killed mid-flush left behind,
    and no Python handler survives that: a child takes the crash instead of the user's process,
    which then reports the file as damaged. Where forking is unsafe (other threads run, or no
    fork) the work is left to the caller.
    """
    import faulthandler
    import threading

    if not hasattr(os, "fork") or threading.active_count() > 1:
        return None
    pid = os.fork()
    if pid == 0:  # the child: quiet (the parent reports), no cleanup of the parent's state
        code = 1
        try:
            faulthandler.disable()
            os.dup2(os.open(os.devnull, os.O_WRONLY), 2)
            work()
            code = 0
        except BaseException:
            pass  # the caller repeats the work and reports what goes wrong
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.WTERMSIG(status) if os.WIFSIGNALED(status) else None


def writer_alive(attrs: dict, elsewhere: bool = True) -> bool:
    """Whether the process that last wrote the file still runs. Its processes are seen on this
    host only: a writer on another host is taken to run if ``elsewhere``."""
    pid, host = attrs.get("writer_pid"), attrs.get("writer_host")
    if pid is None or host != socket.gethostname():
        return elsewhere and host is not None and host != socket.gethostname()
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    try:  # a killed process not yet reaped is a zombie: gone all the same
        with open(f"/proc/{int(pid)}/stat") as fh:
            return fh.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _text(value):
    """Attributes as Python values: bytes and 0-d string arrays to str."""
    if isinstance(value, np.ndarray) and value.dtype.kind == "S" and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", "replace")
    return value


def _open_hdf5(path: Path, locking: bool | None = None) -> h5py.File:
    """Open for reading: SWMR first (a run may be writing, or was killed writing), else plain."""
    if not path.exists():
        raise InputError(f"{str(path)!r} does not exist")
    if path.is_dir():
        raise InputError(f"{str(path)!r} is a folder, not a trajectory file")
    kwargs = {} if locking is None else {"locking": locking}
    first: BaseException | None = None
    flags, truncated = _superblock_state(path)
    if truncated:
        raise InputError(f"{str(path)!r}: truncated HDF5 file (shorter than its superblock "
                         "says); its frames cannot be read")
    # SWMR only where a writer has the file open (or was killed with it open): a SWMR reader
    # skips HDF5's end-of-file check and retries bad reads, which on a damaged file means a hang.
    for swmr in ((True, False) if flags else (False,)):
        try:
            return h5py.File(path, "r", swmr=swmr, **kwargs)
        except (OSError, ValueError, RuntimeError) as exc:
            first = first or exc
    try:
        hdf5 = _has_signature(path)
    except OSError as exc:
        raise InputError(f"{str(path)!r} cannot be read ({exc.strerror or exc})") from None
    if not hdf5:
        raise InputError(f"{str(path)!r} is not an HDF5 file, so not a pbf trajectory")
    raise InputError(f"{str(path)!r} is not a readable HDF5 file "
                     f"({_first_line(first)})") from None


def _superblock_state(path: Path) -> tuple[int, bool]:
    """(write flags, truncated?) of a version 2/3 superblock at offset 0; (0, False) otherwise."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
            size = os.fstat(fh.fileno()).st_size
    except OSError:
        return 0, False
    if head[:8] != _SIGNATURE or len(head) < 12 or head[8] not in (2, 3) or \
            head[9] not in (2, 4, 8):
        return 0, False
    o = head[9]
    end = 12 + 4 * o
    if len(head) < end + 4 or lookup3(head[:end]) != int.from_bytes(head[end:end + 4], "little"):
        return 0, False  # let HDF5 report the damaged superblock
    base = int.from_bytes(head[12:12 + o], "little")
    eof = int.from_bytes(head[12 + 2 * o:12 + 3 * o], "little")
    return head[11], head[11] == 0 and base + eof > size  # a live writer may run ahead


def _has_signature(path: Path) -> bool:
    """The HDF5 signature at 0, 512, 1024, 2048, ... (a user block may come first)."""
    with open(path, "rb") as fh:
        offset = 0
        while True:
            fh.seek(offset)
            head = fh.read(8)
            if len(head) < 8:
                return False
            if head == _SIGNATURE:
                return True
            offset = 512 if offset == 0 else offset * 2
