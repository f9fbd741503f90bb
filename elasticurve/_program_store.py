"""A disk store of exported stage programs, so a later process neither traces nor lowers.

JAX's persistent compilation cache (`enable_cache`) skips XLA compilation in a new process,
but tracing and lowering a stage still cost about a second. `jax.export` serialises a
stage's lowered program; a later process that finds it deserialises it, lowers one call
to it (cheap) and compiles it, which the persistent cache then serves.

A stage is stored only when its key is the same in every process: every static part of
its arguments (surface functions, curvature callables, discretisation, flags) must be
named by elasticurve's own module-level objects, whose code the key covers through a
digest of the package's source. Scenes with user functions (a lambda surface, a custom
kbar(s)) are traced in each process instead: a user's function could change between
processes under the same name. The store lives in `<jax_compilation_cache_dir>/
elasticurve-programs` and is used only while that directory is set.

Shapes: programs take and return the flat leaves of their pytree arguments and results;
the result's tree structure is kept beside each program.
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import pickle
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
    def persistent_id(self, obj):
        return "equinox-missing" if obj is _EQX_MISSING and obj is not None else None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        if pid == "equinox-missing" and _EQX_MISSING is not None:
            return _EQX_MISSING
        raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")


def _dumps(obj) -> bytes:
    buffer = io.BytesIO()
    _Pickler(buffer).dump(obj)
    return buffer.getvalue()


def _loads(data: bytes):
    return _Unpickler(io.BytesIO(data)).load()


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
        module = getattr(obj, "__module__", "") or ""
        if "<" in obj.__qualname__ or not (module == _PACKAGE_NAME or module.startswith(_PACKAGE_NAME + ".")):
            raise _Unstable(obj)
        return f"{module}.{obj.__qualname__}"
    text = repr(obj)
    if " at 0x" in text:
        raise _Unstable(obj)
    return text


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
    key = "|".join([_source_digest(), jax.__version__, str(jax.config.jax_enable_x64), name, description, avals])
    return os.path.join(directory, f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:32]}.jaxexport")


def _call(exported, out_treedef, *args):
    return jax.tree_util.tree_unflatten(out_treedef, exported.call(*jax.tree_util.tree_leaves(args)))


def load(path):
    """A function of the stage's arguments that calls the stored program, or None."""
    if not os.path.exists(path):
        return None
    try:
        with open(path, "rb") as handle:
            serialized, out_treedef = _loads(handle.read())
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
    try:
        data = _dumps((exported.serialize(), out_treedef))
        storable = _loads(data)[1] == out_treedef
    except Exception:  # a result structure that does not survive pickling: keep it in memory
        storable = False
    if storable:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        temporary = f"{path}.{os.getpid()}.tmp"
        with open(temporary, "wb") as handle:
            handle.write(data)
        os.replace(temporary, path)  # atomic: a concurrent reader sees all of it or nothing
    return functools.partial(_call, exported, out_treedef)
