"""Write the small licence-free meshes the example scenes use (configs/meshes/).

    python scripts/make_meshes.py [--out configs/meshes]

pebble.obj: a unit icosphere (trimesh, 3 subdivisions: 1,280 faces) whose radius is modulated
by a few low spherical harmonics, so that it is a smooth, lumpy, watertight stone of radius
about 1 (scaled in the scene). sphere.obj: the plain icosphere (4 subdivisions), radius 1,
the mesh the tests hold against the analytic sphere obstacle.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh


def pebble() -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    x, y, z = mesh.vertices.T
    # r = 1 + a few smooth bumps (products of the coordinates: spherical harmonics of degree 2-3)
    r = 1.0 + 0.18 * x * y + 0.12 * (3 * z * z - 1) / 2 - 0.10 * x * (x * x - 3 * y * y) / 2
    squash = np.array([1.25, 0.8, 1.0])  # longer along the flow, flatter vertically
    mesh.vertices = mesh.vertices * r[:, None] * squash
    return mesh


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "configs"
                                             / "meshes"))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, mesh in (("pebble.obj", pebble()),):
        assert mesh.is_watertight and mesh.volume > 0, name
        # six decimals: about a micrometre on a metre-sized mesh, and a small file
        text = trimesh.exchange.obj.export_obj(mesh, include_normals=False, digits=6)
        (out / name).write_text(text)
        print(f"{out / name}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces")


if __name__ == "__main__":
    main()
