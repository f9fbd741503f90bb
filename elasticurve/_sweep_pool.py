"""The sweep's local engines: ec.solve's programs on worker threads (`run_threads`, the
default), and a pool of explicit solver states, a few steps per call, finished slots
refilled (`run_pool`, engine="batched").

Threads. XLA's CPU runtime runs a compiled program outside the Python lock, so `workers`
threads (one per core by default) each solve one element at a time with `ec.solve`'s own
compiled stage programs (`_solve.run_stages`: start, minimisation, report), taking elements
from one shared queue. Nothing is compiled that a solve of the same structure did not
compile, and every element equals `ec.solve` bit for bit.

The state pool. A solve is the solver's init, then steps until done, then its result and
the report (`_newton`, `_lbfgs`, `_solve.report`). The pool splits it the same way into
three batched programs, each `jax.vmap` over B slots:

  start    B elements: problem, starting nodes (the one `ec.solve` takes), initial state;
  advance  B states: at most K steps (Newton iterations or L-BFGS cycles; a vmapped while
           loop that stops when every slot is done or after K steps), the states back;
  finish   B finished states: the certificate and `_solve.report`;
  tail     `advance` at B / 4 slots (from B = 8), for a worker's last few live slots.

A worker keeps B slots. After each call of `advance`, the slots whose element is done
hand their state to the finish buffer and take an element started earlier; the finish and
start programs run on full batches of B (only the last batch of each is padded). So a
slot idles at most K - 1 steps per element, whatever the slowest element needs. The tail:
once a worker's elements are all in slots and at most B / 4 are live, a fourth program,
`advance` at B / 4 slots, runs them (the idle slots of a full batch would cost as much as
live ones: one slow element then holds 4 slots, not 16; benchmarks/sweep.py's grid with
one slow element, 0.56 -> 0.45 s CPU, 0.43-0.53 -> 0.26-0.31 s wall). The state
is the solver's whole state (Newton: nodes, multipliers, escape radius, failures, the last
Hessian and factor; L-BFGS: anchor, factor, optax memory, ...), so a continued slot takes
exactly the steps of the uninterrupted solve, and every element equals `ec.solve` (to
rounding: batched linear algebra). Under vmap a branch on a per-slot value runs both sides
for every slot (Newton's escape direction, its line search); branching on the whole batch
instead (run the escape only when some slot needs it) saved 4 % of CPU time on the
benchmark grid (5.96 against 6.23 s), as one slot of 16 almost always needs it (22 % of
the loop's iterations are indefinite, 90 % of first iterations), so it is not done.
The advance program is traced under `_linalg.batched_slots`: the block-tridiagonal
Cholesky, solves and products of every slot's Hessian are elementwise products and sums
fused over the slots instead of one small LAPACK call or dot per slot (0.61 -> 0.50 ms per
slot-iteration; single solves keep LAPACK, so pool and loop agree to rounding). On fd2
(with charts too: each window in its centre node's chart) its Hessian is assembled window by window, as in single solves
(`_hessian.stencil_derivatives`: 9 products of a three-node window vmapped over the
windows, where the coloured path pushes 15 through the whole energy; 0.19-0.20 -> 0.12
ms CPU per slot at 16 slots on the benchmark cylinder; the same numbers to rounding, and
on the benchmark grid the same iterations). What a slot-iteration still costs: the
Hessian, then the shift search, line search and escape, each run until the batch's
slowest slot is done (16 copies of one element cost 0.31-0.36 ms per slot-iteration with
the coloured Hessian, 16 different elements 0.40-0.50).
`workers` threads each drive their own pool through the same programs. All arrays
between calls are NumPy arrays on the host (the Python side is under 0.1 ms per element).
"""

from __future__ import annotations

import os
import threading
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg, _program_store, _programs, _solvers
from ._solve import (
    objective_at,
    objective_from,
    options_without_limits,
    problem_of,
    report,
    start_is_unresolved,
    starting_nodes,
    with_limits,
)
from ._sweep_result import allocate, store

# Newton iterations per call of `advance`; L-BFGS: 1 cycle. benchmarks/sweep.py, 16 slots:
# 2 idles fewer slot-iterations than 4 (efficiency 0.92 against 0.83) for twice the calls,
# 4.65 against 4.82-4.90 s of CPU on its grid.
DEFAULT_STEPS = 2
PROGRAM_NAMES = ("sweep_start", "sweep_advance", "sweep_finish")
# The tail: once a worker's elements are all started and at most chunk // TAIL_DIVISOR of
# its slots are live, it advances them with a second advance program of that many slots
# (a slow element then holds a small batch, not a full one). Only from chunk >= 2 *
# TAIL_DIVISOR (16 slots: a tail of 4).
TAIL_DIVISOR = 4
TAIL_ELEMENTS = 500  # without the persistent cache, sweeps this long compile the tail


def tail_slots(chunk) -> int:
    """Slots of the tail's advance program (0: none)."""
    return chunk // TAIL_DIVISOR if chunk >= 2 * TAIL_DIVISOR else 0


def default_workers() -> int:
    """One worker thread per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def sweep_start(scenes, init, cold, options):
    """Initial solver states (B,) from `init` (B, N, 3), or from `ec.solve`'s own start
    where `cold`; and for cold elements whether the nodes resolve that start."""
    solver = options.solver  # Newton or LBFGS: init / step / result on explicit state

    def one(scene, x0, use_start):
        problem = problem_of(scene, options)
        start = starting_nodes(scene, problem, options)
        # Node values, from which the objective takes the discretisation's unknowns, as ec.solve does.
        objective = objective_from(problem, jnp.where(use_start, start, x0), options)
        state = solver.init(objective, objective.tether_values, jnp.zeros(objective.n_constraints))
        return state, use_start & start_is_unresolved(problem, start)

    return jax.vmap(one)(scenes, init, cold)


def _point(state):
    """The state's current unknowns (Newton's x; L-BFGS's anchor, where each cycle ends)."""
    return state.x if hasattr(state, "x") else state.anchor


def sweep_advance(scenes, states, limits, options, steps):
    """At most `steps` solver steps of every slot; (states, steps evaluated per slot). The
    solver's tolerances and budget are `limits` (traced, `_solvers.limits`), not the options'."""
    with _linalg.batched_slots():  # see there: fewer kernels per slot-iteration
        return _advance(scenes, states, with_limits(options, limits), steps)


def _advance(scenes, states, options, steps):
    solver = options.solver  # Newton or LBFGS: init / step / result on explicit state

    def one(scene, state):
        objective = objective_at(problem_of(scene, options), _point(state), options)

        def body(carry):
            st, k = carry
            return solver.step(objective, st), k + 1

        state, k = jax.lax.while_loop(lambda c: ~c[0].done & (c[1] < steps), body, (state, jnp.asarray(0)))
        return state, k

    return jax.vmap(one)(scenes, states)


def sweep_finish(scenes, states, unresolved, limits, options):
    """`_solve.report` of finished states: solve_raw's dict with a leading axis B.
    `unresolved` (B,): the slot's element began from a start its nodes do not resolve;
    `limits` the solver's (traced) tolerances."""
    options = with_limits(options, limits)
    solver = options.solver  # Newton or LBFGS: init / step / result on explicit state

    def one(scene, state, start_unresolved):
        problem = problem_of(scene, options)
        objective = objective_at(problem, _point(state), options)
        # One pass in the start's charts: whether they still hold (`_sweep._finish_recharted`).
        return report(problem, start_unresolved, solver.result(objective, state), options, check_charts=True)

    return jax.vmap(one)(scenes, states, unresolved)


# --------------------------------------------------------------------------- host side

def _take(tree, index):
    """Copies (never views: slots are overwritten while finished states wait)."""
    return jax.tree_util.tree_map(lambda a: np.array(a[index]), tree)


def _put(tree, index, values):
    def put(a, v):
        a[index] = v

    jax.tree_util.tree_map(put, tree, values)


def _concrete(placeholders):
    """Placeholders of a stage's output as arguments of the next (no weak types: the driver
    passes NumPy arrays)."""
    return jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), placeholders)


_READY = set()  # pool_key of every pool this process has compiled


def pool_key(batched, options, steps, chunk):
    """What the pool's three programs depend on: the options (not the solver's limits,
    which are the programs' arguments), the steps per call, the slots, and the structure
    (tree, shapes past the element axis, dtypes) of the scenes."""
    leaves, tree = jax.tree_util.tree_flatten(batched)
    return (options_without_limits(options), steps, chunk, tree,
            tuple((np.shape(a)[1:], np.asarray(a).dtype.str) for a in leaves))


def programs_ready(batched, options, steps, chunk) -> bool:
    """This process holds the pool's programs for these scenes and options: a pool costs
    no compilation."""
    return pool_key(batched, options, steps, chunk) in _READY


def compile_programs(batched, nodes, options, steps, chunk, elements=None):
    """The programs for B = chunk slots: (start, advance, finish, the tail's `_Tail` or
    None), seconds tracing, seconds compiling (both 0 when this process already holds
    them). The tail's advance program compiles on a thread of its own meanwhile (`_Tail`)
    when the persistent cache is on (then it is mostly loaded) or the sweep has at least
    TAIL_ELEMENTS `elements` (None: any); else a short first sweep would share the
    interpreter with its tracing (a 4-element sweep ran 0.03 -> 1.06 s)."""
    scenes = _take(batched, np.zeros(chunk, int))
    init = np.zeros((chunk, nodes, 3))
    cold = np.ones(chunk, bool)
    # The tolerances and the budget are arguments of advance and finish (start reads
    # neither): a sweep with another rtol or max_iterations reuses all three programs.
    limits = _solvers.limits(options.solver)
    options = options_without_limits(options)
    stages = [
        ("sweep_start", sweep_start, {"options": options}, lambda: (scenes, init, cold)),
        ("sweep_advance", sweep_advance, {"options": options, "steps": steps},
         lambda started: (scenes, _concrete(started[0]), limits)),
        ("sweep_finish", sweep_finish, {"options": options},
         lambda started, advanced: (scenes, _concrete(started[0]), cold, limits)),
    ]
    programs, trace_s, compile_s = _programs.compile_chain(stages)
    key = pool_key(batched, options, steps, chunk)
    _READY.add(key)
    tail = tail_slots(chunk)
    cached = _program_store._directory() is not None  # the persistent cache and the program store are on
    wanted = elements is None or elements >= TAIL_ELEMENTS or cached
    if not tail or not (wanted or (key, tail) in _TAILS):
        return (*programs, None), trace_s, compile_s

    def tail_args(started):
        states = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct((tail,) + s.shape[1:], s.dtype), started[0])
        return _take(scenes, np.zeros(tail, int)), states, limits

    tail_stages = [stages[0], ("sweep_advance", sweep_advance, {"options": options, "steps": steps}, tail_args)]
    with _TAILS_LOCK:
        if (key, tail) not in _TAILS:
            _TAILS[key, tail] = _Tail(tail_stages)
        return (*programs, _TAILS[key, tail]), trace_s, compile_s


_TAILS = {}  # (pool_key, tail slots) -> _Tail
_TAILS_LOCK = threading.Lock()


class _Tail:
    """The tail's advance program, compiled (or loaded) on a thread of its own, so that no
    sweep waits for it: a pool uses it from the first call after it is ready (a first
    sweep in a fresh process without the cache usually ends before). The thread is not a
    daemon: at exit the interpreter waits for a compilation under way."""

    def __init__(self, stages):
        self.program, self.error = None, None
        self.thread = threading.Thread(target=self._compile, args=(stages,), name="elasticurve-tail-compile")
        self.thread.start()

    def _compile(self, stages):
        try:
            self.program = _programs.compile_chain(stages)[0][1]
        except Exception as error:  # noqa: BLE001 - the pool runs on without a tail, and says so
            self.error = error
            warnings.warn(f"elasticurve: the sweep's tail program did not compile ({error!r}); the pool runs "
                          "its last slots in full batches.", RuntimeWarning, stacklevel=1)

    def get(self):
        """The program, or None while it compiles (or when its compilation failed)."""
        return self.program

    def wait(self):
        self.thread.join()
        return self.program


class _Queue:
    """Elements not yet started, shared by the workers."""

    def __init__(self, n):
        self.next, self.n, self.lock = 0, n, threading.Lock()

    def take(self, count):
        with self.lock:
            ids = np.arange(self.next, min(self.next + count, self.n))
            self.next += ids.size
            return ids


def run_pool(batched, n, starts, options, chunk, steps, workers, programs, on_done, fields, out):
    """Solve elements 0..n-1 of `batched` on `workers` threads of `chunk` slots each.
    `on_done(count)` is called (under a lock) as elements finish; results go into `out`
    (an empty dict, filled from the first finished batch, see `allocate`). Returns
    (calls of advance, slot-iterations executed, iterations useful)."""
    start_program, advance_program, finish_program, tail_compiled = programs
    limits = _solvers.limits(options.solver)  # the advance and finish programs' arguments
    tail = tail_slots(chunk) if tail_compiled is not None else 0
    queue = _Queue(n)
    lock = threading.Lock()
    totals = dict(calls=0, executed=0, useful=0)

    def scenes_of(ids):
        return _take(batched, ids)

    def start_batch(ids):
        """Initial states of `ids` (at most chunk of them), padded to a full batch."""
        padded = np.concatenate([ids, np.full(chunk - ids.size, ids[0])])
        if starts is None:
            init, cold = np.zeros((chunk, options.nodes, 3)), np.ones(chunk, bool)
        else:
            init, cold = starts[padded], np.zeros(chunk, bool)
        states, unresolved = jax.device_get(start_program(scenes_of(padded), init, cold))
        return ids, _take(states, slice(0, ids.size)), np.asarray(unresolved)[:ids.size]

    def finish_batch(ids, states, unresolved):
        count = ids.size
        pad = np.concatenate([np.arange(count), np.zeros(chunk - count, int)])
        padded_states = _take(states, pad)
        raw = jax.device_get(finish_program(scenes_of(ids[pad]), padded_states, np.asarray(unresolved)[pad],
                                            limits))
        raw = {k: (np.asarray(v)[:count] if not isinstance(v, dict) else
                   {p: np.asarray(q)[:count] for p, q in v.items()}) for k, v in raw.items() if v is not None}
        with lock:
            if not out:
                out.update(allocate(n, raw, fields))
            store(out, raw, ids, fields)
            on_done(count)

    def worker():
        slots = None  # the states of the B slots
        element = np.full(chunk, -1)
        unresolved = np.zeros(chunk, bool)
        ready = None  # (ids, states, unresolved) started and waiting for a slot
        finished = []  # (id, state, unresolved) waiting for the finish program
        drained = False  # the queue is empty and every element taken is in a slot
        while not stop.is_set():
            free = np.flatnonzero(element < 0)
            while free.size:
                if ready is None or ready[0].size == 0:
                    ids = queue.take(chunk)
                    if ids.size == 0:
                        drained = True
                        break
                    ready = start_batch(ids)
                ids, states, flags = ready
                take = min(free.size, ids.size)
                if slots is None:
                    slots = _take(states, np.zeros(chunk, int))  # every slot a copy of the first
                _put(slots, free[:take], _take(states, slice(0, take)))
                element[free[:take]], unresolved[free[:take]] = ids[:take], flags[:take]
                ready = (ids[take:], _take(states, slice(take, None)), flags[take:])
                free = free[take:]
            live = np.flatnonzero(element >= 0)
            if live.size == 0:
                break
            tail_program = tail_compiled.get() if drained and live.size <= tail else None
            if tail_program is not None:  # the tail: the live slots in a small batch
                source = np.concatenate([live, np.full(tail - live.size, live[0])])
                new, evaluated = jax.device_get(tail_program(scenes_of(element[source]), _take(slots, source),
                                                             limits))
                _put(slots, live, _take(new, slice(0, live.size)))
                per_slot = np.zeros(chunk, int)
                per_slot[live] = np.asarray(evaluated)[:live.size]
                evaluated, batch = per_slot, tail
            else:
                # Idle slots copy a live slot, so they never run longer than it does.
                source = np.where(element >= 0, np.arange(chunk), live[0])
                inputs = slots if live.size == chunk else _take(slots, source)
                new, evaluated = jax.device_get(advance_program(scenes_of(element[source]), inputs, limits))
                evaluated, batch = np.asarray(evaluated), chunk
                _put(slots, live, _take(new, live))
            with lock:
                totals["calls"] += 1
                totals["executed"] += batch * int(evaluated.max())
                totals["useful"] += int(evaluated[live].sum())
            done = live[np.asarray(slots.done)[live]]
            for slot in done:
                finished.append((element[slot], _take(slots, slot), unresolved[slot]))
            element[done] = -1
            flush(finished, full_only=True)
        flush(finished)

    def flush(finished, full_only=False):
        """Finish the waiting states, B at a time (`full_only`: only full batches, the rest
        waits for more)."""
        while len(finished) >= (chunk if full_only else 1):
            batch, finished[:] = finished[:chunk], finished[chunk:]
            ids = np.array([b[0] for b in batch])
            states = jax.tree_util.tree_map(lambda *a: np.stack(a), *[b[1] for b in batch])
            finish_batch(ids, states, np.array([b[2] for b in batch]))

    stop = threading.Event()  # set on an error or an interrupt: the other workers stop too
    _run_workers(worker, workers, stop, "elasticurve-sweep")
    return totals["calls"], totals["executed"], totals["useful"]


def _run_workers(worker, count, stop, name):
    """`worker()` on `count` threads until each returns. An error in one sets `stop` (the
    workers check it between calls, so the others end too) and is raised here; an interrupt
    of the calling thread sets it as well."""
    errors = []

    def guarded():
        try:
            worker()
        except BaseException as error:  # re-raised in the calling thread
            errors.append(error)
            stop.set()

    threads = [threading.Thread(target=guarded, name=f"{name}-{i}", daemon=True) for i in range(count)]
    for thread in threads:
        thread.start()
    try:
        for thread in threads:
            thread.join()
    except BaseException:  # e.g. KeyboardInterrupt: stop the workers after their current call
        stop.set()
        raise
    if errors:
        raise errors[0]




# --------------------------------------------------------------------------- solve threads

def run_threads(batched, n, starts, options, workers, on_done, fields, out, lanes=None):
    """Solve elements 0..n-1 of `batched` with `ec.solve`'s own compiled stage programs
    (`_solve.run_stages`), one element at a time on each of `workers` threads, taking
    elements from one shared queue. `options` are the sweep's; each element gets the
    options `ec.solve` would make for its scene (kbar = 0 exactly: phi eliminated), so it
    runs the programs `ec.solve` runs and equals it bit for bit.

    `lanes` (lists of element ids) make warm starts: a thread takes a whole lane and starts
    each element from its predecessor's nodes when that one converged (else from the
    element's own start). Returns (solves, seconds compiling, process CPU seconds
    solving: the first element, solved before the threads start, compiles if anything
    does, and counts with its run time on one core)."""
    from ._solve import run_stages, scene_is_straight

    lock = threading.Lock()
    work = [[i] for i in range(n)] if lanes is None else [list(lane) for lane in lanes]
    queue = _Queue(len(work))
    compile_seconds = [0.0]

    def solve(element, init):
        scene = jax.tree_util.tree_map(lambda leaf: leaf[element], batched)
        opts = options._replace(twist_eliminated=scene_is_straight(scene))
        raw, _, timing = run_stages(scene, init, opts)
        raw = jax.device_get(raw)
        with lock:
            compile_seconds[0] += timing["compile_time"]
            one = {k: (np.asarray(v)[None] if not isinstance(v, dict) else
                       {p: np.asarray(q)[None] for p, q in v.items()}) for k, v in raw.items() if v is not None}
            if not out:
                out.update(allocate(n, one, fields))
            store(out, one, np.array([element]), fields)
            on_done(1)
        return raw

    seeds = {}  # work item -> (nodes, converged) of the element solved before its first

    def run_item(item, count=None):
        previous = seeds.pop(item, None)  # (nodes, converged) of the lane's last element
        for element in work[item][:count]:
            if stop.is_set():
                return
            if previous is not None:  # warm: from the predecessor, if it converged
                init = previous[0] if previous[1] else None
            else:
                init = None if starts is None else starts[element]
            raw = solve(element, init)
            previous = (np.stack([raw["u"], raw["v"], raw["phi"]], axis=-1), bool(raw["converged"]))
        if count is not None:
            work[item], seeds[item] = work[item][count:], previous

    def worker():
        while not stop.is_set():
            ids = queue.take(1)
            if ids.size == 0:
                return
            run_item(int(ids[0]))

    stop = threading.Event()
    # The first element here, before the threads start: it compiles (or loads) the
    # programs once, where every thread would otherwise compile them at the same time.
    began = time.perf_counter()
    run_item(0, count=1)
    first_cpu = time.process_time()  # after the compilation the first element did, if any
    first_run = max(time.perf_counter() - began - compile_seconds[0], 0.0)  # on one core
    _run_workers(worker, workers, stop, "elasticurve-solve")
    return n, compile_seconds[0], time.process_time() - first_cpu + first_run
