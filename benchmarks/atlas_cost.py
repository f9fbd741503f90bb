"""What the sphere's atlas (issue 16) costs: jaxpr equations of the solve's stages, first-solve
and warm times, with and without the second chart, on a scene away from the poles (kbar 1.5,
tether (1, 0), 64 nodes, fd2, Newton), where both give the same answer.

Each timing row is a fresh process without the persistent cache. Writes
benchmarks/results/atlas_cost.md.
"""

import functools
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
SCENE = ("ec.Scene(ec.surfaces.sphere(atlas={atlas}), ec.ReferenceCurve(kappa=1.5), ec.Rod(gamma=0.1), "
         "tether=(1.0, 0.0), heading=0.0)")
CHILD = """
import sys, time, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import elasticurve as ec
scene = {scene}
began = time.perf_counter(); sol = ec.solve(scene, nodes=64, warn=False); first = time.perf_counter() - began
warm = []
for _ in range(7):
    began = time.perf_counter(); ec.solve(scene.replace(heading=0.1), nodes=64, warn=False)
    warm.append(time.perf_counter() - began)
print(first, sol.compile_time, np.median(warm), int(sol.status), float(sol.energy))
"""


def sizes(atlas):
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from compile_time import count_equations

    import elasticurve as ec
    from elasticurve import _solve

    scene = eval(SCENE.format(atlas=atlas), {"ec": ec})
    options = _solve.make_options(64, "newton", "fd2", scene=scene)
    start_o, minimise_o, report_o = _solve._stage_options(options)
    x0 = jnp.asarray(_solve.start_nodes(scene, start_o))
    problem, objective = _solve._objective_of(scene, x0, minimise_o)
    result = _solve.minimise(problem, x0, minimise_o)

    def size(fn, *args):
        return count_equations(jax.make_jaxpr(fn)(*args).jaxpr)

    return {"start": size(functools.partial(_solve.problem_and_start, options=start_o), scene),
            "minimise": size(functools.partial(_solve.minimise, options=minimise_o), problem, x0),
            "report": size(functools.partial(_solve.report, options=report_o), problem, jnp.asarray(True), result),
            "energy": size(objective.energy, objective.tether_values)}


def main():
    sys.path[:0] = [os.path.dirname(HERE), HERE]  # this checkout's elasticurve, and compile_time
    lines = ["# The sphere's atlas: program size and time", "",
             "Scene: sphere, kbar 1.5, tether (1, 0), heading 0, 64 nodes, fd2, Newton (no node needs the",
             "second chart, so both rows solve the same problem). Fresh process per timing row, no persistent",
             "cache. Other sessions were compiling on this 2-core machine at the time: times may be high.", "",
             "| sphere | start eqns | minimise eqns | report eqns | energy eqns | first solve (s) | warm (ms) "
             "| status | E |", "|---|---|---|---|---|---|---|---|---|"]
    for atlas in (False, True):
        n = sizes(atlas)
        out = subprocess.run([sys.executable, "-c", CHILD.format(scene=SCENE.format(atlas=atlas))],
                             capture_output=True, text=True, check=True, cwd=os.path.dirname(HERE))
        first, _, warm, status, energy = out.stdout.split()[-5:]
        lines.append(f"| atlas={atlas} | {n['start']} | {n['minimise']} | {n['report']} | {n['energy']} "
                     f"| {float(first):.2f} | {float(warm) * 1e3:.2f} | {status} | {float(energy):.6e} |")
        print(lines[-1], flush=True)
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "atlas_cost.md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
