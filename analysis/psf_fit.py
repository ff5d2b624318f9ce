"""Fits of radial PSF profiles: least squares with covariance, and MCMC posteriors with calibrated intervals.

Forward model and likelihood
----------------------------
Bin ``j`` of a profile holds a mean intensity ``y_j`` at radius ``r_j`` with standard error ``sigma_j``.
The model is ``y_j = a M(r_j; theta) + e_j`` with ``M`` the model's absolute profile
(:meth:`PSFModel.profile`), ``a`` an amplitude (the product of incident power, pixel area and
sensor gain, rarely known) and

    e_j ~ N(0, V_j),   V_j = sigma_j^2 + (s a0 M(r_j; theta))^2,

``s`` a fitted fractional extra scatter ("jitter": model error, speckle, flat-field error) and ``a0``
the least-squares amplitude (a fixed reference so that ``V`` does not depend on ``a``). With a flat
prior on ``a`` the amplitude is then marginalized in closed form (a Gaussian integral):

    ln L(theta, s) = -1/2 [ sum y^2/V - b^2/c + sum ln(2 pi V) + ln(c/(2 pi)) ],
    b = sum y M / V,  c = sum M^2 / V,

and its conditional posterior ``a | theta, s ~ N(b/c, 1/c)`` is drawn for every retained sample.
With ``amplitude="fixed"`` (a profile already in 1/mm^2 per unit power) ``a = 1`` and
``V = sigma^2 + (s M)^2``.

Bins are independent in this form ("diagonal"). A profile that carries a texture's covariance across bins
(``RadialProfile.texture_rel_cov``: skin's melanin, neighbouring bins correlated 0.9 and more) is fitted with
the full covariance instead, ``S = diag(sigma^2 + (s a0 M)^2) + (y y') o K + a0^2 C_mc(theta)`` with the mc
model's exact (tridiagonal) Monte Carlo covariance, and ``sum y^2/V``, ``b``, ``c`` and ``sum ln V`` become
``y'S^-1 y``, ``M'S^-1 y``, ``M'S^-1 M`` and ``ln det S`` (``covariance``; derivation in the module notes of
:mod:`labrig.analysis.psf_fit_problem`); the checks then take the residuals whitened by S's Cholesky factor.

Parameters are sampled in logarithms (``ln mua, ln musp, ln s`` for the dipole), where the posterior is
close to Gaussian and the affine-invariant ensemble mixes well. Priors: uniform in the log of each
model parameter within ``model.bounds``, uniform in ``ln s`` on [ln 1e-4, ln 1]; log-probability -inf
outside. Where a model has a pure scale parameter (``model.scale_param``, e.g. SoG ``Rd``) and the
amplitude is free, that parameter is fixed at 1 and ``a`` takes its role.

Sampler (``sampler="mixture"``, the default; :data:`SAMPLER_VERSION`; :mod:`labrig.analysis.psf_sampler`):
walkers start in a ball drawn from the least-squares covariance; differential-evolution steps (ter Braak 2006)
burn in until the ensemble's log-posterior and spread have settled (judged by the chain, not a fixed count);
a mixture of Student-t densities is fitted to those samples and the walkers then move by a random mixture of
independence Metropolis-Hastings steps from it (evaluated a block at a time in one vectorized call) and
differential-evolution steps. Stop: the chain of sampling steps is longer than ``tau_factor`` max tau and the
effective sample size ``nwalkers * steps / tau`` of every sampled parameter and of mueff is at least
``target_ess`` (:data:`TARGET_ESS`); no burn-in is discarded from it (burn-in and adaptation came before it),
thinning ``max(1, tau_min/2)``. About 3-5x less time than the earlier sampler for a larger effective sample
size (bench/psf_fit.py --samplers).

The earlier sampler (``sampler="emcee"``, version names in :data:`EMCEE_VERSIONS`): emcee's ensemble with the
differential-evolution move (about 4x shorter tau than the stretch move on these posteriors, ``move``) from the
same ball; every ``check_every`` steps the integrated autocorrelation time tau is estimated (emcee
documentation, "Saving & monitoring progress"); the chain has converged when it is longer than
``tau_factor * max(tau)`` and every tau changed by less than ``tau_rtol`` since the last check. Burn-in
``2 max tau``, thinning ``max(1, tau_min/2)``.

Either way, hitting ``max_steps`` first warns with :class:`labrig.errors.ConvergenceWarning`, and every fit
records its algorithm (``PSFFit.extra["sampler"]``, :func:`sampler_version`): an archive's fingerprint must hold
it, so that fits of one algorithm are not taken for another's.

Checks
------
Every fit, whatever the model, carries :class:`FitChecks` (``PSFFit.checks``), so that a misfit or a profile
without information is said, not absorbed by the jitter or the prior:

* ``converged``: the stopping rule above (of the sampler used).
* ``informative``: before sampling, the total signal to noise sqrt(sum (y/sigma)^2) is at least 5 and the
  profile falls with radius (weighted slope below zero by 3 standard errors); a profile that fails is not
  fitted (:class:`NoSignalError`, an InputError carrying the checks). After sampling, no model parameter's
  posterior is piled at a prior bound: at most 2 % of its samples within a tenth of its 95 % width of the bound.
* ``adequate``, at the posterior median: chi^2 with the stated sigma (plus a model's own variance, no jitter)
  has p >= 1e-3 on m - k degrees of freedom; the normalized residuals (with the fitted jitter) in radius order
  show no structure: Wald-Wolfowitz runs test z >= -3 and lag-1 autocorrelation below 3/sqrt(m); the fitted
  jitter's scatter is at most twice the stated noise (RMS over bins). Each test alone false-alarms in about
  0.1 % of fits of the right model with the right sigmas.
* ``identifiable`` (models with mua and musp): not when corr(ln mua, ln musp) < -0.9 and the 95 % interval of
  mua or musp is wider than 0.2 in ln (about +-10 %): the posterior then lies along constant
  mueff = sqrt(3 mua (mua + musp)) and the profile pins mueff, not the two apart. (A correlated posterior that
  is narrow still determines both, with its covariance.) mueff and its intervals are always reported
  (``PSFFit.derived["mueff"]``).

``warnings`` names each failed check with its numbers (``checks.numbers``).

References
----------
.. [1] D. Foreman-Mackey, D. W. Hogg, D. Lang, J. Goodman, "emcee: The MCMC Hammer", PASP 125:306 (2013).
.. [2] J. Goodman, J. Weare, "Ensemble samplers with affine invariance", CAMCoS 5:65 (2010).
.. [3] C. J. F. ter Braak, "A Markov chain Monte Carlo version of the genetic algorithm Differential
   Evolution", Stat. Comput. 16:239 (2006).
.. [4] S. Watanabe, "Asymptotic equivalence of Bayes cross validation and widely applicable information
   criterion", JMLR 11:3571 (2010) (WAIC).

The result types are in :mod:`labrig.analysis.psf_fit_results`, the problem and log-posterior in
:mod:`labrig.analysis.psf_fit_problem`, the checks and their thresholds in :mod:`labrig.analysis.psf_fit_checks`;
this module fits (least squares, the sampler and its stopping rule) and compares the fits.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np
from scipy import optimize

from labrig.analysis import psf_sampler
from labrig.analysis.psf_fit_checks import BOUND_FRACTION as BOUND_FRACTION
from labrig.analysis.psf_fit_checks import CHI2_P_MIN as CHI2_P_MIN
from labrig.analysis.psf_fit_checks import FALL_Z as FALL_Z
from labrig.analysis.psf_fit_checks import IDENT_LN_WIDTH as IDENT_LN_WIDTH
from labrig.analysis.psf_fit_checks import JITTER_RATIO_MAX as JITTER_RATIO_MAX
from labrig.analysis.psf_fit_checks import LAG1_Z_MAX as LAG1_Z_MAX
from labrig.analysis.psf_fit_checks import MUEFF_CORR_MAX as MUEFF_CORR_MAX
from labrig.analysis.psf_fit_checks import RUNS_Z_MIN as RUNS_Z_MIN
from labrig.analysis.psf_fit_checks import SNR_MIN as SNR_MIN
from labrig.analysis.psf_fit_checks import assess, check_signal
from labrig.analysis.psf_fit_problem import (
    JITTER_BOUNDS,
    LN2PI,
    LogProb,
    Problem,
    check_covariance,
    profile_arrays,
    profile_digest,
    profile_texture,
)
from labrig.analysis.psf_fit_results import PARAM_UNITS as PARAM_UNITS
from labrig.analysis.psf_fit_results import FitChecks, LSQFit, NoSignalError, PSFFit, param_unit
from labrig.analysis.psf_models import PSFModel
from labrig.analysis.psf_sampler import SAMPLER_VERSION as SAMPLER_VERSION
from labrig.errors import ConvergenceWarning, InputError

__all__ = ["PSFFit", "LSQFit", "FitChecks", "NoSignalError", "fit_psf", "fit_psf_lsq", "compare_models", "coverage",
           "integrated_time", "predict", "param_unit", "JITTER_BOUNDS", "SAMPLER_VERSION", "TARGET_ESS",
           "sampler_version"]

#: the effective sample size the default sampler reaches for every sampled parameter and mueff: above the smallest
#: that the earlier stop gave (50 tau with 64 walkers: at least 64 * 48 = 3072; 3200 to 5800 on average over the
#: cases of bench/psf_fit.py --samplers, where its tau-stability condition ran on past 50 tau)
TARGET_ESS = 6000.0
#: the version names of the earlier sampler ("emcee"), per move
EMCEE_VERSIONS = {"de": "emcee-de-tau50", "stretch": "emcee-stretch-tau50"}


def sampler_version(sampler: str = "mixture", move: str = "de", target_ess: float = TARGET_ESS) -> str:
    """The name of the algorithm ``fit_psf(sampler=..., move=..., target_ess=...)`` runs, as its fits record it
    (``PSFFit.extra["sampler"]``), e.g. "mixture-2 ess 6000": what an archive's fingerprint must hold so that fits
    of another algorithm (or stop) are not taken for these."""
    if sampler == "mixture":
        return f"{SAMPLER_VERSION} ess {target_ess:g}"
    return EMCEE_VERSIONS[move]


# ---------------------------------------------------------------------------------------------------------
# least squares
# ---------------------------------------------------------------------------------------------------------


#: The least squares' residual per bin where the model is not finite (:func:`_lsq_core`): a wall, far above any
#: profile's residual in its sds, that a step of the polish backs away from.
LSQ_WALL = 1e8


def _lsq_core(prob: Problem, n_grid: int = 9, n_starts: int = 3):
    """Multi-start grid (amplitude profiled linearly) then Levenberg-style polish in log parameters."""
    q = len(prob.free_idx)
    axes = [np.linspace(lo, hi, n_grid + 2)[1:-1] for lo, hi in zip(prob.lo, prob.hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, q)
    M = prob.shape(grid)  # (G, m)
    w = 1.0 / prob.var0
    if prob.amplitude == "free":
        c = np.sum(M * M * w, axis=1)
        a = np.where(c > 0, np.sum(M * prob.y * w, axis=1) / np.where(c > 0, c, 1.0), 0.0)
        a = np.maximum(a, 1e-300)
    else:
        a = np.ones(len(grid))
    chi2 = np.sum((prob.y - a[:, None] * M) ** 2 * w, axis=1)
    chi2 = np.where(np.isfinite(chi2), chi2, np.inf)
    free_amp = prob.amplitude == "free"
    a_ref = float(a[int(np.argmin(chi2))])
    lo = np.concatenate([prob.lo, [math.log(a_ref) - 50]]) if free_amp else prob.lo
    hi = np.concatenate([prob.hi, [math.log(a_ref) + 50]]) if free_amp else prob.hi

    def resid(x):
        m = prob.shape(x[:q])
        amp = math.exp(x[q]) if free_amp else 1.0
        out = (prob.y - amp * m) / prob.sig
        # where the model cannot be evaluated (a table's edge inside the prior box: the mc model at mu_a/mu_s'
        # beyond its rows), a wall of residual LSQ_WALL, not NaN, which a step or finite-difference Jacobian of
        # scipy's least_squares cannot take (it raised on one skin seed in twenty)
        return np.where(np.isfinite(out), out, LSQ_WALL)

    best = None
    # polish the few best grid points (degenerate shapes have long valleys with local minima on bounds)
    ranked = [int(j) for j in np.argsort(chi2)[:n_starts]]
    per_row = chi2.reshape(n_grid, -1)  # best point for each value of the first parameter, too
    ranked += [int(i * per_row.shape[1] + np.argmin(per_row[i])) for i in range(n_grid)]
    starts = list(dict.fromkeys(ranked))
    for j in starts:
        if not np.isfinite(chi2[j]):
            break
        x0 = np.concatenate([grid[j], [math.log(a[j])]]) if free_amp else grid[j].copy()
        x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
        sol = optimize.least_squares(resid, x0, bounds=(lo, hi), method="trf", x_scale="jac", xtol=1e-6,
                                     ftol=1e-6, max_nfev=12 * (q + 2))
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        raise InputError(f"{prob.model.name} cannot be evaluated on this profile anywhere in its prior",
                         name="profile")
    best = optimize.least_squares(resid, best.x, bounds=(lo, hi), method="trf", x_scale="jac", xtol=1e-10,
                                  ftol=1e-10, gtol=1e-10, max_nfev=2000)
    return best, q, free_amp


def fit_psf_lsq(profile: Any, model: PSFModel, *, amplitude: str = "free") -> LSQFit:
    """Weighted least-squares fit (no jitter term) with covariance from the Jacobian.

    Parameters
    ----------
    profile : RadialProfile or tuple (r_mm (m,), value (m,), sigma (m,)[, r_sd_mm (m,)]); with the spread
        of radii per bin (``RadialProfile.r_sd_mm``) the model is averaged over each bin.
    model : PSFModel from :func:`labrig.analysis.psf_models.get_model`.
    amplitude : "free" (fit a scale factor), "fixed" (the profile is absolute, a = 1) or "prior" (an absolute
        profile whose calibration has its own error: the string "prior" carrying a log-normal prior on a,
        :mod:`labrig.analysis.psf_fit_problem`).

    Returns
    -------
    LSQFit with parameters in their units and intervals from the log-normal approximation
    (cov of log parameters = (J^T J)^-1 * max(1, chi2/dof)).
    """
    t0 = time.perf_counter()
    r, y, s, rsd = profile_arrays(profile)
    prob = Problem(model, r, y, s, amplitude, rsd)
    sol, q, free_amp = _lsq_core(prob)
    J = sol.jac
    dof = max(1, r.size - J.shape[1])
    chi2 = float(np.sum(sol.fun**2))
    try:
        cov = np.linalg.inv(J.T @ J) * max(1.0, chi2 / dof)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(J.T @ J) * max(1.0, chi2 / dof)
    names = prob.names + (("amplitude",) if free_amp else ())
    best = np.exp(sol.x)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    ci68 = tuple((float(np.exp(x - sdi)), float(np.exp(x + sdi))) for x, sdi in zip(sol.x, sd, strict=True))
    ci95 = tuple((float(np.exp(x - 1.959964 * sdi)), float(np.exp(x + 1.959964 * sdi)))
                 for x, sdi in zip(sol.x, sd, strict=True))
    return LSQFit(model=model.name, settings=dict(model.settings), param_names=names, best=best,
                  cov_log=cov, ci68=ci68, ci95=ci95, chi2=chi2, dof=dof, seconds=time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------------------
# MCMC
# ---------------------------------------------------------------------------------------------------------


def fit_psf(profile: Any, model: PSFModel, *, amplitude: str = "free", nwalkers: int = 64,
            max_steps: int = 20000, min_steps: int | None = None, check_every: int = 100, tau_factor: float = 50.0,
            tau_rtol: float = 0.02, fixed_steps: int | None = None, max_chain: int = 4000, move: str = "de",
            sampler: str = "mixture", target_ess: float = TARGET_ESS, covariance: str = "auto",
            texture_scale: str = "model", rng: np.random.Generator | None = None,
            seed: int | None = None) -> PSFFit:
    """MCMC posterior of a PSF model fitted to one channel's radial profile (sampler: module notes).

    Parameters
    ----------
    profile : RadialProfile or tuple (r_mm (m,), value (m,), sigma (m,)[, r_sd_mm (m,)]); value in any
        linear unit. Where the spread of radii in each bin is known (``r_sd_mm``), the model is averaged
        over the bin (two-point rule at r +- sd) instead of taken at the bin's mean radius.
    model : PSFModel (its settings, e.g. ``n`` and ``beam_waist_mm``, are fixed during the fit).
    amplitude : "free" (marginalized scale factor, reported as ``amplitude``), "fixed" (value is already
        R(r) in 1/mm^2 per unit incident power) or "prior" (absolute, with a log-normal prior on the scale
        factor: :mod:`labrig.analysis.psf_fit_problem`).
    nwalkers : ensemble size (at least 2*ndim+2).
    max_steps : cap on steps (burn-in included); reaching it warns with ConvergenceWarning.
    min_steps : never stop before this many steps (default: 300 for sampler "emcee", none for "mixture").
    check_every, tau_factor, tau_rtol : stopping rule (see module notes; check_every and tau_rtol: "emcee" only).
    fixed_steps : run exactly this many steps instead of the convergence stop (benchmarks, references).
    max_chain : most thinned samples kept in ``PSFFit.chain``.
    move : sampler "emcee" only: "de" (differential evolution, default) or "stretch" (emcee's default move).
    sampler : "mixture" (default; :mod:`labrig.analysis.psf_sampler`, stop on the effective sample size) or
        "emcee" (the earlier algorithm: emcee with ``move``, stop at ``tau_factor`` tau with tau stable).
    target_ess : sampler "mixture": the effective sample size every sampled parameter (and mueff) reaches.
    covariance : the likelihood's covariance (:mod:`labrig.analysis.psf_fit_problem`, module notes): "auto"
        (default) "full" where the profile carries a texture covariance (``RadialProfile.texture_rel_cov``, not
        all zero), else "diagonal"; "diagonal": the bins independent (a texture estimate is ignored); "full": the
        profile's covariance with the texture's correlation across bins and the model's exact Monte Carlo
        covariance (tridiagonal for the mc model). Recorded in ``PSFFit.extra["covariance"]``.
    texture_scale : full covariance with a texture: "model" (default) scales the relative texture covariance K
        by the model, a0^2 (M M') o K, as the texture multiplies the spot; "data" by the profile, (y y') o K, the
        likelihood before 2026-12-25, whose weights favour bins that fluctuated low and pull the fit along
        constant mu_eff (docs/physics.md section 15). Recorded in ``PSFFit.extra["texture_scale"]``.
    rng, seed : randomness (keyword-only): a numpy Generator, or a seed for a fresh one.

    Returns
    -------
    PSFFit
    """
    t0 = time.perf_counter()
    if sampler not in ("mixture", "emcee"):
        raise InputError(f"sampler must be 'mixture' or 'emcee', got {sampler!r}", name="sampler")
    if move not in ("de", "stretch"):
        raise InputError(f"move must be 'de' or 'stretch', got {move!r}", name="move")
    if sampler == "mixture" and move != "de":
        raise InputError(f"move={move!r} applies to sampler 'emcee' only; pass sampler='emcee' with it",
                         name="move")
    if sampler == "mixture" and (fixed_steps if fixed_steps is not None else max_steps) < psf_sampler.MIN_STEPS:
        raise InputError(f"max_steps and fixed_steps must be at least {psf_sampler.MIN_STEPS} for sampler 'mixture' "
                         f"(its burn-in alone takes {psf_sampler.MIN_BURN_BLOCKS * psf_sampler.BLOCK}), got "
                         f"{fixed_steps if fixed_steps is not None else max_steps}", name="max_steps")
    if not (isinstance(target_ess, int | float) and math.isfinite(target_ess) and target_ess > 0):
        raise InputError(f"target_ess must be a positive number, got {target_ess!r}", name="target_ess")
    if rng is None:
        rng = np.random.default_rng(seed)
    r, y, s, rsd = profile_arrays(profile)
    check_covariance(covariance)
    texture = None if covariance == "diagonal" else profile_texture(profile, r.size)
    signal = check_signal(r, y, s)
    prob = Problem(model, r, y, s, amplitude, rsd, covariance=covariance, texture=texture,
                   texture_scale=texture_scale)
    sol, q, free_amp = _lsq_core(prob)
    u_model = sol.x[:q]
    a0 = math.exp(sol.x[q]) if free_amp else 1.0
    ndim = q + 1
    if nwalkers < 2 * ndim + 2:
        raise InputError(f"nwalkers must be >= {2 * ndim + 2} for {ndim} dimensions, got {nwalkers}",
                         name="nwalkers")
    logp = LogProb(prob, a0)

    # starting ball: the least-squares covariance for the model part, a spread in ln s around a guess
    J = sol.jac[:, :q]
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.eye(q) * 1e-2
    chi2_red = float(np.sum(sol.fun**2)) / max(1, r.size - sol.x.size)
    m_best = prob.shape(u_model[None, :])[0] * a0
    excess = max(chi2_red - 1.0, 0.0) * float(np.mean(s * s)) / max(float(np.mean(m_best**2)), 1e-300)
    ln_s0 = float(np.clip(0.5 * math.log(max(excess, 1e-6)), logp.lo[-1] + 1.0, logp.hi[-1] - 1.0))
    p0 = _start_ball(u_model, cov, ln_s0, nwalkers, logp, rng)

    if sampler == "emcee":
        run = _sample_emcee(logp, p0, rng, move=move, max_steps=max_steps,
                            min_steps=300 if min_steps is None else min_steps, check_every=check_every,
                            tau_factor=tau_factor, tau_rtol=tau_rtol, fixed_steps=fixed_steps)
    else:
        run = _sample_mixture(logp, p0, rng, prob, max_steps=max_steps, min_steps=min_steps or 0,
                              tau_factor=tau_factor, fixed_steps=fixed_steps, target_ess=target_ess)
    flat_u, steps, tau, ess, burn, thin, converged, acceptance, sampler_extra = run
    conv_msg: str | None = None
    if fixed_steps is None and not converged:
        conv_msg = (f"{model.name} fit stopped at max_steps={max_steps} before converging (chain {steps} steps, "
                    f"tau {np.round(tau, 1).tolist()}); results are less certain: raise max_steps")
        warnings.warn(ConvergenceWarning(conv_msg, tau=tau.tolist()), stacklevel=2)
    if flat_u.shape[0] > max_chain:
        flat_u = flat_u[rng.choice(flat_u.shape[0], max_chain, replace=False)]
    tau_max = float(np.max(tau)) if np.all(np.isfinite(tau)) else steps / 10.0

    # reported samples: model parameters, amplitude (drawn from its Gaussian conditional), jitter
    if logp.full:
        ll_pointwise, amps = _pointwise_full(logp, flat_u, rng)
    else:
        M, V = logp.parts(flat_u)
        ll_pointwise, amps = _pointwise(prob, M, V, rng)
    cols = [np.exp(flat_u[:, :q])]
    names = list(prob.names)
    if free_amp:
        cols.append(amps[:, None])
        names.append("amplitude")
    cols.append(np.exp(flat_u[:, -1:]))
    names.append("jitter")
    chain = np.concatenate(cols, axis=1)
    med = np.median(chain, axis=0)
    ci68 = tuple((float(a), float(b)) for a, b in np.percentile(chain, [15.865525, 84.134475], axis=0).T)
    ci95 = tuple((float(a), float(b)) for a, b in np.percentile(chain, [2.5, 97.5], axis=0).T)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.corrcoef(chain, rowvar=False)
    corr = np.where(np.isfinite(corr), corr, 0.0)

    ll_max = float(np.max(np.sum(ll_pointwise, axis=1)))
    lppd = float(np.sum(_logmeanexp(ll_pointwise, axis=0)))
    p_waic = float(np.sum(np.var(ll_pointwise, axis=0, ddof=1)))
    waic = -2.0 * (lppd - p_waic)
    k_free = ndim + (1 if free_amp else 0)
    bic = k_free * math.log(r.size) - 2.0 * ll_max
    if not (np.all(np.isfinite(med)) and math.isfinite(waic)):
        raise InputError(f"{model.name} posterior is not finite; check the profile's values and sigmas",
                         name="profile")
    if not converged and conv_msg is None:  # a fixed_steps run judged at its end
        conv_msg = (f"{model.name} chain of {steps} steps is not longer than {tau_factor:g} autocorrelation "
                    f"times (max tau {tau_max:.1f})")
        if sampler == "mixture":
            conv_msg += f" or has an effective sample size below {target_ess:g} (ess {np.round(ess).tolist()})"
    checks, derived = assess(prob, logp, flat_u, signal, converged, None if converged else conv_msg)
    return PSFFit(
        model=model.name, settings=dict(model.settings), param_names=tuple(names), median=med, ci68=ci68,
        ci95=ci95, correlation=corr, chain=chain, log_likelihood_max=ll_max, waic=waic, bic=bic,
        n_data=int(r.size), n_params=k_free, converged=bool(converged),
        acceptance_fraction=acceptance, tau=tuple(float(t) for t in tau),
        ess=ess, steps=int(steps), nwalkers=int(nwalkers), seconds=time.perf_counter() - t0,
        profile_sha=profile_digest(r, y, s, rsd, prob.texture), amplitude_mode=amplitude,
        extra={"burn": burn, "thin": thin, "fixed_steps": fixed_steps, "lsq_x": np.exp(sol.x).tolist(),
               "covariance": prob.covariance, "texture": prob.texture is not None,
               **({"texture_scale": prob.texture_scale} if prob.texture is not None else {}), **sampler_extra},
        checks=checks, derived=derived,
    )


def _sample_emcee(logp: LogProb, p0: np.ndarray, rng: np.random.Generator, *, move: str, max_steps: int,
                  min_steps: int, check_every: int, tau_factor: float, tau_rtol: float,
                  fixed_steps: int | None) -> tuple[Any, ...]:
    """Sampler "emcee" (labrig before the mixture sampler): emcee's ensemble with ``move``, stopped when the
    chain is longer than ``tau_factor`` tau and tau changed by less than ``tau_rtol`` (module notes)."""
    import emcee  # heavy import kept local

    nwalkers, ndim = p0.shape
    # differential-evolution proposals (ter Braak 2006): about 3x shorter tau than
    # the stretch move on these posteriors (bench/psf_fit.py prints both)
    moves = emcee.moves.DEMove() if move == "de" else None
    sampler = emcee.EnsembleSampler(nwalkers, ndim, logp, vectorize=True, moves=moves)
    rs = np.random.RandomState(int(rng.integers(0, 2**31 - 1)))
    state = emcee.State(p0, random_state=rs.get_state())
    steps_total = fixed_steps if fixed_steps is not None else max_steps
    converged = False
    old_tau = np.full(ndim, np.inf)
    tau = old_tau
    for _ in sampler.sample(state, iterations=steps_total, progress=False):
        it = sampler.iteration
        if fixed_steps is not None or it % check_every or it < min_steps:
            continue
        tau = integrated_time(sampler.get_chain())
        ok = (np.all(np.isfinite(tau)) and it > tau_factor * float(np.max(tau))
              and np.all(np.abs(old_tau - tau) < tau_rtol * tau))
        old_tau = tau
        if ok:
            converged = True
            break
    steps = sampler.iteration
    tau = integrated_time(sampler.get_chain())
    if fixed_steps is not None:  # a fixed run is judged by the length criterion alone, at its end
        converged = bool(np.all(np.isfinite(tau)) and steps > tau_factor * float(np.max(tau)))
    tau_max = float(np.max(tau)) if np.all(np.isfinite(tau)) else steps / 10.0
    tau_min = float(np.min(tau)) if np.all(np.isfinite(tau)) else 1.0
    burn = min(int(2 * tau_max), steps // 2)
    thin = max(1, int(0.5 * tau_min))
    flat_u = sampler.get_chain(discard=burn, thin=thin, flat=True)
    n_post = (steps - burn) * nwalkers
    ess = tuple(float(n_post / t) if np.isfinite(t) and t > 0 else float("nan") for t in tau)
    return (flat_u, steps, tau, ess, burn, thin, converged, float(np.mean(sampler.acceptance_fraction)),
            {"sampler": EMCEE_VERSIONS[move]})


def _sample_mixture(logp: LogProb, p0: np.ndarray, rng: np.random.Generator, prob: Problem, *, max_steps: int,
                    min_steps: int, tau_factor: float, fixed_steps: int | None,
                    target_ess: float) -> tuple[Any, ...]:
    """Sampler "mixture" (:mod:`labrig.analysis.psf_sampler`); the ESS stop also covers ln mueff where the
    model has mua and musp (a reported quantity)."""
    extra = None
    if "mua" in prob.names and "musp" in prob.names:
        ia, js = prob.names.index("mua"), prob.names.index("musp")

        def extra(c: np.ndarray) -> dict[str, np.ndarray]:
            # ln mueff = ln sqrt(3 mua (mua + musp)) (docs/physics.md §9), from the sampled logs
            return {"mueff": 0.5 * (math.log(3.0) + c[..., ia] + np.logaddexp(c[..., ia], c[..., js]))}

    run = psf_sampler.sample_mixture(logp, p0, rng, max_steps=max_steps, fixed_steps=fixed_steps,
                                     target_ess=target_ess, tau_factor=tau_factor, integrated_time=integrated_time,
                                     extra=extra, min_steps=min_steps)
    tau = run.tau
    tau_min = float(np.min(tau)) if np.all(np.isfinite(tau)) else 1.0
    thin = max(1, int(0.5 * tau_min))
    flat_u = run.chain[::thin].reshape(-1, run.chain.shape[2])
    ess = tuple(float(e) if np.isfinite(e) and e > 0 else float("nan") for e in run.ess)
    info = {"sampler": sampler_version("mixture", target_ess=target_ess), "tau_derived": run.tau_extra, "ess_derived": run.ess_extra,
            "refits": run.refits, **run.notes}
    return flat_u, run.steps, tau, ess, run.burn, thin, run.converged, run.acceptance, info


def integrated_time(chain: np.ndarray, c: float = 5.0) -> np.ndarray:
    """Integrated autocorrelation time per dimension of an ensemble chain (steps, walkers, ndim).

    The autocorrelation function is averaged over walkers and summed up to the first window
    M >= c tau(M) (Sokal's automatic window, as in emcee.autocorr.integrated_time), all dimensions in
    one batched FFT.
    """
    x = np.asarray(chain, dtype=float)
    n = x.shape[0]
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    xc = x - x.mean(axis=0, keepdims=True)
    fx = np.fft.rfft(xc, n=nfft, axis=0)
    acf = np.fft.irfft(fx * np.conj(fx), n=nfft, axis=0)[:n]
    acf = acf.mean(axis=1)  # (n, ndim), mean over walkers
    with np.errstate(invalid="ignore", divide="ignore"):
        acf = acf / acf[0]
    taus = 2.0 * np.cumsum(acf, axis=0) - 1.0
    m = np.arange(n)[:, None]
    ok = m >= c * taus
    first = np.where(np.any(ok, axis=0), np.argmax(ok, axis=0), n - 1)
    return taus[first, np.arange(x.shape[2])]


def _start_ball(u0, cov, ln_s0, nwalkers, logp, rng):
    q = u0.size
    out = np.empty((nwalkers, q + 1))
    try:
        L = np.linalg.cholesky(cov + 1e-12 * np.eye(q))
    except np.linalg.LinAlgError:
        L = np.diag(np.sqrt(np.clip(np.abs(np.diag(cov)), 1e-8, None)))
    filled = 0
    for _ in range(100):
        cand = np.empty((nwalkers, q + 1))
        cand[:, :q] = u0 + rng.standard_normal((nwalkers, q)) @ L.T
        cand[:, q] = ln_s0 + rng.normal(0.0, 0.5, nwalkers)
        good = cand[np.isfinite(logp(cand))]
        take = min(good.shape[0], nwalkers - filled)
        out[filled:filled + take] = good[:take]
        filled += take
        if filled == nwalkers:
            return out
        L = L * 0.5
    raise InputError("could not place walkers inside the prior around the least-squares optimum; the "
                     "optimum sits on a prior bound (check the model choice and the profile)", name="profile")


def _pointwise(prob: Problem, M: np.ndarray, V: np.ndarray, rng: np.random.Generator):
    """Pointwise log-likelihood (S, m) with the amplitude drawn from its conditional; amplitudes (S,)."""
    y = prob.y
    if prob.amplitude == "free":
        b = np.sum(y * M / V, axis=1)
        c = np.sum(M * M / V, axis=1)
        amps = b / c + rng.standard_normal(b.shape) / np.sqrt(c)
    else:
        amps = np.ones(M.shape[0])
    ll = -0.5 * ((y - amps[:, None] * M) ** 2 / V + np.log(V) + LN2PI)
    return ll, amps


def _pointwise_full(logp: LogProb, flat_u: np.ndarray, rng: np.random.Generator, chunk: int = 500):
    """The full-covariance mode's pointwise log-likelihood (S, m), amplitudes (S,): the joint Gaussian
    factored in radius order into its sequential conditionals, ln N(y; a M, S) = sum_k ln N(z_k; 0, 1) - ln L_kk
    with S = L L' (Cholesky) and z = L^-1 (y - a M) (the terms sum to the joint, as the diagonal mode's do); the
    amplitude drawn from its conditional N(b/c, 1/c), b = M'S^-1 y, c = M'S^-1 M."""
    y = logp.p.y
    n, m = flat_u.shape[0], y.size
    ll = np.empty((n, m))
    amps = np.ones(n)
    for i0 in range(0, n, chunk):
        M, S = logp.covariance_matrix(flat_u[i0:i0 + chunk])
        L = np.linalg.cholesky(S)
        z = np.linalg.solve(L, np.stack([np.broadcast_to(y, M.shape), M], axis=2))
        zy, zm = z[..., 0], z[..., 1]
        if logp.p.amplitude == "free":
            b = np.einsum("nm,nm->n", zm, zy)
            c = np.einsum("nm,nm->n", zm, zm)
            a = b / c + rng.standard_normal(b.shape) / np.sqrt(c)
        else:
            a = np.ones(M.shape[0])
        w = zy - a[:, None] * zm
        ll[i0:i0 + chunk] = -0.5 * (w * w + LN2PI) - np.log(np.diagonal(L, axis1=1, axis2=2))
        amps[i0:i0 + chunk] = a
    return ll, amps


def _logmeanexp(x: np.ndarray, axis: int) -> np.ndarray:
    mx = np.max(x, axis=axis, keepdims=True)
    return np.squeeze(mx, axis=axis) + np.log(np.mean(np.exp(x - mx), axis=axis))


def compare_models(fits: list[PSFFit] | tuple[PSFFit, ...], *, criterion: str = "waic") -> list[dict[str, Any]]:
    """Rank fits of different models to the same profile by an information criterion.

    Parameters
    ----------
    fits : PSFFit results that share one ``profile_sha``.
    criterion : "waic" (default) or "bic".

    Returns
    -------
    list of ``{"model", "settings", criterion, "delta", "weight"}`` sorted best first; ``weight`` are
    Akaike-style weights exp(-delta/2) normalized to sum 1.
    """
    fits = list(fits)
    if not fits:
        raise InputError("no fits to compare", name="fits")
    if criterion not in ("waic", "bic"):
        raise InputError(f"criterion must be 'waic' or 'bic', got {criterion!r}", name="criterion")
    shas = {f.profile_sha for f in fits}
    if len(shas) != 1:
        raise InputError("fits were made on different profiles; compare only fits of one profile", name="fits")
    vals = np.array([getattr(f, criterion) for f in fits], dtype=float)
    order = np.argsort(vals)
    delta = vals - vals.min()
    w = np.exp(-0.5 * delta)
    w = w / w.sum()
    return [{"model": fits[i].model, "settings": dict(fits[i].settings), criterion: float(vals[i]),
             "delta": float(delta[i]), "weight": float(w[i])} for i in order]


def coverage(fits_truth: list[tuple[PSFFit, dict[str, float]]], level: str = "ci95") -> dict[str, float]:
    """Fraction of fits whose interval ``level`` ("ci68" or "ci95") contains the true value, per parameter.

    Parameters
    ----------
    fits_truth : pairs (fit, {param name: true value}).
    """
    names = fits_truth[0][1].keys()
    out = {}
    for n in names:
        hits = []
        for fit, truth in fits_truth:
            lo, hi = fit.params[n][level]
            hits.append(lo <= truth[n] <= hi)
        out[n] = float(np.mean(hits))
    return out


def predict(fit: PSFFit, model: PSFModel, r_mm: Any, *, n_draws: int | None = 400,
            rng: np.random.Generator | None = None) -> np.ndarray:
    """Posterior predictive mean curves a * M(r; theta) for samples of a fit's chain.

    Parameters
    ----------
    fit : a PSFFit of ``model`` (same name).
    model : the PSFModel the fit used.
    r_mm : (m,) radii in mm.
    n_draws : samples drawn from the chain (None: all).
    rng : Generator for the draw (default seeded 0, so figures are reproducible).

    Returns
    -------
    (S, m) array in the profile's units.
    """
    if fit.model != model.name:
        raise InputError(f"fit is of model {fit.model!r}, not {model.name!r}", name="model")
    r = np.asarray(r_mm, dtype=float)
    chain = fit.chain
    if n_draws is not None and chain.shape[0] > n_draws:
        rng = rng if rng is not None else np.random.default_rng(0)
        chain = chain[rng.choice(chain.shape[0], int(n_draws), replace=False)]
    col = {n: i for i, n in enumerate(fit.param_names)}
    theta = np.ones((chain.shape[0], len(model.param_names)))
    for i, n in enumerate(model.param_names):
        if n in col:
            theta[:, i] = chain[:, col[n]]
    amp = chain[:, col["amplitude"]] if "amplitude" in col else np.ones(chain.shape[0])
    return amp[:, None] * model.profile(r, theta)
