"""A symbolic link planted at any name pbf writes beside an output is never followed.

For every file pbf creates beside an output (the run's lock and partial trajectory, the
trajectory itself on --resume and --overwrite; render's MP4, GIF, PNG and PNG frames and their
temporary names; export's files of every format, particles and surface, their temporary names
and the default folder; the signed-distance cache of a mesh obstacle; a sweep's results), a link
there to a file outside, or a dangling one, leaves the outside as it was: the target keeps its
bytes, nothing is created where the dangling link points, and the command either works (the
link replaced by the file) or refuses with one line and exit 2.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pbfcli.export import NAME_PATTERN
from pbfcli.run import run_scene
from pbfcli.scene import loads_scene
from tests.conftest import small_scene_text

KEEP = b"keep me"
LINKS = ["to-a-file", "dangling"]
BLOCK = small_scene_text(steps=4) + '\n[render]\nsize = [64, 48]\ncolor_by = "none"\n'


@pytest.fixture
def outside(tmp_path) -> Path:
    """A folder beside the one the command writes in, holding one file, ``target``."""
    folder = tmp_path / "outside"
    folder.mkdir()
    (folder / "target").write_bytes(KEEP)
    return folder


@pytest.fixture
def here(tmp_path) -> Path:
    folder = tmp_path / "here"
    folder.mkdir()
    return folder


def plant(name: Path, kind: str, outside: Path) -> None:
    name.parent.mkdir(parents=True, exist_ok=True)
    name.symlink_to(outside / ("target" if kind == "to-a-file" else "absent"))


def assert_outside_untouched(outside: Path) -> None:
    assert sorted(p.name for p in outside.iterdir()) == ["target"]
    assert (outside / "target").read_bytes() == KEEP


def assert_works_or_refuses(result, *needles):
    """Exit 0, or exit 2 with one line on stderr (holding each needle); returns the code."""
    assert "Traceback" not in result.output, result.output
    if result.exit_code == 0:
        return 0
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return 2


@pytest.fixture(scope="module")
def trajectory(tmp_path_factory) -> Path:
    """A 216-particle block, 3 frames, rendered at 64 x 48."""
    path = tmp_path_factory.mktemp("links") / "block.h5"
    run_scene(loads_scene(BLOCK, overrides=["simulation.backend=numpy"]), path,
              backend="numpy")
    return path


# --------------------------------------------------------------------------- pbf run
RUN_NAMES = {".out.h5.lock": [[]], ".out.h5.part": [[], ["--overwrite"]],
             "out.h5": [[], ["--overwrite"], ["--resume"]]}


@pytest.mark.parametrize("kind", LINKS)
@pytest.mark.parametrize("name, flags", [(n, f) for n, fs in RUN_NAMES.items() for f in fs],
                         ids=lambda x: " ".join(x) if isinstance(x, list) else x)
def test_run(cli, here, outside, name, flags, kind):
    scene = here / "block.toml"
    scene.write_text(BLOCK)
    plant(here / name, kind, outside)
    result = cli("run", scene, "-o", here / "out.h5", "-q", "--backend", "numpy", *flags)
    code = assert_works_or_refuses(result)
    assert_outside_untouched(outside)
    if name.endswith(".lock"):
        assert code == 2 and "symbolic link" in result.stderr
    if name == "out.h5":
        assert code == 2  # the output named is a link: refused, whatever the flags
    else:
        assert code == 2 or (here / "out.h5").is_file() and not (here / "out.h5").is_symlink()


# --------------------------------------------------------------------------- pbf render
# (output given, names pbf writes: the output and the temporary names it has used)
RENDERS = {
    "mp4": (None, ["block.mp4", ".block.partial.mp4"]),
    "gif": ("movie.gif", ["movie.gif", ".movie.partial.gif"]),
    "png": ("one.png", ["one.png", ".one.png.partial.png"]),
    "frames": ("frames/", ["frames/frame_00000.png", "frames/.frame_00000.png.partial.png",
                           "frames"]),
}


@pytest.mark.parametrize("kind", LINKS)
@pytest.mark.parametrize("fmt, name", [(f, n) for f, (_, ns) in RENDERS.items() for n in ns])
def test_render(cli, trajectory, here, outside, fmt, name, kind):
    source = here / "block.h5"
    source.write_bytes(trajectory.read_bytes())
    output, _ = RENDERS[fmt]
    if name == "frames" and kind == "to-a-file":
        (here / name).symlink_to(outside)  # the frames' folder: a link to a folder outside
    else:
        plant(here / name, kind, outside)
    args = ["render", source, "-q", "--frames", "0" if fmt == "png" else "0:2"]
    if output is not None:
        args += ["-o", str(here / output) + ("/" if output.endswith("/") else "")]
    code = assert_works_or_refuses(cli(*args), "symbolic link")
    assert_outside_untouched(outside)
    if name == "frames":
        assert code == 2  # the folder the frames go into is a link: refused
    else:
        assert code == 0
        made = here / (output or "block.mp4")
        files = sorted(made.glob("frame_*.png")) if fmt == "frames" else [made]
        assert files and all(p.is_file() and not p.is_symlink() and p.stat().st_size > 0
                             for p in files)
    left = [p for p in here.rglob(".*partial*") if p != here / name]
    assert not left  # nothing temporary is left behind


# --------------------------------------------------------------------------- pbf export
EXPORTS = [("ply", []), ("vtp", []), ("vtu", []), ("ply", ["--surface"]),
           ("obj", ["--surface"]), ("vtp", ["--surface"]), ("vtu", ["--surface"]),
           ("ply", ["--surface", "--particles"])]


def export_names(fmt, flags):
    kinds = ["surface", "particles"] if "--particles" in flags else \
        ["surface"] if flags else ["particles"]
    names = []
    for what in kinds:
        final = NAME_PATTERN.format(what=what, frame=0, ext=fmt)
        names += [final, f".{Path(final).stem}.partial.{fmt}"]
    return names


@pytest.mark.parametrize("kind", LINKS)
@pytest.mark.parametrize("fmt, flags, name", [(f, fl, n) for f, fl in EXPORTS
                                               for n in export_names(f, fl)],
                         ids=lambda x: " ".join(x) if isinstance(x, list) else x)
def test_export(cli, trajectory, here, outside, fmt, flags, name, kind):
    source = here / "block.h5"
    source.write_bytes(trajectory.read_bytes())
    folder = here / "block_export"  # the default folder beside the trajectory
    plant(folder / name, kind, outside)
    result = cli("export", source, "--frames", "0", "--format", fmt, "-q", *flags)
    assert assert_works_or_refuses(result) == 0
    assert_outside_untouched(outside)
    written = sorted(p.name for p in folder.iterdir() if not p.is_symlink())
    assert written == sorted(n for n in export_names(fmt, flags) if not n.startswith("."))
    assert all(not (folder / n).is_symlink() and (folder / n).stat().st_size > 0
               for n in written)


@pytest.mark.parametrize("kind", ["to-a-folder", "dangling"])
def test_export_folder(cli, trajectory, here, outside, kind):
    source = here / "block.h5"
    source.write_bytes(trajectory.read_bytes())
    (here / "block_export").symlink_to(outside if kind == "to-a-folder" else outside / "absent")
    result = cli("export", source, "--frames", "0", "-q")
    assert assert_works_or_refuses(result, "symbolic link") == 2
    assert_outside_untouched(outside)


# --------------------------------------------------------------------------- mesh cache
@pytest.mark.parametrize("kind", ["to-a-folder", "dangling"])
def test_signed_distance_cache(here, outside, kind, monkeypatch):
    import trimesh

    from pbfcli.mesh import mesh_sdf

    monkeypatch.setenv("XDG_CACHE_HOME", str(here / "cache"))
    mesh = here / "box.obj"
    trimesh.creation.box(extents=(0.2, 0.2, 0.2)).export(mesh)
    (here / ".pbf-sdf").symlink_to(outside if kind == "to-a-folder" else outside / "absent")
    first = mesh_sdf(mesh, "obstacle", "", h=0.1, origin=(0.0, 0.0, 0.0))
    assert_outside_untouched(outside)
    cached = list((here / "cache" / "pbfcli" / "sdf").glob("box-*.npz"))
    assert len(cached) == 1  # the user's cache folder was used instead
    again = mesh_sdf(mesh, "obstacle", "", h=0.1, origin=(0.0, 0.0, 0.0))
    assert np.array_equal(first.values, again.values)


def test_signed_distance_cache_in_a_folder_of_another_user_is_passed_over(here, monkeypatch):
    from pbfcli import mesh as mesh_module

    monkeypatch.setattr(os, "getuid", lambda: os.stat(here).st_uid + 1)
    assert not mesh_module._own_folder(here)
    monkeypatch.undo()
    assert mesh_module._own_folder(here)
    link = here / "link"
    link.symlink_to(here)
    assert not mesh_module._own_folder(link)


# --------------------------------------------------------------------------- sweep results
SWEEP_NAMES = ["results.json", "results.csv", "results.json.tmp", "results.csv.tmp",
               "reference.npz", "pareto.png"]


@pytest.mark.parametrize("kind", LINKS)
@pytest.mark.parametrize("name", SWEEP_NAMES)
def test_sweep_results(here, outside, name, kind):
    from pbfcli import sweep

    plant(here / name, kind, outside)
    rows = [{"variant": "a", "status": "ok", sweep.COST: 1.0, "position_error": 0.1},
            {"variant": "b", "status": "ok", sweep.COST: 2.0, "position_error": 0.05}]
    sweep._write_results(here, rows)
    assert json.loads((here / "results.json").read_text()) == rows
    assert (here / "results.csv").read_text().startswith(sweep.RESULT_COLUMNS[0])
    sweep.pareto_plot(rows, here / "pareto.png")
    assert (here / "pareto.png").read_bytes()[:4] == b"\x89PNG"

    reference = {"times": np.zeros(2), "positions": [np.zeros((3, 3))] * 2, "metrics": []}

    class Client:
        def submit(self, *args, **kwargs):
            return type("Future", (), {"result": lambda _: reference})()

    spec = type("Spec", (), {"folder": here, "scene": here / "s.toml", "base": (),
                             "reference": (), "reference_scene": lambda self: None})()
    assert np.array_equal(sweep._reference(Client(), spec)["times"], reference["times"])
    assert_outside_untouched(outside)
    for written in ("results.json", "results.csv", "pareto.png", "reference.npz"):
        assert (here / written).is_file() and not (here / written).is_symlink()
