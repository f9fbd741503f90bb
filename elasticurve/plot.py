"""Pictures of solutions: the curve on its surface, and fields along the curve.

Every function takes `ax=None` (a new figure is made) and returns the axes it drew on, so
figures compose in notebooks and scripts. Nothing here forces a backend; headless use
needs only `matplotlib.use("Agg")` before pyplot is imported.
"""

from __future__ import annotations

import numpy as np

# The paper's three views (front, top, elevated), as (elevation, azimuth) in degrees.
VIEWS = {"front": (0.0, -90.0), "top": (90.0, -90.0), "elevated": (30.0, -60.0)}

FIELD_LABELS = {
    "axial_stress": "axial stress $\\eta / Y$",
    "stretch": "stretch $\\Lambda$",
    "k_g": "$k_g$",
    "k_n": "$k_N$",
    "tau_g": "$\\tau_g$",
    "phi": "$\\phi$",
}


def _pyplot():
    import matplotlib.pyplot as plt

    return plt


def _surface_patch(surface, u, v, margin, resolution):
    """A grid on the surface around the curve's (u, v) range, padded by `margin`."""
    u, v = np.asarray(u), np.asarray(v)
    span_u = max(float(np.ptp(u)), 1e-3)
    span_v = max(float(np.ptp(v)), 1e-3)
    pad = margin * max(span_u, span_v)
    (u_lo, u_hi), (v_lo, v_hi) = surface.domain
    lo_u, hi_u = max(u.min() - pad, u_lo + 1e-6), min(u.max() + pad, u_hi - 1e-6)
    lo_v, hi_v = max(v.min() - pad, v_lo + 1e-6), min(v.max() + pad, v_hi - 1e-6)
    grid_u, grid_v = np.meshgrid(np.linspace(lo_u, hi_u, resolution), np.linspace(lo_v, hi_v, resolution))
    xyz = np.asarray(surface.positions(grid_u, grid_v))
    return xyz[..., 0], xyz[..., 1], xyz[..., 2]


def curve_3d(solution, surface, ax=None, *, color="axial_stress", view="elevated", margin=0.4,
             resolution=40, colorbar=True, cmap="coolwarm", linewidth=3.0):
    """The solved curve on a translucent patch of its surface, coloured by a field.

    Args:
        solution: an `ec.Solution` (or anything with u, v, xyz and the named field).
        surface: the scene's surface.
        color: name of a per-node field of the solution ("axial_stress", "stretch",
            "k_g", ...) or None for a plain curve.
        view: "front", "top", "elevated" or an (elevation, azimuth) pair.
        margin: surface patch padding, as a fraction of the curve's (u, v) extent.
    """
    plt = _pyplot()
    from matplotlib.collections import LineCollection  # noqa: F401 (documented dependency)
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    if ax is None:
        fig = plt.figure(figsize=(5, 5))
        ax = fig.add_subplot(projection="3d")
    xs, ys, zs = _surface_patch(surface, solution.u, solution.v, margin, resolution)
    ax.plot_surface(xs, ys, zs, color="0.75", alpha=0.25, linewidth=0, antialiased=True, shade=True)
    xyz = np.asarray(solution.xyz)
    segments = np.stack([xyz[:-1], xyz[1:]], axis=1)
    if color is None:
        ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color="C0", linewidth=linewidth)
    else:
        values = np.asarray(getattr(solution, color))
        mid = 0.5 * (values[1:] + values[:-1])
        limit = float(np.max(np.abs(values))) if color == "axial_stress" else None
        norm = plt.Normalize(-limit, limit) if limit else plt.Normalize(values.min(), values.max())
        lines = Line3DCollection(segments, cmap=cmap, norm=norm, linewidths=linewidth)
        lines.set_array(mid)
        ax.add_collection(lines)
        if colorbar:
            ax.figure.colorbar(lines, ax=ax, shrink=0.6, pad=0.1, label=FIELD_LABELS.get(color, color))
    ax.scatter(*xyz[0], color="black", s=30, depthshade=False, label="tether")
    _equal_aspect(ax, np.concatenate([xyz, np.stack([xs.ravel(), ys.ravel(), zs.ravel()], 1)]))
    elevation, azimuth = VIEWS[view] if isinstance(view, str) else view
    ax.view_init(elev=elevation, azim=azimuth)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    return ax


def three_views(solution, surface, *, color="axial_stress", title=None, **kwargs):
    """The paper's front, top and elevated views side by side; returns the three axes."""
    plt = _pyplot()
    fig = plt.figure(figsize=(13, 4.4))
    axes = []
    for i, name in enumerate(("front", "top", "elevated")):
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        curve_3d(solution, surface, ax=ax, color=color, view=name, colorbar=(i == 2), **kwargs)
        ax.set_title(name)
        axes.append(ax)
    if title:
        fig.suptitle(title)
    return axes


def profiles(solution, ax=None, *, fields=("k_g", "k_n", "tau_g", "stretch", "phi")):
    """Fields against reference arc length, with the reference curvature and torsion beside
    them (kbar for k_g and k_N, taubar for tau_g, 1 for the stretch). Returns the axes."""
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(len(fields), 1, figsize=(6, 1.6 * len(fields)), sharex=True)
    axes = np.atleast_1d(ax)
    s = np.asarray(solution.s)
    reference = {
        "k_g": np.abs(np.asarray(solution.kappa_bar)),
        "k_n": np.abs(np.asarray(solution.kappa_bar)),
        "tau_g": np.asarray(solution.tau_bar),
        "stretch": np.ones_like(s),
    }
    for axis, name in zip(axes, fields):
        axis.plot(s, np.asarray(getattr(solution, name)), color="C0", label=FIELD_LABELS.get(name, name))
        if name in reference:
            label = {"k_g": "$|\\bar k|$", "k_n": "$|\\bar k|$", "tau_g": "$\\bar\\tau$", "stretch": "1"}[name]
            axis.plot(s, reference[name], color="0.5", linestyle="--", label=label)
        axis.set_ylabel(FIELD_LABELS.get(name, name))
        axis.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("reference arc length $s$")
    return ax


def _equal_aspect(ax, points):
    centre = 0.5 * (points.max(axis=0) + points.min(axis=0))
    radius = 0.5 * float(np.max(points.max(axis=0) - points.min(axis=0)))
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - radius, c + radius)
from ._sweep_plot import phase_diagram, sweep_line  # noqa: E402, F401 (re-exported)
