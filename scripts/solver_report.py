"""docs/accuracy.md's section on the solver options, from scripts/solver_trade.py's files.

Usage: python scripts/solver_report.py FOLDER [--docs docs] [--title "GPU, NVIDIA H100"]
       [--tag gpu] [--no-write]

FOLDER holds solver_trade.csv (and solver_adaptive.csv, if the adaptive runs were made).
Writes one Pareto plot per resolution, docs/accuracy_solver_<tag>_R<resolution>.png (cost in ms
per simulated second against the average density error over the run, one line per option through
its iteration counts, the frontier over all runs ringed), and puts the tables between
``<!-- solver-<tag>:begin -->`` and ``<!-- solver-<tag>:end -->`` in docs/accuracy.md (appended
at the end when the markers are absent); prints them too.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MARKERS = "osD^v<>p*hX"


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("status") == "ok"]
    for r in rows:
        for key in ("particles", "steps", "solver_fallbacks"):
            r[key] = int(float(r[key]))
        for key in ("ms_per_step", "ms_per_sim_s", "avg_density_error", "max_density_error",
                    "last_avg_density_error", "energy_drift", "front_Z", "front_error",
                    "mean_iterations", "sim_time"):
            r[key] = float(r[key]) if r[key] not in ("", "nan") else math.nan
        r["resolution"] = int(r["resolution"])
    return rows


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats on both cost and error."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    best, keep = math.inf, []
    for i in order:
        if points[i][1] < best:
            keep.append(i)
            best = points[i][1]
    return keep


def plot_resolution(rows: list[dict], resolution: int, out: Path, title: str) -> None:
    modes = sorted({r["dt_mode"] for r in rows})
    fig, axes = plt.subplots(1, len(modes), figsize=(6.2 * len(modes), 4.6), dpi=110,
                             squeeze=False)
    for ax, mode in zip(axes[0], modes):
        sub = [r for r in rows if r["dt_mode"] == mode]
        options = list(dict.fromkeys(r["option"] for r in sub))
        for k, option in enumerate(options):
            line = sorted((r for r in sub if r["option"] == option),
                          key=lambda r: int(r["iterations"]))
            ax.plot([r["ms_per_sim_s"] for r in line], [100 * r["avg_density_error"]
                                                        for r in line],
                    marker=MARKERS[k % len(MARKERS)], ms=4, label=option)
            for r in line:
                ax.annotate(r["iterations"], (r["ms_per_sim_s"], 100 * r["avg_density_error"]),
                            fontsize=6, xytext=(2, 2), textcoords="offset points")
        points = [(r["ms_per_sim_s"], 100 * r["avg_density_error"]) for r in sub]
        front = pareto(points)
        ax.scatter([points[i][0] for i in front], [points[i][1] for i in front], s=90,
                   facecolors="none", edgecolors="red", label="Pareto frontier")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("cost: ms of solver time per simulated second")
        ax.set_ylabel("average density error over the run (%)")
        n = sub[0]["particles"] if sub else 0
        ax.set_title(f"{title}: {n:,} particles (a/{resolution}), dt {mode}", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def iterations_to_reach(line: list[dict], target: float) -> float:
    """Iterations (interpolated in log error) at which an option's error falls to ``target``."""
    line = sorted(line, key=lambda r: int(r["iterations"]))
    for a, b in zip(line, line[1:]):
        ea, eb = a["avg_density_error"], b["avg_density_error"]
        if ea >= target >= eb and ea > 0 and eb > 0:
            if ea == eb:
                return float(a["iterations"])
            f = (math.log(ea) - math.log(target)) / (math.log(ea) - math.log(eb))
            return int(a["iterations"]) + f * (int(b["iterations"]) - int(a["iterations"]))
    if line and line[0]["avg_density_error"] <= target:
        return float(line[0]["iterations"])
    return math.nan


def tables(rows: list[dict], adaptive: list[dict]) -> str:
    out = []
    by_res = defaultdict(list)
    for r in rows:
        by_res[r["resolution"]].append(r)
    for resolution in sorted(by_res):
        sub = by_res[resolution]
        n = sub[0]["particles"]
        out.append(f"#### {n:,} particles (spacing a/{resolution}), "
                   f"{sub[0]['sim_time']:.2f} s simulated\n")
        out.append("| dt | option | iterations | ms/step | ms per simulated s | avg density error "
                   "| max density error | energy drift | front Z (end) | front error vs M&M "
                   "| fallbacks |")
        out.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in sorted(sub, key=lambda r: (r["dt_mode"], r["option"], int(r["iterations"]))):
            out.append(f"| {r['dt_mode']} | {r['option']} | {r['iterations']} | "
                       f"{r['ms_per_step']:.3f} | {r['ms_per_sim_s']:.1f} | "
                       f"{100 * r['avg_density_error']:.3f} % | "
                       f"{100 * r['max_density_error']:.1f} % | "
                       f"{100 * r['energy_drift']:+.1f} % | {r['front_Z']:.2f} | "
                       f"{100 * r['front_error']:.1f} % | {r['solver_fallbacks']} |")
        out.append("")
        for mode in sorted({r["dt_mode"] for r in sub}):
            plain4 = [r for r in sub if r["dt_mode"] == mode and r["option"] == "jacobi"
                      and int(r["iterations"]) == 4]
            if not plain4:
                continue
            target = plain4[0]["avg_density_error"]
            out.append(f"Iterations each option needs for the error of 4 plain iterations "
                       f"({100 * target:.3f} %), dt {mode}: " + ", ".join(
                           f"{option} {iterations_to_reach([r for r in sub if r['dt_mode'] == mode and r['option'] == option], target):.1f}"
                           for option in dict.fromkeys(r["option"] for r in sub)) + ".\n")
    if adaptive:
        out.append("#### The adaptive solve (`simulation.max_density_error`): error target → "
                   "cost\n")
        out.append("| particles | dt | option | target | iterations per step | ms/step | "
                   "ms per simulated s | avg density error | max density error | fallbacks |")
        out.append("| ---: | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in sorted(adaptive, key=lambda r: (r["particles"], r["dt_mode"], r["option"])):
            out.append(f"| {r['particles']:,} | {r['dt_mode']} | {r['option']} | "
                       f"{r['iterations'].replace('target ', '')} % | "
                       f"{r['mean_iterations']:.2f} | {r['ms_per_step']:.3f} | "
                       f"{r['ms_per_sim_s']:.1f} | {100 * r['avg_density_error']:.3f} % | "
                       f"{100 * r['max_density_error']:.1f} % | {r['solver_fallbacks']} |")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--docs", type=Path, default=REPO / "docs")
    ap.add_argument("--tag", default="gpu", help="names the figures and the markers")
    ap.add_argument("--title", default="GPU")
    ap.add_argument("--no-write", action="store_true", help="print only, leave docs/ as it is")
    args = ap.parse_args(argv)
    rows = read_rows(args.folder / "solver_trade.csv")
    adaptive = read_rows(args.folder / "solver_adaptive.csv")
    meta = [f"{len(rows)} runs"]
    if rows:
        meta.append(f"device: {rows[0]['device']}, commit {rows[0]['commit']}")
    figures = []
    for resolution in sorted({r["resolution"] for r in rows}):
        name = f"accuracy_solver_{args.tag}_R{resolution}.png"
        if not args.no_write:
            plot_resolution([r for r in rows if r["resolution"] == resolution], resolution,
                            args.docs / name, args.title)
        figures.append(f"![{args.title}, a/{resolution}: cost against average density error]"
                       f"({name})")
    text = "\n".join([f"<!-- solver-{args.tag}:begin -->",
                      f"Generated by `python scripts/solver_report.py {args.folder.name} "
                      f"--tag {args.tag}` ({'; '.join(meta)}).", "",
                      tables(rows, adaptive), *figures, f"<!-- solver-{args.tag}:end -->"])
    print(text)
    if not args.no_write:
        doc = args.docs / "accuracy.md"
        current = doc.read_text() if doc.exists() else ""
        block = re.compile(rf"<!-- solver-{re.escape(args.tag)}:begin -->.*?"
                           rf"<!-- solver-{re.escape(args.tag)}:end -->", re.S)
        if block.search(current):
            current = block.sub(lambda _: text, current)
        else:
            current = current.rstrip("\n") + "\n\n" + text + "\n"
        doc.write_text(current)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
