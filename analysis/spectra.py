"""Noise and signal spectra of a 2-D map: the noise level, the radially averaged power spectrum, and the
power-law model of the latent signal's spectrum that regularizes a deconvolution.

The Wiener-Hunt kernel (:mod:`labrig.analysis.kernels`) needs ``lambda(f) = sigma^2 / S_x(f)``: ``sigma`` is
estimated from the image (the median absolute Laplacian, after Immerkaer [2]_) or supplied; ``S_x`` is
modelled as a power law ``A f^-beta`` (natural images and skin textures follow one, [1]_), fitted to the
observed spectrum through ``S_y = |H_s|^2 S_x + sigma^2``. Where no noise is present the floating-point
rounding of the working precision (``u sqrt(log2 N)`` relative, the rms error of an FFT [3]_) is the noise,
so a noise-free deconvolution is still regularized at the level the arithmetic can resolve.

References
----------
.. [1] D. J. Field, "Relations between the statistics of natural images and the response properties of cortical
   cells", J. Opt. Soc. Am. A 4 (1987) 2379-2394.
.. [2] J. Immerkaer, "Fast noise variance estimation", Computer Vision and Image Understanding 64 (1996) 300-302.
.. [3] J. C. Schatzman, "Accuracy of the discrete Fourier transform and the fast Fourier transform",
   SIAM J. Sci. Comput. 17 (1996) 1150-1166.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from labrig.analysis.maps import check_map, positive_length

__all__ = [
    "DEFAULT_FFT_WORKERS",
    "estimate_noise",
    "frequency_radius",
    "radial_power_spectrum",
    "PowerLaw",
    "fit_power_law",
    "rounding_noise",
]

#: Threads of an FFT here when the caller names none (scipy.fft ``workers``); the FFT engine passes its own
#: :data:`labrig.analysis.deconvolution.FFT_WORKERS`.
DEFAULT_FFT_WORKERS = 2


def estimate_noise(image: np.ndarray, *, max_samples: int = 1_000_000) -> float:
    """Standard deviation of white noise in a 2-D map, from the median absolute Laplacian.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        The map (any units; the result has the same units).
    max_samples : int
        At most this many Laplacian values enter the median (evenly strided), for speed.

    Returns
    -------
    float
        ``sigma = 1.4826 median|N * y| / 6`` with Immerkaer's mask ``N = [[1,-2,1],[-2,4,-2],[1,-2,1]]``, whose
        response to white noise of variance ``sigma^2`` has variance ``36 sigma^2`` (Immerkaer 1996, eq. 2; the
        median replaces the mean for robustness to edges; 1.4826 = 1/Phi^-1(3/4)).
    """
    y = check_map(image, "image").astype(np.float64, copy=False)
    step = max(1, int(math.ceil(math.sqrt((y.shape[0] - 2) * (y.shape[1] - 2) / max_samples))))
    c = y[1:-1:step, 1:-1:step]
    sl = [slice(0, -2), slice(1, -1), slice(2, None)]

    def at(i: int, j: int) -> np.ndarray:
        return y[sl[i], sl[j]][::step, ::step]

    lap = (at(0, 0) + at(0, 2) + at(2, 0) + at(2, 2)) - 2.0 * (at(0, 1) + at(1, 0) + at(1, 2) + at(2, 1)) + 4.0 * c
    return float(1.482602218505602 * np.median(np.abs(lap)) / 6.0)


def frequency_radius(shape: tuple[int, int], pixel_mm: float) -> np.ndarray:
    """|f| in cycles/mm on the rfft2 grid of an image of ``shape``: array (shape[0], shape[1] // 2 + 1)."""
    fy = sfft.fftfreq(shape[0], d=pixel_mm)
    fx = sfft.rfftfreq(shape[1], d=pixel_mm)
    return np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)


def radial_power_spectrum(
    image: np.ndarray, pixel_mm: float, *, nbins: int = 40, window: bool = True,
    workers: int = DEFAULT_FFT_WORKERS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radially averaged power spectrum of a 2-D map, normalized per pixel.

    Parameters
    ----------
    image : ndarray, shape (H, W)
    pixel_mm : float
        Pixel pitch, mm.
    nbins : int
        Number of logarithmically spaced radial bins between ``2 / (min(H, W) pixel_mm)`` and the Nyquist
        frequency ``0.5 / pixel_mm``.
    window : bool
        Apply a separable Hann window (power renormalized by ``mean(w^2)``) so the image edges do not leak
        ``f^-2`` power into the spectrum.
    workers : int
        Threads of the FFT (scipy.fft ``workers``).

    Returns
    -------
    f : ndarray, shape (k,)
        Bin centres (mean |f| of the bin), cycles/mm; empty bins dropped.
    power : ndarray, shape (k,)
        Mean of ``|FFT(y - mean)|^2 / (H W)``: white noise of variance ``sigma^2`` gives ``sigma^2``.
    counts : ndarray, shape (k,)
        Number of frequency samples per bin.
    """
    y = check_map(image, "image").astype(np.float64)
    p = positive_length(pixel_mm, "pixel_mm")
    y = y - y.mean()
    if window:
        wy = np.hanning(y.shape[0] + 2)[1:-1]
        wx = np.hanning(y.shape[1] + 2)[1:-1]
        y = y * wy[:, None] * wx[None, :]
        norm = float(np.mean(wy**2) * np.mean(wx**2))
    else:
        norm = 1.0
    spec = np.abs(sfft.rfft2(y, workers=workers)) ** 2 / (y.size * norm)
    fr = frequency_radius(y.shape, p)
    return _bin_radial(fr, spec, p, min(y.shape), nbins)


def _bin_radial(fr: np.ndarray, spec: np.ndarray, pixel_mm: float, nmin: int, nbins: int):
    f_lo = 2.0 / (nmin * pixel_mm)
    f_hi = 0.5 / pixel_mm
    edges = np.geomspace(f_lo, f_hi, nbins + 1)
    idx = np.searchsorted(edges, fr.ravel()) - 1
    ok = (idx >= 0) & (idx < nbins)
    counts = np.bincount(idx[ok], minlength=nbins).astype(np.float64)
    psum = np.bincount(idx[ok], weights=spec.ravel()[ok], minlength=nbins)
    fsum = np.bincount(idx[ok], weights=fr.ravel()[ok], minlength=nbins)
    keep = counts > 0
    return fsum[keep] / counts[keep], psum[keep] / counts[keep], counts[keep]


@dataclass(frozen=True)
class PowerLaw:
    """Signal power spectral density model ``S_x(f) = amplitude * f^-beta`` (per-pixel normalization).

    ``f`` in cycles/mm; ``amplitude`` in (map units)^2 (cycles/mm)^beta.
    """

    amplitude: float
    beta: float

    def __call__(self, f_per_mm: np.ndarray) -> np.ndarray:
        f = np.maximum(np.asarray(f_per_mm, dtype=np.float64), 1e-300)
        with np.errstate(over="ignore"):
            s = self.amplitude * f ** (-self.beta)
        return np.minimum(s, np.finfo(np.float64).max / 4)


def fit_power_law(
    f: np.ndarray, power: np.ndarray, counts: np.ndarray, h_source: np.ndarray, sigma: float
) -> PowerLaw:
    """Fit ``S_x = A f^-beta`` to an observed radial spectrum ``S_y = |H_s|^2 S_x + sigma^2``.

    Weighted least squares in log-log over the bins where the signal is at least twice the noise floor and
    ``|H_s|^2 > 1e-2`` (relaxed to 1e-3, 1e-4, 1e-6 while fewer than 3 bins qualify; weights: the bin counts, since a periodogram bin average of ``n`` samples has relative
    variance ``1/n``). With fewer than three such bins the exponent falls back to ``beta = 2`` (Field 1987) and
    ``A`` matches the strongest bin.

    Parameters
    ----------
    f, power, counts : ndarray, shape (k,)
        Output of :func:`radial_power_spectrum` (or the same binning of another spectrum).
    h_source : ndarray, shape (k,)
        Source transfer at ``f``.
    sigma : float
        Noise standard deviation (map units).

    Returns
    -------
    PowerLaw
        ``beta`` clipped to [0, 6].
    """
    h2 = np.asarray(h_source, dtype=np.float64) ** 2
    sig = power - sigma**2
    use = np.zeros(f.shape, dtype=bool)
    # Where |H_s| is small the observed power is leakage and noise divided by a tiny number: use the bins where
    # the source still passes at least 1e-2 of the power (relaxed step by step if fewer than 3 bins remain).
    for h2_min in (1e-2, 1e-3, 1e-4, 1e-6):
        use = (sig > power * 0.5) & (h2 > h2_min) & (power > 0)
        if np.count_nonzero(use) >= 3:
            break
    if np.count_nonzero(use) >= 3:
        x = np.log(f[use])
        y = np.log(sig[use] / h2[use])
        w = counts[use]
        xm = np.average(x, weights=w)
        ym = np.average(y, weights=w)
        beta = -float(np.sum(w * (x - xm) * (y - ym)) / np.sum(w * (x - xm) ** 2))
        beta = float(np.clip(beta, 0.0, 6.0))
        log_a = float(np.average(y + beta * x, weights=w))
        return PowerLaw(math.exp(log_a), beta)
    beta = 2.0
    if power.size == 0 or not np.any(power > 0):
        return PowerLaw(max(sigma**2, 1e-300), beta)
    j = int(np.argmax(power))
    return PowerLaw(float(power[j] * f[j] ** beta / max(h2[j], 1e-6)), beta)


def rounding_noise(rms: float, npix: int, dtype: np.dtype) -> float:
    """Noise floor of floating-point FFT filtering: ``u * sqrt(log2 N) * rms`` (Schatzman 1996, sec. 3)."""
    u = float(np.finfo(dtype).eps) / 2.0
    return u * math.sqrt(max(math.log2(max(npix, 2)), 1.0)) * max(rms, np.finfo(np.float64).tiny)

