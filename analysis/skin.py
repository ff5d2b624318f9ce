"""Where the skin is: a per-pixel skin weight in [0, 1] for photographs, the rig's PP/PS pairs and the
simulated world alike.

The pigment-density model (docs/physics.md §2) gives a necessary condition only: with the basis
``(b_M, b_H, 1)`` every density has coordinates, and skin is where the melanin and hemoglobin coordinates
are not negative relative to the illuminant's white. Red, orange and brown objects, hair, lips and wood
pass that test. What separates them is a colour model of skin (survey: Kakumanu, Makrogiannis and
Bourbakis, Pattern Recognition 40:1106, 2007): in the chroma plane (Cb, Cr) of ITU-R BT.601 YCbCr on the
sRGB-encoded values, skin of every tone falls in a compact region (Chai and Ngan, IEEE TCSVT 9:551, 1999,
eq. 2: Cr 133..173, Cb 77..127), which is the generic model here. Where a face was found (the caller
passes its boxes, e.g. from OpenCV's Haar cascade, :mod:`labrig.faces`), the model is instead a Gaussian
fitted robustly to the chroma of the face's central ellipse, in the spirit of Jones and Rehg (IJCV 46:81,
2002), who model skin and non-skin colour densities from data; this image's own face is the data.

The binary map (colour model AND density test AND usable level) is cleaned morphologically (opening, small
holes closed, small specks and components away from the faces dropped) and feathered inward over a few
pixels, so the weight is exactly 0 outside the skin and rises smoothly inside it.

The map is built with the fixed default basis, never with an ICA basis estimated on it, so that
map -> ICA -> map cannot confirm itself. Where it fails (docs/translucency.md, "Skin map"): skin-coloured
backdrops and wood touching the face, strongly coloured light, faces the detector misses (profiles,
occlusions), and monochrome images.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN_RGB, DEFAULT_MELANIN_RGB
from labrig.errors import InputError

__all__ = ["Face", "SkinMap", "estimate_white", "skin_map", "usable_levels", "chroma", "GENERIC_CR", "GENERIC_CB"]

#: Chai and Ngan (1999) eq. 2: the skin chroma box on 8-bit YCbCr.
GENERIC_CR = (133.0, 173.0)
GENERIC_CB = (77.0, 127.0)


@dataclass(frozen=True)
class Face:
    """A face box in pixels: columns x..x+w, rows y..y+h."""

    x: int
    y: int
    w: int
    h: int

    def seed(self, shape: tuple[int, int]) -> np.ndarray:
        """The face's central ellipse (cheeks, nose, forehead, chin), where skin dominates: bool (H, W)."""
        rows, cols = np.ogrid[: shape[0], : shape[1]]
        cy, cx = self.y + 0.55 * self.h, self.x + 0.5 * self.w
        ry, rx = 0.36 * self.h, 0.30 * self.w
        return ((rows - cy) / ry) ** 2 + ((cols - cx) / rx) ** 2 <= 1.0


@dataclass(frozen=True)
class SkinMap:
    """A skin weight map and how it was made."""

    weight: np.ndarray  # (H, W) float32 in [0, 1]; exactly 0 outside the skin
    white: np.ndarray  # (3,) illuminant estimate, linear
    model: str  # "face" (Gaussian fitted to the faces' chroma) or "generic" (Chai & Ngan box)
    faces: tuple[Face, ...]
    n_dark: int  # pixels below the noise floor (excluded, left as they were)
    n_saturated: int  # pixels with a channel at full scale (excluded)
    chroma_mean: tuple[float, float] | None = None  # (Cb, Cr) of the face model
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def fraction(self) -> float:
        return float(np.mean(self.weight > 0))

    def describe(self) -> str:
        src = (f"colour model fitted to {len(self.faces)} face(s)" if self.model == "face"
               else "generic skin chroma (no face found)")
        return (f"skin {100 * self.fraction:.1f} % of pixels ({src}); {self.n_dark} dark and "
                f"{self.n_saturated} saturated pixel(s) excluded and left as they were")


def chroma(rgb_linear: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Y, Cb, Cr) of ITU-R BT.601 on 8-bit sRGB-encoded values (Y 0..255, Cb/Cr centred on 128)."""
    v = np.clip(rgb_linear, 0.0, 1.0)
    # IEC 61966-2-1 encoding.
    e = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.maximum(v, 0.0031308) ** (1 / 2.4) - 0.055) * 255.0
    r, g, b = e[..., 0], e[..., 1], e[..., 2]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    cb = 128.0 + 0.564 * (b - y)  # BT.601: Cb = 0.564 (B - Y), Cr = 0.713 (R - Y)
    cr = 128.0 + 0.713 * (r - y)
    return y, cb, cr


def estimate_white(rgb: np.ndarray, *, usable: np.ndarray | None = None, percentile: float = 99.0) -> np.ndarray:
    """Illuminant estimate: white patch on the brightest near-neutral pixels (Land's retinex white patch,
    made robust by a percentile instead of the maximum, which a specular highlight or a clipped pixel sets).

    Returns linear RGB (3,), each channel > 0; at least the image's per-channel percentile level."""
    x = np.asarray(rgb, dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(x), axis=1) & np.all(x > 0, axis=1)
    if usable is not None:
        ok &= np.asarray(usable, dtype=bool).reshape(-1)
    if not ok.any():
        raise InputError("no pixel has a positive value in all three channels; is the image empty?", name="image")
    x = x[ok]
    lum = x.mean(axis=1)
    bright = x[lum >= np.percentile(lum, percentile)]
    w = np.median(bright, axis=0)
    # A coloured scene has no white: never let the estimate fall below what the channels themselves reach.
    top = np.percentile(x, percentile, axis=0)
    return np.maximum(w, top).clip(1e-6, None)


def usable_levels(rgb: np.ndarray, rel_noise: np.ndarray | None, *, max_rel_noise: float = 0.15,
                  full_scale: float = 1.0, saturation: float = 0.995) -> tuple[np.ndarray, np.ndarray]:
    """(dark, saturated) bool (H, W): a channel whose relative noise exceeds ``max_rel_noise`` (its density is
    noise, and its logarithm blows up towards 0), or a channel at ``saturation`` of full scale."""
    x = np.asarray(rgb)
    if rel_noise is None:
        dark = ~np.all(x > 1e-4 * full_scale, axis=-1)
    else:
        dark = np.any(~(rel_noise <= max_rel_noise), axis=-1)
    sat = np.any(x >= saturation * full_scale, axis=-1)
    return dark & ~sat, sat


def _robust_gaussian(p: np.ndarray, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of 2-D points with outliers (eyes, brows, nostrils) trimmed at Mahalanobis 2.5."""
    mu = np.median(p, axis=0)
    cov = np.cov(p.T) + 1e-6 * np.eye(2)
    keep = np.ones(len(p), bool)
    for _ in range(iterations):
        q = p - mu
        m2 = np.einsum("ni,ij,nj->n", q, np.linalg.inv(cov), q)
        keep = m2 <= 2.5**2
        if keep.sum() < 20:
            break
        mu = p[keep].mean(axis=0)
        # Trimming at 2.5 sigma keeps 95.6 % of a 2-D Gaussian, whose variance it shrinks by a factor
        # 1 - 2.5^2 exp(-2.5^2/2)/(2 (1 - exp(-2.5^2/2))) = 0.857: undo it.
        cov = np.cov(p[keep].T) / 0.857 + 1e-6 * np.eye(2)
    return mu, cov


def skin_map(rgb: np.ndarray, *, faces: Sequence[Face] = (), rel_noise: np.ndarray | None = None,
             usable: np.ndarray | None = None, white: np.ndarray | None = None, max_rel_noise: float = 0.15,
             colour_sigma: float = 3.0, density_tolerance: float = 0.05, feather_px: float | None = None,
             min_fraction: float = 0.002) -> SkinMap:
    """Skin weight of a linear RGB image.

    Parameters
    ----------
    rgb : ndarray (H, W, 3)
        Linear RGB relative to full scale.
    faces : sequence of Face
        Face boxes (e.g. :func:`labrig.faces.detect_faces`); none: the generic chroma model.
    rel_noise : ndarray (H, W, 3), optional
        Relative noise of each value (the density's standard deviation), e.g. from the 8-bit quantization
        model of :mod:`labrig.analysis.photo_noise`; sets the dark floor. None: only zeros are dark.
    usable : bool (H, W), optional
        Pixels the caller knows to be valid (e.g. a session's unsaturated, referenced pixels).
    white : (3,), optional
        Illuminant; default :func:`estimate_white`.
    max_rel_noise : float
        Dark floor: a pixel with a channel noisier than this (relative) is excluded.
    colour_sigma : float
        Mahalanobis radius of the face colour model that still counts as skin.
    density_tolerance : float
        How negative (nepers) a melanin or hemoglobin coordinate may be and still be skin.
    feather_px : float, optional
        Width of the inward feather; default 1 % of the larger face's width, at least 2 px.
    min_fraction : float
        Components smaller than this fraction of the image (or of the largest face) are dropped.

    Returns
    -------
    SkinMap
    """
    x = np.asarray(rgb, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[0] < 8 or x.shape[1] < 8:
        raise InputError(f"expected an (H, W, 3) colour image of at least 8x8 pixels, got shape {x.shape}",
                         name="image")
    hw = x.shape[:2]
    finite = np.all(np.isfinite(x), axis=2)
    xs = np.where(finite[..., None], x, 0.0)
    dark, sat = usable_levels(xs, rel_noise, max_rel_noise=max_rel_noise)
    ok = finite & ~dark & ~sat
    if usable is not None:
        u = np.asarray(usable, dtype=bool)
        if u.shape != hw:
            raise InputError(f"usable mask shape {u.shape} differs from the image's {hw}", name="usable")
        ok &= u
    notes: list[str] = []
    w_ill = estimate_white(xs, usable=ok if ok.any() else None) if white is None else np.asarray(white, float)
    y, cb, cr = chroma(xs / w_ill.max())
    # Density test with the fixed default basis (docs/physics.md §2): c = B^-1 d, melanin and hemoglobin >= 0.
    basis = np.column_stack([DEFAULT_MELANIN_RGB, DEFAULT_HEMOGLOBIN_RGB, np.ones(3)])
    with np.errstate(divide="ignore", invalid="ignore"):
        d = -np.log(np.where(ok[..., None], xs, 1.0) / w_ill)
    c = np.tensordot(d, np.linalg.inv(basis).T, axes=1)
    pigment_ok = (c[..., 0] >= -density_tolerance) & (c[..., 1] >= -density_tolerance)

    faces = tuple(faces)
    model = "generic"
    mean = None
    generic = (cr >= GENERIC_CR[0]) & (cr <= GENERIC_CR[1]) & (cb >= GENERIC_CB[0]) & (cb <= GENERIC_CB[1])
    colour = generic
    if faces:
        seed = np.zeros(hw, bool)
        for f in faces:
            seed |= f.seed(hw)
        seed &= ok & pigment_ok
        if seed.sum() >= 50:
            p = np.column_stack([cb[seed], cr[seed]])
            mu, cov = _robust_gaussian(p)
            q = np.stack([cb - mu[0], cr - mu[1]], axis=-1)
            m2 = np.einsum("...i,ij,...j->...", q, np.linalg.inv(cov), q)
            colour = m2 <= colour_sigma**2
            model, mean = "face", (float(mu[0]), float(mu[1]))
        else:
            notes.append("the faces found hold too few usable pixels for a colour model; generic chroma used")
    binary = colour & pigment_ok & ok
    binary = _clean(binary, faces, min_fraction)
    face_w = max((f.w for f in faces), default=0)
    fw = float(feather_px) if feather_px is not None else max(2.0, 0.01 * face_w)
    if binary.any():
        dist = ndimage.distance_transform_edt(binary)
        t = np.clip(dist / fw, 0.0, 1.0)
        weight = (t * t * (3.0 - 2.0 * t)).astype(np.float32)  # smoothstep: 0 at the edge, 1 inside
    else:
        weight = np.zeros(hw, np.float32)
    return SkinMap(weight=weight, white=w_ill, model=model, faces=faces, n_dark=int(np.count_nonzero(dark)),
                   n_saturated=int(np.count_nonzero(sat)), chroma_mean=mean, notes=tuple(notes))


def _clean(binary: np.ndarray, faces: tuple[Face, ...], min_fraction: float) -> np.ndarray:
    """Opening (drop specks and thin bridges), small holes closed, small or isolated components dropped."""
    st = ndimage.generate_binary_structure(2, 1)
    m = ndimage.binary_opening(binary, structure=st, iterations=1)
    area_ref = max((f.w * f.h for f in faces), default=binary.size)
    # Close holes smaller than 0.2 % of the reference area (pores, noise); eyes, nostrils, mouth stay open.
    holes, n = ndimage.label(~m)
    if n:
        sizes = np.bincount(holes.ravel())
        small = sizes < 0.002 * area_ref
        small[0] = False
        m |= small[holes]
    lab, n = ndimage.label(m)
    if not n:
        return m
    sizes = np.bincount(lab.ravel())
    keep = sizes >= min_fraction * area_ref
    keep[0] = False
    if faces:
        # Components touching a face are skin; others must be large (a neck, hands, an arm).
        touch = np.zeros(n + 1, bool)
        for f in faces:
            touch[np.unique(lab[f.y:f.y + f.h, f.x:f.x + f.w])] = True
        keep &= touch | (sizes >= 0.1 * area_ref)
        keep[0] = False
    return keep[lab]
