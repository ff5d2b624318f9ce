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
For linear data the same operator gives the noise in linear units, and ``sigma_d = sigma_x / x``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["QUANTIZATION_SIGMA", "estimate_code_sigma", "srgb8_density_noise", "linear_density_noise"]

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
