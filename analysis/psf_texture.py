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
                       bins: np.ndarray, n_bins: int, *, noise_model: bool = True,
                       detrended: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Relative covariance of bin means under a stationary multiplicative texture, from the image itself.

    Parameters
    ----------
    rows, cols : (n,) pixel positions of the profile's samples (one channel).
    u : (n,) relative residuals (sample - its bin's quadratic fit in r) / bin mean.
    noise : (n,) relative noise variance of each sample (noise model / bin mean^2), or None.
    bins : (n,) bin index 0..n_bins-1 of each sample.
    noise_model : ``noise`` is the noise model's variance (taken off at lag 0); False: only a proxy for the
        weights (the bin's own pixel scatter), nothing taken off.
    detrended : ``u`` are residuals about each bin's fit of :data:`TEXTURE_BIN_TERMS` terms (what
        radial_profile passes): the fits take the part of the texture smooth over each bin, the ring means
        included, so the residuals' autocovariance underestimates the texture's (by 2-3x on the simulated
        skin); it is corrected (:func:`debias_autocovariance`). False: ``u`` is the texture itself.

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
    With ``detrended`` (radial_profile's residuals) c is then the texture's own, not its residuals'
    (:func:`debias_autocovariance`: the bins' fits took the part smooth over each bin).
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
    if detrended:
        raw = np.full(c_lag.size, np.nan)
        raw[have] = c_lag[have]
        raw[0] = c_0
        cc = debias_autocovariance(rows, cols, bins, wt, cc, raw, lag, pairs_ok, den)
    return bin_mean_covariance(rows, cols, bins, n_bins, cc), cc


#: debias_autocovariance: simulated fields (the same white noise for every dictionary entry), and the dictionary of
#: Gaussian autocovariances exp(-d^2 / (2 l^2)) it fits with non-negative weights (l in pixels)
DEBIAS_FIELDS = 8
DEBIAS_LENGTHS = (0.75, 1.5, 3.0, 5.0, 8.0, 13.0, 20.0, 32.0)
#: lags the fit matches (at most), and the share of c(0) below which the fitted autocovariance is cut
DEBIAS_MAX_LAG = 64
DEBIAS_CUT = 1e-3
#: residuals whose autocovariance is cut (Geyer) at this many lags or fewer are left as they are
DEBIAS_MIN_CUT = 3


def _bin_projectors(rows: np.ndarray, cols: np.ndarray, bins: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per bin (pixel indices, orthonormal basis of its fit's terms): 1, dr, dr^2, cos phi, sin phi about the
    centre, as radial_profile fits them before the texture's residuals (unweighted least squares). The centre is
    the centroid of the innermost bins' pixels (whole rings about it)."""
    order = np.unique(bins)
    inner = np.isin(bins, order[:3])
    cy, cx = float(rows[inner].mean()), float(cols[inner].mean())
    out = []
    for b in order:
        idx = np.flatnonzero(bins == b)
        n = idx.size
        if n <= 2 * TEXTURE_BIN_TERMS:  # radial_profile does not fit these (and they do not inform c)
            continue
        ry, rx = rows[idx] - cy, cols[idx] - cx
        r = np.hypot(ry, rx)
        dr = r - r.mean()
        phi = np.arctan2(ry, rx)
        X = np.stack([np.ones(n), dr, dr * dr, np.cos(phi), np.sin(phi)], axis=1)
        q, _ = np.linalg.qr(X)
        out.append((idx, q))
    return out


def debias_autocovariance(rows: np.ndarray, cols: np.ndarray, bins: np.ndarray, wt: np.ndarray, c_cut: np.ndarray,
                          c_raw: np.ndarray, lag: np.ndarray, pairs_ok: np.ndarray, den: np.ndarray) -> np.ndarray:
    """The texture's autocovariance from that of its per-bin residuals.

    Each bin's fit (:data:`TEXTURE_BIN_TERMS` terms) takes the part of the texture smooth over the bin, so
    E[c_res] = A c, A linear (the residuals' covariance is (I - H) C (I - H), H the bins' hat matrix), and it
    shrinks most where the weights sit (the bright inner bins, rings not much larger than the texture's
    correlation length). c is sought as a non-negative mixture of Gaussian autocovariances
    c(d) = a_0 [d = 0] + sum_j a_j exp(-d^2 / (2 l_j^2)) (:data:`DEBIAS_LENGTHS`; positive definite by
    construction: a positive mixture of Gaussian kernels, Schoenberg 1938), the white part a_0 going to the pixel
    scatter. A is applied to each Gaussian by simulation: fields of that autocovariance on the pixel grid
    (spectral synthesis, sqrt of the circulant kernel's spectrum times white noise, the same noise for every
    l_j), detrended per bin as radial_profile does (with its sqrt(n / (n - 5)) scaling), their weighted
    autocovariance taken as the data's; then non-negative least squares (Lawson & Hanson 1974) of the residuals'
    autocovariance c_raw over lags 0 to twice its positive run (at most DEBIAS_MAX_LAG) on the simulated columns.
    Residuals correlated over DEBIAS_MIN_CUT lags or fewer are returned as they are. Deterministic (fixed seed).
    Returns c by lag, cut where it falls below DEBIAS_CUT of c(0).
    """
    from scipy.optimize import nnls

    r0, c0 = int(rows.min()), int(cols.min())
    h, w = int(rows.max()) - r0 + 1, int(cols.max()) - c0 + 1
    ri, ci = rows - r0, cols - c0
    if c_cut.size <= DEBIAS_MIN_CUT:  # correlated over a lag or two: no bin's fit takes a part of that
        return c_cut
    # the lags the residuals inform: their positive run and as far again (where the fits' negative lobe lies);
    # beyond, their noise alone would buy long-range terms the residuals barely see
    L = int(min(DEBIAS_MAX_LAG, c_raw.size, 2 * c_cut.size + 2))
    k = np.arange(L)
    known = np.isfinite(c_raw[:L])
    if np.count_nonzero(known) < 3:
        return c_cut
    lmax = max(DEBIAS_LENGTHS)
    pad = int(min(4 * lmax, 2 * L))
    P, Q = h + pad, w + pad  # periodic grid: wrapped pairs are > pad apart
    py = np.minimum(np.arange(P), P - np.arange(P))
    qx = np.minimum(np.arange(Q), Q - np.arange(Q))
    d2 = py[:, None].astype(float) ** 2 + qx[None, :].astype(float) ** 2
    rng = np.random.default_rng(20261225)
    white_f = np.fft.rfft2(rng.standard_normal((DEBIAS_FIELDS, P, Q)), axes=(1, 2))
    projs = _bin_projectors(ri, ci, bins)
    informs = wt > 0
    sh = (2 * h, 2 * w)
    w2 = float(np.sum(wt * wt))
    sel_lag = lag[pairs_ok]
    den_l = np.bincount(sel_lag, weights=den[pairs_ok], minlength=L)[:L]

    def residual_autocov(fields: np.ndarray) -> np.ndarray:
        acc = np.zeros(L)
        for g in fields:
            t = g[ri, ci]
            u = np.zeros_like(t)
            for idx, q in projs:
                n = idx.size
                tb = t[idx]
                u[idx] = (tb - q @ (q.T @ tb)) * np.sqrt(n / (n - TEXTURE_BIN_TERMS))
            u = np.where(informs, u, 0.0)
            img = np.zeros((h, w))
            img[ri, ci] = wt * u
            f = np.fft.rfft2(img, s=sh)
            num = np.fft.irfft2(f * np.conj(f), s=sh)
            num_l = np.bincount(sel_lag, weights=num[pairs_ok], minlength=L)[:L]
            cl = np.where(den_l > 0, num_l / np.where(den_l > 0, den_l, 1.0), 0.0)
            cl[0] = float(np.sum(wt * wt * u * u)) / w2
            acc += cl
        return acc / fields.shape[0]

    cols_A = [np.where(k == 0, 1.0, 0.0)]  # white: the pixel's own variance (no pair correlates)
    for ell in DEBIAS_LENGTHS:
        spec = np.maximum(np.fft.rfft2(np.exp(-d2 / (2.0 * ell * ell))).real, 0.0)
        fields = np.fft.irfft2(np.sqrt(spec)[None] * white_f, s=(P, Q), axes=(1, 2))
        cols_A.append(residual_autocov(fields))
    A = np.stack(cols_A, axis=1)[known]
    b = c_raw[:L][known]
    scale = float(np.max(np.abs(b)))
    if not scale > 0:
        return c_cut
    coef, _ = nnls(A / scale, b / scale)
    lags = np.arange(int(8 * lmax) + 1, dtype=float)
    c = coef[0] * (lags == 0) + sum(a * np.exp(-lags**2 / (2.0 * ell * ell))
                                  for a, ell in zip(coef[1:], DEBIAS_LENGTHS, strict=True))
    if not c[0] > 0:
        return c_cut
    keep = np.flatnonzero(c >= DEBIAS_CUT * c[0])
    return c[:keep[-1] + 1]


def bin_mean_covariance(rows: np.ndarray, cols: np.ndarray, bins: np.ndarray, n_bins: int,
                        c: np.ndarray) -> np.ndarray:
    """Relative covariance of bin means from pairs of distinct pixels under a stationary isotropic texture of
    relative autocovariance ``c`` by lag (pixels, rounded; zero beyond its length):
    K_kl = sum_{i in k, j in l, i != j} c(|x_i - x_j|) / (n_k n_l), by one zero-padded FFT convolution of each
    bin's indicator with c; made positive semidefinite (its nearest such matrix: Higham 1988)."""
    K = np.zeros((n_bins, n_bins))
    cc = np.asarray(c, dtype=float)
    cut = cc.size
    if cut <= 1 or rows.size == 0:
        return K
    r0, c0 = int(rows.min()), int(cols.min())
    h, w = int(rows.max()) - r0 + 1, int(cols.max()) - c0 + 1
    ri, ci = rows - r0, cols - c0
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
    return K


def texture_share(value: np.ndarray, sigma: np.ndarray, K: np.ndarray | None) -> float:
    """The largest share of a bin's own variance the texture adds, max_k value_k^2 K_kk / sigma_k^2 (0 without
    an estimate): what decides whether session fits take the texture's covariance (:data:`TEXTURE_MIN_SHARE`)."""
    if K is None:
        return 0.0
    v = np.asarray(value, dtype=float)
    s = np.asarray(sigma, dtype=float)
    return float(np.max(v * v * np.maximum(np.diag(K), 0.0) / (s * s), initial=0.0))
