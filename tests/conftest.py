"""Shared test helpers: small scenes, trajectories and a CLI runner."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest

import pbfcli
from pbfcli.examples import examples_folder
from pbfcli import backends
from tests.host_device import GXX, HostDevice
from tests.scenes import scene_text, write_scene

REPO = Path(__file__).resolve().parents[1]
#: the example scenes of the pbfcli under test (the installed package's, when it is installed)
CONFIGS = examples_folder()
# Child processes (python -m pbfcli.cli, python -c ...) must import the pbfcli under test too,
# not the checkout's pbfcli/ that a current folder on sys.path would put first.
os.environ["PYTHONSAFEPATH"] = "1"
#: `python -c LAUNCH MODULE ARGS...` runs MODULE as __main__ with this checkout's tests/
#: importable, appended to sys.path so that pbfcli stays the package under test
LAUNCH = ("import runpy, sys; sys.path.append({!r}); sys.argv = sys.argv[1:]; "
          "runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)").format(str(REPO))


def installed_package() -> bool:
    """Whether the pbfcli under test is an installed copy (not this checkout's source)."""
    return Path(pbfcli.__file__).resolve().parent != REPO / "pbfcli"


def pytest_sessionstart(session):
    """Say which pbfcli the suite tests, also under -q (CI's log shows it)."""
    where = "installed copy" if installed_package() else "this checkout's source"
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line(f"testing pbfcli {pbfcli.__version__} from "
                            f"{Path(pbfcli.__file__).parent} ({where})")

GPU_OK, GPU_WHY = backends.gpu_available()
#: Where the gpu backend's kernels run in the tests: built for the host with g++ (everywhere),
#: and on a CUDA GPU through CuPy (where there is one).
KERNEL_DEVICES = {
    "host": pytest.mark.skipif(GXX is None, reason="no g++ to build the kernels for the host"),
    "cupy": [pytest.mark.gpu, pytest.mark.skipif(not GPU_OK, reason=f"no GPU: {GPU_WHY}")],
}


def kernel_device_param(device: str, *values, id: str | None = None):
    """A pytest.param for a test parametrized over (kernel_backend, ...), with the device's
    marks."""
    return pytest.param(device, *values, marks=KERNEL_DEVICES[device],
                        id=id or "-".join(map(str, (device, *values))))


def _kernel_device(device: str):
    """The block within which the gpu backend runs its kernels on ``device`` ("host", "cupy")."""
    from pbfcli.backends.device import CupyDevice

    return backends.use_kernel_device(HostDevice if device == "host" else CupyDevice)


@pytest.fixture(params=[kernel_device_param(d) for d in KERNEL_DEVICES])
def kernel_backend(request):
    """The gpu backend, its kernels on the host ("host") or a CUDA GPU ("cupy"): what
    ``Simulation(backend="gpu")`` and ``GpuBackend`` get during the test. Yields "gpu"."""
    with _kernel_device(request.param):
        yield "gpu"


@pytest.fixture(params=["cpu", *(kernel_device_param(d) for d in KERNEL_DEVICES)])
def any_backend(request):
    """Every backend: NumPy ("cpu"), and the gpu backend on each kernel device. Yields the
    backend name Simulation takes."""
    if request.param == "cpu":
        yield "cpu"
        return
    with _kernel_device(request.param):
        yield "gpu"

def small_scene_text(steps: int = 10, iterations: int = 4, precision: str = "float64",
                     changes: dict | None = None) -> str:
    """The tiny test scene (tests/scenes.py) with its step and iteration counts and precision,
    and the dotted keys of ``changes``."""
    return scene_text({"simulation.steps": steps, "simulation.iterations": iterations,
                       "simulation.precision": precision, **(changes or {})})


@pytest.fixture
def small_scene_text_factory():
    return small_scene_text


@pytest.fixture
def scene_file(tmp_path):
    """``scene_file(changes=None, name="scene.toml")``: the tiny test scene with ``changes``
    (tests/scenes.py) written into the test's folder; returns its path."""
    return lambda changes=None, name="scene.toml": write_scene(tmp_path, changes, name)


@pytest.fixture
def cli():
    """Invoke the pbf CLI in-process; returns click's Result (exit_code, stdout, stderr)."""
    from click.testing import CliRunner

    from pbfcli.cli import main

    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(main, [str(a) for a in args], catch_exceptions=False)

    return invoke


def pbf_process(*args, module: str = "pbfcli.cli", **kwargs) -> subprocess.Popen:
    """`pbf ARGS...` as a real process (for signals and readers alongside), output captured;
    ``module="tests.host_device"`` runs it with the gpu backend on the host-built kernels."""
    return subprocess.Popen([sys.executable, "-c", LAUNCH, module, *map(str, args)],
                            cwd=tempfile.gettempdir(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def frames_now(path) -> int:
    """Complete frames of a trajectory a run may be writing; -1 while it cannot be opened."""
    from pbfcli import Trajectory

    try:
        with Trajectory(path) as traj:
            return traj.n_frames
    except Exception:  # not there yet, or being created
        return -1


def wait_for_frames(proc: subprocess.Popen, path, frames: int, timeout: float = 60) -> bool:
    """Wait until a reader sees ``frames`` complete frames in the file ``proc`` writes; False
    if the process ended first."""
    import time

    deadline = time.monotonic() + timeout
    while frames_now(path) < frames and proc.poll() is None:
        assert time.monotonic() < deadline, f"no {frames} frames in {path} after {timeout} s"
        time.sleep(0.002)
    return proc.poll() is None


def datasets(path) -> dict[str, np.ndarray]:
    """Every dataset of an HDF5 file (swmr=True also opens a file a killed run left)."""
    out = {}
    with h5py.File(path, "r", swmr=True) as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
    return out


def assert_same_datasets(a, b):
    """Two trajectories hold the same datasets, bit for bit (attributes such as times aside)."""
    da, db = datasets(a), datasets(b)
    assert da.keys() == db.keys()
    for key in da:
        assert da[key].dtype == db[key].dtype, key
        assert np.array_equal(da[key], db[key]), key


def assert_one_line_error(result, *needles, code: int):
    """A CLI result that failed with one line on stderr containing every needle."""
    assert result.exit_code == code, result.output
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in err, err
    return err
