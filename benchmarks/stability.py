"""Stiff, extreme and long scenes: does every solve converge, and what does it cost?

Writes benchmarks/results/stability.md and stability.csv: one row per scene with
converged, status, iterations, warm time, energy, final gradient norm, largest H/K
residual, stretch range and whether anything is NaN. Checks the targets: every row
converges; iterations at gamma = 1e-4 at most 3x those at gamma = 1e-1; no NaN; the
inextensible stretch within 1e-8 of 1.

Run:  python benchmarks/stability.py [--quick] [--discretisation spline --name stability_spline]
      [--point-hessian]   (the spline's point Hessians; the library's own way since they were
      merged, kept for runs of older checkouts)  [--retraction-moves both|tangent|frame]
      [--indefinite-shift jacobi|mass]   (_newton.INDEFINITE_SHIFT)  [--retraction-passes K]
      [--quadrature-points K]   (spline: K Gauss points per knot interval; the name "spline"
      then stands for Spline(quadrature_points=K) in this process)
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
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from elasticurve import _discretisation, surfaces  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
COARSE_NODES = 32  # a failed row is retried from a solve at this many nodes


def grid(quick=False):
    """(group, label, scene, nodes)."""
    rows = []
    cyl, saddle = surfaces.cylinder(), surfaces.hyperbolic_paraboloid()
    helix = ec.ReferenceCurve(kappa=0.7, tau=0.4)
    saddle_helix = ec.ReferenceCurve(kappa=-1.2, tau=-0.3)
    gammas = [1e-1, 1e-4] if quick else [1e-1, 1e-2, 1e-3, 1e-4]
    for surface, ref, tether, heading in [(cyl, helix, (0.0, 0.0), math.atan2(0.7, 0.4)),
                                          (saddle, saddle_helix, (0.0, 0.0), 0.5)]:
        for extensible in (True, False):
            for gamma in gammas:
                scene = ec.Scene(surface, ref, ec.Rod(gamma=gamma, nu=0.5, extensible=extensible),
                                 tether=tether, heading=heading)
                rows.append(("gamma", f"{surface.name} gamma={gamma:g} {'ext' if extensible else 'inext'}",
                             scene, 64))
    for nu in [-0.9, 0.0, 0.25, 0.5]:
        rows.append(("nu", f"cylinder helix nu={nu}",
                     ec.Scene(cyl, helix, ec.Rod(gamma=0.1, nu=nu), heading=math.atan2(0.7, 0.4)), 64))
    for kappa in [0.0, 0.01, 1.0, 10.0, 50.0]:
        for tau in ([0.4] if quick else [0.4, 10.0]):
            rows.append(("kappa/tau", f"cylinder kbar={kappa} taubar={tau}",
                         ec.Scene(cyl, ec.ReferenceCurve(kappa=kappa, tau=tau), ec.Rod(gamma=0.1, nu=0.5),
                                  heading=math.atan2(kappa, tau)), 128 if kappa >= 10 else 64))
    rows.append(("kappa/tau", "saddle kbar=1 taubar=10",
                 ec.Scene(saddle, ec.ReferenceCurve(kappa=1.0, tau=10.0), ec.Rod(gamma=0.1, nu=0.5),
                          heading=0.3), 128))
    long_nodes = 256
    rows.append(("long", "cylinder circle L=20 (3 wraps)",
                 ec.Scene(cyl, ec.ReferenceCurve(kappa=1.0, length=20.0), ec.Rod(gamma=0.1 / 20, nu=0.5),
                          heading=math.pi / 2), long_nodes))
    rows.append(("long", "cylinder helix 0.7/0.4 L=20",
                 ec.Scene(cyl, ec.ReferenceCurve(kappa=0.7, tau=0.4, length=20.0), ec.Rod(gamma=0.1 / 20, nu=0.5),
                          heading=math.atan2(0.7, 0.4)), long_nodes))
    t = math.pi / 3
    rows.append(("long", "sphere latitude L=20 (3.7 wraps)",
                 ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1 / math.sin(t), length=20.0),
                          ec.Rod(gamma=0.1 / 20, nu=0.5), tether=(t, 0.0), heading=math.pi / 2), long_nodes))
    rows.append(("long", "sphere kbar=1.5 L=20 inext",
                 ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.5, tau=0.2, length=20.0),
                          ec.Rod(gamma=0.1 / 20, nu=0.5, extensible=False), tether=(1.0, 0.0), heading=1.2),
                 long_nodes))
    for heading in (0.0, math.pi / 2):
        rows.append(("pole", f"sphere tether 1e-6 from the pole, heading {heading:.2f}",
                     ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.2, tau=0.1), ec.Rod(gamma=0.1, nu=0.5),
                              tether=(1e-6, 0.0), heading=heading), 64))
    for v0 in (8.0, -8.0):
        rows.append(("catenoid", f"catenoid kbar=1 at v0={v0}",
                     ec.Scene(surfaces.catenoid(), ec.ReferenceCurve(kappa=1.0), ec.Rod(gamma=0.1, nu=0.5),
                              tether=(0.0, v0), heading=0.0), 64))
    for nodes in ([256, 1024] if quick else [256, 1024, 2048]):
        for extensible in (True, False):
            rows.append(("nodes", f"cylinder helix N={nodes} {'ext' if extensible else 'inext'}",
                         ec.Scene(cyl, helix, ec.Rod(gamma=0.1, nu=0.5, extensible=extensible),
                                  heading=math.atan2(0.7, 0.4)), nodes))
    return rows


def measure(scene, nodes, init=None, discretisation=None):
    options = {} if discretisation is None else {"discretisation": discretisation}
    ec.solve(scene, nodes=nodes, init=init, warn=False, **options)  # compile
    sol = ec.solve(scene, nodes=nodes, init=init, warn=False, **options)
    arrays = [np.asarray(getattr(sol, k)) for k in ("u", "v", "phi", "stretch", "k_g", "k_n", "tau_g", "xyz")]
    lam = np.asarray(sol.stretch)
    return dict(
        converged=bool(sol.converged), status=int(sol.status), message=sol.message,
        iterations=int(sol.iterations), time_ms=1e3 * sol.time, energy=float(sol.energy),
        grad_norm=float(sol.grad_norm), energy_error_estimate=float(sol.energy_error_estimate),
        hk_residual=max(float(sol.h_residual), float(sol.k_residual)),
        stretch_min=float(lam.min()), stretch_max=float(lam.max()),
        any_nan=not all(np.all(np.isfinite(a)) for a in arrays) or not np.isfinite(float(sol.energy)),
        inextensible=not scene.rod.extensible,
    )


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--discretisation", default=None, help="default: the library's default")
    parser.add_argument("--name", default="stability", help="output file name stem in results/")
    parser.add_argument("--point-hessian", action="store_true",
                        help="spline: derivatives from point Hessians (installs the hook spline_cost.py proposes)")
    parser.add_argument("--retraction-moves", choices=("both", "tangent", "frame"), default=None,
                        help="spline: how the retraction moves the control points at the Gauss points")
    parser.add_argument("--indefinite-shift", choices=("jacobi", "mass"), default=None,
                        help="Newton's shift where H is indefinite (_newton.INDEFINITE_SHIFT)")
    parser.add_argument("--retraction-passes", type=int, default=None,
                        help="spline: Gauss-Newton passes of the retraction at the Gauss points "
                             "(_objective.RETRACTION_ITERATIONS)")
    parser.add_argument("--quadrature-points", type=int, default=None,
                        help="spline: Gauss points per knot interval (Spline.quadrature_points)")
    args = parser.parse_args(argv)
    if args.quadrature_points:
        _discretisation.DISCRETISATIONS["spline"] = _discretisation.Spline(quadrature_points=args.quadrature_points)
    if args.retraction_passes:
        from elasticurve import _objective

        _objective.RETRACTION_ITERATIONS = args.retraction_passes
    if args.indefinite_shift:
        from elasticurve import _newton

        _newton.INDEFINITE_SHIFT = args.indefinite_shift
    if args.retraction_moves:
        from elasticurve import _objective

        _objective.RETRACTION_MOVES = args.retraction_moves
    if args.point_hessian:
        import spline_cost

        spline_cost.use_point_hessian(True)
    os.makedirs(RESULTS, exist_ok=True)
    rows = []
    disc = args.discretisation
    for group, label, scene, nodes in grid(args.quick):
        row = dict(group=group, scene=label, nodes=nodes) | measure(scene, nodes, discretisation=disc)
        rows.append(row)
        print(f"{label:52s} N={nodes:5d} conv={row['converged']!s:5s} it={row['iterations']:4d} "
              f"{row['time_ms']:8.1f} ms E={row['energy']:.3e} |g|={row['grad_norm']:.1e} "
              f"H/K={row['hk_residual']:.0e} Lam=[{row['stretch_min']:.6f},{row['stretch_max']:.6f}] "
              f"nan={row['any_nan']} {'' if row['converged'] else row['message']}", flush=True)
        if not row["converged"] and nodes > COARSE_NODES:
            # The documented remedy: solve coarse, resample, solve fine (README).
            options = {} if disc is None else {"discretisation": disc}
            coarse = ec.solve(scene, nodes=COARSE_NODES, warn=False, **options)
            start = ec.resample(coarse, nodes, **options)
            if np.all(np.isfinite(start)):
                retry = measure(scene, nodes, init=start, discretisation=disc)
            else:  # nothing to start from: the row says so instead of passing NaN as init
                nan = float("nan")
                retry = dict(converged=False, status=int(coarse.status),
                             message=f"no coarse-to-fine start: the {COARSE_NODES}-node solve ended with "
                                     f"non-finite nodes ({coarse.message})",
                             iterations=int(coarse.iterations), time_ms=nan, energy=nan, grad_norm=nan,
                             energy_error_estimate=nan, hk_residual=nan, stretch_min=nan, stretch_max=nan,
                             any_nan=True, inextensible=not scene.rod.extensible)
            rows.append(dict(group=group, scene=f"{label}, coarse-to-fine from {COARSE_NODES} nodes",
                             nodes=nodes) | retry)
            print(f"  coarse-to-fine from {COARSE_NODES}: conv={retry['converged']} it={retry['iterations']} "
                  f"E={retry['energy']:.3e} {'' if retry['converged'] else retry['message']}", flush=True)
    with open(os.path.join(RESULTS, f"{args.name}.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    write_markdown(rows, args.name, disc, args.point_hessian, args.retraction_moves, args.indefinite_shift,
                   args.retraction_passes, args.quadrature_points)


def write_markdown(rows, name="stability", discretisation=None, point_hessian=False, moves=None, shift=None,
                   passes=None, quadrature_points=None):
    lines = ["| scene | N | converged | iterations | time (ms) | energy | grad norm | H/K residual | stretch range |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['nodes']} | {'yes' if r['converged'] else 'NO: ' + r['message']} "
                     f"| {r['iterations']} | {r['time_ms']:.1f} | {r['energy']:.4e} | {r['grad_norm']:.1e} "
                     f"| {r['hk_residual']:.0e} | [{r['stretch_min']:.8f}, {r['stretch_max']:.8f}] |")
    targets = ["", "Targets:"]
    first = [r for r in rows if "coarse-to-fine" not in r["scene"]]
    retried = [r for r in rows if "coarse-to-fine" in r["scene"]]
    targets.append(f"- every row converges: {sum(r['converged'] for r in first)}/{len(first)} from the default "
                   f"start; {sum(r['converged'] for r in retried)}/{len(retried)} of the failed ones from a "
                   f"coarse-to-fine start")
    targets.append(f"- no NaN anywhere: {'yes' if not any(r['any_nan'] for r in rows) else 'NO'}")
    for prefix in ("cylinder", "hyperbolic_paraboloid"):
        for kind in ("ext", "inext"):
            stiff = [r for r in rows if r["scene"] == f"{prefix} gamma=0.0001 {kind}"]
            soft = [r for r in rows if r["scene"] == f"{prefix} gamma=0.1 {kind}"]
            if stiff and soft:
                ratio = stiff[0]["iterations"] / max(soft[0]["iterations"], 1)
                targets.append(f"- {prefix} {kind}: iterations at gamma=1e-4 / gamma=1e-1 = "
                               f"{stiff[0]['iterations']}/{soft[0]['iterations']} = {ratio:.2f} (target <= 3)")
    inext = [r for r in rows if r["inextensible"]]
    worst = max(max(abs(r["stretch_min"] - 1), abs(r["stretch_max"] - 1)) for r in inext)
    targets.append(f"- inextensible rows: largest |stretch - 1| = {worst:.1e} (target <= 1e-8)")
    header = [f"Discretisation: {discretisation or 'the default (' + _discretisation.DEFAULT_DISCRETISATION + ')'}"
              + (" (point Hessians, benchmarks/spline_cost.py's hook)" if point_hessian else "")
              + (f"; retraction moves {moves}" if moves else "")
              + (f"; Newton's indefinite shift {shift}" if shift else "")
              + (f"; {passes} retraction pass(es) at the Gauss points" if passes else "")
              + (f"; {quadrature_points} Gauss points per knot interval" if quadrature_points else ""),
              "", f"Library measured: {os.path.dirname(os.path.abspath(ec.__file__))}; run "
              f"{time.strftime('%Y-%m-%d %H:%M')}. Other sessions were compiling on this 2-core machine at the "
              "time (benchmarks ran one at a time under a lock), so times may be a little high.", ""]
    with open(os.path.join(RESULTS, f"{name}.md"), "w") as handle:
        handle.write("\n".join(header + lines + targets) + "\n")
    print("\n".join(targets))


if __name__ == "__main__":
    main()
