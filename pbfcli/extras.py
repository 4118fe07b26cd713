"""Optional dependencies: each belongs to one extra of the package, named in the error."""

from __future__ import annotations

import importlib

from .errors import InputError

#: top-level module -> the extra of pbfcli that installs it
EXTRA_OF = {
    "pyvista": "render", "vtk": "render", "vtkmodules": "render", "imageio": "render",
    "imageio_ffmpeg": "render", "PIL": "render", "pysplashsurf": "render",
    "dask": "dist", "distributed": "dist", "matplotlib": "dist",
    "cupy": "gpu", "cupy_backends": "gpu",
    "trimesh": "mesh", "rtree": "mesh",
}


class MissingDependency(InputError):
    """An optional dependency is not installed (exit 2, with the line that installs it)."""

    def __init__(self, module: str, purpose: str = ""):
        extra = EXTRA_OF.get(module.split(".")[0], "")
        self.module, self.extra = module, extra
        what = f"{purpose} needs" if purpose else "this needs"
        fix = (f"pip install 'pbfcli[{extra}]' (in a checkout: pip install '.[{extra}]')"
               if extra else f"pip install {module.split('.')[0]}")
        super().__init__(f"{what} {module.split('.')[0]}, which is not installed: {fix}")


def require(module: str, purpose: str = ""):
    """Import ``module`` or raise :class:`MissingDependency` naming the extra that supplies it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        missing = getattr(exc, "name", None) or module
        raise MissingDependency(missing if missing.split(".")[0] in EXTRA_OF else module,
                                purpose) from None
