"""Reading a trajectory: :class:`Trajectory`, also while a run writes it or after one was killed.

A killed run leaves a file whose complete frames all read back: HDF5 leaves its "open for SWMR
write" flags set, and such a file is read in SWMR mode (see :mod:`.repair`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..errors import InputError
from ..metrics import FRAME_METRICS, OPTIONAL_FRAME_METRICS
from . import layout
from .hdf5 import open_file
from . import repair
from .repair import (IsolationFailed, has_hdf5_signature, in_isolated_child, isolated,
                     superblock_state)

#: read errors of a damaged file: all become one InputError line
_READ_ERRORS = (KeyError, TypeError, ValueError, OSError, RuntimeError, AttributeError,
                IndexError, UnicodeDecodeError, json.JSONDecodeError)


def _first_line(exc: BaseException, default: str = "unreadable") -> str:
    text = str(exc)
    return text.splitlines()[0] if text else default


@dataclass(frozen=True)
class Verification:
    """What reading every complete frame of a trajectory found (:meth:`Trajectory.verify`)."""

    frames: int  # complete frames the file counts
    verified: int  # frames that verify, counted from the first
    damage: str | None  # what is damaged in frame ``verified`` (or before any frame); None: none
    checksums: bool  # whether the frame data carry checksums (files of earlier pbf do not)


@dataclass(frozen=True)
class ResumePoint:
    """Where ``--resume`` continues a trajectory (:meth:`Trajectory.resume_point`)."""

    frames: int  # complete frames kept: the run continues from the last one's saved state
    dropped: str | None  # why the last counted frame is written again; None: it is kept


class Trajectory:
    """Read a pbf trajectory: frames, fields, scene and metrics (a context manager).

    Opens in SWMR mode where the file allows it, so a run may be writing it; :meth:`refresh`
    then picks up the frames completed since. Every problem with the file (not HDF5, not a
    trajectory, damaged, truncated) is an :class:`InputError`, one line.
    """

    def __init__(self, path: str | Path, *, locking: bool | None = None,
                 _check_first: bool = True):
        self.path = Path(path)
        if _check_first:
            _check_in_child(self.path, locking)
        self.file = open_hdf5(self.path, locking)
        try:
            self._check()
        except BaseException:
            self.file.close()
            raise

    def _damaged(self, exc: BaseException) -> InputError:
        text = _first_line(exc, "missing data")
        if "filter returned failure" in text:
            text = "data that fails its checksum"
        return InputError(f"{str(self.path)!r}: damaged pbf trajectory ({text})")

    def _check(self) -> None:
        f = self.file
        try:
            is_pbf = isinstance(f.get(layout.PBF), h5py.Group) and \
                isinstance(f.get(layout.VTKHDF), h5py.Group)
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None
        if not is_pbf:
            raise InputError(f"{str(self.path)!r} is an HDF5 file but not a pbf trajectory "
                             "(no /pbf and /VTKHDF groups)")
        try:
            pbf = f[layout.PBF]
            self.n_particles = int(pbf.attrs["n_particles"])
            if self.n_particles < 0:
                raise ValueError(f"n_particles = {self.n_particles}")
            self.origin = np.asarray(pbf.attrs["origin"], dtype=np.float64).reshape(3)
            #: the most particles a frame holds where the count varies (emitters, sinks);
            #: None: every frame has n_particles
            self.capacity = layout.capacity_of(f)
            if self.capacity is not None and not 0 <= self.capacity < 2**31:
                raise ValueError(f"capacity = {self.capacity}")
            self.fields = tuple(k for k in f[layout.POINT_DATA].keys())
            self._scene = json.loads(layout.attr_value(pbf.attrs["scene_resolved"]))
            if not isinstance(self._scene, dict):
                raise ValueError("scene_resolved is not a table")
            self._count_frames()
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None

    def _count_frames(self) -> None:
        f = self.file
        counted = layout.frames_counted(f)
        stored = []
        for ds, rows in layout.counted_datasets(f, self.fields, max(1, self.n_particles)):
            if self.file.swmr_mode:
                ds.refresh()
            stored.append(ds.shape[0] // rows)
        self.n_frames = max(0, min([counted, *stored]))
        if self.capacity is not None:
            self.n_frames = layout.points_stored(f, self.fields, self.n_frames)

    def refresh(self) -> int:
        """Re-read the frame count (a live run may have completed frames since); returns it."""
        try:
            if self.file.swmr_mode:
                self.file[layout.PBF].get(layout.FRAMES_COMPLETE).refresh()
            self._count_frames()
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None
        return self.n_frames

    # ------------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict:
        try:
            return {k: layout.attr_value(v) for k, v in self.file[layout.PBF].attrs.items()}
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
        return self._read(lambda: layout.read_rows(self.file[layout.TIMES], 0, self.n_frames))

    def metrics(self, frames: int | None = None) -> dict[str, np.ndarray]:
        """Per-frame metrics of the complete frames (of the first ``frames`` of them)."""
        count = self.n_frames if frames is None else min(frames, self.n_frames)
        group = self._read(lambda: self.file[layout.METRICS])

        def column(name):  # a metric newer than the file reads as zeros
            if name in OPTIONAL_FRAME_METRICS and name not in group:
                return np.zeros(count, dtype=np.int64)
            return layout.read_rows(group[name], 0, count)

        return self._read(lambda: {name: column(name) for name in FRAME_METRICS})

    def _read(self, fetch):
        """``fetch()`` (its reads through :func:`.layout.read_rows`), its errors a damaged
        file's."""
        try:
            return fetch()
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None

    # ------------------------------------------------------------------ frames
    def _check_frame(self, k: int) -> int:
        if not -self.n_frames <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range: the trajectory has {self.n_frames} frames")
        return k % self.n_frames

    @property
    def varying(self) -> bool:
        """Whether the particle count changes from frame to frame (emitters, sinks)."""
        return self.capacity is not None

    def count(self, k: int) -> int:
        """The particles of frame k (``n_particles`` in every frame of a fixed count)."""
        return self._rows(self._check_frame(k))[1]

    @property
    def counts(self) -> np.ndarray:
        """The particles of every complete frame [frames]."""
        if not self.varying:
            return np.full(self.n_frames, self.n_particles, dtype=np.int64)
        return self._read(lambda: layout.read_rows(self.file[f"{layout.VTKHDF}/NumberOfPoints"],
                                                   0, self.n_frames)).astype(np.int64)

    def _rows(self, k: int) -> tuple[int, int]:
        """(first row, count) of frame k's points (a checked frame index)."""
        return self._read(lambda: layout.frame_points(self.file, k, self.n_particles))

    def positions(self, k: int) -> np.ndarray:
        """World positions of frame k [N, 3]."""
        k = self._check_frame(k)
        start, n = self._rows(k)
        points = self._read(lambda: layout.read_rows(self.file[layout.POINTS], start,
                                                     start + n))
        if n > 1 and not points.any():  # zeros, checksum and all, pass Fletcher-32
            raise self._damaged_at(f"frame {k}'s points are all zeros (a zeroed block)")
        return points

    def field(self, name: str, k: int) -> np.ndarray:
        """A point field ("velocity" [N, 3] or "density" [N]) of frame k."""
        if name not in self.fields:
            raise KeyError(f"field {name!r} was not written; written: {', '.join(self.fields)}")
        k = self._check_frame(k)
        start, n = self._rows(k)
        values = self._read(lambda: layout.read_rows(self.file[layout.POINT_DATA][name], start,
                                                     start + n))
        if name == "density" and not values.all():  # no particle is without density
            raise self._damaged_at(f"frame {k}'s density holds zeros (a zeroed block)")
        if name == "velocity" and not values.any():
            energy = self._read(lambda: layout.read_rows(
                self.file[layout.METRICS]["kinetic_energy"], k, k + 1)[0])
            try:
                moving = float(energy) > 0
            except (TypeError, ValueError):
                raise self._damaged_at(f"frame {k}'s kinetic energy is not a number") from None
            if moving:
                raise self._damaged_at(f"frame {k}'s velocities are all zeros, its kinetic "
                                       "energy is not (a zeroed block)")
        return values

    # ------------------------------------------------------------------ integrity
    def verify(self, progress=None) -> Verification:
        """Read every complete frame, which verifies its checksums, and check it for what the
        writer never writes (see :func:`.layout.frame_problem`); the datasets written once
        with the layout too. Stops at the first damage; ``progress()`` is called per frame."""
        f, n, frames = self.file, self.n_particles, self.n_frames
        try:
            checksums = layout.checksums(f)
            problem = layout.fixed_problem(f, n)
        except _READ_ERRORS as exc:
            return Verification(frames, 0, layout.read_problem("the layout's datasets", exc), False)
        if problem:
            return Verification(frames, 0, problem, checksums)
        try:
            datasets = layout.growing_datasets(f, n)
        except _READ_ERRORS as exc:
            return Verification(frames, 0, layout.read_problem("the frame datasets", exc), checksums)
        before = None
        for k in range(frames):
            try:
                problem, before = layout.frame_problem(f, k, n, before, datasets)
            except _READ_ERRORS as exc:
                problem = layout.read_problem(f"frame {k}", exc)
            if problem:
                return Verification(frames, k, problem, checksums)
            if progress is not None:
                progress()
        return Verification(frames, frames, None, checksums)

    def _state_problem(self, frame: int) -> str | None:
        try:
            return layout.state_problem(self.file, frame, self.n_particles, self.origin)
        except _READ_ERRORS as exc:
            return layout.read_problem(f"the saved state of frame {frame}", exc)

    def resume_point(self, progress=None, check: Verification | None = None) -> ResumePoint:
        """Where ``--resume`` may continue: after the last complete frame if it and every frame
        before it verify and its saved state verifies and is that frame's data; else after the
        frame before it (the other of the two saved states), writing the last one again. A
        trajectory where neither holds, or with damage before them, is refused
        (:class:`InputError`): continuing it would build on data that is not what was written.
        ``check``: this file's :meth:`verify`, if the caller has it already.
        """
        n = self.n_frames
        if n == 0:
            return ResumePoint(0, None)
        check = check or self.verify(progress)
        try:
            beyond = layout.rows_beyond(self.file, n, self.n_particles)
        except _READ_ERRORS as exc:
            beyond = layout.read_problem("the frame datasets", exc)
        if beyond:
            raise self._damaged_at(beyond)
        if check.verified < n - 1:
            raise self._damaged_at(f"{check.damage}; frames after a damaged one cannot be "
                                   "continued")
        if check.verified == n:
            why = self._state_problem(n - 1)
            if why is None:
                return ResumePoint(n, None)
        else:
            why = check.damage
        if n == 1:
            return ResumePoint(0, why)
        earlier = self._state_problem(n - 2)
        if earlier is None:
            return ResumePoint(n - 1, why)
        raise self._damaged_at(f"{why}, and {earlier}: no saved state to continue from")

    def _damaged_at(self, what: str) -> InputError:
        return InputError(f"{str(self.path)!r}: damaged pbf trajectory ({what})")

    def resume_state(self, frame: int | None = None) -> tuple[int, np.ndarray, np.ndarray]:
        """(step, positions, velocities) in solver coordinates of complete frame ``frame``,
        by default the last; only the last two frames have one. A state that does not verify,
        or is not that frame's written data, is refused (:class:`InputError`)."""
        if self.n_frames == 0:
            raise InputError(f"{str(self.path)!r} holds no complete frame to resume from")
        k = self.n_frames - 1 if frame is None else frame
        if not max(0, self.n_frames - 2) <= k < self.n_frames:
            raise IndexError(f"frame {k} has no saved state: only the last two frames have one")
        why = self._state_problem(k)  # (zeros pass Fletcher-32: checked against the frame too)
        if why:
            raise self._damaged_at(why)

        def fetch():
            step = int(layout.read_rows(self.file[layout.METRICS]["step"], k, k + 1)[0])
            x, v = layout.read_state(self.file, k, self.n_particles)
            rows = self.n_particles if self.capacity is None else \
                layout.frame_points(self.file, k, 0)[1]  # the frame's own count
            if x.shape != (rows, 3) or v.shape != (rows, 3):
                raise ValueError(f"resume state of shape {x.shape}, expected ({rows}, 3)")
            return step, x, v
        return self._read(fetch)

    def solver_state(self, frame: int) -> dict[str, np.ndarray]:
        """What the solver carried past complete frame ``frame`` besides x and v (the summed
        lambda of a warm-started solve), for a resume; empty for a run that carries none. Call
        after :meth:`resume_state` of the same frame, which verifies it."""
        return self._read(lambda: layout.read_solver_state(self.file, frame))

    def resume_inflow(self, frame: int | None = None) -> np.ndarray | None:
        """The emitters' saved state [E, 3] of complete frame ``frame`` (the last by default;
        one of the last two), as :meth:`pbfcli.inflow.Inflow.state` gave it; None for a file
        of a fixed count."""
        if self.capacity is None:
            return None
        k = self.n_frames - 1 if frame is None else frame
        return self._read(lambda: layout.read_rows(
            self.file[layout.RESUME][layout.inflow_name(k)])[1:])

    # ------------------------------------------------------------------ frames as PyVista objects
    def frame(self, k: int):
        """Frame k as a :class:`pyvista.PolyData`: the particles as points (world coordinates,
        m), one vertex cell each, every written point field (``velocity`` [N, 3] m/s,
        ``density`` [N] kg/m^3) as point data, the frame's time in its field data (``time``).
        Needs the render extra (PyVista)."""
        from ..extras import require

        pv = require("pyvista", "Trajectory.frame")
        k = self._check_frame(k)
        cloud = pv.PolyData(self.positions(k))
        for name in self.fields:
            values = self.field(name, k)
            if len(values):
                cloud.point_data[name] = values
            else:  # a frame that a sink emptied: PyVista refuses empty arrays, VTK takes them
                from vtkmodules.util.numpy_support import numpy_to_vtk
                array = numpy_to_vtk(values, deep=True)
                array.SetName(name)
                cloud.GetPointData().AddArray(array)
        cloud.field_data["time"] = np.array([self.times[k]])
        return cloud

    def iter_frames(self, frames=None):
        """``(k, frame(k))`` for the frames ``frames`` (indices; all complete frames if None)."""
        for k in (range(self.n_frames) if frames is None else frames):
            yield k, self.frame(k)

    def surface(self, k: int, fields=(), params=None, clamp: bool = False, **overrides):
        """The fluid surface of frame k as a triangle :class:`pyvista.PolyData` (world
        coordinates, m; point normals ``Normals``), reconstructed from its particles by
        :func:`pbfcli.surface.reconstruct` with the scene's defaults; ``overrides`` replace
        them (``iso_value``, ``cube_size``, ``smoothing_length``, ``smoothing_iterations``,
        ...), or ``params`` (a :class:`pbfcli.surface.SurfaceParams`) replaces them all;
        ``fields`` name point fields to interpolate onto the mesh; ``clamp`` clamps its
        vertices into the domain (flat on the floor and walls)."""
        from ..surface import frame_surface

        return frame_surface(self, self._check_frame(k), params, fields=fields, clamp=clamp,
                             **overrides)

    def close(self) -> None:
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _check_in_child(path: Path, locking: bool | None) -> None:
    """Open the trajectory and read its metadata (every attribute) in a helper process first
    (:func:`.repair.isolated`), raising what that raised. Some of HDF5's metadata carries no
    checksum, and HDF5 can loop on it for ever where no signal reaches Python: a zeroed block
    in the global heap that holds the variable-length strings of the attributes was seen to.
    There the helper is killed once it stalls, and the file is reported damaged. Frames are
    chunked datasets under checksums, read here directly. A process that is such a helper
    already opens the file directly."""
    if in_isolated_child():
        return
    try:
        isolated(_read_metadata, path, locking, stall=repair.STALL_SECONDS)
    except IsolationFailed as exc:
        raise InputError(f"{str(path)!r}: damaged pbf trajectory ({exc})") from None


def _read_metadata(path: Path, locking: bool | None) -> None:
    """Open the trajectory and read every attribute (the work of :func:`_check_in_child`)."""
    with Trajectory(path, locking=locking, _check_first=False) as traj:
        traj.attrs  # noqa: B018 (read, to see that it reads)


def open_hdf5(path: Path, locking: bool | None = None) -> h5py.File:
    """Open for reading: SWMR first (a run may be writing, or was killed writing), else plain."""
    if not path.exists():
        raise InputError(f"{str(path)!r} does not exist")
    if path.is_dir():
        raise InputError(f"{str(path)!r} is a folder, not a trajectory file")
    first: BaseException | None = None
    flags, truncated = superblock_state(path)
    if truncated:
        raise InputError(f"{str(path)!r}: truncated HDF5 file (shorter than its superblock "
                         "says); its frames cannot be read")
    # SWMR only where a writer has the file open (or was killed with it open): a SWMR reader
    # skips HDF5's end-of-file check and retries bad reads, which on a damaged file means a hang.
    for swmr in ((True, False) if flags else (False,)):
        try:
            return open_file(path, "r", swmr=swmr, locking=locking)
        except (OSError, ValueError, RuntimeError) as exc:
            first = first or exc
    try:
        hdf5 = has_hdf5_signature(path)
    except OSError as exc:
        raise InputError(f"{str(path)!r} cannot be read ({exc.strerror or exc})") from None
    if not hdf5:
        raise InputError(f"{str(path)!r} is not an HDF5 file, so not a pbf trajectory")
    raise InputError(f"{str(path)!r} is not a readable HDF5 file "
                     f"({_first_line(first)})") from None
