"""Radial transfer functions and the kernels designed from them: the Wiener-Hunt kernel that changes a PSF,
its radius, and its band-limited grid on an FFT frame.

The module stays whole (~700 lines): the kernel's formula (:func:`change_gain`), the noise it is regularized by
(:class:`NoiseSpectrum`), its table, band, grid, radii and cache are one definition that the FFT engine
(:mod:`labrig.analysis.deconvolution`) and the app's edit cache (:mod:`labrig.analysis.edit_cache`) both evaluate;
split, the two would have to agree across files on every cut and rounding.

Forward model (one colour channel, one component map)::

    y = h_s * x + n,            n white, variance sigma^2 per pixel

with ``h_s`` the *source* PSF (normalized, plane integral 1, transfer ``H_s(f)``, ``H_s(0) = 1``). Changing the
PSF to a *target* ``h_t`` applies the change ``r = H_t / H_s``. A blur (``r <= 1``) is bounded and applied exactly.
Sharpening (``r > 1``) amplifies the noise too, so the change is applied to the share of the observed content that
is signal, by the Wiener-Hunt gain [1]_ ``w = |H_s|^2 / (|H_s|^2 + lambda) = S / (S + N)``::

    K(f) = 1 + (r(f) - 1) w(f) = (H_t H_s + lambda) / (H_s^2 + lambda),     lambda(f) = sigma^2 / S_x(f)

with the noise ``sigma`` (or a spectrum ``N(f)``) and the signal spectrum ``S_x`` of :mod:`labrig.analysis.spectra`:
where the noise dominates ``K`` tends to the identity, never below it, and ``K - 1 <= |H_t| / (2 sqrt(lambda))``,
so the output is finite for every input. (The minimum-mean-square-error estimate of the target image,
``H_t H_s / (H_s^2 + lambda)``, tends to 0 there instead: it removes content where a sharpening was asked.)

Band: a kernel grid keeps only the values above ``u / N`` (unit roundoff over the grid size, which moves no
output by more than half an ulp of the map's mean) and only the rows and columns that hold one; a broader
target's kernel is zero beyond a fraction of the Nyquist frequency, so the multiply touches that band only,
and no subnormal number (which costs x86 CPUs tens of cycles per operation) reaches the inverse FFT.
Frequencies use cycles/mm and lengths mm throughout. Tables, radii and grids are cached
(:data:`KERNEL_CACHE`): a kernel is designed once per source, target, noise and frame.

References
----------
.. [1] B. R. Hunt, "The application of constrained least squares estimation to image restoration by digital
   computer", IEEE Trans. Computers C-22 (1973) 805-812; N. Wiener, *Extrapolation, Interpolation and Smoothing
   of Stationary Time Series*, MIT Press (1949).
"""

from __future__ import annotations

import functools
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.fft as sfft

from labrig.analysis.maps import positive_length
from labrig.analysis.spectra import DEFAULT_FFT_WORKERS, PowerLaw, frequency_radius
from labrig.errors import InputError

__all__ = [
    "RadialTransfer",
    "gaussian_transfer",
    "exp_over_r_transfer",
    "burley_transfer",
    "wiener_kernel",
    "change_gain",
    "wiener_lambda",
    "KernelCache",
    "KERNEL_CACHE",
    "clear_cache",
    "round_key",
    "kernel_table",
    "flush_level",
    "kernel_grid",
    "kernel_radius_px",
    "pad_radius_px",
    "PAD_NOISE_FRACTION",
    "PAD_FLOOR_PX",
    "NoiseSpectrum",
    "noise_sigma",
    "noise_key",
]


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
    s = positive_length(sigma_mm, "sigma_mm")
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
    ell = positive_length(ell_mm, "ell_mm")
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
    d = positive_length(d_mm, "d_mm")
    q = 2.0 * math.pi * d

    def func(f: np.ndarray) -> np.ndarray:
        return 0.25 / np.sqrt(1.0 + (q * f) ** 2) + 0.75 / np.sqrt(1.0 + (3.0 * q * f) ** 2)

    return RadialTransfer("burley", (d,), func)


# --------------------------------------------------------------------------------------------------------------
# Noise that is not white
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NoiseSpectrum:
    """A map's noise power per radial frequency, where it is not white (a JPEG's, :mod:`labrig.analysis.photo_noise`),
    and the share of the map's content that can carry signal.

    ``f`` (cycles/mm, increasing) and ``power`` (map units^2, per-pixel normalized as
    :func:`~labrig.analysis.spectra.radial_power_spectrum`: white noise of variance s^2 has power s^2) tabulate
    ``N(f)``, linearly interpolated and held constant beyond the ends. ``share``, optional, in [0, 1] on the same
    frequencies: where it is below 1 that part of the map holds no signal (a 4:2:0 JPEG's chroma above a quarter cycle
    per pixel), and the kernel gives it no amplification (:func:`wiener_kernel`). Hashable: a cache key."""

    f: tuple[float, ...]
    power: tuple[float, ...]
    share: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        f = np.asarray(self.f, dtype=np.float64)
        pw = np.asarray(self.power, dtype=np.float64)
        if f.ndim != 1 or f.size < 2 or pw.shape != f.shape or np.any(np.diff(f) <= 0):
            raise InputError("a noise spectrum needs >= 2 increasing frequencies and one power each", name="noise")
        if not (np.all(np.isfinite(pw)) and np.all(pw >= 0)):
            raise InputError("noise power must be finite and >= 0", name="noise")
        if self.share is not None:
            sh = np.asarray(self.share, dtype=np.float64)
            if sh.shape != f.shape or not np.all((sh >= 0) & (sh <= 1)):
                raise InputError("the signal share must lie in [0, 1], one per frequency", name="noise")

    def __call__(self, f_per_mm: np.ndarray) -> np.ndarray:
        """``N(f)``, map units^2."""
        return np.interp(np.asarray(f_per_mm, dtype=np.float64), self.f, self.power)

    def signal_share(self, f_per_mm: np.ndarray) -> np.ndarray | None:
        return None if self.share is None else np.interp(np.asarray(f_per_mm, dtype=np.float64), self.f, self.share)

    @functools.cached_property
    def sigma(self) -> float:
        """The standard deviation of the noise per pixel: sqrt of its power averaged over the plane of frequencies
        up to the axes' Nyquist (``2 pi f df`` weights on the table, the square's corners at the last value)."""
        f = np.asarray(self.f)
        fn = f[-1] / math.sqrt(2.0) if f[-1] > 0 else 1.0  # the table reaches the corner hypot(fn, fn)
        grid = np.linspace(0.0, fn, 257)
        fr = np.hypot(grid[:, None], grid[None, :])
        return float(math.sqrt(float(np.mean(self(fr)))))

    def aliased(self, f_per_mm: np.ndarray, stride: int, pixel_mm: float, n_angles: int = 16) -> np.ndarray:
        """The noise power of the map sampled every ``stride`` pixels (pitch ``stride * pixel_mm``), at its radial
        frequencies ``f_per_mm`` (up to its Nyquist ``1 / (2 stride pixel_mm)``): decimation folds the ``stride^2``
        frequencies ``g + (i, j) / (stride pixel_mm)`` of the full band (``|f_x|, |f_y| <= 1 / (2 pixel_mm)``, taken
        modulo ``1 / pixel_mm``) onto each ``g`` (Oppenheim & Schafer, *Discrete-Time Signal Processing*, 3rd ed.,
        eq. 4.76, per axis), and in the per-pixel normalization here their power is averaged (white noise stays
        white). Averaged over ``n_angles`` directions of ``g`` per radius, as a radial spectrum's ring is.
        ``stride = 1``: ``N(f)`` itself."""
        f = np.asarray(f_per_mm, dtype=np.float64)
        s = int(stride)
        if s < 1:
            raise InputError(f"a stride must be an integer >= 1, got {stride!r}", name="stride")
        if s == 1:
            return self(f)
        period = 1.0 / float(pixel_mm)  # the full band's period per axis
        theta = (np.arange(n_angles) + 0.5) * (0.5 * math.pi / n_angles)  # a quadrant: N is even on both axes
        shift = np.arange(s) * (period / s)
        gy = (f[..., None] * np.sin(theta))[..., :, None, None] + shift[:, None]
        gx = (f[..., None] * np.cos(theta))[..., :, None, None] + shift[None, :]
        gy = (gy + period / 2) % period - period / 2
        gx = (gx + period / 2) % period - period / 2
        return np.mean(self(np.hypot(gy, gx)), axis=(-3, -2, -1))

    def plus_white(self, sigma: float) -> NoiseSpectrum:
        """This spectrum with white noise of standard deviation ``sigma`` added."""
        return NoiseSpectrum(self.f, tuple(float(p) + float(sigma) ** 2 for p in self.power), self.share)


def noise_sigma(noise: float | NoiseSpectrum) -> float:
    """A noise's standard deviation per pixel (:attr:`NoiseSpectrum.sigma` for a spectrum)."""
    return noise.sigma if isinstance(noise, NoiseSpectrum) else float(noise)


def noise_key(noise: float | NoiseSpectrum) -> float | NoiseSpectrum:
    """The cache key of a noise: a white one rounded as :func:`round_key`, a spectrum itself."""
    return noise if isinstance(noise, NoiseSpectrum) else round_key(float(noise))


# --------------------------------------------------------------------------------------------------------------
# Kernel design
# --------------------------------------------------------------------------------------------------------------


def wiener_kernel(
    f_per_mm: np.ndarray,
    source: RadialTransfer | None,
    target: RadialTransfer | None,
    noise_to_signal: Callable[[np.ndarray], np.ndarray] | np.ndarray | float,
    signal_share: np.ndarray | None = None,
    *,
    h_source: np.ndarray | None = None,
) -> np.ndarray:
    """Kernel that changes the PSF from ``source`` to ``target``, regularized where the source meets the noise.

    The change is the ratio ``r = H_t / H_s``. Where ``r <= 1`` (a blur) it is bounded and needs no signal
    estimate: ``K = r`` exactly. Where ``r > 1`` (sharpening) the change is delivered in the share of the observed
    content that is signal, ``w = H_s^2 / (H_s^2 + lambda) = S / (S + N)`` (``S = |H_s|^2 S_x`` the signal's power in
    the observed map, ``N`` the noise's), and the rest is left as it is::

        K = 1 + (r - 1) w = (H_t H_s + lambda) / (H_s^2 + lambda)

    the Wiener-Hunt gain (Hunt 1973 eq. 19) applied to the change ``(r - 1) y`` rather than to the target image, so
    that where the noise dominates the kernel tends to the identity (the input kept), not to 0 (content removed).

    Parameters
    ----------
    f_per_mm : ndarray, any shape
        Frequencies, cycles/mm.
    source, target : RadialTransfer or None
        ``None`` is the identity (a delta PSF): ``source=None`` convolves with the target, ``target=None``
        deconvolves.
    noise_to_signal : callable, ndarray or float
        ``lambda(f) = N(f) / S_x(f) >= 0``.
    signal_share : ndarray, same shape, optional
        ``s(f)`` in [0, 1], the share of the map's content that holds signal (:class:`NoiseSpectrum`); the rest has
        none and gets ``min(1, r)``: the change where it attenuates, the identity where it would amplify (with no
        signal there is nothing to restore), so ``K = s K + (1 - s) min(1, r)``.
    h_source : ndarray, optional
        ``source(f_per_mm)`` already made (:func:`kernel_table` evaluates it once for the kernel and its band).

    Returns
    -------
    ndarray, same shape as ``f_per_mm``
        ``K = H_t`` when ``source`` is None. ``min(1, r) <= K <= max(1, r)``, and where ``r > 1``,
        ``K - 1 <= H_t H_s / (H_s^2 + lambda) <= H_t / (2 sqrt(lambda))``: finite for ``lambda > 0``, and at most
        ``g`` for a target capped at ``g H_s`` (:func:`labrig.analysis.skin_edit.capped_targets`).
    """
    f = np.asarray(f_per_mm, dtype=np.float64)
    ht = np.ones_like(f) if target is None else target(f)
    if source is None:
        return ht
    hs = source(f) if h_source is None else h_source
    lam = noise_to_signal(f) if callable(noise_to_signal) else np.broadcast_to(noise_to_signal, f.shape)
    lam = np.asarray(lam, dtype=np.float64)
    if np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise InputError("noise-to-signal ratio must be finite and >= 0", name="noise_to_signal")
    return change_gain(ht, hs, lam, None if signal_share is None else np.asarray(signal_share, dtype=np.float64), f)


def change_gain(ht: np.ndarray, hs: np.ndarray, lam: np.ndarray, share: np.ndarray | None = None,
                f: np.ndarray | None = None) -> np.ndarray:
    """:func:`wiener_kernel`'s values from the transfers ``ht``, ``hs`` and ``lambda`` on one grid of frequencies
    ``f`` (the one formula the engine and :mod:`labrig.analysis.edit_cache`'s replica evaluate).

    Where both transfers have underflowed to 0 the change is not known there (``r`` may tend to 0, to 1 or beyond):
    given ``f``, the kernel keeps its value at the highest frequency where one of them is not 0 (0 for a blur whose
    ``H_t`` underflowed first, 1 for sharpening, whose ``w`` fell to 0 with ``H_s``); else 0 there."""
    sharpen = np.abs(ht) > np.abs(hs)
    # the exact change where it does not amplify (|r| <= 1: no overflow)
    r = np.zeros_like(hs)
    np.divide(ht, hs, out=r, where=~sharpen & (hs != 0))
    # sharpening: 1 + (r - 1) S/(S + N) = (H_t H_s + lambda) / (H_s^2 + lambda) (the identity where hs = lambda = 0)
    den = hs * hs + lam
    out = np.where(sharpen, np.divide(ht * hs + lam, den, out=np.ones_like(hs), where=sharpen & (den > 0)), r)
    if share is not None:
        # no signal: the change where it attenuates, the identity where it would amplify
        out = share * out + (1.0 - share) * np.where(sharpen, 1.0, r)
    both0 = (ht == 0) & (hs == 0)
    if f is not None and np.any(both0) and not np.all(both0):
        seen = np.flatnonzero(~both0.ravel())
        out = np.where(both0, out.ravel()[seen[np.argmax(np.ravel(f)[seen])]], out)
    return out


#: Upper bound of the cache of full-size kernel and frequency grids, bytes (least recently used dropped
#: first). Small entries (1-D kernel tables, radii) are kept apart, up to SMALL_CACHE_ENTRIES, so that large
#: grids never evict them.
CACHE_LIMIT_BYTES = 768 * 2**20
SMALL_CACHE_ENTRIES = 512
_SMALL_BYTES = 4 * 2**20


class KernelCache:
    """Least-recently-used cache of kernel tables, radii and grids, keyed by tuples that name what they hold.

    ``small`` holds entries of at most 4 MiB (up to :data:`SMALL_CACHE_ENTRIES`), ``large`` the others (up to
    :data:`CACHE_LIMIT_BYTES` in all; a larger entry is not kept).
    """

    def __init__(self) -> None:
        self.large: OrderedDict[tuple, object] = OrderedDict()
        self.small: OrderedDict[tuple, object] = OrderedDict()
        self.large_bytes = 0

    def get(self, key: tuple):
        """The entry under ``key`` (now the most recently used), or None."""
        for store in (self.small, self.large):
            if key in store:
                store.move_to_end(key)
                return store[key]
        return None

    def put(self, key: tuple, value) -> None:
        """Keep ``value`` under ``key``, dropping the least recently used entries beyond the limits."""
        size = int(getattr(value, "nbytes", 0))
        if size <= _SMALL_BYTES:
            self.small[key] = value
            while len(self.small) > SMALL_CACHE_ENTRIES:
                self.small.popitem(last=False)
            return
        if size > CACHE_LIMIT_BYTES:
            return
        self.large[key] = value
        self.large_bytes += size
        while self.large_bytes > CACHE_LIMIT_BYTES and self.large:
            _, old = self.large.popitem(last=False)
            self.large_bytes -= int(getattr(old, "nbytes", 0))

    def clear(self) -> None:
        """Empty both stores."""
        self.large.clear()
        self.small.clear()
        self.large_bytes = 0


#: The one cache every kernel design shares.
KERNEL_CACHE = KernelCache()


def clear_cache() -> None:
    """Empty the kernel and frequency-grid caches."""
    KERNEL_CACHE.clear()
    _table_band.cache_clear()


def round_key(x: float) -> float:
    """Round to 4 significant digits for cache keys (kernels differing below that are the same kernel)."""
    return float(f"{x:.4g}")


def kernel_table(source, target, nsr: PowerLaw | None, noise: float | NoiseSpectrum, df: float,
                 f_max: float) -> np.ndarray:
    """The Wiener-Hunt kernel from ``source`` to ``target`` tabulated at ``f = 0, df, 2 df, ...`` past
    ``f_max`` (cycles/mm), for the signal spectrum ``nsr`` and noise ``noise`` (white: its standard deviation; or a
    :class:`NoiseSpectrum`); cached."""
    key = ("table", source, target, nsr, noise_key(noise), df, round_key(f_max))
    hit = KERNEL_CACHE.get(key)
    if hit is not None:
        return hit  # type: ignore[return-value]
    f, length = _table_band(float(df), float(f_max))
    # the source's transfer and the signal spectrum once each, for the kernel and its band: the same values
    hs = None if source is None else source(f)
    s_x = None if nsr is None else nsr(f)
    vals = wiener_kernel(f, source, target, wiener_lambda(nsr, noise, f, s_x), _share(noise, f), h_source=hs)
    if source is not None and nsr is not None:
        vals = _noise_band(vals, f, source, nsr, noise, df, f_max / math.sqrt(2.0), length=length, s_x=s_x,
                           h_source=hs)
    KERNEL_CACHE.put(key, vals)
    return vals


@functools.lru_cache(maxsize=64)
def _table_band(df: float, f_max: float) -> tuple[np.ndarray, np.ndarray]:
    """A kernel table's frequencies ``f = 0, df, 2 df, ...`` past ``f_max`` and the weights ``L(f) df`` of its band
    cut (:func:`_noise_band`: ``L`` the circle's length inside the FFT grid's band, half-width ``f_max / sqrt 2``):
    what no source, target, signal or noise changes, made once per ``(df, f_max)`` (a basis change redoes each
    map's tables on the same frames), read-only; the same values as made per call."""
    n = int(math.ceil(f_max / df)) + 2
    f = np.arange(n) * df
    length = _square_arc(f, f_max / math.sqrt(2.0)) * df
    f.setflags(write=False)
    length.setflags(write=False)
    return f, length


#: The band of a change kernel ends where what lies beyond it adds less than this many standard deviations of the
#: map's own noise to the output (the padding's rule, :func:`pad_radius_px`, in frequency).
BAND_TAIL_SIGMA = 0.02


def _square_arc(f: np.ndarray, a: float) -> np.ndarray:
    """Length of the circle of radius ``f`` inside the square [-a, a]^2 (the FFT grid's band, cycles/mm)."""
    out = 2.0 * np.pi * f
    out_side = f > a
    if np.any(out_side):
        fo = f[out_side]
        c = np.clip(a / fo, 0.0, 1.0)
        out[out_side] = 4.0 * fo * np.maximum(np.arcsin(c) - np.arccos(c), 0.0)
    return out


def _noise_band(vals: np.ndarray, f: np.ndarray, source: RadialTransfer, nsr: PowerLaw, noise: float | NoiseSpectrum,
                df: float, half_band: float, *, length: np.ndarray | None = None,
                s_x: np.ndarray | None = None, h_source: np.ndarray | None = None) -> np.ndarray:
    """The kernel table set to 0 beyond the frequency past which the output it would make has a variance under
    (BAND_TAIL_SIGMA sigma)^2, sigma the map's noise: a blur's exact ratio H_t/H_s tends to 0 far more slowly than
    the noise-limited kernels did, and its far band carries only attenuated noise.

    Per-pixel normalized spectra (white noise of variance s^2 has power s^2, :class:`~labrig.analysis.spectra.
    PowerLaw`): a field's variance is p^2 times the integral of its spectrum over the band, p = 1 / (2 a), and the
    observed map's spectrum is S_y = |H_s|^2 S_x + N (:func:`~labrig.analysis.spectra.fit_power_law`). The dropped
    variance p^2 sum_{f > f_c} K^2 S_y L(f) df (L: the circle's length inside the band) is held to
    (BAND_TAIL_SIGMA)^2 p^2 sum N L df. The cut starts past the last frequency where ``|K| >= 1``: a band that does
    not attenuate is never cut.

    ``length`` (``L(f) df``), ``s_x`` (``nsr(f)``) and ``h_source`` (``source(f)``), optional: those values
    already made on ``f`` (:func:`kernel_table`'s, the same values)."""
    nz = np.flatnonzero(vals)
    if nz.size == 0:
        return vals
    hs = np.asarray(source(f) if h_source is None else h_source, dtype=np.float64)
    n_f = noise(f) if isinstance(noise, NoiseSpectrum) else np.full_like(f, float(noise) ** 2)
    if not np.any(n_f > 0):
        return vals
    s_y = hs * hs * np.where(f > 0, nsr(f) if s_x is None else s_x, 0.0) + n_f
    if length is None:
        length = _square_arc(f, half_band) * df
    noise_var = float(np.sum(n_f * length))
    tail = np.cumsum((vals * vals * s_y * length)[::-1])[::-1]  # tail[i]: the output variance from f >= f[i]
    ok = np.flatnonzero(tail <= BAND_TAIL_SIGMA**2 * noise_var)
    # only a band that attenuates is cut: where |K| >= 1 (sharpening, the identity where noise dominates) what lies
    # there is the map's content kept as it is, not attenuated noise, and a noise model whose tail falls to the
    # rounding (a demosaic's, photo_noise eq. 2) would otherwise cut it away
    keeps = np.flatnonzero(np.abs(vals) >= 1.0)
    start = int(ok[0]) if ok.size else vals.size
    start = max(start, int(keeps[-1]) + 1) if keeps.size else start
    if start > nz[-1]:
        return vals
    cut = vals.copy()
    cut[start:] = 0.0
    return cut


def _share(noise: float | NoiseSpectrum, f: np.ndarray) -> np.ndarray | None:
    return noise.signal_share(f) if isinstance(noise, NoiseSpectrum) else None


def wiener_lambda(nsr: PowerLaw | None, noise: float | NoiseSpectrum, f: np.ndarray,
                  s_x: np.ndarray | None = None) -> np.ndarray | float:
    """lambda(f) = sigma^2 / S_x(f) (``N(f) / S_x(f)`` for a :class:`NoiseSpectrum`), and 0 at f = 0: the mean is
    measured by all N pixels and H(0) = 1 exactly, so it is never regularized (a constant map stays constant).
    ``s_x``, optional: ``nsr(f)`` already made."""
    if nsr is None:
        return 0.0
    lam = (noise(f) if isinstance(noise, NoiseSpectrum) else noise**2) / (nsr(f) if s_x is None else s_x)
    return np.where(f == 0, 0.0, lam)


def flush_level(npix: int, dtype) -> float:
    """Kernel values below this are set to exactly 0 on a grid of ``npix`` points.

    Dropping kernel values ``|K| < tau`` changes an output pixel by at most ``(1/N) sum |X(f)| tau <= N tau
    mean|x|`` (``|X(f)| <= sum |x|``), so ``tau = u / N`` (``u`` the unit roundoff) moves it by under half an
    ulp of the map's mean magnitude, below the FFT's own rounding (Schatzman 1996). It also keeps subnormal
    numbers (here a kernel falls to 1e-45) out of the spectra, where they cost x86 CPUs tens of cycles each."""
    return float(np.finfo(dtype).eps) / 2.0 / max(int(npix), 1)


def kernel_grid(table: np.ndarray, shape: tuple[int, int], pixel_mm: float, df: float, key: tuple,
                dtype, rows=None) -> np.ndarray:
    """The kernel on the ``fy >= 0`` half of the rfft2 grid of ``shape``, cropped to its band, cached.

    Linear interpolation of the 1-D table (error <= df^2 |K''| / 8). Values under :func:`flush_level` are set
    to 0, and the grid is cropped to the rows and columns that hold a nonzero value (the kernel is zero
    beyond them): an array ``(ry, rx)``, ``ry <= ny // 2 + 1``, ``rx <= nx // 2 + 1``. A radial kernel is even
    in ``fy``, so the other rows are mirror images (the FFT engine multiplies both halves by it): half the memory, and a
    sharp target's kernel (zero beyond some frequency) takes only its band.

    rows : optional
        An object with ``run(fn, n_rows, n_cols)`` (the engine's ``RowBlocks``) that runs ``fn`` over row
        blocks on its threads. The grid is made block by block (each operand of a block stays in the cache)
        either way; every value is the same elementwise formula, so the result does not depend on the blocks.
    """
    hit = KERNEL_CACHE.get(key)
    if hit is not None:
        return hit  # type: ignore[return-value]
    ny, nx = shape
    tau = flush_level(ny * nx, dtype)
    big = np.flatnonzero(np.abs(table) >= tau)
    if big.size == 0:
        grid = np.zeros((0, 0), dtype=dtype)
    else:
        # Beyond f_last both table neighbours of every point are below tau, and so is their interpolation.
        f_last = (int(big[-1]) + 1) * df
        ry = min(ny // 2 + 1, int(math.ceil(f_last * ny * pixel_mm)))
        rx = min(nx // 2 + 1, int(math.ceil(f_last * nx * pixel_mm)))
        fy = np.arange(ry) / (ny * pixel_mm)  # |fftfreq| of rows 0 .. ny // 2
        fx2 = (np.arange(rx) / (nx * pixel_mm)) ** 2  # rfftfreq, squared
        t = table.astype(dtype)
        step = np.diff(t, append=t[-1:])
        grid = np.empty((ry, rx), dtype=dtype)

        def block(rs: slice) -> tuple[np.ndarray, np.ndarray]:
            pos = fy[rs, None] ** 2 + fx2[None, :]
            np.sqrt(pos, out=pos)
            pos /= df
            idx = pos.astype(np.intp)
            frac = (pos - idx).astype(dtype)
            del pos
            g = grid[rs]
            np.take(t, idx, out=g)
            frac *= np.take(step, idx)
            g += frac
            g[np.abs(g) < tau] = 0
            nz = g != 0
            return np.any(nz, axis=1), np.any(nz, axis=0)

        if rows is None:
            step_rows = max(1, (1 << 16) // max(rx, 1))
            parts = [block(slice(r, min(r + step_rows, ry))) for r in range(0, ry, step_rows)]
        else:
            parts = rows.run(block, ry, rx)
        row_any = np.flatnonzero(np.concatenate([v[0] for v in parts]))
        col_any = np.flatnonzero(np.logical_or.reduce([v[1] for v in parts]))
        if row_any.size == 0:
            grid = np.zeros((0, 0), dtype=dtype)
        else:
            grid = np.ascontiguousarray(grid[: row_any[-1] + 1, : col_any[-1] + 1])
    KERNEL_CACHE.put(key, grid)
    return grid


def kernel_radius_px(
    source: RadialTransfer | None,
    target: RadialTransfer | None,
    pixel_mm: float,
    *,
    nsr: PowerLaw | None = None,
    noise: float | NoiseSpectrum = 0.0,
    energy: float = 0.999,
    probe: int = 512,
    max_px: int | None = None,
    workers: int = DEFAULT_FFT_WORKERS,
) -> int:
    """Radius (pixels) holding ``energy`` of the absolute value of the designed spatial kernel.

    The kernel is sampled on a probe grid of ``probe x probe`` points at pitch ``q = m * pixel_mm``,
    ``m = 1, 4, 16, ...`` (coarser until the radius is inside a third of the probe), transformed back to
    space, and ``|k|`` summed over rings. Coarse probes smooth the kernel by a Gaussian of width ``q`` first,
    so they measure its tail (to about ``q``) rather than the ringing of its unresolved core.

    max_px : int, optional
        Stop once the radius is known to exceed this (the caller switches to an exact mirror frame).
    workers : int
        Threads of the inverse FFTs (scipy.fft ``workers``); the radius does not depend on them.

    Returns
    -------
    int
        ``r >= 1``; ``0`` if the kernel is the identity; at most ``max_px`` where given.
    """
    if source == target:
        return 0
    return _probe_rings(source, target, pixel_mm, nsr, noise, energy, probe, max_px, workers)[0]


def _probe_rings(source, target, pixel_mm: float, nsr: PowerLaw | None, noise: float | NoiseSpectrum, energy: float,
                 probe: int,
                 max_px: int | None, workers: int) -> tuple[int, int, np.ndarray | None]:
    """:func:`kernel_radius_px`'s probes: (its radius, the last probe's factor ``m``, and that probe's absolute
    mass of ``|k|`` beyond each ring, or None where that probe did not resolve the radius); cached."""
    key = ("radius", source, target, nsr, noise_key(noise), pixel_mm, energy, probe, max_px)
    hit = KERNEL_CACHE.get(key)
    if hit is not None:
        return hit  # type: ignore[return-value]
    yy, xx = np.indices((probe, probe))
    rr = np.rint(np.hypot(yy - probe // 2, xx - probe // 2)).astype(np.int64).ravel()
    r_mm = 0.0
    m = 1
    outside: np.ndarray | None = None
    for m in (1, 4, 16, 64, 256):
        q = pixel_mm * m
        fr = frequency_radius((probe, probe), q)
        kf = wiener_kernel(fr, source, target, wiener_lambda(nsr, noise, fr), _share(noise, fr))
        if m > 1:
            # On a coarse probe the kernel's sharp core would ring (Gibbs) across the whole probe and fake a
            # tail: smooth it by a Gaussian of one probe pixel, which moves its tail radius by about q only.
            kf = kf * np.exp(-2.0 * (math.pi * q * fr) ** 2)
        k = sfft.irfft2(kf, s=(probe, probe), workers=workers)
        ring = np.bincount(rr, weights=np.abs(sfft.fftshift(k)).ravel())
        total = ring.sum()
        cum = np.cumsum(ring) / total
        r = int(np.searchsorted(cum, energy)) + 1
        r_mm = r * q
        if r < probe // 3:
            # resolved: the probe holds the kernel's support, so its ring sums are the tail's (|k| summed over
            # pixels of pitch q; the plane sum of k is K(0) = 1)
            outside = (1.0 - cum) * total
            break
        if max_px is not None and r_mm / pixel_mm >= max_px:
            break
    out = max(1, int(math.ceil(r_mm / pixel_mm)))
    if max_px is not None:
        out = min(out, int(max_px))
    res = (out, m, outside)
    KERNEL_CACHE.put(key, res)
    return res


#: Fraction of a map's noise standard deviation that the edge error a padding leaves may reach at most
#: (:func:`pad_radius_px`): half of it, so that, added in quadrature, it raises the noise of the worst pixel
#: (on the box's edge) by at most sqrt(1 + 0.5^2) - 1 = 12 %.
PAD_NOISE_FRACTION = 0.5

#: Smallest padding radius (pixels) the noise rule of :func:`pad_radius_px` gives: below it the coarse probes'
#: tail estimate is not resolved, and the cost of a frame this wide is negligible.
PAD_FLOOR_PX = 8


def pad_radius_px(
    source: RadialTransfer | None,
    target: RadialTransfer | None,
    pixel_mm: float,
    *,
    value_range: float,
    noise: float | NoiseSpectrum,
    nsr: PowerLaw | None = None,
    energy: float = 0.999,
    fraction: float = PAD_NOISE_FRACTION,
    floor_px: int = PAD_FLOOR_PX,
    probe: int = 512,
    max_px: int | None = None,
    workers: int = DEFAULT_FFT_WORKERS,
) -> int:
    """Padding radius (pixels) of a map's FFT frame: as wide as the change's kernel reaches above the noise.

    Rule and its derivation. The FFT engine convolves circularly on a frame that holds the map's box plus ``p``
    pixels of real or reflected context on every side (:mod:`labrig.analysis.deconvolution`). With ``k`` the
    spatial kernel of the whole change (deconvolution by the source, then convolution with the target: the
    Wiener-Hunt transfer of :func:`wiener_kernel`), an output pixel of the box is ``sum_j k(j) x(i - j)``; the
    frame's values equal those of a frame as wide as one likes for every offset ``|j|_inf <= p``, and beyond
    that both are values of the map, so they differ by at most its range ``R = max x - min x``. Hence

        |y_p(i) - y_wide(i)| <= R * M(p),     M(p) = sum_{|j| > p} |k(j)|   (the kernel's absolute tail mass)

    and ``p`` is the smallest radius with ``R * M(p) <= fraction * noise``: the edge error stays below
    ``fraction`` of the map's noise standard deviation (:data:`PAD_NOISE_FRACTION`). It is at least
    ``floor_px`` (:data:`PAD_FLOOR_PX`) and at most :func:`kernel_radius_px` for ``energy``, the radius that
    holds that fraction of ``|k|``'s mass (for noise-free maps, whose noise is the rounding floor, the noise
    rule alone would pad to the exact mirror frame). ``M`` is read from the same probes as
    :func:`kernel_radius_px` (ring sums of ``|k|``, whose plane sum is ``K(0) = 1`` plus its negative lobes).
    The caller rounds the frame up to an FFT-friendly size (``scipy.fft.next_fast_len``), which only adds
    context.

    Parameters
    ----------
    value_range : float
        ``R``, the range of the map's values the frame may hold (>= 0).
    noise : float
        The map's noise standard deviation (its units), the regularization's ``sigma``.
    nsr, energy, probe, max_px, workers
        As in :func:`kernel_radius_px`.

    Returns
    -------
    int
        ``0`` if the kernel is the identity, else ``min(kernel_radius_px(...), max(floor_px, p))``.
    """
    if source == target:
        return 0
    r_energy, m, outside = _probe_rings(source, target, pixel_mm, nsr, noise, energy, probe, max_px, workers)
    sigma = noise_sigma(noise)
    if r_energy <= floor_px or not (sigma > 0) or outside is None:
        return r_energy  # a short kernel, a noise-free map, or a kernel as wide as the mirror frame
    if not (value_range > 0):  # a constant map: any frame reflects it exactly
        return int(floor_px)
    tail = fraction * sigma / value_range  # the largest absolute tail mass M(p) allowed
    i = int(np.searchsorted(-outside, -tail))  # the first ring of the probe beyond which at most `tail` is left
    r_px = int(math.ceil((i + 1) * m))  # ring i's outer edge, in pixels (the probe's pitch is m pixels)
    return min(r_energy, max(int(floor_px), r_px))
