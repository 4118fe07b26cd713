"""Recovery of a trajectory whose writer was killed: what ``--resume`` and the readers need.

Why each mechanism exists:

- **Superblock write flags cleared by hand** (:func:`clear_write_flags`, with :func:`lookup3`),
  and the end of allocated space moved past what a killed writer may have used.
  A writer killed in SWMR mode leaves the "open for (SWMR) write" flags set in the superblock,
  and HDF5 then refuses to open the file for writing ("file is already open for write/SWMR
  write (may use <h5clear file> to clear file consistency flags)"). Neither h5py nor HDF5's
  public API clears them, and ``h5clear`` is a separate tool that h5py's wheels do not ship. The
  flags are one byte of the version 2/3 superblock, which is covered by a lookup3 checksum, so
  the byte is cleared and the checksum recomputed here, as ``h5clear -s`` does.
- **Reading the superblock before HDF5 does** (:func:`superblock_state`). The flags tell whether
  a writer has (or had) the file open: only then is it opened in SWMR mode, because a SWMR
  reader skips HDF5's end-of-file check and retries bad reads, which on a truncated file means a
  hang. A closed file whose superblock promises more bytes than it has is refused as truncated.
- **Crash and hang isolation by fork** (:func:`isolated`). HDF5's C library can crash
  (SIGSEGV) on a file that a writer killed mid-flush left behind, and no Python handler survives
  that; on a damaged file it may also loop where no signal can stop it. The check of a file
  runs first in a forked child, which takes the crash instead of the user's process and is
  killed when it makes no progress for a while; the child ends with ``os._exit`` so that it
  never runs the parent's cleanup (atexit, HDF5's shutdown, buffered output) on state it only
  holds a copy of.
- **Writer-alive check through /proc** (:func:`writer_alive`). A file marked "running" is either
  being written right now or was left by a killed run; only the second may be resumed. The
  writer's pid and host are in the file; ``kill(pid, 0)`` says whether the pid exists, and
  ``/proc/<pid>/stat`` tells a killed but unreaped process (a zombie) from a live one.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

from ..errors import InputError

_M32 = 0xFFFFFFFF
SIGNATURE = b"\x89HDF\r\n\x1a\n"


# --------------------------------------------------------------------------- superblock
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


def clear_write_flags(path: str | Path, room: int = 0) -> bool:
    """Clear the "open for (SWMR) write" flags a killed writer leaves (``h5clear -s``); with
    ``room``, also move the end of allocated space past every byte the file holds, plus
    ``room`` bytes (``h5clear -s -i``).

    Only superblock versions 2 and 3 (files of HDF5 1.10 and later formats, which pbf writes)
    carry the flags; the superblock checksum is recomputed. A killed SWMR writer's superblock
    can record an end of allocated space from long before its last allocations (seen: the end
    of the layout, with frames written after it): a writer reopening the file would hand out
    that space again, over counted frames. ``room`` covers what the killed writer may have
    allocated beyond the bytes it wrote. The file is extended (a hole) before the superblock
    says so, so that it never promises bytes the file lacks. Returns whether anything changed.
    """
    with open(path, "r+b") as fh:
        head = fh.read(64)
        if head[:8] != SIGNATURE or len(head) < 12 or head[8] not in (2, 3):
            return False
        o = head[9]
        end = 12 + 4 * o
        if o not in (2, 4, 8) or len(head) < end + 4:
            return False
        if lookup3(head[:end]) != int.from_bytes(head[end:end + 4], "little"):
            raise InputError(f"{str(path)!r}: damaged HDF5 superblock (bad checksum)")
        base = int.from_bytes(head[12:12 + o], "little")
        eoa = int.from_bytes(head[12 + 2 * o:12 + 3 * o], "little")
        if head[11] == 0:  # closed properly: its end of allocated space is right
            return False
        held = os.fstat(fh.fileno()).st_size - base
        new_eoa = max(eoa, held + room) if room else eoa
        if new_eoa > held:
            os.ftruncate(fh.fileno(), base + new_eoa)
        block = head[:11] + b"\x00" + head[12:12 + 2 * o] + new_eoa.to_bytes(o, "little") + \
            head[12 + 3 * o:end]
        fh.seek(0)
        fh.write(block + lookup3(block).to_bytes(4, "little"))
        fh.flush()
        os.fsync(fh.fileno())
    return True


def superblock_state(path: Path) -> tuple[int, bool]:
    """(write flags, truncated?) of a version 2/3 superblock at offset 0; (0, False) otherwise."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
            size = os.fstat(fh.fileno()).st_size
    except OSError:
        return 0, False
    if head[:8] != SIGNATURE or len(head) < 12 or head[8] not in (2, 3) or \
            head[9] not in (2, 4, 8):
        return 0, False
    o = head[9]
    end = 12 + 4 * o
    if len(head) < end + 4 or lookup3(head[:end]) != int.from_bytes(head[end:end + 4], "little"):
        return 0, False  # let HDF5 report the damaged superblock
    base = int.from_bytes(head[12:12 + o], "little")
    eof = int.from_bytes(head[12 + 2 * o:12 + 3 * o], "little")
    return head[11], head[11] == 0 and base + eof > size  # a live writer may run ahead


def has_hdf5_signature(path: Path) -> bool:
    """The HDF5 signature at 0, 512, 1024, 2048, ... (a user block may come first)."""
    with open(path, "rb") as fh:
        offset = 0
        while True:
            fh.seek(offset)
            head = fh.read(8)
            if len(head) < 8:
                return False
            if head == SIGNATURE:
                return True
            offset = 512 if offset == 0 else offset * 2


# --------------------------------------------------------------------------- processes
#: seconds a checking child may go without reporting progress before it is taken to hang
STALL_SECONDS = 20.0


class IsolationFailed(Exception):
    """The child doing :func:`isolated` work crashed or hung; the message says which."""

    def __init__(self, message: str, signal_number: int | None = None):
        super().__init__(message)
        self.signal_number = signal_number


def isolated(work, stall: float = STALL_SECONDS):
    """``work(alive)`` run in a forked child: what it returns (pickled back), or what it raised,
    raised here. ``alive()`` is for the work to call as it makes progress (a frame read).

    A child that dies by a signal (HDF5 crashed) or goes ``stall`` seconds without calling
    ``alive()`` (HDF5 loops; it is killed) raises :class:`IsolationFailed`. Where forking is
    unsafe (other threads run, or no fork) the work runs in this process, unguarded.
    """
    import faulthandler
    import pickle
    import select
    import signal as signals
    import threading

    if not hasattr(os, "fork") or threading.active_count() > 1:
        return work(lambda: None)
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: quiet (the parent reports), no cleanup of the parent's state
        global _IN_CHILD
        _IN_CHILD = True
        try:
            os.close(read_end)
            faulthandler.disable()
            os.dup2(os.open(os.devnull, os.O_WRONLY), 2)
            try:
                reply = ("return", work(lambda: os.write(write_end, b".")))
            except BaseException as exc:  # noqa: BLE001 (every outcome goes to the parent)
                reply = ("raise", exc)
            try:
                data = pickle.dumps(reply)
                pickle.loads(data)
            except Exception:  # noqa: BLE001 (an exception that does not travel: its text does)
                data = pickle.dumps(("raise", RuntimeError(str(reply[1]))))
            os.write(write_end, b"=" + len(data).to_bytes(8, "little"))
            view = memoryview(data)
            while view:
                view = view[os.write(write_end, view):]
        finally:
            os._exit(0)
    os.close(write_end)
    received, done = bytearray(), False
    try:
        while True:
            ready, _, _ = select.select([read_end], [], [], stall)
            if not ready:
                break  # no progress for `stall` seconds
            chunk = os.read(read_end, 1 << 20)
            if not chunk:
                done = True
                break
            received += chunk
        _, status = os.waitpid(pid, 0 if done else os.WNOHANG)
    finally:
        os.close(read_end)
        if not done:
            _kill(pid)
    start = received.find(b"=")
    if done and start >= 0:
        size = int.from_bytes(received[start + 1:start + 9], "little")
        data = bytes(received[start + 9:])
        if len(data) == size:
            kind, value = pickle.loads(data)
            if kind == "raise":
                raise value
            return value
    if done and os.WIFSIGNALED(status):
        number = os.WTERMSIG(status)
        try:
            name = signals.Signals(number).name
        except ValueError:
            name = f"signal {number}"
        raise IsolationFailed(f"reading it crashed the HDF5 library: {name}", number)
    if done:
        raise IsolationFailed("the process reading it ended without an answer")
    raise IsolationFailed(f"reading it made no progress for {stall:g} s")


#: whether this process is a child doing :func:`isolated` work (whose reads are guarded already)
_IN_CHILD = False


def in_isolated_child() -> bool:
    """Whether this process is the child of an :func:`isolated` call."""
    return _IN_CHILD


def _kill(pid: int) -> None:
    import signal as signals
    try:
        os.kill(pid, signals.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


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
