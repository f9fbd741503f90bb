"""How node values (u_i, v_i, phi_i), i = 0..N-1, become a quadrature of the energy.

A discretisation places nodes in reference arc length s in [0, L] and returns two sets of
samples: `first` for the terms that need only first derivatives (stretch, k_N, tau_g,
twist) and `second` for the geodesic-curvature term, which needs w''. Each sample set has
positions s (m,), coordinates w (m, 2), derivatives dw (m, 2) and ddw (m, 2), twist angle
phi (m,), dphi (m,) and quadrature weights (m,) in units of length.

* `FiniteDifference` (name "fd2"): second order. First-order terms at the N-1 edge
  midpoints (midpoint rule, centred differences, fundamental forms averaged from the two
  end nodes so the surface is evaluated once per node); k_g at the N-2 interior nodes
  with centred first and second differences. The k_g term has no end half-cells: the natural
  boundary conditions make its integrand vanish at both free ends, so dropping them costs
  O(ds^3). Each term touches at most three consecutive nodes, so the Hessian is banded
  with a half-bandwidth of two nodes.
* `Chebyshev` (name "chebyshev"): node values at Chebyshev-Gauss-Lobatto points define a
  polynomial; the energy is integrated by Gauss-Legendre quadrature at 2N points.
  Spectral accuracy for smooth solutions, dense Hessian.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _bspline, _checks, _compilation
from ._linalg import BlockTridiagonal
from ._surface import midpoint_geometry, slice_geometry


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
    banded: bool = True  # the Hessian is banded: factorised in O(N)
    min_nodes: int = 4
    bandwidth: int | None = 2  # Hessian half-bandwidth, in nodes
    # Lam = 1 is imposed at the edge midpoints, the first samples of the energy.
    constraints_at_first_samples: bool = True
    stretch_at_constraints = False  # the stretch term is at the first samples (the same points)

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

    def values_at_nodes(self, unknowns, length):
        """The unknowns are the node values."""
        return unknowns

    def unknowns_from_values(self, values, length):
        return values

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

    def sample_geometry(self, surface, w, first, second):
        """Surface geometry for both sample sets from one evaluation at the nodes: the
        k_g samples are the interior nodes, the edge midpoints take averaged forms."""
        del first, second
        at_nodes = surface.geometry(w[:, 0], w[:, 1])
        return midpoint_geometry(at_nodes), slice_geometry(at_nodes, slice(1, -1))

    def constraint_samples(self, w, phi, length):
        """Where inextensibility Lam = 1 is imposed: the edge midpoints, where the energy
        evaluates the stretch (N-1 constraints)."""
        return self.samples(w, phi, length)[0]

    def constraint_geometry(self, surface, w, points):
        del points
        return midpoint_geometry(surface.geometry(w[:, 0], w[:, 1]))

    def constraint_count(self, n):
        return n - 1

    def integrate_rate(self, rate, length, n):
        """Node values phi (phi_0 = 0) whose edge differences are `rate` at the midpoints:
        exact for the discrete twist term."""
        ds = length / (n - 1)
        return jnp.concatenate([jnp.zeros(1), jnp.cumsum(rate * ds)])

    def constraint_to_nodes(self, values):
        """Edge-midpoint values to nodes: averages inside, linear extrapolation at the ends."""
        inner = 0.5 * (values[1:] + values[:-1])
        start = 1.5 * values[0] - 0.5 * values[1]
        end = 1.5 * values[-1] - 0.5 * values[-2]
        return jnp.concatenate([start[None], inner, end[None]])


@dataclasses.dataclass(frozen=True)
class Chebyshev:
    """Chebyshev collocation, energy integrated by Gauss-Legendre at twice the node count.

    The unknowns are values at N Chebyshev-Gauss-Lobatto points (the polynomial
    interpolant of degree N-1); the energy density is evaluated at 2N Gauss-Legendre points
    from the interpolant and its exact derivatives. Integrating at the nodes themselves
    (Clenshaw-Curtis) under-resolves the squared second derivatives, and the minimiser then
    exploits that aliasing: convergence drops from spectral to about N^-6.
    """

    name: str = "chebyshev"
    banded: bool = False  # every node couples to every other: dense Hessian
    min_nodes: int = 5
    bandwidth: int | None = None  # dense Hessian
    constraints_at_first_samples: bool = False  # constrained at N - 1 Gauss points of their own
    oversampling: int = 2
    stretch_at_constraints = False  # the stretch term is at the Gauss points

    def nodes(self, length, n):
        return length * jnp.asarray(_chebyshev_unit_nodes(n))

    def sample_positions(self, length, n):
        t, _ = _gauss_legendre_unit(self.oversampling * n)
        s = length * jnp.asarray(t)
        return s, s

    def samples(self, w, phi, length):
        n = w.shape[0]
        t, weights = _gauss_legendre_unit(self.oversampling * n)
        interp, d1, d2 = (jnp.asarray(m) for m in _chebyshev_to_points(n, tuple(t)))
        s = length * jnp.asarray(t)
        both = Samples(
            s=s, w=interp @ w, dw=(d1 @ w) / length, ddw=(d2 @ w) / length**2,
            phi=interp @ phi, dphi=(d1 @ phi) / length, weight=length * jnp.asarray(weights),
        )
        return both, both

    def values_at_nodes(self, unknowns, length):
        """The unknowns are the node values."""
        return unknowns

    def unknowns_from_values(self, values, length):
        return values

    def start_tangent_weights(self, n):
        """(N,) weights whose sum with the unknowns is along the curve's tangent at s = 0:
        row 0 of the differentiation matrix (every node enters)."""
        return _chebyshev_unit_matrix(n)[0]

    def node_derivatives(self, w, length):
        diff = jnp.asarray(_chebyshev_unit_matrix(w.shape[0])) / length
        dw = diff @ w
        return dw, diff @ dw

    def sample_geometry(self, surface, w, first, second):
        del w, second
        g = surface.geometry(first.w[:, 0], first.w[:, 1])
        return g, g

    def constraint_geometry(self, surface, w, points):
        del w
        return surface.geometry(points.w[:, 0], points.w[:, 1])

    def constraint_samples(self, w, phi, length):
        """Where inextensibility is imposed: the N - 1 Gauss-Legendre points of the rod, N - 1
        conditions on the curve's 2N - 2 free coordinates (Lam = 1 at all 2N quadrature points
        would overdetermine a polynomial curve). At the N nodes themselves the conditions
        are nearly dependent on a curved surface: the stretch's error settled on the
        alternating pattern of the highest polynomial, which the multipliers reduced by
        0.25 % per update, and inextensible rods on the sphere, an ellipsoid and the torus
        stopped at the iteration limit at 8-16 nodes (benchmarks/README.md, Chebyshev)."""
        n = w.shape[0]
        t, weights = _gauss_legendre_unit(n - 1)
        interp, d1, _ = (jnp.asarray(m) for m in _chebyshev_to_points(n, tuple(t)))
        no_phi = phi is None  # callers that need the stretch alone
        return Samples(s=length * jnp.asarray(t), w=interp @ w, dw=(d1 @ w) / length, ddw=None,
                       phi=None if no_phi else interp @ phi, dphi=None if no_phi else (d1 @ phi) / length,
                       weight=length * jnp.asarray(weights))

    def constraint_count(self, n):
        return n - 1

    def integrate_rate(self, rate, length, n):
        """Node values phi (phi_0 = 0) of the polynomial whose derivative best matches `rate`
        at the quadrature points, in the quadrature's least-squares sense."""
        t, weights = _gauss_legendre_unit(self.oversampling * n)
        _, d1, _ = _chebyshev_to_points(n, tuple(t))
        root_w = jnp.sqrt(jnp.asarray(weights))
        matrix = root_w[:, None] * jnp.asarray(d1[:, 1:]) / length
        rest, *_ = jnp.linalg.lstsq(matrix, root_w * rate)
        return jnp.concatenate([jnp.zeros(1), rest])

    def constraint_to_nodes(self, values):
        """Values at the N - 1 constraint points to the N nodes: their interpolating
        polynomial (degree N - 2) there."""
        return jnp.asarray(_gauss_to_chebyshev_nodes(values.shape[0])) @ values


def _apply_rows(rows, first, c):
    """sum_k rows[m, k] c[first[m] + k]: a banded basis applied to unknowns c (N,) or (N, C)."""
    index = jnp.asarray(first[:, None] + np.arange(rows.shape[1])[None, :])
    local = c[index]  # (M, p + 1) or (M, p + 1, C)
    weights = jnp.asarray(rows)
    return jnp.einsum("mk,mk...->m...", weights, local)


def _apply_rows_transposed(rows, first, values, n):
    """The transpose of `_apply_rows`: values (M,) or (M, C) scattered back onto N unknowns."""
    index = jnp.asarray(first[:, None] + np.arange(rows.shape[1])[None, :])
    contributions = jnp.einsum("mk,m...->mk...", jnp.asarray(rows), values)
    return jnp.zeros((n,) + values.shape[1:]).at[index].add(contributions)


@functools.lru_cache(maxsize=None)
def _lagrange_rows(n, degree):
    """Cubic Lagrange weights from the N-1 midpoints of the spline's nodes to the N nodes:
    (rows (N, 4), first (N,)), the four nearest midpoints (one-sided at the ends)."""
    nodes = _bspline.greville(n, degree)
    mids = 0.5 * (nodes[1:] + nodes[:-1])
    first = np.clip(np.arange(n) - 2, 0, n - 5)
    rows = np.zeros((n, 4))
    for i in range(n):
        x = mids[first[i]: first[i] + 4]
        for k in range(4):
            others = np.delete(x, k)
            rows[i, k] = np.prod((nodes[i] - others) / (x[k] - others))
    return rows, first


@functools.lru_cache(maxsize=None)
def _constraint_bandwidth(n, degree):
    nodes = _bspline.greville(n, degree)
    _, first = _bspline.rows_at(n, degree, tuple(0.5 * (nodes[1:] + nodes[:-1])), 0)
    overlap = np.abs(first[:, None] - first[None, :]) <= degree
    gap = np.abs(np.arange(n - 1)[:, None] - np.arange(n - 1)[None, :])
    return int(np.max(np.where(overlap, gap, 0)))


@functools.lru_cache(maxsize=None)
def _constant_factor(n, degree, points_key, weights_key, derivative, pin_first):
    """Cholesky factor of the normal equations `_bspline.normal_blocks` (with the first
    unknown pinned when `pin_first`): a constant of the node count, factorised once per
    process and embedded in the programs that use it rather than factorised in every call."""
    diag, lower = _bspline.normal_blocks(n, degree, points_key, weights_key, derivative, degree)
    # Run now, also inside a stage's trace (op by op the factorisation was some 35 small
    # programs, 1.1 s of a first spline solve).
    return _compilation.run_now(_factor_program, diag, lower, n, pin_first, static_argnums=(2, 3))


def _normal_factor(diag, lower, n, pin_first):
    """`_constant_factor`'s factorisation: of the n x n matrix in blocks (padded past n)."""
    matrix = BlockTridiagonal(diag, lower, n)
    if pin_first:
        matrix = matrix.pinned(jnp.ones(n).at[0].set(0.0))
    factor, _ = matrix.cholesky()
    return factor


_factor_program = _compilation.jit(_normal_factor, static_argnums=(2, 3))


@dataclasses.dataclass(frozen=True)
class Spline:
    """Cubic B-splines, a Ritz method: the unknowns are control points, and the energy is
    integrated by Gauss-Legendre points on every knot interval.

    u, v and phi are clamped uniform B-splines of degree 3 on [0, L] with N control points
    (N - 3 knot intervals), so the curve is C^2 and w'' exists everywhere; the first control
    point is the curve's start, which pins the tether as for the node-value schemes. Each
    Gauss point sees 4 consecutive control points: the Hessian is banded with a
    half-bandwidth of 3 control points, factorised in O(N) like fd2's.

    The discrete curves are a subspace of the smooth ones, so the energy error is the Ritz
    error, O(h^(2(p+1-2))) = O(h^4) from the w'' term (benchmarks/error_vs_time.py measures
    4.1-4.6), with quadrature error O(h^6) on three points per interval, and no one-sided
    stencils or end-corrected weights for a minimiser to play against each other (a
    fourth-order finite-difference scheme tried first converged at order 3 on the saddle
    helix for that reason). Node values are the spline at the Greville abscissae (the
    control points' averaged knots: equally spaced inside, closer at the two ends), where
    interpolation is well conditioned; init= values there become control points by a
    banded solve.

    The stretch term is sampled at the Gauss points too (`stretch_points="gauss"`). Its
    3(N-3) samples outnumber the 2N-2 free coordinates, so a stiff extensible rod locks
    (membrane locking): on the saddle helix at gamma = 1e-4 the energy is 1e-2, 1.1e-4 and
    1.5e-6 above the inextensible limit at 32, 64 and 128 nodes (fd2 at 64: 9.7e-4 below
    it). `stretch_points="constraints"` samples it instead at the N-1 midpoints between
    nodes, where an inextensible rod has Lam = 1: no locking (6e-8 at 32 nodes), but the
    bending terms' Lam (in kbar/Lam^2 and taubar/Lam) then varies unpenalised between the
    samples and the order at gamma = 0.1 drops to 1.5 (3.8e-6 at 64 nodes on the default
    scene); a rule with one point per knot interval and two Gauss points in the end
    intervals gave order 1.1. A consistent reduced stretch field (cubic interpolation of
    the N-1 samples) would double the Hessian's bandwidth. Newton's retraction
    (`Objective.retract`) keeps this stretch, the spline's own, where it is sampled.
    Every term is a density of the spline's values at one sample point, so the exact banded
    Hessian also follows from 8 point Hessians chained through the basis rows
    (`_spline_hessian.derivatives`: 0.2-0.6x the time of the 21 coloured products).

    Two Gauss points per interval (`quadrature_points=2`) still integrate (w'')^2, quadratic
    on an interval, exactly, and leave a quadrature error of O(h^4), the Ritz error's order
    (benchmarks/results/spline_gauss2.md): order 4.1-4.6 on the default scene and the saddle
    helix, but 6.9e-8 and 4.1e-8 at 64 nodes (from below; three points 2.4e-9 and 1.8e-9),
    for 1.2-1.3x less warm time (1.84x fd2's on the default scene, 1.27x on the saddle
    helix; three points 2.23x and 1.68x). Its 2(N-3) stretch samples still outnumber the
    N-1 an inextensible rod keeps, and it locks more: the stiff saddle rod is 3.1e-4 above
    the inextensible limit at 64 nodes (three points 1.1e-4) and takes 19-33 iterations at
    32 and 128 nodes (three points 10-19). On benchmarks/stability.py's grid it converges on
    the same 43 of 45 rows but takes more iterations on 13 of them (841 in all against 705;
    cylinder kbar 10 and 50, taubar 0.4: 45 and 60 against 15 and 15), and on kbar 10 it
    lands 17 % lower (1.145e-3; three points 1.386e-3, fd2 1.385e-3). So three points stay
    the default. The stretch term alone at two points, the rest at three
    (results/spline_stretch_two_points.md), locks exactly as the two-point rule does (3.1e-4
    at 64 nodes), in the three-point rule's iterations: fewer stretch samples lock more, not
    less. A stretch projected onto polynomials on each knot interval (B-bar: a stretch field
    of its own per interval, eliminated there) keeps the band but does not cure the locking
    (results/spline_projected_stretch.md): onto linear functions (2 conditions per interval)
    it locks as the Gauss points do; onto constants (N - 3 conditions) Lam is free inside
    each interval, the order falls to 3.0 (6.5e-5 at 64 nodes; 2.0 with that Lam in the
    bending terms too) and the stiff saddle rod takes 145-200 iterations.
    """

    name: str = "spline"
    banded: bool = True
    min_nodes: int = 6
    degree: int = 3
    quadrature_points: int = 3  # per knot interval
    constraints_at_first_samples: bool = False  # Lam = 1 at the N-1 midpoints of the nodes
    # Where the stretch term is sampled: "gauss" (every quadrature point: order 4, locks on
    # stiff rods), "constraints" (the N-1 midpoints, where an inextensible rod has Lam = 1:
    # no locking, order 1.5) or "mixed" (one point per interval, two Gauss points in the
    # end intervals: order 1.1; kept for the measurement).
    stretch_points: str = "gauss"

    def __post_init__(self):
        # The point Hessians and the retraction's rows assume cubics (4 control points a point).
        if self.degree != 3:
            raise ValueError(f"degree must be 3 (cubic B-splines), got {self.degree!r}.")
        # One point per interval sees w'' (linear there) only at the midpoint: the k_g term then
        # has zero-energy modes.
        q = self.quadrature_points
        if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or q < 2:
            raise ValueError(f"quadrature_points must be an integer >= 2 (Gauss points per knot interval), "
                             f"got {q!r}.")
        _checks.one_of("stretch_points", self.stretch_points, ("gauss", "constraints", "mixed"))

    @property
    def stretch_at_constraints(self) -> bool:
        return self.stretch_points in ("constraints", "mixed")

    @property
    def bandwidth(self) -> int:
        """Hessian half-bandwidth in control points: a point sees degree + 1 of them."""
        return self.degree

    def nodes(self, length, n):
        """The Greville abscissae of the control points, where node values are reported."""
        return length * jnp.asarray(self._unit_nodes(n))

    def _unit_nodes(self, n):
        return _bspline.greville(n, self.degree)

    def _gauss(self, n):
        return _bspline.gauss_points(n, self.degree, self.quadrature_points)

    def _rows(self, n, points, derivatives):
        return _bspline.rows_at(n, self.degree, tuple(np.asarray(points)), derivatives)

    def sample_positions(self, length, n):
        t, _ = self._gauss(n)
        s = length * jnp.asarray(t)
        return s, s

    def samples(self, w, phi, length):
        n = w.shape[0]
        t, weights = self._gauss(n)
        rows, first = self._rows(n, t, 2)
        both = Samples(
            s=length * jnp.asarray(t),
            w=_apply_rows(rows[0], first, w),
            dw=_apply_rows(rows[1], first, w) / length,
            ddw=_apply_rows(rows[2], first, w) / length**2,
            phi=_apply_rows(rows[0], first, phi),
            dphi=_apply_rows(rows[1], first, phi) / length,
            weight=length * jnp.asarray(weights),
        )
        return both, both

    def values_at_nodes(self, unknowns, length):
        """The spline at the N nodes (Greville abscissae): (N, C) from control points (N, C)."""
        n = unknowns.shape[0]
        rows, first = self._rows(n, self._unit_nodes(n), 0)
        return _apply_rows(rows[0], first, unknowns)

    def start_tangent_weights(self, n):
        """(N,) weights whose sum with the unknowns is along the curve's tangent at s = 0:
        a clamped spline leaves its first control point towards the second."""
        return np.concatenate([[-1.0, 1.0], np.zeros(n - 2)])

    def unknowns_from_values(self, values, length):
        """Control points (N, C) of the spline through `values` (N, C) at the nodes: the
        normal equations B^T B c = B^T values, block tridiagonal (exact interpolation)."""
        del length
        n = values.shape[0]
        rows, first = self._rows(n, self._unit_nodes(n), 0)
        factor = _constant_factor(n, self.degree, tuple(self._unit_nodes(n)), (1.0,) * n, 0, False)
        rhs = _apply_rows_transposed(rows[0], first, values, n)
        return jax.vmap(factor.solve, in_axes=1, out_axes=1)(rhs)

    def node_derivatives(self, w, length):
        n = w.shape[0]
        rows, first = self._rows(n, self._unit_nodes(n), 2)
        return _apply_rows(rows[1], first, w) / length, _apply_rows(rows[2], first, w) / length**2

    def sample_geometry(self, surface, w, first, second):
        del w, second
        g = surface.geometry(first.w[:, 0], first.w[:, 1])
        return g, g

    def constraint_samples(self, w, phi, length):
        """Where inextensibility is imposed: the N-1 midpoints between nodes (N - 1
        conditions on the 2N - 2 free coordinates of the curve)."""
        n = w.shape[0]
        t, weight = self._constraint_rule(n)
        rows, first = self._rows(n, t, 1)
        no_phi = phi is None  # callers that need the stretch alone
        return Samples(s=length * jnp.asarray(t), w=_apply_rows(rows[0], first, w),
                       dw=_apply_rows(rows[1], first, w) / length, ddw=None,
                       phi=None if no_phi else _apply_rows(rows[0], first, phi),
                       dphi=None if no_phi else _apply_rows(rows[1], first, phi) / length,
                       weight=length * jnp.asarray(weight))

    def _constraint_rule(self, n):
        nodes = self._unit_nodes(n)
        if self.stretch_points == "mixed":
            x, wg = np.polynomial.legendre.leggauss(2)
            h = 1.0 / (n - 3)
            end = 0.5 * (x + 1.0) * h
            mids = (np.arange(1, n - 4) + 0.5) * h
            t = np.concatenate([end, mids, 1.0 - end[::-1]])
            wt = np.concatenate([0.5 * wg * h, np.full(n - 5, h), 0.5 * wg * h])
            return t, wt
        return 0.5 * (nodes[1:] + nodes[:-1]), np.diff(nodes)

    def constraint_bandwidth(self, n):
        """Half-bandwidth of J J^T, J the Jacobian of the stretch at the constraint points:
        two points couple when their supports of degree + 1 control points overlap."""
        return _constraint_bandwidth(n, self.degree)

    def constraint_geometry(self, surface, w, points):
        del w
        return surface.geometry(points.w[:, 0], points.w[:, 1])

    def constraint_count(self, n):
        return n - 1

    def integrate_rate(self, rate, length, n):
        """Control points of phi (phi(0) = 0) whose derivative fits `rate` at the
        quadrature points in the quadrature's least-squares sense (banded normal equations)."""
        t, weights = self._gauss(n)
        rows, first = self._rows(n, t, 1)
        factor = _constant_factor(n, self.degree, tuple(t), tuple(weights), 1, True)
        pin = jnp.ones(n).at[0].set(0.0)
        rhs = _apply_rows_transposed(rows[1], first, jnp.asarray(weights) * rate * length, n) * pin
        return factor.solve(rhs)

    def constraint_to_nodes(self, values):
        """Midpoint values to the nodes by cubic Lagrange interpolation through the four
        nearest midpoints (for the reported stretch and axial stress)."""
        n = values.shape[0] + 1
        rows, first = _lagrange_rows(n, self.degree)
        return _apply_rows(rows, first, values)


DISCRETISATIONS = {"fd2": FiniteDifference(), "spline": Spline(), "chebyshev": Chebyshev()}
DEFAULT_DISCRETISATION = "fd2"


def get(discretisation):
    """The discretisation object for a name or an object."""
    return DISCRETISATIONS[discretisation] if isinstance(discretisation, str) else discretisation


def as_discretisation(value, argument: str = "discretisation"):
    """A discretisation object from an entry point's argument: a name ("fd2", "spline",
    "chebyshev") or an object (`ec.FiniteDifference()`, `ec.Spline()`, `ec.Chebyshev()`)."""
    if isinstance(value, (FiniteDifference, Spline, Chebyshev)):
        return value
    if not isinstance(value, str) or value not in DISCRETISATIONS:
        raise ValueError(f"{argument} must be one of {sorted(DISCRETISATIONS)} or an elasticurve.FiniteDifference, "
                         f"Spline or Chebyshev, got {value!r}.")
    return DISCRETISATIONS[value]


def node_positions(nodes: int, length: float = 1.0, discretisation: str = DEFAULT_DISCRETISATION):
    """Reference arc lengths s_i of the nodes: where user-supplied node values must sit."""
    from . import _checks

    _checks.one_of("discretisation", discretisation, DISCRETISATIONS)
    disc = get(discretisation)
    _checks.node_count("nodes", nodes, disc.min_nodes)
    return np.asarray(disc.nodes(float(_checks.positive("length", length)), nodes))


def resample(solution, nodes: int, discretisation: str = DEFAULT_DISCRETISATION):
    """A solution's nodes carried to another node count or discretisation: (u, v, phi)
    interpolated linearly in reference arc length onto `node_positions(nodes, L,
    discretisation)`, shape (nodes, 3). Used as `init=`, it starts a fine solve from a
    coarse one (coarse-to-fine), which can reach minima the fine solve misses from its own
    start (benchmarks/stability.py: the saddle rod with taubar = 10 at 128 nodes)."""
    s_old = np.asarray(solution.s)
    if s_old.ndim != 1:
        raise ValueError(f"solution must be one solve (s of shape (N,)), got s of shape {s_old.shape}.")
    s_new = node_positions(nodes, float(s_old[-1]), discretisation)
    columns = (np.asarray(solution.u), np.asarray(solution.v), np.asarray(solution.phi))
    return np.stack([np.interp(s_new, s_old, column) for column in columns], axis=1)


def node_unit_positions(discretisation, n):
    """(n,) NumPy: where the n nodes sit on a rod of unit length."""
    if isinstance(discretisation, Spline):
        return np.asarray(discretisation._unit_nodes(n))
    if isinstance(discretisation, Chebyshev):
        return _chebyshev_unit_nodes(n)
    return np.linspace(0.0, 1.0, n)


def node_weights(discretisation, n):
    """(n,) the share of the rod's unit length that each node stands for, (p_{i+1} - p_{i-1}) / 2
    at the nodes' unit positions p (half a spacing at the ends): a lumped mass, the same
    continuous measure at every node count."""
    gaps = np.diff(node_unit_positions(discretisation, n))
    return 0.5 * (np.concatenate([gaps, [0.0]]) + np.concatenate([[0.0], gaps]))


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


@functools.lru_cache(maxsize=None)
def _gauss_legendre_unit(m):
    x, w = np.polynomial.legendre.leggauss(m)
    return 0.5 * (x + 1.0), 0.5 * w


def _barycentric_matrix(nodes, weights, points):
    """Rows: Lagrange interpolation from `nodes` to `points` (barycentric form)."""
    diff = points[:, None] - nodes[None, :]
    exact = np.isclose(diff, 0.0, atol=1e-15)
    diff = np.where(exact, 1.0, diff)
    terms = weights[None, :] / diff
    matrix = terms / terms.sum(axis=1, keepdims=True)
    rows = exact.any(axis=1)
    matrix[rows] = exact[rows].astype(float)
    return matrix


@functools.lru_cache(maxsize=None)
def _gauss_to_chebyshev_nodes(m):
    """(m + 1, m): Lagrange interpolation from the m Gauss-Legendre points of [0, 1] to the
    m + 1 points of `_chebyshev_unit_nodes`."""
    points, _ = _gauss_legendre_unit(m)
    x = 2.0 * points - 1.0  # on [-1, 1], where the products below stay in range
    weights = 1.0 / np.prod(np.where(np.eye(m, dtype=bool), 1.0, x[:, None] - x[None, :]), axis=1)
    return _barycentric_matrix(points, weights / np.max(np.abs(weights)), _chebyshev_unit_nodes(m + 1))


@functools.lru_cache(maxsize=None)
def _chebyshev_to_points(n, points_key):
    """Interpolation, first- and second-derivative matrices from the N Chebyshev nodes to
    the given points on [0, 1] (points passed as a tuple key for caching)."""
    points = np.asarray(points_key)
    nodes = _chebyshev_unit_nodes(n)
    weights = (-1.0) ** np.arange(n)
    weights[0] *= 0.5
    weights[-1] *= 0.5
    interp = _barycentric_matrix(nodes, weights, points)
    diff = _chebyshev_unit_matrix(n)
    return interp, interp @ diff, interp @ diff @ diff
