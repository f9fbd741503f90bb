"""Built-in surfaces with the paper's parametrisations (eqs.51, 53, 57, 58, 64).

Each constructor returns a `Surface` whose parameters (radius, neck radius, pitch...) are
traced values, so a sweep over them compiles once. Domains are the open boxes where the
parametrisation is regular; periods mark angular coordinates.

Every built-in but `revolution` carries its geometry in closed form (fundamental forms,
Christoffel symbols, H, K), which skips the nested autodiff of X: the energy's Hessian would
otherwise differentiate X four times. `closed_form=False` gives the general autodiff path,
and the tests check the two against each other. The closed surfaces (`sphere`, `ellipsoid`,
`revolution`) carry an atlas of two charts, so curves cross the poles (`_atlas`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from . import _checks
from ._surface import DEGENERATE_AREA, Chart, Surface, SurfaceGeometry, at_points, geometry_from_derivatives

TWO_PI = 2.0 * math.pi


def _plane(u, v):
    return jnp.stack([u, v, jnp.zeros_like(u)])


def _plane_geometry(u, v):
    zero, one = jnp.zeros_like(u), jnp.ones_like(u)
    return SurfaceGeometry(
        position=_vector(u, v, zero), x_u=_vector(one, zero, zero), x_v=_vector(zero, one, zero),
        normal=_vector(zero, zero, one), a_uu=one, a_uv=zero, a_vv=one, b_uu=zero, b_uv=zero,
        b_vv=zero, gamma_u_uu=zero, gamma_u_uv=zero, gamma_u_vv=zero, gamma_v_uu=zero,
        gamma_v_uv=zero, gamma_v_vv=zero, area_element=one, mean_curvature=zero,
        gaussian_curvature=zero, degenerate=jnp.zeros(u.shape, bool),
    )


def plane(closed_form: bool = True) -> Surface:
    """The plane X = (u, v, 0)."""
    return Surface(_plane, name="plane", closed_form=_plane_geometry if closed_form else None,
                   umbilic=closed_form)


def _vector(x, y, z):
    return jnp.stack([x, y, z], axis=-1)


def _sphere(u, v, radius):
    return radius * jnp.stack([jnp.sin(u) * jnp.cos(v), jnp.sin(u) * jnp.sin(v), jnp.cos(u)])


def _sphere_geometry(u, v, radius):
    su, cu, sv, cv = jnp.sin(u), jnp.cos(u), jnp.sin(v), jnp.cos(v)
    zero = jnp.zeros_like(u)
    degenerate = ~(su**2 > DEGENERATE_AREA)
    # X_u x X_v = R^2 sin(u) X/R: outward for sin u > 0, inward past a pole (as autodiff).
    side = jnp.where(su < 0, -1.0, 1.0)
    safe_su = jnp.where(degenerate, 1.0, su)
    radial = _vector(su * cv, su * sv, cu)
    return SurfaceGeometry(
        position=radius * radial,
        x_u=radius * _vector(cu * cv, cu * sv, -su), x_v=radius * _vector(-su * sv, su * cv, zero),
        normal=side[..., None] * radial, a_uu=radius**2 + zero, a_uv=zero, a_vv=(radius * su) ** 2,
        b_uu=-side * radius + zero, b_uv=zero, b_vv=-side * radius * su**2,
        gamma_u_uu=zero, gamma_u_uv=zero, gamma_u_vv=-su * cu, gamma_v_uu=zero,
        gamma_v_uv=cu / safe_su, gamma_v_vv=zero, area_element=radius**2 * jnp.abs(safe_su),
        mean_curvature=-side / radius + zero, gaussian_curvature=1.0 / radius**2 + zero,
        degenerate=degenerate,
    )


def _sphere_first_form(u, v, radius):
    zero = jnp.zeros_like(u)
    return radius**2 + zero, zero, (radius * jnp.sin(u)) ** 2


def _safe_hypot(x, y):
    """sqrt(x^2 + y^2) with a finite derivative at 0 (double-where)."""
    sq = x**2 + y**2
    zero = sq <= 0.0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def _safe_atan2(y, x):
    """atan2(y, x), 0 with a zero derivative at the origin (double-where)."""
    zero = (x == 0.0) & (y == 0.0)
    return jnp.where(zero, 0.0, jnp.arctan2(jnp.where(zero, 0.0, y), jnp.where(zero, 1.0, x)))


def _polar_angles(x, y, z):
    """(polar angle from +z, azimuth) of points (x, y, z) (any scale)."""
    return _safe_atan2(_safe_hypot(x, y), z), _safe_atan2(y, x)


def _sphere_inverse(x, y, z, radius):
    del radius
    return _polar_angles(x, y, z)


# The second polar chart has its poles on the x-axis: X_1(u, v) = P X_0(u, v) with P the
# cyclic permutation (x, y, z) -> (z, x, y) of the axes, a rotation, so the normal keeps
# its (outward) side and phi, k_g keep their meaning across charts.
_CYCLE = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))


def _cycle_rotation(**params):
    """The cyclic rotation P as a chart's matrix (it reads none of the surface's parameters)."""
    del params
    return jnp.asarray(_CYCLE)


# The third polar chart, for whole spline and Chebyshev curves alone (`Chart(curves_only=True)`):
# X_2 = P^2 X_0, poles on the y-axis. A curve from near the z-axis pole to near the x-axis
# one (a meridian from a pole to the equator) comes near a singular point of both other
# charts and lies in this one with quality above 0.9; held in the better of the other two,
# the spline and Chebyshev stopped with NaN or tore there (benchmarks/README.md, issue 15).
_CYCLE_TWICE = ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))


def _cycle_rotation_twice(**params):
    """P^2, the y-polar chart's matrix."""
    del params
    return jnp.asarray(_CYCLE_TWICE)


def sphere(radius=1.0, closed_form: bool = True, atlas: bool = True) -> Surface:
    """eq.51: X = R (sin u cos v, sin u sin v, cos u); u the polar angle, v the azimuth.

    The normal X_u x X_v points outwards, so k_N = -1/R for every curve; the poles u = 0, pi
    are singular points of the parametrisation. With `atlas` (default) a second polar chart
    X_1 = R (cos u, sin u cos v, sin u sin v), poles on the x-axis, takes the nodes within
    15.5 degrees of a pole, so curves cross the poles, and a third, X_2 = R (sin u sin v,
    cos u, sin u cos v) with poles on the y-axis, holds whole spline and Chebyshev curves
    that come near the poles of both; `atlas=False` is the single chart.
    """
    radius = _checks.positive("radius", radius)
    charts = ()
    if atlas:
        charts = (Chart(matrix=_cycle_rotation, rotation=True),
                  Chart(matrix=_cycle_rotation_twice, rotation=True, curves_only=True))
    return Surface(_sphere, {"radius": radius}, name="sphere",
                   domain=((0.0, math.pi), None), period=(None, TWO_PI),
                   closed_form=_sphere_geometry if closed_form else None,
                   first_form=_sphere_first_form if closed_form else None, umbilic=closed_form,
                   inverse=_sphere_inverse if atlas else None, charts=charts)


def _ellipsoid(u, v, a, b, c):
    return jnp.stack([a * jnp.sin(u) * jnp.cos(v), b * jnp.sin(u) * jnp.sin(v), c * jnp.cos(u)])


def _ellipsoid_inverse(x, y, z, a, b, c):
    return _polar_angles(x / a, y / b, z / c)


def _ellipsoid_metric_terms(u, v, a, b, c):
    """sin u, cos u, and with p = a^2 cos^2 v + b^2 sin^2 v, q = a^2 sin^2 v + b^2 cos^2 v,
    s = (a^2 - b^2) sin v cos v: the first form a_uu = cos^2 u p + c^2 sin^2 u,
    a_uv = -sin u cos u s, a_vv = sin^2 u q."""
    su, cu, sv, cv = jnp.sin(u), jnp.cos(u), jnp.sin(v), jnp.cos(v)
    a_sq, b_sq = a**2, b**2
    p = a_sq * cv**2 + b_sq * sv**2
    q = a_sq * sv**2 + b_sq * cv**2
    s = (a_sq - b_sq) * sv * cv
    return su, cu, sv, cv, q, s, (cu**2 * p + (c * su) ** 2, -su * cu * s, su**2 * q)


def _ellipsoid_first_form(u, v, a, b, c):
    return _ellipsoid_metric_terms(u, v, a, b, c)[-1]


def _ellipsoid_geometry(u, v, a, b, c):
    su, cu, sv, cv, q, s, (a_uu, a_uv, a_vv) = _ellipsoid_metric_terms(u, v, a, b, c)
    zero = jnp.zeros_like(a_uu)
    ab_sq, c_sq = (a * b) ** 2, c**2
    # X_u x X_v = sin(u) m with m = (bc sin u cos v, ac sin u sin v, ab cos u), abc/2 times the
    # gradient of x^2/a^2 + y^2/b^2 + z^2/c^2 (never 0): det a = sin^2(u) |m|^2, and
    # |m|^2 = c^2 sin^2 u q + a^2 b^2 cos^2 u (p q - s^2 = a^2 b^2).
    m_sq = c_sq * su**2 * q + ab_sq * cu**2
    det_a = su**2 * m_sq
    degenerate = ~(det_a > DEGENERATE_AREA * jnp.maximum(a_uu, a_vv) ** 2)
    side = jnp.where(su < 0, -1.0, 1.0)  # the normal flips past a pole (as autodiff's)
    safe_su = jnp.where(degenerate, 1.0, su)
    m_norm = jnp.sqrt(m_sq)
    # X_uu = -X, X . m = abc, X_uv . m = 0, X_vv . m = -abc sin^2 u
    b_uu = -side * a * b * c / m_norm
    # Gamma^c_ab = a^cd (X_ab . X_d), the sin u factors of det a cancelled.
    return SurfaceGeometry(
        position=_vector(a * su * cv, b * su * sv, c * cu),
        x_u=_vector(a * cu * cv, b * cu * sv, -c * su), x_v=_vector(-a * su * sv, b * su * cv, zero),
        normal=side[..., None] * _vector(b * c * su * cv, a * c * su * sv, a * b * cu) / m_norm[..., None],
        a_uu=a_uu, a_uv=a_uv, a_vv=a_vv, b_uu=b_uu, b_uv=zero, b_vv=su**2 * b_uu,
        gamma_u_uu=su * cu * (c_sq * q - ab_sq) / m_sq, gamma_u_uv=zero, gamma_u_vv=-su * cu * ab_sq / m_sq,
        gamma_v_uu=c_sq * s / m_sq, gamma_v_uv=cu / safe_su, gamma_v_vv=c_sq * su**2 * s / m_sq,
        area_element=jnp.abs(safe_su) * m_norm, mean_curvature=0.5 * b_uu * (q + a_uu) / m_sq,
        gaussian_curvature=ab_sq * c_sq / m_sq**2, degenerate=degenerate,
    )


def _ellipsoid_axes_x(a, b, c):
    # X_1 = (a cos u, b sin u cos v, c sin u sin v) = P X_0(u, v; b, c, a), P the cycle
    return {"a": b, "b": c, "c": a}


def _ellipsoid_axes_y(a, b, c):
    # X_2 = (a sin u sin v, b cos u, c sin u cos v) = P^2 X_0(u, v; c, a, b)
    return {"a": c, "b": a, "c": b}


def ellipsoid(a=1.0, b=1.0, c=1.0, closed_form: bool = True, atlas: bool = True) -> Surface:
    """X = (a sin u cos v, b sin u sin v, c cos u): semi-axes a, b, c along x, y, z; u the
    polar angle from +z, v the azimuth; the normal points outwards. With `atlas`
    (default) a second polar chart about the x-axis, X_1 = (a cos u, b sin u cos v,
    c sin u sin v), takes the nodes near the poles u = 0, pi: it is the sphere's rotation
    P (x, y, z) -> (z, x, y) of chart 0 with the semi-axes cycled, X_1 = P X_0(u, v; b, c, a),
    so both charts share one closed-form evaluation per point (`closed_form=False`: autodiff);
    a third about the y-axis, X_2 = P^2 X_0(u, v; c, a, b), holds whole spline and Chebyshev
    curves that come near the poles of both (as the sphere's).
    """
    a, b, c = (_checks.positive(name, value) for name, value in (("a", a), ("b", b), ("c", c)))
    charts = ()
    if atlas:
        charts = (Chart(matrix=_cycle_rotation, rotation=True, params=_ellipsoid_axes_x),
                  Chart(matrix=_cycle_rotation_twice, rotation=True, params=_ellipsoid_axes_y, curves_only=True))
    return Surface(_ellipsoid, {"a": a, "b": b, "c": c}, name="ellipsoid",
                   domain=((0.0, math.pi), None), period=(None, TWO_PI),
                   closed_form=_ellipsoid_geometry if closed_form else None,
                   first_form=_ellipsoid_first_form if closed_form else None,
                   inverse=_ellipsoid_inverse if atlas else None, charts=charts)


def _cylinder(u, v, radius):
    return jnp.stack([radius * jnp.cos(v), radius * jnp.sin(v), u])


def _cylinder_geometry(u, v, radius):
    sv, cv = jnp.sin(v), jnp.cos(v)
    zero, one = jnp.zeros_like(u), jnp.ones_like(u)
    return SurfaceGeometry(
        position=_vector(radius * cv, radius * sv, u), x_u=_vector(zero, zero, one),
        x_v=_vector(-radius * sv, radius * cv, zero), normal=_vector(-cv, -sv, zero),
        a_uu=one, a_uv=zero, a_vv=radius**2 + zero, b_uu=zero, b_uv=zero, b_vv=radius + zero,
        gamma_u_uu=zero, gamma_u_uv=zero, gamma_u_vv=zero, gamma_v_uu=zero, gamma_v_uv=zero,
        gamma_v_vv=zero, area_element=radius + zero, mean_curvature=0.5 / radius + zero,
        gaussian_curvature=zero, degenerate=jnp.zeros(u.shape, bool),
    )


def cylinder(radius=1.0, closed_form: bool = True) -> Surface:
    """eq.57: X = (R cos v, R sin v, u); u runs along the axis, v around it.

    The normal points towards the axis, so the circles u = const have k_N = +1/R.
    """
    radius = _checks.positive("radius", radius)
    return Surface(_cylinder, {"radius": radius}, name="cylinder", period=(None, TWO_PI),
                   closed_form=_cylinder_geometry if closed_form else None)


def _catenoid(u, v, c):
    return jnp.stack([c * jnp.sin(u) * jnp.cosh(v / c), c * jnp.cos(u) * jnp.cosh(v / c), v])


def _catenoid_geometry(u, v, c):
    su, cu = jnp.sin(u), jnp.cos(u)
    ch, sh = jnp.cosh(v / c), jnp.sinh(v / c)
    zero, one = jnp.zeros_like(u), jnp.ones_like(u)
    return SurfaceGeometry(
        position=_vector(c * su * ch, c * cu * ch, v), x_u=_vector(c * cu * ch, -c * su * ch, zero),
        x_v=_vector(su * sh, cu * sh, one), normal=_vector(-su / ch, -cu / ch, sh / ch),
        a_uu=(c * ch) ** 2, a_uv=zero, a_vv=ch**2, b_uu=c + zero, b_uv=zero, b_vv=-1.0 / c + zero,
        gamma_u_uu=zero, gamma_u_uv=sh / (c * ch), gamma_u_vv=zero, gamma_v_uu=-c * sh / ch,
        gamma_v_uv=zero, gamma_v_vv=sh / (c * ch), area_element=c * ch**2, mean_curvature=zero,
        gaussian_curvature=-1.0 / (c**2 * ch**4), degenerate=jnp.zeros(u.shape, bool),
    )


def catenoid(c=1.0, closed_form: bool = True) -> Surface:
    """eq.64: X = (c sin u cosh(v/c), c cos u cosh(v/c), v); neck radius c at v = 0."""
    c = _checks.positive("c", c)
    return Surface(_catenoid, {"c": c}, name="catenoid", period=(TWO_PI, None),
                   closed_form=_catenoid_geometry if closed_form else None)


def _helicoid(u, v, c):
    return jnp.stack([u * jnp.cos(v), u * jnp.sin(v), c * v])


def _helicoid_geometry(u, v, c):
    sv, cv = jnp.sin(v), jnp.cos(v)
    zero, one = jnp.zeros_like(u), jnp.ones_like(u)
    rho_sq = u**2 + c**2
    rho = jnp.sqrt(rho_sq)
    return SurfaceGeometry(
        position=_vector(u * cv, u * sv, c * v), x_u=_vector(cv, sv, zero), x_v=_vector(-u * sv, u * cv, c + zero),
        normal=_vector(c * sv / rho, -c * cv / rho, u / rho), a_uu=one, a_uv=zero, a_vv=rho_sq,
        b_uu=zero, b_uv=-c / rho, b_vv=zero, gamma_u_uu=zero, gamma_u_uv=zero, gamma_u_vv=-u,
        gamma_v_uu=zero, gamma_v_uv=u / rho_sq, gamma_v_vv=zero, area_element=rho, mean_curvature=zero,
        gaussian_curvature=-(c**2) / rho_sq**2, degenerate=jnp.zeros(u.shape, bool),
    )


def helicoid(c=1.0, closed_form: bool = True) -> Surface:
    """eq.53: X = (u cos v, u sin v, c v); u the signed distance from the axis, c the pitch."""
    c = _checks.positive("c", c)
    return Surface(_helicoid, {"c": c}, name="helicoid",
                   closed_form=_helicoid_geometry if closed_form else None)


def _hyperbolic_paraboloid(u, v, c):
    return jnp.stack([u, v, 0.5 * c * (u**2 - v**2)])


def _hyperbolic_paraboloid_geometry(u, v, c):
    zero, one = jnp.zeros_like(u), jnp.ones_like(u)
    w_sq = 1.0 + c**2 * (u**2 + v**2)  # det a
    w = jnp.sqrt(w_sq)
    return SurfaceGeometry(
        position=_vector(u, v, 0.5 * c * (u**2 - v**2)), x_u=_vector(one, zero, c * u),
        x_v=_vector(zero, one, -c * v), normal=_vector(-c * u / w, c * v / w, 1.0 / w),
        a_uu=1.0 + (c * u) ** 2, a_uv=-(c**2) * u * v, a_vv=1.0 + (c * v) ** 2,
        b_uu=c / w, b_uv=zero, b_vv=-c / w,
        gamma_u_uu=c**2 * u / w_sq, gamma_u_uv=zero, gamma_u_vv=-(c**2) * u / w_sq,
        gamma_v_uu=-(c**2) * v / w_sq, gamma_v_uv=zero, gamma_v_vv=c**2 * v / w_sq,
        area_element=w, mean_curvature=c**3 * (v**2 - u**2) / (2.0 * w**3),
        gaussian_curvature=-(c**2) / w_sq**2, degenerate=jnp.zeros(u.shape, bool),
    )


def hyperbolic_paraboloid(c=1.0, closed_form: bool = True) -> Surface:
    """eq.58: X = (u, v, c (u^2 - v^2) / 2); the paper uses c = 1."""
    c = _checks.positive("c", c)
    return Surface(_hyperbolic_paraboloid, {"c": c}, name="hyperbolic_paraboloid",
                   closed_form=_hyperbolic_paraboloid_geometry if closed_form else None)


def _torus(u, v, R, r):
    ring = R + r * jnp.cos(v)
    return jnp.stack([ring * jnp.cos(u), ring * jnp.sin(u), r * jnp.sin(v)])


def _torus_geometry(u, v, R, r):
    su, cu, sv, cv = jnp.sin(u), jnp.cos(u), jnp.sin(v), jnp.cos(v)
    zero = jnp.zeros_like(u)
    ring = R + r * cv
    return SurfaceGeometry(
        position=_vector(ring * cu, ring * su, r * sv), x_u=_vector(-ring * su, ring * cu, zero),
        x_v=_vector(-r * sv * cu, -r * sv * su, r * cv), normal=_vector(cu * cv, su * cv, sv),
        a_uu=ring**2, a_uv=zero, a_vv=r**2 + zero, b_uu=-ring * cv, b_uv=zero, b_vv=-r + zero,
        gamma_u_uu=zero, gamma_u_uv=-r * sv / ring, gamma_u_vv=zero, gamma_v_uu=ring * sv / r,
        gamma_v_uv=zero, gamma_v_vv=zero, area_element=ring * r,
        mean_curvature=-(ring + r * cv) / (2.0 * ring * r), gaussian_curvature=cv / (ring * r),
        degenerate=jnp.zeros(u.shape, bool),
    )


def torus(R=2.0, r=1.0, closed_form: bool = True) -> Surface:
    """X = ((R + r cos v) cos u, (R + r cos v) sin u, r sin v); u around the axis, v around
    the tube. Regular for R > r > 0; both coordinates have period 2 pi."""
    R = _checks.positive("R", R)
    r = _checks.positive("r", r)
    if _checks.is_concrete(R) and _checks.is_concrete(r) and not float(R) > float(r):
        raise ValueError(f"torus needs R > r so that it does not self-intersect, got R={float(R)}, r={float(r)}.")
    return Surface(_torus, {"R": R, "r": r}, name="torus", period=(TWO_PI, TWO_PI),
                   closed_form=_torus_geometry if closed_form else None)


# A surface of revolution's charts differ only in the axis its radius reads the cosine
# about: chart 0 reads d_z, the x-polar chart (cos u, sin u cos v, sin u sin v) = P d reads
# (P d)_z = d_y. With that choice as a parameter of the primary chart, the x-polar chart is
# the cyclic rotation of the primary at the other choice, X_1 = P X_0(u, v; d_y), a rotation
# atlas like the sphere's and the ellipsoid's: one evaluation of the geometry per point
# serves both charts. (As a general chart, evaluated and differentiated in both charts at
# every point, a first solve compiled about 1.5x longer and ran 2x slower:
# benchmarks/README.md.) The y-polar chart for whole spline and Chebyshev curves, P^2 d,
# reads (P^2 d)_z = d_x. The entry is 0, 1 or 2 (d_z, d_y, d_x), so the cosine is one of them
# exactly; it is no physical parameter, so it carries no gradient.
_COSINE_AXIS = "_revolution_cosine_axis"


def _revolution_x_params(**params):
    return {**params, _COSINE_AXIS: 1.0}


def _revolution_y_params(**params):
    return {**params, _COSINE_AXIS: 2.0}


def _revolution_cosine(vector, params):
    """The cosine the radius reads off a direction (or its derivatives, c being linear in
    d): d_z, d_y or d_x where the chart's entry of `params` (popped from them) is 0, 1 or 2."""
    axis = jax.lax.stop_gradient(params.pop(_COSINE_AXIS))
    return jnp.where(axis > 1.5, vector[..., 0], jnp.where(axis > 0.5, vector[..., 1], vector[..., 2]))


def _revolution_point(radius, u, v, params):
    """At one point (scalars): r, r', r'' of the radius at c, the derivatives of c
    (c_u, c_v, c_uu, c_uv, c_vv) and the direction with its own (d, d_u, d_v, d_uu, d_uv,
    d_vv), for X = r(c) d. `params` include the chart's entry."""
    su, cu, sv, cv = jnp.sin(u), jnp.cos(u), jnp.sin(v), jnp.cos(v)
    zero = jnp.zeros_like(su)
    d = jnp.stack([su * cv, su * sv, cu])
    d_u, d_v = jnp.stack([cu * cv, cu * sv, -su]), jnp.stack([-su * sv, su * cv, zero])
    d_uv, d_vv = jnp.stack([-cu * sv, cu * cv, zero]), jnp.stack([-su * cv, -su * sv, zero])
    directions = (d, d_u, d_v, -d, d_uv, d_vv)  # d_uu = -d
    cosines = _revolution_cosine(jnp.stack(directions), params)  # (6,): c and its derivatives

    def r_of(x):
        return radius(x, **params)

    r = r_of(cosines[0])
    r1, r2 = jax.jvp(jax.grad(r_of), (cosines[0],), (jnp.ones_like(r),))
    return r, r1, r2, tuple(cosines[1:]), directions


def _revolution_geometry(radius, own_ndim):
    """Closed-form geometry of X = r(c) d: X_a = r' c_a d + r d_a,
    X_ab = r'' c_a c_b d + r' (c_ab d + c_a d_b + c_b d_a) + r d_ab (c is linear in d, so
    c_ab is the cosine of d_ab); the radius's derivatives by scalar autodiff."""

    def point(u, v, **params):
        r, r1, r2, (c_u, c_v, c_uu, c_uv, c_vv), (d, d_u, d_v, d_uu, d_uv, d_vv) = _revolution_point(
            radius, u, v, params)
        x_u, x_v = r1 * c_u * d + r * d_u, r1 * c_v * d + r * d_v

        def second(c_a, c_b, c_ab, d_a, d_b, d_ab):
            return r2 * c_a * c_b * d + r1 * (c_ab * d + c_a * d_b + c_b * d_a) + r * d_ab

        return (r * d, x_u, x_v, second(c_u, c_u, c_uu, d_u, d_u, d_uu),
                second(c_u, c_v, c_uv, d_u, d_v, d_uv), second(c_v, c_v, c_vv, d_v, d_v, d_vv))

    def geometry(u, v, **params):
        return geometry_from_derivatives(*at_points(point, u, v, params, own_ndim))

    return geometry


def _revolution_first_form(radius, own_ndim):
    """a_ab = r'^2 c_a c_b + r^2 d_a . d_b (d . d_a = 0): d_u . d_u = 1, d_u . d_v = 0,
    d_v . d_v = sin^2 u."""

    def point(u, v, **params):
        r, r1, _, (c_u, c_v, *_), _ = _revolution_point(radius, u, v, params)
        return r1**2 * c_u**2 + r**2, r1**2 * c_u * c_v, r1**2 * c_v**2 + (r * jnp.sin(u)) ** 2

    def first_form(u, v, **params):
        return at_points(point, u, v, params, own_ndim)

    return first_form


def revolution(radius, params=None, *, name="revolution", closed_form: bool = True, atlas: bool = True) -> Surface:
    """A closed surface of revolution about the z-axis, star-shaped about the origin:
    X = R(d_z) d for unit directions d, with `radius(c, **params)` the distance from the
    origin in the direction whose polar angle has cosine c (a JAX function of c in
    [-1, 1], positive, smooth in c, so the surface is smooth at its poles c = +-1).
    Vesicles, prolate or oblate capsules, pear shapes: e.g.
    `revolution(lambda c, e: 1 + e * c**2, {"e": 0.3})`.

    Chart 0 is d = (sin u cos v, sin u sin v, cos u) (u the polar angle of the direction,
    v the azimuth, outward normal); with `atlas` (default) chart 1 takes d about the
    x-axis, (cos u, sin u cos v, sin u sin v), for the nodes near the poles u = 0, pi:
    the cyclic rotation of chart 0, so both share one evaluation per point; chart 2, about
    the y-axis (its square), holds whole spline and Chebyshev curves that come near the
    poles of both. The charts invert by the direction's angles. The geometry is in closed
    form in d and the radius's first two derivatives (scalar autodiff; `closed_form=False`:
    autodiff of X).
    `surface.params` holds one internal entry beside the given ones (which chart's axis
    the radius reads; no gradient).
    """
    if not callable(radius):
        raise ValueError(f"radius must be a callable radius(c, **params), got {radius!r}.")
    given = {} if params is None else dict(params)
    if _COSINE_AXIS in given:
        raise ValueError(f"params of a revolution surface may not use the name {_COSINE_AXIS!r} "
                         "(the surface's own entry).")

    def position(u, v, **p):
        d = _sphere(u, v, 1.0)
        return radius(_revolution_cosine(d, p), **p) * d

    def inverse(x, y, z, **p):
        return _polar_angles(x, y, z)

    charts = (Chart(matrix=_cycle_rotation, rotation=True, params=_revolution_x_params),
              Chart(matrix=_cycle_rotation_twice, rotation=True, params=_revolution_y_params, curves_only=True)
              ) if atlas else ()
    own_ndim = {key: jnp.ndim(value) for key, value in given.items()} | {_COSINE_AXIS: 0}  # each one's own rank
    return Surface(position, {**given, _COSINE_AXIS: 0.0}, name=name, domain=((0.0, math.pi), None),
                   period=(None, TWO_PI), closed_form=_revolution_geometry(radius, own_ndim) if closed_form else None,
                   first_form=_revolution_first_form(radius, own_ndim) if closed_form else None,
                   inverse=inverse if atlas else None, charts=charts)
