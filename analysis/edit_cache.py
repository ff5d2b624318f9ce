"""The skin edit of :func:`labrig.analysis.skin_edit.edit_skin`, kept ready for interactive changes: what a
change of the basis, of the target PSF or of the JND edits leaves unchanged is computed once and reused.

:class:`SkinEditCache` holds one image (a preview level of the app) and gives, for a basis ``B``, a target
PSF (with its gain cap) and JND edits, the image ``edit_skin`` gives for them, by the same operations in the
same order except for two transforms that compute the same sums faster (tested equal to ``edit_skin`` to 1e-12
relative; 2e-15 measured on the app's astronaut previews, where the committed replica was bit for bit): the
kernel-radius probes' rings from a DCT-I of the probe's quarter, and an exact mirror frame of a map of slow
FFT lengths as the DCT-II frame it equals (see :func:`_rings` and ``_channels``). It stays one module (~950
lines) for that reason: each cached step sits beside the step of ``edit_skin`` and ``change_translucency`` it
mirrors, so that the two are read, and changed, together. What each change costs:

- **JND edits**: ``change_translucency`` multiplies each channel of the changed image by
  ``exp(-(dm b_M + dh b_H + ds 1))_k`` after every filter, and ``edit_skin`` folds the same factor into the mean
  it restores, so the edited image of a JND setting is the cached JND-free change times a factor per channel,
  then the mean restoration and the blend: elementwise work on the box, no FFT (the JND steps of a basis are
  found with the basis). The same factor cancels in the mean restoration but for itself, so the image of every
  JND setting is ``A + f W`` (:meth:`SkinEditCache.compose_parts`), which the app's page composes itself.
- **Target PSF or gain cap**: the maps, their noise, their signal spectra and fitted power laws do not depend
  on the target; what does is each channel's kernel, the padding radius (the engine's rule:
  ``kernel_radius_px``, or ``pad_radius_px`` where the engine has it), the padded frame (forward spectra are
  kept per frame, and every radius past half the map gives the same mirror frame), and the six inverse FFTs.
  The radius is computed by the engine's operations with the target-independent parts of its probes cached
  (the ring index, frequency grid, source transfer, noise-to-signal ratio and smoothing; tested equal to the
  engine's on scaled, sharpened and capped targets), and a map's remaining channels are not probed once one
  radius reaches half the map (the frame is then the mirror frame whatever they give).
- **Basis**: the densities ``d``, the box, the noise and the skin's light are kept; the components
  ``c = B^-1 d``, their fill, the four linear maps and everything downstream are redone. The components are
  linear in ``d`` (``c = B^-1 d``), so their spectra would be a 3x3 mix of the densities' spectra; but the PSF
  acts on the *linear* maps ``s = exp(-c_S)`` and ``h_k = exp(-b_H,k c_H)`` (Tsumura et al.; change_translucency),
  whose spectra are not linear in ``d``, and each map's noise and signal spectrum (which set its kernel) change
  with it. A mix of cached spectra would be the first-order approximation ``exp(-x) ~ 1 - x`` of the centred
  exponents, not the edit: on the app's 1 MP astronaut preview they have standard deviations 0.2 to 0.45 and
  the approximation is off by a median 1 to 7 % of the map (by far more on dark hair and eyebrows); so a
  basis change costs the fill, four forward and six inverse FFTs and the radii. The fill itself is linear in
  ``d`` (fixed weights) and could be done once in density space, ``B^-1 fill(d)``, but push_pull_fill runs its
  pyramid in float32: that differs from ``fill(B^-1 d)`` by up to 4e-6 on components of range 8.7 (the 1 MP
  astronaut), float32's rounding and not float64's, so it is not done (the fill is 18 ms of a basis change).
  What a basis change still shares with the others, all the same values: the source's and target's transfers
  on the kernel tables' frequencies (:func:`_tabled`), the radial spectra's window and bins
  (:func:`_radial_power`), the probes' kernels made at their distinct frequencies (:func:`_rings`); the JND
  reference colour is made with the JND steps on their thread. On the 1 MP astronaut at load 10 these took the
  edit and its JND parts from 60 to 49 ms of CPU (x1.24; 0.25 MP: 31 -> 24 ms, x1.30), the module as it was and as
  it is alternated in one process on distinct bases; left: the fill 6-7, the maps' spectra 5, the probes 5, the
  tables 4, the ten transforms (two maps on padded rfft2 frames up to 486 x 486, two on DCT-II frames) and
  products 11-14.

Pure: no I/O. Module-level caches hold the radii's probe parts and results (keyed by the exact arguments);
the kernel grids are the engine's, in :data:`labrig.analysis.kernels.KERNEL_CACHE`. Any input ``edit_skin``
would refuse (a nearly singular basis, a map out of range, a non-finite result) is handed to ``edit_skin``
itself, so the error is the same.
"""

from __future__ import annotations

import inspect
import math
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft as sfft

from labrig.analysis import deconvolution as _dc
from labrig.analysis import kernels as _kernels
from labrig.analysis.channel_psf import as_transfers
from labrig.analysis.fill import push_pull_fill
from labrig.analysis.jnd import JND
from labrig.analysis.kernels import (
    KERNEL_CACHE,
    RadialTransfer,
    change_gain,
    kernel_grid,
    kernel_table,
    round_key,
    wiener_lambda,
)
from labrig.analysis.maps import check_map
from labrig.analysis.skin import SkinMap
from labrig.analysis.skin_edit import MAX_GAIN, capped_targets, edit_skin, regularization_noise, skin_bbox
from labrig.analysis.spectra import (
    estimate_noise,
    fit_power_law,
    frequency_radius,
    rounding_noise,
)
from labrig.analysis.translucency import MAX_BASIS_CONDITION, Components, Edits, change_translucency
from labrig.errors import InputError

__all__ = ["SkinEditCache", "probe_radius_px", "probe_pad_px", "PAD_RULE"]

#: change_translucency's kernel energy (its default, which edit_skin uses).
ENERGY = 0.999
#: change_translucency's largest exponent range of a centred linear map.
_MAX_EXPONENT_RANGE = 60.0


class _Fallback(Exception):
    """This input is one edit_skin refuses or treats specially: run edit_skin itself."""


# ------------------------------------------------------------------------------------------------ the radius


@dataclass
class _Probe:
    """The target-independent parts of one ``kernel_radius_px`` probe (pitch ``q``), on the probe's
    ``fy >= 0, fx >= 0`` quarter where the probe is even-sized (see :func:`_rings`), else on its rfft2 grid."""

    fr: np.ndarray
    smooth: np.ndarray | None  # a coarse probe's smoothing at the distinct frequencies ``unique``
    rr: np.ndarray
    unique: np.ndarray  # the distinct values of fr (the probe is square: fr[i, j] = fr[j, i], and even in fy)
    index: np.ndarray  # fr = unique[index]
    mult: np.ndarray | None = None  # quarter: how many probe pixels each quarter sample stands for (1, 2 or 4)


_PROBES: OrderedDict[tuple, _Probe] = OrderedDict()
_EVALS: OrderedDict[tuple, np.ndarray] = OrderedDict()
_RINGS: OrderedDict[tuple, np.ndarray] = OrderedDict()
_RADII: OrderedDict[tuple, tuple] = OrderedDict()


#: The replica's self-check, per working dtype: its first change may differ from the engine's (same dtype) by at
#: most this fraction of the planes' largest value, else the engine runs every change. float64: the export's
#: operations (1e-12; 2e-15 measured). float32, a preview for display only: the two paths round differently
#: (6e-7 of full scale measured on the 1 MP astronaut against the float64 engine), and 1e-5 in linear light moves
#: an 8-bit sRGB code by at most 1e-5 * 12.92 * 255 = 0.03 (sRGB's steepest slope, IEC 61966-2-1's 12.92).
CHECK_TOLERANCE = {np.dtype(np.float64): 1e-12, np.dtype(np.float32): 1e-5}
#: Transforms of fewer points than this run on one thread. A preview's transforms are small (the 1 MP astronaut's
#: skin box is 266 x 265, a probe's quarter 257^2: 0.5 to 2 ms each), and splitting them over the engine's
#: FFT_WORKERS threads bought nothing at load 4-5 on 2 CPUs (a basis change 134 -> 130 ms, a drag's step 80 -> 68
#: ms, medians alternated in one run) and cost at load 8 (250 -> 191 ms, 163 -> 94 ms). Results do not depend on
#: the threads (pocketfft splits whole 1-D transforms among them).
SMALL_FFT = 1 << 19


def _workers(points: int) -> int:
    return 1 if points < SMALL_FFT else _dc.FFT_WORKERS


#: Guards the module's caches (two caches on two threads may probe at once; a race costs a recomputation).
_LOCK = threading.Lock()


def _lru_get(store: OrderedDict, key: Any) -> Any:
    with _LOCK:
        return store.get(key)


def _lru_put(store: OrderedDict, key: Any, value: Any, limit: int) -> None:
    with _LOCK:
        store[key] = value
        store.move_to_end(key)
        while len(store) > limit:
            store.popitem(last=False)


def _probe(pixel_mm: float, m: int, probe: int) -> _Probe:
    key = (pixel_mm, m, probe)
    hit = _lru_get(_PROBES, key)
    if hit is None:
        q = pixel_mm * m
        fr = frequency_radius((probe, probe), q)
        mult = None
        if probe % 2 == 0:
            # rows 0..probe/2 are fy = 0..-probe/2 (fftfreq's row probe/2 is -1/(2q)): the quarter, exactly as the
            # full grid holds it (fr is even in fy bit for bit: fftfreq's i and -i give the same square)
            half = probe // 2
            fr = fr[: half + 1]
            yy, xx = np.indices((half + 1, half + 1))
            rr = np.rint(np.hypot(yy, xx)).astype(np.int64).ravel()
            # offsets -half..half-1 of the shifted probe: 0 and -half once, every other |offset| twice
            one = np.full(half + 1, 2.0)
            one[0] = one[half] = 1.0
            mult = (one[:, None] * one[None, :]).ravel()
        else:
            yy, xx = np.indices((probe, probe))
            rr = np.rint(np.hypot(yy - probe // 2, xx - probe // 2)).astype(np.int64).ravel()
        # as kernel_radius_px smooths a coarse probe (labrig.analysis.kernels)
        unique, index = np.unique(fr, return_inverse=True)
        smooth = np.exp(-2.0 * (math.pi * q * unique) ** 2) if m > 1 else None  # at the distinct frequencies
        hit = _Probe(fr, smooth, rr, unique, index.reshape(fr.shape), mult)
        _lru_put(_PROBES, key, hit, 16)
    return hit


def _eval(t: RadialTransfer, pixel_mm: float, m: int, probe: int, pr: _Probe) -> np.ndarray:
    """``t`` at a probe's distinct frequencies ``pr.unique`` (``t(fr)`` is this at ``pr.index``)."""
    key = (t, pixel_mm, m, probe)
    hit = _lru_get(_EVALS, key)
    if hit is None:
        hit = t(pr.unique)
        _lru_put(_EVALS, key, hit, 64)
    return hit


def _lambda(nsr: Any, noise: float, pixel_mm: float, m: int, probe: int, f: np.ndarray) -> np.ndarray:
    """wiener_kernel's noise-to-signal ratio at a probe's distinct frequencies ``f`` (a map's, whatever the
    target)."""
    key = (nsr, noise, pixel_mm, m, probe)
    hit = _lru_get(_EVALS, key)
    if hit is None:
        hit = np.asarray(np.broadcast_to(wiener_lambda(nsr, noise, f), f.shape), dtype=np.float64)
        if np.any(hit < 0) or not np.all(np.isfinite(hit)):
            raise InputError("noise-to-signal ratio must be finite and >= 0", name="noise_to_signal")
        _lru_put(_EVALS, key, hit, 64)
    return hit


def _rings(source: RadialTransfer | None, target: RadialTransfer | None, pixel_mm: float, m: int, probe: int,
           nsr: Any, noise: float, cap: tuple | None, workers: int) -> np.ndarray:
    """The ring sums of ``|k|`` on probe ``m``, as kernel_radius_px (and pad_radius_px) form them: the
    kernel ``wiener_kernel(fr, source, target, wiener_lambda(nsr, noise, fr))`` operation for operation,
    smoothed on a coarse probe, transformed back, ``|k|`` summed over rings.

    The kernel is made at the probe's distinct frequencies and then spread over the probe: every step is
    elementwise in ``fr`` (the transfers, the ratio, the smoothing; change_gain's value where both transfers
    underflowed is the one at the highest frequency where one has not, the same frequency either way), so the
    values are the same, for about half the points (the quarter is symmetric about its diagonal): 1.6 -> 1.0 ms
    per probe at load 10, four probes per basis change."""
    key = (source, target, nsr, noise, pixel_mm, m, probe)
    hit = _lru_get(_RINGS, key)
    if hit is not None:
        return hit
    pr = _probe(pixel_mm, m, probe)
    fu = pr.unique
    if target is None:
        ht = np.ones_like(fu)
    elif cap is not None:  # capped_targets' min(H_t, g H_s), from the cached transfers
        t_raw, s_raw, g = cap
        ht = np.minimum(_eval(t_raw, pixel_mm, m, probe, pr), g * _eval(s_raw, pixel_mm, m, probe, pr))
    else:
        ht = _eval(target, pixel_mm, m, probe, pr)
    if source is None:
        ku = ht
    else:
        hs = _eval(source, pixel_mm, m, probe, pr)
        lam = _lambda(nsr, noise, pixel_mm, m, probe, fu)
        ku = change_gain(ht, hs, lam, None, fu)
    if pr.smooth is not None:
        ku = ku * pr.smooth
    kf = ku[pr.index]
    if pr.mult is not None:
        # kf is real and even in fy and fx, so its inverse rfft2 is even about 0 on both axes and, on the quarter
        # 0..probe/2, the DCT-I of kf's quarter over probe^2 (a DCT-I of N/2 + 1 samples is the DFT of their even
        # extension of period N: scipy.fft.dct, type I): a quarter of the points (0.5 ms against 4.5 for the
        # 512^2 inverse rfft2), and |k|'s ring sums count each quarter pixel for the 1, 2 or 4 probe pixels it
        # stands for. The same sums as kernel_radius_px's to rounding (tests/app/test_edit_cache.py: the sums to
        # 1e-12, the radii equal; 9720 cases of target, gain, pitch, noise and cap checked equal when written).
        k = sfft.dctn(kf, type=1, workers=workers)
        ring: np.ndarray = np.bincount(pr.rr, weights=np.abs(k).ravel() * pr.mult) / float(probe * probe)
    else:
        k = sfft.irfft2(kf, s=(probe, probe), workers=workers)
        ring = np.bincount(pr.rr, weights=np.abs(sfft.fftshift(k)).ravel())
    _lru_put(_RINGS, key, ring, 32)
    return ring


def _probe_rings(source: RadialTransfer | None, target: RadialTransfer | None, pixel_mm: float, nsr: Any,
                 noise: float, energy: float, probe: int, max_px: int | None, cap: tuple | None,
                 workers: int) -> tuple[int, int, np.ndarray | None]:
    """kernel_radius_px's probes, as the engine runs them: (the energy radius, the last probe's factor ``m``,
    and that probe's absolute mass of ``|k|`` beyond each ring where it resolved the radius, else None)."""
    key = (source, target, nsr, noise, pixel_mm, energy, probe, max_px)
    hit = _lru_get(_RADII, key)
    if hit is not None:
        return hit
    r_mm = 0.0
    m = 1
    outside: np.ndarray | None = None
    for m in (1, 4, 16, 64, 256):
        ring = _rings(source, target, pixel_mm, m, probe, nsr, noise, cap, workers)
        total = ring.sum()
        cum = np.cumsum(ring) / total
        r = int(np.searchsorted(cum, energy)) + 1
        r_mm = r * pixel_mm * m
        if r < probe // 3:
            outside = (1.0 - cum) * total
            break
        if max_px is not None and r_mm / pixel_mm >= max_px:
            break
    out = max(1, int(math.ceil(r_mm / pixel_mm)))
    if max_px is not None:
        out = min(out, int(max_px))
    res = (out, m, outside)
    _lru_put(_RADII, key, res, 512)
    return res


#: The transfers' values on the kernel tables' frequencies (kernel_table's ``f = 0, df, 2 df, ...``: one array per
#: frame size), which no basis changes; keyed by (transfer, length, last frequency), the array itself compared.
_VALUES: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()


def _tabled(t: RadialTransfer | None) -> RadialTransfer | None:
    """``t`` with its values on a frequency array seen before taken from :data:`_VALUES`: equal to ``t`` (a
    RadialTransfer compares and hashes by name and parameters, so kernel_table's cache keys are the same) and
    the same values, bit for bit (those ``t`` gave for an equal array). A basis change makes six kernel tables
    (the maps' signal spectra change), each evaluating the source twice and the target once on ~12 000
    frequencies at 1 MP: 5 ms of the diffusion model's transfers per change at load 8, now looked up."""
    if t is None:
        return None

    def func(f: np.ndarray, t: RadialTransfer = t) -> np.ndarray:
        key = (t, f.shape, float(f.flat[-1]) if f.size else 0.0)
        hit = _lru_get(_VALUES, key)
        if hit is not None and np.array_equal(hit[0], f):
            return hit[1].copy()
        v = t(f)
        _lru_put(_VALUES, key, (f.copy(), v.copy()), 96)
        return v

    return RadialTransfer(t.name, t.params, func)


def probe_radius_px(source: RadialTransfer | None, target: RadialTransfer | None, pixel_mm: float, *,
                    nsr: Any = None, noise: float = 0.0, energy: float = ENERGY, probe: int = 512,
                    max_px: int | None = None, cap: tuple[RadialTransfer, RadialTransfer, float] | None = None,
                    workers: int | None = None) -> int:
    """:func:`labrig.analysis.kernels.kernel_radius_px`, computed by the same operations with the parts that do
    not depend on the target cached (the probes' ring index and frequency grid, the source's transfer on them,
    the noise-to-signal ratio, the smoothing of a coarse probe). Its results are kept here, keyed by the exact
    arguments (the engine's own cache is neither read nor written: its keys are its own).

    ``cap``: ``(raw target, source, max_gain)`` when ``target`` is :func:`capped_targets`' ``min(H_t, g H_s)``:
    its values are formed from the cached transfers exactly as the capped transfer forms them."""
    if source == target:
        return 0
    return _probe_rings(source, target, pixel_mm, nsr, noise, energy, probe, max_px, cap,
                        _workers(probe * probe // 4) if workers is None else workers)[0]


def probe_pad_px(source: RadialTransfer | None, target: RadialTransfer | None, pixel_mm: float, *,
                 value_range: float, noise: float, nsr: Any = None, energy: float = ENERGY, probe: int = 512,
                 max_px: int | None = None, cap: tuple[RadialTransfer, RadialTransfer, float] | None = None,
                 workers: int | None = None) -> int:
    """:func:`labrig.analysis.kernels.pad_radius_px` (the engine's padding rule where it has one: the kernel's
    tail mass beyond the pad times the map's range at most a fraction of its noise, between a floor and the
    energy radius), from the same probes as :func:`probe_radius_px`."""
    if source == target:
        return 0
    fraction, floor_px = _kernels.PAD_NOISE_FRACTION, _kernels.PAD_FLOOR_PX  # type: ignore[attr-defined]
    r_energy, m, outside = _probe_rings(source, target, pixel_mm, nsr, noise, energy, probe, max_px, cap,
                                        _workers(probe * probe // 4) if workers is None else workers)
    if r_energy <= floor_px or not (noise > 0) or outside is None:
        return r_energy
    if not (value_range > 0):
        return int(floor_px)
    tail = fraction * noise / value_range
    i = int(np.searchsorted(-outside, -tail))
    r_px = int(math.ceil((i + 1) * m))
    return min(r_energy, max(int(floor_px), r_px))


#: Whether the FFT engine pads by the noise rule (labrig.analysis.kernels.pad_radius_px, with the map's value
#: range) or by the energy radius alone.
PAD_RULE = hasattr(_kernels, "pad_radius_px") and "value_range" in inspect.signature(_dc.PSFChange).parameters


# ------------------------------------------------------------------------------------------------ one map


def _frame_plan(n: int, r: int) -> tuple[int, int, bool]:
    """deconvolution's frame along one axis for the whole map (box = the map): (pad before, size, mirror)."""
    if n + 2 * r >= 2 * n:
        return 0, 2 * n, True
    return r, sfft.next_fast_len(n + 2 * r, real=True), False


def _smooth_len(n: int) -> bool:
    """``n`` has no prime factor above 11 (the engine's test for a DCT frame of that length)."""
    for f in (2, 3, 5, 7, 11):
        while n % f == 0:
            n //= f
    return n == 1


@dataclass
class _Map:
    """One linear map being filtered (the shading, or one channel's hemoglobin transmittance) and what
    :class:`labrig.analysis.deconvolution.PSFChange` computes of it that no target changes."""

    x: np.ndarray
    sources: list
    sig_tot: float
    spectrum: tuple | None
    value_range: float  # the range of the map's values (the padding rule's R)
    stride: int = 1  # the spectrum's sample stride (deconvolution.strided_signal)
    signals: dict[int, Any] = field(default_factory=dict)
    spectra: OrderedDict = field(default_factory=OrderedDict)  # frame plan -> (shape, offset, rfft2 of the frame)

    def signal(self, k: int) -> Any:
        if k not in self.signals:
            src = self.sources[k]
            if src is None or self.spectrum is None:
                self.signals[k] = None
            else:
                f, pw, cnt = self.spectrum
                self.signals[k] = _dc.strided_signal(fit_power_law(f, pw, cnt, src(f), self.sig_tot), self.stride)
        return self.signals[k]

    def forward(self, r: int) -> tuple[tuple[int, int], tuple[int, int], np.ndarray]:
        """The frame for radius ``r`` and its rfft2, kept per frame (every radius past half the map gives the
        same mirror frame); ``r = -1``: the DCT-II of the map (the engine's DCT frame of a whole map)."""
        h, w = self.x.shape
        if r < 0:
            hit = self.spectra.get("dct")
            if hit is None:
                hit = ((h, w), (0, 0), sfft.dctn(self.x, type=2, workers=_workers(self.x.size)))
                _lru_put(self.spectra, "dct", hit, 2)
            return hit
        (py, ny, _), (px, nx, _) = _frame_plan(h, r), _frame_plan(w, r)
        plan = (py, ny, px, nx)
        hit = self.spectra.get(plan)
        if hit is not None:
            self.spectra.move_to_end(plan)
            return hit
        # half-sample symmetric reflection, as deconvolution's frame (np.pad's "symmetric", tested equal)
        frame = np.pad(self.x, ((py, ny - py - h), (px, nx - px - w)), mode="symmetric")
        spec = sfft.rfft2(frame, workers=_workers(frame.size))
        hit = ((ny, nx), (py, px), spec)
        _lru_put(self.spectra, plan, hit, 2)
        return hit


_BINS: OrderedDict[tuple, tuple] = OrderedDict()


def _radial_power(image: np.ndarray, pixel_mm: float, nbins: int, workers: int) -> tuple:
    """:func:`labrig.analysis.spectra.radial_power_spectrum` (Hann window), by its operations, with what depends on
    the map's shape alone kept (the window, the frequency radius, each sample's bin, the bins' counts and mean
    frequencies): the same values. Each of a basis change's four maps takes one (2.5 -> 1.6 ms at load 10)."""
    y = check_map(image, "image").astype(np.float64)
    shape = y.shape
    key = (shape, pixel_mm, nbins)
    hit = _lru_get(_BINS, key)
    if hit is None:
        wy = np.hanning(shape[0] + 2)[1:-1]
        wx = np.hanning(shape[1] + 2)[1:-1]
        norm = float(np.mean(wy**2) * np.mean(wx**2))
        fr = frequency_radius(shape, pixel_mm)
        # spectra._bin_radial's bins
        edges = np.geomspace(2.0 / (min(shape) * pixel_mm), 0.5 / pixel_mm, nbins + 1)
        idx = np.searchsorted(edges, fr.ravel()) - 1
        ok = (idx >= 0) & (idx < nbins)
        counts = np.bincount(idx[ok], minlength=nbins).astype(np.float64)
        fsum = np.bincount(idx[ok], weights=fr.ravel()[ok], minlength=nbins)
        keep = counts > 0
        hit = (wy, wx, norm, idx[ok], ok, counts, keep, fsum[keep] / counts[keep])
        _lru_put(_BINS, key, hit, 8)
    wy, wx, norm, io, ok, counts, keep, f = hit
    y = y - y.mean()
    y = y * wy[:, None] * wx[None, :]
    spec = np.abs(sfft.rfft2(y, workers=workers)) ** 2 / (y.size * norm)
    psum = np.bincount(io, weights=spec.ravel()[ok], minlength=nbins)
    return f, psum[keep] / counts[keep], counts[keep]


def _new_map(x: np.ndarray, sources: list, noise: float | None, wdt: np.dtype, p: float,
             value_range: float) -> _Map:
    """PSFChange's noise floor, noise and signal spectrum of ``x`` (box = the whole map)."""
    core = x
    sample = core[:: max(1, core.shape[0] // 512), :: max(1, core.shape[1] // 512)].astype(np.float64)
    rms = float(np.sqrt(np.mean(np.square(sample))))
    spread = float(np.std(sample))
    floor = math.hypot(rounding_noise(rms, core.size, wdt), (1.0 - ENERGY) * spread)
    if noise is None:
        sigma = estimate_noise(core) if min(core.shape) >= 4 else 0.0
    else:
        sigma = float(noise)
        if not math.isfinite(sigma) or sigma < 0:
            raise _Fallback
    sig_tot = math.hypot(sigma, floor)
    spectrum = None
    stride = 1
    if any(s is not None for s in sources):
        sub = core
        stride = max(1, int(math.ceil(math.sqrt(core.size / 250_000))))
        if stride > 1:
            sub = core[::stride, ::stride]
        spectrum = _radial_power(sub, p * stride, 40, _workers(sub.size))
    return _Map(x, sources, sig_tot, spectrum, value_range, stride=stride)


# ------------------------------------------------------------------------------------------------ the cache


@dataclass
class _Basis:
    """What a basis fixes: the filled components, the image they make, the maps and the JND."""

    b: np.ndarray
    cf: np.ndarray  # (3, h, w) the filled components
    filled: np.ndarray
    white: np.ndarray  # (3,) the white level the reference colour is in units of
    lin_s: np.ndarray
    lin_h: list[np.ndarray]
    base: np.ndarray  # (3, h, w) max(filled, floor)
    stats: dict  # change_translucency's (min, max, mean) of each component map
    shading: _Map | None = None
    hemoglobin: list[_Map | None] = field(default_factory=lambda: [None, None, None])
    jnd: Future | None = None  # JND.for_colour of the basis at the skin's mean colour, found in the background
    _ref: np.ndarray | None = None

    def ref(self) -> np.ndarray:
        """change_translucency's JND reference colour: the filled image's mean over the box in units of the white
        (its operations). Made with the JND steps, on their thread (3.4 ms on the 1 MP box at load 8), not before
        the preview."""
        if self._ref is None:
            hw = self.filled.shape[:2]
            self._ref = np.mean(self.filled[np.broadcast_to(True, hw)] / self.white, axis=0)
        return self._ref

    def jnd_steps(self) -> JND:
        """The basis' JND steps at the skin's mean colour (change_translucency's JND.for_colour)."""
        return JND.for_colour(self.b, np.clip(self.ref(), 1e-6, None))


def _mix(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``np.tensordot(a, m, axes=1)`` for ``a`` (h, w, 3) and ``m`` (3, 3), bit for bit (edit_skin's product:
    one BLAS matrix product of the pixels, the same per pixel whatever the rows; tested equal), in blocks of
    rows: one product of all the pixels is split over OpenBLAS's threads, which on a loaded machine waited
    25-35 ms for each other where the product itself takes 0.3 ms."""
    a = np.ascontiguousarray(a)
    out = np.empty(a.shape[:-1] + (m.shape[1],))
    step = max(1, 4096 // max(1, a.shape[1]))
    for r in range(0, a.shape[0], step):
        np.dot(a[r:r + step].reshape(-1, a.shape[-1]), m, out=out[r:r + step].reshape(-1, m.shape[1]))
    return out


def _min_max_sum(rows: Any, a: np.ndarray) -> tuple[float, float, float]:
    """change_translucency's one-pass (min, max, sum) of a map, on the same row blocks (one per thread of the
    engine's RowBlocks, whose ``fsum`` of the blocks' sums this reproduces), here one after the other in this
    thread: a map of the app's box takes 0.1 ms per pass, less than a thread's hand-off on a loaded machine."""

    def block(rs: slice) -> tuple[float, float, float]:
        b = a[rs]
        return float(np.min(b)), float(np.max(b)), float(np.sum(b))

    n = a.shape[0]
    cut = [round(i * n / rows.workers) for i in range(rows.workers + 1)]
    parts = [block(slice(i, j)) for i, j in zip(cut[:-1], cut[1:], strict=True) if j > i]
    lo, hi = [v[0] for v in parts], [v[1] for v in parts]
    if any(math.isnan(v) for v in lo + hi):
        return math.nan, math.nan, math.nan
    return min(lo), max(hi), math.fsum(v[2] for v in parts)


class SkinEditCache:
    """``edit_skin(rgb, skin, source, target, pixel_mm, basis=B, density_noise=..., edits=..., max_gain=...)``
    for one image and source PSF, with what each kind of change leaves unchanged kept (see the module's
    docstring). ``edit(B, target, edits, max_gain).image`` is what ``edit_skin`` returns for them.

    Parameters are :func:`~labrig.analysis.skin_edit.edit_skin`'s (with ``jpeg_noise``, a JPEG's noise per
    frequency, the changes are the engine's: the replica models a white level only); ``keep``: how many (basis, target) changes
    and bases are kept (least recently used dropped); ``spectra_bytes``: the most memory the kept forward
    spectra take (a basis' four maps hold one or two frames' spectra each). One caller at a time (the app
    holds its state's lock); the module's shared caches are guarded."""

    def __init__(self, rgb: np.ndarray, skin: SkinMap | np.ndarray, source: Any, pixel_mm: float, *,
                 density_noise: np.ndarray | float | None = None, white: np.ndarray | None = None,
                 margin: int = 8, dtype: Any = np.float64, keep: int = 6,
                 spectra_bytes: int = 192 * 2**20, replica: bool = True, jpeg_noise: Any = None) -> None:
        self.rgb, self.skin, self.source, self.pixel_mm = rgb, skin, source, float(pixel_mm)
        self.jpeg_noise = jpeg_noise
        self.density_noise, self.white_arg, self.margin = density_noise, white, margin
        self.wdt = np.dtype(dtype)
        self.keep = keep
        self.spectra_bytes = spectra_bytes
        #: Whether changes run through the replica of the engine's steps (fast) or the engine itself: the
        #: replica unless it did not reproduce the engine's first change.
        self.replica = replica
        self.checked = False
        x = np.asarray(rgb, dtype=np.float64)
        if x.ndim != 3 or x.shape[2] != 3:
            raise InputError(f"expected an (H, W, 3) colour image, got shape {x.shape}", name="image")
        if isinstance(skin, SkinMap):
            weight = np.asarray(skin.weight, dtype=np.float64)
            w_ill = skin.white if white is None else np.asarray(white, dtype=np.float64)
        else:
            weight = np.asarray(skin, dtype=np.float64)
            w_ill = np.ones(3) if white is None else np.asarray(white, dtype=np.float64)
        self.ok = True
        try:
            if weight.shape != x.shape[:2] or not (np.all(np.isfinite(weight)) and weight.min() >= 0
                                                   and weight.max() <= 1):
                raise _Fallback
            usable = (weight > 0) & np.all(np.isfinite(x), axis=2) & np.all(x > 0, axis=2)
            if not usable.any() or min(x.shape[:2]) < 4:
                raise _Fallback
        except _Fallback:
            self.ok = False
            return
        weight = np.where(usable, weight, 0.0)
        r0, r1, c0, c1 = self.box = skin_bbox(weight, margin)
        self.x = x
        self.xb, self.wb, ub = x[r0:r1, c0:c1], weight[r0:r1, c0:c1], usable[r0:r1, c0:c1]
        self.w_ill = w_ill
        # edit_skin's regularization: the white level (the replica's noise), or a JPEG's noise per frequency, which
        # the replica does not model: its changes are the engine's then (JND edits stay elementwise)
        self.reg, self.noise = regularization_noise(density_noise, self.box, ub, jpeg_noise)
        if jpeg_noise is not None:
            self.replica = False
        self.full_box = bool(np.all(self.wb == 1.0))
        if min(self.xb.shape[:2]) < 4:
            self.ok = False
            return
        with np.errstate(divide="ignore", invalid="ignore"):
            self.d = -np.log(np.where(ub[..., None], self.xb, 1.0) / w_ill)
        self.expected = np.einsum("hw,hwc->c", self.wb, self.xb)
        self.src = as_transfers(source)
        self.w = np.broadcast_to(np.asarray(w_ill, dtype=np.float64), (3,)).copy()
        self._bases: OrderedDict[tuple, _Basis] = OrderedDict()
        self._changes: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._rows = _dc.RowBlocks()
        self._jnd_pool: ThreadPoolExecutor | None = None
        self._jnd_last: _Basis | None = None

    def close(self) -> None:
        """Stop the threads (row blocks, JND steps)."""
        if self.ok:
            self._rows.close()
            if self._jnd_pool is not None:
                self._jnd_pool.shutdown()

    # -------------------------------------------------------------------------------------------- public
    def edit(self, basis: np.ndarray, target: Any, *, edits: Edits | None = None,
             max_gain: float = MAX_GAIN) -> np.ndarray:
        """The edited image (same shape as ``rgb``): ``edit_skin(...).image`` for this basis (columns
        ``[b_M, b_H, 1]``), target PSF, JND edits and gain cap."""
        b = np.asarray(basis, dtype=np.float64)
        try:
            if not self.ok:
                raise _Fallback
            return self._edit(b, target, edits, max_gain)
        except _Fallback:
            return edit_skin(self.rgb, self.skin, self.source, target, self.pixel_mm, basis=b,
                             density_noise=self.density_noise, white=self.white_arg, edits=edits,
                             margin=self.margin, max_gain=max_gain, jpeg_noise=self.jpeg_noise, dtype=self.wdt).image

    def compose_parts(self, basis: np.ndarray, target: Any, *, max_gain: float = MAX_GAIN,
                      base: bool = True) -> tuple[np.ndarray | None, np.ndarray] | None:
        """``(A, W)``, each shaped as ``rgb``, with ``edit(basis, target, edits=E, max_gain).image`` equal to
        ``A + f(E) W`` for every JND setting ``E`` (to rounding), ``f(E)_k = exp(-(dm b_M + dh b_H + ds 1)_k)``
        with ``dm, dh, ds`` the JND steps of :meth:`jnd_steps` times the settings.

        Why it holds: a JND edit multiplies channel ``k`` of the JND-free change ``P`` and of the skin's mean
        light it restores by the same ``f_k``, so the restored change ``f_k P_k expected_k / sum(w P_k)`` is
        ``f_k Q_k``, and the blend with the input ``x`` by the skin weight ``w`` is ``(1 - w) x + w f_k Q_k``:
        ``A = (1 - w) x`` (``x`` outside the box) does not depend on the basis, ``W = w Q`` on no JND setting.
        The page composes a JND change from them (docs/app.md). ``base`` False: ``A`` is None (not computed). None
        where ``edit`` runs ``edit_skin`` itself (an input it refuses or treats specially)."""
        b = np.asarray(basis, dtype=np.float64)
        if not self.ok or not (max_gain >= 1.0):
            return None
        try:
            bs = self._basis(b)
            planes = self._change(bs, target, max_gain)
        except _Fallback:
            return None
        p = np.array(np.moveaxis(planes, 0, -1), dtype=np.float64)
        wb = self.wb
        total = np.einsum("hw,hwc->c", wb, p)
        if not np.all(total > 1e-300):  # _edit's floor of the sum: not a scale there
            return None
        p *= self.expected / total
        r0, r1, c0, c1 = self.box
        w = np.zeros_like(self.x)
        wv = w[r0:r1, c0:c1]
        if self.full_box:
            wv[...] = p
        else:
            np.multiply(p, wb[..., None], out=wv)
            wv[wb == 0] = 0.0
        if not base:
            return None, w
        a = self.x.copy()
        a[r0:r1, c0:c1] = 0.0 if self.full_box else (1.0 - wb[..., None]) * self.xb
        return a, w

    def jnd_future(self, basis: np.ndarray) -> Future | None:
        """The JND steps ``edit`` uses for this basis, as a Future of a :class:`~labrig.analysis.jnd.JND`: the one
        the JND thread runs after the basis' first preview, or one found now if there is none; None where
        ``edit`` runs ``edit_skin`` itself. Call it as ``edit`` is called (one caller at a time); wait for the
        result outside that caller's lock. A Future dropped for a later basis raises CancelledError: ask again."""
        b = np.asarray(basis, dtype=np.float64)
        if not self.ok:
            return None
        try:
            bs = self._basis(b)
        except _Fallback:
            return None
        if bs.jnd is None or bs.jnd.cancelled():
            bs.jnd = Future()
            bs.jnd.set_result(bs.jnd_steps())
        return bs.jnd

    # -------------------------------------------------------------------------------------------- stages
    def _basis(self, b: np.ndarray) -> _Basis:
        key = tuple(b.ravel())
        hit = self._bases.get(key)
        if hit is not None:
            self._bases.move_to_end(key)
            return hit
        if b.shape != (3, 3) or not np.all(np.isfinite(b)):
            raise _Fallback
        cond = float(np.linalg.cond(b))
        if not math.isfinite(cond) or cond > MAX_BASIS_CONDITION:
            raise _Fallback
        wdt, rows = self.wdt, self._rows
        # edit_skin: components, their push-pull fill, and the image they make
        c = np.moveaxis(_mix(self.d, np.linalg.inv(b).T), -1, 0)
        cf = push_pull_fill(c, self.wb)
        filled = self.xb if self.full_box else self.w_ill * np.exp(-_mix(np.moveaxis(cf, 0, -1), b.T))
        if not np.all(np.isfinite(filled)):
            raise _Fallback
        hw = filled.shape[:2]
        # change_translucency (component method, no mask): the maps' ranges and means
        c_m, c_h, c_s = (np.asarray(cf[i], dtype=wdt) for i in range(3))
        stats = {}
        for name, cm in (("melanin", c_m), ("hemoglobin", c_h), ("shading", c_s)):
            lo, hi, tot = _min_max_sum(rows, cm)
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise _Fallback
            stats[name] = (lo, hi, tot / cm.size)
        for name, scale in (("hemoglobin", float(np.max(np.abs(b[:, 1])))), ("shading", 1.0)):
            if (stats[name][1] - stats[name][0]) * scale > _MAX_EXPONENT_RANGE:
                raise _Fallback
        ch_mean, cs_mean = stats["hemoglobin"][2], stats["shading"][2]
        floor = self.w / 131070.0
        base = np.empty((3,) + hw, dtype=wdt)
        for k in range(3):
            np.maximum(filled[..., k], wdt.type(floor[k]), out=base[k], casting="unsafe")
        lin_s = np.empty(hw, dtype=wdt)
        np.subtract(wdt.type(cs_mean), c_s, out=lin_s)
        np.exp(lin_s, out=lin_s)
        lin_h = []
        for k in range(3):
            lh = np.empty(hw, dtype=wdt)
            np.multiply(c_h, wdt.type(-b[k, 1]), out=lh)
            lh += wdt.type(b[k, 1] * ch_mean)
            np.exp(lh, out=lh)
            lin_h.append(lh)
        out = _Basis(b.copy(), cf, filled, self.w, lin_s, lin_h, base, stats)
        _lru_put(self._bases, key, out, self.keep)
        return out

    def _trim_spectra(self, keep: _Map) -> None:
        """Drop kept forward spectra beyond :attr:`spectra_bytes`: the least recent bases' first, then the
        other maps' older frames (``keep``, the map in use, keeps its newest)."""
        maps = [m for bs in self._bases.values() for m in (bs.shading, *bs.hemoglobin) if m is not None]
        total = sum(v[2].nbytes for m in maps for v in m.spectra.values())
        for m in maps:  # oldest basis first
            while total > self.spectra_bytes and m.spectra and not (m is keep and len(m.spectra) == 1):
                total -= m.spectra.popitem(last=False)[1][2].nbytes

    def _noise_of(self, a: np.ndarray, gain: float) -> float | None:
        sig_d = self.noise
        if sig_d is None or sig_d == 0:
            return sig_d
        return sig_d * gain * float(np.mean(a))

    def _map(self, bs: _Basis, which: str, k: int) -> _Map:
        inv = np.linalg.inv(bs.b)
        if which == "shading":
            if bs.shading is None:
                # change_translucency's value range of the map, from the exponents' range
                lo, hi, mean = bs.stats["shading"]
                bs.shading = _new_map(bs.lin_s, list(self.src),
                                      self._noise_of(bs.lin_s, float(np.linalg.norm(inv[2]))), self.wdt,
                                      self.pixel_mm, math.exp(mean - lo) - math.exp(mean - hi))
            return bs.shading
        mh = bs.hemoglobin[k]
        if mh is None:
            lo, hi, mean = bs.stats["hemoglobin"]
            bk = bs.b[k, 1]
            mh = bs.hemoglobin[k] = _new_map(bs.lin_h[k], [self.src[k]],
                                             self._noise_of(bs.lin_h[k], float(np.linalg.norm(inv[1])) * abs(bk)),
                                             self.wdt, self.pixel_mm,
                                             abs(math.exp(-bk * (lo - mean)) - math.exp(-bk * (hi - mean))))
        return mh

    def _channels(self, mp: _Map, tgts: list, caps: list, active: list[int]) -> dict[int, np.ndarray]:
        """PSFChange's channels of one map: radius, frame, kernels, inverse FFTs (the box = the map)."""
        p = self.pixel_mm
        h, w = mp.x.shape
        # The frame is the only use of the radius r = max over the channels: once 2 r >= max(h, w) both axes
        # take the exact mirror frame whatever the other channels' radii (deconvolution's _axis_plan), so
        # they need not be probed; where the engine frames a whole map of fast lengths (no prime factor above
        # 11) by its DCT-II, no radius is needed at all.
        dct = bool(getattr(_dc, "DCT_FRAMES", False)) and _smooth_len(h) and _smooth_len(w)
        r = -1 if dct else 0
        for k in [] if dct else active:
            if PAD_RULE:
                rk = probe_pad_px(mp.sources[k], tgts[k], p, value_range=mp.value_range, noise=mp.sig_tot,
                                  nsr=mp.signal(k), energy=ENERGY, max_px=max(h, w), cap=caps[k])
            else:
                rk = probe_radius_px(mp.sources[k], tgts[k], p, nsr=mp.signal(k), noise=mp.sig_tot, energy=ENERGY,
                                     max_px=max(h, w), cap=caps[k])
            r = max(r, rk)
            if 2 * r >= max(h, w):
                break
        if not dct and _frame_plan(h, r)[2] and _frame_plan(w, r)[2]:
            # The exact mirror frame (2h, 2w) on both axes: its circular convolution on the map is the DCT-II
            # frame's (deconvolution's DCT frames, Martucci 1994: DCT-II data times a kernel even on both axes
            # at k / (2 n p), the same kernel grid), which the engine takes only for fast lengths; here for any
            # (266 x 265, the app's 1 MP skin box: 1.6 ms for the forward and one inverse transform against 11
            # ms for the rfft2 pair of 532 x 530 = 2^2 7 19 x 2 5 53). The same values up to the FFTs' rounding.
            dct, r = True, -1
        shape, (oy, ox), spec = mp.forward(r)
        self._trim_spectra(mp)
        ny = shape[0]
        grid_shape = (2 * shape[0], 2 * shape[1]) if dct else shape  # a DCT-II's frequencies k / (2 n p)
        df = 1.0 / (32.0 * max(grid_shape) * p)
        f_max = math.hypot(0.5 / p, 0.5 / p)
        out = {}
        for k in active:
            sig = mp.signal(k)
            gkey = ("grid", mp.sources[k], tgts[k], sig, round_key(mp.sig_tot), df, grid_shape, self.wdt.str)
            kg = KERNEL_CACHE.get(gkey)
            if kg is None:
                tab = kernel_table(_tabled(mp.sources[k]), _tabled(tgts[k]), sig, mp.sig_tot, df, f_max)
                kg = kernel_grid(tab, grid_shape, p, df, gkey, self.wdt)
            buf = np.zeros(spec.shape, spec.dtype)
            if dct:  # the kernel's fy >= 0, fx >= 0 quarter on the DCT grid, zero outside its band
                ry, rx = min(kg.shape[0], shape[0]), min(kg.shape[1], shape[1])  # type: ignore[union-attr]
                np.multiply(spec[:ry, :rx], kg[:ry, :rx], out=buf[:ry, :rx])  # type: ignore[index]
                full = sfft.idctn(buf, type=2, workers=_workers(buf.size), overwrite_x=True)
            else:
                ry, rx = kg.shape  # type: ignore[union-attr]
                np.multiply(spec[:ry, :rx], kg, out=buf[:ry, :rx])
                lo = max(ny // 2 + 1, ny - ry + 1)  # rows lo.. take the kernel's half-row ny - row
                if lo < ny:
                    np.multiply(spec[lo:, :rx], kg[ny - np.arange(lo, ny)], out=buf[lo:, :rx])
                full = sfft.irfft2(buf, s=shape, workers=_workers(2 * buf.size), overwrite_x=True)
            out[k] = full[oy:oy + h, ox:ox + w]
        return out

    def _change(self, bs: _Basis, target: Any, max_gain: float) -> np.ndarray:
        """change_translucency's planes (3, h, w) for this basis and target, before any JND edit."""
        tgt = capped_targets(self.source, target, max_gain)
        raw = as_transfers(target)
        key = (tuple(bs.b.ravel()), tuple(tgt))
        hit = self._changes.get(key)
        if hit is not None:
            self._changes.move_to_end(key)
            return hit
        if not self.replica:
            dplan = self._engine_change(bs, tgt)
        else:
            dplan = self._replica_change(bs, tgt, raw, max_gain)
            if not self.checked:
                # once per cache: the replica must give the engine's planes (it follows the engine's code; an
                # engine changed since would show here), else the engine runs every change from now on
                ref = self._engine_change(bs, tgt)
                self.checked = True
                tol = CHECK_TOLERANCE.get(self.wdt, 1e-12)
                if not float(np.max(np.abs(dplan - ref))) <= tol * float(np.max(np.abs(ref))):
                    self.replica = False
                    dplan = ref
        _lru_put(self._changes, key, dplan, self.keep)
        return dplan

    def _engine_change(self, bs: _Basis, tgt: tuple) -> np.ndarray:
        """The JND-free change by the engine itself (change_translucency as edit_skin calls it): the planes."""
        sep = Components(melanin=bs.cf[0], hemoglobin=bs.cf[1], shading=bs.cf[2], B=bs.b)
        ch = change_translucency(bs.filled, None, sep, self.source, tgt, self.pixel_mm, white=self.w_ill,
                                 noise=self.reg, edits=None, dtype=self.wdt)
        return np.moveaxis(ch.image, -1, 0)

    def _replica_change(self, bs: _Basis, tgt: tuple, raw: tuple, max_gain: float) -> np.ndarray:
        """The JND-free change by the replica of the engine's steps, with their target-independent parts kept."""
        src = self.src
        caps = [None if (src[k] is None or raw[k] is None or not np.isfinite(max_gain))
                else (raw[k], src[k], float(max_gain)) for k in range(3)]
        on = [src[k] != tgt[k] for k in range(3)]
        dplan = bs.base.copy()
        for k in range(3):
            if on[k]:
                np.divide(dplan[k], bs.lin_s, out=dplan[k])
        active = [k for k in range(3) if on[k]]
        if active:
            res = self._channels(self._map(bs, "shading", 0), list(tgt), caps, active)
            for k in active:
                np.multiply(dplan[k], res[k], out=dplan[k])
        for k in range(3):
            if not on[k]:
                continue
            np.divide(dplan[k], bs.lin_h[k], out=dplan[k])
            res = self._channels(self._map(bs, "hemoglobin", k), [tgt[k]], [caps[k]], [0])
            np.multiply(dplan[k], res[0], out=dplan[k])
        if not np.all(np.isfinite(dplan)):
            raise _Fallback
        return dplan

    def _edit(self, b: np.ndarray, target: Any, edits: Edits | None, max_gain: float) -> np.ndarray:
        if not (max_gain >= 1.0):
            raise _Fallback
        bs = self._basis(b)
        planes = self._change(bs, target, max_gain)
        wdt = self.wdt
        expected = self.expected
        if edits is not None and not edits.is_zero():
            if bs.jnd is None:
                bs.jnd = Future()
                bs.jnd.set_result(bs.jnd_steps())
            jnd = bs.jnd.result()
            dm, dh, ds = (jnd.density(c, getattr(edits, c)) for c in ("melanin", "hemoglobin", "shading"))
            shift3 = dm * b[:, 0] + dh * b[:, 1] + ds * b[:, 2]
            planes = planes.copy()
            for k in range(3):
                planes[k] *= wdt.type(math.exp(-shift3[k]))
            expected = expected * np.exp(-(dm * b[:, 0] + dh * b[:, 1] + ds * b[:, 2]))
        # edit_skin: the skin's mean light restored, then the blend with the input in linear light
        edited = np.array(np.moveaxis(planes, 0, -1), dtype=np.float64)
        xb, wb = self.xb, self.wb
        wb3 = wb[..., None]
        gain = expected / np.maximum(np.einsum("hw,hwc->c", wb, edited), 1e-300)
        edited *= gain
        if not self.full_box:
            edited -= xb
            edited *= wb3
            edited += xb
            np.copyto(edited, xb, where=wb3 == 0)
        r0, r1, c0, c1 = self.box
        out = self.x.copy()
        out[r0:r1, c0:c1] = edited
        if bs.jnd is None:
            # the JND steps of this basis (about 30 root-findings of a colour difference, 25 ms): found on a thread
            # of their own while this preview is sent and shown, so a JND change that follows is elementwise only
            if self._jnd_pool is None:
                self._jnd_pool = ThreadPoolExecutor(1, thread_name_prefix="labrig-jnd")
            # a handle dragged makes a basis per frame: the steps of one whose turn has not come are dropped (found
            # when asked for), so they do not queue up and hold the interpreter while the next previews are made
            last = self._jnd_last
            if last is not None and last.jnd is not None and last.jnd.cancel():
                last.jnd = None
            bs.jnd = self._jnd_pool.submit(bs.jnd_steps)
            self._jnd_last = bs
        return out
