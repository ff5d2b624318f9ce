"""Raw frames to linear images: black level or dark frame, saturation mask, flat/white normalization, HDR.

Everything is in camera counts (digital numbers, DN) and seconds. Saturated pixels are *masked*, never
clipped: the value is returned as measured next to a boolean validity mask, so that downstream code decides.

Noise model (used by :func:`merge_exposures`): a pixel of radiance ``r`` (counts per second after black
subtraction) exposed for ``t`` seconds collects ``N = g r t`` photo-electrons (``g`` electrons per count),
Poisson distributed, plus Gaussian read noise of ``sigma_r`` electrons, so the black-subtracted signal in
counts has mean ``r t`` and variance ``r t / g + (sigma_r / g)**2`` (EMVA 1288 linear camera model [1]_).

References
----------
.. [1] EMVA Standard 1288, "Standard for Characterization of Image Sensors and Cameras", release 4.0
       (2021), section 2 (linear signal model: mean and variance of the digital signal).
.. [2] P. E. Debevec and J. Malik, "Recovering high dynamic range radiance maps from photographs",
       Proc. SIGGRAPH 1997, pp. 369-378 (merging an exposure series with per-sample weights).
.. [3] M. Granados, B. Ajdin, M. Wand, C. Theobalt, H.-P. Seidel and H. P. A. Lensch, "Optimal HDR
       reconstruction with linear digital cameras", Proc. CVPR 2010, pp. 215-222 (inverse-variance
       weights from the camera noise model).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.analysis.bayer import channel_map
from labrig.errors import InputError


@dataclass(frozen=True)
class HDRMerge:
    """Result of :func:`merge_exposures`; unpacks as ``rate, variance, valid`` (all five are attributes).

    Attributes
    ----------
    rate : float64 array, shape of one frame
        Radiance estimate in counts per second (black-subtracted). Where ``valid`` is False it holds the
        lower bound ``(white - margin - black) / t_min`` for pixels saturated in every frame, else 0.
    variance : float64 array
        Predicted variance of ``rate`` in (counts/s)**2 from the noise model; where ``valid`` is False it
        holds ``rate**2`` (a finite stand-in meaning "unknown to within its own size").
    valid : bool array
        True where at least one unsaturated sample was merged.
    n_used : int16 array
        Number of frames merged at each pixel.
    saturated : bool array
        True where the pixel is saturated in every frame (its radiance is above the bracket).
    """

    rate: np.ndarray
    variance: np.ndarray
    valid: np.ndarray
    n_used: np.ndarray
    saturated: np.ndarray

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.rate, self.variance, self.valid))


def _level_map(level: float | np.ndarray, shape: tuple[int, ...], pattern: str | None,
               name: str) -> np.ndarray | float:
    """Broadcastable black/white level for an image of ``shape``.

    scalar -> scalar; (3,) -> per RGB channel (last axis of an RGB image, or through the Bayer pattern of
    a mosaic); (2, 2) or (4,) -> per position of the 2x2 Bayer tile (raster order); full shape -> as is.
    """
    a = np.asarray(level, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be finite, got {level!r}", name=name)
    if a.ndim == 0:
        return float(a)
    if a.shape == shape:
        return a
    mosaic_image = len(shape) == 2
    if a.shape == (3,):
        if len(shape) == 3 and shape[2] == 3:
            return a
        if mosaic_image:
            if pattern is None:
                raise InputError(f"per-channel {name} {a.tolist()} on a Bayer mosaic needs the pattern; pass "
                                 "pattern='RGGB' (or the camera's)", name="pattern")
            return a[channel_map(pattern, shape)]
    if mosaic_image and a.size == 4 and a.shape in ((4,), (2, 2)):
        t = a.reshape(2, 2)
        h, w = shape
        return np.tile(t, ((h + 1) // 2, (w + 1) // 2))[:h, :w]
    raise InputError(f"{name} of shape {a.shape} does not fit an image of shape {shape}; give a scalar, "
                     "3 RGB values, a 2x2 Bayer-tile array or a full-size map", name=name)


def _check_raw(raw: np.ndarray, name: str = "raw") -> np.ndarray:
    a = np.asarray(raw)
    if a.size == 0 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise InputError(f"expected an (H, W) mosaic or (H, W, 3) image, got shape {a.shape}", name=name)
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise InputError(f"dtype {a.dtype} is not numeric; pass the camera's uint16 frame", name=name)
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        raise InputError("contains NaN or Inf; raw frames must be finite counts", name=name)
    return a


def linearize(raw: np.ndarray, black_level: float | np.ndarray, white_level: float | np.ndarray, *,
              dark: np.ndarray | None = None, saturation_margin: float = 0.0,
              pattern: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Raw counts to linear counts above black, with a saturation mask.

    Parameters
    ----------
    raw : array of uint16 (or any integer / finite float), shape (H, W) or (H, W, 3)
        The frame as the camera delivered it.
    black_level : float or array
        Black level in counts: a scalar, 3 RGB values, a (2, 2) Bayer-tile array (rawpy:
        ``np.asarray(r.black_level_per_channel)[r.raw_pattern]``) or a full-size map. Ignored when
        ``dark`` is given.
    white_level : float or array
        Saturation level in counts (same forms as ``black_level``).
    dark : array, shape of ``raw``, optional
        Dark frame (mean of frames taken with the cap on at the same exposure and gain). It *includes* the
        black level and is subtracted instead of it.
    saturation_margin : float
        Pixels with ``raw >= white_level - saturation_margin`` are masked (counts, >= 0).
    pattern : str, optional
        Bayer pattern, needed for 3-value levels on a mosaic.

    Returns
    -------
    linear : float64 array, shape of ``raw``
        ``raw - black`` (or ``raw - dark``) in counts; values below zero (read noise) are kept, saturated
        pixels keep their measured value.
    valid : bool array, shape of ``raw``
        False where the pixel is saturated.

    Notes
    -----
    Forward model: ``raw = black + r t + noise`` below saturation ([1]_ in the module references);
    the estimator is the difference, unbiased for unsaturated pixels.
    """
    a = _check_raw(raw)
    if not np.isfinite(saturation_margin) or saturation_margin < 0:
        raise InputError(f"must be a finite count >= 0, got {saturation_margin!r}", name="saturation_margin")
    white = _level_map(white_level, a.shape, pattern, "white_level")
    if dark is not None:
        d = np.asarray(dark, dtype=np.float64)
        if d.shape != a.shape:
            raise InputError(f"dark frame shape {d.shape} differs from raw shape {a.shape}; use a dark taken "
                             "with the same camera mode", name="dark")
        if not np.all(np.isfinite(d)):
            raise InputError("dark frame contains NaN or Inf", name="dark")
        offset: np.ndarray | float = d
    else:
        offset = _level_map(black_level, a.shape, pattern, "black_level")
    if np.any(np.asarray(white) <= np.asarray(offset)):
        raise InputError("white_level must exceed the black level (or dark frame) everywhere; check the "
                         "camera's metadata", name="white_level")
    valid = a < (np.asarray(white) - saturation_margin)
    linear = a.astype(np.float64) - offset
    return linear, valid


def normalize(image: np.ndarray, reference: np.ndarray | Sequence[float], *, valid: np.ndarray | None = None,
              unit_mean: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Flat-field or white-reference normalization: ``image / reference``, masked where undefined.

    Parameters
    ----------
    image : float array, shape (H, W) or (H, W, 3)
        Linear image (counts).
    reference : array broadcastable to ``image`` (e.g. (3,) white RGB, or a full white / flat image)
        Linear reference (counts) of the same exposure (or scaled to it).
    valid : bool array, shape of ``image``, optional
        Validity of ``image`` (e.g. from :func:`linearize`).
    unit_mean : bool
        If True, divide the reference by its mean (per channel for RGB) first, so that the output stays in
        counts (flat-field correction); if False the output is reflectance relative to the reference.

    Returns
    -------
    ratio : float64 array, shape of ``image``
        0 where invalid.
    valid : bool array, shape of ``image``
        False where ``valid`` was False or the reference is <= 0 or not finite.
    """
    im = np.asarray(image, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    try:
        ref_b = np.broadcast_to(ref, im.shape)
    except ValueError:
        raise InputError(f"shape {ref.shape} does not broadcast to the image shape {im.shape}",
                         name="reference") from None
    ok = np.isfinite(ref_b) & (ref_b > 0) & np.isfinite(im)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != im.shape:
            raise InputError(f"shape {v.shape} differs from image shape {im.shape}", name="valid")
        ok &= v
    if unit_mean:
        axes = tuple(range(im.ndim - 1)) if (im.ndim == 3 and ref_b.ndim == 3) else None
        good = np.isfinite(ref_b) & (ref_b > 0)
        num = np.where(good, ref_b, 0.0).sum(axis=axes, keepdims=axes is not None)
        cnt = good.sum(axis=axes, keepdims=axes is not None)
        if np.any(cnt == 0):
            raise InputError("has no positive values to normalize by", name="reference")
        ref_b = ref_b / (num / cnt)
    ratio = np.divide(im, ref_b, out=np.zeros_like(im), where=ok)
    return ratio, ok


def merge_exposures(frames: Sequence[np.ndarray] | np.ndarray, exposures_s: Sequence[float],
                    black: float | np.ndarray, white: float | np.ndarray, *, gain_e_per_count: float,
                    read_noise_e: float, darks: Sequence[np.ndarray] | np.ndarray | None = None,
                    n_dark: int = 1, saturation_margin: float = 0.0, pattern: str | None = None,
                    guard_sigma: float = 3.0, iterations: int = 3) -> HDRMerge:
    """Merge an exposure bracket into one radiance image, inverse-variance weighted per pixel.

    Parameters
    ----------
    frames : sequence of n arrays, each (H, W) or (H, W, 3), raw counts
        The bracket, same camera mode and gain.
    exposures_s : sequence of n floats
        Exposure of each frame in seconds (> 0).
    black, white : float or array
        Black and saturation levels (forms as in :func:`linearize`).
    gain_e_per_count : float
        Conversion gain ``g`` in electrons per count (> 0).
    read_noise_e : float
        Read noise ``sigma_r`` in electrons RMS (>= 0).
    darks : array or sequence of n arrays, optional
        Dark frame(s) including the black level: one for all frames or one per frame (same exposure).
    n_dark : int
        Number of frames averaged into each dark (its read noise adds ``(sigma_r/g)**2 / n_dark``).
    saturation_margin : float
        Counts below ``white`` at which a sample counts as saturated.
    pattern : str, optional
        Bayer pattern, for 3-value levels on a mosaic.
    guard_sigma : float
        Also drop a sample whose *predicted* level is within ``guard_sigma`` standard deviations of
        saturation (if another sample remains): otherwise the saturation cut truncates its noise
        distribution and biases the merge low.
    iterations : int
        Re-weighting passes (weights from the noise model at the current estimate).

    Returns
    -------
    HDRMerge
        ``rate`` (counts/s), ``variance``, ``valid``, ``n_used``, ``saturated``; unpacks as the first three.

    Notes
    -----
    Each unsaturated sample gives ``r_i = s_i / t_i`` with
    ``Var r_i = (mu_i / g + sigma_r**2 / g**2 + 1/12) / t_i**2`` ([1]_, [3]_), where
    ``mu_i = max(r_hat t_i, 0)`` is the signal *predicted* from the current estimate, not the measured
    one: weights from the measured signal correlate with its noise and bias the merge low. The estimate is
    ``r_hat = sum_i w_i r_i / sum_i w_i`` with ``w_i = 1 / Var r_i``, its variance ``1 / sum_i w_i``
    (the minimum-variance linear unbiased combination of independent estimates, [3]_).
    A single dark used for all frames correlates their errors; that covariance is not modelled.

    Memory: holds the n frames as float64 (8 n H W bytes per channel).
    """
    frs = [np.asarray(f) for f in frames]
    n = len(frs)
    if n == 0:
        raise InputError("no frames given; pass at least one exposure", name="frames")
    t = np.asarray(exposures_s, dtype=np.float64).ravel()
    if t.size != n:
        raise InputError(f"{t.size} exposures for {n} frames; give one exposure per frame",
                         name="exposures_s")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise InputError(f"exposures must be finite and > 0 s, got {t.tolist()}", name="exposures_s")
    if not (np.isfinite(gain_e_per_count) and gain_e_per_count > 0):
        raise InputError(f"must be > 0 electrons per count, got {gain_e_per_count!r}",
                         name="gain_e_per_count")
    if not (np.isfinite(read_noise_e) and read_noise_e >= 0):
        raise InputError(f"must be >= 0 electrons, got {read_noise_e!r}", name="read_noise_e")
    if int(n_dark) < 1:
        raise InputError(f"must be >= 1, got {n_dark!r}", name="n_dark")
    shape = frs[0].shape
    for i, f in enumerate(frs):
        if f.shape != shape:
            raise InputError(f"frame {i} has shape {f.shape}, frame 0 {shape}; the bracket must share one "
                             "camera mode", name="frames")
    if darks is None:
        dark_list: list[np.ndarray | None] = [None] * n
    else:
        da = np.asarray(darks)
        if da.shape == shape:
            dark_list = [da] * n
        elif da.shape == (n,) + shape:
            dark_list = list(da)
        else:
            raise InputError(f"shape {da.shape} fits neither one frame {shape} nor {n} frames",
                             name="darks")

    g = float(gain_e_per_count)
    read_var = (float(read_noise_e) / g) ** 2
    if darks is not None:
        read_var *= 1.0 + 1.0 / int(n_dark)
    read_var += 1.0 / 12.0  # quantization noise of a unit step (EMVA 1288 [1]_, sigma_q**2 = 1/12 DN**2)

    # the levels resolved on the whole frame (a Bayer tile's map follows the frame's rows, not a block's), then
    # merged block by block of rows: every step is per pixel (sums and maxima run over the frames), so the
    # result does not depend on the block size, bit for bit
    white_map = _level_map(white, shape, pattern, "white_level")
    black_map = black if all(d is not None for d in dark_list) else _level_map(black, shape, pattern, "black_level")
    rate = np.empty(shape, dtype=np.float64)
    variance = np.empty(shape, dtype=np.float64)
    valid = np.empty(shape, dtype=bool)
    n_used = np.empty(shape, dtype=np.int16)
    saturated = np.empty(shape, dtype=bool)
    if len(shape) == 0:
        blocks: list[tuple[slice, ...]] = [()]
    else:
        step = max(1, MERGE_BLOCK_ELEMENTS // max(1, int(np.prod(shape[1:]))))
        blocks = [(slice(r, r + step),) for r in range(0, shape[0], step)]
    for sl in blocks:
        part = _merge_block([f[sl] for f in frs], t, [None if d is None else np.asarray(d)[sl] for d in dark_list],
                            _rows(black_map, sl, shape), _rows(white_map, sl, shape), g=g, read_var=read_var,
                            saturation_margin=saturation_margin, pattern=pattern, guard_sigma=guard_sigma,
                            iterations=iterations)
        rate[sl], variance[sl], valid[sl], n_used[sl], saturated[sl] = part
    return HDRMerge(rate, variance, valid, n_used, saturated)


#: elements of a frame merged at a time (a block of rows; 32768: 51 rows of a 640 x 480 mosaic): the merge's
#: per-sample arrays (frames x block, float64, about 2 MB at 8 frames) stay in the CPU's caches. Merged whole, a
#: bracket of 6-8 frames of 640 x 480 streamed some 20 arrays of 15-20 MB through memory per pass: 1.5x the CPU
#: alone, 1.7x with two processes merging at once (labrig batch fit-psf's workers; docs/batch.md, "Measured")
MERGE_BLOCK_ELEMENTS = 1 << 15


def _rows(level: Any, sl: tuple[slice, ...], shape: tuple[int, ...]) -> Any:
    """A level resolved on the whole frame, cut to the block ``sl`` where it is a map of the frame's shape."""
    return level[sl] if isinstance(level, np.ndarray) and level.shape == shape else level


def _merge_block(frs: list[np.ndarray], t: np.ndarray, dark_list: list[np.ndarray | None], black: Any, white: Any, *,
                 g: float, read_var: float, saturation_margin: float, pattern: str | None, guard_sigma: float,
                 iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`merge_exposures` on one block of the frames (the levels given for that block): (rate, variance,
    valid, n_used, saturated)."""
    n = len(frs)
    shape = frs[0].shape
    sig = np.empty((n,) + shape, dtype=np.float64)
    ok = np.empty((n,) + shape, dtype=bool)
    headroom = np.empty((n,) + shape, dtype=np.float64)
    white_map = np.asarray(_level_map(white, shape, pattern, "white"))
    for i in range(n):
        sig[i], ok[i] = linearize(frs[i], black, white, dark=dark_list[i],
                                  saturation_margin=saturation_margin, pattern=pattern)
        dk = dark_list[i]
        offset: np.ndarray = (np.asarray(dk, dtype=np.float64) if dk is not None
                              else np.asarray(_level_map(black, shape, pattern, "black")))
        headroom[i] = white_map - saturation_margin - offset
    tt = t.reshape((n,) + (1,) * len(shape))

    # Start: each pixel's longest unsaturated exposure (the best single sample for a linear sensor).
    order = np.argsort(t)
    rate = np.zeros(shape, dtype=np.float64)
    have = np.zeros(shape, dtype=bool)
    for i in order:
        rate = np.where(ok[i], sig[i] / t[i], rate)
        have |= ok[i]
    use = ok.copy()
    wsum = np.ones(shape, dtype=np.float64)
    for _ in range(max(1, int(iterations))):
        mu = np.maximum(rate[None] * tt, 0.0)
        var = mu / g + read_var
        # Drop samples predicted to lie within guard_sigma of saturation, unless nothing else is left.
        safe = ok & (mu + guard_sigma * np.sqrt(var) < headroom)
        any_safe: np.ndarray = np.asarray(safe.any(axis=0))
        use = np.where(any_safe[None], safe, ok)
        w = np.where(use, tt**2 / var, 0.0)
        wsum = w.sum(axis=0)
        num = (w * np.where(use, sig / tt, 0.0)).sum(axis=0)
        rate = np.divide(num, wsum, out=np.zeros(shape), where=wsum > 0)
    variance = np.divide(1.0, wsum, out=np.zeros(shape), where=wsum > 0)
    n_used = use.sum(axis=0).astype(np.int16)
    valid = have & (n_used > 0)
    saturated: np.ndarray = np.logical_not(ok.any(axis=0))
    bound = (headroom / tt).max(axis=0)  # saturated in frame i means rate >= headroom_i / t_i, for every i
    rate = np.where(saturated, bound, np.where(valid, rate, 0.0))
    variance = np.where(valid, variance, rate**2)
    return rate, variance, valid, n_used, saturated
