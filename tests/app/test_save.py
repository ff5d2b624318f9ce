"""Keeping what was decided (issue 17, item 6): "save" writes the basis, region and edit under the session's
/analysis with provenance, never touching the captures, holding the writer lock only for the write (refused with
a message, nothing lost, while another process holds it); the app reopening the session offers the saved basis;
``labrig translucency SESSION.h5 --basis session`` uses it; an image input gets the basis JSON and a sidecar with
the reproducing command."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)
BASIS = {"melanin": [0.43, 0.35, 0.83], "hemoglobin": [0.29, 0.70, 0.65]}
EDIT = {"scale": 1.5, "hemoglobin": 1.0, "max_gain": 3.0}


def _captures(path):
    from labrig.session import open_session

    with open_session(path, "r") as s:
        return [(c.name, c.checksum, c.frames.copy()) for c in s.captures(superseded=True)]


def _open_app(path):
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState

    st = AppState(str(path), source_psf=SKIN1, log=lambda *a: None)
    return AppServer(st, out_dir=str(path.parent))


def test_save_into_the_session_with_provenance_and_captures_untouched(skin_session, serve):
    from labrig import __version__
    from labrig.session import open_session

    before = _captures(skin_session)
    app = _open_app(skin_session)
    assert app.saved is None and app.get_info()["saved"] is None and app.get_info()["input_kind"] == "session"
    with serve(app) as c:
        # browsing holds no lock: another process (here: another open) can take the session for writing
        with open_session(skin_session, "a"):
            pass
        code, data = c.post("/api/save", {"basis": BASIS, "edit": EDIT})
        assert code == 200, data
        out = json.loads(data)
        assert out["saved_to"] == "session" and out["analysis"] == "/analysis/app/skin"
        assert out["basis_source"] == "manual"
        # the ICA run's own vectors are recorded as ICA, with that run's region
        run = app.state.runs[-1]
        code, data = c.post("/api/save", {"basis": {"melanin": run.melanin, "hemoglobin": run.hemoglobin},
                                          "edit": EDIT})
        assert code == 200, data
        ica = json.loads(data)
        assert ica["basis_source"] == "ica" and ica["region"] == (None if run.region is None else list(run.region))
        code, data = c.post("/api/save", {"basis": BASIS, "edit": EDIT})  # back to the manual one
        assert code == 200
    after = _captures(skin_session)
    assert [(n, k) for n, k, _f in after] == [(n, k) for n, k, _f in before]
    for (_n, _k, f0), (_n1, _k1, f1) in zip(before, after, strict=True):
        np.testing.assert_array_equal(f0, f1)
    with open_session(skin_session, "r") as s:
        assert s.verify() == []
        arrays, attrs = s.analysis("app/skin")
        np.testing.assert_allclose(arrays["melanin"], np.array(BASIS["melanin"]) / np.linalg.norm(BASIS["melanin"]),
                                   rtol=1e-15)
        np.testing.assert_allclose(arrays["hemoglobin"], np.array(BASIS["hemoglobin"]) /
                                   np.linalg.norm(BASIS["hemoglobin"]), rtol=1e-15)
        assert attrs["basis_source"] == "manual" and attrs["labrig_version"] == __version__
        assert attrs["edit.scale"] == 1.5 and attrs["edit.hemoglobin"] == 1.0 and attrs["edit.max_gain"] == 3.0
        assert attrs["saved"].endswith("+00:00") and attrs["written_by"] == "labrig app"
        runs = json.loads(attrs["ica_runs"])
        assert len(runs) == len(app.state.runs) and runs[0]["score_deg"] == app.state.runs[0].score_deg
        if app.state.runs[-1].region is not None:
            assert list(arrays["region"]) == list(app.state.runs[-1].region)
        assert set(attrs["sources"]) == {c.name for c in s.captures()}  # the pair and the white reference
        # the three saves are the history below the latest (issue 17, item 6: saves append), nothing else
        assert sorted(a for a in s.analyses() if a.startswith("app/")) == [
            "app/skin", "app/skin/save-001", "app/skin/save-002", "app/skin/save-003"]
        assert attrs["save"] == 3 and attrs["latest_save"] == "app/skin/save-003"


def test_save_while_another_process_holds_the_lock_is_refused_and_nothing_is_lost(skin_session, serve):
    from labrig.session import open_session

    app = _open_app(skin_session)
    with serve(app) as c:
        holder = open_session(skin_session, "a")  # a second open file: flock refuses it as it does another process
        try:
            code, data, ctype = c.request("POST", "/api/save", json.dumps({"basis": BASIS, "edit": EDIT}).encode())
            assert code == 409 and ctype == "application/json"
            msg = json.loads(data)["error"]
            assert "open for writing in another process" in msg and "nothing was saved" in msg
            assert "Traceback" not in msg
            assert holder.analysis("app/skin") is None
        finally:
            holder.close()
        assert app.saved is None
        code, data = c.post("/api/save", {"basis": BASIS, "edit": EDIT})  # the same request, once it is free
        assert code == 200, data
    with open_session(skin_session, "r") as s:
        assert s.analysis("app/skin") is not None


def test_reopening_offers_the_saved_basis_and_translucency_uses_it(skin_session, tmp_path, capsys):
    from labrig.ui.cli import main

    app = _open_app(skin_session)
    saved = app.post_save({"basis": BASIS, "edit": EDIT})
    again = _open_app(skin_session)  # the app opened on the session again
    info = again.get_info()
    assert info["saved"]["basis"] == saved["basis"] and info["saved"]["edit"]["scale"] == 1.5
    assert info["saved"]["basis_source"] == "manual" and info["saved"]["analysis"] == "/analysis/app/skin"
    # the app's export with the saved basis and labrig translucency --basis session: the same image
    out = again.post_export({"basis": info["saved"]["basis"], "edit": EDIT, "name": "app.tif"})
    cli = tmp_path / "cli.tif"
    capsys.readouterr()
    assert main(["translucency", str(skin_session), "-o", str(cli), "--basis", "session", "--source-psf", SKIN1,
                 "--scale", "1.5", "--hemoglobin", "1.0", "--max-gain", "3.0"]) == 0
    assert "saved by labrig app" in capsys.readouterr().out
    a = cv2.imread(out["output"], cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(cli), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(a, b)


def test_basis_session_errors_are_clear(skin_session, tmp_path, capsys):
    from labrig.imageio import write_image
    from labrig.ui.cli import main

    assert main(["translucency", str(skin_session), "-o", str(tmp_path / "x.tif"), "--basis", "session",
                 "--source-psf", SKIN1, "--scale", "2"]) == 1
    err = capsys.readouterr().err
    assert "no basis saved by labrig app" in err and "--basis ica|default|FILE" in err and "Traceback" not in err
    img = tmp_path / "i.png"
    write_image(str(img), np.full((16, 16, 3), 0.5), encoding="srgb8")
    assert main(["translucency", str(img), "-o", str(tmp_path / "y.png"), "--basis", "session", "--scale", "2",
                 "--pixel-mm", "0.1"]) == 1
    err = capsys.readouterr().err
    assert "is not a SESSION.h5" in err and "Traceback" not in err


def test_image_save_writes_the_basis_and_a_sidecar_and_reopening_finds_it(app):
    from labrig.ui.app.server import AppServer
    from labrig.ui.commands.translucency import _read_basis

    code, data = app.client.post("/api/save", {"basis": BASIS, "edit": {"scale": 2.0, "shading": -1.0}})
    assert code == 200, data
    out = json.loads(data)
    assert out["saved_to"] == "files" and out["basis_source"] == "manual"
    bm, _bh = _read_basis(out["basis_file"])
    np.testing.assert_allclose(bm, np.array(BASIS["melanin"]) / np.linalg.norm(BASIS["melanin"]), rtol=1e-15)
    with open(out["sidecar"], encoding="utf-8") as fh:
        side = json.load(fh)
    cmd = side["command"]
    assert cmd[:3] == ["labrig", "translucency", app.path] and cmd[cmd.index("--basis") + 1] == out["basis_file"]
    assert cmd[cmd.index("--scale") + 1] == "2.0" and cmd[cmd.index("--shading") + 1] == "-1.0"
    if side["region"] is not None:
        assert cmd[cmd.index("--region") + 1] == ",".join(map(str, side["region"]))
    assert side["labrig_version"] and side["saved"] and side["edit"]["shading"] == -1.0
    again = AppServer(app.state, out_dir=str(app.out))
    assert again.get_info()["saved"]["basis"] == out["basis"]


@pytest.mark.parametrize("body,needle", [({"basis": {"melanin": [1, 2], "hemoglobin": [1, 1, 1]}}, "three numbers"),
                                         ({"basis": BASIS, "edit": {"scale": -1}}, "edit.scale")])
def test_bad_save_requests_get_400(app, body, needle):
    code, data = app.client.post("/api/save", body)
    assert code == 400 and needle in json.loads(data)["error"]
