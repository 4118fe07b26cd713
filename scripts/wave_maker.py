"""The piston wave maker against Biesel's transfer function, at several k d (docs/accuracy.md).

    python scripts/wave_maker.py [--backend cpu|gpu] [--spacing 0.0125] [--kd 0.6,1.0,1.6]
                                 [--out table.md]

Each k d runs a flume 0.15 m deep and at least 4 m long (pbfcli.wave_maker.simulate_piston)
with a piston whose stroke makes waves of steepness H/L = 0.01 by the theory, and prints a
Markdown table of the wave height the piston made (fitted along eight gauges with the fluid's
damping) against H = S 2 (cosh 2kd - 1) / (sinh 2kd + 2kd). On a 2-core CPU at spacing
0.0125 m (12 particles over the depth) the three cases take a few minutes; on a GPU use
--spacing 0.004 (about 40 over the depth).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

from pbfcli.wave_maker import simulate_piston, table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="cpu", choices=("cpu", "gpu", "numpy", "auto"))
    parser.add_argument("--spacing", type=float, default=0.0125)
    parser.add_argument("--depth", type=float, default=0.15)
    parser.add_argument("--length", type=float, default=None,
                        help="flume length (m); default: 4 m, longer where the farthest gauge "
                             "needs it (pbfcli.wave_maker.flume_length)")
    parser.add_argument("--kd", default="0.6,1.0,1.6")
    parser.add_argument("--iterations", type=int, default=4, help="solver iterations per step")
    parser.add_argument("--cfl", type=float, default=0.25,
                        help="time step as a fraction of spacing / sqrt(g depth)")
    parser.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args(argv)
    results = []
    for kd in (float(x) for x in args.kd.split(",")):
        t0 = time.perf_counter()
        result = simulate_piston(kd, depth=args.depth, spacing=args.spacing,
                                 length=args.length, backend=args.backend,
                                 iterations=args.iterations, cfl=args.cfl)
        results.append(result)
        along = ", ".join(f"{1e3 * h:.2f} mm at {x:.2f} m"
                          for x, h in zip(result.gauges, result.gauge_heights))
        print(f"k d = {kd:g}: H0 = {1e3 * result.generated:.2f} mm against "
              f"{1e3 * result.theory:.2f} mm ({100 * result.error:+.1f} %), "
              f"{100 * result.loss_per_wavelength:.0f} % lost per wavelength ({along}), "
              f"{time.perf_counter() - t0:.0f} s",
              file=sys.stderr, flush=True)
    header = (f"Piston wave maker, backend {args.backend} ({platform.node()}), spacing "
              f"{args.spacing} m ({args.depth / args.spacing:.0f} particles over the depth "
              f"{args.depth} m), flume {f'{args.length} m' if args.length else 'of flume_length'}, "
              f"{args.iterations} iterations, CFL {args.cfl}\n")
    text = table(results, header)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
