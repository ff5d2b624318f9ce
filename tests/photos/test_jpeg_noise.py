"""Issue 16, item 4: the JPEG noise model (labrig.analysis.photo_noise) against the measured error of a real photograph
compressed here (scikit-image's astronaut, a lossless PNG: the original is known), at qualities 50, 75 and 95 with
4:4:4 and 4:2:0 chroma; the tables read at load; the regularization that uses the model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft as sfft
from scipy import ndimage

from labrig.analysis.kernels import NoiseSpectrum, wiener_kernel
from labrig.analysis.photo_noise import JFIF_YCC, JpegCoding, jpeg_code_spectrum, jpeg_coding, jpeg_density_noise
from labrig.analysis.translucency import B_DEFAULT
from labrig.errors import InputError
from labrig.imageio import linear_to_srgb, read_image, srgb_to_linear
from labrig.ui import photos

PIL = pytest.importorskip("PIL.Image")
needs_astronaut = pytest.mark.skipif("astronaut" not in photos.available(), reason="scikit-image not installed")

#: The libjpeg standard luminance table (ITU-T T.81 Annex K, table K.1), which quality 50 uses unscaled.
K1_ROW0 = (16, 11, 10, 16, 24, 40, 51, 61)


def _original() -> np.ndarray:
    path = photos.photo_path("astronaut")
    return np.asarray(PIL.open(path).convert("RGB"))


def _compress(codes, tmp_path, q, ss):
    p = tmp_path / f"a{q}_{ss.replace(':', '')}.jpg"
    PIL.fromarray(codes).save(p, "JPEG", quality=q, subsampling=ss)
    img = read_image(p)
    dec = np.rint(linear_to_srgb(np.clip(img.rgb, 0, 1)) * 255.0)  # the decoded codes (an exact table inverse)
    return img, dec


def _blocks(plane):
    h, w = plane.shape[0] // 8 * 8, plane.shape[1] // 8 * 8
    return sfft.dctn(plane[:h, :w].reshape(h // 8, 8, w // 8, 8), type=2, axes=(1, 3), norm="ortho")


def _unblocks(c):
    return sfft.idctn(c, type=2, axes=(1, 3), norm="ortho").reshape(c.shape[0] * 8, c.shape[2] * 8)


def _measured_noise_plane(orig_plane, dec_plane, q):
    """The decoded - original error of one full-resolution plane with the dead zone's removed content taken out
    (coefficients that decoded to 0 lost the original's value: signal removed, not noise; what they hold in the
    decoded image, the rounding, stays): IDCT((C_dec - C_orig) [k != 0] + C_dec [k = 0])."""
    c0, c1 = _blocks(orig_plane), _blocks(dec_plane)
    live = np.rint(c1 / q.reshape(1, 8, 1, 8)) != 0
    return _unblocks(np.where(live, c1 - c0, c1))


def _bands(field, nb, region=None):
    """Radial bands (linear in cycles/px up to 0.5): (3x3 cross-spectrum per band) of a (h, w, 3) field."""
    x = field if region is None else field[region]
    x = x - x.mean(axis=(0, 1))
    f = np.fft.fft2(x, axes=(0, 1))
    fr = np.hypot(np.fft.fftfreq(x.shape[0])[:, None], np.fft.fftfreq(x.shape[1])[None, :])
    edges = np.linspace(0.0, 0.5, nb + 1)
    out = []
    for i in range(nb):
        s = (fr >= edges[i]) & (fr < edges[i + 1])
        out.append((f[s].T @ f[s].conj()).real / s.sum() / (x.shape[0] * x.shape[1]))
    return edges, np.array(out)


def _model_bands(f_px, cov, edges):
    return np.array([cov[(f_px >= edges[i]) & (f_px < edges[i + 1])].mean(axis=0) for i in range(len(edges) - 1)])


def test_tables_and_components_read_at_load(tmp_path):
    rng = np.random.default_rng(0)
    codes = np.clip(128 + 20 * rng.standard_normal((64, 80, 3)), 0, 255).astype(np.uint8)
    for ss, factors in (("4:4:4", (1, 1)), ("4:2:0", (2, 2)), ("4:2:2", (1, 2))):
        p = tmp_path / f"t{ss.replace(':', '')}.jpg"
        PIL.fromarray(codes).save(p, "JPEG", quality=50, subsampling=ss)
        img = read_image(p)
        assert img.chroma_subsampling == ss
        assert isinstance(img.jpeg, JpegCoding) and img.jpeg.factors == factors
        assert tuple(int(v) for v in img.jpeg.tables[0][0]) == K1_ROW0  # natural order, luma's table
        assert img.jpeg.tables[1] != img.jpeg.tables[0]  # Cb takes the chroma table
    png = tmp_path / "t.png"
    PIL.fromarray(codes).save(png)
    assert read_image(png).jpeg is None


def test_orientation_transposes_the_coding(tmp_path):
    codes = np.clip(128 + 30 * np.random.default_rng(1).standard_normal((48, 64, 3)), 0, 255).astype(np.uint8)
    p = tmp_path / "o.jpg"
    PIL.fromarray(codes).save(p, "JPEG", quality=60, subsampling="4:2:2")
    ref = read_image(p).jpeg
    ex = PIL.Exif()
    ex[0x0112] = 6
    p6 = tmp_path / "o6.jpg"
    PIL.fromarray(codes).save(p6, "JPEG", quality=60, subsampling="4:2:2", exif=ex.tobytes())
    got = read_image(p6).jpeg
    assert got.factors == (2, 1)
    assert np.allclose(np.asarray(got.tables), np.asarray(ref.tables).transpose(0, 2, 1))


@needs_astronaut
@pytest.mark.parametrize("q", [50, 75, 95])
def test_noise_model_matches_the_measured_error_444(tmp_path, q):
    """4:4:4: each plane's error, measured against the known original, against the model per band, in codes and as
    component densities at the face's level (through B^-1)."""
    codes = _original()
    img, dec = _compress(codes, tmp_path, q, "4:4:4")
    ycc0 = codes.astype(np.float64) @ JFIF_YCC.T
    ycc1 = dec @ JFIF_YCC.T
    tabs = np.asarray(img.jpeg.tables)
    noise_ycc = np.stack([_measured_noise_plane(ycc0[..., i], ycc1[..., i], tabs[i]) for i in range(3)], -1)
    n_codes = noise_ycc @ np.linalg.inv(JFIF_YCC).T  # back to RGB codes
    f_px, cov, kept = jpeg_code_spectrum(img.jpeg)
    assert np.all(kept == 1.0)
    edges, meas = _bands(n_codes, 8)
    mod = _model_bands(f_px, cov, edges)
    ratio = np.array([np.diag(meas[i]) / np.diag(mod[i]) for i in range(8)])
    # the lowest band holds the inverse DCT's integer arithmetic at fine steps (q 95: up to 2.6x of 0.2 code^2)
    assert np.all((ratio[1:] > 0.6) & (ratio[1:] < 1.8)) and np.all(ratio[0] < 3.0), np.round(ratio, 2)
    assert np.median(ratio) == pytest.approx(1.15, abs=0.2)
    # the pure uniform model (Q^2 / 12 for every coefficient, the dead zone taken for noise) is far off at the top
    pure = JpegCoding(img.jpeg.tables, ((((0.0,) * 8,) * 8),) * 3, (1, 1))
    over = np.array([np.diag(m) for m in _model_bands(*jpeg_code_spectrum(pure)[:2], edges)]) / np.array(
        [np.diag(m) for m in mod])
    assert over[-1].min() > 3.0
    # the same error as densities of the face's pixels, then components: d = -ln(srgb^-1(q / 255))
    face = (slice(80, 168), slice(184, 264))  # the face, on whole blocks
    o = codes[face].astype(np.float64)
    ok = np.all((o > 25) & (o < 250), axis=2)  # the face without its dark brows and eyes

    def lin(c):
        return srgb_to_linear(np.clip(c, 1.0, 255.0) / 255.0)

    d_err = np.where(ok[..., None], -np.log(lin(o + n_codes[face])) + np.log(lin(o)), 0.0)
    comp = d_err @ np.linalg.inv(B_DEFAULT).T
    where = np.zeros(codes.shape[:2], bool)
    where[face] = True
    jn = jpeg_density_noise(img.jpeg.on(img.rgb, where), lin(o[ok]))
    edges, meas_c = _bands(comp, 6)
    meas_c = meas_c / ok.mean()
    mod_c = _model_bands(np.asarray(jn.f_px), jn.component_cov(B_DEFAULT), edges)
    r_c = np.array([np.diag(meas_c[i]) / np.diag(mod_c[i]) for i in range(6)])
    assert np.all((r_c > 0.65) & (r_c < 1.6)), np.round(r_c, 2)
    # the components' noise is correlated through the basis (shading with either pigment: -0.2 to -0.7), as measured
    # to 0.3 (melanin with hemoglobin: measured near 0 where the model has -0.2 at the highest bands)
    corr = lambda m: m / np.sqrt(np.outer(np.diag(m), np.diag(m)))  # noqa: E731
    for i in range(6):
        assert np.allclose(corr(meas_c[i]), corr(mod_c[i]), atol=0.3), (i, corr(meas_c[i]), corr(mod_c[i]))
    assert corr(mod_c[3])[1, 2] < -0.15 and corr(meas_c[3])[1, 2] < -0.15


@needs_astronaut
@pytest.mark.parametrize("q", [50, 75, 95])
def test_noise_model_and_no_chroma_above_the_cut_420(tmp_path, q):
    """4:2:0: luma's noise as measured (luma is not subsampled); the chroma the decoded image holds above a quarter
    cycle per pixel is a small fraction of the original's there (no signal), which the model's kept share says."""
    codes = _original()
    img, dec = _compress(codes, tmp_path, q, "4:2:0")
    ycc0 = codes.astype(np.float64) @ JFIF_YCC.T
    ycc1 = dec @ JFIF_YCC.T
    tabs = np.asarray(img.jpeg.tables)
    ny = _measured_noise_plane(ycc0[..., 0], ycc1[..., 0], tabs[0])
    # the model's luma plane alone: a 4:4:4 coding with chroma steps so fine that their error is the rounding only
    only_y = JpegCoding(img.jpeg.tables[:1] + (((1.0,) * 8,) * 8,) * 2, img.jpeg.zero_fraction[:1]
                        + (((1.0,) * 8,) * 8,) * 2, (1, 1))
    f_px, cov, _ = jpeg_code_spectrum(only_y)
    a = np.linalg.inv(JFIF_YCC)
    # luma = w . RGB: the model's RGB cross-spectrum seen through w, less what the near-lossless chroma adds (their
    # rounding, 2/12 per plane, maps to luma through w . A[:, c] = 0 for c = Cb, Cr: nothing)
    y_model = np.einsum("a,nab,b->n", JFIF_YCC[0], cov, JFIF_YCC[0])
    assert np.allclose(JFIF_YCC[0] @ a[:, 1:], 0.0, atol=1e-5)
    # on the mid-tones: where the decoded RGB clips (the white suit), the error holds a bias at low frequencies
    mid = ndimage.binary_erosion(np.all((codes > 30) & (codes < 225), axis=2), iterations=3)
    edges, meas = _bands(np.where(mid[..., None], np.repeat(ny[..., None], 3, axis=2), 0.0), 8)
    meas = meas / mid.mean()
    mod = np.array([y_model[(f_px >= edges[i]) & (f_px < edges[i + 1])].mean() for i in range(8)])
    ratio = meas[:, 0, 0] / mod
    assert np.all((ratio[1:] > 0.6) & (ratio[1:] < 2.0)) and ratio[0] < 3.5, np.round(ratio, 2)
    # chroma above the cut: per axis |f| >= 1/4 on either axis
    ycc100 = [_compress(codes, tmp_path, 100, ss)[1] @ JFIF_YCC.T for ss in ("4:2:0", "4:4:4")]
    # on the face (no clipping: where RGB clips, luma's detail turns into full-resolution chroma), Hann-windowed
    face = (slice(80, 168), slice(184, 264))
    h, w = ycc0[face].shape[:2]
    win = np.hanning(h)[:, None] * np.hanning(w)[None, :]
    fy, fx = np.abs(np.fft.fftfreq(h))[:, None], np.abs(np.fft.fftfreq(w))[None, :]
    above = (fy >= 0.35) | (fx >= 0.35)  # clear of the cut, where the box average lets aliases through
    for c in (1, 2):
        f0 = np.fft.fft2((ycc0[face][..., c] - ycc0[face][..., c].mean()) * win)[above]
        f1 = np.fft.fft2((ycc1[face][..., c] - ycc1[face][..., c].mean()) * win)[above]
        # what the decoded image holds there (the upsampler's images of the detail below) is not the original's:
        # the share of the original's detail it reproduces is small, and the error there is the detail itself
        kept_share = float(np.abs(np.vdot(f0, f1)) / np.vdot(f0, f0).real)
        assert kept_share < 0.15, kept_share
        assert np.sum(np.abs(f1 - f0) ** 2) > 0.9 * np.sum(np.abs(f0) ** 2)
        # at quality 100 (every step 1) the 4:2:0 file still holds none of it, the 4:4:4 one nearly all (at lower
        # qualities the chroma tables' dead zone removes the face's fine chroma in 4:4:4 too)
        for ycc_q, lo, hi in ((ycc100[0], 0.0, 0.15), (ycc100[1], 0.9, 1.1)):
            f2 = np.fft.fft2((ycc_q[face][..., c] - ycc_q[face][..., c].mean()) * win)[above]
            assert lo <= float(np.abs(np.vdot(f0, f2)) / np.vdot(f0, f0).real) <= hi
    _, _, kept = jpeg_code_spectrum(img.jpeg)
    f_px, _, _ = jpeg_code_spectrum(img.jpeg)
    assert np.all(kept[f_px > 0.25 * math.sqrt(2)] == 0.0) and kept[0] > 0.9


def test_regularization_takes_the_spectrum():
    from labrig.analysis.channel_psf import as_transfers
    from labrig.analysis.translucency import parse_psf_spec

    src = as_transfers(parse_psf_spec(photos.SOURCE_PSF))[1]
    tgt = as_transfers(parse_psf_spec(photos.SOURCE_PSF).scaled(0.5))[1]
    f = np.linspace(0.0, 2.0, 41)
    white = wiener_kernel(f, src, tgt, 0.0)
    ns = NoiseSpectrum((0.0, 1.0, 2.0), (1e-4, 1e-4, 1e-4), (1.0, 1.0, 0.0))
    share = ns.signal_share(f)
    k = wiener_kernel(f, src, tgt, 0.0, share)
    # where the map has no signal the sharpening is not delivered (no amplification); where it has, as before
    assert np.allclose(k[f <= 1.0], white[f <= 1.0])
    assert k[-1] == pytest.approx(1.0) and white[-1] > 1.0
    blur = wiener_kernel(f, tgt, src, 0.0, share)
    assert np.allclose(blur, wiener_kernel(f, tgt, src, 0.0))  # a blur is delivered where there is no signal too
    assert ns.sigma == pytest.approx(0.01, rel=1e-6)


def test_bad_inputs_are_named():
    with pytest.raises(InputError, match="increasing"):
        NoiseSpectrum((1.0, 0.5), (1.0, 1.0))
    with pytest.raises(InputError, match="share"):
        NoiseSpectrum((0.0, 1.0), (1.0, 1.0), (0.5, 2.0))
    codes = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(InputError, match="table 1"):
        jpeg_coding(codes, {0: (1,) * 64}, (0, 1, 1), (1, 1))
    with pytest.raises(InputError, match="factors"):
        jpeg_coding(codes, {0: (1,) * 64}, (0, 0, 0), (3, 1))
    cod = jpeg_coding(codes, {0: (4,) * 64}, (0, 0, 0), (1, 1))
    with pytest.raises(InputError, match="level"):
        jpeg_density_noise(cod, np.array([0.1, -1.0, 0.2]))
