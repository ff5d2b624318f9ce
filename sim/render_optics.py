"""The world-free parts of the renderer (:mod:`labrig.sim.render`): the reflection laws of the sample's surface and
the DCT-II convolution that blurs the subsurface light (transfer on the DCT grid, low-pass transforms)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.fft

from labrig.analysis.psf_models import PSFModel

WORKERS = 2  # FFT threads (the machine this runs on is small)


def fresnel_rp(cos_i: np.ndarray | float, n: float) -> np.ndarray:
    """Fresnel power reflectance for p-polarized light from air into index ``n``.

    r_p = (n cos_i - cos_t) / (n cos_i + cos_t) with sin_t = sin_i / n (Fresnel equations, Hecht,
    *Optics*, §4.6; sign convention irrelevant for |r_p|^2). Zero at Brewster's angle atan(n); ((n-1)/(n+1))^2 at normal
    incidence.

    Parameters
    ----------
    cos_i : array, cosine of the angle of incidence, in [0, 1].
    n : refractive index of the sample (ambient 1).
    """
    a = np.asarray(cos_i)
    c = np.clip(a if a.dtype == np.float32 else a.astype(np.float64), 0.0, 1.0)  # float32 stays float32
    if c.ndim == 0:
        sin_t2 = (1.0 - c * c) / (n * n)
        cos_t = np.sqrt(1.0 - sin_t2)
        rp = (n * c - cos_t) / (n * c + cos_t)
        return rp * rp
    # the same operations in place (frames: four arrays instead of eleven)
    cos_t = np.multiply(c, c)
    np.subtract(1.0, cos_t, out=cos_t)
    cos_t /= n * n  # sin^2 theta_t
    np.subtract(1.0, cos_t, out=cos_t)
    np.sqrt(cos_t, out=cos_t)
    c *= n
    den = c + cos_t
    c -= cos_t
    c /= den
    c *= c
    return c


def beckmann(cos_h: np.ndarray, m: float) -> np.ndarray:
    """Beckmann microfacet distribution D(h) = exp(-tan^2 a / m^2) / (pi m^2 cos^4 a), per steradian.

    Normalized so that the projected facet area is one: int D cos a dw = 1 (Beckmann distribution as in
    Walter et al., EGSR 2007, "Microfacet models for refraction", §5.1; tested numerically).
    float32 input is computed in float32.
    """
    a = np.asarray(cos_h)
    c = np.clip(a if a.dtype == np.float32 else a.astype(np.float64), 1e-6, 1.0)
    c2 = c * c
    tan2 = (1.0 - c2) / c2
    return np.exp(tan2 * (-1.0 / (m * m))) / (np.pi * m * m * c2 * c2)


def malus(theta_deg: float, extinction: float) -> float:
    """Analyzer transmission of the polarized (specular) part: (1 - eps) cos^2 theta + eps."""
    c = math.cos(math.radians(theta_deg))
    return (1.0 - extinction) * c * c + extinction


def normalize(v: tuple[float, float, float]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def beckmann32(cos_h: np.ndarray, m: float) -> np.ndarray:
    """:func:`beckmann` for float32 input, in place on a new array: exp(-tan^2 a / m^2) / (pi m^2 cos^4 a)."""
    c2 = np.clip(cos_h, np.float32(1e-6), np.float32(1.0))
    c2 *= c2
    d = np.reciprocal(c2)  # 1 / cos^2 = 1 + tan^2
    c2 *= c2
    c2 *= np.float32(math.pi * m * m)  # pi m^2 cos^4
    d -= np.float32(1.0)
    d *= np.float32(-1.0 / (m * m))
    np.exp(d, out=d)
    d /= c2
    return d


N_TAB = 8192  # radial frequencies of the transfer table (geometric), see dct_transfer
DIRECT_TRANSFER_PX = 65536  # grids up to this size evaluate H directly (no table, no band limit)
#: Transfer values below this fraction of H(0) are dropped (the band limit of the subsurface blur).
TRANSFER_FLOOR = 1e-10


def dct_freqs(shape: tuple[int, int], pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies (1/mm) of the DCT-II grid along rows and columns: k / (2 N pixel_mm)."""
    h, w = shape
    return np.arange(h) / (2.0 * h * pixel_mm), np.arange(w) / (2.0 * w * pixel_mm)


def table_freqs(shape: tuple[int, int], pixel_mm: float) -> tuple[np.ndarray, float, float]:
    """The geometric radial table of the grid: f_tab (n_tab + 1,) with f_tab[0] = 0 and f0 e^(k dl) after,
    reaching just beyond the grid's largest frequency; and f0, dl."""
    h, w = shape
    fy, fx = dct_freqs(shape, pixel_mm)
    f_pos = [float(v) for v in (fy[1] if h > 1 else 0.0, fx[1] if w > 1 else 0.0) if v > 0]
    f0 = min(f_pos) / 16.0
    dl = math.log(math.hypot(fy[-1], fx[-1]) * 1.001 / f0) / (N_TAB - 1)
    return np.concatenate([[0.0], f0 * np.exp(dl * np.arange(N_TAB))]), f0, dl


def dct_grid(shape: tuple[int, int], pixel_mm: float,
              block: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where the DCT-II grid frequencies (of the top-left ``block`` of the grid) fall in the table of
    :func:`table_freqs`: f lies between f_tab[index] and f_tab[index + 1], at the fraction ``weight`` of
    the way in log f. Returns index (intp) and weight (float32)."""
    fy, fx = dct_freqs(shape, pixel_mm)
    if block is not None:
        fy, fx = fy[:block[0]], fx[:block[1]]
    _, f0, dl = table_freqs(shape, pixel_mm)
    # table position u = 1 + log(f / f0) / dl = 1 + log(f^2 / f0^2) / (2 dl), in float32 (the interpolation
    # is accurate to ~1e-6 anyway); only f = 0 (k = 0, 0) lies below f0: it gets u = 0, the f = 0 entry
    u = np.add.outer((fy * fy).astype(np.float32), (fx * fx).astype(np.float32))
    u[0, 0] = f0 * f0
    u *= np.float32(1.0 / (f0 * f0))
    np.log(u, out=u)
    u *= np.float32(0.5 / dl)
    u += np.float32(1.0)
    u[0, 0] = 0.0
    index = u.astype(np.intp)
    np.minimum(index, N_TAB - 1, out=index)
    u -= index  # exact in float32 (u < 2^13)
    return index, u


def transfer_tables(model: PSFModel, theta: Any, f_tab: np.ndarray) -> np.ndarray:
    """H at the table frequencies and its steps to the next entry, (c, 2, n_tab + 1) float32."""
    rows = np.atleast_2d(model.transfer(f_tab, np.asarray(theta, dtype=float))).astype(np.float32)
    return np.stack([np.stack([row, np.diff(row, append=row[-1:])]) for row in rows])


def fill_transfer(out: np.ndarray, table: np.ndarray, index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``out`` = H on the grid by linear interpolation in log f: row[i] + step[i] * weight (float32)."""
    # np.take: ~10x faster than fancy indexing for a small table; mode="clip" skips buffering ``out``
    np.take(table[0], index, out=out, mode="clip")
    step = np.take(table[1], index, mode="clip")
    step *= weight
    out += step
    return out


def band_limit(f_tab: np.ndarray, row: np.ndarray, n: int, pixel_mm: float) -> int:
    """Number of DCT-II frequencies k < K (of N = ``n``) to keep: beyond K every frequency lies above the
    last table frequency where |H| > TRANSFER_FLOOR * H(0)."""
    above = np.flatnonzero(np.abs(row) > TRANSFER_FLOOR * abs(float(row[0])))
    if above.size == 0:
        return 1
    j = int(above[-1]) + 1
    if j >= f_tab.size:
        return n
    return min(n, int(math.ceil(f_tab[j] * 2.0 * n * pixel_mm)) + 1)  # f = k / (2 N p)


def dct_lowpass(image: np.ndarray, block: tuple[int, int]) -> np.ndarray:
    """The top-left ``block`` of dctn(image, type 2, ortho): rows first (all of them), then the columns
    that are kept. Exact (the DCT is separable)."""
    k1, k2 = block
    if (k1, k2) == image.shape:
        return scipy.fft.dctn(image, type=2, norm="ortho", workers=WORKERS)
    part = scipy.fft.dct(image, type=2, norm="ortho", axis=1, workers=WORKERS)[:, :k2]
    return scipy.fft.dct(part, type=2, norm="ortho", axis=0, workers=WORKERS, overwrite_x=True)[:k1]


def idct_lowpass(spec: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """idctn (type 2, ortho) onto ``shape`` of a spectrum that is zero outside its top-left block ``spec``:
    columns first (only those that are nonzero), then every row. Exact."""
    k1, k2 = spec.shape
    if (k1, k2) == shape:
        return scipy.fft.idctn(spec, type=2, norm="ortho", workers=WORKERS, overwrite_x=True)
    cols = np.zeros((shape[0], k2), dtype=spec.dtype)
    cols[:k1] = spec
    cols = scipy.fft.idct(cols, type=2, norm="ortho", axis=0, workers=WORKERS, overwrite_x=True)
    full = np.zeros(shape, dtype=spec.dtype)
    full[:, :k2] = cols
    return scipy.fft.idct(full, type=2, norm="ortho", axis=1, workers=WORKERS, overwrite_x=True)


def blur(image: np.ndarray, transfer_dct: np.ndarray) -> np.ndarray:
    """Convolve ``image`` (H, W) with a radial PSF given by its transfer on the DCT-II grid (H, W).

    Symmetric convolution (Martucci 1994): idct2(dct2(x) * H(k / 2N)) is the circular convolution of the
    half-sample-symmetric extension of x with the PSF periodized over (2H, 2W): edges reflect, no wrap.
    Use :func:`dct_transfer` for ``transfer_dct``.
    """
    spec = scipy.fft.dctn(image, type=2, norm="ortho", workers=WORKERS)
    spec *= transfer_dct
    return scipy.fft.idctn(spec, type=2, norm="ortho", workers=WORKERS, overwrite_x=True)


def dct_transfer(model: PSFModel, theta: Any, shape: tuple[int, int], pixel_mm: float) -> np.ndarray:
    """Transfer H of ``model`` on the DCT-II grid f = (k_y / 2H, k_x / 2W) / pixel_mm, float32.

    Equal to ``transfer_grid(model, theta, (2H, 2W), pixel_mm)[:H, :W]`` (to 1e-6 on large grids, where H,
    radial and smooth, is interpolated linearly in log f from a geometric table of 8192 radial
    frequencies).

    Parameters
    ----------
    model : PSFModel
    theta : (k,) or (c, k) parameters
    shape : (H, W)
    pixel_mm : float

    Returns
    -------
    (H, W) or (c, H, W) float32
    """
    h, w = shape
    th = np.asarray(theta, dtype=float)
    if h * w <= DIRECT_TRANSFER_PX:
        fy, fx = dct_freqs(shape, pixel_mm)
        return model.transfer(np.hypot(fy[:, None], fx[None, :]), th).astype(np.float32)
    index, weight = dct_grid(shape, pixel_mm)
    tables = transfer_tables(model, th, table_freqs(shape, pixel_mm)[0])
    out = np.empty((tables.shape[0], h, w), dtype=np.float32)
    for c, table in enumerate(tables):
        fill_transfer(out[c], table, index, weight)
    return out if th.ndim > 1 else out[0]
