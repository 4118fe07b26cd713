"""Where do GPU and CPU runs of a scene part ways? Metrics of both every K steps (diagnostic).

Usage: python3 scripts/divergence.py SCENE STEPS EVERY [--set KEY=VALUE ...]
"""

from __future__ import annotations

import sys

import numpy as np

from pbfcli.scene import load_scene
from pbfcli.simulation import Simulation


def main() -> None:
    path, steps, every = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    overrides = [a for a in sys.argv[4:] if "=" in a]
    scene = load_scene(path, overrides)
    sims = {"gpu": Simulation(scene, backend="gpu"), "cpu": Simulation(scene, backend="cpu")}
    print(f"{sims['cpu'].n_particles} particles; h={sims['cpu'].params.h:g}")
    for done in range(every, steps + 1, every):
        for sim in sims.values():
            sim.advance(every)
        xc, _ = sims["cpu"].state()
        for name, sim in sims.items():
            m = sim.metrics()
            x, _ = sim.state()
            err = np.linalg.norm(x - xc) / np.linalg.norm(xc)
            print(f"{done:5d} {name:4s} dens_err={m.avg_density_error:.4e} "
                  f"max={m.max_density_error:.3e} KE={m.kinetic_energy:.4f} "
                  f"PE={m.potential_energy:.4f} vmax={m.max_speed:.3f} x_rel_vs_cpu={err:.2e}",
                  flush=True)


if __name__ == "__main__":
    main()
