"""dt = "auto": the step's dt lives in one place, so checks per step, time and resume agree."""

from __future__ import annotations

import random

import numpy as np
import pytest

from pbfcli import Simulation, Trajectory, load_scene, loads_scene, run_scene
from pbfcli.run import RUNAWAY_H_PER_STEP, run_warnings
from tests.conftest import (CONFIGS, assert_same_datasets, frames_now, pbf_process,
                            small_scene_text, wait_for_frames)

#: the dam break with one frame every 0.2 s: the flow (about 3.5 m/s) crosses about 18 h per
#: frame interval, so a check that took the frame interval for the step would call it a runaway
FAST_AUTO = ["fluid.spacing=0.03", "simulation.duration=0.8", "output.fps=5",
             'simulation.dt="auto"', "simulation.backend=cpu"]

#: conftest's small block, falling and thrown sideways, with dt = "auto" (61 frames)
FALLING_AUTO = (small_scene_text(precision="float32")
                .replace("steps = 10\ndt = 0.004", 'duration = 0.6\ndt = "auto"')
                .replace("max = [0.3, 0.3, 0.3]", "max = [0.3, 0.3, 0.3]\nvelocity = [2.0, 0.0, 0.0]")
                .replace("fps = 125", "fps = 100"))


def test_auto_dt_runs_a_fast_flow_to_its_end(tmp_path):
    scene = load_scene(CONFIGS / "dam_break.toml", FAST_AUTO)
    summary = run_scene(scene, tmp_path / "auto.h5")
    assert summary.frames == 5  # the initial frame and 4 intervals of 0.2 s
    with Trajectory(tmp_path / "auto.h5") as traj:
        m = traj.metrics()
        times, steps = m["time"], m["step"]
    assert times[-1] == pytest.approx(0.8, rel=1e-9)
    interval_h = max(m["max_speed"]) * 0.2 / (2 * 0.03)
    assert interval_h > RUNAWAY_H_PER_STEP  # the case a frame-interval dt would abort
    taken = steps[-1] / 0.8  # steps per simulated second: far more than one a frame
    assert taken > 50 and summary.steps == steps[-1]


def test_simulation_params_dt_is_the_step_the_backend_takes():
    sim = Simulation(load_scene(CONFIGS / "dam_break.toml", FAST_AUTO))
    assert sim.params.frame_dt == pytest.approx(0.2)
    sim.advance_frame()
    assert sim.params is sim.backend.params
    assert sim.params.dt < sim.params.frame_dt / 10
    assert sim.time == pytest.approx(0.2, rel=1e-12)
    assert sim.step_count * sim.params.dt == pytest.approx(0.2, rel=1e-12)


def test_set_state_keeps_the_time_given_under_auto_dt():
    sim = Simulation(load_scene(CONFIGS / "dam_break.toml", FAST_AUTO))
    sim.advance_frame()
    x, v = sim.state()
    steps, now = sim.step_count, sim.time
    other = Simulation(load_scene(CONFIGS / "dam_break.toml", FAST_AUTO))
    other.set_state(x, v, steps, time=now)
    assert other.time == now
    other.advance_frame()
    sim.advance_frame()
    assert other.time == sim.time and other.step_count == sim.step_count


def test_auto_dt_kill_and_resume_gives_the_uninterrupted_file(tmp_path):
    scene = tmp_path / "falling.toml"
    scene.write_text(FALLING_AUTO)
    reference = tmp_path / "ref.h5"
    run_scene(loads_scene(FALLING_AUTO), reference)
    frames = 61
    rng = random.Random(20261216)
    for i, after in enumerate(sorted(rng.sample(range(2, frames - 5), 3))):
        out = tmp_path / f"killed{i}.h5"
        proc = pbf_process("run", scene, "-o", out, "-q")
        wait_for_frames(proc, out, after)
        proc.kill()
        proc.communicate(timeout=30)
        if frames_now(out) == frames:
            continue  # finished before the kill landed
        resumed = pbf_process("run", scene, "-o", out, "-q", "--resume")
        _, err = resumed.communicate(timeout=120)
        assert resumed.returncode == 0, err
        assert_same_datasets(reference, out)


#: conftest's small block thrown at 10 m/s along a long tank, one frame every 0.2 s: the frame
#: interval would carry it 20 h, far past the runaway bound, if it were the first step's dt
THROWN_AUTO = (small_scene_text(precision="float32")
               .replace("steps = 10\ndt = 0.004", 'duration = 0.2\ndt = "auto"')
               .replace('backend = "cpu"', 'backend = "numpy"')
               .replace("max = [0.3, 0.3, 0.3]", "max = [0.3, 0.3, 0.3]\nvelocity = [{vx}, {vy}, 0.0]")
               .replace("max = [0.6, 0.6, 0.3]", "max = [3.0, 0.6, 0.3]")
               .replace("fps = 125", "fps = 5"))


def cfl_bound(sim: Simulation) -> float:
    """The longest first step the CFL rule allows: cfl h over the initial state's fastest speed
    plus what gravity adds in the first frame interval."""
    _, v = sim.state()
    v0 = float(np.linalg.norm(v.astype(np.float64), axis=1).max())
    p = sim.params
    return p.cfl * p.h / (v0 + float(np.linalg.norm(p.gravity)) * p.frame_dt)


def test_a_fast_initial_flow_at_a_low_frame_rate_runs_under_auto_dt(tmp_path):
    summary = run_scene(loads_scene(THROWN_AUTO.format(vx=10.0, vy=0.0)), tmp_path / "fast.h5")
    assert summary.frames == 2
    with Trajectory(tmp_path / "fast.h5") as traj:
        m = traj.metrics()
    assert m["max_speed"][0] == pytest.approx(10.0)
    assert m["max_speed"][0] * 0.2 / (2 * 0.05) > RUNAWAY_H_PER_STEP  # a frame-interval dt
    # the first interval's steps: the CFL rule on 10 m/s plus gravity over 0.2 s
    assert m["step"][1] == np.ceil(0.2 * (10.0 + 9.81 * 0.2) / (0.4 * 0.1))


@pytest.mark.parametrize("seed", range(8))
def test_the_first_step_keeps_the_cfl_bound_of_the_initial_state(seed):
    """Whatever the initial speed and direction, the step of frame 0 and of the first interval
    is within the CFL bound of the initial state, and not needlessly short (the interval is
    split into the fewest steps that keep it)."""
    rng = np.random.default_rng(seed)
    vx, vy = rng.uniform(-30, 30, size=2)
    sim = Simulation(loads_scene(THROWN_AUTO.format(vx=vx, vy=vy)))
    bound = cfl_bound(sim)
    steps = round(sim.params.frame_dt / sim.params.dt)
    assert sim.params.dt <= bound * (1 + 1e-12)
    assert sim.params.frame_dt / (steps - 1) > bound  # one step fewer would break it


def test_warnings_before_a_run_whose_settings_cannot_be_accurate():
    too_big = load_scene(CONFIGS / "dam_break.toml", ["simulation.dt=0.05"])
    (cfl,) = [w for w in run_warnings(too_big, "cpu") if "CFL" in w]
    assert "expected CFL number 5.7 > 1" in cfl and "simulation.substeps" in cfl
    rounded = load_scene(CONFIGS / "dam_break.toml", ["output.fps=30"])
    (rate,) = [w for w in run_warnings(rounded, "cpu") if "frames/s" in w]
    assert "a frame every 8 step(s), 31.25 frames/s" in rate
    assert run_warnings(load_scene(CONFIGS / "dam_break.toml"), "cpu") == []


def test_a_run_with_a_high_density_error_says_so_and_names_the_knobs(tmp_path):
    scene = load_scene(CONFIGS / "dam_break.toml", ["fluid.spacing=0.05", "simulation.dt=0.02",
                                                    "simulation.duration=0.4",
                                                    "simulation.iterations=1",
                                                    "simulation.backend=cpu"])
    summary = run_scene(scene, tmp_path / "coarse.h5")
    assert summary.mean_density_error > 0.01
    assert "simulation.iterations" in summary.accuracy_warning
    calm = load_scene(CONFIGS / "resting_tank.toml", ["fluid.spacing=0.05",
                                                      "simulation.duration=0.2",
                                                      "simulation.backend=cpu"])
    assert run_scene(calm, tmp_path / "calm.h5").accuracy_warning is None
