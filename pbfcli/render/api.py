""":func:`render`: the complete frames of a trajectory to an MP4, a GIF or PNG frames, the API
under ``pbf render``.

Every argument is checked, and the output's folder tried, before any rendering; the colour range
is fixed for the whole movie from a sample of frames. Then one frame at a time: its positions and
colour field are read from the trajectory (:mod:`.frames`), drawn (:mod:`.picture`) and handed
to the writer (:mod:`.writers`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError
from .camera import CAMERAS
from .coloring import Coloring, choose_coloring
from .frames import caption, default_fps, frame_surface, open_trajectory, scene_source
from .offscreen import check_opengl, require
from .options import MIN_IMAGE_SIDE, check_fps, parse_frames, parse_size
from .picture import FrameRenderer
from .writers import GIF_MAX_WIDTH, check_writable, default_output, open_writer, output_format

if TYPE_CHECKING:  # h5py loads when a trajectory is opened, not with the scene's size checks
    from ..surface import SurfaceParams
    from ..trajectory import Trajectory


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


@dataclass(frozen=True)
class _Settings:
    """A render's arguments, checked and completed from the scene's defaults."""

    frames: range
    color_by: str
    camera: str
    size: tuple[int, int]
    output: Path
    kind: str                       # "mp4", "gif", "png" (one file) or "frames" (a folder)
    fps: float
    surface: SurfaceParams | None   # None: particles only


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

    Which OpenGL window VTK draws in is the caller's choice (the environment variable
    ``VTK_DEFAULT_OPENGL_WINDOW``, read by VTK; ``pbf render`` sets ``vtkEGLRenderWindow``).
    """
    start = time.perf_counter()
    path = Path(trajectory)
    with open_trajectory(path) as traj:
        if traj.n_frames == 0:
            raise InputError(f"{str(path)!r} holds no complete frames (status: {traj.status})")
        job = _settings(traj, path, output, frames, color_by, size, fps, camera, surface,
                        particles, surface_params)
        check_writable(job.output, job.kind, path)
        coloring = choose_coloring(traj, job.color_by, job.frames)
        require("imageio_ffmpeg" if job.kind == "mp4" else "PIL.Image")
        check_opengl()

        renderer = FrameRenderer(traj.scene, traj.n_particles, job.size, job.camera, coloring,
                                 caption(traj, path), surface=surface,
                                 particles_beneath=particles, scene_source=scene_source(traj))
        writer = open_writer(job.kind, job.output, job.size, job.fps)
        files, frames_time = _draw_frames(traj, job, coloring, renderer, writer, progress)
    return RenderResult(output=job.output, format="png" if job.kind == "frames" else job.kind,
                        frames=tuple(job.frames), size=job.size, fps=job.fps,
                        color_by=coloring.name, color_range=coloring.range,
                        wall_time=time.perf_counter() - start, frames_time=frames_time,
                        files=tuple(files) if job.kind == "frames" else ())


def _settings(traj: Trajectory, path: Path, output, frames, color_by, size, fps, camera,
              surface: bool, particles: bool, surface_params: dict | None) -> _Settings:
    """:func:`render`'s arguments checked, in the order the user reads the errors, and the
    scene's ``render`` table filling in what is not given."""
    defaults = traj.scene.get("render", {})
    chosen = parse_frames(frames, traj.n_frames)
    color_by = color_by if color_by is not None else defaults.get("color_by", "speed")
    camera = camera if camera is not None else defaults.get("camera", "iso")
    if camera not in CAMERAS:
        raise InputError(f"--camera {camera!r}: allowed: {', '.join(CAMERAS)}")
    w, h = parse_size(size if size is not None else defaults.get("size", [1280, 720]))
    out = Path(output) if output is not None else default_output(path)
    kind = output_format(out, folder=output is not None and str(output).endswith(("/", os.sep)))
    if kind == "gif" and size is None and w > GIF_MAX_WIDTH:
        w, h = GIF_MAX_WIDTH, max(MIN_IMAGE_SIDE, int(round(h * GIF_MAX_WIDTH / w)))
    fps = check_fps(fps if fps is not None else default_fps(traj, chosen))
    params = _surface_settings(traj.scene, surface, particles, surface_params)
    if kind == "png" and len(chosen) != 1:
        raise InputError(f"output {str(out)!r} is one PNG but --frames selects {len(chosen)} "
                         "frames; pick one frame (--frames K) or give a folder")
    if kind == "mp4":
        w, h = w + w % 2, h + h % 2
    return _Settings(chosen, color_by, camera, (w, h), out, kind, fps, params)


def _surface_settings(scene: dict, surface: bool, particles: bool,
                      surface_params: dict | None) -> SurfaceParams | None:
    """The surface's parameters for ``surface``; None without it (where none may be given)."""
    given = sorted(k for k, v in (surface_params or {}).items() if v is not None)
    if given and not surface:
        raise InputError(f"surface parameters ({', '.join(given)}) need --surface")
    if particles and not surface:
        raise InputError("--particles draws the particles beneath the surface: it needs "
                         "--surface (without it the particles are drawn anyway)")
    if not surface:
        return None
    from ..surface import SurfaceParams

    try:
        params = SurfaceParams.from_scene(scene, **(surface_params or {}))
    except TypeError as exc:
        raise InputError(str(exc)) from None
    require("pysplashsurf")
    return params


def _draw_frames(traj: Trajectory, job: _Settings, coloring: Coloring, renderer: FrameRenderer,
                 writer, progress: bool) -> tuple[list[Path], float]:
    """Draw and write each frame of ``job``; the files written and the loop's seconds. On any
    error the writer is aborted; the renderer is closed either way."""
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(job.frames), unit="frame", dynamic_ncols=True,
                   desc=f"render {job.output.name or job.output}")
    times = traj.times
    loop_start = time.perf_counter()
    try:
        for k in job.frames:
            positions = traj.positions(k)
            mesh = (None if job.surface is None else
                    frame_surface(traj, k, positions, job.surface, coloring))
            values = coloring.values(traj, k) if renderer.show_particles else None
            img = renderer.draw(positions, values, float(times[k]), surface=mesh)
            writer.write(img)
            if bar is not None:
                bar.update(1)
        files = writer.close()
        return files, time.perf_counter() - loop_start
    except BaseException:
        writer.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
        renderer.close()


def format_result(result: RenderResult) -> str:
    """One line for the CLI."""
    what = {"mp4": "MP4", "gif": "GIF", "png": "PNG"}[result.format]
    n = len(result.frames)
    rate = f", {result.fps:g} fps" if result.format in ("mp4", "gif") else ""
    return (f"wrote {what} of {n} frame{'s' if n != 1 else ''} ({result.size[0]}x{result.size[1]}"
            f"{rate}) to {result.output} in {result.wall_time:.1f} s "
            f"({result.frames_per_second:.1f} frames/s; frames alone "
            f"{result.steady_frames_per_second:.1f} frames/s)")
