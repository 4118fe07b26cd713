"""Per-frame files for other tools (Blender, Houdini, ParaView): the API under ``pbf export``.

One file per trajectory frame, named with the frame's index: ``particles_00042.ply`` (the
particles, with their point fields) or ``surface_00042.ply`` (the fluid's surface,
reconstructed by :mod:`pbfcli.surface`, with normals and the point fields interpolated onto
it), in world coordinates, metres.

Formats: PLY (binary; the point fields as extra vertex properties ``vx vy vz density``, the
surface's normals as ``nx ny nz``, which Blender and Houdini read), OBJ (surfaces: vertices,
normals, triangles), VTP and VTU (VTK's XML PolyData and UnstructuredGrid, every field). PLY is
written here from its specification (VTK's PLY writer keeps no point fields but colours);
OBJ, VTP and VTU by VTK through PyVista. Each file is written under a hidden temporary name
that is created new (:func:`pbfcli.files.temporary_beside`) and renamed when complete, so a
link planted at a name in the folder is replaced, never written through; a folder that is a
symbolic link is refused.

splashsurf works in parallel, so two reconstructions of one frame list the same vertices and
triangles in different orders: the surface is the same, the files are not byte for byte.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .extras import require
from .files import refuse_link, temporary_beside
from .trajectory import Trajectory

#: the formats each kind of file can be written in
FORMATS = {"particles": ("ply", "vtp", "vtu"), "surface": ("ply", "obj", "vtp", "vtu")}
NAME_PATTERN = "{what}_{frame:05d}.{ext}"
_PLY_COMPONENTS = {"velocity": ("vx", "vy", "vz"), "Normals": ("nx", "ny", "nz")}


@dataclass(frozen=True)
class ExportResult:
    """What a finished export wrote."""

    folder: Path
    format: str
    kinds: tuple[str, ...]       # "particles", "surface" or both
    frames: tuple[int, ...]      # trajectory frame indices, in order
    files: tuple[Path, ...]
    wall_time: float


def default_folder(trajectory: Path) -> Path:
    """A folder beside the trajectory: ``runs/dam.h5`` -> ``runs/dam_export``."""
    return trajectory.with_name(trajectory.stem + "_export")


def write_ply(path, points, faces=None, point_data=None) -> None:
    """A binary little-endian PLY file: vertices ``points`` [N, 3] (float32), each
    ``point_data`` field [N] or [N, 3] as float32 vertex properties (``velocity`` as vx vy vz,
    ``Normals`` as nx ny nz, another vector field as NAME_x NAME_y NAME_z), and triangles
    ``faces`` [M, 3] if given."""
    points = np.asarray(points, dtype="<f4").reshape(-1, 3)
    columns = [("x", points[:, 0]), ("y", points[:, 1]), ("z", points[:, 2])]
    for name, values in (point_data or {}).items():
        values = np.asarray(values, dtype="<f4")
        if values.ndim == 1:
            columns.append((name, values))
        else:
            names = _PLY_COMPONENTS.get(name, tuple(f"{name}_{c}" for c in "xyz"))
            columns += [(n, values[:, i]) for i, n in enumerate(names)]
    vertex = np.empty(len(points), dtype=[(n, "<f4") for n, _ in columns])
    for n, values in columns:
        vertex[n] = values
    header = ["ply", "format binary_little_endian 1.0", "comment written by pbf export",
              f"element vertex {len(points)}"] + [f"property float {n}" for n, _ in columns]
    face = None
    if faces is not None:
        faces = np.asarray(faces, dtype="<i4").reshape(-1, 3)
        face = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        face["n"], face["v"] = 3, faces
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertex.tobytes())
        if face is not None:
            f.write(face.tobytes())


def write_mesh(mesh, path, fmt: str | None = None, is_surface: bool | None = None) -> None:
    """Write a PyVista mesh (particles, or a surface of triangles) as ``fmt`` (default: the
    suffix of ``path``): under a hidden temporary name, renamed when complete."""
    pv = require("pyvista", "pbf export")
    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".")).lower()
    if is_surface is None:
        is_surface = isinstance(mesh, pv.PolyData) and len(mesh.faces) > 0
    tmp = temporary_beside(path, f".{fmt}")
    try:
        if fmt == "ply":
            data = {name: np.asarray(mesh.point_data[name]) for name in mesh.point_data.keys()}
            write_ply(tmp, mesh.points, mesh.regular_faces if is_surface and mesh.n_cells
                      else (np.zeros((0, 3), int) if is_surface else None), data)
        elif fmt == "vtu":
            _unstructured(pv, mesh).save(str(tmp), binary=True)
        elif fmt == "vtp":
            mesh.save(str(tmp), binary=True)
        else:  # obj: ASCII by definition
            mesh.save(str(tmp))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _unstructured(pv, mesh):
    """``mesh`` as an unstructured grid; an empty one (a frame a sink emptied) built directly,
    with its point fields, as VTK 9.7 crashes casting it."""
    if mesh.n_points:
        return mesh.cast_to_unstructured_grid()
    grid = pv.UnstructuredGrid()
    grid.points = np.zeros((0, 3), dtype=np.float32)
    for i in range(mesh.GetPointData().GetNumberOfArrays()):
        grid.GetPointData().AddArray(mesh.GetPointData().GetArray(i))
    return grid


def _check_folder(folder: Path) -> None:
    refuse_link(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"output {str(folder)!r} exists and is not a folder")
    parent = folder if folder.exists() else folder.parent
    if not parent.is_dir():
        raise InputError(f"output {str(folder)!r}: folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"output {str(folder)!r}: folder {str(parent)!r} is not writable")


def export(trajectory, folder=None, frames=None, format: str = "ply", surface: bool = False,
           particles: bool = False, surface_params: dict | None = None,
           clamp: bool = False, progress: bool = False) -> ExportResult:
    """Write frames of ``trajectory`` (a path) as one file per frame into ``folder``.

    Parameters
    ----------
    folder : made if missing (its parent must exist); ``TRAJECTORY_export`` beside the input if
        None. Files of the same names are replaced; other files are left alone.
    frames : ``"a:b:c"`` (Python slice of frame indices), an int, a slice or a range; all if None.
    format : ``ply``, ``vtp`` or ``vtu`` for particles; ``ply``, ``obj``, ``vtp`` or ``vtu``
        for surfaces.
    surface : write the reconstructed surface of each frame instead of its particles.
    particles : with ``surface``, the particles too (two files a frame).
    surface_params : :class:`pbfcli.surface.SurfaceParams` fields overriding the scene's.
    clamp : the surface's vertices clamped into the domain (flat on the floor and walls).
    progress : a tqdm progress bar on stderr.
    """
    from .render import parse_frames

    start = time.perf_counter()
    path = Path(trajectory)
    fmt = str(format).lower().lstrip(".")
    kinds = (("surface", "particles") if particles else ("surface",)) if surface \
        else ("particles",)
    given = sorted(k for k, v in (surface_params or {}).items() if v is not None)
    if given and not surface:
        raise InputError(f"surface parameters ({', '.join(given)}) need --surface")
    if particles and not surface:
        raise InputError("--particles exports the particles beside the surface: it needs "
                         "--surface (without it the particles are exported anyway)")
    for kind in kinds:
        if fmt not in FORMATS[kind]:
            raise InputError(f"--format {format!r}: {kind} are written as "
                             f"{', '.join(FORMATS[kind])}")
    require("pyvista", "pbf export")
    with Trajectory(path) as traj:
        if traj.n_frames == 0:
            raise InputError(f"{str(path)!r} holds no complete frames (status: {traj.status})")
        chosen = parse_frames(frames, traj.n_frames)
        params = None
        if surface:
            from .surface import SurfaceParams
            require("pysplashsurf", "pbf export --surface")
            try:
                params = SurfaceParams.from_scene(traj.scene, **(surface_params or {}))
            except TypeError as exc:
                raise InputError(str(exc)) from None
        out = Path(folder) if folder is not None else default_folder(path)
        _check_folder(out)
        out.mkdir(exist_ok=True)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(chosen), unit="frame", dynamic_ncols=True,
                       desc=f"export {out.name or out}")
        files = []
        try:
            for k in chosen:
                for kind in kinds:
                    if kind == "surface":
                        mesh = traj.surface(k, fields=traj.fields, params=params, clamp=clamp)
                    else:
                        mesh = traj.frame(k)
                    target = out / NAME_PATTERN.format(what=kind, frame=k, ext=fmt)
                    write_mesh(mesh, target, fmt, kind == "surface")
                    files.append(target)
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    return ExportResult(out, fmt, kinds, tuple(chosen), tuple(files),
                        time.perf_counter() - start)


def format_result(result: ExportResult) -> str:
    """One line for the CLI."""
    n = len(result.frames)
    what = " and ".join(result.kinds)
    return (f"wrote {len(result.files)} {result.format.upper()} file"
            f"{'s' if len(result.files) != 1 else ''} ({what}, {n} frame{'s' if n != 1 else ''}) "
            f"to {result.folder} in {result.wall_time:.1f} s")
