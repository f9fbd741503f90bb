"""The reference (stress-free) space curve: curvature kbar(s), torsion taubar(s), length L.

`s` is the reference arc length in [0, L]. Curvature and torsion are floats (traced values)
or JAX callables of a scalar `s`. `ReferenceCurve.from_space_curve` builds them from any
parametric curve r(t) by autodiff, with an arc-length reparametrisation.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks

# Gauss-Legendre rule used for arc length along a parametric curve: PANELS panels of
# POINTS points each integrate smooth speeds to rounding.
_PANELS = 16
_POINTS = 16
_GL_X, _GL_W = np.polynomial.legendre.leggauss(_POINTS)
_NEWTON_STEPS = 12


class ReferenceCurve(eqx.Module):
    """Intrinsic curvature and torsion of the rod, and its reference length.

    Args:
        kappa: curvature kbar, a float or a JAX callable of reference arc length s.
        tau: torsion taubar, a float or a JAX callable of s.
        length: reference length L > 0.
    """

    kappa: jax.Array  # constant value, used when kappa_fn is None
    tau: jax.Array
    length: jax.Array
    kappa_fn: Callable | None = eqx.field(static=True)
    tau_fn: Callable | None = eqx.field(static=True)

    def __init__(self, kappa=0.0, tau=0.0, length=1.0):
        self.kappa_fn, self.kappa = _split("kappa", kappa)
        self.tau_fn, self.tau = _split("tau", tau)
        length = _checks.positive("length", length)
        self.length = jnp.asarray(length, dtype=float) if _checks.is_concrete(length) else length

    @property
    def constant_kappa(self) -> bool:
        return self.kappa_fn is None

    @property
    def constant_tau(self) -> bool:
        return self.tau_fn is None

    def kappa_at(self, s):
        """kbar at reference arc lengths `s` (any shape)."""
        return _evaluate(self.kappa_fn, self.kappa, s)

    def tau_at(self, s):
        """taubar at reference arc lengths `s` (any shape)."""
        return _evaluate(self.tau_fn, self.tau, s)

    @classmethod
    def from_space_curve(cls, curve: Callable, t_start: float = 0.0, t_end: float = 1.0):
        """Reference curve of the parametric space curve `curve(t) -> (3,)`, t in [t_start, t_end].

        Curvature |r' x r''| / |r'|^3 and torsion (r' x r'') . r''' / |r' x r''|^2 come from
        forward-mode autodiff; t(s) is found by Newton's method on the Gauss-Legendre arc
        length, so kappa and tau are functions of the reference arc length s in [0, L].
        """
        if not callable(curve):
            raise ValueError(f"curve must be a callable r(t) -> shape (3,), got {curve!r}.")
        t_start = float(_checks.as_real_array("t_start", t_start))
        t_end = float(_checks.as_real_array("t_end", t_end))
        if not t_end > t_start:
            raise ValueError(f"t_end must be greater than t_start, got t_start={t_start}, t_end={t_end}.")
        _check_curve_shape(curve)
        parametric = ParametricCurve(curve, t_start, t_end)
        length = float(jax.jit(parametric.arc_length)(t_end))
        if not (np.isfinite(length) and length > 0):
            raise ValueError(f"curve has non-finite or zero length ({length}) on [{t_start}, {t_end}].")
        reference = cls(kappa=parametric.curvature_at_arc_length,
                        tau=parametric.torsion_at_arc_length, length=length)
        return reference


class ParametricCurve:
    """A space curve r(t) with autodiff curvature, torsion and arc length.

    Instances are hashable by identity, so their bound methods serve as static callables.
    """

    def __init__(self, curve, t_start, t_end):
        self.curve = curve
        self.t_start = t_start
        self.t_end = t_end

    def _derivatives(self, t):
        d1 = jax.jacfwd(self.curve)
        d2 = jax.jacfwd(d1)
        d3 = jax.jacfwd(d2)
        return d1(t), d2(t), d3(t)

    def speed(self, t):
        d1 = jax.jacfwd(self.curve)(t)
        return jnp.sqrt(d1 @ d1)

    def curvature(self, t):
        d1, d2, _ = self._derivatives(t)
        cross = jnp.cross(d1, d2)
        return jnp.sqrt(cross @ cross) / jnp.sqrt(d1 @ d1) ** 3

    def torsion(self, t):
        d1, d2, d3 = self._derivatives(t)
        cross = jnp.cross(d1, d2)
        cross_sq = cross @ cross
        # Where the curve is straight the torsion is undefined; report 0 there without NaN.
        straight = cross_sq <= 1e-30 * (d1 @ d1) ** 3
        return jnp.where(straight, 0.0, (cross @ d3) / jnp.where(straight, 1.0, cross_sq))

    def arc_length(self, t):
        """Length of r on [t_start, t] by composite Gauss-Legendre quadrature."""
        t = jnp.asarray(t, dtype=float)
        edges = self.t_start + (t - self.t_start) * jnp.linspace(0.0, 1.0, _PANELS + 1)
        mid = 0.5 * (edges[1:] + edges[:-1])
        half = 0.5 * (edges[1:] - edges[:-1])
        points = mid[:, None] + half[:, None] * jnp.asarray(_GL_X)[None, :]
        speeds = jax.vmap(jax.vmap(self.speed))(points)
        return jnp.sum(half[:, None] * jnp.asarray(_GL_W)[None, :] * speeds)

    def parameter_at(self, s):
        """t(s): invert the arc length by Newton's method from a linear first guess."""
        total = self.arc_length(self.t_end)
        t = self.t_start + (self.t_end - self.t_start) * s / total

        def step(t, _):
            t = t - (self.arc_length(t) - s) / self.speed(t)
            return t, None

        t, _ = jax.lax.scan(step, t, None, length=_NEWTON_STEPS)
        return t

    def curvature_at_arc_length(self, s):
        return self.curvature(self.parameter_at(s))

    def torsion_at_arc_length(self, s):
        return self.torsion(self.parameter_at(s))


def _split(name, value):
    """(callable or None, constant value) for a curvature/torsion argument."""
    if callable(value):
        _check_scalar_function(name, value)
        return value, jnp.zeros((), dtype=float)
    checked = _checks.as_real_array(name, value, shape=())
    if _checks.is_concrete(checked):
        checked = jnp.asarray(checked, dtype=float)
    return None, checked


def _evaluate(fn, constant, s):
    s = jnp.asarray(s, dtype=float)
    if fn is None:
        return jnp.broadcast_to(constant, s.shape)
    if _checks.is_concrete(s):  # a user's own call: one compiled program per function and shape
        return _evaluate_compiled(fn, s)
    return _evaluate_traced(fn, s)


def _evaluate_traced(fn, s):
    return jax.vmap(fn)(s.reshape(-1)).reshape(s.shape)


# A plain jit (no library compile options: it may be staged into a caller's trace). Op by op,
# a curvature from `from_space_curve` (Newton on the arc length, third derivatives
# of the curve) compiled some 100 small programs at its first call (3 s).
_evaluate_compiled = jax.jit(_evaluate_traced, static_argnums=0)


def _float_struct():
    return jax.ShapeDtypeStruct((), jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)


def _check_scalar_function(name, fn):
    try:
        out = jax.eval_shape(fn, _float_struct())
    except Exception as error:
        raise ValueError(f"{name} callable failed on a scalar arc length s: {error}") from error
    if not hasattr(out, "shape") or out.shape != ():
        got = getattr(out, "shape", type(out).__name__)
        raise ValueError(f"{name} callable must map a scalar s to a scalar, got output shape {got}.")
    if not jnp.issubdtype(out.dtype, jnp.floating):
        raise ValueError(f"{name} callable must return a real float, got dtype {out.dtype}.")


def _check_curve_shape(curve):
    try:
        out = jax.eval_shape(curve, _float_struct())
    except Exception as error:
        raise ValueError(f"curve failed on a scalar parameter t: {error}") from error
    if not hasattr(out, "shape") or out.shape != (3,):
        got = getattr(out, "shape", type(out).__name__)
        raise ValueError(f"curve must map a scalar t to an array of shape (3,), got {got}.")
    if not jnp.issubdtype(out.dtype, jnp.floating):
        raise ValueError(f"curve must return real floats, got dtype {out.dtype}.")
