"""The C stand-in for MCML (bench/mcml_ref/mcml_ref.c) checked against published values.

``bench/montecarlo.py`` measures labrig's throughput against this program, so the program itself must be right:
here it is compiled with the system compiler at -O2 and compared with the MCML manual's validation tables within
three standard errors. Skipped (with the reason) where no C compiler is installed. About a second in all.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

_RUNNER = Path(__file__).resolve().parents[2] / "bench" / "mcml_ref" / "runner.py"


def _load_runner():
    spec = importlib.util.spec_from_file_location("mcml_ref_runner", _RUNNER)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look the module up by name
    spec.loader.exec_module(mod)
    return mod


runner = _load_runner()


@pytest.fixture(scope="module")
def exe(tmp_path_factory):
    if runner.find_compiler() is None:
        pytest.skip("no C compiler (cc, gcc, clang or $CC) on this machine: the C reference cannot be built")
    return runner.build(tmp_path_factory.mktemp("mcml_ref"))


def test_van_de_hulst_slab_table_6_1(exe):
    # MCML manual Table 6.1 (van de Hulst 1980): mua=1, mus=9 /mm, g=0.75, d=0.2 mm, n=1: Rd 0.09739, Tt 0.66096
    res = runner.run(exe, 1.0, 9.0, 0.75, 1.0, 0.2, 200_000, seed=3)
    assert res.photons == 200_000 and res.Rsp == 0.0
    assert res.Rd_se < 0.001 and res.Tt_se < 0.0015  # the checks below are not vacuous
    assert abs(res.Rd - 0.09739) < 3 * res.Rd_se
    assert abs(res.Tt - 0.66096) < 3 * res.Tt_se
    tu = math.exp(-2.0)  # unscattered e^{-mu_t d} (Beer-Lambert), binomial standard error
    assert abs(res.Tu - tu) < 3 * math.sqrt(tu * (1 - tu) / res.photons)
    # weight balance holds on average (roulette conserves it in expectation only)
    assert abs(res.Rd + res.Tt + res.A - 1.0) < 3 * math.hypot(res.Rd_se, res.Tt_se) + 1e-3


def test_giovanelli_semi_infinite_table_6_2(exe):
    # MCML manual Table 6.2 (Giovanelli 1955): semi-infinite, mua=1, mus=9 /mm, g=0, n=1.5: Rd + Rsp = 0.2600
    res = runner.run(exe, 1.0, 9.0, 0.0, 1.5, math.inf, 100_000, seed=4)
    assert res.Rsp == pytest.approx(0.04, abs=1e-12)  # ((1.5-1)/(1.5+1))^2
    assert res.Rd_se < 0.002
    assert abs(res.Rd + res.Rsp - 0.2600) < 3 * res.Rd_se + 5e-5  # the table gives 4 digits
    assert res.Tt == 0.0


def test_radial_bins_add_up_to_rd(exe):
    nr, dr = 100, 0.02
    res = runner.run(exe, 1.0, 9.0, 0.75, 1.0, 0.2, 50_000, seed=5, radial_bins=nr, dr=dr)
    assert res.r_mid.shape == (nr,) and res.r_mid[0] == pytest.approx(0.5 * dr)
    area = np.pi * dr * dr * (2 * np.arange(nr) + 1)  # annulus areas, mm^2
    inside = float(np.sum(res.R_r * area))
    assert 0.97 * res.Rd < inside <= res.Rd * (1 + 1e-12)  # little light leaves beyond 2 mm
    assert float(np.sum(res.T_r * area)) <= res.Tt * (1 + 1e-12)
    assert np.all(np.diff(res.R_r[:20]) < 0)  # R(r) falls away from the beam


def test_bad_input_is_refused_with_a_message(exe):
    with pytest.raises(RuntimeError, match="-1 < g < 1"):
        runner.run(exe, 1.0, 9.0, 1.0, 1.0, 0.2, 10, seed=1)
