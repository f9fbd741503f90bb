"""The outer problem over the tether: E*(theta) = min_x E(x; theta) and its minimisation in (u0, v0).

theta is every traced value of a scene (tether (2,), curvatures, sizes, nu, surface
parameters); x is the flat node vector (3N,) of `_objective`, with the tether's u_0, v_0
pinned to theta. Two public functions:

* `equilibrium_energy(scene, ...)`: E* as a JAX function of the scene. Its derivatives come
  from the envelope theorem: at a minimiser x*, dE*/dtheta = dL/dtheta (x* held fixed, so
  the solve sits behind `stop_gradient`), with L the energy, or for inextensible rods the
  augmented Lagrangian at the solver's multipliers (the multiplier term is what carries
  the constraint's reaction). When the inner solve stopped at x~ short of x*, one more
  solve with the Hessian, Delta = H^-1 grad_x L(x~), removes the first-order error:
  dE*/dtheta = d/dtheta [L(x~) - grad_x L(x~) . Delta] + O(|Delta|^2), and the value
  L(x~) - grad_x L . Delta / 2 is E* to the same order (PHYSICS.md, tether gradient).
* `optimize_tether(scene, ...)`: a trust-region Newton loop on E*(u0, v0), all of it one
  jitted `lax.while_loop` so that `jax.vmap` runs K headings at once. The outer Hessian
  is exact: differentiating the inner optimality conditions gives
  d2E*/dp2 = L_pp + L_px dx/dp + c_p^T dmu/dp, with (dx/dp, dmu/dp) from the KKT system
  of the inner problem (no constraint block for extensible rods). dx/dp also predicts the
  next inner starting point, so warm starts are first-order accurate in the step.

Shapes: tether p (2,); nodes (N, 3) with columns u, v, phi; path arrays (steps, ...).
"""

from __future__ import annotations

import dataclasses
import functools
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
from ._energy import make_problem
from ._newton import PD_SHIFT, scaling
from ._objective import al_weight, make_objective
from ._solve import (
    Solution,
    _objective_of,
    _stage_options,
    check_initial_nodes,
    check_solve_arguments,
    make_options,
    minimise,
    report,
    run_stages,
    start_nodes,
)

# Outer status codes (the table with their messages is _status.OUTER).
CONVERGED = inner_status.OUTER_CONVERGED
BOUNDARY = inner_status.OUTER_BOUNDARY
MAX_STEPS = inner_status.OUTER_MAX_STEPS
STALLED = inner_status.OUTER_STALLED
START_FAILED = inner_status.OUTER_START_FAILED
# Trust-region constants (Nocedal & Wright, alg. 4.1).
ACCEPT_RATIO = 0.1
SHRINK_RATIO = 0.25
GROW_RATIO = 0.75
BISECTIONS = 80
NOISE_CURVATURE = 1e-5
HESSIAN_ROUNDING = 1e-12
# Relative level below which energy differences are rounding.
ROUNDING = 1e-13


def message(code) -> str:
    return inner_status.message(code, inner_status.OUTER)


# ---------------------------------------------------------------------------------------
# The envelope: value, corrected gradient, outer Hessian
# ---------------------------------------------------------------------------------------

def _objective(scene, x, options):
    """The inner objective of `scene` at flat nodes x; its pinned entries are scene.tether."""
    problem = make_problem(scene, options.nodes, disc_mod.get(options.discretisation))
    return make_objective(problem, x, rho=al_weight(problem), linear_solver=options.linear_solver,
                          block_nodes=options.block_nodes), problem


def _inner_multipliers(objective, x, multipliers):
    """solve_raw reports lam + rho c; Newton minimised L(.; lam), so undo the update."""
    if not objective.constrained:
        return jnp.zeros(0)
    c, _ = objective.constraint(x)
    return multipliers - objective.rho * c


def _factor(hessian):
    """Cholesky factor of H, and ok. Unshifted: the AL Hessian is ill-conditioned enough
    (~1e8 at 32 nodes) that Newton's 1e-13 relative shift would cost 1e-5 in H^-1 r. Only
    if H is not definite (the inner solve stopped short of a minimum), H + PD_SHIFT D."""
    factor, ok = hessian.cholesky()
    shifted, shifted_ok = hessian.add_diagonal(PD_SHIFT * scaling(hessian)).cholesky()
    factor = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), factor, shifted)
    return factor, ok | shifted_ok


def _linearisation(scene, x, lam, options):
    """`_linearisation_from` with the derivatives at x computed here."""
    objective, _ = _objective(scene, x, options)
    (value, grad_full), h_full = objective.derivatives(objective.tether_values, lam)
    return _linearisation_from(scene, x, lam, value, grad_full, h_full, options)


def _linearisation_from(scene, x, lam, value, grad_full, h_full, options):
    """The outer problem's linearisation at x from the inner objective's value, gradient
    and Hessian with the tether *unpinned* (`Objective.derivatives`, as the inner solver's
    last iteration computed them).

    The tether enters only as node 0's (u, v), so every derivative in it is a block of the
    full Hessian: with P the pinned indices and F the free ones, dL/dp = g[P],
    d(grad_F L)/dp = H[F, P], d2L/dp2 = H[P, P]; H[F, F] is the inner solver's Hessian.
    Returns a dict with the objective, value, masked gradient g, dL/dp, the (3N, 2)
    columns r = H[:, P] restricted to F, H[P, P], a factor of the pinned Hessian and the
    correction Delta = H[F, F]^-1 g (zero when the factorisation fails).
    """
    objective, problem = _objective(scene, x, options)
    mask = objective.mask
    x_full = objective.tether_values  # x with the tether in node 0's (u, v)
    free = eqx.tree_at(lambda o: o.mask, objective, jnp.ones_like(mask))
    pinned = jnp.flatnonzero(mask == 0, size=2)
    columns = jax.vmap(h_full.matvec, out_axes=1)(jnp.eye(mask.shape[0])[pinned])  # (3N, 2)
    hessian = h_full.pinned(mask)
    factor, ok = _factor(hessian)
    grad = grad_full * mask
    delta = jnp.where(ok, factor.solve(grad), 0.0)
    return dict(objective=objective, problem=problem, free=free, x_full=x_full, pinned=pinned,
                value=value, grad=grad, grad_p=grad_full[pinned], r=columns * mask[:, None],
                l_pp=columns[pinned], factor=factor, ok=ok, delta=delta)


def _surrogate(scene, x, lam, delta, options):
    """A function of the scene whose value and first derivatives are those of E* to second
    order in the inner error: L(x) - g(x) . Delta, plus Delta-dependent constant so that
    the value is L - g . Delta / 2. x, lam and Delta are constants."""
    objective, _ = _objective(scene, x, options)
    # grad_x L . Delta as a directional derivative (forward mode): its gradient in theta
    # is then reverse-over-forward, a smaller program than reverse-over-reverse.
    value, correction = jax.jvp(lambda y: objective.value(y, lam), (x,), (delta * objective.mask,))
    return value - correction + 0.5 * jax.lax.stop_gradient(correction)


def _forward(options, correction, scene, init):
    """E* (corrected when `correction`), the aux dict, and what the derivative needs:
    the minimiser x, the multipliers Newton minimised with and the correction Delta.

    Concrete inputs run `solve`'s compiled stages (shared with it); traced ones (under
    jit or vmap) trace the same stages."""
    leaves = jax.tree_util.tree_leaves((scene, init))
    if all(_checks.is_concrete(leaf) for leaf in leaves):
        raw, result, _ = run_stages(scene, init, options)
        args = (scene, result.x, result.grad, result.hessian_full)
        (correction_program,), _, _ = _programs.compile_chain(
            [("envelope_correction", _envelope_correction, {"options": options}, lambda: args)])
        delta = correction_program(*args) if correction else jnp.zeros_like(result.x)
    else:
        x0 = start_nodes(scene, options) if init is None else init.reshape(options.nodes, -1)
        result = minimise(scene, x0, options)
        raw = report(scene, x0, jnp.asarray(init is None), result, options)
        delta = (_envelope_correction(scene, result.x, result.grad, result.hessian_full, options)
                 if correction else jnp.zeros_like(result.x))
    energy = result.objective - 0.5 * result.grad @ delta
    aux = dict(status=raw["status"], converged=raw["converged"], nodes=raw_nodes(raw),
               multipliers=raw["multipliers"], iterations=raw["iterations"],
               energy_error_estimate=raw["energy_error_estimate"])
    return (energy, aux), (result.x, result.lam, delta)


def _envelope_correction(scene, x, grad, hessian_full, options):
    """Delta = H^-1 grad_x L at the inner solver's last iterate, from its Hessian there
    (a small program: linear algebra only)."""
    _, objective = _objective_of(scene, x, options)
    factor, ok = _factor(hessian_full.pinned(objective.mask))
    return jnp.where(ok, factor.solve(grad), 0.0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _equilibrium_energy(options, correction, scene, init):
    return _forward(options, correction, scene, init)[0]


def _equilibrium_energy_fwd(options, correction, scene, init):
    out, (x, lam, delta) = _forward(options, correction, scene, init)
    return out, (scene, init, x, lam, delta)


def _equilibrium_energy_bwd(options, correction, residuals, cotangents):
    # The envelope theorem: dE*/dtheta = d/dtheta [L(x) - grad_x L(x) . Delta] at fixed x,
    # lam and Delta (see the module docstring); one compiled program per scene structure.
    scene, init, x, lam, delta = residuals
    energy_cotangent, _ = cotangents
    gradient = _surrogate_gradient(scene, x, lam, delta, options)
    gradient = jax.tree_util.tree_map(lambda g: g * energy_cotangent, gradient)
    return gradient, (None if init is None else jnp.zeros_like(init))


_equilibrium_energy.defvjp(_equilibrium_energy_fwd, _equilibrium_energy_bwd)


@functools.partial(jax.jit, static_argnames=("options",))
def _surrogate_gradient(scene, x, lam, delta, options):
    return jax.grad(lambda sc: _surrogate(sc, x, lam, delta, options))(scene)


def raw_nodes(raw):
    return jnp.stack([raw["u"], raw["v"], raw["phi"]], axis=-1)


def equilibrium_energy(scene, nodes: int = 64, method: str = "newton", *,
                       discretisation: str = disc_mod.DEFAULT_DISCRETISATION, init=None,
                       max_iterations: int | None = None, rtol: float = 1e-12, ctol: float = 1e-10,
                       linear_solver: str = "auto", correction: bool = True, has_aux: bool = False):
    """The equilibrium energy E*/Sigma of `scene` as a differentiable JAX function.

    `jax.grad(equilibrium_energy)(scene, ...)` gives dE*/d(every traced scene value):
    tether, kappa, tau, length, sizes, nu and surface parameters (the heading only picks
    the branch: its derivative is zero). The inner solve is `ec.solve`'s, behind
    `stop_gradient`; derivatives come from the envelope theorem at the minimiser, with one
    extra Hessian solve that corrects a loosely converged inner solve to second order
    (`correction=True`). For inextensible rods the envelope is that of the Lagrangian, so
    the constraint's reaction enters through the multipliers.

    Args are those of `ec.solve`; additionally
        correction: apply the one-solve correction (value and gradient).
        has_aux: return (energy, aux) with aux a dict of the inner solve's status,
            converged, nodes, multipliers, iterations and energy_error_estimate, e.g. for
            `jax.value_and_grad(..., has_aux=True)`.

    Works under `jit`, `vmap` and `grad`. The energy belongs to the branch the inner solve
    reaches from `init` (default: the geodesic along `scene.heading`); check aux["status"].
    """
    check_solve_arguments(scene, nodes, method, discretisation, linear_solver)
    options = make_options(nodes, method, discretisation, max_iterations=max_iterations, rtol=rtol,
                           ctol=ctol, linear_solver=linear_solver)
    init = check_initial_nodes(init, nodes)
    if not isinstance(correction, bool):
        raise ValueError(f"correction must be True or False, got {correction!r}.")
    energy, aux = _equilibrium_energy(options, bool(correction), scene, init)
    return (energy, aux) if has_aux else energy


def _tether_model(scene, x, lam, value, grad_full, h_full, options):
    """Everything the outer loop needs at one inner solution, from the inner solver's last
    derivatives (so this program holds no second derivative of its own): corrected E* and
    dE*/dp, the outer Hessian d2E*/dp2 (2, 2), the tangent dx*/dp (3N, 2) and the energy
    floor."""
    lin = _linearisation_from(scene, x, lam, value, grad_full, h_full, options)
    factor, r, delta = lin["factor"], lin["r"], lin["delta"]
    energy = lin["value"] - 0.5 * lin["grad"] @ delta
    gradient = lin["grad_p"] - r.T @ delta  # d/dp [L - grad_x L . Delta]
    z = jax.vmap(factor.solve, in_axes=1, out_axes=1)(r)
    if lin["objective"].constrained:
        # KKT system [[H, J^T], [J, 0]] [dx; dmu] = -[r; c_p] through the Schur complement
        # S = J H^-1 J^T; H is the augmented Lagrangian's, definite at a minimum, and its
        # rho J^T W J part leaves the solution unchanged because J dx = -c_p.
        mask = lin["objective"].mask
        jac_full = jax.jacfwd(lambda y: lin["free"].constraint(y)[0])(lin["x_full"])  # (m, 3N)
        c_p = jac_full[:, lin["pinned"]]
        jac = jac_full * mask[None, :]
        y = jax.vmap(factor.solve, in_axes=0, out_axes=1)(jac)  # (3N, m)
        dmu = jnp.linalg.solve(jac @ y, c_p - jac @ z)
        dx = -(z + y @ dmu)
        hessian = lin["l_pp"] + r.T @ dx + c_p.T @ dmu
    else:
        dx = -z
        hessian = lin["l_pp"] + r.T @ dx
    hessian = 0.5 * (hessian + hessian.T)
    # d2E*/dp2 is a difference of terms of the size of H[P, P]: its rounding level.
    noise = HESSIAN_ROUNDING * jnp.max(jnp.abs(lin["l_pp"]))
    return energy, gradient, hessian, dx, lin["problem"].energy_floor, noise


# ---------------------------------------------------------------------------------------
# The trust-region subproblem in two dimensions
# ---------------------------------------------------------------------------------------

def trust_region_step(g, h, metric, radius, noise=0.0):
    """argmin g.s + s.H s / 2 subject to s.M s <= radius^2, for 2-vectors (exact).

    In y = R^T s (M = R R^T) the problem is a Euclidean trust region: the Newton step if H
    is definite and it fits, else the boundary solution y(lam) = -(H~ + lam I)^-1 g~ with
    lam found by bisection, plus a leftmost-eigenvector component in the hard case.
    """
    chol = jnp.linalg.cholesky(metric)
    inv = jnp.linalg.inv(chol)
    gt = inv @ g
    ht = inv @ h @ inv.T
    ht = 0.5 * (ht + ht.T)
    e, q = jnp.linalg.eigh(ht)
    # Curvatures below the outer Hessian's noise (symmetry directions, where E* is flat)
    # count as a small positive one: no noise-driven Newton or negative-curvature steps.
    noise = jnp.maximum(NOISE_CURVATURE * jnp.max(jnp.abs(e)), noise) + 1e-300
    e = jnp.where(jnp.abs(e) <= noise, noise, e)
    gq = q.T @ gt

    def y_of(lam):
        den = e + lam
        return -q @ jnp.where(den > 0, gq / jnp.where(den > 0, den, 1.0), 0.0)

    def norm(y):
        return jnp.sqrt(y @ y)

    newton = y_of(0.0)
    newton_fits = (e[0] > 0) & (norm(newton) <= radius)
    lam_lo = jnp.maximum(0.0, -e[0])
    lam_lo = lam_lo + 1e-15 * (jnp.abs(e[1]) + jnp.abs(e[0]) + 1e-300)
    lam_hi = lam_lo + norm(gt) / radius + jnp.abs(e[0]) + jnp.abs(e[1])

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        long = norm(y_of(mid)) > radius
        return jnp.where(long, mid, lo), jnp.where(long, hi, mid)

    lo, hi = jax.lax.fori_loop(0, BISECTIONS, bisect, (lam_lo, lam_hi))
    boundary = y_of(hi)
    # Hard case: even at lam -> -e_min the step is short; add the leftmost eigenvector.
    short = norm(boundary) < 0.999 * radius
    extra = jnp.sqrt(jnp.maximum(radius**2 - boundary @ boundary, 0.0))
    leftmost = q[:, 0] * jnp.where(gt @ q[:, 0] > 0, -1.0, 1.0)
    boundary = jnp.where(short, boundary + extra * leftmost, boundary)
    y = jnp.where(newton_fits, newton, boundary)
    return inv.T @ y


def _restrict(g, h, metric, free):
    """Gradient, Hessian and metric on the free coordinates (a diagonal placeholder on
    fixed ones, of the Hessian's own size so that it does not set the noise level)."""
    both = free[:, None] & free[None, :]
    fixed = jnp.diag(jnp.where(free, 0.0, 1.0))
    h_size = jnp.max(jnp.abs(jnp.where(both, h, 0.0))) + 1e-300
    h_free = jnp.where(both, h, 0.0) + h_size * fixed
    return jnp.where(free, g, 0.0), h_free, jnp.where(both, metric, 0.0) + fixed


def newton_decrement(g, h, noise):
    """g.H^-1 g / 2 with curvatures within the noise level counted as that level, as
    `trust_region_step` does (a flat symmetry direction with a rounding-level gradient adds
    nothing); inf where H has curvature below -noise (not a minimum)."""
    e, q = jnp.linalg.eigh(0.5 * (h + h.T))
    noise = jnp.maximum(NOISE_CURVATURE * jnp.max(jnp.abs(e)), noise) + 1e-300
    definite = jnp.all(e > -noise)
    e = jnp.where(jnp.abs(e) <= noise, noise, e)
    return jnp.where(definite, 0.5 * jnp.sum((q.T @ g) ** 2 / e), jnp.inf)


def _active(p, g, lo, hi):
    """Box faces the tether sits on with the gradient pushing outwards."""
    width = jnp.where(jnp.isfinite(hi - lo), hi - lo, 1.0)
    at_lo = p <= lo + 1e-12 * width
    at_hi = p >= hi - 1e-12 * width
    return (at_lo & (g > 0)) | (at_hi & (g < 0))


def _truncate(p, s, lo, hi):
    """Largest t <= 1 with lo <= p + t s <= hi."""
    up = jnp.where(s > 0, (hi - p) / jnp.where(s > 0, s, 1.0), jnp.inf)
    down = jnp.where(s < 0, (lo - p) / jnp.where(s < 0, s, 1.0), jnp.inf)
    return jnp.clip(jnp.minimum(jnp.min(up), jnp.min(down)), 0.0, 1.0)


def wrap(p, periods):
    """Periodic coordinates into [0, period); `periods` holds 0 for non-periodic ones."""
    periodic = periods > 0
    safe = jnp.where(periodic, periods, 1.0)
    return jnp.where(periodic, p - safe * jnp.floor(p / safe), p)


# ---------------------------------------------------------------------------------------
# The outer loop (traced)
# ---------------------------------------------------------------------------------------

class OuterSettings(NamedTuple):
    """Static settings of one compiled outer loop (hashable)."""

    inner: tuple  # SolveOptions
    max_steps: int
    outer_rtol: float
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

    def model_step(p, g, h, radius, noise):
        active = _active(p, g, lo, hi)
        gf, hf, mf = _restrict(g, h, metric_at(p), ~active)
        s = trust_region_step(gf, hf, mf, radius, noise)
        s = jnp.where(active, 0.0, s)
        s = s * _truncate(p, s, lo, hi)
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
    radius = jnp.where(first, st.radius,
                       jnp.where(~ok | (ratio < SHRINK_RATIO) & ~tiny, SHRINK_RATIO * step_norm,
                                 jnp.where((ratio > GROW_RATIO) & (step_norm >= 0.99 * st.radius),
                                           jnp.minimum(2.0 * st.radius, settings.max_radius * length),
                                           st.radius)))

    def pick(new, old):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, old)

    tether, e_acc, g_acc, h_acc, t_acc, raw_acc, noise_acc = pick(
        (st.trial, energy, gradient, hessian, tangent, raw, noise),
        (st.tether, st.energy, st.gradient, st.hessian, st.tangent, st.raw, st.noise))

    # Convergence at the accepted point: Newton decrement on the free coordinates.
    s, _, active, gf, hf = model_step(tether, g_acc, h_acc, radius, noise_acc)
    decrement = newton_decrement(gf, hf, noise_acc)
    converged = decrement <= settings.outer_rtol * (jnp.abs(e_acc) + floor)
    status = jnp.select(
        [first & ~ok, converged & jnp.any(active), converged,
         radius <= 1e-12 * length, st.step + 1 >= settings.max_steps],
        [START_FAILED, BOUNDARY, CONVERGED, STALLED, MAX_STEPS], MAX_STEPS)
    done = (first & ~ok) | converged | (radius <= 1e-12 * length) | (st.step + 1 >= settings.max_steps)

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
        decrement=decrement, active=active, noise=noise_acc,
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
            [("start", start_nodes, {"options": start_options}, lambda: (scene,))])
        x0 = start_program(scene)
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
    on_boundary: (2,) the coordinates held on a box face; status / message: outcome
    (`ec.tether_status` codes). For a multi-start, `starts` holds the K results batched
    and `headings` their headings; the top-level fields are the lowest-energy start.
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
    box: tuple = eqx.field(static=True)
    time: float
    headings: jax.Array | None = None
    starts: "TetherResult | None" = None

    @property
    def converged(self):
        """True for an interior minimum of E* (status 0)."""
        return self.status == CONVERGED

    @property
    def message(self) -> str:
        return inner_status.describe(self.status, inner_status.OUTER)

    def summary(self) -> str:
        lines = [f"E*/Sigma = {float(self.energy):.12e} at tether (u0, v0) = "
                 f"({float(self.tether[0]):.9f}, {float(self.tether[1]):.9f})",
                 f"dE*/d(u0, v0) = ({float(self.gradient[0]):.2e}, {float(self.gradient[1]):.2e}), "
                 f"{self.inner_solves} inner solves, {self.time:.2f} s",
                 f"status: {self.message}"]
        if self.starts is not None:
            lines.append("starts (heading: E*, status): " + ", ".join(
                f"{float(h):.3f}: {float(e):.6e} ({int(c)})"
                for h, e, c in zip(self.headings, self.starts.energy, self.starts.status, strict=True)))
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
                    box=None, max_steps: int = 30, outer_rtol: float = 1e-10, radius: float = 0.1,
                    max_radius: float = 1.0, margin: float = 1e-3, max_iterations: int | None = None,
                    rtol: float = 1e-12, ctol: float = 1e-10, linear_solver: str = "auto",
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
            outer_rtol (|E*| + floor).
        radius, max_radius: initial and largest trust radius, in units of the rod length
            (distances on the surface).
        warn: warn when the result is not an interior minimum.

    Where E* has no minimum inside the box (the tether is pushed onto a face and the
    gradient points out of the box there), the loop stops on that face with status 1 and
    says so; `converged` is True only for an interior minimum.
    """
    check_solve_arguments(scene, nodes, method, discretisation, linear_solver)
    options = make_options(nodes, method, discretisation, max_iterations=max_iterations, rtol=rtol,
                           ctol=ctol, linear_solver=linear_solver)
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}.")
    for name, value in (("outer_rtol", outer_rtol), ("radius", radius), ("max_radius", max_radius)):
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
    settings = OuterSettings(options, int(max_steps), float(outer_rtol), float(radius), float(max_radius))
    start = time.perf_counter()
    states = jax.block_until_ready(_optimize_many(scene, batch, init, lo, hi, periods, settings))
    elapsed = time.perf_counter() - start
    result = _result(states, batch, box_used, elapsed, method, discretisation, multi=headings is not None)
    if warn and int(result.status) != CONVERGED:
        warnings.warn(f"elasticurve.optimize_tether: {result.message}", RuntimeWarning, stacklevel=2)
    return result


def _result(states, headings, box, elapsed, method, discretisation, multi):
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
                            box=box, time=elapsed)

    energies = np.asarray(states.energy)
    usable = np.where(np.isfinite(energies) & (np.asarray(states.status) != START_FAILED), energies, np.inf)
    best = int(np.argmin(usable)) if np.any(np.isfinite(usable)) else 0
    result = build(states, best)
    if not multi:
        return result
    total = int(np.sum(np.asarray(states.step)))
    solutions = Solution(**states.raw, time=elapsed, compile_time=0.0, method=method, discretisation=discretisation)
    starts = TetherResult(energy=states.energy, tether=states.tether, solution=solutions,
                          path=TetherPath(states.path_tether, states.path_energy, states.path_accepted),
                          inner_solves=np.asarray(states.step), status=states.status,
                          gradient=states.gradient, hessian=states.hessian, decrement=states.decrement,
                          on_boundary=states.active, box=box, time=elapsed)
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    return TetherResult(**(fields | dict(inner_solves=total, headings=headings, starts=starts)))
