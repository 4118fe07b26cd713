"""Surface reconstruction, measured: splashsurf (pbfcli.surface) against a density splatted
onto a dense grid and contoured by VTK's flying edges, at a frame's own resolution and at about
1M particles (the frame's water filled with a lattice of a quarter of its spacing: the same
shape of water, sheets and drops included, with about 64 times the particles). Neither mesh is
clamped into the domain.

    python scripts/surface_bench.py TRAJECTORY.h5 [--frames 0,20,40] [--repeat 2] [--no-1m]
        [--only-1m] [--cubes 0.75,0.5]

Prints a Markdown table: method, particles, frame, cube size, seconds per frame (best of
``--repeat``), triangles, boundary and non-manifold edges, and the enclosed volume against the
particles' volume N m / rho0.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from pbfcli.params import calibrated_mass
from pbfcli.surface import SurfaceParams, enclosed_volume, open_edges, reconstruct
from pbfcli.trajectory import Trajectory


def grid_surface(points, spacing, smoothing_ratio, rest_density, cube, iso=0.5,
                 smoothing_iterations=25):
    """The alternative: the splatted density (:func:`splat_density`), its iso-surface at
    ``iso`` x rho0 by VTK's flying edges, Taubin smoothing."""
    import pyvista as pv

    density, lo, dims = splat_density(points, spacing, smoothing_ratio, rest_density, cube)
    image = pv.ImageData(dimensions=tuple(int(d) for d in dims), spacing=(cube,) * 3,
                         origin=tuple(lo))
    image.point_data["density"] = density.ravel()
    mesh = image.contour([iso * rest_density], scalars="density", method="flying_edges")
    mesh = mesh.triangulate()
    if smoothing_iterations and mesh.n_points:
        mesh = mesh.smooth_taubin(n_iter=smoothing_iterations, pass_band=0.1)
    return mesh


def splat_density(points, spacing, smoothing_ratio, rest_density, cube):
    """The particles' density (kg/m^3) on a dense grid of cell ``cube``: cloud-in-cell splat
    of their mass, then a Gaussian of the solver's poly6 width (sigma^2 = h^2 / 11, poly6's
    variance per axis). Returns (density [nz, ny, nx], grid origin, dims (nx, ny, nz))."""
    from scipy.ndimage import gaussian_filter

    h = smoothing_ratio * spacing
    mass = calibrated_mass(spacing, h, rest_density)
    pad = 3 * h
    lo = points.min(axis=0) - pad
    dims = np.ceil((points.max(axis=0) + pad - lo) / cube).astype(int) + 2
    g = (points - lo) / cube
    i0 = np.floor(g).astype(np.int64)
    f = (g - i0).astype(np.float32)
    grid = np.zeros(int(np.prod(dims)), dtype=np.float32)
    for corner in np.ndindex(2, 2, 2):
        idx = i0 + corner
        w = np.prod(np.where(corner, f, 1 - f), axis=1)
        flat = (idx[:, 2] * dims[1] + idx[:, 1]) * dims[0] + idx[:, 0]  # x fastest (VTK order)
        grid += np.bincount(flat, weights=w, minlength=grid.size).astype(np.float32)
    density = grid.reshape(dims[::-1]) * np.float32(mass / cube**3)
    density = gaussian_filter(density, sigma=h / math.sqrt(11) / cube, mode="constant",
                              truncate=3.0)
    return density, lo, dims


def refill(points, spacing, smoothing_ratio, rest_density, per_axis=4):
    """The same water at per_axis^3 times the particles: the nodes of a lattice of spacing
    spacing / per_axis where the frame's splatted density is at least half the rest density
    (a lattice fills the frame's fluid, its sheets and drops included)."""
    fine = spacing / per_axis
    density, lo, dims = splat_density(points, spacing, smoothing_ratio, rest_density, fine)
    z, y, x = np.nonzero(density >= 0.5 * rest_density)
    return lo + fine * np.stack([x, y, z], axis=1).astype(np.float64), fine


def measure(fn, repeat):
    best, mesh = math.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        mesh = fn()
        best = min(best, time.perf_counter() - t)
    return best, mesh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trajectory")
    ap.add_argument("--frames", default="0,20,40")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-1m", action="store_true", help="only the frame's own resolution")
    ap.add_argument("--only-1m", action="store_true", help="only the 1M refill")
    ap.add_argument("--cubes", default="0.75,0.5", help="cube sizes in particle radii")
    args = ap.parse_args()
    with Trajectory(args.trajectory) as traj:
        scene = traj.scene
        frames = [int(k) for k in args.frames.split(",")]
        data = {k: traj.positions(k).astype(np.float64) for k in frames}
    fluid = scene["fluid"]
    ratio, rho0 = float(fluid.get("smoothing_ratio", 2.0)), float(fluid["rest_density"])
    print("| method | particles | frame | cube (r) | s/frame | triangles | open, non-manifold "
          "edges | volume error |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |")
    cubes = [float(c) for c in args.cubes.split(",")]
    for per_axis in ([] if args.only_1m else [1]) + ([] if args.no_1m else [4]):
        for k in frames:
            points, s = data[k], float(fluid["spacing"])
            if per_axis > 1:
                points, s = refill(points, s, ratio, rho0, per_axis)
            volume = len(points) * calibrated_mass(s, ratio * s, rho0) / rho0

            def splashsurf(cube):
                return lambda: reconstruct(points, SurfaceParams(
                    s / 2, ratio, cube_size=cube, rest_density=rho0))

            def grid(cube):
                return lambda: grid_surface(points, s, ratio, rho0, cube * s / 2)

            runs = [("splashsurf", c, splashsurf(c)) for c in cubes] + \
                [("grid + flying edges", c, grid(c)) for c in cubes]
            for name, cube, fn in runs:
                seconds, mesh = measure(fn, args.repeat if per_axis == 1 else 1)
                boundary, nonmanifold = open_edges(mesh)
                err = enclosed_volume(mesh) / volume - 1
                print(f"| {name} | {len(points):,} | {k} | {cube:g} | {seconds:.2f} | "
                      f"{mesh.n_cells:,} | {boundary}, {nonmanifold} | {100 * err:+.1f} % |",
                      flush=True)


if __name__ == "__main__":
    main()
