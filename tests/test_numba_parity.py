"""The Numba cpu backend against the NumPy reference, stage by stage; its bits independent of the
thread count; resumes bit for bit; how the cpu path is chosen and said; its compile cache.

The NumPy backend is the reference (``backend="numpy"``); ``backend="cpu"`` is the Numba path
wherever Numba imports. Errors are norm-wise with the GPU parity tests' tolerances
(tests/test_gpu_parity.py, whose lockstep runner is reused).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

numba = pytest.importorskip("numba")

from pbfcli import Trajectory, load_scene, loads_scene  # noqa: E402
from pbfcli.backends import create_backend, resolve_backend_name  # noqa: E402
from pbfcli.params import SimParams  # noqa: E402
from pbfcli.run import run_scene  # noqa: E402
from pbfcli.simulation import Simulation  # noqa: E402
from tests.conftest import CONFIGS, assert_same_datasets, small_scene_text  # noqa: E402
from tests.test_gpu_parity import (STAGE_TOL, Lockstep, _cluster_scene,  # noqa: E402
                                   all_terms_scene, all_terms_text, assert_held_at_the_limit,
                                   blown_up_scene, random_cloud, rel_err)

TWO_THREADS = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2,
                                 reason="Numba has one thread here (NUMBA_NUM_THREADS)")


def numba_and_numpy(scene, threads: int | None = None):
    """(params, Numba backend, the NumPy simulation) of a scene, on the same random cloud."""
    params = SimParams.from_scene(scene)
    sim = Simulation(scene, backend="numpy", params=params)
    cpu = sim.backend
    fast = create_backend("cpu", params, cpu.n, threads=threads)
    x, v = random_cloud(params, cpu.n, seed=7)
    for b in (fast, cpu):
        b.set_state(x.astype(params.dtype), v.astype(params.dtype))
    return params, fast, sim


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("size", [1.0, 3000.0], ids=["dense-grid", "sparse-grid"])
def test_each_stage_matches_numpy(precision, size):
    """Every stage of one step with every term (tensile, vorticity, viscosity, three obstacles,
    restitution and friction) against the NumPy stage; the domain of 3 km has too many cells
    for a table, so its cells are found by binary search."""
    from pbfcli.backends.cpu_backend import CpuBackend

    params, fast, sim = numba_and_numpy(all_terms_scene(precision, size))
    assert isinstance(fast, CpuBackend) and fast.layout.hashed == (size > 1.0)
    reference = sim.backend
    sim.backend = lockstep = Lockstep(fast, reference, STAGE_TOL[precision])
    sim.step()
    assert lockstep.stages == ["predict", "find_neighbors",
                               *["compute_lambda", "apply_delta"] * params.iterations,
                               "update_velocity", "apply_vorticity", "apply_viscosity",
                               "commit_positions"]
    assert rel_err(fast.frame_density(), reference.frame_density()) < STAGE_TOL[precision]


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_the_speed_limit_holds_a_blow_up_as_numpy_does(precision):
    """The limiter of every stage that ends in it (velocity update, E7, E8) against NumPy's,
    on velocities whose |v|^2 overflows: the same velocities, at the limit."""
    params, fast, sim = numba_and_numpy(blown_up_scene(precision))
    reference = sim.backend
    sim.backend = Lockstep(fast, reference, STAGE_TOL[precision])
    sim.step()
    for backend in (fast, reference):
        assert_held_at_the_limit(backend)


def test_a_term_that_is_off_is_not_compiled_for_the_scene():
    """Without vorticity and viscosity their loops are neither warmed up nor run."""
    from pbfcli.backends import cpu_backend as nb

    scene = load_scene(CONFIGS / "dam_break.toml", ["fluid.spacing=0.06"])
    sim = Simulation(scene, backend="cpu")
    assert not sim.backend.vorticity and not sim.backend.viscosity
    assert nb._vorticity_omega not in sim.backend._kernels()
    assert nb._viscosity not in sim.backend._kernels()
    sim.advance(2)
    assert sim.params.stages()[-1] == "commit_positions"


@TWO_THREADS
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_bits_do_not_depend_on_the_thread_count(precision):
    """Five all-terms steps (2,744 particles) on one thread and on two give the same bits."""
    scene = loads_scene(all_terms_text(precision), overrides=["fluid.spacing=0.03"])
    runs = []
    for threads in (1, 2):
        params, fast, _ = numba_and_numpy(scene, threads=threads)
        sim = Simulation(scene, backend="cpu", params=params)
        sim.backend = fast
        for _ in range(5):
            sim.step()
        assert fast.threads == numba.get_num_threads() == threads
        runs.append((*fast.get_state(), fast.frame_density()))
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def test_twenty_steps_of_a_config_follow_numpy():
    """The dam break (float64, jittered: no pairs at exactly h) for 20 steps."""
    scene = load_scene(CONFIGS / "dam_break.toml", ["fluid.spacing=0.06",
                                                     "simulation.precision=float64"])
    runs = {}
    for backend in ("cpu", "numpy"):
        sim = Simulation(scene, backend=backend)
        x, v = sim.state()
        jitter = np.random.default_rng(7).uniform(-0.05, 0.05, size=x.shape) * 0.06
        sim.set_state(x + jitter, v)
        sim.advance(20)
        runs[backend] = (*sim.state(), sim.backend.frame_density())
    (xa, va, ra), (xb, vb, rb) = runs["cpu"], runs["numpy"]
    assert rel_err(xa, xb) < 1e-9 and rel_err(ra, rb) < 1e-9
    assert sim.params.dt * np.linalg.norm(va - vb) / np.linalg.norm(xb) < 1e-9


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_dense_cluster_all_in_one_cell(precision):
    scene = _cluster_scene(precision)
    params = SimParams.from_scene(scene)
    sims = [Simulation(scene, backend=b, params=params) for b in ("cpu", "numpy")]
    n = sims[0].n_particles
    rng = np.random.default_rng(3)
    x = 0.55 + rng.uniform(-0.1, 0.1, size=(n, 3)) * params.h
    for sim in sims:
        sim.set_state(x, np.zeros((n, 3)))
        sim.advance(3)
    (xa, va), (xb, _) = sims[0].state(), sims[1].state()
    assert np.isfinite(xa).all() and np.isfinite(va).all()
    assert rel_err(xa, xb) < STAGE_TOL[precision] * 10


def test_coincident_particles_finite_and_match():
    scene = _cluster_scene()
    params = SimParams.from_scene(scene)
    sims = [Simulation(scene, backend=b, params=params) for b in ("cpu", "numpy")]
    n = sims[0].n_particles
    x = np.full((n, 3), 0.5)
    x[: n // 2] += 0.3 * params.h
    for sim in sims:
        sim.set_state(x, np.zeros((n, 3)))
        sim.advance(3)
    (xa, va), (xb, vb) = sims[0].state(), sims[1].state()
    assert np.isfinite(xa).all() and np.isfinite(va).all()
    assert rel_err(xa, xb) < 1e-10 and rel_err(va, vb) < 1e-8


class _StopAfter:
    """A run's ``stop`` that is set from its ``calls``-th frame boundary on."""

    def __init__(self, calls: int):
        self.calls = calls

    def is_set(self) -> bool:
        self.calls -= 1
        return self.calls < 0


@pytest.mark.parametrize("backend", ["cpu", "numpy"])
def test_a_stopped_run_resumed_gives_the_uninterrupted_file(backend, tmp_path):
    scene = loads_scene(small_scene_text(steps=40, precision="float32"))
    whole, part = tmp_path / "whole.h5", tmp_path / "part.h5"
    run_scene(scene, whole, backend=backend, on_warning=lambda line: None)
    with pytest.raises(KeyboardInterrupt):
        run_scene(scene, part, backend=backend, stop=_StopAfter(7),
                  on_warning=lambda line: None)
    with Trajectory(part) as traj:
        assert 0 < traj.n_frames < 21 and traj.attrs["backend"] == backend
    run_scene(scene, part, backend=backend, resume=True, on_warning=lambda line: None)
    assert_same_datasets(whole, part)


def test_the_cpu_backend_says_which_path_and_how_many_threads(cli, tmp_path):
    name, reason = resolve_backend_name("cpu")
    assert name == "cpu" and "Numba" in reason and re.search(r"\b\d+ threads? \(of \d+", reason)
    assert resolve_backend_name("numpy")[0] == "numpy"
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=4))
    result = cli("run", scene, "-o", tmp_path / "out.h5", "--backend", "cpu")  # -q hides it
    assert result.exit_code == 0, result.output
    assert "Numba" in result.stderr and re.search(r"\b\d+ threads? \(of", result.stderr)
    with Trajectory(tmp_path / "out.h5") as traj:
        assert traj.attrs["backend"] == "cpu" and re.search(r"\b\d+ threads?\b",
                                                            traj.attrs["device"])
    result = cli("run", scene, "-o", tmp_path / "ref.h5", "--backend", "numpy")
    assert result.exit_code == 0, result.output
    assert "NumPy" in result.stderr
    result = cli("run", scene, "-o", tmp_path / "ref.h5", "-q", "--backend", "cpu", "--resume")
    assert result.exit_code == 2 and "--backend numpy" in result.stderr


def test_bench_reports_the_cpu_path_and_its_compile_time(cli):
    result = cli("bench", "--counts", "500", "--steps", "2", "--backend", "cpu")
    assert result.exit_code == 0, result.output
    assert re.search(r"\b\d+ threads? \(of \d+", result.output) and "JIT" in result.output


def test_a_nan_position_is_sorted_into_a_cell_of_the_table():
    """A NaN (a blown-up run, stopped by the run's checks) must not index outside the cell
    table: it goes to cell 0 and the step finishes."""
    scene = loads_scene(small_scene_text(steps=2))
    sim = Simulation(scene, backend="cpu")
    x, v = sim.state()
    x[3] = np.nan
    sim.set_state(x, v)
    sim.step()
    x, _ = sim.state()
    assert np.isnan(x[3]).all() and np.isfinite(np.delete(x, 3, axis=0)).all()
