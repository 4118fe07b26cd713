"""The CUDA kernels' arithmetic against the NumPy backend, on the CPU (tests/host_kernels.py).

The same seeded random clouds and all-terms scene as the GPU stage test (tensile correction,
vorticity, viscosity, three obstacle kinds, walls), dense and hashed grid, float64 and float32:
every stage's kernel, run as C++ on the host, must give what the NumPy stage gives. CI has no
GPU; this is where a formula in kernels/*.cu that disagrees with the reference shows first.
"""

from __future__ import annotations

import numpy as np
import pytest

from pbfcli.backends.abi import pack_consts, pack_obstacles
from pbfcli.backends.cupy_backend import grid_layout
from pbfcli.backends.kernels import KernelVariant
from pbfcli.params import SimParams
from pbfcli.simulation import Simulation
from pbfcli.metrics import density_error, kinetic_energy, potential_energy
from pbfcli.scene import load_scene
from tests.conftest import CONFIGS
from tests.host_kernels import GXX, HostKernels, HostSimulation, as4, cell_keys, sorted_grid
from tests.test_gpu_parity import STAGE_TOL, all_terms_scene, random_cloud, rel_err

pytestmark = pytest.mark.skipif(GXX is None, reason="g++ not on PATH")


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("size", [1.0, 3000.0], ids=["dense-grid", "hashed-grid"])
@pytest.mark.parametrize("lanes", [1, 4, 32])
def test_every_kernel_matches_the_numpy_stage(precision, size, lanes):
    """One thread per particle, and lane groups splitting the neighbour loops."""
    scene = all_terms_scene(precision, size)
    params = SimParams.from_scene(scene)
    cpu = Simulation(scene, backend="cpu", params=params).backend
    n, dt, tol = cpu.n, params.dtype, STAGE_TOL[precision]
    dims, n_buckets, hashed, inv_cell = grid_layout(params, n)
    assert hashed == (size > 1.0)
    variant = KernelVariant.for_params(params, hashed_grid=hashed, lanes=lanes)
    kernels = HostKernels(variant)
    consts = pack_consts(params, grid_layout(params, n))
    obstacles = pack_obstacles(params)
    launch = kernels.launch

    x, v = random_cloud(params, n, seed=7)
    x, v = x.astype(dt), v.astype(dt)
    cpu.set_state(x, v)
    x4, v4, p4 = as4(x, dt), as4(v, dt), np.zeros((n, 4), dtype=dt)
    key = np.zeros(n, dtype=np.int32)
    count = np.zeros(n_buckets, dtype=np.int32)

    cpu.predict()
    launch("pbf_predict", n, n, consts, x4, v4, p4, key, count)
    assert rel_err(p4[:, :3], cpu.read("predicted")) < tol
    assert rel_err(v4[:, :3], cpu.read("velocity")) < tol
    assert np.array_equal(key, cell_keys(p4, dims, n_buckets, hashed, inv_cell))
    assert np.array_equal(count, np.bincount(key, minlength=n_buckets))

    # the GPU's sorted order (grid.cu): every array below is in it, compared through `order`
    cpu.find_neighbors()
    order, start = sorted_grid(key, np.arange(n), n_buckets)
    x4, v4, p0 = x4[order].copy(), v4[order].copy(), p4[order].copy()
    p = p0.copy()
    lam, rho = np.zeros(n, dtype=dt), np.zeros(n, dtype=dt)
    for iteration in range(params.iterations):
        cpu.compute_lambda()
        launch("pbf_lambda", n, n, consts, obstacles, p0, p, start, lam, rho)
        assert rel_err(rho, cpu.read("density")[order]) < tol, iteration
        assert rel_err(lam, cpu.read("lambda")[order]) < tol * 10, iteration
        cpu.apply_delta()
        p_out, delta = np.zeros_like(p), np.zeros_like(p)
        launch("pbf_delta", n, n, consts, obstacles, p0, p, start, lam, p_out, delta)
        assert rel_err(delta[:, :3], cpu.read("delta")[order]) < tol * 10, iteration
        assert rel_err(p_out[:, :3], cpu.read("predicted")[order]) < tol, iteration
        p = p_out

    p_scale = np.linalg.norm(cpu.read("position"))

    def velocity_error() -> float:  # on the scale velocities are computed from (dt v ~ dp)
        return params.dt * np.linalg.norm(v4[:, :3] - cpu.read("velocity")[order]) / p_scale

    cpu.update_velocity()
    launch("pbf_update_velocity", n, n, consts, obstacles, x4, p, v4)
    assert velocity_error() < tol, "update_velocity"
    cpu.apply_vorticity()
    omega = np.zeros_like(p)
    launch("pbf_vorticity_omega", n, n, consts, p0, p, start, v4, omega)
    launch("pbf_vorticity_apply", n, n, consts, p0, p, start, omega, v4)
    assert velocity_error() < tol, "vorticity"
    cpu.apply_viscosity()
    v_out = np.zeros_like(v4)
    launch("pbf_viscosity", n, n, consts, p0, p, start, v4, v_out)
    v4 = v_out
    assert velocity_error() < tol, "viscosity"
    cpu.commit_positions()
    launch("pbf_commit", n, n, x4, p)
    assert rel_err(x4[:, :3], cpu.read("position")[order]) < tol

    # frame density: a grid of its own at x
    frame_keys = cell_keys(x4, dims, n_buckets, hashed, inv_cell)
    frame_order, frame_start = sorted_grid(frame_keys, order, n_buckets)
    positions = x4[frame_order].copy()
    frame_rho = np.zeros(n, dtype=dt)
    launch("pbf_density", n, n, consts, obstacles, positions, frame_start, frame_rho)
    assert rel_err(frame_rho, cpu.frame_density()[order][frame_order]) < tol


def test_collide_keeps_every_particle_inside():
    scene = all_terms_scene("float64")
    params = SimParams.from_scene(scene)
    n = 64
    dims, n_buckets, hashed, inv_cell = grid_layout(params, n)
    kernels = HostKernels(KernelVariant.for_params(params, hashed_grid=hashed))
    rng = np.random.default_rng(1)
    p = as4(rng.uniform(-0.5, 1.5, size=(n, 3)), np.float64)
    out = np.zeros_like(p)
    kernels.launch("pbf_collide", n, n, pack_consts(params, grid_layout(params, n)),
                   pack_obstacles(params), p, out)
    assert (out[:, :3] >= 0).all() and (out[:, :3] <= np.asarray(params.domain_size)).all()


@pytest.mark.slow
def test_dam_break_500_steps_on_the_kernels_matches_numpy():
    """The GPU test's 500-step dam break (float64, 16,000 particles), with the GPU's kernels run
    on the host: density error and energy must follow the NumPy backend within 2 %, as the GPU
    must. (Not at a coarser resolution: with 2,000 particles the average density error of two
    healthy runs of this chaotic flow differs by ~8 %, a sampling effect, not a defect.)"""
    scene = load_scene(CONFIGS / "dam_break.toml", ["simulation.precision=float64"])
    params = SimParams.from_scene(scene)
    cpu = Simulation(scene, backend="cpu", params=params)
    host = HostSimulation(params, *cpu.state())
    for _ in range(500):
        host.step()
        cpu.step()
    (xh, vh), (xc, vc) = host.state(), cpu.state()
    assert np.isfinite(xh).all() and np.isfinite(vh).all()
    assert (xh >= 0).all() and (xh <= np.asarray(params.domain_size)).all()
    errors = []
    for x, v in ((xh, vh), (xc, vc)):
        cpu.backend.set_state(x, v)
        errors.append(density_error(cpu.backend.frame_density(), params.rest_density)[0])
    assert abs(errors[0] - errors[1]) <= 0.02 * max(errors[1], 1e-3), errors
    energy = [kinetic_energy(v, params.mass) + potential_energy(x, params.mass, params.gravity)
              for x, v in ((xh, vh), (xc, vc))]
    assert abs(energy[0] - energy[1]) <= 0.02 * abs(energy[1]), energy
