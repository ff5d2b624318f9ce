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


# skin green's profile of bench/psf_coverage.py seed 5018 (r_mm, value, sigma, r_sd_mm; float.hex, exact): the
# least squares' polish stepped where the mc model is not finite (beyond its table's rows in mu_a/mu_s', a third of
# the prior box) and scipy's least_squares raised "array must not contain infs or NaNs"
_R5018 = (
    "0x1.c7ba698dcd0ecp-2", "0x1.fce0d91cc2c95p-2", "0x1.20d7ffdbdc6cbp-1", "0x1.4930ba2c8fcecp-1",
    "0x1.751a3bc2736cfp-1", "0x1.a0b3aeb546367p-1", "0x1.d64a2d3999084p-1", "0x1.093a43bc029f9p+0",
    "0x1.29ab545cb2f0cp+0", "0x1.4f9eff6b76cf4p+0", "0x1.7b68dac2375f0p+0", "0x1.ab8acca58caadp+0",
    "0x1.e2b699685c4edp+0", "0x1.0f7e842efc91dp+1", "0x1.31134b3d52106p+1", "0x1.5907692dd00dfp+1",
    "0x1.858e906ac64dep+1", "0x1.b69cc28e2510bp+1", "0x1.eddbdf2c58412p+1", "0x1.167dc79dae226p+2",
    "0x1.3a2eaaf2258c1p+2", "0x1.61f9158126864p+2", "0x1.8edd11422edf6p+2", "0x1.c1741c3b0122cp+2",
    "0x1.fa86a7d3621fep+2", "0x1.1d764fe5a4edfp+3", "0x1.41b7f8f41ccecp+3", "0x1.6ab8020844da1p+3",
)
_Y5018 = (
    "0x1.78c7cc4be73d2p+17", "0x1.507de0d982aeep+17", "0x1.292afbe4cb2edp+17", "0x1.021602a80363fp+17",
    "0x1.c68f470ab2824p+16", "0x1.903ffa6f7cf58p+16", "0x1.59771cb1485adp+16", "0x1.2b1d948db705dp+16",
    "0x1.ffb2aa81ae8a7p+15", "0x1.aa415df0a130bp+15", "0x1.5be48642f9f57p+15", "0x1.1b2268f11e951p+15",
    "0x1.c02a31675cb07p+14", "0x1.5c09f26cae638p+14", "0x1.08dc92aa639e4p+14", "0x1.779f338d78094p+13",
    "0x1.05d4de365e581p+13", "0x1.64fb3cdca12a4p+12", "0x1.d9f6dd4bf1829p+11", "0x1.28e1dbea3c5b2p+11",
    "0x1.5f74d5c72c9d5p+10", "0x1.89270f923458ap+9", "0x1.a488f87b86de8p+8", "0x1.9b9538e8f767ep+7",
    "0x1.8de6002959c71p+6", "0x1.42e73ae03ebcbp+5", "0x1.e27f86d794b55p+3", "0x1.4d72d4dbed7afp+2",
)
_S5018 = (
    "0x1.50dd8a544ceffp+9", "0x1.a0795a01805f0p+9", "0x1.dc9d32d0798b0p+9", "0x1.57ef75050ffcep+9",
    "0x1.221bd95b95672p+9", "0x1.80be505a36f32p+9", "0x1.2e81cd6fbe9ebp+9", "0x1.0d40157d5386ep+9",
    "0x1.b9cc0d3e86921p+8", "0x1.390112a159201p+8", "0x1.a7ed2fb8bbb69p+7", "0x1.fae9c5fa6d1ffp+6",
    "0x1.570a0b0e51228p+6", "0x1.de1e54cd3add0p+5", "0x1.c270affcb0f69p+5", "0x1.5361c095e1dbdp+5",
    "0x1.c618842458ed7p+4", "0x1.079c73fdb2ffbp+4", "0x1.f344e00b7b55ap+2", "0x1.9e076baac9b0bp+1",
    "0x1.0f8e3a9af19d7p+1", "0x1.670b129d11c36p+0", "0x1.1a00fa6ac2d49p-1", "0x1.1b91a517688ebp-2",
    "0x1.0cdc58f8d9389p-3", "0x1.0c65fcfb95d9bp-4", "0x1.1532c71fa4646p-5", "0x1.464f1f376f70cp-6",
)
_RSD5018 = (
    "0x1.e3e0d60e8b7b6p-7", "0x1.20a48d6314579p-6", "0x1.137ffc4b2db61p-7", "0x1.70094a105618ep-6",
    "0x1.8c0332b319b3dp-6", "0x1.01bb71dcffa88p-5", "0x1.26b84e9569636p-5", "0x1.0db9a87fccc70p-5",
    "0x1.3a9976b61c43ap-5", "0x1.76c991d2d5721p-5", "0x1.a33b5b6e3bb0bp-5", "0x1.e9e7ff32e9278p-5",
    "0x1.156f846231806p-4", "0x1.1a7faf79236a9p-4", "0x1.4e510933d0105p-4", "0x1.8e1fc8909522bp-4",
    "0x1.a92d7e0af744ep-4", "0x1.dbe3b2734deeep-4", "0x1.0ddaf418b9e60p-3", "0x1.37284e448754bp-3",
    "0x1.5a425059edd31p-3", "0x1.831e562cd046fp-3", "0x1.b8e59ce1e1aabp-3", "0x1.ec34c91153fdbp-3",
    "0x1.1803f6a2db943p-2", "0x1.39dcd7b163db5p-2", "0x1.62b2319a78b1fp-2", "0x1.9149e2ab4807dp-2",
)


def test_least_squares_steps_back_from_where_the_model_is_not_finite():
    from labrig.analysis.psf_fit_problem import Problem
    from labrig.analysis.psf_mc import MCTransportModel

    r, y, s, rsd = (np.array([float.fromhex(v) for v in a]) for a in (_R5018, _Y5018, _S5018, _RSD5018))
    model = MCTransportModel(g=0.8, n=1.4)
    prob = Problem(model, r, y, s, "free", rsd)
    holes = prob.shape(np.log([[1e-4, 0.2], [5.0, 0.1]]))  # mu_a/mu_s' 5e-4 and 50: outside the table's rows
    assert not np.isfinite(holes).any()
    fit = pf.fit_psf_lsq((r, y, s, rsd), model)  # (raised before psf_fit.LSQ_WALL)
    # skin green's truth: mu_a 0.17, mu_s' 0.88 /mm, mu_eff 0.732; the least squares (no texture term) gives mu_eff
    # 0.685 and (0.128, 1.091) along it, the sampler 0.723 (0.703-0.743)
    mueff = math.sqrt(3 * fit.best[0] * (fit.best[0] + fit.best[1]))
    assert mueff == pytest.approx(math.sqrt(3 * 0.17 * (0.17 + 0.88)), rel=0.1)
    assert 0.08 < fit.best[0] < 0.3 and 0.6 < fit.best[1] < 1.3
