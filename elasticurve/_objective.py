"""The function the solvers minimise, on a flat vector of node values.

x is node-major, shape (3N,): x[3i:3i+3] = (u_i, v_i, phi_i), or (2N,) with (u_i, v_i)
when the scene has kbar = 0 and phi has been eliminated (`Problem.twist_eliminated`).
`mask` is 0 on the tether's u_0, v_0 (fixed) and 1 elsewhere. Extensible rods minimise E(x). Inextensible rods
minimise the augmented Lagrangian

    L(x; lam) = E(x) + sum_k w_k [ lam_k c_k(x) + (rho / 2) c_k(x)^2 ],   c_k = Lam_k^2 - 1,

whose multipliers the solver updates (lam <- lam + rho c) until c = 0 to tolerance: an
exact constraint at convergence, not a penalty. For extensible rods lam has length 0.
A configuration that touches a singular point of the surface parametrisation, or where an
element collapses (Lam = 0), has value NaN so that line searches step back from it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _atlas, _edge_march, _energy, _spline_hessian
from . import _discretisation as disc_mod
from ._curve_geometry import squared_length
from ._hessian import banded_hessian, dense_hessian, stencil_derivatives
from ._linalg import BlockTridiagonal, Dense

# Gauss-Newton projections of the spline retraction (`Objective._retract_spline`): two where
# the stretch is sampled at the Gauss points (one left the stiff saddle rod at 28 iterations
# against 9), one where Lam = 1 is imposed (a square system: one pass took the same
# iterations on every stiff rod); benchmarks/README.md, spline_cost.py.
RETRACTION_ITERATIONS = 2
RETRACTION_ITERATIONS_AT_CONSTRAINTS = 1
# How the control points move at the Gauss points: "both" coordinates (u, v), damped
# by 1e-10 of the largest diagonal of J^T J; along the "tangent" only; or in each control
# point's "frame" (unit tangent t and the coordinate normal (-t_v, t_u)), the normal moves
# damped by FRAME_NORMAL_DAMPING of the largest diagonal. Tangential and frame moves take
# fewer Newton iterations (3 against 4 on the default scene, the Newton decrements of fd2
# to two digits; 8 against 10 on the saddle helix; 9 against 12 on the stiff saddle rod) but
# send the torus convergence study of issue 15 onto two branches, and tangential moves once
# tore cylinder kbar=10 taubar=10 (benchmarks/README.md, spline_cost.py). The 1e-10 damping
# of "both" is not idle: J^T J is that ill-conditioned, and in the frame with the same 1e-10
# on the normal moves alone the default scene's decrements are the tangential ones. Where
# Lam = 1 is imposed the moves are tangential.
RETRACTION_MOVES = "both"
FRAME_NORMAL_DAMPING = 1e-4


class Objective(eqx.Module):
    problem: _energy.Problem
    tether_values: jax.Array  # (3N,) values that masked entries are pinned to
    mask: jax.Array  # (3N,)
    rho: jax.Array  # augmented-Lagrangian weight
    heading: jax.Array  # (2,) unit chart direction of the start's tangent at the tether (`holds_heading`)
    linear_solver: str = eqx.field(static=True)  # "banded" or "dense"
    block_nodes: int = eqx.field(static=True)

    @property
    def components(self) -> int:
        return 2 if self.problem.twist_eliminated else 3

    @property
    def constrained(self) -> bool:
        return not self.problem.extensible

    @property
    def n_constraints(self) -> int:
        if not self.constrained:
            return 0
        return self.problem.discretisation.constraint_count(self.problem.nodes)

    @property
    def holds_heading(self) -> bool:
        """Whether Newton keeps the tether heading: the spline or Chebyshev on an umbilic
        surface.

        On a sphere or a plane (umbilic everywhere, so b = H a with constant H) rotating the
        rod about the tether's normal is a symmetry of eq.23a, and the heading at the
        tether a flat direction of every equilibrium. The spline's and Chebyshev's discrete
        energies break it below the Hessian's rounding (the spline's smallest scaled
        eigenvalue there is 1e-15 to 5e-12, of either sign), so Newton slides along the
        orbit with steps its model cannot size, to the iteration limit (benchmarks/README.md,
        issue 15). Holding the heading picks one rod of the orbit, the start's, and leaves
        no flat direction. The tangent at the tether is a fixed sum of the unknowns
        (`start_tangent_weights`: P_1 - P_0 for the clamped spline, row 0 of the
        differentiation matrix for Chebyshev), so the heading is held by one linear
        condition on the steps (`step_space`). fd2 does not slide there and keeps every
        unknown free."""
        return holds_heading(self.problem.surface, self.problem.discretisation)

    def _tangent_weights(self):
        """The weights (m,) of the first m nodes' unknowns whose sum is along the tangent at
        the tether (`start_tangent_weights`, up to its last nonzero one), NumPy."""
        weights = np.asarray(self.problem.discretisation.start_tangent_weights(self.problem.nodes))
        return weights[:int(np.flatnonzero(weights)[-1]) + 1]

    def _heading_normal(self):
        """The unit normal c of the steps' condition c . step = 0 (the tangent at the tether
        keeps its direction `heading`), on the first m unknowns that enter it, m a multiple
        of the components (two nodes for the spline, all for Chebyshev)."""
        weights = jnp.asarray(self._tangent_weights()).at[0].set(0.0)  # the tether does not move
        used = weights.shape[0]
        across = jnp.stack([-self.heading[1], self.heading[0]])
        normal = jnp.zeros((used, self.components)).at[:, :2].set(weights[:, None] * across[None, :]).reshape(-1)
        return normal / jnp.linalg.norm(normal)

    def heading_condition(self, x, direction):
        """The held heading's condition on unknowns x with the tether's own values (traced):
        zero where the tangent at the tether points along `direction` (unit, in the curve's
        chart). Its gradient in the free unknowns is `_heading_normal`; its derivative in
        the scene (through the tether and the direction the scene gives) is what the
        envelope theorem needs with the held heading's multiplier (`heading_reaction`)."""
        weights = self._tangent_weights()
        across = jnp.stack([-direction[1], direction[0]])
        tangent = jnp.asarray(weights) @ self.nodes(x)[:weights.shape[0], :2]
        # scaled as `_heading_normal` (unit over the free unknowns: |across| = 1)
        return across @ tangent / np.linalg.norm(weights[1:])

    def heading_reaction(self, g_full):
        """The multiplier mu of the held heading from the gradient with every unknown free,
        g_full: at a minimum of the held problem the free gradient is -mu along the
        condition's normal, so mu = -normal . g_full (the normal is zero on the tether)."""
        normal = self._heading_normal()
        return -(normal @ g_full[:normal.shape[0]])

    @property
    def heading_unknown(self) -> int:
        """The unknown of `step_space` that the held heading pins: node 1's v, which the
        reflection swaps with the condition's normal."""
        return self.components + 1

    def _heading_basis(self):
        """The Householder reflection T of the first m unknowns that swaps node 1's v with the
        condition's normal: in T's coordinates the condition pins that one unknown. It is
        the identity on the tether's and every phi entry, and its own inverse."""
        normal = self._heading_normal()
        m = normal.shape[0]
        pinned = jnp.zeros(m).at[self.heading_unknown].set(1.0)
        mirror = normal - pinned
        size = mirror @ mirror
        return jnp.eye(m) - 2.0 * jnp.outer(mirror, mirror) / jnp.where(size > 0, size, 1.0)

    def step_coordinates(self, g_full, hessian_full):
        """(gradient, Hessian, mask) in the unknowns Newton steps in, with nothing pinned
        yet: with `holds_heading` the first unknowns reflected so that one of them is along
        the heading condition's normal, and the mask zero there as on the tether. (The
        outer loop over the tether needs the pinned rows; `step_space` pins them.)"""
        if not self.holds_heading:
            return g_full, hessian_full, self.mask
        basis = self._heading_basis()
        m = basis.shape[0]
        mask = self.mask.at[self.heading_unknown].set(0.0)
        return g_full.at[:m].set(basis.T @ g_full[:m]), hessian_full.congruent(basis), mask

    def step_space(self, g_full, hessian_full):
        """(gradient, Hessian, mask) in the unknowns Newton steps in: `step_coordinates`
        with the masked rows of the gradient zero and of the Hessian the identity. A step
        there goes back by `from_step_space`."""
        g, hessian, mask = self.step_coordinates(g_full, hessian_full)
        return g * mask, hessian.pinned(mask), mask

    def from_step_space(self, vector):
        """A vector of `step_space`'s unknowns in x's (and, the reflection being its own
        inverse, one of x's in `step_space`'s)."""
        if not self.holds_heading:
            return vector
        basis = self._heading_basis()
        m = basis.shape[0]
        return vector.at[:m].set(basis @ vector[:m])

    def _keep_heading(self, x, y):
        """y projected onto the steps from x that hold the heading (a retraction leaves it at
        second order)."""
        normal = self._heading_normal()
        m = normal.shape[0]
        return y.at[:m].add(-normal * (normal @ (y[:m] - x[:m])))

    def nodes(self, x):
        # Pinned entries always come from tether_values, so no solver can move the tether.
        return self._node_array(jnp.where(self.mask > 0, x, self.tether_values))

    def _node_array(self, x):
        x = x.reshape(-1, self.components)
        if self.problem.twist_eliminated:
            # phi does not enter the reduced energy; a zero column keeps one energy code path.
            x = jnp.concatenate([x, jnp.zeros((x.shape[0], 1))], axis=1)
        return x

    def energy(self, x):
        return _energy.total_energy(self.problem, self.nodes(x))

    def constraint(self, x):
        return _energy.constraint_values(self.problem, self.nodes(x))

    def value(self, x, lam):
        return self._value_of_nodes(self.nodes(x), lam)

    def _value_of_nodes(self, nodes, lam):
        if not self.constrained:
            return _energy.total_energy(self.problem, nodes)
        value, c, weight = _energy.energy_and_constraint(self.problem, nodes)
        return value + self.constraint_term(c, weight, lam)

    def constraint_term(self, c, weight, lam):
        """The augmented Lagrangian's part sum w (lam c + rho c^2 / 2) of constraint values c."""
        return jnp.sum(weight * (lam * c + 0.5 * self.rho * c**2))

    def merit(self, x, lam):
        """The value, or +inf where some element is stretched past the convex range of
        eq.23a's stretching energy. (1 - Lam^-2)^2 is concave beyond Lam^2 = 5/3 and bounded
        as Lam grows, so past that point one element can take an unbounded stretch at a
        bounded cost: the discrete rod tears. Newton's line search refuses such trial steps.
        Value and stretch come from one evaluation of the curve."""
        if self.constrained:
            return self.value(x, lam)
        value, c, _ = _energy.energy_and_constraint(self.problem, self.nodes(x))
        return jnp.where(jnp.max(c) <= _energy.CONVEX_STRETCH_SQ - 1.0, value, jnp.inf)

    def derivatives(self, x, lam):
        """((value, gradient), Hessian) at x with every unknown free, the tether's u_0, v_0
        included (the outer loop over the tether needs those rows): by sample point for the
        spline, by window of three nodes for fd2 (charts too), else `coloured_derivatives`.
        Kept banded, or densified for a dense solve. x's pinned entries must hold the tether
        (every solver keeps them so)."""
        disc = self.problem.discretisation
        if isinstance(disc, disc_mod.Spline):
            # Each spline term depends on the curve's values at one sample point: the Hessian
            # is B^T (point Hessians) B, 8 products of the point density instead of 21
            # coloured products of the energy (benchmarks/README.md, spline_cost.py).
            return _spline_hessian.derivatives(self, x, lam)
        if _energy.has_stencil_terms(self.problem):
            # fd2: a sum of three-node windows (with charts, each in its centre node's chart),
            # each window's 9 x 9 Hessian from 9 products of the window alone, added into the
            # band (`_hessian.stencil_derivatives`): the same matrix as 15 coloured products of
            # the whole energy, 10-21 % faster solves (benchmarks/stencil_hessian.py).
            return stencil_derivatives(self, x, lam)
        return self.coloured_derivatives(x, lam)

    def coloured_derivatives(self, x, lam):
        """`derivatives` from one linearisation of the gradient: coloured Hessian-vector
        products of the whole energy (banded discretisations), or 3N products (dense ones)."""
        disc = self.problem.discretisation
        value_and_grad = jax.value_and_grad(lambda y: self._value_of_nodes(self._node_array(y), lam))
        free = jnp.ones_like(self.mask)
        if not disc.banded:
            return dense_hessian(value_and_grad, x, free)
        bandwidth = disc.bandwidth
        primal, banded = banded_hessian(value_and_grad, x, free, bandwidth,
                                        max(self.block_nodes, bandwidth), self.components)
        if self.linear_solver == "dense":
            return primal, Dense(banded.to_dense())
        return primal, banded

    def value_grad_hessian(self, x, lam):
        """((value, masked gradient), masked Hessian): `derivatives` with the tether pinned
        (its rows and columns replaced by the identity), what the inner solvers factor."""
        (value, grad), hessian = self.derivatives(x, lam)
        return (value, grad * self.mask), hessian.pinned(self.mask)

    def hessian_placeholder(self):
        """A zero matrix of the type and shapes `value_grad_hessian` returns, made without
        tracing the energy (a loop carry's initial value)."""
        size = self.problem.nodes * self.components
        disc = self.problem.discretisation
        if not disc.banded or self.linear_solver == "dense":
            return Dense(jnp.zeros((size, size)))
        bandwidth = disc.bandwidth
        block = max(self.block_nodes, bandwidth) * self.components
        blocks = -(-self.problem.nodes // max(self.block_nodes, bandwidth))
        return BlockTridiagonal(jnp.zeros((blocks, block, block)), jnp.zeros((blocks - 1, block, block)), size)

    def edge_stretch(self, x):
        """Stretch of every edge (fd2): the quantity the stiff stretch term, or the
        inextensibility constraint, acts on."""
        w = self.nodes(x)[:, :2]
        a_uu, a_uv, a_vv = self.problem.surface.first_form(w[:, 0], w[:, 1])
        # The metric at the midpoints is the average of its end nodes', as in the energy.
        a_uu, a_uv, a_vv = (0.5 * (a[1:] + a[:-1]) for a in (a_uu, a_uv, a_vv))
        du, dv = (w[1:, 0] - w[:-1, 0]), (w[1:, 1] - w[:-1, 1])
        ds = self.problem.length / (self.problem.nodes - 1)
        du, dv = du / ds, dv / ds
        return jnp.sqrt(squared_length(a_uu, a_uv, a_vv, du, dv))

    def retract(self, x, step):
        """x + step, with every edge's stretch set to its linearised prediction.

        A straight Newton step rotates edges and so lengthens them by O(angle^2); where
        stretching is stiff (small gamma, or the inextensibility penalty) that spurious
        stretch dominates the energy change and the line search crawls along the curved
        valley Lam = const. Marching from the tether, each new edge keeps the direction of
        the step's edge but the length that makes its stretch equal Lam + dLam[step]
        (three scalar Newton iterations against the averaged metric). The change is second
        order in the step, so Newton's quadratic convergence is kept. This is fd2's; the spline
        keeps its own stretch instead (`_retract_spline`).
        """
        disc = self.problem.discretisation
        if not disc.banded:  # collocation: every node moves every sample, nothing to march along
            return x + step
        if isinstance(disc, disc_mod.Spline):
            retracted = self._retract_spline(x, step)
            return self._keep_heading(x, retracted) if self.holds_heading else retracted
        if self.problem.surface.atlas:  # each edge in its second node's chart, as fd2 evaluates it (issue 16)
            return _atlas.retract(self, x, step)
        n, c = self.problem.nodes, self.components
        target, d_target = jax.jvp(self.edge_stretch, (x,), (step,))
        target = target + d_target
        moved = (x + step).reshape(n, c)
        w_new = moved[:, :2]
        edges = w_new[1:] - w_new[:-1]
        ds = self.problem.length / (n - 1)
        surface = self.problem.surface

        def march(carry, inputs):
            w_i, a_i = carry
            edge, want = inputs
            w_next = _edge_march.next_node(surface, w_i, a_i, edge, want, ds)
            return (w_next, _edge_march.metric_at(surface, w_next)), w_next

        w0 = w_new[0]
        _, rest = jax.lax.scan(march, (w0, _edge_march.metric_at(surface, w0)), (edges, target))
        retracted = moved.at[1:, :2].set(rest).reshape(-1)
        return jnp.where(self.mask > 0, retracted, x + step)

    def _retract_spline(self, x, step):
        """x + step, moved so that Lam^2 where the spline's energy acts on it (the
        constraint points of an inextensible rod, else the stretch samples of the energy)
        equals its linearised prediction, in the least-squares sense.

        The spline's stretch is not the control polygon's: each sample's stretch depends on
        degree + 1 control points. So the control points but the tether's move (along the
        curve's tangent at their nodes, or see RETRACTION_MOVES) by Gauss-Newton projections
        a: (J^T J) a = J^T r,
        r = prediction - Lam^2(x + step), RETRACTION_ITERATIONS of them
        (RETRACTION_ITERATIONS_AT_CONSTRAINTS where Lam = 1 is imposed). J^T J is banded
        (half-bandwidth 3) and assembled from each point's gradient of Lam^2 in (w, w')
        (`_spline_hessian.stretch_rows`: no Hessian-vector products), factorised in O(N).
        r is O(step^2), so the change is second order and Newton's quadratic convergence is
        kept.
        """
        from . import _spline_hessian

        problem = self.problem
        n, c = problem.nodes, self.components
        disc = problem.discretisation
        free = jnp.ones((n, 2)).at[0].set(0.0)  # the tether's control point stays
        at_constraints = self.constrained or disc.stretch_at_constraints

        def stretch_sq(w):
            if at_constraints:
                return _energy.constraint_stretch(problem, w).lam_sq
            return _energy.sample_stretch_squared(problem, w)

        w_x = self.nodes(x)[:, :2]
        moved = (x + step).reshape(n, c)
        w_step = (moved[:, :2] - w_x) * free
        lam_sq, d_lam_sq = jax.jvp(stretch_sq, (w_x,), (w_step,))
        target = lam_sq + d_lam_sq
        # Where Lam = 1 is imposed (N - 1 points), each control point moves along the curve's
        # unit tangent at its node, as fd2's nodes move along their edges: N - 1 unknowns for
        # N - 1 conditions. At the 3(N - 3) Gauss points of the stretch term the moves are
        # RETRACTION_MOVES: tangential (least squares), or both coordinates with a damping
        # of 1e-10 of the largest diagonal for the normal directions, which change Lam only
        # at second order.
        tangential = at_constraints or RETRACTION_MOVES == "tangent"
        in_frame = not tangential and RETRACTION_MOVES == "frame"
        k = 1 if tangential else 2
        free_k = free[:, :k]

        def project(carry, _):
            w_trial, ok = carry
            values, rows, first = _spline_hessian.stretch_rows(problem, w_trial, at_constraints)
            if tangential or in_frame:
                tangent, _ = disc.node_derivatives(w_trial, problem.length)
                tangent = tangent / jnp.maximum(jnp.linalg.norm(tangent, axis=1, keepdims=True), 1e-300)
                # (N, 2 coordinates, k directions): the tangent, and for frame moves the normal
                frame = tangent[:, :, None] if tangential else jnp.stack(
                    [tangent, jnp.stack([-tangent[:, 1], tangent[:, 0]], axis=1)], axis=2)
                index = first[:, None] + np.arange(_spline_hessian.SUPPORT)[None, :]
                rows = jnp.einsum("qka,qkad->qkd", rows, frame[index])  # J along the moves
            matrix = _spline_hessian.normal_matrix(rows, first, n, k).pinned(free_k.reshape(-1))
            largest = jnp.max(matrix.diagonal())
            if in_frame:
                damping = jnp.array([1e-14, FRAME_NORMAL_DAMPING]) * largest
                matrix = matrix.add_diagonal((free_k * damping).reshape(-1))
            elif not tangential:
                matrix = matrix.add_diagonal(1e-10 * largest * free_k.reshape(-1))
            factor, ok_k = matrix.cholesky()
            rhs = _spline_hessian.transpose_rows(rows, first, target - values, n) * free_k
            a = factor.solve(rhs.reshape(-1)).reshape(n, k) * free_k
            moves = jnp.einsum("nad,nd->na", frame, a) if (tangential or in_frame) else a
            return (w_trial + moves, ok & ok_k), None

        (w_new, ok), _ = jax.lax.scan(project, (w_x + w_step, jnp.asarray(True)), None,
                                      length=RETRACTION_ITERATIONS_AT_CONSTRAINTS if at_constraints
                                      else RETRACTION_ITERATIONS)
        retracted = moved.at[:, :2].set(w_new).reshape(-1)
        good = ok & jnp.all(jnp.isfinite(retracted))
        return jnp.where((self.mask > 0) & good, retracted, x + step)

    def multiplier_update(self, x, lam):
        """First-order update lam + rho c; the effective multiplier at convergence."""
        c, _ = self.constraint(x)
        return lam + self.rho * c


# Whether the spline and Chebyshev hold the tether heading on umbilic surfaces (read at trace
# time; False only for benchmarks/held_heading.py's free-heading runs, in a cache directory of
# their own).
HOLD_HEADING = True


def holds_heading(surface, discretisation) -> bool:
    """`Objective.holds_heading` from the surface and the discretisation alone (static)."""
    return HOLD_HEADING and surface.umbilic and isinstance(discretisation, (disc_mod.Spline, disc_mod.Chebyshev))


# Augmented-Lagrangian weight, relative to the bending energy scale of the scene. The
# multiplier error shrinks by ~ bending / (rho + bending) per update, so a weight 1e3
# times the bending scale converges the constraint in a few updates, and because it
# scales with the bending terms the iteration count does not depend on gamma.
AL_RELATIVE_WEIGHT = 1e3


def al_weight(problem):
    """The inextensibility weight rho used by `solve` for this problem."""
    return AL_RELATIVE_WEIGHT * problem.energy_scale


def tether_mask(nodes: int, components: int):
    """(nodes * components,) ones, zero on the tether's u_0 and v_0 (pinned)."""
    return jnp.ones((nodes, components)).at[0, 0].set(0.0).at[0, 1].set(0.0).reshape(-1)


def make_objective(problem, x0, *, rho, linear_solver, block_nodes):
    """The objective of `problem`, pinned at the tether; x0 holds (N, 3) or flat node values."""
    n = problem.nodes
    components = 2 if problem.twist_eliminated else 3
    x0 = x0.reshape(n, -1)[:, :components]
    mask = tether_mask(n, components)
    tether = _atlas.pinned_tether(problem, x0)
    pinned = x0.at[0, :2].set(tether)
    heading = np.zeros(2)  # read only where the heading is held
    if holds_heading(problem.surface, problem.discretisation):  # the start's, in the curve's chart
        tangent = jnp.asarray(problem.discretisation.start_tangent_weights(n)) @ pinned[:, :2]
        size = jnp.linalg.norm(tangent)
        heading = jnp.where(size > 0, tangent / jnp.where(size > 0, size, 1.0), jnp.array([1.0, 0.0]))
    pinned = pinned.reshape(-1)
    return Objective(problem, pinned, mask, jnp.asarray(rho, dtype=float), jnp.asarray(heading), linear_solver,
                     block_nodes)
