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
               edges: Any, record: int, waist: float, threads: int | None) -> tuple[Any, Any, Any, list[Any], float]:
    """Batches ``first .. first + count - 1`` of :func:`labrig.sim.montecarlo.simulate`'s run, seeded as there
    (SeedSequence(seed, spawn_key=(b,))): (scalars, R(r) tallies, T(r) tallies, exit records, seconds)."""
    import numpy as np

    from labrig.sim import _mc_kernel as k
    from labrig.sim.montecarlo import _Threads, batch_seeds, resolve_threads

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
                      scal, rr, tr, rec, nrec)
        seconds = time.perf_counter() - t0
    return scal, rr, tr, [rec[b, : nrec[b]] for b in range(count)], seconds


def simulate(client: Any, layers: Any, *, n_above: float = 1.0, n_below: float = 1.0, photons: int | None = None,
             target_error: float | None = None, max_photons: int | None = None, seed: int = 0, radial_bins: int = 0,
             r_max: float | None = None, record: int = 0, beam_waist_mm: float = 0.0,
             batch_photons: int | None = None, threads: int | None = None, tasks_per_worker: int = 4,
             log: TextIO | None = None) -> Any:
    """:func:`labrig.sim.montecarlo.simulate` with its photon batches run on the cluster's workers.

    The batches keep their seeds and are summed in batch order, so the result equals the serial run's (same
    seed and ``batch_photons``): by photon count; and to a target error too, since the stop is decided round
    by round as serially (rounds sent ahead of the stop are dropped). ``threads``: numba threads per task (default
    the worker's NUMBA_NUM_THREADS). ``seconds`` is the wall time."""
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
    edges = mc.radial_edges(radial_bins, r_max)
    record = mc.check_int(record, "record", lo=0)
    waist = mc._check_number(beam_waist_mm, "beam_waist_mm", lo=0.0, fix="Give the 1/e^2 beam radius in mm.")
    nworkers = max(1, len(client.scheduler_info().get("workers", {})))
    t0 = time.perf_counter()
    args = (layers, float(n_above), float(n_below), seed)
    if photons is not None:
        nb_total = max(1, -(-photons // bp))
        per = -(-photons // nb_total)
        n_tasks = min(nb_total, nworkers * tasks_per_worker)
        bounds = np.linspace(0, nb_total, n_tasks + 1).round().astype(int)
        futs = [client.submit(mc_batches, *args, int(a), int(b - a), per, edges, record, waist, threads, pure=False)
                for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
        prog = Progress("Monte Carlo tasks", log)
        for i, _f in enumerate(distributed.as_completed(futs)):
            prog.update(i + 1, len(futs))
        prog.close()
        parts = client.gather(futs)
        converged = True
    else:
        per = bp
        ahead = nworkers * 2
        futs, parts = [], []
        nxt = 0
        converged = False
        tot = np.zeros(7)
        while True:
            while len(futs) < ahead:
                futs.append(client.submit(mc_batches, *args, nxt, mc.ROUND_BATCHES, per, edges, record, waist, threads,
                                          pure=False))
                nxt += mc.ROUND_BATCHES
            part = futs.pop(0).result()
            parts.append(part)
            tot += part[0].sum(axis=0)
            n_done = len(parts) * mc.ROUND_BATCHES * per
            rd = tot[0] / n_done
            se = float(np.sqrt(max(tot[1] / n_done - rd * rd, 0.0) / n_done))
            if rd > 0.0 and se / rd <= target_error:
                converged = True
                break
            if n_done + mc.ROUND_BATCHES * per > max_photons:
                break
        client.cancel(futs)
    scal = np.concatenate([p[0] for p in parts])
    rr = np.concatenate([p[1] for p in parts])
    tr = np.concatenate([p[2] for p in parts])
    recs = [r for p in parts for r in p[3]]
    return mc._assemble(scal, rr, tr, recs, per, edges, layers, n_above, time.perf_counter() - t0, converged)


