"""The fast paths of the PSF change agree with the straightforward formulas they replace.

- Kernel grids: values under the flush level are exactly 0 (no subnormals reach the spectra), the grid is
  cropped to its band, and the cropped, mirrored multiply equals the full-grid product of the kernel.
- A buffer reused across channels with shrinking bands keeps no stale values.
- change_translucency's planar result ``max(diffuse, floor) * T[h] / h * T[s] / s`` equals the density form
  ``white * exp(-(d - b_H c_H - c_S)) * T[h] * T[s]`` computed with change_psf per map.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft as sfft
from hypothesis import given, settings
from hypothesis import strategies as st

from labrig.analysis import deconvolution as D
from labrig.analysis import translucency as T

P = 0.05


def _full_kernel(src, tgt, shape, nsr, noise):
    fr = D._freq_radius(shape, P)
    return D.wiener_kernel(fr, src, tgt, D._lambda(nsr, noise, fr))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(96, 120), (97, 121)])
def test_kernel_grid_band_flush_and_mirror_equal_the_full_kernel(dtype, shape):
    src, tgt = D.gaussian_transfer(0.05), D.gaussian_transfer(0.2)  # broader target: band-limited kernel
    df = 1.0 / (32.0 * max(shape) * P)
    tab = D._table(src, tgt, None, 0.0, df, math.hypot(0.5 / P, 0.5 / P))
    grid = D._kernel_grid(tab, shape, P, df, ("test-grid", shape, np.dtype(dtype).str), dtype)
    nh, nxh = shape[0] // 2 + 1, shape[1] // 2 + 1
    assert grid.dtype == dtype and grid.shape[0] < nh and grid.shape[1] < nxh  # cropped to the band
    tiny = np.finfo(dtype).tiny
    assert not np.any((grid != 0) & (np.abs(grid) < tiny))  # no subnormals
    tau = D._flush_level(shape[0] * shape[1], dtype)
    assert not np.any((grid != 0) & (np.abs(grid) < tau))
    spec = np.random.default_rng(1).standard_normal((shape[0], nxh)).astype(dtype) * (1 + 1j)
    out = np.full_like(spec, np.nan)  # anything: every element must be written
    D._apply_kernel(spec, grid, out)
    ref = spec * _full_kernel(src, tgt, shape, None, 0.0)
    # interpolation of the 1/32-spaced table and the flush (|K| < tau) are the only differences
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, ref, atol=2e-4 * np.max(np.abs(spec)))


@settings(max_examples=30, deadline=None)
@given(st.integers(4, 33), st.integers(4, 33), st.lists(st.tuples(st.integers(0, 17), st.integers(0, 17)),
                                                         min_size=1, max_size=4))
def test_reused_buffer_with_changing_bands_equals_fresh_products(ny, nx, bands):
    nh, nxh = ny // 2 + 1, nx // 2 + 1
    rng = np.random.default_rng(ny * 64 + nx)
    spec = rng.standard_normal((ny, nxh)) + 1j * rng.standard_normal((ny, nxh))
    buf = np.zeros_like(spec)
    written: tuple[int, int] | None = (0, 0)
    for ry, rx in bands:
        ry, rx = min(ry, nh), min(rx, nxh)
        k = rng.random((ry, rx))
        full = np.zeros((nh, nxh))
        full[:ry, :rx] = k
        ref = np.empty_like(spec)
        D._apply_kernel(spec, full, ref)  # the uncropped half grid
        written = D._apply_kernel(spec, k, buf, written)
        np.testing.assert_array_equal(buf, ref)
    inplace = spec.copy()
    D._apply_kernel(inplace, k, inplace)
    np.testing.assert_array_equal(inplace, ref)


def _density_form(dif, sep, src, tgt, white=1.0):
    """The straightforward component change (density, then exp) with change_psf per map, float64."""
    B = np.asarray(sep.B)
    st, tt = T.as_transfers(src), T.as_transfers(tgt)
    w = np.broadcast_to(np.asarray(white, float), (3,))
    ch = sep.hemoglobin - sep.hemoglobin.mean()
    cs = sep.shading - sep.shading.mean()
    s_out, _ = D.change_psf(np.exp(-cs), st, tt, P, noise=0.0)
    out = np.empty(dif.shape)
    for k in range(3):
        h_out, _ = D.change_psf(np.exp(-B[k, 1] * ch), [st[k]], [tt[k]], P, noise=0.0)
        d = -np.log(np.maximum(dif[..., k], w[k] / 131070.0) / w[k])
        out[..., k] = w[k] * np.exp(-(d - B[k, 1] * ch - cs)) * h_out[0] * s_out[k]
    return out


@pytest.mark.parametrize("white", [1.0, (0.9, 1.1, 1.3)])
def test_planar_result_equals_the_density_form(scenes, white):
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((72, 90), np.random.default_rng(21)), src, P)
    dif = dif * np.broadcast_to(np.asarray(white, float), (3,))
    dif[5:8, 5:9, 1] = 0.0  # floored pixels take the floor in both forms
    sep = T.separate_with_basis(dif, white=white)
    tgt = src.scaled(1.4)
    res = T.change_translucency(dif, None, sep, src, tgt, P, noise=0.0, white=white)
    ref = _density_form(dif, sep, src, tgt, white)
    np.testing.assert_allclose(res.diffuse, ref, rtol=1e-9)
    assert res.report["n_floored"] == 12 and res.report["n_above_white"] == 0
    # the components are the changed linear maps, in the working precision
    assert res.components["hemoglobin"].dtype == res.components["shading"].dtype == np.float64


def test_one_channel_skipped_in_a_component(scenes):
    # Source == target in R only: that channel's shading and hemoglobin are copied, the others filtered.
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((64, 80), np.random.default_rng(22)), src, P)
    sep = T.separate_with_basis(dif)
    st, tt = list(T.as_transfers(src)), list(T.as_transfers(src.scaled(1.5)))
    tt[0] = st[0]
    res = T.change_translucency(dif, None, sep, st, tt, P, noise=0.0)
    assert [f.skipped for f in res.filters["shading"]] == [True, False, False]
    assert [f.skipped for f in res.filters["hemoglobin"]] == [True, False, False]
    np.testing.assert_allclose(res.diffuse[..., 0], dif[..., 0], rtol=1e-12)
    np.testing.assert_allclose(res.diffuse, _density_form(dif, sep, st, tt), rtol=1e-9)


def test_masked_counts_and_box(scenes):
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((80, 100), np.random.default_rng(23)), src, P)
    dif[2:4, 2:4] = 0.0  # floored, outside the mask: not counted
    dif[30:32, 40:43] = 0.0  # floored, inside
    dif[50:52, 60:62] = 1.5  # above white, inside
    mask = np.zeros(dif.shape[:2], bool)
    mask[20:60, 30:80] = True
    sep = T.separate_with_basis(dif)
    res = T.change_translucency(dif, None, sep, src, src.scaled(1.5), P, mask=mask, noise=0.0)
    assert res.report["n_floored"] == 6 and res.report["n_above_white"] == 4
    np.testing.assert_array_equal(res.diffuse[~mask], dif[~mask])
    full = T.change_translucency(dif, None, sep, src, src.scaled(1.5), P, noise=0.0)
    inner = np.zeros_like(mask)
    inner[35:45, 45:65] = True  # far from the box edge (kernel radius): the box frame's real context holds
    assert np.max(np.abs(res.diffuse[inner] - full.diffuse[inner])) < 1e-3 * np.max(dif)


def test_broad_target_matches_direct_filtering(scenes):
    # A target much broader than the source: the kernel falls through 1e-38 long before Nyquist, and is cut
    # to its band; the result still matches a direct float64 filtering with the whole kernel.
    x = (1.0 + 0.2 * scenes.powerlaw((128, 160), 3.0, np.random.default_rng(24))).astype(np.float32)
    src, tgt = D.gaussian_transfer(0.02), D.gaussian_transfer(0.3)
    out, _ = D.change_psf(x, [src], [tgt], P, noise=0.0)
    ref = sfft.irfft2(sfft.rfft2(np.pad(x.astype(np.float64), 40, mode="symmetric"))
                      * _full_kernel(src, tgt, (208, 240), None, 0.0), s=(208, 240))[40:-40, 40:-40]
    assert np.max(np.abs(out[0] - ref)) < 5e-3  # differs only by padding size and float32


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 9), st.integers(1, 9), st.integers(0, 30), st.integers(0, 30), st.integers(0, 30),
       st.integers(0, 30))
def test_in_place_reflection_equals_numpy_symmetric_pad(h, w, top, bottom, left, right):
    x = np.random.default_rng(h * 10 + w).random((h, w))
    f = np.full((h + top + bottom, w + left + right), np.nan)
    f[top:top + h, left:left + w] = x
    D._reflect_fill(f[top:top + h], 1, left, left + w)
    D._reflect_fill(f, 0, top, top + h)
    np.testing.assert_array_equal(f, np.pad(x, ((top, bottom), (left, right)), mode="symmetric"))


@pytest.mark.parametrize("box", [(0, 40, 0, 50), (10, 30, 5, 45), (0, 12, 38, 50)])
@pytest.mark.parametrize("r", [0, 3, 17, 60])
def test_frame_into_scratch_equals_a_fresh_frame(box, r):
    x = np.random.default_rng(r).random((40, 50)).astype(np.float32)
    fresh, off, shape = D._frame(x, box, r)
    scratch: list[np.ndarray] = [np.full(10, np.nan, np.float32)]  # too small: replaced
    for _ in range(2):  # the second call reuses the buffer
        into, off2, shape2 = D._frame(x, box, r, scratch)
        assert (off2, shape2) == (off, shape) and into.shape == shape
        np.testing.assert_array_equal(into, fresh)
    if not np.shares_memory(fresh, x):
        assert np.shares_memory(into, scratch[0])


def test_result_does_not_depend_on_the_number_of_threads(scenes, monkeypatch):
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((150, 120), np.random.default_rng(25)), src, P).astype(np.float32)
    sep = T.separate_with_basis(dif)
    sep = T.Components(*(np.asarray(a, np.float32) for a in (sep.melanin, sep.hemoglobin, sep.shading)), sep.B)
    out = []
    for workers in (1, 2, 3):
        monkeypatch.setattr(D, "FFT_WORKERS", workers)
        monkeypatch.setattr(D, "_BLOCK", 512)  # many blocks even on a small image
        res = T.change_translucency(dif, None, sep, src, src.scaled(1.5), P, noise=0.0)
        out.append((res.diffuse, res.components["hemoglobin"], res.components["shading"]))
    for other in out[1:]:
        for a, b in zip(out[0], other, strict=True):
            np.testing.assert_array_equal(a, b)


def test_rows_runs_every_block_once_in_order():
    rows = D._Rows(3)
    try:
        for n_rows, n_cols in ((1, 5), (7, 1 << 17), (1000, 300)):
            got = rows.run(lambda rs: (rs.start, rs.stop), n_rows, n_cols)
            assert [a for a, _ in got] == sorted(a for a, _ in got) and got[0][0] == 0 and got[-1][1] == n_rows
            assert all(b == c for (_, b), (c, _) in zip(got[:-1], got[1:], strict=True))
            whole = rows.run(lambda rs: (rs.start, rs.stop), n_rows, n_cols, whole=True)
            assert whole[0][0] == 0 and whole[-1][1] == n_rows and len(whole) <= 3
    finally:
        rows.close()


@settings(max_examples=30, deadline=None)
@given(st.integers(4, 40), st.integers(4, 40), st.integers(0, 21), st.integers(0, 21), st.integers(1, 3))
def test_threaded_kernel_multiply_equals_the_serial_one(ny, nx, ry, rx, workers):
    nh, nxh = ny // 2 + 1, nx // 2 + 1
    rng = np.random.default_rng(ny * 41 + nx)
    spec = rng.standard_normal((ny, nxh)) + 1j * rng.standard_normal((ny, nxh))
    k = rng.random((min(ry, nh), min(rx, nxh)))
    serial = np.full_like(spec, np.nan)
    D._apply_kernel(spec, k, serial)
    rows = D._Rows(workers)
    try:
        threaded = np.full_like(spec, np.nan)
        D._apply_kernel(spec, k, threaded, rows=rows)
        np.testing.assert_array_equal(threaded, serial)
        # and the frame fill
        x = rng.random((ny, nx))
        for box, r in (((0, ny, 0, nx), 3), ((1, ny - 1, 2, nx - 1), 9)):
            a = D._frame(x, box, r)
            b = D._frame(x, box, r, [], rows)
            assert a[1:] == b[1:]
            np.testing.assert_array_equal(a[0], b[0])
    finally:
        rows.close()
