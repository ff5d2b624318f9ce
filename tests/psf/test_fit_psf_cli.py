"""``labrig fit-psf``: CSV mode (JSON out) and session mode (fits written under /analysis, re-runs skipped)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from labrig.analysis.bayer import channel_map
from labrig.analysis.psf_models import get_model
from labrig.analysis.psf_profile import RadialProfile
from labrig.ui.cli import main

DIPOLE = get_model("dipole", n=1.4)
#: the sessions here render a dipole spot: fit it with the dipole (the session mode's default is mc)
DIPOLE_ARGS = ("--model", "dipole", "--n", "1.4")
TRUTH = (0.05, 1.5)


def _csv(tmp_path, seed=0):
    r = np.geomspace(0.1, 8, 40)
    rng = np.random.default_rng(seed)
    t = 1e4 * DIPOLE.profile(r, TRUTH)
    s = 0.02 * t
    path = tmp_path / "prof.csv"
    path.write_text(RadialProfile(r, t + s * rng.standard_normal(40), s, np.full(40, 50), channel="G").to_csv())
    return path


def test_csv_mode_prints_documented_json(tmp_path, capsys):
    path = _csv(tmp_path)
    assert main(["fit-psf", "--profile", str(path), "--model", "dipole", "--n", "1.4", "--seed", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == "dipole" and out["settings"]["n"] == 1.4 and out["settings"]["beam_waist_mm"] == 0.0
    for name, truth in zip(("mua", "musp"), TRUTH, strict=True):
        p = out["params"][name]
        assert set(p) == {"median", "ci68", "ci95"}
        assert p["ci95"][0] < p["ci68"][0] < p["median"] < p["ci68"][1] < p["ci95"][1]
        assert p["ci95"][0] < truth < p["ci95"][1]
    d = out["diagnostics"]
    assert set(d) >= {"converged", "acceptance_fraction", "tau", "ess", "steps", "seconds"}
    assert d["converged"] is True
    # same seed, same answer
    assert main(["fit-psf", "--profile", str(path), "--seed", "3", "--beam-waist-mm", "0"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["params"]["mua"] == out["params"]["mua"]


def test_csv_mode_with_beam_and_lsq(tmp_path, capsys):
    path = _csv(tmp_path, seed=1)
    assert main(["fit-psf", "--profile", str(path), "--beam-waist-mm", "0.05", "--lsq", "--seed", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["settings"]["beam_waist_mm"] == 0.05
    assert set(out["least_squares"]["params"]) == {"mua", "musp", "amplitude"}


def test_cli_errors_are_reported_not_raised(tmp_path, capsys):
    assert main(["fit-psf", "--profile", str(tmp_path / "missing.csv")]) == 1
    assert "cannot read" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("radius,value\n1,2\n")
    assert main(["fit-psf", "--profile", str(bad)]) == 1
    assert "header" in capsys.readouterr().err
    assert main(["fit-psf"]) == 1
    assert "either --profile" in capsys.readouterr().err
    assert main(["fit-psf", "--profile", str(_csv(tmp_path)), "--model", "multipole"]) == 1
    assert "--thickness-mm" in capsys.readouterr().err
    assert main(["fit-psf", "--profile", str(_csv(tmp_path)), "--model", "nope"]) == 1
    assert "unknown PSF model" in capsys.readouterr().err


def _session_with_psf(path, rng, vignetting=0.0, sample=None):
    """An HDF5 session with one bracketed PSF capture of a dipole spot (RGGB, 12 bit), its darks and a flat
    (uniformly lit diffuser) capture; ``vignetting`` s gives the optics a response (1 + s r^2/r_c^2)^-2."""
    from labrig.session import create_session

    h = w = 160
    p_mm = 0.03
    black, white, k_e = 64.0, 4095.0, 5.0  # counts, counts, electrons per count
    centre = (80.3, 79.6)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    rr = np.hypot(xx - centre[0], yy - centre[1]) * p_mm
    gains = np.array([1.0, 0.7, 0.4])[channel_map("RGGB", (h, w))]
    vig = (1 + vignetting * ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / ((w - 1) ** 2 / 2)) ** -2
    rate = 3e8 * DIPOLE.profile(rr.ravel(), TRUTH).reshape(h, w) * p_mm**2 * gains * vig  # counts/s
    exposures = [1e-4, 1e-3, 1e-2, 1e-1]
    s = create_session(path, protocol="psf-spot", protocol_text="", operator="test", rig_toml="", steps=["psf"],
                       durable=False)
    with s:
        if sample is not None:
            s.add_sample(sample, "phantom")
        s.begin_step("psf")
        dark_names, frames = [], []
        for t in exposures:
            dark = black + rng.normal(0, 2.5 / k_e, (1, h, w))
            dark_names.append(s.add_capture("dark", np.clip(np.rint(dark), 0, white).astype(np.uint16),
                                            {"exposure_s": [t], "gain": [1.0], "black_level": [black],
                                             "white_level": [white], "timestamp": [0.0]}, sample=None, step="psf"))
            e = rate * t * k_e
            sig = (e + rng.normal(0, 1, e.shape) * np.sqrt(e + 2.5**2)) / k_e + black
            frames.append(np.clip(np.rint(sig), 0, white).astype(np.uint16))
        n = len(exposures)
        s.add_capture("psf", np.stack(frames), {"exposure_s": exposures, "gain": [1.0] * n,
                                                "black_level": [black] * n, "white_level": [white] * n,
                                                "timestamp": [0.0] * n, "dark": dark_names},
                      sample=sample, step="psf", attrs={"bayer": "RGGB", "pixel_mm": p_mm, "channels": ["G"]})
        flat = black + 2000.0 * gains * vig + rng.normal(0, 2.0, (8, h, w))
        s.add_capture("flat", np.clip(np.rint(flat), 0, white).astype(np.uint16),
                      {"exposure_s": [0.01] * 8, "gain": [1.0] * 8, "black_level": [black] * 8,
                       "white_level": [white] * 8, "timestamp": [0.0] * 8}, sample=None, step="psf",
                      attrs={"bayer": "RGGB"})
        s.set_calibration("camera", {"e_per_count": k_e, "read_noise_e": 2.5})
        s.finish_step("psf")
    return path


def test_session_mode_writes_and_skips(tmp_path, capsys):
    from labrig.session import open_session

    path = _session_with_psf(tmp_path / "s.h5", np.random.default_rng(5))
    assert main(["fit-psf", str(path), "--seed", "2", *DIPOLE_ARGS]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["fitted"]) == 1 and not out["skipped"]
    where = out["fitted"][0]["analysis"]
    with open_session(path) as s:
        arrays, attrs = s.analysis(where)
        assert attrs["model"] == "dipole" and attrs["channel"] == "G"
        assert attrs["sources"][0] == out["fitted"][0]["capture"] and len(attrs["sources"]) == 5
        assert attrs["sigma_source"].startswith("max")
        for name, truth in zip(("mua", "musp"), TRUTH, strict=True):
            lo, hi = attrs[f"{name}_ci95"]
            assert lo < truth < hi, (name, lo, hi)
        assert arrays["chain"].shape[1] == 4 and arrays["r_mm"].size == arrays["value"].size
        assert np.all(arrays["r_sd_mm"] > 0) and np.all(arrays["r_sd_mm"] < arrays["r_mm"])
    # a re-run with the same inputs skips; a different model fits anew
    assert main(["fit-psf", str(path), "--seed", "2", *DIPOLE_ARGS]) == 0
    again = json.loads(capsys.readouterr().out)
    assert not again["fitted"] and again["skipped"][0]["analysis"] == where
    # (an exponential cannot describe a dipole spot: the fit is recorded, and says so with exit 3; issue 15)
    assert main(["fit-psf", str(path), "--seed", "2", "--model", "exponential"]) == 3
    captured = capsys.readouterr()
    assert len(json.loads(captured.out)["fitted"]) == 1
    assert "not adequate" in captured.err and "note:" not in captured.err  # not simulated: no world's model to name


def test_session_default_is_mc_at_each_samples_kinds_optics_and_a_replaced_fit_is_said(tmp_path, capsys):
    """Issue 15: ``labrig fit-psf SESSION.h5`` fits mc by default, each sample at its kind's g and n
    (labrig.psf_archive.SAMPLE_OPTICS: a phantom g 0.6, n 1.41), and says so; --g/--n apply to every sample. A fit
    at other optics replaces the one stored at psf/<capture>/<channel>/mc, and its entry and a note say so."""
    from labrig.session import open_session

    path = _session_with_psf(tmp_path / "m.h5", np.random.default_rng(7), sample="P1")
    quick = ["--seed", "2", "--nwalkers", "16", "--max-steps", "300", "--accept-warnings"]
    assert main(["fit-psf", str(path), "--g", "0.8", "--n", "1.4", *quick]) == 0  # skin's optics, given for all
    first = json.loads(capsys.readouterr().out)
    assert first["optics"] == {"P1": {"kind": "phantom", "g": 0.8, "n": 1.4, "from": "given"}}
    assert "replaces" not in first["fitted"][0]
    where = first["fitted"][0]["analysis"]
    assert where.endswith("/G/mc")
    assert main(["fit-psf", str(path), *quick]) == 0  # the default: mc at the phantom's own optics
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["optics"] == {"P1": {"kind": "phantom", "g": 0.6, "n": 1.41, "from": "the phantoms' default"}}
    assert "mc optics: P1 (phantom) g 0.6, n 1.41" in cap.err
    (entry,) = out["fitted"]
    assert entry["analysis"] == where and entry["replaces"]["g"] == 0.8 and entry["replaces"]["n"] == 1.4
    assert f"note: {where} replaces the fit stored there at other settings (g 0.8, n 1.4" in cap.err
    with open_session(path) as s:
        attrs = s.analysis(where)[1]
        assert attrs["model"] == "mc"
        assert (json.loads(attrs["settings_json"])["g"], json.loads(attrs["settings_json"])["n"]) == (0.6, 1.41)
    # the phantom's optics given explicitly are the same fit (the same fingerprint): skipped, nothing replaced
    assert main(["fit-psf", str(path), "--model", "mc", "--g", "0.6", "--n", "1.41", *quick]) == 0
    again = json.loads(capsys.readouterr().out)
    assert not again["fitted"] and again["skipped"][0]["analysis"] == where
    # a --g alone applies to every sample, n staying the kind's: here a (g, n) with no shipped table, refused so
    assert main(["fit-psf", str(path), "--g", "0.8", *quick]) == 1
    assert "no Monte Carlo table for g=0.8, n=1.41" in capsys.readouterr().err
    # --g is mc's: refused with another model
    assert main(["fit-psf", str(path), "--model", "dipole", "--g", "0.8"]) == 1
    assert "--g applies to --model mc" in capsys.readouterr().err


def test_sample_optics_table():
    from labrig.psf_archive import SAMPLE_OPTICS, sample_optics
    from labrig.ui.demo import SAMPLE_OPTICS as DEMO_OPTICS

    assert DEMO_OPTICS is SAMPLE_OPTICS  # one table: the demo's fits and fit-psf's default
    info = {"P1": {"kind": "phantom"}, "cheek": {"kind": "subject"}}
    assert sample_optics(info, "P1") == {"g": 0.6, "n": 1.41}
    assert sample_optics(info, "cheek") == {"g": 0.8, "n": 1.4}  # a person
    assert sample_optics(info, "skin") == {"g": 0.8, "n": 1.4}  # the simulated rig's skin (recorded as a phantom)
    assert sample_optics(info, "white") == {"g": 0.6, "n": 1.41}
    assert sample_optics(info, "cheek", {"n": 1.33, "g": None}) == {"g": 0.8, "n": 1.33}


def test_profile_mode_default_stays_the_dipole(tmp_path, capsys):
    """A profile CSV names no sample, so no optics to take: its default model is the dipole at n 1.4 (--help
    says so and how to fit mc)."""
    assert main(["fit-psf", "--profile", str(_csv(tmp_path)), "--seed", "3"]) == 0
    assert json.loads(capsys.readouterr().out)["model"] == "dipole"
    with pytest.raises(SystemExit):
        main(["fit-psf", "--help"])
    said = " ".join(capsys.readouterr().out.split())
    assert "[mc for a SESSION.h5, each sample at its kind's g and n; dipole with --profile]" in said


def test_session_mode_without_psf_captures(tmp_path, capsys):
    from labrig.session import create_session

    path = tmp_path / "empty.h5"
    create_session(path, protocol="x", protocol_text="", operator="t", rig_toml="", steps=["a"],
                   durable=False).close()
    assert main(["fit-psf", str(path)]) == 1
    assert "no PSF captures" in capsys.readouterr().err


@pytest.mark.parametrize(("model", "extra", "theta"), [("sog", ["--channel", "G"], (0.5, 1.3)),
                                                      ("normalized_diffusion", [], (0.7, 0.4)),
                                                      ("multipole", ["--thickness-mm", "3"], TRUTH)])
def test_other_models_from_cli(tmp_path, capsys, model, extra, theta):
    settings = {"sog": {"channel": "G"}, "multipole": {"thickness_mm": 3.0, "n": 1.4}}.get(model, {})
    m = get_model(model, **settings)
    r = np.geomspace(0.05, 5, 30)
    t = 1e3 * m.profile(r, theta)
    s = 0.02 * t
    y = t + s * np.random.default_rng(4).standard_normal(r.size)
    path = tmp_path / "p.csv"
    path.write_text(RadialProfile(r, y, s, np.full(r.size, 9)).to_csv())
    assert main(["fit-psf", "--profile", str(path), "--model", model, *extra]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == model and "jitter" in out["params"] and out["diagnostics"]["converged"]
    shape = [n for n in out["params"] if n not in ("amplitude", "jitter")]
    assert shape == [n for n in m.param_names if n != m.scale_param]
    lo, hi = out["params"][shape[-1]]["ci95"]
    assert lo < theta[-1] < hi


def test_unconverged_fit_is_flagged_in_json(tmp_path, capsys):
    # a Gaussian sum cannot follow a dipole tail over 2 decades: with a small step cap the fit must say so
    # (and it cannot describe the profile: not adequate, exit 3; issue 15)
    assert main(["fit-psf", "--profile", str(_csv(tmp_path)), "--model", "sog", "--max-steps", "300"]) == 3
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["checks"]["adequate"] is False
    assert out["diagnostics"]["converged"] is False and out["diagnostics"]["steps"] == 300
    assert out["warnings"] and "max_steps" in out["warnings"][0]
    assert "warning" in cap.err


def test_session_mode_flat_field_removes_vignetting_bias(tmp_path, capsys):
    from labrig.session import open_session

    path = _session_with_psf(tmp_path / "v.h5", np.random.default_rng(6), vignetting=0.5)
    # vignetting left in is a misfit the checks see (exit 3; issue 15)
    assert main(["fit-psf", str(path), "--seed", "1", *DIPOLE_ARGS]) == 3
    raw = json.loads(capsys.readouterr().out)["fitted"][0]["params"]["mua"]
    with open_session(path) as s:
        flat_name = s.captures(kind="flat")[0].name
    assert main(["fit-psf", str(path), "--seed", "1", "--flat-capture", flat_name, *DIPOLE_ARGS]) == 0
    out = json.loads(capsys.readouterr().out)
    fl = out["fitted"][0]["params"]["mua"]
    assert fl["ci95"][0] < TRUTH[0] < fl["ci95"][1]
    assert raw["median"] > fl["ci95"][1]  # vignetting steepens the tail: mua biased high without the flat
    with open_session(path) as s:
        _, attrs = s.analysis(out["fitted"][0]["analysis"])
        assert attrs["flat_capture"] == flat_name and flat_name in attrs["sources"]
    assert main(["fit-psf", str(path), "--flat-capture", "0999_nope"]) == 1
    assert "no flat capture" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "words"), [
    (["--max-steps", "0"], "--max-steps: 0 is outside"), (["--seed", "-1"], "--seed: -1 is outside"),
    (["--nwalkers", "abc"], "'abc' is not a whole number"),
])
def test_impossible_sampler_settings_are_usage_errors(tmp_path, capsys, argv, words):
    with pytest.raises(SystemExit) as exc:
        main(["fit-psf", "--profile", str(_csv(tmp_path)), "--model", "dipole", *argv])
    assert exc.value.code == 2 and words in capsys.readouterr().err


def test_binary_and_bom_csv_files(tmp_path, capsys):
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"\xff\xfe\x00\x01")
    assert main(["fit-psf", "--profile", str(binary), "--model", "dipole"]) == 1
    assert "binary file" in capsys.readouterr().err
    latin = tmp_path / "l.csv"
    latin.write_bytes(b"r_mm,intensity,sigma\n0.1,1,\xe9\n")
    assert main(["fit-psf", "--profile", str(latin), "--model", "dipole"]) == 1
    assert "not UTF-8" in capsys.readouterr().err
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + _csv(tmp_path).read_bytes())
    assert main(["fit-psf", "--profile", str(bom), "--model", "dipole", "--max-steps", "300"]) == 0


def test_a_given_g_is_checked_for_every_samples_optics_before_any_fit():
    """A ``--g`` given for all samples keeps each kind's n: where that (g, n) has no table for one sample, the
    whole command is refused before any fit is made (before, the samples ahead of it were fitted and written,
    then the run stopped there), naming the sample and where each value came from (a reviewer's finding)."""
    from types import SimpleNamespace

    from labrig.errors import InputError
    from labrig.psf_archive import _check_kind_optics

    caps = [SimpleNamespace(sample="skin"), SimpleNamespace(sample="P1")]  # skin g 0.8 n 1.4 has a table
    info = {"P1": {"kind": "phantom"}}
    _check_kind_optics(caps[:1], info, {"g": 0.8})
    with pytest.raises(InputError) as e:
        _check_kind_optics(caps, info, {"g": 0.8})
    msg = str(e.value)
    assert "sample 'P1' (phantom)" in msg and "g 0.8 (given), n 1.41 (the phantoms' default)" in msg
    assert "no Monte Carlo table for g=0.8, n=1.41" in msg and "nothing was fitted" in msg
    _check_kind_optics(caps, info, {"g": 0.8, "n": 1.4})  # both given: one shipped table for all


def test_an_unusable_camera_calibration_is_named_not_passed_to_the_merge(tmp_path, capsys):
    """A session whose recorded camera calibration has e_per_count 0 is refused naming the calibration (the
    reader labrig.pipeline.camera_noise's check): before, fit-psf read it apart and handed the 0 to the HDR merge,
    whose error named a gain_e_per_count argument the user never gave (a reviewer's finding)."""
    from labrig.session import open_session

    path = _session_with_psf(tmp_path / "c.h5", np.random.default_rng(3))
    with open_session(path, "a") as s:
        s.set_calibration("camera", {"e_per_count": 0.0, "read_noise_e": 2.5})
    assert main(["fit-psf", str(path), "--seed", "2", *DIPOLE_ARGS]) == 1
    err = capsys.readouterr().err
    assert "camera calibration has e_per_count 0.0" in err and "Traceback" not in err
