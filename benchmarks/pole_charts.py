"""Whole spline and Chebyshev curves next to the poles of both polar charts (issue 15).

The spline and Chebyshev hold the whole curve in one chart (`_atlas.curve_chart`). A rod
that runs from near the z-axis pole towards the x-axis (the issue's sphere rod heading over
the pole ends 22 degrees from it) comes near a singular point of both polar charts of the
sphere, the ellipsoid and `surfaces.revolution`; those surfaces now have a third polar
chart, about the y-axis, for whole curves alone (`Chart(curves_only=True)`). This script
solves such rods with fd2 (64 and 128 nodes, and their Richardson value), the spline (32
and 64) and Chebyshev (16 and 24), and compares each energy with the closed form where
PHYSICS.md has one (the great circle) and else with fd2's Richardson value.

Writes benchmarks/results/pole_charts.md and .csv (or pole_charts_SUFFIX.*).
Run:  python benchmarks/pole_charts.py [--source DIR --suffix before]
      (--source: DIR's elasticurve, e.g. a worktree of the commit before the third chart)
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time
import warnings

if "--source" in sys.argv:  # measure another checkout's library (before it is imported)
    sys.path.insert(0, os.path.abspath(sys.argv[sys.argv.index("--source") + 1]))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import elasticurve as ec  # noqa: E402
from elasticurve import surfaces  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
RUNS = (("fd2", 64), ("fd2", 128), ("spline", 32), ("spline", 64), ("chebyshev", 16), ("chebyshev", 24))


def great_circle_energy(kbar, h):
    """PHYSICS.md: the extensible great-circle arc on the unit sphere (tau = 0)."""
    c = h**2 / 3.0
    x = (1.0 + c * kbar) / (1.0 + c * kbar**2)
    return (1.0 - x) ** 2 + c * (1.0 - kbar * x) ** 2


def _pear(c, e):
    return 1.0 + e * c**2 + 0.1 * e * c**3


def scenes():
    """(name, scene, closed-form energy or None)."""
    rod = ec.Rod(gamma=0.05)
    over = dict(tether=(0.05, 0.0), heading=math.pi)
    return [
        ("sphere, kbar 0.5, L 2, tether 0.05 from the pole, over it (the great circle)",
         ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=0.5, length=2.0), rod, **over),
         great_circle_energy(0.5, 0.1)),
        ("sphere, kbar 0.5, taubar 0.3, L 2, tether 0.05 from the pole, over it",
         ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=0.5, tau=0.3, length=2.0), rod, **over), None),
        ("sphere, kbar 0.5, L 2, tether 0.05 from the x-axis pole, towards the z-axis pole",
         ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=0.5, length=2.0), rod,
                  tether=(math.pi / 2 - 0.05, 0.0), heading=0.0), great_circle_energy(0.5, 0.1)),
        ("pear (revolution 1 + e c^2 + 0.1 e c^3, e 0.3), kbar 0.5, L 2, tether (0.05, 0), heading pi",
         ec.Scene(surfaces.revolution(_pear, {"e": 0.3}), ec.ReferenceCurve(kappa=0.5, length=2.0), rod, **over),
         None),
        ("ellipsoid (1.2, 1.0, 0.9), kbar 0.5, L 2, tether (0.05, 0), heading pi",
         ec.Scene(surfaces.ellipsoid(1.2, 1.0, 0.9), ec.ReferenceCurve(kappa=0.5, length=2.0), rod, **over), None),
    ]


def run():
    rows = []
    for name, scene, exact in scenes():
        solved = {}
        for disc, nodes in RUNS:
            began = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a failed solve says so in its status, kept in the table
                sol = ec.solve(scene, nodes=nodes, discretisation=disc)
            solved[(disc, nodes)] = sol
            rows.append(dict(scene=name, discretisation=disc, nodes=nodes, status=int(sol.status),
                             iterations=int(sol.iterations), energy=float(sol.energy),
                             first_call_s=time.perf_counter() - began))
            print(rows[-1], flush=True)
        coarse, fine = float(solved[("fd2", 64)].energy), float(solved[("fd2", 128)].energy)
        richardson = (4.0 * fine - coarse) / 3.0  # fd2's order 2
        reference = exact if exact is not None else richardson
        for row in rows:
            if row["scene"] == name:
                row["reference"] = "closed form" if exact is not None else "fd2 Richardson 64/128"
                row["reference_energy"] = reference
                row["relative_difference"] = abs(row["energy"] - reference) / abs(reference)
    return rows


def write(rows, stem):
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, stem + ".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"Library measured: {os.path.dirname(ec.__file__)}; run {time.strftime('%Y-%m-%d %H:%M')}, "
             "2-core CPU, float64, Newton, default starts. Relative difference: to the closed form (the great "
             "circle, PHYSICS.md) where there is one, else to fd2's Richardson value from 64 and 128 nodes "
             "(itself off by O(h^4)).", ""]
    for name in dict.fromkeys(row["scene"] for row in rows):
        lines += [f"## {name}", "", "| discretisation | nodes | status | iterations | energy | relative difference |",
                  "|---|---|---|---|---|---|"]
        for row in rows:
            if row["scene"] == name:
                lines.append(f"| {row['discretisation']} | {row['nodes']} | {row['status']} | {row['iterations']} | "
                             f"{row['energy']:.12e} | {row['relative_difference']:.1e} |")
        lines.append("")
    with open(os.path.join(RESULTS, stem + ".md"), "w") as f:
        f.write("\n".join(lines))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", help="measure DIR's elasticurve instead of this checkout's")
    parser.add_argument("--suffix", default="", help="write pole_charts_SUFFIX.{md,csv}")
    args = parser.parse_args(argv)
    ec.enable_cache()
    rows = run()
    write(rows, "pole_charts" + (f"_{args.suffix}" if args.suffix else ""))


if __name__ == "__main__":
    main()
