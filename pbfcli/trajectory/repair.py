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
- **Crash and hang isolation in a helper interpreter** (:func:`isolated`). HDF5's C library
  can crash (SIGSEGV) on a file that a writer killed mid-flush left behind, and no Python
  handler survives that; on a damaged file it may also loop where no signal can stop it. The
  check of a file runs first in a helper, which takes the crash instead of the user's process
  and is killed when it makes no progress for a while. The helper is a fresh interpreter
  (``python -c``), never a fork: a process that holds a CUDA context, Numba's thread pool or
  a BLAS library's threads (numpy starts OpenBLAS's at import) may deadlock in a forked
  child, and ``threading`` does not see those threads. Starting an interpreter that imports
  h5py costs about 0.4 s, so the helper is kept for later checks while it stays healthy.
- **Writer-alive check through /proc** (:func:`writer_alive`). A file marked "running" is either
  being written right now or was left by a killed run; only the second may be resumed. The
  writer's pid and host are in the file; ``kill(pid, 0)`` says whether the pid exists, and
  ``/proc/<pid>/stat`` tells a killed but unreaped process (a zombie) from a live one.
"""

from __future__ import annotations

import contextlib
import os
import signal as signals
import socket
import subprocess
import sys
import threading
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
        cleared = _cleared_superblock(fh.read(64), os.fstat(fh.fileno()).st_size, room, path)
        if cleared is None:
            return False
        block, size = cleared
        if size > os.fstat(fh.fileno()).st_size:
            os.ftruncate(fh.fileno(), size)
        fh.seek(0)
        fh.write(block)
        fh.flush()
        os.fsync(fh.fileno())
    return True


def _cleared_superblock(head: bytes, size: int, room: int, path) -> tuple[bytes, int] | None:
    """(the superblock of :func:`clear_write_flags`, the file size it needs) for a file of
    ``size`` bytes starting with ``head``; None where there is nothing to clear."""
    if head[:8] != SIGNATURE or len(head) < 12 or head[8] not in (2, 3):
        return None
    o = head[9]
    end = 12 + 4 * o
    if o not in (2, 4, 8) or len(head) < end + 4:
        return None
    if lookup3(head[:end]) != int.from_bytes(head[end:end + 4], "little"):
        raise InputError(f"{str(path)!r}: damaged HDF5 superblock (bad checksum)")
    base = int.from_bytes(head[12:12 + o], "little")
    eoa = int.from_bytes(head[12 + 2 * o:12 + 3 * o], "little")
    if head[11] == 0:  # closed properly: its end of allocated space is right
        return None
    held = size - base
    new_eoa = max(eoa, held + room) if room else eoa
    block = head[:11] + b"\x00" + head[12:12 + 2 * o] + new_eoa.to_bytes(o, "little") + \
        head[12 + 3 * o:end]
    return block + lookup3(block).to_bytes(4, "little"), max(size, base + new_eoa)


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


# --------------------------------------------------------------------------- a resume tried
def resume_write_problem(path: str | Path, frames: int) -> str | None:
    """What fails when a resume that keeps the first ``frames`` complete frames writes the
    file at ``path``, tried on an overlay of it in memory (:class:`MemoryOverlay`: the file is
    only read); None: nothing failed.

    The trial does what :class:`~.writer.TrajectoryWriter` does to continue: clear the write
    flags, reopen, count ``frames`` frames and mark the run, write one frame (the last kept
    one's data again, in the next frame's place) with its saved state and count it, and close.
    Reading every kept frame does not touch all that: a chunk index or a heap block that only
    a write reads can be damaged, and a resume that fails there fails on every try after.
    """
    import h5py

    from . import layout

    overlay = MemoryOverlay(path)
    try:
        cleared = _cleared_superblock(overlay.read(64), overlay.size, 1 << 24, path)
        if cleared is not None:
            overlay.truncate(max(overlay.size, cleared[1]))
            overlay.seek(0)
            overlay.write(cleared[0])
        with h5py.File(overlay, "r+") as f:
            k = frames - 1
            n = int(f[layout.PBF].attrs["n_particles"])
            saved = layout.state_parts_saved(f)
            frame = _frame_again(f, k, n) if frames > 0 else None
            if layout.frames_counted(f) != frames:
                layout.set_frame_count(f, frames)
            pbf = f[layout.PBF]
            layout.mark_running(pbf, resumed=int(pbf.attrs.get("resumed", 0)) + 1)
            f.flush()
            if frame is not None and frames < int(pbf.attrs.get("frames_expected", -1)):
                world, x, v, values, metrics, solver_state, inflow = frame
                datasets = layout.FrameDatasets(
                    f, tuple(name for name in layout.POINT_FIELDS if name in values))
                layout.append_frame(datasets, frames, n, world, values, metrics)
                layout.write_resume_state(datasets, frames, x, v, saved, solver_state,
                                          metrics.step, inflow)
                f.flush()
                layout.count_frame(datasets, frames, metrics.step)
                f.flush()
            layout.mark_status(f, "complete", "")
        return None
    except Exception as exc:  # noqa: BLE001 (whatever HDF5 or the layout raised: the cause)
        return layout.read_problem("writing the frame after them", exc) \
            if isinstance(exc, layout.READ_ERRORS) else str(exc).splitlines()[0]
    finally:
        overlay.close()


def _frame_again(f, k: int, n: int):
    """(world positions, x, v, point fields, metrics, solver state, emitters' state) of frame
    ``k``, as the writer is handed a frame."""
    from ..metrics import FRAME_METRICS, FrameMetrics
    from . import layout

    start, count = layout.frame_points(f, k, n)
    world = layout.read_rows(f[layout.POINTS], start, start + count)
    x, v = layout.read_state(f, k, n)
    values = {name: layout.read_rows(f[layout.POINT_DATA][name], start, start + count)
              for name in f[layout.POINT_DATA]}
    metrics = FrameMetrics(**{name: layout.read_rows(f[layout.METRICS][name], k, k + 1)[0].item()
                              for name in FRAME_METRICS if name in f[layout.METRICS]})
    inflow = None if layout.capacity_of(f) is None else \
        layout.read_rows(f[layout.RESUME][layout.inflow_name(k)])[1:]
    return world, x, v, values, metrics, layout.read_solver_state(f, k), inflow


class MemoryOverlay:
    """A file as HDF5's file-object driver sees it: read from disk, written to memory only
    (pages of :data:`PAGE` bytes), so that a trial write leaves the file as it was."""

    PAGE = 4096

    def __init__(self, path: str | Path):
        self._disk = open(path, "rb")
        self._disk_size = os.fstat(self._disk.fileno()).st_size  # bytes read from the disk
        self.size = self._disk_size
        self._pages: dict[int, bytearray] = {}
        self._position = 0

    def _page(self, index: int) -> bytes:
        page = self._pages.get(index)
        if page is not None:
            return page
        start = index * self.PAGE
        if start >= self._disk_size:
            return bytes(self.PAGE)
        self._disk.seek(start)
        data = self._disk.read(min(self.PAGE, self._disk_size - start))
        return data + bytes(self.PAGE - len(data))

    def readinto(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        position, end, done = self._position, min(self._position + len(view), self.size), 0
        while position < end:
            index, at = divmod(position, self.PAGE)
            piece = self._page(index)[at:at + end - position]
            view[done:done + len(piece)] = piece
            done += len(piece)
            position += len(piece)
        self._position = position
        return done

    def read(self, size: int = -1) -> bytes:
        buffer = bytearray(max(0, self.size - self._position) if size < 0 else size)
        return bytes(buffer[:self.readinto(buffer)])

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while done < len(view):
            index, at = divmod(self._position, self.PAGE)
            page = self._pages.get(index)
            if page is None:
                page = self._pages[index] = bytearray(self._page(index))
            piece = min(self.PAGE - at, len(view) - done)
            page[at:at + piece] = view[done:done + piece]
            done += piece
            self._position += piece
        self.size = max(self.size, self._position)
        return done

    def seek(self, offset: int, whence: int = 0) -> int:
        self._position = offset + (0, self._position, self.size)[whence]
        return self._position

    def tell(self) -> int:
        return self._position

    def truncate(self, size: int | None = None) -> int:
        size = self._position if size is None else size
        if size < self.size:  # what lies beyond reads as zeros if the file grows again
            self._disk_size = min(self._disk_size, size)
            for index in [i for i in self._pages if i * self.PAGE >= size]:
                del self._pages[index]
            index, at = divmod(size, self.PAGE)
            if index in self._pages:
                self._pages[index][at:] = bytes(self.PAGE - at)
        self.size = size
        return size

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._disk.close()


# --------------------------------------------------------------------------- processes
#: seconds a checking child may go without reporting progress before it is taken to hang
STALL_SECONDS = 20.0


class IsolationFailed(Exception):
    """The child doing :func:`isolated` work crashed or hung; the message says which."""

    def __init__(self, message: str, signal_number: int | None = None):
        super().__init__(message)
        self.signal_number = signal_number


def isolated(work, *args, stall: float = STALL_SECONDS):
    """``work(*args)`` run in a helper interpreter: what it returns (pickled back), or what it
    raised, raised here. ``work`` is a function importable by name (a module's, not a lambda);
    it calls :func:`progress` as it makes progress (a frame read).

    A helper that dies by a signal (HDF5 crashed) or goes ``stall`` seconds without calling
    :func:`progress` (HDF5 loops; it is killed) raises :class:`IsolationFailed`. Never forks:
    a process holding CUDA, Numba's or a BLAS library's threads cannot fork safely, and those
    threads are invisible to ``threading``. Work asked for from within a helper runs there, and
    where no helper starts (no interpreter that imports pbfcli), here, unguarded.
    """
    if _IN_CHILD or not sys.executable:
        return work(*args)
    with _HELPER_LOCK:
        global _HELPER
        helper = _HELPER if _HELPER is not None and _HELPER.owner == os.getpid() else None
        _HELPER = None  # taken: put back only once it answered in full
        if helper is None or helper.process.poll() is not None:
            helper = _Helper()
            if not helper.started():
                helper.close(kill=True)
                return work(*args)  # no interpreter to run it in: here, unguarded
        reply = helper.run(work, args, stall)
        if reply.get("reusable"):
            _HELPER = helper
        else:
            helper.close()
    if reply["kind"] == "raise":
        raise reply["value"]
    return reply["value"]


def progress() -> None:
    """Within :func:`isolated` work: the work goes on (resets its stall timer); elsewhere,
    nothing."""
    if _REPLY_FD is not None:
        os.write(_REPLY_FD, b".")


#: seconds a new helper interpreter may take to start (import h5py and pbfcli) on a busy machine
START_SECONDS = 120.0

#: whether this process is a helper doing :func:`isolated` work (whose reads are guarded already)
_IN_CHILD = False
#: where a helper writes its progress and replies; None outside a helper
_REPLY_FD: int | None = None
#: the helper interpreter of this process, started on first use and kept while it is healthy
_HELPER: "_Helper | None" = None
_HELPER_LOCK = threading.Lock()


def in_isolated_child() -> bool:
    """Whether this process is the helper of an :func:`isolated` call."""
    return _IN_CHILD


class _Helper:
    """A fresh interpreter (``python -c``) that runs :func:`isolated` work, one call at a time.

    Started with this process's ``sys.path``; each request carries the current folder and
    environment, so a relative path or an ``HDF5_USE_FILE_LOCKING`` set since means the same
    there. Requests come on its stdin, progress dots and replies go out on its stdout, both
    length-prefixed pickles. It ends when its stdin closes (this process ended or let it go),
    and after a call that left HDF5 objects open (a later open of the same file would share
    them), so every call reads the file as it is on disk.
    """

    def __init__(self):
        code = (f"import sys; sys.path[:] = {[p or os.getcwd() for p in sys.path]!r}; "
                "from pbfcli.trajectory.repair import _serve; _serve()")
        self.process = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                        bufsize=0, close_fds=True)
        self.owner = os.getpid()

    def started(self) -> bool:
        """Wait until the helper has started (its imports done: not counted against a
        call's stall time); False if it ended or went :data:`START_SECONDS` without."""
        import select

        fd = self.process.stdout.fileno()
        ready, _, _ = select.select([fd], [], [], START_SECONDS)
        return bool(ready) and os.read(fd, 1) == b"+"

    def run(self, work, args, stall: float) -> dict:
        """Send one request and wait for its reply (see :func:`isolated`)."""
        import pickle

        request = pickle.dumps((os.getcwd(), dict(os.environ), work, args))
        done = False
        try:
            try:
                self.process.stdin.write(len(request).to_bytes(8, "little") + request)
            except BrokenPipeError:
                pass  # it died (read below)
            reply = self._reply(stall)
            done = True
            return reply
        finally:
            if not done:
                self.close(kill=True)

    def _reply(self, stall: float) -> dict:
        import pickle
        import select

        fd, received = self.process.stdout.fileno(), bytearray()
        while True:
            dots = len(received) - len(received.lstrip(b"."))
            del received[:dots]
            if received[:1] == b"=" and len(received) >= 9:
                size = int.from_bytes(received[1:9], "little")
                if len(received) >= 9 + size:
                    return pickle.loads(bytes(received[9:9 + size]))
            ready, _, _ = select.select([fd], [], [], stall)
            if not ready:
                self.close(kill=True)
                raise IsolationFailed(f"reading it made no progress for {stall:g} s")
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                status = self.process.wait()
                if status < 0:
                    number = -status
                    try:
                        name = signals.Signals(number).name
                    except ValueError:
                        name = f"signal {number}"
                    raise IsolationFailed(f"reading it crashed the HDF5 library: {name}",
                                          number)
                raise IsolationFailed("the process reading it ended without an answer")
            received += chunk

    def close(self, kill: bool = False) -> None:
        """Let the helper go (its stdin closed, it ends); ``kill``: end it now."""
        if self.owner != os.getpid():
            return  # a forked copy's: the helper is its parent's
        with contextlib.suppress(OSError):
            self.process.stdin.close()
        if kill:
            with contextlib.suppress(OSError):
                self.process.kill()
        with contextlib.suppress(OSError):
            self.process.stdout.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=None if kill else 5)


def _serve() -> None:
    """The helper's loop (see :class:`_Helper`): quiet, deaf to Ctrl-C (its parent stops it)."""
    import gc
    import pickle

    global _IN_CHILD, _REPLY_FD
    _IN_CHILD = True
    signals.signal(signals.SIGINT, signals.SIG_IGN)
    requests, _REPLY_FD = os.dup(0), os.dup(1)
    quiet = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(quiet, fd)
    os.write(_REPLY_FD, b"+")  # started
    while True:
        head = _read_exactly(requests, 8)
        if head is None:
            return
        body = _read_exactly(requests, int.from_bytes(head, "little"))
        if body is None:
            return
        try:
            cwd, environ, work, args = pickle.loads(body)
            os.chdir(cwd)
            if environ != os.environ:
                os.environ.clear()
                os.environ.update(environ)
            reply = {"kind": "return", "value": work(*args)}
        except BaseException as exc:  # noqa: BLE001 (every outcome goes to the parent)
            reply = {"kind": "raise", "value": exc}
        gc.collect()
        h5py = sys.modules.get("h5py")
        reply["reusable"] = h5py is None or h5py.h5f.get_obj_count(types=h5py.h5f.OBJ_FILE) == 0
        try:
            data = pickle.dumps(reply)
            pickle.loads(data)
        except Exception:  # noqa: BLE001 (an exception that does not travel: its text does)
            data = pickle.dumps({"kind": "raise", "value": RuntimeError(str(reply["value"])),
                                 "reusable": reply["reusable"]})
        view = memoryview(b"=" + len(data).to_bytes(8, "little") + data)
        while view:
            view = view[os.write(_REPLY_FD, view):]
        if not reply["reusable"]:
            return


def _read_exactly(fd: int, size: int) -> bytes | None:
    """``size`` bytes from ``fd``; None where it closes first."""
    out = bytearray()
    while len(out) < size:
        chunk = os.read(fd, size - len(out))
        if not chunk:
            return None
        out += chunk
    return bytes(out)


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
