"""Benchmark: PSF fits -- run time against error, per model and stop rule, against the truth and a long chain.

Questions: (1) for each model and stop rule, what does a fit cost and how far is it from the truth that made
the profile, so a user can choose (``--truth``, the default section); (2) how close does the
convergence-stopped emcee fit come to the posterior, next to a fixed long run and to least squares with its
covariance (the long-chain section).

Against the truth: two worlds. "dipole world": the well-constrained synthetic dipole profile below, a fresh
noise draw per repeat. "exact transport": labrig's own Monte Carlo R(r) (flux per unit area) of a semi-infinite
medium mua 0.01/mm, mus 5/mm, g 0.8 (musp 1.0/mm), n 1.4, 30 log-spaced annuli 0.1-6 mm (each given to the fit
as its area-weighted mean radius and the spread of radii in it), its own standard errors as sigma,
seed independent of the mc model's table; repeats there differ in the sampler's seed only. Models: every
registered (mua, musp) model that builds for the world (dipole, Kienle-Patterson, the mc model with g 0.8,
n 1.4, flux detection). Stop rules: emcee's convergence stop (differential-evolution and stretch moves), a
fixed 2000-step DE run, least squares with its covariance. Per row: mean time, the median's error against
the truth for mua, musp and mueff (signed, %, mean over repeats), how often the 95 % interval holds the truth,
and how many fits passed their checks (informative, adequate, identifiable; labrig.analysis.psf_fit.FitChecks).

Truth: synthetic dipole profiles (n = 1.4): "well" constrained (mua = 0.05/mm, musp = 1.5/mm, 40
log-spaced bins 0.1-8 mm, 2 % noise) and "weak" (mua = 0.01/mm, musp = 1/mm, 15 bins 0.5-2.5 mm, 5 % noise,
a skewed posterior where the Gaussian approximation of least squares is poorer). Reference posterior: one very long chain (fixed steps, many walkers). For each method and
each of mua, musp the table gives the error of the median in units of the reference posterior standard
deviation, and the widths of the 68 % and 95 % intervals relative to the reference's (1.00 = right).
Times are the mean over repeats; speed is the ratio to the fixed long run, measured in the same run.

Samplers (``--samplers``, also at the end of a full run): the default sampler ("mixture",
labrig.analysis.psf_sampler) against the earlier emcee one, interleaved in one run on dipole and mc models, well
and weakly constrained: old/new wall and CPU time, ESS per parameter, the median's error in reference sds, and
coverage over noise draws (``--sampler-coverage N``), with the load average at start and end.

Run: ``python bench/psf_fit.py [--repeats N] [--quick] [--truth | --chain | --samplers] [--case well|weak|both]
[--coverage N] [--sampler-coverage N] [--mc-photons N]``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from labrig.analysis.psf_fit import fit_psf, fit_psf_lsq
from labrig.analysis.psf_models import get_model


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="shorter reference and fixed runs (smoke test)")
    ap.add_argument("--case", choices=("well", "weak", "both"), default="both",
                    help="well: 40 bins 0.1-8 mm, 2 %% noise; weak: 15 bins 0.5-2.5 mm, 5 %% noise, low mua")
    ap.add_argument("--coverage", type=int, default=0, metavar="N",
                    help="also run N synthetic fits per noise level and print interval coverage")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--truth", action="store_true", help="only the section against the truth")
    which.add_argument("--chain", action="store_true", help="only the section against a long chain")
    which.add_argument("--likelihood", action="store_true",
                       help="only the likelihood's cost per call by covariance mode (diagonal, full: tridiagonal, "
                            "full with a texture: dense), as ratios to the diagonal in the same run")
    which.add_argument("--samplers", action="store_true",
                       help="only the old (emcee, 50 tau) against new (mixture, ESS stop) sampler section")
    ap.add_argument("--sampler-coverage", type=int, default=20, metavar="N",
                    help="noise draws per case for the samplers' coverage [20; --quick 6]")
    ap.add_argument("--mc-photons", type=int, default=400_000,
                    help="photons of the exact-transport truth profile [400000; --quick 100000]")
    args = ap.parse_args()
    if args.quick and args.sampler_coverage == 20:
        args.sampler_coverage = 6
    if args.samplers:
        bench_samplers(args)
        return 0
    if args.likelihood:
        bench_likelihood(args)
        return 0
    if not args.chain:
        bench_truth(args)
    if args.truth:
        return 0
    bench_samplers(args)
    ref_steps, fixed_steps = (6000, 3000) if args.quick else (30000, 10000)
    for case in (("well", "weak") if args.case == "both" else (args.case,)):
        bench_speed(args, ref_steps, fixed_steps, case)
    if args.coverage:
        bench_coverage(args.coverage)
    return 0


#: (mua, musp) models and the settings each needs in the exact-transport world (g 0.8, n 1.4, flux); a model
#: that does not build (not registered, no table for these settings) is left out with a note.
TRUTH_MODELS = {"dipole": {"n": 1.4}, "kienle_patterson": {"n": 1.4},
                "mc": {"n": 1.4, "g": 0.8, "detection": "flux"}}


def _truth_worlds(args: argparse.Namespace) -> list[tuple[str, np.ndarray, tuple, int]]:
    """(label, truth (mua, musp), profile or a function of the repeat giving one, noise repeats)."""
    from labrig.sim.montecarlo import Layer, simulate

    dip = get_model("dipole", n=1.4)
    truth_d = np.array([0.05, 1.5])
    r = np.geomspace(0.1, 8.0, 40)
    clean = 1e4 * dip.profile(r, truth_d)
    sig = 0.02 * clean + 1e-4 * clean.max()

    def dipole_world(k: int):
        y = clean + sig * np.random.default_rng(5000 + k).standard_normal(r.size)
        return r, y, sig

    photons = 100_000 if args.quick and args.mc_photons == 400_000 else args.mc_photons
    t0 = time.perf_counter()
    edges = np.geomspace(0.1, 6.0, 31)
    mc = simulate(Layer(mua=0.01, mus=5.0, g=0.8, n=1.4), photons=photons, seed=91, r_edges=edges)
    print(f"exact-transport truth: labrig Monte Carlo, {mc.photons} photons, {time.perf_counter() - t0:.1f} s")
    # each annulus as the fit sees a profile bin: its area-weighted mean radius and the spread of radii in it
    a, b = edges[:-1], edges[1:]
    r_mean = 2.0 / 3.0 * (b**3 - a**3) / (b**2 - a**2)
    r_sd = np.sqrt(np.clip(0.5 * (a**2 + b**2) - r_mean**2, 0.0, None))
    mc_prof = (r_mean, mc.R_r, mc.R_r_se, r_sd)
    return [("dipole world (mua 0.05, musp 1.5 /mm; 40 bins 0.1-8 mm, 2 % noise)", truth_d, dipole_world),
            ("exact transport (Monte Carlo mua 0.01, musp 1.0 /mm, g 0.8, n 1.4; 30 annuli 0.1-6 mm, MC sigma)",
             np.array([0.01, 1.0]), lambda k: mc_prof)]


def bench_truth(args: argparse.Namespace) -> None:
    """Time and error against the truth, per world, model and stop rule (module notes)."""
    import math

    from labrig.analysis.psf_models import model_names
    from labrig.errors import InputError

    models = {}
    for name, settings in TRUTH_MODELS.items():
        if name not in model_names():
            print(f"(model {name} is not registered: left out)")
            continue
        try:
            models[name] = get_model(name, **settings)
        except InputError as err:
            print(f"(model {name} {settings} does not build: {err}; left out)")
    rules = [("mixture, ESS stop (default)", lambda p, m, k: fit_psf(p, m, seed=300 + k)),
             ("convergence stop, DE", lambda p, m, k: fit_psf(p, m, seed=300 + k, sampler="emcee")),
             ("convergence stop, stretch",
              lambda p, m, k: fit_psf(p, m, seed=300 + k, sampler="emcee", move="stretch")),
             ("fixed 2000 steps, DE", lambda p, m, k: fit_psf(p, m, seed=300 + k, sampler="emcee", fixed_steps=2000)),
             ("least squares + covariance", lambda p, m, k: fit_psf_lsq(p, m))]
    repeats = 1 if args.quick else args.repeats
    for label, truth, world in _truth_worlds(args):
        mueff_t = math.sqrt(3 * truth[0] * (truth[0] + truth[1]))
        print()
        print(f"against the truth: {label}; {repeats} repeat(s) per row")
        head = (f"{'model':<17} {'stop rule':<27} {'time s':>7}  {'mua err':>8} {'musp err':>8} {'mueff err':>9}  "
                f"{'in 95 %: mua musp mueff':>23}  checks ok")
        print(head)
        print("-" * len(head))
        for mname, model in models.items():
            for rule, fn in rules:
                times, err, hit, ok = [], [], [], []
                fails: set[str] = set()
                for k in range(repeats):
                    prof = world(k)
                    t0 = time.perf_counter()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")  # said in the checks column instead
                        try:
                            f = fn(prof, model, k)
                        except InputError as e:
                            print(f"{mname:<17} {rule:<27} failed: {e}")
                            break
                    times.append(time.perf_counter() - t0)
                    if hasattr(f, "best"):  # least squares
                        est = dict(zip(f.param_names, f.best, strict=True))
                        c95 = dict(zip(f.param_names, f.ci95, strict=True))
                        mu_a, mu_s = est["mua"], est["musp"]
                        m_eff = math.sqrt(3 * mu_a * (mu_a + mu_s))
                        eff95 = (math.nan, math.nan)
                        passed = None
                        failed: list[str] = []
                    else:
                        p = f.params
                        mu_a, mu_s = p["mua"]["median"], p["musp"]["median"]
                        c95 = {n: p[n]["ci95"] for n in ("mua", "musp")}
                        m_eff = f.derived["mueff"]["median"]
                        eff95 = tuple(f.derived["mueff"]["ci95"])
                        passed = bool(f.checks.ok) if f.checks is not None else None
                        ck = f.checks
                        failed = [] if ck is None else [w for w, bad in (
                            ("inf", not ck.informative), ("adeq", ck.adequate is False),
                            ("ident", ck.identifiable is False), ("conv", not ck.converged)) if bad]
                    err.append((mu_a / truth[0] - 1, mu_s / truth[1] - 1, m_eff / mueff_t - 1))
                    hit.append((c95["mua"][0] <= truth[0] <= c95["mua"][1], c95["musp"][0] <= truth[1] <= c95["musp"][1],
                                eff95[0] <= mueff_t <= eff95[1] if math.isfinite(eff95[0]) else None))
                    ok.append(passed)
                    fails.update(failed)
                if not times:
                    continue
                e = np.mean(np.array(err), axis=0) * 100
                h = [sum(bool(x[j]) for x in hit) for j in range(3)]
                h_eff = "-" if hit[0][2] is None else str(h[2])
                oks = "-" if ok[0] is None else f"{sum(bool(x) for x in ok)}/{len(ok)}"
                if fails:
                    oks += " not " + ",".join(x for x in ("conv", "inf", "adeq", "ident") if x in fails)
                print(f"{mname:<17} {rule:<27} {np.mean(times):>7.2f}  {e[0]:>+7.1f}% {e[1]:>+7.1f}% {e[2]:>+8.1f}%  "
                      f"{h[0]:>10}/{len(hit)} {h[1]:>2}/{len(hit)} {h_eff:>3}/{len(hit)}  {oks}")
    print()
    print("err: (median / truth - 1), mean over repeats; mueff = sqrt(3 mua (mua + musp)). checks ok: fits that "
          "passed, then the checks any repeat failed (conv: converged, inf: informative, adeq: adequate, ident: "
          "mua and musp identifiable apart). A fit that fails inf or adeq has intervals not to be trusted "
          "whatever its error here; one that fails ident only: trust its mueff.")


def bench_coverage(n: int) -> None:
    """Coverage of the 68/95 % intervals of mua, musp over random truths (the calibration test, printed)."""
    import math

    model = get_model("dipole", n=1.4)
    r = np.geomspace(0.1, 8.0, 40)
    levels = [("1 % noise", 0.01, 0.0), ("5 % noise", 0.05, 0.0), ("2 % + 5 % unreported jitter", 0.02, 0.05)]
    print()
    print(f"interval coverage, {n} random truths per level (mua in [0.01, 0.3], musp in [0.5, 3] /mm, log-uniform)")
    head = f"{'level':<30} {'mua 68':>7} {'mua 95':>7} {'musp 68':>8} {'musp 95':>8} {'lsq mua 95':>11} {'s/fit':>6}"
    print(head)
    print("-" * len(head))
    tot: dict[str, list[bool]] = {k: [] for k in ("m68", "m95", "s68", "s95", "l95")}
    for li, (label, frac, jit) in enumerate(levels):
        hits: dict[str, list[bool]] = {k: [] for k in tot}
        t0 = time.perf_counter()
        for k in range(n):
            rng = np.random.default_rng(10_000 * (li + 1) + k)
            truth = np.exp([rng.uniform(math.log(0.01), math.log(0.3)), rng.uniform(math.log(0.5), math.log(3))])
            true = 5e3 * model.profile(r, truth)
            sig = frac * true + 1e-4 * true.max()
            y = true + np.sqrt(sig**2 + (jit * true) ** 2) * rng.standard_normal(r.size)
            f = fit_psf((r, y, sig), model, rng=rng)
            lq = fit_psf_lsq((r, y, sig), model)
            p = f.params
            hits["m68"].append(p["mua"]["ci68"][0] <= truth[0] <= p["mua"]["ci68"][1])
            hits["m95"].append(p["mua"]["ci95"][0] <= truth[0] <= p["mua"]["ci95"][1])
            hits["s68"].append(p["musp"]["ci68"][0] <= truth[1] <= p["musp"]["ci68"][1])
            hits["s95"].append(p["musp"]["ci95"][0] <= truth[1] <= p["musp"]["ci95"][1])
            hits["l95"].append(lq.ci95[0][0] <= truth[0] <= lq.ci95[0][1])
        dt = (time.perf_counter() - t0) / n
        for kk in tot:
            tot[kk] += hits[kk]
        print(f"{label:<30} {np.mean(hits['m68']):>7.3f} {np.mean(hits['m95']):>7.3f} {np.mean(hits['s68']):>8.3f} "
              f"{np.mean(hits['s95']):>8.3f} {np.mean(hits['l95']):>11.3f} {dt:>6.2f}")
    m = len(tot["m68"])
    print(f"{'all (n=' + str(m) + ')':<30} {np.mean(tot['m68']):>7.3f} {np.mean(tot['m95']):>7.3f} "
          f"{np.mean(tot['s68']):>8.3f} {np.mean(tot['s95']):>8.3f} {np.mean(tot['l95']):>11.3f}")
    print(f"binomial SE at n={m}: 68 % +-{math.sqrt(0.68 * 0.32 / m):.3f}, 95 % +-{math.sqrt(0.95 * 0.05 / m):.3f}")


#: the cases of the sampler comparison: (label, model name and settings, truth (mua, musp), radii, noise fraction)
SAMPLER_CASES = [
    ("dipole well", "dipole", {"n": 1.4}, (0.05, 1.5), (0.1, 8.0, 40), 0.02),
    ("dipole weak", "dipole", {"n": 1.4}, (0.01, 1.0), (0.5, 2.5, 15), 0.05),
    ("mc well", "mc", {"n": 1.4, "g": 0.8, "detection": "flux"}, (0.05, 1.5), (0.1, 8.0, 40), 0.02),
    ("mc weak", "mc", {"n": 1.4, "g": 0.8, "detection": "flux"}, (0.01, 1.0), (0.5, 2.5, 15), 0.05),
]


def bench_likelihood(args: argparse.Namespace) -> None:
    """The log-posterior's cost per call (64 walkers, the sampler's block) on a skin-like mc profile (g 0.8, n 1.4,
    40 annuli 0.15-11 mm, amplitude free) by covariance mode: "diagonal" (independent bins, the likelihood before
    the full covariance), "full" without a texture (tridiagonal: the mc model's exact covariance, one LDL' sweep)
    and "full" with a texture (dense: a Cholesky per walker), interleaved, best of rounds; ratios to the diagonal."""
    import os

    from labrig.analysis.psf_fit_problem import LogProb, Problem

    model = get_model("mc", g=0.8, n=1.4)
    r = np.geomspace(0.15, 11.0, 40)
    rsd = 0.035 * r
    truth = np.array([[0.17, 0.88]])
    M = model.profile_and_variance(r, rsd, truth)[0][0]
    rng = np.random.default_rng(0)
    y = 1e4 * M * (1 + 0.01 * rng.standard_normal(r.size))
    sig = 0.01 * y
    k = np.arange(r.size)
    K = 1.6e-3 * np.exp(-np.abs(k[:, None] - k[None, :]) / 4.0)  # the simulated skin's c(0), neighbours ~0.8
    modes = {"diagonal": LogProb(Problem(model, r, y, sig, "free", rsd), 1e4),
             "full, tridiagonal": LogProb(Problem(model, r, y, sig, "free", rsd, covariance="full"), 1e4),
             "full, texture (dense)": LogProb(Problem(model, r, y, sig, "free", rsd, covariance="full", texture=K),
                                              1e4)}
    u = np.column_stack([np.log(0.17) + 0.02 * rng.standard_normal(64), np.log(0.88) + 0.02 * rng.standard_normal(64),
                         np.log(0.01) + 0.3 * rng.standard_normal(64)])
    best = {name: np.inf for name in modes}
    n_calls = 3 if args.quick else 20
    load0 = os.getloadavg()[0]
    for _ in range(5 if args.quick else 15):
        for name, lp in modes.items():
            t0 = time.perf_counter()
            for _ in range(n_calls):
                lp(u)
            best[name] = min(best[name], (time.perf_counter() - t0) / n_calls)
    base = best["diagonal"]
    print(f"\nLikelihood per call, 64 walkers, mc model, m = {r.size} (best of rounds; load {load0:.1f} -> "
          f"{os.getloadavg()[0]:.1f})")
    print(f"{'mode':24s} {'ms/call':>8s} {'us/walker':>10s} {'x diagonal':>11s}")
    for name, t in best.items():
        print(f"{name:24s} {1e3 * t:8.3f} {1e6 * t / 64:10.2f} {t / base:11.2f}")


def bench_samplers(args: argparse.Namespace) -> None:
    """The default sampler ("mixture": labrig.analysis.psf_sampler) against the earlier one ("emcee": DE moves,
    stop at 50 tau with tau stable), interleaved in one run, per case: wall and CPU time, ESS per parameter,
    the error of the median in reference posterior sds (a long emcee chain), and interval coverage of the truth
    over noise draws. Ratios are old/new for time and new/old for ESS."""
    import math
    import os

    from labrig.analysis.psf_fit import sampler_version

    repeats = max(1, args.repeats)
    n_cov = args.sampler_coverage
    ref_steps = 4000 if args.quick else 20000
    load0 = os.getloadavg()
    print()
    print(f"samplers: new {sampler_version()} (default) against old {sampler_version('emcee')}; {repeats} "
          f"interleaved repeat(s) per case on one profile, coverage over {n_cov} noise draws; reference: emcee "
          f"{ref_steps} steps x 64 walkers; load average at start {load0[0]:.1f} {load0[1]:.1f} {load0[2]:.1f} "
          f"({os.cpu_count()} cores)")
    names = ("mua", "musp", "jitter", "mueff")
    summary = []
    for label, mname, settings, truth, (r0, r1, m), frac in SAMPLER_CASES:
        if args.case != "both" and not label.endswith(args.case):
            continue
        model = get_model(mname, **settings)
        r = np.geomspace(r0, r1, m)
        clean = 1e4 * model.profile(r, np.array(truth))
        sigma = frac * clean + 1e-4 * clean.max()

        def draw(seed: int, clean=clean, sigma=sigma, r=r):
            return r, clean + sigma * np.random.default_rng(seed).standard_normal(r.size), sigma

        prof = draw(2024)
        ref = fit_psf(prof, model, sampler="emcee", fixed_steps=ref_steps, seed=1, max_chain=400_000)
        ref_u = _log_columns(ref)
        ref_med = {n: float(np.median(v)) for n, v in ref_u.items()}
        ref_sd = {n: float(np.std(v)) for n, v in ref_u.items()}
        res: dict[str, dict[str, list]] = {k: {"wall": [], "cpu": [], "ess": [], "err": [], "steps": [], "conv": []}
                                           for k in ("emcee", "mixture")}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a ConvergenceWarning shows in the conv column
            for k in range(repeats):
                for sm in (("emcee", "mixture") if k % 2 == 0 else ("mixture", "emcee")):  # interleaved
                    t, c = time.perf_counter(), time.process_time()
                    f = fit_psf(prof, model, seed=100 + k, sampler=sm)
                    res[sm]["wall"].append(time.perf_counter() - t)
                    res[sm]["cpu"].append(time.process_time() - c)
                    res[sm]["ess"].append(_ess_columns(f))
                    u = _log_columns(f)
                    res[sm]["err"].append({n: abs(float(np.median(u[n])) - ref_med[n]) / ref_sd[n] for n in names})
                    res[sm]["steps"].append(f.steps)
                    res[sm]["conv"].append(f.converged)
            hits: dict[str, dict[str, list[bool]]] = {k: {f"{n} {lv}": [] for n in ("mua", "musp", "mueff")
                                                          for lv in ("68", "95")} for k in res}
            for j in range(n_cov):
                pj = draw(7000 + j)
                for sm in (("emcee", "mixture") if j % 2 == 0 else ("mixture", "emcee")):
                    f = fit_psf(pj, model, seed=500 + j, sampler=sm)
                    for n, tv in (("mua", truth[0]), ("musp", truth[1]),
                                  ("mueff", math.sqrt(3 * truth[0] * (truth[0] + truth[1])))):
                        p = f.derived[n] if n == "mueff" else f.params[n]
                        for lv in ("68", "95"):
                            lo, hi = p["ci" + lv]
                            hits[sm][f"{n} {lv}"].append(bool(lo <= tv <= hi))
        print()
        print(f"{label}: {mname} {settings}, truth mua {truth[0]}, musp {truth[1]} /mm, {m} bins {r0:g}-{r1:g} mm, "
              f"{frac:.0%} noise; reference sd (ln): " + ", ".join(f"{n} {ref_sd[n]:.3g}" for n in names))
        head = (f"  {'sampler':<8} {'wall s':>7} {'cpu s':>6} {'steps':>6}  " + " ".join(f"{'ess ' + n:>11}" for n in names)
                + "  " + " ".join(f"{'err ' + n:>10}" for n in names) + "  conv  " + "  ".join(
                    f"{'cov ' + n:>9}" for n in ("mua", "musp", "mueff")))
        print(head)
        for sm in ("emcee", "mixture"):
            d = res[sm]
            ess = {n: float(np.mean([e[n] for e in d["ess"]])) for n in names}
            err = {n: float(np.sqrt(np.mean([e[n] ** 2 for e in d["err"]]))) for n in names}  # RMS over repeats
            cov = " ".join(f"{np.mean(hits[sm][n + ' 68']) if n_cov else math.nan:>4.2f}/"
                           f"{np.mean(hits[sm][n + ' 95']) if n_cov else math.nan:<4.2f}" for n in ("mua", "musp", "mueff"))
            print(f"  {sm:<8} {np.mean(d['wall']):>7.3f} {np.mean(d['cpu']):>6.3f} {np.mean(d['steps']):>6.0f}  "
                  + " ".join(f"{ess[n]:>11.0f}" for n in names) + "  " + " ".join(f"{err[n]:>10.3f}" for n in names)
                  + f"  {sum(d['conv'])}/{len(d['conv'])}  " + cov)
        o, nw = res["emcee"], res["mixture"]
        ratio_w = float(np.mean(o["wall"]) / np.mean(nw["wall"]))
        ratio_c = float(np.mean(o["cpu"]) / np.mean(nw["cpu"]))
        ess_r = {n: float(np.mean([e[n] for e in nw["ess"]]) / np.mean([e[n] for e in o["ess"]])) for n in names}
        print(f"  ratio old/new time: wall {ratio_w:.2f}x, cpu {ratio_c:.2f}x; ESS new/old: "
              + ", ".join(f"{n} {ess_r[n]:.2f}" for n in names))
        summary.append((label, ratio_w, ratio_c, min(ess_r.values())))
    load1 = os.getloadavg()
    print()
    print("summary (old/new time; min over parameters of ESS new/old): " + "; ".join(
        f"{lb}: wall {w:.2f}x, cpu {c:.2f}x, ESS {e:.2f}" for lb, w, c, e in summary))
    print(f"load average at end {load1[0]:.1f} {load1[1]:.1f} {load1[2]:.1f}. ess: N * steps / tau of the kept chain "
          "(mueff: its own tau; the old sampler's from its thinned chain's batch means, see _ess_columns); err: "
          "|median - reference median| / reference sd in ln, RMS over repeats; cov: fraction of noise draws whose "
          "68 %/95 % interval holds the truth.")


def _log_columns(f) -> dict[str, np.ndarray]:
    """ln of mua, musp, jitter and mueff over a fit's chain."""
    mua, musp = f.chain[:, f.param_names.index("mua")], f.chain[:, f.param_names.index("musp")]
    return {"mua": np.log(mua), "musp": np.log(musp), "jitter": np.log(f.chain[:, f.param_names.index("jitter")]),
            "mueff": 0.5 * np.log(3 * mua * (mua + musp))}


def _ess_columns(f) -> dict[str, float]:
    """ESS of mua, musp, jitter (the fit's own, per sampled parameter) and mueff: the fit's own where its sampler
    reports it, else estimated as the fit's ESS of the sampled parameter with the longest tau (mueff is a function
    of ln mua and ln musp: its tau is not longer than theirs for these near-linear posteriors)."""
    idx = {n: f.param_names.index(n) for n in ("mua", "musp")}
    e = {"mua": f.ess[idx["mua"]], "musp": f.ess[idx["musp"]], "jitter": f.ess[-1]}
    e["mueff"] = float(f.extra.get("ess_derived", {}).get("mueff", min(e["mua"], e["musp"])))
    return e


def bench_speed(args: argparse.Namespace, ref_steps: int, fixed_steps: int, case: str) -> None:
    model = get_model("dipole", n=1.4)
    if case == "well":
        truth, r, frac = np.array([0.05, 1.5]), np.geomspace(0.1, 8.0, 40), 0.02
    else:
        truth, r, frac = np.array([0.01, 1.0]), np.geomspace(0.5, 2.5, 15), 0.05
    rng = np.random.default_rng(2024)
    true = 1e4 * model.profile(r, truth)
    sigma = frac * true + 1e-4 * true.max()
    y = true + sigma * rng.standard_normal(r.size)
    prof = (r, y, sigma)
    names = ("mua", "musp")

    t0 = time.perf_counter()
    ref = fit_psf(prof, model, sampler="emcee", fixed_steps=ref_steps, nwalkers=64, seed=1, max_chain=200_000)
    t_ref = time.perf_counter() - t0
    ref_sd = {n: float(np.std(ref.chain[:, i])) for i, n in enumerate(names)}
    ref_w68 = {n: float(np.diff(ref.params[n]["ci68"])[0]) for n in names}
    ref_w95 = {n: float(np.diff(ref.params[n]["ci95"])[0]) for n in names}

    def score(params: dict[str, dict[str, list[float] | float]]) -> dict[str, tuple[float, float, float]]:
        out = {}
        for n in names:
            p = params[n]
            med = float(p["median"])  # type: ignore[arg-type]
            w68 = float(np.diff(p["ci68"])[0])  # type: ignore[arg-type]
            w95 = float(np.diff(p["ci95"])[0])  # type: ignore[arg-type]
            out[n] = (abs(med - ref.params[n]["median"]) / ref_sd[n], w68 / ref_w68[n], w95 / ref_w95[n])
        return out

    rows: list[tuple[str, float, dict[str, tuple[float, float, float]], str]] = []

    def run(label: str, fn) -> None:
        times, scores, notes = [], [], []
        for k in range(args.repeats):
            t = time.perf_counter()
            params, note = fn(k)
            times.append(time.perf_counter() - t)
            scores.append(score(params))
            notes.append(note)
        mean = {n: tuple(float(np.mean([s[n][j] for s in scores])) for j in range(3)) for n in names}
        rows.append((label, float(np.mean(times)), mean, notes[-1]))  # type: ignore[arg-type]

    def conv(k: int, move: str = "de", sampler: str = "emcee"):
        f = fit_psf(prof, model, seed=100 + k, move=move, sampler=sampler)
        return f.params, f"steps {f.steps}, tau {max(f.tau):.1f}, acc {f.acceptance_fraction:.2f}, " \
                         f"ess {min(f.ess):.0f}, converged {f.converged}"

    def fixed(k: int):
        f = fit_psf(prof, model, seed=200 + k, sampler="emcee", fixed_steps=fixed_steps)
        return f.params, f"steps {f.steps}, tau {max(f.tau):.1f}, ess {min(f.ess):.0f}"

    def lsq(k: int):
        f = fit_psf_lsq(prof, model)
        params = {n: {"median": float(f.best[i]), "ci68": list(f.ci68[i]), "ci95": list(f.ci95[i])}
                  for i, n in enumerate(names)}
        return params, f"chi2/dof {f.chi2 / f.dof:.2f} (log-normal intervals, no jitter term)"

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a ConvergenceWarning here is a benchmark failure
        run("mixture, ESS stop (default)", lambda k: conv(k, sampler="mixture"))
        run("emcee, convergence stop (DE)", conv)
        run("emcee, convergence stop (stretch)", lambda k: conv(k, "stretch"))
        run(f"emcee, fixed {fixed_steps} steps (DE)", fixed)
        run("least squares + covariance", lsq)

    t_fixed = next(t for label, t, _, _ in rows if label.startswith("emcee, fixed"))
    print()
    print(f"PSF fit benchmark ({case}-constrained): dipole n=1.4, truth mua={truth[0]}, musp={truth[1]} /mm, "
          f"{r.size} bins {r[0]:g}-{r[-1]:g} mm, {frac:.0%} noise")
    print(f"reference: {ref_steps} steps x {ref.nwalkers} walkers, {t_ref:.1f} s; posterior sd "
          f"mua {ref_sd['mua']:.2e}, musp {ref_sd['musp']:.2e}; repeats per method: {args.repeats}")
    print()
    head = f"{'method':<36} {'time s':>8} {'speed':>7}  " + "  ".join(
        f"{n + ' |dmed|/sd':>14} {'w68':>5} {'w95':>5}" for n in names)
    print(head)
    print("-" * len(head))
    for label, t, sc, _ in rows:
        cells = "  ".join(f"{sc[n][0]:>14.3f} {sc[n][1]:>5.2f} {sc[n][2]:>5.2f}" for n in names)
        print(f"{label:<36} {t:>8.3f} {t_fixed / t:>6.1f}x  {cells}")
    print()
    for label, _, _, note in rows:
        print(f"  {label}: {note}")


if __name__ == "__main__":
    raise SystemExit(main())
