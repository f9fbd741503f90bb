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
