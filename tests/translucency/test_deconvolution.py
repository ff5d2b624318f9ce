"""Kernel design, padding and deconvolution against independent methods and limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from labrig.analysis import deconvolution as D
from labrig.errors import InputError

P = 0.05  # mm per pixel


def test_gaussian_blur_matches_ndimage_reflect_everywhere(scenes):
    # Second method: scipy.ndimage.gaussian_filter with mirror boundaries ('reflect' = half-sample symmetric).
    rng = np.random.default_rng(1)
    x = 1.0 + 0.2 * scenes.powerlaw((96, 130), 2.0, rng)
    ref = ndimage.gaussian_filter(x, 0.1 / P, mode="reflect", truncate=10)
    for energy in (0.999, 1 - 1e-6):
        y, info = D.change_psf(x, [None], [D.gaussian_transfer(0.1)], P, noise=0.0, energy=energy)
        # edges included: what wraps around is bounded by the kernel weight beyond the padding radius
        assert np.max(np.abs(y[0] - ref)) < (1 - energy) * np.ptp(x) + 1e-6
        assert np.max(np.abs(y[0] - ref)[20:-20, 20:-20]) < 1e-6  # interior: table interpolation only
        # the 2-D Gaussian holds 1 - exp(-r^2 / 2 s^2) of its mass inside r
        assert info[0].radius_px >= math.floor(0.1 / P * math.sqrt(-2 * math.log(1 - energy)))


def test_bright_edge_does_not_wrap_around():
    x = np.ones((64, 200))
    x[:, :6] = 50.0  # a bright stripe on the left edge
    for src, tgt in [(None, D.gaussian_transfer(0.4)), (D.gaussian_transfer(0.2), D.gaussian_transfer(0.1))]:
        y, _ = D.change_psf(x, [src], [tgt], P, noise=0.0)
        assert np.all(np.isfinite(y))
        # 8 mm (160 px) away from the stripe nothing of it may arrive (FFT wrap would bring it from the left).
        assert np.max(np.abs(y[0][:, -40:] - 1.0)) < 1e-3


@pytest.mark.parametrize("make,profile", [
    (D.gaussian_transfer, lambda r, s: np.exp(-r**2 / (2 * s * s)) / (2 * np.pi * s * s)),
    (D.exp_over_r_transfer, lambda r, s: np.exp(-r / s) / (2 * np.pi * s * np.maximum(r, 1e-12))),
])
def test_transfer_matches_fft_of_spatial_psf(make, profile):
    # Independent check: the 2-D DFT of the PSF sampled on a fine grid (pitch 0.005 mm, 40 mm wide).
    s, h, n = 0.2, 0.005, 4096
    ax = (np.arange(n) - n // 2) * h
    r = np.hypot(ax[:, None], ax[None, :])
    psf = profile(r, s)
    psf[n // 2, n // 2] = 0.0 if make is D.exp_over_r_transfer else psf[n // 2, n // 2]
    if make is D.exp_over_r_transfer:  # the 1/r singularity: its cell integral, int_0^a e^{-r/s}/(2 pi s r) 2 pi r dr
        psf[n // 2, n // 2] = (1 - np.exp(-h / np.sqrt(np.pi) / s)) / (h * h)
    H = np.abs(np.fft.rfft2(np.fft.ifftshift(psf))) * h * h
    f = np.fft.rfftfreq(n, d=h)
    sel = (f > 0) & (f < 3.0)
    np.testing.assert_allclose(H[0, sel], make(s)(f[sel]), atol=3e-3)


def test_burley_transfer_equals_psf_models_normalized_diffusion():
    psf_models = pytest.importorskip("labrig.analysis.psf_models")
    model = psf_models.get_model("normalized_diffusion")
    f = np.linspace(0, 20, 200)
    np.testing.assert_allclose(D.burley_transfer(0.3)(f), model.transfer(f, np.array([0.7, 0.3])), rtol=1e-6)


def test_noise_estimate_white_and_textured():
    rng = np.random.default_rng(2)
    assert D.estimate_noise(0.3 * rng.standard_normal((400, 400))) == pytest.approx(0.3, rel=0.03)
    yy, xx = np.mgrid[0:400, 0:400]
    smooth = np.sin(xx / 30.0) + np.cos(yy / 45.0)
    assert D.estimate_noise(smooth + 0.01 * rng.standard_normal(smooth.shape)) == pytest.approx(0.01, rel=0.1)


def test_power_law_fit_recovers_slope(scenes):
    rng = np.random.default_rng(3)
    x = scenes.powerlaw((256, 256), 2.5, rng)
    f, pw, cnt = D.radial_power_spectrum(x, P)
    fit = D.fit_power_law(f, pw, cnt, np.ones_like(f), 0.0)
    assert fit.beta == pytest.approx(2.5, abs=0.2)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.02, 1.0), st.floats(0.02, 1.0), st.floats(1e-12, 1.0))
def test_wiener_kernel_bounded_and_normalized(s_src, s_tgt, lam):
    f = np.linspace(0, 10, 101)
    hs, ht = D.gaussian_transfer(s_src), D.gaussian_transfer(s_tgt)
    k = D.wiener_kernel(f, hs, ht, lam)
    assert np.all(np.isfinite(k))
    # The change r = H_t / H_s of two Gaussians, formed from the exponents (no 0/0 where both underflow)
    with np.errstate(over="ignore"):
        r = np.exp(-2.0 * math.pi**2 * (s_tgt**2 - s_src**2) * f**2)
    known = (hs(f) > 0) | (ht(f) > 0)
    blur = (r <= 1.0) & known
    # a blur is exact (bounded: no regularization); sharpening shrinks the change toward the identity by the signal
    # share w = H_s^2 / (H_s^2 + lam) = S / (S + N): K = 1 + (r - 1) w (Hunt 1973 eq. 19 applied to the change)
    normal = ht(f) > 1e-280  # H_t a normal number: the ratio exact to rounding (below, H_t loses digits, then is 0)
    np.testing.assert_allclose(k[blur & normal], r[blur & normal], rtol=1e-12)
    assert np.all((k[blur & ~normal] >= 0) & (k[blur & ~normal] <= 1))  # a ratio of subnormals: a blur still
    w = hs(f) ** 2 / (hs(f) ** 2 + lam)
    sharp = (r > 1.0) & known
    ok = sharp & np.isfinite(r) & (w > 0)
    np.testing.assert_allclose(k[ok], 1.0 + (r[ok] - 1.0) * w[ok], rtol=1e-9)
    assert np.all(k[sharp] >= 1.0) and np.all(k[sharp] <= r[sharp] * (1 + 1e-12))  # never blurs, never past r
    if not known.all():  # both underflowed: the kernel keeps its value at the last frequency where one was not 0
        assert np.all(k[~known] == k[np.flatnonzero(known)[-1]])
    # K - 1 = (H_t - H_s) H_s / (H_s^2 + lam) <= H_t / (2 sqrt(lam)) (AM-GM on the denominator): finite gain
    assert np.all(k - 1.0 <= ht(f) / (2 * math.sqrt(lam)) * (1 + 1e-12))
    assert k[0] == 1.0  # H_t(0) = H_s(0) = 1: the mean is kept whatever lam (before: 1 / (1 + lam))


@settings(max_examples=15, deadline=None)
@given(st.floats(0.05, 5.0), st.floats(0.03, 0.5), st.floats(0.03, 0.5))
def test_constant_map_stays_constant(level, s_src, s_tgt):
    x = np.full((40, 50), level)
    y, _ = D.change_psf(x, [D.gaussian_transfer(s_src)], [D.gaussian_transfer(s_tgt)], P, noise=0.0)
    np.testing.assert_allclose(y[0], level, rtol=1e-9)


def test_noise_free_round_trip_plain(scenes):
    # Consistent data: the map is the source-blurred latent. Stated tolerance: 5e-3 relative rms (energy 0.999).
    rng = np.random.default_rng(4)
    x = 1.0 + 0.2 * scenes.powerlaw((160, 200), 3.0, rng)
    a, b = D.gaussian_transfer(0.1), D.gaussian_transfer(0.15)
    ya = D.change_psf(x, [None], [a], P, noise=0.0)[0][0]
    yb = D.change_psf(ya, [a], [b], P, noise=0.0)[0][0]
    yc = D.change_psf(yb, [b], [a], P, noise=0.0)[0][0]
    assert scenes.rel_rms(yc, ya) < 5e-3
    # A larger energy lowers the method's floor: 1 - 1e-7 reaches 2e-4.
    yb = D.change_psf(ya, [a], [b], P, noise=0.0, energy=1 - 1e-7)[0][0]
    yc = D.change_psf(yb, [b], [a], P, noise=0.0, energy=1 - 1e-7)[0][0]
    assert scenes.rel_rms(yc, ya) < 2e-4


def test_deconvolution_beats_blurred_input_with_noise(scenes):
    rng = np.random.default_rng(5)
    x = 1.0 + 0.2 * scenes.powerlaw((200, 200), 2.5, rng)
    h = D.gaussian_transfer(0.1)
    y = D.change_psf(x, [None], [h], P, noise=0.0)[0][0] + rng.normal(0, 2e-3, x.shape)
    xr = D.deconvolve(y, h, P)
    err_in = np.sqrt(np.mean((y - x) ** 2))
    err_out = np.sqrt(np.mean((xr - x) ** 2))
    assert err_out < 0.8 * err_in  # measured 0.70
    # Naive inversion (lambda = 0) would amplify the noise: the regularized result is far better.
    assert np.all(np.isfinite(xr))


def test_richardson_lucy_stops_early_and_improves(scenes):
    rng = np.random.default_rng(6)
    x = 1.0 + 0.2 * scenes.powerlaw((128, 128), 2.5, rng)
    h = D.gaussian_transfer(0.1)
    y = D.change_psf(x, [None], [h], P, noise=0.0)[0][0] + rng.normal(0, 2e-3, x.shape)
    xr, it = D.richardson_lucy(y, h, P, max_iter=300)
    assert 0 < it < 300
    assert np.sqrt(np.mean((xr - x) ** 2)) < np.sqrt(np.mean((y - x) ** 2))


def test_identity_channel_is_skipped_and_exact():
    x = np.random.default_rng(7).random((32, 32))
    g = D.gaussian_transfer(0.1)
    y, info = D.change_psf(x, [g, g, None], [g, D.gaussian_transfer(0.2), None], P)
    assert info[0].skipped and info[2].skipped and not info[1].skipped
    assert np.array_equal(y[0], x) and np.array_equal(y[2], x)


def test_mask_processes_bounding_box_only(scenes):
    rng = np.random.default_rng(8)
    x = 1.0 + 0.2 * scenes.powerlaw((120, 160), 2.5, rng)
    mask = np.zeros(x.shape, bool)
    mask[40:80, 50:110] = True
    g = D.gaussian_transfer(0.1)
    full = D.change_psf(x, [None], [g], P, noise=0.0)[0][0]
    part = D.change_psf(x, [None], [g], P, noise=0.0, mask=mask)[0][0]
    assert np.array_equal(part[~mask], x[~mask])  # outside the box: untouched
    np.testing.assert_allclose(part[mask], full[mask], atol=1e-4)  # real context used, not mirror images


def test_kernel_cache_reused():
    x = np.random.default_rng(9).random((64, 64))
    g1, g2 = D.gaussian_transfer(0.1), D.gaussian_transfer(0.2)
    y1 = D.change_psf(x, [g1], [g2], P, noise=0.01)[0]
    n = len(D._CACHE) + len(D._SMALL)
    y2 = D.change_psf(x, [g1], [g2], P, noise=0.01)[0]
    assert len(D._CACHE) + len(D._SMALL) == n > 0
    assert np.array_equal(y1, y2)


def test_bad_inputs_name_themselves():
    g = D.gaussian_transfer(0.1)
    with pytest.raises(InputError, match="image"):
        D.change_psf(np.full((10, 10), np.nan), [None], [g], P)
    with pytest.raises(InputError, match="pixel_mm"):
        D.change_psf(np.ones((10, 10)), [None], [g], -1.0)
    with pytest.raises(InputError, match="sigma_mm"):
        D.gaussian_transfer(0.0)
    with pytest.raises(InputError, match="noise"):
        D.change_psf(np.ones((10, 10)), [g], [None], P, noise=-1.0)
    with pytest.raises(InputError, match="mask"):
        D.change_psf(np.ones((10, 10)), [g], [None], P, mask=np.zeros((10, 10), bool))


@settings(max_examples=20, deadline=None)
@given(st.integers(2, 40), st.integers(2, 40))
def test_half_kernel_mirror_equals_full_grid(ny, nx):
    # The kernel grid stores only fy >= 0 rows; the mirrored multiply must equal the full-grid product.
    import scipy.fft as sfft

    fy, fx = sfft.fftfreq(ny, d=P), sfft.rfftfreq(nx, d=P)
    full = np.hypot(fy[:, None], fx[None, :])
    half = np.hypot(np.abs(fy[: ny // 2 + 1])[:, None], fx[None, :])
    spec = np.random.default_rng(ny * 100 + nx).standard_normal(full.shape) + 0j
    out = np.empty_like(spec)
    D._apply_kernel(spec, half, out)
    np.testing.assert_allclose(out, spec * full, rtol=1e-12)


@pytest.mark.parametrize("gain", [1.3, 2.0, 4.0])
def test_capped_sharpening_kernel_is_bounded_by_the_cap(gain):
    """capped_targets' min(H_t, g H_s) keeps the change r <= g, and the kernel 1 + (r - 1) w stays in [1, g] for any
    lambda, including none (a dipole PSF sharpened x0.5 with no cap asks for gains of 1e4 at Nyquist)."""
    from labrig.analysis.channel_psf import as_transfers
    from labrig.analysis.skin_edit import capped_targets
    from labrig.analysis.translucency import parse_psf_spec

    src = parse_psf_spec("dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01")
    f = np.linspace(0.0, 2.0 * math.sqrt(2.0), 400)  # up to the corner of a 0.25 mm grid
    for s_k, t_k in zip(as_transfers(src), capped_targets(src, src.scaled(0.5), gain), strict=True):
        assert float(np.max(t_k(f) / s_k(f))) == pytest.approx(gain)  # the cap is reached
        for lam in (0.0, 1e-6, 1e-2, 1.0):
            k = D.wiener_kernel(f, s_k, t_k, lam)
            assert np.all(k >= 1.0 - 1e-12) and np.all(k <= gain * (1 + 1e-12)), (gain, lam, k.min(), k.max())
