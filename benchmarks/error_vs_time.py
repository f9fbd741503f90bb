"""Energy error against warm run time, for every discretisation x solver, on four scenes.

Writes benchmarks/results/error_vs_time.csv, error_vs_time.md (the same rows as tables),
error_vs_time.png (log-log, one line per discretisation x solver, one panel per scene) and
error_vs_time_targets.md (the issue-3 targets, met or missed, with their numbers).

Scenes: the sphere latitude (E* = 0), the sphere great circle (closed form), the
incompatible helix on the unit cylinder and a helix on the hyperbolic paraboloid (E* from
a converged Chebyshev solve at 48 nodes, cross-checked against Richardson extrapolation of
the finite-difference energies).

Solvers: Newton (exact Hessian: banded fd2, dense chebyshev), optax L-BFGS preconditioned
by one Cholesky factor (the default L-BFGS) and plain, scipy L-BFGS-B driving the same
energy with JAX gradients, and jaxopt's LBFGS when it is installed (not a dependency).

Run:  python benchmarks/error_vs_time.py          (full, ~20-40 minutes on 2 cores)
      python benchmarks/error_vs_time.py --quick  (a smoke run)
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import subprocess
import sys
import time

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from elasticurve import surfaces  # noqa: E402
from elasticurve._energy import make_problem  # noqa: E402
from elasticurve._initial_guess import geodesic_guess  # noqa: E402
from elasticurve._objective import al_weight, make_objective  # noqa: E402
from elasticurve._solve import _solve_compiled, make_options  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
GAMMA, NU = 0.1, 0.5
SLOW_ROW_SECONDS = 10.0  # stop repeating a row's warm calls after this much time
C = GAMMA**2 / 3


def scenes():
    t = math.pi / 3
    kbar_gc = 0.8
    x = (1 + C * kbar_gc) / (1 + C * kbar_gc**2)
    return {
        "sphere latitude": (
            ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1 / math.sin(t)), ec.Rod(gamma=GAMMA, nu=NU),
                     tether=(t, 0.0), heading=math.pi / 2), 0.0),
        "sphere great circle": (
            ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=kbar_gc), ec.Rod(gamma=GAMMA, nu=NU),
                     tether=(math.pi / 2, 0.0), heading=math.pi / 2), (1 - x) ** 2 + C * (1 - kbar_gc * x) ** 2),
        "cylinder helix 0.7/0.4": (
            ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=GAMMA, nu=NU),
                     tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4)), None),
        "saddle helix -1.2/-0.3": (
            ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                     ec.Rod(gamma=GAMMA, nu=NU), tether=(0.0, 0.0), heading=0.5), None),
    }


def timed_solve(scene, nodes, repeats, **kwargs):
    """Compile the solve once, explicitly (lower + compile: trace and compile seconds, and
    the program's peak device-buffer estimate, arguments + outputs + temporaries), then the
    median of `repeats` warm calls of that program: the call `ec.solve` makes.
    Returns (raw result, warm seconds, compile seconds, peak bytes)."""
    method = kwargs.get("method", "newton")
    options = make_options(nodes, method, kwargs.get("discretisation", "fd2"),
                           max_iterations=kwargs.get("max_iterations"),
                           precondition=kwargs.get("precondition", True) if method == "lbfgs" else None,
                           scene=scene)
    start = time.perf_counter()
    compiled = _solve_compiled.lower(scene, None, options=options).compile()
    compile_time = time.perf_counter() - start
    stats = compiled.memory_analysis()
    peak = (float("nan") if stats is None else
            stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes)
    warm = []
    for _ in range(repeats + 1):  # the first call also loads the program: not counted
        start = time.perf_counter()
        raw = jax.block_until_ready(compiled(scene, None))
        warm.append(time.perf_counter() - start)
        if len(warm) >= 2 and sum(warm) > SLOW_ROW_SECONDS:
            break  # a slow row's median of fewer calls is precise enough
    return raw, statistics.median(warm[1:]), compile_time, peak


def energy_function(scene, nodes):
    """The solver's objective on free variables, jitted, and the geodesic start."""
    disc = ec._discretisation.get("fd2")
    problem = make_problem(scene, nodes, disc)
    x0 = geodesic_guess(scene, disc.nodes(scene.reference.length, nodes)).reshape(-1)
    objective = make_objective(problem, x0, rho=al_weight(problem), linear_solver="banded", block_nodes=2)
    lam = jnp.zeros(0)
    free = np.asarray(objective.mask) > 0
    pinned = np.asarray(objective.tether_values)

    def full(y):
        return jnp.asarray(pinned).at[np.flatnonzero(free)].set(y)

    value_and_grad = jax.jit(jax.value_and_grad(lambda y: objective.value(full(y), lam)))
    return value_and_grad, pinned[free], full, objective


def scipy_row(scene, nodes, gtol, max_iterations):
    from scipy.optimize import minimize

    value_and_grad, y0, full, objective = energy_function(scene, nodes)
    start = time.perf_counter()
    value_and_grad(y0)[0].block_until_ready()
    compile_time = time.perf_counter() - start

    def fun(y):
        f, g = value_and_grad(jnp.asarray(y))
        return float(f), np.asarray(g)

    start = time.perf_counter()
    res = minimize(fun, np.asarray(y0), jac=True, method="L-BFGS-B",
                   options={"maxiter": max_iterations, "maxfun": 10 * max_iterations, "gtol": gtol, "ftol": 0.0})
    elapsed = time.perf_counter() - start
    _, g = value_and_grad(jnp.asarray(res.x))
    energy = float(objective.energy(full(jnp.asarray(res.x))))
    return dict(energy=energy, grad_norm=float(np.max(np.abs(g))), iterations=int(res.nit),
                converged=bool(np.max(np.abs(g)) <= gtol), warm_time=elapsed, compile_time=compile_time,
                peak_bytes=float("nan"))


def jaxopt_row(scene, nodes, gtol, max_iterations):
    try:
        import jaxopt
    except ImportError:
        return None
    value_and_grad, y0, full, objective = energy_function(scene, nodes)
    solver = jaxopt.LBFGS(fun=value_and_grad, value_and_grad=True, maxiter=max_iterations, tol=gtol)
    run = jax.jit(solver.run)
    start = time.perf_counter()
    out = run(jnp.asarray(y0))
    out.params.block_until_ready()
    first = time.perf_counter() - start
    warm = []
    for _ in range(3):
        start = time.perf_counter()
        out = run(jnp.asarray(y0))
        out.params.block_until_ready()
        warm.append(time.perf_counter() - start)
    _, g = value_and_grad(out.params)
    energy = float(objective.energy(full(out.params)))
    elapsed = statistics.median(warm)
    return dict(energy=energy, grad_norm=float(jnp.max(jnp.abs(g))), iterations=int(out.state.iter_num),
                converged=bool(jnp.max(jnp.abs(g)) <= gtol), warm_time=elapsed, compile_time=first - elapsed,
                peak_bytes=float("nan"))


def solver_grid(quick):
    fd_nodes = [16, 32, 64] if quick else [16, 32, 64, 128, 256, 512, 1024]
    cheb_nodes = [6, 8, 12] if quick else [6, 8, 12, 16, 24, 32, 48, 64]
    spline_nodes = [8, 16, 32] if quick else [8, 12, 16, 24, 32, 48, 64, 128, 256, 1024]
    return [
        ("newton", "spline", spline_nodes, {}),
        ("lbfgs (preconditioned)", "spline", spline_nodes[:3] if quick else spline_nodes[:8], {"method": "lbfgs"}),
        ("newton", "fd2", fd_nodes, {}),
        ("newton", "chebyshev", cheb_nodes, {}),
        ("lbfgs (preconditioned)", "fd2", fd_nodes, {"method": "lbfgs"}),
        ("lbfgs (preconditioned)", "chebyshev", cheb_nodes, {"method": "lbfgs"}),
        ("lbfgs (plain optax)", "fd2", fd_nodes[:3] if quick else fd_nodes[:5],
         {"method": "lbfgs", "precondition": False, "max_iterations": 20000}),
    ]


def solve_scene(index, quick, repeats, only=None, solvers=None):
    """Every solver and node count on scene `index` (of the discretisations in `only`,
    default all): (rows, references)."""
    rows = []
    references = {}
    name, (scene, exact) = list(scenes().items())[index]
    if exact is None:
        fine = ec.solve(scene, nodes=48, discretisation="chebyshev")
        exact = float(fine.energy)
        fd = [float(ec.solve(scene, nodes=n).energy) for n in (256, 512)]
        richardson = (4 * fd[1] - fd[0]) / 3
        references[name] = (exact, richardson)
        print(f"{name}: E* = {exact:.15e} (chebyshev 48), Richardson fd2 256/512 {richardson:.15e}", flush=True)
    for label, disc, node_list, kwargs in solver_grid(quick):
        if (only is not None and disc not in only) or (solvers is not None and label not in solvers):
            continue
        for nodes in node_list:
            kw = {"discretisation": disc} | kwargs
            reps = 1 if "precondition" in kwargs else repeats
            raw, warm, compile_time, peak_bytes = timed_solve(scene, nodes, reps, **kw)
            row = dict(scene=name, solver=label, discretisation=disc, nodes=nodes, energy=float(raw["energy"]),
                       grad_norm=float(raw["grad_norm"]), iterations=int(raw["iterations"]),
                       converged=bool(raw["converged"]), warm_time=warm, compile_time=compile_time,
                       peak_bytes=peak_bytes)
            rows.append(row | _errors(row["energy"], exact) | {"measured": TODAY})
            print(_line(rows[-1]), flush=True)
            # Compiled programs hold executable memory maps; ~100 in one process
            # exhaust the kernel's map count (LLVM "Cannot allocate memory").
            jax.clear_caches()
    baselines = (only is None or "fd2" in only) and solvers is None
    for nodes in ([16, 32] if quick else [16, 32, 64]) if baselines else []:
        for label, fn in (("scipy L-BFGS-B", scipy_row), ("jaxopt LBFGS", jaxopt_row)):
            out = fn(scene, nodes, 1e-7, 200000 if label.startswith("scipy") else 20000)
            if out is None:
                continue
            row = dict(scene=name, solver=label, discretisation="fd2", nodes=nodes) | out
            rows.append(row | _errors(row["energy"], exact) | {"measured": TODAY})
            print(_line(rows[-1]), flush=True)
    return rows, references


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--scene", type=int, help=argparse.SUPPRESS)  # child: one scene
    parser.add_argument("--part", help=argparse.SUPPRESS)  # child: where to write its rows
    parser.add_argument("--only", help="comma-separated discretisations to rerun; the rows of the others are "
                                       "kept from the existing results/error_vs_time.csv "
                                       "(their 'measured' column says when)")
    parser.add_argument("--from-csv", action="store_true",
                        help="rewrite the table, figure and targets from results/error_vs_time.csv, solving nothing")
    parser.add_argument("--solvers", help="comma-separated solver labels to rerun (e.g. newton), with --only")
    args = parser.parse_args(argv)
    only = None if args.only is None else args.only.split(",")
    solvers = None if args.solvers is None else args.solvers.split(",")
    repeats = 2 if args.quick else args.repeats
    os.makedirs(RESULTS, exist_ok=True)
    if args.from_csv:
        rows = kept_rows([])
        write_table(rows)
        plot(rows)
        write_targets(rows, previous_references())
        return 0
    if args.scene is None:
        rows, references = [], {}
        for index in range(len(scenes())):
            # One process per scene: a fresh compiler each time (see jax.clear_caches below).
            part = os.path.join(RESULTS, f".error_vs_time_part{index}.json")
            command = [sys.executable, os.path.abspath(__file__), "--scene", str(index), "--part", part,
                       "--repeats", str(args.repeats)] + (["--quick"] if args.quick else []) + (
                       ["--only", args.only] if args.only else []) + (
                       ["--solvers", args.solvers] if args.solvers else [])
            subprocess.run(command, check=True)
            with open(part) as handle:
                data = json.load(handle)
            os.remove(part)
            rows += data["rows"]
            references.update({k: tuple(v) for k, v in data["references"].items()})
        if only is not None:
            rows = kept_rows(only, solvers) + rows
        write_csv(rows)
        write_table(rows)
        plot(rows)
        write_targets(rows, references)
        return 0
    rows, references = solve_scene(args.scene, args.quick, repeats, only, solvers)
    with open(args.part, "w") as handle:
        json.dump({"rows": rows, "references": references}, handle)
    return 0


def _errors(energy, exact):
    error = abs(energy - exact)
    return {"reference": exact, "error": error, "relative_error": error / abs(exact) if exact else float("nan")}


def _line(row):
    return (f"{row['scene']:24s} {row['solver']:24s} {row['discretisation']:9s} N={row['nodes']:5d} "
            f"err={row['error']:.2e} |g|={row['grad_norm']:.1e} it={row['iterations']:6d} "
            f"warm={row['warm_time'] * 1e3:9.2f} ms compile={row['compile_time']:.2f} s conv={row['converged']}")


FIELDS = ["scene", "solver", "discretisation", "nodes", "energy", "reference", "error", "relative_error",
          "grad_norm", "iterations", "converged", "warm_time", "compile_time", "peak_bytes", "measured"]
TODAY = time.strftime("%Y-%m-%d")


def previous_references():
    """The reference energies of the last full run, read back from its targets file."""
    references = {}
    with open(os.path.join(RESULTS, "error_vs_time_targets.md")) as handle:
        for line in handle:
            if line.startswith("- ") and " vs " in line and "(relative difference" in line:
                name, rest = line[2:].split(": ", 1)
                cheb, rich = rest.split(" (")[0].split(" vs ")
                references[name] = (float(cheb), float(rich))
    return references


def kept_rows(only, solvers=None):
    """Rows not rerun (other discretisations, or other solvers), from the existing CSV,
    typed as solve_scene's."""
    path = os.path.join(RESULTS, "error_vs_time.csv")
    kept = []
    with open(path, newline="") as handle:
        for r in csv.DictReader(handle):
            if r["discretisation"] in only and (solvers is None or r["solver"] in solvers):
                continue
            row = {k: r[k] for k in ("scene", "solver", "discretisation")}
            row |= {k: float(r[k]) for k in ("energy", "reference", "error", "relative_error", "grad_norm",
                                               "warm_time", "compile_time", "peak_bytes")}
            row |= dict(nodes=int(r["nodes"]), iterations=int(r["iterations"]), converged=r["converged"] == "True",
                        measured=r.get("measured") or "an earlier run")
            kept.append(row)
    return kept


def write_csv(rows):
    with open(os.path.join(RESULTS, "error_vs_time.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row[k] for k in FIELDS})


def write_table(rows):
    """Every row as a markdown table, one block per scene."""
    lines = []
    for name in dict.fromkeys(r["scene"] for r in rows):
        lines += [f"### {name}", "",
                  "| solver | discretisation | N | energy error | relative | grad norm | iterations | converged "
                  "| warm (ms) | compile (s) | peak memory (MB) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in (r for r in rows if r["scene"] == name):
            rel = "-" if r["relative_error"] != r["relative_error"] else f"{r['relative_error']:.1e}"
            mem = "-" if r["peak_bytes"] != r["peak_bytes"] else f"{r['peak_bytes'] / 1e6:.2f}"
            lines.append(f"| {r['solver']} | {r['discretisation']} | {r['nodes']} | {r['error']:.1e} | {rel} "
                         f"| {r['grad_norm']:.1e} | {r['iterations']} | {'yes' if r['converged'] else 'no'} "
                         f"| {r['warm_time'] * 1e3:.2f} | {r['compile_time']:.2f} | {mem} |")
        lines.append("")
    with open(os.path.join(RESULTS, "error_vs_time.md"), "w") as handle:
        handle.write("\n".join(lines))


def plot(rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["scene"] for r in rows))
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4.3), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        lines = {}
        for r in rows:
            if r["scene"] == name:
                lines.setdefault(f"{r['solver']} / {r['discretisation']}", []).append(r)
        for label, rs in lines.items():
            rs = sorted(rs, key=lambda r: r["nodes"])
            err = [max(r["error"], 1e-17) for r in rs]
            ax.loglog([r["warm_time"] for r in rs], err, marker="o", ms=3, label=label)
        ax.set_title(name)
        ax.set_xlabel("warm wall time per solve [s]")
        ax.set_ylabel("|E - E*| (floored at 1e-17)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize="x-small")
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, "error_vs_time.png"), dpi=120)


# Below this relative error the solver's own tolerance shows: rtol (|E| + floor), with the
# floor 1e-4 of the bending scale, is ~2e-11 of E on the cylinder helix (E ~ 7e-9).
ORDER_FIT_FLOOR = 1e-10


def fitted_order(rs):
    """Slope of log |error| against log N over the rows up to the first that falls below
    ORDER_FIT_FLOOR: past it every error is the solver's floor (the cylinder helix's spline
    at 256 / 1024 nodes: 1.8e-11 / 1.5e-10 in one run, 6.9e-12 / 2.5e-11 in another)."""
    rs = sorted(rs, key=lambda r: r["nodes"])
    below = [i for i, r in enumerate(rs) if not r["relative_error"] > ORDER_FIT_FLOOR]
    rs = rs[:below[0]] if below else rs
    if len(rs) < 3:
        return float("nan"), rs
    slope = np.polyfit(np.log([r["nodes"] for r in rs]), np.log([r["error"] for r in rs]), 1)[0]
    return -slope, rs


def spline_targets(rows, find):
    """Issue 15: the banded fourth-order discretisation against its goals."""
    lines = ["", "# Issue-15 targets (cubic B-splines, 'spline')", ""]
    for name in ("cylinder helix 0.7/0.4", "saddle helix -1.2/-0.3"):
        s64, f64 = find(name, "newton", "spline", 64), find(name, "newton", "fd2", 64)
        order, used = fitted_order([r for r in rows if (r["scene"], r["solver"], r["discretisation"])
                                    == (name, "newton", "spline")])
        if s64:
            lines.append(f"- {name}: relative error at 64 nodes {s64['relative_error']:.1e} (target <= 1e-7): "
                         f"{'met' if s64['relative_error'] <= 1e-7 else 'missed'}; fd2 {f64['relative_error']:.1e}"
                         if f64 else "")
        if used:
            lines.append(f"- {name}: observed order {order:.2f} over N = {[r['nodes'] for r in used]} "
                         f"(target >= 3.8): {'met' if order >= 3.8 else 'missed'}")
        if s64 and f64:
            ratio = s64["warm_time"] / f64["warm_time"]
            lines.append(f"- {name}: warm time at 64 nodes {s64['warm_time'] * 1e3:.2f} ms against fd2's "
                         f"{f64['warm_time'] * 1e3:.2f} ms = {ratio:.2f}x (target <= 1.5x): "
                         f"{'met' if ratio <= 1.5 else 'missed'}; "
                         f"iterations {s64['iterations']} vs {f64['iterations']}")
        s256, s1024 = find(name, "newton", "spline", 256), find(name, "newton", "spline", 1024)
        if s256 and s1024:
            per = [r["warm_time"] / max(r["iterations"], 1) / r["nodes"] for r in (s256, s1024)]
            lines.append(f"- {name}: time per iteration per node, 256 -> 1024 nodes: {per[0] * 1e6:.2f} -> "
                         f"{per[1] * 1e6:.2f} us ({per[1] / per[0]:.2f}x; O(N) means ~1)")
    return lines


def write_targets(rows, references):
    def find(scene, solver, disc, nodes):
        for r in rows:
            if (r["scene"], r["solver"], r["discretisation"], r["nodes"]) == (scene, solver, disc, nodes):
                return r
        return None

    helix = "cylinder helix 0.7/0.4"
    lines = ["# Issue-3 targets (warm, float64, this 2-core CPU)", ""]
    n64 = find(helix, "newton", "fd2", 64)
    n1024 = find(helix, "newton", "fd2", 1024)
    if n64:
        verdict = "met" if n64["warm_time"] <= 0.01 else "missed"
        lines.append(f"- 64-node fixed-tether Newton solve (fd2, default tolerance): median "
                     f"{n64['warm_time'] * 1e3:.2f} ms (target <= 10 ms): {verdict}")
    if n1024:
        lines.append(f"- 1024 nodes: {n1024['warm_time'] * 1e3:.1f} ms (target <= 200 ms): "
                     f"{'met' if n1024['warm_time'] <= 0.2 else 'missed'}")
    for nodes in (16, 32, 64):
        sp = find(helix, "scipy L-BFGS-B", "fd2", nodes)
        nw = find(helix, "newton", "fd2", nodes)
        if sp and nw:
            lines.append(f"- {nodes} nodes: scipy L-BFGS-B {sp['warm_time']:.3f} s to |g|_inf = {sp['grad_norm']:.1e} "
                         f"({sp['iterations']} iterations); Newton {nw['warm_time'] * 1e3:.2f} ms to "
                         f"|g|_inf = {nw['grad_norm']:.1e}: {sp['warm_time'] / nw['warm_time']:.0f}x "
                         f"(target >= 50x at the same gradient norm; Newton's is smaller)")
    fast = [r for r in rows if r["scene"] == helix and r["relative_error"] <= 1e-8]
    if fast:
        best = min(fast, key=lambda r: r["warm_time"])
        verdict = "met" if best["warm_time"] <= 0.02 else "missed"
        lines.append(f"- 1e-8 relative energy error on the cylinder helix: fastest {best['solver']} / "
                     f"{best['discretisation']} N={best['nodes']}: {best['warm_time'] * 1e3:.2f} ms, error "
                     f"{best['relative_error']:.1e} (target <= 20 ms): {verdict}")
    lines += spline_targets(rows, find)
    lines.append("")
    lines.append("Reference energies (Chebyshev 48 nodes vs Richardson extrapolation of fd2 at 256/512):")
    for name, (cheb, rich) in references.items():
        lines.append(f"- {name}: {cheb:.15e} vs {rich:.15e} (relative difference {abs(cheb / rich - 1):.1e})")
    with open(os.path.join(RESULTS, "error_vs_time_targets.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
