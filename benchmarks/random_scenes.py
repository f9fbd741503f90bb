"""Random scenes on the built-in surfaces: does every solve converge, and to what?

Each scene draws a built-in surface (cylinder, sphere, ellipsoid, torus, catenoid,
helicoid, hyperbolic paraboloid, plane) with random sizes, a tether away from the poles,
a heading, kbar in [-1.5, 1.5], taubar in [-0.6, 0.6], a length in [0.5, 3], gamma in
[0.02, 0.3], nu in [-0.3, 0.5], and one rod in five inextensible; it is solved from the
default start with fd2 at 64 and 128 nodes and with Chebyshev at 24. Per scene: each
solve's status and iterations, fd2's energy at 64 nodes, the largest H / K residual, and
Chebyshev's relative distance from fd2's Richardson value E_128 + (E_128 - E_64) / 3 (far
above fd2's discretisation error it means another branch, another local minimum). The
draws are those of numpy's default generator with the seed given, so a run is repeatable.

Writes benchmarks/results/random_scenes.md (and .csv).
Run:  python benchmarks/random_scenes.py [--seed 1 --scenes 20] [--seed 2 --scenes 25 ...]
"""

from __future__ import annotations

import argparse
import csv
import os

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
RUNS = (("fd2", 64), ("fd2", 128), ("chebyshev", 24))
TWO_PI = 2.0 * np.pi


def draw(rng):
    """(surface kind, scene) from the generator."""
    s = ec.surfaces
    kind = str(rng.choice(["cylinder", "sphere", "ellipsoid", "torus", "catenoid", "helicoid", "paraboloid",
                           "plane"]))
    if kind == "cylinder":
        surface, tether = s.cylinder(radius=rng.uniform(0.5, 2)), (rng.uniform(-1, 1), rng.uniform(0, TWO_PI))
    elif kind == "sphere":
        surface, tether = s.sphere(radius=rng.uniform(0.7, 2)), (rng.uniform(0.3, 2.8), rng.uniform(0, TWO_PI))
    elif kind == "ellipsoid":
        surface = s.ellipsoid(a=rng.uniform(0.7, 1.6), b=rng.uniform(0.7, 1.6), c=rng.uniform(0.7, 1.6))
        tether = (rng.uniform(0.3, 2.8), rng.uniform(0, TWO_PI))
    elif kind == "torus":
        surface, tether = s.torus(R=rng.uniform(1.5, 3), r=rng.uniform(0.4, 1)), (rng.uniform(0, TWO_PI),
                                                                                   rng.uniform(0, TWO_PI))
    elif kind == "catenoid":
        surface, tether = s.catenoid(c=rng.uniform(0.5, 2)), (rng.uniform(-1, 1), rng.uniform(0, TWO_PI))
    elif kind == "helicoid":
        surface, tether = s.helicoid(c=rng.uniform(0.5, 2)), (rng.uniform(-1, 1), rng.uniform(-1, 1))
    elif kind == "paraboloid":
        surface, tether = s.hyperbolic_paraboloid(c=rng.uniform(0.3, 1.5)), (rng.uniform(-0.5, 0.5),
                                                                            rng.uniform(-0.5, 0.5))
    else:
        surface, tether = s.plane(), (0.0, 0.0)
    extensible = bool(rng.uniform() < 0.8)
    reference = ec.ReferenceCurve(kappa=rng.uniform(-1.5, 1.5), tau=rng.uniform(-0.6, 0.6), length=rng.uniform(0.5, 3))
    rod = ec.Rod(gamma=rng.uniform(0.02, 0.3), nu=rng.uniform(-0.3, 0.5), extensible=extensible)
    return kind, ec.Scene(surface, reference, rod, tether=tuple(float(t) for t in tether),
                          heading=float(rng.uniform(0, TWO_PI)))


def drawn(seeds):
    """(seed, index, surface kind, scene) for every draw of each (seed, count) in turn: the
    scenes this script solves, for the scripts that solve them another way."""
    for seed, count in seeds:
        rng = np.random.default_rng(seed)
        for index in range(count):
            yield (seed, index, *draw(rng))


def run(seed, count):
    rows = []
    for _, index, kind, scene in drawn([(seed, count)]):
        solutions = {run: ec.solve(scene, nodes=run[1], discretisation=run[0], warn=False) for run in RUNS}
        e64, e128, e_cheb = (float(solutions[run].energy) for run in RUNS)
        richardson = e128 + (e128 - e64) / 3.0
        row = dict(seed=seed, index=index, surface=kind, extensible=bool(scene.rod.extensible),
                   kappa=float(scene.reference.kappa), tau=float(scene.reference.tau),
                   length=float(scene.reference.length), energy_fd2_64=e64,
                   residual=max(max(float(sol.h_residual), float(sol.k_residual)) for sol in solutions.values()),
                   chebyshev_distance=abs(e_cheb - richardson) / max(abs(richardson), 1e-300),
                   chebyshev_error_estimate=float(solutions[RUNS[2]].energy_error_estimate))
        for (disc, nodes), sol in solutions.items():
            row[f"status_{disc}_{nodes}"] = int(sol.status)
            row[f"iterations_{disc}_{nodes}"] = int(sol.iterations)
        print(f"  seed {seed} scene {index}: {kind}, statuses {[row[f'status_{d}_{n}'] for d, n in RUNS]}",
              flush=True)
        rows.append(row)
    return rows


def write(rows):
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "random_scenes.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    names = [f"{d} {n}" for d, n in RUNS]
    lines = ["# Random scenes on the built-in surfaces (2-core CPU, float64)", "",
             "| seed | scene | surface | extensible | kbar | taubar | length | status (" + " / ".join(names)
             + ") | iterations | E (fd2 64) | largest H / K residual | chebyshev's distance from fd2's Richardson "
             "value |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        statuses = " / ".join(str(r[f"status_{d}_{n}"]) for d, n in RUNS)
        iterations = " / ".join(str(r[f"iterations_{d}_{n}"]) for d, n in RUNS)
        lines.append(f"| {r['seed']} | {r['index']} | {r['surface']} | {r['extensible']} | {r['kappa']:+.2f} | "
                     f"{r['tau']:+.2f} | {r['length']:.2f} | {statuses} | {iterations} | {r['energy_fd2_64']:.6e} | "
                     f"{r['residual']:.1e} | {r['chebyshev_distance']:.1e} |")
    lines.append("")
    for disc, nodes in RUNS:
        failed = [r for r in rows if r[f"status_{disc}_{nodes}"] != 0]
        lines.append(f"- {disc} {nodes}: {len(rows) - len(failed)} of {len(rows)} converged"
                     + ("" if not failed else "; not: " + ", ".join(
                         f"seed {r['seed']} scene {r['index']} ({r['surface']}, status "
                         f"{r[f'status_{disc}_{nodes}']})" for r in failed)))
    with open(os.path.join(RESULTS, "random_scenes.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, action="append", help="generator seed (repeatable; default 1 and 2)")
    parser.add_argument("--scenes", type=int, action="append", help="scenes per seed (default 20 and 25)")
    args = parser.parse_args()
    seeds = args.seed or [1, 2]
    counts = args.scenes or ([20, 25] if args.seed is None else [20] * len(seeds))
    if len(counts) != len(seeds):
        parser.error("give --scenes once per --seed")
    ec.enable_cache()
    rows = []
    for seed, count in zip(seeds, counts, strict=True):
        rows += run(seed, count)
    write(rows)


if __name__ == "__main__":
    main()
