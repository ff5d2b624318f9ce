"""Monte Carlo at equal error: time to a target standard error of Rd and of R(r), labrig next to the C reference.

Photons per second say little when two programs score with different variance per photon. This benchmark
measures, for each program, the time it needs to reach

  * a relative standard error of 1 % on Rd, and
  * a median relative standard error of 2 % over R(r)'s bins, 20 equal bins out to three transport mean
    free paths, r_max = 3 / (mua + mus'),

and prints the ratios. The standard errors come from the spread of independent batches (labrig: its photon
batches, each with its own seed; the C reference bench/mcml_ref/mcml_ref.c: separate runs with their own
seeds), never from a formula. A standard error falls as 1/sqrt(N) and the time grows as N, so a run of time t
with relative error e reaches the target e* in t (e / e*)^2; each program's figure is the median of that over
interleaved repeats. Besides: labrig's stop rule (``simulate(target_error=...)``) run for real, and labrig with
MCML's estimator (roulette 1e-4 / 0.1, all-or-none exits), which separates the kernel's speed from the
variance reduction, with a check that both estimators agree within their statistics.

Columns: var/ph is the variance per photon of Rd's score from the batches, "(mom.)" the same from per-photon
moments (mean over repeats), a check on the batch figure, which is a chi^2 estimate with batches - 1 degrees of
freedom (about +-18 % for 64 batches, less in the median of the repeats). "1 core" times are CPU seconds of one thread (robust to other load on a shared machine);
"2 cores" are wall seconds of labrig with two numba threads (its photon loops), against the C reference once as
one process (MCML is single-threaded) and once as two processes side by side (their photon loops' own clocks).

    python bench/mc_equal_error.py            # about 4 minutes on 2 idle cores (three media)
    python bench/mc_equal_error.py --quick    # about 30 seconds (the first medium, fewer repeats)
    python bench/mc_equal_error.py --dask     # also labrig on 2 Dask workers (labrig sim mc --scheduler)

With ``--dask`` a row "labrig 2 Dask workers" runs the same batches and seeds as "labrig x1" (so the same
numbers, asserted) on an embedded cluster of two worker processes with one numba thread each; its wall time
includes the tasks' round trips, which short runs (``--quick``: 0.1 to 0.3 s each) feel most.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from labrig.sim.montecarlo import MCML_ROULETTE, Layer, resolve_threads, simulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mcml_ref import runner as c_ref  # bench/ is not a package; run as a script

TARGET_RD = 0.01
TARGET_RR = 0.02
NR = 20

# (name, layer, photons per batch): the first is the case (MCML comparison at 200 000 photons)
CASES = [
    ("semi-inf mua.01 mus1 g.9 n1.4", Layer(0.01, 1.0, 0.9, 1.4), 1_000),
    ("semi-inf mua1 mus9 g0 n1.5", Layer(1.0, 9.0, 0.0, 1.5), 5_000),
    ("semi-inf mua1 mus2 g.5 n1", Layer(1.0, 2.0, 0.5, 1.0), 5_000),
]


def r_max(layer: Layer) -> float:
    """Three transport mean free paths, mm."""
    return 3.0 / (layer.mua + layer.musp)


def rel_errors(rd_b: np.ndarray, rr_b: np.ndarray) -> tuple[float, float, float]:
    """(Rd, relative se of Rd, median relative se over R(r)'s bins) from per-batch estimates (rows)."""
    k = rd_b.shape[0]
    rd = float(rd_b.mean())
    rel_rd = float(rd_b.std(ddof=1) / math.sqrt(k)) / rd
    m = rr_b.mean(axis=0)
    se = rr_b.std(axis=0, ddof=1) / math.sqrt(k)
    rel = np.where(m > 0, se / np.where(m > 0, m, 1.0), np.inf)
    return rd, rel_rd, float(np.median(rel))


def to_target(seconds: float, rel: float, target: float) -> float:
    """Time to reach ``target`` from a run of ``seconds`` with relative error ``rel``: se ~ 1/sqrt(N), t ~ N."""
    return seconds * (rel / target) ** 2


def run_labrig(layer: Layer, per: int, batches: int, seed: int, threads: int, client=None, **est) -> dict:
    """labrig's run in this process, or (``client``) on a Dask cluster's workers with ``threads`` numba threads
    each (labrig.sim.mc_dask: the same batches and seeds, so the same numbers; ``cpu`` is then this process's
    only, and ``wall`` includes the tasks' round trips)."""
    t0 = time.process_time()
    kw = dict(photons=per * batches, batch_photons=per, seed=seed, threads=threads, radial_bins=NR,
              r_max=r_max(layer), **est)
    if client is None:
        res = simulate(layer, **kw)
    else:
        from labrig.sim.mc_dask import simulate as simulate_on

        with open(os.devnull, "w") as quiet:  # the progress lines are not the figures
            res = simulate_on(client, layer, log=quiet, **kw)
    cpu = time.process_time() - t0
    # per-batch Rd from its batch standard error is not needed: Rd_se_batches is the spread of the batches
    rel_rd = res.Rd_se_batches / res.Rd
    lit = res.R_r > 0
    rel_rr = float(np.median(np.where(lit, res.R_r_se / np.where(lit, res.R_r, 1.0), np.inf)))
    return {"Rd": res.Rd, "se": res.Rd_se_batches, "rel_rd": rel_rd, "rel_rr": rel_rr, "cpu": cpu,
            "wall": res.seconds, "photons": res.photons, "events": res.interactions_per_photon,
            "var_mom": res.Rd_se**2 * res.photons}


def _c_batches(exe: Path, layer: Layer, per: int, seeds: list[int]) -> list:
    return [c_ref.run(exe, layer.mua, layer.mus, layer.g, layer.n, layer.thickness, per, s, radial_bins=NR,
                      dr=r_max(layer) / NR) for s in seeds]


def run_c(exe: Path, layer: Layer, per: int, batches: int, seed: int, processes: int = 1) -> dict:
    """The C reference as ``batches`` runs of ``per`` photons with their own seeds, on ``processes`` processes
    side by side; wall = the photon loops' own wall clock (summed per process, the slowest process), so that
    starting a process per batch is not charged to it."""
    seeds = [seed * 100_003 + b for b in range(batches)]
    if processes == 1:
        runs = _c_batches(exe, layer, per, seeds)
        wall = sum(r.seconds for r in runs)
    else:
        with ThreadPoolExecutor(processes) as pool:  # each thread drives its own C process
            parts = list(pool.map(lambda ss: _c_batches(exe, layer, per, ss),
                                  [seeds[i::processes] for i in range(processes)]))
        wall = max(sum(r.seconds for r in p) for p in parts)
        runs = [r for p in parts for r in p]
    rd_b = np.array([r.Rd for r in runs])
    rr_b = np.array([r.R_r for r in runs])
    rd, rel_rd, rel_rr = rel_errors(rd_b, rr_b)
    return {"Rd": rd, "se": rel_rd * rd, "rel_rd": rel_rd, "rel_rr": rel_rr, "cpu": sum(r.cpu_seconds for r in runs),
            "wall": wall, "photons": per * batches, "events": float(np.mean([r.events for r in runs])),
            "var_mom": float(np.mean([r.Rd_se**2 * r.photons for r in runs]))}


def _median(rows: list[dict], key: str, target: float, clock: str) -> float:
    return statistics.median(to_target(r[clock], r[key], target) for r in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer batches and repeats (CI)")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved repeats (default 5, quick 3)")
    ap.add_argument("--dask", action="store_true", help="also labrig on an embedded Dask cluster of 2 workers, one "
                    "numba thread each (labrig sim mc --scheduler; needs labrig[distributed])")
    args = ap.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 5)
    batches = 32 if args.quick else 64
    cases = CASES[:1] if args.quick else CASES
    two = min(2, resolve_threads(None))
    simulate(Layer(1.0, 9.0, 0.75, 1.0, 0.2), photons=100, seed=0, radial_bins=2, r_max=1.0)  # compile first
    simulate(Layer(1.0, 9.0, 0.75, 1.0, 0.2), photons=100, seed=0, radial_bins=2, r_max=1.0, threads=1)

    up = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip() if os.path.exists("/usr/bin/uptime") \
        else ""
    print(f"labrig Monte Carlo at equal error, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}: "
          f"{os.cpu_count()} CPUs; {up}")
    print(f"targets: {100 * TARGET_RD:g} % relative se on Rd; {100 * TARGET_RR:g} % median relative se over R(r)'s "
          f"{NR} bins to 3 transport mfp; se from the spread of {batches} independent batches; medians of {repeats} "
          "interleaved repeats")
    if c_ref.find_compiler() is None:
        print("C reference skipped: no compiler (set CC or install cc/gcc/clang)")
        return 1
    tmp = tempfile.TemporaryDirectory(prefix="mcml_ref_")
    exe = c_ref.build(Path(tmp.name))
    print(f"C reference: bench/mcml_ref/mcml_ref.c built with {c_ref.find_compiler()} {' '.join(c_ref.CFLAGS)} -lm")
    mcml = {"roulette": MCML_ROULETTE, "exit_scoring": "all-or-none"}
    all_ok = True
    stack = contextlib.ExitStack()  # the embedded cluster of --dask, closed after the cases
    client = None
    if args.dask:
        from labrig.batch import connect

        client = stack.enter_context(connect(None, workers=2, dashboard=None, log=stack.enter_context(
            open(os.devnull, "w")))).client
        client.run(simulate, Layer(1.0, 9.0, 0.75, 1.0, 0.2), photons=100, seed=0, radial_bins=2, r_max=1.0,
                   threads=1)  # numba's kernels compiled or loaded in every worker
        print("labrig on Dask: an embedded LocalCluster of 2 worker processes, 1 numba thread each")
    for name, layer, per in cases:
        rows: dict[str, list[dict]] = {"C": [], "C x2": [], "lab": [], "lab x2": [], "lab mcml": [], "lab dask": []}
        for rep in range(repeats):  # interleaved, so that a burst of load elsewhere hits all alike
            seed = 1000 + rep
            rows["C"].append(run_c(exe, layer, per, batches, seed))
            rows["lab"].append(run_labrig(layer, per, batches, seed, 1))
            rows["lab mcml"].append(run_labrig(layer, per, batches, seed, 1, **mcml))
            rows["lab x2"].append(run_labrig(layer, per, batches, seed, two))
            rows["C x2"].append(run_c(exe, layer, per, batches, seed + 500, processes=2))
            if client is not None:  # the same batches and seeds as "lab": the same numbers, other clocks
                rows["lab dask"].append(run_labrig(layer, per, batches, seed, 1, client))
                assert rows["lab dask"][-1]["Rd"] == rows["lab"][-1]["Rd"]
        print()
        print(f"{name}: R(r) to {r_max(layer):.2f} mm, {per} photons per batch")
        hdr = (f"{'program':22s} {'Rd':>8s} {'se':>8s} {'events/ph':>9s} {'us/ph':>6s} {'var/ph':>7s} {'(mom.)':>7s} "
               f"{'t 1% Rd':>8s} {'t 2% R(r)':>9s} {'C/this Rd':>9s} {'C/this R(r)':>11s}")
        print(hdr)
        print("-" * len(hdr))
        c_rd = _median(rows["C"], "rel_rd", TARGET_RD, "cpu")
        c_rr = _median(rows["C"], "rel_rr", TARGET_RR, "cpu")
        cw_rd = _median(rows["C"], "rel_rd", TARGET_RD, "wall")
        cw_rr = _median(rows["C"], "rel_rr", TARGET_RR, "wall")
        for key, label, clock in (("C", "C ref, 1 core (cpu)", "cpu"), ("lab mcml", "labrig MCML est. x1", "cpu"),
                                  ("lab", "labrig x1 (cpu)", "cpu"), ("C", "C ref, 1 process wall", "wall"),
                                  ("C x2", "C ref, 2 processes", "wall"), ("lab x2", f"labrig x{two} (wall)", "wall"),
                                  ("lab dask", "labrig 2 Dask workers", "wall")):
            rr = rows[key]
            if not rr:
                continue
            t_rd = _median(rr, "rel_rd", TARGET_RD, clock)
            t_rr = _median(rr, "rel_rr", TARGET_RR, clock)
            base_rd, base_rr = (c_rd, c_rr) if clock == "cpu" else (cw_rd, cw_rr)
            rd = statistics.median(r["Rd"] for r in rr)
            se = statistics.median(r["se"] for r in rr)
            us = statistics.median(r[clock] / r["photons"] * 1e6 for r in rr)
            var = statistics.median((r["rel_rd"] * r["Rd"]) ** 2 * r["photons"] for r in rr)
            ev = statistics.median(r["events"] for r in rr)
            vm = statistics.mean(r["var_mom"] for r in rr)
            print(f"{label:22s} {rd:8.5f} {se:8.5f} {ev:9.1f} {us:6.2f} {var:7.4f} {vm:7.4f} {t_rd:8.3f} {t_rr:9.3f} "
                  f"{base_rd / t_rd:9.2f} {base_rr / t_rr:11.2f}")
        l2_rd = _median(rows["lab x2"], "rel_rd", TARGET_RD, "wall")
        l2_rr = _median(rows["lab x2"], "rel_rr", TARGET_RR, "wall")
        c2_rd = _median(rows["C x2"], "rel_rd", TARGET_RD, "wall")
        c2_rr = _median(rows["C x2"], "rel_rr", TARGET_RR, "wall")
        print(f"labrig x{two} against the C reference as 2 processes side by side (2 cores each): Rd x{c2_rd / l2_rd:.2f}, "
              f"R(r) x{c2_rr / l2_rr:.2f}")
        if rows["lab dask"]:
            ld_rd = _median(rows["lab dask"], "rel_rd", TARGET_RD, "wall")
            ld_rr = _median(rows["lab dask"], "rel_rr", TARGET_RR, "wall")
            print(f"labrig on 2 Dask workers against the C reference as 1 process (MCML is single-threaded): Rd "
                  f"x{cw_rd / ld_rd:.2f}, R(r) x{cw_rr / ld_rr:.2f}; as 2 processes: Rd x{c2_rd / ld_rd:.2f}, "
                  f"R(r) x{c2_rr / ld_rr:.2f}")
        # the new estimator against MCML's (same program) and against the C reference: within 3 standard errors
        new = rows["lab"]  # "lab x2" ran the same seeds: the same numbers (results do not depend on threads)
        old = rows["lab mcml"]
        cref = rows["C"] + rows["C x2"]

        def pooled(rs: list[dict]) -> tuple[float, float]:
            # equal weights: every run has the same photons; weighting by each run's own estimated se would
            # favour runs whose se came out low, which correlates with their Rd
            v = np.array([r["Rd"] for r in rs])
            return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))

        (m_new, s_new), (m_old, s_old), (m_c, s_c) = pooled(new), pooled(old), pooled(cref)
        z_old = (m_new - m_old) / math.hypot(s_new, s_old)
        z_c = (m_new - m_c) / math.hypot(s_new, s_c)
        ok = abs(z_old) < 3 and abs(z_c) < 3
        all_ok &= ok
        print(f"pooled Rd: labrig {m_new:.5f} +- {s_new:.5f}, labrig MCML estimator {m_old:.5f} +- {s_old:.5f} "
              f"(z {z_old:+.2f}), C {m_c:.5f} +- {s_c:.5f} (z {z_c:+.2f}): {'agree' if ok else 'DISAGREE'}")
        # the stop rule for real: photons and wall time to the target, on all threads
        for target_on, target in (("Rd", TARGET_RD), ("R_r", TARGET_RR)):
            walls, phs = [], []
            for rep in range(min(repeats, 3)):
                t0 = time.perf_counter()
                res = simulate(layer, target_error=target, target_on=target_on, seed=77 + rep, radial_bins=NR,
                               r_max=r_max(layer))
                walls.append(time.perf_counter() - t0)
                phs.append(res.photons)
            base = cw_rd if target_on == "Rd" else cw_rr
            print(f"stop rule, target {100 * target:g} % on {target_on:3s} (x{two}): median {statistics.median(phs):9.0f} "
                  f"photons in {statistics.median(walls):6.3f} s wall; C ref 1 process needs {base:6.3f} s: "
                  f"x{base / statistics.median(walls):.2f}")
    stack.close()
    load = os.getloadavg()
    print()
    print(f"load average at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (wall-clock ratios are unreliable when "
          "the load exceeds the idle cores; the 1-core CPU-time ratios much less so)")
    tmp.cleanup()
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
