"""The noise a density carries in an image as users have it: 8-bit sRGB codes, or linear 16-bit/sensor data.

An 8-bit sRGB value is a code ``q`` with error ``sigma_q`` (codes): quantization alone is uniform, 1/sqrt(12)
= 0.29 code (Widrow and Kollar, Quantization Noise, 2008, eq. 5.4); a camera adds sensor noise before the
tone curve, and denoising and JPEG remove some of it again. Through the sRGB decoding
``x = f(q / 255)`` (IEC 61966-2-1) the density ``d = -ln x`` has the standard deviation

    sigma_d = |f'(v)| / f(v) * sigma_q / 255,     v = q / 255,                                   (1)

which grows without bound towards black (in the linear toe, ``f'/f = 1/v``): dark pixels have no usable
density. ``sigma_q`` is estimated from the image itself with Immerkaer's Laplacian-difference operator
(Immerkaer, "Fast noise variance estimation", CVIU 64:300, 1996, eq. 2), made robust to edges and texture
by a median (a MAD over the pixels asked for, e.g. the skin), and never taken below the quantization floor.
For linear data ``sigma_d = sigma_x / x`` with the sensor's noise: the camera's calibration carried to the image
(:class:`SensorNoise`), else ``var x = a x + b`` fitted to the image (:func:`fit_poisson_gaussian`), else one white
level from the same operator (the notes at the end of the module).

A JPEG's noise is not white (issue 16, item 4; docs/physics.md section 10): :func:`jpeg_coding` reads how the file
coded its blocks (``labrig.imageio.read_image`` does it at load), :func:`jpeg_code_spectrum` gives the 3x3 noise
spectrum of its RGB codes per radial frequency band, and :func:`jpeg_density_noise` the densities' and, through
``B^-1``, the components' (:class:`JpegNoise`), which ``change_translucency(noise=...)`` regularizes with.

A bilinearly demosaiced image's noise is not white either: :func:`bayer_raw_sigma` finds a Bayer mosaic's signature
and reads the raw noise on each channel's own sampling lattice, :func:`demosaic_code_spectrum` gives the spectrum the
demosaic leaves and :func:`demosaic_density_noise` the same :class:`JpegNoise` interface for it (docs/physics.md
section 10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft as sfft
from scipy import ndimage

from labrig.analysis.kernels import NoiseSpectrum
from labrig.errors import InputError

__all__ = ["QUANTIZATION_SIGMA", "estimate_code_sigma", "srgb8_density_noise", "linear_density_noise", "JpegCoding",
           "jpeg_coding", "jpeg_code_spectrum", "JpegNoise", "jpeg_density_noise", "srgb8_gain", "JFIF_YCC",
           "BayerNoise", "bayer_raw_sigma", "demosaic_code_spectrum", "demosaic_density_noise", "SensorNoise",
           "PoissonGaussian", "fit_poisson_gaussian"]

#: Standard deviation of uniform quantization, in codes.
QUANTIZATION_SIGMA = 1.0 / np.sqrt(12.0)

# Immerkaer's operator: the difference of two Laplacians; white noise of sigma gives sigma * sqrt(36).
_IMMERKAER = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])


def estimate_code_sigma(values: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Noise standard deviation per channel of an (H, W, 3) image in its own units (robust Immerkaer 1996).

    ``where``: pixels to measure over (their 3x3 neighbourhood must lie inside too)."""
    v = np.asarray(values, dtype=np.float64)
    out = np.empty(3)
    inner = None
    if where is not None:
        inner = ndimage.binary_erosion(np.asarray(where, bool), iterations=1)
    for k in range(3):
        r = np.abs(ndimage.convolve(v[..., k], _IMMERKAER, mode="reflect"))
        r = r[inner] if inner is not None and inner.sum() >= 100 else r[1:-1, 1:-1].ravel()
        # MAD of a zero-mean Gaussian: median |x| = 0.6745 sigma; the operator multiplies sigma by 6.
        out[k] = float(np.median(r)) / (0.6745 * 6.0) if r.size else 0.0
    return out


def srgb8_density_noise(rgb_linear: np.ndarray, code_sigma: np.ndarray | float) -> np.ndarray:
    """Eq. (1): the density's standard deviation per pixel and channel for 8-bit sRGB input (H, W, 3).

    ``code_sigma`` (codes, per channel or one value) should be at least :data:`QUANTIZATION_SIGMA`."""
    x = np.clip(np.asarray(rgb_linear, dtype=np.float64), 0.0, None)
    sq = np.maximum(np.asarray(code_sigma, dtype=np.float64), QUANTIZATION_SIGMA) / 255.0
    # f'(v)/f(v) written in x = f(v): toe x <= 0.0031308 -> 1/v = 1/(12.92 x);
    # power part, f = ((v+0.055)/1.055)^2.4 -> f'/f = 2.4/(v+0.055), with v + 0.055 = 1.055 x^(1/2.4).
    with np.errstate(divide="ignore"):
        gain = np.where(x <= 0.0031308, 1.0 / (12.92 * x), 2.4 / (1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4)))
    return gain * sq


def linear_density_noise(rgb_linear: np.ndarray, sigma_linear: np.ndarray | float) -> np.ndarray:
    """``sigma_x / x`` per pixel and channel for linear input with additive noise ``sigma_x`` (per channel)."""
    x = np.clip(np.asarray(rgb_linear, dtype=np.float64), 0.0, None)
    with np.errstate(divide="ignore"):
        return np.asarray(sigma_linear, dtype=np.float64) / x


# ------------------------------------------------------------------------------------------------------------
# JPEG: quantization of each DCT coefficient and chroma subsampling, as a noise spectrum (issue 16, item 4)
# ------------------------------------------------------------------------------------------------------------
#
# A baseline JPEG (ITU-T T.81 / JFIF 1.02) holds Y, Cb, Cr planes (the chroma ones reduced by the sampling factors,
# libjpeg: a box average), each cut into 8x8 blocks whose orthonormal DCT-II coefficients are divided by the table's
# step Q(u, v) and rounded. Decoded, each coefficient is a multiple of Q. Two things differ from the original:
#
# - a coefficient quantized to a non-zero multiple carries an error uniform within +-Q/2, variance Q^2/12 (Widrow
#   and Kollar 2008, eq. 5.4): noise. Blocks are independent, so the error field's power spectrum, averaged over the
#   block phase, is S(w) = (1/64) sum_uv e_uv |Phi_u(w_y)|^2 |Phi_v(w_x)|^2 (Phi_u the DTFT of the 8-point DCT
#   basis vector; Parseval: its integral is the mean of e_uv), with e_uv = (1 - p0_uv) Q_uv^2 / 12 and p0_uv the share
#   of blocks where the coefficient decoded to 0;
# - a coefficient quantized to 0 has lost its content (the "dead zone"): that is signal removed, not noise added,
#   and the decoded image holds nothing there for the regularization's signal estimate to find.
#
# The planes are rounded to 8 bits by the encoder and by the decoder's inverse DCT, and the decoded RGB again (1/12
# code^2 each, white). A subsampled chroma
# plane is upsampled by libjpeg's "fancy" triangle filter (3/4, 1/4 per axis): zero insertion by 2 halves the
# per-pixel power and folds the spectrum, S_full(w) = S_half(2w) |H(w)|^2 / 2 per axis, H = (1/4, 3/4, 3/4, 1/4).
# Above a quarter cycle per pixel (the reduced plane's Nyquist) a 4:2:0 image holds no chroma at all: there the
# pigment maps' chroma-borne part has no signal (:class:`JpegNoise.share`).

#: JFIF's RGB -> YCbCr matrix (JFIF 1.02, ITU-R BT.601 full range): rows Y, Cb, Cr.
JFIF_YCC = np.array([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]])
#: libjpeg's fancy upsampling taps for a factor of 2 (jdsample.c, h2v1/h2v2_fancy_upsample).
FANCY_TAPS = np.array([0.25, 0.75, 0.75, 0.25])
_ROUND = 1.0 / 12.0  # variance of rounding to integer codes


def _dct_basis_power(nf: int) -> np.ndarray:
    """|Phi_u(w)|^2 of the orthonormal 8-point DCT-II basis vectors, (8, nf), at w = k / nf cycles/px."""
    w = np.arange(nf) / nf
    x = np.arange(8)
    out = np.empty((8, nf))
    for u in range(8):
        c = math.sqrt((1.0 if u == 0 else 2.0) / 8.0) * np.cos(np.pi * (2 * x + 1) * u / 16.0)
        out[u] = np.abs(np.exp(-2j * np.pi * np.outer(w, x)) @ c) ** 2
    return out


def _fancy_power(nf: int) -> np.ndarray:
    """|H(w)|^2 of the fancy upsampling filter at w = k / nf (DC gain 2, so |H(0)|^2 = 4)."""
    w = np.arange(nf) / nf
    return np.abs(np.exp(-2j * np.pi * np.outer(w, np.arange(4))) @ FANCY_TAPS) ** 2


def _blocks_of(plane: np.ndarray, where: np.ndarray | None) -> np.ndarray:
    """The whole 8x8 blocks of ``plane``, those at least half inside ``where`` (the plane's shape) when given:
    (n, 8, 8)."""
    h, w = plane.shape[0] // 8 * 8, plane.shape[1] // 8 * 8
    b = plane[:h, :w].reshape(h // 8, 8, w // 8, 8).transpose(0, 2, 1, 3).reshape(-1, 8, 8)
    if where is not None:
        b = b[where[:h, :w].reshape(h // 8, 8, w // 8, 8).mean(axis=(1, 3)).ravel() >= 0.5]
    return b


#: The inverse of the (1/8, 3/4, 1/8) filter that the box average of a fancy-upsampled plane is, per upsampled axis
#: (response 3/4 + cos(w) / 4 >= 1/2): the two-sided geometric series ``r^|n| / sqrt(b^2 - 4 a^2)``, a = 1/8,
#: b = 3/4, r = (sqrt(b^2 - 4 a^2) - b) / (2 a) = -0.1716; nine taps leave 1.5e-4.
_UNDO_R = (math.sqrt(0.75**2 - 4 * 0.125**2) - 0.75) / 0.25
_UNDO_TAPS = np.array([_UNDO_R ** abs(n) for n in range(-4, 5)]) / math.sqrt(0.75**2 - 4 * 0.125**2)


@dataclass(frozen=True)
class JpegCoding:
    """How a JPEG file coded its pixels, as far as its noise goes: per component (Y, Cb, Cr) the quantizer steps
    Q(u, v) (row: vertical frequency) and the share of blocks where each coefficient decoded to 0, and the chroma
    reduction factors (rows, columns) of the luma grid. Made by :func:`jpeg_coding` (``labrig.imageio.read_image``
    does it for every JPEG it reads). Arrays as nested tuples: hashable, comparable."""

    tables: tuple  # (3, 8, 8) steps
    zero_fraction: tuple  # (3, 8, 8) in [0, 1]
    factors: tuple[int, int]  # chroma reduction (rows, columns): (2, 2) for 4:2:0, (1, 2) for 4:2:2, (1, 1) 4:4:4
    orientation: int = 1  # the EXIF orientation applied since (1: the block grid starts at the top-left pixel)
    #: why the model does not describe the decoded image's noise, "" where it does (the file's codes were converted
    #: from another ICC profile than sRGB: the model's sRGB gains and coded planes are not those of the image)
    unmodelled: str = ""

    def oriented(self, orientation: int) -> JpegCoding:
        """The same coding seen after the EXIF ``orientation`` (5..8 transpose: rows become columns)."""
        t = np.asarray(self.tables, dtype=np.float64)
        z = np.asarray(self.zero_fraction, dtype=np.float64)
        f = self.factors
        if orientation in (5, 6, 7, 8):
            t, z, f = t.transpose(0, 2, 1), z.transpose(0, 2, 1), (f[1], f[0])
        return JpegCoding(_tup(t), _tup(z), f, int(orientation), self.unmodelled)

    @property
    def subsampled(self) -> bool:
        return self.factors != (1, 1)

    def on(self, rgb: np.ndarray, where: np.ndarray) -> JpegCoding:
        """This coding with its zero shares counted on the blocks mostly inside ``where`` (H, W) of the decoded image
        ``rgb`` (linear, as read from the 8-bit file; its codes are taken again row by row, only on the rows
        sampled): the noise of a region (the skin), whose blocks are smoother or busier than the image's. Only where
        the block grid is known (``orientation`` 1, and at least 16 such blocks); else self."""
        w = np.asarray(where, dtype=bool)
        if self.orientation != 1 or w.shape != np.shape(rgb)[:2] or np.ndim(rgb) != 3:
            return self
        tabs = np.asarray(self.tables)
        try:
            return jpeg_coding(_Codes(np.asarray(rgb)), {i: tabs[i].ravel() for i in range(3)}, (0, 1, 2),
                               self.factors, where=w)
        except InputError:
            return self  # too few blocks on the region: the whole image's shares


class _Codes:
    """8-bit sRGB codes of a linear image, made only for the rows asked for (``codes[a:b]``)."""

    def __init__(self, rgb: np.ndarray) -> None:
        self.rgb, self.shape, self.ndim = rgb, rgb.shape, rgb.ndim

    def __getitem__(self, rows: slice) -> np.ndarray:
        x = np.clip(self.rgb[rows], 0.0, 1.0)
        v = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)  # IEC 61966-2-1
        return np.rint(v * 255.0).astype(np.uint8)


def _tup(a: np.ndarray) -> tuple:
    return tuple(tuple(tuple(float(v) for v in row) for row in m) for m in a)


def jpeg_coding(codes: np.ndarray | _Codes, tables: dict[int, Any], component_tables: tuple[int, int, int],
                factors: tuple[int, int], *, max_blocks: int = 4096,
                where: np.ndarray | None = None) -> JpegCoding:
    """:class:`JpegCoding` of a decoded JPEG.

    Parameters
    ----------
    codes : uint8 array (H, W, 3)
        The decoded RGB codes as stored (before any EXIF orientation: the block grid starts at the top-left pixel).
    tables : dict
        Table number -> 64 steps in natural (row-major) order (Pillow's ``quantization``).
    component_tables : (3,)
        The table number of Y, Cb and Cr (Pillow's ``layer[i][3]``).
    factors : (rows, columns)
        Chroma reduction factors of the luma grid (1 or 2 each).
    where : bool (H, W), optional
        Count the zero shares on the blocks mostly inside it only (at least 16 luma blocks).
    max_blocks : int
        About this many luma blocks, from evenly strided rows of MCUs, enter the shares (each share's standard error
        is then at most 0.5 / sqrt(max_blocks), under 1 %).
    """
    c = codes if isinstance(codes, _Codes) else np.asarray(codes)
    if c.ndim != 3 or c.shape[2] != 3:
        raise InputError(f"expected decoded RGB codes (H, W, 3), got shape {c.shape}", name="codes")
    if min(c.shape[:2]) < 16:
        raise InputError(f"the image is {c.shape[1]}x{c.shape[0]} px; the JPEG noise model needs at least 16x16",
                         name="codes")
    fy, fx = (int(v) for v in factors)
    if fy not in (1, 2) or fx not in (1, 2):
        raise InputError(f"chroma reduction factors must be 1 or 2 per axis, got {factors!r}", name="factors")
    q = []
    for k in component_tables:
        if k not in tables or len(tables[k]) != 64:
            raise InputError(f"quantization table {k} is missing or does not hold 64 steps", name="tables")
        t = np.asarray(tables[k], dtype=np.float64).reshape(8, 8)
        if not np.all(t >= 1):
            raise InputError(f"quantization table {k} holds steps below 1", name="tables")
        q.append(t)
    m = None
    if where is not None:
        m = np.asarray(where, dtype=bool)
        if m.shape != c.shape[:2]:
            raise InputError(f"shape {m.shape} differs from the image's {c.shape[:2]}", name="where")
    # Strided rows of MCUs (8 fy luma rows: fy luma block rows, one chroma block row): only those are converted
    # and transformed. A chroma strip takes 4 reduced rows of context either side (the undo filter's reach).
    mh = 8 * fy
    rows = np.arange(c.shape[0] // mh)
    if m is not None:
        rows = rows[[bool(m[r * mh:(r + 1) * mh].any()) for r in rows]]
    step = max(1, int(math.ceil(rows.size * (c.shape[1] // 8) * fy / max_blocks)))
    blocks: list[list[np.ndarray]] = [[], [], []]
    for r in rows[::step]:
        a, b = int(r) * mh, (int(r) + 1) * mh
        lum = c[a:b].astype(np.float64) @ JFIF_YCC[0] - 128.0
        blocks[0].append(_blocks_of(lum, None if m is None else m[a:b]))
        lo, hi = max(0, a - 4 * fy), min(c.shape[0] // fy * fy, b + 4 * fy)
        strip = c[lo:hi].astype(np.float64) @ JFIF_YCC[1:].T  # (rows, W, 2): Cb, Cr
        if (fy, fx) != (1, 1):
            hh, ww = strip.shape[0] // fy * fy, strip.shape[1] // fx * fx
            strip = strip[:hh, :ww].reshape(hh // fy, fy, ww // fx, fx, 2).mean(axis=(1, 3))
            for ax, f in ((0, fy), (1, fx)):
                if f == 2:
                    strip = ndimage.correlate1d(strip, _UNDO_TAPS, axis=ax, mode="reflect")
        off = (a - lo) // fy
        mc = None if m is None else m[a:b:fy, : strip.shape[1] * fx:fx]
        for i in (1, 2):
            blocks[i].append(_blocks_of(strip[off:off + 8, :, i - 1], mc))
    zero = []
    for i in range(3):
        bl = np.concatenate(blocks[i]) if blocks[i] else np.zeros((0, 8, 8))
        if bl.shape[0] < (16 if i == 0 else 4):
            raise InputError(f"only {bl.shape[0]} blocks of component {i} lie inside the region; the JPEG noise "
                             "model needs at least 16 luma blocks", name="where")
        k = np.rint(sfft.dctn(bl, type=2, axes=(1, 2), norm="ortho") / q[i])
        zero.append(np.mean(k == 0, axis=0))
    return JpegCoding(_tup(np.stack(q)), _tup(np.stack(zero)), (fy, fx))


def _axis_retention(nf: int, factor: int) -> np.ndarray:
    """Per axis, the amplitude of chroma detail the subsampling keeps at w = k / nf: the box average (2 taps) times
    the fancy upsampler over its DC gain, and nothing at or beyond the reduced plane's Nyquist (1/4 cycle/px)."""
    if factor == 1:
        return np.ones(nf)
    w = np.arange(nf) / nf
    w = np.where(w >= 0.5, w - 1.0, w)
    box = np.abs(np.cos(np.pi * w))
    up = np.sqrt(_fancy_power(nf)) / 2.0
    return np.where(np.abs(w) < 0.25, box * up, 0.0)


def jpeg_code_spectrum(coding: JpegCoding, *, nbins: int = 48, nf: int = 128) -> tuple[np.ndarray, ...]:
    """The JPEG's error in 8-bit RGB codes per radial frequency band: (band centres in cycles/px, the 3x3 noise
    cross-spectrum of (R, G, B) codes per band (nbins, 3, 3), per-pixel normalized like
    :func:`labrig.analysis.spectra.radial_power_spectrum`, and the power share of chroma detail kept per band).

    Noise only (non-zero coefficients and the two roundings, see the notes above); the dead zone and the chroma lost
    to subsampling are signal removed, reported as the kept share."""
    phi = _dct_basis_power(nf)
    q = np.asarray(coding.tables, dtype=np.float64)
    p0 = np.asarray(coding.zero_fraction, dtype=np.float64)
    fy, fx = coding.factors
    hp = _fancy_power(nf)
    planes = []
    for i in range(3):
        e = (1.0 - p0[i]) * q[i] ** 2 / 12.0 + 2.0 * _ROUND  # the 8-bit YCbCr planes' rounding: encoder, decoder
        s = phi.T @ e @ phi / 64.0  # [w_y, w_x] on the plane's own grid
        if i > 0:
            if fy == 2:  # zero insertion folds (w -> 2w), halves the power; the upsampler shapes it
                s = 0.5 * s[(2 * np.arange(nf)) % nf] * hp[:, None]
            if fx == 2:
                s = 0.5 * s[:, (2 * np.arange(nf)) % nf] * hp[None, :]
        planes.append(s)
    a = np.linalg.inv(JFIF_YCC)  # YCbCr -> RGB
    grid = np.einsum("ac,bc,yxc->yxab", a, a, np.stack(planes, axis=-1)) + _ROUND * np.eye(3)  # decoder's rounding
    w = np.arange(nf) / nf
    w = np.where(w >= 0.5, w - 1.0, w)
    fr = np.hypot(w[:, None], w[None, :])
    kept = (_axis_retention(nf, fy)[:, None] * _axis_retention(nf, fx)[None, :]) ** 2
    edges = np.linspace(0.0, math.sqrt(0.5), nbins + 1)
    idx = np.clip(np.searchsorted(edges, fr.ravel(), side="right") - 1, 0, nbins - 1)
    cnt = np.bincount(idx, minlength=nbins).astype(np.float64)
    keep = cnt > 0
    cov = np.stack([np.bincount(idx, weights=grid.reshape(-1, 9)[:, j], minlength=nbins) for j in range(9)], -1)
    share = np.bincount(idx, weights=kept.ravel(), minlength=nbins)
    fc = np.bincount(idx, weights=fr.ravel(), minlength=nbins)
    return (fc[keep] / cnt[keep], (cov[keep] / cnt[keep, None]).reshape(-1, 3, 3), share[keep] / cnt[keep])


def srgb8_gain(rgb_linear: np.ndarray) -> np.ndarray:
    """|d density / d code| of 8-bit sRGB at linear values ``rgb_linear``: eq. (1) per code (``srgb8_density_noise``
    with one code of noise)."""
    return srgb8_density_noise(np.asarray(rgb_linear, dtype=np.float64), 1.0)


@dataclass(frozen=True)
class JpegNoise:
    """The noise of a JPEG's densities per radial frequency band, at the skin's level, and what it means for each
    pigment map (:meth:`map_spectrum`) or colour channel (:meth:`channel_spectrum`).

    ``cov[i]``: the 3x3 density noise cross-spectrum of band ``i`` (centre ``f_px[i]`` cycles/px): the JPEG's
    code-space noise through the sRGB decoding's gains ``g`` (``d_k = -ln f(q_k / 255)``, so ``delta d = -g delta q``),
    plus the image's white noise above the rounding floor. ``kept[i]``: the power share of chroma detail the
    subsampling kept (1 without subsampling)."""

    f_px: tuple[float, ...]
    cov: tuple[tuple[float, ...], ...]  # per band, 9 values (row-major 3x3)
    kept: tuple[float, ...]
    gain: tuple[float, float, float]
    subsampled: bool
    kind: str = "JPEG"  # what made the noise: "JPEG", or "demosaic" (:func:`demosaic_density_noise`)

    def cov_array(self) -> np.ndarray:
        return np.asarray(self.cov, dtype=np.float64).reshape(-1, 3, 3)

    def component_cov(self, basis: np.ndarray) -> np.ndarray:
        """(nbins, 3, 3): the noise cross-spectrum of the components (melanin, hemoglobin, shading), ``c = B^-1 d``."""
        inv = np.linalg.inv(np.asarray(basis, dtype=np.float64))
        return np.einsum("ia,nab,jb->nij", inv, self.cov_array(), inv)

    def chroma_share(self, basis: np.ndarray) -> np.ndarray:
        """Per component, the share of its variation carried by chroma: a unit change of component j moves the
        codes by ``-b_j / g`` (``b_j`` its basis vector), whose JFIF (Y, Cb, Cr) power is split by this share."""
        b = np.asarray(basis, dtype=np.float64)
        g = np.asarray(self.gain, dtype=np.float64)
        y = JFIF_YCC @ (-b / g[:, None])  # (3 ycc, 3 components)
        return np.sum(y[1:] ** 2, axis=0) / np.maximum(np.sum(y**2, axis=0), 1e-300)

    def map_spectrum(self, basis: np.ndarray, j: int, scale: float, pixel_mm: float) -> NoiseSpectrum:
        """Component ``j``'s own noise in a map of units ``scale`` per density unit (a linear map ``exp(-beta c)``
        near its mean: ``beta * mean``), per frequency in cycles/mm, with its signal share: 1 below the chroma cut,
        and above it only the part of the component that luminance carries (``1 - chi_j (1 - kept)``)."""
        power = self.component_cov(basis)[:, j, j] * float(scale) ** 2
        share = None
        if self.subsampled:
            chi = float(self.chroma_share(basis)[j])
            share = tuple(float(v) for v in 1.0 - chi * (1.0 - np.asarray(self.kept)))
        return NoiseSpectrum(tuple(float(f) / pixel_mm for f in self.f_px), tuple(float(v) for v in power), share)

    def channel_spectrum(self, k: int, scale: float, pixel_mm: float) -> NoiseSpectrum:
        """Colour channel ``k``'s density noise in a map of ``scale`` per density unit (the plain method)."""
        power = self.cov_array()[:, k, k] * float(scale) ** 2
        return NoiseSpectrum(tuple(float(f) / pixel_mm for f in self.f_px), tuple(float(v) for v in power), None)


def jpeg_density_noise(coding: JpegCoding, level: np.ndarray, code_sigma: np.ndarray | float | None = None, *,
                       nbins: int = 48) -> JpegNoise:
    """:class:`JpegNoise` of a JPEG at the linear colour ``level``: (3,), or (N, 3) the colours of N pixels (the
    skin's), whose gains enter as their mean product ``E[g_a g_b]`` (a noise that is locally stationary, scaled by a
    gain that varies slowly: its spectrum is the mean squared gain times the noise's), their median's as ``gain``.

    ``code_sigma``: the image's own noise in codes per channel (:func:`estimate_code_sigma`); what it holds above
    the rounding floor (1/12 code^2, already in the JPEG model) is added as white noise."""
    lev = _check_level(level)
    f, cov, kept = jpeg_code_spectrum(coding, nbins=nbins)
    if code_sigma is not None:
        extra = np.maximum(np.broadcast_to(np.asarray(code_sigma, dtype=np.float64), (3,)) ** 2 - _ROUND, 0.0)
        cov = cov + np.diag(extra)[None]
    return _in_density(f, cov, kept, lev, coding.subsampled, "JPEG")


def _in_density(f: np.ndarray, cov: np.ndarray, kept: np.ndarray, lev: np.ndarray, subsampled: bool,
                kind: str) -> JpegNoise:
    """A code-space noise cross-spectrum (nbins, 3, 3) as the densities' at the linear colours ``lev`` (N, 3): times
    the mean product of the sRGB gains ``E[g_a g_b]`` (eq. 1, per code)."""
    gs = srgb8_gain(lev[None])[0]  # (N, 3)
    g = srgb8_gain(np.median(lev, axis=0)[None, None, :])[0, 0]
    dcov = cov * (gs.T @ gs / gs.shape[0])[None]
    return JpegNoise(tuple(float(v) for v in f), tuple(tuple(float(v) for v in m.ravel()) for m in dcov),
                     tuple(float(v) for v in kept), (float(g[0]), float(g[1]), float(g[2])), subsampled, kind)


def _check_level(level: np.ndarray) -> np.ndarray:
    lev = np.asarray(level, dtype=np.float64)
    lev = lev.reshape(-1, 3) if lev.ndim == 2 and lev.shape[1] == 3 else lev
    if lev.size == 0 or lev.shape[-1] != 3 or lev.ndim > 2 or not np.all(np.isfinite(lev)) or np.any(lev <= 0):
        raise InputError(f"the level must be positive linear colours, (3,) or (N, 3), got shape {np.shape(level)}",
                         name="level")
    return lev.reshape(-1, 3)


# ------------------------------------------------------------------------------------------------------------
# Demosaicing: a Bayer mosaic's noise through a bilinear demosaic, as a noise spectrum (issue 16, item 4)
# ------------------------------------------------------------------------------------------------------------
#
# A Bayer sensor samples each channel k on its own lattice: R and B on one site of each 2x2 tile (density
# rho = 1/4), G on two diagonal ones (rho = 1/2, a quincunx) (Bayer, US patent 3,971,065, 1976). A bilinear demosaic
# fills the rest by convolving the channel's samples (zeros elsewhere) with h_RB = (1/2, 1, 1/2)^T (1/2, 1, 1/2) or
# h_G = the cross (1 at the centre, 1/4 at the four neighbours) (Gunturk et al., "Demosaicking: color filter array
# interpolation", IEEE Signal Processing Magazine 22(1):44, 2005, section "bilinear"). Raw noise white of variance
# s_k^2 per site then leaves the channel's noise h_k * (1_k n), cyclostationary over the tile; averaged over the tile's
# phase its autocorrelation is rho_k s_k^2 sum_v h_k(v) h_k(v + t), so its spectrum (Wiener-Khinchin) is
#
#     S_k(w) = rho_k s_k^2 |H_k(w)|^2,  H_RB = (1 + cos w_x)(1 + cos w_y),  H_G = 1 + (cos w_x + cos w_y) / 2,   (2)
#
# 4 s^2 at DC and 0 at Nyquist for R and B (per-pixel variance 9/16 s^2; G: 2 s^2 at DC, 5/8 s^2): a white estimate
# at high frequency reads almost none of it. The channels come from disjoint sites: their noises are uncorrelated.
# The demosaic's 8-bit output adds its rounding, 1/12 code^2, white.
#
# Finding the mosaic: Immerkaer's operator L (a separable second difference) convolved with h_RB vanishes at the
# three phases of a tile where R was not sampled (L * h_RB is non-zero only on the sampling lattice), whatever the
# raw values: there the operator reads only the output's rounding, at the sampling phase the raw content. An image
# without a mosaic has four statistically equal phases. So a bilinear Bayer demosaic shows as R's and B's operator
# reading highest at one phase each, at least BAYER_RATIO times their other phases', the two diagonally opposite in
# the tile. The raw noise s_k is then Immerkaer's estimate on the channel's own sampling lattice (every second row and
# column at its phase; G's two lattices pooled), where the samples are the raw values and their noise is white.
#
# A colour matrix after the demosaic (camera RGB -> the output's primaries, applied in linear light before the tone
# curve) mixes the raw channels: output c's noise is sum_k M_ck d_k, d_k the demosaiced noise of raw channel k, and
# through the sRGB curve (locally affine) e_c = sum_k a_ck h_k * (1_k n_k) in codes, a_ck = g_c M_ck s_k (g_c the
# curve's slope at c's level, n_k unit white noise). Its spectrum is then not diagonal:
#
#     S(w) = sum_k a_k a_k^T rho_k |H_k(w)|^2 + I / 12,    a_k = (a_Rk, a_Gk, a_Bk), the raw channel's column,      (3)
#
# eq. (2) when the matrix is the identity (a_k = s_k e_k). R's and B's off-lattice phases no longer read the
# rounding alone (G's noise is in them), so the test above misses the mosaic. But each phase's reading still has a
# known profile (Immerkaer 1996's operator L on eq. 2's channels): L * e_c at a pixel of tile phase p has the
# variance sum_k a_ck^2 P_k(p) (+ 36/12 of rounding: L's
# squared taps sum to 36), P_k(p) = sum of (L * h_k)(v)^2 over the offsets v that reach k's lattice from p
# (:func:`_phase_profile`): R and B 2.25 at their own site and 0 at the other three; G 5 at its two sites and 1.5 at
# the R and B sites. Immerkaer's reading (the operator's sd / 6) squared at the four phases, y_c(p) = sum_k a_ck^2
# P_k(p) / 36 + 1/12, gives a_ck^2 by back-substitution: G's from its two sites, then R's and B's from their own
# (:func:`_phase_fit`). The same for the sums and differences e_c +- e_c' (rounding 2/12) gives (a_ck +- a_c'k)^2,
# hence a_ck a_c'k = ((a_ck + a_c'k)^2 - (a_ck - a_c'k)^2) / 4 (the polarization identity): the 3x3 matrix
# C_k = a_k a_k^T per raw channel, of rank one, whose leading eigenvector gives a_k (sign: a_kk > 0). The mosaic
# shows when, for R and B, the excess of their own site's reading over what G explains (a_kk^2 P_RB / 36) is at
# least BAYER_RATIO^2 - 1 times what the other colour's site holds beyond G (a_k'k^2 P_RB / 36) plus the rounding:
# with no mosaic the four phases are statistically equal and these two excesses are equal; with the identity matrix
# it is the test above (own-site reading against the rounding). The image's own detail at the operator's scale
# is taken to read the same at the four phases (a term T_cc' added to every phase's reading of channels c, c'; detail
# that went through the demosaic does not: it reads like the noise and is over-read as noise); through
# the back-substitution it enters C_k as w_k T (:data:`_DETAIL_WEIGHT`), which a rank-one C_k cannot hold, so T is
# fitted beside the a_k (:func:`_noise_columns`; left in, it read dark skin's G noise 18 % high). The fit is made
# only where the test above fails: where it holds, R's and B's off-lattice phases read the rounding alone, so no
# matrix mixes much into them (G at most about 5 % of their variance, the other colour a tenth), and eq. (2) as
# read on each lattice is kept (G's share is not taken from the fit there: a demosaic whose G is not bilinear,
# e.g. OpenCV's edge-aware one, reads as G mixed with R and B).

#: How far R's and B's sampling phase must read above their other three phases for a bilinear mosaic to be found
#: (ideally without limit: the others read only the rounding; equal phases differ by sampling error and one step of
#: the median of integer codes, a factor up to 2 at the rounding floor).
BAYER_RATIO = 3.0
#: The bilinear demosaic's kernels (Gunturk et al. 2005): R and B, G.
H_RB = np.outer([0.5, 1.0, 0.5], [0.5, 1.0, 0.5])
H_G = np.array([[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]])
#: Most pixels one of eq. (3)'s phase readings takes (evenly strided; a MAD's sigma to about 0.3 %).
PHASE_MAX_PIXELS = 200_000


@dataclass(frozen=True)
class BayerNoise:
    """A bilinear Bayer mosaic found in an image (:func:`bayer_raw_sigma`): the tile phase (row, column) where R and
    B were sampled, and the raw noise per channel before the demosaic (the image's units). ``mixing``: where a colour
    matrix followed the demosaic (eq. 3), the amplitude a_ck of raw channel k's noise in output channel c (row c,
    column k; ``raw_sigma`` is then its diagonal); None: no mixing (eq. 2)."""

    r_phase: tuple[int, int]
    b_phase: tuple[int, int]
    raw_sigma: tuple[float, float, float]
    mixing: tuple[tuple[float, float, float], ...] | None = None

    def amplitudes(self) -> np.ndarray:
        """(3, 3): a_ck, output channel c's noise per unit of raw channel k's (eq. 3); diag(raw_sigma) unmixed."""
        if self.mixing is None:
            return np.diag(np.asarray(self.raw_sigma, dtype=np.float64))
        return np.asarray(self.mixing, dtype=np.float64)

    def mixed_share(self) -> np.ndarray:
        """(3,): per output channel, the share of its demosaiced noise variance that the other raw channels bring
        (0 without mixing)."""
        part = self.amplitudes() ** 2 * np.array([9 / 16, 5 / 8, 9 / 16])
        return 1.0 - np.diag(part) / np.maximum(np.sum(part, axis=1), 1e-300)

    def pixel_sigma(self) -> np.ndarray:
        """The demosaiced noise per pixel and channel (eq. 2's integral: 9/16 s^2 for R and B, 5/8 s^2 for G; with a
        colour matrix the sum over the raw channels of a_ck^2 times the same)."""
        return np.sqrt(self.amplitudes() ** 2 @ np.array([9 / 16, 5 / 8, 9 / 16]))


def _phase_readings(lo: list[np.ndarray], inner: np.ndarray) -> np.ndarray:
    """(3, 2, 2): Immerkaer's robust reading of each channel at each phase of the 2x2 tile, on ``inner``; ``lo``: the
    operator's output per channel."""
    out = np.zeros((3, 2, 2))
    for k in range(3):
        r = np.abs(lo[k])
        for i in (0, 1):
            for j in (0, 1):
                sel = r[i::2, j::2][inner[i::2, j::2]]
                out[k, i, j] = float(np.median(sel)) / (0.6745 * 6.0) if sel.size >= 25 else 0.0
    return out


def _phase_profile(h: np.ndarray, lattice: np.ndarray) -> np.ndarray:
    """(2, 2): P(p), the variance of Immerkaer's operator at tile phase p on a demosaiced channel of unit raw noise:
    the sum of (L * h)(v)^2 over the offsets v from p to a site of ``lattice`` ((2, 2) bool, the channel's sampling
    sites in the tile)."""
    k = ndimage.convolve(np.pad(_IMMERKAER, 2), h, mode="constant")  # L * h, 7x7 around the centre
    c = k.shape[0] // 2
    out = np.zeros((2, 2))
    for i in (0, 1):
        for j in (0, 1):
            for a in range(k.shape[0]):
                for b in range(k.shape[1]):
                    if lattice[(i - (a - c)) % 2, (j - (b - c)) % 2]:
                        out[i, j] += k[a, b] ** 2
    return out


#: Eq. (3)'s profiles for an RGGB tile (R at (0, 0)), per unit raw variance: R, G, B.
_PROFILES = (_phase_profile(H_RB, np.array([[True, False], [False, False]])),
             _phase_profile(H_G, np.array([[False, True], [True, False]])),
             _phase_profile(H_RB, np.array([[False, False], [False, True]])))


def _median_continuous(a: np.ndarray) -> float:
    """The median of values that are integers (an integer image's operator output, to 1e-6), interpolated within
    its unit class (the textbook median of grouped data, L + (n/2 - F) / f times the class width: here
    m - 1/2 + (n/2 - below) / at, m the middle value): a plain median moves in steps of 1, 8 % of a reading of 6.
    Of other values the plain median."""
    if a.size == 0:
        return 0.0
    r = np.round(a)
    if float(np.max(np.abs(a - r))) > 1e-6:
        return float(np.median(a))
    m = float(np.partition(r, r.size // 2)[r.size // 2])
    below = int(np.count_nonzero(r < m))
    at = int(np.count_nonzero(r == m))
    return m - 0.5 + (0.5 * r.size - below) / at


def _phase_fit(lo: list[np.ndarray], inner: np.ndarray,
               rounding: float) -> tuple[tuple[int, int], np.ndarray | None]:
    """Eq. (3)'s fit on ``inner`` (``lo``: Immerkaer's operator per channel): (R's phase, C (3 raw, 3, 3) with
    C_k = a_k a_k^T, or None where the mosaic does not show: the notes above eq. 3)."""
    sel = [inner[i::2, j::2] for i in (0, 1) for j in (0, 1)]
    step = [max(1, int(np.count_nonzero(s)) // PHASE_MAX_PIXELS) for s in sel]

    def squared(r: np.ndarray) -> np.ndarray:  # Immerkaer's reading squared per phase
        out = np.zeros((2, 2))
        for n, (i, j) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            x = np.abs(r[i::2, j::2][sel[n]][:: step[n]])
            out[i, j] = (_median_continuous(x) / (0.6745 * 6.0)) ** 2 if x.size >= 25 else 0.0
        return out

    p_own, p_gg, p_grb = _PROFILES[0][0, 0] / 36.0, _PROFILES[1][0, 1] / 36.0, _PROFILES[1][0, 0] / 36.0

    def solve(y: np.ndarray, r: float, rp: tuple[int, int]) -> np.ndarray:
        """(a_R^2, a_G^2, a_B^2) of one channel's four readings: G's sites hold G alone (R's and B's profiles are 0
        there), then R's and B's own sites less G's share there."""
        bp, g1, g2 = (1 - rp[0], 1 - rp[1]), (rp[0], 1 - rp[1]), (1 - rp[0], rp[1])
        qg = (0.5 * (y[g1] + y[g2]) - r) / p_gg
        return np.array([(y[rp] - r - qg * p_grb) / p_own, qg, (y[bp] - r - qg * p_grb) / p_own])

    read = [squared(lo[c]) for c in range(3)]
    best: tuple[float, tuple[int, int]] | None = None
    for rp in ((0, 0), (0, 1), (1, 0), (1, 1)):
        qr, qb = solve(read[0], rounding, rp), solve(read[2], rounding, rp)
        # R's and B's own-site excess over what G explains, against the other colour's site's and the rounding
        own = np.array([qr[0], qb[2]]) * p_own
        rest = np.maximum(np.array([qr[2], qb[0]]), 0.0) * p_own + rounding
        score = float(np.min(own / rest))
        if best is None or score > best[0]:
            best = (score, rp)
    assert best is not None
    score, rp = best
    if not score >= BAYER_RATIO**2 - 1.0:
        return rp, None
    cm = np.zeros((3, 3, 3))
    for c in range(3):
        cm[:, c, c] = solve(read[c], rounding, rp)
        for d in range(c + 1, 3):
            plus = solve(squared(lo[c] + lo[d]), 2.0 * rounding, rp)
            minus = solve(squared(lo[c] - lo[d]), 2.0 * rounding, rp)
            cm[:, c, d] = cm[:, d, c] = (plus - minus) / 4.0  # the polarization identity
    return rp, cm


def _rank_one(cm: np.ndarray) -> np.ndarray:
    """(3, 3) a (column k: a_k) from C_k = a_k a_k^T, each the leading eigenvector times the root of its eigenvalue,
    with a_kk >= 0."""
    a = np.zeros((3, 3))
    for k in range(3):
        w, u = np.linalg.eigh(cm[k])
        col = math.sqrt(max(float(w[-1]), 0.0)) * u[:, -1]
        a[:, k] = -col if col[k] < 0 else col
    return a


#: How the image's own detail enters eq. (3)'s fit: a reading T added at all four phases alike enters C_k as w_k T
#: through the back-substitution (:func:`_phase_fit`): G 1/P_G(G site), R and B (1 - P_G(R site)/P_G(G site))/P_RB.
_DETAIL_WEIGHT = np.array([(1.0 - _PROFILES[1][0, 0] / _PROFILES[1][0, 1]) * 36.0 / _PROFILES[0][0, 0],
                           36.0 / _PROFILES[1][0, 1],
                           (1.0 - _PROFILES[1][0, 0] / _PROFILES[1][0, 1]) * 36.0 / _PROFILES[2][1, 1]])


def _noise_columns(cm: np.ndarray, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """(a, T): eq. (3)'s columns a_k and the detail term T (3x3, positive semi-definite) of C_k = a_k a_k^T + w_k T
    (:data:`_DETAIL_WEIGHT`), by alternating least squares: a_k the rank-one part of C_k - w_k T, T the w-weighted
    mean of what the a_k leave, projected onto the positive semi-definite matrices."""
    w = _DETAIL_WEIGHT
    t = np.zeros((3, 3))
    a = _rank_one(cm)
    for _ in range(iterations):
        a = _rank_one(cm - w[:, None, None] * t[None])
        res = cm - np.einsum("ck,dk->kcd", a, a)
        ev, u = np.linalg.eigh(np.einsum("k,kcd->cd", w, res) / float(np.sum(w**2)))
        t = (u * np.maximum(ev, 0.0)) @ u.T
    return a, t


def _image_and_where(values: np.ndarray, where: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """An (H, W, 3) image as float64 and the mask of the pixels to measure over (all where ``where`` is None),
    each checked."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise InputError(f"expected an (H, W, 3) image, got shape {v.shape}", name="values")
    m = np.ones(v.shape[:2], bool) if where is None else np.asarray(where, dtype=bool)
    if m.shape != v.shape[:2]:
        raise InputError(f"shape {m.shape} differs from the image's {v.shape[:2]}", name="where")
    return v, m


def bayer_raw_sigma(values: np.ndarray, where: np.ndarray | None = None) -> BayerNoise | None:
    """The bilinear Bayer mosaic an (H, W, 3) image was demosaiced from, and its raw noise per channel (the notes
    above eq. 2), or None where no mosaic shows. ``where``: the pixels to measure over (the skin; pixels that are
    not finite are left out). Where a colour matrix followed the demosaic, its mixing of the raw channels' noise
    (eq. 3, ``BayerNoise.mixing``)."""
    v, m = _image_and_where(values, where)
    finite = np.all(np.isfinite(v), axis=2)
    if not np.all(finite):  # a NaN or inf pixel is not measured, as outside ``where``; filled so that it spreads none
        m = m & finite
        v = np.where(finite[..., None], v, 0.0)
    inner = ndimage.binary_erosion(m, iterations=2, border_value=0)
    if inner.sum() < 400:
        return None
    lo = [ndimage.convolve(v[..., k], _IMMERKAER, mode="reflect") for k in range(3)]
    diag = _diagonal_mosaic(v, m, _phase_readings(lo, inner))
    if diag is not None:
        return diag  # R and B read the rounding off their lattice: no colour matrix mixes them (eq. 2 as today)
    rp, cm = _phase_fit(lo, inner, _ROUND)
    if cm is None:
        return None
    a, _ = _noise_columns(cm)
    return BayerNoise(rp, (1 - rp[0], 1 - rp[1]), (float(a[0, 0]), float(a[1, 1]), float(a[2, 2])),
                      tuple((float(r[0]), float(r[1]), float(r[2])) for r in a))


def _diagonal_mosaic(v: np.ndarray, m: np.ndarray, ph: np.ndarray) -> BayerNoise | None:
    """Eq. (2)'s mosaic (the notes above it) from the phase readings ``ph`` (:func:`_phase_readings`): R and B each
    read highest at one phase, BAYER_RATIO times their other three, diagonally opposite; the raw noise read on each
    channel's own lattice."""
    found = []
    for k in (0, 2):
        flat = ph[k].ravel()
        top = int(np.argmax(flat))
        rest = np.delete(flat, top)
        if not flat[top] >= BAYER_RATIO * max(float(np.max(rest)), 1e-12):
            return None
        found.append((top // 2, top % 2))
    (ri, rj), (bi, bj) = found
    if (ri != 1 - bi) or (rj != 1 - bj):
        return None  # not one Bayer tile: R and B sampled at diagonally opposite sites
    sig = []
    for k, phases in ((0, [(ri, rj)]), (1, [(ri, 1 - rj), (1 - ri, rj)]), (2, [(bi, bj)])):
        resp = []
        for i, j in phases:
            sub, sm = v[i::2, j::2, k], ndimage.binary_erosion(m[i::2, j::2], iterations=1, border_value=0)
            resp.append(np.abs(ndimage.convolve(sub, _IMMERKAER, mode="reflect"))[sm])
        r = np.concatenate(resp)
        sig.append(float(np.median(r)) / (0.6745 * 6.0) if r.size else 0.0)
    return BayerNoise((ri, rj), (bi, bj), (sig[0], sig[1], sig[2]))


def demosaic_code_spectrum(raw_sigma: np.ndarray | tuple, *, nbins: int = 48, nf: int = 128,
                           rounding: float = _ROUND) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (2) or (3) per radial frequency band, as :func:`jpeg_code_spectrum` gives it: (band centres in cycles/px,
    the 3x3 noise cross-spectrum of (R, G, B) per band (eq. 2's diagonal: the channels come from disjoint sites),
    the share of signal kept: 1). ``raw_sigma``: the raw noise per channel (the image's units), or (3, 3) the
    amplitudes a_ck of a colour matrix's mixing (:meth:`BayerNoise.amplitudes`; eq. 3, not diagonal);
    ``rounding``: the output's white rounding variance (1/12 for 8-bit codes)."""
    raw = np.asarray(raw_sigma, dtype=np.float64)
    if raw.shape == (3, 3):
        a = raw
    elif raw.shape in ((), (1,), (3,)) and np.all(raw >= 0):
        a = np.diag(np.broadcast_to(raw, (3,)))
    else:
        a = np.full((3, 3), np.nan)
    if not np.all(np.isfinite(a)):
        raise InputError(f"the raw noise must be three finite values >= 0, or a (3, 3) mixing of finite values, got "
                         f"{raw_sigma!r}", name="raw_sigma")
    w = 2.0 * np.pi * np.arange(nf) / nf
    cy, cx = np.cos(w)[:, None], np.cos(w)[None, :]
    h_rb = ((1.0 + cy) * (1.0 + cx)) ** 2
    h_g = (1.0 + 0.5 * (cy + cx)) ** 2
    grid = np.zeros((nf, nf, 3, 3))
    for k, (rho, h2) in enumerate(((0.25, h_rb), (0.5, h_g), (0.25, h_rb))):
        # eq. (3): rho_k a_k a_k^T |H_k|^2 (eq. 2 on the diagonal where a is diagonal)
        grid += (rho * np.outer(a[:, k], a[:, k]))[None, None] * h2[..., None, None]
    grid += rounding * np.eye(3)[None, None]
    f = np.arange(nf) / nf
    f = np.where(f >= 0.5, f - 1.0, f)
    fr = np.hypot(f[:, None], f[None, :])
    edges = np.linspace(0.0, math.sqrt(0.5), nbins + 1)
    idx = np.clip(np.searchsorted(edges, fr.ravel(), side="right") - 1, 0, nbins - 1)
    cnt = np.bincount(idx, minlength=nbins).astype(np.float64)
    keep = cnt > 0
    cov = np.stack([np.bincount(idx, weights=grid.reshape(-1, 9)[:, j], minlength=nbins) for j in range(9)], -1)
    fc = np.bincount(idx, weights=fr.ravel(), minlength=nbins)
    return fc[keep] / cnt[keep], (cov[keep] / cnt[keep, None]).reshape(-1, 3, 3), np.ones(int(keep.sum()))


def demosaic_density_noise(raw_sigma: np.ndarray | tuple, level: np.ndarray, *, nbins: int = 48) -> JpegNoise:
    """The densities' noise per frequency of an 8-bit sRGB image bilinearly demosaiced from a mosaic whose raw codes
    held ``raw_sigma`` (per channel, codes; :func:`bayer_raw_sigma`; or (3, 3) a colour matrix's mixing,
    :meth:`BayerNoise.amplitudes`), at the linear colours ``level`` ((3,) or (N, 3), as :func:`jpeg_density_noise`):
    eq. (2) or (3) through the sRGB gains (eq. 1), in the interface the kernels take (:class:`JpegNoise`, ``kind``
    "demosaic")."""
    lev = _check_level(level)
    f, cov, kept = demosaic_code_spectrum(raw_sigma, nbins=nbins)
    return _in_density(f, cov, kept, lev, False, "demosaic")


# ------------------------------------------------------------------------------------------------------------
# Linear 16-bit and sensor input: the sensor's signal-dependent noise (issue 16, item 4)
# ------------------------------------------------------------------------------------------------------------
#
# A linear image straight from a sensor holds Poisson-Gaussian noise: in counts, var(y) = y / K + (sigma_r / K)^2
# (+ 1/12 of rounding; EMVA 1288 Release 4.0, section 2.2), K electrons per count. With the camera's calibration
# (a session's "camera" calibration) the variance is known per pixel (labrig.pipeline.pair_images(variance=True)
# carries it to the diffuse: :class:`SensorNoise`). Without one it is estimated from the image itself,
# var(y) = a y + b (Foi, Trimeche, Katkovnik and Egiazarian, "Practical Poissonian-Gaussian noise modeling and
# fitting for single-image raw-data", IEEE TIP 17(10):1737, 2008, eqs. 3-5): the diagonal Haar detail of 2x2
# blocks, zero for a locally linear signal, holds the noise alone (its variance is the block's mean variance),
# the block mean gives the level; blocks whose mean is not smooth against the noise are left out, the rest are
# binned by level (their level sets), each bin's variance read robustly (a MAD) and a y + b fitted by weighted
# least squares to the bins (:func:`fit_poisson_gaussian`). The fit is identified where the bins span a range of
# levels wide enough to separate a from b; elsewhere prepare takes the white level and says so.

#: A fit's signal-dependent part is taken when its standard error is below this fraction of a (each channel).
PG_MAX_REL_ERROR = 0.2
#: Fewest level bins and blocks per bin for a fit.
PG_MIN_BINS, PG_MIN_PER_BIN = 8, 100
#: Blocks a fit reads at most (a 6 MP image holds 1.5 million).
PG_MAX_BLOCKS = 250_000


@dataclass(frozen=True)
class SensorNoise:
    """A linear image's noise variance per pixel and channel (H, W, 3), in the image's own units, from the camera's
    calibration (``source`` says which), as :func:`labrig.pipeline.pair_images` (``variance=True``) gives it."""

    variance: np.ndarray
    source: str


@dataclass(frozen=True)
class PoissonGaussian:
    """var(y) = a y + b per channel, fitted to an image (:func:`fit_poisson_gaussian`); ``identified`` False (and
    ``reason`` why) where the image does not separate a from b."""

    a: np.ndarray  # (3,)
    b: np.ndarray  # (3,)
    a_error: np.ndarray  # (3,) standard errors of a
    levels: tuple[float, float]  # the lowest and highest bin level fitted
    identified: bool
    reason: str = ""

    def variance(self, values: np.ndarray) -> np.ndarray:
        """a y + b per pixel and channel, floored at a quarter of the fitted variance at the lowest level fitted
        (b may fit below 0: Foi et al. 2008's pedestal or a clipped toe)."""
        y = np.clip(np.asarray(values, dtype=np.float64), 0.0, None)
        floor = 0.25 * np.maximum(self.a * self.levels[0] + self.b, 1e-20)
        return np.maximum(self.a * y + self.b, floor)

    def describe(self) -> str:
        return ("signal-dependent noise fitted to the image (Foi et al. 2008): var = a x + b, a = "
                + ", ".join(f"{v:.3g}" for v in self.a) + "; b = " + ", ".join(f"{v:.3g}" for v in self.b)
                + " (R, G, B; x in full scale)")


def _haar_blocks(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(block mean, diagonal Haar detail) of the 2x2 blocks of a plane: d = (x00 - x01 - x10 + x11) / 2 has the
    block's mean variance and no linear signal."""
    h, w = (v.shape[0] // 2) * 2, (v.shape[1] // 2) * 2
    a, b, c, d = v[0:h:2, 0:w:2], v[0:h:2, 1:w:2], v[1:h:2, 0:w:2], v[1:h:2, 1:w:2]
    return (a + b + c + d) / 4.0, (a - b - c + d) / 2.0


def _level_bins(level: np.ndarray, detail: np.ndarray, nbins: int,
                pred: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean level, MAD variance, count) per bin of levels (equal widths between the 0.1 and 99.9 percentiles, so
    that the darkest levels, where b shows, get bins of their own) with at least PG_MIN_PER_BIN blocks. ``pred``: a
    first fit's variance per block: the detail is read in its units and scaled back by the bin's mean (a MAD of a
    scale mixture reads below its mean variance, by up to 20 % in a dark bin whose variance spans 3x)."""
    if level.size < PG_MIN_PER_BIN:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    lo, hi = np.quantile(level, [0.001, 0.999])
    edges = np.linspace(lo, hi, nbins + 1) if hi > lo else np.array([lo, lo + 1e-12])
    idx = np.searchsorted(edges, level, side="right") - 1
    mu, var, n = [], [], []
    for j in range(len(edges) - 1):
        sel = idx == j
        k = int(np.count_nonzero(sel))
        if k < PG_MIN_PER_BIN:
            continue
        mu.append(float(np.mean(level[sel])))
        # MAD of a zero-mean Gaussian: median |d| = 0.6745 sigma
        if pred is None:
            var.append((float(np.median(np.abs(detail[sel]))) / 0.6745) ** 2)
        else:
            ps = pred[sel]
            var.append((float(np.median(np.abs(detail[sel]) / np.sqrt(ps))) / 0.6745) ** 2 * float(np.mean(ps)))
        n.append(k)
    return np.array(mu), np.array(var), np.array(n, dtype=np.float64)


def _wls_line(mu: np.ndarray, var: np.ndarray, n: np.ndarray) -> tuple[float, float, float]:
    """(a, b, se(a)) of var = a mu + b, weighted by each bin variance's own: a MAD's variance of sigma^2 is about
    2 sigma^4 / (0.37 n) (its Gaussian efficiency 37 %); two passes, the weights at the first fit's values."""
    x = np.column_stack([mu, np.ones_like(mu)])
    fit = np.maximum(var, 1e-30)
    for _ in range(2):
        wgt = n * 0.37 / (2.0 * fit**2)
        cov = np.linalg.pinv(x.T @ (x * wgt[:, None]))
        a, b = cov @ (x.T @ (wgt * var))
        fit = np.maximum(a * mu + b, 0.05 * np.maximum(var, 1e-30))
    return float(a), float(b), float(np.sqrt(max(cov[0, 0], 0.0)))


def fit_poisson_gaussian(values: np.ndarray, where: np.ndarray | None = None, *, full_scale: float = 1.0,
                         nbins: int = 24) -> PoissonGaussian:
    """var(y) = a y + b per channel of a linear (H, W, 3) image (the notes above; Foi et al. 2008).

    ``where``: the pixels to fit over (default all); blocks with a pixel at or below 0 or at 99.5 % of
    ``full_scale`` (clipped) are left out."""
    v, m = _image_and_where(values, where)
    a_s, b_s, e_s = np.zeros(3), np.zeros(3), np.full(3, np.inf)
    lo, hi, reasons = np.inf, -np.inf, []
    for k in range(3):
        plane = v[..., k]
        mean, det = _haar_blocks(plane)
        mn, _ = _haar_blocks(np.where(m & np.isfinite(plane), plane, np.nan))
        ok = np.isfinite(mn)
        for sl in (plane[0::2, 0::2], plane[0::2, 1::2], plane[1::2, 0::2], plane[1::2, 1::2]):
            s = sl[: mean.shape[0], : mean.shape[1]]
            ok &= (s > 0) & (s < 0.995 * full_scale)
        if np.count_nonzero(ok) < PG_MIN_BINS * PG_MIN_PER_BIN:
            reasons.append(f"{'RGB'[k]}: too few unclipped 2x2 blocks")
            continue
        # level: the block means smoothed over 3x3 blocks; smoothness: the local energy of the block means' Laplacian
        # (m - its 3x3 mean) over 5x5 blocks, which for noise alone is 72/81 of the block mean's variance (a quarter of
        # the detail's); pass 1 bins all blocks, pass 2 keeps those whose energy is within 1.6x of pass 1's noise
        mean0 = np.where(ok, mean, 0.0)
        lev = ndimage.uniform_filter(mean0, 3, mode="reflect")
        lap2 = ndimage.uniform_filter((mean0 - lev) ** 2, 5, mode="reflect")
        sel = ok
        a = b = se = 0.0
        mu = np.zeros(0)
        pred = None
        for pass_ in range(2):
            # at most PG_MAX_BLOCKS blocks, evenly strided (a bin's variance to about 3 %)
            pick = np.flatnonzero(sel)[:: max(1, int(np.count_nonzero(sel)) // PG_MAX_BLOCKS)]
            mu, var, n = _level_bins(lev.ravel()[pick], det.ravel()[pick], nbins,
                                     None if pred is None else pred.ravel()[pick])
            if mu.size < PG_MIN_BINS:
                break
            a, b, se = _wls_line(mu, var, n)
            if pass_ == 0:
                pred = np.maximum(a * lev + b, 0.05 * float(np.min(var)))
                sel = ok & (lap2 <= 1.6 * (72.0 / 81.0) * pred / 4.0)
        if mu.size < PG_MIN_BINS:
            reasons.append(f"{'RGB'[k]}: the smooth blocks fill fewer than {PG_MIN_BINS} level bins")
            continue
        a_s[k], b_s[k], e_s[k] = a, b, se
        lo, hi = min(lo, float(mu.min())), max(hi, float(mu.max()))
        if not (a > 0 and se <= PG_MAX_REL_ERROR * a):
            reasons.append(f"{'RGB'[k]}: a = {a:.3g} +- {se:.3g} (levels {mu.min():.3g}-{mu.max():.3g})")
        elif not np.all(a * mu + b > 0):
            reasons.append(f"{'RGB'[k]}: a x + b < 0 at the lowest level {mu.min():.3g}")
    return PoissonGaussian(a_s, b_s, e_s, (float(lo), float(hi)), not reasons, "; ".join(reasons))
