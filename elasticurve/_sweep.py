"""Parameter sweeps: many scenes of one structure, each solved as `ec.solve` solves it.

A sweep varies traced values of a template scene (curvature, torsion, sizes, Poisson ratio,
tether, heading, surface parameters) over a grid (outer product of 1D axes) or over zipped
arrays of one length. Every array leaf of the scene is batched, shape (n, ...) with n the
number of elements in C order, whichever values are swept: the compiled programs depend
only on the scene's structure (its functions and flags), the node count N and the solver
options, so any later sweep of the same scene reuses them.

Engines (`engine=`), every one on explicit solver states (`_newton`'s and `_lbfgs`'s
init/step/result), none continuing a solve through `solve_raw`:

  solves   (the default on one device) `ec.solve`'s own three compiled stage programs
           (`_solve.run_stages`) on one worker thread per core, one element at a time per
           thread from a shared queue (`_sweep_pool.run_threads`). It compiles nothing a
           solve of the same structure has not compiled (and a later solve compiles
           nothing), every element equals `ec.solve` bit for bit (kbar = 0 elements take
           its specialised program too), and a slow element holds one thread only.
           Warm starts run lanes along a snake through the grid, one lane per thread at
           a time.
  batched  the state pool (`_sweep_pool.run_pool`, one device): B slots per worker
           thread of explicit Newton states (or L-BFGS states, a step being a cycle),
           advanced `pass_iterations` steps per call of one vmapped program, finished
           slots refilled. With warm starts or several devices, the refill engine below.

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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _programs, _solvers, _status, _sweep_pool
from . import _discretisation as disc_mod
from . import surfaces as builtin_surfaces
from ._energy import ENERGY_PARTS, make_problem
from ._scene import Scene
from ._solve import check_solve_arguments, make_options, solve_raw, start_is_unresolved, starting_nodes

MODES = ("grid", "zip")
ENGINES = ("auto", "solves", "batched")
# Per-node outputs of solve_raw; everything else it returns is one number per element.
NODE_FIELDS = ("u", "v", "phi", "s", "xyz", "stretch", "k_g", "k_n", "k_n2", "tau_g", "H", "K",
               "kappa_bar", "tau_bar", "axial_stress", "multipliers")
SCALAR_FIELDS = ("energy", "converged", "status", "iterations", "grad_norm", "energy_error_estimate",
                 "min_eigenvalue", "constraint_violation", "h_residual", "k_residual")
# Elements per call and iterations per call, from benchmarks/sweep.py (25 x 40 cylinder
# grid, 64 nodes): a vmapped slot costs about the same per iteration from 8 slots up, while
# the share of slots idling behind the slowest element grows with the chunk (efficiency
# 0.67 at 16, 0.4 at 64); a cap of 20 (a divisor of the default budget of 200) costs nothing
# on that grid and keeps one element that runs to the budget from holding its chunk.
DEFAULT_CHUNK = 16
DEFAULT_PASS_ITERATIONS = 20
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


class SweepResult(eqx.Module):
    """Solutions of a sweep, as arrays shaped like the sweep (`shape`).

    `params` echoes what was swept: for a grid, each axis's 1D values (tether: (m, 2)); for
    a zipped sweep, the arrays of length n; values computed by a callable, their arrays of
    the sweep's shape. `names` lists the swept names in axis order. `fields` holds the
    chosen per-node fields, shape + (N,) (xyz: shape + (N, 3)). Statistics: `time` is the
    wall time without compilation, `compile_time` the tracing and compilation inside the
    sweep, `compilations` how many programs it compiled (0 when an earlier sweep, or for
    the solves engine an earlier solve, compiled them), `calls` the calls of the batched
    program (the solves engine: elements solved), and `efficiency` the useful share of
    the steps the batched loops executed (sum over elements over chunk size x sum over
    calls of the slowest slot; 1 for the solves engine), `workers`
    the threads (or, with `client=`, the cluster's worker threads), `cpu_time` the process
    CPU time while solving (cpu_time / time: cores busy). With `client=`, `errors` lists
    (flat index, message) of elements whose chunk failed (status WORKER_FAILED) and
    `chunks` what each chunk's worker reported (times, compilations, worker address).
    """

    params: dict
    energy: np.ndarray
    energy_parts: dict
    converged: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    grad_norm: np.ndarray
    energy_error_estimate: np.ndarray
    min_eigenvalue: np.ndarray
    constraint_violation: np.ndarray
    h_residual: np.ndarray
    k_residual: np.ndarray
    max_stretch: np.ndarray
    min_stretch: np.ndarray
    fields: dict
    scenes: Scene  # every leaf (n, ...): the element scenes in C order
    time: float
    compile_time: float
    compilations: int
    calls: int
    efficiency: float
    names: tuple = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    shape: tuple = eqx.field(static=True)
    nodes: int = eqx.field(static=True)
    method: str = eqx.field(static=True)
    discretisation: str = eqx.field(static=True)
    chunk_size: int = eqx.field(static=True)
    pass_iterations: int = eqx.field(static=True)
    warm_start: bool = eqx.field(static=True)
    devices: int = eqx.field(static=True)
    workers: int = eqx.field(static=True, default=1)
    cpu_time: float = 0.0  # process CPU time while solving (all threads; the solves engine and the
    # state pool exclude compilation, the refill engine includes it when it compiled): / time = cores busy
    errors: tuple = eqx.field(static=True, default=())  # (flat index, message) of elements not solved
    chunks: tuple = eqx.field(static=True, default=())  # client= sweeps: what each chunk's worker reported
    engine: str = eqx.field(static=True, default="solves")  # "solves" or "batched" (see the module docstring)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))

    @property
    def message(self) -> str:
        return _status.describe(self.status)

    def value(self, name: str) -> np.ndarray:
        """A swept value at every element, shape `shape` (tether: shape + (2,))."""
        if name not in self.params:
            raise ValueError(f"{name!r} was not swept; swept: {list(self.params)}.")
        values = np.asarray(self.params[name])
        if self.mode == "zip" or name not in self.names:
            return values
        axis = self.names.index(name)
        index = np.indices(self.shape)[axis]
        return values[index]

    def scene_at(self, index) -> Scene:
        """The scene of one element (`index` a tuple into `shape`, or a flat integer)."""
        flat = index if np.isscalar(index) else int(np.ravel_multi_index(tuple(index), self.shape))
        return jax.tree_util.tree_map(lambda leaf: jnp.asarray(leaf[flat]), self.scenes)

    def nodes_at(self, index) -> np.ndarray:
        """Solved nodes (N, 3) of one element, u, v, phi: an `init` for `ec.solve`."""
        index = np.unravel_index(index, self.shape) if np.isscalar(index) else tuple(index)
        return np.stack([self.fields[k][index] for k in ("u", "v", "phi")], axis=-1)

    def summary(self) -> str:
        n = self.size
        done = int(np.sum(self.converged))
        finite = self.energy[np.isfinite(self.energy)]
        energy = f"energy in [{finite.min():.3e}, {finite.max():.3e}]" if finite.size else "no finite energy"
        return (f"sweep over {' x '.join(self.names)} ({self.mode}, shape {self.shape}): {done} of {n} "
                f"converged; {energy}\n"
                f"{self.method} on {self.nodes} nodes: {int(np.sum(self.iterations))} iterations, "
                f"{self.time:.2f} s after {self.compile_time:.1f} s compilation "
                f"({self.compilations} compiled), " + (
                    f"{self.calls} solves on {self.workers} threads" if self.engine == "solves" else
                    f"{self.calls} calls of {self.chunk_size} slots, loop efficiency {self.efficiency:.0%}")
                + f"\nstatus: {self.message}")


# --------------------------------------------------------------------------- parameters

def _set(path):
    """Replace one leaf of a batched scene."""
    return lambda scene, values: eqx.tree_at(path, scene, values)


def _set_gamma(scene, values):
    return eqx.tree_at(lambda s: (s.rod.size_h, s.rod.size_w), scene, (values, values))


def _set_tether_component(column):
    def apply(scene, values):
        tether = np.array(scene.tether, copy=True)
        tether[:, column] = values
        return eqx.tree_at(lambda s: s.tether, scene, tether)

    return apply


def _finite(name, x):
    return _checks.as_real_array(name, x)


def _positive(name, x):
    return _checks.positive(name, x)


def _poisson(name, x):
    return _checks.in_range(name, x, -1.0, 0.5, low_open=True, high_open=False)


# name -> (element shape, check of one value, how to set it, what it is)
_SCENE_PARAMETERS = {
    "kappa": ((), _finite, _set(lambda s: s.reference.kappa), "reference curvature kbar"),
    "tau": ((), _finite, _set(lambda s: s.reference.tau), "reference torsion taubar"),
    "length": ((), _positive, _set(lambda s: s.reference.length), "reference length L"),
    "gamma": ((), _positive, _set_gamma, "aspect ratio h/L = W/L"),
    "gamma_h": ((), _positive, _set(lambda s: s.rod.size_h), "aspect ratio h/L"),
    "gamma_w": ((), _positive, _set(lambda s: s.rod.size_w), "aspect ratio W/L"),
    "h": ((), _positive, _set(lambda s: s.rod.size_h), "absolute thickness h"),
    "W": ((), _positive, _set(lambda s: s.rod.size_w), "absolute width W"),
    "nu": ((), _poisson, _set(lambda s: s.rod.nu), "Poisson ratio"),
    "Y": ((), _positive, _set(lambda s: s.rod.youngs_modulus), "Young's modulus"),
    "heading": ((), _finite, _set(lambda s: s.heading), "initial heading"),
    "tether": ((2,), _finite, _set(lambda s: s.tether), "tether (u0, v0)"),
    "u0": ((), _finite, _set_tether_component(0), "tether u0"),
    "v0": ((), _finite, _set_tether_component(1), "tether v0"),
}
_CONFLICTS = (("gamma", "gamma_h"), ("gamma", "gamma_w"), ("tether", "u0"), ("tether", "v0"))


def _surface_parameter(scene, name):
    """The surface-parameter key for a swept name ("radius" or "surface.radius"), or None."""
    key = name[len("surface."):] if name.startswith("surface.") else name
    if key in scene.surface.params and (name.startswith("surface.") or name not in _SCENE_PARAMETERS):
        return key
    return None


def _check_name(scene, name):
    if not isinstance(name, str):
        raise ValueError(f"sweep parameter names must be strings, got {name!r}.")
    if _surface_parameter(scene, name) is not None:
        return
    if name not in _SCENE_PARAMETERS:
        surface_names = [f"{k!r}" for k in scene.surface.params]
        known = ", ".join(f"{k!r} ({entry[3]})" for k, entry in _SCENE_PARAMETERS.items())
        raise ValueError(
            f"unknown sweep parameter {name!r}; scene values are {known}; surface parameters of "
            f"{scene.surface.name!r}: [{', '.join(surface_names)}] (also as 'surface.<name>').")
    rod, reference = scene.rod, scene.reference
    if name == "kappa" and not reference.constant_kappa:
        raise ValueError("cannot sweep 'kappa': the scene's reference curvature is a function of s.")
    if name == "tau" and not reference.constant_tau:
        raise ValueError("cannot sweep 'tau': the scene's reference torsion is a function of s.")
    if name in ("gamma", "gamma_h", "gamma_w") and rod.absolute_sizes:
        raise ValueError(f"cannot sweep {name!r}: the scene's rod has absolute sizes; sweep 'h' and 'W'.")
    if name in ("h", "W") and not rod.absolute_sizes:
        raise ValueError(f"cannot sweep {name!r}: the scene's rod has aspect ratios; sweep 'gamma', "
                         "'gamma_h' or 'gamma_w', or build the rod with Rod(h=..., W=...).")


def _element_shape(scene, name):
    return _SCENE_PARAMETERS[name][0] if name in _SCENE_PARAMETERS else ()


def _validate(scene, name, values, shape=None):
    """Values of one swept parameter as a float array, every element checked; an error
    names the parameter, the element and its value (the scalar checks of _checks say
    what is allowed). `shape` is the sweep's shape for computed values, else None."""
    label = f"sweep parameter {name!r}"
    elem = _element_shape(scene, name)
    try:
        array = np.asarray(values)
    except Exception:  # ragged nesting and the like
        raise ValueError(f"{label} must be an array of real numbers, got {values!r}.") from None
    if array.dtype == object or not (np.issubdtype(array.dtype, np.floating)
                                     or np.issubdtype(array.dtype, np.integer)):
        raise ValueError(f"{label} must hold real numbers, got dtype {array.dtype}.")
    want = shape + elem if shape is not None else None
    if want is not None and array.shape != want:
        raise ValueError(f"{label} must have shape {want}, got {array.shape}.")
    if want is None and (array.ndim != 1 + len(elem) or array.shape[1:] != elem or array.shape[0] == 0):
        spelled = "(m,)" if not elem else f"(m, {', '.join(map(str, elem))})"
        raise ValueError(f"{label} must have shape {spelled} with m >= 1, got {array.shape}.")
    array = np.asarray(array, dtype=np.float64)
    check = _SCENE_PARAMETERS[name][1] if name in _SCENE_PARAMETERS else _finite
    flat = array.reshape((-1,) + elem)
    try:
        check(label, flat)
    except ValueError:
        for i, value in enumerate(flat):
            check(f"{label} (element {i})", value)
        raise
    return array


def _resolve(scene, params, mode):
    """(names, shape, echo, flat): swept names in axis order, the sweep's shape, the values
    to echo, and per-element values (n, ...) in C order for every swept or computed name."""
    if not isinstance(params, dict) or not params:
        raise ValueError(f"params must be a non-empty dict of name -> array, got {params!r}.")
    for name in params:
        _check_name(scene, name)
    for a, b in _CONFLICTS:
        if a in params and b in params:
            raise ValueError(f"sweep {a!r} or {b!r}, not both.")
    keys = [_surface_parameter(scene, n) or n for n in params]
    if len(set(keys)) != len(keys):
        raise ValueError(f"params names one value twice: {list(params)}.")
    computed = {n: v for n, v in params.items() if callable(v)}
    swept = {n: v for n, v in params.items() if not callable(v)}
    if not swept:
        raise ValueError("params must contain at least one array; callables compute values from them.")
    checked = {name: _validate(scene, name, values) for name, values in swept.items()}
    names = tuple(swept)
    if mode == "grid":
        shape = tuple(a.shape[0] for a in checked.values())
        index = np.indices(shape).reshape(len(shape), -1)
        flat = {n: checked[n][index[i]] for i, n in enumerate(names)}
    else:
        lengths = {n: a.shape[0] for n, a in checked.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"zipped sweep parameters must have one length, got {lengths}.")
        shape = (next(iter(lengths.values())),)
        flat = dict(checked)
    n = int(np.prod(shape, dtype=int))
    echo = {name: checked[name].copy() for name in names}
    full = {name: a.reshape(shape + a.shape[1:]) for name, a in flat.items()}
    for name, fn in computed.items():
        elem = _element_shape(scene, name)
        try:
            out = fn({k: v.copy() for k, v in full.items()})
        except Exception as error:
            raise ValueError(f"callable for sweep parameter {name!r} failed: {error}") from error
        try:
            out = np.broadcast_to(out, shape + elem)
        except (TypeError, ValueError):
            raise ValueError(f"callable for sweep parameter {name!r} must return an array of shape "
                             f"{shape + elem}, got {np.shape(out)}.") from None
        array = _validate(scene, name, out, shape)
        echo[name] = array.copy()
        flat[name] = array.reshape((n,) + elem)
    return names, shape, echo, flat


def _batched_scene(scene, flat, n):
    """The template scene with every array leaf repeated n times, swept values set."""
    def repeat(leaf):
        leaf = np.asarray(leaf)
        return np.array(np.broadcast_to(leaf, (n,) + leaf.shape))

    batched = jax.tree_util.tree_map(repeat, scene)
    for name, values in flat.items():
        key = _surface_parameter(scene, name)
        if key is not None:
            batched = eqx.tree_at(lambda s, key=key: s.surface.params[key], batched, values)
        else:
            batched = _SCENE_PARAMETERS[name][2](batched, values)
    return batched


def _check_surfaces_and_tethers(scene, batched, flat):
    """Tether inside the domain and at a regular point, for every element; built-in
    surfaces re-run their constructor's checks on each swept parameter value."""
    surface = scene.surface
    surface_swept = [_surface_parameter(scene, n) for n in flat if _surface_parameter(scene, n)]
    if surface_swept and surface.position_fn.__module__ == builtin_surfaces.__name__:
        constructor = getattr(builtin_surfaces, surface.name, None)
        if callable(constructor):
            combos = np.unique(np.stack([np.asarray(batched.surface.params[k], dtype=float)
                                         for k in surface.params], axis=1), axis=0)
            for combo in combos:
                try:
                    constructor(**{k: float(x) for k, x in zip(surface.params, combo, strict=True)})
                except ValueError as error:
                    raise ValueError(f"sweep over surface parameters {surface_swept}: {error}") from None
    tether_swept = any(n in flat for n in ("tether", "u0", "v0"))
    if not (tether_swept or surface_swept):
        return  # the template scene's constructor checked its tether
    tether = np.asarray(batched.tether)
    (u_lo, u_hi), (v_lo, v_hi) = surface.domain
    inside = (tether[:, 0] > u_lo) & (tether[:, 0] < u_hi) & (tether[:, 1] > v_lo) & (tether[:, 1] < v_hi)
    if not np.all(inside):
        i = int(np.argmin(inside))
        raise ValueError(f"sweep element {i}: tether ({tether[i, 0]}, {tether[i, 1]}) lies outside the "
                         f"domain of surface {surface.name!r}: u in {surface.domain[0]}, "
                         f"v in {surface.domain[1]} (open intervals).")
    geometry = _tether_geometry(batched.surface, jnp.asarray(tether))
    values = [geometry.x_u, geometry.x_v, geometry.second_form, geometry.christoffel]
    finite = np.all(np.stack([np.all(np.isfinite(np.asarray(a)).reshape(len(tether), -1), axis=1)
                              for a in values]), axis=0)
    bad = np.asarray(geometry.degenerate) | ~finite
    if np.any(bad):
        i = int(np.argmax(bad))
        values = {k: float(np.asarray(v)[i]) for k, v in batched.surface.params.items()}
        raise ValueError(f"sweep element {i}: tether ({tether[i, 0]}, {tether[i, 1]}) is a singular point "
                         f"of surface {surface.name!r} (or its derivatives are not finite there) with "
                         f"parameters {values}.")


@jax.jit
def _tether_geometry(surfaces, tether):
    return jax.vmap(lambda surface, t: surface.geometry(t[0], t[1]))(surfaces, tether)


# --------------------------------------------------------------------------- the program

def _solve_chunk(scenes, init, cold, fresh, states, options, steps):
    """One call of the refill engine on B slots. Newton: slots where `fresh` (B,) take a new
    element, started from `init` (B, N, 3) or, where `cold`, from `ec.solve`'s own start
    (`_sweep_pool.sweep_start`); every slot then runs at most `steps` iterations from its
    explicit Newton state (`_sweep_pool.sweep_advance`), and the report is made of every
    slot (`_sweep_pool.sweep_finish`; the driver keeps the finished ones). Returns (report
    dict with a leading axis B, the states, unresolved cold starts). L-BFGS (`states` None)
    runs each element to completion through `solve_raw`."""
    if options.method != "newton":
        disc = disc_mod.get(options.discretisation)

        def one(scene, x0, use_start):
            problem = make_problem(scene, options.nodes, disc, twist_eliminated=options.twist_eliminated)
            start = starting_nodes(scene, problem, options)
            out = solve_raw(scene, jnp.where(use_start, start, x0), options)
            return out, use_start & start_is_unresolved(problem, start, scene.tether)

        raw, unresolved = jax.vmap(one)(scenes, init, cold)
        return raw, None, unresolved
    started, unresolved = _sweep_pool.sweep_start(scenes, init, cold, options)
    states = jax.tree_util.tree_map(
        lambda new, old: jnp.where(fresh.reshape(fresh.shape + (1,) * (new.ndim - 1)), new, old), started, states)
    states, _ = _sweep_pool.sweep_advance(scenes, states, options, steps)
    return _sweep_pool.sweep_finish(scenes, states, options), states, unresolved


_solve_chunk_compiled = jax.jit(_solve_chunk, static_argnames=("options", "steps"))


def _solve_sharded(scenes, init, cold, fresh, states, options, steps, mesh):
    """`_solve_chunk` with the batch split over the devices of `mesh`. Each device runs
    its own vmapped loops on its share: it waits only for its own slowest element and
    needs no collective, where jit's automatic partitioning of the same program keeps one
    loop over all devices (an all-reduce of the stopping test every iteration).
    check_vma is off because the solver linearises with tangents that do not vary over
    devices, which shard_map's type check rejects although all the work is per device.
    On CPU host devices the shards share the machine's cores, so the split saves little
    there (benchmarks/sweep.py); it pays on several accelerators."""
    spec = jax.sharding.PartitionSpec("sweep")
    per_device = jax.shard_map(lambda a, b, c, d, e: _solve_chunk(a, b, c, d, e, options, steps), mesh=mesh,
                               in_specs=spec, out_specs=spec, check_vma=False)
    return per_device(scenes, init, cold, fresh, states)


_solve_sharded_compiled = jax.jit(_solve_sharded, static_argnames=("options", "steps", "mesh"))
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


def _call(mesh, scenes, init, cold, fresh, states, options, steps):
    """One call of the batched program, on one device or split over a mesh."""
    if mesh is None:
        return _solve_chunk_compiled(scenes, init, cold, fresh, states, options=options, steps=steps)
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("sweep"))
    scenes, init, cold, fresh, states = jax.device_put((scenes, init, cold, fresh, states), sharding)
    return _solve_sharded_compiled(scenes, init, cold, fresh, states, options=options, steps=steps, mesh=mesh)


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
            "auto": 4 (1 L-BFGS cycle) in the state pool, 20 in the refill engine (warm
            starts, several devices), where L-BFGS is not capped. None: each chunk runs to
            completion. The solves engine runs every element to its end in one go.
        workers: threads of the solves engine or of the state pool (each with its own
            chunk_size slots): "auto" is one per core; 1 keeps to the calling thread.
        engine: "auto" ("solves" on the default device alone, else "batched"), "solves" (ec.solve's
            programs on worker threads) or "batched" (vmapped explicit solver states;
            see the module docstring).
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
    auto_banded = solver.linear_solver == "auto" and disc.name == "fd2"
    _checks.one_of("mode", mode, MODES)
    fields = _check_fields(fields)
    chunk_size = _checks.node_count("chunk_size", chunk_size, 1)
    if not isinstance(warm_start, bool):
        raise ValueError(f"warm_start must be True or False, got {warm_start!r}.")
    workers = _sweep_pool.default_workers() if isinstance(workers, str) and workers == "auto" else \
        _checks.node_count("workers", workers, 1)
    devices = _devices(devices)
    _checks.one_of("engine", engine, ENGINES)
    # ec.solve's programs run on the default device.
    on_default = devices == [jax.local_devices()[0]]
    if engine == "auto":
        engine = "solves" if on_default else "batched"
    if engine == "solves" and not on_default:
        raise ValueError("engine='solves' runs on the default device; pass devices=jax.devices()[:1] or "
                         "engine='batched'.")
    pooled = engine == "batched" and not warm_start and len(devices) == 1
    if pooled:
        steps = _pool_steps(pass_iterations, method, budget)
    else:
        steps = _pass_cap(pass_iterations, method, budget) if method == "newton" else budget
        # (L-BFGS runs each element of the refill engine to its end, see _solve_chunk)
    # The element's whole budget: the solver states carry it over the calls. Without a
    # scene, the batched engines run the general program, whatever the values (solve,
    # and so the solves engine, specialises kbar = 0 scenes).
    options = make_options(nodes, solver, disc, start=start)
    names, shape, echo, flat = _resolve(scene, params, mode)
    n = int(np.prod(shape, dtype=int))
    batched = _batched_scene(scene, flat, n)
    _check_surfaces_and_tethers(scene, batched, flat)
    starts = _check_init(init, shape, nodes)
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

    if pooled and workers > 1 and options.linear_solver == "dense":
        if auto_banded:
            # Dense triangular solves hang when two threads run vmapped ones at once (XLA
            # CPU runtime, jax 0.10.2, as on several CPU devices); the banded solver agrees
            # with them to rounding.
            options = options.with_solver(linear_solver="banded")
        else:
            workers = 1  # the dense solver, asked for or needed (Chebyshev): one thread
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


def _check_fields(fields):
    if fields == "all":
        return NODE_FIELDS
    if isinstance(fields, str):
        fields = (fields,)
    fields = tuple(fields)
    for name in fields:
        _checks.one_of("fields entry", name, NODE_FIELDS)
    # u, v, phi are always kept: they are the nodes a later solve or sweep can start from.
    return tuple(dict.fromkeys(("u", "v", "phi") + fields))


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
        programs, _, _ = _sweep_pool.compile_programs(batched, options.nodes, options, steps, chunk)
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


def _check_init(init, shape, nodes):
    if init is None:
        return None
    array = _checks.as_real_array("init", init)
    if array.shape == (nodes, 3):
        array = np.broadcast_to(array, shape + (nodes, 3))
    if array.shape != shape + (nodes, 3):
        raise ValueError(f"init must have shape ({nodes}, 3) or {shape + (nodes, 3)}, got {array.shape}.")
    return array.reshape((-1, nodes, 3))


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
                _call(mesh, scenes, x0[source], cold[source], fresh[source], slot_states, options, steps))
            calls += 1
            its = np.asarray(raw["iterations"])
            ran = its - np.where(fresh[source], 0, done_before[source])
            executed += chunk * int(ran.max())
            useful += int(ran[live].sum())
            if out is None:
                out = _allocate(raw, n, fields)
            unresolved[:] = np.where(fresh, np.asarray(new_unresolved), unresolved)
            finished = np.ones(chunk, bool) if states is None else np.asarray(new_states.done)
            if states is not None:
                states = new_states
            # As solve_raw does for its own start: a failure from an unresolved start says so.
            raw["status"] = np.where((raw["status"] != _status.CONVERGED) & unresolved,
                                     _status.UNRESOLVED_START, raw["status"])
            going, done = live[~finished[live]], live[finished[live]]
            fresh[live], done_before[going] = False, its[going]
            _store(out, raw, done, element[done], fields)
            solved = np.stack([raw["u"], raw["v"], raw["phi"]], axis=-1)
            for slot in done:
                last[lane_of_slot[slot]] = (solved[slot], bool(raw["converged"][slot]))
            element[done] = -1
            bar.set_postfix_str(f"{int(np.sum(out['converged']))} converged", refresh=False)
            bar.update(done.size)
    return out, dict(calls=calls, efficiency=useful / executed if executed else 1.0)


def _allocate(raw, n, fields):
    out = {k: np.zeros((n,) + np.shape(raw[k])[1:], np.asarray(raw[k]).dtype)
           for k in SCALAR_FIELDS + fields}
    out["energy_parts"] = {k: np.zeros(n) for k in ENERGY_PARTS}
    out["max_stretch"], out["min_stretch"] = np.zeros(n), np.zeros(n)
    return out


def _store(out, raw, slots, elements, fields):
    for k in SCALAR_FIELDS + fields:
        out[k][elements] = raw[k][slots]
    for k in ENERGY_PARTS:
        out["energy_parts"][k][elements] = raw["energy_parts"][k][slots]
    out["max_stretch"][elements] = np.max(raw["stretch"][slots], axis=-1)
    out["min_stretch"][elements] = np.min(raw["stretch"][slots], axis=-1)
