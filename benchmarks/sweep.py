"""Ways to solve a (kappa, tau) sweep, side by side in one run, and what each one costs;
then the default sweep against a loop of ec.solve on three more grids, and on a Dask cluster.

The main sweep: a K x T grid of (kbar, taubar) on the unit cylinder (eq.57), 64 nodes, gamma
0.1, nu 0.5, tether (0, 0), heading atan2(kbar, taubar) (the direction of the helix with that
curvature and torsion). Every strategy solves the same elements, and its energies and
statuses are compared with the Python loop over ec.solve:

  loop           Python loop over ec.solve (scene built with ec.Scene each time)
  lax.map        one program, elements one after another (jax.lax.map over solve_raw)
  scan warm      one program, jax.lax.scan along a snake through the grid, each element
                 starting from the previous solution
  default        ec.sweep with engine="auto": here (1000 elements, Newton, persistent cache on)
                 the state pool, batched 16/2 x2
  solves xW      ec.sweep(engine="solves"), the default below 500 elements: W worker threads
                 (default one per core), each solving one element at a time with ec.solve's
                 own compiled stage programs, elements taken from one queue
  batched B/K xW ec.sweep(engine="batched"), the state pool: W worker threads, each with B
                 slots of explicit Newton states advanced K iterations per call, finished
                 slots refilled; "to completion": K = the budget, one thread
  warm           the solves engine with each element starting from its grid neighbour's
                 solution (warm_start=True, 16 lanes along the snake)
  warm batched   the batched refill engine with warm starts (16 slots, 20 iterations per call)
  2 devices      the batched refill engine on two CPU devices
                 (XLA_FLAGS=--xla_force_host_platform_device_count=2, run in a subprocess)
  dask 2x1       ec.sweep(..., client=) on a LocalCluster of 2 worker processes of 1 thread
                 (127.0.0.1), after one warm-up sweep that loads the programs on each worker

More grids, the default sweep (engine="auto", run first: the pool when this process holds its
programs for the scenes, as for the cylinder grids after the main grid), then both engines,
against the loop over the same scenes (result.scene_at):
  cylinder 10x10 fixed heading   kbar 0.3-1.3, taubar 0-0.6, heading 1.0 (issue 14's first grid)
  sphere 30x8 length 2           kbar 0.2-3 x gamma 0.01-0.3 on the unit sphere, L = 2,
                                 tether (1, 0), heading 0.5
  one slow element               the 10x10 grid zipped with one element needing ~40 iterations
                                 (kbar 1, taubar 0, L 2, heading 2.5) where the others need 3-16

A vmapped while loop runs until its slowest member stops: "slot-iterations" counts what the
batched loops executed (chunk size x the slowest element, summed over calls) against the
iterations the elements needed ("efficiency"). Wall times exclude compilation (the
persistent cache is on, so a program compiled by an earlier run is loaded); CPU time
(process time, all threads) is reported too, and cpu/wall says how many cores were busy.
"x kernel/cores" is the wall time per element against the loop's single-solve kernel time
(Solution.time, the compiled programs running) per element divided by the cores.

First sweep after a solve (issue 12): in a fresh process without the persistent cache,
ec.solve of the template, then ec.sweep of 4 elements of the same scene: the seconds the
sweep took beyond its run time, for each engine.
The machine is shared: other sessions' jobs take cores, and wall times there are inflated.
Results: benchmarks/results/sweep.csv, sweep.md, sweep_grids.csv, sweep_*.png.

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
ec.enable_cache()  # the persistent compilation cache: "compile s" is then mostly loading

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from elasticurve import _discretisation as disc_mod  # noqa: E402
from elasticurve import surfaces  # noqa: E402
from elasticurve._energy import make_problem  # noqa: E402
from elasticurve._solve import make_options, solve_raw, starting_nodes  # noqa: E402
from elasticurve._sweep import _snake_order  # noqa: E402
from elasticurve._sweep_grid import batched_scene, resolve  # noqa: E402

CORES = len(os.sched_getaffinity(0))
LOAD_START = os.getloadavg()[0]


def available_cores(seconds=1.0):
    """Cores this process gets now: two threads hashing outside the Python lock, CPU / wall.
    On a shared machine the kernel's per-session fair share caps every strategy's cores."""
    import hashlib
    import threading

    data = os.urandom(8_000_000)
    stop = time.perf_counter() + seconds

    def work():
        while time.perf_counter() < stop:
            hashlib.sha256(data).digest()

    threads = [threading.Thread(target=work) for _ in range(CORES)]
    wall, cpu = time.perf_counter(), time.process_time()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return (time.process_time() - cpu) / (time.perf_counter() - wall)


CORES_START = available_cores()
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
ROD = dict(gamma=0.1, nu=0.5)
DEFAULT = "default (batched 16/2 x2)"  # engine="auto" on the 1000-element grid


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
    names, shape, _, flat = resolve(template(), params, "grid")
    return batched_scene(template(), flat, int(np.prod(shape))), shape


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
    result = ec.sweep(template(), params, nodes=nodes, mode=mode, progress=False, warn=False, **kwargs)
    out = dict(energy=result.energy, status=result.status, iterations=result.iterations)
    if order is not None:
        inverse = np.argsort(order)
        out = {key: value[inverse].reshape(shape) for key, value in out.items()}
    useful = int(np.sum(result.iterations))
    executed = int(round(useful / result.efficiency)) if result.efficiency > 0 else useful
    # The sweep's own CPU time while solving (all threads, compilation excluded).
    pooled = result.engine == "batched" and not kwargs.get("warm_start", False) and result.devices == 1
    # The pool's CPU time excludes compilation; the other engines' include it: scale it.
    cpu = result.cpu_time if pooled or result.compilations == 0 else \
        result.cpu_time * result.time / max(result.time + result.compile_time, 1e-9)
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


FIRST_SWEEP = """
import json, sys, time
import elasticurve as ec
ec.use_fast_compilation()
import jax
jax.config.update("jax_enable_x64", True)
scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1, nu=0.5),
                 tether=(0.0, 0.0), heading=1.0)
began = time.perf_counter()
ec.solve(scene, nodes=int(sys.argv[2]), warn=False)
solved = time.perf_counter()
r = ec.sweep(scene, {"kappa": [0.6, 0.7], "tau": [0.3, 0.4]}, nodes=int(sys.argv[2]), engine=sys.argv[1],
             progress=False, warn=False)
done = time.perf_counter()
print(json.dumps(dict(solve=solved - began, sweep=done - solved, run=r.time, compile=r.compile_time,
                      compilations=r.compilations)))
"""


def first_sweeps(nodes):
    """Fresh processes without the persistent cache: ec.solve, then a 4-element sweep of the
    same scene, per engine; the sweep's seconds beyond its run time."""
    rows = []
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    for engine in ("solves", "batched"):
        done = subprocess.run([sys.executable, "-c", FIRST_SWEEP, engine, str(nodes)], env=env,
                              capture_output=True, text=True, check=True)
        report = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append(dict(engine=engine, first_solve_s=round(report["solve"], 2), sweep_s=round(report["sweep"], 2),
                         run_s=round(report["run"], 3), beyond_run_s=round(report["sweep"] - report["run"], 2),
                         compilations=report["compilations"]))
        print(f"  first sweep after a solve, {engine}: {report['sweep']:.2f} s ({report['run']:.3f} s running, "
              f"{report['compilations']} programs compiled)", flush=True)
    return rows


def child(args):
    kappas, taus = grid_values(args.kappas, args.taus)
    run_sweep(kappas, taus, args.nodes)  # compiles: its time minus the compile events is no measure
    out = run_sweep(kappas, taus, args.nodes)
    print(json.dumps(dict(energy=out["energy"].ravel().tolist(), status=out["status"].ravel().tolist(),
                          iterations=out["iterations"].ravel().tolist(), wall=out["wall"], cpu=out["cpu"],
                          compile=out["compile"], executed=out["executed"], calls=out["calls"],
                          devices=out["result"].devices)))


def run_dask(kappas, taus, nodes):
    """The default sweep on a LocalCluster of two worker processes (one thread each)."""
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
        params = {"kappa": kappas, "tau": taus, "heading": heading}
        # Warm-up: each worker loads (or compiles) the programs once.
        ec.sweep(template(), {"kappa": kappas[:2], "tau": taus[:2], "heading": heading}, nodes=nodes,
                 client=client, client_chunk=2, progress=False, warn=False)
        with Clock() as clock:
            result = ec.sweep(template(), params, nodes=nodes, client=client, progress=False, warn=False)
    # The workers' CPU time while solving, plus the client's.
    useful = int(np.sum(result.iterations))
    return dict(energy=result.energy, status=result.status, iterations=result.iterations, wall=clock.wall,
                cpu=result.cpu_time, compile=result.compile_time,
                executed=int(round(useful / result.efficiency)), calls=result.calls)


def loop_over(result):
    """ec.solve over every element's scene of a sweep result; wall and CPU time after the
    first solve (which compiles)."""
    ec.solve(result.scene_at(0), nodes=result.nodes, warn=False)
    energy, status = np.zeros(result.size), np.zeros(result.size, int)
    with Clock() as clock:
        for i in range(result.size):
            sol = ec.solve(result.scene_at(i), nodes=result.nodes, warn=False)
            energy[i], status[i] = float(sol.energy), int(sol.status)
    return energy.reshape(result.shape), status.reshape(result.shape), clock


def other_grids(nodes, out):
    """The default sweep and the loop on the fixed-heading cylinder grid, the sphere grid
    and a grid with one slow element."""
    cylinder = template()
    sphere = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.0, tau=0.0, length=2.0), ec.Rod(**ROD),
                      tether=(1.0, 0.0), heading=0.5)
    k10, t10 = np.meshgrid(np.linspace(0.3, 1.3, 10), np.linspace(0.0, 0.6, 10), indexing="ij")
    slow = {"kappa": np.append(k10.ravel(), 1.0), "tau": np.append(t10.ravel(), 0.0),
            "length": np.append(np.ones(100), 2.0), "heading": np.append(np.ones(100), 2.5)}
    cases = [("cylinder 10x10 fixed heading", cylinder,
              {"kappa": np.linspace(0.3, 1.3, 10), "tau": np.linspace(0.0, 0.6, 10)}, "grid"),
             ("sphere 30x8 length 2", sphere,
              {"kappa": np.linspace(0.2, 3.0, 30), "gamma": np.geomspace(0.01, 0.3, 8)}, "grid"),
             ("one slow element", cylinder, slow, "zip")]
    rows = []
    engines = ("auto", "solves", "batched")  # the default first: what a user gets before any other
    for (name, scene, params, mode), engine in [(case, engine) for case in cases for engine in engines]:
        ec.sweep(scene, params, nodes=nodes, mode=mode, progress=False, warn=False, engine=engine)  # compiles once
        result = ec.sweep(scene, params, nodes=nodes, mode=mode, progress=False, warn=False, engine=engine)
        if engine == "auto":  # the loop once per grid, in the same run
            energy, status, loop_clock = loop_over(result)
            engine = f"default ({result.engine})"
        differ, status_differ, _ = compare(dict(energy=result.energy, status=result.status),
                                           dict(energy=energy, status=status))
        row = dict(grid=name, engine=engine, elements=result.size, loop_wall_s=round(loop_clock.wall, 3),
                   loop_cpu_s=round(loop_clock.cpu, 3), sweep_wall_s=round(result.time, 3),
                   sweep_cpu_s=round(result.cpu_time, 3),
                   cores_busy=round(result.cpu_time / max(result.time, 1e-9), 2),
                   speedup_wall=round(loop_clock.wall / result.time, 2),
                   speedup_cpu=round(loop_clock.cpu / result.cpu_time, 2),
                   iterations=int(result.iterations.sum()), max_iterations=int(result.iterations.max()),
                   efficiency=round(result.efficiency, 3), energy_differs=differ, status_differs=status_differ,
                   converged=int(result.converged.sum()))
        print(f"  {name:30s} {engine:8s} loop {loop_clock.wall:6.2f} s, sweep {result.time:6.2f} s "
              f"({row['speedup_wall']:.2f}x wall, {row['speedup_cpu']:.2f}x cpu, {row['cores_busy']:.2f} cores), "
              f"max {row['max_iterations']} iterations, {differ} energies differ", flush=True)
        rows.append(row)
    path = os.path.join(out, "sweep_grids.csv")
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return rows


def compare(run, reference):
    """Elements whose energy differs from the loop's by more than 1e-8 relative (plus 1e-16
    absolute: zero-energy states, e.g. compatible curves on the sphere, agree to rounding of
    zero), and whose status differs; plus how many of the different ones are lower."""
    e, r = run["energy"], reference["energy"]
    both = np.isfinite(e) & np.isfinite(r)
    gap = np.where(both, np.abs(e - r) - 1e-16, np.where(np.isfinite(e) == np.isfinite(r), 0.0, np.inf))
    differ = gap > 1e-8 * np.where(both, np.abs(r), 1.0)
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
    record("scan warm", run_scan_warm(kappas, taus, args.nodes))
    record(DEFAULT, run_sweep(kappas, taus, args.nodes))
    assert runs[DEFAULT]["result"].engine == "batched" and runs[DEFAULT]["result"].pass_iterations == 2
    record("solves x2", run_sweep(kappas, taus, args.nodes, engine="solves"))
    record("solves x1", run_sweep(kappas, taus, args.nodes, workers=1, engine="solves"))
    batched = dict(engine="batched")
    record("batched 16/2 x1", run_sweep(kappas, taus, args.nodes, workers=1, **batched))
    record("batched 16/4 x2", run_sweep(kappas, taus, args.nodes, pass_iterations=4, **batched))
    record("batched 8/2 x2", run_sweep(kappas, taus, args.nodes, chunk_size=8, **batched))
    record("batched 32/2 x2", run_sweep(kappas, taus, args.nodes, chunk_size=32, **batched))
    record("vmap 16 to completion x1", run_sweep(kappas, taus, args.nodes, pass_iterations=None, workers=1,
                                                 **batched))
    record("warm x2", run_sweep(kappas, taus, args.nodes, warm_start=True))
    record("warm batched 16/20", run_sweep(kappas, taus, args.nodes, chunk_size=16, pass_iterations=20,
                                           warm_start=True, **batched))
    record("2 devices", run_devices(kappas, taus, args.nodes, 2))
    record("dask 2x1", run_dask(kappas, taus, args.nodes))

    loop = runs["loop"]
    kernel = loop["inside_solve"] / n  # seconds of compiled programs per element (Solution.time)
    rows = []
    for name, out in runs.items():
        differ, status_differ, lower = compare(out, loop)
        useful = int(np.sum(out["iterations"]))
        rows.append(dict(strategy=name, elements=n, wall_s=round(out["wall"], 3), cpu_s=round(out["cpu"], 3),
                         compile_s=round(out["compile"], 1), ms_per_element=round(1e3 * out["wall"] / n, 2),
                         speedup_vs_loop_wall=round(loop["wall"] / out["wall"], 2),
                         speedup_vs_loop_cpu=round(loop["cpu"] / out["cpu"], 2),
                         cores_busy=round(out["cpu"] / max(out["wall"], 1e-9), 2),
                         per_element_vs_kernel=round(out["wall"] / n / (kernel / CORES), 2), iterations=useful,
                         slot_iterations=out["executed"],
                         efficiency=round(useful / max(out["executed"], 1), 3),
                         calls=out.get("calls", ""), energy_differs=differ, lower_energy=lower,
                         status_differs=status_differ, converged=int(np.sum(out["status"] == 0)),
                         kernel_ms=round(1e3 * kernel, 3)))
    path = os.path.join(args.out, "sweep.csv")
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    grid_rows = other_grids(args.nodes, args.out)
    first_rows = first_sweeps(args.nodes)
    write_markdown(rows, args, kappas, taus, grid_rows, first_rows)
    figures(runs, kappas, taus, args)
    print(f"wrote {path}, sweep.md and figures to {args.out}")


def write_markdown(rows, args, kappas, taus, grid_rows, first_rows):
    lines = [
        f"# Sweep strategies: {len(kappas)} x {len(taus)} (kappa, tau) grid, unit cylinder, "
        f"{args.nodes} nodes",
        "",
        f"Load average (1 min) at the start and end of the run: {LOAD_START:.1f}, {os.getloadavg()[0]:.1f} "
        f"on {CORES} cores: other sessions' jobs and compilations ran on the machine at the time, so wall "
        f"times are inflated. Cores this process could get ({CORES} threads hashing outside the Python "
        f"lock) at the start and end: {CORES_START:.2f}, {available_cores():.2f}; the cores busy column is "
        "each strategy's share.",
        "",
        f"kbar in [{kappas[0]:.2f}, {kappas[-1]:.2f}], taubar in [{taus[0]:.1f}, {taus[-1]:.1f}], gamma 0.1, "
        "nu 0.5, heading atan2(kbar, taubar). Wall times exclude compilation. The machine is shared: "
        "CPU (process) time is the steadier measure. 'energy differs': elements whose energy differs "
        "from the loop's by more than 1e-8 relative ('lower': of those, how many found a lower "
        "energy). Command: `python benchmarks/sweep.py"
        + ("" if (args.kappas, args.taus, args.nodes) == (25, 40, 64)
           else f" --kappas {args.kappas} --taus {args.taus} --nodes {args.nodes}") + "`.",
        "",
        f"Loop: {rows[0]['kernel_ms']:.2f} ms of single-solve kernel time per element (Solution.time), "
        f"{CORES} cores.",
        "",
        "| strategy | wall s | cpu s | cores busy | compile s | ms/element | x kernel/cores | x loop (wall) | "
        "x loop (cpu) | iterations | slot-iterations | efficiency | energy differs (lower) | status differs | "
        "converged |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['strategy']} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | {r['cores_busy']:.2f} | "
                     f"{r['compile_s']:.1f} | {r['ms_per_element']:.1f} | {r['per_element_vs_kernel']:.2f} | "
                     f"{r['speedup_vs_loop_wall']:.2f} | "
                     f"{r['speedup_vs_loop_cpu']:.2f} | {r['iterations']} | {r['slot_iterations']} | "
                     f"{r['efficiency']:.2f} | {r['energy_differs']} ({r['lower_energy']}) | "
                     f"{r['status_differs']} | {r['converged']} |")
    lines += ["", "The default (engine=\"auto\": the state pool from 500 elements with the cache on, or when this "
              "process holds the pool's programs for the scenes' structure, here after the 25 x 40 grid's runs "
              "for the cylinder grids; else the solves engine), the solves engine and the batched engine (the "
              "state pool) against a loop of ec.solve over the same scenes, other grids (each sweep run once "
              "to compile, then timed):", "",
              "| grid | engine | elements | loop wall s | loop cpu s | sweep wall s | sweep cpu s | cores busy | "
              "x loop (wall) | x loop (cpu) | iterations (max) | efficiency | energy differs | status differs | "
              "converged |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in grid_rows:
        lines.append(f"| {r['grid']} | {r['engine']} | {r['elements']} | {r['loop_wall_s']:.2f} | "
                     f"{r['loop_cpu_s']:.2f} | "
                     f"{r['sweep_wall_s']:.2f} | {r['sweep_cpu_s']:.2f} | {r['cores_busy']:.2f} | "
                     f"{r['speedup_wall']:.2f} | {r['speedup_cpu']:.2f} | {r['iterations']} ({r['max_iterations']}) | "
                     f"{r['efficiency']:.2f} | {r['energy_differs']} | {r['status_differs']} | {r['converged']} |")
    lines += ["", "First sweep (4 elements) after ec.solve of the same scene, fresh process, no persistent cache:", "",
              "| engine | first solve s | sweep s | of which running s | beyond its run s | programs compiled |",
              "|---|---|---|---|---|---|"]
    for r in first_rows:
        lines.append(f"| {r['engine']} | {r['first_solve_s']:.2f} | {r['sweep_s']:.2f} | {r['run_s']:.3f} | "
                     f"{r['beyond_run_s']:.2f} | {r['compilations']} |")
    lines.append("")
    with open(os.path.join(args.out, "sweep.md"), "w") as handle:
        handle.write("\n".join(lines))


def figures(runs, kappas, taus, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from elasticurve import plot

    result = runs[DEFAULT]["result"]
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
