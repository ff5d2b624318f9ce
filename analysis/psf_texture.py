"""The texture term of a radial profile (:func:`labrig.analysis.psf_profile.radial_profile` with
``texture=True``): the relative covariance of the bin means under a stationary multiplicative texture (skin's
melanin multiplies the laser spot pixel by pixel), estimated from the image itself; docs/physics.md section 15."""

from __future__ import annotations

import numpy as np

#: the texture's autocovariance is estimated from pixels whose relative noise sd is below this
TEXTURE_MAX_REL_NOISE = 1.0
#: noise-weighting floor (relative variance) of the texture's autocovariance estimate: w = 1/(noise + floor)
TEXTURE_WEIGHT_FLOOR = 1e-3
#: at least this many pixels (and this many pixel pairs per lag) to estimate the texture
TEXTURE_MIN_PIXELS = 200
TEXTURE_MIN_PAIRS = 50.0
#: session fits use a profile's texture estimate (texture "auto", labrig.psf_archive) where it adds at least this
#: share of some bin's own variance (value^2 K_kk / sigma^2): the simulated skin's reach 10-65, the phantoms' 0
#: (c cut at lag 0) to 0.06
TEXTURE_MIN_SHARE = 0.25
#: terms fitted per bin before the texture's residuals: 1, r, r^2, cos(phi), sin(phi)
TEXTURE_BIN_TERMS = 5


def texture_covariance(rows: np.ndarray, cols: np.ndarray, u: np.ndarray, noise: np.ndarray | None,
                       bins: np.ndarray, n_bins: int, *, noise_model: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Relative covariance of bin means under a stationary multiplicative texture, from the image itself.

    Parameters
    ----------
    rows, cols : (n,) pixel positions of the profile's samples (one channel).
    u : (n,) relative residuals (sample - its bin's quadratic fit in r) / bin mean.
    noise : (n,) relative noise variance of each sample (noise model / bin mean^2), or None.
    bins : (n,) bin index 0..n_bins-1 of each sample.
    noise_model : ``noise`` is the noise model's variance (taken off at lag 0); False: only a proxy for the
        weights (the bin's own pixel scatter), nothing taken off.

    Returns
    -------
    K : (n_bins, n_bins) relative covariance of the bin means from pairs of distinct pixels (zero without a
        correlated texture): what the texture adds to the pixel scatter over sqrt(n), which holds lag 0.
    c : (L,) the texture's relative autocovariance by lag (pixels, rounded), cut at its first zero (c[0] the
        texture's variance).

    Notes
    -----
    Masked, weighted autocovariance by FFT: c(d) = sum w_i w_j u_i u_j / sum w_i w_j over pairs at lag d, with
    w = 1/(noise + floor) (noise independent between pixels, so only lag 0 holds it: sum w_i^2 noise_i / sum
    w_i^2 is taken off there), averaged over directions (isotropy) and cut at the first lag where it is not
    positive (initial positive sequence: Geyer 1992, Stat. Sci. 7:473). Then K_kl = sum_{i in k, j in l, i != j}
    c(|x_i - x_j|) / (n_k n_l): one FFT convolution of each bin's indicator with c (zero padded, so no wrap).
    Samples with an infinite ``noise`` do not inform c (their bin's residuals are not clean) but are counted.
    """
    K = np.zeros((n_bins, n_bins))
    nz = np.zeros(u.size) if noise is None else noise
    est = nz < TEXTURE_MAX_REL_NOISE**2
    nz = np.where(est, nz, 0.0)
    if np.count_nonzero(est) < TEXTURE_MIN_PIXELS:
        return K, np.zeros(1)
    r0, c0 = int(rows.min()), int(cols.min())
    h, w = int(rows.max()) - r0 + 1, int(cols.max()) - c0 + 1
    ri, ci = rows - r0, cols - c0
    wt = np.where(est, 1.0 / (nz + TEXTURE_WEIGHT_FLOOR), 0.0)
    sh = (2 * h, 2 * w)
    img_w = np.zeros((h, w))
    img_wu = np.zeros((h, w))
    img_w[ri, ci] = wt
    img_wu[ri, ci] = wt * u
    fw = np.fft.rfft2(img_w, s=sh)
    fwu = np.fft.rfft2(img_wu, s=sh)
    num = np.fft.irfft2(fwu * np.conj(fwu), s=sh)
    den = np.fft.irfft2(fw * np.conj(fw), s=sh)
    ly = np.fft.fftfreq(sh[0], 1.0 / sh[0])
    lx = np.fft.fftfreq(sh[1], 1.0 / sh[1])
    lag = np.rint(np.hypot(ly[:, None], lx[None, :])).astype(np.intp)
    w2 = float(np.sum(wt * wt))
    pairs_ok = den > TEXTURE_MIN_PAIRS * w2 / max(int(np.count_nonzero(est)), 1)  # weighted count of >= 50 pairs
    pairs_ok[0, 0] = False
    num_l = np.bincount(lag[pairs_ok], weights=num[pairs_ok])
    den_l = np.bincount(lag[pairs_ok], weights=den[pairs_ok])
    c_lag = np.zeros(num_l.size)
    have = den_l > 0
    c_lag[have] = num_l[have] / den_l[have]
    c_0 = (float(np.sum(wt * wt * u * u)) - (float(np.sum(wt * wt * nz)) if noise_model else 0.0)) / w2
    if not (c_0 > 0):
        return K, np.zeros(1)
    c = [c_0]
    for d in range(1, c_lag.size):
        if not have[d]:
            continue  # no pairs at this lag (R and B samples sit on a 2-pixel lattice)
        if c_lag[d] <= 0:
            break
        c.append(min(c_lag[d], c_0))
        while len(c) < d + 1:  # lags without pairs between two with pairs: linear in between
            c.insert(-1, np.nan)
    cc = np.array(c, dtype=float)
    if np.any(np.isnan(cc)):
        k = np.arange(cc.size)
        ok = ~np.isnan(cc)
        cc = np.interp(k, k[ok], cc[ok])
    cut = cc.size
    if cut == 1:  # no correlation beyond lag 0: independent per pixel, which the pixel scatter holds
        return K, cc
    # the autocovariance as a kernel on lags (|dy|, |dx|) < cut, isotropic
    ky = np.arange(-cut + 1, cut)
    kd = np.rint(np.hypot(ky[:, None], ky[None, :])).astype(np.intp)
    ker = np.where(kd < cut, cc[np.minimum(kd, cut - 1)], 0.0)
    ker[cut - 1, cut - 1] = 0.0  # pairs of distinct pixels only: a pixel's own variance is the scatter's
    shc = (h + 2 * cut, w + 2 * cut)
    fker = np.fft.rfft2(ker, s=shc)
    nb = np.bincount(bins, minlength=n_bins).astype(float)
    flat = (ri + cut - 1) * shc[1] + (ci + cut - 1)  # where the 'same' part of the full convolution sits
    for b in np.flatnonzero(nb > 0):
        ind = np.zeros((h, w))
        ind[ri[bins == b], ci[bins == b]] = 1.0
        conv = np.fft.irfft2(np.fft.rfft2(ind, s=shc) * fker, s=shc).ravel()[flat]
        K[:, b] = np.bincount(bins, weights=conv, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        K = K / np.where(nb > 0, nb, np.inf)[:, None] / np.where(nb > 0, nb, np.inf)[None, :]
    K = 0.5 * (K + K.T)
    # a truncated autocovariance need not be positive definite: its nearest positive semidefinite matrix
    # (negative eigenvalues set to zero; Higham 1988, Linear Algebra Appl. 103:103)
    lam, vec = np.linalg.eigh(K)
    if lam.min() < 0:
        K = (vec * np.maximum(lam, 0.0)) @ vec.T
    return K, cc


def texture_share(value: np.ndarray, sigma: np.ndarray, K: np.ndarray | None) -> float:
    """The largest share of a bin's own variance the texture adds, max_k value_k^2 K_kk / sigma_k^2 (0 without
    an estimate): what decides whether session fits take the texture's covariance (:data:`TEXTURE_MIN_SHARE`)."""
    if K is None:
        return 0.0
    v = np.asarray(value, dtype=float)
    s = np.asarray(sigma, dtype=float)
    return float(np.max(v * v * np.maximum(np.diag(K), 0.0) / (s * s), initial=0.0))
