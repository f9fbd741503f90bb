"""The gradient of E*: its correction term as the library's exact directional derivative
against a central difference (issue 12, tried and not kept).

dE*/dtheta is d/dtheta [L(x) - grad_x L(x) . Delta] at fixed x and Delta. The library takes
grad_x L . Delta as a directional derivative (`jax.jvp` in x, `_envelope._surrogate`), so
the gradient in theta is a second derivative of the energy (forward over forward, or
reverse over forward). The variant tried here takes it as a central difference of fourth
order along Delta (steps h Delta and 2 h Delta, Richardson-combined, |h Delta| = STEP
max(1, |x|)), so that the gradient is a first derivative of L at five points, a smaller
program. Both run in both modes (forward: one directional derivative per traced scalar
under vmap, the library's choice for scenes of at most FORWARD_GRADIENT_SCALARS scalars;
reverse: `jax.grad`).

1. Cost: each (scene, correction term, mode) in a fresh process without the persistent
   cache (fast-compilation flags, as compile_time.py): after `ec.solve` and
   `ec.equilibrium_energy` of the scene, the first `jax.grad(ec.equilibrium_energy)` (wall
   time, as a user sees it) and the second; then the gradient program alone: jaxpr
   equations (nested ones included), XLA kernels (fusions), its compile time and its warm
   run time (minimum of 20 calls); the gradients against the directional derivative's in
   forward mode; a solve stopped after 2 Newton iterations (`max_iterations=2`), its
   gradient against the converged one, with and without the correction.
2. Accuracy (`--accuracy`, one process): the central difference against the directional
   derivative at steps 1e-3 ... 1e-7, on converged solves and on solves stopped short, with
   fd2 (64 to 1024 nodes), the spline and Chebyshev.
Other sessions run JAX jobs on this 2-core machine: run it under `flock /work/bench.lock`.

Run:  python benchmarks/envelope_gradient.py [--accuracy]
      # results/envelope_gradient.{md,csv}, results/envelope_gradient_accuracy.md
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
sys.path.insert(0, HERE)
from compile_time import SCENES  # noqa: E402  (the same scenes as the first-call table)

CASES = ("cylinder (built-in)", "sphere (built-in)", "user saddle", "user ellipsoid", "inextensible (cylinder)")
TERMS = ("directional derivative", "central difference")  # the library's / the variant tried
MODES = ("forward", "reverse")
STEP = 1e-3  # |h Delta| relative to max(1, |x|): the cost runs' step
STEPS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7)  # the accuracy runs'


def central_difference_surrogate(_envelope, jax, jnp, step):
    """`_envelope._surrogate` with grad_x L . Delta as a fourth-order central difference."""
    def surrogate(scene, x, lam, delta, reaction, options):
        objective, _ = _envelope._objective(scene, x, options)
        along = delta * objective.mask
        size = jnp.max(jnp.abs(along))
        # h = 0 when Delta = 0 (no correction asked, or no factor): the difference is then 0.
        h = jnp.where(size > 0, step * jnp.maximum(1.0, jnp.max(jnp.abs(x))) / jnp.where(size > 0, size, 1.0), 0.0)
        points = x + jnp.array([0.0, 1.0, -1.0, 2.0, -2.0])[:, None] * (h * along)
        values = jax.vmap(lambda y: objective.value(y, lam))(points)
        correction = (8.0 * (values[1] - values[2]) - (values[3] - values[4])) / jnp.where(h > 0, 12.0 * h, 1.0)
        held = reaction * objective.heading_condition(x) if objective.holds_heading else 0.0  # as the library's
        return values[0] + held - correction + 0.5 * jax.lax.stop_gradient(correction)
    return surrogate


def child(scene_name, term, mode):
    import math

    import jax
    import jax.numpy as jnp
    import numpy as np
    from compile_time import count_equations
    from jax.flatten_util import ravel_pytree

    import elasticurve as ec
    from elasticurve import _compilation, _envelope
    from elasticurve._solve import entry_options, options_without_limits

    ec.use_fast_compilation()
    jax.config.update("jax_enable_x64", True)
    if term == "central difference":
        _envelope._surrogate = central_difference_surrogate(_envelope, jax, jnp, STEP)
    if mode == "reverse":
        _envelope.FORWARD_GRADIENT_SCALARS = 0
    scene = eval(SCENES[scene_name], {"ec": ec, "jnp": jnp, "math": math})
    ec.solve(scene, nodes=64, warn=False)
    energy = float(ec.equilibrium_energy(scene, nodes=64))
    grad = jax.grad(lambda sc: ec.equilibrium_energy(sc, nodes=64))
    t = time.perf_counter()
    gradient = jax.block_until_ready(grad(scene))
    first = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(grad(scene))
    second = time.perf_counter() - t

    # The gradient program alone, at the converged solve's x, multipliers and Delta.
    options = entry_options(scene, 64, "newton", None, "fd2", {})
    concrete = jax.tree_util.tree_map(jnp.asarray, scene)
    _, (x, lam, delta, reaction) = _envelope._forward(options, True, concrete, None)
    args = (concrete, x, lam, delta, reaction, np.float64(1.0))
    program = _compilation.jit(lambda *a: _envelope._surrogate_gradient(*a, options=options_without_limits(options)))
    equations = count_equations(jax.make_jaxpr(program)(*args).jaxpr)
    lowered = program.lower(*args)
    t = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    kernels = compiled.as_text().count(" fusion(")
    runs = []
    for _ in range(20):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t)

    # A solve stopped short: the correction's gradient against the converged one.
    loose = {}
    if scene_name == "cylinder (built-in)":
        for correction in (True, False):
            g = jax.grad(lambda sc, c=correction: ec.equilibrium_energy(sc, nodes=64, max_iterations=2,
                                                                          correction=c))(scene)
            loose[str(correction)] = [float(a) for a in ravel_pytree(g)[0]]
    return dict(scene=scene_name, term=term, mode=mode, energy=energy, first_grad_s=first, second_grad_s=second,
                equations=equations, kernels=kernels, compile_s=compile_s, warm_ms=1e3 * min(runs),
                grad=[float(a) for a in ravel_pytree(gradient)[0]], delta_max=float(np.max(np.abs(delta))),
                loose=loose)


def run_child(scene_name, term, mode):
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # no persistent cache: every first call compiles
    proc = subprocess.run([sys.executable, __file__, "--child", scene_name, term, mode], capture_output=True,
                          text=True, timeout=1200, cwd=HERE, env=env)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def largest_difference(a, b):
    """max |a - b| over the entries, and that relative to max |b|."""
    scale = max(abs(y) for y in b) or 1.0
    diff = max(abs(x - y) for x, y in zip(a, b, strict=True))
    return diff, diff / scale


def write(rows):
    os.makedirs(RESULTS, exist_ok=True)
    reference = {r["scene"]: r["grad"] for r in rows if r["term"] == TERMS[0] and r["mode"] == "forward"}
    with open(os.path.join(RESULTS, "envelope_gradient.csv"), "w", newline="") as f:
        keys = [k for k in rows[0] if k not in ("grad", "loose")]
        writer = csv.DictWriter(f, fieldnames=keys + ["max_abs_difference", "max_relative_difference"])
        writer.writeheader()
        for r in rows:
            diff, rel = largest_difference(r["grad"], reference[r["scene"]])
            writer.writerow({k: r[k] for k in keys} | dict(max_abs_difference=diff, max_relative_difference=rel))
    lines = ["# The gradient of E*: its correction term as a directional derivative or a central difference",
             "", "64 nodes, Newton, fd2, each row a fresh process without the persistent cache; 2-core CPU.",
             "First / second grad: `jax.grad(ec.equilibrium_energy)` after the scene's solve and E* (wall).",
             "The program: the gradient's own (`_envelope._surrogate_gradient`), compiled alone; warm is the "
             "minimum of 20 calls. Difference: the largest over the gradient's entries against the directional "
             "derivative in forward mode (the library's), relative to its largest entry (the sphere's rod "
             "is stress-free: its gradient is zero to rounding, and only the absolute difference means anything).", "",
             "| scene | correction term | mode | first grad (s) | second (s) | jaxpr equations | XLA kernels | "
             "compile (s) | warm (ms) | max abs gradient | max difference (abs / rel) | max abs Delta |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        diff, rel = largest_difference(r["grad"], reference[r["scene"]])
        largest = max(abs(g) for g in reference[r["scene"]])
        lines.append(f"| {r['scene']} | {r['term']} | {r['mode']} | {r['first_grad_s']:.2f} | "
                     f"{r['second_grad_s']:.3f} | {r['equations']} | {r['kernels']} | {r['compile_s']:.2f} | "
                     f"{r['warm_ms']:.2f} | {largest:.1e} | {diff:.1e} / {rel:.1e} | {r['delta_max']:.1e} |")
    converged = {(r["term"], r["mode"]): r["grad"] for r in rows if r["scene"] == "cylinder (built-in)"}
    lines += ["", "Stopped short: the default scene after 2 Newton iterations (`max_iterations=2`), its gradient "
              "against the converged one (largest entry difference relative to the largest entry):", "",
              "| correction term | mode | with the correction | without |", "|---|---|---|---|"]
    for r in rows:
        if r["loose"]:
            exact = converged[(r["term"], r["mode"])]
            with_c, without_c = (largest_difference(r["loose"][k], exact)[1] for k in ("True", "False"))
            lines.append(f"| {r['term']} | {r['mode']} | {with_c:.1e} | {without_c:.1e} |")
    with open(os.path.join(RESULTS, "envelope_gradient.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def accuracy_scenes(ec, jnp, math):
    """(label, scene, nodes, discretisation, solver options): converged solves and solves
    stopped short (a small budget), as `equilibrium_energy` gets them."""
    s = ec.surfaces
    default = ec.Scene(s.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1), tether=(0.0, 0.0),
                       heading=math.atan2(0.7, 0.4))
    saddle = ec.Scene(ec.Surface(lambda u, v: jnp.array([u, v, 0.5 * (u**2 - v**2)])),
                      ec.ReferenceCurve(kappa=-1.2, tau=-0.3), ec.Rod(gamma=0.1), tether=(0.0, 0.0), heading=0.3)
    return [
        ("default scene, fd2 64", default, 64, "fd2", {}),
        ("default scene, fd2 32, 2 iterations", default, 32, "fd2", {"max_iterations": 2}),
        ("default scene, fd2 256, 3 iterations", default, 256, "fd2", {"max_iterations": 3}),
        ("default scene, fd2 512", default, 512, "fd2", {}),
        ("default scene, fd2 1024, 4 iterations", default, 1024, "fd2", {"max_iterations": 4}),
        ("default scene, spline 32", default, 32, "spline", {}),
        ("default scene, spline 32, 2 iterations", default, 32, "spline", {"max_iterations": 2}),
        ("saddle helix, fd2 64, 3 iterations", saddle, 64, "fd2", {"max_iterations": 3}),
        ("saddle helix, chebyshev 16", saddle, 16, "chebyshev", {}),
        ("saddle helix, chebyshev 16, 3 iterations", saddle, 16, "chebyshev", {"max_iterations": 3}),
        ("sphere across the pole (atlas), fd2 64", ec.Scene(
            s.sphere(), ec.ReferenceCurve(kappa=0.5, tau=0.1, length=2.0), ec.Rod(gamma=0.1), tether=(0.3, 0.0),
            heading=math.pi), 64, "fd2", {}),
        ("catenoid, inextensible, fd2 64", ec.Scene(
            s.catenoid(), ec.ReferenceCurve(kappa=0.8, tau=0.2, length=1.0),
            ec.Rod(gamma=0.1, nu=0.3, extensible=False), tether=(0.4, 0.35), heading=0.2), 64, "fd2", {}),
    ]


def accuracy():
    """The central difference against the library's directional derivative, step by step."""
    import math

    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    import elasticurve as ec
    from elasticurve import _envelope
    from elasticurve._solve import entry_options

    jax.config.update("jax_enable_x64", True)
    exact = _envelope._surrogate
    lines = ["# E*'s gradient: a central difference of fourth order for grad_x L . Delta, step by step", "",
             "Largest entry difference from the exact directional derivative (the library's), relative to the "
             "gradient's largest entry, for steps |h Delta| = step max(1, |x|). One process, 2-core CPU.", "",
             "| scene | status | max abs Delta | " + " | ".join(f"step {h:.0e}" for h in STEPS) + " |",
             "|---|---|---|" + "---|" * len(STEPS)]
    for label, scene, nodes, discretisation, limits in accuracy_scenes(ec, jnp, math):
        print(f"  {label} ...", flush=True)
        scene = jax.tree_util.tree_map(jnp.asarray, scene)
        options = entry_options(scene, nodes, "newton", None, discretisation, dict(limits))
        (_, aux), (x, lam, delta, reaction) = _envelope._forward(options, True, scene, None)
        errors = []
        for step in (None,) + STEPS:
            _envelope._surrogate = exact if step is None else central_difference_surrogate(_envelope, jax, jnp, step)
            # A function of its own per step: jit's cache is keyed by the function.
            gradient = jax.jit(lambda *a, o=options: _envelope._surrogate_gradient(*a, options=o))(
                scene, x, lam, delta, reaction, 1.0)
            gradient = ravel_pytree(gradient)[0]
            if step is None:
                reference, scale = gradient, float(jnp.max(jnp.abs(gradient)))
            else:
                errors.append(float(jnp.max(jnp.abs(gradient - reference))) / scale)
        _envelope._surrogate = exact
        lines.append(f"| {label} | {int(aux['status'])} | {float(jnp.max(jnp.abs(delta))):.1e} | "
                     + " | ".join(f"{e:.1e}" for e in errors) + " |")
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "envelope_gradient_accuracy.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    rows = []
    for scene_name in CASES:
        for term in TERMS:
            for mode in MODES:
                print(f"  {scene_name}, {term}, {mode} ...", flush=True)
                rows.append(run_child(scene_name, term, mode))
    write(rows)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        print(json.dumps(child(*sys.argv[2:5])))
    elif len(sys.argv) > 1 and sys.argv[1] == "--accuracy":
        accuracy()
    elif len(sys.argv) > 1:  # -h, --help or anything unknown
        print(__doc__)
    else:
        main()
