"""L-BFGS through optax (the design's method), re-preconditioned with the exact Hessian
when it stalls, and certified like Newton at the end.

The energy's Hessian is a fourth-order difference operator, condition number ~N^4: plain
L-BFGS needs tens of thousands of iterations on 64 nodes. By default L-BFGS therefore runs
in preconditioned variables z = L^T (x - a), with H(a) + mu D = L L^T the damped Cholesky
factor of the exact Hessian at an anchor a (`_newton.damped_factor`). In z the problem is
well conditioned near a, and the first L-BFGS step is the Newton step. Far from a the
factor goes stale: a solve that starts far from its minimum, or on a strongly curved
surface, then crawled (thousands of iterations on the saddle helix and on the user
ellipsoid of issue 18), and at a saddle start, where the gradient is small, the factor's
test was met at the saddle. So a solve is a sequence of cycles, each one

* a *refresh* at the current point x: value, gradient and exact Hessian, its damped
  factor, the Newton decrement delta^2 = g^T (L L^T)^-1 g. With the factor made at x,
  delta^2 / 2 <= rtol (|E| + energy_floor) with H positive definite is Newton's own test,
  so convergence is only declared here, by the test the certificate repeats. Where the
  decrement is small but H is indefinite (a saddle), a step along the direction of most
  negative curvature leaves it, as Newton's escape does. For inextensible rods the
  augmented-Lagrangian multipliers are updated here when the inner problem has met its
  (tighter) test but the constraint has not.
* L-BFGS iterations with a fresh memory in the variables of that factor (the anchor is
  x), until |g_z|^2 / 2 is below the inner tolerance (a fraction of rtol: the refresh then
  confirms), or the window test finds it stalled: |g_z|^2 / 2 has not fallen by
  STALL_FACTOR over the last WINDOW iterations, so the factor is stale.

Every solve ends on a refresh at its final point, so the certificate (the decrement, the
smallest eigenvalue of the scaled Hessian, the gradient and Hessian with the tether free
for the outer loop) comes from that one Hessian. A cycle that lowers nothing stops the
solve as stalled. `max_iterations` bounds the L-BFGS iterations and, separately, the
refreshes.

Without preconditioning (`precondition=False`) one cycle runs plain optax L-BFGS on x until
|grad E|_inf <= gtol (cycles only for multiplier updates); the final refresh certifies.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _checks, _status
from ._newton import (
    ARMIJO,
    ESCAPE_ITERATIONS,
    PD_SHIFT,
    MinimiseResult,
    damped_factor,
    leftmost_direction,
    scaling,
    strong_types,
)

DEBUG = False
# A short window refreshes a stale factor sooner; 5 took the fewest L-BFGS iterations of
# the windows tried (benchmarks/README.md, design choices; benchmarks/lbfgs.py).
WINDOW = 5  # iterations over which |g_z|^2 must fall by STALL_FACTOR, else refresh
STALL_FACTOR = 1e-1
INNER_FRACTION = 1e-1  # inner tolerance / rtol (extensible): the refresh then usually confirms
CONSTRAINED_INNER_FRACTION = 1e-6  # the multiplier estimate lam + rho c is only as good as the inner solve
ESCAPE_HALVINGS = 30


class LBFGS(eqx.Module):
    """This module's L-BFGS with its options, checked once here.

    rtol, ctol: as Newton's (the final refresh applies Newton's test); gtol: plain L-BFGS
    (precondition=False) stops its cycle when |grad E|_inf <= gtol; memory: optax's history
    length; precondition: work in the variables of the exact Hessian's factor (see above);
    max_steps: budget of L-BFGS iterations and, separately, of refreshes; linear_solver:
    "auto", "banded" or "dense" for the refreshes' factorisations.
    """

    rtol: float = eqx.field(static=True)
    ctol: float = eqx.field(static=True)
    gtol: float = eqx.field(static=True)
    memory: int = eqx.field(static=True)
    precondition: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    linear_solver: str = eqx.field(static=True)
    name: ClassVar[str] = "lbfgs"

    def __init__(self, rtol=1e-12, ctol=1e-10, gtol=1e-9, memory=10, precondition=True, max_steps=20000,
                 linear_solver="auto"):
        self.rtol = _checks.positive_float("rtol", rtol)
        self.ctol = _checks.positive_float("ctol", ctol)
        self.gtol = _checks.positive_float("gtol", gtol)
        self.memory = _checks.positive_int("memory", memory)
        self.precondition = _checks.boolean("precondition", precondition)
        self.max_steps = _checks.positive_int("max_iterations", max_steps)
        self.linear_solver = _checks.one_of("linear_solver", linear_solver, _checks.LINEAR_SOLVERS)

    # optax mixes int32 and int64 counters internally; allow that under strict promotion.
    def init(self, objective, x0, lam0):
        with jax.numpy_dtype_promotion("standard"):
            return lbfgs_init(objective, x0, lam0, self)

    def step(self, objective, state):
        with jax.numpy_dtype_promotion("standard"):
            return strong_types(lbfgs_cycle(objective, state, self))

    def done(self, state):
        return state.done

    def result(self, objective, state):
        with jax.numpy_dtype_promotion("standard"):
            return lbfgs_result(objective, state)


class LbfgsState(NamedTuple):
    """A solve's state between cycles (`lbfgs_init`, `lbfgs_cycle` until `done`,
    `lbfgs_result`); inside a cycle, the L-BFGS iterations update z and opt_state."""

    anchor: jax.Array  # x where z = 0 (the factor's point, or a saddle escape from it)
    factor: object  # damped Cholesky factor of the Hessian at the last refresh
    z: jax.Array
    lam: jax.Array
    opt_state: object
    iteration: jax.Array  # L-BFGS iterations, every cycle
    refreshes: jax.Array  # exact Hessians factored
    cycle_value: jax.Array  # objective at the cycle's first L-BFGS evaluation
    cycle_steps: jax.Array  # L-BFGS iterations in the current cycle
    window_start: jax.Array  # iteration where the stall window began
    window_measure: jax.Array  # |g_z|^2 / 2 there
    cycle_over: jax.Array
    nonfinite: jax.Array  # an L-BFGS evaluation was not finite
    done: jax.Array
    status: jax.Array
    # What the last refresh evaluated at its point (the final point once done).
    f: jax.Array
    g: jax.Array
    decrement_sq: jax.Array
    pd: jax.Array
    hessian: object
    g_full: jax.Array
    hessian_full: object


def _optax_lbfgs(lbfgs):
    import optax  # here, not at the top: a Newton solve does not pay its import (0.1 s)

    # In the preconditioned variables the identity is already the right initial inverse
    # Hessian (the first step is Newton's); optax's rescaling of it by s^T y / y^T y costs
    # iterations there (benchmarks/README.md, design choices). Plain L-BFGS needs it.
    return optax.lbfgs(memory_size=lbfgs.memory, scale_init_precond=not lbfgs.precondition,
                       linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=40))


def _to_x(objective, state, z, lbfgs):
    if lbfgs.precondition:
        return state.anchor + state.factor.solve_upper(z * objective.mask) * objective.mask
    return state.anchor + z * objective.mask


def _inner_tolerance(objective, lbfgs, value):
    fraction = CONSTRAINED_INNER_FRACTION if objective.constrained else INNER_FRACTION
    return fraction * lbfgs.rtol * (jnp.abs(value) + objective.problem.energy_floor)


def lbfgs_init(objective, x0, lam0, lbfgs: LBFGS) -> LbfgsState:
    hessian = objective.hessian_placeholder()
    factor = jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(lambda h: h.cholesky()[0], hessian))
    z0 = jnp.zeros_like(x0)
    zero, false = jnp.asarray(0), jnp.asarray(False)
    return strong_types(LbfgsState(
        anchor=x0, factor=factor, z=z0, lam=lam0, opt_state=_optax_lbfgs(lbfgs).init(z0), iteration=zero,
        refreshes=zero, cycle_value=jnp.asarray(jnp.inf), cycle_steps=zero, window_start=zero,
        window_measure=jnp.asarray(jnp.inf), cycle_over=false, nonfinite=false, done=false,
        status=jnp.asarray(_status.RUNNING), f=jnp.asarray(0.0), g=z0, decrement_sq=jnp.asarray(0.0),
        pd=false, hessian=hessian, g_full=z0, hessian_full=hessian))


def _refresh(objective, state: LbfgsState, lbfgs: LBFGS) -> LbfgsState:
    """The exact Hessian at the current point: stop (converged, or why not), or update the
    multipliers, or escape a saddle; then a fresh L-BFGS memory anchored there."""
    mask = objective.mask
    energy_floor = objective.problem.energy_floor
    x = state.anchor  # the cycle before moved it to its last iterate
    (f, g_full), hessian_full = objective.derivatives(x, state.lam)
    g, hessian = g_full * mask, hessian_full.pinned(mask)
    finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(g))
    scale = scaling(hessian)
    factor, pd, _ = damped_factor(hessian, scale)
    decrement_sq = g @ factor.solve(g)
    if lbfgs.precondition:
        small = 0.5 * decrement_sq <= lbfgs.rtol * (jnp.abs(f) + energy_floor)
        inner_small = 0.5 * decrement_sq <= _inner_tolerance(objective, lbfgs, f)
    else:
        small = inner_small = jnp.max(jnp.abs(g)) <= lbfgs.gtol
    if objective.constrained:
        c, _ = objective.constraint(x)
        constraint_ok = jnp.max(jnp.abs(c)) <= lbfgs.ctol
        lam_next = state.lam + objective.rho * c  # Objective.multiplier_update, from this c
    else:
        constraint_ok = jnp.asarray(True)
        lam_next = state.lam
    # Plain L-BFGS leaves the positive-definiteness to the certificate, as before.
    converged = (pd | (not lbfgs.precondition)) & small & constraint_ok
    # A cycle that took steps but lowered nothing: the line search has no way down.
    stalled = (state.cycle_steps > 0) & ~(f < state.cycle_value) & ~converged
    out_of_budget = (state.iteration >= lbfgs.max_steps) | (state.refreshes >= lbfgs.max_steps)
    trapped = lbfgs.precondition & ~pd & inner_small  # at (or near) a saddle
    update = objective.constrained & (pd | (not lbfgs.precondition)) & inner_small & ~constraint_ok

    # Leave a saddle along the direction of most negative curvature, downhill, with the
    # length whose quadratic model would release the energy at stake, halved until the
    # objective falls (Newton's escape, without its trust radius).
    lam = state.lam

    def escape():
        direction, curvature = leftmost_direction(factor, hessian, scale, mask, ESCAPE_ITERATIONS)
        direction = jnp.where(g @ direction > 0, -direction, direction)
        size = jnp.sqrt(2.0 * (jnp.abs(f) + energy_floor) / jnp.maximum(-curvature, 1e-300))

        def accept(t):
            f_new = objective.merit(x + t * direction, lam)
            return jnp.isfinite(f_new) & (f_new - f <= ARMIJO * 0.5 * t**2 * jnp.minimum(curvature, 0.0))

        def body(carry):
            t, k, _ = carry
            t = jnp.where(k == 0, size, 0.5 * t)
            return t, k + 1, accept(t)

        # Started as done where no escape is needed: under vmap the cond below runs this
        # branch for every element, and the loop then runs only for the trapped ones.
        t, _, ok = jax.lax.while_loop(lambda carry: ~carry[2] & (carry[1] < ESCAPE_HALVINGS), body,
                                      (size, jnp.asarray(0), ~needed))
        ok = ok & needed & (curvature < -PD_SHIFT)
        return jnp.where(ok, x + t * direction, x), ok

    stop_now = converged | ~finite | state.nonfinite | out_of_budget | stalled
    needed = trapped & ~stop_now
    anchor, escaped = jax.lax.cond(needed, escape, lambda: (x, jnp.asarray(False)))
    escape_failed = trapped & ~stop_now & ~escaped
    stop = stop_now | escape_failed
    status = jnp.select(
        [converged, ~finite | state.nonfinite, out_of_budget, stalled | escape_failed],
        [_status.CONVERGED, _status.NONFINITE, _status.MAX_ITERATIONS, _status.STALLED], _status.RUNNING)
    if DEBUG:
        jax.debug.print("refresh {r} it {i} f {f:.10e} dec2 {d:.3e} pd {p} trapped {t} escaped {e} update {u}",
                        r=state.refreshes, i=state.iteration, f=f, d=decrement_sq, p=pd, t=trapped, e=escaped,
                        u=update)
    z0 = jnp.zeros_like(state.z)
    return state._replace(
        anchor=jnp.where(stop, x, anchor), factor=factor, z=z0,
        lam=jnp.where(update & ~stop, lam_next, state.lam),
        opt_state=_optax_lbfgs(lbfgs).init(z0), refreshes=state.refreshes + 1,
        cycle_value=jnp.asarray(jnp.inf), cycle_steps=jnp.asarray(0), window_start=state.iteration,
        window_measure=jnp.asarray(jnp.inf), cycle_over=stop, done=stop, status=status,
        f=f, g=g, decrement_sq=jnp.where(pd, decrement_sq, jnp.inf), pd=pd, hessian=hessian,
        g_full=g_full, hessian_full=hessian_full)


def _iterate(objective, state: LbfgsState, lbfgs: LBFGS) -> LbfgsState:
    """One L-BFGS iteration in the variables of the current factor (or the end of the cycle)."""
    import optax

    optimiser = _optax_lbfgs(lbfgs)
    fun = lambda z: objective.value(_to_x(objective, state, z, lbfgs), state.lam)  # noqa: E731
    value, grad_z = optax.value_and_grad_from_state(fun)(state.z, state=state.opt_state)
    finite = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad_z))
    if lbfgs.precondition:
        measure = 0.5 * grad_z @ grad_z
        inner_done = measure <= _inner_tolerance(objective, lbfgs, value)
        # The stall window: after WINDOW iterations the measure must have fallen by
        # STALL_FACTOR since the window began, else the factor is stale.
        window_full = state.iteration - state.window_start >= WINDOW
        stale = window_full & (measure > STALL_FACTOR * state.window_measure)
    else:
        measure = jnp.max(jnp.abs(grad_z))
        inner_done = measure <= lbfgs.gtol
        window_full = stale = jnp.asarray(False)
    out_of_budget = state.iteration >= lbfgs.max_steps
    over = inner_done | ~finite | out_of_budget | stale

    updates, opt_state = optimiser.update(grad_z, state.opt_state, state.z, value=value, grad=grad_z, value_fn=fun)
    z_next = optax.apply_updates(state.z, updates)
    first = state.cycle_steps == 0
    new_window = first | window_full
    if DEBUG:
        jax.debug.print("  it {i} f {f:.10e} m {m:.3e} over {o}", i=state.iteration, f=value, m=measure, o=over)
    return state._replace(
        z=jnp.where(over, state.z, z_next),
        opt_state=jax.tree_util.tree_map(lambda new, old: jnp.where(over, old, new), opt_state, state.opt_state),
        iteration=state.iteration + jnp.where(over, 0, 1),
        cycle_value=jnp.where(first, value, state.cycle_value),
        cycle_steps=state.cycle_steps + jnp.where(over, 0, 1),
        window_start=jnp.where(new_window, state.iteration, state.window_start),
        window_measure=jnp.where(new_window, measure, state.window_measure),
        cycle_over=over,
        nonfinite=~finite,
    )


def lbfgs_cycle(objective, state: LbfgsState, lbfgs: LBFGS) -> LbfgsState:
    """A refresh, then L-BFGS iterations until the cycle is over."""
    state = _refresh(objective, state, lbfgs)
    state = jax.lax.while_loop(lambda s: ~s.cycle_over, lambda s: _iterate(objective, s, lbfgs), state)
    # The next refresh is made at the last iterate: anchor it there.
    x = jnp.where(state.done, state.anchor, _to_x(objective, state, state.z, lbfgs))
    return state._replace(anchor=x, z=jnp.zeros_like(state.z))


def lbfgs_result(objective, state: LbfgsState) -> MinimiseResult:
    """The finished solve, certified from the last refresh (made at the returned point)."""
    _, min_eigenvalue = leftmost_direction(state.factor, state.hessian, scaling(state.hessian), objective.mask)
    return MinimiseResult(
        x=state.anchor, lam=state.lam, iterations=state.iteration, status=state.status, objective=state.f,
        grad=state.g, decrement_sq=state.decrement_sq, min_eigenvalue=min_eigenvalue,
        positive_definite=state.pd, grad_full=state.g_full, hessian_full=state.hessian_full)
