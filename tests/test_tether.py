"""The outer problem over the tether: envelope gradients, the loose-solve correction,
symmetry orbits, the trust-region loop (interior minimum, box boundary, periodic wrap)
and the multi-start over headings.

Surfaces here carry closed-form geometry (the catenoid and the hyperbolic paraboloid are
written as Monge-style derivatives below) so that each compiled program costs seconds;
every test uses 32 nodes and module-scoped compiled functions.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import elasticurve as ec
from elasticurve import _compilation, _envelope, _programs, _tether, _trust_region, surfaces
from elasticurve._solve import make_options, run_stages
from elasticurve._surface import geometry_from_derivatives

N = 32
INEXTENSIBLE = ec.Rod(gamma=0.1, nu=0.0, extensible=False)
EXTENSIBLE = ec.Rod(gamma=0.1, nu=0.5)


def jit(fun):
    """`jax.jit` with the library's compile options, which in the suite include XLA's level
    0 (conftest): these tests' own programs are whole solves and gradients, compile-bound."""
    return jax.jit(fun, compiler_options=dict(_compilation.COMPILER_OPTIONS) or None)


def _stack(a, b, c):
    return jnp.stack([a, b, c], axis=-1)


def _catenoid(u, v, c):
    return jnp.stack([c * jnp.sin(u) * jnp.cosh(v / c), c * jnp.cos(u) * jnp.cosh(v / c), v])


def _catenoid_geometry(u, v, c):
    """eq.64 with X and its first and second derivatives written out."""
    su, cu, ch, sh = jnp.sin(u), jnp.cos(u), jnp.cosh(v / c), jnp.sinh(v / c)
    z = jnp.zeros_like(u)
    return geometry_from_derivatives(
        _stack(c * su * ch, c * cu * ch, v), _stack(c * cu * ch, -c * su * ch, z),
        _stack(su * sh, cu * sh, z + 1.0), _stack(-c * su * ch, -c * cu * ch, z),
        _stack(cu * sh, -su * sh, z), _stack(su * ch / c, cu * ch / c, z))


def catenoid(c=1.0):
    return ec.Surface(_catenoid, {"c": c}, name="catenoid (closed form)", period=(2 * math.pi, None),
                      closed_form=_catenoid_geometry)


def _paraboloid(u, v, c):
    return jnp.stack([u, v, 0.5 * c * (u**2 - v**2)])


def _paraboloid_geometry(u, v, c):
    """eq.58 with its derivatives written out."""
    z, o = jnp.zeros_like(u), jnp.ones_like(u)
    return geometry_from_derivatives(_stack(u, v, 0.5 * c * (u**2 - v**2)), _stack(o, z, c * u),
                                     _stack(z, o, -c * v), _stack(z, z, c * o), _stack(z, z, z),
                                     _stack(z, z, -c * o))


def hyperbolic_paraboloid(c=1.0):
    return ec.Surface(_paraboloid, {"c": c}, name="hyperbolic paraboloid (closed form)",
                      closed_form=_paraboloid_geometry)


def value_and_grad_program(traced=True):
    """E* and its gradient with respect to the whole scene: `traced`, under `jit` one compiled
    program per surface and rod type (the traced path of `equilibrium_energy`); without,
    its concrete path: `solve`'s compiled stages (shared with every solve of the scene
    structure, the loop's too) and two small envelope programs."""
    f = jax.value_and_grad(lambda scene: ec.equilibrium_energy(scene, N, has_aux=True), has_aux=True)
    return jit(f) if traced else f


@pytest.fixture(scope="module")
def energy_and_grad():
    """The catenoid's (inextensible): the concrete path, whose stages the catenoid loops
    below share (the sphere's test keeps the traced one)."""
    return value_and_grad_program(traced=False)


def central_difference(f, x, h):
    """Richardson-extrapolated central difference (error O(h^4))."""
    d1 = (f(x + h) - f(x - h)) / (2 * h)
    d2 = (f(x + 2 * h) - f(x - 2 * h)) / (4 * h)
    return (4 * d1 - d2) / 3


# Leaves of a scene: (name, getter) for the finite-difference checks.
LEAVES = [
    ("v0", lambda s: s.tether[1]),
    ("kappa", lambda s: s.reference.kappa),
    ("tau", lambda s: s.reference.tau),
    ("length", lambda s: s.reference.length),
    ("gamma_h", lambda s: s.rod.size_h),
    ("gamma_w", lambda s: s.rod.size_w),
    ("nu", lambda s: s.rod.nu),
    ("c", lambda s: s.surface.params["c"]),
]


def _set(scene, name, getter, value):
    if name == "v0":
        return eqx.tree_at(lambda s: s.tether, scene, scene.tether.at[1].set(value))
    return eqx.tree_at(getter, scene, jnp.full_like(getter(scene), value))


def test_gradient_matches_finite_differences_of_tight_solves(energy_and_grad):
    """Inextensible rod on the catenoid: the envelope gradient includes the constraint's
    reaction (the multiplier term); compare with Richardson-extrapolated central
    differences of converged solves, for the tether and every traced value."""
    scene = ec.Scene(catenoid(), ec.ReferenceCurve(kappa=0.8, tau=0.2, length=1.0),
                     ec.Rod(gamma=0.1, nu=0.3, extensible=False), tether=(0.4, 0.35), heading=0.2)
    (energy, aux), grad = energy_and_grad(scene)
    assert int(aux["status"]) == 0
    for name, getter in LEAVES:
        x = float(getter(scene))
        h = 1e-3 * max(abs(x), 0.1)

        def f(value, name=name, getter=getter):
            return float(ec.equilibrium_energy(_set(scene, name, getter, value), N))

        reference = central_difference(f, x, h)
        got = float(getter(grad))
        assert abs(got - reference) <= 1e-5 * abs(reference), (name, got, reference)
    # The heading only picks the branch.
    assert float(grad.heading) == 0.0


def test_catenoid_rotation_is_a_symmetry_orbit(energy_and_grad):
    """Rotating about the catenoid's axis moves u0: dE*/du0 vanishes, dE*/dv0 does not."""
    scene = ec.Scene(catenoid(), ec.ReferenceCurve(kappa=1.2, tau=0.3), INEXTENSIBLE, tether=(2.0, 0.5),
                     heading=0.7)
    (_, aux), grad = energy_and_grad(scene)
    assert int(aux["status"]) == 0
    du, dv = (float(g) for g in grad.tether)
    assert abs(dv) > 1e-4 * abs(float(grad.reference.kappa))
    assert abs(du) <= 1e-9 * abs(dv)


@pytest.fixture(scope="module")
def sphere_program():
    return value_and_grad_program()


def test_sphere_great_circle_gradient_is_analytic_and_symmetric(sphere_program):
    """Inextensible great-circle arc, kbar < 1: E = (h^2/3)(1/R - kbar)^2 with h = gamma L
    (PHYSICS.md). Its derivatives in kbar, gamma_h, R and L are known; every rotation of the
    sphere is a symmetry, so both tether components of the gradient vanish."""
    kbar, gamma = 0.6, 0.1
    scene = ec.Scene(surfaces.sphere(1.0), ec.ReferenceCurve(kappa=kbar, tau=0.0), INEXTENSIBLE,
                     tether=(1.0, 0.3), heading=0.4)
    (energy, aux), grad = sphere_program(scene)
    c = gamma**2 / 3
    assert int(aux["status"]) == 0
    assert float(energy) == pytest.approx(c * (1 - kbar) ** 2, rel=1e-10)
    assert float(grad.reference.kappa) == pytest.approx(-2 * c * (1 - kbar), rel=1e-8)
    assert float(grad.rod.size_h) == pytest.approx(2 * gamma / 3 * (1 - kbar) ** 2, rel=1e-8)
    assert float(grad.surface.params["radius"]) == pytest.approx(-2 * c * (1 - kbar), rel=1e-8)
    assert float(grad.reference.length) == pytest.approx(2 * gamma**2 / 3 * (1 - kbar) ** 2, rel=1e-8)
    assert abs(float(grad.rod.size_w)) < 1e-12
    assert np.max(np.abs(np.asarray(grad.tether))) < 1e-9 * abs(float(grad.reference.kappa))


@pytest.fixture(scope="module")
def correction_program():
    """Gradient of the surrogate in the scene at given nodes, with and without the
    one-solve correction (the correction is a traced switch, so one compile)."""
    options = make_options(N, "newton", "fd2")

    def gradients(scene, x, lam, switch):
        objective, _ = _envelope._objective(scene, x, options)
        delta = switch * _envelope._linearisation(scene, x, lam, options)["delta"]
        return jax.grad(lambda s: _envelope._surrogate(s, x, lam, delta, 0.0, options))(scene)  # fd2: no held heading

    def solve(scene):  # the library's stages, shared with the file's other cylinder solves
        return run_stages(scene, None, options)[0]

    return jit(gradients), solve


def test_loose_inner_solve_is_corrected_to_second_order(correction_program):
    """Evaluate the gradient at the minimiser of a neighbouring scene (kbar + d), an inner
    error of O(d) along a physical direction: the plain envelope gradient errs by O(d),
    the corrected one by O(d^2)."""
    gradients, solve = correction_program
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=1.2, tau=0.3), EXTENSIBLE,
                     tether=(0.0, 0.0), heading=0.5)
    lam = jnp.zeros(0)
    exact = gradients(scene, _envelope.raw_nodes(solve(scene)).reshape(-1), lam, 0.0)

    def errors(d):
        neighbour = eqx.tree_at(lambda s: s.reference.kappa, scene, scene.reference.kappa + d)
        x = _envelope.raw_nodes(solve(neighbour)).reshape(-1)
        out = []
        for switch in (0.0, 1.0):
            g = gradients(scene, x, lam, switch)
            out.append(max(abs(float(getter(g)) / float(getter(exact)) - 1) for _, getter in LEAVES[1:7]))
        return out

    plain_1, corrected_1 = errors(1e-3)
    plain_2, corrected_2 = errors(1e-4)
    assert plain_1 > 1e-2 and plain_2 / plain_1 == pytest.approx(0.1, rel=0.1)  # first order
    assert corrected_2 / corrected_1 == pytest.approx(0.01, rel=0.1)  # second order
    assert corrected_2 < 1e-4 * plain_2 * 1e3 and corrected_2 < 2e-5


def test_cylinder_translation_and_rotation_are_symmetry_orbits(correction_program):
    """Axial translation (u) and rotation about the axis (v) of the cylinder: both tether
    components of the envelope gradient (the surrogate at the minimiser, as in
    `equilibrium_energy`) vanish for the paper's incompatible helix, an extensible rod."""
    gradients, solve = correction_program
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), EXTENSIBLE,
                     tether=(0.3, 1.0), heading=math.atan2(0.7, 0.4))
    raw = solve(scene)
    assert int(raw["status"]) == 0 and float(raw["energy"]) > 0
    grad = gradients(scene, _envelope.raw_nodes(raw).reshape(-1), jnp.zeros(0), 1.0)
    assert np.max(np.abs(np.asarray(grad.tether))) < 1e-9 * abs(float(grad.reference.kappa))


@pytest.fixture(scope="module")
def catenoid_runs():
    """Two headings at once (vmap): one compiled outer loop for the three tests below."""
    scene = ec.Scene(catenoid(), ec.ReferenceCurve(kappa=0.8, tau=0.0), INEXTENSIBLE, tether=(6.2, 0.3))
    headings = (0.0, 0.15)
    free = ec.optimize_tether(scene, N, headings=headings, max_steps=14, warn=False)
    boxed = ec.optimize_tether(scene, N, headings=headings, max_steps=14, box=(None, (0.2, 0.5)), warn=False)
    return scene, free, boxed


def test_outer_loop_descends_to_the_compatible_tether(catenoid_runs):
    """kbar = 0.8 on the catenoid has a zero-energy tether near v0 = 0.693: the loop gets
    there from v0 = 0.3, every accepted step lowers E*, and u0 (a symmetry orbit) stays."""
    scene, result, _ = catenoid_runs
    assert isinstance(result.solution, ec.Solution) and bool(result.solution.converged)
    start_energy = float(result.starts.path.energy[0, 0])
    assert float(result.energy) < 1e-7 * start_energy
    assert float(result.tether[1]) == pytest.approx(0.693, abs=2e-3)
    assert float(result.tether[0]) == pytest.approx(6.2, abs=1e-4)
    assert float(result.solution.u[0]) == pytest.approx(float(result.tether[0]), abs=0.0)
    accepted = np.asarray(result.path.energy)[np.asarray(result.path.accepted)]
    assert np.all(np.diff(accepted) < 0)
    assert result.inner_solves == int(np.sum(result.starts.inner_solves))
    assert result.path.tether.shape == (int(np.asarray(result.starts.inner_solves)[
        int(np.argmin(np.asarray(result.starts.energy)))]), 2)


def test_multi_start_returns_every_heading_and_the_lowest(catenoid_runs):
    _, result, _ = catenoid_runs
    energies = np.asarray(result.starts.energy)
    assert energies.shape == (2,) and np.asarray(result.headings).shape == (2,)
    assert float(result.energy) == np.min(energies)
    assert result.starts.solution.u.shape == (2, N)
    assert "starts" in result.summary()


def test_boundary_stop_is_reported_not_a_minimum(catenoid_runs):
    """With v0 confined to [0.2, 0.5], E* keeps falling out of the box: the loop stops on
    the face v0 = 0.5 with the gradient pointing outwards, and says so."""
    _, _, result = catenoid_runs
    assert int(result.status) == _tether.BOUNDARY and not bool(result.converged)
    assert "no interior minimum" in result.message
    assert float(result.tether[1]) == 0.5 and bool(result.on_boundary[1])
    assert float(result.gradient[1]) < 0  # E* decreases for larger v0
    assert result.inner_solves <= 10


def test_trust_region_step_solves_the_subproblem():
    """Exact 2D trust region: the Newton step when it fits, else a boundary step no worse
    than any point sampled on the boundary circle."""
    g = jnp.array([1.0, -2.0])
    h = jnp.array([[2.0, 0.3], [0.3, 1.0]])
    metric = jnp.array([[1.0, 0.2], [0.2, 2.0]])
    newton = -jnp.linalg.solve(h, g)
    np.testing.assert_allclose(_trust_region.trust_region_step(g, h, metric, 100.0), newton, rtol=1e-12)
    for hess in (h, jnp.array([[-1.0, 0.2], [0.2, 0.5]])):
        s = _trust_region.trust_region_step(g, hess, metric, 0.5)
        assert float(s @ metric @ s) == pytest.approx(0.25, rel=1e-9)
        gn, hn = np.asarray(g), np.asarray(hess)
        angles = np.linspace(0, 2 * np.pi, 721)
        ring = np.linalg.solve(np.linalg.cholesky(np.asarray(metric)).T, 0.5 * np.stack([np.cos(angles),
                                                                                         np.sin(angles)]))
        ring_model = gn @ ring + 0.5 * np.sum(ring * (hn @ ring), axis=0)
        sn = np.asarray(s)
        assert gn @ sn + 0.5 * sn @ hn @ sn <= np.min(ring_model) + 1e-12


def test_periodic_wrap_and_box_checks():
    np.testing.assert_allclose(_trust_region.wrap(jnp.array([7.0, -0.5]), jnp.array([2 * math.pi, 0.0])),
                               [7.0 - 2 * math.pi, -0.5])
    scene = ec.Scene(hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.1), EXTENSIBLE, tether=(0.1, 0.1))
    with pytest.raises(ValueError, match="outside the box"):
        ec.optimize_tether(scene, N, box=((0.2, 1.0), None))
    with pytest.raises(ValueError, match="min < max"):
        ec.optimize_tether(scene, N, box=((1.0, -1.0), None))
    sphere = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=0.5), EXTENSIBLE, tether=(1.0, 0.0))
    with pytest.raises(ValueError, match="open domain"):
        ec.optimize_tether(sphere, N, box=((0.0, 2.0), None))
    with pytest.raises(ValueError, match="init or headings"):
        ec.optimize_tether(scene, N, headings=(0.0, 1.0), init=np.zeros((N, 3)))
    lo, hi, periods, _ = _tether._box(sphere, None, 1e-3)
    np.testing.assert_allclose(lo, [1e-3, -np.inf])
    np.testing.assert_allclose(periods, [0.0, 2 * math.pi])


@pytest.mark.slow
def test_hyperbolic_paraboloid_stops_on_the_box():
    """The paper's planar rod kbar = -1.1 on the hyperbolic paraboloid: E* has no interior
    minimum, so a box-bounded loop ends on the box with status 1 (never runs away)."""
    scene = ec.Scene(hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=-1.1), EXTENSIBLE, tether=(0.1, 0.1))
    result = ec.optimize_tether(scene, N, box=((-0.5, 0.5), (-0.5, 0.5)), max_steps=30, warn=False)
    assert int(result.status) == _tether.BOUNDARY
    assert bool(np.any(np.asarray(result.on_boundary)))
    assert float(result.energy) < float(result.path.energy[0])


@pytest.mark.slow
def test_single_start_equals_the_batched_start():
    scene = ec.Scene(catenoid(), ec.ReferenceCurve(kappa=0.8, tau=0.0), INEXTENSIBLE, tether=(6.2, 0.3),
                     heading=0.15)
    single = ec.optimize_tether(scene, N, max_steps=14, warn=False)
    batched = ec.optimize_tether(scene, N, headings=(0.0, 0.15), max_steps=14, warn=False)
    np.testing.assert_allclose(float(single.energy), float(batched.starts.energy[1]), rtol=1e-12)
    np.testing.assert_allclose(single.tether, batched.starts.tether[1], rtol=1e-12)


@pytest.mark.parametrize("max_iterations", [200, 2])
def test_the_gradients_forward_and_reverse_modes_agree(max_iterations, monkeypatch):
    """E*'s gradient is taken in forward mode for scenes of few traced scalars and in
    reverse mode for the others (`_envelope.FORWARD_GRADIENT_SCALARS`). At a converged
    inner solve and at one stopped after two Newton iterations (Delta of 2e-5 there, where
    the correction matters), both give the default scene's derivative in every traced value
    to 1e-12 of the largest entry (measured: 4e-14)."""
    scene = jax.tree_util.tree_map(jnp.asarray, ec.Scene(
        surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), EXTENSIBLE, tether=(0.0, 0.0),
        heading=math.atan2(0.7, 0.4)))
    options = make_options(N, "newton", "fd2", max_iterations=max_iterations)
    _, (x, lam, delta, reaction) = _envelope._forward(options, True, scene, None)
    assert float(jnp.max(jnp.abs(delta))) > (1e-5 if max_iterations == 2 else 0.0)
    gradients = []
    for scalars in (_envelope.FORWARD_GRADIENT_SCALARS, 0):  # forward mode, then reverse mode
        monkeypatch.setattr(_envelope, "FORWARD_GRADIENT_SCALARS", scalars)
        # A function of its own per mode: jit's cache is keyed by the function, not by the global.
        got = jax.jit(lambda *a: _envelope._surrogate_gradient(*a, options=options))(
            scene, x, lam, delta, reaction, 1.0)
        gradients.append(ravel_pytree(got)[0])
    forward, reverse = gradients
    assert float(jnp.max(jnp.abs(forward - reverse))) <= 1e-12 * float(jnp.max(jnp.abs(forward)))


@pytest.mark.slow
def test_real_loose_solve_gradient_is_corrected():
    """A genuinely loose inner solve (a two-iteration budget) with the correction is
    closer to the tight gradient than without."""
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=1.2, tau=0.3), EXTENSIBLE,
                     tether=(0.0, 0.0), heading=0.5)
    tight = jax.grad(lambda s: ec.equilibrium_energy(s, N))(scene)
    errors = []
    for correction in (False, True):
        loose = jax.grad(lambda s, c=correction: ec.equilibrium_energy(s, N, max_iterations=3,
                                                                         correction=c))(scene)
        errors.append(abs(float(loose.reference.kappa) - float(tight.reference.kappa)))
    # Measured: 4.0e-4 without the correction, 6.7e-5 with it (a sixfold gain; the budget
    # stops Newton before its quadratic phase, so the inner error is not yet small).
    assert errors[1] < 0.25 * errors[0]


# ---------------------------------------------------------------------------------------
# Flat and near-zero landscapes (issue 17): the helicoid's compatible helix, a valley of
# tethers on an ellipsoid, long descents to a box corner and distinct minima of a
# multi-start. The helicoid is a built-in (closed form); the ellipsoid a user lambda.
# ---------------------------------------------------------------------------------------

HELIX = ec.ReferenceCurve(kappa=0.5, tau=0.5)


def helicoid_scene(u0, rod=EXTENSIBLE):
    return ec.Scene(surfaces.helicoid(), HELIX, rod, tether=(u0, 0.0), heading=math.pi / 2)


@pytest.mark.parametrize("rod", [EXTENSIBLE, pytest.param(INEXTENSIBLE, marks=pytest.mark.slow)],
                         ids=["extensible", "inextensible"])
def test_helicoid_helix_reaches_the_compatible_tether(rod):
    """kbar = taubar = 0.5 on the helicoid is the coordinate helix u = 1 (E* = 0 there).
    From u0 = 0.95 (E* = 1.9e-9, on the branch that reaches it) the loop goes on until the
    predicted gain is below 1e-10 E* + the inner accuracy rtol (|E*| + floor) ~ 3e-19: the
    previous absolute tolerance 1e-10 (|E*| + floor) ~ 3e-17 stopped this path at
    E* = 9.7e-18 (measured, both rods). v0 is a symmetry (the helicoid's screw motion), so
    the minimum is a valley along v."""
    result = ec.optimize_tether(helicoid_scene(0.95, rod), N, max_steps=30, warn=False)
    assert bool(result.converged) and int(result.status) == _tether.VALLEY
    assert float(result.energy) <= 1e-20
    assert abs(float(result.tether[0]) - 1.0) <= 1e-3
    assert result.inner_solves <= 6
    # The first step (the Newton step, to u0 = 1.125) lands on another branch of inner
    # minima, lower than the start (1.2e-9 against 1.9e-9) but not the continuation of the
    # start's solution: rejected by the branch test, not by its energy. Accepted, it led
    # to that branch's minimum, 1.19e-10 at u0 = 1.249 (measured before the test).
    assert not bool(result.path.accepted[1]) and float(result.path.energy[1]) < float(result.path.energy[0])
    assert float(result.path.tether[1, 0]) > 1.1
    direction = np.asarray(result.valley_direction)
    # Unit in the metric a_vv = 1 + u^2 = 2, along v.
    assert abs(direction[0]) <= 1e-6 and direction[1] == pytest.approx(1 / math.sqrt(2), rel=1e-6)
    tolerance = 1e-10 * float(result.energy) + 1e-12 * (float(result.energy) + 0.1**2 / 3 * 1e-4)
    assert float(result.decrement) <= tolerance


def test_new_tolerances_reuse_the_tether_programs():
    """The outer step and model take the inner solver's limits, outer_rtol, valley_rtol and
    max_radius as arguments: a loop with other values compiles nothing, and they act (a
    looser tolerance stops the helicoid's path one inner solve earlier, on a higher E*)."""
    tight = ec.optimize_tether(helicoid_scene(0.95), N, max_steps=30, warn=False)
    before = _programs.compiled_count()
    loose = ec.optimize_tether(helicoid_scene(0.95), N, max_steps=30, warn=False, outer_rtol=1e-2, rtol=1e-8,
                               max_iterations=150, valley_rtol=0.2, max_radius=0.8)
    assert _programs.compiled_count() == before
    assert bool(loose.converged) and loose.inner_solves < tight.inner_solves
    assert float(tight.energy) < float(loose.energy) <= 1e-15
    # Its stopping test is the loose one: the decrement below 1e-2 E* + 1e-8 (E* + floor).
    floor = 0.1**2 / 3 * 1e-4
    assert float(loose.decrement) <= 1e-2 * float(loose.energy) + 1e-8 * (float(loose.energy) + floor)


def test_follow_branch_false_accepts_the_jump():
    """With the branch test off, the same first step from u0 = 0.95 (to 1.125, onto another
    branch of inner minima with lower E*) passes the ratio test, and the loop ends at that
    branch's minimum, 1.18e-10 at u0 = 1.249, not at the compatible helix (measured)."""
    result = ec.optimize_tether(helicoid_scene(0.95), N, max_steps=30, warn=False, follow_branch=False)
    assert bool(result.path.accepted[1]) and float(result.path.tether[1, 0]) > 1.1
    assert bool(result.converged) and float(result.energy) > 1e-11
    assert abs(float(result.tether[0]) - 1.0) > 0.1
    with pytest.raises(ValueError, match="follow_branch"):
        ec.optimize_tether(helicoid_scene(0.95), N, follow_branch=1)


@pytest.fixture(scope="module")
def helicoid_multi_start():
    # Without fresh solves: the branches' own minima (by default their E* below the energy
    # floor would start fresh solves along the rod, the test after the next).
    return ec.optimize_tether(helicoid_scene(0.6), N, headings=(math.pi / 2, 0.0, math.pi / 4),
                              box=((0.2, 2.0), None), max_steps=30, warn=False, fresh_check=False, probes=0)


def test_helicoid_from_far_ends_on_its_branch_and_counts_minima(helicoid_multi_start):
    """From u0 = 0.6 the inner solves follow branches whose E*(u0) has local minima of
    1e-9 (u0 = 0.737) and 1.2e-10 (u0 = 0.888) (the compatible helix's branch does not
    reach u0 = 0.6: E* rises to 5e-9 on it by u0 = 0.87, benchmarks/README.md). Heading
    pi/2 ends at the first, headings 0 and pi/4 both at the second (at v0 differing along
    the screw symmetry's valley): two distinct minima among three converged starts, each a
    true minimum of its branch (zero gradient, positive u0 curvature)."""
    result = helicoid_multi_start
    starts = result.starts
    assert np.all(np.isin(np.asarray(starts.status), _tether.MINIMA))
    assert result.n_distinct_minima == 2
    assert np.asarray(result.minimum_index).tolist() == [0, 1, 1]
    energies = np.asarray(starts.energy)
    assert energies[0] == pytest.approx(1.005e-9, rel=1e-2) and energies[1] == pytest.approx(1.18e-10, rel=2e-2)
    assert float(result.energy) == np.min(energies)
    assert abs(float(starts.tether[1, 0]) - float(starts.tether[2, 0])) <= 1e-3
    assert np.all(np.asarray(starts.hessian)[:, 0, 0] > 0)
    assert np.all(np.abs(np.asarray(starts.gradient)[:, 0]) <= 1e-4 * np.sqrt(energies))
    assert "2 distinct minima" in result.summary()


def test_fresh_solves_along_the_rod_reach_the_compatible_tether():
    """From u0 = 0.6 the loop's continued branch has its minimum at 1.005e-9, u0 = 0.737
    (the test above): below the energy floor (1e-4 of 0.1^2 / 3 x 1), nearly stress-free,
    so by default the loop solves afresh there. The fresh check there (one solve from the scene's own geodesic start)
    lands on the same branch: no switch. Of 8 fresh solves at tethers along the rod's
    equilibrium there (its nodes at s = 1/8 .. 1; the rod runs from u = 0.737 to 1.04),
    the one at u = 0.995 lands on the compatible helix's branch, E* = 2.8e-11: taken, and
    the loop descends to u0 = 1 (measured: 3.2e-19, 17 solves; at 64 nodes 7.6e-20 in 17,
    Nelder-Mead 210 to 1.2e-10)."""
    result = ec.optimize_tether(helicoid_scene(0.6), N, box=((0.2, 2.0), None), max_steps=30, warn=False)
    assert bool(result.converged) and int(result.status) == _tether.VALLEY
    assert float(result.energy) <= 1e-12 and abs(float(result.tether[0]) - 1.0) <= 1e-3
    assert result.branch_switches == 1 and result.inner_solves <= 17
    fresh = np.asarray(result.path.fresh)
    energy = np.asarray(result.path.energy)
    accepted = np.asarray(result.path.accepted)
    assert fresh[0] and fresh.sum() == 1 + 1 + 8  # the first solve, the check, the probes
    # The check: at the minimum's tether, the same branch (E* to 1e-9), not taken.
    check = int(np.flatnonzero(fresh)[1])
    np.testing.assert_allclose(np.asarray(result.path.tether)[check], np.asarray(result.path.tether)[check - 1])
    assert energy[check] == pytest.approx(energy[check - 1], rel=1e-9) and not accepted[check]
    assert energy[check] == pytest.approx(1.005e-9, rel=1e-2)
    # The probes: 7 recorded, the lowest offered last and taken (lower than the minimum).
    probes = np.flatnonzero(fresh)[2:]
    assert not np.any(accepted[probes[:-1]]) and accepted[probes[-1]]
    assert energy[probes[-1]] == np.min(energy[probes]) < 0.1 * energy[check]
    assert "1 branch switch" in result.summary()


# Slow: the inextensible helicoid's programs (compile-bound, as its parametrised case above).
@pytest.mark.slow
def test_fresh_solves_along_the_rod_reach_the_compatible_tether_inextensible():
    """The inextensible rod from u0 = 0.6: the default loop ends at 1.013e-9, u0 = 0.737;
    the fresh check and 8 probes take it to u0 = 1 (measured: 1.7e-26, 18 solves, one
    branch switch; at 64 nodes with the benchmark's helix start 8.9e-20 in 19, against
    Nelder-Mead's 112 to 1.2e-10)."""
    scene = helicoid_scene(0.6, INEXTENSIBLE)
    plain = ec.optimize_tether(scene, N, box=((0.2, 2.0), None), max_steps=30, warn=False, fresh_check=False,
                               probes=0)
    assert bool(plain.converged) and float(plain.energy) > 5e-10 and abs(float(plain.tether[0]) - 0.737) < 1e-2
    result = ec.optimize_tether(scene, N, box=((0.2, 2.0), None), max_steps=30, warn=False, fresh_check=True,
                                probes=8)
    assert bool(result.converged) and result.branch_switches == 1
    assert float(result.energy) <= 1e-12 and abs(float(result.tether[0]) - 1.0) <= 1e-3
    assert result.inner_solves <= 18 and int(np.sum(np.asarray(result.path.fresh))) == 1 + 1 + 8


def test_fresh_arguments_are_checked():
    scene = helicoid_scene(0.6)
    for kwargs, name in ((dict(fresh_check=1), "fresh_check"), (dict(probes=-1), "probes"),
                         (dict(probes=True), "probes"), (dict(probes=N), "probes")):
        with pytest.raises(ValueError, match=name):
            ec.optimize_tether(scene, N, **kwargs)


def _ellipsoid(u, v):
    return jnp.stack([1.5 * jnp.sin(u) * jnp.cos(v), jnp.sin(u) * jnp.sin(v), 0.7 * jnp.cos(u)])


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_ellipsoid_valley_is_reported_with_its_direction():
    """kbar = 1, L = 2 on the ellipsoid (1.5, 1, 0.7), a user lambda with no domain:
    E* falls from 4.6e-5 to 6e-11 into a valley of nearly stress-free tethers (outer
    Hessian eigenvalues 1e-5 and 8e-10). The loop stops within valley_rtol = 0.1 of the
    valley's floor (5.998e-11, where Newton converges after 24 solves) and reports the
    valley's direction, an eigenvector of the near-null curvature."""
    scene = ec.Scene(ec.Surface(_ellipsoid), ec.ReferenceCurve(kappa=1.0, length=2.0), ec.Rod(gamma=0.05, nu=0.3),
                     tether=(math.pi / 2, 0.3), heading=math.pi / 2)
    # radius 0.1: from the default 0.5 the first steps land further along the valley, at
    # another local minimum along it (2.89e-10 at (0.638, -0.851), soft curvature 4.5e-9 > 0,
    # 14 solves; measured), which this test of the valley's floor is not about.
    # No fresh solves (by default 9 more at this nearly stress-free minimum, which land on
    # the same branch: benchmarks/results/tether.md): this test is about the valley stop.
    result = ec.optimize_tether(scene, N, max_steps=30, warn=False, radius=0.1, fresh_check=False, probes=0)
    assert int(result.status) == _tether.VALLEY and bool(result.converged)
    assert float(result.energy) <= 1.1 * 5.998e-11 and float(result.energy) < 2e-6 * float(result.path.energy[0])
    assert result.inner_solves <= 16
    g = scene.surface.geometry(result.tether[0], result.tether[1])
    metric = np.array([[float(g.a_uu), float(g.a_uv)], [float(g.a_uv), float(g.a_vv)]])
    d = np.asarray(result.valley_direction)
    assert d @ metric @ d == pytest.approx(1.0, rel=1e-9)
    h = np.asarray(result.hessian)
    curvatures = np.linalg.eigvalsh(np.linalg.solve(np.linalg.cholesky(metric), np.linalg.solve(
        np.linalg.cholesky(metric), h).T))
    assert curvatures[0] <= 1e-3 * curvatures[1]
    # Along the valley direction the curvature is the near-null one.
    assert d @ h @ d == pytest.approx(curvatures[0], rel=1e-6, abs=1e-9 * curvatures[1])
    assert "valley direction" in result.summary()


@pytest.mark.parametrize("kappa, tau, corner, solves", [(-1.1, 0.0, (1.0, 1.0), 4), (-1.2, -0.3, (1.0, -1.0), 5)],
                         ids=["planar", "helix"])
def test_long_descent_to_the_box_corner_is_fast(kappa, tau, corner, solves):
    """The paper's planar rod kbar = -1.1 and helix kbar = -1.2, taubar = -0.3 on the
    hyperbolic paraboloid: E* falls to a box corner, 1.3 rod lengths away. The trust region
    starts at half a rod length and triples after each well-predicted step on its boundary;
    a step that crosses a face is projected onto it and, when the model still descends
    there, goes on to the face. Measured: 4 and 5 inner solves (5 and 6 from radius 0.1;
    Nelder-Mead 32 and 26 at 64 nodes)."""
    scene = ec.Scene(hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=kappa, tau=tau), EXTENSIBLE, tether=(0.1, 0.1))
    result = ec.optimize_tether(scene, N, box=((-1.0, 1.0), (-1.0, 1.0)), warn=False)
    assert int(result.status) == _tether.BOUNDARY and not bool(result.converged)
    np.testing.assert_allclose(np.asarray(result.tether), corner)
    assert result.inner_solves <= solves
    accepted = np.asarray(result.path.energy)[np.asarray(result.path.accepted)]
    assert np.all(np.diff(accepted) < 0)


# ---------------------------------------------------------------------------------------
# The inextensible outer Hessian in O(N) (issue 13): the KKT system of the inner problem
# eliminated block by block (`_tether_kkt`) against the dense Schur complement it replaces.
# ---------------------------------------------------------------------------------------

def test_block_kkt_solve_matches_a_dense_solve():
    """Random banded constraint windows (bandwidth 2, N - 1 constraints as fd2 has) and a
    random definite block-tridiagonal H: the block elimination solves the KKT system, and
    the windows read back from coloured JVPs are the Jacobian's entries."""
    from elasticurve import _tether_kkt
    from elasticurve._linalg import BlockTridiagonal

    rng = np.random.default_rng(3)
    nodes, components, bandwidth, block = 11, 3, 2, 2
    size, blocks = nodes * components, -(-nodes // block)
    # A definite banded H (half-bandwidth 2 nodes), padded to the blocks with the identity.
    a = np.zeros((size, size))
    for i in range(size):
        for j in range(size):
            if abs(i // components - j // components) <= bandwidth:
                a[i, j] = rng.normal()
    h = a @ a.T
    h = np.where(np.abs(np.arange(size)[:, None] // 3 - np.arange(size)[None, :] // 3) <= bandwidth, h, 0.0)
    h += size * np.eye(size)
    padded = np.eye(blocks * block * components)
    padded[:size, :size] = h
    b = block * components
    diag = np.stack([padded[k * b:(k + 1) * b, k * b:(k + 1) * b] for k in range(blocks)])
    lower = np.stack([padded[(k + 1) * b:(k + 2) * b, k * b:(k + 1) * b] for k in range(blocks - 1)])
    matrix = BlockTridiagonal(jnp.asarray(diag), jnp.asarray(lower), size)
    np.testing.assert_allclose(np.asarray(matrix.to_dense()), h, atol=1e-12)
    m = nodes - 1
    windows = rng.normal(size=(m, 2 * bandwidth + 1, components))
    jac = np.zeros((m, size))
    for j in range(m):
        for o in range(2 * bandwidth + 1):
            n = j + o - bandwidth
            if 0 <= n < nodes:
                jac[j, n * components:(n + 1) * components] = windows[j, o]
            else:
                windows[j, o] = 0.0
    rhs_x, rhs_mu = rng.normal(size=(size, 2)), rng.normal(size=(m, 2))
    # Compiled (one program each, not op by op); the shapes are static.
    dx, dmu = jax.jit(_tether_kkt.kkt_solve, static_argnums=(4, 5))(
        matrix, jnp.asarray(windows), jnp.asarray(rhs_x), jnp.asarray(rhs_mu), components, bandwidth)
    kkt = np.block([[h, jac.T], [jac, np.zeros((m, m))]])
    expected = np.linalg.solve(kkt, np.concatenate([rhs_x, rhs_mu]))
    np.testing.assert_allclose(np.asarray(dx), expected[:size], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(np.asarray(dmu), expected[size:], rtol=1e-9, atol=1e-11)
    # The windows of a nonlinear constraint with that support, from coloured JVPs.
    coupling = jnp.asarray(windows)

    def constraint(x):
        local = x.reshape(nodes, components)
        padded_nodes = jnp.concatenate([jnp.zeros((bandwidth, components)), local,
                                        jnp.zeros((bandwidth, components))])
        stacked = jnp.stack([padded_nodes[o:o + m] for o in range(2 * bandwidth + 1)], axis=1)
        return jnp.sum(coupling * jnp.sin(stacked), axis=(1, 2))

    x = jnp.asarray(rng.normal(size=size))
    got = jax.jit(lambda y: _tether_kkt.banded_jacobian(constraint, y, nodes, components, bandwidth))(x)
    dense = np.asarray(jax.jit(jax.jacfwd(constraint))(x))
    entries = jax.jit(lambda w: _tether_kkt.window_matvec(w, jnp.eye(size), components, bandwidth))(got)
    np.testing.assert_allclose(np.asarray(entries), dense, atol=1e-13)


def _dense_outer_hessian(lin, h_dense):
    """The outer Hessian as it was built before issue 13: the dense (M, 3N) constraint
    Jacobian, M solves for y = H^-1 J^T and the dense Schur complement J y."""
    factor, ok = _envelope._factor(h_dense.pinned(lin["objective"].mask))
    r = lin["r"]
    z = jax.vmap(factor.solve, in_axes=1, out_axes=1)(r)
    jac_full = jax.jacfwd(lambda y: lin["free"].constraint(y)[0])(lin["x_full"])
    c_p = jac_full[:, lin["pinned"]]
    jac = jac_full * lin["objective"].mask[None, :]
    y = jax.vmap(factor.solve, in_axes=0, out_axes=1)(jac)
    dmu = jnp.linalg.solve(jac @ y, c_p - jac @ z)
    dx = -(z + y @ dmu)
    hessian = lin["l_pp"] + r.T @ dx + c_p.T @ dmu
    return 0.5 * (hessian + hessian.T), dx


def test_banded_outer_hessian_equals_the_dense_one():
    """Inextensible helicoid helix at u0 = 0.9 (the solve the helicoid test compiles): the
    O(N) outer Hessian and tangent dx*/dp from the banded Hessian equal the old dense
    construction, to far below the outer Hessian's rounding level (1e-12 |L_pp|)."""
    scene = helicoid_scene(0.9, INEXTENSIBLE)
    options = make_options(N, "newton", "fd2")
    raw, result, _ = run_stages(scene, None, options)
    assert int(raw["status"]) == 0
    x = _envelope.raw_nodes(raw).reshape(-1)
    banded = make_options(N, "newton", "fd2", linear_solver="banded")

    @jit
    def both(x, lam):
        objective, _ = _envelope._objective(scene, x, banded)
        (value, grad_full), h_full = objective.derivatives(objective.tether_values, lam)
        model = _envelope._tether_model(scene, x, lam, value, grad_full, h_full, banded)
        lin = _envelope._linearisation_from(scene, x, lam, value, grad_full, h_full, banded)
        dense = _dense_outer_hessian(lin, ec._linalg.Dense(h_full.to_dense()))
        return model, dense, type(h_full).__name__ == "BlockTridiagonal", lin["l_pp"]

    lam = result.lam
    (energy, gradient, hessian, dx, floor, noise), (hessian_dense, dx_dense), _, l_pp = both(x, lam)
    assert float(noise) == pytest.approx(1e-12 * float(jnp.max(jnp.abs(l_pp))))
    # The two differ by rounding alone, which moves with the rounding of x: up to 2.8e-3 of
    # the noise level when the stages compile at XLA's level 0 (the suite's); 1e-2 is still
    # far below it.
    np.testing.assert_allclose(np.asarray(hessian), np.asarray(hessian_dense), rtol=0, atol=1e-2 * float(noise))
    assert abs(float(hessian[0, 0])) > 1e3 * float(noise)  # the u0 curvature is resolved, not noise
    np.testing.assert_allclose(np.asarray(dx), np.asarray(dx_dense), rtol=0, atol=1e-6 * float(jnp.max(jnp.abs(dx))))


def test_the_spline_tangent_is_the_derivative_of_the_loops_nodes():
    """The outer loop adds dx*/dp s to the node values it holds (u, v, phi at the nodes)
    to warm-start the next inner solve and to test the branch. The spline's unknowns are
    control points, so the model carries dx*/dp through the map to node values (and sets
    the pinned tether rows): it matches central differences of the inner solutions' nodes
    (before, the control points' derivative was used, 1.6e-3 off, and the tether rows were 0)."""
    from elasticurve import _solve, _tether_loop

    p = np.array([0.1, -0.2])

    def scene(q):
        return ec.Scene(surfaces.hyperbolic_paraboloid(), ec.ReferenceCurve(kappa=1.2, tau=0.1), EXTENSIBLE,
                        tether=q, heading=1.0)

    options = _solve.entry_options(scene(p), 16, "newton", None, "spline", {})

    def nodes_at(q):
        return _tether_loop._inner(scene(q), q, None, options)[1].reshape(-1)

    tangent = np.asarray(_tether_loop._inner(scene(p), p, None, options)[5])
    eps = 1e-5
    central = np.stack([(nodes_at(p + eps * e) - nodes_at(p - eps * e)) / (2 * eps) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(tangent, central, atol=1e-7)
