"""The texture's autocovariance from per-bin residuals (analysis/psf_texture.py, debias_autocovariance;
docs/physics.md section 15).

radial_profile fits each bin with 1, dr, dr^2, cos phi, sin phi before it takes the texture's residuals, so the
residuals' autocovariance misses the part of the texture smooth over a bin (its ring means above all): on the
simulated skin the bin means' texture covariance came out 0.34-0.52 of the truth. Independent check here: a
spot multiplied by 1 + f, f Gaussian-filtered white noise whose autocovariance is known in closed form
(c0 exp(-d^2 / (4 s^2)) for a Gaussian filter of sd s), profiled by radial_profile; the estimated K against the
K of that closed form (the double sum over pixel pairs, bin_mean_covariance, itself checked against a direct sum
here)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from labrig.analysis import psf_profile as pp
from labrig.analysis import psf_texture as pt

H = W = 160
PX = 0.1
CX, CY = (W - 1) / 2 + 0.3, (H - 1) / 2 - 0.2
S_FILT = 4.0  # pixels
C0 = 0.03**2


def closed_form_c(n: int) -> np.ndarray:
    d = np.arange(n)
    return C0 * np.exp(-d * d / (4 * S_FILT**2))  # autocovariance of a Gaussian-filtered white noise


def textured_profiles(n_real: int):
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - CX, yy - CY) * PX
    spot = 2e5 * np.exp(-0.9 * r) / (r + 0.3) ** 1.5
    rng = np.random.default_rng(20261226)
    out = []
    for _ in range(n_real):
        f = ndimage.gaussian_filter(rng.standard_normal((3 * H, 3 * W)), S_FILT, mode="wrap")[H:2 * H, W:2 * W]
        f *= np.sqrt(C0) / np.sqrt(1.0 / (4 * np.pi * S_FILT**2))  # unit white noise filtered: var 1/(4 pi s^2)
        img = spot * (1.0 + f)
        var = img.copy()
        img = img + rng.standard_normal(img.shape) * np.sqrt(var)
        seen: dict = {}
        orig = pp.texture_covariance

        def wrap(rows, cols, u, noise, bins, n_bins, seen=seen, orig=orig, **kw):
            seen["args"] = (rows, cols, u, noise, bins, n_bins, kw)
            return orig(rows, cols, u, noise, bins, n_bins, **kw)

        pp.texture_covariance = wrap
        try:
            prof = pp.radial_profile(img, var, None, "RGGB", "G", (CX, CY), PX, n_bins=24, texture=True)
        finally:
            pp.texture_covariance = orig
        out.append((prof, seen["args"]))
    return out


def test_bin_mean_covariance_is_the_double_sum_over_pixel_pairs():
    rng = np.random.default_rng(3)
    rows = rng.integers(0, 30, 300)
    cols = rng.integers(0, 30, 300)
    keep = np.unique(rows * 30 + cols, return_index=True)[1]
    rows, cols = rows[keep], cols[keep]
    bins = (np.hypot(rows - 15, cols - 15) // 6).astype(int).clip(0, 2)
    c = np.array([1.0, 0.8, 0.5, 0.2, 0.05])
    K = pt.bin_mean_covariance(rows, cols, bins, 3, c)
    d = np.rint(np.hypot(rows[:, None] - rows[None, :], cols[:, None] - cols[None, :])).astype(int)
    cd = np.where(d < c.size, c[np.minimum(d, c.size - 1)], 0.0)
    np.fill_diagonal(cd, 0.0)
    n = np.bincount(bins, minlength=3)
    direct = np.array([[cd[np.ix_(bins == k, bins == m)].sum() / (n[k] * n[m]) for m in range(3)]
                       for k in range(3)])
    np.testing.assert_allclose(K, direct, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_the_debiased_texture_covariance_holds_the_closed_form():
    profs = textured_profiles(6)
    ratio_new, ratio_old, c_new = [], [], []
    for prof, (rows, cols, u, noise, bins, n_bins, kw) in profs:
        K_true = pt.bin_mean_covariance(rows, cols, bins, n_bins, closed_form_c(4 * int(S_FILT) * 3))
        K_old, _ = pt.texture_covariance(rows, cols, u, noise, bins, n_bins, detrended=False, **kw)
        K_new = prof.texture_rel_cov
        assert K_new is not None
        inner = slice(0, 12)
        ratio_new.append(np.diag(K_new)[inner] / np.diag(K_true)[inner])
        ratio_old.append(np.diag(K_old)[inner] / np.diag(K_true)[inner])
        _K, c = pt.texture_covariance(rows, cols, u, noise, bins, n_bins, **kw)
        c_new.append(np.pad(c, (0, 20))[:8])
    # the residuals alone (what the likelihood took before): well short of the truth
    assert np.median(ratio_old) < 0.8, np.median(ratio_old)
    # debiased: the closed form's bin-mean variance within the estimate's own spread over 6 realizations
    assert 0.8 < np.median(ratio_new) < 1.25, np.median(ratio_new)
    # and the autocovariance itself at lags 0-5
    ref = closed_form_c(6)
    np.testing.assert_allclose(np.mean(c_new, axis=0)[:6] / ref, 1.0, atol=0.3)
