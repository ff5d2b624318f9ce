"""Benchmark: coverage of the PSF fits' intervals end to end on the simulated rig (issue 15, items 5 and 6).

Question: over independent seeds of the simulated world (its frame noise and textures), how often do the 95 % and
68 % posterior intervals of mu_a, mu_s' and mu_eff hold the world's truth, per sample kind, for the exact-transport
'mc' model (at the sample kind's optics, labrig.ui.demo.SAMPLE_OPTICS) and for the diffusion dipole? With a
binomial standard error sqrt(p (1 - p) / N) at the nominal p. Nominal coverage is the target within 2 SE.

Each seed: a small world (a quarter-size sensor, pixel 0.1 mm, as tests/demo/test_demo_on_a_small_world.py), the
world's and the rig's root seed set to the bench seed (frame noise, skin textures); a protocol of a white reference,
the laser spot on the white standard (at 0.02 mW, unless ``--no-absolute``) and one PSF capture per sample
(phantom_0.5 and skin by default) on the chosen laser lines, captured by labrig's protocol runner on the simulated
rig; then labrig.psf_archive.fit_session (HDR merge, flat field by the white reference, radial profile, emcee to
convergence) per sample kind with the 'mc' model and with the dipole (n as the kind's), and with the mc model on the
absolute profile, the amplitude fixed by the white standard ("mc-abs": fit_session(white_reflectance=...),
labrig.psf_absolute). Truth: the world's own coefficients of that sample and line's channel.

The table's sd_s/sd column is the medians' scatter over seeds in posterior sds. The binomial SE holds only for
independent hits: where sd_s/sd << 1 the intervals are dominated by an error every seed shares (the fit table's
own MC error, the model's genuine uncertainty, fixed for every seed; the world's tables trace 5.3x (phantoms) and
2.7x (skin) the fit's photons, so their own error, an artifact of the simulator, is small against it), so the
coverage over seeds is conditional on the fit table; vary the samples and lines to redraw it, and count the
independent draws as the (sample, line) pairs, not the intervals (docs/physics.md section 15). Skin's spot is
multiplied by its melanin texture, correlated across bins: fit_session's texture mode (``--texture``, default auto:
on skin, where found) gives the fit the profile's full covariance (analysis/psf_texture.py, analysis/psf_fit_problem.py;
docs/physics.md section 15); ``--texture off`` is the independent-bin likelihood of before. Since 2026-12-25 the
texture's autocovariance is the texture's own, not that of the per-bin residuals it is estimated from (those fits
took the part smooth over each bin: the bin means' texture variance came out 0.34-0.52 of the world's; now
0.67-1.0), and the fit scales it by the model, not the data (analysis/psf_texture.py debias_autocovariance,
fit_psf(texture_scale="model")).

``--sensitivity`` (on the first seed's absolute profiles): how the fitted values move with the assumed g (the mc
model's shipped tables: g 0.6 at n 1.41, 0.8 and 0.9 at n 1.4) and n (the dipole at 1.33, 1.4, 1.45), and the mc
fit with a free amplitude (1 where the white standard's calibration is exact) against the amplitude fixed.

Run: ``python bench/psf_coverage.py --seeds N [--lines green] [--samples phantom_0.5,skin] [--models mc,dipole]
[--no-absolute] [--sensitivity] [--texture auto|on|off] [--json out.json]``; about 25 s a seed with the defaults on two shared cores. The
issue's target (nominal within 2 binomial SE at N >= 200), hours: ``python bench/psf_coverage.py --seeds 200
--lines red,green,blue --samples phantom_0.5,phantom_0.2,phantom_0.15,phantom_0.1,phantom_0.05,skin --json
coverage.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SMALL_SENSOR = (320, 240)
PARAMS = ("mua", "musp", "mueff")
LEVELS = (0.95, 0.68)
SAMPLE_MW, WHITE_MW = 2.0, 0.02  # laser power of the samples' and the white standard's PSF captures
MC_TABLES = ((0.6, 1.41), (0.8, 1.4), (0.9, 1.4))  # (g, n) of the mc model's shipped tables


def write_world(folder: Path, seed: int) -> Path:
    """The default world with a small sensor and root seed ``seed`` (frame noise, textures), as a rig file: the
    rig's path."""
    from labrig.sim.config import WorldConfig

    wc = WorldConfig()
    wc = dataclasses.replace(wc, seed=int(seed),
                             sensor=dataclasses.replace(wc.sensor, width=SMALL_SENSOR[0], height=SMALL_SENSOR[1]))
    world = folder / "world.toml"
    world.write_text(wc.to_toml(), encoding="utf-8")
    text = (ROOT / "labrig" / "rigs" / "sim.toml").read_text(encoding="utf-8")
    if "instant = true" not in text or "pixel_mm = 0.05" not in text:
        raise RuntimeError("labrig/rigs/sim.toml changed: the bench edits its 'instant' and 'pixel_mm' keys")
    # the rig's [simulation] seed overrides the world file's (sim/setup.py prepare): set it to the bench's seed
    if "\nseed = 20261213" not in text:
        raise RuntimeError("labrig/rigs/sim.toml changed: the bench edits its [simulation] 'seed' key")
    text = text.replace("\nseed = 20261213", f"\nseed = {int(seed)}", 1)
    text = text.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
    rig = folder / "rig.toml"
    rig.write_text(text.replace("pixel_mm = 0.05", "pixel_mm = 0.1"), encoding="utf-8")
    return rig


def protocol_text(samples: list[str], lines: list[str]) -> str:
    """A white reference, then one PSF capture per sample on ``lines``."""
    out = ['[protocol]\nname = "psf-coverage"\ndescription = "White reference and one PSF capture per sample."\n',
           '[[step]]\ntype = "white"\nsample = "white"\n']
    for s in samples:
        out.append(f'[[step]]\ntype = "change_sample"\nsample = "{s}"\n')
        # the white standard reflects the beam into a pixel or two: at 2 mW its core saturates at the shortest
        # exposure, so it is taken at WHITE_MW (the capture records the power; psf_absolute scales by it)
        power = WHITE_MW if s == "white" else SAMPLE_MW
        out.append(f'[[step]]\ntype = "psf"\nsample = "{s}"\nlines = {json.dumps(lines)}\npower_mw = {power}\n')
    return "\n".join(out)


def kind_of(sample: str) -> str:
    return "skin" if sample.startswith("skin") else "phantom"


def capture_session(folder: Path, seed: int, samples: list[str], lines: list[str]) -> Path:
    """Capture one seed's session on the simulated rig: its path."""
    from labrig.ui import demo

    rig = write_world(folder, seed)
    proto = folder / "psf-coverage.toml"
    proto.write_text(protocol_text(samples, lines), encoding="utf-8")
    session_path, _rep = demo.start_report(folder / "out")
    demo.capture(str(rig), session_path, protocol=str(proto), progress=False)
    return Path(session_path)


#: --smooth: the mc fit table's smoothing bandwidth in ln r* (None: the model's default; 0: the raw table)
MC_SMOOTH: float | None = None


def model_settings(model: str, kind: str) -> dict[str, Any]:
    from labrig.ui.demo import SAMPLE_OPTICS

    optics = SAMPLE_OPTICS[kind]
    if model != "mc":
        return {"n": optics["n"]}
    return dict(optics) if MC_SMOOTH is None else dict(optics, smooth=MC_SMOOTH)


def fit_seed(session_path: Path, models: list[str], *, seed: int, texture: str = "auto") -> list[dict[str, Any]]:
    """Fit every PSF capture with each model, per sample kind: rows (model, sample, kind, channel, param,
    median, ci95, ci68, truth, checks)."""
    from labrig.psf_archive import fit_path, fit_rows, fit_session
    from labrig.session import open_session
    from labrig.ui.demo import world_truth

    with open_session(session_path) as s:
        whites = [c.name for c in s.captures(kind="white")]
        samples = sorted({c.sample for c in s.captures(kind="psf") if c.sample not in (None, "white")})
    groups: dict[str, list[str]] = {}
    flat = whites[-1] if whites else None
    for smp in samples:
        groups.setdefault(kind_of(smp), []).append(smp)
    out: list[dict[str, Any]] = []
    for model in models:
        for kind, smps in groups.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit_session(str(session_path), model=model, settings=model_settings(model, kind), seed=seed,
                            flat_capture=flat, samples=smps, texture=texture)
        with open_session(session_path) as s:
            truth = world_truth(s)
            rows = fit_rows(s, model=model)
            for r in rows:
                found = s.analysis(fit_path(r["capture"], r["channel"], model))
                attrs = found[1] if found is not None else {}
                p = truth.sample(r["sample"])
                c = "RGB".index(r["channel"])
                true = {"mua": p.mua[c], "musp": p.musp[c]}
                true["mueff"] = math.sqrt(3 * true["mua"] * (true["mua"] + true["musp"]))
                for q in PARAMS:
                    if r.get(f"{q}_median") is None:
                        continue
                    out.append({"model": model, "sample": r["sample"], "kind": kind_of(r["sample"]),
                                "channel": r["channel"], "param": q, "median": r[f"{q}_median"],
                                "ci95": list(r[f"{q}_ci95"]), "ci68": list(attrs.get(f"{q}_ci68") or [np.nan, np.nan]),
                                "truth": true[q], "checks_ok": bool(r["checks_ok"]),
                                "warnings": [str(w).split(":")[0] for w in r["warnings"]]})
    if "mc" in models:
        out += fit_absolute(session_path, flat, seed=seed, texture=texture)
    return out


def archived_profile(session: Any, capture: str, channel: str, model: str) -> Any:
    """The radial profile a session's fit of (capture, channel, model) was made from."""
    from labrig.analysis.psf_profile import RadialProfile
    from labrig.psf_archive import fit_path

    found = session.analysis(fit_path(capture, channel, model))
    assert found is not None
    a = found[0]
    return RadialProfile(r_mm=a["r_mm"], value=a["value"], sigma=a["sigma"], n_pixels=a["n_pixels"],
                         channel=channel, r_sd_mm=a.get("r_sd_mm"), texture_rel_cov=a.get("texture_rel_cov"))


def absolute_jobs(session_path: Path, flat: str | None) -> list[tuple[dict[str, Any], Any, tuple[float, float]]]:
    """(mc fit row, absolute profile, truth (mua, musp)) per mc fit whose line has a PSF capture on the white
    standard (labrig.psf_absolute)."""
    from labrig.psf_absolute import absolute_profile, incident_rate, white_psf_capture
    from labrig.psf_archive import fit_path, fit_rows
    from labrig.session import open_session
    from labrig.ui.demo import SAMPLE_OPTICS, world_truth

    jobs = []
    with open_session(session_path) as s:
        truth = world_truth(s)
        rho = truth.sample("white").reflectance
        for r in fit_rows(s, model="mc"):
            wcap = white_psf_capture(s, r["line"])
            if wcap is None:
                continue
            c = "RGB".index(r["channel"])
            inc = incident_rate(s, wcap, r["channel"], reflectance=rho[c], flat_capture=flat)
            cap = s.capture(r["capture"])
            prof = archived_profile(s, r["capture"], r["channel"], "mc")
            found = s.analysis(fit_path(r["capture"], r["channel"], "mc"))
            if found is None or found[1].get("amplitude_mode") != "fixed":  # not yet absolute (fit_absolute)
                prof = absolute_profile(prof, cap, inc, pixel_mm=float(cap.attrs["pixel_mm"]),
                                        n=SAMPLE_OPTICS[kind_of(r["sample"])]["n"])
            else:
                prof = dataclasses.replace(prof, pixel_mm=float(cap.attrs["pixel_mm"]), units="1/mm^2")
            p = truth.sample(r["sample"])
            jobs.append((r, prof, (p.mua[c], p.musp[c])))
    return jobs


def fit_absolute(session_path: Path, flat: str | None, *, seed: int, texture: str = "auto") -> list[dict[str, Any]]:
    """Rows as fit_seed's for the mc model with the amplitude fixed by the white standard ("mc-abs"):
    fit_session(white_reflectance=...), which overwrites the session's free mc fits (read before)."""
    from labrig.psf_archive import fit_path, fit_rows, fit_session
    from labrig.session import open_session
    from labrig.ui.demo import world_truth

    with open_session(session_path) as s:
        truth = world_truth(s)
        rho = truth.sample("white").reflectance
        if not any(c.sample == "white" for c in s.captures(kind="psf")):
            return []
        groups: dict[str, list[str]] = {}
        for c in s.captures(kind="psf"):
            if c.sample not in (None, "white") and c.sample not in groups.setdefault(kind_of(c.sample), []):
                groups[kind_of(c.sample)].append(c.sample)
    if len(set(rho)) != 1:
        raise RuntimeError(f"the bench takes one reflectance of the white standard, the world has {rho}")
    for kind, smps in groups.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit_session(str(session_path), model="mc", settings=model_settings("mc", kind), seed=seed,
                        flat_capture=flat, samples=smps, white_reflectance=float(rho[0]), refit=True, texture=texture)
    out = []
    with open_session(session_path) as s:
        for r in fit_rows(s, model="mc"):
            found = s.analysis(fit_path(r["capture"], r["channel"], "mc"))
            assert found is not None and found[1]["amplitude_mode"] == "fixed"
            attrs = found[1]
            p = truth.sample(r["sample"])
            ci = "RGB".index(r["channel"])
            true = {"mua": p.mua[ci], "musp": p.musp[ci]}
            true["mueff"] = math.sqrt(3 * true["mua"] * (true["mua"] + true["musp"]))
            for q in PARAMS:
                if attrs.get(f"{q}_median") is None:
                    continue
                out.append({"model": "mc-abs", "sample": r["sample"], "kind": kind_of(r["sample"]),
                            "channel": r["channel"], "param": q, "median": attrs[f"{q}_median"],
                            "ci95": list(attrs[f"{q}_ci95"]), "ci68": list(attrs[f"{q}_ci68"]), "truth": true[q],
                            "checks_ok": bool(r["checks_ok"]),
                            "warnings": [str(w).split(":")[0] for w in r["warnings"]]})
    return out


def flat_of(session_path: Path) -> str | None:
    from labrig.session import open_session

    with open_session(session_path) as s:
        whites = [c.name for c in s.captures(kind="white")]
    return whites[-1] if whites else None


def binomial_se(p: float, n: int) -> float:
    """Standard error of a coverage fraction over n independent intervals at coverage p (binomial)."""
    return math.sqrt(p * (1 - p) / n) if n else float("nan")


def coverage_table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (model, kind, param): N, coverage at 95 % and 68 % with the binomial SE at the nominal rate, the
    median's bias (mean of (median - truth) / truth) and the mean interval width relative to the truth."""
    keys = sorted({(r["model"], r["kind"], r["param"]) for r in rows})
    table = []
    for key in keys:
        sel = [r for r in rows if (r["model"], r["kind"], r["param"]) == key]
        n = len(sel)
        entry: dict[str, Any] = {"model": key[0], "kind": key[1], "param": key[2], "n": n}
        for lev in LEVELS:
            tag = f"ci{round(lev * 100)}"
            hit = [r[tag][0] <= r["truth"] <= r[tag][1] for r in sel if np.all(np.isfinite(r[tag]))]
            entry[f"cover{round(lev * 100)}"] = float(np.mean(hit)) if hit else float("nan")
            entry[f"se{round(lev * 100)}"] = binomial_se(lev, len(hit))
        rel = np.array([(r["median"] - r["truth"]) / r["truth"] for r in sel])
        width = np.array([(r["ci95"][1] - r["ci95"][0]) / r["truth"] for r in sel])
        z = np.array([(r["median"] - r["truth"]) / max((r["ci68"][1] - r["ci68"][0]) / 2, 1e-300) for r in sel])
        # scatter of the medians over seeds against the posterior sd (the 68 % half-width), per (sample, line):
        # near 1 when the seeds redraw the errors the intervals hold; << 1 when the intervals are dominated by an
        # error every seed shares (the mc tables' own MC error: the world's and the fit's are fixed), and then the
        # seeds' hits are not independent and the binomial SE does not apply
        ratios = []
        for grp in {(r["sample"], r["channel"]) for r in sel}:
            g = [r for r in sel if (r["sample"], r["channel"]) == grp]
            if len(g) > 1:
                half = np.mean([(r["ci68"][1] - r["ci68"][0]) / 2 for r in g])
                ratios.append(float(np.std([r["median"] for r in g], ddof=1) / half))
        entry["seed_sd_ratio"] = float(np.mean(ratios)) if ratios else float("nan")
        # the independent draws of the fit table's error: one per (sample, line), whatever the seeds
        entry["pairs"] = len({(r["sample"], r["channel"]) for r in sel})
        entry.update(bias_pct=100 * float(rel.mean()), width95_pct=100 * float(width.mean()),
                     z_rms=float(np.sqrt(np.mean(z**2))), checks_ok=int(sum(r["checks_ok"] for r in sel)))
        table.append(entry)
    return table


def print_coverage(table: list[dict[str, Any]], n_seeds: int) -> None:
    print(f"\nCoverage over {n_seeds} seeds (per model, sample kind, parameter; N intervals = seeds x lines x "
          "samples of that kind; SE binomial at the nominal rate, valid only for independent hits: see sd_s/sd, "
          "the medians' scatter over seeds in posterior sds; bias and w95 relative to the truth; ok = fits whose "
          "checks passed; pairs = (sample, line) pairs, the independent draws of the fit table's error)")
    hdr = (f"{'model':7s} {'kind':8s} {'param':6s} {'N':>4s} {'cov95':>6s} {'+-SE':>5s} {'cov68':>6s} {'+-SE':>5s}"
           f" {'bias%':>7s} {'w95%':>6s} {'zrms':>5s} {'sd_s/sd':>7s} {'ok':>4s} {'pairs':>5s}")
    print(hdr)
    for e in table:
        print(f"{e['model']:7s} {e['kind']:8s} {e['param']:6s} {e['n']:4d} {e['cover95']:6.2f} {e['se95']:5.2f} "
              f"{e['cover68']:6.2f} {e['se68']:5.2f} {e['bias_pct']:+7.2f} {e['width95_pct']:6.1f} "
              f"{e['z_rms']:5.2f} {e['seed_sd_ratio']:7.2f} {e['checks_ok']:4d} {e['pairs']:5d}")


def sensitivity(session_path: Path, flat: str | None, *, seed: int) -> list[dict[str, Any]]:
    """On one session's mc profiles: medians and 95 % intervals at other assumed g (the shipped tables) and n
    (the dipole), and the mc fit of the absolute profile (the white standard's calibration) with a free amplitude
    (its value checks the calibration: 1 if exact) and with the amplitude fixed at 1."""
    from labrig.analysis.psf_fit import fit_psf
    from labrig.analysis.psf_models import get_model
    from labrig.ui.demo import SAMPLE_OPTICS

    out = []
    for r, prof_abs, (mua_t, musp_t) in absolute_jobs(session_path, flat) or []:
        sample, ch = r["sample"], r["channel"]
        base = SAMPLE_OPTICS[kind_of(sample)]
        # the mc model's shipped tables (analysis/psf_tables): g 0.6 at n 1.41, g 0.8 and 0.9 at n 1.4; the mc
        # model's n moves only with a new table, so n is varied with the dipole (its boundary term A(n))
        variants: list[tuple[str, str, dict[str, float], str]] = [
            (f"mc g={g} n={n}", "mc", {"g": g, "n": n}, "free") for g, n in MC_TABLES]
        variants += [(f"dipole n={n}", "dipole", {"n": n}, "free") for n in (1.33, 1.4, 1.45)]
        variants += [("mc abs, amp free", "mc", dict(base), "free"), ("mc abs, amp fixed", "mc", dict(base), "fixed")]
        for label, model, settings, amp in variants:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = fit_psf(prof_abs, get_model(model, **settings), amplitude=amp, seed=seed)
            out.append(summarize(sample, ch, label, settings, fit, mua_t, musp_t))
    return out


def summarize(sample: str, ch: str, label: str, settings: dict[str, float], fit: Any, mua_t: float,
              musp_t: float) -> dict[str, Any]:
    row: dict[str, Any] = {"sample": sample, "channel": ch, "variant": label, "settings": settings,
                           "mua_true": mua_t, "musp_true": musp_t, "identifiable": fit.identifiable}
    for q in ("mua", "musp"):
        e = fit.params[q]
        row[f"{q}_median"] = e["median"]
        row[f"{q}_ci95"] = list(e["ci95"])
    amp = fit.params.get("amplitude")
    row["amplitude"] = None if amp is None else [amp["median"], *amp["ci95"]]
    return row


def print_sensitivity(rows: list[dict[str, Any]]) -> None:
    print("\nSensitivity (the first seed's absolute profiles): medians and 95 % widths at other assumed g (mc) and n "
          "(dipole), and the mc fit with a free amplitude (1 if the white standard's calibration is exact) against "
          "the amplitude fixed at 1")
    print(f"{'sample':12s} {'ch':2s} {'variant':17s} {'mua':>8s} {'w95(mua)%':>9s} {'true':>8s} {'musp':>7s} "
          f"{'w95(musp)%':>10s} {'true':>6s} {'ident':>5s}  amplitude (95 %)")
    for r in rows:
        wa = 100 * (r["mua_ci95"][1] - r["mua_ci95"][0]) / r["mua_median"]
        ws = 100 * (r["musp_ci95"][1] - r["musp_ci95"][0]) / r["musp_median"]
        print(f"{r['sample']:12s} {r['channel']:2s} {r['variant']:17s} {r['mua_median']:8.4f} {wa:9.1f} "
              f"{r['mua_true']:8.4f} {r['musp_median']:7.3f} {ws:10.1f} {r['musp_true']:6.3f} "
              f"{str(r['identifiable']):>5s}  " + ("" if r["amplitude"] is None else
                                                   "{:.3f} ({:.3f}-{:.3f})".format(*r["amplitude"])))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="number of world seeds (default 3)")
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--lines", default="green", help="laser lines, comma-separated (default green)")
    ap.add_argument("--samples", default="phantom_0.5,skin", help="samples, comma-separated")
    ap.add_argument("--no-absolute", action="store_true",
                    help="no PSF capture on the white standard (no 'mc-abs' rows, no amplitude table)")
    ap.add_argument("--models", default="mc,dipole", help="models, comma-separated (default mc,dipole)")
    ap.add_argument("--fit-seed", type=int, default=0, help="the sampler's seed")
    ap.add_argument("--sensitivity", action="store_true", help="g, n and amplitude tables on the first seed")
    ap.add_argument("--json", type=Path, default=None, help="write rows and tables here")
    ap.add_argument("--texture", choices=("auto", "on", "off"), default="auto",
                    help="fit_session's texture mode: the profile's full covariance where the texture estimate finds "
                         "one (auto, the default), always (on), or independent bins (off: the likelihood before "
                         "2026-12-25)")
    ap.add_argument("--smooth", type=float, default=None,
                    help="the mc fit table's smoothing bandwidth in ln r* (default: the model's, "
                         "analysis/psf_mc_tables.py SMOOTH_BANDWIDTH; 0: the raw table, as before 2026-12-25)")
    a = ap.parse_args(argv)
    if a.seeds < 1:
        ap.error("--seeds must be >= 1")
    global MC_SMOOTH
    MC_SMOOTH = a.smooth
    lines = [x.strip() for x in a.lines.split(",") if x.strip()]
    samples = [x.strip() for x in a.samples.split(",") if x.strip()]
    if not a.no_absolute and "white" not in samples:
        samples = ["white", *samples]
    models = [x.strip() for x in a.models.split(",") if x.strip()]
    rows: list[dict[str, Any]] = []
    sens: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    for i in range(a.seeds):
        seed = a.first_seed + i
        with tempfile.TemporaryDirectory(prefix="psf-coverage-") as tmp:
            t0 = time.perf_counter()
            path = capture_session(Path(tmp), seed, samples, lines)
            t1 = time.perf_counter()
            got = fit_seed(path, models, seed=a.fit_seed, texture=a.texture)
            t2 = time.perf_counter()
            if a.sensitivity and i == 0:
                sens = sensitivity(path, flat_of(path), seed=a.fit_seed)
        for r in got:
            r["seed"] = seed
        rows += got
        print(f"seed {seed}: capture {t1 - t0:.1f} s, fits {t2 - t1:.1f} s", file=sys.stderr, flush=True)
        if a.json is not None:  # after every seed, so that a long run stopped early keeps what it did
            write_json(a.json, rows, sens, a)
    table = coverage_table(rows)
    print_coverage(table, a.seeds)
    if sens:
        print_sensitivity(sens)
    print(f"\ntotal {time.perf_counter() - t_all:.0f} s")
    if a.json is not None:
        write_json(a.json, rows, sens, a)
    return 0


def write_json(path: Path, rows: list[dict[str, Any]], sens: list[dict[str, Any]], a: argparse.Namespace) -> None:
    path.write_text(json.dumps({"rows": rows, "coverage": coverage_table(rows), "sensitivity": sens,
                                "args": vars(a) | {"json": str(path)}}, indent=1, default=float), encoding="utf-8")


if __name__ == "__main__":
    raise SystemExit(main())
