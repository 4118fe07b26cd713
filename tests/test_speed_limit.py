"""The speed limiter (|v| <= h / dt) holds a blow-up at the limit, never at rest, and a run says
how many particles it holds: the frame metric at_speed_limit, a failure when most of a frame is
held (or its energy is not finite), a warning after a run where a few were."""

from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest

from pbfcli import Simulation, Trajectory, loads_scene, run_scene
from pbfcli.info import format_info, trajectory_info
from pbfcli.run import SPEED_LIMIT_FAIL_FRACTION, SPEED_LIMIT_WARN_FRACTION, RunWarning
from tests.conftest import assert_one_line_error
from tests.scenes import scene_document, scene_text, toml_text

#: the tiny scene's 216 particles for 0.08 s at 25 fps, on the NumPy reference
VORTEX_BOX = {"simulation.steps": None, "simulation.duration": 0.08, "simulation.iterations": 2,
              "simulation.backend": "numpy", "output.fps": 25}


def vortex_box(epsilon: float, precision: str = "float32") -> str:
    """The box with vorticity confinement on (E7)."""
    return scene_text({**VORTEX_BOX, "simulation.precision": precision,
                       "physics.vorticity.epsilon": epsilon})


def numpy_backend(precision: str):
    sim = Simulation(loads_scene(vortex_box(0.0005, precision)))
    return sim.backend, sim.params.dtype.type(sim.params.speed_limit)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_the_limiter_keeps_the_direction_and_the_limit_of_any_finite_velocity(precision):
    """Velocities from a few to 1e30 times the limit, and components near the precision's largest
    (|v|^2 overflows), all come back at |v| = limit in their own direction; slower ones are
    untouched; NaN and Inf stay non-finite (the run's NaN check stops them), never zero."""
    backend, limit = numpy_backend(precision)
    real = np.dtype(precision).type
    big = np.finfo(precision).max / 4
    rng = np.random.default_rng(3)
    fast = np.concatenate([rng.normal(size=(3, 200)) * 10.0 ** rng.uniform(2, 30, 200),
                           np.array([[big, -big, big / 3], [big, big, big],
                                     [2 * limit, 0, 0]]).T], axis=1).astype(precision)
    slow = (rng.uniform(-0.5, 0.5, size=(3, 50)) * limit).astype(precision)
    odd = np.array([[np.nan, 0, 0], [np.inf, 1, 0], [-np.inf, np.inf, 0]],
                   dtype=precision).T
    v = np.concatenate([fast, slow, odd], axis=1)
    out = backend._limit_speed(v.copy())
    scaled = fast.astype(np.float64) / np.abs(fast).max(axis=0)
    direction = scaled / np.linalg.norm(scaled, axis=0)
    kept = out[:, :fast.shape[1]].astype(np.float64)
    tol = 10 * np.finfo(precision).eps
    np.testing.assert_allclose(np.linalg.norm(kept, axis=0), float(limit), rtol=tol)
    np.testing.assert_allclose(kept / float(limit), direction, atol=tol)
    np.testing.assert_array_equal(out[:, fast.shape[1]:-3], slow)
    assert not np.isfinite(out[:, -3:]).all(axis=0).any()
    assert out.dtype == real


@pytest.mark.parametrize("precision, epsilon", [("float32", 1e30), ("float64", 1e200)])
def test_a_blown_up_vorticity_is_held_at_the_limit_not_stopped(precision, epsilon):
    """E7 with an absurd epsilon: every velocity change overflows |v|^2 in the working
    precision. The particles end at the limit (counted by the frame metric), not at rest."""
    sim = Simulation(loads_scene(vortex_box(epsilon, precision)))
    sim.advance(2)
    limit = sim.params.speed_limit
    speed = np.linalg.norm(sim.state()[1].astype(np.float64), axis=1)
    assert np.isfinite(speed).all() and speed.max() <= limit * (1 + 1e-5)
    metrics = sim.metrics()
    assert metrics.at_speed_limit == np.count_nonzero(speed >= limit * (1 - 1e-5))
    assert metrics.at_speed_limit > SPEED_LIMIT_FAIL_FRACTION * sim.n_particles
    assert metrics.kinetic_energy > 0.5 * sim.params.mass * sim.n_particles * (limit / 2) ** 2


@pytest.mark.parametrize("epsilon", [1e5, 1e30])
def test_a_run_whose_particles_are_held_at_the_limit_fails_keeping_its_frames(
        epsilon, cli, tmp_path):
    scene = tmp_path / "vortex.toml"
    scene.write_text(vortex_box(epsilon))
    out = tmp_path / "out.h5"
    err = assert_one_line_error(cli("run", scene, "-o", out, "-q"), "step 10",
                                "held at the speed limit", "physics.vorticity.epsilon",
                                "1 complete frames are kept", code=1)
    assert float(err.split("step 10: ")[1].split(" %")[0]) > 100 * SPEED_LIMIT_FAIL_FRACTION
    with Trajectory(out) as traj:
        assert traj.n_frames == 1 and traj.status == "interrupted"
        assert traj.metrics()["at_speed_limit"].tolist() == [0]


def test_a_normal_vortex_run_holds_no_particle_and_says_nothing(tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_scene(loads_scene(vortex_box(0.0005)), tmp_path / "calm.h5")
    assert not [w for w in caught if "speed limiter" in str(w.message)]
    with Trajectory(tmp_path / "calm.h5") as traj:
        held = traj.metrics()["at_speed_limit"]
    assert len(held) == 3 and not held.any()


def thrown(speed: float) -> str:
    """The vortex box without vorticity, and a small block thrown at ``speed`` beside it."""
    doc = scene_document({**VORTEX_BOX, "simulation.precision": "float32"})
    doc["fluid"]["block"].append({"min": [0.45, 0.0, 0.0], "max": [0.55, 0.1, 0.1],
                                  "velocity": [speed, 0.0, 0.0]})
    return toml_text(doc)


def test_a_few_particles_at_the_limit_warn_once_after_the_run_and_show_in_info(tmp_path):
    """8 of 224 particles start at twice the limit: frame 0 counts them, the run goes on, and
    warns once; `pbf info` shows the metric."""
    text = thrown(speed=2 * 0.1 / 0.004)
    with pytest.warns(RunWarning, match="speed limiter held") as caught:
        run_scene(loads_scene(text), tmp_path / "thrown.h5")
    assert len([w for w in caught if "speed limiter" in str(w.message)]) == 1
    (line,) = [str(w.message) for w in caught if "speed limiter" in str(w.message)]
    assert "3.6 % of the particles" in line and "frame 0" in line
    with Trajectory(tmp_path / "thrown.h5") as traj:
        held = traj.metrics()["at_speed_limit"] / traj.counts
    assert held[0] == pytest.approx(8 / 224)
    assert SPEED_LIMIT_WARN_FRACTION < held.max() <= SPEED_LIMIT_FAIL_FRACTION
    info = trajectory_info(tmp_path / "thrown.h5")
    assert info["metrics"]["at_speed_limit"]["first"] == 8
    assert "at_speed_limit" in format_info(info)


def test_a_file_written_before_the_metric_reads_it_as_zero(tmp_path):
    out = tmp_path / "old.h5"
    run_scene(loads_scene(vortex_box(0.0005)), out)
    with h5py.File(out, "r+") as f:
        (group,) = [g for g in _groups(f) if "at_speed_limit" in g]
        del group["at_speed_limit"]
    with Trajectory(out) as traj:
        assert traj.metrics()["at_speed_limit"].tolist() == [0, 0, 0]


def _groups(f: h5py.File):
    found = []
    f.visititems(lambda name, obj: found.append(obj) if isinstance(obj, h5py.Group) else None)
    return found


def test_a_non_finite_energy_stops_the_run(cli, tmp_path, monkeypatch):
    """float64 velocities that are finite but whose |v|^2 overflows: the frame is refused by
    its energy (one line, the frames before it kept)."""
    real = Simulation.advance_frame

    def advance_frame(self):
        real(self)
        if self.step_count >= 20:
            x, v = self.state()
            v = v.copy()
            v[3] = 1e200
            self.backend.set_state(x, v)

    monkeypatch.setattr(Simulation, "advance_frame", advance_frame)
    scene = tmp_path / "vortex.toml"
    scene.write_text(vortex_box(0.0005, "float64"))
    out = tmp_path / "out.h5"
    assert_one_line_error(cli("run", scene, "-o", out, "-q"), "step 20",
                          "energy is not finite", "2 complete frames are kept", code=1)
    with Trajectory(out) as traj:
        assert traj.n_frames == 2
