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
on the floor and against the walls; clamping moves vertices (and mends the faces it flattens,
below), so a closed mesh stays closed, and the mesh then encloses the fluid inside the tank, a
few per cent less. Units are metres
throughout; the mesh is in world coordinates, as the trajectory's points are.

The mesh handed out has no degenerate parts (:func:`without_degenerate_parts`): the smoothing
shrinks a lone droplet towards a point, and such a piece smaller than a particle is dropped;
clamping flattens the faces beyond an edge of the box onto a line, and those are repaired (a
zero-length edge collapsed, a flat triangle's long edge flipped), so that the clamped mesh stays
closed. Every face has an area, every vertex belongs to a face, and every normal is finite and
of unit length (where splashsurf gives none, the area-weighted normal of the vertex's faces).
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
#: a connected piece of the surface whose bounding box has a diagonal under this (in particle
#: radii) is dropped: what the smoothing leaves of a lone droplet (a whole one measures about 4)
MIN_PIECE_SIZE = 1.0
#: a face whose area is under this (in squared particle radii) is degenerate
MIN_FACE_AREA = 1e-12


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
    triangles = np.asarray(mesh.mesh.triangles, dtype=np.int64).reshape(-1, 3)
    if domain is not None:
        lo, hi = (np.asarray(c, dtype=np.float64) for c in domain)
        vertices = np.clip(vertices, lo, hi)
    data = {"Normals" if name == "normals" else name: np.asarray(values)
            for name, values in mesh.point_attributes.items()}
    vertices, triangles, data = without_degenerate_parts(
        vertices.astype(np.float32), triangles, data, params.particle_radius)
    surface = pv.PolyData.from_regular_faces(vertices, triangles)
    for name, values in data.items():
        surface.point_data[name] = values.astype(np.float32)
    return surface


def face_areas(vertices, triangles) -> np.ndarray:
    """Area (m^2) of each triangle [M, 3] of ``vertices`` [N, 3], computed in float64."""
    p = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    return 0.5 * np.linalg.norm(np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]),
                                axis=1)


def without_degenerate_parts(vertices, triangles, point_data: dict, particle_radius: float):
    """A triangle mesh (``vertices`` [N, 3] float32, ``triangles`` [M, 3], ``point_data`` of
    [N] or [N, 3] arrays, ``Normals`` among them) without degenerate parts:

    1. connected pieces smaller than MIN_PIECE_SIZE particle radii are dropped;
    2. edges of zero length are collapsed (their ends are one point), and the faces left
       without three corners dropped;
    3. flat faces (three corners on a line) are mended by edge flips and merges
       (:func:`_mend_flat_faces`), which keep a closed mesh closed; one left flat is dropped;
    4. vertices no face uses are dropped;
    5. each normal is made finite and of unit length: splashsurf's, or where that is not
       finite or zero, the area-weighted normal of the vertex's faces.
    Returns (vertices, triangles, point_data) of the mesh that is left.
    """
    vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    data = dict(point_data)
    min_area = MIN_FACE_AREA * particle_radius ** 2
    triangles = _drop_small_pieces(vertices, triangles, MIN_PIECE_SIZE * particle_radius)
    area = face_areas(vertices, triangles)
    if (area <= min_area).any():
        triangles = _collapse_zero_length_edges(vertices, triangles)
        triangles = _mend_flat_faces(vertices, triangles.copy(), min_area)
        triangles = triangles[face_areas(vertices, triangles) > min_area]
    used = np.zeros(len(vertices), dtype=bool)
    used[triangles.ravel()] = True
    new_index = np.cumsum(used) - 1
    triangles = new_index[triangles]
    vertices = vertices[used]
    data = {name: np.asarray(values)[used] for name, values in data.items()}
    data["Normals"] = _unit_normals(vertices, triangles, data.get("Normals"))
    return vertices, triangles, data


def _drop_small_pieces(vertices, triangles, min_size: float) -> np.ndarray:
    """``triangles`` without the connected pieces whose bounding box's diagonal is < min_size."""
    if len(triangles) == 0:
        return triangles
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])),
                       shape=(n, n))
    count, piece = connected_components(graph, directed=False)
    p = vertices.astype(np.float64)
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, piece, p)
    np.maximum.at(hi, piece, p)
    small = np.linalg.norm(hi - lo, axis=1) < min_size
    return triangles[~small[piece[triangles[:, 0]]]]


def _collapse_zero_length_edges(vertices, triangles) -> np.ndarray:
    """The ends of each edge of zero length made one vertex (no vertex moves), and the faces
    that then repeat a corner dropped."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    same = (vertices[edges[:, 0]] == vertices[edges[:, 1]]).all(axis=1)
    if not same.any():
        return triangles
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    pairs = edges[same]
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])),
                       shape=(n, n))
    _, group = connected_components(graph, directed=False)
    first = np.full(group.max() + 1, n)
    np.minimum.at(first, group, np.arange(n))
    triangles = first[group][triangles]
    keep = ((triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])
            & (triangles[:, 2] != triangles[:, 0]))
    merged = np.zeros(n, dtype=bool)
    merged[first[group[pairs.ravel()]]] = True
    return _without_opposite_twins(triangles[keep], merged)


def _without_opposite_twins(triangles, merged) -> np.ndarray:
    """Drop each pair of faces on the same three vertices (a pocket of no volume); only faces
    with a corner where ``merged`` [N] is True (vertices that absorbed others) can be such."""
    near = np.flatnonzero(merged[triangles].any(axis=1))
    if len(near) == 0:
        return triangles
    key = np.sort(triangles[near], axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    twin = np.zeros(len(triangles), dtype=bool)
    twin[near[counts[inverse.ravel()] > 1]] = True
    return triangles[~twin]


def _mend_flat_faces(vertices, triangles, min_area: float, rounds: int = 12) -> np.ndarray:
    """Faces of area <= min_area (corners on a line, none repeated) mended in rounds: the
    longest edge of a flat face is flipped with the face on its other side, where both new faces
    have an area and the new edge is not there already; where that face is flat too (all four
    corners on one line), the flat face's free corner is moved onto the other's, which drops
    both; where neither, the free corner is moved onto the nearer end of the long edge (a move
    along the line the three lie on), which drops the face and its neighbour on that side.
    Each keeps a closed mesh closed."""
    p = vertices.astype(np.float64)
    n = len(p)
    for _ in range(rounds):
        area = face_areas(p, triangles)
        flat = np.flatnonzero(area <= min_area)
        if len(flat) == 0:
            break
        t = triangles[flat]
        lengths = np.stack([np.sum((p[t[:, i]] - p[t[:, (i + 1) % 3]]) ** 2, axis=1)
                            for i in range(3)], axis=1)
        i = np.argmax(lengths, axis=1)
        a, b, o = (t[np.arange(len(t)), (i + k) % 3] for k in range(3))
        directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]],
                                   triangles[:, [2, 0]]])
        keys = directed[:, 0] * n + directed[:, 1]
        order = np.argsort(keys)
        keys = keys[order]
        owner = order % len(triangles)

        def face_with(u, v):
            at = np.minimum(np.searchsorted(keys, u * n + v), len(keys) - 1)
            return np.where(keys[at] == u * n + v, owner[at], -1)

        g = face_with(b, a)
        moved = np.arange(n)
        busy_faces, busy_vertices, changed = set(), set(), False
        for f, pa, pb, po, pg in zip(flat.tolist(), a.tolist(), b.tolist(), o.tolist(),
                                     g.tolist()):
            if pg < 0 or f in busy_faces or pg in busy_faces:
                continue
            x = next(v for v in triangles[pg].tolist() if v not in (pa, pb))
            corners = {pa, pb, po, x}
            if x == po or corners & busy_vertices:
                continue
            first, second = (pa, x, po), (x, pb, po)
            if area[pg] <= min_area:
                moved[po] = x  # both faces on one line: po onto x drops them
            elif (face_with(np.array([po, x]), np.array([x, po])) < 0).all() and \
                    face_areas(p, [first, second]).min() > min_area:
                triangles[f], triangles[pg] = first, second
            else:  # no flip: po onto the nearer end of the long edge, along it
                nearer = pa if np.sum((p[po] - p[pa]) ** 2) <= np.sum((p[po] - p[pb]) ** 2) \
                    else pb
                moved[po] = nearer
            busy_faces |= {f, pg}
            busy_vertices |= corners
            changed = True
        if not changed:
            break
        triangles = moved[triangles]
        keep = ((triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])
                & (triangles[:, 2] != triangles[:, 0]))
        merged = np.zeros(n, dtype=bool)
        merged[moved[moved != np.arange(n)]] = True
        triangles = _without_opposite_twins(triangles[keep], merged)
    return triangles


def _unit_normals(vertices, triangles, normals) -> np.ndarray:
    """``normals`` [N, 3] each scaled to unit length; where one is missing, not finite or zero,
    the area-weighted sum of the normals of the vertex's faces instead (every vertex is a
    corner of a face of non-zero area)."""
    p = vertices.astype(np.float64)
    n = np.full((len(p), 3), np.nan) if normals is None else \
        np.asarray(normals, dtype=np.float64).reshape(-1, 3).copy()
    length = np.linalg.norm(n, axis=1)
    bad = ~(np.isfinite(length) & (length > 0))
    if bad.any():
        t = triangles
        face = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
        summed = np.zeros_like(p)
        for corner in range(3):
            np.add.at(summed, t[:, corner], face)
        n[bad] = summed[bad]
        length = np.linalg.norm(n, axis=1)
        still = ~(np.isfinite(length) & (length > 0))
        if still.any():  # faces whose normals cancel: the normal of one of them
            one = np.zeros_like(p)
            for corner in range(3):
                one[t[:, corner]] = face
            n[still] = one[still]
            length = np.linalg.norm(n, axis=1)
    return (n / length[:, None]).astype(np.float32)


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
