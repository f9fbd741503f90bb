"""elasticurve: equilibrium shapes of elastic rods confined to rigid curved surfaces."""

from . import surfaces as surfaces
from ._compilation import default_cache_dir as default_cache_dir
from ._compilation import enable_cache as enable_cache
from ._compilation import use_fast_compilation as use_fast_compilation
from ._discretisation import node_positions as node_positions
from ._discretisation import resample as resample
from ._energy import energy as energy
from ._envelope import equilibrium_energy as equilibrium_energy
from ._fields import curve_fields as curve_fields
from ._reference import ReferenceCurve as ReferenceCurve
from ._rod import Rod as Rod
from ._scene import Scene as Scene
from ._solve import Solution as Solution
from ._solve import solve as solve
from ._surface import Surface as Surface
from ._surface import SurfaceGeometry as SurfaceGeometry
from ._sweep import SweepResult as SweepResult
from ._sweep import sweep as sweep
from ._tether import TetherPath as TetherPath
from ._tether import TetherResult as TetherResult
from ._tether import optimize_tether as optimize_tether
