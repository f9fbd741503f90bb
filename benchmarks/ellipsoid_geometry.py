"""What closed-form geometry buys the built-in ellipsoid: program sizes and first calls.

The scene is issue 16's tether scene (tests/test_tether_atlas.py, notebook 02): the
ellipsoid (1, 1.2, 0.8), ReferenceCurve(kappa=0.4, length=1.0), Rod(gamma=0.1, nu=0.5),
tether (0.3, pi/2), heading 0, 32 nodes, Newton, fd2; the unit sphere on the same scene
(radius 1) beside it for comparison. Each revision and surface runs in fresh Python processes with no
persistent cache:

1. program sizes: jaxpr equations (nested jaxprs included) of the minimisation stage, of one
   energy-gradient-Hessian evaluation, of one retraction and of one energy evaluation;
2. first calls: the first `ec.solve` (wall time, its compile part, and the process's CPU
   time for it), the warm solve (median of 15), the first `ec.optimize_tether` and a second
   one (its run time alone). `--repeats` processes per row, the revisions interleaved; the
   table gives the fastest of them (the machine is shared) and the slowest beside it.

`--before REV` measures the library at git revision REV (exported with `git archive`) in
the same run, beside the working tree. Writes benchmarks/results/ellipsoid_geometry.{md,csv}.
Run:  python benchmarks/ellipsoid_geometry.py --before REV
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
NODES = 32
SURFACES = {
    "ellipsoid": "ec.surfaces.ellipsoid(1.0, 1.2, 0.8)",
    "sphere": "ec.surfaces.sphere()",
}

CHILD = r"""
import functools, json, math, resource, sys, time
def cpu():
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime
t0 = time.perf_counter()
import elasticurve as ec
import jax
import jax.numpy as jnp
ec.use_fast_compilation()
jax.config.update("jax_enable_x64", True)
out = dict(import_s=time.perf_counter() - t0, library=ec.__file__)
surface = eval(sys.argv[1])
scene = ec.Scene(surface, ec.ReferenceCurve(kappa=0.4, length=1.0), ec.Rod(gamma=0.1, nu=0.5),
                 tether=(0.3, math.pi / 2), heading=0.0)
nodes = int(sys.argv[2])
if sys.argv[3] == "sizes":
    sys.path.insert(0, sys.argv[4])
    from compile_time import count_equations
    from elasticurve import _newton, _solve
    options = _solve.make_options(nodes, "newton", "fd2", scene=scene)
    start_o, minimise_o, report_o = _solve._stage_options(options)
    x0 = jnp.asarray(_solve.start_nodes(scene, start_o))
    problem, objective = _solve._objective_of(scene, x0, minimise_o)
    x, lam = objective.tether_values, jnp.zeros(objective.n_constraints)
    def size(fn, *args):
        return count_equations(jax.make_jaxpr(fn)(*args).jaxpr)
    out["minimise_eqns"] = size(functools.partial(_solve.minimise, options=minimise_o), problem, x0)
    out["value_grad_hessian_eqns"] = size(lambda y: objective.value_grad_hessian(y, lam), x)
    out["retraction_eqns"] = size(lambda y: objective.retract(y, y), x)
    out["energy_eqns"] = size(lambda y: objective.energy(y), x)
else:
    t, c = time.perf_counter(), cpu()
    sol = ec.solve(scene, nodes=nodes, warn=False)
    out["first_solve_s"] = time.perf_counter() - t
    out["first_solve_cpu_s"] = cpu() - c
    out["first_solve_compile_s"] = float(getattr(sol, "compile_time", float("nan")))
    out["status"] = int(sol.status)
    out["iterations"] = int(sol.iterations)
    out["energy"] = float(sol.energy)
    out["solution_xyz"] = [[float(x) for x in row] for row in sol.xyz]
    warm = []
    for _ in range(15):
        t = time.perf_counter()
        again = ec.solve(scene, nodes=nodes, warn=False)
        warm.append(time.perf_counter() - t)
    out["warm_ms"] = 1e3 * sorted(warm)[len(warm) // 2]
    t, c = time.perf_counter(), cpu()
    freed = ec.optimize_tether(scene, nodes=nodes, warn=False)
    out["tether_first_s"] = time.perf_counter() - t
    out["tether_first_cpu_s"] = cpu() - c
    t = time.perf_counter()
    ec.optimize_tether(scene, nodes=nodes, warn=False)
    out["tether_second_s"] = time.perf_counter() - t
    out["tether_status"] = int(freed.status)
    out["tether_energy"] = float(freed.energy)
    out["tether_u0"] = float(freed.tether[0])
    out["tether_v0"] = float(freed.tether[1])
    out["tether_inner_solves"] = int(freed.inner_solves)
    out["tether_xyz"] = [[float(x) for x in row] for row in freed.solution.xyz]
print(json.dumps(out))
"""


def child(source, surface, mode):
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["PYTHONPATH"] = os.path.abspath(source)
    proc = subprocess.run([sys.executable, "-c", CHILD, SURFACES[surface], str(NODES), mode, HERE],
                          capture_output=True, text=True, timeout=1800, env=env, cwd=tempfile.gettempdir())
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def export(rev, into):
    """The elasticurve package at git revision rev, unpacked under `into`."""
    archive = subprocess.run(["git", "-C", ROOT, "archive", rev, "elasticurve"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", into], input=archive, check=True)
    return into


def span(row, name):
    """The fastest and slowest of a row's runs."""
    return f"{fmt(row[name])} / {fmt(row[name + '_max'])}" if row["runs"] > 1 else fmt(row[name])


def fmt(value, digits=2):
    if value is None or value != value:
        return ""
    if isinstance(value, int):
        return f"{value:,}"
    return f"{value:.{digits}f}"


def compare(rows):
    """Largest |difference| of the solution's and the tether loop's rod (xyz) between the
    first row of each surface and its other rows."""
    first = {}
    for r in rows:
        ref = first.setdefault(r["surface"], r)
        for key in ("solution_xyz", "tether_xyz"):
            r[key.replace("xyz", "dxyz")] = max(abs(a - b) for p, q in zip(r[key], ref[key], strict=True)
                                                for a, b in zip(p, q, strict=True))


def write(rows, before, runs):
    os.makedirs(RESULTS, exist_ok=True)
    compare(rows)
    keys = sorted({k for r in runs for k in r} - {"library", "solution_xyz", "tether_xyz"})
    with open(os.path.join(RESULTS, "ellipsoid_geometry.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["revision", "surface", "repeat"] +
                                [k for k in keys if k not in ("revision", "surface", "repeat")],
                                extrasaction="ignore")
        writer.writeheader()
        writer.writerows(runs)
    lines = [f"# The built-in ellipsoid's geometry: revision {before} against the working tree", "",
             f"Scene: tether (0.3, pi/2), heading 0, ReferenceCurve(kappa=0.4, length=1.0), "
             f"Rod(gamma=0.1, nu=0.5), {NODES} nodes, Newton, fd2; per row the program sizes from one fresh process "
             f"and the calls from {rows[0]['runs']} more (the revisions interleaved), no persistent cache, "
             "`ec.use_fast_compilation()`. Other sessions were compiling on the "
             "2-core machine at the time, so the times may be a little high.", "",
             "Times: the fastest of the row's runs, the slowest after the slash "
             "(first solve: wall time, its compile part, the process's CPU time for it).", "",
             "| revision | surface | minimise (eqns) | value+grad+Hessian (eqns) | retraction (eqns) | energy (eqns) "
             "| first solve (s) | of which compiling (s) | first solve CPU (s) | warm (ms) "
             "| first optimize_tether (s) | its CPU (s) | second optimize_tether (s) "
             "| solve E | iterations | tether E* | tether (u0, v0) | inner solves | max |dxyz| solve / tether |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['revision']} | {r['surface']} | {fmt(r['minimise_eqns'])} | {fmt(r['value_grad_hessian_eqns'])} "
            f"| {fmt(r['retraction_eqns'])} | {fmt(r['energy_eqns'])} | {span(r, 'first_solve_s')} "
            f"| {span(r, 'first_solve_compile_s')} | {span(r, 'first_solve_cpu_s')} | {span(r, 'warm_ms')} "
            f"| {span(r, 'tether_first_s')} | {span(r, 'tether_first_cpu_s')} | {span(r, 'tether_second_s')} "
            f"| {r['energy']:.12e} | {r['iterations']} "
            f"| {r['tether_energy']:.12e} | ({r['tether_u0']:.9f}, {r['tether_v0']:.9f}) | {r['tether_inner_solves']} "
            f"| {r['solution_dxyz']:.1e} / {r['tether_dxyz']:.1e} |")
    lines += ["", "max |dxyz|: the largest difference of the rod's node positions from the first row of the "
              "same surface (the solve's, and the tether loop's final solution)."]
    with open(os.path.join(RESULTS, "ellipsoid_geometry.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--before", default="HEAD", help="git revision of the 'before' rows")
    parser.add_argument("--surfaces", default=",".join(SURFACES), help="comma-separated subset of the surfaces")
    parser.add_argument("--repeats", type=int, default=3, help="fresh processes per row for the first calls")
    args = parser.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as old:
        sources = [(args.before, export(args.before, old)), ("working tree", ROOT)]
        sizes = {}
        for surface in args.surfaces.split(","):
            for label, source in sources:
                print(f"  {label}: {surface}, sizes ...", flush=True)
                sizes[label, surface] = child(source, surface, "sizes")
        for repeat in range(args.repeats):
            for surface in args.surfaces.split(","):
                for label, source in sources:
                    print(f"  {label}: {surface}, first calls {repeat + 1} ...", flush=True)
                    runs.append({"revision": label, "surface": surface, "repeat": repeat, **sizes[label, surface],
                                 **child(source, surface, "calls")})
    write(aggregate(runs), args.before, runs)


TIMES = ("first_solve_s", "first_solve_compile_s", "first_solve_cpu_s", "warm_ms", "tether_first_s",
         "tether_first_cpu_s", "tether_second_s")


def aggregate(runs):
    """One row per revision and surface: the fastest of its runs (the slowest as *_max),
    and its results, which must be the same in every run."""
    rows = []
    for key in dict.fromkeys((r["revision"], r["surface"]) for r in runs):
        mine = [r for r in runs if (r["revision"], r["surface"]) == key]
        row = dict(mine[0])
        for name in TIMES:
            row[name] = min(r[name] for r in mine)
            row[name + "_max"] = max(r[name] for r in mine)
        for name in ("energy", "tether_energy", "tether_u0", "tether_v0", "iterations", "tether_inner_solves"):
            if any(r[name] != row[name] for r in mine):
                raise RuntimeError(f"{key}: {name} differs between runs: {[r[name] for r in mine]}")
        row["runs"] = len(mine)
        rows.append(row)
    return rows


if __name__ == "__main__":
    main()
