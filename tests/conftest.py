"""Test configuration: float64 and strict dtype promotion, as the style notes ask.

Long checks carry the `slow` marker and run with `--runslow`.
"""

import os

import jax
import matplotlib
import pytest

import elasticurve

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


def pytest_collection_modifyitems(config, items):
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
}


@pytest.hookimpl(optionalhook=True)  # a hook of pytest-xdist (the test extra installs it)
def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile` with the files of SHARED_PROGRAMS grouped into one work unit."""
    if config.getoption("dist", None) != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class SharedProgramsScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid):
            scope = super()._split_scope(nodeid)
            return SHARED_PROGRAMS.get(scope, scope)

    return SharedProgramsScheduling(config, log)
