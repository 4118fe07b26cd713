"""Every moment a run writes its file is a moment it can be killed at, or its disk can fail.

tests/io_faults.c, preloaded, SIGKILLs `pbf run` at its n-th write to the trajectory (or makes
every write from the n-th on fail with EIO): at creation, in the first frame, mid-run, at close,
and in a `--resume`'s repair and reopening of the file. Each time the file must be one that
`pbf info` reads and `--resume` completes to the very file an uninterrupted run writes (or, with
no complete frame on disk, no file at all, which `--resume` starts afresh). A file deleted or
replaced under a run stops it, exit 1. Where no C compiler or LD_PRELOAD is, these skip.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from pbfcli import load_scene, run_scene
from pbfcli.info import trajectory_info
from tests.conftest import (assert_same_datasets, frames_now, pbf_process, small_scene_text)

CC = shutil.which("cc") or shutil.which("gcc")
FRAMES = 4  # 6 steps, a frame every 2: small, so that a sweep of the writes stays quick


@pytest.fixture(scope="module")
def faults(tmp_path_factory):
    """The preload library of tests/io_faults.c."""
    if CC is None or not sys.platform.startswith("linux"):
        pytest.skip("needs a C compiler and LD_PRELOAD (Linux)")
    lib = tmp_path_factory.mktemp("faults") / "io_faults.so"
    source = os.path.join(os.path.dirname(__file__), "io_faults.c")
    build = subprocess.run([CC, "-shared", "-fPIC", "-O2", "-o", str(lib), source, "-ldl"],
                           capture_output=True, text=True)
    if build.returncode != 0:
        pytest.skip(f"cannot build the fault library: {build.stderr.strip()[:200]}")
    return lib


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "short.toml"
    path.write_text(small_scene_text(steps=6))
    return path


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    run_scene(load_scene(scene), out)
    return out


def pbf(*args, faults=None, fault=None, at=None, count=None):
    """`pbf ARGS` run to its end: (exit status, stderr)."""
    env = dict(os.environ)
    if faults is not None:
        env["LD_PRELOAD"] = str(faults)
        if fault:
            env.update(PBF_FAULT=fault, PBF_FAULT_AT=str(at))
        if count:
            env["PBF_FAULT_COUNT"] = str(count)
    proc = pbf_process(*args, env=env)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


@pytest.fixture(scope="module")
def writes(faults, scene, tmp_path_factory):
    """How many writes to its file a whole run makes, and a --resume of its last frame."""
    folder = tmp_path_factory.mktemp("count")
    out, count = folder / "counted.h5", folder / "count.txt"
    assert pbf("run", scene, "-o", out, "-q", faults=faults, count=count)[0] == 0
    run = int(count.read_text())
    assert pbf("run", scene, "-o", folder / "cut.h5", "-q", faults=faults, fault="kill",
               at=run - 30)[0] == -signal.SIGKILL
    assert pbf("run", "--resume", scene, "-o", folder / "cut.h5", "-q", faults=faults,
               count=count)[0] == 0
    return run, int(count.read_text())


def check_resumes(out, scene, reference):
    """The file a fault left: readable, every frame verified (or absent: no frame was
    complete), and a resume makes it the uninterrupted run's file (in this process: the
    resume's own kill windows are tested through real processes above)."""
    if out.exists():
        info = trajectory_info(out)
        assert info["frames_verified"] == info["frames"] and not info["damaged"], info
    run_scene(load_scene(scene), out, resume=True)
    assert_same_datasets(reference, out)
    assert not list(out.parent.glob(f".{out.name}.*")), "a lock or partial file left behind"


def test_a_kill_at_any_write_leaves_a_file_that_resumes(faults, scene, reference, writes,
                                                       tmp_path):
    total, _ = writes
    # creation, the layout, the first frame (placed at its path after it), mid-run, the close
    for at in sorted({1, total // 8, total // 3, 3 * total // 4, total}):
        out = tmp_path / f"kill{at}.h5"
        code, err = pbf("run", scene, "-o", out, "-q", faults=faults, fault="kill", at=at)
        assert code == -signal.SIGKILL, (at, err)
        check_resumes(out, scene, reference)


def test_a_kill_while_a_resume_repairs_and_reopens_the_file_resumes_again(
        faults, scene, reference, writes, tmp_path):
    total, resume_writes = writes
    # its first writes clear the killed writer's flags and reopen the file; then the frames
    for at in sorted({1, 2, 5, resume_writes // 2}):
        out = tmp_path / f"resumed{at}.h5"
        assert pbf("run", scene, "-o", out, "-q", faults=faults, fault="kill",
                   at=total - 30)[0] == -signal.SIGKILL
        code, err = pbf("run", "--resume", scene, "-o", out, "-q", faults=faults,
                        fault="kill", at=at)
        assert code == -signal.SIGKILL, (at, err)
        check_resumes(out, scene, reference)


def test_a_disk_that_fails_every_write_is_one_line_and_the_frames_resume(
        faults, scene, reference, writes, tmp_path):
    total, resume_writes = writes
    for label, at in (("creating", 1), ("a frame", 3 * total // 4), ("closing", total - 1)):
        out = tmp_path / f"eio{at}.h5"
        code, err = pbf("run", scene, "-o", out, "-q", faults=faults, fault="eio", at=at)
        lines = err.strip().splitlines()
        assert code == 1 and len(lines) == 1 and "Input/output error" in lines[0], (label, err)
        check_resumes(out, scene, reference)
    out = tmp_path / "eio_resume.h5"  # and a resume whose disk fails while it reopens the file
    assert pbf("run", scene, "-o", out, "-q", faults=faults, fault="kill",
               at=total - 30)[0] == -signal.SIGKILL
    code, err = pbf("run", "--resume", scene, "-o", out, "-q", faults=faults, fault="eio", at=2)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    check_resumes(out, scene, reference)


@pytest.mark.parametrize("how", ["deleted", "replaced"])
def test_an_output_deleted_or_replaced_mid_run_stops_it(how, tmp_path):
    scene = tmp_path / "long.toml"
    scene.write_text(small_scene_text(steps=4000))
    out = tmp_path / "out.h5"
    proc = pbf_process("run", scene, "-o", out)  # (its summary would say "wrote ...")
    try:
        deadline = time.monotonic() + 60
        while frames_now(out) < 3:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.01)
        if how == "deleted":
            out.unlink()
        else:
            other = tmp_path / "other.h5"
            other.write_bytes(b"someone else's file")
            os.replace(other, out)
        printed, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    lines = [line for line in err.strip().splitlines() if line.startswith("pbf:")]
    assert proc.returncode == 1 and len(lines) == 1, err
    assert f"was {how if how == 'deleted' else 'replaced by another file'}" in lines[0], err
    assert "wrote" not in printed
    if how == "replaced":
        assert out.read_bytes() == b"someone else's file"  # left alone
    else:
        assert not out.exists()
    assert not list(tmp_path.glob(".out.h5.*"))
