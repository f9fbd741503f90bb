"""The public fixed-tether solve and its result.

`solve` checks its arguments in Python, then runs one jitted program: initial guess,
minimisation (Newton or optax L-BFGS), second-order certificate and the solution fields.
The node count, method and discretisation are static; every value in the scene is
traced, and so are the solver's tolerances and budget (`_solvers.LIMITS`), so a new value
of either reuses the compiled programs.
"""

from __future__ import annotations

import functools
import time
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _atlas, _checks, _compilation, _programs, _solvers, _status
from . import _discretisation as disc_mod
from ._energy import CONVEX_STRETCH_SQ, constraint_values, make_problem, total_energy, twist_rate
from ._fields import blank_meaningless, node_fields
from ._initial_guess import STARTS, best_start, geodesic_guess
from ._lbfgs import LBFGS
from ._newton import PD_SHIFT, Newton
from ._objective import al_weight, make_objective
from ._scene import Scene

# Dense Cholesky beats the block-tridiagonal scan up to about this many unknowns (3N)
# (benchmarks/README.md, design choices).
DENSE_BELOW = 100


class SolveOptions(NamedTuple):
    """Static settings of one compiled solve (hashable): the node count, the solver object
    (its options, with linear_solver resolved), the discretisation object and what the
    solve computes."""

    nodes: int
    solver: Newton | LBFGS
    discretisation: object  # _discretisation.FiniteDifference, Spline or Chebyshev
    block_nodes: int = 2
    twist_eliminated: bool = False  # kbar = 0 everywhere: phi solved in closed form
    fields: tuple | None = None  # per-node fields to return; None means all of them
    start: str = "auto"  # initial guess when no init is given (see _initial_guess)

    # The solver's options, read through the options (callers and the status tests use them).
    @property
    def method(self) -> str:
        return self.solver.name

    @property
    def max_iterations(self) -> int:
        return self.solver.max_steps

    @property
    def rtol(self) -> float:
        return self.solver.rtol

    @property
    def ctol(self) -> float:
        return self.solver.ctol

    @property
    def linear_solver(self) -> str:
        return self.solver.linear_solver

    def with_solver(self, **fields) -> SolveOptions:
        """The same options with some of the solver's options changed."""
        return self._replace(solver=_solvers.replace(self.solver, **fields))


# Per-node fields a solve can return (`fields=` chooses a subset); u, v, phi, s, energy and
# the solver statistics always come back.
NODE_FIELDS = ("xyz", "stretch", "k_g", "k_n", "k_n2", "tau_g", "H", "K", "kappa_bar", "tau_bar",
               "axial_stress")


class Solution(eqx.Module):
    """An equilibrium and how it was obtained. Fields along the curve are per node.

    converged is True only for a local minimum: the Newton decrement predicts an energy
    error below tolerance, the Hessian is positive definite to rounding (min_eigenvalue
    is the smallest eigenvalue of the diagonally scaled Hessian), and for inextensible
    rods |Lam^2 - 1| <= ctol. `status` is an integer code; `message` says what it means.
    """

    energy: jax.Array
    energy_parts: dict
    u: jax.Array
    v: jax.Array
    phi: jax.Array
    s: jax.Array
    xyz: jax.Array
    stretch: jax.Array
    k_g: jax.Array
    k_n: jax.Array
    k_n2: jax.Array
    tau_g: jax.Array
    H: jax.Array
    K: jax.Array
    kappa_bar: jax.Array
    tau_bar: jax.Array
    axial_stress: jax.Array
    h_residual: jax.Array
    k_residual: jax.Array
    converged: jax.Array
    status: jax.Array
    iterations: jax.Array
    grad_norm: jax.Array
    energy_error_estimate: jax.Array
    min_eigenvalue: jax.Array
    constraint_violation: jax.Array
    multipliers: jax.Array
    time: float  # seconds solving (the compiled programs running)
    compile_time: float  # seconds tracing and compiling (or loading stored programs) first; 0 if reused
    method: str = eqx.field(static=True)
    discretisation: str = eqx.field(static=True)

    @property
    def message(self) -> str:
        text = _status.describe(self.status)
        if self.slides_along_a_flat_direction:
            text += FLAT_DIRECTION_NOTE.format(eigenvalue=float(self.min_eigenvalue),
                                               error=float(self.energy_error_estimate))
        return text

    @property
    def slides_along_a_flat_direction(self) -> bool:
        """Newton ran out of iterations at a Hessian whose smallest scaled eigenvalue is
        nearly zero: |lambda_min| <= max(PD_SHIFT, FLAT_FACTOR N^-4), far below the weakest
        physical mode of a soft rod (~N^-4). That is the signature of a symmetry of the
        surface that the discrete energy breaks only at its truncation error (README,
        Discretisations): on random sphere and plane rods the spline stopped so with
        |lambda_min| from 6e-14 to 6e-12 at 64 nodes (benchmarks/results/
        random_scenes_spline_free_heading.md) until it held the tether heading on umbilic
        surfaces."""
        if np.ndim(self.status) or self.method != "newton" or int(self.status) != _status.MAX_ITERATIONS:
            return False
        level = max(PD_SHIFT, FLAT_FACTOR * float(self.u.shape[-1]) ** -4)
        return bool(abs(float(self.min_eigenvalue)) <= level)

    @property
    def nodes(self):
        """Node values (N, 3): u, v, phi; accepted as `init` by `solve`."""
        return jnp.stack([self.u, self.v, self.phi], axis=-1)

    @property
    def stretch_range(self):
        # numpy, not jnp: two reductions on the device compile two small programs (0.13 s of
        # a first call's summary).
        stretch = np.asarray(self.stretch)
        return float(stretch.min()), float(stretch.max())

    def summary(self) -> str:
        parts = ", ".join(f"{k} {float(v):.6e}" for k, v in self.energy_parts.items())
        stretch = "stretch not requested"
        if self.stretch is not None:
            lo, hi = self.stretch_range
            stretch = f"stretch in [{lo:.9f}, {hi:.9f}]"
        return (
            f"energy E/Sigma = {float(self.energy):.12e} ({parts})\n"
            f"{stretch}\n"
            f"{self.method} on {self.u.shape[-1]} nodes ({self.discretisation}): "
            f"{int(self.iterations)} iterations, {self.time * 1e3:.1f} ms solving"
            f"{f' (+ {self.compile_time:.2f} s compiling)' if self.compile_time else ''}, "
            f"|grad|_inf {float(self.grad_norm):.2e}, predicted energy error "
            f"{float(self.energy_error_estimate):.1e}, min scaled Hessian eigenvalue "
            f"{float(self.min_eigenvalue):.2e}\n"
            f"status: {self.message}"
        )


# `Solution.slides_along_a_flat_direction`: a smallest scaled eigenvalue below FLAT_FACTOR
# N^-4 is taken for a symmetry's flat direction (the weakest physical mode of a soft rod on
# N nodes is ~N^-4 relative, 6e-8 at 64 nodes).
FLAT_FACTOR = 1e-3
# Appended then to the iteration limit's message. Measured on random scenes at 64 nodes
# (benchmarks/results/random_scenes_spline_free_heading.md): before the spline and Chebyshev
# held the tether heading on umbilic surfaces (`Objective.holds_heading`) the spline stopped so
# on 5 of 7 sphere rods and one plane rod, 7e-9 to 1.7e-5 from Chebyshev's energy; fd2
# converged on all six in 4-37 iterations. A sphere not declared umbilic still can.
FLAT_DIRECTION_NOTE = (
    "; the Hessian's smallest scaled eigenvalue, {eigenvalue:.1e}, is nearly zero. If the surface has "
    "a symmetry that moves the rod with its tether fixed (rotation about the tether on a sphere or a "
    "plane), the discretisation breaks it only at its truncation error, and Newton slides slowly along "
    "it (the spline and Chebyshev on spheres: hundreds of iterations while the energy changes in its "
    "6th or 7th digit; predicted remaining decrease {error:.1e}). fd2 converges on such scenes in a few "
    "iterations, and the spline and Chebyshev hold the tether heading on a surface declared umbilic "
    "(ec.Surface(..., umbilic=True), as the built-in sphere and plane are) and so converge there too")

# Solves of a rod on a surface with an atlas, re-charted between them (`minimise`).
MAX_CHART_PASSES = 3


def check_solve_arguments(scene, nodes, solver: Newton | LBFGS, discretisation):
    """The checks every entry point makes before anything is traced, once its solver
    object is made (`_solvers.from_arguments`, which checks the solver's options): the
    scene, the discretisation and the node count. Returns the discretisation object."""
    _checks.require_x64()
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be an elasticurve Scene, got {type(scene).__name__}.")
    disc = disc_mod.as_discretisation(discretisation)
    _checks.node_count("nodes", nodes, disc.min_nodes)
    # Before compiling: a program that would not fit the machine is refused (issue 16).
    _checks.program_fits(nodes, dense=not disc.banded or solver.linear_solver == "dense")
    return disc


def make_options(nodes, method, discretisation, *, max_iterations=None, rtol=None, ctol=None,
                 gtol=None, linear_solver=None, block_nodes=2, memory=None,
                 precondition=None, scene=None, specialise=True, fields=None,
                 start="auto") -> SolveOptions:
    """Static settings of a solve. `method` is a solver object or its name, with its
    options as keywords (None: the solver's default; see `_solvers.as_solver`). With
    `scene` and `specialise`, the choices that depend on the scene's concrete values are
    made here (see `scene_variant`); without a scene, or under tracing, the general path
    is used."""
    solver = _solvers.as_solver(method, max_iterations=max_iterations, rtol=rtol, ctol=ctol, gtol=gtol,
                                memory=memory, precondition=precondition, linear_solver=linear_solver)
    discretisation = disc_mod.as_discretisation(discretisation)
    if solver.linear_solver == "auto":
        dense = 3 * nodes <= DENSE_BELOW or not discretisation.banded
        solver = _solvers.replace(solver, linear_solver="dense" if dense else "banded")
    _checks.boolean("specialise", specialise)
    twist_eliminated = specialise and scene is not None and scene_is_straight(scene)
    if fields is not None:
        if isinstance(fields, str) or not all(isinstance(f, str) for f in fields):
            raise ValueError(f"fields must be a sequence of field names, got {fields!r}.")
        unknown = sorted(set(fields) - set(NODE_FIELDS))
        if unknown:
            raise ValueError(f"fields has unknown name(s) {unknown}; known: {list(NODE_FIELDS)}.")
        fields = tuple(f for f in NODE_FIELDS if f in set(fields))
    _checks.one_of("start", start, STARTS)
    return SolveOptions(int(nodes), solver, discretisation, int(block_nodes), twist_eliminated, fields, start)


def entry_options(scene, nodes, solver, method, discretisation, solver_options: dict, *, specialise=None,
                  **options) -> SolveOptions:
    """What every entry point does with its solver and discretisation arguments, before
    anything is traced: the solver from `solver=` (or `method=`) and its keyword options,
    every argument checked, and the static options of the solve. With `specialise` (True
    or False), the options are made for this scene's values (see make_options); `options`
    are make_options' others (fields, start)."""
    solver = _solvers.from_arguments(solver, method, solver_options)
    discretisation = check_solve_arguments(scene, nodes, solver, discretisation)
    if specialise is not None:
        options |= dict(scene=scene, specialise=specialise)
    return make_options(nodes, solver, discretisation, **options)


def scene_is_straight(scene) -> bool:
    """kbar = 0 everywhere, known now: a constant curvature whose concrete value is zero."""
    kappa = scene.reference.kappa
    return scene.reference.kappa_fn is None and _checks.is_concrete(kappa) and float(kappa) == 0.0


def check_initial_nodes(init, nodes):
    if init is None:
        return None
    array = np.asarray(init, dtype=float) if _checks.is_concrete(init) else init
    if array.shape != (nodes, 3):
        raise ValueError(f"init must have shape (nodes, 3) = ({nodes}, 3) with columns u, v, phi, got {array.shape}.")
    if _checks.is_concrete(array) and not np.all(np.isfinite(array)):
        raise ValueError("init must be finite.")
    return jnp.asarray(array)


def solve(scene: Scene, nodes: int = 64, solver="newton", *,
          discretisation: str = disc_mod.DEFAULT_DISCRETISATION, init=None, specialise: bool = True,
          fields=None, start: str = "auto", warn: bool = True, method=None, **solver_options) -> Solution:
    """Equilibrium of the rod in `scene` with the tether fixed.

    Args:
        scene: what to solve.
        nodes: number of nodes N, both ends included.
        solver: "newton" (exact Hessian, the default) or "lbfgs", or a solver object
            (`ec.Newton(...)`, `ec.LBFGS(...)`) carrying its options. `method` is the older
            name of the same argument.
        **solver_options: the solver's options when `solver` is a name: max_iterations
            (Newton 200, L-BFGS 20000), rtol (converged when the predicted energy error is
            below rtol (|E| + scale)), ctol (|Lam^2 - 1| for inextensible rods),
            linear_solver ("auto", "banded" block-tridiagonal Cholesky, or "dense"), and for
            L-BFGS gtol, memory and precondition (see `ec.LBFGS`). An option the solver has
            no use for is refused.
        discretisation: "fd2" (second-order finite differences), "spline" (cubic B-splines,
            fourth order) or "chebyshev", or the object (`ec.FiniteDifference()`,
            `ec.Spline()`, `ec.Chebyshev()`).
        init: optional starting nodes (N, 3) with columns u, v, phi; the tether replaces
            node 0's (u, v).
        start: without init, "auto" (default) starts from the lowest-energy of three shots
            along `scene.heading`: the geodesic and the two curves that follow the
            reference curvature as far as the surface allows; "geodesic" keeps to the
            geodesic.
        specialise: compile only what the scene needs (e.g. kbar = 0 eliminates phi);
            False runs the general path, for checking.
        fields: names of the per-node fields to compute (default all, see NODE_FIELDS);
            the others are None in the result.
        warn: emit a RuntimeWarning when the solve did not converge.
    """
    options = entry_options(scene, nodes, solver, method, discretisation, solver_options,
                            specialise=specialise, fields=fields, start=start)
    init = check_initial_nodes(init, nodes)
    if not specialise:
        scene = scene.replace(surface=scene.surface.general())
    if all(_checks.is_concrete(leaf) for leaf in jax.tree_util.tree_leaves((scene, init))):
        raw, _, timing = run_stages(scene, init, options)
    else:  # under jit or vmap: one traced program
        began = time.perf_counter()
        raw = _solve_compiled(scene, init, options)
        timing = dict(time=time.perf_counter() - began, compile_time=0.0)
    solution = Solution(**raw, **timing, method=options.method, discretisation=options.discretisation.name)
    if warn and not bool(np.all(np.asarray(solution.converged))):
        warnings.warn(f"elasticurve.solve did not converge: {solution.message}", RuntimeWarning, stacklevel=2)
    return solution


def starting_nodes(scene: Scene, problem, options: SolveOptions):
    """The start `solve_raw` takes when it is given no init: nodes (N, 3)."""
    s_nodes = problem.discretisation.nodes(scene.reference.length, options.nodes)
    kappa, tau = problem.kappa_nodes, problem.tau_nodes  # sampled once, in the problem
    if options.start == "geodesic":
        return _atlas.chart_values(problem, geodesic_guess(scene, s_nodes, kappa, tau))
    def energy_of(nodes):  # the shots are charted node values: the energy reads the unknowns
        return total_energy(problem, problem.discretisation.unknowns_from_values(nodes, problem.length))

    def charted(nodes):  # each node in its chart (issue 16)
        return _atlas.chart_values(problem, nodes)

    return best_start(scene, s_nodes, energy_of, kappa, tau, prepare=charted)


def start_is_unresolved(problem, nodes):
    """A unit-speed start has discrete stretch close to 1; far from it (|Lam^2 - 1| >= 0.5)
    the chart is too singular for the node spacing, which then explains a failure."""
    unknowns = problem.discretisation.unknowns_from_values(nodes.reshape(problem.nodes, 3), problem.length)
    c0, _ = constraint_values(problem, unknowns.at[0, :2].set(_atlas.pinned_tether(problem, unknowns)))
    return ~(jnp.max(jnp.abs(c0)) < 0.5)


@functools.lru_cache(maxsize=512)
def _stage_options(options: SolveOptions):
    """The options each stage depends on; the rest are set to fixed values so that a stage
    compiled for one solve serves every solve that differs only elsewhere (for example
    `fields=` changes only the report, `start=` only the start)."""
    neutral = SolveOptions(options.nodes, Newton(max_steps=1, linear_solver="dense"), options.discretisation,
                           twist_eliminated=options.twist_eliminated)
    start = neutral._replace(start=options.start)
    minimise = options._replace(fields=None, start="auto")
    report = neutral._replace(fields=options.fields).with_solver(rtol=options.rtol, ctol=options.ctol)
    return start, minimise, report


def run_stages(scene: Scene, init, options: SolveOptions):
    """`solve_raw` for concrete inputs, as compiled stages (the problem, the start, the
    minimisation, the report) shared with every other solve of the same structure (see
    `_programs`). Returns (raw dict, MinimiseResult,
    {"time": seconds solving, "compile_time": seconds tracing and compiling, or loading
    the stored programs})."""
    start_options, minimise_options, report_options = _stage_options(options)
    problem_options = start_options._replace(start="auto")  # the problem depends on nodes and the twist flag
    # An init is the caller's: its resolution never explains a failure (numpy: no device call).
    given_start_resolved = np.asarray(False)
    # The start's output shape is known without tracing it: the minimisation and the
    # report are lowered from that placeholder, so with init= they are the same programs.
    x0_shape = jax.ShapeDtypeStruct((options.nodes, 3), jnp.float64) if init is None else init
    # Stage 1 is the problem with the start, or the problem alone when init is given;
    # the minimisation and the report are the same programs either way.
    if init is None:
        first = ("start", problem_and_start, {"options": start_options}, lambda: (scene,))
    else:
        first = ("problem", problem_of, {"options": problem_options}, lambda: (scene,))

    def problem_shape(first_output):
        return first_output[0] if init is None else first_output

    # The tolerances and the budget are arguments of the minimisation and the report, not
    # part of their keys: a new rtol or max_iterations reuses both programs.
    limits = _solvers.limits(options.solver)
    report_limits = _solvers.limits(options.solver, ("rtol", "ctol"))
    stages = [first,
              ("minimise", minimise_within, {"options": options_without_limits(minimise_options)},
               lambda out: (problem_shape(out), x0_shape, limits)),
              ("report", report_within, {"options": options_without_limits(report_options)},
               lambda out, result: (problem_shape(out), given_start_resolved, result, report_limits))]
    programs, trace_s, compile_s = _programs.compile_chain(stages)
    began = time.perf_counter()
    if init is None:
        problem, x0, unresolved = programs[0](scene)
    else:
        problem, x0, unresolved = programs[0](scene), init, given_start_resolved
    result = programs[1](problem, x0, limits)
    raw = jax.block_until_ready(programs[2](problem, unresolved, result, report_limits))
    return raw, result, dict(time=time.perf_counter() - began, compile_time=trace_s + compile_s)


@functools.lru_cache(maxsize=512)
def options_without_limits(options: SolveOptions) -> SolveOptions:
    """The options with the solver's limits at their defaults: a program's key, for programs
    that take the limits as arguments or do not read them."""
    return options._replace(solver=_solvers.without_limits(options.solver))


def with_limits(options: SolveOptions, limits: dict) -> SolveOptions:
    """The options with the solver's limits (tolerances, budget) set to `limits`, traced
    values inside a program keyed by `options_without_limits`."""
    return options._replace(solver=_solvers.with_limits(options.solver, limits))


def minimise_within(problem, x0, limits: dict, options: SolveOptions):
    """`minimise` with the solver's limits (tolerances, budget) given as traced values."""
    return minimise(problem, x0, with_limits(options, limits))


def report_within(problem, start_unresolved, result, limits: dict, options: SolveOptions):
    """`report` with rtol and ctol given as traced values."""
    return report(problem, start_unresolved, result, with_limits(options, limits))


def problem_of(scene: Scene, options: SolveOptions):
    """The scene at the solve's node count and discretisation (`_energy.Problem`): made
    once per solve and handed to the minimisation and the report."""
    return make_problem(scene, options.nodes, disc_mod.get(options.discretisation),
                        twist_eliminated=options.twist_eliminated)


def start_nodes(scene: Scene, options: SolveOptions):
    """The starting nodes (N, 3) when no init is given."""
    return starting_nodes(scene, problem_of(scene, options), options)


def problem_and_start(scene: Scene, options: SolveOptions):
    """Stage 1 of a solve without init: the problem, the starting nodes (N, 3) (the
    reference curvatures sampled once for both) and whether the nodes resolve that start
    (`start_is_unresolved`, which then explains a failure)."""
    problem = problem_of(scene, options)
    start = starting_nodes(scene, problem, options)
    return problem, start, start_is_unresolved(problem, start)


def objective_at(problem, x, options: SolveOptions):
    """The objective at the discretisation's unknowns x (only its pinned entries are read,
    and they are the tether's)."""
    return make_objective(problem, x.reshape(-1), rho=al_weight(problem),
                          linear_solver=options.linear_solver, block_nodes=options.block_nodes)


def objective_from(problem, x0, options: SolveOptions):
    """The objective from node values x0 (a start or an init), in the discretisation's unknowns."""
    x0 = _atlas.chart_values(problem, x0.reshape(problem.nodes, 3))  # each node in its chart (issue 16)
    return objective_of_charted(problem, x0, options)


def objective_of_charted(problem, nodes, options: SolveOptions):
    """The objective from node values (N, 3) already in their charts."""
    return objective_at(problem, problem.discretisation.unknowns_from_values(nodes, problem.length), options)


def _objective_of(scene: Scene, x0, options: SolveOptions):
    problem = problem_of(scene, options)
    return problem, objective_from(problem, x0, options)


def minimise(problem, x0, options: SolveOptions):
    """Stage 2: the minimisation from nodes x0 (N, 3), tether pinned; a MinimiseResult.
    One driver loop for every solver (`_solvers.run`); callers that pause and resume hold
    the solver's state themselves (the sweep's engines)."""
    solver = options.solver

    def solve_with(objective, lam0):
        return solver.result(objective, _solvers.run(solver, objective, objective.tether_values, lam0))

    if not problem.surface.atlas:
        objective = objective_from(problem, x0, options)
        return solve_with(objective, jnp.zeros(objective.n_constraints))
    # With an atlas the solver's unknowns are coordinates in the charts chosen at the start
    # and held while it runs. Where the minimum puts a node in another chart's territory,
    # its energy is that of another discretisation than `ec.energy` of the result gives
    # (0.7 % apart on a sphere rod at 32 nodes): solve again from the result, re-charted,
    # until the charts hold (a pass from a converged curve takes a step or two).
    # spline and Chebyshev hold the whole curve in one chart, chosen from its points: a
    # start that passes next to a pole takes the other chart, the minimum may not need it.
    def another_pass(carry):
        # The carried nodes are charted already: a pass's re-chart check is the next pass's
        # charting, traced once (some 440 jaxpr equations fewer on the sphere).
        nodes, lam, passes, iterations, _, _ = carry
        pass_objective = objective_of_charted(problem, nodes, options)
        result = solve_with(pass_objective, lam)
        charted, moved = rechart(problem, pass_objective, result.x)
        return (charted, result.lam, passes + 1, iterations + result.iterations, result,
                moved & (result.status == _status.CONVERGED))

    charted = _atlas.chart_values(problem, jnp.asarray(x0, float).reshape(problem.nodes, 3))
    objective = objective_of_charted(problem, charted, options)
    lam0 = jnp.zeros(objective.n_constraints)
    shapes = jax.eval_shape(lambda: solver.result(objective, solver.init(objective, objective.tether_values, lam0)))
    placeholder = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    carry = (charted, lam0, jnp.asarray(0), jnp.asarray(0), placeholder, jnp.asarray(True))
    carry = jax.lax.while_loop(lambda c: c[5] & (c[2] < MAX_CHART_PASSES), another_pass, carry)
    # The passes ran out with the charts still moving (see `stale_charts_status`).
    status = stale_charts_status(carry[4].status, carry[5])
    return carry[4]._replace(iterations=carry[3], status=status)


def stale_charts_status(status, moved):
    """The status of a minimum held in charts the rule no longer gives its curve (`moved`):
    `minimise`'s passes ran out with the charts still moving, or a batched sweep's single
    pass ended there. Its energy is not `ec.energy`'s of the result, and in a chart that
    resolves the curve poorly it can be a spurious minimum (a Chebyshev pear rod's first
    pass stopped 11 % high in the chart whose pole it had slid towards). Not converged: a
    solve from sol.nodes re-charts and goes on, as the iteration limit's message says."""
    return jnp.where((status == _status.CONVERGED) & moved, _status.MAX_ITERATIONS, status)


def rechart(problem, objective, x):
    """The node values (N, 3) of unknowns x of `objective` re-charted by the problem's rule
    (`_atlas.chart_values`), and whether any node's chart differs from the one x holds it
    in (then x's energy is not `ec.energy`'s of its curve)."""
    surface = problem.surface
    # Node values (the spline's unknowns are control points), in x's charts.
    out = problem.discretisation.values_at_nodes(objective.nodes(x), problem.length)
    charted = _atlas.chart_values(problem, out)
    moved = jnp.any(surface.decode(out[:, 0])[0] != surface.decode(charted[:, 0])[0])
    return charted, moved


def report(problem, start_unresolved, result, options: SolveOptions, check_charts: bool = False):
    """Stage 3: certificate, one status classification and the fields, as a dict of arrays.
    `start_unresolved` (a bool, traced) says the solve began from the solver's own start
    and the nodes did not resolve it (`problem_and_start`): that then explains a failure.
    `check_charts` (static): on a surface with an atlas, test whether the result's charts
    are the rule's (`rechart`), for results of one pass (the batched sweep engines);
    `minimise` has tested its own last pass."""
    objective = objective_at(problem, result.x, options)  # x0 is not converted twice
    disc = problem.discretisation
    nodes_out = objective.nodes(result.x)
    if options.twist_eliminated:
        rate = twist_rate(problem, nodes_out)
        phi = disc.integrate_rate(rate, problem.length, options.nodes)
        nodes_out = nodes_out.at[:, 2].set(phi)
    c, _ = constraint_values(problem, nodes_out)  # Lam^2 - 1, once for every test below
    if objective.constrained:
        violation = jnp.max(jnp.abs(c))
        multipliers = result.lam + objective.rho * c  # Objective.multiplier_update
    else:
        violation = jnp.asarray(0.0)
        multipliers = jnp.zeros(problem.kappa_first.shape)
    fields = node_fields(problem, nodes_out, multipliers, problem.kappa_nodes, problem.tau_nodes)
    degenerate = fields.pop("degenerate")
    energy_error = 0.5 * result.decrement_sq
    tolerance = options.rtol * (jnp.abs(fields["energy"]) + problem.energy_floor)
    minimum = result.positive_definite & (result.min_eigenvalue >= -PD_SHIFT)
    certified = minimum & (energy_error <= tolerance) & (violation <= options.ctol)
    status = jnp.where(degenerate, _status.DEGENERATE, result.status)
    status = jnp.where((status == _status.CONVERGED) & ~minimum, _status.SADDLE, status)
    status = jnp.where((status == _status.CONVERGED) & (violation > options.ctol), _status.CONSTRAINT, status)
    status = jnp.where((status == _status.CONVERGED) & ~certified, _status.TOLERANCE, status)
    if check_charts and problem.surface.atlas:
        status = stale_charts_status(status, rechart(problem, objective, result.x)[1])
    if problem.extensible:
        torn = jnp.max(c) > 0.99 * (CONVEX_STRETCH_SQ - 1.0)
        status = jnp.where(torn & (status != _status.NONFINITE) & (status != _status.DEGENERATE), _status.TORN, status)
    status = jnp.where((status != _status.CONVERGED) & start_unresolved, _status.UNRESOLVED_START, status)
    converged = (status == _status.CONVERGED) & certified
    fields = blank_meaningless(fields, status)  # NaN, not 1e56, where the nodes mean nothing (issue 16)
    if options.fields is not None:
        # Unrequested fields are not returned, so XLA does not compute them.
        fields = {k: (v if k not in NODE_FIELDS or k in options.fields else None) for k, v in fields.items()}
    return dict(
        fields,
        converged=converged,
        status=status,
        iterations=result.iterations,
        grad_norm=jnp.max(jnp.abs(result.grad)),
        energy_error_estimate=energy_error,
        min_eigenvalue=result.min_eigenvalue,
        constraint_violation=violation,
        multipliers=multipliers,
    )


def traced_stages(scene: Scene, init, options: SolveOptions):
    """The stages of `run_stages` composed in one traced program: (raw dict, MinimiseResult)."""
    if init is None:
        problem, x0, unresolved = problem_and_start(scene, options)
    else:
        problem, x0, unresolved = problem_of(scene, options), init.reshape(options.nodes, -1), jnp.asarray(False)
    result = minimise(problem, x0, options)
    return report(problem, unresolved, result, options), result


def solve_raw(scene: Scene, init, options: SolveOptions):
    """The three stages of `solve` in one traced program: a dict of arrays (vmappable,
    differentiable), for callers under jit or vmap."""
    return traced_stages(scene, init, options)[0]


_solve_compiled = _compilation.jit(solve_raw, static_argnames=("options",))
