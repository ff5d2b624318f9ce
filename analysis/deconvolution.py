"""Fourier-domain kernel design and deconvolution for radially symmetric point spread functions.

Forward model (one colour channel, one component map)::

    y = h_s * x + n,            n white, variance sigma^2 per pixel

with ``h_s`` the *source* PSF (normalized, plane integral 1, transfer ``H_s(f)``, ``H_s(0) = 1``). Changing the
PSF to a *target* ``h_t`` means estimating ``h_t * x`` from ``y``. The minimum-mean-square-error linear estimate
is the Wiener-Hunt filter [1]_ applied to ``y`` and followed by ``H_t``::

    K(f) = H_t(f) conj(H_s(f)) / (|H_s(f)|^2 + lambda(f)),     lambda(f) = sigma^2 / S_x(f)

``S_x`` is the power spectral density of the latent ``x``. It is modelled as a power law ``S_x = A f^-beta``
(natural images and skin textures follow one, [2]_), fitted to the observed spectrum through
``S_y = |H_s|^2 S_x + sigma^2``. ``sigma`` is estimated from the image (the median absolute Laplacian, after
Immerkaer [3]_) or supplied. Where no noise is present the floating-point rounding of the working precision
(``u sqrt(log2 N)`` relative, the rms error of an FFT [4]_) is the noise: a noise-free deconvolution is still
regularized, at the level the arithmetic can resolve, never by a magic constant.

Increasing translucency (``h_t`` broader than ``h_s``) makes ``|K| <= 1``: well posed. Decreasing it is
deconvolution: ``K`` stays bounded by ``|H_t| / (2 sqrt(lambda))``, so the output is finite for every input.

Boundaries: the map is padded by half-sample symmetric reflection by the radius that holds ``energy`` of the
designed kernel's absolute value (where its support ends), so the circular FFT never wraps one edge onto the
other. Frequencies use cycles/mm and lengths mm throughout.

Band: the kernel grid keeps only the values above ``u / N`` (unit roundoff over the grid size, which moves
no output by more than half an ulp of the map's mean) and only the rows and columns that hold one; a broader
target's kernel is zero beyond a fraction of the Nyquist frequency, so the multiply touches that band only,
and no subnormal number (which costs x86 CPUs tens of cycles per operation) reaches the inverse FFT.

References
----------
.. [1] B. R. Hunt, "The application of constrained least squares estimation to image restoration by digital
   computer", IEEE Trans. Computers C-22 (1973) 805-812; N. Wiener, *Extrapolation, Interpolation and Smoothing
   of Stationary Time Series*, MIT Press (1949).
.. [2] D. J. Field, "Relations between the statistics of natural images and the response properties of cortical
   cells", J. Opt. Soc. Am. A 4 (1987) 2379-2394.
.. [3] J. Immerkaer, "Fast noise variance estimation", Computer Vision and Image Understanding 64 (1996) 300-302.
.. [4] J. C. Schatzman, "Accuracy of the discrete Fourier transform and the fast Fourier transform",
   SIAM J. Sci. Comput. 17 (1996) 1150-1166.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft as sfft

from labrig.errors import InputError

__all__ = [
    "RadialTransfer",
    "gaussian_transfer",
    "exp_over_r_transfer",
    "burley_transfer",
    "estimate_noise",
    "radial_power_spectrum",
    "PowerLaw",
    "fit_power_law",
    "wiener_kernel",
    "kernel_radius_px",
    "ChannelFilter",
    "change_psf",
    "deconvolve",
    "richardson_lucy",
    "clear_cache",
    "FFT_WORKERS",
]

#: Threads used by every FFT (scipy.fft ``workers``).
FFT_WORKERS = 2


# --------------------------------------------------------------------------------------------------------------
# Radial transfer functions
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RadialTransfer:
    """A radially symmetric, normalized transfer function ``H(f)`` with ``H(0) = 1``.

    Parameters
    ----------
    name : str
        Model name, part of the cache key.
    params : tuple of float
        The parameters that, with ``name``, fully determine ``func`` (the cache key; two transfers with equal
        ``name`` and ``params`` must be the same function).
    func : callable
        ``func(f_per_mm: ndarray) -> ndarray`` of the same shape, real; ``f`` in cycles/mm.
    """

    name: str
    params: tuple[float, ...]
    func: Callable[[np.ndarray], np.ndarray] = field(compare=False, hash=False, repr=False)

    def __call__(self, f_per_mm: np.ndarray) -> np.ndarray:
        f = np.asarray(f_per_mm, dtype=np.float64)
        h = np.asarray(self.func(f), dtype=np.float64)
        if h.shape != f.shape:
            h = np.broadcast_to(h, f.shape).copy()
        if not np.all(np.isfinite(h)):
            raise InputError(f"transfer {self.name}{self.params} returned non-finite values; check its parameters",
                             name="transfer")
        return h

    def __str__(self) -> str:
        return f"{self.name}(" + ", ".join(f"{p:.6g}" for p in self.params) + ")"


def _positive(value: float, name: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"must be a positive finite length in mm, got {value!r}", name=name)
    return v


def gaussian_transfer(sigma_mm: float) -> RadialTransfer:
    """Transfer of a 2-D Gaussian PSF ``exp(-r^2 / 2 s^2) / (2 pi s^2)``.

    Parameters
    ----------
    sigma_mm : float
        Standard deviation per axis, mm.

    Returns
    -------
    RadialTransfer
        ``H(f) = exp(-2 pi^2 s^2 f^2)`` (Fourier transform of a Gaussian, e.g. Bracewell, *The Fourier Transform
        and its Applications*, 3rd ed., table 6.1).
    """
    s = _positive(sigma_mm, "sigma_mm")
    return RadialTransfer("gaussian", (s,), lambda f: np.exp(-2.0 * (math.pi * s * f) ** 2))


def exp_over_r_transfer(ell_mm: float) -> RadialTransfer:
    """Transfer of the 2-D PSF ``exp(-r / l) / (2 pi l r)`` (a single diffusion-like exponential term).

    Parameters
    ----------
    ell_mm : float
        Decay length ``l``, mm.

    Returns
    -------
    RadialTransfer
        ``H(f) = 1 / sqrt(1 + (2 pi l f)^2)``: the zero-order Hankel transform of ``exp(-r/l)/r`` is
        ``1 / sqrt(l^-2 + q^2)`` (Gradshteyn & Ryzhik 6.611.1), ``q = 2 pi f``.
    """
    ell = _positive(ell_mm, "ell_mm")
    return RadialTransfer("exp_over_r", (ell,), lambda f: 1.0 / np.sqrt(1.0 + (2.0 * math.pi * ell * f) ** 2))


def burley_transfer(d_mm: float) -> RadialTransfer:
    """Transfer of the Christensen-Burley normalized diffusion profile with shape length ``d = l / s``.

    ``R(r) = (e^(-r/d) + e^(-r/3d)) / (8 pi d r)`` (Christensen & Burley 2015, eq. 3, normalized): a weight-1/4
    exponential of length ``d`` plus a weight-3/4 one of length ``3d``.

    Parameters
    ----------
    d_mm : float
        Shape length ``d``, mm.

    Returns
    -------
    RadialTransfer
        ``H(f) = 1/4 (1 + (2 pi d f)^2)^-1/2 + 3/4 (1 + (6 pi d f)^2)^-1/2`` (two terms of
        :func:`exp_over_r_transfer`).
    """
    d = _positive(d_mm, "d_mm")
    q = 2.0 * math.pi * d

    def func(f: np.ndarray) -> np.ndarray:
        return 0.25 / np.sqrt(1.0 + (q * f) ** 2) + 0.75 / np.sqrt(1.0 + (3.0 * q * f) ** 2)

    return RadialTransfer("burley", (d,), func)


# --------------------------------------------------------------------------------------------------------------
# Noise and signal spectrum
# --------------------------------------------------------------------------------------------------------------


def _all_finite(a: np.ndarray) -> bool:
    """True if every element is finite, by one reduction (the exact check only if the sum is not finite)."""
    with np.errstate(over="ignore", invalid="ignore"):
        total = float(np.sum(a))  # native precision: an overflow only sends us to the exact check
    return math.isfinite(total) or bool(np.all(np.isfinite(a)))


def _check_map(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2 or min(a.shape) < 4:
        raise InputError(f"expected a 2-D map of at least 4x4 pixels, got shape {a.shape}", name=name)
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise InputError(f"expected a real numeric array, got dtype {a.dtype}", name=name)
    # one reduction instead of a boolean map: a sum is finite iff every term is (barring float64 overflow,
    # which the exact check below then settles)
    if np.issubdtype(a.dtype, np.floating) and not _all_finite(a):
        n = int(np.count_nonzero(~np.isfinite(a)))
        raise InputError(f"{n} pixel(s) are NaN or Inf; mask them (mask=...) or fill them before filtering",
                         name=name)
    return a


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
    y = _check_map(image, "image").astype(np.float64, copy=False)
    step = max(1, int(math.ceil(math.sqrt((y.shape[0] - 2) * (y.shape[1] - 2) / max_samples))))
    c = y[1:-1:step, 1:-1:step]
    sl = [slice(0, -2), slice(1, -1), slice(2, None)]

    def at(i: int, j: int) -> np.ndarray:
        return y[sl[i], sl[j]][::step, ::step]

    lap = (at(0, 0) + at(0, 2) + at(2, 0) + at(2, 2)) - 2.0 * (at(0, 1) + at(1, 0) + at(1, 2) + at(2, 1)) + 4.0 * c
    return float(1.482602218505602 * np.median(np.abs(lap)) / 6.0)


def _freq_radius(shape: tuple[int, int], pixel_mm: float) -> np.ndarray:
    """|f| in cycles/mm on the rfft2 grid of an image of ``shape``: array (shape[0], shape[1] // 2 + 1)."""
    fy = sfft.fftfreq(shape[0], d=pixel_mm)
    fx = sfft.rfftfreq(shape[1], d=pixel_mm)
    return np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)


def radial_power_spectrum(
    image: np.ndarray, pixel_mm: float, *, nbins: int = 40, window: bool = True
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

    Returns
    -------
    f : ndarray, shape (k,)
        Bin centres (mean |f| of the bin), cycles/mm; empty bins dropped.
    power : ndarray, shape (k,)
        Mean of ``|FFT(y - mean)|^2 / (H W)``: white noise of variance ``sigma^2`` gives ``sigma^2``.
    counts : ndarray, shape (k,)
        Number of frequency samples per bin.
    """
    y = _check_map(image, "image").astype(np.float64)
    p = _positive(pixel_mm, "pixel_mm")
    y = y - y.mean()
    if window:
        wy = np.hanning(y.shape[0] + 2)[1:-1]
        wx = np.hanning(y.shape[1] + 2)[1:-1]
        y = y * wy[:, None] * wx[None, :]
        norm = float(np.mean(wy**2) * np.mean(wx**2))
    else:
        norm = 1.0
    spec = np.abs(sfft.rfft2(y, workers=FFT_WORKERS)) ** 2 / (y.size * norm)
    fr = _freq_radius(y.shape, p)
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


# --------------------------------------------------------------------------------------------------------------
# Kernel design
# --------------------------------------------------------------------------------------------------------------


def wiener_kernel(
    f_per_mm: np.ndarray,
    source: RadialTransfer | None,
    target: RadialTransfer | None,
    noise_to_signal: Callable[[np.ndarray], np.ndarray] | np.ndarray | float,
) -> np.ndarray:
    """Kernel that changes the PSF from ``source`` to ``target``, regularized where the source meets the noise.

    Parameters
    ----------
    f_per_mm : ndarray, any shape
        Frequencies, cycles/mm.
    source, target : RadialTransfer or None
        ``None`` is the identity (a delta PSF): ``source=None`` convolves with the target, ``target=None``
        deconvolves.
    noise_to_signal : callable, ndarray or float
        ``lambda(f) = sigma^2 / S_x(f) >= 0``.

    Returns
    -------
    ndarray, same shape as ``f_per_mm``
        ``K = H_t H_s / (H_s^2 + lambda)`` (Wiener-Hunt, Hunt 1973 eq. 19; ``H_s`` real for a symmetric PSF);
        ``K = H_t`` when ``source`` is None. Finite: ``|K| <= |H_t| / (2 sqrt(lambda))``.
    """
    f = np.asarray(f_per_mm, dtype=np.float64)
    ht = np.ones_like(f) if target is None else target(f)
    if source is None:
        return ht
    hs = source(f)
    lam = noise_to_signal(f) if callable(noise_to_signal) else np.broadcast_to(noise_to_signal, f.shape)
    lam = np.asarray(lam, dtype=np.float64)
    if np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise InputError("noise-to-signal ratio must be finite and >= 0", name="noise_to_signal")
    den = hs * hs + lam
    out = np.zeros_like(f)
    np.divide(ht * hs, den, out=out, where=den > 0)
    return out


_CACHE: OrderedDict[tuple, object] = OrderedDict()
_CACHE_BYTES = 0
#: Upper bound of the cache of full-size kernel and frequency grids, bytes (least recently used dropped
#: first). Small entries (1-D kernel tables, radii) are kept apart, up to SMALL_CACHE_ENTRIES, so that large
#: grids never evict them.
CACHE_LIMIT_BYTES = 768 * 2**20
SMALL_CACHE_ENTRIES = 512
_SMALL_BYTES = 4 * 2**20
_SMALL: OrderedDict[tuple, object] = OrderedDict()


def _cache_get(key: tuple):
    for store in (_SMALL, _CACHE):
        if key in store:
            store.move_to_end(key)
            return store[key]
    return None


def _cache_put(key: tuple, value) -> None:
    global _CACHE_BYTES
    size = int(getattr(value, "nbytes", 0))
    if size <= _SMALL_BYTES:
        _SMALL[key] = value
        while len(_SMALL) > SMALL_CACHE_ENTRIES:
            _SMALL.popitem(last=False)
        return
    if size > CACHE_LIMIT_BYTES:
        return
    _CACHE[key] = value
    _CACHE_BYTES += size
    while _CACHE_BYTES > CACHE_LIMIT_BYTES and _CACHE:
        _, old = _CACHE.popitem(last=False)
        _CACHE_BYTES -= int(getattr(old, "nbytes", 0))


def clear_cache() -> None:
    """Empty the kernel and frequency-grid caches."""
    global _CACHE_BYTES
    _CACHE.clear()
    _SMALL.clear()
    _CACHE_BYTES = 0


def _sig(x: float) -> float:
    """Round to 4 significant digits for cache keys (kernels differing below that are the same kernel)."""
    return float(f"{x:.4g}")


def _table(source, target, nsr: PowerLaw | None, noise: float, df: float, f_max: float) -> np.ndarray:
    key = ("table", source, target, nsr, _sig(noise), df, _sig(f_max))
    hit = _cache_get(key)
    if hit is not None:
        return hit  # type: ignore[return-value]
    n = int(math.ceil(f_max / df)) + 2
    f = np.arange(n) * df
    vals = wiener_kernel(f, source, target, _lambda(nsr, noise, f))
    _cache_put(key, vals)
    return vals


def _lambda(nsr: PowerLaw | None, noise: float, f: np.ndarray) -> np.ndarray | float:
    """lambda(f) = sigma^2 / S_x(f), and 0 at f = 0: the mean is measured by all N pixels and H(0) = 1 exactly,
    so it is never regularized (a constant map stays constant)."""
    if nsr is None:
        return 0.0
    lam = noise**2 / nsr(f)
    return np.where(f == 0, 0.0, lam)


def _flush_level(npix: int, dtype) -> float:
    """Kernel values below this are set to exactly 0 on a grid of ``npix`` points.

    Dropping kernel values ``|K| < tau`` changes an output pixel by at most ``(1/N) sum |X(f)| tau <= N tau
    mean|x|`` (``|X(f)| <= sum |x|``), so ``tau = u / N`` (``u`` the unit roundoff) moves it by under half an
    ulp of the map's mean magnitude, below the FFT's own rounding (Schatzman 1996). It also keeps subnormal
    numbers (here a kernel falls to 1e-45) out of the spectra, where they cost x86 CPUs tens of cycles each."""
    return float(np.finfo(dtype).eps) / 2.0 / max(int(npix), 1)


def _kernel_grid(table: np.ndarray, shape: tuple[int, int], pixel_mm: float, df: float, key: tuple,
                 dtype) -> np.ndarray:
    """The kernel on the ``fy >= 0`` half of the rfft2 grid of ``shape``, cropped to its band, cached.

    Linear interpolation of the 1-D table (error <= df^2 |K''| / 8). Values under :func:`_flush_level` are set
    to 0, and the grid is cropped to the rows and columns that hold a nonzero value (the kernel is zero
    beyond them): an array ``(ry, rx)``, ``ry <= ny // 2 + 1``, ``rx <= nx // 2 + 1``. A radial kernel is even
    in ``fy``, so the other rows are mirror images (see :func:`_apply_kernel`): half the memory, and a
    sharp target's kernel (zero beyond some frequency) takes only its band."""
    hit = _cache_get(key)
    if hit is not None:
        return hit  # type: ignore[return-value]
    ny, nx = shape
    tau = _flush_level(ny * nx, dtype)
    big = np.flatnonzero(np.abs(table) >= tau)
    if big.size == 0:
        grid = np.zeros((0, 0), dtype=dtype)
    else:
        # Beyond f_last both table neighbours of every point are below tau, and so is their interpolation.
        f_last = (int(big[-1]) + 1) * df
        ry = min(ny // 2 + 1, int(math.ceil(f_last * ny * pixel_mm)))
        rx = min(nx // 2 + 1, int(math.ceil(f_last * nx * pixel_mm)))
        fy = np.arange(ry) / (ny * pixel_mm)  # |fftfreq| of rows 0 .. ny // 2
        fx = np.arange(rx) / (nx * pixel_mm)  # rfftfreq
        pos = np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)
        pos /= df
        idx = pos.astype(np.intp)
        frac = (pos - idx).astype(dtype)
        del pos
        t = table.astype(dtype)
        step = np.diff(t, append=t[-1:])
        grid = t[idx]
        frac *= step[idx]
        grid += frac
        del frac, idx
        grid[np.abs(grid) < tau] = 0
        rows = np.flatnonzero(np.any(grid != 0, axis=1))
        cols = np.flatnonzero(np.any(grid != 0, axis=0))
        if rows.size == 0:
            grid = np.zeros((0, 0), dtype=dtype)
        else:
            grid = np.ascontiguousarray(grid[: rows[-1] + 1, : cols[-1] + 1])
    _cache_put(key, grid)
    return grid


#: Elements per block of a fused elementwise chain: a block of each operand (256 KiB in float32) stays in the
#: cache from one operation of the chain to the next, so the chain reads and writes memory about once.
_BLOCK = 1 << 16


def _blocks(n_rows: int, n_cols: int) -> list[slice]:
    """Row slices of about ``_BLOCK`` elements each."""
    step = max(1, _BLOCK // max(n_cols, 1))
    return [slice(r, min(r + step, n_rows)) for r in range(0, n_rows, step)]


class _Rows:
    """Runs a per-block function over the row blocks of a plane on ``workers`` threads (numpy releases the
    GIL inside its loops), each thread taking one contiguous run of blocks. Blocks are disjoint, so results
    do not depend on the number of threads."""

    def __init__(self, workers: int | None = None) -> None:
        if workers is None:  # as many as the FFTs use (scipy's convention: -1 = all CPUs, -2 all but one, ...)
            n_cpu = os.cpu_count() or 1
            workers = min(n_cpu, FFT_WORKERS) if FFT_WORKERS > 0 else n_cpu + 1 + FFT_WORKERS
        self.workers = max(1, int(workers))
        self.pool = ThreadPoolExecutor(self.workers) if self.workers > 1 else None

    def run(self, fn: Callable[[slice], Any], n_rows: int, n_cols: int, *, whole: bool = False) -> list[Any]:
        """``[fn(rows) for rows in _blocks(n_rows, n_cols)]``, in that order; ``whole``: one slice per thread
        instead (for reductions, which numpy runs fastest on long runs)."""
        if whole:
            cut = [round(i * n_rows / self.workers) for i in range(self.workers + 1)]
            blocks = [slice(a, b) for a, b in zip(cut[:-1], cut[1:], strict=True) if b > a]
            if self.pool is None or len(blocks) < 2:
                return [fn(rs) for rs in blocks]
            return [f.result() for f in [self.pool.submit(fn, rs) for rs in blocks]]
        blocks = _blocks(n_rows, n_cols)
        if self.pool is None or len(blocks) < 2 * self.workers:
            return [fn(rs) for rs in blocks]
        cut = [round(i * len(blocks) / self.workers) for i in range(self.workers + 1)]
        futures = [self.pool.submit(lambda part: [fn(rs) for rs in part], blocks[a:b])
                   for a, b in zip(cut[:-1], cut[1:], strict=True)]
        return [v for f in futures for v in f.result()]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


def _band_rows(ny: int, ry: int) -> tuple[slice, slice]:
    """Rows of an rfft2 grid of ``ny`` rows that a kernel half of ``ry`` rows reaches: ``[0, ry)`` and the
    mirrored ``[s, ny)``; row ``r >= ny // 2 + 1`` has ``|fy|`` of half-row ``ny - r``."""
    return slice(0, ry), slice(max(ny // 2 + 1, ny - ry + 1), ny)


def _apply_kernel(spec: np.ndarray, khalf: np.ndarray, out: np.ndarray,
                  written: tuple[int, int] | None = None, rows: _Rows | None = None) -> tuple[int, int]:
    """``out = spec * K`` on the rfft2 grid, from the ``fy >= 0`` half of a kernel even in ``fy``, cropped to
    its band (``khalf`` of shape ``(ry, rx)``; zero outside it). ``out`` may be ``spec`` (in place).

    written : (ry, rx), optional
        The band of an earlier call on the same ``out``, outside which ``out`` is known to be zero; None:
        ``out`` holds anything (all of it outside the band is zeroed).
    rows : _Rows, optional
        Threads to split the rows over.

    Returns
    -------
    (ry, rx), the band now written (for the next call's ``written``).
    """
    ny = spec.shape[0]
    ry, rx = khalf.shape
    a, b = _band_rows(ny, ry)
    old = None
    if written is not None and (written[0] > ry or written[1] > rx):
        old = (_band_rows(ny, written[0]), written[1])

    def block(rs: slice) -> None:
        r0, r1 = rs.start, rs.stop
        if written is None:  # the complement of the band, in these rows
            out[r0:r1, rx:] = 0
            s, e = max(r0, a.stop), min(r1, b.start)
            if s < e:
                out[s:e, :rx] = 0
        elif old is not None:  # the earlier band, where the new one does not cover it
            for zone in old[0]:
                s, e = max(r0, zone.start), min(r1, zone.stop)
                if s < e:
                    out[s:e, : old[1]] = 0
        s, e = r0, min(r1, a.stop)
        if s < e:
            np.multiply(spec[s:e, :rx], khalf[s:e], out=out[s:e, :rx])
        s, e = max(r0, b.start), r1
        if s < e:  # row r >= b.start takes half-row ny - r
            np.multiply(spec[s:e, :rx], khalf[ny - s:ny - e:-1] if ny - e > 0 else khalf[ny - s:0:-1],
                        out=out[s:e, :rx])

    if rows is None:
        block(slice(0, ny))
    else:
        rows.run(block, ny, out.shape[1], whole=True)
    return ry, rx


def kernel_radius_px(
    source: RadialTransfer | None,
    target: RadialTransfer | None,
    pixel_mm: float,
    *,
    nsr: PowerLaw | None = None,
    noise: float = 0.0,
    energy: float = 0.999,
    probe: int = 512,
    max_px: int | None = None,
) -> int:
    """Radius (pixels) holding ``energy`` of the absolute value of the designed spatial kernel.

    The kernel is sampled on a probe grid of ``probe x probe`` points at pitch ``q = m * pixel_mm``,
    ``m = 1, 4, 16, ...`` (coarser until the radius is inside a third of the probe), transformed back to
    space, and ``|k|`` summed over rings. Coarse probes smooth the kernel by a Gaussian of width ``q`` first,
    so they measure its tail (to about ``q``) rather than the ringing of its unresolved core.

    max_px : int, optional
        Stop once the radius is known to exceed this (the caller switches to an exact mirror frame).

    Returns
    -------
    int
        ``r >= 1``; ``0`` if the kernel is the identity; at most ``max_px`` where given.
    """
    if source == target:
        return 0
    key = ("radius", source, target, nsr, _sig(noise), pixel_mm, energy, probe, max_px)
    hit = _cache_get(key)
    if hit is not None:
        return int(hit)  # type: ignore[call-overload]
    yy, xx = np.indices((probe, probe))
    rr = np.rint(np.hypot(yy - probe // 2, xx - probe // 2)).astype(np.int64).ravel()
    r_mm = 0.0
    for m in (1, 4, 16, 64, 256):
        q = pixel_mm * m
        fr = _freq_radius((probe, probe), q)
        kf = wiener_kernel(fr, source, target, _lambda(nsr, noise, fr))
        if m > 1:
            # On a coarse probe the kernel's sharp core would ring (Gibbs) across the whole probe and fake a
            # tail: smooth it by a Gaussian of one probe pixel, which moves its tail radius by about q only.
            kf = kf * np.exp(-2.0 * (math.pi * q * fr) ** 2)
        k = sfft.irfft2(kf, s=(probe, probe), workers=FFT_WORKERS)
        ring = np.bincount(rr, weights=np.abs(sfft.fftshift(k)).ravel())
        cum = np.cumsum(ring) / ring.sum()
        r = int(np.searchsorted(cum, energy)) + 1
        r_mm = r * q
        if r < probe // 3 or (max_px is not None and r_mm / pixel_mm >= max_px):
            break
    out = max(1, int(math.ceil(r_mm / pixel_mm)))
    if max_px is not None:
        out = min(out, int(max_px))
    _cache_put(key, np.int64(out))
    return out


# --------------------------------------------------------------------------------------------------------------
# Filtering one map into several channels with one forward FFT
# --------------------------------------------------------------------------------------------------------------


@dataclass
class ChannelFilter:
    """What :func:`change_psf` did for one output channel.

    Attributes
    ----------
    skipped : bool
        The kernel was the identity (source == target) and the map was copied.
    noise : float
        Noise standard deviation used (map units): supplied, or estimated, plus the rounding floor.
    signal : PowerLaw or None
        Fitted latent-signal spectrum (None when no deconvolution was involved).
    radius_px : int
        Support radius of the kernel (pixels), the reflection padding used.
    """

    skipped: bool
    noise: float
    signal: PowerLaw | None
    radius_px: int


def _bbox(mask: np.ndarray | None, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    if mask is None:
        return 0, shape[0], 0, shape[1]
    m = np.asarray(mask, dtype=bool)
    if m.shape != shape:
        raise InputError(f"mask shape {m.shape} differs from the image's {shape}", name="mask")
    rows = np.flatnonzero(m.any(axis=1))
    cols = np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        raise InputError("mask selects no pixel; give a mask with the skin region set True", name="mask")
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _axis_plan(n: int, lo: int, hi: int, r: int) -> tuple[int, int, int, bool]:
    """Frame along one axis for the box [lo, hi) of an axis of length n and kernel radius r.

    Returns (start, stop, offset, mirror): the frame covers image indices [start, stop) plus reflections; the
    box begins ``offset`` samples into the frame. ``mirror``: the frame is exactly [x, flip(x)] (length 2n), the
    period of the symmetric extension, so circular convolution on it equals convolution of the infinite mirror
    extension with the whole (untruncated) kernel: used when padding would reach that size anyway.
    """
    if (hi - lo) + 2 * r >= 2 * n:
        return 0, n, lo, True
    return lo - r, hi + r, r, False


def _reflect_fill(f: np.ndarray, axis: int, lo: int, hi: int) -> None:
    """Fill ``f`` outside ``[lo, hi)`` along ``axis`` by half-sample symmetric reflection of what lies inside,
    in place (as ``np.pad(..., mode="symmetric")``, reflecting again where a pad is longer than the data)."""
    n = f.shape[axis]

    def sl(s: slice) -> tuple[slice, ...]:
        return (slice(None), s) if axis == 1 else (s,)

    # Each side reflects only itself and the data, so every mirror axis lies a multiple of the data's length
    # from its edge (an axis of the periodic symmetric extension).
    lo0, hi0 = lo, hi
    while lo > 0:
        k = min(lo, hi0 - lo)
        f[sl(slice(lo - k, lo))] = f[sl(slice(lo + k - 1, lo - 1, -1))]
        lo -= k
    while hi < n:
        k = min(n - hi, hi - lo0)
        f[sl(slice(hi, hi + k))] = f[sl(slice(hi - 1, hi - 1 - k if hi - 1 - k >= 0 else None, -1))]
        hi += k


def _frame(x: np.ndarray, box: tuple[int, int, int, int], r: int, scratch: list[np.ndarray] | None = None,
           rows: _Rows | None = None) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """The map's FFT frame around ``box`` (see :func:`_axis_plan`): returns frame, (oy, ox) box offsets, and
    the fast FFT shape (the frame is already that shape).

    scratch : list holding at most one 1-D array, optional
        A buffer kept between calls (of one caller): the frame is written into its first ``ny * nx`` elements
        (C order) instead of a new array, so consecutive maps do not fault in fresh pages; it is replaced by a
        larger one (or one of ``x``'s dtype) where needed."""
    y0, y1, x0, x1 = box
    h, w = x.shape
    plans = [_axis_plan(h, y0, y1, r), _axis_plan(w, x0, x1, r)]
    shape = []
    for (a0, a1, _, mirror), n in zip(plans, (h, w), strict=True):
        shape.append(2 * n if mirror else sfft.next_fast_len(a1 - a0, real=True))
    sub_slices = []
    pads = []
    for (a0, _a1, _, mirror), n, size in zip(plans, (h, w), shape, strict=True):
        if mirror:
            sub_slices.append(slice(0, n))
            pads.append((0, n))
        else:
            stop = a0 + size  # reflect into the fast-length excess too: no zero band meets the kernel
            c0, c1 = max(0, a0), min(n, stop)
            sub_slices.append(slice(c0, c1))
            pads.append((c0 - a0, stop - c1))
    sub = x[sub_slices[0], sub_slices[1]]
    if any(p for pair in pads for p in pair):
        ny, nx = shape
        if scratch is None:
            f = np.empty((ny, nx), dtype=x.dtype)
        else:
            if not scratch or scratch[0].dtype != x.dtype or scratch[0].size < ny * nx:
                scratch[:] = [np.empty(ny * nx, dtype=x.dtype)]
            f = scratch[0][: ny * nx].reshape(ny, nx)
        (py, _), (px, _) = pads
        sh, sw = sub.shape
        inner = f[py:py + sh]

        def fill_rows(rs: slice) -> None:  # the data, then its rows' reflections
            inner[rs, px:px + sw] = sub[rs]
            _reflect_fill(inner[rs], 1, px, px + sw)

        def fill_columns(cs: slice) -> None:  # then whole columns' reflections
            _reflect_fill(f[:, cs], 0, py, py + sh)

        if rows is None:
            fill_rows(slice(0, sh))
            fill_columns(slice(0, nx))
        else:
            rows.run(fill_rows, sh, nx, whole=True)
            rows.run(fill_columns, nx, ny, whole=True)
        sub = f
    return sub, (plans[0][2], plans[1][2]), (shape[0], shape[1])


class _PSFChange:
    """One map's PSF change into several channels: everything :func:`change_psf` does before the inverse FFTs
    (noise, signal spectrum, kernel radii, the padded frame's one forward FFT), and :meth:`channel` for each
    output channel. Internal: lets :mod:`labrig.analysis.translucency` take each channel's result where it
    lies, without the (C, H, W) copy.

    ``x`` is a finite 2-D map in the working precision ``wdt`` (the caller checked it); ``box`` its
    processed region (:func:`_bbox`).
    """

    def __init__(self, x: np.ndarray, sources: Sequence[RadialTransfer | None],
                 targets: Sequence[RadialTransfer | None], p: float, *, noise: float | None,
                 box: tuple[int, int, int, int], energy: float, wdt: np.dtype, name: str,
                 scratch: list[np.ndarray] | None = None, rows: _Rows | None = None) -> None:
        self.x, self.box, self.wdt, self.name, self.p, self.rows = x, box, wdt, name, p, rows
        self.sources, self.targets = list(sources), list(targets)
        nchan = len(sources)
        self.active = [k for k in range(nchan) if sources[k] != targets[k]]
        self.spec: np.ndarray | None = None
        if not self.active:
            self.info = [ChannelFilter(True, 0.0, None, 0) for _ in range(nchan)]
            return
        y0, y1, x0, x1 = box
        core = x[y0:y1, x0:x1]
        sample = core[:: max(1, core.shape[0] // 512), :: max(1, core.shape[1] // 512)].astype(np.float64)
        rms = float(np.sqrt(np.mean(np.square(sample))))
        spread = float(np.std(sample))
        # Noise floor: FFT rounding (relative to the rms), plus the wrap-around the padding leaves: at most
        # (1 - energy) of the kernel's weight reaches a pixel from beyond the padding radius, and the mirror
        # images there differ from the true surroundings by about the map's spread (a constant map is
        # reflected exactly).
        floor = math.hypot(rounding_noise(rms, core.size, wdt), (1.0 - energy) * spread)
        if noise is None:
            sigma = estimate_noise(core) if min(core.shape) >= 4 else 0.0
        else:
            sigma = float(noise)
            if not math.isfinite(sigma) or sigma < 0:
                raise InputError(f"noise must be a finite standard deviation >= 0, got {noise!r}", name="noise")
        sig_tot = math.hypot(sigma, floor)
        self.sig_tot = sig_tot

        # Signal spectrum, only where a channel deconvolves. Estimated on the unpadded core.
        spectrum = None
        if any(sources[k] is not None for k in self.active):
            sub = core
            # A strided map (<= 250 k samples) has the same spectrum shape at pitch stride * p up to its
            # Nyquist frequency; the maps deconvolved here are source-blurred, so aliasing is negligible.
            stride = max(1, int(math.ceil(math.sqrt(core.size / 250_000))))
            if stride > 1:
                sub = core[::stride, ::stride]
            spectrum = radial_power_spectrum(sub, p * stride, nbins=40)

        self.signals: list[PowerLaw | None] = []
        radii: list[int] = []
        for k in range(nchan):
            if k not in self.active:
                self.signals.append(None)
                radii.append(0)
                continue
            sig_model = None
            src_k = sources[k]
            if src_k is not None and spectrum is not None:
                f, pw, cnt = spectrum
                sig_model = fit_power_law(f, pw, cnt, src_k(f), sig_tot)
            self.signals.append(sig_model)
            radii.append(kernel_radius_px(sources[k], targets[k], p, nsr=sig_model, noise=sig_tot, energy=energy,
                                          max_px=max(x.shape)))
        self.r = max(radii)
        self.info = [ChannelFilter(True, sig_tot, None, 0) if k not in self.active
                     else ChannelFilter(False, sig_tot, self.signals[k], self.r) for k in range(nchan)]

        padded, self.offset, self.shape = _frame(x, box, self.r, scratch, rows)
        self.spec = sfft.rfft2(padded, workers=FFT_WORKERS)
        del padded
        self.df = 1.0 / (32.0 * max(self.shape) * p)  # table spacing: 1/32 of the grid's
        self.f_max = math.hypot(0.5 / p, 0.5 / p)
        self._buf: np.ndarray | None = None
        self._written: tuple[int, int] | None = None
        self._left = len(self.active)

    def kernel(self, k: int) -> np.ndarray:
        """Channel ``k``'s kernel grid (see :func:`_kernel_grid`), from the cache or designed now."""
        gkey = ("grid", self.sources[k], self.targets[k], self.signals[k], _sig(self.sig_tot), self.df,
                self.shape, self.wdt.str)
        kgrid = _cache_get(gkey)
        if kgrid is None:
            tab = _table(self.sources[k], self.targets[k], self.signals[k], self.sig_tot, self.df, self.f_max)
            kgrid = _kernel_grid(tab, self.shape, self.p, self.df, gkey, self.wdt)
        return kgrid  # type: ignore[return-value]

    def channel(self, k: int, *, check: bool = True) -> np.ndarray:
        """Channel ``k`` on the box: a (y1 - y0, x1 - x0) view of its inverse FFT, or ``x`` itself (the whole
        map) for a skipped channel. Each active channel may be asked for once; the spectrum is released after
        the last. ``check=False``: the caller checks a result that every non-finite value here reaches."""
        if k not in self.active:
            return self.x
        if self.spec is None:
            raise RuntimeError("channel() called again after the last active channel")
        kgrid = self.kernel(k)
        self._left -= 1
        if self._left == 0:
            # The last channel multiplies the spectrum in place (no second spectrum-sized buffer) and lets the
            # inverse FFT work in it.
            buf, self.spec, self._buf = self.spec, None, None
            _apply_kernel(buf, kgrid, buf, rows=self.rows)
            full = sfft.irfft2(buf, s=self.shape, workers=FFT_WORKERS, overwrite_x=True)
        else:
            if self._buf is None:
                self._buf = np.zeros(self.spec.shape, self.spec.dtype)  # calloc: pages outside the kernels' band are never touched
                self._written = (0, 0)
            buf = self._buf
            self._written = _apply_kernel(self.spec, kgrid, buf, self._written, self.rows)
            full = sfft.irfft2(buf, s=self.shape, workers=FFT_WORKERS)  # buf kept: zero outside the band
        del buf
        y0, y1, x0, x1 = self.box
        oy, ox = self.offset
        res = full[oy:oy + (y1 - y0), ox:ox + (x1 - x0)]
        if check and not _all_finite(res):
            raise InputError(f"channel {k} produced non-finite values; the map's range exceeds {self.wdt}",
                             name=self.name)
        return res



def change_psf(
    image: np.ndarray,
    sources: Sequence[RadialTransfer | None],
    targets: Sequence[RadialTransfer | None],
    pixel_mm: float,
    *,
    noise: float | None = None,
    mask: np.ndarray | None = None,
    energy: float = 0.999,
    dtype: type | np.dtype | None = None,
    name: str = "image",
) -> tuple[np.ndarray, list[ChannelFilter]]:
    """Filter one 2-D map into ``len(sources)`` channels, each from its source PSF to its target PSF.

    The map is padded once (by the largest kernel radius), transformed once (``rfft2``), multiplied by each
    channel's kernel and transformed back: one forward FFT shared by all channels. A channel whose source equals
    its target is copied, not filtered.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        The map (linear intensity for physical blurring).
    sources, targets : sequence of RadialTransfer or None, length C
        Per output channel; ``None`` is a delta PSF.
    pixel_mm : float
        Pixel pitch, mm.
    noise : float or None
        Noise standard deviation of ``image`` (its units); ``None`` estimates it (:func:`estimate_noise`);
        0 means noise-free (only the rounding floor regularizes).
    mask : ndarray of bool, shape (H, W), optional
        Region of interest; only its bounding box (plus the kernel radius of real context) is processed and the
        rest of the output is a copy of the input.
    energy : float
        Fraction of the kernel's absolute sum kept inside the padding radius.
    dtype : float32 or float64, optional
        Working precision; default float32 for float32 input, else float64.
    name : str
        Name of the input used in error messages.

    Returns
    -------
    out : ndarray, shape (C, H, W), dtype ``dtype``
    info : list of ChannelFilter, length C
    """
    x = _check_map(image, name)
    if len(sources) != len(targets) or len(sources) == 0:
        raise InputError("need one source and one target per channel (equal, non-empty lists)", name="sources")
    p = _positive(pixel_mm, "pixel_mm")
    if not 0.5 < energy < 1.0:
        raise InputError(f"energy must lie in (0.5, 1), got {energy}", name="energy")
    wdt = np.dtype(dtype) if dtype is not None else (np.dtype(np.float32) if x.dtype == np.float32
                                                    else np.dtype(np.float64))
    if wdt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise InputError(f"working precision must be float32 or float64, got {wdt}", name="dtype")
    x = x.astype(wdt, copy=False)
    filtering = any(s != t for s, t in zip(sources, targets, strict=True))
    box = _bbox(mask, x.shape) if filtering else (0, x.shape[0], 0, x.shape[1])
    job = _PSFChange(x, sources, targets, p, noise=noise, box=box, energy=energy, wdt=wdt, name=name)
    y0, y1, x0, x1 = job.box
    out = np.empty((len(sources),) + x.shape, dtype=wdt)
    for k in range(len(sources)):
        res = job.channel(k)
        if res is x:
            out[k] = x
            continue
        if (y1 - y0, x1 - x0) != x.shape:
            out[k] = x
        out[k, y0:y1, x0:x1] = res
        del res
    return out, job.info


def deconvolve(
    image: np.ndarray,
    source: RadialTransfer,
    pixel_mm: float,
    *,
    noise: float | None = None,
    mask: np.ndarray | None = None,
    energy: float = 0.999,
    dtype: type | np.dtype | None = None,
) -> np.ndarray:
    """Wiener-Hunt deconvolution of a 2-D map by a known radial PSF, edges padded by reflection.

    Parameters
    ----------
    image : ndarray, shape (H, W)
    source : RadialTransfer
        The PSF the map was blurred with.
    pixel_mm : float
    noise : float or None
        Noise standard deviation; None estimates it from the map.
    mask, energy, dtype
        As in :func:`change_psf`.

    Returns
    -------
    ndarray, shape (H, W)
        The estimate of the latent map (no clipping; finite).

    Examples
    --------
    >>> import numpy as np
    >>> from labrig.analysis.deconvolution import deconvolve, gaussian_transfer, change_psf
    >>> x = np.random.default_rng(0).random((64, 64))
    >>> y = change_psf(x, [None], [gaussian_transfer(0.1)], 0.05, noise=0.0)[0][0]
    >>> xr = deconvolve(y, gaussian_transfer(0.1), 0.05, noise=0.0)
    >>> bool(np.all(np.isfinite(xr)))
    True
    """
    out, _ = change_psf(image, [source], [None], pixel_mm, noise=noise, mask=mask, energy=energy, dtype=dtype)
    return out[0]


def richardson_lucy(
    image: np.ndarray,
    source: RadialTransfer,
    pixel_mm: float,
    *,
    noise: float | None = None,
    max_iter: int = 200,
    energy: float = 0.999,
) -> tuple[np.ndarray, int]:
    """Richardson-Lucy deconvolution of a non-negative map, stopped by the discrepancy principle.

    Iterates ``x <- x * (h^T * (y / (h * x)))`` (Richardson 1972, JOSA 62:55, eq. 14; Lucy 1974, AJ 79:745) and
    stops at the first iterate whose residual ``||y - h * x||^2 / N`` falls to the noise variance ``sigma^2``
    (Morozov's discrepancy principle), which is the early stop that keeps noise from being fitted.

    Parameters
    ----------
    image : ndarray, shape (H, W), values >= 0
    source : RadialTransfer
    pixel_mm : float
    noise : float or None
        Noise standard deviation; None estimates it.
    max_iter : int

    Returns
    -------
    estimate : ndarray, shape (H, W), float64
    iterations : int
    """
    y = _check_map(image, "image").astype(np.float64)
    if np.any(y < 0):
        raise InputError("Richardson-Lucy needs non-negative data; use deconvolve() for signed maps", name="image")
    p = _positive(pixel_mm, "pixel_mm")
    sigma = estimate_noise(y) if noise is None else float(noise)
    h, w = y.shape
    # The exact mirror frame [y, flip(y)] on both axes: circular blur on it is the blur of the infinite mirror
    # extension, so the multiplicative updates meet no artificial edge.
    frame = np.block([[y, y[:, ::-1]], [y[::-1], y[::-1, ::-1]]])
    hgrid = source(_freq_radius(frame.shape, p))

    def blur(a: np.ndarray) -> np.ndarray:
        return sfft.irfft2(sfft.rfft2(a, workers=FFT_WORKERS) * hgrid, s=frame.shape, workers=FFT_WORKERS)

    tiny = np.finfo(np.float64).tiny
    x = np.full_like(frame, max(float(y.mean()), tiny))
    it = 0
    for it in range(1, max_iter + 1):
        hx = blur(x)
        resid = float(np.mean((y - hx[:h, :w]) ** 2))
        if resid <= sigma**2:
            it -= 1
            break
        x = x * blur(frame / np.maximum(hx, tiny))  # symmetric PSF: h^T = h
    if not np.all(np.isfinite(x)):
        raise InputError("Richardson-Lucy diverged; use deconvolve() (Wiener-Hunt)", name="image")
    return x[:h, :w], it
