"""Issue 16, item 4: the bilinear demosaic's noise model (analysis/photo_noise.py eqs. 2 and 3, ``bayer_raw_sigma``)
on a camera closer to a real one than bench/real_images.py's ``camera`` (which demosaics the 8-bit sRGB codes): the
photosites' noise in linear light, the bilinear demosaic on the linear raw, then the camera's colour matrix
(camera RGB -> sRGB primaries, rows summing to 1), then the sRGB curve and 8 bits.

Without a colour matrix the signature survives the tone curve (locally affine) and eq. (2) holds. A colour matrix
mixes the other channels' demosaiced noise into each channel, so R's and B's operator no longer reads only the
rounding off their sampling lattice (R's phases 3.5, 1.7, 1.7, 1.0 codes against 2.0, 0.25, 0.25, 0.25 without
it, on this face) and eq. (2)'s test misses the mosaic. Before eq. (3) the white estimate then read 2.3 codes
against 11 true, and x0.5 with the component method sharpened that noise more than plain (fine detail x1.50
against x1.02; PSNR 32.7 against 37.3 dB; on dark skin, melanin 1.8: x2.03 against x1.13). Eq. (3) fits each tile
phase's reading to the raw channels' known profiles and finds the mixing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _labrig_testing.benches import load_bench
from scipy import ndimage

from labrig.analysis import photo_noise as pn
from labrig.errors import InputError

#: a camera colour matrix of the usual size (diagonal 1.6-1.8; rows sum to 1, so white stays white)
CCM = np.array([[1.8, -0.6, -0.2], [-0.25, 1.6, -0.35], [0.0, -0.6, 1.6]])
H_RB = np.outer([0.5, 1.0, 0.5], [0.5, 1.0, 0.5])
H_G = np.array([[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]])


def _masks(shape: tuple[int, int], r_phase: tuple[int, int]) -> np.ndarray:
    ri, rj = r_phase
    m = np.zeros((3,) + shape, bool)
    m[0, ri::2, rj::2] = True
    m[2, 1 - ri::2, 1 - rj::2] = True
    m[1] = ~(m[0] | m[2])
    return m


def _demosaic(raw: np.ndarray, r_phase: tuple[int, int], mode: str = "reflect") -> np.ndarray:
    """Bilinear demosaic written out here (Gunturk et al. 2005): raw (H, W, 3), each site keeping the channel it
    samples; each channel's samples (zeros elsewhere) convolved with its kernel."""
    m = _masks(raw.shape[:2], r_phase)
    return np.stack([ndimage.convolve(np.where(m[k], raw[..., k], 0.0), (H_RB, H_G, H_RB)[k], mode=mode)
                     for k in range(3)], -1)


def _camera(bench, clean: np.ndarray, ccm: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    """Linear RGB as read from the 8-bit sRGB file of ``clean`` (linear sRGB) taken at ISO 1600 (the bench's
    Poisson-Gaussian photosite noise, RGGB) through a bilinear demosaic on the linear raw and ``ccm``; ``rng`` None:
    the same path without the noise and without the rounding to 8 bits (the truth the noise is measured against)."""
    from labrig.imageio import linear_to_srgb, srgb_to_linear

    raw = np.clip(clean @ np.linalg.inv(ccm).T, 0.0, None)  # what the sensor saw, so that ccm gives clean back
    if rng is not None:
        full = bench.PHONE_FULL_WELL_E / bench.HIGH_ISO_GAIN
        e = raw * full
        raw = (e + np.sqrt(e) * rng.standard_normal(e.shape)
               + bench.PHONE_READ_NOISE_E * rng.standard_normal(e.shape)) / full
    dem = _demosaic(raw, (0, 0), mode="mirror")
    codes = np.clip(linear_to_srgb(np.clip(dem @ ccm.T, 0.0, 1.0)), 0.0, 1.0) * 255.0
    return codes if rng is None else srgb_to_linear(np.round(codes) / 255.0)


def _rows(ccm: np.ndarray, melanin: float = 0.6) -> tuple[dict, dict]:
    bench = load_bench("real_images")
    bench.degraded_input = lambda clean, how, rng: (_camera(bench, clean, ccm, rng), None)
    comp, plain = bench.degraded_sharpening(melanins=(melanin,), shape=(240, 300), inputs=("+ ISO 1600 noise",))
    assert (comp["method"], plain["method"]) == ("components", "plain")
    return comp, plain


def test_the_model_holds_for_a_demosaic_on_linear_raw_before_the_tone_curve():
    comp, plain = _rows(np.eye(3))
    assert any("Bayer mosaic" in n for n in comp["notes"])
    assert not any("colour matrix" in n for n in comp["notes"])  # eq. (2) as before
    assert comp["sigma_est"] == pytest.approx(comp["sigma_true"], rel=0.2)  # measured 6.04 against 6.56
    assert comp["hf"] <= plain["hf"] and comp["psnr"] >= plain["psnr"]  # measured x1.012 / 43.5 dB, x1.045 / 35.6


@pytest.mark.parametrize("melanin", [0.6, 1.8], ids=["light", "dark"])
def test_a_colour_matrix_after_the_demosaic(melanin):
    """The mosaic is found through the matrix, the noise read within 20 % of the truth, and the component method is
    no wilder than plain (before eq. 3: x1.50 against x1.02 on light skin, x2.03 against x1.13 on dark)."""
    comp, plain = _rows(CCM, melanin)
    assert any("Bayer mosaic" in n and "colour matrix" in n for n in comp["notes"])
    # the per-pixel noise (mean of R, G, B) against the input's codes less the clean face's (measured 10.29 / 11.16
    # light, 12.83 / 12.85 dark; the white estimate read 2.3 codes against 11.2)
    assert comp["sigma_est"] == pytest.approx(comp["sigma_true"], rel=0.2)
    assert comp["hf"] <= plain["hf"] and comp["psnr"] >= plain["psnr"] and comp["clip"] <= plain["clip"]
    # per band, the delivered transfer is what the kernel 1 + (r - 1) S/(S + N) allows: never below the identity
    # (the bands' scatter: 0.05), never beyond the request
    for _, delivered, nominal in comp["bands"]:
        assert min(delivered) >= 0.95
        assert all(d <= n + 0.05 for d, n in zip(delivered, nominal, strict=True))


@pytest.mark.parametrize("melanin", [0.6, 1.8], ids=["light", "dark"])
def test_the_noise_per_channel_through_the_matrix_is_the_truth(melanin):
    """Eq. (3)'s noise per pixel and channel on the colour-matrix camera's face within 10 % of the input less the
    same camera without noise (measured within 4 %, 18 900 pixels: the image's own detail, which reads the same at
    the four tile phases, is fitted apart from the noise, eq. 3's notes; without that term dark skin's G read 18 %
    high); labrig's path (prepare) takes that model, correlated across the channels."""
    from labrig.imageio import linear_to_srgb
    from labrig.retouch import prepare

    bench = load_bench("real_images")
    clean, truth = bench.tone_scene(melanin, np.random.default_rng(int(10 * melanin)), (240, 300))
    x = _camera(bench, clean, CCM, np.random.default_rng(7))
    codes = np.round(linear_to_srgb(x) * 255.0)
    true = np.std((codes - np.round(_camera(bench, clean, CCM, None)))[truth], axis=0)
    found = pn.bayer_raw_sigma(codes, truth)
    assert found is not None and found.mixing is not None
    np.testing.assert_allclose(np.sqrt(found.pixel_sigma() ** 2 + 1.0 / 12.0), true, rtol=0.1)
    assert np.all(found.mixed_share() > 0.05)  # the matrix brings 5-20 % of each channel's noise
    prep = prepare(x, "srgb8", method="components", pixel_mm=0.25, faces=())
    assert prep.jpeg_noise is not None and prep.jpeg_noise.kind == "demosaic"
    assert "colour matrix" in prep.noise_model
    # the noise is correlated across the channels (the matrix's negative off-diagonals): not eq. (2)'s diagonal
    cov = prep.jpeg_noise.cov_array()[0]
    assert np.all(cov[np.triu_indices(3, 1)] != 0.0)


def test_phase_profiles_are_what_a_demosaiced_white_noise_reads():
    """Eq. (3)'s profiles P_k(p) (photo_noise._PROFILES, from L * h_k) against the variance of Immerkaer's operator
    measured per tile phase on demosaiced white noise of one raw channel at a time."""
    rng = np.random.default_rng(11)
    n = 256
    for k in range(3):
        raw = np.zeros((n, n, 3))
        raw[..., k] = rng.standard_normal((n, n))
        r = ndimage.convolve(_demosaic(raw, (0, 0), mode="wrap")[..., k], pn._IMMERKAER, mode="wrap")
        meas = np.array([[np.var(r[i::2, j::2]) for j in (0, 1)] for i in (0, 1)])
        np.testing.assert_allclose(meas, pn._PROFILES[k], rtol=0.05, atol=1e-12)
    # by hand: L * h_RB = (1/2, 0, -1, 0, 1/2) per axis, its squares on R's lattice 9/4; G's cross 5 and 3/2
    np.testing.assert_allclose(pn._PROFILES[0], [[2.25, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(pn._PROFILES[1], [[1.5, 5.0], [5.0, 1.5]])


def test_the_cross_spectrum_of_a_colour_matrix_is_eq3():
    """Eq. (3) against the cross-spectra of demosaiced white noise mixed by a matrix; with a diagonal mixing it is
    eq. (2) exactly (the model of a camera without a matrix is today's)."""
    rng = np.random.default_rng(3)
    n, reps = 128, 60
    a = CCM * np.array([2.0, 3.0, 5.0])[None, :]  # a_ck = M_ck s_k
    pw = np.zeros((n, n, 3, 3))
    for _ in range(reps):
        f = np.fft.fft2(_demosaic(rng.standard_normal((n, n, 3)), (0, 0), mode="wrap") @ a.T, axes=(0, 1))
        pw += np.real(np.einsum("xyc,xyd->xycd", f, np.conj(f))) / n**2 / reps
    f_c, cov, kept = pn.demosaic_code_spectrum(a, nbins=24, nf=n, rounding=0.0)
    w = np.fft.fftfreq(n)
    fr = np.hypot(w[:, None], w[None, :]).ravel()
    idx = np.clip(np.searchsorted(np.linspace(0, math.sqrt(0.5), 25), fr, side="right") - 1, 0, 23)
    cnt = np.bincount(idx, minlength=24)
    scale = np.sqrt(np.einsum("nii->ni", cov))
    for c in range(3):
        for d in range(3):
            meas = np.bincount(idx, weights=pw[..., c, d].ravel(), minlength=24)[cnt > 0] / cnt[cnt > 0]
            big = scale[:, c] * scale[:, d] > 0.05 * scale[0, c] * scale[0, d]
            assert np.all(np.abs(meas[big] - cov[big, c, d]) <= 0.1 * scale[big, c] * scale[big, d]), (c, d)
    assert np.all(cov[:8, 0, 1] < 0)  # R and G anti-correlated (M's -0.6 and -0.25)
    np.testing.assert_allclose(kept, 1.0)
    s = (6.0, 4.0, 8.0)
    for got, want in zip(pn.demosaic_code_spectrum(np.diag(s)), pn.demosaic_code_spectrum(s), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("r_phase", [(0, 0), (0, 1), (1, 0), (1, 1)])
def test_the_mixing_is_recovered_and_its_cross_spectrum_within_a_tenth(r_phase):
    """A smooth scene, raw noise s = (6, 4, 8) codes, the bilinear demosaic and CCM, rounded: the mosaic is found
    through the matrix at its phase, a_ck = M_ck s_k recovered (measured within 3.3 % of each column's norm) and
    eq. (3)'s cross-spectrum with it within 10 % of the truth's (measured 4 %; each entry against sqrt(S_cc S_dd))."""
    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[0:240, 0:300]
    base = 120.0 + 20.0 * np.sin(xx / 40.0) * np.cos(yy / 55.0)
    s = np.array([6.0, 4.0, 8.0])
    img = np.round(_demosaic(base[..., None] + s * rng.standard_normal(base.shape + (3,)), r_phase) @ CCM.T)
    found = pn.bayer_raw_sigma(img)
    assert found is not None and found.mixing is not None
    assert found.r_phase == r_phase and found.b_phase == (1 - r_phase[0], 1 - r_phase[1])
    truth = CCM * s[None, :]
    assert np.all(np.abs(found.amplitudes() - truth) <= 0.05 * np.linalg.norm(truth, axis=0)[None, :])
    _, est, _ = pn.demosaic_code_spectrum(found.amplitudes())
    _, want, _ = pn.demosaic_code_spectrum(truth)
    sc = np.sqrt(np.einsum("nii->ni", want))
    assert float(np.max(np.abs(est - want) / (sc[:, :, None] * sc[:, None, :]))) < 0.1
    truth_noise = pn.BayerNoise(r_phase, found.b_phase, (0.0, 0.0, 0.0), tuple(tuple(r) for r in truth))
    np.testing.assert_allclose(found.pixel_sigma(), truth_noise.pixel_sigma(), rtol=0.05)
    # the same scene without the matrix: eq. (2)'s test finds it and nothing is mixed (today's model)
    raw = base[..., None] + s * rng.standard_normal(base.shape + (3,))
    plain = pn.bayer_raw_sigma(np.round(_demosaic(raw, r_phase)))
    assert plain is not None and plain.mixing is None


def test_no_mosaic_is_found_where_there_is_none():
    """Images with no mosaic: white noise mixed by the matrix, a noisy image upscaled 2x bilinearly (all channels
    interpolated on one lattice), a demosaiced image smoothed by a noise reduction, the shipped photographs."""
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:200, 0:200]
    base = 120.0 + 20.0 * np.sin(xx / 40.0)
    assert pn.bayer_raw_sigma(np.round((base[..., None] + 4.0 * rng.standard_normal((200, 200, 3))) @ CCM.T)) is None
    small = base[::2, ::2, None] + 4.0 * rng.standard_normal((100, 100, 3))
    up = ndimage.zoom(small, (2, 2, 1), order=1, grid_mode=True, mode="grid-mirror")
    assert pn.bayer_raw_sigma(np.round(up)) is None
    dem = _demosaic(base[..., None] + 6.0 * rng.standard_normal((200, 200, 3)), (0, 0)) @ CCM.T
    assert pn.bayer_raw_sigma(np.round(ndimage.gaussian_filter(dem, (1.0, 1.0, 0)))) is None
    from labrig.imageio import linear_to_srgb, read_image
    from labrig.ui import photos

    for name in photos.available():
        img = read_image(photos.photo_path(name))  # type: ignore[arg-type]
        assert pn.bayer_raw_sigma(np.round(linear_to_srgb(img.rgb) * 255.0)) is None, name


def test_a_bad_mixing_names_it():
    with pytest.raises(InputError) as e:
        pn.demosaic_code_spectrum(np.full((3, 3), np.nan))
    assert e.value.name == "raw_sigma"
    with pytest.raises(InputError) as e:
        pn.demosaic_code_spectrum(np.ones((2, 3)))
    assert e.value.name == "raw_sigma"


@pytest.mark.parametrize("ccm", [np.eye(3), CCM], ids=["eq2", "eq3"])
def test_pixels_that_are_not_finite_are_not_measured(ccm):
    """NaN or inf pixels are left out as if outside ``where``: sparse ones leave the reading finite and near the
    clean image's (eq. 2's lattice reading took the NaN into its median: G's raw noise read NaN); where they leave
    fewer than 400 measurable pixels, or cover more than half a channel, no mosaic is found (eq. 3's median of
    integer codes divided by zero: a ZeroDivisionError)."""
    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[0:240, 0:300]
    base = 120.0 + 20.0 * np.sin(xx / 40.0) * np.cos(yy / 55.0)
    img = np.round(_demosaic(base[..., None] + np.array([6.0, 4.0, 8.0]) * rng.standard_normal(base.shape + (3,)),
                             (0, 0)) @ ccm.T)
    clean = pn.bayer_raw_sigma(img)
    assert clean is not None and (clean.mixing is None) == bool(np.all(ccm == np.eye(3)))
    bad = img.copy()
    bad.reshape(-1, 3)[rng.integers(0, bad.shape[0] * bad.shape[1], 200), 1] = np.nan
    bad[100, 100, 0] = np.inf
    found = pn.bayer_raw_sigma(bad)
    assert found is not None and (found.mixing is None) == (clean.mixing is None)
    assert np.all(np.isfinite(found.amplitudes()))
    np.testing.assert_allclose(found.pixel_sigma(), clean.pixel_sigma(), rtol=0.05)
    half = img.copy()
    half[:130, :, 1] = np.nan  # G not finite on more than half of the image
    assert pn.bayer_raw_sigma(half) is not None  # the other half is measured
    half[:, :, 1] = np.nan
    assert pn.bayer_raw_sigma(half) is None
    assert pn.bayer_raw_sigma(np.full_like(img, np.nan)) is None
    assert pn.bayer_raw_sigma(np.full_like(img, np.inf)) is None


def test_one_colour_with_the_signature_is_no_mosaic():
    """Eq. (3)'s test asks R's and B's own-site excess to stand out both: an image whose R alone was demosaiced
    bilinearly (G and B white noise of 1 code, mixed by the matrix: R's own site reads 20x its B site beyond G,
    B's not above its R site) holds no Bayer mosaic; all three demosaiced from their lattices (B's raw noise 6 codes) are one."""
    rng = np.random.default_rng(8)
    yy, xx = np.mgrid[0:240, 0:300]
    base = 120.0 + 20.0 * np.sin(xx / 40.0) * np.cos(yy / 55.0)
    noisy = base[..., None] + np.array([6.0, 1.0, 1.0]) * rng.standard_normal(base.shape + (3,))
    img = noisy.copy()
    img[..., 0] = _demosaic(noisy, (0, 0))[..., 0]
    assert pn.bayer_raw_sigma(np.round(img @ CCM.T)) is None
    noisy[..., 2] = base + 6.0 * rng.standard_normal(base.shape)  # B's raw noise 1 code would not show
    assert pn.bayer_raw_sigma(np.round(_demosaic(noisy, (0, 0)) @ CCM.T)) is not None


def test_the_mixed_share_is_what_demosaiced_noise_of_each_raw_channel_brings():
    """BayerNoise.mixed_share against the variance each raw channel's demosaiced white noise brings to each output
    channel through a = CCM diag(s), measured one raw channel at a time."""
    rng = np.random.default_rng(12)
    a = CCM * np.array([6.0, 4.0, 8.0])[None, :]
    part = np.zeros((3, 3))
    for k in range(3):
        raw = np.zeros((256, 256, 3))
        raw[..., k] = rng.standard_normal((256, 256))
        part[:, k] = np.var(_demosaic(raw, (0, 0), mode="wrap") @ a.T, axis=(0, 1))
    want = 1.0 - np.diag(part) / part.sum(axis=1)
    got = pn.BayerNoise((0, 0), (1, 1), (6.0, 4.0, 8.0), tuple(tuple(r) for r in a)).mixed_share()
    np.testing.assert_allclose(got, want, rtol=0.05)
    assert np.all(pn.BayerNoise((0, 0), (1, 1), (6.0, 4.0, 8.0)).mixed_share() == 0.0)
