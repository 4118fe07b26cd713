"""Surface reconstruction (pbfcli.surface): a closed mesh where the fluid is, enclosing the
particles' volume N m / rho0 on a resting tank, with the scene's defaults."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pbfcli.errors import InputError
from pbfcli.params import calibrated_mass
from pbfcli.run import run_scene
from pbfcli.scene import load_scene
from pbfcli.surface import SurfaceParams, enclosed_volume, open_edges, reconstruct
from pbfcli.trajectory import Trajectory

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def resting_tank(tmp_path_factory) -> Path:
    """The shipped resting tank (8,000 particles) for 0.2 s: frames at 0, 0.1 and 0.2 s."""
    path = tmp_path_factory.mktemp("surface") / "resting_tank.h5"
    scene = load_scene(CONFIGS / "resting_tank.toml", ["simulation.duration=0.2",
                                                        "output.fps=10",
                                                        "simulation.backend=cpu"])
    run_scene(scene, path, backend="cpu")
    return path


def lattice_block(lo, hi, spacing) -> np.ndarray:
    axes = [np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def particle_volume(n: int, spacing: float, ratio: float = 2.0, rho0: float = 1000.0) -> float:
    return n * calibrated_mass(spacing, ratio * spacing, rho0) / rho0


def test_resting_tank_surface_is_closed_and_holds_the_particles_volume(resting_tank):
    with Trajectory(resting_tank) as traj:
        assert traj.n_frames == 3
        expected = particle_volume(traj.n_particles, traj.scene["fluid"]["spacing"])
        for k in range(traj.n_frames):
            mesh = traj.surface(k)
            assert mesh.n_cells > 1000
            assert open_edges(mesh) == (0, 0), k  # closed and manifold
            error = enclosed_volume(mesh) / expected - 1
            assert abs(error) < 0.05, (k, error)
            # the normals point out of the fluid: away from the centre of the water
            centre = traj.positions(k).mean(axis=0)
            outward = np.einsum("ij,ij->i", mesh.point_data["Normals"], mesh.points - centre)
            assert (outward > 0).mean() > 0.95


def test_clamped_surface_lies_in_the_domain_and_stays_closed(resting_tank):
    with Trajectory(resting_tank) as traj:
        lo, hi = (np.asarray(traj.scene["domain"][key], float) for key in ("min", "max"))
        free = traj.surface(2)
        clamped = traj.surface(2, clamp=True)
    assert free.points.min() < lo.min()  # the wall layer's volume lies partly past the wall
    points = np.asarray(clamped.points)
    assert (points >= lo - 1e-6).all() and (points <= hi + 1e-6).all()
    assert open_edges(clamped) == (0, 0)
    # the faces clamping flattens onto the box's edges are mended away: a few, not more
    assert 0.99 * free.n_cells < clamped.n_cells <= free.n_cells
    assert enclosed_volume(clamped) < enclosed_volume(free)
    floor = points[:, 1] < lo[1] + 1e-6  # the bottom is flat on the floor
    assert floor.sum() > 100


def test_two_drops_give_two_closed_pieces_of_their_volume():
    s = 0.02
    a = lattice_block([0.0, 0.0, 0.0], [0.2, 0.2, 0.2], s)
    b = lattice_block([0.5, 0.0, 0.0], [0.7, 0.2, 0.2], s)
    mesh = reconstruct(np.concatenate([a, b]), SurfaceParams(particle_radius=s / 2))
    assert open_edges(mesh) == (0, 0)
    pieces = mesh.connectivity().split_bodies()
    assert len(pieces) == 2
    for piece in pieces:
        surface = piece.extract_surface(algorithm="dataset_surface")
        assert abs(enclosed_volume(surface) / particle_volume(len(a), s) - 1) < 0.05
    # nothing where there is no fluid: the gap between them is empty
    gap = (mesh.points[:, 0] > 0.25) & (mesh.points[:, 0] < 0.45)
    assert not gap.any()


def test_interpolated_fields_reach_the_vertices():
    s = 0.02
    points = lattice_block([0.0, 0.0, 0.0], [0.2, 0.2, 0.2], s)
    velocity = np.tile([0.5, -1.0, 0.25], (len(points), 1))
    mesh = reconstruct(points, SurfaceParams(particle_radius=s / 2),
                       point_data={"velocity": velocity})
    got = np.asarray(mesh.point_data["velocity"])
    assert got.shape == (mesh.n_points, 3)
    assert np.allclose(np.median(got, axis=0), [0.5, -1.0, 0.25], atol=0.02)


def test_defaults_come_from_the_scene():
    scene = {"fluid": {"spacing": 0.015, "smoothing_ratio": 2.5, "rest_density": 998.0}}
    params = SurfaceParams.from_scene(scene)
    assert params.particle_radius == pytest.approx(0.0075)
    assert params.smoothing_length == 2.5 and params.rest_density == 998.0
    assert SurfaceParams.from_scene(scene, iso_value=0.5, cube_size=None).iso_value == 0.5


@pytest.mark.parametrize("key, value", [("iso_value", 0.0), ("iso_value", float("nan")),
                                        ("cube_size", -1.0), ("cube_size", 0.01),
                                        ("smoothing_length", 0.0),
                                        ("smoothing_iterations", -3),
                                        ("particle_radius", float("inf"))])
def test_bad_parameters_are_one_line(key, value):
    with pytest.raises(InputError, match=key):
        SurfaceParams.from_scene({"fluid": {"spacing": 0.02}}, **{key: value})


def test_no_particles_no_surface():
    assert reconstruct(np.zeros((0, 3)), SurfaceParams(particle_radius=0.01)).n_points == 0
