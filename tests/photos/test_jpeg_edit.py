"""Issue 16, item 4: the edit of a JPEG is regularized by its own noise model (tables, chroma subsampling), and it
degrades gracefully when sharpening: never wilder on the skin than the plain method, the change still delivered where
the signal is above the noise. Non-JPEG input keeps the white noise level."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from labrig.analysis.channel_psf import as_transfers
from labrig.analysis.skin_edit import MAX_GAIN, edit_skin, regularization_noise
from labrig.analysis.translucency import parse_psf_spec
from labrig.errors import InputError
from labrig.imageio import read_image
from labrig.retouch import basis_matrix, prepare, retouch
from labrig.ui import photos

PIL = pytest.importorskip("PIL.Image")
pytestmark = pytest.mark.skipif("astronaut" not in photos.available(), reason="scikit-image not installed")


@pytest.fixture(scope="module")
def jpeg75(tmp_path_factory):
    codes = np.asarray(PIL.open(photos.photo_path("astronaut")).convert("RGB"))
    p = tmp_path_factory.mktemp("jpeg") / "astronaut.jpg"
    PIL.fromarray(codes).save(p, "JPEG", quality=75, subsampling="4:2:0")
    return read_image(p)


def _scores(x, y, face):
    c0, c1 = photos.codes8(x), photos.codes8(y)
    clip = float(np.mean(np.any(y > 1, 2) & ~np.any(x >= 1, 2) | np.any(y < 0, 2)))
    return photos.psnr(c1[face], c0[face]), photos.fine_detail(c1, face) / photos.fine_detail(c0, face), clip


def test_sharpening_a_jpeg_is_not_wilder_than_plain(jpeg75):
    x = jpeg75.rgb
    face = photos.region_mask(x.shape[:2], photos.PHOTOS["astronaut"].face, cut=photos.PHOTOS["astronaut"].face_cut)
    src = parse_psf_spec(photos.SOURCE_PSF)
    p = photos.PIXEL_MM
    prep = prepare(x, jpeg75.encoding, pixel_mm=p, chroma_subsampling=jpeg75.chroma_subsampling, jpeg=jpeg75.jpeg)
    assert prep.jpeg_noise is not None and prep.jpeg_noise.subsampled
    assert any("JPEG noise per spatial frequency" in n for n in prep.notes)
    res = retouch(prep, src, src.scaled(0.5), p)
    assert res.report["noise_model"] == "JPEG per frequency, chroma subsampled"
    white = retouch(dataclasses.replace(prep, jpeg_noise=None), src, src.scaled(0.5), p)
    assert white.report["noise_model"] == "white"
    assert float(np.max(np.abs(res.image - white.image))) > 1e-3  # the model is what regularizes
    plain_prep = prepare(x, jpeg75.encoding, method="plain", pixel_mm=p, jpeg=None)
    plain = retouch(plain_prep, src, src.scaled(0.5), p)  # the plain per-channel method as it was
    s_jpeg, s_plain = _scores(x, res.image, face), _scores(x, plain.image, face)
    # measured with the change's kernel (issue 16, item 4 review), before it in brackets (a kernel that blurred)
    assert s_jpeg[0] >= s_plain[0] + 3.0  # PSNR to the input (30.7 against 21.9 dB [30.2 against 22.1])
    assert s_jpeg[1] <= s_plain[1]  # high-frequency gain (1.06 against 4.1 [0.18 against 2.8])
    assert s_jpeg[2] <= s_plain[2]  # new clipping (0.09 % against 0.41 % [0.05 % against 0.40 %])
    # delivered where the signal is above the noise: the lowest band of the changed part of G's density on the cheeks
    b = basis_matrix(prep.basis)
    box = (slice(110, 136), slice(192, 256))
    with np.errstate(divide="ignore"):
        d_in = -np.log(np.clip(x, 1e-6, None) / prep.skin.white)[box]
        d_out = -np.log(np.clip(res.image, 1e-6, None) / prep.skin.white)[box]
    cm = d_in @ np.linalg.inv(b)[0]
    v_in, v_out = d_in[..., 1] - b[1, 0] * cm, d_out[..., 1] - b[1, 0] * cm
    win = np.hanning(v_in.shape[0])[:, None] * np.hanning(v_in.shape[1])[None, :]
    fa, fb = (np.fft.fft2((v - v.mean()) * win) for v in (v_in, v_out))
    fr = np.hypot(np.fft.fftfreq(v_in.shape[0])[:, None], np.fft.fftfreq(v_in.shape[1])[None, :])
    band = (fr > 0) & (fr < 0.0625)
    delivered = float(np.mean((fb[band] * fa[band].conj()).real) / np.mean(np.abs(fa[band]) ** 2))
    f_mm = float(fr[band].mean()) / p
    s_k, t_k = as_transfers(src)[1], as_transfers(src.scaled(0.5))[1]
    nominal = min(float(t_k(np.array(f_mm)) / s_k(np.array(f_mm))), MAX_GAIN)
    assert nominal > 1.02 and delivered == pytest.approx(nominal, rel=0.25)


def _astronaut_jpeg(tmp_path, quality: int):
    codes = np.asarray(PIL.open(photos.photo_path("astronaut")).convert("RGB"))
    p = tmp_path / f"astronaut_q{quality}.jpg"
    PIL.fromarray(codes).save(p, "JPEG", quality=quality, subsampling="4:2:0")
    return read_image(p)


#: Radial bands (cycles/px) of the delivered-gain test: as the review measured them.
BANDS = ((0.0, 0.0625), (0.0625, 0.125), (0.125, 0.25), (0.25, 0.5))


@pytest.mark.parametrize("quality", [30, 75, 95])
def test_sharpening_delivers_the_change_never_its_opposite(tmp_path, quality):
    """Per band of the changed part of G's and B's density (hemoglobin and shading: the density less b_M c_M) on the
    cheeks, the delivered gain (cross-spectrum of output and input over the input's power) against the nominal
    min(H_t / H_s, max_gain) weighted by the input's power in the band. Sharpening must never blur: where the
    nominal gain is > 1 the delivered one is >= 1 - 0.05 (the kernel tends to the identity where the JPEG model's
    noise dominates, never below it) and <= the nominal + 0.05; where the model's S/N ((input power - noise) /
    noise) is >= 4 at least half the change is delivered (a Wiener gain S/(S+N) gives 4/5 of it; the band's
    window leakage and the model's 0.65-1.6 accuracy take the rest). The kernel of 8b9ee22 delivered 0.84, 0.65,
    0.27, 0.17 (G, q30) and 0.54, 0.06 in the top bands at q75: it blurred the face when asked to sharpen."""
    img = _astronaut_jpeg(tmp_path, quality)
    x, p = img.rgb, photos.PIXEL_MM
    src = parse_psf_spec(photos.SOURCE_PSF)
    tgt = src.scaled(0.5)
    prep = prepare(x, img.encoding, pixel_mm=p, chroma_subsampling=img.chroma_subsampling, jpeg=img.jpeg)
    assert prep.jpeg_noise is not None
    y = retouch(prep, src, tgt, p).image
    b = basis_matrix(prep.basis)
    box = (slice(110, 136), slice(192, 256))
    with np.errstate(divide="ignore"):
        d_in = -np.log(np.clip(x, 1e-6, None) / prep.skin.white)[box]
        d_out = -np.log(np.clip(y, 1e-6, None) / prep.skin.white)[box]
    cm = d_in @ np.linalg.inv(b)[0]
    win = np.hanning(d_in.shape[0])[:, None] * np.hanning(d_in.shape[1])[None, :]
    fr = np.hypot(np.fft.fftfreq(d_in.shape[0])[:, None], np.fft.fftfreq(d_in.shape[1])[None, :])
    n_win = d_in[..., 0].size * float(np.mean(win**2))  # per-pixel normalization of a windowed periodogram
    checked = 0
    for k in (1, 2):
        v_in, v_out = d_in[..., k] - b[k, 0] * cm, d_out[..., k] - b[k, 0] * cm
        fa, fb = (np.fft.fft2((v - v.mean()) * win) for v in (v_in, v_out))
        vec = np.array([0.0, b[k, 1], 1.0])
        noise_pw = np.einsum("a,nab,b->n", vec, prep.jpeg_noise.component_cov(b), vec)
        s_k, t_k = as_transfers(src)[k], as_transfers(tgt)[k]
        for lo, hi in BANDS:
            m = (fr > lo) & (fr < hi)
            pw = np.abs(fa[m]) ** 2
            nominal = float(np.sum(np.minimum(t_k(fr[m] / p) / s_k(fr[m] / p), MAX_GAIN) * pw) / np.sum(pw))
            delivered = float(np.sum((fb[m] * fa[m].conj()).real) / np.sum(pw))
            noise = float(np.mean(np.interp(fr[m], prep.jpeg_noise.f_px, noise_pw)))
            snr = (float(np.mean(pw)) / n_win - noise) / noise
            assert nominal > 1.1
            where = f"q{quality} channel {k} band {lo}-{hi} cycle/px (S/N {snr:.1f})"
            assert 0.95 <= delivered <= nominal + 0.05, (where, delivered, nominal)
            if snr >= 4:
                assert delivered - 1 >= 0.5 * (nominal - 1), (where, delivered, nominal)
                checked += 1
    assert checked >= (2 if quality >= 75 else 0)  # q75 and q95: the lowest band of both channels is above 4


def test_png_keeps_the_white_level(tmp_path):
    codes = np.asarray(PIL.open(photos.photo_path("astronaut")).convert("RGB"))[::2, ::2].copy()
    p = tmp_path / "a.png"
    PIL.fromarray(codes).save(p)
    img = read_image(p)
    assert img.jpeg is None
    prep = prepare(img.rgb, img.encoding, pixel_mm=0.5, jpeg=img.jpeg)
    assert prep.jpeg_noise is None
    src = parse_psf_spec(photos.SOURCE_PSF)
    res = retouch(prep, src, src.scaled(0.5), 0.5)
    ref = edit_skin(prep.rgb, prep.skin, src, src.scaled(0.5), 0.5, basis=basis_matrix(prep.basis),
                    density_noise=prep.density_noise)
    assert np.array_equal(res.image, ref.image) and res.report["noise_model"] == "white"


def test_regularization_noise_and_bad_input(jpeg75):
    dn = np.full((4, 4, 3), 0.01)
    assert regularization_noise(dn, (0, 4, 0, 4), np.ones((4, 4), bool)) == (pytest.approx(0.01),
                                                                            pytest.approx(0.01))
    with pytest.raises(InputError, match="JpegNoise"):
        regularization_noise(dn, (0, 4, 0, 4), np.ones((4, 4), bool), jpeg_noise="q75")
    with pytest.raises(InputError, match="JpegCoding"):
        prepare(jpeg75.rgb, jpeg75.encoding, pixel_mm=0.25, jpeg={"tables": 1})


def test_cli_reports_the_jpeg_model(jpeg75, tmp_path, capsys):
    from labrig.ui.cli import main

    out = tmp_path / "out.png"
    rc = main(["translucency", jpeg75.path, "-o", str(out), "--source-psf", photos.SOURCE_PSF, "--pixel-mm", "0.25",
               "--scale", "0.5"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "JPEG noise per spatial frequency" in text and "chroma 4:2:0" in text
