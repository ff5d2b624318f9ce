"""One path from an image as a user has it to its translucency edit: used by ``labrig translucency``, the demo
and the app, so they behave the same.

image -> noise model (8-bit sRGB quantization or linear sensor noise, :mod:`labrig.analysis.photo_noise`)
-> faces (:mod:`labrig.faces`) -> skin map with the default basis (:mod:`labrig.analysis.skin`, or the user's
mask) -> basis (ICA on the skin only, under :func:`labrig.analysis.basis.choose_basis`; or the default, or
the user's vectors) -> the edit on the skin (:mod:`labrig.analysis.skin_edit`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.analysis.basis import BasisChoice, choose_basis, default_basis
from labrig.analysis.photo_noise import (
    BayerNoise,
    JpegCoding,
    JpegNoise,
    PoissonGaussian,
    SensorNoise,
    bayer_raw_sigma,
    demosaic_density_noise,
    estimate_code_sigma,
    fit_poisson_gaussian,
    jpeg_density_noise,
    linear_density_noise,
    srgb8_density_noise,
)
from labrig.analysis.skin import SkinMap, estimate_white, skin_map, usable_levels
from labrig.analysis.skin_edit import MAX_GAIN, SkinEditResult, edit_skin
from labrig.analysis.translucency import Edits
from labrig.errors import InputError
from labrig.faces import FACE_MIN_MM, check_scale, detect_faces

__all__ = ["Prepared", "prepare", "centred_basis", "basis_matrix", "retouch"]


@dataclass(frozen=True)
class Prepared:
    """What an image needs before any edit: its noise, skin map and basis (cached by the app)."""

    rgb: np.ndarray
    encoding: str
    density_noise: np.ndarray  # (H, W, 3)
    code_sigma: np.ndarray  # (3,) noise in the file's own units (codes for 8-bit)
    skin: SkinMap
    basis: BasisChoice | None  # None for the plain method
    notes: tuple[str, ...] = field(default_factory=tuple)
    chroma_subsampling: str | None = None  # JPEG's "4:2:0", "4:2:2", "4:4:4", or None
    #: the noise per spatial frequency at the skin's level: a JPEG's (8-bit JPEG input, ``kind`` "JPEG"), or a
    #: bilinear demosaic's where its mosaic shows (8-bit input without a JPEG model, ``kind`` "demosaic")
    jpeg_noise: JpegNoise | None = None
    #: which noise model the density noise comes from, in words
    noise_model: str = ""

    def describe(self) -> list[str]:
        unit = "codes" if self.encoding.endswith("8") else "of full scale"
        lines = [f"skin map: {self.skin.describe()}",
                 f"noise: {', '.join(f'{s:.3g}' for s in self.code_sigma)} {unit} (R, G, B); median density noise "
                 f"on the skin {self.median_noise():.3g}"]
        if self.noise_model:
            lines.append(f"noise model: {self.noise_model}")
        if self.basis is not None:
            lines.append(f"basis: {self.basis.describe()}")
        lines += [f"note: {n}" for n in self.notes + self.skin.notes]
        return lines

    def median_noise(self) -> float:
        on = self.skin.weight > 0
        if not on.any():
            return float("nan")
        return float(np.median(np.sqrt(np.mean(np.square(self.density_noise[on]), axis=-1))))


def _white(white: Any) -> np.ndarray:
    w = np.broadcast_to(np.asarray(white, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(w) & (w > 0)):
        raise InputError(f"the white must be three positive finite values, got {white!r}", name="white")
    return w


def basis_matrix(choice: BasisChoice) -> np.ndarray:
    """Columns ``[b_M, b_H, (1, 1, 1)]`` of a basis choice."""
    return np.column_stack([choice.melanin, choice.hemoglobin, np.ones(3)])


def _srgb_encode(rgb: np.ndarray) -> np.ndarray:
    """The sRGB encoding (IEC 61966-2-1) of linear values, 0..1."""
    return np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.maximum(rgb, 0.0031308) ** (1 / 2.4) - 0.055)


def _noise(rgb: np.ndarray, encoding: str, where: np.ndarray | None, mosaic: bool = False,
           linear: SensorNoise | PoissonGaussian | None = None) -> tuple[np.ndarray, np.ndarray, BayerNoise | None]:
    """(density noise per pixel, noise in the file's units per channel, the Bayer mosaic found or None).

    ``mosaic``: look for a bilinear demosaic's signature on ``where`` (8-bit input): where it shows, the white
    estimate reads the demosaic's low-passed noise near the rounding floor, and the noise per pixel is eq. (2)'s
    (:func:`~labrig.analysis.photo_noise.bayer_raw_sigma`) with the output's rounding. ``linear``: linear input's
    noise variance per pixel (the camera's calibration) or its fit a x + b; without it the white level."""
    if encoding.startswith("srgb") and encoding.endswith("8"):
        v = _srgb_encode(rgb) * 255.0
        bayer = bayer_raw_sigma(v, where) if mosaic else None
        if bayer is not None:
            # photo_noise eq. (2) per pixel (9/16, 5/8, 9/16 s^2; Gunturk et al. 2005's bilinear demosaic) plus the
            # output's rounding, 1/12 code^2 (Widrow and Kollar 2008, eq. 5.4)
            sig = np.sqrt(bayer.pixel_sigma() ** 2 + 1.0 / 12.0)
        else:
            sig = estimate_code_sigma(v, where)
        return srgb8_density_noise(rgb, sig), np.maximum(sig, 1 / np.sqrt(12)), bayer
    if linear is not None:
        var = linear.variance if isinstance(linear, SensorNoise) else linear.variance(rgb)
        # var(-ln y) = var(y) / y^2 (first order, the delta method)
        dn = linear_density_noise(rgb, np.sqrt(np.clip(var, 0.0, None)))
        on = np.all(np.isfinite(var), axis=-1) & (True if where is None else np.asarray(where, bool))
        sig = np.sqrt(np.median(var[on], axis=0)) if on.any() else np.sqrt(np.nanmedian(var.reshape(-1, 3), 0))
        return dn, sig, None
    sig = estimate_code_sigma(rgb, where)
    return linear_density_noise(rgb, np.maximum(sig, 1e-6)), sig, None


def _linear_model(x: np.ndarray, sensor: SensorNoise | None,
                  usable: np.ndarray | None) -> tuple[SensorNoise | PoissonGaussian | None, str, str | None]:
    """Linear input's noise model: (the model or None for the white level, the model in words, a note or None)."""
    if sensor is not None:
        if not isinstance(sensor, SensorNoise):
            raise InputError(f"sensor must be a SensorNoise, got {type(sensor).__name__}", name="sensor")
        if sensor.variance.shape != x.shape:
            raise InputError(f"the sensor noise has shape {sensor.variance.shape}, the image {x.shape}",
                             name="sensor")
        return sensor, ("the sensor's noise per pixel from " + sensor.source + ": var = x/K + (sigma_r/K)^2 + "
                        "1/12 counts^2 through the dark, the PP/PS split and the white reference"), None
    pg = fit_poisson_gaussian(x, usable)
    if pg.identified:
        return pg, pg.describe(), None
    return None, "one white level per channel (Immerkaer 1996)", (
        "the image's signal-dependent noise a x + b is not identified (" + pg.reason + "): the white noise level "
        "regularizes the edit")


def prepare(rgb: np.ndarray, encoding: str, *, method: str = "components", basis: str | tuple = "ica",
            mask: np.ndarray | None = None, usable: np.ndarray | None = None, region: Any = None,
            pixel_mm: float | None = None, faces: Any = None, rng: int = 0, white: Any = None,
            chroma_subsampling: str | None = None, jpeg: JpegCoding | None = None,
            sensor: SensorNoise | None = None) -> Prepared:
    """Noise, skin map and basis for ``rgb`` (linear (H, W, 3)).

    ``basis``: "ica" (ICA on the skin, used only when :func:`choose_basis` accepts it), "default",
    ``(b_M, b_H)`` given vectors, or a :class:`BasisChoice` made already (e.g. :func:`centred_basis`). ``mask``: the user's skin weight (bool or [0, 1]) instead of the map.
    ``region``: the region ICA estimates the basis on (see labrig.analysis.separation.separate).
    ``white``: the white of the densities when it is known (a session's diffuse is already divided by its white
    reference: 1); default the illuminant estimated from the image. ``jpeg``: how a JPEG coded the image
    (``labrig.imageio.Image.jpeg``): with 8-bit sRGB input its noise per spatial frequency
    (:func:`~labrig.analysis.photo_noise.jpeg_density_noise`, at the skin's median colour) regularizes the edit.
    Other 8-bit sRGB input is searched for a bilinear Bayer demosaic's signature on the skin
    (:func:`~labrig.analysis.photo_noise.bayer_raw_sigma`): where it shows, the noise per pixel is eq. (2)'s there (or
    eq. (3)'s, mixed across the channels, where a colour matrix followed the demosaic) and its noise per frequency
    (:func:`~labrig.analysis.photo_noise.demosaic_density_noise`) regularizes the edit.
    Linear input (16-bit, a session's diffuse): the sensor's noise per pixel, from ``sensor`` (the camera's
    calibration carried to the image: ``labrig.pipeline.pair_images(variance=True)``) or else fitted to the image
    (var = a x + b, :func:`~labrig.analysis.photo_noise.fit_poisson_gaussian`), or where that fit is not identified
    one white level (said in the notes)."""
    x = np.asarray(rgb, dtype=np.float64)
    notes: list[str] = []
    eight = encoding.startswith("srgb") and encoding.endswith("8")
    lin: SensorNoise | PoissonGaussian | None = None
    if eight:
        model = "8-bit sRGB: the codes' noise through the sRGB curve (eq. 1)"
    else:
        lin, model, note = _linear_model(x, sensor, usable)
        if note:
            notes.append(note)
    dn0, _, _ = _noise(x, encoding, None, linear=lin)
    close_up = pixel_mm is not None and max(x.shape[:2]) * pixel_mm < FACE_MIN_MM
    if close_up:
        # A field of view narrower than a face holds no face: whatever the detector finds there is skin texture.
        found: tuple = ()
        notes.append(f"close-up ({max(x.shape[:2]) * pixel_mm:.0f} mm field of view at {pixel_mm:g} mm/px): no "
                     "face detection, the generic skin colour model")
    else:
        found = detect_faces(x) if faces is None else tuple(faces)
    if mask is not None:
        m = np.asarray(mask, dtype=np.float64)
        if m.shape != x.shape[:2]:
            raise InputError(f"the mask has shape {m.shape}, the image {x.shape[:2]}; give a mask of the image's "
                             "size", name="--mask")
        dark, sat = usable_levels(x, dn0)
        ok = ~(dark | sat) & np.all(np.isfinite(x), axis=2)
        if usable is not None:
            ok &= np.asarray(usable, dtype=bool)
        weight = np.where(ok, np.clip(np.nan_to_num(m), 0.0, 1.0), 0.0).astype(np.float32)
        w_ill = estimate_white(x, usable=ok if ok.any() else None) if white is None else _white(white)
        sk = SkinMap(weight=weight, white=w_ill, model="user mask",
                     faces=found, n_dark=int(np.count_nonzero(dark)), n_saturated=int(np.count_nonzero(sat)),
                     notes=("the skin map is the user's --mask",))
    else:
        sk = skin_map(x, faces=found, rel_noise=dn0, usable=usable, white=None if white is None else _white(white))
    if not np.any(sk.weight > 0):
        raise InputError("no skin found in the image (the skin weight is 0 everywhere): give --mask FILE with the "
                         "skin region, or check the image shows skin under neutral light", name="INPUT")
    dn, sig, bayer = _noise(x, encoding, sk.weight >= 1.0, mosaic=jpeg is None and encoding == "srgb8", linear=lin)
    if pixel_mm is not None and not close_up:
        warn = check_scale(pixel_mm, found)
        if warn:
            notes.append(warn)
    if encoding.endswith("8"):
        notes.append("a photograph has no PP/PS split: its specular sheen is treated as diffuse")
    jn = None
    if jpeg is not None:
        if not isinstance(jpeg, JpegCoding):
            raise InputError(f"jpeg must be a JpegCoding (labrig.imageio.Image.jpeg), got {type(jpeg).__name__}",
                             name="jpeg")
        if jpeg.unmodelled:
            notes.append(f"JPEG noise model not used: {jpeg.unmodelled}; the white noise level regularizes the "
                         "edit")
        elif encoding == "srgb8":
            core = sk.weight >= 1.0
            core = core if core.any() else sk.weight > 0
            # the zero shares of the skin's own blocks (smoother or busier than the image's), at the skin's colours
            # (at most about 100 000 of them)
            lv = x[core]
            jn = jpeg_density_noise(jpeg.on(x, core), np.maximum(lv[:: max(1, lv.shape[0] // 100_000)], 1e-4), sig)
            model = "JPEG: its quantization tables' noise per spatial frequency"
            notes.append("JPEG noise per spatial frequency (its quantization tables" + (
                f", chroma {chroma_subsampling}: no pigment signal above a quarter cycle per pixel" if jpeg.subsampled
                else "") + ") regularizes the edit")
    if bayer is not None:
        # found on the skin's core (bayer_raw_sigma needs 400 pixels of it): eq. (2)'s or (3)'s noise at its colours
        lv = x[sk.weight >= 1.0]
        jn = demosaic_density_noise(bayer.amplitudes(), np.maximum(lv[:: max(1, lv.shape[0] // 100_000)], 1e-4))
        if bayer.mixing is None:
            model = "8-bit sRGB demosaiced bilinearly: the photosites' noise low-passed (photo_noise eq. 2)"
            notes.append("the image was demosaiced bilinearly from a Bayer mosaic (its signature found on the skin): "
                         "its noise is the photosites' (" + ", ".join(f"{s:.2g}" for s in bayer.raw_sigma) + " codes, "
                         "R, G, B) low-passed, so fine detail holds less noise than the per-pixel level above; that "
                         "noise per spatial frequency regularizes the edit")
        else:
            model = ("8-bit sRGB demosaiced bilinearly, then a colour matrix: the photosites' noise low-passed and "
                     "mixed across the channels (photo_noise eq. 3)")
            notes.append("the image was demosaiced bilinearly from a Bayer mosaic and then mixed by a colour matrix "
                         "(its signature found on the skin, each tile phase's noise fitted): its noise is the "
                         "photosites' (" + ", ".join(f"{s:.2g}" for s in bayer.raw_sigma) + " codes in their own "
                         "channel, R, G, B; the other raw channels bring " + ", ".join(
                             f"{100 * v:.0f} %" for v in bayer.mixed_share())
                         + " of R's, G's and B's) low-passed and correlated across the channels; that noise per "
                         "spatial frequency regularizes the edit")
    if jn is None and chroma_subsampling in ("4:2:0", "4:2:2"):
        notes.append(f"JPEG chroma {chroma_subsampling}: the pigment maps hold no detail finer than 2 px, and "
                     "without the file's noise model the regularization does not model that")
    choice: BasisChoice | None = None
    if method == "components":
        choice = _choose(x, sk, basis, region, rng)
    return Prepared(rgb=x, encoding=encoding, density_noise=dn, code_sigma=sig, skin=sk, basis=choice,
                    notes=tuple(notes), chroma_subsampling=chroma_subsampling, jpeg_noise=jn, noise_model=model)


def centred_basis(centred: Any, weight: np.ndarray, *, region: Any = None, rng: int = 0) -> tuple[BasisChoice, Any]:
    """The basis of a session's PP/PS pair: ICA on the skin of its Bayer superpixels with R and B moved to the
    tile centre (channels compared at one point; ``centred`` from ``labrig.pipeline.pair_images(...,
    centre=True)``), the noise that move correlates corrected for, under :func:`choose_basis`.

    Returns (choice, the ICA estimate or None when ICA failed)."""
    from labrig.analysis import separation
    from labrig.analysis.density import density

    mask = np.asarray(centred.valid, dtype=bool) & (np.asarray(weight) >= 1.0)
    d_c, valid_c, _ = density(centred.diffuse, np.ones(3), mask=mask)
    try:
        est = separation.separate(d_c, mask=valid_c, rng=rng, noise_filters=centred.noise_filters, region=region)
    except InputError as err:
        return choose_basis(None, failure=str(err)), None
    return choose_basis(est), est


def _choose(x: np.ndarray, sk: SkinMap, basis: Any, region: Any, rng: int) -> BasisChoice:
    if isinstance(basis, BasisChoice):
        return basis
    if isinstance(basis, tuple):
        bm, bh = (np.asarray(v, dtype=np.float64) for v in basis)
        return BasisChoice(bm / np.linalg.norm(bm), bh / np.linalg.norm(bh), "user", "given vectors (--basis FILE)",
                           float("nan"), None)
    if basis == "default":
        return default_basis("--basis default")
    from labrig.analysis import separation

    core = sk.weight >= 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        d = -np.log(np.where(core[..., None], x, 1.0) / sk.white)
    try:
        est = separation.separate(d, mask=core, region=region, rng=rng)
    except InputError as err:
        return choose_basis(None, failure=str(err))
    return choose_basis(est)


def retouch(prep: Prepared, source: Any, target: Any, pixel_mm: float, *, edits: Edits | None = None,
            max_gain: float = MAX_GAIN, noise: float | None = None, dtype: Any = np.float64) -> SkinEditResult:
    """The edit of a prepared image: the component method with the chosen basis, or plain without one.

    ``noise``: the density noise to regularize with (one white level), instead of the prepared noise model's
    (which for a JPEG or a found demosaic is its noise per spatial frequency, ``prep.jpeg_noise``)."""
    b = None if prep.basis is None else basis_matrix(prep.basis)
    dn = prep.density_noise if noise is None else float(noise)
    return edit_skin(prep.rgb, prep.skin, source, target, pixel_mm, basis=b, density_noise=dn, edits=edits,
                     max_gain=max_gain, jpeg_noise=prep.jpeg_noise if noise is None else None, dtype=dtype)
