"""Scenes the test suite does not hold: does every discretisation converge, and on one branch?

Twelve scenes on user and built-in surfaces (a monkey saddle, a Gaussian bump, the torus's
inner equator, a wide catenoid, the helicoid with a negative Poisson ratio, the built-in
ellipsoid, a sphere with kbar(s) and taubar(s), a rod wrapping a cylinder twelve lengths, a
thick planar rod, an inextensible rod on the hyperbolic paraboloid, a rectangular section, a
cone-like surface of revolution), each solved from the default start with fd2 at 64 and 128
nodes, the spline at 32 and 64 and Chebyshev at 24. Per row: status, iterations, energy,
the largest H / K residual, the stretch range and the smallest scaled Hessian eigenvalue;
per scene, fd2's Richardson value (E_128 + (E_128 - E_64) / 3) and each other result's
relative distance from it. A distance far above the discretisation error means another
branch (another local minimum), not an error: the rows say which.

Writes benchmarks/results/other_scenes.md and other_scenes.csv.
Run:  python benchmarks/other_scenes.py [--only NAME ...]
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
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
RUNS = (("fd2", 64), ("fd2", 128), ("spline", 32), ("spline", 64), ("chebyshev", 24))


def scenes():
    s = ec.surfaces
    return {
        "monkey saddle": ec.Scene(ec.Surface(lambda u, v: jnp.array([u, v, 0.3 * (u**3 - 3 * u * v**2)])),
                                  ec.ReferenceCurve(kappa=0.8, tau=0.2), ec.Rod(gamma=0.1),
                                  tether=(0.2, -0.1), heading=0.7),
        "gaussian bump": ec.Scene(ec.Surface(lambda u, v: jnp.array([u, v, 0.5 * jnp.exp(-(u**2 + v**2))])),
                                  ec.ReferenceCurve(kappa=1.0, tau=0.0, length=2.0), ec.Rod(gamma=0.05),
                                  tether=(-1.0, 0.3), heading=0.2),
        "torus, inner equator": ec.Scene(s.torus(R=2.0, r=1.0), ec.ReferenceCurve(kappa=0.6, tau=0.3, length=2.0),
                                         ec.Rod(gamma=0.1), tether=(math.pi, 0.0), heading=0.5),
        "catenoid c = 2": ec.Scene(s.catenoid(c=2.0), ec.ReferenceCurve(kappa=0.3, tau=0.1, length=3.0),
                                   ec.Rod(gamma=0.08, nu=0.3), tether=(0.0, 0.5), heading=1.2),
        "helicoid, nu = -0.5": ec.Scene(s.helicoid(), ec.ReferenceCurve(kappa=0.9, tau=-0.4),
                                        ec.Rod(gamma=0.1, nu=-0.5), tether=(0.5, 0.2), heading=2.0),
        "ellipsoid (1.5, 1, 0.7)": ec.Scene(s.ellipsoid(a=1.5, b=1.0, c=0.7),
                                            ec.ReferenceCurve(kappa=1.3, tau=0.2, length=2.5), ec.Rod(gamma=0.1),
                                            tether=(1.0, 0.4), heading=0.3),
        "sphere r = 2, kbar(s), taubar(s)": ec.Scene(
            s.sphere(radius=2.0), ec.ReferenceCurve(kappa=lambda t: 0.5 + 0.5 * t,
                                                    tau=lambda t: 0.2 * jnp.sin(3 * t), length=2.0),
            ec.Rod(gamma=0.1), tether=(1.2, 0.5), heading=0.8),
        "cylinder, 12 lengths": ec.Scene(s.cylinder(), ec.ReferenceCurve(kappa=0.9, tau=0.1, length=12.0),
                                         ec.Rod(gamma=0.02), tether=(0.0, 0.0), heading=math.atan2(0.9, 0.1)),
        "plane, thick rod": ec.Scene(s.plane(), ec.ReferenceCurve(kappa=2.0, tau=0.5), ec.Rod(gamma=0.4),
                                     tether=(0.0, 0.0), heading=0.0),
        "hyperbolic paraboloid, inextensible": ec.Scene(
            s.hyperbolic_paraboloid(c=0.7), ec.ReferenceCurve(kappa=1.1, tau=0.3),
            ec.Rod(gamma=0.1, extensible=False), tether=(0.1, 0.2), heading=0.4),
        "cylinder r = 0.5, rectangular section": ec.Scene(
            s.cylinder(radius=0.5), ec.ReferenceCurve(kappa=1.5, tau=0.6, length=2.0),
            ec.Rod(gamma_h=0.05, gamma_w=0.15), tether=(0.0, 0.0), heading=1.0),
        "revolution 1 + 0.3 c": ec.Scene(s.revolution(lambda c: 1.0 + 0.3 * c),
                                         ec.ReferenceCurve(kappa=0.7, tau=0.2, length=2.0), ec.Rod(gamma=0.1),
                                         tether=(1.0, 0.0), heading=0.6),
    }


def run(only):
    rows = []
    for name, scene in scenes().items():
        if only and name not in only:
            continue
        for discretisation, nodes in RUNS:
            began = time.perf_counter()
            sol = ec.solve(scene, nodes=nodes, discretisation=discretisation, warn=False)
            row = dict(scene=name, discretisation=discretisation, nodes=nodes, status=int(sol.status),
                       iterations=int(sol.iterations), energy=float(sol.energy),
                       residual=max(float(sol.h_residual), float(sol.k_residual)),
                       stretch_min=float(np.min(sol.stretch)), stretch_max=float(np.max(sol.stretch)),
                       min_eigenvalue=float(sol.min_eigenvalue), first_call_s=time.perf_counter() - began,
                       message=str(sol.message))
            print(f"  {name}, {discretisation} {nodes}: status {row['status']}, {row['iterations']} iterations, "
                  f"E {row['energy']:.10e}", flush=True)
            rows.append(row)
        mine = [r for r in rows if r["scene"] == name]
        e64, e128 = (next(r["energy"] for r in mine if (r["discretisation"], r["nodes"]) == ("fd2", n))
                     for n in (64, 128))
        richardson = e128 + (e128 - e64) / 3.0
        for r in mine:
            r["richardson"] = richardson
            r["distance"] = abs(r["energy"] - richardson) / abs(richardson)
    return rows


def write(rows):
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "other_scenes.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = ["# Scenes outside the test suite (2-core CPU, float64; first call includes compiling)", "",
             "| scene | discretisation, nodes | status | iterations | energy | relative distance from fd2's "
             "Richardson value | largest H / K residual | stretch range | min scaled eigenvalue | first call (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['discretisation']} {r['nodes']} | {r['status']} | {r['iterations']} | "
                     f"{r['energy']:.10e} | {r['distance']:.1e} | {r['residual']:.1e} | "
                     f"[{r['stretch_min']:.4f}, {r['stretch_max']:.4f}] | {r['min_eigenvalue']:.1e} | "
                     f"{r['first_call_s']:.1f} |")
    failed = [r for r in rows if r["status"] != 0]
    lines += ["", f"{len(rows) - len(failed)} of {len(rows)} solves converged."]
    lines += [f"- {r['scene']}, {r['discretisation']} {r['nodes']}: status {r['status']}, {r['message']}"
              for r in failed]
    with open(os.path.join(RESULTS, "other_scenes.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--only", nargs="*", default=[], help="scene names to run (default: all)")
    args = parser.parse_args()
    ec.enable_cache()
    write(run(args.only))


if __name__ == "__main__":
    main()
