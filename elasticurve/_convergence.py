"""A convergence study: one scene solved at a rising sequence of node counts.

Each solve after the first starts from the previous node count's curve (`resample`), so
the whole study stays on the branch the coarsest solve found. Solving every node count
from its own start does not guarantee that: where the start is indefinite, Newton's path
through the indefinite region depends on the node count, and the torus rod of issue 15
lands on one minimum at 16-128 fd2 nodes and on another at 256-512.

From the energies E_k at node counts N_k the study reports the observed order of
convergence of each three successive solves, p from (E_{k-1} - E_{k-2}) / (E_k - E_{k-1})
= (h_{k-2}^p - h_{k-1}^p) / (h_{k-1}^p - h_k^p) with h the discretisation's spacing, a
Richardson estimate of the converged energy from the last two solves and that order, and
each solve's distance from it. Shapes: every per-solve array has one entry per node count.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from itertools import pairwise

import jax
import numpy as np

from . import _checks
from . import _discretisation as disc_mod
from ._solve import check_initial_nodes, solve

# Observed orders are searched in this range; a ratio outside it has no order in it.
ORDER_RANGE = (0.05, 30.0)
# A refinement that moves the curve (and the energy) this many times as far as the next one
# does is out of their trend (on one branch a doubling shrinks the move 4 to 16-fold).
JUMP_RATIO = 30.0


@dataclasses.dataclass(frozen=True)
class ConvergenceStudy:
    """The solves of a convergence study and what they say about the discretisation error.

    nodes, energy, status, converged, iterations, time (s solving), compile_time (s):
        one entry per node count, from each `Solution`.
    curve_change: the largest distance in space between each curve and the previous node
        count's (that curve interpolated linearly in reference arc length to this one's
        nodes), NaN for the first. It shrinks with the discretisation error plus the
        interpolation's O(h^2). Where it and the energy's change both grow, or both tower
        JUMP_RATIO times over the next, a solve changed branch (a note and a warning, and
        no order across it).
    order: observed order of convergence from the solves k-2, k-1, k; NaN where it is not
        defined (see `notes`).
    extrapolated_energy: Richardson's estimate of the converged energy from the last two
        solves and the last observed order; the finest energy when there is no order to use
        (Chebyshev converges spectrally, not at an order: its finest energy is the estimate).
    estimated_error: |energy - extrapolated_energy| per node count.
    notes: why an order or the extrapolation is missing, and solves that did not converge.
    """

    nodes: np.ndarray
    energy: np.ndarray
    status: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    time: np.ndarray
    compile_time: np.ndarray
    curve_change: np.ndarray
    order: np.ndarray
    extrapolated_energy: float
    extrapolated: bool
    estimated_error: np.ndarray
    solutions: tuple
    discretisation: str
    followed: bool
    notes: tuple

    def summary(self) -> str:
        start = "each from the last one's curve" if self.followed else "each from its own start"
        lines = [f"convergence study, {self.discretisation}, {len(self.nodes)} node counts, {start}",
                 "   nodes  energy E/Sigma        status  iterations  solving (ms)  curve change  order  "
                 "estimated error"]
        for k, n in enumerate(self.nodes):
            change = "" if math.isnan(self.curve_change[k]) else f"{self.curve_change[k]:.2e}"
            order = "" if math.isnan(self.order[k]) else f"{self.order[k]:.2f}"
            lines.append(f"  {int(n):6d}  {self.energy[k]:.12e}  {int(self.status[k]):6d}  "
                         f"{int(self.iterations[k]):10d}  {1e3 * self.time[k]:12.1f}  {change:>12s}  "
                         f"{order:>5s}  {self.estimated_error[k]:.2e}")
        how = "Richardson, last two solves" if self.extrapolated else "the finest solve, not extrapolated"
        lines.append(f"converged energy estimate: {self.extrapolated_energy:.12e} ({how})")
        lines += [f"note: {note}" for note in self.notes]
        return "\n".join(lines)

    def plot(self, ax=None, path=None):
        """Estimated error against node count, log-log, with the observed order's slope
        beside the last point. Returns the axes; saves the figure to `path` if given."""
        from .plot import _pyplot

        plt = _pyplot()
        if ax is None:
            _, ax = plt.subplots(figsize=(5.0, 3.6))
        # The finest solve's estimated error is 0 when it is its own estimate: not drawn.
        shown = self.estimated_error > 0
        ax.loglog(self.nodes[shown], self.estimated_error[shown], "o-", color="C0",
                  label=f"{self.discretisation}: |E - E_est|")
        failed = ~self.converged & shown
        if np.any(failed):
            ax.loglog(self.nodes[failed], self.estimated_error[failed], "x", color="C3", markersize=9,
                      label="not converged")
        finite = np.isfinite(self.order)
        if np.any(finite) and np.count_nonzero(shown) >= 2:
            p = float(self.order[finite][-1])
            n0, e0 = self.nodes[shown][0], self.estimated_error[shown][0]
            n1 = self.nodes[shown][-1]
            ax.loglog([n0, n1], [e0, e0 * (n1 / n0) ** -p], "--", color="0.5", label=f"slope -{p:.2f}")
        import matplotlib.ticker

        ax.set_xticks([int(n) for n in self.nodes], [str(int(n)) for n in self.nodes])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("nodes N")
        ax.set_ylabel("estimated energy error (E/Sigma)")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        if path is not None:
            ax.figure.savefig(path, dpi=120, bbox_inches="tight")
        return ax


def check_node_counts(nodes, minimum):
    """A strictly increasing sequence of at least two node counts, each >= minimum."""
    if isinstance(nodes, (int, np.integer)) or not hasattr(nodes, "__len__"):
        raise ValueError(f"nodes must be a sequence of at least two node counts, got {nodes!r}.")
    counts = [_checks.node_count("nodes", n, minimum) for n in nodes]
    if len(counts) < 2:
        raise ValueError(f"nodes must hold at least two node counts, got {list(nodes)!r}.")
    if any(b <= a for a, b in pairwise(counts)):
        raise ValueError(f"nodes must increase strictly, got {counts!r}.")
    return counts


def spacing(discretisation, n):
    """The discretisation's mesh size on a rod of unit length: fd2's node spacing, the
    spline's knot interval (N - 3 intervals), and 1/N for Chebyshev."""
    if isinstance(discretisation, disc_mod.FiniteDifference):
        return 1.0 / (n - 1)
    if isinstance(discretisation, disc_mod.Spline):
        return 1.0 / (n - 3)
    return 1.0 / n


def observed_order(h, energy):
    """The order p of E(h) = E* + C h^p through three energies at decreasing spacings h,
    or (nan, reason). The differences must have one sign and shrink."""
    d1, d2 = energy[1] - energy[0], energy[2] - energy[1]
    if d2 == 0.0 or d1 == 0.0:
        return math.nan, "two successive energies are equal (the solver's floor)"
    ratio = d1 / d2
    if ratio <= 1.0:
        return math.nan, "the energy differences do not shrink (not yet asymptotic, at the floor, or a branch change)"

    def model_ratio(p):
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p)

    low, high = ORDER_RANGE
    if not model_ratio(low) <= ratio <= model_ratio(high):
        return math.nan, f"the energy differences' ratio {ratio:.3g} implies no order in {ORDER_RANGE}"
    for _ in range(200):  # the model's ratio grows with p: bisection
        middle = 0.5 * (low + high)
        if model_ratio(middle) < ratio:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high), None


def _out_of_trend(moves, k):
    """Whether refinement k's move (moves[k], from node count k-1 to k) breaks the trend:
    on one branch each refinement moves less than the one before, by a factor of about
    4 (h^2) to 16 (h^4) per doubling, so a larger move than the one before, or one
    JUMP_RATIO times the next, is out of it."""
    grew = k >= 2 and moves[k] > moves[k - 1]
    towers = k + 1 < len(moves) and moves[k] > JUMP_RATIO * moves[k + 1]
    return bool(grew or towers)


def _curve_change(previous, solution):
    """Largest 3D distance between `solution`'s nodes and `previous`'s curve, the latter
    interpolated linearly in reference arc length (NaN when `fields=` left xyz out)."""
    if previous.xyz is None or solution.xyz is None:
        return math.nan
    s_old, s_new = np.asarray(previous.s), np.asarray(solution.s)
    old, new = np.asarray(previous.xyz), np.asarray(solution.xyz)
    carried = np.stack([np.interp(s_new, s_old, old[:, axis]) for axis in range(3)], axis=1)
    return float(np.max(np.linalg.norm(new - carried, axis=1)))


def convergence_study(scene, nodes=(16, 32, 64, 128, 256), solver="newton", *,
                      discretisation=disc_mod.DEFAULT_DISCRETISATION, follow: bool = True, init=None,
                      progress: bool = True, warn: bool = True, **solver_options) -> ConvergenceStudy:
    """Solve `scene` at each node count of `nodes` (increasing) and estimate the
    discretisation error.

    Args:
        scene: what to solve.
        nodes: the node counts, strictly increasing (at least two; three for an order).
        solver, discretisation, **solver_options: as for `ec.solve`, the same at every
            node count.
        follow: start each solve after the first from the previous solve's curve, so the
            study stays on one branch (default); False solves each node count from its own
            start, as separate `ec.solve` calls would.
        init: starting nodes (nodes[0], 3) of the first solve, as `ec.solve`'s `init`: the
            branch the study follows (default: the first solve's own start). With
            follow=False only the first solve starts from it.
        Other keywords (start=, fields=, ...) go to every `ec.solve`.
        progress: show a progress bar over the node counts.
        warn: emit a RuntimeWarning when a solve did not converge or the study changed
            branch.
    """
    from tqdm import tqdm  # as the sweep's bar, imported where it is used

    if not all(_checks.is_concrete(leaf) for leaf in jax.tree_util.tree_leaves((scene, init))):
        raise ValueError("convergence_study runs one concrete solve per node count and compares them in "
                         "Python: call it outside jit, vmap and grad (differentiate ec.equilibrium_energy "
                         "at one node count instead).")
    disc = disc_mod.as_discretisation(discretisation)
    counts = check_node_counts(nodes, disc.min_nodes)
    first_init = check_initial_nodes(init, counts[0])
    solutions = []
    with tqdm(counts, disable=not progress, unit="solve", desc="convergence study") as bar:
        for n in bar:
            bar.set_postfix_str(f"N={n}")
            if not solutions:
                init_nodes = first_init
            else:
                init_nodes = disc_mod.resample(solutions[-1], n, disc.name) if follow else None
            solutions.append(solve(scene, n, solver, discretisation=disc, init=init_nodes, warn=False,
                                   **solver_options))
    return study_of(solutions, disc, follow, warn)


def study_of(solutions, disc, follow, warn=False) -> ConvergenceStudy:
    """The study's result from its solves (in increasing node count)."""
    counts = np.array([int(np.asarray(sol.u).shape[-1]) for sol in solutions])
    energy = np.array([float(sol.energy) for sol in solutions])
    converged = np.array([bool(sol.converged) for sol in solutions])
    notes = []
    if not np.all(converged):
        failed = [int(n) for n in counts[~converged]]
        notes.append(f"the solves at {failed} nodes did not converge; orders and the estimate use the others")
        if warn:
            message = solutions[int(np.argmin(converged))].message
            warnings.warn(f"elasticurve.convergence_study: the solves at {failed} nodes did not converge "
                          f"(first: {message})", RuntimeWarning, stacklevel=3)
    change = np.array([math.nan] + [_curve_change(a, b) for a, b in pairwise(solutions)])
    jumps = []
    moves = np.abs(np.diff(energy, prepend=math.nan))  # |E_k - E_{k-1}|, NaN for the first
    for k in range(1, len(change)):
        # A change of branch moves the curve and the energy out of their trends at once.
        # Either alone is no jump: on a sphere or a plane a curve may turn along a symmetry
        # between node counts at the same energy, and energy differences at the solver's
        # floor are noise.
        if _out_of_trend(change, k) and _out_of_trend(moves, k):
            jumps.append(k)
            notes.append(f"from {counts[k - 1]} to {counts[k]} nodes the curve moved {change[k]:.2e} and the "
                         f"energy {moves[k]:.2e}, both out of the trend of the other refinements: a change "
                         f"of branch?")
            if warn:
                warnings.warn(f"elasticurve.convergence_study: {notes[-1]}", RuntimeWarning, stacklevel=3)
    h = np.array([spacing(disc, n) for n in counts])
    order = np.full(len(counts), math.nan)
    good = np.flatnonzero(converged)
    algebraic = not isinstance(disc, disc_mod.Chebyshev)
    reasons = set()
    for a, b, c in zip(good, good[1:], good[2:], strict=False):  # successive triples
        if not algebraic:
            continue
        if any(a < k <= c for k in jumps):  # energies of two branches have no order
            reasons.add(f"no order at {counts[c]} nodes: its solves span a change of branch")
            continue
        order[c], reason = observed_order(h[[a, b, c]], energy[[a, b, c]])
        if reason is not None:
            reasons.add(f"no order at {counts[c]} nodes: {reason}")
    notes += sorted(reasons)
    if not algebraic:
        notes.append("chebyshev converges spectrally, not at an order: no orders, and the finest "
                     "converged energy is the estimate")
    extrapolated = False
    estimate = energy[good[-1]] if len(good) else math.nan
    # Only the last three converged solves' own order extrapolates: an order from further
    # back says nothing across a change of branch or the solver's floor.
    if algebraic and len(good) >= 3 and np.isfinite(order[good[-1]]):
        p, (b, c) = float(order[good[-1]]), good[-2:]
        estimate = energy[c] + (energy[c] - energy[b]) / ((h[b] / h[c]) ** p - 1.0)
        extrapolated = True
    elif algebraic and len(good):
        notes.append("no observed order from the last three converged solves: the estimate is the finest "
                     "converged energy, not extrapolated")
    if not len(good):
        notes.append("no solve converged: there is no estimate")
    return ConvergenceStudy(
        nodes=counts, energy=energy, status=np.array([int(sol.status) for sol in solutions]),
        converged=converged, iterations=np.array([int(sol.iterations) for sol in solutions]),
        time=np.array([float(sol.time) for sol in solutions]),
        compile_time=np.array([float(sol.compile_time) for sol in solutions]),
        curve_change=change, order=order, extrapolated_energy=float(estimate), extrapolated=extrapolated,
        estimated_error=np.abs(energy - estimate), solutions=tuple(solutions), discretisation=disc.name,
        followed=follow, notes=tuple(notes))
