"""Compiler settings that shorten JAX's compile times on CPU.

XLA's CPU backend spends most of its compile time in its fusion emitters; turning them
off shortens first solves with unchanged results and run times (benchmarks/README.md,
design choices; compile_time.py). Of XLA's HLO passes, loop-invariant code motion is the
dearest for the library's nested loops (Newton, line search, factorisation, inverse
iteration): XLA reruns it to a fixed point, 0.6 of the 1.2 serial seconds of HLO passes
in the default scene's minimisation stage, to hoist invariants that are few and cheap
there; it is skipped (`SKIPPED_PASSES`). Every program the library compiles asks for both
through its own compile options (`jit`, `COMPILER_OPTIONS`): JAX's global configuration
and the user's own programs are left as they are. `use_fast_compilation` extends the
fusion emitters' setting to the whole process through XLA_FLAGS (for a user's own jitted
code); XLA reads its flags when the backend starts, so that must run before the first JAX
computation of the process, and the library never does it on import.
"""

from __future__ import annotations

import contextlib
import gc
import importlib.metadata
import os
import threading

FLAG = "--xla_cpu_use_fusion_emitters=false"
# jaxlib releases whose XLA is known to accept the flag (an unknown flag aborts XLA).
_TESTED = ("0.8.", "0.9.", "0.10.")


def _jaxlib_tested() -> bool:
    try:
        return importlib.metadata.version("jaxlib").startswith(_TESTED)
    except importlib.metadata.PackageNotFoundError:
        return False


# $ELASTICURVE_XLA_OPT_LEVEL, when set, is XLA's backend (LLVM) optimisation level for the
# library's programs. The test suite sets 0: its programs compile with about 35 % less CPU
# and run about twice as slowly, a good trade for a suite that is compile-bound; users keep
# XLA's default (benchmarks/README.md, compile_time.py).
OPT_LEVEL_VARIABLE = "ELASTICURVE_XLA_OPT_LEVEL"


def _opt_level():
    text = os.environ.get(OPT_LEVEL_VARIABLE, "")
    if text == "":
        return None
    if text not in ("0", "1", "2", "3"):
        raise ValueError(f"${OPT_LEVEL_VARIABLE} must be 0, 1, 2 or 3 (or unset), got {text!r}.")
    return int(text)


# HLO passes the library's programs skip (see the module's notes; benchmarks/xla_passes.py).
SKIPPED_PASSES = "while-loop-invariant-code-motion"


def _compiler_options() -> dict:
    """Options of every program the library compiles (an unknown option is refused by XLA,
    so only for jaxlib releases known to have it). They name CPU settings; no other backend
    reads them."""
    if not _jaxlib_tested():
        return {}
    options = {"xla_cpu_use_fusion_emitters": False, "xla_disable_hlo_passes": SKIPPED_PASSES}
    level = _opt_level()
    if level is not None:
        options["xla_backend_optimization_level"] = level
    return options


COMPILER_OPTIONS = _compiler_options()


_LAPACK_MODULES = ("scipy.linalg.cython_blas", "scipy.linalg.cython_lapack")
_lapack_loaded = False
_lapack_lock = threading.Lock()  # sweep threads may make their first calls at once


def load_lapack_kernels() -> None:
    """Hand jaxlib its LAPACK kernels without importing the whole of `scipy.linalg`.

    jaxlib takes its LAPACK kernels from SciPy's `cython_blas` and `cython_lapack` modules,
    once per process, when the first program with a linear-algebra call is loaded or run.
    Importing those by name runs `scipy.linalg`'s package initialiser, which imports all of
    scipy.linalg: 0.4-0.7 s of a first solve here, against 0.05 s for the two extension
    modules alone. So they are loaded alone, jaxlib initialises from them, and they are
    taken out of `sys.modules` again, so a later `import scipy.linalg` is an ordinary one.
    On a jaxlib release not known to work this way, or on any surprise, jaxlib is left to
    import them itself."""
    global _lapack_loaded
    if _lapack_loaded:
        return
    with _lapack_lock:  # a second thread waits until the first has handed jaxlib the kernels
        if not _lapack_loaded:
            try:
                _load_lapack_modules()
            finally:
                _lapack_loaded = True


def _load_lapack_modules() -> None:
    import sys

    if not _jaxlib_tested() or any(name in sys.modules for name in ("scipy.linalg", *_LAPACK_MODULES)):
        return
    import importlib.machinery
    import importlib.util

    loaded = []
    try:
        import scipy
        from jaxlib import lapack

        directory = os.path.join(os.path.dirname(scipy.__file__), "linalg")
        for full in _LAPACK_MODULES:
            stem = os.path.join(directory, full.rsplit(".", 1)[1])
            path = next(stem + suffix for suffix in importlib.machinery.EXTENSION_SUFFIXES
                        if os.path.exists(stem + suffix))
            spec = importlib.util.spec_from_file_location(full, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[full] = module
            loaded.append(full)
            spec.loader.exec_module(module)
        lapack._lapack.initialize()  # reads the kernels' addresses; the libraries stay loaded
    except Exception:  # noqa: BLE001 - only a shortcut: jaxlib's own import still works
        pass
    finally:
        for full in loaded:
            sys.modules.pop(full, None)


def initialize_lapack() -> None:
    """Have jaxlib read its LAPACK kernels' addresses, as it does when it lowers a
    linear-algebra call: a program loaded without lowering (`_program_store`) needs them
    before it runs."""
    load_lapack_kernels()
    from jaxlib import lapack

    lapack._lapack.initialize()  # idempotent: jaxlib calls it at every such lowering


@contextlib.contextmanager
def gc_paused():
    """Python's cyclic garbage collector off for the block, as it was after it.

    Tracing a stage allocates hundreds of thousands of small objects, so the collector
    runs dozens of times, each pass scanning every object the process holds (JAX's own
    modules are most of them): a third to half of a stage's tracing time (the default
    scene's minimisation stage, 0.69-0.95 s traced with it, 0.44-0.46 s without;
    benchmarks/README.md). Reference counting still frees nearly everything at once; the
    few cycles wait for the next collection after the block. The collector is global, so a
    block in one thread pauses it for all: each block restores the state it found, and a
    thread that found it paused leaves it to the thread that paused it."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def jit(fun, **jit_keywords):
    """`jax.jit` with the library's compile options. JAX takes compile options only for a
    program of its own, so a call from inside a caller's trace (a user's jit, vmap or grad)
    becomes part of the caller's program, which the caller compiles as it chooses. Calls
    (whose first traces) and lowerings run with the garbage collector paused (`gc_paused`)."""
    import functools

    import jax

    own = jax.jit(fun, compiler_options=dict(COMPILER_OPTIONS) or None, **jit_keywords)
    nested = jax.jit(fun, **jit_keywords)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves((args, kwargs)))
        if not traced:
            load_lapack_kernels()
        with gc_paused():
            return (nested if traced else own)(*args, **kwargs)

    def lower(*args, **kwargs):
        load_lapack_kernels()
        with gc_paused():
            return own.lower(*args, **kwargs)

    call.lower = lower
    return call


def run_now(program, *args, static_argnums=()):
    """`program` (a `jit` of this module) on concrete `args`, run at once as a compiled
    program of its own, also inside a caller's trace (a Scene built inside `jax.jit` or
    `make_jaxpr`, a constant made while a stage is traced): a plain call there would be
    staged into the caller's program, whose values the library cannot read. JAX keeps the
    lowering and the executable in memory, so each shape compiles once. (Under
    `jax.ensure_compile_time_eval`, which also reads the values, every constant of the
    program's trace ran as an operation of its own: 16 small programs, 0.5-0.7 s, for the
    sphere's tether check.)"""
    dynamic = [a for i, a in enumerate(args) if i not in static_argnums]
    return program.lower(*args).compile()(*dynamic)


def use_fast_compilation() -> bool:
    """Add FLAG to XLA_FLAGS if it is safe and still in time; True when it is in effect."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return True
    if not _jaxlib_tested() or _backend_started():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True


def _backend_started() -> bool:
    """Has this process created a JAX backend (after which XLA has read its flags)? Every
    computation and device query reaches the backend through `get_backend`, a cached
    function: its cache is empty until then (public API only; JAX has no public flag)."""
    import sys

    if "jax" not in sys.modules:
        return False
    from jax.extend.backend import get_backend

    return get_backend.cache_info().currsize > 0


def default_cache_dir() -> str:
    """Where `enable_cache` keeps compiled programs by default: $XDG_CACHE_HOME/elasticurve/jax
    (~/.cache/elasticurve/jax), or $ELASTICURVE_CACHE_DIR when set."""
    explicit = os.environ.get("ELASTICURVE_CACHE_DIR")
    if explicit:
        return explicit
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "elasticurve", "jax")


def enable_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache in `path` (default `default_cache_dir()`)
    and return the directory. A later process then loads each compiled program instead of
    compiling it. Every program is kept, however quick to compile (JAX's defaults skip
    those under a second, which are most of ours). This changes JAX's configuration for
    the process; the library never calls it by itself."""
    import jax

    path = default_cache_dir() if path is None else os.fspath(path)
    if not isinstance(path, str) or not path:
        raise ValueError(f"path must be a non-empty directory name or None, got {path!r}.")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
