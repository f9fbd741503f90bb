"""L-BFGS through optax (the design's method), certified like Newton at the end.

optax.lbfgs with its zoom line search runs in a `lax.while_loop`. The energy's Hessian is
a fourth-order difference operator, condition number ~N^4: plain L-BFGS needs tens of
thousands of iterations on 64 nodes. By default it is therefore preconditioned with one
Cholesky factor of the (damped) Hessian at the start, H0 + mu D = L L^T: L-BFGS works on
z = L^T (x - x0), where the problem is well conditioned, and stops when
|g_z|^2 / 2 = g^T (L L^T)^-1 g / 2, the energy error predicted with H0, is below
rtol (|E| + energy_floor). Without preconditioning (`precondition=False`) it stops when
|grad E|_inf <= gtol.

For inextensible rods the augmented-Lagrangian multipliers are updated whenever the inner
problem meets its test, and the L-BFGS memory restarts (the objective changed). The
returned point is then certified with one exact Hessian, so "converged" means the same
for both methods.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from . import _status
from ._newton import MinimiseResult, certificate, damped_factor, scaling

DEBUG = False


class _State(NamedTuple):
    z: jax.Array
    lam: jax.Array
    opt_state: object
    iteration: jax.Array
    done: jax.Array
    status: jax.Array


def lbfgs(objective, x0, lam0, energy_floor, *, max_iterations, gtol, rtol, ctol, memory, precondition):
    # optax mixes int32 and int64 counters internally; allow that under strict promotion.
    with jax.numpy_dtype_promotion("standard"):
        return _lbfgs(objective, x0, lam0, energy_floor, max_iterations=max_iterations, gtol=gtol,
                      rtol=rtol, ctol=ctol, memory=memory, precondition=precondition)


def _lbfgs(objective, x0, lam0, energy_floor, *, max_iterations, gtol, rtol, ctol, memory, precondition):
    solver = optax.lbfgs(memory_size=memory,
                         linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=40))
    mask = objective.mask
    # The inner test is tighter than the certificate's so that a point that passes it also
    # passes the exact-Hessian check; for inextensible rods tighter still, because the
    # multiplier estimate lam + rho c is only as good as the inner solve.
    inner_rtol = 1e-2 * rtol if not objective.constrained else 1e-6 * rtol
    if precondition:
        _, hessian0 = objective.value_grad_hessian(x0, lam0)
        factor, _, _ = damped_factor(hessian0, scaling(hessian0))
        to_x = lambda z: x0 + factor.solve_upper(z * mask) * mask  # noqa: E731
    else:
        factor = None
        to_x = lambda z: x0 + z * mask  # noqa: E731

    def body(state: _State) -> _State:
        fun = lambda z: objective.value(to_x(z), state.lam)  # noqa: E731
        value, grad_z = optax.value_and_grad_from_state(fun)(state.z, state=state.opt_state)
        finite = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad_z))
        if precondition:
            inner_done = 0.5 * grad_z @ grad_z <= inner_rtol * (jnp.abs(value) + energy_floor)
        else:
            inner_done = jnp.max(jnp.abs(grad_z)) <= gtol
        if objective.constrained:
            c, _ = objective.constraint(to_x(state.z))
            constraint_ok = jnp.max(jnp.abs(c)) <= ctol
        else:
            constraint_ok = jnp.asarray(True)
        out_of_budget = state.iteration >= max_iterations
        stop = (inner_done & constraint_ok) | ~finite | out_of_budget
        update_multipliers = inner_done & ~constraint_ok & ~stop

        updates, opt_state = solver.update(grad_z, state.opt_state, state.z, value=value,
                                           grad=grad_z, value_fn=fun)
        z_next = optax.apply_updates(state.z, updates)
        lam = state.lam
        if objective.constrained:
            lam = jnp.where(update_multipliers, objective.multiplier_update(to_x(state.z), state.lam), lam)
            restart = solver.init(state.z)
            opt_state = jax.tree_util.tree_map(
                lambda fresh, old: jnp.where(update_multipliers, fresh, old), restart, opt_state)
            z_next = jnp.where(update_multipliers, state.z, z_next)
        if DEBUG:
            jax.debug.print("it {i} f {f:.8e} gz2 {g:.3e} c {c:.3e} upd {u}", i=state.iteration, f=value,
                            g=0.5 * grad_z @ grad_z, c=jnp.max(jnp.abs(c)) if objective.constrained else 0.0,
                            u=update_multipliers)
        status = jnp.select([inner_done & constraint_ok, ~finite, out_of_budget],
                            [_status.CONVERGED, _status.NONFINITE, _status.MAX_ITERATIONS],
                            _status.RUNNING)
        return _State(
            z=jnp.where(stop, state.z, z_next),
            lam=lam,
            opt_state=jax.tree_util.tree_map(lambda new, old: jnp.where(stop, old, new), opt_state,
                                             state.opt_state),
            iteration=state.iteration + jnp.where(stop, 0, 1),
            done=stop,
            status=status,
        )

    z0 = jnp.zeros_like(x0)
    state = _State(z=z0, lam=lam0, opt_state=solver.init(z0), iteration=jnp.asarray(0),
                   done=jnp.asarray(False), status=jnp.asarray(_status.RUNNING))
    state = jax.lax.while_loop(lambda s: ~s.done, body, state)
    x = to_x(state.z)
    (f, g_full), hessian_full = objective.derivatives(x, state.lam)
    g, hessian = g_full * mask, hessian_full.pinned(mask)
    pd, decrement_sq, min_eigenvalue = certificate(hessian, g, mask)
    return MinimiseResult(
        x=x, lam=state.lam, iterations=state.iteration, status=state.status, objective=f,
        grad=g, decrement_sq=decrement_sq, min_eigenvalue=min_eigenvalue, positive_definite=pd,
        grad_full=g_full, hessian_full=hessian_full,
    )
