"""Benchmark: what the white standard's absolute calibration buys the PSF fits, with its error in a prior (issue 15,
item 6).

Question: with the profile made absolute by the laser spot on the white standard (labrig.psf_absolute), how often
do the 95 % and 68 % intervals of mu_a and mu_s' hold the truth, and how wide are they, when the amplitude is
free (the shape alone), fixed at 1 (the calibration taken as exact) or given the log-normal prior of the
calibration's own error (the white capture's noise, the flat's, the power readings' scatter, the reflectance's
stated sd)? The target: the prior keeps the coverage near nominal while narrowing the intervals.

Two parts.

* ``synthetic`` (fast, exact model): the dipole's R(r) (mu_a 0.02, mu_s' 1.0 /mm, n 1.4; 30 bins from 0.3 to 8 mm,
  1 % noise per bin) times an amplitude error A = exp(e), e ~ N(0, sd_cal^2) drawn per replicate, the "calibration"
  the fit is told to trust; fitted free, fixed and with the prior sd_cal. Here the model is exact and the
  amplitude error is the stated one, so any miss of the prior mode is the method's.
* ``rig`` (the simulated rig end to end, as bench/psf_coverage.py captures it: a small world per seed, the white
  reference, the green spot on the white standard at 0.02 mW and on each phantom at 2 mW): the session fitted
  with the exact-transport mc model (g 0.6, n 1.41) on the absolute profile, through
  labrig.psf_archive.fit_session (amplitude fixed; with the prior, white_reflectance_sd 0: the simulated
  standard's reflectance is exact) and fit_psf on the archived absolute profile with a free amplitude. Per seed,
  it also checks the prior's width itself: the incident rate's scatter over seeds (the world's laser and camera do
  not change with the seed) against the propagated sd.

The rig's coverage over seeds on one (sample, line) is conditional on the mc tables' fixed error (docs/physics.md
section 15: the world's and the fit's tables differ, the same in every seed; the sd_s/sd column says how much the
seeds redraw): vary the samples and lines for a rate.

Run: ``python bench/psf_amplitude.py`` (synthetic 12 replicates, rig 3 seeds of phantom_0.5: a few minutes on two
shared cores); more: ``python bench/psf_amplitude.py --reps 200 --seeds 20 --lines red,green,blue --samples
phantom_0.5,phantom_0.2,phantom_0.15,phantom_0.1,phantom_0.05 --json amplitude.json`` (hours). ``--part
synthetic`` or ``--part rig`` runs one. How the fitted values move with the assumed g and n is
``python bench/psf_coverage.py --seeds 1 --sensitivity`` (docs/physics.md section 15, "Assumed g and n").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import psf_coverage as cov  # the rig's capture and the coverage table, shared

MODES = ("free", "fixed", "prior")
PARAMS = ("mua", "musp")
SYN_THETA = (0.02, 1.0)  # mu_a, mu_s' (1/mm) of the synthetic profiles
PHANTOM_OPTICS = {"g": 0.6, "n": 1.41}  # the simulated phantoms' (labrig.ui.demo.SAMPLE_OPTICS["phantom"])


def _row(mode: str, kind: str, sample: str, channel: str, fit: Any, truth: dict[str, float], **extra: Any) -> list:
    out = []
    for q in PARAMS:
        p = fit.params[q]
        out.append({"model": mode, "kind": kind, "sample": sample, "channel": channel, "param": q,
                    "median": p["median"], "ci95": list(p["ci95"]), "ci68": list(p["ci68"]), "truth": truth[q],
                    "checks_ok": bool(fit.checks.ok) if fit.checks is not None else True, **extra})
    return out


def synthetic(reps: int, sd_cal: float, *, seed: int = 0, noise: float = 0.01) -> list[dict[str, Any]]:
    """Rows of the synthetic part: ``reps`` replicates, each fitted free, fixed and with the prior sd_cal."""
    from labrig.analysis.psf_fit import fit_psf
    from labrig.analysis.psf_models import get_model
    from labrig.psf_absolute import AmplitudePrior

    model = get_model("dipole", n=1.4)
    r = np.geomspace(0.3, 8.0, 30)
    m = model.profile(r, np.array(SYN_THETA))
    rng = np.random.default_rng(seed)
    truth = dict(zip(PARAMS, SYN_THETA, strict=True))
    rows: list[dict[str, Any]] = []
    for i in range(reps):
        a = math.exp(sd_cal * rng.standard_normal())  # the calibration's error, unknown to the fit
        sig = noise * m
        y = a * m + sig * rng.standard_normal(r.size)
        for mode in MODES:
            amp = AmplitudePrior(1.0, sd_cal, {"stated": sd_cal}) if mode == "prior" else mode
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = fit_psf((r, y, sig), model, amplitude=amp, seed=seed + i)
            rows += _row(mode, "synthetic", "dipole", "-", fit, truth, replicate=i, amplitude_true=a)
    return rows


def rig_seed(folder: Path, seed: int, samples: list[str], lines: list[str], *, fit_seed: int = 0
             ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """One seed of the rig part: (coverage rows, calibration rows)."""
    from labrig.analysis.psf_fit import fit_psf
    from labrig.analysis.psf_models import get_model
    from labrig.psf_absolute import white_calibration, white_psf_capture
    from labrig.psf_archive import fit_path, fit_rows, fit_session
    from labrig.session import open_session
    from labrig.ui.demo import world_truth

    path = cov.capture_session(folder, seed, ["white", *samples], lines)
    flat = cov.flat_of(path)
    with open_session(path) as s:
        truth = world_truth(s)
        rho = truth.sample("white").reflectance
    if len(set(rho)) != 1:
        raise RuntimeError(f"the bench takes one reflectance of the white standard, the world has {rho}")
    common: dict[str, Any] = dict(model="mc", settings=dict(PHANTOM_OPTICS), seed=fit_seed, flat_capture=flat, samples=samples,
                  white_reflectance=float(rho[0]))
    rows: list[dict[str, Any]] = []
    cal_rows: list[dict[str, Any]] = []
    for mode in ("fixed", "prior"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit_session(str(path), **common, white_reflectance_sd=0.0 if mode == "prior" else None)
        with open_session(path) as s:
            for r in fit_rows(s, model="mc"):
                found = s.analysis(fit_path(r["capture"], r["channel"], "mc"))
                assert found is not None and found[1]["amplitude_mode"] == mode
                arrays, attrs = found
                c = "RGB".index(r["channel"])
                p = truth.sample(r["sample"])
                t = {"mua": p.mua[c], "musp": p.musp[c]}
                extra: dict[str, Any] = {"seed": seed}
                if mode == "prior":
                    prior = json.loads(attrs["amplitude_prior_json"])
                    check = json.loads(attrs.get("amplitude_check_json") or "{}")
                    extra.update(prior_sd_ln=prior["sd_ln"], amplitude=[attrs["amplitude_median"],
                                                                        *attrs["amplitude_ci95"]],
                                 conflict_z=check.get("z"))
                for q in PARAMS:
                    rows.append({"model": mode, "kind": "phantom", "sample": r["sample"], "channel": r["channel"],
                                 "param": q, "median": attrs[f"{q}_median"], "ci95": list(attrs[f"{q}_ci95"]),
                                 "ci68": list(attrs[f"{q}_ci68"]), "truth": t[q], "checks_ok": bool(r["checks_ok"]),
                                 **extra})
                if mode == "prior":  # the same absolute profile, the amplitude free (the calibration's check)
                    prof = cov.archived_profile(s, r["capture"], r["channel"], "mc")
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        fit = fit_psf(prof, get_model("mc", **PHANTOM_OPTICS), amplitude="free", seed=fit_seed)
                    amp = fit.params["amplitude"]
                    rows += _row("free", "phantom", r["sample"], r["channel"], fit, t, seed=seed,
                                 amplitude=[amp["median"], *amp["ci95"]])
    # the prior's width against the incident rate's scatter over seeds
    with open_session(path) as s:
        for line in lines:
            w = white_psf_capture(s, line)
            for chan in [str(x).upper() for x in (w.attrs.get("channels") or ["G"])]:
                cal = white_calibration(s, w, chan, reflectance=float(rho[0]), flat_capture=flat)
                cal_rows.append({"seed": seed, "line": line, "channel": chan, "ln_incident": math.log(cal.incident),
                                 "sd_ln": math.sqrt(sum(v * v for v in cal.terms.values())), "terms": cal.terms,
                                 "noise_source": cal.noise_source})
    return rows, cal_rows


def width_table(rows: list[dict[str, Any]]) -> dict[tuple[str, str, str], float]:
    """Median 95 % width relative to the median, per (kind, model, param)."""
    out = {}
    for key in sorted({(r["kind"], r["model"], r["param"]) for r in rows}):
        sel = [r for r in rows if (r["kind"], r["model"], r["param"]) == key]
        out[key] = float(np.median([(r["ci95"][1] - r["ci95"][0]) / r["median"] for r in sel]))
    return out


def print_table(rows: list[dict[str, Any]], title: str) -> None:
    table = cov.coverage_table(rows)
    widths = width_table(rows)
    print(f"\n{title}")
    print(f"{'mode':6s} {'param':5s} {'N':>4s} {'cov95':>6s} {'+-SE':>5s} {'cov68':>6s} {'+-SE':>5s} {'bias%':>7s} "
          f"{'w95%':>6s} {'zrms':>5s} {'sd_s/sd':>7s} {'ok':>4s}")
    order = {m: i for i, m in enumerate(MODES)}
    for e in sorted(table, key=lambda e: (e["param"], order.get(e["model"], 9))):
        w = widths[(e["kind"], e["model"], e["param"])]
        print(f"{e['model']:6s} {e['param']:5s} {e['n']:4d} {e['cover95']:6.2f} {e['se95']:5.2f} {e['cover68']:6.2f} "
              f"{e['se68']:5.2f} {e['bias_pct']:+7.2f} {100 * w:6.2f} {e['z_rms']:5.2f} {e['seed_sd_ratio']:7.2f} "
              f"{e['checks_ok']:4d}")


def print_calibration(cal_rows: list[dict[str, Any]]) -> None:
    if not cal_rows:
        return
    print("\nThe prior's width against the incident rate's scatter over seeds (the world's laser and camera are the same "
          "in every seed)")
    for key in sorted({(c["line"], c["channel"]) for c in cal_rows}):
        sel = [c for c in cal_rows if (c["line"], c["channel"]) == key]
        lv = np.array([c["ln_incident"] for c in sel])
        sd = float(np.mean([c["sd_ln"] for c in sel]))
        terms = {k: float(np.mean([c["terms"][k] for c in sel])) for k in sel[0]["terms"]}
        scatter = float(np.std(lv, ddof=1)) if lv.size > 1 else float("nan")
        print(f"{key[0]} {key[1]}: {len(sel)} seeds, scatter of ln(incident) {100 * scatter:.2f} % against the prior's "
              f"sd {100 * sd:.2f} % (" + ", ".join(f"{k} {100 * v:.2f} %" for k, v in terms.items())
              + f"; noise from {sel[0]['noise_source'].split(' of ')[0]})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("both", "synthetic", "rig"), default="both")
    ap.add_argument("--reps", type=int, default=12, help="synthetic replicates (default 12)")
    ap.add_argument("--sd-cal", type=float, default=0.02, help="synthetic calibration error, sd of ln A (0.02)")
    ap.add_argument("--seeds", type=int, default=3, help="rig seeds (default 3)")
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--lines", default="green", help="laser lines, comma-separated (default green)")
    ap.add_argument("--samples", default="phantom_0.5", help="phantoms, comma-separated (default phantom_0.5)")
    ap.add_argument("--fit-seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.reps < 1 or a.seeds < 1:
        ap.error("--reps and --seeds must be >= 1")
    if not (a.sd_cal > 0):
        ap.error("--sd-cal must be > 0")
    samples = [x.strip() for x in a.samples.split(",") if x.strip()]
    if any(s.startswith("skin") for s in samples):
        ap.error("the absolute calibration is not for skin (the epidermis attenuates the spot): phantoms only")
    lines = [x.strip() for x in a.lines.split(",") if x.strip()]
    out: dict[str, Any] = {"args": {k: str(v) for k, v in vars(a).items()}}
    t0 = time.perf_counter()
    if a.part in ("both", "synthetic"):
        syn = synthetic(a.reps, a.sd_cal, seed=a.fit_seed)
        out["synthetic"] = syn
        print_table(syn, f"Synthetic (dipole, exact model, 1 % noise, amplitude error sd {100 * a.sd_cal:g} % in ln A, "
                         f"{a.reps} replicates; the prior told that sd): {time.perf_counter() - t0:.0f} s")
    if a.part in ("both", "rig"):
        t1 = time.perf_counter()
        rows: list[dict[str, Any]] = []
        cal_rows: list[dict[str, Any]] = []
        for i in range(a.seeds):
            with tempfile.TemporaryDirectory(prefix="psf-amplitude-") as tmp:
                ts = time.perf_counter()
                got, cal = rig_seed(Path(tmp), a.first_seed + i, samples, lines, fit_seed=a.fit_seed)
            rows += got
            cal_rows += cal
            print(f"seed {a.first_seed + i}: {time.perf_counter() - ts:.0f} s", file=sys.stderr, flush=True)
            if a.json is not None:
                a.json.write_text(json.dumps(out | {"rig": rows, "calibration": cal_rows}, indent=1, default=float),
                                  encoding="utf-8")
        out.update(rig=rows, calibration=cal_rows)
        print_table(rows, f"Simulated rig (mc g 0.6 n 1.41 on the absolute profile; {a.seeds} seeds x "
                          f"{len(samples)} phantoms x {len(lines)} lines): {time.perf_counter() - t1:.0f} s")
        amps = [r for r in rows if r["param"] == "mua" and "amplitude" in r]
        for mode in ("free", "prior"):
            sel = [r["amplitude"] for r in amps if r["model"] == mode]
            if sel:
                print(f"amplitude ({mode}): " + "; ".join("{:.4f} ({:.4f}-{:.4f})".format(*x) for x in sel))
        zs = [(r["sample"], r["conflict_z"]) for r in amps if r["model"] == "prior" and r.get("conflict_z") is not None]
        for smp in dict.fromkeys(s for s, _z in zs):
            z = [v for s, v in zs if s == smp]
            print(f"{smp}: calibration check z (the shape's own amplitude against the prior) {min(z):+.1f} to "
                  f"{max(z):+.1f}; 'calibration conflict' (|z| > 3) in {sum(abs(v) > 3 for v in z)} of {len(z)}")
        print_calibration(cal_rows)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s (w95%: median 95 % width relative to the median; bias, zrms, "
          "sd_s/sd as bench/psf_coverage.py)")
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=1, default=float), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
