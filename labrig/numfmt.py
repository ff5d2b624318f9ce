"""Numbers as a scientist writes them: an estimate with its interval, to the digits the interval supports.

One function, :func:`format_estimate`, used by the report's tables, the PSF figures and ``labrig fit-psf``'s
summary; :func:`format_interval` is the same without a centre value, :func:`format_number` a bare value.

Digits: the uncertainty u is the smaller half-width of the interval (median - low, high - median; half the
width when no median is given). It is quoted to two significant digits when its three leading digits are
100-354, to one when they are 355-949, and rounded up to 1000 (two digits) when 950-999; the estimate and the
bounds are rounded to the same decimal place (Particle Data Group, "Introduction", section 5.3 "Rounding",
Review of Particle Physics; docs/physics.md, "Numbers in reports"). Values below 1e-3 or from 1e5 up share a
power of ten: ``2.51 (2.49–2.52) × 10⁻⁵``.

>>> format_estimate(0.02507, 0.02493265942895636, 0.02520621142606591, unit="/mm")
'0.02507 (0.02493–0.02521) /mm'
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["format_estimate", "format_interval", "format_number", "decimal_place"]

_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
DASH = "–"  # en dash between an interval's bounds


def decimal_place(u: float) -> int | None:
    """The power of ten of the last digit to quote for an uncertainty ``u`` > 0 (PDG rounding), e.g.
    0.000137 -> -5 (two digits: 0.00014), 0.0005 -> -4 (one digit), 0.00096 -> -4 (0.0010). None if ``u`` is
    not a positive finite number."""
    if not (isinstance(u, int | float) and math.isfinite(u) and u > 0):
        return None
    e = math.floor(math.log10(u))
    lead = int(u / 10.0 ** (e - 2) + 1e-9)  # the three leading digits, 100..999
    if lead >= 1000:  # log10 rounding at an exact power of ten
        e, lead = e + 1, lead // 10
    if lead <= 354:
        return e - 1
    if lead <= 949:
        return e
    return e  # 950-999 round up to 1000: two digits of the next power, the same last place


def _exponent(values: list[float]) -> int:
    """Shared power of ten for values outside [1e-3, 1e5) (0 inside)."""
    big = max((abs(v) for v in values if math.isfinite(v)), default=0.0)
    if big == 0.0 or 1e-3 <= big < 1e5:
        return 0
    return math.floor(math.log10(big))


def _at(v: float, place: int, exp: int) -> str:
    """``v`` / 10^exp rounded to the decimal ``place`` (a power of ten, before scaling)."""
    if not math.isfinite(v):
        return "nan" if v != v else ("∞" if v > 0 else "−∞")
    scaled = round(v / 10.0**exp, exp - place)  # a negative count rounds to tens, hundreds, ...
    if scaled == 0:
        scaled = 0.0  # no "-0"
    return f"{scaled:.{max(0, exp - place)}f}".replace("-", "−")  # a typeset minus sign


def _tail(exp: int, unit: str) -> str:
    return (f" × 10{str(exp).translate(_SUPERSCRIPT)}" if exp else "") + (f" {unit}" if unit else "")


def format_number(v: Any, sig: int = 3, unit: str = "") -> str:
    """A bare value to ``sig`` significant digits (no interval to set the digits), e.g. 0.0251, 1.50e5 as
    "1.50 × 10⁵"; None or NaN as "–"."""
    if v is None:
        return "–"
    v = float(v)
    if v != v:
        return "–"
    if not math.isfinite(v) or v == 0:
        return _at(v, 0, 0) + _tail(0, unit)
    exp = _exponent([v])
    place = math.floor(math.log10(abs(v))) - (sig - 1)
    return _at(v, place, exp) + _tail(exp, unit)


def format_interval(lo: Any, hi: Any, *, unit: str = "", place: int | None = None) -> str:
    """An interval "0.02493–0.02521 /mm", its digits from its own width (or ``place``)."""
    lo, hi = float(lo), float(hi)
    if place is None:
        place = decimal_place(0.5 * (hi - lo)) if math.isfinite(hi - lo) else None
    if place is None:  # zero or undefined width: four significant digits
        v = max(abs(lo), abs(hi))
        place = (math.floor(math.log10(v)) - 3) if v > 0 and math.isfinite(v) else 0
    exp = _exponent([lo, hi])
    return f"{_at(lo, place, exp)}{DASH}{_at(hi, place, exp)}" + _tail(exp, unit)


def format_estimate(median: Any, lo: Any, hi: Any, *, unit: str = "") -> str:
    """An estimate with its interval, "0.02507 (0.02493–0.02521) /mm": the digits from the smaller of the two
    half-widths (an asymmetric posterior keeps the digits of its better-determined side)."""
    m, lo, hi = float(median), float(lo), float(hi)
    if m != m:
        return "–"
    sides = [d for d in (m - lo, hi - m) if math.isfinite(d) and d > 0]
    place = decimal_place(min(sides)) if sides else None
    if place is None:
        return format_number(m, 4, unit) + f" ({format_interval(lo, hi)})"
    exp = _exponent([m, lo, hi])
    return f"{_at(m, place, exp)} ({_at(lo, place, exp)}{DASH}{_at(hi, place, exp)})" + _tail(exp, unit)
