"""The outer loop over the tether: one trust-region Newton step on E*(u0, v0) per inner
solve, driven from Python over compiled programs.

Each inner solve is `solve`'s (its shared compiled stages); the outer model at it comes
from the inner solver's last Hessian (`_envelope._tether_model`: exact outer gradient and
Hessian, and dx*/dp, which also predicts the next inner starting point, so warm starts are
first-order accurate in the step, and a trial whose inner solution misses that prediction by
more than BRANCH_RATIO of it has jumped to another branch of inner minima and is
rejected: the loop follows one branch continuously); the acceptance and the next trial
are one small compiled program (`_advance`, with the two-dimensional subproblem of
`_trust_region`).
At a claimed minimum the loop can also solve afresh, from the scene's own start
(`fresh_check`: at the tether itself; `probes`: at tethers along the rod's equilibrium
there): a continued branch need not be the one a fresh solve reaches, and the lowest E*
of the landscape may lie on a branch that no descent from the start's branch meets (the
helicoid helix from u0 = 0.6: benchmarks/results/tether.md). The lowest fresh solve, if
lower by more than the outer tolerance, is taken as a new start and the loop goes on.
K headings run one after another. The outer tolerance is relative to E* and floored at the
inner solve's energy accuracy; a nearly singular outer Hessian at the end is a valley of
minima (status 5, its direction returned) rather than something to creep along.

On a surface with an atlas (fd2, no user box) the tether is held in whichever chart is
good for it, by the rule the nodes use (`Surface.best_charts`): every trial point is
re-charted before its inner solve, so the inner solve, the envelope gradient, the outer
Hessian, dx*/dp and the next trust-region step are all in the chart of the accepted
tether, and the loop walks over a pole of the surface's own chart. Nothing is carried from
one accepted point to the next but the point, the inner nodes and the trust radius (a
length on the surface): the outer model is exact at each accepted point, so no outer
quantity needs transforming between charts inside the loop (the result is reported in the
surface's own chart, `_tether_result`). The box is then each chart's domain inset by the
margin, a guard only (the tether is re-charted long before it nears a chart's edge).
Internally a tether in chart k carries u + k * `Surface.chart_offset`, as nodes do.

Shapes: tether p (2,); nodes (N, 3) with columns u, v, phi; path arrays (steps, ...);
box tables lo, hi, periods (charts, 2).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _atlas, _compilation, _programs, _solvers
from . import _status as inner_status
from ._envelope import _tether_model
from ._objective import tether_mask
from ._solve import _stage_options, options_without_limits, problem_and_start, run_stages, with_limits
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
# A trial whose inner solution misses its warm start dx*/dp s by more than BRANCH_RATIO
# of that predicted change (max norm over the free unknowns, plus BRANCH_FLOOR in node
# units for steps at rounding level) has jumped to another branch of inner minima.
BRANCH_RATIO = 0.5
BRANCH_FLOOR = 1e-8
# Relative level below which energy differences are rounding.
ROUNDING = 1e-13


class OuterSettings(NamedTuple):
    """Static settings of one compiled outer loop (hashable)."""

    inner: tuple  # SolveOptions
    max_steps: int
    outer_rtol: float
    valley_rtol: float
    radius: float  # initial trust radius, in units of the rod's reference length
    max_radius: float
    follow_branch: bool = True  # reject trials whose inner solution jumped to another branch
    atlas: bool = False  # the tether moves between the surface's charts (fd2 on an atlas, no box)
    fresh_check: bool = False  # at a minimum, one more inner solve from the scene's own start there
    probes: int = 0  # at a minimum, fresh solves at this many tethers along the rod's equilibrium
    only_stress_free: bool = False  # those fresh solves only where E* is below the energy floor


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
    nodes: jax.Array  # (N, 3) its nodes as the inner solver holds them (charts encoded), for warm starts
    planned: jax.Array  # (2,) the step to `trial`, in the accepted tether's chart
    path_tether: jax.Array  # (max_steps, 2) every trial
    path_energy: jax.Array
    path_accepted: jax.Array
    decrement: jax.Array  # outer Newton decrement^2 / 2 at the accepted point
    active: jax.Array  # (2,) bool
    noise: jax.Array  # rounding level of the outer Hessian at the accepted point
    accuracy: jax.Array  # the inner solve's energy accuracy at the accepted point
    valley: jax.Array  # (2,) valley direction (unit in the surface metric), zero if none
    checking: jax.Array  # the solve at `trial` is fresh: 0 no (a model step), 1 a candidate, 2 record only
    checked: jax.Array  # bool: the last solve was fresh (a check or probe)
    fresh_here: jax.Array  # bool: the accepted solution came from the scene's own start
    fresh_energy: jax.Array  # E* of the fresh solve at the accepted tether, NaN if none
    switches: jax.Array  # fresh checks that found a lower branch, taken
    path_fresh: jax.Array  # (max_steps,) bool: the solve started from the scene's own start


def _inner(scene, p, start, options, atlas=False, beside=()):
    """One inner solve at tether p from nodes `start` (N, 3), through `solve`'s compiled
    stages, and the outer model there (corrected E*, dE*/dp, d2E*/dp2, dx*/dp, floor,
    noise) from one more compiled program. Returns (raw, nodes, *model): `nodes` are the
    inner solver's own (N, 3) (with `atlas`, each in its chart, encoded: the coordinates
    dx*/dp is in); p may be in any chart (encoded). `beside` are stages (name, function,
    static, make_args) lowered after the model and compiled beside it on the compile
    threads; make_args receives (raw, nodes, model) with the model's output placeholders."""
    sc = eqx.tree_at(lambda s: s.tether, scene, p)
    raw, result, _ = run_stages(sc, start, options)
    # On the host (NumPy): op by op in JAX each reshape or stack would compile a program.
    nodes = (np.asarray(result.x).reshape(options.nodes, 3) if atlas
             else np.stack([np.asarray(raw[k]) for k in ("u", "v", "phi")], axis=-1))
    # The model reads the solver's unknowns (spline control points, the curve's chart) to
    # carry dx*/dp to `nodes`; for fd2 they are `nodes` with charts.
    x = np.asarray(result.x).reshape(-1)
    # The multipliers Newton minimised the augmented Lagrangian with, from its state.
    args = (sc, x, result.lam, result.objective, result.grad_full, result.hessian_full)
    # The model reads none of the solver's limits: one program for every rtol and budget.
    keyed = {"options": options_without_limits(options)}
    stages = [("tether_model", _tether_model, keyed, lambda: args)]
    for name, function, static, make_args in beside:
        stages.append((name, function, static,
                       lambda model, *_, make_args=make_args: make_args(raw, nodes, tuple(model))))
    model = _programs.compile_chain(stages)[0][0]
    return (raw, nodes) + tuple(model(*args))


def _charted(surface, settings) -> bool:
    """The inner nodes carry their charts (fd2 on an atlas, with or without a box): warm
    starts and the branch test then work in the inner solver's own coordinates, those of
    dx*/dp (static)."""
    return surface.atlas and settings.inner.discretisation.name == "fd2"


def _chart_of(surface, p):
    """The chart index of tether p (encoded u)."""
    return surface.decode(p[0])[0]


def _wrap_in_chart(surface, p, periods):
    """`wrap` of p's plain coordinates in its chart (the chart index stays encoded)."""
    k, u = surface.decode(p[0])
    plain = wrap(jnp.stack([u, p[1]]), periods)
    return jnp.stack([surface.encode(k, plain[0]), plain[1]])


def rechart(surface, p, periods):
    """Tether p (encoded) in the chart the nodes' rule gives its point
    (`Surface.best_charts`), wrapped into [0, period) there; unchanged if it is in that
    chart already. periods: (charts, 2) table, 0 for a non-periodic coordinate."""
    k = _chart_of(surface, p)
    target = jax.lax.stop_gradient(surface.best_charts(surface.position(p[0], p[1])[None])[0])
    cu, cv = surface.to_chart(target[None], p[0][None], p[1][None], keep=False)
    moved = _wrap_in_chart(surface, jnp.concatenate([cu, cv]), periods[target])
    return jnp.where(target == k, p, moved)


# The first tether's chart is found on the host: one small program, where op by op each of
# its ~90 operations would be compiled on its own (2 s in a new process).
_rechart_compiled = _compilation.jit(rechart)


def _box_of(surface, lo, hi, periods, k):
    """The box (lo, hi) of chart k in encoded coordinates and its periods, from (charts, 2)
    tables."""
    shift = jnp.stack([surface.encode(k, 0.0), jnp.asarray(0.0)]) if surface.atlas else 0.0
    return lo[k] + shift, hi[k] + shift, periods[k]


# The outer loop's tolerances and largest trust radius, and the inner solver's limits: only
# traced comparisons read them, so the step program takes them as arguments
# (`settings_without_limits`); the initial radius is read on the host alone.
OUTER_LIMITS = ("outer_rtol", "valley_rtol", "max_radius")


def settings_without_limits(settings: OuterSettings):
    """(the settings a step program is keyed by, the limits it takes as arguments)."""
    outer = {name: np.float64(getattr(settings, name)) for name in OUTER_LIMITS}
    limits = (_solvers.limits(settings.inner.solver), outer)
    keyed = settings._replace(inner=options_without_limits(settings.inner), radius=0.0,
                              **{name: 0.0 for name in OUTER_LIMITS})
    return keyed, limits


def advance_within(scene, lo_table, hi_table, period_table, st, inner, limits, settings: OuterSettings) -> _Loop:
    """`_advance` with the limits of `settings_without_limits` given as traced values."""
    inner_limits, outer_limits = limits
    settings = settings._replace(inner=with_limits(settings.inner, inner_limits), **outer_limits)
    return _advance(scene, lo_table, hi_table, period_table, st, inner, settings)


def _advance(scene, lo_table, hi_table, period_table, st: _Loop, inner, settings: OuterSettings) -> _Loop:
    """The outer loop's step after the inner solve at `st.trial`: acceptance, trust radius,
    convergence test and the next trial with its warm start (one compiled program).
    lo_table, hi_table, period_table: (charts, 2) box of each chart (one row without an
    atlas). `inner` is `_inner`'s output with the inner solution's status code in place of
    its raw dict, and the state's `raw` is None: the caller keeps the accepted solution's
    dict (`_with_accepted_raw`), which as some 30 selects would be a quarter of this
    program's XLA kernels."""
    length = scene.reference.length
    n = settings.inner.nodes
    surface = scene.surface
    charted = _charted(surface, settings)

    def metric_at(p):  # the first form alone: no curvature of the surface is read here
        a_uu, a_uv, a_vv = scene.surface.first_form(p[0], p[1])
        return jnp.array([[a_uu, a_uv], [a_uv, a_vv]])

    def model_step(p, g, h, radius, noise, reach, lo, hi):
        # With an atlas the box is a chart's domain, a guard and no face of the problem.
        active = jnp.zeros((2,), bool) if settings.atlas else _active(p, g, lo, hi)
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
        to_face = to_face & (not settings.atlas)
        s = s * jnp.where(to_face, face, 1.0)
        # A step that crosses a face is projected onto the box (the coordinate that meets
        # it stops there, the other goes on), not shortened along its ray.
        s = jnp.clip(p + s, lo, hi) - p
        predicted = -(g @ s + 0.5 * s @ h @ s)
        return s, predicted, active, gf, hf

    first = st.step == 0
    inner_code, nodes, energy, gradient, hessian, tangent, floor, noise = inner
    finite = jnp.isfinite(energy) & jnp.all(jnp.isfinite(gradient))
    ok = (inner_code == inner_status.CONVERGED) & finite
    hessian = jnp.where(ok, hessian, jnp.nan)
    # Acceptance: the first solve if it converged; later ones by the trust-region ratio.
    s_taken = st.planned  # in the accepted tether's chart (the trial may be held in another)
    # The branch is carried continuously: the trial's inner solution must lie within
    # BRANCH_RATIO of the predicted change dx*/dp s from the warm start (a step along a
    # smooth branch misses it by O(|s|^2); the measured misses are in benchmarks/README.md,
    # tether.py). A jump to another branch of inner minima is rejected like a failed solve.
    pinned = tether_mask(n, 3) == 0
    change = jnp.max(jnp.abs(st.tangent @ s_taken))
    if charted:
        # Compare in the warm start's charts (its nodes' and the tangent's), the solution's
        # nodes carried there and shifted by whole periods next to it.
        start = st.trial_init
        mu, mv = surface.to_chart(surface.decode(start[:, 0])[0], nodes[:, 0], nodes[:, 1], start[:, 0],
                                  start[:, 1], keep=False)
        nodes_there = jnp.stack([mu, mv, nodes[:, 2]], axis=1)
    else:
        nodes_there = nodes
    miss = jnp.max(jnp.where(pinned, 0.0, jnp.abs(nodes_there.reshape(-1) - st.trial_init.reshape(-1))))
    # A fresh check (a solve at the accepted tether from the scene's own start, not a warm
    # start) is another branch by design; it is taken when lower than the accepted solution
    # by more than the outer tolerance, and the loop goes on from it as from a first solve.
    checking = st.checking > 0
    continuous = first | checking | (miss <= BRANCH_RATIO * change + BRANCH_FLOOR) | (not settings.follow_branch)
    ok = ok & continuous
    switch = (st.checking == 1) & ok & (energy < st.energy - (settings.outer_rtol * jnp.abs(st.energy) + st.accuracy))
    restart = first | switch
    predicted = -(st.gradient @ s_taken + 0.5 * s_taken @ st.hessian @ s_taken)
    actual = st.energy - energy
    rounding = ROUNDING * (jnp.abs(st.energy) + floor)
    ratio = actual / jnp.where(jnp.abs(predicted) > 0, predicted, 1.0)
    tiny = (jnp.abs(predicted) <= rounding) & (actual >= -rounding)
    accept = ok & (restart | ~checking & ((ratio > ACCEPT_RATIO) | tiny))
    step_norm = jnp.sqrt(s_taken @ metric_at(st.tether) @ s_taken)
    grow = ok & ~restart & ~checking & (ratio > GROW_RATIO) & (step_norm >= 0.99 * st.radius)
    radius = jnp.where(restart | checking, st.radius,
                       jnp.where(~ok | (ratio < SHRINK_RATIO) & ~tiny, SHRINK_RATIO * step_norm,
                                 jnp.where(grow, jnp.minimum(EXPAND * jnp.maximum(st.radius, step_norm),
                                                             settings.max_radius * length),
                                           st.radius)))

    def pick(new, old):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, old)

    tether, e_acc, g_acc, h_acc, t_acc, nodes_acc, noise_acc = pick(
        (st.trial, energy, gradient, hessian, tangent, nodes, noise),
        (st.tether, st.energy, st.gradient, st.hessian, st.tangent, st.nodes, st.noise))
    lo, hi, periods = _box_of(surface, lo_table, hi_table, period_table, _chart_of(surface, tether))

    # Convergence at the accepted point: Newton decrement on the free coordinates, against
    # a tolerance relative to E* itself, floored at the inner solve's own energy accuracy
    # rtol (|E*| + floor) (below it the decrement is the inner error, not the outer one).
    s, _, active, gf, hf = model_step(tether, g_acc, h_acc, radius, noise_acc, grow, lo, hi)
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
    # A fresh check that found nothing lower ends the loop where it was, with its status.
    kept = checking & ~switch
    status = jnp.where(kept, st.status, status)
    done = done | kept

    # Next trial: the model's step, wrapped; warm start predicted by dx*/dp.
    trial = jnp.clip(tether + s, lo, hi)
    planned = trial - tether
    start = nodes_acc + (t_acc @ planned).reshape(n, 3)
    if charted:
        # Held in the chart its point needs (the step was taken in the accepted one's);
        # node 0 is the tether, the other nodes keep their charts (the solve re-charts them).
        wrapped = _wrap_in_chart(surface, trial, periods)
        if settings.atlas:
            wrapped = rechart(surface, wrapped, period_table)
        start = start.at[0, :2].set(wrapped)
    else:
        wrapped = wrap(trial, periods)
        start = start.at[:, :2].add(wrapped - trial)
    state = _Loop(
        step=st.step + 1, done=done, status=status, radius=radius, trial=wrapped,
        trial_init=start, tether=tether, energy=e_acc, gradient=g_acc, hessian=h_acc,
        tangent=t_acc, raw=None, nodes=nodes_acc, planned=planned,
        path_tether=st.path_tether.at[st.step].set(st.trial),
        path_energy=st.path_energy.at[st.step].set(energy),
        path_accepted=st.path_accepted.at[st.step].set(accept),
        decrement=decrement, active=active, noise=noise_acc, accuracy=accuracy,
        valley=jnp.where(valley, direction, 0.0),
        checking=jnp.zeros_like(st.checking), checked=checking,
        fresh_here=jnp.where(accept, restart, st.fresh_here),
        # E* of a fresh solve at the accepted tether: a check there, or a fresh solve taken.
        fresh_energy=jnp.where(checking & jnp.all(st.trial == st.tether), energy,
                               jnp.where(accept, jnp.where(restart, energy, jnp.nan), st.fresh_energy)),
        switches=st.switches + switch.astype(st.switches.dtype),
        path_fresh=st.path_fresh.at[st.step].set(first | checking),
    )
    # Strong dtypes throughout (a select over Python ints is weakly typed), so the state it
    # returns has the structure it was given and the next call reuses this program.
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=a.dtype), state)


def _step_arguments(scene, lo, hi, periods, state: _Loop, inner, limits):
    """The arguments of the compiled step (`advance_within`) for `state` and the inner
    solve `inner` (raw, nodes, *model): the raw dicts stay on the caller's side."""
    raw, *rest = inner
    return (scene, lo, hi, periods, state._replace(raw=None), (raw["status"], *rest), limits)


def _with_accepted_raw(new: _Loop, old: _Loop, raw) -> _Loop:
    """The compiled step's state `new` with the raw dict of the solution it accepted: the
    inner solve's `raw` if the step took it, else `old`'s."""
    accepted = bool(np.asarray(new.path_accepted)[int(old.step)])
    return new._replace(raw=raw if accepted else old.raw)


def _initial_loop(raw0, p0, x0, scene, settings: OuterSettings) -> _Loop:
    """The outer loop's state before its first step (NumPy), `raw0` the placeholder of
    the inner solution."""
    nan = np.float64(np.nan)
    steps, nodes = settings.max_steps, settings.inner.nodes
    return _Loop(
        step=np.int64(0), done=np.bool_(False), status=np.int64(MAX_STEPS),
        radius=np.float64(settings.radius * float(scene.reference.length)), trial=np.asarray(p0),
        trial_init=np.asarray(x0, dtype=np.float64), tether=np.asarray(p0), energy=nan, gradient=np.full((2,), nan),
        hessian=np.full((2, 2), nan), tangent=np.zeros((3 * nodes, 2)), raw=raw0, nodes=np.full((nodes, 3), nan),
        planned=np.zeros((2,)), path_tether=np.full((steps, 2), nan), path_energy=np.full((steps,), nan),
        path_accepted=np.zeros((steps,), bool), decrement=np.float64(np.inf), active=np.zeros((2,), bool),
        noise=np.float64(0.0), accuracy=np.float64(0.0), valley=np.zeros((2,)), checking=np.int32(0),
        checked=np.bool_(False), fresh_here=np.bool_(False), fresh_energy=nan, switches=np.int64(0),
        path_fresh=np.zeros((steps,), bool),
    )


def _optimize_one(scene, init, lo, hi, periods, settings: OuterSettings, beside=()) -> _Loop:
    """One outer loop, driven from Python: inner solves through the shared stages, the
    outer step through one small compiled program. `beside`: more stages for the first
    model's compile (see `_inner`)."""
    options = settings.inner
    if init is None:  # the same start as `solve` (options.start), so the first inner solve is solve's
        start_options = _stage_options(options)[0]
        (start_program,), _, _ = _programs.compile_chain(
            [("start", problem_and_start, {"options": start_options}, lambda: (scene,))])
        _, x0, _ = start_program(scene)  # solve's own first stage, shared with it
    else:
        x0 = init

    def fresh(p):
        # The scene's own start at tether p: solve's first stage on the moved scene (the
        # geodesic along the heading), or a given init moved by p - p0 (no atlas here).
        if init is None:
            return start_program(eqx.tree_at(lambda s: s.tether, scene, p))[1]
        return jnp.asarray(init).at[:, :2].add(p - scene.tether)

    p0 = scene.tether
    if settings.atlas:  # a tether next to a pole of the surface's own chart starts in another
        p0 = _rechart_compiled(scene.surface, p0, periods)
        x0 = np.array(x0, dtype=float)  # on the host, as above
        x0[0, :2] = np.asarray(p0)
    charted = _charted(scene.surface, settings)
    keyed, limits = settings_without_limits(settings)

    def first_state(raw):
        # The loop's first state on the host (NumPy): op by op in JAX every constant of a new
        # shape would be a small compiled program of its own. Dtypes are those the compiled
        # step returns (strong: float64, int64, int32 `checking`, bool), so its second call
        # reuses it. Only the shapes of the inner solve's `raw` are read.
        raw0 = jax.tree_util.tree_map(lambda a: np.full(a.shape, np.nan, a.dtype)
                                      if jnp.issubdtype(a.dtype, jnp.floating) else np.zeros(a.shape, a.dtype), raw)
        return _initial_loop(raw0, p0, x0, scene, settings)

    # The step program is lowered with the first model and compiled beside it, on the other
    # compile thread (the sphere's first loop: 0.57 s and 1.04 s of XLA, sequential before).
    step_stage = ("tether_advance", advance_within, {"settings": keyed},
                  lambda raw, nodes, model: _step_arguments(scene, lo, hi, periods, first_state(raw),
                                                            (raw, nodes) + model, limits))
    inner = _inner(scene, p0, x0, options, charted, beside=(step_stage, *beside))
    state = jax.device_put(first_state(inner[0]))  # a transfer (jnp.asarray would compile a copy per shape)

    def advance(state, inner):
        args = _step_arguments(scene, lo, hi, periods, state, inner, limits)
        (program,), _, _ = _programs.compile_chain(
            [("tether_advance", advance_within, {"settings": keyed}, lambda: args)])
        return _with_accepted_raw(program(*args), state, inner[0])

    def fresh_round(state):
        """At a claimed minimum: fresh solves (from the scene's own start) at the tether
        itself (fresh_check, unless the accepted solution is fresh already) and at
        `probes` tethers along the rod's equilibrium there (its nodes at arc length j /
        probes, j = 1..probes, moved into the box). Every solve is recorded; the lowest is
        offered last as a candidate, taken if lower than the minimum by more than the outer
        tolerance (E* >= 0, so none is sought below that tolerance)."""
        p = state.tether
        candidates = [p] if settings.fresh_check and not bool(state.fresh_here) else []
        # The probe tethers in NumPy: op by op in JAX each operation would be a small
        # compiled program of its own.
        u, v = np.asarray(state.raw["u"]), np.asarray(state.raw["v"])
        low, high, period = np.asarray(lo[0]), np.asarray(hi[0]), np.asarray(periods[0])
        for j in range(1, settings.probes + 1):
            k = round(j * (options.nodes - 1) / settings.probes)
            q = wrap(np.clip(np.array([u[k], v[k]]), low, high), period, xp=np)
            if not np.all(q == np.asarray(p)):
                candidates.append(jnp.asarray(q))
        candidates = candidates[:settings.max_steps - int(state.step)]
        if not candidates:
            return state
        solved = [(q, x, _inner(scene, q, x, options, charted)) for q in candidates for x in [fresh(q)]]
        energies = [float(out[2]) if int(out[0]["status"]) == inner_status.CONVERGED else math.inf
                    for _, _, out in solved]
        best = int(np.argmin(energies))
        for code, (q, x, out) in [(2, c) for i, c in enumerate(solved) if i != best] + [(1, solved[best])]:
            # `checking` int32, as the compiled step returns it (else the step compiles again)
            state = state._replace(done=jnp.asarray(False), checking=jnp.asarray(code, jnp.int32), trial=q,
                                   trial_init=x, planned=jnp.zeros((2,)))
            state = advance(state, out)
        return state

    def can_probe(state):
        fresh_work = settings.probes > 0 or (settings.fresh_check and not bool(state.fresh_here))
        energy, accuracy = float(state.energy), float(state.accuracy)
        # accuracy = rtol (|E*| + floor), floor = 1e-4 of the energy scale (`Problem.energy_floor`):
        # below it the rod is nearly stress-free, where branches of inner minima come close.
        nearly_stress_free = energy <= accuracy / settings.inner.rtol - abs(energy)
        return (fresh_work and int(state.status) in MINIMA and int(state.step) < settings.max_steps
                and energy * (1 - settings.outer_rtol) > accuracy
                and (nearly_stress_free or not settings.only_stress_free))

    state = advance(state, inner)
    while True:
        if bool(state.done):
            if not can_probe(state):
                return state
            before = int(state.switches)
            state = fresh_round(state)
            if int(state.switches) == before:
                return state  # nothing lower: the minimum stands, with its status
            if bool(state.done):
                continue  # taken and converged at once: a fresh round around it
        inner = _inner(scene, state.trial, state.trial_init, options, charted)
        state = advance(state, inner)


def _optimize_many(scene, headings, init, lo, hi, periods, settings):
    """The outer loop from each heading in turn, results stacked along a leading axis."""
    # With an atlas the result reports the loops' ends in the surface's own chart. A loop
    # that holds its tether there throughout needs no program for it
    # (`_atlas.ends_in_primary_on_host`); one whose first tether is held in another chart
    # (next to a pole) compiles it beside the first loop's model and step (`_inner`). A loop
    # that reaches another chart only later compiles it at its end.
    ends = ()
    if settings.atlas and _atlas.charts_on_host(scene.surface, _rechart_compiled(scene.surface, scene.tether,
                                                                                  periods)[0]) != 0:
        ends = (_atlas.loop_ends_stage(scene.surface, len(headings), settings.max_steps),)
    states = [_optimize_one(eqx.tree_at(lambda s: s.heading, scene, heading), init, lo, hi, periods, settings,
                            beside=ends if k == 0 else ())
              for k, heading in enumerate(headings)]
    # Stacked on the host: op by op in JAX every leaf's shape would compile a program of its
    # own, here and in the result's indexing (about 60 small programs, 1 s of a first call).
    return jax.tree_util.tree_map(lambda *leaves: np.stack([np.asarray(leaf) for leaf in leaves]), *states)
