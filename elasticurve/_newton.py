"""Newton's method with an exact (banded or dense) Hessian, line search and saddle escape.

Each iteration factors H + mu_pd D, with D = |diag H| (Jacobi scaling) and the tiny shift
mu_pd = PD_SHIFT. Success means the diagonally scaled Hessian D^-1/2 H D^-1/2 has no
eigenvalue below -PD_SHIFT: the step is the Newton step. Failure means negative
curvature: the shift grows tenfold until the factorisation succeeds (a modified-Cholesky
step) and a direction of negative curvature, found by inverse iteration with that factor,
is added to the step. Without it a symmetric start would stay on its saddle for ever:
there the gradient vanishes and every damped Newton step is zero. (INDEFINITE_SHIFT =
"mass", not the default, shifts by a multiple of -lambda_min of the pencil (H, M) with
the lumped mass M instead, continuous in the iterate and the same at every node count:
`_indefinite_mass_step`.)
A backtracking line search on the quadratic model makes every accepted step decrease the
objective.

Convergence is judged by the Newton decrement, delta^2 = g^T H^-1 g, i.e. the gradient
measured in the inverse-Hessian norm: delta^2 / 2 predicts E - E*, it is invariant to the
choice of surface coordinates and to scaling of the unknowns, and one tolerance means the
same for every node count. An iterate is accepted as the answer when H is positive
definite to PD_SHIFT and delta^2 / 2 <= rtol (|E| + energy_floor). For inextensible rods
the multipliers are updated each time the inner problem meets that test, until
max |Lam^2 - 1| <= ctol.

Every iteration evaluates value, gradient and Hessian once, at the current iterate, and
the loop stops *at* an evaluated iterate, so the reported gradient, decrement and
certificate always belong to the returned point.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _status
from . import _discretisation as disc_mod

# Smallest relative shift of the Jacobi-scaled Hessian. Zero modes (symmetries of the
# surface, such as rotating a curve about the tether on a sphere) sit at rounding level,
# ~1e-15, below it; the weakest physical mode of a fourth-order operator on N nodes is
# ~N^-4 relative (6e-8 at N = 64, 1e-12 at N = 1024), above it up to N ~ 1000.
PD_SHIFT = 1e-13
INVERSE_ITERATIONS = 12  # for the certificate, once per solve
ESCAPE_ITERATIONS = 8  # for the escape direction, in the loop: the factor's shift is within
# ten times -lambda_min, so a few steps already point along the unstable mode; under vmap
# every branch of the loop runs for every element, so this count is paid each iteration.
# Fewer than 6 left a long rod stalled near a saddle (benchmarks/README.md, design choices).
MAX_HALVINGS = 40
ARMIJO = 1e-4
MAX_FAILURES = 3
DEBUG = False
RETRACT = True
# The indefinite phase's shift: "jacobi", the search's power of ten of D = |diag H|, or
# "mass", SHIFT_FACTOR (-lambda_min) of the pencil (H, M), M the lumped mass (continuous in
# the iterate and the same at every node count; `_indefinite_mass_step`). "mass" keeps
# issue 15's torus study on one branch with fd2 and the spline, but changes the path of 6
# tests' solves through indefinite regions (benchmarks/README.md), so it is not the default.
INDEFINITE_SHIFT = "jacobi"
SHIFT_GUESS = 8  # the shift search's first guess of k in a solve (later: the last k found)
SHIFT_FACTOR = 2.0  # the shifted Hessian's smallest eigenvalue is then |lambda_min|
SHIFT_ROUNDS = 3


class MinimiseResult(NamedTuple):
    x: jax.Array
    lam: jax.Array
    iterations: jax.Array
    status: jax.Array
    objective: jax.Array
    grad: jax.Array
    decrement_sq: jax.Array  # g^T H^-1 g at x
    min_eigenvalue: jax.Array  # of D^-1/2 H D^-1/2 at x
    positive_definite: jax.Array
    grad_full: object = None  # gradient at x with the tether's u_0, v_0 free (the outer loop's)
    hessian_full: object = None  # Hessian at x with the tether free


def scaling(hessian):
    d = jnp.abs(hessian.diagonal())
    return jnp.maximum(d, 1e-30 * jnp.max(d) + 1e-300)


def fixed_start(size):
    """Inverse iteration's default first vector: a fixed oscillation over the unknowns' index."""
    return jnp.sin(jnp.arange(size, dtype=float) * 1.234567 + 0.5)


def leftmost_direction(factor, hessian, scale, mask, iterations=INVERSE_ITERATIONS, start=None):
    """Inverse iteration with the factor of H + mu D: the direction of most negative
    curvature of the pencil (H, D), normalised in the D-norm, and its Rayleigh quotient.
    `start`: the first vector (default `fixed_start`)."""
    if start is None:
        start = fixed_start(scale.shape[0])
    # `iterations` may be traced (the Newton step picks the count per iteration).
    y = jax.lax.fori_loop(0, iterations, lambda _, y: _d_normalised(factor.solve(scale * y) * mask, scale),
                          _first_vector(start, scale, mask))
    return y, y @ hessian.matvec(y)


def _d_normalised(y, scale):
    """y / |y|_D: inverse iteration's vectors are normalised in the D-norm."""
    return y / jnp.sqrt(jnp.sum(scale * y * y))


def _first_vector(start, scale, mask):
    """Inverse iteration's first vector: `start` masked, D-normalised. (Written with y**2,
    not `_d_normalised`'s y * y: XLA fuses the two differently, and the solves' rounding,
    which a zero-energy rod's rotation orbit shows, is kept as it was.)"""
    start = start * mask
    return start / jnp.sqrt(jnp.sum(scale * start**2))


def step_and_leftmost(factor, hessian, g, scale, mask, iterations_after):
    """The step -factor^-1 g, then `iterations_after(step)` (traced) inverse iterations with
    the same factor (`leftmost_direction`'s, from its start): (step, direction, its
    curvature y^T H y). One solve in one loop body serves both, so the block solve is
    compiled once per Newton iteration instead of twice (some 14 XLA kernels; the
    arithmetic is that of the two separate solves). With no inverse iteration the
    direction is leftmost_direction's start and its curvature is still computed."""
    def body(carry):
        i, count, step, y = carry
        first = i == 0
        z = factor.solve(jnp.where(first, g, scale * y))
        count = jnp.where(first, 1 + iterations_after(-z), count)
        return i + 1, count, jnp.where(first, -z, step), jnp.where(first, y, _d_normalised(z * mask, scale))

    y0 = _first_vector(fixed_start(scale.shape[0]), scale, mask)
    _, _, step, y = jax.lax.while_loop(lambda carry: carry[0] < carry[1], body,
                                       (jnp.asarray(0), jnp.asarray(1), jnp.zeros_like(g), y0))
    return step, y, y @ hessian.matvec(y)


def damped_factor(hessian, scale, mass=None, start=PD_SHIFT, growth=10.0):
    """Factor H + shift D with the smallest shift in start * growth^k, k = 0, 1, ..., that
    succeeds. Returns (factor, positive definite at `start`?, shift).

    With a `mass` M, the first attempt is still H + start D (the test of positive
    definiteness) and the later ones are H + mu M, mu = start max(D / M) growth^k (each at
    least the first attempt's diagonal everywhere); the shift returned is then mu.

    The smallest working shift exceeds -lambda_min by at most a factor of `growth`, which
    keeps inverse iteration with this factor sharply focused on the leftmost eigenvector.
    One Cholesky in one loop body, so the factorisation is compiled once. (Newton's loop
    runs the same search from a guess, `warm_damped_factor`.)"""

    def cond(carry):
        _, ok, shift, _ = carry
        return ~ok & (shift < 1e30)

    def body(carry):
        _, _, shift, attempt = carry
        if mass is None:
            shift = jnp.where(attempt == 0, start, growth * shift)
            diagonal = shift * scale
        else:
            base = start * jnp.max(scale / mass)
            shift = jnp.where(attempt == 0, start, jnp.where(attempt == 1, base, shift) * growth)
            diagonal = jnp.where(attempt == 0, start * scale, shift * mass)
        factor, ok = hessian.add_diagonal(diagonal).cholesky()
        return factor, ok, shift, attempt + 1

    factor0 = _identity_factor(hessian)
    factor, _, shift, attempts = jax.lax.while_loop(
        cond, body, (factor0, jnp.asarray(False), jnp.asarray(0.0), jnp.asarray(0)))
    return factor, attempts == 1, shift


def shift_ladder(start=PD_SHIFT, growth=10.0):
    """The shifts `damped_factor`'s search tries, start growth^k, multiplied up as it does
    (the same float64 products), up to the first >= 1e30, where it gives up."""
    shifts = [float(start)]
    while shifts[-1] < 1e30:
        shifts.append(float(np.float64(growth) * np.float64(shifts[-1])))
    return np.array(shifts)


def warm_damped_factor(hessian, scale, guess, start=PD_SHIFT, growth=10.0):
    """`damped_factor`'s answer (the smallest k of the ladder whose factor succeeds), found
    from a guess: k = 0 first (positive definite: one attempt), then k = guess, then one
    step at a time down while the factor succeeds, or up while it fails. Success grows
    with the shift (H + s D, D > 0), so this is the k of the search from 0, with the very
    factor (the same diagonal, the same Cholesky). Under vmap the loop runs as many
    attempts as the batch's slowest slot: from the last iteration's k (NewtonState.
    shift_index) that is about 3, where the search from 0 takes k + 1 (up to 12 or more).
    Returns (factor, positive definite?, shift, k)."""
    ladder = jnp.asarray(shift_ladder(start, growth))
    top = ladder.shape[0] - 1

    def cond(carry):
        _, lo, hi, _ = carry
        return (hi > lo + 1) & (lo < top)

    def body(carry):
        factor, lo, hi, k = carry
        new, ok = hessian.add_diagonal(ladder[k] * scale).cholesky()
        # Keep the lowest success; before any, the last attempt (the search's answer when
        # every shift fails).
        keep = ok | (hi > top)
        factor = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), new, factor)
        lo, hi = jnp.where(ok, lo, k), jnp.where(ok, k, hi)
        after = jnp.where(k == 0, jnp.clip(guess, 1, top), jnp.where(ok, k - 1, k + 1))
        return factor, lo, hi, after

    factor, lo, hi, _ = jax.lax.while_loop(
        cond, body, (_identity_factor(hessian), jnp.asarray(-1), jnp.asarray(top + 1), jnp.asarray(0)))
    k = jnp.minimum(hi, top)
    return factor, hi == 0, ladder[k], k


def smooth_start(objective):
    """(size,) inverse iteration's first vector: smooth functions of each node's position
    along the rod (unit length), one per component, so the iterates it produces are the same
    curves at every node count."""
    s = disc_mod.node_unit_positions(objective.problem.discretisation, objective.problem.nodes)
    c = np.arange(objective.components)
    return jnp.asarray((np.sin(2.1 * s[:, None] + 0.7 + 1.3 * c[None, :])
                        + 0.5 * np.sin(5.3 * s[:, None] + 0.3 * c[None, :])).reshape(-1))


def lumped_mass(objective):
    """(size,) the share of the rod's unit length each unknown stands for
    (`_discretisation.node_weights`, repeated over its components): the indefinite phase's
    shift is a multiple of this, the same continuous measure at every node count."""
    weights = disc_mod.node_weights(objective.problem.discretisation, objective.problem.nodes)
    return jnp.asarray(np.repeat(weights, objective.components))


def strong_types(state):
    """`state` with no weakly typed leaf. A literal (jnp.asarray(0.0)) is weakly typed and
    an iteration's arithmetic is not, so a state from `init` and one from `step` would be
    two input types: whoever steps a solve under their own `jit` (a paused solve, a test)
    would compile each step program twice. The conversions vanish in XLA."""
    return jax.tree_util.tree_map(lambda leaf: jax.lax.convert_element_type(leaf, leaf.dtype), state)


def _zeros_like_shapes(tree):
    """Placeholders for loop carries (the loops overwrite them before use)."""
    return jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), tree)


def _identity_factor(hessian):
    """A factor-shaped placeholder for the shift search."""
    return _zeros_like_shapes(jax.eval_shape(lambda h: h.cholesky()[0], hessian))


def certificate(hessian, g, mask):
    """(positive definite?, decrement^2, smallest eigenvalue of the scaled Hessian)."""
    scale = scaling(hessian)
    factor, pd, _ = damped_factor(hessian, scale)
    _, min_eigenvalue = leftmost_direction(factor, hessian, scale, mask)
    decrement_sq = g @ factor.solve(g)
    return pd, jnp.where(pd, decrement_sq, jnp.inf), min_eigenvalue


class NewtonState(NamedTuple):
    """Everything one Newton iteration hands the next: a solve is `newton_init`, then
    `newton_step` until `done`, then `newton_result`. Whoever holds a state can pause,
    resume or batch the solve; a continuation from a state takes exactly the steps the
    uninterrupted solve would have taken."""

    x: jax.Array
    lam: jax.Array
    iteration: jax.Array
    failures: jax.Array
    just_updated: jax.Array  # the multipliers changed in the previous iteration
    escape_size: jax.Array  # trust radius for the negative-curvature direction (0: unset)
    shift_index: jax.Array  # the shift search's k in the last indefinite iteration (its guess)
    done: jax.Array
    status: jax.Array
    # What was evaluated at x in the iteration that stopped (placeholders before that).
    f: jax.Array
    g: jax.Array
    decrement_sq: jax.Array
    pd: jax.Array
    min_eigenvalue: jax.Array  # of D^-1/2 H D^-1/2 at x, the certificate's (set on stopping)
    g_full: jax.Array  # gradient and Hessian at x with the tether free (for the outer loop)
    hessian_full: object


class Newton(eqx.Module):
    """Newton's method of this module with its options, checked once here.

    rtol: converged when the predicted energy error delta^2 / 2 <= rtol (|E| + energy floor);
    ctol: inextensible rods, max |Lam^2 - 1| <= ctol; max_steps: iteration budget;
    linear_solver: "auto", "banded" (block-tridiagonal Cholesky) or "dense".
    The options are static fields. Every compiled program (the solve's stages, the sweep's
    and the tether loop's programs) takes rtol, ctol and max_steps as values
    (`_solvers.LIMITS`), so they are not part of the programs' keys.
    """

    rtol: float = eqx.field(static=True)
    ctol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    linear_solver: str = eqx.field(static=True)
    name: ClassVar[str] = "newton"

    def __init__(self, rtol=1e-12, ctol=1e-10, max_steps=200, linear_solver="auto"):
        self.rtol = _checks.positive_float("rtol", rtol)
        self.ctol = _checks.positive_float("ctol", ctol)
        self.max_steps = _checks.positive_int("max_iterations", max_steps)
        self.linear_solver = _checks.one_of("linear_solver", linear_solver, _checks.LINEAR_SOLVERS)

    def init(self, objective, x0, lam0):
        return newton_init(objective, x0, lam0)

    def step(self, objective, state):
        return strong_types(newton_step(objective, state, self))

    def done(self, state):
        return state.done

    def result(self, objective, state):
        return newton_result(objective, state)


def _indefinite_mass_step(mask, start, hessian, g, scale, mass, factor, pd, stop, shift, step):
    """INDEFINITE_SHIFT = "mass": (step, leftmost direction, its curvature in the pencil
    (H, M), the same in (H, D)).

    In the iteration that stops, the certificate's smallest eigenvalue, by inverse
    iteration with the factor it stopped with (the pencil (H, D) when positive definite,
    else (H, M)). When H is indefinite the step is -(H + mu M)^-1 g with mu =
    SHIFT_FACTOR (-lambda_min) of the pencil (H, M), a continuous function of the iterate
    and the same curve at every node count (a power of ten of the search is neither): with
    it the torus study of issue 15 stays on one branch. SHIFT_ROUNDS rounds of a factor
    and inverse iteration with it, each round's shift from the last round's Rayleigh
    quotient, the first from the search's power of ten (a shift below a tenth of it fails:
    the search tried it). The inverse iterations start from `start` (`smooth_start`:
    smooth functions of the node positions, the same curves at every node count)."""
    direction, curvature = jax.lax.cond(
        stop,
        lambda: leftmost_direction(factor, hessian, jnp.where(pd, scale, mass), mask, INVERSE_ITERATIONS,
                                   start),
        lambda: (jnp.zeros_like(g), jnp.asarray(0.0)))

    def indefinite():
        def one_round(carry, _):
            mu, y, _, _ = carry
            shifted, _, _ = damped_factor(hessian, mass, start=mu, growth=2.0)
            y, q = leftmost_direction(shifted, hessian, mass, mask, ESCAPE_ITERATIONS, y)
            return (jnp.maximum(SHIFT_FACTOR * -q, 0.1 * shift), y, q, -shifted.solve(g)), None

        (_, y, q, shifted_step), _ = jax.lax.scan(one_round, (shift, start, jnp.asarray(0.0), step), None,
                                                  length=SHIFT_ROUNDS)
        return shifted_step, y, q

    step, direction, curvature = jax.lax.cond(~pd & ~stop, indefinite, lambda: (step, direction, curvature))
    scaled = jnp.where(pd, curvature, curvature / jnp.maximum(direction @ (scale * direction), 1e-300))
    return step, direction, curvature, scaled


def newton_step(objective, state: NewtonState, solver: Newton) -> NewtonState:
    """One Newton iteration from `state`: evaluate, test, step (or stop at x)."""
    max_iterations, rtol, ctol = solver.max_steps, solver.rtol, solver.ctol
    energy_floor = objective.problem.energy_floor
    x, lam = state.x, state.lam
    (f, g_full), hessian_full = objective.derivatives(x, lam)
    # The tether pinned (and, with Objective.holds_heading, the heading held): the step's unknowns.
    g, hessian, mask = objective.step_space(g_full, hessian_full)
    finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(g))
    scale = scaling(hessian)
    if INDEFINITE_SHIFT == "mass":
        mass = lumped_mass(objective)
        factor, pd, shift = damped_factor(hessian, scale, mass)
        shift_index = state.shift_index
    else:  # the search from the last indefinite iteration's k: the same factor, fewer attempts
        factor, pd, shift, shift_index = warm_damped_factor(hessian, scale, state.shift_index)
    tolerance = rtol * (jnp.abs(f) + energy_floor)
    if objective.constrained:
        c, _ = objective.constraint(x)
        constraint_ok = jnp.max(jnp.abs(c)) <= ctol
        lam_next = lam + objective.rho * c  # Objective.multiplier_update, from this c
    else:
        constraint_ok = jnp.asarray(True)
        lam_next = lam
    out_of_budget = state.iteration >= max_iterations

    def decide(step):
        """(decrement^2, converged, stop, update the multipliers)."""
        decrement_sq = -g @ step
        inner_converged = pd & (0.5 * decrement_sq <= tolerance)
        converged = inner_converged & constraint_ok
        stop = converged | ~finite | out_of_budget | (state.failures >= MAX_FAILURES)
        # Multipliers move when the inner problem has converged but the constraint has not;
        # the iteration after an update always takes a Newton step at the new multipliers,
        # because a decrement below tolerance says the energy is settled, not the constraint.
        update_multipliers = (objective.constrained & inner_converged & ~constraint_ok
                              & ~state.just_updated)
        converged = converged & ~state.just_updated
        stop = stop & ~(state.just_updated & ~(~finite | out_of_budget))
        return decrement_sq, converged, stop, update_multipliers

    if INDEFINITE_SHIFT == "mass":
        step = -factor.solve(g)
        decrement_sq, converged, stop, update_multipliers = decide(step)
        step, direction, curvature, scaled_curvature = _indefinite_mass_step(
            mask, smooth_start(objective), hessian, g, scale, mass, factor, pd, stop, shift, step)
    else:
        # The leftmost direction: the escape when H is indefinite, and in the iteration that
        # stops the certificate's smallest eigenvalue, with more inverse iterations; none when
        # H is positive definite and the solve goes on. One loop solves for the step and
        # then iterates (`step_and_leftmost`): one block solve in the program.
        def iterations_after(step):
            stop = decide(step)[2]
            return jnp.where(pd & ~stop, 0, jnp.where(stop, INVERSE_ITERATIONS, ESCAPE_ITERATIONS))

        step, direction, curvature = step_and_leftmost(factor, hessian, g, scale, mask, iterations_after)
        decrement_sq, converged, stop, update_multipliers = decide(step)
        skip = pd & ~stop
        direction, curvature = jnp.where(skip, 0.0, direction), jnp.where(skip, 0.0, curvature)
        scaled_curvature = curvature
    # Negative curvature: add the leftmost direction, pointing downhill. Its length is a
    # trust radius in the pencil's norm (D, or M for "mass"): first the length whose
    # quadratic model would release the energy at stake, then twice the length the last
    # line search accepted, so a slow slide along a nearly flat unstable direction speeds
    # up instead of crawling.
    use_direction = ~pd & (scaled_curvature < -PD_SHIFT)
    direction = jnp.where(g @ direction > 0, -direction, direction)
    model_size = jnp.sqrt(2.0 * (jnp.abs(f) + energy_floor) / jnp.maximum(-curvature, 1e-300))
    size = jnp.where(state.escape_size > 0, state.escape_size, model_size)
    step = step + jnp.where(use_direction, size, 0.0) * direction

    slope = g @ step
    curvature_along = step @ hessian.matvec(step)
    step = objective.from_step_space(step)
    near_minimum = pd & ((0.5 * decrement_sq <= 1e-6 * (jnp.abs(f) + energy_floor))
                         | state.just_updated)
    rounding = 1e-13 * (jnp.abs(f) + energy_floor)

    def merit(y):
        # Steps that tear an element (Objective.merit) count as infinitely bad.
        return objective.merit(y, lam)

    def acceptable(t, f_new):
        model = t * slope + 0.5 * t**2 * jnp.minimum(curvature_along, 0.0)
        armijo = f_new - f <= ARMIJO * model
        # Near the minimum the decrease is below rounding: accept a full Newton step
        # that does not raise the objective by more than rounding.
        full_step_ok = (t == 1.0) & near_minimum & (f_new <= f + rounding)
        return jnp.isfinite(f_new) & (armijo | full_step_ok)

    def ls_cond(carry):
        t, f_new, k = carry
        return (k == 0) | (~acceptable(t, f_new) & (k < MAX_HALVINGS))

    def ls_body(carry):
        # Each trial step is tried straight and retracted (see Objective.retract); the
        # lower energy wins, so the retraction can only help.
        t, _, _, k = carry
        t = jnp.where(k == 0, 1.0, 0.5 * t)
        straight = x + t * step
        if not RETRACT:
            return t, merit(straight), straight, k + 1
        retracted = objective.retract(x, t * step)
        # One energy evaluation for both trials (vmap traces it once).
        f_straight, f_retracted = jax.vmap(merit)(jnp.stack([straight, retracted]))
        better = jnp.isfinite(f_retracted) & ~(f_retracted >= f_straight)
        return (t, jnp.where(better, f_retracted, f_straight), jnp.where(better, retracted, straight),
                k + 1)

    def line_search():
        t, f_new, trial, _ = jax.lax.while_loop(
            lambda carry: ls_cond((carry[0], carry[1], carry[3])), ls_body,
            (jnp.asarray(1.0), f, x, jnp.asarray(0)))
        return t, acceptable(t, f_new), trial

    skip_search = stop | update_multipliers
    t, accepted, trial = jax.lax.cond(
        skip_search, lambda: (jnp.asarray(0.0), jnp.asarray(False), x), line_search)
    x_next = jnp.where(accepted, trial, x)
    failures = jnp.where(accepted | update_multipliers, 0, state.failures + 1)

    if DEBUG:
        jax.debug.print("it {i} f {f:.6e} dec2 {d:.3e} pd {p} t {t:.3e} acc {a} upd {u} c {c:.3e} "
                        "q {q:.3e} sh {sh:.1e}", q=curvature, sh=shift,
                        i=state.iteration, f=f, d=decrement_sq, p=pd, t=t, a=accepted,
                        u=update_multipliers, c=jnp.max(jnp.abs(c)) if objective.constrained else 0.0)
    status = jnp.select(
        [converged, ~finite, out_of_budget, state.failures >= MAX_FAILURES],
        [_status.CONVERGED, _status.NONFINITE, _status.MAX_ITERATIONS, _status.STALLED],
        _status.RUNNING,
    )
    return NewtonState(
        x=jnp.where(stop, x, x_next),
        lam=jnp.where(update_multipliers & ~stop, lam_next, lam),
        iteration=state.iteration + jnp.where(stop, 0, 1),
        # On stopping, keep what this iteration was entered with: a continuation
        # re-enters it from the same x.
        failures=jnp.where(stop, state.failures, failures),
        # On stopping, keep what this iteration was entered with (as for failures).
        just_updated=jnp.where(stop, state.just_updated, update_multipliers),
        shift_index=jnp.where(stop | pd, state.shift_index, shift_index),
        escape_size=jnp.where(stop, state.escape_size,
                              jnp.where(use_direction & accepted, 2.0 * t * size,
                                        jnp.where(use_direction, 0.25 * size, 0.0))),
        done=stop,
        status=status,
        f=f,
        g=objective.from_step_space(g),
        decrement_sq=jnp.where(pd, decrement_sq, jnp.inf),
        pd=pd,
        min_eigenvalue=jnp.where(stop, scaled_curvature, state.min_eigenvalue),
        g_full=g_full,
        hessian_full=hessian_full,
    )


def newton_init(objective, x0, lam0) -> NewtonState:
    """The state before the first iteration (a paused solve is resumed from its state)."""
    hessian = objective.hessian_placeholder()
    return strong_types(NewtonState(
        x=x0, lam=lam0, iteration=jnp.asarray(0), failures=jnp.asarray(0),
        just_updated=jnp.asarray(False), escape_size=jnp.asarray(0.0),
        shift_index=jnp.asarray(SHIFT_GUESS),
        done=jnp.asarray(False), status=jnp.asarray(_status.RUNNING), f=jnp.asarray(0.0),
        g=jnp.zeros_like(x0), decrement_sq=jnp.asarray(0.0), pd=jnp.asarray(False),
        min_eigenvalue=jnp.asarray(0.0),
        g_full=jnp.zeros_like(x0),
        hessian_full=hessian,
    ))


def newton_result(objective, state: NewtonState) -> MinimiseResult:
    """The finished solve (the certificate's eigenvalue was found by the last iteration)."""
    return MinimiseResult(
        x=state.x, lam=state.lam, iterations=state.iteration, status=state.status,
        objective=state.f, grad=state.g, decrement_sq=state.decrement_sq,
        min_eigenvalue=state.min_eigenvalue, positive_definite=state.pd,
        grad_full=state.g_full,
        hessian_full=state.hessian_full,
    )
