"""elasticurve: equilibrium shapes of elastic rods confined to rigid curved surfaces.

The public names below are loaded on first use (PEP 562 module `__getattr__`): importing
the package imports no JAX, so `python -m elasticurve --help` (which imports the package
before its `__main__`) answers in a fraction of a second. `ec.solve` and the rest behave
exactly as plain imports; the table is the whole public API.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# public name -> the private module that defines it ("surfaces" is a public module).
_EXPORTS = {
    "surfaces": None,
    "default_cache_dir": "._compilation",
    "enable_cache": "._compilation",
    "ConvergenceStudy": "._convergence",
    "convergence_study": "._convergence",
    "use_fast_compilation": "._compilation",
    "Chebyshev": "._discretisation",
    "FiniteDifference": "._discretisation",
    "Spline": "._discretisation",
    "node_positions": "._discretisation",
    "resample": "._discretisation",
    "energy": "._energy",
    "equilibrium_energy": "._envelope",
    "curve_fields": "._fields",
    "ReferenceCurve": "._reference",
    "Rod": "._rod",
    "Scene": "._scene",
    "Solution": "._solve",
    "solve": "._solve",
    "Chart": "._surface",
    "Surface": "._surface",
    "SurfaceGeometry": "._surface",
    "LBFGS": "._lbfgs",
    "Newton": "._newton",
    "SweepResult": "._sweep_result",
    "sweep": "._sweep",
    "TetherPath": "._tether",
    "TetherResult": "._tether",
    "optimize_tether": "._tether",
}
__all__ = list(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'elasticurve' has no attribute {name!r}")
    module = _EXPORTS[name]
    value = (importlib.import_module(f".{name}", __name__) if module is None
             else getattr(importlib.import_module(module, __name__), name))
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:  # the same names, for type checkers and readers
    from . import surfaces as surfaces
    from ._compilation import default_cache_dir as default_cache_dir
    from ._compilation import enable_cache as enable_cache
    from ._compilation import use_fast_compilation as use_fast_compilation
    from ._convergence import ConvergenceStudy as ConvergenceStudy
    from ._convergence import convergence_study as convergence_study
    from ._discretisation import Chebyshev as Chebyshev
    from ._discretisation import FiniteDifference as FiniteDifference
    from ._discretisation import Spline as Spline
    from ._discretisation import node_positions as node_positions
    from ._discretisation import resample as resample
    from ._energy import energy as energy
    from ._envelope import equilibrium_energy as equilibrium_energy
    from ._fields import curve_fields as curve_fields
    from ._lbfgs import LBFGS as LBFGS
    from ._newton import Newton as Newton
    from ._reference import ReferenceCurve as ReferenceCurve
    from ._rod import Rod as Rod
    from ._scene import Scene as Scene
    from ._solve import Solution as Solution
    from ._solve import solve as solve
    from ._surface import Chart as Chart
    from ._surface import Surface as Surface
    from ._surface import SurfaceGeometry as SurfaceGeometry
    from ._sweep import sweep as sweep
    from ._sweep_result import SweepResult as SweepResult
    from ._tether import TetherPath as TetherPath
    from ._tether import TetherResult as TetherResult
    from ._tether import optimize_tether as optimize_tether
