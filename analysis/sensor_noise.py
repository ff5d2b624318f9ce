"""Sensor noise of a density image: its per-pixel covariance from neighbouring-pixel differences, the
noise of the lag differences the skin plane is fitted to, and whether the separation corrects for it.

White noise N in the density turns the ICA basis (:mod:`labrig.analysis.ica`): it adds N to the chromatic
covariance that is whitened and 2N to the moments of the lag differences regressed for the skin plane; a
few percent of noise, common in skin images, turns the basis by tens of degrees. :func:`density_noise`
estimates N (white noise is the part of the lag-1 and lag-2 difference covariances that does not grow with
the lag). Images from an archive have their Bayer R and B resampled to the tile centre
(:func:`labrig.analysis.bayer.centre_binned`), which correlates the noise of neighbouring pixels: given
those filters, the estimate of N and the noise of the differences (:func:`difference_noise`) account for
it; taken for white, the correlated noise turns the basis by several degrees.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from labrig.analysis.ica import CHROMA_BASIS, Trimmer
from labrig.errors import InputError

__all__ = ["density_noise", "difference_noise", "NOISE_NEGLIGIBLE", "NOISE_UNRESOLVED", "noise_correction"]


def _filter_overlaps(filters: Any, lags: tuple[int, ...]) -> np.ndarray:
    """A[L, a, b]: the noise covariance of channels a and b at a lag of L pixels, per unit covariance of
    the white noise before the separable filters, averaged over differences along rows and along columns.

    Along one axis it is (sum_k f_a(k) f_b(k - L)) (sum_k g_a(k) g_b(k)), f the filters along the lag's
    axis and g along the other (at lag 0), averaged over the lag's two signs."""
    taps = [[{int(k0) + j: float(v) for j, v in enumerate(np.asarray(w, dtype=np.float64))}
             for k0, w in pair] for pair in filters]

    def corr(a: int, b: int, axis: int, lag: int) -> float:
        fa, fb = taps[a][axis], taps[b][axis]
        return sum(v * fb.get(k - lag, 0.0) for k, v in fa.items())

    out = np.zeros((len(lags), 3, 3))
    for i, lag in enumerate(lags):
        for a in range(3):
            for b in range(3):
                for axis in (0, 1):
                    along = 0.5 * (corr(a, b, axis, lag) + corr(a, b, axis, -lag))
                    out[i, a, b] += 0.5 * along * corr(a, b, 1 - axis, 0)
    return out


def density_noise(d: np.ndarray, mask: np.ndarray | None = None, *, max_pairs: int = 50_000,
                  filters: Any = None) -> np.ndarray:
    """Covariance (3x3) of the per-pixel noise of a density image, from differences of neighbouring pixels.

    For noise that is independent from pixel to pixel with covariance N, and a signal smooth over a pixel
    or two, the covariance of differences ``lag`` pixels apart (rows and columns) is C(L) = 2 N + S(L) with
    the signal's part S(L) = L^2 S(1) + O(L^4) (Taylor expansion), so N = (4 C(1) - C(2)) / 6
    (Richardson extrapolation to lag 0). Right for raw colour superpixels. Where the channels were
    resampled by known linear filters (:func:`labrig.analysis.bayer.centre_binned`, whose
    :func:`~labrig.analysis.bayer.centring_filters` ``filters`` names), the noise is correlated between
    neighbours: C(L) = 2 N_w o (A(0) - A(L)) + S(L) for the white noise N_w before the filters and their
    overlaps A (:func:`_filter_overlaps`), so N_w = (4 C(1) - C(2)) / (2 (3 A(0) - 4 A(1) + A(2))) and the
    image's noise is N_w o A(0) (o: elementwise). For other interpolated (demosaiced) images the white
    formula underestimates. Returned symmetric and positive semi-definite.

    Parameters
    ----------
    d : float array, shape (H, W, 3)
        Density image (non-finite pixels are left out).
    mask : bool array, shape (H, W), optional
        Pixels to use (both pixels of a difference must be in it).
    max_pairs : int
        About this many pixel pairs per lag and direction, from evenly strided rows (the estimate's
        relative error is about sqrt(2 / max_pairs)).
    filters : sequence of 3 ((k0, weights) along rows, (k0, weights) along columns), optional
        Per channel, the separable filter applied after the noise arose (output(i) = sum_j w[j]
        input(i + k0 + j) along each axis), as :func:`labrig.analysis.bayer.centring_filters` gives;
        None: white noise.
    """
    x = np.asarray(d)
    if x.ndim != 3 or x.shape[2] != 3 or min(x.shape[:2]) < 3:
        raise InputError(f"expected an (H, W, 3) density image of at least 3 x 3 pixels, got {x.shape}", name="d")
    h, w = x.shape[:2]
    # rows r, r + 1, r + 2 for evenly strided r: about max_pairs differences per lag and direction
    rows = np.arange(0, h - 2, max(1, int(h * w // max_pairs)))
    m = None if mask is None else np.asarray(mask, dtype=bool)
    if m is not None and m.shape != (h, w):
        raise InputError(f"shape {m.shape} differs from the image's {(h, w)}", name="mask")
    planes = {k: x[rows + k].astype(np.float64) for k in (0, 1, 2)}  # the sampled rows only
    oks = {k: np.isfinite(v).all(axis=-1) & (True if m is None else m[rows + k]) for k, v in planes.items()}
    cov = []
    for lag in (1, 2):
        a, b, oa, ob = planes[0], planes[lag], oks[0], oks[lag]
        parts = [(b - a)[oa & ob], (a[:, lag:] - a[:, :-lag])[oa[:, lag:] & oa[:, :-lag]]]
        diffs = np.concatenate(parts)
        if diffs.shape[0] < 100:
            raise InputError("fewer than 100 pairs of neighbouring valid pixels; cannot estimate the noise",
                             name="mask")
        cov.append(diffs.T @ diffs / diffs.shape[0])
    if filters is None:
        n = (4.0 * cov[0] - cov[1]) / 6.0
    else:
        if len(filters) != 3:
            raise InputError(f"filters must hold one (row filter, column filter) pair per channel, got "
                             f"{len(filters)}", name="filters")
        a = _filter_overlaps(filters, (0, 1, 2))
        n = (4.0 * cov[0] - cov[1]) / (2.0 * (3.0 * a[0] - 4.0 * a[1] + a[2])) * a[0]
    n = 0.5 * (n + n.T)
    lam, v = np.linalg.eigh(n)
    return (v * np.clip(lam, 0.0, None)) @ v.T


def difference_noise(noise_cov: np.ndarray, lag: int, filters: Any = None) -> np.ndarray:
    """Noise covariance of density differences ``lag`` pixels apart (along rows and columns, pooled),
    for per-pixel noise ``noise_cov``: 2 N for white noise, 2 N o (A(0) - A(L)) / A(0) for noise resampled
    by ``filters`` (:func:`density_noise`, whose estimate N already includes the A(0))."""
    n = np.asarray(noise_cov, dtype=np.float64)
    if filters is None:
        return 2.0 * n
    a = _filter_overlaps(filters, (0, int(lag)))
    return 2.0 * n * (a[0] - a[1]) / a[0]


#: ``separate(noise="auto")`` corrects for the estimated noise when its share of the skin's colour variance,
#: along the colour-plane direction where that share is largest, lies between these two: below, it is
#: negligible; above, the "noise" is mostly texture that changes from pixel to pixel, which the estimate
#: (:func:`density_noise`) cannot tell from noise.
NOISE_NEGLIGIBLE = 0.01
NOISE_UNRESOLVED = 0.5


def noise_correction(noise: Any, x: np.ndarray, valid: np.ndarray, skin: np.ndarray,
               trim: Trimmer, filters: Any = None) -> tuple[np.ndarray | None, float]:
    """What ``separate(noise=...)`` corrects for: (noise covariance or None, the largest share of noise in
    the skin's colour variance). ``skin``: densities of the whole skin, ``trim`` its outlier model."""
    if noise is None:
        return None, float("nan")
    if isinstance(noise, str):
        if noise != "auto":
            raise InputError(f"unknown noise {noise!r}; use 'auto', a 3x3 covariance or None", name="noise")
        try:
            cov = density_noise(x, valid, filters=filters)
        except InputError:
            return None, float("nan")  # too few neighbouring pixels: the region search says what is wrong
    else:
        cov = np.asarray(noise, dtype=np.float64)
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
            raise InputError(f"must be a finite 3x3 covariance, got shape {cov.shape}", name="noise")
    xs, _, _ = trim(skin, None)
    # the largest share of noise in the colour variance along any direction of the colour plane: the
    # largest generalized eigenvalue of (noise, colour covariance)
    cy = np.cov(xs @ CHROMA_BASIS, rowvar=False)
    try:
        li = np.linalg.cholesky(np.linalg.inv(cy))
        frac = float(np.linalg.eigvalsh(li.T @ (CHROMA_BASIS.T @ cov @ CHROMA_BASIS) @ li).max())
    except np.linalg.LinAlgError:
        return None, float("nan")  # degenerate colour data: estimate_basis says why
    if isinstance(noise, str) and not NOISE_NEGLIGIBLE < frac < NOISE_UNRESOLVED:
        return None, frac
    return cov, frac
