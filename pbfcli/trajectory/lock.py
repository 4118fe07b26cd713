"""One writer per trajectory: :class:`OutputLock`, held by a run for its whole life.

The lock is a ``flock`` on a sidecar file beside the output (:func:`lock_path`), not on the
trajectory itself: HDF5 takes and drops its own locks on the files it opens, and POSIX record
locks (``lockf``) are dropped when any descriptor of the file closes, which HDF5 and the readers
do all the time. The kernel releases a ``flock`` when its holder dies, even by SIGKILL, so a
stale sidecar (nobody holding it) is simply locked again. The holder writes its pid and host
into the sidecar, so that a refused run can say who writes the file; a clean end removes it.
The sidecar is opened with ``O_NOFOLLOW`` and must be a plain file of one link: a symbolic or
hard link planted at its name is refused, never written through.
"""

from __future__ import annotations

import fcntl
import os
import socket
import stat
from pathlib import Path

from ..errors import InputError


def lock_path(path: str | Path) -> Path:
    """The sidecar whose lock stands for the trajectory ``path``: ``.NAME.lock`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


class OutputLock:
    """An exclusive lock on a trajectory's path (a context manager); a path another process
    holds is refused at once with an :class:`InputError` naming that process."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.sidecar = lock_path(self.path)
        self.fd: int | None = None

    def acquire(self) -> "OutputLock":
        while True:
            try:
                fd = os.open(self.sidecar, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC
                             | os.O_NONBLOCK, 0o644)
            except OSError as exc:
                if self.sidecar.is_symlink():
                    raise InputError(f"output {str(self.path)!r}: its lock file "
                                     f"{str(self.sidecar)!r} is a symbolic link (to "
                                     f"{os.readlink(self.sidecar)!r}); remove it") from None
                raise InputError(f"output {str(self.path)!r}: cannot create its lock file "
                                 f"{str(self.sidecar)!r} ({exc.strerror or exc})") from None
            opened = os.fstat(fd)
            if not stat.S_ISREG(opened.st_mode) or opened.st_nlink != 1:
                os.close(fd)
                kind = "a hard link" if stat.S_ISREG(opened.st_mode) else "not a plain file"
                raise InputError(f"output {str(self.path)!r}: its lock file "
                                 f"{str(self.sidecar)!r} is {kind}; remove it")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _read_holder(fd)
                os.close(fd)
                raise InputError(f"output {str(self.path)!r} is being written by another pbf "
                                 f"run that is still going ({holder}); let it finish or stop "
                                 "it first") from None
            # a run ending cleanly removes the sidecar: the one locked must still be the path's
            try:
                same = os.lstat(self.sidecar).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
        self.fd = fd
        return self

    def release(self) -> None:
        """Remove the sidecar and drop the lock (idempotent)."""
        if self.fd is None:
            return
        try:
            if os.lstat(self.sidecar).st_ino == os.fstat(self.fd).st_ino:
                os.unlink(self.sidecar)
        except OSError:
            pass  # gone already, or the folder went read-only: the lock still drops below
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text if text.startswith("pid ") else "pid unknown"
