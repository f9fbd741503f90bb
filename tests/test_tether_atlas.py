"""The tether loop across charts (issue 16): `optimize_tether` moves a tether over a pole.

On a round sphere E*(tether) is constant (every rotation is a symmetry), so the scene is a
triaxial ellipsoid (1, 1.2, 0.8) with the sphere's two polar charts (about z and about x).
A nearly straight rod (kbar = 0.4, below every normal curvature, L = 1) is least bent
where the surface is flattest, along y over the z-pole, so E* is lowest with the rod
centred on that pole: the tether at a polar angle of about 0.42 on the -y side. Started
on the +y side with the rod pointing away from the pole, the tether has to cross the pole,
where the surface's own chart is singular.

Every test uses the built-in `surfaces.ellipsoid`, 32 nodes and the same scene structure:
one set of compiled programs, which notebook 02 compiles too (tests/conftest.py runs this
file after the notebooks, on the same worker). The ellipsoid is also written here in both
of its charts, from its derivatives written out: an independent check of the built-in's
closed-form geometry (its chart 1 the rotation of chart 0 with the semi-axes cycled).
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

import elasticurve as ec
from elasticurve import _solve, _tether, _tether_loop, surfaces
from elasticurve._surface import geometry_from_derivatives

N = 32
AXES = (1.0, 1.2, 0.8)


def _stack(x, y, z):
    return jnp.stack([x, y, z], axis=-1)


def _angles(x, y, z):
    """(polar angle from +z, azimuth) with finite derivatives everywhere (double-where)."""
    def atan2(a, b):
        zero = (a == 0.0) & (b == 0.0)
        return jnp.where(zero, 0.0, jnp.arctan2(jnp.where(zero, 0.0, a), jnp.where(zero, 1.0, b)))

    sq = x**2 + y**2
    rho = jnp.where(sq <= 0.0, 0.0, jnp.sqrt(jnp.where(sq <= 0.0, 1.0, sq)))
    return atan2(rho, z), atan2(y, x)


def _position_z(u, v, a, b, c):
    return jnp.stack([a * jnp.sin(u) * jnp.cos(v), b * jnp.sin(u) * jnp.sin(v), c * jnp.cos(u)])


def _geometry_z(u, v, a, b, c):
    su, cu, sv, cv = jnp.sin(u), jnp.cos(u), jnp.sin(v), jnp.cos(v)
    z = jnp.zeros_like(u)
    return geometry_from_derivatives(
        _stack(a * su * cv, b * su * sv, c * cu), _stack(a * cu * cv, b * cu * sv, -c * su),
        _stack(-a * su * sv, b * su * cv, z), _stack(-a * su * cv, -b * su * sv, -c * cu),
        _stack(-a * cu * sv, b * cu * cv, z), _stack(-a * su * cv, -b * su * sv, z))


def _position_x(u, v, a, b, c):
    return jnp.stack([a * jnp.cos(u), b * jnp.sin(u) * jnp.cos(v), c * jnp.sin(u) * jnp.sin(v)])


def _geometry_x(u, v, a, b, c):
    su, cu, sv, cv = jnp.sin(u), jnp.cos(u), jnp.sin(v), jnp.cos(v)
    z = jnp.zeros_like(u)
    return geometry_from_derivatives(
        _stack(a * cu, b * su * cv, c * su * sv), _stack(-a * su, b * cu * cv, c * cu * sv),
        _stack(z, -b * su * sv, c * su * cv), _stack(-a * cu, -b * su * cv, -c * su * sv),
        _stack(z, -b * cu * sv, c * cu * cv), _stack(z, -b * su * cv, -c * su * sv))


def _inverse_z(x, y, z, a, b, c):
    return _angles(x / a, y / b, z / c)


def _inverse_x(x, y, z, a, b, c):
    return _angles(y / b, z / c, x / a)


def ellipsoid(a=AXES[0], b=AXES[1], c=AXES[2], atlas=True):
    """`surfaces.ellipsoid(a, b, c)` with each chart's geometry from its derivatives written
    out (a reference for the built-in's closed form)."""
    charts = ()
    if atlas:
        charts = (ec.Chart(_position_x, _inverse_x, domain=((0.0, math.pi), None), period=(None, 2 * math.pi),
                           closed_form=_geometry_x),)
    return ec.Surface(_position_z, {"a": a, "b": b, "c": c}, name="ellipsoid (closed form)",
                      domain=((0.0, math.pi), None), period=(None, 2 * math.pi), closed_form=_geometry_z,
                      inverse=_inverse_z if atlas else None, charts=charts)


def scene(surface=None, tether=(0.3, math.pi / 2), heading=0.0):
    """The rod pointing away from the z-pole along +y (heading 0: along e_u)."""
    surface = surfaces.ellipsoid(*AXES) if surface is None else surface
    return ec.Scene(surface, ec.ReferenceCurve(kappa=0.4, length=1.0),
                    ec.Rod(gamma=0.1, nu=0.5), tether=tether, heading=heading)


def test_the_closed_form_is_the_built_in_ellipsoid():
    mine, built_in = ellipsoid(), surfaces.ellipsoid(*AXES)
    u = jnp.array([0.3, 1.2, 2.9, 0.05])
    v = jnp.array([1.5, -2.0, 4.0, 0.7])
    for k in (0, 1):
        g, h = mine.geometry(mine.encode(k, u), v), built_in.geometry(built_in.encode(k, u), v)
        for name in g._fields:
            np.testing.assert_allclose(getattr(g, name), getattr(h, name), rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(built_in.first_form(built_in.encode(k, u), v), (g.a_uu, g.a_uv, g.a_vv),
                                   rtol=1e-12, atol=1e-12)
        back = mine.chart_coordinates(*mine.chart_coordinates(u, v, chart=1 - k, source=k), chart=k, source=1 - k)
        np.testing.assert_allclose(np.asarray(mine.positions(mine.encode(k, back[0]), back[1])),
                                   np.asarray(mine.positions(mine.encode(k, u), v)), atol=1e-14)


@pytest.fixture(scope="module")
def over_the_pole():
    return ec.optimize_tether(scene(), N, warn=False)


def brent_minimum():
    """An independent minimum: E* along the meridian x = 0 on the -y side (v0 = 3 pi / 2,
    where the mirror symmetry x -> -x puts it), by Brent's method on values of
    `ec.equilibrium_energy` alone (no outer gradient), tether in the surface's own chart,
    each from the geodesic start heading over the pole (heading pi)."""
    def energy(u):
        e, aux = ec.equilibrium_energy(scene(tether=(u, 1.5 * math.pi), heading=math.pi), N, has_aux=True)
        assert int(aux["status"]) == 0
        return float(e)

    best = minimize_scalar(energy, bracket=(0.35, 0.42, 0.5), tol=1e-10)
    return best.x, best.fun


def test_the_tether_crosses_the_pole_to_the_minimum(over_the_pole):
    result = over_the_pole
    assert int(result.status) == _tether.CONVERGED and bool(result.converged), result.message
    u_min, e_min = brent_minimum()
    # Reported in the surface's own chart (regular there), v0 on the -y side.
    assert int(result.chart) == 0 and int(result.held_chart) == 0 and result.box is None
    assert float(result.tether[0]) == pytest.approx(u_min, abs=1e-6)  # measured 2.9e-9 apart
    # v0 by the mirror symmetry; E* is flat to 1e-20 over the 1e-8 the loop leaves in it.
    assert float(result.tether[1]) == pytest.approx(1.5 * math.pi, abs=1e-6)
    assert float(result.energy) == pytest.approx(e_min, rel=1e-12)  # measured 7e-16
    assert float(result.energy) < 0.1 * float(result.path.energy[0])
    assert np.max(np.abs(np.asarray(result.gradient))) < 1e-9 * float(result.path.energy[0])
    # Its path crossed the pole: accepted tethers on both sides of it (y = b sin u sin v),
    # some held in the x-polar chart on the way (within 15.5 degrees-like quality of the pole).
    path = np.asarray(result.path.tether)[np.asarray(result.path.accepted)]
    y = np.sin(path[:, 0]) * np.sin(path[:, 1])
    assert y[0] > 0 and y[-1] < 0
    assert np.min(path[:, 0]) < 0.1
    # The solution is the rod over the pole, centred on it: its ends at y = -+0.49.
    xyz = np.asarray(result.solution.xyz)
    assert xyz[0, 1] < -0.45 and xyz[-1, 1] > 0.45 and np.max(np.abs(xyz[:, 0])) < 1e-6
    assert bool(result.solution.converged)
    assert result.inner_solves <= 16


@pytest.mark.slow  # a second surface structure to compile (20 s); benchmarks/tether.py measures it too
def test_the_single_chart_stops_on_the_box_at_the_pole():
    """Without the atlas the same loop is stuck on the face u0 = margin next to the pole:
    status 1, not a minimum. The start is on the mirror line x = 0 (dE*/dv0 is rounding,
    d2E*/dv0^2 < 0), and the path from it over the single chart's pole depends on rounding:
    the closed-form geometry at XLA's optimisation level 0 (this suite's) ends instead on
    another stationary point of E* (1.1693e-4 at (0.4286, 4.5586), status 0, 30 inner
    solves; 1.1503e-4 is the minimum); the autodiff path, as this test was written for,
    and the closed form at the default level stop on the face (E* 3.445985e-4)."""
    surface = surfaces.ellipsoid(*AXES, atlas=False, closed_form=False)
    result = ec.optimize_tether(scene(surface=surface), N, warn=False)
    assert int(result.status) == _tether.BOUNDARY and not bool(result.converged)
    assert float(result.tether[0]) == pytest.approx(1e-3)


def central_difference(f, x, h):
    """Richardson-extrapolated central difference (error O(h^4))."""
    d1 = (f(x + h) - f(x - h)) / (2 * h)
    d2 = (f(x + 2 * h) - f(x - 2 * h)) / (4 * h)
    return (4 * d1 - d2) / 3


def _at(p, chart):
    """The scene with its tether at p in chart `chart` (held as the loop holds it: u
    encoded), heading along +y (the rod pointing over the z-pole's +y side), and the
    nodes of its solve (a start for the outer model's inner solve)."""
    sc = scene()
    tether = jnp.array([float(sc.surface.encode(chart, p[0])), p[1]])
    g = sc.surface.geometry(tether[0], tether[1])
    e_u = np.asarray(g.x_u) / np.linalg.norm(np.asarray(g.x_u))
    e_v = np.cross(np.asarray(g.normal), e_u)
    sc = eqx.tree_at(lambda s: (s.tether, s.heading), sc, (tether, jnp.asarray(math.atan2(e_v[1], e_u[1]))))
    sol = ec.solve(sc, N)
    assert bool(sol.converged), sol.message
    nodes = np.stack([np.asarray(sol.u), np.asarray(sol.v), np.asarray(sol.phi)], axis=1)
    nodes[0, :2] = np.asarray(tether)
    return sc, jnp.asarray(nodes)


# Tethers in the x-polar chart (its coordinates: the z-pole is (pi/2, pi/2)): on the +y
# side next to the pole, on the pole (a singular point of the surface's own chart), and
# across it off the meridian (no symmetry left).
ACROSS_THE_POLE = [(math.pi / 2, math.pi / 2 - 0.08), (math.pi / 2, math.pi / 2),
                   (math.pi / 2 + 0.05, math.pi / 2 + 0.1)]


def _model(q, chart=1):
    """E*, dE*/dp and d2E*/dp2 at tether q (chart `chart`) as the loop computes them."""
    options = _solve.entry_options(scene(), N, "newton", None, "fd2", {})
    sc, nodes = _at(q, chart)
    raw, _, energy, gradient, hessian, *_ = _tether_loop._inner(sc, sc.tether, nodes, options, atlas=True)
    assert int(raw["status"]) == 0
    return float(energy), np.asarray(gradient), np.asarray(hessian)


@pytest.mark.parametrize("p", ACROSS_THE_POLE, ids=["next-to", "on", "across"])
def test_outer_derivatives_across_the_pole_match_finite_differences(p):
    """In the chart the loop holds the tether in there: the outer model's dE*/dp and
    d2E*/dp2 (`_tether_model`, as the loop computes them) agree with central differences
    of E* (each a converged inner solve from the geodesic start at that tether, corrected
    as `ec.equilibrium_energy` corrects it) and of the model's gradient."""
    h = 1e-3
    e0, g0, h0 = _model(p)
    scale = np.max(np.abs(g0))
    assert scale > 1e-4  # a landscape with a slope here (the rod is off-centre)
    for i in range(2):
        def along(t, i=i):
            q = list(p)
            q[i] = t
            return q

        fd = central_difference(lambda t, i=i: _model(along(t))[0], p[i], h)
        assert abs(g0[i] - fd) <= 1e-6 * scale, (i, g0[i], fd)
        column = central_difference(lambda t, i=i: _model(along(t))[1], p[i], h)
        np.testing.assert_allclose(h0[:, i], column, atol=1e-5 * np.max(np.abs(h0)), err_msg=f"column {i}")


@pytest.mark.slow  # two more programs: E*'s correction and its reverse-mode gradient
@pytest.mark.parametrize("p", ACROSS_THE_POLE, ids=["next-to", "on", "across"])
def test_the_public_envelope_gradient_in_the_held_chart(p):
    """`ec.equilibrium_energy` with a tether in the x-polar chart (u encoded, as the loop
    holds it): its value and `jax.grad` are the loop's outer model's."""
    import jax

    e0, g0, _ = _model(p)
    sc, _ = _at(p, 1)
    energy, grad = jax.value_and_grad(lambda s: ec.equilibrium_energy(s, N))(sc)
    assert float(energy) == pytest.approx(e0, rel=1e-12)
    np.testing.assert_allclose(np.asarray(grad.tether), g0, rtol=1e-9, atol=1e-12 * np.max(np.abs(g0)))


def test_the_reported_chart_transform_is_exact():
    """Held in the x-polar chart, reported in the surface's own: the gradient J^T g and
    Hessian J^T H J + g . d2f (exact away from a minimum too) equal the outer model computed
    with the tether in the surface's own chart at the same point."""
    from elasticurve import _atlas

    options = _solve.entry_options(scene(), N, "newton", None, "fd2", {})
    p1 = ACROSS_THE_POLE[0]
    sc1, nodes = _at(p1, 1)
    _, _, e1, g1, h1, *_ = _tether_loop._inner(sc1, sc1.tether, nodes, options, atlas=True)
    chart, q, g, h, _ = _atlas.outer_in_primary(sc1.surface, sc1.tether, g1, h1, jnp.zeros(2))
    assert int(chart) == 0
    sc0, nodes0 = _at(np.asarray(q), 0)
    _, _, e0, g0, h0, *_ = _tether_loop._inner(sc0, sc0.tether, nodes0, options, atlas=True)
    assert float(e0) == pytest.approx(float(e1), rel=1e-12)
    np.testing.assert_allclose(g, g0, rtol=1e-8)
    np.testing.assert_allclose(h, h0, rtol=1e-6, atol=1e-8 * np.max(np.abs(np.asarray(h0))))
    # The second-order term matters here: J^T H J alone is off by far more.
    import jax

    def to_held(q0):
        u, v = sc1.surface.to_chart(jnp.ones((1,), jnp.int32), q0[:1], q0[1:])
        return jnp.concatenate([u, v])

    jac = np.asarray(jax.jacfwd(to_held)(jnp.asarray(q)))
    first_order = jac.T @ np.asarray(h1) @ jac
    assert np.max(np.abs(first_order - np.asarray(h0))) > 1e3 * np.max(np.abs(np.asarray(h - h0)))


def test_ends_held_in_the_own_chart_are_reported_on_the_host_as_the_program_reports_them():
    """Loops that held their tether in the surface's own chart throughout are reported in
    NumPy (`_atlas.ends_in_primary_on_host`, the transition being the identity): the same
    chart, coordinates (wrapped into [0, 2 pi)), gradient, Hessian, valley direction and path
    as the ends program gives them."""
    from elasticurve import _atlas

    surface = scene().surface
    rng = np.random.default_rng(7)
    starts, steps = 3, 5
    tether = np.stack([rng.uniform(0.3, 2.8, starts), rng.uniform(-1.0, 7.0, starts)], axis=1)
    gradient = rng.normal(size=(starts, 2))
    hessian = rng.normal(size=(starts, 2, 2))
    valley = np.array([[0.6, -0.8], [-0.6, 0.8], [0.0, 0.0]])
    path = np.stack([rng.uniform(0.3, 2.8, (starts, steps)), rng.uniform(-1.0, 7.0, (starts, steps))], axis=2)
    path[:, -2:] = np.nan  # unused slots
    ends = (surface, tether, gradient, hessian, valley, path)
    assert not np.any(_atlas.charts_on_host(surface, tether[:, 0]))
    assert not np.any(_atlas.charts_on_host(surface, path[..., 0]))
    on_host = _atlas.ends_in_primary_on_host(*ends)
    by_program = [np.asarray(a) for a in _atlas.loop_ends_in_primary(*ends)]
    for mine, theirs in zip(on_host, by_program, strict=True):
        assert mine.shape == theirs.shape
        np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=1e-12)
    assert np.all((on_host[1][:, 1] >= 0) & (on_host[1][:, 1] < 2 * math.pi))
    # A tether held in the x-polar chart is not in the own chart: the program reports it.
    assert _atlas.charts_on_host(surface, np.array([float(surface.encode(1, 1.0))]))[0] == 1


def test_a_tether_on_the_pole_is_reported_in_the_chart_it_is_held_in():
    """The surface's own chart is singular on its pole: a tether there keeps the held
    chart's coordinates (and says so); next to the pole it is reported in the own chart."""
    from elasticurve import _atlas

    surface = scene().surface
    g, h, d = jnp.array([1e-3, -2e-3]), jnp.array([[2.0, 0.1], [0.1, 1.0]]), jnp.array([0.0, 1.0])
    on_pole = jnp.array([float(surface.encode(1, math.pi / 2)), math.pi / 2])
    chart, q, g_q, h_q, d_q = _atlas.outer_in_primary(surface, on_pole, g, h, d)
    assert int(chart) == 1
    np.testing.assert_allclose(q, [math.pi / 2, math.pi / 2], atol=1e-15)
    np.testing.assert_allclose(g_q, g, atol=1e-15)
    np.testing.assert_allclose(h_q, h, atol=1e-15)
    np.testing.assert_allclose(d_q, d, atol=1e-15)
    near = jnp.array([float(surface.encode(1, math.pi / 2)), math.pi / 2 - 1e-3])
    chart, q, *_ = _atlas.outer_in_primary(surface, near, g, h, d)
    assert int(chart) == 0 and 0 < float(q[0]) < 2e-3 and float(q[1]) == pytest.approx(math.pi / 2)


def test_multi_start_over_the_pole_counts_the_mirror_minima(over_the_pole):
    """Heading pi points the rod over the pole to -y: its branch's minimum is the mirror
    image (tether at v0 = pi / 2); two distinct minima of equal energy."""
    result = ec.optimize_tether(scene(), N, headings=(0.0, math.pi), warn=False)
    assert np.all(np.asarray(result.starts.status) == _tether.CONVERGED)
    np.testing.assert_allclose(np.asarray(result.starts.energy), float(over_the_pole.energy), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(result.starts.tether[0]), np.asarray(over_the_pole.tether), atol=1e-9)
    assert float(result.starts.tether[1, 1]) == pytest.approx(math.pi / 2, abs=1e-6)
    assert result.n_distinct_minima == 2


def test_a_box_keeps_the_tether_in_the_own_chart():
    """A box is in the surface's own coordinates: the tether stays in that chart and in the
    box, and with the minimum outside it the loop stops on a face (status 1), the inner
    nodes in their own charts all along."""
    box = ((0.2, 1.0), (1.0, 2.0))
    result = ec.optimize_tether(scene(), N, box=box, warn=False)
    assert int(result.status) == _tether.BOUNDARY and not bool(result.converged)
    assert result.box == box and int(result.held_chart) == 0 and int(result.chart) == 0
    assert bool(np.any(np.asarray(result.on_boundary)))
    path = np.asarray(result.path.tether)
    assert np.all((path[:, 0] >= 0.2) & (path[:, 0] <= 1.0) & (path[:, 1] >= 1.0) & (path[:, 1] <= 2.0))
    assert float(result.energy) < float(result.path.energy[0])


def test_fresh_solves_need_a_box_on_an_atlas():
    """The scene's heading is an angle in the surface's own chart, which the loop leaves:
    fresh solves (from the scene's own start) are refused there, before any compile."""
    for kwargs in (dict(fresh_check=True), dict(probes=4)):
        with pytest.raises(ValueError, match="need a box"):
            ec.optimize_tether(scene(), N, **kwargs)
