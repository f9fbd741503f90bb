"""ec.sweep(..., client=client) on a Dask LocalCluster of two worker processes: the same
SweepResult as the local sweep, failures per element, and a chunk whose worker dies is rerun.

The grid and options are test_sweep.py's (cylinder, 32 nodes, budget 12, 6 iterations per
call, chunks of 4), so the workers load the programs the local sweeps compiled from the
shared persistent cache instead of compiling them.
"""

import os

import numpy as np
import pytest

import elasticurve as ec
from elasticurve import _status, surfaces

distributed = pytest.importorskip("dask.distributed")

NODES, BUDGET, PASS, CHUNK = 32, 12, 6, 4
KAPPAS, TAUS = [0.1, 0.7, 2.0], [-1.0, 0.4]
OPTIONS = dict(nodes=NODES, max_iterations=BUDGET, pass_iterations=PASS, chunk_size=CHUNK, progress=False,
               warn=False)


def template(surface=None):
    return ec.Scene(surface or surfaces.cylinder(), ec.ReferenceCurve(kappa=0.7, tau=0.4),
                    ec.Rod(gamma=0.1, nu=0.5), tether=(0.0, 0.0), heading=1.0517)


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                                       dashboard_address=None, silence_logs=40)
    with distributed.Client(cluster) as client:
        # Both worker processes up before the first sweep: a chunk submitted while one is
        # still starting goes to the other (seen once: both chunks on one worker).
        client.wait_for_workers(2, timeout=120)
        yield client
    cluster.close()


def test_dask_sweep_equals_the_local_sweep(client):
    # One thread, as on each worker: the dense solver, the same programs (two threads use the banded one).
    local = ec.sweep(template(), {"kappa": KAPPAS, "tau": TAUS}, workers=1, **OPTIONS)
    remote = ec.sweep(template(), {"kappa": KAPPAS, "tau": TAUS}, client=client, client_chunk=3,
                      fields=("stretch",), **OPTIONS)
    assert remote.shape == local.shape == (3, 2) and remote.names == ("kappa", "tau")
    np.testing.assert_array_equal(remote.status, local.status)
    np.testing.assert_array_equal(remote.iterations, local.iterations)
    np.testing.assert_array_equal(remote.converged, local.converged)
    assert np.any(~remote.converged) and np.any(remote.converged)  # the mix test_sweep.py checks
    # Both run the same compiled programs (the workers load them from the cache): the same bits.
    np.testing.assert_array_equal(remote.energy, local.energy)
    for part in local.energy_parts:
        np.testing.assert_array_equal(remote.energy_parts[part], local.energy_parts[part])
    for field in ("u", "v", "phi"):
        np.testing.assert_array_equal(remote.fields[field], local.fields[field])
    np.testing.assert_allclose(remote.max_stretch, remote.fields["stretch"].max(axis=-1))
    # Two chunks of three elements, one per worker process.
    assert len(remote.chunks) == 2 and len({c["worker"] for c in remote.chunks}) == 2
    assert remote.errors == () and remote.scene_at((1, 1)).reference.kappa == pytest.approx(0.7)


def _dies_once(marker):
    """The cylinder, but its first trace on a worker kills that worker's process. (A closure:
    cloudpickle sends it by value, so the worker sees the parent's pid.)"""
    parent = os.getpid()

    def position(u, v, radius):
        if os.getpid() != parent and not os.path.exists(marker):
            open(marker, "w").close()
            os._exit(1)
        return surfaces._cylinder(u, v, radius)

    return position


def _fails():
    """The cylinder, but tracing it on a worker raises."""
    parent = os.getpid()

    def position(u, v, radius):
        if os.getpid() != parent:
            raise RuntimeError("this surface fails on the workers")
        return surfaces._cylinder(u, v, radius)

    return position


@pytest.mark.slow
def test_a_dead_worker_is_replaced_and_its_chunk_rerun(client, tmp_path):
    surface = ec.Surface(_dies_once(str(tmp_path / "died")), params={"radius": 1.0}, name="cylinder-dies")
    result = ec.sweep(template(surface), {"kappa": [0.7, 0.9]}, client=client, client_chunk=2, **OPTIONS)
    assert (tmp_path / "died").exists()  # a worker died ...
    assert np.all(result.converged) and result.errors == ()  # ... and the chunk ran again elsewhere


def test_a_failing_chunk_is_reported_per_element(client):
    surface = ec.Surface(_fails(), params={"radius": 1.0}, name="cylinder-fails")
    with pytest.warns(RuntimeWarning, match="2 of 2 elements did not converge"):
        result = ec.sweep(template(surface), {"kappa": [0.7, 0.9]}, client=client, **(OPTIONS | {"warn": True}))
    assert np.all(result.status == _status.WORKER_FAILED) and not np.any(result.converged)
    assert np.all(np.isnan(result.energy)) and "worker" in result.message
    assert [i for i, _ in result.errors] == [0, 1] and "fails on the workers" in result.errors[0][1]


def test_client_errors_are_clear(client):
    with pytest.raises(ValueError, match="warm_start=True"):
        ec.sweep(template(), {"kappa": KAPPAS}, client=client, warm_start=True, **OPTIONS)
    with pytest.raises(ValueError, match="client must be a dask.distributed.Client"):
        ec.sweep(template(), {"kappa": KAPPAS}, client=object(), **OPTIONS)
    with pytest.raises(ValueError, match=r"'nu' \(element 1\)"):
        ec.sweep(template(), {"nu": [0.3, 0.7]}, client=client, **OPTIONS)
