"""Checks before compilation: a node count whose program would not fit is refused (issue 16)."""

import time

import pytest

import elasticurve as ec
from elasticurve import _checks, surfaces


def test_a_node_count_that_would_not_fit_is_refused_before_compiling():
    scene = ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), ec.Rod(gamma=0.1), heading=1.0)
    began = time.perf_counter()
    with pytest.raises(ValueError, match=r"nodes=100000000: the solve would need about 1250\.\d GB"):
        ec.solve(scene, nodes=10**8)  # ~1.25 TB by the measured bound
    assert time.perf_counter() - began < 2.0  # nothing was traced or compiled
    # The 10**6 nodes: ~13 GB, refused on an 8 GB machine, with the estimate.
    with pytest.raises(ValueError, match=r"about 13\.3 GB .* more than the 8\.0 GB available"):
        _checks.program_fits(10**6, available=8e9)
    _checks.program_fits(64, available=8e9)  # the default fits
    # A dense Hessian counts its (3N)^2 floats.
    assert _checks.memory_estimate(4096, dense=True) > _checks.memory_estimate(4096) + 4e9


def test_a_tether_tuple_with_a_traced_entry_is_one_array():
    """`Scene(..., tether=(u0, 0.4))` inside a function that `jax.grad` or `jax.jit` traces:
    the tuple holds a tracer, so it cannot be checked as numbers now, and it becomes one
    traced array (it raised a NumPy conversion error of JAX's before). A traced value of the
    wrong shape is refused by name."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    def tether_of(u0):
        return ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), tether=(u0, 0.4)).tether

    np.testing.assert_allclose(np.asarray(jax.jit(tether_of)(0.3)), [0.3, 0.4])
    np.testing.assert_allclose(np.asarray(jax.jacfwd(tether_of)(0.3)), [1.0, 0.0])
    assert _checks.is_concrete((0.1, np.zeros(2))) and _checks.is_concrete(None)
    with pytest.raises(ValueError, match=r"tether must have shape \(2,\)"):
        jax.jit(lambda t: ec.Scene(surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4), tether=t).tether)(
            jnp.zeros(3))
