"""The fluid's surface as a triangle mesh, reconstructed from the particles of one frame.

splashsurf (its Python bindings, ``pysplashsurf``) does the work: an SPH-interpolated "colour
field" of the particles (the cubic spline kernel) on a sparse marching-cubes grid, then its
weighted Laplacian smoothing (Löschner et al. 2023, "Weighted Laplacian smoothing for surface
reconstruction of particle-based fluids"), which flattens the bumps of single particles on a
calm surface and keeps thin sheets and drops. It was measured against a density splatted onto a
dense grid and contoured with VTK's flying edges (see BENCHMARKS.md, "Surface reconstruction"):
faster at 1M particles, closer to the particles' volume, and closed without a dense grid.

The interpolation knows no walls: where the fluid touches a wall, the surface lies up to
about half a particle spacing beyond it, because the solver's wall layer of particles sits on
the wall and their volume extends past it. That mesh encloses the particles' volume N m / rho0
(within a few per cent on a resting tank) and is the default. For pictures, the vertices can be
clamped into the domain box (``domain=``; ``clamp=True`` below), so that the surface lies flat
on the floor and against the walls; clamping moves vertices only, so a closed mesh stays closed,
and the mesh then encloses the fluid inside the tank, a few per cent less. Units are metres
throughout; the mesh is in world coordinates, as the trajectory's points are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from .errors import InputError
from .extras import require

#: the defaults, relative to the particle radius r = spacing / 2 where the unit is "r"
DEFAULT_ISO_VALUE = 0.6          # splashsurf's own default threshold of the colour field
DEFAULT_CUBE_SIZE = 0.75         # marching-cubes cell edge in r: 2.7 cells per particle spacing
DEFAULT_SMOOTHING_ITERATIONS = 25  # weighted Laplacian passes over the mesh (0: raw mesh)


@dataclass(frozen=True)
class SurfaceParams:
    """What a reconstruction needs; lengths in metres or in multiples of the particle radius.

    - ``particle_radius`` (m): half the scene's particle spacing.
    - ``smoothing_length`` (r): the SPH kernel's smoothing length; its compact support is twice
      that, so the scene's h (= smoothing_ratio x spacing) is a smoothing length of
      ``smoothing_ratio`` radii.
    - ``iso_value``: the level of the normalised colour field (the interpolated particle
      density over the rest density) where the surface is drawn; lower is fatter.
    - ``cube_size`` (r): the marching-cubes cell edge; smaller is finer and slower.
    - ``smoothing_iterations``: weighted Laplacian smoothing passes over the mesh.
    - ``rest_density`` (kg/m^3).
    """

    particle_radius: float
    smoothing_length: float = 2.0
    iso_value: float = DEFAULT_ISO_VALUE
    cube_size: float = DEFAULT_CUBE_SIZE
    smoothing_iterations: int = DEFAULT_SMOOTHING_ITERATIONS
    rest_density: float = 1000.0

    @classmethod
    def from_scene(cls, scene: dict, **overrides) -> "SurfaceParams":
        """The defaults for a (resolved) scene: radius from its spacing, smoothing length from
        its h; ``overrides`` (those not None) replace any field."""
        fluid = scene.get("fluid", {}) or {}
        spacing = float(fluid.get("spacing", 0.02))
        params = cls(particle_radius=spacing / 2,
                     smoothing_length=float(fluid.get("smoothing_ratio", 2.0)),
                     rest_density=float(fluid.get("rest_density", 1000.0)))
        given = {k: v for k, v in overrides.items() if v is not None}
        unknown = set(given) - {f.name for f in fields(cls)}
        if unknown:
            raise TypeError(f"unknown surface parameters: {', '.join(sorted(unknown))}")
        return replace(params, **given).checked()

    def checked(self) -> "SurfaceParams":
        """This, or an InputError naming the first parameter out of range."""
        positive = (("particle_radius", "m"), ("smoothing_length", "particle radii"),
                    ("cube_size", "particle radii"), ("rest_density", "kg/m^3"))
        for name, unit in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError(f"surface {name} = {value!r}: must be a number > 0 ({unit})")
        if not (isinstance(self.iso_value, (int, float)) and 0 < self.iso_value < 2):
            raise InputError(f"surface iso_value = {self.iso_value!r}: allowed 0 < iso < 2 "
                             "(a level of the colour field, 1 = the rest density)")
        if not (isinstance(self.smoothing_iterations, int) and
                0 <= self.smoothing_iterations <= 1000):
            raise InputError(f"surface smoothing_iterations = {self.smoothing_iterations!r}: "
                             "an integer from 0 to 1000")
        if self.cube_size < 0.05:
            raise InputError(f"surface cube_size = {self.cube_size!r}: at least 0.05 particle "
                             "radii (a finer grid costs memory without a finer surface)")
        return self


def _splashsurf():
    return require("pysplashsurf", "surface reconstruction")


def reconstruct(positions, params: SurfaceParams, domain=None, point_data=None):
    """The surface of particles ``positions`` [N, 3] (m) as a :class:`pyvista.PolyData` of
    triangles, with point normals (``Normals``) and, for each ``point_data`` field [N] or
    [N, 3] given, its SPH interpolation onto the vertices.

    ``domain``: (min, max) corners of the tank; the vertices are clamped into it. No particles
    give an empty mesh.
    """
    pv = require("pyvista", "surface reconstruction")
    params = params.checked()
    points = np.ascontiguousarray(np.asarray(positions, dtype=np.float64).reshape(-1, 3))
    if len(points) == 0:
        return pv.PolyData()
    ps = _splashsurf()
    attributes = {}
    for name, values in (point_data or {}).items():
        values = np.ascontiguousarray(np.asarray(values, dtype=np.float64))
        if values.shape[0] != len(points):
            raise ValueError(f"point_data {name!r} has {values.shape[0]} rows for "
                             f"{len(points)} particles")
        attributes[name] = values
    iterations = params.smoothing_iterations
    mesh, _ = ps.reconstruction_pipeline(
        points, attributes_to_interpolate=attributes or None,
        particle_radius=params.particle_radius, rest_density=params.rest_density,
        smoothing_length=params.smoothing_length, cube_size=params.cube_size,
        iso_surface_threshold=params.iso_value,
        mesh_smoothing_iters=iterations or None, mesh_smoothing_weights=iterations > 0,
        compute_normals=True, normals_smoothing_iters=10 if iterations else None,
        subdomain_grid=True)
    vertices = np.asarray(mesh.mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.mesh.triangles, dtype=np.int64)
    if domain is not None:
        lo, hi = (np.asarray(c, dtype=np.float64) for c in domain)
        vertices = np.clip(vertices, lo, hi)
    surface = pv.PolyData.from_regular_faces(vertices.astype(np.float32), triangles)
    for name, values in mesh.point_attributes.items():
        values = np.asarray(values)
        surface.point_data["Normals" if name == "normals" else name] = values.astype(np.float32)
    return surface


def domain_of(scene: dict):
    """(min, max) corners of a (resolved) scene's domain, m."""
    dom = scene.get("domain", {}) or {}
    return (np.asarray(dom.get("min", [0.0, 0.0, 0.0]), dtype=np.float64),
            np.asarray(dom.get("max", [1.0, 1.0, 1.0]), dtype=np.float64))


def frame_surface(traj, k: int, params: SurfaceParams | None = None, fields=(),
                  clamp: bool = False, **overrides):
    """The surface of frame k of an open :class:`~pbfcli.trajectory.Trajectory`, with the
    scene's defaults (``overrides`` replace them) and ``fields`` of the file interpolated;
    ``clamp``: vertices clamped into the scene's domain."""
    scene = traj.scene
    if params is None:
        params = SurfaceParams.from_scene(scene, **overrides)
    data = {name: traj.field(name, k) for name in fields}
    return reconstruct(traj.positions(k), params, domain=domain_of(scene) if clamp else None,
                       point_data=data)


def enclosed_volume(mesh) -> float:
    """Volume (m^3) enclosed by a closed triangle mesh (divergence theorem over its faces)."""
    faces = np.asarray(mesh.regular_faces if mesh.n_cells else np.zeros((0, 3), int))
    if len(faces) == 0:
        return 0.0
    p = np.asarray(mesh.points, dtype=np.float64)
    a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    return float(abs(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)


def open_edges(mesh) -> tuple[int, int]:
    """(boundary edges, non-manifold edges) of a triangle mesh: edges of one triangle, and
    edges of more than two. Both 0: the mesh is closed and manifold."""
    faces = np.asarray(mesh.regular_faces if mesh.n_cells else np.zeros((0, 3), int))
    if len(faces) == 0:
        return 0, 0
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges.sort(axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts == 1).sum()), int((counts > 2).sum())
