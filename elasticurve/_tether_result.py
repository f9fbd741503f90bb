"""Results of the tether loop: `TetherResult` and `TetherPath`, built from the loop's final
states, and the count of distinct minima of a multi-start.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _status as inner_status
from ._solve import Solution
from ._tether_loop import CONVERGED, MINIMA, START_FAILED, VALLEY

# Two starts of a multi-start found the same minimum when their tethers lie within
# MINIMA_DISTANCE rod lengths of each other on the surface (3D distance) and their energies
# agree to MINIMA_RTOL relative (plus the inner accuracy); two valley minima when their
# energies agree to valley_rtol (a valley is located along itself only to that level).
MINIMA_DISTANCE = 1e-3
MINIMA_RTOL = 1e-6



class TetherPath(eqx.Module):
    """Every inner solve of the outer loop, in order: trial tether (steps, 2), its energy
    (steps,), and whether the trust region accepted it. Accepted rows are the path of the
    tether; batched results are padded with NaN past each start's own count."""

    tether: jax.Array
    energy: jax.Array
    accepted: jax.Array


class TetherResult(eqx.Module):
    """The optimised tether and the equilibrium there.

    energy: E*/Sigma at `tether`; tether: (u0, v0); solution: the inner `ec.Solution`
    there; path: `TetherPath`; inner_solves: inner solves spent (over all starts for a
    multi-start); gradient: dE*/d(u0, v0) at the end; hessian: d2E*/d(u0, v0)^2;
    on_boundary: (2,) the coordinates held on a box face; valley_direction: (2,) for a
    minimum in a valley (status 5), the direction in (u, v) of the curve of tethers along
    which E* is minimal, of unit length in the surface metric (zero otherwise); status /
    message: outcome (`_status.OUTER` codes). For a multi-start, `starts` holds the K
    results batched and `headings` their headings; the top-level fields are the
    lowest-energy start; `n_distinct_minima` counts the distinct minima among the starts
    that converged (status 0 or 5): two are the same when their E* agree to 1e-6 relative
    and their tethers lie within MINIMA_DISTANCE = 1e-3 rod lengths on the surface, or
    when both are in valleys, their E* agree to valley_rtol and the second tether lies
    within 1e-3 rod lengths of the line through the first along its valley direction
    (a symmetry orbit that is a coordinate line, e.g. the helicoid's v); `minimum_index`
    (K,) labels each start's minimum (-1 for a start that did not converge). A single
    start has n_distinct_minima 1 if it converged, else 0.
    """

    energy: jax.Array
    tether: jax.Array
    solution: Solution
    path: TetherPath
    inner_solves: int
    status: jax.Array
    gradient: jax.Array
    hessian: jax.Array
    decrement: jax.Array
    on_boundary: jax.Array
    valley_direction: jax.Array
    box: tuple = eqx.field(static=True)
    time: float
    n_distinct_minima: int = 0
    minimum_index: np.ndarray | None = None
    headings: jax.Array | None = None
    starts: "TetherResult | None" = None

    @property
    def converged(self):
        """True for an interior minimum of E*, at a point (status 0) or in a valley (5)."""
        return (self.status == CONVERGED) | (self.status == VALLEY)

    @property
    def message(self) -> str:
        return inner_status.describe(self.status, inner_status.OUTER)

    def summary(self) -> str:
        lines = [f"E*/Sigma = {float(self.energy):.12e} at tether (u0, v0) = "
                 f"({float(self.tether[0]):.9f}, {float(self.tether[1]):.9f})",
                 f"dE*/d(u0, v0) = ({float(self.gradient[0]):.2e}, {float(self.gradient[1]):.2e}), "
                 f"{self.inner_solves} inner solves, {self.time:.2f} s",
                 f"status: {self.message}"]
        if int(np.asarray(self.status).reshape(-1)[0]) == VALLEY:
            lines.append(f"valley direction (du, dv) = ({float(self.valley_direction[0]):.6f}, "
                         f"{float(self.valley_direction[1]):.6f})")
        if self.starts is not None:
            lines.append("starts (heading: E*, status): " + ", ".join(
                f"{float(h):.3f}: {float(e):.6e} ({int(c)})"
                for h, e, c in zip(self.headings, self.starts.energy, self.starts.status, strict=True)))
            lines.append(f"{self.n_distinct_minima} distinct minima among {len(self.headings)} starts")
        return "\n".join(lines)


def _distinct_minima(scene, states, valley_rtol, periods):
    """(count, labels): the distinct minima among the starts (see `TetherResult`)."""
    status = np.asarray(states.status)
    energy = np.asarray(states.energy)
    accuracy = np.asarray(states.accuracy)
    tether = np.asarray(states.tether)
    valley = np.asarray(states.valley)
    periods = np.asarray(periods)
    position = np.asarray(scene.surface.positions(tether[:, 0], tether[:, 1]))
    length = float(scene.reference.length)

    def off_valley(i, j):
        # Distance of tether j from the line through tether i along i's valley direction,
        # in the metric at i (coordinate differences wrapped on periodic axes).
        delta = tether[j] - tether[i]
        safe = np.where(periods > 0, periods, 1.0)
        delta = np.where(periods > 0, delta - safe * np.round(delta / safe), delta)
        g = scene.surface.geometry(jnp.asarray(tether[i, 0]), jnp.asarray(tether[i, 1]))
        metric = np.array([[float(g.a_uu), float(g.a_uv)], [float(g.a_uv), float(g.a_vv)]])
        d = valley[i]
        across = delta - (delta @ metric @ d) * d
        return math.sqrt(max(float(across @ metric @ across), 0.0))

    labels = np.full(status.shape, -1)
    representatives = []
    for i in np.flatnonzero(np.isin(status, MINIMA)):
        for label, j in enumerate(representatives):
            tolerance = max(accuracy[i], accuracy[j])
            both_valleys = status[i] == VALLEY and status[j] == VALLEY
            rtol = valley_rtol if both_valleys else MINIMA_RTOL
            same_energy = abs(energy[i] - energy[j]) <= rtol * max(abs(energy[i]), abs(energy[j])) + tolerance
            near = np.linalg.norm(position[i] - position[j]) <= MINIMA_DISTANCE * length
            if same_energy and (near or (both_valleys and off_valley(j, i) <= MINIMA_DISTANCE * length)):
                labels[i] = label
                break
        else:
            labels[i] = len(representatives)
            representatives.append(i)
    return len(representatives), labels


def _result(scene, states, headings, box, elapsed, method, discretisation, valley_rtol, periods, multi):
    def build(st, i=None):
        take = (lambda a: a) if i is None else (lambda a: a[i])
        st = jax.tree_util.tree_map(take, st)
        count = int(st.step)
        raw = st.raw
        solution = Solution(**raw, time=elapsed, compile_time=0.0, method=method, discretisation=discretisation)
        path = TetherPath(st.path_tether[:count], st.path_energy[:count], st.path_accepted[:count])
        return TetherResult(energy=st.energy, tether=st.tether, solution=solution, path=path,
                            inner_solves=count, status=st.status, gradient=st.gradient,
                            hessian=st.hessian, decrement=st.decrement, on_boundary=st.active,
                            valley_direction=st.valley, box=box, time=elapsed,
                            n_distinct_minima=int(int(st.status) in MINIMA))

    energies = np.asarray(states.energy)
    usable = np.where(np.isfinite(energies) & (np.asarray(states.status) != START_FAILED), energies, np.inf)
    best = int(np.argmin(usable)) if np.any(np.isfinite(usable)) else 0
    result = build(states, best)
    if not multi:
        return result
    count, labels = _distinct_minima(scene, states, valley_rtol, periods)
    total = int(np.sum(np.asarray(states.step)))
    solutions = Solution(**states.raw, time=elapsed, compile_time=0.0, method=method, discretisation=discretisation)
    starts = TetherResult(energy=states.energy, tether=states.tether, solution=solutions,
                          path=TetherPath(states.path_tether, states.path_energy, states.path_accepted),
                          inner_solves=np.asarray(states.step), status=states.status,
                          gradient=states.gradient, hessian=states.hessian, decrement=states.decrement,
                          on_boundary=states.active, valley_direction=states.valley, box=box, time=elapsed,
                          n_distinct_minima=count, minimum_index=labels)
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    return TetherResult(**(fields | dict(inner_solves=total, headings=headings, starts=starts,
                                         n_distinct_minima=count, minimum_index=labels)))
