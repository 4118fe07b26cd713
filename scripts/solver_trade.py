"""The solver options' speed/accuracy trade on the dam break: resolutions x iterations x option.

The dam break of the measurements in docs/accuracy.md: a column a = 0.25 m wide, 2a high and
0.075 m deep in a tank 4a long, spacing a / R (R = 30: 16,200 particles, 60: 129,600, 120:
1,036,800). Every run steps the solver for ``--duration`` simulated seconds at a fixed dt (1 ms)
or dt = "auto" (CFL 0.4), in one process, and records:

* solver cost: device-synchronised wall time of the steps alone (frames and metrics excluded),
  as ms per step and ms per simulated second;
* errors: average and maximum density error over the run (the per-frame metrics, a frame every
  ``--frame-dt`` s), the energy drift (E_end - E_0) / E_0 of kinetic + potential energy, the
  surge front Z = x / a at the end and against Martin & Moyce (1952) at the T values reached;
* mean iterations per step and the solver fallbacks of the run.

Rows are appended to ``OUT/solver_trade.csv`` as they finish (a rerun skips the rows already
there) and collected in ``OUT/solver_trade.json``; ``scripts/solver_report.py`` turns them into
docs/accuracy.md's Pareto plots and tables.

    python scripts/solver_trade.py --backend gpu --out $PBF_LOGS/solver_trade
    python scripts/solver_trade.py --backend cpu --resolutions 10 --iterations 1,2 --duration 0.02
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pbfcli import Simulation, loads_scene
from pbfcli.martin_moyce import compare_martin_moyce
from pbfcli.metrics import surge_front

COLUMN = 0.25  # a, m
SCENE = """
[simulation]
duration = {duration}
dt = {dt}
iterations = {iterations}
precision = "float32"
backend = "{backend}"
[fluid]
spacing = {spacing}
[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.25, 0.5, 0.075]
[physics]
gravity = [0.0, -9.81, 0.0]
relaxation = 0.01
[domain]
min = [0.0, 0.0, 0.0]
max = [1.0, 0.75, 0.075]
[output]
fps = {fps}
"""

#: option name -> the scene keys it sets (absent [simulation.solver]: plain Jacobi)
OPTIONS = {
    "jacobi": [],
    "sor1.2": ["simulation.solver.omega=1.2"],
    "sor1.5": ["simulation.solver.omega=1.5"],
    "avg": ["simulation.solver.average=true", "simulation.solver.omega=15.0"],
    "cheb": ["simulation.solver.chebyshev=true", "simulation.solver.delay=1"],
    "cheb_d2": ["simulation.solver.chebyshev=true", "simulation.solver.delay=2"],
    "cheb_g0.9": ["simulation.solver.chebyshev=true", "simulation.solver.omega=0.9"],
    "cheb_rho0.9": ["simulation.solver.chebyshev=true", "simulation.solver.rho=0.9"],
    "warm": ["simulation.solver.warm_start=true"],
    "cheb_warm": ["simulation.solver.chebyshev=true", "simulation.solver.warm_start=true"],
}
COLUMNS = ("resolution", "particles", "option", "iterations", "dt_mode", "steps", "sim_time",
           "ms_per_step", "ms_per_sim_s", "avg_density_error", "max_density_error",
           "last_avg_density_error", "energy_drift", "front_Z", "front_error", "mean_iterations",
           "solver_fallbacks", "device", "backend", "commit", "status")


def build(resolution: int, option: str, iterations: int, dt_mode: str, duration: float,
          frame_dt: float, backend: str, target: float | None) -> Simulation:
    dt = '"auto"' if dt_mode == "auto" else "0.001"
    text = SCENE.format(duration=duration, dt=dt, iterations=max(iterations, 0), backend=backend,
                        spacing=COLUMN / resolution, fps=1.0 / frame_dt)
    overrides = list(OPTIONS[option])
    if target is not None:
        overrides.append(f"simulation.max_density_error={target}")
    return Simulation(loads_scene(text, overrides=overrides))


def run_one(resolution, option, iterations, dt_mode, args) -> dict:
    sim = build(resolution, option, iterations, dt_mode, args.duration, args.frame_dt,
                args.backend, args.target)
    prm = sim.params
    m0 = sim.metrics()
    e0 = m0.kinetic_energy + m0.potential_energy
    errors, peaks, fronts, times, used, fallbacks = [], [], [], [], [], 0
    solver_s, steps = 0.0, 0
    x0, v0 = sim.state()
    sim.advance_frame()  # warm-up frame (kernel compilation, graph capture), not timed...
    sim.backend.synchronize()
    sim.mean_iterations()
    sim.backend.solver_fallbacks()
    # ...and the run restarts from the initial state, so that every run covers the same time
    sim.set_state(x0, v0, step=0, time=0.0)
    if prm.cfl is not None:
        sim.backend.set_time_step(prm.frame_dt)
    for _ in range(prm.n_frames):
        before = sim.step_count
        sim.backend.synchronize()
        start = time.perf_counter()
        sim.advance_frame()
        sim.backend.synchronize()
        solver_s += time.perf_counter() - start
        steps += sim.step_count - before
        m = sim.metrics()
        errors.append(m.avg_density_error)
        peaks.append(m.max_density_error)
        used.append(m.iterations)
        fallbacks += m.solver_fallbacks
        x, _ = sim.state()
        fronts.append(surge_front(x, prm.spacing) / COLUMN)
        times.append(sim.time)
        if not np.isfinite(m.kinetic_energy):
            break
    e1 = m.kinetic_energy + m.potential_energy
    T = np.asarray(times) * math.sqrt(2 * 9.81 / COLUMN)
    comparison = compare_martin_moyce(T, np.asarray(fronts))
    front_error = float(np.mean(np.abs(comparison.relative_error))) if len(comparison.T) else \
        float("nan")
    return dict(resolution=resolution, particles=sim.n_particles, option=option,
                iterations=iterations if args.target is None else f"target {args.target}",
                dt_mode=dt_mode, steps=steps, sim_time=sim.time,
                ms_per_step=1e3 * solver_s / max(steps, 1),
                ms_per_sim_s=1e3 * solver_s / max(sim.time, 1e-12),
                avg_density_error=float(np.mean(errors)), max_density_error=float(np.max(peaks)),
                last_avg_density_error=errors[-1], energy_drift=(e1 - e0) / abs(e0),
                front_Z=fronts[-1], front_error=front_error,
                mean_iterations=float(np.mean(used)), solver_fallbacks=fallbacks,
                device=sim.backend.device, backend=sim.backend_name, commit=args.commit,
                status="ok")


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="gpu", choices=("gpu", "cpu"))
    ap.add_argument("--resolutions", default="30,60,120", help="a / spacing, comma-separated")
    ap.add_argument("--iterations", default="1,2,3,4,6,8,12,16")
    ap.add_argument("--options", default="jacobi,cheb,warm,cheb_warm")
    ap.add_argument("--dt-modes", default="fixed,auto")
    ap.add_argument("--duration", type=float, default=0.41, help="simulated seconds per run")
    ap.add_argument("--duration-at", default="", help="per resolution, e.g. 120:0.2")
    ap.add_argument("--iterations-at", default="", help="per resolution, e.g. 120:1,2,4,8")
    ap.add_argument("--frame-dt", type=float, default=0.02, help="simulated s between frames")
    ap.add_argument("--target", type=float, default=None,
                    help="adaptive solve: simulation.max_density_error in %% (iterations = cap)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--budget-s", type=float, default=None,
                    help="stop starting new runs after this many wall seconds")
    args = ap.parse_args(argv)
    try:
        args.commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                     text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        args.commit = ""
    args.out.mkdir(parents=True, exist_ok=True)
    table = args.out / ("solver_trade.csv" if args.target is None else "solver_adaptive.csv")
    done = set()
    if table.exists():
        with table.open() as f:
            done = {(r["resolution"], r["option"], r["iterations"], r["dt_mode"])
                    for r in csv.DictReader(f)}
    durations = {int(k): float(v) for k, v in
                 (item.split(":") for item in args.duration_at.split(";") if item)}
    iteration_sets = {int(k): _ints(v) for k, v in
                      (item.split(":") for item in args.iterations_at.split(";") if item)}
    began = time.perf_counter()
    new = not table.exists()
    grid = [(resolution, dt_mode, its, option)
            for dt_mode in args.dt_modes.split(",")
            for resolution in _ints(args.resolutions)
            for its in iteration_sets.get(resolution, _ints(args.iterations))
            for option in args.options.split(",")]
    with table.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        if new:
            writer.writeheader()
        for resolution, dt_mode, its, option in grid:
            label = its if args.target is None else f"target {args.target}"
            if (str(resolution), option, str(label), dt_mode) in done:
                continue
            if args.budget_s and time.perf_counter() - began > args.budget_s:
                print(f"budget of {args.budget_s:g} s spent: the remaining runs are skipped",
                      flush=True)
                break
            run_args = argparse.Namespace(**{**vars(args),
                                             "duration": durations.get(resolution,
                                                                       args.duration)})
            try:
                row = run_one(resolution, option, its, dt_mode, run_args)
            except Exception as exc:  # one failed run is a row, not the end of the sweep
                row = dict(resolution=resolution, option=option, iterations=label,
                           dt_mode=dt_mode, status=f"failed: {type(exc).__name__}: {exc}"[:300])
            writer.writerow(row)
            f.flush()
            print(json.dumps(row), flush=True)
            done.add((str(resolution), option, str(label), dt_mode))
    with table.open() as f:
        rows = list(csv.DictReader(f))
    info = {"machine": platform.node(), "python": sys.version.split()[0], "rows": rows}
    table.with_suffix(".json").write_text(json.dumps(info, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
