"""The default sampler of :func:`labrig.analysis.psf_fit.fit_psf` ("mixture", :data:`SAMPLER_VERSION`): an
ensemble of walkers moved by a mixture of two Metropolis-Hastings kernels, each of which leaves the posterior
invariant, with a burn-in judged by the chain and a stop on the effective sample size.

1. Burn-in: differential-evolution steps (ter Braak 2006, red-blue halves as in emcee's ``DEMove``) from the
   least-squares ball, in blocks of ``BLOCK`` steps, until the ensemble has settled: the mean log-posterior of a
   block is within two standard errors of the previous block's and every parameter's spread across the walkers
   changed by less than ``SPREAD_RTOL`` (at least three blocks).
2. Adaptation: a proposal density is fitted to the burn-in samples: a mixture of ``COMPONENTS`` multivariate
   Student-t densities (EM on Gaussians, then t kernels with ``DF`` degrees of freedom, covariances widened by
   ``WIDEN``) plus a defensive t component over the whole sample (weight ``DEFENSIVE``, twice the spread) so the
   ratio posterior/proposal stays bounded in the tails. ``ADAPT_ROUNDS`` short runs of the kernel refit it from
   their own samples; their steps are burn-in too.
3. Sampling: each step is, with probability ``P_DE``, a differential-evolution step of the ensemble, else an
   independence Metropolis-Hastings step of every walker (proposal drawn from the fitted density, accepted with
   min(1, pi(x') q(x) / (pi(x) q(x'))); Tierney 1994, eq. 2.4). Independence proposals do not depend on the
   walkers' states, so a whole block of them is evaluated in one vectorized call of the log-posterior (the
   per-call work of the model, paid once per block instead of once per step); the differential-evolution steps
   move walkers that sit where the proposal is thin.
4. Stop: every ``BLOCK`` steps, once the last estimate allows the stop to be near, the integrated
   autocorrelation time tau of each sampled parameter (and of ln mueff for models with mua and musp, a reported
   quantity) is estimated on the sampling steps; the chain
   has converged when it is longer than ``tau_factor`` max tau (the estimate is then reliable; emcee's rule) and
   every effective sample size ``nwalkers * steps / tau`` is at least ``target_ess``.
   Where tau comes out far above what the acceptance rate predicts for an independence sampler
   ((2 - a) / a), walkers are stuck in a region the proposal misses (a heavy tail): the proposal is refitted
   to the chain so far, which holds those walkers, and the count starts again (at most ``MAX_REFITS`` times;
   the steps before the last refit are discarded, so the kept chain is one fixed kernel's).

The adaptation ends before the kept chain starts, so the kept chain is an ordinary Markov chain with a fixed
kernel that leaves the posterior invariant (both kernels do, so their random mixture does). Everything is drawn
from one numpy Generator: a seed gives the same chain on the same machine and thread count.

References: C. J. F. ter Braak, Stat. Comput. 16:239 (2006) (DE-MC); L. Tierney, Ann. Stat. 22:1701 (1994)
(independence Metropolis-Hastings); T. Hesterberg, Technometrics 37:185 (1995) (defensive mixtures);
A. D. Sokal, "Monte Carlo methods in statistical mechanics" (1996) (the automatic window of tau).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.special import gammaln

#: Names the algorithm (and its settings below) in every fit it makes (``PSFFit.extra["sampler"]``) and must enter
#: an archived fit's fingerprint, so that a fit made by another algorithm is not taken for one of this.
SAMPLER_VERSION = "mixture-2"

BLOCK = 20  # steps per burn-in block, per adaptation round and between stop checks
MIN_BURN_BLOCKS = 3
SPREAD_RTOL = 0.1  # burn-in ends when every parameter's spread across walkers changed by less than this
COMPONENTS = 5  # t components of the fitted proposal (plus the defensive one)
DF = 5.0  # degrees of freedom of the proposal's t components
WIDEN = 1.2  # covariance factor of the fitted components
DEFENSIVE = 0.1  # weight of the defensive component (the whole sample's covariance times 4)
ADAPT_ROUNDS = 2
P_DE = 0.2  # probability that a sampling step is a differential-evolution step
STUCK_FACTOR = 3.0  # tau above this times (2 - a)/a: walkers stuck where the proposal is thin; refit
MAX_REFITS = 2
MIN_STEPS = 4 * BLOCK  # the fewest steps a run may be given (max_steps, fixed_steps)


EM_POINTS = 1500  # at most this many samples (an even stride through them) to fit the proposal to
EM_ITERS = 20


def _logsumexp_rows(a: np.ndarray) -> np.ndarray:
    m = np.max(a, axis=1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return (m + np.log(np.sum(np.exp(a - m), axis=1, keepdims=True)))[:, 0]


class TMixture:
    """A mixture of multivariate Student-t densities with one number of degrees of freedom."""

    def __init__(self, weights: np.ndarray, means: np.ndarray, covs: np.ndarray, df: float) -> None:
        self.w = np.asarray(weights, dtype=float)
        self.mu = np.asarray(means, dtype=float)
        self.df = float(df)
        self.d = self.mu.shape[1]
        self.L = np.linalg.cholesky(np.asarray(covs, dtype=float))
        self.Li = np.linalg.inv(self.L)
        logdet = 2.0 * np.sum(np.log(np.diagonal(self.L, axis1=1, axis2=2)), axis=1)
        nu, d = self.df, self.d
        # multivariate t log density constant (e.g. Kotz & Nadarajah 2004, eq. 1.1), with the mixture weight
        self.c = (gammaln(0.5 * (nu + d)) - gammaln(0.5 * nu) - 0.5 * d * math.log(nu * math.pi) - 0.5 * logdet
                  + np.log(self.w))

    def logpdf(self, x: np.ndarray) -> np.ndarray:
        nu, d = self.df, self.d
        lk = np.empty((x.shape[0], self.w.size))
        for j in range(self.w.size):
            z = (x - self.mu[j]) @ self.Li[j].T
            lk[:, j] = self.c[j] - 0.5 * (nu + d) * np.log1p(np.einsum("ij,ij->i", z, z) / nu)
        return _logsumexp_rows(lk)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        k = rng.choice(self.w.size, size=n, p=self.w)
        z = rng.standard_normal((n, self.d))
        g = np.sqrt(self.df / rng.chisquare(self.df, n))
        return self.mu[k] + np.einsum("nij,nj->ni", self.L[k], z) * g[:, None]


def gaussian_mixture_em(x: np.ndarray, k: int, iters: int = EM_ITERS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights (k,), means (k, d), covariances (k, d, d) of a Gaussian mixture fitted to x (n, d) by EM
    (Dempster, Laird & Rubin 1977), started deterministically from k equal slices along the principal axis."""
    n, d = x.shape
    m = x.mean(axis=0)
    C = np.atleast_2d(np.cov(x, rowvar=False))
    reg = 1e-3 * np.diag(np.diag(C)) + 1e-12 * np.eye(d)
    if k == 1 or n < 10 * k * d:
        return np.ones(1), m[None, :], (C + reg)[None]
    axis = np.linalg.eigh(C)[1][:, -1]
    rank = np.argsort(np.argsort((x - m) @ axis))
    R = np.eye(k)[np.minimum(rank * k // n, k - 1)]
    mu = np.empty((k, d))
    cov = np.empty((k, d, d))
    for _ in range(iters):
        nk = R.sum(axis=0) + 1e-12
        mu = (R.T @ x) / nk[:, None]
        lk = np.empty((n, k))
        for j in range(k):
            xc = x - mu[j]
            cov[j] = (xc * R[:, j, None]).T @ xc / nk[j] + reg
            L = np.linalg.cholesky(cov[j])
            z = xc @ np.linalg.inv(L).T
            lk[:, j] = -0.5 * np.einsum("ij,ij->i", z, z) - np.sum(np.log(np.diag(L))) + math.log(nk[j] / n)
        R = np.exp(lk - _logsumexp_rows(lk)[:, None])
    nk = R.sum(axis=0)
    return nk / nk.sum(), mu, cov


def fit_proposal(x: np.ndarray) -> TMixture:
    """The independence proposal fitted to samples x (n, d) (module notes, 2)."""
    if x.shape[0] > EM_POINTS:  # an even stride: deterministic, and the samples are correlated in order anyway
        x = x[np.linspace(0, x.shape[0] - 1, EM_POINTS).astype(int)]
    w, mu, cov = gaussian_mixture_em(x, COMPONENTS)
    C = np.atleast_2d(np.cov(x, rowvar=False)) + 1e-12 * np.eye(x.shape[1])
    return TMixture(np.concatenate([(1.0 - DEFENSIVE) * w, [DEFENSIVE]]), np.vstack([mu, x.mean(axis=0)[None]]),
                    np.concatenate([WIDEN * cov, 4.0 * C[None]]), DF)


def de_step(x: np.ndarray, lp: np.ndarray, logp: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
            gamma0: float) -> np.ndarray:
    """One differential-evolution step of the ensemble in place (red-blue halves; emcee's DEMove: gamma
    2.38/sqrt(2 d) with a 1e-5 jitter); returns which walkers moved."""
    n = x.shape[0]
    perm = rng.permutation(n)
    halves = (perm[: n // 2], perm[n // 2:])
    moved = np.zeros(n, dtype=bool)
    for h in (0, 1):
        S, C = halves[h], halves[1 - h]
        j = rng.integers(0, C.size, S.size)
        k = rng.integers(0, C.size - 1, S.size)
        k = k + (k >= j)  # two distinct walkers of the other half
        g = gamma0 * (1.0 + 1e-5 * rng.standard_normal((S.size, 1)))
        prop = x[S] + g * (x[C[j]] - x[C[k]])
        plp = logp(prop)
        ok = np.log(rng.random(S.size)) < plp - lp[S]
        x[S[ok]] = prop[ok]
        lp[S[ok]] = plp[ok]
        moved[S[ok]] = True
    return moved


def mixed_steps(x: np.ndarray, lp: np.ndarray, q: TMixture, logp: Callable[[np.ndarray], np.ndarray],
                rng: np.random.Generator, nsteps: int, gamma0: float, out: np.ndarray) -> int:
    """``nsteps`` steps of the sampling kernel (module notes, 3) in place, states written to out (nsteps, n, d);
    returns the number of accepted moves."""
    n, d = x.shape
    lq = q.logpdf(x)
    is_de = rng.random(nsteps) < P_DE
    ni = int(np.sum(~is_de))
    prop = q.sample(ni * n, rng)
    plp = logp(prop).reshape(ni, n)  # one vectorized call for the whole block's independence proposals
    plq = q.logpdf(prop).reshape(ni, n)
    prop = prop.reshape(ni, n, d)
    lu = np.log(rng.random((ni, n)))
    accepted = 0
    i = 0
    for t in range(nsteps):
        if is_de[t]:
            a = de_step(x, lp, logp, rng, gamma0)
            if a.any():
                lq[a] = q.logpdf(x[a])
        else:
            a = lu[i] < (plp[i] - lp) - (plq[i] - lq)
            x[a] = prop[i, a]
            lp[a] = plp[i, a]
            lq[a] = plq[i, a]
            i += 1
        accepted += int(a.sum())
        out[t] = x
    return accepted


@dataclass
class MixtureRun:
    """What :func:`sample_mixture` returns: the kept chain (steps, walkers, d), its tau and ESS per sampled
    parameter (and of the extra reported quantities), the steps spent in all, the burn-in (burn-in,
    adaptation and discarded segments), the acceptance fraction of the kept chain and whether it converged."""

    chain: np.ndarray
    tau: np.ndarray
    ess: np.ndarray
    tau_extra: dict[str, float]
    ess_extra: dict[str, float]
    steps: int
    burn: int
    acceptance: float
    converged: bool
    refits: int
    notes: dict[str, Any] = field(default_factory=dict)


def sample_mixture(logp: Callable[[np.ndarray], np.ndarray], p0: np.ndarray, rng: np.random.Generator, *,
                   max_steps: int, fixed_steps: int | None, target_ess: float, tau_factor: float,
                   integrated_time: Callable[[np.ndarray], np.ndarray],
                   extra: Callable[[np.ndarray], dict[str, np.ndarray]] | None = None,
                   min_steps: int = 0) -> MixtureRun:
    """Run the sampler of the module notes from the walkers p0 (n, d) inside the prior.

    ``max_steps`` caps all steps (burn-in included); ``fixed_steps`` runs exactly that many steps in all (the
    sampling steps are what is left after the burn-in and adaptation, which then take at most half of them),
    judged at the end by the same rule. ``extra`` maps a chain (steps, n, d) to further reported quantities
    (steps, n) whose tau and ESS enter the stop; the run never stops before ``min_steps`` steps in all."""
    n, d = p0.shape
    gamma0 = 2.38 / math.sqrt(2.0 * d)
    budget = fixed_steps if fixed_steps is not None else max_steps
    burn_cap = max(BLOCK, budget // 2) if fixed_steps is not None else max(BLOCK, min(budget // 2, 5000))
    x = p0.copy()
    lp = logp(x)

    # 1. burn-in judged by the chain
    burn = np.empty((burn_cap, n, d))
    lp_b = np.empty((burn_cap, n))
    nb = 0
    prev: tuple[float, float, np.ndarray] | None = None
    while nb + BLOCK <= burn_cap:
        for _ in range(BLOCK):
            de_step(x, lp, logp, rng, gamma0)
            burn[nb], lp_b[nb] = x, lp
            nb += 1
        wm = lp_b[nb - BLOCK:nb].mean(axis=0)
        cur = (float(wm.mean()), float(wm.var(ddof=1)) / n, burn[nb - BLOCK:nb].std(axis=(0, 1)))
        if (prev is not None and nb >= MIN_BURN_BLOCKS * BLOCK
                and abs(cur[0] - prev[0]) < 2.0 * math.sqrt(cur[1] + prev[1])
                and np.all(np.abs(cur[2] / np.maximum(prev[2], 1e-300) - 1.0) < SPREAD_RTOL)):
            break
        prev = cur
    steps = nb
    xs = burn[nb // 2:nb].reshape(-1, d)

    # 2. adaptation
    q = fit_proposal(xs)
    block = np.empty((BLOCK, n, d))
    for r in range(ADAPT_ROUNDS):
        if steps + BLOCK > (budget if fixed_steps is None else budget // 2 + BLOCK):
            break
        mixed_steps(x, lp, q, logp, rng, BLOCK, gamma0, block)
        steps += BLOCK
        new = block.reshape(-1, d)
        xs = np.concatenate([xs, new]) if r == 0 else np.concatenate([xs[-new.shape[0]:], new])
        q = fit_proposal(xs)

    # 3. sampling, 4. stop
    room = budget - steps
    chain = np.empty((max(room, 0), n, d))
    kept = 0
    accepted = 0
    refits = 0
    discarded = 0
    tau = np.full(d, np.inf)
    ess = np.zeros(d)
    tau_x: dict[str, float] = {}
    ess_x: dict[str, float] = {}
    converged = False

    def judge(c: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, float], dict[str, float], bool]:
        t = integrated_time(c)
        e = c.shape[0] * c.shape[1] / t
        tx: dict[str, float] = {}
        ex: dict[str, float] = {}
        allt = list(t)
        alle = list(e)
        if extra is not None:
            for name, v in extra(c).items():
                tv = float(integrated_time(v[:, :, None])[0])
                tx[name], ex[name] = tv, c.shape[0] * c.shape[1] / tv
                allt.append(tv)
                alle.append(ex[name])
        ok = bool(np.all(np.isfinite(allt)) and c.shape[0] > tau_factor * max(allt) and min(alle) >= target_ess)
        return t, e, tx, ex, ok

    next_check = 2 * BLOCK
    while kept < room:
        m = min(BLOCK, room - kept)
        accepted += mixed_steps(x, lp, q, logp, rng, m, gamma0, chain[kept:kept + m])
        kept += m
        steps += m
        if kept < room and (fixed_steps is not None or kept < next_check):
            continue  # no check can pass yet (the last tau says how long the chain must be): spare the FFTs
        tau, ess, tau_x, ess_x, converged = judge(chain[:kept])
        tmax = max([float(np.max(tau)), *tau_x.values()])
        if math.isfinite(tmax):  # the ESS and length the stop needs, at this tau; checked again a little before
            need = max(tau_factor * tmax, target_ess * tmax / n)
            next_check = max(kept + BLOCK, int(0.9 * need))
        if converged and fixed_steps is None and steps >= min_steps:
            break
        acc = accepted / max(1, kept * n)
        expect = (2.0 - acc) / max(acc, 1e-3)  # tau of an independence sampler accepting a fraction acc
        if (fixed_steps is None and refits < MAX_REFITS and kept >= 2 * BLOCK
                and np.all(np.isfinite(tau)) and float(np.max(tau)) > STUCK_FACTOR * expect):
            # walkers stuck where the proposal is thin: refit it to the chain (which holds them), count anew
            q = fit_proposal(chain[:kept].reshape(-1, d))
            discarded += kept
            room -= kept
            chain = np.empty((max(room, 0), n, d))
            kept = 0
            accepted = 0
            refits += 1
            next_check = 2 * BLOCK
    if kept == 0:  # nothing left for sampling (a tiny cap): the last burn-in block stands in, unconverged
        chain = burn[max(0, nb - BLOCK):nb].copy()
        kept = chain.shape[0]
        tau, ess, tau_x, ess_x, _ = judge(chain)
        converged = False
    elif not (fixed_steps is None and converged):
        tau, ess, tau_x, ess_x, converged = judge(chain[:kept])
    return MixtureRun(chain=chain[:kept], tau=tau, ess=ess, tau_extra=tau_x, ess_extra=ess_x, steps=int(steps),
                      burn=int(steps - kept), acceptance=float(accepted / max(1, kept * n)),
                      converged=bool(converged), refits=refits,
                      notes={"burn_in": int(nb), "discarded": int(discarded)})
