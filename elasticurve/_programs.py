"""Compiled programs behind the entry points, kept per scene structure and shared.

A solve runs in three compiled stages (`_solve`): the start, the minimisation and the
report. Each stage is compiled once per *structure* of its arguments (the pytree layout,
including static parts such as the surface function, and the shapes and dtypes of the
leaves) and per the options it depends on, then reused by every entry point that needs
it: `solve` with or without `init=`, `equilibrium_energy`, its gradient. New values of the
same structure run the compiled programs without tracing.

The stages of one call are traced one after another (tracing holds the Python lock) and
then compiled by XLA on parallel threads, one per core, which is where most of a first
call's time goes. With the persistent compilation cache enabled (`enable_cache`), later
processes load the compiled programs, and for scenes whose parts the store can describe
(`_program_store`) their executables directly, so they neither trace nor compile.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import jax

from . import _compilation, _program_store

_COMPILED = {}  # key -> jax.stages.Compiled
_OUTPUTS = {}  # key -> the program's output shapes (placeholders for the next stage)
_LOCK = threading.Lock()


def _aval(leaf):
    return (leaf.shape, leaf.dtype, getattr(leaf, "weak_type", False))


def _structure(args):
    leaves, treedef = jax.tree_util.tree_flatten(args)
    return treedef, tuple(_aval(leaf) for leaf in leaves)


_POOL = None  # compile threads, made on first use
# Whether the compile on this thread was served by JAX's persistent cache (`_note_cache_hit`).
_SERVED_BY_CACHE = threading.local()


def _note_cache_hit(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _SERVED_BY_CACHE.hit = True


def _compile(lowered, path, args):
    """Compile a lowered stage; one compiled here (not read from JAX's persistent cache)
    is written to the store when it has a `path`. jaxlib serialises a program it
    deserialised without all its kernels ("Function iota.17_kernel not found" when a later
    process runs it), so only freshly compiled executables are stored. Runs on the
    compile threads (`_pool`), which listen for JAX's cache hits."""
    _SERVED_BY_CACHE.hit = False
    program = lowered.compile()
    if path is not None and not _SERVED_BY_CACHE.hit:
        # Before anything runs it (serialising while it runs is not known to be safe).
        _program_store.store_executable(path, program, args)
    return program


def _pool():
    """One compile thread per core, or $ELASTICURVE_COMPILE_THREADS (the tests set 1: their
    two worker processes already keep both cores busy). Made with it: the listener for
    JAX's cache hits that `_compile` reads."""
    global _POOL
    if _POOL is None:
        with _LOCK:
            if _POOL is None:
                jax.monitoring.register_event_listener(_note_cache_hit)
                threads = int(os.environ.get("ELASTICURVE_COMPILE_THREADS", 0)) or max(1, os.cpu_count() or 1)
                _POOL = ThreadPoolExecutor(threads, thread_name_prefix="elasticurve-compile")
    return _POOL


def compile_chain(stages):
    """Compiled programs for a chain of stages, from the store where they were compiled
    before; returns (programs, seconds until the last stage was traced and lowered or
    loaded, seconds more until every program was compiled).

    `stages` is a list of (name, function, static keywords, make_args): make_args receives
    the output shapes of the stages before it (placeholders from their lowering), so a
    chain is lowered without running any of it; its new programs then compile on parallel
    threads (XLA releases the Python lock while it compiles)."""
    programs, outputs, pending, futures = [], [], {}, {}
    loaded = False  # an executable read from the store (its time counts as compiling)
    start = time.perf_counter()
    # Tracing, for the store's export as for the lowering, with the collector paused.
    with _compilation.gc_paused():
        for index, (name, function, static, make_args) in enumerate(stages):
            args = make_args(*outputs)
            # The function is part of the key: two stages of one name never share a program.
            key = (name, function, tuple(sorted(static.items())), _structure(args))
            program = _COMPILED.get(key)
            if program is not None:
                programs.append(program)
                outputs.append(_OUTPUTS[key])  # kept: Compiled.out_info rebuilds it per access
                continue
            call = functools.partial(function, **static)
            path = _program_store.path_for(name, static, args, function)
            stored = None
            if path is not None:  # a program a later process can load instead of tracing it
                program = _program_store.load_executable(path, args)
                if program is not None:  # compiled here before: nothing to lower or compile
                    out_info = program.out_info
                    with _LOCK:
                        _COMPILED[key], _OUTPUTS[key] = program, out_info
                    programs.append(program)
                    outputs.append(out_info)
                    loaded = True
                    continue
                stored = _program_store.load(path, args)
                call = stored or _program_store.store(path, call, args)
            lowered = _compilation.jit(call).lower(*args)
            pending[index] = (key, lowered, path, args)
            if stored is not None:
                # Nothing to trace: the compilation (a load from JAX's cache, where most of a
                # stored stage's time goes) starts now, beside the lowering of the next stages.
                futures[index] = _pool().submit(_compile, lowered, path, args)
            outputs.append(lowered.out_info)
            programs.append(None)
    if not pending:  # nothing traced or compiled: in memory, or the store had every stage
        return programs, (time.perf_counter() - start if loaded else 0.0), 0.0
    traced = time.perf_counter()
    # Compile only once everything is traced: a compilation running beside tracing slows
    # both, as they contend for the interpreter lock (benchmarks/README.md, design choices).
    futures.update({index: _pool().submit(_compile, lowered, path, args)
                    for index, (_, lowered, path, args) in pending.items() if index not in futures})
    for index, (key, lowered, _, _) in pending.items():
        programs[index] = futures[index].result()
        with _LOCK:
            _COMPILED[key] = programs[index]
            _OUTPUTS[key] = lowered.out_info
    return programs, traced - start, time.perf_counter() - traced


def compiled_count() -> int:
    """How many stage programs this process holds (for tests of recompilation)."""
    return len(_COMPILED)


def compiled_names() -> list:
    """The stage name of every program this process holds, in the order compiled."""
    return [key[0] for key in _COMPILED]
