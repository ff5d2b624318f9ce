"""Issue 17, item 5: a JPEG's previews take its noise model as the export does (labrig.ui.app.state): at the full
level the preview is the export; at a reduced level the model's noise per band is carried through the block mean
(:func:`~labrig.ui.app.state.block_mean_spectrum`), tested against white noise (exact), a synthetic coloured noise
and the measured noise of the block-mean image of the astronaut saved here as JPEG q75 4:2:0 (the original known)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft as sfft
from scipy import ndimage

from labrig.analysis.photo_noise import JFIF_YCC, JpegCoding, jpeg_density_noise
from labrig.errors import InputError
from labrig.ui import photos
from labrig.ui.app.state import _reduce, block_mean_spectrum, level_jpeg_noise

PIL = pytest.importorskip("PIL.Image")
needs_astronaut = pytest.mark.skipif("astronaut" not in photos.available(), reason="scikit-image not installed")


def _bands(x: np.ndarray, edges: np.ndarray, m: np.ndarray | None = None) -> np.ndarray:
    """Per radial band (cycles/px), the mean power per channel of a (h, w, k) field, per-pixel normalized (white
    noise of variance s^2: s^2), on the pixels of ``m`` (the rest set to 0 and the power divided by their share)."""
    m = np.ones(x.shape[:2], bool) if m is None else m
    x = np.where(m[..., None], x - x[m].mean(axis=0), 0.0)
    f = np.fft.fft2(x, axes=(0, 1))
    fr = np.hypot(np.fft.fftfreq(x.shape[0])[:, None], np.fft.fftfreq(x.shape[1])[None, :])
    return np.array([(np.abs(f[(fr >= a) & (fr < b)]) ** 2).mean(axis=0) for a, b in zip(edges[:-1], edges[1:],
                                                                                         strict=True)]) / m.sum()


def _model(f_px, spec, edges):
    f_px = np.asarray(f_px)
    return np.array([spec[(f_px >= a) & (f_px < b)].mean(axis=0) for a, b in zip(edges[:-1], edges[1:], strict=True)])


def test_white_noise_loses_f_squared_and_factor_one_is_unchanged():
    """The mean of f^2 independent pixels has 1/f^2 of their variance, in every band (aliases included)."""
    f_px = np.linspace(0.0, 0.7, 48)
    for f in (2, 3, 5):
        fl, s = block_mean_spectrum(f_px, np.full((48, 3, 3), 2.0), f)
        assert np.allclose(s, 2.0 / f**2, rtol=1e-12) and fl.min() >= 0 and fl.max() <= np.sqrt(0.5)
    spec = np.random.default_rng(0).random((48, 2))
    fl, s = block_mean_spectrum(f_px, spec, 1)
    assert fl is f_px and s is spec
    assert level_jpeg_noise(None, 2) is None
    with pytest.raises(InputError, match="factor"):
        block_mean_spectrum(f_px, spec, 1.5)
    with pytest.raises(InputError, match="spectra"):
        block_mean_spectrum(f_px[::-1], spec, 2)


def test_block_mean_of_a_coloured_noise_as_measured():
    """A Gaussian field of a steep isotropic spectrum (power ~ r^2, most of it near Nyquist, as a JPEG's is) reduced by
    block means: its measured spectrum per band is the derivation's to 8 % (above the lowest band), where the rule for white noise (the
    spectrum at the same physical frequency over f^2) is off by far more at the top bands."""
    rng = np.random.default_rng(3)
    n = 768
    fr = np.hypot(np.fft.fftfreq(n)[:, None], np.fft.fftfreq(n)[None, :])
    shape = fr**2 / np.mean(fr**2)  # unit variance
    noise = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n, 2)), axes=(0, 1))
                                 * np.sqrt(shape)[..., None], axes=(0, 1)))
    f_px = np.linspace(0.0, np.sqrt(0.5), 97)[:-1] + np.sqrt(0.5) / 192
    spec = (f_px**2 / np.mean(fr**2))[:, None]
    edges = np.linspace(0.0, 0.5, 9)
    for f in (2, 3):
        meas = _bands(_reduce(noise, f), edges).mean(axis=1)
        fl, s = block_mean_spectrum(f_px, spec, f)
        mod = _model(fl, s, edges)[:, 0]
        white_rule = _model(f_px, spec, edges / f)[:, 0] / f**2
        # (the lowest band: power ~ r^2 varies 100-fold across it, and the two grids sample it differently)
        assert np.all(np.abs(meas[1:] / mod[1:] - 1) < 0.08), np.round(meas / mod, 3)
        assert np.abs(meas[-1] / white_rule[-1] - 1) > 0.3, (meas[-1], white_rule[-1])


def _blocks(plane):
    h, w = plane.shape[0] // 8 * 8, plane.shape[1] // 8 * 8
    return sfft.dctn(plane[:h, :w].reshape(h // 8, 8, w // 8, 8), type=2, axes=(1, 3), norm="ortho")


def _unblocks(c):
    return sfft.idctn(c, type=2, axes=(1, 3), norm="ortho").reshape(c.shape[0] * 8, c.shape[2] * 8)


@pytest.fixture(scope="module")
def jpeg75(tmp_path_factory):
    """The shipped astronaut (a lossless PNG: the original) saved here as JPEG q75 4:2:0: (path, original codes)."""
    if "astronaut" not in photos.available():
        pytest.skip("scikit-image not installed")
    codes = np.asarray(PIL.open(photos.photo_path("astronaut")).convert("RGB"))
    path = tmp_path_factory.mktemp("jpeg") / "astronaut_q75.jpg"
    PIL.fromarray(codes).save(path, "JPEG", quality=75, subsampling="4:2:0")
    return path, codes


def test_level_noise_is_the_measured_noise_of_the_block_mean_image(jpeg75):
    """The luma plane's JPEG error (decoded - original, the dead zone's removed content taken out as in
    tests/photos/test_jpeg_noise.py; in 4:2:0 the chroma's error cannot be told from the subsampling's lost detail)
    added to the original, both reduced by block means in linear light as the app's levels are, as densities on the
    mid-tones: per band as the model of that plane carried to the level (level_jpeg_noise) says."""
    from labrig.imageio import linear_to_srgb, read_image, srgb_to_linear

    path, codes = jpeg75
    img = read_image(path)
    dec = np.rint(linear_to_srgb(np.clip(img.rgb, 0, 1)) * 255.0)
    y0, y1 = codes.astype(np.float64) @ JFIF_YCC[0], dec @ JFIF_YCC[0]
    q = np.asarray(img.jpeg.tables)[0]
    c0, c1 = _blocks(y0), _blocks(y1)
    ny = _unblocks(np.where(np.rint(c1 / q.reshape(1, 8, 1, 8)) != 0, c1 - c0, c1))
    mid = ndimage.binary_erosion(np.all((codes > 30) & (codes < 225), axis=2), iterations=3)
    cod = img.jpeg.on(img.rgb, mid)
    only_y = JpegCoding(cod.tables[:1] + (((1.0,) * 8,) * 8,) * 2, cod.zero_fraction[:1] + (((1.0,) * 8,) * 8,) * 2,
                        (1, 1))

    def lin(c):
        return srgb_to_linear(np.clip(c, 1.0, 255.0) / 255.0)

    o = codes.astype(np.float64)
    jn = jpeg_density_noise(only_y, lin(o[mid]))
    edges = np.linspace(0.0, 0.5, 7)
    for f in (2, 3):
        xo, xn = _reduce(lin(o), f), _reduce(lin(o + ny[..., None]), f)  # luma's error is the same in R, G, B codes
        m = _reduce(mid.astype(np.float64), f) == 1.0
        meas = _bands(np.where(m[..., None], np.log(xo) - np.log(xn), 0.0), edges, m)
        lj = level_jpeg_noise(jn, f)
        assert lj is not None and lj.gain == jn.gain and len(lj.f_px) == len(lj.cov) == len(lj.kept)
        mod = _model(lj.f_px, np.diagonal(lj.cov_array(), axis1=1, axis2=2), edges)
        r = meas / mod
        # measured 0.8-1.45 at levels 2 and 3 (the model at full resolution on these pixels: 1.0-3.1); the lowest band
        # holds the mid-tone mask's edges
        assert np.all((r[1:] > 0.7) & (r[1:] < 1.6)) and np.all(r[0] < 2.0), np.round(r, 2)


@pytest.fixture(scope="module")
def jpeg_state(jpeg75):
    from labrig.ui.app.state import AppState

    return AppState(str(jpeg75[0]), source_psf=photos.SOURCE_PSF, pixel_mm=photos.PIXEL_MM, log=lambda *a: None)


def test_jpeg_export_is_the_clis(jpeg_state, tmp_path):
    """The app's export of a JPEG and ``labrig translucency`` with the command it writes give the same file: both
    regularize with the JPEG's noise model (the app's state prepares with the file's coding)."""
    import cv2

    from labrig.ui.app.server import AppServer
    from labrig.ui.cli import main

    st = jpeg_state
    basis = {"melanin": [float(v) for v in st.ica_choice.melanin],
             "hemoglobin": [float(v) for v in st.ica_choice.hemoglobin]}
    out = AppServer(st, out_dir=str(tmp_path)).post_export({"basis": basis, "edit": {"scale": 0.5}, "name": "jx.png"})
    cmd = list(out["command"][2:])
    cli_out = str(tmp_path / "cli.png")
    cmd[cmd.index("-o") + 1] = cli_out
    assert main(["translucency", *cmd]) == 0
    a, b = cv2.imread(out["output"], cv2.IMREAD_UNCHANGED), cv2.imread(cli_out, cv2.IMREAD_UNCHANGED)
    assert a.shape == (512, 512, 3)
    np.testing.assert_array_equal(a, b)


@needs_astronaut
def test_jpeg_preview_takes_the_model_and_equals_the_export_at_full_level(jpeg_state):
    """On a JPEG the app's state prepares with its noise model as labrig translucency does; the full level's preview
    (factor 1) is the export on the skin's box to the edit cache's tolerance, and not the white level's edit; the
    reduced level's cache holds the model carried to it."""
    from labrig.analysis.skin_edit import edit_skin
    from labrig.retouch import basis_matrix
    from labrig.ui.app.state import EditSettings

    st = jpeg_state
    assert st.prep.jpeg_noise is not None and st.levels[0].factor == 1 and st.levels[1].factor == 2
    assert st.levels[0].crop.jpeg_noise is st.prep.jpeg_noise
    assert st.levels[1].crop.jpeg_noise == level_jpeg_noise(st.prep.jpeg_noise, 2)
    bm, bh = np.asarray(st.ica_choice.melanin), np.asarray(st.ica_choice.hemoglobin)
    sharpen = EditSettings(scale=0.5)  # the regularization acts where the change amplifies
    for e in (EditSettings(scale=2.0, hemoglobin=1.5), sharpen):
        prev = st.preview(0, bm, bh, e)
        r0, r1, c0, c1 = st.levels[0].box
        ref = st.export_array(bm, bh, e)[r0:r1, c0:c1]
        assert prev.shape == ref.shape
        assert float(np.max(np.abs(prev - ref))) <= 1e-12 * float(np.max(np.abs(ref)))
    e = sharpen
    c = st.levels[0].crop
    white = edit_skin(c.rgb, c.skin, st.source, st.target(e), st.pixel_mm, basis=basis_matrix(st.choice(bm, bh)),
                      density_noise=c.density_noise, edits=e.edits(), max_gain=e.max_gain).image
    assert float(np.max(np.abs(white - prev))) > 1e-3  # what the preview used before: the white level
    lv1 = st.levels[1]
    st.preview(1, bm, bh, e)
    assert lv1.editor is not None and lv1.editor.jpeg_noise is lv1.crop.jpeg_noise
