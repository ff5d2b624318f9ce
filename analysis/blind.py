"""Parametric blind estimation of a radially symmetric PSF from the image itself.

Method (after Carasso's APEX, which fits a parametric PSF to the decay of the image's Fourier transform [1]_,
here in the power-spectrum form used for parametric blind deconvolution [2]_): a latent image with a
power-law spectrum ``A f^-beta`` (Field 1987), blurred by a PSF of transfer ``H(f; theta)`` and observed with
white noise of variance ``N``, has the expected radial power spectrum::

    S_y(f) = A f^-beta |H(f; theta)|^2 + N

The log of a radial bin average of ``n`` periodogram samples (each exponentially distributed about
``S_y``) has standard deviation ``~ 1/sqrt(n)``, so ``sqrt(n) (log P - log S_y)`` are unit residuals; the four
parameters ``(log A, beta, log theta, log N)`` are found by nonlinear least squares started from a grid over
``theta``, and the uncertainty of ``theta`` from the Gauss-Newton covariance ``s^2 (J^T J)^-1`` with ``s^2`` the
reduced chi-square (at least 1). The PSF width and the spectral slope are partly degenerate: the reported
uncertainty includes that correlation.

References
----------
.. [1] A. S. Carasso, "Direct blind deconvolution", SIAM J. Appl. Math. 61 (2001) 1980-2007 (APEX).
.. [2] F. Orieux, J.-F. Giovannelli, T. Rodet, "Bayesian estimation of regularization and point spread
   function parameters for Wiener-Hunt deconvolution", J. Opt. Soc. Am. A 27 (2010) 1593-1607.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from labrig.analysis.kernels import RadialTransfer, burley_transfer, exp_over_r_transfer, gaussian_transfer
from labrig.analysis.spectra import estimate_noise, radial_power_spectrum
from labrig.errors import InputError

__all__ = ["FAMILIES", "BlindChannel", "BlindEstimate", "estimate_psf"]

#: One-parameter PSF families: name -> (parameter name, transfer factory). The parameter is a length in mm.
FAMILIES: dict[str, tuple[str, Callable[[float], RadialTransfer]]] = {
    "gaussian": ("sigma_mm", gaussian_transfer),
    "burley": ("d_mm", burley_transfer),
    "exp_over_r": ("ell_mm", exp_over_r_transfer),
}

_CH = ("R", "G", "B")


@dataclass(frozen=True)
class BlindChannel:
    """Blind estimate for one channel.

    Attributes
    ----------
    value, sigma : float
        PSF length parameter and its 1-sigma uncertainty, mm.
    beta : float
        Fitted spectral slope of the latent image.
    noise : float
        Fitted white-noise standard deviation (image units).
    chi2_reduced : float
        Reduced chi-square of the spectral fit (near 1 when the model describes the spectrum).
    """

    value: float
    sigma: float
    beta: float
    noise: float
    chi2_reduced: float


@dataclass(frozen=True)
class BlindEstimate:
    """Blind PSF estimate for the R, G, B channels (or one channel for a 2-D map)."""

    family: str
    param_name: str
    channels: tuple[BlindChannel, ...]

    def transfers(self) -> tuple[RadialTransfer, ...]:
        """The estimated transfers, one per channel."""
        make = FAMILIES[self.family][1]
        return tuple(make(c.value) for c in self.channels)

    def spec(self):
        """The estimate as a :class:`labrig.analysis.translucency.PSFSpec` (3 channels): ``gaussian`` as is,
        ``burley`` as ``normalized_diffusion`` with ``ell_mm = d`` (the shape length; ``A`` does not change the
        normalized kernel, set to 1)."""
        from labrig.analysis.translucency import PSFSpec

        if len(self.channels) != 3:
            raise InputError("a PSF spec needs three channels", name="estimate")
        if self.family == "gaussian":
            return PSFSpec("gaussian", tuple((c.value,) for c in self.channels))
        if self.family == "burley":
            return PSFSpec("normalized_diffusion", tuple((1.0, c.value) for c in self.channels))
        raise InputError(f"family {self.family!r} has no PSF-model equivalent; use transfers()", name="family")

    def summary(self) -> str:
        """One line per channel: value +- sigma mm, slope, noise, fit quality."""
        names = _CH if len(self.channels) == 3 else tuple(str(i) for i in range(len(self.channels)))
        return "\n".join(
            f"{n}: {self.family} {self.param_name} = {c.value:.4g} +- {c.sigma:.2g} mm "
            f"(spectral slope {c.beta:.2f}, noise {c.noise:.3g}, reduced chi2 {c.chi2_reduced:.2f})"
            for n, c in zip(names, self.channels, strict=True))


def _fit_channel(y: np.ndarray, pixel_mm: float, make: Callable[[float], RadialTransfer], nbins: int,
                 noise: float | None) -> BlindChannel:
    f, pw, cnt = radial_power_spectrum(y, pixel_mm, nbins=nbins, window=True)
    ok = pw > 0
    f, pw, cnt = f[ok], pw[ok], cnt[ok]
    if f.size < 8:
        raise InputError("too few usable frequencies for a blind estimate; give a larger image", name="image")
    logp = np.log(pw)
    wts = np.sqrt(cnt)
    sig0 = estimate_noise(y) if noise is None else float(noise)
    n0 = max(sig0**2, float(pw.min()) * 1e-3, 1e-300)
    fix_noise = noise is not None

    def model(par: np.ndarray) -> np.ndarray:
        log_a, beta, log_t = par[:3]
        log_n = math.log(n0) if fix_noise else par[3]
        h = make(math.exp(log_t))(f)
        sig = log_a - beta * np.log(f) + 2.0 * np.log(np.maximum(np.abs(h), 1e-300))
        return np.logaddexp(sig, log_n)

    def resid(par: np.ndarray) -> np.ndarray:
        return wts * (logp - model(par))

    lo_len, hi_len = 0.1 * pixel_mm, 0.5 * pixel_mm * min(y.shape)
    grid = np.geomspace(lo_len, hi_len, 25)
    best = None
    for t in grid:
        p0 = [float(logp[0] + 2.0 * math.log(f[0])), 2.0, math.log(t)] + ([] if fix_noise else [math.log(n0)])
        lb = [-np.inf, 0.0, math.log(lo_len)] + ([] if fix_noise else [math.log(n0) - 30])
        ub = [np.inf, 6.0, math.log(hi_len)] + ([] if fix_noise else [math.log(float(pw.max())) + 1])
        p0 = list(np.clip(p0, np.array(lb) + 1e-9, np.array(ub) - 1e-9))
        try:
            sol = optimize.least_squares(resid, p0, bounds=(lb, ub), method="trf", x_scale="jac", max_nfev=200)
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None or not np.all(np.isfinite(best.x)):
        raise InputError("the spectral fit failed; the image may be too flat or too small", name="image")
    m = best.fun.size - best.x.size
    chi2 = float(2.0 * best.cost / max(m, 1))
    jtj = best.jac.T @ best.jac
    try:
        cov = np.linalg.pinv(jtj) * max(chi2, 1.0)
    except np.linalg.LinAlgError:
        cov = np.full((best.x.size, best.x.size), np.inf)
    t = math.exp(best.x[2])
    s_log = math.sqrt(max(float(cov[2, 2]), 0.0))
    noise_fit = math.sqrt(n0) if fix_noise else math.exp(0.5 * best.x[3])
    return BlindChannel(value=t, sigma=t * s_log, beta=float(best.x[1]), noise=noise_fit, chi2_reduced=chi2)


def estimate_psf(
    image: np.ndarray,
    pixel_mm: float,
    *,
    family: str = "burley",
    noise: float | None = None,
    nbins: int = 48,
) -> BlindEstimate:
    """Estimate a radial PSF's length parameter per channel from the image's own power spectrum.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
        Linear image (for skin: the diffuse component or its shading), H, W >= 32.
    pixel_mm : float
        Pixel pitch, mm.
    family : str
        One of :data:`FAMILIES`: ``"burley"`` (normalized diffusion shape length ``d``), ``"gaussian"``
        (``sigma``), ``"exp_over_r"`` (``l``).
    noise : float or None
        Noise standard deviation if known (then fixed); None fits it (started from the Laplacian estimate).
    nbins : int
        Logarithmic radial bins of the spectrum.

    Returns
    -------
    BlindEstimate
    """
    if family not in FAMILIES:
        raise InputError(f"unknown family {family!r}; choose one of {', '.join(FAMILIES)}", name="family")
    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 2:
        chans = [a]
    elif a.ndim == 3 and a.shape[2] == 3:
        chans = [a[..., k] for k in range(3)]
    else:
        raise InputError(f"expected (H, W) or (H, W, 3), got shape {a.shape}", name="image")
    if min(a.shape[:2]) < 32:
        raise InputError(f"need at least 32x32 pixels for a spectrum, got {a.shape[:2]}", name="image")
    if not np.all(np.isfinite(a)):
        raise InputError("NaN or Inf pixels; fill or crop them before a blind estimate", name="image")
    p = float(pixel_mm)
    if not math.isfinite(p) or p <= 0:
        raise InputError(f"pixel_mm must be positive, got {pixel_mm!r}", name="pixel_mm")
    pname, make = FAMILIES[family]
    out = tuple(_fit_channel(c, p, make, nbins, noise) for c in chans)
    return BlindEstimate(family=family, param_name=pname, channels=out)
