"""How fast is the exact-transport PSF model in a fit, and how far are the diffusion models from it?

Prints, for the ``mc`` model (analysis/psf_mc.py) beside the dipole and Kienle-Patterson:

1. the time of one log-likelihood evaluation of fit_psf (its vectorized log-posterior), for one parameter
   vector and per vector in a batch of 32 (what the ensemble sampler asks for: half the walkers), on a
   40-bin profile with bin spreads (the mc model then integrates each bin's annulus and returns its MC
   variance);
2. the effective sample size of the table where mua L* is large (rho = mua/musp from 0.01 to 1);
3. on the issue's medium (mua 0.01, musp 1.0 /mm, g 0.9, n 1.4), the ratio of each diffusion model and
   of the camera's view to exact transport (flux), at radii from 0.1 to 6 mm.

    python bench/psf_mc_model.py
"""

from __future__ import annotations

import math
import time

import numpy as np

from labrig.analysis.psf_fit_problem import LogProb as _LogProb
from labrig.analysis.psf_fit_problem import Problem as _Problem
from labrig.analysis.psf_models import get_model


def _per_call(fn, reps: int) -> float:
    fn()
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def timing() -> None:
    r = np.geomspace(0.1, 6.0, 40)
    rsd = 0.03 * r
    truth = np.array([0.02, 1.2])
    y = get_model("mc", g=0.8, n=1.4).profile(r, truth)
    s = 0.02 * y
    print("1. one log-likelihood evaluation (40 bins, bin spreads given), microseconds")
    print(f"   {'model':18s} {'one vector':>11s} {'per vector of 32':>17s}")
    rng = np.random.default_rng(0)
    for name, settings in (("dipole", {"n": 1.4}), ("kienle_patterson", {"n": 1.4}),
                           ("mc", {"g": 0.8, "n": 1.4})):
        prob = _Problem(get_model(name, **settings), r, y, s, "free", rsd)
        lp = _LogProb(prob, 1.0)
        u1 = np.concatenate([np.log(truth), [math.log(0.01)]])[None, :]
        u32 = u1 + rng.normal(0, 0.05, (32, 3))
        one = _per_call(lambda lp=lp, u=u1: lp(u), 300)
        many = _per_call(lambda lp=lp, u=u32: lp(u), 100) / 32
        print(f"   {name:18s} {one * 1e6:11.0f} {many * 1e6:17.1f}")


def ess() -> None:
    print("2. effective sample size of the fit table's bins (g 0.8, n 1.4, musp 1 /mm)")
    m = get_model("mc", g=0.8, n=1.4, detection="flux")
    r = np.array([0.1, 0.5, 1.0, 3.0, 6.0, 10.0])
    print("   rho \\ r_mm " + " ".join(f"{x:>8g}" for x in r))
    for rho in (0.01, 0.03, 0.1, 0.3, 1.0):
        e = m.effective_sample_size(r, [rho, 1.0])
        print(f"   {rho:10g}  " + " ".join(f"{v:8.0f}" for v in e))


def diffusion_vs_transport() -> None:
    print("3. mua 0.01, musp 1.0 /mm, g 0.9, n 1.4: model / exact transport (flux)")
    th = np.array([0.01, 1.0])
    try:
        mc = get_model("mc", g=0.9, n=1.4, detection="flux")
        cam = get_model("mc", g=0.9, n=1.4, detection="camera")
    except Exception as err:  # a missing table is reported, not fatal
        print(f"   skipped: {err}")
        return
    r = np.array([0.1, 0.3, 0.5, 1.0, 2.0, 4.0, 6.0])
    ref = mc.profile(r, th)
    print("   r_mm            " + " ".join(f"{x:>7g}" for x in r))
    for label, vals in (("dipole", get_model("dipole", n=1.4).profile(r, th)),
                        ("kienle_patterson", get_model("kienle_patterson", n=1.4).profile(r, th)),
                        ("camera view", cam.profile(r, th))):
        print(f"   {label:16s} " + " ".join(f"{v:7.3f}" for v in vals / ref))
    print(f"   totals: exact {mc.total(th):.4f}, dipole {get_model('dipole', n=1.4).total(th):.4f}, "
          f"KP {get_model('kienle_patterson', n=1.4).total(th):.4f}")


if __name__ == "__main__":
    timing()
    ess()
    diffusion_vs_transport()
