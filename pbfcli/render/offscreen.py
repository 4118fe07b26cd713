"""The render extra's libraries, imported when first needed, and the offscreen OpenGL probe.

Offscreen needs OpenGL: VTK's PyPI wheel draws through EGL (Mesa's llvmpipe on a machine without
a GPU) or an X server. Which window VTK creates is its caller's choice
(``VTK_DEFAULT_OPENGL_WINDOW``; ``pbf render`` chooses EGL), never made here. Whether it works
is tested once per process in a child process of the same environment, because VTK crashes the
process that tries and fails; no OpenGL is one line, an :class:`InputError`, and so is a missing
PyVista, VTK, imageio-ffmpeg or Pillow.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

from ..errors import InputError

INSTALL_RENDER = "pip install 'pbfcli[render]'"
_DISTRIBUTIONS = {"vtkmodules": "vtk", "PIL": "pillow", "imageio_ffmpeg": "imageio-ffmpeg"}


def require(module: str):
    """Import ``module`` of the render extra; where it cannot be, one line naming the install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        missing = (getattr(exc, "name", None) or module).split(".")[0]
        why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InputError(f"rendering needs {_DISTRIBUTIONS.get(missing, missing)} and cannot "
                         f"import it ({why}); install the render extra: {INSTALL_RENDER}") \
            from None


def pyvista():
    """PyVista, or the one line that says how to install it."""
    return require("pyvista")


_OPENGL: dict[str, str] = {}
# Plain VTK, not PyVista: importing PyVista costs the child 1-2 s more here, for an 8 x 8 test.
_PROBE = r"""
import sys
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
    pyvista()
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
