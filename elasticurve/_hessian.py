"""Hessians of node-local objectives, dense or banded.

The objective is a function of a flat node-major vector x (C N,), C unknowns per node
(3: u, v, phi; 2 when phi has been eliminated). With a discretisation whose terms couple
nodes at most `bandwidth` apart, the Hessian is banded: colour node j by
j mod (2*bandwidth + 1); all columns of one colour and one component have disjoint row
supports, so one Hessian-vector product per (colour, component) recovers them all. That
is C (2*bandwidth + 1) forward-over-reverse products, independent of N.

Fixed unknowns (the tether's u_0, v_0) are removed by masking: their rows and columns are
replaced by the identity, so the Newton step leaves them where they are.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._linalg import BlockTridiagonal, Dense


def _linearised(value_and_grad_fn, x, mask):
    """(value, masked grad) at x and the map t -> H t, from one linearisation."""
    (value, grad), tangent_fn = jax.linearize(value_and_grad_fn, x)
    return (value, grad * mask), lambda t: tangent_fn(t)[1]


def dense_hessian(value_and_grad_fn, x, mask):
    """((value, masked grad), masked dense Hessian) from 3N Hessian-vector products."""
    primal, hvp = _linearised(value_and_grad_fn, x, mask)
    matrix = jax.vmap(hvp)(jnp.eye(x.shape[0]))
    matrix = mask[:, None] * matrix * mask[None, :] + jnp.diag(1.0 - mask)
    return primal, Dense(matrix)


def _block_entries(k, block_nodes, components, row_offset):
    """(i, j, a, b), each of shape (K, g, C, g, C): for every entry of the K blocks of
    g x g nodes (diagonal blocks with row_offset 0, the blocks below them with g), its row
    node i and component a, column node j and component b."""
    g = block_nodes
    kb = np.arange(k)[:, None, None, None, None]
    il, comp = np.arange(g), np.arange(components)
    i = kb * g + row_offset + il[None, :, None, None, None]
    j = kb * g + il[None, None, None, :, None]
    a = comp[None, None, :, None, None]
    b = comp[None, None, None, None, :]
    shape = (k, g, components, g, components)
    return tuple(np.broadcast_to(z, shape) for z in (i, j, a, b))


def _block_indices(n, bandwidth, block_nodes, components):
    """Gather indices that read block-tridiagonal blocks out of coloured HVPs."""
    colours = 2 * bandwidth + 1
    k = -(-n // block_nodes)

    def table(row_offset):
        i, j, a, b = _block_entries(k, block_nodes, components, row_offset)
        valid = (np.abs(i - j) <= bandwidth) & (i < n) & (j < n)
        return (j % colours, b, np.minimum(i, n - 1), a, valid, i, j)

    return table(0), table(block_nodes), k


def colour_tangents(colours: int, nodes: int, components: int):
    """The (colours * components, nodes * components) tangents of a coloured banded
    derivative: tangent (c, a) is 1 on component a of every node congruent to c modulo
    `colours`, so nodes that share a colour never meet within one band."""
    tangents = np.zeros((colours, components, nodes, components))
    for c in range(colours):
        for a in range(components):
            tangents[c, a, c::colours, a] = 1.0
    return jnp.asarray(tangents.reshape(colours * components, nodes * components))


def banded_hessian(value_and_grad_fn, x, mask, bandwidth, block_nodes, components):
    """((value, masked grad), block-tridiagonal masked Hessian) from
    components * (2*bandwidth+1) Hessian-vector products; x holds `components` unknowns
    per node."""
    COMPONENTS = components  # noqa: N806 (reads as the constant it is within this call)
    n = x.shape[0] // COMPONENTS
    if block_nodes < bandwidth:
        raise ValueError(f"block_nodes must be >= bandwidth ({bandwidth}), got {block_nodes}.")
    colours = 2 * bandwidth + 1
    tangents = colour_tangents(colours, n, COMPONENTS)
    primal, hvp_fn = _linearised(value_and_grad_fn, x, mask)
    hvp = jax.vmap(hvp_fn)(tangents)
    hvp = hvp.reshape(colours, COMPONENTS, n, COMPONENTS)  # [colour, col comp, row node, row comp]

    diag_idx, lower_idx, k = _block_indices(n, bandwidth, block_nodes, components)
    mask_nodes = jnp.concatenate([mask, jnp.zeros(k * block_nodes * COMPONENTS - mask.shape[0])])
    mask_nodes = mask_nodes.reshape(k * block_nodes, COMPONENTS)
    size = block_nodes * COMPONENTS

    def gather(idx):
        colour, b, i_row, a, valid, i, j = idx
        values = jnp.where(valid, hvp[colour, b, i_row, a], 0.0)
        i_c, j_c = np.minimum(i, k * block_nodes - 1), np.minimum(j, k * block_nodes - 1)
        m = mask_nodes[i_c, a] * mask_nodes[j_c, b]
        return values * m

    diag = gather(diag_idx).reshape(k, size, size)
    lower = gather(lower_idx)[:-1].reshape(k - 1, size, size)
    # Identity on fixed and padded unknowns keeps the matrix non-singular.
    fixed = (1.0 - mask_nodes).reshape(k, size)
    diag = diag + jax.vmap(jnp.diag)(fixed)
    return primal, BlockTridiagonal(diag, lower, n * COMPONENTS)


@functools.lru_cache(maxsize=None)
def _window_table(n, block_nodes, components):
    """Gather indices that sum the block-tridiagonal blocks, and the gradient, out of the
    windows' Hessians (N-1, 3, C, 3, C) and gradients (N-1, 3, C), window w holding nodes
    w, w+1, w+2: each entry within two nodes has up to three windows holding both its
    nodes (three on the diagonal, one two nodes apart). Flat indices, the value one past
    the end reading an appended zero. Returns (diag index (K, b, b, 3), lower index
    (K-1, b, b, 3), gradient index (N C, 3), padded diagonal (K, b): 1.0 past n)."""
    g, c = block_nodes, components
    k = -(-n // g)
    windows = n - 1
    hessian_zero, gradient_zero = windows * (3 * c) ** 2, windows * 3 * c

    def table(row_offset):
        i, j, a, b = _block_entries(k, g, c, row_offset)
        out = np.full(i.shape + (3,), hessian_zero)
        for slot in range(3):
            w = np.maximum(i, j) - 2 + slot
            ok = (w >= 0) & (w < windows) & (w <= np.minimum(i, j)) & (i < n) & (j < n)
            flat = (((w * 3 + (i - w)) * c + a) * 3 + (j - w)) * c + b
            out[..., slot] = np.where(ok, flat, hessian_zero)
        return out.reshape(k, g * c, g * c, 3)

    node, a = np.repeat(np.arange(n), c), np.tile(np.arange(c), n)
    gradient = np.full((n * c, 3), gradient_zero)
    for slot in range(3):
        w = node - slot
        gradient[:, slot] = np.where((w >= 0) & (w < windows), (w * 3 + slot) * c + a, gradient_zero)
    padded = np.repeat((np.arange(k * g) >= n).astype(float), c).reshape(k, g * c)
    return table(0), table(g)[:-1], gradient, padded


def stencil_hessian(window, data, x, block_nodes, components, carry=None):
    """((value, gradient), block-tridiagonal Hessian) of sum_i window(x_i-1, x_i, x_i+1;
    data_i) over the windows i = 1..N-1 (`_energy.stencil_terms`; x_N is padding, which
    the last window must not read) at x (N C,), every unknown free: each window's value,
    gradient and 3 C x 3 C Hessian (one linearisation of its gradient and 3 C products,
    vmapped over the windows), summed into the vector and the band by one gather each
    (`_window_table`). Equal to `banded_hessian` of the same sum to rounding; where the
    coloured products push 5 C tangents through the whole energy, this pushes 3 C through
    one edge and one k_g term per window. (The same sum written for all windows at once,
    without the vmap, has 6 % fewer jaxpr equations but took 1.1-2x the CPU time.)

    With `carry` (a surface with charts), window i is window(carry(x's (u, v))) with the
    window's nodes carried into its centre's chart: its derivatives are taken in that
    chart and brought back by the chain rule (`_carried_back`)."""
    c = components
    n = x.shape[0] // c
    if block_nodes < 2:
        raise ValueError(f"block_nodes must be >= 2, got {block_nodes}.")
    y = x.reshape(n, c)
    y = jnp.concatenate([y, 2.0 * y[-1:] - y[-2:-1]])
    windows = jnp.stack([y[:-2], y[1:-1], y[2:]], axis=1)  # (N-1, 3, C)
    basis = jnp.eye(3 * c).reshape(3 * c, 3, c)

    def local(z, *row):
        if carry is not None:
            uv, jacobians, seconds = carry(z[:, :2], *row)
            z = jnp.concatenate([uv, z[:, 2:]], axis=1)
        (value, grad), hvp = jax.linearize(jax.value_and_grad(lambda q: window(q, *row)), z)
        hessian = jax.vmap(lambda t: hvp(t)[1])(basis)  # (3 C, 3, C)
        if carry is not None:
            grad, hessian = _carried_back(grad, hessian, jacobians, seconds)
        return value, grad, hessian  # (), (3, C), (3 C, 3, C)

    values, g, h = jax.vmap(local)(windows, *data)  # h symmetric: (N-1, 3, C, 3, C) as it is
    diag_idx, lower_idx, grad_idx, padded = _window_table(n, block_nodes, c)
    h = jnp.concatenate([h.reshape(-1), jnp.zeros(1)])
    grad = jnp.sum(jnp.concatenate([g.reshape(-1), jnp.zeros(1)])[grad_idx], axis=-1)
    diag = jnp.sum(h[diag_idx], axis=-1) + jax.vmap(jnp.diag)(jnp.asarray(padded))
    return (jnp.sum(values), grad), BlockTridiagonal(diag, jnp.sum(h[lower_idx], axis=-1), n * c)


def _carried_back(grad, hessian, jacobians, seconds):
    """A window's gradient (3, C) and Hessian (3 C, 3, C) in its centre's chart brought back
    to its nodes' own charts, each node's (u, v) carried by its own map (jacobians (3, 2, 2),
    seconds (3, 2, 2, 2)): g_z = J^T g_y and H_z = J^T H_y J + sum_c g_y,c d2y_c, J block
    diagonal (phi is not carried)."""
    c = grad.shape[1]
    full = jnp.tile(jnp.eye(c), (3, 1, 1)).at[:, :2, :2].set(jacobians)  # (3, C, C): dy_ia / dz_ib
    grad_z = jnp.einsum("ia,iab->ib", grad, full)
    h_y = hessian.reshape(3, c, 3, c)
    h_z = jnp.einsum("ica,icjd,jdb->iajb", full, h_y, full)
    curvature = jnp.zeros((3, c, c)).at[:, :2, :2].set(jnp.einsum("ic,icab->iab", grad[:, :2], seconds))
    h_z = h_z + jnp.einsum("iab,ij->iajb", curvature, jnp.eye(3))
    return grad_z, h_z.reshape(3 * c, 3, c)


def stencil_derivatives(objective, x, lam):
    """`Objective.derivatives` of fd2 (`_energy.has_stencil_terms`; with charts each window
    in its centre node's chart):
    value, gradient and Hessian window by window (`stencil_hessian`); the value is the
    objective's to rounding (summed by window instead of by term), NaN where it is."""
    from . import _energy  # _energy does not import this module; the import is kept local anyway

    window, data, carry = _energy.stencil_terms(objective.problem, lam, objective.rho)
    primal, hessian = stencil_hessian(window, data, x, max(objective.block_nodes, 2), objective.components,
                                      carry)
    if objective.linear_solver == "dense":
        return primal, Dense(hessian.to_dense())
    return primal, hessian
