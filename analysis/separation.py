"""Pigment separation: melanin, hemoglobin and shading maps from optical density, by deterministic 2-D ICA.

Forward model (Tsumura et al. [1]_, [2]_): per pixel, the density ``d`` (RGB, nepers, from
:func:`labrig.analysis.density.density`) is

    d = c_M b_M + c_H b_H + c_S (1, 1, 1) + e = B c + e,      B = [b_M  b_H  1]               (1)

with unit pigment vectors ``b_M`` (melanin), ``b_H`` (hemoglobin), the shading ``c_S`` (equal in every
channel) and a constant bias ``e``. Given ``B``, ``c = B^-1 (d - e)``.

Estimating ``b_M`` and ``b_H`` (the method of [1]_, [2]_, made deterministic):

1. Skin colour plane, the plane through the mean density that holds ``b_M`` and ``b_H``.
   ``plane="pca"`` is the paper's: the first two principal components of a shadow-free skin patch.
   ``plane="regression"`` fits the grey part ``mean(d)`` as a linear function of the chromatic part
   (equal to PCA on a shadow-free patch; right also when shading varies independently of the pigments).
   ``plane="gradient"`` (default) does that regression on density *differences* between pixels ``lag``
   apart: smooth shading cancels in a difference, pigment texture does not, so strong shading inside the
   region does not tilt the plane.
2. Project along (1, 1, 1): the chromatic coordinates ``y = E^T (d - mean)`` (``E``, 3x2, an orthonormal
   basis of the plane orthogonal to (1, 1, 1)) carry no shading at all; a pigment vector ``b`` projects to
   ``E^T b``, and is recovered from it by moving along (1, 1, 1) back onto the skin plane.
3. Whiten ``y`` (2x2 covariance) to ``z``.
4. 2-D ICA: the unmixing is a rotation of ``z`` by one angle. For whitened data, maximizing the sum of
   the outputs' negentropies minimizes their mutual information ([3]_, ch. 10). The default contrast is
   Hyvarinen's robust negentropy approximation ([7]_) with an odd term (skewness-like) and an even term
   (tails); ``contrast="cumulant"`` uses ``E{y^3}^2/12 + kurt(y)^2/48`` ([8]_), which depends on the angle
   only through nine moments ``E{z1^a z2^b}`` (a + b = 3, 4) and is evaluated in closed form. Either way
   the angle comes from a global grid over one period, [0, 90) degrees, refined by a bounded scalar
   search: no random start, no local-maximum trap. Plain FastICA [4]_ starts at random and, with its
   symmetric nonlinearity, is blind to skewness: it fails on skewed sources with little kurtosis (sparse
   melanin spots covering about a fifth of the skin); the odd term handles them.
5. The mixing vectors follow by inverting the rotation and the whitening, and lifting onto the skin plane;
   the one whose blue component exceeds its green is melanin (hemoglobin absorbs most in green).

Sensor noise (labrig's addition): white noise N in the density adds N to the chromatic covariance that is
whitened in step 3, and 2N to the moments of the lag differences regressed in step 1 (errors in variables,
which flattens the regression slope); a few percent of noise, common in skin images, turns the basis by
tens of degrees. :func:`density_noise` estimates N from neighbouring-pixel differences (white noise is the
part of the lag-1 and lag-2 difference covariances that does not grow with the lag), :func:`estimate_basis`
subtracts it from both, and the ICA angle then maximizes the cumulant contrast with
kappa4 = E{y^4} - 3 E{y^2}^2, to which Gaussian noise adds nothing ([3]_, ch. 15). ``separate(noise="auto")``
does this when the noise is a noticeable but resolvable share of the colour variance. Images from an
archive have their Bayer R and B resampled to the tile centre (:func:`labrig.analysis.bayer.centre_binned`),
which correlates the noise of neighbouring pixels: given those filters (``noise_filters``), the estimate of
N and the noise of the differences (:func:`difference_noise`) account for it; taken for white, the
correlated noise turns the basis by several degrees.

Skin under a blurring dermis (labrig's addition; measured in ``bench/separation_blur.py``). Hemoglobin lies in
the dermis, so the light it absorbs has spread by the channel's PSF before it leaves: its texture at spatial
frequency f changes the density along H_c(f) b_H,c (H_c the PSF transfer of channel c), not along b_H, and
(1) holds only for uniform changes. The hemoglobin vector found is then a blur-weighted mean of those
directions: on the simulated face (Jensen's Skin1 dermis, red diffusion length 3.7 mm, hemoglobin varying on
1.2 mm) 9-12 degrees from the absorption vector b_H, with or without noise; melanin (epidermis, unblurred)
stays within a degree. A separation that models the blur cannot be told the answer by the image either: per
spatial frequency the three channels hold three unknowns (C_M, C_H, C_S), so every b_H explains the image
exactly, and only the independence of the maps can choose. One frame of smooth textures limits that: the
face's own maps, made to obey (1) exactly, give hemoglobin errors up to about 2 degrees noise-free and 4 with
the demo's noise (smooth maps: a lag of 4-8 helps against noise). ``score`` does not include the blur's turn.

Quality score (labrig's definition): ``score``, an estimate of the imprecision of the basis directions in
degrees (smaller is better), the root-sum-square of

(a) the bootstrap spread: RMS over resamples of the larger of the b_M and b_H direction changes. A
    resample draws 12 x 12 blocks of the region with replacement, within strata of 3 x 3 neighbouring
    blocks (a stratified block bootstrap): skin texture is correlated over neighbouring pixels, and
    resampling single pixels, as if each were independent, reads the spread of smooth skin 4-5 times low;
    the strata keep differences between distant parts of the region out of (a), since (b) measures them;
(b) the split-half disagreement: half the RMS, over a top/bottom and a left/right split, of the angle
    between the two halves' estimates; for homogeneous skin about the error of the whole estimate, large
    where the region mixes skin that breaks the model (other chromophores, pigments that vary together);
(c) for ``plane="pca"`` only, the plane tilt that the out-of-plane variance could cause,
    ``lambda_3 / (lambda_2 |n . 1/sqrt 3|)`` radians (first-order eigenvector perturbation, as if all of
    ``lambda_3`` were shading; an upper estimate, since noise adds to ``lambda_3`` too).

On smooth skin (maps correlated over ~6 pixels, 10 seeds) its RMS is 1.07 times the RMS basis error.
The automatic region search scores the skin's bounding box with the fast cumulant contrast; if its
split-half disagreement is within ``homogeneity`` times its single-pixel bootstrap spread the skin is
homogeneous and the box is used. Otherwise it scores the n x n tiles (``tiles``) too (the single-pixel
part of (a) scaled to the final sample count, the block part not: more pixels of one texture add no
independent patches) and keeps the *largest* candidate whose score is within ``score_tolerance`` of the
best (the minimum over many noisy scores is biased low). The final basis is estimated there with the
chosen contrast and up to ``max_samples`` pixels. The residual dependence (norm of the third- and
fourth-order cross-cumulants of the separated, whitened components) is reported as a diagnostic.

JND normalization (labrig's definition; no published one exists): a just-noticeable difference of a
component is the change of that component alone that moves the colour of a typical skin by
``Delta E*_ab = 1`` (CIE 1976 L*a*b*, D65), treating linear camera RGB as linear sRGB [5]_, [6]_. See
:func:`jnd_density` and :data:`DENSITY_PER_JND`.

References
----------
.. [1] N. Tsumura, H. Haneishi and Y. Miyake, "Independent-component analysis of skin color image",
       J. Opt. Soc. Am. A 16(9), 2169-2176 (1999).
.. [2] N. Tsumura et al., "Image-based skin color and texture analysis/synthesis by extracting hemoglobin
       and melanin information in the skin", ACM Trans. Graph. 22(3), 770-779 (2003).
.. [3] A. Hyvarinen, J. Karhunen and E. Oja, "Independent Component Analysis", Wiley (2001).
.. [4] A. Hyvarinen, "Fast and robust fixed-point algorithms for independent component analysis",
       IEEE Trans. Neural Netw. 10(3), 626-634 (1999).
.. [5] IEC 61966-2-1:1999, "Multimedia systems and equipment - Colour measurement and management - Part
       2-1: Default RGB colour space - sRGB" (RGB to XYZ matrix, D65).
.. [6] CIE 15:2004, "Colorimetry", 3rd ed. (CIELAB, Delta E*_ab).
.. [7] A. Hyvarinen, "New approximations of differential entropy for independent component analysis and
       projection pursuit", Advances in Neural Information Processing Systems 10, 273-279 (1998).
.. [8] M. C. Jones and R. Sibson, "What is projection pursuit?", J. R. Statist. Soc. A 150(1), 1-37
       (1987) (cumulant approximation of negentropy).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN, DEFAULT_MELANIN
from labrig.analysis.jnd import DEFAULT_SKIN_RGB, DENSITY_PER_JND, jnd_density, srgb_to_lab
from labrig.errors import InputError

__all__ = [
    "Region",
    "SeparationResult",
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

_lab = srgb_to_lab  # the name the separation tests use

# Orthonormal basis of the plane orthogonal to (1, 1, 1): the chromatic (shading-free) coordinates.
_E = np.stack([np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0), np.array([1.0, 1.0, -2.0]) / np.sqrt(6.0)], axis=1)
_ONE = np.ones(3)


# ----------------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Region:
    """A rectangular analysis region: rows ``r0:r1``, columns ``c0:c1`` (pixels, end exclusive)."""

    r0: int
    r1: int
    c0: int
    c1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.r0, self.r1), slice(self.c0, self.c1)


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
        ``score_deg`` of the module notes (degrees, smaller is better); None for a user basis.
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
class BasisEstimate:
    """Basis estimated on one set of density samples (:func:`estimate_basis`)."""

    melanin: np.ndarray
    hemoglobin: np.ndarray
    angle_deg: float
    contrast: float
    uniqueness: float
    dependence: float
    plane_tilt_deg: float
    identification_margin: float
    trimmed_fraction: float = 0.0


# ------------------------------------------------------------------------------------------------ ICA core
_GRID = np.deg2rad(np.arange(0.0, 90.0, 0.25))  # cumulant contrast: closed form, a fine grid is free
_GRID_COARSE = np.deg2rad(np.arange(0.0, 90.0, 2.0))  # robust contrast: one pass over the data per angle


def _moments(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """m3[k] = E{z1^(3-k) z2^k}, k = 0..3 and m4[k] = E{z1^(4-k) z2^k}, k = 0..4 of (N, 2) data."""
    z1, z2 = z[:, 0], z[:, 1]
    a2, b2, ab = z1 * z1, z2 * z2, z1 * z2
    m3 = np.array([np.mean(a2 * z1), np.mean(a2 * z2), np.mean(b2 * z1), np.mean(b2 * z2)])
    m4 = np.array([np.mean(a2 * a2), np.mean(a2 * ab), np.mean(a2 * b2), np.mean(b2 * ab), np.mean(b2 * b2)])
    return m3, m4


def _second_moments(z: np.ndarray) -> np.ndarray:
    """m2 = (E{z1^2}, E{z1 z2}, E{z2^2}) of (N, 2) data."""
    z1, z2 = z[:, 0], z[:, 1]
    return np.array([np.mean(z1 * z1), np.mean(z1 * z2), np.mean(z2 * z2)])


def _projected(p: np.ndarray, q: np.ndarray, m3: np.ndarray, m4: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E{y^3} and E{y^4} of y = p z1 + q z2 from the moments (binomial expansion)."""
    e3 = p**3 * m3[0] + 3 * p**2 * q * m3[1] + 3 * p * q**2 * m3[2] + q**3 * m3[3]
    e4 = (p**4 * m4[0] + 4 * p**3 * q * m4[1] + 6 * p**2 * q**2 * m4[2] + 4 * p * q**3 * m4[3]
          + q**4 * m4[4])
    return e3, e4


def _contrast(theta: np.ndarray, m3: np.ndarray, m4: np.ndarray, m2: np.ndarray | None = None) -> np.ndarray:
    """Sum of the two outputs' negentropy approximations J = kappa3^2/12 + kappa4^2/48 ([8]_).

    Without ``m2`` the data are white (E{y^2} = 1): kappa3 = E{y^3}, kappa4 = E{y^4} - 3. With ``m2`` (data
    whitened for their noise-free covariance, plus Gaussian noise) kappa4 = E{y^4} - 3 E{y^2}^2: Gaussian
    noise adds nothing to third and fourth cumulants, so J is that of the noise-free outputs ([3]_, 15.3).
    """
    c, s = np.cos(theta), np.sin(theta)
    total = np.zeros_like(np.asarray(theta, dtype=np.float64))
    for p, q in ((c, s), (-s, c)):
        e3, e4 = _projected(p, q, m3, m4)
        e2 = 1.0 if m2 is None else p * p * m2[0] + 2.0 * p * q * m2[1] + q * q * m2[2]
        total = total + e3**2 / 12.0 + (e4 - 3.0 * e2 * e2) ** 2 / 48.0
    return total


# Robust negentropy approximation (Hyvarinen 1998 [7]_): J = k1 E{G1(y)}^2 + k2 (E{G2(y)} - E{G2(nu)})^2
# with an odd G1(y) = y exp(-y^2/2) (asymmetry) and an even G2(y) = exp(-y^2/2) (tails), nu ~ N(0, 1).
# k_i = 1 / (2 Var_nu[G_i orthogonalized against 1, x, x^2]): Var(G1 - 2^-1.5 x) = 3^-1.5 - 1/8 gives
# k1 = 36/(8 sqrt 3 - 9); Var(G2 - a - b x^2) = 1/sqrt 3 - 1/2 - 1/16 gives k2 = 24/(16 sqrt 3 - 27)
# (checked by quadrature in the tests). E{G2(nu)} = 1/sqrt 2.
_K1 = 36.0 / (8.0 * np.sqrt(3.0) - 9.0)
_K2 = 24.0 / (16.0 * np.sqrt(3.0) - 27.0)


def _contrast_robust(theta: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Sum over the two rotated outputs of k1 E{G1(y)}^2 + k2 (E{G2(y)} - 1/sqrt 2)^2, for each angle."""
    th = np.atleast_1d(np.asarray(theta, dtype=np.float64))
    c, s = np.cos(th), np.sin(th)
    total = np.zeros(th.shape)
    for p, q in ((c, s), (-s, c)):
        y = z[:, :1] * p + z[:, 1:] * q  # (N, n_angles)
        e = np.exp(-0.5 * y * y)
        total += _K1 * np.mean(y * e, axis=0) ** 2 + _K2 * (np.mean(e, axis=0) - np.sqrt(0.5)) ** 2
    return total


def _uniqueness(j: np.ndarray, k: int, jbest: float, min_sep: int) -> float:
    """Depth of the best maximum relative to the best other local maximum of a periodic grid.

    1 = one clear maximum per period; near 0 = two nearly equal candidates (the angle is ambiguous).
    """
    jn = np.concatenate([j[-1:], j, j[:1]])
    peaks = np.nonzero((jn[1:-1] >= jn[:-2]) & (jn[1:-1] >= jn[2:]))[0]
    far = [p for p in peaks if min(abs(p - k), len(j) - abs(p - k)) > min_sep]
    jmin = float(j.min())
    second = max((float(j[p]) for p in far), default=jmin)
    return float((jbest - second) / (jbest - jmin)) if jbest > jmin else 0.0


def _refine(f: Any, center: float, half: float) -> tuple[float, float]:
    """Maximize f on [center - half, center + half]; re-centre (up to 4 times) if it ends on an edge."""
    from scipy.optimize import minimize_scalar

    for _ in range(4):
        res = minimize_scalar(lambda t: -float(np.ravel(f(t))[0]), bounds=(center - half, center + half), method="bounded",
                              options={"xatol": 1e-7})
        x = float(res.x)
        if abs(x - center) < 0.98 * half:
            break
        center = x
    return x, float(-res.fun)


def _best_angle(z: np.ndarray, m3: np.ndarray, m4: np.ndarray, contrast: str,
                theta0: float | None = None, m2: np.ndarray | None = None) -> tuple[float, float, float]:
    """ICA rotation angle of whitened (N, 2) data: (angle rad in [0, pi/2), contrast, uniqueness).

    Global grid over one period [0, 90) degrees, then bounded refinement (no random start). With
    ``theta0`` the grid is skipped and the refinement searches +-4 degrees around it (bootstrap).
    """
    if contrast == "cumulant":
        def f(t: Any) -> Any:
            return _contrast(np.asarray(t, dtype=np.float64), m3, m4, m2)
        grid = _GRID
    else:
        def f(t: Any) -> Any:
            return _contrast_robust(t, z)
        grid = _GRID_COARSE
    if theta0 is not None:
        theta, jbest = _refine(f, theta0, np.deg2rad(4.0))
        return theta % (np.pi / 2), jbest, 0.0
    j = f(grid)
    k = int(np.argmax(j))
    step = float(grid[1] - grid[0])
    theta, jbest = _refine(f, float(grid[k]), step)
    uniq = _uniqueness(j, k, jbest, int(round(np.deg2rad(2.0) / step)))
    return theta % (np.pi / 2), jbest, uniq


def _unit_positive(v: np.ndarray) -> np.ndarray:
    v = v / np.linalg.norm(v)
    return v if v.sum() >= 0 else -v


#: Skin-plane methods (module notes, step 1) and ICA contrasts (step 4).
PLANES: tuple[str, ...] = ("gradient", "regression", "pca")
CONTRASTS: tuple[str, ...] = ("robust", "cumulant")


def _grey_on_chroma(diffs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
    """Least-squares slope ``alpha`` of the grey part ``1.d/3`` on the chromatic part ``E^T d`` (2,).

    ``noise``: covariance (3x3) of the noise in ``diffs``. Noise in the regressor biases a least-squares
    slope towards zero (errors in variables); its moments are removed from the normal equations
    (method of moments: alpha = (E{y y^T} - E^T N E)^-1 (E{y g} - E^T N 1/3)).
    """
    y = diffs @ _E
    g = diffs @ _ONE / 3.0
    if noise is None:
        alpha, *_ = np.linalg.lstsq(y, g, rcond=None)
        return alpha
    n = y.shape[0]
    a = y.T @ y / n - _E.T @ noise @ _E
    b = y.T @ g / n - _E.T @ noise @ _ONE / 3.0
    return np.linalg.solve(a, b)


_CHI2_MEDIAN = {2: 2.0 * np.log(2.0), 3: 2.365974}  # median of a chi-square with k degrees of freedom


def _fit_inliers(p: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Robust centre, inverse covariance and squared-distance threshold of the bulk of (N, k) points.

    On (at most) 4000 evenly strided points: start from the 90 % nearest the coordinate-wise median
    (MAD-scaled), then three passes of mean and covariance of the kept points with the threshold
    ``d^2 <= radius^2 median(d^2) / median(chi2_k)``; the median-based scale is not inflated by the few far
    points it is there to find (hair, specks, glare). None if the points are degenerate.
    """
    n, k = p.shape
    m = p if n <= 4000 else p[:: n // 4000]
    med = np.median(m, axis=0)
    mad = 1.4826 * np.median(np.abs(m - med), axis=0)
    mad = np.where(mad > 0, mad, m.std(axis=0) + 1e-300)
    d2 = (((m - med) / mad) ** 2).sum(axis=1)
    keep = d2 <= np.quantile(d2, 0.9)
    out = None
    for _ in range(3):
        sub = m[keep]
        if sub.shape[0] <= 10 * k:
            return None
        c = sub.mean(axis=0)
        try:
            ic = np.linalg.inv(np.cov(sub, rowvar=False))
        except np.linalg.LinAlgError:
            return None
        q = m - c
        d2 = ((q @ ic) * q).sum(axis=1)
        thr = radius**2 * float(np.median(d2[keep])) / _CHI2_MEDIAN[k]
        keep = d2 <= thr
        out = (c, ic, thr)
    return out


def _within(model: tuple[np.ndarray, np.ndarray, float] | None, p: np.ndarray) -> np.ndarray:
    """Boolean mask of the points of ``p`` inside a :func:`_fit_inliers` model (all True for None)."""
    if model is None:
        return np.ones(p.shape[0], dtype=bool)
    c, ic, thr = model
    q = p - c
    return ((q @ ic) * q).sum(axis=1) <= thr


def _inliers(p: np.ndarray, radius: float) -> np.ndarray:
    """Points of ``p`` within ``radius`` robust standard deviations of their own bulk."""
    return _within(_fit_inliers(p, radius), p)


class _Trimmer:
    """Outlier models fitted once (on a sample of the whole skin) and applied to every sample set."""

    def __init__(self, xs: np.ndarray, px: np.ndarray | None, radius: float | None) -> None:
        self.on = radius is not None and xs.shape[0] >= 100
        self.mx = _fit_inliers(xs @ _E, float(radius)) if self.on and radius is not None else None
        self.mp = (_fit_inliers(px, float(radius)) if self.on and radius is not None and px is not None
                   and px.shape[0] >= 100 else None)

    def masks(self, xs: np.ndarray, px: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The samples (and differences) that are kept."""
        keep = _within(self.mx, xs @ _E) if self.on else np.ones(xs.shape[0], dtype=bool)
        keep_p = None if px is None else (_within(self.mp, px) if self.on else np.ones(px.shape[0], dtype=bool))
        return keep, keep_p

    def __call__(self, xs: np.ndarray, px: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, float]:
        if not self.on:
            return xs, px, 0.0
        keep, keep_p = self.masks(xs, px)
        return xs[keep], None if px is None or keep_p is None else px[keep_p], 1.0 - float(keep.mean())


def estimate_basis(samples: np.ndarray, *, plane: str = "gradient", contrast: str = "robust",
                   plane_samples: np.ndarray | None = None, theta0_deg: float | None = None,
                   diagnostics: bool = True, trim_sigma: float | None = 6.0,
                   noise_cov: np.ndarray | None = None,
                   diff_noise_cov: np.ndarray | None = None) -> BasisEstimate:
    """Estimate ``b_M`` and ``b_H`` from density samples by deterministic 2-D ICA (steps 1-5, module notes).

    Parameters
    ----------
    samples : float array, shape (N, 3)
        Densities (nepers) of skin pixels, N >= 100, finite.
    plane : {"gradient", "regression", "pca"}
        Skin-plane method: "pca" (the paper's; needs a shadow-free patch), "regression" (grey part on
        chromatic part over ``samples``; needs shading independent of the pigments), "gradient" (the same
        regression on ``plane_samples``, density *differences* between nearby pixels: smooth shading cancels
        in a difference while pigment texture does not).
    contrast : {"robust", "cumulant"}
        ICA contrast: the robust negentropy approximation ([7]_) or the cumulant one ([8]_, evaluated in
        closed form from nine moments; faster, noisier with heavy tails).
    plane_samples : float array, shape (M, 3), optional
        Density differences for ``plane="gradient"``.
    theta0_deg : float, optional
        Skip the global grid and refine the ICA angle within +-4 degrees of this one (used by the
        bootstrap, which perturbs a known solution).
    diagnostics : bool
        Compute the residual dependence (False: report 0.0; saves a pass in the bootstrap).
    trim_sigma : float or None
        Drop samples farther than this many robust standard deviations from the bulk, in the chromatic
        plane (``samples``) and in 3-D (``plane_samples``), before estimating: a fraction of a percent of
        hair, specks or glare otherwise turns the basis by tens of degrees. None keeps everything.
    noise_cov : (3, 3) float array, optional
        Covariance of the per-pixel density noise (e.g. :func:`density_noise`). Given, the estimate is
        made for the noise-free densities: the noise covariance is removed before whitening and from the
        plane regression (twice for ``plane_samples``, which are differences of two noisy pixels), and the
        ICA angle maximizes the cumulant contrast, which Gaussian noise leaves unchanged (``contrast`` is
        then not used). Without it, sensor noise of a few percent turns the basis by tens of degrees.
    diff_noise_cov : (3, 3) float array, optional
        Covariance of the noise in ``plane_samples``; default ``2 noise_cov`` (white noise). Noise
        correlated between neighbours (resampled channels) needs its own: :func:`difference_noise`.

    Returns
    -------
    BasisEstimate
        Unit vectors ``melanin`` and ``hemoglobin`` (RGB, positive sum), the ICA angle, contrast,
        uniqueness, residual dependence, the plane-tilt bound (degrees, PCA only) and the identification
        margin ``(b_B - b_G)`` of melanin minus that of hemoglobin.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 100:
        raise InputError(f"need (N, 3) densities with N >= 100, got shape {x.shape}; use a larger region",
                         name="samples")
    if plane not in PLANES:
        raise InputError(f"unknown plane method {plane!r}; use one of {PLANES}", name="plane")
    if contrast not in CONTRASTS:
        raise InputError(f"unknown contrast {contrast!r}; use one of {CONTRASTS}", name="contrast")
    if plane == "gradient" and (plane_samples is None or np.shape(plane_samples)[0] < 100):
        raise InputError("plane='gradient' needs at least 100 density differences", name="plane_samples")
    n_in = x.shape[0]
    if trim_sigma is not None:
        x = x[_inliers(x @ _E, float(trim_sigma))]  # chromatic coordinates: shading does not count as far
        if plane_samples is not None:
            ps = np.asarray(plane_samples, dtype=np.float64)
            plane_samples = ps[_inliers(ps, float(trim_sigma))]
        if x.shape[0] < 100:
            raise InputError("fewer than 100 samples left after removing outliers", name="samples")
    xc = x - x.mean(axis=0)
    y = xc @ _E  # chromatic coordinates, no shading (step 2)
    noise = None if noise_cov is None else np.asarray(noise_cov, dtype=np.float64)
    if noise is not None and (noise.shape != (3, 3) or not np.all(np.isfinite(noise))):
        raise InputError(f"must be a finite 3x3 covariance, got shape {noise.shape}", name="noise_cov")
    cy = np.cov(y, rowvar=False)
    if noise is not None:
        cy = cy - _E.T @ noise @ _E  # the pigments' own chromatic covariance
    lam, U = np.linalg.eigh(cy)
    if lam[0] <= 1e-9 * max(lam[1], 1e-300):
        if noise is not None and lam[0] <= 0:
            raise InputError("the noise is as large as the pigments' colour variation in this region; "
                             "average more frames or choose a more varied region", name="noise_cov")
        raise InputError("the densities vary along one colour direction only; ICA needs two pigments that "
                         "vary (choose a larger or more varied skin region, or give basis=)", name="d")
    W = (U / np.sqrt(lam)).T  # whitening: z = W y (step 3)
    z = y @ W.T
    if noise is not None:
        contrast = "cumulant"
    m3, m4 = _moments(z) if contrast == "cumulant" else (np.zeros(4), np.zeros(5))
    theta, jbest, uniq = _best_angle(z, m3, m4, contrast,
                                     None if theta0_deg is None else float(np.deg2rad(theta0_deg)),
                                     m2=None if noise is None else _second_moments(z))
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, s], [-s, c]])
    A_y = np.linalg.inv(R @ W)  # mixing in chromatic coordinates; columns = projected pigment vectors
    tilt_deg = 0.0
    if plane == "pca":
        lam3, V = np.linalg.eigh(np.cov(xc, rowvar=False) - (0.0 if noise is None else noise))
        n = V[:, 0]  # normal of the skin colour plane (smallest principal component)
        n_one = float(n @ _ONE) / np.sqrt(3.0)
        if abs(n_one) < 0.05:
            raise InputError("the skin-colour plane of this region contains the shading direction (1,1,1): "
                             "shading dominates it; pick a shadow-free region or use plane='gradient'",
                             name="region")
        # First-order eigenvector perturbation: shading variance in lambda_3 tilts the plane by about
        # lambda_3 / (lambda_2 |n . 1/sqrt 3|) radians (an upper estimate: noise also adds to lambda_3).
        tilt_deg = float(np.rad2deg(lam3[0] / (max(lam3[1], 1e-300) * abs(n_one))))
        vs = [_E @ A_y[:, k] for k in range(2)]
        bs = [v - (n @ v) / (n @ _ONE) * _ONE for v in vs]  # slide along (1,1,1) onto the plane (step 5)
    else:
        if plane == "regression":
            alpha = _grey_on_chroma(xc, noise)
        else:
            dn = None if noise is None else (2.0 * noise if diff_noise_cov is None
                                             else np.asarray(diff_noise_cov, dtype=np.float64))
            alpha = _grey_on_chroma(np.asarray(plane_samples, dtype=np.float64), dn)
        bs = [_E @ A_y[:, k] + float(alpha @ A_y[:, k]) * _ONE for k in range(2)]  # lift (step 5)
    bs = [_unit_positive(b) for b in bs]
    sig = [b[2] - b[1] for b in bs]  # blue minus green: melanin's is the larger
    im = int(np.argmax(sig))
    bm, bh = bs[im], bs[1 - im]
    # Residual dependence: third- and fourth-order cross-cumulants of the separated, whitened outputs.
    dep = 0.0
    if diagnostics:
        yy = z @ R.T
        u, v = yy[:, 0], yy[:, 1]
        uu, vv = u * u, v * v
        cross = np.array([np.mean(uu * v), np.mean(u * vv), np.mean(uu * u * v), np.mean(uu * vv) - 1.0,
                          np.mean(u * vv * v)])
        dep = float(np.linalg.norm(cross))
    return BasisEstimate(melanin=bm, hemoglobin=bh, angle_deg=float(np.rad2deg(theta)), contrast=jbest,
                         uniqueness=uniq, dependence=dep, plane_tilt_deg=tilt_deg,
                         identification_margin=float(sig[im] - sig[1 - im]),
                         trimmed_fraction=1.0 - x.shape[0] / n_in)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two directions in degrees (sign-blind)."""
    cosv = abs(float(a @ b)) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.rad2deg(np.arccos(min(1.0, cosv))))


def _bootstrap_deg(x: np.ndarray, px: np.ndarray | None, est: BasisEstimate, *, plane: str, contrast: str,
                   n_boot: int, rng: np.random.Generator, noise_cov: np.ndarray | None = None,
                   diff_noise_cov: np.ndarray | None = None,
                   blocks: tuple[np.ndarray, np.ndarray | None, int] | None = None) -> float:
    """RMS over bootstrap resamples of the larger of the b_M and b_H direction changes (degrees).

    ``blocks`` = (block index of every sample, of every difference, blocks per side nb) makes it a
    stratified block bootstrap: each resample draws whole blocks with replacement (Kuensch, Ann. Statist.
    17:1217, 1989), so that texture correlated over neighbouring pixels is resampled as the unit it is, and
    draws them within strata of 3 x 3 neighbouring blocks, so that the spread does not also count
    differences between distant parts of the region (the split-half term of the score sees those).
    Without ``blocks``, samples are drawn singly.
    """
    spreads = []
    strata: list[np.ndarray] = []
    size = 0
    if blocks is not None:
        nb = blocks[2]
        occupied = np.unique(np.concatenate([b for b in blocks[:2] if b is not None]))
        stratum = (occupied // nb) // 3 * ((nb + 2) // 3) + (occupied % nb) // 3
        strata = [occupied[stratum == k] for k in np.unique(stratum)]
        size = int(occupied[-1]) + 1
    for _ in range(n_boot):
        if blocks is None:
            xb = x[rng.integers(0, x.shape[0], x.shape[0])]
            pb = None if px is None else px[rng.integers(0, px.shape[0], px.shape[0])]
        else:
            counts = np.zeros(size, dtype=np.intp)
            for members in strata:
                np.add.at(counts, members[rng.integers(0, members.size, members.size)], 1)
            xb = np.repeat(x, counts[blocks[0]], axis=0)
            pb = None if px is None or blocks[1] is None else np.repeat(px, counts[blocks[1]], axis=0)
        try:
            eb = estimate_basis(xb, plane=plane, contrast=contrast, plane_samples=pb,
                                theta0_deg=est.angle_deg, diagnostics=False, trim_sigma=None,
                                noise_cov=noise_cov, diff_noise_cov=diff_noise_cov)
        except InputError:
            spreads.append(90.0)
            continue
        spreads.append(max(_angle_deg(eb.melanin, est.melanin), _angle_deg(eb.hemoglobin, est.hemoglobin)))
    return float(np.sqrt(np.mean(np.square(spreads)))) if spreads else 0.0


def _split_deg(img: _Img, reg: Region, n: int, lag: int, *, plane: str, contrast: str, theta0_deg: float,
               rng: np.random.Generator, trim: _Trimmer, noise_cov: np.ndarray | None = None,
               diff_noise_cov: np.ndarray | None = None) -> float:
    """Split-half disagreement of the basis (degrees): halves top/bottom and left/right, estimated apart.

    Half the RMS over the two splits of the larger b_M / b_H angle between the halves' estimates: for a
    homogeneous region that is about the error of the whole region's estimate (each half has twice its
    variance); a region that mixes different skin (other mixing, dependent pigments) scores high.
    The halves' ICA angles are refined from the whole region's (``theta0_deg``, +-4 degrees).
    """
    rm, cm = (reg.r0 + reg.r1) // 2, (reg.c0 + reg.c1) // 2
    splits = ((Region(reg.r0, rm, reg.c0, reg.c1), Region(rm, reg.r1, reg.c0, reg.c1)),
              (Region(reg.r0, reg.r1, reg.c0, cm), Region(reg.r0, reg.r1, cm, reg.c1)))
    diffs = []
    for pair in splits:
        ests = []
        for half in pair:
            if half.r1 <= half.r0 or half.c1 <= half.c0 or img.count(half) < 100:
                break
            xs, px, _ = img.sample(half, n)
            xs, px, _ = trim(xs, px)
            try:
                ests.append(estimate_basis(xs, plane=plane, contrast=contrast, plane_samples=px,
                                           theta0_deg=theta0_deg, diagnostics=False, trim_sigma=None,
                                           noise_cov=noise_cov, diff_noise_cov=diff_noise_cov))
            except InputError:
                break
        if len(ests) == 2:
            diffs.append(max(_angle_deg(ests[0].melanin, ests[1].melanin),
                             _angle_deg(ests[0].hemoglobin, ests[1].hemoglobin)))
        else:
            diffs.append(90.0)  # a half without usable skin: the region cannot vouch for itself
    return 0.5 * float(np.sqrt(np.mean(np.square(diffs))))


# ------------------------------------------------------------------------------------------------ noise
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


def _as_region(region: Any, shape: tuple[int, int]) -> Region:
    h, w = shape
    if isinstance(region, Region):
        r = region
    elif isinstance(region, tuple | list) and len(region) == 2 and all(isinstance(s, slice) for s in region):
        r0, r1, _ = region[0].indices(h)
        c0, c1, _ = region[1].indices(w)
        r = Region(r0, r1, c0, c1)
    elif isinstance(region, tuple | list) and len(region) == 4:
        r = Region(*(int(v) for v in region))
    else:
        raise InputError(f"unusable region {region!r}; give (row_slice, col_slice), (r0, r1, c0, c1) or a "
                         "Region", name="region")
    if not (0 <= r.r0 < r.r1 <= h and 0 <= r.c0 < r.c1 <= w):
        raise InputError(f"{r} lies outside the image of shape {shape}", name="region")
    return r


def _candidates(valid: np.ndarray, tiles: tuple[int, ...]) -> list[Region]:
    """The valid pixels' bounding box cut into n x n tiles for each n in ``tiles``."""
    rows = np.nonzero(valid.any(axis=1))[0]
    cols = np.nonzero(valid.any(axis=0))[0]
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    out = []
    for n in tiles:
        re = np.linspace(r0, r1, n + 1).round().astype(int)
        ce = np.linspace(c0, c1, n + 1).round().astype(int)
        for i in range(n):
            for j in range(n):
                if re[i + 1] > re[i] and ce[j + 1] > ce[j]:
                    out.append(Region(int(re[i]), int(re[i + 1]), int(ce[j]), int(ce[j + 1])))
    return out


class _Img:
    """A density image prepared for sampling: a pool of valid pixels in random order, gathered once.

    Every sample set of a region is the first ``n`` pool pixels inside it, so after one gather of the
    pool (and of each pool pixel's neighbours ``lag`` rows below and ``lag`` columns right) no sample
    touches the image again. The pool holds every valid pixel (shuffled) when there are at most
    ``pool_size``, else ``pool_size`` pixels drawn uniformly (with replacement) from the valid ones.
    """

    def __init__(self, d: np.ndarray, valid: np.ndarray, lag: int, pool_size: int,
                 rng: np.random.Generator) -> None:
        self.h, self.w = valid.shape
        self.valid = valid
        self.lag = lag
        self._counts: dict[Region, int] = {}
        flat = d.reshape(-1, 3)  # a view for C-contiguous input (a copy otherwise)
        vflat = valid.reshape(-1)
        total = int(np.count_nonzero(vflat))
        if total <= pool_size:
            lin = np.flatnonzero(vflat)
            lin = lin[rng.permutation(lin.size)]
        else:
            rows = np.nonzero(valid.any(axis=1))[0]
            r0, r1 = int(rows[0]), int(rows[-1]) + 1
            m = int(1.3 * pool_size * (r1 - r0) * self.w / total) + 64
            cand = rng.integers(r0 * self.w, r1 * self.w, m)
            lin = cand[vflat[cand]][:pool_size]
        rr, cc = np.divmod(lin, self.w)
        self.r, self.c = rr.astype(np.int32), cc.astype(np.int32)  # int32: faster region tests
        self.x = np.asarray(flat[lin], dtype=np.float64)
        self.diff: list[tuple[np.ndarray, np.ndarray]] = []  # (ok, difference) per direction
        if lag > 0:
            for dr, dc in ((lag, 0), (0, lag)):
                ok = (rr + dr < self.h) & (cc + dc < self.w)
                l2 = np.where(ok, lin + dr * self.w + dc, 0)
                ok &= vflat[l2]
                self.diff.append((ok, np.asarray(flat[l2], dtype=np.float64) - self.x))

    def count(self, reg: Region) -> int:
        """Number of valid pixels in ``reg`` (exact, from the mask)."""
        if reg not in self._counts:
            self._counts[reg] = int(np.count_nonzero(self.valid[reg.slices]))
        return self._counts[reg]

    def sample(self, reg: Region, n: int, nb: int = 0
               ) -> tuple[np.ndarray, np.ndarray | None, tuple[np.ndarray, np.ndarray | None] | None]:
        """Up to ``n`` valid densities of ``reg``, up to ``n`` differences with both pixels inside, and
        (``nb`` > 0) the block index of each (``reg`` cut into nb x nb blocks; a difference belongs to the
        block of its first pixel), for a block bootstrap."""
        inside = (self.r >= reg.r0) & (self.r < reg.r1) & (self.c >= reg.c0) & (self.c < reg.c1)
        idx = np.flatnonzero(inside)[:n]
        h, w = max(reg.r1 - reg.r0, 1), max(reg.c1 - reg.c0, 1)

        def ids(i: np.ndarray) -> np.ndarray:
            return ((self.r[i] - reg.r0) * nb // h) * nb + (self.c[i] - reg.c0) * nb // w

        if self.lag <= 0:
            return self.x[idx], None, (ids(idx), None) if nb > 0 else None
        # Pairs whose first pixel lies lag away from the region's far edges stay inside in both directions.
        inner = inside & (self.r < reg.r1 - self.lag) & (self.c < reg.c1 - self.lag)
        didx = [np.flatnonzero(inner & ok)[: n // 2] for ok, _ in self.diff]
        px = np.concatenate([dd[i] for i, (_, dd) in zip(didx, self.diff, strict=True)])
        return self.x[idx], px, (ids(idx), np.concatenate([ids(i) for i in didx])) if nb > 0 else None


def _sample_trimmed(img: _Img, trim: _Trimmer, reg: Region, n: int, nb: int
                    ) -> tuple[np.ndarray, np.ndarray | None, float, tuple[np.ndarray, np.ndarray | None, int] | None]:
    """:meth:`_Img.sample` without the outliers, the trimmed fraction, and (``nb`` > 0) the block index of
    every kept sample and difference for a block bootstrap (:meth:`_Img.sample`)."""
    xs, px, ids = img.sample(reg, n, nb)
    keep, keep_p = trim.masks(xs, px)
    blocks = None
    if ids is not None:
        bx, bp = ids
        blocks = (bx[keep], None if bp is None or keep_p is None else bp[keep_p], nb)
    return (xs[keep], None if px is None or keep_p is None else px[keep_p], 1.0 - float(keep.mean()),
            blocks)


#: ``separate(noise="auto")`` corrects for the estimated noise when its share of the skin's colour variance,
#: along the colour-plane direction where that share is largest, lies between these two: below, it is
#: negligible; above, the "noise" is mostly texture that changes from pixel to pixel, which the estimate
#: (:func:`density_noise`) cannot tell from noise.
NOISE_NEGLIGIBLE = 0.01
NOISE_UNRESOLVED = 0.5


def _noise_for(noise: Any, x: np.ndarray, valid: np.ndarray, skin: np.ndarray,
               trim: _Trimmer, filters: Any = None) -> tuple[np.ndarray | None, float]:
    """(noise covariance to correct for or None, noise variance / chromatic variance of the skin)."""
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
    cy = np.cov(xs @ _E, rowvar=False)
    try:
        li = np.linalg.cholesky(np.linalg.inv(cy))
        frac = float(np.linalg.eigvalsh(li.T @ (_E.T @ cov @ _E) @ li).max())
    except np.linalg.LinAlgError:
        return None, float("nan")  # degenerate colour data: estimate_basis says why
    if isinstance(noise, str) and not NOISE_NEGLIGIBLE < frac < NOISE_UNRESOLVED:
        return None, frac
    return cov, frac


# ------------------------------------------------------------------------------------------------ public
def separate(d: np.ndarray, *, mask: np.ndarray | None = None,
             basis: tuple[np.ndarray, np.ndarray] | None = None, region: Any = None,
             bias: np.ndarray | None = None, plane: str = "gradient", contrast: str = "robust",
             lag: int = 2, tiles: tuple[int, ...] = (1, 2, 3), min_region_pixels: int = 2000,
             max_samples: int = 50000, search_samples: int = 6000, n_bootstrap: int = 4,
             bootstrap_blocks: int = 12,
             score_tolerance: float = 1.5, homogeneity: float = 3.0, trim_sigma: float | None = 6.0,
             noise: Any = "auto", noise_filters: Any = None, dtype: type = np.float32,
             rng: np.random.Generator | int | None = None) -> SeparationResult:
    """Separate a density image into melanin, hemoglobin and shading maps.

    Parameters
    ----------
    d : float array, shape (H, W, 3)
        Optical density (nepers), e.g. from :func:`labrig.analysis.density.density`.
    mask : bool array, shape (H, W), optional
        Skin pixels with a valid density (e.g. the ``valid`` of ``density`` and a skin mask). Default: the
        pixels where all three densities are finite.
    basis : (b_M, b_H), optional
        User override of the pigment vectors (RGB; normalized here). No estimation, no score.
    region : (row_slice, col_slice) or (r0, r1, c0, c1) or Region, optional
        Analysis region for the basis; default: automatic search over the mask's bounding box and its
        ``tiles`` (n x n grids), keeping the best score.
    bias : array, shape (3,), optional
        Constant bias ``e`` of eq. (1), subtracted before unmixing (default 0: the bias then shows as
        constant offsets of the maps).
    plane : {"gradient", "regression", "pca"}
        Skin-plane method (:func:`estimate_basis`). "pca" is the paper's and needs a shadow-free region;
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
        Outlier rejection radius of the basis estimate (:func:`estimate_basis`); None keeps all samples.
        The maps are computed for every valid pixel either way.
    noise : "auto", (3, 3) array or None
        Covariance of the per-pixel density noise, for an estimate made for the noise-free densities (see
        :func:`estimate_basis`, ``noise_cov``). "auto" (default) estimates it from the image
        (:func:`density_noise`) and uses it where it matters and can be told from texture: when its share
        of the skin's colour variance (along the direction where it is largest) is between
        ``NOISE_NEGLIGIBLE`` and ``NOISE_UNRESOLVED`` (otherwise the noise-free estimate, with ``contrast``,
        is made; the share is ``diagnostics["noise_fraction"]``). None: no correction.
    noise_filters : sequence of 3 (row filter, column filter), optional
        How the image's channels were resampled after the noise arose, for the "auto" estimate
        (:func:`density_noise` ``filters``); :attr:`labrig.pipeline.PairImages.noise_filters` gives them for
        images from an archive. None: the noise is white.
    dtype : float type
        Type of the output maps (float32 by default; see :func:`apply_basis`).
    rng : numpy Generator or int, optional
        Source of the subsample and bootstrap draws; default ``np.random.default_rng(0)``, so that the
        result is a deterministic function of the input. The ICA itself uses no randomness.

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
    x = np.asarray(d)
    if x.ndim != 3 or x.shape[2] != 3 or x.size == 0:
        raise InputError(f"expected an (H, W, 3) density image, got shape {x.shape}", name="d")
    if plane not in PLANES:
        raise InputError(f"unknown plane method {plane!r}; use one of {PLANES}", name="plane")
    if contrast not in CONTRASTS:
        raise InputError(f"unknown contrast {contrast!r}; use one of {CONTRASTS}", name="contrast")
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
    if not valid.any():
        raise InputError("no valid pixel; check the density report and the skin mask", name="mask")
    all_finite = bool(finite.all())
    x_safe = x if all_finite else np.where(finite[..., None], x, 0)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)

    if basis is not None:
        B = basis_matrix(*basis)
        comps = apply_basis(x_safe, B, valid=valid, bias=bias, dtype=dtype)
        return SeparationResult(comps, valid, B, None, None, {"plane": None, "user_basis": True})

    nb = int(bootstrap_blocks)
    if nb < 0:
        raise InputError(f"bootstrap_blocks must be >= 0 (0: single-pixel bootstrap), got {bootstrap_blocks!r}",
                         name="bootstrap_blocks")
    use_lag = int(lag) if plane == "gradient" else 0
    img = _Img(x_safe, valid, use_lag, 3 * max(int(max_samples), int(search_samples)), gen)
    whole = _candidates(valid, (1,))[0]
    skin, skin_px, _ = img.sample(whole, 20000)
    trim = _Trimmer(skin, skin_px, trim_sigma)  # outlier model of all the skin
    noise_cov, noise_fraction = _noise_for(noise, x_safe, valid, skin, trim, noise_filters)
    diff_noise_cov = None if noise_cov is None or not use_lag else difference_noise(noise_cov, use_lag, noise_filters)
    if region is not None:
        cands = [_as_region(region, x.shape[:2])]
    else:
        cands = _candidates(valid, tuple(int(t) for t in tiles))
    need = min(int(min_region_pixels), int(np.count_nonzero(valid)))
    cands = [c for c in cands if img.count(c) >= max(need, 100)]
    ranking: list[tuple[float, Region]] = []
    homogeneous = False
    if len(cands) > 1:
        # Search: rank candidates by the score of the fast closed-form (cumulant) estimate.
        for i, reg in enumerate(cands):
            if i == 1 and ranking and ranking[0][1] == whole and homogeneous:
                break  # the whole skin is homogeneous: no tile can do better than all of it
            xs, px, _, blocks = _sample_trimmed(img, trim, reg, int(search_samples), nb)
            try:
                est = estimate_basis(xs, plane=plane, contrast="cumulant", plane_samples=px, diagnostics=False,
                                     trim_sigma=None, noise_cov=noise_cov, diff_noise_cov=diff_noise_cov)
                boot = _bootstrap_deg(xs, px, est, plane=plane, contrast="cumulant",
                                      n_boot=min(int(n_bootstrap), 3), rng=gen, noise_cov=noise_cov, diff_noise_cov=diff_noise_cov)
                boot_blocks = boot if blocks is None else _bootstrap_deg(
                    xs, px, est, plane=plane, contrast="cumulant", n_boot=min(int(n_bootstrap), 3), rng=gen,
                    noise_cov=noise_cov, diff_noise_cov=diff_noise_cov, blocks=blocks)
            except InputError:
                continue
            split = _split_deg(img, reg, int(search_samples) // 2, use_lag, plane=plane,
                               contrast="cumulant", theta0_deg=est.angle_deg, rng=gen, trim=trim,
                               noise_cov=noise_cov, diff_noise_cov=diff_noise_cov)
            if i == 0:
                # Split halves and the bootstrap see the same noise at this sample size (split ~ boot for
                # homogeneous skin); a larger split or tilt means the region mixes different skin.
                homogeneous = bool(np.hypot(split, est.plane_tilt_deg) <= float(homogeneity) * boot)
            # The final estimate uses up to max_samples pixels: the single-pixel spread scales by
            # sqrt(n_search / n_final); what the block bootstrap adds (the texture's own spread) does not.
            n_final = min(img.count(reg), int(max_samples))
            texture = max(boot_blocks**2 - boot**2, 0.0)
            spread2 = boot**2 * xs.shape[0] / max(n_final, 1) + texture
            ranking.append((float(np.sqrt(spread2 + split**2 + est.plane_tilt_deg**2)), reg))
        if ranking:
            # The largest region whose score is within score_tolerance of the best: the scores are noisy,
            # and the minimum over many small tiles is biased low (the best of many draws).
            best = min(r[0] for r in ranking)
            ok = [r[1] for r in ranking if r[0] <= float(score_tolerance) * best]
            cands = [max(ok, key=img.count)]
        else:
            cands = []
    if not cands:
        raise InputError(f"no analysis region with at least {min_region_pixels} valid pixels and usable "
                         "colour variation; enlarge the mask, lower min_region_pixels, or give basis=",
                         name="region")
    reg = cands[0]
    xs, px, trimmed, blocks = _sample_trimmed(img, trim, reg, int(max_samples), nb)
    est = estimate_basis(xs, plane=plane, contrast=contrast, plane_samples=px, trim_sigma=None,
                         noise_cov=noise_cov, diff_noise_cov=diff_noise_cov)
    boot = _bootstrap_deg(xs, px, est, plane=plane, contrast=contrast, n_boot=int(n_bootstrap), rng=gen,
                          noise_cov=noise_cov, diff_noise_cov=diff_noise_cov, blocks=blocks)
    split = _split_deg(img, reg, int(max_samples) // 2, use_lag, plane=plane, contrast=contrast,
                       theta0_deg=est.angle_deg, rng=gen, trim=trim, noise_cov=noise_cov, diff_noise_cov=diff_noise_cov)
    score = float(np.sqrt(boot**2 + split**2 + est.plane_tilt_deg**2))
    B = basis_matrix(est.melanin, est.hemoglobin)
    comps = apply_basis(x_safe, B, valid=valid, bias=bias, dtype=dtype)
    diag = {"bootstrap_deg": boot, "split_half_deg": split, "plane_tilt_deg": est.plane_tilt_deg, "dependence": est.dependence,
            "contrast": est.contrast, "uniqueness": est.uniqueness, "angle_deg": est.angle_deg,
            "identification_margin": est.identification_margin, "n_samples": int(xs.shape[0]),
            "trimmed_fraction": trimmed, "noise_fraction": noise_fraction,
            "noise_corrected": noise_cov is not None,
            "plane": plane, "ica_contrast": "cumulant" if noise_cov is not None else contrast,
            "candidates": ranking, "physical": is_physical(est.melanin, est.hemoglobin)}
    return SeparationResult(comps, valid, B, reg, score, diag)
