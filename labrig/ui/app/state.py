"""What the app holds for one opened image: the prepared state (noise, skin map, basis) of
:func:`labrig.retouch.prepare`, the ICA estimates, the preview pyramids, and the edit that the export runs
through :func:`labrig.retouch.retouch` exactly as ``labrig translucency`` does.

Nothing here is the app's own analysis: the skin map, the ICA (under
:func:`labrig.analysis.basis.choose_basis`) and the edit are labrig's. The app adds

- the basis by hand: a handle in the plane orthogonal to (1, 1, 1) is turned into a unit vector by
  :func:`vector_from_plane` (the convention, docs/app.md);
- previews: the same edit as :func:`~labrig.retouch.retouch` (``edit_skin``) run on the image reduced to about
  1 or 0.25 megapixel (block means of the image, the skin weight and the density noise; the pixel pitch grows
  by the factor; a JPEG's noise per frequency is carried to the level by :func:`block_mean_spectrum`), through
  :class:`labrig.analysis.edit_cache.SkinEditCache`, which keeps per level what a change leaves unchanged (a JND
  change is elementwise work; a target change the radii, kernels and inverse FFTs; a basis change keeps the
  densities) and gives retouch's image (to 1e-12 relative in tests/app/test_edit_cache.py, within 2e-15 measured);
  the results are cached per setting;
- the component maps ``c = B^-1 d`` of a basis on the cached densities (one 3x3 product per pixel, no FFT).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.analysis.basis import BasisChoice, choose_basis, default_basis
from labrig.analysis.edit_cache import SkinEditCache
from labrig.analysis.photo_noise import JpegNoise
from labrig.analysis.skin_edit import skin_bbox
from labrig.analysis.translucency import Edits
from labrig.errors import ConfigError, InputError
from labrig.retouch import Prepared, basis_matrix, prepare, retouch

__all__ = ["U1", "U2", "N111", "vector_from_plane", "plane_from_vector", "EditSettings", "AppState",
           "check_vector", "resolve_psf", "PREVIEW_PIXELS", "RegionRun", "run_mask", "block_mean_spectrum",
           "level_jpeg_noise"]

#: Orthonormal axes of the plane orthogonal to (1, 1, 1) (the paper's 2-D pigment space), and its normal.
U1 = np.array([1.0, -1.0, 0.0]) / math.sqrt(2.0)
U2 = np.array([1.0, 1.0, -2.0]) / math.sqrt(6.0)
N111 = np.ones(3) / math.sqrt(3.0)

#: Preview sizes (pixels): level 0 after a change is released, level 1 while dragging.
PREVIEW_PIXELS = (1_000_000, 250_000)

#: edit_skin's default margin around the skin's box (labrig.analysis.skin_edit.edit_skin, ``margin``).
EDIT_MARGIN = 8

#: Largest |p| a handle may take (|p| = 1 would put the vector in the plane, with no shading component).
MAX_PLANE_RADIUS = 0.98


def plane_from_vector(v: Any) -> tuple[float, float]:
    """The handle of a vector: its unit direction's coordinates on (U1, U2)."""
    u = np.asarray(v, dtype=np.float64)
    u = u / np.linalg.norm(u)
    return float(u @ U1), float(u @ U2)


def vector_from_plane(p1: float, p2: float) -> np.ndarray:
    """The unit vector whose projection on the plane orthogonal to (1, 1, 1) is ``(p1, p2)``, with a positive
    component along (1, 1, 1)/sqrt(3): ``b = p1 U1 + p2 U2 + sqrt(1 - p1^2 - p2^2) N``.

    A projected point fixes a vector only up to ``b + alpha (1, 1, 1)`` (which moves texture between pigment
    and shading); unit length and the positive normal component fix ``alpha``. Every physical vector (no
    negative component) has a positive normal component, so every one is reachable. ``|p|`` is clipped to
    :data:`MAX_PLANE_RADIUS`."""
    p = np.array([p1, p2], dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise InputError("a handle's coordinates must be finite numbers", name="basis")
    r = float(np.hypot(*p))
    if r > MAX_PLANE_RADIUS:
        p *= MAX_PLANE_RADIUS / r
    n = math.sqrt(max(0.0, 1.0 - float(p @ p)))
    return p[0] * U1 + p[1] * U2 + n * N111


def unit3(v: Any, name: str) -> np.ndarray:
    if not (isinstance(v, (list, tuple)) and len(v) == 3):
        raise InputError("must be three numbers (R, G, B)", name=name)
    try:
        a = np.array([float(x) for x in v], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("must be three numbers (R, G, B)", name=name) from None
    norm = float(np.linalg.norm(a))
    if not (np.all(np.isfinite(a)) and norm > 0):
        raise InputError("must be three finite numbers, not all 0", name=name)
    return a


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def check_vector(bm: np.ndarray, bh: np.ndarray) -> dict[str, Any]:
    """The physical check of a pair (choose_basis's rule: no negative component) and the basis' condition."""
    b = np.column_stack([bm / np.linalg.norm(bm), bh / np.linalg.norm(bh), np.ones(3)])
    return {"physical": bool(np.all(bm >= 0) and np.all(bh >= 0)),
            "condition": float(np.linalg.cond(b)), "angle_mh_deg": angle_deg(bm, bh)}


def resolve_psf(text: str, option: str = "psf"):
    """A PSF given as ``labrig translucency`` takes it: inline ``model:name=R,G,B:...``, a JSON file of model
    parameters, or ``SESSION.h5:SAMPLE[:MODEL]`` (the PSF that ``labrig fit-psf`` fitted for that sample)."""
    from labrig.analysis.translucency import PSFSpec, parse_psf_spec

    if ".h5:" in text or ".hdf5:" in text:
        from labrig.errors import ArchiveError
        from labrig.psf_archive import fitted_spec
        from labrig.session import open_session

        ext = ".h5:" if ".h5:" in text else ".hdf5:"
        path, _, rest = text.partition(ext)
        path += ext[:-1]
        sample, _, model = rest.partition(":")
        if not os.path.isfile(path):
            raise ConfigError(f"no session file {path}", source=option)
        with open_session(path, "r") as session:
            try:
                spec, _model, _caps = fitted_spec(session, sample, model or None)
            except ArchiveError as err:
                raise ConfigError(f"{path}: {err}", source=option) from None
        return spec
    if text.lower().endswith(".json") or os.path.isfile(text):
        try:
            with open(text, encoding="utf-8") as fh:
                return PSFSpec.from_mapping(json.load(fh))
        except (OSError, json.JSONDecodeError, InputError) as err:
            raise ConfigError(f"cannot read the PSF file {text}: {err}", source=option) from None
    try:
        return parse_psf_spec(text)
    except InputError as err:
        raise ConfigError(f"{err}; write e.g. dipole:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01", source=option) from None


@dataclass(frozen=True)
class EditSettings:
    """The edit as ``labrig translucency`` takes it: ``--scale K`` or ``--target-psf SPEC``, the JND edits and
    ``--max-gain``."""

    scale: float | None = 2.0
    target: str | None = None
    melanin: float = 0.0
    hemoglobin: float = 0.0
    shading: float = 0.0
    max_gain: float = 2.0

    @classmethod
    def from_mapping(cls, m: Any) -> EditSettings:
        if not isinstance(m, dict):
            raise InputError("must be an object", name="edit")
        out: dict[str, Any] = {}
        target = m.get("target")
        if target not in (None, ""):
            if not isinstance(target, str) or len(target) > 2000:
                raise InputError("must be a PSF spec text", name="edit.target")
            out["target"] = target
            out["scale"] = None
        else:
            out["scale"] = _num(m.get("scale", 2.0), "edit.scale", 1e-3, 1e3)
        for k in ("melanin", "hemoglobin", "shading"):
            out[k] = _num(m.get(k, 0.0), f"edit.{k}", -100.0, 100.0)
        out["max_gain"] = _num(m.get("max_gain", 2.0), "edit.max_gain", 1.0, math.inf)
        return cls(**out)

    def edits(self) -> Edits:
        return Edits(melanin=self.melanin, hemoglobin=self.hemoglobin, shading=self.shading)

    def cli_args(self) -> list[str]:
        args = (["--scale", repr(self.scale)] if self.target is None else ["--target-psf", str(self.target)])
        for k in ("melanin", "hemoglobin", "shading"):
            if getattr(self, k) != 0:
                args += [f"--{k}", repr(getattr(self, k))]
        if self.max_gain != 2.0:
            args += ["--max-gain", repr(self.max_gain)]
        return args


def _num(v: Any, name: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"must be a number within {lo:g}..{hi:g}", name=name)
    x = float(v)
    if not (lo <= x <= hi):  # NaN fails too
        raise InputError(f"must be within {lo:g}..{hi:g}, got {v!r}", name=name)
    return x


def _reduce(a: np.ndarray, f: int) -> np.ndarray:
    """Block means over f x f (the image cropped to a multiple of f)."""
    if f == 1:
        return a
    h, w = (a.shape[0] // f) * f, (a.shape[1] // f) * f
    b = a[:h, :w].reshape(h // f, f, w // f, f, *a.shape[2:])
    return b.mean(axis=(1, 3))


def _band_edges(nbins: int) -> np.ndarray:
    return np.linspace(0.0, math.sqrt(0.5), nbins + 1)  # the radial bands of photo_noise.jpeg_code_spectrum


def block_mean_spectrum(f_px: Any, spectra: Any, factor: int, *, nbins: int = 48,
                        nf: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A noise spectrum given per radial band of the full-resolution image (band centres ``f_px`` in cycles per
    pixel, ``spectra`` (n, ...) per-pixel normalized: white noise of variance s^2 is s^2 in every band), as it is in
    the image reduced by block means of ``factor`` x ``factor`` pixels: (band centres in cycles per *reduced* pixel,
    the spectra per band), on the same bands as :func:`labrig.analysis.photo_noise.jpeg_code_spectrum`.

    A block mean is the f-tap box filter of weights 1/f per axis, ``H(w) = sin(pi f w) / (f sin(pi w))``, then
    keeping every f-th pixel, which folds f^2 frequencies onto each (the spectrum of a sequence downsampled by f,
    Oppenheim & Schafer, Discrete-Time Signal Processing, 3rd ed., sec. 4.6.1, per axis, for a stationary noise):

        S_f(v) = (1/f^2) sum_{k in {0..f-1}^2} |H(w_k)|^2 S(|w_k|),    w_k = (v + k) / f  (mod 1, per axis).

    White noise gives ``s^2 / f^2`` in every band (``sum_k |H(w_k)|^2 = 1``: the mean of f^2 independent pixels);
    a JPEG's noise, mostly at high frequencies, loses more. The aliases are kept; the approximation is the
    spectrum's isotropy within a band (the bands are radial averages: the 2-D spectrum is taken as their linear
    interpolation in radius, held beyond the last centre). ``factor`` 1 returns the bands unchanged."""
    f_px = np.asarray(f_px, dtype=np.float64)
    sp = np.asarray(spectra, dtype=np.float64)
    if f_px.ndim != 1 or sp.shape[:1] != f_px.shape or f_px.size < 2 or np.any(np.diff(f_px) <= 0):
        raise InputError(f"needs increasing band centres and one spectrum per band, got {f_px.shape} and {sp.shape}",
                         name="spectra")
    f = int(factor)
    if f < 1 or f != factor:
        raise InputError(f"the block-mean factor must be a whole number >= 1, got {factor!r}", name="factor")
    if f == 1:
        return f_px, sp
    flat = sp.reshape(f_px.size, -1)
    v = np.fft.fftfreq(nf)  # the reduced image's frequencies, cycles per reduced pixel, per axis
    total = np.zeros((nf, nf, flat.shape[1]))
    for ky in range(f):
        wy = (v + ky) / f
        wy = (wy + 0.5) % 1.0 - 0.5
        hy = (np.sinc(f * wy) / np.sinc(wy)) ** 2  # |H|^2 of the box: sin(pi f w) / (f sin(pi w)), squared
        for kx in range(f):
            wx = (v + kx) / f
            wx = (wx + 0.5) % 1.0 - 0.5
            hx = (np.sinc(f * wx) / np.sinc(wx)) ** 2
            r = np.hypot(wy[:, None], wx[None, :]).ravel()
            s = np.stack([np.interp(r, f_px, flat[:, j]) for j in range(flat.shape[1])], axis=-1)
            total += (hy[:, None] * hx[None, :])[..., None] * s.reshape(nf, nf, -1)
    total /= f * f
    fr = np.hypot(v[:, None], v[None, :]).ravel()
    edges = _band_edges(nbins)
    idx = np.clip(np.searchsorted(edges, fr, side="right") - 1, 0, nbins - 1)
    cnt = np.bincount(idx, minlength=nbins).astype(np.float64)
    keep = cnt > 0
    out = np.stack([np.bincount(idx, weights=total.reshape(-1, flat.shape[1])[:, j], minlength=nbins)
                    for j in range(flat.shape[1])], axis=-1)
    fc = np.bincount(idx, weights=fr, minlength=nbins)
    return fc[keep] / cnt[keep], (out[keep] / cnt[keep, None]).reshape(-1, *sp.shape[1:])


def level_jpeg_noise(jn: JpegNoise | None, factor: int, *, nf: int = 128) -> JpegNoise | None:
    """A JPEG's density noise (``Prepared.jpeg_noise``, per full-resolution pixel) as the preview level of block
    means by ``factor`` holds it: the density cross-spectra through :func:`block_mean_spectrum`, on the level's own
    frequencies (cycles per level pixel: the level's pixel pitch is ``factor`` times the image's, so the physical
    frequencies are the same). Approximations, besides the bands' isotropy: the level's densities are taken as the
    block means of the pixels' densities (``-ln`` of a block mean of ``x`` is the mean of ``-ln x`` to first order in
    the variation within a block), and the chroma share kept per band is the full image's at the same physical
    frequency (the box filters chroma and luma detail alike; the signal's aliases are ignored). None stays None."""
    if jn is None or factor == 1:
        return jn
    fl, cov = block_mean_spectrum(jn.f_px, jn.cov_array(), factor, nbins=len(jn.f_px), nf=nf)
    edges = _band_edges(len(jn.f_px))
    v = np.fft.fftfreq(nf)
    fr = np.hypot(v[:, None], v[None, :]).ravel()
    idx = np.clip(np.searchsorted(edges, fr, side="right") - 1, 0, len(jn.f_px) - 1)
    cnt = np.bincount(idx, minlength=len(jn.f_px)).astype(np.float64)
    ksum = np.bincount(idx, weights=np.interp(fr / factor, jn.f_px, jn.kept), minlength=len(jn.f_px))
    kept = ksum[cnt > 0] / cnt[cnt > 0]
    return JpegNoise(tuple(float(x) for x in fl), tuple(tuple(float(x) for x in m.ravel()) for m in cov),
                     tuple(float(x) for x in kept), jn.gain, jn.subsampled, jn.kind)


@dataclass
class Level:
    """One preview resolution: the prepared state reduced by ``factor``, its densities and skin core."""

    factor: int
    prep: Prepared
    pixel_mm: float
    density: np.ndarray  # (H, W, 3) -ln(x / white) where the weight > 0, else 0
    on: np.ndarray  # (H, W) bool, weight > 0
    box: tuple[int, int, int, int]  # the skin's bounding box grown by edit_skin's margin (r0, r1, c0, c1)
    crop: Prepared  # prep on the box: edit_skin gives there what it gives on the whole frame
    cache: OrderedDict = field(default_factory=OrderedDict)
    editor: SkinEditCache | None = None  # edit_skin on the crop with what each change leaves kept (made on use)

    def edit_cache(self, source: Any) -> SkinEditCache:
        """The crop's :class:`SkinEditCache` for ``source`` (retouch's arguments: the prepared noise model)."""
        if self.editor is None or self.editor.source is not source:
            c = self.crop
            self.editor = SkinEditCache(c.rgb, c.skin, source, self.pixel_mm, density_noise=c.density_noise,
                                        jpeg_noise=c.jpeg_noise)
        return self.editor


@dataclass
class RegionRun:
    """One ICA run (the whole skin or a drawn region) and what it gave."""

    region: tuple[int, int, int, int] | None
    melanin: list[float] | None
    hemoglobin: list[float] | None
    score_deg: float | None
    physical: bool | None
    choice: str  # choose_basis's source ("ica" or "default")
    reason: str
    time: str
    kind: str = "rect"  # "auto" (the automatic search over the whole skin), "rect" (drawn) or "brush" (painted)
    brush: dict[str, Any] | None = None  # a painted region: {"radius": R, "strokes": [[[row, col], ...], ...]}
    pixels: int | None = None  # a painted region's pixels (the brush's, before the skin's core is taken)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def mask(self, shape: tuple[int, int]) -> np.ndarray | None:
        """A painted run's region as a boolean (H, W) mask (labrig.region_mask.brush_mask), else None."""
        return run_mask(self.as_dict(), shape)


def run_mask(run: dict[str, Any], shape: tuple[int, int]) -> np.ndarray | None:
    """The mask of a run's painted region (``run["brush"]``), or None for a rectangle or the automatic region."""
    from labrig.region_mask import brush_mask, check_brush

    b = run.get("brush")
    if not b:
        return None
    radius, strokes = check_brush(b, "run.brush")
    return brush_mask(strokes, radius, shape)


class AppState:
    """One opened image (or session PP/PS pair) and everything the app computes on it."""

    def __init__(self, path: str, *, source_psf: str | None = None, pixel_mm: float | None = None,
                 extinction: float | None = None, sample: str | None = None, rng: int = 0, log=print) -> None:
        from labrig.ui.commands.translucency import load_input

        self.path = path
        self.sample = sample
        self.extinction = extinction
        self.lock = threading.RLock()
        diffuse, specular, encoding, file_pixel, usable, _c, img, sensor = load_input(path, extinction, False, sample)
        self.img = img
        self.specular = specular
        self.encoding = encoding
        self.pixel_mm = pixel_mm if pixel_mm is not None else file_pixel
        if self.pixel_mm is None or not self.pixel_mm > 0:
            from labrig.faces import scale_hint

            raise ConfigError("the image carries no pixel scale; give --pixel-mm P (mm per pixel on the skin)"
                              + scale_hint(diffuse), source="--pixel-mm")
        self.usable = usable
        if source_psf:
            self.source_text = source_psf
            self.source = resolve_psf(source_psf, "--source-psf")
        else:
            from labrig.analysis import blind

            est = blind.estimate_psf(diffuse, self.pixel_mm)
            self.source = est.spec()
            self.source_text = self.source.to_text()
            log(f"blind PSF estimate: --source-psf {self.source_text}")
        # Exactly labrig translucency's prepare (basis "ica"): the skin map with the default basis, then ICA on
        # the skin's core under choose_basis; the ICA estimate is kept so that it can be shown even when the
        # policy falls back to the defaults.
        chroma = None if img is None else img.chroma_subsampling
        # (a session's diffuse is divided by its white reference already: its white is 1, as the CLI takes it)
        base = prepare(diffuse, encoding, method="components", basis="default", usable=usable,
                       pixel_mm=self.pixel_mm, chroma_subsampling=chroma, white=np.ones(3) if img is None else None,
                       jpeg=None if img is None else img.jpeg, sensor=sensor)
        self.rng = rng
        self.runs: list[RegionRun] = []
        est_choice = self.run_ica(base, None)
        self.ica_choice = est_choice
        self.prep = dataclasses.replace(base, basis=est_choice)
        self.default = default_basis("the published default vectors")
        self.h, self.w = diffuse.shape[:2]
        self.levels = [self._level(self._factor(n)) for n in PREVIEW_PIXELS]
        self.scatter = self._scatter()

    # ---------------------------------------------------------------- ICA
    def run_ica(self, prep: Prepared, region: tuple[int, int, int, int] | None,
                brush: dict[str, Any] | None = None, mask: np.ndarray | None = None) -> BasisChoice:
        """ICA on the skin's core (weight 1), as labrig.retouch.prepare runs it, on ``region`` or the whole
        skin; a painted region (``mask``, from ``brush``) runs on the core's pixels inside the mask, on the mask's
        box. The run goes into the history."""
        from labrig.analysis import separation

        x, sk = prep.rgb, prep.skin
        core = sk.weight >= 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            d = -np.log(np.where(core[..., None], x, 1.0) / sk.white)
        est, failure = None, None
        try:
            est = separation.separate(d, mask=core if mask is None else core & mask, region=region, rng=self.rng)
        except InputError as err:
            failure = str(err)
        choice = choose_basis(est, failure=failure)
        reg = region
        if est is not None and est.region is not None:
            rr = est.region
            reg = (int(rr.r0), int(rr.r1), int(rr.c0), int(rr.c1))
        self.runs.append(RegionRun(
            region=reg,
            melanin=None if est is None else [float(v) for v in est.B[:, 0] / np.linalg.norm(est.B[:, 0])],
            hemoglobin=None if est is None else [float(v) for v in est.B[:, 1] / np.linalg.norm(est.B[:, 1])],
            score_deg=None if est is None or est.score is None else float(est.score),
            physical=None if est is None else bool(est.diagnostics.get("physical", False)),
            choice=choice.source, reason=choice.reason if failure is None else f"ICA failed: {failure}",
            time=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            kind="auto" if region is None else "brush" if brush is not None else "rect", brush=brush,
            pixels=None if mask is None else int(np.count_nonzero(mask))))
        return choice

    def region_ica(self, region: tuple[int, int, int, int]) -> RegionRun:
        r0, r1, c0, c1 = region
        if not (0 <= r0 < r1 <= self.h and 0 <= c0 < c1 <= self.w):
            raise InputError(f"the region {region} lies outside the {self.h}x{self.w} (rows x columns) image",
                             name="region")
        if (r1 - r0) < 8 or (c1 - c0) < 8:
            raise InputError("the region must be at least 8 x 8 pixels", name="region")
        with self.lock:
            self.run_ica(self.prep, (r0, r1, c0, c1))
            return self.runs[-1]

    def brush_ica(self, brush: Any) -> RegionRun:
        """ICA on a painted region (``{"radius": R, "strokes": [[[row, col], ...], ...]}``, full-resolution
        pixels; labrig.region_mask): the skin's core inside the painted mask, on the mask's box."""
        from labrig.region_mask import brush_mask, check_brush, mask_box

        radius, strokes = check_brush(brush)
        mask = brush_mask(strokes, radius, (self.h, self.w))
        if not mask.any():
            raise InputError("the painted region lies outside the image", name="brush")
        r0, r1, c0, c1 = mask_box(mask)
        if (r1 - r0) < 8 or (c1 - c0) < 8:
            raise InputError("the painted region must span at least 8 x 8 pixels", name="brush")
        n_core = int(np.count_nonzero(mask & (self.prep.skin.weight >= 1.0)))
        if n_core < 100:
            raise InputError(f"the painted region holds {n_core} pixels of the skin's core (weight 1), fewer than "
                             "the 100 ICA needs; paint over more skin", name="brush")
        kept = {"radius": radius, "strokes": [[[p[0], p[1]] for p in s] for s in strokes]}
        with self.lock:
            self.run_ica(self.prep, (r0, r1, c0, c1), brush=kept, mask=mask)
            return self.runs[-1]

    # ---------------------------------------------------------------- previews
    def _factor(self, pixels: int) -> int:
        return max(1, math.ceil(math.sqrt(self.h * self.w / pixels)))

    def _level(self, f: int) -> Level:
        for lv in getattr(self, "levels", []):
            if lv.factor == f:
                return lv
        p = self.prep
        if f == 1:
            small = p
        else:
            sk = dataclasses.replace(p.skin, weight=_reduce(p.skin.weight, f).astype(np.float32))
            # the mean of f^2 pixels: its white noise is the pixels' noise over f (independent pixels); a JPEG's
            # noise per frequency is not white: level_jpeg_noise carries it to the level
            small = dataclasses.replace(p, rgb=_reduce(p.rgb, f), density_noise=_reduce(p.density_noise, f) / f,
                                        skin=sk, jpeg_noise=level_jpeg_noise(p.jpeg_noise, f))
        on = small.skin.weight > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            d = -np.log(np.where(on[..., None] & (small.rgb > 0), small.rgb, small.skin.white) / small.skin.white)
        # edit_skin filters the box of the usable skin grown by its margin (8 px) and returns the input outside
        # it; the box of all the skin grown by the same margin holds that box, so the edit run on this crop is
        # the whole frame's edit there (tests/app: equal to rounding; the export runs on the whole frame).
        r0, r1, c0, c1 = box = skin_bbox(small.skin.weight, EDIT_MARGIN)
        crop = dataclasses.replace(small, rgb=small.rgb[r0:r1, c0:c1], density_noise=small.density_noise[r0:r1, c0:c1],
                                   skin=dataclasses.replace(small.skin, weight=small.skin.weight[r0:r1, c0:c1]))
        return Level(f, small, self.pixel_mm * f, np.nan_to_num(d), on, box, crop)

    def _scatter(self, n: int = 4000) -> dict[str, Any]:
        lv = self.levels[0]
        core = lv.prep.skin.weight >= 1.0
        idx = np.flatnonzero(core)
        if idx.size == 0:
            idx = np.flatnonzero(lv.on)
        sel = idx[np.random.default_rng(0).choice(idx.size, size=min(n, idx.size), replace=False)]
        d = lv.density.reshape(-1, 3)[sel]
        d = d - d.mean(axis=0)
        pts = np.column_stack([d @ U1, d @ U2])
        return {"points": np.round(pts, 5).ravel().tolist(), "spread": float(np.percentile(np.abs(pts), 99))}

    def maps(self, level: int, bm: np.ndarray, bh: np.ndarray) -> dict[str, np.ndarray]:
        """Melanin, hemoglobin and shading maps ``c = B^-1 d`` (0 off the skin) on the level's skin box."""
        lv = self.levels[level]
        r0, r1, c0, c1 = lv.box
        b = np.column_stack([bm / np.linalg.norm(bm), bh / np.linalg.norm(bh), np.ones(3)])
        inv = np.linalg.inv(b)
        c = lv.density[r0:r1, c0:c1] @ inv.T
        c[~lv.on[r0:r1, c0:c1]] = 0.0
        return {"melanin": c[..., 0], "hemoglobin": c[..., 1], "shading": c[..., 2]}

    def choice(self, bm: np.ndarray, bh: np.ndarray) -> BasisChoice:
        """A user basis exactly as ``labrig translucency --basis FILE`` makes it (labrig.retouch.prepare)."""
        return BasisChoice(bm / np.linalg.norm(bm), bh / np.linalg.norm(bh), "user", "given vectors (--basis FILE)",
                           float("nan"), None)

    def target(self, e: EditSettings):
        return self.source.scaled(e.scale) if e.target is None else resolve_psf(e.target, "target")

    def preview(self, level: int, bm: np.ndarray, bh: np.ndarray, e: EditSettings) -> np.ndarray:
        """The edited image (linear) on the level's skin box: labrig.retouch.retouch on the reduced state's crop
        (outside the box the edit is the input), through the level's :class:`SkinEditCache` (the same image)."""
        lv = self.levels[level]
        key = (tuple(bm), tuple(bh), e)
        with self.lock:
            hit = lv.cache.get(key)
            if hit is not None:
                lv.cache.move_to_end(key)
                return hit
            # retouch's basis matrix of the user's vectors, as --basis FILE makes them
            b = basis_matrix(self.choice(bm, bh))
            img = lv.edit_cache(self.source).edit(b, self.target(e), edits=e.edits(), max_gain=e.max_gain)
            lv.cache[key] = img
            while len(lv.cache) > 24:
                lv.cache.popitem(last=False)
            return img

    def compose(self, level: int, bm: np.ndarray, bh: np.ndarray, e: EditSettings,
                base: bool = True) -> tuple[np.ndarray | None, np.ndarray, np.ndarray] | None:
        """``(A, W, B)`` on the level's skin box for this basis and edit (its JND settings aside):
        :meth:`preview` of any JND setting is ``A + f W`` (:meth:`SkinEditCache.compose_parts`, with ``f`` from
        :meth:`jnd_steps` and ``B``, the basis matrix; ``A``, the same for every basis, only with ``base``); None
        where the preview runs edit_skin itself."""
        lv = self.levels[level]
        with self.lock:
            b = basis_matrix(self.choice(bm, bh))
            parts = lv.edit_cache(self.source).compose_parts(b, self.target(e), max_gain=e.max_gain, base=base)
        return None if parts is None else (parts[0], parts[1], b)

    def jnd_steps(self, level: int, bm: np.ndarray, bh: np.ndarray) -> dict[str, float] | None:
        """The density per JND step (up and ``*_down``) of each component that the level's previews use for
        this basis (found in the background after its first preview; waited for here, outside the lock)."""
        from concurrent.futures import CancelledError

        lv = self.levels[level]
        for _ in range(3):
            with self.lock:
                fut = lv.edit_cache(self.source).jnd_future(basis_matrix(self.choice(bm, bh)))
            if fut is None:
                return None
            try:
                return {k: float(v) for k, v in dataclasses.asdict(fut.result()).items()}
            except CancelledError:  # dropped for a later basis while waited for: ask again
                continue
        return None

    def export_array(self, bm: np.ndarray, bh: np.ndarray, e: EditSettings) -> np.ndarray:
        """The full-resolution result, as ``labrig translucency`` computes it (specular added back)."""
        with self.lock:
            prep = dataclasses.replace(self.prep, basis=self.choice(bm, bh))
            res = retouch(prep, self.source, self.target(e), self.pixel_mm, edits=e.edits(), max_gain=e.max_gain)
        image = res.image
        if self.specular is not None:
            image = image + np.asarray(self.specular).reshape((self.h, self.w, -1))
        return image

    def output_encoding(self, out: str) -> str:
        """labrig translucency's output encoding for ``out`` (no --bits)."""
        enc = self.encoding if self.encoding in ("linear16", "srgb8", "srgb16") else "linear16"
        return "srgb8" if out.lower().endswith((".jpg", ".jpeg")) else enc

    def info(self) -> dict[str, Any]:
        prep = self.prep
        ica = self.runs[0]
        return {
            "path": os.path.basename(self.path), "width": self.w, "height": self.h, "encoding": self.encoding,
            "pixel_mm": self.pixel_mm, "source_psf": self.source_text, "describe": prep.describe(),
            "skin_fraction": prep.skin.fraction,
            "levels": [{"factor": lv.factor, "width": lv.prep.rgb.shape[1], "height": lv.prep.rgb.shape[0]}
                       for lv in self.levels],
            "default": {"melanin": self.default.melanin.tolist(), "hemoglobin": self.default.hemoglobin.tolist()},
            "ica": ica.as_dict(),
            "policy": {"melanin": self.ica_choice.melanin.tolist(), "hemoglobin": self.ica_choice.hemoglobin.tolist(),
                       "source": self.ica_choice.source, "reason": self.ica_choice.reason},
            "runs": [r.as_dict() for r in self.runs],
            "scatter": self.scatter,
            "axes": {"u1": U1.tolist(), "u2": U2.tolist()},
            "convention": "a handle (p1, p2) on the plane orthogonal to (1,1,1) is the unit vector "
                          "p1 u1 + p2 u2 + sqrt(1 - p1^2 - p2^2) (1,1,1)/sqrt(3): unit length, shading component "
                          "positive",
            "basis_matrix_default": basis_matrix(self.default).tolist(),
        }
