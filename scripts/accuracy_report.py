"""Figures and tables of docs/accuracy.md: the dam-break front against Martin & Moyce (1952) for
a few iteration counts, and the speed/accuracy trade of a finished `pbf sweep`.

Usage: python scripts/accuracy_report.py SWEEP_RESULTS_FOLDER [--spacing 0.03] [--backend cpu]
Writes docs/accuracy_front.png and docs/accuracy_pareto.png, prints the Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pbfcli.martin_moyce import MARTIN_MOYCE_T, MARTIN_MOYCE_Z, simulate_dam_break_front  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def front_figure(spacing: float, backend: str, iterations=(1, 2, 4, 8)) -> str:
    fig, ax = plt.subplots(figsize=(6.5, 4.2), dpi=120)
    ax.plot(MARTIN_MOYCE_T, MARTIN_MOYCE_Z, "ks", label="Martin & Moyce 1952 (a = 2.25 in)")
    lines = ["| iterations | " + " | ".join(f"T = {t:.2f}" for t in MARTIN_MOYCE_T[:5]) + " |",
             "| --- |" + " --- |" * 5]
    for its in iterations:
        c = simulate_dam_break_front(str(REPO / "configs/dam_break.toml"), [
            f"simulation.backend={backend}", f"fluid.spacing={spacing}",
            f"simulation.iterations={its}", "simulation.duration=0.55"])
        ax.plot(c.T, c.Z_sim, "o-", ms=3, label=f"pbf, {its} iteration(s)")
        errors = [f"{100 * e:+.1f} %" for e in c.relative_error[:5]]
        lines.append(f"| {its} | " + " | ".join(errors + [""] * (5 - len(errors))) + " |")
    ax.set_xlabel("T = t sqrt(2g/a)")
    ax.set_ylabel("Z = x / a")
    ax.set_title(f"Dam-break surge front, spacing {spacing} m (a = 0.3 m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(REPO / "docs/accuracy_front.png")
    plt.close(fig)
    return "\n".join(lines)


def trade_table(folder: Path, figure: str = "accuracy_pareto.png") -> str:
    """The sweep's results as a markdown table; its Pareto plot is copied to docs/FIGURE."""
    rows = json.loads((folder / "results.json").read_text())
    out = ["| variant | ms/step | s per simulated s | position error (mm) | avg density error | energy error | "
           "front error (mm) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if r["status"] != "ok":
            out.append(f"| {r['variant']} | failed: {r['error']} | | | | | |")
            continue
        out.append(f"| {r['variant'].replace('simulation.', '')} | {r['ms_per_step']:.2f} | "
                   f"{r['s_per_simulated_s']:.2f} | "
                   f"{1e3 * r['position_error']:.1f} | {100 * r['density_error']:.2f} % | "
                   f"{100 * r['energy_error']:.2f} % | {1e3 * r['front_error']:.1f} |")
    if (folder / "pareto.png").exists():
        shutil.copy(folder / "pareto.png", REPO / "docs" / figure)
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("sweep_folder", type=Path)
    parser.add_argument("--spacing", type=float, default=0.03)
    parser.add_argument("--backend", default="cpu")
    parser.add_argument("--figure", default="accuracy_pareto.png",
                        help="name under docs/ for the sweep's Pareto plot")
    parser.add_argument("--table-only", action="store_true", help="skip the front comparison")
    args = parser.parse_args()
    print(trade_table(args.sweep_folder, args.figure))
    if args.table_only:
        return
    print()
    print(front_figure(args.spacing, args.backend))


if __name__ == "__main__":
    main()
