"""Where a run's time goes between the solver and the file: `pbf run`'s path (a frame every 10
steps, position, velocity and density written) timed as it is, with the file write left out,
and with a short thread switch interval, each beside the bench's own step.

Usage: python scripts/frame_path_profile.py [--count 16k] [--steps 1000] [--backend gpu]

Prints one line per variant: ms/step of the run's stepping, and its ratio to `pbf bench`'s
step; then the solver thread's and the writer thread's time per frame in each part (export,
steps, waiting for a free buffer set; the writer's wait for the copies, the checks and the
write). A diagnostic, not a benchmark: the figures that count come from `pbf bench
--end-to-end`.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time

from pbfcli.bench import END_TO_END_FRAME_STEPS, bench_one, end_to_end_ms, parse_counts, scaled_scene
from pbfcli.run.frames import FramePipeline
from pbfcli.scene import load_scene

frames_module = sys.modules[FramePipeline.__module__]
clock = time.perf_counter
spent: collections.Counter = collections.Counter()


def timed(owner, name: str, label: str):
    """Wrap ``owner.name`` so that its wall time adds up under ``label``."""
    inner = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = clock()
        try:
            return inner(*args, **kwargs)
        finally:
            spent[label] += clock() - start

    setattr(owner, name, wrapper)
    return inner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", default="16k")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--backend", default="gpu")
    args = parser.parse_args()
    count = parse_counts(args.count)[0]
    scene = scaled_scene(load_scene("bench"), count)
    row = bench_one(scene, args.backend, args.steps, END_TO_END_FRAME_STEPS)
    print(f"{row.particles:,} particles, {args.backend}: bench {row.ms_per_step:.3f} ms/step")

    def run(label: str) -> None:
        spent.clear()
        start = clock()
        try:
            ms = end_to_end_ms(scene, args.backend, args.steps)
        except Exception as exc:  # noqa: BLE001 (a variant the run refuses: said, not fatal)
            print(f"{label:34s} failed: {exc}")
            return
        frames = max(1, args.steps // END_TO_END_FRAME_STEPS)
        parts = "  ".join(f"{k} {1e3 * v / frames:.3f}" for k, v in sorted(spent.items()))
        print(f"{label:34s} {ms:7.3f} ms/step  {ms / row.ms_per_step:5.2f}x  "
              f"({clock() - start:.1f} s)  per frame ms: {parts}")

    timed(frames_module.FramePipeline, "take", "solver: take")
    timed(frames_module.FramePipeline, "_buffers", "solver: wait for buffers")
    from pbfcli.simulation import Simulation
    timed(Simulation, "advance_frame", "solver: steps")
    timed(frames_module, "write_frame", "writer: write_frame")
    from pbfcli.trajectory.writer import TrajectoryWriter
    timed(TrajectoryWriter, "write_frame", "writer: file")
    timelines: list[list[float]] = []
    real_exit = frames_module.FramePipeline.__exit__

    def keep_timeline(self, *exc):
        timelines.append(list(self.written_at))
        return real_exit(self, *exc)

    frames_module.FramePipeline.__exit__ = keep_timeline
    run("as it is")
    if timelines and len(timelines[-1]) > 1:
        gaps = [1e3 * (b - a) for a, b in zip(timelines[-1], timelines[-1][1:])]
        print("  ms between frames in the file:", " ".join(f"{g:.2f}" for g in gaps[:12]),
              "..." if len(gaps) > 12 else "")
    sys.setswitchinterval(1e-4)
    run("switch interval 0.1 ms")
    sys.setswitchinterval(5e-3)
    frames_module.FramePipeline.__init__.__defaults__ = (3,)
    run("three buffer sets")
    frames_module.FramePipeline.__init__.__defaults__ = (2,)
    if args.backend == "gpu":
        from pbfcli.backends import device as device_module

        real_wait = device_module._CupyMark.synchronize

        def poll(mark):  # the GIL free while the copies run
            while not mark.event.done:
                time.sleep(2e-5)

        device_module._CupyMark.synchronize = poll
        run("copies waited for by polling")
        device_module._CupyMark.synchronize = real_wait
    real_write = TrajectoryWriter.write_frame

    def first_frame_only(self, *args, **kwargs):  # the file holds frame 0, the rest are counted
        if self.frames == 0:
            return real_write(self, *args, **kwargs)
        self.frames += 1

    TrajectoryWriter.write_frame = first_frame_only
    run("no file write")


if __name__ == "__main__":
    main()
