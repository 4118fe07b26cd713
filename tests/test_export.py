"""`pbf export` and the trajectory as PyVista objects: files that a second library (trimesh)
reads back as written, one a frame, named with the frame's index; Trajectory.frame(k) holds
the file's own fields."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pbfcli.cli import main
from pbfcli.export import export, write_mesh, write_ply
from pbfcli.run import run_scene
from pbfcli.scene import loads_scene
from pbfcli.surface import enclosed_volume
from pbfcli.trajectory import Trajectory
from tests.scenes import scene_text

# A block of water falling onto the floor of a small tank (343 particles, 4 frames).
SPLASH = scene_text({"simulation.steps": None, "simulation.duration": 0.15, "simulation.dt": 0.005,
                     "simulation.iterations": None, "simulation.precision": None,
                     "fluid.spacing": 0.03,
                     "fluid.block": [{"min": [0.1, 0.1, 0.1], "max": [0.31, 0.31, 0.31]}],
                     "domain.max": [0.6, 0.6, 0.4], "output.fps": 20})


@pytest.fixture(scope="module")
def pv():
    """PyVista (the render extra): a test that needs it skips without it."""
    return pytest.importorskip("pyvista")


@pytest.fixture(scope="module")
def trimesh():
    """trimesh, the second library that reads the files back: skipped without it."""
    return pytest.importorskip("trimesh")


@pytest.fixture(scope="module")
def surface_extra(pv):
    """What surface reconstruction needs (pysplashsurf and PyVista): skipped without it."""
    return pytest.importorskip("pysplashsurf")


@pytest.fixture(scope="module")
def splash(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("export") / "splash.h5"
    run_scene(loads_scene(SPLASH), path, backend="cpu")
    return path


def ply_vertex_table(path: Path) -> np.ndarray:
    """The PLY's vertex element as trimesh parsed it (every property, by name)."""
    loaded = pytest.importorskip("trimesh").load(path, process=False)
    return loaded.metadata["_ply_raw"]["vertex"]["data"]


def test_frame_k_holds_the_files_fields(splash, pv):
    with Trajectory(splash) as traj:
        assert traj.n_frames == 4
        for k in (0, 2, -1):
            cloud = traj.frame(k)
            assert isinstance(cloud, pv.PolyData)
            assert np.array_equal(cloud.points, traj.positions(k))
            assert cloud.n_verts == traj.n_particles
            assert set(cloud.point_data.keys()) == set(traj.fields)
            for name in traj.fields:
                assert np.array_equal(cloud.point_data[name], traj.field(name, k))
            assert cloud.field_data["time"][0] == traj.times[k]
        frames = list(traj.iter_frames(range(1, 3)))
        assert [k for k, _ in frames] == [1, 2]
        assert np.array_equal(frames[1][1].points, traj.positions(2))
        with pytest.raises(IndexError):
            traj.frame(traj.n_frames)


def test_particles_ply_reads_back_in_trimesh(splash, tmp_path, pv, trimesh):
    result = export(splash, tmp_path / "out", frames="1:3", format="ply")
    assert [p.name for p in result.files] == ["particles_00001.ply", "particles_00002.ply"]
    with Trajectory(splash) as traj:
        for k, path in zip((1, 2), result.files):
            cloud = trimesh.load(path, process=False)
            assert isinstance(cloud, trimesh.PointCloud)
            assert np.array_equal(np.asarray(cloud.vertices, np.float32), traj.positions(k))
            table = ply_vertex_table(path)
            velocity = traj.field("velocity", k)
            for axis, name in enumerate(("vx", "vy", "vz")):
                assert np.array_equal(table[name], velocity[:, axis])
            assert np.array_equal(table["density"], traj.field("density", k))


def test_surface_ply_and_obj_read_back_closed(splash, tmp_path, surface_extra, trimesh):
    out = tmp_path / "surf"
    ply = export(splash, out, frames="-1", format="ply", surface=True)
    obj = export(splash, out, frames="-1", format="obj", surface=True)
    with Trajectory(splash) as traj:
        k = traj.n_frames - 1
        mesh = traj.surface(k, fields=traj.fields)
    assert [p.name for p in ply.files] == [f"surface_{k:05d}.ply"]
    assert [p.name for p in obj.files] == [f"surface_{k:05d}.obj"]
    for path in (ply.files[0], obj.files[0]):
        loaded = trimesh.load(path, process=False)
        assert len(loaded.faces) == mesh.n_cells
        assert loaded.is_watertight and loaded.is_winding_consistent
        assert loaded.volume == pytest.approx(enclosed_volume(mesh), rel=1e-4)


def test_surface_ply_holds_normals_and_fields(splash, tmp_path, surface_extra, trimesh):
    with Trajectory(splash) as traj:
        mesh = traj.surface(2, fields=traj.fields)
    path = tmp_path / "surface.ply"
    write_mesh(mesh, path)
    loaded = trimesh.load(path, process=False)
    assert np.array_equal(np.asarray(loaded.vertices, np.float32), mesh.points)
    assert np.array_equal(loaded.faces, mesh.regular_faces)
    table = ply_vertex_table(path)
    for axis, (n, v) in enumerate(zip(("nx", "ny", "nz"), ("vx", "vy", "vz"))):
        assert np.array_equal(table[n], mesh.point_data["Normals"][:, axis])
        assert np.array_equal(table[v], mesh.point_data["velocity"][:, axis])
    assert np.array_equal(table["density"], mesh.point_data["density"])


def test_vtk_formats_keep_every_field(splash, tmp_path, pv, surface_extra):
    out = tmp_path / "vtk"
    vtu = export(splash, out, frames="0", format="vtu")
    both = export(splash, out, frames="0", format="vtp", surface=True, particles=True)
    assert sorted(p.name for p in out.iterdir()) == [
        "particles_00000.vtp", "particles_00000.vtu", "surface_00000.vtp"]
    with Trajectory(splash) as traj:
        for path in (vtu.files[0], out / "particles_00000.vtp"):
            grid = pv.read(path)
            assert np.array_equal(grid.points, traj.positions(0))
            assert np.array_equal(grid.point_data["velocity"], traj.field("velocity", 0))
    surface = pv.read(out / "surface_00000.vtp")
    assert surface.n_cells > 100 and "Normals" in surface.point_data
    assert both.kinds == ("surface", "particles")


def test_write_ply_of_a_triangle(tmp_path, trimesh):
    """The PLY writer on its own: a vertex property beyond x y z, one face."""
    path = tmp_path / "t.ply"
    write_ply(path, [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]],
              {"density": [1.0, 2.0, 3.0]})
    mesh = trimesh.load(path, process=False)
    assert mesh.faces.tolist() == [[0, 1, 2]]
    assert ply_vertex_table(path)["density"].tolist() == [1.0, 2.0, 3.0]


def test_cli_exports_a_frame_range_beside_the_trajectory(splash, tmp_path, pv):
    import shutil

    copy = tmp_path / "run.h5"
    shutil.copy(splash, copy)
    result = CliRunner().invoke(main, ["export", str(copy), "--frames", "::2", "-q"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "run_export").iterdir()) == [
        "particles_00000.ply", "particles_00002.ply"]
    assert "wrote 2 PLY files" in result.output


@pytest.mark.parametrize("args, message", [
    (["--format", "obj"], "particles are written as ply, vtp, vtu"),
    (["--format", "stl", "--surface"], "surface are written as"),
    (["--particles"], "needs --surface"),
    (["--iso", "0.5"], "need --surface"),
    (["--surface", "--cube-size", "0"], "cube_size"),
    (["--frames", "9:"], "out of range"),
])
def test_bad_input_is_one_line_and_exit_2(splash, tmp_path, args, message, pv):
    result = CliRunner().invoke(main, ["export", str(splash), "-o", str(tmp_path / "x"), "-q",
                                       *args])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "x").exists()


def test_output_that_is_a_file_is_refused(splash, tmp_path, pv):
    target = tmp_path / "file"
    target.write_text("keep me")
    result = CliRunner().invoke(main, ["export", str(splash), "-o", str(target), "-q"])
    assert result.exit_code == 2 and "not a folder" in result.output
    assert target.read_text() == "keep me"
