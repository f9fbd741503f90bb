"""A disk cache of exported (serialised) solve programs, for the command line.

JAX's persistent compilation cache skips XLA compilation in a new process, but tracing and
lowering the solve still take about a second. `jax.export` serialises the lowered program;
reloading it skips tracing too, and its compilation then hits the persistent cache. Only
scenes whose static parts are module-level functions (the built-in surfaces, constant
curvatures) have a key that is stable across processes; others are solved normally.
"""

from __future__ import annotations

import hashlib
import os
import time
import warnings

import jax

from ._solve import Solution, _solve_compiled, check_solve_arguments, make_options, solve_raw

_PACKAGE = os.path.dirname(os.path.abspath(__file__))
_LOADED = {}  # path -> Exported, so repeated calls in one process reuse its compilation


def _name(fn):
    if fn is None:
        return "none"
    qualname = getattr(fn, "__qualname__", None)
    module = getattr(fn, "__module__", None)
    if qualname is None or module is None or "<" in qualname:
        return None  # a lambda or a local function: no identity across processes
    return f"{module}.{qualname}"


def scene_signature(scene):
    """A process-independent description of the scene's static structure, or None."""
    surface, reference, rod = scene.surface, scene.reference, scene.rod
    names = [_name(surface.position_fn), _name(surface.closed_form), _name(reference.kappa_fn),
             _name(reference.tau_fn)]
    if any(n is None for n in names):
        return None
    parts = names + [surface.name, repr(surface.domain), repr(surface.period), repr(surface.umbilic),
                     repr(sorted(surface.params)), repr(rod.extensible), repr(rod.absolute_sizes)]
    return "|".join(parts)


def _source_digest():
    digest = hashlib.sha256()
    for name in sorted(os.listdir(_PACKAGE)):
        if name.endswith(".py"):
            with open(os.path.join(_PACKAGE, name), "rb") as handle:
                digest.update(handle.read())
    return digest.hexdigest()


def solve_cached(scene, nodes=64, method="newton", cache_dir=None, **options):
    """Like `ec.solve`, through an exported program kept in `cache_dir` when possible."""
    check_solve_arguments(scene, nodes, method, options.get("discretisation", "fd2"), "auto")
    opts = make_options(nodes, method, options.pop("discretisation", "fd2"), scene=scene, **options)
    signature = scene_signature(scene)
    start = time.perf_counter()
    leaves, treedef = jax.tree_util.tree_flatten(scene)
    if cache_dir is None or signature is None:
        raw = _solve_compiled(scene, None, opts)
    else:
        from jax import export

        key = hashlib.sha256("|".join([_source_digest(), jax.__version__, repr(opts), signature]).encode())
        path = os.path.join(cache_dir, f"solve-{key.hexdigest()[:32]}.jaxexport")
        exported = _LOADED.get(path)
        if exported is None and os.path.exists(path):
            try:
                with open(path, "rb") as handle:
                    exported = export.deserialize(bytearray(handle.read()))
            except Exception as error:  # a stale or foreign file: rebuild it
                warnings.warn(f"ignoring unreadable export cache {path}: {error}", RuntimeWarning, stacklevel=2)
        if exported is None:
            exported = export.export(jax.jit(
                lambda *lv: solve_raw(jax.tree_util.tree_unflatten(treedef, lv), None, opts)))(*leaves)
            os.makedirs(cache_dir, exist_ok=True)
            with open(path, "wb") as handle:
                handle.write(exported.serialize())
        _LOADED[path] = exported
        raw = exported.call(*leaves)
    raw = jax.block_until_ready(raw)
    return Solution(**raw, time=time.perf_counter() - start, compile_time=0.0, method=method,
                    discretisation=opts.discretisation)
