"""How uncertain an edited image is, given the uncertainty of the skin's fitted PSF.

The fit of each colour channel gives a posterior of its PSF parameters (e.g. ``mua, musp``); the edit is a
smooth function ``R(theta)`` of them. To first order (the delta method, e.g. Ku, J. Res. NBS 70C:263, 1966,
eq. 2.1), per pixel and channel ``k``

    var R_k = J_k C_k J_k^T,      J_k = dR_k / d ln theta_k,      C_k = cov(ln theta_k)                 (1)

with ``C_k`` the posterior covariance of the log parameters of channel ``k`` (from the chain). Channel ``k``
of the result depends only on channel ``k``'s PSF (the change filters each channel with its own transfer), so
one perturbed run per parameter *name* gives that parameter's derivative in all three channels at once: a
model with P parameters costs P runs beyond the edit itself (the dipole: 2, so 3x one change in all), whatever
the number of posterior draws it replaces. The derivative is a secant over one posterior standard deviation,
which follows the result's response over the posterior's width better than an infinitesimal step. Under a
scale (``--scale``) the target follows the perturbed source (``target_of``): it is not an independent draw.
Checked against full posterior draws in tests/photos/test_edit_uncertainty.py.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from labrig.analysis.channel_psf import PSFSpec
from labrig.errors import InputError

__all__ = ["log_covariance", "result_sd"]


def log_covariance(chain: np.ndarray, names: Sequence[str], wanted: Sequence[str]) -> np.ndarray:
    """Covariance of the logarithms of the ``wanted`` parameters in a posterior chain (n, len(names))."""
    c = np.asarray(chain, dtype=np.float64)
    idx = []
    for w in wanted:
        if w not in names:
            raise InputError(f"the chain has no parameter {w!r} (it has {', '.join(names)})", name="chain")
        idx.append(list(names).index(w))
    x = c[:, idx]
    if x.shape[0] < 2 or not np.all(x > 0) or not np.all(np.isfinite(x)):
        raise InputError("the chain needs at least 2 finite positive samples of each parameter", name="chain")
    return np.atleast_2d(np.cov(np.log(x), rowvar=False))


def result_sd(run: Callable[[PSFSpec, PSFSpec], np.ndarray], source: PSFSpec, cov_log: Sequence[np.ndarray],
              target_of: Callable[[PSFSpec], PSFSpec]) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (1): the per-pixel standard deviation of ``run(source, target_of(source))``.

    Parameters
    ----------
    run : callable (source, target) -> ndarray (H, W, 3)
        The edit (e.g. ``lambda s, t: edit_skin(..., s, t, ...).image``).
    source : PSFSpec
        Posterior medians of the source PSF.
    cov_log : 3 arrays (P, P)
        Per channel, the covariance of the log parameters, in the order of ``source.param_names()``.
    target_of : callable PSFSpec -> PSFSpec
        The target for a given source (``lambda s: s.scaled(k)`` under a scale; a fixed target otherwise).

    Returns
    -------
    (sd, base): ndarrays (H, W, 3); ``base`` is the edit at the medians.
    """
    names = source.param_names()
    p = len(names)
    covs = [np.atleast_2d(np.asarray(c, dtype=np.float64)) for c in cov_log]
    if len(covs) != 3 or any(c.shape != (p, p) for c in covs):
        raise InputError(f"give one ({p}, {p}) covariance per channel for parameters {names}", name="cov_log")
    if any(not np.all(np.isfinite(c)) or np.any(np.diag(c) < 0) for c in covs):
        raise InputError("covariances must be finite with non-negative variances", name="cov_log")
    base = np.asarray(run(source, target_of(source)), dtype=np.float64)
    sd_log = np.array([np.sqrt(np.diag(c)) for c in covs])  # (3, P)
    jac = []
    for j in range(p):
        h = np.where(sd_log[:, j] > 0, sd_log[:, j], 1e-3)  # per channel, one posterior sd (log units)
        theta = tuple(tuple(v * (np.exp(h[k]) if i == j else 1.0) for i, v in enumerate(t))
                      for k, t in enumerate(source.theta))
        moved = PSFSpec(source.model, theta, source.settings)
        jac.append((np.asarray(run(moved, target_of(moved)), dtype=np.float64) - base) / h)  # (H, W, 3)
    var = np.zeros_like(base)
    for k in range(3):
        for a in range(p):
            for b in range(p):
                var[..., k] += covs[k][a, b] * jac[a][..., k] * jac[b][..., k]
    return np.sqrt(np.maximum(var, 0.0)), base
