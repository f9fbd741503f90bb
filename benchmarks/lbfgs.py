"""Does L-BFGS keep its word? Iterations, status, warm time and the energy against Newton's,
before and after the re-preconditioned L-BFGS (issue 18, part 3).

Writes benchmarks/results/lbfgs.md (tables and the program sizes) and lbfgs.csv.

Scenes: the four of benchmarks/error_vs_time.py (copied here: sphere latitude, sphere great
circle, cylinder helix 0.7/0.4, saddle helix -1.2/-0.3) and the ellipsoid of issue 18
(`X = (1.5 sin u cos v, sin u sin v, 0.7 cos u)` as a user surface, kbar = 1, length 2,
tether (pi/2, 0.3)) with heading pi/2 (the issue's) and heading 0.

"before" is the library at BEFORE_COMMIT (main when this work began, extracted with
`git archive` into a temporary directory), "after" this checkout. Each (code, scene) runs in
its own process (a fresh compiler, see error_vs_time.py), with PYTHONPATH set to the code.

Run:  python benchmarks/lbfgs.py            (~30 min on 2 cores)
      python benchmarks/lbfgs.py --quick    (a smoke run)
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile

from compile_time import count_equations  # the same count as compile_time.py (nested jaxprs included)

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
BEFORE_COMMIT = "8cecf93"  # main at the start of this work
LONG_NEWTON = 5000  # Newton's budget where its default 200 iterations do not converge
REPEAT_SECONDS = 10.0  # stop repeating a row's warm calls after this much time

SCENE_NAMES = ["sphere latitude", "sphere great circle", "cylinder helix 0.7/0.4", "saddle helix -1.2/-0.3",
               "ellipsoid, heading pi/2", "ellipsoid, heading 0"]


def scenes(ec, jnp):
    import math

    from elasticurve import surfaces

    gamma, nu = 0.1, 0.5
    t = math.pi / 3
    rod = ec.Rod(gamma=gamma, nu=nu)

    def ellipsoid(u, v):
        return jnp.array([1.5 * jnp.sin(u) * jnp.cos(v), jnp.sin(u) * jnp.sin(v), 0.7 * jnp.cos(u)])

    user = ec.Surface(ellipsoid)
    return {
        "sphere latitude": ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1 / math.sin(t)), rod,
                                    tether=(t, 0.0), heading=math.pi / 2),
        "sphere great circle": ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=0.8), rod,
                                        tether=(math.pi / 2, 0.0), heading=math.pi / 2),
        "cylinder helix 0.7/0.4": ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), rod,
                                           tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4)),
        "saddle helix -1.2/-0.3": ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                                           rod, tether=(0.0, 0.0), heading=0.5),
        "ellipsoid, heading pi/2": ec.Scene(user, ec.ReferenceCurve(kappa=1.0, length=2.0), rod,
                                            tether=(math.pi / 2, 0.3), heading=math.pi / 2),
        "ellipsoid, heading 0": ec.Scene(user, ec.ReferenceCurve(kappa=1.0, length=2.0), rod,
                                         tether=(math.pi / 2, 0.3), heading=0.0),
    }


def grid(name, quick):
    if quick:
        return [("fd2", 16), ("fd2", 64), ("chebyshev", 12)]
    if name.startswith("ellipsoid"):
        return [("fd2", 16), ("fd2", 64), ("fd2", 256), ("chebyshev", 16), ("chebyshev", 32)]
    return [("fd2", 16), ("fd2", 64), ("fd2", 256), ("fd2", 1024), ("chebyshev", 8), ("chebyshev", 16),
            ("chebyshev", 32), ("chebyshev", 64)]


def relative_difference(row):
    """|E_lbfgs - E_newton| / |E_newton|, or the difference itself where E_newton is at
    rounding level (the sphere latitude's E* = 0)."""
    reference = row.get("newton_long_energy", row["newton_energy"])
    difference = abs(row["lbfgs_energy"] - reference)
    return difference / abs(reference) if abs(reference) > 1e-20 else difference


def child(name, quick, out):
    import elasticurve as ec

    ec.use_fast_compilation()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    ec.enable_cache()
    scene = scenes(ec, jnp)[name]
    rows = []
    for disc, nodes in grid(name, quick):
        row = dict(scene=name, discretisation=disc, nodes=nodes)
        for method in ("newton", "lbfgs"):
            sol = ec.solve(scene, nodes=nodes, method=method, discretisation=disc, warn=False)  # compiles
            times = []
            while not times or (len(times) < 3 and sum(times) < REPEAT_SECONDS):
                sol = ec.solve(scene, nodes=nodes, method=method, discretisation=disc, warn=False)
                times.append(sol.time)
            row |= {f"{method}_iterations": int(sol.iterations), f"{method}_status": int(sol.status),
                    f"{method}_energy": float(sol.energy), f"{method}_time": statistics.median(times),
                    f"{method}_grad_norm": float(sol.grad_norm)}
        if row["newton_status"] != 0:
            # Newton stopped short of its minimum: a longer Newton solve gives the reference.
            sol = ec.solve(scene, nodes=nodes, discretisation=disc, max_iterations=LONG_NEWTON, warn=False)
            row |= {"newton_long_iterations": int(sol.iterations), "newton_long_status": int(sol.status),
                    "newton_long_energy": float(sol.energy)}
        row["relative_difference"] = relative_difference(row)
        rows.append(row)
        print(name, disc, nodes, {k: v for k, v in row.items() if k not in ("scene", "discretisation", "nodes")},
              flush=True)
        jax.clear_caches()
    sizes = {}
    if name == "cylinder helix 0.7/0.4":
        from elasticurve import _solve

        for method in ("newton", "lbfgs"):
            options = _solve.make_options(64, method, "fd2", scene=scene)
            start_o, minimise_o, _ = _solve._stage_options(options)
            problem, x0, _ = _solve.problem_and_start(scene, start_o)
            jaxpr = jax.make_jaxpr(lambda p, x, o=minimise_o: _solve.minimise(p, x, o))(problem, x0)
            sizes[method] = count_equations(jaxpr.jaxpr)
    with open(out, "w") as handle:
        json.dump({"rows": rows, "sizes": sizes}, handle)


def count_refreshes(name, quick, out):
    """Exact Hessians the re-preconditioned L-BFGS factors per row (this checkout only; no
    timing, so it needs no lock): the minimisation stage rerun with its state returned."""
    import elasticurve as ec

    ec.use_fast_compilation()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    ec.enable_cache()
    from elasticurve import _solve, _solvers

    scene = scenes(ec, jnp)[name]
    counts = {}
    for disc, nodes in grid(name, quick):
        options = _solve.make_options(nodes, "lbfgs", disc, scene=scene)
        start_o, minimise_o, _ = _solve._stage_options(options)
        problem, x0, _ = jax.jit(_solve.problem_and_start, static_argnames="options")(scene, options=start_o)

        def run(problem, x0, o=minimise_o):
            objective = _solve.objective_from(problem, x0, o)
            state = _solvers.run(o.solver, objective, objective.tether_values, jnp.zeros(objective.n_constraints))
            return state.iteration, state.refreshes

        iterations, refreshes = jax.jit(run)(problem, x0)
        counts[f"{disc} {nodes}"] = (int(iterations), int(refreshes))
        print(name, disc, nodes, "iterations", int(iterations), "refreshes", int(refreshes), flush=True)
        jax.clear_caches()
    with open(out, "w") as handle:
        json.dump(counts, handle)


def run_child(code, name, quick, mode="--child"):
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as handle:
        out = handle.name
    env = dict(os.environ, PYTHONPATH=code)
    command = [sys.executable, os.path.abspath(__file__), mode, name, "--out", out]
    command += ["--quick"] if quick else []
    subprocess.run(command, check=True, env=env, cwd=tempfile.gettempdir())
    with open(out) as handle:
        data = json.load(handle)
    os.remove(out)
    return data


STATUS = {0: "converged", 1: "iteration limit", 2: "stalled", 3: "non-finite", 4: "saddle", 5: "singular point",
          6: "constraint", 7: "tolerance", 8: "unresolved start", 9: "torn"}


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", choices=["before", "after"], help="run one of the two codes")
    parser.add_argument("--scene", action="append", choices=SCENE_NAMES,
                        help="rerun only these scenes (with --only), keeping the other rows")
    parser.add_argument("--refreshes", action="store_true",
                        help="count the after code's exact Hessians per row into the results (no timing)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--refresh-child", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(args.child, args.quick, args.out)
        return 0
    if args.refresh_child:
        count_refreshes(args.refresh_child, args.quick, args.out)
        return 0
    os.makedirs(RESULTS, exist_ok=True)
    raw_path = os.path.join(RESULTS, "lbfgs_raw.json")
    results = {}
    if os.path.exists(raw_path) and args.only:
        with open(raw_path) as handle:
            results = json.load(handle)
    if args.refreshes:
        with open(raw_path) as handle:
            results = json.load(handle)
        for name in args.scene or SCENE_NAMES:
            counts = run_child(ROOT, name, args.quick, "--refresh-child")
            for row in results["after"]["rows"]:
                if row["scene"] == name and f"{row['discretisation']} {row['nodes']}" in counts:
                    row["lbfgs_refresh_iterations"], row["lbfgs_refreshes"] = \
                        counts[f"{row['discretisation']} {row['nodes']}"]
        with open(raw_path, "w") as handle:
            json.dump(results, handle, indent=1)
        write(results)
        return 0
    with tempfile.TemporaryDirectory() as before_dir:
        archive = subprocess.run(["git", "-C", ROOT, "archive", BEFORE_COMMIT, "elasticurve"],
                                 check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", before_dir], input=archive, check=True)
        for label, code in (("before", before_dir), ("after", ROOT)):
            if args.only and label != args.only:
                continue
            names = args.scene or SCENE_NAMES
            kept = [r for r in results.get(label, {}).get("rows", []) if r["scene"] not in names] if args.scene else []
            results[label] = {"rows": kept, "sizes": results.get(label, {}).get("sizes", {}) if args.scene else {}}
            for name in names:
                data = run_child(code, name, args.quick)
                results[label]["rows"] += data["rows"]
                results[label]["sizes"] |= data["sizes"]
    with open(raw_path, "w") as handle:
        json.dump(results, handle, indent=1)
    write(results)
    return 0


def write(results):
    # Newton is the same code before and after: a long Newton solve of either serves both.
    long = {(r["scene"], r["discretisation"], r["nodes"]): r for code in results.values() for r in code["rows"]
            if "newton_long_energy" in r}
    for code in results.values():
        for row in code["rows"]:
            key = (row["scene"], row["discretisation"], row["nodes"])
            if key in long and "newton_long_energy" not in row and row["newton_status"] != 0:
                row |= {k: v for k, v in long[key].items() if k.startswith("newton_long")}
            row["relative_difference"] = relative_difference(row)
    before = {(r["scene"], r["discretisation"], r["nodes"]): r for r in results.get("before", {}).get("rows", [])}
    after = {(r["scene"], r["discretisation"], r["nodes"]): r for r in results.get("after", {}).get("rows", [])}
    keys = list(dict.fromkeys(list(before) + list(after)))
    fields = ["scene", "discretisation", "nodes", "code", "newton_iterations", "newton_status", "newton_time",
              "newton_energy", "lbfgs_iterations", "lbfgs_status", "lbfgs_time", "lbfgs_energy", "relative_difference"]
    with open(os.path.join(RESULTS, "lbfgs.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        for key in keys:
            for code, table in (("before", before), ("after", after)):
                if key in table:
                    writer.writerow({k: (code if k == "code" else table[key][k]) for k in fields})
    lines = ["# L-BFGS against Newton, before and after re-preconditioning", "",
             f"before: elasticurve at commit {BEFORE_COMMIT}; after: this checkout. Warm time: median of up to",
             "3 calls of `ec.solve` after a first (compiling) call, `sol.time`. Other sessions were compiling",
             "on the machine at the time, so timings may be a little high. Status: 0 converged, 1 iteration",
             "limit, 4 saddle, 7 tolerance (see `_status.py`). `dE/E`: |E_lbfgs - E_newton| / |E_newton|",
             "(|E_lbfgs - E_newton| where |E_newton| <= 1e-20); where Newton did not converge in its default 200",
             f"iterations, E_newton is from a Newton solve with max_iterations={LONG_NEWTON} (shown after ';').",
             "`(k H)` after L-BFGS's iterations: the exact Hessians it factored (refreshes, the last one the",
             "certificate; `--refreshes` counts them, untimed, in a separate compile of the minimisation; where",
             "rounding in that compile changed the iteration count, `in j it` gives its count). Main's L-BFGS",
             "factors two: at the start and for the certificate.", ""]
    for name in dict.fromkeys(k[0] for k in keys):
        lines += [f"### {name}", "",
                  "| disc | N | Newton it | Newton ms | L-BFGS before: it / status / ms / dE/E "
                  "| L-BFGS after: it / status / ms / dE/E |",
                  "|---|---|---|---|---|---|"]
        for key in (k for k in keys if k[0] == name):
            ref = after.get(key) or before.get(key)
            cells = []
            for table in (before, after):
                r = table.get(key)
                refreshes = ""
                if r is not None and "lbfgs_refreshes" in r:
                    refreshes = f" ({r['lbfgs_refreshes']} H"
                    if r["lbfgs_refresh_iterations"] != r["lbfgs_iterations"]:
                        refreshes += f" in {r['lbfgs_refresh_iterations']} it"
                    refreshes += ")"
                cells.append("-" if r is None else
                             f"{r['lbfgs_iterations']}{refreshes} / {r['lbfgs_status']} / "
                             f"{r['lbfgs_time'] * 1e3:.1f} / {r['relative_difference']:.1e}")
            newton = f"{ref['newton_iterations']} ({ref['newton_status']})"
            if "newton_long_iterations" in ref:
                newton += f"; with {LONG_NEWTON}: {ref['newton_long_iterations']} ({ref['newton_long_status']})"
            lines.append(f"| {key[1]} | {key[2]} | {newton} "
                         f"| {ref['newton_time'] * 1e3:.1f} | {cells[0]} | {cells[1]} |")
        lines.append("")
    for code in ("before", "after"):
        rows = results.get(code, {}).get("rows", [])
        if rows:
            ok = [r for r in rows if r["lbfgs_status"] == 0 and r["relative_difference"] <= 1e-10]
            lines.append(f"- {code}: L-BFGS converged with the energy of Newton to 1e-10 on {len(ok)} of {len(rows)} "
                         f"rows; statuses {dict(sorted(_count(r['lbfgs_status'] for r in rows).items()))}; "
                         f"total warm time {sum(r['lbfgs_time'] for r in rows):.2f} s (Newton "
                         f"{sum(r['newton_time'] for r in rows):.2f} s).")
    lines.append("")
    for code in ("before", "after"):
        sizes = results.get(code, {}).get("sizes", {})
        if sizes:
            lines.append(f"- jaxpr equations of the minimise stage, cylinder helix, fd2, 64 nodes ({code}): "
                         + ", ".join(f"{m} {n}" for m, n in sizes.items()))
    with open(os.path.join(RESULTS, "lbfgs.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def _count(values):
    out = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out


if __name__ == "__main__":
    sys.exit(main())
