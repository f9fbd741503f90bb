"""Atlases (issue 16): rods cross the poles of a parametrisation.

The sphere scenes share one compiled program (64 nodes, fd2, extensible, constant
curvatures); expected values are the closed forms of PHYSICS.md.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _atlas, _tether, surfaces

NODES = 64


def great_circle_energy(kbar, h):
    """PHYSICS.md: extensible great-circle arc, E = (1 - x)^2 + c (1 - kbar x)^2."""
    c = h**2 / 3.0
    x = (1.0 + c * kbar) / (1.0 + c * kbar**2)
    return (1.0 - x) ** 2 + c * (1.0 - kbar * x) ** 2


def issue_scene(heading=math.pi, surface=None):
    """The issue's rod: kappa 0.5, length 2, gamma 0.05 (h = W = 0.1), tether (0.05, 0)."""
    return ec.Scene(surface=surfaces.sphere() if surface is None else surface,
                    reference=ec.ReferenceCurve(kappa=0.5, length=2.0), rod=ec.Rod(gamma=0.05),
                    tether=(0.05, 0.0), heading=heading)


@pytest.fixture(scope="module")
def over_the_pole():
    return ec.solve(issue_scene(), nodes=NODES)


def test_the_issue_rod_heading_over_the_pole_is_the_great_circle(over_the_pole):
    sol = over_the_pole
    assert bool(sol.converged), sol.message
    assert float(sol.energy) == pytest.approx(great_circle_energy(0.5, 0.1), rel=1e-9)
    xyz = np.asarray(sol.xyz)
    # Over the pole: from x > 0 to x < 0 on the meridian plane y = 0, a node within 0.02 of it.
    assert xyz[0, 0] > 0 > xyz[-1, 0] and np.max(xyz[:, 2]) > math.cos(0.02)
    # A great circle: every point lies on a plane through the centre (the heading is free,
    # and every great circle through the tether has this energy).
    # fd2 off the plane: its stencils are evaluated in the charts of their nodes, so the
    # discrete energy is not exactly invariant under the rotations about the tether and its
    # minimiser is a great circle to O(ds^2) = 1e-3 only (measured 6.2e-6 here, 3.9e-7
    # before the atlas retraction, which ends on another member of the family).
    assert np.linalg.svd(xyz, compute_uv=False)[-1] < 2e-5
    assert np.all(np.isfinite(np.asarray(sol.u))) and np.all(np.isfinite(np.asarray(sol.stretch)))


def test_energy_and_fields_do_not_depend_on_the_chart(over_the_pole):
    sol, scene = over_the_pole, issue_scene()
    surface = scene.surface
    u1, v1 = surface.chart_coordinates(sol.u, sol.v, chart=1)
    # The chart-1 coordinates describe the same points ...
    np.testing.assert_allclose(np.asarray(surface.positions(surface.encode(1, u1), v1)), np.asarray(sol.xyz),
                               atol=1e-14)
    e0 = float(ec.energy(scene, sol.u, sol.v, sol.phi))
    e1 = float(ec.energy(scene, u1, v1, sol.phi, chart=1))
    assert e0 == pytest.approx(float(sol.energy), rel=1e-12)
    assert e1 == pytest.approx(e0, rel=1e-12)
    f0 = ec.curve_fields(scene, sol.u, sol.v, sol.phi)
    f1 = ec.curve_fields(scene, u1, v1, sol.phi, chart=1)
    for name in ("xyz", "stretch", "k_g", "k_n", "tau_g", "axial_stress", "u", "v", "phi"):
        # k_g is a second difference over ds^2 = 1e-3 of coordinates carried through the
        # transition maps (rounding 1e-15): 3.3e-12 apart on this geodesic (k_g ~ 1e-12).
        np.testing.assert_allclose(np.asarray(f1[name]), np.asarray(f0[name]), rtol=1e-12,
                                   atol=1e-11 if name == "k_g" else 1e-12, err_msg=name)
    np.testing.assert_allclose(np.asarray(f0["stretch"]), np.asarray(sol.stretch), rtol=1e-12)


def test_curves_away_from_the_poles_see_only_the_primary_chart():
    """Where no node needs another chart, the atlas energy is the single chart's energy."""
    scene = issue_scene(surface=surfaces.sphere()).replace(tether=(1.0, 0.3))
    plain = scene.replace(surface=surfaces.sphere(atlas=False))
    s = np.linspace(0.0, 2.0, NODES)
    u, v, phi = 1.0 + 0.2 * np.sin(s), 0.3 + s, -0.5 + 0.1 * s
    assert float(ec.energy(scene, u, v, phi)) == pytest.approx(float(ec.energy(plain, u, v, phi)), rel=1e-14)
    # ... and over the pole (u < 0 reflects through it), the single chart's energy is
    # NaN at a node on the pole while the atlas carries the curve on.
    u_pole = np.linspace(0.5, -0.5, 9)
    assert np.isnan(float(ec.energy(plain, u_pole, np.zeros(9), np.zeros(9))))
    assert np.isfinite(float(ec.energy(scene, u_pole, np.zeros(9), np.zeros(9))))


def test_a_tether_azimuth_past_pi_is_kept_as_given():
    """The inverse maps give azimuths in (-pi, pi]; a tether at v0 = 4 (or wrapped into
    [0, 2 pi) by the tether loop) must keep its own value at the pinned node, else the edge
    to node 1 spans 2 pi in v (the start was unresolved, status 8, before)."""
    scene = issue_scene(heading=0.3).replace(tether=(1.0, 4.0))
    sol = ec.solve(scene, nodes=NODES)
    assert bool(sol.converged), sol.message
    assert float(sol.energy) == pytest.approx(great_circle_energy(0.5, 0.1), rel=1e-9)
    assert float(sol.v[0]) == 4.0 and abs(float(sol.v[1]) - 4.0) < 0.1


def test_a_circle_of_polar_radius_005_round_the_pole():
    t = 0.05
    length = 2.0 * math.pi * math.sin(t)
    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.0 / math.sin(t), length=length),
                     ec.Rod(gamma=0.05), tether=(t, 0.0), heading=math.pi / 2)
    s = ec.node_positions(NODES, length)
    latitude = np.stack([np.full(NODES, t), s / math.sin(t), np.full(NODES, -t)], axis=1)
    for sol in (ec.solve(scene, nodes=NODES), ec.solve(scene, nodes=NODES, init=latitude)):
        assert bool(sol.converged), sol.message
        assert float(sol.energy) < 1e-12  # compatible: a circle of geodesic radius t
        xyz = np.asarray(sol.xyz)
        # The points lie on a plane xyz . c = cos t, |c| = 1 (a circle of polar radius t
        # about c); from the latitude start c is the pole itself.
        centre, *_ = np.linalg.lstsq(xyz, np.ones(NODES), rcond=None)
        centre_norm = np.linalg.norm(centre)
        assert 1.0 / centre_norm == pytest.approx(math.cos(t), abs=1e-7)
        assert np.max(np.abs(xyz @ centre / centre_norm - 1.0 / centre_norm)) < 1e-7
    assert centre[2] / centre_norm > math.cos(0.01)


def test_a_rod_of_length_20_wraps_through_both_poles():
    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=0.5, length=20.0), ec.Rod(h=0.1, W=0.1),
                     tether=(math.pi / 2, 0.0), heading=0.0)
    sol = ec.solve(scene, nodes=NODES)
    assert bool(sol.converged), sol.message
    assert float(sol.energy) == pytest.approx(great_circle_energy(0.5, 0.1), rel=1e-9)
    z = np.asarray(sol.xyz)[:, 2]
    assert z.max() > 0.99 and z.min() < -0.99  # 3.2 turns, through both poles


def test_a_tether_next_to_the_pole_heading_round_it():
    """test_stability's unresolved start (status 8 on the single chart) converges."""
    scene = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.2, tau=0.1), ec.Rod(gamma=0.1, nu=0.5),
                     tether=(1e-6, 0.0), heading=math.pi / 2)
    sol = ec.solve(scene, nodes=NODES)
    assert bool(sol.converged), sol.message
    assert 0.0 < float(sol.energy) < 1e-2


@pytest.mark.slow  # compile-bound: a scene structure of its own (about 20 s with an empty cache)
def test_an_ellipsoid_rod_over_the_pole():
    surface = surfaces.ellipsoid(1.0, 1.2, 0.8)
    scene = issue_scene(surface=surface)
    sol = ec.solve(scene, nodes=32)
    assert bool(sol.converged), sol.message
    xyz = np.asarray(sol.xyz)
    assert xyz[0, 0] > 0 > xyz[-1, 0]  # over the pole (0, 0, 0.8)
    np.testing.assert_allclose((xyz**2 / np.array([1.0, 1.44, 0.64])).sum(axis=1), 1.0, atol=1e-12)
    u1, v1 = surface.chart_coordinates(sol.u, sol.v, chart=1)
    assert float(ec.energy(scene, u1, v1, sol.phi, chart=1)) == pytest.approx(float(sol.energy), rel=1e-12)


@pytest.mark.slow  # 15 s of compiling (a revolution surface's own programs)
def test_surfaces_of_revolution_and_the_sphere_agree():
    """revolution(R = 1) is the sphere in the same two charts: the same energy of the same
    nodes (autodiff geometry against the sphere's closed form); a pear shape's energy
    does not depend on the chart the curve is given in."""
    unit = surfaces.revolution(lambda c: 1.0 + 0.0 * c)
    s = np.linspace(0.0, 2.0, 16)
    u, v, phi = 0.4 - s, 0.2 + 0.0 * s, -0.5 + 0.3 * s  # over the pole u = 0
    reference, rod = ec.ReferenceCurve(kappa=0.7, tau=0.2, length=2.0), ec.Rod(gamma=0.1)
    on_sphere = ec.Scene(surfaces.sphere(), reference, rod, tether=(0.4, 0.2))
    e_sphere = float(ec.energy(on_sphere, u, v, phi))
    assert np.isfinite(e_sphere)
    assert float(ec.energy(on_sphere.replace(surface=unit), u, v, phi)) == pytest.approx(e_sphere, rel=1e-12)
    pear = surfaces.revolution(lambda c, e: 1.0 + e * c**2 + 0.1 * e * c**3, {"e": 0.3})
    scene = on_sphere.replace(surface=pear)
    u1, v1 = pear.chart_coordinates(u, v, chart=1)
    e0 = float(ec.energy(scene, u, v, phi))
    assert np.isfinite(e0) and e0 != pytest.approx(e_sphere, rel=1e-3)
    assert float(ec.energy(scene, u1, v1, phi, chart=1)) == pytest.approx(e0, rel=1e-12)


def test_the_revolution_surfaces_second_chart_is_its_x_polar_parametrisation():
    """The x-polar chart is the cyclic rotation of the primary reading its cosine off d_y:
    its geometry is that of X_1 = R((P d)_z) P d, d the z-polar direction, by autodiff of
    X_1 itself, and the internal entry of surface.params carries no gradient."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    def radius(c, e):
        return 1.0 + e * c**2 + 0.1 * e * c**3

    pear = surfaces.revolution(radius, {"e": 0.3})

    def x_polar(u, v):
        d = jnp.stack([jnp.cos(u), jnp.sin(u) * jnp.cos(v), jnp.sin(u) * jnp.sin(v)])
        return radius(d[2], 0.3) * d

    u, v = jnp.array([0.3, 1.0, 2.0, 2.9]), jnp.array([0.1, 0.5, 4.0, -2.0])
    geometry = jax.jit(lambda surface, u, v: surface.geometry(u, v))  # one program, not op by op
    mapped = geometry(pear, pear.encode(1, u), v)
    direct = geometry(ec.Surface(x_polar), u, v)
    for name in ("position", "x_u", "x_v", "normal", "a_uu", "a_uv", "a_vv", "b_uu", "b_uv", "b_vv"):
        np.testing.assert_allclose(np.asarray(getattr(mapped, name)), np.asarray(getattr(direct, name)),
                                   rtol=0, atol=1e-14, err_msg=name)
    internal = next(key for key in pear.params if key != "e")
    def curvature_sum(params):
        surface = eqx.tree_at(lambda s: s.params, pear, params)
        return jnp.sum(surface.geometry(surface.encode(1, u), v).b_uu)

    grad = jax.jit(jax.grad(curvature_sum))(dict(pear.params))
    assert float(grad[internal]) == 0.0 and float(grad["e"]) != 0.0


def test_charts_are_checked_when_a_surface_is_built():
    with pytest.raises(ValueError, match="needs inverse"):
        ec.Surface(lambda u, v: jnp_stack(u, v), charts=(ec.Chart(matrix=lambda: np.eye(3)),),
                   domain=((0.0, 1.0), None))
    with pytest.raises(ValueError, match="finite u-domain"):
        ec.Surface(lambda u, v: jnp_stack(u, v), inverse=lambda x, y, z: (x, y),
                   charts=(ec.Chart(matrix=lambda: np.eye(3)),))
    with pytest.raises(ValueError, match="charts\\[0\\] must be an elasticurve Chart"):
        ec.Surface(lambda u, v: jnp_stack(u, v), inverse=lambda x, y, z: (x, y), charts=("x",),
                   domain=((0.0, 1.0), None))
    with pytest.raises(ValueError, match="chart must be a chart index"):
        surfaces.sphere().chart_coordinates(0.5, 0.0, chart=3)
    with pytest.raises(ValueError, match="charts\\[1\\] of surface .* must have curves_only=True"):
        ec.Surface(lambda u, v: jnp_stack(u, v), inverse=lambda x, y, z: (x, y), domain=((0.0, 1.0), None),
                   charts=(ec.Chart(matrix=lambda: np.eye(3), curves_only=True), ec.Chart(matrix=lambda: np.eye(3))))
    with pytest.raises(ValueError, match="curves_only must be True or False"):
        ec.Chart(matrix=lambda: np.eye(3), curves_only=1)


def jnp_stack(u, v):
    return jnp.stack([u, v, 0.0 * u])


@pytest.mark.slow
def test_tether_derivatives_next_to_a_pole():
    """E* of the issue's rod, whose nodes use both charts: the sphere's symmetry makes it the
    same for every tether, so its envelope gradient (in eq.51's tether coordinates) vanishes,
    and E* itself does not change when the tether moves 0.01 towards the pole."""
    import jax

    scene = issue_scene()
    energy, grad = jax.value_and_grad(lambda sc: ec.equilibrium_energy(sc, nodes=NODES))(scene)
    assert float(energy) == pytest.approx(great_circle_energy(0.5, 0.1), rel=1e-9)
    assert np.max(np.abs(np.asarray(grad.tether))) < 1e-10
    moved = float(ec.equilibrium_energy(scene.replace(tether=(0.04, 0.3)), nodes=NODES))
    assert moved == pytest.approx(float(energy), rel=1e-9)


@pytest.mark.slow
def test_a_sweep_over_headings_crosses_the_pole_as_solve_does():
    scene = issue_scene()
    headings = np.array([0.0, math.pi / 2, math.pi])
    result = ec.sweep(scene, {"heading": headings}, nodes=NODES, progress=False)
    assert np.all(np.asarray(result.converged))
    np.testing.assert_allclose(np.asarray(result.energy), great_circle_energy(0.5, 0.1), rtol=1e-9)
    for i, heading in enumerate(headings):
        sol = ec.solve(scene.replace(heading=heading), nodes=NODES)
        assert float(result.energy[i]) == pytest.approx(float(sol.energy), rel=1e-12)
        np.testing.assert_allclose(np.asarray(result.fields["u"][i]), np.asarray(sol.u), atol=1e-9)


def test_a_curve_held_in_a_stale_chart_is_reported_and_finished():
    """`_solve.rechart` (the report's check, and the test between `ec.solve`'s passes): the
    issue rod's Chebyshev curve held in its own chart is settled; held in the x-polar chart,
    which the rule does not give it, it would move. The sweep's finishing step solves such
    an element again from its nodes with `ec.solve`'s programs (the programs of the test
    above): the solve's own energy."""
    from elasticurve import _solve, _sweep

    scene = issue_scene()
    sol = ec.solve(scene, nodes=16, discretisation="chebyshev")
    options = _solve.make_options(16, "newton", "chebyshev", scene=scene)
    problem = _solve.problem_of(scene, options)
    nodes = jnp.asarray(sol.nodes)

    def moved(chart):
        held = _atlas.chart_values(problem, nodes)
        if chart is not None:  # every node carried into `chart`, the tether's too
            u, v = problem.surface.to_chart(jnp.full(16, chart, jnp.int32), held[:, 0], held[:, 1], keep=False)
            held = held.at[:, 0].set(u).at[:, 1].set(v)
        objective = _solve.objective_of_charted(problem, held, options)
        return bool(_solve.rechart(problem, objective, objective.tether_values)[1])

    assert not moved(None) and moved(1)
    out = {k: np.array(v)[None] for k, v in (("u", sol.u), ("v", sol.v), ("phi", sol.phi))}  # writable
    out.update(status=np.array([1]), iterations=np.array([5]), energy=np.array([0.0]))
    batched = jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[None], scene)
    _sweep._finish_recharted(out, batched, options, 1, ("u", "v", "phi"), 200)
    again = ec.solve(scene, nodes=16, discretisation="chebyshev", init=sol.nodes)
    assert int(out["status"][0]) == 0 and float(out["energy"][0]) == float(again.energy)
    assert float(again.energy) == pytest.approx(float(sol.energy), rel=1e-12)
    assert int(out["iterations"][0]) == 5 + int(again.iterations)  # the pass's and the finish's


@pytest.mark.slow  # the batched engine's own programs (~15 s of compiling)
def test_a_batched_sweep_re_charts_as_solve_does(monkeypatch):
    """The batched engine runs each element in the charts of its start (one pass of
    `ec.solve`'s minimisation). Two of these Chebyshev rods end in charts the rule no longer
    gives their curves; their report says so (status 1 before the budget, as a solve whose
    passes ran out), and the sweep finishes them from their nodes with ec.solve's programs.
    Before, they stayed converged in the stale chart, 1.3e-7 from ec.solve's energy (on a
    pear rod, 11 % above it)."""
    scene = issue_scene().replace(reference=ec.ReferenceCurve(kappa=0.5, tau=0.3, length=2.0))
    headings = np.array([0.0, 3 * math.pi / 4, 7 * math.pi / 4])
    batched = ec.sweep(scene, {"heading": headings}, nodes=16, discretisation="chebyshev", engine="batched",
                       progress=False)
    for i, heading in enumerate(headings):
        sol = ec.solve(scene.replace(heading=heading), nodes=16, discretisation="chebyshev")
        assert bool(sol.converged) and bool(batched.converged[i]), sol.message
        assert float(batched.energy[i]) == pytest.approx(float(sol.energy), rel=1e-12)
        assert int(batched.iterations[i]) == int(sol.iterations)
    # The report alone, without the sweep's finishing step: the two rods' status.
    from elasticurve import _sweep

    monkeypatch.setattr(_sweep, "_finish_recharted", lambda *args: (0.0, 0.0, 0))
    bare = ec.sweep(scene, {"heading": headings}, nodes=16, discretisation="chebyshev", engine="batched",
                    progress=False, warn=False)
    assert list(np.asarray(bare.status)) == [0, 1, 1]
    assert np.all(np.asarray(bare.iterations)[1:] < np.asarray(batched.iterations)[1:])


def _pear_radius(c, e):
    return 1.0 + e * c**2 + 0.1 * e * c**3


@pytest.mark.slow  # a revolution surface's own programs (30-60 s of compiling)
def test_a_pear_rod_over_the_pole_converges():
    """The issue's rod on a pear shape, heading over the pole: its nodes span both charts,
    and Newton's retraction now marches each edge in its second node's chart (it was off
    across charts, so the stiff stretch made the line search crawl: the iteration limit,
    200, at E = 5.2750e-4; 247 iterations with a budget of 1000, to 5.24326075906e-4).
    Converged (certified), and the energy of the solution re-charted by the rule is the
    solve's."""
    pear = surfaces.revolution(_pear_radius, {"e": 0.3})
    scene = issue_scene(surface=pear)
    sol = ec.solve(scene, nodes=32)
    assert bool(sol.converged), sol.message
    assert int(sol.iterations) <= 80
    assert float(ec.energy(scene, sol.u, sol.v, sol.phi)) == pytest.approx(float(sol.energy), rel=1e-12)


def test_a_whole_curve_from_the_pole_to_the_equator_lies_in_the_third_chart():
    """The issue's rod heading over the pole (it ends 22 degrees from the x-axis): a whole
    Chebyshev or spline curve comes near a singular point of both polar charts, and lies in
    the sphere's third chart (poles on the y-axis) with every node's quality above 0.9.
    Held in the better of the other two, Chebyshev at 16 nodes stopped with status 8 and NaN,
    the spline at 32 nodes converged to a wrong energy (5 % high) and at 64 stopped with
    status 8. Now each is the great circle of PHYSICS.md to rounding in two iterations; the
    nodes come back in eq.51's chart, and `ec.energy` of them is the solve's. fd2's nodes
    never take the third chart (`Chart(curves_only=True)`)."""
    scene = issue_scene()
    surface = scene.surface
    assert surface.chart_count == 3 and surface.node_chart_count == 2
    sol = ec.solve(scene, nodes=16, discretisation="chebyshev")
    assert bool(sol.converged), sol.message
    assert float(sol.energy) == pytest.approx(great_circle_energy(0.5, 0.1), rel=1e-12)
    xyz = jnp.asarray(sol.xyz)
    assert int(_atlas.curve_chart(surface, xyz)) == 2
    assert float(jnp.min(surface.chart_qualities(xyz)[2])) > 0.9
    assert float(jnp.max(jnp.min(surface.chart_qualities(xyz)[:2], axis=1))) < 0.5  # both others poor
    assert (float(sol.u[0]), float(sol.v[0])) == pytest.approx((0.05, 0.0), abs=1e-12)
    again = ec.energy(scene, sol.u, sol.v, sol.phi, discretisation="chebyshev")
    assert float(again) == pytest.approx(float(sol.energy), rel=1e-12)
    assert int(jnp.max(surface.best_charts(xyz))) <= 1


@pytest.mark.slow  # spline programs on the sphere (~10 s of compiling)
@pytest.mark.parametrize("nodes", [32, 64])
def test_a_spline_from_the_pole_to_the_equator_is_the_great_circle(nodes):
    """The spline on the rod of the test above (before the third chart: 5 % high at 32
    nodes with a converged status, status 8 at 64)."""
    sol = ec.solve(issue_scene(), nodes=nodes, discretisation="spline")
    assert bool(sol.converged), sol.message
    assert float(sol.energy) == pytest.approx(great_circle_energy(0.5, 0.1), rel=1e-12)


def sphere_rod(tether, heading=math.pi / 2, surface=None):
    """kappa 1.2, tau 0.1, length 1, gamma 0.1: on the sphere E* is the same at every tether."""
    return ec.Scene(surfaces.sphere() if surface is None else surface, ec.ReferenceCurve(kappa=1.2, tau=0.1),
                    ec.Rod(gamma=0.1, nu=0.5), tether=tether, heading=heading)


def test_a_chebyshev_curve_next_to_the_pole_lies_in_the_best_chart():
    """Chebyshev keeps the whole curve in one chart. Leaving the sphere's pole sideways in
    the polar chart, the curve winds round the pole in (u, v), which its polynomials cannot
    follow: in that chart this solve converged to a wrong 1.09e-2 (2.42e-2 with 14 nodes,
    against 1.175e-6). The tether's best chart holds it; E*, rotation invariant, then
    matches a tether far from the pole, ec.energy of the nodes matches the solve, and u, v
    come back in eq.51's chart."""
    near = ec.solve(sphere_rod((0.01, 0.0)), nodes=16, discretisation="chebyshev")
    far = ec.solve(sphere_rod((1.0, 0.0)), nodes=16, discretisation="chebyshev")
    assert bool(near.converged), near.message
    assert bool(far.converged), far.message
    assert float(near.energy) == pytest.approx(float(far.energy), rel=1e-9)
    again = ec.energy(sphere_rod((0.01, 0.0)), near.u, near.v, near.phi, discretisation="chebyshev")
    assert float(again) == pytest.approx(float(near.energy), rel=1e-12)
    assert (float(near.u[0]), float(near.v[0])) == pytest.approx((0.01, 0.0), abs=1e-12)
    # The iteration limit's message names a flat direction only at a rounding-level eigenvalue.
    import equinox as eqx

    def stopped(eigenvalue):
        return eqx.tree_at(lambda sol: (sol.status, sol.min_eigenvalue), near, (np.asarray(1), np.asarray(eigenvalue)))

    # 16 nodes: nearly zero below 1e-3 16^-4 = 1.5e-8 (the weakest physical mode ~16^-4).
    assert "nearly zero" in stopped(-3e-15).message and stopped(1e-9).slides_along_a_flat_direction
    assert not stopped(1e-6).slides_along_a_flat_direction and "nearly zero" not in stopped(1e-6).message
    assert not near.slides_along_a_flat_direction


@pytest.mark.slow  # spline programs on the sphere at two node counts (~20 s of compiling)
def test_a_spline_rod_on_the_sphere_holds_its_heading_and_converges_at_fourth_order():
    """Rotation about the tether is a symmetry of the sphere that the spline's energy breaks
    only below the Hessian's rounding; Newton slid along it to the iteration limit (200
    iterations, status 1, on this scene). Holding the tether heading on an umbilic surface
    (`Objective.holds_heading`) leaves no flat direction: the solve converges in a few
    iterations, a continuation from its nodes does not move them, and E* converges at
    fourth order to Chebyshev's, which is the same at every tether and heading."""
    scene = sphere_rod((0.5, 0.0), heading=1.0)
    limit = ec.solve(sphere_rod((1.0, 0.0)), nodes=16, discretisation="chebyshev")
    assert bool(limit.converged), limit.message
    errors = []
    for nodes in (32, 64):
        spline = ec.solve(scene, nodes=nodes, discretisation="spline")
        assert bool(spline.converged) and int(spline.iterations) <= 20, spline.message
        errors.append(abs(float(spline.energy) - float(limit.energy)) / float(limit.energy))
    # Measured: 2.7e-5 and 1.3e-6 of an E* of 1.2e-6 (order 4.4; 7.1e-8 at 128 nodes).
    assert errors[1] < 5e-6
    assert math.log2(errors[0] / errors[1]) > 3.8, errors
    again = ec.solve(scene, nodes=64, discretisation="spline", init=spline.nodes)
    assert bool(again.converged) and int(again.iterations) <= 2, again.message
    np.testing.assert_allclose(np.asarray(again.nodes), np.asarray(spline.nodes), rtol=0, atol=1e-9)
    fd2 = ec.solve(scene, nodes=64)
    assert bool(fd2.converged), fd2.message
    assert float(spline.energy) == pytest.approx(float(fd2.energy), rel=1e-3)
    # E*'s correction and gradient work in the same unknowns: with Delta along the free
    # heading the correction moved E* by 1.4e-7 of itself and dE*/dkappa was 3e-6 off.
    import jax

    def estar(kappa):
        return ec.equilibrium_energy(scene.replace(reference=ec.ReferenceCurve(kappa=kappa, tau=0.1)), nodes=64,
                                     discretisation="spline")

    assert float(estar(1.2)) == pytest.approx(float(spline.energy), rel=1e-11)
    step = 1e-4
    central = (float(estar(1.2 + step)) - float(estar(1.2 - step))) / (2 * step)
    assert float(jax.grad(estar)(1.2)) == pytest.approx(central, rel=1e-7)


def test_the_tether_model_is_the_held_headings():
    """Where Chebyshev (or the spline) holds the tether heading on the sphere, the tether
    loop's model is that of the held problem (`_envelope._held_heading`): corrected E*, its
    gradient (zero: the sphere's E* is the same at every tether) and the tangent dx*/dp,
    which matches central differences of the inner solutions. The model was the free
    heading's, from a Hessian that is singular along the rotation about the tether: on
    this rod its gradient was 2.6e-9 (2e-3 of E*), its tangent 1.7 off the differences,
    and the loop ran to its step limit (30 inner solves; now 1)."""
    from elasticurve import _solve, _tether_loop

    p = np.array([1.0, 0.0])
    options = _solve.entry_options(sphere_rod(p), 16, "newton", None, "chebyshev", {})

    def inner(q):  # (raw, nodes, E*, dE*/dp, d2E*/dp2, dx*/dp, floor, noise)
        return _tether_loop._inner(sphere_rod(q), q, None, options)

    raw, _, energy, gradient, _, tangent, _, _ = inner(p)
    assert int(raw["status"]) == 0
    sol = ec.solve(sphere_rod(p), nodes=16, discretisation="chebyshev")
    assert float(energy) == pytest.approx(float(sol.energy), rel=1e-12)
    assert np.max(np.abs(np.asarray(gradient))) < 1e-9 * float(energy)  # measured 4e-11 of it
    eps = 1e-4
    central = np.stack([(inner(p + eps * e)[1] - inner(p - eps * e)[1]).reshape(-1) / (2 * eps) for e in np.eye(2)],
                       axis=1)
    np.testing.assert_allclose(np.asarray(tangent), central, atol=1e-6)
    result = ec.optimize_tether(sphere_rod(p), 16, discretisation="chebyshev", warn=False)
    assert result.inner_solves <= 2 and int(result.status) in (_tether.CONVERGED, _tether.VALLEY), result.message


@pytest.mark.slow  # spline programs on the sphere: E*, its gradient and the tether model (~15 s)
def test_the_held_heading_s_reaction_is_in_the_tether_gradient():
    """Where the spline holds the tether heading (an umbilic surface), E* is a minimum under
    a condition that moves with the tether: its tether derivative has the condition's
    reaction (the multiplier times the condition's derivative, `_envelope._surrogate`).
    Without it, on this sphere rod, dE*/du0 was -9.6e-8 and dE*/dv0 9.4e-8, where central
    differences give -1.077e-9 and 0 (E* does not change with v0: a rotation about the
    sphere's axis at a fixed heading). The tether loop then wandered for 29 inner solves
    and stalled."""
    def scene(u0, v0):
        return ec.Scene(ec.surfaces.sphere(), ec.ReferenceCurve(kappa=0.8, tau=0.3, length=1.5), ec.Rod(gamma=0.1),
                        tether=(u0, v0), heading=0.7)

    def estar(sc):
        return ec.equilibrium_energy(sc, 32, discretisation="spline", rtol=1e-15, max_iterations=400)

    gradient = np.asarray(jax.grad(estar)(scene(1.0, 0.4)).tether)
    h = 1e-3  # fourth-order central differences (at 3e-4 the same to 1e-16)
    along_u = [float(estar(scene(1.0 + k * h, 0.4))) for k in (-2, -1, 1, 2)]
    along_v = [float(estar(scene(1.0, 0.4 + k * h))) for k in (-2, -1, 1, 2)]
    central = [(8 * (e[2] - e[1]) - (e[3] - e[0])) / (12 * h) for e in (along_u, along_v)]
    # Measured: -1.076827e-9 against -1.076897e-9 (the held direction's derivative is the
    # start's shot's, which the solve's fitted start matches to its sampling), and -2.9e-14
    # (4.5e-13 with the held direction's value in the condition, `_envelope.held_condition`).
    assert gradient[0] == pytest.approx(central[0], rel=5e-4)
    assert abs(central[1]) < 1e-15 and abs(gradient[1]) < 1e-4 * abs(central[0])
    # The tether loop's model is the held problem's too (`_envelope._held_heading`). It was
    # the free heading's: E* 7e-7 off, dE*/dp (9.3e-8, -9.4e-8), the tangent 0.057 off.
    from elasticurve import _solve, _tether_loop

    options = _solve.entry_options(scene(1.0, 0.4), 32, "newton", None, "spline",
                                   dict(rtol=1e-15, max_iterations=400))

    def model(q):  # (raw, nodes, E*, dE*/dp, d2E*/dp2, dx*/dp, floor, noise)
        return _tether_loop._inner(scene(*q), np.asarray(q), None, options)

    p = np.array([1.0, 0.4])
    _, _, energy, model_gradient, hessian, tangent, _, _ = model(p)
    assert float(energy) == pytest.approx(float(estar(scene(1.0, 0.4))), rel=1e-12)
    # equal to the gradient's rounding (3e-14 here: the two read it from different sums)
    np.testing.assert_allclose(np.asarray(model_gradient), gradient, rtol=0, atol=1e-4 * abs(central[0]))
    eps = 1e-4
    moved = [(model(p + eps * e), model(p - eps * e)) for e in np.eye(2)]
    differences = np.stack([(np.asarray(a[3]) - np.asarray(b[3])) / (2 * eps) for a, b in moved], axis=1)
    # measured 2.8704e-9 against 2.8795e-9: the held direction's derivative again
    assert float(hessian[0, 0]) == pytest.approx(differences[0, 0], rel=1e-2)
    others = np.array([[False, True], [True, True]])  # all but [0, 0], at rounding
    np.testing.assert_allclose(np.asarray(hessian)[others], differences[others], rtol=0,
                               atol=1e-3 * abs(differences[0, 0]))
    nodes = np.stack([(a[1] - b[1]).reshape(-1) / (2 * eps) for a, b in moved], axis=1)
    np.testing.assert_allclose(np.asarray(tangent), nodes, atol=1e-4)  # measured 1.7e-5
    result = ec.optimize_tether(scene(1.0, 0.4), 32, discretisation="spline", warn=False)
    assert int(result.status) in (_tether.CONVERGED, _tether.VALLEY), result.message
    assert float(result.energy) <= float(energy)


@pytest.mark.slow  # an ellipsoid chebyshev program, E*, its gradient and the tether model (~15 s)
def test_tether_derivatives_from_the_best_chart_are_in_the_scenes_coordinates():
    """Near the ellipsoid's pole a Chebyshev curve is pinned in the other chart: the outer
    model's gradient and Hessian (chain rule through the transition map) and jax.grad of
    E* are derivatives in the scene's own tether coordinates, as central differences are."""
    import jax

    from elasticurve import _solve, _tether_loop

    surface = surfaces.ellipsoid(1.0, 1.3, 0.8)
    p = np.array([0.05, 0.3])

    def scene(q):
        return sphere_rod(q, heading=1.0, surface=surface)

    def e_star(q):
        return ec.equilibrium_energy(scene(q), nodes=16, discretisation="chebyshev")

    options = _solve.entry_options(scene(p), 16, "newton", None, "chebyshev", {})

    def model(q):  # (E*, dE*/dp, d2E*/dp2) from the tether loop's outer model
        _, _, energy, gradient, hessian, *_ = _tether_loop._inner(scene(q), q, None, options)
        return float(energy), np.asarray(gradient), np.asarray(hessian)

    energy, gradient, hessian = model(p)
    eps = 1e-4
    steps = eps * np.eye(2)
    central = np.array([(float(e_star(p + d)) - float(e_star(p - d))) / (2 * eps) for d in steps])
    np.testing.assert_allclose(gradient, central, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.grad(e_star)(p)), gradient, rtol=1e-9, atol=1e-15)
    second = np.stack([(model(p + d)[1] - model(p - d)[1]) / (2 * eps) for d in steps], axis=1)
    np.testing.assert_allclose(hessian, second, rtol=1e-5, atol=1e-10)
    # dx*/dp in the loop's node values (eq.51's chart) though the curve is in the other one.
    tangent = np.asarray(_tether_loop._inner(scene(p), p, None, options)[5])
    nodes = [_tether_loop._inner(scene(q), q, None, options)[1].reshape(-1) for q in (p + steps[0], p - steps[0])]
    np.testing.assert_allclose(tangent[:, 0], (nodes[0] - nodes[1]) / (2 * eps), rtol=2e-5, atol=1e-6)


@pytest.mark.slow  # ellipsoid programs of Chebyshev and fd2 (~20 s of compiling)
def test_a_chebyshev_start_past_the_pole_takes_the_chart_its_whole_curve_needs():
    """A random ellipsoid rod (random_scenes.py, seed 1, scene 16) whose start passes next
    to the pole of eq.51's chart, though its tether and its minimum do not: the whole curve
    takes the other chart for the start and the primary one again after the first pass.
    Before, status 8 (the start not resolved in the primary chart). The result is the
    minimum that Chebyshev reaches from fd2's solution."""
    scene = ec.Scene(surfaces.ellipsoid(1.1534226551750766, 0.7150505394718394, 1.1442144039490567),
                     ec.ReferenceCurve(kappa=-0.17163332978851487, tau=-0.3488627488586574,
                                       length=2.7625064270453237),
                     ec.Rod(gamma=0.02471163971045964, nu=-0.057192858720391426),
                     tether=(2.7289960336172197, 1.7936309312162055), heading=6.277064745309887)
    own = ec.solve(scene, nodes=16, discretisation="chebyshev")
    assert bool(own.converged), own.message
    fd2 = ec.solve(scene, nodes=64)
    start = ec.resample(fd2, 16, discretisation="chebyshev")
    seeded = ec.solve(scene, nodes=16, discretisation="chebyshev", init=start)
    assert bool(seeded.converged), seeded.message
    assert float(own.energy) == pytest.approx(float(seeded.energy), rel=1e-9)
