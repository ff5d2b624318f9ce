"""argparse value types that refuse impossible numbers with a message naming the range (not a traceback)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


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
