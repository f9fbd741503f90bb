"""Fields along a solved curve, at the nodes, for reporting and plotting.

From node values (N, 3) this computes positions, the Darboux quantities from second-order
(fd2) or spectral (chebyshev) nodal derivatives, the surface's H and K, the stretch, the
axial stress (eq.48a) and the largest residual of the H and K constraints (eqs.24-25).

The stretch is the quantity the inextensibility constraint uses (edge midpoints for fd2,
averaged to the nodes; the nodes themselves for chebyshev), so an inextensible rod
reports 1 to the constraint tolerance. The axial stress of an extensible rod follows eq.48a,
eta = Y / (2 (1 - nu^2)) Lam^-3 (1 - Lam^-2). For an inextensible rod the same role is
played by the constraint's reaction: the multiplier lam of Lam^2 - 1 contributes
d(lam (Lam^2 - 1))/dLam = 2 lam where the stretch term contributes dw/dLam, so
eta = Y / (8 (1 - nu^2)) * 2 lam.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _energy
from ._curve_geometry import darboux


def node_fields(problem: _energy.Problem, nodes, multipliers, kappa_nodes, tau_nodes):
    disc = problem.discretisation
    # `nodes` holds the discretisation's unknowns (node values, or spline control points).
    values = disc.values_at_nodes(nodes, problem.length)
    w, phi = values[:, :2], values[:, 2]
    surface = problem.surface
    geometry = surface.geometry(w[:, 0], w[:, 1])
    dw, ddw = disc.node_derivatives(nodes[:, :2], problem.length)
    frame = darboux(geometry, dw, ddw)
    xyz = geometry.position

    evaluated = _energy.evaluate(problem, nodes)
    (first, g_first, d_first), (_, g_second, d_second), _ = evaluated
    # The stretch where the discretisation measures it (and constrains it), at the nodes.
    points = disc.constraint_samples(nodes[:, :2], nodes[:, 2], problem.length)
    stretch_points = darboux(disc.constraint_geometry(surface, nodes[:, :2], points), points.dw).stretch
    stretch = disc.constraint_to_nodes(stretch_points)

    youngs, nu = problem.youngs_modulus, problem.nu
    if problem.extensible:
        axial_stress = youngs / (2.0 * (1.0 - nu**2)) * stretch**-3 * (1.0 - stretch**-2)
    else:
        axial_stress = youngs / (8.0 * (1.0 - nu**2)) * 2.0 * disc.constraint_to_nodes(multipliers)

    def residuals(g, d):
        h_res = jnp.abs(d.k_n + d.k_n2 - 2.0 * g.mean_curvature)
        k_res = jnp.abs(d.k_n * d.k_n2 - d.tau_g**2 - g.gaussian_curvature)
        return jnp.max(h_res), jnp.max(k_res)

    h_nodes, k_nodes = residuals(geometry, frame)
    h_first, k_first = residuals(g_first, d_first)
    parts, weights = _energy.densities(problem, evaluated)
    energy_parts = {k: jnp.sum(weights[k] * parts[k]) / problem.length for k in _energy.ENERGY_PARTS}
    energy = sum(energy_parts.values())
    return dict(
        s=disc.nodes(problem.length, problem.nodes),
        u=w[:, 0],
        v=w[:, 1],
        phi=phi,
        xyz=xyz,
        stretch=stretch,
        k_g=frame.k_g,
        k_n=frame.k_n,
        k_n2=frame.k_n2,
        tau_g=frame.tau_g,
        H=geometry.mean_curvature,
        K=geometry.gaussian_curvature,
        axial_stress=axial_stress,
        kappa_bar=kappa_nodes,
        tau_bar=tau_nodes,
        h_residual=jnp.maximum(h_nodes, h_first),
        k_residual=jnp.maximum(k_nodes, k_first),
        energy_parts=energy_parts,
        energy=energy,
        # eq.23a is undefined here (a singular point, a collapsed element, or overflow).
        degenerate=_energy.is_degenerate(evaluated) | ~jnp.isfinite(energy),
    )


def curve_fields(scene, u, v, phi, discretisation=None):
    """Fields of any discrete curve on the scene's surface (no solve): a dict with s, xyz,
    stretch, k_g, k_n, k_n2, tau_g, H, K, energy parts and the H/K residuals.

    The arrays u, v, phi hold node values (shape (N,)) of the given discretisation.
    """
    from . import _checks
    from . import _discretisation as disc_mod

    discretisation = disc_mod.DEFAULT_DISCRETISATION if discretisation is None else discretisation
    _checks.require_x64()
    _checks.one_of("discretisation", discretisation, disc_mod.DISCRETISATIONS)
    nodes = jnp.stack([jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float),
                       jnp.asarray(phi, dtype=float)], axis=1)
    _checks.node_count("number of nodes", nodes.shape[0], disc_mod.get(discretisation).min_nodes)
    return _curve_fields_compiled(scene, nodes, discretisation)


def _curve_fields(scene, nodes, discretisation):
    from . import _discretisation as disc_mod
    from ._energy import make_problem

    disc = disc_mod.get(discretisation)
    n = nodes.shape[0]
    problem = make_problem(scene, n, disc)
    s_nodes = disc.nodes(scene.reference.length, n)
    multipliers = jnp.zeros(disc.constraint_count(n))
    unknowns = disc.unknowns_from_values(nodes, scene.reference.length)
    return node_fields(problem, unknowns, multipliers, scene.reference.kappa_at(s_nodes),
                       scene.reference.tau_at(s_nodes))


_curve_fields_compiled = jax.jit(_curve_fields, static_argnames=("discretisation",))
