"""Clamped uniform B-splines on [0, 1]: basis values and derivatives at given points, in NumPy.

A spline of degree p with N control points has N - p equal knot intervals and knots of
multiplicity p + 1 at both ends, so it starts at its first control point and ends at its
last. On each interval only p + 1 basis functions are non-zero: at a point t the spline
and its derivatives are sum_k rows[d][m, k] c[first[m] + k], k = 0..p, which is what makes
a spline energy's Hessian banded (half-bandwidth p, in control points).

Everything here is a constant of the discretisation (it depends on N, p and the points
only), computed once in float64 NumPy and cached.
Shapes: points (M,); rows (derivatives + 1, M, p + 1); first (M,) int.
"""

from __future__ import annotations

import functools

import numpy as np


def knots(n, degree):
    """Clamped uniform knot vector on [0, 1] for n control points: (n + degree + 1,)."""
    intervals = n - degree
    inner = np.arange(1, intervals) / intervals
    return np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])


def greville(n, degree):
    """Greville abscissae (n,): averages of `degree` consecutive knots, one per control
    point. Interpolation there is well conditioned for every n (at equally spaced points
    the clamped ends make the collocation matrix's condition grow like 10^(n/5))."""
    t = knots(n, degree)
    return np.array([t[i + 1: i + degree + 1].mean() for i in range(n)])


def basis_rows(n, degree, points, derivatives):
    """(rows, first): the p + 1 non-zero basis functions and their derivatives up to
    `derivatives` at each point (de Boor's recursion, with the derivative formula of
    Piegl and Tiller's algorithm A2.3), and the index of the first of them."""
    t = knots(n, degree)
    x = np.asarray(points, dtype=float)
    intervals = n - degree
    # Knot span: the interval [t_s, t_s+1) holding x, with x = 1 in the last one.
    span = np.minimum(np.floor(x * intervals).astype(int), intervals - 1) + degree
    m = x.shape[0]
    # ndu[j][r]: basis functions of degree j (upper triangle) and knot differences (lower).
    ndu = np.zeros((degree + 1, degree + 1, m))
    ndu[0, 0] = 1.0
    left = np.zeros((degree + 1, m))
    right = np.zeros((degree + 1, m))
    for j in range(1, degree + 1):
        left[j] = x - t[span + 1 - j]
        right[j] = t[span + j] - x
        saved = np.zeros(m)
        for r in range(j):
            ndu[j, r] = right[r + 1] + left[j - r]
            temp = ndu[r, j - 1] / ndu[j, r]
            ndu[r, j] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        ndu[j, j] = saved
    rows = np.zeros((derivatives + 1, m, degree + 1))
    for j in range(degree + 1):
        rows[0, :, j] = ndu[j, degree]
    for r in range(degree + 1):
        a = np.zeros((2, degree + 1, m))
        a[0, 0] = 1.0
        s1, s2 = 0, 1
        for k in range(1, derivatives + 1):
            d = np.zeros(m)
            rk, pk = r - k, degree - k
            if r >= k:
                a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                d = a[s2, 0] * ndu[rk, pk]
            j1 = 1 if rk >= -1 else -rk
            j2 = k - 1 if r - 1 <= pk else degree - r
            for j in range(j1, j2 + 1):
                a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                d = d + a[s2, j] * ndu[rk + j, pk]
            if r <= pk:
                a[s2, k] = -a[s1, k - 1] / ndu[pk + 1, r]
                d = d + a[s2, k] * ndu[r, pk]
            rows[k, :, r] = d
            s1, s2 = s2, s1
    factor = float(degree)
    for k in range(1, derivatives + 1):
        rows[k] *= factor
        factor *= degree - k
    return rows, span - degree


@functools.lru_cache(maxsize=None)
def gauss_points(n, degree, per_interval):
    """Gauss-Legendre points and weights on every knot interval of [0, 1]: (M,), (M,)."""
    x, w = np.polynomial.legendre.leggauss(per_interval)
    intervals = n - degree
    starts = np.arange(intervals)[:, None] / intervals
    points = (starts + 0.5 * (x[None, :] + 1.0) / intervals).ravel()
    weights = np.broadcast_to(0.5 * w[None, :] / intervals, (intervals, per_interval)).ravel()
    return points, weights


@functools.lru_cache(maxsize=None)
def rows_at(n, degree, points_key, derivatives):
    """`basis_rows` cached by a tuple of points."""
    return basis_rows(n, degree, np.asarray(points_key), derivatives)


@functools.lru_cache(maxsize=None)
def normal_blocks(n, degree, points_key, weights_key, derivative, block):
    """B^T W B as block-tridiagonal blocks ((K, block, block) diagonal, (K-1, block, block)
    below), where B (M x n) evaluates the `derivative`-th derivative of the spline at the
    points and W = diag(weights): the normal equations of a weighted least-squares fit.
    Needs block >= degree (B^T W B has half-bandwidth degree)."""
    rows, first = basis_rows(n, degree, np.asarray(points_key), derivative)
    weights = np.asarray(weights_key)
    k = -(-n // block)
    diag = np.zeros((k, block, block))
    lower = np.zeros((max(k - 1, 0), block, block))
    local = np.arange(degree + 1)
    for i in range(first.shape[0]):
        cols = first[i] + local
        outer = weights[i] * np.outer(rows[derivative, i], rows[derivative, i])
        for a, ca in enumerate(cols):
            for b, cb in enumerate(cols):
                ka, kb = ca // block, cb // block
                if ka == kb:
                    diag[ka, ca % block, cb % block] += outer[a, b]
                elif ka == kb + 1:
                    lower[kb, ca % block, cb % block] += outer[a, b]
    # Padding past n: identity, so the padded system stays non-singular.
    for j in range(n, k * block):
        diag[j // block, j % block, j % block] = 1.0
    return diag, lower
