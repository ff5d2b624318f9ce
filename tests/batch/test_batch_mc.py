"""Monte Carlo on two workers: the photon batches keep their serial seeds, so the results are the serial ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from labrig.batch import mapper
from labrig.sim.mc_dask import simulate as simulate_on
from labrig.sim.montecarlo import Layer, simulate
from labrig.ui.cli import main

LAYER = Layer(mua=0.1, mus=10.0, g=0.9, n=1.4)


def test_photon_budget_split_over_workers_equals_serial(cluster):
    _cl, client = cluster
    a = simulate(LAYER, photons=30_000, seed=3, radial_bins=8, r_max=3.0, record=2)
    b = simulate_on(client, LAYER, photons=30_000, seed=3, radial_bins=8, r_max=3.0, record=2)
    assert (a.Rd, a.Rd_se, a.Tt, a.A, a.photons, a.batches) == (b.Rd, b.Rd_se, b.Tt, b.A, b.photons, b.batches)
    assert np.array_equal(a.R_r, b.R_r) and np.array_equal(a.R_r_se, b.R_r_se)
    assert np.array_equal(a.exits, b.exits)
    # another seed is another sample of the same Rd: within its statistics (4 standard errors of the difference)
    c = simulate_on(client, LAYER, photons=30_000, seed=4)
    assert c.Rd != a.Rd and abs(c.Rd - a.Rd) < 4 * np.hypot(a.Rd_se, c.Rd_se)


def test_target_error_stops_where_serial_does(cluster):
    _cl, client = cluster
    a = simulate(LAYER, target_error=0.01, seed=5)
    b = simulate_on(client, LAYER, target_error=0.01, seed=5)
    assert (a.photons, a.Rd, a.Rd_se, a.converged) == (b.photons, b.Rd, b.Rd_se, b.converged)
    c = simulate(LAYER, target_error=1e-4, max_photons=50_000, seed=5)
    d = simulate_on(client, LAYER, target_error=1e-4, max_photons=50_000, seed=5)
    assert not d.converged and (c.photons, c.Rd) == (d.photons, d.Rd)


def test_sim_mc_scheduler_option(cluster, capsys):
    cl, _client = cluster
    base = ["sim", "mc", "--mua", "0.1", "--mus", "10", "--g", "0.9", "--n", "1.4", "--photons", "20000", "--json"]
    assert main(base) == 0
    serial = json.loads(capsys.readouterr().out)
    assert main([*base, "--scheduler", cl.scheduler_address]) == 0
    cap = capsys.readouterr()
    dist = json.loads(cap.out)
    assert "2 worker(s)" in cap.err and "Monte Carlo tasks" in cap.err
    assert {k: v for k, v in dist.items() if k != "seconds"} == {k: v for k, v in serial.items() if k != "seconds"}


def test_sim_mc_scheduler_takes_the_estimator_and_stop_flags(cluster, capsys):
    cl, _client = cluster
    base = ["sim", "mc", "--mua", "0.1", "--mus", "10", "--g", "0.9", "--n", "1.4", "--target-error", "0.05",
            "--target-on", "R_r", "--radial-bins", "6", "--r-max", "2", "--mcml-estimator", "--json"]
    assert main(base) == 0
    serial = json.loads(capsys.readouterr().out)
    assert main([*base, "--scheduler", cl.scheduler_address]) == 0
    dist = json.loads(capsys.readouterr().out)
    assert {k: v for k, v in dist.items() if k != "seconds"} == {k: v for k, v in serial.items() if k != "seconds"}
    assert main([*base[:-2], "--json"]) == 0  # without --mcml-estimator: labrig's estimator, other numbers
    assert json.loads(capsys.readouterr().out)["R_r"] != serial["R_r"]


def test_phantom_experiment_calls_run_on_workers(cluster):
    from labrig.sim.mc_experiment import run_experiment

    _cl, client = cluster
    kw = dict(shape=(8, 64), photons=4000, psf_photons=4000, seed=2, musp=(2.5, 1.0))
    a = run_experiment(**kw)
    b = run_experiment(**kw, run_calls=mapper(client))
    for name in a.names:
        assert np.array_equal(a.images[name], b.images[name])
    assert a.noise_ratio_method == b.noise_ratio_method


def test_a_bad_scheduler_address_is_a_usage_error(capsys):
    pytest.importorskip("distributed")
    assert main(["sim", "mc", "--mua", "0.1", "--mus", "10", "--g", "0.9", "--n", "1.4", "--photons", "10",
                 "--scheduler", "nowhere:1"]) == 1
    err = capsys.readouterr().err
    assert "--scheduler takes local or an address" in err and "----" not in err


def _numba_threads() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def _malloc_and_chores() -> tuple:
    import os

    import dask

    from labrig.batch import EMBEDDED_CONFIG

    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), {k: dask.config.get(k) for k in EMBEDDED_CONFIG}


def test_the_embedded_cluster_is_on_loopback_with_workers_times_threads_cores(monkeypatch):
    import io
    import os

    import labrig.batch
    from labrig.batch import EMBEDDED_CONFIG, connect

    log = io.StringIO()
    cores = os.cpu_count() or 1
    # as a cluster started before in this process leaves it (the nanny writes Dask's value into os.environ)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    monkeypatch.setattr(labrig.batch, "USER_MALLOC_TRIM", None)  # the user set none
    with connect(None, workers=2, dashboard=None, log=log) as cl:
        assert cl.local and cl.workers == 2 and cl.client.scheduler.address.startswith("tcp://127.0.0.1:")
        threads = cl.client.run(_numba_threads)
        assert list(threads.values()) == [max(1, cores // 2)] * 2  # workers x threads = cores (numba: all cores)
        assert all(addr.startswith("tcp://127.0.0.1:") for addr in threads)
        # glibc's adaptive malloc kept (Dask's trim threshold made each fit fault its arrays in page by page),
        # and Dask's periodic chores spaced out, in every worker
        assert list(cl.client.run(_malloc_and_chores).values()) == [(None, EMBEDDED_CONFIG)] * 2
    assert f"embedded LocalCluster on 127.0.0.1: 2 worker(s) x {max(1, cores // 2)} numba thread(s)" in log.getvalue()


def test_the_embedded_cluster_keeps_the_user_s_own_malloc_setting(monkeypatch):
    import io

    import labrig.batch
    from labrig.batch import connect

    monkeypatch.setattr(labrig.batch, "USER_MALLOC_TRIM", "262144")
    with connect(None, workers=1, dashboard=None, log=io.StringIO()) as cl:
        assert [v[0] for v in cl.client.run(_malloc_and_chores).values()] == ["262144"]
