"""Symmetric linear systems from Hessians: dense, or block-tridiagonal for banded ones.

Vectors are flat, node-major: index 3*i + c for node i and component c (u, v, phi).
Both matrix types offer the same small interface used by the Newton solver:
`diagonal()`, `add_diagonal(d)`, `matvec(x)`, `cholesky() -> (factor, ok)` and
`factor.solve(r)`. A failed Cholesky (the matrix is not positive definite) gives ok=False.

`BlockTridiagonal` groups `block_nodes` consecutive nodes into one block; when that is at
least the Hessian's half-bandwidth in nodes, the matrix is block tridiagonal and its
Cholesky factorisation is a `lax.scan` over blocks, O(N) in time and memory.
"""

from __future__ import annotations

import contextlib
import contextvars

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular

# Set while the sweep pool traces its vmapped programs (`batched_slots`).
_ELEMENTWISE = contextvars.ContextVar("elasticurve_batched_slots", default=False)


@contextlib.contextmanager
def batched_slots():
    """Trace for many solver slots under `vmap` (the sweep pool's advance program).
    Block-tridiagonal factorisations, solves and products then write the small blocks'
    algebra as elementwise products and sums (`_small_*`) instead of LAPACK calls and dot
    products: XLA's CPU runtime runs a batch of 6 x 6 LAPACK calls or dots one matrix at a
    time, with layout copies around each, where the elementwise form fuses over the batch
    (0.61 -> 0.50 ms per slot-iteration at 16 slots, benchmarks/sweep.py's grid). The two
    agree to rounding. Single solves keep LAPACK. Per thread: a context variable, read
    while tracing."""
    token = _ELEMENTWISE.set(True)
    try:
        yield
    finally:
        _ELEMENTWISE.reset(token)


def _small_matmul(a, b):
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _small_matvec(a, x):
    return jnp.sum(a * x[..., None, :], axis=-1)


def _small_inverse_factor(d):
    """L^-1 of the Cholesky factor L of one small block (NaN where d is not positive
    definite, as LAPACK's), by right-looking elimination and forward substitution."""
    size = d.shape[-1]
    rows = jnp.arange(size)
    columns = []
    for j in range(size):
        column = jnp.where(rows >= j, d[..., :, j] / jnp.sqrt(d[..., j, j])[..., None], 0.0)
        columns.append(column)
        d = d - column[..., :, None] * column[..., None, :]
    lower = jnp.stack(columns, axis=-1)
    inverse = jnp.zeros_like(lower)  # rows filled in order; rows not yet filled are zero
    for i in range(size):
        row = (jnp.eye(size)[i] - jnp.sum(lower[..., i, :, None] * inverse, axis=-2)) / lower[..., i, i, None]
        inverse = inverse.at[..., i, :].set(row)
    return inverse


class Dense(eqx.Module):
    matrix: jax.Array  # (M, M)

    def diagonal(self):
        return jnp.diagonal(self.matrix)

    def add_diagonal(self, d):
        return Dense(self.matrix + jnp.diag(d))

    def matvec(self, x):
        return self.matrix @ x

    def cholesky(self):
        lower = jnp.linalg.cholesky(self.matrix)
        ok = jnp.all(jnp.isfinite(lower))
        return DenseFactor(jnp.where(ok, lower, jnp.eye(lower.shape[0]))), ok

    def to_dense(self):
        return self.matrix

    def pinned(self, mask):
        """The matrix with the rows and columns where mask = 0 replaced by the identity."""
        return Dense(mask[:, None] * self.matrix * mask[None, :] + jnp.diag(1.0 - mask))

    def congruent(self, t):
        """T^T A T, where T is the identity but for `t` (m, m) on the first m unknowns."""
        m = t.shape[0]
        full = jnp.eye(self.matrix.shape[0]).at[:m, :m].set(t)
        return Dense(full.T @ self.matrix @ full)


class DenseFactor(eqx.Module):
    lower: jax.Array

    def solve(self, r):
        y = solve_triangular(self.lower, r, lower=True)
        return solve_triangular(self.lower.T, y, lower=False)

    def solve_upper(self, z):
        """L^-T z (the back substitution alone)."""
        return solve_triangular(self.lower.T, z, lower=False)


class BlockTridiagonal(eqx.Module):
    """Symmetric block-tridiagonal matrix: diagonal blocks and the blocks below them."""

    diag: jax.Array  # (K, b, b)
    lower: jax.Array  # (K-1, b, b): A[block k+1, block k]
    size: int = eqx.field(static=True)  # unpadded dimension

    def _pad(self, x):
        k, b, _ = self.diag.shape
        return jnp.concatenate([x, jnp.zeros(k * b - self.size, x.dtype)]).reshape(k, b)

    def _unpad(self, y):
        return y.reshape(-1)[: self.size]

    def diagonal(self):
        return self._unpad(jnp.diagonal(self.diag, axis1=1, axis2=2))

    def add_diagonal(self, d):
        d_blocks = self._pad(d)
        return BlockTridiagonal(self.diag + jax.vmap(jnp.diag)(d_blocks), self.lower, self.size)

    def matvec(self, x):
        xb = self._pad(x)
        if _ELEMENTWISE.get():
            y = _small_matvec(self.diag, xb)
            y = y.at[1:].add(_small_matvec(self.lower, xb[:-1]))
            y = y.at[:-1].add(_small_matvec(jnp.swapaxes(self.lower, 1, 2), xb[1:]))
            return self._unpad(y)
        y = jnp.einsum("kij,kj->ki", self.diag, xb)
        y = y.at[1:].add(jnp.einsum("kij,kj->ki", self.lower, xb[:-1]))
        y = y.at[:-1].add(jnp.einsum("kji,kj->ki", self.lower, xb[1:]))
        return self._unpad(y)

    def pinned(self, mask):
        """The matrix with the rows and columns where mask = 0 replaced by the identity."""
        k, b, _ = self.diag.shape
        m = jnp.concatenate([mask, jnp.ones(k * b - mask.shape[0])]).reshape(k, b)
        diag = m[:, :, None] * self.diag * m[:, None, :] + jax.vmap(jnp.diag)(1.0 - m)
        lower = m[1:, :, None] * self.lower * m[:-1, None, :]
        return BlockTridiagonal(diag, lower, self.size)

    def congruent(self, t):
        """T^T A T, where T is the identity but for `t` (m, m) on the first m unknowns
        (m no more than one block): only the first diagonal block and the block below it change."""
        m, b = t.shape[0], self.diag.shape[1]
        full = jnp.eye(b).at[:m, :m].set(t)
        diag = self.diag.at[0].set(full.T @ self.diag[0] @ full)
        lower = self.lower.at[0].set(self.lower[0] @ full) if self.lower.shape[0] else self.lower
        return BlockTridiagonal(diag, lower, self.size)

    def cholesky(self):
        # The factor keeps the inverse of each diagonal block's Cholesky factor, so every
        # later solve is matrix-vector products in a scan: a triangular solve per block and
        # per use compiles to a LAPACK call wrapped in layout copies, several programs each
        # (benchmarks/README.md, design choices).
        eye = jnp.eye(self.diag.shape[1])
        elementwise = _ELEMENTWISE.get()
        matmul = _small_matmul if elementwise else jnp.matmul

        def inverse_factor(d):
            if elementwise:
                return _small_inverse_factor(d)
            l_k = jnp.linalg.cholesky(d)
            return solve_triangular(l_k, eye, lower=True)

        def step(prev_inv, blocks):
            d, b_lower = blocks
            # C = B L_prev^-T, so that B = C L_prev^T; Schur complement S = D - C C^T.
            c = matmul(b_lower, prev_inv.T)
            inv_k = inverse_factor(d - matmul(c, c.T))
            return inv_k, (inv_k, c)

        inv0 = inverse_factor(self.diag[0])
        _, (invs, cs) = jax.lax.scan(step, inv0, (self.diag[1:], self.lower))
        invs = jnp.concatenate([inv0[None], invs])
        ok = jnp.all(jnp.isfinite(invs)) & jnp.all(jnp.isfinite(cs))
        invs = jnp.where(ok, invs, jnp.broadcast_to(eye, invs.shape))
        cs = jnp.where(ok, cs, 0.0)
        return BlockTridiagonalFactor(invs, cs, self.size), ok

    def to_dense(self):
        k, b, _ = self.diag.shape
        kk, ii, jj = np.meshgrid(np.arange(k), np.arange(b), np.arange(b), indexing="ij")
        rows, cols = (kk * b + ii).ravel(), (kk * b + jj).ravel()
        lower_rows, lower_cols = rows[b * b:], cols[: (k - 1) * b * b]
        m = jnp.zeros((k * b, k * b))
        m = m.at[rows, cols].set(self.diag.ravel())
        m = m.at[lower_rows, lower_cols].set(self.lower.ravel())
        m = m.at[lower_cols, lower_rows].set(self.lower.ravel())
        return m[: self.size, : self.size]


class BlockTridiagonalFactor(eqx.Module):
    """L of A = L L^T, block lower bidiagonal: diagonal blocks L_k, held as their inverses,
    and the blocks C_k below them."""

    inverses: jax.Array  # (K, b, b) L_k^-1, L_k the Cholesky factor of the k-th Schur complement
    cs: jax.Array  # (K-1, b, b) off-diagonal factor blocks
    size: int = eqx.field(static=True)

    def _pad(self, r):
        k, b, _ = self.inverses.shape
        return jnp.concatenate([r, jnp.zeros(k * b - self.size, r.dtype)]).reshape(k, b)

    def solve_upper(self, z):
        """L^-T z (the back substitution alone)."""
        return self._backward(self._pad(z))

    def _backward(self, ys):
        matvec = _small_matvec if _ELEMENTWISE.get() else jnp.matmul

        def backward(x_next, blocks):
            inv_k, c_next, y_k = blocks
            x_k = matvec(inv_k.T, y_k - matvec(c_next.T, x_next))
            return x_k, x_k

        x_last = matvec(self.inverses[-1].T, ys[-1])
        _, xs = jax.lax.scan(backward, x_last, (self.inverses[:-1], self.cs, ys[:-1]), reverse=True)
        xs = jnp.concatenate([xs, x_last[None]])
        return xs.reshape(-1)[: self.size]

    def solve(self, r):
        rb = self._pad(r)
        matvec = _small_matvec if _ELEMENTWISE.get() else jnp.matmul

        def forward(y_prev, blocks):
            inv_k, c_k, r_k = blocks
            y_k = matvec(inv_k, r_k - matvec(c_k, y_prev))
            return y_k, y_k

        y0 = matvec(self.inverses[0], rb[0])
        _, ys = jax.lax.scan(forward, y0, (self.inverses[1:], self.cs, rb[1:]))
        ys = jnp.concatenate([y0[None], ys])
        return self._backward(ys)
