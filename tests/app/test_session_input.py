"""The app on a session's PP/PS pair: loaded as ``labrig translucency`` loads it (white 1, specular added back),
and the export equal to the CLI's output."""

from __future__ import annotations

import json

import cv2
import numpy as np

P = 0.05  # mm per pixel after 2x2 binning (tests/app/conftest.py's session)
SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)


def test_session_export_equals_the_cli(tmp_path, skin_session):
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState
    from labrig.ui.cli import main

    path = skin_session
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
