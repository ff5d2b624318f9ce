"""The exact-transport PSF model (analysis/psf_mc.py) and the Kienle-Patterson model (analysis/psf_kp.py).

Truth here is labrig's own Monte Carlo run directly at the medium's (mua, mus, g, n) (sim/montecarlo.py),
with seeds that no table uses, and closed forms (index-matched boundary integrals, published C1, C2).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrig.analysis import psf_models as pm
from labrig.analysis.psf_fit import fit_psf
from labrig.analysis.psf_fit_problem import Problem as _Problem
from labrig.analysis.psf_kp import KienlePattersonModel, boundary_integrals
from labrig.analysis.psf_mc import (
    MCTransportModel,
    annulus_from_moments,
    available_tables,
    camera_weight,
    load_table,
    tabulate,
)
from labrig.sim.montecarlo import Layer, halfspace_records, simulate

pytest.importorskip("numba")


def _direct(mua, musp, g, n, photons, seed, r_max, bins=24):
    # small batches: R_r_se comes from the spread between batches, so 20+ of them make it a fair estimate
    return simulate(Layer(mua=mua, mus=musp / (1 - g), g=g, n=n), photons=photons, seed=seed, threads=1,
                    radial_bins=bins, r_max=r_max, batch_photons=max(1000, photons // 40))


@pytest.mark.parametrize(("mua", "musp"), [(0.03, 1.5), (0.012, 0.3)])
def test_scaled_table_matches_direct_simulation(mua, musp):
    """Space scaled by musp and absorption by exp(-mua L): the shipped (g 0.6, n 1.41) table, scaled to two
    media a factor 5 apart in musp and 2.5 in mua/musp, reproduces direct runs annulus by annulus."""
    m = MCTransportModel(g=0.6, n=1.41, detection="flux")
    res = _direct(mua, musp, 0.6, 1.41, 40_000, seed=123_457, r_max=8.0 / musp)
    th = np.array([mua, musp])
    mod, var = m.annulus_mean(res.r_edges[:-1], res.r_edges[1:], th, want_var=True)
    z = (res.R_r - mod) / np.sqrt(res.R_r_se**2 + var)
    assert np.sum(z**2) < 24 + 4 * math.sqrt(2 * 24)  # chi^2 of 24 bins: mean 24, sd 6.9
    assert abs(np.mean(z)) < 4 / math.sqrt(24) + 0.2
    assert m.total(th) == pytest.approx(res.Rd, abs=4 * res.Rd_se + 2e-3)


def test_reweighting_records_equals_direct_rd():
    """One run at rho_ref reweighted by exp(-(rho - rho_ref) L*) gives the direct runs' Rd at two rho."""
    rec = halfspace_records(0.8, 1.4, 0.01, photons=20_000, seed=99_001, threads=1)
    for rho in (0.02, 0.2):
        w = rec.weight * np.exp(-(rho - 0.01) * rec.path)
        rd, se = w.sum() / rec.photons, math.sqrt(np.sum(w * w)) / rec.photons
        res = simulate(Layer(mua=rho * 2.0, mus=10.0, g=0.8, n=1.4), photons=20_000, seed=99_002, threads=1)
        assert rd == pytest.approx(res.Rd, abs=4 * math.hypot(se, res.Rd_se))


def test_spline_in_rho_matches_exact_reweighting_and_mis_is_unbiased():
    """The tables interpolate ln D in ln rho; against the per-photon sum at rho off the grid the error is far
    below the MC error. Two references combined (balance heuristic) agree with one reference alone."""
    runs = []
    for k, rho in enumerate((0.01, 0.1)):
        rec = halfspace_records(0.6, 1.41, rho, photons=8000, seed=88_000 + k, threads=1)
        runs.append({"rho_ref": rho, "photons": rec.photons, "r": rec.r, "path": rec.path,
                     "sin2_out": rec.sin2_out, "scatterings": rec.scatterings, "weight": rec.weight})
    tab = tabulate(runs, 0.6, 1.41, n_bins=60, n_rho=61)
    from labrig.analysis.psf_mc_tables import TableInterpolator as _Interp

    ip = _Interp(tab, "flux")
    edges = tab.edges
    r = np.concatenate([x["r"] for x in runs])
    L = np.concatenate([x["path"] for x in runs])
    w = np.concatenate([x["weight"] for x in runs])
    refs, nph = np.array([0.01, 0.1]), np.array([x["photons"] for x in runs], float)
    den = np.sum(nph[None, :] * np.exp(-L[:, None] * refs[None, :]), axis=1)
    j = np.searchsorted(edges, r, side="right") - 1
    for rho in (0.0137, 0.0561, 0.73):
        D, V, _ = ip.at(np.array([rho]))
        exact = np.bincount(j[(j >= 0) & (j < 60)], (w / den * np.exp(-rho * L))[(j >= 0) & (j < 60)],
                            minlength=60)
        good = ~tab.tail["flux"][np.argmin(np.abs(tab.u - math.log(rho)))] & (exact > 0)
        rel_se = np.sqrt(V[0, good]) / D[0, good]
        err = np.abs(D[0, good] / exact[good] - 1)
        # well-sampled bins (MC error < 5 %): below 1 % of the MC error; sparse ones (a few photons, whose
        # exponentials bend ln D in rho) below a quarter of it, so < 6 % of the error variance
        assert np.all(err[rel_se < 0.05] < 0.01 * rel_se[rel_se < 0.05])
        assert np.all(err < 0.25 * rel_se)
        assert np.median(np.abs(D[0, good] / exact[good] - 1)) < 1e-6
    # the MIS total equals the single-reference estimate of the run at 0.01 (same photons, other weights)
    rho = 0.05
    one = np.sum(runs[0]["weight"] * np.exp(-(rho - 0.01) * runs[0]["path"])) / runs[0]["photons"]
    D, _, core = ip.at(np.array([rho]))
    se = math.sqrt(np.sum((runs[0]["weight"] * np.exp(-(rho - 0.01) * runs[0]["path"])) ** 2)) / runs[0]["photons"]
    assert D.sum() + core[0] == pytest.approx(one, abs=4 * se)


def test_camera_weight_is_one_for_lambertian_depolarized_light():
    """pi L(0) from the boundary kernel: a Lambertian exit (uniform in sin^2) of many-times scattered light
    scores 1 per photon on average; a density linear in sin^2 is estimated without bias."""
    rng = np.random.default_rng(5)
    s = rng.uniform(0, 1, 400_000)
    c = camera_weight(s, np.full(s.size, 500.0), 0.8)
    assert c.mean() == pytest.approx(1.0, abs=0.02)
    # density f(s) = (1 + 0.6 s)/1.3 on [0, 1]: f(0) = 1/1.3, by inverse CDF
    u = rng.uniform(0, 1, 400_000)
    s2 = (-1 + np.sqrt(1 + 1.2 * u * 1.3)) / 0.6
    assert camera_weight(s2, np.full(s2.size, 500.0), 0.8).mean() == pytest.approx(1 / 1.3, abs=0.02)
    # a photon scattered once keeps most of its polarization: the crossed analyzer blocks it
    assert camera_weight(np.zeros(1), np.ones(1), 0.8)[0] < 0.2 * camera_weight(np.zeros(1), np.full(1, 1e3), 0.8)[0]


def test_model_interface_transfer_encircled_and_support():
    m = MCTransportModel(g=0.6, n=1.41, detection="flux")
    th = np.array([0.02, 1.2])
    tot = m.total(th)
    r = np.geomspace(1e-3, 60, 4000)
    prof = m.profile(r, th)
    quad = np.trapezoid(2 * np.pi * r * r * prof, np.log(r))
    assert quad == pytest.approx(tot, rel=0.01)
    assert m.encircled(np.array([1e4]), th)[0] == pytest.approx(1.0, abs=1e-9)
    e = m.encircled(np.array([0.5, 1.0, 2.0]), th)
    assert np.all(np.diff(e) > 0)
    # transfer: H(0) = 1 and the Hankel transform of the profile itself
    f = np.array([0.0, 0.05, 0.2, 0.8])
    H = m.transfer(f, th)
    from scipy import special

    num = [np.trapezoid(2 * np.pi * r * r * prof * special.j0(2 * np.pi * fi * r), np.log(r)) / quad for fi in f]
    assert H[0] == pytest.approx(1.0)
    np.testing.assert_allclose(H, num, atol=0.01)
    # the grid the translucency tools use
    g = pm.transfer_grid(m, th, (16, 16), 0.1)
    assert g[0, 0] == pytest.approx(1.0) and np.all(np.isfinite(g))
    # below the reference absorption the model has no support: NaN, which fits read as zero likelihood
    assert np.all(np.isnan(m.profile(np.array([1.0]), [1e-4, 2.0])))
    # the registry makes it by name, and the fit's problem sees its MC variance
    m2 = pm.get_model("mc", g=0.6, n=1.41, detection="flux")
    prob = _Problem(m2, r[:5] + 1, np.ones(5), np.ones(5), "free", None)
    val, var = prob.shape_var(np.log(th)[None, :])
    assert val.shape == (1, 5) and np.all(var > 0)


def test_effective_sample_size_falls_where_mua_path_is_large():
    m = MCTransportModel(g=0.6, n=1.41, detection="flux")
    r = np.array([1.0, 5.0])
    lo, hi = m.effective_sample_size(r, [0.01, 1.0]), m.effective_sample_size(r, [0.5, 1.0])
    assert np.all(hi < lo) and lo[0] > 100


def test_kienle_patterson_boundary_terms_totals_and_limits():
    c1, c2, a, reff = boundary_integrals(1.0)
    assert (c1, c2, a) == pytest.approx((0.25, 0.5, 1.0), abs=1e-12) and reff == pytest.approx(0.0, abs=1e-12)
    c1, c2, a, _ = boundary_integrals(1.4)
    assert (c1, c2) == pytest.approx((0.1178, 0.3056), abs=2e-4)  # Kienle & Patterson 1997, n = 1.4
    assert a == pytest.approx(2.95, abs=0.01)  # Haskell et al. 1994's A for n = 1.4
    m = KienlePattersonModel(n=1.4)
    th = np.array([0.05, 1.0])
    r = np.geomspace(1e-5, 80, 6000)
    prof = m.profile(r, th)
    assert np.trapezoid(2 * np.pi * r * r * prof, np.log(r)) == pytest.approx(m.total(th), rel=1e-3)
    for x in (0.3, 2.0):
        rr = r[r <= x]
        assert m.encircled(np.array([x]), th)[0] == pytest.approx(
            np.trapezoid(2 * np.pi * rr * rr * m.profile(rr, th), np.log(rr)) / m.total(th), abs=2e-3)
    assert m.transfer(np.array([0.0]), th)[0] == pytest.approx(1.0)
    assert pm.get_model("kienle_patterson", n=1.4).name == "kienle_patterson"


def test_kienle_patterson_is_closer_to_exact_transport_than_the_dipole():
    """The issue's medium (mua 0.01, musp 1.0, g 0.9, n 1.4): against the flux table, beyond one transport
    length, KP's fluence-plus-flux profile has a smaller rms log error than Farrell's flux-only dipole."""
    if (0.9, 1.4) not in available_tables("fit"):
        pytest.skip("no g 0.9 table")
    mc = MCTransportModel(g=0.9, n=1.4, detection="flux")
    th = np.array([0.01, 1.0])
    r = np.geomspace(1.0, 6.0, 20)
    ref = np.log(mc.profile(r, th))
    kp = np.log(KienlePattersonModel(n=1.4).profile(r, th))
    dip = np.log(pm.get_model("dipole", n=1.4).profile(r, th))
    assert np.sqrt(np.mean((kp - ref) ** 2)) < np.sqrt(np.mean((dip - ref) ** 2))


@pytest.mark.slow
def test_fit_with_the_mc_model_recovers_a_direct_simulation():
    """A direct run (its own seed), an absolute R(r), fitted with the mc model (flux, amplitude fixed): the
    truth lies in the 95 % intervals; the dipole on the same profile is worse by WAIC. (With a free
    amplitude mua and musp are only weakly separated on this profile: issue 15, item 6.)"""
    mua, musp = 0.02, 1.2
    res = _direct(mua, musp, 0.6, 1.41, 60_000, seed=424_242, r_max=6.0, bins=30)
    ok = res.R_r_se > 0
    a, b = res.r_edges[:-1], res.r_edges[1:]
    rm = 2 * (b**3 - a**3) / (3 * (b * b - a * a))  # mean radius and spread of an annulus, per area
    sd = np.sqrt((b**4 - a**4) / (2 * (b * b - a * a)) - rm * rm)
    aa, bb = annulus_from_moments(rm, sd)
    np.testing.assert_allclose(np.c_[aa, bb], np.c_[a, b], atol=1e-9)
    prof = (rm[ok], res.R_r[ok], res.R_r_se[ok], sd[ok])
    m = MCTransportModel(g=0.6, n=1.41, detection="flux")
    fit = fit_psf(prof, m, seed=1, max_steps=4000, nwalkers=32, amplitude="fixed")
    for name, truth in (("mua", mua), ("musp", musp)):
        lo, hi = fit.params[name]["ci95"]
        assert lo <= truth <= hi, (name, lo, hi)
    from labrig.analysis.psf_fit import compare_models

    dip = fit_psf(prof, pm.get_model("dipole", n=1.41), seed=1, max_steps=4000, nwalkers=32, amplitude="fixed")
    assert compare_models([fit, dip])[0]["model"] == "mc"


def test_tables_are_small_and_state_their_runs():
    for g, n in available_tables("fit"):
        tab = load_table(g, n, "fit")
        assert tab.rho_min == pytest.approx(1e-3) and tab.seeds and np.all(tab.photons > 0)
    for g, n in available_tables("world"):
        assert set(load_table(g, n, "world").seeds).isdisjoint(load_table(g, n, "fit").seeds)


def test_translucency_tools_take_the_mc_model_and_its_scaling_is_exact():
    """An inline spec builds per-channel transfers; scaling lengths by k (mu -> mu/k) gives H(k f), which for
    this model is exact (it is built from that scaling) and agrees with the model evaluated directly."""
    from labrig.analysis.channel_psf import parse_psf_spec

    spec = parse_psf_spec("mc:g=0.8:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01")
    f = np.array([0.0, 0.1, 0.4, 1.5])
    m = MCTransportModel(g=0.8, n=1.4)
    for c, tr in enumerate(spec.transfers()):
        np.testing.assert_allclose(tr(f), m.transfer(f, spec.theta[c]), rtol=1e-12)
    big = spec.scaled(2.0)
    for c in range(3):
        np.testing.assert_allclose(m.transfer(f, big.theta[c]), m.transfer(2.0 * f, spec.theta[c]), rtol=1e-9,
                                   atol=1e-12)
