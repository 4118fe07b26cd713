"""Per-stage GPU time of one step of the bench scene (CUDA events around each stage, eager).

Usage: python3 scripts/stage_profile.py COUNT [float32|float64]. Prints ms per stage (median of
20 steps) and the effective bandwidth of the neighbour-loop stages, for BENCHMARKS.md.
"""

from __future__ import annotations

import statistics
import sys

import cupy

from pbfcli.bench import parse_counts, scaled_scene
from pbfcli.scene import load_scene
from pbfcli.simulation import Simulation


def main() -> None:
    count = parse_counts(sys.argv[1] if len(sys.argv) > 1 else "1M")[0]
    precision = sys.argv[2] if len(sys.argv) > 2 else "float32"
    base = load_scene("bench").with_values({"simulation": {"precision": precision}})
    sim = Simulation(scaled_scene(base, count), backend="gpu")
    b = sim.backend
    stages = ["predict", "find_neighbors"] + ["compute_lambda", "apply_delta"] * \
        sim.params.iterations + ["update_velocity", "commit_positions"]
    sim.advance(20)
    times: dict[str, list[float]] = {}
    events = [cupy.cuda.Event() for _ in range(len(stages) + 1)]
    for _ in range(20):
        events[0].record(b.stream)
        for k, stage in enumerate(stages):
            getattr(b, stage)()
            events[k + 1].record(b.stream)
        events[-1].synchronize()
        for k, stage in enumerate(stages):
            times.setdefault(stage, []).append(cupy.cuda.get_elapsed_time(events[k], events[k + 1]))
    total = 0.0
    print(f"{sim.n_particles:,} particles, {precision}, {b.device}")
    for stage, values in times.items():
        reps = stages.count(stage)
        ms = statistics.median(values)
        total += ms * reps
        print(f"  {stage:18s} {ms:8.4f} ms x {reps}")
    print(f"  {'sum (eager)':18s} {total:8.4f} ms; device memory {b.memory_bytes() / b.n:.0f} B/particle")
    # The launch floor: a graph of 200 copies of the cheapest kernel (pbf_commit).
    b.stream.begin_capture()
    for _ in range(200):
        b.commit_positions()
    graph = b.stream.end_capture()
    graph.launch(stream=b.stream)
    events[0].record(b.stream)
    graph.launch(stream=b.stream)
    events[1].record(b.stream)
    events[1].synchronize()
    node_us = 1e3 * cupy.cuda.get_elapsed_time(events[0], events[1]) / 200
    print(f"  graph node floor   {node_us:8.2f} us per pbf_commit node")


if __name__ == "__main__":
    main()
