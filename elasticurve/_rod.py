"""The rod: cross-section, Poisson ratio, extensibility (eq.23a's material constants).

Sizes are given either as aspect ratios relative to the reference length (`gamma`, or
`gamma_h` and `gamma_w` apart) or as absolute sizes `h` and `W` in surface length units.
`Y`, when given, sets the unit of the axial stress (eq.48a); otherwise stresses are in
units of Y.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _checks


class Rod(eqx.Module):
    """An elastic rod with a rectangular h x W cross-section.

    Args:
        gamma: aspect ratio h/L = W/L (sets both).
        nu: Poisson ratio, in (-1, 0.5].
        extensible: False imposes stretch = 1 exactly (a constraint, not a dropped term).
        gamma_h, gamma_w: aspect ratios h/L and W/L apart (eq.23a allows h != W).
        h, W: absolute thickness and width, in the surface's length unit.
        Y: Young's modulus; the axial stress is reported in its units (1 when omitted).
    """

    size_h: jax.Array
    size_w: jax.Array
    nu: jax.Array
    youngs_modulus: jax.Array
    extensible: bool = eqx.field(static=True)
    absolute_sizes: bool = eqx.field(static=True)

    def __init__(self, gamma=None, nu=0.5, extensible=True, *, gamma_h=None, gamma_w=None,
                 h=None, W=None, Y=1.0):
        relative = gamma is not None or gamma_h is not None or gamma_w is not None
        absolute = h is not None or W is not None
        if relative and absolute:
            raise ValueError("give the cross-section either as aspect ratios (gamma or gamma_h/gamma_w) "
                             "or as absolute sizes (h and W), not both.")
        if absolute:
            if h is None or W is None:
                raise ValueError(f"absolute sizes need both h and W, got h={h!r}, W={W!r}.")
            size_h, size_w = _checks.positive("h", h), _checks.positive("W", W)
        else:
            if gamma is not None and (gamma_h is not None or gamma_w is not None):
                raise ValueError("give gamma, or gamma_h and gamma_w, not both.")
            if gamma is None and (gamma_h is None or gamma_w is None):
                if gamma_h is None and gamma_w is None:
                    gamma = 0.1  # the paper's value
                else:
                    raise ValueError(f"give both gamma_h and gamma_w, got gamma_h={gamma_h!r}, gamma_w={gamma_w!r}.")
            if gamma is not None:
                size_h = size_w = _checks.positive("gamma", gamma)
            else:
                size_h = _checks.positive("gamma_h", gamma_h)
                size_w = _checks.positive("gamma_w", gamma_w)
        if not isinstance(extensible, bool):
            raise ValueError(f"extensible must be True or False, got {extensible!r}.")
        nu = _checks.in_range("nu", nu, -1.0, 0.5, low_open=True, high_open=False)
        Y = _checks.positive("Y", Y)
        self.size_h = _as_float(size_h)
        self.size_w = _as_float(size_w)
        self.nu = _as_float(nu)
        self.youngs_modulus = _as_float(Y)
        self.extensible = extensible
        self.absolute_sizes = absolute

    def cross_section(self, length):
        """Absolute (h, W) for a rod of reference length `length`."""
        if self.absolute_sizes:
            return self.size_h, self.size_w
        return self.size_h * length, self.size_w * length


def _as_float(value):
    return jnp.asarray(value, dtype=float) if _checks.is_concrete(value) else value
