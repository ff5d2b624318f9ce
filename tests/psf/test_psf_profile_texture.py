"""The radial profile's standard error under a multiplicative spatial texture (docs/physics.md section 15).

A spot multiplied by a texture correlated over several pixels (freckle-like blobs, as skin's melanin): the
per-pixel scatter over sqrt(n) treats the texture as independent per pixel and is several times too small; the
texture term (analysis/psf_profile.py, texture_covariance) estimates the bin means' covariance from the image's
own autocovariance. Independent check: the standard deviation of the bin values over many texture realizations
(the truth), with the texture generated here (not the simulator's). ``sigma`` itself, what fits weight by, is
unchanged (docs/physics.md section 15: with independent bins the per-bin texture error alone made the skin fits
worse); ``sigma_with_texture`` and ``covariance()`` carry it."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis import psf_profile as pp

H = W = 160
PX = 0.1
CX, CY = (W - 1) / 2 + 0.3, (H - 1) / 2 - 0.2


def spot() -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - CX, yy - CY) * PX
    return 2e5 * np.exp(-0.9 * r) / (r + 0.3) ** 1.5


def blobs(rng: np.random.Generator, *, density_per_mm2: float = 0.4, sigma_mm: float = 0.35,
          amplitude: float = 0.08) -> np.ndarray:
    """exp(-c): c a sum of Gaussian blobs at Poisson positions with exponential peak heights."""
    area = H * W * PX * PX
    n = rng.poisson(density_per_mm2 * area)
    yy, xx = np.mgrid[0:H, 0:W] * PX
    c = np.zeros((H, W))
    for y0, x0, a in zip(rng.uniform(0, H * PX, n), rng.uniform(0, W * PX, n), rng.exponential(amplitude, n),
                         strict=True):
        c += a * np.exp(-((yy - y0) ** 2 + (xx - x0) ** 2) / (2 * sigma_mm**2))
    return np.exp(-c)


def profile(img: np.ndarray, var: np.ndarray, texture: bool = True) -> pp.RadialProfile:
    return pp.radial_profile(img, var, None, "RGGB", "G", (CX, CY), PX, n_bins=24, texture=texture)


@pytest.fixture(scope="module")
def realizations():
    rng = np.random.default_rng(20261225)
    s = spot()
    out = []
    for _ in range(48):
        img = s * blobs(rng)
        var = img.copy()  # shot-noise-like variance, small against the texture near the centre
        out.append(profile(img + rng.standard_normal(img.shape) * np.sqrt(var), var))
    return out


@pytest.mark.slow  # 48 profiles, each with its texture's autocovariance debiased by simulation
def test_the_texture_term_matches_the_scatter_over_realizations(realizations):
    vals = np.array([p.value for p in realizations])
    truth = vals.std(axis=0, ddof=1)  # the bin values' standard error: the independent check
    sig = np.mean([p.sigma_with_texture for p in realizations], axis=0)
    scat = np.mean([p.sigma_scatter for p in realizations], axis=0)
    inner = truth > 2 * np.mean([p.sigma_noise for p in realizations], axis=0)  # where the texture dominates
    assert inner.sum() >= 8
    # per-pixel scatter / sqrt(n) is several times too small where the texture dominates (what was wrong) ...
    assert np.median(truth[inner] / scat[inner]) > 2.0
    # ... the texture term holds the truth within the estimate's own spread (48 realizations: ~10 %)
    ratio = truth[inner] / sig[inner]
    assert 0.75 < np.median(ratio) < 1.35, ratio
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


@pytest.mark.slow
def test_the_texture_covariance_is_relative_and_correlated(realizations):
    p = realizations[0]
    K = p.texture_rel_cov
    assert K is not None and K.shape == (p.r_mm.size, p.r_mm.size)
    assert np.allclose(K, K.T)
    assert np.allclose(p.sigma_texture, p.value * np.sqrt(np.diag(K)))
    C = p.covariance()
    np.testing.assert_allclose(np.diag(C), p.sigma_with_texture**2)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    # the bins' covariance against the realizations' (inner bins, where the texture dominates): same order
    emp_cov = np.cov(np.array([q.value for q in realizations]).T)
    assert 0.4 < np.median(np.diag(C)[:8] / np.diag(emp_cov)[:8]) < 1.8
    # neighbouring inner bins share blobs: strongly correlated, as the realizations say
    d = np.sqrt(np.diag(K))
    corr = K / np.outer(d, d)
    vals = np.array([q.value for q in realizations])
    emp = np.corrcoef(vals.T)
    assert np.mean(np.diag(corr, 1)[:6]) > 0.5
    assert np.mean(np.diag(emp, 1)[:6]) > 0.5
    # relative: rescaling the profile leaves it alone
    scaled = pp.to_reflectance(p, 1e3) if p.pixel_mm else p
    assert np.allclose(scaled.texture_rel_cov, K)
    assert np.allclose(scaled.sigma_texture, p.sigma_texture / (1e3 * PX * PX))


def test_without_texture_sigma_is_essentially_unchanged():
    rng = np.random.default_rng(3)
    s = spot()
    var = s + 4.0
    img = s + rng.standard_normal(s.shape) * np.sqrt(var)
    with_t = profile(img, var)
    without = profile(img, var, texture=False)
    assert without.texture_rel_cov is None
    assert pp.radial_profile(img, var, None, "RGGB", "G", (CX, CY), PX, n_bins=24).texture_rel_cov is None  # off
    np.testing.assert_allclose(with_t.value, without.value)
    np.testing.assert_array_equal(with_t.sigma, without.sigma)  # sigma is what it was
    ratio = with_t.sigma_with_texture / without.sigma
    assert np.all(ratio >= 1.0 - 1e-12)  # the texture term only adds
    assert np.median(ratio) < 1.05, ratio


def test_sigma_is_unchanged_on_a_textured_spot(realizations):
    rng = np.random.default_rng(8)
    img = spot() * blobs(rng)
    var = img.copy()
    a, b = profile(img, var), profile(img, var, texture=False)
    np.testing.assert_array_equal(a.sigma, b.sigma)
    assert np.median(a.sigma_with_texture / a.sigma) > 1.5  # the texture is there, and said


def test_texture_covariance_of_white_noise_stops_at_lag_zero():
    """Independent pixels: nothing beyond lag 0, so nothing beyond what the pixel scatter holds."""
    rng = np.random.default_rng(4)
    rows, cols = np.mgrid[0:80, 0:80]
    rows, cols = rows.ravel(), cols.ravel()
    u = 0.05 * rng.standard_normal(rows.size)
    bins = np.minimum(np.hypot(rows - 40, cols - 40).astype(int) // 8, 4)
    K, c = pp.texture_covariance(rows, cols, u, None, bins, 5)
    assert c.size <= 3  # no correlation beyond a lag or two
    assert c[0] == pytest.approx(0.05**2, rel=0.1)
    n = np.bincount(bins, minlength=5)
    assert np.all(np.abs(K) < 0.05 * c[0] / n.max())


def test_texture_covariance_of_a_smooth_field_counts_the_pairs():
    """A field correlated over many pixels: the bins' covariance from distinct pairs, against the direct double
    sum over pixel pairs with the field's known autocovariance."""
    rng = np.random.default_rng(5)
    from scipy import ndimage

    f = ndimage.gaussian_filter(rng.standard_normal((400, 400)), 4.0, mode="wrap")
    u = (f / f.std())[100:180, 100:180] * 0.03
    rows, cols = np.mgrid[0:80, 0:80]
    rows, cols = rows.ravel(), cols.ravel()
    bins = np.minimum(np.hypot(rows - 40, cols - 40).astype(int) // 10, 3)
    K, c = pp.texture_covariance(rows, cols, u.ravel(), None, bins, 4, detrended=False)  # u: the field itself
    # Gaussian-filtered white noise: autocovariance exp(-d^2 / (4 s^2)) times the variance
    d = np.arange(c.size)
    assert c[0] == pytest.approx(0.03**2, rel=0.35)
    np.testing.assert_allclose(c[1:6] / c[0], np.exp(-d[1:6] ** 2 / 64.0), atol=0.12)
    sel = bins == 0
    rr, cc = rows[sel], cols[sel]
    dd = np.hypot(rr[:, None] - rr[None, :], cc[:, None] - cc[None, :])
    cd = np.interp(dd, d, c, right=0.0)
    np.fill_diagonal(cd, 0.0)
    assert K[0, 0] == pytest.approx(cd.sum() / sel.sum() ** 2, rel=0.05)


@pytest.mark.parametrize("channel", ["G", "R"])
def test_an_offset_centre_is_not_a_texture(channel):
    """A smooth spot profiled about a centre 0.6 px off (a centre estimate's error, or the diffuse centre an
    oblique beam shifts from the entry point) leaves cos/sin(phi) on every ring, correlated around it; it moves
    no ring's mean, so it is not a texture of the bin means. The first harmonic per bin takes it out: nothing
    found (c cut at lag 0 or a lag or two), well below the share at which session fits take a texture."""
    from labrig.analysis.psf_texture import TEXTURE_MIN_SHARE, texture_share

    rng = np.random.default_rng(12)
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - CX - 0.6, yy - CY + 0.3) * PX  # the true centre; the profile is taken about (CX, CY)
    s = 2e5 * np.exp(-0.9 * r) / (r + 0.3) ** 1.5
    var = s + 4.0
    img = s + rng.standard_normal(s.shape) * np.sqrt(var)
    prof = pp.radial_profile(img, var, None, "RGGB", channel, (CX, CY), PX, n_bins=24, texture=True)
    share = texture_share(prof.value, prof.sigma, prof.texture_rel_cov)
    assert share < 0.2 * TEXTURE_MIN_SHARE, share
    # and a real texture on the same offset spot is still found
    img_t = s * blobs(np.random.default_rng(13)) + rng.standard_normal(s.shape) * np.sqrt(var)
    prof_t = pp.radial_profile(img_t, var, None, "RGGB", channel, (CX, CY), PX, n_bins=24, texture=True)
    assert texture_share(prof_t.value, prof_t.sigma, prof_t.texture_rel_cov) > 4 * TEXTURE_MIN_SHARE
