"""The PSF fit's likelihood with the profile's full covariance (analysis/psf_fit_problem.py, LogProb, covariance
"full"; docs/physics.md section 15): S = diag(sigma^2 + (s a0 M)^2) + (y y') o K + a0^2 C_mc(theta).

Independent checks: the amplitude-marginalized log-likelihood against a brute-force numerical integral over the
amplitude of scipy's multivariate normal density; the fixed-amplitude one against that density itself; the full
path against the diagonal one where K = 0 and the model's covariance is diagonal (to 1e-10); the amplitude prior's
marginal against a direct quadrature with scipy's log-normal; and fits of profiles whose noise is drawn with a
known correlated covariance."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import integrate, stats

from labrig.analysis.psf_fit import fit_psf
from labrig.analysis.psf_fit_problem import LogProb, Problem, profile_texture
from labrig.analysis.psf_models import get_model
from labrig.analysis.psf_profile import RadialProfile
from labrig.errors import InputError

R = np.geomspace(0.3, 4.0, 8)
TRUE = (0.05, 1.5)


class DiagVarModel:
    """The dipole with a per-bin 'Monte Carlo' variance (profile_and_variance only): its covariance is diagonal."""

    def __init__(self, rel: float = 0.03) -> None:
        self._m = get_model("dipole", n=1.4)
        self.rel = rel
        for k in ("name", "param_names", "bounds", "scale_param", "settings"):
            setattr(self, k, getattr(self._m, k))

    def profile_unchecked(self, r, t):
        return self._m.profile_unchecked(r, t)

    def profile_and_variance(self, r, rsd, t):
        M = self._m.profile_unchecked(r, t)
        return M, (self.rel * M) ** 2


class TriCovModel(DiagVarModel):
    """... and a tridiagonal one (profile_and_covariance), correlation 0.3 between neighbours."""

    def profile_and_covariance(self, r, rsd, t):
        M, var = self.profile_and_variance(r, rsd, t)
        return M, var, 0.3 * np.sqrt(var[..., 1:] * var[..., :-1])


def texture_K(m: int, c0: float = 4e-3, length: float = 2.0) -> np.ndarray:
    k = np.arange(m)
    return c0 * np.exp(-np.abs(k[:, None] - k[None, :]) / length)


def data(rng: np.random.Generator, amp: float = 3.0, rel: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    M = get_model("dipole", n=1.4).profile(R, np.array(TRUE))
    y = amp * M * (1 + rel * rng.standard_normal(R.size))
    return y, rel * amp * M


def dense_S(logp: LogProb, u: np.ndarray, a_ref: float) -> tuple[np.ndarray, np.ndarray]:
    """M and S built here from the model's hooks and the profile, without LogProb's algebra."""
    p = logp.p
    theta = p.theta(u[None, :-1])
    M, var, cov1 = p.model.profile_and_covariance(p.r, p.rsd, theta)
    M, var, cov1 = M[0], var[0], cov1[0]
    s = math.exp(u[-1])
    S = np.diag(p.var0 + (s * a_ref * M) ** 2 + a_ref**2 * var)
    S += a_ref**2 * (np.diag(cov1, 1) + np.diag(cov1, -1))
    if p.texture is not None:
        S += np.outer(p.y, p.y) * p.texture
    return M, S


@pytest.mark.parametrize("textured", [False, True])
def test_marginal_over_the_amplitude_matches_brute_force_integration(textured):
    rng = np.random.default_rng(5)
    y, s = data(rng)
    K = texture_K(R.size) if textured else None
    prob = Problem(TriCovModel(), R, y, s, "free", covariance="full", texture=K)
    a0 = 2.9
    logp = LogProb(prob, a0)
    assert logp.dense is textured
    for u in ([math.log(0.05), math.log(1.5), math.log(0.01)], [math.log(0.07), math.log(1.2), math.log(0.05)]):
        u = np.array(u)
        M, S = dense_S(logp, u, a0)
        mvn = stats.multivariate_normal(mean=np.zeros(R.size), cov=S)
        peak = float(M @ np.linalg.solve(S, y) / (M @ np.linalg.solve(S, M)))
        ref = mvn.logpdf(y - peak * M)

        def f(a, M=M, mvn=mvn, ref=ref):
            return math.exp(mvn.logpdf(y - a * M) - ref)

        val, _err = integrate.quad(f, peak - 2.0, peak + 2.0, epsabs=0, epsrel=1e-12, limit=200, points=[peak])
        brute = ref + math.log(val)
        np.testing.assert_allclose(logp.loglike(u[None, :])[0], brute, rtol=0, atol=1e-8)


@pytest.mark.parametrize("textured", [False, True])
def test_fixed_amplitude_is_the_multivariate_normal(textured):
    rng = np.random.default_rng(6)
    y, s = data(rng, amp=1.0)
    K = texture_K(R.size) if textured else None
    logp = LogProb(Problem(TriCovModel(), R, y, s, "fixed", covariance="full", texture=K), 1.0)
    u = np.array([math.log(0.052), math.log(1.45), math.log(0.02)])
    M, S = dense_S(logp, u, 1.0)
    np.testing.assert_allclose(logp.loglike(u[None, :])[0], stats.multivariate_normal(M, S).logpdf(y),
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("amplitude", ["free", "fixed"])
def test_full_equals_diagonal_without_texture_and_with_a_diagonal_model_covariance(amplitude):
    rng = np.random.default_rng(7)
    y, s = data(rng, amp=1.0 if amplitude == "fixed" else 3.0)
    model = DiagVarModel()
    a0 = 1.0 if amplitude == "fixed" else 3.1
    diag = LogProb(Problem(model, R, y, s, amplitude), a0)
    tri = LogProb(Problem(model, R, y, s, amplitude, covariance="full"), a0)  # tridiagonal path, e = 0
    dense = LogProb(Problem(model, R, y, s, amplitude, covariance="full", texture=np.zeros((R.size, R.size))), a0)
    assert not diag.full and tri.full and not tri.dense and dense.dense
    u = np.column_stack([np.log(rng.uniform(0.03, 0.08, 20)), np.log(rng.uniform(1.0, 2.0, 20)),
                         np.log(rng.uniform(1e-3, 0.3, 20))])
    ll = diag.loglike(u)
    np.testing.assert_allclose(tri.loglike(u), ll, rtol=0, atol=1e-10)
    np.testing.assert_allclose(dense.loglike(u), ll, rtol=0, atol=1e-10)


def test_the_mc_model_covariance_enters_as_its_tridiagonal_form():
    mc = get_model("mc", g=0.8, n=1.4)
    r = np.geomspace(0.2, 6.0, 20)
    rsd = 0.04 * r
    theta = np.array([[0.17, 0.88]])
    M = mc.profile_and_variance(r, rsd, theta)[0][0]
    rng = np.random.default_rng(8)
    y = 2.0 * M * (1 + 0.01 * rng.standard_normal(r.size))
    s = 0.01 * y
    logp = LogProb(Problem(mc, r, y, s, "free", rsd, covariance="full"), 2.0)
    u = np.array([[math.log(0.17), math.log(0.88), math.log(0.005)]])
    C = mc.model_covariance(r, rsd, theta)[0]
    S = np.diag(s**2 + (0.005 * 2.0 * M) ** 2) + 4.0 * C
    Si = np.linalg.inv(S)
    q, b, c = y @ Si @ y, M @ Si @ y, M @ Si @ M
    ref = -0.5 * (q - b * b / c + np.linalg.slogdet(S)[1] + math.log(c) + (r.size - 1) * math.log(2 * math.pi))
    np.testing.assert_allclose(logp.loglike(u)[0], ref, rtol=1e-10)


def test_amplitude_prior_marginal_with_the_full_covariance():
    """The absolute-amplitude path (ln a sampled, Gaussian likelihood with S): integrating ln a out numerically
    (LogProb.marginal_loglike) equals a direct quadrature over a with scipy's log-normal density."""

    class Prior(str):
        median = 1.02
        sd_ln = 0.03

    rng = np.random.default_rng(9)
    y, s = data(rng, amp=1.0)
    K = texture_K(R.size)
    logp = LogProb(Problem(TriCovModel(), R, y, s, Prior("prior"), covariance="full", texture=K), 1.0)
    assert logp.p.amplitude == "fixed" and logp.p.names[-1] == "amplitude"
    u_rest = np.array([[math.log(0.05), math.log(1.5), math.log(0.01)]])
    got = logp.marginal_loglike(u_rest)[0]
    theta_u = u_rest[0, :2]

    def integrand(a):
        u = np.array([[*theta_u, math.log(a), u_rest[0, 2]]])
        ll = logp.loglike(u)[0]
        return math.exp(ll + 20.0) * stats.lognorm.pdf(a, s=Prior.sd_ln, scale=Prior.median)

    val, _ = integrate.quad(integrand, 0.8, 1.3, epsrel=1e-11, limit=200)
    np.testing.assert_allclose(got, math.log(val) - 20.0, rtol=0, atol=1e-6)
    # and the sampled amplitude scales the model's own covariance as it scales the model (a^2 C_mc)
    u = np.array([[*theta_u, math.log(1.1), u_rest[0, 2]]])
    M, d, e = logp.cov_parts(u)
    M1, var1, cov1 = TriCovModel().profile_and_covariance(R, None, np.array([[0.05, 1.5]]))
    np.testing.assert_allclose(M[0], 1.1 * M1[0], rtol=1e-12)
    np.testing.assert_allclose(e[0], 1.21 * cov1[0], rtol=1e-12)


def test_texture_input_is_checked():
    m = R.size
    prof = RadialProfile(r_mm=R, value=np.ones(m), sigma=np.ones(m), n_pixels=np.ones(m, int),
                         texture_rel_cov=np.zeros((m, m)))
    assert profile_texture(prof, m) is None  # an estimate that found nothing: the independent-bin likelihood
    bad = texture_K(m)
    bad[0, 1] += 1e-3
    with pytest.raises(InputError, match="symmetric"):
        profile_texture(RadialProfile(r_mm=R, value=np.ones(m), sigma=np.ones(m), n_pixels=np.ones(m, int),
                                      texture_rel_cov=bad), m)
    neg = -texture_K(m)
    with pytest.raises(InputError, match="positive semidefinite"):
        profile_texture(RadialProfile(r_mm=R, value=np.ones(m), sigma=np.ones(m), n_pixels=np.ones(m, int),
                                      texture_rel_cov=neg), m)
    y, s = data(np.random.default_rng(1))
    with pytest.raises(InputError, match="covariance"):
        Problem(DiagVarModel(), R, y, s, "free", covariance="banded")
    with pytest.raises(InputError, match="covariance"):
        fit_psf((R, y, s), get_model("dipole", n=1.4), covariance="dense")


def correlated_profile(rng: np.random.Generator, r: np.ndarray, K: np.ndarray, rel: float) -> RadialProfile:
    model = get_model("dipole", n=1.4)
    M = 5.0 * model.profile(r, np.array(TRUE))
    sigma = rel * M
    C = np.diag(sigma**2) + np.outer(M, M) * K
    y = M + np.linalg.cholesky(C) @ rng.standard_normal(r.size)
    return RadialProfile(r_mm=r, value=y, sigma=sigma, n_pixels=np.full(r.size, 100), texture_rel_cov=K)


@pytest.mark.slow
def test_fits_with_the_full_covariance_cover_a_correlated_error():
    """Profiles whose error is mostly a texture correlated across bins (neighbours 0.9): with the full
    covariance the fits' 95 % intervals hold the truth about as often as they should, and they say the model is
    adequate; with independent bins they are too narrow and miss far more often (the skin case)."""
    r = np.geomspace(0.2, 6.0, 24)
    K = texture_K(r.size, c0=1e-3, length=10.0)
    model = get_model("dipole", n=1.4)
    hits = {"full": 0, "diagonal": 0}
    adequate = 0
    n = 30
    for i in range(n):
        prof = correlated_profile(np.random.default_rng(100 + i), r, K, rel=0.01)
        for cov in hits:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = fit_psf(prof, model, covariance=cov, seed=i, target_ess=1500)
            assert fit.extra["covariance"] == cov
            lo, hi = fit.params["mua"]["ci95"]
            hits[cov] += int(lo <= TRUE[0] <= hi)
            if cov == "full":
                adequate += int(bool(fit.checks.adequate))
    # 95 %: 1.5 misses expected of 30; six or more has p = 0.003 for a right interval (the medians' scatter
    # matches the generalized least-squares estimator's Fisher sd, 5 % in mua here)
    assert hits["full"] >= n - 5
    assert hits["diagonal"] <= hits["full"] - 8  # independent bins: intervals 2x too narrow here
    assert adequate >= n - 3


def test_model_scaled_texture_matches_brute_force_integration():
    """texture_scale "model": S's texture part is (a_hat M)(a_hat M)' o K, a_hat the w-weighted least-squares
    amplitude at theta (w = 1 / (sigma^2 + y^2 K_kk)); the a-integral of scipy's multivariate normal with that S,
    by quadrature, against LogProb's closed form."""
    rng = np.random.default_rng(15)
    y, s = data(rng)
    K = texture_K(R.size)
    prob = Problem(TriCovModel(), R, y, s, "free", covariance="full", texture=K, texture_scale="model")
    a0 = 2.9
    logp = LogProb(prob, a0)
    assert logp.dense
    for u in ([math.log(0.05), math.log(1.5), math.log(0.01)], [math.log(0.07), math.log(1.2), math.log(0.05)]):
        u = np.array(u)
        M, S = dense_S(logp, u, a0)
        S -= np.outer(y, y) * K  # dense_S scales K by the data; here the model does
        w = 1.0 / (s * s + y * y * np.diag(K))
        a_hat = float(np.sum(w * y * M) / np.sum(w * M * M))
        S += np.outer(a_hat * M, a_hat * M) * K
        mvn = stats.multivariate_normal(mean=np.zeros(R.size), cov=S)
        peak = float(M @ np.linalg.solve(S, y) / (M @ np.linalg.solve(S, M)))
        ref = mvn.logpdf(y - peak * M)

        def f(a, M=M, mvn=mvn, ref=ref):
            return math.exp(mvn.logpdf(y - a * M) - ref)

        val, _err = integrate.quad(f, peak - 2.0, peak + 2.0, epsabs=0, epsrel=1e-12, limit=200, points=[peak])
        np.testing.assert_allclose(logp.loglike(u[None, :])[0], ref + math.log(val), rtol=0, atol=1e-8)
    with pytest.raises(InputError, match="texture_scale"):
        Problem(TriCovModel(), R, y, s, "free", covariance="full", texture=K, texture_scale="profile")


def test_data_scaled_texture_biases_the_amplitude_low_and_the_model_scaled_does_not():
    """Why fit_psf scales K by the model: y = a M (1 + t), t ~ N(0, K) (a multiplicative texture), c0 = 0.02.
    The amplitude's conditional posterior mean b/c with S = (y y') o K + diag(sigma^2) weights the bins that
    fluctuated low more (Neyman's chi-square): biased low by about the texture's relative variance; with the model
    scaling the mean over 4000 draws is a to within its standard error."""
    m = R.size
    K = texture_K(m, c0=0.02, length=1.0)
    M = get_model("dipole", n=1.4).profile(R, np.array(TRUE))
    a = 3.0
    L = np.linalg.cholesky(K)
    rng = np.random.default_rng(16)
    est: dict[str, list[float]] = {"data": [], "model": []}
    u = np.array([[math.log(TRUE[0]), math.log(TRUE[1]), math.log(1e-4)]])
    for _ in range(4000):
        y = a * M * (1.0 + L @ rng.standard_normal(m))
        s = 1e-3 * a * M
        for scale in est:
            logp = LogProb(Problem(get_model("dipole", n=1.4), R, y, s, "free", covariance="full", texture=K,
                                   texture_scale=scale), a)
            _q, b, c, _ld, ok = logp._forms(u)
            assert ok[0]
            est[scale].append(float(b[0] / c[0]))
    for scale, vals in est.items():
        v = np.array(vals)
        se = v.std() / math.sqrt(v.size)
        if scale == "data":
            assert v.mean() < a - 5 * se  # biased low
        else:
            assert abs(v.mean() - a) < 3 * se
