"""What a sweep solves: the swept names resolved against the template scene, their values
checked, and the batched scene of every element (grid or zipped); the checks of the
sweep's other array arguments (fields, init)."""

from __future__ import annotations

import inspect

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _compilation
from . import surfaces as builtin_surfaces
from ._sweep_result import NODE_FIELDS

MODES = ("grid", "zip")

def _set(path):
    """Replace one leaf of a batched scene."""
    return lambda scene, values: eqx.tree_at(path, scene, values)


def _set_gamma(scene, values):
    return eqx.tree_at(lambda s: (s.rod.size_h, s.rod.size_w), scene, (values, values))


def _set_tether_component(column):
    def apply(scene, values):
        tether = np.array(scene.tether, copy=True)
        tether[:, column] = values
        return eqx.tree_at(lambda s: s.tether, scene, tether)

    return apply


def _finite(name, x):
    return _checks.as_real_array(name, x)


def _positive(name, x):
    return _checks.positive(name, x)


def _poisson(name, x):
    return _checks.in_range(name, x, -1.0, 0.5, low_open=True, high_open=False)


# name -> (element shape, check of one value, how to set it, what it is)
_SCENE_PARAMETERS = {
    "kappa": ((), _finite, _set(lambda s: s.reference.kappa), "reference curvature kbar"),
    "tau": ((), _finite, _set(lambda s: s.reference.tau), "reference torsion taubar"),
    "length": ((), _positive, _set(lambda s: s.reference.length), "reference length L"),
    "gamma": ((), _positive, _set_gamma, "aspect ratio h/L = W/L"),
    "gamma_h": ((), _positive, _set(lambda s: s.rod.size_h), "aspect ratio h/L"),
    "gamma_w": ((), _positive, _set(lambda s: s.rod.size_w), "aspect ratio W/L"),
    "h": ((), _positive, _set(lambda s: s.rod.size_h), "absolute thickness h"),
    "W": ((), _positive, _set(lambda s: s.rod.size_w), "absolute width W"),
    "nu": ((), _poisson, _set(lambda s: s.rod.nu), "Poisson ratio"),
    "Y": ((), _positive, _set(lambda s: s.rod.youngs_modulus), "Young's modulus"),
    "heading": ((), _finite, _set(lambda s: s.heading), "initial heading"),
    "tether": ((2,), _finite, _set(lambda s: s.tether), "tether (u0, v0)"),
    "u0": ((), _finite, _set_tether_component(0), "tether u0"),
    "v0": ((), _finite, _set_tether_component(1), "tether v0"),
}
_CONFLICTS = (("gamma", "gamma_h"), ("gamma", "gamma_w"), ("tether", "u0"), ("tether", "v0"))


def _public_surface_parameters(surface) -> list:
    """The surface's parameters a sweep may name: names with a leading underscore are a
    surface's own internal entries (the revolution surface's chart axis), not the user's."""
    return [key for key in surface.params if not key.startswith("_")]


def _surface_parameter(scene, name):
    """The surface-parameter key for a swept name ("radius" or "surface.radius"), or None."""
    key = name[len("surface."):] if name.startswith("surface.") else name
    if key in _public_surface_parameters(scene.surface) and (name.startswith("surface.")
                                                              or name not in _SCENE_PARAMETERS):
        return key
    return None


def _check_name(scene, name):
    if not isinstance(name, str):
        raise ValueError(f"sweep parameter names must be strings, got {name!r}.")
    if _surface_parameter(scene, name) is not None:
        return
    if name not in _SCENE_PARAMETERS:
        surface_names = [f"{k!r}" for k in _public_surface_parameters(scene.surface)]
        known = ", ".join(f"{k!r} ({entry[3]})" for k, entry in _SCENE_PARAMETERS.items())
        raise ValueError(
            f"unknown sweep parameter {name!r}; scene values are {known}; surface parameters of "
            f"{scene.surface.name!r}: [{', '.join(surface_names)}] (also as 'surface.<name>').")
    rod, reference = scene.rod, scene.reference
    if name == "kappa" and not reference.constant_kappa:
        raise ValueError("cannot sweep 'kappa': the scene's reference curvature is a function of s.")
    if name == "tau" and not reference.constant_tau:
        raise ValueError("cannot sweep 'tau': the scene's reference torsion is a function of s.")
    if name in ("gamma", "gamma_h", "gamma_w") and rod.absolute_sizes:
        raise ValueError(f"cannot sweep {name!r}: the scene's rod has absolute sizes; sweep 'h' and 'W'.")
    if name in ("h", "W") and not rod.absolute_sizes:
        raise ValueError(f"cannot sweep {name!r}: the scene's rod has aspect ratios; sweep 'gamma', "
                         "'gamma_h' or 'gamma_w', or build the rod with Rod(h=..., W=...).")


def _element_shape(scene, name):
    return _SCENE_PARAMETERS[name][0] if name in _SCENE_PARAMETERS else ()


def _validate(scene, name, values, shape=None):
    """Values of one swept parameter as a float array, every element checked; an error
    names the parameter, the element and its value (the scalar checks of _checks say
    what is allowed). `shape` is the sweep's shape for computed values, else None."""
    label = f"sweep parameter {name!r}"
    elem = _element_shape(scene, name)
    try:
        array = np.asarray(values)
    except Exception:  # ragged nesting and the like
        raise ValueError(f"{label} must be an array of real numbers, got {values!r}.") from None
    if array.dtype == object or not (np.issubdtype(array.dtype, np.floating)
                                     or np.issubdtype(array.dtype, np.integer)):
        raise ValueError(f"{label} must hold real numbers, got dtype {array.dtype}.")
    want = shape + elem if shape is not None else None
    if want is not None and array.shape != want:
        raise ValueError(f"{label} must have shape {want}, got {array.shape}.")
    if want is None and (array.ndim != 1 + len(elem) or array.shape[1:] != elem or array.shape[0] == 0):
        spelled = "(m,)" if not elem else f"(m, {', '.join(map(str, elem))})"
        raise ValueError(f"{label} must have shape {spelled} with m >= 1, got {array.shape}.")
    array = np.asarray(array, dtype=np.float64)
    check = _SCENE_PARAMETERS[name][1] if name in _SCENE_PARAMETERS else _finite
    flat = array.reshape((-1,) + elem)
    try:
        check(label, flat)
    except ValueError:
        for i, value in enumerate(flat):
            check(f"{label} (element {i})", value)
        raise
    return array


def resolve(scene, params, mode):
    """(names, shape, echo, flat): swept names in axis order, the sweep's shape, the values
    to echo, and per-element values (n, ...) in C order for every swept or computed name."""
    if not isinstance(params, dict) or not params:
        raise ValueError(f"params must be a non-empty dict of name -> array, got {params!r}.")
    for name in params:
        _check_name(scene, name)
    for a, b in _CONFLICTS:
        if a in params and b in params:
            raise ValueError(f"sweep {a!r} or {b!r}, not both.")
    keys = [_surface_parameter(scene, n) or n for n in params]
    if len(set(keys)) != len(keys):
        raise ValueError(f"params names one value twice: {list(params)}.")
    computed = {n: v for n, v in params.items() if callable(v)}
    swept = {n: v for n, v in params.items() if not callable(v)}
    if not swept:
        raise ValueError("params must contain at least one array; callables compute values from them.")
    checked = {name: _validate(scene, name, values) for name, values in swept.items()}
    names = tuple(swept)
    if mode == "grid":
        shape = tuple(a.shape[0] for a in checked.values())
        index = np.indices(shape).reshape(len(shape), -1)
        flat = {n: checked[n][index[i]] for i, n in enumerate(names)}
    else:
        lengths = {n: a.shape[0] for n, a in checked.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"zipped sweep parameters must have one length, got {lengths}.")
        shape = (next(iter(lengths.values())),)
        flat = dict(checked)
    n = int(np.prod(shape, dtype=int))
    echo = {name: checked[name].copy() for name in names}
    full = {name: a.reshape(shape + a.shape[1:]) for name, a in flat.items()}
    for name, fn in computed.items():
        elem = _element_shape(scene, name)
        try:
            out = fn({k: v.copy() for k, v in full.items()})
        except Exception as error:
            raise ValueError(f"callable for sweep parameter {name!r} failed: {error}") from error
        try:
            out = np.broadcast_to(out, shape + elem)
        except (TypeError, ValueError):
            raise ValueError(f"callable for sweep parameter {name!r} must return an array of shape "
                             f"{shape + elem}, got {np.shape(out)}.") from None
        array = _validate(scene, name, out, shape)
        echo[name] = array.copy()
        flat[name] = array.reshape((n,) + elem)
    return names, shape, echo, flat


def batched_scene(scene, flat, n):
    """The template scene with every array leaf repeated n times, swept values set."""
    def repeat(leaf):
        leaf = np.asarray(leaf)
        return np.array(np.broadcast_to(leaf, (n,) + leaf.shape))

    batched = jax.tree_util.tree_map(repeat, scene)
    for name, values in flat.items():
        key = _surface_parameter(scene, name)
        if key is not None:
            batched = eqx.tree_at(lambda s, key=key: s.surface.params[key], batched, values)
        else:
            batched = _SCENE_PARAMETERS[name][2](batched, values)
    return batched


def check_surfaces_and_tethers(scene, batched, flat):
    """Tether inside the domain and at a regular point, for every element; built-in
    surfaces re-run their constructor's checks on each swept parameter value."""
    surface = scene.surface
    surface_swept = [_surface_parameter(scene, n) for n in flat if _surface_parameter(scene, n)]
    if surface_swept and surface.position_fn.__module__ == builtin_surfaces.__name__:
        constructor = getattr(builtin_surfaces, surface.name, None)
        # Only constructors that take the parameters by name (sphere(radius=...)): a
        # revolution surface's parameters belong to its radius function.
        if callable(constructor) and set(surface.params) <= set(inspect.signature(constructor).parameters):
            combos = np.unique(np.stack([np.asarray(batched.surface.params[k], dtype=float)
                                         for k in surface.params], axis=1), axis=0)
            for combo in combos:
                try:
                    constructor(**{k: float(x) for k, x in zip(surface.params, combo, strict=True)})
                except ValueError as error:
                    raise ValueError(f"sweep over surface parameters {surface_swept}: {error}") from None
    tether_swept = any(n in flat for n in ("tether", "u0", "v0"))
    if not (tether_swept or surface_swept):
        return  # the template scene's constructor checked its tether
    tether = np.asarray(batched.tether)
    (u_lo, u_hi), (v_lo, v_hi) = surface.domain
    inside = (tether[:, 0] > u_lo) & (tether[:, 0] < u_hi) & (tether[:, 1] > v_lo) & (tether[:, 1] < v_hi)
    if not np.all(inside):
        i = int(np.argmin(inside))
        raise ValueError(f"sweep element {i}: tether ({tether[i, 0]}, {tether[i, 1]}) lies outside the "
                         f"domain of surface {surface.name!r}: u in {surface.domain[0]}, "
                         f"v in {surface.domain[1]} (open intervals).")
    geometry = _tether_geometry(batched.surface, jnp.asarray(tether))
    values = [geometry.x_u, geometry.x_v, geometry.second_form, geometry.christoffel]
    finite = np.all(np.stack([np.all(np.isfinite(np.asarray(a)).reshape(len(tether), -1), axis=1)
                              for a in values]), axis=0)
    bad = np.asarray(geometry.degenerate) | ~finite
    if np.any(bad):
        i = int(np.argmax(bad))
        values = {k: float(np.asarray(batched.surface.params[k])[i]) for k in _public_surface_parameters(surface)}
        raise ValueError(f"sweep element {i}: tether ({tether[i, 0]}, {tether[i, 1]}) is a singular point "
                         f"of surface {surface.name!r} (or its derivatives are not finite there) with "
                         f"parameters {values}.")


@_compilation.jit
def _tether_geometry(surfaces, tether):
    return jax.vmap(lambda surface, t: surface.geometry(t[0], t[1]))(surfaces, tether)


def check_fields(fields):
    if fields == "all":
        return NODE_FIELDS
    if isinstance(fields, str):
        fields = (fields,)
    fields = tuple(fields)
    for name in fields:
        _checks.one_of("fields entry", name, NODE_FIELDS)
    # u, v, phi are always kept: they are the nodes a later solve or sweep can start from.
    return tuple(dict.fromkeys(("u", "v", "phi") + fields))


def check_init(init, shape, nodes):
    if init is None:
        return None
    array = _checks.as_real_array("init", init)
    if array.shape == (nodes, 3):
        array = np.broadcast_to(array, shape + (nodes, 3))
    if array.shape != shape + (nodes, 3):
        raise ValueError(f"init must have shape ({nodes}, 3) or {shape + (nodes, 3)}, got {array.shape}.")
    return array.reshape((-1, nodes, 3))
