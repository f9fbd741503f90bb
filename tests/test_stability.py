"""Stiff and extreme scenes (the cheap part of benchmarks/stability.py) and bad input.

Every bad value gets a ValueError naming the argument, the value and what was expected,
raised in Python before anything is compiled.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import surfaces

HELIX = ec.ReferenceCurve(kappa=0.7, tau=0.4)
HEADING = math.atan2(0.7, 0.4)


def cylinder_scene(reference=HELIX, **rod):
    return ec.Scene(surfaces.cylinder(), reference, ec.Rod(**({"gamma": 0.1, "nu": 0.5} | rod)), heading=HEADING)


def assert_clean(sol):
    assert bool(sol.converged), sol.message
    for name in ("u", "v", "phi", "stretch", "k_g", "k_n", "tau_g", "xyz", "axial_stress"):
        assert np.all(np.isfinite(np.asarray(getattr(sol, name)))), name
    assert max(float(sol.h_residual), float(sol.k_residual)) < 1e-12


@pytest.mark.parametrize("extensible", [True, False])
def test_stiff_rods_converge_in_few_more_iterations(extensible):
    soft = ec.solve(cylinder_scene(gamma=1e-1, extensible=extensible), nodes=64)
    stiff = ec.solve(cylinder_scene(gamma=1e-4, extensible=extensible), nodes=64)
    assert_clean(soft)
    assert_clean(stiff)
    assert int(stiff.iterations) <= 3 * max(int(soft.iterations), 1)
    if not extensible:
        assert float(np.max(np.abs(np.asarray(stiff.stretch) - 1))) < 1e-8


@pytest.mark.parametrize("nu", [-0.9, 0.5])
def test_poisson_ratio_extremes(nu):
    assert_clean(ec.solve(cylinder_scene(nu=nu), nodes=64))


@pytest.mark.parametrize("kappa, tau", [(0.01, 0.4), (50.0, 0.4), (1.0, 10.0)])
def test_extreme_curvature_and_torsion(kappa, tau):
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=kappa, tau=tau), ec.Rod(gamma=0.1, nu=0.5),
                     heading=math.atan2(kappa, tau))
    sol = ec.solve(scene, nodes=128)
    assert_clean(sol)
    assert float(np.max(np.asarray(sol.stretch))) < 2.0


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_tether_next_to_a_pole_and_far_up_a_catenoid():
    near_pole = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.2, tau=0.1), ec.Rod(gamma=0.1, nu=0.5),
                         tether=(1e-6, 0.0), heading=0.0)
    assert_clean(ec.solve(near_pole, nodes=64))
    far = ec.Scene(surfaces.catenoid(), ec.ReferenceCurve(kappa=1.0), ec.Rod(gamma=0.1, nu=0.5),
                   tether=(0.0, 8.0), heading=0.0)
    assert_clean(ec.solve(far, nodes=64))


def test_a_start_the_nodes_cannot_resolve_fails_with_its_reason():
    # Tangent to a circle of radius 1e-6 round the pole, the azimuth v turns by ~pi within
    # 1e-6 of arc: no node spacing resolves it in these coordinates (the sphere's single
    # chart, atlas=False; with its atlas the same scene converges, tests/test_atlas.py).
    # No NaN, a reason.
    scene = ec.Scene(surfaces.sphere(atlas=False), ec.ReferenceCurve(kappa=1.2, tau=0.1), ec.Rod(gamma=0.1, nu=0.5),
                     tether=(1e-6, 0.0), heading=math.pi / 2)
    with pytest.warns(RuntimeWarning, match="not resolved by the nodes"):
        sol = ec.solve(scene, nodes=64)
    assert not bool(sol.converged)
    assert int(sol.status) == ec._status.UNRESOLVED_START
    # The nodes the solver ran off to mean nothing: NaN fields, not 1e56 values (issue 16).
    assert np.isnan(float(sol.energy)) and np.all(np.isnan(np.asarray(sol.u)))
    assert np.all(np.isfinite(np.asarray(sol.s)))


def _edge_stretch_sq(scene, sol):
    from elasticurve._discretisation import get
    from elasticurve._energy import constraint_values, make_problem

    problem = make_problem(scene, int(sol.u.shape[0]), get("fd2"))
    c, _ = constraint_values(problem, jnp.stack([sol.u, sol.v, sol.phi], axis=1))
    return np.asarray(c) + 1.0


def test_a_torn_element_is_reported_not_converged():
    """(1 - Lam^-2)^2 is concave past Lam^2 = 5/3 and bounded: one element stretched far
    past it costs a bounded energy, a tear of the discrete rod, never a converged state."""
    scene = cylinder_scene()
    s = np.linspace(0.0, 1.0, 32)
    init = np.stack([0.4 * s, 0.9 * s, np.zeros(32)], axis=1)
    init[20:, :2] += np.array([0.0, 1.5])  # one element 1.5 + 1/31 long in reference 1/31
    with pytest.warns(RuntimeWarning, match="tears"):
        sol = ec.solve(scene, nodes=32, init=init, max_iterations=1)
    assert int(sol.status) == ec._status.TORN and not bool(sol.converged)


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_extreme_torsion_on_the_saddle_never_converges_torn():
    """taubar = 10 on the hyperbolic paraboloid drives Newton towards a tear at 64 nodes;
    the line search refuses to cross Lam^2 = 5/3, and the result either converges inside
    the convex range or says that it could not."""
    scene = ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=1.0, tau=10.0),
                     ec.Rod(gamma=0.1, nu=0.5), heading=0.3)
    sol = ec.solve(scene, nodes=64, warn=False)
    stretch_sq = _edge_stretch_sq(scene, sol)
    assert np.max(stretch_sq) <= 5.0 / 3.0 + 1e-12
    assert bool(sol.converged) or int(sol.status) == ec._status.TORN, sol.message
    assert np.all(np.isfinite(np.asarray(sol.stretch)))


@pytest.mark.slow
def test_coarse_to_fine_start_reaches_the_untorn_minimum():
    """The same scene solved at 32 nodes and resampled (ec.resample) as the 64-node start
    converges, within 1 % of the coarse energy (the discretisation error at 32 nodes)."""
    scene = ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=1.0, tau=10.0),
                     ec.Rod(gamma=0.1, nu=0.5), heading=0.3)
    coarse = ec.solve(scene, nodes=32)
    init = ec.resample(coarse, 64)
    assert init.shape == (64, 3) and init[0, 0] == float(coarse.u[0]) and init[-1, 2] == float(coarse.phi[-1])
    fine = ec.solve(scene, nodes=64, init=init)
    assert_clean(fine)
    assert float(fine.energy) == pytest.approx(float(coarse.energy), rel=1e-2)
    assert np.max(_edge_stretch_sq(scene, fine)) < 1.01


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_long_rods_wrapping_several_times():
    t = math.pi / 3
    latitude = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1 / math.sin(t), length=20.0),
                        ec.Rod(h=0.1, W=0.1, nu=0.5), tether=(t, 0.0), heading=math.pi / 2)
    sol = ec.solve(latitude, nodes=256)
    assert_clean(sol)
    assert float(sol.energy) < 1e-10  # 3.7 turns round the latitude circle, compatible
    helix = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4, length=20.0),
                     ec.Rod(h=0.1, W=0.1, nu=0.5), heading=HEADING)
    assert_clean(ec.solve(helix, nodes=256))


# --- bad input ---------------------------------------------------------------------------

def reference():
    return ec.ReferenceCurve(kappa=1.0)


@pytest.mark.parametrize("make, needle", [
    (lambda: ec.ReferenceCurve(kappa=float("nan")), r"kappa must be finite, got nan"),
    (lambda: ec.ReferenceCurve(tau=float("inf")), r"tau must be finite, got inf"),
    (lambda: ec.ReferenceCurve(length=float("nan")), r"length must be finite"),
    (lambda: ec.ReferenceCurve(length=0.0), r"length must be positive, got 0.0"),
    (lambda: ec.Rod(gamma=float("nan")), r"gamma must be finite"),
    (lambda: ec.Rod(gamma=-0.1), r"gamma must be positive, got -0.1"),
    (lambda: ec.Rod(h=0.0, W=0.1), r"h must be positive, got 0.0"),
    (lambda: ec.Rod(h=0.1, W=-2.0), r"W must be positive, got -2.0"),
    (lambda: ec.Rod(nu=-1.0), r"nu must lie in \(-1.0, 0.5\], got -1.0"),
    (lambda: ec.Rod(nu=0.51), r"nu must lie in \(-1.0, 0.5\], got 0.51"),
    (lambda: ec.Rod(nu=float("inf")), r"nu must be finite"),
    (lambda: ec.Rod(Y=0.0), r"Y must be positive"),
    (lambda: surfaces.sphere(radius=float("nan")), r"radius must be finite"),
    (lambda: surfaces.helicoid(c=-1.0), r"c must be positive, got -1.0"),
    (lambda: ec.Scene(surfaces.plane(), reference(), tether=(float("nan"), 0.0)), r"tether must be finite"),
    (lambda: ec.Scene(surfaces.plane(), reference(), heading=float("inf")), r"heading must be finite"),
    (lambda: ec.Scene(surfaces.sphere(), reference(), tether=(0.0, 0.3)), r"singular point.*X_u x X_v = 0"),
    (lambda: ec.Scene(surfaces.sphere(), reference(), tether=(-0.5, 0.3)), r"outside the domain"),
    (lambda: ec.ReferenceCurve(kappa=lambda s: jnp.ones(2) * s), r"kappa callable must map a scalar s"),
    (lambda: ec.ReferenceCurve(tau=lambda s: jnp.ones((2, 2))), r"tau callable must map a scalar s"),
    (lambda: ec.Surface(lambda u, v: jnp.stack([u, v])), r"must return an array of shape \(3,\), got \(2,\)"),
    (lambda: ec.Surface(lambda u, v: jnp.stack([u, v, u]).astype(jnp.complex128)), r"real values"),
    (lambda: ec.Surface(lambda u, v: jnp.array([1, 2, 3])), r"floating-point values.*int"),
])
def test_bad_values_are_named_with_the_value_and_the_expectation(make, needle):
    with pytest.raises(ValueError, match=needle):
        make()


@pytest.mark.parametrize("kwargs, needle", [
    ({"nodes": 0}, r"nodes must be at least 4 for this discretisation, got 0"),
    ({"nodes": -5}, r"nodes must be at least 4"),
    ({"nodes": 4, "discretisation": "chebyshev"}, r"nodes must be at least 5"),
    ({"method": "gradient-descent"}, r"method must be one of \['lbfgs', 'newton'\], got 'gradient-descent'"),
    ({"start": "random"}, r"start must be one of"),
    ({"fields": "k_g"}, r"fields must be a sequence"),
])
def test_bad_solve_arguments_name_the_argument(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        ec.solve(cylinder_scene(), **({"nodes": 32} | kwargs))


def test_nan_derivative_surface_is_caught_at_the_tether():
    cone = ec.Surface(lambda u, v: jnp.stack([u, v, jnp.sqrt(u**2 + v**2)]))  # no derivative at the tip
    with pytest.raises(ValueError, match=r"non-finite derivatives at tether \(0.0, 0.0\)"):
        ec.Scene(cone, reference(), tether=(0.0, 0.0))


@pytest.mark.parametrize("engine", ["solves", pytest.param("batched", marks=pytest.mark.slow)])
def test_a_sweep_reports_an_unresolved_start_as_solve_does(engine):
    # The report stage classifies the start's resolution itself (no status rewritten after
    # it): a sweep element with the unresolved start above gets solve's status 8 and NaN.
    scene = ec.Scene(surfaces.sphere(atlas=False), ec.ReferenceCurve(kappa=1.2, tau=0.1), ec.Rod(gamma=0.1, nu=0.5),
                     tether=(1e-6, 0.0), heading=math.pi / 2)
    result = ec.sweep(scene, {"heading": [math.pi / 2, 0.0]}, nodes=64, mode="zip", engine=engine, progress=False,
                      warn=False)
    with pytest.warns(RuntimeWarning):
        sol = ec.solve(scene, nodes=64)
    assert int(result.status[0]) == int(sol.status) == ec._status.UNRESOLVED_START
    assert np.isnan(result.energy[0])
    assert bool(result.converged[1]) and int(result.status[1]) == ec._status.CONVERGED
