"""ms per step of pbf's cpu backend (Numba) and SPlisHSPlasH's PBF at several thread counts.

The same dam break for both programs: a column of 0.25 x 0.5 x 0.075 m (a = 0.25 m) at the end
of a 1.0 x 0.6 x 0.075 m tank, particle spacing a/30 (16,200 particles) and a/75 (about 250k),
dt = 1 ms fixed, 4 constraint iterations per step (SPlisHSPlasH: minimum = maximum = 4), rest
density 1000. pbf: the wall time of its solver steps after a warm-up (the JIT compile is not
in it); SPlisHSPlasH (PyPI pysplishsplash, headless): its own average of the SimStep timer over
the same number of steps. Every measurement is its own process, with NUMBA_NUM_THREADS (pbf) or
OMP_NUM_THREADS (SPlisHSPlasH) set to the thread count. pbf's NumPy backend is timed once per
size that is not too large for it (it runs on one core).

    python scripts/cpu_scaling.py [--threads 1,2,4,8,16] [--sizes 30,75] [--steps 100,20]

writes cpu_scaling.md (a markdown table) and cpu_scaling.json to $PBF_LOGS (default: the
current folder) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COLUMN = (0.25, 0.5, 0.075)  # m: the column, a = 0.25 m
TANK = (1.0, 0.6, 0.075)  # m
DT = 0.001
ITERATIONS = 4
#: spacing a / this: 30 -> 16,200 particles, 75 -> about 250k
DIVISIONS = (30, 75)
NUMPY_MAX_PARTICLES = 50_000

PBF_SCENE = """
[simulation]
steps = {steps}
dt = {dt}
iterations = {iterations}
precision = "float32"
[fluid]
spacing = {spacing!r}
rest_density = 1000.0
[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [{cx}, {cy}, {cz}]
[physics]
gravity = [0.0, -9.81, 0.0]
[domain]
min = [0.0, 0.0, 0.0]
max = [{tx}, {ty}, {tz}]
"""

#: a unit cube, inward-facing walls once SPlisHSPlasH inverts it (isWall)
UNIT_BOX_OBJ = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 4 7 3
f 4 8 7
f 1 5 8
f 1 8 4
f 2 3 7
f 2 7 6
"""


def spacing_of(divisions: int) -> float:
    return COLUMN[0] / divisions


# ---------------------------------------------------------------------------------- one run
def run_pbf(divisions: int, steps: int, backend: str) -> dict:
    """Time ``steps`` pbf steps (after 2 untimed ones) in this process."""
    from pbfcli import Simulation, loads_scene

    spacing = spacing_of(divisions)
    text = PBF_SCENE.format(steps=steps + 2, dt=DT, iterations=ITERATIONS, spacing=spacing,
                            cx=COLUMN[0], cy=COLUMN[1], cz=COLUMN[2], tx=TANK[0], ty=TANK[1],
                            tz=TANK[2])
    sim = Simulation(loads_scene(text), backend=backend)
    sim.advance(2)  # warm-up: caches, first allocations
    t0 = time.perf_counter()
    sim.advance(steps)
    ms = 1e3 * (time.perf_counter() - t0) / steps
    return {"program": f"pbf {sim.backend_name}", "particles": sim.n_particles, "steps": steps,
            "ms_per_step": ms, "device": sim.backend.device,
            "jit_s": getattr(sim.backend, "jit_seconds", None)}


def run_splishsplash(divisions: int, steps: int) -> dict:
    """Run ``steps`` SPlisHSPlasH PBF steps headless in this process; its SimStep average."""
    import pysplishsplash as sph

    diameter = spacing_of(divisions)
    folder = Path(tempfile.mkdtemp(prefix="pbf-sph-"))
    (folder / "box.obj").write_text(UNIT_BOX_OBJ)
    # SPlisHSPlasH fills a block with round(L / d) - 1 particles a side, the first one d from
    # its start: a block one diameter larger, offset by half of one, gives pbf's lattice.
    half = diameter / 2
    scene = {
        "Configuration": {
            "particleRadius": half, "density0": 1000, "simulationMethod": 2,  # 2: PBF
            "gravitation": [0, -9.81, 0], "cflMethod": 0, "timeStepSize": DT,
            "boundaryHandlingMethod": 0,  # Akinci 2012 boundary particles
            "enableVTKExport": False, "enablePartioExport": False,
            "enableRigidBodyExport": False, "enableStateExport": False,
        },
        "RigidBodies": [{
            "geometryFile": str(folder / "box.obj"), "translation": [0, 0, 0],
            "scale": list(TANK), "isDynamic": False, "isWall": True, "mapInvert": True,
            "mapThickness": 0.0, "mapResolution": [20, 20, 20],
        }],
        "FluidBlocks": [{
            "denseMode": 0, "start": [-half, -half, -half],
            "end": [COLUMN[0] + half, COLUMN[1] + half, COLUMN[2] + half],
        }],
    }
    path = folder / "dam_break.json"
    path.write_text(json.dumps(scene))
    stop_at = steps * DT - DT / 2
    base = sph.Exec.SimulatorBase()
    base.init(["cpu_scaling", "--no-gui", "--no-cache", "--stopAt", repr(stop_at),
               "--output-dir", str(folder / "out"), str(path)], "cpu_scaling")
    base.initSimulation()
    sim = sph.Simulation.getCurrent()
    solver = sim.getTimeStep()
    solver.setValueUInt(sph.TimeStepPBF.MIN_ITERATIONS, ITERATIONS)
    solver.setValueUInt(sph.TimeStepPBF.MAX_ITERATIONS, ITERATIONS)
    base.runSimulation()
    timers = {t.name: t for t in sph.Utilities.Timing.m_averageTimes.values()}
    step = timers["SimStep"]
    return {"program": "SPlisHSPlasH PBF", "particles": int(sim.getFluidModel(0).numActiveParticles()),
            "steps": int(step.counter), "ms_per_step": step.totalTime / step.counter,
            "pressure_solve_ms": timers["pressureSolve"].totalTime / step.counter,
            "neighborhood_search_ms": timers["neighborhood_search"].totalTime / step.counter}


# ---------------------------------------------------------------------------------- the driver
def measure(kind: str, divisions: int, steps: int, threads: int) -> dict:
    """One measurement in a process of its own, with the thread count in its environment."""
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads))
    system_dispatch = Path("/lib/x86_64-linux-gnu/libGLdispatch.so.0")
    if kind == "splishsplash" and system_dispatch.exists():
        # the wheel's own libGLdispatch crashes when the system's libGLX loads first
        env["LD_PRELOAD"] = str(system_dispatch)
    proc = subprocess.run([sys.executable, __file__, "--one", kind, "--sizes", str(divisions),
                           "--steps", str(steps)], env=env, capture_output=True, text=True)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        return {"program": kind, "error": " | ".join(tail) or f"exit {proc.returncode}",
                "threads": threads}
    row = json.loads(lines[-1])
    row["threads"] = threads
    return row


def table(rows: list[dict]) -> str:
    out = ["| particles (pbf / SPlisHSPlasH) | threads | SPlisHSPlasH SimStep ms | "
           "pbf cpu ms/step | pbf / SPlisHSPlasH | pbf efficiency | SPlisHSPlasH efficiency |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    sizes = sorted({r["divisions"] for r in rows})
    for divisions in sizes:
        mine = {r["threads"]: r for r in rows if r["divisions"] == divisions
                and r.get("program") == "pbf cpu"}
        theirs = {r["threads"]: r for r in rows if r["divisions"] == divisions
                  and r.get("program") == "SPlisHSPlasH PBF"}
        one_mine, one_theirs = mine.get(1), theirs.get(1)
        for threads in sorted(set(mine) | set(theirs)):
            a, b = mine.get(threads), theirs.get(threads)
            counts = (f"{a['particles']:,} / {b['particles']:,}" if a and b
                      else f"{(a or b)['particles']:,}")
            ms_a = f"{a['ms_per_step']:.1f}" if a else "-"
            ms_b = f"{b['ms_per_step']:.1f}" if b else "-"
            ratio = f"{a['ms_per_step'] / b['ms_per_step']:.2f}" if a and b else "-"
            eff_a = (f"{100 * one_mine['ms_per_step'] / (threads * a['ms_per_step']):.0f} %"
                     if a and one_mine else "-")
            eff_b = (f"{100 * one_theirs['ms_per_step'] / (threads * b['ms_per_step']):.0f} %"
                     if b and one_theirs else "-")
            out.append(f"| {counts} | {threads} | {ms_b} | {ms_a} | {ratio} | {eff_a} | {eff_b} |")
    numpy_rows = [r for r in rows if r.get("program") == "pbf numpy"]
    for r in numpy_rows:
        out.append(f"\npbf numpy backend (one core), {r['particles']:,} particles: "
                   f"{r['ms_per_step']:.1f} ms/step")
    errors = [r for r in rows if "error" in r]
    for r in errors:
        out.append(f"\nfailed: {r['program']} a/{r['divisions']} {r['threads']} threads: "
                   f"{r['error']}")
    return "\n".join(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", default="1,2,4,8,16")
    parser.add_argument("--sizes", default=",".join(map(str, DIVISIONS)),
                        help="spacings as divisions of a (30: 16,200 particles, 75: ~250k)")
    parser.add_argument("--steps", default="100,20", help="timed steps per size")
    parser.add_argument("--skip", default="", help="programs to leave out: splishsplash, numpy")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    steps = [int(s) for s in args.steps.split(",")]
    steps += [steps[-1]] * (len(sizes) - len(steps))
    if args.one:  # a child: one measurement, one JSON line
        kind, divisions, count = args.one, sizes[0], steps[0]
        row = (run_splishsplash(divisions, count) if kind == "splishsplash"
               else run_pbf(divisions, count, kind))
        print(json.dumps(row))
        return 0
    logs = Path(os.environ.get("PBF_LOGS", "."))
    logs.mkdir(parents=True, exist_ok=True)
    skip = set(filter(None, args.skip.split(",")))
    rows = []
    for divisions, count in zip(sizes, steps):
        plan = [("cpu", t) for t in map(int, args.threads.split(","))]
        if "splishsplash" not in skip:
            plan += [("splishsplash", t) for t in map(int, args.threads.split(","))]
        if "numpy" not in skip and 0.25 * 0.5 * 0.075 / spacing_of(divisions) ** 3 \
                < NUMPY_MAX_PARTICLES:
            plan.append(("numpy", 1))
        for kind, threads in plan:
            row = measure(kind, divisions, count, threads)
            row["divisions"] = divisions
            rows.append(row)
            print(json.dumps(row), flush=True)
    cores = os.cpu_count()
    header = (f"cpu_scaling.py on {platform.processor() or platform.machine()}, {cores} cores "
              f"(os.cpu_count), Python {platform.python_version()}; dam break a = 0.25 m, "
              f"dt {DT * 1e3:g} ms, {ITERATIONS} iterations, float32 (pbf)")
    text = header + "\n\n" + table(rows)
    (logs / "cpu_scaling.md").write_text(text + "\n")
    (logs / "cpu_scaling.json").write_text(json.dumps(rows, indent=2))
    print("\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
