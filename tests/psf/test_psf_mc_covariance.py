"""The mc model's Monte Carlo covariance across the data's bins (analysis/psf_mc.py, profile_and_covariance;
docs/physics.md section 15): annuli integrate the fine table bins after scaling, so two neighbouring annuli share
the fine bin at their common edge. Checked against fractions counted by Monte Carlo over each annulus's area (an
independent route to the same overlaps)."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis.psf_mc import MCTransportModel, annulus_from_moments


@pytest.fixture(scope="module")
def model():
    return MCTransportModel(g=0.6, n=1.41)


R = np.geomspace(0.3, 8.0, 30)
RSD = 0.035 * R
THETA = np.array([[0.0372, 2.55], [0.0221, 1.05]])


def test_values_are_the_annulus_means(model):
    v0, var0 = model.profile_and_variance(R, RSD, THETA)
    v, var, cov1 = model.profile_and_covariance(R, RSD, THETA)
    np.testing.assert_allclose(v, v0, rtol=1e-10)
    assert var.shape == v.shape and cov1.shape == (2, R.size - 1)
    # the variance the likelihood has used (sum F V) is the conservative side of the exact sum F^2 V
    assert np.all(var0 >= var * (1 - 1e-12))
    assert np.all(cov1 >= 0)


def test_covariance_matches_overlaps_counted_by_sampling(model):
    rng = np.random.default_rng(11)
    a, b = annulus_from_moments(R, RSD)
    t = THETA[1]
    ip = model._ip
    D, V, _ = ip.at(np.array([t[0] / t[1]]))
    D, V = D[0], V[0]
    n = 200_000
    F = np.zeros((R.size, ip.J))
    for k in range(R.size):  # radii uniform in area over the annulus, in transport lengths
        x = np.sqrt(rng.uniform(a[k] ** 2, b[k] ** 2, n)) * t[1]
        j = ip.bin_of(x)
        # the share of bin j's own weight the annulus holds: counted share over the bin's share of the area
        area_j = ip.area[j]
        F[k] += np.bincount(j, weights=1.0 / (n * area_j), minlength=ip.J) * np.pi * (b[k] ** 2 - a[k] ** 2) * t[1] ** 2
    F /= (np.pi * (b * b - a * a))[:, None]
    C_ref = (F * V[None, :]) @ F.T
    np.testing.assert_allclose(F @ D, model.annulus_mean(a, b, t), rtol=5e-3)
    C = model.model_covariance(R, RSD, t)
    d = np.sqrt(np.diag(C_ref))
    np.testing.assert_allclose(np.diag(C), np.diag(C_ref), rtol=0.02)
    np.testing.assert_allclose(np.diag(C, 1) / (d[:-1] * d[1:]), np.diag(C_ref, 1) / (d[:-1] * d[1:]), atol=0.02)
    # nothing beyond the neighbours: the covariance is tridiagonal
    assert np.max(np.abs(np.diag(C_ref, 2)) / (d[:-2] * d[2:])) < 1e-12
    assert np.mean(np.diag(C_ref, 1) / (d[:-1] * d[1:])) > 0.02  # the shared edge bins do correlate


def test_outside_the_support_is_nan_and_no_rsd_is_diagonal(model):
    v, var, cov1 = model.profile_and_covariance(R, RSD, np.array([[1e-9, 2.0]]))
    assert np.all(np.isnan(v)) and np.all(np.isnan(var))
    v, var, cov1 = model.profile_and_covariance(R, None, THETA)
    assert np.all(cov1 == 0) and np.all(var > 0)


def test_tridiagonal_forms_match_dense_algebra(model):
    from labrig.analysis.psf_mc import tridiagonal_forms

    v, var, cov1 = model.profile_and_covariance(R, RSD, THETA)
    rng = np.random.default_rng(2)
    y = v[0] * (1 + 0.01 * rng.standard_normal(R.size))
    d = (0.01 * y) ** 2 + var
    qyy, qmy, qmm, logdet = tridiagonal_forms(d, cov1, y, v)
    for i in range(2):
        S = np.diag(d[i]) + np.diag(cov1[i], 1) + np.diag(cov1[i], -1)
        Si = np.linalg.inv(S)
        np.testing.assert_allclose([qyy[i], qmy[i], qmm[i]], [y @ Si @ y, v[i] @ Si @ y, v[i] @ Si @ v[i]],
                                   rtol=1e-9)
        np.testing.assert_allclose(logdet[i], np.linalg.slogdet(S)[1], rtol=1e-10)


@pytest.mark.parametrize("spread", [0.035, 0.2])
def test_fast_covariance_equals_the_direct_sum_over_fine_bins(model, spread):
    """profile_and_covariance (the conservative cumulative sums less the edge bins' f (1 - f) V, and the bins two
    neighbours share) against the direct sums over F (n, m, k) of every fine bin; a wide spread makes
    neighbouring annuli overlap over several fine bins."""
    rng = np.random.default_rng(3)
    t = np.column_stack([0.03 * np.exp(rng.normal(0, 0.5, 16)), 2.0 * np.exp(rng.normal(0, 0.5, 16))])
    rsd = spread * R
    v, var, cov1 = model.profile_and_covariance(R, rsd, t)
    v2, var2, cov12 = model._covariance_full(R, rsd, t)
    np.testing.assert_allclose(v, v2, rtol=1e-9)
    np.testing.assert_allclose(var, var2, rtol=1e-8)
    scale = np.sqrt(var2[:, 1:] * var2[:, :-1])
    np.testing.assert_allclose(cov1 / scale, cov12 / scale, rtol=0, atol=1e-10)
    if spread > 0.1:
        assert np.mean(cov12 / scale) > 0.3  # overlapping annuli: strongly correlated neighbours, still exact
