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

