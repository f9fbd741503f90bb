"""Convergence studies on one branch: `ec.convergence_study` followed against each node
count solved from its own start.

Writes benchmarks/results/convergence_study.md, .csv and .png. Scenes: issue 15's torus rod
(kbar 1.5, taubar 0.2, gamma 0.05, nu 0.3, L 3, heading pi/4), where fd2's solves from
their own starts land on two minima, and the default scene (the cylinder helix 0.7 / 0.4),
with fd2 (16-512 nodes), the spline (8-256) and Chebyshev (6-24, the default scene only).
Each row is one solve: energy, status, iterations, solving time, the curve's change from
the previous node count, the observed order, and the study's Richardson estimate.

Run:  python benchmarks/convergence_study.py
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time

import elasticurve as ec

ec.use_fast_compilation()
ec.enable_cache()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from elasticurve import surfaces  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")

SCENES = {
    "torus rod (issue 15)": ec.Scene(surfaces.torus(), ec.ReferenceCurve(kappa=1.5, tau=0.2, length=3.0),
                                     ec.Rod(gamma=0.05, nu=0.3), heading=math.pi / 4),
    "default scene (cylinder helix 0.7/0.4)": ec.Scene(
        surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1, nu=0.5),
        tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4)),
}
STUDIES = [  # (scene, discretisation, node counts)
    ("torus rod (issue 15)", "fd2", (16, 32, 64, 128, 256, 512)),
    ("torus rod (issue 15)", "spline", (16, 32, 64, 128, 256)),
    ("default scene (cylinder helix 0.7/0.4)", "fd2", (16, 32, 64, 128, 256, 512)),
    ("default scene (cylinder helix 0.7/0.4)", "spline", (8, 16, 32, 64, 128, 256)),
    ("default scene (cylinder helix 0.7/0.4)", "chebyshev", (6, 8, 12, 16, 24)),
]


def run():
    rows, studies = [], []
    for scene_name, disc, nodes in STUDIES:
        for follow in (True, False):
            began = time.perf_counter()
            study = ec.convergence_study(SCENES[scene_name], nodes, discretisation=disc, follow=follow,
                                         progress=False, warn=False)
            wall = time.perf_counter() - began
            studies.append((scene_name, disc, follow, study, wall))
            print(study.summary(), f"\nwall {wall:.1f} s\n", flush=True)
            for k, n in enumerate(study.nodes):
                rows.append(dict(scene=scene_name, discretisation=disc,
                                 start="followed" if follow else "own", nodes=int(n),
                                 energy=float(study.energy[k]), status=int(study.status[k]),
                                 iterations=int(study.iterations[k]), solving_ms=1e3 * float(study.time[k]),
                                 curve_change=float(study.curve_change[k]), order=float(study.order[k]),
                                 estimate=study.extrapolated_energy, extrapolated=study.extrapolated,
                                 estimated_error=float(study.estimated_error[k])))
    return rows, studies


def write(rows, studies):
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "convergence_study.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"# Convergence studies, followed and from each node count's own start "
             f"({time.strftime('%Y-%m-%d %H:%M')}, 2-core CPU, float64, Newton)", ""]
    for scene_name, disc, follow, study, wall in studies:
        start = "followed (each solve from the last one's curve)" if follow else "each from its own start"
        lines += [f"## {scene_name}, {disc}, {start}: {wall:.1f} s in all", "",
                  "| nodes | energy | status | iterations | solving (ms) | curve change | order | estimated error |",
                  "|---|---|---|---|---|---|---|---|"]
        for k, n in enumerate(study.nodes):
            change = "" if math.isnan(study.curve_change[k]) else f"{study.curve_change[k]:.2e}"
            order = "" if math.isnan(study.order[k]) else f"{study.order[k]:.2f}"
            lines.append(f"| {int(n)} | {study.energy[k]:.12e} | {int(study.status[k])} | {int(study.iterations[k])} "
                         f"| {1e3 * study.time[k]:.1f} | {change} | {order} | {study.estimated_error[k]:.2e} |")
        how = "Richardson" if study.extrapolated else "not extrapolated: the finest solve"
        lines += ["", f"Estimate: {study.extrapolated_energy:.12e} ({how})."]
        lines += [f"- {note}" for note in study.notes]
        lines.append("")
    with open(os.path.join(RESULTS, "convergence_study.md"), "w") as f:
        f.write("\n".join(lines))
    plot(studies)


def plot(studies):
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, scene_name in zip(axes, SCENES, strict=True):
        for _, disc, follow, study, _ in (s for s in studies if s[0] == scene_name):
            style = "-o" if follow else ":x"
            ax.semilogx(study.nodes, study.energy, style, label=f"{disc}, {'followed' if follow else 'own start'}")
        counts = sorted({int(n) for s in studies if s[0] == scene_name for n in s[3].nodes})
        ax.set_xticks(counts, [str(n) for n in counts])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(scene_name, fontsize=10)
        ax.set_xlabel("nodes N")
        ax.set_ylabel("energy E/Sigma")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, "convergence_study.png"), dpi=110)


def main(argv=None):
    if argv and any(arg in ("-h", "--help") for arg in argv):
        print(__doc__)
        return
    rows, studies = run()
    write(rows, studies)


if __name__ == "__main__":
    main(sys.argv[1:])
