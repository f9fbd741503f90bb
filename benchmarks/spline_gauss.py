"""Two Gauss points per knot interval for the spline, and a projected stretch against locking.

Writes benchmarks/results/spline_gauss2.md and spline_gauss2.csv (issue 15). Tables:

* order: the relative energy error at 16, 32, 64 and 128 nodes against a converged
  reference (Chebyshev at 48 nodes, as error_vs_time.py; cross-checked against the
  three-point spline at 256 nodes), the observed order per doubling and Newton's
  iterations, on the default scene (cylinder helix 0.7/0.4) and the issue's saddle helix
  (heading 0.3), for three Gauss points per interval (the library's spline) and two.
* stiff: extensible rods at gamma = 1e-4 on the cylinder and the saddle (heading 0.5, as
  benchmarks/stability.py; and the issue's 0.3) at 32, 64 and 128 nodes, from the default
  start: iterations, against gamma = 0.1 at 64 nodes, and the energy against the
  inextensible limit (the three-point spline's inextensible rod at 128 nodes).
* warm: fd2 and both rules at 64 nodes, the compiled solves called in turn 100 times
  (load from other sessions falls on all alike): minimum and median.
* two stretch points (`--two-stretch-points`): the stretch term alone at 2 Gauss points per
  interval (2(N-3) samples), the bending terms at 3: does the smaller count ease the locking
  without the two-point rule's larger bending error? Patched in as the projections are.
* projected (`--projected`): the stretch term's Lam^2 replaced by its L2 projection onto
  constants (P0) or linear functions (P1) on each knot interval, computed from the interval's
  own Gauss points, so the energy is still a sum of per-interval terms and the Hessian's
  band is unchanged (a B-bar-style rule; with "bending" the bending terms' Lam is the
  projected one too, as an inextensible rod's bending terms use Lam = 1). This is a
  measurement only: the projection is patched into `_energy.evaluate` for this process,
  and such an energy couples the Gauss points of an interval, so its Hessian comes from
  the coloured products (`spline_cost.use_point_hessian(False)`), not the point Hessians.

Run:  python benchmarks/spline_gauss.py [--projected | --two-stretch-points] [--calls 100]
      (under flock /work/bench.lock: the warm table is a timing)
"""

from __future__ import annotations

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import spline_cost  # noqa: E402  (its scenes, writers and the coloured-Hessian hook)

import elasticurve as ec  # noqa: E402
from elasticurve import _bspline, _energy, _programs, _solve, surfaces  # noqa: E402
from elasticurve import _discretisation as disc_mod  # noqa: E402

RESULTS = spline_cost.RESULTS
NODES = (16, 32, 64, 128)
STIFF_NODES = (32, 64, 128)


def saddle(gamma=0.1, extensible=True, heading=0.3):
    return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                    ec.Rod(gamma=gamma, nu=0.5, extensible=extensible), tether=(0.0, 0.0), heading=heading)


SCENES = [("default scene (cylinder helix 0.7/0.4)", spline_cost.cylinder),
          ("saddle helix -1.2/-0.3, heading 0.3", saddle)]
STIFF_SCENES = SCENES[:1] + [("saddle helix -1.2/-0.3, heading 0.5 (stability.py)",
                              lambda gamma=0.1, extensible=True: saddle(gamma, extensible, 0.5))] + SCENES[1:]


# The projected stretch (a measurement only, see the module docstring).
_LIBRARY_EVALUATE = _energy.evaluate
PROJECTION = {"degree": None, "bending": False}  # read at trace time


def _projected(values, weights, q, degree):
    """L2 projection of values (M,) onto polynomials of `degree` on each knot interval, from
    its q Gauss points (weights (M,)): (M,), the projection at the same points."""
    v, w = values.reshape(-1, q), weights.reshape(-1, q)
    x, _ = np.polynomial.legendre.leggauss(q)
    out = jnp.zeros_like(v)
    for k in range(degree + 1):
        p = jnp.asarray(np.polynomial.legendre.Legendre.basis(k)(x))  # orthogonal under Gauss weights
        out = out + (jnp.sum(w * v * p, axis=1) / jnp.sum(w * p * p, axis=1))[:, None] * p
    return out.reshape(-1)


def _stretch_at_two_points(problem, w):
    """Lam^2 and weights at two Gauss points per knot interval, from the coordinates w (N, 2)."""
    from elasticurve._curve_geometry import squared_length
    from elasticurve._discretisation import _apply_rows

    disc, length = problem.discretisation, problem.length
    t, weights = _bspline.gauss_points(w.shape[0], disc.degree, 2)
    rows, first = disc._rows(w.shape[0], t, 1)
    at, dw = _apply_rows(rows[0], first, w), _apply_rows(rows[1], first, w) / length
    a_uu, a_uv, a_vv = problem.surface.first_form(at[:, 0], at[:, 1])
    return squared_length(a_uu, a_uv, a_vv, dw[:, 0], dw[:, 1]), length * jnp.asarray(weights)


def projected_evaluate(problem, nodes):
    evaluated = _LIBRARY_EVALUATE(problem, nodes)
    disc = problem.discretisation
    if PROJECTION["degree"] is None or not isinstance(disc, disc_mod.Spline) or disc.stretch_at_constraints:
        return evaluated
    (first, g1, d1), (second, g2, d2), stretch = evaluated
    if PROJECTION["degree"] == "two points":  # the stretch term alone at 2 Gauss points per interval
        return (first, g1, d1), (second, g2, d2), _energy.StretchSamples(*_stretch_at_two_points(problem, nodes[:, :2]))
    lam_sq = _projected(stretch.lam_sq, stretch.weight, disc.quadrature_points, PROJECTION["degree"])
    if PROJECTION["bending"]:
        lam = jnp.sqrt(jnp.maximum(lam_sq, 1e-300))
        d1, d2 = d1._replace(stretch=lam), d2._replace(stretch=lam)
    return (first, g1, d1), (second, g2, d2), _energy.StretchSamples(lam_sq, stretch.weight)


def configure(projection):
    """Library spline (None) or a projected stretch (degree, bending): fresh programs."""
    degree, bending = projection or (None, False)
    PROJECTION.update(degree=degree, bending=bending)
    _energy.evaluate = projected_evaluate if degree is not None else _LIBRARY_EVALUATE
    spline_cost.use_point_hessian(degree is None)
    _programs._COMPILED.clear()
    jax.clear_caches()


# (label, discretisation, projection)
RULES = [("spline, 3 Gauss points (library)", disc_mod.Spline(), None),
         ("spline, 2 Gauss points", disc_mod.Spline(quadrature_points=2), None)]
PROJECTED = [("spline 3 points, stretch P0 per interval", disc_mod.Spline(), (0, False)),
             ("spline 3 points, stretch P0 per interval, bending with projected Lam", disc_mod.Spline(), (0, True)),
             ("spline 3 points, stretch P1 per interval, bending with projected Lam", disc_mod.Spline(), (1, True))]
TWO_STRETCH_POINTS = [("spline 3 points, the stretch term alone at 2 Gauss points", disc_mod.Spline(),
                       ("two points", False))]


def order_rows(rules):
    rows = []
    for scene_name, make in SCENES:
        configure(None)
        scene = make()
        reference = float(ec.solve(scene, nodes=48, discretisation="chebyshev").energy)
        check = float(ec.solve(scene, nodes=256, discretisation="spline").energy)
        rows.append(dict(table="reference", scene=scene_name, chebyshev_48=reference, spline_256=check,
                         relative_difference=check / reference - 1))
        print(rows[-1], flush=True)
        fd2 = ec.solve(scene, nodes=64)
        rows.append(dict(table="order", scene=scene_name, variant="fd2", nodes=64, iterations=int(fd2.iterations),
                         status=int(fd2.status), energy=float(fd2.energy),
                         relative_error=float(fd2.energy) / reference - 1, order=float("nan")))
        for label, disc, projection in rules:
            configure(projection)
            previous = None
            for n in NODES:
                sol = ec.solve(scene, nodes=n, discretisation=disc, warn=False)
                error = float(sol.energy) / reference - 1
                order = math.log2(abs(previous / error)) if previous else float("nan")  # N doubles
                rows.append(dict(table="order", scene=scene_name, variant=label, nodes=n,
                                 iterations=int(sol.iterations), status=int(sol.status), energy=float(sol.energy),
                                 relative_error=error, order=order))
                previous = error
                print(rows[-1], flush=True)
    configure(None)
    return rows


def stiff_rows(rules):
    rows = []
    for scene_name, make in STIFF_SCENES:
        configure(None)
        limit = ec.solve(make(1e-4, False), nodes=128, discretisation="spline")
        rows.append(dict(table="limit", scene=scene_name, energy=float(limit.energy),
                         iterations=int(limit.iterations), status=int(limit.status)))
        for label, disc, projection in [("fd2", "fd2", None)] + rules:
            configure(projection)
            soft = ec.solve(make(0.1, True), nodes=64, discretisation=disc, warn=False)
            for n in (64,) if disc == "fd2" else STIFF_NODES:
                sol = ec.solve(make(1e-4, True), nodes=n, discretisation=disc, warn=False)
                rows.append(dict(table="stiff", scene=scene_name, variant=label, nodes=n,
                                 iterations=int(sol.iterations), status=int(sol.status),
                                 soft_iterations=int(soft.iterations), energy=float(sol.energy),
                                 above_limit=float(sol.energy) / float(limit.energy) - 1))
                print(rows[-1], flush=True)
    configure(None)
    return rows


def warm_rows(calls, nodes=64):
    """fd2 and both rules, compiled once each, then called in turn `calls` times."""
    configure(None)
    rows = []
    for scene_name, make in SCENES:
        scene = make()
        programs = []
        for label, disc in [("fd2", "fd2")] + [(label, disc) for label, disc, _ in RULES]:
            options = _solve.make_options(nodes, "newton", disc, scene=scene)
            compiled = _solve._solve_compiled.lower(scene, None, options=options).compile()
            programs.append((label, compiled, jax.block_until_ready(compiled(scene, None))))
        rows += spline_cost.alternating_warm_rows("warm", scene_name, scene, nodes, programs, calls)
    return rows


def _status(row):
    return "" if row["status"] == 0 else f", status {row['status']}"


def _e(x):
    return "-" if x != x else f"{x:.2e}"


def write(rows, stem, calls):
    spline_cost._write_csv(rows, stem)
    warm = [r for r in rows if r["table"] == "warm"]
    lines = [spline_cost._preamble("times may be a little high; the warm table's calls alternate, so load "
                                   "falls on all alike." if warm else "only iteration counts and energies here."), ""]
    refs = [r for r in rows if r["table"] == "reference"]
    lines += ["## References (gamma 0.1, nu 0.5, L 1, tether (0, 0))", "",
              "| scene | Chebyshev 48 nodes | spline (3 points) 256 nodes | relative difference |", "|---|---|---|---|"]
    lines += [f"| {r['scene']} | {r['chebyshev_48']:.12e} | {r['spline_256']:.12e} | {_e(r['relative_difference'])} |"
              for r in refs]
    order = [r for r in rows if r["table"] == "order"]
    lines += ["", "## Relative energy error (signed: E/E_ref - 1), order per doubling, Newton iterations", "",
              "| scene | variant | " + " | ".join(f"N={n}" for n in NODES) + " | order 16->32 / 32->64 / 64->128 |",
              "|---|---|" + "---|" * (len(NODES) + 1)]
    for scene in dict.fromkeys(r["scene"] for r in order):
        for variant in dict.fromkeys(r["variant"] for r in order if r["scene"] == scene):
            sel = {r["nodes"]: r for r in order if r["scene"] == scene and r["variant"] == variant}
            cells = [f"{_e(sel[n]['relative_error'])} ({sel[n]['iterations']} it{_status(sel[n])})" if n in sel else ""
                     for n in NODES]
            orders = " / ".join(f"{sel[n]['order']:.2f}" for n in NODES[1:] if n in sel and n // 2 in sel)
            lines.append(f"| {scene} | {variant} | " + " | ".join(cells) + f" | {orders or '-'} |")
    stiff = [r for r in rows if r["table"] == "stiff"]
    if stiff:
        lines += ["", "## Stiff extensible rods, gamma = 1e-4, from the default start: iterations (gamma = 0.1 at 64 "
                  "nodes) and E / E_inextensible - 1 (the limit: the 3-point spline's inextensible rod, 128 nodes)", "",
                  "| scene | variant | " + " | ".join(f"N={n}" for n in STIFF_NODES) + " |",
                  "|---|---|" + "---|" * len(STIFF_NODES)]
        for scene in dict.fromkeys(r["scene"] for r in stiff):
            limit = next(r for r in rows if r["table"] == "limit" and r["scene"] == scene)
            for variant in dict.fromkeys(r["variant"] for r in stiff if r["scene"] == scene):
                sel = {r["nodes"]: r for r in stiff if r["scene"] == scene and r["variant"] == variant}
                cells = [f"{sel[n]['iterations']} ({sel[n]['soft_iterations']}) it{_status(sel[n])}, "
                         f"{_e(sel[n]['above_limit'])}" if n in sel else "" for n in STIFF_NODES]
                lines.append(f"| {scene} | {variant} | " + " | ".join(cells) + " |")
            lines.append(f"| {scene} | inextensible limit | E = {limit['energy']:.10e} ({limit['iterations']} it) "
                         "| | |")
    if warm:
        lines += ["", *spline_cost.warm_table(warm, calls, status=False)]
    with open(os.path.join(RESULTS, f"{stem}.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--projected", action="store_true",
                        help="the projected-stretch rules only (to spline_projected_stretch.{md,csv})")
    parser.add_argument("--two-stretch-points", action="store_true",
                        help="only the stretch term at 2 Gauss points, the rest at 3 (to spline_stretch_two_points.*)")
    parser.add_argument("--calls", type=int, default=100)
    args = parser.parse_args(argv)
    if args.two_stretch_points:
        write(order_rows(TWO_STRETCH_POINTS) + stiff_rows(TWO_STRETCH_POINTS), "spline_stretch_two_points", args.calls)
        return
    if args.projected:
        rows = order_rows(PROJECTED) + stiff_rows(PROJECTED)
        write(rows, "spline_projected_stretch", args.calls)
        return
    rows = order_rows(RULES) + stiff_rows(RULES) + warm_rows(args.calls)
    write(rows, "spline_gauss2", args.calls)


if __name__ == "__main__":
    main()
