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
# all but ISO 1600-class noise left as the demosaic made it (the xfail below); a denoised ISO 1600 holds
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


@pytest.mark.xfail(strict=True, reason="where it fails (docs/real_images.md): ISO 1600-class noise through a bilinear "
                   "demosaic is low-passed; Immerkaer's white estimate reads R and B near the floor and the component "
                   "method sharpens the noise more than plain")
def test_high_iso_noise_through_a_demosaic(rows_high_iso):
    comp, plain = rows_high_iso
    assert comp["hf"] <= plain["hf"]


@pytest.fixture(scope="module")
def rows_high_iso():
    out = bench.degraded_sharpening(melanins=(0.6,), shape=(240, 300), inputs=("+ ISO 1600 noise",))
    return out[0], out[1]
