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

from . import _atlas, _compilation, _energy
from ._curve_geometry import darboux


def node_fields(problem: _energy.Problem, nodes, multipliers, kappa_nodes, tau_nodes):
    disc = problem.discretisation
    # `nodes` holds the discretisation's unknowns (node values, or spline control points).
    values = disc.values_at_nodes(nodes, problem.length)
    w, phi = values[:, :2], values[:, 2]
    surface = problem.surface
    geometry = surface.geometry(w[:, 0], w[:, 1])
    per_node_charts = surface.atlas and _atlas.per_node(problem)
    if per_node_charts:  # each node's derivatives in its own chart, node 0's in node 1's (issue 16)
        dw, ddw, w0 = _atlas.node_derivatives(surface, nodes[:, :2], problem.length)
        first_node = surface.geometry(w0[0], w0[1])
        geometry = jax.tree_util.tree_map(lambda a, b: a.at[0].set(b), geometry, first_node)
    else:
        dw, ddw = disc.node_derivatives(nodes[:, :2], problem.length)
    frame = darboux(geometry, dw, ddw)
    xyz = geometry.position

    evaluated = _energy.evaluate(problem, nodes)
    (first, g_first, d_first), (_, g_second, d_second), _ = evaluated
    # The stretch where the discretisation measures it (and constrains it), at the nodes.
    if per_node_charts:  # fd2 constrains the stretch at its first samples
        stretch_points = d_first.stretch
    else:
        points = disc.constraint_samples(nodes[:, :2], nodes[:, 2], problem.length)
        stretch_points = darboux(disc.constraint_geometry(surface, nodes[:, :2], points), points.dw).stretch
    stretch = disc.constraint_to_nodes(stretch_points)
    if surface.atlas:  # u, v are reported in the surface's own chart, unwrapped along the curve
        w = jnp.stack(surface.in_primary(w[:, 0], w[:, 1]), axis=1)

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


def curve_fields(scene, u, v, phi, discretisation=None, chart=0):
    """Fields of any discrete curve on the scene's surface (no solve): a dict with s, xyz,
    stretch, k_g, k_n, k_n2, tau_g, H, K, energy parts and the H/K residuals.

    The arrays u, v, phi hold node values (shape (N,)) of the given discretisation; on a
    surface with charts they are in chart `chart` (0: the surface's own), and the fields,
    u and v included (reported in chart 0), do not depend on it.
    """
    from . import _checks
    from . import _discretisation as disc_mod

    discretisation = disc_mod.DEFAULT_DISCRETISATION if discretisation is None else discretisation
    _checks.require_x64()
    _checks.one_of("discretisation", discretisation, disc_mod.DISCRETISATIONS)
    nodes = jnp.stack([jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float),
                       jnp.asarray(phi, dtype=float)], axis=1)
    _checks.node_count("number of nodes", nodes.shape[0], disc_mod.get(discretisation).min_nodes)
    if not (isinstance(chart, int) and 0 <= chart < scene.surface.chart_count):
        raise ValueError(f"chart must be a chart index in [0, {scene.surface.chart_count}), got {chart!r}.")
    return _curve_fields_compiled(scene, nodes, discretisation, chart)


def _curve_fields(scene, nodes, discretisation, chart=0):
    from . import _discretisation as disc_mod
    from ._energy import make_problem

    disc = disc_mod.get(discretisation)
    n = nodes.shape[0]
    problem = make_problem(scene, n, disc)
    s_nodes = disc.nodes(scene.reference.length, n)
    multipliers = jnp.zeros(disc.constraint_count(n))
    unknowns = disc.unknowns_from_values(_atlas.chart_values(problem, nodes, chart), scene.reference.length)
    return node_fields(problem, unknowns, multipliers, scene.reference.kappa_at(s_nodes),
                       scene.reference.tau_at(s_nodes))


_curve_fields_compiled = _compilation.jit(_curve_fields, static_argnames=("discretisation", "chart"))


# Fields that keep their values whatever the status: the reference and the sample positions.
KEPT_FIELDS = ("s", "kappa_bar", "tau_bar")


def blank_meaningless(fields, status):
    """`fields` (the dict of `node_fields`, without "degenerate") with every geometric value,
    the energy and its parts NaN where `status` (traced) says the final nodes are no state
    of the rod: the curve met a singular point (5), the arithmetic overflowed (3), or the
    start was not resolved and the solver ran off (8, values such as 1e56)."""
    from . import _status

    meaningless = ((status == _status.NONFINITE) | (status == _status.DEGENERATE)
                   | (status == _status.UNRESOLVED_START))

    def blank(value):
        return jnp.where(meaningless, jnp.nan, value)

    return {k: (v if k in KEPT_FIELDS or v is None else jax.tree_util.tree_map(blank, v))
            for k, v in fields.items()}
