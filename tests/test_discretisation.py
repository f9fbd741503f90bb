"""Discretisations: measured convergence order of the equilibrium energy, and the
derivative and quadrature rules they are built from."""

import math

import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _discretisation as disc_mod
from elasticurve import surfaces


def incompatible_helix(extensible=True):
    return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4, length=1.0),
                    ec.Rod(gamma=0.1, nu=0.5, extensible=extensible), tether=(0.0, 0.0),
                    heading=math.atan2(0.7, 0.4))


def observed_order(nodes, energies, reference):
    errors = np.abs(np.asarray(energies) - reference)
    return np.polyfit(np.log(nodes), np.log(errors), 1)[0], errors


# The inextensible variant (five more compilations) runs with --runslow.
@pytest.mark.parametrize("extensible", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_second_order_finite_differences_converge_at_order_two(extensible):
    scene = incompatible_helix(extensible)
    reference = float(ec.solve(scene, nodes=24, discretisation="chebyshev").energy)
    nodes = [16, 32, 64, 128]
    energies = [float(ec.solve(scene, nodes=n).energy) for n in nodes]
    order, errors = observed_order(nodes, energies, reference)
    assert -2.15 < order < -1.85, (order, errors)


def test_chebyshev_converges_spectrally():
    scene = incompatible_helix()
    energies = {n: float(ec.solve(scene, nodes=n, discretisation="chebyshev").energy) for n in (6, 8, 12, 24)}
    reference = energies[24]
    assert abs(energies[6] / reference - 1) < 1e-5
    assert abs(energies[12] / reference - 1) < 1e-11


def test_finite_difference_rules_are_exact_on_quadratics():
    disc = disc_mod.get("fd2")
    n, length = 9, 2.0
    s = np.asarray(disc.nodes(length, n))
    w = np.stack([1 + 2 * s + 3 * s**2, -s**2], axis=1)
    d1, d2 = disc.node_derivatives(w, length)
    np.testing.assert_allclose(d1, np.stack([2 + 6 * s, -2 * s], axis=1), atol=1e-12)
    np.testing.assert_allclose(d2, np.stack([6 + 0 * s, -2 + 0 * s], axis=1), atol=1e-11)


def test_chebyshev_rules_are_exact_on_polynomials():
    disc = disc_mod.get("chebyshev")
    n, length = 9, 1.5
    s = np.asarray(disc.nodes(length, n))
    w = np.stack([s**5 - s, np.cos(0 * s)], axis=1)
    both, _ = disc.samples(w, s**3, length)
    t = np.asarray(both.s)
    np.testing.assert_allclose(both.w[:, 0], t**5 - t, atol=1e-12)
    np.testing.assert_allclose(both.dw[:, 0], 5 * t**4 - 1, atol=1e-11)
    np.testing.assert_allclose(both.ddw[:, 0], 20 * t**3, atol=1e-9)
    np.testing.assert_allclose(both.dphi, 3 * t**2, atol=1e-11)
    # Gauss-Legendre at 2N points integrates degree 4N - 1 exactly.
    assert float(np.sum(both.weight * t**7)) == pytest.approx(length**8 / 8, rel=1e-13)


def test_node_positions_validate_their_arguments():
    assert ec.node_positions(5, 2.0).tolist() == [0.0, 0.5, 1.0, 1.5, 2.0]
    with pytest.raises(ValueError, match="discretisation"):
        ec.node_positions(5, 1.0, "spline")
    with pytest.raises(ValueError, match="length"):
        ec.node_positions(5, -1.0)
