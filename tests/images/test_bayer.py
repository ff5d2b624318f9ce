"""Bayer helpers: channel maps, views, binning and re-mosaicking (property tests)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from labrig.analysis import bayer
from labrig.errors import InputError

patterns = st.sampled_from(bayer.PATTERNS)


def test_tile_matches_letters():
    assert bayer.tile("RGGB").tolist() == [[0, 1], [1, 2]]
    assert bayer.tile("bggr").tolist() == [[2, 1], [1, 0]]
    assert bayer.tile("GRBG").tolist() == [[1, 0], [2, 1]]
    assert bayer.tile("GBRG").tolist() == [[1, 2], [0, 1]]


def test_bad_pattern_names_input():
    with pytest.raises(InputError, match="pattern"):
        bayer.tile("RGBG")
    with pytest.raises(InputError, match="even"):
        bayer.bin2x2(np.zeros((3, 4)), "RGGB")


@given(patterns, st.integers(1, 9), st.integers(1, 9))
def test_channel_map_counts(pattern, h, w):
    cmap = bayer.channel_map(pattern, (h, w))
    assert cmap.shape == (h, w)
    if h % 2 == 0 and w % 2 == 0:
        counts = np.bincount(cmap.ravel(), minlength=3)
        assert counts.tolist() == [h * w // 4, h * w // 2, h * w // 4]


@given(patterns, st.integers(0, 3), st.integers(0, 3))
def test_shift_pattern_matches_crop(pattern, r0, c0):
    full = bayer.channel_map(pattern, (8, 8))
    crop = full[r0:r0 + 4, c0:c0 + 4]
    assert np.array_equal(bayer.channel_map(bayer.shift_pattern(pattern, r0, c0), (4, 4)), crop)


def test_split_are_views_at_the_right_sites():
    m = np.arange(16, dtype=np.uint16).reshape(4, 4)
    p = bayer.split(m, "GRBG")
    assert np.shares_memory(p.r, m) and np.shares_memory(p.b, m)
    assert p.r.tolist() == [[1, 3], [9, 11]]
    assert p.b.tolist() == [[4, 6], [12, 14]]
    assert p.g1.tolist() == [[0, 2], [8, 10]]  # same row as red
    assert p.g2.tolist() == [[5, 7], [13, 15]]


@settings(max_examples=40, deadline=None)
@given(patterns, arrays(np.float64, st.tuples(st.integers(1, 6), st.integers(1, 6), st.just(3)),
                        elements=st.floats(-1e6, 1e6)))
def test_bin_of_expand_is_identity(pattern, half):
    m = bayer.expand(half, pattern)
    assert m.shape == (2 * half.shape[0], 2 * half.shape[1])
    assert np.array_equal(bayer.bin2x2(m, pattern), half)


@settings(max_examples=40, deadline=None)
@given(patterns, arrays(np.int64, st.tuples(st.integers(1, 5), st.integers(1, 5), st.just(3)),
                        elements=st.integers(0, 65535)))
def test_mosaic_of_block_constant_image_bins_back(pattern, half):
    full = np.repeat(np.repeat(half, 2, axis=0), 2, axis=1)  # constant on each 2x2 block
    m = bayer.mosaic(full, pattern)
    assert np.array_equal(bayer.bin2x2(m, pattern), half.astype(np.float64))
    # Each pixel kept exactly its own channel.
    cmap = bayer.channel_map(pattern, m.shape)
    assert np.array_equal(m, np.take_along_axis(full, cmap[..., None], axis=2)[..., 0])


def test_green_is_mean_of_two_greens_and_mask():
    m = np.array([[10, 20], [40, 7]], dtype=np.uint16)  # RGGB: R=10, G=20, G=40, B=7
    assert bayer.bin2x2(m, "RGGB")[0, 0].tolist() == [10.0, 30.0, 7.0]
    valid = np.array([[True, False], [True, True]])
    assert bayer.bin_mask(valid, "RGGB")[0, 0].tolist() == [True, False, True]


def _scene(pattern_shape, kind):
    """A smooth full-resolution RGB scene (function of sensor coordinates) and its values at tile centres."""
    h, w = pattern_shape

    def f(y, x, c):
        if kind == "poly":  # cubic: the interpolator is exact for degree <= 7
            return 1.0 + 0.01 * (c + 1) * y - 0.02 * x + 1e-4 * x * y + 3e-6 * (y ** 3 - 2 * x ** 3) / (c + 1)
        return 1.0 + 0.3 * np.sin(2 * np.pi * (y / (23.0 + c) + x / (31.0 - c))) + 0.002 * (x - y)

    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    full = np.stack([f(yy, xx, c) for c in range(3)], -1)
    cy, cx = np.mgrid[0:h // 2, 0:w // 2].astype(np.float64) * 2 + 0.5  # tile centres, sensor coordinates
    centres = np.stack([f(cy, cx, c) for c in range(3)], -1)
    return full, centres


@pytest.mark.parametrize("pattern", bayer.PATTERNS)
@pytest.mark.parametrize("kind", ["poly", "wave"])
def test_centre_binned_puts_every_channel_at_the_tile_centre(pattern, kind):
    full, centres = _scene((96, 128), kind)
    binned = bayer.bin2x2(bayer.mosaic(full, pattern), pattern)
    out, v = bayer.centre_binned(binned, pattern)
    assert v is None
    inner = (slice(4, -4), slice(4, -4))  # the symmetric extension approximates the outer 3-4 pixels
    err = np.abs(out - centres)[inner]
    before = np.abs(binned - centres)[inner]
    # green: the mean of the two diagonal greens is centred already (exact for a linear scene, and
    # returned unchanged)
    np.testing.assert_array_equal(out[..., 1], binned[..., 1])
    for c in (0, 2):
        if kind == "poly":
            assert err[..., c].max() < 1e-9
        else:  # about 1/23 cycles per sensor pixel: 0.09 of the superpixel Nyquist
            assert err[..., c].max() < 5e-6
        assert before[..., c].max() > 5e-3  # the uncentred sample really is off (1000 times more)


def test_centre_binned_keeps_constants_exactly_to_the_edges():
    img = np.full((10, 14, 3), 0.37)
    out, _ = bayer.centre_binned(img, "RGGB")
    np.testing.assert_allclose(out, img, rtol=1e-14)


@pytest.mark.parametrize("pattern", bayer.PATTERNS)
def test_centre_binned_spreads_invalid_samples_to_exactly_the_outputs_they_reach(pattern):
    rng = np.random.default_rng(0)
    img = rng.uniform(0.5, 1.0, size=(40, 40, 3))
    valid = np.ones(img.shape, bool)
    valid[20, 15, :] = False
    img[20, 15, :] = np.inf  # a saturated superpixel's value must not reach any output kept valid
    out, v = bayer.centre_binned(img, pattern, valid)
    assert v is not None and np.all(np.isfinite(out[v]))
    filters = bayer.centring_filters(pattern)
    for c in range(3):
        (ky, wy), (kx, wx) = filters[c]
        # output i uses inputs i + k0 .. i + k0 + len(w) - 1, so the input at p spoils i = p - k0 - len(w) + 1 .. p - k0
        rows = np.arange(20 - ky - len(wy) + 1, 20 - ky + 1)
        cols = np.arange(15 - kx - len(wx) + 1, 15 - kx + 1)
        expect = np.ones((40, 40), bool)
        expect[np.ix_(rows, cols)] = False
        np.testing.assert_array_equal(v[..., c], expect)
        # and every output kept valid equals the centring of an image whose bad sample is anything finite
        other = img.copy()
        other[20, 15, :] = 123.0
        out2, _ = bayer.centre_binned(other, pattern, valid)
        np.testing.assert_array_equal(out[..., c][expect], out2[..., c][expect])
    assert len(filters[0][0][1]) == 8 and len(filters[2][1][1]) == 8
    assert filters[1][0][1].tolist() == [1.0] and filters[1][1][1].tolist() == [1.0]
    with pytest.raises(InputError, match="valid"):
        bayer.centre_binned(img, pattern, valid[..., 0])


@pytest.mark.parametrize("pattern", ["RGGB", "GBRG"])
@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (2, 20), (3, 3), (20, 3), (5, 5)])
def test_centre_binned_small_images_with_invalid_samples(pattern, shape):
    """Frames narrower than the 8 taps: the symmetric extension reads only samples that nearer taps reach,
    so an invalid sample still spoils exactly the outputs that change with it (checked by perturbing it)."""
    rng = np.random.default_rng(sum(shape))
    img = rng.uniform(0.5, 1.0, size=shape + (3,))
    valid = np.ones(img.shape, bool)
    valid[0, 0, :] = False
    out, v = bayer.centre_binned(img, pattern, valid)
    other = img.copy()
    other[0, 0, :] = 7.0
    out2, _ = bayer.centre_binned(other, pattern, valid)
    assert v is not None
    changed = out != out2
    np.testing.assert_array_equal(changed[..., [0, 2]], ~v[..., [0, 2]])  # R and B: invalid exactly where spoilt
    np.testing.assert_allclose(bayer.centre_binned(np.full(shape + (3,), 0.4), pattern)[0], 0.4, rtol=1e-13)
