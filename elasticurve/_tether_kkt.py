"""The inextensible rod's outer Hessian in O(N): the KKT system of the inner problem,
block tridiagonal once unknowns and multipliers are ordered by node blocks.

For an inextensible rod the outer Hessian is d2E*/dp2 = L_pp + r^T dx + c_p^T dmu, with
(dx, dmu) the solution of the inner problem's KKT system (implicit differentiation of its
optimality conditions; the tether gradient of PHYSICS.md differentiated once more)

    [[H, J^T], [J, 0]] [dx; dmu] = -[r; c_p],

H the augmented Lagrangian's Hessian with the tether pinned, J the constraint Jacobian on
the free unknowns, c_p its two tether columns and r = H[F, P]. H is banded (nodes couple
at most `bandwidth` apart) and so is J: constraint j (the edge midpoint between nodes j and
j + 1 for fd2 and the spline) depends only on nodes within `bandwidth` of node j. Ordered
by blocks of G >= bandwidth nodes (the blocks of `_linalg.BlockTridiagonal`), block k
holding the unknowns of nodes kG .. kG + G - 1 and the multipliers of constraints
kG .. kG + G - 1, the KKT matrix is block tridiagonal with blocks of (C + 1) G rows. It is
eliminated block by block (block LU; each Schur complement solved by LU with partial
pivoting): O(N) in time and memory, against the N - 1 solves and the dense (N-1) x (N-1)
Schur complement J H^-1 J^T of eliminating the multipliers first. Each leading principal
submatrix is the KKT matrix of a sub-problem with a definite Hessian and independent
constraint rows, so no Schur complement is singular.

Shapes: x (C N,) node-major; J windows (M, 2 bandwidth + 1, C): entry [j, o, a] is
dc_j / dx[(j + o - bandwidth) C + a]; right-hand sides (C N, R) and (M, R).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._hessian import colour_tangents
from ._linalg import BlockTridiagonal


def banded_jacobian(constraint, x, nodes: int, components: int, bandwidth: int):
    """The Jacobian of `constraint` (x -> (M,)) at x as windows (M, 2 bw + 1, C), from
    C (2 bw + 1) Jacobian-vector products (columns of one colour, node index modulo
    2 bw + 1, never meet in one constraint's window)."""
    colours = 2 * bandwidth + 1
    tangents = colour_tangents(colours, nodes, components)
    _, jvp = jax.linearize(constraint, x)
    products = jax.vmap(jvp)(tangents).reshape(colours, components, -1)  # [colour, comp, constraint]
    m = products.shape[-1]
    j = np.arange(m)[:, None, None]
    o = np.arange(colours)[None, :, None]
    a = np.arange(components)[None, None, :]
    shape = (m, colours, components)
    node = np.broadcast_to(j + o - bandwidth, shape)
    valid = (node >= 0) & (node < nodes)
    values = products[np.mod(node, colours), np.broadcast_to(a, shape), np.broadcast_to(j, shape)]
    return jnp.where(valid, values, 0.0)


def window_columns(windows, columns, components: int, bandwidth: int):
    """J[:, columns] (M, len(columns)) read from the windows (traced column indices)."""
    m, colours, _ = windows.shape
    node, comp = columns // components, columns % components
    offset = node[None, :] - jnp.arange(m)[:, None] + bandwidth  # (M, P)
    inside = (offset >= 0) & (offset < colours)
    picked = windows[jnp.arange(m)[:, None], jnp.clip(offset, 0, colours - 1), comp[None, :]]
    return jnp.where(inside, picked, 0.0)


def window_matvec(windows, x, components: int, bandwidth: int):
    """J x (M, R) for x (C N, R), J given by its windows."""
    m, colours, _ = windows.shape
    nodes = x.shape[0] // components
    node = np.arange(m)[:, None] + np.arange(colours)[None, :] - bandwidth
    inside = jnp.asarray((node >= 0) & (node < nodes))
    local = x.reshape(nodes, components, -1)[np.clip(node, 0, nodes - 1)]  # (M, colours, C, R)
    return jnp.einsum("joa,joar->jr", jnp.where(inside[:, :, None], windows, 0.0), local)


def mask_windows(windows, mask, components: int, bandwidth: int):
    """The windows with the columns where mask = 0 (the pinned tether) zeroed."""
    m, colours, _ = windows.shape
    node = np.arange(m)[:, None] + np.arange(colours)[None, :] - bandwidth
    index = np.clip(node, 0, None)[:, :, None] * components + np.arange(components)[None, None, :]
    index = np.minimum(index, mask.shape[0] - 1)
    return windows * mask[index]


def _blocks(hessian: BlockTridiagonal, windows, components: int, bandwidth: int):
    """Diagonal (K, B, B) and lower (K-1, B, B) blocks of the KKT matrix in block order."""
    k, size, _ = hessian.diag.shape
    g = size // components
    if g < bandwidth:
        raise ValueError(f"KKT blocks need at least bandwidth = {bandwidth} nodes, got {g}.")
    m, colours, _ = windows.shape
    if m > k * g:
        raise ValueError(f"{m} constraints do not fit {k} blocks of {g} nodes.")
    nodes = hessian.size // components
    # Scatter each window entry to (constraint, block offset -1/0/+1, node in block).
    j, o = np.meshgrid(np.arange(m), np.arange(colours), indexing="ij")
    node = j + o - bandwidth
    valid = (node >= 0) & (node < nodes)
    j, o, node = j[valid], o[valid], node[valid]
    offset = node // g - j // g + 1
    rows = jnp.zeros((k * g, 3, g, components)).at[j, offset, node % g].set(windows[j, o])
    rows = rows.reshape(k, g, 3, g * components)
    left, mid, right = rows[:, :, 0], rows[:, :, 1], rows[:, :, 2]  # (K, G, G C) each
    # Padded multipliers (past the M-th) get an identity row: they solve to zero.
    padded = jnp.asarray((np.arange(k * g) >= m).astype(float)).reshape(k, g)
    diag = jnp.concatenate([
        jnp.concatenate([hessian.diag, jnp.swapaxes(mid, 1, 2)], axis=2),
        jnp.concatenate([mid, jax.vmap(jnp.diag)(padded)], axis=2)], axis=1)
    lower = jnp.concatenate([
        jnp.concatenate([hessian.lower, jnp.swapaxes(right[:-1], 1, 2)], axis=2),
        jnp.concatenate([left[1:], jnp.zeros((k - 1, g, g))], axis=2)], axis=1)
    return diag, lower, g


def kkt_solve(hessian: BlockTridiagonal, windows, rhs_x, rhs_mu, components: int, bandwidth: int):
    """(dx (C N, R), dmu (M, R)) with [[H, J^T], [J, 0]] [dx; dmu] = [rhs_x; rhs_mu]; H a
    block-tridiagonal Hessian (pinned), J given by its windows."""
    diag, lower, g = _blocks(hessian, windows, components, bandwidth)
    k = diag.shape[0]
    m = windows.shape[0]
    width = rhs_x.shape[1]
    x_part = jnp.concatenate([rhs_x, jnp.zeros((k * g * components - rhs_x.shape[0], width))])
    mu_part = jnp.concatenate([rhs_mu, jnp.zeros((k * g - m, width))])
    rhs = jnp.concatenate([x_part.reshape(k, g * components, width), mu_part.reshape(k, g, width)], axis=1)
    b = diag.shape[1]

    def forward(carry, blocks):
        schur, y = carry
        d, low, r = blocks
        w = jnp.linalg.solve(schur, jnp.concatenate([low.T, y], axis=1))
        schur_next = d - low @ w[:, :b]
        y_next = r - low @ w[:, b:]
        return (schur_next, y_next), (schur_next, y_next)

    _, (schurs, ys) = jax.lax.scan(forward, (diag[0], rhs[0]), (diag[1:], lower, rhs[1:]))
    schurs = jnp.concatenate([diag[:1], schurs])
    ys = jnp.concatenate([rhs[:1], ys])

    def backward(z_next, blocks):
        schur, low, y = blocks
        z = jnp.linalg.solve(schur, y - low.T @ z_next)
        return z, z

    z_last = jnp.linalg.solve(schurs[-1], ys[-1])
    _, zs = jax.lax.scan(backward, z_last, (schurs[:-1], lower, ys[:-1]), reverse=True)
    zs = jnp.concatenate([zs, z_last[None]])
    dx = zs[:, : g * components].reshape(-1, width)[: rhs_x.shape[0]]
    dmu = zs[:, g * components:].reshape(-1, width)[:m]
    return dx, dmu
