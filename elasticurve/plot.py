"""Pictures of solutions: the curve on its surface, the reference space curve, and fields
along the curve.

* `curve_3d`: one or several solved curves on a translucent, shaded patch of their surface,
  coloured by a field along the curve (the axial stress of eq.48a by default), the tether
  marked with a black dot, and a colour bar.
* `three_views`: the paper's front, top and elevated views in one figure, optionally with
  the reference space curve on the left (as in the paper's Figs. 7, 9 and 10).
* `reference_3d`: the stress-free space curve of a `ReferenceCurve`, rebuilt from kbar(s)
  and taubar(s) by integrating the Frenet-Serret equations.
* `profiles`: k_g, k_N, tau_g, stretch and phi against reference arc length, each with the
  reference value it is compared with in eq.23 drawn beside it.

Every function takes `ax=None` (a new figure is made) and returns the axes it drew on, so
figures compose in notebooks and scripts. Nothing here forces a backend; headless use
needs only `matplotlib.use("Agg")` before pyplot is imported. Inputs are per-node arrays
(N,) and positions (N, 3) of an `ec.Solution`; everything is converted to NumPy first.
"""

from __future__ import annotations

import functools

import numpy as np

# The paper's three views (front, top, elevated), as (elevation, azimuth) in degrees.
VIEWS = {"front": (0.0, -90.0), "top": (90.0, -90.0), "elevated": (30.0, -60.0)}

FIELD_LABELS = {
    "axial_stress": "axial stress $\\eta / Y$ (eq.48a)",
    "stretch": "stretch $\\Lambda$",
    "k_g": "$k_g$",
    "k_n": "$k_N$",
    "k_n2": "$k_{N,2}$",
    "tau_g": "$\\tau_g$",
    "phi": "$\\phi$",
    "k": "$\\sqrt{k_g^2 + k_N^2}$",
    "u": "$u$",
    "v": "$v$",
}

# Fields whose sign matters: drawn with a diverging colour map centred on zero.
SIGNED_FIELDS = ("axial_stress", "k_g", "k_n", "k_n2", "tau_g")

SURFACE_COLOUR = (0.55, 0.68, 0.85)
# Below this the largest |value| of a signed field counts as zero for the colour scale,
# so that rounding noise (a stress of 1e-15 on a compatible curve) is drawn as white.
ZERO_FLOOR = 1e-12


def _pyplot():
    import matplotlib.pyplot as plt

    return plt


def _as_list(solution):
    if isinstance(solution, (list, tuple)):
        if not solution:
            raise ValueError("solution must be a Solution or a non-empty list of them, got an empty list.")
        return list(solution)
    return [solution]


def _values(solution, color):
    """Per-node values of `color` (a field name, or an array of N values)."""
    if isinstance(color, str):
        if color == "k":
            return np.hypot(np.asarray(solution.k_g), np.asarray(solution.k_n))
        if not hasattr(solution, color):
            raise ValueError(f"color must name a per-node field of the solution (e.g. 'axial_stress', "
                             f"'stretch', 'k_g'), got {color!r}.")
        return np.asarray(getattr(solution, color), dtype=float)
    values = np.asarray(color, dtype=float)
    if values.shape != np.asarray(solution.u).shape:
        raise ValueError(f"color values must have one value per node, shape {np.asarray(solution.u).shape}, "
                         f"got {values.shape}.")
    return values


def colour_norm(values, color=None, vmin=None, vmax=None):
    """The colour scale for per-node `values`: symmetric about zero for signed fields
    (axial stress, curvatures), the data range otherwise; never of zero width."""
    plt = _pyplot()
    values = np.concatenate([np.ravel(v) for v in values]) if isinstance(values, list) else np.ravel(values)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        finite = np.zeros(1)
    if vmin is not None or vmax is not None:
        lo = float(finite.min()) if vmin is None else float(vmin)
        hi = float(finite.max()) if vmax is None else float(vmax)
        return plt.Normalize(lo, hi)
    if color in SIGNED_FIELDS:
        limit = max(float(np.max(np.abs(finite))), ZERO_FLOOR)
        return plt.Normalize(-limit, limit)
    lo, hi = float(finite.min()), float(finite.max())
    if hi - lo <= ZERO_FLOOR * max(1.0, abs(hi)):
        pad = max(1e-9 * max(1.0, abs(hi)), ZERO_FLOOR)
        lo, hi = lo - pad, hi + pad
    return plt.Normalize(lo, hi)


def _default_cmap(color):
    return "coolwarm" if color in SIGNED_FIELDS or not isinstance(color, str) else "viridis"


def patch_range(surface, solutions, margin=0.5):
    """The (u, v) box of the surface patch drawn around the curves: their (u, v) range,
    padded on every side by `margin` times their 3D extent (converted to each coordinate
    with the mean |X_u|, |X_v|), at most one period of a periodic coordinate (declared, or
    an undeclared angle: X(u, v + 2 pi) = X(u, v) at the nodes), inside the
    declared domain, and, where no domain is declared, stopped short of the first singular
    point (|X_u x X_v| = 0, e.g. a pole) so that the patch never folds back over itself.

    Returns ((u_min, u_max), (v_min, v_max)).
    """
    solutions = _as_list(solutions)
    u = np.concatenate([np.asarray(s.u, dtype=float) for s in solutions])
    v = np.concatenate([np.asarray(s.v, dtype=float) for s in solutions])
    xyz = np.concatenate([np.asarray(s.xyz, dtype=float) for s in solutions])
    # A failed solve can leave non-finite nodes: size the patch by the finite ones.
    finite = np.isfinite(u) & np.isfinite(v) & np.all(np.isfinite(xyz), axis=1)
    if not np.any(finite):
        raise ValueError("no finite node to draw: every solution has non-finite coordinates.")
    u, v, xyz = u[finite], v[finite], xyz[finite]
    extent = max(float(np.max(np.ptp(xyz, axis=0))), 1e-3)
    speed_u, speed_v = _coordinate_speeds(surface, u, v)
    pad_u, pad_v = margin * extent / speed_u, margin * extent / speed_v
    u_range = [u.min() - pad_u, u.max() + pad_u]
    v_range = [v.min() - pad_v, v.max() + pad_v]
    for rng, period in ((u_range, _period(surface, 0, u, v)), (v_range, _period(surface, 1, u, v))):
        if period is not None and rng[1] - rng[0] > period:
            centre = 0.5 * (rng[0] + rng[1])
            rng[0], rng[1] = centre - 0.5 * period, centre + 0.5 * period
    (u_lo, u_hi), (v_lo, v_hi) = surface.domain
    # Stay inside the open domain: its boundary can be a singular point (a pole).
    u_range = [max(u_range[0], u_lo + 1e-3), min(u_range[1], u_hi - 1e-3)]
    v_range = [max(v_range[0], v_lo + 1e-3), min(v_range[1], v_hi - 1e-3)]
    # Undeclared bounds: clip each padding strip at a singular point of X.
    if not np.isfinite(u_lo):
        u_range[0] = _clip_at_singular(surface, "u", u.min(), u_range[0], v_range)
    if not np.isfinite(u_hi):
        u_range[1] = _clip_at_singular(surface, "u", u.max(), u_range[1], v_range)
    if not np.isfinite(v_lo):
        v_range[0] = _clip_at_singular(surface, "v", v.min(), v_range[0], u_range)
    if not np.isfinite(v_hi):
        v_range[1] = _clip_at_singular(surface, "v", v.max(), v_range[1], u_range)
    return (float(u_range[0]), float(u_range[1])), (float(v_range[0]), float(v_range[1]))


# The smallest batch of points X is evaluated at (see _positions).
MIN_POSITIONS = 64


def _positions(surface, u, v):
    """surface.positions(u, v) as a NumPy array (..., 3), from one compiled program per
    surface structure and power-of-two batch size. Op by op, each of X's operations (and
    a chart's transition) would be a small program compiled on its first use: a first
    `three_views` of the sphere made 72 of them, 2.5 s."""
    u, v = np.broadcast_arrays(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
    shape, count = u.shape, u.size
    if count == 0:
        return np.zeros(shape + (3,))
    size = max(MIN_POSITIONS, 1 << (count - 1).bit_length())

    def padded(a):  # with copies of the first point, where X is defined
        flat = a.reshape(-1)
        return np.concatenate([flat, np.full(size - count, flat[0])])

    points = np.asarray(_positions_program()(surface, padded(u), padded(v)))
    return points[:count].reshape(shape + (3,))


@functools.lru_cache(maxsize=1)
def _positions_program():
    from . import _compilation

    return _compilation.jit(lambda surface, u, v: surface.positions(u, v))


def _period(surface, axis, u, v):
    """The declared period of coordinate `axis`, else 2 pi if X repeats after 2 pi at
    the nodes (an angle the user's Surface did not declare), else None."""
    if surface.period[axis] is not None:
        return surface.period[axis]
    pick = np.linspace(0, u.size - 1, min(u.size, 5)).astype(int)
    up, vp = u[pick], v[pick]
    shifted = (up + TWO_PI, vp) if axis == 0 else (up, vp + TWO_PI)
    here, there = _positions(surface, up, vp), _positions(surface, *shifted)
    scale = max(1.0, float(np.max(np.abs(here))))
    return TWO_PI if np.all(np.isfinite(there)) and float(np.max(np.abs(there - here))) <= 1e-9 * scale else None


TWO_PI = 2.0 * np.pi
# Padding strips are sampled at this many coordinate values (and 9 across) for singular points.
SINGULAR_SAMPLES = 65


def _clip_at_singular(surface, coordinate, inner, outer, other_range):
    """The end of the padding strip from `inner` (the curves' extreme value of
    `coordinate`) to `outer`: `outer` itself, or the last sample before the area element
    |X_u x X_v| reaches a local minimum below a tenth of its largest value in the strip
    (a singular point, past which the parametrisation retraces the surface)."""
    if outer == inner:
        return outer
    t = np.linspace(inner, outer, SINGULAR_SAMPLES)
    across = np.linspace(other_range[0], other_range[1], 9)
    tt, aa = np.meshgrid(t, across, indexing="ij")
    uu, vv = (tt, aa) if coordinate == "u" else (aa, tt)
    h = 1e-6 * max(1.0, float(np.max(np.abs(t))))
    # One call of X for the four shifted grids.
    shifted = _positions(surface, np.stack([uu + h, uu - h, uu, uu]), np.stack([vv, vv, vv + h, vv - h]))
    x_u, x_v = (shifted[0] - shifted[1]) / (2 * h), (shifted[2] - shifted[3]) / (2 * h)
    area = np.mean(np.linalg.norm(np.cross(x_u, x_v), axis=-1), axis=1)  # along the strip
    area = np.where(np.isfinite(area), area, 0.0)
    top = float(np.max(area))
    for k in range(1, t.size):
        low = area[k] <= 0.1 * top
        turning = k == t.size - 1 or area[k + 1] > area[k]
        if low and (turning or area[k] <= 1e-9 * top):
            return float(t[k - 1])
    return float(outer)


def surface_patch(surface, solutions, margin=0.5, resolution=40, patch=None):
    """Grid coordinates (X, Y, Z), each (resolution, resolution), of the surface over
    `patch_range` (rows follow v, columns u).

    `patch = ((u_min, u_max), (v_min, v_max))` gives the range explicitly instead.
    """
    u_range, v_range = patch_range(surface, solutions, margin) if patch is None else patch
    grid_u, grid_v = np.meshgrid(np.linspace(*u_range, resolution), np.linspace(*v_range, resolution))
    points = _positions(surface, grid_u, grid_v)
    return points[..., 0], points[..., 1], points[..., 2]


def _coordinate_speeds(surface, u, v):
    """Mean |X_u| and |X_v| at the given points, by central differences of X."""
    h = 1e-5
    pick = np.linspace(0, u.size - 1, min(u.size, 8)).astype(int)
    up, vp = u[pick], v[pick]
    x_u = (_positions(surface, up + h, vp) - _positions(surface, up - h, vp)) / (2 * h)
    x_v = (_positions(surface, up, vp + h) - _positions(surface, up, vp - h)) / (2 * h)
    speed_u = float(np.mean(np.linalg.norm(x_u, axis=-1)))
    speed_v = float(np.mean(np.linalg.norm(x_v, axis=-1)))
    return max(speed_u, 1e-3), max(speed_v, 1e-3)


def view_direction(elevation, azimuth):
    """Unit vector from the scene towards the viewer of a matplotlib 3D view (degrees)."""
    e, a = np.radians(elevation), np.radians(azimuth)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def visible_layer(xs, ys, zs, direction, cells):
    """Which faces of a grid patch (shape (rows - 1, cols - 1)) to draw when seen from
    `direction`, so that the view shows one layer of the surface.

    A patch that bends round (a tube seen from the top, a cylinder seen past its rim)
    shows two translucent sheets on top of each other in projection: faces turned towards
    the viewer and faces turned away, in regions separated by the silhouette. Where faces
    of two regions (faces of one facing sign, connected through edges) overlap in the
    view, only the region holding more curve nodes (`cells`: the (row, col) of the faces
    the nodes lie on) is drawn, the nearer one on a tie; faces that overlap nothing stay.
    The curve itself is always drawn in full, over the patch.
    """
    points = np.stack([xs, ys, zs], axis=-1)
    normal = np.cross(points[1:, 1:] - points[:-1, :-1], points[:-1, 1:] - points[1:, :-1])
    facing = normal @ direction >= 0.0
    label = -np.ones(facing.shape, dtype=int)
    regions = 0
    for start in zip(*np.nonzero(label < 0), strict=True):
        if label[start] >= 0:
            continue
        label[start], stack = regions, [start]
        while stack:  # flood fill through edges, among faces of one facing sign
            i, j = stack.pop()
            for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                if 0 <= a < facing.shape[0] and 0 <= b < facing.shape[1] and label[a, b] < 0 \
                        and facing[a, b] == facing[i, j]:
                    label[a, b] = regions
                    stack.append((a, b))
        regions += 1
    keep = np.ones(facing.shape, dtype=bool)
    if regions == 1:
        return keep
    nodes = np.zeros(regions)
    for row, col in cells:
        if 0 <= row < facing.shape[0] and 0 <= col < facing.shape[1]:
            nodes[label[row, col]] += 1
    # Face centres projected on the view plane and their depth towards the viewer.
    centre = 0.25 * (points[1:, 1:] + points[:-1, :-1] + points[1:, :-1] + points[:-1, 1:])
    centre, flat_label = centre.reshape(-1, 3), label.ravel()
    depth = centre @ direction
    plane = centre - np.outer(depth, direction)
    # A face's size: its longer diagonal; two faces overlap when their projected centres
    # are closer than 0.6 of the larger one's size.
    size = np.maximum(np.linalg.norm(points[1:, 1:] - points[:-1, :-1], axis=-1),
                      np.linalg.norm(points[1:, :-1] - points[:-1, 1:], axis=-1)).ravel()
    reach = 0.6 * np.maximum(size[:, None], size[None, :])
    close = np.sum((plane[:, None, :] - plane[None, :, :]) ** 2, axis=-1) < reach**2
    close &= flat_label[:, None] != flat_label[None, :]
    # Face i gives way to an overlapping face j of a region with more nodes (nearer on a tie).
    rank_i, rank_j = nodes[flat_label][:, None], nodes[flat_label][None, :]
    loses = close & ((rank_j > rank_i) | ((rank_j == rank_i) & (depth[None, :] > depth[:, None])))
    return ~np.any(loses, axis=1).reshape(facing.shape)


def _node_cells(surface, solutions, u_range, v_range, resolution):
    """(row, col) of the patch faces the nodes lie on (periodic coordinates wrapped)."""
    cells = []
    for sol in solutions:
        u, v = np.asarray(sol.u, dtype=float), np.asarray(sol.v, dtype=float)
        ok = np.isfinite(u) & np.isfinite(v)
        u, v = u[ok], v[ok]
        for values, rng, period in ((u, u_range, surface.period[0]), (v, v_range, surface.period[1])):
            if period is not None:
                values -= np.floor((values - rng[0]) / period) * period
        col = np.floor((u - u_range[0]) / (u_range[1] - u_range[0]) * (resolution - 1)).astype(int)
        row = np.floor((v - v_range[0]) / (v_range[1] - v_range[0]) * (resolution - 1)).astype(int)
        cells.extend(zip(np.clip(row, 0, resolution - 2), np.clip(col, 0, resolution - 2), strict=True))
    return cells


def draw_surface(ax, xs, ys, zs, *, alpha=0.35, colour=SURFACE_COLOUR, grid=True, keep=None):
    """A translucent, shaded surface patch, with faint coordinate lines when `grid`.

    `keep`: boolean (rows - 1, cols - 1), the faces to draw (default all), e.g. the
    `visible_layer` of a view.
    """
    from matplotlib.colors import LightSource
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    points = np.stack([xs, ys, zs], axis=-1)
    if keep is None:
        keep = np.ones((xs.shape[0] - 1, xs.shape[1] - 1), dtype=bool)
    rows, cols = np.nonzero(keep)
    quads = np.stack([points[rows, cols], points[rows, cols + 1], points[rows + 1, cols + 1],
                      points[rows + 1, cols]], axis=1)
    patch = Poly3DCollection(quads, facecolors=colour, alpha=alpha, shade=True,
                             lightsource=LightSource(azdeg=315, altdeg=50), linewidths=0.0,
                             antialiased=True, zorder=1)
    ax.add_collection3d(patch)
    ax.auto_scale_xyz(xs[:-1, :-1][keep], ys[:-1, :-1][keep], zs[:-1, :-1][keep], ax.has_data())
    if grid:
        stride = max(1, xs.shape[0] // 12)
        segments = []
        # Coordinate lines every `stride` rows and columns, along the edges of kept faces.
        padded = np.zeros((keep.shape[0] + 2, keep.shape[1] + 2), dtype=bool)
        padded[1:-1, 1:-1] = keep
        for i in range(0, xs.shape[0], stride):  # along u (a row), edge (i, j)-(i, j + 1)
            edge = padded[i, 1:-1] | padded[i + 1, 1:-1]
            segments.extend(np.stack([points[i, :-1][edge], points[i, 1:][edge]], axis=1))
        for j in range(0, xs.shape[1], stride):  # along v (a column), edge (i, j)-(i + 1, j)
            edge = padded[1:-1, j] | padded[1:-1, j + 1]
            segments.extend(np.stack([points[:-1, j][edge], points[1:, j][edge]], axis=1))
        if segments:
            ax.add_collection3d(Line3DCollection(segments, colors=[(0.25, 0.3, 0.4, 0.25)], linewidths=0.4,
                                                 zorder=2))
    return patch


def _draw_curve(ax, solution, values, norm, cmap, linewidth, plain_colour):
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    xyz = np.asarray(solution.xyz, dtype=float)
    if values is None:
        (line,) = ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color=plain_colour, linewidth=linewidth,
                          zorder=5, solid_capstyle="round")
        return line
    segments = np.stack([xyz[:-1], xyz[1:]], axis=1)
    lines = Line3DCollection(segments, cmap=cmap, norm=norm, linewidths=linewidth, zorder=5,
                             capstyle="round")
    lines.set_array(0.5 * (values[1:] + values[:-1]))
    # A thin dark outline under the coloured line keeps pale colours readable on the patch.
    ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color="0.15", linewidth=linewidth + 1.2, zorder=4)
    ax.add_collection(lines)
    return lines


def curve_3d(solution, surface, ax=None, *, color="axial_stress", view="elevated", margin=0.5,
             resolution=40, colorbar=True, cmap=None, linewidth=3.0, vmin=None, vmax=None,
             patch=None, surface_alpha=0.35, grid=True, labels=None, ticks=True, tether=True,
             legend=True, one_layer=True):
    """The solved curve on a translucent patch of its surface, coloured by a field.

    Args:
        solution: an `ec.Solution`, or a list of them drawn on one patch with one colour scale.
        surface: the scene's surface.
        color: a per-node field of the solution ("axial_stress" (eq.48a), "stretch", "k_g",
            "k_n", "tau_g", "phi", "k" for sqrt(k_g^2 + k_N^2)), an array of N values, or
            None for plain lines (one colour per solution).
        view: "front", "top", "elevated" or an (elevation, azimuth) pair in degrees.
        margin: padding of the surface patch around the curves, as a fraction of their
            3D extent; `patch = ((u_min, u_max), (v_min, v_max))` sets it explicitly.
        vmin, vmax: colour-scale limits; by default signed fields get a scale symmetric
            about zero (so zero stress is white) and others their data range.
        labels: names, one per solution: a legend for plain lines, text at the free ends
            for coloured ones (`legend=False` leaves the legend to the caller).
        ticks: False hides the axis ticks and panes for a clean picture.
        tether: mark node 0, the tether, with a black dot (as in the paper's figures).
        one_layer: where the patch folds over itself in this view (a tube seen from the
            top), draw only the sheet holding more of the curve (`visible_layer`) instead
            of two translucent sheets on top of each other.

    Returns the 3D axes; `ax.colorbar_` is the colour bar (or None) and `ax.mappable_`
    the coloured line collection (or None).
    """
    plt = _pyplot()
    solutions = _as_list(solution)
    if ax is None:
        fig = plt.figure(figsize=(5.2, 4.6))
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
    else:
        ax.computed_zorder = False  # draw order: patch, then curves, then tethers
    u_range, v_range = patch_range(surface, solutions, margin) if patch is None else patch
    xs, ys, zs = surface_patch(surface, solutions, resolution=resolution, patch=(u_range, v_range))
    elevation, azimuth = VIEWS[view] if isinstance(view, str) else view
    keep = None
    if one_layer:
        cells = _node_cells(surface, solutions, u_range, v_range, resolution)
        keep = visible_layer(xs, ys, zs, view_direction(elevation, azimuth), cells)
    draw_surface(ax, xs, ys, zs, alpha=surface_alpha, grid=grid, keep=keep)
    ax.patch_faces_ = keep  # which faces were drawn (None: all)

    values = None if color is None else [_values(s, color) for s in solutions]
    name = color if isinstance(color, str) else None
    cmap = _default_cmap(name if color is not None else None) if cmap is None else cmap
    norm = None if values is None else colour_norm(values, name, vmin, vmax)
    mappable = None
    for i, sol in enumerate(solutions):
        artist = _draw_curve(ax, sol, None if values is None else values[i], norm, cmap, linewidth,
                             plain_colour=f"C{i}")
        if labels is not None and values is None:
            artist.set_label(labels[i])
        mappable = artist if values is not None else mappable
        if tether:
            ax.scatter(*np.asarray(sol.xyz, dtype=float)[0], color="black", s=36, depthshade=False, zorder=6,
                       label="tether" if i == 0 else None)
    if labels is not None and values is not None:
        for i, sol in enumerate(solutions):
            end = np.asarray(sol.xyz, dtype=float)[-1]
            ax.text(*end, f" {labels[i]}", fontsize=8, zorder=7)
    if labels is not None and values is None and legend:
        ax.legend(loc="upper left", fontsize=8, frameon=False)

    drawn = np.ones(xs.shape, dtype=bool)
    if keep is not None:  # the box fits the drawn faces' corners
        drawn[:] = False
        for di in (0, 1):
            for dj in (0, 1):
                drawn[di:di + keep.shape[0], dj:dj + keep.shape[1]] |= keep
    points = np.concatenate([np.asarray(s.xyz, dtype=float) for s in solutions]
                            + [np.stack([xs[drawn], ys[drawn], zs[drawn]], axis=1)])
    _equal_aspect(ax, points)
    ax.view_init(elev=elevation, azim=azimuth)
    _style_axes(ax, elevation, ticks)
    ax.colorbar_ = None
    ax.mappable_ = mappable
    if colorbar and mappable is not None:
        ax.colorbar_ = ax.figure.colorbar(mappable, ax=ax, shrink=0.65, pad=0.08,
                                          label=FIELD_LABELS.get(name, name or "value"))
        ax.colorbar_.formatter.set_powerlimits((-2, 3))
        ax.colorbar_.update_ticks()
    return ax


def _style_axes(ax, elevation, ticks):
    from matplotlib.ticker import MaxNLocator

    if not ticks:
        ax.set_axis_off()
        return
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(3))
        axis.pane.set_alpha(0.0)
        axis._axinfo["grid"]["color"] = (0.8, 0.8, 0.8, 0.6)
    ax.tick_params(labelsize=7, pad=-1)
    labels = {"x": ax.set_xlabel, "y": ax.set_ylabel, "z": ax.set_zlabel}
    for name, setter in labels.items():
        setter(name, fontsize=8, labelpad=-6)
    # A nearly flat direction has no room for tick labels: one tick at its centre.
    for axis, thin, limits in zip((ax.xaxis, ax.yaxis, ax.zaxis), getattr(ax, "thin_axes_", (False,) * 3),
                                  (ax.get_xlim(), ax.get_ylim(), ax.get_zlim()), strict=True):
        if thin:
            axis.set_ticks([round(0.5 * (limits[0] + limits[1]), 2)])
    # An axis seen end-on only clutters the picture: hide it in the front and top views.
    if abs(elevation) < 1e-6:
        ax.set_yticks([])
        ax.set_ylabel("")
    if abs(abs(elevation) - 90.0) < 1e-6:
        ax.set_zticks([])
        ax.set_zlabel("")


def three_views(solution, surface, *, color="axial_stress", title=None, reference=None, fig=None,
                figsize=None, **kwargs):
    """The paper's front, top and elevated views side by side, sharing one colour scale.

    Args:
        solution, surface, color: as in `curve_3d` (solution may be a list).
        title: figure title.
        reference: an `ec.ReferenceCurve` (or a list, one per solution) to draw the
            stress-free space curve in an extra panel on the left, as the paper does.
        fig: a figure to draw into (default: a new one).
        **kwargs: passed on to `curve_3d` (margin, vmin, vmax, labels, ticks...).

    Returns the list of axes: [reference panel if any,] front, top, elevated.
    """
    plt = _pyplot()
    panels = 3 + (reference is not None)
    if fig is None:
        fig = plt.figure(figsize=figsize or (3.8 * panels + 0.9, 4.0))
    solutions = _as_list(solution)
    if color is not None and "vmin" not in kwargs and "vmax" not in kwargs:
        norm = colour_norm([_values(s, color) for s in solutions], color if isinstance(color, str) else None)
        kwargs = dict(kwargs, vmin=norm.vmin, vmax=norm.vmax)
    axes = []
    # Panels side by side, with a strip on the right for the shared colour bar.
    width = (0.93 if color is not None else 1.0) / panels

    bottom = 0.1 if color is None and kwargs.get("labels") is not None else 0.02  # room for a legend

    def panel(i):
        return fig.add_axes((i * width, bottom, width, 0.88 - bottom), projection="3d", computed_zorder=False)

    if reference is not None:
        ax = panel(0)
        reference_3d(reference, ax=ax, view="elevated")
        ax.set_title("reference space curve", fontsize=10)
        axes.append(ax)
    for i, name in enumerate(("front", "top", "elevated")):
        ax = panel(panels - 3 + i)
        curve_3d(solution, surface, ax=ax, color=color, view=name, colorbar=False, legend=False, **kwargs)
        ax.set_title(name, fontsize=10)
        axes.append(ax)
    if color is None and kwargs.get("labels") is not None:
        handles, names = axes[-1].get_legend_handles_labels()
        fig.legend(handles, names, loc="lower center", ncol=min(len(names), 5), fontsize=8, frameon=False)
    if color is not None:
        bar = fig.colorbar(axes[-1].mappable_, cax=fig.add_axes((0.945, 0.18, 0.012, 0.6)),
                           label=FIELD_LABELS.get(color, color) if isinstance(color, str) else "value")
        bar.formatter.set_powerlimits((-2, 3))
        bar.update_ticks()
        axes[-1].colorbar_ = bar
    if title:
        fig.suptitle(title, fontsize=11)
    return axes


def reference_space_curve(reference, nodes=201):
    """Positions (nodes, 3) and arc lengths (nodes,) of the stress-free curve with
    curvature kbar(s) and torsion taubar(s), from the Frenet-Serret equations
    T' = k N, N' = -k T + tau B, B' = -tau N (RK4), starting at the origin along x with
    the principal normal along y."""
    length = float(np.asarray(reference.length))
    s = np.linspace(0.0, length, nodes)
    # RK4 needs kbar and taubar at the half steps too.
    fine = np.linspace(0.0, length, 2 * nodes - 1)
    kappa, tau = (np.asarray(a, dtype=float) for a in reference_values(reference, fine))

    def rhs(state, k, t):
        _, tangent, normal, binormal = state
        return np.stack([tangent, k * normal, -k * tangent + t * binormal, -t * normal])

    state = np.stack([np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                      np.array([0.0, 0.0, 1.0])])
    positions = [state[0]]
    h = s[1] - s[0]
    for i in range(nodes - 1):
        k0, k1, k2 = kappa[2 * i], kappa[2 * i + 1], kappa[2 * i + 2]
        t0, t1, t2 = tau[2 * i], tau[2 * i + 1], tau[2 * i + 2]
        a = rhs(state, k0, t0)
        b = rhs(state + 0.5 * h * a, k1, t1)
        c = rhs(state + 0.5 * h * b, k1, t1)
        d = rhs(state + h * c, k2, t2)
        state = state + h * (a + 2 * b + 2 * c + d) / 6.0
        positions.append(state[0])
    return np.asarray(positions), s


def reference_values(reference, s):
    """kbar and taubar of a `ReferenceCurve` at arc lengths `s`, in one compiled call
    (curvature callables, e.g. from `from_space_curve`, are slow op by op)."""
    return _reference_values_program()(reference, np.asarray(s, dtype=float))


@functools.lru_cache(maxsize=1)
def _reference_values_program():
    from . import _compilation  # one program per reference structure and shape, kept

    return _compilation.jit(lambda reference, s: (reference.kappa_at(s), reference.tau_at(s)))


def reference_3d(reference, ax=None, *, view="elevated", nodes=201, linewidth=2.5, colour="0.2",
                 ticks=True):
    """The reference (stress-free) space curve of an `ec.ReferenceCurve` or `ec.Scene`, or
    a list of them; its start (where the tether goes) is marked. Returns the 3D axes."""
    plt = _pyplot()
    if ax is None:
        fig = plt.figure(figsize=(4.6, 4.6))
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
    references = list(reference) if isinstance(reference, (list, tuple)) else [reference]
    points = []
    for i, ref in enumerate(references):
        ref = getattr(ref, "reference", ref)  # a Scene gives its reference curve
        xyz, _ = reference_space_curve(ref, nodes)
        line_colour = colour if len(references) == 1 else f"C{i}"
        ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color=line_colour, linewidth=linewidth, zorder=5)
        ax.scatter(*xyz[0], color="black", s=30, depthshade=False, zorder=6)
        points.append(xyz)
    _equal_aspect(ax, np.concatenate(points))
    elevation, azimuth = VIEWS[view] if isinstance(view, str) else view
    ax.view_init(elev=elevation, azim=azimuth)
    _style_axes(ax, elevation, ticks)
    return ax


def reference_terms(solution):
    """What each field is compared with in eq.23, per node: kbar cos(phi) / Lam^2 for k_g,
    kbar sin(phi) / Lam^2 for k_N, (taubar - dphi/ds) / Lam for tau_g (dphi/ds per unit
    reference length, second-order differences), |kbar| / Lam^2 for the total curvature k,
    1 for the stretch and 0 for the axial stress."""
    s = np.asarray(solution.s, dtype=float)
    phi = np.asarray(solution.phi, dtype=float)
    lam = np.asarray(solution.stretch, dtype=float)
    kappa = np.asarray(solution.kappa_bar, dtype=float)
    tau = np.asarray(solution.tau_bar, dtype=float)
    dphi = np.gradient(phi, s, edge_order=2)
    return {
        "k_g": kappa * np.cos(phi) / lam**2,
        "k_n": kappa * np.sin(phi) / lam**2,
        "tau_g": (tau - dphi) / lam,
        "k": np.abs(kappa) / lam**2,
        "stretch": np.ones_like(s),
        "axial_stress": np.zeros_like(s),
    }


REFERENCE_LABELS = {
    "k_g": "$\\bar k\\cos\\phi/\\Lambda^2$",
    "k_n": "$\\bar k\\sin\\phi/\\Lambda^2$",
    "tau_g": "$(\\bar\\tau - \\phi')/\\Lambda$",
    "k": "$|\\bar k|/\\Lambda^2$",
    "stretch": "$\\Lambda = 1$",
    "axial_stress": "0",
}


def profiles(solution, ax=None, *, fields=("k_g", "k_n", "tau_g", "stretch", "phi"), reference=True,
             label=None, color=None):
    """Fields against reference arc length s, one panel each.

    Beside each field the reference value it is measured against in eq.23 is drawn dashed
    (see `reference_terms`): the energy density is zero exactly where the two coincide
    and the stretch is 1. phi has no reference value (it is free). Call again with
    `ax=` the returned axes to overlay another solution (give `label` and `color`).
    Extra field names: "k" (sqrt(k_g^2 + k_N^2)), "k_n2", "axial_stress", "u", "v".

    Returns the array of axes, one per field.
    """
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(len(fields), 1, figsize=(6.4, 1.55 * len(fields) + 0.5), sharex=True,
                               layout="constrained")
    axes = np.atleast_1d(ax)
    if axes.size != len(fields):
        raise ValueError(f"profiles needs one axis per field ({len(fields)}), got {axes.size}.")
    s = np.asarray(solution.s, dtype=float)
    terms = reference_terms(solution) if reference else {}
    colour = "C0" if color is None else color
    for axis, name in zip(axes.ravel(), fields, strict=True):
        values = _values(solution, name)
        # The stretch is drawn as Lam - 1: its departures from 1 are often parts in a million.
        shift = 1.0 if name == "stretch" else 0.0
        axis.plot(s, values - shift, color=colour, linewidth=1.8, label=label or "equilibrium")
        if name in terms:
            axis.plot(s, terms[name] - shift, color="0.3" if color is None else colour, linestyle="--",
                      linewidth=1.2, alpha=0.8,
                      label=("reference " if label is None else f"{label}: ") + REFERENCE_LABELS[name])
        axis.set_ylabel("$\\Lambda - 1$" if name == "stretch" else FIELD_LABELS.get(name, name), fontsize=9)
        axis.tick_params(labelsize=8)
        plain_ticks(axis)  # a nearly constant field reads 1.0517, not 1e-9 + 1.0516999
        axis.legend(loc="best", fontsize=7, frameon=False)
        axis.grid(alpha=0.3)
    axes.ravel()[-1].set_xlabel("reference arc length $s$")
    return ax


def _equal_aspect(ax, points, zoom=1.0):
    """Equal scale on x, y and z, with a box fitted to the data (thin directions kept
    visible)."""
    points = points[np.all(np.isfinite(points), axis=1)]
    if points.size == 0:
        return
    lo, hi = points.min(axis=0), points.max(axis=0)
    span = hi - lo
    biggest = max(float(span.max()), 1e-9)
    thin = span < 0.25 * biggest  # too short a box side for more than one tick label
    span = np.maximum(span, 0.08 * biggest)
    centre = 0.5 * (lo + hi)
    for setter, c, w in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, span, strict=True):
        setter(c - 0.5 * w, c + 0.5 * w)
    ax.set_box_aspect(span, zoom=zoom)
    ax.thin_axes_ = thin
from ._sweep_plot import is_geometric, phase_diagram, plain_ticks, sweep_line  # noqa: E402, F401 (re-exported)
