"""`pbf render`: real offscreen frames (EGL, Mesa's llvmpipe on CI), movies that decode, and a
one-line error with exit 2 for every bad input.

These tests really render. Where there is no OpenGL they fail (loudly: the probe's one-line
error); only PBF_SKIP_RENDER=1 skips the ones that need a picture.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from pbfcli.cli import main
from pbfcli.render import (INSTALL_RENDER, MAX_IMAGE_SIDE, Coloring, FrameRenderer, parse_frames,
                           render)
from pbfcli.errors import InputError
from pbfcli.run import run_scene
from pbfcli.scene import loads_scene
from pbfcli.trajectory import Trajectory

needs_render = pytest.mark.skipif(os.environ.get("PBF_SKIP_RENDER") == "1",
                                  reason="PBF_SKIP_RENDER=1: no offscreen rendering here")

# A block of fluid resting on the floor of a unit tank (216 particles).
RESTING = """
[simulation]
duration = 0.008
dt = 0.004
backend = "cpu"
[fluid]
spacing = 0.05
[[fluid.block]]
min = [0.35, 0.0, 0.35]
max = [0.65, 0.3, 0.65]
[domain]
max = [1.0, 1.0, 1.0]
[output]
fps = 250
[render]
color_by = "none"
size = [320, 240]
camera = "front"
"""

# A block in mid-air: it falls 0.196 m in 0.2 s (125 particles, 3 frames).
FALLING = """
[simulation]
duration = 0.2
dt = 0.005
backend = "cpu"
[fluid]
spacing = 0.04
[[fluid.block]]
min = [0.4, 0.6, 0.4]
max = [0.6, 0.8, 0.6]
[domain]
max = [1.0, 1.0, 1.0]
[output]
fps = 10
[render]
color_by = "speed"
size = [320, 240]
camera = "front"
"""


def _trajectory(tmp_path_factory, name: str, text: str, overrides=()) -> Path:
    path = tmp_path_factory.mktemp("render") / f"{name}.h5"
    run_scene(loads_scene(text, overrides=overrides), path, backend="cpu")
    return path


@pytest.fixture(scope="module")
def resting(tmp_path_factory) -> Path:
    return _trajectory(tmp_path_factory, "resting", RESTING)


@pytest.fixture(scope="module")
def falling(tmp_path_factory) -> Path:
    return _trajectory(tmp_path_factory, "falling", FALLING)


def fluid_mask(img: np.ndarray) -> np.ndarray:
    """Pixels of the water blue (colour "none"): blue well above red; the background is grey."""
    r, g, b = (img[..., c].astype(int) for c in range(3))
    return (b - r > 45) & (b > 70)


def keep_rows(path: Path, frames: float) -> None:
    """Cut the stored points to ``frames`` frames' worth, as a run killed mid-write leaves them."""
    with h5py.File(path, "r+") as f:
        n = int(f["pbf"].attrs["n_particles"])
        f["VTKHDF/Points"].resize(int(frames * n), axis=0)


def bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(mask)
    return cols.min(), rows.min(), cols.max(), rows.max()


def block_corners(lo, hi) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])], dtype=float)


# A colour map of two stops: a coloured picture's layout (a colour bar on the right).
BAR = Coloring("speed", "speed (m/s)", (0.0, 1.0), ((0.0, (0.0, 0.0, 1.0)), (1.0, (1.0, 1.0, 1.0))))


def renderer_for(path: Path, size=(320, 240), camera="front", coloring=Coloring("none")):
    with Trajectory(path) as traj:
        return FrameRenderer(traj.scene, traj.n_particles, size, camera, coloring)


def project(fr: FrameRenderer, points) -> np.ndarray:
    """Image coordinates [M, 2] (column, row from the top) of world points [M, 3], through the
    renderer's own VTK camera."""
    ren, h = fr.plotter.renderer, fr.size[1]
    out = []
    for p in np.atleast_2d(np.asarray(points, float)):
        ren.SetWorldPoint(*p, 1.0)
        ren.WorldToDisplay()
        x, y, _ = ren.GetDisplayPoint()
        out.append((x, h - y))
    return np.array(out)


# --------------------------------------------------------------------------- pictures
@needs_render
@pytest.mark.parametrize("camera", ["front", "iso"])
def test_fluid_pixels_where_the_block_projects(resting, tmp_path, camera):
    out = tmp_path / "f.png"
    render(resting, out, frames="0", camera=camera)
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (240, 320, 3)
    mask = fluid_mask(img)
    assert mask.sum() > 500, "no fluid-coloured pixels"
    fr = renderer_for(resting, camera=camera)
    try:
        expected = project(fr, block_corners([0.35, 0.0, 0.35], [0.65, 0.3, 0.65]))
        tol = fr.point_size() / 2 + 3
    finally:
        fr.close()
    x0, y0, x1, y1 = bbox(mask)
    ex0, ey0 = expected.min(axis=0)
    ex1, ey1 = expected.max(axis=0)
    for got, want in ((x0, ex0), (y0, ey0), (x1, ex1), (y1, ey1)):
        assert abs(got - want) <= tol, (camera, (x0, y0, x1, y1), (ex0, ey0, ex1, ey1), tol)
    # inside the projected block mostly fluid; well outside it, the background
    inner = mask[int(ey0 + tol):int(ey1 - tol), int(ex0 + tol):int(ex1 - tol)]
    assert inner.mean() > 0.85
    outside = np.ones_like(mask)
    outside[max(0, int(ey0 - tol)):int(ey1 + tol) + 1, max(0, int(ex0 - tol)):int(ex1 + tol) + 1] = 0
    assert not (mask & outside.astype(bool)).any()
    assert img[120, 5].max() < 110 and abs(int(img[120, 5, 2]) - int(img[120, 5, 0])) < 30


@needs_render
def test_falling_block_moves_down(falling, tmp_path):
    frames = tmp_path / "frames"
    result = render(falling, frames, color_by="none")
    assert len(result.files) == 3
    first, last = (np.asarray(Image.open(result.files[k]).convert("RGB")) for k in (0, 2))
    assert np.abs(first.astype(int) - last.astype(int)).sum() > 0
    m0, m2 = fluid_mask(first), fluid_mask(last)
    rows0, rows2 = np.nonzero(m0)[0], np.nonzero(m2)[0]
    with Trajectory(falling) as traj:
        drop = traj.positions(0)[:, 1].mean() - traj.positions(2)[:, 1].mean()
    assert 0.15 < drop < 0.25
    fr = renderer_for(falling)
    try:
        c0, c2 = project(fr, [[0.5, 0.7, 0.5], [0.5, 0.7 - drop, 0.5]])
    finally:
        fr.close()
    expected = c2[1] - c0[1]
    moved = rows2.mean() - rows0.mean()
    assert expected > 20
    assert abs(moved - expected) < 0.2 * expected, (moved, expected)
    # and it did not move sideways
    assert abs(np.nonzero(m2)[1].mean() - np.nonzero(m0)[1].mean()) < 3


@needs_render
def test_speed_colours_change_as_it_falls(falling, tmp_path):
    result = render(falling, tmp_path / "s", frames="0::2")
    assert result.color_by == "speed" and result.color_range[0] == 0.0
    assert 1.9 <= result.color_range[1] <= 4.0  # ~1.96 m/s at t = 0.2 s
    a, b = (np.asarray(Image.open(f).convert("RGB")).astype(int) for f in result.files)
    assert np.abs(a - b).sum() > 0


def bar_column(img: np.ndarray) -> np.ndarray | None:
    """The rows of saturated colour in the right 15 % of the image, in the column that has most
    of them (the colour bar's), as RGB [rows, 3] from the top; None where there are none."""
    right = img[:, int(0.85 * img.shape[1]):].astype(int)
    saturated = right.max(axis=2) - right.min(axis=2) > 60
    counts = saturated.sum(axis=0)
    if counts.max() == 0:
        return None
    x = int(np.argmax(counts))
    return right[saturated[:, x], x]


@needs_render
def test_colours_follow_color_by(falling, tmp_path):
    """Speed: still water deep blue, falling water pale; density: a blue-to-red bar; none: one
    water blue and no bar. The same frame in each colouring is a different picture."""
    with Trajectory(falling) as traj:
        centres = [traj.positions(k).mean(axis=0) for k in (0, 2)]
    images = {}
    for color_by, frame in (("speed", 0), ("speed", 2), ("density", 2), ("none", 2)):
        out = tmp_path / f"{color_by}{frame}.png"
        render(falling, out, frames=str(frame), color_by=color_by)
        images[color_by, frame] = np.asarray(Image.open(out).convert("RGB")).astype(int)
    fr = renderer_for(falling, coloring=BAR)  # the coloured pictures' camera
    try:
        (c0, r0), (c2, r2) = project(fr, centres).round().astype(int)
    finally:
        fr.close()
    still = images["speed", 0][r0 - 2:r0 + 3, c0 - 2:c0 + 3].reshape(-1, 3).mean(axis=0)
    fast = images["speed", 2][r2 - 2:r2 + 3, c2 - 2:c2 + 3].reshape(-1, 3).mean(axis=0)
    assert still[2] > still[0] + 50 and still[0] < 80, still  # deep blue
    assert fast[0] > 150 and fast[0] > still[0] + 100, fast     # pale, nearly white
    speed_bar, density_bar = bar_column(images["speed", 2]), bar_column(images["density", 2])
    assert speed_bar is not None and len(speed_bar) > 60
    assert density_bar is not None and len(density_bar) > 60
    top, bottom = density_bar[0], density_bar[-1]
    assert top[0] > top[2] + 60 and bottom[2] > bottom[0] + 60, (top, bottom)  # red over blue
    assert bar_column(images["none", 2]) is None
    assert fluid_mask(images["none", 2].astype(np.uint8)).sum() > 100
    for a, b in ((("speed", 2), ("density", 2)), (("speed", 2), ("none", 2))):
        assert np.abs(images[a] - images[b]).sum() > 0


@needs_render
@pytest.mark.parametrize("camera", ["iso", "front", "side", "top"])
def test_camera_frames_the_domain(resting, tmp_path, camera):
    """The domain's eight corners project inside the image, left of the colour bar, and fill it."""
    fr = renderer_for(resting, (320, 180), camera, BAR)
    try:
        corners = project(fr, block_corners([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]))
        img = fr.draw(np.full((fr.cloud.n_points, 3), 0.5), np.zeros(fr.cloud.n_points))
    finally:
        fr.close()
    assert img.shape == (180, 320, 3)
    x0, y0 = corners.min(axis=0)
    x1, y1 = corners.max(axis=0)
    assert 0 <= x0 and x1 <= 0.86 * 320 and 0 <= y0 and y1 <= 180, corners
    # it fills the part of the picture left for it (80 % of the width, 82 % of the height)
    assert max((x1 - x0) / (0.80 * 320), (y1 - y0) / (0.82 * 180)) > 0.97, corners


OBSTACLES = """
[simulation]
duration = 0.004
dt = 0.004
backend = "cpu"
[fluid]
spacing = 0.05
[[fluid.block]]
min = [0.1, 0.0, 0.1]
max = [0.3, 0.2, 0.3]
[domain]
max = [1.0, 1.0, 1.0]
[output]
fps = 250
[[obstacle]]
type = "sphere"
center = [0.55, 0.3, 0.5]
radius = 0.15
[[obstacle]]
type = "box"
min = [0.75, 0.0, 0.4]
max = [0.95, 0.25, 0.6]
[[obstacle]]
type = "plane"
point = [0.05, 0.0, 0.0]
normal = [1.0, 0.0, 0.0]
"""


@needs_render
def test_obstacles_are_drawn(tmp_path_factory, tmp_path):
    path = _trajectory(tmp_path_factory, "obstacles", OBSTACLES)
    out = tmp_path / "o.png"
    render(path, out, frames="0", color_by="none", camera="front", size=(320, 240))
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    fr = renderer_for(path)
    try:
        sphere, box = project(fr, [[0.55, 0.3, 0.5], [0.85, 0.125, 0.6]]).round().astype(int)
    finally:
        fr.close()
    for col, row in (sphere, box):  # a warm stone colour: red above blue, unlike all else
        r, g, b = img[row, col]
        assert r > b + 20 and r > 90, (col, row, img[row, col])
    assert fluid_mask(img.astype(np.uint8)).sum() > 100


@needs_render
def test_density_colours_centre_on_rest_density(falling, tmp_path):
    result = render(falling, tmp_path / "d.png", frames="-1", color_by="density")
    lo, hi = result.color_range
    assert lo < 1000.0 < hi and abs((lo + hi) / 2 - 1000.0) < 1e-6


@needs_render
def test_dam_break_renders_to_an_mp4(tmp_path):
    """The foundation's dam break (coarse, short) through the command: an MP4 of every frame."""
    import imageio_ffmpeg

    from pbfcli.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "configs" / "dam_break.toml",
                       ["fluid.spacing=0.05", "simulation.duration=0.2", "simulation.backend=cpu"])
    traj = tmp_path / "dam_break.h5"
    run_scene(scene, traj, backend="cpu")
    with Trajectory(traj) as t:
        n = t.n_frames
    assert n >= 5
    result = CliRunner().invoke(main, ["render", str(traj), "--size", "320x180", "-q"])
    assert result.exit_code == 0, result.output
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "dam_break.mp4"))
    assert tuple(next(reader)["size"]) == (320, 180)
    assert len(list(reader)) == n


# --------------------------------------------------------------------------- files
@needs_render
def test_mp4_decodes_with_frame_count_and_size(falling, tmp_path):
    import imageio_ffmpeg

    out = tmp_path / "movie.mp4"
    result = render(falling, out, size=(161, 120), fps=12)
    assert result.size == (162, 120)  # H.264 4:2:0: sides rounded up to even
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    assert tuple(meta["size"]) == (162, 120)
    frames = list(reader)
    assert len(frames) == 3
    assert all(len(f) == 162 * 120 * 3 for f in frames)
    assert not list(tmp_path.glob(".*partial*"))


@needs_render
def test_default_output_is_an_mp4_beside_the_trajectory(resting, tmp_path):
    import shutil

    import imageio_ffmpeg

    src = tmp_path / "copy.h5"
    shutil.copy(resting, src)
    result = CliRunner().invoke(main, ["render", str(src), "-q"])
    assert result.exit_code == 0, result.output
    out = tmp_path / "copy.mp4"
    assert out.is_file() and "copy.mp4" in result.output
    reader = imageio_ffmpeg.read_frames(str(out))
    assert tuple(next(reader)["size"]) == (320, 240)
    assert len(list(reader)) == 3


@needs_render
def test_gif_decodes_with_frame_count_and_size(falling, tmp_path):
    out = tmp_path / "movie.gif"
    result = CliRunner().invoke(main, ["render", str(falling), "-o", str(out), "--size", "200x150",
                                       "--fps", "10", "-q"])
    assert result.exit_code == 0, result.output
    with Image.open(out) as gif:
        assert gif.size == (200, 150)
        assert gif.n_frames == 3
        assert gif.info["duration"] == 100


@needs_render
def test_png_frames_numbered_and_complete(falling, tmp_path):
    fresh = tmp_path / "frames.v1"  # not there yet, a suffix, but the slash says folder
    old = tmp_path / "old"
    old.mkdir()
    (old / "frame_00009.png").write_bytes(b"stale")  # from a longer render before
    for out in (fresh, old):
        result = CliRunner().invoke(main, ["render", str(falling), "-o", str(out) + "/",
                                           "--frames", "::1", "--size", "96x64", "-q"])
        assert result.exit_code == 0, result.output
        files = sorted(p.name for p in out.iterdir())
        assert files == ["frame_00000.png", "frame_00001.png", "frame_00002.png"]
        for name in files:
            with Image.open(out / name) as im:
                im.load()
                assert im.size == (96, 64)


@needs_render
def test_renders_complete_frames_of_a_cut_short_run(falling, tmp_path):
    """A run killed after 2 frames: the frame in flight is ignored, the 2 complete ones render."""
    import shutil

    cut = tmp_path / "cut.h5"
    shutil.copy(falling, cut)
    keep_rows(cut, 2.5)  # killed half way through writing the third frame's points
    result = render(cut, tmp_path / "cut", size=(64, 48))
    assert result.frames == (0, 1)
    assert len(list((tmp_path / "cut").glob("frame_*.png"))) == 2


_WRITER = """
import os, sys, time
from pbfcli.run import take_frame, write_frame
from pbfcli.scene import loads_scene
from pbfcli.simulation import Simulation
from pbfcli.trajectory import TrajectoryWriter
scene = loads_scene(sys.argv[2])
sim = Simulation(scene, backend="cpu")
w = TrajectoryWriter(sys.argv[1], scene=scene, params=sim.params, n_particles=sim.n_particles,
                     backend="cpu", device="test", overwrite=True)
write_frame(take_frame(sim), w)
sim.advance(sim.params.steps_per_frame)
write_frame(take_frame(sim), w)
print("2 frames", flush=True)
if sys.argv[3] == "crash":
    os._exit(9)  # killed: the file is never closed
time.sleep(60)
"""


@needs_render
@pytest.mark.parametrize("how", ["live", "crash"])
def test_renders_a_run_being_written_or_killed(tmp_path, how):
    """A real writer process: still writing (SWMR), or killed without closing the file."""
    path = tmp_path / f"{how}.h5"
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), FALLING, how],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "2 frames"
        if how == "crash":
            writer.wait(timeout=30)
        result = render(path, tmp_path / "out", size=(64, 48))
        assert result.frames == (0, 1)
    finally:
        writer.kill()
        writer.wait()


# --------------------------------------------------------------------------- bad input
def refused(args, *needles):
    result = CliRunner().invoke(main, ["render", *map(str, args), "-q"])
    assert result.exit_code == 2, (result.exit_code, result.output)
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("pbf: error: "), err
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in err, err
    return err


def test_not_an_hdf5_file(tmp_path):
    bad = tmp_path / "notes.h5"
    bad.write_text("just text\n")
    refused([bad], "not an HDF5 file")
    refused([tmp_path / "missing.h5"], "does not exist")


def test_hdf5_but_not_a_trajectory(tmp_path):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.arange(3)
    refused([other], "not a pbf trajectory")


def test_empty_trajectory(resting, tmp_path):
    import shutil

    empty = tmp_path / "empty.h5"
    shutil.copy(resting, empty)
    keep_rows(empty, 0.5)
    refused([empty], "no complete frames")
    assert not (tmp_path / "empty.mp4").exists()


@pytest.mark.parametrize("spec, needle", [
    ("5:", "start 5 is out of range"),
    ("0:9", "stop 9 is out of range"),
    ("7", "out of range"),
    ("-4", "out of range"),
    ("::0", "step must not be 0"),
    ("2:1", "selects no frames"),
    ("a:b", "Python slice"),
    ("1:2:3:4", "Python slice"),
])
def test_frames_out_of_range(resting, tmp_path, spec, needle):
    refused([resting, "--frames", spec, "-o", tmp_path / "x.mp4"], needle)
    assert not (tmp_path / "x.mp4").exists()


def test_frames_follow_python_slices():
    assert list(parse_frames("::2", 5)) == [0, 2, 4]
    assert list(parse_frames("-2:", 5)) == [3, 4]
    assert list(parse_frames("1:-1", 5)) == [1, 2, 3]
    assert list(parse_frames("::-2", 5)) == [4, 2, 0]
    assert list(parse_frames(":5", 5)) == [0, 1, 2, 3, 4]
    assert list(parse_frames("-1", 5)) == [4]
    assert list(parse_frames(None, 3)) == [0, 1, 2]
    with pytest.raises(InputError):
        parse_frames(":", 0)


def test_unknown_colour_field(resting, tmp_path):
    refused([resting, "--color-by", "pressure", "-o", tmp_path / "x.mp4"], "pressure",
            "speed, density, none")


def test_colour_field_not_written(tmp_path_factory, tmp_path):
    bare = _trajectory(tmp_path_factory, "bare", RESTING, ['output.fields=["position"]'])
    refused([bare, "--color-by", "speed", "-o", tmp_path / "x.mp4"], "no velocity field")


def test_unwritable_output(resting, tmp_path):
    refused([resting, "-o", tmp_path / "nowhere" / "x.mp4"], "does not exist")
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    refused([resting, "-o", a_file / "x.mp4"], "does not exist")
    refused([resting, "-o", str(a_file) + "/"], "not a folder")
    if Path("/proc/self").is_dir():  # not writable even for root
        refused([resting, "-o", "/proc/pbf-render-test.mp4"], "not writable")
    refused([resting, "-o", tmp_path / "x.avi"], "unknown kind")
    refused([resting, "-o", tmp_path / "copy.h5"], "looks like a trajectory")
    refused([resting, "-o", tmp_path / "one.png"], "one PNG")


def test_bad_size_fps_camera(resting, tmp_path):
    out = ["-o", tmp_path / "x.mp4"]
    refused([resting, "--size", "1280", *out], "WIDTHxHEIGHT")
    refused([resting, "--size", "8x8", *out], "from 16 to 8192 px")
    refused([resting, "--size", f"{MAX_IMAGE_SIDE + 1}x64", *out], "from 16 to 8192 px")
    refused([resting, "--fps", "0", *out], "fps")
    refused([resting, "--fps", "fast", *out], "fps")
    refused([resting, "--camera", "bird", *out], "iso, front, side, top")
    assert list(tmp_path.iterdir()) == []


def test_no_opengl_is_one_line(resting, tmp_path):
    """No EGL vendor library: the probe fails in its own process, we say so in one line."""
    env = dict(os.environ, __EGL_VENDOR_LIBRARY_FILENAMES=str(tmp_path / "none.json"),
               VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow")
    proc = subprocess.run([sys.executable, "-m", "pbfcli.cli", "render", str(resting), "-q",
                           "-o", str(tmp_path / "x.mp4")], capture_output=True, text=True,
                          env=env, timeout=120)
    if proc.returncode == 0:
        pytest.skip("this machine renders even without an EGL vendor (another OpenGL path)")
    err = proc.stderr.strip()
    assert proc.returncode == 2, err
    assert len(err.splitlines()) == 1 and "no OpenGL for offscreen rendering" in err, err
    assert "libegl-mesa0" in err
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.parametrize("module, output, named", [
    ("pyvista", "frames/", "pyvista"),
    ("imageio_ffmpeg", "x.mp4", "imageio-ffmpeg"),
    ("PIL.Image", "x.gif", "pillow"),
])
def test_missing_render_dependency_is_one_line(resting, tmp_path, monkeypatch, module, output,
                                               named):
    """Without the render extra: exit 2, one line that names the package and the install."""
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    with pytest.raises(InputError) as caught:
        render(resting, str(tmp_path) + "/" + output)
    assert INSTALL_RENDER == "pip install 'pbfcli[render]'"
    assert named in str(caught.value) and INSTALL_RENDER in str(caught.value)
    refused([resting, "-o", str(tmp_path) + "/" + output], named, INSTALL_RENDER)
    assert list(tmp_path.iterdir()) == []


def test_missing_vtk_is_one_line(resting, tmp_path):
    """VTK itself missing (PyVista's import fails inside): the same line, from the command."""
    code = ("import sys; sys.modules['vtkmodules'] = None; from pbfcli.cli import main; "
            "main(prog_name='pbf')")
    proc = subprocess.run([sys.executable, "-c", code, "render", str(resting), "-q",
                           "-o", str(tmp_path / "x.mp4")], capture_output=True, text=True,
                          timeout=120)
    err = proc.stderr.strip()
    assert proc.returncode == 2, err
    assert len(err.splitlines()) == 1 and "vtk" in err and INSTALL_RENDER in err, err
    assert not (tmp_path / "x.mp4").exists()


def test_image_limit_needs_no_vtk():
    """MAX_IMAGE_SIDE (which scene validation shares) imports without VTK or PyVista."""
    code = ("import sys; from pbfcli.render import MAX_IMAGE_SIDE, parse_size; "
            "print(MAX_IMAGE_SIDE, parse_size('8192x16'), "
            "any(m.split('.')[0] in ('vtkmodules', 'vtk', 'pyvista') for m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(MAX_IMAGE_SIDE), "(8192,", "16)", "False"]


@needs_render
def test_rendering_leaves_the_process_environment_alone(resting, tmp_path):
    """The library changes no process-wide state: a whole render through the API leaves
    os.environ as it found it. VTK's window is its caller's choice, and `pbf render` makes it
    (EGL): without a display and without the variable, the command renders and says nothing."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("VTK_DEFAULT_OPENGL_WINDOW", "DISPLAY", "WAYLAND_DISPLAY")}
    code = ("import os, sys; from pbfcli.render import render; before = dict(os.environ); "
            "render(sys.argv[1], sys.argv[2], frames='0', size=(64, 48)); "
            "print(dict(os.environ) == before, 'VTK_DEFAULT_OPENGL_WINDOW' in os.environ)")
    proc = subprocess.run([sys.executable, "-c", code, str(resting), str(tmp_path / "api.png")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["True", "False"]
    assert (tmp_path / "api.png").is_file()
    proc = subprocess.run([sys.executable, "-m", "pbfcli.cli", "render", str(resting), "-q",
                           "--frames", "0", "--size", "64x48", "-o", str(tmp_path / "cli.png")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert (tmp_path / "cli.png").is_file()


# --------------------------------------------------------------------------- surfaces, views, scale
@needs_render
def test_surface_pixels_where_the_block_projects(resting, tmp_path):
    """--surface draws the block's surface where the block is, and nothing elsewhere."""
    out = tmp_path / "s.png"
    result = render(resting, out, frames="0", surface=True, camera="front")
    assert result.frames == (0,)
    img = np.asarray(Image.open(out).convert("RGB"))
    mask = fluid_mask(img)
    assert mask.sum() > 500
    fr = renderer_for(resting, camera="front")
    try:
        expected = project(fr, block_corners([0.35, 0.0, 0.35], [0.65, 0.3, 0.65]))
        per_metre = fr.view.pixels_per_metre(fr.size[1])
    finally:
        fr.close()
    x0, y0, x1, y1 = bbox(mask)
    (ex0, ey0), (ex1, ey1) = expected.min(axis=0), expected.max(axis=0)
    tol = 0.05 * per_metre + 3  # a particle spacing: the surface lies about a radius out
    for got, want in ((x0, ex0), (y0, ey0), (x1, ex1), (y1, ey1)):
        assert abs(got - want) <= tol, ((x0, y0, x1, y1), (ex0, ey0, ex1, ey1), tol)
    inner = mask[int(ey0 + tol):int(ey1 - tol), int(ex0 + tol):int(ex1 - tol)]
    assert inner.mean() > 0.95  # a closed sheet of water, not spheres with gaps


@needs_render
def test_surface_over_particles_and_colour_through_the_cli(falling, tmp_path):
    out = tmp_path / "s.gif"
    result = CliRunner().invoke(main, ["render", str(falling), "-o", str(out), "--surface",
                                       "--particles", "--size", "160x120", "-q"])
    assert result.exit_code == 0, result.output
    with Image.open(out) as gif:
        assert gif.size == (160, 120) and gif.n_frames == 3
    speed = render(falling, tmp_path / "c.png", frames="-1", surface=True, color_by="speed")
    bar = bar_column(np.asarray(Image.open(speed.output).convert("RGB")))
    assert bar is not None and len(bar) > 60  # the colour bar of the interpolated speed


@needs_render
@pytest.mark.parametrize("camera", ["front", "side", "top"])
def test_front_side_top_are_orthographic(resting, camera):
    """Points one behind the other along the view land on one pixel; iso is a perspective."""
    fr = renderer_for(resting, camera=camera)
    try:
        assert fr.plotter.camera.parallel_projection
        direction = np.subtract(fr.view.position, fr.view.focal_point)
        direction /= np.linalg.norm(direction)
        near, far = project(fr, [[0.2, 0.3, 0.2], np.add([0.2, 0.3, 0.2], 0.6 * direction)])
        assert np.abs(near - far).max() < 0.5
    finally:
        fr.close()
    fr = renderer_for(resting, camera="iso")
    try:
        assert not fr.plotter.camera.parallel_projection
    finally:
        fr.close()


@needs_render
def test_ruler_in_metres_along_the_front_edge(resting):
    fr = renderer_for(resting, size=(640, 480), camera="front")
    try:
        labels, ticks = fr.ruler_labels, fr.ruler_ticks
        assert labels[0] == "0.0" and labels[-1].endswith(" m")
        values = [float(label.split()[0]) for label in labels]
        assert values[-1] <= 1.0 and np.allclose(np.diff(values), values[1] - values[0])
        assert np.allclose(ticks[:, 0], values)  # each label at its distance from the corner
        # a tick stands under the world point it names: the same image column in this view
        columns = project(fr, ticks)[:, 0]
        named = project(fr, [[v, 0.0, 1.0] for v in values])[:, 0]
        assert np.abs(columns - named).max() < 0.5
        pixels = (columns[-1] - columns[0]) / (values[-1] - values[0])
        assert pixels == pytest.approx(fr.view.pixels_per_metre(480), rel=1e-3)
    finally:
        fr.close()


@needs_render
@pytest.mark.parametrize("camera", ["iso", "front"])
def test_floor_drawn_below_resting_spheres(resting, camera):
    """A particle on the floor is a whole sphere: the floor is drawn below its lowest point."""
    from pbfcli.render import SPHERE_SCALE

    with Trajectory(resting) as traj:
        lowest = float(traj.positions(0)[:, 1].min())
        spacing = traj.scene["fluid"]["spacing"]
    fr = renderer_for(resting, camera=camera)
    try:
        assert fr.floor_level <= lowest - SPHERE_SCALE * spacing / 2 + 1e-9
        assert fr.floor_level >= -SPHERE_SCALE * spacing  # and not far below the tank
    finally:
        fr.close()


@needs_render
def test_gif_defaults_to_a_shareable_width_mp4_to_full_size(tmp_path_factory, tmp_path):
    import imageio_ffmpeg

    path = _trajectory(tmp_path_factory, "big", FALLING, overrides=["render.size=[1280, 720]"])
    gif = render(path, tmp_path / "m.gif")
    assert gif.size == (640, 360)
    with Image.open(gif.output) as im:
        assert im.size == (640, 360) and im.n_frames == 3
    mp4 = render(path, tmp_path / "m.mp4", frames="0")
    assert mp4.size == (1280, 720)
    assert tuple(next(imageio_ffmpeg.read_frames(str(mp4.output)))["size"]) == (1280, 720)
    assert render(path, tmp_path / "w.gif", frames="0", size=(800, 450)).size == (800, 450)


@pytest.mark.parametrize("args, message", [
    (["--particles"], "needs --surface"),
    (["--cube-size", "0.5"], "need --surface"),
    (["--surface", "--iso", "3"], "iso_value"),
])
def test_surface_options_without_surface_are_refused(resting, tmp_path, args, message):
    result = CliRunner().invoke(main, ["render", str(resting), "-o", str(tmp_path / "x.png"),
                                       "--frames", "0", "-q", *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("command", ["render", "export"])
def test_missing_pysplashsurf_is_one_line(resting, tmp_path, command):
    """--surface without splashsurf's bindings: one line naming them and the render extra."""
    code = ("import sys; sys.modules['pysplashsurf'] = None; from pbfcli.cli import main; "
            "main(prog_name='pbf')")
    out = tmp_path / ("x.png" if command == "render" else "x")
    proc = subprocess.run([sys.executable, "-c", code, command, str(resting), "-q", "--surface",
                           "--frames", "0", "-o", str(out)], capture_output=True, text=True,
                          timeout=120)
    err = proc.stderr.strip()
    assert proc.returncode == 2, err
    assert len(err.splitlines()) == 1 and "pysplashsurf" in err and "[render]" in err, err
    assert not out.exists()
