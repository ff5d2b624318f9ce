"""Benchmark: the mc model's table error against the world's, without a capture (issue 15, item 5).

Question: how far do the fit table's (g, n) and the world's disagree on the data's annuli, against the fit table's
own Monte Carlo variance (what the likelihood holds), and where does a fit land when the data are the world's
noise-free annulus means at the truth? Per (sample, line) of the phantoms (g 0.6, n 1.41) and skin (g 0.8, n 1.4):
chi^2/m of (fit - world) / sqrt(var_fit + var_world), the lag-1 correlation of those z, the fit's z (least squares
with the fit table's variance, free amplitude, Laplace sds) of mu_a and mu_s', and the sandwich ratio: the true sd
of that estimator under the exact (tridiagonal) covariance over the sd it reports (below 1: conservative). The
annuli are 40 geometric bins from 0.1 to 12 mm, as bench/psf_coverage.py's profiles. docs/physics.md section 15.

Run: ``python bench/psf_table_error.py`` (a few seconds).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize

EDGES = np.geomspace(0.1, 12.0, 41)


def pairs() -> list[tuple[str, int, float, float, np.ndarray]]:
    from labrig.sim.samples import phantom_series, skin_sample

    out = []
    for s in (*phantom_series(), skin_sample()):
        g, n = (0.8, 1.4) if s.kind == "skin" else (s.g, s.n)
        out += [(s.id, c, g, n, np.array([s.mua[c], s.musp[c]])) for c in range(3)]
    return out


def main() -> int:
    from labrig.analysis.psf_mc import MCTransportModel

    a, b = EDGES[:-1], EDGES[1:]
    r = 2.0 * (a * a + a * b + b * b) / (3.0 * (a + b))  # the uniform annulus's mean radius and spread
    rsd = np.sqrt(np.maximum((a * a + b * b) / 2.0 - r * r, 0.0))
    models: dict[tuple[float, float, str], MCTransportModel] = {}
    print(f"{'sample':13s} ch {'chi2/m':>6s} {'lag1':>5s} {'z(mua)':>7s} {'z(musp)':>7s} {'sandwich':>8s}")
    zs = []
    for sid, c, g, n, t in pairs():
        fit = models.setdefault((g, n, "fit"), MCTransportModel(g=g, n=n, table="fit"))
        wor = models.setdefault((g, n, "world"), MCTransportModel(g=g, n=n, table="world"))
        vf, var_f = fit.annulus_mean(a, b, t, want_var=True)
        vw, var_w = wor.annulus_mean(a, b, t, want_var=True)
        z = (vf - vw) / np.sqrt(var_f + var_w)

        def nll(p: np.ndarray, fit: MCTransportModel = fit, vw: np.ndarray = vw) -> float:
            m, v = fit.annulus_mean(a, b, np.exp(p[:2]), want_var=True)
            amp = math.exp(p[2])
            V = amp * amp * v + (1e-3 * vw) ** 2
            out = 0.5 * float(np.sum((vw - amp * m) ** 2 / V + np.log(V)))
            return out if math.isfinite(out) else 1e30

        res = optimize.minimize(nll, np.r_[np.log(t), 0.0], method="Nelder-Mead",
                                options={"xatol": 1e-7, "fatol": 1e-9, "maxiter": 4000})
        h, E = 2e-3, np.eye(3) * 2e-3
        H = np.array([[(nll(res.x + E[i] + E[j]) - nll(res.x + E[i] - E[j]) - nll(res.x - E[i] + E[j])
                        + nll(res.x - E[i] - E[j])) / (4 * h * h) for j in range(3)] for i in range(3)])
        sd = np.sqrt(np.abs(np.diag(np.linalg.inv(H))))[:2]
        zp = (res.x[:2] - np.log(t)) / sd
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
          f"musp {math.sqrt(np.mean(zz[:, 1] ** 2)):.2f} (about 1 if the fit table's variance holds the "
          "difference; the world's own error adds its share)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
