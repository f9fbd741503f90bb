"""The command line, `python -m elasticurve`: one scene solved, a sweep drawn, or a
convergence study over node counts.

    python -m elasticurve [scene options]               solve, print a summary, save a picture
    python -m elasticurve --scene rod.toml --json       the same scene from a file, numbers as JSON
    python -m elasticurve sweep --param kappa 0.3 1.3 10 --param tau 0 0.6 8 --output phase.png
    python -m elasticurve converge --node-counts 16 32 64 128 --discretisation spline

Parsing and checking import no JAX (nor the rest of the library): `--help` and bad input
answer at once, and every error names its option (or scene-file key) before anything is
compiled. Only then is the library imported, JAX switched to float64 and the persistent
compilation cache turned on (the CLI is an application; the library never changes JAX's
configuration by itself).

A scene is a flat set of keys, the same on the command line and in a TOML file (option
`--tether U V` is key `tether = [U, V]`, `--surface-param R=3` is `[surface_params]
R = 3`); options given on the command line override the file's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

# The built-in surfaces (elasticurve.surfaces) and their parameters with defaults. Kept
# here so that parsing needs no JAX; a test checks it against the constructors' signatures.
SURFACES = {
    "cylinder": {"radius": 1.0},
    "sphere": {"radius": 1.0},
    "plane": {},
    "catenoid": {"c": 1.0},
    "helicoid": {"c": 1.0},
    "hyperbolic_paraboloid": {"c": 1.0},
    "torus": {"R": 2.0, "r": 1.0},
}
METHODS = ("newton", "lbfgs")
DISCRETISATIONS = ("fd2", "spline", "chebyshev")
MIN_NODES = {"fd2": 4, "spline": 6, "chebyshev": 5}  # as elasticurve._discretisation (a test checks)
SWEEP_COLOURS = ("energy", "max_stretch", "min_stretch", "status", "iterations")

# The default scene: the paper's incompatible helix on the unit cylinder (README).
DEFAULTS = {
    "surface": "cylinder",
    "surface_params": {},
    "kappa": 0.7,
    "tau": 0.4,
    "length": 1.0,
    "gamma": 0.1,
    "nu": 0.5,
    "inextensible": False,
    "tether": (0.0, 0.0),
    "heading": None,  # None: atan2(kappa, tau), the pitch of the reference helix
    "nodes": 64,
    "method": "newton",
    "discretisation": "fd2",
    "max_iterations": None,
}
SCENE_KEYS = tuple(DEFAULTS)
DEFAULT_PICTURE = "elasticurve_default_scene.png"
SCENE_PICTURE = "elasticurve_scene.png"
SWEEP_PICTURE = "elasticurve_sweep.png"
CONVERGENCE_PICTURE = "elasticurve_convergence.png"
CONVERGENCE_NODES = (16, 32, 64, 128, 256)


def _float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _int(text):
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def _surface_param(text):
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. radius=2), got {text!r}")
    return key.strip(), _float(value)


def _scene_options(parser, nodes=True):
    """The options that describe one scene and its solve (shared by the commands; `converge`
    takes its node counts instead of --nodes)."""
    scene = parser.add_argument_group("scene (defaults: the README's helix on the unit cylinder)")
    scene.add_argument("--scene", metavar="FILE.toml",
                       help="read the scene from a TOML file with the same keys as these options "
                            "(kappa = 0.7, tether = [0.0, 0.0], [surface_params] radius = 2, ...); "
                            "options on the command line override it")
    scene.add_argument("--surface", choices=list(SURFACES),
                       help="built-in surface (default cylinder); parameters: "
                            + "; ".join(f"{n}: {', '.join(f'{k}={v:g}' for k, v in p.items()) or 'none'}"
                                        for n, p in SURFACES.items()))
    scene.add_argument("--surface-param", metavar="KEY=VALUE", type=_surface_param, action="append",
                       dest="surface_params",
                       help="a parameter of the surface, e.g. radius=2, or R=3 and r=1 for the torus "
                            "(repeat for several)")
    scene.add_argument("--kappa", type=_float, help="reference curvature kbar (default 0.7)")
    scene.add_argument("--tau", type=_float, help="reference torsion taubar (default 0.4)")
    scene.add_argument("--length", type=_float, help="rod length L, > 0 (default 1)")
    scene.add_argument("--gamma", type=_float, help="rod thickness and width over length, h/L = W/L, > 0 "
                                                    "(default 0.1)")
    scene.add_argument("--nu", type=_float, help="Poisson ratio, in (-1, 0.5] (default 0.5)")
    scene.add_argument("--inextensible", action=argparse.BooleanOptionalAction, default=None,
                       help="impose stretch Lam = 1 exactly instead of the stretching energy "
                            "(default: extensible)")
    scene.add_argument("--tether", type=_float, nargs=2, metavar=("U", "V"),
                       help="surface coordinates (u0, v0) of the pinned first node (default 0 0)")
    scene.add_argument("--heading", type=_float,
                       help="angle of the starting geodesic at the tether from e_u towards e_v, radians "
                            "(default atan2(kappa, tau), the reference helix's pitch on a cylinder)")
    solver = parser.add_argument_group("solver")
    if nodes:
        solver.add_argument("--nodes", type=_int, help="number of nodes, both ends included (default 64)")
    solver.add_argument("--method", choices=METHODS, help="newton (exact Hessian, default) or lbfgs "
                                                          "(optax L-BFGS, preconditioned)")
    solver.add_argument("--discretisation", choices=DISCRETISATIONS,
                        help="fd2 (second-order finite differences, default), spline (cubic B-splines, fourth order) "
                             "or chebyshev (spectral)")
    solver.add_argument("--max-iterations", type=_int,
                        help="iteration budget (default: Newton 200, L-BFGS 20000)")
    run = parser.add_argument_group("output")
    run.add_argument("--json", action="store_true",
                     help="print the results as one JSON object on stdout instead of the summary "
                          "(no picture unless --output is given)")
    run.add_argument("--cache-dir", default=None,
                     help="persistent compilation cache (default: ec.default_cache_dir(); '' disables it)")


def build_parsers():
    """(solve parser, sweep parser, converge parser)."""
    solve = argparse.ArgumentParser(
        prog="python -m elasticurve", allow_abbrev=False,
        description="Solve one scene (by default the paper's incompatible helix kbar = 0.7, taubar = 0.4 "
                    "on the unit cylinder, gamma = 0.1, nu = 0.5, extensible, tethered at (0, 0)), print "
                    "a summary and save front, top and elevated views coloured by axial stress.",
        epilog="Sweeps: python -m elasticurve sweep --help; convergence studies: python -m elasticurve "
               "converge --help. Example: python -m elasticurve --surface sphere "
               "--surface-param radius=2 --kappa 1.5 --tau 0 --tether 1 0 --heading 0 --output sphere.png")
    _scene_options(solve)
    solve.add_argument("--output", metavar="PNG",
                       help=f"picture to write (default {DEFAULT_PICTURE} for the default scene, "
                            f"{SCENE_PICTURE} otherwise)")
    solve.add_argument("--color", default="axial_stress",
                       choices=("axial_stress", "stretch", "k_g", "k_n", "tau_g", "phi"),
                       help="field colouring the curve (default axial_stress)")

    sweep = argparse.ArgumentParser(
        prog="python -m elasticurve sweep", allow_abbrev=False,
        description="Solve a scene for a range of one or two parameters (ec.sweep, one compiled program) "
                    "and draw energy or stretch against them: a line for one parameter, a phase "
                    "diagram for two.",
        epilog="Example: python -m elasticurve sweep --param kappa 0.3 1.3 10 --param tau 0 0.6 8 "
               "--output phase.png. When kappa or tau is swept and --heading is not given, each "
               "element starts at heading atan2(kappa, tau).")
    axes = sweep.add_argument_group("swept parameters (one or two, grid in the order given)")
    axes.add_argument("--param", nargs=4, action="append", dest="params", default=[],
                      metavar=("NAME", "START", "STOP", "COUNT"),
                      help="sweep NAME over COUNT evenly spaced values from START to STOP; NAME is one of "
                           "kappa, tau, length, gamma, nu, heading, u0, v0 or a surface parameter")
    axes.add_argument("--log-param", nargs=4, action="append", dest="log_params", default=[],
                      metavar=("NAME", "START", "STOP", "COUNT"),
                      help="the same with geometrically spaced values (numpy.geomspace; START, STOP > 0), "
                           "drawn on a log axis")
    _scene_options(sweep)
    sweep.add_argument("--output", metavar="PNG", help=f"picture to write (default {SWEEP_PICTURE})")
    sweep.add_argument("--color", default="energy", choices=SWEEP_COLOURS,
                       help="what to draw: energy (log scale, default), max_stretch, min_stretch, status "
                            "or iterations")
    sweep.add_argument("--chunk-size", type=_int, help="elements solved together (default 16)")
    sweep.add_argument("--pass-iterations", type=_int,
                       help="iteration cap of one batched call before a slot is refilled (default 20)")

    converge = argparse.ArgumentParser(
        prog="python -m elasticurve converge", allow_abbrev=False,
        description="Solve a scene at rising node counts (ec.convergence_study): each solve starts from "
                    "the last one's curve, so all stay on one branch; print the energies, the observed "
                    "orders and a Richardson estimate of the converged energy, and draw the estimated "
                    "error against the node count.",
        epilog="Example: python -m elasticurve converge --node-counts 8 16 32 64 --discretisation spline "
               "--output spline.png")
    study = converge.add_argument_group("study")
    study.add_argument("--node-counts", type=_int, nargs="+", metavar="N",
                       help="node counts, strictly increasing, at least two (default "
                            f"{' '.join(map(str, CONVERGENCE_NODES))})")
    study.add_argument("--own-starts", action="store_true",
                       help="solve each node count from its own start, as separate solves would, instead "
                            "of from the last one's curve")
    _scene_options(converge, nodes=False)
    converge.add_argument("--output", metavar="PNG", help=f"picture to write (default {CONVERGENCE_PICTURE})")
    return solve, sweep, converge


def resolve_node_counts(args, config):
    """The study's node counts, checked before the library is imported."""
    counts = list(args.node_counts or CONVERGENCE_NODES)
    minimum = MIN_NODES[config["discretisation"]]
    if len(counts) < 2:
        raise ValueError(f"--node-counts: give at least two node counts, got {counts}")
    if min(counts) < minimum:
        raise ValueError(f"--node-counts: {config['discretisation']} needs at least {minimum} nodes, "
                         f"got {min(counts)}")
    if any(b <= a for a, b in zip(counts, counts[1:], strict=False)):
        raise ValueError(f"--node-counts: the counts must increase strictly, got {counts}")
    return counts


# --- the scene file -------------------------------------------------------------------------


def _load_toml(path):
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        try:
            import tomli as tomllib
        except ModuleNotFoundError:
            raise SystemExit(f"reading the scene file {path} needs Python >= 3.11 (tomllib) or the "
                             "tomli package (pip install tomli)") from None
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except OSError as error:
        raise ValueError(f"cannot read the scene file: {error}") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path} is not valid TOML: {error}") from None


def _is_number(value):
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def scene_from_file(path) -> dict:
    """The scene keys of a TOML file, type-checked; errors name the file and the key."""
    data = _load_toml(path)
    out = {}
    for key, value in data.items():
        where = f"{path}: key {key!r}"
        if key not in SCENE_KEYS:
            raise ValueError(f"{where} is not a scene key; keys: {', '.join(SCENE_KEYS)}")
        if key in ("surface", "method", "discretisation"):
            if not isinstance(value, str):
                raise ValueError(f"{where} must be a string, got {value!r}")
        elif key == "surface_params":
            if not isinstance(value, dict) or not all(_is_number(v) for v in value.values()):
                raise ValueError(f"{where} must be a table of numbers, e.g. [surface_params] radius = 2, "
                                 f"got {value!r}")
            value = {k: float(v) for k, v in value.items()}
        elif key == "inextensible":
            if not isinstance(value, bool):
                raise ValueError(f"{where} must be true or false, got {value!r}")
        elif key == "tether":
            if not (isinstance(value, list) and len(value) == 2 and all(_is_number(v) for v in value)):
                raise ValueError(f"{where} must be two numbers [u0, v0], got {value!r}")
            value = (float(value[0]), float(value[1]))
        elif key in ("nodes", "max_iterations"):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"{where} must be a whole number, got {value!r}")
        else:
            if not _is_number(value):
                raise ValueError(f"{where} must be a number, got {value!r}")
            value = float(value)
        out[key] = value
    return out


# --- merging and checking, before any JAX ---------------------------------------------------


def resolve_scene(args) -> tuple[dict, dict]:
    """The scene keys from defaults, then the file, then the command line, checked.

    Returns (scene keys, where each key came from: 'default', 'file' or 'option'), and
    raises ValueError naming the option or key for anything out of range.
    """
    config, origin = dict(DEFAULTS), dict.fromkeys(SCENE_KEYS, "default")
    config["surface_params"] = {}
    if args.scene is not None:
        for key, value in scene_from_file(args.scene).items():
            config[key], origin[key] = value, "file"
    options = {key: getattr(args, key, None) for key in SCENE_KEYS if key != "surface_params"}
    if options["surface"] is not None and options["surface"] != config["surface"]:
        config["surface_params"] = {}  # the file's parameters belonged to its own surface
    for key, value in options.items():
        if value is not None:
            config[key], origin[key] = (tuple(value) if key == "tether" else value), "option"
    if args.surface_params:
        config["surface_params"] = {**config["surface_params"], **dict(args.surface_params)}
        origin["surface_params"] = "option"
    check_scene(config, origin, getattr(args, "scene", None))
    return config, origin


def _name(key, origin, path):
    """How the user wrote `key`: --option or the scene file's key."""
    if origin.get(key) == "file":
        return f"{path}: key {key!r}"
    return f"--{key.replace('_', '-')}"


def check_scene(config, origin, path=None):
    def name(key):
        return _name(key, origin, path)

    surface = config["surface"]
    if surface not in SURFACES:
        raise ValueError(f"{name('surface')}: unknown surface {surface!r}; built-in: {', '.join(SURFACES)}")
    allowed = SURFACES[surface]
    params = {**allowed, **config["surface_params"]}
    where = "--surface-param" if origin["surface_params"] == "option" else f"{path}: [surface_params]"
    for key, value in config["surface_params"].items():
        if key not in allowed:
            raise ValueError(f"{where}: the {surface} has no parameter {key!r}; its parameters: "
                             f"{', '.join(allowed) or 'none'}")
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{where}: {key} must be positive and finite, got {value}")
    if surface == "torus" and not params["R"] > params["r"]:
        raise ValueError(f"{where}: the torus needs R > r (no self-intersection), "
                         f"got R={params['R']}, r={params['r']}")
    for key in ("kappa", "tau", "length", "gamma", "nu"):
        if not math.isfinite(config[key]):
            raise ValueError(f"{name(key)} must be finite, got {config[key]}")
    for key in ("length", "gamma"):
        if not config[key] > 0:
            raise ValueError(f"{name(key)} must be positive, got {config[key]}")
    if not -1.0 < config["nu"] <= 0.5:
        raise ValueError(f"{name('nu')}: the Poisson ratio must lie in (-1, 0.5], got {config['nu']}")
    if config["method"] not in METHODS:
        raise ValueError(f"{name('method')} must be one of {', '.join(METHODS)}, got {config['method']!r}")
    if config["discretisation"] not in DISCRETISATIONS:
        raise ValueError(f"{name('discretisation')} must be one of {', '.join(DISCRETISATIONS)}, "
                         f"got {config['discretisation']!r}")
    least = MIN_NODES[config["discretisation"]]
    if config["nodes"] < least:
        raise ValueError(f"{name('nodes')}: the {config['discretisation']} discretisation needs at least "
                         f"{least} nodes, got {config['nodes']}")
    if config["max_iterations"] is not None and config["max_iterations"] < 1:
        raise ValueError(f"{name('max_iterations')} must be at least 1, got {config['max_iterations']}")
    if not all(math.isfinite(t) for t in config["tether"]):
        raise ValueError(f"{name('tether')} must be finite, got {config['tether']}")
    if surface == "sphere" and not 0.0 < config["tether"][0] < math.pi:
        raise ValueError(f"{name('tether')}: on the sphere u0 is the polar angle, in the open interval "
                         f"(0, pi) (the poles are singular), got {config['tether'][0]}")
    if config["heading"] is not None and not math.isfinite(config["heading"]):
        raise ValueError(f"{name('heading')} must be finite, got {config['heading']}")


SWEEPABLE = ("kappa", "tau", "length", "gamma", "nu", "heading", "u0", "v0")


def resolve_sweep(args, config) -> list[tuple[str, float, float, int, bool]]:
    """The swept axes (name, start, stop, count, geometric), checked against the scene."""
    axes = [(p, False) for p in args.params] + [(p, True) for p in args.log_params]
    if not 1 <= len(axes) <= 2:
        raise ValueError(f"--param/--log-param: give one or two swept parameters, got {len(axes)}")
    surface_names = tuple(SURFACES[config["surface"]])
    out = []
    for (name, start, stop, count), geometric in axes:
        option = "--log-param" if geometric else "--param"
        if name not in SWEEPABLE + surface_names:
            raise ValueError(f"{option} {name}: cannot sweep {name!r}; names: "
                             f"{', '.join(SWEEPABLE + surface_names)}")
        if name in (a[0] for a in out):
            raise ValueError(f"{option} {name}: swept twice")
        try:
            start, stop = _float(start), _float(stop)
        except argparse.ArgumentTypeError as error:
            raise ValueError(f"{option} {name}: START and STOP: {error}") from None
        try:
            count = _int(count)
        except argparse.ArgumentTypeError as error:
            raise ValueError(f"{option} {name}: COUNT: {error}") from None
        if count < 1:
            raise ValueError(f"{option} {name}: COUNT must be at least 1, got {count}")
        if geometric and not (start > 0 and stop > 0):
            raise ValueError(f"{option} {name}: geometric spacing needs START and STOP > 0, got {start}, {stop}")
        for value in (start, stop):  # the values are monotone: the ends bound them all
            if name in ("length", "gamma") + surface_names and not value > 0:
                raise ValueError(f"{option} {name}: values must be positive, got {value}")
            if name == "nu" and not -1.0 < value <= 0.5:
                raise ValueError(f"{option} nu: the Poisson ratio must lie in (-1, 0.5], got {value}")
            if name == "u0" and config["surface"] == "sphere" and not 0.0 < value < math.pi:
                raise ValueError(f"{option} u0: on the sphere u0 must lie in (0, pi), got {value}")
        if config["surface"] == "torus" and name in ("R", "r"):
            other = {**SURFACES["torus"], **config["surface_params"]}["r" if name == "R" else "R"]
            if any(not (v > other if name == "R" else other > v) for v in (start, stop)):
                raise ValueError(f"{option} {name}: the torus needs R > r at every element")
        out.append((name, start, stop, count, geometric))
    return out


# --- running (the library and JAX are imported here) ---------------------------------------


def _setup(cache_dir):
    import elasticurve as ec

    ec.use_fast_compilation()  # before the first JAX computation
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache_dir != "":
        ec.enable_cache(cache_dir)
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    return ec


def build_scene(ec, config):
    """The `ec.Scene` of resolved scene keys."""
    surface = getattr(ec.surfaces, config["surface"])(**config["surface_params"])
    heading = config["heading"]
    if heading is None:
        heading = math.atan2(config["kappa"], config["tau"])
    return ec.Scene(
        surface=surface,
        reference=ec.ReferenceCurve(kappa=config["kappa"], tau=config["tau"], length=config["length"]),
        rod=ec.Rod(gamma=config["gamma"], nu=config["nu"], extensible=not config["inextensible"]),
        tether=config["tether"],
        heading=heading,
    )


def solve_options(config):
    options = {"nodes": config["nodes"], "method": config["method"], "discretisation": config["discretisation"]}
    if config["max_iterations"] is not None:
        options["max_iterations"] = config["max_iterations"]
    return options


def describe(config, swept=()):
    """One line naming the scene; swept values are named, not given."""
    params = {**SURFACES[config["surface"]], **config["surface_params"]}

    def value(key, text):
        return f"{text} swept" if key in swept else f"{text} = {config[key]:g}"

    shape = ", ".join(f"{k} swept" if k in swept else f"{k} = {v:g}" for k, v in params.items())
    surface = config["surface"] + (f" ({shape})" if shape else "")
    rod = "inextensible" if config["inextensible"] else "extensible"
    tether = "tether swept" if {"u0", "v0"} & set(swept) else f"tether {tuple(config['tether'])}"
    return (f"{value('kappa', 'kbar')}, {value('tau', 'taubar')}, {value('length', 'L')} on the {surface}, "
            f"{value('gamma', 'gamma')}, {value('nu', 'nu')}, {rod}, {tether}")


def _array(x):
    import numpy as np

    return None if x is None else np.asarray(x, dtype=float).tolist()


def solution_json(sol, config, first_time, heading):
    """The numbers of a solution (and the scene that produced it) as a JSON-ready dict."""
    return {
        "scene": {**{k: config[k] for k in SCENE_KEYS if k != "heading"}, "heading": heading,
                  "tether": list(config["tether"]),
                  "surface_params": {**SURFACES[config["surface"]], **config["surface_params"]}},
        "energy": float(sol.energy),
        "energy_parts": {k: float(v) for k, v in sol.energy_parts.items()},
        "converged": bool(sol.converged),
        "status": int(sol.status),
        "message": sol.message,
        "iterations": int(sol.iterations),
        "grad_norm": float(sol.grad_norm),
        "energy_error_estimate": float(sol.energy_error_estimate),
        "min_eigenvalue": float(sol.min_eigenvalue),
        "constraint_violation": float(sol.constraint_violation),
        "h_residual": float(sol.h_residual),
        "k_residual": float(sol.k_residual),
        "time": float(sol.time),
        "compile_time_first_call": float(first_time[1]),
        "first_call_time": float(first_time[0]),
        "nodes": {name: _array(getattr(sol, name))
                  for name in ("s", "u", "v", "phi", "stretch", "k_g", "k_n", "tau_g", "axial_stress")},
        "xyz": _array(sol.xyz),
    }


def run_solve(args, config, origin) -> int:
    ec = _setup(args.cache_dir)
    scene = build_scene(ec, config)
    options = solve_options(config)
    start = time.perf_counter()
    first = ec.solve(scene, warn=False, **options)
    first_time = (time.perf_counter() - start, first.compile_time)
    sol = ec.solve(scene, warn=not args.json, **options)  # warm: the time of the solve alone
    heading = float(scene.heading)
    output = args.output
    if args.json:
        print(json.dumps(solution_json(sol, config, first_time, heading)))
    else:
        default = all(o == "default" for o in origin.values())
        output = output or (DEFAULT_PICTURE if default else SCENE_PICTURE)
        print(f"elasticurve {'default scene' if default else 'scene'}: {describe(config)}, heading {heading:.4f}")
        print(sol.summary())
        print(f"first call {first_time[0]:.2f} s ({first_time[1]:.2f} s compiling or loading compiled programs, "
              f"{first.time * 1e3:.1f} ms solving); warm solve {sol.time * 1e3:.1f} ms")
        print(f"largest H / K constraint residual: {float(sol.h_residual):.1e} / {float(sol.k_residual):.1e}")
    if output:
        from elasticurve import plot

        params = {**SURFACES[config["surface"]], **config["surface_params"]}
        title = (f"kbar={config['kappa']:g}, taubar={config['tau']:g} on the {config['surface']}"
                 + (f" ({', '.join(f'{k}={v:g}' for k, v in params.items())})" if params else "")
                 + f" (colour: {args.color.replace('_', ' ')})")
        axes = plot.three_views(sol, scene.surface, color=args.color, title=title)
        axes[0].figure.savefig(output, dpi=120, bbox_inches="tight")
        import matplotlib.pyplot as plt

        plt.close(axes[0].figure)
        if not args.json:
            print(f"picture saved to {os.path.abspath(output)}")
    return 0 if bool(sol.converged) else 1


def sweep_values(axes):
    import numpy as np

    return {name: (np.geomspace if geometric else np.linspace)(start, stop, count)
            for name, start, stop, count, geometric in axes}


def run_sweep(args, config, axes) -> int:
    import numpy as np

    ec = _setup(args.cache_dir)
    from elasticurve import plot

    scene = build_scene(ec, config)
    params = sweep_values(axes)
    names = [a[0] for a in axes]
    if config["heading"] is None and "heading" not in names and ("kappa" in names or "tau" in names):
        params["heading"] = lambda p: np.arctan2(p.get("kappa", config["kappa"]), p.get("tau", config["tau"]))
    options = solve_options(config)
    if args.chunk_size is not None:
        options["chunk_size"] = args.chunk_size
    if args.pass_iterations is not None:
        options["pass_iterations"] = args.pass_iterations
    result = ec.sweep(scene, params, progress=sys.stderr.isatty() and not args.json, warn=not args.json,
                      **options)
    output = args.output or (None if args.json else SWEEP_PICTURE)
    if output:
        if len(axes) == 2:
            ax = plot.phase_diagram(result, x=names[1], y=names[0], color=args.color)
        else:
            ax = plot.sweep_line(result, x=names[0], y=args.color)
        ax.set_title(describe(config, names), fontsize=8)
        ax.figure.savefig(output, dpi=120, bbox_inches="tight")
        import matplotlib.pyplot as plt

        plt.close(ax.figure)
    if args.json:
        print(json.dumps({
            "params": {name: np.asarray(result.params[name], dtype=float).tolist() for name in result.names},
            "shape": list(result.shape),
            "energy": np.asarray(result.energy, dtype=float).tolist(),
            "converged": np.asarray(result.converged, dtype=bool).tolist(),
            "status": np.asarray(result.status, dtype=int).tolist(),
            "iterations": np.asarray(result.iterations, dtype=int).tolist(),
            "max_stretch": np.asarray(result.max_stretch, dtype=float).tolist(),
            "min_stretch": np.asarray(result.min_stretch, dtype=float).tolist(),
            "time": float(result.time),
            "compile_time": float(result.compile_time),
        }))
    else:
        print(f"elasticurve sweep: {describe(config, names)}")
        print(result.summary())
        print(f"picture saved to {os.path.abspath(output)}")
    return 0 if bool(np.all(result.converged)) else 1


def _finite_or_none(values):
    """JSON has no NaN: an undefined order or estimate is null (the notes say why)."""
    return [None if math.isnan(float(v)) else float(v) for v in values]


def run_converge(args, config, counts) -> int:
    import numpy as np

    ec = _setup(args.cache_dir)
    scene = build_scene(ec, config)
    options = solve_options(config)
    del options["nodes"]  # the study's node counts instead
    study = ec.convergence_study(scene, counts, options.pop("method"), follow=not args.own_starts,
                                 progress=sys.stderr.isatty() and not args.json, warn=not args.json, **options)
    output = args.output or (None if args.json else CONVERGENCE_PICTURE)
    if output:
        ax = study.plot()
        ax.set_title(describe(config), fontsize=8)
        ax.figure.savefig(output, dpi=120, bbox_inches="tight")
        import matplotlib.pyplot as plt

        plt.close(ax.figure)
    if args.json:
        print(json.dumps({
            "nodes": study.nodes.tolist(), "energy": study.energy.tolist(), "status": study.status.tolist(),
            "converged": study.converged.tolist(), "iterations": study.iterations.tolist(),
            "time": study.time.tolist(), "compile_time": study.compile_time.tolist(),
            "curve_change": _finite_or_none(study.curve_change), "order": _finite_or_none(study.order),
            "extrapolated_energy": _finite_or_none([study.extrapolated_energy])[0],
            "extrapolated": study.extrapolated, "estimated_error": _finite_or_none(study.estimated_error),
            "followed": study.followed, "discretisation": study.discretisation, "notes": list(study.notes),
        }))
    else:
        print(f"elasticurve convergence study: {describe(config)}")
        print(study.summary())
        print(f"picture saved to {os.path.abspath(output)}")
    return 0 if bool(np.all(study.converged)) else 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    solve_parser, sweep_parser, converge_parser = build_parsers()
    command = argv[0] if argv[:1] in (["sweep"], ["converge"]) else "solve"
    parser = {"solve": solve_parser, "sweep": sweep_parser, "converge": converge_parser}[command]
    args = parser.parse_args(argv if command == "solve" else argv[1:])
    try:
        config, origin = resolve_scene(args)
        axes = resolve_sweep(args, config) if command == "sweep" else None
        counts = resolve_node_counts(args, config) if command == "converge" else None
    except ValueError as error:
        parser.error(str(error))  # exits with status 2 and the usage line
    if command == "sweep":
        return run_sweep(args, config, axes)
    if command == "converge":
        return run_converge(args, config, counts)
    return run_solve(args, config, origin)
