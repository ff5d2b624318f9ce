"""The main job, end to end on a rig (the simulated one by default): capture, fit, validate, edit, report.

1. Capture the shipped ``demo`` protocol: polarizer calibration, white reference, then the paper's five
   phantoms and a face (skin), each with a polarization pair and a laser-spot PSF per line.
2. Fit an exact-transport PSF (the scaled Monte Carlo 'mc' model, MCMC, with uncertainty and the fit's checks)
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

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labrig.errors import ArchiveError
from labrig.ui.demo_face import (
    FACE_SCALES,
    basis_angles,
    face_targets,
    face_uncertainty,
    report_face,
    report_photo,
    separation_rows,
)
from labrig.ui.demo_fits import SAMPLE_OPTICS, archived_fit, fit, report_fit_figures, report_fits, run_fits, truth_rows
from labrig.ui.demo_mc import (
    MC_BATCH_PHOTONS,
    MC_MAX_PHOTONS,
    MC_PSF_PHOTONS,
    MC_TARGET_ERROR,
    Alongside,
    monte_carlo,
    report_monte_carlo,
    start_monte_carlo,
)
from labrig.ui.plotting import display_srgb, pyplot

#: The stages and what they compute, importable from here (the sections live in demo_fits, demo_face, demo_mc).
__all__ = ["DemoResult", "run_demo", "start_report", "capture", "world_truth", "report_capture", "polarizer_rows",
           "phantom_images", "validate", "report_validation", "finish_report", "timing_table", "PHANTOMS",
           "FACE_SCALES", "basis_angles", "face_targets", "face_uncertainty", "report_face", "report_photo",
           "separation_rows", "SAMPLE_OPTICS", "archived_fit", "fit", "report_fit_figures", "report_fits",
           "run_fits", "truth_rows", "MC_BATCH_PHOTONS", "MC_MAX_PHOTONS", "MC_PSF_PHOTONS", "MC_TARGET_ERROR",
           "Alongside", "monte_carlo", "report_monte_carlo", "start_monte_carlo"]
#: The paper's phantom series, most scattering first: the first is the source the others are synthesized from.
PHANTOMS = ("phantom_0.5", "phantom_0.2", "phantom_0.15", "phantom_0.1", "phantom_0.05")


@dataclass
class DemoResult:
    session_path: Path
    report_path: Path
    timings: dict[str, float] = field(default_factory=dict)  # wall seconds per stage, one after the other
    validation: list[Any] = field(default_factory=list)
    background: dict[str, float] = field(default_factory=dict)  # seconds of work run alongside the stages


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
    plt = pyplot()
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
            ax.imshow(display_srgb(img, top))
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    rep.figure(fig, "Each phantom's own image, the synthesized one and the best plain blur, each normalized by "
                    "its per-channel mean as the errors are, each row on the captured image's display scale.",
               "phantoms")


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

