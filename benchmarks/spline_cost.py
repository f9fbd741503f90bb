"""What the spline's cost is made of, and what each change of issue 15 buys.

Writes benchmarks/results/spline_cost.md and spline_cost.csv. Three tables:

* pieces: one Newton iteration's parts at a converged point, each its own compiled
  program (median of 30 calls): value and gradient, the derivatives (value, gradient and
  banded Hessian) by the coloured products of `_hessian.banded_hessian` and by the spline's
  point Hessians (`_spline_hessian.derivatives`), the damped factorisation, one retraction
  of a trial step with one and two Gauss-Newton passes (moves of both coordinates,
  tangential ones or frame ones at the Gauss points), and the line search's vmapped pair
  of merit evaluations; fd2's for comparison.
* solves: whole solves (the compiled program `ec.solve` runs, median of warm calls, as
  error_vs_time.py times them) of the default scene, the saddle helix and the stiff rods
  of stability.py, for fd2 and spline variants: the Hessian by coloured products or by
  point Hessians, one or two retraction passes or none, moves of both coordinates,
  tangential ones or frame ones (tangent free, normal damped) at the Gauss points
  (`_objective.RETRACTION_MOVES`), three or two Gauss points.
* torus: issue 15's convergence study on the torus (16-128 nodes) for each kind of
  retraction move: the branch each node count lands on.

The library's `Objective.derivatives` hands a spline to the point Hessians; the variants
that say "coloured Hessian" replace that, for this script only, by the generic coloured
products (`use_point_hessian(False)`), so both are measured on the same code. (Before the
point Hessians were merged the hook went the other way: in runs before 2026-12-15 11:00,
the coloured rows were the library and the point-Hessian rows the hook.)

Run:  python benchmarks/spline_cost.py [--quick | --ab]
      (--ab: the default scene and the saddle helix at 64 nodes, fd2 against the spline's
      variants, 100 alternating warm calls each; and the torus study of fd2 and spline at
      16-512 nodes as `ec.solve` runs it; to spline_cost_ab.{md,csv})
      python benchmarks/spline_cost.py --sizes   (the default scene's stages, fd2 against
      spline: jaxpr equations, XLA kernels, compile CPU; one retraction compiled alone, fd2's
      and the spline's with its two kinds of moves; first solves in fresh processes)
      (--quick: 64 nodes, the two helices and the torus study only; to spline_cost_quick.{md,csv})
      python benchmarks/spline_cost.py --source DIR --suffix before   (DIR's elasticurve:
      the variants it has, written to spline_cost_before.{md,csv})
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import sys
import time

if "--source" in sys.argv:  # measure another checkout's library (before it must be imported)
    sys.path.insert(0, os.path.abspath(sys.argv[sys.argv.index("--source") + 1]))

import elasticurve as ec

ec.use_fast_compilation()

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

jax.config.update("jax_enable_x64", True)

from elasticurve import _discretisation as disc_mod  # noqa: E402
from elasticurve import _newton, _objective, _solve, surfaces  # noqa: E402

try:
    from elasticurve import _spline_hessian  # noqa: E402
except ImportError:  # a checkout before the point Hessians (--source)
    _spline_hessian = None

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
_LIBRARY = _objective.Objective.derivatives  # hands a spline to _spline_hessian (point Hessians)


def _point_derivatives(self, x, lam):
    if isinstance(self.problem.discretisation, disc_mod.Spline) and _spline_hessian is not None:
        return _spline_hessian.derivatives(self, x, lam)
    return _LIBRARY(self, x, lam)


# The generic path for banded schemes (a checkout before it had a name: its derivatives were it).
_COLOURED = getattr(_objective.Objective, "coloured_derivatives", _LIBRARY)


def _coloured_derivatives(self, x, lam):
    """`Objective.derivatives` of a spline by the generic path for banded schemes: 21
    coloured Hessian-vector products of the whole energy (`_hessian.banded_hessian`)."""
    if not isinstance(self.problem.discretisation, disc_mod.Spline):
        return _LIBRARY(self, x, lam)
    return _COLOURED(self, x, lam)


def use_point_hessian(on):
    """Point Hessians (the library's way since they were merged) or the coloured products."""
    _objective.Objective.derivatives = _point_derivatives if on else _coloured_derivatives


def cylinder(gamma=0.1, extensible=True):
    return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                    ec.Rod(gamma=gamma, nu=0.5, extensible=extensible), tether=(0.0, 0.0),
                    heading=math.atan2(0.7, 0.4))


def saddle(gamma=0.1, extensible=True):
    return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                    ec.Rod(gamma=gamma, nu=0.5, extensible=extensible), tether=(0.0, 0.0), heading=0.5)


# Retraction passes (at the Gauss points, where Lam = 1 is imposed); None: no retraction.
LIBRARY_PASSES = (getattr(_objective, "RETRACTION_ITERATIONS", 2),
                  getattr(_objective, "RETRACTION_ITERATIONS_AT_CONSTRAINTS", 2))
# (label, discretisation, point Hessian, retraction passes, moves at the Gauss points)
LIBRARY_MOVES = getattr(_objective, "RETRACTION_MOVES", "both")
VARIANTS = [
    ("fd2", "fd2", False, LIBRARY_PASSES, LIBRARY_MOVES),
    ("spline, coloured Hessian", disc_mod.Spline(), False, LIBRARY_PASSES, "both"),
    ("spline, point Hessian", disc_mod.Spline(), True, LIBRARY_PASSES, "both"),
    ("spline, point Hessian, 1 pass everywhere", disc_mod.Spline(), True, (1, 1), "both"),
    ("spline, point Hessian, tangential retraction", disc_mod.Spline(), True, LIBRARY_PASSES, "tangent"),
    ("spline, point Hessian, tangential, 1 pass everywhere", disc_mod.Spline(), True, (1, 1), "tangent"),
    ("spline, point Hessian, frame retraction", disc_mod.Spline(), True, LIBRARY_PASSES, "frame"),
    ("spline, point Hessian, no retraction", disc_mod.Spline(), True, None, "both"),
    ("spline 2 Gauss points, point Hessian", disc_mod.Spline(quadrature_points=2), True, LIBRARY_PASSES, "both"),
]
if _spline_hessian is None:
    VARIANTS = [("fd2", "fd2", False, LIBRARY_PASSES, "both"),
                ("spline, as at --source", disc_mod.Spline(), False, LIBRARY_PASSES, "both")]


def configure(point_hessian, passes, moves="both"):
    jax.clear_caches()  # the variants differ in code read at trace time
    use_point_hessian(point_hessian)
    _newton.RETRACT = passes is not None
    gauss, constraints = passes or LIBRARY_PASSES
    _objective.RETRACTION_ITERATIONS = gauss
    _objective.RETRACTION_ITERATIONS_AT_CONSTRAINTS = constraints
    _objective.RETRACTION_MOVES = moves


def median_ms(fn, *args, repeats=30, budget=5.0):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
        if sum(times) > budget:
            break
    return 1e3 * statistics.median(times)


def timed_solve(scene, nodes, disc, repeats):
    options = _solve.make_options(nodes, "newton", disc, scene=scene)
    compiled = _solve._solve_compiled.lower(scene, None, options=options).compile()
    raw = jax.block_until_ready(compiled(scene, None))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        raw = jax.block_until_ready(compiled(scene, None))
        times.append(time.perf_counter() - start)
        if sum(times) > 10.0:
            break
    return raw, 1e3 * statistics.median(times), 1e3 * min(times)


def pieces(scene_name, scene, nodes, disc):
    """One iteration's parts at the converged point of `scene`."""
    configure(False, LIBRARY_PASSES)
    options = _solve.make_options(nodes, "newton", disc, scene=scene, linear_solver="banded")
    raw, _, _ = timed_solve(scene, nodes, disc, 1)
    problem = _solve.problem_of(scene, options)
    nodes_out = jnp.stack([raw["u"], raw["v"], raw["phi"]], axis=1)
    objective = _solve.objective_from(problem, nodes_out, options)
    x = objective.tether_values
    lam = jnp.zeros(objective.n_constraints)
    (_, g), hessian = eqx.filter_jit(lambda o, x: o.derivatives(x, lam))(objective, x)
    hessian = hessian.pinned(objective.mask)
    factor, _, _ = _newton.damped_factor(hessian, _newton.scaling(hessian))
    step = -factor.solve(g * objective.mask)
    row = dict(table="pieces", scene=scene_name, nodes=nodes, variant=getattr(disc, "name", disc))
    row["value and gradient"] = median_ms(
        eqx.filter_jit(lambda o, x: jax.value_and_grad(lambda y: o.value(y, lam))(x)), objective, x)
    row["derivatives, coloured"] = median_ms(eqx.filter_jit(lambda o, x: o.derivatives(x, lam)), objective, x)
    if isinstance(disc, disc_mod.Spline) and _spline_hessian is not None:
        row["derivatives, point Hessians"] = median_ms(
            eqx.filter_jit(lambda o, x: _spline_hessian.derivatives(o, x, lam)), objective, x)
        row["jaxpr eqns, coloured"] = len(jax.make_jaxpr(lambda x: objective.derivatives(x, lam))(x).eqns)
        row["jaxpr eqns, point Hessians"] = len(
            jax.make_jaxpr(lambda x: _spline_hessian.derivatives(objective, x, lam))(x).eqns)
    row["damped factor"] = median_ms(
        eqx.filter_jit(lambda h: _newton.damped_factor(h, _newton.scaling(h))[0]), hessian)
    for passes, moves in ((1, "both"), (2, "both"), (2, "tangent"), (2, "frame")) \
            if isinstance(disc, disc_mod.Spline) else ((1, "both"),):
        configure(False, (passes, passes), moves)
        label = f"retraction, {passes} pass{'es' if passes > 1 else ''}"
        label += {"tangent": ", tangential", "frame": ", frame"}.get(moves, "")
        row[label] = median_ms(eqx.filter_jit(lambda o, x, s: o.retract(x, s)), objective, x, step)
    row["merit pair"] = median_ms(
        eqx.filter_jit(lambda o, y: jax.vmap(lambda z: o.merit(z, lam))(y)), objective, jnp.stack([x, x + step]))
    print(row, flush=True)
    return row


def solves(quick):
    rows = []
    references = {}
    cases = [("cylinder helix 0.7/0.4", cylinder(), 64), ("saddle helix -1.2/-0.3", saddle(), 64)]
    if not quick:
        cases += [("cylinder helix 0.7/0.4", cylinder(), 1024)]
        for name, make in (("cylinder", cylinder), ("saddle", saddle)):
            for extensible in (True, False):
                cases.append((f"{name} gamma=0.0001 {'ext' if extensible else 'inext'}",
                              make(1e-4, extensible), 64))
    for name, scene, nodes in cases:
        if name not in references and "gamma" not in name:
            references[name] = float(ec.solve(scene, nodes=48, discretisation="chebyshev").energy)
        for label, disc, point_hessian, passes, moves in VARIANTS:
            if nodes > 64 and label.startswith("spline 2") or (quick and "everywhere" in label):
                continue
            configure(point_hessian, passes, moves)
            raw, warm, warm_min = timed_solve(scene, nodes, disc, 5 if nodes > 64 else 30)
            reference = references.get(name)
            row = dict(table="solves", scene=name, nodes=nodes, variant=label, iterations=int(raw["iterations"]),
                       status=int(raw["status"]), warm_ms=warm, warm_min_ms=warm_min, energy=float(raw["energy"]),
                       relative_error=abs(float(raw["energy"]) / reference - 1) if reference else float("nan"),
                       min_eigenvalue=float(raw["min_eigenvalue"]))
            rows.append(row)
            print(row, flush=True)
    configure(False, LIBRARY_PASSES)
    return rows


def torus_study():
    """Issue 15's convergence study on the torus, spline at 16-128 nodes, for each way the
    retraction moves the control points: does every node count land on one branch?"""
    scene = ec.Scene(surfaces.torus(), ec.ReferenceCurve(kappa=1.5, tau=0.2, length=3.0),
                     ec.Rod(gamma=0.05, nu=0.3), heading=math.pi / 4)
    rows = []
    for moves in ("both", "tangent", "frame"):
        configure(True, LIBRARY_PASSES, moves)
        for nodes in (16, 32, 64, 128):
            raw, _, _ = timed_solve(scene, nodes, disc_mod.Spline(), 1)
            rows.append(dict(table="torus", moves=moves, nodes=nodes, energy=float(raw["energy"]),
                             iterations=int(raw["iterations"]), status=int(raw["status"])))
            print(rows[-1], flush=True)
    configure(False, LIBRARY_PASSES)
    return rows


def saddle_helix():
    """The issue's saddle helix: kbar -1.2, taubar -0.3 on X = (u, v, (u^2 - v^2)/2), heading 0.3."""
    return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                    ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=0.3)


# (label, discretisation, module settings) of the A/B table; settings are read at trace time.
AB_VARIANTS = [
    ("fd2", "fd2", {}),
    ("spline (library: moves of both coordinates, jacobi shift)", "spline", {}),
    ("spline, tangential moves, mass shift", "spline",
     {(_objective, "RETRACTION_MOVES"): "tangent", (_newton, "INDEFINITE_SHIFT"): "mass"}),
    ("spline, tangential moves, jacobi shift", "spline", {(_objective, "RETRACTION_MOVES"): "tangent"}),
    ("spline, frame moves, mass shift", "spline",
     {(_objective, "RETRACTION_MOVES"): "frame", (_newton, "INDEFINITE_SHIFT"): "mass"}),
]


def ab_table(calls=100, nodes=64):
    """Warm solves at `nodes` nodes, the compiled programs of every variant called in turn
    `calls` times (so load from other sessions falls on all alike); minimum and median."""
    rows = []
    for scene_name, scene in (("default scene (cylinder helix 0.7/0.4)", cylinder()),
                              ("saddle helix -1.2/-0.3, heading 0.3", saddle_helix())):
        programs = []
        for label, disc, settings in AB_VARIANTS:
            jax.clear_caches()
            saved = {key: getattr(*key) for key in settings}
            for (module, name), value in settings.items():
                setattr(module, name, value)
            options = _solve.make_options(nodes, "newton", disc, scene=scene)
            compiled = _solve._solve_compiled.lower(scene, None, options=options).compile()
            for (module, name), value in saved.items():
                setattr(module, name, value)
            programs.append((label, compiled, jax.block_until_ready(compiled(scene, None))))
        rows += alternating_warm_rows("ab", scene_name, scene, nodes, programs, calls)
    return rows


def alternating_warm_rows(table, scene_name, scene, nodes, programs, calls):
    """Rows of warm times of compiled solves `programs` [(label, compiled, first raw result)],
    each called in turn `calls` times (so load from other sessions falls on all alike)."""
    times = {label: [] for label, _, _ in programs}
    for _ in range(calls):
        for label, compiled, _ in programs:
            start = time.perf_counter()
            jax.block_until_ready(compiled(scene, None))
            times[label].append(time.perf_counter() - start)
    rows = []
    for label, _, raw in programs:
        rows.append(dict(table=table, scene=scene_name, nodes=nodes, variant=label,
                         iterations=int(raw["iterations"]), status=int(raw["status"]),
                         energy=float(raw["energy"]), warm_min_ms=1e3 * min(times[label]),
                         warm_median_ms=1e3 * statistics.median(times[label])))
        print(rows[-1], flush=True)
    return rows


# (label, discretisation, module settings) of the torus study.
TORUS_VARIANTS = [
    ("fd2 (library)", "fd2", {}),
    ("fd2, mass shift", "fd2", {(_newton, "INDEFINITE_SHIFT"): "mass"}),
    ("spline (library: moves of both coordinates, jacobi shift)", "spline", {}),
    ("spline, tangential moves, mass shift", "spline",
     {(_objective, "RETRACTION_MOVES"): "tangent", (_newton, "INDEFINITE_SHIFT"): "mass"}),
    ("spline, tangential moves, jacobi shift", "spline", {(_objective, "RETRACTION_MOVES"): "tangent"}),
]


def torus_branches(node_counts=(16, 32, 64, 128, 256, 512)):
    """Issue 15's convergence study on the torus through `ec.solve`, per setting (each with
    programs of its own: the process's compiled programs are keyed by the source, not by
    module constants, and this script uses no persistent cache)."""
    from elasticurve import _programs

    scene = ec.Scene(surfaces.torus(), ec.ReferenceCurve(kappa=1.5, tau=0.2, length=3.0),
                     ec.Rod(gamma=0.05, nu=0.3), heading=math.pi / 4)
    rows = []
    for label, disc, settings in TORUS_VARIANTS:
        saved = {key: getattr(*key) for key in settings}
        for (module, name), value in settings.items():
            setattr(module, name, value)
        _programs._COMPILED.clear()
        jax.clear_caches()
        for nodes in node_counts:
            solution = ec.solve(scene, nodes=nodes, discretisation=disc)
            rows.append(dict(table="torus", moves=label, nodes=nodes, energy=float(solution.energy),
                             iterations=int(solution.iterations), status=int(solution.status)))
            print(rows[-1], flush=True)
        for (module, name), value in saved.items():
            setattr(module, name, value)
        _programs._COMPILED.clear()
    return rows


def _write_csv(rows, stem):
    """rows (dicts) to results/STEM.csv, the columns in the order they first appear."""
    os.makedirs(RESULTS, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(os.path.join(RESULTS, f"{stem}.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def _preamble(caveat):
    """The markdown's first line: which library was measured, when, and the machine's load."""
    library = os.path.dirname(os.path.abspath(ec.__file__))
    return (f"Library measured: {library}; run {time.strftime('%Y-%m-%d %H:%M')}. Other sessions were "
            "compiling on this 2-core machine at the time (benchmarks ran one at a time under a lock), so "
            + caveat)


def warm_table(rows, calls, status):
    """Markdown lines of a warm table from `alternating_warm_rows`' rows: each variant's
    minimum and median, and their ratios to fd2's on the same scene (`status`: a column of
    the solve's status too)."""
    status_head, status_rule = (" status |", "---|") if status else ("", "")
    lines = [f"## Warm solves, 64 nodes (ms: minimum and median of {calls} alternating calls)", "",
             f"| scene | variant | iterations |{status_head} energy | warm min | x fd2 | warm median | x fd2 |",
             f"|---|---|---|{status_rule}---|---|---|---|---|"]
    for r in rows:
        fd2 = next(s for s in rows if s["scene"] == r["scene"] and s["variant"] == "fd2")
        status_cell = f" {r['status']} |" if status else ""
        lines.append(f"| {r['scene']} | {r['variant']} | {r['iterations']} |{status_cell} {r['energy']:.12e} "
                     f"| {r['warm_min_ms']:.2f} | {r['warm_min_ms'] / fd2['warm_min_ms']:.2f} "
                     f"| {r['warm_median_ms']:.2f} | {r['warm_median_ms'] / fd2['warm_median_ms']:.2f} |")
    return lines


def write_ab(ab_rows, torus_rows, stem):
    _write_csv(ab_rows + torus_rows, stem)
    lines = [_preamble("times may be a little high; the variants' calls alternate, so load falls on all alike."),
             "", *warm_table(ab_rows, 100, status=True)]
    if torus_rows:
        lines += _torus_table(torus_rows, "`ec.solve` as a user calls it", "setting", 8)
    with open(os.path.join(RESULTS, f"{stem}.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


FIRST_SOLVE = r"""
import math, sys, time
t0, c0 = time.perf_counter(), time.process_time()
import elasticurve as ec
import jax
jax.config.update("jax_enable_x64", True)
scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1),
                 tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4))
t1, c1 = time.perf_counter(), time.process_time()
solution = ec.solve(scene, nodes=64, discretisation=sys.argv[1])
t2, c2 = time.perf_counter(), time.process_time()
print(t2 - t1, c2 - c1, int(solution.iterations))
"""


def program_sizes(repeats=2):
    """The default scene's three stages at 64 nodes, fd2 against spline: jaxpr equations
    (nested ones included, as compile_time.py counts them), XLA's kernels (fusions) and the
    compile's CPU time in this process; then the first `ec.solve` in fresh processes with no
    persistent cache (wall and CPU time), `repeats` of each, alternating."""
    import functools
    import subprocess
    import tempfile

    from compile_time import count_equations

    from elasticurve import _compilation

    rows = []
    scene = cylinder()
    for disc in ("fd2", "spline"):
        options = _solve.make_options(64, "newton", disc, scene=scene)
        start_o, minimise_o, report_o = _solve._stage_options(options)
        x0 = jnp.asarray(_solve.start_nodes(scene, start_o))
        problem, _ = _solve._objective_of(scene, x0, minimise_o)
        result = _solve.minimise(problem, x0, minimise_o)
        stages = [("start", functools.partial(_solve.problem_and_start, options=start_o), (scene,)),
                  ("minimise", functools.partial(_solve.minimise, options=minimise_o), (problem, x0)),
                  ("report", functools.partial(_solve.report, options=report_o),
                   (problem, jnp.asarray(True), result))]
        for stage, fn, args in stages:
            equations = count_equations(jax.make_jaxpr(fn)(*args).jaxpr)
            cpu = time.process_time()
            compiled = _compilation.jit(fn).lower(*args).compile()
            rows.append(dict(table="sizes", variant=disc, stage=stage, equations=equations,
                             kernels=compiled.as_text().count(" fusion("), compile_cpu_s=time.process_time() - cpu))
            print(rows[-1], flush=True)
    # The retraction of one trial compiled alone (its kernels appear in the minimisation stage).
    for label, disc, moves in (("fd2", "fd2", None), ("spline (library: moves of both coordinates)", "spline", None),
                               ("spline, tangential moves", "spline", "tangent")):
        saved = _objective.RETRACTION_MOVES
        if moves is not None:
            _objective.RETRACTION_MOVES = moves
        options = _solve.make_options(64, "newton", disc, scene=scene)
        start_o, minimise_o, _ = _solve._stage_options(options)
        x0 = jnp.asarray(_solve.start_nodes(scene, start_o))
        _, objective = _solve._objective_of(scene, x0, minimise_o)
        x = objective.tether_values
        step = 1e-3 * jnp.sin(jnp.arange(x.shape[0])) * objective.mask
        compiled = jax.jit(lambda o, x, s: o.retract(x, s)).lower(objective, x, step).compile()
        rows.append(dict(table="retraction", variant=label, kernels=compiled.as_text().count(" fusion("),
                         ms=median_ms(compiled, objective, x, step, repeats=300)))
        _objective.RETRACTION_MOVES = saved
        print(rows[-1], flush=True)
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(ec.__file__))))
    env.pop("ELASTICURVE_CACHE_DIR", None)
    for _ in range(repeats):
        for disc in ("fd2", "spline"):
            out = subprocess.run([sys.executable, "-c", FIRST_SOLVE, disc], capture_output=True, text=True,
                                 env=env, cwd=tempfile.gettempdir(), check=True).stdout.split()
            rows.append(dict(table="first solve", variant=disc, wall_s=float(out[0]), cpu_s=float(out[1]),
                             iterations=int(out[2])))
            print(rows[-1], flush=True)
    return rows


def write_sizes(rows, stem):
    _write_csv(rows, stem)
    lines = [_preamble("CPU times may be a little high; the counts are exact."), "",
             "## The default scene's stages at 64 nodes", "",
             "| stage | fd2 equations | spline equations | fd2 kernels | spline kernels | x fd2 | fd2 compile CPU (s) "
             "| spline compile CPU (s) |", "|---|---|---|---|---|---|---|---|"]
    sizes = [r for r in rows if r["table"] == "sizes"]
    for stage in dict.fromkeys(r["stage"] for r in sizes):
        a, b = (next(r for r in sizes if r["stage"] == stage and r["variant"] == d) for d in ("fd2", "spline"))
        lines.append(f"| {stage} | {a['equations']} | {b['equations']} | {a['kernels']} | {b['kernels']} "
                     f"| {b['kernels'] / a['kernels']:.2f} | {a['compile_cpu_s']:.2f} | {b['compile_cpu_s']:.2f} |")
    total = {d: [sum(r[k] for r in sizes if r["variant"] == d) for k in ("equations", "kernels", "compile_cpu_s")]
             for d in ("fd2", "spline")}
    lines.append(f"| all three | {total['fd2'][0]} | {total['spline'][0]} | {total['fd2'][1]} | {total['spline'][1]} "
                 f"| {total['spline'][1] / total['fd2'][1]:.2f} | {total['fd2'][2]:.2f} | {total['spline'][2]:.2f} |")
    lines += ["", "## One retraction of a trial step compiled alone (64 nodes, the default scene's start; ms: median "
              "of up to 300 calls)", "", "| variant | XLA kernels | ms |", "|---|---|---|"]
    for r in rows:
        if r["table"] == "retraction":
            lines.append(f"| {r['variant']} | {r['kernels']} | {r['ms']:.3f} |")
    lines += ["", "## The first `ec.solve` of the default scene in a fresh process, no persistent cache", "",
              "| discretisation | wall (s) | CPU (s) | iterations |", "|---|---|---|---|"]
    for r in rows:
        if r["table"] == "first solve":
            lines.append(f"| {r['variant']} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | {r['iterations']} |")
    with open(os.path.join(RESULTS, f"{stem}.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


def write(piece_rows, solve_rows, stem, torus_rows=()):
    _write_csv(piece_rows + solve_rows + list(torus_rows), stem)
    columns = [k for k in dict.fromkeys(k for r in piece_rows for k in r) if k not in ("table",)]
    lines = [_preamble("times may be a little high."),
             "", "## One iteration's pieces (ms; jaxpr equation counts)", "",
             "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in piece_rows:
        lines.append("| " + " | ".join(_cell(r.get(k)) for k in columns) + " |")
    lines += ["", "## Whole solves (warm ms: median and minimum of the compiled program's calls, up to 30 "
              "at 64 nodes and 5 at 1024; other sessions were compiling on the machine, so the minimum is "
              "the steadier figure)", "",
              "| scene | N | variant | iterations | status | warm median (ms) | x fd2 | warm min (ms) | x fd2 (min) "
              "| relative error | min eigenvalue |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in solve_rows:
        fd2 = next(s for s in solve_rows if (s["scene"], s["nodes"], s["variant"]) == (r["scene"], r["nodes"], "fd2"))
        lines.append(f"| {r['scene']} | {r['nodes']} | {r['variant']} | {r['iterations']} | {r['status']} "
                     f"| {r['warm_ms']:.2f} | {r['warm_ms'] / fd2['warm_ms']:.2f} "
                     f"| {r['warm_min_ms']:.2f} | {r['warm_min_ms'] / fd2['warm_min_ms']:.2f} "
                     f"| {_cell(r['relative_error'])} "
                     f"| {r['min_eigenvalue']:.1e} |")
    if torus_rows:
        lines += _torus_table(torus_rows, "spline, point Hessians", "retraction moves", 6)
    with open(os.path.join(RESULTS, f"{stem}.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


def _torus_table(rows, what, label, digits):
    """Markdown lines of the torus convergence study: one row per setting (`moves`), one
    column per node count, energy / iterations / status."""
    counts = list(dict.fromkeys(r["nodes"] for r in rows))
    lines = ["", "## The torus convergence study (kbar 1.5, taubar 0.2, gamma 0.05, nu 0.3, L 3, heading "
             f"pi/4; {what}): energy / iterations / status", "",
             f"| {label} | " + " | ".join(f"N={n}" for n in counts) + " |", "|---|" + "---|" * len(counts)]
    for moves in dict.fromkeys(r["moves"] for r in rows):
        cells = [f"{r['energy']:.{digits}e} / {r['iterations']} / {r['status']}" for r in rows if r["moves"] == moves]
        lines.append(f"| {moves} | " + " | ".join(cells) + " |")
    return lines


def _cell(value):
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if value != value else (f"{value:.1e}" if abs(value) < 1e-2 else f"{value:.3f}")
    return str(value)


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--source", help="a checkout whose elasticurve/ to measure (see the module docstring)")
    parser.add_argument("--suffix", default="", help="output name suffix, e.g. before")
    parser.add_argument("--ab", action="store_true",
                        help="only the A/B table of warm solves and the torus study of fd2 and spline "
                             "(to spline_cost_ab.{md,csv})")
    parser.add_argument("--sizes", action="store_true",
                        help="only the program sizes and first solves of fd2 and spline (spline_cost_sizes.*)")
    args = parser.parse_args(argv)
    if args.sizes:
        write_sizes(program_sizes(), "spline_cost_sizes")
        return
    if args.ab:
        write_ab(ab_table(), torus_branches(), "spline_cost_ab" + (f"_{args.suffix}" if args.suffix else ""))
        return
    piece_rows = []
    for nodes in (64,) if args.quick else (64, 1024):
        for name, scene in (("cylinder helix 0.7/0.4", cylinder()), ("saddle helix -1.2/-0.3", saddle())):
            for disc in ("fd2", disc_mod.Spline()):
                piece_rows.append(pieces(name, scene, nodes, disc))
    solve_rows = solves(args.quick)
    torus_rows = [] if _spline_hessian is None else torus_study()
    suffix = args.suffix or ("quick" if args.quick else "")
    write(piece_rows, solve_rows, "spline_cost" + (f"_{suffix}" if suffix else ""), torus_rows)


if __name__ == "__main__":
    main()
