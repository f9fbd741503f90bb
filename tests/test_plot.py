"""Plot helpers draw on the Agg backend, take ax=None and return their axes."""

import math

import matplotlib
import matplotlib.pyplot as plt
import pytest

import elasticurve as ec
from elasticurve import plot, surfaces


@pytest.fixture(scope="module")
def solved():
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1),
                     heading=math.atan2(0.7, 0.4))
    return scene, ec.solve(scene, nodes=32)


def test_backend_is_headless():
    assert matplotlib.get_backend().lower() == "agg"


def test_curve_3d_returns_axes_and_draws_the_curve(solved, tmp_path):
    scene, sol = solved
    ax = plot.curve_3d(sol, scene.surface)
    assert ax.name == "3d"
    assert len(ax.collections) >= 2  # surface patch and the coloured curve
    ax.figure.savefig(tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 1000
    fig = plt.figure()
    own = fig.add_subplot(projection="3d")
    assert plot.curve_3d(sol, scene.surface, ax=own, color=None) is own
    plt.close("all")


def test_three_views_and_profiles(solved):
    scene, sol = solved
    axes = plot.three_views(sol, scene.surface, title="test")
    assert [a.get_title() for a in axes] == ["front", "top", "elevated"]
    axes = plot.profiles(sol)
    assert len(axes) == 5
    plt.close("all")
