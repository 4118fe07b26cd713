"""``pbf bench``: ms per step of configs/bench.toml scaled to each particle count (DESIGN §6, §8).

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
#: reported on an RTX 3070 Ti, in ms (DESIGN §8).
REFERENCE_MS = {2_000: 6.0, 12_000: 10.0, 27_000: 21.0, 80_000: 64.0}
REFERENCE_CARD = "RTX 3070 Ti (Qie & Su, CSC417 2021)"
DEFAULT_COUNTS = "2k,12k,27k,80k"
DEFAULT_SCENE = Path(__file__).resolve().parent.parent / "configs" / "bench.toml"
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
    from .emitters import estimate_particle_count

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
        # resolution, so dt shrinks with the spacing. A fixed dt at 1M particles moves particles
        # about h per step, where PBF collapses (seen on an H200: 3800 % density error at 1M).
        overrides.append(f"simulation.dt={scene.get('simulation.dt') * best / spacing!r}")
    return overrides


def scene_with(scene, overrides: list[str]):
    from .scene import load_scene

    return load_scene(scene.source, list(scene.overrides) + overrides)


def bench_one(scene, backend: str, steps: int, interval: int) -> BenchRow:
    """Time one scene on one backend ("cpu" or "gpu")."""
    from .simulation import Simulation

    sim = Simulation(scene, backend=backend)
    params = sim.params
    ms, peak, timed = time_steps(sim, steps, interval)
    avg_error, _ = density_error(sim.backend.frame_density(), params.rest_density)
    return BenchRow(particles=sim.n_particles, ms_per_step=ms, steps_per_s=1e3 / ms,
                    avg_density_error=avg_error, backend=sim.backend_name,
                    precision=params.precision, card=sim.backend.device,
                    iterations=params.iterations, timed_steps=timed,
                    bytes_per_particle=peak / max(1, sim.n_particles))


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
              scene_path: str | Path | None = None, progress=None) -> list[BenchRow]:
    """The bench table: every count on every asked backend ("cpu", "gpu", "both", "auto")."""
    from .backends import resolve_backend_name
    from .scene import load_scene

    if steps < 1:
        raise InputError(f"--steps {steps}: at least 1")
    path = Path(scene_path) if scene_path else DEFAULT_SCENE
    if not path.is_file():
        raise InputError(f"bench scene {str(path)!r} not found; pass --scene")
    base = load_scene(path, [f"simulation.precision={precision}",
                             f"simulation.iterations={iterations}"])
    names = ["cpu", "gpu"] if backend == "both" else [resolve_backend_name(backend)[0]]
    if "gpu" in names:
        resolve_backend_name("gpu")  # one clear line if there is none
    rows = []
    for count in counts:
        scene = scene_with(base, scaled_overrides(base, count))
        for name in names:
            row = bench_one(scene, name, steps, interval)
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


def format_row(row: BenchRow) -> str:
    mem = f"{row.bytes_per_particle:10.0f}" if row.bytes_per_particle else f"{'-':>10}"
    return (f"{row.particles:>10,} {row.ms_per_step:9.3f} {row.steps_per_s:9.1f} "
            f"{100 * row.avg_density_error:10.3f}% {mem} {row.backend:>7} {row.precision:>9}  "
            f"{row.card}")


def format_reference() -> str:
    lines = [f"reference: {REFERENCE_CARD}, per frame (1 step, 4 iterations)"]
    lines += [f"{n:>10,} {ms:9.3f} {1e3 / ms:9.1f}" for n, ms in REFERENCE_MS.items()]
    return "\n".join(lines)


def format_table(rows: list[BenchRow]) -> str:
    return "\n".join([HEADER, *(format_row(r) for r in rows), "", format_reference()])
