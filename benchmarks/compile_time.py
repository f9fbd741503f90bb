"""Time to the first answer: program sizes per stage, and first calls in fresh processes.

1. Program sizes: jaxpr equations (nested jaxprs included) of each stage of a solve, and of
   the pieces inside one Newton iteration, for two built-in surfaces (one with an atlas, the
   sphere), a user-defined one and a surface of revolution (autodiff geometry in two charts).
2. First calls: each scene in its own Python process with no persistent cache (a first call
   is only first once): import, the first Scene (the lazy import of the surfaces and the
   tether's check), the first `ec.solve` (wall time, and the solution's own
   split into compiling and solving), `init=` from that solution, a solve with another
   rtol and max_iterations (arguments of the compiled stages), the warm solve, and for
   some scenes the first `equilibrium_energy`, its `jax.grad`, the first `sweep` and the first
   `optimize_tether` (each with a second call beside it, which is its run time alone), the
   state pool's first sweep (engine="batched") and the same sweep with another rtol and
   budget, and the tether loop with other inner and outer tolerances (the limits are
   arguments of those programs too).
3. The persistent cache: the default scene solved by a second process that finds the first
   one's compiled programs in `ec.enable_cache(dir)`.

`--source DIR` runs part 2 and 3 against another checkout of elasticurve (the "before"
column of benchmarks/README.md); the child processes use only the public API.

Writes benchmarks/results/compile_time.md and compile_time.csv (or compile_time_SUFFIX.*).
Run:  python benchmarks/compile_time.py [--source DIR --suffix before] [--only EXTRA --suffix NAME]
      [--cache-only --suffix NAME]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")

SCENES = {
    "cylinder (built-in)": "ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), "
                           "ec.Rod(gamma=0.1), tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4))",
    "sphere (built-in)": "ec.Scene(ec.surfaces.sphere(), ec.ReferenceCurve(kappa=1.5), ec.Rod(gamma=0.1), "
                         "tether=(1.0, 0.0), heading=0.0)",
    "user saddle": "ec.Scene(ec.Surface(lambda u, v: jnp.array([u, v, 0.5 * (u**2 - v**2)])), "
                   "ec.ReferenceCurve(kappa=-1.2, tau=-0.3), ec.Rod(gamma=0.1), tether=(0.0, 0.0), heading=0.3)",
    "user ellipsoid": "ec.Scene(ec.Surface(lambda u, v: jnp.array([1.5 * jnp.sin(u) * jnp.cos(v), "
                      "jnp.sin(u) * jnp.sin(v), 0.7 * jnp.cos(u)])), ec.ReferenceCurve(kappa=1.0, length=2.0), "
                      "ec.Rod(gamma=0.1), tether=(math.pi / 2, 0.3), heading=math.pi / 2)",
    "inextensible (cylinder)": "ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), "
                               "ec.Rod(gamma=0.1, extensible=False), tether=(0.0, 0.0), heading=1.0)",
    # a built-in surface with autodiff geometry in two charts: the pear rod over the pole
    "pear (built-in revolution)": "ec.Scene(ec.surfaces.revolution(lambda c, e: 1.0 + e * c**2 + 0.1 * e * c**3, "
                                  "{'e': 0.3}), ec.ReferenceCurve(kappa=0.5, length=2.0), ec.Rod(gamma=0.05), "
                                  "tether=(0.05, 0.0), heading=math.pi)",
}
# (scene, solve keywords, extras measured after the solve)
CASES = [
    ("cylinder (built-in)", {}, ("sweep", "tether")),
    ("sphere (built-in)", {}, ("estar", "tether")),  # an atlas: the tether is re-charted
    ("sphere (built-in)", {}, ("estar_kappa",)),  # jax.grad of E*(kappa) from a Python float
    ("user saddle", {}, ()),
    ("user ellipsoid", {}, ("estar",)),
    ("user saddle", {"discretisation": "chebyshev", "nodes": 16}, ()),
    ("inextensible (cylinder)", {}, ()),
    ("pear (built-in revolution)", {"nodes": 32}, ()),
]

CHILD = r"""
import json, math, sys, time
t0 = time.perf_counter()
import elasticurve as ec
import jax
import jax.numpy as jnp
if sys.argv[5] != "plain":  # "plain": a user's process that sets no XLA flag
    ec.use_fast_compilation()
jax.config.update("jax_enable_x64", True)
cache = sys.argv[3]
if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
out = dict(import_s=time.perf_counter() - t0)
t = time.perf_counter()
scene = eval(sys.argv[1])
out["scene_s"] = time.perf_counter() - t
kw = json.loads(sys.argv[2])
kw.setdefault("nodes", 64)
t = time.perf_counter()
sol = ec.solve(scene, warn=False, **kw)
out["first_solve_s"] = time.perf_counter() - t
out["first_solve_compile_s"] = getattr(sol, "compile_time", float("nan"))
out["first_solve_solving_s"] = sol.time
out["status"] = int(sol.status)
out["energy"] = float(sol.energy)
t = time.perf_counter()
ec.solve(scene, init=sol.nodes, warn=False, **kw)
out["init_solve_s"] = time.perf_counter() - t
t = time.perf_counter()  # other tolerances and budget: arguments of the compiled stages
ec.solve(scene, warn=False, **(kw | dict(rtol=1e-10, max_iterations=400)))
out["limits_solve_s"] = time.perf_counter() - t
warm = []
for _ in range(15):
    t = time.perf_counter()
    ec.solve(scene, warn=False, **kw)
    warm.append(time.perf_counter() - t)
out["warm_ms"] = 1e3 * sorted(warm)[len(warm) // 2]
extras = sys.argv[4].split(",") if sys.argv[4] else []
def twice(label, fn):
    t = time.perf_counter(); value = fn(); out[label + "_first_s"] = time.perf_counter() - t
    t = time.perf_counter(); fn(); out[label + "_second_s"] = time.perf_counter() - t
    return value
if "estar" in extras:
    twice("estar", lambda: float(ec.equilibrium_energy(scene, nodes=kw["nodes"])))
    twice("grad", lambda: jax.block_until_ready(jax.grad(ec.equilibrium_energy)(scene, nodes=kw["nodes"])))
if "estar_kappa" in extras:  # a user's pattern: dE*/dkappa, kappa handed to jax.grad as a Python float
    def energy_of(kappa):
        ref = ec.ReferenceCurve(kappa=kappa, tau=scene.reference.tau, length=scene.reference.length)
        return ec.equilibrium_energy(ec.Scene(scene.surface, ref, scene.rod, tether=scene.tether,
                                              heading=scene.heading), nodes=kw["nodes"])
    kappa = float(scene.reference.kappa)
    twice("estar", lambda: float(energy_of(kappa)))
    twice("grad", lambda: float(jax.grad(energy_of)(kappa)))
if "sweep" in extras:
    import numpy as np
    twice("sweep", lambda: ec.sweep(scene, {"kappa": np.linspace(0.5, 0.9, 4)}, nodes=kw["nodes"],
                                    progress=False, warn=False))
    # The state pool (engine="batched", the default from 500 elements): its own programs,
    # then the same sweep with other tolerances and budget (arguments of those programs).
    def pooled(**limits):
        return ec.sweep(scene, {"kappa": np.linspace(0.5, 0.9, 4)}, nodes=kw["nodes"], engine="batched",
                        progress=False, warn=False, **limits)
    t = time.perf_counter(); pooled(); out["pool_first_s"] = time.perf_counter() - t
    t = time.perf_counter(); pooled(rtol=1e-10, max_iterations=400); out["pool_limits_s"] = time.perf_counter() - t
if "tether" in extras:
    twice("tether", lambda: ec.optimize_tether(scene, nodes=kw["nodes"], warn=False))
    t = time.perf_counter()  # the inner and outer tolerances: arguments of the loop's programs
    ec.optimize_tether(scene, nodes=kw["nodes"], warn=False, rtol=1e-10, outer_rtol=1e-8)
    out["tether_limits_s"] = time.perf_counter() - t
print(json.dumps(out))
"""


def child(source, scene, keywords, extras, cache="", plain=False):
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if plain:
        env.pop("XLA_FLAGS", None)
    if source:
        env["PYTHONPATH"] = os.path.abspath(source)
    proc = subprocess.run([sys.executable, "-c", CHILD, SCENES[scene], json.dumps(keywords), cache,
                           ",".join(extras), "plain" if plain else "flags"], capture_output=True, text=True,
                          timeout=1200, env=env, cwd=tempfile.gettempdir())
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def count_equations(jaxpr) -> int:
    """Equations of a jaxpr, the jaxprs nested in its loops and branches included."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for param in eqn.params.values():
            for item in param if isinstance(param, (tuple, list)) else (param,):
                inner = getattr(item, "jaxpr", None)
                inner = getattr(inner, "jaxpr", inner)
                if inner is not None and hasattr(inner, "eqns"):
                    n += count_equations(inner)
    return n


def program_sizes():
    """Jaxpr equations of each stage and of the pieces of one Newton iteration."""
    import functools
    import math

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import elasticurve as ec
    from elasticurve import _compilation, _newton, _solve
    from elasticurve._fields import node_fields

    rows = []
    for name in ("cylinder (built-in)", "sphere (built-in)", "user saddle", "pear (built-in revolution)"):
        scene = eval(SCENES[name], {"ec": ec, "jnp": jnp, "math": math})
        rows += _sizes_of(name, scene, jax, jnp, _newton, _solve, node_fields, functools, _compilation)
    return rows


def _sizes_of(name, scene, jax, jnp, _newton, _solve, node_fields, functools, ec_compilation):
    if True:
        options = _solve.make_options(64, "newton", "fd2", scene=scene)
        start_o, minimise_o, report_o = _solve._stage_options(options)
        x0 = jnp.asarray(_solve.start_nodes(scene, start_o))
        problem, objective = _solve._objective_of(scene, x0, minimise_o)
        x, lam = objective.tether_values, jnp.zeros(objective.n_constraints)
        state = _newton.newton_init(objective, x, lam)
        newton = minimise_o.solver
        result = _solve.minimise(problem, x0, minimise_o)
        hessian = objective.value_grad_hessian(x, lam)[1]
        s_nodes = problem.discretisation.nodes(scene.reference.length, 64)

        def size(fn, *args):
            return count_equations(jax.make_jaxpr(fn)(*args).jaxpr)

        pieces = {
            "stage 1: problem and start (three shots, their energies, resolution)":
                size(functools.partial(_solve.problem_and_start, options=start_o), scene),
            "stage 2: minimise (the Newton loop)":
                size(functools.partial(_solve.minimise, options=minimise_o), problem, x0),
            "stage 3: report (certificate, status, fields)": size(functools.partial(_solve.report, options=report_o),
                                                                  problem, jnp.asarray(True), result),
            "  one Newton iteration": size(lambda st: newton.step(objective, st), state),
            "    energy, gradient and banded Hessian": size(lambda y: objective.value_grad_hessian(y, lam), x),
            "    line-search trial (merit of two trials)": size(lambda y: jax.vmap(lambda z: objective.merit(z, lam))(
                jnp.stack([y, y])), x),
            "    retraction of a trial": size(lambda y: objective.retract(y, y), x),
            "    escape direction, and the certificate when it stops (inverse iteration)": size(
                lambda h: _newton.leftmost_direction(h.cholesky()[0], h, _newton.scaling(h), objective.mask,
                                                     _newton.INVERSE_ITERATIONS), hessian),
            "  result after the loop": size(lambda st: _newton.newton_result(objective, st), state),
            "  fields": size(lambda y: node_fields(problem, objective.nodes(y), jnp.zeros(63),
                                                   scene.reference.kappa_at(s_nodes),
                                                   scene.reference.tau_at(s_nodes)), x),
            "one energy evaluation": size(lambda y: objective.energy(y), x),
        }
        # What XLA makes of the three stages: its compiled kernels (fusions), each of which
        # goes through XLA's code generation and LLVM on its own; their count drives XLA's time.
        stage_args = [(functools.partial(_solve.problem_and_start, options=start_o), (scene,)),
                      (functools.partial(_solve.minimise, options=minimise_o), (problem, x0)),
                      (functools.partial(_solve.report, options=report_o), (problem, jnp.asarray(True), result))]
        for label, (fn, args) in zip(("stage 1", "stage 2", "stage 3"), stage_args, strict=True):
            compiled = ec_compilation.jit(fn).lower(*args).compile()
            pieces[f"XLA kernels (fusions) of {label}"] = compiled.as_text().count(" fusion(")
        return [dict(scene=name, piece=piece, equations=n) for piece, n in pieces.items()]


def first_calls(source, only="", cache_only=False):
    """Every case in a fresh process; with `only`, just the cases measuring that extra;
    with `cache_only`, just the persistent cache's cases, each later process three times."""
    rows = []
    for scene, keywords, extras in ([] if cache_only else CASES):
        if only and only not in extras:
            continue
        label = scene + ("".join(f", {k}={v}" for k, v in keywords.items()))
        if "estar_kappa" in extras:
            label += ", E*(kappa) and jax.grad of it from a Python float"
        print(f"  {label} ...", flush=True)
        rows.append(dict(case=label, **child(source, scene, keywords, extras)))
    if only:
        return rows
    if not source and not cache_only:  # the library's own compile options, with no XLA_FLAGS set by anyone
        print("  cylinder (built-in), no use_fast_compilation ...", flush=True)
        rows.append(dict(case="cylinder (built-in), a plain process (no use_fast_compilation, no XLA_FLAGS)",
                         **child(source, "cylinder (built-in)", {}, (), plain=True)))
    later = 3 if cache_only else 1
    # the built-in cylinder, and a user's function (stored by what it computes)
    for scene in ("cylinder (built-in)", "user saddle"):
        print(f"  {scene}, persistent cache ...", flush=True)
        with tempfile.TemporaryDirectory() as cache:
            rows.append(dict(case=f"{scene}, persistent cache: first process",
                             **child(source, scene, {}, (), cache)))
            for k in range(later):
                rows.append(dict(case=f"{scene}, persistent cache: {('second', 'third', 'fourth')[k]} process",
                                 **child(source, scene, {}, (), cache)))
    return rows


def fmt(value, scale=1.0, digits=2):
    if value is None or value != value:
        return ""
    return f"{value * scale:.{digits}f}"


def write(rows, sizes, suffix):
    os.makedirs(RESULTS, exist_ok=True)
    stem = "compile_time" + (f"_{suffix}" if suffix else "")
    keys = sorted({k for r in rows for k in r})
    with open(os.path.join(RESULTS, stem + ".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["case"] + [k for k in keys if k != "case"])
        writer.writeheader()
        writer.writerows(rows)
    lines = ["# First calls, each case in a fresh process (2-core CPU, no GPU, 64 nodes unless said)", "",
             "| case | import (s) | first Scene (s) | first solve (s) | of which compiling (s) | init= after it (s) "
             "| new rtol and max_iterations after it (s) | warm (ms) "
             "| E* first / second (s) | grad E* first / second (s) | sweep first / second (s) "
             "| batched sweep first / new rtol and max_iterations (s) "
             "| tether first / second / new rtol and outer_rtol (s) | status |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    def pair(r, k):
        return f"{fmt(r.get(k + '_first_s'))} / {fmt(r.get(k + '_second_s'))}" if k + "_first_s" in r else ""

    def after(r, k):
        return f" / {fmt(r.get(k + '_limits_s'), digits=3)}" if k + "_limits_s" in r else ""

    for r in rows:
        lines.append(f"| {r['case']} | {fmt(r['import_s'])} | {fmt(r.get('scene_s'))} | {fmt(r['first_solve_s'])} | "
                     f"{fmt(r.get('first_solve_compile_s'))} | {fmt(r['init_solve_s'], digits=3)} | "
                     f"{fmt(r.get('limits_solve_s'), digits=3)} | "
                     f"{fmt(r['warm_ms'], digits=2)} | {pair(r, 'estar')} | {pair(r, 'grad')} | {pair(r, 'sweep')} | "
                     f"{fmt(r.get('pool_first_s'))}{after(r, 'pool')} | {pair(r, 'tether')}{after(r, 'tether')} | "
                     f"{r['status']} |")
    if sizes:
        lines += ["", "# Program sizes (jaxpr equations, nested jaxprs included, and XLA's kernels; "
                  "64 nodes, Newton, fd2)", "",
                  "| piece | " + " | ".join(sorted({s['scene'] for s in sizes})) + " |",
                  "|---|" + "---|" * len({s['scene'] for s in sizes})]
        for piece in dict.fromkeys(s["piece"] for s in sizes):
            values = {s["scene"]: s["equations"] for s in sizes if s["piece"] == piece}
            lines.append(f"| {piece} | " + " | ".join(str(values[k]) for k in sorted(values)) + " |")
    with open(os.path.join(RESULTS, stem + ".md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--source", default="", help="another checkout to measure (its directory)")
    parser.add_argument("--suffix", default="", help="suffix of the result files")
    parser.add_argument("--only", default="", help="only the cases measuring this extra (e.g. estar_kappa)")
    parser.add_argument("--cache-only", action="store_true",
                        help="only the persistent cache's cases, each later process three times")
    args = parser.parse_args()
    sizes = [] if args.source or args.only or args.cache_only else program_sizes()
    write(first_calls(args.source, args.only, args.cache_only), sizes, args.suffix)


if __name__ == "__main__":
    main()
