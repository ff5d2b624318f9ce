"""Benchmark: the mc model's table error against the world's, without a capture (issue 15, item 5).

Question: how far do the fit table's (g, n) and the world's disagree on the data's annuli, against the fit table's
own Monte Carlo variance (what the likelihood holds), and where does a fit land when the data are the world's
noise-free annulus means at the truth? Per (sample, line) of the phantoms (g 0.6, n 1.41) and skin (g 0.8, n 1.4):
chi^2/m of (fit - world) / sqrt(var_fit + var_world), the lag-1 correlation of those z, the fit's z (least squares
with the fit table's variance, free amplitude, Laplace sds) of mu_a and mu_s', and the sandwich ratio: the true sd
of that estimator under the table's (tridiagonal) covariance over the sd it reports (below 1: conservative). The
annuli are 40 geometric bins from 0.1 to 12 mm, as bench/psf_coverage.py's profiles. docs/physics.md section 15.

The fit table is smoothed in ln r* as the model loads it (``--smooth H``: that bandwidth, 0 the raw table;
analysis/psf_mc_tables.py ``smooth_table``). ``--risk`` prints the Stein risk of each bandwidth on the grid (the
rule that chose the default). ``--small-tables N``: N independent small tables (1/15 of the fit's photons, seeds
of their own) fitted to the truth (the shipped fit and world tables combined by inverse variance), raw and smoothed:
the 95 % / 68 % coverage of their Laplace intervals over the phantoms' 15 pairs, with no world error in the data.

Run: ``python bench/psf_table_error.py`` (a few seconds); ``--small-tables 22`` (about 10 minutes, one core;
Laplace intervals, which on tables this noisy do not describe the flat mu_a-mu_s' ridge: docs/physics.md section 15).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np
from scipy import optimize

EDGES = np.geomspace(0.1, 12.0, 41)
#: master seed of the small tables (used nowhere else: the shipped tables' are 715001 and 715002, times 16)
SMALL_SEED = 9_310_000
#: the bandwidth grid of the smoothing rule
RISK_GRID = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)


def pairs(kinds: tuple[str, ...] = ("phantom", "skin")) -> list[tuple[str, int, float, float, np.ndarray]]:
    from labrig.sim.samples import phantom_series, skin_sample

    out = []
    for s in (*phantom_series(), skin_sample()):
        if s.kind not in kinds and not (s.kind != "skin" and "phantom" in kinds):
            continue
        g, n = (0.8, 1.4) if s.kind == "skin" else (s.g, s.n)
        out += [(s.id, c, g, n, np.array([s.mua[c], s.musp[c]])) for c in range(3)]
    return out


def annuli() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    a, b = EDGES[:-1], EDGES[1:]
    r = 2.0 * (a * a + a * b + b * b) / (3.0 * (a + b))  # the uniform annulus's mean radius and spread
    rsd = np.sqrt(np.maximum((a * a + b * b) / 2.0 - r * r, 0.0))
    return a, b, r, rsd


def fit_z(fit: Any, y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Least squares of the noise-free data y on the model ``fit`` with its own variance (free amplitude): the z of
    the fitted (ln mua, ln musp) against the truth t, in Laplace sds."""
    a, b, _, _ = annuli()

    def nll(p: np.ndarray) -> float:
        m, v = fit.annulus_mean(a, b, np.exp(p[:2]), want_var=True)
        amp = math.exp(p[2])
        V = amp * amp * v + (1e-3 * y) ** 2
        out = 0.5 * float(np.sum((y - amp * m) ** 2 / V + np.log(V)))
        return out if math.isfinite(out) else 1e30

    res = optimize.minimize(nll, np.r_[np.log(t), 0.0], method="Nelder-Mead",
                            options={"xatol": 1e-7, "fatol": 1e-9, "maxiter": 4000})
    h, E = 2e-3, np.eye(3) * 2e-3
    H = np.array([[(nll(res.x + E[i] + E[j]) - nll(res.x + E[i] - E[j]) - nll(res.x - E[i] + E[j])
                    + nll(res.x - E[i] - E[j])) / (4 * h * h) for j in range(3)] for i in range(3)])
    sd = np.sqrt(np.abs(np.diag(np.linalg.inv(H))))[:2]
    return np.asarray((res.x[:2] - np.log(t)) / sd)


def noise_free(smooth: float | None) -> int:
    from labrig.analysis.psf_mc import MCTransportModel

    a, b, r, rsd = annuli()
    models: dict[tuple[float, float, str], MCTransportModel] = {}
    sm = models.setdefault((0.6, 1.41, "fit"), MCTransportModel(g=0.6, n=1.41, table="fit", smooth=smooth)).smooth
    print(f"fit table smoothed in ln r* by {sm:g} (0: raw)")
    print(f"{'sample':13s} ch {'chi2/m':>6s} {'lag1':>5s} {'z(mua)':>7s} {'z(musp)':>7s} {'sandwich':>8s}")
    zs = []
    for sid, c, g, n, t in pairs():
        fit = models.setdefault((g, n, "fit"), MCTransportModel(g=g, n=n, table="fit", smooth=smooth))
        wor = models.setdefault((g, n, "world"), MCTransportModel(g=g, n=n, table="world"))
        vf, var_f = fit.annulus_mean(a, b, t, want_var=True)
        vw, var_w = wor.annulus_mean(a, b, t, want_var=True)
        z = (vf - vw) / np.sqrt(var_f + var_w)
        zp = fit_z(fit, vw, t)
        # sandwich: the estimator's weights are the diagonal (sum F V), its true covariance the tridiagonal one
        J = np.empty((a.size, 3))
        for i in range(2):
            dt = np.zeros(2)
            dt[i] = 1e-4
            J[:, i] = (fit.annulus_mean(a, b, t * np.exp(dt)) - fit.annulus_mean(a, b, t * np.exp(-dt))) / 2e-4
        J[:, 2] = vf
        C = fit.model_covariance(r, rsd, t)
        W = np.diag(1.0 / var_f)
        P = np.linalg.inv(J.T @ W @ J)
        S = P @ J.T @ W @ C @ W @ J @ P
        ratio = math.sqrt(S[0, 0] / P[0, 0])
        zs.append(zp)
        print(f"{sid:13s} {'RGB'[c]}  {np.mean(z * z):6.2f} {np.corrcoef(z[:-1], z[1:])[0, 1]:+5.2f} "
              f"{zp[0]:+7.2f} {zp[1]:+7.2f} {ratio:8.2f}")
    zz = np.array(zs)
    print(f"z rms over {len(zz)} pairs: mua {math.sqrt(np.mean(zz[:, 0] ** 2)):.2f}, "
          f"musp {math.sqrt(np.mean(zz[:, 1] ** 2)):.2f}; phantoms only (15): "
          f"{math.sqrt(np.mean(zz[:15, 0] ** 2)):.2f}, {math.sqrt(np.mean(zz[:15, 1] ** 2)):.2f} "
          "(about 1 if the fit table's variance holds the difference, below 1 where it bounds it; the world's own "
          "error adds its share)")
    return 0


def risk() -> int:
    from labrig.analysis.psf_mc import available_tables, load_table, smoothing_risk

    print("Stein risk of the smoothed ln D per bin, in units of a bin's variance (1: no smoothing), local cubic")
    print(f"{'table':18s} {'det':6s} " + " ".join(f"{h:>6g}" for h in RISK_GRID))
    for g, n in available_tables("fit"):
        tab = load_table(g, n, "fit", 0.0)
        for d in ("camera", "flux"):
            print(f"g {g:g} n {n:g} fit    {d:6s} " + " ".join(f"{smoothing_risk(tab, h, detection=d):+6.3f}"
                                                            for h in RISK_GRID), flush=True)
    return 0


def small_tables(count: int, fraction: float) -> int:
    """``count`` independent tables of g 0.6, n 1.41 at ``fraction`` of the fit's photons, fitted to the truth."""
    import time

    from labrig.analysis.psf_mc import MCTransportModel, smooth_table, tabulate
    from labrig.sim._make_psf_tables import KIND_SCALE, REFS
    from labrig.sim.montecarlo import halfspace_records

    g, n = 0.6, 1.41
    a, b, _, _ = annuli()
    fit0 = MCTransportModel(g=g, n=n, table="fit", smooth=0.0)
    wor = MCTransportModel(g=g, n=n, table="world")
    prs = pairs(("phantom",))
    truth = []
    for _, _, _, _, t in prs:  # the shipped tables combined by inverse variance: ~95x a small table's photons
        yf, vf = fit0.annulus_mean(a, b, t, want_var=True)
        yw, vw = wor.annulus_mean(a, b, t, want_var=True)
        truth.append((yf / vf + yw / vw) / (1.0 / vf + 1.0 / vw))
    z: dict[str, list[np.ndarray]] = {"raw": [], "smoothed": []}
    for k in range(count):
        t0 = time.perf_counter()
        runs = []
        for j, (rho, photons) in enumerate(REFS):
            rec = halfspace_records(g, n, rho, photons=max(1000, int(photons * KIND_SCALE[("fit", g, n)] * fraction)),
                                    seed=SMALL_SEED + 16 * k + j, threads=1)
            runs.append({"rho_ref": rho, "photons": rec.photons, "r": rec.r, "path": rec.path,
                         "sin2_out": rec.sin2_out, "scatterings": rec.scatterings, "weight": rec.weight})
        tab = tabulate(runs, g, n, kind="fit", seeds=tuple(SMALL_SEED + 16 * k + j for j in range(len(REFS))))
        for name, tb in (("raw", tab), ("smoothed", smooth_table(tab))):
            m = MCTransportModel.from_table(tb)
            z[name] += [fit_z(m, y, t) for y, (_, _, _, _, t) in zip(truth, prs, strict=True)]
        zr, zsm = np.array(z["raw"][-len(prs):]), np.array(z["smoothed"][-len(prs):])
        print(f"table {k + 1}/{count} ({time.perf_counter() - t0:.0f} s): |z| rms raw {np.sqrt(np.mean(zr ** 2)):.2f}, "
              f"smoothed {np.sqrt(np.mean(zsm ** 2)):.2f}", flush=True)
    nfit = count * len(prs)
    print(f"{count} tables x {len(prs)} pairs = {nfit} fits, {fraction:g} of the fit table's photons; coverage "
          f"(binomial SE {math.sqrt(0.95 * 0.05 / nfit):.3f} at 95 %, {math.sqrt(0.68 * 0.32 / nfit):.3f} at 68 %)")
    print(f"{'table':9s} {'mua 95':>7s} {'mua 68':>7s} {'musp 95':>7s} {'musp 68':>7s} {'z rms mua':>9s} {'musp':>5s}")
    for name, zl in z.items():
        zz = np.abs(np.array(zl))
        print(f"{name:9s} {np.mean(zz[:, 0] < 1.96):7.2f} {np.mean(zz[:, 0] < 1.0):7.2f} {np.mean(zz[:, 1] < 1.96):7.2f} "
              f"{np.mean(zz[:, 1] < 1.0):7.2f} {np.sqrt(np.mean(zz[:, 0] ** 2)):9.2f} {np.sqrt(np.mean(zz[:, 1] ** 2)):5.2f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smooth", type=float, default=None, help="the fit table's bandwidth in ln r* (0: raw)")
    ap.add_argument("--risk", action="store_true", help="the Stein risk per bandwidth (the smoothing rule)")
    ap.add_argument("--small-tables", type=int, default=0, help="independent small tables to fit (0: none)")
    ap.add_argument("--fraction", type=float, default=1 / 15, help="their photons, of the fit table's")
    args = ap.parse_args(argv)
    if args.risk:
        return risk()
    if args.small_tables > 0:
        return small_tables(args.small_tables, args.fraction)
    return noise_free(args.smooth)


if __name__ == "__main__":
    raise SystemExit(main())
