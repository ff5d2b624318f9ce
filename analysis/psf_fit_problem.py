"""The fit problem shared by least squares and the sampler (:mod:`labrig.analysis.psf_fit`): a profile's arrays,
checked; the log-parameter bookkeeping of a model against them (:class:`Problem`); and the vectorized
log-posterior with the amplitude marginalized (:class:`LogProb`; the likelihood is in the module notes of
:mod:`labrig.analysis.psf_fit`)."""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np

from labrig.analysis.psf_models import PSFModel
from labrig.errors import InputError

JITTER_BOUNDS = (1e-4, 1.0)  # prior bounds on the fractional extra scatter s (log-uniform)
LN2PI = math.log(2.0 * math.pi)


def profile_arrays(profile: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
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


def profile_digest(*arrays: np.ndarray | None) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is not None:
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


class Problem:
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


class LogProb:
    """Vectorized log-posterior over (nwalkers, q+1) arrays: log model parameters, then ln s."""

    def __init__(self, prob: Problem, a0: float) -> None:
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
            return -0.5 * (quad + logdet + np.log(c) + (y.size - 1) * LN2PI)
        d = y - M
        return -0.5 * (np.einsum("ij,ij->i", d * d, iV) + logdet + y.size * LN2PI)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(u)
        inside = np.all((u > self.lo) & (u < self.hi), axis=1)
        out = np.full(u.shape[0], -np.inf)
        if np.any(inside):
            ll = self.loglike(u[inside])
            out[inside] = np.where(np.isfinite(ll), ll, -np.inf)
        return out
