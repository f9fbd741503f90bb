"""Convergence studies (`ec.convergence_study`): orders, the Richardson estimate, one branch."""

import math
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _convergence, _programs, surfaces


def incompatible_helix():
    # test_discretisation's order scene: the same programs at 16-128 nodes.
    return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4, length=1.0),
                    ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=math.atan2(0.7, 0.4))


@pytest.fixture(scope="module")
def fd2_study():
    return ec.convergence_study(incompatible_helix(), (16, 32, 64, 128), progress=False)


def test_fd2_study_observes_order_two_and_extrapolates_towards_chebyshev(fd2_study):
    study = fd2_study
    reference = float(ec.solve(incompatible_helix(), nodes=24, discretisation="chebyshev").energy)
    assert np.all(study.converged) and study.followed and study.extrapolated
    assert np.isnan(study.order[:2]).all()
    assert np.all(np.abs(study.order[2:] - 2.0) < 0.05), study.order
    # Richardson removes the h^2 term: far closer to the spectral value than the finest solve.
    finest_error = abs(study.energy[-1] - reference)
    assert abs(study.extrapolated_energy - reference) < 1e-2 * finest_error, (study.extrapolated_energy, reference)
    assert study.estimated_error[-1] == pytest.approx(finest_error, rel=0.05)
    # The curves settle: each refinement moves the curve less (about fourfold, plus the
    # linear interpolation's own O(h^2)).
    assert np.all(np.diff(study.curve_change[1:]) < 0), study.curve_change
    assert not study.notes


def test_study_summary_and_plot(fd2_study, tmp_path):
    text = fd2_study.summary()
    assert "Richardson" in text and "     128" in text and "each from the last one's curve" in text
    path = tmp_path / "study.png"
    ax = fd2_study.plot(path=path)
    assert path.stat().st_size > 0 and len(ax.get_lines()) == 2  # the errors and the slope


def test_observed_order_of_an_exact_power_law():
    h = np.array([1 / 15, 1 / 31, 1 / 63])
    order, reason = _convergence.observed_order(h, 1.0 + 3.0 * h**2.5)
    assert reason is None and order == pytest.approx(2.5, abs=1e-9)
    order, reason = _convergence.observed_order(h, np.array([1.0, 2.0, 4.0]))  # growing differences
    assert math.isnan(order) and "do not shrink" in reason
    order, reason = _convergence.observed_order(h, np.array([1.0, 2.0, 2.0]))
    assert math.isnan(order) and "equal" in reason


def _synthetic_solutions(energies, shapes):
    """Solution-like records for `study_of`: rods along x, bent out of line by `shape * h^2`,
    so that on one branch each doubling moves the curve about fourfold less."""
    out = []
    for n, energy, shape in zip((16, 32, 64, 128), energies, shapes, strict=True):
        s = np.linspace(0.0, 1.0, n)
        h = 1.0 / (n - 1)
        xyz = np.stack([s, shape * h**2 * np.sin(np.pi * s), np.zeros(n)], axis=1)
        out.append(SimpleNamespace(u=np.zeros(n), s=s, xyz=xyz, energy=energy, converged=True, status=0,
                                   iterations=3, time=1e-3, compile_time=0.0, message="converged"))
    return out


def test_a_first_refinement_that_changes_branch_is_flagged():
    h = np.array([1 / 15, 1 / 31, 1 / 63, 1 / 127])
    energies = 1.0 + 2.0 * h**2
    one_branch = _convergence.study_of(_synthetic_solutions(energies, [1.0] * 4), ec.FiniteDifference(), False)
    assert not one_branch.notes and np.all(np.abs(one_branch.order[2:] - 2.0) < 1e-6)
    # The 16-node curve on another branch: a move 0.5 from it, then the h^2 trend.
    solutions = _synthetic_solutions(energies + np.array([0.3, 0, 0, 0]), [1.0] * 4)
    solutions[0].xyz[:, 1] += 0.5
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        jumped = _convergence.study_of(solutions, ec.FiniteDifference(), False, warn=True)
    assert any("change of branch" in note and "from 16 to 32" in note for note in jumped.notes)
    assert any("change of branch" in str(w.message) for w in caught)
    # No order through the jump; the last three (32, 64, 128) still give one.
    assert math.isnan(jumped.order[2]) and abs(jumped.order[3] - 2.0) < 1e-6 and jumped.extrapolated


@pytest.mark.parametrize("nodes, message", [
    (64, "sequence of at least two"),
    ([64], "at least two node counts"),
    ([32, 16], "increase strictly"),
    ([16, 16], "increase strictly"),
    ([3, 8], "at least 4"),
    ([16, 32.0], "must be an integer"),
])
def test_bad_node_counts_are_refused_before_compiling(nodes, message):
    before = _programs.compiled_count()
    with pytest.raises(ValueError, match=message) as caught:
        ec.convergence_study(incompatible_helix(), nodes, progress=False)
    assert "nodes" in str(caught.value)
    assert _programs.compiled_count() == before


def test_init_starts_the_first_solve_and_is_checked_before_compiling(fd2_study):
    first = fd2_study.solutions[0]
    again = ec.convergence_study(incompatible_helix(), (16, 32), init=np.asarray(first.nodes), progress=False)
    assert again.energy[0] == pytest.approx(fd2_study.energy[0], rel=1e-12)
    assert again.energy[1] == pytest.approx(fd2_study.energy[1], rel=1e-12)
    before = _programs.compiled_count()
    with pytest.raises(ValueError, match=r"init must have shape \(nodes, 3\) = \(16, 3\)"):
        ec.convergence_study(incompatible_helix(), (16, 32), init=np.zeros((32, 3)), progress=False)
    assert _programs.compiled_count() == before


def test_a_study_under_jit_is_refused_with_a_reason():
    import jax

    def study_energy(kappa):
        scene = incompatible_helix()
        scene = scene.replace(reference=ec.ReferenceCurve(kappa=kappa, tau=0.4, length=1.0))
        return ec.convergence_study(scene, (16, 32), progress=False).extrapolated_energy

    with pytest.raises(ValueError, match="outside jit, vmap and grad"):
        jax.jit(study_energy)(0.7)


def test_a_study_whose_solves_stop_short_says_so():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        study = ec.convergence_study(incompatible_helix(), (16, 32), progress=False, max_iterations=1)
    assert not np.any(study.converged) and np.all(study.status == 1)
    assert any("did not converge" in str(w.message) for w in caught if issubclass(w.category, RuntimeWarning))
    assert any("did not converge" in note for note in study.notes)
    assert any("no solve converged" in note for note in study.notes) and math.isnan(study.extrapolated_energy)


@pytest.mark.slow
def test_a_followed_study_stays_on_one_branch_on_the_torus():
    # Issue 15's torus rod: from its own start fd2 lands on one minimum at 16-128 nodes and
    # on another at 256; followed, every node count stays on the first.
    scene = ec.Scene(surfaces.torus(), ec.ReferenceCurve(kappa=1.5, tau=0.2, length=3.0),
                     ec.Rod(gamma=0.05, nu=0.3), heading=math.pi / 4)
    nodes = (32, 64, 128, 256)
    followed = ec.convergence_study(scene, nodes, progress=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        own = ec.convergence_study(scene, nodes, follow=False, progress=False)
    assert np.all(followed.converged) and np.all(own.converged)
    assert np.all(np.abs(followed.order[2:] - 2.0) < 0.05) and not followed.notes
    assert followed.energy[-1] == pytest.approx(followed.energy[-2], rel=1e-3)
    # From its own start the 256-node solve is on the other branch: flagged, not extrapolated.
    assert own.energy[-1] > 1.2 * own.energy[-2] and own.curve_change[-1] > 100 * own.curve_change[-2]
    assert not own.extrapolated and any("change of branch" in note for note in own.notes)
    assert any("change of branch" in str(w.message) for w in caught)
    # Started on the other branch (the 256-node solve carried to 32 nodes), the study stays there.
    other = ec.convergence_study(scene, nodes, init=ec.resample(own.solutions[-1], 32), progress=False)
    assert np.all(other.converged) and np.all(other.energy > 1.2 * followed.energy)
    assert np.all(np.abs(other.order[2:] - 2.0) < 0.1) and not other.notes
