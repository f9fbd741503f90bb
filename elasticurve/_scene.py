"""A scene: surface, reference curve, rod, tether point and initial heading.

Every number in a scene is a traced PyTree leaf (curvatures, moduli, tether, heading,
surface parameters); functions (the surface map, curvature callables) and flags
(extensible) are static. Changing a value therefore never recompiles a solve.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _checks
from ._reference import ReferenceCurve
from ._rod import Rod
from ._surface import Surface, check_regular_point


class Scene(eqx.Module):
    """What is solved: a rod on a surface, pinned at `tether = (u0, v0)`.

    Args:
        surface: the rigid surface.
        reference: the rod's stress-free curvature, torsion and length.
        rod: cross-section, Poisson ratio, extensibility.
        tether: surface coordinates (u0, v0) of the pinned end. Only the position is
            fixed; heading, twist and the far end are free.
        heading: angle theta of the initial geodesic at the tether, measured from
            e_u = X_u/|X_u| towards e_v (the unit tangent with (e_u, e_v, N) right-handed).
            It chooses the start, and so the branch the solver lands on.
    """

    surface: Surface
    reference: ReferenceCurve
    rod: Rod
    tether: jax.Array
    heading: jax.Array

    def __init__(self, surface, reference, rod=None, tether=(0.0, 0.0), heading=0.0):
        if not isinstance(surface, Surface):
            raise ValueError(f"surface must be an elasticurve Surface, got {type(surface).__name__}.")
        if not isinstance(reference, ReferenceCurve):
            raise ValueError(f"reference must be an elasticurve ReferenceCurve, got {type(reference).__name__}.")
        rod = Rod() if rod is None else rod
        if not isinstance(rod, Rod):
            raise ValueError(f"rod must be an elasticurve Rod, got {type(rod).__name__}.")
        concrete_tether = _checks.is_concrete(tether)
        tether = _checks.as_real_array("tether", tether, shape=(2,)) if concrete_tether else tether
        heading = _checks.as_real_array("heading", heading, shape=()) if _checks.is_concrete(heading) else heading
        if concrete_tether:  # NumPy values: inside a caller's trace jnp would stage them
            check_regular_point(surface, tether[0], tether[1], name="tether")
        # Traced values (under jit, grad or vmap), a tuple with one traced entry included,
        # become one array; their shapes are known, so a wrong one fails here too.
        tether, heading = jnp.asarray(tether, dtype=float), jnp.asarray(heading, dtype=float)
        for name, value, shape in (("tether", tether, (2,)), ("heading", heading, ())):
            if value.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got shape {value.shape}.")
        self.surface = surface
        self.reference = reference
        self.rod = rod
        self.tether = tether
        self.heading = heading

    def replace(self, **changes) -> "Scene":
        """A copy with some fields changed, e.g. `scene.replace(tether=(0.1, 0.0))`."""
        fields = dict(surface=self.surface, reference=self.reference, rod=self.rod,
                      tether=self.tether, heading=self.heading)
        unknown = set(changes) - set(fields)
        if unknown:
            raise ValueError(f"Scene has no field(s) {sorted(unknown)}; fields are {sorted(fields)}.")
        fields.update(changes)
        return Scene(**fields)
