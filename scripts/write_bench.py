"""Time one frame's write into a trajectory at N particles (float32 points, velocity, density,
Fletcher-32 checksums included): what `TrajectoryWriter.write_frame` costs a run, per frame.

Usage: python scripts/write_bench.py [N ...] [--frames F] [--profile]
  (default N: 16200 1000000; F: 20 frames, the first one not timed)
  --profile: a cProfile summary of the timed frames instead of the timing
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from pbfcli.metrics import FrameMetrics
from pbfcli.params import SimParams
from pbfcli.scene import load_scene
from pbfcli.trajectory.writer import TrajectoryWriter


def frame_times(n: int, frames: int, profile: cProfile.Profile | None = None) -> list[float]:
    """Seconds per ``write_frame`` of frames 1 .. frames-1 of a new trajectory of n particles."""
    scene = load_scene("dam_break", ["simulation.precision=float32"])
    params = SimParams.from_scene(scene)
    rng = np.random.default_rng(0)
    x = rng.random((n, 3), dtype=np.float32)
    v = rng.random((n, 3), dtype=np.float32)
    rho = rng.random(n, dtype=np.float32) + 0.5
    times = []
    with tempfile.TemporaryDirectory() as work:
        with TrajectoryWriter(Path(work) / "bench.h5", scene=scene, params=params,
                              n_particles=n, backend="cpu", device="bench") as writer:
            for k in range(frames):
                # as a run's: the measured values change every frame, the counts stay 0
                error, energy, speed = rng.random(3)
                metrics = FrameMetrics(time=0.01 * k, step=10 * k, avg_density_error=error,
                                       max_density_error=2 * error, kinetic_energy=energy,
                                       potential_energy=1 - energy, outside_domain=0,
                                       max_speed=speed, iterations=4.0)
                if profile is not None and k > 0:
                    profile.enable()
                start = time.perf_counter()
                writer.write_frame(x, v, rho, metrics, world=x)
                elapsed = time.perf_counter() - start
                if profile is not None:
                    profile.disable()
                if k > 0:
                    times.append(elapsed)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("counts", nargs="*", type=lambda s: int(float(s)),
                        default=[16_200, 1_000_000])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    for n in args.counts:
        frame_mb = n * 7 * 4 / 1e6
        if args.profile:
            profile = cProfile.Profile()
            frame_times(n, args.frames, profile)
            print(f"{n:,} particles, {args.frames - 1} frames:")
            pstats.Stats(profile).sort_stats("cumulative").print_stats(20)
            continue
        times = frame_times(n, args.frames)
        fastest, median = 1e3 * min(times), 1e3 * statistics.median(times)
        print(f"{n:>10,} particles  {frame_mb:6.2f} MB/frame  min {fastest:7.2f} ms "
              f"({frame_mb / fastest:5.2f} GB/s)  median {median:7.2f} ms "
              f"({frame_mb / median:5.2f} GB/s)  of {len(times)} frames")


if __name__ == "__main__":
    main()
