"""A painted analysis region: the brush of ``labrig app`` (issue 17, item 3) as a boolean mask, and the mask file
``labrig translucency --region FILE`` reads.

A brush region is a set of strokes, each a polyline of points ``(row, column)`` in full-resolution image
coordinates (continuous: pixel ``(i, j)`` covers rows ``i..i+1`` and columns ``j..j+1``, its centre at
``(i + 0.5, j + 0.5)``), painted with a round brush of ``radius`` pixels: a pixel belongs to the region when its
centre lies within ``radius`` of a stroke's polyline (a single point paints a disc). :func:`brush_mask` makes the
mask, :func:`write_mask` / :func:`read_mask` keep it as an 8-bit grey PNG (255 inside, 0 outside).

:class:`MaskRegion` carries a mask with its bounding box. It is a
:class:`labrig.analysis.region_search.Region` (the box, rows ``r0:r1``, columns ``c0:c1``), so code that knows only
rectangles sees the box; code that knows masks reads ``mask`` (the app runs ICA on ``mask`` and the skin's core
together, on the box).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.analysis.region_search import Region
from labrig.errors import ConfigError, InputError
from labrig.imageio_meta import orient

__all__ = ["MaskRegion", "brush_mask", "check_brush", "mask_box", "read_mask", "write_mask", "MAX_POINTS",
           "MAX_STROKES"]

#: Limits of one brush region (a person's painting; a request body stays far below the server's 1 MiB).
MAX_STROKES = 200
MAX_POINTS = 20000
#: Most pixel tests one brush region may cost (the segments' boxes, clipped to the image): about a second.
MAX_WORK = 60_000_000


@dataclass(frozen=True, eq=False)
class MaskRegion(Region):
    """A painted region: ``mask`` (H, W) bool and its bounding box ``r0:r1, c0:c1`` (the Region's fields);
    ``source`` names where it came from (a file, or "brush")."""

    mask: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool), repr=False)
    source: str | None = None

    @classmethod
    def of(cls, mask: np.ndarray, source: str | None = None) -> MaskRegion:
        r0, r1, c0, c1 = mask_box(mask)
        return cls(r0, r1, c0, c1, np.asarray(mask, dtype=bool), source)

    @property
    def pixels(self) -> int:
        return int(np.count_nonzero(self.mask))

    def __iter__(self) -> Any:  # the box, as a rectangle (r0, r1, c0, c1) reads
        return iter((self.r0, self.r1, self.c0, self.c1))


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The bounding box (r0, r1, c0, c1), end exclusive, of a non-empty mask."""
    m = np.asarray(mask, dtype=bool)
    rows, cols = np.nonzero(m.any(axis=1))[0], np.nonzero(m.any(axis=0))[0]
    if rows.size == 0:
        raise InputError("the painted region is empty", name="region")
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def check_brush(brush: Any, name: str = "brush") -> tuple[float, list[list[tuple[float, float]]]]:
    """A brush as the page sends it, ``{"radius": R, "strokes": [[[row, col], ...], ...]}``, checked:
    (radius, strokes). InputError naming the field otherwise."""
    if not isinstance(brush, dict):
        raise InputError('must be {"radius": R, "strokes": [[[row, col], ...], ...]}', name=name)
    r = brush.get("radius")
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not (math.isfinite(r) and 0.5 <= r <= 4096):
        raise InputError(f"must be a number of pixels within 0.5..4096, got {r!r}", name=f"{name}.radius")
    strokes = brush.get("strokes")
    if not (isinstance(strokes, list) and 0 < len(strokes) <= MAX_STROKES):
        raise InputError(f"must be a list of 1..{MAX_STROKES} strokes (lists of [row, col] points)",
                         name=f"{name}.strokes")
    out: list[list[tuple[float, float]]] = []
    total = 0
    for i, s in enumerate(strokes):
        if not (isinstance(s, list) and s):
            raise InputError("must be a non-empty list of [row, col] points", name=f"{name}.strokes[{i}]")
        pts = []
        for p in s:
            if not (isinstance(p, list) and len(p) == 2 and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in p)):
                raise InputError(f"points must be [row, col] pairs of finite numbers, got {p!r}",
                                 name=f"{name}.strokes[{i}]")
            pts.append((float(p[0]), float(p[1])))
        total += len(pts)
        out.append(pts)
    if total > MAX_POINTS:
        raise InputError(f"holds {total} points, more than {MAX_POINTS}; paint with fewer strokes",
                         name=f"{name}.strokes")
    return float(r), out


def brush_mask(strokes: list[list[tuple[float, float]]], radius: float, shape: tuple[int, int]) -> np.ndarray:
    """The pixels whose centres lie within ``radius`` of a stroke (each a polyline of (row, col) points; one
    point: a disc), on an image of ``shape`` (H, W); strokes may run off the image (clipped)."""
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w), dtype=bool)
    r2 = radius * radius
    boxes = []
    for s in strokes:
        pts = np.asarray(s, dtype=np.float64).reshape(-1, 2)
        for a, b in [(pts[0], pts[0])] if len(pts) == 1 else zip(pts[:-1], pts[1:], strict=True):
            lo = np.minimum(a, b) - radius
            hi = np.maximum(a, b) + radius
            i0, i1 = max(0, math.floor(lo[0] - 0.5)), min(h, math.ceil(hi[0] + 0.5))
            j0, j1 = max(0, math.floor(lo[1] - 0.5)), min(w, math.ceil(hi[1] + 0.5))
            if i0 < i1 and j0 < j1:
                boxes.append((a, b, i0, i1, j0, j1))
    work = sum((i1 - i0) * (j1 - j0) for _a, _b, i0, i1, j0, j1 in boxes)
    if work > MAX_WORK:
        raise InputError(f"is too large to paint ({work:.3g} pixel tests, at most {MAX_WORK:.3g}); use a smaller "
                         "radius or fewer, shorter strokes", name="brush")
    for a, b, i0, i1, j0, j1 in boxes:
        yy = np.arange(i0, i1, dtype=np.float64)[:, None] + 0.5
        xx = np.arange(j0, j1, dtype=np.float64)[None, :] + 0.5
        d = b - a
        L2 = float(d @ d)
        if L2 > 0:  # the nearest point of the segment: a + t d, t clipped to [0, 1]
            t = np.clip(((yy - a[0]) * d[0] + (xx - a[1]) * d[1]) / L2, 0.0, 1.0)
        else:
            t = np.zeros((1, 1))
        dy, dx = yy - (a[0] + t * d[0]), xx - (a[1] + t * d[1])
        out[i0:i1, j0:j1] |= dy * dy + dx * dx <= r2
    return out


def write_mask(path: str, mask: np.ndarray) -> None:
    """An 8-bit grey PNG: 255 inside the region, 0 outside (written atomically)."""
    import tempfile

    import cv2

    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tmp.png",
                               dir=os.path.dirname(path) or ".")  # this process's own: saves may run side by side
    os.close(fd)
    try:
        if not cv2.imwrite(tmp, np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8)):
            raise ConfigError(f"cannot write the region mask {path}", source="region")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _orientation(path: str) -> int:
    """The file's EXIF/TIFF Orientation (tag 274), 1 when it has none or Pillow cannot read it."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            value = int(im.getexif().get(274, 1))
    except Exception:  # no readable orientation: the stored frame is upright
        return 1
    return value if 1 <= value <= 8 else 1


def read_mask(path: str, shape: tuple[int, ...], option: str = "--region") -> MaskRegion:
    """A region mask file (PNG or TIFF, grey or colour, 8 or 16 bits; inside: a level of at least half the full
    scale, colour files by the mean of their colour channels), of the image's ``shape``, not empty."""
    import cv2

    if not os.path.isfile(path):
        raise ConfigError(f"{path}: no such file; give R0,R1,C0,C1 or a mask image (white inside) of the input's "
                          "size, e.g. the NAME.region.png labrig app writes", source=option)
    a = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if a is None or a.dtype not in (np.uint8, np.uint16) or a.ndim not in (2, 3):
        raise ConfigError(f"{path}: cannot read it as an 8- or 16-bit PNG or TIFF mask (white inside the region)",
                          source=option)
    a = orient(a, _orientation(path))  # upright, as images and --mask files are read (IMREAD_UNCHANGED ignores it)
    full = 255.0 if a.dtype == np.uint8 else 65535.0
    v = a.astype(np.float64) / full
    if v.ndim == 3:
        v = v[..., :3].mean(axis=2) if v.shape[2] >= 3 else v[..., 0]
    m = v >= 0.5
    if m.shape != tuple(shape[:2]):
        raise ConfigError(f"{path}: the mask is {m.shape[1]}x{m.shape[0]} px, the input {shape[1]}x{shape[0]}; give "
                          "a mask of the input's size", source=option)
    if not m.any():
        raise ConfigError(f"{path}: the mask is empty (no pixel at or above half the full scale); paint the region "
                          "white", source=option)
    return MaskRegion.of(m, os.path.abspath(path))
