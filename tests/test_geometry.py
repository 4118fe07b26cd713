"""Mesh obstacles and kinematic motion: the distance field against the exact one, a mesh sphere
against the analytic sphere, motion against its derivative, the three backends against each
other (NumPy reference, Numba, the CUDA kernels on the host and on a GPU), resume, bad input
and the extremes."""

from __future__ import annotations

import math
import os
import shutil
import subprocess

import numpy as np
import pytest

from pbfcli.backends.kernels import KernelVariant, variant_source
from pbfcli.mesh import SDF_CELLS_PER_H, mesh_sdf, sample_sdf
from pbfcli.motion import Motion
from pbfcli.params import SimParams
from pbfcli.scene import loads_scene
from pbfcli.shapes import obstacle_distance, surface_velocity
from pbfcli.simulation import Simulation
from tests.conftest import assert_one_line_error
from tests import scenes


def mesh_extra():
    """trimesh (with rtree), the mesh extra: a test that needs it skips without it."""
    pytest.importorskip("rtree")
    return pytest.importorskip("trimesh")

NVCC = shutil.which("nvcc")


@pytest.fixture(scope="module")
def sphere_obj(tmp_path_factory):
    """A unit icosphere (1,280 faces) as OBJ, in a folder of its own (its SDF cache beside)."""
    trimesh = mesh_extra()
    folder = tmp_path_factory.mktemp("meshes")
    path = folder / "ball.obj"
    path.write_text(trimesh.exchange.obj.export_obj(
        trimesh.creation.icosphere(subdivisions=3, radius=1.0), include_normals=False))
    return path


def scene_text(obstacle: str, steps: int = 20, precision: str = "float64", extra: str = "",
               backend: str = "cpu") -> str:
    """The obstacle tank (tests/scenes.py) with its steps, precision and backend, then the TOML
    ``extra`` and an ``[[obstacle]]`` of the TOML keys ``obstacle``."""
    tank = scenes.scene_text({"simulation.steps": steps, "simulation.precision": precision,
                              "simulation.backend": backend}, base=scenes.OBSTACLE_TANK)
    return tank + extra + "\n[[obstacle]]\n" + obstacle


def mesh_ball(path, center=(0.2, 0.08, 0.12), radius=0.07, motion: str = "") -> str:
    return (f'type = "mesh"\npath = "{path}"\nscale = {radius}\n'
            f"translate = {list(center)}\n" + motion)


MOVING = """
[domain.piston]
face = "-x"
motion = { type = "oscillate", axis = [1.0, 0.0, 0.0], amplitude = 0.02, period = 0.5 }
"""
PADDLE = ('type = "box"\nmin = [0.15, 0.02, 0.1]\nmax = [0.25, 0.3, 0.14]\n'
          'motion = { type = "rotate", axis = [0.0, 1.0, 0.0], center = [0.2, 0.0, 0.12], '
          "angular_velocity = 4.0 }\n")


# ---------------------------------------------------------------------------------- the field
def test_sampled_field_is_the_exact_distance_of_a_sphere(sphere_obj):
    h = 0.08
    mesh = mesh_extra().load_mesh(str(sphere_obj))
    mesh.apply_scale(0.1)
    sdf = sample_sdf(mesh, h / SDF_CELLS_PER_H, h, np.zeros(3))
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.18, 0.18, size=(3, 4000))
    dist, normal = sdf.distance(p)
    r = np.linalg.norm(p, axis=0)
    near = np.abs(r - 0.1) < h / 2  # the band the collisions and the wall terms read
    # faceting of the 1,280-face sphere (its faces lie up to 7e-4 m inside the sphere) plus the
    # trilinear error of a grid of dx = 0.02 m on a radius of 0.1 m: small against h = 0.08 m
    error = np.abs(dist - (r - 0.1))[near]
    assert error.max() < 2.5e-3 and error.mean() < 1e-3
    cos = np.einsum("ij,ij->j", normal, p / r)[near]
    assert cos.min() > 0.97  # normals within 14 degrees, mostly far better
    assert np.median(cos) > 0.995  # half within 6 degrees
    far = np.array([[1.0], [0.0], [0.0]])  # outside the grid: distance keeps growing
    assert sdf.distance(far)[0][0] == pytest.approx(0.9, abs=2e-3)


def test_field_is_cached_by_content_and_transform(sphere_obj, monkeypatch):
    import pbfcli.mesh as mesh_module

    first = mesh_sdf(sphere_obj, "obstacle[0].path", "<t>", 0.08, (0, 0, 0), scale=0.05)
    cached = list((sphere_obj.parent / ".pbf-sdf").glob("*.npz"))
    assert cached

    def refuse(*args, **kwargs):
        raise AssertionError("the cached field was sampled again")

    monkeypatch.setattr(mesh_module, "sample_sdf", refuse)
    again = mesh_sdf(sphere_obj, "obstacle[0].path", "<t>", 0.08, (0, 0, 0), scale=0.05)
    np.testing.assert_array_equal(first.values, again.values)
    with pytest.raises(AssertionError, match="sampled again"):  # another scale: another key
        mesh_sdf(sphere_obj, "obstacle[0].path", "<t>", 0.08, (0, 0, 0), scale=0.06)



def test_a_run_reads_each_mesh_field_once(sphere_obj, tmp_path, monkeypatch):
    """A run derives its parameters more than once (warnings, the simulation): each mesh
    obstacle's field is still read once, and a file changed on disk is read again."""
    import pbfcli.params as params_module
    from pbfcli.run import run_scene

    mesh = tmp_path / "ball.obj"  # a path of its own: no earlier test has read it
    mesh.write_bytes(sphere_obj.read_bytes())
    reads = []

    def counted(path, *args, **kwargs):
        reads.append(path)
        return mesh_sdf(path, *args, **kwargs)

    monkeypatch.setattr(params_module, "mesh_sdf", counted)
    two = (mesh_ball(mesh, center=(0.1, 0.08, 0.12), radius=0.05) + "\n[[obstacle]]\n"
           + mesh_ball(mesh, center=(0.3, 0.08, 0.12), radius=0.05))
    scene = loads_scene(scene_text(two, steps=2, backend="numpy"))
    run_scene(scene, tmp_path / "run.h5", on_warning=lambda line: None)
    assert len(reads) == 2  # one per mesh obstacle
    SimParams.from_scene(scene)
    assert len(reads) == 2
    mesh.write_text(mesh.read_text() + "\n")  # another file now: its field is read again
    os.utime(mesh, ns=(1, 1))
    SimParams.from_scene(scene)
    assert len(reads) == 4


# ---------------------------------------------------------------------------------- mesh = sphere
def test_a_mesh_sphere_behaves_as_the_analytic_sphere(sphere_obj):
    """The same ball as a mesh and as type = "sphere": wall-density completion at the start
    within 1 % of rho0, and after 25 steps (0.1 s, the fluid falling onto it) positions within
    0.1 spacing. The ball is coarse on purpose (radius 1.75 h, grid spacing h / 4): the mesh's
    faceting and the trilinear field put its surface up to 2.5e-3 m (h / 30) off the sphere."""
    analytic = 'type = "sphere"\ncenter = [0.2, 0.08, 0.12]\nradius = 0.07\n'
    runs = {}
    for name, obstacle in (("sphere", analytic), ("mesh", mesh_ball(sphere_obj))):
        sim = Simulation(loads_scene(scene_text(obstacle)), backend="cpu")
        rho = sim.backend.frame_density()
        sim.advance(25)
        runs[name] = rho, sim.state()[0]
    (rho_s, x_s), (rho_m, x_m) = runs["sphere"], runs["mesh"]
    assert np.abs(rho_s - rho_m).max() < 1e-2 * 1000.0
    assert np.abs(rho_s - rho_m).mean() < 1e-3 * 1000.0
    assert np.abs(x_s - x_m).max() < 0.1 * 0.04
    assert np.abs(x_s - x_s[0]).max() > 0.02  # the fluid did move


# ---------------------------------------------------------------------------------- motion
@pytest.mark.parametrize("table", [
    {"type": "oscillate", "axis": [1.0, 1.0, 0.0], "amplitude": 0.03, "period": 0.7},
    {"type": "rotate", "axis": [0.0, 1.0, 1.0], "center": [0.2, 0.1, 0.0],
     "angular_velocity": 3.0},
    {"type": "keyframes", "times": [0.0, 0.3, 0.8], "positions": [[0, 0, 0], [0.1, 0, 0],
                                                                    [0.1, 0.05, 0]],
     "angles": [0.0, 30.0, 10.0], "axis": [0, 0, 1], "center": [0.1, 0.1, 0.1],
     "interpolation": "smooth"},
    {"type": "keyframes", "times": [0.0, 0.3, 0.8], "positions": [[0, 0, 0], [0.1, 0, 0],
                                                                    [0.1, 0.05, 0]]},
], ids=["oscillate", "rotate", "keyframes-smooth", "keyframes-linear"])
def test_motion_velocity_is_the_derivative_of_the_pose(table):
    motion = Motion.from_table(table, np.zeros(3))
    rng = np.random.default_rng(2)
    body = rng.uniform(-0.3, 0.3, size=(3, 20))
    for t in (0.05, 0.2, 0.5, 0.61):
        eps = 1e-6
        pose = motion.pose(t)
        assert np.allclose(pose.rotation @ pose.rotation.T, np.eye(3), atol=1e-12)
        moved = (motion.pose(t + eps).to_solver(body) - motion.pose(t - eps).to_solver(body)) \
            / (2 * eps)
        at = pose.to_solver(body)
        np.testing.assert_allclose(pose.surface_velocity(at), moved, atol=1e-6)
        np.testing.assert_allclose(pose.to_body(at), body, atol=1e-12)
        assert np.all(np.abs(moved) <= motion.max_speed(1.0) + 1e-6)
    start = motion.pose(0.0)
    if table["type"] != "keyframes":  # oscillate and rotate start from the scene's pose
        np.testing.assert_allclose(start.rotation, np.eye(3), atol=1e-15)
        np.testing.assert_allclose(start.translation, 0, atol=1e-15)


def test_a_moving_surface_carries_the_fluid_it_touches():
    """A particle resting on a piston that moves into the fluid leaves with the piston's
    velocity (restitution and friction relative to the surface)."""
    scene = loads_scene(scene_text(PADDLE, extra=MOVING))
    params = SimParams.from_scene(scene)
    piston = params.obstacles[-1]
    pose = piston.pose(0.0)  # at t = 0 the piston moves at its fastest, +x
    # its mean position: its outward travel plus h (the fixed face stays out of reach)
    p = np.array([[0.02 + params.h], [0.3], [0.1]])
    dist, normal = obstacle_distance(piston, p, pose)
    assert dist[0] == pytest.approx(0.0, abs=1e-12) and normal[0, 0] == 1.0
    assert surface_velocity(pose, p)[0, 0] == pytest.approx(0.02 * 2 * math.pi / 0.5)


# ---------------------------------------------------------------------------------- parity
def _parity_scene(sphere_obj, precision):
    ball = mesh_ball(sphere_obj, center=(0.3, 0.08, 0.12), radius=0.06, motion=(
        'motion = { type = "keyframes", times = [0.0, 0.05, 0.1], positions = [[0, 0, 0], '
        "[-0.02, 0.01, 0], [0, 0.03, 0]], interpolation = \"smooth\" }\n"))
    return loads_scene(scene_text(PADDLE, steps=20, precision=precision, extra=MOVING)
                       + "\n[[obstacle]]\n" + ball)


def _run(scene, backend, frames=2):
    sim = Simulation(scene, backend=backend)
    for _ in range(frames):
        sim.advance(10)  # two intervals: the GPU backend captures and replays each
    return sim.state(), sim.backend.frame_density()


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_numba_follows_numpy_with_meshes_and_motion(sphere_obj, precision):
    scene = _parity_scene(sphere_obj, precision)
    (x, v), rho = _run(scene, "numpy")
    (xn, vn), rhon = _run(scene, "cpu")
    tol = 1e-10 if precision == "float64" else 2e-3
    assert np.abs(x - xn).max() < tol * 0.4
    assert np.abs(rho - rhon).max() < tol * 1000.0


def test_numba_distance_and_normal_equal_numpy(sphere_obj):
    from pbfcli.backends.cpu_backend import CpuBackend, _obstacle_distance

    params = SimParams.from_scene(_parity_scene(sphere_obj, "float64"))
    backend = CpuBackend(params, 1)
    backend.place_boundaries(0.07)
    rng = np.random.default_rng(3)
    p = rng.uniform(0.0, 0.4, size=(3, 500))
    for k, (obs, pose) in enumerate(zip(params.obstacles, backend.poses)):
        dist, normal = obstacle_distance(obs, p, pose)
        for i in range(p.shape[1]):
            d, *n = _obstacle_distance(backend.obstacles, k, *p[:, i])
            assert d == pytest.approx(dist[i], abs=1e-12)
            np.testing.assert_allclose(n, normal[:, i], atol=1e-12)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_cuda_kernels_follow_numpy_with_meshes_and_motion(sphere_obj, kernel_backend,
                                                          precision):
    scene = _parity_scene(sphere_obj, precision)
    (x, v), rho = _run(scene, "numpy")
    (xg, vg), rhog = _run(scene, kernel_backend)
    tol = 1e-10 if precision == "float64" else 2e-3
    assert np.abs(x - xg).max() < tol * 0.4
    assert np.abs(rho - rhog).max() < tol * 1000.0


def test_a_resumed_moving_scene_continues_bit_for_bit():
    scene = loads_scene(scene_text(PADDLE, extra=MOVING, precision="float32"))
    whole = Simulation(scene, backend="cpu")
    for _ in range(3):
        whole.advance(7)
    first = Simulation(scene, backend="cpu")
    first.advance(7)
    x, v = first.state()
    resumed = Simulation(scene, backend="cpu")
    resumed.set_state(x, v, first.step_count, time=first.time)
    for _ in range(2):
        resumed.advance(7)
    for a, b in zip(whole.state(), resumed.state()):
        np.testing.assert_array_equal(a, b)


def test_a_stopped_moving_run_resumed_gives_the_uninterrupted_file(tmp_path):
    from pbfcli.run import run_scene
    from pbfcli.trajectory import Trajectory
    from tests.conftest import assert_same_datasets
    from tests.test_numba_parity import _StopAfter

    scene = loads_scene(scene_text(PADDLE, steps=30, extra=MOVING, precision="float32"))
    whole, part = tmp_path / "whole.h5", tmp_path / "part.h5"
    run_scene(scene, whole, backend="cpu", on_warning=lambda line: None)
    with pytest.raises(KeyboardInterrupt):
        run_scene(scene, part, backend="cpu", stop=_StopAfter(4), on_warning=lambda line: None)
    with Trajectory(part) as traj:
        assert 0 < traj.n_frames < 16
    run_scene(scene, part, backend="cpu", resume=True, on_warning=lambda line: None)
    assert_same_datasets(whole, part)


# ---------------------------------------------------------------------------------- kernels
def test_a_scene_without_motion_or_mesh_compiles_none_of_it():
    plain = KernelVariant(obstacles=True)
    assert "pbf_move_boundaries" not in plain.kernel_names()
    assert "#define PBF_MOTION 0" in plain.defines() and "#define PBF_MESH 0" in plain.defines()
    on = KernelVariant(obstacles=True, motion=True, mesh=True)
    assert "pbf_move_boundaries" in on.kernel_names()
    assert set(plain.kernel_names()) == set(on.kernel_names()) - {"pbf_move_boundaries"}


def _preprocessed(variant) -> str:
    from tests.host_device import GXX, PRELUDE
    if GXX is None:
        pytest.skip("g++ not on PATH")
    out = subprocess.run([GXX, "-std=c++20", "-E", "-P", "-x", "c++", "-"],
                         input=PRELUDE + variant_source(variant), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_the_preprocessed_kernels_of_a_static_scene_have_no_motion_or_mesh_code():
    code = _preprocessed(KernelVariant(obstacles=True))
    assert "mesh_distance" not in code and "surface_velocity" not in code
    assert "pbf_move_boundaries" not in code
    code = _preprocessed(KernelVariant(obstacles=True, motion=True, mesh=True))
    assert "mesh_distance" in code and "surface_velocity" in code


@pytest.mark.skipif(NVCC is None, reason="nvcc not on PATH")
@pytest.mark.parametrize("variant", [KernelVariant(obstacles=True, motion=True, mesh=True),
                                     KernelVariant(obstacles=True, motion=True, mesh=True,
                                                   double=True, lanes=4)], ids=lambda v: v.tag)
def test_motion_and_mesh_variants_compile_for_sm90(variant, tmp_path):
    source = tmp_path / f"{variant.tag}.cu"
    source.write_text(variant_source(variant))
    result = subprocess.run([NVCC, "-std=c++17", "-arch=sm_90", "-c", str(source), "-o",
                             str(tmp_path / "k.o")], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]


# ---------------------------------------------------------------------------------- bad input
def _write_scene(tmp_path, obstacle: str, extra: str = "") -> str:
    path = tmp_path / "scene.toml"
    path.write_text(scene_text(obstacle, extra=extra))
    return str(path)


@pytest.mark.parametrize("mesh_text, needles", [
    (None, ["obstacle[0].path", "no such mesh file"]),
    ("", ["obstacle[0].path", "no triangles"]),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n",
     ["obstacle[0].path", "not watertight"]),
    ("\x00\xff garbage \x01" * 20, ["obstacle[0].path"]),
])
def test_a_bad_mesh_is_one_line(cli, tmp_path, mesh_text, needles):
    mesh_extra()
    if mesh_text is not None:
        (tmp_path / "part.obj").write_text(mesh_text, encoding="latin-1")
    scene = _write_scene(tmp_path, 'type = "mesh"\npath = "part.obj"\n')
    assert_one_line_error(cli("validate", scene), *needles, code=2)
    assert_one_line_error(cli("run", scene, "-o", str(tmp_path / "o.h5"), "-q"), *needles,
                          code=2)
    assert not (tmp_path / "o.h5").exists()


def test_a_mesh_thinner_than_the_spacing_is_refused(cli, tmp_path):
    trimesh = mesh_extra()
    plate = trimesh.creation.box(extents=(0.3, 0.005, 0.2))  # 5 mm thick, spacing 40 mm
    (tmp_path / "plate.stl").write_bytes(trimesh.exchange.stl.export_stl(plate))
    scene = _write_scene(tmp_path, 'type = "mesh"\npath = "plate.stl"\n'
                                   "translate = [0.2, 0.08, 0.12]\n")
    assert_one_line_error(cli("run", scene, "-o", str(tmp_path / "o.h5"), "-q"),
                          "obstacle[0].path", "thinner", code=2)


@pytest.mark.parametrize("obstacle, extra, needles", [
    ('type = "sphere"\ncenter = [0.2, 0.1, 0.1]\nradius = 0.05\n'
     'motion = { type = "oscillate", axis = [1.0, 0.0, 0.0], period = 1.0 }\n', "",
     ["obstacle[0].motion.amplitude", "missing"]),
    ('type = "sphere"\ncenter = [0.2, 0.1, 0.1]\nradius = 0.05\n'
     'motion = { type = "spin", axis = [1.0, 0.0, 0.0] }\n', "",
     ["obstacle[0].motion.type", "'spin'", "'oscillate'"]),
    ('type = "sphere"\ncenter = [0.2, 0.1, 0.1]\nradius = 0.05\n'
     'motion = { type = "keyframes", times = [0.0, 0.5, 0.4], positions = [[0, 0, 0], '
     "[0, 0, 0], [0, 0, 0]] }\n", "", ["obstacle[0].motion.times", "increasing"]),
    ('type = "sphere"\ncenter = [0.2, 0.1, 0.1]\nradius = 0.05\n'
     'motion = { type = "rotate", axis = [0.0, 0.0, 0.0], center = [0, 0, 0], '
     "angular_velocity = 1.0 }\n", "", ["obstacle[0].motion.axis", "non-zero"]),
    ('type = "sphere"\ncenter = [0.2, 0.1, 0.1]\nradius = 0.05\n', MOVING.replace(
        "amplitude = 0.02", "amplitude = 0.3"), ["domain.piston.position", "stay within"]),
    ('type = "sphere"\ncenter = [0.2, 0.1, 0.1]\nradius = 0.05\nscale = 2.0\n', "",
     ["obstacle[0].scale", "not a key of a sphere"]),
])
def test_bad_motion_keys_are_one_line(cli, tmp_path, obstacle, extra, needles):
    scene = _write_scene(tmp_path, obstacle, extra)
    assert_one_line_error(cli("validate", scene), *needles, code=2)


def test_without_trimesh_a_mesh_scene_names_the_extra(cli, tmp_path, monkeypatch, sphere_obj):
    import sys

    monkeypatch.setitem(sys.modules, "trimesh", None)  # import trimesh now fails
    scene = _write_scene(tmp_path, mesh_ball(sphere_obj))
    assert_one_line_error(cli("validate", scene), "pbfcli[mesh]", code=2)


# ---------------------------------------------------------------------------------- extremes
@pytest.mark.parametrize("obstacle, extra", [
    # a paddle at 40 rad/s: its tips move 6 m/s, 0.6 h per step, faster than the fluid follows
    (PADDLE.replace("angular_velocity = 4.0", "angular_velocity = 40.0"), ""),
    # a ball driven through the floor and out of the tank and back
    ('type = "sphere"\ncenter = [0.2, 0.15, 0.12]\nradius = 0.06\n'
     'motion = { type = "oscillate", axis = [0.0, 1.0, 0.0], amplitude = 0.3, period = 0.2 }\n',
     ""),
], ids=["fast-paddle", "through-the-wall"])
def test_extreme_motion_stays_finite_and_inside(obstacle, extra):
    scene = loads_scene(scene_text(obstacle, extra=extra, precision="float32"))
    sim = Simulation(scene, backend="cpu")
    for _ in range(5):
        sim.advance(10)
    x, v = sim.state()
    assert np.isfinite(x).all() and np.isfinite(v).all()
    upper = np.asarray(sim.params.domain_size, dtype=x.dtype)
    assert (x >= 0).all() and (x <= upper).all()


# ---------------------------------------------------------------------------------- render
@pytest.mark.skipif(__import__("os").environ.get("PBF_SKIP_RENDER") == "1",
                    reason="PBF_SKIP_RENDER=1: no offscreen rendering here")
def test_render_draws_the_mesh_and_moves_the_paddle(sphere_obj, tmp_path):
    from PIL import Image

    from pbfcli.render import render
    from pbfcli.run import run_scene
    from tests.test_render import project

    text = scene_text(mesh_ball(sphere_obj, center=(0.3, 0.08, 0.12), radius=0.06), steps=4,
                      extra="") + "\n[[obstacle]]\n" + PADDLE
    path = tmp_path / "t.h5"
    run_scene(loads_scene(text), path, backend="cpu")
    out = tmp_path / "o.png"
    render(path, out, frames="0", color_by="none", camera="front", size=(320, 240))
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    from pbfcli.render import Coloring, FrameRenderer
    from pbfcli.trajectory import Trajectory
    with Trajectory(path) as traj:
        fr = FrameRenderer(traj.scene, traj.n_particles, (320, 240), "front", Coloring("none"),
                           scene_source=str(tmp_path / "scene.toml"))
    try:
        (col, row), = project(fr, [[0.3, 0.08, 0.18]]).round().astype(int)  # the ball's front
        r, g, b = img[row, col]
        assert r > b + 10 and r > 90, img[row, col]  # the obstacles' stone colour
        assert len(fr._moving) == 1  # the paddle follows its motion; the ball is static
        actor, motion = fr._moving[0]
        fr._place_moving(0.25)
        rotation = np.asarray(actor.user_matrix)[:3, :3]
        np.testing.assert_allclose(rotation, motion.pose(0.25).rotation, atol=1e-12)
    finally:
        fr.close()


# ---------------------------------------------------------------------------------- wave maker
def test_wave_maker_theory_limits():
    from pbfcli.wave_maker import biesel_ratio, group_velocity, period_for, wavenumber

    for kd in (0.5, 1.0, 2.0):
        period = period_for(kd, 0.15)
        omega = 2 * math.pi / period
        assert wavenumber(omega, 0.15) * 0.15 == pytest.approx(kd, rel=1e-12)
    assert biesel_ratio(8.0) == pytest.approx(2.0, rel=1e-3)  # deep water: H = 2 S
    assert biesel_ratio(0.01) == pytest.approx(0.01, rel=1e-3)  # shallow water: H / S = k d
    assert biesel_ratio(1.0) == pytest.approx(2 * (math.cosh(2) - 1) / (math.sinh(2) + 2))
    shallow = math.sqrt(9.81 * 0.15)  # c_g -> sqrt(g d) in shallow water
    assert group_velocity(0.01, 0.15) == pytest.approx(shallow, rel=1e-3)


def test_the_flume_is_the_case_asked_for():
    """The flume's scene: the iterations asked for, a piston whose stroke makes waves of the
    asked steepness by Biesel's ratio, and a time step within the shallow-water CFL."""
    from pbfcli.wave_maker import biesel_ratio, flume_scene, period_for

    scene, period, stroke = flume_scene(1.0, depth=0.15, spacing=0.0125, length=4.0,
                                        width_layers=3, wave_steepness=0.01, backend="numpy",
                                        iterations=9)
    assert scene.get("simulation.iterations") == 9
    assert period == pytest.approx(period_for(1.0, 0.15))
    wavelength = 2 * math.pi * 0.15
    assert biesel_ratio(1.0) * stroke == pytest.approx(0.01 * wavelength)
    assert scene.get("domain.piston.motion.amplitude") == pytest.approx(stroke / 2)
    assert scene.get("simulation.dt") <= 0.25 * 0.0125 / math.sqrt(9.81 * 0.15) + 1e-15


def test_the_decay_fit_recovers_the_generated_height_and_the_damping():
    from pbfcli.wave_maker import decay_fit

    distance = np.linspace(0.3, 1.24, 8)
    heights = 9.0e-3 * np.exp(-0.5 * distance)
    h0, alpha, misfit, h0_error = decay_fit(distance, heights)
    assert h0 == pytest.approx(9.0e-3, rel=1e-12) and alpha == pytest.approx(0.5, rel=1e-12)
    assert misfit < 1e-15 and h0_error < 1e-12
    h0, alpha, _, _ = decay_fit(distance, np.full(8, 7.0e-3))  # no damping: H0 is the height
    assert h0 == pytest.approx(7.0e-3, rel=1e-12) and abs(alpha) < 1e-12
    # with scatter: the intercept's standard error, as NumPy's polyfit covariance gives it
    rng = np.random.default_rng(3)
    noisy = heights * np.exp(rng.normal(0.0, 0.05, 8))
    _, _, _, h0_error = decay_fit(distance, noisy)
    fit = np.polyfit(distance, np.log(noisy), 1, cov=True)[1]
    assert h0_error == pytest.approx(math.sqrt(fit[1, 1]), rel=1e-9)


@pytest.mark.parametrize("kd", [0.5, 0.6, 1.0, 1.6, 2.0])
def test_the_flume_gives_its_farthest_gauge_three_periods(kd):
    from pbfcli.wave_maker import (FIRST_GAUGE_DEPTHS, WINDOW_PERIODS, flume_length,
                                   group_velocity, period_for)

    depth = 0.15
    length, period, cg = flume_length(kd, depth), period_for(kd, depth), group_velocity(kd, depth)
    farthest = FIRST_GAUGE_DEPTHS * depth + 2 * math.pi * depth / kd + 0.1
    window = ((2 * length - farthest) / cg - 0.5 * period) - (farthest / cg + 2 * period)
    assert length >= 4.0 and window >= WINDOW_PERIODS * period - 1e-9


@pytest.mark.slow
def test_a_coarse_flume_makes_a_wave_of_about_biesels_height():
    """The whole measurement at 6 particles over the depth (docs/accuracy.md: H0 -15 +- 11 %,
    44 % of the height lost per wavelength): the piston makes a wave of Biesel's height within
    the coarse fit's error, and the fluid damps it."""
    from pbfcli.wave_maker import simulate_piston, table

    result = simulate_piston(1.0, spacing=0.025, backend="cpu")
    assert len(result.gauges) == len(result.gauge_heights) == 8
    assert result.gauges[0] == pytest.approx(0.30)
    assert abs(result.error) < 0.35 and result.generated_error < 0.2
    assert 0.1 < result.loss_per_wavelength < 0.8
    assert "| 1.00 | 0.890 | 9.60 | 9.42 |" in table([result])


def test_a_surface_faster_than_h_per_step_is_warned_about():
    from pbfcli.run import run_warnings

    calm = loads_scene(scene_text(PADDLE))
    fast = loads_scene(scene_text(PADDLE.replace("angular_velocity = 4.0",
                                                 "angular_velocity = 200.0")))
    assert not [w for w in run_warnings(calm) if "motion" in w]
    warned = [w for w in run_warnings(fast) if "obstacle[0].motion" in w]
    assert len(warned) == 1 and "cannot follow" in warned[0]
