"""Surface reconstruction, measured: splashsurf (pbfcli.surface) against a density splatted
onto a dense grid and contoured by VTK's flying edges, at a frame's own resolution and at about
1M particles (each particle of the frame replaced by a 4 x 4 x 4 block of particles at a
quarter of the spacing: the same shape of water, 64 times the particles).

    python scripts/surface_bench.py TRAJECTORY.h5 [--frames 0,20,40] [--repeat 2] [--no-1m]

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


def grid_surface(points, spacing, smoothing_ratio, rest_density, cube, domain, iso=0.5,
                 smoothing_iterations=25):
    """The alternative: cloud-in-cell splat of the particles' mass onto a dense grid of cell
    ``cube`` (m), a Gaussian of the solver's poly6 kernel's width (sigma^2 = h^2 / 11, the
    variance of poly6 per axis), the iso-surface at ``iso`` x rho0 by flying edges, Taubin
    smoothing; vertices clamped into the domain."""
    import pyvista as pv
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
    image = pv.ImageData(dimensions=tuple(int(d) for d in dims), spacing=(cube,) * 3,
                         origin=tuple(lo))
    image.point_data["density"] = density.ravel()
    mesh = image.contour([iso * rest_density], scalars="density", method="flying_edges")
    mesh = mesh.triangulate()
    if smoothing_iterations and mesh.n_points:
        mesh = mesh.smooth_taubin(n_iter=smoothing_iterations, pass_band=0.1)
    mesh.points = np.clip(mesh.points, domain[0], domain[1])
    return mesh


def upsample(points, spacing, per_axis=4):
    """Each particle replaced by per_axis^3 particles on a sub-lattice filling its cell."""
    sub = (np.arange(per_axis) + 0.5) / per_axis - 0.5
    offsets = np.stack(np.meshgrid(sub, sub, sub, indexing="ij"), -1).reshape(-1, 3) * spacing
    return (points[:, None, :] + offsets[None]).reshape(-1, 3), spacing / per_axis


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
    args = ap.parse_args()
    with Trajectory(args.trajectory) as traj:
        scene = traj.scene
        frames = [int(k) for k in args.frames.split(",")]
        data = {k: traj.positions(k).astype(np.float64) for k in frames}
    fluid, dom = scene["fluid"], scene["domain"]
    ratio, rho0 = float(fluid.get("smoothing_ratio", 2.0)), float(fluid["rest_density"])
    domain = (np.asarray(dom["min"], float), np.asarray(dom["max"], float))
    print("| method | particles | frame | cube (r) | s/frame | triangles | open, non-manifold "
          "edges | volume error |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |")
    cases = [(1, float(fluid["spacing"]))] + ([] if args.no_1m else [(4, None)])
    for per_axis, _ in cases:
        for k in frames:
            points, s = data[k], float(fluid["spacing"])
            if per_axis > 1:
                points, s = upsample(points, s, per_axis)
            volume = len(points) * calibrated_mass(s, ratio * s, rho0) / rho0
            params = SurfaceParams(particle_radius=s / 2, smoothing_length=ratio,
                                   rest_density=rho0)
            runs = [("splashsurf", 0.5, lambda: reconstruct(points, params, domain)),
                    ("splashsurf", 1.0, lambda: reconstruct(
                        points, SurfaceParams(s / 2, ratio, cube_size=1.0, rest_density=rho0),
                        domain)),
                    ("grid + flying edges", 1.0, lambda: grid_surface(
                        points, s, ratio, rho0, s / 2, domain)),
                    ("grid + flying edges", 0.5, lambda: grid_surface(
                        points, s, ratio, rho0, s / 4, domain))]
            for name, cube, fn in runs:
                seconds, mesh = measure(fn, args.repeat if per_axis == 1 else 1)
                boundary, nonmanifold = open_edges(mesh)
                err = enclosed_volume(mesh) / volume - 1
                print(f"| {name} | {len(points):,} | {k} | {cube:g} | {seconds:.2f} | "
                      f"{mesh.n_cells:,} | {boundary}, {nonmanifold} | {100 * err:+.1f} % |",
                      flush=True)


if __name__ == "__main__":
    main()
