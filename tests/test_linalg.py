"""The symmetric matrix types behind Newton's linear solves (`_linalg`): dense and block tridiagonal.

Each operation (assembly, diagonal, matvec, diagonal shift, Cholesky solve, the factor's halves) is
checked against a dense matrix assembled independently with numpy, including the padded case where
the size is not a multiple of the block size, and a matrix that is not positive definite must be
reported as such with a usable (finite) placeholder factor, since the damped-Newton shift search relies
on both.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elasticurve._linalg import BlockTridiagonal, BlockTridiagonalFactor, Dense, DenseFactor

K, B = 5, 6  # blocks, block size
SIZES = (K * B, K * B - 2)  # exact fit, and two padded unknowns in the last block


def random_blocks(size, seed=0):
    """(diag (K, B, B), lower (K-1, B, B)) of a random symmetric positive-definite block-tridiagonal
    matrix of dimension `size`; unknowns past `size` (padding) have identity rows and columns."""
    rng = np.random.default_rng(seed)
    diag = rng.normal(size=(K, B, B))
    diag = 0.5 * (diag + diag.transpose(0, 2, 1))
    lower = rng.normal(size=(K - 1, B, B))
    # Strict diagonal dominance by rows makes it positive definite; the rows vary in scale.
    row_sums = np.abs(diag).sum(axis=2)
    row_sums[1:] += np.abs(lower).sum(axis=2)
    row_sums[:-1] += np.abs(lower).sum(axis=1)
    diag[:, np.arange(B), np.arange(B)] = row_sums + rng.uniform(0.5, 3.0, size=(K, B))
    pad = K * B - size
    if pad:
        last = np.arange(B - pad, B)
        diag[-1][last, :] = 0.0
        diag[-1][:, last] = 0.0
        diag[-1][last, last] = 1.0
        lower[-1][last, :] = 0.0  # A[block K-1, block K-2]: rows of the padded unknowns
    return diag, lower


def assemble(diag, lower, size):
    """The dense matrix, by explicit loops (independent of BlockTridiagonal.to_dense)."""
    m = np.zeros((K * B, K * B))
    for k in range(K):
        m[k * B:(k + 1) * B, k * B:(k + 1) * B] = diag[k]
    for k in range(K - 1):
        m[(k + 1) * B:(k + 2) * B, k * B:(k + 1) * B] = lower[k]
        m[k * B:(k + 1) * B, (k + 1) * B:(k + 2) * B] = lower[k].T
    return m[:size, :size]


def block_matrix(size, seed=0):
    diag, lower = random_blocks(size, seed)
    return BlockTridiagonal(jnp.asarray(diag), jnp.asarray(lower), size), assemble(diag, lower, size)


def dense_matrix(size, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(size, size))
    m = a @ a.T + 0.5 * np.eye(size)
    return Dense(jnp.asarray(m)), m


MATRICES = [pytest.param(block_matrix, size, id=f"block-{size}") for size in SIZES]
MATRICES += [pytest.param(dense_matrix, size, id=f"dense-{size}") for size in SIZES]


def relative_error(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def test_reference_matrices_are_spd_and_banded():
    # Guards the fixtures: the matrices the other tests use are what they claim to be.
    for size in SIZES:
        _, m = block_matrix(size)
        np.testing.assert_array_equal(m, m.T)
        assert np.linalg.eigvalsh(m).min() > 0.1
        assert np.count_nonzero(m[2 * B:, :B]) == 0  # no coupling beyond the neighbouring block
        assert np.count_nonzero(m[B:2 * B, :B]) > 0


@pytest.mark.parametrize("size", SIZES)
def test_block_to_dense_and_diagonal(size):
    matrix, m = block_matrix(size)
    dense = matrix.to_dense()
    assert dense.shape == (size, size)
    np.testing.assert_array_equal(np.asarray(dense), m)
    np.testing.assert_array_equal(np.asarray(matrix.diagonal()), np.diag(m))


@pytest.mark.parametrize("make, size", MATRICES)
def test_matvec_and_add_diagonal(make, size):
    matrix, m = make(size)
    rng = np.random.default_rng(1)
    x = rng.normal(size=size)
    d = rng.normal(size=size)
    np.testing.assert_allclose(np.asarray(matrix.matvec(jnp.asarray(x))), m @ x, rtol=1e-13, atol=1e-13)
    shifted = matrix.add_diagonal(jnp.asarray(d))
    assert type(shifted) is type(matrix)
    np.testing.assert_allclose(np.asarray(shifted.to_dense()), m + np.diag(d), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(shifted.diagonal()), np.diag(m) + d, rtol=0, atol=1e-14)


@pytest.mark.parametrize("make, size", MATRICES)
def test_congruent_changes_the_first_unknowns_basis(make, size):
    # T^T A T with T the identity but for a rotation on unknowns 2 and 3 (the change of node
    # 1's (u, v) that holds the tether heading, `Objective.step_space`): the block type keeps
    # its band, and both agree with the dense product.
    matrix, m = make(size)
    angle = 0.7
    t = np.eye(4)
    t[2:, 2:] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    full = np.eye(size)
    full[:4, :4] = t
    turned = matrix.congruent(jnp.asarray(t))
    assert type(turned) is type(matrix)
    np.testing.assert_allclose(np.asarray(turned.to_dense()), full.T @ m @ full, rtol=0, atol=1e-13)


@pytest.mark.parametrize("make, size", MATRICES)
def test_cholesky_solve_matches_dense_solve(make, size):
    matrix, m = make(size)
    factor, ok = matrix.cholesky()
    assert isinstance(factor, BlockTridiagonalFactor if isinstance(matrix, BlockTridiagonal) else DenseFactor)
    assert bool(ok)
    rng = np.random.default_rng(2)
    r = jnp.asarray(rng.normal(size=size))
    expected = jnp.linalg.solve(jnp.asarray(m), r)
    assert relative_error(factor.solve(r), expected) < 1e-10
    # Several right-hand sides at once, and under jit (as the solver uses it).
    rs = jnp.asarray(rng.normal(size=(3, size)))
    solved = jax.jit(jax.vmap(lambda mat, rhs: mat.cholesky()[0].solve(rhs), in_axes=(None, 0)))(matrix, rs)
    assert relative_error(solved, jnp.linalg.solve(jnp.asarray(m), rs.T).T) < 1e-10


@pytest.mark.parametrize("make, size", MATRICES)
def test_back_substitution_alone_is_the_cholesky_factors(make, size):
    # The Cholesky factor L of A = L L^T is unique, so solve_upper(z) = L^-T z is numpy's.
    matrix, m = make(size)
    factor, ok = matrix.cholesky()
    assert bool(ok)
    z = np.random.default_rng(3).normal(size=size)
    lower = np.linalg.cholesky(m)
    upper_solved = np.asarray(factor.solve_upper(jnp.asarray(z)))
    assert relative_error(upper_solved, np.linalg.solve(lower.T, z)) < 1e-10
    # and L^-T z is not A^-1 z (the test distinguishes the half from the whole solve)
    assert relative_error(upper_solved, np.linalg.solve(m, z)) > 1e-3


def test_block_and_dense_factors_agree():
    matrix, m = block_matrix(SIZES[1])
    r = jnp.asarray(np.random.default_rng(4).normal(size=SIZES[1]))
    block_factor, _ = matrix.cholesky()
    dense_factor, _ = Dense(matrix.to_dense()).cholesky()
    assert relative_error(block_factor.solve(r), dense_factor.solve(r)) < 1e-12
    assert relative_error(block_factor.solve_upper(r), dense_factor.solve_upper(r)) < 1e-12


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("block", [0, 2, K - 1])
def test_indefinite_block_matrix_is_reported(size, block):
    # A negative diagonal entry makes the matrix indefinite; where the failure happens (first block,
    # a Schur complement in the scan, or the last one) must not matter.
    diag, lower = random_blocks(size)
    diag[block][1, 1] = -5.0
    m = assemble(diag, lower, size)
    assert np.linalg.eigvalsh(m).min() < 0
    factor, ok = BlockTridiagonal(jnp.asarray(diag), jnp.asarray(lower), size).cholesky()
    assert not bool(ok)
    assert bool(jnp.all(jnp.isfinite(factor.inverses))) and bool(jnp.all(jnp.isfinite(factor.cs)))
    assert bool(jnp.all(jnp.isfinite(factor.solve(jnp.ones(size)))))


def test_indefinite_after_shift_and_definite_again():
    # The damped-Newton pattern: H - mu I fails to factor for mu above lambda_min, works below.
    matrix, m = block_matrix(SIZES[1])
    lowest = float(np.linalg.eigvalsh(m).min())
    _, ok_below = matrix.add_diagonal(jnp.full(SIZES[1], -0.9 * lowest)).cholesky()
    _, ok_above = matrix.add_diagonal(jnp.full(SIZES[1], -1.1 * lowest)).cholesky()
    assert bool(ok_below) and not bool(ok_above)


@pytest.mark.parametrize("size", SIZES)
def test_indefinite_dense_matrix_is_reported(size):
    _, m = dense_matrix(size)
    m = m - (np.linalg.eigvalsh(m).min() + 0.1) * np.eye(size)  # one eigenvalue at -0.1
    factor, ok = Dense(jnp.asarray(m)).cholesky()
    assert not bool(ok)
    assert bool(jnp.all(jnp.isfinite(factor.lower)))
    assert bool(jnp.all(jnp.isfinite(factor.solve(jnp.ones(size)))))
