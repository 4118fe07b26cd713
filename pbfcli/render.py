"""Offscreen rendering of trajectories to MP4, GIF or PNG frames: the API under ``pbf render``.

The scene is a PyVista plotter, off screen: particles as points rendered as lit spheres (VTK's
sphere impostors), coloured by speed (m/s), density (kg/m^3) or a single water blue through a
lookup table with a labelled scalar bar; the domain as a floor with a grid and its twelve edges;
obstacles as solid shapes (a plane as its cut through the domain); the simulated time in the top
left corner; a camera that frames the domain (``iso``, ``front``, ``side``, ``top``). The colour
range is fixed for the whole movie, from a sample of frames.

One frame at a time: a frame's positions and colour field are read from the trajectory, written
into the plotter's point buffers, rendered and handed to the writer (imageio-ffmpeg's ffmpeg for
MP4, Pillow for GIF and PNG), so memory does not grow with the trajectory's length (a GIF's
palette frames excepted: Pillow assembles the file at the end, one byte per pixel per frame).
Each file is written under a new temporary name (:func:`pbfcli.files.temporary_beside`) and
renamed onto its own when complete: a link planted at a name is replaced, never written through.

Offscreen needs OpenGL through EGL (VTK's PyPI wheel; Mesa's llvmpipe on a machine without a
GPU). Whether it is there is tested once per process in a child process, because VTK crashes
the process that tries and fails; no OpenGL is one line, an :class:`InputError`, and so is a
missing PyVista, VTK, imageio-ffmpeg or Pillow. This module imports none of them at import
time: ``MAX_IMAGE_SIDE`` and the argument checks are usable without them.
"""

from __future__ import annotations

import importlib
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import InputError
from .files import refuse_link, temporary_beside
from .mesh import load_mesh, resolve_mesh_path
from .motion import Motion
from .scene import MAX_IMAGE_SIDE, MIN_IMAGE_SIDE, piston_position

if TYPE_CHECKING:  # h5py loads when a trajectory is opened, not with the scene's size checks
    from .trajectory import Trajectory

INSTALL_RENDER = "pip install 'pbfcli[render]'"
_DISTRIBUTIONS = {"vtkmodules": "vtk", "PIL": "pillow", "imageio_ffmpeg": "imageio-ffmpeg"}

COLOR_FIELDS = ("speed", "density", "none")
CAMERAS = ("iso", "front", "side", "top")
ORTHOGRAPHIC = ("front", "side", "top")  # engineering views; iso is a perspective
_FIELD_SOURCE = {"speed": "velocity", "density": "density"}
_LABELS = {"speed": "speed (m/s)", "density": "density (kg/m\u00b3)"}
SPHERE_SCALE = 1.4  # sphere diameter / particle spacing, at the domain centre
ISO_VIEW = (1.0, 0.30, 0.50)  # the iso camera's direction: parts front, side and up
KEY_LIGHT = (-0.45, 0.60, 0.85)  # where the key light shines from, in camera space: left, up, front
FILL_LIGHT = (0.60, -0.35, 0.70)  # the surface's fill light: right, below, front
BENEATH_SCALE = 0.6     # particles under a surface: their spheres this much smaller
BENEATH_OPACITY = 0.45  # the surface over particles
PNG_PATTERN = "frame_{:05d}.png"
RULER_LABEL_SPACING = 5  # ruler labels at least this many font heights apart
GIF_MAX_WIDTH = 640  # a GIF's default width at most: small enough to share, MP4 is full size

# Colours (RGB in 0..1): a dark slate studio, a pale floor, water blues.
BACKGROUND_TOP = (0.22, 0.25, 0.30)
BACKGROUND_BOTTOM = (0.05, 0.06, 0.08)
SKY_TOP = (0.44, 0.49, 0.55)     # behind a surface: a slate sky over a dark horizon
SKY_BOTTOM = (0.16, 0.18, 0.21)
FLOOR = (0.30, 0.32, 0.36)
EDGES = (0.78, 0.82, 0.88)
GRID = (0.40, 0.43, 0.48)
OBSTACLE = (0.80, 0.74, 0.66)
TEXT = (0.93, 0.95, 0.97)
CAPTION = (0.70, 0.74, 0.80)
WATER = (0.13, 0.46, 0.86)
# Sequential "water" map for speed: still water deep blue, fast water foaming white.
SPEED_MAP = ((0.00, (0.03, 0.13, 0.42)), (0.30, (0.07, 0.36, 0.80)),
             (0.60, (0.20, 0.68, 0.95)), (0.85, (0.62, 0.90, 0.98)),
             (1.00, (0.97, 0.99, 1.00)))
# Diverging map for density, white at the rest density: blue below, red above.
DENSITY_MAP = ((0.00, (0.19, 0.30, 0.75)), (0.25, (0.40, 0.60, 0.95)),
               (0.50, (0.93, 0.93, 0.93)), (0.75, (0.96, 0.55, 0.42)),
               (1.00, (0.70, 0.05, 0.15)))


@dataclass(frozen=True)
class RenderResult:
    """What a finished render wrote."""

    output: Path
    format: str                 # "mp4", "gif" or "png" (a folder of PNGs, or one PNG file)
    frames: tuple[int, ...]     # trajectory frame indices rendered, in order
    size: tuple[int, int]       # (width, height) of the images written
    fps: float                  # playback frames per second (MP4, GIF)
    color_by: str
    color_range: tuple[float, float] | None
    wall_time: float            # the whole call, start-up included
    frames_time: float = 0.0    # the frame loop alone: read, render, read back, write
    files: tuple[Path, ...] = ()  # the PNG files, for a folder of frames

    @property
    def frames_per_second(self) -> float:
        """Rendering rate over the whole call: frames per wall-clock second."""
        return len(self.frames) / max(self.wall_time, 1e-9)

    @property
    def steady_frames_per_second(self) -> float:
        """Rendering rate of the frame loop (the scene built and its shaders compiled)."""
        return len(self.frames) / max(self.frames_time, 1e-9)


# --------------------------------------------------------------------------- argument parsing
def parse_frames(spec, n_frames: int) -> range:
    """Frame indices from ``a:b:c`` (Python slice semantics, negatives from the end) or ``k``.

    Unlike a Python slice, an explicit start or stop beyond the trajectory is an error, and so is
    an empty selection.
    """
    if n_frames <= 0:
        raise InputError("the trajectory has no complete frames")
    if spec is None or (isinstance(spec, str) and spec.strip() in ("", ":", "::")):
        return range(n_frames)
    if isinstance(spec, range):
        spec = slice(spec.start, spec.stop, spec.step)
    if isinstance(spec, (int, np.integer)):
        k = int(spec)
        if not -n_frames <= k < n_frames:
            raise InputError(f"--frames {k}: out of range, the trajectory has {n_frames} frames "
                             f"(0..{n_frames - 1})")
        return range(k % n_frames, k % n_frames + 1)
    if isinstance(spec, slice):
        parts = [spec.start, spec.stop, spec.step]
        text = ":".join("" if p is None else str(p) for p in parts)
    else:
        text = str(spec).strip()
        pieces = text.split(":")
        if len(pieces) == 1:
            try:
                return parse_frames(int(pieces[0]), n_frames)
            except ValueError:
                raise InputError(f"--frames {text!r}: expected a frame number or a:b:c "
                                 "(Python slice of integers)") from None
        if len(pieces) > 3:
            raise InputError(f"--frames {text!r}: expected a:b:c (Python slice of integers)")
        try:
            parts = [int(p) if p.strip() else None for p in pieces] + [None] * (3 - len(pieces))
        except ValueError:
            raise InputError(f"--frames {text!r}: expected a:b:c (Python slice of integers)") \
                from None
    start, stop, step = parts
    if step == 0:
        raise InputError(f"--frames {text!r}: the step must not be 0")
    for name, value in (("start", start), ("stop", stop)):
        if value is not None and not -n_frames <= value <= n_frames:
            raise InputError(f"--frames {text!r}: {name} {value} is out of range, the trajectory "
                             f"has {n_frames} frames (0..{n_frames - 1})")
    chosen = range(n_frames)[slice(start, stop, step)]
    if len(chosen) == 0:
        raise InputError(f"--frames {text!r} selects no frames of the {n_frames} in the trajectory")
    return chosen


def parse_size(size) -> tuple[int, int]:
    """``(w, h)`` from ``"WxH"`` or a pair, each side MIN_IMAGE_SIDE..MAX_IMAGE_SIDE pixels."""
    if isinstance(size, str):
        text = size.strip().lower().replace("\u00d7", "x")
        try:
            w, h = (int(v) for v in text.split("x"))
        except ValueError:
            raise InputError(f"--size {size!r}: expected WIDTHxHEIGHT in pixels, e.g. 1280x720") \
                from None
    else:
        try:
            w, h = (int(v) for v in size)
        except (TypeError, ValueError):
            raise InputError(f"size {size!r}: expected [width, height] in pixels") from None
    if not (MIN_IMAGE_SIDE <= w <= MAX_IMAGE_SIDE and MIN_IMAGE_SIDE <= h <= MAX_IMAGE_SIDE):
        raise InputError(f"size {w}x{h}: each side from {MIN_IMAGE_SIDE} to {MAX_IMAGE_SIDE} px")
    return w, h


def output_format(path, folder: bool = False) -> str:
    """"mp4", "gif", "png" (one file) or "frames" (a folder of numbered PNGs) for ``path``.

    A path written with a trailing slash (``folder``) is a folder whatever its suffix.
    """
    folder = folder or str(path).endswith(("/", os.sep))
    path = Path(path)
    suffix = path.suffix.lower()
    if folder or path.is_dir() or suffix == "":
        return "frames"
    if suffix in (".mp4", ".gif", ".png"):
        return suffix[1:]
    if suffix in (".h5", ".hdf5", ".hdf", ".vtkhdf"):
        raise InputError(f"output {str(path)!r} looks like a trajectory; give a .mp4, .gif, "
                         ".png or a folder")
    raise InputError(f"output {str(path)!r}: unknown kind {suffix!r}; give a .mp4 or .gif file, "
                     "a .png file (one frame) or a folder for numbered PNG frames")


def default_output(trajectory: Path) -> Path:
    """An MP4 beside the trajectory: ``runs/dam.h5`` -> ``runs/dam.mp4``."""
    return trajectory.with_suffix(".mp4")


def _check_writable(path: Path, kind: str, trajectory: Path) -> None:
    """Refuse, before any rendering, an output that cannot be written or would clobber input."""
    try:
        if path.exists() and trajectory.exists() and path.resolve() == trajectory.resolve():
            raise InputError(f"output {str(path)!r} is the input trajectory")
    except OSError:
        pass
    folder = path if kind == "frames" else (path.parent if str(path.parent) else Path("."))
    parent = folder.parent if kind == "frames" else folder
    if kind == "frames":
        refuse_link(folder)  # the frames go into this folder, not into one a link names
        if folder.exists() and not folder.is_dir():
            raise InputError(f"output {str(path)!r} exists and is not a folder")
        if not folder.exists() and not parent.is_dir():
            raise InputError(f"output {str(path)!r}: folder {str(parent)!r} does not exist")
    else:
        if not folder.is_dir():
            raise InputError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
        if path.is_dir():
            raise InputError(f"output {str(path)!r} is a folder; give a file name or end it with /")
        if path.exists() and not os.access(path, os.W_OK):
            raise InputError(f"output {str(path)!r} exists and is not writable")
    probe_dir = folder if folder.exists() else parent
    try:  # os.access is no test for root or a read-only file system: try a file for real
        fd, probe = tempfile.mkstemp(prefix=".pbf-render-", dir=probe_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"output {str(path)!r}: folder {str(probe_dir)!r} is not writable "
                         f"({exc.strerror or exc})") from None


# --------------------------------------------------------------------------- optional dependencies
def _require(module: str):
    """Import ``module`` of the render extra; where it cannot be, one line naming the install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        missing = (getattr(exc, "name", None) or module).split(".")[0]
        why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InputError(f"rendering needs {_DISTRIBUTIONS.get(missing, missing)} and cannot "
                         f"import it ({why}); install the render extra: {INSTALL_RENDER}") \
            from None


def _pyvista():
    """PyVista, imported with VTK's EGL window chosen before any plotter exists."""
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    return _require("pyvista")


# --------------------------------------------------------------------------- OpenGL
_OPENGL: dict[str, str] = {}
# Plain VTK, not PyVista: importing PyVista costs the child 1-2 s more here, for an 8 x 8 test.
_PROBE = r"""
import os, sys
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (the OpenGL factory)
from vtkmodules.vtkRenderingCore import vtkRenderWindow, vtkRenderer
from vtkmodules.vtkCommonCore import vtkUnsignedCharArray
w = vtkRenderWindow()
w.SetOffScreenRendering(1)
w.SetSize(8, 8)
r = vtkRenderer()
r.SetBackground(1.0, 0.0, 0.0)
w.AddRenderer(r)
if not w.SupportsOpenGL():
    sys.exit(3)
w.Render()
a = vtkUnsignedCharArray()
w.GetPixelData(0, 0, 7, 7, 0, a, 0)
if a.GetNumberOfTuples() != 64 or a.GetValue(0) < 200:
    sys.exit(4)
print(w.GetClassName())
"""


def check_opengl() -> str:
    """The VTK render window class that works offscreen here; InputError where none does.

    The probe runs in a child process (a failed EGL context takes its process down with it) and
    its answer is kept for the rest of this process.
    """
    _pyvista()
    if "window" in _OPENGL:
        return _OPENGL["window"]
    hint = ("install Mesa's EGL (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) "
            "or run where a GPU driver provides EGL")
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                              timeout=120, env=dict(os.environ))
    except (OSError, subprocess.SubprocessError) as exc:
        raise InputError(f"no OpenGL for offscreen rendering: the probe failed ({exc}); "
                         f"{hint}") from None
    window = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    if proc.returncode != 0 or not window:
        why = {3: "VTK found no OpenGL", 4: "an offscreen frame came back empty"}.get(
            proc.returncode, "VTK could not create an EGL/OpenGL context (the probe "
            + (f"crashed, signal {-proc.returncode})" if proc.returncode < 0
               else f"exited {proc.returncode})"))
        raise InputError(f"no OpenGL for offscreen rendering: {why}; {hint}")
    _OPENGL["window"] = window
    return window


# --------------------------------------------------------------------------- colours
@dataclass(frozen=True)
class Coloring:
    """How particles are coloured: a field name, its label with units, a fixed range, a map."""

    name: str                                   # "speed", "density" or "none"
    label: str = ""
    range: tuple[float, float] | None = None
    stops: tuple = ()

    def values(self, traj: Trajectory, k: int) -> np.ndarray | None:
        """The colour field of frame k [N] (float32), or None for a single colour."""
        if self.name == "none":
            return None
        if self.name == "speed":
            v = np.asarray(traj.field("velocity", k), dtype=np.float32)
            return np.sqrt(np.einsum("ij,ij->i", v, v))
        return np.asarray(traj.field("density", k), dtype=np.float32)

    def table(self, n: int = 256) -> np.ndarray:
        """The map as n RGBA rows of uint8, the stops interpolated linearly."""
        xs = np.array([s[0] for s in self.stops])
        rgb = np.array([s[1] for s in self.stops])
        t = np.linspace(0.0, 1.0, n)
        table = np.stack([np.interp(t, xs, rgb[:, c]) for c in range(3)], axis=1)
        return np.c_[np.round(255 * table), np.full(n, 255)].astype(np.uint8)


def _nice_ceiling(x: float) -> float:
    """The smallest of 1, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10 x 10^k that is >= x."""
    if not np.isfinite(x) or x <= 0:
        return 1.0
    e = math.floor(math.log10(x))
    for m in (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0):
        if m * 10.0 ** e >= x * (1 - 1e-9):
            return m * 10.0 ** e
    return 10.0 ** (e + 1)


def choose_coloring(traj: Trajectory, color_by: str, frames: range) -> Coloring:
    """The colouring for ``color_by`` with a range fixed over the movie (from up to 12 frames)."""
    if color_by not in COLOR_FIELDS:
        raise InputError(f"--color-by {color_by!r}: unknown colour field; allowed: "
                         f"{', '.join(COLOR_FIELDS)}")
    if color_by == "none":
        return Coloring("none")
    source = _FIELD_SOURCE[color_by]
    if source not in traj.fields:
        written = ", ".join(traj.fields) or "positions only"
        raise InputError(f"--color-by {color_by}: the trajectory has no {source} field "
                         f"(written: {written}; see output.fields); use --color-by none")
    picks = sorted({frames[int(i)] for i in np.linspace(0, len(frames) - 1, min(12, len(frames)))})
    coloring = Coloring(color_by, _LABELS[color_by])
    samples = [coloring.values(traj, k) for k in picks]
    samples = [s[np.isfinite(s)] for s in samples]
    samples = [s for s in samples if s.size]
    pooled = np.concatenate(samples) if samples else np.zeros(1, dtype=np.float32)
    if color_by == "speed":  # pooled, so a few runaway particles do not wash the colours out
        top = float(np.percentile(pooled, 99.5))
        return Coloring("speed", _LABELS["speed"], (0.0, _nice_ceiling(max(top, 1e-3))),
                        SPEED_MAP)
    rho0 = float(traj.scene.get("fluid", {}).get("rest_density", 1000.0))
    dev = float(np.percentile(np.abs(pooled / rho0 - 1.0), 99.0))
    dev = min(max(_nice_ceiling(max(dev, 1e-3)), 0.005), 1.0)
    return Coloring("density", _LABELS["density"], (rho0 * (1 - dev), rho0 * (1 + dev)),
                    DENSITY_MAP)


# --------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class View:
    """The camera: position, focal point, view-up, view angle and window centre."""

    position: tuple[float, float, float]
    focal_point: tuple[float, float, float]
    view_up: tuple[float, float, float]
    view_angle: float
    window_center: tuple[float, float]
    parallel_scale: float | None = None  # orthographic: half the image height in metres

    def pixels_per_metre(self, height: int) -> float:
        """Image pixels per metre at the focal point (everywhere, for an orthographic view)."""
        if self.parallel_scale is not None:
            return (height / 2) / self.parallel_scale
        dist = float(np.linalg.norm(np.subtract(self.position, self.focal_point)))
        return (height / 2) / (dist * math.tan(math.radians(self.view_angle) / 2))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def scene_up(scene: dict) -> np.ndarray:
    """Up: against gravity, else +y."""
    g = np.asarray(scene.get("physics", {}).get("gravity", [0.0, -9.81, 0.0]), dtype=np.float64)
    return _unit(-g) if np.linalg.norm(g) > 0 else np.array([0.0, 1.0, 0.0])


def frame_domain(lo, hi, up, camera: str, aspect: float, box=(-0.94, 0.94, -0.92, 0.84),
                 view_angle: float = 24.0) -> View:
    """A camera that fits the domain box [lo, hi] into ``box`` (NDC x0, x1, y0, y1).

    ``front`` looks along the narrowest horizontal axis of the domain, ``side`` along the other,
    ``top`` down against ``up``, ``iso`` from the front, a little from the side and above.
    ``front``, ``side`` and ``top`` are orthographic (parallel projection: an engineering view,
    to scale everywhere in the image), ``iso`` is a perspective.
    PyVista's ``reset_camera`` fits a bounding sphere into the whole window; this fits the box's
    eight corners into a part of it (the colour bar keeps the rest), through an off-centre window.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre, ext = (lo + hi) / 2, np.maximum(hi - lo, 1e-9)
    up = _unit(up)
    vertical = int(np.argmax(np.abs(up)))
    horizontal = [i for i in range(3) if i != vertical]
    thin = min(horizontal, key=lambda i: (ext[i], -i))  # a tie: look along z, x to the right
    wide = next(i for i in horizontal if i != thin)
    axes = np.eye(3)
    front = _unit(axes[thin] - up * np.dot(axes[thin], up))
    side = _unit(axes[wide] - up * np.dot(axes[wide], up))
    direction = {"front": front, "side": side, "top": up,
                 "iso": _unit(ISO_VIEW[0] * front + ISO_VIEW[1] * side + ISO_VIEW[2] * up)}[camera]
    view_up = -front if camera == "top" else up
    view_up = _unit(view_up - direction * np.dot(view_up, direction))
    right = np.cross(-direction, view_up)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])]) - centre
    xr, yu, zd = corners @ right, corners @ view_up, corners @ direction
    ax, ay = (box[1] - box[0]) / 2, (box[3] - box[2]) / 2
    if camera in ORTHOGRAPHIC:
        # half the image height in metres that fits the projected corners into the box
        scale = max((xr.max() - xr.min()) / (2 * ax * aspect), (yu.max() - yu.min()) / (2 * ay))
        scale = max(scale, 1e-9)
        nx, ny = xr / (scale * aspect), yu / scale
        cx = (box[0] + box[1]) / 2 - (nx.max() + nx.min()) / 2
        cy = (box[2] + box[3]) / 2 - (ny.max() + ny.min()) / 2
        dist = float(np.max(zd)) + float(np.linalg.norm(ext))
        return View(tuple(centre + direction * dist), tuple(centre), tuple(view_up), view_angle,
                    (float(cx), float(cy)), float(scale))
    tan_v = math.tan(math.radians(view_angle) / 2)
    tan_h = tan_v * aspect
    dist = float(np.max(np.maximum(zd + np.abs(xr) / (ax * tan_h),
                                   zd + np.abs(yu) / (ay * tan_v))))
    dist = max(dist, float(np.max(zd)) + 1e-3 * float(np.linalg.norm(ext)))
    depth = dist - zd
    nx, ny = xr / (depth * tan_h), yu / (depth * tan_v)
    # Fill the box: shrink the view angle to the projected extent, then centre it in the box.
    scale = max((nx.max() - nx.min()) / (2 * ax), (ny.max() - ny.min()) / (2 * ay))
    tan_v *= scale
    angle = 2 * math.degrees(math.atan(tan_v))
    nx, ny = nx / scale, ny / scale
    cx = (box[0] + box[1]) / 2 - (nx.max() + nx.min()) / 2
    cy = (box[2] + box[3]) / 2 - (ny.max() + ny.min()) / 2
    return View(tuple(centre + direction * dist), tuple(centre), tuple(view_up), angle,
                (float(cx), float(cy)))


# --------------------------------------------------------------------------- the renderer
class FrameRenderer:
    """An offscreen PyVista scene of one trajectory: draw(positions, values, time) -> RGB image.

    Build it once, then draw each frame; the particle buffers are reused between frames.
    ``surface=True`` draws the fluid's reconstructed surface (handed to :meth:`draw` per frame)
    instead of the particles, or over them with ``particles_beneath=True`` (the surface then
    translucent, the particles smaller). ``plotter`` is the :class:`pyvista.Plotter`, for
    anything more.
    """

    def __init__(self, scene: dict, n_particles: int, size, camera: str = "iso",
                 coloring: Coloring | None = None, caption: str = "", surface: bool = False,
                 particles_beneath: bool = False, scene_source: str = ""):
        """``scene_source``: the scene file's path, which mesh obstacles' paths are relative
        to."""
        check_opengl()
        self.scene_source = scene_source
        self._moving: list = []  # (actor, motion) of the obstacles drawn where they are
        pv = _pyvista()
        self.scene, self.size = scene, (int(size[0]), int(size[1]))
        self.coloring = coloring or Coloring("none")
        self.surface_mode = bool(surface)
        self.show_particles = not surface or particles_beneath
        w, h = self.size
        dom = scene.get("domain", {})
        self.lo = np.asarray(dom.get("min", [0, 0, 0]), float)
        self.hi = np.asarray(dom.get("max", [1, 1, 1]), float)
        self.up = scene_up(scene)
        self.spacing = float(scene.get("fluid", {}).get("spacing", 0.02))
        colored = self.coloring.name != "none"
        # the image part the domain fills: the colour bar on the right, the ruler below
        box = (-0.94, 0.66, -0.80, 0.84) if colored else (-0.94, 0.94, -0.80, 0.84)
        self.view = frame_domain(self.lo, self.hi, self.up, camera, w / h, box=box)

        # No MSAA and no FXAA: either costs more than the whole frame on llvmpipe.
        pl = pv.Plotter(off_screen=True, window_size=[w, h], lighting="none", line_smoothing=True)
        pl.disable_anti_aliasing()
        # One key light from the upper left of the camera, as a studio shot (and cheaper per
        # sphere fragment on llvmpipe than PyVista's light kit of five).
        pl.add_light(pv.Light(position=KEY_LIGHT, light_type="camera light"))
        if self.surface_mode:
            # a dim fill from the lower right, so the shadowed side of a wave is not black
            pl.add_light(pv.Light(position=FILL_LIGHT, light_type="camera light",
                                  intensity=0.35))
            pl.set_background(SKY_BOTTOM, top=SKY_TOP)
        else:
            pl.set_background(BACKGROUND_BOTTOM, top=BACKGROUND_TOP)
        self.plotter = pl
        self._add_domain(pv)
        self._add_scale(pv)
        self._add_obstacles(pv)

        # The particles start at the domain centre, so that the clipping range PyVista derives
        # from the scene's bounds below is the domain's.
        centre = np.float32((self.lo + self.hi) / 2)
        # (one at least: PyVista draws no empty mesh, and frames of emitters and sinks resize
        # the cloud to their own count, none included)
        self.cloud = pv.PolyData(np.tile(centre, (max(1, n_particles), 1)))
        bar_args = None
        if colored:
            lo_c, hi_c = self.coloring.range
            span = hi_c - lo_c
            digits = max(0, min(4, 1 - int(math.floor(math.log10(span / 4))) if span > 0 else 2))
            bar_args = dict(
                title=self.coloring.label, n_labels=5, fmt=f"%.{digits}f", vertical=True,
                position_x=0.865, position_y=0.16, width=0.12, height=0.66, color=TEXT,
                title_font_size=self._font(0.026), label_font_size=self._font(0.022),
                unconstrained_font_size=True)
        if self.show_particles:
            style = dict(render_points_as_spheres=True, point_size=self.point_size(),
                         ambient=0.42, diffuse=0.62, specular=0.38, specular_power=36,
                         reset_camera=False,
                         interpolate_before_map=False)  # one colour per point: no texture
            if self.surface_mode:  # beneath a translucent surface: the particles, smaller
                style["point_size"] = max(2.0, BENEATH_SCALE * style["point_size"])
            self._colour(pv, style, self.cloud, bar_args if not self.surface_mode else None)
            particles = pl.add_mesh(self.cloud, **style)
            particles.prop.specular_color = (1.0, 1.0, 1.0)  # a white highlight, any colour
        if self.surface_mode:
            # A placeholder triangle at the centre until the first frame's mesh replaces it.
            self.mesh = pv.PolyData(np.tile(centre, (3, 1)) + np.eye(3, dtype=np.float32) * 1e-6,
                                    faces=[3, 0, 1, 2])
            self.mesh.point_data["Normals"] = np.tile(np.float32(self.up), (3, 1))
            style = dict(smooth_shading=True, ambient=0.18, diffuse=0.70, specular=0.75,
                         specular_power=70, reset_camera=False,
                         opacity=BENEATH_OPACITY if self.show_particles else 1.0)
            self._colour(pv, style, self.mesh, bar_args)
            self.surface_actor = pl.add_mesh(self.mesh, **style)
            self.surface_actor.prop.specular_color = (1.0, 1.0, 1.0)
        if colored:  # what add_scalar_bar does not set: a slim bar, its title above, left, bold
            bar = pl.scalar_bar
            bar.SetBarRatio(0.22)
            bar.SetTextPositionToSucceedScalarBar()
            bar.SetVerticalTitleSeparation(max(4, self._font(0.012)))
            bar.GetTitleTextProperty().SetJustificationToLeft()
            bar.GetTitleTextProperty().SetBold(True)

        margin = int(0.025 * h)
        self.time_text = pl.add_text("", position=(margin, h - margin), color=TEXT)
        self.time_text.prop.font_size = self._font(0.040)
        self.time_text.prop.bold = True
        self.time_text.prop.justification_vertical = "top"
        if caption:  # top right, above the colour bar: the bottom of the image is the ruler's
            text = pl.add_text(caption, position=(w - margin, h - margin),
                               color=TEXT if self.surface_mode else CAPTION)
            text.prop.justification_horizontal = "right"
            text.prop.justification_vertical = "top"
            text.prop.font_size = self._font(0.022)

        pl.camera_position = [self.view.position, self.view.focal_point, self.view.view_up]
        pl.camera.view_angle = self.view.view_angle
        if self.view.parallel_scale is not None:
            pl.camera.parallel_projection = True
            pl.camera.parallel_scale = self.view.parallel_scale
        # PyVista has no window centre; VTK's shifts the image the other way.
        pl.camera.SetWindowCenter(*(-c for c in self.view.window_center))
        # PyVista's render() does nothing before a plotter's first show() or screenshot(); this
        # first screenshot also compiles the shaders now rather than in the first frame.
        pl.screenshot(return_img=False)

    def _colour(self, pv, style: dict, mesh, bar_args) -> None:
        """Colour ``mesh`` by this renderer's field through its lookup table, or water blue."""
        if self.coloring.name == "none":
            style.update(color=WATER)
            return
        mesh[self.coloring.name] = np.zeros(mesh.n_points, dtype=np.float32)
        style.update(scalars=self.coloring.name, show_scalar_bar=bar_args is not None,
                     cmap=pv.LookupTable(values=self.coloring.table(),
                                         scalar_range=self.coloring.range))
        if bar_args is not None:
            style["scalar_bar_args"] = bar_args

    def _font(self, fraction: float) -> int:
        return max(9, int(round(self.size[1] * fraction)))

    @property
    def floor_gap(self) -> float:
        """How far (m) the floor is drawn below the domain's floor: a particle resting on the
        floor is a sphere of radius SPHERE_SCALE x spacing / 2 around a centre half a spacing
        up, and a surface lies on the floor; drawn lower, the floor cuts neither."""
        return (SPHERE_SCALE / 2 if self.show_particles else 0.25) * self.spacing

    def _add_domain(self, pv) -> None:
        lo, hi, pl = self.lo, self.hi, self.plotter
        bounds = (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
        pl.add_mesh(pv.Box(bounds=bounds).outline(), color=EDGES, lighting=False, opacity=0.85,
                    line_width=max(1.0, self.size[1] / 480), reset_camera=False)
        # The floor, the face of the box that faces up, with a faint grid of a nice step (0.1 m
        # for a 1-2 m tank) for a sense of scale: cells of a rectilinear grid, edges shown.
        vertical = int(np.argmax(np.abs(self.up)))
        a, b = (i for i in range(3) if i != vertical)
        step = _nice_ceiling(max(hi[a] - lo[a], hi[b] - lo[b]) / 16)
        coords = [None, None, None]
        for i in (a, b):
            inner = step * np.arange(math.floor(lo[i] / step + 1e-6) + 1,
                                     math.ceil(hi[i] / step - 1e-6))
            coords[i] = np.concatenate([[lo[i]], inner, [hi[i]]])
        gap = self.floor_gap * np.sign(self.up[vertical])
        coords[vertical] = [(lo[vertical] if self.up[vertical] > 0 else hi[vertical]) - gap]
        self.floor_level = float(coords[vertical][0])
        floor = pv.RectilinearGrid(*coords).extract_surface(algorithm="dataset_surface")
        pl.add_mesh(floor, color=FLOOR, ambient=0.35, diffuse=0.65, specular=0.0,
                    show_edges=True, edge_color=GRID, line_width=1.0, reset_camera=False)

    def _add_scale(self, pv) -> None:
        """A ruler in metres along the floor's edge nearest the viewer, across the image: ticks
        at a round step from the domain's corner, labelled (the last with its unit)."""
        lo, hi, view = self.lo, self.hi, self.view
        direction = _unit(np.subtract(view.position, view.focal_point))
        view_up = np.asarray(view.view_up, float)
        right = np.cross(-direction, view_up)
        vertical = int(np.argmax(np.abs(self.up)))
        horizontal = [i for i in range(3) if i != vertical]
        a = max(horizontal, key=lambda i: abs(right[i]))
        b = next(i for i in horizontal if i != a)
        toward = direction - view_up  # the floor edge toward the viewer, lower in the image
        base = np.where(self.up > 0, lo, hi).astype(float)
        base[b] = hi[b] if toward[b] > 0 else lo[b]
        base[vertical] = (lo if self.up[vertical] > 0 else hi)[vertical] \
            - self.floor_gap * np.sign(self.up[vertical])
        length = hi[a] - lo[a]
        # labels at least RULER_LABEL_SPACING fonts apart across the image
        across = length * view.pixels_per_metre(self.size[1])
        labels_fit = max(1, int(across / (RULER_LABEL_SPACING * self._font(0.024))))
        step = _ruler_step(length / min(5, labels_fit))
        n = int(math.floor(length / step + 1e-6))
        tick = 0.025 * float(np.max(hi - lo))
        down = -np.sign(self.up[vertical]) * np.eye(3)[vertical]
        if view.parallel_scale is not None and abs(np.dot(down, direction)) > 0.9:
            down = -view_up  # the top view: ticks point down the image
        start = lo[a] if right[a] > 0 else hi[a]
        sign = 1.0 if right[a] > 0 else -1.0
        points, lines, labels = [], [], []
        for i in range(n + 1):
            p = base.copy()
            p[a] = start + sign * i * step
            points += [p, p + tick * down]
            lines += [2, 2 * i, 2 * i + 1]
            labels.append(_metres(i * step, step) + (" m" if i == n else ""))
        self.ruler_labels = tuple(labels)
        self.ruler_ticks = np.array(points[0::2])  # where each label's tick meets the ruler
        ruler = pv.PolyData(np.array(points), lines=lines)
        end = base.copy()
        end[a] = start + sign * n * step
        ruler = ruler.merge(pv.Line(base, end))
        width = max(1.0, self.size[1] / 360)
        self.plotter.add_mesh(ruler, color=TEXT, lighting=False, line_width=width,
                              reset_camera=False)
        label_at = np.array(points[1::2]) + 0.6 * tick * down
        self.plotter.add_point_labels(
            label_at, labels, font_size=self._font(0.024), text_color=TEXT, bold=False,
            shape=None, show_points=False, always_visible=True, reset_camera=False,
            justification_horizontal="center", justification_vertical="top")

    def _add_obstacles(self, pv) -> None:
        lo, hi = self.lo, self.hi
        bounds = (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
        for ob in self.scene.get("obstacle", []) or []:
            kind = ob.get("type")
            style = dict(color=OBSTACLE, smooth_shading=True, specular=0.3, specular_power=20,
                         ambient=0.5, diffuse=0.6, reset_camera=False)
            if kind == "sphere":
                mesh = pv.Sphere(radius=float(ob["radius"]), center=ob["center"],
                                 theta_resolution=64, phi_resolution=48)
            elif kind == "box":
                b = np.asarray(ob["min"], float), np.asarray(ob["max"], float)
                mesh = pv.Box(bounds=(b[0][0], b[1][0], b[0][1], b[1][1], b[0][2], b[1][2]))
                style["smooth_shading"] = False
            elif kind == "mesh":
                mesh = self._mesh_obstacle(pv, ob)
                if mesh is None:
                    continue
            elif kind == "plane":
                big = 4.0 * float(np.linalg.norm(hi - lo))
                plane = pv.Plane(center=ob["point"], direction=ob["normal"], i_size=big,
                                 j_size=big, i_resolution=1, j_resolution=1)
                mesh = plane.clip_box(bounds, invert=False).extract_surface(
                    algorithm="dataset_surface")
                if mesh.n_points == 0:
                    continue
                style.update(opacity=0.55, smooth_shading=False)
            else:
                continue
            actor = self.plotter.add_mesh(mesh, **style)
            if "motion" in ob:
                self._track(actor, ob["motion"])
        piston = (self.scene.get("domain") or {}).get("piston")
        if piston and "motion" in piston:  # the moving face: a translucent plate
            self._add_piston(pv, piston)

    def _mesh_obstacle(self, pv, ob: dict):
        """A mesh obstacle as PyVista's PolyData, transformed as the scene says (None: its
        file cannot be read here; the frames are drawn without it)."""
        try:
            tri = load_mesh(resolve_mesh_path(ob["path"], self.scene_source), "obstacle.path",
                            self.scene_source, ob.get("scale", 1.0),
                            ob.get("rotate", (0.0, 0.0, 0.0)), ob.get("translate", (0.0, 0.0, 0.0)))
        except (InputError, OSError):
            return None
        faces = np.hstack([np.full((len(tri.faces), 1), 3), tri.faces]).reshape(-1)
        return pv.PolyData(np.asarray(tri.vertices, dtype=np.float64), faces)

    def _add_piston(self, pv, piston: dict) -> None:
        axis = "xyz".index(piston["face"][1])
        lower = piston["face"][0] == "-"
        fluid = self.scene.get("fluid") or {}
        h = float(fluid.get("spacing", 0.02)) * float(fluid.get("smoothing_ratio", 2.0))
        position = piston_position(piston, h)
        centre = (self.lo + self.hi) / 2
        centre[axis] = self.lo[axis] + position if lower else self.hi[axis] - position
        normal = np.zeros(3)
        normal[axis] = 1.0
        sizes = [self.hi[a] - self.lo[a] for a in range(3) if a != axis]
        plate = pv.Plane(center=centre, direction=normal, i_size=sizes[1], j_size=sizes[0],
                         i_resolution=1, j_resolution=1)
        actor = self.plotter.add_mesh(plate, color=OBSTACLE, opacity=0.7, ambient=0.5,
                                      diffuse=0.6, reset_camera=False)
        self._track(actor, piston["motion"])

    def _track(self, actor, motion_table: dict) -> None:
        try:  # the scene as resolved in the file; one that is not understood stays put
            self._moving.append((actor, Motion.from_table(motion_table, self.lo)))
        except (KeyError, TypeError, ValueError):
            pass

    def _place_moving(self, time_s: float) -> None:
        """Put each moving obstacle where its motion has it at ``time_s`` (world coordinates:
        the motion's pose is in solver coordinates, origin = domain.min)."""
        for actor, motion in self._moving:
            pose = motion.pose(time_s)
            matrix = np.eye(4)
            matrix[:3, :3] = pose.rotation
            matrix[:3, 3] = pose.translation + self.lo - pose.rotation @ self.lo
            actor.user_matrix = matrix

    def point_size(self) -> float:
        """Sphere diameter in pixels: a little over the particle spacing, at the domain centre."""
        per_metre = self.view.pixels_per_metre(self.size[1])
        return float(max(2.0, SPHERE_SCALE * self.spacing * per_metre))

    def draw(self, positions, values=None, time_s: float | None = None,
             surface=None) -> np.ndarray:
        """Render one frame; the image as uint8 [height, width, 3], rows from the top.

        ``surface``: the frame's surface mesh (a renderer built with ``surface=True``), its
        colour field, if any, as point data of the colour field's name."""
        if self.show_particles:
            if len(positions) != self.cloud.n_points:  # emitters and sinks change the count
                self._resize_cloud(len(positions))
            self.cloud.points[:] = positions
            if values is not None and self.coloring.name != "none":
                self.cloud.point_data[self.coloring.name][:] = values
        if self.surface_mode and surface is not None:
            name = self.coloring.name
            if surface.n_points == 0:  # no fluid: nothing drawn, not the last frame's mesh
                self.surface_actor.visibility = False
            else:
                self.surface_actor.visibility = True
                self.mesh.copy_from(surface, deep=False)
                if name != "none":
                    if name not in self.mesh.point_data:
                        self.mesh.point_data[name] = np.zeros(self.mesh.n_points, np.float32)
                    self.mesh.set_active_scalars(name)
        if time_s is not None:
            self.time_text.input = f"t = {time_s:.3f} s"
            self._place_moving(time_s)
        self.plotter.render()  # screenshot() reads the window back, it does not render
        return np.asarray(self.plotter.screenshot(return_img=True))

    def _resize_cloud(self, count: int) -> None:
        """Give the particle cloud ``count`` points (its vertices and colour field with it)."""
        pv = _pyvista()
        cloud = pv.PolyData(np.zeros((count, 3), dtype=np.float32)) if count else pv.PolyData()
        if self.coloring.name != "none":
            cloud.point_data[self.coloring.name] = np.zeros(count, dtype=np.float32)
        self.cloud.copy_from(cloud, deep=True)
        if self.coloring.name != "none":
            self.cloud.set_active_scalars(self.coloring.name)

    def close(self) -> None:
        try:
            self.plotter.close()
        except Exception:  # closing must never mask the error that got us here
            pass


def _ruler_step(x: float) -> float:
    """The smallest of 1, 2, 5 x 10^k that is >= x."""
    e = math.floor(math.log10(x)) if np.isfinite(x) and x > 0 else 0
    return next((m * 10.0**e for m in (1.0, 2.0, 5.0) if m * 10.0**e >= x * (1 - 1e-9)),
                10.0 ** (e + 1))


def _metres(value: float, step: float) -> str:
    """A ruler label with the decimals its step needs: 0.0, 0.5, 1.0 or 0.00, 0.25, 0.50."""
    digits = next((d for d in range(7) if abs(round(step * 10**d) - step * 10**d) < 1e-6), 6)
    return f"{value:.{digits}f}"


# --------------------------------------------------------------------------- writers
class _Mp4Writer:
    def __init__(self, path: Path, size, fps: float):
        imageio_ffmpeg = _require("imageio_ffmpeg")
        self.path, self.size = path, size
        self.tmp = temporary_beside(path)  # ffmpeg (-y) writes over this new file of ours
        self._gen = imageio_ffmpeg.write_frames(
            str(self.tmp), size, fps=float(fps), codec="libx264", quality=None,
            pix_fmt_in="rgb24", pix_fmt_out="yuv420p", macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=["-crf", "20", "-preset", "fast", "-movflags", "+faststart"])
        self._gen.send(None)

    def write(self, img: np.ndarray) -> None:
        self._gen.send(img)

    def close(self) -> list[Path]:
        self._gen.close()
        os.replace(self.tmp, self.path)
        return [self.path]

    def abort(self) -> None:
        try:
            self._gen.close()
        except Exception:
            pass
        self.tmp.unlink(missing_ok=True)


class _GifWriter:
    def __init__(self, path: Path, size, fps: float):
        self.path, self.frames = path, []
        self.duration = max(20, int(round(100.0 / fps)) * 10)  # GIF counts centiseconds
        self.tmp: Path | None = None

    def write(self, img: np.ndarray) -> None:
        Image = _require("PIL.Image")
        self.frames.append(Image.fromarray(img).quantize(colors=255,
                                                         method=Image.Quantize.MEDIANCUT,
                                                         dither=Image.Dither.NONE))

    def close(self) -> list[Path]:
        first, rest = self.frames[0], self.frames[1:]
        # Each frame its own median-cut palette (a palette shared by all frames bands the
        # colours visibly), and optimize: Pillow drops the unused palette entries and stores
        # only the rectangle that changed from the frame before; a third of the size here.
        self.tmp = temporary_beside(self.path)
        first.save(self.tmp, format="GIF", save_all=True, append_images=rest,
                   duration=self.duration, loop=0, optimize=True, disposal=1)
        os.replace(self.tmp, self.path)
        return [self.path]

    def abort(self) -> None:
        self.frames = []
        if self.tmp is not None:
            self.tmp.unlink(missing_ok=True)


class _PngWriter:
    """Numbered PNGs in a folder (frame_00000.png, ...), or one .png file for one frame."""

    def __init__(self, path: Path, single: bool):
        self.path, self.single, self.files = path, single, []
        if not single:
            path.mkdir(exist_ok=True)
            for old in path.glob("frame_*.png"):  # a shorter re-render leaves no stale frames
                old.unlink()

    def write(self, img: np.ndarray) -> None:
        Image = _require("PIL.Image")
        target = self.path if self.single else self.path / PNG_PATTERN.format(len(self.files))
        tmp = temporary_beside(target)
        try:
            Image.fromarray(img).save(tmp, format="PNG", compress_level=3)
            os.replace(tmp, target)  # a frame on disk is always complete
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self.files.append(target)

    def close(self) -> list[Path]:
        return self.files

    def abort(self) -> None:
        pass


# --------------------------------------------------------------------------- the API
def _open(path: Path) -> Trajectory:
    """Open for reading; a file that a live run holds locked is opened without HDF5's lock."""
    from .trajectory import Trajectory

    try:
        return Trajectory(path)
    except InputError as exc:
        if "unable to lock" not in str(exc).lower():
            raise
        return Trajectory(path, locking=False)


def _frame_surface(traj: Trajectory, k: int, positions, params, coloring: Coloring):
    """Frame k's surface, with the colour field interpolated onto it under its own name."""
    from .surface import domain_of, reconstruct

    source = _FIELD_SOURCE.get(coloring.name)
    data = {source: traj.field(source, k)} if source else None
    mesh = reconstruct(positions, params, domain=domain_of(traj.scene), point_data=data)
    if coloring.name == "speed" and "velocity" in mesh.point_data:
        v = np.asarray(mesh.point_data["velocity"], dtype=np.float32)
        mesh.point_data["speed"] = np.sqrt(np.einsum("ij,ij->i", v, v))
    return mesh


def default_fps(traj: Trajectory, frames: range) -> float:
    """Real-time playback: the trajectory's frames per simulated second over the step taken."""
    times = traj.times
    if len(times) >= 2 and times[-1] > times[0]:
        rate = (len(times) - 1) / float(times[-1] - times[0])
    else:
        rate = float(traj.scene.get("output", {}).get("fps", 30.0))
    return float(min(60.0, max(1.0, round(rate / abs(frames.step), 3))))


def render(trajectory, output=None, frames=None, color_by=None, size=None, fps=None,
           camera=None, progress=False, surface=False, particles=False,
           surface_params: dict | None = None) -> RenderResult:
    """Render the complete frames of ``trajectory`` (a path) to MP4, GIF or PNG frames.

    Parameters
    ----------
    trajectory : path of a pbf trajectory (.h5), complete, still being written, or cut short.
    output : ``.mp4`` (default: beside the trajectory), ``.gif``, ``.png`` (one frame) or a
        folder (numbered PNGs ``frame_00000.png`` ...). An existing file of that name is replaced.
    frames : ``"a:b:c"`` (Python slice of frame indices), an int, a slice or a range; all if None.
    color_by : ``"speed"`` (m/s), ``"density"`` (kg/m^3) or ``"none"``; the scene's
        ``render.color_by`` if None.
    size : ``(width, height)`` or ``"WxH"``; the scene's ``render.size`` if None, and for a GIF
        that size scaled down to at most GIF_MAX_WIDTH pixels wide (a GIF is for sharing; an
        MP4 is the full-size movie). An MP4's sides are rounded up to even numbers (H.264 4:2:0).
    fps : playback frames per second; if None, real time (the trajectory's rate / the step).
    camera : ``"iso"``, ``"front"``, ``"side"`` or ``"top"``; the scene's ``render.camera`` if None.
    progress : show a tqdm progress bar on stderr.
    surface : draw the fluid's surface reconstructed per frame (:mod:`pbfcli.surface`) instead
        of the particles; coloured by the interpolated ``color_by`` field.
    particles : with ``surface``, draw the particles too, beneath a translucent surface.
    surface_params : :class:`pbfcli.surface.SurfaceParams` fields overriding the scene's
        defaults (``iso_value``, ``cube_size``, ``smoothing_length``, ``smoothing_iterations``).
    """
    start = time.perf_counter()
    path = Path(trajectory)
    with _open(path) as traj:
        if traj.n_frames == 0:
            raise InputError(f"{str(path)!r} holds no complete frames (status: {traj.status})")
        scene = traj.scene
        defaults = scene.get("render", {})
        chosen = parse_frames(frames, traj.n_frames)
        color_by = color_by if color_by is not None else defaults.get("color_by", "speed")
        camera = camera if camera is not None else defaults.get("camera", "iso")
        if camera not in CAMERAS:
            raise InputError(f"--camera {camera!r}: allowed: {', '.join(CAMERAS)}")
        w, h = parse_size(size if size is not None else defaults.get("size", [1280, 720]))
        out = Path(output) if output is not None else default_output(path)
        kind = output_format(out, folder=output is not None
                             and str(output).endswith(("/", os.sep)))
        if kind == "gif" and size is None and w > GIF_MAX_WIDTH:
            w, h = GIF_MAX_WIDTH, max(MIN_IMAGE_SIDE, int(round(h * GIF_MAX_WIDTH / w)))
        if fps is None:
            fps = default_fps(traj, chosen)
        try:
            fps = float(fps)
        except (TypeError, ValueError):
            raise InputError(f"--fps {fps!r}: expected a number of frames per second") from None
        if not (0 < fps <= 240) or not math.isfinite(fps):
            raise InputError(f"--fps {fps:g}: allowed 0 < fps <= 240")
        given = sorted(k for k, v in (surface_params or {}).items() if v is not None)
        if given and not surface:
            raise InputError(f"surface parameters ({', '.join(given)}) need --surface")
        if particles and not surface:
            raise InputError("--particles draws the particles beneath the surface: it needs "
                             "--surface (without it the particles are drawn anyway)")
        params = None
        if surface:
            from .surface import SurfaceParams
            try:
                params = SurfaceParams.from_scene(scene, **(surface_params or {}))
            except TypeError as exc:
                raise InputError(str(exc)) from None
            _require("pysplashsurf")
        if kind == "png" and len(chosen) != 1:
            raise InputError(f"output {str(out)!r} is one PNG but --frames selects {len(chosen)} "
                             "frames; pick one frame (--frames K) or give a folder")
        if kind == "mp4":
            w, h = w + w % 2, h + h % 2
        _check_writable(out, kind, path)
        coloring = choose_coloring(traj, color_by, chosen)
        _require("imageio_ffmpeg" if kind == "mp4" else "PIL.Image")
        check_opengl()

        source = str(traj.attrs.get("scene_source", "") or "")
        name = Path(source).stem if source and not source.startswith("<") else path.stem
        caption = f"{name} \u00b7 {traj.n_particles:,} particles" if not traj.varying else \
            f"{name} \u00b7 up to {int(traj.counts.max()) if traj.n_frames else 0:,} particles"
        renderer = FrameRenderer(scene, traj.n_particles, (w, h), camera, coloring, caption,
                                 surface=surface, particles_beneath=particles,
                                 scene_source=source)
        writer = (_Mp4Writer(out, (w, h), fps) if kind == "mp4" else
                  _GifWriter(out, (w, h), fps) if kind == "gif" else
                  _PngWriter(out, single=(kind == "png")))
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(chosen), unit="frame", dynamic_ncols=True,
                       desc=f"render {out.name or out}")
        times = traj.times
        loop_start = time.perf_counter()
        try:
            for k in chosen:
                positions = traj.positions(k)
                mesh = (None if params is None else
                        _frame_surface(traj, k, positions, params, coloring))
                values = coloring.values(traj, k) if renderer.show_particles else None
                img = renderer.draw(positions, values, float(times[k]), surface=mesh)
                writer.write(img)
                if bar is not None:
                    bar.update(1)
            files = writer.close()
            frames_time = time.perf_counter() - loop_start
        except BaseException:
            writer.abort()
            raise
        finally:
            if bar is not None:
                bar.close()
            renderer.close()
    return RenderResult(output=out, format="png" if kind == "frames" else kind,
                        frames=tuple(chosen), size=(w, h), fps=fps, color_by=coloring.name,
                        color_range=coloring.range, wall_time=time.perf_counter() - start,
                        frames_time=frames_time, files=tuple(files) if kind == "frames" else ())


def format_result(result: RenderResult) -> str:
    """One line for the CLI."""
    what = {"mp4": "MP4", "gif": "GIF", "png": "PNG"}[result.format]
    n = len(result.frames)
    rate = f", {result.fps:g} fps" if result.format in ("mp4", "gif") else ""
    return (f"wrote {what} of {n} frame{'s' if n != 1 else ''} ({result.size[0]}x{result.size[1]}"
            f"{rate}) to {result.output} in {result.wall_time:.1f} s "
            f"({result.frames_per_second:.1f} frames/s; frames alone "
            f"{result.steady_frames_per_second:.1f} frames/s)")
