"""Issue 16, item 4: the noise a bilinear Bayer demosaic leaves (analysis/photo_noise.py, eq. 2): a mosaic of white
noise demosaiced has the spectrum rho s^2 |H|^2 per channel, in closed form; the mosaic's signature is found and the
raw noise read on each channel's own lattice."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from labrig.analysis import photo_noise as pn
from labrig.errors import InputError

H_RB = np.outer([0.5, 1.0, 0.5], [0.5, 1.0, 0.5])
H_G = np.array([[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]])


def _demosaic(raw: np.ndarray, r_phase: tuple[int, int], mode: str = "wrap") -> np.ndarray:
    """Bilinear demosaic written out here: each channel's samples (zeros elsewhere) convolved with its kernel."""
    ri, rj = r_phase
    masks = np.zeros((3,) + raw.shape, bool)
    masks[0, ri::2, rj::2] = True
    masks[2, 1 - ri::2, 1 - rj::2] = True
    masks[1] = ~(masks[0] | masks[2])
    return np.stack([ndimage.convolve(np.where(masks[k], raw, 0.0), (H_RB, H_G, H_RB)[k], mode=mode)
                     for k in range(3)], -1)


def test_spectrum_of_demosaiced_white_noise_is_the_closed_form():
    rng = np.random.default_rng(3)
    n, reps, s = 128, 60, np.array([2.0, 3.0, 5.0])
    pw = np.zeros((n, n, 3))
    var = np.zeros(3)
    for _ in range(reps):
        raw = rng.standard_normal((n, n, 3)) * s  # each site keeps the channel it samples
        ch = np.stack([_demosaic(raw[..., k], (0, 0))[..., k] for k in range(3)], -1)
        pw += np.abs(np.fft.fft2(ch, axes=(0, 1))) ** 2 / n**2 / reps
        var += np.var(ch, axis=(0, 1)) / reps
    # per-pixel variance: R and B 9/16 s^2 (a sample, two 2-averages, one 4-average), G 5/8 s^2
    np.testing.assert_allclose(var, s**2 * np.array([9 / 16, 5 / 8, 9 / 16]), rtol=0.03)
    f, cov, kept = pn.demosaic_code_spectrum(s, nbins=24, nf=n, rounding=0.0)
    w = np.fft.fftfreq(n)
    fr = np.hypot(w[:, None], w[None, :]).ravel()
    idx = np.clip(np.searchsorted(np.linspace(0, math.sqrt(0.5), 25), fr, side="right") - 1, 0, 23)
    cnt = np.bincount(idx, minlength=24)
    for k in range(3):
        meas = np.bincount(idx, weights=pw[..., k].ravel(), minlength=24)[cnt > 0] / cnt[cnt > 0]
        big = cov[:, k, k] > 0.05 * cov[0, k, k]
        np.testing.assert_allclose(meas[big], cov[big, k, k], rtol=0.08)
    assert cov[0, 0, 0] == pytest.approx(4 * s[0] ** 2 * 0.25 * 4, rel=0.15)  # 4 s^2 near DC for R (rho |H(0)|^2)
    np.testing.assert_allclose(cov[:, 0, 1], 0.0)  # channels from disjoint sites: uncorrelated
    np.testing.assert_allclose(kept, 1.0)


@pytest.mark.parametrize("r_phase", [(0, 0), (0, 1), (1, 0), (1, 1)])
def test_the_mosaic_is_found_and_its_raw_noise_read(r_phase):
    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[0:240, 0:300]
    base = 120.0 + 20.0 * np.sin(xx / 40.0) * np.cos(yy / 55.0)  # a smooth scene
    raw = base + 6.0 * rng.standard_normal(base.shape)
    img = np.round(_demosaic(raw, r_phase, mode="reflect"))  # 8-bit output: rounded
    found = pn.bayer_raw_sigma(img)
    assert found is not None
    assert found.r_phase == r_phase and found.b_phase == (1 - r_phase[0], 1 - r_phase[1])
    np.testing.assert_allclose(found.raw_sigma, 6.0, rtol=0.06)
    # the white estimate reads the low-passed noise far below the truth (what this model mends)
    assert np.all(pn.estimate_code_sigma(img)[[0, 2]] < 0.2 * 6.0 * 0.75)
    np.testing.assert_allclose(found.pixel_sigma(), 6.0 * np.sqrt([9 / 16, 5 / 8, 9 / 16]), rtol=0.06)


def test_no_mosaic_in_white_noise_nor_in_a_quantized_smooth_image():
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:200, 0:200]
    base = 120.0 + 20.0 * np.sin(xx / 40.0)
    assert pn.bayer_raw_sigma(base[..., None] + 4.0 * rng.standard_normal((200, 200, 3))) is None
    assert pn.bayer_raw_sigma(np.round(np.repeat(base[..., None], 3, 2) + 0.3 * rng.standard_normal((200, 200, 3)))) \
        is None


def test_demosaic_density_noise_is_the_code_spectrum_through_the_srgb_gain():
    lev = np.array([0.4, 0.25, 0.2])
    jn = pn.demosaic_density_noise((6.0, 5.0, 7.0), lev, nbins=24)
    _, cov, _ = pn.demosaic_code_spectrum((6.0, 5.0, 7.0), nbins=24)
    g = pn.srgb8_gain(lev[None, None])[0, 0]
    np.testing.assert_allclose(jn.cov_array(), cov * np.outer(g, g)[None], rtol=1e-12)
    assert jn.kind == "demosaic" and not jn.subsampled


def test_bad_input_names_it():
    with pytest.raises(InputError) as e:
        pn.bayer_raw_sigma(np.zeros((10, 10)))
    assert e.value.name == "values"
    with pytest.raises(InputError) as e:
        pn.bayer_raw_sigma(np.zeros((40, 40, 3)), np.ones((30, 30), bool))
    assert e.value.name == "where"
    with pytest.raises(InputError) as e:
        pn.demosaic_code_spectrum((1.0, -1.0, 1.0))
    assert e.value.name == "raw_sigma"
    with pytest.raises(InputError) as e:
        pn.demosaic_density_noise((1.0, 1.0, 1.0), np.array([0.0, 0.2, 0.3]))
    assert e.value.name == "level"


def test_prepare_models_a_demosaiced_photo_per_frequency():
    """labrig's path (labrig.retouch.prepare) on a bilinearly demosaiced 8-bit photo with high-ISO noise: the mosaic
    is found on the skin, its noise per pixel is eq. (2)'s, and the edit is regularized by it."""
    from _labrig_testing.benches import load_bench

    from labrig.retouch import prepare

    bench = load_bench("real_images")
    clean, truth = bench.tone_scene(0.6, np.random.default_rng(6), (240, 300))
    x, _ = bench.degraded_input(clean, "+ ISO 1600 noise", np.random.default_rng(7))
    prep = prepare(x, "srgb8", method="plain", pixel_mm=0.25, faces=())
    assert prep.jpeg_noise is not None and prep.jpeg_noise.kind == "demosaic"
    assert any("Bayer mosaic" in n for n in prep.notes)
    assert np.all(prep.code_sigma > 4.5)  # the white estimate read R and B at 0.49 code; the truth is 5.7-6.9
    from labrig.analysis.translucency import parse_psf_spec
    from labrig.retouch import retouch
    from labrig.ui import photos

    src = parse_psf_spec(photos.SOURCE_PSF)
    assert retouch(prep, src, src.scaled(0.5), 0.25).report["noise_model"] == "demosaic per frequency"
    # no mosaic on the same face without one (8-bit): the white estimate as before
    clean8 = bench.degrade(clean, "8-bit")
    assert prepare(clean8, "srgb8", method="plain", pixel_mm=0.25, faces=()).jpeg_noise is None


def test_a_sharpening_kernel_keeps_its_far_band_under_a_demosaics_noise():
    """The change kernel's band cut (analysis/kernels.py, _noise_band) drops only what attenuates: with a demosaic's
    noise, whose model falls to the rounding near Nyquist (eq. 2), a x0.5 sharpening kernel (K >= 1, the identity
    where noise dominates) keeps every frequency (cut, it removed the maps' content beyond 0.58 cycle/px), while a
    x2 blur under the same noise is still cut where its output falls under BAND_TAIL_SIGMA of the noise."""
    from labrig.analysis import kernels
    from labrig.analysis.spectra import PowerLaw
    from labrig.analysis.translucency import parse_psf_spec

    p, n = 0.25, 256
    src = parse_psf_spec("dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01")
    hs = src.transfers()[2]  # blue: the shortest kernel, the widest band
    jn = pn.demosaic_density_noise((8.0, 8.0, 8.0), np.array([0.3, 0.2, 0.15]))
    noise = jn.channel_spectrum(2, 0.15, p)
    assert noise(np.array([0.5 / p]))[0] < 0.01 * noise(np.array([0.0]))[0]  # the model's tail: the rounding
    nsr = PowerLaw(amplitude=1e-6, beta=3.0)
    df, f_max = 1.0 / (32 * n * p), float(np.hypot(0.5 / p, 0.5 / p))
    f_tab = np.arange(int(np.ceil(f_max / df)) + 2) * df
    kernels.clear_cache()
    sharp_t = src.scaled(0.5).transfers()[2]
    sharp = kernels.kernel_table(hs, sharp_t, nsr, noise, df, f_max)
    full = kernels.wiener_kernel(f_tab, hs, sharp_t, kernels.wiener_lambda(nsr, noise, f_tab))
    assert np.all(full >= 1.0)
    np.testing.assert_array_equal(sharp, full)  # nothing cut
    blur_t = src.scaled(2.0).transfers()[2]
    blur = kernels.kernel_table(hs, blur_t, nsr, noise, df, f_max)
    kept = np.flatnonzero(blur)
    assert kept[-1] < f_tab.size - 1  # a real cut of the blur
    np.testing.assert_array_equal(blur[: kept[-1] + 1], kernels.wiener_kernel(
        f_tab[: kept[-1] + 1], hs, blur_t, kernels.wiener_lambda(nsr, noise, f_tab[: kept[-1] + 1])))


def test_the_apps_edit_cache_gives_the_cli_edit_of_a_demosaiced_photo():
    """The app's SkinEditCache (analysis/edit_cache.py) on a demosaiced ISO 1600 photo takes the prepared demosaic
    noise as ``labrig translucency`` does: its edits equal retouch's (edit_skin's) to rounding, for a sharpening, a
    JND edit and a blur, and they differ from the white level's (the model is what regularizes)."""
    from _labrig_testing.benches import load_bench

    from labrig.analysis.edit_cache import SkinEditCache
    from labrig.analysis.translucency import Edits, parse_psf_spec
    from labrig.retouch import basis_matrix, prepare, retouch
    from labrig.ui import photos

    bench = load_bench("real_images")
    clean, _ = bench.tone_scene(1.8, np.random.default_rng(18), (160, 200))
    x, _ = bench.degraded_input(clean, "+ ISO 1600 noise", np.random.default_rng(7))
    p = 0.25
    prep = prepare(x, "srgb8", pixel_mm=p, faces=(), basis="default")
    assert prep.jpeg_noise is not None and prep.jpeg_noise.kind == "demosaic"
    src = parse_psf_spec(photos.SOURCE_PSF)
    b = basis_matrix(prep.basis)
    ec = SkinEditCache(prep.rgb, prep.skin, src, p, density_noise=prep.density_noise, jpeg_noise=prep.jpeg_noise)
    try:
        for k, ed in ((0.5, None), (0.5, Edits(hemoglobin=2.0)), (2.0, None)):
            ref = retouch(prep, src, src.scaled(k), p, edits=ed).image
            got = ec.edit(b, src.scaled(k), edits=ed)
            assert float(np.max(np.abs(got - ref))) <= 1e-12 * float(np.max(np.abs(ref)))
            if k == 0.5 and ed is None:
                white = retouch(prep, src, src.scaled(k), p, noise=prep.median_noise()).image
                assert float(np.max(np.abs(white - ref))) > 1e-3
    finally:
        ec.close()


def test_cli_says_it_found_the_mosaic(tmp_path, capsys):
    """``labrig translucency`` on a demosaiced ISO 1600 PNG prints the per-pixel noise of eq. (2) (not the white
    estimate's 0.5 code on R and B) and a note naming the mosaic, the photosites' noise and what regularizes."""
    from _labrig_testing.benches import load_bench
    from PIL import Image

    from labrig.ui import photos
    from labrig.ui.cli import main

    bench = load_bench("real_images")
    clean, _ = bench.tone_scene(0.6, np.random.default_rng(6), (240, 300))
    codes = bench.camera(clean, noise=True, sharpen=False, rng=np.random.default_rng(7), iso_gain=bench.HIGH_ISO_GAIN)
    path = tmp_path / "iso1600.png"
    Image.fromarray(codes).save(path)
    rc = main(["translucency", str(path), "-o", str(tmp_path / "out.png"), "--source-psf", photos.SOURCE_PSF,
               "--pixel-mm", "0.25", "--scale", "0.5"])
    assert rc == 0
    text = capsys.readouterr().out
    line = next(t for t in text.splitlines() if t.startswith("noise:"))
    assert all(float(v) > 4.5 for v in line.split(":")[1].split("codes")[0].split(","))
    note = next(t for t in text.splitlines() if "Bayer mosaic" in t)
    assert "photosites'" in note and "regularizes the edit" in note
