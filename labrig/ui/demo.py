"""The main job, end to end on a rig (the simulated one by default): capture, fit, validate, edit, report.

1. Capture the shipped ``demo`` protocol: polarizer calibration, white reference, then the paper's five
   phantoms and a face (skin), each with a polarization pair and a laser-spot PSF per line.
2. Fit a diffusion-dipole PSF (emcee, with uncertainty) to every PSF capture; results go under /analysis.
3. The paper's validation: synthesize every phantom from the most scattering one (0.5 %) with the fitted
   PSFs, compare with its own image, and with the best plain RGB blur.
4. Change the face's translucency (more and less translucent) with its own fitted PSF.
5. On the simulated rig, compare the fitted parameters with the world's true ones.
6. Write an HTML report with the figures and tables, and print where it is.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labrig.errors import ArchiveError

CHANNEL_OF_LINE = {"red": 0, "green": 1, "blue": 2}


@dataclass
class DemoResult:
    session_path: Path
    report_path: Path
    timings: dict[str, float] = field(default_factory=dict)
    validation: list[Any] = field(default_factory=list)


def _matplotlib() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _show(img: np.ndarray) -> np.ndarray:
    """Linear RGB to a displayable sRGB-ish image (for figures only)."""
    x = np.clip(np.nan_to_num(img / max(np.percentile(img, 99.5), 1e-12)), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def run_demo(out_dir: str | Path, *, rig: str = "sim", seed: int | None = None, progress: bool = True,
             mc: bool = True) -> DemoResult:
    from labrig.analysis.separation import separate
    from labrig.analysis.translucency import change_translucency
    from labrig.analysis.validation import compare_phantoms
    from labrig.pipeline import pair_images
    from labrig.protocols import load_protocol, run_protocol
    from labrig.rig import load_rig
    from labrig.session import open_session
    from labrig.ui.report import Report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    session_path = out / "session.h5"
    if session_path.exists():
        raise ArchiveError(f"{session_path} exists: choose an empty output folder (-o)", path=str(session_path))
    timings: dict[str, float] = {}
    rep = Report(out / "report", "labrig demo: image-based control of skin translucency")
    rep.text("Everything below was produced by `labrig demo` on the simulated rig: the devices speak their real "
             "wire protocols to simulators acting on one simulated world; the camera renders physics with "
             "sensor noise. The world's true optical coefficients are known, so each estimate can be checked.")

    # 1. capture ------------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    rig_config = load_rig(rig)
    spec = load_protocol("demo")
    session = run_protocol(spec, rig_config, session_path, operator_name="labrig-demo", progress=progress)
    session.close()
    timings["capture"] = time.perf_counter() - t0
    session = open_session(session_path, mode="a")
    stats = session.calibration("run_stats") or {}
    rep.heading("1. Capture")
    rep.table(["quantity", "value"], [
        ["protocol", spec.name], ["captures", len(session.captures())], ["frames archived", stats.get("frames_archived")],
        ["metering frames (not archived)", stats.get("frames_metering")],
        ["dark captures taken / reused", f"{stats.get('darks_taken')} / {stats.get('darks_reused')}"],
        ["PSF bracket frames (taken / fixed bracket)", f"{stats.get('bracket_frames')} / {stats.get('bracket_frames_max')}"],
        ["laser energy delivered (mJ)", stats.get("laser_energy_mj")], ["capture time (s)", timings["capture"]],
    ], caption="What the protocol captured; frames it did not need were not taken.")
    cal = session.calibration("polarizer") or {}
    world_truth = None
    if session.sim_config:
        from labrig.sim.config import WorldConfig

        world_truth = WorldConfig.from_toml(session.sim_config)
    if cal:
        row = [["parallel (deg)", f"{cal['parallel_deg']:.2f} ± {cal['parallel_sigma_deg']:.2f}"],
               ["crossed (deg)", f"{cal['crossed_deg']:.2f} ± {cal['crossed_sigma_deg']:.2f}"]]
        if world_truth is not None:
            row.append(["true parallel (simulated world)", f"{world_truth.analyzer.offset_deg % 180:.2f}"])
        rep.table(["polarizer calibration", "value"], row)

    # 2. fits ---------------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    from labrig.psf_archive import fit_path, fit_rows, fit_session, fitted_specs

    session.close()
    # The lab knows its samples' refractive index (silicone phantoms and skin: about 1.4); the white
    # reference's frames divide out vignetting and pixel response. The beam (0.05 mm waist in the rig file) is
    # left out of the model: it matters only inside the excluded saturated core, and convolving it makes each
    # fit about 20 times slower (`labrig fit-psf --beam-waist-mm` does it when wanted).
    with open_session(session_path) as ro:
        whites = [c.name for c in ro.captures(kind="white")]
    fit_session(str(session_path), model="dipole", settings={"n": 1.41}, seed=seed or 0,
                flat_capture=whites[-1] if whites else None)
    session = open_session(session_path, mode="a")
    timings["fits"] = time.perf_counter() - t0
    rows = fit_rows(session)
    specs = fitted_specs(session)
    rep.heading("2. PSF fits (diffusion dipole, emcee)")
    rep.text("Each laser line's PSF capture is merged over its exposure bracket (saturated samples excluded), "
             "reduced to a radial profile from the raw Bayer samples of the line's channel, and fitted with the "
             "diffusion dipole (n = 1.41) by emcee, stopping on convergence; the white reference divides out "
             "vignetting first.")
    rep.table(["sample", "line", "μa median (1/mm)", "μa 95 %", "μs' median (1/mm)", "μs' 95 %", "converged", "s"],
              [[r["sample"], r["line"], r["mua_median"], r["mua_ci95"], r["musp_median"], r["musp_ci95"],
                r["converged"], r["seconds"]] for r in rows],
              caption="Posterior medians and 95 % intervals per sample and laser line.")
    if world_truth is not None:
        truth_rows = []
        for r in rows:
            try:
                s_true = world_truth.sample(r["sample"])
            except Exception:  # a sample the world does not have
                continue
            ch = "RGB".index(r["channel"])
            truth_rows.append([r["sample"], r["channel"], r["mua_median"], s_true.mua[ch], r["musp_median"],
                               s_true.musp[ch]])
        rep.table(["sample", "channel", "μa fitted", "μa true", "μs' fitted", "μs' true"], truth_rows,
                  caption="Fitted against the simulated world's true coefficients. The simulated camera renders "
                          "the dipole itself, so this checks capture, merge, profile and fit; the dipole's own "
                          "error against exact transport is measured in section 5 and the Monte Carlo tests.")

    # Figures of one fit: the profile on a log scale with the posterior band and residuals, and a corner plot.
    example = next((r for r in rows if r["sample"] == "phantom_0.5" and r["channel"] == "G"), rows[0] if rows else None)
    if example is not None:
        from labrig.analysis.psf_fit import fit_psf
        from labrig.analysis.psf_models import get_model
        from labrig.analysis.psf_profile import RadialProfile
        from labrig.ui.figures_psf import corner_figure, profile_figure

        found = session.analysis(fit_path(example["capture"], example["channel"], "dipole"))
        assert found is not None  # fit_rows only lists fits that are in the archive
        arrays, _attrs = found
        prof = RadialProfile(r_mm=arrays["r_mm"], value=arrays["value"], sigma=arrays["sigma"],
                             n_pixels=arrays["n_pixels"], channel=example["channel"], r_sd_mm=arrays.get("r_sd_mm"))
        model = get_model("dipole", **example["settings"])
        fit = fit_psf(prof, model, seed=seed or 0)  # the archived profile, refitted for the figure's chain
        rep.figure(profile_figure(prof, fit, model), f"{example['sample']}, {example['line']} line: the radial "
                   "profile with the posterior median, 68/95 % bands, and normalized residuals.", "psf_profile")
        rep.figure(corner_figure(fit), "Posterior of the same fit (corner plot).", "psf_corner")

    # 3. validation ---------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    phantoms = [s for s in ("phantom_0.5", "phantom_0.2", "phantom_0.15", "phantom_0.1", "phantom_0.05")
                if s in specs]
    images = {}
    pixel_mm = None
    for cap in session.captures(kind="pair"):
        if cap.sample in phantoms:
            pi = pair_images(session, cap)
            images[cap.sample] = pi.diffuse
            pixel_mm = pi.pixel_mm
    comparisons = []
    if "phantom_0.5" in images and len(images) > 1 and pixel_mm:
        transfers = {s: specs[s].transfers() for s in images}
        comparisons = compare_phantoms(images, transfers, "phantom_0.5", pixel_mm)
    timings["validation"] = time.perf_counter() - t0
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
    if comparisons:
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
            for ax, img, title in zip(row, (images[c.target] / np.mean(images[c.target]), c.synthesized, c.blurred),
                                      (f"{c.target}", "synthesized", "plain blur"), strict=True):
                ax.imshow(_show(img))
                ax.set_title(title, fontsize=8)
                ax.axis("off")
        rep.figure(fig, "Each phantom's own image, the synthesized one and the best plain blur.", "phantoms")

    # 4. the face -----------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    rep.heading("4. Translucency change on a face")
    skin_pairs = [c for c in session.captures(kind="pair") if c.sample == "skin"]
    if skin_pairs and "skin" in specs:
        pi = pair_images(session, skin_pairs[-1])
        from labrig.analysis.density import density

        d, valid, _report = density(pi.diffuse, np.ones(3), mask=pi.valid)
        # The basis from superpixels with R and B centred on their tile (channels compared at one point);
        # the maps for the translucency change from the plain ones, which the deconvolution's white-noise
        # estimate reads right.
        pi_c = pair_images(session, skin_pairs[-1], centre=True)
        d_c, valid_c, _ = density(pi_c.diffuse, np.ones(3), mask=pi_c.valid)
        sep_ica = separate(d_c, mask=valid_c, rng=seed or 0, noise_filters=pi_c.noise_filters)
        # One basis policy for the demo, the CLI and the app (labrig.analysis.basis.choose_basis).
        from labrig.analysis.basis import choose_basis

        choice = choose_basis(sep_ica)
        use_ica = choice.source == "ica"
        sep = separate(d, mask=valid, basis=(choice.melanin, choice.hemoglobin))
        from labrig.ui.figures_components import components_figure

        rep.figure(components_figure(sep_ica, image_rgb=pi_c.diffuse), "ICA pigment separation of the face: "
                   "melanin, hemoglobin and shading maps.", "components")
        src = specs["skin"]
        results = {}
        for k in (2.0, 0.5):
            tgt = src.scaled(k) if hasattr(src, "scaled") else None
            if tgt is None:
                from labrig.analysis.translucency import PSFSpec

                tgt = PSFSpec(src.model, tuple((mua / k, musp / k) for mua, musp in src.theta), src.settings)
            results[k] = change_translucency(pi.diffuse, pi.specular, sep, src, tgt, pi.pixel_mm, mask=valid)
        fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
        for ax, img, title in zip(axes, (pi.diffuse + pi.specular, results[2.0].image, results[0.5].image),
                                  ("captured", "more translucent (mfp x2)", "less translucent (mfp x0.5)"),
                                  strict=True):
            ax.imshow(_show(img))
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        rep.figure(fig, "The simulated face, and its translucency changed with its own fitted PSF.", "face")
        sep_rows = [["ICA separation score (deg, smaller is better)", getattr(sep_ica, "score", float("nan"))],
                    ["sensor noise share of the colour variance (corrected for when 1-50 %)",
                     sep_ica.diagnostics.get("noise_fraction", float("nan"))],
                    ["ICA melanin vector (RGB)", np.round(sep_ica.B[:, 0], 4).tolist()],
                    ["ICA hemoglobin vector (RGB)", np.round(sep_ica.B[:, 1], 4).tolist()],
                    ["both ICA vectors physical (non-negative)", bool(sep_ica.diagnostics.get("physical"))],
                    ["basis used for the translucency change", ("ICA" if use_ica else "published default vectors")
                     + f" ({choice.reason})"]]
        if world_truth is not None:
            skin = world_truth.sample("skin").skin
            for label, est, true in (("ICA melanin", sep_ica.B[:, 0], skin.b_melanin),
                                     ("ICA hemoglobin", sep_ica.B[:, 1], skin.b_hemoglobin)):
                t = np.asarray(true) / np.linalg.norm(true)
                e = est / np.linalg.norm(est)
                sep_rows.append([f"{label}: angle to the true vector (deg)",
                                 float(np.degrees(np.arccos(np.clip(abs(e @ t), -1, 1))))])
        rep.table(["quantity", "value"], sep_rows, caption="Pigment separation of the face (independent component "
                  "analysis on the skin colour plane), against the simulated skin's true pigment vectors. The "
                  "simulated skin blurs hemoglobin by the dermis' PSF (red: a diffusion length of several mm), so the density "
                  "model holds only approximately: the hemoglobin direction the ICA finds is the blurred one, "
                  "about 12 degrees from the absorption direction even for noise-free, co-sited colours; and were "
                  "the model exact, this frame's own smooth maps would still give up to about 2 degrees "
                  "noise-free and 4 with noise on some seeds (bench/separation_blur.py). The Bayer "
                  "superpixels' R and B are moved to the tile centre before the split, and the sensor noise "
                  "(correlated between neighbours by that move) is corrected for, so neither adds to it.")
    else:
        rep.text("No face capture with a fitted PSF in this session.")
    timings["face"] = time.perf_counter() - t0

    # 5. Monte Carlo ground truth (numerical phantoms) -------------------------------------------------------
    if mc:
        t0 = time.perf_counter()
        try:
            from labrig.ui.phantoms_report import report_section

            report_section(rep, seed=seed or 0)
        except ImportError as err:
            rep.text(f"Monte Carlo numerical phantoms not run: {err}")
        timings["monte_carlo"] = time.perf_counter() - t0

    rep.heading("Timings")
    rep.table(["stage", "seconds"], [[k, v] for k, v in timings.items()])
    session.close()
    path = rep.write()
    return DemoResult(session_path=session_path, report_path=path, timings=timings, validation=comparisons)
