"""Reference curves: constants, callables, and the space-curve constructor."""

import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec


def conical_spiral(t):
    return jnp.stack([t * jnp.cos(t), t * jnp.sin(t), t])


def test_conical_spiral_length_curvature_and_torsion():
    ref = ec.ReferenceCurve.from_space_curve(conical_spiral, 0.0, 1.0)
    # Length: integral of sqrt(2 + t^2) on [0, 1].
    exact_length = 0.5 * np.sqrt(3.0) + np.log(1.0 + np.sqrt(3.0)) - 0.5 * np.log(2.0)
    assert float(ref.length) == pytest.approx(exact_length, rel=1e-13)
    # kappa, tau at arc length s(t) equal the paper's formulas in the parameter t.
    t = np.linspace(0.0, 1.0, 7)
    s = np.array([0.5 * ti * np.sqrt(2 + ti**2) + np.log(ti + np.sqrt(2 + ti**2)) - 0.5 * np.log(2.0)
                  for ti in t])
    kappa = np.sqrt((8 + 5 * t**2 + t**4) / (2 + t**2) ** 3)
    tau = (6 + t**2) / (8 + 5 * t**2 + t**4)
    np.testing.assert_allclose(ref.kappa_at(s), kappa, rtol=1e-11)
    np.testing.assert_allclose(ref.tau_at(s), tau, rtol=1e-11)


def test_circular_helix_has_constant_curvature_and_torsion():
    a, b = 1.3, 0.4
    ref = ec.ReferenceCurve.from_space_curve(lambda t: jnp.stack([a * jnp.cos(t), a * jnp.sin(t), b * t]),
                                             0.0, 2.0)
    s = np.linspace(0.0, float(ref.length), 5)
    np.testing.assert_allclose(ref.kappa_at(s), a / (a**2 + b**2), rtol=1e-12)
    np.testing.assert_allclose(ref.tau_at(s), b / (a**2 + b**2), rtol=1e-12)
    assert float(ref.length) == pytest.approx(2.0 * np.hypot(a, b), rel=1e-13)


def test_constant_and_callable_curvatures():
    ref = ec.ReferenceCurve(kappa=1.2, tau=lambda s: 0.3 * s, length=2.0)
    s = np.linspace(0.0, 2.0, 4)
    np.testing.assert_allclose(ref.kappa_at(s), 1.2)
    np.testing.assert_allclose(ref.tau_at(s), 0.3 * s)
    assert ref.constant_kappa and not ref.constant_tau


@pytest.mark.parametrize("kwargs, needle", [
    ({"kappa": lambda s: jnp.array([s, s])}, "scalar"),
    ({"tau": lambda s: jnp.ones((3,))}, "scalar"),
    ({"kappa": float("nan")}, "finite"),
    ({"tau": float("inf")}, "finite"),
    ({"length": 0.0}, "positive"),
    ({"length": -1.0}, "positive"),
    ({"kappa": [1.0, 2.0]}, "shape"),
    ({"kappa": 1j}, "real"),
])
def test_bad_reference_values_are_rejected(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        ec.ReferenceCurve(**kwargs)


def test_bad_space_curves_are_rejected():
    with pytest.raises(ValueError, match="shape"):
        ec.ReferenceCurve.from_space_curve(lambda t: jnp.stack([t, t]), 0.0, 1.0)
    with pytest.raises(ValueError, match="t_end"):
        ec.ReferenceCurve.from_space_curve(conical_spiral, 1.0, 0.0)
