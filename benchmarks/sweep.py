"""Ways to solve a (kappa, tau) sweep, side by side in one run, and what each one costs.

The sweep: a K x T grid of (kbar, taubar) on the unit cylinder (eq.57), 64 nodes, gamma 0.1,
nu 0.5, tether (0, 0), heading atan2(kbar, taubar) (the direction of the helix with that
curvature and torsion). Every strategy solves the same elements, and its energies and
statuses are compared with the Python loop over ec.solve:

  loop           Python loop over ec.solve (scene built with ec.Scene each time)
  lax.map        one program, elements one after another (jax.lax.map over solve_raw);
                 "b16": lax.map with batch_size=16 (vmapped batches inside one program)
  scan warm      one program, jax.lax.scan along a snake through the grid, each element
                 starting from the previous solution
  vmap B         ec.sweep, chunks of B through jax.vmap, each chunk run to completion
  sorted B       the same after sorting the elements by difficulty: by the loop's iteration
                 counts (the best any estimate could do), or by the energy of the start
                 relative to the bending scale ("E0"), a cheap estimate
  refill B/c     ec.sweep with a cap of c iterations per call; finished slots take new
                 elements, unfinished ones go on (the library's default, B = 16, c = 20)
  warm B/c       refill with each element starting from its grid neighbour's solution
  2 devices      the default on two CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count=2,
                 run in a subprocess)

A vmapped while loop runs until its slowest member stops: "slot-iterations" counts what the
batched loops executed (chunk size x the slowest element, summed over calls) against the
iterations the elements needed ("efficiency"). Wall times exclude compilation; CPU time
(process time) is reported too, because this machine is shared and wall times there are
inflated by other jobs. Results: benchmarks/results/sweep.csv, sweep.md, sweep_*.png.

Run:  python benchmarks/sweep.py                      # the 25 x 40 target grid
      python benchmarks/sweep.py --kappas 5 --taus 8  # a quick check
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time

import elasticurve as ec

ec.use_fast_compilation()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from elasticurve import _discretisation as disc_mod  # noqa: E402
from elasticurve import surfaces  # noqa: E402
from elasticurve._energy import make_problem, total_energy  # noqa: E402
from elasticurve._solve import make_options, solve_raw, starting_nodes  # noqa: E402
from elasticurve._sweep import _batched_scene, _resolve, _snake_order  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
ROD = dict(gamma=0.1, nu=0.5)


def template():
    return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(**ROD),
                    tether=(0.0, 0.0), heading=1.0)


def heading(p):
    return np.arctan2(p["kappa"], p["tau"])


def grid_values(n_kappa, n_tau):
    # kbar > 0: ec.solve compiles a separate, specialised program for kbar = 0 exactly.
    return np.linspace(0.08, 2.0, n_kappa), np.linspace(-1.0, 1.0, n_tau)


class Clock:
    """Wall and process time of a block."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu


def run_loop(kappas, taus, nodes):
    """Python loop over ec.solve; the first solve (compilation) is timed apart."""
    first = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=kappas[0], tau=taus[0]), ec.Rod(**ROD),
                     tether=(0.0, 0.0), heading=math.atan2(kappas[0], taus[0]))
    with Clock() as compile_clock:
        ec.solve(first, nodes=nodes, warn=False)
    shape = (len(kappas), len(taus))
    energy, status, its = np.zeros(shape), np.zeros(shape, int), np.zeros(shape, int)
    solve_time = 0.0
    with Clock() as clock:
        for i, k in enumerate(kappas):
            for j, t in enumerate(taus):
                scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=k, tau=t), ec.Rod(**ROD),
                                 tether=(0.0, 0.0), heading=math.atan2(k, t))
                sol = ec.solve(scene, nodes=nodes, warn=False)
                energy[i, j], status[i, j] = float(sol.energy), int(sol.status)
                its[i, j] = int(sol.iterations)
                solve_time += sol.time
    return dict(energy=energy, status=status, iterations=its, wall=clock.wall, cpu=clock.cpu,
                compile=compile_clock.wall - clock.wall / energy.size, inside_solve=solve_time,
                executed=int(its.sum()))


def batched_scenes(kappas, taus):
    params = {"kappa": kappas, "tau": taus, "heading": heading}
    names, shape, _, flat = _resolve(template(), params, "grid")
    return _batched_scene(template(), flat, int(np.prod(shape))), shape


def run_lax_map(kappas, taus, nodes, batch_size=None):
    """One program over all elements: one after another, or vmapped in batches inside."""
    scenes, shape = batched_scenes(kappas, taus)
    options = make_options(nodes, "newton", "fd2")
    program = jax.jit(lambda sc: jax.lax.map(lambda one: solve_raw(one, None, options), sc,
                                             batch_size=batch_size))
    scenes = jax.tree_util.tree_map(jnp.asarray, scenes)
    with Clock() as compile_clock:
        compiled = program.lower(scenes).compile()
    with Clock() as clock:
        out = jax.block_until_ready(compiled(scenes))
    its = np.asarray(out["iterations"]).reshape(shape)
    return dict(energy=np.asarray(out["energy"]).reshape(shape),
                status=np.asarray(out["status"]).reshape(shape),
                iterations=its, wall=clock.wall, cpu=clock.cpu, compile=compile_clock.wall,
                executed=int(its.sum()))


def run_scan_warm(kappas, taus, nodes):
    """lax.scan along the snake, each element from the previous converged solution (or its
    own cold start when the previous one failed)."""
    scenes, shape = batched_scenes(kappas, taus)
    order = _snake_order(shape)
    scenes = jax.tree_util.tree_map(lambda leaf: jnp.asarray(leaf[order]), scenes)
    options = make_options(nodes, "newton", "fd2")
    disc = disc_mod.get("fd2")

    def step(carry, scene):
        previous, ok = carry
        cold = starting_nodes(scene, make_problem(scene, nodes, disc), options)
        out = solve_raw(scene, jnp.where(ok, previous, cold), options)
        solved = jnp.stack([out["u"], out["v"], out["phi"]], axis=-1)
        return (solved, out["converged"]), {k: out[k] for k in ("energy", "status", "iterations")}

    def program(sc):
        start = (jnp.zeros((nodes, 3)), jnp.asarray(False))
        return jax.lax.scan(step, start, sc)[1]

    with Clock() as compile_clock:
        compiled = jax.jit(program).lower(scenes).compile()
    with Clock() as clock:
        out = jax.block_until_ready(compiled(scenes))
    inverse = np.argsort(order)
    pick = {k: np.asarray(v)[inverse].reshape(shape) for k, v in out.items()}
    return dict(pick, wall=clock.wall, cpu=clock.cpu, compile=compile_clock.wall,
                executed=int(pick["iterations"].sum()))


def start_energies(kappas, taus, nodes):
    """E/scale of every element's start: a candidate estimate of its difficulty."""
    scenes, _ = batched_scenes(kappas, taus)
    options = make_options(nodes, "newton", "fd2")
    disc = disc_mod.get("fd2")

    def one(scene):
        problem = make_problem(scene, nodes, disc)
        return total_energy(problem, starting_nodes(scene, problem, options)) / problem.energy_scale

    return np.asarray(jax.jit(jax.vmap(one))(jax.tree_util.tree_map(jnp.asarray, scenes)))


def run_sweep(kappas, taus, nodes, order=None, **kwargs):
    """ec.sweep over the grid; with `order` (a permutation of the flat grid), a zipped sweep
    in that order, results put back on the grid."""
    shape = (len(kappas), len(taus))
    if order is None:
        params = {"kappa": kappas, "tau": taus, "heading": heading}
        mode = "grid"
    else:
        k, t = np.meshgrid(kappas, taus, indexing="ij")
        params = {"kappa": k.ravel()[order], "tau": t.ravel()[order], "heading": heading}
        mode = "zip"
    with Clock() as clock:
        result = ec.sweep(template(), params, nodes=nodes, mode=mode, progress=False, warn=False, **kwargs)
    out = dict(energy=result.energy, status=result.status, iterations=result.iterations)
    if order is not None:
        inverse = np.argsort(order)
        out = {key: value[inverse].reshape(shape) for key, value in out.items()}
    useful = int(np.sum(result.iterations))
    executed = int(round(useful / result.efficiency)) if result.efficiency > 0 else useful
    # CPU time includes the compilation when there was one: scale it to the run.
    cpu = clock.cpu * result.time / max(result.time + result.compile_time, 1e-9)
    return dict(out, wall=result.time, cpu=cpu, compile=result.compile_time, executed=executed,
                calls=result.calls, result=result)


def run_devices(kappas, taus, nodes, count):
    """The default sweep in a fresh process with `count` CPU devices."""
    flags = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={count}"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    command = [sys.executable, os.path.abspath(__file__), "--child", "--kappas", str(len(kappas)),
               "--taus", str(len(taus)), "--nodes", str(nodes)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    report = json.loads(done.stdout.strip().splitlines()[-1])
    shape = (len(kappas), len(taus))
    arrays = {k: np.array(report[k]).reshape(shape) for k in ("energy", "status", "iterations")}
    return dict(arrays, **{k: report[k] for k in ("wall", "cpu", "compile", "executed", "calls", "devices")})


def child(args):
    kappas, taus = grid_values(args.kappas, args.taus)
    out = run_sweep(kappas, taus, args.nodes)
    print(json.dumps(dict(energy=out["energy"].ravel().tolist(), status=out["status"].ravel().tolist(),
                          iterations=out["iterations"].ravel().tolist(), wall=out["wall"], cpu=out["cpu"],
                          compile=out["compile"], executed=out["executed"], calls=out["calls"],
                          devices=out["result"].devices)))


def compare(run, reference):
    """Elements whose energy differs from the loop's by more than 1e-8 relative, and whose
    status differs; plus how many of the different ones are lower."""
    e, r = run["energy"], reference["energy"]
    both = np.isfinite(e) & np.isfinite(r)
    rel = np.where(both, np.abs(e - r) / np.maximum(np.abs(r), 1e-300),
                   np.where(np.isfinite(e) == np.isfinite(r), 0.0, 1.0))
    differ = rel > 1e-8
    return int(differ.sum()), int(np.sum(run["status"] != reference["status"])), int(np.sum(differ & (e < r)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kappas", type=int, default=25)
    parser.add_argument("--taus", type=int, default=40)
    parser.add_argument("--nodes", type=int, default=64)
    parser.add_argument("--out", default=RESULTS)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)
    os.makedirs(args.out, exist_ok=True)
    kappas, taus = grid_values(args.kappas, args.taus)
    n = len(kappas) * len(taus)
    print(f"{len(kappas)} x {len(taus)} (kappa, tau) grid on the unit cylinder, {args.nodes} nodes, "
          f"{jax.device_count()} device(s)", flush=True)
    runs = {}

    def record(name, out):
        runs[name] = out
        print(f"  {name:16s} {out['wall']:8.2f} s wall {out['cpu']:8.2f} s cpu  "
              f"compile {out['compile']:6.1f} s  iterations {int(np.sum(out['iterations']))}  "
              f"executed {out['executed']}", flush=True)

    record("loop", run_loop(kappas, taus, args.nodes))
    record("lax.map", run_lax_map(kappas, taus, args.nodes))
    record("lax.map b16", run_lax_map(kappas, taus, args.nodes, batch_size=16))
    record("scan warm", run_scan_warm(kappas, taus, args.nodes))
    for chunk in (8, 16, 64, 256):
        record(f"vmap {chunk}", run_sweep(kappas, taus, args.nodes, chunk_size=chunk, pass_iterations=None))
    difficulty = np.argsort(runs["loop"]["iterations"].ravel(), kind="stable")
    record("sorted 16", run_sweep(kappas, taus, args.nodes, order=difficulty, chunk_size=16,
                                  pass_iterations=None))
    start_energy = np.argsort(start_energies(kappas, taus, args.nodes), kind="stable")
    record("sorted E0 16", run_sweep(kappas, taus, args.nodes, order=start_energy, chunk_size=16,
                                     pass_iterations=None))
    for chunk, cap in ((16, 5), (16, 10), (16, 20), (64, 10)):
        record(f"refill {chunk}/{cap}", run_sweep(kappas, taus, args.nodes, chunk_size=chunk,
                                                 pass_iterations=cap))
    record("warm 16/20", run_sweep(kappas, taus, args.nodes, chunk_size=16, pass_iterations=20,
                                   warm_start=True))
    record("2 devices", run_devices(kappas, taus, args.nodes, 2))

    loop = runs["loop"]
    rows = []
    for name, out in runs.items():
        differ, status_differ, lower = compare(out, loop)
        useful = int(np.sum(out["iterations"]))
        rows.append(dict(strategy=name, elements=n, wall_s=round(out["wall"], 3), cpu_s=round(out["cpu"], 3),
                         compile_s=round(out["compile"], 1), ms_per_element=round(1e3 * out["wall"] / n, 2),
                         speedup_vs_loop_wall=round(loop["wall"] / out["wall"], 2),
                         speedup_vs_loop_cpu=round(loop["cpu"] / out["cpu"], 2), iterations=useful,
                         slot_iterations=out["executed"],
                         efficiency=round(useful / max(out["executed"], 1), 3),
                         calls=out.get("calls", ""), energy_differs=differ, lower_energy=lower,
                         status_differs=status_differ, converged=int(np.sum(out["status"] == 0))))
    path = os.path.join(args.out, "sweep.csv")
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    write_markdown(rows, args, kappas, taus)
    figures(runs, kappas, taus, args)
    print(f"wrote {path}, sweep.md and figures to {args.out}")


def write_markdown(rows, args, kappas, taus):
    lines = [
        f"# Sweep strategies: {len(kappas)} x {len(taus)} (kappa, tau) grid, unit cylinder, "
        f"{args.nodes} nodes",
        "",
        f"kbar in [{kappas[0]:.2f}, {kappas[-1]:.2f}], taubar in [{taus[0]:.1f}, {taus[-1]:.1f}], gamma 0.1, "
        "nu 0.5, heading atan2(kbar, taubar). Wall times exclude compilation. The machine is shared: "
        "CPU (process) time is the steadier measure. 'energy differs': elements whose energy differs "
        "from the loop's by more than 1e-8 relative ('lower': of those, how many found a lower "
        "energy). Command: `python benchmarks/sweep.py"
        + ("" if (args.kappas, args.taus, args.nodes) == (25, 40, 64)
           else f" --kappas {args.kappas} --taus {args.taus} --nodes {args.nodes}") + "`.",
        "",
        "| strategy | wall s | cpu s | compile s | ms/element | x loop (wall) | x loop (cpu) | iterations | "
        "slot-iterations | efficiency | energy differs (lower) | status differs | converged |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['strategy']} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | {r['compile_s']:.1f} | "
                     f"{r['ms_per_element']:.1f} | {r['speedup_vs_loop_wall']:.2f} | "
                     f"{r['speedup_vs_loop_cpu']:.2f} | {r['iterations']} | {r['slot_iterations']} | "
                     f"{r['efficiency']:.2f} | {r['energy_differs']} ({r['lower_energy']}) | "
                     f"{r['status_differs']} | {r['converged']} |")
    lines.append("")
    with open(os.path.join(args.out, "sweep.md"), "w") as handle:
        handle.write("\n".join(lines))


def figures(runs, kappas, taus, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from elasticurve import plot

    result = runs["refill 16/20"]["result"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    for ax, color in zip(axes, ("energy", "max_stretch", "status"), strict=True):
        plot.phase_diagram(result, x="tau", y="kappa", color=color, ax=ax)
        ax.set_title(color.replace("_", " "))
    fig.suptitle(f"ec.sweep: {len(kappas)} x {len(taus)} (kbar, taubar) on the unit cylinder, "
                 f"{args.nodes} nodes")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "sweep_phase.png"), dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    plot.phase_diagram(result, x="tau", y="kappa", color="iterations", ax=axes[0])
    axes[0].set_title("Newton iterations per element (cold start)")
    names = list(runs)
    walls = [runs[k]["wall"] for k in names]
    cpus = [runs[k]["cpu"] for k in names]
    y = np.arange(len(names))
    axes[1].barh(y - 0.2, walls, height=0.4, label="wall")
    axes[1].barh(y + 0.2, cpus, height=0.4, label="cpu")
    axes[1].set_yticks(y, names)
    axes[1].invert_yaxis()
    axes[1].set_xlabel("seconds after compilation")
    axes[1].axvline(runs["loop"]["wall"] / 3, color="k", ls=":", label="loop / 3")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "sweep_strategies.png"), dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
