"""End-to-end runs: every config, TOML = YAML, determinism, trajectory read-back, VTK."""

import tomllib

import numpy as np
import pytest
import yaml

from pbfcli import Simulation, Trajectory, load_scene, run_scene
from pbfcli.metrics import FRAME_METRICS
from tests.conftest import CONFIGS, assert_same_datasets

CONFIG_FILES = sorted(p for p in CONFIGS.iterdir() if p.suffix in (".toml", ".yaml", ".yml"))
SMALL = ["simulation.backend=cpu", "fluid.spacing=0.06", "simulation.steps=6",
         "output.fps=125"]


def test_configs_are_all_there():
    names = {p.name for p in CONFIG_FILES}
    assert {"dam_break.toml", "double_dam_break.yaml", "drop_into_pool.toml",
            "resting_tank.toml", "bench.toml"} <= names


@pytest.mark.parametrize("config", CONFIG_FILES, ids=lambda p: p.name)
def test_every_config_validates_and_runs(config, cli, tmp_path):
    assert cli("validate", config).exit_code == 0
    out = tmp_path / "out.h5"
    args = ["run", config, "-o", out, "-q"] + [a for s in SMALL for a in ("--set", s)]
    result = cli(*args)
    assert result.exit_code == 0, result.output
    with Trajectory(out) as traj:
        assert traj.n_frames >= 2
        assert traj.status == "complete"
        m = traj.metrics()
        assert np.isfinite(m["kinetic_energy"]).all()
        assert (m["outside_domain"] == 0).all()


def test_toml_and_yaml_give_identical_trajectories(tmp_path):
    doc = tomllib.loads((CONFIGS / "dam_break.toml").read_text())
    yaml_path = tmp_path / "dam_break.yaml"
    yaml_path.write_text(yaml.safe_dump(doc))
    outs = []
    for path in (CONFIGS / "dam_break.toml", yaml_path):
        out = tmp_path / f"{path.suffix[1:]}.h5"
        run_scene(load_scene(path, SMALL), out)
        outs.append(out)
    assert_same_datasets(*outs)


def test_runs_are_deterministic(tmp_path):
    outs = []
    for k in range(2):
        out = tmp_path / f"run{k}.h5"
        run_scene(load_scene(CONFIGS / "drop_into_pool.toml", SMALL), out)
        outs.append(out)
    assert_same_datasets(*outs)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_trajectory_reads_back_the_simulated_state(tmp_path, precision):
    overrides = SMALL + [f"simulation.precision={precision}"]
    scene = load_scene(CONFIGS / "dam_break.toml", overrides)
    out = tmp_path / "t.h5"
    summary = run_scene(scene, out)
    sim = Simulation(scene)
    with Trajectory(out) as traj:
        assert traj.n_frames == summary.frames == sim.params.n_frames + 1
        for k in range(traj.n_frames):
            x, v = sim.state()
            pos = traj.positions(k)
            assert pos.dtype == np.dtype(precision)
            np.testing.assert_array_equal(pos, (x + np.asarray(sim.params.origin)).astype(precision))
            np.testing.assert_array_equal(traj.field("velocity", k), v)
            rho = sim.backend.frame_density()
            np.testing.assert_array_equal(traj.field("density", k), rho)
            metrics = {name: values[k] for name, values in traj.metrics().items()}
            expected = sim.metrics(density=rho).as_dict()
            for name in FRAME_METRICS:
                assert metrics[name] == pytest.approx(expected[name], rel=1e-12, abs=1e-15)
            sim.advance(sim.params.steps_per_frame)
        step, x_resume, v_resume = traj.resume_state()
        assert step == summary.steps
        attrs = traj.attrs
        assert attrs["backend"] == "cpu" and attrs["precision"] == precision
        assert attrs["software_version"]
        assert "fluid" in traj.scene and "[simulation]" in attrs["scene_given"]


def test_vtk_hdf_reader_reads_every_frame(tmp_path):
    vtk = pytest.importorskip("vtkmodules.vtkIOHDF")
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline
    out = tmp_path / "t.h5"
    summary = run_scene(load_scene(CONFIGS / "dam_break.toml", SMALL), out)
    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(out))
    reader.Update()
    times = reader.GetOutputInformation(0).Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    assert len(times) == summary.frames
    with Trajectory(out) as traj:
        np.testing.assert_allclose(times, traj.times)
        for k, t in enumerate(times):
            reader.UpdateTimeStep(t)
            poly = reader.GetOutput()
            assert poly.GetNumberOfPoints() == summary.n_particles
            assert poly.GetNumberOfVerts() == summary.n_particles
            first = np.array(poly.GetPoints().GetPoint(0))
            np.testing.assert_allclose(first, traj.positions(k)[0], rtol=1e-6)
            assert poly.GetPointData().GetArray("velocity").GetNumberOfTuples() == \
                summary.n_particles


def test_frame_pipeline_reuses_buffers_in_order_behind_a_slow_writer(any_backend):
    """A writer slower than the solver: every frame is written, in order, each with the state
    it was taken at, and no more than ``depth`` buffer sets ever exist (host memory bounded)."""
    import time

    from pbfcli.run import FramePipeline

    sim = Simulation(load_scene(CONFIGS / "dam_break.toml", SMALL), backend=any_backend)
    made = []
    make = sim.backend.frame_buffers
    sim.backend.frame_buffers = lambda: made.append(1) or make()

    class SlowWriter:
        frames, path = 0, "slow.h5"

        def __init__(self):
            self.written = []

        def write_frame(self, positions, velocities, density, metrics, world=None,
                        solver_state=None, inflow=None):
            time.sleep(0.05)
            self.written.append((metrics.step, positions.copy(), world.copy()))
            self.frames += 1

    writer, expected = SlowWriter(), []
    with FramePipeline(writer, depth=2) as frames:
        for _ in range(6):
            sim.advance(2)
            x, _ = sim.state()
            expected.append((sim.step_count, x))
            frames.take(sim)
        frames.drain()
    assert [step for step, _, _ in writer.written] == [step for step, _ in expected]
    origin = np.asarray(sim.params.origin)
    for (_, positions, world), (_, x) in zip(writer.written, expected):
        np.testing.assert_array_equal(positions, x)
        np.testing.assert_array_equal(world, (x.astype(np.float64) + origin).astype(x.dtype))
    assert len(made) == 2
