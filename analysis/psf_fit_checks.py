"""The fit checks of :mod:`labrig.analysis.psf_fit` (its module notes, "Checks"): the signal check made before
sampling (:func:`check_signal`) and, after it, whether the posterior is informative, the model adequate and
(mua, musp) identifiable (:func:`assess`), with the thresholds they use. The tests, their sources (Wald and
Wolfowitz 1940 for the runs test, Bartlett 1946 for the lag-1 bound, the chi^2 tail) and which thresholds are
judgements are set out in docs/physics.md §8 ("Fit checks")."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from labrig.analysis.psf_fit_problem import LogProb, Problem
from labrig.analysis.psf_fit_results import FitChecks, NoSignalError, param_unit

# Thresholds of the fit checks (FitChecks; docs/physics.md §8). Each adequacy test alone raises a false
# alarm in about 0.1 % of fits of an exact model with the stated noise.
SNR_MIN = 5.0  # total signal to noise sqrt(sum (y/sigma)^2) below which a profile is not fitted
FALL_Z = 3.0  # the weighted slope of value against radius must be below zero by this many standard errors
BOUND_FRACTION = 0.02  # posterior mass within a tenth of its 95 % width of a prior bound: piled at the bound
CHI2_P_MIN = 1e-3  # chi^2 with the stated noise: p-value below this is a misfit
RUNS_Z_MIN = -3.0  # Wald-Wolfowitz runs test of the residual signs: fewer runs than this z is structure
LAG1_Z_MAX = 3.0  # lag-1 autocorrelation above this many 1/sqrt(m) is structure (Bartlett 1946: sd ~ 1/sqrt(m))
JITTER_RATIO_MAX = 2.0  # fitted extra scatter over the stated noise (RMS over bins) above this: misfit absorbed
MUEFF_CORR_MAX = -0.9  # corr(ln mua, ln musp) below this: the posterior lies along constant mueff, and
IDENT_LN_WIDTH = 0.2  # a 95 % interval of mua or musp wider than this in ln (about +-10 %): not identified apart


def check_signal(r: np.ndarray, y: np.ndarray, s: np.ndarray) -> dict[str, float]:
    """The first of the fit checks, made before any sampling: a profile that is not a point-spread function
    (no signal above its noise, or one that does not fall with radius: flat or rising) raises
    :class:`NoSignalError` carrying informative False. Without this the sampler wanders the prior (20 s or
    more) and may still report convergence. Returns the numbers (snr, slope_z) of a profile that passes."""
    snr = float(np.sqrt(np.sum((y / s) ** 2)))
    numbers = {"snr": snr, "slope_z": float("nan")}
    problem = None
    if snr < SNR_MIN:
        problem = (f"the profile carries no signal above its noise (total S/N {snr:.2g} < {SNR_MIN:g}); check "
                   "the capture (laser on, exposure, spot centre)")
    else:
        # weighted least-squares slope of value against radius, and its standard error 1/sqrt(sxx)
        w = 1.0 / s**2
        rm = float(np.sum(w * r) / np.sum(w))
        sxx = float(np.sum(w * (r - rm) ** 2))
        if sxx > 0:
            slope = float(np.sum(w * (r - rm) * y) / sxx)
            numbers["slope_z"] = slope * math.sqrt(sxx)
            if slope > -FALL_Z / math.sqrt(sxx):
                problem = (f"the profile does not fall with radius (slope {slope:.3g} per mm, not below zero by "
                           f"{FALL_Z:g} standard errors): a flat or rising profile is not a point-spread "
                           "function; check the spot centre and the dark subtraction")
    if problem is not None:
        raise NoSignalError(problem, checks=FitChecks(converged=False, informative=False, adequate=None,
                                                      identifiable=None, warnings=(problem,), numbers=numbers))
    return numbers


def runs_test_z(e: np.ndarray) -> float:
    """Wald-Wolfowitz runs test of the signs of ``e`` (in radius order): z of the number of runs R,
    mu = 2 n+ n- / n + 1, var = 2 n+ n- (2 n+ n- - n) / (n^2 (n - 1)) (Wald & Wolfowitz, Ann. Math. Stat.
    11:147, 1940). Few runs (z << 0): residuals that keep their sign over neighbouring bins, a misfit's shape."""
    sg = np.sign(e[e != 0])
    n_pos, n_neg = int(np.sum(sg > 0)), int(np.sum(sg < 0))
    n = n_pos + n_neg
    if n < 2:
        return float("nan")
    runs = 1 + int(np.sum(sg[1:] != sg[:-1]))
    mu = 2.0 * n_pos * n_neg / n + 1.0
    var = 2.0 * n_pos * n_neg * (2.0 * n_pos * n_neg - n) / (n * n * (n - 1.0))
    if var <= 0:  # every residual of one sign
        return -math.inf
    return (runs - mu) / math.sqrt(var)


def _whitened(prob: Problem, logp: LogProb, u_med: np.ndarray, u_nojit: np.ndarray,
              order: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, float]:
    """The adequacy numbers under a full covariance S = L L' (bins in radius order): chi^2 = r0'S0^-1 r0 with the
    stated noise (no jitter), the whitened residuals L^-1 (y - a M) with the fitted jitter (independent N(0, 1)
    for a right model: what the runs and lag-1 tests take), diag S and diag S0, and the amplitude (b/c, the
    generalized least-squares one, where free). Returns (chi2, e, diag S, diag S0, a)."""
    y = prob.y[order]
    out = []
    for u in (u_nojit, u_med):
        M, S = logp.covariance_matrix(u[None, :])
        M, S = M[0][order], S[0][np.ix_(order, order)]
        L = np.linalg.cholesky(S)
        zy, zm = np.linalg.solve(L, np.stack([y, M], axis=1)).T
        a = float(zm @ zy / (zm @ zm)) if prob.amplitude == "free" else 1.0
        out.append((zy - a * zm, np.diag(S), a))
    (e0, S0d, _a0), (e, Sd, a_med) = out
    return float(e0 @ e0), e, Sd, S0d, a_med


def assess(prob: Problem, logp: LogProb, flat_u: np.ndarray, signal: dict[str, float], converged: bool,
            conv_msg: str | None) -> tuple[FitChecks, dict[str, dict[str, Any]]]:
    """The fit checks after sampling (module notes, "Checks"): information (posterior piled at a prior bound),
    adequacy (chi^2 with the stated noise, residual structure, jitter against the stated noise) and the
    identifiability of (mua, musp); and mueff with its intervals for models that have them."""
    warn: list[str] = [] if conv_msg is None else [conv_msg]
    numbers: dict[str, Any] = dict(signal)
    model = prob.model.name
    q = len(prob.names)

    # information: the posterior of a model parameter piled at a prior bound (the prior, not the data, ends it)
    informative = True
    bound_frac: dict[str, float] = {}
    for i, name in enumerate(prob.names):
        u = flat_u[:, i]
        lo_q, hi_q = np.percentile(u, [2.5, 97.5])
        band = 0.1 * max(float(hi_q - lo_q), 1e-12)
        f_lo = float(np.mean(u < prob.lo[i] + band))
        f_hi = float(np.mean(u > prob.hi[i] - band))
        bound_frac[name] = max(f_lo, f_hi)
        if max(f_lo, f_hi) > BOUND_FRACTION:
            informative = False
            which = "lower" if f_lo >= f_hi else "upper"
            bound = math.exp(prob.lo[i] if which == "lower" else prob.hi[i])
            unit = param_unit(name)
            warn.append(f"not informative: the posterior of {name} is piled at its {which} prior bound "
                        f"{bound:g}{' ' + unit if unit else ''} ({100 * max(f_lo, f_hi):.0f} % of it within a tenth "
                        f"of its 95 % width of the bound); the profile does not determine {name}")
    numbers["bound_fraction"] = bound_frac

    # adequacy, at the posterior median (log parameters and ln s), amplitude at its conditional optimum
    order = np.argsort(prob.r)
    u_med = np.median(flat_u, axis=0)
    u_nojit = u_med.copy()
    u_nojit[-1] = logp.lo[-1]  # jitter at its prior floor: the stated noise (and any model variance) only
    y = prob.y
    if logp.full:  # the full covariance: residuals whitened in radius order (module notes of psf_fit_problem)
        chi2, e, V, V0, a_med = _whitened(prob, logp, u_med, u_nojit, order)
    else:
        M, V = logp.parts(u_med[None, :])
        _M0, V0 = logp.parts(u_nojit[None, :])
        M, V, V0 = M[0], V[0], V0[0]
        if prob.amplitude == "free":
            a_med = float(np.sum(y * M / V) / np.sum(M * M / V))
            a_0 = float(np.sum(y * M / V0) / np.sum(M * M / V0))
        else:
            a_med = a_0 = 1.0
        chi2 = float(np.sum((y - a_0 * M) ** 2 / V0))
        e = ((y - a_med * M) / np.sqrt(V))[order]
    dof = max(1, y.size - q - (1 if prob.amplitude == "free" else 0))
    from scipy import stats

    chi2_p = float(stats.chi2.sf(chi2, dof))
    runs_z = runs_test_z(e)
    lag1 = float(np.sum(e[1:] * e[:-1]) / np.sum(e * e)) if np.sum(e * e) > 0 else 0.0
    lag1_z = lag1 * math.sqrt(e.size)  # white residuals: lag-1 autocorrelation has sd about 1/sqrt(m)
    jitter_ratio = float(np.sqrt(np.mean(np.clip(V - V0, 0.0, None) / V0)))
    numbers.update({"chi2": chi2, "dof": dof, "chi2_dof": chi2 / dof, "chi2_p": chi2_p, "runs_z": runs_z,
                    "lag1": lag1, "lag1_z": lag1_z, "jitter_ratio": jitter_ratio})
    adequate = True
    if chi2_p < CHI2_P_MIN:
        adequate = False
        warn.append(f"not adequate: chi^2/dof = {chi2 / dof:.3g} with the stated noise ({dof} dof, p = "
                    f"{chi2_p:.1g}); {model} does not describe the profile within its sigmas")
    if runs_z < RUNS_Z_MIN or lag1_z > LAG1_Z_MAX:
        adequate = False
        warn.append(f"not adequate: the normalized residuals have structure (runs test z = {runs_z:.2g}, lag-1 "
                    f"autocorrelation {lag1:.2f} = {lag1_z:.2g}/sqrt(m)); the misfit has a shape, not noise")
    if jitter_ratio > JITTER_RATIO_MAX:
        adequate = False
        warn.append(f"not adequate: the fitted jitter ({100 * math.exp(u_med[-1]):.3g} % of the model) is "
                    f"{jitter_ratio:.3g} times the stated noise; it absorbs a misfit or an error the sigmas "
                    "leave out")

    # identifiability of (mua, musp): a posterior along constant mueff
    identifiable: bool | None = None
    derived: dict[str, dict[str, Any]] = {}
    if "mua" in prob.names and "musp" in prob.names:
        lm = flat_u[:, prob.names.index("mua")]
        ls = flat_u[:, prob.names.index("musp")]
        mua, musp = np.exp(lm), np.exp(ls)
        mueff = np.sqrt(3.0 * mua * (mua + musp))  # diffusion's effective attenuation (docs/physics.md §9)
        lo68, hi68, lo95, med, hi95 = np.percentile(mueff, [15.865525, 84.134475, 2.5, 50, 97.5])
        derived["mueff"] = {"median": float(med), "ci68": [float(lo68), float(hi68)],
                            "ci95": [float(lo95), float(hi95)], "unit": "/mm"}
        with np.errstate(invalid="ignore", divide="ignore"):
            rho = float(np.corrcoef(lm, ls)[0, 1])
        widths = {n: float(np.diff(np.percentile(u, [2.5, 97.5]))[0]) for n, u in (("mua", lm), ("musp", ls))}
        numbers["corr_ln_mua_musp"] = rho
        numbers["ln_width95"] = {**widths, "mueff": float(math.log(hi95 / lo95))}
        # along the ridge and wide: a correlated posterior that is narrow still determines both (with the
        # covariance), one that is wide along constant mueff determines mueff only
        identifiable = not (rho < MUEFF_CORR_MAX and max(widths.values()) > IDENT_LN_WIDTH)
        if not identifiable:
            from labrig.numfmt import format_estimate

            warn.append(f"not identifiable: mua and musp are not separately determined by this profile; their "
                        f"posterior lies along constant mueff = sqrt(3 mua (mua + musp)) (correlation of ln mua "
                        f"and ln musp {rho:.3f}; 95 % intervals span a factor {math.exp(widths['mua']):.2g} in mua, "
                        f"{math.exp(widths['musp']):.2g} in musp); report mueff = "
                        f"{format_estimate(float(med), float(lo95), float(hi95), unit='/mm')} (95 %)")
    checks = FitChecks(converged=bool(converged), informative=informative, adequate=adequate,
                       identifiable=identifiable, warnings=tuple(warn), numbers=numbers)
    return checks, derived
