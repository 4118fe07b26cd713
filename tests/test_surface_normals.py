"""Exported surfaces have no degenerate parts: on every frame of a splashing run, every normal
is finite and of unit length, every face has an area, every vertex belongs to a face, trimesh
loads the file without a warning, and a clamped surface stays closed."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

# every test here reconstructs or reads a surface: without the render extra the module skips
pv = pytest.importorskip("pyvista")
trimesh = pytest.importorskip("trimesh")
pytest.importorskip("pysplashsurf")

from pbfcli.export import export
from pbfcli.run import run_scene
from pbfcli.scene import load_scene
from pbfcli.surface import face_areas, open_edges, without_degenerate_parts
from tests.conftest import CONFIGS

#: the frames of the coarse dam break where its surge breaks into droplets against the far wall
SPLASH_FRAMES = "23:27"


@pytest.fixture(scope="module")
def dam_break(tmp_path_factory) -> Path:
    """The shipped dam break at spacing 0.03 (2,000 particles) for 1.08 s: 28 frames."""
    path = tmp_path_factory.mktemp("normals") / "dam_break.h5"
    scene = load_scene(CONFIGS / "dam_break.toml", ["fluid.spacing=0.03",
                                                   "simulation.duration=1.08",
                                                   "simulation.backend=numpy"])
    run_scene(scene, path, backend="numpy")
    return path


def assert_sound(points, faces, normals, what, min_faces=1000):
    points, faces = np.asarray(points), np.asarray(faces)
    normals = np.asarray(normals, dtype=np.float64)
    assert len(faces) >= min_faces, what
    assert np.isfinite(normals).all(), what
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5), what
    assert face_areas(points, faces).min() > 0, what
    used = np.zeros(len(points), dtype=bool)
    used[faces.ravel()] = True
    assert used.all(), what


def load_quietly(path: Path, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning fails the test
        return trimesh.load(path, **options)


@pytest.mark.parametrize("clamp", [False, True], ids=["free", "clamped"])
def test_every_exported_surface_is_sound(dam_break, tmp_path, clamp):
    result = export(dam_break, tmp_path / "out", frames=SPLASH_FRAMES, format="ply",
                    surface=True, clamp=clamp)
    assert len(result.files) == 4
    for path in result.files:
        loaded = load_quietly(path, process=False)
        table = loaded.metadata["_ply_raw"]["vertex"]["data"]
        normals = np.stack([table[n] for n in ("nx", "ny", "nz")], axis=1)
        assert_sound(loaded.vertices.astype(np.float32), loaded.faces, normals, path.name)
        load_quietly(path)  # trimesh's processing (merging vertices by normals) too
        mesh = pv.PolyData.from_regular_faces(loaded.vertices, loaded.faces)
        assert open_edges(mesh) == (0, 0), path.name  # closed, clamped or not


def test_vtk_formats_carry_the_same_sound_surface(dam_break, tmp_path):
    for fmt in ("vtp", "vtu"):
        result = export(dam_break, tmp_path / fmt, frames="26", format=fmt, surface=True)
        grid = pv.read(result.files[0])
        faces = grid.cells.reshape(-1, 4)[:, 1:] if fmt == "vtu" else grid.regular_faces
        assert_sound(grid.points, faces, grid.point_data["Normals"], fmt)


def test_a_piece_collapsed_to_a_point_is_dropped_and_normals_are_mended():
    """A cube beside an octahedron shrunk to one point (splashsurf's NaN normals there)."""
    cube = pv.Cube(center=(0.5, 0.5, 0.5), x_length=0.1, y_length=0.1, z_length=0.1)
    cube = cube.triangulate()
    point = np.full((6, 3), 0.2, dtype=np.float32)
    octahedron = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                           [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    vertices = np.concatenate([point, np.asarray(cube.points, np.float32)])
    triangles = np.concatenate([octahedron, cube.regular_faces + 6])
    normals = np.concatenate([np.full((6, 3), np.nan), np.zeros((len(cube.points), 3))])
    normals[6] = (3.0, 0.0, 0.0)  # not unit
    v, t, data = without_degenerate_parts(vertices, triangles, {"Normals": normals,
                                                                "density": np.arange(6.0 + len(cube.points))},
                                          particle_radius=0.01)
    assert len(v) == len(cube.points) and len(t) == cube.n_cells
    assert_sound(v, t, data["Normals"], "cube", min_faces=12)
    assert np.allclose(data["Normals"][0], (1, 0, 0))
    assert data["density"].tolist() == list(range(6, 6 + len(cube.points)))  # fields follow their vertices
    centre = np.asarray(v, np.float64).mean(axis=0)
    outward = np.einsum("ij,ij->i", data["Normals"][1:], np.asarray(v[1:]) - centre)
    assert (outward > 0).all()  # mended normals point out, as the faces' winding says
