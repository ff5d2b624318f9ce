"""How long does pigment separation take on a 12-megapixel image, next to the density transform alone?

Run: ``python bench/separation.py`` (``--size 2000x1500`` for a quicker run, ``--repeat N``).

Synthetic skin of known truth (density model of docs/physics.md §2: Laplacian melanin, uniform hemoglobin,
strong smooth shading, bias, noise) is rendered to a linear diffuse image (float32). Rows, all measured in
this run:

* density transform ``density(diffuse, white)`` (the reference cost: target, separation <= 2x this);
* ``separate(d)``: region search and basis estimate on subsamples, then B^-1 over all pixels in float32;
  the same split into its estimate and its apply step;
* baseline apply in float64 (error of float32: largest absolute component difference);
* baseline estimate on *all* skin pixels of the whole frame (no subsample, no region search) with the
  closed-form cumulant contrast (the cheapest full-data ICA here), error in degrees against the truth.

The error column gives the basis error in degrees against the true b_M, b_H (or the float32 error), and
the correlation of the recovered maps with the true ones.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from labrig.analysis import density as dens
from labrig.analysis import separation as sep


def timed(fn, repeat: int):
    """Best CPU time (this process, all threads) of ``repeat`` runs, and the result of the last run.

    CPU time rather than wall time: the bench machine is shared, and wall time then measures the load.
    """
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def synthetic_skin(height: int, width: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    cm = (0.3 + 0.07 * rng.laplace(size=(height, width))).astype(np.float32)
    ch = (0.3 + 0.17 * rng.uniform(-1, 1, (height, width))).astype(np.float32)
    yy, xx = np.ogrid[0:height, 0:width]
    r2 = ((yy - height / 2) ** 2 + (xx - width / 2) ** 2) / (height / 2) ** 2
    cs = (0.2 + 0.8 * r2).astype(np.float32)
    B = sep.basis_matrix(sep.DEFAULT_MELANIN, sep.DEFAULT_HEMOGLOBIN).astype(np.float32)
    d = np.stack([cm, ch, cs], -1) @ B.T + np.float32(0.03)
    d += rng.normal(0, 0.001, d.shape).astype(np.float32)
    white = np.array([0.95, 0.92, 0.9], np.float32)
    diffuse = (white * np.exp(-d)).astype(np.float32)
    return diffuse, white, cm, ch, B.astype(np.float64)


def basis_err(B: np.ndarray, truth: np.ndarray) -> float:
    return max(sep._angle_deg(B[:, 0], truth[:, 0]), sep._angle_deg(B[:, 1], truth[:, 1]))


def map_corr(a: np.ndarray, b: np.ndarray) -> float:
    sl = (slice(None, None, 7), slice(None, None, 7))  # every 49th pixel: plenty for a correlation
    return float(np.corrcoef(a[sl].ravel(), b[sl].ravel())[0, 1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="4000x3000", help="WIDTHxHEIGHT (default 4000x3000, 12 MP)")
    ap.add_argument("--repeat", type=int, default=3, help="repetitions per step (best is shown)")
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    diffuse, white, cm, ch, truth = synthetic_skin(height, width)
    rows: list[tuple[str, float, str]] = []

    t_den, (d, valid, rep) = timed(lambda: dens.density(diffuse, white), args.repeat)
    rows.append(("density transform (float32)", t_den, f"valid {rep.valid_fraction:.3f}"))

    t_sep, res = timed(lambda: sep.separate(d, mask=valid), args.repeat)
    corr = min(map_corr(res.melanin, cm), map_corr(res.hemoglobin, ch))
    rows.append(("separate: search + estimate + apply", t_sep,
                 f"basis {basis_err(res.B, truth):.3f} deg, maps r >= {corr:.5f}, score {res.score:.3f}"))

    t_apply, c32 = timed(lambda: sep.apply_basis(d, res.B, valid=valid), args.repeat)
    rows.append(("  of which apply B^-1 (float32)", t_apply, ""))
    rows.append(("  of which search + estimate", max(t_sep - t_apply, 0.0), ""))
    t_64, c64 = timed(lambda: sep.apply_basis(d, res.B, valid=valid, dtype=np.float64), args.repeat)
    err32 = float(np.max(np.abs(c32 - c64)))
    rows.append(("baseline apply B^-1 (float64)", t_64, f"float32 max |error| {err32:.2e} neper"))
    del c32, c64

    def full_estimate():
        x = d[valid].astype(np.float64)
        step = 2  # gradient-plane differences at lag 2 over the whole frame
        diffs = (d[:, step:] - d[:, :-step]).reshape(-1, 3)[:: 4].astype(np.float64)
        return sep.estimate_basis(x, plane="gradient", contrast="cumulant", plane_samples=diffs)

    t_full, est = timed(full_estimate, 1)
    Bf = sep.basis_matrix(est.melanin, est.hemoglobin)
    rows.append(("baseline estimate on all pixels (cumulant)", t_full, f"basis {basis_err(Bf, truth):.3f} deg"))

    print(f"pigment separation, {width}x{height} px ({width * height / 1e6:.1f} MP), float32 density; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; best of {args.repeat}")
    print(f"{'step':46s} {'CPU s':>8s} {'x density':>10s}  error / note")
    for name, t, note in rows:
        print(f"{name:46s} {t:8.3f} {t / t_den:10.2f}  {note}")
    ratio = t_sep / t_den
    print(f"separation / density = {ratio:.2f} (target <= 2): {'met' if ratio <= 2 else 'NOT met'}")


if __name__ == "__main__":
    main()
