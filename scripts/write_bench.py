"""Time one frame's write into a trajectory at N particles (float32 points, velocity, density):
HDF5's Fletcher-32 filter against whole chunks checksummed by pbf (`pbfcli.trajectory.checksum`),
alternating in one process so both see the same machine.

Usage: python scripts/write_bench.py [N] [FRAMES]  (default 1000000 10)
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pbfcli.metrics import FrameMetrics
from pbfcli.params import SimParams
from pbfcli.scene import load_scene
from pbfcli.trajectory import checksum
from pbfcli.trajectory.writer import TrajectoryWriter


def main() -> None:
    n = int(float(sys.argv[1])) if len(sys.argv) > 1 else 1_000_000
    frames = int(sys.argv[2]) if len(sys.argv) > 2 else 10
    scene = load_scene("dam_break", ["simulation.precision=float32"])
    params = SimParams.from_scene(scene)
    rng = np.random.default_rng(0)
    x = rng.random((n, 3), dtype=np.float32)
    v = rng.random((n, 3), dtype=np.float32)
    rho = rng.random(n, dtype=np.float32)
    checksum.fletcher32(x[:8])  # compiled before the clock starts
    fast = checksum.available
    times: dict[str, list[float]] = {"hdf5 filter": [], "pbf checksum": []}
    with tempfile.TemporaryDirectory() as work:
        writers = {}
        for mode in times:
            writers[mode] = TrajectoryWriter(Path(work) / f"{mode[:4]}.h5", scene=scene,
                                             params=params, n_particles=n, backend="cpu",
                                             device="bench", overwrite=True)
        for k in range(frames):
            metrics = FrameMetrics(time=0.01 * k, step=10 * k, avg_density_error=0.0,
                                   max_density_error=0.0, kinetic_energy=0.0,
                                   potential_energy=0.0, outside_domain=0, max_speed=0.0,
                                   iterations=4.0)
            for mode, writer in writers.items():
                checksum.available = (lambda: False) if mode == "hdf5 filter" else fast
                start = time.perf_counter()
                writer.write_frame(x, v, rho, metrics, world=x)
                times[mode].append(time.perf_counter() - start)
        checksum.available = fast
        for writer in writers.values():
            writer.close()
    frame_mb = n * 7 * 4 / 1e6
    print(f"{n:,} particles, {frame_mb:.0f} MB a frame, median of {frames - 1} frames")
    for mode, values in times.items():
        ms = 1e3 * statistics.median(values[1:])
        print(f"  {mode:13s} {ms:7.1f} ms/frame  {frame_mb / ms:5.2f} GB/s")


if __name__ == "__main__":
    main()
