"""Reading a trajectory: :class:`Trajectory`, also while a run writes it or after one was killed.

A killed run leaves a file whose complete frames all read back: HDF5 leaves its "open for SWMR
write" flags set, and such a file is read in SWMR mode (see :mod:`.repair`).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from ..errors import InputError
from ..metrics import FRAME_METRICS
from . import layout
from .repair import has_hdf5_signature, superblock_state

#: read errors of a damaged file: all become one InputError line
_READ_ERRORS = (KeyError, TypeError, ValueError, OSError, RuntimeError, AttributeError,
                IndexError, UnicodeDecodeError, json.JSONDecodeError)


def _first_line(exc: BaseException, default: str = "unreadable") -> str:
    text = str(exc)
    return text.splitlines()[0] if text else default


class Trajectory:
    """Read a pbf trajectory: frames, fields, scene and metrics (a context manager).

    Opens in SWMR mode where the file allows it, so a run may be writing it; :meth:`refresh`
    then picks up the frames completed since. Every problem with the file (not HDF5, not a
    trajectory, damaged, truncated) is an :class:`InputError`, one line.
    """

    def __init__(self, path: str | Path, *, locking: bool | None = None):
        self.path = Path(path)
        self.file = open_hdf5(self.path, locking)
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
            self.fields = tuple(k for k in f[layout.POINT_DATA].keys())
            self._scene = json.loads(layout.attr_value(pbf.attrs["scene_resolved"]))
            if not isinstance(self._scene, dict):
                raise ValueError("scene_resolved is not a table")
            self._count_frames()
        except _READ_ERRORS as exc:
            raise self._damaged(exc) from None

    def _count_frames(self) -> None:
        f = self.file
        marker = f[layout.PBF].get(layout.FRAMES_COMPLETE)
        if marker is not None:  # SWMR files: the dataset is the marker
            if self.file.swmr_mode:
                marker.refresh()
            counted = int(marker[()])
        else:  # files of the first layout
            counted = int(f[layout.STEPS].attrs["NSteps"])
        stored = []
        for ds, rows in layout.counted_datasets(f, self.fields, max(1, self.n_particles)):
            if self.file.swmr_mode:
                ds.refresh()
            stored.append(ds.shape[0] // rows)
        self.n_frames = max(0, min([counted, *stored]))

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
        return self._read(lambda: self.file[layout.TIMES][: self.n_frames])

    def metrics(self) -> dict[str, np.ndarray]:
        """Per-frame metrics of the complete frames."""
        return self._read(lambda: {name: self.file[layout.METRICS][name][: self.n_frames]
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
        return self._read(lambda: self.file[layout.POINTS][k * n:(k + 1) * n])

    def field(self, name: str, k: int) -> np.ndarray:
        """A point field ("velocity" [N, 3] or "density" [N]) of frame k."""
        if name not in self.fields:
            raise KeyError(f"field {name!r} was not written; written: {', '.join(self.fields)}")
        k, n = self._check_frame(k), self.n_particles
        return self._read(lambda: self.file[layout.POINT_DATA][name][k * n:(k + 1) * n])

    def resume_state(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(step, positions, velocities) in solver coordinates of the last complete frame."""
        if self.n_frames == 0:
            raise InputError(f"{str(self.path)!r} holds no complete frame to resume from")

        def fetch():
            resume = self.file[layout.RESUME]
            x_name, v_name = layout.resume_names(self.n_frames - 1)
            step = int(self.file[layout.METRICS]["step"][self.n_frames - 1])
            x, v = resume[x_name][...], resume[v_name][...]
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
        return self._read(lambda: float(self.file[layout.METRICS]["time"][self.n_frames - 1]))

    def close(self) -> None:
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def open_hdf5(path: Path, locking: bool | None = None) -> h5py.File:
    """Open for reading: SWMR first (a run may be writing, or was killed writing), else plain."""
    if not path.exists():
        raise InputError(f"{str(path)!r} does not exist")
    if path.is_dir():
        raise InputError(f"{str(path)!r} is a folder, not a trajectory file")
    kwargs = {} if locking is None else {"locking": locking}
    first: BaseException | None = None
    flags, truncated = superblock_state(path)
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
        hdf5 = has_hdf5_signature(path)
    except OSError as exc:
        raise InputError(f"{str(path)!r} cannot be read ({exc.strerror or exc})") from None
    if not hdf5:
        raise InputError(f"{str(path)!r} is not an HDF5 file, so not a pbf trajectory")
    raise InputError(f"{str(path)!r} is not a readable HDF5 file "
                     f"({_first_line(first)})") from None
