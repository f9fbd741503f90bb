"""Fixed-tether solves: analytic equilibria, both methods, certificates and failure reports."""

import math
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import surfaces
from elasticurve._programs import compiled_count, compiled_names


def default_scene(**rod):
    return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4, length=1.0),
                    ec.Rod(**({"gamma": 0.1, "nu": 0.5} | rod)), tether=(0.0, 0.0),
                    heading=math.atan2(0.7, 0.4))


@pytest.fixture(scope="module")
def newton_solution():
    return ec.solve(default_scene(), nodes=64, method="newton")


def test_default_scene_converges_with_both_methods(newton_solution):
    sol = newton_solution
    assert bool(sol.converged) and int(sol.status) == 0 and sol.message.startswith("converged")
    lbfgs = ec.solve(default_scene(), nodes=64, method="lbfgs")
    assert bool(lbfgs.converged)
    assert float(lbfgs.energy) == pytest.approx(float(sol.energy), rel=1e-9)
    assert float(sol.min_eigenvalue) > 0.0
    assert float(sol.energy_error_estimate) < 1e-12 * float(sol.energy)


def test_solution_fields_and_public_energy_agree(newton_solution):
    sol = newton_solution
    n = 64
    for name in ("u", "v", "phi", "s", "stretch", "k_g", "k_n", "k_n2", "tau_g", "H", "K", "axial_stress"):
        assert getattr(sol, name).shape == (n,), name
    assert sol.xyz.shape == (n, 3)
    np.testing.assert_allclose(sol.xyz[:, 2], sol.u, atol=1e-15)  # cylinder: z = u
    assert float(ec.energy(default_scene(), sol.u, sol.v, sol.phi)) == pytest.approx(float(sol.energy), rel=1e-14)
    assert sum(float(p) for p in sol.energy_parts.values()) == pytest.approx(float(sol.energy), rel=1e-14)
    assert float(sol.h_residual) < 1e-13 and float(sol.k_residual) < 1e-13
    # The tether stays where it was put; eq.48a stress from the stretch.
    assert (float(sol.u[0]), float(sol.v[0])) == (0.0, 0.0)
    lam = np.asarray(sol.stretch)
    np.testing.assert_allclose(sol.axial_stress, 1 / (2 * (1 - 0.25)) * lam**-3 * (1 - lam**-2), rtol=1e-9,
                               atol=1e-20)


def test_inextensible_rod_has_unit_stretch():
    sol = ec.solve(default_scene(extensible=False), nodes=64)
    assert bool(sol.converged)
    assert float(np.max(np.abs(np.asarray(sol.stretch) - 1.0))) < 1e-8
    assert float(sol.energy_parts["stretch"]) == 0.0
    cheb = ec.solve(default_scene(extensible=False), nodes=16, discretisation="chebyshev")
    assert bool(cheb.converged) and float(np.max(np.abs(np.asarray(cheb.stretch) - 1.0))) < 1e-8


def helix_init(n, discretisation="fd2"):
    s = ec.node_positions(n, 1.0, discretisation)
    return np.stack([np.ones(n), s / math.sqrt(2.0), np.zeros(n)], axis=1)


t_lat = math.pi / 3
ZERO_ENERGY = {
    "sphere latitude": (surfaces.sphere(), 1 / math.sin(t_lat), 0.0, (t_lat, 0.0), math.pi / 2, None),
    "cylinder geodesic helix": (surfaces.cylinder(), 25 / 26, 5 / 26, (0.0, 0.0), math.atan2(25, 5), None),
    "helicoid helix at u0 = 1": (surfaces.helicoid(), 0.5, 0.5, (1.0, 0.0), math.pi / 2, helix_init),
    "helicoid axis, straight rod": (surfaces.helicoid(), 0.0, 0.0, (0.0, 0.0), math.pi / 2, None),
    "catenoid neck": (surfaces.catenoid(), 1.0, 0.0, (0.0, 0.0), 0.0, None),
    "plane circle": (surfaces.plane(), 2.0, 0.0, (0.0, 0.0), 0.3, None),
}


# The inextensible variants of the helicoid, catenoid, plane and sphere scenes run with
# --runslow (compile-bound; the cylinder keeps an inextensible analytic case in the default suite).
SLOW_INEXTENSIBLE = {"helicoid helix at u0 = 1", "helicoid axis, straight rod", "catenoid neck", "plane circle",
                     "sphere latitude"}


@pytest.mark.parametrize("name, extensible", [
    pytest.param(name, extensible, marks=[pytest.mark.slow] if not extensible and name in SLOW_INEXTENSIBLE else [])
    for name in ZERO_ENERGY for extensible in (True, False)])
def test_zero_energy_scenes(name, extensible):
    surface, kappa, tau, tether, heading, init = ZERO_ENERGY[name]
    scene = ec.Scene(surface, ec.ReferenceCurve(kappa=kappa, tau=tau, length=1.0),
                     ec.Rod(gamma=0.1, nu=0.5, extensible=extensible), tether=tether, heading=heading)
    sol = ec.solve(scene, nodes=64, init=None if init is None else init(64))
    assert bool(sol.converged), sol.message
    assert float(sol.energy) < 1e-10
    # Wherever E = 0 the curve carries its reference curvature: k_g^2 + k_N^2 = kbar^2 / Lam^4,
    # to the O(ds^2) accuracy of second-order nodal fields (ds^2 = 2.5e-4 here).
    lam = np.asarray(sol.stretch)
    np.testing.assert_allclose(np.asarray(sol.k_g) ** 2 + np.asarray(sol.k_n) ** 2, kappa**2 / lam**4,
                               rtol=1e-3, atol=1e-6)


def test_latitude_twist_angle_and_helicoid_axis_twist():
    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1 / math.sin(t_lat)), ec.Rod(),
                     tether=(t_lat, 0.0), heading=math.pi / 2)
    for discretisation, nodes, tol in (("fd2", 64, 1e-3), ("chebyshev", 24, 1e-8)):
        sol = ec.solve(scene, nodes=nodes, discretisation=discretisation)
        # Outward normal of eq.51: k_N = -1, so (cos phi, sin phi) = (cos t, -sin t): phi = -t.
        # PHYSICS.md's phi = t is the same state described with the inward normal.
        wrapped = np.mod(np.asarray(sol.phi) + math.pi, 2 * math.pi) - math.pi
        np.testing.assert_allclose(wrapped, -t_lat, atol=tol)
        np.testing.assert_allclose(np.abs(np.asarray(sol.k_g)), 1 / math.tan(t_lat), rtol=tol)
        # Any small circle of angular radius t through the tether has E = 0 (rotations of the
        # sphere about the tether): the points lie on a plane xyz . c = cos t with |c| = 1.
        xyz = np.asarray(sol.xyz)
        c = np.linalg.lstsq(xyz, np.full(len(xyz), math.cos(t_lat)), rcond=None)[0]
        assert abs(np.linalg.norm(c) - 1.0) < tol
        np.testing.assert_allclose(xyz @ c, math.cos(t_lat), atol=tol)
    axis = ec.Scene(surfaces.helicoid(), ec.ReferenceCurve(kappa=0.0, tau=0.0), ec.Rod(), tether=(0.0, 0.0),
                    heading=math.pi / 2)
    sol = ec.solve(axis, nodes=64)
    np.testing.assert_allclose(np.abs(np.asarray(sol.tau_g)), 1.0, rtol=1e-9)
    np.testing.assert_allclose(np.abs(np.gradient(np.asarray(sol.phi), np.asarray(sol.s))), 1.0, rtol=1e-7)


@pytest.mark.parametrize("kbar", [0.3, 0.8])
@pytest.mark.parametrize("extensible", [True, False])
def test_sphere_great_circle_closed_forms(kbar, extensible):
    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=kbar), ec.Rod(gamma=0.1, extensible=extensible),
                     tether=(math.pi / 2, 0.0), heading=math.pi / 2)
    sol = ec.solve(scene, nodes=64)
    c = 0.1**2 / 3
    if extensible:
        x = (1 + c * kbar) / (1 + c * kbar**2)
        expected = (1 - x) ** 2 + c * (1 - kbar * x) ** 2
        np.testing.assert_allclose(sol.stretch, 1 / math.sqrt(x), rtol=1e-6)
    else:
        expected = c * (1 - kbar) ** 2
    assert float(sol.energy) == pytest.approx(expected, rel=1e-6)
    np.testing.assert_allclose(sol.k_g, 0.0, atol=1e-6)  # O(ds^2) nodal fields


def test_symmetric_start_escapes_its_saddle():
    # kbar = 0.8 wrapped round the unit cylinder: by symmetry the circle is an equilibrium
    # (gradient zero to rounding), but tilting towards the axis lowers the energy.
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.8), ec.Rod(gamma=0.1, extensible=False),
                     tether=(0.0, 0.0), heading=math.pi / 2)
    n = 64
    s = ec.node_positions(n)
    circle = np.stack([0 * s, s, np.full(n, math.pi / 2)], axis=1)
    gradient = jax.grad(lambda x: ec.energy(scene, x[:, 0], x[:, 1], x[:, 2]))(jnp.asarray(circle))
    saddle_energy = float(ec.energy(scene, *circle.T))
    assert float(jnp.max(jnp.abs(gradient[1:]))) < 1e-14
    sol = ec.solve(scene, nodes=n, init=circle)
    assert bool(sol.converged)
    assert float(sol.min_eigenvalue) > 0.0
    assert float(sol.energy) < 0.01 * saddle_energy
    assert float(np.ptp(np.asarray(sol.u))) > 0.1  # it left the circle


def test_unconverged_solve_says_so_and_warns():
    with pytest.warns(RuntimeWarning, match="did not converge"):
        sol = ec.solve(default_scene(), nodes=64, max_iterations=1)
    assert not bool(sol.converged)
    assert int(sol.status) == ec._status.MAX_ITERATIONS
    assert "iteration limit" in sol.message
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ec.solve(default_scene(), nodes=64, max_iterations=1, warn=False)


def test_changing_values_does_not_recompile():
    first = ec.solve(default_scene(), nodes=32)
    before = compiled_count()
    for kappa, gamma, tether in [(0.5, 0.05, (0.1, 0.2)), (0.9, 0.2, (-0.3, 1.0))]:
        scene = ec.Scene(surfaces.cylinder(1.3), ec.ReferenceCurve(kappa=kappa, tau=0.1), ec.Rod(gamma=gamma),
                         tether=tether, heading=0.3)
        again = ec.solve(scene, nodes=32)
        assert again.compile_time == 0.0
    assert compiled_count() == before
    # init= runs the same compiled minimisation and report (after a small program that
    # samples the scene, where the solve without init did so in its start); E* runs the
    # solve's stages plus one small program of its own (the one-solve correction).
    ec.solve(default_scene(), nodes=32, init=first.nodes)
    assert compiled_names()[before:] in ([], ["problem"])
    before = compiled_count()
    ec.equilibrium_energy(default_scene(), nodes=32)
    assert compiled_names()[before:] in ([], ["envelope_correction"])
    # Its gradient then compiles the gradient's program alone. Under jax.grad the
    # differentiated value reaches the forward pass weakly typed; keyed as it came, it
    # compiled the start and the correction a second time.
    def energy_of(kappa):
        scene = default_scene()
        return ec.equilibrium_energy(ec.Scene(scene.surface, ec.ReferenceCurve(kappa=kappa, tau=0.4, length=1.0),
                                              scene.rod, tether=scene.tether, heading=scene.heading), nodes=32)

    before = compiled_count()
    jax.grad(energy_of)(jnp.asarray(0.7))
    assert compiled_names()[before:] in ([], ["envelope_gradient"])


def _energy_of_a_scene_built_inside(kappa, surface):
    # The surface is made outside (its parameters concrete), as a user sweeping kappa would.
    return ec.equilibrium_energy(ec.Scene(surface, ec.ReferenceCurve(kappa=kappa, tau=0.4, length=1.0),
                                          ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0),
                                          heading=math.atan2(0.7, 0.4)), nodes=32)


def test_a_scene_built_inside_make_jaxpr_is_checked_and_traced():
    """A Scene built inside a caller's trace checks its (concrete) tether there: the check's
    small program is evaluated, not staged into the caller's program, where JAX refused its
    compile options (`compiler_options can only be passed to top-level jax.jit`)."""
    cylinder, sphere = surfaces.cylinder(), surfaces.sphere()
    jaxpr = jax.make_jaxpr(lambda k: _energy_of_a_scene_built_inside(k, cylinder))(0.7)
    assert len(jaxpr.jaxpr.eqns) > 0
    with pytest.raises(ValueError, match="singular point"):  # the check still runs inside the trace
        jax.make_jaxpr(lambda k: ec.Scene(sphere, ec.ReferenceCurve(kappa=k), ec.Rod(gamma=0.1),
                                          tether=(0.0, 0.0), heading=0.0))(0.7)


@pytest.mark.slow  # compiles the solve as one program
def test_a_scene_built_inside_jit_gives_the_eager_energy():
    cylinder = surfaces.cylinder()
    jitted = float(jax.jit(lambda k: _energy_of_a_scene_built_inside(k, cylinder))(0.7))
    assert jitted == pytest.approx(float(_energy_of_a_scene_built_inside(0.7, cylinder)), rel=1e-12)


def test_new_tolerances_and_budgets_run_the_compiled_programs():
    """rtol, ctol and max_iterations are arguments of the compiled stages, not part of their
    keys: changing them compiles nothing, and each still acts (a looser rtol stops sooner,
    a budget of one iteration stops there, and the report judges by the solve's own rtol)."""
    tight = ec.solve(default_scene(), nodes=32)
    before = compiled_count()
    loose = ec.solve(default_scene(), nodes=32, rtol=1e-4, ctol=1e-3)
    short = ec.solve(default_scene(), nodes=32, max_iterations=1, warn=False)
    lbfgs_short = ec.solve(default_scene(), nodes=32, solver="lbfgs", max_iterations=4, warn=False)
    lbfgs_before = compiled_count()
    lbfgs_loose = ec.solve(default_scene(), nodes=32, solver="lbfgs", gtol=1e-3, rtol=1e-2, warn=False)
    assert compiled_count() == lbfgs_before
    assert compiled_names()[before:] == ["minimise"]  # L-BFGS's loop; its start and report are shared
    assert (int(tight.iterations), int(loose.iterations), int(short.iterations)) == (3, 2, 1)
    assert bool(loose.converged) and float(loose.energy_error_estimate) > 1e-12 * float(loose.energy)
    assert int(short.status) == ec._status.MAX_ITERATIONS
    assert int(lbfgs_short.status) == ec._status.MAX_ITERATIONS and int(lbfgs_short.iterations) == 4
    assert int(lbfgs_loose.iterations) < int(ec.solve(default_scene(), nodes=32, solver="lbfgs").iterations)
    # E* and its gradient: the solve's stages and the two envelope programs serve any rtol.
    grad = jax.grad(ec.equilibrium_energy)
    exact = grad(default_scene(), 32)
    before = compiled_count()
    loose_grad = grad(default_scene(), 32, rtol=1e-4)
    assert compiled_count() == before
    assert float(loose_grad.reference.kappa) == pytest.approx(float(exact.reference.kappa), rel=1e-3)


def test_first_solve_reports_compiling_apart_from_solving():
    scene = ec.Scene(surfaces.cylinder(0.9), ec.ReferenceCurve(kappa=0.6, tau=0.2), ec.Rod(gamma=0.1),
                     tether=(0.0, 0.0), heading=1.0)
    first = ec.solve(scene, nodes=20)  # a node count no other test compiles
    again = ec.solve(scene, nodes=20)
    assert first.compile_time > 0.0 and again.compile_time == 0.0
    assert 0.0 < again.time < first.compile_time
    assert "compiling" in first.summary() and "compiling" not in again.summary()
    assert float(first.energy) == float(again.energy)


@pytest.mark.parametrize("kwargs, needle", [
    ({"method": "bfgs"}, "method"),
    ({"nodes": 3}, "at least 4"),
    ({"nodes": 64.0}, "integer"),
    ({"discretisation": "chebyshev", "nodes": 4}, "at least 5"),
    ({"discretisation": "fem"}, "discretisation"),
    ({"init": np.zeros((10, 3))}, "init must have shape"),
    ({"max_iterations": 0}, "max_iterations"),
    ({"rtol": -1.0}, "rtol"),
    ({"linear_solver": "lu"}, "linear_solver"),
])
def test_bad_solve_arguments_are_rejected(kwargs, needle):
    args = {"nodes": 64} | kwargs
    with pytest.raises(ValueError, match=needle):
        ec.solve(default_scene(), **args)


@pytest.mark.parametrize("make, needle", [
    (lambda: ec.Rod(nu=-1.0), "nu"),
    (lambda: ec.Rod(nu=0.6), "nu"),
    (lambda: ec.Rod(nu=float("nan")), "nu"),
    (lambda: ec.Rod(gamma=0.0), "gamma"),
    (lambda: ec.Rod(h=0.1, W=-0.1), "W"),
    (lambda: ec.Rod(gamma=0.1, h=0.1, W=0.1), "not both"),
    (lambda: ec.Scene(surfaces.plane(), ec.ReferenceCurve(), tether=(0.0, float("inf"))), "tether"),
    (lambda: ec.Scene(surfaces.plane(), ec.ReferenceCurve(), tether=(0.0, 0.0, 1.0)), "tether"),
    (lambda: ec.Scene(surfaces.sphere(), ec.ReferenceCurve(), tether=(math.pi, 0.0)), "singular point"),
    (lambda: ec.Scene(surfaces.sphere(), ec.ReferenceCurve(), tether=(4.0, 0.0)), "domain"),
    (lambda: ec.Scene(surfaces.plane(), ec.ReferenceCurve(), heading=float("nan")), "heading"),
])
def test_bad_scene_values_are_rejected(make, needle):
    with pytest.raises(ValueError, match=needle):
        make()


def test_float32_is_refused_before_compiling():
    code = ("import elasticurve as ec\n"
            "try:\n"
            "    ec.solve(ec.Scene(ec.surfaces.plane(), ec.ReferenceCurve(kappa=1.0)), nodes=16)\n"
            "except ValueError as e:\n"
            "    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={"JAX_ENABLE_X64": "0", "PATH": "/usr/bin:/bin"})
    assert "ERR" in out.stdout and "float64" in out.stdout, out.stdout + out.stderr


def test_energy_is_that_of_the_returned_curve_when_nodes_change_chart():
    """On a surface with an atlas the solver holds each node in the chart picked at the
    start; a rod whose minimum moves nodes into the other polar chart is solved again,
    re-charted, so the reported energy is `ec.energy` of the reported curve (before:
    0.7 % apart at 32 nodes)."""
    from elasticurve import _atlas, _programs, _solve

    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.2, tau=0.3, length=3.0), ec.Rod(gamma=0.1),
                     tether=(0.3, 0.0), heading=2.5)
    sol = ec.solve(scene, nodes=64)
    assert bool(sol.converged), sol.message
    # The case is one where charts do change: the start's nodes and the result's are
    # charted differently (the start from the solve's own compiled first stage).
    options = _solve.entry_options(scene, 64, "newton", None, "fd2", {})
    start_stage = ("start", _solve.problem_and_start, {"options": _solve._stage_options(options)[0]}, lambda: (scene,))
    (first_stage,), _, _ = _programs.compile_chain([start_stage])
    problem, start, _ = first_stage(scene)
    final = jax.jit(_atlas.chart_values)(problem, jnp.stack([sol.u, sol.v, sol.phi], axis=1))  # one program
    decode = scene.surface.decode
    assert bool(jnp.any(decode(start[:, 0])[0] != decode(final[:, 0])[0]))
    assert float(ec.energy(scene, sol.u, sol.v, sol.phi)) == pytest.approx(float(sol.energy), rel=1e-12)
