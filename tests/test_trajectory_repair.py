"""pbfcli.trajectory.repair: what a killed writer leaves behind and how it is recovered."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading

import h5py
import numpy as np
import pytest

from pbfcli import loads_scene, run_scene
from pbfcli.trajectory import layout
from pbfcli.trajectory.repair import (IsolationFailed, clear_write_flags, isolated, lookup3,
                                      superblock_state, writer_alive)
from tests.conftest import REPO, assert_same_datasets, small_scene_text

KILLED_WRITER = """
import os, sys, h5py
f = h5py.File(sys.argv[1], "w", libver="latest")
d = f.create_dataset("x", shape=(0,), maxshape=(None,), chunks=(4,), dtype="f8")
f.swmr_mode = True
d.resize((4,)); d[:] = 1.0; f.flush()
os._exit(9)  # killed: never closed
"""


@pytest.fixture
def killed_file(tmp_path):
    path = tmp_path / "killed.h5"
    subprocess.run([sys.executable, "-c", KILLED_WRITER, str(path)], check=False, timeout=60)
    return path


def test_lookup3_matches_the_reference_values_and_hdf5s_own_checksum(tmp_path):
    # the self-test values of Bob Jenkins' lookup3.c (driver5)
    assert lookup3(b"") == 0xDEADBEEF
    assert lookup3(b"Four score and seven years ago") == 0x17770551
    assert lookup3(b"Four score and seven years ago", 1) == 0xCD628161
    path = tmp_path / "fresh.h5"
    with h5py.File(path, "w", libver="latest") as f:
        f["x"] = np.arange(3)
    head = path.read_bytes()[:64]
    end = 12 + 4 * head[9]  # version 2/3 superblock: its checksum follows its fields
    assert lookup3(head[:end]) == int.from_bytes(head[end:end + 4], "little")


def test_clear_write_flags_lets_hdf5_open_a_killed_writers_file(killed_file):
    flags, truncated = superblock_state(killed_file)
    assert flags != 0 and not truncated
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(killed_file, "r+", libver="latest")
    assert clear_write_flags(killed_file) is True
    assert superblock_state(killed_file) == (0, False)
    with h5py.File(killed_file, "r+", libver="latest") as f:  # HDF5 accepts the new checksum
        np.testing.assert_array_equal(f["x"][...], np.ones(4))
    assert clear_write_flags(killed_file) is False  # nothing left to clear


def test_clearing_a_killed_writers_flags_moves_its_end_of_allocation_past_its_bytes(
        killed_file):
    """A killed SWMR writer's superblock may record an end of allocated space older than the
    bytes it wrote; a writer reopening the file must allocate after all of them."""
    head = killed_file.read_bytes()[:48]
    o = head[9]
    size = killed_file.stat().st_size
    assert clear_write_flags(killed_file, room=4096) is True
    head = killed_file.read_bytes()[:48]
    eoa = int.from_bytes(head[12 + 2 * o:12 + 3 * o], "little")
    assert eoa == size + 4096 == killed_file.stat().st_size  # extended: never "truncated"
    assert superblock_state(killed_file) == (0, False)
    with h5py.File(killed_file, "r+", libver="latest") as f:
        f["y"] = np.arange(100.0)  # allocated past the old bytes
        np.testing.assert_array_equal(f["x"][...], np.ones(4))
    with h5py.File(killed_file, "r") as f:
        np.testing.assert_array_equal(f["y"][...], np.arange(100.0))


def test_clear_write_flags_leaves_other_files_alone(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_bytes(b"not an HDF5 file at all" * 4)
    assert clear_write_flags(text) is False
    assert text.read_bytes() == b"not an HDF5 file at all" * 4


def test_a_closed_file_cut_short_is_seen_as_truncated(tmp_path):
    path = tmp_path / "cut.h5"
    with h5py.File(path, "w", libver="latest") as f:
        f["x"] = np.arange(10_000)
    assert superblock_state(path) == (0, False)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert superblock_state(path) == (0, True)


def test_a_resume_writes_the_frame_in_flight_again_in_place(tmp_path):
    """A writer killed after some rows of a frame were stored, before it counted: the resume
    writes that frame again over them, nothing cut, and the file is the uninterrupted one."""
    scene = loads_scene(small_scene_text(steps=6))  # 4 frames
    reference, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    run_scene(scene, reference)
    run_scene(scene, out)
    with h5py.File(out, "r+", libver="latest") as f:  # frame 3 stored but no longer counted
        layout.set_frame_count(f, 3)
        for dataset, rows in layout.growing_datasets(f, 216)[:3]:
            dataset[-rows:] = dataset[-rows:] * 0 + 7  # and half of its rows spoiled
        f["pbf"].attrs.modify("status", layout.fixed_text("running", layout.STATUS_LEN))
        f["pbf"].attrs.modify("writer_pid", np.int64(2 ** 22 + 1))  # a pid that is not running
    summary = run_scene(scene, out, resume=True)
    assert summary.frames == 4
    assert_same_datasets(reference, out)


CRASHES_IN_A_CHILD = """
import ctypes, os, signal, sys, threading, time
sys.path.append(sys.argv[1])
def no_fork():
    raise AssertionError("isolated() forked")
os.fork = no_fork  # (and -W error: CPython's fork-with-threads DeprecationWarning fails too)
# a native thread, which threading does not see (CUDA's, Numba's, a BLAS library's are such)
libc = ctypes.CDLL(None, use_errno=True)
thread = ctypes.c_ulong()
sleep = ctypes.cast(libc.sleep, ctypes.c_void_p)
assert libc.pthread_create(ctypes.byref(thread), None, sleep, ctypes.c_void_p(60)) == 0
assert threading.active_count() == 1 and len(os.listdir("/proc/self/task")) >= 2
from pbfcli.trajectory.repair import IsolationFailed, isolated
from tests import isolation_work as work
pid, in_helper = isolated(work.where)
assert pid != os.getpid() and in_helper  # it ran in a helper
assert isolated(work.where)[0] == pid  # the same helper, kept
assert isolated(work.big, 3_000_000)["big"] == b"x" * 3_000_000
try:
    isolated(work.divide, 1, 0)
except ZeroDivisionError:
    pass  # what the work raised, raised here
else:
    raise AssertionError("the helper's error was lost")
try:
    isolated(work.crash)
except IsolationFailed as exc:
    assert exc.signal_number == signal.SIGSEGV and "SIGSEGV" in str(exc), exc
else:
    raise AssertionError("the crash was not reported")
assert isolated(work.where)[0] not in (pid, os.getpid())  # a new helper after the crash
start = time.monotonic()
try:
    isolated(work.hang, 30, stall=0.5)
except IsolationFailed as exc:
    assert "no progress" in str(exc) and time.monotonic() - start < 10, exc
else:
    raise AssertionError("the hang was not stopped")
assert isolated(work.steady, 8, 0.15, stall=0.5) == "done"  # slow but alive: not stopped
os.chdir(sys.argv[2])
os.environ["PBF_TEST_VALUE"] = "seen"
assert isolated(work.current_folder_and, "PBF_TEST_VALUE") == (os.getcwd(), "seen")
print("survived", flush=True)
"""


def test_a_crash_or_hang_of_the_hdf5_library_is_taken_by_a_helper_never_a_fork(tmp_path):
    """With a native thread running (invisible to threading) and fork's DeprecationWarning an
    error: the work runs in a fresh interpreter, crashes and hangs are reported."""
    proc = subprocess.run([sys.executable, "-W", "error", "-c", CRASHES_IN_A_CHILD, str(REPO),
                           str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "survived", proc.stderr


def test_isolated_work_runs_in_a_helper_while_other_threads_run():
    from tests import isolation_work

    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        pid, in_helper = isolated(isolation_work.where)
        assert pid != os.getpid() and in_helper
    finally:
        release.set()
        other.join()
    assert IsolationFailed("x").signal_number is None


def test_writer_alive_tells_live_gone_and_zombie_writers_apart():
    here = socket.gethostname()
    assert writer_alive({"writer_pid": os.getpid(), "writer_host": here})
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert not writer_alive({"writer_pid": child.pid, "writer_host": here})  # reaped: gone
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        os.waitid(os.P_PID, zombie.pid, os.WEXITED | os.WNOWAIT)  # exited, not yet reaped
        assert not writer_alive({"writer_pid": zombie.pid, "writer_host": here})
    finally:
        zombie.wait()
    elsewhere = {"writer_pid": 1, "writer_host": "another-node"}
    assert writer_alive(elsewhere) and not writer_alive(elsewhere, elsewhere=False)
