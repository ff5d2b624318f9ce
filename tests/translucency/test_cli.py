"""``labrig translucency`` end to end on image files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _labrig_testing.sessions import pair_session

from labrig import imageio
from labrig.analysis import translucency as T
from labrig.ui.cli import main

P = 0.05


@pytest.fixture
def skin_file(tmp_path, scenes):
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((96, 128), np.random.default_rng(20)), src, P)
    path = tmp_path / "skin.tif"
    imageio.write_image(path, dif, pixel_mm=P)
    return path, dif, src


def test_inline_source_and_scale_writes_result_and_components(skin_file, tmp_path, capsys):
    path, dif, src = skin_file
    out = tmp_path / "out.tif"
    rc = main(["translucency", str(path), "-o", str(out), "--source-psf", src.to_text(), "--scale", "1.5",
               "--components", str(tmp_path / "comp"), "--basis", "default", "--mask", "all"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "target: dipole" in text
    res = imageio.read_image(out)
    expect = T.change_translucency(imageio.read_image(path).rgb, None,
                                   T.separate_with_basis(imageio.read_image(path).rgb), src, src.scaled(1.5), P)
    np.testing.assert_allclose(res.rgb, np.clip(expect.image, 0, 1), atol=1.0 / 65535)
    for name in ("diffuse", "hemoglobin", "shading", "melanin"):
        assert (tmp_path / "comp" / f"{name}.tif").exists()


def test_json_target_and_srgb8_input(skin_file, tmp_path, capsys):
    path, dif, src = skin_file
    png = tmp_path / "skin.png"
    imageio.write_image(png, dif, encoding="srgb8")
    spec = tmp_path / "target.json"
    spec.write_text(json.dumps({"model": "dipole", "settings": {"n": 1.4},
                                "params": {"mua": [0.02, 0.1, 0.3], "musp": [0.5, 0.6, 0.7]}}))
    out = tmp_path / "out.png"
    rc = main(["translucency", str(png), "-o", str(out), "--source-psf", src.to_text(), "--target-psf", str(spec),
               "--pixel-mm", str(P), "--mask", "all"])  # ICA separation (labrig.analysis.separation), the default
    assert rc == 0
    assert "separation: ICA" in capsys.readouterr().out
    assert imageio.read_image(out).encoding == "srgb8"


def test_blind_source_is_estimated_and_printed(skin_file, tmp_path, capsys):
    path, _, _ = skin_file
    rc = main(["translucency", str(path), "-o", str(tmp_path / "b.tif"), "--scale", "1.3",
               "--blind-family", "gaussian"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "blind PSF estimate" in text and "--source-psf gaussian:sigma_mm=" in text


def test_errors_are_reported_not_raised(skin_file, tmp_path, capsys):
    path, _, src = skin_file
    png = tmp_path / "noscale.png"
    imageio.write_image(png, np.full((16, 16, 3), 0.3), encoding="srgb8")
    assert main(["translucency", str(png), "-o", str(tmp_path / "o.png"), "--scale", "2"]) == 1
    assert "--pixel-mm" in capsys.readouterr().err
    assert main(["translucency", str(path), "-o", str(tmp_path / "o.tif"), "--source-psf", "dipole:mua=1",
                 "--scale", "2"]) == 1
    assert "--source-psf" in capsys.readouterr().err
    assert main(["translucency", str(path), "-o", str(tmp_path / "o.tif"), "--source-psf", src.to_text(),
                 "--scale", "-1"]) == 1


def test_session_pair_input_is_split_and_normalized(tmp_path, scenes, capsys):
    from labrig.ui.commands.translucency import _load_session

    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((48, 64), np.random.default_rng(21)), src, P)
    white = np.array([4.0e6, 3.5e6, 3.0e6])  # counts/s of the white reference's diffuse part
    spec = np.zeros_like(dif)
    spec[10:20, 10:30] = 0.3
    path = tmp_path / "s.h5"
    pair_session(path, dif * white, spec * white, white, eps=0.002)
    d, s, pixel, usable, centred, sensor = _load_session(str(path), None)
    assert sensor is None  # no camera calibration in the session
    assert centred is None  # only asked for by an ICA separation
    assert usable is None  # nothing saturated
    assert pixel == pytest.approx(P)
    np.testing.assert_allclose(d, dif, atol=2e-3)  # 16-bit rounding of ~4e4 counts
    np.testing.assert_allclose(s, spec, atol=2e-3)
    out = tmp_path / "o.tif"
    assert main(["translucency", str(path), "-o", str(out), "--source-psf", src.to_text(), "--scale", "1.2"]) == 0
    assert "1 PP/PS pair" in capsys.readouterr().out
    assert imageio.read_image(out).rgb.shape == dif.shape


def test_psf_fit_read_from_session(tmp_path, scenes, capsys):
    from labrig.session import create_session
    from labrig.ui.commands.translucency import _spec_from_session

    path = tmp_path / "fits.h5"
    s = create_session(path, protocol="t", protocol_text="", operator="t", rig_toml="", steps=["psf"])
    s.add_sample("P050", "phantom")
    s.begin_step("psf")
    name = s.add_capture("psf", np.zeros((1, 8, 8), np.uint16), {"exposure_s": [0.1], "gain": [1.0],
                         "timestamp": [0.0], "black_level": [0.0], "white_level": [4095.0]}, sample="P050",
                         step="psf", attrs={"bayer": "RGGB", "pixel_mm": 0.05})
    s.finish_step("psf")
    mua, musp = (0.03, 0.17, 0.48), (0.74, 0.88, 1.01)
    for k, ch in enumerate("RGB"):
        s.write_analysis(f"psf/{name}/{ch}/dipole", {"r_mm": np.arange(3.0)},
                         {"model": "dipole", "param_names": ["mua", "musp"], "settings_json": '{"n": 1.4}',
                          "mua_median": mua[k], "musp_median": musp[k]}, sources=[name], fingerprint=f"f{ch}")
    s.close()
    spec = _spec_from_session(f"{path}:P050", "--source-psf")
    assert spec == T.parse_psf_spec("dipole:n=1.4:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01")
    with pytest.raises(Exception, match="no PSF capture"):
        _spec_from_session(f"{path}:nobody", "--source-psf")


def test_pair_images_centres_bayer_superpixels_on_request(tmp_path, scenes):
    """Each raw tile of this session holds one RGB value; ``centre=True`` reads R and B as sampled off
    the tile centre and moves them there (exactly :func:`centre_binned`), and names the filters."""
    from labrig.analysis.bayer import centre_binned, centring_filters
    from labrig.pipeline import pair_images
    from labrig.session import open_session

    dif = scenes.render(scenes.latent_maps((48, 64), np.random.default_rng(22)), T.parse_psf_spec(scenes.SKIN1), P)
    white = np.array([4.0e6, 3.5e6, 3.0e6])
    path = tmp_path / "s.h5"
    pair_session(path, dif * white, 0 * dif, white, eps=0.002)
    with open_session(path) as s:
        (cap,) = s.captures(kind="pair")
        plain = pair_images(s, cap)
        centred = pair_images(s, cap, centre=True)
    assert plain.noise_filters is None
    np.testing.assert_allclose(plain.diffuse, dif, atol=2e-3)  # 16-bit rounding of ~4e4 counts
    np.testing.assert_allclose(centred.diffuse, centre_binned(dif, "RGGB")[0], atol=2e-3)
    np.testing.assert_array_equal(centred.diffuse[..., 1], plain.diffuse[..., 1])  # green stays
    assert np.abs(centred.diffuse - plain.diffuse)[..., 0].max() > 5e-3  # R really moved
    assert centred.noise_filters is not None
    for got, want in zip(centred.noise_filters, centring_filters("RGGB"), strict=True):
        for (k0, w), (k1, v) in zip(got, want, strict=True):
            assert k0 == k1 and np.array_equal(w, v)


def test_session_ica_basis_comes_from_centred_superpixels(tmp_path, scenes, capsys):
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((96, 128), np.random.default_rng(23)), src, P)
    white = np.array([4.0e6, 3.5e6, 3.0e6])
    path = tmp_path / "s.h5"
    pair_session(path, dif * white, 0 * dif, white, eps=0.002)
    out = tmp_path / "o.tif"
    assert main(["translucency", str(path), "-o", str(out), "--source-psf", src.to_text(), "--scale", "1.2",
                 "--method", "components", "--basis", "ica", "--mask", "all"]) == 0
    text = capsys.readouterr().out
    assert "separation: ICA estimate" in text  # estimated (on the centred superpixels), maps on the plain ones
    assert "separation: ICA basis" in text or "exceeds 1 deg" in text or "unphysical" in text  # the policy said
    assert imageio.read_image(out).rgb.shape == dif.shape


def test_pair_images_masks_where_the_white_reference_saturated(tmp_path, scenes):
    from labrig.pipeline import pair_images
    from labrig.session import open_session

    dif = scenes.render(scenes.latent_maps((48, 64), np.random.default_rng(24)), T.parse_psf_spec(scenes.SKIN1), P)
    white = np.full(dif.shape, 4.0e6)
    white[5, 7, 1] = 13_087_000.0  # 100 + rate x 0.01 s / 2 (each analyzer frame) = 65535: the white level
    path = tmp_path / "s.h5"
    pair_session(path, dif * 4.0e6, 0 * dif, white, eps=0.002)
    with open_session(path) as s:
        (cap,) = s.captures(kind="pair")
        for centre in (False, True):
            pi = pair_images(s, cap, centre=centre)
            assert not pi.valid[5, 7]
            assert pi.valid.sum() >= pi.valid.size - (1 if not centre else 64)


def test_outputs_never_replace_an_input_and_existing_files_need_overwrite(skin_file, tmp_path, capsys):
    path, _, src = skin_file
    original = path.read_bytes()
    base = ["--source-psf", src.to_text(), "--scale", "1.5", "--basis", "default"]
    link = tmp_path / "link.tif"
    link.symlink_to(path)
    hard = tmp_path / "hard.tif"
    hard.hardlink_to(path)
    for out in (path, link, hard):  # the input itself, a symbolic link to it, a hard link to it
        assert main(["translucency", str(path), "-o", str(out), *base, "--overwrite"]) == 1
        assert "is also an input" in capsys.readouterr().err
    comp = tmp_path / "comp"
    comp.mkdir()
    inside = comp / "diffuse.tif"
    inside.write_bytes(original)
    assert main(["translucency", str(inside), "-o", str(tmp_path / "x.tif"), *base, "--components",
                 str(comp), "--overwrite"]) == 1
    assert "--components" in capsys.readouterr().err
    out = tmp_path / "out.tif"
    out.write_bytes(b"keep me")
    assert main(["translucency", str(path), "-o", str(out), *base]) == 1
    assert "--overwrite" in capsys.readouterr().err and out.read_bytes() == b"keep me"
    assert main(["translucency", str(path), "-o", str(out), *base, "--overwrite"]) == 0
    assert path.read_bytes() == original and inside.read_bytes() == original
    assert main(["translucency", str(path), "-o", str(tmp_path / "o2.tif"), *base, "--pixel-mm", "0"]) == 1
    err = capsys.readouterr().err
    assert "--pixel-mm must be the pixel pitch" in err and "carries no pixel scale" not in err


def test_output_that_is_the_session_or_psf_file_is_refused(tmp_path, scenes, capsys):
    spec = tmp_path / "target.json"
    spec.write_text(json.dumps({"model": "dipole", "settings": {"n": 1.4},
                                "params": {"mua": [0.02, 0.1, 0.3], "musp": [0.5, 0.6, 0.7]}}))
    img = tmp_path / "in.tif"
    imageio.write_image(img, np.full((16, 16, 3), 0.3), pixel_mm=P)
    assert main(["translucency", str(img), "-o", str(spec), "--source-psf", str(spec), "--scale", "2",
                 "--overwrite"]) == 1
    assert "is also an input" in capsys.readouterr().err
    sess = tmp_path / "s.h5"
    sess.write_bytes(b"not really")
    assert main(["translucency", str(sess), "-o", str(sess), "--scale", "2", "--overwrite"]) == 1
    assert "is also an input" in capsys.readouterr().err and sess.read_bytes() == b"not really"
