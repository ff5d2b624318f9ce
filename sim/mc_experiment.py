"""The paper's numerical-phantom experiment (its Figs. 6 and 7) against exact light transport.

Tsumura et al. render phantoms of one cut geometry at several scattering levels and show that the most
scattering phantom's image, deconvolved with its PSF and convolved with another phantom's PSF, looks like
that phantom's image. Here every image and every PSF comes from the Monte Carlo simulator
(:mod:`labrig.sim.mc_phantom`): photons enter and leave through the real cut surface under a 45-degree
beam, so the shift-invariant kernel model is tested against transport it does not assume. The numbers say
how far the assumption holds; the plain-blur straw man is the best Gaussian blur (as in
:mod:`labrig.analysis.validation`).

``labrig sim phantoms -o DIR`` runs it alone and ``labrig demo`` puts it in its report (both through
:mod:`labrig.ui.phantoms_report`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.analysis.validation import PhantomComparison, compare_phantoms
from labrig.sim.mc_phantom import psf_of, radial_transfer, render_phantom, wrinkle_cuts
from labrig.sim.montecarlo import Layer

#: Reduced scattering of the five numerical phantoms (1/mm), most scattering first; mua, g, n shared.
MUSP = (2.5, 1.0, 0.75, 0.5, 0.25)
MUA, G, N = 0.02, 0.8, 1.4


@dataclass(frozen=True)
class ExperimentResult:
    names: tuple[str, ...]
    images: dict[str, np.ndarray]  # (ny, nx) radiance factor
    comparisons: list[PhantomComparison]
    noise_ratio_method: dict[str, float]  # RMS(method - target) / RMS(Monte Carlo standard error of target)
    noise_ratio_blur: dict[str, float]
    pixel_mm: float
    photons: int  # photons per image asked for (the most launched when target_error is given)
    seconds: float
    image_photons: dict[str, int] = field(default_factory=dict)  # photons each image was rendered with
    psf_photons: int = 0
    target_error: float | None = None  # median relative standard error of the pixels each image was run to
    image_se: dict[str, np.ndarray] = field(default_factory=dict)  # each image's Monte Carlo standard error


def run_experiment(*, pixel_mm: float = 0.1, shape: tuple[int, int] = (8, 64), photons: int = 200_000,
                   psf_photons: int = 100_000, seed: int = 0, musp: tuple[float, ...] = MUSP,
                   run_calls: Any = None, target_error: float | None = None,
                   batch_photons: int | None = None) -> ExperimentResult:
    """Render the phantoms and their PSFs by Monte Carlo, then synthesize each from the most scattering one.

    The images are averaged along the cuts (the scene is invariant along them), so what is compared is each
    profile across the cuts. ``target_error``: render each image in rounds of photons until the median relative
    standard error of its pixels is at most this, or ``photons`` were launched
    (:func:`labrig.sim.mc_phantom.render_phantom`; a round is 16 batches of ``batch_photons``).

    ``run_calls``: a function taking a list of zero-argument calls and returning their results in order (e.g.
    labrig.batch.mapper, on a Dask cluster); default: one after the other here. The results do not depend on it."""
    from functools import partial

    t0 = time.perf_counter()
    field_mm = shape[1] * pixel_mm
    geometry = wrinkle_cuts(field_mm)
    r_edges = np.concatenate([[0.0], np.geomspace(pixel_mm / 4, field_mm, 60)])
    images: dict[str, np.ndarray] = {}
    errors: dict[str, np.ndarray] = {}
    transfers: dict[str, Any] = {}
    names = [f"musp={sp:g}" for sp in musp]
    calls = []
    for k, sp in enumerate(musp):
        medium = Layer(mua=MUA, mus=sp / (1 - G), g=G, n=N)
        calls += [partial(render_phantom, medium, geometry, pixel_mm, shape, photons, seed=seed + k,
                          target_error=target_error, batch_photons=batch_photons),
                  partial(psf_of, medium, r_edges, psf_photons, seed=seed + 100 + k)]
    done = [c() for c in calls] if run_calls is None else list(run_calls(calls))
    for k, (sp, name) in enumerate(zip(musp, names, strict=True)):
        img, psf = done[2 * k], done[2 * k + 1]
        images[name] = np.asarray(img, dtype=np.float64)
        errors[name] = np.asarray(img.se, dtype=np.float64)
        t = radial_transfer(psf.r_edges, psf.R_r, name=f"mc_psf_{sp:g}")
        transfers[name] = (t, t, t)
    rgb = {n: np.repeat(im[..., None], 3, axis=2) for n, im in images.items()}
    comps = compare_phantoms(rgb, transfers, names[0], pixel_mm, margin_px=2)
    # Against the Monte Carlo noise of the target: ~1 means "as close as the target's own noise allows".
    m = 2
    nr_method, nr_blur = {}, {}
    for c in comps:
        tgt = images[c.target]
        se = errors[c.target][:, m:-m] / np.mean(tgt[:, m:-m])
        floor = float(np.sqrt(np.mean(se**2)))
        t_n = tgt[:, m:-m] / np.mean(tgt[:, m:-m])
        nr_method[c.target] = float(np.sqrt(np.mean((c.synthesized[:, m:-m, 0] - t_n) ** 2)) / floor)
        nr_blur[c.target] = float(np.sqrt(np.mean((c.blurred[:, m:-m, 0] - t_n) ** 2)) / floor)
    return ExperimentResult(tuple(names), images, comps, nr_method, nr_blur, pixel_mm, photons,
                            time.perf_counter() - t0, image_photons={n: int(done[2 * k].photons)
                                                                     for k, n in enumerate(names)},
                            psf_photons=int(psf_photons), target_error=target_error, image_se=errors)
