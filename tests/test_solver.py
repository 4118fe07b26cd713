"""Invariants of the solver on the NumPy backend: calibration, rest, convergence, settling."""

import numpy as np
import pytest

from pbfcli import Simulation, loads_scene, load_scene
from pbfcli.params import SimParams, calibrated_mass, lattice_density_sum
from tests.conftest import CONFIGS

LATTICE = """
[simulation]
steps = 1
dt = 0.004
iterations = 4
precision = "float64"
backend = "cpu"
[fluid]
spacing = 0.05
[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.5, 0.5, 0.5]
[physics]
gravity = [0.0, 0.0, 0.0]
[domain]
min = [-0.5, -0.5, -0.5]
max = [1.0, 1.0, 1.0]
"""


def interior(x: np.ndarray, lo: float, hi: float, h: float) -> np.ndarray:
    return np.all((x > lo + h) & (x < hi - h), axis=1)


@pytest.mark.parametrize("ratio", [1.5, 2.0, 2.5, 3.0])
def test_mass_calibration_gives_rest_density_in_the_interior(ratio):
    scene = loads_scene(LATTICE, overrides=[f"fluid.smoothing_ratio={ratio}"])
    sim = Simulation(scene)
    rho = sim.backend.frame_density()
    x = sim.world_positions()
    inside = interior(x, 0.0, 0.5, sim.params.h)
    assert inside.sum() > 0
    np.testing.assert_allclose(rho[inside], 1000.0, rtol=1e-9)
    assert sim.params.mass == pytest.approx(1000.0 / lattice_density_sum(0.05, 0.05 * ratio))
    assert sim.params.mass != pytest.approx(1000.0 * 0.05**3, rel=1e-3)  # not the naive rho0 s^3


def test_lambda_and_delta_vanish_at_rest():
    sim = Simulation(loads_scene(LATTICE))
    b = sim.backend
    b.predict()
    b.find_neighbors()
    b.compute_lambda()
    b.apply_delta()
    assert np.abs(b.read("lambda")).max() < 1e-12
    assert np.abs(b.read("delta")).max() < 1e-12


def test_constraint_error_decreases_over_iterations():
    sim = Simulation(loads_scene(LATTICE))
    x, v = sim.state()
    centre = x.mean(axis=0)
    sim.set_state(centre + 0.9 * (x - centre), v)  # compress the block by 10 % per axis
    b = sim.backend
    b.predict()
    b.find_neighbors()
    errors = []
    for _ in range(8):
        b.compute_lambda()
        rho = b.read("density")
        errors.append(np.maximum(rho / 1000.0 - 1, 0).mean())
        b.apply_delta()
    assert errors[0] > 0.2
    assert all(later < earlier for earlier, later in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.5 * errors[0]


def settle(iterations: int) -> tuple[float, Simulation]:
    scene = load_scene(CONFIGS / "resting_tank.toml", overrides=[
        "simulation.backend=cpu", "fluid.spacing=0.04", "simulation.precision=float64",
        f"simulation.iterations={iterations}"])
    sim = Simulation(scene)
    sim.advance(250)  # 1 s: the column has settled
    errors = []
    for _ in range(5):
        sim.advance(10)
        errors.append(sim.metrics().avg_density_error)
    return float(np.mean(errors)), sim


def test_resting_tank_settles_with_small_density_error_ordered_by_iterations():
    results = {}
    for iterations in (2, 4, 8):
        error, sim = settle(iterations)
        x, v = sim.state()
        m = sim.metrics()
        assert np.isfinite(x).all() and np.isfinite(v).all()
        assert m.outside_domain == 0
        assert m.max_speed < 2.0
        results[iterations] = error
    assert results[4] < 0.01, results
    assert results[8] < results[4] < results[2], results


def test_particles_stay_in_domain_and_obstacles_are_respected():
    text = LATTICE.replace('gravity = [0.0, 0.0, 0.0]', 'gravity = [0.0, -9.81, 0.0]')
    text = text.replace("steps = 1", "steps = 60") + """
[[obstacle]]
type = "sphere"
center = [0.25, -0.3, 0.25]
radius = 0.15
"""
    sim = Simulation(loads_scene(text))
    sim.advance(60)
    x, _ = sim.state()
    assert sim.metrics().outside_domain == 0
    centre = np.array([0.25, -0.3, 0.25]) - np.array([-0.5, -0.5, -0.5])
    assert (np.linalg.norm(x - centre, axis=1) >= 0.15 - 1e-9).all()


def test_float32_and_float64_agree_over_a_short_run():
    out = {}
    for precision in ("float32", "float64"):
        scene = load_scene(CONFIGS / "dam_break.toml", overrides=[
            "simulation.backend=cpu", "fluid.spacing=0.05", f"simulation.precision={precision}"])
        sim = Simulation(scene)
        sim.advance(20)
        out[precision] = sim.state()[0].astype(np.float64)
    np.testing.assert_allclose(out["float32"], out["float64"], atol=1e-4)


def test_params_derive_stages_from_enabled_terms():
    plain = SimParams.from_scene(loads_scene(LATTICE))
    assert plain.tensile is None and plain.vorticity_epsilon is None and plain.xsph is None
    assert not any("E7" in s or "E8" in s for s in plain.stages())
    full = SimParams.from_scene(load_scene(CONFIGS / "drop_into_pool.toml"))
    stages = " ".join(full.stages())
    assert "E5" in stages and "E7" in stages and "E8" in stages and "obstacles" in stages
    assert full.mass == pytest.approx(calibrated_mass(full.spacing, full.h, 1000.0))


def compressed_block(overrides):
    sim = Simulation(loads_scene(LATTICE, overrides=overrides))
    x, v = sim.state()
    centre = x.mean(axis=0)
    sim.set_state(centre + 0.9 * (x - centre), v)
    return sim


@pytest.mark.parametrize("target", [1.0, 0.3])
def test_adaptive_solve_reaches_its_target(target):
    sim = compressed_block([f"simulation.max_density_error={target}"])
    sim.step()
    used = sim.iterations_used[-1]
    assert 0 < used < sim.params.max_iterations
    sim.backend.compute_lambda()  # the density of the corrected positions
    assert sim.backend.density_error() <= target / 100


def test_tighter_target_uses_more_iterations():
    used = {}
    for target in (2.0, 0.5, 0.1):
        sim = compressed_block([f"simulation.max_density_error={target}"])
        sim.step()
        used[target] = sim.iterations_used[-1]
    assert used[2.0] < used[0.5] < used[0.1], used


def test_adaptive_iterations_are_recorded_per_frame(tmp_path):
    from pbfcli import Trajectory, run_scene
    scene = load_scene(CONFIGS / "dam_break.toml", overrides=[
        "simulation.backend=cpu", "fluid.spacing=0.06", "simulation.duration=0.2",
        "simulation.max_density_error=0.5"])
    run_scene(scene, tmp_path / "a.h5")
    with Trajectory(tmp_path / "a.h5") as traj:
        its = traj.metrics()["iterations"]
    assert its[0] == 0 and (its[1:] >= 0).all() and its[1:].max() > 0


def test_cfl_time_step_follows_the_speed():
    scene = load_scene(CONFIGS / "dam_break.toml", overrides=[
        "simulation.backend=cpu", "fluid.spacing=0.06", "simulation.dt=\"auto\"",
        "simulation.cfl=0.4", "simulation.duration=0.5"])
    sim = Simulation(scene)
    steps = []
    for _ in range(sim.params.n_frames):
        before = sim.step_count
        sim.advance_frame()
        steps.append(sim.step_count - before)
        _, v = sim.state()
        assert np.sqrt((v**2).sum(axis=1)).max() * sim.backend.params.dt <= 0.4 * sim.params.h * 1.5
    assert steps[-1] > steps[0]  # the column speeds up: shorter steps
    assert sim.time == pytest.approx(sim.params.n_frames * sim.params.frame_dt)


WALLED = LATTICE.replace("min = [-0.5, -0.5, -0.5]\nmax = [1.0, 1.0, 1.0]",
                         "min = [0.0, 0.0, 0.0]\nmax = [0.5, 1.0, 1.0]")


def test_walls_complete_the_density_of_a_resting_lattice():
    """A lattice particle half a spacing from a wall has rho = rho0, as inside (wall_scale)."""
    sim = Simulation(loads_scene(WALLED))
    rho = sim.backend.frame_density()
    x = sim.world_positions()
    h, s = sim.params.h, sim.params.spacing
    on_floor = (np.abs(x[:, 1] - s / 2) < 1e-9) & np.all(
        (x[:, [0, 2]] > h) & (x[:, [0, 2]] < 0.5 - h), axis=1)
    assert on_floor.sum() > 0
    np.testing.assert_allclose(rho[on_floor], 1000.0, rtol=1e-9)
    assert rho.max() < 1000.0 * (1 + 0.05)  # edges and corners: no double counting


def test_no_energy_gain_at_frictionless_walls_with_small_steps():
    """Regression: without the wall density, floor particles clumped and were shot along the
    frictionless floor; with 4 substeps and 20 iterations the dam break gained energy."""
    scene = load_scene(CONFIGS / "dam_break.toml", overrides=[
        "simulation.backend=cpu", "fluid.spacing=0.06", "simulation.precision=float64",
        "simulation.iterations=20", "simulation.substeps=4", "simulation.duration=0.45",
        "domain.friction=0.0"])
    sim = Simulation(scene)
    energies = []
    for _ in range(sim.params.n_frames):
        sim.advance_frame()
        m = sim.metrics()
        energies.append(m.kinetic_energy + m.potential_energy)
        assert m.max_speed < 1.5 * np.sqrt(2 * 9.81 * 0.6)  # the column's free-fall speed
    assert max(energies) < energies[0] * 1.02
