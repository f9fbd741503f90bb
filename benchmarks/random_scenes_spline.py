"""The spline on random_scenes.py's scenes: would it serve as the default?

The same 45 scenes (`random_scenes.draw`, seeds 1 and 2: 20 and 25 scenes), each solved
from the default start with fd2 and the spline at 64 nodes, and with Chebyshev at 32 nodes
as the reference where it converges. Per scene: statuses, iterations, energies, each
discretisation's relative distance from Chebyshev's energy, and the spline's smallest
scaled Hessian eigenvalue (at rounding level where a symmetry of the surface leaves a flat
direction, `Solution.slides_along_a_flat_direction`).

Writes benchmarks/results/random_scenes_spline.md (and .csv).
Run:  python benchmarks/random_scenes_spline.py
"""

from __future__ import annotations

import csv
import os
import sys
import time

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import random_scenes  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
SEEDS = ((1, 20), (2, 25))  # as random_scenes.py
RUNS = (("fd2", 64), ("spline", 64), ("chebyshev", 32))


def run():
    rows = []
    for seed, index, kind, scene in random_scenes.drawn(SEEDS):
        row = dict(seed=seed, index=index, surface=kind)
        for name, nodes in RUNS:
            sol = ec.solve(scene, nodes=nodes, discretisation=name, warn=False)
            row |= {f"{name}_status": int(sol.status), f"{name}_iterations": int(sol.iterations),
                    f"{name}_energy": float(sol.energy)}
            if name == "spline":
                row["spline_min_eigenvalue"] = float(sol.min_eigenvalue)
                row["spline_flat"] = bool(sol.slides_along_a_flat_direction)
        reference = row["chebyshev_energy"] if row["chebyshev_status"] == 0 else float("nan")
        for name in ("fd2", "spline"):
            row[f"{name}_distance"] = abs(row[f"{name}_energy"] - reference) / abs(reference)
        rows.append(row)
        print(row, flush=True)
    return rows


def write(rows):
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "random_scenes_spline.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"# fd2 and the spline at 64 nodes on random_scenes.py's scenes ({time.strftime('%Y-%m-%d %H:%M')}, "
             "2-core CPU, Newton, default starts; Chebyshev at 32 nodes as the reference)", "",
             "| seed | scene | surface | status fd2 / spline / chebyshev | iterations | |E - E_cheb| / E_cheb "
             "fd2 / spline | spline min eigenvalue |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['index']} | {r['surface']} | {r['fd2_status']} / {r['spline_status']} / "
                     f"{r['chebyshev_status']} | {r['fd2_iterations']} / {r['spline_iterations']} / "
                     f"{r['chebyshev_iterations']} | {r['fd2_distance']:.1e} / {r['spline_distance']:.1e} | "
                     f"{r['spline_min_eigenvalue']:.1e}{' (flat)' if r['spline_flat'] else ''} |")
    lines.append("")
    for name in ("fd2", "spline", "chebyshev"):
        converged = sum(r[f"{name}_status"] == 0 for r in rows)
        iterations = sum(r[f"{name}_iterations"] for r in rows)
        lines.append(f"- {name}: {converged} of {len(rows)} converged; {iterations} Newton iterations in all.")
    failed = [r for r in rows if r["spline_status"] != 0]
    lines.append("- the spline's failures: " + ", ".join(
        f"{r['surface']} {r['seed']}/{r['index']} (status {r['spline_status']}"
        f"{', flat direction' if r['spline_flat'] else ''})" for r in failed))
    both = [r for r in rows if r["spline_status"] == 0 and r["fd2_status"] == 0 and r["chebyshev_status"] == 0]
    closer = sum(r["spline_distance"] < r["fd2_distance"] for r in both)
    lines.append(f"- where all three converged ({len(both)} scenes), the spline is closer to Chebyshev than fd2 "
                 f"on {closer}; median distances fd2 {np.median([r['fd2_distance'] for r in both]):.1e}, "
                 f"spline {np.median([r['spline_distance'] for r in both]):.1e} (above 1e-2: another branch).")
    with open(os.path.join(RESULTS, "random_scenes_spline.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines[-5:]))


if __name__ == "__main__":
    write(run())
