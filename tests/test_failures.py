"""Failures mid-run: a write error or full disk, a NaN or runaway velocity, out of memory. Each
stops the run with one line naming the step and the likely cause, exit 1, every complete frame
kept and readable, the file marked interrupted (and resumable)."""

from __future__ import annotations

import errno
import resource
import signal
import subprocess
import sys

import numpy as np
import pytest

import pbfcli.trajectory.layout as layout_module
from pbfcli import Simulation, Trajectory
from pbfcli.info import trajectory_info
from tests.conftest import (CONFIGS, REPO, assert_one_line_error, assert_same_datasets,
                            frames_now, pbf_process, small_scene_text)
from tests.test_kill_windows import faults, pbf  # noqa: F401 (the fault library's fixture)


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "block.toml"
    path.write_text(small_scene_text(steps=40))  # 21 frames
    return path


def one_line_failure(result, *needles, code=1):
    return assert_one_line_error(result, *needles, code=code)


def check_kept(path, frames):
    with Trajectory(path) as traj:
        assert traj.n_frames == frames
        assert traj.status == "interrupted"
        for k in range(frames):
            assert np.isfinite(traj.positions(k)).all()
            assert np.isfinite(traj.field("velocity", k)).all()
    info = trajectory_info(path)
    assert info["state"] == "interrupted" and info["interrupted_at_frame"] == frames
    assert info["resumable"] == (frames > 0)
    return info


def test_write_error_keeps_every_complete_frame(cli, scene, tmp_path, monkeypatch):
    real_put, calls = layout_module.put_rows, {"n": 0}

    def failing_put(dataset, start, rows):  # frame 7 dies half written
        if dataset.name == "/VTKHDF/Steps/PointOffsets" and start == 7:
            raise OSError(errno.ENOSPC, "No space left on device")
        calls["n"] += 1
        return real_put(dataset, start, rows)

    monkeypatch.setattr(layout_module, "put_rows", failing_put)
    out = tmp_path / "out.h5"
    err = one_line_failure(cli("run", scene, "-o", out, "-q"), "step 14", "writing frame 7",
                           "No space left on device", "disk is full")
    info = check_kept(out, 7)
    assert "No space left" in info["message"]
    monkeypatch.setattr(layout_module, "put_rows", real_put)
    assert cli("run", "--resume", scene, "-o", out, "-q").exit_code == 0  # and it resumes
    ref = tmp_path / "ref.h5"
    assert cli("run", scene, "-o", ref, "-q").exit_code == 0
    assert_same_datasets(ref, out)
    assert err


def _small_file_system(limit):
    def preexec():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # get EFBIG instead of being killed
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_a_file_system_too_small_keeps_every_complete_frame(scene, tmp_path):
    out = tmp_path / "out.h5"
    proc = subprocess.run([sys.executable, "-m", "pbfcli.cli", "run", scene, "-o", out, "-q"],
                          cwd=REPO, capture_output=True, text=True, timeout=120,
                          preexec_fn=_small_file_system(300_000))
    assert proc.returncode == 1, proc.stderr
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "step" in err and "writing frame" in err and "File too large" in err, err
    # the frame that would pass the limit is refused before HDF5 writes any of it: the file is
    # closed cleanly, every complete frame verifies, and a run with room resumes it
    info = trajectory_info(out)
    assert 0 < info["frames"] == info["frames_verified"] < 21 and info["resumable"], info
    proc = subprocess.run([sys.executable, "-m", "pbfcli.cli", "run", "--resume", scene, "-o",
                           out, "-q"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    reference = tmp_path / "ref.h5"
    proc = subprocess.run([sys.executable, "-m", "pbfcli.cli", "run", scene, "-o", reference,
                           "-q"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert_same_datasets(reference, out)


def _poison(monkeypatch, at_frame: int, value: float):
    real = Simulation.advance_frame

    def advance_frame(self):
        real(self)
        if self.step_count >= at_frame * self.params.steps_per_frame:
            x, v = self.state()
            v = v.copy()
            v[3] = value
            self.backend.set_state(x, v)

    monkeypatch.setattr(Simulation, "advance_frame", advance_frame)


def test_forced_nan_stops_with_its_message(cli, scene, tmp_path, monkeypatch):
    _poison(monkeypatch, 5, np.nan)
    out = tmp_path / "out.h5"
    one_line_failure(cli("run", scene, "-o", out, "-q"), "step 10", "NaN", "dt", "relaxation",
                     "5 complete frames are kept")
    check_kept(out, 5)


def test_runaway_velocity_stops_with_its_message(cli, scene, tmp_path, monkeypatch):
    _poison(monkeypatch, 3, 1e6)
    out = tmp_path / "out.h5"
    one_line_failure(cli("run", scene, "-o", out, "-q"), "step 6", "runaway velocity", "dt",
                     "relaxation")
    check_kept(out, 3)


class OutOfMemoryError(MemoryError):
    """Like cupy.cuda.memory.OutOfMemoryError, a MemoryError."""


def test_gpu_out_of_memory_mid_run_is_one_line(cli, scene, tmp_path, monkeypatch):
    real = Simulation.advance_frame

    def advance_frame(self):
        if self.step_count >= 8:
            raise OutOfMemoryError("Out of memory allocating 1,073,741,824 bytes "
                                   "(allocated so far: 80,000,000,000 bytes).")
        real(self)

    monkeypatch.setattr(Simulation, "advance_frame", advance_frame)
    out = tmp_path / "out.h5"
    one_line_failure(cli("run", scene, "-o", out, "-q"), "step 8", "out of memory",
                     "fluid.spacing")
    check_kept(out, 5)


def test_cuda_allocation_error_text_counts_as_out_of_memory(cli, scene, tmp_path,
                                                            monkeypatch):
    class CUDARuntimeError(RuntimeError):
        pass

    def advance_frame(self):
        raise CUDARuntimeError("cudaErrorMemoryAllocation: out of memory")

    monkeypatch.setattr(Simulation, "advance_frame", advance_frame)
    out = tmp_path / "out.h5"
    one_line_failure(cli("run", scene, "-o", out, "-q"), "step 0", "out of memory")
    check_kept(out, 1)


def test_out_of_memory_at_setup_writes_nothing(cli, scene, tmp_path, monkeypatch):
    def init(self, *args, **kwargs):
        raise OutOfMemoryError("Out of memory allocating 9 GiB")

    monkeypatch.setattr(Simulation, "__init__", init)
    out = tmp_path / "out.h5"
    one_line_failure(cli("run", scene, "-o", out, "-q"), "out of memory")
    assert not out.exists()


def test_sigterm_marks_the_file_interrupted(tmp_path):
    import time
    scene = tmp_path / "long.toml"
    scene.write_text(small_scene_text(steps=4000))
    out = tmp_path / "out.h5"
    proc = pbf_process("run", scene, "-o", out, "-q")
    deadline = time.monotonic() + 60
    while frames_now(out) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    # Interpreter shutdown after SIGTERM may add an "Exception ignored in ..." warning of its
    # own under load (seen in CI); pbf itself must say exactly one line.
    ours = [line for line in err.strip().splitlines() if line.startswith("pbf:")]
    assert len(ours) == 1 and "interrupted (SIGTERM); complete frames are kept" in ours[0], err
    with Trajectory(out) as traj:
        assert traj.status == "interrupted" and traj.n_frames >= 3
        assert traj.attrs["message"].strip() == "interrupted (SIGTERM)"


def test_a_real_full_disk_counts_only_frames_that_reached_it(tmp_path):
    """On a tiny tmpfs HDF5 went on flushing while new chunks never reached the disk; pbf
    checks the free space before each frame, so every counted frame holds real data."""
    import shutil
    import subprocess
    import sys

    import h5py
    import numpy as np

    mount = tmp_path / "tiny"
    mount.mkdir()
    if shutil.which("mount") is None or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(mount)],
            capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        out = mount / "o.h5"
        run = subprocess.run([sys.executable, "-m", "pbfcli.cli", "run",
                              str(CONFIGS / "dam_break.toml"), "-o", str(out), "-q",
                              "--set", "fluid.spacing=0.05", "--set", "simulation.backend=cpu"],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 1, run.stderr
        ours = [line for line in run.stderr.splitlines() if line.startswith("pbf:")]
        assert len(ours) == 1 and "disk is full" in ours[0], run.stderr
        with h5py.File(out, "r", swmr=True) as f:
            frames = int(f["pbf/frames_complete"][()])
            n = int(f["pbf"].attrs["n_particles"])
            points = f["VTKHDF/Points"][: frames * n]
            assert frames >= 1
            assert not np.any(np.all(points.reshape(frames, n, 3) == 0, axis=(1, 2)))
            assert f["pbf"].attrs["status"].decode().strip("\x00 ") == "interrupted"
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


def test_a_file_system_shut_down_at_any_moment_of_a_frame_is_one_line_and_no_crash(
        faults, tmp_path):  # noqa: F811 (the fixture imported above)
    """Every read, write and sync of the trajectory fails with EIO from some moment on (as on
    an ext4 file system shut down under the run): wherever in a frame's writes that moment
    falls (its data, its count, between frames), the run exits 1 with one line, by no signal,
    and every frame it counted reads back as the run wrote it."""
    def scene(steps):
        path = tmp_path / f"s{steps}.toml"
        path.write_text(small_scene_text(steps=steps))  # a frame every 2 steps
        return path

    def run(steps, out, **fault):
        return pbf("run", scene(steps), "-o", out, "-q", "--set", "simulation.backend=numpy",
                   faults=faults, **fault)

    writes = {}
    for steps in (2, 4):  # 2 frames, 3 frames: one frame's writes are their difference
        count = tmp_path / f"count{steps}.txt"
        assert run(steps, tmp_path / f"ref{steps}.h5", count=count)[0] == 0
        writes[steps] = int(count.read_text())
    per_frame = writes[4] - writes[2]
    assert per_frame > 4
    with Trajectory(tmp_path / "ref4.h5") as ref:
        expected = [ref.positions(k) for k in range(ref.n_frames)]
    # moments a quarter of a frame's writes apart, over one frame's worth of writes that ends
    # where a 2-frame run's close begins: the middle frame's data, its count, and what follows
    for at in range(writes[2] - per_frame, writes[2], -(-per_frame // 4)):
        out = tmp_path / f"shut{at}.h5"
        code, err = run(4, out, fault="shutdown", at=at)
        lines = err.strip().splitlines()
        assert code == 1, (at, code, err)  # not -11 nor 139 (SIGSEGV)
        assert len(lines) == 1 and lines[0].startswith("pbf: error:") and \
            "Input/output error" in lines[0], (at, err)
        if not out.exists():  # no frame reached the path
            continue
        info = trajectory_info(out)
        assert info["frames_verified"] == info["frames"] >= 1 and not info["damaged"], info
        with Trajectory(out) as traj:
            for k in range(traj.n_frames):
                np.testing.assert_array_equal(traj.positions(k), expected[k])
