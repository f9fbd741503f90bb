"""The result of a sweep: every element's scalars and per-node fields, shaped like the sweep."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _status
from ._energy import ENERGY_PARTS
from ._scene import Scene

# Per-node outputs of solve_raw; everything else it returns is one number per element.
NODE_FIELDS = ("u", "v", "phi", "s", "xyz", "stretch", "k_g", "k_n", "k_n2", "tau_g", "H", "K",
               "kappa_bar", "tau_bar", "axial_stress", "multipliers")
SCALAR_FIELDS = ("energy", "converged", "status", "iterations", "grad_norm", "energy_error_estimate",
                 "min_eigenvalue", "constraint_violation", "h_residual", "k_residual")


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


def allocate(n, raw, fields):
    """Result arrays for n elements (the scalars, `fields`, energy parts and stretch
    range), shaped like the first finished batch `raw` (NumPy arrays with a leading axis)."""
    out = {k: np.zeros((n,) + np.shape(raw[k])[1:], np.asarray(raw[k]).dtype) for k in SCALAR_FIELDS + tuple(fields)}
    out["energy_parts"] = {k: np.zeros(n) for k in ENERGY_PARTS}
    out["max_stretch"], out["min_stretch"] = np.zeros(n), np.zeros(n)
    return out


def store(out, raw, elements, fields, slots=slice(None)):
    """Rows `slots` of a batch `raw` into the result arrays at `elements`."""
    for k in SCALAR_FIELDS + tuple(fields):
        out[k][elements] = raw[k][slots]
    for k in ENERGY_PARTS:
        out["energy_parts"][k][elements] = raw["energy_parts"][k][slots]
    out["max_stretch"][elements] = np.max(raw["stretch"][slots], axis=-1)
    out["min_stretch"][elements] = np.min(raw["stretch"][slots], axis=-1)
