"""Raw linearization, normalization and HDR merge against synthetic frames with known radiance."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis import raw
from labrig.errors import InputError

BLACK, WHITE, GAIN, READ_E = 64, 4095, 2.0, 5.0


def render(rate, t, rng, *, black=BLACK, white=WHITE):
    """Camera forward model: Poisson electrons, Gaussian read noise, 1-DN quantization, hard saturation."""
    electrons = rng.poisson(np.asarray(rate) * t * GAIN)
    counts = electrons / GAIN + rng.normal(0.0, READ_E / GAIN, np.shape(rate)) + black
    return np.clip(np.round(counts), 0, white).astype(np.uint16)


def test_linearize_black_and_saturation_mask_not_clipped():
    r = np.array([[64, 100], [4094, 4095]], dtype=np.uint16)
    lin, ok = raw.linearize(r, 64, 4095, saturation_margin=1)
    assert lin.tolist() == [[0.0, 36.0], [4030.0, 4031.0]]  # the saturated values are kept, not clipped
    assert ok.tolist() == [[True, True], [False, False]]


def test_linearize_dark_replaces_black_and_per_channel_levels():
    r = np.full((4, 4), 200, dtype=np.uint16)
    dark = np.full((4, 4), 70.5)
    lin, _ = raw.linearize(r, 64, 4095, dark=dark)
    assert np.allclose(lin, 129.5)
    lin, _ = raw.linearize(r, [60, 62, 64], 4095, pattern="RGGB")  # R, G, B
    assert lin[0, 0] == 140 and lin[0, 1] == 138 and lin[1, 0] == 138 and lin[1, 1] == 136
    lin, _ = raw.linearize(r, np.array([[1, 2], [3, 4]]), 4095)  # per tile position
    assert lin[:2, :2].tolist() == [[199, 198], [197, 196]]
    with pytest.raises(InputError, match="pattern"):
        raw.linearize(r, [60, 62, 64], 4095)
    with pytest.raises(InputError, match="raw"):
        raw.linearize(np.array([[np.nan, 1.0]]), 0, 10)
    with pytest.raises(InputError, match="dark"):
        raw.linearize(r, 64, 4095, dark=np.zeros((2, 2)))


def test_normalize_masks_bad_reference():
    im = np.ones((2, 2, 3))
    ref = np.array([2.0, 0.0, 4.0])
    ratio, ok = raw.normalize(im, ref)
    assert ok[..., 1].sum() == 0 and ratio[..., 1].max() == 0.0
    assert np.allclose(ratio[..., 0], 0.5) and np.allclose(ratio[..., 2], 0.25)
    flat = np.array([[1.0, 3.0], [1.0, 3.0]])
    out, ok = raw.normalize(np.array([[2.0, 6.0], [2.0, 6.0]]), flat, unit_mean=True)
    assert ok.all() and np.allclose(out, 4.0)  # flat-fielded, still in counts


@pytest.fixture(scope="module")
def bracket():
    rng = np.random.default_rng(5)
    trials, rates = 400, np.geomspace(30.0, 3.0e6, 48)
    rate = np.broadcast_to(rates, (trials, rates.size))
    t = [1e-3, 1e-2, 1e-1]
    frames = [render(rate, ti, rng) for ti in t]
    return rates, t, frames


def test_merge_is_unbiased_with_predicted_variance(bracket):
    rates, t, frames = bracket
    m = raw.merge_exposures(frames, t, BLACK, WHITE, gain_e_per_count=GAIN, read_noise_e=READ_E)
    assert m.valid.all() and not m.saturated.any()
    k = m.rate.shape[0]
    mean = m.rate.mean(axis=0)
    pred_var = m.variance.mean(axis=0)
    z = (mean - rates) / np.sqrt(pred_var / k)
    assert np.abs(z).max() < 4.0, z  # unbiased at every radiance, including right below saturation
    ratio = m.rate.var(axis=0, ddof=1) / pred_var
    assert 0.9 < ratio.mean() < 1.1 and ratio.min() > 0.7 and ratio.max() < 1.4, ratio


def test_weighting_beats_plain_average(bracket):
    rates, t, frames = bracket
    m = raw.merge_exposures(frames, t, BLACK, WHITE, gain_e_per_count=GAIN, read_noise_e=READ_E)
    num = np.zeros(m.rate.shape)
    cnt = np.zeros(m.rate.shape)
    for f, ti in zip(frames, t, strict=True):
        lin, ok = raw.linearize(f, BLACK, WHITE)
        num += np.where(ok, lin / ti, 0.0)
        cnt += ok
    plain = num / cnt
    rel_mse_w = (((m.rate - rates) / rates) ** 2).mean(axis=0)
    rel_mse_p = (((plain - rates) / rates) ** 2).mean(axis=0)
    assert np.all(rel_mse_w <= rel_mse_p * 1.05)
    assert np.median(rel_mse_p / rel_mse_w) > 5.0


def test_merge_flags_pixels_saturated_everywhere_and_uses_darks():
    rng = np.random.default_rng(1)
    rate = np.array([[1e3, 1e8]])
    t = [1e-3, 1e-2]
    frames = [render(rate, ti, rng, black=100) for ti in t]
    darks = np.full((2,) + rate.shape, 100.0)
    m = raw.merge_exposures(frames, t, 0, WHITE, gain_e_per_count=GAIN, read_noise_e=READ_E, darks=darks)
    assert m.valid.tolist() == [[True, False]] and m.saturated.tolist() == [[False, True]]
    rate, var, valid = m  # unpacks as (rate, variance, valid)
    assert rate is m.rate and var is m.variance and valid is m.valid
    assert m.rate[0, 1] == pytest.approx((WHITE - 100) / 1e-3)  # lower bound, finite
    assert abs(m.rate[0, 0] - 1e3) < 5 * np.sqrt(m.variance[0, 0])
    assert np.all(np.isfinite(m.variance))
    with pytest.raises(InputError, match="exposures_s"):
        raw.merge_exposures(frames, [1e-3], 0, WHITE, gain_e_per_count=GAIN, read_noise_e=READ_E)


@pytest.mark.parametrize("case", ["bayer", "rgb", "darks"])
def test_merge_by_blocks_of_rows_equals_the_whole_frame_bit_for_bit(monkeypatch, case):
    """merge_exposures merges a frame block by block of rows (MERGE_BLOCK_ELEMENTS, for the CPU's caches): every
    step is per pixel, so any block size gives the merge of the whole frame at once, bit for bit, the levels of a
    Bayer tile following the frame's rows across blocks that start at odd rows."""
    rng = np.random.default_rng(11)
    h, w = 37, 24
    yy, xx = np.mgrid[0:h, 0:w]
    rate = 1e8 * np.exp(-((yy - h / 2) ** 2 + (xx - w / 2) ** 2) / 20.0) + 50.0  # saturated in every frame at the top
    t = [1e-4, 1e-3, 1e-2, 1e-1]
    kw: dict = {"gain_e_per_count": GAIN, "read_noise_e": READ_E}
    if case == "rgb":
        rate = rate[..., None] * np.array([1.0, 0.6, 0.3])
        black, white = np.array([60.0, 64.0, 70.0]), WHITE
    else:
        black, white = np.array([[60.0, 62.0], [63.0, 66.0]]), np.array([4000.0, 4095.0, 3900.0])
        kw["pattern"] = "RGGB"
    frames = [render(rate, ti, rng) for ti in t]
    if case == "darks":
        kw["darks"] = np.stack([BLACK + rng.normal(0.0, 1.0, rate.shape) for _ in t])
    per_row = int(np.prod(rate.shape[1:]))
    monkeypatch.setattr(raw, "MERGE_BLOCK_ELEMENTS", 10**9)
    whole = raw.merge_exposures(frames, t, black, white, **kw)
    assert whole.saturated.any() and whole.valid.any() and (whole.n_used < len(t)).any()  # saturation exercised
    for rows in (1, 2, 5, 7):
        monkeypatch.setattr(raw, "MERGE_BLOCK_ELEMENTS", rows * per_row)
        m = raw.merge_exposures(frames, t, black, white, **kw)
        for f in ("rate", "variance", "valid", "n_used", "saturated"):
            assert np.array_equal(getattr(m, f), getattr(whole, f)), (rows, f)
    bad = [f.astype(np.float64) for f in frames]
    bad[2][-1, 0] = np.nan  # in the last block: still refused
    monkeypatch.setattr(raw, "MERGE_BLOCK_ELEMENTS", 5 * per_row)
    with pytest.raises(InputError, match="NaN"):
        raw.merge_exposures(bad, t, black, white, **kw)


def test_linearize_rgb_frame_with_per_channel_black():
    r = np.full((2, 2, 3), 100, dtype=np.uint16)
    lin, ok = raw.linearize(r, [10, 20, 30], 4095)
    assert lin[0, 0].tolist() == [90.0, 80.0, 70.0] and ok.all()


def test_declared_linear_maximum_masks_counts_below_the_container_maximum():
    # A Sony ARW declares 15360 inside a 14-bit container: 15360..16383 are clipped, not measured.
    r = np.array([[15359, 15360, 16000, 16383]], dtype=np.uint16)
    _, ok = raw.linearize(r, 512, 15360)
    assert ok.tolist() == [[True, False, False, False]]
    # per colour (a 2x2 Bayer-tile white level, as camera_rawfolder puts in Frame.meta["white_level_tile"])
    tile = np.array([[15400, 15800], [15800, 15200]])
    mosaic = np.full((4, 4), 15500, dtype=np.uint16)
    _, ok = raw.linearize(mosaic, 512, tile)
    assert ok[:2, :2].tolist() == [[False, True], [True, False]]
    _, ok_min = raw.linearize(mosaic, 512, tile.min())  # the single conservative level masks every colour
    assert not ok_min.any()
