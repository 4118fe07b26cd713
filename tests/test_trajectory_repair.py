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
from pbfcli.trajectory.repair import (clear_write_flags, cut_to_complete_frames,
                                      hdf5_crash_signal, lookup3, superblock_state,
                                      writer_alive)
from tests.conftest import REPO, small_scene_text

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


def test_cut_to_complete_frames_drops_the_frame_in_flight(tmp_path):
    out = tmp_path / "run.h5"
    summary = run_scene(loads_scene(small_scene_text(steps=6)), out)
    frames, n = summary.frames, summary.n_particles
    with h5py.File(out, "r+", libver="latest") as f:  # a frame half appended, never counted
        for dataset, rows in layout.growing_datasets(f, n)[:3]:
            layout.append_rows(dataset, dataset[-rows:])
    cut_to_complete_frames(out, frames - 1, n)
    with h5py.File(out, "r") as f:
        for dataset, rows in layout.growing_datasets(f, n):
            assert dataset.shape[0] == (frames - 1) * rows, dataset.name
        assert int(f[layout.PBF][layout.FRAMES_COMPLETE][()]) == frames - 1
        assert int(f[layout.STEPS].attrs["NSteps"]) == frames - 1


CRASHES_IN_A_CHILD = """
import os, signal, threading
from pbfcli.trajectory.repair import hdf5_crash_signal
assert threading.active_count() == 1
assert hdf5_crash_signal(lambda: None) is None
assert hdf5_crash_signal(lambda: 1 / 0) is None  # a Python error: the caller repeats and sees it
assert hdf5_crash_signal(lambda: os.kill(os.getpid(), signal.SIGSEGV)) == signal.SIGSEGV
print("survived", flush=True)
"""


def test_a_crash_of_the_hdf5_library_is_taken_by_a_child():
    # a fresh interpreter: the tests before this one may have left threads in this process
    proc = subprocess.run([sys.executable, "-c", CRASHES_IN_A_CHILD], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "survived", proc.stderr


def test_no_fork_while_other_threads_run():
    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        ran = []
        assert hdf5_crash_signal(lambda: ran.append(os.getpid())) is None
        assert ran == []  # left to the caller, which runs it itself
    finally:
        release.set()
        other.join()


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
