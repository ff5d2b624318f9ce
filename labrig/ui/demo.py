"""The main job, end to end on a rig (the simulated one by default): capture, fit, validate, edit, report.

1. Capture the shipped ``demo`` protocol: polarizer calibration, white reference, then the paper's five
   phantoms and a face (skin), each with a polarization pair and a laser-spot PSF per line.
2. Fit an exact-transport PSF (the scaled Monte Carlo 'mc' model, emcee, with uncertainty and the fit's checks)
   to every PSF capture; results go under /analysis.
3. The paper's validation: synthesize every phantom from the most scattering one (0.5 %) with the fitted
   PSFs, compare with its own image, and with the best plain RGB blur.
4. Change the face's translucency (more and less translucent) with its own fitted PSF.
5. On the simulated rig, compare the fitted parameters with the world's true ones.
6. Write an HTML report with the figures and tables, and print where it is.

:func:`run_demo` runs the stages in that order; each stage is a function here that reads the session and
writes its section of the report, with what it computes split out where it can be checked on its own.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from labrig.errors import ArchiveError

CHANNEL_OF_LINE = {"red": 0, "green": 1, "blue": 2}
#: The paper's phantom series, most scattering first: the first is the source the others are synthesized from.
PHANTOMS = ("phantom_0.5", "phantom_0.2", "phantom_0.15", "phantom_0.1", "phantom_0.05")
#: Mean-free-path factors of the face's translucency change: more translucent, less translucent.
FACE_SCALES = (2.0, 0.5)


@dataclass
class DemoResult:
    session_path: Path
    report_path: Path
    timings: dict[str, float] = field(default_factory=dict)  # wall seconds per stage, one after the other
    validation: list[Any] = field(default_factory=list)
    background: dict[str, float] = field(default_factory=dict)  # seconds of work run alongside the stages


def _matplotlib() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _show(img: np.ndarray, top: float | None = None) -> np.ndarray:
    """Linear RGB to a displayable sRGB image (for figures only): divided by ``top`` (default the image's own
    99.5th percentile; give the same ``top`` to panels that are to be compared on one display scale)."""
    top = float(np.percentile(img, 99.5)) if top is None else float(top)
    x = np.clip(np.nan_to_num(img / max(top, 1e-12)), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


# ----------------------------------------------------------------------------------------------------------
# the report's start


def start_report(out_dir: str | Path) -> tuple[Path, Any]:
    """Make the output folder (refusing one that holds a session) and start the report: (session path,
    :class:`labrig.ui.report.Report`)."""
    from labrig.ui.report import Report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    session_path = out / "session.h5"
    if session_path.exists():
        raise ArchiveError(f"{session_path} exists: choose an empty output folder (-o)", path=str(session_path))
    rep = Report(out / "report", "labrig demo: image-based control of skin translucency")
    rep.text("Everything below was produced by `labrig demo` on the simulated rig: the devices speak their real "
             "wire protocols to simulators acting on one simulated world; the camera renders physics with "
             "sensor noise. The world's true optical coefficients are known, so each estimate can be checked.")
    return session_path, rep


# ----------------------------------------------------------------------------------------------------------
# 1. capture


def capture(rig: str, session_path: Path, *, protocol: str = "demo", progress: bool = True) -> tuple[str, float]:
    """Run ``protocol`` on ``rig`` into a new session at ``session_path``: (protocol name, seconds)."""
    from labrig.protocols import load_protocol, run_protocol
    from labrig.rig import load_rig

    t0 = time.perf_counter()
    rig_config = load_rig(rig)
    spec = load_protocol(protocol)
    session = run_protocol(spec, rig_config, session_path, operator_name="labrig-demo", progress=progress)
    session.close()
    return spec.name, time.perf_counter() - t0


def world_truth(session: Any) -> Any:
    """The simulated world a session was captured in (:class:`labrig.sim.config.WorldConfig`), or None."""
    if not session.sim_config:
        return None
    from labrig.sim.config import WorldConfig

    return WorldConfig.from_toml(session.sim_config)


def report_capture(rep: Any, session: Any, protocol: str, seconds: float, truth: Any) -> None:
    """Section 1: what the protocol captured, and the polarizer calibration (against the world's truth)."""
    stats = session.calibration("run_stats") or {}
    rep.heading("1. Capture")
    rep.table(["quantity", "value"], [
        ["protocol", protocol], ["captures", len(session.captures())], ["frames archived", stats.get("frames_archived")],
        ["metering frames (not archived)", stats.get("frames_metering")],
        ["dark captures taken / reused", f"{stats.get('darks_taken')} / {stats.get('darks_reused')}"],
        ["PSF bracket frames (taken / fixed bracket)", f"{stats.get('bracket_frames')} / {stats.get('bracket_frames_max')}"],
        ["laser energy delivered (mJ)", stats.get("laser_energy_mj")], ["capture time (s)", seconds],
    ], caption="What the protocol captured; frames it did not need were not taken.")
    cal = session.calibration("polarizer") or {}
    if cal:
        rep.table(["polarizer calibration", "value"], polarizer_rows(cal, truth))


def polarizer_rows(cal: dict[str, Any], truth: Any) -> list[list[Any]]:
    """The polarizer calibration's table rows; with the world's true parallel angle when simulated."""
    row: list[list[Any]] = [["parallel (deg)", f"{cal['parallel_deg']:.2f} ± {cal['parallel_sigma_deg']:.2f}"],
                            ["crossed (deg)", f"{cal['crossed_deg']:.2f} ± {cal['crossed_sigma_deg']:.2f}"]]
    if truth is not None:
        row.append(["true parallel (simulated world)", f"{truth.analyzer.offset_deg % 180:.2f}"])
    return row


# ----------------------------------------------------------------------------------------------------------
# 2. fits


#: What the lab assumes of its samples' optics for the exact-transport fits (the 'mc' model scales one Monte
#: Carlo run per (g, n)): the silicone phantoms' recipe, and skin's usual anisotropy and index (docs/physics.md
#: §5). The fits tables are made with seeds independent of the simulated world's (docs/physics.md §12).
SAMPLE_OPTICS = {"phantom": {"g": 0.6, "n": 1.41}, "skin": {"g": 0.8, "n": 1.4}}


def _fit_worker_init() -> None:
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
                             initializer=_fit_worker_init) as pool:
        futures = [(j, pool.submit(run_fit, j)) for j in jobs]
        return [(j, f.result()) for j, f in futures]


def fit(session_path: Path, *, seed: int, workers: int | None = None) -> float:
    """Fit every PSF capture with exact transport (the 'mc' model, emcee), flat-fielded by the last white
    reference, each sample with its kind's optics (:data:`SAMPLE_OPTICS`): seconds taken.

    The fits are those of :func:`labrig.psf_archive.fit_session` per kind of sample (same profiles, seeds,
    fingerprints and records), run in ``workers`` processes (:func:`run_fits`) and written in the serial
    order."""
    from labrig.psf_archive import FitJob, plan_fits, write_fit
    from labrig.session import open_session

    t0 = time.perf_counter()
    # The white reference's frames divide out vignetting and pixel response. The beam (0.05 mm waist in the rig
    # file) is left out of the model: it matters only inside the excluded saturated core, and convolving it
    # makes each fit much slower (`labrig fit-psf --beam-waist-mm` does it when wanted).
    with open_session(session_path, "a") as session:
        whites = [c.name for c in session.captures(kind="white")]
        groups: dict[str, list[str]] = {}
        for c in session.captures(kind="psf"):
            if c.sample is not None:
                kind = "skin" if c.sample == "skin" else "phantom"
                groups.setdefault(kind, [])
                if c.sample not in groups[kind]:
                    groups[kind].append(c.sample)
        jobs = (job for kind, samples in groups.items()
                for job in plan_fits(session, model="mc", settings=SAMPLE_OPTICS[kind], seed=seed,
                                     flat_capture=whites[-1] if whites else None, samples=samples)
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
    rep.heading("2. PSF fits (exact transport, emcee)")
    rep.text("Each laser line's PSF capture is merged over its exposure bracket (saturated samples excluded), "
             "reduced to a radial profile from the raw Bayer samples of the line's channel, and fitted by emcee "
             "(stopping on convergence) with the exact-transport 'mc' model: one Monte Carlo run per (g, n), "
             "scaled to each (μa, μs'), scored as the camera sees it through the crossed analyzer, with the "
             "model's own Monte Carlo variance in the likelihood (g 0.6, n 1.41 for the phantoms; g 0.8, n 1.4 "
             "for skin). The white reference divides out vignetting first. Each fit reports its checks: "
             "converged, informative (signal, no posterior piled at a prior bound), adequate (χ², runs, "
             "jitter against the stated noise) and identifiable (μa and μs' separately, or only μeff).")
    rep.table(["sample", "line", "μa (1/mm, 95 %)", "μs' (1/mm, 95 %)", "μeff (1/mm, 95 %)", "checks", "s"],
              [[r["sample"], r["line"], r["summary"].get("mua"), r["summary"].get("musp"),
                r["summary"].get("mueff"),
                "passed" if r["checks_ok"] else "; ".join(str(w).split(":")[0] for w in r["warnings"]),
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
                         n_pixels=arrays["n_pixels"], channel=example["channel"], r_sd_mm=arrays.get("r_sd_mm"))
    model = get_model("mc", **example["settings"])
    result = archived_fit(arrays, attrs)  # the archived chain: the fit is not made again for its figures
    rep.figure(profile_figure(prof, result, model), f"{example['sample']}, {example['line']} line: the radial "
               "profile with the posterior median, 68/95 % bands, and normalized residuals.", "psf_profile")
    rep.figure(corner_figure(result), "Posterior of the same fit (corner plot).", "psf_corner")


# ----------------------------------------------------------------------------------------------------------
# 3. the phantom validation


def phantom_images(session: Any, specs: dict[str, Any]) -> tuple[dict[str, np.ndarray], float | None]:
    """The diffuse image of every phantom of the series with a fitted PSF (the last pair of each):
    (sample -> image, pixel pitch in mm or None when there is none)."""
    from labrig.pipeline import pair_images

    phantoms = [s for s in PHANTOMS if s in specs]
    images = {}
    pixel_mm = None
    for cap in session.captures(kind="pair"):
        if cap.sample in phantoms:
            pi = pair_images(session, cap)
            images[cap.sample] = pi.diffuse
            pixel_mm = pi.pixel_mm
    return images, pixel_mm


def validate(images: dict[str, np.ndarray], specs: dict[str, Any], pixel_mm: float | None) -> list[Any]:
    """The paper's validation: each phantom synthesized from the most scattering one with the fitted PSFs and
    compared with its own image (:func:`labrig.analysis.validation.compare_phantoms`); [] without the source
    phantom or a second one."""
    from labrig.analysis.validation import compare_phantoms

    if PHANTOMS[0] in images and len(images) > 1 and pixel_mm:
        transfers = {s: specs[s].transfers() for s in images}
        return compare_phantoms(images, transfers, PHANTOMS[0], pixel_mm)
    return []


def report_validation(rep: Any, images: dict[str, np.ndarray], comparisons: list[Any]) -> None:
    """Section 3: the validation errors, the profiles across the cuts and the images."""
    rep.heading("3. The paper's phantom validation")
    rep.text("The 0.5 % phantom's diffuse image is deconvolved with its fitted PSF and convolved with each other "
             "phantom's fitted PSF, then compared with that phantom's own image. Error: RMS difference over the "
             "RMS contrast of the target (0 = perfect, 1 = as wrong as a flat image), after per-channel mean "
             "normalization. 'Plain blur' is the best Gaussian blur of the RGB image, its width fitted to the "
             "target: the paper's point is that no plain blur reproduces translucency.")
    rep.table(["target", "method", "best plain blur", "unprocessed source", "method (raw)", "plain blur (raw)",
               "target noise σ", "blur σ (mm)"],
              [[c.target, c.corrected_method, c.corrected_blur, c.corrected_source, c.error_method, c.error_blur,
                c.noise_target, c.blur_sigma_mm] for c in comparisons],
              caption="Validation errors per phantom (smaller is better). The first three are noise-corrected: the "
                      "target image's own sensor noise (σ, estimated from it) is removed from the difference and "
                      "from the contrast; the raw errors include it.")
    plt = _matplotlib()
    if not comparisons:
        return
    fig, axes = plt.subplots(len(comparisons), 1, figsize=(9, 2.4 * len(comparisons)), squeeze=False)
    for ax, c in zip(axes[:, 0], comparisons, strict=True):
        ax.plot(c.profile_x_mm, c.profile_target, "k-", lw=1.5, label=f"{c.target} (own image)")
        ax.plot(c.profile_x_mm, c.profile_method, "C0-", lw=1, label="synthesized (method)")
        ax.plot(c.profile_x_mm, c.profile_blur, "C3--", lw=1, label="best plain blur")
        ax.plot(c.profile_x_mm, c.profile_source, ":", color="0.5", lw=1, label="source (0.5 %)")
        ax.set_ylabel("luminance")
        ax.legend(fontsize=7, loc="lower right")
    axes[-1, 0].set_xlabel("x (mm)")
    rep.figure(fig, "Luminance profiles across the cuts (as the paper's Fig. 7).", "profiles")
    fig, axes = plt.subplots(len(comparisons), 3, figsize=(10, 2.6 * len(comparisons)), squeeze=False)
    for row, c in zip(axes, comparisons, strict=True):
        # per-channel mean-normalized, as the validation compares the synthesized and blurred images
        own = images[c.target] / np.mean(images[c.target], axis=(0, 1))
        top = float(np.percentile(own, 99.5))  # one display scale per row: the captured image's
        for ax, img, title in zip(row, (own, c.synthesized, c.blurred),
                                  (f"{c.target}", "synthesized", "plain blur"), strict=True):
            ax.imshow(_show(img, top))
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    rep.figure(fig, "Each phantom's own image, the synthesized one and the best plain blur, each normalized by "
                    "its per-channel mean as the errors are, each row on the captured image's display scale.",
               "phantoms")


# ----------------------------------------------------------------------------------------------------------
# 4. the face


def face_targets(src: Any) -> dict[float, Any]:
    """The target PSFs of the face's translucency change: its own PSF with the mean free path times each of
    :data:`FACE_SCALES`."""
    return {k: src.scaled(k) for k in FACE_SCALES}


def face_uncertainty(session: Any, prep: Any, src: Any, pixel_mm: float, scale: float) -> np.ndarray | None:
    """The per-pixel sd of the face's x``scale`` edit from the skin fit's posterior (as ``labrig translucency
    --uncertainty`` computes it), or None when the fits hold no chain."""
    from labrig.analysis.edit_uncertainty import result_sd
    from labrig.psf_archive import posterior_covariances
    from labrig.retouch import retouch

    try:
        covs = posterior_covariances(session, "skin", src.model)
    except ArchiveError:
        return None
    sd, _ = result_sd(lambda s, t: retouch(prep, s, t, pixel_mm).image, src, covs, lambda s: s.scaled(scale))
    return sd


def basis_angles(sep_ica: Any, truth: Any) -> list[list[Any]]:
    """Angles (deg) between the ICA pigment vectors and the simulated skin's true ones (sign ignored)."""
    skin = truth.sample("skin").skin
    out = []
    for label, est, true in (("ICA melanin", sep_ica.B[:, 0], skin.b_melanin),
                             ("ICA hemoglobin", sep_ica.B[:, 1], skin.b_hemoglobin)):
        t = np.asarray(true) / np.linalg.norm(true)
        e = est / np.linalg.norm(est)
        out.append([f"{label}: angle to the true vector (deg)", float(np.degrees(np.arccos(np.clip(abs(e @ t), -1, 1))))])
    return out


def separation_rows(sep_ica: Any, choice: Any, truth: Any) -> list[list[Any]]:
    """The pigment separation's table: the ICA score and vectors, the basis used and why, and with a
    simulated world the angles to the true vectors."""
    sep_rows: list[list[Any]] = [["ICA separation score (deg, smaller is better)", getattr(sep_ica, "score", float("nan"))],
                ["sensor noise share of the colour variance (corrected for when 1-50 %)",
                 sep_ica.diagnostics.get("noise_fraction", float("nan"))],
                ["ICA melanin vector (RGB)", np.round(sep_ica.B[:, 0], 4).tolist()],
                ["ICA hemoglobin vector (RGB)", np.round(sep_ica.B[:, 1], 4).tolist()],
                ["both ICA vectors physical (non-negative)", bool(sep_ica.diagnostics.get("physical"))],
                ["basis used for the translucency change", ("ICA" if choice.source == "ica"
                                                            else "published default vectors")
                 + f" ({choice.reason})"]]
    if truth is not None:
        sep_rows += basis_angles(sep_ica, truth)
        if choice.source != "ica":  # the basis the edit used is not the ICA one: its own error, said
            used = SimpleNamespace(B=np.column_stack([choice.melanin, choice.hemoglobin]))
            sep_rows += [[row[0].replace("ICA", "basis used,"), row[1]] for row in basis_angles(used, truth)]
    return sep_rows


def report_face(rep: Any, session: Any, specs: dict[str, Any], truth: Any, *, seed: int) -> None:
    """Section 4: the face's pigments separated, its translucency changed with its own fitted PSF."""
    from labrig.pipeline import pair_images

    rep.heading("4. Translucency change on a face")
    skin_pairs = [c for c in session.captures(kind="pair") if c.sample == "skin"]
    if not (skin_pairs and "skin" in specs):
        rep.text("No face capture with a fitted PSF in this session.")
        return
    import dataclasses

    from labrig.retouch import centred_basis, prepare, retouch
    from labrig.ui.figures_components import components_figure

    pi = pair_images(session, skin_pairs[-1])
    # The path of `labrig translucency SESSION.h5` (labrig.retouch): the diffuse is divided by the white
    # reference (white 1), the skin map finds the skin, the basis comes from superpixels with R and B centred
    # on their tile (channels compared at one point) under the one basis policy, the edit runs on the skin.
    pi_c = pair_images(session, skin_pairs[-1], centre=True)
    prep = prepare(pi.diffuse, "linear16", basis="default", usable=pi.valid, pixel_mm=pi.pixel_mm, white=np.ones(3))
    choice, sep_ica = centred_basis(pi_c, prep.skin.weight, rng=seed)
    prep = dataclasses.replace(prep, basis=choice)
    if sep_ica is not None:
        rep.figure(components_figure(sep_ica, image_rgb=pi_c.diffuse), "ICA pigment separation of the face: "
                   "melanin, hemoglobin and shading maps.", "components")
    src = specs["skin"]
    results = {k: retouch(prep, src, tgt, pi.pixel_mm) for k, tgt in face_targets(src).items()}
    sd = face_uncertainty(session, prep, src, pi.pixel_mm, 2.0)
    plt = _matplotlib()
    fig, axes = plt.subplots(1, 4 if sd is not None else 3, figsize=(14.5 if sd is not None else 11, 3.6))
    top = float(np.percentile(pi.diffuse + pi.specular, 99.5))
    for ax, img, title in zip(axes, (pi.diffuse + pi.specular, results[2.0].image + pi.specular,
                                     results[0.5].image + pi.specular),
                              ("captured", "more translucent (mfp x2)", "less translucent (mfp x0.5)"),
                              strict=False):
        ax.imshow(_show(img, top))
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    caption = "The simulated face, and its translucency changed with its own fitted PSF."
    if sd is not None:
        rel = sd.mean(axis=2) / np.maximum(results[2.0].image.mean(axis=2), 1e-12)
        im = axes[3].imshow(100 * rel, cmap="magma")
        axes[3].set_title("x2: sd from the PSF posterior (%)", fontsize=9)
        axes[3].axis("off")
        fig.colorbar(im, ax=axes[3], fraction=0.046)
        caption += (" Right: the x2 result's per-pixel standard deviation from the skin fit's posterior, relative to "
                    f"the value (median {100 * float(np.median(rel)):.2g} %; `labrig translucency --uncertainty`, the "
                    "delta method through one extra edit per PSF parameter).")
    rep.figure(fig, caption, "face")
    rep.text("What the edit did (the lines `labrig translucency` prints): " + "; ".join(prep.describe()) + ".")
    if sep_ica is None:
        rep.text(f"Pigment separation: {choice.describe()}.")
        return
    rep.table(["quantity", "value"], separation_rows(sep_ica, choice, truth), caption="Pigment separation of the "
              "face (independent component "
              "analysis on the skin colour plane), against the simulated skin's true pigment vectors. The "
              "simulated skin blurs hemoglobin by the dermis' PSF (red: a diffusion length of several mm), so the density "
              "model holds only approximately: the hemoglobin direction the ICA finds is the blurred one, "
              "about 12 degrees from the absorption direction even for noise-free, co-sited colours; and were "
              "the model exact, this frame's own smooth maps would still give up to about 2 degrees "
              "noise-free and 4 with noise on some seeds (bench/separation_blur.py). The Bayer "
              "superpixels' R and B are moved to the tile centre before the split, and the sensor noise "
              "(correlated between neighbours by that move) is corrected for, so neither adds to it.")


def report_photo(rep: Any, name: str = "grace_hopper") -> dict[str, float] | None:
    """Section 4b: a real photograph that ships in an installed package (labrig.ui.photos) through the path of
    ``labrig translucency`` (labrig.retouch), with its skin map; scored on the hand-drawn regions."""
    from labrig.ui import photos

    rep.heading("4b. The same tools on a real photograph")
    path = photos.photo_path(name)
    if path is None:
        rep.text(f"Not run: {photos.PHOTOS[name].package}, which ships the photograph, is not installed.")
        return None
    from labrig.analysis.translucency import parse_psf_spec
    from labrig.imageio import read_image
    from labrig.retouch import prepare, retouch

    img = read_image(path)
    src = parse_psf_spec(photos.SOURCE_PSF)
    p = photos.PIXEL_MM
    prep = prepare(img.rgb, img.encoding, pixel_mm=p, chroma_subsampling=img.chroma_subsampling)
    up = retouch(prep, src, src.scaled(2.0), p)
    down = retouch(prep, src, src.scaled(0.5), p)
    photo = photos.PHOTOS[name]
    hw = img.rgb.shape[:2]
    face = photos.region_mask(hw, photo.face, cut=photo.face_cut)
    other = photos.region_mask(hw, boxes=photo.not_skin)
    c0, c_up = photos.codes8(img.rgb), photos.codes8(up.image)
    scores = {"face mean colour shift at x2 (largest channel, %)":
              100 * float(np.max(np.abs(up.image[face].mean(0) / img.rgb[face].mean(0) - 1))),
              "largest change outside the skin at x2 (8-bit levels)": float(np.max(np.abs(c_up[other] - c0[other]))),
              "pixels newly clipped at x2 (%)": 100 * float(np.mean(np.any(up.image > 1, 2) & ~np.any(img.rgb >= 1, 2))),
              "drawn face skin inside the skin map (%)": 100 * float(np.mean(prep.skin.weight[face] > 0))}
    plt = _matplotlib()
    fig, axes = plt.subplots(1, 4, figsize=(13, 4.2))
    skin = np.repeat(prep.skin.weight[..., None], 3, axis=2)
    for ax, im, title in zip(axes, (img.rgb, skin, up.image, down.image),
                             ("photograph", "skin map (weight)", "more translucent (x2)", "less translucent (x0.5)"),
                             strict=True):
        ax.imshow(_show(im, 1.0) if im is not skin else skin)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    rep.figure(fig, f"{photo.credit}: the README's command (`labrig translucency {os.path.basename(path)} -o out.png "
                    f"--source-psf {photos.SOURCE_PSF} --pixel-mm {p} --scale 2`, and `--scale 0.5`), through the same "
                    "code. Only the skin changes; every other pixel is the input's.", "photo")
    rep.text("What the command prints: " + "; ".join(prep.describe()) + "; delivered at x0.5: "
             + ", ".join(f"{ch} {'all frequencies' if f is None else f'up to {f:.2g} cycles/mm'}"
                         for ch, f in zip("RGB", down.report["delivered_to"], strict=True)) + ".")
    rep.table(["on the regions drawn by hand", "value"], [[k, v] for k, v in scores.items()],
              caption="Scores on the hand-drawn face and non-skin regions (labrig/ui/photos.py); "
                      "`python bench/real_images.py` compares both photographs with the plain method.")
    return scores


# ----------------------------------------------------------------------------------------------------------
# 5. Monte Carlo ground truth, and the end


#: The Monte Carlo section's stated target: the median relative standard error of the pixels of each image's
#: profile across the cuts (the images are averaged along them), reached in rounds of 10 000 photons (16 batches
#: of 625), at most 200 000; each PSF gets 50 000 photons (its transfer integrates all its radial bins).
MC_TARGET_ERROR = 0.05
MC_MAX_PHOTONS = 200_000
MC_BATCH_PHOTONS = 625
MC_PSF_PHOTONS = 50_000


def monte_carlo(seed: int) -> Any:
    """The Monte Carlo section's experiment (:func:`labrig.sim.mc_experiment.run_experiment`) to
    :data:`MC_TARGET_ERROR`."""
    from labrig.sim.mc_experiment import run_experiment

    return run_experiment(seed=seed, photons=MC_MAX_PHOTONS, psf_photons=MC_PSF_PHOTONS,
                          target_error=MC_TARGET_ERROR, batch_photons=MC_BATCH_PHOTONS)


class Alongside:
    """A call running in a process of its own (:func:`start_monte_carlo`): :meth:`result` waits for it,
    :meth:`stop` ends the process (where the demo stops before it needs the result)."""

    def __init__(self, func: Any, *args: Any) -> None:
        import multiprocessing

        # spawn, not fork: a fresh process whatever threads this one has started
        self._pool = multiprocessing.get_context("spawn").Pool(1, initializer=_fit_worker_init)
        self._async = self._pool.apply_async(func, args)
        self._pool.close()  # no more work: the process ends when its one call is done

    def result(self) -> Any:
        out = self._async.get()
        self._pool.join()
        return out

    def stop(self) -> None:
        self._pool.terminate()
        self._pool.join()


def start_monte_carlo(seed: int) -> Alongside | None:
    """:func:`monte_carlo` started in a process of its own with one numba thread, so it uses the core the
    capture and the single-threaded stages leave idle; None where the simulator is not installed. Its images
    depend on the seeds and batches, not on the threads."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        return None
    return Alongside(monte_carlo, seed)


def report_monte_carlo(rep: Any, *, seed: int, pending: Any = None) -> float | None:
    """Section 5: the numerical phantoms (labrig.ui.phantoms_report) to :data:`MC_TARGET_ERROR` (from
    ``pending``, a future of :func:`start_monte_carlo`, where given), or why they were not run: the
    experiment's own seconds, or None."""
    try:
        from labrig.ui.phantoms_report import report_section

        res = pending.result() if pending is not None else monte_carlo(seed)
        report_section(rep, result=res)
        return float(res.seconds)
    except ImportError as err:
        rep.text(f"Monte Carlo numerical phantoms not run: {err}")
        return None


def finish_report(rep: Any, timings: dict[str, float], background: dict[str, float] | None = None) -> Path:
    """The timings' table (stages one after the other, then work run alongside them), then the report
    written: the path of its index.html."""
    rep.heading("Timings")
    rep.table(["stage", "seconds"], [[k, v] for k, v in timings.items()]
              + [[f"{k} (alongside the stages, in its own process)", v] for k, v in (background or {}).items()])
    return Path(rep.write())


def timing_table(timings: dict[str, float], background: dict[str, float] | None = None) -> str:
    """Where the demo's time went, as text for the terminal: one line per stage, its seconds and share, then
    the total; then the work that ran alongside the stages (in its own process: its time is not added)."""
    total = sum(timings.values())
    extra = background or {}
    width = max([len(k) for k in [*timings, *extra]] + [len("total")])
    lines = [f"{'stage':<{width}}  {'seconds':>8}  {'share':>6}"]
    lines += [f"{k:<{width}}  {v:8.1f}  {100 * v / total if total > 0 else 0.0:5.1f}%" for k, v in timings.items()]
    lines.append(f"{'total':<{width}}  {total:8.1f}")
    lines += [f"{k:<{width}}  {v:8.1f}  alongside (own process, from the start; its stage above is the wait)"
              for k, v in extra.items()]
    return "\n".join(lines)


def run_demo(out_dir: str | Path, *, rig: str = "sim", seed: int | None = None, progress: bool = True,
             mc: bool = True, workers: int | None = None) -> DemoResult:
    """Run every stage into ``out_dir`` (a new ``session.h5`` and ``report/``); see the module docstring.
    ``workers``: processes for the PSF fits (default one per core). ``timings`` says where the time went,
    per stage (the report's sections and figures are counted with their stage)."""

    seed0 = seed or 0
    session_path, rep = start_report(out_dir)
    # the Monte Carlo section needs nothing of the session: it runs alongside from the start
    pending = start_monte_carlo(seed0) if mc else None
    try:
        return _stages(rep, session_path, rig=rig, seed=seed0, progress=progress, workers=workers,
                       pending=pending, mc=mc)
    finally:
        if pending is not None:
            pending.stop()  # ended already where the section was made; else not left running


def _stages(rep: Any, session_path: Path, *, rig: str, seed: int, progress: bool, workers: int | None,
            pending: Alongside | None, mc: bool) -> DemoResult:
    from labrig.session import open_session

    seed0 = seed
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    protocol, seconds = capture(rig, session_path, progress=progress)
    session = open_session(session_path, mode="a")
    truth = world_truth(session)
    report_capture(rep, session, protocol, seconds, truth)
    session.close()
    timings["capture"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    fit(session_path, seed=seed0, workers=workers)
    session = open_session(session_path, mode="a")
    rows, specs = report_fits(rep, session, truth, seed=seed0)
    timings["fits"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    images, pixel_mm = phantom_images(session, specs)
    comparisons = validate(images, specs, pixel_mm)
    report_validation(rep, images, comparisons)
    timings["validation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report_face(rep, session, specs, truth, seed=seed0)
    timings["face"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report_photo(rep)
    timings["photograph"] = time.perf_counter() - t0

    background: dict[str, float] = {}
    if mc:
        t0 = time.perf_counter()
        ran = report_monte_carlo(rep, seed=seed0, pending=pending)
        timings["monte_carlo"] = time.perf_counter() - t0  # with `pending`: the wait for it and its section
        if ran is not None and pending is not None:
            background["monte_carlo"] = ran

    session.close()
    t0 = time.perf_counter()
    path = finish_report(rep, timings, background)
    timings["report"] = time.perf_counter() - t0
    return DemoResult(session_path=session_path, report_path=path, timings=timings, validation=comparisons,
                      background=background)
