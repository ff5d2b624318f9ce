"""Monte Carlo on a Dask cluster (``labrig sim mc --scheduler``; install ``labrig[distributed]``).

:func:`simulate` is :func:`labrig.sim.montecarlo.simulate` with its photon batches run by the cluster's workers
(:func:`mc_batches`, one range of batches per task). Batch ``b`` keeps its seed, SeedSequence(seed,
spawn_key=(b,)), and the tallies are summed in batch order by the same assembly, so the result is the serial
run's for the same seed and batch size, on any number of workers.
"""

from __future__ import annotations

import math
import time
from typing import Any, TextIO

from labrig.batch import Progress, import_distributed
from labrig.errors import ConfigError


def mc_batches(layers: list[Any], n_above: float, n_below: float, seed: int, first: int, count: int, per: int,
               edges: Any, record: int, waist: float, threads: int | None,
               estimator: tuple[float | None, float, int] | None = None) -> tuple[Any, Any, Any, list[Any], float]:
    """Batches ``first .. first + count - 1`` of :func:`labrig.sim.montecarlo.simulate`'s run, seeded as there
    (SeedSequence(seed, spawn_key=(b,))): (scalars, R(r) tallies, T(r) tallies, exit records, seconds).
    ``estimator``: (roulette threshold, roulette chance, expected exit 0/1), default simulate's."""
    import numpy as np

    from labrig.sim import _mc_kernel as k
    from labrig.sim.montecarlo import _Threads, batch_seeds, estimator_options, resolve_threads, roulette_array

    w_roul, p_roul, exp_exit = estimator if estimator is not None else estimator_options()[:3]

    zb = np.zeros(len(layers) + 1)
    zb[1:] = np.cumsum([la.thickness for la in layers])
    mua = np.array([la.mua for la in layers], dtype=np.float64)
    mus = np.array([la.mus for la in layers], dtype=np.float64)
    gg = np.array([la.g for la in layers], dtype=np.float64)
    nn = np.array([la.n for la in layers], dtype=np.float64)
    nr = max(edges.size - 1, 0)
    seeds = batch_seeds(seed, first, count)
    scal = np.zeros((count, 7))
    rr = np.zeros((count, nr))
    tr = np.zeros((count, nr))
    rec = np.zeros((count, int(record), k.REC_FIELDS))
    nrec = np.zeros(count, dtype=np.int64)
    with _Threads(resolve_threads(threads)):
        t0 = time.perf_counter()
        k.run_layered(seeds, np.int64(per), zb, mua, mus, gg, nn, float(n_above), float(n_below), 0.5 * waist, edges,
                      scal, rr, tr, rec, nrec, roulette_array(layers, w_roul), float(p_roul), np.int64(exp_exit))
        seconds = time.perf_counter() - t0
    return scal, rr, tr, [rec[b, : nrec[b]] for b in range(count)], seconds


def simulate(client: Any, layers: Any, *, n_above: float = 1.0, n_below: float = 1.0, photons: int | None = None,
             target_error: float | None = None, max_photons: int | None = None, seed: int = 0, radial_bins: int = 0,
             r_max: float | None = None, record: int = 0, beam_waist_mm: float = 0.0,
             batch_photons: int | None = None, threads: int | None = None, tasks_per_worker: int = 4,
             log: TextIO | None = None, roulette: tuple[float, float] | None = None,
             exit_scoring: str = "expected", target_on: str = "Rd") -> Any:
    """:func:`labrig.sim.montecarlo.simulate` with its photon batches run on the cluster's workers.

    The batches keep their seeds and are summed in batch order, so the result equals the serial run's (same
    seed and ``batch_photons``): by photon count; and to a target error too, since the rounds are sized and the
    stop is decided round by round as serially (:func:`labrig.sim.montecarlo.next_round`), each round's batches
    split over the workers. ``threads``: numba threads per task (default the worker's NUMBA_NUM_THREADS).
    ``seconds`` is the wall time."""
    import numpy as np

    from labrig.sim import montecarlo as mc

    distributed = import_distributed()
    if isinstance(layers, mc.Layer):
        layers = [layers]
    layers = list(layers)
    if not layers or not all(isinstance(la, mc.Layer) for la in layers):
        raise ConfigError("layers must be a Layer or a non-empty sequence of Layer objects.", source="layers")
    if math.isinf(layers[-1].thickness) and layers[-1].mua <= 0.0:
        raise ConfigError("the semi-infinite bottom layer has mua = 0, where photons can wander for unbounded "
                          "time; give it mua > 0 (e.g. 1e-4 /mm) or a finite thickness.", source="mua")
    for i, la in enumerate(layers[:-1]):
        if math.isinf(la.thickness):
            raise ConfigError(f"layer {i} is semi-infinite but is not the last layer; give it a thickness in mm.",
                              source="layers")
    n_above = mc._check_number(n_above, "n_above", lo=1.0, fix="Ambient index is >= 1 (air 1.0).")
    n_below = mc._check_number(n_below, "n_below", lo=1.0, fix="Ambient index is >= 1 (air 1.0).")
    seed = mc.check_seed(seed)
    photons, target_error, max_photons, bp = mc._budget(photons, target_error, max_photons, batch_photons)
    w_roul, p_roul, exp_exit, target_on = mc.estimator_options(roulette, exit_scoring, target_on)
    est = (w_roul, p_roul, exp_exit)
    edges = mc.radial_edges(radial_bins, r_max)
    mc.check_target_bins(target_on, target_error, edges)
    record = mc.check_int(record, "record", lo=0)
    waist = mc._check_number(beam_waist_mm, "beam_waist_mm", lo=0.0, fix="Give the 1/e^2 beam radius in mm.")
    nworkers = max(1, len(client.scheduler_info().get("workers", {})))
    t0 = time.perf_counter()
    args = (layers, float(n_above), float(n_below), seed)

    counts = [0, 0]  # tasks done, tasks sent (over all rounds, for the progress line)

    def run_round(first: int, nb: int, prog: Any) -> list[Any]:
        n_tasks = min(nb, nworkers * tasks_per_worker)
        bounds = np.linspace(first, first + nb, n_tasks + 1).round().astype(int)
        futs = [client.submit(mc_batches, *args, int(a), int(b - a), per, edges, record, waist, threads, est,
                              pure=False)
                for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
        counts[1] += len(futs)
        for _f in distributed.as_completed(futs):
            counts[0] += 1
            prog.update(counts[0], counts[1])
        return list(client.gather(futs))

    prog = Progress("Monte Carlo tasks", log)
    if photons is not None:
        nb_total = max(1, -(-photons // bp))
        per = -(-photons // nb_total)
        parts = run_round(0, nb_total, prog)
        converged = True
    else:
        per = bp
        parts = []
        done = 0
        converged = False
        rel = math.inf
        while True:
            nb = mc.next_round(done, rel, target_error, max_photons // per - done)  # type: ignore[arg-type]
            if nb == 0:
                break
            parts += run_round(done, nb, prog)
            done += nb
            rel = mc.current_error(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                                   per, target_on)
            if rel <= target_error:  # type: ignore[operator]
                converged = True
                break
        if not parts:
            raise ConfigError(f"max_photons ({max_photons}) is below one round of batches of {per} photons; raise "
                              "it or lower batch_photons.", source="max_photons")
    prog.close()
    scal = np.concatenate([p[0] for p in parts])
    rr = np.concatenate([p[1] for p in parts])
    tr = np.concatenate([p[2] for p in parts])
    recs = [r for p in parts for r in p[3]]
    return mc._assemble(scal, rr, tr, recs, per, edges, layers, n_above, time.perf_counter() - t0, converged)


