"""The region by hand, painted (issue 17, item 3): the brush's mask (its geometry against areas computed by hand),
ICA on the painted pixels of the skin's core, the mask file ``labrig translucency --region FILE`` reads, and the
export's sidecar command with that file reproducing the export."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from labrig.errors import ConfigError, InputError
from labrig.region_mask import MaskRegion, brush_mask, check_brush, mask_box, read_mask, write_mask

# A diagonal stroke across the portrait's face (rows 70..180, columns 175..270 hold it; test_api's region)
FACE_STROKE = {"radius": 12, "strokes": [[[84.0, 182.0], [120.0, 215.0], [166.0, 262.0]]]}


def test_a_dot_paints_the_pixels_whose_centres_lie_within_the_radius():
    # centre (5.5, 5.5) is pixel (5, 5)'s centre; radius 1 reaches the four neighbours' centres (distance 1), not
    # the diagonal ones (sqrt 2): 5 pixels, counted by hand
    m = brush_mask([[(5.5, 5.5)]], 1.0, (12, 12))
    assert sorted(zip(*np.nonzero(m), strict=True)) == [(4, 5), (5, 4), (5, 5), (5, 6), (6, 5)]
    # radius 1.5: the 3 x 3 block (diagonal centres at sqrt 2 < 1.5) and nothing more (the next ring is at 2)
    assert np.count_nonzero(brush_mask([[(5.5, 5.5)]], 1.5, (12, 12))) == 9


@pytest.mark.parametrize("radius,length,box", [(10.0, 40.0, (90, 110, 40, 100)), (6.0, 90.0, (94, 106, 44, 146))])
def test_a_stroke_paints_a_capsule_of_area_2_r_l_plus_pi_r_squared(radius, length, box):
    # a stroke of length L with a round brush of radius r covers a rectangle 2r x L and two half discs; its box
    # by hand: rows i with |i + 0.5 - 100.3| <= r, columns j with j + 0.5 within the ends' reach (pixel row 100's
    # centre is 0.2 off the stroke: sqrt(r^2 - 0.04) beyond each end)
    m = brush_mask([[(100.3, 50.2), (100.3, 50.2 + length)]], radius, (200, 200))
    area = 2 * radius * length + math.pi * radius ** 2
    assert np.count_nonzero(m) == pytest.approx(area, rel=0.02)
    assert mask_box(m) == box


def test_strokes_off_the_image_are_clipped_and_bad_brushes_named():
    assert not brush_mask([[(-50.0, -50.0), (-40.0, -60.0)]], 5.0, (20, 20)).any()
    m = brush_mask([[(0.0, 0.0)]], 3.0, (20, 20))
    assert m[0, 0] and m.sum() == 8  # a quarter disc: centres (0.5, 0.5) .. within 3 of the corner, by hand
    for brush, name in [({"radius": 0, "strokes": [[[1, 1]]]}, "brush.radius"),
                        ({"radius": 3, "strokes": []}, "brush.strokes"),
                        ({"radius": 3, "strokes": [[[1, float("nan")]]]}, "brush.strokes[0]"),
                        ({"radius": 3, "strokes": [[[1, 2, 3]]]}, "brush.strokes[0]"),
                        ([1, 2], "brush")]:
        with pytest.raises(InputError) as e:
            check_brush(brush)
        assert name in str(e.value)


def test_region_file_is_a_mask_region_and_bad_files_are_named(tmp_path):
    from labrig.argtypes import parse_region

    m = np.zeros((30, 40), bool)
    m[5:9, 10:20] = True
    m[12, 25] = True
    f = tmp_path / "r.png"
    write_mask(str(f), m)
    got = parse_region(str(f), (30, 40))
    assert isinstance(got, MaskRegion) and (got.r0, got.r1, got.c0, got.c1) == (5, 13, 10, 26)
    np.testing.assert_array_equal(got.mask, m)
    assert tuple(got) == (5, 13, 10, 26) and got.pixels == 41
    assert parse_region("1,5,2,9", (30, 40)) == (1, 5, 2, 9)  # the rectangle as before
    with pytest.raises(ConfigError, match="four integers"):
        parse_region("1,2", (30, 40))
    with pytest.raises(ConfigError, match="input's size") as e:
        parse_region(str(f), (31, 40))
    assert e.value.source == "--region"
    with pytest.raises(ConfigError, match="no such file"):
        parse_region(str(tmp_path / "none.png"), (30, 40))
    write_mask(str(tmp_path / "empty.png"), np.zeros((30, 40), bool))
    with pytest.raises(ConfigError, match="empty"):
        read_mask(str(tmp_path / "empty.png"), (30, 40))
    (tmp_path / "junk.png").write_text("not an image")
    with pytest.raises(ConfigError, match="cannot read it"):
        read_mask(str(tmp_path / "junk.png"), (30, 40))


def _brush_reference(state, mask):
    """ICA on the painted pixels of the skin's core, computed here from labrig.retouch.prepare's skin map and
    labrig.analysis.separation (not through the app)."""
    from labrig.analysis import separation
    from labrig.retouch import prepare

    p = prepare(state.prep.rgb, state.encoding, basis="default", pixel_mm=state.pixel_mm)
    core = p.skin.weight >= 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        d = -np.log(np.where(core[..., None], p.rgb, 1.0) / p.skin.white)
    return separation.separate(d, mask=core & mask, region=mask_box(mask), rng=0)


def test_brush_ica_runs_on_the_painted_skin_and_joins_the_history(own_runs):
    app = own_runs
    code, data = app.client.post("/api/region", {"brush": FACE_STROKE})
    assert code == 200, data
    out = json.loads(data)
    run = out["run"]
    st = app.state
    mask = brush_mask([[tuple(p) for p in s] for s in FACE_STROKE["strokes"]], 12.0, (st.h, st.w))
    assert run["kind"] == "brush" and run["brush"]["radius"] == 12.0 and run["pixels"] == int(mask.sum())
    assert run["region"] == list(mask_box(mask)) and out["runs"][-1] == run
    assert out["index"] == len(out["runs"]) - 1  # no saved runs here: the index in the page's history
    ref = _brush_reference(st, mask)
    assert run["score_deg"] == pytest.approx(ref.score, rel=1e-12)
    np.testing.assert_allclose(run["melanin"], ref.B[:, 0] / np.linalg.norm(ref.B[:, 0]), rtol=1e-12)
    # the painted pixels matter: the rectangle of the stroke's box is another run
    box = app.state.region_ica(tuple(run["region"]))
    assert box.score_deg != pytest.approx(run["score_deg"], rel=1e-6)
    np.testing.assert_array_equal(app.state.runs[-2].mask((st.h, st.w)), mask)


@pytest.mark.parametrize("body,needle", [
    ({"brush": {"radius": 12, "strokes": [[[-80, -80]]]}}, "outside the image"),
    ({"brush": {"radius": 2, "strokes": [[[100, 200]]]}}, "8 x 8"),
    ({"brush": {"radius": 5, "strokes": [[[3, 3], [3, 30]]]}}, "core"),  # the background, no skin
    ({"brush": {"radius": "big", "strokes": [[[100, 200]]]}}, "brush.radius"),
    ({"brush": {"radius": 5, "strokes": "all"}}, "brush.strokes"),
])
def test_bad_brushes_get_400_naming_the_field(own_runs, body, needle):
    app = own_runs
    code, data = app.client.post("/api/region", body)
    assert code == 400 and needle in json.loads(data)["error"], data


def test_export_with_a_painted_region_writes_its_mask_and_the_command_reproduces_it(own_runs, tmp_path):
    app = own_runs
    from labrig.ui.app.server import AppServer
    from labrig.ui.cli import main

    server = AppServer(app.state, out_dir=str(tmp_path))
    run = server.post_region({"brush": FACE_STROKE})["run"]
    i = len(server.all_runs()) - 1
    basis = {"melanin": run["melanin"], "hemoglobin": run["hemoglobin"]}
    out = server.post_export({"basis": basis, "edit": {"scale": 1.7, "melanin": -1.0}, "name": "brushed.png",
                              "run": i})
    with open(out["sidecar"], encoding="utf-8") as fh:
        side = json.load(fh)
    assert side["basis_source"] == "ica" and side["region_kind"] == "brush" and side["brush"] == run["brush"]
    cmd = out["command"]
    assert cmd[cmd.index("--region") + 1] == str(tmp_path / "brushed.region.png") == side["region_file"]
    st = app.state
    np.testing.assert_array_equal(read_mask(side["region_file"], (st.h, st.w)).mask, st.runs[-1].mask((st.h, st.w)))
    cli_out = str(tmp_path / "cli.png")
    args = list(cmd[2:])
    args[args.index("-o") + 1] = cli_out
    assert main(["translucency", *args]) == 0
    np.testing.assert_array_equal(cv2.imread(out["output"], cv2.IMREAD_UNCHANGED),
                                  cv2.imread(cli_out, cv2.IMREAD_UNCHANGED))


def test_translucency_ica_on_a_mask_file_is_the_apps_brush_run(own_runs, tmp_path):
    app = own_runs
    from labrig.argtypes import parse_region
    from labrig.retouch import prepare

    st = app.state
    run = app.state.brush_ica(FACE_STROKE)
    f = tmp_path / "r.png"
    write_mask(str(f), run.mask((st.h, st.w)))
    p = prepare(st.prep.rgb, st.encoding, basis="ica", pixel_mm=st.pixel_mm, region=parse_region(str(f), (st.h, st.w)))
    assert p.basis.score_deg == pytest.approx(run.score_deg, rel=1e-12)


def test_a_brush_too_costly_to_paint_is_refused():
    from labrig.region_mask import MAX_WORK

    # 3000 segments of a 400 px brush across a 1000 x 1000 image: each box is most of the image
    pts = [(float(500 + 300 * math.sin(i / 10)), float(i % 1000)) for i in range(3001)]
    with pytest.raises(InputError, match="too large to paint") as e:
        brush_mask([pts], 400.0, (1000, 1000))
    assert e.value.name == "brush" and f"{MAX_WORK:.3g}" in str(e.value)


def test_a_mask_file_is_read_upright_and_may_have_a_comma_in_its_name(tmp_path):
    from PIL import Image

    from labrig.argtypes import parse_region

    stored = np.zeros((40, 50), bool)
    stored[2:10, 30:45] = True  # top right as stored
    exif = Image.Exif()
    exif[274] = 6  # the stored frame is to be turned 90 degrees clockwise to be upright
    f = tmp_path / "turned.png"
    Image.fromarray(np.where(stored, 255, 0).astype(np.uint8)).save(f, exif=exif.tobytes())
    got = read_mask(str(f), (50, 40))  # the upright image's shape, as --mask and the input are read
    np.testing.assert_array_equal(got.mask, np.rot90(stored, k=-1))
    with pytest.raises(ConfigError, match="input's size"):
        read_mask(str(f), (40, 50))
    comma = tmp_path / "face,v2.region.png"
    write_mask(str(comma), stored)
    region = parse_region(str(comma), (40, 50))
    assert isinstance(region, MaskRegion) and region.pixels == int(stored.sum())
    assert not [p.name for p in tmp_path.iterdir() if "tmp" in p.name]  # no temporary file left behind
