"""Stability at the extremes (docs/design.md §7): no NaN or Inf, every particle inside the domain,
velocities bounded — or a refusal before the run with a clear message."""

from collections.abc import Sequence

import numpy as np
import pytest

from pbfcli import Simulation, loads_scene
from pbfcli.errors import InputError
from pbfcli.params import SPEED_LIMIT_TOLERANCE
from tests import scenes

def scene_text(offset=0.0, block=((0.0, 0.0, 0.0), (0.3, 0.3, 0.3)), domain_max=(0.6, 0.6, 0.3),
               steps=40):
    """The tiny scene in float32 (backend and frame rate left to their defaults), its block and
    domain moved by ``offset`` on every axis."""
    low, high = [[c + offset for c in corner] for corner in block]
    return scenes.scene_text({
        "simulation.steps": steps, "simulation.precision": "float32", "simulation.backend": None,
        "output": None, "fluid.block.0.min": low, "fluid.block.0.max": high,
        "domain.min": [offset] * 3, "domain.max": [c + offset for c in domain_max]})


def cfl_dt(spacing=0.05, speed=2.0):
    """The usual limit dt = 0.4 h / v_max for h = 2 spacing and the speeds a 0.3 m drop reaches."""
    return 0.4 * 2 * spacing / speed


CASES = {
    "dt_at_cfl": ([f"simulation.dt={cfl_dt()}"], None),
    "dt_10x_cfl": ([f"simulation.dt={10 * cfl_dt()}"], None),
    "zero_iterations": (["simulation.iterations=0"], None),
    "hundred_iterations": (["simulation.iterations=100", "simulation.steps=5"], None),
    "relaxation_tiny": (["physics.relaxation=1e-12"], None),
    "relaxation_huge": (["physics.relaxation=1e12"], None),
    "high_viscosity": (["physics.viscosity.xsph=1.0"], None),
    "high_vorticity": (["physics.vorticity.epsilon=1000.0"], None),
    "far_from_origin": ([], dict(offset=1e4)),
    "single_particle": (["fluid.block.0.max=[0.04,0.04,0.04]"], None),
    "particle_on_wall_and_corner": ([], "wall"),
    "all_in_one_cell": ([], "cell"),
    "two_coincident": ([], "coincident"),
}


def build(case: str, backend: str, extra: Sequence[str] = ()) -> Simulation:
    """The case's simulation on ``backend``, with ``extra`` overrides after the case's own."""
    overrides, layout = CASES[case]
    kwargs = layout if isinstance(layout, dict) else {}
    text = scene_text(**kwargs)
    sim = Simulation(loads_scene(text, overrides=[*overrides, *extra,
                                                  f"simulation.backend={backend}"]))
    x, v = sim.state()
    if layout == "wall":  # exactly on the floor, on a side wall, and in a corner
        x[0] = [0.0, 0.0, 0.0]
        x[1] = [0.6, 0.1, 0.15]
        x[2] = [0.6, 0.6, 0.3]
        v[:3] = [[-1.0, -1.0, -1.0], [2.0, 0.0, 0.0], [1.0, 1.0, 1.0]]
    elif layout == "cell":  # every particle within one grid cell (of size h)
        rng = np.random.default_rng(0)
        x = rng.uniform(0.2, 0.2 + 0.5 * sim.params.h, size=x.shape)
    elif layout == "coincident":
        x[1] = x[0]
        x[5:10] = x[4]
    sim.set_state(x.astype(x.dtype), v)
    return sim


def check_stable(sim: Simulation, steps: int):
    """Every 10 steps: finite, inside the scene's domain box (solver coordinates [0, max - min],
    in the state's precision) and no faster than the solver's speed limit h / dt (within the
    limiter's roundings)."""
    size = np.subtract(sim.scene.get("domain.max"), sim.scene.get("domain.min"))
    speed_limit = sim.params.h / sim.params.dt * (1 + SPEED_LIMIT_TOLERANCE)
    for _ in range(steps // 10):
        sim.advance(10)
        x, v = sim.state()
        assert np.isfinite(x).all() and np.isfinite(v).all()
        assert sim.metrics().outside_domain == 0
        assert (x >= 0).all() and (x <= size.astype(x.dtype)).all(), (x.min(0), x.max(0))
        assert np.linalg.norm(v.astype(np.float64), axis=1).max() <= speed_limit
    rho = sim.backend.frame_density()
    assert np.isfinite(rho).all()


@pytest.mark.parametrize("case", sorted(CASES))
def test_extreme_case_stays_finite_and_inside(case, any_backend):
    """On NumPy and on the gpu backend (its kernels on the host and on a GPU, conftest.py)."""
    sim = build(case, any_backend)
    check_stable(sim, 40 if case != "hundred_iterations" else 10)


def test_far_from_origin_matches_near_origin_in_float32():
    near = build("far_from_origin", "cpu")
    text = scene_text()
    origin = Simulation(loads_scene(text, overrides=["simulation.backend=cpu"]))
    near.advance(20)
    origin.advance(20)
    np.testing.assert_allclose(near.state()[0], origin.state()[0], atol=1e-6)


#: the accelerated iterations (pbfcli/solver.py), each over the whole matrix above
SOLVER_OPTIONS = {
    "omega": ["simulation.solver.omega=1.8"],
    "average": ["simulation.solver.average=true", "simulation.solver.omega=30.0"],
    "chebyshev": ["simulation.solver.chebyshev=true", "simulation.solver.delay=1"],
    "warm_start": ["simulation.solver.warm_start=true"],
    "chebyshev_overestimated": ["simulation.solver.chebyshev=true", "simulation.solver.rho=0.999",
                                "simulation.solver.omega=1.5", "simulation.solver.delay=1"],
}


@pytest.mark.parametrize("option", sorted(SOLVER_OPTIONS))
@pytest.mark.parametrize("case", sorted(CASES))
def test_extreme_case_with_solver_option_stays_finite_and_inside(case, option):
    if option == "warm_start" and case == "zero_iterations":
        with pytest.raises(InputError, match="warm_start"):  # refused before the run
            build(case, "cpu", SOLVER_OPTIONS[option])
        return
    sim = build(case, "cpu", SOLVER_OPTIONS[option])
    check_stable(sim, 40 if case != "hundred_iterations" else 10)


#: the cases that share one kernel build (the others add a term or change the lane count; the
#: solver's code is the same there, and the NumPy matrix above covers them with every option)
ONE_BUILD = sorted(set(CASES) - {"high_viscosity", "high_vorticity", "single_particle"})


@pytest.mark.parametrize("case", ONE_BUILD)
def test_extreme_case_with_every_solver_option_on_the_kernels(case, kernel_backend):
    """Every switch at once (one kernel build): Chebyshev, averaging, a large omega, warm
    start (which needs iterations: zero_iterations runs without it)."""
    warm = [] if case == "zero_iterations" else ["simulation.solver.warm_start=true"]
    sim = build(case, kernel_backend, SOLVER_OPTIONS["chebyshev_overestimated"]
                     + ["simulation.solver.average=true", "simulation.solver.omega=30.0"] + warm)
    check_stable(sim, 40 if case != "hundred_iterations" else 10)
