"""Writing a trajectory: :class:`TrajectoryWriter` streams the frames of one run, in the
order that keeps every counted frame readable (see :mod:`.layout` for what goes where)."""

from __future__ import annotations

import contextlib
import gc
import os
import sys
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
                            {"velocity": velocities, "density": density}, metrics)
        layout.write_resume_state(self.file, k, positions, velocities)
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
            return
        self._abandon()

    def _abandon(self) -> None:
        """Give up a file HDF5 can no longer write (disk full, file too large).

        Its complete frames are already on disk; what HDF5 still holds dirty cannot be written,
        and closing it again (now, or when the interpreter ends) only repeats the write error.
        So: close what can be closed, free what the failed writes left now, and keep the file
        referenced (see :func:`abandoned_files`).
        """
        try:
            self.file.close()
        except Exception:
            pass  # the write error it repeats was reported already
        gc.collect()
        _ABANDONED.append((self.path, self.file))

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close("complete")
        else:
            if str(exc):
                text = str(exc).splitlines()[0]
            else:  # a bare Ctrl-C
                text = "interrupted (SIGINT)" if exc_type is KeyboardInterrupt \
                    else exc_type.__name__
            self.close("interrupted", text)
        return False


#: (path, file) of every trajectory this process gave up writing, kept referenced so that
#: Python makes no further attempts to free what HDF5 cannot write
_ABANDONED: list[tuple[Path, h5py.File]] = []


def abandoned_files() -> tuple[Path, ...]:
    """The trajectories this process gave up writing (HDF5 failed to write them: a full disk,
    a file too large). Their complete frames are on disk.

    HDF5 still holds data of such a file that it cannot write, and its own shutdown at
    interpreter exit repeats the write errors and can crash on it (SIGSEGV). A program that owns
    its process, as the ``pbf`` command does, ends with ``os._exit`` while this is not empty; the
    library leaves that choice to it.
    """
    return tuple(path for path, _ in _ABANDONED)


@contextlib.contextmanager
def quiet_abandoned_file_errors():
    """Within: h5py's "Can't decrement id ref count" reports are dropped.

    h5py reports one for every object freed after HDF5 failed to write its file (a full disk):
    the failure itself is reported once, as a RunError, so these only repeat it. Everything else
    still reaches the hooks in place before. Swaps ``sys.unraisablehook`` and ``sys.excepthook``
    (Cython prints unraisable errors through the latter) for the duration, so it is for a
    program that owns its process, such as the ``pbf`` command; the library never calls it.
    """
    old_unraisable, old_except = sys.unraisablehook, sys.excepthook

    def unraisable(report):
        if "decrement id ref count" not in str(report.exc_value):
            old_unraisable(report)

    def excepthook(kind, value, tb):
        if "decrement id ref count" not in str(value):
            old_except(kind, value, tb)

    sys.unraisablehook, sys.excepthook = unraisable, excepthook
    try:
        yield
    finally:
        sys.unraisablehook, sys.excepthook = old_unraisable, old_except
