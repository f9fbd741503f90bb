"""The starting curve: shot from the tether along a heading, with a twist angle.

The initial tangent is T0 = cos(theta) e_u + sin(theta) e_v, where e_u = X_u / |X_u| and
e_v = N x e_u, so (e_u, e_v, N) is right-handed. From there a unit-speed curve is shot
with prescribed geodesic curvature,

    D_s w' = w'' + Gamma(w', w') = turn * k(s) n,   k = sqrt(max(kbar^2 - k_N^2, 0)),

with n = N x T and turn in {0, +1, -1}. turn = 0 is the geodesic along the heading (the
design's guess). turn = +-1 follows the reference curvature as far as the surface allows:
where |kbar| exceeds the normal curvature the rest is taken up in the surface, turning
left (+1, towards n) or right; it reproduces compatible states such as a latitude of the
sphere or the helix u = 1 of the helicoid exactly. `start="auto"` (the default of `solve`)
shoots all three and starts from the one of lowest energy; `start="geodesic"` keeps to the
geodesic. RK4 integrates the shot with SUBSTEPS steps between nodes, shorter where the chart
is nearly singular.

phi comes from each shot's own curvatures: where kbar != 0, phi points kbar (cos phi,
sin phi) along (k_g, k_N), so the bending terms are as small as they can be on this curve;
where kbar = 0, phi' = taubar - tau_g removes the twist term instead.
Shapes: nodes (N, 3) with columns u, v, phi.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _atlas
from ._curve_geometry import conormal, darboux

SUBSTEPS = 8
MAX_SUBSTEPS = 4096
STARTS = ("auto", "geodesic")
TURNS = (0.0, 1.0, -1.0)  # the shots "auto" compares; the geodesic first


def initial_tangent(surface, tether, heading):
    """Coordinates w'(0) of the unit tangent cos(heading) e_u + sin(heading) e_v."""
    geometry = surface.geometry(tether[0], tether[1])
    x_u = geometry.x_u
    e_u = x_u / jnp.sqrt(x_u @ x_u)
    e_v = jnp.cross(geometry.normal, e_u)
    direction = jnp.cos(heading) * e_u + jnp.sin(heading) * e_v
    tangents = jnp.stack([geometry.x_u, geometry.x_v], axis=1)
    return jnp.linalg.solve(geometry.metric, tangents.T @ direction)


def _acceleration(surface, state, kappa, turn):
    """w'' for the shot: -Gamma(w', w') + turn k n (unit speed)."""
    w, dw = state[:2], state[2:]
    g = surface.geometry(w[0], w[1])
    du, dv = dw[0], dw[1]
    christoffel_u = g.gamma_u_uu * du**2 + 2.0 * g.gamma_u_uv * du * dv + g.gamma_u_vv * dv**2
    christoffel_v = g.gamma_v_uu * du**2 + 2.0 * g.gamma_v_uv * du * dv + g.gamma_v_vv * dv**2
    k_n = g.b_uu * du**2 + 2.0 * g.b_uv * du * dv + g.b_vv * dv**2
    k_in_surface = jnp.sqrt(jnp.maximum(kappa**2 - k_n**2, 0.0))
    n_u, n_v = conormal(g, du, dv)
    return jnp.stack([-christoffel_u + turn * k_in_surface * n_u, -christoffel_v + turn * k_in_surface * n_v])


def shoot(surface, tether, heading, s, kappa, turn):
    """The shot from `tether` along `heading`, sampled at reference arc lengths s (N,).

    kappa: kbar at the nodes (N,), interpolated linearly in between; turn: 0 (geodesic),
    +1 or -1 (traced). Returns coordinates w (N, 2), tangents w' and accelerations w''.
    """

    def rhs(state, k):
        return jnp.concatenate([state[2:], _acceleration(surface, state, k, turn)])

    # Classical RK4 written as a loop over its four stages, so that the surface geometry
    # inside `rhs` is traced (and compiled) once rather than four times.
    stage_offsets = jnp.array([0.0, 0.5, 0.5, 1.0])
    stage_weights = jnp.array([1.0, 2.0, 2.0, 1.0]) / 6.0

    def rk4(state, h, k_of):
        def stage(i, carry):
            slope, total = carry
            slope = rhs(state + stage_offsets[i] * h * slope, k_of(stage_offsets[i] * h))
            return slope, total + stage_weights[i] * slope

        _, total = jax.lax.fori_loop(0, 4, stage, (jnp.zeros_like(state), jnp.zeros_like(state)))
        return state + h * total

    def turning_rate(state):
        # How fast the coordinate tangent turns per unit length: |Gamma| |w'|. Near a
        # singular point of the chart (a sphere pole) it is huge and steps must shrink.
        g = surface.geometry(state[0], state[1])
        gammas = jnp.stack([g.gamma_u_uu, g.gamma_u_uv, g.gamma_u_vv, g.gamma_v_uu, g.gamma_v_uv, g.gamma_v_vv])
        return jnp.max(jnp.abs(gammas)) * jnp.sqrt(state[2] ** 2 + state[3] ** 2)

    def interval(state, inputs):
        ds, k0, k1 = inputs

        # SUBSTEPS RK4 steps per node interval where the chart is tame; shorter steps (at
        # most MAX_SUBSTEPS) where the coordinate tangent turns fast.
        def cond(carry):
            _, left, k = carry
            return (left > 0) & (k < MAX_SUBSTEPS)

        def body(carry):
            st, left, k = carry
            if surface.atlas:  # each step in the chart its start belongs to (issue 16)
                st = _atlas.recharted_state(surface, st)
            h = jnp.minimum(jnp.minimum(left, ds / SUBSTEPS), 0.1 / jnp.maximum(turning_rate(st), 1e-300))
            h = jnp.where(k == MAX_SUBSTEPS - 1, left, h)
            done = ds - left

            def k_of(offset):
                return k0 + (k1 - k0) * (done + offset) / ds

            return rk4(st, h, k_of), left - h, k + 1

        state, _, _ = jax.lax.while_loop(cond, body, (state, ds, jnp.asarray(0)))
        return state, state

    start = jnp.concatenate([tether, initial_tangent(surface, tether, heading)])
    _, states = jax.lax.scan(interval, start, (jnp.diff(s), kappa[:-1], kappa[1:]))
    states = jnp.concatenate([start[None], states])
    accelerations = jax.vmap(lambda st, k: _acceleration(surface, st, k, turn))(states, kappa)
    return states[:, :2], states[:, 2:], accelerations


def twist_angle(surface, w, dw, ddw, s, kappa, tau):
    """phi along a curve from its curvatures (see the module docstring)."""
    geometry = surface.geometry(w[:, 0], w[:, 1])
    frame = darboux(geometry, dw, ddw)
    sign = jnp.where(kappa < 0, -1.0, 1.0)
    curvature_angle = jnp.unwrap(jnp.arctan2(sign * frame.k_n, sign * frame.k_g))
    rate = tau - frame.tau_g * frame.stretch
    twist = jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (rate[1:] + rate[:-1]) * jnp.diff(s))])
    # Where the shot barely curves compared with kbar, the direction of (k_g, k_N) is noise
    # and would wind phi by whole turns; the twist rule decides there instead.
    bent = (jnp.abs(kappa) > 1e-12) & (frame.k_n**2 + frame.k_g**2 > (1e-3 * kappa) ** 2)
    return jnp.where(bent, curvature_angle, twist + jnp.where(bent[0], curvature_angle[0], 0.0))


def shot_nodes(scene, s, turn, kappa=None, tau=None):
    """Nodes (N, 3) of one shot (turn 0, +1 or -1) with its twist angle; kappa and tau
    are kbar and taubar at s when the caller has them already."""
    kappa = scene.reference.kappa_at(s) if kappa is None else kappa
    tau = scene.reference.tau_at(s) if tau is None else tau
    w, dw, ddw = shoot(scene.surface, scene.tether, scene.heading, s, kappa, turn)
    phi = twist_angle(scene.surface, w, dw, ddw, s, kappa, tau)
    return jnp.concatenate([w, phi[:, None]], axis=1)


def geodesic_guess(scene, s, kappa=None, tau=None):
    """The geodesic start: nodes (N, 3) at node positions s."""
    return shot_nodes(scene, s, jnp.asarray(0.0), kappa, tau)


def best_start(scene, s, energy_of, kappa=None, tau=None, prepare=None):
    """The lowest-energy shot of TURNS (vmapped: one compiled shot), by `energy_of(nodes)`,
    each shot first passed through `prepare(nodes)` when given (the atlas's charting: the
    winner is returned prepared, so it is not prepared twice).

    A shot whose energy is not finite (it ran into a singular point) never wins unless
    all do; the geodesic wins ties."""
    def candidate(turn):
        nodes = shot_nodes(scene, s, turn, kappa, tau)
        return nodes if prepare is None else prepare(nodes)

    candidates = jax.vmap(candidate)(jnp.asarray(TURNS))
    energies = jax.vmap(energy_of)(candidates)
    energies = jnp.where(jnp.isfinite(energies), energies, jnp.inf)
    return candidates[jnp.argmin(energies)]
