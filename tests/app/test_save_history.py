"""Save keeps what was decided, and every decision (issue 17, item 6): saves append to a numbered history under
the session's /analysis/app/<sample> (the group itself the latest, naming its entry), carry a painted region's mask
and the hemoglobin reference record (the third handle), and ``labrig translucency --basis session`` reads the
latest or, through ``session_basis(..., save=N)``, an earlier one; an image's sidecar history keeps one file set per
save, each with the command that reproduces it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)
B1 = {"melanin": [0.43, 0.35, 0.83], "hemoglobin": [0.29, 0.70, 0.65]}
B2 = {"melanin": [0.41, 0.36, 0.84], "hemoglobin": [0.30, 0.68, 0.67]}
BRUSH = {"radius": 9, "strokes": [[[12.0, 10.0], [40.0, 30.0], [50.0, 70.0]]]}


def _open_app(path, out_dir=None):
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState

    st = AppState(str(path), source_psf=SKIN1, log=lambda *a: None)
    return AppServer(st, out_dir=str(out_dir or path.parent))


def _reference_record(v):
    from labrig.ui.app.state import plane_from_vector

    p1, p2 = plane_from_vector(v)
    return {"hemoglobin": [float(x) for x in np.asarray(v) / np.linalg.norm(v)], "handle": [p1, p2],
            "plane_angle_deg": math.degrees(math.atan2(p2, p1)), "plane_sigma_deg": 1.0, "sigma_deg": 0.7,
            "snr": 12.0, "warnings": []}


def test_session_saves_append_and_the_latest_is_marked(skin_session):
    from labrig.session import open_session
    from labrig.ui.app.saving import read_session, session_basis

    app = _open_app(skin_session)
    first = app.post_save({"basis": B1, "edit": {"scale": 1.5}})
    second = app.post_save({"basis": B2, "edit": {"scale": 2.5, "shading": -1.0}})
    assert (first["save"], second["save"]) == (1, 2)
    assert second["history"] == ["/analysis/app/skin/save-001", "/analysis/app/skin/save-002"]
    assert [h["save"] for h in second["saves"]] == [1, 2]
    with open_session(skin_session, "r") as s:
        assert sorted(a for a in s.analyses() if a.startswith("app/")) == ["app/skin", "app/skin/save-001",
                                                                           "app/skin/save-002"]
        a1, t1 = s.analysis("app/skin/save-001")
        al, tl = s.analysis("app/skin")
        assert t1["save"] == 1 and t1["edit.scale"] == 1.5
        assert tl["save"] == 2 and tl["latest_save"] == "app/skin/save-002" and tl["edit.shading"] == -1.0
        np.testing.assert_allclose(a1["melanin"], np.array(B1["melanin"]) / np.linalg.norm(B1["melanin"]), rtol=1e-15)
    latest = read_session(str(skin_session))
    assert latest["save"] == 2 and latest["latest"] and [h["save"] for h in latest["saves"]] == [1, 2]
    bm, _bh, rec = session_basis(str(skin_session))  # what --basis session reads: the latest
    np.testing.assert_allclose(bm, np.array(B2["melanin"]) / np.linalg.norm(B2["melanin"]), rtol=1e-15)
    bm1, _bh1, rec1 = session_basis(str(skin_session), save=1)  # an earlier one
    np.testing.assert_allclose(bm1, np.array(B1["melanin"]) / np.linalg.norm(B1["melanin"]), rtol=1e-15)
    assert rec1["save"] == 1 and not rec1["latest"] and rec1["edit"]["scale"] == 1.5
    from labrig.errors import ConfigError

    with pytest.raises(ConfigError, match=r"no save 7 .*saves: 1, 2"):
        session_basis(str(skin_session), save=7)
    with pytest.raises(ConfigError, match="whole number"):
        session_basis(str(skin_session), save=0)
    # reopened: the history is offered with the latest
    again = _open_app(skin_session)
    assert [h["save"] for h in again.get_info()["saved"]["saves"]] == [1, 2]


def test_a_save_from_before_the_history_is_kept_as_the_first_entry(skin_session):
    from labrig.session import open_session

    with open_session(skin_session, "a") as s:  # as the app saved before there was a history
        names = [c.name for c in s.captures()]
        s.write_analysis("app/skin", {"melanin": np.array(B1["melanin"]) / np.linalg.norm(B1["melanin"]),
                                      "hemoglobin": np.array(B1["hemoglobin"]) / np.linalg.norm(B1["hemoglobin"])},
                         {"basis_source": "manual", "edit": {"scale": 1.2}, "saved": "2026-12-01T10:00:00+00:00",
                          "written_by": "labrig app"}, sources=names, fingerprint="old")
    app = _open_app(skin_session)
    assert app.saved["save"] == 1 and app.saved["edit"]["scale"] == 1.2
    rec = app.post_save({"basis": B2, "edit": {"scale": 2.0}})
    assert rec["save"] == 2
    with open_session(skin_session, "r") as s:
        _a, t1 = s.analysis("app/skin/save-001")
        assert t1["saved"] == "2026-12-01T10:00:00+00:00" and t1["edit.scale"] == 1.2 and t1["save"] == 1
        assert s.analysis("app/skin")[1]["save"] == 2


def test_a_painted_region_and_the_reference_are_kept_and_come_back(skin_session):
    from labrig.session import open_session
    from labrig.ui.app.reference import from_json

    app = _open_app(skin_session)
    run = app.post_region({"brush": BRUSH})["run"]
    idx = len(app.all_runs()) - 1
    v = np.array([0.2056, 0.6700, 0.7133])
    app.reference = from_json({"hemoglobin_reference": _reference_record(v)}, "ref.json")
    # b_M by hand, b_H the measured direction ("use as b_H"), the painted run selected in the page
    basis = {"melanin": B1["melanin"], "hemoglobin": list(v)}
    rec = app.post_save({"basis": basis, "edit": {"scale": 1.5}, "run": idx})
    assert rec["basis_source"] == "reference" and rec["hemoglobin_source"] == "reference"
    assert rec["melanin_source"] == "manual"
    assert rec["region_kind"] == "brush" and rec["brush"] == run["brush"] and rec["region"] == run["region"]
    assert rec["hemoglobin_reference"]["record"]["snr"] == 12.0 and rec["hemoglobin_reference"]["file"] == "ref.json"
    st = app.state
    with open_session(skin_session, "r") as s:
        arrays, attrs = s.analysis("app/skin")
        np.testing.assert_array_equal(arrays["region_mask"], st.runs[-1].mask((st.h, st.w)))
        assert json.loads(attrs["hemoglobin_reference"])["record"]["hemoglobin"] == pytest.approx(
            list(v / np.linalg.norm(v)), abs=1e-15)
        assert attrs["region_kind"] == "brush" and json.loads(attrs["brush"]) == run["brush"]
    # reopened on the session (no blanching captures there): the third handle comes back from the save
    again = _open_app(skin_session)
    info = again.get_info()
    assert info["reference"]["source"] == "saved" and info["reference"]["record"]["snr"] == 12.0
    assert info["saved"]["region_kind"] == "brush" and info["saved"]["hemoglobin_source"] == "reference"
    assert [r["kind"] for r in info["saved_runs"]] == ["brush"]  # the painted run, listed from the save


def test_selected_run_is_the_region_a_hand_made_basis_is_saved_with(skin_session):
    app = _open_app(skin_session)
    app.post_region({"region": [8, 56, 8, 72]})
    app.post_region({"region": [10, 40, 20, 60]})
    # the page went back one region in its history (index 1: the first drawn) and adjusted by hand from there
    rec = app.post_save({"basis": B1, "edit": {"scale": 1.5}, "run": 1})
    assert rec["basis_source"] == "manual" and rec["region"] == [8, 56, 8, 72]
    rec = app.post_save({"basis": B1, "edit": {"scale": 1.5}})  # none selected: the latest run's, as before
    assert rec["region"] == [10, 40, 20, 60]
    from labrig.ui.app.server import BadRequest

    with pytest.raises(BadRequest, match="index of an ICA run"):
        app.post_save({"basis": B1, "edit": {"scale": 1.5}, "run": 9})


def test_image_saves_append_each_with_its_own_files_and_command(own_runs, tmp_path):
    app = own_runs
    from labrig.argtypes import parse_region
    from labrig.ui.app.server import AppServer
    from labrig.ui.commands.translucency import _read_basis

    server = AppServer(app.state, out_dir=str(tmp_path))
    r1 = server.post_save({"basis": B1, "edit": {"scale": 2.0}})
    run = server.post_region({"brush": {"radius": 10, "strokes": [[[90.0, 190.0], [150.0, 250.0]]]}})["run"]
    r2 = server.post_save({"basis": B2, "edit": {"scale": 1.5}, "run": len(server.all_runs()) - 1})
    hist = tmp_path / "astronaut.app-history"
    assert (r1["save"], r2["save"]) == (1, 2)
    assert sorted(p.name for p in hist.iterdir()) == ["001.basis.json", "001.json", "002.basis.json", "002.json",
                                                      "002.region.png"]
    with open(tmp_path / "astronaut.app.json", encoding="utf-8") as fh:
        latest = json.load(fh)
    assert latest["save"] == 2 and latest["history"] == [str(hist / "001.json"), str(hist / "002.json")]
    for n, b in ((1, B1), (2, B2)):
        with open(hist / f"{n:03d}.json", encoding="utf-8") as fh:
            side = json.load(fh)
        cmd = side["command"]
        assert cmd[cmd.index("--basis") + 1] == str(hist / f"{n:03d}.basis.json")
        bm, _bh = _read_basis(cmd[cmd.index("--basis") + 1])
        np.testing.assert_allclose(bm, np.array(b["melanin"]) / np.linalg.norm(b["melanin"]), rtol=1e-15)
    cmd = latest["command"]
    assert cmd[cmd.index("--region") + 1] == str(tmp_path / "astronaut.app.region.png")
    st = app.state
    got = parse_region(cmd[cmd.index("--region") + 1], (st.h, st.w))
    assert list(got) == run["region"]
    np.testing.assert_array_equal(got.mask, st.runs[-1].mask((st.h, st.w)))
    again = AppServer(app.state, out_dir=str(tmp_path))
    saved = again.get_info()["saved"]
    assert saved["save"] == 2 and [h["save"] for h in saved["saves"]] == [1, 2]
    assert saved["saves"][0]["edit"]["scale"] == 2.0
    # a third save with a rectangle's run selected: the latest has no mask file any more; the history keeps 002's
    rect = server.post_region({"region": [70, 180, 175, 270]})
    r3 = server.post_save({"basis": B1, "edit": {"scale": 2.0}, "run": rect["index"]})
    assert r3["save"] == 3 and r3["region_kind"] == "rect" and r3["region"] == [70, 180, 175, 270]
    assert not (tmp_path / "astronaut.app.region.png").exists() and (hist / "002.region.png").is_file()
    cmd = r3["command"]
    assert cmd[cmd.index("--region") + 1] == "70,180,175,270"


def test_an_image_sidecar_from_before_the_history_is_kept_as_the_first_save(own_runs, tmp_path):
    from labrig.ui.app.server import AppServer

    app = own_runs
    server = AppServer(app.state, out_dir=str(tmp_path))
    old_basis = {"melanin": [0.4143, 0.357, 0.8372], "hemoglobin": [0.2988, 0.6838, 0.6657]}
    (tmp_path / "astronaut.app.basis.json").write_text(json.dumps(old_basis), encoding="utf-8")
    old = {"basis": old_basis, "basis_source": "default", "edit": {"scale": 3.0}, "saved": "2026-12-01T10:00:00+00:00",
           "input": app.path, "command": ["labrig", "translucency", app.path, "--basis",
                                          str(tmp_path / "astronaut.app.basis.json")]}
    (tmp_path / "astronaut.app.json").write_text(json.dumps(old), encoding="utf-8")
    rec = server.post_save({"basis": B1, "edit": {"scale": 1.5}})
    assert rec["save"] == 2
    hist = tmp_path / "astronaut.app-history"
    with open(hist / "001.json", encoding="utf-8") as fh:
        first = json.load(fh)
    assert first["save"] == 1 and first["saved"] == old["saved"] and first["edit"] == {"scale": 3.0}
    assert first["command"][-1] == str(hist / "001.basis.json")  # its own copy of the old basis
    with open(hist / "001.basis.json", encoding="utf-8") as fh:
        assert json.load(fh) == old_basis


def test_runs_saved_before_runs_had_a_kind_are_still_recognised(skin_session):
    from labrig.ui.app.saving import earlier_runs

    app = _open_app(skin_session)
    auto = app.state.runs[0].as_dict()
    old = {k: v for k, v in auto.items() if k not in ("kind", "brush", "pixels")}  # as an earlier labrig saved it
    other = {**old, "region": [8, 56, 8, 72], "score_deg": 1.0}
    assert earlier_runs({"ica_runs": [old, other]}, app.state) == [other]


def test_translucency_basis_session_n_uses_that_save(skin_session, tmp_path, capsys):
    from labrig.ui.cli import main

    app = _open_app(skin_session)
    app.post_save({"basis": B1, "edit": {"scale": 1.5}})
    app.post_save({"basis": B2, "edit": {"scale": 2.5}})
    outs = {}
    for basis in ("session:1", "session:2", "session", B1, B2):
        if isinstance(basis, dict):
            f = tmp_path / f"b{len(outs)}.json"
            f.write_text(json.dumps(basis), encoding="utf-8")
            basis = str(f)
        out = tmp_path / f"o{len(outs)}.tif"
        assert main(["translucency", str(skin_session), "-o", str(out), "--basis", basis, "--source-psf", SKIN1,
                     "--scale", "1.5"]) == 0
        outs[len(outs)] = out.read_bytes()
    assert outs[0] == outs[3] and outs[1] == outs[2] == outs[4] and outs[0] != outs[1]
    capsys.readouterr()
    for bad, words in (("session:x", "takes a save number"), ("session:0", "whole number"), ("session:9", "no save 9")):
        assert main(["translucency", str(skin_session), "-o", str(tmp_path / "bad.tif"), "--basis", bad,
                     "--source-psf", SKIN1, "--scale", "1.5"]) == 1
        err = capsys.readouterr()
        assert words in err.out + err.err and "Traceback" not in err.out + err.err


def test_an_old_single_save_is_save_1_for_basis_session_1(skin_session):
    from labrig.session import open_session
    from labrig.ui.app.saving import read_session, session_basis

    with open_session(skin_session, "a") as s:  # as the app saved before there was a history
        names = [c.name for c in s.captures()]
        s.write_analysis("app/skin", {"melanin": np.array(B1["melanin"]) / np.linalg.norm(B1["melanin"]),
                                      "hemoglobin": np.array(B1["hemoglobin"]) / np.linalg.norm(B1["hemoglobin"])},
                         {"basis_source": "manual", "saved": "2026-12-01T10:00:00+00:00", "written_by": "labrig app"},
                         sources=names, fingerprint="old")
    assert [h["save"] for h in read_session(str(skin_session))["saves"]] == [1]
    bm, _bh, rec = session_basis(str(skin_session), save=1)  # what read_session offers can be asked for
    np.testing.assert_allclose(bm, np.array(B1["melanin"]) / np.linalg.norm(B1["melanin"]), rtol=1e-15)
    assert rec["save"] == 1 and rec["latest"]


def test_image_saves_claim_distinct_numbers(tmp_path):
    from labrig.ui.app.saving import _claim_number

    first = _claim_number(str(tmp_path), 1)
    second = _claim_number(str(tmp_path), 1)  # another process that listed the folder before the first claim
    assert (first, second) == (1, 2) and (tmp_path / "001.json").exists() and (tmp_path / "002.json").exists()
