"""Fixtures for the scale tests: a small synthetic pair and a real two-process Dask LocalCluster."""
from __future__ import annotations

import logging

import pytest


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A 384² synthetic misregistered pair with a known warp (see ufm_coreg.demo)."""
    from ufm_coreg.demo import make_demo_pair

    return make_demo_pair(tmp_path_factory.mktemp("scale_pair"), size=384)


@pytest.fixture(scope="session")
def dask_cluster():
    """``(cluster, client)``: a LocalCluster of two worker processes, one thread each; closed at the end."""
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address="127.0.0.1:0",
                                       silence_logs=logging.ERROR)
    client = distributed.Client(cluster)
    try:
        client.wait_for_workers(2, timeout=120)
        yield cluster, client
    finally:
        client.close()
        cluster.close()


@pytest.fixture
def dask_client(dask_cluster):
    return dask_cluster[1]
