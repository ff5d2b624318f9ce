"""Batch work on Dask (issue 18, item 5): PSF fits over many sessions with 2 workers against serial, Monte Carlo
photons/s with 1 and 2 workers, and the overhead per task. All ratios come from one run on one machine.

    python bench/batch.py [--sessions 8] [--photons 400000] [--json]

The PSF sessions are small simulated spots (tests/_labrig_testing/batch_sessions.py: 64 x 64 px, 3 exposures,
two lit channels), fitted with fit-psf's defaults (dipole, 64 walkers, the convergence stop): the fit dominates,
as in real sessions. Serial is labrig.psf_archive.fit_session per session in this process (labrig fit-psf);
batch is labrig.batch.fit_sessions on an embedded LocalCluster started beforehand (its start-up is reported
apart). Other processes on the machine take cores too: rerun when the figures matter.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _noop(x: int) -> int:
    return x


def _cpu() -> float:
    return time.process_time()


def _warm_fits() -> None:
    """The fit's modules imported (in serial and in each worker before the clock starts)."""
    import labrig.analysis.psf_fit
    import labrig.analysis.psf_models
    import labrig.psf_archive  # noqa: F401


def _warm() -> None:
    from labrig.sim.montecarlo import Layer, simulate

    simulate(Layer(mua=0.1, mus=10.0, g=0.9, n=1.4), photons=5000, seed=0, threads=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--photons", type=int, default=400_000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from _labrig_testing.batch_sessions import make_psf_session

    from labrig.batch import connect, fit_sessions
    from labrig.psf_archive import fit_session
    from labrig.sim.mc_dask import simulate as simulate_on
    from labrig.sim.montecarlo import Layer, simulate

    fit = {"model": "dipole", "settings": {"n": 1.4, "beam_waist_mm": 0.0}, "seed": 0}
    res: dict[str, float | int | str] = {"cores": os.cpu_count() or 1, "sessions": a.sessions}
    tmp = Path(tempfile.mkdtemp(prefix="labrig-bench-batch-"))
    devnull = open(os.devnull, "w")  # the progress lines are not the figures
    try:
        fresh = [make_psf_session(tmp / f"fresh{i}.h5", i, mua=0.02 + 0.01 * (i % 5)) for i in range(a.sessions)]
        for tag in ("serial", "batch"):
            for i, p in enumerate(fresh):
                shutil.copy(p, tmp / f"{tag}{i}.h5")
        _warm_fits()
        t0, c0 = time.perf_counter(), time.process_time()
        n_fits = 0
        for i in range(a.sessions):
            n_fits += len(fit_session(str(tmp / f"serial{i}.h5"), **fit)["fitted"])  # type: ignore[arg-type]
        serial_s = time.perf_counter() - t0
        # cores used = CPU seconds / wall seconds: below 1 serially (or 2 in a batch), other processes had the rest
        res.update(fits=n_fits, serial_s=round(serial_s, 2), serial_fits_per_s=round(n_fits / serial_s, 3),
                   serial_cores_used=round((time.process_time() - c0) / serial_s, 2))

        t0 = time.perf_counter()
        with connect(None, workers=2, dashboard=None, log=devnull) as cl:
            cl.client.gather(cl.client.map(_noop, range(4)))  # the workers are up
            cl.client.run(_warm_fits)
            res["cluster_start_s"] = round(time.perf_counter() - t0, 2)
            w0, c0 = cl.client.run(_cpu), time.process_time()
            t0 = time.perf_counter()
            out = fit_sessions(cl.client, [str(tmp / f"batch{i}.h5") for i in range(a.sessions)], log=devnull,
                               **fit)  # type: ignore[arg-type]
            batch_s = time.perf_counter() - t0
            w1 = cl.client.run(_cpu)
            used = sum(w1[k] - w0[k] for k in w1 if k in w0) + time.process_time() - c0
            res["batch_cores_used"] = round(used / batch_s, 2)
            assert out["fits"] == n_fits and out["failed"] == 0
            res.update(batch_s=round(batch_s, 2), batch_fits_per_s=round(n_fits / batch_s, 3),
                       fit_speedup_2_workers=round(serial_s / batch_s, 2))
            # overhead per task: trivial tasks, in a burst and one after another
            n = 400
            t0 = time.perf_counter()
            cl.client.gather(cl.client.map(_noop, range(n), pure=False))
            res["overhead_ms_per_task_burst"] = round(1e3 * (time.perf_counter() - t0) / n, 3)
            t0 = time.perf_counter()
            for i in range(50):
                cl.client.submit(_noop, i, pure=False).result()
            res["overhead_ms_per_task_roundtrip"] = round(1e3 * (time.perf_counter() - t0) / 50, 3)
            layer = Layer(mua=0.1, mus=10.0, g=0.9, n=1.4)
            cl.client.run(_warm)  # numba's kernels loaded in every worker
            t0 = time.perf_counter()
            r2 = simulate_on(cl.client, layer, photons=a.photons, seed=1, log=devnull)
            res["mc_photons_per_s_2_workers"] = round(r2.photons / (time.perf_counter() - t0))
        with connect(None, workers=1, dashboard=None, log=devnull) as cl:
            # one worker, one numba thread: the per-core rate the two workers are compared with
            cl.client.run(_warm)
            t0 = time.perf_counter()
            r1 = simulate_on(cl.client, layer, photons=a.photons, seed=1, threads=1, log=devnull)
            res["mc_photons_per_s_1_worker"] = round(r1.photons / (time.perf_counter() - t0))
        assert r1.Rd == r2.Rd  # the same batches, the same seeds
        simulate(layer, photons=20_000, seed=1, threads=1)
        s1 = simulate(layer, photons=a.photons, seed=1, threads=1)
        res["mc_photons_per_s_serial_1_thread"] = round(s1.photons / s1.seconds)
        res["mc_speedup_2_workers"] = round(res["mc_photons_per_s_2_workers"] / res["mc_photons_per_s_1_worker"], 2)
    finally:
        devnull.close()
        shutil.rmtree(tmp, ignore_errors=True)
    if a.json:
        print(json.dumps(res))
    else:
        print(f"PSF fits: {res['fits']} fits over {res['sessions']} sessions on {res['cores']} core(s): serial "
              f"{res['serial_s']} s ({res['serial_fits_per_s']} fits/s), 2 workers {res['batch_s']} s "
              f"({res['batch_fits_per_s']} fits/s): {res['fit_speedup_2_workers']}x (target >= 1.8x); cores used "
              f"(CPU s / wall s) serial {res['serial_cores_used']}, batch {res['batch_cores_used']} (workers and "
              f"client); cluster start-up {res['cluster_start_s']} s apart")
        print(f"Monte Carlo: {res['mc_photons_per_s_1_worker']} photons/s with 1 worker, "
              f"{res['mc_photons_per_s_2_workers']} with 2 ({res['mc_speedup_2_workers']}x); serial 1 thread "
              f"{res['mc_photons_per_s_serial_1_thread']} photons/s")
        print(f"overhead per task: {res['overhead_ms_per_task_burst']} ms in a burst of 400, "
              f"{res['overhead_ms_per_task_roundtrip']} ms one after another (submit to result)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
