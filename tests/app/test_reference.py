"""The app's third handle (issue 17, item 7): the hemoglobin direction measured by pressure blanching, on a session
of the ``hemoglobin-reference`` protocol recorded on the simulated rig; and the saved ICA history shown on reopen.

The handle's numbers are ``labrig hemoglobin-reference``'s (``measure``, called here independently of the app); a
session without blanching captures and an image give no handle and say why; a basis JSON with the record, given with
``--hemoglobin-reference`` or posted by the page's "open reference..." control, gives the same handle."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

SAMPLE = "S001-forearm"  # the protocol's skin site (protocols/shipped/hemoglobin-reference.toml)
SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)


def _angle(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(min(1.0, float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))))))


@pytest.fixture(scope="module")
def blanching(tmp_path_factory):
    """A hemoglobin-reference session on the simulated rig, ``measure``'s record of it, and the basis JSON
    ``labrig hemoglobin-reference -o`` writes from that record."""
    from labrig.ui.cli import main
    from labrig.ui.commands.hemoglobin_ref import basis_file, measure

    folder = tmp_path_factory.mktemp("blanching")
    path = folder / "s.h5"
    assert main(["run", "hemoglobin-reference", "--rig", "sim", "-o", str(path), "--no-progress"]) == 0
    got = measure(str(path))
    basis = folder / "basis.json"
    basis.write_text(json.dumps(basis_file(got["melanin"], got["record"]), indent=1), encoding="utf-8")
    return SimpleNamespace(path=path, record=got["record"], basis=basis, folder=folder)


@pytest.fixture(scope="module")
def opened(blanching):
    """The app opened on that session's skin site (measured at open)."""
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState

    st = AppState(str(blanching.path), sample=SAMPLE, log=lambda *a: None)
    return AppServer(st, out_dir=str(blanching.folder))


def test_the_opened_session_is_measured_and_the_handle_is_measures(opened, blanching, serve):
    rec = blanching.record
    with serve(opened) as c:
        code, info = c.get_json("/api/info")
        assert code == 200
        ref = info["reference"]
        assert ref["source"] == "session" and ref["reason"] is None
        assert ref["record"] == json.loads(json.dumps(rec))  # every number is measure()'s
        assert ref["record"]["handle"] == rec["handle"] and ref["record"]["plane_sigma_deg"] == rec["plane_sigma_deg"]
        assert rec["angle_to_truth_deg"] < 2.0  # the target on the simulated face
        # the handle is the vector's projection (the app's convention)
        from labrig.ui.app.state import plane_from_vector

        np.testing.assert_allclose(plane_from_vector(rec["hemoglobin"]), rec["handle"], atol=1e-12)
        # its angles to the user's, the ICA and the default b_H, beside the others
        user = {"melanin": info["default"]["melanin"], "hemoglobin": [0.3, 0.66, 0.69]}
        code, data = c.post("/api/check", {"basis": user})
        assert code == 200
        angles = json.loads(data)["reference"]
        assert angles["to_user_deg"] == pytest.approx(_angle(user["hemoglobin"], rec["hemoglobin"]), abs=1e-9)
        assert angles["to_default_deg"] == pytest.approx(rec["angle_to_default_deg"], abs=1e-9)
        ica = opened.state.runs[-1].hemoglobin
        assert angles["to_ica_deg"] == pytest.approx(_angle(ica, rec["hemoglobin"]), abs=1e-9)
        # "use as b_H": the reference as the user's b_H is 0 degrees from it
        code, data = c.post("/api/check", {"basis": {**user, "hemoglobin": ref["record"]["hemoglobin"]}})
        assert json.loads(data)["reference"]["to_user_deg"] == pytest.approx(0.0, abs=1e-6)


def test_a_session_without_blanching_gives_no_handle_and_says_why(skin_session):
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState

    st = AppState(str(skin_session), source_psf=SKIN1, log=lambda *a: None)
    server = AppServer(st, out_dir=str(skin_session.parent))
    ref = server.get_info()["reference"]
    assert ref["record"] is None and "no blanched capture" in ref["reason"]
    assert "reference" not in server.post_check({"basis": {"melanin": [0.41, 0.36, 0.84],
                                                           "hemoglobin": [0.30, 0.68, 0.67]}})


def test_a_failing_measurement_fails_soft(skin_session, monkeypatch):
    from labrig.ui.app import reference

    def boom(path):
        raise ValueError("a broken measurement")

    monkeypatch.setattr(reference, "_measure", boom)
    monkeypatch.setattr(reference, "_CACHE", {})
    ref = reference.at_open(str(skin_session), None)
    assert ref.record is None and "ValueError: a broken measurement" in str(ref.reason)


def test_an_image_has_no_handle_until_a_reference_is_opened(app, blanching, serve, tmp_path):
    from labrig.ui.app.server import AppServer

    server = AppServer(app.state, out_dir=str(tmp_path))
    ref = server.get_info()["reference"]
    assert ref["record"] is None and "image" in ref["reason"] and "--hemoglobin-reference" in ref["reason"]
    basis = json.loads(blanching.basis.read_text(encoding="utf-8"))
    with serve(server) as c:
        code, data = c.post("/api/reference", {"file": basis, "name": "basis.json"})
        assert code == 200, data
        got = json.loads(data)
        assert got["source"] == "upload" and got["file"] == "basis.json"
        assert got["record"] == json.loads(json.dumps(blanching.record))
        code, info = c.get_json("/api/info")
        assert info["reference"]["record"]["handle"] == blanching.record["handle"]
        # refused, with the field named; the reference stays
        rec = basis["hemoglobin_reference"]
        for body, needle in [
            ({"name": "x.json"}, '"file"'),
            ({"file": {"melanin": [1, 1, 1], "hemoglobin": [1, 2, 3]}, "name": "plain.json"}, "holds no"),
            ({"file": [1, 2], "name": "list.json"}, "holds no"),
            ({"file": {"hemoglobin_reference": {**rec, "handle": [0.9, 0.9]}}}, "outside the unit circle"),
            ({"file": {"hemoglobin_reference": {**rec, "handle": ["a", 0]}}}, "hemoglobin_reference.handle"),
            ({"file": {"hemoglobin_reference": {**rec, "plane_sigma_deg": -1}}}, "plane_sigma_deg"),
            ({"file": {"hemoglobin_reference": {**rec, "hemoglobin": [0.3, 0.3, 0.9]}}}, "not the record's handle"),
            ({"file": {"hemoglobin_reference": {**rec, "warnings": "none"}}}, "warnings"),
        ]:
            code, data = c.post("/api/reference", body)
            msg = json.loads(data)["error"]
            assert code == 400 and needle in msg and "Traceback" not in msg, (body, msg)
        assert c.get_json("/api/info")[1]["reference"]["record"]["handle"] == blanching.record["handle"]


def test_the_command_option_takes_a_basis_json_or_a_session(app, blanching, tmp_path, capsys):
    from labrig.errors import ConfigError
    from labrig.ui.app.reference import from_file
    from labrig.ui.app.server import AppServer
    from labrig.ui.cli import main

    for given in (blanching.basis, blanching.path):
        server = AppServer(app.state, out_dir=str(tmp_path), hemoglobin_reference=str(given))
        ref = server.get_info()["reference"]
        assert ref["source"] == "file" and ref["file"] == str(given)
        assert ref["record"] == json.loads(json.dumps(blanching.record))
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"melanin": [0.4, 0.36, 0.84], "hemoglobin": [0.3, 0.68, 0.67]}), encoding="utf-8")
    with pytest.raises(ConfigError, match="--hemoglobin-reference.*holds no"):
        from_file(str(plain))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json", encoding="utf-8")
    with pytest.raises(ConfigError, match="cannot read .* as JSON"):
        from_file(str(bad))
    assert main(["app", str(app.path), "--no-browser", "--hemoglobin-reference", str(tmp_path / "nope.json")]) == 1
    err = capsys.readouterr().err
    assert "no such file" in err and "--hemoglobin-reference" in err and "Traceback" not in err


def test_reopening_shows_the_saved_ica_history_and_a_later_save_keeps_it(skin_session):
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState

    def opened():
        st = AppState(str(skin_session), source_psf=SKIN1, log=lambda *a: None)
        return AppServer(st, out_dir=str(skin_session.parent))

    first = opened()
    auto = list(first.state.runs[0].region)  # the automatic run's (the whole skin's box)
    run = first.post_region({"region": [8, 56, 8, 72]})["run"]
    basis = {"melanin": [0.41, 0.36, 0.84], "hemoglobin": [0.30, 0.68, 0.67]}
    saved = first.post_save({"basis": basis, "edit": {"scale": 1.5}})
    assert [r["region"] for r in saved["ica_runs"]] == [auto, [8, 56, 8, 72]]
    again = opened()
    info = again.get_info()
    # the automatic run is run again on opening (the same run: not repeated); the drawn region's is shown as saved
    assert [r["region"] for r in info["saved_runs"]] == [[8, 56, 8, 72]]
    assert info["saved_runs"][0]["time"] == run["time"] and len(info["runs"]) == 1
    assert run["melanin"] is not None  # the region gave an estimate; its vectors on the handles count as that run's
    rec = again.post_save({"basis": {"melanin": run["melanin"], "hemoglobin": run["hemoglobin"]},
                           "edit": {"scale": 1.5}})
    assert rec["basis_source"] == "ica" and rec["region"] == [8, 56, 8, 72]
    rec = again.post_save({"basis": basis, "edit": {"scale": 1.5}})
    assert [r["region"] for r in rec["ica_runs"]] == [[8, 56, 8, 72], auto]  # kept, then this opening's
    third = opened()
    assert [r["region"] for r in third.get_info()["saved_runs"]] == [[8, 56, 8, 72]]
