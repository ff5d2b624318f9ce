"""A two-worker LocalCluster for the batch tests."""

from __future__ import annotations

import logging

import pytest

pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of two worker processes on 127.0.0.1 and its client (the dashboard on a free port: with
    None distributed still tries 8787 and warns when another cluster holds it, an error in this suite)."""
    from distributed import Client, LocalCluster

    cl = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=":0",
                      silence_logs=logging.CRITICAL)
    client = Client(cl)
    yield cl, client
    client.close()
    cl.close()


def pytest_collection_modifyitems(items):
    """Dask's comms leave sockets to the garbage collector, which may close one during a later test: a
    ResourceWarning there is Dask's, not the test's (the suite makes warnings errors)."""
    here = __file__.rsplit("/", 1)[0]
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.filterwarnings("ignore::ResourceWarning"))
            item.add_marker(pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning"))
