"""The trust-region subproblem of the outer loop over the tether, in two dimensions, and
the box and period handling of the tether coordinates.

Shapes: tether p (2,), gradient g (2,), Hessian h and metric (2, 2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

BISECTIONS = 80
NOISE_CURVATURE = 1e-5
# A curvature of E* below VALLEY_RATIO times the other one (both in the surface metric) is
# near-null: E* is minimal along a curve of tethers (a valley), not at a point.
VALLEY_RATIO = 1e-3


def trust_region_step(g, h, metric, radius, noise=0.0):
    """argmin g.s + s.H s / 2 subject to s.M s <= radius^2, for 2-vectors (exact).

    In y = R^T s (M = R R^T) the problem is a Euclidean trust region: the Newton step if H
    is definite and it fits, else the boundary solution y(lam) = -(H~ + lam I)^-1 g~ with
    lam found by bisection, plus a leftmost-eigenvector component in the hard case.
    """
    chol = jnp.linalg.cholesky(metric)
    inv = jnp.linalg.inv(chol)
    gt = inv @ g
    ht = inv @ h @ inv.T
    ht = 0.5 * (ht + ht.T)
    e, q = jnp.linalg.eigh(ht)
    # Curvatures below the outer Hessian's noise (symmetry directions, where E* is flat)
    # count as a small positive one: no noise-driven Newton or negative-curvature steps.
    noise = jnp.maximum(NOISE_CURVATURE * jnp.max(jnp.abs(e)), noise) + 1e-300
    e = jnp.where(jnp.abs(e) <= noise, noise, e)
    gq = q.T @ gt

    def y_of(lam):
        den = e + lam
        return -q @ jnp.where(den > 0, gq / jnp.where(den > 0, den, 1.0), 0.0)

    def norm(y):
        return jnp.sqrt(y @ y)

    newton = y_of(0.0)
    newton_fits = (e[0] > 0) & (norm(newton) <= radius)
    lam_lo = jnp.maximum(0.0, -e[0])
    lam_lo = lam_lo + 1e-15 * (jnp.abs(e[1]) + jnp.abs(e[0]) + 1e-300)
    lam_hi = lam_lo + norm(gt) / radius + jnp.abs(e[0]) + jnp.abs(e[1])

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        long = norm(y_of(mid)) > radius
        return jnp.where(long, mid, lo), jnp.where(long, hi, mid)

    lo, hi = jax.lax.fori_loop(0, BISECTIONS, bisect, (lam_lo, lam_hi))
    boundary = y_of(hi)
    # Hard case: even at lam -> -e_min the step is short; add the leftmost eigenvector.
    short = norm(boundary) < 0.999 * radius
    extra = jnp.sqrt(jnp.maximum(radius**2 - boundary @ boundary, 0.0))
    leftmost = q[:, 0] * jnp.where(gt @ q[:, 0] > 0, -1.0, 1.0)
    boundary = jnp.where(short, boundary + extra * leftmost, boundary)
    y = jnp.where(newton_fits, newton, boundary)
    return inv.T @ y


def _restrict(g, h, metric, free):
    """Gradient, Hessian and metric on the free coordinates (a diagonal placeholder on
    fixed ones, of the Hessian's own size so that it does not set the noise level)."""
    both = free[:, None] & free[None, :]
    fixed = jnp.diag(jnp.where(free, 0.0, 1.0))
    h_size = jnp.max(jnp.abs(jnp.where(both, h, 0.0))) + 1e-300
    h_free = jnp.where(both, h, 0.0) + h_size * fixed
    return jnp.where(free, g, 0.0), h_free, jnp.where(both, metric, 0.0) + fixed


def newton_decrement(g, h, noise):
    """g.H^-1 g / 2 with curvatures within the noise level counted as that level, as
    `trust_region_step` does (a flat symmetry direction with a rounding-level gradient adds
    nothing); inf where H has curvature below -noise (not a minimum)."""
    e, q = jnp.linalg.eigh(0.5 * (h + h.T))
    noise = jnp.maximum(NOISE_CURVATURE * jnp.max(jnp.abs(e)), noise) + 1e-300
    definite = jnp.all(e > -noise)
    e = jnp.where(jnp.abs(e) <= noise, noise, e)
    return jnp.where(definite, 0.5 * jnp.sum((q.T @ g) ** 2 / e), jnp.inf)


def valley_split(g, h, metric, noise):
    """The outer model split along the eigenvectors of H in the surface metric (M = R R^T,
    H~ = R^-1 H R^-T, curvatures e_soft <= e_stiff): whether the soft curvature is
    near-null (|e_soft| <= VALLEY_RATIO e_stiff, e_stiff above the noise level), the
    Newton gains g~_i^2 / (2 e_i) across and along the valley (curvatures within the noise
    counted as the noise level, as in `newton_decrement`; inf along a soft curvature below
    -noise, where E* falls along the valley both ways), and the valley's direction in
    (u, v), of unit length in the metric (a unit tangent vector of the surface), signed so
    that its largest component is positive."""
    chol = jnp.linalg.cholesky(metric)
    inv = jnp.linalg.inv(chol)
    gt = inv @ g
    ht = inv @ h @ inv.T
    e, q = jnp.linalg.eigh(0.5 * (ht + ht.T))
    level = jnp.maximum(NOISE_CURVATURE * jnp.max(jnp.abs(e)), noise) + 1e-300
    gq = q.T @ gt
    near_null = (e[1] > level) & (jnp.abs(e[0]) <= VALLEY_RATIO * e[1])
    across = 0.5 * gq[1] ** 2 / jnp.maximum(e[1], level)
    along = jnp.where(e[0] > -level, 0.5 * gq[0] ** 2 / jnp.maximum(e[0], level), jnp.inf)
    direction = inv.T @ q[:, 0]
    direction = direction * jnp.where(direction[jnp.argmax(jnp.abs(direction))] < 0, -1.0, 1.0)
    return near_null, across, along, direction


def _active(p, g, lo, hi):
    """Box faces the tether sits on with the gradient pushing outwards."""
    width = jnp.where(jnp.isfinite(hi - lo), hi - lo, 1.0)
    at_lo = p <= lo + 1e-12 * width
    at_hi = p >= hi - 1e-12 * width
    return (at_lo & (g > 0)) | (at_hi & (g < 0))


def _truncate(p, s, lo, hi, limit=1.0):
    """Largest t <= limit with lo <= p + t s <= hi."""
    up = jnp.where(s > 0, (hi - p) / jnp.where(s > 0, s, 1.0), jnp.inf)
    down = jnp.where(s < 0, (lo - p) / jnp.where(s < 0, s, 1.0), jnp.inf)
    return jnp.clip(jnp.minimum(jnp.min(up), jnp.min(down)), 0.0, limit)


def wrap(p, periods, xp=jnp):
    """Periodic coordinates into [0, period); `periods` holds 0 for non-periodic ones.
    xp=np for host arrays (op by op, JAX would compile each operation)."""
    periodic = periods > 0
    safe = xp.where(periodic, periods, 1.0)
    return xp.where(periodic, p - safe * xp.floor(p / safe), p)
