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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular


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

    def cholesky(self):
        def step(prev_l, blocks):
            d, b_lower = blocks
            # C = B L_prev^-T, so that B = C L_prev^T; Schur complement S = D - C C^T.
            c = solve_triangular(prev_l, b_lower.T, lower=True).T
            l_k = jnp.linalg.cholesky(d - c @ c.T)
            return l_k, (l_k, c)

        l0 = jnp.linalg.cholesky(self.diag[0])
        _, (ls, cs) = jax.lax.scan(step, l0, (self.diag[1:], self.lower))
        ls = jnp.concatenate([l0[None], ls])
        ok = jnp.all(jnp.isfinite(ls)) & jnp.all(jnp.isfinite(cs))
        eye = jnp.broadcast_to(jnp.eye(ls.shape[1]), ls.shape)
        ls = jnp.where(ok, ls, eye)
        cs = jnp.where(ok, cs, 0.0)
        return BlockTridiagonalFactor(ls, cs, self.size), ok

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
    ls: jax.Array  # (K, b, b) lower Cholesky factors of the Schur complements
    cs: jax.Array  # (K-1, b, b) off-diagonal factor blocks
    size: int = eqx.field(static=True)

    def _pad(self, r):
        k, b, _ = self.ls.shape
        return jnp.concatenate([r, jnp.zeros(k * b - self.size, r.dtype)]).reshape(k, b)

    def solve_upper(self, z):
        """L^-T z (the back substitution alone)."""
        return self._backward(self._pad(z))

    def _backward(self, ys):
        def backward(x_next, blocks):
            l_k, c_next, y_k = blocks
            x_k = solve_triangular(l_k.T, y_k - c_next.T @ x_next, lower=False)
            return x_k, x_k

        x_last = solve_triangular(self.ls[-1].T, ys[-1], lower=False)
        _, xs = jax.lax.scan(backward, x_last, (self.ls[:-1], self.cs, ys[:-1]), reverse=True)
        xs = jnp.concatenate([xs, x_last[None]])
        return xs.reshape(-1)[: self.size]

    def solve(self, r):
        rb = self._pad(r)

        def forward(y_prev, blocks):
            l_k, c_k, r_k = blocks
            y_k = solve_triangular(l_k, r_k - c_k @ y_prev, lower=True)
            return y_k, y_k

        y0 = solve_triangular(self.ls[0], rb[0], lower=True)
        _, ys = jax.lax.scan(forward, y0, (self.ls[1:], self.cs, rb[1:]))
        ys = jnp.concatenate([y0[None], ys])
        return self._backward(ys)
