"""Kill a real `pbf run` with SIGKILL at random points, `--resume` it, and get the very file an
uninterrupted run writes (every dataset identical)."""

from __future__ import annotations

import os
import random
import shutil
import time

import h5py
import numpy as np
import pytest

from pbfcli import Trajectory
from pbfcli.backends import gpu_available
from pbfcli.info import trajectory_info
from pbfcli.trajectory import layout
from tests.conftest import (assert_same_datasets, datasets, frames_now, pbf_process,
                            small_scene_text, wait_for_frames)
from tests.host_device import GXX

GPU_OK, GPU_WHY = gpu_available()
EMULATED = "tests.host_device"  # `pbf` with the GPU backend's kernels built for the host
STEPS = 300  # 151 frames of 216 particles: about a second of writing


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "block.toml"
    path.write_text(small_scene_text(steps=STEPS))
    return path


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    proc = pbf_process("run", scene, "-o", out, "-q")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return out


def kill_at(scene, out, after_frames: int, jitter: float, module: str = "pbfcli.cli") -> int:
    """Start a run, SIGKILL it once a reader sees ``after_frames`` frames (+ jitter seconds)."""
    proc = pbf_process("run", scene, "-o", out, "-q", module=module)
    if after_frames >= 0:
        wait_for_frames(proc, out, after_frames)
    time.sleep(jitter)
    proc.kill()  # SIGKILL
    proc.communicate(timeout=30)
    return frames_now(out)


def kill_and_resume_everywhere(scene, reference, tmp_path, kills: int, seed: int = 20261214,
                               steps: int = STEPS, module: str = "pbfcli.cli"):
    """SIGKILL a run of ``steps`` steps once before its first frame and at ``kills`` random
    frames; resume each and compare every dataset with the uninterrupted ``reference``."""
    rng = random.Random(seed)
    frames = steps // 2 + 1
    # One kill before the file has a frame (mostly before it exists), then one at a random
    # frame in the first half of each of ``kills`` equal windows of the run: a busy machine's
    # reader sees the writer some frames late, and kills this far apart stay distinct.
    window = (frames - 10) / kills
    points = [(-1, 0.3)] + [(int(window * (j + rng.uniform(0, 0.5))), rng.uniform(0, 0.02))
                            for j in range(kills)]
    seen = []
    for i, (after, jitter) in enumerate(points):
        out = tmp_path / f"killed{i}.h5"
        left = kill_at(scene, out, after, jitter, module)
        if left == frames:  # the run finished before the kill landed (a fast GPU run can)
            continue
        seen.append(left)
        if left > 0:
            info = trajectory_info(out)
            assert info["state"] == "interrupted" and info["resumable"], info
            assert info["frames"] == left
            with Trajectory(out) as traj:  # every complete frame reads back
                for k in range(traj.n_frames):
                    assert traj.positions(k).shape == (traj.n_particles, 3)
        proc = pbf_process("run", "--resume", scene, "-o", out, "-q", module=module)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        assert_same_datasets(reference, out)
        with Trajectory(out) as traj:
            assert traj.status == "complete" and traj.n_frames == frames
    return seen


def test_kill_anywhere_then_resume_gives_the_uninterrupted_file(scene, reference, tmp_path):
    seen = kill_and_resume_everywhere(scene, reference, tmp_path, kills=6)
    assert len({s for s in seen if s > 0}) >= 5, seen  # at least 5 distinct kill points


@pytest.mark.gpu
@pytest.mark.skipif(not GPU_OK, reason=f"no GPU: {GPU_WHY}")
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_gpu_kill_anywhere_then_resume_gives_the_uninterrupted_file(precision, tmp_path):
    """The GPU backend is deterministic too (stable sort, no float atomics), so a resumed GPU run
    is bit for bit the uninterrupted one."""
    steps = 4 * STEPS  # a GPU writes frames faster: a longer run, so that kills land mid-run
    scene = tmp_path / "gpu.toml"
    scene.write_text(small_scene_text(steps=steps, precision=precision,
                                      changes={"simulation.backend": "gpu"}))
    reference = tmp_path / "ref.h5"
    proc = pbf_process("run", scene, "-o", reference, "-q")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    with h5py.File(reference, "r") as f:
        assert f["pbf"].attrs["backend"] == "gpu"
    seen = kill_and_resume_everywhere(scene, reference, tmp_path, kills=5, seed=7, steps=steps)
    assert len({s for s in seen if s > 0}) >= 3, seen


@pytest.mark.slow
@pytest.mark.skipif(GXX is None, reason="no g++ to build the kernels for the host")
def test_emulated_gpu_kill_anywhere_then_resume_gives_the_uninterrupted_file(tmp_path):
    """The same on the GPU backend's code with its kernels built for the host
    (tests/host_device.py): its set_state, sorting and graphs resume bit for bit, where no GPU
    is."""
    scene = tmp_path / "gpu.toml"
    scene.write_text(small_scene_text(steps=STEPS, changes={"simulation.backend": "gpu"}))
    reference = tmp_path / "ref.h5"
    proc = pbf_process("run", scene, "-o", reference, "-q", module=EMULATED)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    with h5py.File(reference, "r") as f:
        assert f["pbf"].attrs["backend"] == "gpu"
    seen = kill_and_resume_everywhere(scene, reference, tmp_path, kills=5, seed=11,
                                      module=EMULATED)
    assert len({s for s in seen if s > 0}) >= 3, seen


WARM_SOLVER = {"simulation.solver.warm_start": True, "simulation.solver.chebyshev": True}


def warm_started_reference(tmp_path, backend: str, module: str = "pbfcli.cli",
                           steps: int = STEPS):
    """A scene whose solver carries its summed lambda from step to step (warm start), and its
    uninterrupted run."""
    scene = tmp_path / "warm.toml"
    scene.write_text(small_scene_text(steps=steps,
                                      changes={"simulation.backend": backend, **WARM_SOLVER}))
    reference = tmp_path / "ref.h5"
    proc = pbf_process("run", scene, "-o", reference, "-q", module=module)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    with h5py.File(reference, "r") as f:
        assert "lambda_sum_0" in f["pbf/resume"]
    return scene, reference


def test_a_warm_started_solve_resumes_bit_for_bit(tmp_path):
    """The summed lambda a warm start hands to the next step is saved with each frame."""
    scene, reference = warm_started_reference(tmp_path, "cpu")
    seen = kill_and_resume_everywhere(scene, reference, tmp_path, kills=3, seed=5)
    assert any(s > 0 for s in seen), seen


@pytest.mark.slow
@pytest.mark.skipif(GXX is None, reason="no g++ to build the kernels for the host")
def test_emulated_gpu_warm_started_solve_resumes_bit_for_bit(tmp_path):
    scene, reference = warm_started_reference(tmp_path, "gpu", EMULATED)
    seen = kill_and_resume_everywhere(scene, reference, tmp_path, kills=2, seed=3,
                                      module=EMULATED)
    assert any(s > 0 for s in seen), seen


def killed_in_its_last_frame(source, out):
    """A copy of the complete trajectory ``source`` as a run killed while it wrote its last
    frame leaves it: that frame's rows stored but not counted, the status running, the writer
    gone. A resume continues from the saved state of the frame before it."""
    shutil.copy2(source, out)
    with h5py.File(out, "r+", libver="latest") as f:
        layout.set_frame_count(f, layout.frames_counted(f) - 1)
        f["pbf"].attrs.modify("status", layout.fixed_text("running", layout.STATUS_LEN))
        f["pbf"].attrs.modify("writer_pid", np.int64(2 ** 22 + 1))  # above Linux's pid_max
    return out


def resume_of_the_last_frame_is_bit_for_bit(scene, reference, tmp_path, module="pbfcli.cli"):
    out = killed_in_its_last_frame(reference, tmp_path / "cut.h5")
    proc = pbf_process("run", "--resume", scene, "-o", out, "-q", module=module)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert_same_datasets(reference, out)


@pytest.mark.gpu
@pytest.mark.skipif(not GPU_OK, reason=f"no GPU: {GPU_WHY}")
def test_gpu_warm_started_solve_resumes_bit_for_bit(tmp_path):
    """Resumed from a saved frame, the summed lambda its warm start carries included, a GPU run
    writes what the uninterrupted one wrote, bit for bit. The frame is cut, not killed at a
    random point (test_gpu_kill_anywhere_... kills GPU runs): two runs of pbf, not nine."""
    scene, reference = warm_started_reference(tmp_path, "gpu")
    resume_of_the_last_frame_is_bit_for_bit(scene, reference, tmp_path)


def test_resume_twice_and_resume_of_a_complete_file(cli, scene, reference, tmp_path):
    out = tmp_path / "again.h5"
    kill_at(scene, out, 20, 0.0)
    kill_at_resume = pbf_process("run", "--resume", scene, "-o", out, "-q")
    while frames_now(out) < 60 and kill_at_resume.poll() is None:
        time.sleep(0.002)
    kill_at_resume.kill()
    kill_at_resume.communicate(timeout=30)
    result = cli("run", "--resume", scene, "-o", out, "-q")
    assert result.exit_code == 0, result.output
    assert_same_datasets(reference, out)
    result = cli("run", "--resume", scene, "-o", out, "-q")  # complete: nothing to do
    assert result.exit_code == 0, result.output
    assert_same_datasets(reference, out)


def test_resume_of_a_complete_file_leaves_it_as_it_is(cli, scene, reference, tmp_path):
    """Nothing to resume: not one byte of the file changes, nor its modification time (no
    resume counted, no writer recorded)."""
    out = tmp_path / "done.h5"
    shutil.copy2(reference, out)
    before, stat = out.read_bytes(), out.stat()
    result = cli("run", "--resume", scene, "-o", out, "-q")
    assert result.exit_code == 0, result.output
    assert "already complete" in result.stdout and "nothing to resume" in result.stdout
    assert out.read_bytes() == before and out.stat().st_mtime_ns == stat.st_mtime_ns
    assert trajectory_info(out)["resumed"] == 0


def test_resume_of_a_missing_file_says_it_starts_a_new_run(cli, tmp_path):
    """The batch-job idiom (always --resume) starts the first run, and says so in one line."""
    scene = tmp_path / "tiny.toml"
    scene.write_text(small_scene_text(steps=2))
    out = tmp_path / "new.h5"
    result = cli("run", "--resume", scene, "-o", out, "-q")
    assert result.exit_code == 0, result.output
    warning = (f"pbf: warning: --resume: {str(out)!r} does not exist; starting a new run")
    assert result.stderr.splitlines()[0] == warning, result.stderr
    with Trajectory(out) as traj:
        assert traj.status == "complete" and traj.n_frames == 2


def test_info_says_interrupted_and_resume_completes_it(cli, scene, reference, tmp_path):
    out = tmp_path / "cut.h5"
    left = kill_at(scene, out, 30, 0.0)
    assert left >= 30
    result = cli("info", out)
    assert result.exit_code == 0, result.output
    assert f"interrupted at frame {left}" in result.output
    assert "resumable" in result.output
    result = cli("run", "--resume", scene, "-o", out, "-q")
    assert result.exit_code == 0, result.output
    result = cli("info", out)
    assert "state        complete" in result.output
    assert_same_datasets(reference, out)


@pytest.mark.parametrize("override, key", [("simulation.dt=0.003", "simulation.dt"),
                                           ("fluid.spacing=0.06", "fluid.spacing")])
def test_resume_with_a_different_scene_is_refused(cli, scene, tmp_path, override, key):
    out = tmp_path / "cut.h5"
    kill_at(scene, out, 10, 0.0)
    before = datasets(out)
    result = cli("run", "--resume", scene, "-o", out, "-q", "--set", override)
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and "different scene" in err and key in err, err
    after = datasets(out)
    assert before.keys() == after.keys()
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_resume_of_something_else_is_refused(cli, scene, tmp_path):
    out = tmp_path / "other.h5"
    with h5py.File(out, "w") as f:
        f["x"] = np.arange(3)
    result = cli("run", "--resume", scene, "-o", out, "-q")
    assert result.exit_code == 2 and "not a pbf trajectory" in result.stderr, result.output
    result = cli("run", "--resume", "--overwrite", scene, "-o", out, "-q")
    assert result.exit_code == 2 and "exclude" in result.stderr, result.output


#: a sitecustomize that makes reading the resume point crash, in every interpreter that starts
#: with it on its path (the helper that checks the file too)
CRASHING_RESUME = """
import os, signal
from pbfcli.trajectory import Trajectory
Trajectory.resume_point = lambda *args, **kwargs: os.kill(os.getpid(), signal.SIGSEGV)
"""


def test_resume_of_a_file_that_crashes_hdf5_is_one_line_and_leaves_it(scene, tmp_path):
    """Once in eight CI runs, HDF5 crashed resuming a file killed mid-flush: that crash
    happens in a helper process, and the user gets a line, exit 2 and the file as it was."""
    out = tmp_path / "killed.h5"
    left = kill_at(scene, out, 20, 0.0)
    assert left > 0
    before = datasets(out)
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(CRASHING_RESUME)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), *filter(None, [os.environ.get("PYTHONPATH")])])}
    proc = pbf_process("run", "--resume", scene, "-o", out, "-q", env=env)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    message = err.strip()
    assert "\n" not in message and "damaged past repair" in message and "SIGSEGV" in message, \
        message
    after = datasets(out)
    assert after.keys() == before.keys()
    assert all(np.array_equal(after[k], before[k]) for k in before)


def test_resume_refuses_a_file_that_a_live_run_is_writing(scene, reference, tmp_path):
    out = tmp_path / "live.h5"
    writer = pbf_process("run", scene, "-o", out, "-q")
    try:
        if not wait_for_frames(writer, out, 5):
            pytest.skip("the run finished before a second one could ask to resume it")
        proc = pbf_process("run", "--resume", scene, "-o", out, "-q")
        _, err = proc.communicate(timeout=120)
        alive = writer.poll() is None
    finally:
        writer.kill()
        writer.communicate(timeout=30)
    if alive:
        assert proc.returncode == 2, err
        assert "still going" in err and f"pid {writer.pid}" in err, err
    proc = pbf_process("run", "--resume", scene, "-o", out, "-q")  # once it is gone, it resumes
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert_same_datasets(reference, out)


def test_resume_of_a_run_killed_on_another_host_goes_ahead(scene, reference, tmp_path):
    """A batch job killed on one node is resubmitted on another: its file still says running,
    from a host whose processes cannot be seen, and resuming it is the point."""
    from pbfcli.trajectory import clear_write_flags
    from pbfcli.trajectory.layout import HOST_LEN, fixed_text

    out = tmp_path / "moved.h5"
    assert kill_at(scene, out, 20, 0.0) > 0
    clear_write_flags(out)
    with h5py.File(out, "r+") as f:
        f["pbf"].attrs["writer_host"] = fixed_text("node-that-died", HOST_LEN)
    proc = pbf_process("run", "--resume", scene, "-o", out, "-q")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert_same_datasets(reference, out)
