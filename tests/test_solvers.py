"""Solver objects (`ec.Newton`, `ec.LBFGS`): options checked once when made, shorthand names
with keyword options equal to the objects, no option silently ignored, and the explicit
state: L-BFGS stepped cycle by cycle from Python equals the driver loop."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _programs, _solve, _solvers, _status


def cylinder_scene(extensible=True):
    return ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                    ec.Rod(gamma=0.1, extensible=extensible), tether=(0.0, 0.0), heading=1.0)


@pytest.mark.parametrize("make, needle", [
    (lambda: ec.Newton(rtol=0.0), "rtol must be positive"),
    (lambda: ec.Newton(ctol=float("nan")), "ctol must be finite"),
    (lambda: ec.Newton(max_steps=0), "max_iterations must be a positive integer"),
    (lambda: ec.Newton(linear_solver="lu"), "linear_solver must be one of"),
    (lambda: ec.LBFGS(memory=0), "memory must be a positive integer"),
    (lambda: ec.LBFGS(precondition="yes"), "precondition must be True or False"),
    (lambda: ec.LBFGS(gtol=-1e-9), "gtol must be positive"),
])
def test_options_are_checked_when_the_solver_is_made(make, needle):
    with pytest.raises(ValueError, match=needle):
        make()


def test_shorthand_names_build_the_same_objects():
    assert _solvers.as_solver("newton", rtol=1e-10, max_iterations=50) == ec.Newton(rtol=1e-10, max_steps=50)
    assert _solvers.as_solver("lbfgs", memory=5, precondition=False) == ec.LBFGS(memory=5, precondition=False)
    assert _solvers.as_solver(ec.LBFGS(gtol=1e-8)) == ec.LBFGS(gtol=1e-8)
    # Equal objects hash equally: they are parts of a compiled program's key.
    assert hash(ec.Newton(rtol=1e-9)) == hash(ec.Newton(rtol=1e-9))
    assert ec.Newton(rtol=1e-9) != ec.Newton(rtol=1e-10)


@pytest.mark.parametrize("kwargs, needle", [
    ({"gtol": 1e-6}, r"\['gtol'\] is not an option of Newton"),
    ({"precondition": False}, r"\['precondition'\] is not an option of Newton"),
    ({"solver": ec.Newton(), "rtol": 1e-9}, "given as keywords and a solver object"),
    ({"tolerance": 1e-9}, r"unknown keyword argument\(s\) \['tolerance'\]"),
    ({"solver": "lbfgs", "method": "newton"}, "pass the solver once"),
    ({"solver": 3}, "solver must be 'newton', 'lbfgs'"),
])
def test_no_option_is_silently_ignored(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        ec.solve(cylinder_scene(), nodes=16, **kwargs)


def test_a_solver_object_and_its_shorthand_share_one_program():
    scene = cylinder_scene()
    by_name = ec.solve(scene, nodes=64, rtol=1e-12, max_iterations=200)
    count = _programs.compiled_count()
    by_object = ec.solve(scene, nodes=64, solver=ec.Newton(rtol=1e-12, max_steps=200))
    assert _programs.compiled_count() == count  # nothing new compiled
    assert by_object.method == "newton" and int(by_object.status) == _status.CONVERGED
    assert float(by_object.energy) == float(by_name.energy)
    np.testing.assert_array_equal(np.asarray(by_object.nodes), np.asarray(by_name.nodes))


@pytest.fixture(scope="module")
def lbfgs_objective():
    scene = cylinder_scene()
    options = _solve.make_options(16, "lbfgs", "fd2", scene=scene)
    x0 = _solve.start_nodes(scene, options)
    return options.solver, eqx.filter_jit(_solve._objective_of)(scene, x0, options)[1]


@pytest.mark.slow  # three L-BFGS programs of their own: ~25 s of compiling
def test_lbfgs_stepped_from_python_equals_the_driver_loop(lbfgs_objective):
    solver, objective = lbfgs_objective
    lam0 = jnp.zeros(objective.n_constraints)
    state = eqx.filter_jit(solver.init)(objective, objective.tether_values, lam0)
    step = eqx.filter_jit(solver.step)
    cycles = 0
    while not bool(solver.done(state)):
        state = step(objective, state)
        cycles += 1
        assert cycles <= 50
    looped = eqx.filter_jit(_solvers.run)(solver, objective, objective.tether_values, lam0)
    assert cycles >= 2  # at least one L-BFGS cycle and the refresh that certifies it
    assert int(state.status) == int(looped.status) == _status.CONVERGED
    assert int(state.iteration) == int(looped.iteration)
    np.testing.assert_allclose(np.asarray(state.anchor), np.asarray(looped.anchor), rtol=0, atol=1e-13)


def test_discretisation_objects_and_names_give_the_same_options():
    for name, disc in (("fd2", ec.FiniteDifference()), ("spline", ec.Spline()), ("chebyshev", ec.Chebyshev())):
        assert _solve.make_options(32, "newton", name) == _solve.make_options(32, ec.Newton(), disc)
    assert not ec.Chebyshev().banded and ec.Spline().banded
    # Chebyshev's Hessian is dense, so "auto" picks the dense solver at any node count.
    assert _solve.make_options(512, "newton", "chebyshev").linear_solver == "dense"
    assert _solve.make_options(512, "newton", "spline").linear_solver == "banded"
    with pytest.raises(ValueError, match="discretisation must be one of"):
        ec.solve(cylinder_scene(), nodes=16, discretisation="fd4")
