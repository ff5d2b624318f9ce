"""Push-pull fill (analysis/fill.py) and the 8-bit density noise model (analysis/photo_noise.py) against
independent values: exact data kept, a maximum principle, and a Monte Carlo of quantized sRGB codes."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis.fill import push_pull_fill
from labrig.analysis.photo_noise import (
    QUANTIZATION_SIGMA,
    estimate_code_sigma,
    linear_density_noise,
    srgb8_density_noise,
)
from labrig.errors import InputError
from labrig.imageio import linear_to_srgb, srgb_to_linear


def test_fill_keeps_data_and_stays_within_its_range():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(3, 70, 93))
    w = np.zeros((70, 93))
    w[10:40, 20:50] = 1.0
    w[50:60, 70:90] = 1.0
    g = push_pull_fill(f, w)
    np.testing.assert_array_equal(g[:, w == 1], f[:, w == 1])
    for k in range(3):  # a weighted-mean pyramid cannot leave the data's range (maximum principle)
        lo, hi = f[k][w == 1].min(), f[k][w == 1].max()
        assert lo - 1e-12 <= g[k].min() and g[k].max() <= hi + 1e-12


def test_fill_of_a_constant_is_that_constant_and_is_smooth():
    w = np.zeros((64, 64))
    w[:, :16] = 1.0
    g = push_pull_fill(np.where(w > 0, 2.5, np.nan), w)
    np.testing.assert_allclose(g, 2.5, rtol=1e-6)  # the pyramid runs in float32
    y, x = np.mgrid[0:64, 0:64]
    ramp = 0.1 * y  # harmonic, varying along the edge: the fill continues it with no step at the edge
    steps = {r: np.max(np.abs(np.diff(push_pull_fill(ramp, w, sweeps=r), axis=1))[16:48]) for r in (0, 4)}
    assert steps[4] < 0.5 * steps[0]  # the relaxation halves push-pull's seam (measured 0.10 against 0.21)


def test_fill_refuses_what_it_cannot_do():
    with pytest.raises(InputError, match="0 everywhere"):
        push_pull_fill(np.ones((8, 8)), np.zeros((8, 8)))
    with pytest.raises(InputError, match="same"):
        push_pull_fill(np.ones((8, 8)), np.ones((8, 9)))
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        push_pull_fill(np.ones((8, 8)), np.full((8, 8), 2.0))


@pytest.mark.parametrize("code", [12, 30, 80, 160, 240])
def test_density_noise_matches_a_monte_carlo_of_noisy_codes(code):
    """Eq. (1) of photo_noise: std of -ln(decode(q + noise)) for codes with Gaussian noise of 1.5 codes."""
    rng = np.random.default_rng(code)
    sigma_q = 1.5
    q = code + sigma_q * rng.standard_normal(200_000)
    d = -np.log(srgb_to_linear(np.clip(q, 0.5, 255) / 255.0))
    x = srgb_to_linear(np.array([[[code / 255.0] * 3]]))
    predicted = srgb8_density_noise(x, sigma_q)[0, 0, 0]
    assert np.std(d) == pytest.approx(predicted, rel=0.05)


def test_density_noise_grows_towards_black_and_never_below_quantization():
    x = srgb_to_linear(np.array([[[5, 50, 200]]]) / 255.0)
    n = srgb8_density_noise(x, 0.0)[0, 0]  # clamped up to the quantization floor
    assert n[0] > n[1] > n[2]
    # the toe: d = -ln(v / 12.92) -> sigma = sigma_q / q for q codes
    assert n[0] == pytest.approx(QUANTIZATION_SIGMA / 5, rel=1e-3)
    assert linear_density_noise(np.full((1, 1, 3), 0.5), 0.01)[0, 0, 0] == pytest.approx(0.02)


def test_immerkaer_estimate_recovers_injected_noise_on_texture():
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:256, 0:256]
    smooth = 120 + 40 * np.sin(x / 20.0) * np.cos(y / 27.0)  # texture the operator must not count
    img = np.stack([smooth + s * rng.standard_normal(smooth.shape) for s in (1.0, 2.0, 4.0)], axis=-1)
    est = estimate_code_sigma(img)
    np.testing.assert_allclose(est, [1.0, 2.0, 4.0], rtol=0.06)


def test_srgb_codes_round_trip_exactly():
    """The skin edit leaves weight-0 pixels as decoded; re-encoding them must give the same codes."""
    codes = np.arange(256) / 255.0
    again = np.round(linear_to_srgb(srgb_to_linear(codes)) * 255.0)
    np.testing.assert_array_equal(again, np.arange(256))
