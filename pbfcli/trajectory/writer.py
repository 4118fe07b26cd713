"""Writing a trajectory: :class:`TrajectoryWriter` streams the frames of one run, in the
order that keeps every counted frame readable (see :mod:`.layout` for what goes where)."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from ..metrics import FrameMetrics
from . import layout
from .repair import clear_write_flags, cut_rows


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
        self.fields = tuple(f for f in scene.get("output.fields") if f in layout.POINT_FIELDS)
        self.dtype = np.dtype(params.precision)
        self.origin = np.asarray(params.origin, dtype=np.float64)
        self.frames = 0
        _quiet_dealloc_errors(True)
        if _reopen:
            return
        self.file = h5py.File(self.path, "w" if overwrite else "w-", libver="latest")
        try:
            layout.create_layout(self.file, scene=scene, params=params, n_particles=self.n,
                                 fields=self.fields, dtype=self.dtype, origin=self.origin,
                                 backend=backend, device=device,
                                 frames_expected=frames_expected)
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
            cut_rows(self.file, frames, self.n, self.path)
            pbf = self.file[layout.PBF]
            layout.mark_running(pbf, resumed=int(pbf.attrs.get("resumed", 0)) + 1)
            self.file.flush()
            self.file.swmr_mode = True
        except BaseException:
            self.file.close()
            raise
        self.frames = frames
        return self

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
        k = self.frames
        world = (np.asarray(positions, dtype=np.float64) + self.origin).astype(self.dtype)
        layout.append_frame(self.file, k, self.n, self.fields, world,
                            {"velocity": velocities, "density": density}, metrics,
                            positions, velocities)
        self.file.flush()  # the frame's data is on disk before it is counted
        layout.count_frame(self.file, k, metrics.step)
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
            layout.mark_status(self.file, status, message)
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
