"""The change kernel's band (analysis/kernels.py, _noise_band): a blur's exact ratio H_t/H_s falls slowly, so its
table is cut where what lies beyond adds under BAND_TAIL_SIGMA noise sigmas to the output. Checked against a field
drawn with the spectrum the rule assumes (|H_s|^2 S_x plus white noise), filtered by FFT with the cut and the uncut
kernel: the measured difference's sd stays under the bound, and the cut saves most of the band."""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft

from labrig.analysis import kernels
from labrig.analysis.spectra import PowerLaw, frequency_radius
from labrig.analysis.translucency import parse_psf_spec

SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"


def test_the_cut_band_changes_the_output_by_less_than_its_bound():
    p, n, sigma = 0.05, 512, 0.005
    src = parse_psf_spec(SKIN1)
    hs_t, ht_t = src.transfers()[0], src.scaled(1.5).transfers()[0]  # red: the longest kernel
    nsr = PowerLaw(amplitude=1e-6, beta=3.0)
    df, f_max = 1.0 / (32 * n * p), float(np.hypot(0.5 / p, 0.5 / p))
    kernels.clear_cache()
    cut = kernels.kernel_table(hs_t, ht_t, nsr, sigma, df, f_max)
    f_tab = np.arange(cut.size) * df
    full = kernels.wiener_kernel(f_tab, hs_t, ht_t, kernels.wiener_lambda(nsr, sigma, f_tab))
    kept = np.flatnonzero(cut)
    assert kept[-1] < 0.6 * cut.size and np.any(full[kept[-1] + 1:] > 0)  # a real cut, of a kernel not yet 0
    np.testing.assert_array_equal(cut[: kept[-1] + 1], full[: kept[-1] + 1])
    # a field with the spectrum S_y = |H_s|^2 S_x + sigma^2 (per-pixel normalized: white noise has power sigma^2)
    fr = frequency_radius((n, n), p)
    s_y = np.abs(hs_t(fr)) ** 2 * np.where(fr > 0, nsr(fr), 0.0) + sigma**2
    rng = np.random.default_rng(0)
    var = []
    for _ in range(8):
        white = sfft.rfft2(rng.standard_normal((n, n)))
        y = white * np.sqrt(s_y)
        k_cut, k_full = np.interp(fr, f_tab, cut), np.interp(fr, f_tab, full)
        var.append(np.var(sfft.irfft2(y * (k_full - k_cut), s=(n, n))))
    dropped = float(np.sqrt(np.mean(var)))  # measured: 0.85-1.0 of the bound (the cut sits at it)
    assert 0.5 * kernels.BAND_TAIL_SIGMA * sigma < dropped <= 1.05 * kernels.BAND_TAIL_SIGMA * sigma, dropped


def test_noise_free_and_sharpening_kernels_are_not_cut():
    p, n = 0.05, 512
    src = parse_psf_spec(SKIN1)
    hs_t = src.transfers()[0]
    nsr = PowerLaw(amplitude=1e-6, beta=3.0)
    df, f_max = 1.0 / (32 * n * p), float(np.hypot(0.5 / p, 0.5 / p))
    f_tab = np.arange(int(np.ceil(f_max / df)) + 2) * df
    kernels.clear_cache()
    sharpen = kernels.kernel_table(hs_t, src.scaled(0.7).transfers()[0], nsr, 0.005, df, f_max)
    # sharpening tends to the identity: its tail is the noise itself, kept over the whole axis band (only the
    # grid's far corners, where the circle's length inside the band falls to 0, may be dropped)
    assert np.flatnonzero(sharpen)[-1] * df > 0.5 / p
    exact = kernels.kernel_table(hs_t, src.scaled(1.5).transfers()[0], nsr, 0.0, df, f_max)  # noise 0: no cut
    np.testing.assert_array_equal(exact, kernels.wiener_kernel(f_tab, hs_t, src.scaled(1.5).transfers()[0],
                                                               kernels.wiener_lambda(nsr, 0.0, f_tab)))


def test_a_table_with_its_band_cached_is_the_table_made_per_call_bit_for_bit():
    """kernel_table keeps its frequencies and the band cut's weights per (df, f_max) (kernels._table_band) and
    evaluates the signal spectrum once for lambda and the cut: every value is the one the per-call construction
    (wiener_kernel, then _noise_band with nothing given) makes, for white noise and a spectrum, blur and sharpening,
    on three frames, and a second call on the same frame (the band reused) too."""
    from labrig.analysis.kernels import NoiseSpectrum

    p, n = 0.05, 512
    src = parse_psf_spec(SKIN1)
    f_max = float(np.hypot(0.5 / p, 0.5 / p))
    spectrum = NoiseSpectrum((0.0, 5.0, 15.0), (4e-5, 1e-5, 2e-6), (1.0, 1.0, 0.4))
    kernels.clear_cache()
    for m in (n, 600, 777):
        df = 1.0 / (32 * m * p)
        for c in range(3):
            hs_t = src.transfers()[c]
            for scale in (1.5, 0.7):
                ht_t = src.scaled(scale).transfers()[c]
                for amp, noise in ((1e-6, 0.005), (3e-6, spectrum)):
                    nsr = PowerLaw(amplitude=amp, beta=3.0)
                    f = np.arange(int(np.ceil(f_max / df)) + 2) * df
                    lam = kernels.wiener_lambda(nsr, noise, f)
                    share = noise.signal_share(f) if isinstance(noise, NoiseSpectrum) else None
                    ref = kernels._noise_band(kernels.wiener_kernel(f, hs_t, ht_t, lam, share), f, hs_t, nsr, noise,
                                              df, f_max / np.sqrt(2.0))
                    got = kernels.kernel_table(hs_t, ht_t, nsr, noise, df, f_max)
                    np.testing.assert_array_equal(got, ref)
    f_tab, length = kernels._table_band(1.0 / (32 * n * p), f_max)
    assert not f_tab.flags.writeable and not length.flags.writeable
    assert kernels._table_band.cache_info().currsize == 3
