"""A two-worker LocalCluster for the batch tests."""

from __future__ import annotations

import logging

import pytest

pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of two worker processes on 127.0.0.1 (no dashboard) and its client."""
    from distributed import Client, LocalCluster

    cl = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      silence_logs=logging.CRITICAL)
    client = Client(cl)
    yield cl, client
    client.close()
    cl.close()
