"""The library has no process-wide side effects; the CLI owns the process (its hooks, SIGTERM,
its exit status) and gives back what it borrowed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import types

import pytest

from pbfcli import Trajectory, load_scene, loads_scene, run_scene
from pbfcli.info import trajectory_info
from pbfcli.cli import quiet_abandoned_file_errors
from tests.conftest import (REPO, assert_same_datasets, frames_now, pbf_process,
                            small_scene_text, wait_for_frames)

API_RUNS = r"""
import atexit, resource, signal, sys
import click, h5py, numpy, scipy, yaml  # what pbfcli imports: their effects are not its own
import multiprocessing.util, numba  # the cpu backend's Numba, and what its thread pool imports
numba.njit(lambda: None)  # a Numba function's weakref.finalize (Python's exit hook for them)


def hooks():
    return (sys.excepthook, sys.unraisablehook, signal.getsignal(signal.SIGTERM),
            signal.getsignal(signal.SIGINT), atexit._ncallbacks())


before = hooks()
import pbfcli
from pbfcli.errors import RunError
from pbfcli.trajectory import abandoned_files
assert hooks() == before, "importing pbfcli"
text = sys.argv[2]
during = []
advance_frame = pbfcli.Simulation.advance_frame
pbfcli.Simulation.advance_frame = lambda sim: (during.append(hooks()), advance_frame(sim))[1]
pbfcli.run_scene(pbfcli.loads_scene(text), sys.argv[1] + "/ok.h5")
assert during and all(seen == before for seen in during), "while run_scene runs"
assert hooks() == before, "after a run through run_scene"
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a full file system: EFBIG, not a kill
before = hooks()
resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))
try:
    pbfcli.run_scene(pbfcli.loads_scene(text), sys.argv[1] + "/full.h5")
except RunError as exc:
    assert "writing frame" in str(exc), exc
else:
    raise AssertionError("the run should have failed writing")
assert hooks() == before, "a run that gave up its file"
assert not abandoned_files(), "the frame past the limit is refused before HDF5 writes it"
print("unchanged", flush=True)
import os
os._exit(0)  # the owner's choice after an abandoned file, as `pbf` makes it
"""


def test_importing_pbfcli_and_run_scene_leave_the_process_hooks_alone(tmp_path):
    proc = subprocess.run([sys.executable, "-c", API_RUNS, str(tmp_path),
                           small_scene_text(steps=40)],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "unchanged", proc.stdout + proc.stderr


def test_the_cli_gives_back_the_hooks_and_sigterm_handler_it_sets(cli, tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=8))
    before = (sys.excepthook, sys.unraisablehook, signal.getsignal(signal.SIGTERM))
    assert cli("run", scene, "-o", tmp_path / "out.h5", "-q").exit_code == 0
    assert (sys.excepthook, sys.unraisablehook, signal.getsignal(signal.SIGTERM)) == before


class StopAfter:
    """A ``stop`` that is set after ``checks`` looks (run_scene looks once before its first
    frame, then twice per frame)."""

    def __init__(self, checks: int):
        self.checks = checks

    def is_set(self) -> bool:
        self.checks -= 1
        return self.checks < 0


def test_a_stop_ends_run_scene_like_ctrl_c_and_the_file_resumes(tmp_path):
    scene = loads_scene(small_scene_text(steps=20))  # 11 frames
    reference = tmp_path / "ref.h5"
    run_scene(scene, reference)
    out = tmp_path / "out.h5"
    with pytest.raises(KeyboardInterrupt):
        run_scene(scene, out, stop=StopAfter(1 + 2 * 4))
    with Trajectory(out) as traj:
        assert traj.status == "interrupted" and traj.n_frames == 5
    with pytest.raises(KeyboardInterrupt):  # asked to stop before it starts: nothing written
        run_scene(scene, tmp_path / "never.h5", stop=StopAfter(0))
    assert not (tmp_path / "never.h5").exists()
    summary = run_scene(scene, out, resume=True)
    assert summary.frames == 11
    assert_same_datasets(reference, out)


def test_sigterm_mid_run_is_exit_130_and_the_file_resumes(tmp_path):
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=300))  # 151 frames
    reference = tmp_path / "ref.h5"
    proc = pbf_process("run", scene, "-o", reference, "-q")
    assert proc.wait(timeout=120) == 0
    out = tmp_path / "out.h5"
    proc = pbf_process("run", scene, "-o", out, "-q")
    if not wait_for_frames(proc, out, 5):
        pytest.skip("the run finished before it could be stopped")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip() == "pbf: error: interrupted (SIGTERM); complete frames are kept", err
    with Trajectory(out) as traj:
        assert traj.status == "interrupted" and 5 <= traj.n_frames < 151
    proc = pbf_process("run", "--resume", scene, "-o", out, "-q")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert_same_datasets(reference, out)


def test_quiet_abandoned_file_errors_drops_only_h5pys_dealloc_reports(monkeypatch):
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda report: seen.append(str(report.exc_value)))
    monkeypatch.setattr(sys, "excepthook", lambda kind, value, tb: seen.append(str(value)))
    before = (sys.unraisablehook, sys.excepthook)
    dealloc = RuntimeError("Can't decrement id ref count (file write failed: errno = 28)")
    with quiet_abandoned_file_errors():
        sys.unraisablehook(types.SimpleNamespace(exc_value=dealloc))
        sys.excepthook(RuntimeError, dealloc, None)
        sys.unraisablehook(types.SimpleNamespace(exc_value=ValueError("something else")))
        sys.excepthook(KeyError, KeyError("a bug"), None)
    assert (sys.unraisablehook, sys.excepthook) == before
    assert seen == ["something else", "'a bug'"]


#: tempfile.TemporaryFile refused in every folder (``temporary_file``: the real one): no folder
#: Numba could cache in can be written, as with a read-only install and home
REFUSED = r"""
def refused(*args, dir=None, **kwargs):
    if dir is not None:
        raise PermissionError(13, "Permission denied (read-only for the test)", dir)
    return temporary_file(*args, **kwargs)
"""
#: the same, first in a child process
READ_ONLY_FOLDERS = ("import tempfile\ntemporary_file = tempfile.TemporaryFile\n" + REFUSED
                     + "tempfile.TemporaryFile = refused\n")


def test_the_cpu_backend_changes_no_setting_of_numbas_where_it_cannot_cache(tmp_path):
    """Importing the Numba backend leaves numba.config as it was, and with no cache folder it
    can write it still imports: its loops are then compiled in each process."""
    code = READ_ONLY_FOLDERS + r"""
import os
import numba
os.environ.pop("NUMBA_CACHE_DIR", None)
numba.config.CACHE_DIR = ""
from pbfcli.backends import cpu_backend
assert numba.config.CACHE_DIR == "", numba.config.CACHE_DIR
assert "NUMBA_CACHE_DIR" not in os.environ
assert cpu_backend._jit.keywords["cache"] is False
print("unchanged", flush=True)
"""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "unchanged", proc.stdout + proc.stderr


def test_pbf_points_numbas_cache_at_a_folder_it_can_write(cli, monkeypatch):
    """Where Numba cannot write its own cache folders, the pbf command (not the library) names
    one under the temporary folder, for itself and the processes it starts; where it can, or
    NUMBA_CACHE_DIR is given, pbf leaves the setting alone."""
    import tempfile

    import numba

    monkeypatch.setenv("NUMBA_CACHE_DIR", "")  # what pbf sets is undone after the test
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    assert cli("--version").exit_code == 0
    assert "NUMBA_CACHE_DIR" not in os.environ and numba.config.CACHE_DIR == ""
    namespace = {"temporary_file": tempfile.TemporaryFile}
    exec(REFUSED, namespace)
    monkeypatch.setattr(tempfile, "TemporaryFile", namespace["refused"])
    assert cli("--version").exit_code == 0
    folder = os.environ["NUMBA_CACHE_DIR"]
    assert folder.startswith(tempfile.gettempdir()) and numba.config.CACHE_DIR == folder
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/given")
    monkeypatch.setattr(numba.config, "CACHE_DIR", "/given")
    assert cli("--version").exit_code == 0
    assert os.environ["NUMBA_CACHE_DIR"] == numba.config.CACHE_DIR == "/given"


def test_a_kernel_device_is_the_gpu_backends_within_its_block_only():
    """use_kernel_device is scoped: nested blocks give the outer choice back, and another
    thread keeps CuPy's device (the default)."""
    import threading

    from pbfcli import backends

    class Marked:
        def __init__(self, mark):
            self.mark = mark

    default = backends.gpu_available()
    with backends.use_kernel_device(lambda: Marked("outer")):
        assert backends.kernel_device().mark == "outer" and backends.gpu_available()[0]
        with backends.use_kernel_device(lambda: Marked("inner")):
            assert backends.kernel_device().mark == "inner"
        assert backends.kernel_device().mark == "outer"
        seen = []
        thread = threading.Thread(target=lambda: seen.append(backends.gpu_available()))
        thread.start()
        thread.join()
        assert seen == [default]
    assert backends.gpu_available() == default


def _caught(pid: int, number: int) -> bool:
    """Whether process ``pid`` has a handler of its own for signal ``number`` (Linux /proc)."""
    with open(f"/proc/{pid}/status") as fh:
        mask = next(int(line.split()[1], 16) for line in fh if line.startswith("SigCgt:"))
    return bool(mask >> (number - 1) & 1)


def _signal_once_it_is_taken(proc, signals, delay: float) -> None:
    """Send ``signals`` (5 ms apart) ``delay`` seconds after ``proc`` took SIGTERM over."""
    deadline = time.monotonic() + 60
    while not _caught(proc.pid, signal.SIGTERM):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.001)
    time.sleep(delay)
    for i, number in enumerate(signals):
        if i:
            time.sleep(0.005)
        proc.send_signal(number)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """(scene, its uninterrupted file): 151 frames, a second or two of running."""
    folder = tmp_path_factory.mktemp("short")
    scene = folder / "block.toml"
    scene.write_text(small_scene_text(steps=300))
    reference = folder / "ref.h5"
    run_scene(load_scene(scene), reference)
    return scene, reference


def _stopped_then_resumed(proc, scene, reference, out) -> None:
    """``proc`` was signalled: exit 130 with one line, and the file it left (or none, if no
    frame was complete) resumes to the uninterrupted file."""
    _, err = proc.communicate(timeout=120)
    ours = [line for line in err.strip().splitlines() if line.startswith("pbf:")]
    assert proc.returncode == 130 and len(ours) == 1 and "interrupted" in ours[0], err
    if out.exists():  # stopped, or not yet touched (a resume stopped before it reopens it)
        assert trajectory_info(out)["state"] == "interrupted"
    run_scene(load_scene(scene), out, resume=True)
    assert_same_datasets(reference, out)


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
@pytest.mark.parametrize("signals, delay", [
    ((signal.SIGTERM,), 0.0),  # start-up: the scene loads, the solver is built
    ((signal.SIGINT,), 0.05),
    ((signal.SIGTERM, signal.SIGTERM), 0.0),  # twice, 5 ms apart
    ((signal.SIGINT, signal.SIGTERM), 0.5),  # later, one of each
])
def test_a_stop_signal_at_any_moment_is_exit_130_and_the_file_resumes(short_run, tmp_path,
                                                                     signals, delay):
    scene, reference = short_run
    out = tmp_path / "out.h5"
    proc = pbf_process("run", scene, "-o", out, "-q")
    _signal_once_it_is_taken(proc, signals, delay)
    _stopped_then_resumed(proc, scene, reference, out)


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
@pytest.mark.parametrize("signals, delay", [((signal.SIGTERM,), 0.0),
                                            ((signal.SIGTERM, signal.SIGTERM), 0.02)])
def test_a_stop_signal_while_a_resume_checks_and_reopens_is_exit_130(short_run, tmp_path,
                                                                    signals, delay):
    scene, reference = short_run
    out = tmp_path / "out.h5"
    proc = pbf_process("run", scene, "-o", out, "-q")
    deadline = time.monotonic() + 60
    while frames_now(out) < 40:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.002)
    proc.kill()
    proc.communicate(timeout=30)
    proc = pbf_process("run", "--resume", scene, "-o", out, "-q")
    _signal_once_it_is_taken(proc, signals, delay)
    _stopped_then_resumed(proc, scene, reference, out)
