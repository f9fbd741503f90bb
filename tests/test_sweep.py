"""Parameter sweeps: batched results equal a loop over ec.solve, one compilation, failures
stay per element, checks before batching, progress, plots, and CPU devices in a subprocess.

Every sweep here uses the cylinder at 32 nodes with max_iterations=12, pass_iterations=6 and
chunk_size=4. The default engine runs ec.solve's own programs (one set for every sweep and
solve here); the batched engine's sweeps, at pass caps 1, 3 and "auto", have elements that
run over several calls, and the ones needing more than 12 iterations fail.
"""

import json
import math
import os
import subprocess
import sys
import textwrap
import warnings

import equinox as eqx
import matplotlib.pyplot as plt
import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _programs, plot, surfaces
from elasticurve._sweep import _snake_order
from elasticurve._sweep_pool import default_workers

NODES, BUDGET, PASS, CHUNK = 32, 12, 6, 4
HEADING = 1.0517
KAPPAS, TAUS = [0.1, 0.7, 2.0], [-1.0, 0.4]


def template(**rod):
    return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                    ec.Rod(**({"gamma": 0.1, "nu": 0.5} | rod)), tether=(0.0, 0.0), heading=HEADING)


def run(params, **kwargs):
    options = dict(nodes=NODES, max_iterations=BUDGET, pass_iterations=PASS, chunk_size=CHUNK, progress=False,
                   warn=False)
    return ec.sweep(template(), params, **(options | kwargs))


def loop_solve(scene, init=None):
    return ec.solve(scene, nodes=NODES, max_iterations=BUDGET, init=init, warn=False)


# The sharded sweep runs in a separate process (XLA reads the device count at start-up);
# it starts when this module does, so that it compiles while the other tests run.
SHARDED_SCRIPT = textwrap.dedent(f"""
    import json, elasticurve as ec
    ec.use_fast_compilation()
    import jax
    jax.config.update("jax_enable_x64", True)
    scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                     ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading={HEADING})
    r = ec.sweep(scene, {{"kappa": [0.1, 0.7, 2.0], "tau": [0.4, 0.4, -1.0]}}, mode="zip",
                 nodes={NODES}, max_iterations={BUDGET}, pass_iterations={PASS}, chunk_size={CHUNK},
                 progress=False, warn=False)
    print(json.dumps(dict(devices=r.devices, count=jax.device_count(), energy=r.energy.tolist(),
                          iterations=r.iterations.tolist())))
""")


@pytest.fixture(scope="module", autouse=True)
def sharded_process():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, JAX_ENABLE_X64="1", XLA_FLAGS=flags.strip())
    process = subprocess.Popen([sys.executable, "-c", SHARDED_SCRIPT], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    yield process
    if process.returncode is None:  # the test did not collect it
        process.kill()
        process.communicate()


@pytest.fixture(scope="module")
def grid():
    cache_before = _programs.compiled_count()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = ec.sweep(template(), {"kappa": KAPPAS, "tau": TAUS}, nodes=NODES, max_iterations=BUDGET,
                          pass_iterations=PASS, chunk_size=CHUNK, progress=False)
    return result, caught, _programs.compiled_count() - cache_before


@pytest.fixture(scope="module")
def loop(grid):
    result, _, _ = grid
    solutions = {}
    for i, j in np.ndindex(result.shape):
        scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=KAPPAS[i], tau=TAUS[j]),
                         ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=HEADING)
        solutions[i, j] = loop_solve(scene)
    return solutions


def assert_matches(result, index, sol):
    assert int(result.status[index]) == int(sol.status), index
    assert int(result.iterations[index]) == int(sol.iterations), index
    assert bool(result.converged[index]) == bool(sol.converged), index
    if not np.isfinite(float(sol.energy)):
        assert not np.isfinite(result.energy[index])
        return
    # Batched and single solves differ at rounding level (batched LAPACK calls), which a
    # converged solve forgets and an unfinished one carries along its path: the grid's
    # unfinished kappa 0.1, tau -1 rod, solved alone under four sets of XLA options, ends
    # its 12 iterations at energies up to 5e-7 apart (relative), and the batched one 1.5e-6
    # from one of them.
    rel, atol = (1e-9, 1e-7) if bool(sol.converged) else (1e-5, 1e-4)
    assert result.energy[index] == pytest.approx(float(sol.energy), rel=rel, abs=1e-300)
    # The parts are not stationary at the minimum, only their sum is: a node difference
    # dx moves them at first order, so they agree to sqrt(tolerance) ~ 1e-6, not 1e-9.
    parts_rel = 1e-5 if bool(sol.converged) else 1e-4
    for part, value in sol.energy_parts.items():
        floor = 1e-14 * float(sol.energy)
        assert result.energy_parts[part][index] == pytest.approx(float(value), rel=parts_rel, abs=floor)
    np.testing.assert_allclose(result.nodes_at(index), np.asarray(sol.nodes), atol=atol)


def test_grid_result_shapes_and_params_echo(grid):
    result, _, _ = grid
    assert result.shape == (3, 2) and result.names == ("kappa", "tau") and result.mode == "grid"
    for name in ("energy", "converged", "iterations", "status", "max_stretch"):
        assert getattr(result, name).shape == (3, 2), name
    assert set(result.energy_parts) == {"stretch", "bend_g", "bend_n", "twist"}
    np.testing.assert_array_equal(result.params["kappa"], KAPPAS)
    np.testing.assert_array_equal(result.params["tau"], TAUS)
    np.testing.assert_array_equal(result.value("kappa")[:, 1], KAPPAS)
    assert result.fields["u"].shape == (3, 2, NODES)
    assert result.iterations.dtype.kind == "i" and result.converged.dtype == bool


def test_grid_equals_python_loop_over_solve(grid, loop):
    result, _, _ = grid
    for index, sol in loop.items():
        assert_matches(result, index, sol)
        # The default engine runs ec.solve's own programs: equal bit for bit.
        assert result.energy[index] == float(sol.energy), index
        np.testing.assert_array_equal(result.nodes_at(index), np.asarray(sol.nodes))
    # The scene mix is what the test is for: one-call, two-call and failed elements.
    its = result.iterations
    assert np.any(its <= PASS) and np.any((its > PASS) & result.converged) and np.any(~result.converged)


def test_failed_elements_keep_their_status_and_the_sweep_goes_on(grid):
    result, caught, _ = grid
    failed = ~result.converged
    assert np.all(result.status[failed] == 1) and np.all(result.iterations[failed] == BUDGET)
    assert np.all(result.status[~failed] == 0)
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and f"{int(failed.sum())} of 6 elements did not converge" in messages[0]


def test_one_compilation_for_the_whole_sweep(grid):
    result, _, new_entries = grid
    # Six elements on four slots: the last calls are padded, not recompiled. At most three
    # programs (start, advance, finish): those an earlier test of this process has not.
    assert result.compilations == new_entries <= 3 and result.calls >= 2
    assert result.workers == default_workers() and 0 < result.efficiency <= 1 and result.cpu_time > 0
    before = _programs.compiled_count()
    again = run({"kappa": [0.5, 0.6, 0.8, 0.9, 1.1], "tau": [0.1] * 5}, mode="zip")
    assert again.compilations == 0 and _programs.compiled_count() == before
    assert again.shape == (5,) and np.all(again.converged)
    # ... and they are ec.solve's programs: a solve of the same structure compiles nothing.
    loop_solve(template())
    assert _programs.compiled_count() == before


def test_zipped_sweep_of_every_kind_of_value_equals_solve(grid):
    values = dict(kappa=[0.7, 0.9, 1.0e160], tau=[0.4, 0.0, 0.2], gamma=[0.1, 0.05, 0.1],
                  nu=[0.5, 0.3, 0.0], tether=[[0.0, 0.0], [0.3, 1.0], [0.0, 0.0]],
                  radius=[1.0, 1.5, 1.0], length=[1.0, 1.2, 1.0])
    heading = {"heading": lambda p: np.arctan2(p["kappa"], np.maximum(p["tau"], 0.1))}  # computed
    result = run(values | heading, mode="zip")
    assert result.compilations == 0  # the same program as the grid's: every leaf is batched
    assert result.shape == (3,) and result.params["tether"].shape == (3, 2)
    assert int(result.status[2]) > 0 and not result.converged[2]  # E overflows: a status, no exception
    for i in range(3):
        heading = math.atan2(values["kappa"][i], max(values["tau"][i], 0.1))
        assert result.params["heading"][i] == pytest.approx(heading)
        scene = ec.Scene(surfaces.cylinder(radius=values["radius"][i]),
                         ec.ReferenceCurve(kappa=values["kappa"][i], tau=values["tau"][i],
                                           length=values["length"][i]),
                         ec.Rod(gamma=values["gamma"][i], nu=values["nu"][i]),
                         tether=values["tether"][i], heading=heading)
        assert_matches(result, i, loop_solve(scene))


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
@pytest.mark.parametrize("engine", ["solves", "batched"])
def test_warm_start_continues_from_the_neighbour(grid, engine):
    taus = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
    result = run({"tau": taus}, warm_start=True, engine=engine)  # four lanes of two neighbours each
    previous = None
    for j, tau in enumerate(taus):
        scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=tau),
                         ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=HEADING)
        sol = loop_solve(scene, init=previous if j % 2 else None)
        assert_matches(result, j, sol)
        previous = np.asarray(sol.nodes)
    warm, cold = result.iterations[1::2], result.iterations[0::2]
    assert np.all(warm <= cold) and warm.sum() < cold.sum()


def test_snake_order_visits_neighbours():
    order = _snake_order((3, 4, 2))
    index = np.stack(np.unravel_index(order, (3, 4, 2)), axis=1)
    assert sorted(order) == list(range(24))
    assert np.all(np.abs(np.diff(index, axis=0)).sum(axis=1) == 1)


def test_fields_and_init(grid):
    result, _, _ = grid
    start = result.fields  # the grid's solutions as starting nodes: converged ones stop at once
    init = np.stack([start[k] for k in ("u", "v", "phi")], axis=-1)
    again = run({"kappa": KAPPAS, "tau": TAUS}, init=init, fields=("xyz", "stretch"))
    assert again.fields["xyz"].shape == (3, 2, NODES, 3) and again.fields["stretch"].shape == (3, 2, NODES)
    assert np.all(again.iterations[result.converged] <= 1)
    np.testing.assert_allclose(again.energy[result.converged], result.energy[result.converged], rtol=1e-10)
    np.testing.assert_allclose(again.max_stretch, again.fields["stretch"].max(axis=-1))


def test_progress_bar_with_eta(grid, capsys):
    run({"kappa": [0.7, 0.71], "tau": [0.4, 0.4]}, mode="zip", progress=True)
    err = capsys.readouterr().err
    assert "sweep" in err and "2/2" in err and "<" in err and "scene/s" in err


@pytest.mark.parametrize("params, kwargs, match", [
    ({"nu": [0.3, 0.7]}, {}, r"'nu' \(element 1\) must lie in \(-1.0, 0.5\], got .*0.7"),
    ({"gamma": [0.1, -0.2]}, {}, r"'gamma' \(element 1\) must be positive, got .*-0.2"),
    ({"kappa": [0.1, np.nan]}, {}, r"'kappa' \(element 1\) must be finite"),
    ({"kappa": [[0.1, 0.2]]}, {}, r"'kappa' must have shape \(m,\)"),
    ({"kappa": ["a"]}, {}, r"'kappa' must hold real numbers"),
    ({"curvature": [0.1]}, {}, r"unknown sweep parameter 'curvature'.*'radius'"),
    ({"h": [0.1]}, {}, r"cannot sweep 'h'.*aspect ratios"),
    ({"gamma": [0.1], "gamma_h": [0.1]}, {}, r"sweep 'gamma' or 'gamma_h', not both"),
    ({"kappa": [0.1, 0.2], "tau": [0.1]}, {"mode": "zip"}, r"one length"),
    ({"radius": [1.0, -1.0]}, {}, r"'radius' \(element 1\)|radius must be positive"),
    ({"kappa": [0.1], "heading": lambda p: np.ones(5)}, {}, r"callable for sweep parameter 'heading'"),
    ({"kappa": [0.1]}, {"mode": "outer"}, r"mode must be one of"),
    ({"kappa": [0.1]}, {"fields": ("velocity",)}, r"fields entry must be one of"),
])
def test_bad_sweeps_are_rejected_before_batching(params, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ec.sweep(template(), params, nodes=NODES, progress=False, **kwargs)


def test_tethers_are_checked_on_the_swept_surface():
    sphere = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.0), tether=(1.0, 0.0))
    with pytest.raises(ValueError, match=r"element 1: tether \(-0.1, 0.0\) lies outside the domain"):
        ec.sweep(sphere, {"u0": [0.5, -0.1]}, nodes=NODES, progress=False)
    with pytest.raises(ValueError, match=r"element 0: tether .* singular point"):
        ec.sweep(sphere, {"u0": [1e-14, 0.5]}, nodes=NODES, progress=False)
    with pytest.raises(ValueError, match=r"cannot sweep 'kappa'.*function of s"):
        ec.sweep(sphere.replace(reference=ec.ReferenceCurve(kappa=lambda s: 1.0 + s)), {"kappa": [1.0]},
                 nodes=NODES, progress=False)


def test_a_revolution_surface_sweeps_its_own_parameters_by_name():
    """A revolution surface's parameters belong to its radius function: they are swept by
    name (its constructor takes none of them, so it is not re-run per value), and the
    surface's internal chart entry is neither listed nor sweepable."""
    pear = surfaces.revolution(lambda c, e: 1.0 + e * c**2, {"e": 0.3})
    scene = ec.Scene(pear, ec.ReferenceCurve(kappa=0.7), tether=(1.0, 0.0))
    with pytest.raises(ValueError, match=r"surface parameters of 'revolution': \['e'\] "):
        ec.sweep(scene, {"radius": [1.0]}, nodes=NODES, progress=False)
    internal = next(key for key in pear.params if key != "e")
    with pytest.raises(ValueError, match=f"unknown sweep parameter '{internal}'"):
        ec.sweep(scene, {internal: [1.0]}, nodes=NODES, progress=False)
    # the per-element checks run on the swept values and name only the user's parameters
    with pytest.raises(ValueError, match=r"element 1: tether \(1e-14, 0.0\) is a singular point .* \{'e': 0.2\}"):
        ec.sweep(scene, {"e": [0.1, 0.2], "u0": [1.0, 1e-14]}, mode="zip", nodes=NODES, progress=False)


@pytest.mark.slow  # a revolution surface's own programs
def test_a_sweep_over_a_revolution_parameter_equals_solve():
    pear = surfaces.revolution(lambda c, e: 1.0 + e * c**2, {"e": 0.3})
    scene = ec.Scene(pear, ec.ReferenceCurve(kappa=0.7, tau=0.2), ec.Rod(gamma=0.1), tether=(1.0, 0.0), heading=0.6)
    values = np.array([0.1, 0.4])
    result = ec.sweep(scene, {"e": values}, nodes=16, progress=False)
    for i, e in enumerate(values):  # the same radius function: the sweep's own programs
        surface = eqx.tree_at(lambda s: s.params["e"], pear, np.float64(e))
        sol = ec.solve(scene.replace(surface=surface), nodes=16)
        assert bool(sol.converged) and bool(result.converged[i])
        assert float(result.energy[i]) == pytest.approx(float(sol.energy), rel=1e-10)


def test_phase_diagram_and_line_plot(grid, tmp_path):
    result, _, _ = grid
    for color in ("energy", "max_stretch", "status", "iterations"):
        ax = plot.phase_diagram(result, color=color)
        assert ax.get_xlabel() and ax.get_ylabel()
        assert len(ax.collections) >= 1
        ax.figure.savefig(tmp_path / f"phase_{color}.png")
        assert (tmp_path / f"phase_{color}.png").stat().st_size > 1000
        plt.close(ax.figure)
    fig, axes = plt.subplots(1, 2)
    assert plot.phase_diagram(result, x="tau", y="kappa", ax=axes[0], colorbar=False) is axes[0]
    line = run({"tau": [0.0, 0.2, 0.4]})
    assert plot.sweep_line(line, y="max_stretch", ax=axes[1]) is axes[1]
    assert len(axes[1].lines) == 1 and axes[1].get_xlabel() == "$\\bar\\tau$"
    with pytest.raises(ValueError, match="needs 2 swept"):
        plot.phase_diagram(line)
    plt.close(fig)


def test_sharded_sweep_over_two_cpu_devices(grid, sharded_process):
    out, err = sharded_process.communicate(timeout=300)
    assert sharded_process.returncode == 0, err[-2000:]
    report = json.loads(out.strip().splitlines()[-1])
    assert report["count"] == 2 and report["devices"] == 2
    result, _, _ = grid
    # Two devices use the banded solver where one uses the dense one: equal to rounding.
    index = [(0, 1), (1, 1), (2, 0)]
    np.testing.assert_allclose(report["energy"], [result.energy[i] for i in index], rtol=1e-9)
    assert report["iterations"] == [int(result.iterations[i]) for i in index]


@pytest.mark.parametrize("extensible, cap", [
    (True, 1), (True, "auto"), pytest.param(True, 3, marks=pytest.mark.slow),
    pytest.param(False, 1, marks=pytest.mark.slow), pytest.param(False, 3, marks=pytest.mark.slow),
    pytest.param(False, "auto", marks=pytest.mark.slow)])
def test_capped_passes_retrace_solve_from_torn_starts(extensible, cap):
    """The batched engine, capped at 1, 3 or "auto" (2) Newton iterations per call,
    continues each element exactly where the uninterrupted solve goes: the explicit state
    (multipliers, escape radius, failure count, ...) stays in its slot, and a pass that stops
    on its cap at nodes the report would call torn goes on.
    Starts: the converged rod with a jump in v of 0.029-0.038 at mid-length."""
    scene = template(extensible=extensible)
    base = np.asarray(loop_solve(scene).nodes)
    starts = []
    for jump in (0.029, 0.032, 0.035, 0.038):
        start = base.copy()
        start[NODES // 2:, 1] += jump
        starts.append(start)
    result = ec.sweep(scene, {"kappa": [0.7] * 4}, mode="zip", init=np.stack(starts), nodes=NODES,
                      max_iterations=BUDGET, pass_iterations=cap, chunk_size=CHUNK, progress=False, warn=False,
                      engine="batched")
    assert result.pass_iterations == (2 if cap == "auto" else cap)
    statuses = set()
    for k, start in enumerate(starts):
        sol = loop_solve(scene, init=start)
        assert_matches(result, (k,), sol)
        statuses.add(int(sol.status))
    assert int(result.iterations.max()) > result.pass_iterations  # some element ran over several calls
    assert statuses >= ({0, 1, 9} if extensible else {0})  # the mix the test is for


def test_pool_tail_advances_the_last_live_slots_in_a_small_batch(loop, monkeypatch):
    """Once a worker's elements are all in slots and at most chunk // TAIL_DIVISOR of them
    are live (2 of 4 here), it advances them with the tail's advance program, compiled on
    a thread of its own while the first sweep runs: the slots keep their states, and every
    element equals its solve."""
    from elasticurve import _sweep_pool

    monkeypatch.setattr(_sweep_pool, "TAIL_DIVISOR", 2)
    params = {"kappa": KAPPAS, "tau": TAUS}
    run(params, engine="batched", pass_iterations="auto")  # starts the tail's compilation
    for tail in list(_sweep_pool._TAILS.values()):
        assert tail.wait() is not None and tail.error is None
    tail_calls = []
    compile_programs = _sweep_pool.compile_programs

    class Counting:
        def __init__(self, tail):
            self.tail = tail

        def get(self):
            program = self.tail.get()
            return lambda *a: tail_calls.append(1) or program(*a)

    def counting(*args):
        (start, advance, finish, tail), traced, compiled = compile_programs(*args)
        return (start, advance, finish, Counting(tail)), traced, compiled

    monkeypatch.setattr(_sweep_pool, "compile_programs", counting)
    result = run(params, engine="batched", pass_iterations="auto")
    assert tail_calls and result.calls > len(tail_calls)
    for index, sol in loop.items():
        assert_matches(result, index, sol)


def test_auto_engine_pools_newton_sweeps_of_many_elements(monkeypatch):
    """engine="auto" on one device: the state pool from POOL_ELEMENTS elements on (lowered
    to 3 here, so the programs are the capped test's "auto" ones), and below it once this
    process holds the pool's programs; ec.solve's programs below it before that, and for
    warm starts; either way each element equals its solve."""
    from elasticurve import _sweep, _sweep_pool

    monkeypatch.setattr(_sweep, "POOL_ELEMENTS", 3)
    monkeypatch.setattr(_sweep_pool, "_READY", set())  # as if no pool had been compiled yet
    scene = template(extensible=True)
    start = np.array(loop_solve(scene).nodes)
    start[NODES // 2:, 1] += 0.032  # a few iterations from a torn start, as in the capped test
    sol = loop_solve(scene, init=start)
    for count, warm, engine in ((2, False, "solves"), (3, False, "batched"), (2, False, "batched"),
                                (3, True, "solves")):
        result = ec.sweep(scene, {"kappa": [0.7] * count}, mode="zip", init=np.stack([start] * count),
                          nodes=NODES, max_iterations=BUDGET, chunk_size=CHUNK, warm_start=warm,
                          progress=False, warn=False)
        assert result.engine == engine, (count, warm)
        assert_matches(result, (0,), sol)


def _torn_start(scene):
    """The converged rod with a jump in v of 0.032 at mid-length (a few iterations to go)."""
    start = np.array(loop_solve(scene).nodes)
    start[NODES // 2:, 1] += 0.032
    return start


@pytest.mark.parametrize("engine, warm_start", [
    ("batched", False), pytest.param("batched", True, marks=pytest.mark.slow)])
def test_new_tolerances_and_budgets_reuse_the_sweep_programs(engine, warm_start):
    """The state pool's advance and finish programs (and the refill engine's program, with
    warm starts) take the solver's rtol, ctol and budget as arguments: a sweep with other
    values compiles nothing, and each value acts as it does in ec.solve. (The steps per call
    are min(pass_iterations, budget), static: here 2 for every budget.)"""
    scene = template(extensible=True)
    start = _torn_start(scene)
    kappas = [0.7, 0.9]

    def swept(**limits):
        return ec.sweep(scene, {"kappa": kappas}, mode="zip", init=np.stack([start] * 2), nodes=NODES,
                        chunk_size=CHUNK, pass_iterations=2, warm_start=warm_start, engine=engine,
                        progress=False, warn=False, **({"max_iterations": BUDGET} | limits))

    swept()
    budget_stops = None
    for limits in ({"max_iterations": 2}, {"rtol": 1e-4, "ctol": 1e-6}):
        before = _programs.compiled_count()  # (the solves below compile solve's programs)
        result = swept(**limits)
        assert result.compilations == 0 and _programs.compiled_count() == before, limits
        for i, kappa in enumerate(kappas):
            element = ec.Scene(scene.surface, ec.ReferenceCurve(kappa=kappa, tau=0.4), scene.rod,
                               tether=scene.tether, heading=scene.heading)
            init = start if i == 0 or not warm_start else np.asarray(result.nodes_at((0,)))
            sol = ec.solve(element, nodes=NODES, init=init, warn=False, **({"max_iterations": BUDGET} | limits))
            assert_matches(result, (i,), sol)
        budget_stops = result if budget_stops is None else budget_stops
    # The budget acted: both elements need more than 2 iterations from this start, and after
    # 2 their nodes are still torn (which the report's status says before the budget).
    assert np.all(budget_stops.iterations == 2) and not np.any(budget_stops.converged)


# Slow: compile-bound (kept out of the default suite's 5 minutes; run with --runslow).
@pytest.mark.slow
def test_spline_sweep_equals_a_loop_of_solve():
    # The pool starts from node values and works on control points: the conversion must be
    # the one ec.solve makes.
    import math

    def scene(kappa):
        return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=kappa, tau=0.4), ec.Rod(gamma=0.1, nu=0.5),
                        heading=math.atan2(0.7, 0.4))

    kappas = np.linspace(0.5, 1.0, 4)
    result = ec.sweep(scene(0.7), {"kappa": kappas}, nodes=24, discretisation="spline", progress=False)
    loop = [ec.solve(scene(k), nodes=24, discretisation="spline") for k in kappas]
    np.testing.assert_allclose(np.asarray(result.energy), [float(s.energy) for s in loop], rtol=1e-12, atol=1e-20)
    assert np.asarray(result.iterations).tolist() == [int(s.iterations) for s in loop]
    np.testing.assert_allclose(np.asarray(result.fields["u"]), np.stack([s.u for s in loop]), atol=1e-10)


# Slow: L-BFGS programs are compile-bound (the batched ones ~45 s on a loaded machine).
@pytest.mark.slow
@pytest.mark.parametrize("engine, cap", [("solves", "auto"), ("batched", 1), ("batched", 3), ("batched", "auto")])
def test_lbfgs_sweep_with_any_pass_cap_equals_solve(engine, cap):
    """L-BFGS in the batched engine keeps its explicit state (anchor, factor, optax memory)
    per slot and advances it `cap` cycles per call; every element equals ec.solve."""
    kappas = [0.1, 0.7, 2.0]
    result = run({"kappa": kappas, "tau": [0.4] * 3}, mode="zip", method="lbfgs", max_iterations=None,
                 pass_iterations=cap, engine=engine)
    for i, kappa in enumerate(kappas):
        scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=kappa, tau=0.4), ec.Rod(gamma=0.1, nu=0.5),
                         tether=(0.0, 0.0), heading=HEADING)
        assert_matches(result, (i,), ec.solve(scene, nodes=NODES, method="lbfgs", warn=False))


def test_engine_is_checked():
    with pytest.raises(ValueError, match="engine must be one of"):
        run({"kappa": [0.7]}, engine="vmap")


def test_the_window_hessian_is_taken_for_fd2():
    # Objective.derivatives (single solves and the pool alike) assembles fd2's Hessian window by
    # window, on surfaces with charts too, each window in its centre node's chart
    # (tests/test_hessian.py checks it equals the coloured one); the spline and Chebyshev keep
    # their own.
    from elasticurve import _discretisation, _energy

    def windowed(scene, discretisation):
        return _energy.has_stencil_terms(_energy.make_problem(scene, NODES, _discretisation.get(discretisation)))

    sphere = ec.Scene(surfaces.sphere(), ec.ReferenceCurve(kappa=1.0, length=2.0), ec.Rod(gamma=0.1),
                      tether=(1.0, 0.0), heading=0.5)
    assert windowed(template(), "fd2")
    assert windowed(sphere, "fd2")
    assert not windowed(template(), "spline")
    assert not windowed(template(), "chebyshev")
