"""`optimize_tether`: E*(u0, v0) minimised over the tether point.

The API and its argument checks; the loop is `_tether_loop` (trust-region Newton steps on
the outer model of `_envelope._tether_model`, the subproblem in `_trust_region`), the
result types `_tether_result`, the O(N) outer Hessian of inextensible rods `_tether_kkt`.
The outer status codes are `_status.OUTER` (code, label, message).
"""

from __future__ import annotations

import math
import time
import warnings

import jax
import numpy as np

from . import _checks
from . import _discretisation as disc_mod
from . import _status as inner_status
from ._solve import check_initial_nodes, entry_options
from ._tether_loop import (  # noqa: F401 (the status codes are part of this module's interface)
    BOUNDARY,
    CONVERGED,
    MAX_STEPS,
    MINIMA,
    STALLED,
    START_FAILED,
    VALLEY,
    OuterSettings,
    _optimize_many,
)
from ._tether_result import TetherPath, TetherResult, _result  # noqa: F401

# Fresh solves along the rod at a nearly stress-free minimum by default: on the helicoid
# helix from u0 = 0.6, 6 to 16 probes all reach the compatible tether, 2 and 4 do not
# (benchmarks/results/tether.md).
AUTO_PROBES = 8


def message(code) -> str:
    return inner_status.message(code, inner_status.OUTER)


def _box(scene, box, margin):
    """(lo, hi, periods) arrays: the user's box, else the surface's domain inset by
    `margin` (the domain is open); periodic coordinates without a box are unbounded."""
    surface = scene.surface
    periods = [0.0 if p is None else p for p in surface.period]
    if box is None:
        box = (None, None)
    try:
        u_box, v_box = box
    except (TypeError, ValueError):
        raise ValueError("box must be ((u_min, u_max), (v_min, v_max)) with None for a free axis, "
                         f"got {box!r}.") from None
    lo, hi = [], []
    tether = np.asarray(scene.tether, dtype=float)
    for axis, (given, domain, k) in enumerate(zip((u_box, v_box), surface.domain, "uv", strict=True)):
        d_lo, d_hi = domain
        if given is None:
            b_lo = d_lo + margin if math.isfinite(d_lo) else -math.inf
            b_hi = d_hi - margin if math.isfinite(d_hi) else math.inf
        else:
            try:
                b_lo, b_hi = (float(given[0]), float(given[1]))
            except (TypeError, ValueError, IndexError):
                raise ValueError(f"box for {k} must be (min, max), got {given!r}.") from None
            if not b_lo < b_hi:
                raise ValueError(f"box for {k} must have min < max, got ({b_lo}, {b_hi}).")
            if b_lo <= d_lo or b_hi >= d_hi:
                raise ValueError(f"box for {k} = ({b_lo}, {b_hi}) must lie inside the surface's open "
                                 f"domain ({d_lo}, {d_hi}).")
            periods[axis] = 0.0  # a finite box on a periodic coordinate is a box
        if not b_lo <= tether[axis] <= b_hi:
            raise ValueError(f"tether {k}0 = {tether[axis]} lies outside the box ({b_lo}, {b_hi}).")
        lo.append(b_lo)
        hi.append(b_hi)
    # NumPy: op by op in JAX each conversion would be a small compiled program of its own.
    return (np.asarray(lo, dtype=float), np.asarray(hi, dtype=float), np.asarray(periods, dtype=float),
            tuple(zip(lo, hi, strict=True)))


def _chart_boxes(scene, margin):
    """(lo, hi, periods) tables (charts, 2) for a tether that moves between the surface's
    charts: each chart's own domain inset by `margin` (a guard: the loop re-charts the
    tether long before it nears a chart's edge), periodic axes unbounded."""
    surface = scene.surface
    lo, hi, periods = [], [], []
    for j in range(surface.chart_count):
        domain = surface.domain if j == 0 else surface.charts[j - 1].domain
        period = surface._chart(j)[3]
        row_lo, row_hi = [], []
        for (d_lo, d_hi), p in zip(domain, period, strict=True):
            bounded = p is None
            row_lo.append(d_lo + margin if bounded and math.isfinite(d_lo) else -math.inf)
            row_hi.append(d_hi - margin if bounded and math.isfinite(d_hi) else math.inf)
        lo.append(row_lo)
        hi.append(row_hi)
        periods.append([0.0 if p is None else p for p in period])
    return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float), np.asarray(periods, dtype=float)


def optimize_tether(scene, nodes: int = 64, solver="newton", *,
                    discretisation=disc_mod.DEFAULT_DISCRETISATION, init=None, headings=None,
                    box=None, max_steps: int = 30, outer_rtol: float = 1e-10, valley_rtol: float = 0.1,
                    radius: float = 0.5, max_radius: float = 1.0, margin: float = 1e-3, follow_branch: bool = True,
                    fresh_check: bool | None = None, probes: int | None = None, warn: bool = True, method=None,
                    **solver_options) -> TetherResult:
    """Minimise the equilibrium energy E*(u0, v0) over the tether point.

    A trust-region Newton loop on (u0, v0) with the exact outer gradient (envelope
    theorem) and Hessian (implicit differentiation of the inner optimality conditions),
    the trust region measured in the surface metric at the tether. Each step costs one
    inner solve, warm-started from the accepted solution moved by dx*/dp times the step.
    Periodic coordinates are wrapped into [0, period); the tether stays in `box`.

    Args (beyond those of `ec.solve`: solver and its options as keywords, discretisation,
    init; the inner solves' budget is `max_iterations`):
        headings: optional (K,) initial headings: K outer loops run batched through
            `jax.vmap`; the result is the lowest, `result.starts` holds all K.
        box: ((u_min, u_max), (v_min, v_max)), None for an axis (or the whole box) means
            the surface's own domain, inset by `margin`; periodic axes are then unbounded.
            On a surface with an atlas (fd2), box=None frees the tether over the whole
            surface: it is held in whichever chart suits its point (over the poles of the
            surface's own chart) and reported in the surface's own chart where that is
            regular (`TetherResult.chart`); a box keeps it in the surface's own chart.
        max_steps: budget of inner solves per start (the first included).
        outer_rtol: stop when the outer Newton decrement g^T H^-1 g / 2 on the free
            coordinates, the predicted energy still to gain, is below
            outer_rtol |E*| + rtol (|E*| + floor): relative to E* itself, floored at the
            inner solve's own energy accuracy (so E* = 1e-9 is not taken for 0 when the
            minimum is 1e-14).
        valley_rtol: where the outer Hessian is nearly singular (one curvature below 1e-3
            of the other, in the surface metric) and converged across, stop when the model
            gains at most valley_rtol |E*| along the valley within the trust region:
            status 5 with `valley_direction`, instead of creeping along the valley.
        radius, max_radius: initial and largest trust radius, in units of the rod length
            (distances on the surface); an accepted step on the trust boundary that the
            model predicted well triples the radius. A trial whose inner solution is not
            the continuation of the accepted one (it misses the warm start dx*/dp s by more
            than half that predicted change: another branch of inner minima) is rejected
            and the radius shrinks, so a long first step cannot leave the start's branch.
        follow_branch: that test on (the default); False accepts a trial on another branch
            when the ratio test does (the loop then minimises a patchwork of branches, as
            Nelder-Mead does, and may land lower or higher than its start's branch would).
        fresh_check, probes: both None (default): True and AUTO_PROBES at minima where the
            rod is nearly stress-free (E* below `rtol`'s energy floor, 1e-4 of the bending
            energy of a unit curvature mismatch), where a lower branch may lie within
            reach of the rod's own shape; off at other minima and on a surface with an
            atlas without a box. Given explicitly, at every interior minimum:
        fresh_check: at an interior minimum, one more inner solve there from the scene's
            own start (the geodesic along the heading, or `init` moved by the tether's
            displacement), as `ec.solve` at that tether would begin; when it lands lower
            than the continued branch by more than the outer tolerance, the loop takes it
            (`branch_switches`) and goes on from it. `fresh_energy` reports the fresh
            solve's E* at the final tether either way (counted in `inner_solves`).
        probes: at an interior minimum, also fresh solves at this many tethers spaced
            along the rod's equilibrium there (its nodes at arc length j / probes of the
            rod, j = 1..probes, moved into the box): where the rod's own shape runs through
            a better place to tether it. The lowest of the fresh solves, if lower than the
            minimum by more than the outer tolerance, is taken (`branch_switches`) and the
            loop goes on from it; each is an inner solve (`path.fresh`). Not where E* is
            already below the outer tolerance (E* >= 0).
        warn: warn when the result is not an interior minimum.

    Where E* has no minimum inside the box (the tether is pushed onto a face and the
    gradient points out of the box there), the loop stops on that face with status 1 and
    says so; `converged` is True only for an interior minimum, at a point (status 0) or
    in a valley (status 5, with `valley_direction`).
    """
    options = entry_options(scene, nodes, solver, method, discretisation, solver_options)
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}.")
    for name, value in (("outer_rtol", outer_rtol), ("valley_rtol", valley_rtol), ("radius", radius),
                        ("max_radius", max_radius)):
        if not _checks.finite_float(name, value) > 0:
            raise ValueError(f"{name} must be positive, got {value!r}.")
    if not _checks.finite_float("margin", margin) >= 0:
        raise ValueError(f"margin must be non-negative, got {margin!r}.")
    if not isinstance(follow_branch, bool):
        raise ValueError(f"follow_branch must be True or False, got {follow_branch!r}.")
    if not (fresh_check is None or isinstance(fresh_check, bool)):
        raise ValueError(f"fresh_check must be True, False or None, got {fresh_check!r}.")
    if probes is not None and (isinstance(probes, bool) or not isinstance(probes, (int, np.integer))
                               or not 0 <= probes < nodes):
        raise ValueError(f"probes must be None or an integer in [0, nodes), got {probes!r}.")
    if not _checks.is_concrete(scene.tether):
        raise ValueError("optimize_tether needs a concrete scene (it checks the box in Python).")
    lo, hi, periods, box_used = _box(scene, box, float(margin))
    # On a surface with an atlas the tether moves between charts (fd2 nodes do; the other
    # discretisations keep the whole curve in the tether's chart) unless a box in the
    # surface's own coordinates is given.
    atlas = scene.surface.atlas and box is None and options.discretisation.name == "fd2"
    only_stress_free = fresh_check is None and probes is None
    if only_stress_free:
        fresh_check, probes = (False, 0) if atlas else (True, min(AUTO_PROBES, nodes - 1))
    fresh_check, probes = bool(fresh_check), int(probes or 0)
    if atlas and (fresh_check or probes):
        raise ValueError("fresh_check and probes need a box on a surface with an atlas (fd2): the scene's heading is "
                         "an angle in the surface's own chart, which the loop leaves without one.")
    if atlas:
        lo, hi, periods = _chart_boxes(scene, float(margin))
        box_used = None
    else:
        lo, hi, periods = lo[None], hi[None], periods[None]
    init = check_initial_nodes(init, nodes)
    if headings is None:
        batch = np.asarray(scene.heading, dtype=float)[None]  # NumPy, as the tables above
    else:
        if init is not None:
            raise ValueError("give init or headings, not both: headings choose geodesic starting curves.")
        batch = np.asarray(_checks.as_real_array("headings", headings), dtype=float).reshape(-1)
        if batch.shape[0] < 1:
            raise ValueError("headings must hold at least one heading.")
    settings = OuterSettings(options, int(max_steps), float(outer_rtol), float(valley_rtol), float(radius),
                             float(max_radius), follow_branch, atlas, fresh_check, probes, only_stress_free)
    start = time.perf_counter()
    states = jax.block_until_ready(_optimize_many(scene, batch, init, lo, hi, periods, settings))
    elapsed = time.perf_counter() - start
    result = _result(scene, states, batch, box_used, elapsed, method, discretisation, float(valley_rtol),
                     periods, multi=headings is not None, atlas=atlas)
    if warn and not bool(result.converged):
        warnings.warn(f"elasticurve.optimize_tether: {result.message}", RuntimeWarning, stacklevel=2)
    return result
