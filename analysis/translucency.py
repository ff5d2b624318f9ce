"""Component-aware control of skin translucency (Tsumura et al., "Image-Based Control of Skin Translucency").

Forward model. The diffuse image, normalized by the white reference, has per channel k the optical density
(Tsumura et al. 1999, JOSA A 16:2169, eq. 5; labrig docs/physics.md §2 "Density model")::

    d_k = -ln(diffuse_k / white_k) = c_M b_M,k + c_H b_H,k + c_S + e_k

Subsurface scattering blurs light, so it acts on linear quantities: the hemoglobin transmittance
``h_k = exp(-c_H b_H,k)`` and the shading ``s = exp(-c_S)`` (one map, the same in every channel) are
deconvolved with the source PSF of channel k and convolved with the target PSF of channel k; melanin (in the
thin epidermis, above the scattering) and the bias ``e`` are left alone::

    diffuse'_k = white_k exp(-(c_M b_M,k + e_k)) T_k[h_k] T_k[s],     T_k = (target_k PSF) o (source_k PSF)^-1

and the specular (surface) component is added back unchanged. With ``separation=None`` the whole diffuse
channel is transformed instead ("plain" method); :func:`plain_rgb_blur` is the paper's straw man, a blur of
the whole RGB photograph with the target PSF.

Component edits are given in labrig's just-noticeable differences (:mod:`labrig.analysis.jnd`). The PSFs
are :class:`PSFSpec` (:mod:`labrig.analysis.channel_psf`); kernels, padding and noise are the FFT engine's
(:mod:`labrig.analysis.deconvolution`). The PSF specs and the JND are re-exported here. What is left stays
whole (~630 lines): one pipeline, the density model (:func:`separate_with_basis`), the edits and the
row-blocked passes of :func:`change_translucency`, whose private helpers those steps share.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN_RGB, DEFAULT_MELANIN_RGB
from labrig.analysis.channel_psf import CHANNELS, PSFSpec, as_transfers, parse_psf_spec
from labrig.analysis.deconvolution import ChannelFilter, PSFChange, RowBlocks, change_psf
from labrig.analysis.jnd import JND, srgb_to_lab
from labrig.analysis.jnd import jnd_density_at as jnd_density
from labrig.analysis.maps import all_finite, mask_box
from labrig.errors import InputError

__all__ = [
    "B_DEFAULT",
    "MAX_BASIS_CONDITION",
    "PSFSpec",
    "parse_psf_spec",
    "as_transfers",
    "Components",
    "separate_with_basis",
    "jnd_density",
    "JND",
    "Edits",
    "TranslucencyResult",
    "change_translucency",
    "plain_rgb_blur",
    "srgb_to_lab",
]

#: Default basis, columns [b_M, b_H, (1,1,1)] (RGB rows): the Chiba group's public defaults (docs/physics.md §2).
B_DEFAULT = np.column_stack([DEFAULT_MELANIN_RGB, DEFAULT_HEMOGLOBIN_RGB, np.ones(3)])

#: Largest accepted condition number of the basis B. Above it the pigment maps are dominated by noise
#: (a density error delta maps to component errors up to cond(B) * delta) and the separation is refused.
MAX_BASIS_CONDITION = 1.0e4

#: Largest exponent range (natural-log units) of a centred linear component map; exp() of it stays far
#: inside float32 (max ~ e^88) with room for the kernels' gain.
_MAX_EXPONENT_RANGE = 60.0


# --------------------------------------------------------------------------------------------------------------
# Components
# --------------------------------------------------------------------------------------------------------------


class SeparationLike(Protocol):
    """What change_translucency needs from a pigment separation (labrig.analysis.separation's result)."""

    melanin: np.ndarray
    hemoglobin: np.ndarray
    shading: np.ndarray
    B: np.ndarray


@dataclass
class Components:
    """Pigment maps and basis. Maps (H, W) in density units (natural log); B (3, 3), columns [b_M b_H 1]."""

    melanin: np.ndarray
    hemoglobin: np.ndarray
    shading: np.ndarray
    B: np.ndarray


def check_basis(B: Any, name: str = "separation.B") -> np.ndarray:
    b = np.asarray(B, dtype=np.float64)
    if b.shape != (3, 3) or not np.all(np.isfinite(b)):
        raise InputError(f"the basis must be a finite 3x3 matrix (columns b_M, b_H, 1), got shape {b.shape}",
                         name=name)
    cond = float(np.linalg.cond(b))
    if not math.isfinite(cond) or cond > MAX_BASIS_CONDITION:
        raise InputError(f"the basis is nearly singular (condition number {cond:.3g} > {MAX_BASIS_CONDITION:g}):"
                         " b_M and b_H are almost parallel or lie near (1,1,1); re-run the separation on another"
                         " skin region or override the basis", name=name)
    return b


def _density(diffuse: np.ndarray, white: np.ndarray, dtype) -> tuple[np.ndarray, int]:
    """-ln(diffuse / white) per channel, shape (3, H, W); values below half a 16-bit count are floored and counted."""
    floor = white / 131070.0
    n_floor = 0
    d = np.empty((3,) + diffuse.shape[:2], dtype=dtype)
    for k in range(3):
        ch = diffuse[..., k]
        low = ch < floor[k]
        n_floor += int(np.count_nonzero(low))
        x = np.where(low, floor[k], ch).astype(dtype, copy=False) if low.any() else ch.astype(dtype, copy=False)
        np.log(x, out=d[k])
        np.subtract(math.log(white[k]), d[k], out=d[k])
    return d, n_floor


def separate_with_basis(diffuse: np.ndarray, B: np.ndarray = B_DEFAULT, *, white: Any = None) -> Components:
    """Pigment maps for a given basis: ``c = B^-1 d`` per pixel (Tsumura et al. 1999, eq. 6, bias e = 0).

    Parameters
    ----------
    diffuse : ndarray, shape (H, W, 3)
        Linear diffuse RGB.
    B : ndarray, shape (3, 3)
        Columns [b_M, b_H, (1,1,1)].
    white : float or (3,), optional
        White reference (default 1).

    Returns
    -------
    Components
    """
    dif = _check_rgb(diffuse, "diffuse")
    w = _white(white)
    b = check_basis(B, "B")
    d, _ = _density(dif, w, np.float64)
    c = np.tensordot(np.linalg.inv(b), d, axes=1)
    return Components(c[0], c[1], c[2], b)


@dataclass(frozen=True)
class Edits:
    """Component edits in JND units; positive adds pigment (melanin, hemoglobin) or shading density (darker)."""

    melanin: float = 0.0
    hemoglobin: float = 0.0
    shading: float = 0.0

    def is_zero(self) -> bool:
        return self.melanin == 0 and self.hemoglobin == 0 and self.shading == 0


# --------------------------------------------------------------------------------------------------------------
# Control
# --------------------------------------------------------------------------------------------------------------


@dataclass
class TranslucencyResult:
    """Output of :func:`change_translucency`.

    Attributes
    ----------
    image : ndarray (H, W, 3)
        Diffuse result plus specular, linear RGB (unclipped; may exceed white).
    diffuse : ndarray (H, W, 3)
        The changed diffuse component.
    components : dict of str to ndarray
        ``melanin`` (H, W) density (untouched, edits applied); ``hemoglobin`` (H, W, 3) and ``shading``
        (H, W, 3): the linear transmittances after the PSF change (component method only).
    method : str
        ``"components"`` or ``"plain"``.
    filters : dict of str to list of ChannelFilter
        Per processed map: what each channel's kernel did (skipped, noise, padding radius).
    jnd : JND or None
        Density per JND used for the edits.
    report : dict of str to int
        ``n_floored`` (pixels below half a 16-bit count, floored before the logarithm), ``n_above_white``,
        ``n_negative`` (result pixels < 0: deconvolution undershoot, left as is), ``n_nonfinite_outside_mask``.
    """

    image: np.ndarray
    diffuse: np.ndarray
    components: dict[str, np.ndarray]
    method: str
    filters: dict[str, list[ChannelFilter]] = field(default_factory=dict)
    jnd: JND | None = None
    report: dict[str, int] = field(default_factory=dict)


def _check_rgb(a: Any, name: str, *, allow_nan_outside: np.ndarray | None = None) -> np.ndarray:
    x = np.asarray(a)
    if x.ndim != 3 or x.shape[2] != 3 or min(x.shape[:2]) < 4:
        raise InputError(f"expected a linear RGB image of shape (H, W, 3), H, W >= 4; got {x.shape}", name=name)
    if not np.issubdtype(x.dtype, np.number) or np.iscomplexobj(x):
        raise InputError(f"expected real numbers, got dtype {x.dtype}", name=name)
    if np.issubdtype(x.dtype, np.floating):
        bad = None if all_finite(x) else ~np.all(np.isfinite(x), axis=2)
        if bad is not None and allow_nan_outside is not None:
            bad &= allow_nan_outside
        if bad is not None and bad.any():
            raise InputError(f"{int(bad.sum())} pixel(s) are NaN or Inf inside the processed region; mask them "
                             "out (mask=...) or fill them first", name=name)
    return x


def _white(white: Any) -> np.ndarray:
    w = np.ones(3) if white is None else np.broadcast_to(np.asarray(white, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InputError(f"white reference must be positive and finite per channel, got {white!r}", name="white")
    return w


def _map(a: Any, shape: tuple[int, int], name: str, dtype=np.float64) -> np.ndarray:
    m = np.asarray(a, dtype=dtype)
    if m.shape != shape:
        raise InputError(f"shape {m.shape} differs from the image's {shape}", name=name)
    return m


def _count_any(img: np.ndarray, level: np.ndarray, op, mask: np.ndarray | None) -> int:
    """Pixels where ``op(img[..., k], level[k])`` holds in any channel (inside ``mask``), by elementwise ORs."""
    hit = op(img[..., 0], level[0])
    for k in (1, 2):
        hit |= op(img[..., k], level[k])
    if mask is not None:
        hit &= mask
    return int(np.count_nonzero(hit))


def _apply_change(rows: RowBlocks, d: np.ndarray, res: np.ndarray, scale, comp: np.ndarray, *,
                  limits: bool = False) -> tuple[float, float] | None:
    """``d *= res`` and ``comp = res * scale`` in place, block by block (2-D views of one shape); with
    ``limits`` also the min and max of the new ``d`` (NaN if any value is NaN)."""

    def block(rs: slice) -> tuple[float, float] | None:
        dr = d[rs]
        np.multiply(dr, res[rs], out=dr)
        np.multiply(res[rs], scale, out=comp[rs])
        return (float(np.min(dr)), float(np.max(dr))) if limits else None

    parts = rows.run(block, *d.shape)
    if not limits:
        return None
    vals = [v for v in parts if v is not None]
    lo, hi = [v[0] for v in vals], [v[1] for v in vals]
    return (math.nan, math.nan) if any(math.isnan(v) for v in lo + hi) else (min(lo), max(hi))


def _min_max_sum(rows: RowBlocks, a: np.ndarray, total: bool = False) -> tuple[float, float, float]:
    """(min, max, sum or 0) of a 2-D map, one pass per thread; NaN and Inf reach the min or the max."""

    def block(rs: slice) -> tuple[float, float, float]:
        b = a[rs]  # the sum in the map's precision (pairwise): the mean only centres, any nearby value does
        return float(np.min(b)), float(np.max(b)), float(np.sum(b)) if total else 0.0

    parts = rows.run(block, *a.shape, whole=True)
    lo = [v[0] for v in parts]
    hi = [v[1] for v in parts]
    if any(math.isnan(v) for v in lo + hi):
        return math.nan, math.nan, math.nan
    return min(lo), max(hi), math.fsum(v[2] for v in parts)


def _count_planes(planes: np.ndarray, level: np.ndarray, op, mask: np.ndarray | None) -> int:
    """:func:`_count_any` on planes (3, H, W): contiguous compares; ``level`` compared in float64."""
    hit = op(planes[0], np.float64(level[0]))
    for k in (1, 2):
        hit |= op(planes[k], np.float64(level[k]))
    if mask is not None:
        hit &= mask
    return int(np.count_nonzero(hit))


def _context(c: np.ndarray, region: np.ndarray) -> np.ndarray:
    if region.all():
        return c
    inside = c[region]
    lo, hi = float(inside.min()), float(inside.max())
    return np.where(region, c, np.clip(np.nan_to_num(c, nan=float(inside.mean())), lo, hi))


def _is_spectral(noise: Any) -> bool:
    """A noise given per spatial frequency (:class:`labrig.analysis.photo_noise.JpegNoise`), not one white level."""
    return hasattr(noise, "map_spectrum") and hasattr(noise, "channel_spectrum")


def _change_components(work: np.ndarray, separation: SeparationLike, src: tuple, tgt: tuple, pixel_mm: float,
                       w: np.ndarray, m: np.ndarray | None, region: np.ndarray, noise: Any,
                       energy: float, wdt: np.dtype, edits: Edits, reference_rgb: Sequence[float] | None,
                       report: dict[str, int], filters: dict[str, list[ChannelFilter]]
                       ) -> tuple[np.ndarray, dict[str, np.ndarray], JND | None]:
    """The component method of :func:`change_translucency`: the result as planes (3, H, W), the components,
    the JND used. Elementwise work runs in cache-sized blocks on ``FFT_WORKERS`` threads."""
    rows = RowBlocks()
    try:
        return _components_on(rows, work, separation, src, tgt, pixel_mm, w, m, region, noise, energy, wdt, edits,
                              reference_rgb, report, filters)
    finally:
        rows.close()


def _components_on(rows: RowBlocks, work: np.ndarray, separation: SeparationLike, src: tuple, tgt: tuple,
                   pixel_mm: float, w: np.ndarray, m: np.ndarray | None, region: np.ndarray, noise: Any,
                   energy: float, wdt: np.dtype, edits: Edits, reference_rgb: Sequence[float] | None,
                   report: dict[str, int], filters: dict[str, list[ChannelFilter]]
                   ) -> tuple[np.ndarray, dict[str, np.ndarray], JND | None]:
    hw = work.shape[:2]
    B = check_basis(separation.B)
    c_h = _map(separation.hemoglobin, hw, "separation.hemoglobin", wdt)
    c_s = _map(separation.shading, hw, "separation.shading", wdt)
    c_m = _map(separation.melanin, hw, "separation.melanin", wdt)
    # One blocked pass per map: min and max are finite iff the map is (NaN and Inf reach them) and give its
    # range; the sum gives the mean the exponents are centred on.
    stats = {}
    for name, cm in (("melanin", c_m), ("hemoglobin", c_h), ("shading", c_s)):
        if m is None:
            lo, hi, tot = _min_max_sum(rows, cm, total=name != "melanin")
            stats[name] = (lo, hi, tot / cm.size)
        else:
            inside = cm[region]
            lo, hi = float(np.min(inside)), float(np.max(inside))
            stats[name] = (lo, hi, float(np.mean(inside, dtype=np.float64)))
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise InputError("NaN or Inf inside the processed region", name=f"separation.{name}")
    for name, scale in (("hemoglobin", float(np.max(np.abs(B[:, 1])))), ("shading", 1.0)):
        rng_ = (stats[name][1] - stats[name][0]) * scale
        if rng_ > _MAX_EXPONENT_RANGE:
            raise InputError(f"the map spans {rng_:.3g} density units (limit {_MAX_EXPONENT_RANGE:g}): the "
                             "separation is unusable (nearly parallel basis vectors?)", name=f"separation.{name}")
    box = mask_box(m, hw)
    y0, y1, x0, x1 = box
    bsl = (slice(y0, y1), slice(x0, x1))
    full_box = (y1 - y0, x1 - x0) == hw
    # The result, planar (3, H, W): first max(diffuse, floor), the diffuse values the density was taken of.
    # With the density d = -ln(max(diffuse, floor) / white) the untouched melanin-and-bias factor is
    #   white exp(-(d - b_H c_H - c_S)) = max(diffuse, floor) / (h s),   h = exp(-b_H c_H), s = exp(-c_S),
    # so the result is max(diffuse, floor) * T[h] / h * T[s] / s: no logarithm and no exponential of it.
    dplan = np.empty((3,) + hw, dtype=wdt)
    floor = w / 131070.0
    # Centre the exponents (the PSF change is linear, so a constant factor commutes with it).
    ch_mean, cs_mean = stats["hemoglobin"][2], stats["shading"][2]
    # Outside the mask the maps are context only: clipped to the region's range, non-finite -> the mean.
    ch_ctx = c_h if m is None else _context(c_h, region)
    cs_ctx = c_s if m is None else _context(c_s, region)
    spectral = _is_spectral(noise)  # a noise per frequency (a JPEG's, labrig.analysis.photo_noise.JpegNoise)
    sig_d = None if noise is None or spectral else float(noise)
    inv = np.linalg.inv(B)
    lin = np.empty(hw, dtype=wdt)  # the linear map being filtered (shading, then each hemoglobin channel)
    scratch: list[np.ndarray] = []  # one FFT frame buffer for the four maps
    # Without a mask the final check sees every pixel each channel's result reaches (it multiplies the
    # result); with one, each channel's box is checked where it is made.
    check = m is not None

    def noise_of(a: np.ndarray, gain: float, j: int, beta: float, channels: Sequence[int] = (0, 1, 2)) -> Any:
        if spectral:
            # component j's own noise spectrum in the linear map exp(-beta c_j) (beta times its mean per density):
            # the engine fits the map's signal as its observed spectrum less this noise (S_y = |H_s|^2 S_x + N), so
            # N must be the noise that spectrum holds. The noise as one channel's change shows it (the map's own
            # times v^T C v / v^T diag(C) v, below 1 where hemoglobin's and shading's noise anticorrelate) made
            # pure-noise bins read as signal (lambda ~ 0: issue 16, item 4; docs/physics.md section 10); the own
            # noise over-states what the image shows there, so it errs towards less sharpening
            scale = abs(beta) * float(np.mean(a if m is None else a[region]))
            return [noise.map_spectrum(B, j, scale, pixel_mm)] * len(channels)
        if sig_d is None or sig_d == 0:
            return sig_d
        return sig_d * gain * float(np.mean(a if m is None else a[region]))

    # Shading: one linear map, one forward FFT, three channel kernels.
    s_on = [src[k] != tgt[k] for k in range(3)]

    floor_w = [wdt.type(floor[k]) for k in range(3)]

    def shading(rs: slice) -> tuple[list[float], list[float]]:
        # s = exp(-(c_S - mean)); then, per block of the image read from memory once, the planes
        # max(diffuse, floor) / s (where the channel's shading changes), and their min and max before the
        # division (a min at the floor says some pixel may lie below it)
        ls = lin[rs]
        np.subtract(wdt.type(cs_mean), cs_ctx[rs], out=ls)
        np.exp(ls, out=ls)
        blk = work[rs]
        lo, hi = [], []
        for k in range(3):
            dk = dplan[k, rs]
            np.maximum(blk[..., k], floor_w[k], out=dk, casting="unsafe")
            lo.append(float(np.min(dk)))
            hi.append(float(np.max(dk)))
            if s_on[k]:
                np.divide(dk, ls, out=dk)
        return lo, hi

    parts = rows.run(shading, *hw)
    # the per-pixel counts (an OR over channels, on the input itself) only where a plane's min or max says
    # they may not be 0
    if any(max(v[1][k] for v in parts) > w[k] for k in range(3)):
        report["n_above_white"] = _count_any(work, w, np.greater, m)
    if any(min(v[0][k] for v in parts) <= floor_w[k] for k in range(3)):
        report["n_floored"] = _count_any(work, floor, np.less, m)
    # The range of each linear map (outside a mask its context is clipped to the region's range), which the
    # padding rule needs (the frame holds no value outside it): from the exponents' range, no pass.
    lo_s, hi_s = stats["shading"][:2]
    range_s = math.exp(cs_mean - lo_s) - math.exp(cs_mean - hi_s)
    job = PSFChange(lin, src, tgt, float(pixel_mm), noise=noise_of(lin, float(np.linalg.norm(inv[2])), 2, 1.0),
                     box=box, energy=energy, wdt=wdt, name="shading", scratch=scratch, rows=rows,
                     value_range=range_s, consume=full_box)  # lin is rewritten below, read again only off the box
    filters["shading"] = job.info
    s_out = np.empty((3,) + hw, dtype=wdt)  # the shading component T[s] exp(-mean c_S)
    s_scale = wdt.type(math.exp(-cs_mean))
    for k in range(3):
        if k in job.active:
            if not full_box:
                np.multiply(lin, s_scale, out=s_out[k])
            _apply_change(rows, dplan[k][bsl], job.channel(k, check=check), s_scale, s_out[k][bsl])
        else:
            np.multiply(lin, s_scale, out=s_out[k])
    del job
    filters["hemoglobin"] = []
    h_out = np.empty((3,) + hw, dtype=wdt)  # the hemoglobin component T[h] exp(-b_H mean c_H)
    limits: list[tuple[float, float] | None] = [None, None, None]  # of the finished planes
    for k in range(3):
        b, shift, h_on = wdt.type(-B[k, 1]), wdt.type(B[k, 1] * ch_mean), src[k] != tgt[k]

        def hemoglobin(rs: slice, k=k, b=b, shift=shift, h_on=h_on) -> None:
            # h = exp(-b_H (c_H - mean)), and the plane divided by it where the channel changes
            lh = lin[rs]
            np.multiply(ch_ctx[rs], b, out=lh)
            lh += shift
            np.exp(lh, out=lh)
            if h_on:
                np.divide(dplan[k, rs], lh, out=dplan[k, rs])

        rows.run(hemoglobin, *hw)
        job = PSFChange(lin, [src[k]], [tgt[k]], float(pixel_mm),
                         noise=noise_of(lin, float(np.linalg.norm(inv[1])) * abs(B[k, 1]), 1, float(B[k, 1]), (k,)),
                         box=box,
                         energy=energy, wdt=wdt, name=f"hemoglobin[{CHANNELS[k]}]", scratch=scratch,
                         rows=rows, value_range=abs(math.exp(-B[k, 1] * (stats["hemoglobin"][0] - ch_mean))
                                                    - math.exp(-B[k, 1] * (stats["hemoglobin"][1] - ch_mean))),
                         consume=full_box)
        filters["hemoglobin"] += job.info
        h_scale = wdt.type(math.exp(-B[k, 1] * ch_mean))
        if job.active:
            if not full_box:
                np.multiply(lin, h_scale, out=h_out[k])
            limits[k] = _apply_change(rows, dplan[k][bsl], job.channel(0, check=check), h_scale, h_out[k][bsl],
                                      limits=full_box)
        else:
            np.multiply(lin, h_scale, out=h_out[k])
        del job
    jnd = None
    if not edits.is_zero():
        ref = (np.asarray(reference_rgb, dtype=np.float64) if reference_rgb is not None
               else np.mean(work[region] / w, axis=0))
        jnd = JND.for_colour(B, np.clip(ref, 1e-6, None))
        dm, dh, ds = (jnd.density(c, getattr(edits, c)) for c in ("melanin", "hemoglobin", "shading"))
        shift3 = dm * B[:, 0] + dh * B[:, 1] + ds * B[:, 2]
        for k in range(3):
            dplan[k] *= wdt.type(math.exp(-shift3[k]))
        c_m = c_m + dm
    components = {"melanin": c_m, "hemoglobin": np.moveaxis(h_out, 0, -1), "shading": np.moveaxis(s_out, 0, -1)}
    if m is None:
        # NaN and Inf reach a plane's min or max; the negatives are counted only if the min says there are some
        if not edits.is_zero():
            limits = [None, None, None]
        mm = [v if v is not None else _min_max_sum(rows, dplan[k])[:2] for k, v in enumerate(limits)]
        finite = all(math.isfinite(v[0]) and math.isfinite(v[1]) for v in mm)
        report["n_negative"] = _count_planes(dplan, np.zeros(3), np.less, m) if finite and min(
            v[0] for v in mm) < 0 else 0
    else:
        finite = all(bool(np.all(np.isfinite(p[region]))) for p in dplan)
        report["n_negative"] = _count_planes(dplan, np.zeros(3), np.less, m)
    if not finite:
        raise InputError("the result is not finite: the PSF change amplified the data past the working precision; "
                         "use dtype=float64 or a less extreme target", name="target")
    return dplan, components, jnd


def change_translucency(
    diffuse: np.ndarray,
    specular: np.ndarray | None,
    separation: SeparationLike | None,
    source: Any,
    target: Any,
    pixel_mm: float,
    *,
    white: Any = None,
    mask: np.ndarray | None = None,
    noise: Any = None,
    edits: Edits | None = None,
    reference_rgb: Sequence[float] | None = None,
    energy: float = 0.999,
    dtype: type | np.dtype | None = None,
) -> TranslucencyResult:
    """Change the skin's PSF from ``source`` to ``target``, component-aware (or plain with no separation).

    Parameters
    ----------
    diffuse : ndarray, shape (H, W, 3)
        Linear diffuse RGB (same scale as ``white``).
    specular : ndarray, shape (H, W, 3) or (H, W), or None
        Linear specular component, added back unchanged.
    separation : object with ``melanin``, ``hemoglobin``, ``shading`` (H, W) and ``B`` (3, 3), or None
        Pigment maps in density units computed from ``-ln(diffuse / white)`` (e.g.
        ``labrig.analysis.separation``'s result or :func:`separate_with_basis`). None: the plain method.
    source, target : PSFSpec, RadialTransfer, or 3 RadialTransfers (None = delta)
        PSFs per channel R, G, B. A channel with ``source == target`` is skipped.
    pixel_mm : float
        Pixel pitch on the skin, mm.
    white : float or (3,), optional
        White reference (default 1).
    mask : ndarray of bool, shape (H, W), optional
        Skin region. Only its bounding box is filtered, and only mask pixels change; NaN/Inf outside it are
        tolerated (copied, counted in ``report``).
    noise : float, JpegNoise or None
        Noise of the density (= relative noise of ``diffuse``), propagated to each map; None estimates each
        map's noise from itself; 0 = noise-free. A :class:`labrig.analysis.photo_noise.JpegNoise` gives the noise
        per spatial frequency instead (the 3x3 density covariance of each band, through ``B^-1`` to each
        component's map), and, for subsampled chroma, the share of each map that holds no signal.
    edits : Edits, optional
        Component shifts in JND units.
    reference_rgb : (3,), optional
        Colour at which the JND is evaluated (default: the mean of ``diffuse / white`` over the mask).
    energy : float
        Kernel energy that sets the padding radius (see :func:`~labrig.analysis.deconvolution.change_psf`).
    dtype : float32 or float64, optional
        Working precision; default float32 for float32 input, else float64.

    Returns
    -------
    TranslucencyResult
    """
    m: np.ndarray | None = None
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.ndim != 2:
            raise InputError(f"mask must be (H, W), got shape {m.shape}", name="mask")
        if m.shape == np.shape(diffuse)[:2] and m.all():
            m = None  # the skin fills the frame: the unmasked path, which gives the same result, faster
    dif = _check_rgb(diffuse, "diffuse", allow_nan_outside=m)
    hw = dif.shape[:2]
    if m is not None and m.shape != hw:
        raise InputError(f"mask shape {m.shape} differs from the image's {hw}", name="mask")
    wdt = np.dtype(dtype) if dtype is not None else (np.dtype(np.float32) if dif.dtype == np.float32
                                                    else np.dtype(np.float64))
    w = _white(white)
    src = as_transfers(source)
    tgt = as_transfers(target)
    report = {"n_floored": 0, "n_above_white": 0, "n_negative": 0, "n_nonfinite_outside_mask": 0}
    work = dif
    if m is not None:
        outside_bad = ~np.all(np.isfinite(dif), axis=2) & ~m if np.issubdtype(dif.dtype, np.floating) else None
        if outside_bad is not None and outside_bad.any():
            report["n_nonfinite_outside_mask"] = int(outside_bad.sum())
            work = np.where(outside_bad[..., None], w, dif)  # neutral filler: density 0, never in the output
    spec_arr = None
    if specular is not None:
        spec_arr = np.asarray(specular)
        if spec_arr.shape == hw:
            spec_arr = spec_arr[..., None]
        if spec_arr.shape not in (hw + (1,), hw + (3,)):
            raise InputError(f"shape {spec_arr.shape} matches neither (H, W) nor (H, W, 3)", name="specular")
        bad = ~np.all(np.isfinite(spec_arr), axis=2)
        if m is not None:
            bad &= m
        if bad.any():
            raise InputError(f"{int(bad.sum())} pixel(s) are NaN or Inf; fill or mask them", name="specular")
    region = m if m is not None else np.broadcast_to(True, hw)  # all pixels, no memory
    edits = edits or Edits()
    filters: dict[str, list[ChannelFilter]] = {}
    components: dict[str, np.ndarray] = {}
    jnd = None

    planes: np.ndarray | None = None  # the result as planes (3, H, W) where the method made it so
    if separation is None:
        if not edits.is_zero():
            raise InputError("component edits need a pigment separation; pass separation=...", name="edits")
        report["n_above_white"] = _count_any(work, w, np.greater, m)
        out = np.empty(hw + (3,), dtype=wdt)
        filters["diffuse"] = []
        for k in range(3):
            ch = work[..., k]
            if _is_spectral(noise):  # channel k's density noise spectrum, in units of the channel
                sig = noise.channel_spectrum(k, float(np.mean(ch[region])), float(pixel_mm))
            else:
                sig = None if noise is None else float(noise) * float(np.mean(ch[region]))
            res, info = change_psf(ch, [src[k]], [tgt[k]], pixel_mm, noise=sig, mask=m, energy=energy,
                                   dtype=wdt, name=f"diffuse[{CHANNELS[k]}]")
            out[..., k] = res[0]
            filters["diffuse"] += info
        method = "plain"
    else:
        planes, components, jnd = _change_components(work, separation, src, tgt, float(pixel_mm), w, m, region,
                                                     noise, energy, wdt, edits, reference_rgb, report, filters)
        method = "components"

    if planes is not None:
        out = np.moveaxis(planes, 0, -1)  # (H, W, 3) view of the planar result, checked and counted already
        if m is not None:
            out = np.where(m[..., None], out, dif.astype(wdt, copy=False))
    else:
        finite = all_finite(out) if m is None else bool(np.all(np.isfinite(out[region])))
        report["n_negative"] = _count_any(out, np.zeros(3), np.less, m)
        if m is not None:
            out = np.where(m[..., None], out, dif.astype(wdt, copy=False))
        if not finite:
            raise InputError("the result is not finite: the PSF change amplified the data past the working "
                             "precision; use dtype=float64 or a less extreme target", name="target")
    image = out if spec_arr is None else out + spec_arr.astype(wdt, copy=False)
    return TranslucencyResult(image=image, diffuse=out, components=components, method=method, filters=filters,
                              jnd=jnd, report=report)


def plain_rgb_blur(
    image: np.ndarray,
    target: Any,
    pixel_mm: float,
    *,
    mask: np.ndarray | None = None,
    energy: float = 0.999,
    dtype: type | np.dtype | None = None,
) -> np.ndarray:
    """The paper's straw man: blur every channel of the whole photograph with the target PSF.

    Parameters
    ----------
    image : ndarray, shape (H, W, 3)
        Linear RGB (diffuse plus specular).
    target : PSFSpec, RadialTransfer or 3 RadialTransfers
    pixel_mm : float
    mask, energy, dtype
        As in :func:`change_translucency`.

    Returns
    -------
    ndarray, shape (H, W, 3)
    """
    img = _check_rgb(image, "image")
    tgt = as_transfers(target)
    wdt = np.dtype(dtype) if dtype is not None else (np.dtype(np.float32) if img.dtype == np.float32
                                                    else np.dtype(np.float64))
    out = np.empty(img.shape, dtype=wdt)
    for k in range(3):
        out[..., k] = change_psf(img[..., k], [None], [tgt[k]], pixel_mm, mask=mask, energy=energy, dtype=wdt,
                                 name=f"image[{CHANNELS[k]}]")[0][0]
    if mask is not None:
        out = np.where(np.asarray(mask, dtype=bool)[..., None], out, img.astype(wdt, copy=False))
    return out
