"""Discretisations: measured convergence order of the equilibrium energy, and the
derivative and quadrature rules they are built from."""

import math

import jax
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
    # 24 nodes: the fd2 order test's reference, the same program.
    energies = {n: float(ec.solve(scene, nodes=n, discretisation="chebyshev").energy) for n in (6, 12, 24)}
    reference = energies[24]
    assert abs(energies[6] / reference - 1) < 1e-5
    assert abs(energies[12] / reference - 1) < 1e-11


def test_an_inextensible_chebyshev_rod_on_the_sphere_converges_spectrally():
    """Chebyshev imposes Lam = 1 at N - 1 Gauss-Legendre points. At the N nodes the
    conditions were nearly dependent on a curved surface: the stretch's error stayed on the
    highest polynomial's alternating pattern (1e-7 at 12 nodes), the multipliers reduced it
    by 0.25 % per update, and this rod stopped at the iteration limit at 8, 12 and 16 nodes
    (benchmarks/chebyshev_constraints.py)."""
    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=0.8, tau=0.3, length=1.5),
                     ec.Rod(gamma=0.1, extensible=False), tether=(1.0, 0.4), heading=0.7)
    solutions = {n: ec.solve(scene, nodes=n, discretisation="chebyshev") for n in (12, 16)}
    for n, sol in solutions.items():
        assert bool(sol.converged) and int(sol.iterations) <= 20, (n, sol.message)
        assert np.max(np.abs(np.asarray(sol.stretch) - 1.0)) < 1e-9  # interpolated to the nodes
        assert np.asarray(sol.multipliers).shape == (n - 1,)
    # measured 2.2e-10 apart (fd2 extrapolated from 256-1024 nodes: 2.2e-10 and 8e-13 from them)
    assert float(solutions[12].energy) == pytest.approx(float(solutions[16].energy), rel=1e-9)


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


def saddle_helix():
    return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3, length=1.0),
                    ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=0.3)


def test_cubic_splines_converge_at_order_four():
    # The saddle helix: its geometry varies along the rod, where a fourth-order finite-
    # difference scheme with end-corrected weights fell to order 3 (see the Spline docstring).
    scene = saddle_helix()
    reference = float(ec.solve(scene, nodes=24, discretisation="chebyshev").energy)
    nodes = [16, 32]  # one doubling (5.6 measured; the gradient test below shares 32)
    energies = [float(ec.solve(scene, nodes=n, discretisation="spline").energy) for n in nodes]
    order, errors = observed_order(nodes, energies, reference)
    assert order < -3.8, (order, errors)
    assert errors[-1] / reference < 1e-7, errors


def test_spline_basis_matches_scipy():
    from scipy.interpolate import BSpline

    from elasticurve import _bspline

    n, degree = 11, 3
    t = _bspline.knots(n, degree)
    x = np.concatenate([[0.0, 1.0], np.linspace(0.013, 0.987, 40)])
    rows, first = _bspline.basis_rows(n, degree, x, 2)
    for derivative in range(3):
        ours = np.zeros((x.size, n))
        for m in range(x.size):
            ours[m, first[m]:first[m] + degree + 1] = rows[derivative, m]
        theirs = np.stack([BSpline(t, np.eye(n)[j], degree).derivative(derivative)(x) if derivative
                           else BSpline(t, np.eye(n)[j], degree)(x) for j in range(n)], axis=1)
        np.testing.assert_allclose(ours, theirs, atol=1e-11)


@pytest.mark.parametrize("n", [6, 40, 1000])
def test_spline_node_values_and_control_points_convert_exactly(n):
    disc = disc_mod.get("spline")
    s = np.asarray(disc.nodes(2.0, n))
    values = np.stack([np.sin(3 * s), s**2, np.cos(s)], axis=1)
    # Compiled, as a solve runs them (op by op each would compile some 50 small programs).
    control = jax.jit(disc.unknowns_from_values, static_argnums=1)(values, 2.0)
    np.testing.assert_allclose(jax.jit(disc.values_at_nodes, static_argnums=1)(control, 2.0), values, atol=1e-13)
    # The first control point is the curve's start: pinning it pins the tether.
    np.testing.assert_allclose(control[0], values[0], atol=1e-14)


def test_spline_rules_are_exact_on_cubics():
    disc = disc_mod.get("spline")
    n, length = 9, 1.5
    s = np.asarray(disc.nodes(length, n))
    w = np.stack([s**3 - s, 2 * s**2], axis=1)
    control = jax.jit(disc.unknowns_from_values, static_argnums=1)(np.concatenate([w, s[:, None]], axis=1), length)
    both, _ = jax.jit(disc.samples, static_argnums=2)(control[:, :2], control[:, 2], length)
    t = np.asarray(both.s)
    np.testing.assert_allclose(both.w[:, 0], t**3 - t, atol=1e-12)
    np.testing.assert_allclose(both.dw[:, 0], 3 * t**2 - 1, atol=1e-12)
    np.testing.assert_allclose(both.ddw[:, 0], 6 * t, atol=1e-10)
    np.testing.assert_allclose(both.dphi, 1.0, atol=1e-12)
    # Three Gauss points per interval integrate degree 5 exactly.
    assert float(np.sum(both.weight * t**5)) == pytest.approx(length**6 / 6, rel=1e-13)


def test_two_gauss_points_integrate_cubics_but_not_quartics():
    # quadrature_points=2: the k_g term's (w'')^2, quadratic on each interval, is still exact;
    # the rule's error is O(h^4), the Ritz error's order (benchmarks/results/spline_gauss2.md).
    t, weights = disc_mod.Spline(quadrature_points=2)._gauss(9)
    assert t.shape == (12,)
    assert float(np.sum(weights * t**3)) == pytest.approx(0.25, rel=1e-14)
    assert abs(float(np.sum(weights * t**4)) - 0.2) > 1e-6  # 4.3e-6 on 6 intervals; 3 points: 1e-17


@pytest.mark.parametrize(("options", "argument"), [({"quadrature_points": 1}, "quadrature_points"),
                                                   ({"quadrature_points": 2.5}, "quadrature_points"),
                                                   ({"stretch_points": "knots"}, "stretch_points"),
                                                   ({"degree": 5}, "degree")])
def test_spline_options_are_checked(options, argument):
    with pytest.raises(ValueError, match=argument):
        ec.Spline(**options)


def test_spline_equilibrium_energy_gradient_matches_finite_differences():
    # The order test's saddle helix at one of its node counts: its solve's programs serve.
    def e_star(kappa):
        scene = ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=kappa, tau=-0.3, length=1.0),
                         ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=0.3)
        return ec.equilibrium_energy(scene, nodes=32, discretisation="spline")

    grad = float(jax.grad(e_star)(-1.2))
    h = 1e-5
    fd = (float(e_star(-1.2 + h)) - float(e_star(-1.2 - h))) / (2 * h)
    assert grad == pytest.approx(fd, rel=1e-6)


@pytest.fixture
def mass_shift(monkeypatch, tmp_path):
    """Newton's "mass" shift and the spline's frame moves, read when a solve is traced: with
    programs of their own (the process's compiled programs and the persistent store are
    keyed by the source, not by module constants)."""
    from elasticurve import _newton, _objective, _programs

    monkeypatch.setattr(_newton, "INDEFINITE_SHIFT", "mass")
    monkeypatch.setattr(_objective, "RETRACTION_MOVES", "frame")
    monkeypatch.setattr(_programs, "_COMPILED", {})
    saved = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    yield
    jax.config.update("jax_compilation_cache_dir", saved)


@pytest.mark.slow
@pytest.mark.parametrize(("discretisation", "nodes", "order"), [("spline", (32, 64, 128, 256), 3.5),
                                                                 ("fd2", (64, 128, 256, 512), 1.8)])
def test_convergence_study_follows_one_branch_on_the_torus(discretisation, nodes, order, mass_shift):
    # Issue 15. With the library's shift (a power of ten of D = |diag H|, whose size
    # changes with N) fd2 lands on 8.25e-4 at 64/128 nodes and on 1.068e-3 at 256/512, and
    # the spline's branch depends on its retraction's moves. With the "mass" shift
    # (_newton._indefinite_mass_step) each lands on 1.0678e-3 at every node count here
    # (the spline at 16 nodes, whose start curve is 7e-4 off, on 8.26e-4:
    # benchmarks/results/spline_cost_ab.md), with the spline's frame moves.
    scene = ec.Scene(surfaces.torus(), ec.ReferenceCurve(kappa=1.5, tau=0.2, length=3.0),
                     ec.Rod(gamma=0.05, nu=0.3), heading=math.pi / 4)
    energies = [float(ec.solve(scene, nodes=n, discretisation=discretisation).energy) for n in nodes]
    assert max(energies) / min(energies) - 1 < 2e-3, energies
    slope, _ = observed_order(list(nodes[:3]), energies[:3], energies[3])
    assert slope < -order, energies


@pytest.mark.slow
def test_spline_convergence_study_follows_one_branch_on_the_torus():
    # The library's own settings (the spline's moves of both coordinates): one branch from
    # 16 nodes, which no design guarantees (frame moves with this shift split it).
    scene = ec.Scene(surfaces.torus(), ec.ReferenceCurve(kappa=1.5, tau=0.2, length=3.0),
                     ec.Rod(gamma=0.05, nu=0.3), heading=math.pi / 4)
    energies = [float(ec.solve(scene, nodes=n, discretisation="spline").energy) for n in (16, 32, 64, 128)]
    assert max(energies) / min(energies) - 1 < 1e-3, energies
    order, _ = observed_order([16, 32, 64], energies[:3], energies[3])
    assert order < -3.5, energies


# The spline retraction (Objective._retract_spline): the stretch it keeps is the spline's
# own, at the points where the energy samples it (Gauss points) or, for an inextensible rod,
# where Lam = 1 is imposed; not the control polygon's.
def _spline_stretch_after_retraction(extensible, sizes):
    import equinox as eqx
    import jax.numpy as jnp

    from elasticurve import _energy, _solve

    scene = ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                     ec.Rod(gamma=1e-4, nu=0.5, extensible=extensible), tether=(0.0, 0.0), heading=0.5)
    options = _solve.make_options(16, "newton", "spline", scene=scene, linear_solver="banded")
    objective = eqx.filter_jit(lambda: _solve._objective_of(scene, _solve.start_nodes(scene, options),
                                                            options)[1])()
    problem = objective.problem

    def stretch_sq(y):
        w = objective.nodes(y)[:, :2]
        if extensible:
            return _energy.sample_stretch_squared(problem, w)
        return _energy.constraint_stretch(problem, w).lam_sq

    @eqx.filter_jit
    def trial(objective, x, step):
        retracted = objective.retract(x, step)
        value, slope = jax.jvp(stretch_sq, (x,), (step,))
        return retracted, stretch_sq(retracted), value + slope, stretch_sq(x + step)

    x = objective.tether_values
    s = jnp.linspace(0.0, 1.0, 16)  # a smooth bend of the whole rod, tether fixed
    direction = jnp.stack([-jnp.sin(2.0 * s), s**2, s], axis=1).reshape(-1) * objective.mask
    return objective, x, [(size * direction,) + trial(objective, x, size * direction) for size in sizes]


@pytest.mark.parametrize(("extensible", "moves"), [(True, "both"), (True, "tangent"), (True, "frame"),
                                                   (False, "both")])
def test_spline_retraction_keeps_the_splines_own_stretch_with_a_second_order_change(extensible, moves, monkeypatch):
    from elasticurve import _objective

    monkeypatch.setattr(_objective, "RETRACTION_MOVES", moves)  # read when the retraction is traced
    objective, x, trials = _spline_stretch_after_retraction(extensible, (2e-3, 1e-3))
    changes = []
    for step, retracted, stretch, predicted, straight in trials:
        missed = float(np.linalg.norm(np.asarray(straight - predicted)))
        left = float(np.linalg.norm(np.asarray(stretch - predicted)))
        assert missed > 1e-6  # the straight step misses the prediction by O(step^2)
        # Gauss-Newton projections: exact where Lam = 1 is imposed (N - 1 conditions on
        # N - 1 tangential moves); in the least-squares sense at the 3(N - 3) Gauss points,
        # which leaves 2.4 % of the miss here with tangential moves.
        assert left < ((0.2 if moves == "both" else 0.05) if extensible else 1e-3) * missed, (left, missed)
        pinned = np.asarray(objective.mask) == 0.0
        np.testing.assert_array_equal(np.asarray(retracted)[pinned], np.asarray(x)[pinned])
        np.testing.assert_array_equal(np.asarray(retracted).reshape(16, 3)[:, 2],
                                      np.asarray(x + step).reshape(16, 3)[:, 2])
        changes.append(float(np.linalg.norm(np.asarray(retracted - (x + step)))))
    if not extensible or moves in ("tangent", "frame"):
        assert changes[0] / changes[1] == pytest.approx(4.0, rel=0.1)  # a second-order change
    # With moves of both coordinates at the Gauss points the damped least-squares projection
    # also moves along directions the stretch barely sees, by amounts not of second order in
    # this step (0.7x for half the step); Newton keeps the better of the straight and the
    # retracted trial. In each control point's frame, with the normal moves damped by 1e-4,
    # the change is of second order again (4.0x), as with tangential moves.


def _saddle(gamma, extensible):
    return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.2, tau=-0.3),
                    ec.Rod(gamma=gamma, nu=0.5, extensible=extensible), tether=(0.0, 0.0), heading=0.5)


# Slow: compile-bound (three spline programs).
@pytest.mark.slow
def test_spline_stretch_at_the_constraint_points_removes_membrane_locking(monkeypatch):
    # A stiff extensible rod (gamma = 1e-4) must approach the inextensible one. With the
    # stretch at every Gauss point (3(N-3) samples for 2N-2 coordinates) it locks: 1e-2
    # above at 32 nodes. At the N-1 points where an inextensible rod has Lam = 1 it does
    # not (6e-8 at 32 nodes; that rule costs order at gamma = 0.1, see the Spline docstring).
    monkeypatch.setitem(disc_mod.DISCRETISATIONS, "spline-reduced", disc_mod.Spline(stretch_points="constraints"))
    # The extensible solves start from the inextensible minimum, so all three are on one
    # branch: from the default start, with tangential retraction moves and the mass shift,
    # the stiff extensible rod at 32 nodes lands on this scene's other, lower minimum
    # (8.60e-11; the inextensible rod's there is 8.497e-11 at 32-128 nodes, v(L) = -0.06
    # against 0.19).
    inextensible = ec.solve(_saddle(1e-4, False), nodes=32, discretisation="spline")
    limit = float(inextensible.energy)
    init = np.stack([np.asarray(inextensible.u), np.asarray(inextensible.v), np.asarray(inextensible.phi)], axis=1)
    locked = float(ec.solve(_saddle(1e-4, True), nodes=32, discretisation="spline", init=init).energy)
    reduced = float(ec.solve(_saddle(1e-4, True), nodes=32, discretisation="spline-reduced", init=init).energy)
    assert (locked - limit) / limit > 1e-3
    assert abs(reduced - limit) / limit < 1e-6


# Slow: compile-bound (four spline programs).
@pytest.mark.slow
@pytest.mark.parametrize("extensible", [True, False])
def test_stiff_spline_rods_converge_in_few_more_iterations(extensible):
    # The retraction keeps the spline's own stretch: without it, 122 iterations at gamma = 1e-4
    # against 9 at gamma = 1e-1 on this scene (issue 15).
    soft = ec.solve(_saddle(1e-1, extensible), nodes=64, discretisation="spline")
    stiff = ec.solve(_saddle(1e-4, extensible), nodes=64, discretisation="spline")
    assert bool(soft.converged) and bool(stiff.converged), (soft.message, stiff.message)
    assert int(stiff.iterations) <= 3 * int(soft.iterations), (int(stiff.iterations), int(soft.iterations))


# The spline's point Hessians (`_spline_hessian.derivatives`): the chain rule through the
# basis rows must give the coloured products' value, gradient and banded Hessian, for every
# set of sample points the energy uses (Gauss points; the constraint points of an
# inextensible rod or of the reduced stretch rule) and with phi eliminated.
# Two cases in the default suite: the inextensible one has both point sets, the other has phi
# eliminated (two unknowns per control point); the rest are compile-bound, behind slow.
@pytest.mark.parametrize("case", [pytest.param("extensible", marks=pytest.mark.slow), "inextensible",
                                  "phi eliminated", pytest.param("reduced stretch", marks=pytest.mark.slow)])
def test_spline_point_hessians_equal_the_coloured_products(case):
    import equinox as eqx
    import jax.numpy as jnp

    from elasticurve import _solve, _spline_hessian

    kappa = 0.0 if case == "phi eliminated" else -1.2
    scene = ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=kappa, tau=-0.3),
                     ec.Rod(gamma=0.1, nu=0.5, extensible=case != "inextensible"), tether=(0.0, 0.0),
                     heading=0.5)
    disc = disc_mod.Spline(stretch_points="constraints") if case == "reduced stretch" else "spline"
    options = _solve.make_options(16, "newton", disc, scene=scene, linear_solver="banded")
    objective = eqx.filter_jit(lambda: _solve._objective_of(scene, _solve.start_nodes(scene, options),
                                                            options)[1])()
    size = objective.tether_values.shape[0]
    x = objective.tether_values + 0.02 * jnp.sin(0.7 * jnp.arange(size, dtype=float))  # off the start
    lam = 0.3 * jnp.cos(jnp.arange(objective.n_constraints, dtype=float))
    (f1, g1), h1 = eqx.filter_jit(lambda o, x, lam: o.derivatives(x, lam))(objective, x, lam)
    (f2, g2), h2 = eqx.filter_jit(_spline_hessian.derivatives)(objective, x, lam)
    assert objective.components == (2 if case == "phi eliminated" else 3)
    assert float(f2) == pytest.approx(float(f1), rel=1e-13)
    np.testing.assert_allclose(g2, g1, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(g1))))
    assert type(h2) is type(h1) and h2.diag.shape == h1.diag.shape
    d1, d2 = np.asarray(h1.to_dense()), np.asarray(h2.to_dense())
    np.testing.assert_allclose(d2, d1, rtol=0, atol=1e-13 * np.max(np.abs(d1)))
    assert np.max(np.abs(d1)) > 0 and np.count_nonzero(np.abs(d1) > 1e-9 * np.max(np.abs(d1))) > 10 * size
