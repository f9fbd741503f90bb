"""How node values (u_i, v_i, phi_i), i = 0..N-1, become a quadrature of the energy.

A discretisation places nodes in reference arc length s in [0, L] and returns two sets of
samples: `first` for the terms that need only first derivatives (stretch, k_N, tau_g,
twist) and `second` for the geodesic-curvature term, which needs w''. Each sample set has
positions s (m,), coordinates w (m, 2), derivatives dw (m, 2) and ddw (m, 2), twist angle
phi (m,), dphi (m,) and quadrature weights (m,) in units of length.

* `FiniteDifference` (name "fd2"): second order. First-order terms at the N-1 edge
  midpoints (midpoint rule, centred differences); k_g at the N-2 interior nodes with
  centred first and second differences. The k_g term has no end half-cells: the natural
  boundary conditions make its integrand vanish at both free ends, so dropping them costs
  O(ds^3). Each term touches at most three consecutive nodes, so the Hessian is banded
  with a half-bandwidth of two nodes.
* `Chebyshev` (name "chebyshev"): collocation at Chebyshev-Gauss-Lobatto points with
  Clenshaw-Curtis weights; spectral accuracy for smooth solutions, dense Hessian.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class Samples(NamedTuple):
    s: jnp.ndarray
    w: jnp.ndarray
    dw: jnp.ndarray
    ddw: jnp.ndarray | None
    phi: jnp.ndarray
    dphi: jnp.ndarray
    weight: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class FiniteDifference:
    """Second-order finite differences on equally spaced nodes (the default)."""

    name: str = "fd2"
    min_nodes: int = 4
    bandwidth: int | None = 2  # Hessian half-bandwidth, in nodes

    def nodes(self, length, n):
        return length * jnp.linspace(0.0, 1.0, n)

    def sample_positions(self, length, n):
        s = self.nodes(length, n)
        return 0.5 * (s[1:] + s[:-1]), s[1:-1]

    def samples(self, w, phi, length):
        n = w.shape[0]
        ds = length / (n - 1)
        s_first, s_second = self.sample_positions(length, n)
        first = Samples(
            s=s_first,
            w=0.5 * (w[1:] + w[:-1]),
            dw=(w[1:] - w[:-1]) / ds,
            ddw=None,
            phi=0.5 * (phi[1:] + phi[:-1]),
            dphi=(phi[1:] - phi[:-1]) / ds,
            weight=jnp.full((n - 1,), ds),
        )
        second = Samples(
            s=s_second,
            w=w[1:-1],
            dw=(w[2:] - w[:-2]) / (2.0 * ds),
            ddw=(w[2:] - 2.0 * w[1:-1] + w[:-2]) / ds**2,
            phi=phi[1:-1],
            dphi=(phi[2:] - phi[:-2]) / (2.0 * ds),
            weight=jnp.full((n - 2,), ds),
        )
        return first, second

    def node_derivatives(self, w, length):
        """Second-order w' and w'' at every node (one-sided at the ends), for reporting."""
        n = w.shape[0]
        ds = length / (n - 1)
        d1 = jnp.concatenate([
            ((-3.0 * w[0] + 4.0 * w[1] - w[2]) / (2.0 * ds))[None],
            (w[2:] - w[:-2]) / (2.0 * ds),
            ((3.0 * w[-1] - 4.0 * w[-2] + w[-3]) / (2.0 * ds))[None],
        ])
        d2 = jnp.concatenate([
            ((2.0 * w[0] - 5.0 * w[1] + 4.0 * w[2] - w[3]) / ds**2)[None],
            (w[2:] - 2.0 * w[1:-1] + w[:-2]) / ds**2,
            ((2.0 * w[-1] - 5.0 * w[-2] + 4.0 * w[-3] - w[-4]) / ds**2)[None],
        ])
        return d1, d2

    def first_to_nodes(self, values):
        """Edge-midpoint values to nodes: averages inside, linear extrapolation at the ends."""
        inner = 0.5 * (values[1:] + values[:-1])
        start = 1.5 * values[0] - 0.5 * values[1]
        end = 1.5 * values[-1] - 0.5 * values[-2]
        return jnp.concatenate([start[None], inner, end[None]])


@dataclasses.dataclass(frozen=True)
class Chebyshev:
    """Chebyshev collocation with Clenshaw-Curtis quadrature (spectral accuracy)."""

    name: str = "chebyshev"
    min_nodes: int = 5
    bandwidth: int | None = None  # dense Hessian

    def nodes(self, length, n):
        return length * jnp.asarray(_chebyshev_unit_nodes(n))

    def sample_positions(self, length, n):
        s = self.nodes(length, n)
        return s, s

    def samples(self, w, phi, length):
        n = w.shape[0]
        diff = jnp.asarray(_chebyshev_unit_matrix(n)) / length
        weight = length * jnp.asarray(_clenshaw_curtis_unit_weights(n))
        s = self.nodes(length, n)
        dw = diff @ w
        ddw = diff @ dw
        dphi = diff @ phi
        both = Samples(s=s, w=w, dw=dw, ddw=ddw, phi=phi, dphi=dphi, weight=weight)
        return both, both

    def node_derivatives(self, w, length):
        diff = jnp.asarray(_chebyshev_unit_matrix(w.shape[0])) / length
        dw = diff @ w
        return dw, diff @ dw

    def first_to_nodes(self, values):
        return values


DISCRETISATIONS = {"fd2": FiniteDifference(), "chebyshev": Chebyshev()}
DEFAULT_DISCRETISATION = "fd2"


def get(name: str):
    return DISCRETISATIONS[name]


def _chebyshev_unit_nodes(n):
    """Chebyshev-Gauss-Lobatto points mapped to [0, 1], increasing."""
    j = np.arange(n)
    return 0.5 * (1.0 - np.cos(np.pi * j / (n - 1)))


def _chebyshev_unit_matrix(n):
    """d/dt on the points of `_chebyshev_unit_nodes` (t in [0, 1])."""
    m = n - 1
    x = np.cos(np.pi * np.arange(n) / m)  # decreasing from 1 to -1
    c = np.ones(n)
    c[0] = c[-1] = 2.0
    c *= (-1.0) ** np.arange(n)
    dx = x[:, None] - x[None, :]
    d = np.outer(c, 1.0 / c) / (dx + np.eye(n))
    d -= np.diag(d.sum(axis=1))  # negative-sum trick: rows of D annihilate constants
    # t = (1 - x)/2, so d/dt = -2 d/dx.
    return -2.0 * d


def _clenshaw_curtis_unit_weights(n):
    """Clenshaw-Curtis weights for the points of `_chebyshev_unit_nodes` on [0, 1]."""
    m = n - 1
    theta = np.pi * np.arange(n) / m
    w = np.zeros(n)
    v = np.ones(m - 1)
    interior = np.arange(1, m)
    if m % 2 == 0:
        w[0] = w[m] = 1.0 / (m**2 - 1)
        for k in range(1, m // 2):
            v -= 2.0 * np.cos(2 * k * theta[interior]) / (4 * k**2 - 1)
        v -= np.cos(m * theta[interior]) / (m**2 - 1)
    else:
        w[0] = w[m] = 1.0 / m**2
        for k in range(1, (m - 1) // 2 + 1):
            v -= 2.0 * np.cos(2 * k * theta[interior]) / (4 * k**2 - 1)
    w[interior] = 2.0 * v / m
    return 0.5 * w  # [-1, 1] -> [0, 1]
