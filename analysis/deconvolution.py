"""The FFT engine that changes the PSF of 2-D maps: :func:`change_psf` (one forward FFT per map, one kernel
multiply and inverse FFT per output channel), :func:`deconvolve` and :func:`richardson_lucy`.

The kernels come from :mod:`labrig.analysis.kernels` (transfer functions, Wiener-Hunt design, band-limited
grids) and the noise and signal spectra that regularize them from :mod:`labrig.analysis.spectra`; both are
re-exported here, so ``from labrig.analysis.deconvolution import X`` keeps working for every name it ever
offered. The engine, its rfft2 and DCT-II frames included, stays whole in this one module (~720 lines): it reads :data:`FFT_WORKERS` and ``_BLOCK`` as
module globals at call time, which tests/translucency/test_translucency_fastpath.py patches here.

Boundaries: the map is extended by half-sample symmetric reflection. Where the map's box plus its real
context has a fast length (no prime factor above 11, or grown into more real context to one), the frame is a
DCT-II of that window (:data:`DCT_FRAMES`): its product with the kernel is the convolution of the window's
exact mirror extension (no padding, no wrap-around, the unpadded size). Elsewhere the map is padded by
reflection as far as the designed kernel's tail reaches above the map's noise
(:func:`~labrig.analysis.kernels.pad_radius_px`: what the circular FFT wraps from one edge onto the other then
moves no pixel by more than half the noise's standard deviation), and never further than the radius that
holds ``energy`` of the kernel's absolute value (the pad of a noise-free map); where that padding would reach
twice the map, the frame is the exact mirror period ``[x, flip(x)]`` instead. The same radius is the real
context a box inside the map takes in either frame. Elementwise work (the frame fill, the kernel multiply) runs in cache-sized row blocks on
:data:`FFT_WORKERS` threads; blocks are disjoint, so no result depends on the thread count.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft as sfft

from labrig.analysis.kernels import (
    CACHE_LIMIT_BYTES,
    KERNEL_CACHE,
    SMALL_CACHE_ENTRIES,
    NoiseSpectrum,
    RadialTransfer,
    burley_transfer,
    clear_cache,
    exp_over_r_transfer,
    flush_level,
    gaussian_transfer,
    kernel_grid,
    kernel_radius_px,
    kernel_table,
    noise_key,
    pad_radius_px,
    round_key,  # noqa: F401  (re-exported: the engine offered it)
    wiener_kernel,
    wiener_lambda,
)
from labrig.analysis.maps import all_finite, check_map, mask_box, positive_length
from labrig.analysis.spectra import (
    DEFAULT_FFT_WORKERS,
    PowerLaw,
    estimate_noise,
    fit_power_law,
    frequency_radius,
    radial_power_spectrum,
    rounding_noise,
)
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
    "rounding_noise",
    "wiener_kernel",
    "kernel_radius_px",
    "ChannelFilter",
    "PSFChange",
    "RowBlocks",
    "change_psf",
    "deconvolve",
    "richardson_lucy",
    "clear_cache",
    "CACHE_LIMIT_BYTES",
    "SMALL_CACHE_ENTRIES",
    "FFT_WORKERS",
    "DCT_FRAMES",
]

#: Frame a map's box with a DCT-II where its window has a fast length (see :class:`PSFChange`); False: always
#: the padded rfft2 frame (tests compare the two). Read at each call.
DCT_FRAMES = True

#: Threads used by every FFT the engine runs (scipy.fft ``workers``), its spectrum estimate and kernel-radius
#: probes included, and by its elementwise row blocks. Read at each call.
FFT_WORKERS = DEFAULT_FFT_WORKERS

# The fast-path tests and bench/translucency.py reach the kernel design and its cache by these names.
_freq_radius = frequency_radius
_lambda = wiener_lambda
_table = kernel_table
_kernel_grid = kernel_grid
_flush_level = flush_level
_CACHE = KERNEL_CACHE.large
_SMALL = KERNEL_CACHE.small


# --------------------------------------------------------------------------------------------------------------
# Row blocks and the kernel multiply
# --------------------------------------------------------------------------------------------------------------

#: Elements per block of a fused elementwise chain: a block of each operand (256 KiB in float32) stays in the
#: cache from one operation of the chain to the next, so the chain reads and writes memory about once.
_BLOCK = 1 << 16


def _blocks(n_rows: int, n_cols: int) -> list[slice]:
    """Row slices of about ``_BLOCK`` elements each."""
    step = max(1, _BLOCK // max(n_cols, 1))
    return [slice(r, min(r + step, n_rows)) for r in range(0, n_rows, step)]


class RowBlocks:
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


_Rows = RowBlocks  # the name the fast-path tests use


def _band_rows(ny: int, ry: int) -> tuple[slice, slice]:
    """Rows of an rfft2 grid of ``ny`` rows that a kernel half of ``ry`` rows reaches: ``[0, ry)`` and the
    mirrored ``[s, ny)``; row ``r >= ny // 2 + 1`` has ``|fy|`` of half-row ``ny - r``."""
    return slice(0, ry), slice(max(ny // 2 + 1, ny - ry + 1), ny)


def _apply_kernel(spec: np.ndarray, khalf: np.ndarray, out: np.ndarray,
                  written: tuple[int, int] | None = None, rows: RowBlocks | None = None) -> tuple[int, int]:
    """``out = spec * K`` on the rfft2 grid, from the ``fy >= 0`` half of a kernel even in ``fy``, cropped to
    its band (``khalf`` of shape ``(ry, rx)``; zero outside it). ``out`` may be ``spec`` (in place).

    written : (ry, rx), optional
        The band of an earlier call on the same ``out``, outside which ``out`` is known to be zero; None:
        ``out`` holds anything (all of it outside the band is zeroed).
    rows : RowBlocks, optional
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


def _apply_dct_kernel(spec: np.ndarray, khalf: np.ndarray, out: np.ndarray,
                      written: tuple[int, int] | None = None, rows: RowBlocks | None = None) -> tuple[int, int]:
    """``out = spec * K`` on a DCT-II grid ``(ny, nx)`` (frequencies ``k / (2 n p)``: the ``fy >= 0`` rows and
    ``fx >= 0`` columns of the rfft2 grid of ``(2 ny, 2 nx)``), from the kernel cropped to its band (zero
    outside it). ``written``, ``rows`` and the return value as in :func:`_apply_kernel`."""
    ny, nx = spec.shape
    ry, rx = min(khalf.shape[0], ny), min(khalf.shape[1], nx)
    wy, wx = (0, 0) if written is None else written

    def block(rs: slice) -> None:
        r0, r1 = rs.start, rs.stop
        if written is None:  # the complement of the band, in these rows
            out[r0:min(r1, ry), rx:] = 0
            if r1 > ry:
                out[max(r0, ry):r1] = 0
        else:  # the earlier band, where the new one does not cover it
            if wx > rx:
                out[r0:min(r1, ry, wy), rx:wx] = 0
            if wy > ry and r1 > ry:
                out[max(r0, ry):min(r1, wy), :wx] = 0
        e = min(r1, ry)
        if r0 < e:
            np.multiply(spec[r0:e, :rx], khalf[r0:e, :rx], out=out[r0:e, :rx])

    if rows is None:
        block(slice(0, ny))
    else:
        rows.run(block, ny, nx, whole=True)
    return ry, rx


def _smooth_len(n: int) -> bool:
    """``n`` has no prime factor above 11 (pocketfft's fast radices: its DCT of length n is one real FFT of n)."""
    for f in (2, 3, 5, 7, 11):
        while n % f == 0:
            n //= f
    return n == 1


def _dct_window(shape: tuple[int, int], box: tuple[int, int, int, int], r: int) -> tuple[int, ...] | None:
    """The window (y0, y1, x0, x1) of real data a DCT frame takes for ``box`` and kernel radius ``r``: the box
    plus ``r`` of context where the map has it, grown into more context to a fast length; None where an axis
    cannot reach a fast length inside the map (the padded rfft frame is used then)."""
    out = []
    for n, lo, hi in ((shape[0], box[0], box[1]), (shape[1], box[2], box[3])):
        a0, a1 = max(0, lo - r), min(n, hi + r)
        if not _smooth_len(a1 - a0):
            want = sfft.next_fast_len(a1 - a0, real=True)
            if want > n:
                return None
            a1 = min(n, a0 + want)
            a0 = a1 - want
        out += [a0, a1]
    return tuple(out)


# --------------------------------------------------------------------------------------------------------------
# Filtering one map into several channels with one forward transform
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
        Padding radius (pixels, :func:`~labrig.analysis.kernels.pad_radius_px`): the real context a box takes,
        and the reflection padding of an rfft2 frame (a DCT frame needs none).
    """

    skipped: bool
    noise: float
    signal: PowerLaw | None
    radius_px: int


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
           rows: RowBlocks | None = None) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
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


def strided_signal(fit: PowerLaw, stride: int) -> PowerLaw:
    """The signal spectrum of a map from the one fitted on its every ``stride``-th sample: decimation averages the
    ``stride^2`` aliases' power per pixel (:meth:`NoiseSpectrum.aliased`), and a source-blurred signal has power in
    one of them only, so the strided map shows ``S_x / stride^2`` (white noise keeps its level)."""
    return fit if stride <= 1 else PowerLaw(fit.amplitude * stride**2, fit.beta)


class PSFChange:
    """One map's PSF change into several channels: everything :func:`change_psf` does before the inverse FFTs
    (noise, signal spectrum, kernel radii, the frame's one forward transform: a DCT-II of the window where
    it has a fast length, else the rfft2 of the padded frame), and :meth:`channel` for each
    output channel. For callers that take each channel's result where it lies, without the (C, H, W) copy
    (:mod:`labrig.analysis.translucency`).

    ``x`` is a finite 2-D map in the working precision ``wdt`` (the caller checked it); ``box`` its
    processed region (:func:`~labrig.analysis.maps.mask_box`). ``value_range``: the range of the values the
    frame may hold (default: the whole map's), which with the noise sets the padding
    (:func:`~labrig.analysis.kernels.pad_radius_px`); ``pad``: a padding radius to use instead; ``consume``:
    the caller no longer needs ``x`` after this constructor when every channel is active, so a DCT frame may be
    transformed in place (``x`` then holds its spectrum).
    """

    def __init__(self, x: np.ndarray, sources: Sequence[RadialTransfer | None],
                 targets: Sequence[RadialTransfer | None], p: float, *,
                 noise: float | NoiseSpectrum | Sequence[NoiseSpectrum] | None,
                 box: tuple[int, int, int, int], energy: float, wdt: np.dtype, name: str,
                 scratch: list[np.ndarray] | None = None, rows: RowBlocks | None = None,
                 value_range: float | None = None, pad: int | None = None, consume: bool = False) -> None:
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
        # Noise floor: FFT rounding (relative to the rms), plus the wrap-around a noise-free map's padding
        # leaves: at most (1 - energy) of the kernel's weight reaches a pixel from beyond its radius, and the
        # mirror images there differ from the true surroundings by about the map's spread (a constant map is
        # reflected exactly). A noisy map's padding leaves at most half its noise (pad_radius_px).
        floor = math.hypot(rounding_noise(rms, core.size, wdt), (1.0 - energy) * spread)
        # A noise per channel: spectra (a JPEG's), one for each output channel (labrig.analysis.translucency
        # passes the map's own noise, :meth:`labrig.analysis.photo_noise.JpegNoise.map_spectrum`, for each).
        per_channel: list[NoiseSpectrum] | None = None
        if isinstance(noise, (list, tuple)):
            if len(noise) != nchan or not all(isinstance(n, NoiseSpectrum) for n in noise):
                raise InputError(f"a noise per channel must be {nchan} NoiseSpectrum, got {noise!r}", name="noise")
            per_channel = list(noise)
            noise = per_channel[self.active[0]]
        if noise is None:
            sigma = estimate_noise(core) if min(core.shape) >= 4 else 0.0
        elif isinstance(noise, NoiseSpectrum):
            sigma = noise.sigma
        else:
            sigma = float(noise)  # type: ignore[arg-type]  # a number here (sequences were taken above)
            if not math.isfinite(sigma) or sigma < 0:
                raise InputError(f"noise must be a finite standard deviation >= 0, got {noise!r}", name="noise")
        sig_tot = math.hypot(sigma, floor)
        # what regularizes the kernels: the white noise and floor, or the spectrum with the floor added
        self.sig_tot: float | NoiseSpectrum = noise.plus_white(floor) if isinstance(noise, NoiseSpectrum) else sig_tot
        self.noises: list[float | NoiseSpectrum] = ([n.plus_white(floor) for n in per_channel] if per_channel
                                                    else [self.sig_tot] * nchan)

        # Signal spectrum, only where a channel deconvolves. Estimated on the unpadded core.
        spectrum = None
        stride = 1
        if any(sources[k] is not None for k in self.active):
            sub = core
            # A strided map (<= 250 k samples) has the same spectrum shape at pitch stride * p up to its
            # Nyquist frequency; the maps deconvolved here are source-blurred, so the signal's aliasing is
            # negligible; the noise's is not (a JPEG's is far from white): it is folded alike below.
            stride = max(1, int(math.ceil(math.sqrt(core.size / 250_000))))
            if stride > 1:
                sub = core[::stride, ::stride]
            spectrum = radial_power_spectrum(sub, p * stride, nbins=40, workers=FFT_WORKERS)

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
                # S_y = |H_s|^2 S_x + N(f): a spectrum's noise is taken per bin
                n_k = self.noises[k]
                # (on a strided map, the noise's power folded as the map's was: NoiseSpectrum.aliased)
                s_n = (np.sqrt(n_k.aliased(f, stride, p)) if isinstance(n_k, NoiseSpectrum) and pw.size
                       and np.any(pw > 0) else sig_tot)
                sig_model = strided_signal(fit_power_law(f, pw, cnt, src_k(f), s_n), stride)  # type: ignore[arg-type]
            self.signals.append(sig_model)
            if pad is None:
                if value_range is None:  # what the frame may hold: any value of the map (its box's context too)
                    value_range = float(np.max(x)) - float(np.min(x))
                radii.append(pad_radius_px(sources[k], targets[k], p, value_range=value_range, noise=self.noises[k],
                                           nsr=sig_model, energy=energy, max_px=max(x.shape), workers=FFT_WORKERS))
        self.r = max(radii) if pad is None else min(max(1, int(pad)), max(x.shape))
        sig_k = [sig_tot if per_channel is None else math.hypot(n.sigma, floor) for n in (per_channel or [None] * nchan)]
        self.info = [ChannelFilter(True, sig_k[k], None, 0) if k not in self.active
                     else ChannelFilter(False, sig_k[k], self.signals[k], self.r) for k in range(nchan)]

        win = _dct_window(x.shape, box, self.r) if DCT_FRAMES else None
        self.dct = win is not None
        if win is not None:
            # The DCT-II of the window is the DFT of its half-sample symmetric extension (period 2n), and a radial
            # kernel is even on either axis, so the product of the DCT with the kernel at k / (2 n p) and the
            # inverse DCT is the circular convolution of that extension (Martucci 1994, IEEE Trans. Signal
            # Process. 42:1038, the symmetric convolution of DCT-II data by a DCT-I-even filter): the exact
            # mirror frame, at the window's size, with no padding pass. Where the window ends inside the map
            # (a box with real context), what lies beyond its r of context is mirrored instead of wrapped.
            a0, a1, b0, b1 = win
            self.offset, self.shape = (y0 - a0, x0 - b0), (a1 - a0, b1 - b0)
            # ``consume``: the caller needs ``x`` no more once every channel is active (no channel returns it),
            # so the DCT may work in it: no spectrum-sized allocation, whose fresh pages would be faulted in
            self.spec = sfft.dctn(x[a0:a1, b0:b1], type=2, workers=FFT_WORKERS,
                                  overwrite_x=consume and len(self.active) == nchan)
            grid_shape = (2 * self.shape[0], 2 * self.shape[1])
        else:
            padded, self.offset, self.shape = _frame(x, box, self.r, scratch, rows)
            self.spec = sfft.rfft2(padded, workers=FFT_WORKERS)
            del padded
            grid_shape = self.shape
        self.grid_shape = grid_shape
        self.df = 1.0 / (32.0 * max(grid_shape) * p)  # table spacing: 1/32 of the grid's
        self.f_max = math.hypot(0.5 / p, 0.5 / p)
        self._buf: np.ndarray | None = None
        self._written: tuple[int, int] | None = None
        self._left = len(self.active)

    def kernel(self, k: int) -> np.ndarray:
        """Channel ``k``'s kernel grid (see :func:`~labrig.analysis.kernels.kernel_grid`), from the cache or designed now."""
        gkey = ("grid", self.sources[k], self.targets[k], self.signals[k], noise_key(self.noises[k]), self.df,
                self.grid_shape, self.wdt.str)
        kgrid = KERNEL_CACHE.get(gkey)
        if kgrid is None:
            tab = kernel_table(self.sources[k], self.targets[k], self.signals[k], self.noises[k], self.df, self.f_max)
            kgrid = kernel_grid(tab, self.grid_shape, self.p, self.df, gkey, self.wdt, self.rows)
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
            if self.dct:
                _apply_dct_kernel(buf, kgrid, buf, rows=self.rows)
                full = sfft.idctn(buf, type=2, workers=FFT_WORKERS, overwrite_x=True)
            else:
                _apply_kernel(buf, kgrid, buf, rows=self.rows)
                full = sfft.irfft2(buf, s=self.shape, workers=FFT_WORKERS, overwrite_x=True)
        else:
            if self._buf is None:
                self._buf = np.zeros(self.spec.shape, self.spec.dtype)  # calloc: pages outside the kernels' band are never touched
                self._written = (0, 0)
            buf = self._buf
            if self.dct:
                self._written = _apply_dct_kernel(self.spec, kgrid, buf, self._written, self.rows)
                full = sfft.idctn(buf, type=2, workers=FFT_WORKERS)  # buf kept: zero outside the band
            else:
                self._written = _apply_kernel(self.spec, kgrid, buf, self._written, self.rows)
                full = sfft.irfft2(buf, s=self.shape, workers=FFT_WORKERS)  # buf kept: zero outside the band
        del buf
        y0, y1, x0, x1 = self.box
        oy, ox = self.offset
        res = full[oy:oy + (y1 - y0), ox:ox + (x1 - x0)]
        if check and not all_finite(res):
            raise InputError(f"channel {k} produced non-finite values; the map's range exceeds {self.wdt}",
                             name=self.name)
        return res



def change_psf(
    image: np.ndarray,
    sources: Sequence[RadialTransfer | None],
    targets: Sequence[RadialTransfer | None],
    pixel_mm: float,
    *,
    noise: float | NoiseSpectrum | None = None,
    mask: np.ndarray | None = None,
    energy: float = 0.999,
    dtype: type | np.dtype | None = None,
    name: str = "image",
    pad: int | None = None,
) -> tuple[np.ndarray, list[ChannelFilter]]:
    """Filter one 2-D map into ``len(sources)`` channels, each from its source PSF to its target PSF.

    The map is framed once (by the largest kernel radius; see the module's docstring), transformed once (a
    DCT-II or ``rfft2``), multiplied by each channel's kernel and transformed back: one forward transform shared
    by all channels. A channel whose source equals
    its target is copied, not filtered.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        The map (linear intensity for physical blurring).
    sources, targets : sequence of RadialTransfer or None, length C
        Per output channel; ``None`` is a delta PSF.
    pixel_mm : float
        Pixel pitch, mm.
    noise : float, NoiseSpectrum or None
        Noise standard deviation of ``image`` (its units); ``None`` estimates it (:func:`estimate_noise`);
        0 means noise-free (only the rounding floor regularizes); a
        :class:`~labrig.analysis.kernels.NoiseSpectrum` gives it per frequency (and where the map holds no signal).
    mask : ndarray of bool, shape (H, W), optional
        Region of interest; only its bounding box (plus the kernel radius of real context) is processed and the
        rest of the output is a copy of the input.
    energy : float
        Fraction of the kernel's absolute sum kept inside the padding radius at most (the radius for a
        noise-free map; a noisy map is padded only as far as the kernel's tail reaches above its noise,
        :func:`~labrig.analysis.kernels.pad_radius_px`).
    dtype : float32 or float64, optional
        Working precision; default float32 for float32 input, else float64.
    name : str
        Name of the input used in error messages.
    pad : int, optional
        Padding radius (pixels) instead of the rule's (tests compare pads with it).

    Returns
    -------
    out : ndarray, shape (C, H, W), dtype ``dtype``
    info : list of ChannelFilter, length C
    """
    x = check_map(image, name)
    if len(sources) != len(targets) or len(sources) == 0:
        raise InputError("need one source and one target per channel (equal, non-empty lists)", name="sources")
    p = positive_length(pixel_mm, "pixel_mm")
    if not 0.5 < energy < 1.0:
        raise InputError(f"energy must lie in (0.5, 1), got {energy}", name="energy")
    wdt = np.dtype(dtype) if dtype is not None else (np.dtype(np.float32) if x.dtype == np.float32
                                                    else np.dtype(np.float64))
    if wdt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise InputError(f"working precision must be float32 or float64, got {wdt}", name="dtype")
    x = x.astype(wdt, copy=False)
    filtering = any(s != t for s, t in zip(sources, targets, strict=True))
    box = mask_box(mask, x.shape) if filtering else (0, x.shape[0], 0, x.shape[1])
    job = PSFChange(x, sources, targets, p, noise=noise, box=box, energy=energy, wdt=wdt, name=name, pad=pad)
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
    y = check_map(image, "image").astype(np.float64)
    if np.any(y < 0):
        raise InputError("Richardson-Lucy needs non-negative data; use deconvolve() for signed maps", name="image")
    p = positive_length(pixel_mm, "pixel_mm")
    sigma = estimate_noise(y) if noise is None else float(noise)
    h, w = y.shape
    # The exact mirror frame [y, flip(y)] on both axes: circular blur on it is the blur of the infinite mirror
    # extension, so the multiplicative updates meet no artificial edge.
    frame = np.block([[y, y[:, ::-1]], [y[::-1], y[::-1, ::-1]]])
    hgrid = source(frequency_radius(frame.shape, p))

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
