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

from . import _checks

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


class Surface(eqx.Module):
    """A parametrised surface X(u, v).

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
        umbilic: declare that every point is umbilic (b = H a: spheres and planes), so the
            solver takes k_N = H and tau_g = 0 without computing them.
    """

    position_fn: Callable = eqx.field(static=True)
    params: dict
    name: str = eqx.field(static=True)
    domain: tuple = eqx.field(static=True)
    period: tuple = eqx.field(static=True)
    closed_form: Callable | None = eqx.field(static=True)
    umbilic: bool = eqx.field(static=True)  # b = H a everywhere: k_N = H, tau_g = 0

    def __init__(self, position, params=None, *, name="surface", domain=None, period=None,
                 closed_form=None, umbilic=False):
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
        if not isinstance(umbilic, bool):
            raise ValueError(f"umbilic must be True or False, got {umbilic!r}.")
        self.umbilic = umbilic
        _check_output_shape(self)

    def general(self) -> "Surface":
        """The same surface on the general autodiff path (no closed-form geometry)."""
        if self.closed_form is None and not self.umbilic:
            return self
        return Surface(self.position_fn, self.params, name=self.name, domain=self.domain,
                       period=self.period, closed_form=None, umbilic=False)

    def position(self, u, v):
        """X(u, v) for scalar u, v: shape (3,)."""
        return self.position_fn(u, v, **self.params)

    def positions(self, u, v):
        """X at arrays u, v of one shape (...): shape (..., 3)."""
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))
        flat = jax.vmap(self.position)(u.reshape(-1), v.reshape(-1))
        return flat.reshape(u.shape + (3,))

    def geometry(self, u, v) -> SurfaceGeometry:
        """Geometry at arrays u, v (any one shape): closed form if the surface has one."""
        if self.closed_form is not None:
            u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))
            return self.closed_form(u, v, **self.params)
        return self.autodiff_geometry(u, v)

    def first_form(self, u, v):
        """(a_uu, a_uv, a_vv) at arrays u, v: the metric alone, from first derivatives of X
        (or the closed form), for callers that need no curvature."""
        if self.closed_form is not None:
            g = self.geometry(u, v)
            return g.a_uu, g.a_uv, g.a_vv
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))

        def tangents(uu, vv):
            return jax.jacfwd(lambda w: self.position_fn(w[0], w[1], **self.params))(jnp.stack([uu, vv]))

        jacobian = jax.vmap(tangents)(u.reshape(-1), v.reshape(-1))
        x_u, x_v = jacobian[..., 0], jacobian[..., 1]
        return tuple(a.reshape(u.shape) for a in (_dot(x_u, x_u), _dot(x_u, x_v), _dot(x_v, x_v)))

    def autodiff_geometry(self, u, v) -> SurfaceGeometry:
        """Geometry at arrays u, v by forward-mode autodiff of X (the general path)."""
        u, v = jnp.broadcast_arrays(jnp.asarray(u, dtype=float), jnp.asarray(v, dtype=float))

        def x_of(w):
            return self.position_fn(w[0], w[1], **self.params)

        def jacobian_and_aux(w):
            jacobian = jax.jacfwd(x_of)(w)
            return jacobian, (x_of(w), jacobian)

        def derivatives(uu, vv):
            # One nested forward pass, tangents batched: X, dX (3, 2) and d2X (3, 2, 2).
            hessian, (x, jacobian) = jax.jacfwd(jacobian_and_aux, has_aux=True)(jnp.stack([uu, vv]))
            return x, jacobian, hessian

        x, d1, d2 = jax.vmap(derivatives)(u.reshape(-1), v.reshape(-1))
        shape = u.shape + (3,)
        return geometry_from_derivatives(
            x.reshape(shape), d1[..., 0].reshape(shape), d1[..., 1].reshape(shape),
            d2[..., 0, 0].reshape(shape), d2[..., 0, 1].reshape(shape), d2[..., 1, 1].reshape(shape),
        )

    def in_domain(self, u, v) -> bool:
        """True when (u, v) lies inside the declared open domain (Python floats)."""
        (u_lo, u_hi), (v_lo, v_hi) = self.domain
        return u_lo < u < u_hi and v_lo < v < v_hi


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


def _check_output_shape(surface: Surface) -> None:
    """X must map two real scalars to a real vector of shape (3,); checked without compiling."""
    scalar = jax.ShapeDtypeStruct((), jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    try:
        out = jax.eval_shape(surface.position, scalar, scalar)
    except Exception as error:  # the user's function failed to trace: say so plainly
        raise ValueError(
            f"position of surface {surface.name!r} failed on scalar (u, v): {error}"
        ) from error
    if not hasattr(out, "shape") or out.shape != (3,):
        got = getattr(out, "shape", type(out).__name__)
        raise ValueError(
            f"position of surface {surface.name!r} must return an array of shape (3,), got {got}."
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
    geometry = _geometry_at(surface, u_f, v_f)
    derivatives = [geometry.x_u, geometry.x_v, geometry.second_form, geometry.christoffel]
    if not all(bool(np.all(np.isfinite(np.asarray(a)))) for a in derivatives[:2]):
        raise ValueError(
            f"surface {surface.name!r} has non-finite derivatives at {name} ({u_f}, {v_f}); "
            "its position function must be twice differentiable there."
        )
    if bool(geometry.degenerate):
        raise ValueError(
            f"{name} ({u_f}, {v_f}) is a singular point of surface {surface.name!r}: "
            "X_u x X_v = 0 there, so the normal is undefined. Move the point off it."
        )
    if not all(bool(np.all(np.isfinite(np.asarray(a)))) for a in derivatives[2:]):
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
_geometry_at = jax.jit(lambda surface, u, v: surface.geometry(u, v))
