"""Issue 16, item 8: what moves the face's mean colour at x2. On a face-sized disc of flat skin the exact answer is
"no shift" (nothing to redistribute, whatever the kernel's reach); the bench's decomposition
(bench/real_images.py, ``shift_rows``) and its reference change with a reflecting skin edge are checked against
that and against the exchange identity they are derived from (docs/physics.md, section 7)."""

from __future__ import annotations

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

from labrig.analysis.skin_edit import edit_skin
from labrig.analysis.translucency import B_DEFAULT, Components, change_translucency, parse_psf_spec

SKIN1 = parse_psf_spec("dipole:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01")
P = 0.25  # mm/px: the bench's scale, at which a disc of 80 px is a 20 mm face and red's x2 kernel reaches ~20 px


def _disc(feather: float = 4.0, shape=(120, 130), radius=40.0):
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(yy - h / 2, xx - w / 2)
    weight = np.clip((radius - r) / feather, 0.0, 1.0)  # a feathered edge, as the skin map has
    skin = np.exp(-np.array([0.4, 0.5, 0.2]) @ B_DEFAULT.T)  # c_M, c_H, c_S flat
    bg = np.where(((xx // 6) % 2 == 0)[..., None], (0.9, 0.9, 0.95), (0.05, 0.3, 0.1))  # bright, striped
    rgb = np.where((weight > 0)[..., None], skin, bg)
    return rgb, weight


@pytest.mark.parametrize("basis", [B_DEFAULT, None])
def test_flat_skin_on_a_face_sized_disc_is_not_shifted(basis):
    rgb, weight = _disc()
    res = edit_skin(rgb, weight, SKIN1, SKIN1.scaled(2.0), P, basis=basis, density_noise=0.004)
    # the change itself lost nothing (to the fill's float32 pyramid, analysis/fill.py: ~1e-8 here)
    assert res.report["mean_gain"] == pytest.approx((1.0, 1.0, 1.0), abs=1e-7)
    on = weight > 0
    np.testing.assert_allclose(res.image[on], rgb[on], rtol=1e-7)  # no shift anywhere, the feather included
    np.testing.assert_array_equal(res.image[~on], rgb[~on])


@pytest.mark.parametrize("scale", [2.0, 0.5])
def test_the_change_of_a_flat_map_is_the_identity(scale):
    """The kernels' gain at f = 0 is 1 and the band cut keeps it (kernels._noise_band): a flat image comes back."""
    img = np.broadcast_to(np.exp(-np.array([0.4, 0.5, 0.2]) @ B_DEFAULT.T), (64, 72, 3)).copy()
    sep = Components(np.full((64, 72), 0.4), np.full((64, 72), 0.5), np.full((64, 72), 0.2), B_DEFAULT)
    for s, noise in ((sep, 0.004), (None, 0.004), (sep, 0.0)):
        out = change_translucency(img, None, s, SKIN1, SKIN1.scaled(scale), P, noise=noise).image
        np.testing.assert_allclose(out, img, rtol=1e-9)


def test_the_reflecting_change_exchanges_light_only_between_skin_pixels():
    bench = load_bench("real_images")
    rng = np.random.default_rng(4)
    h, w, pad = 90, 100, 60
    yy, xx = np.mgrid[0:h, 0:w]
    weight = np.clip((30.0 - np.hypot(yy - 45, xx - 50)) / 3.0, 0.0, 1.0)
    q = 0.3 + 0.5 * np.exp(-((yy - 40) ** 2 + (xx - 55) ** 2) / 300.0) + 0.02 * rng.standard_normal((h, w))
    fr = np.hypot(np.fft.fftfreq(h + 2 * pad)[:, None], np.fft.rfftfreq(w + 2 * pad)[None, :])
    kern = np.exp(-2 * np.pi**2 * 4.0**2 * fr**2)  # a Gaussian of sd 4 px (Bracewell, table 6.1)
    out = bench.conserving_change(q, weight, [kern], pad)[0]
    # sum_x w(x) (out - q)(x) = sum_{x, x'} w w' K (q' - q) = 0: K symmetric (the pairwise exchange)
    assert abs(np.sum(weight * (out - q))) < 1e-10 * np.sum(weight * q)
    assert np.allclose(bench.conserving_change(np.full((h, w), 0.7), weight, [kern], pad)[0], 0.7, rtol=1e-12)
    # where the skin surrounds a pixel far beyond the kernel's reach, it is the plain convolution
    ap = np.pad(q, pad, mode="reflect")
    plain = np.fft.irfft2(np.fft.rfft2(ap) * kern, s=ap.shape)[pad:-pad, pad:-pad]
    core = np.hypot(yy - 45, xx - 50) < 30.0 - 3.0 - 6 * 4.0
    np.testing.assert_allclose(out[core], plain[core], rtol=1e-6)
    # and the light of a bright spot moves to its darker skin neighbours, none to the backdrop
    assert np.sum(weight * out * (q > 0.6)) < np.sum(weight * q * (q > 0.6))


def test_every_row_of_the_decomposition_is_zero_on_flat_skin():
    bench = load_bench("real_images")
    rgb, weight = _disc(shape=(100, 104), radius=34.0)
    face = weight >= 1.0
    rows = bench.shift_rows(rgb, weight, face, B_DEFAULT, np.ones(3), SKIN1, SKIN1.scaled(2.0), P, noise=0.004,
                            pad=120)
    assert set(rows) >= {"labrig", "no mean gain", "shading only", "hemoglobin only", "reflecting, diffuse"}
    for label, v in rows.items():
        if label == "surround as is":  # the striped backdrop pulled in: the shift the fill exists to prevent
            assert np.max(np.abs(v)) > 1e-3, label
        else:
            assert np.max(np.abs(v)) < 1e-7, (label, v)


def test_the_reflecting_change_against_a_direct_sum():
    """Independent value: the exchange sum q(x) + sum_x' K(x - x') w(x') (q(x') - q(x)) evaluated pixel by pixel in
    space against the bench's FFT form, on a small scene whose skin lies beyond the kernel's reach of the frame
    (so the reflected padding holds no skin)."""
    bench = load_bench("real_images")
    n, pad, sd = 48, 24, 1.5
    yy, xx = np.mgrid[0:n, 0:n]
    weight = np.clip((11.0 - np.hypot(yy - 24, xx - 24)) / 2.0, 0.0, 1.0)
    q = np.where(np.hypot(yy - 22, xx - 25) < 5.0, 0.8, 0.4)  # a bright "face" in darker skin
    # the sampled Gaussian, normalized, as a kernel on the grid: its DFT is the FFT form's transfer
    m = n + 2 * pad
    d = np.minimum(np.arange(m), m - np.arange(m))
    k2 = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2 * sd**2))
    total = k2.sum()
    k2 /= total
    out = bench.conserving_change(q, weight, [np.fft.rfft2(k2)], pad)[0]
    on = np.argwhere(weight > 0)
    r = np.arange(-12, 13)
    kk = np.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2 * sd**2))
    kk /= total  # the same normalization (the tail beyond 12 px is < 1e-13)
    for y, x in on[::7]:
        ws = weight[y - 12:y + 13, x - 12:x + 13]
        qs = q[y - 12:y + 13, x - 12:x + 13]
        direct = q[y, x] + np.sum(kk * ws * (qs - q[y, x]))
        assert out[y, x] == pytest.approx(direct, abs=1e-12)
    face = np.hypot(yy - 22, xx - 25) < 5.0
    blended = q + weight * (out - q)
    assert blended[face].mean() < 0.8 - 0.01  # the bright region gives light to its darker skin...
    assert blended.sum() == pytest.approx(q.sum(), rel=1e-12)  # ...and the image's light is conserved
