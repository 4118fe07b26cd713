"""Emitters and sinks on the GPU backend's device (kernels/inflow.cu, gpu_backend.DeviceParticles):
the frames of the state taken through the host, bit for bit; NumPy's within the parity
tolerance; the state leaving the device only for frames; bit for bit run to run and resumed."""

from __future__ import annotations

import numpy as np
import pytest

from pbfcli import Simulation, Trajectory, loads_scene, run_scene
from pbfcli.backends import gpu_backend
from pbfcli.backends.gpu_backend import GpuBackend
from pbfcli.run import take_frame
from tests.conftest import assert_same_datasets, kernel_device_param
from tests.host_device import HostDevice, use_host_device
from tests.test_inflow import NOZZLE
from tests.test_numba_parity import _StopAfter

#: the nozzle scene of tests/test_inflow.py (a pool, a nozzle shooting up out of it, an overflow
#: sink at the far wall) with an inlet inside the pool, blocked while the pool stands at it and
#: emitting when it has room
FOUNTAIN = NOZZLE.replace("[[sink]]", """[[emitter]]
shape = "rectangle"
center = [0.42, 0.05, 0.15]
direction = [-1.0, 0.0, 0.0]
size = [0.1, 0.1]
speed = 0.5
start = 0.05

[[sink]]""")

ON_EACH_DEVICE = pytest.mark.parametrize(
    "kernel_backend", [kernel_device_param(d) for d in ("host", "cupy")], indirect=True)


def fountain(duration=0.3, precision="float32"):
    return loads_scene(FOUNTAIN.format(duration=duration, precision=precision))


def quiet(line):  # the held emitter's warning is not the point
    pass


def through_host(monkeypatch) -> None:
    """The GPU backend takes the state through the host for every exchange (get_state, the
    rule on host arrays, set_state)."""
    monkeypatch.setattr(GpuBackend, "inflow_particles", lambda self: None)


#: the sink over the whole domain: every layer is gone the step after it came, the state
#: empties and fills again
DRAIN = ["sink.0.min=[0.0, 0.0, 0.0]", "sink.0.max=[0.6, 0.8, 0.3]"]


@ON_EACH_DEVICE
@pytest.mark.parametrize("overrides", [[], DRAIN], ids=["fountain", "drain"])
def test_the_compaction_on_the_device_gives_the_frames_of_the_state_through_the_host(
        kernel_backend, overrides, monkeypatch, tmp_path):
    """Every dataset of the file the same, bit for bit; the near particles' buffer starts at
    one row, so that it grows (a launch again with room for all) at every layer due."""
    scene = loads_scene(FOUNTAIN.format(duration=0.3, precision="float32"),
                        overrides=overrides)
    monkeypatch.setattr(gpu_backend, "NEAR_ROWS", 1)
    on_device, via_host = tmp_path / "device.h5", tmp_path / "host.h5"
    run_scene(scene, on_device, backend=kernel_backend, on_warning=quiet)
    through_host(monkeypatch)
    run_scene(scene, via_host, backend=kernel_backend, on_warning=quiet)
    assert_same_datasets(on_device, via_host)
    with Trajectory(on_device) as traj:
        counts, (nozzle, inlet) = traj.counts, traj.resume_inflow()
    if overrides:
        assert counts[0] == 0 and counts.max() > 0 and nozzle[1] > counts.max()
        return
    assert (np.diff(counts) > 0).any() and (np.diff(counts) < 0).any()  # emitted and removed
    assert nozzle[1] > 0 and inlet[1] > 0 and inlet[2] > 0  # both emitted, one also held


@ON_EACH_DEVICE
def test_the_gpu_backend_with_inflow_on_its_device_follows_numpy(kernel_backend):
    """Frame by frame: the same counts and emitter states, positions and velocities within
    the GPU-NumPy parity tolerance of float64."""
    scene = fountain(duration=0.3, precision="float64")
    gpu, ref = Simulation(scene, backend=kernel_backend), Simulation(scene, backend="numpy")
    for _ in range(15):
        gpu.advance_frame()
        ref.advance_frame()
        assert gpu.n_particles == ref.n_particles == gpu.backend.n
        np.testing.assert_array_equal(gpu.inflow.state(), ref.inflow.state())
        (xg, vg), (xr, vr) = gpu.state(), ref.state()
        assert np.linalg.norm(xg - xr) / np.linalg.norm(xr) < 1e-10
        assert np.linalg.norm(vg - vr) / np.linalg.norm(vr) < 1e-8
    assert gpu.inflow.removed == ref.inflow.removed > 0
    assert gpu.inflow.emitted.min() > 0


@ON_EACH_DEVICE
def test_a_gpu_run_with_inflow_is_the_same_run_to_run_and_resumed(kernel_backend, tmp_path):
    scene = fountain(duration=0.2)
    whole, again, part = tmp_path / "whole.h5", tmp_path / "again.h5", tmp_path / "part.h5"
    run_scene(scene, whole, backend=kernel_backend, on_warning=quiet)
    run_scene(scene, again, backend=kernel_backend, on_warning=quiet)
    assert_same_datasets(whole, again)
    with pytest.raises(KeyboardInterrupt):
        run_scene(scene, part, backend=kernel_backend, stop=_StopAfter(5), on_warning=quiet)
    run_scene(scene, part, backend=kernel_backend, resume=True, on_warning=quiet)
    assert_same_datasets(whole, part)


def _state_reads(monkeypatch) -> list[bool]:
    """A record of the host device's downloads: True for one of a backend's state arrays (the
    rows allocated for the capacity: positions, velocities, ids, scratch, frame exports)."""
    reads: list[bool] = []
    backends: list[GpuBackend] = []
    download = HostDevice.download
    init = GpuBackend.__init__

    def spy_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        backends.append(self)

    def spy_download(self, array):
        fulls = [full for b in backends for full, _ in b._full.values()]
        reads.append(any(np.shares_memory(array, full) for full in fulls))
        return download(self, array)

    monkeypatch.setattr(GpuBackend, "__init__", spy_init)
    monkeypatch.setattr(HostDevice, "download", spy_download)
    return reads


def _reads_per_step_and_frame(sim, reads, frames):
    """(state reads of each step, state reads of each frame's export) over ``frames`` frames."""
    steps, exports = [], []
    for _ in range(frames):
        for _ in range(sim.params.steps_per_frame):
            reads.clear()
            sim.advance(1)
            steps.append(sum(reads))
        reads.clear()
        take_frame(sim).ready.synchronize()
        exports.append(sum(reads))
    return steps, exports


@pytest.mark.parametrize("via_host", [False, True], ids=["device", "through-host"])
def test_the_state_leaves_the_device_only_for_frames(via_host, monkeypatch):
    """With a sink (an exchange after every step) and layers due: no step reads the state back
    on the device path, every frame does; taken through the host, every step reads it."""
    with use_host_device():
        if via_host:
            through_host(monkeypatch)
        reads = _state_reads(monkeypatch)
        sim = Simulation(fountain(), backend="gpu")
        removed = sim.inflow.removed  # the pool's part inside the sink, before the first frame
        steps, exports = _reads_per_step_and_frame(sim, reads, frames=6)
        assert sim.inflow.removed > removed and sim.inflow.emitted.sum() > 0
        assert all(exports)
        if via_host:
            assert all(steps)
        else:
            assert not any(steps)
