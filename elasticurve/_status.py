"""Solver status codes (integers, so they batch under vmap) and what each one means."""

RUNNING = -1
CONVERGED = 0
MAX_ITERATIONS = 1
STALLED = 2
NONFINITE = 3
SADDLE = 4
DEGENERATE = 5
CONSTRAINT = 6
TOLERANCE = 7
UNRESOLVED_START = 8
TORN = 9

MESSAGES = {
    RUNNING: "not run",
    CONVERGED: "converged to a local minimum",
    MAX_ITERATIONS: "iteration limit reached before the tolerance was met",
    STALLED: "line search could not decrease the energy further; tolerance not met",
    NONFINITE: "energy or gradient became non-finite",
    SADDLE: "stopped where the Hessian has negative curvature: a saddle, not a minimum",
    DEGENERATE: "curve meets a singular point of the surface parametrisation or an element collapsed",
    CONSTRAINT: "inextensibility constraint not met to tolerance",
    TOLERANCE: "solver stopped, but the exact-Hessian check finds the energy error above tolerance",
    UNRESOLVED_START: ("the starting geodesic is not resolved by the nodes (its discrete stretch is far "
                       "from 1): the parametrisation is nearly singular along it, e.g. a heading tangent "
                       "to a tiny circle round a sphere pole; change the heading or tether, or pass init"),
    TORN: ("an element is stretched past Lam = sqrt(5/3) ~ 1.29, where eq.23a's stretching energy (1 - Lam^-2)^2 "
           "turns concave and stays bounded: the discrete rod tears there, which is not a state of the rod "
           "(the scene asks for strains beyond the model's range)"),
}


def message(code: int) -> str:
    return MESSAGES.get(int(code), f"unknown status {int(code)}")
