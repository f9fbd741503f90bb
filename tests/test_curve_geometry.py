"""Darboux quantities of curves on surfaces: latitude and geodesic curvature, and the H and
K constraints (eqs.24-25), which hold by construction."""

import jax
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _discretisation, _initial_guess, surfaces


def scene_on(surface, tether=(0.0, 0.0)):
    return ec.Scene(surface, ec.ReferenceCurve(kappa=1.0, tau=0.0, length=1.0), ec.Rod(gamma=0.1),
                    tether=tether)


@pytest.mark.parametrize("discretisation", ["fd2", "chebyshev"])
@pytest.mark.parametrize("t, radius", [(np.pi / 3, 1.0), (np.pi / 5, 2.5), (2.0, 0.7)])
def test_latitude_geodesic_curvature_is_cot_over_radius(t, radius, discretisation):
    n = 33
    disc = _discretisation.get(discretisation)
    s = np.asarray(disc.nodes(1.0, n))
    u, v = np.full(n, t), s / (radius * np.sin(t))  # unit speed eastwards along the latitude
    f = ec.curve_fields(scene_on(surfaces.sphere(radius), (t, 0.0)), u, v, np.zeros(n), discretisation)
    # Followed eastwards with n = N x T pointing north, k_g = +cot(t)/R (sign convention).
    # Chebyshev second derivatives amplify rounding by ~N^4 at the end nodes: 1e-9.
    np.testing.assert_allclose(f["k_g"], 1.0 / (np.tan(t) * radius), rtol=1e-9)
    np.testing.assert_allclose(f["k_n"], -1.0 / radius, rtol=1e-12)  # outward normal
    np.testing.assert_allclose(f["tau_g"], 0.0, atol=1e-12)
    np.testing.assert_allclose(f["stretch"], 1.0, rtol=1e-12)


def test_geodesics_have_zero_geodesic_curvature():
    n = 65
    s = np.linspace(0.0, 1.0, n)
    cases = [
        (surfaces.sphere(), (0.5 + s, np.zeros(n))),  # meridian
        (surfaces.cylinder(), (s * np.sin(0.3), s * np.cos(0.3))),  # helix
        (surfaces.catenoid(), (np.full(n, 0.4), s)),  # meridian of the catenoid
        (surfaces.helicoid(), (s, np.full(n, 0.7))),  # straight ruling
    ]
    for surface, (u, v) in cases:
        f = ec.curve_fields(scene_on(surface, (float(u[0]), float(v[0]))), u, v, np.zeros(n))
        np.testing.assert_allclose(f["k_g"], 0.0, atol=1e-10, err_msg=surface.name)


def test_integrated_geodesic_on_saddle_has_k_g_vanishing_at_second_order():
    # A geodesic of the hyperbolic paraboloid, integrated by RK4 (the initial guess), is not a
    # coordinate line: its discrete k_g is a truncation error that must fall as ds^2.
    scene = ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=1.0), ec.Rod(),
                     tether=(0.2, -0.1), heading=0.7)
    errors = []
    for n in (33, 65, 129):
        s = np.linspace(0.0, 1.0, n)
        w, _, _ = jax.jit(_initial_guess.shoot)(scene.surface, scene.tether, scene.heading, s, np.ones(n), 0.0)
        f = ec.curve_fields(scene, w[:, 0], w[:, 1], np.zeros(n))
        errors.append(float(np.max(np.abs(f["k_g"][1:-1]))))
    order = np.polyfit(np.log([33, 65, 129]), np.log(errors), 1)[0]
    assert errors[-1] < 1e-4
    assert -2.3 < order < -1.7, (errors, order)


@pytest.mark.parametrize("surface", [
    surfaces.plane(), surfaces.sphere(1.3), surfaces.cylinder(0.8), surfaces.catenoid(1.2),
    surfaces.helicoid(0.9), surfaces.hyperbolic_paraboloid(), surfaces.torus(2.0, 0.7),
    ec.Surface(lambda u, v: np.array([0.0]) + ec._surface.jnp.stack(
        [u, v, ec._surface.jnp.sin(u) * ec._surface.jnp.cos(v)])),
])
def test_mean_and_gaussian_constraints_hold_to_rounding(surface):
    rng = np.random.default_rng(3)
    n = 40
    s = np.linspace(0.0, 1.0, n)
    u = 0.6 + 0.5 * np.sin(2.0 * s + rng.uniform()) * s
    v = 0.2 + 0.8 * s + 0.3 * np.cos(3.0 * s)
    f = ec.curve_fields(scene_on(surface, (float(u[0]), float(v[0]))), u, v, rng.normal(size=n))
    assert float(f["h_residual"]) < 1e-12
    assert float(f["k_residual"]) < 1e-12
