"""labrig.psf_archive: one path for a fit, one reader of a sample's fitted PSF."""

from __future__ import annotations

import json

import numpy as np
import pytest

from labrig.analysis import translucency as T
from labrig.errors import ArchiveError
from labrig.psf_archive import fit_path, fitted_spec, fitted_specs
from labrig.session import create_session, open_session

PF = {"exposure_s": [0.1], "gain": [1.0], "timestamp": [0.0], "black_level": [0.0], "white_level": [4095.0]}


def _session(path, per_line: bool, settings=None):
    s = create_session(path, protocol="t", protocol_text="", operator="t", rig_toml="", steps=["psf"])
    s.add_sample("P050", "phantom")
    s.begin_step("psf")
    mua, musp = (0.03, 0.17, 0.48), (0.74, 0.88, 1.01)
    caps = {}
    for ch in ("RGB" if per_line else "R"):
        caps[ch] = s.add_capture("psf", np.zeros((1, 8, 8), np.uint16), PF, sample="P050", step="psf",
                                 attrs={"bayer": "RGGB", "pixel_mm": 0.05, "channels": [ch] if per_line else
                                        ["R", "G", "B"]})
    s.finish_step("psf")
    for k, ch in enumerate("RGB"):
        cap = caps[ch] if per_line else caps["R"]
        st = settings or {"n": 1.4, "beam_waist_mm": 0.05}
        s.write_analysis(fit_path(cap, ch, "dipole"), {"r_mm": np.arange(3.0)},
                         {"model": "dipole", "param_names": ["mua", "musp", "amplitude"],  # as fit_psf reports
                          "settings_json": json.dumps(st), "mua_median": mua[k], "musp_median": musp[k],
                          "amplitude_median": 3.0}, sources=[cap], fingerprint=f"f{ch}")
    s.close()


@pytest.mark.parametrize("per_line", [False, True])
def test_fitted_spec_reads_one_capture_or_one_per_line(tmp_path, per_line):
    path = tmp_path / "s.h5"
    _session(path, per_line)
    with open_session(path) as s:
        spec, model, caps = fitted_spec(s, "P050")
        assert spec == T.parse_psf_spec("dipole:n=1.4:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01")  # beam dropped
        assert model == "dipole" and len(caps) == (3 if per_line else 1)
        assert fitted_specs(s) == {"P050": spec}
        with pytest.raises(ArchiveError, match="no PSF capture"):
            fitted_spec(s, "nobody")
        with pytest.raises(ArchiveError, match="no 'sog' fit"):
            fitted_spec(s, "P050", "sog")


def test_channels_fitted_with_other_settings_are_refused(tmp_path):
    path = tmp_path / "s.h5"
    _session(path, True, settings={"n": 1.4})
    with open_session(path, "a") as s:  # refit channel B with another refractive index
        cap = s.captures(kind="psf")[2].name
        s.write_analysis(fit_path(cap, "B", "dipole"), {"r_mm": np.arange(3.0)},
                         {"model": "dipole", "param_names": ["mua", "musp"], "settings_json": '{"n": 1.3}',
                          "mua_median": 0.5, "musp_median": 1.0}, sources=[cap], fingerprint="fB2")
    with open_session(path) as s:
        with pytest.raises(ArchiveError, match="differ in settings"):
            fitted_spec(s, "P050")


def test_fitted_spec_without_a_model_reads_the_session_default_mc_before_the_dipole(tmp_path):
    """``labrig fit-psf SESSION.h5`` fits mc by default (issue 15): where a sample holds both models' fits,
    model None reads the mc one (it read the dipole before); a sample with the dipole alone still reads it."""
    path = tmp_path / "s.h5"
    _session(path, True)
    with open_session(path) as s:
        assert fitted_spec(s, "P050")[1] == "dipole"  # the dipole alone
    mc = (0.02, 0.15, 0.40), (0.70, 0.85, 0.95)
    with open_session(path, "a") as s:
        for k, cap in enumerate(c.name for c in s.captures(kind="psf")):
            ch = "RGB"[k]
            s.write_analysis(fit_path(cap, ch, "mc"), {"r_mm": np.arange(3.0)},
                             {"model": "mc", "param_names": ["mua", "musp", "amplitude"],
                              "settings_json": json.dumps({"g": 0.6, "n": 1.41, "beam_waist_mm": 0.05}),
                              "mua_median": mc[0][k], "musp_median": mc[1][k], "amplitude_median": 3.0},
                             sources=[cap], fingerprint=f"m{ch}")
    with open_session(path) as s:
        spec, model, caps = fitted_spec(s, "P050")
        assert model == "mc" and len(caps) == 3
        assert spec.theta == tuple(zip(*mc, strict=True)) and dict(spec.settings) == {"g": 0.6, "n": 1.41}
        assert fitted_spec(s, "P050", "dipole")[1] == "dipole"  # a model named is still read
        assert fitted_specs(s) == {"P050": spec}  # every sample's, by the same preference
        assert fitted_specs(s, model="dipole")["P050"].model == "dipole"
