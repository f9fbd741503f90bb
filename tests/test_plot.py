"""Plot helpers draw on the Agg backend, take ax=None and return their axes.

Beyond "it draws", the checks here are on what the pictures mean: the colour scale of the
axial stress is centred on zero, the three views are the paper's, the dashed reference
lines of the profiles are the terms eq.23 compares each field with (they coincide with
the fields on a compatible, zero-energy rod), and the reference space curve rebuilt from
kbar and taubar is the right circle or helix.
"""

import math
import types

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import plot, surfaces

NODES = 32


@pytest.fixture(scope="module")
def solved():
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1),
                     heading=math.atan2(0.7, 0.4))
    return scene, ec.solve(scene, nodes=NODES)


@pytest.fixture(scope="module")
def compatible(solved):
    """The geodesic helix kbar = 25/26, taubar = 5/26: zero energy (same compiled solve)."""
    scene, _ = solved
    scene = scene.replace(reference=ec.ReferenceCurve(kappa=25 / 26, tau=5 / 26), heading=math.atan(5.0))
    return scene, ec.solve(scene, nodes=NODES)


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


def _copy(solution, **changes):
    """A plain stand-in for a Solution with some fields replaced (the plots only read fields)."""
    names = ("u", "v", "phi", "s", "xyz", "stretch", "k_g", "k_n", "k_n2", "tau_g", "kappa_bar", "tau_bar",
             "axial_stress")
    fields = {name: np.array(getattr(solution, name)) for name in names}
    fields.update(changes)
    return types.SimpleNamespace(**fields)


def test_backend_is_headless():
    assert matplotlib.get_backend().lower() == "agg"


def test_curve_3d_returns_axes_and_draws_patch_curve_tether_and_colour_bar(solved, tmp_path):
    scene, sol = solved
    ax = plot.curve_3d(sol, scene.surface)
    assert ax.name == "3d"
    kinds = [type(c).__name__ for c in ax.collections]
    assert "Poly3DCollection" in kinds  # the surface patch
    assert "Line3DCollection" in kinds  # the coloured curve (and the patch's grid lines)
    assert "Path3DCollection" in kinds  # the tether dot
    tether = next(c for c in ax.collections if type(c).__name__ == "Path3DCollection")
    assert tether.get_label() == "tether"
    assert ax.colorbar_ is not None and "eq.48a" in ax.colorbar_.ax.get_ylabel()
    ax.figure.savefig(tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 5000
    fig = plt.figure()
    own = fig.add_subplot(projection="3d")
    assert plot.curve_3d(sol, scene.surface, ax=own, color=None) is own
    assert own.colorbar_ is None


def test_axial_stress_scale_is_symmetric_about_zero(solved):
    scene, sol = solved
    ax = plot.curve_3d(sol, scene.surface, colorbar=False)
    norm = ax.mappable_.norm
    assert norm.vmin == pytest.approx(-norm.vmax)
    assert norm.vmax == pytest.approx(float(np.max(np.abs(np.asarray(sol.axial_stress)))))
    # A non-signed field gets its data range.
    ax = plot.curve_3d(sol, scene.surface, color="stretch", colorbar=False)
    assert ax.mappable_.norm.vmin == pytest.approx(float(np.min(sol.stretch)))


def test_rounding_level_stress_is_drawn_as_zero(compatible):
    scene, sol = compatible
    assert float(np.max(np.abs(np.asarray(sol.axial_stress)))) < plot.ZERO_FLOOR
    ax = plot.curve_3d(sol, scene.surface, colorbar=False)
    assert ax.mappable_.norm.vmax == plot.ZERO_FLOOR  # noise does not fill the colour map


def test_curve_3d_colours_by_any_field_or_array_and_several_solutions(solved, compatible):
    scene, sol = solved
    _, other = compatible
    ax = plot.curve_3d([sol, other], scene.surface, color="k_g", labels=["a", "b"])
    assert ax.mappable_ is not None
    ax = plot.curve_3d(sol, scene.surface, color=np.linspace(0.0, 1.0, NODES), colorbar=False)
    assert ax.mappable_.norm.vmax == pytest.approx(1.0)
    ax = plot.curve_3d([sol, other], scene.surface, color=None, labels=["a", "b"])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["a", "tether", "b"]
    with pytest.raises(ValueError, match="color"):
        plot.curve_3d(sol, scene.surface, color="no_such_field")
    with pytest.raises(ValueError, match="one value per node"):
        plot.curve_3d(sol, scene.surface, color=np.zeros(3))


def test_non_finite_nodes_do_not_break_the_picture(solved):
    scene, sol = solved
    broken = _copy(sol)
    broken.xyz[-3:] = np.nan
    broken.u[-3:] = np.nan
    ax = plot.curve_3d(broken, scene.surface)
    assert all(np.all(np.isfinite(lim)) for lim in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim()))


@pytest.mark.parametrize("shape", [(5,), (3, 70), (0,)])
def test_positions_are_those_of_the_surface_at_any_shape(shape):
    """The pictures evaluate X through one padded compiled program (plot._positions): the
    same points as the surface's own positions, in the caller's shape; the sphere's atlas
    encodes u by chart, so points of both charts are included."""
    sphere = surfaces.sphere(1.3)
    rng = np.random.default_rng(3)
    u = rng.uniform(0.2, 2.9, shape) + np.where(rng.uniform(size=shape) < 0.5, 0.0, sphere.encode(1, 0.0))
    v = rng.uniform(-3.0, 3.0, shape)
    got = plot._positions(sphere, u, v)
    assert got.shape == shape + (3,)
    np.testing.assert_allclose(got, np.asarray(sphere.positions(u, v)).reshape(shape + (3,)), rtol=0, atol=1e-14)


def test_surface_patch_surrounds_the_curve_inside_the_domain(solved):
    scene, sol = solved
    xs, ys, zs = plot.surface_patch(scene.surface, sol)
    xyz = np.asarray(sol.xyz)
    assert zs.min() < xyz[:, 2].min() and zs.max() > xyz[:, 2].max()
    np.testing.assert_allclose(np.hypot(xs, ys), 1.0, atol=1e-12)  # on the unit cylinder
    sphere = surfaces.sphere()
    u, v = np.array([0.01, 0.5]), np.array([0.0, 0.1])
    fake = types.SimpleNamespace(u=u, v=v, xyz=np.asarray(sphere.positions(u, v)))
    xs, ys, zs = plot.surface_patch(sphere, fake, margin=2.0)
    assert np.all(np.isfinite(zs)) and zs.max() < 1.0  # clipped short of the pole u = 0


def test_three_views_are_the_papers_with_one_colour_bar(solved):
    scene, sol = solved
    # The CLI's call: positional solution and surface, keyword colour and title.
    axes = plot.three_views(sol, scene.surface, color="axial_stress", title="test")
    assert [a.get_title() for a in axes] == ["front", "top", "elevated"]
    for ax, name in zip(axes, ("front", "top", "elevated"), strict=True):
        assert (ax.elev, ax.azim) == pytest.approx(plot.VIEWS[name])
    fig = axes[0].figure
    assert fig._suptitle.get_text() == "test"
    bars = [a for a in fig.axes if a not in axes]
    assert len(bars) == 1 and "eq.48a" in bars[0].get_ylabel()
    norms = {(a.mappable_.norm.vmin, a.mappable_.norm.vmax) for a in axes}
    assert len(norms) == 1  # the three views share one scale


def test_three_views_with_reference_and_plain_lines(solved):
    scene, sol = solved
    axes = plot.three_views(sol, scene.surface, reference=scene.reference)
    assert [a.get_title() for a in axes] == ["reference space curve", "front", "top", "elevated"]
    axes = plot.three_views([sol, sol], scene.surface, color=None, labels=["one", "two"])
    assert len(axes) == 3
    assert axes[0].figure.legends  # one legend for the figure, not one per panel
    assert all(a.get_legend() is None for a in axes)


def test_profiles_draw_each_field_beside_its_eq23_reference(solved):
    _, sol = solved
    axes = plot.profiles(sol)
    assert len(axes) == 5
    lines = [len(a.get_lines()) for a in axes]
    assert lines == [2, 2, 2, 2, 1]  # phi has no reference value
    k_g, reference = (line.get_ydata() for line in axes[0].get_lines())
    np.testing.assert_allclose(k_g, np.asarray(sol.k_g))
    terms = plot.reference_terms(sol)
    expected = np.asarray(sol.kappa_bar) * np.cos(np.asarray(sol.phi)) / np.asarray(sol.stretch) ** 2
    np.testing.assert_allclose(reference, expected)
    np.testing.assert_allclose(terms["k_n"], np.asarray(sol.kappa_bar) * np.sin(np.asarray(sol.phi))
                               / np.asarray(sol.stretch) ** 2)
    # The stretch panel shows Lam - 1 against 0.
    np.testing.assert_allclose(axes[3].get_lines()[0].get_ydata(), np.asarray(sol.stretch) - 1.0)
    assert plot.profiles(sol, ax=axes) is axes  # overlay on the same axes
    assert len(axes[0].get_lines()) == 4
    with pytest.raises(ValueError, match="one axis per field"):
        plot.profiles(sol, ax=axes[:2])


def test_profiles_coincide_with_their_references_on_a_compatible_rod(compatible):
    _, sol = compatible
    assert float(sol.energy) < 1e-20
    terms = plot.reference_terms(sol)
    for name in ("k_g", "k_n", "tau_g"):
        # Node values use one-sided differences at the ends: second-order accurate.
        np.testing.assert_allclose(np.asarray(getattr(sol, name)), terms[name], atol=2e-3)
    axes = plot.profiles(sol, fields=("k", "axial_stress"))
    assert len(axes) == 2


def test_reference_space_curve_is_the_circle_and_the_helix():
    # kbar = 1, taubar = 0, length pi: half of the unit circle, from the origin along x.
    xyz, s = plot.reference_space_curve(ec.ReferenceCurve(kappa=1.0, tau=0.0, length=math.pi), nodes=101)
    np.testing.assert_allclose(xyz[-1], [0.0, 2.0, 0.0], atol=1e-6)  # RK4, h = pi/100
    np.testing.assert_allclose(np.hypot(xyz[:, 0], xyz[:, 1] - 1.0), 1.0, atol=1e-6)
    # A helix: constant distance kbar / (kbar^2 + taubar^2) from its axis.
    kappa, tau = 0.7, 0.4
    xyz, _ = plot.reference_space_curve(ec.ReferenceCurve(kappa=kappa, tau=tau, length=6.0), nodes=301)
    radius = kappa / (kappa**2 + tau**2)
    axis = np.array([tau, 0.0, kappa]) / math.hypot(kappa, tau)  # the Darboux vector at s = 0
    centre = np.array([0.0, radius, 0.0])
    offset = xyz - centre
    distance = np.linalg.norm(offset - np.outer(offset @ axis, axis), axis=1)
    np.testing.assert_allclose(distance, radius, atol=1e-6)


def test_reference_3d_returns_axes_for_one_or_several_curves():
    ax = plot.reference_3d(ec.ReferenceCurve(kappa=0.5, tau=0.5))
    assert ax.name == "3d" and len(ax.get_lines()) == 1
    fig = plt.figure()
    own = fig.add_subplot(projection="3d")
    assert plot.reference_3d([ec.ReferenceCurve(kappa=1.0), ec.ReferenceCurve(kappa=0.5)], ax=own) is own
    assert len(own.get_lines()) == 2


def _fake_curve(surface, u, v):
    """Nodes (u, v) and their positions: all the patch functions read of a solution."""
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    return types.SimpleNamespace(u=u, v=v, xyz=np.asarray(surface.positions(u, v)))


def _ellipsoid():
    """The issue's ellipsoid, a user surface with neither domain nor period."""
    import jax.numpy as jnp

    return ec.Surface(lambda u, v: jnp.array([1.5 * jnp.sin(u) * jnp.cos(v), jnp.sin(u) * jnp.sin(v),
                                              0.7 * jnp.cos(u)]))


def test_patch_without_a_domain_stops_at_the_pole():
    ellipsoid = _ellipsoid()
    curve = _fake_curve(ellipsoid, np.linspace(0.15, 0.6, 12), np.linspace(0.0, 0.4, 12))
    (u_lo, u_hi), (v_lo, v_hi) = plot.patch_range(ellipsoid, curve)
    # The padding (0.5 x extent / |X_u|, about 0.3) would reach u = -0.15, past the pole u = 0,
    # where the patch retraces the other side of the ellipsoid as a wedge.
    assert 0.0 <= u_lo < 0.15 and u_hi > 0.6
    assert u_lo <= 0.15 * plot.SINGULAR_SAMPLES / (plot.SINGULAR_SAMPLES - 1)  # the strip was kept up to the pole
    xs, _, _ = plot.surface_patch(ellipsoid, curve)
    assert xs.min() >= -1e-9  # no face on the far side (x < 0 for these azimuths)
    # Round a pole v spans everything: at most one turn of the undeclared angle v is drawn.
    around = _fake_curve(ellipsoid, np.full(12, 0.2), np.linspace(-3.0, 3.0, 12))
    (_, _), (v_lo, v_hi) = plot.patch_range(ellipsoid, around)
    assert v_hi - v_lo == pytest.approx(2 * math.pi)


def test_one_layer_per_view_on_the_torus():
    torus = surfaces.torus()
    # A curve on the upper half of the tube (z = r sin v > 0); the padded patch reaches past the
    # outer equator (v < 0) onto the lower half, which a top view sees under the upper one.
    curve = _fake_curve(torus, np.linspace(0.15, 0.6, 16), np.linspace(0.3, 1.2, 16))
    (_, _), (v_lo, _) = plot.patch_range(torus, curve)
    assert v_lo < -0.1
    ax = plot.curve_3d(curve, torus, color=None, view="top")
    keep = ax.patch_faces_
    xs, ys, zs = plot.surface_patch(torus, curve)
    centre_z = 0.25 * (zs[1:, 1:] + zs[:-1, :-1] + zs[1:, :-1] + zs[:-1, 1:])
    assert np.all(centre_z[keep] > -1e-9) and np.any(centre_z < -0.05)  # the lower sheet is not drawn
    patch = next(c for c in ax.collections if type(c).__name__ == "Poly3DCollection")
    ax.figure.canvas.draw()
    assert len(patch.get_paths()) == int(keep.sum()) < keep.size
    # Seen from the front (along +y) the tube folds at the outer rim u = 0: faces at -u and +u
    # lie on one another. The curve is at u >= 0, so the near sheet u < 0 is not drawn.
    (u_lo, u_hi), _ = plot.patch_range(torus, curve)
    width = (u_hi - u_lo) / 39
    right = u_lo + (np.arange(39) + 1) * width  # faces' larger u
    front = plot.curve_3d(_copy_fake(curve), torus, color=None, view="front").patch_faces_
    assert u_lo < 0 and (right < 0).any() and not front[:, right < 0].any()
    assert front[:, right - width > 0.01].any(axis=0).all()  # every column at u > 0 is drawn somewhere
    assert plot.curve_3d(_copy_fake(curve), torus, color=None, view="top", one_layer=False).patch_faces_ is None


def _copy_fake(curve):
    return types.SimpleNamespace(u=curve.u, v=curve.v, xyz=curve.xyz)


def _fake_sweep(params, energy, max_stretch, mode="grid"):
    """A stand-in for an ec.SweepResult with the fields the sweep plots read."""
    names = tuple(params)
    shape = np.shape(energy)
    grids = np.meshgrid(*params.values(), indexing="ij") if mode == "grid" else list(params.values())
    values = dict(zip(names, grids, strict=True))
    return types.SimpleNamespace(params=params, names=names, mode=mode, shape=shape, energy=np.asarray(energy),
                                 max_stretch=np.asarray(max_stretch), energy_parts={},
                                 converged=np.ones(shape, bool), status=np.zeros(shape, int),
                                 value=lambda name: values[name])


def test_phase_diagram_draws_geometric_values_on_log_axes_with_even_cells():
    gamma, kappa = np.geomspace(0.01, 0.3, 6), np.linspace(0.2, 1.2, 5)
    result = _fake_sweep({"gamma": gamma, "kappa": kappa}, np.full((6, 5), 1e-6), np.ones((6, 5)))
    ax = plot.phase_diagram(result, x="gamma", y="kappa")
    assert ax.get_xscale() == "log" and ax.get_yscale() == "linear"
    mesh = ax.collections[0]
    edges = np.unique(mesh.get_coordinates()[..., 0])
    np.testing.assert_allclose(np.diff(np.log(edges)), np.log(gamma[1] / gamma[0]), rtol=1e-12)  # even on log
    np.testing.assert_allclose(np.sqrt(edges[1:] * edges[:-1]), gamma, rtol=1e-12)  # centred on the values
    assert plot.phase_diagram(result, x="gamma", y="kappa", xscale="linear").get_xscale() == "linear"
    # Two values, or evenly spaced ones, are not called geometric.
    assert not plot.is_geometric([0.1, 0.2]) and not plot.is_geometric(np.linspace(1, 2, 5))
    assert plot.is_geometric(np.geomspace(2.0, 0.1, 4)[[2, 0, 3, 1]])  # any order (a zipped sweep)


def test_sweep_line_labels_have_no_offset_and_geometric_x_is_logarithmic():
    gamma = np.geomspace(0.01, 0.3, 8)
    stretch = 1.0 + 1e-10 * np.arange(8)  # the case: an axis labelled "1e-10+9.99999999e-1"
    result = _fake_sweep({"gamma": gamma}, np.full(8, 1e-8), stretch)
    ax = plot.sweep_line(result, y="max_stretch")
    ax.figure.canvas.draw()
    assert ax.get_xscale() == "log" and ax.get_yscale() == "linear"
    assert ax.yaxis.get_offset_text().get_text() == ""
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert labels and all("e" not in label for label in labels)
    linear = _fake_sweep({"kappa": np.linspace(0.5, 0.6, 8)}, np.full(8, 1e-8), stretch)
    ax = plot.sweep_line(linear, y="max_stretch")
    ax.figure.canvas.draw()
    assert ax.get_xscale() == "linear" and ax.xaxis.get_offset_text().get_text() == ""


def test_profiles_tick_labels_have_no_offset(solved):
    _, sol = solved
    # A nearly constant twist: without the fix its axis reads "1e-9 + 1.0517".
    flat = _copy(sol, phi=1.0517 + 1e-9 * np.asarray(sol.s))
    (ax,) = np.atleast_1d(plot.profiles(flat, fields=("phi", "stretch")))[:1]
    ax.figure.canvas.draw()
    assert ax.yaxis.get_offset_text().get_text() == ""
