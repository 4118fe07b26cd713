"""ms per step of the cpu backend (Numba) against the CUDA C kernels built for the host.

The CPU fast path could be the Numba copy of the kernels (pbfcli/backends/cpu_backend.py) or
the kernels themselves (kernels/*.cu) compiled for the host, as tests/host_device.py builds them
for the tests. This times, on one scene (default: the shipped dam break, float32, its own
iterations), at each thread count of ``--threads``:

- ``numba``: the cpu backend, NUMBA_NUM_THREADS threads;
- ``host``: the gpu backend on tests/host_device.py's HostDevice (g++ -O2, each grid split over
  std::threads);
- ``openmp``: the same, built with -O3 -march=native -fopenmp, each grid an OpenMP parallel-for.

The kernels walk the 27 cells around a particle in every iteration, as the GPU does; Numba's
loops visit a pair list built once a step (docs/design.md §8 weighs the two).

Every measurement is a process of its own. Each kind gets a cold cache folder (NUMBA_CACHE_DIR,
or TMPDIR where the host build keeps its libraries): its first process compiles (``first
start``: the Simulation's construction, compile included), the later ones load from that cache
(``cached start``). The timed steps follow a warm-up (two steps, then one untimed interval, which
also captures the gpu backend's graph); ms/step is the median and the minimum over ``--repeat``
intervals of ``--steps`` steps, pooled over ``--rounds`` passes of the whole plan (interleaved,
for a busy machine), with the process's CPU time per step beside them. Every process runs the
same steps from the same state, so the hash of the final positions shows which paths give the
same bits. The header gives the whole run's time.

Also counted: the lines of code (no blank lines, comments or docstrings) of each path.

    python scripts/host_kernels_bench.py [--threads 1,2,16] [--kinds numba,host,openmp]
        [--steps 10] [--repeat 5] [--rounds 1] [--scene dam_break] [--json PATH]

prints a Markdown table (and writes every row as JSON to ``--json``).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tokenize
from functools import partial
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: kind -> (backend name, HostDevice build or None for Numba, the backend's options)
KINDS = {"numba": ("cpu", None, {}), "host": ("gpu", "default", {}),
         "openmp": ("gpu", "openmp", {})}


# ---------------------------------------------------------------------------------- one run
def run_one(kind: str, threads: int, scene_name: str, steps: int, repeat: int) -> dict:
    """Build the scene's simulation on ``kind`` and time ``repeat`` intervals of ``steps``
    steps after the warm-up, in this process."""
    sys.path.append(str(REPO))  # tests/ importable; an installed pbfcli comes first
    from pbfcli import Simulation, load_scene

    backend, build, options = KINDS[kind]
    devices = contextlib.nullcontext()
    if build is not None:
        from pbfcli.backends import use_kernel_device
        from tests.host_device import HostDevice

        devices = use_kernel_device(partial(HostDevice, threads=threads, build=build))
    scene = load_scene(scene_name)
    t0 = time.perf_counter()
    with devices:  # the gpu backend takes its device when it is built
        sim = Simulation(scene, backend=backend, backend_options=options)
    start_s = time.perf_counter() - t0
    sim.advance(2)
    sim.advance(steps)  # untimed: the gpu backend captures this interval's graph
    intervals, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        sim.advance(steps)
        intervals.append(1e3 * (time.perf_counter() - t0) / steps)
        cpu.append(1e3 * (time.process_time() - c0) / steps)
    positions, _ = sim.state()
    return {"kind": kind, "threads": threads, "backend": sim.backend_name,
            "device": sim.backend.device, "particles": sim.n_particles,
            "precision": sim.params.precision, "iterations": sim.params.iterations,
            "start_s": start_s, "jit_s": getattr(sim.backend, "jit_seconds", None),
            "ms_per_step": intervals, "cpu_ms_per_step": cpu, "steps_run": sim.step_count,
            "positions_sha1": hashlib.sha1(positions.tobytes()).hexdigest()}


# ---------------------------------------------------------------------------------- the driver
def measure(kind: str, threads: int, cache: Path, args) -> dict:
    """One measurement in a process of its own, with the thread count and ``kind``'s cache
    folder in its environment."""
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads),
               PYTHONSAFEPATH="1")  # the installed pbfcli, not a checkout's on the path
    if kind == "numba":
        env["NUMBA_CACHE_DIR"] = str(cache)
    else:
        env["TMPDIR"] = str(cache)  # tests/host_device.py builds under tempfile.gettempdir()
    cold = not any(cache.iterdir())
    command = [sys.executable, __file__, "--one", kind, "--threads", str(threads),
               "--scene", args.scene, "--steps", str(args.steps), "--repeat", str(args.repeat)]
    proc = subprocess.run(command, env=env, capture_output=True, text=True)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        return {"kind": kind, "threads": threads,
                "error": " | ".join(tail) or f"exit {proc.returncode}"}
    return dict(json.loads(lines[-1]), cold_cache=cold)


def summarize(runs: list[dict]) -> dict:
    """The runs of one kind and thread count as one row: every interval of every run pooled."""
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return runs[-1]
    ms = [m for r in ok for m in r["ms_per_step"]]
    cpu = [m for r in ok for m in r["cpu_ms_per_step"]]
    cold = [r["start_s"] for r in ok if r["cold_cache"]]
    warm = [r["start_s"] for r in ok if not r["cold_cache"]]
    return {**{k: ok[0][k] for k in ("kind", "threads", "backend", "device", "particles",
                                     "precision", "iterations")},
            "runs": len(ok), "intervals": len(ms), "ms_median": statistics.median(ms),
            "ms_min": min(ms), "cpu_ms_median": statistics.median(cpu),
            "first_start_s": cold[0] if cold else None,
            "cached_start_s": statistics.median(warm) if warm else None,
            "positions_sha1": sorted({r["positions_sha1"] for r in ok}),
            "errors": [r["error"] for r in runs if "error" in r]}


def code_lines(path: Path) -> int:
    """Lines of ``path`` that hold code: not blank, not only a comment, not a docstring."""
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".py":
        lines: set[int] = set()
        previous = tokenize.NEWLINE
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            docstring = tok.type == tokenize.STRING and previous in (
                tokenize.NEWLINE, tokenize.NL, tokenize.INDENT, tokenize.DEDENT)
            if tok.type not in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT,
                                tokenize.DEDENT, tokenize.ENDMARKER) and not docstring:
                lines.update(range(tok.start[0], tok.end[0] + 1))
            if tok.type not in (tokenize.COMMENT, tokenize.NL):
                previous = tok.type
        return len(lines)
    count, in_block = 0, False
    for line in text.splitlines():
        s = line.strip()
        if in_block:
            in_block = "*/" not in s
            continue
        if s.startswith("/*"):
            in_block = "*/" not in s
            continue
        if s and not s.startswith("//"):
            count += 1
    return count


def line_counts() -> dict:
    """Code lines of each path's own files."""
    kernels = sorted((REPO / "kernels").glob("*.cu")) + [REPO / "kernels" / "common.cuh"]
    return {"cpu_backend.py": code_lines(REPO / "pbfcli" / "backends" / "cpu_backend.py"),
            "kernels/*.cu + common.cuh": sum(code_lines(p) for p in kernels),
            "tests/host_device.py": code_lines(REPO / "tests" / "host_device.py")}


def table(rows: list[dict]) -> str:
    """The summarized rows as Markdown."""
    out = ["| kind | threads | ms/step median | ms/step min | CPU ms/step median | first start s "
           "| cached start s | positions sha1 |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]

    def seconds(value):
        return "-" if value is None else f"{value:.2f}"

    for r in rows:
        if "ms_median" not in r:
            out.append(f"| {r['kind']} | {r['threads']} | failed: {r['error']} | | | | | |")
            continue
        out.append(f"| {r['kind']} | {r['threads']} | {r['ms_median']:.1f} | {r['ms_min']:.1f} | "
                   f"{r['cpu_ms_median']:.1f} | {seconds(r['first_start_s'])} | "
                   f"{seconds(r['cached_start_s'])} | "
                   f"{', '.join(h[:10] for h in r['positions_sha1'])} |")
    return "\n".join(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", default="1,2,16")
    parser.add_argument("--kinds", default=",".join(KINDS), help="of " + ", ".join(KINDS))
    parser.add_argument("--scene", default="dam_break", help="a shipped scene's name or a path")
    parser.add_argument("--steps", type=int, default=10, help="steps per timed interval")
    parser.add_argument("--repeat", type=int, default=5, help="timed intervals per run")
    parser.add_argument("--rounds", type=int, default=1,
                        help="times the whole plan runs, interleaved (for a busy machine)")
    parser.add_argument("--json", help="write the rows, every run and the line counts here")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    if args.one:  # a child: one measurement, one JSON line
        print(json.dumps(run_one(args.one, threads[0], args.scene, args.steps, args.repeat)))
        return 0
    kinds = [k for k in args.kinds.split(",") if k]
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown:
        parser.error(f"--kinds {','.join(unknown)}: one of {', '.join(KINDS)}")
    plan = [(kind, count) for kind in kinds for count in threads]
    runs: dict[tuple, list[dict]] = {key: [] for key in plan}
    caches = {kind: Path(tempfile.mkdtemp(prefix=f"pbf-bench-{kind}-")) for kind in kinds}
    began = time.perf_counter()
    try:
        for _ in range(args.rounds):
            for kind, count in plan:
                run = measure(kind, count, caches[kind], args)
                runs[kind, count].append(run)
                print(json.dumps({k: v for k, v in run.items()
                                  if k not in ("ms_per_step", "cpu_ms_per_step")}),
                      file=sys.stderr, flush=True)
    finally:
        for folder in caches.values():
            shutil.rmtree(folder, ignore_errors=True)
    rows = [summarize(runs[key]) for key in plan]
    lines = line_counts()
    sample = next((r for r in rows if "ms_median" in r), {})
    header = (f"host_kernels_bench.py on {platform.processor() or platform.machine()}, "
              f"{os.cpu_count()} cores (os.cpu_count), Python {platform.python_version()}; "
              f"scene {args.scene}: {sample.get('particles', 0):,} particles, "
              f"{sample.get('precision')}, {sample.get('iterations')} iterations; "
              f"{args.rounds} round(s) x {args.repeat} intervals x {args.steps} steps; "
              f"whole run {time.perf_counter() - began:.0f} s")
    counts = "\n".join(f"- {name}: {n}" for name, n in lines.items())
    text = (f"{header}\n\n{table(rows)}\n\nCPU ms/step: process CPU time of all threads "
            f"(spin-waits included). Code lines (no blanks, comments, docstrings):\n{counts}")
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"header": header, "rows": rows, "code_lines": lines,
             "runs": [run for key in plan for run in runs[key]]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
