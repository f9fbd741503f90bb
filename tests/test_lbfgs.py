"""L-BFGS keeps its word (issue 18): where main's preconditioned L-BFGS stopped on a saddle
or crawled with its starting factor, the re-preconditioned one converges to Newton's
minimum, certified by the same exact-Hessian test."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _status, surfaces


def ellipsoid_scene(heading=math.pi / 2):
    """Issue 18's scene: a user surface, kbar = 1, length 2, tether (pi/2, 0.3)."""

    def ellipsoid(u, v):
        return jnp.array([1.5 * jnp.sin(u) * jnp.cos(v), jnp.sin(u) * jnp.sin(v), 0.7 * jnp.cos(u)])

    return ec.Scene(ec.Surface(ellipsoid), ec.ReferenceCurve(kappa=1.0, length=2.0), ec.Rod(gamma=0.1, nu=0.5),
                    tether=(math.pi / 2, 0.3), heading=heading)


def saddle_helix_scene():
    """benchmarks/error_vs_time.py's helix on the hyperbolic paraboloid."""
    return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                    ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=0.5)


def assert_same_minimum(lbfgs, newton):
    assert int(newton.status) == _status.CONVERGED
    assert int(lbfgs.status) == _status.CONVERGED and bool(lbfgs.converged), lbfgs.message
    assert float(lbfgs.energy) == pytest.approx(float(newton.energy), rel=1e-10)
    assert float(lbfgs.min_eigenvalue) > 0.0
    np.testing.assert_allclose(np.asarray(lbfgs.nodes)[:, :2], np.asarray(newton.nodes)[:, :2], rtol=0, atol=1e-6)


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_lbfgs_leaves_the_saddle_start_on_the_ellipsoid():
    # The start (the equator, heading pi/2) is a saddle with a small gradient: main's
    # L-BFGS met its test there after 4 iterations (status "saddle", energy 2.43e-3 where
    # Newton's minimum is 1.85e-4). The refresh sees the indefinite Hessian and escapes.
    scene = ellipsoid_scene()
    newton = ec.solve(scene, nodes=64, method="newton")
    lbfgs = ec.solve(scene, nodes=64, method="lbfgs")
    assert_same_minimum(lbfgs, newton)


@pytest.mark.slow
def test_lbfgs_converges_on_the_ellipsoid_from_a_far_start():
    # Heading 0 starts far from the minimum: main's L-BFGS ran out of its 20000 iterations.
    scene = ellipsoid_scene(heading=0.0)
    newton = ec.solve(scene, nodes=64, method="newton")
    lbfgs = ec.solve(scene, nodes=64, method="lbfgs")
    assert_same_minimum(lbfgs, newton)


@pytest.mark.slow  # 21 s of compiling with an empty cache; L-BFGS keeps its cheaper tests in test_newton.py
def test_lbfgs_converges_on_the_saddle_helix():
    # error_vs_time's slowest L-BFGS scene (hundreds to 20000 iterations with one factor).
    scene = saddle_helix_scene()
    newton = ec.solve(scene, nodes=32, method="newton")
    lbfgs = ec.solve(scene, nodes=32, method="lbfgs")
    assert_same_minimum(lbfgs, newton)
    assert int(lbfgs.iterations) < 200


def test_lbfgs_out_of_budget_says_so():
    # test_newton's inextensible cylinder at 24 nodes: all three stages are that test's (the
    # budget is an argument of the compiled minimisation; conftest runs the two files together).
    scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                     ec.Rod(gamma=0.1, extensible=False), tether=(0.0, 0.0), heading=1.0)
    lbfgs = ec.solve(scene, nodes=24, solver="lbfgs", max_iterations=3, warn=False)
    assert int(lbfgs.status) == _status.MAX_ITERATIONS and not bool(lbfgs.converged)
    assert int(lbfgs.iterations) <= 3


@pytest.mark.slow
def test_lbfgs_under_vmap_matches_single_solves():
    # A sweep batches the refresh cycles and the L-BFGS iterations of every element (nested
    # while loops under vmap); each element must reach the single solve's minimum.
    scene = saddle_helix_scene()
    kappas = np.array([-1.4, -1.2, -1.0])
    swept = ec.sweep(scene, {"kappa": kappas}, nodes=32, method="lbfgs", progress=False)
    assert np.all(np.asarray(swept.status) == _status.CONVERGED)
    for kappa, energy in zip(kappas, np.asarray(swept.energy), strict=True):
        single = ec.solve(scene.replace(reference=ec.ReferenceCurve(kappa=float(kappa), tau=-0.3)), nodes=32,
                          method="lbfgs")
        assert int(single.status) == _status.CONVERGED
        assert float(energy) == pytest.approx(float(single.energy), rel=1e-10)
