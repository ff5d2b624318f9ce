"""The amplitude prior of an absolute PSF profile (issue 15, item 6): the log-normal prior of the white standard's
calibration error, its marginal against numerical integration, its coverage on synthetic profiles with a known
amplitude error, the bad inputs, and the fingerprint."""

from __future__ import annotations

import math
import re
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from _labrig_testing.benches import load_bench
from scipy import integrate, stats

from labrig.analysis.psf_fit import fit_psf
from labrig.analysis.psf_fit_problem import LogProb, Problem
from labrig.analysis.psf_models import get_model
from labrig.errors import ArchiveError, InputError
from labrig.psf_absolute import (
    AmplitudePrior,
    amplitude_prior,
    check_reflectance,
    parse_reflectance,
    power_reading,
)

THETA = np.array([0.02, 1.0])  # mu_a, mu_s' (1/mm)


def _profile(a: float = 1.0, noise: float = 0.01, seed: int = 0):
    m = get_model("dipole", n=1.4)
    r = np.geomspace(0.3, 8.0, 30)
    mm = m.profile(r, THETA)
    rng = np.random.default_rng(seed)
    sig = noise * mm
    return m, r, a * mm + sig * rng.standard_normal(r.size), sig


def test_prior_marginal_equals_numerical_integration_over_the_amplitude():
    """LogProb samples u = ln a with the prior N(u; ln a_m, sd^2); integrating its density over u must equal the
    brute-force integral over a of the Gaussian likelihood times the log-normal density in a (scipy's lognorm)."""
    m, r, y, sig = _profile(1.03)
    prior = AmplitudePrior(1.01, 0.02)
    prob = Problem(m, r, y, sig, prior)
    lp = LogProb(prob, 1.0)
    assert prob.names == ("mua", "musp", "amplitude") and prob.amplitude == "fixed"
    for u_rest in ([math.log(0.02), math.log(1.0), math.log(3e-3)], [math.log(0.021), math.log(0.97), math.log(0.02)]):
        theta = np.exp(u_rest[:2])
        s = math.exp(u_rest[2])
        mm = m.profile(r, theta)

        def loglike(a, mm=mm, s=s):  # the fixed-amplitude likelihood at amplitude a, written out
            v = sig**2 + (s * a * mm) ** 2
            return -0.5 * np.sum((y - a * mm) ** 2 / v + np.log(2 * np.pi * v))

        ref = loglike(1.03)
        dens = stats.lognorm(s=prior.sd_ln, scale=prior.median).pdf
        val, _err = integrate.quad(lambda a, ref=ref, loglike=loglike, dens=dens: math.exp(loglike(a) - ref) * dens(a),
                                  0.85, 1.2, points=[0.98, 1.0, 1.03, 1.06], epsabs=0, epsrel=1e-10, limit=400)
        brute = ref + math.log(val)
        got = float(lp.marginal_loglike(np.array([u_rest]))[0])
        assert got == pytest.approx(brute, abs=1e-6)
        # and the sampled density itself: the fixed likelihood at a plus the normal log density of ln a
        u = np.array([[*u_rest[:2], math.log(1.02), u_rest[2]]])
        want = loglike(1.02) + stats.norm(math.log(prior.median), prior.sd_ln).logpdf(math.log(1.02))
        assert float(lp(u)[0]) == pytest.approx(want, rel=1e-12)


def test_a_wide_prior_gives_the_free_amplitude_posterior_a_narrow_one_the_fixed():
    m, r, y, sig = _profile(1.0, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kw = dict(seed=1, nwalkers=24, fixed_steps=1500)
        free = fit_psf((r, y, sig), m, amplitude="free", **kw)
        wide = fit_psf((r, y, sig), m, amplitude=AmplitudePrior(1.0, 0.3), **kw)
        fixed = fit_psf((r, y, sig), m, amplitude="fixed", **kw)
        narrow = fit_psf((r, y, sig), m, amplitude=AmplitudePrior(1.0, 1e-3), **kw)
    assert wide.amplitude_mode == "prior" and "amplitude" in wide.param_names
    for q in ("mua", "musp"):
        w = lambda f, q=q: math.log(f.params[q]["ci95"][1] / f.params[q]["ci95"][0])  # noqa: E731
        assert w(wide) == pytest.approx(w(free), rel=0.15)
        assert w(narrow) == pytest.approx(w(fixed), rel=0.15)
        assert w(narrow) < 0.7 * w(free)


@pytest.mark.slow
def test_a_known_amplitude_error_is_covered_with_the_prior_not_fixed():
    """Synthetic absolute profiles whose calibration is off by a = exp(e), e ~ N(0, 0.03^2): fixed at 1 the mu_a
    intervals miss (z far above 1), with the prior of that sd they hold (mean z^2 near 1)."""
    m = get_model("dipole", n=1.4)
    r = np.geomspace(0.3, 8.0, 30)
    mm = m.profile(r, THETA)
    rng = np.random.default_rng(7)
    z2 = {"fixed": [], "prior": []}
    hits = {"fixed": 0, "prior": 0}
    n = 10
    for i in range(n):
        a = math.exp(0.03 * rng.standard_normal())
        sig = 0.01 * mm
        y = a * mm + sig * rng.standard_normal(r.size)
        for mode, amp in (("fixed", "fixed"), ("prior", AmplitudePrior(1.0, 0.03))):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                f = fit_psf((r, y, sig), m, amplitude=amp, seed=i, nwalkers=32)
            lo68, hi68 = f.params["mua"]["ci68"]
            z2[mode].append(((f.params["mua"]["median"] - THETA[0]) / (0.5 * (hi68 - lo68))) ** 2)
            lo, hi = f.params["mua"]["ci95"]
            hits[mode] += lo <= THETA[0] <= hi
    assert np.mean(z2["prior"]) < 2.5 and hits["prior"] >= 8
    assert np.mean(z2["fixed"]) > 4.0 and hits["fixed"] <= 7


def test_reflectance_and_its_sd_are_checked():
    assert check_reflectance(0.99) == (0.99, None)
    assert parse_reflectance("0.99+-0.01") == (0.99, 0.01)
    assert parse_reflectance("0.99±0.01") == (0.99, 0.01)
    assert parse_reflectance(" 0.98 +/- 0.005 ") == (0.98, 0.005)
    for bad, match in (("0", r"\(0, 1\]"), ("1.2", r"\(0, 1\]"), ("nan", r"\(0, 1\]"), ("abc", "a number"),
                       ("0.99+--0.01", ">= 0"), ("0.99+-x", "a number"), ("0.5+-0.6", "not below")):
        with pytest.raises(InputError, match=match):
            parse_reflectance(bad)


def test_power_readings_scatter_enters_and_a_spread_is_refused():
    cap = SimpleNamespace(name="c", per_frame={"laser_mw": [2.0, 2.02, 1.98, 2.0]})
    mean, rel = power_reading(cap)
    assert mean == pytest.approx(2.0)
    assert rel == pytest.approx(np.std([2.0, 2.02, 1.98, 2.0], ddof=1) / 2 / 2.0)
    with pytest.raises(ArchiveError, match="one power"):
        power_reading(SimpleNamespace(name="c", per_frame={"laser_mw": [2.0, 2.5]}))
    cal = SimpleNamespace(terms={"white_noise": 0.003, "reflectance": 0.004}, capture="w")
    pr = amplitude_prior(cal, cap)
    assert pr == "prior" and pr.median == 1.0
    assert pr.sd_ln == pytest.approx(math.sqrt(0.003**2 + 0.004**2 + rel**2))
    with pytest.raises(InputError, match="fixed"):
        AmplitudePrior(1.0, 0.0)


# ------------------------------------------------------------------------------------------------------------
# sessions of the simulated rig (about a second each)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    mod = load_bench("psf_coverage")

    def make(name: str, samples: list[str]) -> str:
        return str(mod.capture_session(tmp_path_factory.mktemp(name), 1000, samples, ["green"]))

    return SimpleNamespace(phantom=make("phantom", ["white", "phantom_0.5"]), skin=make("skin", ["white", "skin"]),
                           no_white=make("nowhite", ["phantom_0.5"]))


def _unstated_session(folder, steps: str) -> str:
    """A psf_coverage session (seed 1000, 320 x 240) whose rig states no camera noise, from protocol ``steps``."""
    from labrig.ui import demo

    mod = load_bench("psf_coverage")
    rig = mod.write_world(folder, 1000)
    text = rig.read_text(encoding="utf-8")
    rig.write_text(text[:text.index("# The camera's noise calibration")], encoding="utf-8")
    proto = folder / "p.toml"
    proto.write_text(steps, encoding="utf-8")
    path = folder / "s.h5"
    demo.capture(str(rig), path, protocol=str(proto), progress=False)
    return str(path)


def test_without_a_camera_calibration_the_white_is_weighed_by_the_sessions_photon_transfer(tmp_path):
    """No stated noise: the white standard's capture is weighed by labrig.photon_transfer's estimate from the
    white reference and the two shortest dark frames (a psf_coverage session has no dark capture of two frames),
    and its noise term comes out as with the simulated sensor's truth (5 e-/count, 2.5 e-) to 2 %. The older
    estimate here read the read noise from the 1 s dark frame's spatial scatter (dark current in it): 3.7 e-."""
    from labrig.photon_transfer import photon_transfer
    from labrig.psf_absolute import white_calibration, white_psf_capture
    from labrig.session import open_session

    mod = load_bench("psf_coverage")
    path = _unstated_session(tmp_path, mod.protocol_text(["white", "phantom_0.5"], ["green"]))
    with open_session(path) as s:
        assert s.calibration("camera") is None
        pt = photon_transfer(s)
        assert pt.e_per_count == pytest.approx(5.0, rel=0.03) and pt.read_noise_e == pytest.approx(2.5, rel=0.05)
        w = white_psf_capture(s, "green")
        got = white_calibration(s, w, "G", reflectance=0.99)
        truth = white_calibration(s, w, "G", reflectance=0.99, noise=(5.0, 2.5))
    assert got.noise_source.startswith("photon transfer of ") and "0001_white" in got.noise_source
    assert truth.noise_source == "camera noise model"
    assert got.incident == pytest.approx(truth.incident, rel=1e-4)  # the HDR merge's weights: no noise model
    assert got.terms["white_noise"] == pytest.approx(truth.terms["white_noise"], rel=0.02)


def test_without_a_camera_calibration_nor_repeated_frames_the_white_is_refused(tmp_path):
    from labrig.psf_absolute import white_calibration, white_psf_capture
    from labrig.session import open_session

    steps = ('[protocol]\nname = "psf-only"\ndescription = "A PSF capture on the white standard."\n\n'
             '[[step]]\ntype = "psf"\nsample = "white"\nlines = ["green"]\npower_mw = 0.02\n')
    path = _unstated_session(tmp_path, steps)
    with open_session(path) as s, pytest.raises(ArchiveError) as err:
        white_calibration(s, white_psf_capture(s, "green"), "G", reflectance=0.99)
    msg = str(err.value)
    assert "no camera noise model" in msg and "no two lit frames" in msg
    assert "--gain-e-per-count" in msg and "calibrate-camera" in msg and "white reference" in msg
    assert msg.count(path) == 1


def _first_fingerprint(path: str, **kw) -> str:
    from labrig.psf_archive import FitJob, plan_fits
    from labrig.session import open_session

    with open_session(path) as s:
        for job in plan_fits(s, model="mc", settings={"g": 0.6, "n": 1.41}, flat_capture="0001_white", **kw):
            assert isinstance(job, FitJob)
            return job.fingerprint
    raise AssertionError("no fit planned")


def test_the_fingerprint_changes_with_the_amplitude_mode_and_prior(rig):
    free = _first_fingerprint(rig.phantom)
    fixed = _first_fingerprint(rig.phantom, white_reflectance=0.99)
    prior0 = _first_fingerprint(rig.phantom, white_reflectance=0.99, white_reflectance_sd=0.0)
    prior1 = _first_fingerprint(rig.phantom, white_reflectance=0.99, white_reflectance_sd=0.01)
    explicit = _first_fingerprint(rig.phantom, white_reflectance=0.99, amplitude="prior")
    assert len({free, fixed, prior0, prior1}) == 4
    assert explicit == prior0  # amplitude "prior" without an sd: the stated sd is 0
    assert _first_fingerprint(rig.phantom, white_reflectance=0.99) == fixed  # stable: a re-run skips
    assert _first_fingerprint(rig.phantom, white_reflectance=0.98, white_reflectance_sd=0.01) != prior1


def test_the_prior_is_recorded_and_a_refit_skipped(rig, tmp_path):
    import json
    import shutil

    from labrig.psf_archive import fit_path, fit_session
    from labrig.session import open_session

    path = str(tmp_path / "s.h5")
    shutil.copy(rig.phantom, path)
    kw = dict(model="mc", settings={"g": 0.6, "n": 1.41}, flat_capture="0001_white", white_reflectance=0.99,
              white_reflectance_sd=0.01, max_steps=600, nwalkers=16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = fit_session(path, **kw)
    (entry,) = out["fitted"]
    assert entry["amplitude"]["mode"] == "prior" and entry["amplitude"]["distribution"] == "lognormal"
    terms = entry["amplitude"]["terms"]
    assert terms["reflectance"] == pytest.approx(0.01 / 0.99)
    assert 0.001 < terms["white_noise"] < 0.05  # the white spot's shot noise: a few electrons-thousand in 2-4 pixels
    assert "amplitude" in entry["params"]
    with open_session(path) as s:
        attrs = s.analysis(fit_path(entry["capture"], "G", "mc"))[1]
        assert attrs["amplitude_mode"] == "prior"
        assert json.loads(attrs["amplitude_prior_json"])["sd_ln"] == pytest.approx(entry["amplitude"]["sd_ln"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = fit_session(path, **kw)
    assert again["fitted"] == [] and len(again["skipped"]) == 1


def test_bad_inputs_name_the_input_and_the_fix(rig, capsys):
    from labrig.psf_archive import fit_session
    from labrig.ui.cli import main

    st = dict(model="mc", settings={"g": 0.6, "n": 1.41})
    with pytest.raises(ArchiveError, match="no PSF capture of line.*green.*white standard.*add a psf step"):
        fit_session(rig.no_white, **st, white_reflectance=0.99, white_reflectance_sd=0.01)
    with pytest.raises(ArchiveError, match="skin.*epidermis.*0.73.*without --white-reflectance"):
        fit_session(rig.skin, **st, white_reflectance=0.99, white_reflectance_sd=0.01)
    with pytest.raises(InputError, match="reflectance"):
        fit_session(rig.phantom, **st, amplitude="prior")
    for words, what in ((["--white-reflectance", "1.5"], r"--white-reflectance.*\(0, 1\]"),
                        (["--white-reflectance", "0.99", "--white-reflectance-sd", "-0.01"],
                         "--white-reflectance-sd.*>= 0"),
                        (["--white-reflectance", "0.99+-0.01", "--white-reflectance-sd", "0.01"], "twice"),
                        (["--white-reflectance-sd", "0.01"], "give --white-reflectance R"),
                        (["--amplitude", "prior"], "--white-reflectance R"),
                        (["--white-reflectance", "0.99", "--amplitude", "free"], "drop one")):
        assert main(["fit-psf", rig.phantom, "--model", "mc", "--g", "0.6", "--n", "1.41", *words]) == 1
        err = capsys.readouterr().err
        assert err.count("error:") == 1 and re.search(what, err), (words, err)
    assert main(["fit-psf", rig.no_white, "--model", "mc", "--g", "0.6", "--n", "1.41", "--white-reflectance",
                 "0.99"]) == 1
    err = capsys.readouterr().err
    assert "white standard" in err and "Traceback" not in err
    assert main(["fit-psf", rig.skin, "--white-reflectance", "0.99+-0.01"]) == 1
    assert "epidermis" in capsys.readouterr().err


def test_skin_with_the_amplitude_fixed_is_fitted_and_warned(rig):
    from labrig.psf_archive import plan_fits
    from labrig.session import open_session

    with open_session(rig.skin) as s:
        (job,) = list(plan_fits(s, model="mc", settings={"g": 0.8, "n": 1.4}, white_reflectance=0.99))
    assert job.amplitude == "fixed" and any("epidermis" in n for n in job.notes)


def test_a_wrong_stated_reflectance_is_said_as_a_calibration_conflict(rig, tmp_path, capsys):
    """The simulated standard reflects 0.99; told 0.90, the absolute profile is 10 % too high, which the white
    capture's error (under 1 %) cannot hold: the fit says so (and records the shape's own amplitude)."""
    import shutil

    from labrig.ui.cli import main

    path = str(tmp_path / "s.h5")
    shutil.copy(rig.phantom, path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["fit-psf", path, "--model", "mc", "--g", "0.6", "--n", "1.41", "--flat-capture", "0001_white",
                   "--white-reflectance", "0.90", "--max-steps", "600", "--nwalkers", "16", "--accept-warnings"])
    assert rc == 0
    out = capsys.readouterr()
    assert "calibration conflict" in out.err
    import json

    (entry,) = json.loads(out.out)["fitted"]
    check = entry["amplitude"]["check"]
    assert check["free"] == pytest.approx(0.90 / 0.99, rel=0.03) and check["z"] < -3


def _first_mc_fingerprint(rig, settings):
    """The fingerprint of the first mc fit plan_fits plans on the phantom session with ``settings``."""
    from labrig.psf_archive import FitJob, plan_fits
    from labrig.session import open_session

    with open_session(rig.phantom) as s:
        for job in plan_fits(s, model="mc", settings=settings, flat_capture="0001_white"):
            assert isinstance(job, FitJob)
            return job.fingerprint
    raise AssertionError("no fit planned")


def test_the_fingerprint_names_the_mc_table_as_the_model_reads_it(rig):
    # a fit on the raw table (smooth 0) is another fit than one on the smoothed table the model loads by default
    from labrig.analysis.psf_mc_tables import SMOOTH_BANDWIDTH

    default = _first_mc_fingerprint(rig, {"g": 0.6, "n": 1.41})
    raw = _first_mc_fingerprint(rig, {"g": 0.6, "n": 1.41, "smooth": 0.0})
    stated = _first_mc_fingerprint(rig, {"g": 0.6, "n": 1.41, "smooth": SMOOTH_BANDWIDTH})
    assert raw != default and stated != raw


def test_a_fit_on_the_table_smoothed_under_another_variance_bound_is_refitted(rig, monkeypatch):
    # the smoothed table's per-bin variance (psf_mc_tables.SMOOTH_VARIANCE, 2026-12-25: P_j^2 C_jj sum_k |R_jk|)
    # enters the fingerprint: a fit stored under the bound before has other intervals and is planned again; a fit
    # on the raw table (smooth 0), which no bound touches, keeps its fingerprint
    import labrig.analysis.psf_mc_tables as T

    smoothed = _first_mc_fingerprint(rig, {"g": 0.6, "n": 1.41})
    raw = _first_mc_fingerprint(rig, {"g": 0.6, "n": 1.41, "smooth": 0.0})
    monkeypatch.setattr(T, "SMOOTH_VARIANCE", "P_j sum_k |C_jk| P_k")
    assert _first_mc_fingerprint(rig, {"g": 0.6, "n": 1.41}) != smoothed
    assert _first_mc_fingerprint(rig, {"g": 0.6, "n": 1.41, "smooth": 0.0}) == raw
