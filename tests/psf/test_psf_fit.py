"""emcee and least-squares PSF fits: recovery, diagnostics, convergence warning, model comparison, and the
calibration of the credible intervals on synthetic dipole profiles."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from labrig.analysis import psf_fit as pf
from labrig.analysis.psf_models import get_model
from labrig.errors import ConvergenceWarning, InputError

R = np.geomspace(0.1, 8.0, 40)
DIPOLE = get_model("dipole", n=1.4)


def synthetic(truth, frac, *, jitter=0.0, amp=5e3, rng, model=DIPOLE, r=R):
    true = amp * model.profile(r, np.asarray(truth))
    sig = frac * true + 1e-4 * true.max()
    y = true + np.sqrt(sig**2 + (jitter * true) ** 2) * rng.standard_normal(r.size)
    return r, y, sig


def test_lsq_recovers_noise_free_truth_and_covariance_scales_with_noise():
    truth = (0.05, 1.5)
    true = 5e3 * DIPOLE.profile(R, truth)
    fit = pf.fit_psf_lsq((R, true, 0.01 * true), DIPOLE)
    assert fit.param_names == ("mua", "musp", "amplitude")
    assert fit.best == pytest.approx([0.05, 1.5, 5e3], rel=1e-6)
    wide = pf.fit_psf_lsq((R, true, 0.04 * true), DIPOLE)
    ratio = math.sqrt(wide.cov_log[0, 0] / fit.cov_log[0, 0])
    assert ratio == pytest.approx(4.0, rel=1e-3)  # sd of a linearized fit scales with sigma


def test_fit_recovers_truth_with_diagnostics_and_is_seeded():
    rng = np.random.default_rng(3)
    prof = synthetic((0.05, 1.5), 0.02, rng=rng)
    fit = pf.fit_psf(prof, DIPOLE, seed=7)
    assert fit.param_names == ("mua", "musp", "amplitude", "jitter")
    p = fit.params
    assert p["mua"]["ci95"][0] < p["mua"]["ci68"][0] < p["mua"]["median"] < p["mua"]["ci68"][1]
    assert abs(math.log(p["mua"]["median"] / 0.05)) < 0.1
    assert abs(math.log(p["musp"]["median"] / 1.5)) < 0.05
    assert fit.converged and fit.steps >= 50 * max(fit.tau)
    assert 0.15 < fit.acceptance_fraction < 0.6
    assert all(e > 500 for e in fit.ess)
    assert fit.chain.shape[1] == 4 and fit.chain.shape[0] > 500
    assert fit.correlation.shape == (4, 4) and np.allclose(np.diag(fit.correlation), 1.0)
    again = pf.fit_psf(prof, DIPOLE, seed=7)
    assert np.array_equal(again.median, fit.median)
    d = fit.to_dict()
    json.dumps(d)  # JSON-serialisable
    assert set(d["diagnostics"]) >= {"converged", "acceptance_fraction", "tau", "ess", "steps", "seconds"}


def test_fixed_amplitude_fits_absolute_profile():
    rng = np.random.default_rng(4)
    prof = synthetic((0.1, 1.0), 0.02, amp=1.0, rng=rng)
    fit = pf.fit_psf(prof, DIPOLE, amplitude="fixed", seed=1)
    assert "amplitude" not in fit.param_names
    assert fit.params["mua"]["ci95"][0] < 0.1 < fit.params["mua"]["ci95"][1]
    # the absolute level pins the albedo: the interval is narrower than with a free amplitude
    free = pf.fit_psf(prof, DIPOLE, seed=1)
    w_fixed = np.diff(fit.params["mua"]["ci68"])[0]
    w_free = np.diff(free.params["mua"]["ci68"])[0]
    assert w_fixed < w_free


def test_jitter_is_detected_when_present():
    rng = np.random.default_rng(5)
    prof = synthetic((0.05, 1.5), 0.005, jitter=0.08, rng=rng)
    fit = pf.fit_psf(prof, DIPOLE, seed=2)
    lo, hi = fit.params["jitter"]["ci95"]
    assert lo < 0.08 < hi and lo > 0.03


def test_max_steps_warns_convergence():
    rng = np.random.default_rng(6)
    prof = synthetic((0.05, 1.5), 0.02, rng=rng)
    with pytest.warns(ConvergenceWarning, match="max_steps"):
        fit = pf.fit_psf(prof, DIPOLE, seed=1, max_steps=150, min_steps=100)
    assert not fit.converged and fit.steps == 150


def test_fixed_steps_runs_exactly():
    rng = np.random.default_rng(6)
    prof = synthetic((0.05, 1.5), 0.02, rng=rng)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = pf.fit_psf(prof, DIPOLE, seed=1, fixed_steps=400)
    assert fit.steps == 400
    assert fit.converged == (fit.steps > 50 * max(fit.tau))  # judged by the length criterion only
    short = pf.fit_psf(prof, DIPOLE, seed=1, fixed_steps=100)
    assert not short.converged


def test_integrated_time_of_ar1_chain():
    rng = np.random.default_rng(0)
    phi = 0.8
    x = np.zeros((20000, 8, 2))
    e = rng.standard_normal(x.shape)
    for i in range(1, x.shape[0]):
        x[i] = phi * x[i - 1] + e[i]
    tau = pf.integrated_time(x)
    assert tau == pytest.approx([(1 + phi) / (1 - phi)] * 2, rel=0.08)  # AR(1): (1+phi)/(1-phi)


def test_compare_models_prefers_the_generating_model():
    rng = np.random.default_rng(8)
    prof = synthetic((0.05, 1.5), 0.01, rng=rng)
    fits = [pf.fit_psf(prof, get_model(name, **s), seed=1) for name, s in
            (("dipole", {"n": 1.4}), ("exponential", {}), ("normalized_diffusion", {}))]
    ranking = pf.compare_models(fits)
    assert ranking[0]["model"] == "dipole" and ranking[0]["delta"] == 0.0
    assert ranking[1]["delta"] > 10
    assert sum(r["weight"] for r in ranking) == pytest.approx(1.0)
    assert pf.compare_models(fits, criterion="bic")[0]["model"] == "dipole"
    other = pf.fit_psf(synthetic((0.05, 1.5), 0.01, rng=rng), DIPOLE, seed=1)
    with pytest.raises(InputError, match="fits"):
        pf.compare_models([fits[0], other])


def test_scale_parameter_is_replaced_by_amplitude():
    rng = np.random.default_rng(9)
    sog = get_model("sog", channel="R")
    prof = synthetic((0.5, 1.2), 0.02, rng=rng, model=sog, r=np.geomspace(0.05, 6, 40))
    fit = pf.fit_psf(prof, sog, seed=1)
    assert fit.param_names == ("scale", "amplitude", "jitter")
    assert fit.params["scale"]["ci95"][0] < 1.2 < fit.params["scale"]["ci95"][1]


def test_bad_profiles_raise():
    r = R.copy()
    y = DIPOLE.profile(r, [0.05, 1.5])
    with pytest.raises(InputError, match="sigma"):
        pf.fit_psf((r, y, np.zeros_like(r)), DIPOLE)
    bad = y.copy()
    bad[3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        pf.fit_psf_lsq((r, bad, y * 0.1), DIPOLE)
    with pytest.raises(InputError, match="5 radial bins"):
        pf.fit_psf((r[:3], y[:3], y[:3]), DIPOLE)
    with pytest.raises(InputError, match="amplitude"):
        pf.fit_psf((r, y, y * 0.1), DIPOLE, amplitude="maybe")
    with pytest.raises(InputError, match="nwalkers"):
        pf.fit_psf((r, y, y * 0.1), DIPOLE, nwalkers=4)
    with pytest.raises(InputError, match="profile"):
        pf.fit_psf(object(), DIPOLE)


def _coverage_trials(levels, n_seeds, seed0):
    rows = []
    for li, (frac, jit) in enumerate(levels):
        for k in range(n_seeds):
            rng = np.random.default_rng(seed0 + 1000 * li + k)
            truth = np.exp([rng.uniform(math.log(0.01), math.log(0.3)), rng.uniform(math.log(0.5), math.log(3))])
            fit = pf.fit_psf(synthetic(truth, frac, jitter=jit, rng=rng), DIPOLE, rng=rng)
            rows.append((fit, {"mua": truth[0], "musp": truth[1]}))
    return rows


def test_interval_coverage_quick():
    # a small sample (the full check is the slow test below): catches intervals far too narrow or too wide
    rows = _coverage_trials([(0.02, 0.0), (0.01, 0.03)], 6, seed0=50_000)
    for level, nominal in (("ci95", 0.95), ("ci68", 0.68)):
        cov = pf.coverage(rows, level)
        tol = 3 * math.sqrt(nominal * (1 - nominal) / len(rows)) + 0.5 / len(rows)
        for name, c in cov.items():
            assert abs(c - nominal) <= tol, (level, name, c)


@pytest.mark.slow
def test_interval_coverage_is_calibrated():
    # Done-when of issue 5: 3 noise levels (one with unmodelled-by-sigma extra scatter) x 60 seeds, random truths;
    # the 95 % and 68 % intervals of mua and musp contain the truth at their nominal rate within 3 binomial SE.
    rows = _coverage_trials([(0.01, 0.0), (0.05, 0.0), (0.02, 0.05)], 60, seed0=0)
    n = len(rows)
    for level, nominal in (("ci95", 0.95), ("ci68", 0.68)):
        cov = pf.coverage(rows, level)
        tol = 3 * math.sqrt(nominal * (1 - nominal) / n)
        for name, c in cov.items():
            assert abs(c - nominal) <= tol, (level, name, c, tol)


@pytest.mark.parametrize("kind", ["zero", "flat", "rising"])
def test_a_profile_without_a_psf_is_refused_not_converged(kind):
    r = np.linspace(0.2, 5.0, 30)
    s = np.full_like(r, 0.01)
    y = {"zero": np.zeros_like(r), "flat": np.full_like(r, 0.5), "rising": 0.1 + 0.05 * r}[kind]
    with pytest.raises(InputError, match="no signal|does not fall"):
        pf.fit_psf((r, y, s), DIPOLE, seed=1)
