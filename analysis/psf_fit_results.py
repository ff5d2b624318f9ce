"""The results of the PSF fits (:mod:`labrig.analysis.psf_fit`): least squares (:class:`LSQFit`), posteriors
(:class:`PSFFit`), the fit checks each carries (:class:`FitChecks`), the error of a profile without a PSF in it
(:class:`NoSignalError`), and the units of the reported parameters."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.errors import InputError

#: Units of reported parameters (dimensionless where absent).
PARAM_UNITS = {"mua": "/mm", "musp": "/mm", "mueff": "/mm", "ell_mm": "mm"}


def param_unit(name: str) -> str:
    """The unit of a reported parameter ("/mm", "mm", or "" for a dimensionless one)."""
    return PARAM_UNITS.get(name, "")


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
    """Posterior summary of an MCMC fit of one radial profile (labrig.analysis.psf_fit; sampler in ``extra``).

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
    steps, nwalkers, seconds : steps run (burn-in included), ensemble size, wall time.
    extra : sampler details: ``sampler`` (the algorithm's version name, :func:`labrig.analysis.psf_fit.sampler_version`;
        also in ``to_dict()["diagnostics"]``), ``burn`` (steps not kept), ``thin``, and per sampler more.
    profile_sha : digest of (r, value, sigma): fits with the same digest are comparable.
    amplitude_mode : "free" (marginalized), "fixed" or "prior" (sampled with the calibration's log-normal prior).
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
                "sampler": str(self.extra.get("sampler", "")),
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
    converged : the sampler's stopping rule was met (chain longer than ``tau_factor`` tau and, for the default
        sampler, every effective sample size at least its target).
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
                "warnings": list(self.warnings), "numbers": plain(self.numbers)}


def plain(x: Any) -> Any:
    """JSON-ready copy: numpy scalars to floats, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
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
