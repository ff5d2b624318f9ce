"""Fits of radial PSF profiles: least squares with covariance, and emcee posteriors with calibrated intervals.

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

Parameters are sampled in logarithms (``ln mua, ln musp, ln s`` for the dipole), where the posterior is
close to Gaussian and the affine-invariant ensemble mixes well. Priors: uniform in the log of each
model parameter within ``model.bounds``, uniform in ``ln s`` on [ln 1e-4, ln 1]; log-probability -inf
outside. Where a model has a pure scale parameter (``model.scale_param``, e.g. SoG ``Rd``) and the
amplitude is free, that parameter is fixed at 1 and ``a`` takes its role.

Proposals: emcee's differential-evolution move (ter Braak 2006) by default, about 4x shorter tau than the
stretch move on these posteriors (bench/psf_fit.py); walkers start in a ball drawn from the least-squares
covariance. Stopping rule (emcee documentation, "Saving & monitoring progress"): every ``check_every`` steps the
integrated autocorrelation time tau is estimated; the chain has converged when it is longer than
``tau_factor * max(tau)`` and every tau changed by less than ``tau_rtol`` since the last check. Burn-in
``2 max tau``, thinning ``max(1, tau_min/2)``. Hitting ``max_steps`` first warns with
:class:`labrig.errors.ConvergenceWarning`.

Checks
------
Every fit, whatever the model, carries :class:`FitChecks` (``PSFFit.checks``), so that a misfit or a profile
without information is said, not absorbed by the jitter or the prior:

* ``converged``: the stopping rule above.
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
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize

from labrig.analysis.psf_models import PSFModel
from labrig.errors import ConvergenceWarning, InputError

__all__ = ["PSFFit", "LSQFit", "FitChecks", "NoSignalError", "fit_psf", "fit_psf_lsq", "compare_models", "coverage",
           "integrated_time", "predict", "param_unit", "JITTER_BOUNDS"]

JITTER_BOUNDS = (1e-4, 1.0)  # prior bounds on the fractional extra scatter s (log-uniform)
_LN2PI = math.log(2.0 * math.pi)

# Thresholds of the fit checks (FitChecks; module notes "Checks"). Each adequacy test alone raises a false
# alarm in about 0.1 % of fits of an exact model with the stated noise.
SNR_MIN = 5.0  # total signal to noise sqrt(sum (y/sigma)^2) below which a profile is not fitted
FALL_Z = 3.0  # the weighted slope of value against radius must be below zero by this many standard errors
BOUND_FRACTION = 0.02  # posterior mass within a tenth of its 95 % width of a prior bound: piled at the bound
CHI2_P_MIN = 1e-3  # chi^2 with the stated noise: p-value below this is a misfit
RUNS_Z_MIN = -3.0  # Wald-Wolfowitz runs test of the residual signs: fewer runs than this z is structure
LAG1_Z_MAX = 3.0  # lag-1 autocorrelation of normalized residuals above this many 1/sqrt(m) is structure
JITTER_RATIO_MAX = 2.0  # fitted extra scatter over the stated noise (RMS over bins) above this: misfit absorbed
MUEFF_CORR_MAX = -0.9  # corr(ln mua, ln musp) below this: the posterior lies along constant mueff, and
IDENT_LN_WIDTH = 0.2  # a 95 % interval of mua or musp wider than this in ln (about +-10 %): not identified apart

#: Units of reported parameters (dimensionless where absent).
PARAM_UNITS = {"mua": "/mm", "musp": "/mm", "mueff": "/mm", "ell_mm": "mm"}


def param_unit(name: str) -> str:
    """The unit of a reported parameter ("/mm", "mm", or "" for a dimensionless one)."""
    return PARAM_UNITS.get(name, "")


# ---------------------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LSQFit:
    """Least-squares fit with a Gaussian covariance (in log parameters).

    Attributes
    ----------
    model, settings : model name and settings.
    param_names : reported parameters (model shape parameters, then ``amplitude``).
    best : (p,) best-fit values in the parameters' units.
    cov_log : (p, p) covariance of the natural logs of ``best`` (from (J^T J)^-1, scaled by the reduced
        chi^2 when that exceeds 1).
    ci68, ci95 : per parameter [low, high] from the log-normal approximation.
    chi2, dof : chi-square at the optimum and degrees of freedom.
    seconds : run time.
    """

    model: str
    settings: dict[str, Any]
    param_names: tuple[str, ...]
    best: np.ndarray
    cov_log: np.ndarray
    ci68: tuple[tuple[float, float], ...]
    ci95: tuple[tuple[float, float], ...]
    chi2: float
    dof: int
    seconds: float

    @property
    def params(self) -> dict[str, float]:
        return dict(zip(self.param_names, (float(v) for v in self.best), strict=True))


@dataclass(frozen=True, eq=False)
class PSFFit:
    """Posterior summary of an emcee fit of one radial profile.

    Attributes
    ----------
    model : model name; settings : its settings (n, beam_waist_mm, ...), JSON-serialisable.
    param_names : reported parameters: the model's sampled parameters, ``amplitude`` (unless fixed) and
        ``jitter`` (fractional extra scatter s).
    median : (p,) posterior medians.
    ci68, ci95 : per parameter (low, high) central credible intervals (16-84 %, 2.5-97.5 %).
    correlation : (p, p) posterior correlation matrix of the reported parameters.
    chain : (n, p) thinned, burnt-in posterior samples of the reported parameters.
    log_likelihood_max : max over the samples of ln L (amplitude at its conditional optimum).
    waic, bic : information criteria (lower is better); waic from pointwise log-likelihoods.
    n_data : number of bins; n_params : free parameters counted by BIC (amplitude included).
    converged : the stopping rule was met before ``max_steps`` (for ``fixed_steps`` runs: the chain is longer
        than ``tau_factor`` autocorrelation times at its end).
    acceptance_fraction : mean over walkers. tau : per sampled dimension, in steps. ess : per dimension.
    steps, nwalkers, seconds : chain length, ensemble size, wall time.
    profile_sha : digest of (r, value, sigma): fits with the same digest are comparable.
    amplitude_mode : "free" (marginalized) or "fixed".
    """

    model: str
    settings: dict[str, Any]
    param_names: tuple[str, ...]
    median: np.ndarray
    ci68: tuple[tuple[float, float], ...]
    ci95: tuple[tuple[float, float], ...]
    correlation: np.ndarray
    chain: np.ndarray
    log_likelihood_max: float
    waic: float
    bic: float
    n_data: int
    n_params: int
    converged: bool
    acceptance_fraction: float
    tau: tuple[float, ...]
    ess: tuple[float, ...]
    steps: int
    nwalkers: int
    seconds: float
    profile_sha: str
    amplitude_mode: str = "free"
    extra: dict[str, Any] = field(default_factory=dict)
    checks: FitChecks | None = None
    derived: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def informative(self) -> bool:
        """The profile determines the model's parameters (see :class:`FitChecks`)."""
        return True if self.checks is None else self.checks.informative

    @property
    def adequate(self) -> bool:
        """The model describes the profile within its stated noise (see :class:`FitChecks`)."""
        return True if self.checks is None else bool(self.checks.adequate)

    @property
    def identifiable(self) -> bool | None:
        """mua and musp are separately determined (None for a model without them)."""
        return None if self.checks is None else self.checks.identifiable

    @property
    def warnings(self) -> tuple[str, ...]:
        """What failed, in words: convergence, information, adequacy, identifiability."""
        return () if self.checks is None else self.checks.warnings

    @property
    def params(self) -> dict[str, dict[str, Any]]:
        """``{name: {"median": m, "ci68": [lo, hi], "ci95": [lo, hi]}}``."""
        return {
            n: {"median": float(m), "ci68": [float(a), float(b)], "ci95": [float(c), float(d)]}
            for n, m, (a, b), (c, d) in zip(self.param_names, self.median, self.ci68, self.ci95, strict=True)
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no chain): model, settings, params, diagnostics, criteria."""
        return {
            "model": self.model,
            "settings": dict(self.settings),
            "params": self.params,
            "correlation": {"names": list(self.param_names), "matrix": self.correlation.tolist()},
            "criteria": {"waic": self.waic, "bic": self.bic, "log_likelihood_max": self.log_likelihood_max,
                         "n_data": self.n_data, "n_params": self.n_params},
            "diagnostics": {
                "converged": bool(self.converged),
                "acceptance_fraction": float(self.acceptance_fraction),
                "tau": [float(t) for t in self.tau],
                "ess": [float(e) for e in self.ess],
                "steps": int(self.steps),
                "nwalkers": int(self.nwalkers),
                "seconds": float(self.seconds),
            },
            "amplitude_mode": self.amplitude_mode,
            "profile_sha": self.profile_sha,
            "checks": None if self.checks is None else self.checks.to_dict(),
            "derived": {k: dict(v) for k, v in self.derived.items()},
        }


@dataclass(frozen=True)
class FitChecks:
    """What a fit can be trusted for, the same for every model (module notes, "Checks").

    Attributes
    ----------
    converged : the sampler's stopping rule was met (emcee: chain longer than ``tau_factor`` tau).
    informative : the profile carries signal above its noise and falls with radius, and no model parameter's
        posterior is piled at a prior bound.
    adequate : the model describes the data within the stated noise: chi^2/dof with the stated sigma,
        no structure in the normalized residuals (runs test, lag-1 autocorrelation), no fitted jitter far
        above the stated noise. None where no fit was made (no signal).
    identifiable : mua and musp are separately determined; False when their posterior lies along constant
        mueff = sqrt(3 mua (mua + musp)) and is wide along it (then report mueff, ``PSFFit.derived["mueff"]``).
        None for models without (mua, musp) and where no fit was made.
    warnings : one sentence per failed check (and the convergence warning), naming it and its numbers.
    numbers : the statistics behind the flags (snr, chi2, dof, chi2_p, runs_z, lag1_z, jitter_ratio,
        bound_fraction per parameter, corr_ln_mua_musp, ln_width95).
    """

    converged: bool
    informative: bool
    adequate: bool | None
    identifiable: bool | None
    warnings: tuple[str, ...] = ()
    numbers: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Informative, adequate and (where it applies) identifiable; convergence is reported apart."""
        return bool(self.informative and self.adequate is not False and self.identifiable is not False)

    def line(self) -> str:
        """"converged, informative, not adequate, ..." in one line ("not" where a check failed)."""
        parts = [("" if self.converged else "not ") + "converged", ("" if self.informative else "not ") + "informative"]
        if self.adequate is not None:
            parts.append(("" if self.adequate else "not ") + "adequate")
        if self.identifiable is not None:
            parts.append(("" if self.identifiable else "not ") + "identifiable (mua, musp)")
        return ", ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return {"converged": bool(self.converged), "informative": bool(self.informative),
                "adequate": None if self.adequate is None else bool(self.adequate),
                "identifiable": None if self.identifiable is None else bool(self.identifiable),
                "warnings": list(self.warnings), "numbers": _plain(self.numbers)}


def _plain(x: Any) -> Any:
    """JSON-ready copy: numpy scalars to floats, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(float(x)) else None
    return x


class NoSignalError(InputError):
    """A profile that is not a point-spread function (no signal above its noise, or not falling with radius):
    it is not fitted. ``checks`` holds the flags (informative False) and the numbers, as a fit would."""

    def __init__(self, message: str, *, checks: FitChecks) -> None:
        self.checks = checks
        super().__init__(message, name="profile")


# ---------------------------------------------------------------------------------------------------------
# problem set-up
# ---------------------------------------------------------------------------------------------------------


def _check_signal(r: np.ndarray, y: np.ndarray, s: np.ndarray) -> dict[str, float]:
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


def _profile_arrays(profile: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(r, value, sigma, r_sd or None) from a RadialProfile or a 3- or 4-tuple, checked."""
    if isinstance(profile, tuple | list) and len(profile) in (3, 4):
        r, y, s = profile[:3]
        rsd = profile[3] if len(profile) == 4 else None
    else:
        try:
            r, y, s = profile.r_mm, profile.value, profile.sigma
        except AttributeError:
            raise InputError("profile must be a RadialProfile or a tuple (r_mm, value, sigma[, r_sd_mm])",
                             name="profile") from None
        rsd = getattr(profile, "r_sd_mm", None)
    r = np.asarray(r, dtype=float)
    y = np.asarray(y, dtype=float)
    s = np.asarray(s, dtype=float)
    if r.ndim != 1 or y.shape != r.shape or s.shape != r.shape:
        raise InputError(f"r_mm, value and sigma must be 1-D of one length, got {r.shape}, {y.shape}, "
                         f"{s.shape}", name="profile")
    if r.size < 5:
        raise InputError(f"a fit needs at least 5 radial bins, got {r.size}; widen r_min/r_max or use more "
                         f"bins", name="profile")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(y)) and np.all(np.isfinite(s))):
        raise InputError("profile holds NaN or Inf (radius, value or sigma); drop those bins", name="profile")
    if np.any(r < 0):
        raise InputError("radii must be >= 0 mm", name="profile")
    if np.any(s <= 0):
        raise InputError("every sigma must be > 0; bins without an uncertainty cannot be weighted",
                         name="profile")
    if rsd is not None:
        rsd = np.asarray(rsd, dtype=float)
        if rsd.shape != r.shape or not np.all(np.isfinite(rsd)) or np.any(rsd < 0) or np.any(rsd > r):
            raise InputError("r_sd_mm must be finite, >= 0 and <= r_mm per bin", name="profile")
        if not np.any(rsd > 0):
            rsd = None
    return r, y, s, rsd


def _sha(*arrays: np.ndarray | None) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is not None:
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


class _Problem:
    """Log-parameter bookkeeping shared by least squares and MCMC."""

    def __init__(self, model: PSFModel, r, y, s, amplitude: str, rsd: np.ndarray | None = None) -> None:
        if amplitude not in ("free", "fixed"):
            raise InputError(f"amplitude must be 'free' or 'fixed', got {amplitude!r}", name="amplitude")
        self.model, self.r, self.y, self.sig = model, r, y, s
        # bin average of the model over the bin's pixel radii: two-point rule at r +- sd (exact for a model
        # quadratic across the bin; removes the curvature bias of comparing a bin mean with M(mean r))
        self.m = r.size
        self.r_eval = r if rsd is None else np.concatenate([r - rsd, r + rsd])
        self.rsd = rsd
        self.var0 = s * s
        self.amplitude = amplitude
        k = len(model.param_names)
        self.fixed_idx: int | None = None
        if amplitude == "free" and model.scale_param is not None:
            self.fixed_idx = model.param_names.index(model.scale_param)
        self.free_idx = [i for i in range(k) if i != self.fixed_idx]
        self.names = tuple(model.param_names[i] for i in self.free_idx)
        self.lo = np.log([model.bounds[i][0] for i in self.free_idx])
        self.hi = np.log([model.bounds[i][1] for i in self.free_idx])

    def theta(self, u_model: np.ndarray) -> np.ndarray:
        """Model parameter array (..., k) from log free parameters (..., q)."""
        k = len(self.model.param_names)
        out = np.ones(u_model.shape[:-1] + (k,))
        out[..., self.free_idx] = np.exp(u_model)
        return out

    def shape(self, u_model: np.ndarray) -> np.ndarray:
        return self.shape_var(u_model)[0]

    def shape_var(self, u_model: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Model values and the model's own variance (a Monte Carlo model's ``profile_and_variance``: its
        values over each bin and their MC variance, added to the likelihood's; else None)."""
        hook = getattr(self.model, "profile_and_variance", None)
        if hook is not None:
            return hook(self.r, self.rsd, self.theta(u_model))
        return self._shape(u_model), None

    def _shape(self, u_model: np.ndarray) -> np.ndarray:
        out = self.model.profile_unchecked(self.r_eval, self.theta(u_model))
        if self.r_eval.size == self.m:
            return out
        return 0.5 * (out[..., :self.m] + out[..., self.m:])


# ---------------------------------------------------------------------------------------------------------
# least squares
# ---------------------------------------------------------------------------------------------------------


def _lsq_core(prob: _Problem, n_grid: int = 9, n_starts: int = 3):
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
        return (prob.y - amp * m) / prob.sig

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
    amplitude : "free" (fit a scale factor) or "fixed" (the profile is absolute, a = 1).

    Returns
    -------
    LSQFit with parameters in their units and intervals from the log-normal approximation
    (cov of log parameters = (J^T J)^-1 * max(1, chi2/dof)).
    """
    t0 = time.perf_counter()
    r, y, s, rsd = _profile_arrays(profile)
    prob = _Problem(model, r, y, s, amplitude, rsd)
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


class _LogProb:
    """Vectorized log-posterior over (nwalkers, q+1) arrays: log model parameters, then ln s."""

    def __init__(self, prob: _Problem, a0: float) -> None:
        self.p = prob
        self.a0 = a0
        self.lo = np.concatenate([prob.lo, [math.log(JITTER_BOUNDS[0])]])
        self.hi = np.concatenate([prob.hi, [math.log(JITTER_BOUNDS[1])]])

    def parts(self, u: np.ndarray):
        """Per-sample (M, V, b, c) for points inside the prior; u (n, q+1)."""
        M, mc_var = self.p.shape_var(u[:, :-1])
        amp_ref = self.a0 if self.p.amplitude == "free" else 1.0
        sM = (np.exp(u[:, -1]) * amp_ref)[:, None] * M
        V = self.p.var0 + sM * sM
        if mc_var is not None:  # the model's own Monte Carlo variance, in the profile's units
            V = V + amp_ref * amp_ref * mc_var
        return M, V

    def loglike(self, u: np.ndarray) -> np.ndarray:
        M, V = self.parts(u)
        y = self.p.y
        iV = 1.0 / V
        logdet = np.log(V).sum(axis=1)
        if self.p.amplitude == "free":
            MiV = M * iV
            b = MiV @ y
            c = np.einsum("ij,ij->i", MiV, M)
            quad = iV @ (y * y) - b * b / c
            return -0.5 * (quad + logdet + np.log(c) + (y.size - 1) * _LN2PI)
        d = y - M
        return -0.5 * (np.einsum("ij,ij->i", d * d, iV) + logdet + y.size * _LN2PI)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(u)
        inside = np.all((u > self.lo) & (u < self.hi), axis=1)
        out = np.full(u.shape[0], -np.inf)
        if np.any(inside):
            ll = self.loglike(u[inside])
            out[inside] = np.where(np.isfinite(ll), ll, -np.inf)
        return out


def fit_psf(profile: Any, model: PSFModel, *, amplitude: str = "free", nwalkers: int = 64,
            max_steps: int = 20000, min_steps: int = 300, check_every: int = 100, tau_factor: float = 50.0,
            tau_rtol: float = 0.02, fixed_steps: int | None = None, max_chain: int = 4000, move: str = "de",
            rng: np.random.Generator | None = None, seed: int | None = None) -> PSFFit:
    """emcee posterior of a PSF model fitted to one channel's radial profile.

    Parameters
    ----------
    profile : RadialProfile or tuple (r_mm (m,), value (m,), sigma (m,)[, r_sd_mm (m,)]); value in any
        linear unit. Where the spread of radii in each bin is known (``r_sd_mm``), the model is averaged
        over the bin (two-point rule at r +- sd) instead of taken at the bin's mean radius.
    model : PSFModel (its settings, e.g. ``n`` and ``beam_waist_mm``, are fixed during the fit).
    amplitude : "free" (marginalized scale factor, reported as ``amplitude``) or "fixed" (value is already
        R(r) in 1/mm^2 per unit incident power).
    nwalkers : ensemble size (at least 2*ndim+2).
    max_steps : cap on steps; reaching it warns with ConvergenceWarning.
    min_steps : never stop before this many steps.
    check_every, tau_factor, tau_rtol : stopping rule (see module notes).
    fixed_steps : run exactly this many steps instead of the convergence stop (benchmarks, references).
    max_chain : most thinned samples kept in ``PSFFit.chain``.
    move : "de" (differential evolution, default) or "stretch" (emcee's default move).
    rng, seed : randomness (keyword-only): a numpy Generator, or a seed for a fresh one.

    Returns
    -------
    PSFFit
    """
    t0 = time.perf_counter()
    if rng is None:
        rng = np.random.default_rng(seed)
    r, y, s, rsd = _profile_arrays(profile)
    signal = _check_signal(r, y, s)
    prob = _Problem(model, r, y, s, amplitude, rsd)
    sol, q, free_amp = _lsq_core(prob)
    u_model = sol.x[:q]
    a0 = math.exp(sol.x[q]) if free_amp else 1.0
    ndim = q + 1
    if nwalkers < 2 * ndim + 2:
        raise InputError(f"nwalkers must be >= {2 * ndim + 2} for {ndim} dimensions, got {nwalkers}",
                         name="nwalkers")
    logp = _LogProb(prob, a0)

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

    import emcee  # heavy import kept local

    # differential-evolution proposals (ter Braak 2006): about 3x shorter tau than
    # the stretch move on these posteriors (bench/psf_fit.py prints both)
    moves = emcee.moves.DEMove() if move == "de" else None
    if move not in ("de", "stretch"):
        raise InputError(f"move must be 'de' or 'stretch', got {move!r}", name="move")
    sampler = emcee.EnsembleSampler(nwalkers, ndim, logp, vectorize=True, moves=moves)
    rs = np.random.RandomState(int(rng.integers(0, 2**31 - 1)))
    state = emcee.State(p0, random_state=rs.get_state())
    steps_total = fixed_steps if fixed_steps is not None else max_steps
    converged = False
    conv_msg: str | None = None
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
    elif not converged:
        conv_msg = (f"{model.name} fit stopped at max_steps={max_steps} before converging (chain {steps} steps, "
                    f"tau {np.round(tau, 1).tolist()}); results are less certain: raise max_steps")
        warnings.warn(ConvergenceWarning(conv_msg, tau=tau.tolist()), stacklevel=2)
    tau_max = float(np.max(tau)) if np.all(np.isfinite(tau)) else steps / 10.0
    tau_min = float(np.min(tau)) if np.all(np.isfinite(tau)) else 1.0
    burn = min(int(2 * tau_max), steps // 2)
    thin = max(1, int(0.5 * tau_min))
    flat_u = sampler.get_chain(discard=burn, thin=thin, flat=True)
    if flat_u.shape[0] > max_chain:
        flat_u = flat_u[rng.choice(flat_u.shape[0], max_chain, replace=False)]
    n_post = (steps - burn) * nwalkers
    ess = tuple(float(n_post / t) if np.isfinite(t) and t > 0 else float("nan") for t in tau)

    # reported samples: model parameters, amplitude (drawn from its Gaussian conditional), jitter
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
    checks, derived = _assess(prob, logp, flat_u, signal, converged, None if converged else conv_msg)
    return PSFFit(
        model=model.name, settings=dict(model.settings), param_names=tuple(names), median=med, ci68=ci68,
        ci95=ci95, correlation=corr, chain=chain, log_likelihood_max=ll_max, waic=waic, bic=bic,
        n_data=int(r.size), n_params=k_free, converged=bool(converged),
        acceptance_fraction=float(np.mean(sampler.acceptance_fraction)), tau=tuple(float(t) for t in tau),
        ess=ess, steps=int(steps), nwalkers=int(nwalkers), seconds=time.perf_counter() - t0,
        profile_sha=_sha(r, y, s, rsd), amplitude_mode=amplitude,
        extra={"burn": burn, "thin": thin, "fixed_steps": fixed_steps, "lsq_x": np.exp(sol.x).tolist()},
        checks=checks, derived=derived,
    )


def _runs_z(e: np.ndarray) -> float:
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


def _assess(prob: _Problem, logp: _LogProb, flat_u: np.ndarray, signal: dict[str, float], converged: bool,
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
    M, V = logp.parts(u_med[None, :])
    _M0, V0 = logp.parts(u_nojit[None, :])
    M, V, V0 = M[0], V[0], V0[0]
    y = prob.y
    if prob.amplitude == "free":
        a_med = float(np.sum(y * M / V) / np.sum(M * M / V))
        a_0 = float(np.sum(y * M / V0) / np.sum(M * M / V0))
    else:
        a_med = a_0 = 1.0
    chi2 = float(np.sum((y - a_0 * M) ** 2 / V0))
    dof = max(1, y.size - q - (1 if prob.amplitude == "free" else 0))
    from scipy import stats

    chi2_p = float(stats.chi2.sf(chi2, dof))
    e = ((y - a_med * M) / np.sqrt(V))[order]
    runs_z = _runs_z(e)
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
        mueff = np.sqrt(3.0 * mua * (mua + musp))  # diffusion's effective attenuation (docs/physics.md)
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


def _pointwise(prob: _Problem, M: np.ndarray, V: np.ndarray, rng: np.random.Generator):
    """Pointwise log-likelihood (S, m) with the amplitude drawn from its conditional; amplitudes (S,)."""
    y = prob.y
    if prob.amplitude == "free":
        b = np.sum(y * M / V, axis=1)
        c = np.sum(M * M / V, axis=1)
        amps = b / c + rng.standard_normal(b.shape) / np.sqrt(c)
    else:
        amps = np.ones(M.shape[0])
    ll = -0.5 * ((y - amps[:, None] * M) ** 2 / V + np.log(V) + _LN2PI)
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
