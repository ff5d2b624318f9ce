"""Smooth fill of a map into the area where it has no data: weighted push-pull.

The translucency change filters component maps with kernels that reach beyond the skin. Outside the skin
the maps hold the densities of hair, cloth or backdrop, which the filter would pull into the skin (and push
skin colour out). Filling the maps there with a smooth continuation of the skin's own values first keeps
each side's colour on its side; the result is then blended back with the skin weight, so the filled values
never reach the output where the weight is 0.

Push-pull (Gortler, Grzeszczuk, Szeliski and Cohen, "The Lumigraph", SIGGRAPH 1996, sec. 3.4): *pull*
builds a pyramid of weighted means (weights clamped at 1 per pixel, so well-supported pixels are not
outvoted by many weak ones), *push* fills each level's missing part from the next coarser level,
``x_fine = w x_fine + (1 - w) up(x_coarse)``. It costs a few passes over the image (a geometric series) and
has no kernel with negative lobes, so nothing can divide by zero, unlike a normalized convolution
(Knutsson and Westin 1993) taken through a sharpening filter. Neither it nor the blend models light that
really crosses the skin's edge (e.g. skin lit through by a lamp behind the ear).
"""

from __future__ import annotations

import numpy as np

from labrig.errors import InputError

__all__ = ["push_pull_fill"]


def _down(a: np.ndarray) -> np.ndarray:
    """2x2 box sum over the last two axes (odd sizes padded by edge replication of zero weight)."""
    h, w = a.shape[-2:]
    if h % 2 or w % 2:
        pad = [(0, 0)] * (a.ndim - 2) + [(0, h % 2), (0, w % 2)]
        a = np.pad(a, pad)  # zeros: padded pixels carry no weight and no data
    return a[..., 0::2, 0::2] + a[..., 1::2, 0::2] + a[..., 0::2, 1::2] + a[..., 1::2, 1::2]


def _up(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear upsampling by 2 (pixel centres at half-integers) over the last two axes, cropped to shape."""
    # Each fine pixel lies a quarter of a coarse pixel from its parent: weights 3/4 and 1/4 per axis.
    def axis_up(x: np.ndarray, ax: int) -> np.ndarray:
        n = x.shape[ax]
        lo = np.take(x, np.r_[0, np.arange(n - 1)], axis=ax)
        hi = np.take(x, np.r_[np.arange(1, n), n - 1], axis=ax)
        even = 0.75 * x + 0.25 * lo
        odd = 0.75 * x + 0.25 * hi
        out = np.stack([even, odd], axis=ax + 1)
        new_shape = list(x.shape)
        new_shape[ax] = 2 * n
        return out.reshape(new_shape)

    b = axis_up(axis_up(a, a.ndim - 2), a.ndim - 1)
    return b[..., : shape[0], : shape[1]]


def _relax(xc: np.ndarray, data: np.ndarray, free: np.ndarray, sweeps: int) -> np.ndarray:
    """Jacobi sweeps of ``x = data + free * (mean of the 4 neighbours)`` (edges replicated), in place."""
    nb = np.empty_like(xc)
    for _ in range(sweeps):
        nb[:, 1:-1, :] = xc[:, :-2, :] + xc[:, 2:, :]
        nb[:, :1, :] = xc[:, :1, :] + xc[:, 1:2, :]
        nb[:, -1:, :] = xc[:, -2:-1, :] + xc[:, -1:, :]
        nb[:, :, 1:-1] += xc[:, :, :-2] + xc[:, :, 2:]
        nb[:, :, :1] += xc[:, :, :1] + xc[:, :, 1:2]
        nb[:, :, -1:] += xc[:, :, -2:-1] + xc[:, :, -1:]
        nb *= 0.25 * free
        np.add(data, nb, out=xc)
    return xc


def push_pull_fill(maps: np.ndarray, weight: np.ndarray, *, min_size: int = 1, sweeps: int = 4) -> np.ndarray:
    """Fill ``maps`` where ``weight`` is small with a smooth continuation of where it is large.

    Parameters
    ----------
    maps : ndarray, shape (H, W) or (C, H, W)
        Values; only those with weight > 0 are used (NaN/Inf where weight is 0 are allowed).
    weight : ndarray, shape (H, W)
        Confidence in [0, 1]; 1 keeps the value, 0 replaces it, in between blends.
    min_size : int
        Stop pulling when a level is this small on both axes (1: down to one pixel, so every gap is filled).
    sweeps : int
        Jacobi sweeps of the discrete Laplace equation over the filled pixels at every level of the push
        (push-pull is then the coarse-to-fine half of a multigrid for the harmonic fill; the sweeps remove
        push-pull's seams, so the fill leaves the data with the data's own value instead of a step).

    Returns
    -------
    ndarray, same shape as ``maps``, float64
        Equal to ``maps`` where weight is 1.
    """
    x = np.asarray(maps, dtype=np.float64)
    w = np.asarray(weight, dtype=np.float64)
    out_dtype = x.dtype
    squeeze = x.ndim == 2
    if squeeze:
        x = x[None]
    if x.ndim != 3 or w.shape != x.shape[1:]:
        raise InputError(f"maps {np.shape(maps)} and weight {w.shape} must be (H, W) or (C, H, W) with the "
                         "same (H, W)", name="weight")
    if not np.all(np.isfinite(w)) or w.min(initial=0.0) < 0 or w.max(initial=0.0) > 1:
        raise InputError("weights must be finite and within [0, 1]", name="weight")
    if not np.any(w > 0):
        raise InputError("the weight is 0 everywhere: there is nothing to fill from", name="weight")
    if np.all(w == 1.0):
        return (x[0] if squeeze else x).copy()
    original = x
    # The pyramid in float32 (half the memory traffic; the fill is a smooth guess, 1e-7 relative is plenty);
    # the data themselves are put back exactly at the end.
    w = w.astype(np.float32)
    x = np.where(w[None] > 0, x, 0.0).astype(np.float32)
    # Pull: weighted means, weights clamped at 1 (Gortler et al. 1996, sec. 3.4).
    levels = [(x, w)]
    while max(levels[-1][1].shape) > min_size:
        xs, ws = levels[-1]
        wsum = _down(ws)
        xsum = _down(xs * ws[None])
        with np.errstate(invalid="ignore", divide="ignore"):
            xc = np.where(wsum[None] > 0, xsum / np.where(wsum > 0, wsum, 1.0)[None], 0.0)
        levels.append((xc, np.minimum(wsum, 1.0)))
    # Push: fill each finer level from the coarser one, then relax the Laplace equation there.
    xc = levels[-1][0]
    for xs, ws in reversed(levels[:-1]):
        data = ws[None] * xs
        free = np.broadcast_to((1.0 - ws)[None], xs.shape)
        xc = data + free * _up(xc, ws.shape)
        if sweeps and min(ws.shape) >= 2:
            xc = _relax(xc, data, free, sweeps)
    out = np.where(w[None] == 1.0, original, xc).astype(out_dtype, copy=False)
    return out[0] if squeeze else out
