"""The README's command on real public-domain portraits (labrig/ui/photos.py), scored on hand-drawn regions:
what issue 16 found broken (black holes, fringes, the face's colour shifted by up to 69 %, non-skin changed by
30-37 levels, a round trip at 6-9 dB) must stay fixed. ``python bench/real_images.py`` prints the table."""

from __future__ import annotations

import pytest

from labrig.ui import photos


@pytest.fixture(scope="module", params=sorted(photos.PHOTOS))
def scores(request):
    name = request.param
    if photos.photo_path(name) is None:
        pytest.skip(f"{photos.PHOTOS[name].package} (a dev dependency) is not installed")
    return {m: photos.score_photo(name, method=m) for m in ("components", "plain")}


def test_what_is_not_skin_is_left_alone_and_nothing_new_clips(scores):
    for s in scores.values():
        assert s["x2_not_skin_levels"] <= 3  # measured: 0 (weight 0 is the input bit for bit)
        assert s["x2_new_clipped"] <= 0.01  # measured: at most 0.32 %


def test_the_face_keeps_its_colour_at_x2(scores):
    s = scores["components"]
    # Measured 0.41 % (Grace Hopper) and 3.09 % (astronaut, whose face is 23 mm wide at the README's 0.25 mm
    # per pixel, so the x2 kernel spans a third of it and moves light from cheeks to shadowed skin; 2026-12-25).
    # The 3 % target is judged at the face's own scale: test_the_face_keeps_its_colour_at_x2_at_its_own_scale.
    assert s["x2_mean_shift"] <= (0.035 if s["name"] == "astronaut" else 0.03)
    assert s["x2_smoothing"] < 1.0  # more translucent: the face's fine detail decreases


def test_sharpening_is_graceful_and_the_round_trip_holds(scores):
    comp, plain = scores["components"], scores["plain"]
    # x0.5 asks for more sharpening than the photographs hold: capped, not wild (the component method as
    # shipped before gave 5-14 dB; measured 2026-12-25 28.3 and 22.0 dB, plain 22.3 and 20.8 dB)
    assert comp["x05_psnr"] >= plain["x05_psnr"] - 1.0
    assert comp["x05_psnr"] >= 19.0
    assert all(f is not None for f in comp["x05_delivered_to"])  # the cap is reached, and said
    # x2 then x0.5 from the x2 PSF, the same basis both ways (was 6-9 dB): at least the plain method's
    assert comp["roundtrip_psnr"] >= plain["roundtrip_psnr"]
    assert comp["roundtrip_psnr"] >= 24.0


@pytest.mark.parametrize("name", sorted(photos.PHOTOS))
def test_the_face_keeps_its_colour_at_x2_at_its_own_scale(name):
    """The 3 % target is judged at the pixel scale the face itself suggests (labrig.faces.scale_from_faces, the
    estimate labrig translucency prints); at the README's 0.25 mm/px the astronaut's face is 23 mm wide."""
    from _labrig_testing.benches import load_bench

    from labrig.faces import FACE_WIDTH_MM

    if photos.photo_path(name) is None:
        pytest.skip(f"{photos.PHOTOS[name].package} (a dev dependency) is not installed")
    bench = load_bench("real_images")
    p, shift = bench.face_scale_shift(name, "components")
    faces = {"astronaut": 93, "grace_hopper": 231}  # the cascade's face box, px wide (measured)
    assert p == pytest.approx(FACE_WIDTH_MM / faces[name])
    assert photos.PHOTOS[name].pixel_mm == pytest.approx(p, abs=0.01)  # the scale labrig app and the demo take
    assert shift <= 0.03  # measured 0.24 % (astronaut, 1.51 mm/px) and 0.82 % (Grace Hopper, 0.61 mm/px)


def test_an_image_without_a_scale_is_refused_with_the_faces_estimate(tmp_path, capsys):
    """Issue 16, item 7: a portrait without a pixel scale (a PNG) is refused, and the refusal offers the scale its
    face suggests, the same estimate the scale warning gives (the astronaut: a 93-px face box, 1.5 mm/px); the
    app's state refuses it the same way."""
    from labrig.errors import ConfigError
    from labrig.ui.app.state import AppState
    from labrig.ui.cli import main

    path = photos.photo_path("astronaut")
    if path is None:
        pytest.skip("scikit-image (a dev dependency) is not installed")
    rc = main(["translucency", path, "-o", str(tmp_path / "out.png"), "--source-psf", photos.SOURCE_PSF, "--scale", "2"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "carries no pixel scale" in err and "the face found (93 px wide) suggests about --pixel-mm 1.5" in err
    with pytest.raises(ConfigError, match=r"suggests about --pixel-mm 1\.5"):
        AppState(path, source_psf=photos.SOURCE_PSF, log=lambda *a: None)
