"""Opening HDF5 files with every wait bounded.

A SWMR reader re-reads a metadata block whose checksum fails (it may have caught the writer
mid-write), by default 100 times with a back-off that doubles each time: on a damaged file that
is days of sleeping in one read. Each attempt here is bounded to :data:`METADATA_READ_ATTEMPTS`,
about a millisecond of back-off per damaged block. h5py does not expose
``H5Pset_metadata_read_attempts``, so it is called through ctypes on the HDF5 library that h5py
itself loaded: looked up through h5py's own extension module, whose dependencies include that
very library (a system HDF5 or the one in ``h5py.libs/``), else found by its path in
``/proc/self/maps``. Data reads of a live file are tried again a few times (:func:`read`).
"""

from __future__ import annotations

import ctypes
import functools
import os
import time
from pathlib import Path

import h5py
from h5py import h5f, h5p

#: the HDF5 file format a trajectory is written in: HDF5 1.14's, the newest that SWMR needs
#: and that the HDF5 inside VTK 9 (ParaView, PyVista) reads; HDF5 2's own layout message for a
#: checksummed chunked dataset is one it refuses ("bad version number for layout message")
LIBVER = ("v114", "v114")

#: SWMR metadata read attempts: the back-off doubles per attempt from a nanosecond, so the
#: attempts on a damaged block end within about 2**20 ns; a live writer's block is rewritten in
#: one write call, far quicker
METADATA_READ_ATTEMPTS = 20


@functools.cache
def _set_read_attempts():
    """``H5Pset_metadata_read_attempts`` of the HDF5 library h5py uses, or None."""
    candidates = [h5p.__file__]
    try:
        with open("/proc/self/maps") as maps:
            candidates += sorted({line.split()[-1] for line in maps
                                  if "libhdf5" in line and "libhdf5_hl" not in line})
    except OSError:
        pass
    for library in candidates:
        try:
            func = ctypes.CDLL(library).H5Pset_metadata_read_attempts
        except (OSError, AttributeError):
            continue
        func.argtypes = [ctypes.c_int64, ctypes.c_uint]  # hid_t is 64 bits since HDF5 1.10
        func.restype = ctypes.c_int
        return func
    return None


#: reads of a file a live writer may be writing: a chunk it rewrites in place (a frame's row
#: added to a chunk of rows) can be caught half written, and fails its checksum; read again
#: after 1, 2 and 4 ms
LIVE_READ_ATTEMPTS = 4


def read(dataset: h5py.Dataset, selection=()):
    """``dataset[selection]``; on a file opened for SWMR reading, a failed read is tried again
    a few times (see :data:`LIVE_READ_ATTEMPTS`) before its error stands."""
    attempts = LIVE_READ_ATTEMPTS if dataset.file.swmr_mode else 1
    for attempt in range(attempts):
        try:
            return dataset[selection]
        except OSError:
            if attempt == attempts - 1:
                raise
            time.sleep(0.001 * 2 ** attempt)


@functools.cache
def _refresh_object():
    """``H5Orefresh`` of the HDF5 library h5py uses, or None."""
    setter = _set_read_attempts()
    if setter is None:
        return None
    func = getattr(ctypes.CDLL(h5p.__file__), "H5Orefresh", None)
    if func is not None:
        func.argtypes = [ctypes.c_int64]
        func.restype = ctypes.c_int
    return func


def refresh(obj) -> None:
    """Re-read an object's metadata (a group's attributes) that a SWMR writer may have changed
    since this process cached it (h5py offers ``refresh`` for datasets only)."""
    if isinstance(obj, h5py.Dataset):
        obj.refresh()
        return
    func = _refresh_object()
    if func is not None and func(obj.id.id) < 0:
        raise OSError(f"cannot refresh {obj.name} from the file")


def file_access(locking: bool | None = None, attempts: int = METADATA_READ_ATTEMPTS,
                writing: bool = False) -> h5p.PropFAID:
    """A file access property list as h5py makes one, with bounded metadata read attempts (and
    the :data:`LIBVER` format bounds, for writing)."""
    fapl = h5p.create(h5p.FILE_ACCESS)
    if writing:
        fapl.set_libver_bounds(h5f.LIBVER_V114, h5f.LIBVER_V114)
    else:
        fapl.set_libver_bounds(h5f.LIBVER_EARLIEST, h5f.LIBVER_LATEST)
    if locking is not None:
        fapl.set_file_locking(bool(locking), ignore_when_disabled=False)
    setter = _set_read_attempts()
    if setter is not None:
        setter(fapl.id, attempts)
    return fapl


def locked_for_writing(path: str | Path) -> bool:
    """Whether a process holds HDF5's exclusive lock on ``path``: the file is open for writing
    (not SWMR writing, which drops the lock once the file is open) by a program other than a
    pbf run, whose writers exclude each other through :class:`~.lock.OutputLock`.

    HDF5 locks a file with ``flock``: shared for reading (SWMR readers too, for as long as
    the file is open), exclusive for writing. A shared lock taken here, and dropped at once,
    is refused only while a writer holds the exclusive one; readers' shared locks do not stand
    in its way.
    """
    import fcntl

    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False  # nothing to lock: opening the file will say what is wrong
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # (drops the lock taken)
    return False


def open_file(path: str | Path, mode: str = "r", *, swmr: bool = False,
              locking: bool | None = None) -> h5py.File:
    """``h5py.File(path, mode, swmr=swmr)`` with bounded metadata reads.

    ``mode`` is "r" or "r+"; ``swmr`` with "r+" opens for SWMR writing at once, so the file is
    never marked open for plain writing (which no reader can open) at any moment.
    """
    if mode == "r":
        flags = h5f.ACC_RDONLY | (h5f.ACC_SWMR_READ if swmr else 0)
    elif mode == "r+":
        flags = h5f.ACC_RDWR | (h5f.ACC_SWMR_WRITE if swmr else 0)
    else:
        raise ValueError(f"mode {mode!r}: 'r' or 'r+'")
    fid = h5f.open(os.fsencode(path), flags, fapl=file_access(locking, writing=mode == "r+"))
    return h5py.File(fid)
