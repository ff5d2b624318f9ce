"""The demo's section 2: the exact-transport PSF fits of every capture, in one process per core, and their
report (tables and the example fit's figures)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from labrig.psf_archive import SAMPLE_OPTICS, optics_kind

# ----------------------------------------------------------------------------------------------------------
# 2. fits


# What the lab assumes of its samples' optics for the exact-transport fits, per kind: one table, shared with
# `labrig fit-psf SESSION.h5` (labrig.psf_archive.SAMPLE_OPTICS, re-exported by labrig.ui.demo). The fits tables
# are made with seeds independent of the simulated world's (docs/physics.md §12).


def fit_worker_init() -> None:
    """A fit process: one numba thread (the processes share the cores instead)."""
    try:
        import numba

        numba.set_num_threads(1)
    except ImportError:  # pragma: no cover - numba is a dependency; without it there is nothing to set
        pass


def run_fits(jobs: Iterable[Any], workers: int | None = None) -> list[tuple[Any, Any]]:
    """(job, :func:`labrig.psf_archive.run_fit` of it) for every job, in order: in ``workers`` processes
    (default one per core; 1 runs here). Each job is sent to a process as soon as ``jobs`` yields it, so a lazy
    :func:`labrig.psf_archive.plan_fits` makes the next profiles while the first are fitted. A fit depends only
    on its job (the profile, the model settings and the seed), so the outcomes are those of a serial run."""
    from labrig.psf_archive import run_fit

    n = workers if workers is not None else (os.cpu_count() or 1)
    if n <= 1:
        return [(j, run_fit(j)) for j in jobs]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn, not fork: the capture's simulator may have started numba's threads in this process
    with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                             initializer=fit_worker_init) as pool:
        futures = [(j, pool.submit(run_fit, j)) for j in jobs]
        return [(j, f.result()) for j, f in futures]


def fit(session_path: Path, *, seed: int, workers: int | None = None) -> float:
    """Fit every PSF capture with exact transport (the 'mc' model, MCMC), flat-fielded by the last white
    reference, each sample with its kind's optics (:data:`SAMPLE_OPTICS`): seconds taken.

    The fits are those of :func:`labrig.psf_archive.fit_session` per kind of sample (same profiles, seeds,
    fingerprints and records), run in ``workers`` processes (:func:`run_fits`) and written in the serial
    order. Each process makes its fit's profile too (``plan_fits(defer=True)``: this one only reads the
    captures), so the merges and profiles (the skin's texture estimate most) run over the cores, not one after
    the other ahead of the fits."""
    from labrig.psf_archive import FitJob, plan_fits, write_fit
    from labrig.session import open_session

    t0 = time.perf_counter()
    # The white reference's frames divide out vignetting and pixel response. The beam (0.05 mm waist in the rig
    # file) is left out of the model: it matters only inside the excluded saturated core, and convolving it
    # makes each fit much slower (`labrig fit-psf --beam-waist-mm` does it when wanted).
    with open_session(session_path, "a") as session:
        whites = [c.name for c in session.captures(kind="white")]
        groups: dict[str, list[str]] = {}
        info = session.samples()
        for c in session.captures(kind="psf"):
            if c.sample is not None:
                kind = optics_kind(info, c.sample)
                groups.setdefault(kind, [])
                if c.sample not in groups[kind]:
                    groups[kind].append(c.sample)
        jobs = (job for kind, samples in groups.items()
                for job in plan_fits(session, model="mc", settings=SAMPLE_OPTICS[kind], seed=seed,
                                     flat_capture=whites[-1] if whites else None, samples=samples, defer=True)
                if isinstance(job, FitJob))
        for job, outcome in run_fits(jobs, workers):
            write_fit(session, job, outcome)
    return time.perf_counter() - t0


def truth_rows(rows: list[dict[str, Any]], truth: Any) -> list[list[Any]]:
    """Fitted coefficients next to the simulated world's true ones, per fitted (sample, channel); samples the
    world does not have are left out."""
    out = []
    for r in rows:
        try:
            s_true = truth.sample(r["sample"])
        except Exception:  # a sample the world does not have
            continue
        ch = "RGB".index(r["channel"])
        out.append([r["sample"], r["channel"], r["mua_median"], s_true.mua[ch], r["musp_median"], s_true.musp[ch]])
    return out


def report_fits(rep: Any, session: Any, truth: Any, *, seed: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Section 2: the fits' table, against the truth when simulated, and the figures of one fit:
    (fit rows, sample -> fitted PSFSpec)."""
    from labrig.psf_archive import fit_rows, fitted_specs

    rows = fit_rows(session, model="mc")
    specs = fitted_specs(session, model="mc")
    rep.heading("2. PSF fits (exact transport, MCMC)")
    rep.text("Each laser line's PSF capture is merged over its exposure bracket (saturated samples excluded), "
             "reduced to a radial profile from the raw Bayer samples of the line's channel, and fitted by MCMC "
             "(labrig's mixture sampler, stopping at an effective sample size of 6000) with the exact-transport "
             "'mc' model: one Monte Carlo run per (g, n), "
             "scaled to each (μa, μs'), scored as the camera sees it through the crossed analyzer, with the "
             "model's own Monte Carlo variance in the likelihood (g 0.6, n 1.41 for the phantoms; g 0.8, n 1.4 "
             "for skin). The white reference divides out vignetting first. Each fit reports its checks: "
             "converged, informative (signal, no posterior piled at a prior bound), adequate (χ², runs, "
             "jitter against the stated noise) and identifiable (μa and μs' separately, or only μeff).")
    rep.table(["sample", "line", "μa (1/mm, 95 %)", "μs' (1/mm, 95 %)", "μeff (1/mm, 95 %)", "checks", "s"],
              [[r["sample"], r["line"], r["summary"].get("mua"), r["summary"].get("musp"),
                r["summary"].get("mueff"),
                "passed" if r["checks_ok"] else "; ".join(dict.fromkeys(str(w).split(":")[0] for w in r["warnings"])),
                r["seconds"]] for r in rows],
              caption="Posterior medians and 95 % intervals per sample and laser line, with what the fit's checks "
                      "found.")
    if truth is not None:
        rep.table(["sample", "channel", "μa fitted", "μa true", "μs' fitted", "μs' true"], truth_rows(rows, truth),
                  caption="Fitted against the simulated world's true coefficients. The simulated camera renders "
                          "exact transport from Monte Carlo tables made with seeds independent of the fit's own "
                          "tables (docs/physics.md §12), so this checks capture, merge, profile, model and fit. "
                          "The diffusion dipole fitted to the same profiles is biased (see bench/psf_fit.py and "
                          "section 5).")
    example = next((r for r in rows if r["sample"] == "phantom_0.5" and r["channel"] == "G"), rows[0] if rows else None)
    if example is not None:
        report_fit_figures(rep, session, example, seed=seed)
    return rows, specs


def archived_fit(arrays: dict[str, Any], attrs: dict[str, Any]) -> Any:
    """What the fit figures read of a :class:`labrig.analysis.psf_fit.PSFFit`, from its archived record
    (:func:`labrig.psf_archive.write_fit`: the chain, medians, intervals and checks)."""
    import json

    from labrig.analysis.psf_fit import param_unit
    from labrig.analysis.psf_fit_results import FitChecks

    names = tuple(str(n) for n in attrs["param_names"])

    def summary(n: str) -> dict[str, Any]:
        return {"median": float(attrs[f"{n}_median"]), "ci68": [float(v) for v in attrs[f"{n}_ci68"]],
                "ci95": [float(v) for v in attrs[f"{n}_ci95"]]}

    derived = sorted({k[: -len("_median")] for k in attrs if k.endswith("_median")} - set(names))
    checks = None
    if attrs.get("checks_json"):
        d = json.loads(attrs["checks_json"])
        checks = FitChecks(converged=bool(d["converged"]), informative=bool(d["informative"]),
                           adequate=d["adequate"], identifiable=d["identifiable"],
                           warnings=tuple(d["warnings"]), numbers=d.get("numbers") or {})
    return SimpleNamespace(model=str(attrs["model"]), settings=json.loads(attrs["settings_json"]),
                           param_names=names, median=np.array([attrs[f"{n}_median"] for n in names], dtype=float),
                           chain=np.asarray(arrays["chain"], dtype=float), params={n: summary(n) for n in names},
                           derived={n: {**summary(n), "unit": param_unit(n)} for n in derived}, checks=checks,
                           converged=bool(attrs.get("converged")))


def report_fit_figures(rep: Any, session: Any, example: dict[str, Any], *, seed: int) -> None:
    """Figures of one fit: the profile on a log scale with the posterior band and residuals, and a corner plot."""
    from labrig.analysis.psf_models import get_model
    from labrig.analysis.psf_profile import RadialProfile
    from labrig.psf_archive import fit_path
    from labrig.ui.figures_psf import corner_figure, profile_figure

    found = session.analysis(fit_path(example["capture"], example["channel"], "mc"))
    assert found is not None  # fit_rows only lists fits that are in the archive
    arrays, attrs = found
    prof = RadialProfile(r_mm=arrays["r_mm"], value=arrays["value"], sigma=arrays["sigma"],
                         n_pixels=arrays["n_pixels"], channel=example["channel"], r_sd_mm=arrays.get("r_sd_mm"),
                         texture_rel_cov=arrays.get("texture_rel_cov"))  # what the fit's likelihood took
    model = get_model("mc", **example["settings"])
    result = archived_fit(arrays, attrs)  # the archived chain: the fit is not made again for its figures
    rep.figure(profile_figure(prof, result, model), f"{example['sample']}, {example['line']} line: the radial "
               "profile with the posterior median, 68/95 % bands, and normalized residuals.", "psf_profile")
    rep.figure(corner_figure(result), "Posterior of the same fit (corner plot).", "psf_corner")


