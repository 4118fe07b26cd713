"""One writer per file: a run holds its output's lock for its whole life, and a second run
against that file (with --overwrite, --resume or neither) is refused, exit 2, naming the first."""

from __future__ import annotations

import time

import pytest

from pbfcli import load_scene, run_scene
from pbfcli.errors import InputError
from pbfcli.info import trajectory_info
from pbfcli.trajectory import OutputLock, lock_path
from tests.conftest import (assert_one_line_error, assert_same_datasets, frames_now,
                            pbf_process, small_scene_text)


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "long.toml"
    path.write_text(small_scene_text(steps=600))  # 301 frames: seconds of writing
    return path


def live_run(scene, out):
    proc = pbf_process("run", scene, "-o", out, "-q")
    deadline = time.monotonic() + 60
    while frames_now(out) < 3:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.01)
    return proc


def test_a_live_writer_s_file_is_refused_to_a_second_run(cli, scene, tmp_path):
    out = tmp_path / "out.h5"
    writer = live_run(scene, out)
    try:
        for extra in (["--overwrite"], ["--resume"], []):
            result = cli("run", scene, "-o", out, "-q", *extra)
            err = assert_one_line_error(result, code=2)
            if extra:  # (without either, the file's existence is refused first)
                assert "still going" in err and f"pid {writer.pid}" in err, err
        assert writer.poll() is None  # the live run goes on, untouched
    finally:
        writer.kill()
        writer.communicate(timeout=30)
    assert cli("run", "--resume", scene, "-o", out, "-q").exit_code == 0  # its lock died too
    reference = tmp_path / "ref.h5"
    run_scene(load_scene(scene), reference)
    assert_same_datasets(reference, out)
    assert not lock_path(out).exists()  # removed at a clean end


def test_two_runs_started_together_one_runs_the_other_is_refused(scene, tmp_path):
    out = tmp_path / "out.h5"
    procs = [pbf_process("run", scene, "-o", out, "-q", "--overwrite") for _ in range(2)]
    results = [(p.wait(timeout=240), p.communicate()[1]) for p in procs]
    assert sorted(code for code, _ in results) == [0, 2], results
    refused = next(err for code, err in results if code == 2).strip()
    assert len(refused.splitlines()) == 1 and "still going" in refused, refused
    assert trajectory_info(out)["state"] == "complete"


def test_a_stale_lock_file_is_taken_over(tmp_path):
    out = tmp_path / "out.h5"
    lock_path(out).write_text("pid 1 on a-host-long-gone\n")  # left by a killed run
    with OutputLock(out) as held:
        assert lock_path(out).read_text().startswith("pid ")
        with pytest.raises(InputError, match="still going"):
            OutputLock(out).acquire()  # this process holds it: another try is refused
        assert held.fd is not None
    assert not lock_path(out).exists()


@pytest.mark.parametrize("plant", ["symlink-to-a-file", "dangling-symlink", "hard-link",
                                   "fifo"])
def test_a_lock_file_planted_as_a_link_is_refused_never_written_through(tmp_path, plant):
    import os

    out, away = tmp_path / "out.h5", tmp_path / "away"
    away.mkdir()
    target = away / "target"
    target.write_bytes(b"keep me")
    sidecar = lock_path(out)
    if plant == "symlink-to-a-file":
        sidecar.symlink_to(target)
    elif plant == "dangling-symlink":
        sidecar.symlink_to(away / "absent")
    elif plant == "hard-link":
        os.link(target, sidecar)
    else:
        os.mkfifo(sidecar)
    with pytest.raises(InputError, match="lock file") as refused:
        OutputLock(out).acquire()
    assert len(str(refused.value).splitlines()) == 1
    assert sorted(p.name for p in away.iterdir()) == ["target"]
    assert target.read_bytes() == b"keep me"
