"""The starting curve: a geodesic shot from the tether along a heading, with a twist angle.

The initial tangent is T0 = cos(theta) e_u + sin(theta) e_v, where e_u = X_u / |X_u| and
e_v = N x e_u, so (e_u, e_v, N) is right-handed. The geodesic equation
w'' = -Gamma(w', w') is integrated with RK4 (SUBSTEPS steps between nodes) at unit speed,
so the guess has stretch 1 and k_g = 0.

phi comes from the guess's own curvatures: where kbar != 0, phi is the angle that points
kbar (cos phi, sin phi) along (k_g, k_N), so the bending terms are as small as they can be
on this curve; where kbar = 0, phi' = taubar - tau_g removes the twist term instead.
Shapes: nodes (N, 3) with columns u, v, phi.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._curve_geometry import darboux

SUBSTEPS = 8


def initial_tangent(surface, tether, heading):
    """Coordinates w'(0) of the unit tangent cos(heading) e_u + sin(heading) e_v."""
    geometry = surface.geometry(tether[0], tether[1])
    x_u = geometry.x_u
    e_u = x_u / jnp.sqrt(x_u @ x_u)
    e_v = jnp.cross(geometry.normal, e_u)
    direction = jnp.cos(heading) * e_u + jnp.sin(heading) * e_v
    tangents = jnp.stack([geometry.x_u, geometry.x_v], axis=1)
    return jnp.linalg.solve(geometry.metric, tangents.T @ direction)


def geodesic(surface, tether, heading, s):
    """Geodesic from `tether` along `heading`, sampled at reference arc lengths s (N,).

    Returns coordinates w (N, 2) and unit-speed tangents w' (N, 2).
    """

    def rhs(state):
        w, dw = state[:2], state[2:]
        g = surface.geometry(w[0], w[1])
        du, dv = dw[0], dw[1]
        acc_u = g.gamma_u_uu * du**2 + 2.0 * g.gamma_u_uv * du * dv + g.gamma_u_vv * dv**2
        acc_v = g.gamma_v_uu * du**2 + 2.0 * g.gamma_v_uv * du * dv + g.gamma_v_vv * dv**2
        return jnp.concatenate([dw, -jnp.stack([acc_u, acc_v])])

    # Classical RK4 written as a loop over its four stages, so that the surface geometry
    # inside `rhs` is traced (and compiled) once rather than four times.
    stage_offsets = jnp.array([0.0, 0.5, 0.5, 1.0])
    stage_weights = jnp.array([1.0, 2.0, 2.0, 1.0]) / 6.0

    def rk4(state, h):
        def stage(i, carry):
            slope, total = carry
            slope = rhs(state + stage_offsets[i] * h * slope)
            return slope, total + stage_weights[i] * slope

        _, total = jax.lax.fori_loop(0, 4, stage, (jnp.zeros_like(state), jnp.zeros_like(state)))
        return state + h * total

    def interval(state, ds):
        h = ds / SUBSTEPS
        state = jax.lax.fori_loop(0, SUBSTEPS, lambda _, st: rk4(st, h), state)
        return state, state

    start = jnp.concatenate([tether, initial_tangent(surface, tether, heading)])
    _, states = jax.lax.scan(interval, start, jnp.diff(s))
    states = jnp.concatenate([start[None], states])
    return states[:, :2], states[:, 2:]


def twist_angle(surface, w, dw, s, kappa, tau):
    """phi along a curve from its curvatures (see the module docstring)."""
    geometry = surface.geometry(w[:, 0], w[:, 1])
    frame = darboux(geometry, dw, jnp.zeros_like(dw))
    # The guess is a geodesic, so its k_g vanishes up to integration error; use it anyway.
    sign = jnp.where(kappa < 0, -1.0, 1.0)
    curvature_angle = jnp.unwrap(jnp.arctan2(sign * frame.k_n, sign * frame.k_g))
    rate = tau - frame.tau_g * frame.stretch
    twist = jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (rate[1:] + rate[:-1]) * jnp.diff(s))])
    bent = (jnp.abs(kappa) > 1e-12) & (frame.k_n**2 + frame.k_g**2 > 1e-24)
    return jnp.where(bent, curvature_angle, twist + jnp.where(bent[0], curvature_angle[0], 0.0))


def geodesic_guess(scene, s):
    """Initial nodes (N, 3) for the scene at node positions s."""
    w, dw = geodesic(scene.surface, scene.tether, scene.heading, s)
    kappa = scene.reference.kappa_at(s)
    tau = scene.reference.tau_at(s)
    phi = twist_angle(scene.surface, w, dw, s, kappa, tau)
    return jnp.concatenate([w, phi[:, None]], axis=1)
