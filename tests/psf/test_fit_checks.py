"""The fit checks (issue 15, item 4): converged, informative, adequate, identifiable, with warnings, the same for
every model; each tested against profiles whose truth is known."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from labrig.analysis import psf_fit as pf
from labrig.analysis.psf_models import get_model
from labrig.analysis.psf_profile import RadialProfile
from labrig.ui.cli import main

DIPOLE = get_model("dipole", n=1.4)


def _profile(model, theta, r, frac, *, seed, jitter=0.0, amp=1e4):
    rng = np.random.default_rng(seed)
    true = amp * model.profile(r, np.asarray(theta, dtype=float))
    sig = frac * true + 1e-4 * true.max()
    return r, true + np.sqrt(sig**2 + (jitter * true) ** 2) * rng.standard_normal(r.size), sig


def test_the_generating_model_passes_every_check():
    fit = pf.fit_psf(_profile(DIPOLE, (0.05, 1.5), np.geomspace(0.1, 8, 40), 0.02, seed=11), DIPOLE, seed=1)
    c = fit.checks
    assert c.converged and c.informative and c.adequate and c.identifiable and c.ok
    assert fit.warnings == () and fit.informative and fit.adequate
    n = c.numbers
    assert 0.4 < n["chi2_dof"] < 1.8 and n["chi2_p"] > 1e-3 and n["dof"] == 40 - 3
    assert n["runs_z"] > -3 and n["lag1_z"] < 3 and n["jitter_ratio"] < 1
    assert n["snr"] > 100 and n["corr_ln_mua_musp"] > -0.9
    # mueff is reported for (mua, musp) models and holds the truth
    lo, hi = fit.derived["mueff"]["ci95"]
    assert lo < math.sqrt(3 * 0.05 * (0.05 + 1.5)) < hi
    d = fit.to_dict()
    json.dumps(d)
    assert d["checks"]["adequate"] is True and d["derived"]["mueff"]["unit"] == "/mm"


def test_another_model_with_small_sigma_is_not_adequate():
    # a Christensen-Burley (normalized diffusion) profile, 0.5 % noise, fitted by the dipole: the jitter would
    # absorb the misfit; the checks say it instead
    nd = get_model("normalized_diffusion")
    prof = _profile(nd, (0.7, 0.5), np.geomspace(0.1, 8, 40), 0.005, seed=12)
    fit = pf.fit_psf(prof, DIPOLE, seed=1)
    assert fit.converged and not fit.adequate and not fit.checks.ok
    n = fit.checks.numbers
    assert n["chi2_p"] < 1e-3 and (n["runs_z"] < -3 or n["lag1_z"] > 3)
    assert any(w.startswith("not adequate: chi^2/dof") for w in fit.warnings)
    assert any("structure" in w for w in fit.warnings)


def test_jitter_far_above_the_stated_noise_is_a_misfit_said():
    prof = _profile(DIPOLE, (0.05, 1.5), np.geomspace(0.1, 8, 40), 0.005, jitter=0.08, seed=13)
    fit = pf.fit_psf(prof, DIPOLE, seed=2)
    assert not fit.adequate and fit.checks.numbers["jitter_ratio"] > 5
    assert any("jitter" in w and "stated noise" in w for w in fit.warnings)


@pytest.mark.parametrize("kind", ["zero", "flat"])
def test_no_signal_is_not_informative_and_not_fitted(kind, tmp_path, capsys):
    r = np.linspace(0.2, 5.0, 30)
    s = np.full_like(r, 0.01)
    y = np.zeros_like(r) if kind == "zero" else np.full_like(r, 0.5)
    with pytest.raises(pf.NoSignalError) as exc:
        pf.fit_psf((r, y, s), DIPOLE, seed=1)
    c = exc.value.checks
    assert not c.informative and not c.converged and c.adequate is None and not c.ok
    assert c.warnings and ("no signal" in c.warnings[0] or "does not fall" in c.warnings[0])
    # the CLI prints the flags and exits 3, with or without --accept-warnings (there is nothing to accept)
    path = tmp_path / "p.csv"
    path.write_text(RadialProfile(r, y, s, np.full(r.size, 9)).to_csv())
    for extra in ([], ["--accept-warnings"]):
        assert main(["fit-psf", "--profile", str(path), *extra]) == 3
        out = json.loads(capsys.readouterr().out)
        assert out["checks"]["informative"] is False and out["params"] == {}


def test_posterior_piled_at_a_prior_bound_is_not_informative():
    # low mua over a short range with 5 % noise: the data allow any mua down to the prior's floor
    prof = _profile(DIPOLE, (0.01, 1.0), np.geomspace(0.5, 2.5, 15), 0.05, seed=2024)
    fit = pf.fit_psf(prof, DIPOLE, seed=1)
    assert not fit.informative and fit.checks.numbers["bound_fraction"]["mua"] > pf.BOUND_FRACTION
    assert any("piled at its lower prior bound" in w and "mua" in w for w in fit.warnings)
    assert fit.checks.numbers["bound_fraction"]["musp"] < pf.BOUND_FRACTION  # musp is determined


def test_tail_only_profile_reports_mueff_not_mua_and_musp():
    # far from the source the dipole's shape is set by mueff alone: the posterior lies along constant mueff
    truth = (0.05, 1.5)
    mueff = math.sqrt(3 * truth[0] * (truth[0] + truth[1]))
    fit = pf.fit_psf(_profile(DIPOLE, truth, np.geomspace(3, 8, 20), 0.01, seed=14), DIPOLE, seed=1)
    assert fit.identifiable is False and fit.informative and fit.adequate and not fit.checks.ok
    assert fit.checks.numbers["corr_ln_mua_musp"] < -0.9 and fit.checks.numbers["ln_width95"]["mua"] > 0.2
    m = fit.derived["mueff"]
    assert m["ci95"][0] < mueff < m["ci95"][1] and m["ci68"][0] < m["median"] < m["ci68"][1]
    # mueff is pinned far better than either coefficient
    w = {n: math.log(fit.params[n]["ci95"][1] / fit.params[n]["ci95"][0]) for n in ("mua", "musp")}
    assert math.log(m["ci95"][1] / m["ci95"][0]) < 0.5 * min(w.values())
    said = [x for x in fit.warnings if x.startswith("not identifiable")]
    assert said and "report mueff = " in said[0] and "/mm" in said[0]


def test_cli_exit_status_and_accept_warnings(tmp_path, capsys):
    nd = get_model("normalized_diffusion")
    r, y, s = _profile(nd, (0.7, 0.5), np.geomspace(0.1, 8, 40), 0.005, seed=12)
    path = tmp_path / "nd.csv"
    path.write_text(RadialProfile(r, y, s, np.full(r.size, 50)).to_csv())
    assert main(["fit-psf", "--profile", str(path), "--model", "dipole"]) == 3
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["checks"]["adequate"] is False and out["warnings"] == out["checks"]["warnings"]
    assert "exit 3" in cap.err and "not adequate" in cap.err
    # the summary: each parameter as median (95 % interval) with its unit, digits from the interval
    assert set(out["summary"]) == {"mua", "musp", "jitter", "mueff"} and out["summary"]["mua"].endswith(" /mm")
    assert main(["fit-psf", "--profile", str(path), "--model", "dipole", "--accept-warnings"]) == 0
    assert "not adequate" in capsys.readouterr().err
    # the same profile with the model that made it passes
    assert main(["fit-psf", "--profile", str(path), "--model", "normalized_diffusion"]) == 0
    assert json.loads(capsys.readouterr().out)["checks"]["adequate"] is True


def test_help_documents_the_exit_status(capsys):
    with pytest.raises(SystemExit):
        main(["fit-psf", "--help"])
    text = capsys.readouterr().out
    assert "Exit status" in text and "3 a fit is not informative" in text and "--accept-warnings" in text


@pytest.mark.slow
def test_exact_transport_with_its_own_errors_is_not_adequate_for_the_dipole():
    # labrig's Monte Carlo R(r) (mua 0.01, mus 10, g 0.9, n 1.4; issue 15's case) with its standard errors: the
    # dipole misfits near the source; a jitter absorbed it silently before
    from labrig.sim.montecarlo import Layer, simulate

    res = simulate(Layer(mua=0.01, mus=10.0, g=0.9, n=1.4), photons=100_000, seed=5, radial_bins=30, r_max=6.0)
    fit = pf.fit_psf((res.r_mid, res.R_r, res.R_r_se), DIPOLE, seed=1)
    assert not fit.adequate and not fit.checks.ok


def _session_two_spots(path):
    """A session with two bracketed PSF captures (RGGB, 12 bit, G channel) of a dipole spot: one lit, one with
    the laser off (dark frames only)."""
    from labrig.analysis.bayer import channel_map
    from labrig.session import create_session

    rng = np.random.default_rng(21)
    h = w = 120
    p_mm, black, white, k_e = 0.04, 64.0, 4095.0, 5.0
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    rr = np.hypot(xx - 60.2, yy - 59.7) * p_mm
    gains = np.array([1.0, 0.7, 0.4])[channel_map("RGGB", (h, w))]
    lit = 3e8 * DIPOLE.profile(rr.ravel(), (0.05, 1.5)).reshape(h, w) * p_mm**2 * gains
    exposures = [1e-4, 1e-3, 1e-2, 1e-1]
    s = create_session(path, protocol="psf-spot", protocol_text="", operator="test", rig_toml="", steps=["psf"],
                       durable=False)
    with s:
        s.add_sample("P1", "phantom")
        s.begin_step("psf")
        for rate in (lit, np.zeros_like(lit)):
            darks, frames = [], []
            for t in exposures:
                dark = black + rng.normal(0, 2.5 / k_e, (1, h, w))
                darks.append(s.add_capture("dark", np.clip(np.rint(dark), 0, white).astype(np.uint16),
                                           {"exposure_s": [t], "gain": [1.0], "black_level": [black],
                                            "white_level": [white], "timestamp": [0.0]}, sample=None, step="psf"))
                e = rate * t * k_e
                frames.append(np.clip(np.rint((e + rng.normal(0, 1, e.shape) * np.sqrt(e + 2.5**2)) / k_e + black),
                                      0, white).astype(np.uint16))
            n = len(exposures)
            s.add_capture("psf", np.stack(frames), {"exposure_s": exposures, "gain": [1.0] * n,
                                                    "black_level": [black] * n, "white_level": [white] * n,
                                                    "timestamp": [0.0] * n, "dark": darks},
                          sample="P1", step="psf", attrs={"bayer": "RGGB", "pixel_mm": p_mm, "channels": ["G"]})
        s.set_calibration("camera", {"e_per_count": k_e, "read_noise_e": 2.5})
        s.finish_step("psf")
    return path


def test_session_fits_record_the_checks_and_go_on_past_a_capture_without_signal(tmp_path, capsys):
    from labrig.psf_archive import fit_rows, fit_session
    from labrig.session import open_session

    path = _session_two_spots(tmp_path / "s.h5")
    out = fit_session(str(path), model="dipole", settings={"n": 1.4, "beam_waist_mm": 0.0}, seed=1)  # as the CLI
    lit, dark = out["fitted"]
    assert lit["checks_ok"] is True and lit["warnings"] == [] and "mueff" in lit["derived"]
    assert dark["checks_ok"] is False and dark["params"] == {} and "no signal" in dark["warnings"][0]
    with open_session(path) as s:
        rows = fit_rows(s)
        _arrays, attrs = s.analysis(lit["analysis"])
        assert attrs["informative"] and attrs["adequate"] and attrs["identifiable"] and attrs["checks_ok"]
        assert json.loads(attrs["checks_json"])["numbers"]["dof"] > 5
        lo, hi = attrs["mueff_ci95"]
        assert lo < math.sqrt(3 * 0.05 * 1.55) < hi
        arrays, attrs = s.analysis(dark["analysis"])
        assert attrs["informative"] is False or attrs["informative"] == 0
        assert "chain" not in arrays and arrays["r_mm"].size == arrays["value"].size
    assert [r["checks_ok"] for r in rows] == [True, False]
    assert rows[0]["summary"]["mua"].endswith("/mm") and "–" in rows[0]["summary"]["mua"]
    assert rows[1]["summary"] == {} and rows[1]["warnings"]
    # the CLI says it: exit 3 (a re-run skips both fits and reads their recorded checks back)
    assert main(["fit-psf", str(path), "--seed", "1", "--model", "dipole", "--n", "1.4"]) == 3
    again = json.loads(capsys.readouterr().out)
    assert not again["fitted"] and [e["checks_ok"] for e in again["skipped"]] == [True, False]
    assert main(["fit-psf", str(path), "--seed", "1", "--model", "dipole", "--n", "1.4", "--accept-warnings"]) == 0


def test_the_psf_figure_shows_the_checks():
    from labrig.ui.figures_psf import corner_figure, profile_figure

    nd = get_model("normalized_diffusion")
    r, y, s = _profile(nd, (0.7, 0.5), np.geomspace(0.1, 8, 40), 0.005, seed=12)
    prof = RadialProfile(r, y, s, np.full(r.size, 50), channel="G")
    bad = pf.fit_psf(prof, DIPOLE, seed=1)
    texts = [t.get_text() for t in profile_figure(prof, bad, DIPOLE).axes[0].texts]
    box = next(t for t in texts if "converged" in t)
    assert "not adequate" in box and "chi^2/dof" in box
    title = profile_figure(prof, bad, DIPOLE).axes[0].get_title()
    assert "mua " in title and "/mm" in title and "mueff" in title and "–" in title
    good = pf.fit_psf(prof, nd, seed=1)
    fig = profile_figure(prof, good, nd)
    box = next(t for t in fig.axes[0].texts if "converged" in t.get_text())
    assert box.get_text().splitlines() == ["converged, informative, adequate"]
    assert box.get_color() == "k"
    titles = [a.get_title() for a in corner_figure(good).axes if a.get_title()]
    assert titles and all("(68 %)" in t and "–" in t for t in titles)
