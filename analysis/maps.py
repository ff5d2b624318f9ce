"""Checks every 2-D map passes before it is filtered, and the box a mask selects.

Shared by the noise and spectrum estimates (:mod:`labrig.analysis.spectra`), the kernels
(:mod:`labrig.analysis.kernels`), the FFT engine (:mod:`labrig.analysis.deconvolution`) and the translucency
change (:mod:`labrig.analysis.translucency`), so that each refuses bad input with the same error.
"""

from __future__ import annotations

import math

import numpy as np

from labrig.errors import InputError

__all__ = ["positive_length", "all_finite", "check_map", "mask_box"]


def positive_length(value: float, name: str) -> float:
    """``value`` as a float, or InputError unless it is a positive finite length (mm)."""
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"must be a positive finite length in mm, got {value!r}", name=name)
    return v


def all_finite(a: np.ndarray) -> bool:
    """True if every element is finite, by one reduction (the exact check only if the sum is not finite)."""
    with np.errstate(over="ignore", invalid="ignore"):
        total = float(np.sum(a))  # native precision: an overflow only sends us to the exact check
    return math.isfinite(total) or bool(np.all(np.isfinite(a)))


def check_map(x: np.ndarray, name: str) -> np.ndarray:
    """``x`` as an array, or InputError unless it is a real 2-D map of at least 4x4 finite values."""
    a = np.asarray(x)
    if a.ndim != 2 or min(a.shape) < 4:
        raise InputError(f"expected a 2-D map of at least 4x4 pixels, got shape {a.shape}", name=name)
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise InputError(f"expected a real numeric array, got dtype {a.dtype}", name=name)
    # one reduction instead of a boolean map: a sum is finite iff every term is (barring float64 overflow,
    # which the exact check below then settles)
    if np.issubdtype(a.dtype, np.floating) and not all_finite(a):
        n = int(np.count_nonzero(~np.isfinite(a)))
        raise InputError(f"{n} pixel(s) are NaN or Inf; mask them (mask=...) or fill them before filtering",
                         name=name)
    return a


def mask_box(mask: np.ndarray | None, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Bounding box ``(y0, y1, x0, x1)`` (ends exclusive) of the True pixels of ``mask``; the whole map for
    None."""
    if mask is None:
        return 0, shape[0], 0, shape[1]
    m = np.asarray(mask, dtype=bool)
    if m.shape != shape:
        raise InputError(f"mask shape {m.shape} differs from the image's {shape}", name="mask")
    rows = np.flatnonzero(m.any(axis=1))
    cols = np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        raise InputError("mask selects no pixel; give a mask with the skin region set True", name="mask")
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
