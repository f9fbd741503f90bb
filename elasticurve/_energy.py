"""The reduced 1D energy eq.23a, normalised by Sigma = Y h W L / 8, on node arrays.

    E/Sigma = (1/L) int_0^L ds [ (1 - 1/Lam^2)^2                                  stretch
              + (h^2/3) (k_N - kbar sin(phi)/Lam^2)^2                             bend_n
              + (h^2/3) 2/(1+nu) (tau_g - (taubar - dphi/ds)/Lam)^2               twist
              + (W^2/3) (k_g - kbar cos(phi)/Lam^2)^2 ]                           bend_g

s is the reference arc length. Twist convention: dphi/ds is taken per unit *reference*
length and the reference geodesic torsion taubar_g = taubar - dphi/ds (eq.29) is rescaled
to the current frame by 1/Lam, as eqs.20-22 rescale every reference quantity; eq.23
prints dphi/ds per current length, which agrees when Lam = 1.

Inextensible rods (`Rod(extensible=False)`) have no stretch term and Lam = 1 in the
reference rescalings; Lam = 1 itself is imposed as a constraint by the solver
(`constraint_values`), never by dropping the term alone (PHYSICS.md).

`Problem` is the internal, solver-ready form of a scene at a fixed node count: the
reference curvatures are evaluated once at the sample positions, so the energy itself
never calls kbar(s) or taubar(s).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _atlas, _checks, _compilation
from . import _discretisation as disc_mod
from ._curve_geometry import darboux, squared_length
from ._scene import Scene
from ._surface import Surface, midpoint_geometry, slice_geometry

ENERGY_PARTS = ("stretch", "bend_g", "bend_n", "twist")
# Energies below ENERGY_FLOOR * energy_scale are resolved absolutely, not relatively.
ENERGY_FLOOR = 1e-4
# The stretching energy (1 - Lam^-2)^2 has its inflection at Lam^2 = 5/3 (Lam ~ 1.29):
# beyond it the energy is concave, and bounded as Lam grows (see Objective.merit).
CONVEX_STRETCH_SQ = 5.0 / 3.0
# A stretch below this is a collapsed element: the curve has no tangent there.
COLLAPSED_STRETCH = 1e-150


class Problem(eqx.Module):
    """A scene at a fixed node count and discretisation, ready for the solvers: the
    reference curvatures are sampled here once (kbar(s) of a parametric curve costs a
    Newton solve per sample), and every stage of a solve takes it as it is."""

    surface: Surface
    length: jax.Array
    bend_n_modulus: jax.Array  # h^2/3
    bend_g_modulus: jax.Array  # W^2/3
    twist_factor: jax.Array  # 2/(1+nu)
    kappa_first: jax.Array  # kbar at the first-order samples
    tau_first: jax.Array
    kappa_second: jax.Array  # kbar at the k_g samples
    kappa_nodes: jax.Array  # kbar and taubar at the nodes, for the fields
    tau_nodes: jax.Array
    tether: jax.Array  # (2,)
    heading: jax.Array
    nu: jax.Array
    youngs_modulus: jax.Array
    nodes: int = eqx.field(static=True)
    extensible: bool = eqx.field(static=True)
    discretisation: object = eqx.field(static=True)
    # kbar = 0 everywhere: phi enters only through the twist term, which phi' = taubar -
    # Lam tau_g zeroes exactly, so phi is dropped from the unknowns (see `twist_rate`).
    twist_eliminated: bool = eqx.field(static=True, default=False)

    @property
    def energy_scale(self):
        """Bending energy of a unit-sized curvature mismatch, max(h, W)^2 kappa_s^2 / 3, with
        kappa_s = max(|kbar|, |taubar|, 1/L): the floor of energy tolerances when E -> 0."""
        curvature = jnp.maximum(
            jnp.maximum(jnp.max(jnp.abs(self.kappa_first)), jnp.max(jnp.abs(self.tau_first))),
            1.0 / self.length,
        )
        return jnp.maximum(self.bend_n_modulus, self.bend_g_modulus) * curvature**2

    @property
    def energy_floor(self):
        """Absolute part of the energy tolerance: tolerances are rtol (|E| + floor), so E is
        resolved to rtol relative down to energies 1e-4 of `energy_scale`, and absolutely
        (to rtol 1e-4 energy_scale) below that."""
        return ENERGY_FLOOR * self.energy_scale


def make_problem(scene: Scene, nodes: int, discretisation, twist_eliminated: bool = False) -> Problem:
    length = scene.reference.length
    h, w = scene.rod.cross_section(length)
    s_first, s_second = discretisation.sample_positions(length, nodes)
    s_nodes = discretisation.nodes(length, nodes)
    return Problem(
        surface=scene.surface,
        length=length,
        bend_n_modulus=h**2 / 3.0,
        bend_g_modulus=w**2 / 3.0,
        twist_factor=2.0 / (1.0 + scene.rod.nu),
        kappa_first=scene.reference.kappa_at(s_first),
        tau_first=scene.reference.tau_at(s_first),
        kappa_second=scene.reference.kappa_at(s_second),
        kappa_nodes=scene.reference.kappa_at(s_nodes),
        tau_nodes=scene.reference.tau_at(s_nodes),
        tether=scene.tether,
        heading=scene.heading,
        nu=scene.rod.nu,
        youngs_modulus=scene.rod.youngs_modulus,
        nodes=nodes,
        extensible=scene.rod.extensible,
        discretisation=discretisation,
        twist_eliminated=twist_eliminated,
    )


class StretchSamples(NamedTuple):
    """Where the stretch term (and, for inextensible rods, Lam = 1) is evaluated."""

    lam_sq: jax.Array  # Lam^2 (m,)
    weight: jax.Array  # quadrature weights (m,), in units of length


def evaluate(problem: Problem, nodes):
    """Samples, surface geometry and Darboux quantities of the discrete curve.

    `nodes` has shape (N, 3): columns u, v, phi. Returns (first, second, stretch): first
    and second are tuples (samples, geometry, darboux), the same points for collocation;
    stretch is a `StretchSamples`, the first samples' stretch unless the discretisation
    samples the stretch term where it constrains Lam = 1 (`stretch_at_constraints`: the
    spline's N-1 points, against membrane locking).
    """
    if problem.surface.atlas and _atlas.per_node(problem):  # nodes in several charts (issue 16): fd2
        (first, g_first, d_first), evaluated_second = _atlas.evaluate(problem, nodes)
        stretch = StretchSamples(d_first.stretch**2, first.weight)
        return (first, g_first, d_first), evaluated_second, stretch
    w, phi = nodes[:, :2], nodes[:, 2]
    disc = problem.discretisation
    first, second = disc.samples(w, phi, problem.length)
    g_first, g_second = disc.sample_geometry(problem.surface, w, first, second)
    umbilic = problem.surface.umbilic
    d_first = darboux(g_first, first.dw, umbilic=umbilic)
    d_second = darboux(g_second, second.dw, second.ddw, umbilic=umbilic)
    if disc.stretch_at_constraints:
        stretch = constraint_stretch(problem, w)
    else:
        stretch = StretchSamples(d_first.stretch**2, first.weight)
    return (first, g_first, d_first), (second, g_second, d_second), stretch


def sample_stretch_squared(problem: Problem, w):
    """Lam^2 at the first samples of the energy, from the coordinates w (N, 2) alone."""
    first, _ = problem.discretisation.samples(w, jnp.zeros(w.shape[0]), problem.length)
    a_uu, a_uv, a_vv = problem.surface.first_form(first.w[:, 0], first.w[:, 1])
    return squared_length(a_uu, a_uv, a_vv, first.dw[..., 0], first.dw[..., 1])


def constraint_stretch(problem: Problem, w):
    """Lam^2 at the discretisation's constraint points and their weights, from the
    coordinates w (N, 2) alone and the metric alone (the stretch needs no curvature of X)."""
    points = problem.discretisation.constraint_samples(w, None, problem.length)
    a_uu, a_uv, a_vv = problem.surface.first_form(points.w[:, 0], points.w[:, 1])
    return StretchSamples(squared_length(a_uu, a_uv, a_vv, points.dw[..., 0], points.dw[..., 1]), points.weight)


def densities(problem: Problem, evaluated):
    """Energy densities per sample: dict part -> (m,) arrays, and the sample weights."""
    (first, _, d1), (second, _, d2), stretch_samples = evaluated
    if problem.extensible:
        lam1, lam2 = d1.stretch, d2.stretch
        stretch = (1.0 - 1.0 / stretch_samples.lam_sq) ** 2
    else:
        lam1 = lam2 = 1.0
        stretch = jnp.zeros_like(stretch_samples.lam_sq)
    bend_n, twist = _first_order_densities(problem, d1, first, lam1, problem.kappa_first, problem.tau_first)
    bend_g = _bend_g_density(problem, d2, second, lam2, problem.kappa_second)
    parts = {"stretch": stretch, "bend_g": bend_g, "bend_n": bend_n, "twist": twist}
    weights = {"stretch": stretch_samples.weight, "bend_g": second.weight,
               "bend_n": first.weight, "twist": first.weight}
    return parts, weights


def _first_order_densities(problem: Problem, d1, first, lam1, kappa1, tau1):
    """The bend_n and twist densities at first-order samples (eq.23a)."""
    if problem.twist_eliminated:
        # kbar = 0: the bending terms do not see phi and the twist term is minimised to zero.
        return problem.bend_n_modulus * d1.k_n**2, jnp.zeros_like(d1.k_n)
    bend_n = problem.bend_n_modulus * (d1.k_n - kappa1 * jnp.sin(first.phi) / lam1**2) ** 2
    twist = problem.bend_n_modulus * problem.twist_factor * (d1.tau_g - (tau1 - first.dphi) / lam1) ** 2
    return bend_n, twist


def _bend_g_density(problem: Problem, d2, second, lam2, kappa2):
    """The bend_g density at the k_g samples (eq.23a)."""
    if problem.twist_eliminated:
        return problem.bend_g_modulus * d2.k_g**2
    return problem.bend_g_modulus * (d2.k_g - kappa2 * jnp.cos(second.phi) / lam2**2) ** 2


def has_stencil_terms(problem: Problem) -> bool:
    """fd2: the energy is a sum of edge terms (nodes i, i+1) and k_g terms (nodes i-1, i,
    i+1), which `stencil_terms` writes one at a time (on a surface with charts too: each
    window in its centre node's chart, `_atlas.window_transitions`)."""
    return isinstance(problem.discretisation, disc_mod.FiniteDifference)


def stencil_terms(problem: Problem, lam, rho):
    """The fd2 energy (plus, for inextensible rods, the augmented Lagrangian's constraint
    term sum w (lam c + rho c^2 / 2)) as a sum of one local term per window of three
    nodes, for Hessians assembled window by window (`_hessian.stencil_derivatives`):

        L(x) = sum_{i=1}^{N-1} window(x_i-1, x_i, x_i+1; data_i),

    window i holding edge (i-1, i) (its stretch, bend_n and twist terms at the midpoint,
    and the constraint there) and, for i <= N-2, the bend_g term at node i; x_N is padding
    that only the last window's missing bend_g term would read. The arithmetic is
    `evaluate` and `densities`' on three nodes, the surface evaluated at x_i-1 and x_i.
    On a surface with charts the window is evaluated in the chart of its centre node
    x_i, with x_i-1 and x_i+1 carried into it, as `_atlas.fd2_samples` evaluates edge
    (i-1, i) and the k_g term at node i.
    Returns (window, data, carry): window(three (3, C), *row) is a scalar function of the
    window's nodes in its centre's chart, NaN where `is_degenerate` finds the window's
    samples degenerate; the data arrays have one row per window (N - 1); C is 3, or 2
    with phi eliminated. carry(uv (3, 2), *row) is `_atlas.window_transitions` (the
    window's (u, v) in the centre's chart, with their derivatives), None without charts."""
    length, n, surface = problem.length, problem.nodes, problem.surface
    ds = length / (n - 1)
    umbilic = surface.umbilic

    def window(three, kappa1, tau1, lam_e, kappa2, centre_weight):
        if problem.twist_eliminated:  # phi = 0, as Objective._node_array
            three = jnp.concatenate([three, jnp.zeros((3, 1))], axis=1)
        w, phi = three[:, :2], three[:, 2]
        at_nodes = surface.geometry(w[:2, 0], w[:2, 1])
        first = disc_mod.Samples(s=None, w=None, dw=(w[1:2] - w[:1]) / ds, ddw=None,
                                 phi=0.5 * (phi[1:2] + phi[:1]), dphi=(phi[1:2] - phi[:1]) / ds, weight=ds)
        g1 = midpoint_geometry(at_nodes)
        d1 = darboux(g1, first.dw, umbilic=umbilic)
        if problem.extensible:
            lam1, stretch = d1.stretch, (1.0 - 1.0 / d1.stretch**2) ** 2
        else:
            lam1, stretch = 1.0, 0.0
        bend_n, twist = _first_order_densities(problem, d1, first, lam1, kappa1, tau1)
        second = disc_mod.Samples(s=None, w=None, dw=(w[2:] - w[:1]) / (2.0 * ds),
                                  ddw=(w[2:] - 2.0 * w[1:2] + w[:1]) / ds**2,
                                  phi=phi[1:2], dphi=None, weight=ds)
        d2 = darboux(slice_geometry(at_nodes, slice(1, 2)), second.dw, second.ddw, umbilic=umbilic)
        lam2 = d2.stretch if problem.extensible else 1.0
        bend_g = centre_weight * _bend_g_density(problem, d2, second, lam2, kappa2)
        value = ds * (stretch + bend_n + twist + bend_g) / length
        if not problem.extensible:
            c = stretch_squared(g1, first.dw) - 1.0
            value = value + (ds / length) * (lam_e * c + 0.5 * rho * c**2)
        bad = g1.degenerate | (d1.stretch <= COLLAPSED_STRETCH) | (d1.stretch**2 <= COLLAPSED_STRETCH**2)
        bad = bad | ((centre_weight > 0) & (at_nodes.degenerate[1:2] | (d2.stretch <= COLLAPSED_STRETCH)))
        return jnp.where(bad[0], jnp.nan, value[0])

    lam_edges = lam if not problem.extensible else jnp.zeros(n - 1)
    kappa2 = jnp.concatenate([problem.kappa_second, problem.kappa_second[-1:]])
    centre_weight = jnp.concatenate([jnp.ones(n - 2), jnp.zeros(1)])  # window N-1 has no k_g term

    def carry(uv, kappa1, tau1, lam_e, kappa2, centre_weight):
        return _atlas.window_transitions(surface, uv, centre_weight > 0)

    return (window, (problem.kappa_first, problem.tau_first, lam_edges, kappa2, centre_weight),
            carry if surface.atlas else None)


def is_degenerate(evaluated):
    """True where the curve meets a singular point of X or an element collapses (Lam = 0)."""
    (_, g1, d1), (_, g2, d2), stretch = evaluated
    bad = jnp.any(g1.degenerate) | jnp.any(g2.degenerate)
    bad = bad | jnp.any(d1.stretch <= COLLAPSED_STRETCH) | jnp.any(d2.stretch <= COLLAPSED_STRETCH)
    return bad | jnp.any(stretch.lam_sq <= COLLAPSED_STRETCH**2)


def _energy_of(problem: Problem, evaluated):
    parts, weights = densities(problem, evaluated)
    value = sum(jnp.sum(weights[k] * parts[k]) for k in ENERGY_PARTS) / problem.length
    return jnp.where(is_degenerate(evaluated), jnp.nan, value)


def stretch_squared(g, dw):
    """Lam^2 = a(w', w') from the first fundamental form and coordinate derivatives."""
    return squared_length(g.a_uu, g.a_uv, g.a_vv, dw[..., 0], dw[..., 1])


def energy_and_constraint(problem: Problem, nodes):
    """(E/Sigma, Lam^2 - 1 at the constraint points, their weights / L) from one evaluation
    of the curve where the discretisation constrains the stretch at its first samples, so
    that a value, a merit or an augmented Lagrangian traces the geometry once."""
    evaluated = evaluate(problem, nodes)
    value = _energy_of(problem, evaluated)
    disc = problem.discretisation
    if disc.constraints_at_first_samples:
        (first, g_first, _), _, _ = evaluated
        return value, stretch_squared(g_first, first.dw) - 1.0, first.weight / problem.length
    if disc.stretch_at_constraints:
        _, _, stretch = evaluated
        return value, stretch.lam_sq - 1.0, stretch.weight / problem.length
    c, weights = constraint_values(problem, nodes)
    return value, c, weights


def total_energy(problem: Problem, nodes):
    """E/Sigma of the node array (N, 3); NaN where the discrete curve is degenerate.

    NaN marks configurations where eq.23a is undefined (the curve meets a singular point
    of the parametrisation, or two nodes coincide); solvers step back from them and report
    a status instead.
    """
    return _energy_of(problem, evaluate(problem, nodes))


def twist_rate(problem: Problem, nodes):
    """The phi' that zeroes the twist term, taubar - Lam tau_g, at the first-order samples
    (reference arc length); with kbar = 0 this is the exact minimiser over phi."""
    (first, _, d1), _, _ = evaluate(problem, nodes)
    lam = d1.stretch if problem.extensible else 1.0
    return problem.tau_first - lam * d1.tau_g


def constraint_values(problem: Problem, nodes):
    """Inextensibility Lam^2 - 1 at the discretisation's constraint points, and their
    weights / L (the weights make the augmented Lagrangian an integral)."""
    if problem.surface.atlas and _atlas.per_node(problem):  # nodes in several charts (issue 16)
        return _atlas.constraint_values(problem, nodes)
    w, phi = nodes[:, :2], nodes[:, 2]
    if problem.discretisation.stretch_at_constraints:
        stretch = constraint_stretch(problem, w)
        return stretch.lam_sq - 1.0, stretch.weight / problem.length
    points = problem.discretisation.constraint_samples(w, phi, problem.length)
    g = problem.discretisation.constraint_geometry(problem.surface, w, points)
    return stretch_squared(g, points.dw) - 1.0, points.weight / problem.length


def energy(scene: Scene, u, v, phi, discretisation: str = disc_mod.DEFAULT_DISCRETISATION, chart: int = 0):
    """E/Sigma (eq.23a) of the curve with node values u, v, phi (each shape (N,)).

    Differentiable with `jax.grad` in the node arrays and in every traced scene value.
    `discretisation` must match the one the nodes came from ("fd2", "spline" or "chebyshev").
    Returns NaN where the energy is undefined: the curve meets a singular point of the
    parametrisation (a sphere pole) or two neighbouring nodes coincide. On a surface with
    charts, u, v are in chart `chart` (0: the surface's own) and each node is evaluated
    in the chart its point belongs to, so the value does not depend on `chart`.
    """
    _checks.require_x64()
    _checks.one_of("discretisation", discretisation, disc_mod.DISCRETISATIONS)
    disc = disc_mod.get(discretisation)
    u, v, phi = jnp.asarray(u), jnp.asarray(v), jnp.asarray(phi)
    for name, arr in (("u", u), ("v", v), ("phi", phi)):
        if arr.ndim != 1:
            raise ValueError(f"{name} must be a 1D array of node values, got shape {arr.shape}.")
    if not (u.shape == v.shape == phi.shape):
        raise ValueError(f"u, v and phi must have the same shape, got {u.shape}, {v.shape}, {phi.shape}.")
    _checks.node_count("number of nodes", u.shape[0], disc.min_nodes)
    return _energy_compiled(scene, u, v, phi, discretisation=discretisation, chart=chart)


def _energy_of_values(scene: Scene, u, v, phi, discretisation: str, chart: int):
    disc = disc_mod.get(discretisation)
    problem = make_problem(scene, u.shape[0], disc)
    values = _atlas.chart_values(problem, jnp.stack([u, v, phi], axis=1), chart)
    return total_energy(problem, disc.unknowns_from_values(values, problem.length))


# One compiled program per scene structure and node count: run op by op, a first call on
# the sphere took 7.8 s and every later one 1.3 s.
_energy_compiled = _compilation.jit(_energy_of_values, static_argnames=("discretisation", "chart"))
