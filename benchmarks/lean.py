"""Each shortcut of a lean scene against the general path, side by side in one run.

For every shortcut the same scene is solved twice, lean and general, and the warm time per
solve (median of repeated calls) and the compile time (first call minus warm) are written
to benchmarks/results/lean.csv and lean.md. A shortcut is kept when it pays at least 1.2x
in warm or compile time, or removes a failure mode.

Run:  python benchmarks/lean.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import time

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from elasticurve import surfaces  # noqa: E402
from elasticurve.surfaces import _sphere_geometry  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
ROD = dict(gamma=0.1, nu=0.5)


def timed(scene, repeats, **kwargs):
    # Another case may have compiled the same program already: compile afresh.
    jax.clear_caches()
    start = time.perf_counter()
    sol = ec.solve(scene, warn=False, **kwargs)
    first = time.perf_counter() - start
    warm = []
    for _ in range(repeats):
        warm.append(ec.solve(scene, warn=False, **kwargs).time)
    median = statistics.median(warm)
    return sol, median, first - median


def cases():
    """(shortcut, scene label, lean (scene, kwargs), general (scene, kwargs))."""
    nodes = {"nodes": 64}
    out = []
    curve = ec.ReferenceCurve(kappa=1.1, tau=0.3)
    for name, surface, tether in [
        ("sphere", surfaces.sphere(), (1.0, 0.2)), ("cylinder", surfaces.cylinder(), (0.0, 0.0)),
        ("catenoid", surfaces.catenoid(), (0.3, 0.4)), ("helicoid", surfaces.helicoid(), (0.5, 0.0)),
        ("hyperbolic paraboloid", surfaces.hyperbolic_paraboloid(), (0.1, -0.2)),
        ("torus", surfaces.torus(2.0, 0.7), (0.2, 0.5)),
    ]:
        scene = ec.Scene(surface, curve, ec.Rod(**ROD), tether=tether, heading=0.6)
        if name == "sphere":
            # Isolate the closed form from the umbilic shortcut, which has its own row.
            closed = ec.Surface(surface.position_fn, surface.params, name="sphere", domain=surface.domain,
                                period=surface.period, closed_form=_sphere_geometry)
            lean = scene.replace(surface=closed)
        else:
            lean = scene
        out.append(("closed-form geometry", name, (lean, nodes), (scene.replace(surface=surface.general()), nodes)))
    sphere = surfaces.sphere()
    closed_only = ec.Surface(sphere.position_fn, sphere.params, name="sphere", domain=sphere.domain,
                             period=sphere.period, closed_form=_sphere_geometry)
    scene = ec.Scene(sphere, curve, ec.Rod(**ROD), tether=(1.0, 0.2), heading=0.6)
    out.append(("umbilic: k_N = H, tau_g = 0", "sphere", (scene, nodes), (scene.replace(surface=closed_only), nodes)))
    for name, surface, tether in [("helicoid off axis", surfaces.helicoid(), (0.5, 0.0)),
                                  ("hyperbolic paraboloid", surfaces.hyperbolic_paraboloid(), (0.2, 0.1)),
                                  ("cylinder", surfaces.cylinder(), (0.0, 0.0))]:
        straight = ec.Scene(surface, ec.ReferenceCurve(kappa=0.0, tau=0.2), ec.Rod(**ROD), tether=tether,
                            heading=math.pi / 2 - 0.3)
        out.append(("kbar = 0: phi eliminated", name, (straight, nodes),
                    (straight, nodes | {"specialise_twist": False})))
    helix = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(**ROD),
                     heading=math.atan2(0.7, 0.4))
    as_function = helix.replace(reference=ec.ReferenceCurve(kappa=lambda s: 0.7 + 0.0 * s,
                                                            tau=lambda s: 0.4 + 0.0 * s))
    out.append(("constant kbar, taubar (no per-node function)", "cylinder helix", (helix, nodes), (as_function, nodes)))
    out.append(("only the requested fields", "cylinder helix", (helix, nodes | {"fields": ("k_g",)}), (helix, nodes)))
    return out


def solve_case(scene, kwargs, repeats):
    kwargs = dict(kwargs)
    if kwargs.pop("specialise_twist", True) is False:
        # The general path for the twist alone: keep closed-form geometry, keep phi.
        return timed_general_twist(scene, kwargs, repeats)
    return timed(scene, repeats, **kwargs)


def timed_general_twist(scene, kwargs, repeats):
    from elasticurve import _solve

    options = _solve.make_options(kwargs["nodes"], "newton", "fd2")  # no scene: phi kept
    run = _solve._solve_compiled
    jax.clear_caches()
    start = time.perf_counter()
    raw = jax.block_until_ready(run(scene, None, options))
    first = time.perf_counter() - start
    warm = []
    for _ in range(repeats):
        start = time.perf_counter()
        raw = jax.block_until_ready(run(scene, None, options))
        warm.append(time.perf_counter() - start)
    median = statistics.median(warm)

    class Raw:
        energy = raw["energy"]
        converged = raw["converged"]

    return Raw, median, first - median


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    os.makedirs(RESULTS, exist_ok=True)
    rows = []
    for shortcut, label, (lean_scene, lean_kw), (general_scene, general_kw) in cases():
        lean, lean_warm, lean_compile = solve_case(lean_scene, lean_kw, args.repeats)
        general, general_warm, general_compile = solve_case(general_scene, general_kw, args.repeats)
        row = dict(
            shortcut=shortcut, scene=label,
            lean_warm_ms=1e3 * lean_warm, general_warm_ms=1e3 * general_warm,
            warm_speedup=general_warm / lean_warm,
            lean_compile_s=lean_compile, general_compile_s=general_compile,
            compile_speedup=general_compile / max(lean_compile, 1e-9),
            energy_difference=abs(float(lean.energy) - float(general.energy)),
            both_converged=bool(lean.converged) and bool(general.converged),
        )
        row["keep"] = row["warm_speedup"] >= 1.2 or row["compile_speedup"] >= 1.2
        rows.append(row)
        print(f"{shortcut:45s} {label:22s} warm {row['lean_warm_ms']:7.2f} vs {row['general_warm_ms']:7.2f} ms "
              f"({row['warm_speedup']:.2f}x)  compile {lean_compile:5.2f} vs {general_compile:5.2f} s "
              f"({row['compile_speedup']:.2f}x)  |dE| {row['energy_difference']:.1e}", flush=True)
    with open(os.path.join(RESULTS, "lean.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| shortcut | scene | warm lean / general (ms) | speedup | compile lean / general (s) | speedup "
             "| abs(E_lean - E_general) | pays? |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['shortcut']} | {r['scene']} | {r['lean_warm_ms']:.2f} / {r['general_warm_ms']:.2f} "
                     f"| {r['warm_speedup']:.2f}x | {r['lean_compile_s']:.2f} / {r['general_compile_s']:.2f} "
                     f"| {r['compile_speedup']:.2f}x | {r['energy_difference']:.1e} | {'yes' if r['keep'] else 'no'} |")
    with open(os.path.join(RESULTS, "lean.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
