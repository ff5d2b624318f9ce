"""Numbers as a scientist writes them (issue 15, item 9): one formatter, its digits from the interval (PDG
rounding), used by the report's tables, the PSF figure and fit-psf's summary."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrig.numfmt import decimal_place, format_estimate, format_interval, format_number


@pytest.mark.parametrize(("u", "place"), [
    (0.000137, -5),  # leading digits 137 (100-354): two significant digits, 0.00014
    (0.00354, -4),  # 354: still two
    (0.000355, -4),  # 355 (355-949): one digit, 0.0004
    (0.949, -1),  # one digit, 0.9
    (0.96, -1),  # 950-999: round up to 1.0, two digits
    (1.0, -1),  # exactly a power of ten: 100 -> two digits, 1.0
    (25.0, 0),  # 250: two digits, 25
    (430.0, 2),  # one digit, 400
])
def test_decimal_place_follows_the_pdg_rule(u, place):
    assert decimal_place(u) == place


def test_decimal_place_of_no_uncertainty():
    assert decimal_place(0.0) is None and decimal_place(float("nan")) is None and decimal_place(-1.0) is None


def test_the_issue_interval_reads_as_written_by_hand():
    lo, hi = 0.02493265942895636, 0.02520621142606591
    assert format_interval(lo, hi) == "0.02493–0.02521"
    assert format_estimate(0.02507, lo, hi, unit="/mm") == "0.02507 (0.02493–0.02521) /mm"


def test_the_quoted_digits_never_claim_more_than_the_interval_supports():
    # the last quoted digit lies between u/35.5 (two digits of 354) and u/3.55 (one digit of 355) for the smaller
    # half-width u, and the rounding moves each number by at most half a unit of that digit
    rng = np.random.default_rng(0)
    for _ in range(300):
        m = 10 ** rng.uniform(-2.9, 4.9)
        a, b = m * 10 ** rng.uniform(-3, -0.5), m * 10 ** rng.uniform(-3, -0.5)
        text = format_estimate(m, m - a, m + b)
        med, rest = text.split(" (")
        lo_s, hi_s = rest.rstrip(")").split("–")
        u = min(a, b)
        place = decimal_place(u)
        assert u / 35.5 <= 10.0**place <= u / 3.5, (m, a, b, text)
        if "." in med:  # the text shows exactly that many decimals
            assert len(med.split(".")[1]) == -place, text
        for s, v in ((med, m), (lo_s, m - a), (hi_s, m + b)):
            assert abs(float(s.replace("−", "-")) - v) <= 0.5 * 10.0**place * (1 + 1e-9), (text, v)


def test_small_and_large_numbers_share_a_power_of_ten():
    assert format_estimate(2.513e-5, 2.41e-5, 2.63e-5, unit="/mm") == "2.51 (2.41–2.63) × 10⁻⁵ /mm"
    assert format_number(123456.7) == "1.23 × 10⁵"
    assert format_estimate(12345.6, 12000, 12800) == "12350 (12000–12800)"


def test_negative_values_non_finite_and_zero_width():
    assert format_estimate(-0.001, -0.0031, 0.0012) == "−0.0010 (−0.0031–0.0012)"
    assert format_number(float("nan")) == "–" and format_number(None) == "–"
    assert format_estimate(float("nan"), 0, 1) == "–"
    assert format_interval(0.5, 0.5) == "0.5000–0.5000"  # no width: four significant digits
    assert format_estimate(2.0, 1.0, math.inf).startswith("2.0 (1.0–")


def test_report_cells_use_the_formatter(tmp_path):
    from labrig.ui.report import Report, cell

    assert cell([0.02493265942895636, 0.02520621142606591]) == "0.02493–0.02521"
    assert cell(np.array([1.0, 2.0])) == "1.0–2.0"
    assert cell(0.0250712345) == "0.02507" and cell(None) == "–" and cell(True) == "yes"
    assert cell(float("nan")) == "–" and cell(3) == "3" and cell("μa") == "μa"
    rep = Report(tmp_path / "r", "t")
    rep.table(["μa 95 %"], [[[0.02493265942895636, 0.02520621142606591]]])
    html = rep.write().read_text(encoding="utf-8")
    assert "<td>0.02493–0.02521</td>" in html and "0.0249326" not in html
