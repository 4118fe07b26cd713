"""Does warm-starting lambda from the previous step pay? A measurement on the NumPy backend.

PBF's lambda is not accumulated (E4 computes it afresh from C at every iteration), so a warm
start is one extra correction pass at the start of a step with the previous step's multipliers:
either the last iteration's lambda ("last") or the sum over its iterations ("total", the whole
correction the step needed, as XPBD accumulates it). That pass costs a Δp pass (on the GPU half an
iteration: pbf_delta computes its own gradients); it pays only if it gains more than the half
iteration it costs. The probe runs the dam break (a = 0.25 m, spacing a / R) with k plain
iterations, with k plus a warm start, and with k + 1, and prints the average density error over
the run (at the end of each step's solve).

    python scripts/warm_start_probe.py [--resolution 20] [--steps 150] [--iterations 2,4]
"""

from __future__ import annotations

import argparse

import numpy as np

from pbfcli import Simulation, loads_scene

SCENE = """
[simulation]
steps = {steps}
dt = 0.001
iterations = {iterations}
backend = "cpu"
[fluid]
spacing = {spacing}
[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.25, 0.5, 0.075]
[domain]
max = [1.0, 0.75, 0.075]
"""


def run(resolution: int, steps: int, iterations: int, warm: str | None) -> tuple[float, float]:
    """(average density error over the run, energy drift) of one variant."""
    sim = Simulation(loads_scene(SCENE.format(steps=steps, iterations=iterations,
                                              spacing=0.25 / resolution)))
    b = sim.backend
    previous = None
    errors = []
    m0 = sim.metrics()
    for _ in range(steps):
        b.predict()
        b.find_neighbors()
        total = np.zeros_like(b.lam)
        if warm and previous is not None:
            b.compute_lambda()  # the pair kernels at p (the GPU's pbf_delta computes its own)
            b.lam = previous.astype(b.lam.dtype)
            b.apply_delta()
            if warm == "accumulated":  # the warm pass is part of the step's correction
                total += b.lam
        last = total
        for _ in range(iterations):
            b.compute_lambda()
            total += b.lam
            last = b.lam.copy()
            b.apply_delta()
        b.compute_lambda()  # the error the solve leaves
        errors.append(b.density_error())
        previous = last if warm == "last" else total
        b.update_velocity()
        b.commit_positions()
    m1 = sim.metrics()
    drift = (m1.kinetic_energy + m1.potential_energy) / (m0.kinetic_energy + m0.potential_energy)
    return float(np.mean(errors)), drift - 1.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=20)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--iterations", default="2,4")
    args = ap.parse_args()
    print("average density error over the run (energy drift), dam break a/"
          f"{args.resolution}, {args.steps} steps of 1 ms")
    print("| iterations | plain | + warm start (last lambda) | + warm start (sum of the "
          "iterations' lambda) | + warm start (sum including the warm pass) | one more "
          "iteration |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for k in (int(t) for t in args.iterations.split(",")):
        cells = [run(args.resolution, args.steps, k, None),
                 run(args.resolution, args.steps, k, "last"),
                 run(args.resolution, args.steps, k, "total"),
                 run(args.resolution, args.steps, k, "accumulated"),
                 run(args.resolution, args.steps, k + 1, None)]
        print(f"| {k} | " + " | ".join(f"{100 * e:.3f} % ({100 * d:+.1f} %)" for e, d in cells)
              + " |", flush=True)


if __name__ == "__main__":
    main()
