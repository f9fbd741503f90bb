"""One scene of the stability grid at every node count: does its result survive refinement?

The stability grid (benchmarks/stability.py) solves cylinder kbar = 50, taubar = 10
(gamma 0.1, nu 0.5, length 1) at 128 nodes, where fd2 converges and the spline reports a
torn element. Whether a discretisation "holds" a scene means something only if the answer
stays when the nodes are refined, so this script solves the scene with fd2 and the spline
at a ladder of node counts, each from its own default start, and records the status, the
energy, the iterations and the largest stretch of the reported field against the convex
limit Lam = sqrt(5/3) of eq.23a's stretching energy.

Writes benchmarks/results/beyond_range.md and beyond_range.csv.

Run:  python benchmarks/beyond_range.py [--quick]
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from elasticurve import surfaces  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
CONVEX_STRETCH = math.sqrt(5.0 / 3.0)
LADDERS = {"fd2": (64, 96, 128, 160, 192, 256, 384, 512), "spline": (32, 48, 64, 96, 128, 192, 256)}
QUICK_LADDERS = {"fd2": (64, 128, 256), "spline": (64, 128)}


def scene():
    kappa, tau = 50.0, 10.0
    return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=kappa, tau=tau), ec.Rod(gamma=0.1, nu=0.5),
                    heading=math.atan2(kappa, tau))


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="three fd2 and two spline node counts")
    args = parser.parse_args(argv)
    ladders = QUICK_LADDERS if args.quick else LADDERS
    rows = []
    for discretisation, counts in ladders.items():
        for nodes in counts:
            sol = ec.solve(scene(), nodes=nodes, discretisation=discretisation, warn=False)
            stretch = np.asarray(sol.stretch)
            row = dict(discretisation=discretisation, nodes=nodes, status=int(sol.status),
                       converged=bool(sol.converged), iterations=int(sol.iterations), energy=float(sol.energy),
                       stretch_max=float(np.max(stretch)), message=sol.message)
            rows.append(row)
            print(f"{discretisation} {nodes}: status {row['status']} it {row['iterations']} "
                  f"E {row['energy']:.6f} max stretch {row['stretch_max']:.4f}", flush=True)
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "beyond_range.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    write_markdown(rows)


def write_markdown(rows):
    lines = [f"# Cylinder kbar = 50, taubar = 10 (gamma 0.1, nu 0.5, L 1) at every node count; run "
             f"{time.strftime('%Y-%m-%d %H:%M')}", "",
             f"Each solve from its own default start. Convex limit of eq.23a's stretching energy: "
             f"Lam = sqrt(5/3) = {CONVEX_STRETCH:.4f}; status 9 is a torn element.", "",
             "| discretisation | N | status | iterations | energy | largest stretch (node field) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['discretisation']} | {r['nodes']} | {r['status']}"
                     f"{' (converged)' if r['converged'] else ''} | {r['iterations']} | {r['energy']:.6f} "
                     f"| {r['stretch_max']:.4f} |")
    lines.append("")
    for discretisation in dict.fromkeys(r["discretisation"] for r in rows):
        own = [r for r in rows if r["discretisation"] == discretisation]
        held = [r["nodes"] for r in own if r["converged"]]
        lines.append(f"- {discretisation}: converged at {len(held)} of {len(own)} node counts "
                     f"({', '.join(map(str, held)) or 'none'}).")
    with open(os.path.join(RESULTS, "beyond_range.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines[-2:]))


if __name__ == "__main__":
    main()
