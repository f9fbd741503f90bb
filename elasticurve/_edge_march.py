"""One step of fd2's Newton retraction: the node that gives an edge its wanted stretch.

The retraction (`Objective.retract`, and `_atlas.retract` across charts) marches from the
tether, keeping each edge's direction in (u, v) and choosing its length sigma so that its
stretch against the metric averaged over its two ends, sigma sqrt(d^T a d) / ds, equals
the wanted value: three scalar Newton iterations, the metric alone (no X_ab).

Shapes: nodes and edges (2,); metrics (2, 2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

NEWTON_ITERATIONS = 3


def metric_at(surface, w):
    """a_ab at the point w (2,) as a (2, 2) matrix, from first derivatives of X only."""
    a_uu, a_uv, a_vv = surface.first_form(w[0], w[1])
    return jnp.array([[a_uu, a_uv], [a_uv, a_vv]])


def next_node(surface, start, a_start, edge, want, ds):
    """start + sigma * edge / |edge| with the edge's stretch equal to `want` (a_start: the
    metric at start); the edge's own length where the iteration fails."""
    direction = edge / jnp.maximum(jnp.sqrt(edge @ edge), 1e-300)

    def newton(_, sigma):
        a_next = metric_at(surface, start + sigma * direction)
        quad = direction @ (0.5 * (a_start + a_next)) @ direction
        stretch = sigma * jnp.sqrt(quad) / ds
        return sigma - (stretch - want) * ds / jnp.sqrt(quad)

    sigma = jax.lax.fori_loop(0, NEWTON_ITERATIONS, newton, jnp.sqrt(edge @ edge))
    sigma = jnp.where(jnp.isfinite(sigma) & (sigma > 0), sigma, jnp.sqrt(edge @ edge))
    return start + sigma * direction
