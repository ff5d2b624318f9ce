"""Many sessions, many images, many photons: labrig's work on a Dask distributed cluster (``labrig[distributed]``).

Why Dask: a well-kept distributed engine (scheduler, retries when a worker dies, a dashboard, SLURM/PBS
through dask-jobqueue) instead of one of our own. Only this module imports it, and only when a batch runs.

- :func:`connect`: an embedded ``LocalCluster`` on 127.0.0.1 (processes, one per core; each worker's numba
  threads set so workers x threads = cores), or an existing scheduler (``tcp://HOST:8786``, ``tls://...``).
- :func:`fit_sessions`: ``labrig batch fit-psf``. The client opens each session for writing (its lock is held
  from the read to the last write), reads each PSF capture's frames and darks (:func:`labrig.psf_archive.plan_fits`
  with ``defer``), ships them (not the files) to the workers, which make the profile (HDR merge, spot centre,
  radial profile: on a 640 x 480 capture more CPU than a default fit, and serial in the client before) and fit
  it (:func:`labrig.psf_archive.run_fit`), and records each result in its session
  (:func:`labrig.psf_archive.write_fit`). Same seeds and fingerprints as ``labrig fit-psf``: equal numbers on the
  same machine, and a fit already stored for the same inputs is skipped, whichever command made it. Workers
  write nothing, so a worker that dies leaves nothing half-written; its tasks run again elsewhere.
- :func:`mapper`: runs independent calls (``labrig sim phantoms --scheduler``: each image and PSF).

Elsewhere, by layer: ``labrig batch translucency`` (``labrig translucency`` per image on the workers) in
:mod:`labrig.ui.commands.batch`, and ``labrig sim mc --scheduler`` (the photon batches split over the workers,
each with its serial seed) in :mod:`labrig.sim.mc_dask`.

A Dask scheduler runs whatever code its clients send: use TLS (``tls://``) or a trusted network.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from labrig.errors import ArchiveError, ConfigError, LabrigError

#: sessions held open (locked) at once by fit_sessions: enough to keep the workers fed while the client reads
MAX_OPEN_SESSIONS = 16

#: glibc's malloc setting that Dask's nanny puts into every worker's environment before it spawns it
#: (distributed.nanny.pre-spawn-environ, 65536: freed memory goes back to the system at once). Any explicit
#: trim threshold also switches off glibc's adaptive mmap threshold (mallopt(3), M_MMAP_THRESHOLD), so each
#: array above 128 KiB is a fresh mmap, zero-filled page by page: 16 PSF fits in such a worker took ~450,000 page
#: faults (in-process ~2,000) and 1.4-1.6x their thread's CPU in-process (docs/batch.md, "Measured").
#: The embedded cluster's workers get the user's own setting, or none.
MALLOC_TRIM = "MALLOC_TRIM_THRESHOLD_"
#: the user's value, read before a cluster of this process could set it (the nanny sets it in os.environ too)
USER_MALLOC_TRIM = os.environ.get(MALLOC_TRIM)

#: Dask settings of the embedded cluster: its periodic chores, spaced out. With Dask's defaults an idle worker
#: took 4 % of a core and the client with the scheduler and nannies 5-6 % (together 13 % of one of the 2 cores
#: here, taken from the fits), with these 0.7 % and 1.4 %: the event-loop tick (20 ms, which only measures
#: how late the loop runs), the stack sampler behind the dashboard's profile page (10 ms), the system monitor
#: (500 ms) and the memory monitor (100 ms; 500 ms still stops a runaway worker within a second).
EMBEDDED_CONFIG: dict[str, str] = {
    "distributed.admin.tick.interval": "200ms",
    "distributed.worker.profile.interval": "100ms",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "500ms",
}


def import_distributed() -> Any:
    try:
        import distributed
    except ImportError as err:
        raise ConfigError(f"batch work needs Dask distributed ({err}); install labrig[distributed]",
                          source="--scheduler") from None
    return distributed


@dataclass
class Cluster:
    """A connected client and what it runs on."""

    client: Any
    workers: int
    threads: int  # numba threads per worker (0: the cluster's own setting)
    dashboard: str | None
    local: bool

    def describe(self) -> str:
        where = "embedded LocalCluster on 127.0.0.1" if self.local else f"scheduler {self.client.scheduler.address}"
        per = f" x {self.threads} numba thread(s)" if self.threads else ""
        return f"{where}: {self.workers} worker(s){per}; dashboard {self.dashboard or 'not served (needs bokeh)'}"


@contextlib.contextmanager
def connect(scheduler: str | None = None, *, workers: int | None = None, dashboard: str | None = "127.0.0.1:8787",
            log: TextIO | None = None) -> Iterator[Cluster]:
    """A Dask client: ``scheduler`` None or "local" starts an embedded LocalCluster (``workers`` processes,
    default one per core, one task each; NUMBA_NUM_THREADS = cores // workers in each; glibc's malloc as in
    this process, not Dask's trim threshold: see :data:`MALLOC_TRIM`; Dask's periodic chores spaced out:
    :data:`EMBEDDED_CONFIG`), else connects to the scheduler at that address. The dashboard link is said on
    ``log`` (stderr by default)."""
    distributed = import_distributed()
    log = sys.stderr if log is None else log
    if scheduler in (None, "", "local"):
        import logging
        import warnings

        import dask

        cores = os.cpu_count() or 1
        n = int(workers) if workers else cores
        if n < 1:
            raise ConfigError(f"--workers must be at least 1, got {n}", source="--workers")
        threads = max(1, cores // n)
        env = {name: str(threads) for name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS")}  # cores = workers x threads, BLAS too
        has_bokeh = _has("bokeh")
        if USER_MALLOC_TRIM is None:  # a cluster started before in this process left Dask's value in os.environ
            os.environ.pop(MALLOC_TRIM, None)
        else:
            os.environ[MALLOC_TRIM] = USER_MALLOC_TRIM
        cfg = {**EMBEDDED_CONFIG, f"distributed.nanny.pre-spawn-environ.{MALLOC_TRIM}": USER_MALLOC_TRIM}
        with warnings.catch_warnings(), dask.config.set(cfg):  # the nannies pass it on to the workers they start
            warnings.simplefilter("ignore", UserWarning)  # "port 8787 is in use, using another": said with the link
            cl = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                          dashboard_address=dashboard if has_bokeh else None,
                                          silence_logs=logging.ERROR, env=env)
            try:
                client = distributed.Client(cl)
            except BaseException:
                cl.close()
                raise
        try:
            c = Cluster(client, n, threads, client.dashboard_link if has_bokeh and dashboard else None, True)
            print(f"labrig batch: {c.describe()}", file=log)
            yield c
        finally:
            client.close()
            cl.close()
        return
    if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise ConfigError(f"--scheduler takes local or an address such as tcp://HOST:8786 (tls://HOST:8786 with "
                          f"TLS), not {scheduler!r}", source="--scheduler")
    try:
        client = distributed.Client(scheduler, timeout="20s")
    except OSError as err:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {err}; start one with `dask "
                          "scheduler` and workers with `dask worker ADDRESS` (see docs/batch.md)",
                          source="--scheduler") from None
    try:
        info = client.scheduler_info()
        nw = len(info.get("workers", {}))
        dash = None
        with contextlib.suppress(Exception):
            dash = client.dashboard_link
        c = Cluster(client, nw, 0, dash, False)
        print(f"labrig batch: {c.describe()}", file=log)
        if nw == 0:
            print("labrig batch: the scheduler has no workers yet; tasks wait until one joins", file=log)
        yield c
    finally:
        client.close()


def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


class Progress:
    """One line that counts tasks: rewritten in place on a terminal, else printed at each tenth."""

    def __init__(self, what: str, log: TextIO | None = None) -> None:
        self.what, self.log = what, (sys.stderr if log is None else log)
        self.tty = bool(getattr(self.log, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._said = -1

    def update(self, done: int, total: int, failed: int = 0, extra: str = "") -> None:
        line = (f"labrig batch: {self.what} {done}/{total} done" + (f", {failed} failed" if failed else "")
                + (f"; {extra}" if extra else "") + f" ({time.perf_counter() - self.t0:.0f} s)")
        if self.tty:
            print("\r" + line, end="", file=self.log, flush=True)
            return
        tenth = (10 * done) // max(total, 1)
        if tenth != self._said or done == total:
            self._said = tenth
            print(line, file=self.log, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=self.log, flush=True)


def _locked(err: Exception) -> bool:
    return "open for writing" in str(err)


# ------------------------------------------------------------------------------------------------------
# labrig batch fit-psf


@dataclass
class _Open:
    path: str
    session: Any
    out: dict[str, Any]
    remaining: int = 0
    error: str | None = None


def fit_sessions(client: Any, paths: Sequence[str], *, model: str, settings: dict[str, Any], seed: int = 0,
                 amplitude: str = "free", max_steps: int = 20000, nwalkers: int = 64,
                 gain_e_per_count: float | None = None, read_noise_e: float | None = None, n_bins: int = 40,
                 refit: bool = False, flat_capture: str | None = None, samples: Any = None,
                 white_reflectance: float | None = None, white_reflectance_sd: float | None = None,
                 texture: str = "auto", log: TextIO | None = None,
                 max_open: int = MAX_OPEN_SESSIONS, kind_optics: bool = False) -> dict[str, Any]:
    """Fit the PSF captures of many sessions on a Dask cluster, as :func:`labrig.psf_archive.fit_session` does
    each (the same fits, seeds, fingerprints and records).

    Returns ``{"sessions": [...], "fits": n, "failed": n, "seconds": s}``: per session (in the order given) its
    ``fit_session`` summary with ``status`` "done", "locked" (open in another process: not touched), "bad" (not
    a readable session with PSF captures: ``error`` says why) or "failed" (a fit's task failed, e.g. its
    workers kept dying: ``errors`` lists them; the other fits are recorded). ``kind_optics``: as fit_session's
    (model mc: each sample at its kind's g and n, a g or n in ``settings`` for all)."""
    from labrig.analysis.psf_models import get_model
    from labrig.psf_archive import FitJob, plan_fits, run_fit, write_fit
    from labrig.session import open_session

    distributed = import_distributed()
    get_model(model, **settings)  # a bad model or setting is an error before any session is opened
    t0 = time.perf_counter()
    order = list(dict.fromkeys(os.path.abspath(p) for p in paths))
    results: dict[str, dict[str, Any]] = {}
    pending = list(order)
    opened: dict[str, _Open] = {}
    jobs: dict[str, tuple[str, FitJob, int]] = {}  # future key -> (session path, job, its place in the session)
    ac = distributed.as_completed()
    prog = Progress("PSF fits", log)
    n_sub = n_done = n_failed = 0
    opts: dict[str, Any] = dict(model=model, settings=settings, seed=seed, amplitude=amplitude, max_steps=max_steps,
                nwalkers=nwalkers, gain_e_per_count=gain_e_per_count, read_noise_e=read_noise_e, n_bins=n_bins,
                refit=refit, flat_capture=flat_capture, samples=samples, white_reflectance=white_reflectance,
                white_reflectance_sd=white_reflectance_sd, texture=texture, kind_optics=kind_optics)

    def finish(o: _Open) -> None:
        o.out["fitted"] = [e for _i, e in sorted(o.out["fitted"], key=lambda ie: ie[0])]  # the serial order
        try:
            o.session.close()
        except (LabrigError, OSError) as err:
            o.out["status"], o.out["error"] = "failed", f"closing the session: {err}"
        results[o.path] = o.out
        del opened[o.path]

    def open_one(path: str) -> None:
        nonlocal n_sub
        shown = next((p for p in paths if os.path.abspath(p) == path), path)
        out: dict[str, Any] = {"session": shown, "status": "done", "fitted": [], "skipped": [], "errors": []}
        try:
            session = open_session(path, "a")
        except (ArchiveError, OSError) as err:
            out.update(status="locked" if _locked(err) else "bad", error=str(err))
            results[path] = out
            return
        o = opened[path] = _Open(path, session, out)
        try:
            for job in plan_fits(session, defer=True, **opts):  # the profiles are made on the workers
                if isinstance(job, FitJob):
                    fut = client.submit(run_fit, job, pure=False, key=f"fit-{job.fingerprint[:16]}-{n_sub}")
                    jobs[fut.key] = (path, job, o.remaining)
                    ac.add(fut)
                    o.remaining += 1
                    n_sub += 1
                else:
                    out["skipped"].append(job)
        except (LabrigError, OSError, KeyError, ValueError) as err:  # a damaged or foreign file: the rest go on
            out.update(status="bad", error=str(err))
            if o.remaining:  # fits already sent from this session are still recorded
                return
        if o.remaining == 0:
            finish(o)

    try:
        while pending or opened:
            while pending and len(opened) < max_open:
                open_one(pending.pop(0))
                prog.update(n_done, n_sub, n_failed, f"{len(results) + len(opened)}/{len(order)} sessions read")
            if not opened:
                continue
            fut = next(ac)
            path, job, place = jobs.pop(fut.key)
            o = opened[path]
            try:
                outcome = fut.result()
            except Exception as err:  # the task failed (its workers kept dying, or the fit raised)
                n_failed += 1
                o.out["status"] = "failed"
                o.out["errors"].append({"capture": job.capture, "channel": job.channel,
                                        "error": f"{type(err).__name__}: {err}"})
            else:
                o.out["fitted"].append((place, write_fit(o.session, job, outcome)))
            fut.release()
            n_done += 1
            o.remaining -= 1
            if o.remaining == 0:
                finish(o)
            prog.update(n_done, n_sub, n_failed, f"{len(results) + len(opened)}/{len(order)} sessions read")
    finally:
        prog.close()
        for o in list(opened.values()):  # interrupted: what was recorded is committed, the rest not started
            with contextlib.suppress(Exception):
                o.session.close()
    return {"sessions": [results[p] for p in order], "fits": n_done, "failed": n_failed,
            "seconds": time.perf_counter() - t0}


def mapper(client: Any, log: TextIO | None = None) -> Callable[[list[Callable[[], Any]]], list[Any]]:
    """A function that runs zero-argument calls on the cluster and returns their results in order."""
    distributed = import_distributed()

    def run(calls: list[Callable[[], Any]]) -> list[Any]:
        futs = [client.submit(c, pure=False) for c in calls]
        prog = Progress("tasks", log)
        for i, _f in enumerate(distributed.as_completed(futs)):
            prog.update(i + 1, len(futs))
        prog.close()
        return list(client.gather(futs))

    return run
