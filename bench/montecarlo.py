"""How fast and how accurate is labrig's Monte Carlo light transport?

Prints, for a fixed set of media, the error of Rd (and Tt) against a reference (published table or Prahl's
adding-doubling, iadpython) as the photon count grows, then photons per second next to two baselines measured
in the same run on the same machine: a C reference of MCML on one core, and the same algorithm in plain
interpreted Python. Then the cost of rendering one numerical phantom at 128 x 64 pixels.

The C reference (bench/mcml_ref/mcml_ref.c) stands in for the classic single-threaded mcml.c of Wang, Jacques
& Zheng (1995), whose source is not on any package registry this machine reaches. It is a re-implementation
of the MCML algorithm for one layer written from the paper and the MCML manual (not a copy of mcml.c), compiled
here at run time with the system C compiler at -O2 (no -march, no -ffast-math); it uses xoshiro256+, the
generator labrig uses, where mcml.c uses ran3; it scores no A(r, z) grid, so it does less work per photon
than mcml.c. labrig's numba kernel is compiled by LLVM for this machine's CPU (FMA included), the C
reference for the compiler's generic target, as mcml.c is usually built. The C reference's Rd and Tt are
checked against labrig's (within 3 combined standard errors) and against the reference values, so the
throughput comparison is between two programs that compute the same thing. Without a C compiler the
script says "C reference skipped: no compiler" and goes on.

Photons per second compare unequal work since labrig's default estimator (roulette by transport length,
expected exit scoring; docs/physics.md §6) ends its packets after fewer interactions than MCML's: the fair
comparison, the time to a given standard error of Rd and R(r), is bench/mc_equal_error.py.

    python bench/montecarlo.py            # about 2 minutes on 2 idle cores
    python bench/montecarlo.py --quick    # about 15 seconds
"""

from __future__ import annotations

import argparse
import math
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from labrig.sim.mc_phantom import render_phantom, wrinkle_cuts
from labrig.sim.montecarlo import Layer, resolve_threads, simulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mcml_ref import runner as c_ref  # bench/ is not a package; run as a script


def _adding_doubling(mua: float, mus: float, g: float, n: float, d: float) -> tuple[float, float] | None:
    """(Rd excluding specular, Tt) from iadpython with 16 quadrature points, or None without iadpython."""
    try:
        import iadpython as iad
    except ImportError:
        return None
    sample = iad.Sample(a=mus / (mua + mus), b=(mua + mus) * d, g=g, d=d, n=n, n_above=1.0, n_below=1.0,
                        quad_pts=16)
    ur1, ut1, _, _ = sample.rt()
    rsp = ((n - 1.0) / (n + 1.0)) ** 2
    return float(ur1) - rsp, float(ut1)


# (name, layer, reference (Rd, Tt) or None for adding-doubling, source, photon counts)
MEDIA = [
    ("semi-inf mua.01 mus1 g.9 n1.4", Layer(0.01, 1.0, 0.9, 1.4), None, "adding-doubling (d=1000 mm)",
     [10_000, 100_000, 400_000]),
    ("slab mua1 mus9 g.75 n1 d.2", Layer(1.0, 9.0, 0.75, 1.0, 0.2), (0.09739, 0.66096),
     "van de Hulst / MCML Table 6.1", [100_000, 1_000_000, 4_000_000]),
    ("semi-inf mua1 mus9 g0 n1.5", Layer(1.0, 9.0, 0.0, 1.5), (0.2600 - 0.04, 0.0),
     "Giovanelli / MCML Table 6.2", [100_000, 1_000_000, 2_000_000]),
    ("slab mua.2 mus10 g.9 n1.4 d1", Layer(0.2, 10.0, 0.9, 1.4, 1.0), None, "adding-doubling",
     [10_000, 100_000, 400_000]),
]


def _reference(layer: Layer, ref: tuple[float, float] | None) -> tuple[float, float] | None:
    if ref is not None:
        return ref
    d = 1000.0 if math.isinf(layer.thickness) else layer.thickness
    return _adding_doubling(layer.mua, layer.mus, layer.g, layer.n, d)


def python_mcml(layer: Layer, photons: int, seed: int) -> tuple[float, float, float]:
    """Baseline: the same MCML algorithm, one photon at a time, in plain Python (one layer, ambient n=1).

    Returns (Rd, Tt, seconds).
    """
    rng = random.Random(seed)
    mua, mus, g, n, d = layer.mua, layer.mus, layer.g, layer.n, layer.thickness
    mut = mua + mus
    rsp = ((n - 1) / (n + 1)) ** 2
    rd = tt = 0.0
    t0 = time.perf_counter()
    for _ in range(photons):
        z, ux, uy, uz, w = 0.0, 0.0, 0.0, 1.0, 1.0 - rsp
        while True:
            s = -math.log(1.0 - rng.random()) / mut
            db = (d - z) / uz if uz > 0 else (-z / uz if uz < 0 else math.inf)
            if s >= db:  # boundary (the rest of the step is dropped: equivalent for one layer, memoryless)
                z = d if uz > 0 else 0.0
                ca1 = abs(uz)
                sa2 = n * math.sqrt(max(0.0, 1 - ca1 * ca1))
                if sa2 >= 1.0:
                    r = 1.0
                else:
                    ca2 = math.sqrt(1 - sa2 * sa2)
                    rs = (n * ca1 - ca2) / (n * ca1 + ca2)
                    rp = (ca1 - n * ca2) / (ca1 + n * ca2)
                    r = 0.5 * (rs * rs + rp * rp)  # Fresnel, unpolarized (Hecht eqs. 4.42-4.43)
                if rng.random() <= r:
                    uz = -uz
                    continue
                if uz < 0:
                    rd += w
                else:
                    tt += w
                break
            z += s * uz
            w *= mus / mut
            if g == 0.0:
                cost = 2 * rng.random() - 1
            else:
                tmp = (1 - g * g) / (1 - g + 2 * g * rng.random())
                cost = max(-1.0, min(1.0, (1 + g * g - tmp * tmp) / (2 * g)))
            sint = math.sqrt(1 - cost * cost)
            psi = 2 * math.pi * rng.random()
            cp, sp = math.cos(psi), math.sin(psi)
            if abs(uz) > 1 - 1e-12:
                ux, uy, uz = sint * cp, sint * sp, (cost if uz > 0 else -cost)
            else:
                tq = math.sqrt(1 - uz * uz)
                ux, uy, uz = (sint * (ux * uz * cp - uy * sp) / tq + ux * cost,
                              sint * (uy * uz * cp + ux * sp) / tq + uy * cost, -sint * cp * tq + uz * cost)
            if w < 1e-4:
                if rng.random() <= 0.1:
                    w /= 0.1
                else:
                    break
    return rd / photons, tt / photons, time.perf_counter() - t0


def _build_c_reference(workdir: str) -> Path | None:
    """Compile the C reference into ``workdir``; None (with the reason printed) when it cannot be built."""
    if c_ref.find_compiler() is None:
        print("C reference skipped: no compiler (set CC or install cc/gcc/clang)")
        return None
    try:
        exe = c_ref.build(Path(workdir))
    except RuntimeError as err:
        print(f"C reference skipped: {err}")
        return None
    print(f"C reference: {c_ref.SOURCE.relative_to(Path(__file__).resolve().parent.parent)} built with "
          f"{c_ref.find_compiler()} {' '.join(c_ref.CFLAGS)} -lm")
    return exe


def _c_run(exe: Path, layer: Layer, photons: int, seed: int, radial_bins: int = 0,
           dr: float = 0.0) -> c_ref.RefResult:
    return c_ref.run(exe, layer.mua, layer.mus, layer.g, layer.n, layer.thickness, photons, seed,
                     radial_bins=radial_bins, dr=dr)


def _z(a: float, sa: float, b: float, sb: float) -> float:
    """Difference of two independent estimates in combined standard errors (0 when both are exact)."""
    se = math.hypot(sa, sb)
    return (a - b) / se if se > 0 else (0.0 if a == b else math.inf)


def _agreement(exe: Path, name: str, layer: Layer, photons: int) -> bool:
    """C reference and labrig at the same photon count (independent random streams): Rd, Tt and R(r)."""
    r_max = 3.0 / (layer.mua + layer.musp)  # three transport mean free paths
    nr = 20
    lab = simulate(layer, photons=photons, seed=2024, radial_bins=nr, r_max=r_max)
    ref = _c_run(exe, layer, lab.photons, seed=2024, radial_bins=nr, dr=r_max / nr)
    z_rd = _z(lab.Rd, lab.Rd_se, ref.Rd, ref.Rd_se)
    z_tt = _z(lab.Tt, lab.Tt_se, ref.Tt, ref.Tt_se)
    se_r = np.hypot(lab.R_r_se, ref.R_r_se)
    lit = se_r > 0  # bins that some photon reached
    z_r = (lab.R_r[lit] - ref.R_r[lit]) / se_r[lit]
    ok = abs(z_rd) < 3 and abs(z_tt) < 3
    print(f"{name:32s} {lab.photons:9d} {lab.Rd:8.5f} {ref.Rd:8.5f} {z_rd:+6.2f} {lab.Tt:8.5f} {ref.Tt:8.5f} "
          f"{z_tt:+6.2f} {float(np.max(np.abs(z_r))):8.2f} {float(np.mean(z_r**2)):7.2f} "
          f"{'yes' if ok else 'NO':>6s}")
    return ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small photon counts (CI)")
    args = ap.parse_args(argv)
    py_photons = 300 if args.quick else 2_000
    repeats = 3 if args.quick else 5
    top = resolve_threads(None)
    two = min(2, top)
    simulate(Layer(1.0, 9.0, 0.75, 1.0, 0.2), photons=100, seed=0)  # compile (or load the cache) first

    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    print(f"labrig Monte Carlo benchmark: {os.cpu_count()} CPUs, numba threads up to {top}, load average at "
          f"start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (speed ratios are unreliable when the load exceeds "
          f"the idle cores)")
    tmp = tempfile.TemporaryDirectory(prefix="mcml_ref_")
    exe = _build_c_reference(tmp.name)
    print()
    print("1) error against photon count (all threads); err = |Rd - ref|, z = err / Rd_se (mostly < 2)")
    hdr = (f"{'medium':32s} {'method':10s} {'photons':>9s} {'Rd':>8s} {'Rd_se':>8s} {'err':>8s} {'z':>5s} "
           f"{'Tt':>8s} {'Tt_se':>8s} {'Tt err':>8s}")
    print(hdr)
    print("-" * len(hdr))
    speed_rows = []
    for name, layer, ref, source, counts in MEDIA:
        if args.quick:
            counts = [c // 10 for c in counts[:2]]
        rt = _reference(layer, ref)
        rd_ref, tt_ref = rt if rt is not None else (math.nan, math.nan)
        for k in counts:
            res = simulate(layer, photons=k, seed=42)
            err = abs(res.Rd - rd_ref)
            print(f"{name:32s} {'numba':10s} {res.photons:9d} {res.Rd:8.5f} {res.Rd_se:8.5f} {err:8.5f} "
                  f"{err / res.Rd_se:5.1f} {res.Tt:8.5f} {res.Tt_se:8.5f} {abs(res.Tt - tt_ref):8.5f}")
        if exe is not None:
            cr = _c_run(exe, layer, counts[-1], seed=42)
            err = abs(cr.Rd - rd_ref)
            print(f"{name:32s} {'C ref':10s} {cr.photons:9d} {cr.Rd:8.5f} {cr.Rd_se:8.5f} {err:8.5f} "
                  f"{err / cr.Rd_se:5.1f} {cr.Tt:8.5f} {cr.Tt_se:8.5f} {abs(cr.Tt - tt_ref):8.5f}")
        py_rd, py_tt, _ = python_mcml(layer, py_photons, seed=42)
        py_se = math.sqrt(max(py_rd * (1 - py_rd), 0.0) / py_photons)  # binomial bound on the error
        err = abs(py_rd - rd_ref)
        print(f"{name:32s} {'python':10s} {py_photons:9d} {py_rd:8.5f} {py_se:8.5f} {err:8.5f} "
              f"{err / py_se:5.1f} {py_tt:8.5f} {'':8s} {abs(py_tt - tt_ref):8.5f}")
        print(f"{'':32s} reference Rd {rd_ref:.5f}, Tt {tt_ref:.5f}: {source}")
        speed_rows.append((name, layer, counts[-1] // (4 if not args.quick else 1)))

    all_ok = True
    if exe is not None:
        print()
        print("2) sanity check of the C reference: labrig (numba) and C at the same photon count, independent random")
        print("   streams; z in combined standard errors; R(r): 20 bins to three transport mean free paths")
        hdr = (f"{'medium':32s} {'photons':>9s} {'Rd lab':>8s} {'Rd C':>8s} {'z':>6s} {'Tt lab':>8s} {'Tt C':>8s} "
               f"{'z':>6s} {'R(r)max|z|':>8s} {'mean z2':>7s} {'|z|<3':>6s}")
        print(hdr)
        print("-" * len(hdr))
        for name, layer, _ref, _source, counts in MEDIA:
            k = counts[-1] // 10 if args.quick else counts[-1]
            all_ok &= _agreement(exe, name, layer, k)
        print(f"C reference agrees with labrig within 3 combined standard errors on Rd and Tt: "
              f"{'yes, every medium' if all_ok else 'NO (see above)'}")

    print()
    print(f"3) speed, best of {repeats} runs (each repeat runs C, numba x1, numba x{two} back to back): photons per")
    print("   second of the photon loops (wall clock), and ratios; C ref = one core, no threads; labrig's estimator")
    print("   does fewer interactions per photon (events/ph): time at equal error is bench/mc_equal_error.py")
    hdr = (f"{'medium':32s} {'photons':>9s} {'events/ph':>9s} {'C ref':>9s} {'numba x1':>9s} {f'numba x{two}':>9s} "
           f"{'python':>7s} {'x1/C':>5s} {f'x{two}/C':>5s} {f'x{two}/x1':>5s} {'x1/python':>9s} {'Mev/s x1':>8s}")
    print(hdr)
    print("-" * len(hdr))
    for name, layer, k in speed_rows:
        def rate(threads: int, layer=layer, k=k) -> float:
            res = simulate(layer, photons=k, seed=7, threads=threads)
            return res.photons / res.seconds

        def c_rate(layer=layer, k=k) -> float:
            assert exe is not None
            cr = _c_run(exe, layer, k, seed=7)
            return cr.photons / cr.seconds

        def py_rate(layer=layer) -> float:
            _, _, sec = python_mcml(layer, py_photons, seed=7)
            return py_photons / sec

        ev = simulate(layer, photons=min(k, 20_000), seed=7).interactions_per_photon
        rc = r1 = r2 = 0.0
        for _ in range(repeats):  # interleaved, so that a burst of load elsewhere hits all three alike
            if exe is not None:
                rc = max(rc, c_rate())
            r1 = max(r1, rate(1))
            r2 = max(r2, rate(two))
        rp = max(py_rate() for _ in range(2))
        c_txt = f"{rc:9.0f}" if exe is not None else f"{'-':>9s}"
        q1 = f"{r1 / rc:5.2f}" if exe is not None else f"{'-':>5s}"
        q2 = f"{r2 / rc:5.2f}" if exe is not None else f"{'-':>5s}"
        print(f"{name:32s} {k:9d} {ev:9.1f} {c_txt} {r1:9.0f} {r2:9.0f} {rp:7.0f} {q1} {q2} {r2 / r1:5.2f} "
              f"{r1 / rp:9.0f} {r1 * ev / 1e6:8.1f}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    print(f"load average after the speed table: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    tmp.cleanup()

    # phantom rendering cost, for the paper's experiment (5 phantoms at 128 x 64); baseline: the analog camera
    geo = wrinkle_cuts(6.4, shape="V")
    k = 20_000 if args.quick else 100_000
    print()
    print("4) numerical phantom, 128 x 64 pixels of 0.05 mm, three V cuts, all threads; 'nee' (next-event part +")
    print("   analog tail) against the analog 10-degree cone camera at the same photon count")
    print(f"{'phantom medium':26s} {'estimator':9s} {'photons':>9s} {'seconds':>8s} {'ph/s':>9s} {'median rel se':>14s} "
          f"{'photons to equal se':>20s}")
    for mus in (20.0, 5.0):
        med = Layer(0.02, mus, 0.8, 1.4)
        rels = {}
        for est in ("nee", "cone"):
            img = render_phantom(med, geo, 0.05, (64, 128), k, seed=1, estimator=est)
            lit = img.image > 0
            rels[est] = float(np.median(img.se[lit] / img.image[lit]))
            label = f"mua.02 mus{mus:g} g.8 n1.4"
            # photons needed by the analog camera to reach the next-event error: N (se_cone / se_nee)^2
            need = "" if est == "nee" else f"{img.photons * (rels['cone'] / rels['nee']) ** 2:20.0f}"
            print(f"{label:26s} {est:9s} {img.photons:9d} {img.seconds:8.2f} {img.photons / img.seconds:9.0f} "
                  f"{rels[est]:14.3f} {need}")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
