"""The numerical-phantom experiment (labrig.sim.mc_experiment) as a report section and as the
``labrig sim phantoms`` command."""

from __future__ import annotations

import argparse
from typing import Any

from labrig.argtypes import int_in
from labrig.sim.mc_experiment import MUA, MUSP, ExperimentResult, G, N, run_experiment
from labrig.ui.plotting import pyplot


def report_section(rep: Any, *, seed: int = 0, photons: int = 200_000, psf_photons: int | None = None,
                   target_error: float | None = None, batch_photons: int | None = None,
                   run_calls: Any = None, result: ExperimentResult | None = None) -> ExperimentResult:
    """Run the experiment and add its table and figures to a :class:`labrig.ui.report.Report`.

    ``photons`` per image and ``psf_photons`` per PSF (default: ``photons``); with ``target_error`` each image
    is rendered until the median relative standard error of its profile's pixels is at most that, ``photons``
    at most (:func:`labrig.sim.mc_experiment.run_experiment`). ``result``: an experiment already run (e.g. in
    another process), reported as it is; the other arguments are then not used."""
    if result is None:
        psf_n = photons if psf_photons is None else psf_photons
        result = run_experiment(seed=seed, photons=photons, psf_photons=psf_n, run_calls=run_calls,
                                target_error=target_error, batch_photons=batch_photons)
    res = result
    rep.heading("5. Numerical phantoms by Monte Carlo (the paper's Figs. 6-7, against exact transport)")
    rep.text(f"Five semi-infinite media (μs' = {', '.join(f'{m:g}' for m in MUSP)} /mm; μa = {MUA} /mm, g = {G}, "
             f"n = {N}) with the same V-shaped cuts, lit from 45 degrees and imaged from 0 degrees, all by Monte "
             f"Carlo ({photons_text(res)}). Each phantom is synthesized from the most "
             "scattering one with the Monte Carlo PSFs and compared with its own Monte Carlo image.")
    rep.text("Reading the numbers: the method predicts each image from the source image and two PSFs only, while "
             "the plain blur's width is fitted to the target itself (an oracle). A ratio near 1 to the Monte Carlo "
             "noise means the difference cannot be told from the simulation's noise; at 2 million photons per "
             "image (`labrig sim phantoms --photons 2000000`, about 12 minutes here) the method's ratios were "
             "2.6-4.0 and the best blur's 2.6-2.9: the shift-invariant kernel built from the normal-incidence PSF "
             "holds only roughly for cut surfaces under 45-degree light.")
    rep.table(["target", "error: method", "error: best plain blur", "error: unprocessed source",
               "method / MC noise", "plain blur / MC noise"],
              [[c.target, c.error_method, c.error_blur, c.error_source, res.noise_ratio_method[c.target],
                res.noise_ratio_blur[c.target]] for c in res.comparisons],
              caption="Errors as in section 3 (RMS difference over the target's RMS contrast), and the RMS "
                      "difference over the target's Monte Carlo standard error (1 = within the simulation's "
                      "noise). Where the cut contrast of a very translucent phantom is below the noise, the "
                      "contrast-normalized error is near 1 for any image: read the noise ratio there.")
    plt = pyplot()

    fig, axes = plt.subplots(len(res.comparisons), 1, figsize=(9, 2.2 * len(res.comparisons)), squeeze=False)
    for ax, c in zip(axes[:, 0], res.comparisons, strict=True):
        ax.plot(c.profile_x_mm, c.profile_target, "k-", lw=1.5, label=f"{c.target} (Monte Carlo)")
        ax.plot(c.profile_x_mm, c.profile_method, "C0-", lw=1, label="synthesized from μs'=2.5")
        ax.plot(c.profile_x_mm, c.profile_blur, "C3--", lw=1, label="best plain blur")
        ax.legend(fontsize=7, loc="lower right")
        ax.set_ylabel("radiance (norm.)")
    axes[-1, 0].set_xlabel("x across the cuts (mm)")
    rep.figure(fig, "Profiles across the cuts: Monte Carlo images and their synthesis.", "mc_profiles")
    return res


def photons_text(res: ExperimentResult) -> str:
    """How many photons the images and PSFs had, and why (the target error where one was set)."""
    if res.target_error is None:
        if res.psf_photons == res.photons:
            return f"{res.photons} photons per image and per PSF"
        return f"{res.photons} photons per image, {res.psf_photons} per PSF"
    reached = ", ".join(f"{n.split('=')[-1]}: {p}" for n, p in res.image_photons.items())
    return (f"the images are invariant along the cuts, so each is averaged along them and what is compared is "
            f"its profile across the cuts; each image was rendered in rounds of photons until the median "
            f"relative standard error of that profile's pixels was at most {100 * res.target_error:g} % "
            f"(at most {res.photons} photons): μs' {reached} photons; {res.psf_photons} photons per PSF")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", default="mc-phantoms", help="report folder [mc-phantoms]")
    parser.add_argument("--photons", type=int_in(1, 10**10, "photons per image and per PSF"), default=200_000,
                        help="photons per image and per PSF [200000]")
    parser.add_argument("--seed", type=int_in(0, 2**63 - 1, "a non-negative seed"), default=0)
    parser.add_argument("--scheduler", nargs="?", const="local", default=None, metavar="ADDRESS",
                        help="render the images and PSFs on Dask workers: alone, an embedded cluster; or "
                             "tcp://HOST:8786 (labrig[distributed]; the same result as without)")


def run(args: argparse.Namespace) -> int:
    from labrig.ui.report import Report

    rep = Report(args.output, "labrig: numerical phantoms by Monte Carlo")
    if getattr(args, "scheduler", None) is not None:
        from labrig.batch import connect, mapper

        with connect(args.scheduler) as cl:
            res = report_section(rep, seed=args.seed, photons=args.photons, run_calls=mapper(cl.client))
    else:
        res = report_section(rep, seed=args.seed, photons=args.photons)
    path = rep.write()
    for c in res.comparisons:
        print(f"{c.target:<12} error method {c.error_method:.3f}  best plain blur {c.error_blur:.3f}  "
              f"(/MC noise: {res.noise_ratio_method[c.target]:.2f} vs {res.noise_ratio_blur[c.target]:.2f})")
    print(f"report: {path}  ({res.seconds:.0f} s)")
    return 0
