"""The minimisers as objects, their shorthand names, and the one loop that drives them.

A solver (`Newton`, `LBFGS`) is an equinox Module whose fields are its options, checked
when it is made. Each has `init(objective, x0, lam0) -> state`, `step(objective, state)
-> state`, `done(state)` and `result(objective, state) -> MinimiseResult`; the state
carries everything the next step needs, so whoever holds it can pause, resume or batch a
solve (the sweep pool does). `run` is the driver loop for every solver.

Entry points take `solver=` as an object or as a shorthand name with its options given as
keywords (`as_solver`), so the option lists live here, once.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import jax
import numpy as np

from . import _checks
from ._lbfgs import LBFGS
from ._newton import Newton

SOLVERS = {"newton": Newton, "lbfgs": LBFGS}

# Entry-point keywords -> the solver's field (the budget is `max_iterations` at the API).
KEYWORD_FIELDS = {"max_iterations": "max_steps", "rtol": "rtol", "ctol": "ctol", "gtol": "gtol",
                  "memory": "memory", "precondition": "precondition", "linear_solver": "linear_solver"}


def as_solver(solver, argument="solver", **keywords):
    """The solver object for `solver` (an object, or "newton" / "lbfgs") and the options
    given as keywords (None means the solver's default). A keyword the solver has no use
    for is refused, so no option is silently ignored."""
    unknown = sorted(set(keywords) - set(KEYWORD_FIELDS))
    if unknown:
        raise ValueError(f"unknown keyword argument(s) {unknown}: neither an argument of this function nor "
                         f"a solver option (those are {sorted(KEYWORD_FIELDS)}).")
    given = {name: value for name, value in keywords.items() if value is not None}
    if isinstance(solver, (Newton, LBFGS)):
        if given:
            raise ValueError(f"options {sorted(given)} were given as keywords and a solver object "
                             f"{solver!r} too: set them in the object (e.g. Newton(rtol=...)).")
        return solver
    if not isinstance(solver, str):
        raise ValueError(f"{argument} must be 'newton', 'lbfgs', an elasticurve.Newton or an elasticurve.LBFGS, "
                         f"got {solver!r}.")
    kind = SOLVERS[_checks.one_of(argument, solver, SOLVERS)]
    fields = {KEYWORD_FIELDS[name]: value for name, value in given.items()}
    misplaced = sorted(name for name in given if KEYWORD_FIELDS[name] not in _option_names(kind))
    if misplaced:
        raise ValueError(f"{misplaced} is not an option of {kind.__name__} ({argument}={solver!r}); "
                         f"its options: {sorted(k for k, f in KEYWORD_FIELDS.items() if f in _option_names(kind))}.")
    return _made(kind, fields)


@functools.lru_cache(maxsize=512)
def _cached(kind, items):
    return kind(**{name: value for name, _, value in items})


def _made(kind, fields: dict):
    """kind(**fields), made once per distinct options: a solve then spends no time building
    and checking equinox Modules (0.6 ms of Python per warm solve without this). The key
    holds each value's type, so precondition=1 is checked (and refused), never served the
    object made for True."""
    try:
        return _cached(kind, tuple(sorted((name, type(value), value) for name, value in fields.items())))
    except TypeError:  # an unhashable value: let the constructor say what is wrong with it
        return kind(**fields)


def _option_names(kind) -> list:
    return [field.name for field in dataclasses.fields(kind)]


def replace(solver, **fields):
    """A copy of `solver` with some options changed (checked again)."""
    current = {name: getattr(solver, name) for name in _option_names(type(solver))}
    return _made(type(solver), current | fields)


# The options that only traced comparisons read: the tolerances and the budget. A solve's
# compiled stages take them as arguments (`_solve.run_stages`), so a new rtol or
# max_iterations runs the programs already compiled for the scene's structure.
LIMITS = {"newton": ("rtol", "ctol", "max_steps"), "lbfgs": ("rtol", "ctol", "gtol", "max_steps")}


def limits(solver, names=None) -> dict:
    """The solver's limits (or those in `names`) as numpy scalars, a stage's traced arguments."""
    return {name: np.asarray(getattr(solver, name), np.int64 if name == "max_steps" else np.float64)
            for name in (LIMITS[solver.name] if names is None else names)}


def without_limits(solver):
    """The solver with its limits at their defaults: what a stage's key keeps of it."""
    defaults = _made(type(solver), {})
    return replace(solver, **{name: getattr(defaults, name) for name in LIMITS[solver.name]})


def with_limits(solver, values: dict):
    """The solver with limits `values`, traced inside a stage. The constructor's checks need
    concrete values, and these values were checked when the caller's solver was made, so
    the fields of a copy are set directly."""
    out = copy.copy(solver)
    for name, value in values.items():
        object.__setattr__(out, name, value)
    return out


def run(solver, objective, x0, lam0, state=None):
    """The driver loop: `solver.step` until `solver.done`, in one `lax.while_loop`, from
    `state` (a paused solve) or from `solver.init` at x0, lam0. Returns the final state."""
    if state is None:
        state = solver.init(objective, x0, lam0)
    return jax.lax.while_loop(lambda st: ~solver.done(st), lambda st: solver.step(objective, st), state)


def from_arguments(solver, method, solver_options: dict):
    """An entry point's solver from its `solver=` (or the older `method=`) and its other
    keywords, which must all be solver options."""
    if method is not None:
        if not (isinstance(solver, str) and solver == "newton"):
            raise ValueError(f"pass the solver once: solver={solver!r} and method={method!r} were both given.")
        return as_solver(method, "method", **solver_options)
    return as_solver(solver, **solver_options)
