"""The equilibrium energy E*(theta) = min_x E(x; theta) and its derivatives by the envelope
theorem.

theta is every traced value of a scene (tether (2,), curvatures, sizes, nu, surface
parameters); x is the flat node vector (3N,) of `_objective`, with the tether's u_0, v_0
pinned to theta. At a minimiser x*, dE*/dtheta = dL/dtheta with x* held fixed, L the energy
or, for inextensible rods, the augmented Lagrangian at the solver's multipliers (the
multiplier term carries the constraint's reaction). When the inner solve stopped at x~
short of x*, one more solve with the Hessian, Delta = H^-1 grad_x L(x~), removes the
first-order error: dE*/dtheta = d/dtheta [L(x~) - grad_x L(x~) . Delta] + O(|Delta|^2), and
L(x~) - grad_x L . Delta / 2 is E* to the same order (PHYSICS.md, tether gradient).

`equilibrium_energy` is a `jax.custom_vjp` function: its value runs `solve`'s compiled
stages (traced ones under jit or vmap), its derivative one compiled program of the
surrogate's gradient. `_tether_model` gives the outer loop what it needs at one inner
solution: corrected E*, dE*/dp, the exact outer Hessian d2E*/dp2 = L_pp + L_px dx/dp
(+ c_p^T dmu/dp from the KKT system of the inner problem) and the tangent dx*/dp.

Shapes: tether p (2,); nodes (N, 3) with columns u, v, phi; x (3N,).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from . import _atlas, _checks, _programs, _tether_kkt
from . import _discretisation as disc_mod
from ._energy import make_problem
from ._initial_guess import initial_tangent
from ._linalg import BlockTridiagonal
from ._newton import PD_SHIFT, scaling
from ._objective import holds_heading, tether_mask
from ._solve import (
    check_initial_nodes,
    entry_options,
    objective_at,
    options_without_limits,
    run_stages,
    traced_stages,
)
from ._surface import value_and_two_derivatives

# d2E*/dp2 is a difference of terms of the size of H[P, P]: its rounding level.
HESSIAN_ROUNDING = 1e-12
# The gradient of E* in forward mode (forward over the correction's forward derivative)
# for scenes of at most this many traced scalars: its program has more jaxpr equations
# than reverse mode's but fewer XLA kernels, and compiles in about 3/4 of the time
# (sphere, 64 nodes: 195 -> 151 kernels, 2.05 -> 1.52 s; user ellipsoid 292 -> 212,
# 3.21 -> 2.34 s; rerun 2026-12-24 in benchmarks/envelope_gradient.py: 196 -> 151 and
# 293 -> 212 kernels, 2.24 -> 1.54 s and 3.72 -> 2.63 s), for 0.38 -> 0.53 / 0.46 -> 0.51
# ms per call (one per gradient).
FORWARD_GRADIENT_SCALARS = 32


def _objective(scene, x, options):
    """The inner objective of `scene` at flat nodes x; its pinned entries are scene.tether."""
    problem = make_problem(scene, options.nodes, disc_mod.get(options.discretisation))
    return objective_at(problem, x, options), problem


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

    Where the inner solve held the tether heading, these are in `Objective.step_space`'s
    unknowns, the held one pinned too, and the tether's directions D (3N, 2) move it along
    (`_held_heading`): dL/dp = D^T g, r = (H D)[F] and d2L/dp2 = D^T H D, each with the
    held condition's own terms; "directions" is D and "mask" the free unknowns.
    """
    objective, problem = _objective(scene, x, options)
    x_full = objective.tether_values  # x with the tether in node 0's (u, v)
    free = eqx.tree_at(lambda o: o.mask, objective, jnp.ones_like(objective.mask))
    pinned = jnp.flatnonzero(objective.mask == 0, size=2)
    grad_step, h_step, mask = objective.step_coordinates(grad_full, h_full)
    if objective.holds_heading:
        directions, held_r, held_pp = _held_heading(scene, objective, free, pinned, grad_full)
        columns = jax.vmap(h_step.matvec, in_axes=1, out_axes=1)(directions)  # (3N, 2)
        grad_p, r, l_pp = directions.T @ grad_step, (columns + held_r) * mask[:, None], directions.T @ columns + held_pp
    else:  # D = e_P: read by index, not by products with D (fd2's programs as they were)
        directions = None
        columns = jax.vmap(h_step.matvec, out_axes=1)(jnp.eye(mask.shape[0])[pinned])  # (3N, 2)
        grad_p, r, l_pp = grad_step[pinned], columns * mask[:, None], columns[pinned]
    hessian = h_step.pinned(mask)
    factor, ok = _factor(hessian)
    grad = grad_step * mask
    delta = jnp.where(ok, factor.solve(grad), 0.0)
    return dict(objective=objective, problem=problem, free=free, x_full=x_full, pinned=pinned, mask=mask,
                directions=directions, hessian=hessian, value=value, grad=grad, grad_p=grad_p, r=r, l_pp=l_pp,
                factor=factor, ok=ok, delta=delta)


def _held_heading(scene, objective, free, pinned, grad_full):
    """Where the inner solve held the tether heading: E* is then the minimum under the
    condition c(x, m) = 0 as well as the pinned tether m (node 0's u, v), and c moves with
    m (through the tether itself and the direction it holds, `held_direction`). In
    `step_space`'s unknowns y the condition's gradient is e_k, k the held unknown, so c
    pins y_k as m pins the tether: a tether move s moves y_k by -h s, h = dc/dm at fixed
    y. That is the bordered (KKT) elimination of the condition, exactly. Its multiplier
    mu (`Objective.heading_reaction`) adds mu c's second derivatives along that path to
    the Lagrangian's, which the outer Hessian needs.

    Returns D (3N, 2), the unknowns' move per unit tether move (e_P, and -h in row k), and
    mu's terms of d(grad_y L)/dm (3N, 2) and of d2L/dm2 (2, 2). The tether m is in x's
    chart, as `_in_scene_tether` expects."""
    surface, k = scene.surface, objective.heading_unknown
    own_chart = jax.lax.stop_gradient(surface.decode(scene.tether[0])[0])
    y0 = objective.from_step_space(objective.tether_values)  # the reflection is its own inverse
    m0 = objective.tether_values[pinned]

    def condition(y, m):  # with the tether read from y's own entries
        x_full = objective.from_step_space(y).at[pinned].set(m)
        tether = _atlas.tether_in_chart(surface, m, own_chart) if surface.atlas else m
        return held_condition(free, eqx.tree_at(lambda s: s.tether, scene, tether), x_full)

    h = jax.grad(condition, argnums=1)(y0, m0)
    directions = jnp.eye(y0.shape[0])[:, pinned].at[k].set(-h)

    def along(y, s):  # c on the path of a tether move s
        return condition(y + directions @ s, m0 + s)

    mu = objective.heading_reaction(grad_full)
    s0 = jnp.zeros(2, y0.dtype)
    held_r = mu * jax.jacfwd(lambda s: jax.grad(along)(y0, s))(s0)
    held_pp = mu * jax.hessian(lambda s: along(y0, s))(s0)
    return directions, held_r, held_pp


def _surrogate(scene, x, lam, delta, reaction, options):
    """A function of the scene whose value and first derivatives are those of E* to second
    order in the inner error: L(x) - g(x) . Delta, plus Delta-dependent constant so that
    the value is L - g . Delta / 2. x, lam, Delta and the held heading's multiplier
    `reaction` are constants. Where the inner solve held the tether heading, E* is the
    minimum under that condition, which moves with the tether: the multiplier times the
    condition (zero at x) adds its reaction to the derivative (a Lagrangian's envelope)."""
    objective, _ = _objective(scene, x, options)
    # grad_x L . Delta as a directional derivative (forward mode): its gradient in theta
    # is then reverse-over-forward, a smaller program than reverse-over-reverse.
    value, correction = jax.jvp(lambda y: objective.value(y, lam), (x,), (delta * objective.mask,))
    if objective.holds_heading:
        value = value + reaction * held_condition(objective, scene, x)
    return value - correction + 0.5 * jax.lax.stop_gradient(correction)


def held_condition(objective, scene, x):
    """The held heading's condition (`Objective.heading_condition`) at unknowns x, as a
    function of the scene: along the direction the solve held (`objective.heading`, x's
    own tangent), which moves with the scene as `held_direction` does. (That direction's
    value differs from the solve's at the start's sampling; with its value in the
    condition, E*'s derivative along a symmetry of the surface was 6e-11 instead of 0, on
    a sphere rod at 16 nodes.)"""
    moved = held_direction(scene, x)
    direction = jax.lax.stop_gradient(objective.heading) + moved - jax.lax.stop_gradient(moved)
    return objective.heading_condition(x, direction)


def held_direction(scene, x):
    """The direction the inner solve holds the tether heading along, as a function of the
    scene: the start's tangent at the tether (`initial_tangent`: the scene's heading in
    the surface's metric there), in the chart that holds x's curve, unit in that chart's
    coordinates. (The solve holds its start's tangent, which matches this to the start's
    sampling; the held value is its own, only the derivative is taken from here.)"""
    surface = scene.surface
    direction = initial_tangent(surface, scene.tether, scene.heading)
    if surface.atlas:
        chart = jax.lax.stop_gradient(surface.decode(x[0])[0])
        _, direction = jax.jvp(lambda p: _atlas.tether_in_chart(surface, p, chart), (scene.tether,), (direction,))
    return direction / jnp.linalg.norm(direction)


def _forward(options, correction, scene, init, differentiated=False):
    """E* (corrected when `correction`), the aux dict, and what the derivative needs:
    the minimiser x, the multipliers Newton minimised with and the correction Delta.

    Concrete inputs run `solve`'s compiled stages (shared with it); traced ones (under
    jit or vmap) trace the same stages. `differentiated` (the forward pass of a
    derivative): the gradient's program is lowered with the correction's and compiled
    beside it, on the other compile thread."""
    leaves = jax.tree_util.tree_leaves((scene, init))
    if all(_checks.is_concrete(leaf) for leaf in leaves):
        scene, init = strong_arrays((scene, init))
        raw, result, _ = run_stages(scene, init, options)
        args = (scene, result.x, result.objective, result.grad_full, result.hessian_full)
        keyed = {"options": options_without_limits(options)}
        stages = [("envelope_correction", _envelope_correction, keyed, lambda: args)]
        if differentiated:  # the arguments `_equilibrium_energy_bwd` will call it with
            stages.append(("envelope_gradient", _surrogate_gradient, keyed, lambda corrected: (
                scene, result.x, result.lam, corrected[1] if correction else np.zeros(result.x.shape),
                corrected[2], np.float64(0.0))))
        correction_program = _programs.compile_chain(stages)[0][0]
        # Everything computed from the result is in the compiled program, or on the host:
        # op by op each JAX operation would compile a program of its own (0.3 s of a first
        # gradient, measured). The held heading's reaction is first order: it is used with
        # or without the correction.
        if correction or holds_heading(scene.surface, disc_mod.get(options.discretisation)):
            energy, delta, reaction = correction_program(*args)
        else:
            reaction = np.float64(0.0)
        if not correction:
            energy, delta = result.objective, np.zeros(result.x.shape)
        nodes = jax.device_put(np.stack([np.asarray(raw[k]) for k in ("u", "v", "phi")], axis=-1))  # a transfer
    else:
        raw, result = traced_stages(scene, init, options)
        energy, delta, reaction = _envelope_correction(scene, result.x, result.objective, result.grad_full,
                                                       result.hessian_full, options)
        if not correction:
            energy, delta = result.objective, jnp.zeros_like(result.x)
        nodes = raw_nodes(raw)
    aux = dict(status=raw["status"], converged=raw["converged"], nodes=nodes,
               multipliers=raw["multipliers"], iterations=raw["iterations"],
               energy_error_estimate=raw["energy_error_estimate"])
    return (energy, aux), (result.x, result.lam, delta, reaction)


def strong_arrays(tree):
    """The leaves as arrays of their own dtypes, none weakly typed. Under jax.grad the
    concrete primals may arrive as plain typed scalars, and the differentiated ones as
    weakly typed arrays; the compiled stages are keyed on the strong arrays `solve` passes,
    so without this a first gradient after a solve compiled the start and the correction
    again (2.5 s of the sphere's 5.2 s on a slow host)."""
    return jax.tree_util.tree_map(lambda leaf: jnp.asarray(leaf, dtype=jnp.result_type(leaf)), tree)


def _envelope_correction(scene, x, value, grad_full, hessian_full, options):
    """(corrected E*, Delta = H^-1 grad_x L, the held heading's multiplier) at the inner
    solver's last iterate x, from its value, gradient and Hessian there with every unknown
    free (a small program: linear algebra only). Delta lies in the unknowns Newton stepped
    in (`Objective.step_space`): where it held the tether heading (the spline or Chebyshev
    on a sphere or a plane), a Delta along the free heading would be the rounding-level
    eigenvalue's, not the solve's error (1.4e-7 of E* on a sphere rod). The held heading
    is a condition on the tether too, so E*'s derivative in the tether has its reaction
    (`Objective.heading_reaction`; zero where no heading is held)."""
    held = holds_heading(scene.surface, disc_mod.get(options.discretisation))
    if held:
        objective, _ = _objective(scene, x, options)
        g, hessian, _ = objective.step_space(grad_full, hessian_full)
        back = objective.from_step_space
    else:  # the tether alone is pinned: no objective to build (104 of the default scene's E* equations)
        mask = tether_mask(options.nodes, 3)  # E* keeps phi
        g, hessian = grad_full * mask, hessian_full.pinned(mask)
        back = lambda delta: delta  # noqa: E731
    factor, ok = _factor(hessian)
    delta = jnp.where(ok, factor.solve(g), 0.0)
    reaction = jnp.zeros((), grad_full.dtype)
    if held:
        # The multiplier at x - Delta, the corrected minimiser (at x it is first-order off,
        # by the gradient's change along the condition's normal over Delta).
        reaction = objective.heading_reaction(grad_full - hessian_full.matvec(back(delta)))
    return value - 0.5 * g @ delta, back(delta), reaction


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _equilibrium_energy(options, correction, scene, init):
    return _forward(options, correction, scene, init)[0]


def _equilibrium_energy_fwd(options, correction, scene, init):
    out, (x, lam, delta, reaction) = _forward(options, correction, scene, init, differentiated=True)
    return out, (scene, init, x, lam, delta, reaction)


def _equilibrium_energy_bwd(options, correction, residuals, cotangents):
    # The envelope theorem: dE*/dtheta = d/dtheta [L(x) - grad_x L(x) . Delta] at fixed x,
    # lam and Delta, plus the held heading's reaction (see the module docstring); one
    # compiled program per scene structure.
    scene, init, x, lam, delta, reaction = residuals
    energy_cotangent, _ = cotangents
    args = (scene, x, lam, delta, reaction)
    if all(_checks.is_concrete(leaf) for leaf in jax.tree_util.tree_leaves(args)):
        # A stage program of its own: kept, and stored for later processes, like the solve's
        # (keyed and called on arrays: residuals may arrive as plain typed scalars). Neither
        # envelope program reads the solver's tolerances or budget: they are not in the key.
        # The cotangent is an argument too: op by op its product with each leaf would be a
        # small compiled program of its own.
        # (A strong float64 scalar, as `_forward` lowered the program with.)
        args = strong_arrays(args + (np.float64(energy_cotangent),))
        (program,), _, _ = _programs.compile_chain(
            [("envelope_gradient", _surrogate_gradient, {"options": options_without_limits(options)}, lambda: args)])
        gradient = program(*args)
    else:  # under the caller's trace: part of the caller's program
        gradient = _surrogate_gradient(*args, energy_cotangent, options=options)
    return gradient, (None if init is None else np.zeros(np.shape(init)))


_equilibrium_energy.defvjp(_equilibrium_energy_fwd, _equilibrium_energy_bwd)


def _surrogate_gradient(scene, x, lam, delta, reaction, cotangent, options):
    """cotangent * d(surrogate)/d(scene), the scene's structure. A scene of at most
    FORWARD_GRADIENT_SCALARS traced scalars (every built-in one: some 10) takes it in
    forward mode, one directional derivative per scalar under vmap; larger ones in reverse
    mode."""
    def surrogate(sc):
        return _surrogate(sc, x, lam, delta, reaction, options)

    leaves = jax.tree_util.tree_leaves(scene)
    few = sum(np.size(leaf) for leaf in leaves) <= FORWARD_GRADIENT_SCALARS
    if not (few and all(jnp.issubdtype(jnp.result_type(leaf), jnp.floating) for leaf in leaves)):
        return jax.tree_util.tree_map(lambda g: cotangent * g, jax.grad(surrogate)(scene))
    flat, unravel = ravel_pytree(scene)

    def derivative(tangent):
        return jax.jvp(lambda v: surrogate(unravel(v)), (flat,), (tangent,))[1]

    return unravel(cotangent * jax.vmap(derivative)(jnp.eye(flat.size, dtype=flat.dtype)))


def raw_nodes(raw):
    return jnp.stack([raw["u"], raw["v"], raw["phi"]], axis=-1)


def equilibrium_energy(scene, nodes: int = 64, solver="newton", *,
                       discretisation=disc_mod.DEFAULT_DISCRETISATION, init=None, correction: bool = True,
                       has_aux: bool = False, method=None, **solver_options):
    """The equilibrium energy E*/Sigma of `scene` as a differentiable JAX function.

    `jax.grad(equilibrium_energy)(scene, ...)` gives dE*/d(every traced scene value):
    tether, kappa, tau, length, sizes, nu and surface parameters (the heading only picks
    the branch: its derivative is zero, except where the spline holds it on a sphere or a
    plane, where E* depends on it at the discretisation's level: -2.5e-9 on a sphere rod at
    32 nodes, as central differences give). The inner solve is `ec.solve`'s, behind
    `stop_gradient`; derivatives come from the envelope theorem at the minimiser, with one
    extra Hessian solve that corrects a loosely converged inner solve to second order
    (`correction=True`). For inextensible rods the envelope is that of the Lagrangian, so
    the constraint's reaction enters through the multipliers.

    Args are those of `ec.solve` (solver, its options as keywords, discretisation, init);
    additionally
        correction: apply the one-solve correction (value and gradient).
        has_aux: return (energy, aux) with aux a dict of the inner solve's status,
            converged, nodes, multipliers, iterations and energy_error_estimate, e.g. for
            `jax.value_and_grad(..., has_aux=True)`.

    Works under `jit`, `vmap` and `grad`. The energy belongs to the branch the inner solve
    reaches from `init` (default: the geodesic along `scene.heading`); check aux["status"].
    """
    options = entry_options(scene, nodes, solver, method, discretisation, solver_options)
    init = check_initial_nodes(init, nodes)
    if not isinstance(correction, bool):
        raise ValueError(f"correction must be True or False, got {correction!r}.")
    energy, aux = _equilibrium_energy(options, bool(correction), scene, init)
    return (energy, aux) if has_aux else energy


def _constrained_tangent(lin, z):
    """(dx/dp (3N, 2), dmu/dp (M, 2), c_p (M, 2), the constraint's part of d2E*/dp2) of an
    inextensible rod, from the KKT system [[H, J^T], [J, 0]] [dx; dmu] = -[r; c_p] of the
    inner problem, H the augmented Lagrangian's Hessian (definite at a minimum; its
    rho J^T W J part leaves the solution unchanged because J dx = -c_p).

    With z = H^-1 r (the unconstrained tangent, one Cholesky solve) and w = c_p - J z, the
    multipliers' part solves the same system with right-hand side [0; w]: dx = -z - a,
    dmu = -b, and d2E*/dp2 = (L_pp - r^T z) + w^T dmu. L_pp - r^T z cancels to ~1e-10 of
    L_pp (the stiff rho term), which Cholesky resolves; the second term is of the size of
    the result, so an indefinite elimination is accurate enough for it. Banded Hessians:
    the KKT matrix eliminated block by block, O(N) (`_tether_kkt`); dense ones: through the
    Schur complement S = J H^-1 J^T. Where the heading is held, all of it is in
    `step_space`'s unknowns and c_p = J D (`_linearisation_from`)."""
    objective, mask, pinned, directions = lin["objective"], lin["mask"], lin["pinned"], lin["directions"]
    from_step = objective.from_step_space  # the identity unless the heading is held
    constraint = lambda y: lin["free"].constraint(from_step(y))[0]  # noqa: E731
    point = from_step(lin["x_full"])
    bandwidth = objective.problem.discretisation.bandwidth
    if isinstance(lin["hessian"], BlockTridiagonal):
        components = objective.components
        windows = _tether_kkt.banded_jacobian(constraint, point, objective.problem.nodes, components, bandwidth)
        if directions is None:
            c_p = _tether_kkt.window_columns(windows, pinned, components, bandwidth)
        else:  # J D: D is e_P but for its row k (the held unknown)
            k = objective.heading_unknown
            moved = _tether_kkt.window_columns(windows, jnp.append(pinned, k), components, bandwidth)
            c_p = moved[:, :2] + moved[:, 2:] * directions[k][None, :]
        windows = _tether_kkt.mask_windows(windows, mask, components, bandwidth)
        w = c_p - _tether_kkt.window_matvec(windows, z, components, bandwidth)
        a, b = _tether_kkt.kkt_solve(lin["hessian"], windows, jnp.zeros_like(z), w, components, bandwidth)
        return -z - a, -b, w.T @ -b
    jac_full = jax.jacfwd(constraint)(point)  # (m, 3N)
    c_p = jac_full[:, pinned] if directions is None else jac_full @ directions
    jac = jac_full * mask[None, :]
    y = jax.vmap(lin["factor"].solve, in_axes=0, out_axes=1)(jac)  # (3N, m)
    w = c_p - jac @ z
    dmu = jnp.linalg.solve(jac @ y, w)
    return -(z + y @ dmu), dmu, w.T @ dmu


def _tether_model(scene, x, lam, value, grad_full, h_full, options):
    """Everything the outer loop needs at one inner solution, from the inner solver's last
    derivatives (so this program holds no second derivative of its own): corrected E* and
    dE*/dp, the outer Hessian d2E*/dp2 (2, 2), the tangent dx*/dp (3N, 2) and the energy
    floor."""
    lin = _linearisation_from(scene, x, lam, value, grad_full, h_full, options)
    factor, r, delta = lin["factor"], lin["r"], lin["delta"]
    energy = lin["value"] - 0.5 * lin["grad"] @ delta
    # d/dp [L - grad_x L . Delta]; where the heading is held, grad_p = D^T g holds its
    # reaction, with the multiplier at x - Delta as `_envelope_correction`'s
    gradient = lin["grad_p"] - r.T @ delta
    z = jax.vmap(factor.solve, in_axes=1, out_axes=1)(r)
    if lin["objective"].constrained:
        dx, _, constraint_part = _constrained_tangent(lin, z)
        hessian = (lin["l_pp"] - r.T @ z) + constraint_part
    else:
        dx = -z
        hessian = lin["l_pp"] - r.T @ z
    if lin["directions"] is not None:
        # the held unknown moves with the tether too (D's row k; D's tether rows are added
        # where the loop reads the tangent), then back to x's unknowns
        dx = dx + lin["directions"] * lin["objective"].mask[:, None]
        dx = jax.vmap(lin["objective"].from_step_space, in_axes=1, out_axes=1)(dx)
    problem = lin["problem"]
    if problem.discretisation.name != "fd2":
        # The loop reads these in the scene's tether coordinates and adds dx*/dp to the
        # nodes it reports (u, v, phi at the nodes, u and v in the primary chart); spline
        # and Chebyshev unknowns are neither (control points; one chart for the curve).
        jacobian = jnp.eye(2)
        if problem.surface.atlas:
            gradient, hessian, dx, jacobian = _in_scene_tether(scene, problem, x, gradient, hessian, dx)
        dx = _tangent_at_nodes(problem, x, dx, jacobian)
    hessian = 0.5 * (hessian + hessian.T)
    # d2E*/dp2 is a difference of terms of the size of H[P, P]: its rounding level.
    noise = HESSIAN_ROUNDING * jnp.max(jnp.abs(lin["l_pp"]))
    return energy, gradient, hessian, dx, lin["problem"].energy_floor, noise


def _in_scene_tether(scene, problem, x, gradient, hessian, dx):
    """The outer model's derivatives in m, where node 0 is pinned (`_atlas.pinned_tether`:
    the tether in the chart that holds the whole curve, read from x's node 0), carried to
    the scene's tether p: dE*/dp = J^T dE*/dm, d2E*/dp2 = J^T (d2E*/dm2) J +
    sum_i dE*/dm_i d2m_i/dp2, dx*/dp = dx*/dm J, with J = dm/dp (the identity where the
    chart is the tether's own). Returns them and J."""
    chart = jax.lax.stop_gradient(problem.surface.decode(x[0])[0])

    def pinned_at(p):
        return _atlas.tether_in_chart(problem.surface, p, chart)

    # curvature (2, 2, 2): d2m_i/dp_j dp_k, J and dJ/dp from one trace
    _, jacobian, curvature = value_and_two_derivatives(pinned_at, scene.tether)
    return (jacobian.T @ gradient,
            jacobian.T @ hessian @ jacobian + jnp.einsum("i,ijk->jk", gradient, curvature),
            dx @ jacobian, jacobian)


def _tangent_at_nodes(problem, x, dx, jacobian):
    """dx*/dp (3N, 2) of the unknowns x (its tether rows zero: they are pinned) as the
    derivative of the node values the tether loop holds, u, v in the primary chart: the
    tether rows become dm/dp (`jacobian`, m where node 0 is pinned) and every column goes
    through the linear map from unknowns to those node values at x."""
    n = problem.nodes

    def node_values(y):
        values = problem.discretisation.values_at_nodes(y.reshape(n, 3), problem.length)
        w = values[:, :2]
        if problem.surface.atlas:
            w = jnp.stack(problem.surface.in_primary(w[:, 0], w[:, 1]), axis=1)
        return jnp.concatenate([w, values[:, 2:]], axis=1).reshape(-1)

    full = dx.at[:2].set(jacobian)
    return jax.vmap(lambda column: jax.jvp(node_values, (x,), (column,))[1], in_axes=1, out_axes=1)(full)
