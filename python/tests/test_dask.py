"""desens.dask on a LocalCluster (2 worker processes): the serial results, bit for bit."""

import numpy as np
import pytest

import desens

distributed = pytest.importorskip("dask.distributed")


@pytest.fixture(scope="module")
def client():
    c = desens.dask.local_client(n_workers=2)
    yield c
    cluster = c.cluster
    c.close()
    cluster.close()


def test_dask_sweep_equals_the_serial_sweep(client, robust):
    values = np.linspace(0.3, 1.7, 29)
    serial = desens.sweep(robust, "k", values)
    for batch_size in (None, 4, 29):
        distributed_ = desens.dask.sweep(robust, "k", values, client=client, batch_size=batch_size)
        np.testing.assert_array_equal(distributed_, serial)
    rms = desens.dask.sweep(robust, "k", values, metric="rms", client=client)
    np.testing.assert_array_equal(rms, desens.sweep(robust, "k", values, metric="rms"))


def test_dask_monte_carlo_equals_the_serial_run(client, robust):
    dists = {"k": ("uniform", 0.7, 1.3), "m": ("normal", 1.0, 0.02)}
    serial = desens.monte_carlo(robust, dists, n=40, seed=11)
    dist = desens.dask.monte_carlo(robust, dists, n=40, seed=11, client=client, batch_size=7)
    np.testing.assert_array_equal(dist.parameters, serial.parameters)
    np.testing.assert_array_equal(dist.values, serial.values)
    assert dist.mean == serial.mean and dist.percentiles == serial.percentiles
    assert dist.failures == [] == serial.failures


def test_dask_replan_equals_the_serial_replan_with_failures_as_records(client, mass_spring):
    values = [0.8, -1.0, 1.25]
    serial = desens.replan(mass_spring, "k", [0.8, 1.25], robust=True)
    dist = desens.dask.replan(mass_spring, "m", [1.0, -1.0], robust=True, client=client, batch_size=1)
    assert isinstance(dist[0], desens.Plan) and dist[0].converged
    assert dist[0].solution_json() == mass_spring.solve(robust=True).solution_json()
    assert isinstance(dist[1], desens.Failure) and dist[1].error == "ValueError"
    again = desens.dask.replan(mass_spring, "k", [values[0], values[2]], robust=True, client=client)
    assert [p.solution_json() for p in again] == [p.solution_json() for p in serial]


def test_dask_rejects_bad_input_before_submitting(client, robust, mass_spring):
    with pytest.raises(ValueError, match="zz"):
        desens.dask.sweep(robust, "zz", [1.0], client=client)
    with pytest.raises(ValueError, match="horizon"):
        desens.dask.sweep(robust, "k", [1.0], horizon=0.0, client=client)
    with pytest.raises(ValueError, match="zz"):
        desens.dask.replan(mass_spring, "zz", [1.0], client=client)
    with pytest.raises(ValueError, match="batch_size"):
        desens.dask.sweep(robust, "k", [1.0], client=client, batch_size=0)
