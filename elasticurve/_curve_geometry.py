"""Darboux-frame geometry of a curve on a surface, from its coordinate derivatives.

Given the surface geometry at points of the curve and the coordinate derivatives
w' = (u', v') and w'' with respect to the reference arc length s, this module returns

  * stretch  Lam   = sqrt(a(w', w'))                      (eq.44, current/reference length)
  * k_n      k_N   = b(w', w') / Lam^2                     (eq.46)
  * k_n2     k_N2  = b(n, n) / Lam^2                       (eq.47)
  * tau_g          = b(w', n) / Lam^2                      (eq.48)
  * k_g            = a(D_s w', n) / Lam^3                  (covariant acceleration)

with n = N x w' expressed in coordinates (a vector of length Lam tangent to the surface)
and D_s w' = w'' + Gamma(w', w'). All curvatures are per unit *current* arc length.
Because (T, N x T) is an orthonormal basis of the tangent plane, k_N + k_N2 = 2H and
k_N k_N2 - tau_g^2 = K hold identically (eqs.24-25, 60-61).

Sign of k_g: with n = N x T (the paper's Darboux frame) the printed eq.45 has its second-
derivative term with the wrong sign; here k_g = sqrt(det a) (u' A^v - v' A^u) / Lam^3,
A = D_s w', which gives k_g = 0 on geodesics and k_g = +cot(t)/R on a sphere latitude at
polar angle t followed eastwards (increasing azimuth), where n points north.
Shapes: geometry fields (...), derivatives (..., 2); everything is elementwise.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._surface import SurfaceGeometry


class Darboux(NamedTuple):
    stretch: jnp.ndarray
    k_n: jnp.ndarray
    k_n2: jnp.ndarray
    tau_g: jnp.ndarray
    k_g: jnp.ndarray | None


# Squared stretch below this counts as a collapsed element; it is kept out of divisions.
_TINY_STRETCH_SQ = 1e-300


def _second_form(g: SurfaceGeometry, p_u, p_v, q_u, q_v):
    return g.b_uu * p_u * q_u + g.b_uv * (p_u * q_v + p_v * q_u) + g.b_vv * p_v * q_v


def conormal(g: SurfaceGeometry, du, dv):
    """Coordinates of N x (X_a w'^a): J a w' / sqrt(det a), J = [[0, -1], [1, 0]]."""
    aw_u = g.a_uu * du + g.a_uv * dv
    aw_v = g.a_uv * du + g.a_vv * dv
    return -aw_v / g.area_element, aw_u / g.area_element


def squared_length(a_uu, a_uv, a_vv, du, dv):
    """a(w', w') = a_uu du^2 + 2 a_uv du dv + a_vv dv^2: Lam^2 of a coordinate derivative."""
    return a_uu * du**2 + 2.0 * a_uv * du * dv + a_vv * dv**2


def darboux(g: SurfaceGeometry, dw, ddw=None, umbilic: bool = False) -> Darboux:
    """Stretch, k_N, k_N2, tau_g and (when ddw is given) k_g at each point.

    `umbilic` (static) declares b = H a everywhere (sphere, plane): then every direction
    has k_N = k_N2 = H and tau_g = 0, which are taken as such instead of computed."""
    du, dv = dw[..., 0], dw[..., 1]
    stretch_sq = squared_length(g.a_uu, g.a_uv, g.a_vv, du, dv)
    safe = stretch_sq > _TINY_STRETCH_SQ
    stretch_sq = jnp.where(safe, stretch_sq, 1.0)  # double-where: no NaN in value or gradient
    stretch = jnp.sqrt(stretch_sq)
    if umbilic:
        k_n = k_n2 = g.mean_curvature
        tau_g = jnp.zeros_like(g.mean_curvature)
    else:
        n_u, n_v = conormal(g, du, dv)
        k_n = _second_form(g, du, dv, du, dv) / stretch_sq
        k_n2 = _second_form(g, n_u, n_v, n_u, n_v) / stretch_sq
        tau_g = _second_form(g, du, dv, n_u, n_v) / stretch_sq
    k_g = None
    if ddw is not None:
        acc_u = (ddw[..., 0] + g.gamma_u_uu * du**2 + 2.0 * g.gamma_u_uv * du * dv
                 + g.gamma_u_vv * dv**2)
        acc_v = (ddw[..., 1] + g.gamma_v_uu * du**2 + 2.0 * g.gamma_v_uv * du * dv
                 + g.gamma_v_vv * dv**2)
        k_g = g.area_element * (du * acc_v - dv * acc_u) / (stretch_sq * stretch)
    return Darboux(stretch=stretch, k_n=k_n, k_n2=k_n2, tau_g=tau_g, k_g=k_g)
