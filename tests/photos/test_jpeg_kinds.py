"""Issue 16, item 4 (review): JPEGs the YCbCr noise model does not describe take the white noise level (files coded
in RGB, files converted from another ICC profile than sRGB), and a strided map's noise is folded as its spectrum is."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from labrig.analysis.kernels import NoiseSpectrum
from labrig.analysis.spectra import radial_power_spectrum
from labrig.analysis.translucency import parse_psf_spec
from labrig.errors import InputError
from labrig.imageio import read_image
from labrig.imageio_meta import jpeg_colour_transform
from labrig.retouch import prepare, retouch
from labrig.ui import photos

PIL = pytest.importorskip("PIL.Image")
needs_astronaut = pytest.mark.skipif("astronaut" not in photos.available(), reason="scikit-image not installed")


def _crop() -> np.ndarray:
    return np.asarray(PIL.open(photos.photo_path("astronaut")).convert("RGB"))[:256, 96:352].copy()


def _icc_module():
    # the hand-built ICC profiles of the colour tests (Adobe RGB (1998) primaries and gamma)
    spec = importlib.util.spec_from_file_location("_icc_profiles", Path(__file__).with_name("test_imageio_photos.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_colour_transform_follows_libjpeg():
    """libjpeg's rule (jdapimin.c): JFIF -> YCbCr; else Adobe transform 0 -> RGB, 1 -> YCbCr; else ids R, G, B ->
    RGB; else YCbCr."""
    def im(info, ids):
        return SimpleNamespace(info=info, layer=[(i, 1, 1, 0) for i in ids])

    assert jpeg_colour_transform(im({"jfif": 257}, (82, 71, 66))) == "YCbCr"
    assert jpeg_colour_transform(im({"adobe": 100, "adobe_transform": 0}, (1, 2, 3))) == "RGB"
    assert jpeg_colour_transform(im({"adobe": 100, "adobe_transform": 1}, (82, 71, 66))) == "YCbCr"
    assert jpeg_colour_transform(im({}, (82, 71, 66))) == "RGB"
    assert jpeg_colour_transform(im({}, (1, 2, 3))) == "YCbCr"


@needs_astronaut
def test_rgb_coded_jpeg_takes_the_white_level(tmp_path):
    codes = _crop()
    rgb_path, ycc_path = tmp_path / "rgb.jpg", tmp_path / "ycc.jpg"
    PIL.fromarray(codes).save(rgb_path, "JPEG", quality=75, keep_rgb=True)
    PIL.fromarray(codes).save(ycc_path, "JPEG", quality=75, subsampling="4:4:4")
    with PIL.open(rgb_path) as f:
        assert jpeg_colour_transform(f) == "RGB" and [lay[0] for lay in f.layer] == [82, 71, 66]
    rgb, ycc = read_image(rgb_path), read_image(ycc_path)
    assert ycc.jpeg is not None and ycc.jpeg.unmodelled == ""
    assert rgb.jpeg is not None and "coded in RGB" in rgb.jpeg.unmodelled  # the YCbCr model is not that file's
    prep = prepare(rgb.rgb, rgb.encoding, pixel_mm=0.25, jpeg=rgb.jpeg, chroma_subsampling=rgb.chroma_subsampling)
    assert prep.jpeg_noise is None
    assert any(n.startswith("JPEG noise model not used: the file is coded in RGB") for n in prep.notes)
    assert prepare(ycc.rgb, ycc.encoding, pixel_mm=0.25, jpeg=ycc.jpeg).jpeg_noise is not None
    src = parse_psf_spec(photos.SOURCE_PSF)
    assert retouch(prep, src, src.scaled(0.5), 0.25).report["noise_model"] == "white"


@needs_astronaut
def test_non_srgb_profile_takes_the_white_level(tmp_path):
    icc = _icc_module()
    codes = _crop()
    adobe, srgb = tmp_path / "adobe.jpg", tmp_path / "srgb.jpg"
    PIL.fromarray(codes).save(adobe, "JPEG", quality=50, subsampling="4:2:0", icc_profile=icc.ADOBE)
    PIL.fromarray(codes).save(srgb, "JPEG", quality=50, subsampling="4:2:0")
    a, s = read_image(adobe), read_image(srgb)
    assert a.profile == "Adobe RGB (1998)" and a.encoding == "srgb8"  # converted to sRGB at read
    assert a.jpeg is not None and "Adobe RGB (1998)" in a.jpeg.unmodelled
    assert s.jpeg is not None and s.jpeg.unmodelled == ""
    # the converted codes differ from the file's: the model's premise (sRGB codes as coded) does not hold
    assert float(np.max(np.abs(a.rgb - s.rgb))) > 0.05
    src = parse_psf_spec(photos.SOURCE_PSF)
    pa = prepare(a.rgb, a.encoding, pixel_mm=0.25, jpeg=a.jpeg, chroma_subsampling=a.chroma_subsampling)
    assert pa.jpeg_noise is None
    assert any(n.startswith("JPEG noise model not used") and "Adobe RGB (1998)" in n and "white noise level" in n
               for n in pa.notes)
    assert any("JPEG chroma 4:2:0" in n for n in pa.notes)
    assert retouch(pa, src, src.scaled(0.5), 0.25).report["noise_model"] == "white"
    ps = prepare(s.rgb, s.encoding, pixel_mm=0.25, jpeg=s.jpeg, chroma_subsampling=s.chroma_subsampling)
    assert ps.jpeg_noise is not None and not any("not used" in n for n in ps.notes)


def _coloured(n: NoiseSpectrum, size: int, pixel_mm: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of power N(f) per pixel (white noise shaped by sqrt(N) in the DFT domain)."""
    fy = np.fft.fftfreq(size, pixel_mm)[:, None]
    fx = np.fft.fftfreq(size, pixel_mm)[None, :]
    return np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * np.sqrt(n(np.hypot(fy, fx)))))


def test_aliased_noise_matches_a_decimated_field():
    """A noise rising toward the band's edge (as a JPEG's chroma does) decimated by 2 and 3: the radial spectrum of
    the decimated field against NoiseSpectrum.aliased (simulation against the folding formula), and far from the
    unfolded N(f) at low frequencies."""
    p = 0.25
    f = np.linspace(0.0, math.hypot(2.0, 2.0), 64)
    n = NoiseSpectrum(tuple(f), tuple(0.2 + 30.0 * (f / 2.0) ** 4))
    field = _coloured(n, 1200, p, np.random.default_rng(5))
    fb, pw, _ = radial_power_spectrum(field, p, nbins=30)
    assert np.median(np.abs(pw / n(fb) - 1)) < 0.05  # the field has the spectrum asked for
    for stride in (2, 3):
        fs, ps, cnt = radial_power_spectrum(field[::stride, ::stride], p * stride, nbins=24)
        model = n.aliased(fs, stride, p)
        ok = cnt >= 500  # bins of enough samples for a few per cent (the window correlates neighbours)
        assert np.all(np.abs(ps[ok] / model[ok] - 1) < 0.15), (stride, np.round(ps[ok] / model[ok], 2))
        low = fs < 0.5 / (p * stride) / 3  # the lower third of the decimated band, pooled (few samples per bin)
        pooled = float(np.sum((ps * cnt)[low]) / np.sum((model * cnt)[low]))
        assert abs(pooled - 1) < 0.2, (stride, pooled)
        # unfolded, the noise there is 30-200x too low: the folded noise would be read as signal
        assert float(np.sum((ps * cnt)[low]) / np.sum((n(fs) * cnt)[low])) > 10
    white = NoiseSpectrum((0.0, 1.0, 3.0), (0.5, 0.5, 0.5))
    assert np.allclose(white.aliased(np.array([0.1, 0.7]), 4, 0.25), 0.5)
    assert np.array_equal(n.aliased(fb, 1, p), n(fb))
    with pytest.raises(InputError, match="stride"):
        n.aliased(fb, 0, p)


def test_signal_fitted_on_a_strided_map_is_the_maps():
    """change_psf estimates the signal spectrum on every 2nd sample of a 640 x 640 map (over 250 000 pixels): a
    known power law S_x = 1e-4 f^-2 blurred by a Gaussian source, plus the rising noise above. The fit must give
    S_x within 25 % at 0.1-1 cycle/mm, as on a 480 x 480 map fitted whole; with the noise subtracted unfolded it
    read the folded noise as signal (2.8-280x), and without the decimation's 1/stride^2 the signal came out 0.22x."""
    from labrig.analysis.deconvolution import change_psf, gaussian_transfer

    p = 0.25
    f = np.linspace(0.0, math.hypot(2.0, 2.0), 64)
    n = NoiseSpectrum(tuple(f), tuple(1e-4 * (0.2 + 30.0 * (f / 2.0) ** 4)))
    src = gaussian_transfer(0.25)
    ft = np.array([0.1, 0.3, 0.6, 1.0])
    for size in (640, 480):
        rng = np.random.default_rng(1)
        fr = np.hypot(np.fft.fftfreq(size, p)[:, None], np.fft.fftfreq(size, p)[None, :])
        sx = np.where(fr > 0, 1e-4 * np.maximum(fr, 1e-3) ** -2.0, 0.0)
        x = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * np.sqrt(sx) * src(fr)))
        y = 1.0 + x + np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * np.sqrt(n(fr))))
        _, info = change_psf(y, [src], [gaussian_transfer(0.15)], p, noise=n)
        ratio = info[0].signal(ft) / (1e-4 * ft**-2.0)
        assert np.all((ratio > 0.75) & (ratio < 1.33)), (size, np.round(ratio, 2))
