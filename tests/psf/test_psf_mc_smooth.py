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


BANDS_NEAR = ((0.1, 0.3), (0.3, 1.0), (1.0, 3.0))
BANDS_FAR = ((3.0, 5.0), (5.0, 7.0), (7.0, 10.0), (10.0, 14.0))


def test_at_large_rho_the_smoothed_bands_are_unbiased_and_their_stated_error_is_their_own():
    """Skin blue's rho (0.48, the largest of the samples: D falls like exp(-sqrt(3 rho (1 + rho)) r*), its relative
    error from 1.6 % near the source to 20 % at r* 12): repeated noisy draws of the g 0.8 fit table's row at rho 0.5
    about a smooth truth (the world's row smoothed at h 0.5), each bin's error as the fit table's. Near and far from
    the source the smoothed band sums are unbiased within their spread, and the stated variance bounds their
    variance without swamping it: with the bound scaled by 1 (before 2026-12-25) a far bin's stated variance took in
    its brighter neighbours nearer the source, 2.9x (r* 7-10) and 8.5x (r* 10-14) the band's true sd."""
    rng = np.random.default_rng(11)
    lc = np.sqrt(EDGES[1:] * EDGES[:-1])
    dl = math.log(EDGES[1] / EDGES[0])
    f, w = load_table(0.8, 1.4, "fit", 0.0), load_table(0.8, 1.4, "world", 0.0)
    i = int(np.argmin(np.abs(f.u - math.log(0.5))))
    tail = f.tail["camera"][i]
    rel = np.exp(0.5 * f.lnV["camera"][i] - f.lnD["camera"][i])  # the fit table's relative error per bin
    truth = np.exp(T._smooth_row(w.lnD["camera"][i], w.lnV["camera"][i], tail, dl, 0.5, 3)[0])
    k = 1.0 / np.maximum(rel, 1e-3) ** 2
    draws, stated = [], []
    for _ in range(300):  # D = D0 x Gamma(mean 1, sd rel): positive and skewed, as a bin's sum of photon scores
        D = truth * rng.gamma(k, 1.0 / k)
        out = T._smooth_row(np.log(D), 2.0 * np.log(D * rel), tail, dl, SMOOTH_BANDWIDTH, T.SMOOTH_DEGREE)
        draws.append(np.exp(out[0]))
        stated.append(np.exp(out[1]))
    S, V = np.array(draws), np.array(stated)
    for lo, hi in BANDS_NEAR + BANDS_FAR:
        m = (lc >= lo) & (lc < hi) & ~tail
        rel_sum = S[:, m].sum(axis=1) / truth[m].sum() - 1.0
        sd = rel_sum.std()
        sd_stated = math.sqrt(V[:, m].sum(axis=1).mean()) / truth[m].sum()
        assert abs(rel_sum.mean()) < 4.0 * sd / math.sqrt(S.shape[0]) + 5e-4, (lo, rel_sum.mean(), sd)  # unbiased
        assert abs(rel_sum.mean()) < 0.1 * sd_stated, (lo, rel_sum.mean(), sd_stated)  # far within the stated error
        assert sd <= 1.1 * sd_stated, (lo, sd, sd_stated)  # the bound holds (300 draws: sd to ~4 %)
        assert sd_stated < 2.2 * sd, (lo, sd, sd_stated)  # and is the band's own error, not its brighter neighbours'


def test_at_large_rho_the_smoothed_fit_table_against_the_world_within_the_stated_error():
    """The g 0.8 fit table smoothed as loaded against the world's independent raw table (2.7x the photons), band sums
    near and far from the source at rho 0.3, 0.5 (skin blue) and 1: within 2.5 sds of the two tables' stated errors;
    and the smoothed table's stated variance of a far band stays about that of the raw bins (1.2-1.9x; the bound
    scaled by 1, before 2026-12-25, gave 1.6-45x at r* 5-14, more the larger rho)."""
    lc = np.sqrt(EDGES[1:] * EDGES[:-1])
    raw, fs, w = load_table(0.8, 1.4, "fit", 0.0), load_table(0.8, 1.4, "fit"), load_table(0.8, 1.4, "world")
    for rho in (0.3, 0.5, 1.0):
        i = int(np.argmin(np.abs(w.u - math.log(rho))))
        cut = ~w.tail["camera"][i] & ~fs.tail["camera"][i]
        for lo, hi in BANDS_NEAR + BANDS_FAR:
            m = (lc >= lo) & (lc < hi) & cut
            if m.sum() < 3:
                continue
            Df, Dw = np.exp(fs.lnD["camera"][i, m]).sum(), np.exp(w.lnD["camera"][i, m]).sum()
            sd = math.sqrt(np.exp(fs.lnV["camera"][i, m]).sum() / Df**2 + np.exp(w.lnV["camera"][i, m]).sum() / Dw**2)
            assert abs(Df / Dw - 1.0) < 2.5 * sd, (rho, lo, Df / Dw - 1.0, sd)
        for lo, hi in BANDS_FAR:  # a band's stated variance over its raw variance (both sums of per-bin values)
            m = (lc >= lo) & (lc < hi) & cut & (fs.lnV["camera"][i] != raw.lnV["camera"][i])
            if m.sum() < 3:
                continue
            ratio = np.exp(fs.lnV["camera"][i, m]).sum() / np.exp(raw.lnV["camera"][i, m]).sum()
            assert 1.0 < ratio < 2.2, (rho, lo, ratio)
