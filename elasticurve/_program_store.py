"""A disk store of exported stage programs, so a later process neither traces nor lowers.

JAX's persistent compilation cache (`enable_cache`) skips XLA compilation in a new process,
but tracing and lowering a stage still cost about a second. `jax.export` serialises a
stage's lowered program; a later process that finds it deserialises it, lowers one call
to it (cheap) and compiles it, which the persistent cache then serves.

A stage is stored only when its key is the same in every process that would trace the
same program: every static part of its arguments (surface functions, curvature
callables, discretisation, flags) must be described by what it computes. elasticurve's
own module-level objects are named, and the key covers their code through a digest of the
package's source. A user's function (a lambda surface, a custom kbar(s)) is described by
its code (bytecode, constants, nested code), its defaults and every value it reads from
its closure and globals, recursively through the functions it calls; numbers, strings,
arrays and tuples of them by value, jax, numpy and math by name and version. A function
that reads anything else (an object, a user module) has no such description: its scenes
are traced in each process. The key covers elasticurve's source as it is on disk, not
values patched into its modules at run time (an experiment that sets a module constant
must use a cache directory of its own). The store lives in `<jax_compilation_cache_dir>/
elasticurve-programs` and is used only while that directory is set.

Beside each exported program the store keeps its compiled executable, for this jaxlib,
backend, compile options, XLA flags and host CPU (`executable_path`). A later process on
the same machine loads that directly: no lowering of the export, no cache key to hash, no
read of JAX's cache. What is left is XLA's deserialisation, which grows with the program
(benchmarks/README.md, compile_time.py --cache-only).

Shapes: programs take and return the flat leaves of their pytree arguments and results;
the result's tree structure is kept beside each program.
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import pickle
import sys
import threading
import warnings

import jax
from jax import export

_PACKAGE = os.path.dirname(os.path.abspath(__file__))
_PACKAGE_NAME = __name__.rsplit(".", 1)[0]


try:  # equinox's placeholder in a Module's tree structure: a singleton, unpickled as itself
    from equinox._module._flatten import MISSING as _EQX_MISSING
except ImportError:  # pragma: no cover - another equinox layout: such structures are not stored
    _EQX_MISSING = None


class _Pickler(pickle.Pickler):
    """Pickles a result's tree structure with the functions it shares with the stage's
    arguments (a user's surface function inside the problem a stage returns) as references
    to them: a later process with arguments of the same key holds the same functions."""

    def __init__(self, buffer, functions):
        super().__init__(buffer)
        self.functions = functions

    def persistent_id(self, obj):
        if obj is _EQX_MISSING and obj is not None:
            return "equinox-missing"
        for index, function in enumerate(self.functions):
            if obj is function:
                return ("argument-function", index)
        return None


class _Unpickler(pickle.Unpickler):
    def __init__(self, buffer, functions):
        super().__init__(buffer)
        self.functions = functions

    def persistent_load(self, pid):
        if pid == "equinox-missing" and _EQX_MISSING is not None:
            return _EQX_MISSING
        if isinstance(pid, tuple) and pid[0] == "argument-function" and pid[1] < len(self.functions):
            return self.functions[pid[1]]
        raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")


def _dumps(obj, functions=()) -> bytes:
    buffer = io.BytesIO()
    _Pickler(buffer, functions).dump(obj)
    return buffer.getvalue()


def _loads(data: bytes, functions=()):
    return _Unpickler(io.BytesIO(data), functions).load()


def _argument_functions(args) -> list:
    """The functions in the static parts of args' tree structure, in a fixed order."""
    found = []

    def collect(obj):
        if isinstance(obj, (tuple, list)):
            for item in obj:
                collect(item)
        elif isinstance(obj, dict):
            for key in sorted(obj):
                collect(obj[key])
        elif callable(obj) and not isinstance(obj, type):
            found.append(obj)

    def walk(treedef):
        data = treedef.node_data()
        if data is not None:
            collect(data[1])
        for child in treedef.children():
            walk(child)

    walk(jax.tree_util.tree_structure(args))
    return found


class _Unstable(Exception):
    """Raised while describing a static part that has no process-independent name."""


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    digest = hashlib.sha256()
    for name in sorted(os.listdir(_PACKAGE)):
        if name.endswith(".py"):
            with open(os.path.join(_PACKAGE, name), "rb") as handle:
                digest.update(handle.read())
    return digest.hexdigest()


def _describe_static(obj) -> str:
    if isinstance(obj, (tuple, list)):
        return "(" + ",".join(_describe_static(item) for item in obj) + ")"
    if isinstance(obj, dict):
        return "{" + ",".join(f"{k!r}:{_describe_static(v)}" for k, v in sorted(obj.items())) + "}"
    if callable(obj) and hasattr(obj, "__qualname__") and not isinstance(obj, type):
        return _describe_callable(obj, set())
    text = repr(obj)
    if " at 0x" in text:
        raise _Unstable(obj)
    return text


def _describe_callable(obj, seen) -> str:
    module = getattr(obj, "__module__", "") or ""
    named = "<" not in getattr(obj, "__qualname__", "<")
    if named and (module == _PACKAGE_NAME or module.startswith(_PACKAGE_NAME + ".")):
        return f"{module}.{obj.__qualname__}"
    top = module.split(".")[0]
    if named and top in _NAMED_MODULES:  # jnp.sin, np.hypot, math.cos: fixed by the version
        return f"{module}.{obj.__qualname__}@{_module_version(top)}"
    return _describe_function(obj, seen)


# Modules a user's function may read by name: their code is fixed by their version (and
# elasticurve's by the source digest in the key).
_NAMED_MODULES = ("jax", "jaxlib", "numpy", "math", "cmath", _PACKAGE_NAME)


def _module_version(name: str) -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "builtin"


def _describe_function(fn, seen) -> str:
    """What a user's function computes, for the key: its code, defaults and the values it
    reads (`_describe_value`); raises _Unstable for anything else."""
    if isinstance(fn, functools.partial):
        return (f"partial({_describe_value(fn.func, seen)},{_describe_value(fn.args, seen)},"
                f"{_describe_value(fn.keywords, seen)})")
    code = getattr(fn, "__code__", None)
    if code is None:  # a builtin, a ufunc or a callable object
        module = getattr(fn, "__module__", None) or ""
        if module.split(".")[0] in _NAMED_MODULES + ("builtins",) and hasattr(fn, "__qualname__"):
            return f"{module}.{fn.__qualname__}"
        raise _Unstable(fn)
    if id(fn) in seen:  # a function that calls itself
        return "recursion"
    seen = seen | {id(fn)}
    parts = [_describe_code(code), _describe_value(fn.__defaults__, seen), _describe_value(fn.__kwdefaults__, seen)]
    for name, cell in zip(code.co_freevars, fn.__closure__ or (), strict=True):
        parts.append(f"{name}={_describe_value(cell.cell_contents, seen)}")
    namespace = getattr(fn, "__globals__", {})
    for name in sorted(_global_names(code)):
        if name in namespace:  # else a builtin or an attribute name, both in the code already
            parts.append(f"{name}={_describe_value(namespace[name], seen)}")
    return "function(" + ";".join(parts) + ")"


def _describe_code(code) -> str:
    consts = ",".join(_describe_code(c) if hasattr(c, "co_code") else repr(c) for c in code.co_consts)
    return f"code({hashlib.sha256(code.co_code).hexdigest()},{consts},{code.co_names},{code.co_varnames})"


def _global_names(code) -> set:
    names = set(code.co_names)
    for const in code.co_consts:
        if hasattr(const, "co_code"):  # a nested function or comprehension
            names |= _global_names(const)
    return names


def _describe_value(value, seen) -> str:
    import numpy as np

    if value is None or isinstance(value, (bool, int, float, complex, str, bytes)):
        return repr(value)
    if isinstance(value, (tuple, list)):
        return type(value).__name__ + "(" + ",".join(_describe_value(v, seen) for v in value) + ")"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k!r}:{_describe_value(v, seen)}" for k, v in sorted(value.items())) + "}"
    if isinstance(value, (np.ndarray, np.generic, jax.Array)):
        try:
            array = np.asarray(value)
        except Exception as error:  # a tracer: a value known only inside a trace
            raise _Unstable(value) from error
        return f"array({array.dtype},{array.shape},{hashlib.sha256(array.tobytes()).hexdigest()})"
    if type(value).__name__ == "module":
        top = value.__name__.split(".")[0]
        if top in _NAMED_MODULES:
            return f"module({value.__name__},{_module_version(top)})"
        raise _Unstable(value)
    if callable(value) and not isinstance(value, type):
        return _describe_callable(value, seen)
    raise _Unstable(value)


def _describe(treedef) -> str:
    data = treedef.node_data()
    if data is None:
        return "*"
    kind, aux = data
    children = ";".join(_describe(child) for child in treedef.children())
    return f"{kind.__module__}.{kind.__qualname__}{_describe_static(aux)}[{children}]"


def _directory():
    cache = jax.config.jax_compilation_cache_dir
    return None if not cache else os.path.join(cache, "elasticurve-programs")


def path_for(name, static, args, function=None):
    """The file of `function`'s program for `args`, or None when it cannot be stored."""
    directory = _directory()
    if directory is None:
        return None
    leaves, treedef = jax.tree_util.tree_flatten(args)
    try:
        description = (_describe(treedef) + _describe_static(sorted(static.items()))
                       + ("" if function is None else _describe_static(function)))
    except _Unstable:
        return None
    avals = ",".join(f"{leaf.dtype}{tuple(leaf.shape)}{bool(getattr(leaf, 'weak_type', False))}"
                     for leaf in leaves)
    key = "|".join([_source_digest(), jax.__version__, sys.version, str(jax.config.jax_enable_x64), name,
                    description, avals])
    return os.path.join(directory, f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:32]}.jaxexport")


def executable_path(path: str) -> str:
    """The file of the compiled executable of the program stored at `path` (`path_for`),
    for this process's backend and compile settings."""
    return f"{path[:-len('.jaxexport')]}-{_backend_digest()}.xlaexec"


@functools.lru_cache(maxsize=1)
def _backend_digest() -> str:
    """What an executable depends on beyond its program: jaxlib (XLA), the backend and its
    devices, the library's compile options, XLA's flags and the host CPU (XLA compiles for
    its instruction set), so an executable is only ever loaded where it was compiled."""
    import jaxlib
    from jax.extend.backend import get_backend

    from . import _compilation

    backend = get_backend()
    devices = backend.devices()
    parts = [jaxlib.__version__, backend.platform, backend.platform_version, devices[0].device_kind,
             str(len(devices)), os.environ.get("XLA_FLAGS", ""), repr(sorted(_compilation.COMPILER_OPTIONS.items())),
             _host_cpu()]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


def _host_cpu() -> str:
    """The CPU's model and feature flags (Linux), else what `platform` knows of it."""
    import platform

    try:
        with open("/proc/cpuinfo") as handle:
            lines = [line for line in handle if line.startswith(("model name", "flags", "Features"))]
        return "".join(sorted(set(lines)))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def load_executable(path, args):
    """The compiled program whose executable is stored for the export at `path`, called
    with the stage's structured args as a compiled stage is, or None."""
    from . import _compilation

    file = executable_path(path)
    if not os.path.exists(file):
        return None
    try:
        from jax.experimental import serialize_executable  # experimental: any failure compiles instead

        with open(file, "rb") as handle:
            payload, in_tree, out_tree = _loads(handle.read(), _argument_functions(args))
        # jaxlib reads its LAPACK kernels' addresses while it lowers a linear-algebra call;
        # nothing is lowered here, and a program run without them crashes the process.
        _compilation.initialize_lapack()
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception as error:  # a stale or foreign file: compile instead, and store anew
        warnings.warn(f"ignoring unreadable stored executable {file}: {error}", RuntimeWarning, stacklevel=3)
        return None


def store_executable(path, compiled, args) -> None:
    """Write `compiled` (the program of the export at `path`) for a later process. A program
    JAX cannot serialise, or whose tree structures do not survive pickling, is not stored."""
    functions = _argument_functions(args)
    try:
        from jax.experimental import serialize_executable

        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        data = _dumps((payload, in_tree, out_tree), functions)
        _, in_back, out_back = _loads(data, functions)
        if in_back != in_tree or out_back != out_tree:
            return
    except Exception:
        return
    _write(executable_path(path), data)


def _write(path, data: bytes) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    # One name per thread: two threads of one process may store the same program at once
    # (the solves engine's workers meeting a stage neither has compiled).
    temporary = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
    with open(temporary, "wb") as handle:
        handle.write(data)
    os.replace(temporary, path)  # atomic: a concurrent reader sees all of it or nothing


def _call(exported, out_treedef, *args):
    return jax.tree_util.tree_unflatten(out_treedef, exported.call(*jax.tree_util.tree_leaves(args)))


def load(path, args):
    """A function of the stage's arguments that calls the stored program, or None."""
    if not os.path.exists(path):
        return None
    try:
        with open(path, "rb") as handle:
            serialized, out_treedef = _loads(handle.read(), _argument_functions(args))
        exported = export.deserialize(bytearray(serialized))
    except Exception as error:  # a stale or foreign file: rebuild it
        warnings.warn(f"ignoring unreadable stored program {path}: {error}", RuntimeWarning, stacklevel=3)
        return None
    return functools.partial(_call, exported, out_treedef)


def store(path, function, args):
    """Export `function(*args)` to `path`; returns the function that calls the export."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    out_structure = []

    def flat(*flat_leaves):
        out = function(*jax.tree_util.tree_unflatten(treedef, flat_leaves))
        out_leaves, out_treedef = jax.tree_util.tree_flatten(out)
        out_structure.append(out_treedef)
        return out_leaves

    shapes = [jax.ShapeDtypeStruct(leaf.shape, leaf.dtype) for leaf in leaves]
    exported = export.export(jax.jit(flat))(*shapes)
    out_treedef = out_structure[-1]
    functions = _argument_functions(args)
    try:
        data = _dumps((exported.serialize(), out_treedef), functions)
        storable = _loads(data, functions)[1] == out_treedef
    except Exception:  # a result structure that does not survive pickling: keep it in memory
        storable = False
    if storable:
        _write(path, data)
    return functools.partial(_call, exported, out_treedef)
