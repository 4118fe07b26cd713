"""Mesh obstacles: a triangle mesh (OBJ, STL, PLY) read by trimesh, sampled once into a signed
distance field on a grid, and that field's trilinear distance and gradient.

Library: trimesh reads the three formats, tells whether a mesh is watertight (every edge shared
by exactly two faces, consistently wound) and computes exact signed distances
(``trimesh.proximity.signed_distance``: closest point on the triangles, found through an
rtree index, with the inside/outside sign from ray tests). Both are pure Python plus one small
wheel (trimesh about 5 MB installed, rtree about 2 MB with its libspatialindex), against
libigl's ~60 MB of compiled bindings; pysdf is faster but unmaintained since 2023. The exact
distance costs seconds per mesh, so the field is sampled once and cached.

Grid: spacing h / SDF_CELLS_PER_H, covering the mesh's box padded by h plus two cells, so that
every point within the kernel support of the surface lies inside the grid. The field is cached
(``.npz``) in a ``.pbf-sdf`` folder beside the mesh, or in the user's cache folder when that is
not writable, under a hash of the mesh file's bytes, its transform and the grid spacing: a sweep
over other keys loads it in milliseconds. A cache folder is used only if it is a folder of this
user's, not a symbolic link (another user's folder at the shared temporary folder's name, or a
link planted at ``.pbf-sdf``, is passed over): the field is neither read from nor written to a
place someone else chose.

Trilinear interpolation (the same arithmetic in NumPy here, in the Numba backend and in
``kernels/common.cuh``): u = (x - origin) / dx clamped to the grid; d is the trilinear blend of
the 8 corner values and the normal is the normalised gradient of that blend. A point outside the
grid adds its distance to the grid box (never within h of the surface, by the padding).
"""

from __future__ import annotations

import hashlib
import math
import os
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SceneError

#: grid cells per smoothing radius h of the sampled signed distance field
SDF_CELLS_PER_H = 4
#: most grid points of one mesh's field (offsets into the obstacle buffer stay exact in float32)
SDF_MAX_POINTS = 1 << 23
#: bumped when the sampling changes: old cache files are then ignored
SDF_CACHE_VERSION = 1
MESH_SUFFIXES = (".obj", ".stl", ".ply")


@dataclass(frozen=True)
class MeshSDF:
    """A signed distance field on a regular grid (negative inside), in solver coordinates."""

    origin: tuple[float, float, float]  # the grid's first point
    spacing: float  # dx
    values: np.ndarray = field(compare=False, repr=False)  # [nx, ny, nz] float64

    @property
    def dims(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.values.shape)

    def distance(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear distance [K] and unit normal [3, K] at points p [3, K] (p's dtype)."""
        real = p.dtype.type
        dims = np.asarray(self.dims)
        values = self.values.astype(p.dtype)
        origin = np.asarray(self.origin, dtype=p.dtype)[:, None]
        inv = real(1) / real(self.spacing)
        upper = (dims - 1).astype(p.dtype)[:, None]
        u = (p - origin) * inv
        uc = np.clip(u, real(0), upper)
        cell = np.minimum(np.floor(uc).astype(np.int64), np.maximum(dims - 2, 0)[:, None])
        f = uc - cell.astype(p.dtype)
        g = real(1) - f
        i, j, k = cell
        c = [[[values[i + a, j + b, k + e] for e in (0, 1)] for b in (0, 1)] for a in (0, 1)]
        # blend along z, then y, then x (the order of common.cuh's sdf_sample)
        z = [[c[a][b][0] * g[2] + c[a][b][1] * f[2] for b in (0, 1)] for a in (0, 1)]
        y = [z[a][0] * g[1] + z[a][1] * f[1] for a in (0, 1)]
        dist = y[0] * g[0] + y[1] * f[0]
        dz = [[c[a][b][1] - c[a][b][0] for b in (0, 1)] for a in (0, 1)]
        gx = y[1] - y[0]
        gy = (z[0][1] - z[0][0]) * g[0] + (z[1][1] - z[1][0]) * f[0]
        gz = (dz[0][0] * g[1] + dz[0][1] * f[1]) * g[0] + (dz[1][0] * g[1] + dz[1][1] * f[1]) * f[0]
        grad = np.stack([gx, gy, gz])
        outside = (u - uc) * real(self.spacing)
        out_len = np.sqrt(np.einsum("ij,ij->j", outside, outside))
        length = np.sqrt(np.einsum("ij,ij->j", grad, grad))
        up = np.zeros_like(p)
        up[1] = 1  # no gradient (a flat spot of the field): leave upwards
        normal = np.where(length > 0, grad / np.where(length > 0, length, 1), up)
        normal = np.where(out_len > 0, outside / np.where(out_len > 0, out_len, 1), normal)
        return dist + out_len, normal


def resolve_mesh_path(path: str, source: str) -> Path:
    """A mesh path of a scene: relative to the scene file's folder (or the current one)."""
    base = Path(source).parent if source and not source.startswith("<") else Path.cwd()
    p = Path(path)
    return p if p.is_absolute() else base / p


def load_mesh(path: Path, key: str, source: str, scale: float = 1.0, rotate=(0.0, 0.0, 0.0),
              translate=(0.0, 0.0, 0.0)):
    """The watertight trimesh of a scene's mesh obstacle, transformed (scale, then rotate, then
    translate, in world coordinates); a missing, unreadable, empty or open mesh is one line."""
    from .extras import require
    from .motion import euler_degrees

    trimesh = require("trimesh", "a mesh obstacle")
    require("rtree", "a mesh obstacle's signed distance")
    shown = str(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise SceneError(key, shown, "a mesh file ending in " + ", ".join(MESH_SUFFIXES), source)
    if not path.is_file():
        raise SceneError(key, shown, "no such mesh file (a path relative to the scene file)",
                         source)
    try:
        mesh = trimesh.load_mesh(str(path), process=True)
    except Exception as exc:  # trimesh raises many kinds on a malformed file
        raise SceneError(key, shown, f"cannot be read as a mesh: {type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else 'malformed'}",
                         source) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneError(key, shown, "the mesh has no triangles", source)
    if not mesh.is_watertight:
        raise SceneError(key, shown, f"the mesh is not watertight ({len(mesh.faces)} faces; "
                         "every edge must join exactly two faces) so it has no inside", source)
    if not mesh.is_winding_consistent:
        raise SceneError(key, shown, "the mesh's faces are not consistently wound", source)
    if mesh.volume < 0:
        mesh.invert()  # inside-out winding: the volume decides which side is inside
    matrix = np.eye(4)
    matrix[:3, :3] = euler_degrees(rotate) * float(scale)
    matrix[:3, 3] = translate
    mesh.apply_transform(matrix)
    return mesh


def _cache_folders(mesh_path: Path) -> list[Path]:
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return [mesh_path.parent / ".pbf-sdf", Path(home) / "pbfcli" / "sdf",
            Path(tempfile.gettempdir()) / f"pbfcli-sdf-{os.getuid()}"]


def _own_folder(folder: Path) -> bool:
    """Whether ``folder`` is a folder (not a symbolic link) that this user owns."""
    try:
        info = os.lstat(folder)
    except OSError:
        return False
    return stat.S_ISDIR(info.st_mode) and info.st_uid == os.getuid()


def mesh_sdf(path: Path, key: str, source: str, h: float, origin, scale: float = 1.0,
             rotate=(0.0, 0.0, 0.0), translate=(0.0, 0.0, 0.0),
             spacing: float | None = None) -> MeshSDF:
    """The cached signed distance field of a scene's mesh obstacle, in solver coordinates
    (``origin``, the domain's lower corner, subtracted), grid spacing h / SDF_CELLS_PER_H."""
    dx = h / SDF_CELLS_PER_H
    data = path.read_bytes() if path.is_file() else b""
    digest = hashlib.sha256()
    digest.update(data)
    digest.update(np.asarray([SDF_CACHE_VERSION, scale, *rotate, *translate, *origin, dx],
                             dtype=np.float64).tobytes())
    name = f"{path.stem}-{digest.hexdigest()[:24]}.npz"
    for folder in _cache_folders(path):
        cached = folder / name
        if _own_folder(folder) and not cached.is_symlink() and cached.is_file():
            try:
                with np.load(cached) as z:
                    return MeshSDF(tuple(float(x) for x in z["origin"]), float(z["spacing"]),
                                   np.asarray(z["values"], dtype=np.float64))
            except (OSError, ValueError, KeyError):
                pass  # a damaged cache file is rebuilt
    mesh = load_mesh(path, key, source, scale, rotate, translate)
    sdf = sample_sdf(mesh, dx, h, np.asarray(origin, dtype=np.float64), key, source, str(path))
    for folder in _cache_folders(path):
        try:
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
            if not _own_folder(folder):
                continue
            with tempfile.NamedTemporaryFile(dir=folder, suffix=".npz", delete=False) as tmp:
                np.savez(tmp, origin=np.asarray(sdf.origin), spacing=sdf.spacing,
                         values=sdf.values)
            os.replace(tmp.name, folder / name)  # whole or not at all, for concurrent runs
            break
        except OSError:
            continue
    return sdf


def sample_sdf(mesh, dx: float, h: float, origin: np.ndarray, key: str = "obstacle",
               source: str = "", shown: str = "") -> MeshSDF:
    """The signed distance (negative inside) of a trimesh on a grid of spacing dx around it,
    in solver coordinates (``origin`` subtracted)."""
    import trimesh

    pad = h + 2.0 * dx
    lo, hi = mesh.bounds[0] - pad, mesh.bounds[1] + pad
    dims = np.maximum(2, np.ceil((hi - lo) / dx).astype(int) + 1)
    if int(np.prod(dims)) > SDF_MAX_POINTS:
        raise SceneError(key, shown, f"its signed distance grid would have {np.prod(dims):,} "
                         f"points at spacing h/{SDF_CELLS_PER_H} = {dx:.3g} m, more than "
                         f"{SDF_MAX_POINTS:,}; use a larger fluid.spacing or a smaller mesh",
                         source)
    axes = [lo[a] + dx * np.arange(dims[a]) for a in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = np.empty(len(points))
    for start in range(0, len(points), 1 << 16):  # trimesh: positive inside
        chunk = points[start:start + (1 << 16)]
        values[start:start + len(chunk)] = -trimesh.proximity.signed_distance(mesh, chunk)
    values = values.reshape(*dims)
    thickest = -float(values.min())
    if thickest < dx:
        raise SceneError(key, shown, f"the mesh is thinner than its distance grid resolves "
                         f"(its deepest inside point is {max(thickest, 0):.3g} m from the "
                         f"surface, the grid spacing h/{SDF_CELLS_PER_H} is {dx:.3g} m): "
                         "particles would pass through it; thicken it or refine "
                         "fluid.spacing", source)
    return MeshSDF(tuple(float(x) for x in lo - origin), float(dx), values)
