"""The fit problem shared by least squares and the sampler (:mod:`labrig.analysis.psf_fit`): a profile's arrays,
checked; the log-parameter bookkeeping of a model against them (:class:`Problem`); and the vectorized
log-posterior with the amplitude marginalized (:class:`LogProb`; the likelihood is in the module notes of
:mod:`labrig.analysis.psf_fit`).

Amplitude modes: "free" (a flat prior on a, marginalized in closed form), "fixed" (a = 1: an absolute profile
whose calibration is exact) and a prior (:class:`labrig.psf_absolute.AmplitudePrior`, passed as ``amplitude``:
the string "prior" carrying a log-normal prior ln a ~ N(ln a_m, sd^2), the calibration's own error).

Why the prior is sampled, not marginalized. The likelihood is Gaussian in a, so with a flat prior (or a Gaussian
one, N(mu, tau^2)) the a-integral is closed:

    int N(y; a M, V) N(a; mu, tau^2) da  =  exp(-1/2 [S - b'^2/c' + mu^2/tau^2]) / sqrt((2 pi)^m prod V tau^2 c'),
    S = sum y^2/V,  b' = b + mu/tau^2,  c' = c + 1/tau^2                (completing the square in a)

but with a log-normal prior, int N(y; a M, V) exp(-(ln a - ln a_m)^2 / 2 sd^2) / (a sd sqrt(2 pi)) da has no
closed form (a Gaussian times a log-normal). Rather than approximate the log-normal by that Gaussian
(mu = a_m, tau = a_m sd, error O(sd^2) in the density, and the fit's reported amplitude draws, which come from
the flat-prior conditional N(b/c, 1/c), would then ignore the prior), u = ln a is sampled as one more parameter,
exactly: the prior density in u is N(u; ln a_m, sd^2) (the Jacobian da = a du turns the log-normal in a into a
normal in u), the model is a M(r; theta), and the likelihood is the fixed-amplitude one. The mode runs as
"fixed" in the fitting code (the amplitude is then a model parameter named ``amplitude``), so the fit reports its
posterior, and the fit checks count it as a parameter. :meth:`LogProb.marginal_loglike` gives the integral over
u numerically (Gauss-Hermite about the conditional mode), for tests and comparisons.

Covariance modes (``covariance``; docs/physics.md section 15). "diagonal": the bins independent, V_j =
sigma_j^2 + (s a0 M_j)^2 + a0^2 var_mc,j (the model's conservative per-bin MC variance), as above. "full": the
profile's covariance and the model's exact one,

    S = diag(sigma^2 + (s a0 M)^2) + (y y') o K + a0^2 C_mc(theta),

K the profile's relative texture covariance (``RadialProfile.texture_rel_cov``, dense; none: 0) and C_mc the
model's Monte Carlo covariance across the bins (``profile_and_covariance``: tridiagonal; a model with only
``profile_and_variance``: diagonal). With the amplitude free (flat prior) the a-integral of N(y; a M, S) is, by
completing the square in a (b = M'S^-1 y, c = M'S^-1 M, q = y'S^-1 y):

    ln L = -1/2 [ q - b^2/c + ln det S + ln c + (m - 1) ln 2 pi ]

(the diagonal formula above with S for diag(V)); amplitude fixed or sampled: the Gaussian
-1/2 [ (y - M)'S^-1 (y - M) + ln det S + m ln 2 pi ]. Without a texture S is tridiagonal and the four forms
come from one LDL' sweep per walker (:func:`labrig.analysis.psf_mc.tridiagonal_forms`, O(m)); with one, a
batched Cholesky per walker (m ~ 40).
"""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np

from labrig.analysis.psf_models import PSFModel
from labrig.errors import InputError

JITTER_BOUNDS = (1e-4, 1.0)  # prior bounds on the fractional extra scatter s (log-uniform)
LN2PI = math.log(2.0 * math.pi)
#: the likelihood's covariance modes (module notes)
COVARIANCES = ("diagonal", "full")
#: what scales a relative texture covariance K into the profile's units (module notes): the data, y_k y_l, or the
#: model, a0^2 M_k M_l (fit_psf's: the data's weights favour bins that fluctuated low)
TEXTURE_SCALES = ("data", "model")
#: half-width in ln a of the sampler's box around a prior's median: max(AMP_BOX_SD prior sds, AMP_BOX_MIN); a
#: posterior piled at its edge is a calibration the profile contradicts (a factor e^0.5 = 1.65 at least)
AMP_BOX_SD, AMP_BOX_MIN = 12.0, 0.5


def amplitude_prior_of(amplitude: Any) -> Any:
    """The AmplitudePrior an ``amplitude`` argument carries, or None (duck-typed: median, sd_ln)."""
    if isinstance(amplitude, str) and amplitude == "prior" and hasattr(amplitude, "sd_ln"):
        return amplitude
    return None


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


def profile_texture(profile: Any, m: int) -> np.ndarray | None:
    """The profile's relative texture covariance K (m, m) (``RadialProfile.texture_rel_cov``), checked, or None
    (a tuple profile, no estimate, or an estimate that found no texture: K = 0)."""
    K = getattr(profile, "texture_rel_cov", None)
    if K is None:
        return None
    K = np.asarray(K, dtype=float)
    if K.shape != (m, m):
        raise InputError(f"texture_rel_cov must be ({m}, {m}) for a profile of {m} bins, got {K.shape}",
                         name="texture_rel_cov")
    if not np.all(np.isfinite(K)):
        raise InputError("texture_rel_cov holds NaN or Inf; estimate the texture again or leave it out",
                         name="texture_rel_cov")
    if np.max(np.abs(K - K.T), initial=0.0) > 1e-12 * max(float(np.max(np.abs(K), initial=0.0)), 1e-300):
        raise InputError("texture_rel_cov must be symmetric", name="texture_rel_cov")
    if np.any(np.diag(K) < 0) or np.linalg.eigvalsh(K).min(initial=0.0) < -1e-9 * max(float(np.max(np.diag(K))), 1e-300):
        raise InputError("texture_rel_cov must be positive semidefinite (a covariance)", name="texture_rel_cov")
    if not np.any(K != 0):
        return None
    return K


def check_covariance(covariance: str) -> str:
    if covariance not in (*COVARIANCES, "auto"):
        raise InputError(f"covariance must be 'auto', 'diagonal' or 'full', got {covariance!r}", name="covariance")
    return covariance


def profile_digest(*arrays: np.ndarray | None) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is not None:
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


class Problem:
    """Log-parameter bookkeeping shared by least squares and MCMC."""

    def __init__(self, model: PSFModel, r, y, s, amplitude: str, rsd: np.ndarray | None = None, *,
                 covariance: str = "diagonal", texture: np.ndarray | None = None,
                 texture_scale: str = "data") -> None:
        if texture_scale not in TEXTURE_SCALES:
            raise InputError(f"texture_scale must be one of {', '.join(TEXTURE_SCALES)}, got {texture_scale!r}",
                             name="texture_scale")
        #: what scales the relative texture covariance K (module notes): "data" (y y') or "model" (a0^2 M M')
        self.texture_scale = texture_scale
        if check_covariance(covariance) == "auto":
            covariance = "full" if texture is not None else "diagonal"
        if covariance == "diagonal" and texture is not None:
            raise InputError("a texture covariance needs covariance 'full' (or 'auto'): the diagonal likelihood "
                             "takes the bins as independent", name="covariance")
        #: "diagonal" or "full" (module notes); ``texture``: the profile's K (m, m) or None
        self.covariance = covariance
        self.texture = texture
        prior = amplitude_prior_of(amplitude)
        if prior is None and amplitude not in ("free", "fixed"):
            if amplitude == "prior":
                raise InputError("amplitude 'prior' needs the prior itself: pass a labrig.psf_absolute.AmplitudePrior "
                                 "(fit_session(white_reflectance=..., white_reflectance_sd=...) makes one)",
                                 name="amplitude")
            raise InputError(f"amplitude must be 'free', 'fixed' or an AmplitudePrior, got {amplitude!r}",
                             name="amplitude")
        self.amp_prior = prior
        if prior is not None:  # sampled as a model parameter with the fixed-amplitude likelihood (module notes)
            amplitude = "fixed"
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
        self.model_idx = list(self.free_idx)  # the model's own sampled parameters
        self.names = tuple(model.param_names[i] for i in self.free_idx)
        self.lo = np.log([model.bounds[i][0] for i in self.free_idx])
        self.hi = np.log([model.bounds[i][1] for i in self.free_idx])
        if prior is not None:  # ln a: the last sampled parameter (index k: beyond the model's own)
            if "amplitude" in model.param_names:
                raise InputError(f"{model.name} has a parameter named 'amplitude'; it cannot take an amplitude prior",
                                 name="amplitude")
            if model.scale_param is not None:
                raise InputError(f"{model.name} has its own scale ({model.scale_param}); an amplitude prior would be "
                                 "degenerate with it: fit it with amplitude 'fixed' or 'free'", name="amplitude")
            half = max(AMP_BOX_SD * prior.sd_ln, AMP_BOX_MIN)
            self.free_idx = self.model_idx + [k]
            self.names = self.names + ("amplitude",)
            self.lo = np.append(self.lo, math.log(prior.median) - half)
            self.hi = np.append(self.hi, math.log(prior.median) + half)

    def theta(self, u_model: np.ndarray) -> np.ndarray:
        """Model parameter array (..., k) from log free parameters (..., q) (an amplitude prior's ln a, the last
        column, is not a model parameter: see :meth:`log_amplitude`)."""
        k = len(self.model.param_names)
        out = np.ones(u_model.shape[:-1] + (k,))
        out[..., self.model_idx] = np.exp(u_model[..., :len(self.model_idx)])
        return out

    def log_amplitude(self, u_model: np.ndarray) -> np.ndarray | None:
        """ln a (...,) of sampled points under an amplitude prior, else None."""
        return None if self.amp_prior is None else u_model[..., len(self.model_idx)]

    def shape(self, u_model: np.ndarray) -> np.ndarray:
        return self.shape_var(u_model)[0]

    def shape_var(self, u_model: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Model values and the model's own variance (a Monte Carlo model's ``profile_and_variance``: its
        values over each bin and their MC variance, added to the likelihood's; else None)."""
        hook = getattr(self.model, "profile_and_variance", None)
        if hook is not None:
            M, var = hook(self.r, self.rsd, self.theta(u_model))
        else:
            M, var = self._shape(u_model), None
        ln_a = self.log_amplitude(u_model)
        if ln_a is not None:  # the sampled amplitude scales the model and its own variance
            a = np.exp(ln_a)[..., None]
            M = M * a
            var = None if var is None else var * (a * a)
        return M, var

    def shape_cov(self, u_model: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Model values, the model's own MC variance (diagonal) and its covariance between neighbouring bins
        (``profile_and_covariance``: (n, m - 1)), None where the model has none; scaled by a sampled amplitude
        as :meth:`shape_var`. A model with only ``profile_and_variance`` has a diagonal covariance (cov1 None)."""
        hook = getattr(self.model, "profile_and_covariance", None)
        if hook is None:
            M, var = self.shape_var(u_model)
            return M, var, None
        M, var, cov1 = hook(self.r, self.rsd, self.theta(u_model))
        ln_a = self.log_amplitude(u_model)
        if ln_a is not None:
            a = np.exp(ln_a)[..., None]
            M, var, cov1 = M * a, var * (a * a), cov1 * (a * a)
        return M, var, cov1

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
        self.full = prob.covariance == "full"
        #: the data's own covariance without the jitter: diag(sigma^2) + (y y') o K (full mode; None: diagonal)
        self.S_data: np.ndarray | None = None
        #: texture scaled by the model: K, added per sample as amp_ref^2 (M M') o K (None: scaled by the data)
        self.K_model: np.ndarray | None = None
        if self.full and prob.texture is not None:
            if prob.texture_scale == "model":
                self.S_data = np.diag(prob.var0)
                self.K_model = prob.texture
                self._tex_w = 1.0 / (prob.var0 + prob.y * prob.y * np.diag(prob.texture))
            else:
                self.S_data = np.diag(prob.var0) + np.outer(prob.y, prob.y) * prob.texture

    @property
    def dense(self) -> bool:
        """The full mode with a texture: S is dense (a Cholesky per walker); else tridiagonal or diagonal."""
        return self.S_data is not None

    def cov_parts(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Full mode: per sample M (n, m) and the tridiagonal part of S without the texture, its diagonal
        d = sigma^2 + (s a0 M)^2 + a0^2 var_mc (n, m) and off-diagonal e = a0^2 cov1_mc (n, m - 1)."""
        M, var, cov1 = self.p.shape_cov(u[:, :-1])
        amp_ref = self.a0 if self.p.amplitude == "free" else 1.0
        sM = (np.exp(u[:, -1]) * amp_ref)[:, None] * M
        d = self.p.var0 + sM * sM
        a2 = amp_ref * amp_ref
        if var is not None:
            d = d + a2 * var
        e = np.zeros((M.shape[0], max(M.shape[1] - 1, 0))) if cov1 is None else a2 * cov1
        return M, d, e

    def covariance_matrix(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per sample M (n, m) and the likelihood's covariance S (n, m, m), dense, whichever the mode (the
        diagonal mode's S is diag(V)): for the checks and the pointwise likelihood, not the sampler's loop."""
        if not self.full:
            M, V = self.parts(u)
            S = np.zeros(V.shape + (V.shape[-1],))
            i = np.arange(V.shape[-1])
            S[:, i, i] = V
            return M, S
        M, d, e = self.cov_parts(u)
        m = M.shape[1]
        S = np.zeros((M.shape[0], m, m)) if self.S_data is None else np.repeat(self.S_data[None], M.shape[0], 0)
        i = np.arange(m)
        S[:, i, i] += d - (0.0 if self.S_data is None else self.p.var0)
        S[:, i[:-1], i[1:]] += e
        S[:, i[1:], i[:-1]] += e
        if self.K_model is not None:  # the texture multiplies the spot: its covariance scales with the model
            aM = self.texture_scale_of(M)
            S += aM[:, :, None] * aM[:, None, :] * self.K_model[None]
        return M, S

    def texture_scale_of(self, M: np.ndarray) -> np.ndarray:
        """What scales K at each sample's model M (n, m) under texture_scale "model": the model in the data's
        units, a_hat(theta) M, a_hat = sum w y M / sum w M^2 with w = 1 / (sigma^2 + y^2 K_kk) (free amplitude:
        a fixed a0 instead would let ln det S favour shapes whose unit-amplitude M is small, a pull the a-integral
        does not balance); the amplitude fixed or sampled: M itself (it carries the amplitude)."""
        if self.p.amplitude != "free":
            return M
        w = self._tex_w
        with np.errstate(invalid="ignore", divide="ignore"):
            a_hat = (M * w) @ self.p.y / np.einsum("nm,nm->n", M * w, M)
        return np.where(np.isfinite(a_hat), a_hat, self.a0)[:, None] * M

    def _forms(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Full mode: (q = y'S^-1 y, b = M'S^-1 y, c = M'S^-1 M, ln det S, finite) per sample; rows whose S is
        not finite or not positive definite (a model outside its support) come back with finite False."""
        y = self.p.y
        if not self.dense:
            from labrig.analysis.psf_mc import tridiagonal_forms

            M, d, e = self.cov_parts(u)
            ok = np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(M), axis=1)
            ok &= np.all(d > 0, axis=1)
            d = np.where(ok[:, None], d, 1.0)
            e = np.where(ok[:, None], e, 0.0)
            Mz = np.where(ok[:, None], M, 0.0)
            with np.errstate(invalid="ignore", divide="ignore"):
                q, b, c, logdet = tridiagonal_forms(d, e, y, Mz)
            return q, b, c, logdet, ok & np.isfinite(logdet)
        M, S = self.covariance_matrix(u)
        n, m = M.shape
        ok = np.all(np.isfinite(S.reshape(n, -1)), axis=1) & np.all(np.isfinite(M), axis=1)
        # one Cholesky of S bordered by Y = [y, M] gives z = L^-1 Y too: for B = [[S, Y], [Y', C]] = L_B L_B',
        # L_B's last rows are (L^-1 Y)' (block Cholesky: Golub & Van Loan, Matrix Computations, 4th ed., 4.2.9),
        # no triangular solve; C = 2 Y'D^-1 Y + diag(Y'D^-1 Y), D = diag(sigma^2) <= S, keeps its Schur
        # complement C - Y'S^-1 Y positive definite
        Y = np.stack([np.broadcast_to(y, (n, m)), np.where(ok[:, None], M, 0.0)], axis=2)  # (n, m, 2)
        YD = Y / self.p.var0[None, :, None]
        G = np.einsum("nmi,nmj->nij", Y, YD)
        B = np.empty((n, m + 2, m + 2))
        B[:, :m, :m] = np.where(ok[:, None, None], S, np.eye(m))
        B[:, :m, m:] = Y
        B[:, m:, :m] = Y.transpose(0, 2, 1)
        B[:, m:, m:] = 2.0 * G + G * np.eye(2)
        LB = np.zeros_like(B)
        try:
            LB[:] = np.linalg.cholesky(B)
        except np.linalg.LinAlgError:  # one not positive definite: row by row, that one out
            for i in range(n):
                try:
                    LB[i] = np.linalg.cholesky(B[i])
                except np.linalg.LinAlgError:
                    ok[i] = False
                    LB[i] = np.eye(m + 2)
        zy, zm = LB[:, m, :m], LB[:, m + 1, :m]  # L^-1 y, L^-1 M
        q = np.einsum("nm,nm->n", zy, zy)
        b = np.einsum("nm,nm->n", zm, zy)
        c = np.einsum("nm,nm->n", zm, zm)
        logdet = 2.0 * np.log(np.diagonal(LB[:, :m, :m], axis1=1, axis2=2)).sum(axis=1)
        return q, b, c, logdet, ok & np.isfinite(logdet)

    def _loglike_full(self, u: np.ndarray) -> np.ndarray:
        q, b, c, logdet, ok = self._forms(u)
        m = self.p.y.size
        with np.errstate(invalid="ignore", divide="ignore"):
            if self.p.amplitude == "free":  # a integrated out (flat prior): module notes
                ll = -0.5 * (q - b * b / c + logdet + np.log(c) + (m - 1) * LN2PI)
            else:  # (y - M)'S^-1 (y - M) = q - 2 b + c
                ll = -0.5 * (q - 2.0 * b + c + logdet + m * LN2PI)
        return np.where(ok, ll, -np.inf)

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
        if self.full:
            return self._loglike_full(u)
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

    def log_prior_amplitude(self, u: np.ndarray) -> np.ndarray | float:
        """The amplitude prior's log density in u = ln a (normalized: N(u; ln a_m, sd^2)), 0 without a prior."""
        pr = self.p.amp_prior
        if pr is None:
            return 0.0
        z = (u[:, len(self.p.model_idx)] - math.log(pr.median)) / pr.sd_ln
        return -0.5 * z * z - math.log(pr.sd_ln) - 0.5 * LN2PI

    def __call__(self, u: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(u)
        inside = np.all((u > self.lo) & (u < self.hi), axis=1)
        out = np.full(u.shape[0], -np.inf)
        if np.any(inside):
            ui = u[inside]
            ll = self.loglike(ui) + self.log_prior_amplitude(ui)
            out[inside] = np.where(np.isfinite(ll), ll, -np.inf)
        return out

    def marginal_loglike(self, u_rest: np.ndarray, n_nodes: int = 24) -> np.ndarray:
        """Under an amplitude prior: ln of the likelihood integrated over the prior of ln a, at points u_rest
        (n, q) of the other parameters (model logs, then ln s; no ln a column): ln int L(u, ln a) N(ln a) d ln a.
        Adaptive Gauss-Hermite in u = ln a about the integrand's mode (Newton steps, the likelihood being a
        quadratic in a = e^u): exact to quadrature error for this smooth, unimodal integrand."""
        pr = self.p.amp_prior
        if pr is None:
            raise InputError("marginal_loglike is for a fit with an amplitude prior", name="amplitude")
        u_rest = np.atleast_2d(u_rest)
        n = u_rest.shape[0]
        qm = len(self.p.model_idx)

        def full(ln_a: np.ndarray) -> np.ndarray:
            return np.concatenate([u_rest[:, :qm], ln_a[:, None], u_rest[:, qm:]], axis=1)

        def logf(ln_a: np.ndarray) -> np.ndarray:
            uu = full(ln_a)
            return self.loglike(uu) + self.log_prior_amplitude(uu)

        # mode and curvature in u by Newton on finite differences (a few steps; the integrand is log-concave here)
        mu = np.full(n, math.log(pr.median))
        h = 1e-4
        for _ in range(30):
            f0, fp, fm = logf(mu), logf(mu + h), logf(mu - h)
            g = (fp - fm) / (2 * h)
            c = (fp - 2 * f0 + fm) / (h * h)
            step = np.where(c < 0, -g / np.where(c < 0, c, -1.0), np.sign(g) * pr.sd_ln)
            step = np.clip(step, -pr.sd_ln * 3, pr.sd_ln * 3)
            mu = mu + step
            if np.all(np.abs(step) < 1e-10):
                break
        f0, fp, fm = logf(mu), logf(mu + h), logf(mu - h)
        curv = -(fp - 2 * f0 + fm) / (h * h)
        sd = 1.0 / np.sqrt(np.where(curv > 0, curv, 1.0 / pr.sd_ln**2))
        x, w = np.polynomial.hermite.hermgauss(n_nodes)  # int e^{-x^2} g(x) dx ~ sum w g(x)
        vals = np.stack([logf(mu + math.sqrt(2.0) * sd * xi) + xi * xi for xi in x], axis=1)
        mx = np.max(vals, axis=1, keepdims=True)
        return (mx[:, 0] + np.log(np.sum(w[None, :] * np.exp(vals - mx), axis=1))
                + np.log(math.sqrt(2.0) * sd))
