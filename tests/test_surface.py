"""Surface geometry: autodiff against textbook closed forms, built-in closed forms against
autodiff, and clear errors for bad surface functions."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import surfaces

RNG = np.random.default_rng(0)
GEOMETRY_FIELDS = [
    "position", "x_u", "x_v", "normal", "a_uu", "a_uv", "a_vv", "b_uu", "b_uv", "b_vv",
    "gamma_u_uu", "gamma_u_uv", "gamma_u_vv", "gamma_v_uu", "gamma_v_uv", "gamma_v_vv",
    "area_element", "mean_curvature", "gaussian_curvature",
]


# One compiled program per surface and shape: the comparisons of many points in both charts
# run eagerly op by op otherwise, a few seconds each (autodiff of X under vmap).
geometry = jax.jit(lambda surface, u, v: surface.geometry(u, v))
first_form = jax.jit(lambda surface, u, v: surface.first_form(u, v))


def points(n=40, u=(-2.0, 2.0), v=(-2.0, 2.0)):
    return RNG.uniform(*u, n), RNG.uniform(*v, n)


@pytest.mark.parametrize(
    "surface, u_range, mean, gauss",
    [
        # Outward normal on eq.51: H = -1/R, K = 1/R^2.
        (surfaces.sphere(1.7, closed_form=False), (0.3, 2.8),
         lambda u, v: -1 / 1.7 + 0 * u, lambda u, v: 1 / 1.7**2 + 0 * u),
        (surfaces.cylinder(0.6, closed_form=False), (-2, 2),
         lambda u, v: 0.5 / 0.6 + 0 * u, lambda u, v: 0 * u),
        (surfaces.catenoid(1.3, closed_form=False), (-2, 2),
         lambda u, v: 0 * u, lambda u, v: -1 / (1.3**2 * np.cosh(v / 1.3) ** 4)),
        (surfaces.helicoid(0.8, closed_form=False), (-2, 2),
         lambda u, v: 0 * u, lambda u, v: -(0.8**2) / (0.8**2 + u**2) ** 2),
        (surfaces.hyperbolic_paraboloid(closed_form=False), (-2, 2),
         lambda u, v: (1 + v**2 - (1 + u**2)) / (2 * (1 + u**2 + v**2) ** 1.5),
         lambda u, v: -1 / (1 + u**2 + v**2) ** 2),
        (surfaces.torus(2.0, 0.5, closed_form=False), (-3, 3),
         lambda u, v: -(2.0 + 2 * 0.5 * np.cos(v)) / (2 * 0.5 * (2.0 + 0.5 * np.cos(v))),
         lambda u, v: np.cos(v) / (0.5 * (2.0 + 0.5 * np.cos(v)))),
        (surfaces.plane(closed_form=False), (-2, 2), lambda u, v: 0 * u, lambda u, v: 0 * u),
    ],
)
def test_mean_and_gaussian_curvature_match_closed_forms(surface, u_range, mean, gauss):
    u, v = points(u=u_range)
    g = surface.geometry(u, v)
    np.testing.assert_allclose(g.gaussian_curvature, gauss(u, v), rtol=1e-12, atol=1e-13)
    # The sign of H depends on the normal; compare magnitudes for the closed forms whose
    # normal orientation is fixed by the parametrisation (checked separately below).
    np.testing.assert_allclose(np.abs(g.mean_curvature), np.abs(mean(u, v)), rtol=1e-12, atol=1e-13)


def test_normal_orientation_and_sign_of_curvatures():
    # Sphere eq.51: X_u x X_v points outwards, so b = -a/R and H = -1/R.
    g = surfaces.sphere(2.0).geometry(0.7, 0.3)
    np.testing.assert_allclose(g.normal, g.position / 2.0, atol=1e-15)
    assert float(g.mean_curvature) == pytest.approx(-0.5)
    # Cylinder eq.57: the normal points at the axis, circles have k_N = +1/R.
    g = surfaces.cylinder(1.0).geometry(0.1, 0.3)
    np.testing.assert_allclose(g.normal, [-math.cos(0.3), -math.sin(0.3), 0.0], atol=1e-15)
    assert float(g.b_vv) == pytest.approx(1.0)


def test_sphere_christoffel_symbols():
    u, v = points(u=(0.2, 2.9))
    g = surfaces.sphere(1.3, closed_form=False).geometry(u, v)
    np.testing.assert_allclose(g.gamma_u_vv, -np.sin(u) * np.cos(u), atol=1e-13)
    np.testing.assert_allclose(g.gamma_v_uv, np.cos(u) / np.sin(u), rtol=1e-12)
    for name in ("gamma_u_uu", "gamma_u_uv", "gamma_v_uu", "gamma_v_vv"):
        np.testing.assert_allclose(getattr(g, name), 0.0, atol=1e-13)


@pytest.mark.parametrize("make", [
    lambda closed: surfaces.plane(closed_form=closed),
    lambda closed: surfaces.sphere(1.7, closed_form=closed),
    lambda closed: surfaces.cylinder(0.6, closed_form=closed),
    lambda closed: surfaces.catenoid(1.3, closed_form=closed),
    lambda closed: surfaces.helicoid(0.8, closed_form=closed),
    lambda closed: surfaces.hyperbolic_paraboloid(1.2, closed_form=closed),
    lambda closed: surfaces.torus(2.0, 0.6, closed_form=closed),
    lambda closed: surfaces.ellipsoid(1.0, 1.4, 0.7, closed_form=closed),
])
def test_builtin_closed_forms_match_autodiff(make):
    u, v = points(u=(0.2, 2.9))
    closed, general = make(True).geometry(u, v), make(False).geometry(u, v)
    for field in GEOMETRY_FIELDS:
        np.testing.assert_allclose(getattr(closed, field), getattr(general, field), rtol=1e-12,
                                   atol=1e-13, err_msg=field)


def assert_same_geometry_off_the_poles(closed, expected):
    """Closed-form geometry equals autodiff's at the regular points, and both flag the same
    singular ones (the last three points: a pole, the other pole, 1e-6 from the first).
    Returns the regular points' mask."""
    np.testing.assert_array_equal(closed.degenerate, expected.degenerate)
    np.testing.assert_array_equal(closed.degenerate[-3:], [True, True, False])
    regular = ~np.asarray(expected.degenerate)
    for field in GEOMETRY_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(closed, field))[regular],
                                   np.asarray(getattr(expected, field))[regular], rtol=1e-12, atol=1e-12,
                                   err_msg=field)
    return regular


def test_the_ellipsoids_closed_form_matches_autodiff_in_both_charts():
    """One closed-form evaluation per point, each with its chart's semi-axes (X_1 =
    P X_0(u, v; b, c, a)), against autodiff of A_k X_0 (`general()`) on points of both charts
    in one call, past the poles (u < 0, u > pi), at them and 1e-6 from one; the metric alone and the chart
    qualities too."""
    ellipsoid = surfaces.ellipsoid(1.3, 0.6, 0.9)
    general = ellipsoid.general()
    assert not general.charts[0].rotation and general.first_form_fn is None
    u, v = points(n=60, u=(-0.4, math.pi + 0.4), v=(-4.0, 8.0))
    u = np.concatenate([u, [0.0, math.pi, 1e-6]])
    v = np.concatenate([v, [0.3, 1.0, 2.0]])
    k = np.arange(len(u)) % 2
    encoded = ellipsoid.encode(k, u)
    closed, expected = geometry(ellipsoid, encoded, v), geometry(general, encoded, v)
    regular = assert_same_geometry_off_the_poles(closed, expected)
    # At the singular points: the same point and first form, finite curvatures.
    for field in ("position", "a_uu", "a_uv", "a_vv"):
        np.testing.assert_allclose(getattr(closed, field), getattr(expected, field), rtol=1e-12, atol=1e-12)
    assert all(np.all(np.isfinite(np.asarray(getattr(closed, f)))) for f in GEOMETRY_FIELDS)
    for name, mine, theirs in zip(("a_uu", "a_uv", "a_vv"), first_form(ellipsoid, encoded, v),
                                  first_form(general, encoded, v), strict=True):
        np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=1e-12, err_msg=name)
    xyz = ellipsoid.positions(encoded, v)
    np.testing.assert_allclose(xyz, general.positions(encoded, v), atol=1e-14)
    np.testing.assert_allclose(ellipsoid.chart_qualities(xyz), general.chart_qualities(xyz), atol=1e-12)
    # The inverse of each chart takes its points back to the same place.
    for chart in (0, 1):
        cu, cv = ellipsoid.inverse(chart, xyz[regular])
        np.testing.assert_allclose(ellipsoid.positions(ellipsoid.encode(chart, cu), cv), xyz[regular], atol=1e-14)
    # The semi-axes are traced: derivatives with respect to them through both charts.
    def total(axes, closed):
        s = surfaces.ellipsoid(*axes, closed_form=closed)
        g = s.geometry(encoded[:-3], v[:-3])  # cot u 1e6 next to the pole would amplify rounding
        return sum(jnp.sum(jnp.sin(getattr(g, f))) for f in GEOMETRY_FIELDS)

    axes = jnp.array([1.3, 0.6, 0.9])
    gradient = jax.jit(jax.grad(total), static_argnums=1)
    np.testing.assert_allclose(gradient(axes, True), gradient(axes, False), rtol=1e-11)


def test_the_revolution_surfaces_closed_form_matches_autodiff_in_both_charts():
    """X = r(c) d in closed form (d's derivatives, r' and r'' by scalar autodiff) against
    autodiff of X (`closed_form=False`), both charts in one call, at the poles and 1e-6
    from one; the metric alone; and the radius's parameter traced through both."""
    def radius(c, e):
        return 1.0 + e * c**2 + 0.1 * e * c**3

    closed_surface = surfaces.revolution(radius, {"e": 0.3})
    autodiff = surfaces.revolution(radius, {"e": 0.3}, closed_form=False)
    assert closed_surface.closed_form is not None and autodiff.closed_form is None
    u, v = points(n=60, u=(0.05, math.pi - 0.05), v=(-4.0, 8.0))
    u = np.concatenate([u, [0.0, math.pi, 1e-6]])
    v = np.concatenate([v, [0.3, 1.0, 2.0]])
    encoded = closed_surface.encode(np.arange(len(u)) % 2, u)
    closed = geometry(closed_surface, encoded, v)
    assert_same_geometry_off_the_poles(closed, geometry(autodiff, encoded, v))
    assert all(np.all(np.isfinite(np.asarray(getattr(closed, f)))) for f in GEOMETRY_FIELDS)
    for name, mine, theirs in zip(("a_uu", "a_uv", "a_vv"), first_form(closed_surface, encoded, v),
                                  first_form(autodiff, encoded, v), strict=True):
        np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=1e-12, err_msg=name)

    def total(e, closed_form):
        s = surfaces.revolution(radius, {"e": e}, closed_form=closed_form)
        g = s.geometry(encoded[:-3], v[:-3])
        return sum(jnp.sum(jnp.sin(getattr(g, f))) for f in GEOMETRY_FIELDS)

    gradient = jax.jit(jax.grad(total), static_argnums=1)
    assert float(gradient(0.3, True)) == pytest.approx(float(gradient(0.3, False)), rel=1e-11)
    # A parameter with a shape of its own (coefficients), handed over per point by the atlas.
    def polynomial(c, coefficients):
        return 1.0 + coefficients[0] * c**2 + coefficients[1] * c**3

    coefficients = {"coefficients": jnp.array([0.3, 0.03])}
    assert_same_geometry_off_the_poles(geometry(surfaces.revolution(polynomial, coefficients), encoded, v),
                                       geometry(surfaces.revolution(polynomial, coefficients, closed_form=False),
                                                encoded, v))


def test_user_surface_from_lambda_and_params_are_traced():
    saddle = ec.Surface(lambda u, v: jnp.array([u, v, 0.5 * (u**2 - v**2)]))
    u, v = points()
    np.testing.assert_allclose(geometry(saddle, u, v).gaussian_curvature,
                               geometry(surfaces.hyperbolic_paraboloid(), u, v).gaussian_curvature, rtol=1e-13)
    # A parameter is a traced leaf: the derivative of K with respect to it exists.
    def gauss(radius):
        return ec.Surface(lambda u, v, r: jnp.array([r * jnp.cos(v), r * jnp.sin(v), u]),
                          {"r": radius}).geometry(0.0, 0.0).mean_curvature
    assert float(jax.jit(jax.grad(gauss))(2.0)) == pytest.approx(-0.5 / 4.0)


@pytest.mark.parametrize("fn, needle", [
    (lambda u, v: jnp.array([u, v]), r"shape \(3,\)"),
    (lambda u, v: jnp.array([u, v, u * v, v]), r"shape \(3,\)"),
    (lambda u, v: jnp.array([u, v, u]).astype(jnp.complex128), "real"),
    (lambda u, v: jnp.array([1, 2, 3]), "floating"),
])
def test_bad_surface_functions_are_rejected(fn, needle):
    with pytest.raises(ValueError, match=needle):
        ec.Surface(fn)


def test_nan_derivatives_and_singular_tether_are_rejected():
    bad = ec.Surface(lambda u, v: jnp.array([u, v, jnp.sqrt(u)]))  # d/du sqrt(u) is inf at 0
    reference = ec.ReferenceCurve(kappa=1.0)
    with pytest.raises(ValueError, match="non-finite derivatives|singular"):
        ec.Scene(bad, reference, tether=(0.0, 0.0))
    with pytest.raises(ValueError, match="singular point"):
        ec.Scene(surfaces.sphere(), reference, tether=(0.0, 0.0))  # the pole
    with pytest.raises(ValueError, match="outside the domain"):
        ec.Scene(surfaces.sphere(), reference, tether=(3.5, 0.0))
    # A parametrisation that is singular inside its (undeclared) domain.
    pinched = ec.Surface(lambda u, v: jnp.array([u * jnp.cos(v), u * jnp.sin(v), 0.0 * u]))
    with pytest.raises(ValueError, match="singular point"):
        ec.Scene(pinched, reference, tether=(0.0, 0.3))


def test_surface_parameters_are_checked():
    for make, name in [(lambda: surfaces.sphere(-1.0), "radius"), (lambda: surfaces.cylinder(float("nan")), "radius"),
                       (lambda: surfaces.catenoid(0.0), "c"), (lambda: surfaces.torus(1.0, 2.0), "R > r")]:
        with pytest.raises(ValueError, match=name):
            make()


def test_the_second_charts_geometry_matches_autodiff_of_its_formula():
    """The rotated charts (closed form turned; the ellipsoid's with its semi-axes cycled)
    and their general paths (derivatives of X_0 mapped) against autodiff of the charts
    written out."""
    u, v = points(n=12, u=(0.3, 2.8))
    sphere = surfaces.sphere(1.3)
    written = ec.Surface(lambda a, b, radius: radius * jnp.stack([jnp.cos(a), jnp.sin(a) * jnp.cos(b),
                                                                  jnp.sin(a) * jnp.sin(b)]), {"radius": 1.3})
    ellipsoid = surfaces.ellipsoid(1.0, 1.4, 0.7)
    written_e = ec.Surface(lambda a, b: jnp.stack([jnp.cos(a), 1.4 * jnp.sin(a) * jnp.cos(b),
                                                   0.7 * jnp.sin(a) * jnp.sin(b)]))
    for atlas, plain in ((sphere, written), (sphere.general(), written), (ellipsoid, written_e),
                         (ellipsoid.general(), written_e)):
        g, expected = geometry(atlas, atlas.encode(1, u), v), geometry(plain, u, v)
        for name in GEOMETRY_FIELDS:
            np.testing.assert_allclose(getattr(g, name), getattr(expected, name), rtol=1e-12, atol=1e-12,
                                       err_msg=name)
        # The normal is on the outer side in both charts.
        assert np.all(np.sum(np.asarray(g.normal) * np.asarray(g.position), axis=-1) > 0)
        # Round trips through the transition maps.
        cu, cv = atlas.chart_coordinates(u, v, chart=0, source=1)
        bu, bv = atlas.chart_coordinates(cu, cv, chart=1, source=0)
        np.testing.assert_allclose(np.asarray(bu), u, atol=1e-12)
        np.testing.assert_allclose(np.mod(np.asarray(bv) - v + np.pi, 2 * np.pi) - np.pi, 0.0, atol=1e-12)


def test_a_chart_with_the_wrong_output_shape_is_refused():
    with pytest.raises(ValueError, match="position of chart 1 of surface"):
        ec.Surface(lambda u, v: jnp.stack([u, v, u]), inverse=lambda x, y, z: (x, y), domain=((0.0, 1.0), None),
                   charts=(ec.Chart(lambda u, v: jnp.stack([u, v]), lambda x, y, z: (x, y),
                                    domain=((0.0, 1.0), None)),))


def test_a_charts_parameter_map_is_checked():
    with pytest.raises(ValueError, match="params of a Chart .* needs matrix="):
        ec.Chart(lambda u, v: jnp.stack([u, v, u]), lambda x, y, z: (x, y), params=lambda: {})
    def make(params):
        return ec.Surface(lambda u, v, r: r * jnp.stack([u, v, u]), {"r": 1.0}, inverse=lambda x, y, z, r: (x, y),
                          domain=((0.0, 1.0), None),
                          charts=(ec.Chart(matrix=lambda r: jnp.eye(3), rotation=True, params=params),))
    with pytest.raises(ValueError, match=r"params of chart 1 of surface 'surface' must return the surface's "
                                         r"parameters \{'r': \(\)\}"):
        make(lambda r: {"radius": r})
    with pytest.raises(ValueError, match="params of chart 1 .* failed"):
        make(lambda radius: {"r": radius})
    np.testing.assert_allclose(make(lambda r: {"r": 2 * r}).position(1.0 * 4 + 0.5, 0.25), [1.0, 0.5, 1.0])
