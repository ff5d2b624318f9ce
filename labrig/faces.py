"""Face boxes for the skin map, from the Haar cascade OpenCV ships (``cv2.data``), and a pixel-scale check.

Viola and Jones's boosted cascade (CVPR 2001) with OpenCV's frontal-face model finds upright frontal faces
of at least ~24 px; profiles, tilted or occluded faces are missed, and the skin map then falls back to its
generic colour model (labrig.analysis.skin).

The scale check: the frontal-face box spans roughly the face's width at the cheekbones. Adult bizygomatic
breadth is 120..150 mm (anthropometric surveys, e.g. Farkas, Anthropometry of the Head and Face, 1994), and
the box is within about +-20 % of it, so a box of ``w`` px implies about ``140 / w`` mm per pixel; a stated
scale that makes the face narrower than 60 mm or wider than 300 mm cannot be right for a face.
"""

from __future__ import annotations

import numpy as np

from labrig.analysis.skin import Face

__all__ = ["detect_faces", "FACE_WIDTH_MM", "FACE_MIN_MM", "scale_from_faces", "check_scale", "scale_hint"]

#: Typical width of the frontal-face box on an adult face, mm (see the module notes).
FACE_WIDTH_MM = 140.0
#: Narrowest plausible face, mm: an image whose field of view is narrower holds no face (a skin close-up).
FACE_MIN_MM = 60.0
_PLAUSIBLE_MM = (FACE_MIN_MM, 300.0)


def detect_faces(rgb_linear: np.ndarray, *, min_size_px: int = 24) -> tuple[Face, ...]:
    """Frontal faces in a linear RGB image (largest first). Needs OpenCV (the ``rig`` extra)."""
    import cv2

    v = np.clip(np.nan_to_num(np.asarray(rgb_linear, dtype=np.float64)), 0.0, 1.0)
    enc = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.maximum(v, 0.0031308) ** (1 / 2.4) - 0.055)
    gray = (enc @ np.array([0.299, 0.587, 0.114]) * 255.0 + 0.5).astype(np.uint8)
    gray = cv2.equalizeHist(gray)
    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")  # type: ignore[attr-defined]
    if cascade.empty():
        return ()
    found = cascade.detectMultiScale(gray, scaleFactor=1.1, minNeighbors=5, minSize=(min_size_px, min_size_px))
    faces = [Face(int(x), int(y), int(w), int(h)) for x, y, w, h in (found if len(found) else [])]
    return tuple(sorted(faces, key=lambda f: -f.w * f.h))


def scale_from_faces(faces: tuple[Face, ...]) -> float | None:
    """Pixel pitch (mm) implied by the largest face, or None without a face."""
    return FACE_WIDTH_MM / faces[0].w if faces else None


def check_scale(pixel_mm: float, faces: tuple[Face, ...]) -> str | None:
    """A warning when the pixel pitch makes the largest face implausibly small or large, else None."""
    if not faces:
        return None
    width = faces[0].w * pixel_mm
    if _PLAUSIBLE_MM[0] <= width <= _PLAUSIBLE_MM[1]:
        return None
    est = scale_from_faces(faces)
    return (f"at {pixel_mm:g} mm per pixel the face found ({faces[0].w} px wide) is {width:.0f} mm wide, which "
            f"cannot be right for a face ({_PLAUSIBLE_MM[0]:.0f}..{_PLAUSIBLE_MM[1]:.0f} mm); the face suggests "
            f"about --pixel-mm {est:.2g}")


def scale_hint(rgb_linear: np.ndarray) -> str:
    """For an image without a pixel scale: what its largest face suggests (``"; the face found (W px wide) suggests
    about --pixel-mm P"``), or "" without a face or without OpenCV."""
    try:
        faces = detect_faces(rgb_linear)
    except ImportError:
        return ""
    est = scale_from_faces(faces)
    return "" if est is None else f"; the face found ({faces[0].w} px wide) suggests about --pixel-mm {est:.2g}"
