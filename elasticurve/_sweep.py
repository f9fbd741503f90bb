"""Parameter sweeps: many scenes of one structure, each solved as `ec.solve` solves it.

A sweep varies traced values of a template scene (curvature, torsion, sizes, Poisson ratio,
tether, heading, surface parameters) over a grid (outer product of 1D axes) or over zipped
arrays of one length. Every array leaf of the scene is batched, shape (n, ...) with n the
number of elements in C order, whichever values are swept: the compiled programs depend
only on the scene's structure (its functions and flags), the node count N and the solver
options, so any later sweep of the same scene reuses them.

Engines (`engine=`), every one on explicit solver states (`_newton`'s and `_lbfgs`'s
init/step/result), none continuing a solve through `solve_raw`:

  solves   (the default on one device for fewer than POOL_ELEMENTS elements, without the
           persistent cache POOL_ELEMENTS_UNCACHED, unless this process holds the pool's
           programs for the scenes already; for warm starts and for L-BFGS)
           `ec.solve`'s own three compiled stage programs (`_solve.run_stages`) on one
           worker thread per core, one element at a time per thread from a shared queue
           (`_sweep_pool.run_threads`). It compiles nothing a
           solve of the same structure has not compiled (and a later solve compiles
           nothing), every element equals `ec.solve` bit for bit (kbar = 0 elements take
           its specialised program too), and a slow element holds one thread only.
           Warm starts run lanes along a snake through the grid, one lane per thread at
           a time.
  batched  (the default for cold-start Newton sweeps of POOL_ELEMENTS or more on one
           device, or of any size once this process has compiled the pool for scenes of
           this structure and these options, and on several devices) the state pool (`_sweep_pool.run_pool`, one
           device): B slots per worker thread of explicit Newton states (or L-BFGS
           states, a step being a cycle), advanced `pass_iterations` steps per call of one
           vmapped program, finished slots refilled; about 0.75x a solve's CPU time per
           element, equal to it to rounding. With warm starts or several devices, the
           refill engine below.

The refill engine (`_run`) calls one program on B slots: slots that take a new element
start it (`ec.solve`'s start or the given nodes), every slot advances at most
`pass_iterations` Newton iterations from its state, and the report is made of each slot;
finished slots take the next element (the next of their lane, for warm starts), the
others keep their state. With several devices each call is split over them
(`shard_map`). L-BFGS there runs each element to its end. The last, partial call is
padded with copies of live slots, never recompiled. `client=` sends zipped chunks to a
Dask cluster (`_sweep_dask`).

Shapes: a grid sweep over axes of lengths (m_1, ..., m_k) has result arrays of shape
(m_1, ..., m_k); a zipped sweep of length n has shape (n,); per-node fields add (N,) or
(N, 3) for xyz.
"""

from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _compilation, _programs, _solvers, _status, _sweep_pool
from . import _discretisation as disc_mod
from ._energy import ENERGY_PARTS
from ._scene import Scene
from ._solve import (
    check_solve_arguments,
    make_options,
    minimise,
    options_without_limits,
    problem_and_start,
    report,
    with_limits,
)
from ._sweep_grid import (
    MODES,
    batched_scene,
    check_fields,
    check_init,
    check_surfaces_and_tethers,
    resolve,
)
from ._sweep_result import SweepResult, allocate, store

ENGINES = ("auto", "solves", "batched")
# Elements per call and iterations per call, from benchmarks/sweep.py (25 x 40 cylinder
# grid, 64 nodes): a vmapped slot costs about the same per iteration from 8 slots up, while
# the share of slots idling behind the slowest element grows with the chunk (efficiency
# 0.67 at 16, 0.4 at 64); a cap of 20 (a divisor of the default budget of 200) costs nothing
# on that grid and keeps one element that runs to the budget from holding its chunk.
DEFAULT_CHUNK = 16
DEFAULT_PASS_ITERATIONS = 20
# engine="auto" on one device: Newton sweeps (cold starts) of at least POOL_ELEMENTS elements
# with the persistent compilation cache on (ec.enable_cache), or POOL_ELEMENTS_UNCACHED
# without it, run the state pool; the others ec.solve's programs on threads. The pool's CPU
# time per element is about 0.85x the solves engine's (benchmarks/sweep.py: 4.9-5.1 against
# 5.9-6.0 ms), but its three programs are its own: 6-20 s to compile the first time (3-7 s
# to load from the cache), which a few hundred elements do not win back, and without the
# cache every process pays it again.
POOL_ELEMENTS = 500
POOL_ELEMENTS_UNCACHED = 20000
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


# --------------------------------------------------------------------------- the program

def _solve_chunk(scenes, init, cold, fresh, states, slot_unresolved, limits, options, steps):
    """One call of the refill engine on B slots. Newton: slots where `fresh` (B,) take a new
    element, started from `init` (B, N, 3) or, where `cold`, from `ec.solve`'s own start
    (`_sweep_pool.sweep_start`); every slot then runs at most `steps` iterations from its
    explicit Newton state (`_sweep_pool.sweep_advance`), and the report is made of every
    slot (`_sweep_pool.sweep_finish`; the driver keeps the finished ones). Returns (report
    dict with a leading axis B, the states, whether each slot's element began from a start
    its nodes do not resolve: `slot_unresolved` (B,) for slots going on). L-BFGS (`states`
    None) runs each element to completion through `ec.solve`'s stages. The solver's
    tolerances and budget are `limits` (traced: the program is keyed without them)."""
    if options.method != "newton":
        options = with_limits(options, limits)

        def one(scene, x0, use_start):
            problem, start, unresolved = problem_and_start(scene, options)
            result = minimise(problem, jnp.where(use_start, start, x0), options)
            unresolved = use_start & unresolved
            return report(problem, unresolved, result, options), unresolved

        raw, unresolved = jax.vmap(one)(scenes, init, cold)
        return raw, None, unresolved
    started, started_unresolved = _sweep_pool.sweep_start(scenes, init, cold, options)
    states = jax.tree_util.tree_map(
        lambda new, old: jnp.where(fresh.reshape(fresh.shape + (1,) * (new.ndim - 1)), new, old), started, states)
    unresolved = jnp.where(fresh, started_unresolved, slot_unresolved)
    states, _ = _sweep_pool.sweep_advance(scenes, states, limits, options, steps)
    return _sweep_pool.sweep_finish(scenes, states, unresolved, limits, options), states, unresolved


_solve_chunk_compiled = _compilation.jit(_solve_chunk, static_argnames=("options", "steps"))


def _solve_sharded(scenes, init, cold, fresh, states, slot_unresolved, limits, options, steps, mesh):
    """`_solve_chunk` with the batch split over the devices of `mesh`. Each device runs
    its own vmapped loops on its share: it waits only for its own slowest element and
    needs no collective, where jit's automatic partitioning of the same program keeps one
    loop over all devices (an all-reduce of the stopping test every iteration).
    check_vma is off because the solver linearises with tangents that do not vary over
    devices, which shard_map's type check rejects although all the work is per device.
    On CPU host devices the shards share the machine's cores, so the split saves little
    there (benchmarks/sweep.py); it pays on several accelerators."""
    spec = jax.sharding.PartitionSpec("sweep")
    per_device = jax.shard_map(lambda a, b, c, d, e, f, g: _solve_chunk(a, b, c, d, e, f, g, options, steps),
                               mesh=mesh, in_specs=(spec,) * 6 + (jax.sharding.PartitionSpec(),), out_specs=spec,
                               check_vma=False)
    return per_device(scenes, init, cold, fresh, states, slot_unresolved, limits)


_solve_sharded_compiled = _compilation.jit(_solve_sharded, static_argnames=("options", "steps", "mesh"))
_PROGRAM_NAMES = ("_solve_chunk", "_solve_sharded")


class _CompileMonitor:
    """Sums tracing and compilation time while a sweep runs, and counts compilations of
    the batched program (jax.monitoring reports each with the function's name)."""

    def __init__(self):
        self.seconds = 0.0
        self.compilations = 0

    def __call__(self, event, duration, **kwargs):
        if event in _COMPILE_EVENTS:
            self.seconds += duration
            name = str(kwargs.get("fun_name", ""))
            if event == _COMPILE_EVENTS[-1] and any(p in name for p in _PROGRAM_NAMES):
                self.compilations += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)


# --------------------------------------------------------------------------- scheduling

def _snake_order(shape):
    """C-order traversal with every other line reversed, in every dimension (a reflected
    mixed-radix Gray code): consecutive elements are grid neighbours."""
    index = np.indices(shape).reshape(len(shape), -1)
    out = index.copy()
    for axis in range(1, len(shape)):
        outer = np.ravel_multi_index(tuple(index[:axis]), shape[:axis]) if axis > 0 else 0
        out[axis] = np.where(outer % 2 == 1, shape[axis] - 1 - index[axis], index[axis])
    return np.ravel_multi_index(tuple(out), shape)


def _lanes(order, count):
    """Split a traversal into `count` contiguous lanes of near-equal length."""
    return [list(part) for part in np.array_split(order, count) if len(part)]


def _devices(devices):
    """The devices a sweep spreads over: all local ones by default."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices must name at least one device.")
    return devices


def _call(mesh, scenes, init, cold, fresh, states, unresolved, options, steps):
    """One call of the batched program, on one device or split over a mesh. The solver's
    limits are the program's arguments: a sweep with another rtol or budget reuses it."""
    limits = _solvers.limits(options.solver)
    options = options_without_limits(options)
    if mesh is None:
        return _solve_chunk_compiled(scenes, init, cold, fresh, states, unresolved, limits, options=options,
                                     steps=steps)
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("sweep"))
    scenes, init, cold, fresh, states, unresolved = jax.device_put((scenes, init, cold, fresh, states, unresolved),
                                                                   sharding)
    return _solve_sharded_compiled(scenes, init, cold, fresh, states, unresolved, limits, options=options,
                                   steps=steps, mesh=mesh)


def sweep(scene: Scene, params: dict, nodes: int = 64, solver="newton", *, mode: str = "grid",
          fields=("u", "v", "phi"), chunk_size: int = DEFAULT_CHUNK, pass_iterations="auto",
          warm_start: bool = False, init=None, start: str = "auto", progress: bool = True, devices=None,
          discretisation=disc_mod.DEFAULT_DISCRETISATION, workers="auto", client=None,
          client_chunk: int | None = None, engine: str = "auto", warn: bool = True, method=None,
          **solver_options) -> SweepResult:
    """Solve `scene` for every combination of swept values, batched through `jax.vmap`.

    Args:
        scene: the template; values not swept keep the template's.
        params: name -> values. Names: "kappa", "tau", "length", "gamma" (or "gamma_h",
            "gamma_w"; "h", "W" for absolute sizes), "nu", "Y", "heading", "tether" (values
            (m, 2)) or its components "u0", "v0", and the surface's parameters by name
            ("radius", or "surface.radius"). A value may be a callable: it receives the
            swept values as arrays of the sweep's shape and returns this parameter's values
            (e.g. heading=lambda p: np.arctan2(p["kappa"], p["tau"])).
        nodes, solver (or method), its options as keywords, discretisation: as for
            `ec.solve`; max_iterations is each element's total budget.
        mode: "grid" (outer product of the arrays, in the order given) or "zip".
        fields: per-node fields to keep ("u", "v", "phi", "xyz", "stretch", ...; "all").
        chunk_size: elements solved at once, 16 by default (rounded up to a multiple of the
            device count).
        pass_iterations: the batched engines' steps per call (Newton iterations; L-BFGS
            cycles in the state pool); elements that have not finished go on from their
            state in the next call, so one slow element does not hold a whole chunk.
            "auto": 2 (1 L-BFGS cycle) in the state pool, 20 in the refill engine (warm
            starts, several devices), where L-BFGS is not capped. None: each chunk runs to
            completion. The solves engine runs every element to its end in one go.
        workers: threads of the solves engine or of the state pool (each with its own
            chunk_size slots): "auto" is one per core; 1 keeps to the calling thread.
        engine: "auto" (on the default device alone: "batched" for Newton sweeps without
            warm starts of at least 500 elements with the persistent cache on, 20000
            without it, else "solves"; on several devices "batched"), "solves" (ec.solve's
            programs on worker threads) or "batched" (vmapped explicit solver states; see
            the module docstring).
        client: a `dask.distributed.Client`: the elements run on its workers in zipped
            chunks of `client_chunk` elements (default: about four chunks per worker
            thread), each worker sweeping its chunk locally (see `_sweep_dask`).
        warm_start: start each element from its neighbour's solution (continuation along a
            snake through the grid, in chunk_size lanes) instead of the geodesic guess:
            follows one branch of solutions, which may not be the one a cold start finds.
        init: starting nodes (N, 3) for every element, or shape + (N, 3) per element.
        start: the start of elements without init, as for `ec.solve` ("auto", "geodesic").
        progress: show a tqdm progress bar with an ETA.
        devices: devices to spread each chunk over (default: all local devices).
        warn: emit one RuntimeWarning when some elements did not converge.

    Every element gets a status; failures (non-convergence, non-finite energies, saddles)
    never stop the sweep.
    """
    solver = _solvers.from_arguments(solver, method, solver_options)
    if client is not None:
        from ._sweep_dask import sweep_on_client

        return sweep_on_client(client, scene, params, nodes, solver, mode=mode, fields=fields,
                               chunk_size=chunk_size, pass_iterations=pass_iterations, init=init,
                               start=start, progress=progress, discretisation=discretisation,
                               client_chunk=client_chunk, warm_start=warm_start, warn=warn, engine=engine)
    disc = check_solve_arguments(scene, nodes, solver, discretisation)
    method, budget = solver.name, solver.max_steps
    # The dense solver's threads hang (below) unless "auto" may pick the banded one instead.
    auto_banded = solver.linear_solver == "auto" and disc.banded
    _checks.one_of("mode", mode, MODES)
    fields = check_fields(fields)
    chunk_size = _checks.node_count("chunk_size", chunk_size, 1)
    if not isinstance(warm_start, bool):
        raise ValueError(f"warm_start must be True or False, got {warm_start!r}.")
    workers = _sweep_pool.default_workers() if isinstance(workers, str) and workers == "auto" else \
        _checks.node_count("workers", workers, 1)
    devices = _devices(devices)
    _checks.one_of("engine", engine, ENGINES)
    # ec.solve's programs run on the default device.
    on_default = devices == [jax.local_devices()[0]]
    names, shape, echo, flat = resolve(scene, params, mode)
    n = int(np.prod(shape, dtype=int))
    # The element's whole budget: the solver states carry it over the calls. Without a
    # scene, the batched engines run the general program, whatever the values (solve,
    # and so the solves engine, specialises kbar = 0 scenes).
    options = make_options(nodes, solver, disc, start=start)
    batched = batched_scene(scene, flat, n)
    check_surfaces_and_tethers(scene, batched, flat)
    starts = check_init(init, shape, nodes)
    if engine == "auto":
        # The pool costs less per element but compiles programs of its own (see POOL_ELEMENTS):
        # it is taken for many elements, or whenever this process already holds its programs.
        cached = bool(jax.config.jax_compilation_cache_dir)
        pool = method == "newton" and not warm_start and (
            n >= (POOL_ELEMENTS if cached else POOL_ELEMENTS_UNCACHED)
            or (len(devices) == 1 and _pool_at_hand(batched, options, pass_iterations, method, budget,
                                                    chunk_size, workers, auto_banded)))
        engine = "batched" if pool or not on_default else "solves"
    if engine == "solves" and not on_default:
        raise ValueError("engine='solves' runs on the default device; pass devices=jax.devices()[:1] or "
                         "engine='batched'.")
    pooled = engine == "batched" and not warm_start and len(devices) == 1
    if pooled:
        steps = _pool_steps(pass_iterations, method, budget)
    else:
        steps = _pass_cap(pass_iterations, method, budget) if method == "newton" else budget
        # (L-BFGS runs each element of the refill engine to its end, see _solve_chunk)
    n_devices = 1 if engine == "solves" else len(devices)
    chunk = 1 if engine == "solves" else -(-chunk_size // n_devices) * n_devices
    mesh = None
    if n_devices > 1:
        if options.linear_solver == "dense" and auto_banded:
            # Dense triangular solves hang when several CPU devices run them at once (XLA
            # CPU runtime, jax 0.10.2); the banded solver agrees with them to rounding.
            options = options.with_solver(linear_solver="banded")
        if options.linear_solver == "dense":
            raise ValueError("sweeps over several devices need the banded linear solver (dense "
                             "triangular solves hang on concurrent CPU devices); use discretisation="
                             "'fd2' with linear_solver='auto' or 'banded', or devices=jax.devices()[:1].")
        mesh = jax.sharding.Mesh(np.array(devices), ("sweep",))

    if pooled:
        options, workers = _pool_options(options, workers, auto_banded)
    if engine == "solves":
        # ec.solve's own programs: its options (fields=None: its report, every field computed).
        lanes = _lanes(_snake_order(shape), min(chunk_size, n)) if warm_start else None
        out, stats, elapsed, compile_time, compilations = _run_solves(
            batched, n, starts, options, workers, progress, fields, lanes)
        cap = budget  # each element runs to its end in one go
    elif pooled:
        out, stats, elapsed, compile_time, compilations = _run_pooled(
            batched, n, starts, options, chunk, steps, workers, progress, fields, devices[0])
        cap = steps
    else:
        with _CompileMonitor() as monitor:
            start_time, cpu = time.perf_counter(), time.process_time()
            out, stats = _run(batched, n, shape, starts, options, steps, chunk, warm_start, mesh,
                              progress, fields)
            elapsed = time.perf_counter() - start_time - monitor.seconds
            stats["cpu"] = time.process_time() - cpu  # compilation included, if any
        compile_time, compilations = monitor.seconds, monitor.compilations
        workers, cap = 1, steps
    if engine != "solves" and method == "newton" and scene.surface.atlas:
        extra = _finish_recharted(out, batched, options, workers, fields, budget)
        elapsed, compile_time = elapsed + extra[0], compile_time + extra[1]
        compilations += extra[2]

    def shaped(a):
        return a.reshape(shape + a.shape[1:])

    result = SweepResult(
        params=echo,
        energy=shaped(out["energy"]),
        energy_parts={k: shaped(out["energy_parts"][k]) for k in ENERGY_PARTS},
        converged=shaped(out["converged"]),
        status=shaped(out["status"]),
        iterations=shaped(out["iterations"]),
        grad_norm=shaped(out["grad_norm"]),
        energy_error_estimate=shaped(out["energy_error_estimate"]),
        min_eigenvalue=shaped(out["min_eigenvalue"]),
        constraint_violation=shaped(out["constraint_violation"]),
        h_residual=shaped(out["h_residual"]),
        k_residual=shaped(out["k_residual"]),
        max_stretch=shaped(out["max_stretch"]),
        min_stretch=shaped(out["min_stretch"]),
        fields={k: shaped(out[k]) for k in fields},
        scenes=batched,
        time=max(elapsed, 0.0),
        compile_time=compile_time,
        compilations=compilations,
        calls=stats["calls"],
        efficiency=stats["efficiency"],
        names=names, mode=mode, shape=shape, nodes=nodes, method=method,
        discretisation=disc.name, chunk_size=chunk, pass_iterations=cap, warm_start=warm_start,
        devices=n_devices, workers=workers, cpu_time=stats["cpu"], engine=engine,
    )
    if warn and not np.all(result.converged):
        failed = int(np.sum(~result.converged))
        warnings.warn(f"elasticurve.sweep: {failed} of {n} elements did not converge: {result.message}",
                      RuntimeWarning, stacklevel=2)
    return result


def _finish_recharted(out, batched, options, workers, fields, budget):
    """The batched Newton engines run each element in the charts of its start, one pass of
    `_solve.minimise`; where the minimum lies in charts the rule no longer gives its curve,
    the report says the iteration limit (status 1, before the element's budget). Those
    elements go on as `ec.solve`'s next pass does: solved from their nodes by its own
    programs (which re-chart them), their iterations added to the pass's. Updates `out` in
    place (its fields always hold the nodes); returns (seconds solving, seconds compiling,
    programs compiled)."""
    moved = np.flatnonzero((out["status"] == _status.MAX_ITERATIONS) & (out["iterations"] < budget))
    if moved.size == 0:
        return 0.0, 0.0, 0
    subset = jax.tree_util.tree_map(lambda leaf: leaf[moved], batched)
    nodes = np.stack([out["u"][moved], out["v"][moved], out["phi"][moved]], axis=-1)
    again, _, elapsed, compile_time, compilations = _run_solves(subset, moved.size, nodes, options, workers, False,
                                                                fields, None)
    iterations = out["iterations"][moved] + again["iterations"]
    _store_finished(out, again, moved)
    out["iterations"][moved] = iterations
    return elapsed, compile_time, compilations


def _store_finished(out, again, elements):
    """`again` (result arrays of the elements, as `_run_solves` gives them) into `out`."""
    for k, value in again.items():
        if k not in out:
            continue
        if isinstance(value, dict):
            for part, v in value.items():
                out[k][part][elements] = v
        else:
            out[k][elements] = value


def _pass_cap(pass_iterations, method, budget):
    """Iterations per call. "auto" takes the largest divisor of the budget up to
    DEFAULT_PASS_ITERATIONS, so that every element gets exactly its budget; an explicit cap
    that does not divide it rounds the budget up to whole calls."""
    if isinstance(pass_iterations, str) and pass_iterations == "auto":
        if method != "newton":
            return budget
        return max(d for d in range(1, min(DEFAULT_PASS_ITERATIONS, budget) + 1) if budget % d == 0)
    if pass_iterations is None:
        return budget
    cap = _checks.node_count("pass_iterations", pass_iterations, 1)
    return min(cap, budget)


def _pool_options(options, workers, auto_banded):
    """The options and worker threads the state pool runs with."""
    if workers > 1 and options.linear_solver == "dense":
        if auto_banded:
            # Dense triangular solves hang when two threads run vmapped ones at once (XLA
            # CPU runtime, jax 0.10.2, as on several CPU devices); the banded solver agrees
            # with them to rounding.
            return options.with_solver(linear_solver="banded"), workers
        return options, 1  # the dense solver, asked for or needed (Chebyshev): one thread
    return options, workers


def _pool_at_hand(batched, options, pass_iterations, method, budget, chunk_size, workers, auto_banded):
    """The state pool of these scenes and options is compiled in this process already."""
    options, _ = _pool_options(options, workers, auto_banded)
    return _sweep_pool.programs_ready(batched, options, _pool_steps(pass_iterations, method, budget), chunk_size)


def _pool_steps(pass_iterations, method, budget):
    """Steps per call of the pool's advance program: Newton iterations, or L-BFGS cycles."""
    if isinstance(pass_iterations, str) and pass_iterations == "auto":
        return min(_sweep_pool.DEFAULT_STEPS if method == "newton" else 1, budget)
    if pass_iterations is None:
        return budget
    return min(_checks.node_count("pass_iterations", pass_iterations, 1), budget)


def _run_solves(batched, n, starts, options, workers, progress, fields, lanes):
    """Every element by `ec.solve`'s own programs on worker threads (`_sweep_pool.run_threads`):
    (out, stats, seconds solving, seconds compiling, programs compiled)."""
    from tqdm import tqdm

    before = _programs.compiled_count()
    began = time.perf_counter()
    out = {}
    with tqdm(total=n, disable=not progress, unit="scene", desc="sweep", smoothing=0.1) as bar:
        def on_done(count):
            bar.update(count)
            bar.set_postfix_str(f"{int(np.sum(out['converged']))} converged", refresh=False)

        solves, compile_time, threads_cpu = _sweep_pool.run_threads(batched, n, starts, options, workers, on_done,
                                                                    fields, out, lanes)
    elapsed = time.perf_counter() - began - compile_time
    stats = dict(calls=solves, efficiency=1.0, cpu=threads_cpu)  # without compilation
    return out, stats, elapsed, compile_time, _programs.compiled_count() - before


def _run_pooled(batched, n, starts, options, chunk, steps, workers, progress, fields, device):
    """The state pool (`_sweep_pool`): (out, stats, seconds solving, seconds compiling,
    programs compiled)."""
    from tqdm import tqdm

    before = _programs.compiled_count()
    began = time.perf_counter()
    with jax.default_device(device):
        programs, _, _ = _sweep_pool.compile_programs(batched, options.nodes, options, steps, chunk, n)
    compiled, cpu = time.perf_counter(), time.process_time()
    out = {}
    with tqdm(total=n, disable=not progress, unit="scene", desc="sweep", smoothing=0.1) as bar:
        def on_done(count):
            bar.update(count)
            bar.set_postfix_str(f"{int(np.sum(out['converged']))} converged", refresh=False)

        calls, executed, useful = _sweep_pool.run_pool(batched, n, starts, options, chunk, steps, workers,
                                                       programs, on_done, fields, out)
    elapsed = time.perf_counter() - compiled
    stats = dict(calls=calls, efficiency=useful / executed if executed else 1.0, cpu=time.process_time() - cpu)
    return out, stats, elapsed, compiled - began, _programs.compiled_count() - before


def _run(batched, n, shape, starts, options, steps, chunk, warm_start, mesh, progress, fields):
    """Drive the batched program over all elements: a pool of `chunk` slots; a slot whose
    element has finished takes the next element (the next of its lane, for warm starts);
    a slot whose element has not keeps its explicit Newton state and goes on from it in the
    next call, `steps` iterations at most per call (L-BFGS runs each element to the end)."""
    from tqdm import tqdm

    nodes = options.nodes
    newton = options.method == "newton"
    lanes = _lanes(_snake_order(shape), min(chunk, n)) if warm_start else [list(range(n))]
    lane_of_slot = np.arange(chunk) if warm_start else np.zeros(chunk, int)
    element = np.full(chunk, -1)
    x0 = np.zeros((chunk, nodes, 3))
    cold = np.ones(chunk, bool)
    fresh = np.ones(chunk, bool)
    states = None
    if newton:  # placeholders: every slot is fresh in the first call
        shapes = jax.eval_shape(lambda sc: _sweep_pool.sweep_start(sc, x0, cold, options)[0],
                                jax.tree_util.tree_map(lambda leaf: leaf[np.zeros(chunk, int)], batched))
        states = jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), shapes)
    unresolved = np.zeros(chunk, bool)  # the element's cold start was not resolved
    last = {}  # lane -> (nodes, converged) of its latest finished element
    out = None
    calls, executed, useful = 0, 0, 0
    done_before = np.zeros(chunk, np.int64)  # iterations of the slot's element before this call

    def take_next(slot):
        lane = lane_of_slot[slot]
        if lane >= len(lanes) or not lanes[lane]:
            return
        e = lanes[lane].pop(0)
        element[slot], fresh[slot], done_before[slot] = e, True, 0
        if warm_start and lane in last:
            x0[slot], cold[slot] = last[lane][0], not last[lane][1]
        elif starts is not None:
            x0[slot], cold[slot] = starts[e], False
        else:
            cold[slot] = True

    with tqdm(total=n, disable=not progress, unit="scene", desc="sweep", smoothing=0.1) as bar:
        bar.set_postfix_str("compiling")
        while True:
            for slot in np.flatnonzero(element < 0):
                take_next(slot)
            live = np.flatnonzero(element >= 0)
            if live.size == 0:
                break
            # Idle slots copy a live slot's inputs, so they never run longer than it does.
            source = np.where(element >= 0, np.arange(chunk), live[0])
            ids = element[source]
            scenes = jax.tree_util.tree_map(lambda leaf, ids=ids: leaf[ids], batched)
            slot_states = None if states is None else jax.tree_util.tree_map(lambda a, s=source: a[s], states)
            raw, new_states, new_unresolved = jax.device_get(
                _call(mesh, scenes, x0[source], cold[source], fresh[source], slot_states, unresolved[source], options,
                      steps))
            calls += 1
            its = np.asarray(raw["iterations"])
            ran = its - np.where(fresh[source], 0, done_before[source])
            executed += chunk * int(ran.max())
            useful += int(ran[live].sum())
            if out is None:
                out = allocate(n, raw, fields)
            unresolved[:] = np.where(fresh, np.asarray(new_unresolved), unresolved)
            finished = np.ones(chunk, bool) if states is None else np.asarray(new_states.done)
            if states is not None:
                states = new_states
            going, done = live[~finished[live]], live[finished[live]]
            fresh[live], done_before[going] = False, its[going]
            store(out, raw, element[done], fields, slots=done)
            solved = np.stack([raw["u"], raw["v"], raw["phi"]], axis=-1)
            for slot in done:
                last[lane_of_slot[slot]] = (solved[slot], bool(raw["converged"][slot]))
            element[done] = -1
            bar.set_postfix_str(f"{int(np.sum(out['converged']))} converged", refresh=False)
            bar.update(done.size)
    return out, dict(calls=calls, efficiency=useful / executed if executed else 1.0)
