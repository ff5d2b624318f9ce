"""Batch work on Dask (issue 18, item 5): PSF fits over many sessions with 2 workers against serial, Monte Carlo
photons/s and time to a target error with 1 and 2 workers, and the overhead per task. All ratios come from one
run on one machine.

    python bench/batch.py [--sessions 8] [--repeats 3] [--photons 400000] [--json] [--fits-only]
                          [--rig [--rig-sessions 8]]

The PSF sessions are small simulated spots (tests/_labrig_testing/batch_sessions.py: 64 x 64 px, 3 exposures,
two lit channels), fitted with the dipole (``FIT``; ``labrig fit-psf SESSION.h5`` itself now fits mc), 64 walkers and
the convergence stop, the figures comparable with earlier runs; this part is the
quick one (CI smoke). ``--rig`` adds, in the same run and on the same cluster, sessions as ``labrig run psf-spot
--rig sim`` makes them (make_rig_psf_session: 640 x 480 RGGB, phantom_0.5, red, green and blue lines, each
bracketed to the noise floor with its darks), where reading the frames and making each profile (HDR merge, spot
centre, radial profile) costs more CPU than the default fit: their ratio is reported beside the small one's. Serial is
labrig.psf_archive.fit_session per session in this process (labrig fit-psf); batch is labrig.batch.fit_sessions
on an embedded LocalCluster started beforehand (its start-up is reported apart). Serial and batch alternate over
``--repeats`` repetitions (fresh copies of the sessions each time), so a burst of load elsewhere hits both; the
figure is the median ratio, with the spread.

Two controls in the same run say what the figure is measured against:

* ceiling: the same fits alone (no session I/O) on two plain processes side by side against one in this process,
  which is what the machine's two cores give right now, other users' load included;
* Dask's defaults: the same batch on a LocalCluster with Dask's own settings (its MALLOC_TRIM_THRESHOLD_ in the
  workers, its periodic chores), which labrig.batch.connect changes (see MALLOC_TRIM, EMBEDDED_CONFIG there).

With ``--rig`` the ceiling is also taken on the rig-size jobs as the batch ships them (the capture as read; each
process makes the profile and fits it), whose merges and profiles are what two processes at once share most.

Each batch is accounted for: from Dask's task stream (when each task computed, on which worker) the share of
2 workers x wall each worker idled before its first fit, between fits, in the tail (done while the other still
fits) and after the last fit (its session's write and close); and the CPU by thread (the client's main thread,
which reads, writes and closes the sessions; its other threads, Dask's client and scheduler; the workers' task
threads, the profiles and fits; their other threads, Dask's worker), against the serial run's main thread.

Other processes on the machine take cores too: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import os
import shutil
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

FIT: dict[str, Any] = {"model": "dipole", "settings": {"n": 1.4, "beam_waist_mm": 0.0}, "seed": 0}
THREAD_ENV = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _noop(x: int) -> int:
    return x


def _cpu() -> float:
    return time.process_time()


def _threads_cpu() -> dict[str, float]:
    """CPU s of this process so far: its main thread, Dask's task threads (a worker's executor) and all threads."""
    import threading

    main = task = 0.0
    for t in threading.enumerate():
        if t.ident is None:
            continue
        try:
            c = time.clock_gettime(time.pthread_getcpuclockid(t.ident))
        except (OSError, ValueError):  # the thread ended meanwhile
            continue
        if t is threading.main_thread():
            main += c
        elif "Dask-Default-Threads" in t.name:
            task += c
    return {"main": main, "task": task, "all": time.process_time()}


def _timeline(stream: list[dict[str, Any]], t0: float, t1: float, workers: int) -> dict[str, float]:
    """Where the workers' time went in one batch, from Dask's task stream (each task's compute on its worker), in %
    of workers x wall: idle before each one's first fit (the client reading the first session, the dispatch),
    between fits, in the tail (a worker done while another still fits) and after the last fit (its session's
    write and close); the rest is fitting."""
    per: dict[str, list[tuple[float, float]]] = {}
    for d in stream:
        for ss in d.get("startstops", ()):
            if ss.get("action") == "compute":
                per.setdefault(str(d["worker"]), []).append((float(ss["start"]), float(ss["stop"])))
    cap = workers * (t1 - t0)
    if not per or cap <= 0:
        return {}
    last = max(b for iv in per.values() for _a, b in iv)
    before = (workers - len(per)) * (last - t0)  # a worker that got no task idled until the end
    between = tail = 0.0
    for iv in per.values():
        iv.sort()
        before += iv[0][0] - t0
        between += sum(max(0.0, b0 - a1) for (_a0, a1), (b0, _b1) in zip(iv, iv[1:], strict=False))
        tail += last - iv[-1][1]
    after = workers * (t1 - last)
    return {k: 100.0 * v / cap for k, v in (("before_first", before), ("between", between), ("tail", tail),
                                            ("after_last", after))}


def _warm_fits() -> None:
    """The fit's modules imported (in serial and in each worker before the clock starts)."""
    import labrig.analysis.psf_fit
    import labrig.analysis.psf_models
    import labrig.psf_archive  # noqa: F401


def _warm() -> None:
    from labrig.sim.montecarlo import Layer, simulate

    simulate(Layer(mua=0.1, mus=10.0, g=0.9, n=1.4), photons=5000, seed=0, threads=1)


def _fits_alone(jobs: list[Any], warm: bool = True) -> tuple[float, float]:
    """(wall s, CPU s) of run_fit over ``jobs`` in this process (the ceiling's unit of work)."""
    from labrig.psf_archive import run_fit

    if warm:
        _warm_fits()
        run_fit(jobs[0])  # first-call costs out of the clock
    t0, c0 = time.perf_counter(), time.thread_time()
    for j in jobs:
        run_fit(j)
    return time.perf_counter() - t0, time.thread_time() - c0


def _warm_jobs(jobs: list[Any]) -> None:
    """Each job run once, out of any clock (the ceiling's processes, as they start: first-call costs, the large
    frames' first merge)."""
    from labrig.psf_archive import run_fit

    _warm_fits()
    for j in jobs:
        run_fit(j)


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def _copies(fresh: list[Path], tmp: Path, tag: str) -> list[str]:
    out = []
    for i, p in enumerate(fresh):
        q = tmp / f"{tag}_{i}.h5"
        shutil.copy(p, q)
        out.append(str(q))
    return out


def _serial(paths: list[str]) -> tuple[float, float, int]:
    """(wall s, CPU s, fits) of labrig fit-psf over ``paths`` in this process."""
    w, c, n, _main = _serial_threads(paths)
    return w, c, n


def _serial_threads(paths: list[str]) -> tuple[float, float, int, float]:
    """(wall s, CPU s, fits, CPU s of the main thread: the command's own) of labrig fit-psf over ``paths``."""
    from labrig.psf_archive import fit_session

    t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
    n = sum(len(fit_session(p, **FIT)["fitted"]) for p in paths)
    return time.perf_counter() - t0, time.process_time() - c0, n, time.thread_time() - m0


def _batch(client: Any, paths: list[str], log: Any) -> tuple[float, float, int]:
    """(wall s, CPU s of the workers and this process, fits) of fit_sessions over ``paths``."""
    wall, cpu, n, _acct = _batch_accounted(client, paths, log)
    return wall, cpu, n


def _batch_accounted(client: Any, paths: list[str], log: Any) -> tuple[float, float, int, dict[str, float]]:
    """_batch, and where its time went: the workers' idle shares (:func:`_timeline`) and CPU s by thread (this
    process's main thread: reading, writing and closing the sessions; its other threads: Dask's client and
    scheduler; the workers' task threads: profiles and fits; their other threads: Dask's worker)."""
    from distributed import get_task_stream

    from labrig.batch import fit_sessions

    w0, c0 = client.run(_threads_cpu), _threads_cpu()
    with get_task_stream(client) as ts:
        t0w, t0 = time.time(), time.perf_counter()
        out = fit_sessions(client, paths, log=log, **FIT)
        wall = time.perf_counter() - t0
        t1w = time.time()
    w1, c1 = client.run(_threads_cpu), _threads_cpu()
    assert out["failed"] == 0
    dw = {k: sum(w1[w][k] - w0[w][k] for w in w1 if w in w0) for k in ("task", "all")}
    acct = {"client_main_cpu_s": c1["main"] - c0["main"], "client_other_cpu_s": (c1["all"] - c0["all"])
            - (c1["main"] - c0["main"]), "worker_task_cpu_s": dw["task"], "worker_other_cpu_s": dw["all"] - dw["task"],
            **_timeline(list(ts.data), t0w, t1w, len(w1))}
    cpu = dw["all"] + c1["all"] - c0["all"]
    return wall, cpu, out["fits"], acct


def _fit_rows(c: Any, fresh: list[Path], tmp: Path, repeats: int, tag: str, log: Any) -> list[dict[str, float]]:
    """Serial and batch over copies of ``fresh``, alternating over ``repeats``: one row per repetition."""
    rows: list[dict[str, float]] = []
    for rep in range(repeats):
        row: dict[str, float] = {}
        for which in (("serial", "batch") if rep % 2 == 0 else ("batch", "serial")):
            paths = _copies(fresh, tmp, f"{tag}{which}{rep}")
            if which == "serial":
                wall, cpu, n, main = _serial_threads(paths)
                row["serial_main_cpu_s"] = main
            else:
                wall, cpu, n, acct = _batch_accounted(c, paths, log)
                row.update(acct)
            row.update({f"{which}_s": wall, f"{which}_cpu_s": cpu, "fits": n})
        row["ratio"] = row["serial_s"] / row["batch_s"]
        rows.append(row)
    return rows


def _summary(rows: list[dict[str, float]]) -> dict[str, Any]:
    ratios = [r["ratio"] for r in rows]
    med = statistics.median
    return dict(fits=int(rows[0]["fits"]), repeats=len(rows), fit_speedup_2_workers=round(med(ratios), 2),
                fit_speedup_min=round(min(ratios), 2), fit_speedup_max=round(max(ratios), 2),
                ratios=[round(x, 2) for x in ratios],
                serial_s=round(med(r["serial_s"] for r in rows), 2), batch_s=round(med(r["batch_s"] for r in rows), 2),
                serial_cores_used=round(med(r["serial_cpu_s"] / r["serial_s"] for r in rows), 2),
                batch_cores_used=round(med(r["batch_cpu_s"] / r["batch_s"] for r in rows), 2),
                cpu_per_fit_serial=round(med(r["serial_cpu_s"] for r in rows) / rows[0]["fits"], 3),
                cpu_per_fit_batch=round(med(r["batch_cpu_s"] for r in rows) / rows[0]["fits"], 3),
                # where the batch's time went (medians over the repetitions)
                idle_pct={k: round(med(r.get(k, float("nan")) for r in rows), 1)
                          for k in ("before_first", "between", "tail", "after_last")},
                cpu_s={k: round(med(r[k] for r in rows), 2)
                       for k in ("serial_main_cpu_s", "client_main_cpu_s", "client_other_cpu_s", "worker_task_cpu_s",
                                 "worker_other_cpu_s")})


def _accounting_lines(r: dict[str, Any]) -> list[str]:
    """The summary's idle shares and CPU by thread, in words."""
    i, c = r["idle_pct"], r["cpu_s"]
    return [f"  where the batch's time went (medians): workers idle before their first fit {i['before_first']} %, "
            f"between fits {i['between']} %, in the tail (one done, the other fitting) {i['tail']} %, after the last "
            f"fit (its session's write and close) {i['after_last']} % of 2 workers x wall",
            f"  CPU s by thread: serial {c['serial_main_cpu_s']} (main thread); batch: client main thread (reading, "
            f"writing, closing) {c['client_main_cpu_s']}, client's other threads (Dask client, scheduler) "
            f"{c['client_other_cpu_s']}, workers' task threads (profiles, fits) {c['worker_task_cpu_s']}, workers' "
            f"other threads (Dask) {c['worker_other_cpu_s']}"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3, help="serial/batch repetitions, alternating [3]")
    ap.add_argument("--photons", type=int, default=400_000)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--fits-only", action="store_true", help="the PSF fits and their controls, no Monte Carlo")
    ap.add_argument("--rig", action="store_true", help="also sessions as `labrig run psf-spot --rig sim` makes them")
    ap.add_argument("--rig-sessions", type=int, default=8, help="how many with --rig [8]")
    a = ap.parse_args()

    from _labrig_testing.batch_sessions import make_psf_session, make_rig_psf_session
    from distributed import Client, LocalCluster

    from labrig.batch import MALLOC_TRIM, USER_MALLOC_TRIM, connect
    from labrig.psf_archive import FitJob, plan_fits
    from labrig.session import open_session
    from labrig.sim.mc_dask import simulate as simulate_on
    from labrig.sim.montecarlo import Layer, simulate

    res: dict[str, Any] = {"cores": os.cpu_count() or 1, "sessions": a.sessions, "load_start": _load()}
    tmp = Path(tempfile.mkdtemp(prefix="labrig-bench-batch-"))
    devnull = open(os.devnull, "w")  # the progress lines are not the figures
    try:
        fresh = [make_psf_session(tmp / f"fresh{i}.h5", i, mua=0.02 + 0.01 * (i % 5)) for i in range(a.sessions)]
        rig = [make_rig_psf_session(tmp / f"rig{i}.h5", i) for i in range(a.rig_sessions if a.rig else 0)]
        _warm_fits()
        _serial(_copies(fresh[:1], tmp, "warm"))  # the first fit's one-time costs out of the clock

        t0 = time.perf_counter()
        with connect(None, workers=2, dashboard=None, log=devnull) as cl:
            c = cl.client
            c.gather(c.map(_noop, range(4)))  # the workers are up
            c.run(_warm_fits)
            res["cluster_start_s"] = round(time.perf_counter() - t0, 2)
            _batch(c, _copies(fresh[:2], tmp, "warmb"), devnull)  # each worker's first fit out of the clock
            rows = _fit_rows(c, fresh, tmp, a.repeats, "small", devnull)
            if rig:
                _serial(_copies(rig[:1], tmp, "warmr"))  # the large frames' first merge and profile out of the clock
                _batch(c, _copies(rig[:2], tmp, "warmrb"), devnull)
                res["rig"] = _summary(_fit_rows(c, rig, tmp, a.repeats, "rig", devnull))
                res["rig"]["sessions"] = len(rig)
            # overhead per task: trivial tasks, in a burst and one after another
            n = 400
            t0 = time.perf_counter()
            c.gather(c.map(_noop, range(n), pure=False))
            res["overhead_ms_per_task_burst"] = round(1e3 * (time.perf_counter() - t0) / n, 3)
            t0 = time.perf_counter()
            for i in range(50):
                c.submit(_noop, i, pure=False).result()
            res["overhead_ms_per_task_roundtrip"] = round(1e3 * (time.perf_counter() - t0) / 50, 3)
            if not a.fits_only:
                layer = Layer(mua=0.1, mus=10.0, g=0.9, n=1.4)
                c.run(_warm)  # numba's kernels loaded in every worker
                t0 = time.perf_counter()
                r2 = simulate_on(c, layer, photons=a.photons, seed=1, log=devnull)
                res["mc_photons_per_s_2_workers"] = round(r2.photons / (time.perf_counter() - t0))
                # time to a target error: the issue's medium, 2 % median relative se over R(r)'s 20 bins to 3
                # transport mfp (bench/mc_equal_error.py's target); the rounds and the stop are the serial run's
                deep = Layer(mua=0.01, mus=1.0, g=0.9, n=1.4)
                target = dict(target_error=0.02, target_on="R_r", radial_bins=20, r_max=3.0 / (0.01 + 0.1), seed=7)
                t0 = time.perf_counter()
                e2 = simulate_on(c, deep, log=devnull, **target)  # type: ignore[arg-type]
                res["mc_target_s_2_workers"] = round(time.perf_counter() - t0, 3)
        if not a.fits_only:
            with connect(None, workers=1, dashboard=None, log=devnull) as cl:
                # one worker, one numba thread: the per-core rate the two workers are compared with
                cl.client.run(_warm)
                t0 = time.perf_counter()
                r1 = simulate_on(cl.client, layer, photons=a.photons, seed=1, threads=1, log=devnull)
                res["mc_photons_per_s_1_worker"] = round(r1.photons / (time.perf_counter() - t0))
                t0 = time.perf_counter()
                e1 = simulate_on(cl.client, deep, threads=1, log=devnull, **target)  # type: ignore[arg-type]
                res["mc_target_s_1_worker"] = round(time.perf_counter() - t0, 3)
            assert r1.Rd == r2.Rd and (e1.photons, e1.Rd) == (e2.photons, e2.Rd)  # the same batches and seeds
            res["mc_target_photons"] = e1.photons
            simulate(layer, photons=20_000, seed=1, threads=1)
            s1 = simulate(layer, photons=a.photons, seed=1, threads=1)
            res["mc_photons_per_s_serial_1_thread"] = round(s1.photons / s1.seconds)
            res["mc_speedup_2_workers"] = round(res["mc_photons_per_s_2_workers"] / res["mc_photons_per_s_1_worker"], 2)
            res["mc_target_speedup_2_workers"] = round(res["mc_target_s_1_worker"] / res["mc_target_s_2_workers"], 2)

        # control 1: Dask's own settings, the same batch next to a serial pass
        env = {k: "1" for k in THREAD_ENV}
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, silence_logs=logging.ERROR, env=env) as lc, Client(lc) as dc:
            dc.run(_warm_fits)
            _batch(dc, _copies(fresh[:2], tmp, "warmd"), devnull)
            d_wall, _cpu_d, _n = _batch(dc, _copies(fresh, tmp, "daskdefault"), devnull)
        s_wall, _cpu_s, _n = _serial(_copies(fresh, tmp, "serialdefault"))
        res["dask_defaults_ratio"] = round(s_wall / d_wall, 2)

        # control 2: the ceiling, the fits alone on two plain processes against one
        jobs: list[Any] = []
        for p in _copies(fresh, tmp, "plan"):
            with open_session(p, "a") as s:
                jobs += [j for j in plan_fits(s, **FIT) if isinstance(j, FitJob)]
        rig_jobs: list[Any] = []  # as the batch ships them: the capture read, its profile made with the fit
        for p in _copies(rig, tmp, "planrig"):
            with open_session(p, "a") as s:
                rig_jobs += [j for j in plan_fits(s, defer=True, **FIT) if isinstance(j, FitJob)]
        _warm_jobs(jobs[:1] + rig_jobs[:1])
        # two fresh processes as the embedded workers start: one thread each, glibc's malloc as in this process
        # (the LocalCluster above left Dask's MALLOC_TRIM_THRESHOLD_ in os.environ)
        saved = {k: os.environ.get(k) for k in (*THREAD_ENV, MALLOC_TRIM)}
        os.environ.update(env)
        os.environ.pop(MALLOC_TRIM, None)
        if USER_MALLOC_TRIM is not None:
            os.environ[MALLOC_TRIM] = USER_MALLOC_TRIM
        ceilings: dict[str, list[tuple[float, float, float]]] = {"small": [], "rig": []}  # (ratio, CPU s per fit
        # alone, CPU s per fit two at once)
        try:
            # each process warms itself as it starts (a warm-up task could go to either process, leaving one cold)
            with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"), initializer=_warm_jobs,
                                     initargs=(jobs[:1] + rig_jobs[:1],)) as pool:
                list(pool.map(time.sleep, [0.5, 0.5]))  # both processes started (the second while the first sleeps)
                for tag, js in (("small", jobs), ("rig", rig_jobs)):
                    if not js:
                        continue
                    halves = [js[0::2], js[1::2]]
                    for rep in range(a.repeats):  # alternating, as above
                        for which in (("one", "two") if rep % 2 == 0 else ("two", "one")):
                            if which == "one":
                                one, one_cpu = _fits_alone(js, False)
                            else:
                                parts = list(pool.map(_fits_alone, halves, [False, False]))
                                two = max(w for w, _c in parts)  # each half's own clock: the slower
                                two_cpu = sum(c for _w, c in parts)
                        ceilings[tag].append((one / two, one_cpu / len(js), two_cpu / len(js)))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        ceiling = ceilings["small"]
        res["ceiling_ratio"] = round(statistics.median(r[0] for r in ceiling), 2)
        res["ceiling_spread"] = f"{min(r[0] for r in ceiling):.2f}-{max(r[0] for r in ceiling):.2f}"
        res["ceiling_cpu_per_fit_one"] = round(statistics.median(r[1] for r in ceiling), 3)
        res["ceiling_cpu_per_fit_two"] = round(statistics.median(r[2] for r in ceiling), 3)
        if ceilings["rig"]:
            rc = ceilings["rig"]
            res["rig"].update(ceiling_ratio=round(statistics.median(r[0] for r in rc), 2),
                              ceiling_spread=f"{min(r[0] for r in rc):.2f}-{max(r[0] for r in rc):.2f}",
                              ceiling_cpu_per_fit_one=round(statistics.median(r[1] for r in rc), 3),
                              ceiling_cpu_per_fit_two=round(statistics.median(r[2] for r in rc), 3))
    finally:
        devnull.close()
        shutil.rmtree(tmp, ignore_errors=True)

    res.update(_summary(rows), load_end=_load())
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"load average at the start {res['load_start']}, at the end {res['load_end']} ({res['cores']} cores)")
    print(f"PSF fits: {res['fits']} fits over {res['sessions']} sessions, {res['repeats']} alternating repetitions: "
          f"serial {res['serial_s']} s, 2 workers {res['batch_s']} s (medians): {res['fit_speedup_2_workers']}x "
          f"(spread {res['fit_speedup_min']}-{res['fit_speedup_max']}x; target >= 1.8x); each: "
          + ", ".join(f"{x:.2f}x" for x in res["ratios"]))
    print(f"  cores used (CPU s / wall s) serial {res['serial_cores_used']}, batch {res['batch_cores_used']} (workers "
          f"and client); CPU s per fit serial {res['cpu_per_fit_serial']}, batch {res['cpu_per_fit_batch']}; "
          f"cluster start-up {res['cluster_start_s']} s apart")
    for line in _accounting_lines(res):
        print(line)
    if "rig" in res:
        r = res["rig"]
        print(f"PSF fits on rig-size sessions (640 x 480, 3 lines): {r['fits']} fits over {r['sessions']} sessions: "
              f"serial {r['serial_s']} s, 2 workers {r['batch_s']} s (medians): {r['fit_speedup_2_workers']}x (spread "
              f"{r['fit_speedup_min']}-{r['fit_speedup_max']}x); each: " + ", ".join(f"{x:.2f}x" for x in r["ratios"]))
        print(f"  cores used serial {r['serial_cores_used']}, batch {r['batch_cores_used']}; CPU s per fit (reading "
              f"and profile included) serial {r['cpu_per_fit_serial']}, batch {r['cpu_per_fit_batch']}")
        for line in _accounting_lines(r):
            print(line)
        print(f"  control: these jobs alone (the capture as read; profile and fit, no session I/O) on 2 plain processes "
              f"{r['ceiling_ratio']}x one (spread {r['ceiling_spread']}), CPU s per job {r['ceiling_cpu_per_fit_one']} "
              f"alone, {r['ceiling_cpu_per_fit_two']} two at once")
    print(f"  controls: the fits alone (no session I/O) on 2 plain processes {res['ceiling_ratio']}x one (spread "
          f"{res['ceiling_spread']}; what the cores give now), CPU s per fit {res['ceiling_cpu_per_fit_one']} alone, "
          f"{res['ceiling_cpu_per_fit_two']} two at once; the batch on a LocalCluster with Dask's default settings "
          f"{res['dask_defaults_ratio']}x serial")
    if a.fits_only:
        print(f"overhead per task: {res['overhead_ms_per_task_burst']} ms in a burst of 400, "
              f"{res['overhead_ms_per_task_roundtrip']} ms one after another (submit to result)")
        return 0
    print(f"Monte Carlo: {res['mc_photons_per_s_1_worker']} photons/s with 1 worker, "
          f"{res['mc_photons_per_s_2_workers']} with 2 ({res['mc_speedup_2_workers']}x); serial 1 thread "
          f"{res['mc_photons_per_s_serial_1_thread']} photons/s")
    print(f"  to 2 % on R(r) (mua 0.01, mus 1, g 0.9, n 1.4; {res['mc_target_photons']} photons, the same with 1 and "
          f"2): {res['mc_target_s_1_worker']} s with 1 worker, {res['mc_target_s_2_workers']} s with 2 "
          f"({res['mc_target_speedup_2_workers']}x)")
    print(f"overhead per task: {res['overhead_ms_per_task_burst']} ms in a burst of 400, "
          f"{res['overhead_ms_per_task_roundtrip']} ms one after another (submit to result)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
