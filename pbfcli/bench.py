"""``pbf bench``: ms per step of the shipped bench scene (configs/bench.toml) scaled to each particle count (docs/design.md §6, §8).

The scene's geometry is kept and ``fluid.spacing`` chosen so that the fluid block holds about the
asked count; where the spacing shrinks, ``dt`` shrinks with it so that the CFL number
(speed x dt / h) stays that of the scene as given. Per count: one warm-up interval (kernel compilation, graph capture, caches) that is
not timed, then ``steps`` timed steps in intervals of ``interval`` steps (one CUDA graph replay
each on the GPU, timed with CUDA events; a host clock around synchronous steps on the CPU). The
reported ms/step is the median over intervals of interval time / interval steps; the density
error is the average of rho/rho0 - 1 over compressed particles after the timed steps (metrics.py).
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
_COUNT = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kKmM]?)\s*$")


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

    def as_dict(self) -> dict:
        return asdict(self)


def parse_counts(text: str) -> list[int]:
    """'2k,12k,1M' -> [2000, 12000, 1000000]; k and M suffixes, positive counts only."""
    counts = []
    for part in str(text).split(","):
        m = _COUNT.match(part)
        if not m:
            raise InputError(f"--counts {text!r}: {part.strip()!r} is not a count such as 80k or 1M")
        value = float(m.group(1)) * {"": 1, "k": 1e3, "m": 1e6}[m.group(2).lower()]
        if value < 1:
            raise InputError(f"--counts {text!r}: counts must be at least 1")
        counts.append(int(round(value)))
    return counts


def scaled_overrides(scene, count: int) -> list[str]:
    """--set overrides giving the bench scene about ``count`` particles."""
    from .lattice import estimate_particle_count

    spacing = scene.get("fluid.spacing")
    current = estimate_particle_count(scene)
    # A lattice count is a step function of spacing: start from the volume ratio, refine by the
    # cube root of the miss, keep the closest spacing tried.
    s = spacing * (current / count) ** (1 / 3)
    best, best_miss = s, math.inf
    for _ in range(40):
        got = estimate_particle_count(scene_with(scene, [f"fluid.spacing={s!r}"]))
        miss = abs(got - count) / count
        if miss < best_miss:
            best, best_miss = s, miss
        if miss <= 0.01:
            break
        s *= (got / count) ** (1 / 3) * (1 + 0.003 * (1 if got > count else -1))
    overrides = [f"fluid.spacing={best!r}"]
    if best < spacing:
        # Keep the scene's CFL number (speed x dt / h): the fall speed does not depend on the
        # resolution, so dt shrinks with the spacing. A fixed dt at 1M particles would move
        # particles about h per step, where PBF's density error runs away.
        overrides.append(f"simulation.dt={scene.get('simulation.dt') * best / spacing!r}")
    return overrides


def scene_with(scene, overrides: list[str]):
    from .scene import load_scene

    return load_scene(scene.source, list(scene.overrides) + overrides)


def bench_one(scene, backend: str, steps: int, interval: int,
              end_to_end: bool = False) -> BenchRow:
    """Time one scene on one backend ("cpu", "numpy" or "gpu"); with ``end_to_end``, also
    :func:`end_to_end_ms`."""
    from .simulation import Simulation

    sim = Simulation(scene, backend=backend)
    params = sim.params
    ms, peak, timed = time_steps(sim, steps, interval)
    avg_error, _ = density_error(sim.backend.frame_density(), params.rest_density)
    n, name, card = sim.n_particles, sim.backend_name, sim.backend.device
    jit = getattr(sim.backend, "jit_seconds", None), getattr(sim.backend, "jit_compiled", None)
    host_peak = peak_resident_bytes()
    del sim  # its memory back to the pool before the end-to-end run
    return BenchRow(particles=n, ms_per_step=ms, steps_per_s=1e3 / ms,
                    avg_density_error=avg_error, backend=name,
                    precision=params.precision, card=card,
                    iterations=params.iterations, timed_steps=timed,
                    bytes_per_particle=peak / max(1, n),
                    host_bytes_per_particle=host_peak / max(1, n),
                    end_to_end_ms=end_to_end_ms(scene, backend, steps) if end_to_end else None,
                    jit_seconds=jit[0], jit_compiled=jit[1])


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
    overrides = [f"simulation.steps={steps}", "simulation.substeps=1",
                 f"output.fps={1.0 / (END_TO_END_FRAME_STEPS * dt)!r}",
                 'output.fields=["position", "velocity", "density"]']
    timed = scene_with(scene, overrides)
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
              end_to_end: bool = False) -> list[BenchRow]:
    """The bench table: every count on every asked backend ("cpu", "numpy", "gpu", "both",
    "auto")."""
    from .backends import resolve_backend_name
    from .scene import load_scene

    if steps < 1:
        raise InputError(f"--steps {steps}: at least 1")
    base = load_scene(scene_path or "bench", [f"simulation.precision={precision}",
                             f"simulation.iterations={iterations}"])
    names = ["cpu", "gpu"] if backend == "both" else [resolve_backend_name(backend)[0]]
    if "gpu" in names:
        resolve_backend_name("gpu")  # one clear line if there is none
    rows = []
    for count in counts:
        scene = scene_with(base, scaled_overrides(base, count))
        for name in names:
            row = bench_one(scene, name, steps, interval, end_to_end)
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


def format_row(row: BenchRow) -> str:
    mem = f"{row.bytes_per_particle:10.0f}" if row.bytes_per_particle else f"{'-':>10}"
    run = ""
    if row.end_to_end_ms is not None:
        run = f" {row.end_to_end_ms:11.3f} {row.end_to_end_ms / row.ms_per_step:8.2f}x"
    return (f"{row.particles:>10,} {row.ms_per_step:9.3f}{run} {row.steps_per_s:9.1f} "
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


def format_table(rows: list[BenchRow]) -> str:
    header = HEADER_END_TO_END if rows and rows[0].end_to_end_ms is not None else HEADER
    jit = format_jit(rows)
    return "\n".join([header, *(format_row(r) for r in rows), *([jit] if jit else []), "",
                      format_reference()])
