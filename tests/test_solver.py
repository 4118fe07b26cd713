"""The accelerated iterations (pbfcli/solver.py): the schedule, the GPU backend's kernels against
the NumPy backend stage by stage, faster convergence on a small dam break, and the fallback of a
diverging acceleration recorded in the frame's metrics."""

from __future__ import annotations

import numpy as np
import pytest

from pbfcli import Simulation, loads_scene
from pbfcli.errors import InputError
from pbfcli.params import SimParams
from pbfcli.solver import RHO_AUTO_MAX, ChebyshevSchedule, SolverSettings, chebyshev_weight
from tests.conftest import kernel_device_param
from tests.scenes import DAM_BREAK_SCENE, scene_text
from tests.test_gpu_parity import STAGE_TOL, Lockstep, all_terms_scene, random_cloud, rel_err

#: the solver options the tests exercise: (name, overrides)
OPTIONS = {
    "omega": ["simulation.solver.omega=1.5"],
    "average": ["simulation.solver.average=true", "simulation.solver.omega=12.0"],
    "chebyshev": ["simulation.solver.chebyshev=true", "simulation.solver.delay=1"],
    "chebyshev_rho": ["simulation.solver.chebyshev=true", "simulation.solver.rho=0.9",
                      "simulation.solver.omega=0.9"],
    "warm_start": ["simulation.solver.warm_start=true"],
    "all": ["simulation.solver.chebyshev=true", "simulation.solver.average=true",
            "simulation.solver.omega=20.0", "simulation.solver.warm_start=true"],
}
#: Accelerated iterations amplify round-off differences (float32: 10 x the plain tolerance).
SOLVER_TOL = {"float64": STAGE_TOL["float64"], "float32": 10 * STAGE_TOL["float32"]}

DAM_BREAK = scene_text(base=DAM_BREAK_SCENE)


def test_schedule_follows_wang_2015():
    """Fixed rho: w = 1 for the delay, then 2 / (2 - rho^2), then 4 / (4 - rho^2 w)."""
    schedule = ChebyshevSchedule(SolverSettings(chebyshev=True, rho=0.8, delay=2))
    weights = [schedule.weight(k, 1.0 / (k + 1)) for k in range(5)]
    assert weights[:2] == [1.0, 1.0]
    assert weights[2] == pytest.approx(2 / (2 - 0.64))
    assert weights[3] == pytest.approx(4 / (4 - 0.64 * weights[2]))
    assert weights[4] == pytest.approx(chebyshev_weight(0.8, weights[3], False))
    assert schedule.fallbacks == 0


def test_auto_rho_is_the_plain_residual_ratio_capped():
    schedule = ChebyshevSchedule(SolverSettings(chebyshev=True, delay=3))
    residuals = [1.0, 0.7, 0.5, 0.3]  # ratios 0.7, 0.714...
    weights = [schedule.weight(k, r) for k, r in enumerate(residuals)]
    assert weights[3] == pytest.approx(2 / (2 - (0.5 / 0.7) ** 2))
    schedule = ChebyshevSchedule(SolverSettings(chebyshev=True, delay=1))
    assert schedule.weight(0, 1.0) == 1.0
    assert schedule.weight(1, 0.99) == pytest.approx(2 / (2 - RHO_AUTO_MAX ** 2))
    schedule = ChebyshevSchedule(SolverSettings(chebyshev=True, delay=1))
    schedule.weight(0, 1.0)
    assert schedule.weight(1, 1.5) == 1.0  # Jacobi itself not contracting: no acceleration


def test_growing_residual_falls_back_for_the_rest_of_the_step():
    schedule = ChebyshevSchedule(SolverSettings(chebyshev=True, rho=0.9, delay=1))
    assert [schedule.weight(k, r) for k, r in enumerate([1.0, 0.5])][1] > 1
    assert schedule.weight(2, 0.8) == 1.0 and schedule.fallbacks == 1  # grew after w > 1
    assert schedule.weight(3, 0.1) == 1.0 and schedule.fallbacks == 1  # plain till step end
    assert schedule.weight(0, 1.0) == 1.0 and schedule.weight(1, 0.5) > 1  # a new step


def test_solver_keys_are_validated():
    with pytest.raises(InputError, match="simulation.solver.rho"):
        loads_scene(DAM_BREAK, overrides=["simulation.solver.rho=1.0"])
    with pytest.raises(InputError, match="simulation.solver.omega"):
        loads_scene(DAM_BREAK, overrides=["simulation.solver.omega=0"])
    with pytest.raises(InputError, match="did you mean"):
        loads_scene(DAM_BREAK, overrides=["simulation.solver.chebychev=true"])
    assert SimParams.from_scene(loads_scene(DAM_BREAK)).solver is None  # absent: plain
    warm = ["simulation.solver.warm_start=true"]
    with pytest.raises(InputError, match="iterations >= 2"):
        loads_scene(DAM_BREAK, overrides=warm + ["simulation.iterations=1"])
    with pytest.raises(InputError, match="max_density_error"):
        loads_scene(DAM_BREAK, overrides=warm + ["simulation.max_density_error=0.1"])


def test_disabled_options_are_not_compiled():
    from pbfcli.backends.gpu_backend import grid_layout
    from pbfcli.backends.kernels import KernelVariant, variant_source

    def variant(overrides):
        params = SimParams.from_scene(loads_scene(DAM_BREAK, overrides=overrides))
        return KernelVariant.for_params(params, grid_layout(params, 100).hashed)

    plain = variant([])
    assert not (plain.solver_scale or plain.solver_average or plain.chebyshev)
    assert "pbf_solver_check" not in plain.kernel_names()
    assert "#define PBF_CHEBYSHEV 0" in variant_source(plain)
    cheb = variant(OPTIONS["chebyshev"])
    assert cheb.chebyshev and not cheb.solver_scale and "pbf_solver_check" in cheb.kernel_names()
    assert variant(OPTIONS["average"]).solver_average
    warm = variant(OPTIONS["warm_start"])
    assert warm.warm_start and "pbf_gather_lambda" in warm.kernel_names()
    assert "pbf_gather_lambda" not in cheb.kernel_names()


class SolverLockstep(Lockstep):
    CHECKS = {**Lockstep.CHECKS, "solver_check": (), "warm_start": (("predicted", 1),)}

    def solver_check(self, iteration):
        self.subject.solver_check(iteration)
        self.reference.solver_check(iteration)
        self.stages.append("solver_check")


@pytest.mark.parametrize("kernel_backend, precision, size, option", [
    # on the host, two builds cover every switch (each build costs seconds of g++)
    kernel_device_param("host", "float64", 1.0, "chebyshev"),
    kernel_device_param("host", "float32", 3000.0, "all"),
    *(kernel_device_param("cupy", precision, size, option) for option in sorted(OPTIONS)
      for precision, size in (("float64", 1.0), ("float32", 1.0), ("float32", 3000.0)))],
    indirect=["kernel_backend"])
def test_accelerated_stages_match_numpy(kernel_backend, precision, size, option):
    """Every stage of an all-terms step with the option on, the GPU backend's kernels against
    NumPy's, and the Chebyshev weights of both equal."""
    from pbfcli.backends.gpu_backend import GpuBackend

    scene = all_terms_scene(precision, size)
    scene = loads_scene(scene.given_text, overrides=OPTIONS[option] + ["simulation.iterations=5"])
    params = SimParams.from_scene(scene)
    sim = Simulation(scene, backend="cpu", params=params)
    cpu = sim.backend
    gpu = GpuBackend(params, cpu.n, lanes=4)
    x, v = random_cloud(params, cpu.n, seed=3)
    for b in (gpu, cpu):
        b.set_state(x.astype(params.dtype), v.astype(params.dtype))
    sim.backend = lockstep = SolverLockstep(gpu, cpu, SOLVER_TOL[precision])
    for _ in range(3):  # the warm start's sum crosses two steps' sorts
        sim.step()
        if params.solver.chebyshev:
            state = gpu.dev.download(gpu.solver_state)
            assert state[1] == pytest.approx(cpu._schedule._previous_weight, rel=1e-6)
    assert lockstep.stages.count("apply_delta") == 15
    assert lockstep.stages.count("solver_check") == (15 if params.solver.chebyshev else 0)
    assert lockstep.stages.count("warm_start") == (3 if params.solver.warm_start else 0)
    assert gpu.solver_fallbacks() == cpu.solver_fallbacks()
    assert rel_err(gpu.frame_density(), cpu.frame_density()) < SOLVER_TOL[precision]


def _density_error_after(overrides, steps=30):
    sim = Simulation(loads_scene(DAM_BREAK, overrides=overrides + [f"simulation.steps={steps}"]))
    errors = []
    for _ in range(steps):
        sim.step()
        errors.append(sim.backend.density_error())  # of the last iteration's lambda
    return float(np.mean(errors))


@pytest.mark.parametrize("iterations", [3, 4])
def test_chebyshev_reaches_a_lower_density_error_than_plain(iterations):
    """The dam break's first 30 steps (3,200 particles): at the same iteration count the
    Chebyshev iteration and over-relaxation end every step's solve at a lower density error."""
    its = [f"simulation.iterations={iterations}"]
    plain = _density_error_after(its)
    chebyshev = _density_error_after(its + ["simulation.solver.chebyshev=true"])
    assert chebyshev < 0.8 * plain
    assert _density_error_after(its + ["simulation.solver.omega=1.5"]) < plain
    assert _density_error_after(its + ["simulation.solver.warm_start=true"]) < plain


def test_divergent_acceleration_falls_back_and_is_recorded(tmp_path):
    """rho far too high with an over-relaxed step diverges: the solver notices, finishes the
    step plain, stays finite, and the frames written count the fallbacks."""
    from pbfcli.run import run_scene
    from pbfcli.trajectory import Trajectory

    overrides = ["simulation.iterations=6", "simulation.solver.chebyshev=true",
                 "simulation.solver.rho=0.999", "simulation.solver.omega=1.9",
                 "simulation.solver.delay=1", "simulation.steps=20", "output.fps=50",
                 "simulation.precision=float32"]
    out = tmp_path / "diverge.h5"
    run_scene(loads_scene(DAM_BREAK, overrides=overrides), out)
    with Trajectory(out) as traj:
        fallbacks = traj.metrics()["solver_fallbacks"]
        x = traj.positions(traj.n_frames - 1)
    assert fallbacks.sum() > 0 and fallbacks[0] == 0
    assert np.isfinite(x).all()


def test_a_file_without_the_fallback_metric_reads_as_zero_fallbacks(tmp_path):
    """Files written before solver_fallbacks existed lack its dataset: readers give zeros."""
    import h5py

    from pbfcli.run import run_scene
    from pbfcli.trajectory import Trajectory

    out = tmp_path / "old.h5"
    run_scene(loads_scene(DAM_BREAK, overrides=["simulation.steps=10", "output.fps=100"]), out)
    with h5py.File(out, "r+") as f:
        del f["pbf/metrics/solver_fallbacks"]
    with Trajectory(out) as traj:
        metrics = traj.metrics()
        check = traj.verify()
    assert check.damage is None and check.verified == check.frames == 6
    assert (metrics["solver_fallbacks"] == 0).all() and len(metrics["solver_fallbacks"]) == 6


def test_solver_options_run_on_the_numpy_backend_where_numba_has_none():
    """The Numba cpu path has no solver options: a scene with them runs on the numpy backend,
    and says so, instead of silently dropping them."""
    from pbfcli.backends import numba_available, resolve_backend_name
    from pbfcli.params import SimParams
    from pbfcli.scene import loads_scene
    from tests.conftest import small_scene_text

    plain = SimParams.from_scene(loads_scene(small_scene_text()))
    accelerated = SimParams.from_scene(loads_scene(
        small_scene_text() + "\n[simulation.solver]\nchebyshev = true\n"))
    assert accelerated.solver is not None and plain.solver is None
    name, reason = resolve_backend_name("cpu", accelerated)
    assert name == "numpy" and "[simulation.solver]" in reason
    if numba_available()[0]:
        assert resolve_backend_name("cpu", plain)[0] == "cpu"
