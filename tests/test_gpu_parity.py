"""The GPU backend against the NumPy reference, its kernels on every kernel device.

``kernel_backend`` (tests/conftest.py) runs the gpu backend's own code with its kernels built for
the host (everywhere) and on a CUDA GPU (where there is one): the same tests, the same
``Simulation.step``. Errors are norm-wise, ||gpu - cpu|| / ||cpu||, with tolerances keyed by
precision. Velocities come from (p - x) / dt, a difference that loses digits in float32, so they
are compared on the scale they are computed from: ||dt (v_gpu - v_cpu)|| / ||p||.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from pbfcli.lattice import estimate_particle_count
from pbfcli.params import SimParams
from pbfcli.scene import load_scene, loads_scene
from pbfcli.simulation import Simulation
from tests.conftest import kernel_device_param
from tests.scenes import ALL_TERMS_SCENE, scene_text

CONFIGS = sorted(p for p in (Path(__file__).resolve().parent.parent / "configs").iterdir()
                 if p.suffix in (".toml", ".yaml", ".yml"))
STAGE_TOL = {"float64": 1e-10, "float32": 1e-5}



def rel_err(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert np.isfinite(a).all(), "non-finite GPU values"
    scale = np.linalg.norm(b)
    return float(np.linalg.norm(a - b) / (scale if scale > 0 else 1.0))


def all_terms_text(precision: str, size: float = 1.0, relaxation: float | None = None,
                   changes: dict | None = None) -> str:
    """The all-terms scene (tests/scenes.py) in ``precision``, its domain ``size`` m along x,
    with ``relaxation`` (physics.relaxation's default where None) and ``changes``."""
    from pbfcli.scene import PARAMETERS

    if relaxation is None:
        relaxation = PARAMETERS["physics.relaxation"].default
    return scene_text({"simulation.precision": precision, "physics.relaxation": relaxation,
                       "domain.max": [size, 1.0, 1.0], **(changes or {})}, base=ALL_TERMS_SCENE)


def all_terms_scene(precision: str, size: float = 1.0, relaxation: float | None = None,
                    changes: dict | None = None):
    """:func:`all_terms_text`, loaded."""
    return loads_scene(all_terms_text(precision, size, relaxation, changes))


def pair(scene, backend="gpu"):
    params = SimParams.from_scene(scene)
    gpu = Simulation(scene, backend=backend, params=params)
    cpu = Simulation(scene, backend="numpy", params=params)
    return params, gpu, cpu


def random_cloud(params, n: int, seed: int):
    """A compressed random cloud inside the domain (rho > rho0 for most particles)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.25, 0.6, size=(n, 3))
    v = rng.normal(0.0, 0.5, size=(n, 3))
    return x, v


class Lockstep:
    """Stands in for a simulation's backend: every stage ``Simulation.step`` calls runs on the
    backend under test and on the NumPy reference, and what the stage changed is compared
    (``CHECKS``) before the next one. The step's order stays Simulation.step's own."""

    #: stage -> the arrays it changes, each with its tolerance factor
    CHECKS = {"predict": (("predicted", 1), ("velocity", 1)), "find_neighbors": (),
              "compute_lambda": (("density", 1), ("lambda", 10)),
              "apply_delta": (("delta", 10), ("predicted", 1)),
              "update_velocity": (("velocity", 1),), "apply_vorticity": (("velocity", 1),),
              "apply_viscosity": (("velocity", 1),), "commit_positions": (("position", 1),)}

    def __init__(self, subject, reference, tol: float):
        self.subject, self.reference, self.tol = subject, reference, tol
        self.stages: list[str] = []
        self._p_scale = np.linalg.norm(reference.read("position"))

    @property
    def params(self):  # Simulation reads the step's parameters from its backend
        return self.subject.params

    def __getattr__(self, stage):
        checks = self.CHECKS[stage]

        def run():
            getattr(self.subject, stage)()
            getattr(self.reference, stage)()
            self.stages.append(stage)
            for name, factor in checks:
                err = self.error(name)
                assert err < self.tol * factor, f"{stage}, step stage {len(self.stages)}: " \
                                                f"{name} error {err:.2e}"
        return run

    def error(self, name: str) -> float:
        mine, theirs = self.subject.read(name), self.reference.read(name)
        if name == "velocity":  # on the scale velocities are computed from (dt v ~ dp)
            dt = self.reference.params.dt
            return float(dt * np.linalg.norm(mine - theirs) / self._p_scale)
        return rel_err(mine, theirs)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("size", [1.0, 3000.0], ids=["dense-grid", "hashed-grid"])
@pytest.mark.parametrize("kernel_backend, lanes", [
    *(kernel_device_param("host", lanes) for lanes in (1, 4, 32)),
    *(kernel_device_param("cupy", lanes) for lanes in (1, 4, 8, 32))],
    indirect=["kernel_backend"])
def test_each_stage_matches_numpy(kernel_backend, precision, size, lanes):
    """Every stage of one all-terms step, with one thread per particle and with lane groups
    splitting the neighbour loops over the cells, against the NumPy stage."""
    from pbfcli.backends.gpu_backend import GpuBackend

    scene = all_terms_scene(precision, size)
    params, _, sim = pair(scene, "cpu")
    cpu = sim.backend
    gpu = GpuBackend(params, cpu.n, lanes=lanes)
    assert gpu.variant.lanes == lanes and gpu.variant.hashed_grid == (size > 1.0)
    x, v = random_cloud(params, cpu.n, seed=7)
    for b in (gpu, cpu):
        b.set_state(x.astype(params.dtype), v.astype(params.dtype))
    sim.backend = lockstep = Lockstep(gpu, cpu, STAGE_TOL[precision])
    sim.step()
    assert lockstep.stages == ["predict", "find_neighbors",
                               *["compute_lambda", "apply_delta"] * params.iterations,
                               "update_velocity", "apply_vorticity", "apply_viscosity",
                               "commit_positions"]
    assert rel_err(gpu.frame_density(), cpu.frame_density()) < STAGE_TOL[precision]


#: vorticity confinement (E7) far past sense: its velocity change overflows |v|^2 in the working
#: precision for every particle, so the speed limiter alone decides the velocities
BLOWN_UP_EPSILON = {"float32": 1e30, "float64": 1e200}


def blown_up_scene(precision: str):
    return all_terms_scene(precision, relaxation=1e-6,
                           changes={"physics.vorticity.epsilon": BLOWN_UP_EPSILON[precision]})


def assert_held_at_the_limit(backend) -> None:
    """Velocities finite, none faster than h / dt, every one near it (XSPH, E8, averages the
    limited velocities a little below it), none at rest."""
    speed = np.linalg.norm(backend.read("velocity").astype(np.float64), axis=1)
    limit = backend.params.speed_limit
    assert np.isfinite(speed).all() and speed.max() <= limit * (1 + 1e-5)
    assert speed.min() > 0.8 * limit


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_the_speed_limit_holds_a_blow_up_as_numpy_does(kernel_backend, precision):
    """The limiter of every stage that ends in it (velocity update, E7, E8) against NumPy's,
    on velocities whose |v|^2 overflows: the same velocities, at the limit."""
    scene = blown_up_scene(precision)
    params, gpu, sim = pair(scene, kernel_backend)
    x, v = random_cloud(params, gpu.n_particles, seed=7)
    for s in (gpu, sim):
        s.set_state(x.astype(params.dtype), v.astype(params.dtype))
    sim.backend = Lockstep(gpu.backend, sim.backend, STAGE_TOL[precision])
    sim.step()
    for backend in (sim.backend.subject, sim.backend.reference):
        assert_held_at_the_limit(backend)


def _small(path: Path, target: int = 2500) -> list[str]:
    """Overrides that bring a config to about ``target`` particles, in float64."""
    scene = load_scene(path)
    count = estimate_particle_count(scene)
    spacing = scene.get("fluid.spacing") * max(1.0, (count / target) ** (1 / 3))
    return [f"fluid.spacing={spacing:.6g}", "simulation.precision=float64"]


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_config_20_steps(kernel_backend, path):
    scene = load_scene(path, _small(path))
    _, gpu, cpu = pair(scene, kernel_backend)
    for sim in (gpu, cpu):
        for _ in range(20):
            sim.step()
    xg, vg = gpu.state()
    xc, vc = cpu.state()
    # Not round-off tight: on a lattice with h = 2 s tens of thousands of pairs sit at exactly
    # |p0_i - p0_j| = h, and the pair set is a discontinuous function of p0 there. The backends
    # agree on every tie for equal p0 (same double test as cKDTree), but p0 differs by round-off
    # after the first step (sums in another order), so ties flip; each flip changes a gradient by
    # ~(movement / h)^2. Seen on an H200: 2.5e-8 to 4.3e-6 after 20 steps (float64).
    assert rel_err(xg, xc) < 1e-4
    assert gpu.params.dt * np.linalg.norm(vg - vc) / np.linalg.norm(xc) < 1e-4
    assert rel_err(gpu.backend.frame_density(), cpu.backend.frame_density()) < 1e-3


@functools.lru_cache(maxsize=None)
def _dam_break_500_steps(backend: str) -> tuple[float, float]:
    """(mean average density error, mean energy) of 500 float64 dam-break steps, every 10."""
    path = next(p for p in CONFIGS if p.stem == "dam_break")
    sim = Simulation(load_scene(path, ["simulation.precision=float64"]), backend=backend)
    errors, energies = [], []
    for _ in range(50):
        sim.advance(10)
        metrics = sim.metrics()
        errors.append(metrics.avg_density_error)
        energies.append(metrics.kinetic_energy + metrics.potential_energy)
    assert metrics.outside_domain == 0
    return float(np.mean(errors)), float(np.mean(energies))


@pytest.mark.slow
def test_dam_break_500_steps_metrics_match(kernel_backend):
    """500 steps of the dam break (16,000 particles, float64, graphs of 10 steps): the run's
    density error and energy within 2 % of NumPy's. (The run that collapsed on an H200 before
    the wall-density terms, BENCHMARKS.md.)

    Compared as means over the run (every 10 steps), not at step 500 alone: the splash is
    chaotic, and four NumPy runs whose start differed by 1e-13 m ended 2.4 % apart in step 500's
    average density error (1.2 % in energy) but within 0.5 % in the run's mean (2026-12-15);
    an H100 run with other summation orders ended 4 % from one of them at step 500. (Not at a
    coarser resolution: with 2,000 particles two healthy runs differ by ~8 %, a sampling
    effect.) The NumPy run is made once per session, whatever the devices.
    """
    error_gpu, energy_gpu = _dam_break_500_steps(kernel_backend)
    error_cpu, energy_cpu = _dam_break_500_steps("cpu")
    assert abs(error_gpu - error_cpu) <= 0.02 * max(error_cpu, 1e-3)
    assert abs(energy_gpu - energy_cpu) <= 0.02 * abs(energy_cpu)


def test_two_runs_bitwise_identical_and_graph_equals_eager(any_backend):
    path = next(p for p in CONFIGS if p.stem == "dam_break")
    scene = load_scene(path, _small(path, 4000)[:1])
    runs = []
    for _ in range(2):
        sim = Simulation(scene, backend=any_backend)
        sim.advance(30)  # graph capture of 30 steps
        sim.advance(30)  # replay
        sim.advance(7)  # odd interval: ends with the buffers swapped (capture A)
        sim.advance(7)  # from the swapped buffers: capture B, which swaps them back
        sim.advance(7)  # replay of A: must leave the host's buffer names swapped, as A did
        runs.append(sim.state())
    eager = Simulation(scene, backend=any_backend)
    for _ in range(81):
        eager.step()
    for (xa, va), (xb, vb) in zip(runs[1:] + [eager.state()], runs[:1] * 2):
        assert np.array_equal(xa, xb) and np.array_equal(va, vb)


def _cluster_scene(precision="float64"):
    return loads_scene(scene_text({
        "simulation.steps": 5, "simulation.precision": precision, "simulation.dt": None,
        "simulation.backend": None,
        "fluid.block": [{"min": [0.4, 0.4, 0.4], "max": [0.6, 0.6, 0.6]}],
        "domain.max": [1.0, 1.0, 1.0], "output": None}))


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_dense_cluster_all_in_one_cell(kernel_backend, precision):
    scene = _cluster_scene(precision)
    params, gpu, cpu = pair(scene, kernel_backend)
    rng = np.random.default_rng(3)
    n = gpu.n_particles
    x = 0.55 + rng.uniform(-0.1, 0.1, size=(n, 3)) * params.h  # all in the cell [0.5, 0.6)^3
    v = np.zeros((n, 3))
    for sim in (gpu, cpu):
        sim.set_state(x, v)
        for _ in range(3):
            sim.step()
    xg, vg = gpu.state()
    xc, vc = cpu.state()
    assert np.isfinite(xg).all() and np.isfinite(vg).all()
    assert rel_err(xg, xc) < STAGE_TOL[precision] * 10


def test_coincident_particles_finite_and_match(kernel_backend):
    scene = _cluster_scene()
    params, gpu, cpu = pair(scene, kernel_backend)
    n = gpu.n_particles
    x = np.full((n, 3), 0.5)
    x[: n // 2] += 0.3 * params.h  # two stacks of exactly coincident particles
    v = np.zeros((n, 3))
    for sim in (gpu, cpu):
        sim.set_state(x, v)
        for _ in range(3):
            sim.step()
    xg, vg = gpu.state()
    xc, vc = cpu.state()
    assert np.isfinite(xg).all() and np.isfinite(vg).all()
    assert rel_err(xg, xc) < 1e-10
    assert rel_err(vg, vc) < 1e-8


#: The two knobs that need the host between intervals or iterations, with what they need set.
HOST_KNOBS = {
    "cfl": ['simulation.dt="auto"', "simulation.cfl=0.05"],
    "adaptive": ["simulation.max_density_error=0.5"],
}


@pytest.mark.parametrize("knob", sorted(HOST_KNOBS))
def test_cfl_and_adaptive_solve_match_numpy(kernel_backend, knob):
    """dt = "auto" rewrites the GPU constants in place, and a graph captured before a change
    replays with the new dt; the adaptive solve reads the density error back between
    iterations: both must follow the NumPy backend.

    The lattice is jittered. On an exact lattice many pairs sit at |p_i - p_j| = h and round-off
    flips them (test_every_config_20_steps): there, a 1e-13 nudge of the positions moved this
    scene by 4e-5 m in 3 steps (NumPy against NumPy), and an H100 differed from NumPy by 7e-5.
    Jittered, the same nudge moves it by 5e-12 after 53 steps, so the bound below is tight.
    """
    overrides = [*HOST_KNOBS[knob], "fluid.spacing=0.06", "simulation.duration=0.2",
                 "simulation.precision=float64"]
    path = next(p for p in CONFIGS if p.stem == "dam_break")
    runs = {}
    for backend in ("cpu", kernel_backend):
        sim = Simulation(load_scene(path, overrides), backend=backend)
        x, v = sim.state()
        jitter = np.random.default_rng(7).uniform(-0.05, 0.05, size=x.shape) * 0.06
        sim.set_state(x + jitter, v)
        steps = []
        for _ in range(sim.params.n_frames):
            before = sim.step_count
            sim.advance_frame()
            steps.append(sim.step_count - before)
        if knob == "cfl":
            # three intervals of 3 steps: the third replays the first one's graph (same count,
            # same buffers after an even number of swaps) with a dt of its own
            for dt in (1e-3, 2e-3, 1.5e-3):
                sim.backend.set_time_step(dt)
                sim.advance(3)
        runs[backend] = (steps, sim.time, sim.state()[0])
    if knob == "cfl":
        assert len(set(runs["cpu"][0])) > 2 and min(runs["cpu"][0]) >= 2  # dt changes, graphs
    assert runs["cpu"][0] == runs["gpu"][0] and runs["cpu"][1] == pytest.approx(runs["gpu"][1])
    assert rel_err(runs["gpu"][2], runs["cpu"][2]) < 1e-9


def test_collision_response_keeps_every_particle_inside(any_backend):
    """Collision response alone (enforce_boundaries, a solve of zero iterations) puts particles
    far outside the domain back inside it, past the three obstacles."""
    scene = all_terms_scene("float64")
    sim = Simulation(scene, backend=any_backend)
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.5, 1.5, size=(sim.n_particles, 3))
    sim.set_state(x, np.zeros_like(x))
    sim.backend.enforce_boundaries()
    p = sim.backend.read("predicted")
    assert (p >= 0).all() and (p <= np.asarray(sim.params.domain_size)).all()


def test_the_run_command_on_the_gpu_backend(kernel_backend, cli, tmp_path,
                                            small_scene_text_factory):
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
        assert rel_err(g, c) < 1e-8


def test_the_bench_path_on_the_gpu_backend(kernel_backend):
    from pbfcli.bench import run_bench

    (row,) = run_bench([2000], backend="gpu", precision="float32", steps=20, interval=10)
    assert row.backend == "gpu" and row.timed_steps == 20 and 1800 <= row.particles <= 2200
    assert np.isfinite(row.avg_density_error) and row.avg_density_error < 0.05


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_frame_export_matches_the_host_path(kernel_backend, precision):
    """A frame exported on the device (arrays in original order, world positions added in
    double, metric sums reduced there) holds the bits the host path computes from the same
    state, and metrics equal to its within rounding; the buffers are reused frame after frame."""
    from pbfcli.backends.base import Backend
    from pbfcli.metrics import frame_metrics, metrics_from_sums, reduce_sums

    scene = all_terms_scene(precision, relaxation=1e-6)
    sim = Simulation(scene, backend=kernel_backend)
    buffers = sim.backend.frame_buffers()
    compressed = 0
    for _ in range(3):
        sim.advance(20)  # the block falls 0.2 m onto the floor
        sim.backend.export_frame(buffers).synchronize()
        reference = Backend.frame_buffers(sim.backend)
        Backend.export_frame(sim.backend, reference)
        for name in ("state", "world", "velocity", "density"):
            np.testing.assert_array_equal(getattr(buffers, name), getattr(reference, name),
                                          err_msg=name)
        got = metrics_from_sums(sim.params, reduce_sums(buffers.sums), 0, 0.0, 3).as_dict()
        want = frame_metrics(sim.params, 0, reference.state, reference.velocity,
                             reference.density, time=0.0, iterations=3).as_dict()
        for name, value in want.items():
            assert got[name] == pytest.approx(value, rel=1e-12, abs=1e-12), name
        assert sim.backend.max_speed() == pytest.approx(got["max_speed"], rel=1e-12)
        assert got["kinetic_energy"] > 0
        compressed += got["avg_density_error"] > 0
    assert compressed  # the density-error sums were exercised


def test_the_frame_counts_the_particles_at_the_speed_limit_as_the_host(kernel_backend):
    """The device's at_speed_limit column: particles at, just under (within the tolerance) and
    above h / dt count; slower ones and non-finite ones do not."""
    from pbfcli.backends.base import Backend
    from pbfcli.metrics import frame_metrics, metrics_from_sums, reduce_sums

    scene = all_terms_scene("float32", relaxation=1e-6)
    sim = Simulation(scene, backend=kernel_backend)
    x, v = sim.state()
    limit = sim.params.speed_limit
    direction = np.array([0.6, -0.8, 0.0])
    for i, speed in enumerate([limit, limit * (1 - 3e-5), 2 * limit, 1e30, limit * 0.999]):
        v[i] = speed * direction
    v[5] = np.nan
    sim.backend.set_state(x, v)
    buffers = sim.backend.frame_buffers()
    sim.backend.export_frame(buffers).synchronize()
    got = metrics_from_sums(sim.params, reduce_sums(buffers.sums), 0, 0.0, 3)
    reference = Backend.frame_buffers(sim.backend)
    Backend.export_frame(sim.backend, reference)
    want = frame_metrics(sim.params, 0, reference.state, reference.velocity, reference.density)
    assert got.at_speed_limit == want.at_speed_limit == 4
