"""Derivatives of the spline's energy from its sample points: value, gradient and the
banded Hessian in control points, by the chain rule through the constant basis rows.

The spline's energy is a sum over sample points of a density that depends only on the
values the spline takes there: z_q = (w, w', w'', phi, phi') at the Gauss points and
(w, w') at the constraint points, each a fixed linear combination of degree + 1 control
points (`_bspline.basis_rows`). So

    E(c) = F(B c),   grad E = B^T grad F,   H = B^T (blockdiag of d^2F/dz_q^2) B,

and d^2F/dz_q^2 at every point at once is one Hessian-vector product of F per entry of
z_q, the tangent being that entry at every point (F has no cross terms between points):
8 products of F (6 when phi is eliminated) where the coloured products of the whole
energy need 3 (2 * 3 + 1) = 21 of E. Each point's 8 x 8 block becomes a
(4 C) x (4 C) block over its control points, the blocks of one knot interval are
summed, and those (N - 3) interval blocks are gathered into the block-tridiagonal
layout of `_hessian.banded_hessian`, whose matrix this equals to rounding
(tests/test_discretisation.py). Shapes: control points (N, 3); z at the Gauss points
(M, 3 orders, 3 components), at the constraint points (M_c, 2 orders, 2 components).

The same assembly gives J^T J of the stretch for the spline's retraction
(`stretch_normal_matrix`): there each point contributes a rank-one block.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _energy
from ._curve_geometry import darboux, squared_length
from ._discretisation import Samples
from ._linalg import BlockTridiagonal, Dense

SUPPORT = 4  # control points under one sample point (degree + 1, cubic)


def _samples(rows, first, control, orders):
    """z (M, orders, C): sum_k rows[o, q, k] control[first_q + k] (unit-interval derivatives)."""
    local = control[first[:, None] + np.arange(SUPPORT)[None, :]]  # (M, 4, C)
    return jnp.einsum("oqk,qkc->qoc", jnp.asarray(rows[:orders]), local)


@functools.lru_cache(maxsize=None)
def _gather_table(n, block_nodes, components):
    """Flat indices into the interval blocks (N - 3, 4, C, 4, C), padded by one zero,
    for every entry of the block-tridiagonal diagonal (K, b, b) and lower (K - 1, b, b)
    blocks: up to 4 intervals hold both an entry's control points. Returns (diag index
    (K, b, b, 4), lower index (K - 1, b, b, 4), padded diagonal (K, b) 1.0 past n)."""
    g, c = block_nodes, components
    k = -(-n // g)
    intervals = n - (SUPPORT - 1)
    size = intervals * (SUPPORT * c) ** 2
    il = np.arange(g)
    comp = np.arange(c)

    def table(row_block_offset):
        kb = np.arange(k - row_block_offset)[:, None, None, None, None]
        i = (kb + row_block_offset) * g + il[None, :, None, None, None]
        a = comp[None, None, :, None, None]
        j = kb * g + il[None, None, None, :, None]
        b = comp[None, None, None, None, :]
        shape = (k - row_block_offset, g, c, g, c)
        i, a, j, b = (np.broadcast_to(z, shape) for z in (i, a, j, b))
        out = np.full(shape + (SUPPORT,), size)
        for slot in range(SUPPORT):
            m = np.maximum(i, j) - (SUPPORT - 1) + slot  # the interval holding both
            ok = (m >= 0) & (m < intervals) & (m <= np.minimum(i, j)) & (i < n) & (j < n)
            flat = ((((m * SUPPORT + (i - m)) * c + a) * SUPPORT + (j - m)) * c + b)
            out[..., slot] = np.where(ok, flat, size)
        return out.reshape(k - row_block_offset, g * c, g * c, SUPPORT)

    padded = (np.arange(k * g) >= n).astype(float)
    padded = np.repeat(padded, c).reshape(k, g * c)
    return table(0), table(1), padded


def assemble(local, first, n, block_nodes, components):
    """Block-tridiagonal matrix sum_q P_q^T local_q P_q, where local_q (4, C, 4, C) acts on
    control points first_q .. first_q + 3 (first (M,), constant); identity past n."""
    intervals = n - (SUPPORT - 1)
    return from_intervals(jnp.zeros((intervals,) + local.shape[1:]).at[first].add(local),
                          n, block_nodes, components)


def from_intervals(per_interval, n, block_nodes, components):
    """Block-tridiagonal matrix from the blocks of the N - 3 knot intervals
    (N - 3, 4, C, 4, C), each over the interval's control points j .. j + 3."""
    flat = jnp.concatenate([per_interval.reshape(-1), jnp.zeros(1)])
    diag_idx, lower_idx, padded = _gather_table(n, block_nodes, components)
    diag = jnp.sum(flat[diag_idx], axis=-1) + jax.vmap(jnp.diag)(jnp.asarray(padded))
    lower = jnp.sum(flat[lower_idx], axis=-1)
    return BlockTridiagonal(diag, lower, n * components)


def _group_blocks(rows, columns, orders, components, per_group):
    """sum_q R_q^T H_q R_q over each group of `per_group` consecutive points (the Gauss
    points of one knot interval, or single points): (G, 4, C, 4, C).

    H_q[o', a, o, b] = columns[(o, b)][q, o', a], the point Hessians' columns (entries
    without a column are zero); rows (>= orders, M, 4). One batched matrix product per
    group: (4 x 4) basis products against (orders x C)^2 Hessian entries, contracted over
    the group's points and both derivative orders."""
    m = rows.shape[1]
    groups = m // per_group
    some = next(iter(columns.values()))
    zero = jnp.zeros((m, orders, components), some.dtype)
    stacked = jnp.stack([jnp.stack([columns[(o, b)][:, :orders, :components] if (o, b) in columns else zero
                                    for b in range(components)]) for o in range(orders)])  # o b q o' a
    stacked = stacked.reshape(orders, components, groups, per_group, orders, components)
    hessian = jnp.transpose(stacked, (2, 3, 4, 0, 5, 1)).reshape(
        groups, per_group * orders * orders, components * components)  # j (p o' o) (a b)
    r = jnp.asarray(rows[:orders]).reshape(orders, groups, per_group, SUPPORT).transpose(1, 2, 0, 3)  # j p o k
    basis = (r[:, :, :, None, :, None] * r[:, :, None, :, None, :]).reshape(
        groups, per_group * orders * orders, SUPPORT * SUPPORT)  # j (p o' o) (k l)
    out = jnp.einsum("jxy,jxz->jyz", basis, hessian).reshape(groups, SUPPORT, SUPPORT, components, components)
    return out.transpose(0, 1, 3, 2, 4)


def _point_sets(disc, n, needs_constraints):
    """(Gauss rows, first, t, weights) and, if needed, (constraint rows, first, t, weights)."""
    t, weights = disc._gauss(n)
    rows, first = disc._rows(n, t, 2)
    gauss = (rows, first, t, weights)
    if not needs_constraints:
        return gauss, None
    tc, wc = disc._constraint_rule(n)
    rows_c, first_c = disc._rows(n, tc, 1)
    return gauss, (rows_c, first_c, tc, wc)


def _value_of_samples(objective, z, zc, lam, gauss, constraint):
    """The objective (energy, plus the augmented Lagrangian of an inextensible rod) from the
    sample values: `_energy.evaluate`'s spline path with the samples given."""
    problem = objective.problem
    disc = problem.discretisation
    length = problem.length
    _, _, t, weights = gauss
    samples = Samples(s=length * jnp.asarray(t), w=z[:, 0, :2], dw=z[:, 1, :2] / length,
                      ddw=z[:, 2, :2] / length**2, phi=z[:, 0, 2], dphi=z[:, 1, 2] / length,
                      weight=length * jnp.asarray(weights))
    g = problem.surface.geometry(samples.w[:, 0], samples.w[:, 1])
    umbilic = problem.surface.umbilic
    d_first = darboux(g, samples.dw, umbilic=umbilic)
    d_second = darboux(g, samples.dw, samples.ddw, umbilic=umbilic)
    lam_sq_c = None
    if constraint is not None:
        _, _, _, wc = constraint
        wc_w = zc[:, 0, :]
        wc_dw = zc[:, 1, :] / length
        a_uu, a_uv, a_vv = problem.surface.first_form(wc_w[:, 0], wc_w[:, 1])
        lam_sq_c = squared_length(a_uu, a_uv, a_vv, wc_dw[:, 0], wc_dw[:, 1])
        weight_c = length * jnp.asarray(wc)
    if disc.stretch_at_constraints:
        stretch = _energy.StretchSamples(lam_sq_c, weight_c)
    else:
        stretch = _energy.StretchSamples(d_first.stretch**2, samples.weight)
    evaluated = ((samples, g, d_first), (samples, g, d_second), stretch)
    value = _energy._energy_of(problem, evaluated)
    if objective.constrained:
        c = lam_sq_c - 1.0
        value = value + objective.constraint_term(c, weight_c / length, lam)
    return value


def derivatives(objective, x, lam):
    """((value, gradient), Hessian) at x (every unknown free), as `Objective.derivatives`
    returns them for a banded discretisation: a `BlockTridiagonal` with blocks of
    max(block_nodes, 3) control points, or `Dense` for a dense linear solver."""
    problem = objective.problem
    disc = problem.discretisation
    n, components = problem.nodes, objective.components
    needs_constraints = objective.constrained or disc.stretch_at_constraints
    gauss, constraint = _point_sets(disc, n, needs_constraints)

    def to_samples(y):
        control = objective._node_array(y)
        z = _samples(gauss[0], gauss[1], control, 3)
        zc = None if constraint is None else _samples(constraint[0], constraint[1], control[:, :2], 2)
        return z, zc

    z, zc = to_samples(x)
    (value, (g_z, g_zc)), hvp = jax.linearize(
        jax.value_and_grad(lambda a, b: _value_of_samples(objective, a, b, lam, gauss, constraint),
                           argnums=(0, 1)), z, zc)
    grad = jax.linear_transpose(to_samples, x)((g_z, g_zc))[0]

    # One tangent per (order, component) of z: that entry at every point.
    entries = [(o, a) for o in range(3) for a in range(components) if not (o == 2 and a == 2)]
    tangents_z = np.zeros((len(entries),) + z.shape)
    tangents_c = None if zc is None else np.zeros((len(entries),) + zc.shape)
    for e, (o, a) in enumerate(entries):
        tangents_z[e, :, o, a] = 1.0
        if tangents_c is not None and o < 2 and a < 2:
            tangents_c[e, :, o, a] = 1.0
    columns = jax.vmap(lambda tz, tc: hvp(tz, tc)[1])(
        jnp.asarray(tangents_z), None if tangents_c is None else jnp.asarray(tangents_c))
    cols_z, cols_c = columns  # (E, M, 3, 3), (E, M_c, 2, 2)
    per_interval = _group_blocks(gauss[0], {entry: cols_z[e] for e, entry in enumerate(entries)}, 3,
                                 components, disc.quadrature_points)
    if constraint is not None:
        at_points = _group_blocks(constraint[0], {entry: cols_c[e] for e, entry in enumerate(entries)
                                                  if entry[0] < 2 and entry[1] < 2}, 2, 2, 1)
        if components == 3:
            at_points = jnp.pad(at_points, ((0, 0), (0, 0), (0, 1), (0, 0), (0, 1)))
        per_interval = per_interval.at[constraint[1]].add(at_points)
    block_nodes = max(objective.block_nodes, disc.bandwidth)
    matrix = from_intervals(per_interval, n, block_nodes, components)
    if objective.linear_solver == "dense":
        return (value, grad), Dense(matrix.to_dense())
    return (value, grad), matrix


def stretch_rows(problem, w, at_constraints):
    """Lam^2 (M,) where the spline's stretch is sampled (the constraint points, else the
    Gauss points), and its Jacobian in the control points' coordinates as per-point rows
    over the 4 control points under each point: ((M, 4, 2), first (M,))."""
    disc = problem.discretisation
    n = w.shape[0]
    t = disc._constraint_rule(n)[0] if at_constraints else disc._gauss(n)[0]
    rows, first = disc._rows(n, t, 1)
    length = problem.length

    def lam_sq(z):  # pointwise in z: the gradient of its sum is every point's own
        a_uu, a_uv, a_vv = problem.surface.first_form(z[:, 0, 0], z[:, 0, 1])
        du, dv = z[:, 1, 0] / length, z[:, 1, 1] / length
        return squared_length(a_uu, a_uv, a_vv, du, dv)

    values, pullback = jax.vjp(lam_sq, _samples(rows, first, w, 2))
    point_grad = pullback(jnp.ones_like(values))[0]  # (M, 2 orders, 2 components)
    return values, jnp.einsum("oqk,qoa->qka", jnp.asarray(rows[:2]), point_grad), first


def normal_matrix(local, first, n, components):
    """J^T J (block tridiagonal, blocks of 3 control points) from the rows of J, local
    (M, 4, C) over control points first_q .. first_q + 3."""
    outer = local[:, :, :, None, None] * local[:, None, None, :, :]
    return assemble(outer, first, n, SUPPORT - 1, components)


def transpose_rows(local, first, values, n):
    """J^T values, (N, C), from the rows of J (M, 4, C) and values (M,)."""
    index = first[:, None] + np.arange(SUPPORT)[None, :]
    return jnp.zeros((n, local.shape[2])).at[index].add(local * values[:, None, None])
