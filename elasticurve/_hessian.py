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


def _block_indices(n, bandwidth, block_nodes, components):
    """Gather indices that read block-tridiagonal blocks out of coloured HVPs."""
    colours = 2 * bandwidth + 1
    g = block_nodes
    k = -(-n // g)
    il = np.arange(g)
    comp = np.arange(components)

    def table(row_offset):
        # shape (K, g, 3, g, 3): row node i, row comp a, column node j, column comp b
        kb = np.arange(k)[:, None, None, None, None]
        i = kb * g + row_offset + il[None, :, None, None, None]
        j = kb * g + il[None, None, None, :, None]
        a = comp[None, None, :, None, None]
        b = comp[None, None, None, None, :]
        shape = (k, g, components, g, components)
        i, j, a, b = (np.broadcast_to(z, shape) for z in (i, j, a, b))
        valid = (np.abs(i - j) <= bandwidth) & (i < n) & (j < n)
        return (j % colours, b, np.minimum(i, n - 1), a, valid, i, j)

    return table(0), table(g), k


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
