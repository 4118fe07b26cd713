"""``pbf bench``: ms per step of the shipped bench scene (configs/bench.toml) scaled to each particle count (docs/design.md §6, §8).

The scene's geometry is kept and ``fluid.spacing`` chosen so that the fluid block holds about the
asked count; where the spacing shrinks, ``dt`` shrinks with it so that the CFL number
(speed x dt / h) stays that of the scene as given. Per count: one warm-up interval (kernel compilation, graph capture, caches) that is
not timed, then ``steps`` timed steps in intervals of ``interval`` steps (one CUDA graph replay
each on the GPU, timed with CUDA events; a host clock around synchronous steps on the CPU). The
reported ms/step is the median over intervals of interval time / interval steps; the density
error is the average of rho/rho0 - 1 over compressed particles after the timed steps (metrics.py).
With ``repeat`` N, each count is timed N times over (a new simulation each time, and N runs
end to end): the table and the JSON give the median of the N figures, with their min and max.
"""

from __future__ import annotations

import math
import re
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from .errors import InputError
from .metrics import density_error

#: Per-frame times (one step, 4 iterations) that the 2021 CSC417 CUDA implementation by Qie & Su
#: reported on an RTX 3070 Ti, in ms (docs/design.md §8).
REFERENCE_MS = {2_000: 6.0, 12_000: 10.0, 27_000: 21.0, 80_000: 64.0}
REFERENCE_CARD = "RTX 3070 Ti (Qie & Su, CSC417 2021)"
_COUNT = re.compile(r"^\s*(\d[\d_]*(?:\.\d+)?)\s*([kmbg]?)\s*$", re.IGNORECASE)
#: a count's suffixes: thousand, million, billion (B or G)
COUNT_SUFFIXES = {"": 1, "k": 1e3, "m": 1e6, "b": 1e9, "g": 1e9}


@dataclass(frozen=True)
class BenchRow:
    """One line of the bench table."""

    particles: int
    ms_per_step: float
    steps_per_s: float
    avg_density_error: float
    backend: str
    precision: str
    card: str
    iterations: int
    timed_steps: int
    bytes_per_particle: float  # peak device (GPU) or 0 (CPU) memory per particle
    end_to_end_ms: float | None = None  # ms per step of `pbf run` with a frame every 10 steps
    host_bytes_per_particle: float | None = None  # this process's peak resident memory so far
    jit_seconds: float | None = None  # cpu backend: compiling (or loading from the cache) its loops
    jit_compiled: bool | None = None  # whether they were compiled rather than loaded
    repeats: int = 1  # times the count was timed: ms_per_step and end_to_end_ms are the medians
    ms_per_step_min: float | None = None
    ms_per_step_max: float | None = None
    end_to_end_ms_min: float | None = None
    end_to_end_ms_max: float | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def parse_counts(text: str) -> list[int]:
    """'2k,12k,1M,1B' -> [2000, 12000, 1000000, 1000000000]; k, M, B (or G) suffixes, digits
    grouped by underscores allowed, positive counts only."""
    counts = []
    for part in str(text).split(","):
        m = _COUNT.match(part)
        if not m or "_." in m.group(1) or m.group(1).endswith("_"):
            raise InputError(f"--counts {text!r}: {part.strip()!r} is not a count such as 80k, "
                             "1M or 1B (suffixes k, M, B or G)")
        value = float(m.group(1).replace("_", "")) * COUNT_SUFFIXES[m.group(2).lower()]
        if value < 1:
            raise InputError(f"--counts {text!r}: counts must be at least 1")
        counts.append(int(round(value)))
    return counts


def scaled_values(scene, count: int) -> dict:
    """The changes (:meth:`Scene.with_values`) that give the bench scene about ``count``
    particles: its spacing, and where that shrinks, its dt."""
    from .lattice import estimate_particle_count

    spacing = scene.get("fluid.spacing")
    current = estimate_particle_count(scene)
    # A lattice count is a step function of spacing: start from the volume ratio, refine by the
    # cube root of the miss, keep the closest spacing tried.
    s = spacing * (current / count) ** (1 / 3)
    best, best_miss = s, math.inf
    for _ in range(40):
        got = estimate_particle_count(scene.with_values({"fluid": {"spacing": s}}))
        miss = abs(got - count) / count
        if miss < best_miss:
            best, best_miss = s, miss
        if miss <= 0.01:
            break
        s *= (got / count) ** (1 / 3) * (1 + 0.003 * (1 if got > count else -1))
    changes = {"fluid": {"spacing": best}}
    if best < spacing:
        # Keep the scene's CFL number (speed x dt / h): the fall speed does not depend on the
        # resolution, so dt shrinks with the spacing. A fixed dt at 1M particles would move
        # particles about h per step, where PBF's density error runs away.
        changes["simulation"] = {"dt": scene.get("simulation.dt") * best / spacing}
    return changes


def scaled_scene(scene, count: int):
    """The bench scene with about ``count`` particles (:func:`scaled_values`)."""
    return scene.with_values(scaled_values(scene, count))


def bench_one(scene, backend: str, steps: int, interval: int,
              end_to_end: bool = False, repeat: int = 1) -> BenchRow:
    """Time one scene on one backend ("cpu", "numpy" or "gpu"), ``repeat`` times, each on a
    new simulation; with ``end_to_end``, also :func:`end_to_end_ms` as often. The row holds
    the medians, their min and max; the first timing's compile time."""
    timings = [_time_one(scene, backend, steps, interval) for _ in range(repeat)]
    first = timings[0]
    ms = [t["ms_per_step"] for t in timings]
    run = [end_to_end_ms(scene, backend, steps) for _ in range(repeat)] if end_to_end else None
    n = first["particles"]
    return BenchRow(particles=n, ms_per_step=statistics.median(ms),
                    steps_per_s=1e3 / statistics.median(ms),
                    avg_density_error=timings[-1]["avg_density_error"],
                    backend=first["backend"], precision=first["precision"], card=first["card"],
                    iterations=first["iterations"], timed_steps=first["timed_steps"],
                    bytes_per_particle=max(t["peak"] for t in timings) / max(1, n),
                    host_bytes_per_particle=peak_resident_bytes() / max(1, n),
                    end_to_end_ms=statistics.median(run) if run else None,
                    jit_seconds=first["jit_seconds"], jit_compiled=first["jit_compiled"],
                    repeats=repeat, ms_per_step_min=min(ms), ms_per_step_max=max(ms),
                    end_to_end_ms_min=min(run) if run else None,
                    end_to_end_ms_max=max(run) if run else None)


def _time_one(scene, backend: str, steps: int, interval: int) -> dict:
    """One timing of :func:`bench_one`: a new simulation, warmed up and timed."""
    from .simulation import Simulation

    sim = Simulation(scene, backend=backend)
    params = sim.params
    ms, peak, timed = time_steps(sim, steps, interval)
    avg_error, _ = density_error(sim.backend.frame_density(), params.rest_density)
    timing = dict(ms_per_step=ms, peak=peak, timed_steps=timed, avg_density_error=avg_error,
                  particles=sim.n_particles, backend=sim.backend_name, card=sim.backend.device,
                  precision=params.precision, iterations=params.iterations,
                  jit_seconds=getattr(sim.backend, "jit_seconds", None),
                  jit_compiled=getattr(sim.backend, "jit_compiled", None))
    name = sim.backend_name
    del sim  # its memory back to the pool before the next timing or the end-to-end run
    _release_gpu_memory(name)
    return timing


def peak_resident_bytes() -> int:
    """This process's peak resident host memory (bytes; Linux's ru_maxrss is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


#: steps between two frames of the end-to-end run (docs/design.md §8: what users run)
END_TO_END_FRAME_STEPS = 10


def end_to_end_ms(scene, backend: str, steps: int) -> float:
    """ms per step of ``pbf run``'s own path: the scene written to a trajectory (position,
    velocity and density) with a frame every 10 steps, frames and their metrics included."""
    import tempfile

    from .run import run_scene

    steps = max(steps, 10 * END_TO_END_FRAME_STEPS)
    dt = scene.get("simulation.dt")
    timed = scene.with_values({
        "simulation": {"steps": steps, "substeps": 1},
        "output": {"fps": 1.0 / (END_TO_END_FRAME_STEPS * dt),
                   "fields": ["position", "velocity", "density"]}})
    with tempfile.TemporaryDirectory(prefix="pbf-bench-") as folder:
        summary = run_scene(timed, Path(folder) / "bench.h5", backend=backend,
                            on_warning=lambda line: None)
    return summary.ms_per_step


def time_steps(sim, steps: int, interval: int) -> tuple[float, int, int]:
    """(median ms per step, peak GPU pool bytes, steps timed) of ``sim`` after a warm-up.

    GPU: CUDA events around ``advance(interval)`` (a CUDA-graph replay); CPU: wall clock."""
    interval = max(1, min(interval, steps))
    rounds = max(1, math.ceil(steps / interval))
    times: list[float] = []
    peak = 0
    if sim.backend_name == "gpu":
        device = sim.backend.dev
        sim.advance(interval)  # warm-up: compile, capture the graph, run it once
        sim.backend.synchronize()
        begin, end = device.event(), device.event()
        for _ in range(rounds):
            begin.record()
            sim.advance(interval)
            end.record()
            end.synchronize()
            times.append(device.elapsed_ms(begin, end) / interval)
        peak = device.pool_bytes()
    else:
        sim.advance(1)  # warm-up
        for _ in range(rounds):
            t0 = time.perf_counter()
            sim.advance(interval)
            times.append(1e3 * (time.perf_counter() - t0) / interval)
    return statistics.median(times), peak, rounds * interval


def run_bench(counts: list[int], backend: str = "auto", precision: str = "float32",
              iterations: int = 4, steps: int = 100, interval: int = 10,
              scene_path: str | Path | None = None, progress=None,
              end_to_end: bool = False, repeat: int = 1) -> list[BenchRow]:
    """The bench table: every count on every asked backend ("cpu", "numpy", "gpu", "both",
    "auto"), each timed ``repeat`` times (:func:`bench_one`)."""
    from .backends import resolve_backend_name
    from .scene import load_scene

    if steps < 1:
        raise InputError(f"--steps {steps}: at least 1")
    if repeat < 1:
        raise InputError(f"--repeat {repeat}: at least 1")
    base = load_scene(scene_path or "bench").with_values(
        {"simulation": {"precision": precision, "iterations": iterations}})
    names = ["cpu", "gpu"] if backend == "both" else [resolve_backend_name(backend)[0]]
    if "gpu" in names:
        resolve_backend_name("gpu")  # one clear line if there is none
    rows = []
    for count in counts:
        scene = scaled_scene(base, count)
        for name in names:
            row = bench_one(scene, name, steps, interval, end_to_end, repeat)
            rows.append(row)
            if progress:
                progress(row)
            _release_gpu_memory(name)
    return rows


def _release_gpu_memory(name: str) -> None:
    cupy = sys.modules.get("cupy")  # not imported: no CuPy pool to release
    if name == "gpu" and cupy is not None:
        import gc

        gc.collect()
        cupy.get_default_memory_pool().free_all_blocks()


HEADER = (f"{'particles':>10} {'ms/step':>9} {'steps/s':>9} {'density err':>11} "
          f"{'B/particle':>10} {'backend':>7} {'precision':>9}  card")
#: the header with the end-to-end columns (`pbf bench --end-to-end`)
HEADER_END_TO_END = (f"{'particles':>10} {'ms/step':>9} {'run ms/step':>11} {'run/bench':>9} "
                     f"{'steps/s':>9} {'density err':>11} {'B/particle':>10} {'backend':>7} "
                     f"{'precision':>9}  card")


#: the column of a repeated figure's min and max (`pbf bench --repeat N`)
SPREAD = f" {'min-max':>17}"


def table_header(end_to_end: bool = False, repeat: int = 1) -> str:
    """The table's header: HEADER or HEADER_END_TO_END, with the min-max columns of a figure
    timed ``repeat`` > 1 times."""
    header = HEADER_END_TO_END if end_to_end else HEADER
    if repeat > 1:
        header = header.replace("ms/step ", "ms/step" + SPREAD + " ", 1)
        if end_to_end:
            header = header.replace(" run ms/step", " run ms/step" + SPREAD, 1)
    return header


def _spread(low: float | None, high: float | None, repeats: int) -> str:
    return f" {f'{low:.3f}-{high:.3f}':>17}" if repeats > 1 else ""


def format_row(row: BenchRow) -> str:
    mem = f"{row.bytes_per_particle:10.0f}" if row.bytes_per_particle else f"{'-':>10}"
    run = ""
    if row.end_to_end_ms is not None:
        run = (f" {row.end_to_end_ms:11.3f}"
               f"{_spread(row.end_to_end_ms_min, row.end_to_end_ms_max, row.repeats)}"
               f" {row.end_to_end_ms / row.ms_per_step:8.2f}x")
    spread = _spread(row.ms_per_step_min, row.ms_per_step_max, row.repeats)
    return (f"{row.particles:>10,} {row.ms_per_step:9.3f}{spread}{run} {row.steps_per_s:9.1f} "
            f"{100 * row.avg_density_error:10.3f}% {mem} {row.backend:>7} {row.precision:>9}  "
            f"{row.card}")


def format_jit(rows: list[BenchRow]) -> str | None:
    """The cpu backend's compile time, in words (None when no row has one)."""
    timed = [r for r in rows if r.jit_seconds is not None]
    if not timed:
        return None
    compiled = [r.jit_seconds for r in timed if r.jit_compiled]
    loaded = [r.jit_seconds for r in timed if not r.jit_compiled]
    parts = []
    if compiled:
        parts.append(f"compiled in {sum(compiled):.1f} s (cached for the next run)")
    if loaded:
        parts.append(f"loaded from the cache in {sum(loaded):.2f} s")
    return "cpu backend JIT: " + ", ".join(parts) + " (before the warm-up, not timed)"


def format_reference() -> str:
    lines = [f"reference: {REFERENCE_CARD}, per frame (1 step, 4 iterations)"]
    lines += [f"{n:>10,} {ms:9.3f} {1e3 / ms:9.1f}" for n, ms in REFERENCE_MS.items()]
    return "\n".join(lines)
