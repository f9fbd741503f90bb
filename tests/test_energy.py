"""The eq.23a energy: its terms and conventions, and its gradients against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import surfaces


def saddle_scene(**rod):
    return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3, length=1.0),
                    ec.Rod(**({"gamma": 0.1, "nu": 0.5} | rod)), tether=(0.1, -0.2), heading=0.4)


def wavy_nodes(n=24, seed=0, discretisation="fd2"):
    rng = np.random.default_rng(seed)
    s = ec.node_positions(n, 1.0, discretisation)
    u = 0.1 + 0.8 * s + 0.05 * np.sin(5 * s + rng.uniform())
    v = -0.2 + 0.4 * s**2 + 0.03 * np.cos(4 * s)
    phi = 0.3 + 0.5 * s + 0.1 * rng.normal(size=n)
    return u, v, phi


def richardson(f, h):
    """Central difference extrapolated from steps h and h/2: error O(h^4)."""
    def central(step):
        return (f(step) - f(-step)) / (2 * step)
    return (4 * central(h / 2) - central(h)) / 3


def test_stretch_and_twist_terms_follow_the_documented_convention():
    # A straight rod on the plane, uniformly stretched by lam and twisted at rate alpha per
    # unit reference length: k_g = k_N = tau_g = 0, so
    #   stretch = (1 - 1/lam^2)^2,  twist = (h^2/3) 2/(1+nu) ((taubar - alpha)/lam)^2,
    #   bend_n = bend_g = 0 for kbar = 0.
    lam, alpha, tau, nu, gamma = 1.2, 0.1, 0.3, 0.25, 0.1
    n = 17
    s = np.linspace(0.0, 1.0, n)
    scene = ec.Scene(surfaces.plane(), ec.ReferenceCurve(kappa=0.0, tau=tau, length=1.0),
                     ec.Rod(gamma=gamma, nu=nu))
    f = ec.curve_fields(scene, lam * s, 0.0 * s, alpha * s)
    parts = f["energy_parts"]
    assert float(parts["stretch"]) == pytest.approx((1 - 1 / lam**2) ** 2, rel=1e-13)
    expected_twist = gamma**2 / 3 * 2 / (1 + nu) * ((tau - alpha) / lam) ** 2
    assert float(parts["twist"]) == pytest.approx(expected_twist, rel=1e-13)
    assert float(parts["bend_n"]) == 0.0 and float(parts["bend_g"]) == 0.0


def test_bending_terms_rescale_the_reference_curvature_by_stretch():
    # A circle of radius r on the plane, stretched: k_g = 1/(lam * rho) per current length
    # for a curve u = rho cos(s lam / rho) ... here directly: k_g is the circle's 1/r and the
    # reference curvature enters as kbar cos(phi) / lam^2 (eq.23a).
    r, lam, kbar, gamma = 0.8, 1.1, 1.5, 0.1
    n = 33
    s = ec.node_positions(n, 1.0, "chebyshev")
    angle = lam * s / r
    scene = ec.Scene(surfaces.plane(), ec.ReferenceCurve(kappa=kbar, length=1.0), ec.Rod(gamma=gamma),
                     tether=(r, 0.0))
    f = ec.curve_fields(scene, r * np.cos(angle), r * np.sin(angle), 0.0 * s, "chebyshev")
    expected = gamma**2 / 3 * (1 / r - kbar / lam**2) ** 2
    assert float(f["energy_parts"]["bend_g"]) == pytest.approx(expected, rel=1e-10)


def test_public_energy_equals_sum_of_parts_and_rejects_bad_arrays():
    scene = saddle_scene()
    u, v, phi = wavy_nodes()
    e = float(ec.energy(scene, u, v, phi))
    parts = ec.curve_fields(scene, u, v, phi)["energy_parts"]
    assert e == pytest.approx(sum(float(p) for p in parts.values()), rel=1e-14)
    with pytest.raises(ValueError, match="same shape"):
        ec.energy(scene, u, v[:-1], phi)
    with pytest.raises(ValueError, match="at least 4"):
        ec.energy(scene, u[:3], v[:3], phi[:3])
    with pytest.raises(ValueError, match="discretisation"):
        ec.energy(scene, u, v, phi, discretisation="fem")


@pytest.mark.parametrize("discretisation", ["fd2", "chebyshev", "spline"])
@pytest.mark.parametrize("extensible", [True, False])
def test_energy_gradient_matches_central_differences(discretisation, extensible):
    scene = saddle_scene(extensible=extensible)
    u, v, phi = wavy_nodes(12, discretisation=discretisation)
    energy = jax.jit(lambda x: ec.energy(scene, x[:, 0], x[:, 1], x[:, 2], discretisation))
    x = jnp.stack([u, v, phi], axis=1)
    grad = np.asarray(jax.grad(energy)(x))
    rng = np.random.default_rng(1)
    for _ in range(6):
        d = rng.normal(size=x.shape)
        fd = richardson(lambda t, d=d: float(energy(x + t * d)), 1e-5)
        assert float(np.sum(grad * d)) == pytest.approx(fd, rel=1e-7, abs=1e-12)


def test_energy_gradient_with_respect_to_scene_values():
    u, v, phi = wavy_nodes(16)

    def energy_of(kappa, tau, gamma, nu, c):
        scene = ec.Scene(surfaces.hyperbolic_paraboloid(c), ec.ReferenceCurve(kappa=kappa, tau=tau),
                         ec.Rod(gamma=gamma, nu=nu), tether=(0.1, -0.2))
        return ec.energy(scene, u, v, phi)

    args = (-1.2, -0.3, 0.1, 0.3, 1.1)
    grads = jax.grad(energy_of, argnums=range(5))(*args)
    for i, g in enumerate(grads):
        def shifted(t, i=i):
            values = list(args)
            values[i] += t
            return float(energy_of(*values))
        fd = richardson(shifted, 1e-4 * max(1.0, abs(args[i])))
        assert float(g) == pytest.approx(fd, rel=1e-8), i


def test_energy_is_nan_only_at_a_degenerate_curve():
    # One chart (atlas=False): the pole is a singular point of it. With its atlas the sphere
    # carries the same curve over the pole (tests/test_atlas.py).
    scene = ec.Scene(surfaces.sphere(atlas=False), ec.ReferenceCurve(kappa=1.0), ec.Rod(), tether=(0.5, 0.0))
    n = 9
    u = np.linspace(0.5, -0.5, n)  # crosses the pole u = 0 at a node
    assert np.isnan(float(ec.energy(scene, u, np.zeros(n), np.zeros(n))))
    assert np.isfinite(float(ec.energy(scene, u + 0.01, np.zeros(n), np.zeros(n))))
