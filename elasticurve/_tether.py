"""The tether loop: E*(u0, v0) minimised over the tether point by a trust-region Newton method.

`optimize_tether(scene, ...)` runs the loop from Python over compiled programs: each inner
solve is `solve`'s (its shared stages), the outer model at it comes from the inner
solver's last Hessian (`_envelope._tether_model`: exact outer gradient and Hessian, and
dx*/dp, which also predicts the next inner starting point, so warm starts are first-order
accurate in the step), and the acceptance and next trial are one small compiled program
(`_advance`, with the two-dimensional subproblem of `_trust_region`). K headings run one
after another. The outer tolerance is relative to E* and floored at the inner solve's
energy accuracy; a nearly singular outer Hessian at the end is a valley of minima
(status 5, its direction returned) rather than something to creep along.

Shapes: tether p (2,); nodes (N, 3) with columns u, v, phi; path arrays (steps, ...).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _programs
from . import _discretisation as disc_mod
from . import _status as inner_status
from ._envelope import _tether_model, raw_nodes
from ._solve import (
    Solution,
    _stage_options,
    check_initial_nodes,
    check_solve_arguments,
    make_options,
    problem_and_start,
    run_stages,
)
from ._trust_region import (
    _active,
    _restrict,
    _truncate,
    newton_decrement,
    trust_region_step,
    valley_split,
    wrap,
)

# Outer status codes (the table with their messages is _status.OUTER).
CONVERGED = inner_status.OUTER_CONVERGED
BOUNDARY = inner_status.OUTER_BOUNDARY
MAX_STEPS = inner_status.OUTER_MAX_STEPS
STALLED = inner_status.OUTER_STALLED
START_FAILED = inner_status.OUTER_START_FAILED
VALLEY = inner_status.OUTER_VALLEY
MINIMA = (CONVERGED, VALLEY)  # the statuses of a minimum of E* (`TetherResult.converged`)
# Trust-region constants (Nocedal & Wright, alg. 4.1).
ACCEPT_RATIO = 0.1
SHRINK_RATIO = 0.25
GROW_RATIO = 0.75
# An accepted step on the trust boundary whose ratio exceeds GROW_RATIO triples the radius:
# a long monotone descent (to a far minimum or a box corner) then takes log3 of the
# distance in steps, not log2.
EXPAND = 3.0
# Relative level below which energy differences are rounding.
ROUNDING = 1e-13
# Two starts of a multi-start found the same minimum when their tethers lie within
# MINIMA_DISTANCE rod lengths of each other on the surface (3D distance) and their energies
# agree to MINIMA_RTOL relative (plus the inner accuracy); two valley minima when their
# energies agree to valley_rtol (a valley is located along itself only to that level).
MINIMA_DISTANCE = 1e-3
MINIMA_RTOL = 1e-6


def message(code) -> str:
    return inner_status.message(code, inner_status.OUTER)


# ---------------------------------------------------------------------------------------
# The outer loop
# ---------------------------------------------------------------------------------------

class OuterSettings(NamedTuple):
    """Static settings of one compiled outer loop (hashable)."""

    inner: tuple  # SolveOptions
    max_steps: int
    outer_rtol: float
    valley_rtol: float
    radius: float  # initial trust radius, in units of the rod's reference length
    max_radius: float


class _Loop(NamedTuple):
    step: jax.Array  # inner solves so far
    done: jax.Array
    status: jax.Array
    radius: jax.Array
    trial: jax.Array  # (2,) tether of the next inner solve
    trial_init: jax.Array  # (N, 3) its starting nodes
    tether: jax.Array  # (2,) accepted
    energy: jax.Array
    gradient: jax.Array
    hessian: jax.Array
    tangent: jax.Array  # (3N, 2) dx*/dp
    raw: dict  # inner solution at the accepted tether
    path_tether: jax.Array  # (max_steps, 2) every trial
    path_energy: jax.Array
    path_accepted: jax.Array
    decrement: jax.Array  # outer Newton decrement^2 / 2 at the accepted point
    active: jax.Array  # (2,) bool
    noise: jax.Array  # rounding level of the outer Hessian at the accepted point
    accuracy: jax.Array  # the inner solve's energy accuracy at the accepted point
    valley: jax.Array  # (2,) valley direction (unit in the surface metric), zero if none


def _inner(scene, p, start, options):
    """One inner solve at tether p from nodes `start` (N, 3), through `solve`'s compiled
    stages, and the outer model there (corrected E*, dE*/dp, d2E*/dp2, dx*/dp, floor,
    noise) from one more compiled program."""
    sc = eqx.tree_at(lambda s: s.tether, scene, p)
    raw, result, _ = run_stages(sc, start, options)
    x = raw_nodes(raw).reshape(-1)
    # The multipliers Newton minimised the augmented Lagrangian with, from its state.
    args = (sc, x, result.lam, result.objective, result.grad_full, result.hessian_full)
    (model,), _, _ = _programs.compile_chain([("tether_model", _tether_model, {"options": options}, lambda: args)])
    return (raw,) + tuple(model(*args))


def _advance(scene, lo, hi, periods, st: _Loop, inner, settings: OuterSettings) -> _Loop:
    """The outer loop's step after the inner solve at `st.trial`: acceptance, trust radius,
    convergence test and the next trial with its warm start (one compiled program)."""
    length = scene.reference.length
    n = settings.inner.nodes

    def metric_at(p):
        g = scene.surface.geometry(p[0], p[1])
        return jnp.array([[g.a_uu, g.a_uv], [g.a_uv, g.a_vv]])

    def model_step(p, g, h, radius, noise, reach):
        active = _active(p, g, lo, hi)
        gf, hf, mf = _restrict(g, h, metric_at(p), ~active)
        s = trust_region_step(gf, hf, mf, radius, noise)
        s = jnp.where(active, 0.0, s)
        # After a well-predicted step on the trust boundary (`reach`), a step that the
        # model says still descends where its ray meets the box goes on to that face, if
        # the face lies within max_radius (the ratio test checks the longer step).
        face = _truncate(p, s, lo, hi, limit=jnp.inf)
        slope_at_face = g @ s + face * (s @ h @ s)
        length_at_face = face * jnp.sqrt(s @ metric_at(p) @ s)
        to_face = reach & (face > 1.0) & (slope_at_face < 0) & (length_at_face <= settings.max_radius * length)
        s = s * jnp.where(to_face, face, 1.0)
        # A step that crosses a face is projected onto the box (the coordinate that meets
        # it stops there, the other goes on), not shortened along its ray.
        s = jnp.clip(p + s, lo, hi) - p
        predicted = -(g @ s + 0.5 * s @ h @ s)
        return s, predicted, active, gf, hf

    first = st.step == 0
    raw, energy, gradient, hessian, tangent, floor, noise = inner
    finite = jnp.isfinite(energy) & jnp.all(jnp.isfinite(gradient))
    ok = (raw["status"] == inner_status.CONVERGED) & finite
    hessian = jnp.where(ok, hessian, jnp.nan)
    # Acceptance: the first solve if it converged; later ones by the trust-region ratio.
    s_taken = st.trial - st.tether
    safe_periods = jnp.where(periods > 0, periods, 1.0)
    s_taken = jnp.where(periods > 0, s_taken - periods * jnp.round(s_taken / safe_periods), s_taken)
    predicted = -(st.gradient @ s_taken + 0.5 * s_taken @ st.hessian @ s_taken)
    actual = st.energy - energy
    rounding = ROUNDING * (jnp.abs(st.energy) + floor)
    ratio = actual / jnp.where(jnp.abs(predicted) > 0, predicted, 1.0)
    tiny = (jnp.abs(predicted) <= rounding) & (actual >= -rounding)
    accept = ok & (first | (ratio > ACCEPT_RATIO) | tiny)
    step_norm = jnp.sqrt(s_taken @ metric_at(st.tether) @ s_taken)
    grow = ok & ~first & (ratio > GROW_RATIO) & (step_norm >= 0.99 * st.radius)
    radius = jnp.where(first, st.radius,
                       jnp.where(~ok | (ratio < SHRINK_RATIO) & ~tiny, SHRINK_RATIO * step_norm,
                                 jnp.where(grow, jnp.minimum(EXPAND * jnp.maximum(st.radius, step_norm),
                                                             settings.max_radius * length),
                                           st.radius)))

    def pick(new, old):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, old)

    tether, e_acc, g_acc, h_acc, t_acc, raw_acc, noise_acc = pick(
        (st.trial, energy, gradient, hessian, tangent, raw, noise),
        (st.tether, st.energy, st.gradient, st.hessian, st.tangent, st.raw, st.noise))

    # Convergence at the accepted point: Newton decrement on the free coordinates, against
    # a tolerance relative to E* itself, floored at the inner solve's own energy accuracy
    # rtol (|E*| + floor) (below it the decrement is the inner error, not the outer one).
    s, _, active, gf, hf = model_step(tether, g_acc, h_acc, radius, noise_acc, grow)
    decrement = newton_decrement(gf, hf, noise_acc)
    accuracy = jnp.where(accept, settings.inner.rtol * (jnp.abs(energy) + floor), st.accuracy)
    converged = decrement <= settings.outer_rtol * jnp.abs(e_acc) + accuracy
    # A valley: a near-null curvature, along which the Newton model gains at most
    # valley_rtol E* (no creeping along it), and across it converged to the outer
    # tolerance or to the gain left along it, whichever is larger (in a curved valley each
    # step along it disturbs the other direction by about as much as it gains).
    tolerance = settings.outer_rtol * jnp.abs(e_acc) + accuracy
    near_null, across, along, direction = valley_split(g_acc, h_acc, metric_at(tether), noise_acc)
    interior = ~jnp.any(active)
    valley = interior & near_null & (converged | (
        (across <= jnp.maximum(tolerance, along)) & (along <= settings.valley_rtol * jnp.abs(e_acc) + accuracy)))
    stop = converged | valley
    status = jnp.select(
        [first & ~ok, stop & ~interior, valley, converged,
         radius <= 1e-12 * length, st.step + 1 >= settings.max_steps],
        [START_FAILED, BOUNDARY, VALLEY, CONVERGED, STALLED, MAX_STEPS], MAX_STEPS)
    done = (first & ~ok) | stop | (radius <= 1e-12 * length) | (st.step + 1 >= settings.max_steps)

    # Next trial: the model's step, wrapped; warm start predicted by dx*/dp.
    trial = jnp.clip(tether + s, lo, hi)
    wrapped = wrap(trial, periods)
    start = raw_nodes(raw_acc) + (t_acc @ s).reshape(n, 3)
    start = start.at[:, :2].add(wrapped - trial)
    state = _Loop(
        step=st.step + 1, done=done, status=status, radius=radius, trial=wrapped,
        trial_init=start, tether=tether, energy=e_acc, gradient=g_acc, hessian=h_acc,
        tangent=t_acc, raw=raw_acc,
        path_tether=st.path_tether.at[st.step].set(st.trial),
        path_energy=st.path_energy.at[st.step].set(energy),
        path_accepted=st.path_accepted.at[st.step].set(accept),
        decrement=decrement, active=active, noise=noise_acc, accuracy=accuracy,
        valley=jnp.where(valley, direction, 0.0),
    )
    # Strong dtypes throughout (a select over Python ints is weakly typed), so the state it
    # returns has the structure it was given and the next call reuses this program.
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=a.dtype), state)


def _optimize_one(scene, init, lo, hi, periods, settings: OuterSettings) -> _Loop:
    """One outer loop, driven from Python: inner solves through the shared stages, the
    outer step through one small compiled program."""
    options = settings.inner
    if init is None:  # the same start as `solve` (options.start), so the first inner solve is solve's
        start_options = _stage_options(options)[0]
        (start_program,), _, _ = _programs.compile_chain(
            [("start", problem_and_start, {"options": start_options}, lambda: (scene,))])
        _, x0 = start_program(scene)  # solve's own first stage, shared with it
    else:
        x0 = init
    p0 = scene.tether
    nan2 = jnp.full((2,), jnp.nan)
    inner = _inner(scene, p0, x0, options)
    raw0 = jax.tree_util.tree_map(lambda a: jnp.full(a.shape, jnp.nan, a.dtype)
                                  if jnp.issubdtype(a.dtype, jnp.floating) else jnp.zeros(a.shape, a.dtype),
                                  inner[0])
    state = _Loop(
        step=jnp.asarray(0), done=jnp.asarray(False), status=jnp.asarray(MAX_STEPS),
        radius=jnp.asarray(settings.radius) * scene.reference.length, trial=p0, trial_init=x0,
        tether=p0, energy=jnp.asarray(jnp.nan), gradient=nan2, hessian=jnp.full((2, 2), jnp.nan),
        tangent=jnp.zeros((3 * options.nodes, 2)), raw=raw0,
        path_tether=jnp.full((settings.max_steps, 2), jnp.nan),
        path_energy=jnp.full((settings.max_steps,), jnp.nan),
        path_accepted=jnp.zeros((settings.max_steps,), bool),
        decrement=jnp.asarray(jnp.inf), active=jnp.zeros((2,), bool), noise=jnp.asarray(0.0),
        accuracy=jnp.asarray(0.0), valley=jnp.zeros((2,)),
    )
    # Strong dtypes, as the compiled step returns them, so its second call reuses its program.
    state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=a.dtype), state)
    while True:
        args = (scene, lo, hi, periods, state, inner)
        (advance,), _, _ = _programs.compile_chain(
            [("tether_advance", _advance, {"settings": settings}, lambda: args)])  # noqa: B023 (called at once)
        state = advance(*args)
        if bool(state.done):
            return state
        inner = _inner(scene, state.trial, state.trial_init, options)


def _optimize_many(scene, headings, init, lo, hi, periods, settings):
    """The outer loop from each heading in turn, results stacked along a leading axis."""
    states = [_optimize_one(eqx.tree_at(lambda s: s.heading, scene, heading), init, lo, hi, periods, settings)
              for heading in headings]
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *states)


# ---------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------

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
    return (jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(periods, dtype=float),
            tuple(zip(lo, hi, strict=True)))


def optimize_tether(scene, nodes: int = 64, method: str = "newton", *,
                    discretisation: str = disc_mod.DEFAULT_DISCRETISATION, init=None, headings=None,
                    box=None, max_steps: int = 30, outer_rtol: float = 1e-10, valley_rtol: float = 0.1,
                    radius: float = 0.1, max_radius: float = 1.0, margin: float = 1e-3,
                    max_iterations: int | None = None, rtol: float = 1e-12, ctol: float = 1e-10,
                    linear_solver: str = "auto",
                    warn: bool = True) -> TetherResult:
    """Minimise the equilibrium energy E*(u0, v0) over the tether point.

    A trust-region Newton loop on (u0, v0) with the exact outer gradient (envelope
    theorem) and Hessian (implicit differentiation of the inner optimality conditions),
    the trust region measured in the surface metric at the tether. Each step costs one
    inner solve, warm-started from the accepted solution moved by dx*/dp times the step.
    Periodic coordinates are wrapped into [0, period); the tether stays in `box`.

    Args (beyond those of `ec.solve`):
        headings: optional (K,) initial headings: K outer loops run batched through
            `jax.vmap`; the result is the lowest, `result.starts` holds all K.
        box: ((u_min, u_max), (v_min, v_max)), None for an axis (or the whole box) means
            the surface's own domain, inset by `margin`; periodic axes are then unbounded.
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
            model predicted well triples the radius.
        warn: warn when the result is not an interior minimum.

    Where E* has no minimum inside the box (the tether is pushed onto a face and the
    gradient points out of the box there), the loop stops on that face with status 1 and
    says so; `converged` is True only for an interior minimum, at a point (status 0) or
    in a valley (status 5, with `valley_direction`).
    """
    check_solve_arguments(scene, nodes, method, discretisation, linear_solver)
    options = make_options(nodes, method, discretisation, max_iterations=max_iterations, rtol=rtol,
                           ctol=ctol, linear_solver=linear_solver)
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}.")
    for name, value in (("outer_rtol", outer_rtol), ("valley_rtol", valley_rtol), ("radius", radius),
                        ("max_radius", max_radius)):
        if not _checks.finite_float(name, value) > 0:
            raise ValueError(f"{name} must be positive, got {value!r}.")
    if not _checks.finite_float("margin", margin) >= 0:
        raise ValueError(f"margin must be non-negative, got {margin!r}.")
    if not _checks.is_concrete(scene.tether):
        raise ValueError("optimize_tether needs a concrete scene (it checks the box in Python).")
    lo, hi, periods, box_used = _box(scene, box, float(margin))
    init = check_initial_nodes(init, nodes)
    if headings is None:
        batch = jnp.asarray(scene.heading, dtype=float)[None]
    else:
        if init is not None:
            raise ValueError("give init or headings, not both: headings choose geodesic starting curves.")
        batch = jnp.asarray(_checks.as_real_array("headings", headings), dtype=float).reshape(-1)
        if batch.shape[0] < 1:
            raise ValueError("headings must hold at least one heading.")
    settings = OuterSettings(options, int(max_steps), float(outer_rtol), float(valley_rtol), float(radius),
                             float(max_radius))
    start = time.perf_counter()
    states = jax.block_until_ready(_optimize_many(scene, batch, init, lo, hi, periods, settings))
    elapsed = time.perf_counter() - start
    result = _result(scene, states, batch, box_used, elapsed, method, discretisation, float(valley_rtol),
                     periods, multi=headings is not None)
    if warn and not bool(result.converged):
        warnings.warn(f"elasticurve.optimize_tether: {result.message}", RuntimeWarning, stacklevel=2)
    return result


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
