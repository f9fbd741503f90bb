"""`python -m elasticurve`: the default scene, any built-in scene from options or a TOML file,
JSON output equal to ec.solve of the same scene, a sweep drawn to a PNG, a convergence study
equal to ec.convergence_study, and checks and --help that never import JAX.

In-process runs (`main(argv)`) reuse this process's compiled programs: the solves are the
default 64-node scene with other values (traced, no new compilation). The sweeps run in a
child process with tests/test_sweep.py's configuration (32 nodes, budget 12, passes of 6,
chunks of 4), whose program the persistent cache then holds.
"""

import inspect
import json
import math
import subprocess
import sys

import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _cli, _discretisation, surfaces


def _imported(stderr):
    """Module names in `python -X importtime` output."""
    names = []
    for line in stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.append(line.rsplit("|", 1)[1].strip())
    return names


def test_cli_runs_default_scene(tmp_path):
    out = tmp_path / "scene.png"
    # With the suite's cache (the default directory, or ELASTICURVE_CACHE_DIR): the child
    # loads the default scene's programs if test_solve.py compiled them first, else stores
    # them for it, instead of compiling them a second time.
    result = subprocess.run([sys.executable, "-m", "elasticurve", "--output", str(out)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "elasticurve default scene" in result.stdout
    assert "converged to a local minimum" in result.stdout
    assert "energy E/Sigma" in result.stdout and "stretch in" in result.stdout
    assert out.exists() and out.stat().st_size > 10_000


@pytest.mark.parametrize("argv, named", [
    (["--help"], None), (["sweep", "--help"], None), (["converge", "--help"], None),
    (["--nu", "0.7"], "--nu"), (["sweep", "--log-param", "gamma", "0", "0.3", "5"], "--log-param gamma"),
    (["converge", "--node-counts", "32", "16"], "--node-counts")],
    ids=["help", "sweep-help", "converge-help", "bad-nu", "bad-log-param", "bad-node-counts"])
def test_help_and_argument_errors_import_no_jax(argv, named):
    result = subprocess.run([sys.executable, "-X", "importtime", "-m", "elasticurve", *argv],
                            capture_output=True, text=True, timeout=60)
    imported = _imported(result.stderr)
    assert "elasticurve._cli" in imported, result.stderr[-2000:]
    assert not [m for m in imported if m == "jax" or m.startswith(("jax.", "jaxlib"))], "JAX was imported"
    if named is None:
        assert result.returncode == 0 and "usage: python -m elasticurve" in result.stdout
    else:
        assert result.returncode == 2 and named in result.stderr


def test_every_option_has_help_text():
    for parser in _cli.build_parsers():
        for action in parser._actions:
            assert action.help and action.help.strip(), f"{parser.prog}: {action.option_strings} has no help"


def test_the_clis_tables_match_the_library():
    # The CLI keeps surface parameters and node minimums in tables so that parsing needs no JAX.
    for name, params in _cli.SURFACES.items():
        signature = inspect.signature(getattr(surfaces, name)).parameters
        own = {k: p.default for k, p in signature.items() if k not in ("closed_form", "atlas")}
        assert own == params, name
    for name, least in _cli.MIN_NODES.items():
        assert _discretisation.get(name).min_nodes == least
    assert set(_cli.DISCRETISATIONS) == set(_discretisation.DISCRETISATIONS)


@pytest.mark.parametrize("argv, message", [
    (["--gamma", "-1"], "--gamma must be positive"),
    (["--nu", "0.6"], "--nu: the Poisson ratio"),
    (["--length", "nan"], "expected a finite number"),
    (["--surface", "sphere", "--tether", "0", "0"], "--tether: on the sphere u0"),
    (["--surface", "sphere", "--surface-param", "c=2"], "the sphere has no parameter 'c'"),
    (["--surface", "torus", "--surface-param", "r=3"], "the torus needs R > r"),
    (["--surface-param", "radius"], "expected KEY=VALUE"),
    (["--nodes", "3"], "--nodes: the fd2 discretisation needs at least 4 nodes"),
    (["--surface", "klein_bottle"], "invalid choice: 'klein_bottle'"),
    (["--method", "bfgs"], "invalid choice: 'bfgs'"),
    (["sweep"], "give one or two swept parameters"),
    (["sweep", "--param", "kappa", "0", "1", "3", "--param", "tau", "0", "1", "3", "--param", "nu", "0", "0.5", "2"],
     "give one or two swept parameters, got 3"),
    (["sweep", "--param", "rho", "0", "1", "3"], "cannot sweep 'rho'"),
    (["sweep", "--param", "nu", "0", "0.6", "3"], "--param nu: the Poisson ratio"),
    (["sweep", "--param", "kappa", "0", "1", "three"], "--param kappa: COUNT: expected a whole number"),
])
def test_bad_input_is_refused_naming_the_option(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        _cli.main(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def _json_run(argv, capsys):
    code = _cli.main([*argv, "--json", "--cache-dir", ""])
    return code, json.loads(capsys.readouterr().out)


def test_options_build_the_scene_and_json_equals_ec_solve(capsys):
    argv = ["--surface", "cylinder", "--surface-param", "radius=1.5", "--kappa", "0.9", "--tau", "0.2",
            "--length", "1.2", "--gamma", "0.08", "--nu", "0.3", "--tether", "0.1", "0.2", "--heading", "1.2"]
    code, out = _json_run(argv, capsys)
    scene = ec.Scene(surfaces.cylinder(radius=1.5), ec.ReferenceCurve(kappa=0.9, tau=0.2, length=1.2),
                     ec.Rod(gamma=0.08, nu=0.3), tether=(0.1, 0.2), heading=1.2)
    sol = ec.solve(scene, nodes=64)
    assert code == 0 and out["converged"] and out["status"] == int(sol.status) == 0
    assert out["message"] == sol.message
    assert out["energy"] == pytest.approx(float(sol.energy), rel=1e-12)
    assert out["iterations"] == int(sol.iterations)
    for name, value in sol.energy_parts.items():
        assert out["energy_parts"][name] == pytest.approx(float(value), rel=1e-9, abs=1e-30)
    for name in ("u", "v", "phi", "stretch", "axial_stress"):
        np.testing.assert_allclose(out["nodes"][name], np.asarray(getattr(sol, name)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["xyz"], np.asarray(sol.xyz), atol=1e-12)
    assert out["scene"]["surface_params"] == {"radius": 1.5} and out["scene"]["tether"] == [0.1, 0.2]
    assert out["time"] > 0 and len(out["nodes"]["u"]) == 64


def test_converge_prints_the_study_as_json_equal_to_ec_convergence_study(tmp_path, capsys):
    picture = tmp_path / "study.png"
    code, out = _json_run(["converge", "--node-counts", "16", "32", "64", "--output", str(picture)], capsys)
    study = ec.convergence_study(ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                                          ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0),
                                          heading=math.atan2(0.7, 0.4)), (16, 32, 64), progress=False)
    assert code == 0 and out["nodes"] == [16, 32, 64] and out["followed"] and out["converged"] == [True] * 3
    np.testing.assert_allclose(out["energy"], study.energy, rtol=1e-12)
    assert out["order"][:2] == [None, None] and out["order"][2] == pytest.approx(2.0, abs=0.02)
    assert out["curve_change"][0] is None and out["extrapolated"]
    assert out["extrapolated_energy"] == pytest.approx(study.extrapolated_energy, rel=1e-9)
    assert picture.stat().st_size > 1000


@pytest.mark.parametrize("argv, message", [
    (["converge", "--node-counts", "64"], "--node-counts: give at least two"),
    (["converge", "--node-counts", "5", "8", "--discretisation", "spline"], "spline needs at least 6"),
])
def test_converge_refuses_bad_node_counts(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        _cli.main(argv)
    assert stop.value.code == 2 and message in capsys.readouterr().err


def test_scene_file_with_command_line_overrides(tmp_path, capsys):
    path = tmp_path / "rod.toml"
    path.write_text('surface = "cylinder"\nkappa = 0.5\ntau = 0.4\ngamma = 0.12\ntether = [0.0, 0.3]\n'
                    'nodes = 64\nmethod = "newton"\n\n[surface_params]\nradius = 1.2\n')
    code, out = _json_run(["--scene", str(path), "--kappa", "0.8"], capsys)
    # The file's values, the option's kappa, and the default heading atan2(kappa, tau).
    scene = ec.Scene(surfaces.cylinder(radius=1.2), ec.ReferenceCurve(kappa=0.8, tau=0.4),
                     ec.Rod(gamma=0.12, nu=0.5), tether=(0.0, 0.3), heading=math.atan2(0.8, 0.4))
    sol = ec.solve(scene, nodes=64)
    assert code == 0
    assert out["scene"]["kappa"] == 0.8 and out["scene"]["gamma"] == 0.12
    assert out["scene"]["heading"] == pytest.approx(math.atan2(0.8, 0.4), abs=1e-15)
    assert out["energy"] == pytest.approx(float(sol.energy), rel=1e-12)
    np.testing.assert_allclose(out["nodes"]["u"], np.asarray(sol.u), atol=1e-12)


@pytest.mark.parametrize("text, message", [
    ("kapa = 0.7\n", "key 'kapa' is not a scene key"),
    ('kappa = "big"\n', "key 'kappa' must be a number"),
    ("tether = [0.1]\n", "key 'tether' must be two numbers"),
    ("nu = 0.9\n", "key 'nu': the Poisson ratio"),
    ('surface = "torus"\n[surface_params]\nR = 1.0\n', "the torus needs R > r"),
    ("kappa = \n", "is not valid TOML"),
])
def test_scene_file_errors_name_the_file_and_key(tmp_path, text, message, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SystemExit):
        _cli.main(["--scene", str(path)])
    err = capsys.readouterr().err
    assert message in err and "bad.toml" in err


SWEEP_OPTIONS = ["--nodes", "32", "--max-iterations", "12", "--pass-iterations", "6", "--chunk-size", "4",
                 "--heading", "1.0517"]  # tests/test_sweep.py's configuration (one program, in the disk cache)
# The sweeps run in a child process: compiled in this worker, the batched program would be
# reused by tests/test_sweep.py if it ran here next, and it counts its own compilation.
SWEEP_SCRIPT = """
import json, sys
from elasticurve._cli import main
codes = [main(json.loads(sys.argv[1])), main(json.loads(sys.argv[2]))]
print(json.dumps(codes))
"""


def test_sweeps_write_a_phase_diagram_and_a_line(tmp_path):
    phase, line = tmp_path / "phase.png", tmp_path / "line.png"
    two = ["sweep", "--param", "kappa", "0.1", "2.0", "3", "--param", "tau", "-1", "0.4", "2", *SWEEP_OPTIONS,
           "--output", str(phase), "--json"]
    one = ["sweep", "--log-param", "gamma", "0.02", "0.2", "3", "--color", "max_stretch", *SWEEP_OPTIONS,
           "--output", str(line)]
    result = subprocess.run([sys.executable, "-c", SWEEP_SCRIPT, json.dumps(two), json.dumps(one)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    first, *summary, codes = result.stdout.strip().splitlines()
    out, codes = json.loads(first), json.loads(codes)
    assert out["shape"] == [3, 2] and out["params"]["kappa"] == [0.1, 1.05, 2.0]
    assert out["params"]["tau"] == [-1.0, 0.4]
    # Each element equals ec.solve of its scene (the sweep's contract, README).
    for i, kappa in enumerate(out["params"]["kappa"]):
        for j, tau in enumerate(out["params"]["tau"]):
            scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=kappa, tau=tau), ec.Rod(gamma=0.1, nu=0.5),
                             tether=(0.0, 0.0), heading=1.0517)
            sol = ec.solve(scene, nodes=32, max_iterations=12, warn=False)
            assert out["status"][i][j] == int(sol.status) and out["iterations"][i][j] == int(sol.iterations)
            # Batched and single solves differ at rounding level, which an unfinished solve
            # (budget 12) carries along its path (tests/test_sweep.py's tolerances).
            rel = 1e-9 if bool(sol.converged) else 1e-6
            assert out["energy"][i][j] == pytest.approx(float(sol.energy), rel=rel, abs=1e-300)
    assert codes[0] == (0 if all(all(row) for row in out["converged"]) else 1)
    text = "\n".join(summary)
    assert "sweep over gamma" in text and "3 of 3 converged" in text and codes[1] == 0
    for png in (phase, line):
        assert png.exists() and png.stat().st_size > 10_000


def test_the_readmes_scene_file_reads(tmp_path):
    readme = (__import__("pathlib").Path(__file__).resolve().parent.parent / "README.md").read_text()
    block = readme.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "readme.toml"
    path.write_text("\n".join(line.strip() for line in block.splitlines()) + "\n")
    parser, *_ = _cli.build_parsers()
    config, origin = _cli.resolve_scene(parser.parse_args(["--scene", str(path), "--nodes", "48"]))
    assert config["surface"] == "torus" and config["surface_params"] == {"R": 3.0, "r": 1.0}
    assert config["tether"] == (0.0, 1.0) and config["nodes"] == 48 and origin["nodes"] == "option"
    assert origin["kappa"] == "file" and origin["gamma"] == "default"
