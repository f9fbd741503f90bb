"""Compiled stages shared between entry points, and the disk store of exported programs."""

import json
import subprocess
import sys

import jax.numpy as jnp

import elasticurve as ec
from elasticurve import _program_store

CHILD = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import elasticurve as ec
ec.enable_cache(sys.argv[1])
scene = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1), heading=1.0)
sol = ec.solve(scene, nodes=24)
print(json.dumps(dict(energy=float(sol.energy), u=[float(x) for x in sol.u], status=int(sol.status))))
"""


def _solve_in_new_process(cache):
    out = subprocess.run([sys.executable, "-c", CHILD, str(cache)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_later_process_loads_the_stored_programs_and_gets_the_same_solution(tmp_path):
    first = _solve_in_new_process(tmp_path)
    stored = sorted(p.name.split("-")[0] for p in (tmp_path / "elasticurve-programs").glob("*.jaxexport"))
    assert stored == ["minimise", "report", "start"]
    modified = {p: p.stat().st_mtime_ns for p in (tmp_path / "elasticurve-programs").glob("*.jaxexport")}
    second = _solve_in_new_process(tmp_path)
    assert second == first and first["status"] == 0
    # The second process loaded the programs: it wrote none anew.
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "elasticurve-programs").glob("*.jaxexport")} == modified


def test_user_functions_are_never_stored():
    import jax

    assert jax.config.jax_compilation_cache_dir  # conftest enables the cache
    builtin = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1))
    custom = builtin.replace(surface=ec.Surface(lambda u, v: jnp.stack([jnp.cos(v), jnp.sin(v), u])))
    curve = builtin.replace(reference=ec.ReferenceCurve(kappa=lambda s: 0.7 + 0.0 * s, tau=0.4))
    assert _program_store.path_for("start", {}, (builtin,)) is not None
    assert _program_store.path_for("start", {}, (custom,)) is None
    assert _program_store.path_for("start", {}, (curve,)) is None
    assert _program_store.path_for("start", {}, (builtin,), lambda scene: scene) is None  # a lambda stage


def test_two_stages_of_one_name_never_share_a_program():
    from elasticurve import _programs

    x = jnp.arange(3.0)
    (double,), _, _ = _programs.compile_chain([("same-name", lambda a: 2.0 * a, {}, lambda: (x,))])
    (square,), _, _ = _programs.compile_chain([("same-name", lambda a: a * a, {}, lambda: (x,))])
    assert float(double(x)[2]) == 4.0 and float(square(x)[2]) == 4.0
    assert float(double(x + 1.0)[2]) == 6.0 and float(square(x + 1.0)[2]) == 9.0
