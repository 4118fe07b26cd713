"""The GPU backend's own Python (buffers, sorting passes, graph capture and replay, dt updates,
frame density, the bench path) run against the NumPy backend on every machine, with CuPy
emulated on the host (tests/emulated_cupy.py): the GPU tests of test_gpu_parity.py, run where
there is no GPU. On a machine with one, the real tests run too."""

from __future__ import annotations

import numpy as np
import pytest

from tests import test_gpu_parity as parity
from tests.emulated_cupy import install
from tests.host_kernels import GXX

pytestmark = pytest.mark.skipif(GXX is None, reason="no g++ to build the kernels for the host")


@pytest.fixture
def emulated_gpu(monkeypatch):
    cupy = install(monkeypatch)
    ok, why = parity.gpu_available()
    assert ok, why
    return cupy


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("size", [1.0, 3000.0], ids=["dense-grid", "hashed-grid"])
@pytest.mark.parametrize("lanes", [1, 4, 32])
def test_each_stage_matches_numpy(emulated_gpu, precision, size, lanes):
    parity.test_each_stage_matches_numpy(precision, size, lanes)


@pytest.mark.parametrize("path", parity.CONFIGS, ids=lambda p: p.name)
def test_every_config_20_steps(emulated_gpu, path):
    parity.test_every_config_20_steps(path)


@pytest.mark.slow
def test_dam_break_500_steps_metrics_match(emulated_gpu):
    """The run that collapsed on an H200 before the wall-density terms (BENCHMARKS.md): 500
    float64 steps of the dam break through the GPU backend's code, density error and energy
    within 2 % of the NumPy backend's (about 80 s here)."""
    parity.test_dam_break_500_steps_metrics_match()


def test_two_runs_bitwise_identical_and_graph_equals_eager(emulated_gpu):
    parity.test_two_runs_bitwise_identical_and_graph_equals_eager()


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_dense_cluster_all_in_one_cell(emulated_gpu, precision):
    parity.test_dense_cluster_all_in_one_cell(precision)


def test_coincident_particles_finite_and_match(emulated_gpu):
    parity.test_coincident_particles_finite_and_match()


@pytest.mark.parametrize("knob", sorted(parity.HOST_KNOBS))
def test_cfl_and_adaptive_solve_match_numpy(emulated_gpu, knob):
    parity.test_cfl_and_adaptive_solve_match_numpy(knob)


def test_the_run_command_on_the_gpu_backend(emulated_gpu, cli, tmp_path, small_scene_text_factory):
    """`pbf run --backend gpu` end to end: the trajectory says gpu, and its frames follow the
    cpu run's."""
    from pbfcli import Trajectory

    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text_factory(steps=40))
    frames = {}
    for backend in ("gpu", "cpu"):
        out = tmp_path / f"{backend}.h5"
        result = cli("run", scene, "-o", out, "--backend", backend, "-q")
        assert result.exit_code == 0, result.output
        with Trajectory(out) as traj:
            assert traj.attrs["backend"] == backend
            frames[backend] = [traj.positions(k) for k in range(traj.n_frames)]
    assert len(frames["gpu"]) == len(frames["cpu"]) == 21
    for g, c in zip(frames["gpu"], frames["cpu"]):
        assert parity.rel_err(g, c) < 1e-8


def test_the_bench_path_on_the_gpu_backend(emulated_gpu):
    from pbfcli.bench import run_bench

    (row,) = run_bench([2000], backend="gpu", precision="float32", steps=20, interval=10)
    assert row.backend == "gpu" and row.timed_steps == 20 and 1800 <= row.particles <= 2200
    assert np.isfinite(row.avg_density_error) and row.avg_density_error < 0.05
