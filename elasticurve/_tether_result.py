"""Results of the tether loop: `TetherResult` and `TetherPath`, built from the loop's final
states, and the count of distinct minima of a multi-start.

On a surface with an atlas the loop holds the tether in whichever chart suits it; the
result reports it (and the gradient, Hessian, valley direction and path) in the surface's
own chart wherever that chart is regular, so users see familiar coordinates, and says
which chart otherwise (`TetherResult.chart`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _atlas
from . import _status as inner_status
from ._solve import Solution
from ._tether_loop import CONVERGED, MINIMA, START_FAILED, VALLEY

# Two starts of a multi-start found the same minimum when their tethers lie within
# MINIMA_DISTANCE rod lengths of each other on the surface (3D distance) and their energies
# agree to MINIMA_RTOL relative (plus the inner accuracy); two valley minima when their
# energies agree to valley_rtol (a valley is located along itself only to that level).
MINIMA_DISTANCE = 1e-3
MINIMA_RTOL = 1e-6


class _Reported(NamedTuple):
    """The fields of the loop's final states `_result` reads, in the reported charts."""

    step: jax.Array
    status: jax.Array
    energy: jax.Array
    tether: jax.Array
    gradient: jax.Array
    hessian: jax.Array
    decrement: jax.Array
    active: jax.Array
    valley: jax.Array
    accuracy: jax.Array
    raw: dict
    path_tether: jax.Array
    path_energy: jax.Array
    path_accepted: jax.Array
    chart: jax.Array
    held_chart: jax.Array
    fresh_energy: jax.Array
    switches: jax.Array
    path_fresh: jax.Array

    @classmethod
    def of(cls, fields):
        return cls(**{name: fields[name] for name in cls._fields})


class TetherPath(eqx.Module):
    """Every inner solve of the outer loop, in order: trial tether (steps, 2), its energy
    (steps,), whether the trust region accepted it, and whether it started from the scene's
    own start (`fresh`: the first solve and each fresh check; the others are warm starts
    from the accepted solution). Accepted rows are the path of the tether; batched results
    are padded with NaN (False) past each start's own count."""

    tether: jax.Array
    energy: jax.Array
    accepted: jax.Array
    fresh: jax.Array | None = None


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

    On a surface with an atlas (fd2, box=None) the loop moves the tether between charts
    (over the poles of the surface's own chart); `box` is then None (the whole surface).
    `chart` is the chart that `tether`, `gradient`, `hessian` and `valley_direction` are
    expressed in: 0, the surface's own, wherever it is regular at the tether (so
    `scene.replace(tether=result.tether)` is valid), else the chart the loop held the
    tether in (`held_chart`; coordinates plain, e.g. `surface.chart_coordinates(u, v,
    chart=0, source=1)` maps them). `path.tether` is always in the surface's own chart.

    Which branch of inner minima: each inner solve after the first is warm-started from
    the accepted one, so the loop follows one branch continuously. `fresh_energy` is E* of
    an inner solve at the final tether from the scene's own start (what `ec.solve` there
    gives): the first solve's, if the loop never left it, or the fresh check's
    (`fresh_check=True`); NaN if neither. fresh_energy == energy: the minimum lies on the
    branch a fresh solve reaches there; energy < fresh_energy: on a lower branch that only
    continuation reaches. `branch_switches` counts fresh solves (checks, and `probes`
    along the rod) that were lower and taken; `path.fresh` marks every fresh solve.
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
    box: tuple | None = eqx.field(static=True)
    time: float
    chart: jax.Array | int = 0
    held_chart: jax.Array | int = 0
    n_distinct_minima: int = 0
    minimum_index: np.ndarray | None = None
    fresh_energy: jax.Array | float = math.nan
    branch_switches: jax.Array | int = 0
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
        chart = int(np.asarray(self.chart).reshape(-1)[0])
        held = int(np.asarray(self.held_chart).reshape(-1)[0])
        where = "" if chart == 0 else f" in chart {chart}"
        lines = [f"E*/Sigma = {float(self.energy):.12e} at tether (u0, v0) = "
                 f"({float(self.tether[0]):.9f}, {float(self.tether[1]):.9f}){where}"
                 + ("" if held == chart else f" (held in chart {held} by the loop)"),
                 f"dE*/d(u0, v0) = ({float(self.gradient[0]):.2e}, {float(self.gradient[1]):.2e}), "
                 f"{self.inner_solves} inner solves, {self.time:.2f} s",
                 f"status: {self.message}"]
        if int(np.asarray(self.status).reshape(-1)[0]) == VALLEY:
            lines.append(f"valley direction (du, dv) = ({float(self.valley_direction[0]):.6f}, "
                         f"{float(self.valley_direction[1]):.6f})")
        fresh = np.asarray(self.fresh_energy).reshape(-1)[0]
        switches = int(np.asarray(self.branch_switches).reshape(-1)[0])
        if np.isfinite(fresh):
            gap = float(fresh) - float(self.energy)
            same = abs(gap) <= 1e-8 * abs(float(self.energy)) + 1e-30
            lines.append(f"fresh solve at the tether (from the scene's own start): E*/Sigma = {float(fresh):.6e}, "
                         + ("the same branch" if same else f"{gap:+.3e} against the loop's branch"))
        if switches:
            lines.append(f"{switches} branch switch(es) to a lower fresh solve (at a minimum or along its rod)")
        if self.starts is not None:
            lines.append("starts (heading: E*, status): " + ", ".join(
                f"{float(h):.3f}: {float(e):.6e} ({int(c)})"
                for h, e, c in zip(self.headings, self.starts.energy, self.starts.status, strict=True)))
            lines.append(f"{self.n_distinct_minima} distinct minima among {len(self.headings)} starts")
        return "\n".join(lines)


def _distinct_minima(scene, states, valley_rtol, periods):
    """(count, labels): the distinct minima among the starts (see `TetherResult`); the
    states' tethers and valley directions in the charts of `states.chart` (periods: the
    (charts, 2) table)."""
    surface = scene.surface
    status = np.asarray(states.status)
    energy = np.asarray(states.energy)
    accuracy = np.asarray(states.accuracy)
    charts = np.asarray(states.chart)
    tether = np.asarray(states.tether)
    if surface.atlas:
        tether = np.stack([np.asarray(surface.encode(charts, tether[:, 0])), tether[:, 1]], axis=1)
    encoded = tether
    valley = np.asarray(states.valley)
    position = np.asarray(surface.positions(encoded[:, 0], encoded[:, 1]))
    length = float(scene.reference.length)

    def off_valley(i, j):
        # Distance of tether j from the line through tether i along i's valley direction,
        # in the metric at i (coordinate differences wrapped on periodic axes).
        periods = np.asarray(periods_table)[min(int(charts[i]), len(periods_table) - 1)]
        other = encoded[j]
        if charts[j] != charts[i]:
            other = np.asarray(jnp.concatenate(surface.to_chart(jnp.asarray([int(charts[i])]), other[:1], other[1:],
                                                                encoded[i, :1], encoded[i, 1:])))
        delta = other - encoded[i]
        safe = np.where(periods > 0, periods, 1.0)
        delta = np.where(periods > 0, delta - safe * np.round(delta / safe), delta)
        g = surface.geometry(jnp.asarray(encoded[i, 0]), jnp.asarray(encoded[i, 1]))
        metric = np.array([[float(g.a_uu), float(g.a_uv)], [float(g.a_uv), float(g.a_vv)]])
        d = valley[i]
        across = delta - (delta @ metric @ d) * d
        return math.sqrt(max(float(across @ metric @ across), 0.0))

    periods_table = np.asarray(periods)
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


def _in_primary(scene, states, atlas):
    """The loop's final states with tether, gradient, Hessian, valley direction and path in
    the surface's own chart where it is regular (`_atlas._outer_in_primary`), and the
    fields `chart` and `held_chart` added (a dict of the states' fields)."""
    fields = states._asdict()
    count = np.asarray(states.status).shape[0]
    zeros = np.zeros((count,), np.int32)
    if not atlas:
        return fields | dict(chart=zeros, held_chart=zeros)
    # On the host (NumPy), as the states are: the result's indexing then compiles nothing.
    surface = scene.surface
    ends = (surface, states.tether, states.gradient, states.hessian, states.valley, states.path_tether)
    stayed = not (np.any(_atlas.charts_on_host(surface, np.asarray(states.tether)[..., 0]))
                  or np.any(_atlas.charts_on_host(surface, np.asarray(states.path_tether)[..., 0])))
    # Every loop held its tether in the surface's own chart: no transition to apply.
    report = _atlas.ends_in_primary_on_host if stayed else _atlas.loop_ends_in_primary
    chart, tether, gradient, hessian, valley, held, path = (np.asarray(a) for a in report(*ends))
    return fields | dict(chart=chart, held_chart=held, tether=tether, gradient=gradient, hessian=hessian,
                         valley=valley, path_tether=path)


def _result(scene, states, headings, box, elapsed, method, discretisation, valley_rtol, periods, multi,
            atlas=False):
    states = _Reported.of(_in_primary(scene, states, atlas))

    def build(st, i=None):
        take = (lambda a: a) if i is None else (lambda a: a[i])
        st = jax.tree_util.tree_map(take, st)
        count = int(st.step)
        raw = st.raw
        solution = Solution(**raw, time=elapsed, compile_time=0.0, method=method, discretisation=discretisation)
        path = TetherPath(st.path_tether[:count], st.path_energy[:count], st.path_accepted[:count],
                          st.path_fresh[:count])
        return TetherResult(energy=st.energy, tether=st.tether, solution=solution, path=path,
                            inner_solves=count, status=st.status, gradient=st.gradient,
                            hessian=st.hessian, decrement=st.decrement, on_boundary=st.active,
                            valley_direction=st.valley, box=box, time=elapsed, chart=st.chart,
                            held_chart=st.held_chart, n_distinct_minima=int(int(st.status) in MINIMA),
                            fresh_energy=st.fresh_energy, branch_switches=int(st.switches))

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
                          path=TetherPath(states.path_tether, states.path_energy, states.path_accepted,
                                          states.path_fresh),
                          inner_solves=np.asarray(states.step), status=states.status,
                          gradient=states.gradient, hessian=states.hessian, decrement=states.decrement,
                          on_boundary=states.active, valley_direction=states.valley, box=box, time=elapsed,
                          chart=states.chart, held_chart=states.held_chart, n_distinct_minima=count,
                          minimum_index=labels, fresh_energy=states.fresh_energy,
                          branch_switches=np.asarray(states.switches))
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    return TetherResult(**(fields | dict(inner_solves=total, headings=headings, starts=starts,
                                         n_distinct_minima=count, minimum_index=labels)))
