"""The fit table's smoothing in ln r* (analysis/psf_mc_tables.py, smooth_table; docs/physics.md section 15, item 2):
a local cubic per ln rho row, linear in the photons' weights, with a per-bin variance that bounds the smoothed
table's correlated error. Checked against a polynomial it must keep, repeated noisy draws of a row (the smoothed
values' spread and the bound on every window's sum), the world's independent table (bias near the source), and the
noise-free fits of bench/psf_table_error.py where the raw table's error moved the model's derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

from labrig.analysis import psf_mc_tables as T
from labrig.analysis.psf_mc import SMOOTH_BANDWIDTH, MCTransportModel, load_table, smooth_table, smoothing_risk
from labrig.errors import InputError


def synthetic(lnD_row: np.ndarray, rel_sd: np.ndarray, edges: np.ndarray) -> T.MCTable:
    J = edges.size - 1
    lnD = np.tile(lnD_row, (3, 1))
    lnV = lnD * 2.0 + 2.0 * np.log(rel_sd)
    return T.MCTable(g=0.6, n=1.41, kind="fit", seeds=(1,), rho_refs=np.array([1e-3]), photons=np.array([10]),
                     edges=edges, u=np.log([1e-3, 1e-2, 1e-1]), lnD={"camera": lnD}, lnV={"camera": lnV},
                     core={"camera": np.ones(3)}, tail={"camera": np.zeros((3, J), bool)}, meta={})


EDGES = np.geomspace(1e-3, 200.0, 361)
LC = 0.5 * (np.log(EDGES[1:]) + np.log(EDGES[:-1]))


def test_a_cubic_in_ln_r_is_kept_and_rows_far_from_data_stay_raw():
    # ln D cubic in ln r* (D/P is then locally 1: kept to round-off where the errors are tiny)
    x = LC - LC.mean()
    row = -2.0 + 0.8 * x - 0.3 * x**2 + 0.02 * x**3
    tab = synthetic(row, np.full(row.size, 1e-6), EDGES)
    st = smooth_table(tab)
    np.testing.assert_allclose(st.lnD["camera"], tab.lnD["camera"], atol=1e-9)
    assert st.meta["smooth_bandwidth"] == SMOOTH_BANDWIDTH and "smooth_bandwidth" not in tab.meta
    # a bin with a relative error above SMOOTH_MAX_REL is left as it is
    sd = np.full(row.size, 0.02)
    sd[200] = 0.9
    st = smooth_table(synthetic(row, sd, EDGES))
    assert st.lnD["camera"][0, 200] == tab.lnD["camera"][0, 200]


def test_smoothing_cuts_the_spread_and_the_stated_variance_bounds_every_window():
    rng = np.random.default_rng(5)
    x = LC - LC.mean()
    row = -1.0 + 0.5 * x - 0.2 * x**2
    sd = 0.03 * (1.0 + 0.5 * np.sin(x))  # relative error per bin, 1.5-4.5 %
    tab = synthetic(row, sd, EDGES)
    stated = smooth_table(tab)
    V_stated = np.exp(stated.lnV["camera"][0])
    dl = math.log(EDGES[1] / EDGES[0])
    no_tail = np.zeros(row.size, bool)
    draws = []
    for _ in range(400):  # independent noisy rows: D = D0 (1 + sd e), e ~ N(0, 1)
        lnD = np.log(np.exp(row) * (1.0 + sd * rng.standard_normal(row.size)))
        out = T._smooth_row(lnD, 2.0 * lnD + 2.0 * np.log(sd), no_tail, dl, SMOOTH_BANDWIDTH, T.SMOOTH_DEGREE)
        draws.append(np.exp(out[0]))
    S = np.array(draws)
    sl = slice(60, 300)  # away from the ends of the table
    emp_var = S[:, sl].var(axis=0)
    # the smoothing cuts each bin's variance several-fold (that is what it is for) ...
    assert np.median(emp_var / (np.exp(row[sl]) * sd[sl]) ** 2) < 0.3
    # ... and the stated per-bin variance bounds the variance of the sum over any window of bins (each annulus
    # integrates such a window): diag(V~) >= Cov(D~)
    for width in (1, 4, 12, 40):
        for lo in range(60, 300 - width, 37):
            s = S[:, lo:lo + width].sum(axis=1)
            assert s.var() <= 1.15 * V_stated[lo:lo + width].sum(), (width, lo)
    # and the smoothed mean is unbiased to well within its spread
    bias = S[:, sl].mean(axis=0) / np.exp(row[sl]) - 1.0
    assert np.abs(bias).max() < 4.0 * np.sqrt(emp_var.max() / 400) / np.exp(row[sl]).min() + 1e-3


def test_smoothing_bias_near_the_source_against_the_world_table():
    """Smoothing the world's table (2.7-5.3x the fit's photons) changes its band means by far less than the fit
    table's own error, in the region the data's annuli cover (r* 0.03-10), where the density curves fastest."""
    lc = np.sqrt(EDGES[1:] * EDGES[:-1])
    for g, n in ((0.6, 1.41), (0.8, 1.4)):
        w = load_table(g, n, "world")
        ws = smooth_table(w)
        for rho in (0.003, 0.03, 0.3):
            i = int(np.argmin(np.abs(w.u - math.log(rho))))
            for lo, hi in ((0.03, 0.1), (0.1, 0.3), (0.3, 1.0), (1.0, 3.0), (3.0, 10.0)):
                m = (lc >= lo) & (lc < hi) & ~w.tail["camera"][i]
                d = np.exp(ws.lnD["camera"][i, m]).sum() / np.exp(w.lnD["camera"][i, m]).sum() - 1.0
                assert abs(d) < 0.004, (g, rho, lo, d)


@pytest.mark.slow
def test_bandwidth_rule():
    """The rule (psf_mc_tables.SMOOTH_BANDWIDTH): per table, the smallest bandwidth on the grid whose Stein risk
    is within 0.03 of the grid's minimum; one bandwidth for all, the largest of those (g 0.8's camera table)."""
    grid = (0.15, 0.2, 0.25, 0.3, 0.4, 0.5)
    picks = []
    for g, n in ((0.6, 1.41), (0.8, 1.4)):
        tab = load_table(g, n, "fit", 0.0)
        risks = {h: smoothing_risk(tab, h) for h in grid}
        best = min(risks.values())
        assert best < 0.3  # smoothing removes most of a bin's noise (1: none)
        picks.append(min(h for h, r in risks.items() if r <= best + 0.03))
    assert max(picks) == SMOOTH_BANDWIDTH, picks


def test_defaults_and_bad_input():
    assert load_table(0.6, 1.41, "fit").meta["smooth_bandwidth"] == SMOOTH_BANDWIDTH
    assert "smooth_bandwidth" not in load_table(0.6, 1.41, "world").meta
    m = MCTransportModel(g=0.6, n=1.41)
    assert m.settings["smooth"] == SMOOTH_BANDWIDTH and MCTransportModel(g=0.6, n=1.41, smooth=0).smooth == 0.0
    for bad in (-1.0, 5.0, "wide"):
        with pytest.raises(InputError, match="smooth"):
            load_table(0.6, 1.41, "fit", bad)
    with pytest.raises(InputError, match="table"):
        MCTransportModel.from_table("not a table")


def test_noise_free_fits_of_the_world_land_within_their_intervals():
    """The world's annulus means at the truth, fitted with the fit table (bench/psf_table_error.py): phantom_0.05
    blue and skin green, where the raw table's noise put the fit 2.4-3.6 sds off."""
    from labrig.sim.samples import phantom_series, skin_sample

    bench = load_bench("psf_table_error")  # its noise-free fit, on its annuli
    a, b, _, _ = bench.annuli()
    ph = {s.id: s for s in phantom_series()}["phantom_0.05"]
    sk = skin_sample()
    for (g, n), t in (((ph.g, ph.n), np.array([ph.mua[2], ph.musp[2]])),
                      ((0.8, 1.4), np.array([sk.mua[1], sk.musp[1]]))):
        y = MCTransportModel(g=g, n=n, table="world").annulus_mean(a, b, t)
        raw = bench.fit_z(MCTransportModel(g=g, n=n, smooth=0.0), y, t)
        smoothed = bench.fit_z(MCTransportModel(g=g, n=n), y, t)
        assert np.abs(raw).max() > 2.3  # the case: the raw table's fit misses
        assert np.abs(smoothed).max() < 2.0, (g, raw, smoothed)
