"""Real photographs that ship inside public packages, with hand-drawn regions, and the scores the translucency
tools are held to on them (``python bench/real_images.py``, tests/translucency/test_real_images.py, the demo).

Nothing is downloaded and no image is committed: each photograph is read from the installed package that
ships it. Both are public-domain portraits (works of the US government):

- ``astronaut``: Eileen Collins, NASA portrait (scikit-image, ``skimage/data/astronaut.png``, 512x512 PNG);
- ``grace_hopper``: Rear Admiral Grace Hopper, US Navy portrait (Matplotlib,
  ``mpl-data/sample_data/grace_hopper.jpg``, 512x600 JPEG, 4:2:0 chroma).

The regions were drawn by hand on a 10-px grid (rows, columns in pixels): the face's skin as a polygon with
eyes, brows, glasses and mouth cut out, and areas that are clearly not skin (flag, backdrop, suit, helmet,
uniform). Scores are taken on those regions, never on the skin map itself.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Photo", "PHOTOS", "available", "photo_path", "region_mask", "score_photo", "codes8", "psnr", "fine_detail",
           "SOURCE_PSF", "PIXEL_MM"]

#: The README's example PSF (Jensen et al. 2001 Skin1 as a dipole, docs/physics.md §5) and the pixel pitch of issue
#: 16's command, which the bench and the tests keep for comparison. It is no scale for these two portraits: their
#: faces would be 23 and 58 mm wide; each photograph's own scale is :attr:`Photo.pixel_mm`.
SOURCE_PSF = "dipole:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"
PIXEL_MM = 0.25

Box = tuple[int, int, int, int]  # r0, r1, c0, c1


@dataclass(frozen=True)
class Photo:
    name: str
    package: str
    relpath: str  # inside the package
    credit: str
    face: tuple[tuple[int, int], ...]  # polygon, (row, col) vertices
    face_cut: tuple[Box, ...]  # not skin inside the polygon: eyes, brows, glasses, mouth
    not_skin: tuple[Box, ...]
    #: mm per pixel on the skin that the face implies: OpenCV's frontal-face box (astronaut 93 px, Grace Hopper
    #: 231 px) taken as 140 mm wide (labrig.faces.scale_from_faces; Farkas 1994's adult bizygomatic breadth), 2 digits
    pixel_mm: float


PHOTOS = {
    "astronaut": Photo(
        "astronaut", "skimage", "data/astronaut.png", "Eileen Collins, NASA (public domain), via scikit-image",
        face=((85, 192), (85, 250), (105, 262), (135, 262), (160, 245), (170, 228), (165, 212), (150, 195),
              (125, 188), (100, 188)),
        face_cut=((92, 110, 193, 224), (92, 110, 230, 260), (136, 156, 203, 247)),
        not_skin=((20, 200, 0, 50), (10, 60, 310, 380), (330, 480, 40, 130), (380, 480, 300, 440),
                  (120, 200, 380, 410)),
        pixel_mm=1.5),
    "grace_hopper": Photo(
        "grace_hopper", "matplotlib", "mpl-data/sample_data/grace_hopper.jpg",
        "Grace Hopper, US Navy (public domain), via Matplotlib",
        face=((236, 182), (236, 338), (280, 345), (320, 320), (340, 285), (340, 245), (315, 205), (280, 180)),
        face_cut=((266, 288, 232, 298),),
        not_skin=((150, 330, 420, 505), (0, 200, 0, 130), (450, 590, 20, 150), (480, 590, 380, 500)),
        pixel_mm=0.61),
}


def photo_path(name: str) -> str | None:
    """Where the installed package keeps the photograph, or None when the package is not installed."""
    photo = PHOTOS[name]
    spec = importlib.util.find_spec(photo.package)
    if spec is None or not spec.submodule_search_locations:
        return None
    path = os.path.join(list(spec.submodule_search_locations)[0], photo.relpath)
    return path if os.path.isfile(path) else None


def available() -> list[str]:
    return [n for n in PHOTOS if photo_path(n) is not None]


def region_mask(shape: tuple[int, int], polygon: tuple[tuple[int, int], ...] = (), boxes: tuple[Box, ...] = (),
                cut: tuple[Box, ...] = ()) -> np.ndarray:
    """Bool (H, W): inside the polygon (even-odd rule on pixel centres) or any box, minus the cut boxes."""
    rows, cols = np.mgrid[: shape[0], : shape[1]].astype(np.float64) + 0.5
    m = np.zeros(shape, bool)
    if polygon:
        pr = np.array([p[0] for p in polygon], float)
        pc = np.array([p[1] for p in polygon], float)
        inside = np.zeros(shape, bool)
        for i in range(len(pr)):
            r1, c1, r2, c2 = pr[i - 1], pc[i - 1], pr[i], pc[i]
            crosses = (r1 > rows) != (r2 > rows)
            with np.errstate(divide="ignore", invalid="ignore"):
                c_at = c1 + (rows - r1) * (c2 - c1) / (r2 - r1)
            inside ^= crosses & (cols < c_at)
        m |= inside
    for r0, r1, c0, c1 in boxes:
        m[r0:r1, c0:c1] = True
    for r0, r1, c0, c1 in cut:
        m[r0:r1, c0:c1] = False
    return m


def codes8(x: np.ndarray) -> np.ndarray:
    from labrig.imageio import linear_to_srgb

    return np.round(np.clip(linear_to_srgb(np.clip(x, 0.0, 1.0)), 0.0, 1.0) * 255.0)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a - b) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def fine_detail(x: np.ndarray, where: np.ndarray) -> float:
    """Mean squared Laplacian of the luminance codes inside ``where`` (eroded): the fine detail."""
    from scipy import ndimage

    y = x @ np.array([0.299, 0.587, 0.114])
    lap = ndimage.laplace(y)
    inner = ndimage.binary_erosion(where, iterations=2)
    return float(np.mean(lap[inner] ** 2))


def score_photo(name: str, *, method: str = "components", pixel_mm: float = PIXEL_MM,
                source: str = SOURCE_PSF) -> dict[str, Any]:
    """Run the CLI's path (labrig.retouch) on a shipped photograph at x2, x0.5 and the x2 -> x0.5 round trip,
    and score it on the hand-drawn regions (see the module notes)."""
    from labrig.analysis.translucency import parse_psf_spec
    from labrig.imageio import read_image
    from labrig.retouch import prepare, retouch

    path = photo_path(name)
    if path is None:
        raise FileNotFoundError(f"{PHOTOS[name].package} is not installed; it ships the photograph {name!r}")
    photo = PHOTOS[name]
    img = read_image(path)
    x = img.rgb
    hw = x.shape[:2]
    face = region_mask(hw, photo.face, cut=photo.face_cut)
    not_skin = region_mask(hw, boxes=photo.not_skin)
    src = parse_psf_spec(source)
    chroma = getattr(img, "chroma_subsampling", None)
    prep = prepare(x, img.encoding, method=method, pixel_mm=pixel_mm, chroma_subsampling=chroma,
                   jpeg=getattr(img, "jpeg", None))  # a JPEG's own noise model, as labrig translucency reads it
    up = retouch(prep, src, src.scaled(2.0), pixel_mm)
    down = retouch(prep, src, src.scaled(0.5), pixel_mm)
    basis = None if prep.basis is None else (prep.basis.melanin, prep.basis.hemoglobin)
    prep2 = prepare(up.image, img.encoding, method=method, pixel_mm=pixel_mm,
                    basis=basis if basis is not None else "default", chroma_subsampling=chroma)
    back = retouch(prep2, src.scaled(2.0), src, pixel_mm)
    c0 = codes8(x)
    c_up, c_down, c_back = codes8(up.image), codes8(down.image), codes8(back.image)
    skin = prep.skin.weight > 0
    mean_in = x[face].mean(axis=0)
    return {
        "name": name, "method": method, "basis": None if prep.basis is None else prep.basis.source,
        "skin_fraction": float(skin.mean()),
        "face_recall": float(np.mean(skin[face])),  # the face's drawn skin inside the map
        "not_skin_in_map": float(np.mean(skin[not_skin])),  # drawn non-skin inside the map
        "noise_codes": tuple(float(s) for s in prep.code_sigma),
        "x2_mean_shift": float(np.max(np.abs(up.image[face].mean(axis=0) / mean_in - 1.0))),
        "x2_smoothing": fine_detail(c_up, face) / fine_detail(c0, face),
        "x2_not_skin_levels": float(np.max(np.abs(c_up[not_skin] - c0[not_skin]))),
        "x2_new_clipped": float(np.mean(np.any(up.image > 1.0, axis=2) & ~np.any(x >= 1.0, axis=2)
                                        | np.any(up.image < 0.0, axis=2))),
        "x05_psnr": psnr(c_down[face], c0[face]),
        "x05_sharpening": fine_detail(c_down, face) / fine_detail(c0, face),
        "x05_delivered_to": down.report["delivered_to"],
        "roundtrip_psnr": psnr(c_back[face], c0[face]),
    }
