"""argparse value types that refuse impossible numbers with a message naming the range (not a traceback)."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from typing import TYPE_CHECKING

from labrig.errors import ConfigError

if TYPE_CHECKING:
    from labrig.region_mask import MaskRegion


def int_in(lo: int, hi: int, what: str) -> Callable[[str], int]:
    """An integer option within [lo, hi]; '1e6' is accepted when it is a whole number."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            try:
                f = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{text!r} is not a whole number ({what})") from None
            if not math.isfinite(f) or f != int(f):
                raise argparse.ArgumentTypeError(f"{text!r} is not a whole number ({what})") from None
            value = int(f)
        if not lo <= value <= hi:
            top = f"{hi:g}" if hi >= 10**12 else str(hi)  # 1e+12, but 4294967295 in full
            raise argparse.ArgumentTypeError(f"{text} is outside {lo}..{top} ({what})")
        return value

    return parse


def positive_float(what: str) -> Callable[[str], float]:
    """A finite number > 0."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number ({what})") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{text} must be a finite number above 0 ({what})")
        return value

    return parse


def float_in(lo: float, hi: float, what: str) -> Callable[[str], float]:
    """A finite number within [lo, hi]."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number ({what})") from None
        if not (math.isfinite(value) and lo <= value <= hi):
            raise argparse.ArgumentTypeError(f"{text} is outside {lo:g}..{hi:g} ({what})")
        return value

    return parse


def parse_region(text: str | None, shape: tuple[int, ...], what: str = "image", *,
                 masks: bool = True) -> tuple[int, int, int, int] | MaskRegion | None:
    """``--region R0,R1,C0,C1`` (rows r0:r1, columns c0:c1 of ``shape``), checked; None when not given.

    ``--region FILE`` (``masks``): a mask image of the input's size, white inside (e.g. the ``NAME.region.png``
    of a region painted in ``labrig app``), as a :class:`labrig.region_mask.MaskRegion`: the mask and its
    bounding box (a Region; code that knows only rectangles sees the box)."""
    if text is None:
        return None
    try:
        r0, r1, c0, c1 = (int(v) for v in text.split(","))
    except ValueError:
        if masks and ("," not in text or os.path.isfile(text)):  # a mask file's name may hold a comma
            from labrig.region_mask import read_mask

            return read_mask(text, shape)
        hint = " or a mask image FILE (white inside)" if masks else ""
        raise ConfigError(f"--region must be four integers R0,R1,C0,C1{hint}, got {text!r}",
                          source="--region") from None
    if not (0 <= r0 < r1 <= shape[0] and 0 <= c0 < c1 <= shape[1]):
        raise ConfigError(f"--region {text} lies outside the {shape[0]}x{shape[1]} (rows x columns) {what}",
                          source="--region")
    return (r0, r1, c0, c1)
