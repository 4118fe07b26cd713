"""GPU ms per step of the bench scene for every lane count of the neighbour loops.

Usage: python3 scripts/lanes_sweep.py [COUNTS] [float32|float64], COUNTS like 2k,80k,1M.
Prints one row per count: ms/step for lanes 1, 2, ..., 32, the fastest, and what
kernels.lanes_for picks on this card (the rule the backend uses), for BENCHMARKS.md.
"""

from __future__ import annotations

import sys

import cupy

from pbfcli.backends.kernels import LANE_CHOICES, lanes_for
from pbfcli.bench import parse_counts, scaled_scene, time_steps
from pbfcli.scene import load_scene
from pbfcli.simulation import Simulation


def main() -> None:
    counts = parse_counts(sys.argv[1] if len(sys.argv) > 1 else "2k,12k,27k,80k,250k,1M")
    precision = sys.argv[2] if len(sys.argv) > 2 else "float32"
    base = load_scene("bench").with_values({"simulation": {"precision": precision}})
    props = cupy.cuda.runtime.getDeviceProperties(cupy.cuda.Device().id)
    resident = props["multiProcessorCount"] * props["maxThreadsPerMultiProcessor"]
    name = props["name"].decode() if isinstance(props["name"], bytes) else props["name"]
    print(f"{name}, {precision}, {resident} resident threads")
    print("particles | " + " | ".join(f"lanes {k}" for k in LANE_CHOICES) + " | best | rule")
    for count in counts:
        scene = scaled_scene(base, count)
        row = []
        for lanes in LANE_CHOICES:
            sim = Simulation(scene, backend="gpu", backend_options={"lanes": lanes})
            n = sim.n_particles
            row.append(time_steps(sim, 100, 10)[0])
            del sim
            cupy.get_default_memory_pool().free_all_blocks()
        best = LANE_CHOICES[row.index(min(row))]
        print(f"{n:,} | " + " | ".join(f"{ms:.4f}" for ms in row)
              + f" | {best} | {lanes_for(n, resident)}", flush=True)


if __name__ == "__main__":
    main()
