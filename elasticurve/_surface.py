"""A rigid surface X(u, v) and its local geometry.

`Surface` wraps a JAX function `X(u, v, **params) -> shape (3,)`. Its geometry at a point
(tangents, unit normal, first and second fundamental forms, Christoffel symbols, mean and
Gaussian curvature) comes from forward-mode autodiff of X, unless the surface carries a
closed form for it. All geometry functions take scalar `u, v`; use `jax.vmap` for arrays.

Conventions (fixed for the whole project):
  * the unit normal is N = X_u x X_v / |X_u x X_v|, so (e_u, e_v, N) is right-handed;
  * b_ab = X_ab . N, so a curve bending towards N has positive normal curvature;
  * christoffel[c, a, b] = Gamma^c_ab, with X_ab = Gamma^c_ab X_c + b_ab N;
  * H = tr(a^-1 b) / 2 and K = det(b) / det(a) (eqs.60-61).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _compilation

# |X_u x X_v|^2 below this (relative to max(|X_u|, |X_v|)^4) counts as a singular point of the
# parametrisation: the normal is undefined there.
DEGENERATE_AREA = 1e-24


class SurfaceGeometry(NamedTuple):
    """Local geometry of the surface at points of any batch shape `...`.

    Fundamental forms and Christoffel symbols are stored by component, so that all the
    algebra downstream is elementwise (it fuses into a few loops and compiles fast).
    """

    position: jax.Array  # (..., 3) X
    x_u: jax.Array  # (..., 3) X_u
    x_v: jax.Array  # (..., 3) X_v
    normal: jax.Array  # (..., 3) unit normal N
    a_uu: jax.Array  # (...) first fundamental form a_ab
    a_uv: jax.Array
    a_vv: jax.Array
    b_uu: jax.Array  # (...) second fundamental form b_ab = X_ab . N
    b_uv: jax.Array
    b_vv: jax.Array
    gamma_u_uu: jax.Array  # (...) Christoffel symbols Gamma^c_ab, named gamma_c_ab
    gamma_u_uv: jax.Array
    gamma_u_vv: jax.Array
    gamma_v_uu: jax.Array
    gamma_v_uv: jax.Array
    gamma_v_vv: jax.Array
    area_element: jax.Array  # (...) sqrt(det a)
    mean_curvature: jax.Array  # (...) H
    gaussian_curvature: jax.Array  # (...) K
    degenerate: jax.Array  # (...) bool: the parametrisation is singular here

    @property
    def metric(self):
        """a_ab as (..., 2, 2) matrices."""
        return _matrix(self.a_uu, self.a_uv, self.a_vv)

    @property
    def second_form(self):
        """b_ab as (..., 2, 2) matrices."""
        return _matrix(self.b_uu, self.b_uv, self.b_vv)

    @property
    def christoffel(self):
        """Gamma^c_ab as (..., 2, 2, 2) arrays, first index up."""
        up_u = _matrix(self.gamma_u_uu, self.gamma_u_uv, self.gamma_u_vv)
        up_v = _matrix(self.gamma_v_uu, self.gamma_v_uv, self.gamma_v_vv)
        return jnp.stack([up_u, up_v], axis=-3)


def _matrix(xx, xy, yy):
    return jnp.stack([jnp.stack([xx, xy], -1), jnp.stack([xy, yy], -1)], -2)


def _dot(p, q):
    return jnp.sum(p * q, axis=-1)


def _apply(matrices, vectors):
    """matrices (..., 3, 3) applied to vectors (..., 3)."""
    return jnp.einsum("...ij,...j->...i", matrices, vectors)


def value_and_two_derivatives(fn, w):
    """(fn(w), its Jacobian (out, in), its second derivatives (out, in, in)) of a small map
    of a vector w: one nested forward pass, tangents batched, fn traced once (the surface's
    autodiff geometry, and the transition maps the chart code carries derivatives through)."""
    def value_twice(q):
        value = fn(q)
        return value, value

    def jacobian_and_aux(q):
        jacobian, value = jax.jacfwd(value_twice, has_aux=True)(q)
        return jacobian, (value, jacobian)

    second, (value, jacobian) = jax.jacfwd(jacobian_and_aux, has_aux=True)(w)
    return value, jacobian, second


def geometry_from_derivatives(position, x_u, x_v, x_uu, x_uv, x_vv) -> SurfaceGeometry:
    """Fundamental forms, Christoffel symbols, H and K from X and its derivatives (..., 3)."""
    a_uu, a_uv, a_vv = _dot(x_u, x_u), _dot(x_u, x_v), _dot(x_v, x_v)
    cross = jnp.cross(x_u, x_v)
    det_a = a_uu * a_vv - a_uv**2
    area_sq = _dot(cross, cross)
    # Relative to the larger tangent: catches both X_u || X_v and a vanishing tangent (a pole).
    scale_sq = jnp.maximum(a_uu, a_vv) ** 2
    degenerate = ~(area_sq > DEGENERATE_AREA * scale_sq) | ~jnp.isfinite(area_sq)
    # Double-where: keep NaN out of the value and out of its gradient at singular points.
    safe_area_sq = jnp.where(degenerate, 1.0, area_sq)
    safe_det = jnp.where(degenerate, 1.0, det_a)
    area = jnp.sqrt(safe_area_sq)
    normal = cross / area[..., None]
    b_uu, b_uv, b_vv = _dot(x_uu, normal), _dot(x_uv, normal), _dot(x_vv, normal)
    # Gamma^c_ab = a^cd (X_ab . X_d), with a^-1 = [[a_vv, -a_uv], [-a_uv, a_uu]] / det a.
    def raise_index(ab):
        lower_u, lower_v = _dot(ab, x_u), _dot(ab, x_v)
        return ((a_vv * lower_u - a_uv * lower_v) / safe_det,
                (a_uu * lower_v - a_uv * lower_u) / safe_det)

    gamma_u_uu, gamma_v_uu = raise_index(x_uu)
    gamma_u_uv, gamma_v_uv = raise_index(x_uv)
    gamma_u_vv, gamma_v_vv = raise_index(x_vv)
    mean_curvature = 0.5 * (a_vv * b_uu - 2.0 * a_uv * b_uv + a_uu * b_vv) / safe_det
    gaussian_curvature = (b_uu * b_vv - b_uv**2) / safe_det
    return SurfaceGeometry(
        position=position, x_u=x_u, x_v=x_v, normal=normal,
        a_uu=a_uu, a_uv=a_uv, a_vv=a_vv, b_uu=b_uu, b_uv=b_uv, b_vv=b_vv,
        gamma_u_uu=gamma_u_uu, gamma_u_uv=gamma_u_uv, gamma_u_vv=gamma_u_vv,
        gamma_v_uu=gamma_v_uu, gamma_v_uv=gamma_v_uv, gamma_v_vv=gamma_v_vv,
        area_element=area, mean_curvature=mean_curvature, gaussian_curvature=gaussian_curvature,
        degenerate=degenerate,
    )


def at_points(fn, u, v, params, own_ndim):
    """fn(u, v, **params) of scalar u, v, vmapped over arrays u, v of one shape (...); its
    outputs get the leading shape (...). Each parameter is of its own shape (its rank in
    `own_ndim`) or per point (shape (...) + its own, as `Surface._params_at` gives them)."""
    batched = {key: jnp.ndim(value) > own_ndim[key] for key, value in params.items()}
    flat = {key: value.reshape((-1,) + jnp.shape(value)[u.ndim:]) if batched[key] else value
            for key, value in params.items()}
    axes = {key: 0 if batched[key] else None for key in params}
    out = jax.vmap(lambda a, b, p: fn(a, b, **p), in_axes=(0, 0, axes))(u.reshape(-1), v.reshape(-1), flat)
    return jax.tree_util.tree_map(lambda x: x.reshape(u.shape + x.shape[1:]), out)


def slice_geometry(g: SurfaceGeometry, index) -> SurfaceGeometry:
    """The geometry at a subset of points (index applies to the leading axis)."""
    return SurfaceGeometry(*(field[index] for field in g))


def midpoint_geometry(g: SurfaceGeometry) -> SurfaceGeometry:
    """Geometry between consecutive points of a curve, from the average of the fundamental
    forms at the two ends (second order in the spacing). H, K and the area element are
    recomputed from the averaged forms, so the H and K identities of the Darboux frame hold
    to rounding with respect to them."""
    degenerate_ends = g.degenerate[1:] | g.degenerate[:-1]
    avg = SurfaceGeometry(*(0.5 * (field[1:] + field[:-1]) for field in g._replace(degenerate=g.a_uu)))
    det_a = avg.a_uu * avg.a_vv - avg.a_uv**2
    degenerate = degenerate_ends | ~(det_a > 0)
    safe_det = jnp.where(degenerate, 1.0, det_a)
    return avg._replace(
        area_element=jnp.sqrt(safe_det),
        mean_curvature=0.5 * (avg.a_vv * avg.b_uu - 2.0 * avg.a_uv * avg.b_uv + avg.a_uu * avg.b_vv) / safe_det,
        gaussian_curvature=(avg.b_uu * avg.b_vv - avg.b_uv**2) / safe_det,
        degenerate=degenerate,
    )


class Chart(eqx.Module):
    """A further chart of a surface: another parametrisation X_k(u, v) of (part of) the
    same surface, with the surface's parameters. Two kinds:

    * linear: `Chart(matrix=A)` with `A(**params) -> (3, 3)` an invertible linear map of
      space that maps the surface onto itself; X_k = A X_0, its inverse is the primary
      chart's inverse after A^-1, and its geometry comes from the primary's derivatives
      (with `rotation=True`, A orthogonal with det +1, the fundamental forms are the
      primary's and only the vectors turn). One evaluation of X_0 serves every chart.
      With `params(**params) -> dict`, the chart is A times the primary parametrisation of
      other parameters: X_k(u, v) = A X_0(u, v; params(p)) (the ellipsoid's x-polar chart
      is the cyclic rotation of its z-polar chart with the semi-axes cycled); then the
      primary's inverse, closed form and first form receive parameters of the points'
      shape (each point's chart's), so write them elementwise, and X_0 itself is vmapped.
    * general: `Chart(position, inverse)`: `X_k(u, v, **params) -> (3,)` and
      `inverse(x, y, z, **params) -> (u, v)`, the chart's coordinates of a point of the
      surface (arrays of any one shape), finite with finite derivatives everywhere, its
      own singular points included (guard `atan2(0, 0)` and `sqrt(0)` with the
      double-where pattern): every chart is evaluated at every point and the unwanted
      ones selected away. `closed_form` optionally gives its geometry.

    A chart must give the normal X_u x X_v the same side as the primary chart (so phi
    and k_g keep their meaning), and its u-domain must be finite (chart indices are
    encoded in u); domain and period default to the primary's for linear charts.

    `curves_only=True`: a chart for whole spline and Chebyshev curves alone
    (`_atlas.curve_chart`), which nodes, the starting shots and the tether loop never take
    one by one (`Surface.best_charts`). It must come after the charts without it. A
    sphere rod from near one pole to near the other polar chart's needs a third chart to
    lie in one regular chart (benchmarks/README.md, issue 15); fd2 does not, and keeps its
    charts.
    """

    position_fn: Callable | None = eqx.field(static=True)
    inverse_fn: Callable | None = eqx.field(static=True)
    domain: tuple | None = eqx.field(static=True)
    period: tuple | None = eqx.field(static=True)
    closed_form: Callable | None = eqx.field(static=True)
    matrix_fn: Callable | None = eqx.field(static=True)
    rotation: bool = eqx.field(static=True)
    params_fn: Callable | None = eqx.field(static=True, default=None)
    curves_only: bool = eqx.field(static=True, default=False)

    def __init__(self, position=None, inverse=None, *, matrix=None, rotation=False, params=None, domain=None,
                 period=None, closed_form=None, curves_only=False):
        if matrix is None and not (callable(position) and callable(inverse)):
            raise ValueError("a Chart needs matrix(**params) -> (3, 3), or callables "
                             "position(u, v, **params) and inverse(x, y, z, **params).")
        if matrix is not None and not callable(matrix):
            raise ValueError(f"matrix must be a callable matrix(**params) -> (3, 3), got {matrix!r}.")
        if params is not None and (matrix is None or not callable(params)):
            raise ValueError("params of a Chart must be a callable params(**params) -> dict of the primary "
                             f"chart's parameters, and needs matrix=; got params={params!r}, matrix={matrix!r}.")
        self.position_fn = position
        self.inverse_fn = inverse
        self.matrix_fn = matrix
        self.rotation = bool(rotation)
        self.params_fn = params
        self.domain = None if domain is None and matrix is not None else _normalise_domain(domain)
        self.period = None if period is None and matrix is not None else _normalise_period(period)
        self.closed_form = closed_form
        if not isinstance(curves_only, bool):
            raise ValueError(f"curves_only must be True or False, got {curves_only!r}.")
        self.curves_only = curves_only


# A node's chart index is carried in its u coordinate: chart k stores u + k * offset, with
# offset = CHART_SPACING * (the largest |u| bound of any chart), so rounding u / offset
# recovers k while Newton steps stay far smaller than the spacing.
CHART_SPACING = 4.0
# A point stays in the surface's own chart 0 while that chart's quality there (see
# `Surface.chart_quality`) is at least this; below it, the chart of best quality is used.
# For the sphere's polar chart the quality is 2 sin(t) / (1 + sin(t)^2): 0.5 at 15.5
# degrees from a pole.
KEEP_PRIMARY_QUALITY = 0.5


class Surface(eqx.Module):
    """A parametrised surface X(u, v), optionally with an atlas of further charts.

    Args:
        position: JAX function `X(u, v, **params)` returning an array of shape (3,).
        params: surface parameters (e.g. a radius) passed to `position` as keywords; they
            are traced, so sweeping or differentiating them does not recompile.
        name: a label for printing and plots.
        domain: `((u_min, u_max), (v_min, v_max))`, the open box where the
            parametrisation is regular; `None` bounds mean unbounded.
        period: `(period_u, period_v)`; `None` for a non-periodic coordinate.
        closed_form: optional `geometry(u, v, **params) -> SurfaceGeometry` that replaces
            the autodiff path (the built-ins test theirs against autodiff).
        first_form: optional `first_form(u, v, **params) -> (a_uu, a_uv, a_vv)`, the metric
            alone in closed form, for callers that need no curvature (the retraction, the
            chart qualities); without it the metric comes from `closed_form` or autodiff.
        umbilic: declare that every point is umbilic (b = H a: spheres and planes), so the
            solver takes k_N = H and tau_g = 0 without computing them. Rotating a rod about
            its tether is then a symmetry, and the spline and Chebyshev hold the tether
            heading (`Objective.holds_heading`), where they would otherwise slide along it.
        inverse: with `charts`: `inverse(x, y, z, **params) -> (u, v)`, the coordinates of
            a point in this (the primary) chart; the same contract as `Chart.inverse`.
        charts: further `Chart`s. Then each node of a curve (fd2) lives in its own chart:
            the primary chart while its quality there is at least KEEP_PRIMARY_QUALITY,
            else the chart of best quality, so no node sits near a chart's singular point.
            Internally chart k's u is stored as u + k * chart_offset; the tether, the
            heading, `init=` and every reported u, v are in the primary chart.
    """

    position_fn: Callable = eqx.field(static=True)
    params: dict
    name: str = eqx.field(static=True)
    domain: tuple = eqx.field(static=True)
    period: tuple = eqx.field(static=True)
    closed_form: Callable | None = eqx.field(static=True)
    umbilic: bool = eqx.field(static=True)  # b = H a everywhere: k_N = H, tau_g = 0
    inverse_fn: Callable | None = eqx.field(static=True, default=None)
    charts: tuple = eqx.field(static=True, default=())
    first_form_fn: Callable | None = eqx.field(static=True, default=None)

    def __init__(self, position, params=None, *, name="surface", domain=None, period=None,
                 closed_form=None, first_form=None, umbilic=False, inverse=None, charts=()):
        if not callable(position):
            raise ValueError(f"position must be a callable X(u, v) -> shape (3,), got {position!r}.")
        params = {} if params is None else dict(params)
        checked = {}
        for key, value in params.items():
            checked[key] = _checks.as_real_array(f"surface parameter {key!r}", value)
            if _checks.is_concrete(checked[key]):
                checked[key] = jnp.asarray(checked[key], dtype=float)
        self.position_fn = position
        self.params = checked
        self.name = str(name)
        self.domain = _normalise_domain(domain)
        self.period = _normalise_period(period)
        self.closed_form = closed_form
        if first_form is not None and not callable(first_form):
            raise ValueError(f"first_form must be a callable first_form(u, v, **params) -> (a_uu, a_uv, a_vv), "
                             f"got {first_form!r}.")
        self.first_form_fn = first_form
        if not isinstance(umbilic, bool):
            raise ValueError(f"umbilic must be True or False, got {umbilic!r}.")
        self.umbilic = umbilic
        charts = tuple(charts or ())
        for i, chart in enumerate(charts):
            if not isinstance(chart, Chart):
                raise ValueError(f"charts[{i}] must be an elasticurve Chart, got {type(chart).__name__}.")
        charts = tuple(
            Chart(c.position_fn, c.inverse_fn, matrix=c.matrix_fn, rotation=c.rotation, params=c.params_fn,
                  domain=self.domain if c.domain is None else c.domain,
                  period=self.period if c.period is None else c.period, closed_form=c.closed_form,
                  curves_only=c.curves_only)
            if c.domain is None or c.period is None else c for c in charts)
        for i in range(1, len(charts)):
            if charts[i - 1].curves_only and not charts[i].curves_only:
                raise ValueError(f"charts[{i}] of surface {self.name!r} must have curves_only=True: charts for "
                                 "whole curves alone come after the others.")
        if charts:
            if not callable(inverse):
                raise ValueError("a Surface with charts needs inverse(x, y, z, **params) -> (u, v) "
                                 "for its own (primary) chart.")
            for i, dom in enumerate([self.domain] + [c.domain for c in charts]):
                if not all(math.isfinite(b) for b in dom[0]):
                    raise ValueError(f"chart {i} of surface {self.name!r} needs a finite u-domain "
                                     f"(chart indices are encoded in u), got u in {dom[0]}.")
        self.inverse_fn = inverse
        self.charts = charts
        _check_output_shape(self)
        for i, chart in enumerate(charts):
            if chart.position_fn is not None:
                _check_output_shape(self, chart.position_fn, f"chart {i + 1} of ")
            if chart.params_fn is not None:
                _check_mapped_params(self, chart.params_fn, i + 1)

    # --- the atlas -----------------------------------------------------------------------

    @property
    def atlas(self) -> bool:
        """True when the surface has further charts (static)."""
        return bool(self.charts)

    @property
    def chart_count(self) -> int:
        return 1 + len(self.charts)

    @property
    def node_chart_count(self) -> int:
        """The charts a point may take on its own (`best_charts`): all but the ones for whole
        curves alone (`Chart(curves_only=True)`), which come last (static)."""
        return 1 + sum(not c.curves_only for c in self.charts)

    @property
    def chart_offset(self) -> float:
        """Spacing of the encoded charts in u (static)."""
        bounds = [abs(b) for dom in [self.domain] + [c.domain for c in self.charts] for b in dom[0]]
        return CHART_SPACING * max(bounds + [1.0])

    def _chart(self, k):
        """(position_fn, inverse_fn, closed_form, period) of chart k (0 is the primary)."""
        if k == 0:
            return self.position_fn, self.inverse_fn, self.closed_form, self.period
        c = self.charts[k - 1]
        if c.matrix_fn is not None:
            def mapped(params):
                return params if c.params_fn is None else dict(c.params_fn(**params))

            def position(u, v, **params):
                return c.matrix_fn(**params) @ self.position_fn(u, v, **mapped(params))

            def inverse(x, y, z, **params):
                back = c.matrix_fn(**params).T if c.rotation else _inverse_3x3(c.matrix_fn(**params))
                xyz = jnp.einsum("ij,...j->...i", back, jnp.stack([x, y, z], axis=-1))
                return self.inverse_fn(xyz[..., 0], xyz[..., 1], xyz[..., 2], **mapped(params))

            return position, inverse, None, c.period
        return c.position_fn, c.inverse_fn, c.closed_form, c.period

    def _chart_params(self, k):
        """The primary's parameters that chart k (static) evaluates X_0 with: the surface's
        own, or a linear chart's mapped ones."""
        c = self.charts[k - 1] if k > 0 else None
        if c is None or c.params_fn is None:
            return self.params
        return dict(c.params_fn(**self.params))

    def _params_at(self, k):
        """For a linear atlas: the primary's parameters at points of chart index k (...),
        each of shape k.shape + its own, or the surface's own when no chart maps them."""
        if not any(c.params_fn is not None for c in self.charts):
            return self.params
        per_chart = [self._chart_params(j) for j in range(self.chart_count)]
        out = {}
        for key, own in self.params.items():
            value = jnp.broadcast_to(own, k.shape + jnp.shape(own))
            for j in range(1, self.chart_count):
                pick = (k == j).reshape(k.shape + (1,) * jnp.ndim(own))
                value = jnp.where(pick, per_chart[j][key], value)
            out[key] = value
        return out

    @property
    def linear_atlas(self) -> bool:
        """Every further chart is a linear image A_k X_0 of the primary (static)."""
        return self.atlas and all(c.matrix_fn is not None for c in self.charts)

    @property
    def rotation_atlas(self) -> bool:
        return self.linear_atlas and all(c.rotation for c in self.charts)

    def _matrices(self, k, inverse=False):
        """A_k (or A_k^-1) per point, (..., 3, 3), chart 0 the identity."""
        mats = [jnp.eye(3)] + [c.matrix_fn(**self.params) for c in self.charts]
        if inverse:  # a rotation's inverse is its transpose
            mats = [mats[0]] + [m.T if c.rotation else _inverse_3x3(m)
                                for m, c in zip(mats[1:], self.charts, strict=True)]
        return jnp.take(jnp.stack(mats), k, axis=0)

    def decode(self, u, xp=jnp):
        """(chart index (int array), u in that chart) of encoded u. xp=np for host arrays
        (the offset and the chart count are static)."""
        u = xp.asarray(u, dtype=float)
        if not self.atlas:
            return xp.zeros(u.shape, xp.int32), u
        k = xp.clip(xp.round(u / self.chart_offset), 0, self.chart_count - 1)
        return k.astype(xp.int32), u - k * self.chart_offset

    def encode(self, k, u):
        """Encoded u of chart-k coordinate u."""
        return u + jnp.asarray(k, dtype=float) * self.chart_offset

    def _select(self, k, values):
        """values[k] elementwise (values: one pytree per chart, arrays of k's shape (...))."""
        out = values[0]
        for j in range(1, len(values)):
            pick = k == j
            out = jax.tree_util.tree_map(
                lambda a, b, pick=pick: jnp.where(pick.reshape(pick.shape + (1,) * (a.ndim - pick.ndim)), b, a),
                out, values[j])
        return out

    def _at_points(self, fn, u, v, params=None):
        """fn(u, v, **params) of scalar u, v at arrays u, v (`at_points`); `params` default
        to the surface's own."""
        own_ndim = {key: jnp.ndim(value) for key, value in self.params.items()}
        return at_points(fn, u, v, self.params if params is None else params, own_ndim)

    def _chart_positions(self, k, u, v, params=None):
        """X of chart k at arrays u, v (...): (..., 3); `params` as in `_at_points` (chart 0)."""
        return self._at_points(self._chart(k)[0], u, v, params)

    def inverse(self, k, xyz):
        """Chart-k coordinates (u, v) (not encoded) of points xyz (..., 3) of the surface."""
        inverse_fn = self._chart(k)[1]
        u, v = inverse_fn(xyz[..., 0], xyz[..., 1], xyz[..., 2], **self.params)
        return jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float)

    def _inverse_to(self, target, xyz):
        """Coordinates (u, v) of xyz (..., 3) in chart target (int array (...))."""
        if self.linear_atlas:
            back = jnp.einsum("...ij,...j->...i", self._matrices(target, inverse=True), xyz)
            u, v = self.inverse_fn(back[..., 0], back[..., 1], back[..., 2], **self._params_at(target))
            return jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float)
        return self._select(target, [self.inverse(j, xyz) for j in range(self.chart_count)])

    def chart_quality(self, k, u, v):
        """2 sqrt(det a) / (a_uu + a_vv) of chart k at its coordinates u, v: 1 where the
        chart is conformal, 0 at its singular points (scale-free)."""
        a_uu, a_uv, a_vv = self._chart_first_form(k, u, v)
        det = a_uu * a_vv - a_uv**2
        return 2.0 * jnp.sqrt(jnp.where(det > 0, det, 0.0)) / jnp.maximum(a_uu + a_vv, 1e-300)

    def chart_qualities(self, xyz, charts=None):
        """`chart_quality` of the first `charts` charts (default every one) at points xyz
        (..., 3): shape (charts, ...)."""
        charts = self.chart_count if charts is None else charts
        return jnp.stack([self.chart_quality(j, *self.inverse(j, xyz)) for j in range(charts)])

    def best_charts(self, xyz, quality=None):
        """The chart of each point xyz (..., 3): the primary chart while its quality is at
        least KEEP_PRIMARY_QUALITY, else the best of the charts a point may take on its own
        (`node_chart_count`; int array (...)). `quality` (node_chart_count, ...) replaces the
        points' own qualities (a curve passes each node's worst over its stencil)."""
        quality = self.chart_qualities(xyz, self.node_chart_count) if quality is None else quality
        best = jnp.argmax(quality, axis=0)
        return jnp.where(quality[0] >= KEEP_PRIMARY_QUALITY, 0, best).astype(jnp.int32)

    def to_chart(self, target, u, v, near_u=None, near_v=None, keep=True):
        """Encoded points (u, v) expressed in chart `target` (int array of u's shape),
        encoded. Points already in `target` are returned as they are (with `keep`; else
        they too go through the chart's inverse, which puts them in its canonical range,
        e.g. a polar angle u < 0 back into (0, pi)); periodic coordinates of the others are
        shifted by whole periods to lie nearest to (near_u, near_v) (encoded, in chart
        `target`) when given."""
        k, u_local = self.decode(u)
        xyz = self.positions(u, v)
        tu, tv = self._inverse_to(target, xyz)
        if near_u is not None:
            near = (self.decode(near_u)[1], near_v)
            periods = [self._chart(j)[3] for j in range(self.chart_count)]
            shifted = []
            for axis, value in enumerate((tu, tv)):
                per_chart = []
                for j in range(self.chart_count):
                    p = periods[j][axis]
                    per_chart.append(value if p is None else value + p * jnp.round((near[axis] - value) / p))
                same_period = all(q[axis] == periods[0][axis] for q in periods)
                shifted.append(per_chart[0] if same_period else self._select(target, per_chart))
            tu, tv = shifted
        if not keep:
            return self.encode(target, tu), tv
        same = k == target
        return jnp.where(same, u, self.encode(target, tu)), jnp.where(same, v, tv)

    def in_primary(self, u, v):
        """Encoded points (u, v) along a curve (N,) in the primary chart, plain, with v
        (and any periodic u) unwrapped along the curve."""
        u0, v0 = self.to_chart(jnp.zeros(jnp.shape(u), jnp.int32), u, v)
        out = []
        for axis, value in enumerate((u0, v0)):
            p = self.period[axis]
            out.append(value if p is None else jnp.unwrap(value, period=p))
        return out[0], out[1]

    def chart_coordinates(self, u, v, chart=1, source=0):
        """Public transition map: points (u, v) of chart `source` in chart `chart`'s plain
        coordinates (arrays of one shape)."""
        for name, value in (("chart", chart), ("source", source)):
            if not isinstance(value, (int, np.integer)) or not 0 <= value < self.chart_count:
                raise ValueError(f"{name} must be a chart index in [0, {self.chart_count}), got {value!r}.")
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))
        target = jnp.full(u.shape, chart, jnp.int32)
        cu, cv = self.to_chart(target, self.encode(source, u), v)
        return self.decode(cu)[1], cv

    # --- geometry ------------------------------------------------------------------------

    def general(self) -> "Surface":
        """The same surface on the general autodiff path (no closed-form geometry)."""
        if (self.closed_form is None and self.first_form_fn is None and not self.umbilic
                and all(c.closed_form is None for c in self.charts)):
            return self
        charts = tuple(Chart(c.position_fn, c.inverse_fn, matrix=c.matrix_fn, params=c.params_fn, domain=c.domain,
                             period=c.period) for c in self.charts)
        return Surface(self.position_fn, self.params, name=self.name, domain=self.domain,
                       period=self.period, closed_form=None, umbilic=False, inverse=self.inverse_fn,
                       charts=charts)

    def position(self, u, v):
        """X(u, v) for scalar u, v: shape (3,) (u encoded when the surface has charts)."""
        if not self.atlas:
            return self.position_fn(u, v, **self.params)
        k, u_local = self.decode(u)
        if self.linear_atlas:
            return self._matrices(k) @ self.position_fn(u_local, v, **self._params_at(k))
        return self._select(k, [self._chart(j)[0](u_local, v, **self.params) for j in range(self.chart_count)])

    def positions(self, u, v):
        """X at arrays u, v of one shape (...): shape (..., 3)."""
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))
        if not self.atlas:
            return self._chart_positions(0, u, v)
        k, u_local = self.decode(u)
        if self.linear_atlas:
            return _apply(self._matrices(k), self._chart_positions(0, u_local, v, self._params_at(k)))
        return self._select(k, [self._chart_positions(j, u_local, v) for j in range(self.chart_count)])

    def geometry(self, u, v) -> SurfaceGeometry:
        """Geometry at arrays u, v (any one shape): closed form if the surface has one."""
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))
        if not self.atlas:
            return self._primary_geometry(u, v)
        k, u_local = self.decode(u)
        if self.linear_atlas:  # X_k = A_k X_0 (mapped parameters): one evaluation per point
            return self._mapped_geometry(self._matrices(k), self.rotation_atlas, u_local, v, self._params_at(k))
        return self._select(k, [self._chart_geometry(j, u_local, v) for j in range(self.chart_count)])

    def _primary_geometry(self, u, v, params=None) -> SurfaceGeometry:
        """Geometry of the primary parametrisation X_0 (closed form if any); `params` as in
        `_at_points`."""
        if self.closed_form is not None:
            return self.closed_form(u, v, **(self.params if params is None else params))
        return geometry_from_derivatives(*self._derivatives(0, u, v, params))

    def _mapped_geometry(self, m, rotation, u, v, params) -> SurfaceGeometry:
        """Geometry of X = m X_0(u, v; params), m (3, 3) or per point (..., 3, 3)."""
        if rotation:  # m a rotation: the fundamental forms are X_0's, only the vectors turn
            g = self._primary_geometry(u, v, params)
            return g._replace(position=_apply(m, g.position), x_u=_apply(m, g.x_u), x_v=_apply(m, g.x_v),
                              normal=_apply(m, g.normal))
        # the derivatives of m X_0 are m times X_0's
        return geometry_from_derivatives(*(_apply(m, d) for d in self._derivatives(0, u, v, params)))

    def _chart_geometry(self, k, u, v) -> SurfaceGeometry:
        """Geometry of chart k (static) at its plain coordinates u, v."""
        if k == 0:
            return self._primary_geometry(u, v)
        c = self.charts[k - 1]
        if c.matrix_fn is not None:
            return self._mapped_geometry(c.matrix_fn(**self.params), c.rotation, u, v, self._chart_params(k))
        if c.closed_form is not None:
            return c.closed_form(u, v, **self.params)
        return self._autodiff_geometry(k, u, v)

    def first_form(self, u, v):
        """(a_uu, a_uv, a_vv) at arrays u, v: the metric alone, from first derivatives of X
        (or the closed form), for callers that need no curvature."""
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))
        if not self.atlas:
            return self._primary_first_form(u, v)
        k, u_local = self.decode(u)
        if self.rotation_atlas:
            return self._primary_first_form(u_local, v, self._params_at(k))
        if self.linear_atlas:
            return self._mapped_first_form(self._matrices(k), u_local, v, self._params_at(k))
        return self._select(k, [self._chart_first_form(j, u_local, v) for j in range(self.chart_count)])

    def _primary_first_form(self, u, v, params=None):
        """The metric of X_0: its own closed form, the closed geometry's, or autodiff."""
        if self.first_form_fn is not None:
            return self.first_form_fn(u, v, **(self.params if params is None else params))
        if self.closed_form is not None:
            g = self.closed_form(u, v, **(self.params if params is None else params))
            return g.a_uu, g.a_uv, g.a_vv
        return self._mapped_first_form(None, u, v, params)

    def _mapped_first_form(self, m, u, v, params=None):
        """The metric of m X_0(u, v; params) (m None: X_0's) from autodiff tangents."""
        x_u, x_v = self._tangents(0, u, v, params)
        if m is not None:
            x_u, x_v = _apply(m, x_u), _apply(m, x_v)
        return _dot(x_u, x_u), _dot(x_u, x_v), _dot(x_v, x_v)

    def _chart_first_form(self, k, u, v):
        """The metric of chart k (static) at its plain coordinates u, v."""
        if k == 0:
            return self._primary_first_form(u, v)
        c = self.charts[k - 1]
        if c.matrix_fn is not None and c.rotation:
            return self._primary_first_form(u, v, self._chart_params(k))
        if c.matrix_fn is not None:
            return self._mapped_first_form(c.matrix_fn(**self.params), u, v, self._chart_params(k))
        if c.closed_form is not None:
            g = c.closed_form(u, v, **self.params)
            return g.a_uu, g.a_uv, g.a_vv
        x_u, x_v = self._tangents(k, u, v)
        return _dot(x_u, x_u), _dot(x_u, x_v), _dot(x_v, x_v)

    def _tangents(self, k, u, v, params=None):
        """X_u, X_v of chart k by forward-mode autodiff, each (..., 3); `params` as in
        `_at_points`."""
        position_fn = self._chart(k)[0]

        def tangents(uu, vv, **p):
            return jax.jacfwd(lambda w: position_fn(w[0], w[1], **p))(jnp.stack([uu, vv]))

        jacobian = self._at_points(tangents, u, v, params)
        return jacobian[..., 0], jacobian[..., 1]

    def autodiff_geometry(self, u, v) -> SurfaceGeometry:
        """Geometry at arrays u, v by forward-mode autodiff of X (the general path)."""
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))
        if not self.atlas:
            return self._autodiff_geometry(0, u, v)
        k, u_local = self.decode(u)
        return self._select(k, [self._autodiff_geometry(j, u_local, v) for j in range(self.chart_count)])

    def _autodiff_geometry(self, k, u, v) -> SurfaceGeometry:
        return geometry_from_derivatives(*self._derivatives(k, u, v))

    def _derivatives(self, k, u, v, params=None):
        """X, X_u, X_v, X_uu, X_uv, X_vv of chart k by forward-mode autodiff, each (..., 3);
        `params` as in `_at_points`."""
        position_fn = self._chart(k)[0]

        def derivatives(uu, vv, **p):
            # X, dX (3, 2) and d2X (3, 2, 2).
            return value_and_two_derivatives(lambda w: position_fn(w[0], w[1], **p), jnp.stack([uu, vv]))

        x, d1, d2 = self._at_points(derivatives, u, v, params)
        return x, d1[..., 0], d1[..., 1], d2[..., 0, 0], d2[..., 0, 1], d2[..., 1, 1]

    def in_domain(self, u, v) -> bool:
        """True when (u, v) lies inside the declared open domain (Python floats)."""
        (u_lo, u_hi), (v_lo, v_hi) = self.domain
        return u_lo < u < u_hi and v_lo < v < v_hi


def _inverse_3x3(m):
    """The inverse of a 3 x 3 matrix by its adjugate: elementwise arithmetic that XLA fuses
    into the caller's kernel (jnp.linalg.inv is an LU factorisation, several kernels at
    every use; a chart's map is well conditioned, so the adjugate loses nothing)."""
    cofactor = jnp.cross(m[[1, 2, 0], :], m[[2, 0, 1], :])  # row i: m[i+1] x m[i+2]
    return cofactor.T / jnp.dot(m[0], cofactor[0])


def _normalise_domain(domain):
    if domain is None:
        return ((-math.inf, math.inf), (-math.inf, math.inf))
    try:
        u_range, v_range = domain
        (u_lo, u_hi) = (None, None) if u_range is None else u_range
        (v_lo, v_hi) = (None, None) if v_range is None else v_range
    except (TypeError, ValueError):
        raise ValueError(
            f"domain must be ((u_min, u_max), (v_min, v_max)), got {domain!r}."
        ) from None
    bounds = []
    for low, high, axis in ((u_lo, u_hi, "u"), (v_lo, v_hi, "v")):
        low = -math.inf if low is None else float(low)
        high = math.inf if high is None else float(high)
        if not low < high:
            raise ValueError(f"domain for {axis} must have min < max, got ({low}, {high}).")
        bounds.append((low, high))
    return tuple(bounds)


def _normalise_period(period):
    if period is None:
        return (None, None)
    try:
        p_u, p_v = period
    except (TypeError, ValueError):
        raise ValueError(f"period must be (period_u, period_v), got {period!r}.") from None
    out = []
    for p, axis in ((p_u, "u"), (p_v, "v")):
        if p is None:
            out.append(None)
            continue
        p = float(p)
        if not (math.isfinite(p) and p > 0):
            raise ValueError(f"period for {axis} must be positive and finite or None, got {p}.")
        out.append(p)
    return tuple(out)


def _check_mapped_params(surface: Surface, params_fn, k) -> None:
    """A linear chart's params(**params) must give the primary's parameters: the same names
    and shapes (checked without compiling)."""
    def mapped(params):
        return dict(params_fn(**params))
    try:
        out = jax.eval_shape(mapped, surface.params)
    except Exception as error:
        raise ValueError(f"params of chart {k} of surface {surface.name!r} failed on the surface's "
                         f"parameters: {error}") from error
    want = {key: jnp.shape(value) for key, value in surface.params.items()}
    got = {key: tuple(value.shape) for key, value in out.items()}
    if got != want:
        raise ValueError(f"params of chart {k} of surface {surface.name!r} must return the surface's "
                         f"parameters {want} (name: shape), got {got}.")


def _check_output_shape(surface: Surface, position=None, which="") -> None:
    """X must map two real scalars to a real vector of shape (3,); checked without compiling."""
    scalar = jax.ShapeDtypeStruct((), jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    fn = surface.position_fn if position is None else position

    def position(u, v):
        return fn(u, v, **surface.params)
    try:
        out = jax.eval_shape(position, scalar, scalar)
    except Exception as error:  # the user's function failed to trace: say so plainly
        raise ValueError(
            f"position of {which}surface {surface.name!r} failed on scalar (u, v): {error}"
        ) from error
    if not hasattr(out, "shape") or out.shape != (3,):
        got = getattr(out, "shape", type(out).__name__)
        raise ValueError(
            f"position of {which}surface {surface.name!r} must return an array of shape (3,), got {got}."
        )
    if jnp.issubdtype(out.dtype, jnp.complexfloating):
        raise ValueError(
            f"position of surface {surface.name!r} must return real values, got dtype {out.dtype}."
        )
    if not jnp.issubdtype(out.dtype, jnp.floating):
        raise ValueError(
            f"position of surface {surface.name!r} must return floating-point values, got dtype "
            f"{out.dtype} (integer outputs have no derivatives)."
        )


def check_regular_point(surface: Surface, u, v, *, name: str = "tether") -> None:
    """Evaluate the geometry at a concrete point and reject NaN or singular parametrisations."""
    if not (_checks.is_concrete(u) and _checks.is_concrete(v)):
        return
    for p in surface.params.values():
        if not _checks.is_concrete(p):
            return
    u_f, v_f = float(u), float(v)
    # Run now, also inside a caller's trace: the checks below read its values.
    geometry = jax.tree_util.tree_map(np.asarray, _compilation.run_now(_geometry_at, surface, u_f, v_f))
    first = [geometry.x_u, geometry.x_v]
    second = [geometry.b_uu, geometry.b_uv, geometry.b_vv, geometry.gamma_u_uu, geometry.gamma_u_uv,
              geometry.gamma_u_vv, geometry.gamma_v_uu, geometry.gamma_v_uv, geometry.gamma_v_vv]
    degenerate = bool(geometry.degenerate)
    if not all(bool(np.all(np.isfinite(a))) for a in first):
        raise ValueError(
            f"surface {surface.name!r} has non-finite derivatives at {name} ({u_f}, {v_f}); "
            "its position function must be twice differentiable there."
        )
    if degenerate:
        raise ValueError(
            f"{name} ({u_f}, {v_f}) is a singular point of surface {surface.name!r}: "
            "X_u x X_v = 0 there, so the normal is undefined. Move the point off it."
        )
    if not all(bool(np.all(np.isfinite(a))) for a in second):
        raise ValueError(
            f"surface {surface.name!r} has non-finite derivatives at {name} ({u_f}, {v_f}); "
            "its position function must be twice differentiable there."
        )
    if not surface.in_domain(u_f, v_f):
        raise ValueError(
            f"{name} ({u_f}, {v_f}) lies outside the domain of surface {surface.name!r}: "
            f"u in {surface.domain[0]}, v in {surface.domain[1]} (open intervals)."
        )


# Module-level jit so that checks on many scenes with the same surface compile once.
_geometry_at = _compilation.jit(lambda surface, u, v: surface.geometry(u, v))
