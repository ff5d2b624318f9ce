"""Bayer colour-filter-array helpers: channel maps, per-channel samples, 2x2 binning and re-mosaicking.

A Bayer pattern string names the colours of the 2x2 tile in raster order (top-left, top-right,
bottom-left, bottom-right), as LibRaw's ``color_desc`` / ``raw_pattern`` do: "RGGB", "BGGR", "GRBG",
"GBRG". Channel indices follow the RGB colour order of the suite: 0 = R, 1 = G, 2 = B.

Nothing here demosaics: per-channel samples are strided views of the mosaic, and binning averages the
samples of one 2x2 tile, so that radiometric analysis (PSF profiles) sees only measured values. The one
interpolation is :func:`centre_binned`, for image analysis that compares channels pixel by pixel
(densities, pigment separation): it moves a binned image's R and B by a quarter superpixel to the tile
centre, where the mean of the two greens already is, so that a gradient does not read as a colour.

References
----------
.. [1] B. E. Bayer, "Color imaging array", US Patent 3,971,065 (1976).
.. [2] LibRaw / rawpy documentation, ``raw_pattern``, ``raw_colors`` and ``color_desc`` attributes,
       https://letmaik.github.io/rawpy/api/rawpy.RawPy.html
.. [3] T. I. Laakso, V. Valimaki, M. Karjalainen, U. K. Laine, "Splitting the unit delay", IEEE Signal
       Processing Magazine 13(1):30 (1996) (the Lagrange interpolator of :func:`centre_binned`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.ndimage import correlate1d

from labrig.errors import InputError

#: The four Bayer tiles labrig understands.
PATTERNS: tuple[str, ...] = ("RGGB", "BGGR", "GRBG", "GBRG")

_LETTER_TO_INDEX = {"R": 0, "G": 1, "B": 2}


class BayerPlanes(NamedTuple):
    """The four sample planes of a Bayer mosaic, each an (H/2, W/2) strided view (no copy).

    ``g1`` is the green on the same row as red, ``g2`` the green on the same row as blue.
    """

    r: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    b: np.ndarray


def check_pattern(pattern: str) -> str:
    """Return ``pattern`` upper-cased if it is one of :data:`PATTERNS`, else raise :class:`InputError`."""
    if not isinstance(pattern, str) or pattern.upper() not in PATTERNS:
        raise InputError(f"unknown Bayer pattern {pattern!r}; use one of {', '.join(PATTERNS)}",
                         name="pattern")
    return pattern.upper()


def tile(pattern: str) -> np.ndarray:
    """The 2x2 tile of channel indices (0 = R, 1 = G, 2 = B) of ``pattern``.

    Examples
    --------
    >>> tile("RGGB").tolist()
    [[0, 1], [1, 2]]
    """
    p = check_pattern(pattern)
    return np.array([_LETTER_TO_INDEX[c] for c in p], dtype=np.int8).reshape(2, 2)


def _offsets(pattern: str) -> dict[str, tuple[int, int]]:
    """(row, column) offset in the 2x2 tile of R, G1 (on red's row), G2 (on blue's row) and B."""
    p = check_pattern(pattern)
    pos = {0: (0, 0), 1: (0, 1), 2: (1, 0), 3: (1, 1)}
    r = pos[p.index("R")]
    b = pos[p.index("B")]
    greens = [pos[i] for i, c in enumerate(p) if c == "G"]
    g1 = next(g for g in greens if g[0] == r[0])
    g2 = next(g for g in greens if g[0] == b[0])
    return {"r": r, "g1": g1, "g2": g2, "b": b}


def shift_pattern(pattern: str, row0: int, col0: int) -> str:
    """The pattern of a crop of a mosaic that starts at (``row0``, ``col0``) of a ``pattern`` mosaic.

    An odd row offset swaps the tile's rows, an odd column offset its columns.

    Examples
    --------
    >>> shift_pattern("RGGB", 1, 0), shift_pattern("RGGB", 0, 1), shift_pattern("RGGB", 1, 1)
    ('GBRG', 'GRBG', 'BGGR')
    """
    t = np.array(list(check_pattern(pattern))).reshape(2, 2)
    t = np.roll(t, (-int(row0), -int(col0)), axis=(0, 1))
    return "".join(t.ravel().tolist())


def _check_mosaic(mosaic: np.ndarray, *, even: bool) -> np.ndarray:
    a = np.asarray(mosaic)
    if a.ndim != 2 or a.size == 0:
        raise InputError(f"expected a 2-D (H, W) Bayer mosaic, got shape {a.shape}; pass the raw frame "
                         "before any demosaicing", name="mosaic")
    if even and (a.shape[0] % 2 or a.shape[1] % 2):
        raise InputError(f"mosaic shape {a.shape} is not even in both axes; crop it to an even size "
                         "(and adjust the pattern with shift_pattern if the crop starts at an odd offset)",
                         name="mosaic")
    return a


def channel_map(pattern: str, shape: tuple[int, int]) -> np.ndarray:
    """Per-pixel channel index (0 = R, 1 = G, 2 = B) of an (H, W) mosaic with ``pattern``.

    Parameters
    ----------
    pattern : str
        Bayer tile, one of :data:`PATTERNS`.
    shape : (int, int)
        (H, W) of the mosaic; odd sizes are allowed (the tile is cut at the edge).

    Returns
    -------
    numpy.ndarray of int8, shape (H, W)
    """
    h, w = (int(s) for s in shape)
    if h <= 0 or w <= 0:
        raise InputError(f"shape {shape} must be positive", name="shape")
    t = tile(pattern)
    return np.tile(t, ((h + 1) // 2, (w + 1) // 2))[:h, :w]


def split(mosaic: np.ndarray, pattern: str) -> BayerPlanes:
    """The per-channel samples of a mosaic as strided views (no copy, no interpolation).

    Parameters
    ----------
    mosaic : array, shape (H, W)
        Raw Bayer frame (any dtype); H and W even.
    pattern : str
        Bayer tile, one of :data:`PATTERNS`.

    Returns
    -------
    BayerPlanes
        ``r, g1, g2, b``, each of shape (H/2, W/2), views into ``mosaic``.
    """
    a = _check_mosaic(mosaic, even=True)
    off = _offsets(pattern)
    return BayerPlanes(*(a[r::2, c::2] for r, c in (off["r"], off["g1"], off["g2"], off["b"])))


def bin2x2(mosaic: np.ndarray, pattern: str, *, dtype: type = np.float64) -> np.ndarray:
    """Bin each 2x2 tile to one RGB pixel: R, mean of the two greens, B.

    Parameters
    ----------
    mosaic : array, shape (H, W)
        Linear Bayer data (after black-level subtraction); H and W even.
    pattern : str
        Bayer tile, one of :data:`PATTERNS`.
    dtype : numpy float type
        Output type.

    Returns
    -------
    numpy.ndarray, shape (H/2, W/2, 3)
        RGB image at half resolution; pixel (i, j) covers mosaic rows 2i..2i+1, columns 2j..2j+1.
    """
    p = split(mosaic, pattern)
    out: np.ndarray = np.empty(p.r.shape + (3,), dtype=dtype)
    out[..., 0] = p.r
    np.add(p.g1, p.g2, out=out[..., 1], dtype=dtype)
    out[..., 1] *= 0.5
    out[..., 2] = p.b
    return out


def bin_mask(valid: np.ndarray, pattern: str) -> np.ndarray:
    """Per-channel validity of :func:`bin2x2` output from a per-pixel mosaic mask.

    A binned R (B) value is valid where its one sample is; binned G where both greens are.

    Returns
    -------
    numpy.ndarray of bool, shape (H/2, W/2, 3)
    """
    p = split(np.asarray(valid, dtype=bool), pattern)
    return np.stack([p.r, p.g1 & p.g2, p.b], axis=-1)


#: A 1-D filter (k0, w): output(i) = sum_j w[j] input(i + k0 + j).
Filter1D = tuple[int, np.ndarray]

#: Taps per side of the interpolation kernel of :func:`centre_binned` (2 x 4 = 8 taps per axis).
INTERP_HALF_TAPS = 4


def _delay_taps(delta: float) -> Filter1D:
    """(first offset k0, weights w) with sum_j w[j] x[i + k0 + j] ~ x(i + delta), |delta| < 1.

    Lagrange fractional-delay weights (Laakso et al. 1996, eq. 42): w_j = prod_{m != j} (delta - k_m) /
    (k_j - k_m) on the 2 ``INTERP_HALF_TAPS`` integers k around delta. The filter is maximally flat at zero
    frequency: exact for polynomials up to degree 7, so constants, gradients and curvature move by exactly
    ``delta``."""
    k0 = int(np.floor(delta)) - INTERP_HALF_TAPS + 1
    k = np.arange(k0, k0 + 2 * INTERP_HALF_TAPS, dtype=np.float64)
    w = np.array([np.prod([(delta - km) / (kj - km) for km in k if km != kj]) for kj in k])
    return k0, w


def _shift_axis(x: np.ndarray, taps: Filter1D, axis: int) -> np.ndarray:
    """``taps`` (k0, w) along ``axis``: out[i] = sum_j w[j] x[i + k0 + j], symmetric extension at the edges."""
    k0, w = taps
    # correlate1d: out[i] = sum_j w[j] x[i + j - len(w) // 2 - origin]; "reflect" is the symmetric extension
    return correlate1d(np.asarray(x, dtype=np.float64), w, axis=axis, mode="reflect", origin=-k0 - len(w) // 2)


def _spread_axis(bad: np.ndarray, taps: Filter1D, axis: int) -> np.ndarray:
    """Where ``taps`` (as in :func:`_shift_axis`) reach a True of ``bad`` (the outputs it would spoil)."""
    k0, w = taps
    n = bad.shape[axis]
    out = np.zeros_like(bad)
    for k in range(k0, k0 + len(w)):
        if abs(k) >= n:  # no i has i + k inside the frame (the symmetric extension only reads samples
            continue     # that nearer taps reach)
        src = [slice(None)] * bad.ndim
        dst = [slice(None)] * bad.ndim
        # out[i] |= bad[i + k] for the i where i + k is inside the frame
        src[axis] = slice(max(k, 0), n + min(k, 0))
        dst[axis] = slice(max(-k, 0), n - max(k, 0))
        out[tuple(dst)] |= bad[tuple(src)]
    return out


def centre_binned(rgb_half: np.ndarray, pattern: str, valid: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """Move R and B of a :func:`bin2x2` image to the centre of each tile, where its green already is.

    In a binned tile the R sample sits half a sensor pixel (a quarter superpixel) off the tile centre in
    each axis and B the opposite way, while the mean of the two (diagonal) greens is centred. Comparing
    channels pixel by pixel then turns every intensity gradient into a false colour of size
    (gradient x half a sensor pixel): on shaded skin it dominates the hemoglobin signal of a density
    image. Here R and B are resampled at the tile centre, separably, by Lagrange interpolation (8 taps
    per axis, :func:`_delay_taps`); the green is returned unchanged.

    Parameters
    ----------
    rgb_half : float array, shape (h, w, 3)
        Output of :func:`bin2x2` for ``pattern``.
    pattern : str
        Bayer tile the image was binned from.
    valid : bool array, shape (h, w, 3), optional
        Per-channel validity (:func:`bin_mask`). Every output whose taps reach an invalid sample is
        marked invalid (so the mask of R and B grows by 3-4 superpixels around saturated areas), and no
        valid output depends on one. Invalid samples keep their value in the interpolation (a clipped
        value is a fair guess for what users of the unmasked image see), except non-finite ones, taken
        as 0.

    Returns
    -------
    (centred, valid_out) : float array (h, w, 3), and the bool array (h, w, 3) or None when ``valid`` is
    None.

    Notes
    -----
    The symmetric extension at the frame edges makes the outermost 3-4 rows and columns of R and B an
    approximation (exact for a constant). Inside, polynomials up to degree 7 move exactly; a sinusoid keeps
    its amplitude within 0.04 % at 0.3 and 1.5 % at 0.5 of the superpixel Nyquist frequency (it is damped
    above: 22 % at 0.8), and its phase is exact to the same order.
    """
    a = np.asarray(rgb_half)
    if a.ndim != 3 or a.shape[2] != 3 or a.size == 0:
        raise InputError(f"expected an (h, w, 3) binned image, got shape {a.shape}", name="rgb_half")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    filters = centring_filters(pattern)
    out = a.copy()
    vout = None
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != a.shape:
            raise InputError(f"valid has shape {v.shape}; it must match the image's {a.shape}", name="valid")
        vout = v.copy()
    for c in (0, 2):  # green's filters are the identity
        rows, cols = filters[c]
        plane = np.ascontiguousarray(a[..., c], dtype=np.float64)
        bad = None
        if vout is not None and not vout[..., c].all():
            bad = ~vout[..., c]
            plane = np.where(bad & ~np.isfinite(plane), 0.0, plane)
        out[..., c] = _shift_axis(_shift_axis(plane, rows, 0), cols, 1)
        if bad is not None and vout is not None:
            vout[..., c] = ~_spread_axis(_spread_axis(bad, rows, 0), cols, 1)
    return out, vout


def centring_filters(pattern: str) -> tuple[tuple[Filter1D, Filter1D], ...]:
    """The 1-D filters :func:`centre_binned` applies, per channel (R, G, B): (along rows, along columns).

    Each is a :data:`Filter1D` (k0, w) shifting by the tile centre minus the sample's position, in
    superpixels: (0.5 - offset) / 2. Green is the identity (0, [1]). They also say how the centring correlates the noise of neighbouring pixels (for
    :func:`labrig.analysis.separation.density_noise`)."""
    off = _offsets(pattern)
    ident: Filter1D = (0, np.ones(1))
    out: list[tuple[Filter1D, Filter1D]] = []
    for key in ("r", None, "b"):
        if key is None:
            out.append((ident, ident))
            continue
        dy, dx = ((0.5 - o) / 2.0 for o in off[key])  # tile centre minus the sample
        out.append((_delay_taps(dy), _delay_taps(dx)))
    return tuple(out)


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Sample a full-resolution RGB image through a Bayer filter (the inverse of demosaicing).

    Parameters
    ----------
    rgb : array, shape (H, W, 3)
        Image at sensor resolution.
    pattern : str
        Bayer tile, one of :data:`PATTERNS`.

    Returns
    -------
    numpy.ndarray, shape (H, W), dtype of ``rgb``
        Each pixel keeps only the channel its filter passes.
    """
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.size == 0:
        raise InputError(f"expected an (H, W, 3) RGB image, got shape {a.shape}", name="rgb")
    cmap = channel_map(pattern, a.shape[:2])
    return np.take_along_axis(a, cmap[..., None].astype(np.intp), axis=2)[..., 0]


def expand(rgb_half: np.ndarray, pattern: str) -> np.ndarray:
    """Mosaic of a half-resolution RGB image: each pixel becomes one 2x2 tile (R, G, G, B).

    The exact inverse of :func:`bin2x2`: ``bin2x2(expand(x, p), p) == x``.

    Parameters
    ----------
    rgb_half : array, shape (h, w, 3)
    pattern : str

    Returns
    -------
    numpy.ndarray, shape (2h, 2w)
    """
    a = np.asarray(rgb_half)
    if a.ndim != 3 or a.shape[2] != 3 or a.size == 0:
        raise InputError(f"expected an (h, w, 3) RGB image, got shape {a.shape}", name="rgb_half")
    return mosaic(np.repeat(np.repeat(a, 2, axis=0), 2, axis=1), pattern)
