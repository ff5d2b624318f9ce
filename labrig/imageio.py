"""Reading and writing RGB images for the translucency tools: linear 16-bit TIFF/PNG and 8-bit sRGB.

Values inside labrig are linear RGB relative to the file's full scale (0..1), colour order RGB (OpenCV's BGR
stays in this module). 8-bit files are taken as sRGB-encoded and linearized with the IEC 61966-2-1 transfer
function on the way in, re-encoded on the way out; 16-bit files are taken as linear (camera data, as labrig
writes them) unless ``encoding="srgb"`` is given. Out-of-range values are clipped on writing, and the count
of clipped pixels is returned, never hidden.

The pixel scale (mm) is read from and written to TIFF resolution tags (ResolutionUnit centimetre) where
present.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from labrig.errors import InputError

__all__ = ["Image", "WriteReport", "srgb_to_linear", "linear_to_srgb", "read_image", "write_image"]


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding: ``v/12.92`` for ``v <= 0.04045`` else ``((v + 0.055)/1.055)^2.4``; v in [0, 1]."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((np.maximum(v, 0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding: ``12.92 x`` for ``x <= 0.0031308`` else ``1.055 x^(1/2.4) - 0.055``."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


@dataclass
class Image:
    """A decoded image.

    Attributes
    ----------
    rgb : ndarray, shape (H, W, 3), float64
        Linear RGB relative to full scale.
    encoding : str
        ``"linear16"``, ``"srgb8"``, ``"srgb16"`` or ``"float"`` (the file's own encoding, reused on writing).
    pixel_mm : float or None
        Pixel pitch from the file's resolution tags, mm.
    path : str
    """

    rgb: np.ndarray
    encoding: str
    pixel_mm: float | None
    path: str


@dataclass(frozen=True)
class WriteReport:
    """What writing had to clip: pixels with any channel below 0 or above full scale."""

    path: str
    n_below_zero: int
    n_above_one: int


def _as_rgb(a: np.ndarray, path: str, bgr: bool) -> np.ndarray:
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{path}: expected a 3-channel colour image, got shape {a.shape}; convert it to RGB",
                         name="INPUT")
    return a[..., ::-1] if bgr else a


def read_image(path: str | os.PathLike, *, encoding: str | None = None) -> Image:
    """Read a TIFF, PNG or JPEG file as linear RGB.

    Parameters
    ----------
    path : path-like
    encoding : {"linear", "srgb"}, optional
        Override the default interpretation (8-bit: sRGB, 16-bit: linear).

    Returns
    -------
    Image
    """
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise InputError(f"{p}: no such file", name="INPUT")
    if encoding not in (None, "linear", "srgb"):
        raise InputError(f"encoding must be 'linear' or 'srgb', got {encoding!r}", name="encoding")
    ext = os.path.splitext(p)[1].lower()
    pixel_mm = None
    if ext in (".tif", ".tiff"):
        import tifffile

        try:
            with tifffile.TiffFile(p) as tf:
                page = tf.pages[0]
                a = page.asarray()
                pixel_mm = _tiff_pixel_mm(page)
        except (tifffile.TiffFileError, ValueError, IndexError, KeyError, OSError, EOFError) as err:
            raise InputError(f"{p}: cannot be read as a TIFF image ({type(err).__name__}: {err})",
                             name="INPUT") from None
        a = _as_rgb(np.asarray(a), p, bgr=False)
    elif ext in (".png", ".jpg", ".jpeg"):
        import cv2

        decoded = cv2.imread(p, cv2.IMREAD_UNCHANGED)
        if decoded is None:
            raise InputError(f"{p}: cannot be decoded as an image", name="INPUT")
        a = _as_rgb(np.asarray(decoded), p, bgr=True)
    else:
        raise InputError(f"{p}: unsupported file type {ext!r}; use .tif, .png or .jpg", name="INPUT")
    if a.dtype == np.uint8:
        v = a.astype(np.float64) / 255.0
        enc = "srgb8" if encoding != "linear" else "linear8"
    elif a.dtype == np.uint16:
        v = a.astype(np.float64) / 65535.0
        enc = "srgb16" if encoding == "srgb" else "linear16"
    elif np.issubdtype(a.dtype, np.floating):
        v = a.astype(np.float64)
        enc = "srgb_float" if encoding == "srgb" else "float"
        if not np.all(np.isfinite(v)):
            raise InputError(f"{p}: {int(np.count_nonzero(~np.isfinite(v)))} NaN/Inf values", name="INPUT")
    else:
        raise InputError(f"{p}: unsupported sample type {a.dtype}; use 8/16-bit integers or float", name="INPUT")
    rgb = srgb_to_linear(v) if enc.startswith("srgb") else v
    return Image(rgb=np.ascontiguousarray(rgb), encoding=enc, pixel_mm=pixel_mm, path=p)


def _tiff_pixel_mm(page) -> float | None:
    tags = page.tags
    if "XResolution" not in tags or "ResolutionUnit" not in tags:
        return None
    num, den = tags["XResolution"].value
    unit = int(tags["ResolutionUnit"].value)
    if num <= 0 or den <= 0:
        return None
    per_unit = num / den  # pixels per unit
    mm_per_unit = {2: 25.4, 3: 10.0}.get(unit)
    return None if mm_per_unit is None else mm_per_unit / per_unit


def write_image(path: str | os.PathLike, rgb: np.ndarray, *, encoding: str = "linear16",
                pixel_mm: float | None = None) -> WriteReport:
    """Write linear RGB (relative to full scale) to a file.

    Parameters
    ----------
    path : path-like
        ``.tif``/``.tiff`` (tifffile) or ``.png``/``.jpg`` (OpenCV).
    rgb : ndarray, shape (H, W, 3)
        Linear values; outside [0, 1] they are clipped and counted.
    encoding : str
        ``"linear16"`` (16-bit linear), ``"srgb8"`` (8-bit sRGB), ``"srgb16"`` (16-bit sRGB) or ``"float"``
        (32-bit float TIFF, unclipped).
    pixel_mm : float, optional
        Stored in TIFF resolution tags.

    Returns
    -------
    WriteReport
    """
    p = os.fspath(path)
    a = np.asarray(rgb, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"expected (H, W, 3), got {a.shape}", name="rgb")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{int(np.count_nonzero(~np.isfinite(a)))} NaN/Inf values; nothing written to {p}",
                         name="rgb")
    ext = os.path.splitext(p)[1].lower()
    if ext not in (".tif", ".tiff", ".png", ".jpg", ".jpeg"):
        raise InputError(f"{p}: unsupported file type {ext!r}; use .tif, .png or .jpg", name="OUTPUT")
    n_lo = int(np.count_nonzero(np.any(a < 0, axis=2)))
    n_hi = int(np.count_nonzero(np.any(a > 1, axis=2)))
    if encoding == "float":
        if ext not in (".tif", ".tiff"):
            raise InputError("float output needs a .tif file", name="OUTPUT")
        data = a.astype(np.float32)
        n_lo = n_hi = 0
    else:
        c = np.clip(a, 0.0, 1.0)
        if encoding in ("linear16", "float", "linear8"):
            v = c
        elif encoding in ("srgb8", "srgb16", "srgb_float"):
            v = linear_to_srgb(c)
        else:
            raise InputError(f"unknown encoding {encoding!r}", name="encoding")
        if encoding.endswith("8"):
            if ext in (".tif", ".tiff", ".png", ".jpg", ".jpeg"):
                data = np.rint(v * 255.0).astype(np.uint8)
        else:
            if ext in (".jpg", ".jpeg"):
                raise InputError("JPEG holds 8 bits only; write .png or .tif for 16-bit output", name="OUTPUT")
            data = np.rint(v * 65535.0).astype(np.uint16)
    if ext in (".tif", ".tiff"):
        import tifffile

        if pixel_mm is not None and pixel_mm > 0:
            tifffile.imwrite(p, data, photometric="rgb", resolution=(10.0 / pixel_mm, 10.0 / pixel_mm),
                             resolutionunit="CENTIMETER")
        else:
            tifffile.imwrite(p, data, photometric="rgb")
    else:
        import cv2

        if not cv2.imwrite(p, np.ascontiguousarray(data[..., ::-1])):
            raise InputError(f"{p}: OpenCV could not write the file (check the folder exists)", name="OUTPUT")
    return WriteReport(path=p, n_below_zero=n_lo, n_above_one=n_hi)
