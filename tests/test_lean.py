"""Each scene computes only what it needs: every shortcut gives the general path's answer."""

import math

import numpy as np
import pytest

import elasticurve as ec
from elasticurve import surfaces
from elasticurve._solve import make_options, scene_is_straight


def straight_rod(extensible=True, surface=None):
    return ec.Scene(surface or surfaces.helicoid(), ec.ReferenceCurve(kappa=0.0, tau=0.2, length=1.0),
                    ec.Rod(gamma=0.1, nu=0.5, extensible=extensible), tether=(0.5, 0.0), heading=math.pi / 2)


# Slow (20 s of compiling each): the default suite keeps the lean path's closed forms
# (test_solve's straight rod on the helicoid axis, test_lean's field subsets).
@pytest.mark.slow
@pytest.mark.parametrize("extensible", [True, False])
def test_eliminating_phi_for_straight_rods_matches_the_general_path(extensible):
    scene = straight_rod(extensible)
    lean = ec.solve(scene, nodes=48)
    general = ec.solve(scene, nodes=48, specialise=False)
    assert bool(lean.converged) and bool(general.converged)
    assert float(lean.energy) == pytest.approx(float(general.energy), rel=1e-12)
    np.testing.assert_allclose(lean.u, general.u, atol=1e-8)
    np.testing.assert_allclose(lean.v, general.v, atol=1e-8)
    # phi is defined up to a constant when kbar = 0 (it only enters through phi').
    np.testing.assert_allclose(np.diff(lean.phi), np.diff(general.phi), atol=1e-8)
    assert float(lean.energy_parts["twist"]) == 0.0


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_eliminating_phi_with_chebyshev_converges_to_the_same_energy():
    scene = straight_rod()
    lean = ec.solve(scene, nodes=16, discretisation="chebyshev")
    general = ec.solve(scene, nodes=16, discretisation="chebyshev", specialise=False)
    assert float(lean.energy) == pytest.approx(float(general.energy), rel=1e-9)


def test_twist_elimination_is_chosen_only_when_kbar_is_known_to_vanish():
    assert scene_is_straight(straight_rod())
    assert make_options(32, "newton", "fd2", scene=straight_rod()).twist_eliminated
    assert not make_options(32, "newton", "fd2", scene=straight_rod(), specialise=False).twist_eliminated
    curved = straight_rod().replace(reference=ec.ReferenceCurve(kappa=1e-9, tau=0.2))
    assert not scene_is_straight(curved)
    by_function = straight_rod().replace(reference=ec.ReferenceCurve(kappa=lambda s: 0.0 * s, tau=0.2))
    assert not scene_is_straight(by_function)  # a callable could be non-zero somewhere


# Closed forms equal autodiff pointwise for every built-in (tests/test_surface.py); here the
# whole solve is compared. Autodiff geometry compiles slowly, so only one surface runs by
# default and the others with --runslow.
@pytest.mark.parametrize("make, tether", [
    pytest.param(lambda: surfaces.hyperbolic_paraboloid(), (0.1, -0.2), marks=pytest.mark.slow),
    pytest.param(lambda: surfaces.sphere(1.3), (1.0, 0.2), marks=pytest.mark.slow),
    pytest.param(lambda: surfaces.catenoid(), (0.3, 0.4), marks=pytest.mark.slow),
    pytest.param(lambda: surfaces.torus(2.0, 0.7), (0.2, 0.5), marks=pytest.mark.slow),
])
def test_closed_form_geometry_matches_autodiff_in_a_solve(make, tether):
    scene = ec.Scene(make(), ec.ReferenceCurve(kappa=1.1, tau=0.3), ec.Rod(gamma=0.1, nu=0.5),
                     tether=tether, heading=0.6)
    lean = ec.solve(scene, nodes=32)
    general = ec.solve(scene, nodes=32, specialise=False)
    assert bool(lean.converged) and bool(general.converged)
    assert float(lean.energy) == pytest.approx(float(general.energy), rel=1e-10)
    np.testing.assert_allclose(lean.xyz, general.xyz, atol=1e-8)


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_umbilic_shortcut_on_the_sphere_matches_the_general_path():
    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.4, tau=0.2), ec.Rod(gamma=0.1, nu=0.5),
                     tether=(1.0, 0.0), heading=0.3)
    assert scene.surface.umbilic and not scene.surface.general().umbilic
    lean = ec.solve(scene, nodes=32)
    general = ec.solve(scene, nodes=32, specialise=False)
    assert float(lean.energy) == pytest.approx(float(general.energy), rel=1e-10)


def test_unrequested_fields_are_not_returned():
    scene = straight_rod(surface=surfaces.cylinder())
    sol = ec.solve(scene, nodes=32, fields=("k_g", "stretch"))
    assert sol.axial_stress is None and sol.xyz is None and sol.k_n is None
    full = ec.solve(scene, nodes=32)
    np.testing.assert_allclose(sol.k_g, full.k_g, rtol=1e-14)
    assert float(sol.energy) == float(full.energy)
    with pytest.raises(ValueError, match="unknown name"):
        ec.solve(scene, nodes=32, fields=("curvature",))


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_eliminating_phi_with_splines_matches_the_general_path():
    scene = straight_rod()
    lean = ec.solve(scene, nodes=24, discretisation="spline")
    general = ec.solve(scene, nodes=24, discretisation="spline", specialise=False)
    assert bool(lean.converged) and bool(general.converged)
    assert float(lean.energy) == pytest.approx(float(general.energy), rel=1e-10)
    np.testing.assert_allclose(lean.u, general.u, atol=1e-8)
    np.testing.assert_allclose(np.diff(lean.phi), np.diff(general.phi), atol=1e-7)
