"""The FFT frame's padding follows the kernel's tail down to the noise (kernels.pad_radius_px), and a component
whose edit is the identity costs no FFT.

The rule: a pad of ``p`` pixels leaves an edge error of at most ``R * M(p)`` (the map's range times the
kernel's absolute mass beyond ``p``), and ``p`` is chosen so that this stays under ``PAD_NOISE_FRACTION`` of the
map's noise. Checked against the exact mirror frame (a pad as wide as the map: the infinite symmetric
extension), on a map whose two halves differ by a step, so that what wraps around is as wrong as it can be;
and a pad well below the chosen one breaks the bound, so the bound says something. A map whose size is a fast
length is framed by a DCT-II instead: the exact mirror extension, checked equal to the mirror frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis import deconvolution as D
from labrig.analysis import kernels as K
from labrig.analysis import translucency as T

P = 0.05  # mm per pixel


def _step_map(noise: float, seed: int = 0) -> np.ndarray:
    x = np.ones((96, 200))
    x[:, 100:] = 1.3  # the left and right edges differ by the map's whole contrast
    return x + noise * np.random.default_rng(seed).standard_normal(x.shape)


KERNELS = {
    "blur": (None, D.exp_over_r_transfer(0.5)),  # a long exponential tail (10 px decay length)
    "broader": (D.exp_over_r_transfer(0.3), D.exp_over_r_transfer(0.5)),  # a dipole-like change of translucency
    "sharper": (D.exp_over_r_transfer(0.4), D.exp_over_r_transfer(0.25)),  # deconvolution: negative lobes
}


@pytest.mark.parametrize("kind", sorted(KERNELS))
def test_chosen_pad_keeps_the_edge_error_under_the_stated_bound(kind, monkeypatch):
    monkeypatch.setattr(D, "DCT_FRAMES", False)  # the padded rfft2 frame (a DCT frame of the map has no wrap)
    src, tgt = KERNELS[kind]
    sigma = 0.01
    x = _step_map(sigma)
    y, info = D.change_psf(x, [src], [tgt], P, noise=sigma)
    r = info[0].radius_px
    bound = K.PAD_NOISE_FRACTION * info[0].noise  # half the noise standard deviation the change used
    r_energy = K.kernel_radius_px(src, tgt, P, nsr=info[0].signal, noise=info[0].noise, max_px=200)
    assert K.PAD_FLOOR_PX <= r < r_energy  # the noise rule pads less than the energy rule
    wide, _ = D.change_psf(x, [src], [tgt], P, noise=sigma, pad=10_000)  # the exact mirror frame
    assert np.max(np.abs(y[0] - wide[0])) <= bound
    # not vacuous: a pad well below the chosen one lets more wrap around than the bound allows
    small, _ = D.change_psf(x, [src], [tgt], P, noise=sigma, pad=max(1, r // 4))
    assert np.max(np.abs(small[0] - wide[0])) > bound


@pytest.mark.parametrize("kind", sorted(KERNELS))
def test_dct_frame_is_the_exact_mirror_frame(kind, monkeypatch):
    src, tgt = KERNELS[kind]
    x = _step_map(0.01, seed=1)
    y, _ = D.change_psf(x, [src], [tgt], P, noise=0.01)  # 96 x 200: fast lengths, a DCT frame
    monkeypatch.setattr(D, "DCT_FRAMES", False)
    mirror, _ = D.change_psf(x, [src], [tgt], P, noise=0.01, pad=10_000)  # rfft2 of [x, flip(x)] both ways
    np.testing.assert_allclose(y, mirror, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", sorted(KERNELS))
def test_masked_box_with_context_keeps_the_bound(kind, monkeypatch):
    # A box inside a larger map: the frame holds the chosen pad of real context, then a mirror (DCT) or a wrap
    # (rfft2); against the whole map as context, both stay under the bound.
    src, tgt = KERNELS[kind]
    rng = np.random.default_rng(4)
    x = np.ones((160, 320))
    x[:, 160:] = 1.3
    x += 0.01 * rng.standard_normal(x.shape)
    mask = np.zeros(x.shape, bool)
    mask[60:100, 120:200] = True  # across the step
    for dct in (True, False):
        monkeypatch.setattr(D, "DCT_FRAMES", dct)
        y, info = D.change_psf(x, [src], [tgt], P, noise=0.01, mask=mask)
        wide, _ = D.change_psf(x, [src], [tgt], P, noise=0.01, mask=mask, pad=10_000)
        bound = K.PAD_NOISE_FRACTION * info[0].noise
        assert np.max(np.abs(y[0] - wide[0])[mask]) <= bound


def test_noise_free_map_keeps_the_energy_radius():
    src, tgt = KERNELS["blur"]
    x = _step_map(0.0)
    _, info = D.change_psf(x, [src], [tgt], P, noise=0.0)
    assert info[0].radius_px == K.kernel_radius_px(src, tgt, P, noise=info[0].noise, max_px=200)


def test_pad_rule_limits():
    src, tgt = KERNELS["blur"]
    r_e = K.kernel_radius_px(src, tgt, P, noise=0.01)
    # more noise (or a smaller range) never asks for more padding; the floor and the energy cap hold
    pads = [K.pad_radius_px(src, tgt, P, value_range=0.3, noise=s) for s in (1e-6, 1e-3, 1e-2, 1e-1, 1.0)]
    assert pads == sorted(pads, reverse=True)
    assert pads[0] <= r_e and pads[-1] == K.PAD_FLOOR_PX
    assert K.pad_radius_px(src, tgt, P, value_range=0.0, noise=0.01) == K.PAD_FLOOR_PX  # a constant map
    assert K.pad_radius_px(src, src, P, value_range=0.3, noise=0.01) == 0  # the identity
    # the pad leaves at most the allowed tail: the kernel's mass beyond it, read on a direct fine probe
    for s in (1e-3, 1e-2):
        p = K.pad_radius_px(src, tgt, P, value_range=0.3, noise=s)
        n = 2048
        f = np.hypot(np.fft.fftfreq(n, d=P)[:, None], np.fft.rfftfreq(n, d=P)[None, :])
        k = np.fft.fftshift(np.fft.irfft2(tgt(f), s=(n, n)))
        yy, xx = np.indices((n, n)) - n // 2
        beyond = float(np.sum(np.abs(k)[np.hypot(yy, xx) > p]))
        assert beyond * 0.3 <= K.PAD_NOISE_FRACTION * s * 1.05  # within the probe's ring rounding


def _count_ffts(monkeypatch) -> dict[str, int]:
    calls = {"n": 0}
    real = D.sfft

    class Counted:
        def __getattr__(self, name):
            fn = getattr(real, name)
            if name not in ("rfft2", "irfft2", "dctn", "idctn"):
                return fn

            def call(*a, **k):
                calls["n"] += 1
                return fn(*a, **k)
            return call

    monkeypatch.setattr(D, "sfft", Counted())
    return calls


def test_identity_edit_runs_no_fft(scenes, monkeypatch):
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((48, 64), np.random.default_rng(2)), src, P)
    sep = T.separate_with_basis(dif)
    calls = _count_ffts(monkeypatch)
    res = T.change_translucency(dif, None, sep, src, src, P, noise=0.01)
    assert calls["n"] == 0
    np.testing.assert_allclose(res.diffuse, dif, rtol=1e-12)
    assert all(f.skipped for fs in res.filters.values() for f in fs)
    # JND edits alone are a factor per channel: no FFT either
    res = T.change_translucency(dif, None, sep, src, src, P, noise=0.01, edits=T.Edits(hemoglobin=1.0))
    assert calls["n"] == 0
    ratio = res.diffuse / dif
    np.testing.assert_allclose(ratio, np.broadcast_to(ratio[0, 0], ratio.shape), rtol=1e-12)
    # one channel's PSF changes: the shading's one forward FFT and that channel's inverse, and that channel's
    # hemoglobin map's forward and inverse
    st, tt = list(T.as_transfers(src)), list(T.as_transfers(src))
    tt[1] = T.as_transfers(src.scaled(1.5))[1]
    T.change_translucency(dif, None, sep, st, tt, P, noise=0.01)
    assert calls["n"] == 4


def test_mask_filling_the_frame_is_the_unmasked_change(scenes):
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render(scenes.latent_maps((48, 64), np.random.default_rng(3)), src, P)
    sep = T.separate_with_basis(dif)
    a = T.change_translucency(dif, None, sep, src, src.scaled(1.5), P, noise=0.01)
    b = T.change_translucency(dif, None, sep, src, src.scaled(1.5), P, noise=0.01, mask=np.ones((48, 64), bool))
    np.testing.assert_array_equal(a.image, b.image)
    assert a.report == b.report
