"""`python -m elasticurve`: solve the default scene, print a summary, save a picture.

The default scene is the paper's incompatible helix (kbar = 0.7, taubar = 0.4) on the unit
cylinder, gamma = 0.1, nu = 0.5, extensible, tethered at (0, 0) and started along the
heading of the helix's own pitch. The CLI is an application, so unlike the library it
switches JAX to float64 itself and turns on the persistent compilation cache
(`ec.enable_cache`), whose stored programs let a second run solve without tracing or
compiling.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m elasticurve", description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=64, help="number of nodes (default 64)")
    parser.add_argument("--method", default="newton", choices=["newton", "lbfgs"])
    parser.add_argument("--output", default="elasticurve_default_scene.png", help="PNG to write")
    parser.add_argument("--cache-dir", default=None,
                        help="persistent compilation cache (default: ec.default_cache_dir(); '' disables it)")
    args = parser.parse_args(argv)

    import jax

    import elasticurve

    elasticurve.use_fast_compilation()
    jax.config.update("jax_enable_x64", True)
    if args.cache_dir != "":
        elasticurve.enable_cache(args.cache_dir)

    import matplotlib

    matplotlib.use("Agg")
    import elasticurve as ec
    from elasticurve import plot

    kappa, tau = 0.7, 0.4
    scene = ec.Scene(
        surface=ec.surfaces.cylinder(radius=1.0),
        reference=ec.ReferenceCurve(kappa=kappa, tau=tau, length=1.0),
        rod=ec.Rod(gamma=0.1, nu=0.5, extensible=True),
        tether=(0.0, 0.0),
        heading=math.atan2(kappa, tau),
    )
    start = time.perf_counter()
    first = ec.solve(scene, nodes=args.nodes, method=args.method)
    first_time = time.perf_counter() - start
    warm = ec.solve(scene, nodes=args.nodes, method=args.method)

    print("elasticurve default scene: helix kbar = 0.7, taubar = 0.4 on the unit cylinder, "
          "gamma = 0.1, nu = 0.5, extensible")
    print(warm.summary())
    print(f"first call {first_time:.2f} s ({first.compile_time:.2f} s tracing and compiling, "
          f"{first.time * 1e3:.1f} ms solving); warm solve {warm.time * 1e3:.1f} ms")
    print(f"largest H / K constraint residual: {float(warm.h_residual):.1e} / {float(warm.k_residual):.1e}")
    axes = plot.three_views(warm, scene.surface, color="axial_stress",
                            title="helix kbar=0.7, taubar=0.4 on the unit cylinder (colour: axial stress / Y)")
    axes[0].figure.savefig(args.output, dpi=120, bbox_inches="tight")
    print(f"picture saved to {os.path.abspath(args.output)}")
    del first
    return 0 if bool(warm.converged) else 1


if __name__ == "__main__":
    sys.exit(main())
