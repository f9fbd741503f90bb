"""Banded and dense Hessians from coloured Hessian-vector products (`_hessian`).

Newton's quadratic convergence and its positive-definiteness certificate depend on these being the
exact (masked) Hessian, so both are compared with `jax.hessian`: first of a synthetic objective whose
terms couple nodes up to two apart, over several block sizes (padded or not), then of the rod energy
itself as `Objective.value_grad_hessian` builds it, for extensible and inextensible rods, a
user-defined surface and a straight reference curve (twist eliminated, two unknowns per node).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _compilation, _energy, _solve
from elasticurve._hessian import _window_table, banded_hessian, dense_hessian
from elasticurve._linalg import BlockTridiagonal, Dense

N = 11  # nodes of the synthetic objective


def local_objective(x, components):
    """A smooth nonlinear function of node values whose terms couple nodes at most two apart; the
    node weights make every node's terms different, so a mixed-up colour or block shows."""
    y = x.reshape(-1, components)
    last = components - 1
    w = 1.0 + 0.1 * jnp.arange(y.shape[0], dtype=float)
    near = jnp.sin(y[:-1, 0] * y[1:, 1]) + jnp.cos(y[:-1, last] - 2.0 * y[1:, last]) + y[:-1, 1] * y[1:, 0] ** 2
    far = jnp.cos(y[:-2, last] + 0.5 * y[2:, 0]) + y[:-2, 1] * y[2:, last] ** 2 + jnp.sin(y[:-2, 0] * y[2:, 1])
    own = jnp.exp(0.3 * y[:, 0] * y[:, 1]) + 0.1 * jnp.sum(y**4, axis=1) + jnp.sin(y[:, last]) * y[:, 0]
    return jnp.sum(w[:-1] * near) + jnp.sum(w[:-2] * far) + jnp.sum(w * own)


def start(components, seed=0):
    return jnp.asarray(np.random.default_rng(seed).normal(size=N * components))


def tether_mask(size):
    """Zero on unknowns 0 and 1 (the tether's u_0, v_0), one elsewhere."""
    return jnp.ones(size).at[0].set(0.0).at[1].set(0.0)


def masked(hessian, mask):
    """Rows and columns of masked unknowns replaced by the identity, as the solver sees them."""
    return mask[:, None] * hessian * mask[None, :] + jnp.diag(1.0 - mask)


# The comparisons in numpy and the block matrices made dense by one compiled program per
# shape: op by op, each would compile a dozen small programs per parametrisation.
dense = jax.jit(lambda matrix: matrix.to_dense())


reference_hessian = jax.jit(jax.hessian(local_objective), static_argnums=1)
reference_gradient = jax.jit(jax.value_and_grad(local_objective), static_argnums=1)


def max_relative_error(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("components", [2, 3])
def test_synthetic_objective_couples_nodes_two_apart(components):
    # Guards the fixture: a banded Hessian that ignored distance-2 coupling would fail below.
    x = start(components)
    h = np.asarray(reference_hessian(x, components)).reshape(N, components, N, components)
    distance = np.abs(np.arange(N)[:, None] - np.arange(N)[None, :])
    block_norm = np.abs(h).max(axis=(1, 3))
    assert np.all(block_norm[distance == 2] > 1e-3)
    assert np.all(block_norm[distance > 2] == 0.0)


@pytest.mark.parametrize("components, bandwidth, block_nodes",
                         [(3, 2, 2), (3, 2, 3), (3, 2, N), (3, 3, 4), (2, 2, 2), (2, 2, 5)])
def test_banded_hessian_matches_jax_hessian(components, bandwidth, block_nodes):
    # block_nodes 2, 3 and 5 pad the last block (11 nodes); block_nodes = N is a single block;
    # bandwidth 3 over-covers the objective's bandwidth of 2, which must still be exact.
    x = start(components)
    mask = tether_mask(x.shape[0])
    fn = jax.value_and_grad(lambda y: local_objective(y, components))
    (value, grad), hessian = jax.jit(banded_hessian, static_argnums=(0, 3, 4, 5))(
        fn, x, mask, bandwidth, block_nodes, components)
    assert isinstance(hessian, BlockTridiagonal)
    assert hessian.diag.shape == (-(-N // block_nodes), block_nodes * components, block_nodes * components)
    expected = masked(reference_hessian(x, components), mask)
    assert max_relative_error(dense(hessian), expected) < 1e-13
    reference_value, full_grad = reference_gradient(x, components)
    assert float(value) == pytest.approx(float(reference_value), rel=1e-14)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(full_grad * mask), rtol=1e-13, atol=1e-13)
    assert float(grad[0]) == 0.0 and float(grad[1]) == 0.0 and float(jnp.abs(full_grad[0])) > 0.0
    # The padding rows (past N nodes) are identity: the block matrix itself is non-singular.
    ok = jax.jit(lambda h: h.add_diagonal(jnp.full(h.size, 100.0)).cholesky()[1])(hessian)
    assert bool(ok)


def test_banded_hessian_rejects_blocks_narrower_than_the_band():
    x = start(3)
    with pytest.raises(ValueError, match="block_nodes"):
        banded_hessian(jax.value_and_grad(lambda y: local_objective(y, 3)), x, tether_mask(x.shape[0]), 2, 1, 3)


@pytest.mark.parametrize("components", [2, 3])
def test_dense_hessian_matches_jax_hessian(components):
    x = start(components, seed=1)
    mask = tether_mask(x.shape[0])
    fn = jax.value_and_grad(lambda y: local_objective(y, components))
    (value, grad), hessian = jax.jit(dense_hessian, static_argnums=0)(fn, x, mask)
    assert isinstance(hessian, Dense)
    expected = masked(reference_hessian(x, components), mask)
    assert max_relative_error(dense(hessian), expected) < 1e-13
    reference_value, full_grad = reference_gradient(x, components)
    assert float(value) == pytest.approx(float(reference_value), rel=1e-14)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(full_grad * mask), rtol=1e-13, atol=1e-13)


# The rod energy, as the solver assembles it.

def saddle_surface():
    return ec.Surface(lambda u, v: jnp.array([u, v, 0.5 * (u**2 - v**2)]), name="saddle")


SCENES = {
    "extensible": (ec.surfaces.cylinder, ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1), 12),
    "extensible, padded blocks": (ec.surfaces.cylinder, ec.ReferenceCurve(kappa=0.7, tau=0.4),
                                  ec.Rod(gamma=0.1), 11),
    "inextensible": (ec.surfaces.cylinder, ec.ReferenceCurve(kappa=0.7, tau=0.4),
                     ec.Rod(gamma=0.1, extensible=False), 12),
    "user surface": (saddle_surface, ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1), 12),
    "straight, twist eliminated": (ec.surfaces.cylinder, ec.ReferenceCurve(kappa=0.0, tau=0.4),
                                   ec.Rod(gamma=0.1, extensible=False), 11),
    # Nodes 1-3 near the pole in the sphere's second chart (each window in its centre node's chart).
    "sphere, two charts": (ec.surfaces.sphere, ec.ReferenceCurve(kappa=1.0, tau=0.0, length=2.0),
                           ec.Rod(gamma=0.1), 12, dict(tether=(0.3, 0.0), heading=2.5)),
}


def scene_and_options(name, linear_solver="banded", discretisation="fd2"):
    surface, reference, rod, nodes, *placed = SCENES[name]
    scene = ec.Scene(surface(), reference, rod, **(placed[0] if placed else dict(tether=(0.0, 0.0), heading=1.0)))
    return scene, _solve.make_options(nodes, "newton", discretisation, scene=scene, linear_solver=linear_solver)


# At the library's compile options (in the suite XLA's level 0, see conftest): the comparisons
# below are to 1e-9, and this program is the file's largest compile.
@eqx.filter_jit(compiler_options=dict(_compilation.COMPILER_OPTIONS) or None)
def evaluate(scene, options):
    """The objective as `solve` builds it, at a point near its start, and what the tests compare:
    (objective, x, lam, value, masked gradient, the solver's Hessian, jax.hessian masked,
    unmasked gradient, value recomputed). One compiled program per scene structure."""
    x0 = _solve.start_nodes(scene, options)
    _, objective = _solve._objective_of(scene, x0, options)
    # Away from the start (a geodesic), so that every energy term is curved.
    wiggle = 0.05 * jnp.sin(jnp.arange(objective.mask.shape[0], dtype=float) * 0.9) * objective.mask
    x = objective.tether_values + wiggle
    lam = 0.01 * jnp.ones(objective.n_constraints)
    (f, g), h = objective.value_grad_hessian(x, lam)
    expected = masked(jax.hessian(lambda y: objective.value(y, lam))(x), objective.mask)
    value, full_grad = jax.value_and_grad(objective.value)(x, lam)
    stencil = None
    if _energy.has_stencil_terms(objective.problem):  # the solver's Hessian, window by window
        stencil = objective.derivatives(x, lam), objective.coloured_derivatives(x, lam)
    return objective, x, lam, f, g, h, expected, full_grad, value, stencil


# The user surface (autodiff geometry, the slowest to compile) runs with --runslow; the
# solves on user surfaces in tests/test_lean.py and test_solve.py check that path meanwhile.
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "user surface" else n
                                  for n in SCENES])
def test_energy_hessian_matches_jax_hessian(name):
    objective, x, lam, f, g, h, expected, full_grad, value, _ = evaluate(*scene_and_options(name))
    if name.startswith("straight"):
        assert objective.components == 2
    if name in ("inextensible", "straight, twist eliminated"):
        assert objective.n_constraints == SCENES[name][3] - 1 and lam.shape == (objective.n_constraints,)
    else:
        assert objective.n_constraints == 0
    assert isinstance(h, BlockTridiagonal)
    assert max_relative_error(dense(h), expected) < 1e-9
    assert float(f) == pytest.approx(float(value), rel=1e-13)
    np.testing.assert_allclose(np.asarray(g), np.asarray(full_grad * objective.mask), rtol=1e-10,
                               atol=1e-10 * float(jnp.max(jnp.abs(full_grad))))
    assert float(g[0]) == 0.0 and float(g[1]) == 0.0


def test_energy_hessian_chebyshev_is_dense():
    # Chebyshev differentiation couples every node: no band, so value_grad_hessian takes dense_hessian.
    *_, h, expected, _, _, stencil = evaluate(*scene_and_options("inextensible", "dense", "chebyshev"))
    assert stencil is None
    assert isinstance(h, Dense)
    assert max_relative_error(dense(h), expected) < 1e-9


# The same scenes' programs (evaluate is compiled once per scene): the window-by-window Hessian of
# fd2 equals the coloured one to rounding, and jax.hessian of the objective where the tether is free.
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "user surface" else n
                                  for n in SCENES])
def test_stencil_hessian_matches_coloured_and_jax_hessian(name):
    objective, x, lam, f, g, h, expected, full_grad, value, stencil = evaluate(*scene_and_options(name))
    ((f_s, g_s), h_s), ((f_c, g_c), h_c) = stencil
    if name.startswith("sphere"):  # the transitions between charts are exercised
        charts = objective.problem.surface.decode(x.reshape(-1, objective.components)[:, 0])[0]
        assert len(set(np.asarray(charts).tolist())) == 2
    assert isinstance(h_s, BlockTridiagonal) and h_s.diag.shape == h_c.diag.shape
    assert max_relative_error(dense(h_s), dense(h_c)) < 1e-13
    # Where the tether is pinned both equal jax.hessian of the objective (which sees the pin).
    assert max_relative_error(h_s.pinned(objective.mask).to_dense(), expected) < 1e-9
    assert float(f_s) == pytest.approx(float(value), rel=1e-14)
    np.testing.assert_allclose(np.asarray(g_s), np.asarray(g_c), rtol=1e-12,
                               atol=1e-13 * float(jnp.max(jnp.abs(g_c))))
    np.testing.assert_allclose(np.asarray(g_s * objective.mask), np.asarray(full_grad * objective.mask),
                               rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(full_grad))))


def test_window_table_sums_every_window_into_its_entries():
    # 11 nodes in blocks of 3 (padded), two components: the gathers add each window's gradient and
    # Hessian (nodes w, w+1, w+2) into the vector and the blocks as a dense accumulation does.
    n, g, c = 11, 3, 2
    rng = np.random.default_rng(2)
    local = rng.normal(size=(n - 1, 3 * c, 3 * c))
    local = local + np.swapaxes(local, 1, 2)  # window Hessians are symmetric
    grads = rng.normal(size=(n - 1, 3, c))
    expected, expected_grad = np.zeros(((n + 1) * c, (n + 1) * c)), np.zeros((n + 1) * c)
    for w in range(n - 1):
        expected[w * c:(w + 3) * c, w * c:(w + 3) * c] += local[w]
        expected_grad[w * c:(w + 3) * c] += grads[w].ravel()
    diag_idx, lower_idx, grad_idx, padded = _window_table(n, g, c)
    flat = np.concatenate([local.ravel(), [0.0]])
    dense = BlockTridiagonal(jnp.asarray(flat[diag_idx].sum(-1)), jnp.asarray(flat[lower_idx].sum(-1)),
                             n * c).to_dense()
    np.testing.assert_allclose(np.asarray(dense), expected[:n * c, :n * c], rtol=0, atol=1e-14)
    grad = np.concatenate([grads.ravel(), [0.0]])[grad_idx].sum(-1)
    np.testing.assert_allclose(grad, expected_grad[:n * c], rtol=0, atol=1e-14)
    assert padded.sum() == (4 * g - n) * c
