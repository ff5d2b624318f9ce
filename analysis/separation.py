"""Pigment separation: melanin, hemoglobin and shading maps from optical density (:func:`separate`).

Forward model (Tsumura et al., JOSA A 16:2169, 1999; ACM Trans. Graph. 22:770, 2003): per pixel, the density
``d`` (RGB, nepers, from :func:`labrig.analysis.density.density`) is

    d = c_M b_M + c_H b_H + c_S (1, 1, 1) + e = B c + e,      B = [b_M  b_H  1]               (1)

with unit pigment vectors ``b_M`` (melanin), ``b_H`` (hemoglobin), the shading ``c_S`` (equal in every
channel) and a constant bias ``e``. Given ``B``, ``c = B^-1 (d - e)``.

:func:`separate` estimates ``B`` and applies it. Its parts, each in its own module and re-exported here:
the deterministic 2-D ICA on one set of skin densities (:mod:`labrig.analysis.ica`), the sensor noise it
corrects for (:mod:`labrig.analysis.sensor_noise`), the region search and the quality score
(:mod:`labrig.analysis.region_search`), and labrig's JND units of the maps (:mod:`labrig.analysis.jnd`).
How it is tuned is a :class:`SeparationOptions`.

Skin under a blurring dermis (labrig's addition). Hemoglobin lies in the dermis, so the light it absorbs has
spread by the channel's PSF before it leaves: its texture at spatial frequency f changes the density along
H_c(f) b_H,c (H_c the PSF transfer of channel c), not along b_H, and (1) holds only for uniform changes. The
hemoglobin vector found is then a blur-weighted mean of those directions, turned away from the absorption
vector b_H; melanin (epidermis, unblurred) is not turned. A separation that models the blur cannot be told
the answer by the image either: per spatial frequency the three channels hold three unknowns (C_M, C_H,
C_S), so every b_H explains the image exactly, and only the independence of the maps can choose. ``score``
does not include the blur's turn. ``bench/separation_blur.py`` measures it (figures: docs/separation.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN, DEFAULT_MELANIN
from labrig.analysis.ica import (
    CHROMA_BASIS,
    CONTRASTS,
    PLANES,
    ROBUST_K1,
    ROBUST_K2,
    BasisEstimate,
    Trimmer,
    angle_deg,
    estimate_basis,
    grey_on_chroma,
    robust_contrast,
    unit_positive,
)
from labrig.analysis.jnd import DEFAULT_SKIN_RGB, DENSITY_PER_JND, jnd_density, srgb_to_lab
from labrig.analysis.region_search import (
    Estimator,
    Region,
    SampleImage,
    as_region,
    candidate_regions,
    score_basis,
    search_regions,
)
from labrig.analysis.sensor_noise import (
    NOISE_NEGLIGIBLE,
    NOISE_UNRESOLVED,
    density_noise,
    difference_noise,
    noise_correction,
)
from labrig.errors import InputError

__all__ = [
    "Region",
    "SeparationResult",
    "SeparationOptions",
    "BasisEstimate",
    "PLANES",
    "CONTRASTS",
    "estimate_basis",
    "density_noise",
    "difference_noise",
    "NOISE_NEGLIGIBLE",
    "NOISE_UNRESOLVED",
    "NONNEGATIVE_TOL",
    "is_physical",
    "basis_matrix",
    "apply_basis",
    "recombine",
    "separate",
    "DEFAULT_MELANIN",
    "DEFAULT_HEMOGLOBIN",
    "DEFAULT_SKIN_RGB",
    "DENSITY_PER_JND",
    "jnd_density",
]

# The names the separation tests and bench use for parts that now live in the modules above.
_E = CHROMA_BASIS
_K1, _K2 = ROBUST_K1, ROBUST_K2
_contrast_robust = robust_contrast
_grey_on_chroma = grey_on_chroma
_unit_positive = unit_positive
_angle_deg = angle_deg
_lab = srgb_to_lab

_ONE = np.ones(3)


# ----------------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class SeparationResult:
    """Output of :func:`separate`.

    Attributes
    ----------
    components : float array, shape (H, W, 3)
        ``c = B^-1 (d - e)``: melanin, hemoglobin, shading (density units, nepers); 0 where not ``valid``.
    valid : bool array, shape (H, W)
        Pixels that had a usable density.
    B : float64 array, shape (3, 3)
        Columns ``b_M``, ``b_H``, (1, 1, 1); the pigment columns are unit vectors.
    region : Region or None
        The analysis region the basis was estimated on (None for a user basis).
    score : float or None
        the quality score of :mod:`labrig.analysis.region_search` (degrees, smaller is better); None for a user basis.
    diagnostics : dict
        ``bootstrap_deg``, ``plane_tilt_deg``, ``dependence``, ``contrast``, ``uniqueness``,
        ``identification_margin``, ``n_samples``, ``candidates`` (region, score) pairs, ``plane``,
        ``physical`` (both pigment vectors non-negative within ``NONNEGATIVE_TOL``: an absorber's density
        cannot fall when it increases; False flags an estimate to distrust whatever its score).
    """

    components: np.ndarray
    valid: np.ndarray
    B: np.ndarray
    region: Region | None
    score: float | None
    diagnostics: dict[str, Any] = field(default_factory=dict)

    @property
    def melanin(self) -> np.ndarray:
        """Melanin map c_M, shape (H, W)."""
        return self.components[..., 0]

    @property
    def hemoglobin(self) -> np.ndarray:
        """Hemoglobin map c_H, shape (H, W)."""
        return self.components[..., 1]

    @property
    def shading(self) -> np.ndarray:
        """Shading map c_S (density units; the linear shading is exp(-c_S)), shape (H, W)."""
        return self.components[..., 2]

@dataclass(frozen=True)
class SeparationOptions:
    """How :func:`separate` estimates the basis: every setting that is not the data itself.

    Attributes
    ----------
    plane : {"gradient", "regression", "pca"}
        Skin-plane method (:func:`~labrig.analysis.ica.estimate_basis`). "pca" is the paper's and needs a shadow-free region;
        "gradient" (default) tolerates smooth shading inside the region.
    contrast : {"robust", "cumulant"}
        ICA contrast of the final estimate (the region search always ranks with the fast cumulant one).
    lag : int
        Pixel distance of the differences used by ``plane="gradient"``.
    tiles : tuple of int
        Grid sizes of the region search (1 = the whole bounding box).
    min_region_pixels : int
        Candidate regions with fewer valid pixels are skipped.
    max_samples, search_samples : int
        Pixels drawn from the chosen region for the final estimate, and from each candidate while
        searching.
    n_bootstrap : int
        Bootstrap resamples for the score.
    bootstrap_blocks : int
        The score's bootstrap resamples the region as ``bootstrap_blocks`` x ``bootstrap_blocks`` blocks
        (within strata of 3 x 3 blocks), which keeps texture that is correlated between neighbouring pixels
        together (smooth hemoglobin); 0 resamples single pixels, which reads the imprecision of such skin
        several times too low (``bench/separation_blur.py``).
    score_tolerance : float
        The search keeps the largest candidate whose score is at most this factor times the best one.
    homogeneity : float
        The bounding box is taken without scoring the tiles when its split-half disagreement (and plane
        tilt) is at most this factor times its bootstrap spread: the skin is then homogeneous, and no
        part of it beats all of it. 0 always scores every tile.
    trim_sigma : float or None
        Outlier rejection radius of the basis estimate (:func:`~labrig.analysis.ica.estimate_basis`); None keeps all samples.
        The maps are computed for every valid pixel either way.
    noise : "auto", (3, 3) array or None
        Covariance of the per-pixel density noise, for an estimate made for the noise-free densities (see
        :func:`~labrig.analysis.ica.estimate_basis`, ``noise_cov``). "auto" (default) estimates it from the image
        (:func:`~labrig.analysis.sensor_noise.density_noise`) and uses it where it matters and can be told from texture: when its share
        of the skin's colour variance (along the direction where it is largest) is between
        :data:`~labrig.analysis.sensor_noise.NOISE_NEGLIGIBLE` and
        :data:`~labrig.analysis.sensor_noise.NOISE_UNRESOLVED` (otherwise the noise-free estimate, with ``contrast``,
        is made; the share is ``diagnostics["noise_fraction"]``). None: no correction.
    noise_filters : sequence of 3 (row filter, column filter), optional
        How the image's channels were resampled after the noise arose, for the "auto" estimate
        (:func:`~labrig.analysis.sensor_noise.density_noise` ``filters``); :attr:`labrig.pipeline.PairImages.noise_filters` gives them for
        images from an archive. None: the noise is white.
    dtype : float type
        Type of the output maps (float32 by default; see :func:`apply_basis`).
    """

    plane: str = "gradient"
    contrast: str = "robust"
    lag: int = 2
    tiles: tuple[int, ...] = (1, 2, 3)
    min_region_pixels: int = 2000
    max_samples: int = 50000
    search_samples: int = 6000
    n_bootstrap: int = 4
    bootstrap_blocks: int = 12
    score_tolerance: float = 1.5
    homogeneity: float = 3.0
    trim_sigma: float | None = 6.0
    noise: Any = "auto"
    noise_filters: Any = None
    dtype: type = np.float32


# ------------------------------------------------------------------------------------------------ helpers
#: Most negative component a unit pigment vector may have and still count as physical (about a degree of
#: rotation past non-negativity, the precision the separation aims at).
NONNEGATIVE_TOL = 0.02


def is_physical(*vectors: np.ndarray) -> bool:
    """Whether every pigment density vector is non-negative (within :data:`NONNEGATIVE_TOL` once
    normalized): more of an absorber cannot make any channel brighter."""
    return all(float(np.min(np.asarray(v, dtype=np.float64) / np.linalg.norm(v))) >= -NONNEGATIVE_TOL
               for v in vectors)


def basis_matrix(melanin: np.ndarray, hemoglobin: np.ndarray) -> np.ndarray:
    """``B = [b_M b_H 1]`` (3x3) from two pigment vectors (normalized to unit length here)."""
    cols = []
    for name, v in (("melanin", melanin), ("hemoglobin", hemoglobin)):
        a = np.asarray(v, dtype=np.float64).ravel()
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
            raise InputError(f"must be a finite, non-zero RGB vector, got {v!r}", name=name)
        cols.append(a / np.linalg.norm(a))
    B = np.column_stack(cols + [_ONE])
    if abs(np.linalg.det(B)) < 1e-6:
        raise InputError("melanin, hemoglobin and (1,1,1) are (nearly) coplanar; B is not invertible",
                         name="basis")
    return B


def apply_basis(d: np.ndarray, B: np.ndarray, *, valid: np.ndarray | None = None,
                bias: np.ndarray | None = None, dtype: type = np.float32) -> np.ndarray:
    """Components ``c = B^-1 (d - e)`` of a density image, as one 3x3 matrix product.

    Parameters
    ----------
    d : float array, shape (..., 3)
        Density (nepers); finite wherever ``valid``.
    B : array, shape (3, 3)
        Basis with columns b_M, b_H, 1 (:func:`basis_matrix`).
    valid : bool array, shape (...), optional
        Pixels to keep; others are set to 0.
    bias : array, shape (3,), optional
        Constant bias ``e`` of eq. (1) (default 0).
    dtype : float type
        Computation and output type. float32 keeps about 7 digits, ample for densities of order 1
        (bench/separation.py measures the error against float64).

    Returns
    -------
    float array, shape of ``d``
    """
    Binv = np.linalg.inv(np.asarray(B, dtype=np.float64))
    x: np.ndarray = np.asarray(d).astype(dtype, copy=False)
    out = np.einsum("...j,kj->...k", x, Binv.astype(dtype), optimize=True)  # one (N,3)x(3,3) BLAS product
    if bias is not None:
        out -= (Binv @ np.asarray(bias, dtype=np.float64).ravel()).astype(dtype)
    if valid is not None and not np.all(valid):
        out[~np.asarray(valid, dtype=bool)] = 0
    return out


def recombine(components: np.ndarray, B: np.ndarray, *, bias: np.ndarray | None = None) -> np.ndarray:
    """Density from components: ``d = B c + e`` (eq. 1), shape (..., 3) -> (..., 3)."""
    c = np.asarray(components)
    out = c @ np.asarray(B, dtype=c.dtype if c.dtype == np.float32 else np.float64).T
    if bias is not None:
        out = out + np.asarray(bias).ravel()
    return out


# ------------------------------------------------------------------------------------------------ public
def separate(d: np.ndarray, options: SeparationOptions | None = None, *, mask: np.ndarray | None = None,
             basis: tuple[np.ndarray, np.ndarray] | None = None, region: Any = None,
             bias: np.ndarray | None = None, rng: np.random.Generator | int | None = None,
             **settings: Any) -> SeparationResult:
    """Separate a density image into melanin, hemoglobin and shading maps.

    Parameters
    ----------
    d : float array, shape (H, W, 3)
        Optical density (nepers), e.g. from :func:`labrig.analysis.density.density`.
    options : SeparationOptions, optional
        How the basis is estimated (default: ``SeparationOptions()``).
    mask : bool array, shape (H, W), optional
        Skin pixels with a valid density (e.g. the ``valid`` of ``density`` and a skin mask). Default: the
        pixels where all three densities are finite.
    basis : (b_M, b_H), optional
        User override of the pigment vectors (RGB; normalized here). No estimation, no score.
    region : (row_slice, col_slice) or (r0, r1, c0, c1) or Region, optional
        Analysis region for the basis; default: automatic search over the mask's bounding box and its
        ``tiles`` (n x n grids), keeping the best score. A region with a ``mask`` (a painted region,
        :class:`labrig.region_mask.MaskRegion`) takes only its pixels: the result's components are then 0
        outside it (they are valid where both ``mask`` and the region's mask are).
    bias : array, shape (3,), optional
        Constant bias ``e`` of eq. (1), subtracted before unmixing (default 0: the bias then shows as
        constant offsets of the maps).
    rng : numpy Generator or int, optional
        Source of the subsample and bootstrap draws; default ``np.random.default_rng(0)``, so that the
        result is a deterministic function of the input. The ICA itself uses no randomness.
    **settings
        Fields of :class:`SeparationOptions` that replace those of ``options`` (``plane="pca"``, ...).

    Returns
    -------
    SeparationResult

    Raises
    ------
    InputError
        Wrong shapes; no region with enough valid pixels; degenerate colour data.

    Notes
    -----
    The maps are ``c = B^-1 (d - e)`` over the whole image (eq. 1), one 3x3 matrix product; only the
    basis estimate looks at a subsample of the candidate regions. Shading cannot leak into the pigment
    maps for any basis of the form ``[b_M b_H 1]``: a change of ``c_S`` moves ``d`` along (1, 1, 1), the
    third column of ``B``, and ``B^-1 (1, 1, 1) = (0, 0, 1)``.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> c = np.stack([rng.laplace(size=(64, 64)), rng.uniform(size=(64, 64)), np.zeros((64, 64))], -1)
    >>> B = basis_matrix(DEFAULT_MELANIN, DEFAULT_HEMOGLOBIN)
    >>> res = separate(c @ B.T)
    >>> bool(np.corrcoef(res.melanin.ravel(), c[..., 0].ravel())[0, 1] > 0.99)
    True
    """
    opts = options if options is not None else SeparationOptions()
    if settings:
        opts = replace(opts, **settings)
    x = np.asarray(d)
    if x.ndim != 3 or x.shape[2] != 3 or x.size == 0:
        raise InputError(f"expected an (H, W, 3) density image, got shape {x.shape}", name="d")
    if opts.plane not in PLANES:
        raise InputError(f"unknown plane method {opts.plane!r}; use one of {PLANES}", name="plane")
    if opts.contrast not in CONTRASTS:
        raise InputError(f"unknown contrast {opts.contrast!r}; use one of {CONTRASTS}", name="contrast")
    fin3 = np.isfinite(x)
    finite = fin3[..., 0] & fin3[..., 1] & fin3[..., 2]  # all(axis=-1), without the slow small-axis reduction
    del fin3
    if mask is None:
        valid = finite
    else:
        m = np.asarray(mask, dtype=bool)
        if m.shape != x.shape[:2]:
            raise InputError(f"shape {m.shape} differs from the image's {x.shape[:2]}", name="mask")
        valid = m & finite
    painted = getattr(region, "mask", None)  # a painted region (labrig.region_mask.MaskRegion): its pixels only
    if painted is not None:
        pm = np.asarray(painted, dtype=bool)
        if pm.shape != x.shape[:2]:
            raise InputError(f"the region's mask has shape {pm.shape}, the image {x.shape[:2]}; paint or read "
                             "the mask at the image's size", name="region")
        valid = valid & pm
    if not valid.any():
        raise InputError("no valid pixel; check the density report and the skin mask", name="mask")
    all_finite = bool(finite.all())
    x_safe = x if all_finite else np.where(finite[..., None], x, 0)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)

    if basis is not None:
        B = basis_matrix(*basis)
        comps = apply_basis(x_safe, B, valid=valid, bias=bias, dtype=opts.dtype)
        return SeparationResult(comps, valid, B, None, None, {"plane": None, "user_basis": True})

    nb = int(opts.bootstrap_blocks)
    if nb < 0:
        raise InputError(f"bootstrap_blocks must be >= 0 (0: single-pixel bootstrap), got {opts.bootstrap_blocks!r}",
                         name="bootstrap_blocks")
    use_lag = int(opts.lag) if opts.plane == "gradient" else 0
    img = SampleImage(x_safe, valid, use_lag, 3 * max(int(opts.max_samples), int(opts.search_samples)), gen)
    whole = candidate_regions(valid, (1,))[0]
    skin, skin_px, _ = img.sample(whole, 20000)
    trim = Trimmer(skin, skin_px, opts.trim_sigma)  # outlier model of all the skin
    noise_cov, noise_fraction = noise_correction(opts.noise, x_safe, valid, skin, trim, opts.noise_filters)
    diff_noise_cov = (None if noise_cov is None or not use_lag
                      else difference_noise(noise_cov, use_lag, opts.noise_filters))
    if region is not None:
        cands = [as_region(region, x.shape[:2])]
    else:
        cands = candidate_regions(valid, tuple(int(t) for t in opts.tiles))
    need = min(int(opts.min_region_pixels), int(np.count_nonzero(valid)))
    cands = [c for c in cands if img.count(c) >= max(need, 100)]
    estimator = Estimator(opts.plane, noise_cov, diff_noise_cov)
    ranking, cands = search_regions(img, trim, cands, whole, estimator, search_samples=int(opts.search_samples),
                                    max_samples=int(opts.max_samples), n_bootstrap=int(opts.n_bootstrap), nb=nb,
                                    homogeneity=float(opts.homogeneity),
                                    score_tolerance=float(opts.score_tolerance), rng=gen)
    if not cands:
        raise InputError(f"no analysis region with at least {opts.min_region_pixels} valid pixels and usable "
                         "colour variation; enlarge the mask, lower min_region_pixels, or give basis=",
                         name="region")
    reg = cands[0]
    fit = score_basis(img, trim, reg, estimator, opts.contrast, max_samples=int(opts.max_samples),
                      n_bootstrap=int(opts.n_bootstrap), nb=nb, rng=gen)
    est = fit.estimate
    B = basis_matrix(est.melanin, est.hemoglobin)
    comps = apply_basis(x_safe, B, valid=valid, bias=bias, dtype=opts.dtype)
    diag = {"bootstrap_deg": fit.bootstrap_deg, "split_half_deg": fit.split_half_deg,
            "plane_tilt_deg": est.plane_tilt_deg, "dependence": est.dependence,
            "contrast": est.contrast, "uniqueness": est.uniqueness, "angle_deg": est.angle_deg,
            "identification_margin": est.identification_margin, "n_samples": fit.n_samples,
            "trimmed_fraction": fit.trimmed_fraction, "noise_fraction": noise_fraction,
            "noise_corrected": noise_cov is not None,
            "plane": opts.plane, "ica_contrast": "cumulant" if noise_cov is not None else opts.contrast,
            "candidates": ranking, "physical": is_physical(est.melanin, est.hemoglobin)}
    return SeparationResult(comps, valid, B, reg, fit.score, diag)
