"""The fd2 Hessian window by window (`_hessian.stencil_derivatives`, what
`Objective.derivatives` takes for fd2 without charts) against the coloured Hessian-vector
products (`Objective.coloured_derivatives`, `_hessian.banded_hessian`), in single solves
and the Hessian alone, one program and vmapped over the sweep pool's 16 slots.

Single solves: the "coloured" variant patches `Objective.derivatives` to
`coloured_derivatives`, in its own process only. Each variant runs in a fresh process
without the persistent cache (fast-compilation flags, as compile_time.py): the first
solve's wall time, the minimisation stage's jaxpr equations (nested ones included, as
compile_time.py counts them), its XLA kernels (fusions) and its compile time, and the warm
solve (minimum and median of 40 calls, wall time, and `Solution.time`). Then the Hessian
alone, one program against `vmap` over 16 slots (minimum of 5 x 50 calls, CPU time per slot).
Other sessions run JAX jobs on this 2-core machine: run it under `flock /work/bench.lock`.

Run:  python benchmarks/stencil_hessian.py     # results/stencil_hessian.{md,csv}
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
SCENES = {  # compile_time.py's cylinder and user saddle, and its inextensible cylinder
    "cylinder (built-in)": "ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), "
                           "ec.Rod(gamma=0.1), tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4))",
    "user saddle": "ec.Scene(ec.Surface(lambda u, v: jnp.array([u, v, 0.5 * (u**2 - v**2)])), "
                   "ec.ReferenceCurve(kappa=-1.2, tau=-0.3), ec.Rod(gamma=0.1), tether=(0.0, 0.0), heading=0.3)",
    "inextensible (cylinder)": "ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), "
                               "ec.Rod(gamma=0.1, extensible=False), tether=(0.0, 0.0), heading=1.0)",
}


def child(scene_source, variant):
    import functools
    import math

    t0 = time.perf_counter()
    import jax
    import jax.numpy as jnp

    import elasticurve as ec
    from elasticurve import _compilation, _objective, _solve

    sys.path.insert(0, HERE)
    from compile_time import count_equations

    ec.use_fast_compilation()
    jax.config.update("jax_enable_x64", True)
    if variant == "coloured":  # the library's Hessian before the window-by-window one
        _objective.Objective.derivatives = _objective.Objective.coloured_derivatives
    out = dict(import_s=time.perf_counter() - t0)
    scene = eval(scene_source, {"ec": ec, "jnp": jnp, "math": math})
    t = time.perf_counter()
    sol = ec.solve(scene, nodes=64, warn=False)
    out.update(first_solve_s=time.perf_counter() - t, iterations=int(sol.iterations), status=int(sol.status),
               energy=float(sol.energy))
    wall, inside = [], []
    for _ in range(40):
        t = time.perf_counter()
        s = ec.solve(scene, nodes=64, warn=False)
        wall.append(time.perf_counter() - t)
        inside.append(s.time)
    wall.sort(), inside.sort()
    out.update(warm_min_ms=1e3 * wall[0], warm_median_ms=1e3 * wall[len(wall) // 2],
               kernel_min_ms=1e3 * inside[0])
    options = _solve.make_options(64, "newton", "fd2", scene=scene)
    _, minimise_o, _ = _solve._stage_options(options)
    x0 = jnp.asarray(_solve.start_nodes(scene, options))
    problem, objective = _solve._objective_of(scene, x0, minimise_o)
    stage = functools.partial(_solve.minimise, options=minimise_o)
    out["stage2_equations"] = count_equations(jax.make_jaxpr(stage)(problem, x0).jaxpr)
    lowered = _compilation.jit(stage).lower(problem, x0)
    t, c = time.perf_counter(), time.process_time()
    compiled = lowered.compile()
    out.update(stage2_compile_s=time.perf_counter() - t, stage2_compile_cpu_s=time.process_time() - c,
               stage2_kernels=compiled.as_text().count(" fusion("))
    # The Hessian alone: one program, and vmap over 16 slots (CPU per slot).
    lam = jnp.zeros(objective.n_constraints) + 0.01 * (objective.n_constraints > 0)
    x = objective.tether_values + 0.05 * jnp.sin(jnp.arange(objective.mask.shape[0]) * 0.9) * objective.mask
    xs = x[None] + 0.01 * jnp.sin(jnp.arange(16)[:, None] * 1.3 + jnp.arange(x.shape[0])[None] * 0.7) * objective.mask

    def derivatives(y):
        (f, g), h = objective.derivatives(y, lam)
        return f, g, h.diag, h.lower

    for label, fn, arg, per in (("hessian_single", jax.jit(derivatives), x, 1),
                                ("hessian_vmap16", jax.jit(jax.vmap(derivatives)), xs, 16)):
        program = fn.lower(arg).compile()
        out[label + "_kernels"] = program.as_text().count(" fusion(")
        jax.block_until_ready(program(arg))
        best = float("inf")
        for _ in range(5):
            c = time.process_time()
            for _ in range(50):
                jax.block_until_ready(program(arg))
            best = min(best, (time.process_time() - c) / 50 / per)
        out[label + "_cpu_ms"] = 1e3 * best
    print(json.dumps(out))


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        return child(sys.argv[2], sys.argv[3])
    os.makedirs(RESULTS, exist_ok=True)
    rows = []
    load = [os.getloadavg()[0]]
    env = dict(os.environ, JAX_ENABLE_X64="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    # This checkout's elasticurve, not an editable install of another.
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(HERE)] + [p for p in [env.get("PYTHONPATH")] if p])
    for name, source in SCENES.items():
        for variant in ("coloured", "stencil"):
            proc = subprocess.run([sys.executable, __file__, "--child", source, variant], env=env,
                                  capture_output=True, text=True, cwd=os.path.dirname(HERE))
            if proc.returncode:
                raise RuntimeError(proc.stderr[-3000:])
            row = dict(scene=name, hessian=variant, **json.loads(proc.stdout.strip().splitlines()[-1]))
            print(row, flush=True)
            rows.append(row)
    load.append(os.getloadavg()[0])
    with open(os.path.join(RESULTS, "stencil_hessian.csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    columns = [("scene", "scene", "{}"), ("hessian", "Hessian", "{}"), ("iterations", "iterations", "{}"),
               ("energy", "energy", "{:.12e}"), ("first_solve_s", "first solve s", "{:.2f}"),
               ("stage2_equations", "minimise: jaxpr eqns", "{}"), ("stage2_kernels", "minimise: XLA kernels", "{}"),
               ("stage2_compile_cpu_s", "minimise: compile CPU s", "{:.2f}"),
               ("warm_min_ms", "warm solve min ms", "{:.2f}"), ("warm_median_ms", "warm median ms", "{:.2f}"),
               ("kernel_min_ms", "Solution.time min ms", "{:.2f}"),
               ("hessian_single_kernels", "Hessian kernels", "{}"),
               ("hessian_single_cpu_ms", "Hessian CPU ms", "{:.3f}"),
               ("hessian_vmap16_cpu_ms", "Hessian vmap 16 CPU ms/slot", "{:.3f}")]
    lines = ["# fd2's Hessian window by window against the coloured products, 64 nodes", "",
             f"Load average (1 min) at the start and end: {load[0]:.1f}, {load[1]:.1f} on 2 cores: other sessions "
             "ran JAX jobs on the machine at the time, so times may be a little high. Fresh process per row, "
             "no persistent cache, fast-compilation flags. 'coloured' patches Objective.derivatives in its "
             "process to the coloured products (the Hessian before; 'stencil' is today's). "
             "Command: `python benchmarks/stencil_hessian.py`.", "",
             "| " + " | ".join(c[1] for c in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(fmt.format(row[key]) for key, _, fmt in columns) + " |")
    with open(os.path.join(RESULTS, "stencil_hessian.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("wrote", os.path.join(RESULTS, "stencil_hessian.md"))


if __name__ == "__main__":
    main()
