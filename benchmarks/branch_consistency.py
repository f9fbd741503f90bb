"""Do solves at different node counts land on one branch? Random scenes, fd2 at 32-256.

The scenes are those of random_scenes.py (its `draw`, seeds 1 and 2: 45 scenes on the
built-in surfaces). Each is run as `ec.convergence_study` at 32, 64, 128 and 256 nodes twice:
every node count from its own start (`follow=False`, as separate `ec.solve` calls) and
followed (each solve from the last one's curve, the default). A study counts as changing
branch where its notes say so: the curve's move and the energy's change between two node
counts both out of their trend (`_convergence`).

Writes benchmarks/results/branch_consistency.md and .csv.
Run:  python benchmarks/branch_consistency.py
"""

from __future__ import annotations

import csv
import os
import sys
import time

import elasticurve as ec

ec.use_fast_compilation()
ec.enable_cache()

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import random_scenes  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
NODES = (32, 64, 128, 256)
SEEDS = ((1, 20), (2, 25))  # as random_scenes.py


def run():
    rows = []
    for seed, index, kind, scene in random_scenes.drawn(SEEDS):
        for follow in (False, True):
            began = time.perf_counter()
            study = ec.convergence_study(scene, NODES, follow=follow, progress=False, warn=False)
            changed = [note for note in study.notes if "change of branch" in note]
            rows.append(dict(seed=seed, index=index, surface=kind, start="followed" if follow else "own",
                             changed_branch=bool(changed),
                             converged=int(np.sum(study.converged)),
                             iterations=int(np.sum(study.iterations)),
                             energies=" ".join(f"{e:.6e}" for e in study.energy),
                             statuses=" ".join(str(int(s)) for s in study.status),
                             curve_changes=" ".join(f"{c:.2e}" for c in study.curve_change[1:]),
                             seconds=time.perf_counter() - began))
            print(rows[-1], flush=True)
    return rows


def write(rows):
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "branch_consistency.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"# One branch across node counts? ({time.strftime('%Y-%m-%d %H:%M')}, 2-core CPU, fd2, Newton, "
             f"nodes {NODES})", ""]
    lines += ["| start | scenes | changing branch | with a solve not converged | Newton iterations, all solves |",
              "|---|---|---|---|---|"]
    for start in ("own", "followed"):
        mine = [r for r in rows if r["start"] == start]
        lines.append(f"| {start} | {len(mine)} | {sum(r['changed_branch'] for r in mine)} | "
                     f"{sum(r['converged'] < len(NODES) for r in mine)} | {sum(r['iterations'] for r in mine)} |")
    lines += ["", "Scenes where either study changes branch or has a solve that did not converge "
              "(energies at 32, 64, 128, 256 nodes; statuses; the curve's moves between them):", "",
              "| seed | scene | surface | start | energies | statuses | curve moves |", "|---|---|---|---|---|---|---|"]
    flagged = {(r["seed"], r["index"]) for r in rows if r["changed_branch"] or r["converged"] < len(NODES)}
    for r in rows:
        if (r["seed"], r["index"]) in flagged:
            lines.append(f"| {r['seed']} | {r['index']} | {r['surface']} | {r['start']} | {r['energies']} | "
                         f"{r['statuses']} | {r['curve_changes']} |")
    with open(os.path.join(RESULTS, "branch_consistency.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None):
    if argv and any(arg in ("-h", "--help") for arg in argv):
        print(__doc__)
        return
    write(run())


if __name__ == "__main__":
    main(sys.argv[1:])
