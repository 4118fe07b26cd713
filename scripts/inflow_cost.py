"""What emitters and sinks cost a GPU run: configs/fountain.toml's ms/step three ways.

* ``device``: the run as it is (sinks and emitters on the device, the state leaving it only for
  frames);
* ``host``: the same run with every exchange taken through the host (the state downloaded
  after every step with a sink, uploaded after each change), as the rule runs on NumPy;
* ``plain``: the same scene with its [[emitter]] and [[sink]] taken out (the pool alone: a
  fixed count, its frame intervals replayed as CUDA graphs).

Each is a whole `pbf run` (run_scene: frames written to a scratch file); ms/step is its wall
time over its steps, after one warm-up run of each (kernels compiled). Then, for the first two,
the bytes the device hands the host per step between frames (downloads, over 50 steps from
the first frame), against the state's own bytes (x, v and ids). Usage:

    python3 scripts/inflow_cost.py [--spacing 0.025] [--duration 1.0] [--host-device]

``--host-device`` runs the GPU backend on the host-built kernels (tests/host_device.py), to
try the script where there is no GPU; its times say nothing about a card.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
from pathlib import Path

from pbfcli import Simulation, run_scene
from pbfcli.backends.gpu_backend import GpuBackend
from pbfcli.examples import scene_file
from pbfcli.scene import load_scene, read_document, scene_from_document


def without_inflow(name: str, overrides: list[str]):
    """The shipped scene ``name`` with its emitters and sinks taken out (all else as given)."""
    doc, text, fmt = read_document(scene_file(name))
    doc = {key: value for key, value in doc.items() if key not in ("emitter", "sink")}
    return scene_from_document(doc, fmt=fmt, source=f"{name} without emitters and sinks",
                               overrides=overrides)


def bytes_to_host_per_step(scene, steps: int = 50) -> tuple[float, int]:
    """(mean bytes downloaded per step, the state's bytes at the end) over ``steps`` steps from
    the scene's first frame, frames aside."""
    sim = Simulation(scene, backend="gpu")
    sim.advance(sim.params.steps_per_frame)
    dev, read = sim.backend.dev, []
    download = dev.download

    def counted(array):
        read.append(array.nbytes)
        return download(array)

    dev.download = counted
    try:
        sim.advance(steps)
    finally:
        del dev.download
    state = sim.n_particles * (2 * 4 * sim.params.dtype.itemsize + 4)
    return sum(read) / steps, state


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacing", type=float, default=None,
                        help="fluid.spacing (default: the config's, 0.025)")
    parser.add_argument("--duration", type=float, default=1.0, help="simulated seconds")
    parser.add_argument("--host-device", action="store_true",
                        help="the host-built kernels instead of a GPU (to try the script)")
    args = parser.parse_args()
    devices = contextlib.nullcontext()
    if args.host_device:
        sys.path.append(str(Path(__file__).resolve().parents[1]))
        from pbfcli.backends import use_kernel_device
        from tests.host_device import HostDevice
        devices = use_kernel_device(HostDevice)
    with devices:
        measure(args)


def measure(args) -> None:
    """Run the three cases and print their table."""
    overrides = [f"simulation.duration={args.duration}"]
    if args.spacing is not None:
        overrides.append(f"fluid.spacing={args.spacing}")
    fountain = load_scene("fountain", overrides)
    cases = {"device": fountain, "host": fountain,
             "plain": without_inflow("fountain", overrides)}
    through_device = GpuBackend.inflow_particles
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for name, scene in cases.items():
            GpuBackend.inflow_particles = through_device if name != "host" else \
                (lambda self: None)
            out = Path(folder) / f"{name}.h5"
            for _ in range(2):  # the first compiles the kernels
                summary = run_scene(scene, out, backend="gpu", overwrite=True,
                                    on_warning=lambda line: None)
            moved = bytes_to_host_per_step(scene) if name != "plain" else None
            rows.append((name, summary, moved))
        GpuBackend.inflow_particles = through_device
    print(f"fountain.toml, spacing {fountain.get('fluid.spacing')}, {args.duration:g} s, "
          f"{rows[0][1].device}")
    print(f"{'case':8} {'steps':>6} {'particles at the end':>21} {'ms/step':>8} "
          f"{'B to host/step':>15} {'state B':>9}")
    for name, summary, moved in rows:
        per_step, state = moved if moved is not None else ("", "")
        print(f"{name:8} {summary.steps:6d} {summary.n_particles:21,d} "
              f"{1e3 * summary.wall_time / summary.steps:8.3f} "
              f"{per_step if per_step == '' else f'{per_step:.0f}':>15} {state:>9}")


if __name__ == "__main__":
    main()
