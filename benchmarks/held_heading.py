"""Holding the tether heading on umbilic surfaces: what it changes, and what it costs.

On a sphere or a plane rotating a rod about its tether is a symmetry of eq.23a. The spline's
and Chebyshev's discrete energies break it below the Hessian's rounding, and Newton used to
slide along it to the iteration limit; now they hold the start's heading
(`_objective.HOLD_HEADING`, `Objective.holds_heading`). Two tables:

* held against free: every sphere and plane rod of random_scenes.py (seeds 1 and 2) and the
  test suite's sphere rod (kbar 1.2, taubar 0.1, tether (0.5, 0), heading 1), each solved from
  the default start by the spline at 64 nodes and Chebyshev at 24, with the heading held and
  free (the free runs in a process of their own, with a cache directory of their own: the
  program store keys on the source, not on module constants set at run time); status,
  iterations, and the distance from the held Chebyshev solve at 40 nodes (rotation
  invariant: the same E* at every orientation to 11 digits).
* the held orientation's convergence: the spline at 32-256 nodes on three sphere rods against
  that reference, and the observed orders.

Writes benchmarks/results/held_heading.md (and .csv).
Run:  python benchmarks/held_heading.py
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from elasticurve import _objective, surfaces  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import random_scenes  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
SEEDS = ((1, 20), (2, 25))  # as random_scenes.py
RUNS = (("spline", 64), ("chebyshev", 24))
REFERENCE = ("chebyshev", 40)
ORDER_SCENES = ("1/7", "2/6", "2/22")
ORDER_NODES = (32, 64, 128, 256)


def scenes():
    """(label, scene) of every umbilic rod: the random sphere and plane rods, and the suite's."""
    out = [(f"{seed}/{index} {kind}", scene) for seed, index, kind, scene in random_scenes.drawn(SEEDS)
           if kind in ("sphere", "plane")]
    out.append(("suite sphere", ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.2, tau=0.1),
                                         ec.Rod(gamma=0.1, nu=0.5), tether=(0.5, 0.0), heading=1.0)))
    return out


def solve_all(held):
    """Rows of RUNS on every scene, with the heading held or free (this process)."""
    _objective.HOLD_HEADING = held
    rows = []
    for label, scene in scenes():
        for name, nodes in RUNS:
            start = time.perf_counter()
            sol = ec.solve(scene, nodes=nodes, discretisation=name, warn=False)
            rows.append(dict(scene=label, discretisation=name, nodes=nodes, held=held, status=int(sol.status),
                             iterations=int(sol.iterations), energy=float(sol.energy),
                             min_eigenvalue=float(sol.min_eigenvalue), seconds=time.perf_counter() - start))
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def references():
    """{scene label: the held Chebyshev energy at REFERENCE nodes, or nan if it did not converge}."""
    out = {}
    for label, scene in scenes():
        sol = ec.solve(scene, nodes=REFERENCE[1], discretisation=REFERENCE[0], warn=False)
        out[label] = float(sol.energy) if int(sol.status) == 0 else float("nan")
    return out


def orders(reference):
    rows = []
    for label, scene in scenes():
        if label.split()[0] not in ORDER_SCENES:
            continue
        for nodes in ORDER_NODES:
            sol = ec.solve(scene, nodes=nodes, discretisation="spline", warn=False)
            rows.append(dict(scene=label, nodes=nodes, status=int(sol.status), iterations=int(sol.iterations),
                             distance=abs(float(sol.energy) - reference[label]) / abs(reference[label]),
                             closest_to_pole=float(np.min(np.asarray(sol.u)))))
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def free_rows():
    """solve_all(held=False) in a child process with a cache directory of its own."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, ELASTICURVE_CACHE_DIR=cache)
        done = subprocess.run([sys.executable, os.path.abspath(__file__), "--free"], env=env, check=True,
                              stdout=subprocess.PIPE, text=True)
    return json.loads(done.stdout)


def write(solve_rows, order_rows, reference):
    os.makedirs(RESULTS, exist_ok=True)
    for row in solve_rows:
        row["distance"] = abs(row["energy"] - reference[row["scene"]]) / abs(reference[row["scene"]])
    with open(os.path.join(RESULTS, "held_heading.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(solve_rows[0]))
        writer.writeheader()
        writer.writerows(solve_rows)
    by = {(r["scene"], r["discretisation"], r["held"]): r for r in solve_rows}
    lines = [f"# The tether heading held or free on umbilic surfaces ({time.strftime('%Y-%m-%d %H:%M')}, 2-core CPU, "
             "Newton, default starts)", "",
             f"Distances are |E - E_ref| / E_ref, E_ref the held Chebyshev solve at {REFERENCE[1]} nodes "
             "(rotation invariant). Status 1: the iteration limit (200).", "",
             "| scene | spline 64 free: status / iterations / distance | spline 64 held | "
             "chebyshev 24 free | chebyshev 24 held |", "|---|---|---|---|---|"]

    def cell(row):
        return f"{row['status']} / {row['iterations']} / {row['distance']:.1e}"

    labels = list(dict.fromkeys(r["scene"] for r in solve_rows))
    for label in labels:
        lines.append(f"| {label} | " + " | ".join(cell(by[(label, name, held)]) for name, _ in RUNS
                                                for held in (False, True)) + " |")
    lines.append("")
    for name, nodes in RUNS:
        for held in (False, True):
            rows = [by[(label, name, held)] for label in labels]
            converged = sum(r["status"] == 0 for r in rows)
            lines.append(f"- {name} {nodes}, heading {'held' if held else 'free'}: {converged} of {len(rows)} "
                         f"converged, {sum(r['iterations'] for r in rows)} Newton iterations in all, "
                         f"distances {min(r['distance'] for r in rows):.1e} to {max(r['distance'] for r in rows):.1e}.")
    lines += ["", "## The held orientation's convergence (spline against the reference)", "",
              "| scene | nodes | status | iterations | distance | observed order | closest to the pole (u) |",
              "|---|---|---|---|---|---|---|"]
    previous = {}
    for row in order_rows:
        order = (f"{math.log2(previous[row['scene']] / row['distance']):.2f}" if row["scene"] in previous else "")
        previous[row["scene"]] = row["distance"]
        lines.append(f"| {row['scene']} | {row['nodes']} | {row['status']} | {row['iterations']} | "
                     f"{row['distance']:.2e} | {order} | {row['closest_to_pole']:.3f} |")
    with open(os.path.join(RESULTS, "held_heading.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--free", action="store_true", help="(internal) the free-heading solves, as JSON on stdout")
    args = parser.parse_args(argv)
    if args.free:
        print(json.dumps(solve_all(held=False)))
        return
    ec.enable_cache()
    held = solve_all(held=True)
    reference = references()
    order_rows = orders(reference)
    write(free_rows() + held, order_rows, reference)


if __name__ == "__main__":
    main()
