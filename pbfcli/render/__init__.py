"""Offscreen rendering of trajectories to MP4, GIF or PNG frames: the API under ``pbf render``.

The picture is a PyVista plotter, off screen: particles as points rendered as lit spheres (VTK's
sphere impostors), coloured by speed (m/s), density (kg/m^3) or a single water blue through a
lookup table with a labelled scalar bar; the domain as a floor with a grid and its twelve edges;
obstacles as solid shapes (a plane as its cut through the domain); the simulated time in the top
left corner; a camera that frames the domain (``iso``, ``front``, ``side``, ``top``). The colour
range is fixed for the whole movie, from a sample of frames.

- :mod:`.api`: :func:`render`, from a trajectory to the files written, and its result
- :mod:`.options`: the arguments checked before any work (frames, image size, frame rate)
- :mod:`.frames`: reading the trajectory for drawing (a live run's too), each frame's surface
- building the picture: :mod:`.picture` (:class:`FrameRenderer`), :mod:`.camera`,
  :mod:`.coloring`, :mod:`.tank` (edges, floor, ruler), :mod:`.obstacles`, :mod:`.style`
  (colours, lights, type sizes), :mod:`.steps` (round numbers for the scales)
- :mod:`.writers`: encoding it, MP4 through imageio-ffmpeg, GIF and PNG through Pillow
- :mod:`.offscreen`: the render extra's libraries and the probe for offscreen OpenGL

None of PyVista, VTK, imageio-ffmpeg or Pillow is imported with this package:
``MAX_IMAGE_SIDE`` and the argument checks are usable without them.
"""

from .api import RenderResult, format_result, render
from .camera import CAMERAS, View, frame_domain, scene_up
from .coloring import COLOR_FIELDS, Coloring, choose_coloring
from .frames import default_fps
from .offscreen import INSTALL_RENDER, check_opengl
from .options import MAX_IMAGE_SIDE, MIN_IMAGE_SIDE, parse_frames, parse_size
from .picture import SPHERE_SCALE, FrameRenderer
from .writers import GIF_MAX_WIDTH, PNG_PATTERN, default_output, output_format

__all__ = [
    "CAMERAS", "COLOR_FIELDS", "GIF_MAX_WIDTH", "INSTALL_RENDER", "MAX_IMAGE_SIDE",
    "MIN_IMAGE_SIDE", "PNG_PATTERN", "SPHERE_SCALE", "Coloring", "FrameRenderer", "RenderResult",
    "View", "check_opengl", "choose_coloring", "default_fps", "default_output", "format_result",
    "frame_domain", "output_format", "parse_frames", "parse_size", "render", "scene_up",
]
