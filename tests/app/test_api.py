"""The app's JSON API on the shipped astronaut portrait: prepare, basis change, region ICA, edit, export (equal to
``labrig translucency``'s output), the token and Host checks, and bad requests."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import cv2
import numpy as np
import pytest

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN, DEFAULT_MELANIN
from labrig.retouch import prepare, retouch
from labrig.ui import photos
from labrig.ui.app.state import N111, U1, U2, EditSettings, plane_from_vector, vector_from_plane


def unpack(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """The render/view payload: uint32 header length, JSON header, RGBA views (labrig.ui.app.server.pack_views)."""
    n = struct.unpack("<I", data[:4])[0]
    head = json.loads(data[4:4 + n])
    base = 4 + n
    views = {}
    for v in head["views"]:
        if v.get("format") == "u16x3":  # 16-bit codes of three channels (a JND change's parts)
            size = v["width"] * v["height"] * 6
            views[v["name"]] = np.frombuffer(data[base + v["offset"]: base + v["offset"] + size],
                                             dtype="<u2").reshape(v["height"], v["width"], 3)
            continue
        size = v["width"] * v["height"] * 4
        views[v["name"]] = np.frombuffer(data[base + v["offset"]: base + v["offset"] + size],
                                         dtype=np.uint8).reshape(v["height"], v["width"], 4)
    return head, views


def _turned(v: np.ndarray, d1: float, d2: float) -> list[float]:
    p1, p2 = plane_from_vector(v)
    return [float(x) for x in vector_from_plane(p1 + d1, p2 + d2)]


USER = {"melanin": _turned(DEFAULT_MELANIN, 0.03, -0.01), "hemoglobin": _turned(DEFAULT_HEMOGLOBIN, -0.02, 0.02)}


def test_plane_convention_round_trips_unit_vectors_with_positive_shading_component():
    rng = np.random.default_rng(1)
    for v in [DEFAULT_MELANIN, DEFAULT_HEMOGLOBIN, *rng.uniform(0.05, 1.0, (20, 3))]:
        u = v / np.linalg.norm(v)
        b = vector_from_plane(*plane_from_vector(u))
        np.testing.assert_allclose(b, u, atol=1e-12)  # every physical unit vector is reachable
    b = vector_from_plane(0.3, -0.2)
    assert math.isclose(float(np.linalg.norm(b)), 1.0, rel_tol=1e-12)
    assert b @ N111 > 0 and math.isclose(b @ U1, 0.3) and math.isclose(b @ U2, -0.2)
    # b + alpha (1,1,1) projects to the same handle: the convention picks the unit one
    assert plane_from_vector(b + 0.5 * np.ones(3)) != pytest.approx((0.3, -0.2))  # unit-normalized after adding
    np.testing.assert_allclose(np.array(plane_from_vector(b)), [0.3, -0.2], atol=1e-12)
    assert np.linalg.norm(np.array(plane_from_vector(vector_from_plane(3.0, 4.0)))) == pytest.approx(0.98)


def test_prepare_is_the_cli_prepare(app):
    """The app's prepared basis is what labrig translucency's prepare(basis="ica") chooses, ICA included."""
    st = app.state
    ref = prepare(st.prep.rgb, st.encoding, basis="ica", pixel_mm=st.pixel_mm)
    assert st.prep.basis.source == ref.basis.source and st.prep.basis.reason == ref.basis.reason
    np.testing.assert_array_equal(st.prep.basis.melanin, ref.basis.melanin)
    np.testing.assert_array_equal(st.prep.skin.weight, ref.skin.weight)
    assert st.runs[0].score_deg == pytest.approx(ref.basis.score_deg, abs=0, rel=0)


def test_info_and_token_and_host(app):
    c = app.client
    code, info = c.get_json("/api/info")
    assert code == 200
    assert (info["width"], info["height"]) == (512, 512)
    assert 0 < info["skin_fraction"] < 0.2
    assert info["ica"]["score_deg"] > 0 and info["policy"]["source"] in ("ica", "default")
    assert len(info["scatter"]["points"]) >= 2 * 500
    code, data, _ = c.request("GET", "/api/info", token=False)
    assert code == 403 and b"token" in data
    code, data, _ = c.request("GET", "/api/info", headers={"X-Labrig-Token": "wrong"})
    assert code == 403
    code, data, _ = c.request("GET", "/api/info", headers={"Host": "evil.example:80"})
    assert code == 403 and b"Host" in data
    # the page sets the cookie that later requests carry
    code, page, _ = c.request("GET", f"/?token={c.token}", token=False)
    assert code == 200 and b"app.js" in page
    code, _, _ = c.request("GET", "/static/app.js", token=False, headers={"Cookie": f"labrig_app_token={c.token}"})
    assert code == 200
    code, _, _ = c.request("GET", "/static/../state.py")
    assert code == 404


def test_assets_ship_in_the_package_with_no_external_url(app):
    import importlib.resources

    from labrig.ui.app.server import ASSETS

    static = importlib.resources.files("labrig.ui.app").joinpath("static")
    names = {p.name for p in static.iterdir()}
    assert set(ASSETS) == names
    for name in ASSETS:
        code, data, ctype = app.client.request("GET", f"/static/{name}")
        assert code == 200 and ctype == ASSETS[name]
        assert data == static.joinpath(name).read_bytes()
        text = data.decode()
        for pat in ("http://", "https://", "//cdn", "@import", "fonts.googleapis"):
            assert pat not in text, f"{name} refers outside the package: {pat}"


def test_render_maps_are_the_basis_components(app):
    st = app.state
    body = {"basis": USER, "edit": {"scale": 2.0}, "level": 0, "views": ["melanin", "hemoglobin", "shading"]}
    code, data = app.client.post("/api/render", body)
    assert code == 200
    head, views = unpack(data)
    lv = st.levels[0]
    r0, r1, c0, c1 = lv.box
    on = lv.on[r0:r1, c0:c1]
    assert on.sum() == lv.on.sum()  # the box holds all the skin
    b = np.column_stack([np.array(USER["melanin"]), np.array(USER["hemoglobin"]), np.ones(3)])
    d = lv.density[r0:r1, c0:c1]
    c = np.linalg.solve(b, d.reshape(-1, 3).T).T.reshape(d.shape)
    for k, name in enumerate(("melanin", "hemoglobin", "shading")):
        meta = next(v for v in head["views"] if v["name"] == name)
        assert (meta["x"], meta["y"], meta["width"], meta["height"]) == (c0, r0, c1 - c0, r1 - r0)
        vals = c[..., k][on]
        lo, hi = head["ranges"][name]
        assert (lo, hi) == pytest.approx(tuple(np.percentile(vals, [1, 99])), rel=1e-9)
        assert head["stats"][name]["mean"] == pytest.approx(float(vals.mean()), rel=1e-9)
        g = views[name][..., 0][on].astype(float)
        expect = np.clip((vals - lo) / (hi - lo), 0, 1) * 255
        assert np.max(np.abs(g - expect)) <= 0.5 + 1e-6
    assert head["check"]["physical"] is True
    # a different basis gives different maps
    body["basis"] = {"melanin": list(DEFAULT_MELANIN), "hemoglobin": list(DEFAULT_HEMOGLOBIN)}
    head2, views2 = unpack(app.client.post("/api/render", body)[1])
    assert head2["check"]["to_default_deg"]["melanin"] == pytest.approx(0.0, abs=1e-6)
    assert not np.array_equal(views["hemoglobin"], views2["hemoglobin"])


def test_preview_levels_and_edit_change_the_skin_only(app):
    st = app.state
    code, data = app.client.post("/api/render", {"basis": USER, "edit": {"scale": 2.0}, "level": 1,
                                                 "views": ["edited"]})
    assert code == 200
    head, views = unpack(data)
    lv = st.levels[1]
    r0, r1, c0, c1 = lv.box
    assert views["edited"].shape[:2] == (r1 - r0, c1 - c0)
    from labrig.ui.app.server import to_srgb8

    orig = to_srgb8(lv.prep.rgb[r0:r1, c0:c1])
    off = lv.prep.skin.weight[r0:r1, c0:c1] == 0
    np.testing.assert_array_equal(views["edited"][..., :3][off], orig[off])  # weight 0: the input
    assert np.any(views["edited"][..., :3][~off] != orig[~off])


def test_preview_on_the_skin_box_is_the_full_frame_edit():
    """The preview runs edit_skin on the skin's box grown by its margin: the same numbers as the full frame
    there (to rounding), and the full frame is the input outside it (a synthetic skin patch near the frame's edge)."""
    from labrig.analysis.skin import SkinMap
    from labrig.ui.app.state import AppState

    rng = np.random.default_rng(3)
    h, w = 96, 120
    yy, xx = np.mgrid[0:h, 0:w]
    weight = np.clip(1.2 - np.hypot((yy - 20) / 18, (xx - 100) / 25), 0, 1).astype(np.float32)
    d = 0.6 * np.array([0.41, 0.36, 0.84]) + (0.3 + 0.05 * rng.standard_normal((h, w, 1))) * np.array(
        [0.30, 0.68, 0.67]) + 0.1 * rng.standard_normal((h, w, 1))
    rgb = 0.9 * np.exp(-d)
    prep0 = prepare(rgb, "linear16", basis="default", mask=weight, pixel_mm=0.1)
    st = AppState.__new__(AppState)
    st.prep, st.pixel_mm, st.h, st.w = prep0, 0.1, h, w
    lv = st._level(1)
    assert isinstance(lv.crop.skin, SkinMap)
    from labrig.analysis.translucency import parse_psf_spec

    src = parse_psf_spec(photos.SOURCE_PSF)
    for tgt in (src.scaled(2.0), src.scaled(0.6)):
        full = retouch(dataclasses.replace(prep0, basis=st.choice(np.array(USER["melanin"]),
                                                                    np.array(USER["hemoglobin"]))),
                       src, tgt, 0.1)
        part = retouch(dataclasses.replace(lv.crop, basis=st.choice(np.array(USER["melanin"]),
                                                                      np.array(USER["hemoglobin"]))),
                       src, tgt, 0.1)
        r0, r1, c0, c1 = lv.box
        # equal to rounding (sums over differently aligned memory differ in the last bit)
        np.testing.assert_allclose(part.image, full.image[r0:r1, c0:c1], rtol=1e-12, atol=1e-15)
        outside = np.ones((h, w), bool)
        outside[r0:r1, c0:c1] = False
        np.testing.assert_array_equal(full.image[outside], rgb[outside])


def test_region_ica_matches_prepare_on_that_region(app):
    region = [70, 180, 175, 270]
    code, data = app.client.post("/api/region", {"region": region})
    assert code == 200
    out = json.loads(data)
    run = out["run"]
    assert run["region"] == region and run["score_deg"] > 0
    assert out["runs"][-1] == run and len(out["runs"]) >= 2
    st = app.state
    ref = prepare(st.prep.rgb, st.encoding, basis="ica", pixel_mm=st.pixel_mm, region=tuple(region))
    assert run["score_deg"] == pytest.approx(ref.basis.score_deg, rel=1e-12)
    assert run["choice"] == ref.basis.source


@pytest.mark.parametrize("edit", [{"scale": 2.0, "hemoglobin": 1.5, "shading": -1.0},
                                  {"target": "dipole:mua=0.032,0.17,0.48:musp=1.5,1.8,2.0", "max_gain": 3.0}])
def test_export_equals_the_cli(app, edit, tmp_path):
    from labrig.ui.cli import main

    name = "exp-" + ("scale" if "scale" in edit else "target") + ".png"
    code, data = app.client.post("/api/export", {"basis": USER, "edit": edit, "name": name})
    assert code == 200, data
    out = json.loads(data)
    with open(out["sidecar"], encoding="utf-8") as fh:
        side = json.load(fh)
    assert side["command"] == out["command"] and side["labrig_version"]
    with open(out["basis_file"], encoding="utf-8") as fh:
        assert set(json.load(fh)) == {"melanin", "hemoglobin"}
    cli_out = str(tmp_path / "cli.png")
    cmd = list(out["command"][2:])
    cmd[cmd.index("-o") + 1] = cli_out
    assert main(["translucency", *cmd]) == 0
    a = cv2.imread(out["output"], cv2.IMREAD_UNCHANGED)
    b = cv2.imread(cli_out, cv2.IMREAD_UNCHANGED)
    assert a.shape == (512, 512, 3)
    np.testing.assert_array_equal(a, b)
    orig = cv2.imread(app.path, cv2.IMREAD_UNCHANGED)[..., :3]
    assert np.any(a != orig)  # the edit did something
    # and the array itself is labrig.retouch's on a fresh prepare with the saved vectors
    st = app.state
    e = EditSettings.from_mapping(edit)
    bm, bh = np.array(out["basis"]["melanin"]), np.array(out["basis"]["hemoglobin"])
    ref = prepare(st.prep.rgb, st.encoding, basis=(bm, bh), pixel_mm=st.pixel_mm)
    res = retouch(ref, st.source, st.target(e), st.pixel_mm, edits=e.edits(), max_gain=e.max_gain)
    np.testing.assert_array_equal(st.export_array(bm, bh, e), res.image)

def test_save_basis_is_what_translucency_reads(app):
    from labrig.ui.commands.translucency import _read_basis

    code, data = app.client.post("/api/save-basis", {"basis": USER, "name": "b.json"})
    assert code == 200
    bm, bh = _read_basis(json.loads(data)["basis"])
    np.testing.assert_allclose(bm, USER["melanin"], rtol=1e-15)
    np.testing.assert_allclose(bh, USER["hemoglobin"], rtol=1e-15)


@pytest.mark.parametrize("path,body,needle", [
    ("/api/render", b"{not json", "not valid JSON"),
    ("/api/render", b"[1, 2]", "JSON object"),
    ("/api/render", json.dumps({"basis": {"melanin": [0, 0, 0], "hemoglobin": [1, 1, 1]}}).encode(), "not all 0"),
    ("/api/render", json.dumps({"basis": {"melanin": [1, 2], "hemoglobin": [1, 1, 1]}}).encode(), "three numbers"),
    ("/api/render", json.dumps({"basis": USER, "edit": {"scale": 1e9}}).encode(), "edit.scale"),
    ("/api/render", json.dumps({"basis": USER, "edit": {"scale": "x"}}).encode(), "edit.scale"),
    ("/api/render", json.dumps({"basis": USER, "edit": {"melanin": float("nan")}}).encode(), "edit.melanin"),
    ("/api/render", json.dumps({"basis": USER, "level": 7}).encode(), "level"),
    ("/api/render", json.dumps({"basis": USER, "edit": {"target": "nonsense"}, "views": ["edited"]}).encode(),
     "PSF"),
    ("/api/region", json.dumps({"region": [0, 10000, 0, 10]}).encode(), "outside"),
    ("/api/region", json.dumps({"region": [0, 4, 0, 4]}).encode(), "8 x 8"),
    ("/api/region", json.dumps({"region": "all"}).encode(), "four integers"),
    ("/api/export", json.dumps({"basis": USER, "name": "../x.png"}).encode(), "plain file name"),
    ("/api/export", json.dumps({"basis": USER, "name": "x.exe"}).encode(), "end with"),
])
def test_bad_requests_get_400_with_a_message(app, path, body, needle):
    code, data, ctype = app.client.request("POST", path, body)
    assert code == 400 and ctype == "application/json", data
    msg = json.loads(data)["error"]
    assert needle in msg and "Traceback" not in msg


def test_no_skin_and_wrong_file_are_clear_errors(tmp_path, capsys):
    from labrig.errors import LabrigError
    from labrig.imageio import write_image
    from labrig.ui.app.state import AppState
    from labrig.ui.cli import main

    grey = tmp_path / "grey.png"
    yy, xx = np.mgrid[0:96, 0:128]
    img = np.stack([0.2 + 0.001 * xx, 0.3 + 0.001 * yy, 0.6 + 0 * xx], axis=-1)  # blue-grey: no skin chroma
    write_image(str(grey), img, encoding="srgb8")
    with pytest.raises(LabrigError, match="no skin"):
        AppState(str(grey), source_psf=photos.SOURCE_PSF, pixel_mm=0.25, log=lambda *a: None)
    assert main(["app", str(grey), "--no-browser", "--source-psf", photos.SOURCE_PSF, "--pixel-mm", "0.25"]) == 1
    assert "no skin" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_text("this is not an image")
    assert main(["app", str(bad), "--no-browser", "--source-psf", photos.SOURCE_PSF, "--pixel-mm", "0.25"]) == 1
    err = capsys.readouterr().err
    assert "bad.png" in err and "Traceback" not in err
    assert main(["app", str(tmp_path / "missing.png"), "--no-browser"]) == 1
    assert "no such file" in capsys.readouterr().err


@pytest.mark.parametrize("level", [0, 1])
def test_render_compose_parts_make_any_jnd_preview(app, level):
    """A render asked with ``compose`` brings A and W (16-bit codes and scales) and B, and /api/jnd the steps:
    A + f W, with f from the JND settings, the steps and B as the page forms it, is the server's own preview of
    those settings (its linear values to the codes' rounding, its 8-bit pixels within one code)."""
    from labrig.ui.app.server import to_srgb8

    st = app.state
    edit = {"scale": 1.6, "max_gain": 2.0}
    body = {"basis": USER, "edit": edit, "level": level, "views": ["edited"], "compose": "base"}
    code, data = app.client.post("/api/render", body)
    assert code == 200
    head, views = unpack(data)
    meta = {v["name"]: v for v in head["views"]}
    assert set(meta) == {"edited", "compose_w", "compose_a"}
    assert all((meta[k]["x"], meta[k]["y"], meta[k]["width"], meta[k]["height"])
               == (meta["edited"]["x"], meta["edited"]["y"], meta["edited"]["width"], meta["edited"]["height"])
               for k in ("compose_w", "compose_a"))
    a = views["compose_a"] * meta["compose_a"]["scale"]
    w = views["compose_w"] * meta["compose_w"]["scale"]
    b = np.array(head["compose"]["B"])
    code, raw = app.client.post("/api/jnd", {"basis": USER, "level": level})
    assert code == 200
    steps = json.loads(raw)["steps"]
    assert set(steps) == {"melanin", "hemoglobin", "shading", "melanin_down", "hemoglobin_down", "shading_down"}
    bm, bh = np.array(USER["melanin"]), np.array(USER["hemoglobin"])
    for m, h, s in [(0.0, 0.0, 0.0), (2.0, -3.5, 0.5), (-6.0, 4.0, -1.0)]:
        d = {k: n * (steps[k] if n >= 0 else steps[k + "_down"])
             for k, n in (("melanin", m), ("hemoglobin", h), ("shading", s))}
        f = np.exp(-(d["melanin"] * b[:, 0] + d["hemoglobin"] * b[:, 1] + d["shading"] * b[:, 2]))
        got = a + f * w
        ref = st.preview(level, bm, bh, EditSettings.from_mapping({**edit, "melanin": m, "hemoglobin": h,
                                                                   "shading": s}))
        assert got.shape == ref.shape
        # the codes' rounding: half a code of A's scale and of f W's
        tol = 0.5 * meta["compose_a"]["scale"] + 0.5 * float(f.max()) * meta["compose_w"]["scale"] + 1e-12
        assert float(np.max(np.abs(got - ref))) <= tol
        assert int(np.max(np.abs(to_srgb8(got).astype(int) - to_srgb8(ref).astype(int)))) <= 1
        if (m, h, s) != (0.0, 0.0, 0.0):
            assert float(np.max(np.abs(got - a - w))) > 10 * tol  # the settings change the preview
    # without "compose" nothing extra; a bad value is refused with the field named
    head2, _ = unpack(app.client.post("/api/render", {**body, "compose": False})[1])
    assert [v["name"] for v in head2["views"]] == ["edited"] and "compose" not in head2
    code, data = app.client.post("/api/render", {**body, "compose": "yes"})
    assert code == 400 and b"compose" in data
    code, data = app.client.post("/api/jnd", {"basis": USER, "level": 3})
    assert code == 400 and b"level" in data


def test_render_maps_numbers_without_pixels(app):
    """``"pixels": false``: the maps' ranges and stats (the same as with their pixels) and the check, no views."""
    body = {"basis": USER, "edit": {"scale": 2.0}, "level": 0, "views": ["melanin", "hemoglobin", "shading"]}
    head, views = unpack(app.client.post("/api/render", body)[1])
    code, data = app.client.post("/api/render", {**body, "pixels": False})
    assert code == 200
    head2, views2 = unpack(data)
    assert views2 == {} and len(views) == 3
    assert head2["ranges"] == head["ranges"] and head2["stats"] == head["stats"]
    assert head2["check"] == head["check"]
    code, data = app.client.post("/api/render", {**body, "pixels": "no"})
    assert code == 400 and b"pixels" in data
