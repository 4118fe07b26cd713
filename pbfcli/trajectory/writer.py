"""Writing a trajectory: :class:`TrajectoryWriter` streams the frames of one run, in the
order that keeps every counted frame readable (see :mod:`.layout` for what goes where).

A new file is written under a temporary name beside its path (:func:`part_path`) and moved to
its path once its layout and first frame are on disk: a run killed while it creates the file
leaves no file at the path (``--resume`` then starts afresh) and never a half-made one. From
then on the writer checks, before each frame, that the path still names the file it writes (a
file deleted or replaced under a run is a failure, not frames reported written), and that the
file-size limit leaves room for the frame.
"""

from __future__ import annotations

import errno
import gc
import os
import re
from pathlib import Path

try:
    import resource
except ImportError:  # no file-size limits to ask about (Windows)
    resource = None

import h5py
import numpy as np

from ..errors import InputError, RunError, errno_cause
from ..metrics import FrameMetrics
from . import layout
from .hdf5 import LIBVER, locked_for_writing, open_file
from .repair import clear_write_flags


def part_path(path: str | Path) -> Path:
    """Where a new trajectory is written until its first frame is on disk: ``.NAME.part``."""
    path = Path(path)
    return path.with_name(f".{path.name}.part")


class TrajectoryWriter:
    """Streams frames of one run into a trajectory file (SWMR), flushing after each frame.

    ``TrajectoryWriter(path, ...)`` creates a new file; :meth:`reopen` continues after the
    complete frames of an existing one (``--resume``). One writer per path: the caller holds
    the path's :class:`~.lock.OutputLock`.
    """

    def __init__(self, path: str | Path, *, scene, params, n_particles: int, backend: str,
                 device: str, overwrite: bool = False, frames_expected: int | None = None,
                 capacity: int | None = None, _reopen: bool = False):
        """``capacity``: the most particles of a run whose count varies (emitters, sinks);
        None: every frame has ``n_particles``."""
        self.path = Path(path)
        self.params = params
        self.n = int(n_particles)
        self.capacity = None if capacity is None else int(capacity)
        self.fields = tuple(f for f in scene.get("output.fields") if f in layout.POINT_FIELDS)
        self.dtype = np.dtype(params.precision)
        self.origin = np.asarray(params.origin, dtype=np.float64)
        self.saved_state = layout.saved_state_parts(self.fields, self.origin,
                                                    layout.solver_parts(params))
        self.frames = 0
        self.overwrite = overwrite
        self.identity: tuple[int, int] | None = None  # (device, inode) once at its path
        self.file: h5py.File | None = None
        self.datasets: layout.FrameDatasets | None = None  # opened with the file
        #: HDF5's file driver failed under this writer (see :func:`driver_failed`): the file is
        #: never written to or closed again
        self.driver_failed = False
        if _reopen:
            return
        part = part_path(self.path)
        part.unlink(missing_ok=True)  # left by a run killed while it created the file
        try:
            self.file = h5py.File(part, "w-", libver=LIBVER)
            layout.create_layout(self.file, scene=scene, params=params, n_particles=self.n,
                                 fields=self.fields, dtype=self.dtype, origin=self.origin,
                                 backend=backend, device=device,
                                 frames_expected=frames_expected, capacity=self.capacity)
            self.file.swmr_mode = True  # readers may open the file from here on
            self._open_datasets()
        except BaseException as exc:
            if self.file is not None:
                self._close_or_abandon(exc)
            part.unlink(missing_ok=True)
            if isinstance(exc, (OSError, RuntimeError)):
                raise RunError(f"output {str(self.path)!r}: creating the file failed "
                               f"({write_error(exc).strerror}); {failure_cause(exc)}") from None
            raise

    @classmethod
    def reopen(cls, path: str | Path, frames: int, *, scene, params, n_particles: int,
               backend: str, device: str, capacity: int | None = None) -> "TrajectoryWriter":
        """Open an existing trajectory to continue after its first ``frames`` complete frames.

        Nothing is cut: the rows of a frame that was in flight when the writer died (or of
        frames after ``frames``) are written again in place, so the file continues exactly as
        an uninterrupted run would have written it. Every step leaves a file a reader opens and
        ``--resume`` continues: the file is opened for SWMR writing at once, and only values
        of fixed size are rewritten in place.
        """
        self = cls(path, scene=scene, params=params, n_particles=n_particles, backend=backend,
                   device=device, capacity=capacity, _reopen=True)
        if locked_for_writing(self.path):
            raise InputError(f"--resume: {str(self.path)!r} is open for writing in another "
                             "program (it holds HDF5's lock on the file); close it there first")
        part_path(self.path).unlink(missing_ok=True)
        try:
            clear_write_flags(self.path, room=2 * self._frame_bytes(saved_state=True) + (1 << 20))
            # without taking HDF5's lock: a reader that has the file open (pbf info, a
            # notebook's Trajectory) holds a shared one, which would refuse this open; SWMR
            # writing keeps the file readable to it, and writers were ruled out above
            self.file = open_file(self.path, "r+", swmr=True, locking=False)
            self.saved_state = layout.state_parts_saved(self.file)  # as the file was made
            if layout.frames_counted(self.file) != frames:
                layout.set_frame_count(self.file, frames)  # the frames after it: written again
            pbf = self.file[layout.PBF]
            layout.mark_running(pbf, resumed=int(pbf.attrs.get("resumed", 0)) + 1)
            self.file.flush()
            self._open_datasets()
            self.identity = self._open_identity()
        except BaseException as exc:
            if self.file is not None:
                self._close_or_abandon(exc)
            if isinstance(exc, layout.WRITE_ERRORS):
                raise RunError(f"--resume: reopening {str(self.path)!r} failed "
                               f"({write_error(exc).strerror}); {failure_cause(exc)}; its "
                               "complete frames are kept") from None
            raise
        self.frames = frames
        return self

    # ------------------------------------------------------------------ frames
    def _open_datasets(self) -> None:
        """Open what every frame writes, before the first one (:meth:`FrameDatasets.open_every`)."""
        self.datasets = layout.FrameDatasets(self.file, self.fields)
        self.datasets.open_every()

    def _check_space(self) -> None:
        """Refuse a frame the file system has no room for, before HDF5 tries to write it.

        HDF5 does not always report a full disk: seen on a full tmpfs, its flushes went on
        returning while the file's new chunks never reached the disk, and the run claimed
        success over frames of zeros. Checking the free space first keeps every counted frame
        real; the frame is refused with ENOSPC, which the runner reports as a full disk.
        """
        frame_bytes = self._frame_bytes()
        need = 2 * frame_bytes + (256 << 10)  # the frame, its chunk metadata and some slack
        # within the file: the frame, a saved state (new in the first two frames), metadata
        self._check_size_limit(self._frame_bytes(saved_state=True) + (64 << 10))
        try:
            stats = os.statvfs(self.path.parent if str(self.path.parent) else ".")
        except OSError:
            return  # nothing to check against: let HDF5 report what it can
        if stats.f_bavail * stats.f_frsize < need:
            raise OSError(28, f"No space left on device: frame {self.frames} needs about "
                              f"{need / 2**20:.1f} MiB", str(self.path))

    def _frame_bytes(self, saved_state: bool = False) -> int:
        """Bytes of one frame's points and fields (and of a saved state)."""
        values = 3 + sum(3 if f == "velocity" else 1 for f in self.fields)
        rows = self.n if self.capacity is None else self.capacity
        state = sum(3 if part in layout.STATE_PARTS else 1 for part in self.saved_state) \
            if saved_state else 0
        return rows * self.dtype.itemsize * (values + state)

    def _check_size_limit(self, need: int) -> None:
        """Refuse a frame the process's file-size limit (``ulimit -f``) has no room for.

        Past the limit a write fails half done (EFBIG) and HDF5 leaves metadata it could not
        write; refused before, the run closes the file cleanly and it stays resumable. ``need``:
        the bytes the frame may add to the file."""
        if resource is None:
            return
        try:
            limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        except (OSError, ValueError):
            return
        if limit == resource.RLIM_INFINITY:
            return
        size = max(os.fstat(self.file.id.get_vfd_handle()).st_size,
                   self.file.id.get_filesize())
        if size + need > limit:
            raise OSError(errno.EFBIG, f"File too large: frame {self.frames} needs about "
                                       f"{need / 2**20:.1f} MiB more than the file-size limit "
                                       f"(ulimit -f) of {limit / 2**20:.1f} MiB allows",
                          str(self.path))

    def _open_identity(self) -> tuple[int, int]:
        stat = os.fstat(self.file.id.get_vfd_handle())
        return stat.st_dev, stat.st_ino

    def _check_output(self) -> None:
        """Stop if the file written is no longer at its path: deleted, or replaced by another
        (what was written so far went with it; the file now at the path is left alone)."""
        if self.identity is None:
            return
        try:
            stat = os.stat(self.path)
        except FileNotFoundError:
            lost = "deleted"
        except OSError as exc:
            lost = f"out of reach ({exc.strerror or exc})"
        else:
            links = os.fstat(self.file.id.get_vfd_handle()).st_nlink
            lost = None if (stat.st_dev, stat.st_ino) == self.identity and links > 0 else \
                "replaced by another file"
        if lost:
            raise RunError(f"output {str(self.path)!r} was {lost} while the run wrote it; the "
                           f"run stops, and its {self.frames} frames are lost with the file")

    def _place(self) -> None:
        """Move the new file, its layout and first frame on disk, from its temporary name to
        its path (replacing what is there only with ``overwrite``)."""
        part = part_path(self.path)
        if self.overwrite:
            os.replace(part, self.path)
        else:
            try:
                os.link(part, self.path)  # fails if something took the path meanwhile
            except FileExistsError:
                raise InputError(f"output {str(self.path)!r} appeared while the run started; "
                                 "pass --overwrite to replace it") from None
            except OSError:  # a file system without hard links
                if self.path.exists():
                    raise InputError(f"output {str(self.path)!r} appeared while the run "
                                     "started; pass --overwrite to replace it") from None
                os.replace(part, self.path)
            else:
                part.unlink()
        self.identity = self._open_identity()

    def write_frame(self, positions: np.ndarray, velocities: np.ndarray,
                    density: np.ndarray | None, metrics: FrameMetrics,
                    world: np.ndarray | None = None,
                    solver_state: dict | None = None, inflow: np.ndarray | None = None) -> None:
        """Append one complete frame (positions in solver coordinates) and flush.

        ``world``: the positions in world coordinates if the caller has them already (they must
        equal ``positions + origin`` added in float64 and rounded to the file's precision).
        ``solver_state``: what the solver carries to the next step (the backend's
        ``carried_state()``), saved for a resume. ``inflow``: the emitters' state at this frame
        (a file whose count varies), saved for ``--resume`` beside the positions."""
        self._check_output()
        self._check_space()
        k = self.frames
        if world is None:
            world = (np.asarray(positions, dtype=np.float64) + self.origin).astype(self.dtype)
        try:
            layout.append_frame(self.datasets, k, self.n, world,
                                {"velocity": velocities, "density": density}, metrics)
            layout.write_resume_state(self.datasets, k, positions, velocities,
                                      self.saved_state, solver_state, metrics.step, inflow)
            self.file.flush()  # the frame's data is on disk before it is counted
            layout.count_frame(self.datasets, k, metrics.step)
            self.frames = k + 1
            self.file.flush()
        except layout.WRITE_ERRORS as exc:
            self.driver_failed = driver_failed(exc)
            raise FrameWriteFailed(exc) from None
        if self.identity is None:
            self._place()

    def close(self, status: str = "complete", message: str = "") -> None:
        """Mark the run complete or interrupted and close the file.

        Best effort when the run failed (a full disk may refuse even this): the file's complete
        frames are counted by ``frames_complete`` whatever happens here. A file whose driver
        failed is left as its last flush left it (see :meth:`_abandon`).
        """
        if self.file is None or not self.file.id.valid:
            return
        if self.identity is None:  # no frame reached the path: nothing to keep
            self._close_or_abandon()
            part_path(self.path).unlink(missing_ok=True)
            return
        if self.driver_failed:
            self._abandon()
            return
        lost = None
        if status == "complete":
            try:
                self._check_output()
            except RunError as exc:
                lost, status, message = exc, "interrupted", str(exc)
        try:
            layout.mark_status(self.file, status, message)
            self.file.flush()
            self.file.close()
        except Exception as exc:  # noqa: BLE001 (a write error: the frames are on disk)
            self._abandon()
            if status == "complete":
                raise RunError(f"closing {str(self.path)!r} failed "
                               f"({write_error(exc).strerror}); {failure_cause(exc)}; its "
                               f"{self.frames} complete frames are kept") from None
        if lost is not None:
            raise lost

    def _close_or_abandon(self, failure: BaseException | None = None) -> None:
        """Close the file, or abandon it where its driver failed (in ``failure``, or in the
        close itself)."""
        if failure is not None and driver_failed(failure):
            self.driver_failed = True
        if self.driver_failed:
            self._abandon()
            return
        try:
            self.file.close()
        except Exception:  # noqa: BLE001 (HDF5 could not write it: see _abandon)
            self._abandon()

    def _abandon(self) -> None:
        """Give up a file HDF5 can no longer write (a failing disk, a file system shut down).

        Its complete frames are already on disk; what HDF5 still holds dirty cannot be written.
        A file whose driver failed, or whose close failed once, is not closed (again): HDF5's
        close of it repeats the failed writes and can crash the process (SIGSEGV, seen on an
        ext4 file system shut down under a run). So: free the objects the failed writes left
        now, and keep the file referenced (see :func:`abandoned_files`) until the process ends.
        """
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


_ERRNO_IN_TEXT = re.compile(r"errno = (\d+), error message = '([^']*)'")


def write_error(exc: BaseException) -> OSError:
    """An HDF5 write failure as an OSError of its cause: HDF5 puts the errno and its message
    inside a text that runs over lines (``file write failed: time = ..., errno = 5, error
    message = 'Input/output error', ...``)."""
    if isinstance(exc, layout.WriteFailed):
        exc = exc.cause
    text = str(exc)
    found = _ERRNO_IN_TEXT.search(text)
    if found:
        return OSError(int(found[1]), found[2])
    if isinstance(exc, OSError) and exc.strerror:
        return exc
    first = text.splitlines()[0] if text else type(exc).__name__
    return OSError(getattr(exc, "errno", None) or errno.EIO, first)


def failure_cause(exc: BaseException) -> str:
    """What likely made a write to a trajectory fail, in words for its error line.

    The operating system refused a write (HDF5's report carries its errno, or the OSError
    does: a full disk, a file-size limit, a failing file system); or HDF5 found the file's own
    structure damaged where it had to write (an object header or chunk index that fails its
    checksum or does not parse: no errno), which no amount of disk space mends.
    """
    cause = exc.cause if isinstance(exc, layout.WriteFailed) else exc
    if "unable to lock file" in str(cause).lower():
        return "another program has the file open (it holds HDF5's lock on it)"
    found = _ERRNO_IN_TEXT.search(str(cause))
    if found or (isinstance(cause, OSError) and cause.errno):
        return errno_cause(int(found[1]) if found else cause.errno)
    if isinstance(exc, layout.WriteFailed):
        return f"the file's HDF5 structure for {exc.obj} is damaged"
    return "the file's HDF5 structure is damaged"


def driver_failed(exc: BaseException) -> bool:
    """Whether ``exc`` reports a failure of HDF5's file driver: the system refused one of its
    reads or writes (HDF5's report carries the errno, see :func:`write_error`). HDF5 then holds
    data and metadata it cannot write, and only ending the process is safe."""
    cause = exc.cause if isinstance(exc, layout.WriteFailed) else exc
    return bool(_ERRNO_IN_TEXT.search(str(cause)))


class FrameWriteFailed(OSError):
    """Writing a frame failed: ``strerror`` says how (the system's error, or HDF5's first
    line), :attr:`cause` what is likely behind it (:func:`failure_cause`)."""

    def __init__(self, exc: BaseException):
        error = write_error(exc)
        super().__init__(error.errno, error.strerror)
        self.cause = failure_cause(exc)


#: (path, file) of every trajectory this process gave up writing, kept referenced so that
#: Python makes no further attempts to free what HDF5 cannot write. Process-wide as HDF5's own
#: state of those files is (it lives until the process ends); nothing outside pbfcli reads it.
_ABANDONED: list[tuple[Path, h5py.File]] = []


def abandoned_files() -> tuple[Path, ...]:
    """The trajectories this process gave up writing (HDF5 failed to write them: a full disk,
    a file too large). Their complete frames are on disk.

    HDF5 still holds data of such a file that it cannot write, and its own shutdown at
    interpreter exit repeats the write errors and can crash on it (SIGSEGV). A program that owns
    its process ends with ``os._exit`` while this is not empty, and runs inside
    :func:`pbfcli.cli.quiet_abandoned_file_errors` so that h5py's repeats of the failure are
    dropped: the ``pbf`` command does both; the library leaves both to the program.
    """
    return tuple(path for path, _ in _ABANDONED)
