"""Pictures of sweeps: a phase diagram over two swept values, a line plot over one.

Both take an `ec.SweepResult`, draw on `ax` (a new figure when None) and return the axes.
A grid sweep over two axes gives a (m_1, m_2) image whose cells are centred on the swept
values; a zipped sweep gives a scatter at the swept pairs. Colours: "energy" (log scale),
"max_stretch", "status" (one colour per status code), or any name of a per-element array
of the result ("iterations", "min_stretch", an energy part such as "bend_n").
Elements that did not converge are marked with a cross unless the colour is the status.

Axes of geometrically spaced values (`np.geomspace`: constant ratio, at least three
values) are drawn on a log scale, with cells even on it (edges at the geometric means of
neighbours); linear axes carry plain tick labels, never an offset ("1e-10+9.99e-1").
"""

from __future__ import annotations

import numpy as np

from . import _status

STATUS_LABELS = _status.LABELS  # the short labels of the one status table
COLOR_LABELS = {
    "energy": "energy $E/\\Sigma$",
    "max_stretch": "max stretch $\\Lambda$",
    "min_stretch": "min stretch $\\Lambda$",
    "iterations": "iterations",
    "status": "status",
}
# Energies at or below this are drawn at it on a log scale (exact zeros are common:
# compatible scenes have E = 0 to rounding).
ENERGY_FLOOR = 1e-16
AXIS_LABELS = {"kappa": "$\\bar\\kappa$", "tau": "$\\bar\\tau$", "gamma": "$\\gamma$", "nu": "$\\nu$",
               "heading": "heading $\\theta$", "length": "$L$", "u0": "$u_0$", "v0": "$v_0$"}


def _pyplot():
    import matplotlib.pyplot as plt

    return plt


def _values(result, name):
    """Per-element array named `name` (shape result.shape)."""
    if name in result.energy_parts:
        return np.asarray(result.energy_parts[name], dtype=float)
    if name in ("energy", "max_stretch", "min_stretch", "iterations", "status", "grad_norm",
                "energy_error_estimate", "min_eigenvalue", "constraint_violation"):
        return np.asarray(getattr(result, name))
    raise ValueError(f"cannot colour or plot by {name!r}: use 'energy', 'max_stretch', 'status', "
                     f"'iterations', 'min_stretch' or an energy part {sorted(result.energy_parts)}.")


def _scalar_axes(result):
    return [n for n in result.names if np.ndim(result.params[n]) == 1]


def _pick_axes(result, x, y, count):
    names = _scalar_axes(result)
    chosen = [a for a in (x, y)[:count] if a is not None]
    for name in chosen:
        if name not in names:
            raise ValueError(f"{name!r} is not a scalar swept value; swept: {names}.")
    rest = [n for n in names if n not in chosen]
    while len(chosen) < count and rest:
        chosen.append(rest.pop(0))
    if len(chosen) < count:
        raise ValueError(f"this plot needs {count} swept scalar values; the sweep has {names}.")
    if result.mode == "grid" and len(result.names) != count:
        raise ValueError(f"the grid sweeps {list(result.names)}; this plot draws {count} of them. "
                         "Sweep exactly those, or slice the result first.")
    return chosen


def is_geometric(values) -> bool:
    """True for positive values with a constant ratio, at least three of them, that are
    not also evenly spaced (np.geomspace, in either order or shuffled for a zip)."""
    c = np.unique(np.asarray(values, dtype=float))
    if c.size < 3 or not np.all(np.isfinite(c)) or c[0] <= 0:
        return False
    steps, ratios = np.diff(c), np.diff(np.log(c))
    even = np.allclose(steps, steps[0], rtol=1e-6, atol=0.0)
    return bool(not even and np.allclose(ratios, ratios[0], rtol=1e-6, atol=0.0))


def _scale(values, scale):
    """"log" or "linear": `scale` when given, otherwise log for geometric values."""
    if scale is None:
        return "log" if is_geometric(values) else "linear"
    if scale not in ("log", "linear"):
        raise ValueError(f"scale must be 'log', 'linear' or None (automatic), got {scale!r}.")
    return scale


def _edges(centres, scale="linear"):
    """Cell edges around sorted or unsorted centres (pcolormesh needs monotone edges):
    midpoints on a linear axis, geometric means on a log axis, so cells are even on it."""
    c = np.asarray(centres, dtype=float)
    if scale == "log":
        return np.exp(_edges(np.log(c)))
    if c.size == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    mid = 0.5 * (c[1:] + c[:-1])
    return np.concatenate([[c[0] - (mid[0] - c[0])], mid, [c[-1] + (c[-1] - mid[-1])]])


def plain_ticks(ax, axes="xy"):
    """Tick labels without an offset on the linear axes of `ax` (values near 1 read as
    1.0000000001, not as an offset 1 plus 1e-10; tiny magnitudes keep their 1e-n factor)."""
    from matplotlib.ticker import ScalarFormatter

    for name in axes:
        axis = getattr(ax, f"{name}axis")
        if axis.get_scale() == "linear":
            axis.set_major_formatter(ScalarFormatter(useOffset=False))


def _colouring(plt, values, color, norm, cmap):
    import matplotlib.colors as mcolors

    if color == "status":
        codes = sorted(STATUS_LABELS)
        palette = plt.get_cmap("tab10")
        listed = mcolors.ListedColormap([palette(i) for i in range(len(codes))])
        bounds = np.arange(len(codes) + 1) - 0.5
        index = np.searchsorted(codes, values)
        return index.astype(float), listed, mcolors.BoundaryNorm(bounds, listed.N)
    values = np.asarray(values, dtype=float)
    if norm is None and color == "energy":
        finite = values[np.isfinite(values)]
        hi = max(float(finite.max()), 10 * ENERGY_FLOOR) if finite.size else 1.0
        lo = max(float(finite.min()), ENERGY_FLOOR) if finite.size else ENERGY_FLOOR
        norm = mcolors.LogNorm(min(lo, hi / 10), hi)
        values = np.maximum(values, ENERGY_FLOOR)
    return values, cmap or "viridis", norm


def _status_legend(ax, codes):
    from matplotlib.patches import Patch

    plt = _pyplot()
    palette = plt.get_cmap("tab10")
    order = sorted(STATUS_LABELS)
    handles = [Patch(color=palette(order.index(c)), label=f"{c}: {STATUS_LABELS[c]}")
               for c in order if c in set(int(k) for k in np.ravel(codes))]
    ax.legend(handles=handles, loc="best", fontsize="small", framealpha=0.8)


def phase_diagram(result, x=None, y=None, color="energy", ax=None, *, cmap=None, norm=None,
                  colorbar=True, mark_failures=True, xscale=None, yscale=None):
    """Two swept values against each other, each element coloured by `color`.

    Args:
        result: an `ec.SweepResult` of a grid over two scalar values, or a zipped sweep.
        x, y: which swept names go on the axes (default: in sweep order).
        color: "energy" (log scale), "max_stretch", "status", or another per-element
            array ("iterations", "min_stretch", an energy part).
        cmap, norm: matplotlib colour map and normalisation (ignored for "status").
        mark_failures: cross out elements that did not converge.
        xscale, yscale: "log" or "linear"; by default log for geometric values.
    """
    plt = _pyplot()
    x, y = _pick_axes(result, x, y, 2)
    xscale, yscale = _scale(result.params[x], xscale), _scale(result.params[y], yscale)
    values, cmap, norm = _colouring(plt, _values(result, color), color, norm, cmap)
    if ax is None:
        _, ax = plt.subplots(figsize=(5.5, 4.5))
    if result.mode == "grid":
        grid = values if result.names.index(x) == 1 else values.T  # rows follow y
        mappable = ax.pcolormesh(_edges(result.params[x], xscale), _edges(result.params[y], yscale), grid,
                                 cmap=cmap, norm=norm, shading="flat")
    else:
        mappable = ax.scatter(result.params[x], result.params[y], c=values, cmap=cmap, norm=norm, s=40)
    if mark_failures and color != "status":
        failed = ~np.asarray(result.converged, dtype=bool)
        if np.any(failed):
            ax.scatter(result.value(x)[failed], result.value(y)[failed], marker="x", color="red", s=25,
                       linewidths=1.0, label="not converged")
            ax.legend(loc="best", fontsize="small", framealpha=0.8)
    if color == "status":
        _status_legend(ax, result.status)
    elif colorbar:
        ax.figure.colorbar(mappable, ax=ax, label=COLOR_LABELS.get(color, color))
    ax.set_xscale(xscale)
    ax.set_yscale(yscale)
    plain_ticks(ax)
    ax.set_xlabel(AXIS_LABELS.get(x, x))
    ax.set_ylabel(AXIS_LABELS.get(y, y))
    return ax


def sweep_line(result, x=None, y="energy", ax=None, *, logy=None, logx=None, mark_failures=True,
               **plot_kwargs):
    """One per-element quantity `y` against one swept value `x`.

    Args:
        result: an `ec.SweepResult` of a one-axis grid or a zipped sweep.
        x: the swept name on the horizontal axis (default: the first).
        y: "energy" (log scale by default), "max_stretch", "iterations", an energy part...
        logy: log scale for y; default True for energies, False otherwise.
        logx: log scale for x; default True for geometric values (np.geomspace).
        mark_failures: draw elements that did not converge as open red circles.
    """
    plt = _pyplot()
    (x,) = _pick_axes(result, x, None, 1)
    xs = np.asarray(result.value(x), dtype=float)
    ys = np.asarray(_values(result, y), dtype=float)
    order = np.argsort(xs, kind="stable")
    if ax is None:
        _, ax = plt.subplots(figsize=(5.5, 3.5))
    plot_kwargs.setdefault("marker", ".")
    ax.plot(xs[order], ys[order], label=COLOR_LABELS.get(y, y), **plot_kwargs)
    if mark_failures:
        failed = ~np.asarray(result.converged, dtype=bool)
        if np.any(failed):
            ax.scatter(xs[failed], ys[failed], facecolors="none", edgecolors="red", s=40, zorder=3,
                       label="not converged")
            ax.legend(loc="best", fontsize="small")
    if logy is None:
        logy = y == "energy" or y in result.energy_parts
    if logy and np.any(ys[np.isfinite(ys)] > 0):
        ax.set_yscale("log")
    if logx if logx is not None else is_geometric(xs):
        ax.set_xscale("log")
    plain_ticks(ax)
    ax.set_xlabel(AXIS_LABELS.get(x, x))
    ax.set_ylabel(COLOR_LABELS.get(y, y))
    return ax
