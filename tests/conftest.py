"""Test configuration: float64 and strict dtype promotion, as the style notes ask.

Long checks carry the `slow` marker and run with `--runslow`.
"""

import os

# The library's programs compile at XLA's backend optimisation level 0 (before elasticurve is
# imported: it reads this once). The suite is compile-bound, and level 0 costs about 35 % less
# compile CPU for programs that run about twice as slowly; results agree to rounding.
# ELASTICURVE_XLA_OPT_LEVEL= (empty) runs the suite on the programs users get.
os.environ.setdefault("ELASTICURVE_XLA_OPT_LEVEL", "0")

import jax  # noqa: E402
import matplotlib  # noqa: E402
import pytest  # noqa: E402

import elasticurve  # noqa: E402
from elasticurve import _compilation  # noqa: E402

# XLA splits each program's machine-code generation into parallel parts by default; with two
# test workers both cores are busy already, and one part per program costs about 8 % less CPU
# (a cold suite under the same load: 8 min 47 s -> 8 min 7 s of user time). Results change at
# rounding (1e-14). Child processes (notebook kernels, the CLI's) inherit it: the same cache keys.
if _compilation._jaxlib_tested() and "codegen_split_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_parallel_codegen_split_count=1").strip()
elasticurve.use_fast_compilation()  # before the first JAX computation: 2-3x faster compiles
# Both test workers (and later runs) share compiled programs through the persistent cache.
elasticurve.enable_cache()
# Two worker processes keep both cores busy: one compile thread each (more only contend).
os.environ.setdefault("ELASTICURVE_COMPILE_THREADS", "1")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
matplotlib.use("Agg")


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run tests marked slow")


# Test files longest first (cold, most of it compiling), measured with an empty cache
# (`--durations=0`, seconds summed per file, SHARED_PROGRAMS units together): xdist hands
# out files in collection order, so the long ones start first and the short ones fill in
# at the end, and neither worker runs a long file alone at the end. Files not listed
# (new ones) come last.
LONGEST_FIRST = (
    "tests/test_notebooks.py",  # 85 s, with test_tether_atlas.py (SHARED_PROGRAMS) 105 s
    "tests/test_solve.py",  # 61 s, with test_stability.py 72 s
    "tests/test_discretisation.py",  # 63 s
    "tests/test_tether.py",  # 54 s
    "tests/test_hessian.py",  # 44 s
    "tests/test_newton.py",  # 34 s
    "tests/test_sweep.py",  # 21 s
    "tests/test_programs.py",  # 17 s (in its child processes)
    "tests/test_energy.py",
    "tests/test_surface.py",
    "tests/test_curve_geometry.py",
    "tests/test_atlas.py",
    "tests/test_cli.py",
    "tests/test_plot.py",
    "tests/test_linalg.py",
    "tests/test_reference.py",
    "tests/test_sweep_dask.py",
    "tests/test_lbfgs.py",
    "tests/test_lean.py",  # 4 s
)


def _file_rank(item):
    path = item.nodeid.split("::", 1)[0]
    return LONGEST_FIRST.index(path) if path in LONGEST_FIRST else len(LONGEST_FIRST)


def pytest_collection_modifyitems(config, items):
    items.sort(key=_file_rank)  # stable: the order inside a file is kept
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


# Test files that compile the same programs as an earlier file run after it on the same
# worker, so they load those programs from the store instead of compiling them a second
# time in parallel on the other worker: {later file: earlier file}.
SHARED_PROGRAMS = {
    # notebook 02's tether over the pole is this file's scene (built-in ellipsoid, 32 nodes)
    "tests/test_tether_atlas.py": "tests/test_notebooks.py",
    # the sphere latitude, near-pole and inextensible cylinder scenes at 64 nodes
    "tests/test_stability.py": "tests/test_solve.py",
    # the inextensible cylinder's L-BFGS at 24 nodes (its budget is an argument of the program)
    "tests/test_lbfgs.py": "tests/test_newton.py",
    # the incompatible helix at 16-128 fd2 nodes and 24 Chebyshev nodes (the order tests)
    "tests/test_convergence.py": "tests/test_discretisation.py",
}


@pytest.hookimpl(optionalhook=True)  # a hook of pytest-xdist (the test extra installs it)
def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile` with the files of SHARED_PROGRAMS grouped into one work unit, and
    the units handed out in collection order (LONGEST_FIRST), not by their number of tests."""
    if config.getoption("dist", None) != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    config.option.loadscopereorder = False

    class SharedProgramsScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid):
            scope = super()._split_scope(nodeid)
            return SHARED_PROGRAMS.get(scope, scope)

    return SharedProgramsScheduling(config, log)
