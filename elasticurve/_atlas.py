"""Curves on a surface with an atlas: nodes in several charts at once.

A `Surface` with `charts` stores each node's chart in its u coordinate (chart k holds
u + k * offset, `Surface.decode`). Which chart a point uses is a function of the point
alone (`Surface.best_charts`: the primary chart while its quality is at least 0.5, else
the best one), so the discrete energy is a function of the curve's points and twist, not
of the coordinates it was handed in.

fd2 (per node): every stencil is evaluated in the chart of its first node (an edge i,
i+1) or of its centre node (k_g at node i); the neighbours it reads are carried into
that chart by the transition map inverse_k(X_j(w)), their periodic coordinates shifted by
whole periods next to the stencil's node. Where a stencil's nodes share a chart, which is
nearly everywhere, nothing is transformed and the arithmetic is fd2's own. The energy
stays local in the nodes, so the Hessian keeps its band.

Node 0, the tether, stays in the primary chart it is pinned in; edges are evaluated in
the chart of their second node, so node 0 is only read carried into node 1's chart.

spline and chebyshev: their unknowns mix all nodes, so the whole curve is in one chart:
the primary chart, or, where the curve comes near a singular point of it, the chart whose
worst quality along the curve is best (`curve_chart`; chosen again after each pass of the
minimisation, as fd2's charts are). Charts for whole curves alone (`Chart(curves_only=True)`,
the built-in polar surfaces' third chart) are among those it chooses from; nodes one by one
never take them. The chart is carried by the unknowns (node 0's encoded u), and the tether
is pinned in it (`pinned_tether`), a function of the tether the envelope theorem
differentiates through.

Shapes: nodes (N, 3) with columns u (encoded), v, phi; w (N, 2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _edge_march, _programs
from ._curve_geometry import darboux, squared_length
from ._discretisation import Samples
from ._surface import midpoint_geometry, slice_geometry, value_and_two_derivatives
from ._trust_region import wrap


def per_node(problem) -> bool:
    """fd2 carries each node in its own chart; the other discretisations one chart for the
    whole curve (`curve_chart`)."""
    return problem.discretisation.name == "fd2"


# A spline or Chebyshev curve stays in the primary chart while its worst quality there is
# at least this (on the sphere: 30 degrees from a pole). At 0.5 a sphere rod whose worst
# quality was 0.52 slid along the sphere's rotation into the pole region within a pass in
# the primary chart (random_scenes_spline.py, seed 2, scene 14; the other chart held it at
# 0.98). Always taking the chart of best worst quality moved curves far from any pole into
# the second chart, where a latitude 36 degrees from the pole lost a digit of k_g to
# rounding at the end nodes.
KEEP_PRIMARY_CURVE_QUALITY = 0.8


def curve_chart(surface, xyz):
    """The chart of a whole spline or Chebyshev curve with node points xyz (N, 3): the
    primary chart while its quality at every node is at least KEEP_PRIMARY_CURVE_QUALITY,
    else the chart whose worst quality over the nodes is the best (a curve that leaves a
    sphere's pole sideways or passes next to it: the polar chart's coordinates along it
    cannot be interpolated). A function of the curve's points alone, so a solve and
    `ec.energy` of its nodes agree; a constant (no derivative)."""
    worst = jnp.min(surface.chart_qualities(jax.lax.stop_gradient(xyz)), axis=1)  # (K,)
    return jnp.where(worst[0] >= KEEP_PRIMARY_CURVE_QUALITY, 0, jnp.argmax(worst)).astype(jnp.int32)


def tether_in_chart(surface, tether, chart):
    """The tether (2,) in chart `chart` (int), encoded: the tether itself where that is its
    own chart. The transition map is only evaluated, and differentiated, where the chart
    differs: elsewhere its input is a constant, so no derivative of another chart's inverse
    (infinite at that chart's singular points) reaches the tether."""
    changed = chart != surface.decode(tether[0])[0]
    point = jnp.where(changed, tether, jax.lax.stop_gradient(tether))
    cu, cv = surface.to_chart(chart, point[0], point[1], keep=False)
    return jnp.where(changed, jnp.stack([cu, cv]), tether)


def pinned_tether(problem, unknowns):
    """Where node 0 of `unknowns` (N, >= 2) is pinned: the tether, in the chart of the
    unknowns' node 0 where the whole curve is in one chart (`curve_chart`), which may not
    be the tether's own; fd2 pins node 0 in the tether's own chart."""
    surface = problem.surface
    if not surface.atlas or per_node(problem):
        return problem.tether
    chart = jax.lax.stop_gradient(surface.decode(unknowns[0, 0])[0])
    return tether_in_chart(surface, problem.tether, chart)


def chart_values(problem, values, source_chart=0):
    """Node values (N, 3) (u encoded, or plain in chart `source_chart` when that is > 0)
    re-charted by the problem's rule (fd2: `Surface.best_charts` per node over its stencil,
    node 0 in the chart it is given in, where the tether is pinned; the other
    discretisations: the whole curve in its `curve_chart`). Node 0 keeps its periodic
    coordinates as given (a solve pins the tether's own values there, e.g. v0 = 4 on the
    sphere, not 4 - 2 pi), unless the other discretisations move it to another chart
    (`curve_chart`), and periodic coordinates are unwrapped from it along each run of
    nodes in one chart. Identity for surfaces without charts."""
    surface = problem.surface
    if not surface.atlas:
        return values
    u, v = values[:, 0], values[:, 1]
    if source_chart:
        u = surface.encode(source_chart, u)
    xyz = jax.lax.stop_gradient(surface.positions(u, v))
    k0 = jax.lax.stop_gradient(surface.decode(u[0])[0])
    if per_node(problem):
        # A node's chart must serve its whole stencil (i-1, i, i+1): each node takes the worst
        # quality over its stencil.
        q = surface.chart_qualities(xyz, surface.node_chart_count)
        q_prev = jnp.concatenate([q[:, :1], q[:, :-1]], axis=1)
        q_next = jnp.concatenate([q[:, 1:], q[:, -1:]], axis=1)
        k = surface.best_charts(xyz, jnp.minimum(q, jnp.minimum(q_prev, q_next))).at[0].set(k0)
    else:
        k = jnp.full(u.shape, curve_chart(surface, xyz), jnp.int32)
    k = jax.lax.stop_gradient(k)
    # Through the inverse even within one chart: canonical coordinates (a polar angle u < 0
    # is the point across the pole, where chart 0's own normal would point inwards).
    cu, cv = surface.to_chart(k, u, v, keep=False)
    # Node 0 back to its own periodic values (the inverse's canonical range is (-pi, pi]
    # for an azimuth; the tether may be given, or wrapped by the tether loop, in [0, 2 pi)).
    cu0, cv0 = _nearest_period(surface, k[:1], cu[:1], cv[:1], u[:1], v[:1])
    if not per_node(problem):
        # Moved to another chart (`curve_chart`), node 0 takes that chart's canonical
        # values, as `tether_in_chart` pins the tether (fd2's node 0 never moves).
        moved = k[0] != k0
        cu0, cv0 = jnp.where(moved, cu[:1], cu0), jnp.where(moved, cv[:1], cv0)
    cu, cv = cu.at[0].set(cu0[0]), cv.at[0].set(cv0[0])
    cu, cv = _unwrap_runs(surface, k, cu, cv)
    return values.at[:, 0].set(cu).at[:, 1].set(cv)


def _nearest_period(surface, k, u, v, near_u, near_v):
    """Encoded points (u, v) of charts k with their periodic coordinates shifted by whole
    periods of their chart to lie nearest to (near_u, near_v) (encoded, same charts)."""
    periods = [surface._chart(j)[3] for j in range(surface.chart_count)]
    local_u, local_near_u = surface.decode(u)[1], surface.decode(near_u)[1]
    out = []
    for axis, (value, near) in enumerate(((local_u, local_near_u), (v, near_v))):
        per_chart = [value if p[axis] is None else value + p[axis] * jnp.round((near - value) / p[axis])
                     for p in periods]
        out.append(surface._select(k, per_chart))
    return surface.encode(k, out[0]), out[1]


def _unwrap_runs(surface, k, u, v):
    """Shift periodic coordinates by whole periods so that each node lies within half a
    period of the previous one where both are in the same chart."""
    periods = [surface._chart(j)[3] for j in range(surface.chart_count)]
    if all(p == (None, None) for p in periods):
        return u, v

    def step(prev, node):
        k_prev, u_prev, v_prev = prev
        k_i, u_i, v_i = node
        out = []
        for axis, (value, before) in enumerate(((u_i, u_prev), (v_i, v_prev))):
            per_chart = []
            for j in range(surface.chart_count):
                p = periods[j][axis]
                per_chart.append(value if p is None else value + p * jnp.round((before - value) / p))
            shifted = surface._select(k_i, per_chart)
            out.append(jnp.where(k_i == k_prev, shifted, value))
        return (k_i, out[0], out[1]), (out[0], out[1])

    _, (u_rest, v_rest) = jax.lax.scan(step, (k[0], u[0], v[0]), (k[1:], u[1:], v[1:]))
    return jnp.concatenate([u[:1], u_rest]), jnp.concatenate([v[:1], v_rest])


def neighbours(surface, w):
    """(next, prev): next[i] = w[i+1] in the chart of node i, prev[i] = w[i] in the chart
    of node i+1 (both (N-1, 2), encoded)."""
    k = surface.decode(w[:, 0])[0]
    # One transition for both directions (one trace of the maps): sources, targets, anchors.
    source = jnp.concatenate([w[1:], w[:-1]])
    anchor = jnp.concatenate([w[:-1], w[1:]])
    cu, cv = surface.to_chart(jnp.concatenate([k[:-1], k[1:]]), source[:, 0], source[:, 1],
                              anchor[:, 0], anchor[:, 1])
    both = jnp.stack([cu, cv], axis=1)
    m = w.shape[0] - 1
    return both[:m], both[m:]


def window_transitions(surface, w, has_next):
    """An fd2 window's nodes w (3, 2) (encoded) with the outer two carried into the chart
    of the centre node, periodic coordinates next to it, and the derivatives of that map:
    (carried (3, 2), jacobian (3, 2, 2), second derivatives (3, 2, 2, 2)), node by node
    (each node's carried (u, v) depends on its own (u, v) alone: the centre's chart and
    the period shift are piecewise constant in the centre). The window's Hessian is then
    the chain rule on its Hessian in the centre's chart (`_hessian.stencil_hessian`), so
    the transition is differentiated on two lanes per point instead of inside the window's
    reverse pass and its 9 tangents. The carried nodes are (prev, w_1, next) as
    `neighbours` gives them to edge (i-1, i) and the k_g term at node i
    (`_energy.stencil_terms`). Without a next node (`has_next` False: the last window, whose
    w_2 is padding) next is 2 w_1 - prev, read only by the absent k_g term (so its
    derivatives are never used: they are given as the identity's), and w_2 never enters a
    transition."""
    centre = w[1]
    target = surface.decode(centre[0])[0][None]

    def carried(p):
        cu, cv = surface.to_chart(target, p[:1], p[1:], centre[:1], centre[1:])
        return jnp.concatenate([cu, cv])

    ahead = jnp.where(has_next, w[2], w[1])
    value, jacobian, second = jax.vmap(lambda p: value_and_two_derivatives(carried, p))(jnp.stack([w[0], ahead]))
    before, after = value[0], value[1]
    identity, flat = jnp.eye(2), jnp.zeros((2, 2, 2))
    carried_nodes = jnp.stack([before, centre, jnp.where(has_next, after, 2.0 * centre - before)])
    jacobians = jnp.stack([jacobian[0], identity, jnp.where(has_next, jacobian[1], identity)])
    seconds = jnp.stack([second[0], flat, jnp.where(has_next, second[1], flat)])
    return carried_nodes, jacobians, seconds


def _pair_midpoints(g_a, g_b):
    """Midpoint geometry of the pairs (g_a[i], g_b[i]), as fd2 averages an edge's ends."""
    pairs = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), g_a, g_b)
    return slice_geometry(midpoint_geometry(pairs), 0)


def fd2_samples(problem, nodes):
    """fd2's two sample sets and their geometry with every stencil in one chart:
    ((first, g_first), (second, g_second)), the arithmetic of FiniteDifference.samples."""
    surface = problem.surface
    w, phi = nodes[:, :2], nodes[:, 2]
    n = w.shape[0]
    ds = problem.length / (n - 1)
    s_first, s_second = problem.discretisation.sample_positions(problem.length, n)
    nxt, prv = neighbours(surface, w)
    # Edge i in the chart of node i+1: node 0, the tether, keeps the primary chart it is
    # given in (the tether's derivatives are then in the primary chart's coordinates) and is
    # only ever read carried into node 1's chart.
    first = Samples(s=s_first, w=0.5 * (prv + w[1:]), dw=(w[1:] - prv) / ds, ddw=None,
                    phi=0.5 * (phi[1:] + phi[:-1]), dphi=(phi[1:] - phi[:-1]) / ds,
                    weight=jnp.full((n - 1,), ds))
    before, after = prv[:-1], nxt[1:]  # w[i-1] and w[i+1] in the chart of node i, i = 1..N-2
    centre = w[1:-1]
    second = Samples(s=s_second, w=centre, dw=(after - before) / (2.0 * ds),
                     ddw=(after - 2.0 * centre + before) / ds**2, phi=phi[1:-1],
                     dphi=(phi[2:] - phi[:-2]) / (2.0 * ds), weight=jnp.full((n - 2,), ds))
    points = jnp.concatenate([w, prv])  # one trace of the geometry for both point sets
    at_points = surface.geometry(points[:, 0], points[:, 1])
    at_nodes, at_prev = slice_geometry(at_points, slice(0, n)), slice_geometry(at_points, slice(n, None))
    g_first = _pair_midpoints(at_prev, slice_geometry(at_nodes, slice(1, None)))
    return (first, g_first), (second, slice_geometry(at_nodes, slice(1, -1)))


def evaluate(problem, nodes):
    """`_energy.evaluate` for fd2 on a surface with charts: the same structure."""
    (first, g_first), (second, g_second) = fd2_samples(problem, nodes)
    umbilic = problem.surface.umbilic
    d_first = darboux(g_first, first.dw, umbilic=umbilic)
    d_second = darboux(g_second, second.dw, second.ddw, umbilic=umbilic)
    return (first, g_first, d_first), (second, g_second, d_second)


def constraint_values(problem, nodes):
    """Lam^2 - 1 at fd2's edge midpoints (its constraint points) and their weights / L."""
    (first, g), _ = fd2_samples(problem, nodes)
    c = squared_length(g.a_uu, g.a_uv, g.a_vv, first.dw[:, 0], first.dw[:, 1]) - 1.0
    return c, first.weight / problem.length


def node_derivatives(surface, w, length):
    """fd2's second-order w', w'' at every node, each in its node's chart, node 0's in node
    1's chart (one-sided at the ends). Returns (w', w'', w_0 in node 1's chart)."""
    n = w.shape[0]
    ds = length / (n - 1)
    nxt, prv = neighbours(surface, w)
    before, after, centre = prv[:-1], nxt[1:], w[1:-1]
    k = surface.decode(w[:, 0])[0]

    def carried(indices, end):
        target = jnp.full((len(indices),), k[end], jnp.int32)
        u, v = surface.to_chart(target, w[indices, 0], w[indices, 1],
                                jnp.full((len(indices),), w[end, 0]), jnp.full((len(indices),), w[end, 1]))
        return jnp.stack([u, v], axis=1)

    # Node 0 (the tether, in the primary chart, perhaps next to its pole) in node 1's chart.
    h = carried(jnp.array([0, 2, 3]), 1)
    t = carried(jnp.array([n - 2, n - 3, n - 4]), n - 1)
    w0, w1, w2, w3 = h[0], w[1], h[1], h[2]
    e0, e1, e2, e3 = w[-1], t[0], t[1], t[2]
    d1 = jnp.concatenate([((-3.0 * w0 + 4.0 * w1 - w2) / (2.0 * ds))[None], (after - before) / (2.0 * ds),
                          ((3.0 * e0 - 4.0 * e1 + e2) / (2.0 * ds))[None]])
    d2 = jnp.concatenate([((2.0 * w0 - 5.0 * w1 + 4.0 * w2 - w3) / ds**2)[None],
                          (after - 2.0 * centre + before) / ds**2,
                          ((2.0 * e0 - 5.0 * e1 + 4.0 * e2 - e3) / ds**2)[None]])
    return d1, d2, w0


def recharted_state(surface, state):
    """A shot's state (w, w') (4,) moved to the chart its point belongs to (the rule of
    `Surface.best_charts`); w' carried by the transition map's Jacobian."""
    w, dw = state[:2], state[2:]
    xyz = surface.position(w[0], w[1])
    target = jax.lax.stop_gradient(surface.best_charts(xyz[None])[0])

    def move(p):
        cu, cv = surface.to_chart(target[None], p[0][None], p[1][None])
        return jnp.concatenate([cu, cv])

    w_new, dw_new = jax.jvp(move, (w,), (dw,))
    return jnp.concatenate([w_new, dw_new])


def _plain_in_chart(surface, target, p, periods):
    """Plain (decoded) coordinates of tether p (encoded) in chart `target` (a Python int),
    canonical and with periodic coordinates wrapped into [0, period)."""
    cu, cv = surface.to_chart(jnp.full(jnp.shape(p[..., 0]), target, jnp.int32), p[..., 0], p[..., 1], keep=False)
    plain = [surface.decode(cu)[1], cv]
    for axis, period in enumerate(periods):
        if period is not None:
            plain[axis] = plain[axis] - period * jnp.floor(plain[axis] / period)
    return jnp.stack(plain, axis=-1)


def _outer_in_primary(surface, p, gradient, hessian, valley):
    """The tether loop's end point p (encoded, in the chart it was held in) and its outer
    gradient, Hessian and valley direction in the surface's own chart where that chart is
    regular at p (not `degenerate`, so the point is a valid `Scene` tether), else in the
    held chart. With q the reported coordinates and p = f(q) the transition map:
    dE*/dq = J^T g, d2E*/dq2 = J^T H J + sum_i g_i d2f_i/dq2 (exact, also away from a
    critical point), a tangent vector d -> J^-1 d. Returns (chart, q plain, gradient,
    Hessian, valley direction)."""
    held = surface.decode(p[0])[0]
    q0 = _plain_in_chart(surface, 0, p, surface.period)
    degenerate = surface.geometry(q0[0], q0[1]).degenerate
    chart = jnp.where(degenerate, held, 0)
    q = jnp.where(degenerate, p, q0)  # encoded in `chart` (chart 0's encoding is plain)

    def to_held(qq):
        u, v = surface.to_chart(held[None], qq[0][None], qq[1][None])
        return jnp.concatenate([u, v])

    # Both derivatives forward over forward from one trace (with jax.hessian's reverse pass,
    # a second trace for J and LAPACK's solve below, this program was 58 XLA kernels, now 49).
    _, jac, curvature = value_and_two_derivatives(to_held, q)  # curvature (2, 2, 2): d2 p_i / dq dq
    g = jac.T @ gradient
    h = jac.T @ hessian @ jac + jnp.einsum("i,ijk->jk", gradient, curvature)
    # J^-1 valley in closed form (2 x 2), not LAPACK's pivoted solve (three custom calls).
    d = jnp.stack([jac[1, 1] * valley[0] - jac[0, 1] * valley[1],
                   jac[0, 0] * valley[1] - jac[1, 0] * valley[0]]) / (jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0])
    d = d * jnp.where(d[jnp.argmax(jnp.abs(d))] < 0, -1.0, 1.0)
    return chart, jnp.stack([surface.decode(q[0])[1], q[1]]), g, 0.5 * (h + h.T), d


outer_in_primary = jax.jit(_outer_in_primary)


def _loop_ends_in_primary(surface, tether, gradient, hessian, valley, path):
    """`_outer_in_primary` of the tether loops' end points (S, ...), the chart each loop held
    its tether in (S,), and their paths (S, steps, 2) in the surface's own chart: one
    program, where op by op the chart arithmetic would be a dozen programs of its own."""
    chart, q, g, h, d = jax.vmap(lambda *a: _outer_in_primary(surface, *a))(tether, gradient, hessian, valley)
    held = surface.decode(tether[:, 0])[0]
    return chart, q, g, h, d, held, _plain_in_chart(surface, 0, path, surface.period)


def charts_on_host(surface, u):
    """The chart index of every encoded u, on the host (`Surface.decode` in NumPy). NaN
    entries (unused path slots) give chart 0."""
    return surface.decode(np.nan_to_num(np.asarray(u, dtype=float), nan=0.0), xp=np)[0]


def ends_in_primary_on_host(surface, tether, gradient, hessian, valley, path):
    """`_loop_ends_in_primary` of loops that held their tether in the surface's own chart
    at every step (`charts_on_host` all 0), in NumPy: there the transition is the identity
    (J = I, no curvature), so the reported values are the loop's own, its coordinates
    wrapped into [0, period) and its valley direction signed as the program signs it. The
    ends program (48 XLA kernels on the sphere, 0.3 s to trace and 0.6-0.8 s to compile) is then not
    needed; a loop that visited another chart still takes it."""
    periods = np.array([0.0 if p is None else p for p in surface.period])
    plain = lambda q: wrap(np.asarray(q, dtype=float), periods, xp=np)  # noqa: E731
    valley = np.asarray(valley, dtype=float)
    largest = np.take_along_axis(valley, np.argmax(np.abs(valley), axis=-1)[:, None], axis=-1)
    hessian = np.asarray(hessian, dtype=float)
    zeros = np.zeros(np.shape(tether)[0], np.int32)
    return (zeros, plain(tether), np.asarray(gradient, dtype=float), 0.5 * (hessian + np.swapaxes(hessian, 1, 2)),
            valley * np.where(largest < 0, -1.0, 1.0), zeros, plain(path))


def loop_ends_stage(surface, starts: int, steps: int):
    """`_loop_ends_in_primary` as a stage of `_programs.compile_chain`, with placeholders of
    `starts` loops of `steps` steps: the tether loop compiles it beside its first programs,
    and `loop_ends_in_primary` then finds it compiled."""
    args = (surface, np.zeros((starts, 2)), np.zeros((starts, 2)), np.zeros((starts, 2, 2)), np.zeros((starts, 2)),
            np.zeros((starts, steps, 2)))
    return ("tether_ends", _loop_ends_in_primary, {}, lambda *_: args)


def loop_ends_in_primary(surface, tether, gradient, hessian, valley, path):
    """`_loop_ends_in_primary` compiled (once per surface structure and shapes)."""
    args = (surface, tether, gradient, hessian, valley, path)
    (program,), _, _ = _programs.compile_chain([("tether_ends", _loop_ends_in_primary, {}, lambda: args)])
    return program(*args)


def edge_stretch(surface, w, length):
    """fd2's stretch of every edge (N-1,) with each edge in the chart of its second node
    and its first node carried there, the metric averaged over its ends (as
    `fd2_samples`)."""
    n = w.shape[0]
    ds = length / (n - 1)
    _, prv = neighbours(surface, w)
    both = jnp.concatenate([prv, w[1:]])
    a_uu, a_uv, a_vv = (0.5 * (a[: n - 1] + a[n - 1:]) for a in surface.first_form(both[:, 0], both[:, 1]))
    du, dv = (w[1:, 0] - prv[:, 0]) / ds, (w[1:, 1] - prv[:, 1]) / ds
    return jnp.sqrt(squared_length(a_uu, a_uv, a_vv, du, dv))


def retract(objective, x, step):
    """`Objective.retract` (fd2) on a surface with charts: x + step with every edge's
    stretch set to its linearised prediction, marching from the tether, each edge in the
    chart of its second node (the retracted first node carried into it by the transition
    map, as fd2 evaluates the edge), so that a curve across charts keeps Newton's steps
    long where stretching is stiff."""
    problem = objective.problem
    surface, n, c = problem.surface, problem.nodes, objective.components
    ds = problem.length / (n - 1)

    def stretch(y):
        return edge_stretch(surface, objective.nodes(y)[:, :2], problem.length)

    target, d_target = jax.jvp(stretch, (x,), (step,))
    target = target + d_target
    moved = (x + step).reshape(n, c)
    w_new = moved[:, :2]
    _, prv = neighbours(surface, w_new)
    edges = w_new[1:] - prv  # edge i in the chart of node i + 1
    k = surface.decode(w_new[:, 0])[0]

    def march(w_i, inputs):
        edge, want, k_next, anchor = inputs
        cu, cv = surface.to_chart(k_next[None], w_i[:1], w_i[1:], anchor[:1], anchor[1:])
        start = jnp.concatenate([cu, cv])
        w_next = _edge_march.next_node(surface, start, _edge_march.metric_at(surface, start), edge, want, ds)
        return w_next, w_next

    _, rest = jax.lax.scan(march, w_new[0], (edges, target, k[1:], w_new[1:]))
    # A node whose chart index the march would change (a step of a whole chart offset) is
    # no retraction: keep the plain step there.
    rest = jnp.where((surface.decode(rest[:, 0])[0] == k[1:])[:, None], rest, w_new[1:])
    retracted = moved.at[1:, :2].set(rest).reshape(-1)
    return jnp.where(objective.mask > 0, retracted, x + step)
