"""Compiled stages shared between entry points, and the disk store of exported programs."""

import json
import subprocess
import sys

import jax.numpy as jnp
import pytest

import elasticurve as ec
from elasticurve import _program_store

CHILD = r"""
import json, sys
if sys.argv[3] == "scipy":  # scipy.linalg already imported, as in many a user's session
    import scipy.linalg
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import elasticurve as ec
from elasticurve import _program_store
ec.enable_cache(sys.argv[1])
loads = []  # per stage: was its executable read from the store?
read = _program_store.load_executable
_program_store.load_executable = lambda path, args: loads.append(read(path, args)) or loads[-1]
surface = eval(sys.argv[2])
scene = ec.Scene(surface, ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1), heading=1.0)
sol = ec.solve(scene, nodes=24)
print(json.dumps(dict(energy=float(sol.energy), u=[float(x) for x in sol.u], status=int(sol.status),
                      loaded=[program is not None for program in loads])))
"""
# A built-in surface, and a user's own function (the unit cylinder again, as a lambda).
SURFACES = ["ec.surfaces.cylinder()", "ec.Surface(lambda u, v: jnp.stack([jnp.cos(v), jnp.sin(v), u]))"]


def _solve_in_new_process(cache, surface, stderr=None, scipy_first=False):
    out = subprocess.run([sys.executable, "-c", CHILD, str(cache), surface, "scipy" if scipy_first else "-"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    if stderr is not None:
        stderr.append(out.stderr)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return result.pop("loaded"), result


def _stored(cache, suffix):
    return {p: p.stat().st_mtime_ns for p in (cache / "elasticurve-programs").glob(f"*{suffix}")}


@pytest.mark.parametrize("surface", SURFACES, ids=["built-in", "user function"])
def test_a_later_process_loads_the_stored_programs_and_gets_the_same_solution(tmp_path, surface):
    loaded, first = _solve_in_new_process(tmp_path, surface)
    assert loaded == [False, False, False]
    for suffix in (".jaxexport", ".xlaexec"):  # each stage's export and its executable
        assert sorted(p.name.split("-")[0] for p in _stored(tmp_path, suffix)) == ["minimise", "report", "start"]
    modified = _stored(tmp_path, "")
    # With scipy.linalg imported first, jaxlib's LAPACK kernels (the start and minimisation
    # call them) are not read at import: loading them is the store's part, or the run crashes.
    loaded, second = _solve_in_new_process(tmp_path, surface, scipy_first=True)
    assert second == first and first["status"] == 0
    # The second process loaded the executables (nothing lowered or compiled) and wrote nothing.
    assert loaded == [True, True, True]
    assert _stored(tmp_path, "") == modified
    if surface != SURFACES[0]:
        return
    # An unreadable executable is compiled again, with a warning, to the same solution (the
    # report's: the stage quickest to compile).
    (report,) = [p for p in _stored(tmp_path, ".xlaexec") if p.name.startswith("report")]
    report.write_bytes(b"not an executable")
    stderr = []
    loaded, third = _solve_in_new_process(tmp_path, surface, stderr)
    assert loaded == [True, True, False] and third == first
    assert "ignoring unreadable stored executable" in stderr[0]


def test_user_functions_are_stored_by_what_they_compute():
    """A user's function keys its stages by its code and every value it reads; one that
    reads an object the key cannot describe is never stored."""
    import jax

    assert jax.config.jax_compilation_cache_dir  # conftest enables the cache
    builtin = ec.Scene(ec.surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1))

    def path(surface_fn=None, kappa=None):
        scene = builtin if surface_fn is None else builtin.replace(surface=ec.Surface(surface_fn))
        if kappa is not None:
            scene = scene.replace(reference=ec.ReferenceCurve(kappa=kappa, tau=0.4))
        return _program_store.path_for("start", {}, (scene,))

    def saddle(c):
        return lambda u, v: jnp.stack([u, v, c * (u**2 - v**2)])  # c read from the closure

    assert path() is not None
    lam = path(lambda u, v: jnp.stack([u, v, 0.5 * (u**2 - v**2)]))
    assert lam is not None
    assert path(lambda u, v: jnp.stack([u, v, 0.5 * (u**2 - v**2)])) == lam  # the same code, a new object
    assert path(lambda u, v: jnp.stack([u, v, 0.6 * (u**2 - v**2)])) != lam  # another constant
    assert path(saddle(0.5)) == path(saddle(0.5)) != path(saddle(0.6))  # another closure value
    assert path(kappa=lambda s: 0.7 + 0.0 * s) != path(kappa=lambda s: 0.8 + 0.0 * s)
    stack, cos = jnp.stack, jnp.cos  # library functions read by name (their code is their version's)
    assert path(lambda u, v: stack([cos(v), jnp.sin(v), u])) is not None

    class Holder:
        c = 0.5

    assert path(lambda u, v: jnp.stack([u, v, Holder.c * u])) is None  # an object: not described
    assert _program_store.path_for("start", {}, (builtin,), lambda scene: scene) != _program_store.path_for(
        "start", {}, (builtin,), lambda scene: 2.0 * scene)


def test_two_stages_of_one_name_never_share_a_program():
    from elasticurve import _programs

    x = jnp.arange(3.0)
    (double,), _, _ = _programs.compile_chain([("same-name", lambda a: 2.0 * a, {}, lambda: (x,))])
    (square,), _, _ = _programs.compile_chain([("same-name", lambda a: a * a, {}, lambda: (x,))])
    assert float(double(x)[2]) == 4.0 and float(square(x)[2]) == 4.0
    assert float(double(x + 1.0)[2]) == 6.0 and float(square(x + 1.0)[2]) == 9.0


def test_the_optimisation_level_variable_is_checked(monkeypatch):
    """$ELASTICURVE_XLA_OPT_LEVEL (the suite sets 0) reaches every program's compile options;
    a value XLA would not take is refused with the variable's name."""
    from elasticurve import _compilation

    if not _compilation._jaxlib_tested():
        pytest.skip("this jaxlib gets no compile options from the library")
    monkeypatch.setenv(_compilation.OPT_LEVEL_VARIABLE, "0")
    assert _compilation._compiler_options()["xla_backend_optimization_level"] == 0
    monkeypatch.setenv(_compilation.OPT_LEVEL_VARIABLE, "")
    assert "xla_backend_optimization_level" not in _compilation._compiler_options()
    monkeypatch.setenv(_compilation.OPT_LEVEL_VARIABLE, "fast")
    with pytest.raises(ValueError, match="ELASTICURVE_XLA_OPT_LEVEL"):
        _compilation._compiler_options()


LAPACK_CHILD = r"""
import sys
import jax.numpy as jnp
from elasticurve import _compilation
factor = _compilation.jit(jnp.linalg.cholesky)(4.0 * jnp.eye(2))  # a LAPACK kernel, run
assert float(factor[1, 1]) == 2.0
assert "scipy.linalg" not in sys.modules, "the whole of scipy.linalg was imported"
assert not any(m in sys.modules for m in _compilation._LAPACK_MODULES)  # taken out again
import scipy.linalg
import scipy.linalg.cython_lapack  # an ordinary import afterwards
assert hasattr(scipy.linalg, "cython_lapack") and float(scipy.linalg.cholesky([[9.0]])[0, 0]) == 3.0
print("ok")
"""


def test_lapack_kernels_reach_jaxlib_without_all_of_scipy_linalg():
    """A fresh process's first LAPACK call loads SciPy's two kernel modules alone (0.05 s
    instead of 0.4-0.7 s for scipy.linalg), and leaves SciPy importable as usual."""
    from elasticurve import _compilation

    if not _compilation._jaxlib_tested():
        pytest.skip("on this jaxlib the library leaves the import to jaxlib")
    out = subprocess.run([sys.executable, "-c", LAPACK_CHILD], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
