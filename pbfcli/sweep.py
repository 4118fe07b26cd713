"""``pbf sweep``: a grid of knob values run as tasks on Dask, each measured against a reference.

A sweep file (TOML) names a base scene, base overrides, a grid of scene keys and values, and the
overrides that make the converged reference run (many iterations, small steps, float64)::

    scene = "../dam_break.toml"                # relative to the sweep file
    set = ["fluid.spacing=0.03", "simulation.duration=1.0"]
    [grid]
    "simulation.iterations" = [1, 2, 4, 8]
    "simulation.substeps" = [1, 2]
    [reference]
    set = ["simulation.iterations=40", "simulation.substeps=4", "simulation.precision=float64"]
    [output]
    folder = "dam_break_sweep"                 # relative to the current folder

A shipped sweep file is found by name (``pbf sweep dam_break``). Every variant runs as one task on Dask (an embedded cluster: one worker per GPU, each seeing only
its GPU through CUDA_VISIBLE_DEVICES, else one per core; or a running scheduler). Results are
written to ``results.csv`` and ``results.json`` as they arrive; a rerun skips the variants already
done; ``pareto.png`` plots time per step against error with the frontier marked.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import shutil
import subprocess
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .extras import require
from .files import write_beside

RESULT_COLUMNS = ("variant", "status", "backend", "device", "precision", "particles", "steps",
                  "ms_per_step", "s_per_simulated_s", "position_error", "density_error", "density_error_ref",
                  "energy_error", "front_error", "mean_iterations", "error")
DEFAULT_REFERENCE = ("simulation.iterations=40", "simulation.substeps=4",
                     "simulation.precision=float64")


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file: its ``set`` lists as written, its grid's values as TOML typed them."""

    source: Path
    scene: Path
    base: tuple[str, ...]
    grid: dict[str, list]
    reference: tuple[str, ...]
    folder: Path

    def variants(self) -> list[tuple[str, dict]]:
        """(label, changes) of every grid point, in grid order: the label its ``KEY=VALUE``
        pairs, the changes its typed values for :meth:`Scene.with_values`."""
        from .scene import format_value, nested_values

        keys = list(self.grid)
        out = []
        for values in itertools.product(*(self.grid[k] for k in keys)):
            label = ",".join(f"{k}={format_value(v)}" for k, v in zip(keys, values))
            out.append((label, nested_values(dict(zip(keys, values)))))
        return out

    def base_scene(self):
        """The base scene: the sweep's scene with its ``set`` list."""
        from .scene import load_scene

        return load_scene(self.scene, self.base)

    def reference_scene(self):
        """The converged reference: the base scene with the ``reference.set`` list."""
        from .scene import load_scene

        return load_scene(self.scene, self.base + self.reference)


def load_sweep(path: str | Path, output: str | Path | None = None) -> SweepSpec:
    """Read and check a sweep file (or a shipped one by name); errors are one line."""
    from .examples import scene_file

    path = scene_file(path, "sweep")
    try:
        doc = tomllib.loads(_guarded_text(path))
    except FileNotFoundError:
        raise InputError(f"sweep file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"sweep file {str(path)!r} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: malformed TOML: {exc}") from None
    except (ValueError, RecursionError) as exc:  # an integer too long, nesting too deep
        reason = "nested too deeply" if isinstance(exc, RecursionError) else \
            str(exc).split(";")[0]
        raise InputError(f"{path}: malformed TOML: {reason}") from None
    allowed = {"scene", "set", "grid", "reference", "output"}
    for key in doc:
        if key not in allowed:
            raise InputError(f"{path}: {key} = {doc[key]!r}: unknown key; allowed: "
                             + ", ".join(sorted(allowed)))
    if not isinstance(doc.get("scene"), str):
        raise InputError(f"{path}: scene = {doc.get('scene')!r}: required, the path of the base "
                         "scene (relative to the sweep file)")
    grid = doc.get("grid")
    if not isinstance(grid, dict) or not grid or not all(
            isinstance(v, list) and v for v in grid.values()):
        raise InputError(f"{path}: grid = {grid!r}: a table of scene keys, each with a non-empty "
                         "list of values")
    base = doc.get("set", [])
    ref = doc.get("reference", {}).get("set", list(DEFAULT_REFERENCE))
    for key, value in (("set", base), ("reference.set", ref)):
        if not isinstance(value, list) or not all(isinstance(s, str) for s in value):
            raise InputError(f"{path}: {key} = {value!r}: a list of \"KEY=VALUE\" strings")
    if output:
        folder = Path(output)
    else:
        from .run import inside_current_folder

        named = doc.get("output", {}).get("folder", f"{path.stem}_results")
        if not isinstance(named, str) or not named or "\0" in named:
            raise InputError(f"{path}: output.folder = {named!r}: a folder name")
        folder = inside_current_folder(Path(named), f"{path}: output.folder = {named!r}",
                                       "pass -o to write elsewhere")
    spec = SweepSpec(source=path, scene=(path.parent / doc["scene"]).resolve(),
                     base=tuple(base), grid=dict(grid), reference=tuple(ref), folder=folder)
    spec.base_scene()  # the base scene itself must be valid
    return spec


def _guarded_text(path: Path) -> str:
    """A sweep file's text, refused before parsing where a scene's would be (its size, its
    keys' depth: :mod:`pbfcli.scene_guard`)."""
    from .scene import MAX_SCENE_BYTES
    from .scene_guard import check_size, check_toml_keys

    if path.stat().st_size > MAX_SCENE_BYTES:
        raise InputError(f"sweep file {str(path)!r} is larger than {MAX_SCENE_BYTES:,} bytes")
    text = path.read_text(encoding="utf-8-sig")
    check_size(text, MAX_SCENE_BYTES, str(path))
    check_toml_keys(text, str(path))
    return text


def is_sweep_file(path: str | Path) -> bool:
    """Whether ``path`` (a file or a shipped name) is a sweep file rather than a scene."""
    from .examples import find_example

    path = Path(path)
    if not path.exists():
        return find_example(str(path), "sweep") is not None and \
            find_example(str(path)) is None
    if path.suffix != ".toml":
        return False
    try:
        doc = tomllib.loads(_guarded_text(path))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError, InputError):
        return False  # the scene loader says what is wrong with it
    return isinstance(doc.get("scene"), str) and "grid" in doc


def check_sweep(path: str | Path) -> SweepSpec:
    """Every scene a sweep would run (each variant and the reference) validates; else one line."""
    spec = load_sweep(path)
    base = spec.base_scene()
    for _, changes in spec.variants():
        base.with_values(changes)
    spec.reference_scene()
    return spec


# --------------------------------------------------------------------------- one run (a task)

def simulate(scene) -> dict:
    """Run one scene without writing a trajectory; per-frame state and timings (a Dask task)."""
    from .metrics import surge_front
    from .simulation import Simulation

    sim = Simulation(scene)
    frames, metrics = [], []

    def record():
        x, v = sim.state()
        m = sim.metrics(state=(x, v))
        frames.append(x.astype(np.float64))
        metrics.append(dict(m.as_dict(), front=surge_front(x, sim.params.spacing)))

    record()
    busy = 0.0
    for _ in range(sim.params.n_frames):
        sim.backend.synchronize()
        start = time.perf_counter()
        sim.advance_frame()
        sim.backend.synchronize()
        busy += time.perf_counter() - start
        record()
    return {"times": np.array([m["time"] for m in metrics]), "positions": frames,
            "metrics": metrics, "steps": sim.step_count,
            "ms_per_step": 1e3 * busy / max(1, sim.step_count),
            "s_per_simulated_s": busy / max(sim.time, 1e-300),
            "backend": sim.backend_name, "device": sim.backend.device,
            "precision": sim.params.precision, "particles": sim.n_particles}


def compare(run: dict, reference: dict) -> dict:
    """Errors of a run against the reference, over the frames both have at the same time."""
    ref_index = {round(t, 9): k for k, t in enumerate(reference["times"])}
    pairs = [(k, ref_index[round(t, 9)]) for k, t in enumerate(run["times"])
             if round(t, 9) in ref_index]
    if not pairs:
        raise ValueError("no frame of the run falls on a frame time of the reference")
    sq = [np.mean(np.sum((run["positions"][a] - reference["positions"][b]) ** 2, axis=1))
          for a, b in pairs]
    energy = [m["kinetic_energy"] + m["potential_energy"] for m in run["metrics"]]
    energy_ref = [m["kinetic_energy"] + m["potential_energy"] for m in reference["metrics"]]
    scale = abs(energy_ref[0]) or 1.0
    return {
        "position_error": float(np.sqrt(np.mean(sq))),
        "density_error": float(np.mean([m["avg_density_error"] for m in run["metrics"][1:]]
                                       or [0.0])),
        "density_error_ref": float(np.mean([m["avg_density_error"]
                                            for m in reference["metrics"][1:]] or [0.0])),
        "energy_error": float(np.mean([abs(energy[a] - energy_ref[b]) for a, b in pairs]) / scale),
        "front_error": float(np.max([abs(run["metrics"][a]["front"]
                                         - reference["metrics"][b]["front"]) for a, b in pairs])),
    }


def run_variant(base, label: str, changes: dict, reference: dict) -> dict:
    """One sweep variant as a Dask task: the base scene with the variant's changes, simulated
    and compared; a result row (never raises: a variant the scene refuses is a failed row)."""
    row = {"variant": label}
    try:
        run = simulate(base.with_values(changes))
        row.update(status="ok", backend=run["backend"], device=run["device"],
                   precision=run["precision"], particles=run["particles"], steps=run["steps"],
                   ms_per_step=run["ms_per_step"], s_per_simulated_s=run["s_per_simulated_s"],
                   mean_iterations=float(np.mean([m["iterations"] for m in run["metrics"][1:]]
                                                 or [0.0])),
                   **compare(run, reference), error="")
    except Exception as exc:  # a failed variant is reported; the sweep goes on
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        row.update(status="failed", error=f"{type(exc).__name__}: {message}")
    return row


# --------------------------------------------------------------------------- the sweep

def detect_gpus() -> list[int]:
    """GPU indices visible here (nvidia-smi; CUDA_VISIBLE_DEVICES respected), without CUDA init."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return [int(x) for x in visible.split(",") if x.strip().isdigit()]
    if not shutil.which("nvidia-smi"):
        return []
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return []
    return [k for k, line in enumerate(out.stdout.splitlines()) if line.startswith("GPU ")]


#: Workers log only critical events: a failed task is reported by the sweep itself, in one line
#: (Dask's own "Compute Failed" record would repeat it with a traceback).
WORKER_LOG_LEVEL = 50


def worker_specs(gpus: list[int] | None, workers: int | None) -> dict[str, dict]:
    """Dask worker specs: one single-threaded worker per GPU (seeing only it), else per core."""
    from distributed import Nanny

    if gpus:
        return {f"gpu{g}": {"cls": Nanny, "options": {
            "nthreads": 1, "silence_logs": WORKER_LOG_LEVEL,
            "env": {"CUDA_VISIBLE_DEVICES": str(g)}}}
            for g in gpus}
    count = workers or os.cpu_count() or 1
    return {f"cpu{k}": {"cls": Nanny, "options": {
        "nthreads": 1, "silence_logs": WORKER_LOG_LEVEL,
        "env": {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}}}
        for k in range(count)}


@dataclass
class SweepResult:
    folder: Path
    rows: list[dict] = field(default_factory=list)
    skipped: int = 0

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r.get("status") != "ok"]


def _write_results(folder: Path, rows: list[dict]) -> None:
    """Rewrite results.json and results.csv atomically (a reader never sees half a file)."""
    write_beside(folder / "results.json", lambda fh: fh.write(json.dumps(rows, indent=1)), "w")

    def table(fh):
        writer = csv.DictWriter(fh, fieldnames=RESULT_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)

    write_beside(folder / "results.csv", table, "w", newline="")


def _reference(client, spec: SweepSpec) -> dict:
    """The converged reference run, cached in the results folder (keyed by its overrides)."""
    cache = spec.folder / "reference.npz"
    key = json.dumps({"scene": str(spec.scene), "set": list(spec.base + spec.reference)})
    if cache.is_file() and not cache.is_symlink():
        try:
            with np.load(cache, allow_pickle=False) as data:
                if str(data["key"]) == key:
                    return {"times": data["times"], "positions": list(data["positions"]),
                            "metrics": json.loads(str(data["metrics"]))}
        except (OSError, ValueError, KeyError):
            pass  # not a cache of ours: the reference is run again, and the cache replaced
    ref = client.submit(simulate, spec.reference_scene(), pure=False).result()
    write_beside(cache, lambda fh: np.savez(fh, key=key, times=ref["times"],
                                            positions=np.stack(ref["positions"]),
                                            metrics=json.dumps(ref["metrics"])))
    return {k: ref[k] for k in ("times", "positions", "metrics")}


def _refuse_gpu_scenes_without_gpus(spec: SweepSpec) -> None:
    """One clear line before any worker starts, instead of every task failing on CPU workers."""
    from .backends import resolve_backend_name

    for scene in (spec.base_scene(), spec.reference_scene()):
        if scene.get("simulation.backend") == "gpu":
            resolve_backend_name("gpu")  # raises BackendUnavailable, with the reason


def run_sweep(path: str | Path, *, scheduler: str | None = None, workers: int | None = None,
              gpus: list[int] | None = None, output: str | Path | None = None,
              progress: bool = False) -> SweepResult:
    """Run every variant of a sweep file not already done; see the module docstring."""
    require("distributed", "pbf sweep")
    from distributed import Client, Scheduler, SpecCluster, as_completed

    spec = load_sweep(path, output)
    spec.folder.mkdir(parents=True, exist_ok=True)
    previous = []
    if (spec.folder / "results.json").exists():
        try:
            previous = json.loads((spec.folder / "results.json").read_text())
        except (OSError, json.JSONDecodeError):
            previous = []
    done = {r["variant"]: r for r in previous if r.get("status") == "ok"}
    result = SweepResult(folder=spec.folder, rows=list(done.values()))
    pending = [(label, changes) for label, changes in spec.variants() if label not in done]
    result.skipped = len(spec.variants()) - len(pending)
    if pending:
        cluster = None
        if scheduler:
            client = Client(scheduler)
        else:
            if gpus is None and not workers:
                gpus = detect_gpus()
            if not gpus:
                _refuse_gpu_scenes_without_gpus(spec)
            cluster = SpecCluster(
                scheduler={"cls": Scheduler, "options": {"dashboard_address": None}},
                workers=worker_specs(gpus, workers), silence_logs=40)
            client = Client(cluster)
        try:
            reference = client.scatter(_reference(client, spec), broadcast=True)
            base = spec.base_scene()
            futures = [client.submit(run_variant, base, label, changes, reference, pure=False)
                       for label, changes in pending]
            bar = None
            if progress:
                from tqdm import tqdm
                bar = tqdm(total=len(futures), unit="variant")
            for future in as_completed(futures):
                result.rows.append(future.result())
                order = {label: k for k, (label, _) in enumerate(spec.variants())}
                result.rows.sort(key=lambda r: order.get(r["variant"], len(order)))
                _write_results(spec.folder, result.rows)
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.close()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    _write_results(spec.folder, result.rows)
    pareto_plot(result.rows, spec.folder / "pareto.png")
    return result


#: The cost axis: wall time per simulated second, which compares variants of different dt and
#: substeps fairly (time per solver step alone would favour many cheap substeps).
COST = "s_per_simulated_s"


def pareto_front(rows: list[dict], error: str = "position_error") -> list[dict]:
    """Rows no other row beats in both cost (wall time per simulated second) and error."""
    ok = [r for r in rows if r.get("status") == "ok"]
    return [r for r in ok if not any(
        o[COST] <= r[COST] and o[error] <= r[error]
        and (o[COST] < r[COST] or o[error] < r[error]) for o in ok)]


def pareto_plot(rows: list[dict], path: Path, error: str = "position_error") -> Path | None:
    """Cost against error, every variant a point, the frontier a line (matplotlib)."""
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        return None
    matplotlib = require("matplotlib", "the sweep's Pareto plot")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    ax.scatter([r[COST] for r in ok], [max(r[error], 1e-12) for r in ok],
               color="tab:blue", zorder=3, label="variant")
    for r in ok:
        ax.annotate(r["variant"].replace("simulation.", ""), (r[COST], max(r[error],
                    1e-12)), fontsize=6, xytext=(3, 3), textcoords="offset points")
    front = sorted(pareto_front(ok, error), key=lambda r: r[COST])
    ax.plot([r[COST] for r in front], [max(r[error], 1e-12) for r in front],
            color="tab:red", marker="o", zorder=4, label="Pareto frontier")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time per simulated second (s)")
    ax.set_ylabel(f"{error.replace('_', ' ')} vs reference (m)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    write_beside(path, lambda fh: fig.savefig(fh, format=Path(path).suffix.lstrip(".") or "png"))
    plt.close(fig)
    return path
