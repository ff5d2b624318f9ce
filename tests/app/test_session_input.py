"""The app on a session's PP/PS pair: loaded as ``labrig translucency`` loads it (white 1, specular added back),
and the export equal to the CLI's output."""

from __future__ import annotations

import json

import cv2
import numpy as np
from scipy import ndimage

from labrig.analysis.translucency import B_DEFAULT

P = 0.05  # mm per pixel after 2x2 binning
SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)


def _skin(shape, rng):
    """Diffuse skin of the density model (default basis) with smooth textured maps, relative to white."""
    def tex(s):
        return ndimage.gaussian_filter(rng.standard_normal(shape), s) * s
    c = np.stack([0.5 + 0.15 * tex(3), 0.4 + 0.10 * tex(3), 0.2 + 0.10 * tex(5)], axis=-1)
    return np.exp(-(c @ B_DEFAULT.T))


def _session(path, diffuse, specular, white_rgb, eps=0.002):
    """One white reference and one PP/PS pair (RGGB raw), as tests/translucency/test_cli.py builds them."""
    from labrig.analysis.bayer import expand
    from labrig.session import create_session

    black, t = 100.0, 0.01

    def raw(rate_rgb):
        return np.rint(black + expand(rate_rgb, "RGGB") * t).astype(np.uint16)

    def analyzer(d, s, theta_deg):  # I = D/2 + S[(1 - eps) cos^2 + eps] (labrig's convention)
        c2 = np.cos(np.radians(theta_deg)) ** 2
        return d / 2 + s * ((1 - eps) * c2 + eps)

    s = create_session(path, protocol="test", protocol_text="", operator="t", rig_toml="", steps=["w", "p"])
    s.add_sample("white", "reference")
    s.add_sample("skin", "subject")

    def pf(n):
        return {"exposure_s": [t] * n, "gain": [1.0] * n, "black_level": [black] * n,
                "white_level": [65535.0] * n, "timestamp": [0.0] * n, "polarizer_deg": [0.0] * n}

    s.begin_step("w")
    wd = np.broadcast_to(white_rgb, diffuse.shape)
    s.add_capture("white", np.stack([raw(analyzer(wd, 0 * wd, 0)), raw(analyzer(wd, 0 * wd, 90))]), pf(2),
                  sample="white", step="w", attrs={"bayer": "RGGB", "pixel_mm": P / 2,
                                                   "analyzer": ["parallel", "crossed"]})
    s.finish_step("w")
    s.begin_step("p")
    s.add_capture("pair", np.stack([raw(analyzer(diffuse, specular, 0)), raw(analyzer(diffuse, specular, 90))]),
                  pf(2), sample="skin", step="p", attrs={"bayer": "RGGB", "pixel_mm": P / 2})
    s.finish_step("p")
    s.set_calibration("polarizer", {"extinction": eps})
    s.close()


def test_session_export_equals_the_cli(tmp_path):
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState
    from labrig.ui.cli import main

    dif = _skin((64, 80), np.random.default_rng(5))
    white = np.array([4.0e6, 3.5e6, 3.0e6])
    spec = np.zeros_like(dif)
    spec[10:20, 10:30] = 0.2
    path = tmp_path / "s.h5"
    _session(path, dif * white, spec * white, white)
    st = AppState(str(path), source_psf=SKIN1, log=lambda *a: None)
    assert st.encoding == "linear16" and st.pixel_mm == P
    np.testing.assert_array_equal(st.prep.skin.white, np.ones(3))  # a session's diffuse is relative to white
    assert st.specular is not None
    app = AppServer(st, out_dir=str(tmp_path))
    basis = {"melanin": [0.43, 0.35, 0.83], "hemoglobin": [0.29, 0.70, 0.65]}
    out = app.post_export({"basis": basis, "edit": {"scale": 1.5}, "name": "app.tif"})
    cli = tmp_path / "cli.tif"
    cmd = list(out["command"][2:])
    cmd[cmd.index("-o") + 1] = str(cli)
    assert main(["translucency", *cmd]) == 0
    a = cv2.imread(out["output"], cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(cli), cv2.IMREAD_UNCHANGED)
    assert a.dtype == np.uint16 and a.shape == (64, 80, 3)
    np.testing.assert_array_equal(a, b)
    from labrig.ui.app.state import EditSettings

    edited = st.export_array(np.array(basis["melanin"]), np.array(basis["hemoglobin"]), EditSettings(scale=1.5))
    unedited = st.prep.rgb + st.specular.reshape(st.prep.rgb.shape)
    assert np.abs(edited - unedited).max() > 1e-3  # the edit did something
    with open(out["sidecar"], encoding="utf-8") as fh:
        assert json.load(fh)["input"] == str(path)
