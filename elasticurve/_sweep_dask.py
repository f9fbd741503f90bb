"""`ec.sweep(..., client=client)`: a sweep whose elements run on the workers of a Dask
cluster (`dask.distributed`, optional: `pip install elasticurve[dask]`).

The sweep is resolved and checked here, as a local sweep is (every value, tether and
surface parameter, before anything is sent). Its elements, in C order, are split into
zipped chunks; each chunk ships the template scene (cloudpickled, as Dask does: built-in
surfaces by reference, user functions by value), the chunk's per-element values of every
swept or computed parameter, its starting nodes if given, and the solver options. A
worker enables JAX's persistent compilation cache in the client's cache directory
(a shared file system lets every worker load what one compiled), then runs a local
zipped `ec.sweep` of its chunk (one thread: Dask's worker threads and processes are the
parallelism; the engine the client asked for, by default `ec.solve`'s own programs) and
returns plain arrays. So each worker process traces and compiles the three stage programs
of that engine once, or loads them, and later chunks of any sweep (or solve, for the
default engine) of the same scene structure reuse them.

Failures: a chunk whose worker process dies is rerun by the scheduler on another worker
(Dask's `allowed-failures`, 3 by default); a chunk that raises is retried once
(`retries=1`). A chunk that still fails gives its elements status WORKER_FAILED, NaN
energies and fields, and its error message in `SweepResult.errors`; the other chunks'
elements are unaffected. The progress bar advances as chunks come back.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from . import _checks, _status
from ._energy import ENERGY_PARTS

SCALARS = ("energy", "converged", "status", "iterations", "grad_norm", "energy_error_estimate",
           "min_eigenvalue", "constraint_violation", "h_residual", "k_residual", "max_stretch", "min_stretch")


def _solve_on_worker(scene, params, init, options, cache_dir):
    """One chunk, on a Dask worker: a zipped local sweep; plain arrays back."""
    import elasticurve as ec

    ec.use_fast_compilation()  # in time only when this worker has not run JAX yet
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache_dir:
        ec.enable_cache(cache_dir)
    began = time.perf_counter()
    r = ec.sweep(scene, params, mode="zip", init=init, progress=False, warn=False, workers=1, **options)
    out = {k: np.asarray(getattr(r, k)) for k in SCALARS}
    out["energy_parts"] = {k: np.asarray(v) for k, v in r.energy_parts.items()}
    out["fields"] = {k: np.asarray(v) for k, v in r.fields.items()}
    import os
    import socket

    out["stats"] = dict(time=r.time, compile_time=r.compile_time, compilations=r.compilations, calls=r.calls,
                        cpu_time=r.cpu_time, wall=time.perf_counter() - began, efficiency=r.efficiency,
                        pass_iterations=r.pass_iterations, iterations=int(np.sum(r.iterations)),
                        engine=r.engine, worker=f"{socket.gethostname()}:{os.getpid()}")
    return out


def _check_picklable(scene):
    import cloudpickle

    for label, part in (("scene.surface", scene.surface), ("scene.reference", scene.reference), ("scene", scene)):
        try:
            cloudpickle.dumps(part)
        except Exception as error:
            raise ValueError(f"{label} cannot be sent to the Dask workers ({type(error).__name__}: {error}); "
                             "define its functions at module level or use a built-in surface.") from None


def _engine_of(stats, asked):
    """The engine the chunks ran ("auto" chooses per chunk, by its size; "mixed" if they differ)."""
    engines = {s["engine"] for s in stats}
    if not engines:
        return "batched" if asked == "batched" else "solves"
    return engines.pop() if len(engines) == 1 else "mixed"


def sweep_on_client(client, scene, params, nodes, solver, *, mode, fields, chunk_size, pass_iterations, init,
                    start, progress, discretisation, client_chunk, warm_start, warn, engine="auto"):
    import jax
    from tqdm import tqdm

    from ._solve import check_solve_arguments, make_options
    from ._sweep_grid import batched_scene, check_fields, check_init, check_surfaces_and_tethers, resolve
    from ._sweep_result import SweepResult

    try:
        from dask.distributed import as_completed
    except ImportError:  # pragma: no cover - the extra is not installed
        raise ImportError("client= needs dask.distributed: pip install 'elasticurve[dask]'") from None
    if not hasattr(client, "submit") or not hasattr(client, "scheduler_info"):
        raise ValueError(f"client must be a dask.distributed.Client, got {type(client).__name__}.")
    if warm_start:
        raise ValueError("warm_start=True follows lanes through the grid and cannot be split over a client; "
                         "use warm_start=False with client=.")
    disc = check_solve_arguments(scene, nodes, solver, discretisation)
    _checks.one_of("mode", mode, ("grid", "zip"))
    _checks.one_of("engine", engine, ("auto", "solves", "batched"))
    fields = check_fields(fields)
    make_options(nodes, solver, disc, start=start)  # checks them
    names, shape, echo, flat = resolve(scene, params, mode)
    n = int(np.prod(shape, dtype=int))
    batched = batched_scene(scene, flat, n)
    check_surfaces_and_tethers(scene, batched, flat)
    starts = check_init(init, shape, nodes)
    _check_picklable(scene)
    threads = sum(w.get("nthreads", 1) for w in client.scheduler_info().get("workers", {}).values()) or 1
    if client_chunk is None:
        client_chunk = max(chunk_size, -(-n // (4 * threads)))
    client_chunk = _checks.node_count("client_chunk", client_chunk, 1)
    options = dict(nodes=nodes, solver=solver, fields=fields, chunk_size=chunk_size,
                   pass_iterations=pass_iterations, start=start, discretisation=disc, engine=engine)
    cache_dir = jax.config.jax_compilation_cache_dir
    began, cpu = time.perf_counter(), time.process_time()
    chunks = [np.arange(i, min(i + client_chunk, n)) for i in range(0, n, client_chunk)]
    # NumPy leaves: unpickling them on a worker does not start JAX's backend before the
    # task has set its flags (use_fast_compilation changes the code XLA emits).
    shipped = jax.tree_util.tree_map(np.asarray, scene)
    scattered = client.scatter(shipped, broadcast=True)
    futures = {}
    for k, ids in enumerate(chunks):
        part = {name: values[ids] for name, values in flat.items()}
        future = client.submit(_solve_on_worker, scattered, part, None if starts is None else starts[ids],
                               options, cache_dir, retries=1, pure=False, key=f"elasticurve-sweep-{k}-{id(flat)}")
        futures[future] = k
    out = {k: np.full(n, np.nan) for k in SCALARS}
    out["status"] = np.full(n, _status.WORKER_FAILED, np.int64)
    out["iterations"], out["converged"] = np.zeros(n, np.int64), np.zeros(n, bool)
    out["energy_parts"] = {k: np.full(n, np.nan) for k in ENERGY_PARTS}
    out["fields"] = {}
    errors, stats = [], []
    with tqdm(total=n, disable=not progress, unit="scene", desc="sweep (dask)", smoothing=0.1) as bar:
        for future in as_completed(list(futures)):
            ids = chunks[futures[future]]
            try:
                part = future.result()
            except Exception as error:  # the chunk failed on every attempt: per element, not fatal
                message = f"{type(error).__name__}: {error}"
                errors.extend((int(i), message) for i in ids)
                bar.update(ids.size)
                continue
            for k in SCALARS:
                out[k][ids] = part[k]
            for k in ENERGY_PARTS:
                out["energy_parts"][k][ids] = part["energy_parts"][k]
            for k, v in part["fields"].items():
                if k not in out["fields"]:
                    out["fields"][k] = np.full((n,) + v.shape[1:], np.nan)
                out["fields"][k][ids] = v
            stats.append(part["stats"])
            bar.update(ids.size)
            bar.set_postfix_str(f"{int(np.sum(out['converged']))} converged", refresh=False)
    elapsed = time.perf_counter() - began
    for k in fields:
        out["fields"].setdefault(k, np.full((n, nodes, 3) if k == "xyz" else (n, nodes), np.nan))

    def shaped(a):
        return a.reshape(shape + a.shape[1:])

    compile_time = max((s["compile_time"] for s in stats), default=0.0)
    executed = sum(s["calls"] for s in stats)
    result = SweepResult(
        params=echo,
        energy=shaped(out["energy"]),
        energy_parts={k: shaped(v) for k, v in out["energy_parts"].items()},
        converged=shaped(out["converged"]), status=shaped(out["status"]), iterations=shaped(out["iterations"]),
        grad_norm=shaped(out["grad_norm"]), energy_error_estimate=shaped(out["energy_error_estimate"]),
        min_eigenvalue=shaped(out["min_eigenvalue"]), constraint_violation=shaped(out["constraint_violation"]),
        h_residual=shaped(out["h_residual"]), k_residual=shaped(out["k_residual"]),
        max_stretch=shaped(out["max_stretch"]), min_stretch=shaped(out["min_stretch"]),
        fields={k: shaped(v) for k, v in out["fields"].items()},
        scenes=batched,
        time=elapsed, compile_time=compile_time, compilations=sum(s["compilations"] for s in stats),
        calls=executed,
        efficiency=(sum(s["iterations"] for s in stats) / sum(s["iterations"] / max(s["efficiency"], 1e-300)
                                                               for s in stats)) if stats else 1.0,
        names=names, mode=mode, shape=shape, nodes=nodes, method=solver.name, discretisation=disc.name,
        chunk_size=chunk_size, pass_iterations=stats[0]["pass_iterations"] if stats else 0, warm_start=False,
        devices=0, workers=threads,
        cpu_time=sum(s["cpu_time"] for s in stats) + time.process_time() - cpu,
        errors=tuple(errors), chunks=tuple(stats), engine=_engine_of(stats, engine),
    )
    if warn and not np.all(result.converged):
        failed = int(np.sum(~result.converged))
        warnings.warn(f"elasticurve.sweep: {failed} of {n} elements did not converge: {result.message}",
                      RuntimeWarning, stacklevel=3)
    return result
