"""Newton's pieces (`_newton`, `Objective.retract`) and both minimisers, tested directly.

The retraction must match the linearised edge stretch and stay a second-order change, or Newton's
quadratic convergence is lost; the damped factor and inverse iteration must find the leftmost
eigenpair, which both the saddle escape and the certificate report; the explicit Newton state must
let a solve be stepped from Python, paused and resumed with exactly the steps of the compiled loop;
and L-BFGS (preconditioned, and plain) must reach the minimum Newton finds.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _newton, _solve, _solvers, _status
from elasticurve._linalg import BlockTridiagonal, Dense


def cylinder_scene(extensible=True):
    return ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                    ec.Rod(gamma=0.1, extensible=extensible), tether=(0.0, 0.0), heading=1.0)


@eqx.filter_jit
def build_objective(scene, options):
    x0 = _solve.start_nodes(scene, options)
    return _solve._objective_of(scene, x0, options)[1]


def objective_of(extensible, nodes=16):
    scene = cylinder_scene(extensible)
    return build_objective(scene, _solve.make_options(nodes, "newton", "fd2", scene=scene, linear_solver="banded"))


# Objective.retract

@eqx.filter_jit
def retract_and_predict(objective, x, step):
    """(retracted point, its edge stretch, the linearised prediction, stretch of the straight step)."""
    retracted = objective.retract(x, step)
    stretch, d_stretch = jax.jvp(objective.edge_stretch, (x,), (step,))
    return retracted, objective.edge_stretch(retracted), stretch + d_stretch, objective.edge_stretch(x + step)


def test_retract_keeps_linearised_stretch_with_a_second_order_change():
    objective = objective_of(extensible=True)
    x = objective.tether_values
    mask = objective.mask
    direction = jnp.cos(jnp.arange(x.shape[0], dtype=float) * 0.37) * mask  # smooth, zero on the tether
    changes = []
    for size in (1e-3, 5e-4):
        step = size * direction
        retracted, stretch, predicted, straight = retract_and_predict(objective, x, step)
        assert float(jnp.max(jnp.abs(stretch - predicted))) < 1e-10
        # The straight step misses the prediction by O(step^2): the retraction did something.
        assert float(jnp.max(jnp.abs(straight - predicted))) > 1e-8
        # Pinned entries stay at x, and phi is moved as by the straight step.
        np.testing.assert_array_equal(np.asarray(retracted)[np.asarray(mask) == 0.0],
                                      np.asarray(x)[np.asarray(mask) == 0.0])
        np.testing.assert_array_equal(np.asarray(retracted).reshape(-1, 3)[:, 2],
                                      np.asarray(x + step).reshape(-1, 3)[:, 2])
        change = float(jnp.linalg.norm(retracted - (x + step)))
        assert 0.0 < change < 1e-2 * float(jnp.linalg.norm(step))
        changes.append(change)
    assert changes[0] / changes[1] == pytest.approx(4.0, rel=0.1)


# damped_factor and leftmost_direction

def orthogonal(n, seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, n)))
    return q


EIGENVALUES = np.array([-0.5, 0.1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])


@eqx.filter_jit
def held_step(scene, options, nodes, g, matrix):
    """The objective from node values (a smooth curve, not the solve's start: its program is
    a quarter of the size), its step-space mask, and the Newton step of the quadratic model
    (g, matrix) taken in its step space and carried back."""
    objective = _solve.objective_of_charted(_solve.problem_of(scene, options), nodes, options)
    g_step, h_step, mask = objective.step_space(g, Dense(matrix))
    return objective, mask, objective.from_step_space(-h_step.cholesky()[0].solve(g_step))


@pytest.mark.parametrize("discretisation", ["spline", "chebyshev"])
def test_holding_the_heading_keeps_the_tangent_at_the_tether(discretisation):
    # Objective.step_space on a sphere (umbilic): the step changes the tangent at the tether,
    # sum_j weights_j step_j, only along the heading (for the spline: node 1 moves along its
    # ray), and it is the quadratic model's minimum over the steps that do so. fd2 on the
    # sphere, and the spline on a cylinder, keep every unknown free.
    n = 8
    s = np.linspace(0.0, 1.0, n)
    nodes = jnp.asarray(np.stack([0.5 + 0.3 * s * np.cos(0.7) + 0.05 * s**2, 0.3 * s * np.sin(0.7), 0.1 * s], axis=1))
    size = 3 * n
    rng = np.random.default_rng(3)
    a = rng.normal(size=(size, size))
    matrix = a @ a.T + size * np.eye(size)
    g = rng.normal(size=size)

    def run(surface, name, call=held_step):
        scene = ec.Scene(surface, ec.ReferenceCurve(kappa=1.2, tau=0.1), ec.Rod(gamma=0.1), tether=(0.5, 0.0),
                         heading=1.0)
        options = _solve.make_options(n, "newton", name, scene=scene, linear_solver="dense")
        return call(scene, options, nodes, jnp.asarray(g), jnp.asarray(matrix))

    held, mask, step = run(ec.surfaces.sphere(), discretisation)
    assert held.holds_heading and held.components == 3
    traced = functools.partial(eqx.filter_eval_shape, held_step)  # the choice is static: no compile
    assert not run(ec.surfaces.sphere(), "fd2", traced)[0].holds_heading
    assert not run(ec.surfaces.cylinder(), discretisation, traced)[0].holds_heading
    c = held.components
    weights = held.problem.discretisation.start_tangent_weights(n)
    heading = np.asarray(held.heading)
    start_tangent = weights @ np.asarray(held.tether_values).reshape(n, c)[:, :2]
    np.testing.assert_allclose(heading, start_tangent / np.linalg.norm(start_tangent), atol=1e-14)
    assert float(mask[c + 1]) == 0.0 and float(jnp.sum(mask)) == size - 3
    step = np.asarray(step)
    turn = weights @ step.reshape(n, c)[:, :2]
    assert np.linalg.norm(turn) > 1e-3
    assert abs(turn[0] * heading[1] - turn[1] * heading[0]) < 1e-13 * np.linalg.norm(turn)
    assert np.all(step[:2] == 0.0)

    def model(d):
        return g @ d + 0.5 * d @ matrix @ d

    across = np.zeros((n, c))
    across[:, :2] = weights[:, None] * np.array([-heading[1], heading[0]])[None, :]
    across = across.reshape(-1) * np.asarray(held.mask)
    for _ in range(5):  # any other step that keeps the heading models higher
        other = rng.normal(size=size) * np.asarray(held.mask)
        other -= across * (across @ other) / (across @ across)
        assert model(step + 1e-3 * other) > model(step)


def test_damped_factor_and_leftmost_direction_on_an_indefinite_matrix():
    q = orthogonal(EIGENVALUES.size, seed=0)
    m = q @ np.diag(EIGENVALUES) @ q.T
    hessian = Dense(jnp.asarray(m))
    ones = jnp.ones(EIGENVALUES.size)
    factor, pd, shift = jax.jit(_newton.damped_factor)(hessian, ones)
    assert not bool(pd)
    # The smallest working shift PD_SHIFT 10^k exceeds -lambda_min by at most a factor of ten ...
    assert 0.5 < float(shift) <= 5.0
    # ... and the factor is that of H + shift D.
    r = jnp.asarray(np.random.default_rng(1).normal(size=EIGENVALUES.size))
    np.testing.assert_allclose(np.asarray(factor.solve(r)), np.linalg.solve(m + float(shift) * np.eye(m.shape[0]), r),
                               rtol=1e-10)
    y, rayleigh = jax.jit(_newton.leftmost_direction, static_argnums=4)(factor, hessian, ones, ones, 12)
    assert float(rayleigh) == pytest.approx(-0.5, abs=1e-6)
    assert float(jnp.linalg.norm(y)) == pytest.approx(1.0, rel=1e-12)
    assert abs(float(y @ q[:, 0])) == pytest.approx(1.0, abs=1e-4)


def as_block_tridiagonal(m, block):
    """The BlockTridiagonal holding a dense block-tridiagonal m (size a multiple of `block`)."""
    k = m.shape[0] // block
    diag = np.stack([m[i * block:(i + 1) * block, i * block:(i + 1) * block] for i in range(k)])
    lower = np.stack([m[(i + 1) * block:(i + 2) * block, i * block:(i + 1) * block] for i in range(k - 1)])
    return BlockTridiagonal(jnp.asarray(diag), jnp.asarray(lower), m.shape[0])


def pinned_banded_matrix(rng, n=12, block=3):
    """As in the solver: a random symmetric block-tridiagonal matrix (blocks of `block`
    unknowns) with identity rows on two pinned unknowns, and its Jacobi scale D = |diag H|.
    Returns (n, the dense matrix, mask, BlockTridiagonal, D)."""
    a = rng.normal(size=(n, n))
    band = np.abs(np.arange(n)[:, None] // block - np.arange(n)[None, :] // block) <= 1
    m = np.where(band, a + a.T, 0.0) + np.diag(rng.uniform(1.0, 20.0, size=n))
    mask = np.ones(n)
    mask[:2] = 0.0
    m = mask[:, None] * m * mask[None, :] + np.diag(1.0 - mask)
    hessian = as_block_tridiagonal(m, block)
    return n, m, mask, hessian, _newton.scaling(hessian)


def test_leftmost_direction_of_the_scaled_masked_pencil():
    # As in the solver: a block-tridiagonal Hessian with identity rows on two pinned unknowns, Jacobi
    # scale D = |diag H|. The answer is the leftmost eigenpair of H v = lambda D v on the free unknowns.
    rng = np.random.default_rng(2)
    n, m, mask, hessian, scale = pinned_banded_matrix(rng)
    d = np.asarray(scale)[2:]
    scaled = m[2:, 2:] / np.sqrt(np.outer(d, d))
    values, vectors = np.linalg.eigh(scaled)
    assert values[0] < 0.0  # indefinite, so the damped factor is shifted
    factor, pd, _ = _newton.damped_factor(hessian, scale)
    assert not bool(pd)
    y, rayleigh = _newton.leftmost_direction(factor, hessian, scale, jnp.asarray(mask), 60)
    assert float(rayleigh) == pytest.approx(values[0], rel=1e-8)
    y = np.asarray(y)
    np.testing.assert_array_equal(y[:2], 0.0)
    assert float(np.sum(d * y[2:] ** 2)) == pytest.approx(1.0, rel=1e-12)
    expected = vectors[:, 0] / np.sqrt(d)  # the pencil's eigenvector, D-normalised
    assert abs(float(np.sum(d * y[2:] * expected))) == pytest.approx(1.0, abs=1e-6)


def test_mass_shift_step_is_continuous_in_the_pencil_of_the_lumped_mass():
    # INDEFINITE_SHIFT = "mass": the step where H is indefinite is -(H + 2 |lambda| M)^-1 g,
    # lambda the leftmost eigenvalue of H v = lambda M v on the free unknowns, whatever power
    # of ten the search found; the direction is that pencil's eigenvector, M-normalised.
    rng = np.random.default_rng(2)
    n, m, mask, hessian, scale = pinned_banded_matrix(rng)
    mass = jnp.asarray(rng.uniform(0.5, 2.0, size=n))
    w = np.asarray(mass)[2:]
    values, vectors = np.linalg.eigh(m[2:, 2:] / np.sqrt(np.outer(w, w)))
    assert values[0] < 0.0
    factor, pd, shift = _newton.damped_factor(hessian, scale, mass)
    assert not bool(pd)
    assert -values[0] < float(shift) <= -10.0 * values[0]  # the search's power of ten
    g = jnp.asarray(rng.normal(size=n) * mask)
    search_step = -factor.solve(g)
    start = jnp.asarray(np.sin(np.arange(n) * 0.7 + 0.2))
    step, y, q, scaled = _newton._indefinite_mass_step(
        jnp.asarray(mask), start, hessian, g, scale, mass, factor, pd, jnp.asarray(False), shift, search_step)
    assert float(q) == pytest.approx(values[0], rel=1e-6)
    expected = np.zeros(n)
    expected[2:] = -np.linalg.solve(m[2:, 2:] + _newton.SHIFT_FACTOR * -values[0] * np.diag(w), np.asarray(g)[2:])
    # the last round's shift comes from the round before's Rayleigh quotient
    np.testing.assert_allclose(np.asarray(step), expected, rtol=1e-5, atol=1e-5 * np.max(np.abs(expected)))
    assert np.max(np.abs(np.asarray(search_step) - expected)) > 1e-3 * np.max(np.abs(expected))
    y = np.asarray(y)
    assert float(np.sum(w * y[2:] ** 2)) == pytest.approx(1.0, rel=1e-12)
    assert abs(float(np.sum(w * y[2:] * vectors[:, 0] / np.sqrt(w)))) == pytest.approx(1.0, abs=1e-6)
    d = np.asarray(scale)
    assert float(scaled) == pytest.approx(float(q) / float(np.sum(d * y**2)), rel=1e-12)


def test_damped_factor_of_a_positive_definite_matrix_is_unshifted():
    q = orthogonal(EIGENVALUES.size, seed=3)
    m = q @ np.diag(np.abs(EIGENVALUES) + 0.01) @ q.T
    hessian = Dense(jnp.asarray(m))
    scale = _newton.scaling(hessian)
    factor, pd, shift = _newton.damped_factor(hessian, scale)
    assert bool(pd)
    assert float(shift) == _newton.PD_SHIFT
    r = jnp.asarray(np.random.default_rng(4).normal(size=EIGENVALUES.size))
    np.testing.assert_allclose(np.asarray(factor.solve(r)), np.linalg.solve(m, r), rtol=1e-10)


# The explicit Newton state

NEWTON = _newton.Newton(rtol=1e-12, ctol=1e-10, max_steps=200)
newton_step = eqx.filter_jit(NEWTON.step)
newton_run = eqx.filter_jit(lambda objective, state: _solvers.run(NEWTON, objective, None, None, state))
newton_result = eqx.filter_jit(NEWTON.result)


@pytest.fixture(scope="module", params=[True, False], ids=["extensible", "inextensible"])
def stepped(request):
    """(objective, first state, every state of a Python-driven solve, the lax.while_loop solve)."""
    objective = objective_of(extensible=request.param)
    state = NEWTON.init(objective, objective.tether_values, jnp.zeros(objective.n_constraints))
    states = [state]
    while not bool(states[-1].done):
        assert len(states) <= NEWTON.max_steps + 1
        states.append(newton_step(objective, states[-1]))
    return objective, state, states, newton_run(objective, state)


def assert_same_solve(a, b):
    assert int(a.iteration) == int(b.iteration)
    assert int(a.status) == int(b.status)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(a.lam), np.asarray(b.lam), rtol=1e-12, atol=1e-15)
    assert float(a.f) == pytest.approx(float(b.f), rel=1e-12)


def test_python_stepping_matches_the_compiled_loop(stepped):
    objective, _, states, looped = stepped
    final = states[-1]
    assert int(final.status) == _status.CONVERGED
    assert_same_solve(final, looped)
    # Iterations count the steps taken; the stopping evaluation does not take one.
    assert [int(s.iteration) for s in states[:-1]] == list(range(len(states) - 1))
    assert int(final.iteration) == len(states) - 2
    assert not any(bool(s.done) for s in states[:-1])
    assert all(int(s.status) == _status.RUNNING for s in states[:-1])
    if objective.constrained:
        # The multiplier path is exercised: at least one update, and the multipliers moved.
        assert any(bool(s.just_updated) for s in states)
        assert float(jnp.max(jnp.abs(final.lam))) > 0.0
        c, _ = objective.constraint(final.x)
        assert float(jnp.max(jnp.abs(c))) <= NEWTON.ctol


def test_pausing_and_resuming_takes_the_same_steps(stepped):
    objective, _, states, looped = stepped
    assert len(states) >= 4
    for k in range(1, len(states) - 1):
        assert_same_solve(newton_run(objective, states[k]), looped)
    # Resuming a finished state does nothing.
    assert_same_solve(newton_run(objective, looped), looped)


def test_newton_result_certifies_the_final_state(stepped):
    objective, _, _, looped = stepped
    result = newton_result(objective, looped)
    np.testing.assert_array_equal(np.asarray(result.x), np.asarray(looped.x))
    assert int(result.iterations) == int(looped.iteration) and int(result.status) == _status.CONVERGED
    assert bool(result.positive_definite)
    np.testing.assert_array_equal(np.asarray(result.lam), np.asarray(looped.lam))
    # The certificate: the smallest eigenvalue of D^-1/2 H D^-1/2 on the free unknowns (a Rayleigh
    # quotient, so never below it), and the decrement and Newton step from the final Hessian.
    h = np.asarray(result.hessian_full.pinned(objective.mask).to_dense())  # the Hessian the solver factored
    free = np.asarray(objective.mask) > 0
    d = np.abs(np.diag(h))[free]
    lowest = np.linalg.eigvalsh(h[np.ix_(free, free)] / np.sqrt(np.outer(d, d)))[0]
    assert lowest > 0.0
    assert lowest * (1 - 1e-9) <= float(result.min_eigenvalue) <= lowest * (1 + 1e-6)
    g = np.asarray(result.grad)
    newton_step_dense = np.linalg.solve(h, g)
    # The tether-free derivatives it hands on (E*'s correction, the outer loop over the
    # tether) pin back to the gradient the solver used.
    np.testing.assert_array_equal(np.asarray(result.grad_full) * np.asarray(objective.mask), g)
    assert np.any(np.asarray(result.grad_full)[~free] != 0.0)  # the tether's own rows are kept
    assert float(result.decrement_sq) == pytest.approx(float(g @ newton_step_dense), rel=1e-6, abs=1e-30)
    assert 0.5 * float(result.decrement_sq) <= NEWTON.rtol * (abs(float(result.objective))
                                                                 + float(objective.problem.energy_floor))


# L-BFGS

def test_lbfgs_agrees_with_newton_on_an_inextensible_rod():
    scene = cylinder_scene(extensible=False)
    lbfgs = ec.solve(scene, nodes=24, method="lbfgs")
    newton = ec.solve(scene, nodes=24, method="newton")
    assert int(lbfgs.status) == _status.CONVERGED and bool(lbfgs.converged)
    assert int(newton.status) == _status.CONVERGED
    assert float(lbfgs.energy) == pytest.approx(float(newton.energy), rel=1e-10)
    np.testing.assert_allclose(np.asarray(lbfgs.nodes), np.asarray(newton.nodes), rtol=0, atol=1e-8)
    assert float(lbfgs.constraint_violation) <= 1e-10


def test_plain_lbfgs_converges_on_a_small_scene():
    # Without the Cholesky preconditioner L-BFGS faces the N^4 condition number: it still gets there on
    # 8 nodes, in thousands of iterations (preconditioned it takes tens), and passes the same certificate.
    sol = ec.solve(cylinder_scene(), nodes=8, method="lbfgs", precondition=False, gtol=1e-12,
                   max_iterations=20000, warn=False)
    assert int(sol.status) in _status.MESSAGES and int(sol.status) != _status.RUNNING
    assert int(sol.status) == _status.CONVERGED, sol.message
    assert 100 < int(sol.iterations) < 20000
    assert float(sol.grad_norm) <= 1e-12
    assert float(sol.min_eigenvalue) > 0.0
