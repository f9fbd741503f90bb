"""Input checks that run in Python, before anything is traced or compiled.

Every check raises `ValueError` naming the argument, the value it got and what was
expected. Values that are JAX tracers (inside `jit`/`vmap`) cannot be inspected, so the
checks skip them; `ec.sweep` checks its arrays before it batches them.
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True when `x` (an array, a number, or a tuple or other container of them) holds values
    we can look at now: no tracer in it (a tether (u0, 0.4) with u0 traced is not)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def require_x64() -> None:
    """Fail loudly when JAX would silently compute in float32."""
    if not jax.config.jax_enable_x64:
        raise ValueError(
            "elasticurve needs float64, but JAX is running in float32 "
            "(jax_enable_x64 is False). Enable it before creating arrays: "
            "`jax.config.update('jax_enable_x64', True)` or set the environment "
            "variable JAX_ENABLE_X64=1."
        )


def as_real_array(name: str, value, *, shape=None):
    """Return `value` as a float64 array; reject complex, boolean, NaN or infinite values."""
    if not is_concrete(value):
        return value
    array = np.asarray(value)
    if array.dtype == object or not (
        np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
    ):
        raise ValueError(f"{name} must be a real number, got {value!r} of type {array.dtype}.")
    if shape is not None and array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got shape {array.shape}.")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {value!r}.")
    return np.asarray(array, dtype=np.float64)


def positive(name: str, value):
    """A finite, strictly positive real number."""
    array = as_real_array(name, value)
    if is_concrete(array) and not np.all(array > 0):
        raise ValueError(f"{name} must be positive, got {float(np.min(array))!r}.")
    return array


def in_range(name: str, value, low: float, high: float, *, low_open: bool, high_open: bool):
    """A finite real number in an interval; the message spells the interval."""
    array = as_real_array(name, value)
    if not is_concrete(array):
        return array
    ok_low = np.all(array > low) if low_open else np.all(array >= low)
    ok_high = np.all(array < high) if high_open else np.all(array <= high)
    if not (ok_low and ok_high):
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        raise ValueError(f"{name} must lie in {interval}, got {value!r}.")
    return array


def node_count(name: str, value, minimum: int) -> int:
    """A Python integer >= minimum (node counts are static: they fix array shapes)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}.")
    if value < minimum:
        raise ValueError(f"{name} must be at least {minimum} for this discretisation, got {value}.")
    return int(value)


def one_of(name: str, value, allowed) -> str:
    """One of a fixed set of names."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {sorted(allowed)}, got {value!r}.")
    return value


def finite_float(name: str, value) -> float:
    """A finite Python float, for static options such as tolerances."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}.") from None
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}.")
    return number


LINEAR_SOLVERS = ("auto", "banded", "dense")


def positive_float(name: str, value) -> float:
    """A finite, strictly positive Python float (static options such as tolerances)."""
    number = finite_float(name, value)
    if number <= 0:
        raise ValueError(f"{name} must be positive, got {value!r}.")
    return number


def positive_int(name: str, value) -> int:
    """A Python integer >= 1 (iteration budgets, memory sizes)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}.")
    return int(value)


def boolean(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}.")
    return bool(value)


# Peak resident memory of a first solve (tracing, compiling and running), an upper bound
# from benchmarks/results/memory_per_node.md (fd2, Newton, 1024-262144 nodes): the smallest
# row's peak plus the largest marginal cost per node between rows. 10**6 nodes come to
# ~13 GB (the issue-16 report: past 10 GB while compiling). A dense Hessian (Chebyshev,
# linear_solver="dense") adds its (3N)^2 floats, counted DENSE_COPIES times (Hessian,
# factor, shifted factor, products).
MEMORY_BASE_BYTES = 0.80e9
MEMORY_PER_NODE_BYTES = 12.5e3
DENSE_COPIES = 4


def available_memory() -> float | None:
    """Bytes of memory available to a new allocation (Linux MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def memory_estimate(nodes: int, dense: bool = False) -> float:
    """Bytes a first solve of `nodes` nodes is expected to need at its peak."""
    estimate = MEMORY_BASE_BYTES + MEMORY_PER_NODE_BYTES * nodes
    if dense:
        estimate += DENSE_COPIES * 8.0 * (3 * nodes) ** 2
    return estimate


def program_fits(nodes: int, dense: bool = False, available: float | None = None) -> None:
    """Refuse a node count whose solve would not fit in memory, before anything compiles."""
    estimate = memory_estimate(nodes, dense)
    available = available_memory() if available is None else available
    if available is not None and estimate > available:
        raise ValueError(
            f"nodes={nodes}: the solve would need about {estimate / 1e9:.1f} GB of memory "
            f"({MEMORY_BASE_BYTES / 1e9:.2f} GB + {MEMORY_PER_NODE_BYTES / 1e3:.1f} kB per node"
            f"{' + the dense Hessian' if dense else ''}, measured), more than the "
            f"{available / 1e9:.1f} GB available; use fewer nodes"
            f"{' or a banded discretisation' if dense else ''}."
        )
