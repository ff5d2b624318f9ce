"""The pigment basis by deterministic 2-D ICA: ``b_M`` and ``b_H`` from a set of skin densities
(:func:`estimate_basis`), with the outlier trimming and the noise correction it relies on.

Model (Tsumura et al. [1]_, [2]_): per pixel the density is ``d = c_M b_M + c_H b_H + c_S (1, 1, 1) + e``
(:mod:`labrig.analysis.separation`, eq. 1).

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
   Hyvarinen's robust negentropy approximation ([5]_) with an odd term (skewness-like) and an even term
   (tails); ``contrast="cumulant"`` uses ``E{y^3}^2/12 + kurt(y)^2/48`` ([6]_), which depends on the angle
   only through nine moments ``E{z1^a z2^b}`` (a + b = 3, 4) and is evaluated in closed form. Either way
   the angle comes from a global grid over one period, [0, 90) degrees, refined by a bounded scalar
   search: no random start, no local-maximum trap. Plain FastICA [4]_ starts at random and, with its
   symmetric nonlinearity, is blind to skewness: it fails on skewed sources with little kurtosis (sparse
   melanin spots covering about a fifth of the skin); the odd term handles them.
5. The mixing vectors follow by inverting the rotation and the whitening, and lifting onto the skin plane;
   the one whose blue component exceeds its green is melanin (hemoglobin absorbs most in green).

Sensor noise (labrig's addition): white noise N in the density adds N to the chromatic covariance that is
whitened in step 3, and 2N to the moments of the lag differences regressed in step 1 (errors in variables,
which flattens the regression slope). Given N (:mod:`labrig.analysis.sensor_noise`), :func:`estimate_basis`
subtracts it from both, and the ICA angle then maximizes the cumulant contrast with
kappa4 = E{y^4} - 3 E{y^2}^2, to which Gaussian noise adds nothing ([3]_, ch. 15).

References
----------
.. [1] N. Tsumura, H. Haneishi and Y. Miyake, "Independent-component analysis of skin color image",
       J. Opt. Soc. Am. A 16(9), 2169-2176 (1999).
.. [2] N. Tsumura et al., "Image-based skin color and texture analysis/synthesis by extracting hemoglobin
       and melanin information in the skin", ACM Trans. Graph. 22(3), 770-779 (2003).
.. [3] A. Hyvarinen, J. Karhunen and E. Oja, "Independent Component Analysis", Wiley (2001).
.. [4] A. Hyvarinen, "Fast and robust fixed-point algorithms for independent component analysis",
       IEEE Trans. Neural Netw. 10(3), 626-634 (1999).
.. [5] A. Hyvarinen, "New approximations of differential entropy for independent component analysis and
       projection pursuit", Advances in Neural Information Processing Systems 10, 273-279 (1998).
.. [6] M. C. Jones and R. Sibson, "What is projection pursuit?", J. R. Statist. Soc. A 150(1), 1-37
       (1987) (cumulant approximation of negentropy).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.errors import InputError

__all__ = [
    "CHROMA_BASIS",
    "PLANES",
    "CONTRASTS",
    "ROBUST_K1",
    "ROBUST_K2",
    "BasisEstimate",
    "robust_contrast",
    "unit_positive",
    "grey_on_chroma",
    "Trimmer",
    "estimate_basis",
    "angle_deg",
]

#: Orthonormal basis (3x2) of the plane orthogonal to (1, 1, 1): the chromatic (shading-free) coordinates
#: ``y = CHROMA_BASIS^T d`` (step 2).
CHROMA_BASIS = np.stack([np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0), np.array([1.0, 1.0, -2.0]) / np.sqrt(6.0)],
                        axis=1)
_ONE = np.ones(3)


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
    """Sum of the two outputs' negentropy approximations J = kappa3^2/12 + kappa4^2/48 ([6]_).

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


# Robust negentropy approximation (Hyvarinen 1998 [5]_): J = k1 E{G1(y)}^2 + k2 (E{G2(y)} - E{G2(nu)})^2
# with an odd G1(y) = y exp(-y^2/2) (asymmetry) and an even G2(y) = exp(-y^2/2) (tails), nu ~ N(0, 1).
# k_i = 1 / (2 Var_nu[G_i orthogonalized against 1, x, x^2]): Var(G1 - 2^-1.5 x) = 3^-1.5 - 1/8 gives
# k1 = 36/(8 sqrt 3 - 9); Var(G2 - a - b x^2) = 1/sqrt 3 - 1/2 - 1/16 gives k2 = 24/(16 sqrt 3 - 27)
# (checked by quadrature in the tests). E{G2(nu)} = 1/sqrt 2.
ROBUST_K1 = 36.0 / (8.0 * np.sqrt(3.0) - 9.0)
ROBUST_K2 = 24.0 / (16.0 * np.sqrt(3.0) - 27.0)


def robust_contrast(theta: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Sum over the two rotated outputs of k1 E{G1(y)}^2 + k2 (E{G2(y)} - 1/sqrt 2)^2, for each angle."""
    th = np.atleast_1d(np.asarray(theta, dtype=np.float64))
    c, s = np.cos(th), np.sin(th)
    total = np.zeros(th.shape)
    for p, q in ((c, s), (-s, c)):
        y = z[:, :1] * p + z[:, 1:] * q  # (N, n_angles)
        e = np.exp(-0.5 * y * y)
        total += ROBUST_K1 * np.mean(y * e, axis=0) ** 2 + ROBUST_K2 * (np.mean(e, axis=0) - np.sqrt(0.5)) ** 2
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
            return robust_contrast(t, z)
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


def unit_positive(v: np.ndarray) -> np.ndarray:
    """``v`` normalized to unit length, its sign chosen so that its components sum to >= 0."""
    v = v / np.linalg.norm(v)
    return v if v.sum() >= 0 else -v


#: Skin-plane methods (module notes, step 1) and ICA contrasts (step 4).
PLANES: tuple[str, ...] = ("gradient", "regression", "pca")
CONTRASTS: tuple[str, ...] = ("robust", "cumulant")


def grey_on_chroma(diffs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
    """Least-squares slope ``alpha`` of the grey part ``1.d/3`` on the chromatic part ``E^T d`` (2,).

    ``noise``: covariance (3x3) of the noise in ``diffs``. Noise in the regressor biases a least-squares
    slope towards zero (errors in variables); its moments are removed from the normal equations
    (method of moments: alpha = (E{y y^T} - E^T N E)^-1 (E{y g} - E^T N 1/3)).
    """
    y = diffs @ CHROMA_BASIS
    g = diffs @ _ONE / 3.0
    if noise is None:
        alpha, *_ = np.linalg.lstsq(y, g, rcond=None)
        return alpha
    n = y.shape[0]
    a = y.T @ y / n - CHROMA_BASIS.T @ noise @ CHROMA_BASIS
    b = y.T @ g / n - CHROMA_BASIS.T @ noise @ _ONE / 3.0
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


class Trimmer:
    """Outlier models fitted once (on a sample of the whole skin) and applied to every sample set."""

    def __init__(self, xs: np.ndarray, px: np.ndarray | None, radius: float | None) -> None:
        self.on = radius is not None and xs.shape[0] >= 100
        self.mx = _fit_inliers(xs @ CHROMA_BASIS, float(radius)) if self.on and radius is not None else None
        self.mp = (_fit_inliers(px, float(radius)) if self.on and radius is not None and px is not None
                   and px.shape[0] >= 100 else None)

    def masks(self, xs: np.ndarray, px: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The samples (and differences) that are kept."""
        keep = _within(self.mx, xs @ CHROMA_BASIS) if self.on else np.ones(xs.shape[0], dtype=bool)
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
        ICA contrast: the robust negentropy approximation ([5]_) or the cumulant one ([6]_, evaluated in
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
        Covariance of the per-pixel density noise (e.g.
        :func:`~labrig.analysis.sensor_noise.density_noise`). Given, the estimate is made for the
        noise-free densities: the noise covariance is removed before whitening and from the
        plane regression (twice for ``plane_samples``, which are differences of two noisy pixels), and the
        ICA angle maximizes the cumulant contrast, which Gaussian noise leaves unchanged (``contrast`` is
        then not used). Without it, sensor noise of a few percent turns the basis by tens of degrees.
    diff_noise_cov : (3, 3) float array, optional
        Covariance of the noise in ``plane_samples``; default ``2 noise_cov`` (white noise). Noise
        correlated between neighbours (resampled channels) needs its own:
        :func:`~labrig.analysis.sensor_noise.difference_noise`.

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
        x = x[_inliers(x @ CHROMA_BASIS, float(trim_sigma))]  # chromatic coordinates: shading does not count as far
        if plane_samples is not None:
            ps = np.asarray(plane_samples, dtype=np.float64)
            plane_samples = ps[_inliers(ps, float(trim_sigma))]
        if x.shape[0] < 100:
            raise InputError("fewer than 100 samples left after removing outliers", name="samples")
    xc = x - x.mean(axis=0)
    y = xc @ CHROMA_BASIS  # chromatic coordinates, no shading (step 2)
    noise = None if noise_cov is None else np.asarray(noise_cov, dtype=np.float64)
    if noise is not None and (noise.shape != (3, 3) or not np.all(np.isfinite(noise))):
        raise InputError(f"must be a finite 3x3 covariance, got shape {noise.shape}", name="noise_cov")
    cy = np.cov(y, rowvar=False)
    if noise is not None:
        cy = cy - CHROMA_BASIS.T @ noise @ CHROMA_BASIS  # the pigments' own chromatic covariance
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
        vs = [CHROMA_BASIS @ A_y[:, k] for k in range(2)]
        bs = [v - (n @ v) / (n @ _ONE) * _ONE for v in vs]  # slide along (1,1,1) onto the plane (step 5)
    else:
        if plane == "regression":
            alpha = grey_on_chroma(xc, noise)
        else:
            dn = None if noise is None else (2.0 * noise if diff_noise_cov is None
                                             else np.asarray(diff_noise_cov, dtype=np.float64))
            alpha = grey_on_chroma(np.asarray(plane_samples, dtype=np.float64), dn)
        bs = [CHROMA_BASIS @ A_y[:, k] + float(alpha @ A_y[:, k]) * _ONE for k in range(2)]  # lift (step 5)
    bs = [unit_positive(b) for b in bs]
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


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two directions in degrees (sign-blind)."""
    cosv = abs(float(a @ b)) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.rad2deg(np.arccos(min(1.0, cosv))))
