"""Where Chebyshev imposes inextensibility: at the N - 1 Gauss-Legendre points (the library's
rule since 2026-12-25) or at the N collocation nodes (the rule before).

Writes benchmarks/results/chebyshev_constraints.md, .csv and .png. For inextensible rods
(kappa 0.8, tau 0.3, length 1.5, gamma 0.1, tether (1.0, 0.4), heading 0.7) on the sphere,
an ellipsoid (1, 1.3, 0.8), the torus (2, 1), the cylinder and the plane, Chebyshev at 8-32
nodes from the default start: status, Newton iterations, the largest |Lam - 1| at the
nodes, and the relative energy error against fd2 extrapolated from 256, 512 and 1024 nodes,
which neither Chebyshev rule enters. fd2's inextensible rods carry an h^3 term beside h^2
(the residual of the usual Richardson step falls eightfold per doubling: 6.3e-6, 7.8e-7,
9.7e-8, 1.2e-8 on the cylinder rod from 64-128 to 512-1024 nodes), so the extrapolation
removes both: R(h) = (4 E(h/2) - E(h)) / 3, then (8 R(h/2) - R(h)) / 7; its last step's
size is in the table's footer. (The spline at 256 nodes was tried as the reference: on the
torus its line search stalls there.) Each rule runs in a process of its own, with a
cache directory of its own (the compiled and stored stages are keyed by the scene's
structure and the package's source, not by the rule); the nodes rule is patched into that
process only, as it was in `elasticurve/_discretisation.py` before.

Run:  python benchmarks/chebyshev_constraints.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
NODES = (8, 12, 16, 24, 32)
SURFACES = ("sphere", "ellipsoid", "torus", "cylinder", "plane")


def _scene(name):
    import elasticurve as ec

    surface = {"sphere": ec.surfaces.sphere(), "ellipsoid": ec.surfaces.ellipsoid(1.0, 1.3, 0.8),
               "torus": ec.surfaces.torus(2.0, 1.0), "cylinder": ec.surfaces.cylinder(),
               "plane": ec.surfaces.plane()}[name]
    return ec.Scene(surface, ec.ReferenceCurve(kappa=0.8, tau=0.3, length=1.5),
                    ec.Rod(gamma=0.1, extensible=False), tether=(1.0, 0.4), heading=0.7)


def _clenshaw_curtis_unit_weights(n):
    """Clenshaw-Curtis weights for the N Chebyshev nodes on [0, 1]: the old rule's constraint
    weights (the library no longer uses them)."""
    m = n - 1
    theta = np.pi * np.arange(n) / m
    w = np.zeros(n)
    v = np.ones(m - 1)
    interior = np.arange(1, m)
    if m % 2 == 0:
        w[0] = w[m] = 1.0 / (m**2 - 1)
        for k in range(1, m // 2):
            v -= 2.0 * np.cos(2 * k * theta[interior]) / (4 * k**2 - 1)
        v -= np.cos(m * theta[interior]) / (m**2 - 1)
    else:
        w[0] = w[m] = 1.0 / m**2
        for k in range(1, (m - 1) // 2 + 1):
            v -= 2.0 * np.cos(2 * k * theta[interior]) / (4 * k**2 - 1)
    w[interior] = 2.0 * v / m
    return 0.5 * w  # [-1, 1] -> [0, 1]


def _at_the_nodes():
    """The rule before: Lam = 1 at the N Chebyshev-Gauss-Lobatto nodes (this process only)."""
    import jax.numpy as jnp

    from elasticurve import _discretisation as disc_mod

    def constraint_samples(self, w, phi, length):
        n = w.shape[0]
        diff = jnp.asarray(disc_mod._chebyshev_unit_matrix(n)) / length
        return disc_mod.Samples(s=self.nodes(length, n), w=w, dw=diff @ w, ddw=None, phi=phi,
                                dphi=None if phi is None else diff @ phi,
                                weight=length * jnp.asarray(_clenshaw_curtis_unit_weights(n)))

    disc_mod.Chebyshev.constraint_samples = constraint_samples
    disc_mod.Chebyshev.constraint_geometry = lambda self, surface, w, points: surface.geometry(w[:, 0], w[:, 1])
    disc_mod.Chebyshev.constraint_count = lambda self, n: n
    disc_mod.Chebyshev.constraint_to_nodes = lambda self, values: values


def run_rule(rule):
    """One JSON line per solve, on stdout."""
    if rule == "nodes":
        _at_the_nodes()
    import jax

    jax.config.update("jax_enable_x64", True)
    import elasticurve as ec

    ec.enable_cache(os.path.join(os.path.dirname(ec.default_cache_dir()), f"chebyshev_constraints_{rule}"))
    for name in SURFACES:
        for n in NODES:
            sol = ec.solve(_scene(name), n, discretisation="chebyshev", warn=False)
            print(json.dumps(dict(rule=rule, surface=name, nodes=n, status=int(sol.status),
                                  iterations=int(sol.iterations), energy=float(sol.energy),
                                  stretch=float(np.max(np.abs(np.asarray(sol.stretch) - 1.0))))), flush=True)


def references():
    """{surface: (fd2 extrapolated from 256, 512 and 1024 nodes, the last step's relative size)}."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import elasticurve as ec

    ec.enable_cache()
    out = {}
    for name in SURFACES:
        solutions = [ec.solve(_scene(name), n) for n in (256, 512, 1024)]
        if not all(bool(sol.converged) for sol in solutions):
            raise RuntimeError(f"fd2 on the {name} did not converge: {[sol.message for sol in solutions]}")
        e = [float(sol.energy) for sol in solutions]
        second = [(4.0 * e[i + 1] - e[i]) / 3.0 for i in range(2)]  # h^2 removed
        value = (8.0 * second[1] - second[0]) / 7.0  # h^3 removed
        out[name] = (value, abs(value - second[1]) / abs(value))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rule", choices=("gauss", "nodes"), help="(internal) run one rule and print JSON")
    args = parser.parse_args()
    if args.rule:
        run_rule(args.rule)
        return
    rows = []
    for rule in ("gauss", "nodes"):
        done = subprocess.run([sys.executable, os.path.abspath(__file__), "--rule", rule], check=True,
                              capture_output=True, text=True)
        rows += [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    reference = references()
    for row in rows:
        row["error"] = abs(row["energy"] - reference[row["surface"]][0]) / abs(reference[row["surface"]][0])
    write(rows, reference)


def write(rows, reference):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(RESULTS, exist_ok=True)
    keys = ("rule", "surface", "nodes", "status", "iterations", "energy", "stretch", "error")
    with open(os.path.join(RESULTS, "chebyshev_constraints.csv"), "w") as f:
        f.write(",".join(keys) + "\n")
        for row in rows:
            f.write(",".join(str(row[k]) for k in keys) + "\n")
    lines = ["# Chebyshev's inextensibility: N - 1 Gauss points against the N nodes", "",
             "Inextensible rod kappa 0.8, tau 0.3, length 1.5, gamma 0.1, tether (1.0, 0.4), heading 0.7, "
             "default start. Error: relative to fd2 extrapolated from 256, 512 and 1024 nodes. "
             "Status 0 converged, 1 iteration limit (200). max abs(Lam - 1): at the nodes "
             "(the Gauss rule's stretch interpolated there).", "",
             "| surface | nodes | Gauss points: status, iterations, max abs(Lam - 1), error "
             "| nodes: status, iterations, max abs(Lam - 1), error |", "|---|---|---|---|"]
    by = {(r["rule"], r["surface"], r["nodes"]): r for r in rows}
    for name in SURFACES:
        for n in NODES:
            cells = []
            for rule in ("gauss", "nodes"):
                r = by[(rule, name, n)]
                cells.append(f"{r['status']}, {r['iterations']}, {r['stretch']:.1e}, {r['error']:.1e}")
            lines.append(f"| {name} | {n} | {cells[0]} | {cells[1]} |")
    lines += ["", "References (fd2 extrapolated; in brackets the size of its h^3 step): "
              + ", ".join(f"{k} {v:.12e} ({d:.1e})" for k, (v, d) in reference.items()), ""]
    with open(os.path.join(RESULTS, "chebyshev_constraints.md"), "w") as f:
        f.write("\n".join(lines))
    fig, axes = plt.subplots(1, len(SURFACES), figsize=(3.2 * len(SURFACES), 3.2), sharey=True)
    for ax, name in zip(axes, SURFACES, strict=True):
        for rule, marker in (("gauss", "o-"), ("nodes", "s--")):
            pts = [by[(rule, name, n)] for n in NODES]
            label = "N - 1 Gauss points" if rule == "gauss" else "the N nodes (before)"
            ax.semilogy([p["nodes"] for p in pts], [max(p["error"], 1e-16) for p in pts], marker, label=label)
            bad = [p for p in pts if p["status"] != 0]
            ax.semilogy([p["nodes"] for p in bad], [max(p["error"], 1e-16) for p in bad], "x", color="red", ms=9)
        ax.set_title(name)
        ax.set_xlabel("Chebyshev nodes")
    axes[0].set_ylabel("relative energy error (red x: not converged)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Inextensible rods, Chebyshev: Lam = 1 at N - 1 Gauss points or at the N nodes")
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, "chebyshev_constraints.png"), dpi=120)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
