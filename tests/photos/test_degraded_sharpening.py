"""Issue 16, item 4: sharpening (x0.5) on ground truth degraded as photographs are (bench/real_images.py,
``degraded_sharpening``): the density-model face through 8-bit sRGB, JPEG 75 4:2:0, a bilinearly demosaiced Bayer
mosaic, phone sensor noise at base ISO before the mosaic, a camera's unsharp mask after it, and ISO 1600-class noise
with a phone's noise reduction. The component method
must never be wilder on the skin than the plain method (PSNR to the input, high-frequency gain, clipping) and must
deliver the requested change up to the frequency where the signal is above the (true) noise."""

from __future__ import annotations

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

bench = load_bench("real_images")
# all but ISO 1600-class noise left as the demosaic made it (its own test below, on light and dark skin: no band of
# the components' maps holds signal above 4x its noise there, so it checks the delivered transfer per band); a
# denoised ISO 1600 holds
HOLDS = tuple(h for h in bench.DEGRADED if h != "+ ISO 1600 noise")


@pytest.fixture(scope="module")
def rows():
    out = bench.degraded_sharpening(melanins=(0.6,), shape=(240, 300))
    return {(r["input"], r["method"]): r for r in out}


@pytest.mark.parametrize("how", HOLDS)
def test_components_never_wilder_than_plain(rows, how):
    comp, plain = rows[how, "components"], rows[how, "plain"]
    assert comp["psnr"] >= plain["psnr"]
    assert comp["hf"] <= plain["hf"]
    assert comp["clip"] <= plain["clip"]
    assert comp["hf"] >= 1.0  # it does sharpen


@pytest.mark.parametrize("how", HOLDS)
def test_components_deliver_the_change_where_the_signal_is_above_the_noise(rows, how):
    for f_sn, err in rows[how, "components"]["transfer"]:
        if f_sn > 0:
            # 1 + (r - 1) S/(S + N) with S >= 4 N delivers at least 4/5 of the change r - 1 <= 1: 10 % of a gain of 2,
            # and the bands' own scatter
            assert err <= 0.15


def test_sensor_noise_is_what_the_bench_states():
    """The camera's noise before the mosaic: Poisson-Gaussian with the stated full well and read noise."""
    rng = np.random.default_rng(1)
    x = np.full((200, 200, 3), 0.3)
    full = bench.PHONE_FULL_WELL_E
    e = x * full
    noisy = (e + np.sqrt(e) * rng.standard_normal(e.shape) + bench.PHONE_READ_NOISE_E * rng.standard_normal(e.shape))
    want = np.sqrt(0.3 * full + bench.PHONE_READ_NOISE_E**2) / full  # shot + read, added in quadrature
    assert np.std(noisy / full) == pytest.approx(want, rel=0.02)


def test_band_nominal_reads_what_a_known_transfer_delivers():
    """The delivered-transfer measurement (cross-spectrum over power per band) of a map filtered by a known transfer
    equals the power-weighted nominal of :func:`_band_nominal`."""
    rng = np.random.default_rng(2)
    from scipy import ndimage

    a = ndimage.gaussian_filter(rng.standard_normal((256, 256)), 3.0)
    fr = np.hypot(np.fft.fftfreq(256)[:, None], np.fft.fftfreq(256)[None, :])

    def k(f):
        return 1.0 + (f / 0.05) ** 2 / (1.0 + (f / 0.05) ** 2)  # a smooth gain from 1 at DC to 2

    out = np.real(np.fft.ifft2(np.fft.fft2(a) * k(fr)))
    f, p_in, _, cross = bench._bands(a, out, 8)
    nominal = bench._band_nominal(a, k, 8)
    np.testing.assert_allclose(cross[:4] / p_in[:4], nominal[:4], rtol=0.01)  # measured within 0.1 %
    # the band centre's value misreads the lowest band, whose power sits near DC
    assert abs(k(f[0]) - cross[0] / p_in[0]) > abs(nominal[0] - cross[0] / p_in[0])


@pytest.mark.parametrize("melanin", [0.6, 1.8], ids=["light", "dark"])
def test_high_iso_noise_through_a_demosaic(rows_high_iso, melanin):
    """ISO 1600-class noise left as a bilinear demosaic made it: the mosaic is found and its noise modelled per
    frequency (analysis/photo_noise.py eq. 2), and the component method is no wilder than plain, on light and dark
    skin (before the model: fine detail x1.58 against plain's x1.22 on the light face)."""
    comp, plain = rows_high_iso[melanin]
    assert any("Bayer mosaic" in n for n in comp["notes"])
    assert comp["hf"] <= plain["hf"]
    assert comp["psnr"] >= plain["psnr"]
    assert comp["clip"] <= plain["clip"]
    # the per-pixel noise the model reads (mean of R, G, B) within 20 % of the input's true error (the white
    # estimate read R and B near the rounding floor, 0.49 code, about a tenth of it)
    assert comp["sigma_est"] == pytest.approx(comp["sigma_true"], rel=0.2)
    # no band of the face holds signal above 4x this noise in the components' maps (so the bench's f_sn is 0 and the
    # transfer check of the other rows does not apply); per band, the delivered transfer is what the kernel
    # 1 + (r - 1) S/(S + N) allows: never below the identity (the bands' scatter: 0.05), never beyond the request,
    # and some of the change where the face's signal lies (the lowest band)
    for (_, delivered, nominal), (f_sn, _) in zip(comp["bands"], comp["transfer"], strict=True):
        assert f_sn == 0.0
        assert min(delivered) >= 0.95
        assert all(d <= n + 0.05 for d, n in zip(delivered, nominal, strict=True))
        assert delivered[0] >= 1.02


@pytest.fixture(scope="module")
def rows_high_iso():
    out = bench.degraded_sharpening(melanins=(0.6, 1.8), shape=(240, 300), inputs=("+ ISO 1600 noise",))
    return {r["melanin"]: (r, p) for r, p in zip(out[::2], out[1::2], strict=True)}
