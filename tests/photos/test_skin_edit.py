"""Editing only the skin (analysis/skin_edit.py, labrig/retouch.py, ``labrig translucency``): what is not
skin is left bit for bit, the skin's light is conserved, sharpening is capped, and bad masks are named."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis.kernels import gaussian_transfer
from labrig.analysis.skin_edit import capped_targets, delivered_to, edit_skin
from labrig.analysis.translucency import B_DEFAULT, parse_psf_spec
from labrig.errors import InputError
from labrig.imageio import read_image, write_image
from labrig.ui.cli import main

SKIN1 = parse_psf_spec("dipole:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01")


def _scene(rng):
    h, w = 96, 120
    yy, xx = np.mgrid[0:h, 0:w]
    skin = ((yy - 48) / 36.0) ** 2 + ((xx - 60) / 30.0) ** 2 <= 1.0
    c = 0.6 + 0.1 * rng.standard_normal((h, w, 3)).cumsum(axis=1) / 10
    img = np.exp(-c @ B_DEFAULT.T)
    bg = np.where(((xx // 8) % 2 == 0)[..., None], (0.05, 0.1, 0.6), (0.7, 0.7, 0.1))  # a sharp pattern
    weight = skin.astype(float)
    return np.where(skin[..., None], img, bg), weight


@pytest.mark.parametrize("scale", [2.0, 0.5])
@pytest.mark.parametrize("basis", [B_DEFAULT, None])
def test_weight_zero_is_the_input_bit_for_bit_and_light_is_conserved(scale, basis):
    rgb, weight = _scene(np.random.default_rng(1))
    res = edit_skin(rgb, weight, SKIN1, SKIN1.scaled(scale), 0.1, basis=basis, density_noise=0.005)
    outside = weight == 0
    np.testing.assert_array_equal(res.image[outside], rgb[outside])
    inside = ~outside
    np.testing.assert_allclose(res.image[inside].mean(axis=0), rgb[inside].mean(axis=0), rtol=1e-9)
    assert not np.allclose(res.image[inside], rgb[inside], atol=1e-3)  # the skin did change


def test_the_background_pattern_does_not_bleed_into_the_skin():
    """With the fill, the skin near the edge keeps its own colour; filtering the raw frame pulls the
    blue/yellow stripes in."""
    rgb, weight = _scene(np.random.default_rng(2))
    res = edit_skin(rgb, weight, SKIN1, SKIN1.scaled(2.0), 0.1, basis=B_DEFAULT, density_noise=0.005)
    from scipy import ndimage

    rim = (weight > 0) & ~ndimage.binary_erosion(weight > 0, iterations=4)
    skin_mean = rgb[weight > 0].mean(axis=0)
    filled = np.abs(res.image[rim] / skin_mean - 1).mean()
    whole = edit_skin(rgb, np.ones_like(weight), SKIN1, SKIN1.scaled(2.0), 0.1, basis=B_DEFAULT,
                      density_noise=0.005)
    raw = np.abs(whole.image[rim] / skin_mean - 1).mean()
    assert filled < 0.5 * raw


def test_sharpening_gain_is_capped_and_the_delivered_band_reported():
    f = np.linspace(0, 5, 501)
    src, tgt = SKIN1, SKIN1.scaled(0.5)
    for cap in (1.0, 2.0, 8.0):
        for s_k, t_k in zip(src.transfers(), capped_targets(src, tgt, cap), strict=True):
            assert np.all(t_k(f) <= cap * s_k(f) + 1e-12)
            assert t_k(np.zeros(1))[0] == pytest.approx(1.0)
    d = delivered_to(src, tgt, 2.0, 0.1)
    assert all(v is not None and 0 < v < 5 for v in d)
    assert d[0] < d[1] < d[2]  # red blurs most: its sharpening hits the cap first
    g = gaussian_transfer(0.2)
    assert delivered_to(g, gaussian_transfer(0.4), 2.0, 0.1) == (None, None, None)  # a blur is never capped
    with pytest.raises(InputError, match="gain"):
        capped_targets(src, tgt, 0.5)


def test_no_skin_and_bad_weights_are_named():
    rgb, weight = _scene(np.random.default_rng(3))
    with pytest.raises(InputError, match="no skin"):
        edit_skin(rgb, np.zeros_like(weight), SKIN1, SKIN1.scaled(2), 0.1, basis=None)
    with pytest.raises(InputError, match="shape"):
        edit_skin(rgb, weight[:10], SKIN1, SKIN1.scaled(2), 0.1, basis=None)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        edit_skin(rgb, weight * 2, SKIN1, SKIN1.scaled(2), 0.1, basis=None)


def test_cli_leaves_non_skin_codes_unchanged_in_the_png(tmp_path, capsys):
    rgb, weight = _scene(np.random.default_rng(4))
    src = tmp_path / "in.png"
    write_image(src, rgb, encoding="srgb8")
    mask = tmp_path / "mask.png"
    write_image(mask, np.repeat(weight[..., None], 3, axis=2), encoding="srgb8")
    out = tmp_path / "out.png"
    rc = main(["translucency", str(src), "-o", str(out), "--source-psf", SKIN1.to_text(), "--scale", "2",
               "--pixel-mm", "0.1", "--mask", str(mask), "--components", str(tmp_path / "c")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "skin map:" in text and "basis:" in text and "noise:" in text and "delivered:" in text
    import cv2

    a, b = cv2.imread(str(src)), cv2.imread(str(out))
    np.testing.assert_array_equal(a[weight == 0], b[weight == 0])
    assert np.any(a[weight > 0] != b[weight > 0])
    assert read_image(tmp_path / "c" / "skin.tif").rgb.shape == rgb.shape


def test_cli_names_a_mask_of_the_wrong_size_and_an_image_without_skin(tmp_path, capsys):
    rgb, weight = _scene(np.random.default_rng(5))
    src = tmp_path / "in.png"
    write_image(src, rgb, encoding="srgb8")
    small = tmp_path / "small.png"
    write_image(small, np.ones((10, 10, 3)), encoding="srgb8")
    args = ["translucency", str(src), "-o", str(tmp_path / "o.png"), "--source-psf", SKIN1.to_text(), "--scale",
            "2", "--pixel-mm", "0.1"]
    assert main(args + ["--mask", str(small)]) == 1
    err = capsys.readouterr().err
    assert "small.png" in err and "size" in err
    blank = tmp_path / "blank.png"
    write_image(blank, np.zeros_like(rgb), encoding="srgb8")
    assert main(args + ["--mask", str(blank)]) == 1
    assert "no skin" in capsys.readouterr().err
    grey = tmp_path / "grey.png"
    write_image(grey, np.full((64, 64, 3), 0.3), encoding="srgb8")
    assert main(["translucency", str(grey), "-o", str(tmp_path / "g.png"), "--source-psf", SKIN1.to_text(),
                 "--scale", "2", "--pixel-mm", "0.1"]) == 1
    assert "no skin" in capsys.readouterr().err


def test_cli_basis_file_and_region(tmp_path, capsys):
    import json

    rgb, weight = _scene(np.random.default_rng(6))
    src = tmp_path / "in.png"
    write_image(src, rgb, encoding="srgb8")
    basis = tmp_path / "basis.json"
    basis.write_text(json.dumps({"melanin": [0.41, 0.36, 0.84], "hemoglobin": [0.30, 0.68, 0.67]}))
    args = ["translucency", str(src), "-o", str(tmp_path / "o.png"), "--source-psf", SKIN1.to_text(), "--scale",
            "2", "--pixel-mm", "0.1", "--mask", "all"]
    assert main(args + ["--basis", str(basis)]) == 0
    assert "given basis" in capsys.readouterr().out
    basis.write_text(json.dumps({"melanin": [0.41, 0.36]}))
    assert main(args + ["--basis", str(basis), "--overwrite"]) == 1
    assert '"melanin" must be three' in capsys.readouterr().err
    assert main(args + ["--region", "0,500,0,10", "--overwrite"]) == 1
    assert "--region" in capsys.readouterr().err


def test_cli_output_options_and_metadata(tmp_path, capsys):
    from PIL import Image

    rgb, weight = _scene(np.random.default_rng(7))
    src = tmp_path / "in.jpg"
    codes = np.round(np.clip(rgb, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
    Image.fromarray(codes).save(src, quality=92, comment=b"taken by the lab")
    args = ["translucency", str(src), "--source-psf", SKIN1.to_text(), "--scale", "2", "--pixel-mm", "0.1",
            "--mask", "all"]
    out = tmp_path / "out.jpg"
    assert main(args + ["-o", str(out), "--jpeg-quality", "80", "--jpeg-subsampling", "4:4:4"]) == 0
    assert "JPEG chroma" not in capsys.readouterr().out  # 4:2:0 input says so; a 4:4:4 save is not that
    from PIL import JpegImagePlugin

    with Image.open(out) as kept:
        assert kept.info.get("comment") == b"taken by the lab"
        assert JpegImagePlugin.get_sampling(kept) == 0  # 4:4:4
    assert main(args + ["-o", str(tmp_path / "o16.png"), "--bits", "16"]) == 0
    import cv2

    assert cv2.imread(str(tmp_path / "o16.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    for bad, words in ((["-o", str(tmp_path / "x.jpg"), "--jpeg-quality", "0"], "1..100"),
                       (["-o", str(tmp_path / "x.png"), "--jpeg-quality", "80"], "applies to JPEG"),
                       (["-o", str(tmp_path / "x.jpg"), "--bits", "16"], "8 bits")):
        assert main(args + bad) == 1
        assert words in capsys.readouterr().err


def test_a_close_up_looks_for_no_face():
    from labrig.retouch import prepare

    rgb, _ = _scene(np.random.default_rng(8))
    prep = prepare(rgb, "linear16", method="plain", pixel_mm=0.1, faces=None)  # 12 mm field of view
    assert prep.skin.faces == () and any("close-up" in n for n in prep.notes)


def test_a_session_with_pairs_of_several_samples_needs_sample(tmp_path, capsys):
    from labrig.session import create_session

    rgb, _ = _scene(np.random.default_rng(9))
    s = create_session(tmp_path / "s.h5", protocol="t", protocol_text="", operator="t", rig_toml="",
                       steps=["w", "a", "b"])
    s.add_sample("white", "reference")
    frames = lambda n: {"exposure_s": [0.01] * n, "gain": [1.0] * n, "black_level": [0.0] * n,  # noqa: E731
                        "white_level": [65535.0] * n, "timestamp": [0.0] * n, "polarizer_deg": [0.0] * n}
    raw = np.full((2,) + rgb.shape[:2], 20000, np.uint16)
    s.begin_step("w")
    s.add_capture("white", raw, frames(2), sample="white", step="w",
                  attrs={"bayer": "RGGB", "pixel_mm": 0.05, "analyzer": ["parallel", "crossed"]})
    s.finish_step("w")
    for step, name in (("a", "left"), ("b", "right")):
        s.add_sample(name, "subject")
        s.begin_step(step)
        s.add_capture("pair", (raw * 0.5).astype(np.uint16), frames(2), sample=name, step=step,
                      attrs={"bayer": "RGGB", "pixel_mm": 0.05})
        s.finish_step(step)
    s.set_calibration("polarizer", {"extinction": 0.002})
    s.close()
    args = ["translucency", str(tmp_path / "s.h5"), "-o", str(tmp_path / "o.tif"), "--source-psf", SKIN1.to_text(),
            "--scale", "2", "--mask", "all", "--method", "plain"]
    assert main(args) == 1
    assert "left, right" in capsys.readouterr().err
    assert main(args + ["--sample", "right"]) == 0
    assert "of sample right" in capsys.readouterr().out
    assert main(args + ["--sample", "nobody", "--overwrite"]) == 1
    assert "holds pairs of left, right" in capsys.readouterr().err


def test_jnd_edits_survive_the_mean_restoration():
    """A JND edit moves the skin's mean colour by design; only the change's own drift is undone."""
    from labrig.analysis.translucency import Edits

    rgb, weight = _scene(np.random.default_rng(10))
    plain = edit_skin(rgb, weight, SKIN1, SKIN1.scaled(2), 0.1, basis=B_DEFAULT, density_noise=0.005)
    edited = edit_skin(rgb, weight, SKIN1, SKIN1.scaled(2), 0.1, basis=B_DEFAULT, density_noise=0.005,
                       edits=Edits(melanin=5.0))
    on = weight > 0
    jnd = edited.change.jnd
    factor = np.exp(-jnd.density("melanin", 5.0) * B_DEFAULT[:, 0])
    np.testing.assert_allclose(edited.image[on].mean(axis=0), plain.image[on].mean(axis=0) * factor, rtol=1e-9)
    assert np.all(factor < 0.99)  # more melanin darkens every channel


def test_a_given_basis_is_described_as_given():
    from labrig.retouch import prepare

    rgb, weight = _scene(np.random.default_rng(11))
    prep = prepare(rgb, "linear16", basis=((0.41, 0.36, 0.84), (0.30, 0.68, 0.67)), mask=weight, faces=())
    assert prep.basis is not None and prep.basis.describe().startswith("given basis")


def test_a_singular_basis_is_an_input_error_not_a_linalg_error():
    rgb, weight = _scene(np.random.default_rng(5))
    b = np.array(B_DEFAULT, dtype=float)
    b[:, 1] = b[:, 0]  # b_H = b_M: no inverse (numpy's LinAlgError reached the app as a 500)
    with pytest.raises(InputError, match="singular"):
        edit_skin(rgb, weight, SKIN1, SKIN1.scaled(2.0), 0.1, basis=b, density_noise=0.005)
