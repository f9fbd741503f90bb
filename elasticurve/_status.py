"""Status codes of every result, inner solves and the outer tether loop: one table each of
code, short label and message, and one `describe` for a code or an array of codes.

Codes are integers so that they batch under vmap. `INNER` is the status of a solve (and of
each sweep element); `OUTER` the status of `optimize_tether`'s loop over the tether.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Status(NamedTuple):
    code: int
    label: str  # a few words, for legends and tables
    message: str  # what it means, for `.message` and warnings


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
WORKER_FAILED = 10  # sweeps on a Dask client: the chunk's worker failed (SweepResult.errors)

INNER = {s.code: s for s in (
    Status(RUNNING, "not run", "not run"),
    Status(CONVERGED, "converged", "converged to a local minimum"),
    Status(MAX_ITERATIONS, "iteration limit",
           "iteration limit reached before the tolerance was met (to go on, solve again with "
           "init=sol.nodes and a larger max_iterations: the compiled solve is reused)"),
    Status(STALLED, "stalled", "line search could not decrease the energy further; tolerance not met"),
    Status(NONFINITE, "non-finite", "energy or gradient became non-finite"),
    Status(SADDLE, "saddle", "stopped where the Hessian has negative curvature: a saddle, not a minimum"),
    Status(DEGENERATE, "singular point",
           "curve meets a singular point of the surface parametrisation or an element collapsed"),
    Status(CONSTRAINT, "constraint", "inextensibility constraint not met to tolerance"),
    Status(TOLERANCE, "tolerance",
           "solver stopped, but the exact-Hessian check finds the energy error above tolerance"),
    Status(UNRESOLVED_START, "unresolved start",
           "the starting geodesic is not resolved by the nodes (its discrete stretch is far from 1): the "
           "parametrisation is nearly singular along it (it passes next to a singular point of a chart "
           "without an atlas to take over); give the surface further charts, change the heading or "
           "tether, or pass init"),
    Status(TORN, "torn element",
           "an element is stretched past Lam = sqrt(5/3) ~ 1.29, where eq.23a's stretching energy "
           "(1 - Lam^-2)^2 turns concave and stays bounded: the discrete rod tears there, which is not a "
           "state of the rod (the scene asks for strains beyond the model's range)"),
    Status(WORKER_FAILED, "worker failed",
           "not solved: the Dask worker running this element's chunk failed on every attempt (the error "
           "is in SweepResult.errors)"),
)}

OUTER_CONVERGED = 0
OUTER_BOUNDARY = 1
OUTER_MAX_STEPS = 2
OUTER_STALLED = 3
OUTER_START_FAILED = 4
OUTER_VALLEY = 5

OUTER = {s.code: s for s in (
    Status(OUTER_CONVERGED, "interior minimum",
           "interior minimum of E*(u0, v0): the outer Newton decrement is below tolerance"),
    Status(OUTER_BOUNDARY, "on the box boundary",
           "no interior minimum in the box: E* keeps falling out of it, so the loop stopped on the box "
           "boundary (the lowest point found in the box, not a minimum of E*)"),
    Status(OUTER_MAX_STEPS, "step limit", "outer step limit reached before the outer tolerance was met"),
    Status(OUTER_STALLED, "trust region collapsed",
           "trust region collapsed: no trial tether lowered the energy (inner solves failed or stalled)"),
    Status(OUTER_START_FAILED, "start failed",
           "the inner solve at the starting tether did not converge to a minimum"),
    Status(OUTER_VALLEY, "minimum in a valley",
           "minimum of E*(u0, v0) in a valley: E* is minimal along a curve of tethers (the outer Hessian "
           "is nearly singular there); converged across the valley, and along it E* is settled to "
           "valley_rtol; `valley_direction` is the curve's direction at the tether"),
)}

MESSAGES = {code: s.message for code, s in INNER.items()}  # inner codes -> messages
LABELS = {code: s.label for code, s in INNER.items() if code != RUNNING}  # for legends


def message(code, table=INNER) -> str:
    status = table.get(int(code))
    return status.message if status is not None else f"unknown status {int(code)}"


def describe(codes, table=INNER) -> str:
    """The message of one code; for an array, each distinct code's message with its count."""
    codes = np.atleast_1d(np.asarray(codes))
    if codes.size == 1:
        return message(codes.reshape(-1)[0], table)
    values, counts = np.unique(codes, return_counts=True)
    return "; ".join(f"{message(c, table)} ({int(n)})" for c, n in zip(values, counts, strict=True))
