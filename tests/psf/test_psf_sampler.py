"""The default PSF sampler (labrig.analysis.psf_sampler, "mixture"): it samples a known analytic posterior, a
PSF fit's posterior agrees with a long chain of the earlier emcee sampler, a seed gives the same fit, and the
fit records which algorithm made it (issue 18, item 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrig.analysis import psf_fit as pf
from labrig.analysis import psf_sampler as ps
from labrig.analysis.psf_models import get_model
from labrig.errors import InputError

DIPOLE = get_model("dipole", n=1.4)


class Analytic:
    """A correlated 2-D Gaussian times a truncated exponential in a third parameter on [A, B] (the shape the
    jitter's ln s takes: rising to a soft edge, cut by its prior's bound); -inf outside the box."""

    MU = np.array([0.3, -1.0])
    COV = np.array([[0.04, -0.0475], [-0.0475, 0.0625]])  # correlation -0.95
    A, B, LAM = -9.0, -3.0, 0.8

    def __init__(self) -> None:
        self.P = np.linalg.inv(self.COV)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(u)
        z = u[:, :2] - self.MU
        out = -0.5 * np.einsum("ij,jk,ik->i", z, self.P, z) + self.LAM * u[:, 2]
        inside = (u[:, 2] > self.A) & (u[:, 2] < self.B) & np.all(np.abs(u[:, :2]) < 5, axis=1)
        return np.where(inside, out, -np.inf)

    def cdf3(self, x: np.ndarray) -> np.ndarray:
        """The third parameter's marginal CDF, (e^(l x) - e^(l A)) / (e^(l B) - e^(l A))."""
        e = np.exp(self.LAM * np.array([self.A, self.B]))
        return (np.exp(self.LAM * x) - e[0]) / (e[1] - e[0])


def _run(seed: int, target_ess: float = 4000.0):
    lp = Analytic()
    rng = np.random.default_rng(seed)
    p0 = np.column_stack([lp.MU + 0.05 * rng.standard_normal((48, 2)), rng.uniform(-5, -3.5, 48)])
    return lp, ps.sample_mixture(lp, p0, rng, max_steps=20000, fixed_steps=None, target_ess=target_ess,
                                 tau_factor=50.0, integrated_time=pf.integrated_time)


def test_mixture_sampler_recovers_an_analytic_posterior():
    lp, run = _run(3)
    assert run.converged and np.all(run.ess >= 4000)
    x = run.chain.reshape(-1, 3)
    for i in range(2):  # means within 4 Monte Carlo standard errors (sd / sqrt(ESS)), sd within 5 %
        sd = math.sqrt(lp.COV[i, i])
        assert abs(x[:, i].mean() - lp.MU[i]) < 4 * sd / math.sqrt(run.ess[i])
        assert x[:, i].std() == pytest.approx(sd, rel=0.05)
    assert np.corrcoef(x[:, 0], x[:, 1])[0, 1] == pytest.approx(-0.95, abs=0.01)
    # the truncated, skewed third parameter: its quantiles where the analytic CDF puts them
    qs = np.array([0.025, 0.16, 0.5, 0.84, 0.975])
    got = lp.cdf3(np.quantile(x[:, 2], qs))
    se = np.sqrt(qs * (1 - qs) / run.ess[2])
    assert np.all(np.abs(got - qs) < 4 * se + 1e-3)


def test_mixture_sampler_is_deterministic_per_seed():
    _, a = _run(5, target_ess=1000.0)
    _, b = _run(5, target_ess=1000.0)
    _, c = _run(6, target_ess=1000.0)
    assert a.steps == b.steps and np.array_equal(a.chain, b.chain)
    assert not (a.chain.shape == c.chain.shape and np.array_equal(a.chain, c.chain))


def _profile(seed: int = 2024):
    r = np.geomspace(0.5, 2.5, 15)
    true = 1e4 * DIPOLE.profile(r, np.array([0.01, 1.0]))
    sig = 0.05 * true + 1e-4 * true.max()
    return r, true + sig * np.random.default_rng(seed).standard_normal(r.size), sig


def test_fit_matches_a_long_chain_of_the_earlier_sampler():
    # the weakly constrained case (skewed posterior along constant mueff): medians within 0.15 posterior sd of a
    # long emcee chain, 68 % and 95 % widths within 10 %
    prof = _profile()
    ref = pf.fit_psf(prof, DIPOLE, sampler="emcee", fixed_steps=4000, seed=1, max_chain=200_000)
    new = pf.fit_psf(prof, DIPOLE, seed=7)
    assert new.converged and min(new.ess) >= pf.TARGET_ESS
    assert new.extra["ess_derived"]["mueff"] >= pf.TARGET_ESS
    for n in ("mua", "musp", "jitter"):
        u_ref, u_new = np.log(ref.chain[:, ref.param_names.index(n)]), np.log(new.chain[:, new.param_names.index(n)])
        sd = u_ref.std()
        assert abs(np.median(u_new) - np.median(u_ref)) < 0.15 * sd, n
        for lo, hi in ((15.87, 84.13), (2.5, 97.5)):
            w_ref, w_new = np.diff(np.percentile(u_ref, [lo, hi]))[0], np.diff(np.percentile(u_new, [lo, hi]))[0]
            assert w_new == pytest.approx(w_ref, rel=0.10), (n, lo)
    assert new.steps < ref.steps / 4


def test_fit_is_deterministic_and_records_its_sampler():
    prof = _profile(11)
    a, b = pf.fit_psf(prof, DIPOLE, seed=3), pf.fit_psf(prof, DIPOLE, seed=3)
    assert np.array_equal(a.chain, b.chain) and np.array_equal(a.median, b.median) and a.steps == b.steps
    assert a.extra["sampler"] == pf.sampler_version() and a.extra["sampler"].startswith(pf.SAMPLER_VERSION)
    assert pf.sampler_version(target_ess=1000) != pf.sampler_version()  # the stop is part of the name
    old = pf.fit_psf(prof, DIPOLE, seed=3, sampler="emcee")
    assert old.extra["sampler"] == pf.sampler_version("emcee") != pf.sampler_version()
    assert a.to_dict()["diagnostics"]["sampler"] == pf.sampler_version()


@pytest.mark.parametrize("kw, name", [({"sampler": "hmc"}, "sampler"), ({"move": "stretch"}, "move"),
                                      ({"target_ess": 0}, "target_ess")])
def test_bad_sampler_options_are_named(kw, name):
    with pytest.raises(InputError, match=name):
        pf.fit_psf(_profile(), DIPOLE, seed=1, **kw)
