"""Edit only the skin: the translucency change of :func:`labrig.analysis.translucency.change_translucency`
applied to the skin of a real image, with everything else left as it was.

Steps (one code path for the Python API, ``labrig translucency``, the demo and the app):

1. Densities ``d = -ln(x / white)`` on the usable skin (weight > 0 of a :class:`~labrig.analysis.skin.SkinMap`;
   dark and saturated pixels carry weight 0 and are never used). Their components ``c = B^-1 d`` in the
   chosen basis (``B = [b_M b_H 1]``, docs/physics.md §2).
2. The components are filled into the rest of the skin's bounding box by push-pull
   (:mod:`labrig.analysis.fill`), weighted by the skin weight, so the kernels pull no hair or backdrop
   colour into the skin and push no skin colour out.
3. The change runs on the filled image of the box plus a margin (FFTs only over that).
4. The skin's mean colour is restored (both PSFs conserve light, H(0) = 1; the skin's edge does not), and
   the result is blended with the input in linear light, ``out = w edit + (1 - w) in``: where the weight is
   0 the output is the input, bit for bit.

Sharpening (a target PSF narrower than the source) is regularized by the density noise of the input
(:mod:`labrig.analysis.photo_noise`), so it delivers the change only up to the frequency where the image
holds signal above its noise: one white level, or for a JPEG its noise per spatial frequency and component
(:class:`~labrig.analysis.photo_noise.JpegNoise`, chosen by :func:`regularization_noise`). A photograph has no
PP/PS split: its specular sheen is treated as diffuse.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.analysis.deconvolution import RadialTransfer
from labrig.analysis.fill import push_pull_fill
from labrig.analysis.photo_noise import JpegNoise
from labrig.analysis.skin import SkinMap
from labrig.analysis.translucency import (
    Components,
    Edits,
    TranslucencyResult,
    as_transfers,
    change_translucency,
    check_basis,
)
from labrig.errors import InputError

__all__ = ["SkinEditResult", "skin_bbox", "edit_skin", "capped_targets", "delivered_to", "MAX_GAIN",
           "regularization_noise"]

#: Largest amplification of any spatial frequency by a sharpening change (6 dB). A photograph usually
#: holds less blur than a measured PSF implies (it was denoised, sharpened, or the PSF is the wrong one):
#: amplifying a frequency by the full ``H_t / H_s`` then amplifies texture and compression artefacts that
#: the skin never blurred. Above the cap the change is not delivered; the report says up to where it is.
MAX_GAIN = 2.0


def delivered_to(source, target, max_gain: float, pixel_mm: float) -> tuple[float | None, ...]:
    """Per channel, the frequency (cycles/mm) above which :func:`capped_targets` no longer delivers the requested
    change, or None where it is delivered up to the Nyquist frequency ``0.5 / pixel_mm``."""
    f = np.linspace(0.0, 0.5 / pixel_mm, 1025)
    out: list[float | None] = []
    for s_k, t_k in zip(as_transfers(source), as_transfers(target), strict=True):
        if s_k is None or t_k is None:
            out.append(None)
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            over = np.flatnonzero(t_k(f) > max_gain * s_k(f))
        out.append(None if over.size == 0 else float(f[over[0]]))
    return tuple(out)


def capped_targets(source, target, max_gain: float) -> tuple:
    """Per-channel targets ``min(H_t, max_gain H_s)``: the change ``H_t / H_s`` amplifies no frequency by more than
    ``max_gain`` (``H(0) = 1`` is kept, so the mean colour is)."""
    if not (max_gain >= 1.0):
        raise InputError(f"the gain cap must be >= 1 (1 = no sharpening at all), got {max_gain!r}", name="max_gain")
    out = []
    for s_k, t_k in zip(as_transfers(source), as_transfers(target), strict=True):
        if s_k is None or t_k is None or not np.isfinite(max_gain):
            out.append(t_k)
            continue
        def func(f, s_k=s_k, t_k=t_k):
            return np.minimum(t_k(f), max_gain * s_k(f))
        out.append(RadialTransfer(f"capped[{t_k.name}/{s_k.name}]", tuple(t_k.params) + tuple(s_k.params)
                                  + (float(max_gain),), func))
    return tuple(out)


@dataclass(frozen=True)
class SkinEditResult:
    """The edited image and what it took."""

    image: np.ndarray  # (H, W, 3) linear; equal to the input where the skin weight is 0
    box: tuple[int, int, int, int]  # r0, r1, c0, c1 of the filtered region
    noise: float  # density noise used for the regularization (median over the skin)
    change: TranslucencyResult  # on the box
    components: dict[str, np.ndarray] = field(default_factory=dict)  # the input's filled maps on the box
    report: dict[str, Any] = field(default_factory=dict)


def skin_bbox(weight: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """Bounding box (r0, r1, c0, c1) of weight > 0, grown by ``margin`` px and clipped to the image."""
    rows = np.flatnonzero(np.any(weight > 0, axis=1))
    cols = np.flatnonzero(np.any(weight > 0, axis=0))
    if rows.size == 0:
        raise InputError("the image has no skin (the skin weight is 0 everywhere); give --mask FILE with the "
                         "skin region, or check that the image shows skin", name="mask")
    h, w = weight.shape
    return (max(0, int(rows[0]) - margin), min(h, int(rows[-1]) + 1 + margin),
            max(0, int(cols[0]) - margin), min(w, int(cols[-1]) + 1 + margin))


def regularization_noise(density_noise: np.ndarray | float | None, box: tuple[int, int, int, int],
                         usable: np.ndarray, jpeg_noise: JpegNoise | None = None) -> tuple[Any, float | None]:
    """What regularizes the change of :func:`edit_skin`, and the white level it reports: (the ``noise`` that
    :func:`~labrig.analysis.translucency.change_translucency` takes, the median density noise over the usable skin
    of ``box`` or None). ``jpeg_noise``, where given, is that ``noise`` (the JPEG's per frequency); else the white
    level. ``usable``: (h, w) of the box. The app's edit cache must take its noise from here too."""
    noise = None
    if density_noise is not None:
        r0, r1, c0, c1 = box
        dn = np.asarray(density_noise, dtype=np.float64)
        sel = dn[r0:r1, c0:c1][usable] if dn.ndim == 3 else dn
        noise = float(np.median(np.sqrt(np.mean(np.square(sel), axis=-1)))) if dn.ndim == 3 else float(dn)
    if jpeg_noise is not None:
        if not isinstance(jpeg_noise, JpegNoise):
            raise InputError(f"jpeg_noise must be a JpegNoise (labrig.analysis.photo_noise.jpeg_density_noise), got "
                             f"{type(jpeg_noise).__name__}", name="jpeg_noise")
        return jpeg_noise, noise
    return noise, noise


def edit_skin(rgb: np.ndarray, skin: SkinMap | np.ndarray, source: Any, target: Any, pixel_mm: float, *,
              basis: np.ndarray | None, density_noise: np.ndarray | float | None = None,
              white: np.ndarray | None = None, edits: Edits | None = None, margin: int = 8,
              max_gain: float = MAX_GAIN, jpeg_noise: JpegNoise | None = None,
              dtype: Any = np.float64) -> SkinEditResult:
    """Change the translucency of the skin of ``rgb`` (linear, (H, W, 3)) from ``source`` to ``target``.

    Parameters
    ----------
    skin : SkinMap or ndarray (H, W) in [0, 1]
        Where to edit, and how much (the feathered edge blends).
    source, target : PSFSpec, RadialTransfer or 3 of them
        As in :func:`~labrig.analysis.translucency.change_translucency`.
    basis : ndarray (3, 3) or None
        Columns ``[b_M, b_H, 1]`` for the component method; None: the plain per-channel method.
    density_noise : ndarray (H, W, 3) or float, optional
        Standard deviation of the density per pixel and channel (or one value); its median over the skin
        regularizes the change. None: each map's noise is estimated from itself.
    white : (3,), optional
        White of the densities; default the skin map's illuminant estimate (or 1).
    max_gain : float
        Largest amplification of a spatial frequency (:data:`MAX_GAIN`; ``inf``: none).
    jpeg_noise : JpegNoise, optional
        A JPEG's noise per spatial frequency (:func:`~labrig.analysis.photo_noise.jpeg_density_noise`): it
        regularizes the change instead of the white level (:func:`regularization_noise`).
    """
    x = np.asarray(rgb, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise InputError(f"expected an (H, W, 3) colour image, got shape {x.shape}", name="image")
    if isinstance(skin, SkinMap):
        weight = np.asarray(skin.weight, dtype=np.float64)
        w_ill = skin.white if white is None else np.asarray(white, dtype=np.float64)
    else:
        weight = np.asarray(skin, dtype=np.float64)
        w_ill = np.ones(3) if white is None else np.asarray(white, dtype=np.float64)
    if weight.shape != x.shape[:2]:
        raise InputError(f"the skin weight has shape {weight.shape}, the image {x.shape[:2]}", name="mask")
    if not (np.all(np.isfinite(weight)) and weight.min() >= 0 and weight.max() <= 1):
        raise InputError("the skin weight must be finite and within [0, 1]", name="mask")
    on = weight > 0
    usable = on & np.all(np.isfinite(x), axis=2) & np.all(x > 0, axis=2)
    if not usable.any():
        raise InputError("no skin pixel has a usable value (all dark, saturated or masked); there is nothing to "
                         "edit", name="mask")
    weight = np.where(usable, weight, 0.0)
    r0, r1, c0, c1 = box = skin_bbox(weight, margin)
    xb, wb, ub = x[r0:r1, c0:c1], weight[r0:r1, c0:c1], usable[r0:r1, c0:c1]

    reg, noise = regularization_noise(density_noise, box, ub, jpeg_noise)

    full_box = bool(np.all(wb == 1.0))  # the skin fills its box: nothing to fill, nothing to blend
    with np.errstate(divide="ignore", invalid="ignore"):
        d = -np.log(np.where(ub[..., None], xb, 1.0) / w_ill)  # (h, w, 3), 0 where unusable
    components: dict[str, np.ndarray] = {}
    if basis is not None:
        b = check_basis(basis, "basis")  # before the inverse: a singular basis is an input error, named
        c = np.moveaxis(np.tensordot(d, np.linalg.inv(b).T, axes=1), -1, 0)  # (3, h, w)
        cf = push_pull_fill(c, wb)
        sep = Components(melanin=cf[0], hemoglobin=cf[1], shading=cf[2], B=b)
        components = {"melanin": cf[0], "hemoglobin": cf[1], "shading": cf[2]}
        filled = xb if full_box else w_ill * np.exp(-np.moveaxis(np.tensordot(b, cf, axes=1), 0, -1))
    else:
        sep = None
        filled = xb if full_box else w_ill * np.exp(-np.moveaxis(push_pull_fill(np.moveaxis(d, -1, 0), wb), 0, -1))
    del d
    delivered = delivered_to(source, target, max_gain, float(pixel_mm))
    target = capped_targets(source, target, max_gain)
    change = change_translucency(filled, None, sep, source, target, float(pixel_mm), white=w_ill, noise=reg,
                                 edits=edits, dtype=dtype)
    edited = np.array(change.image, dtype=np.float64)
    wb3 = wb[..., None]
    # Both PSFs have H(0) = 1: the change conserves the light the skin reflects. The skin's edge breaks that
    # (light spreading out of the skin is dropped by the blend, the filled surround's comes in), so restore
    # the skin's weighted mean per channel.
    expected = np.einsum("hw,hwc->c", wb, xb)
    if basis is not None and edits is not None and not edits.is_zero() and change.jnd is not None:
        # A JND edit is a uniform factor per channel (change_translucency): it belongs to the mean.
        dm, dh, ds = (change.jnd.density(c, getattr(edits, c)) for c in ("melanin", "hemoglobin", "shading"))
        expected = expected * np.exp(-(dm * b[:, 0] + dh * b[:, 1] + ds * b[:, 2]))
    gain = expected / np.maximum(np.einsum("hw,hwc->c", wb, edited), 1e-300)
    edited *= gain
    if not full_box:  # out = w edit + (1 - w) in, in linear light; exactly the input where w = 0
        edited -= xb
        edited *= wb3
        edited += xb
        np.copyto(edited, xb, where=wb3 == 0)
    out = x.copy()
    out[r0:r1, c0:c1] = edited
    new_hi = int(np.count_nonzero(np.any(edited > 1.0, axis=2) & ~np.any(xb > 1.0, axis=2)))
    new_lo = int(np.count_nonzero(np.any(edited < 0.0, axis=2) & ~np.any(xb < 0.0, axis=2)))
    report = {"n_skin": int(np.count_nonzero(on)), "mean_gain": tuple(float(g) for g in gain),
              "delivered_to": delivered, "n_new_above_one": new_hi, "n_new_below_zero": new_lo,
              "box": box, "noise_model": "white" if jpeg_noise is None else
              (f"{jpeg_noise.kind} per frequency" + (", chroma subsampled" if jpeg_noise.subsampled else "")),
              **change.report}
    return SkinEditResult(image=out, box=box, noise=float("nan") if noise is None else noise, change=change,
                          components=components, report=report)
