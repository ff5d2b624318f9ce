"""``labrig fit-psf``: fit a PSF model to a radial profile (CSV) and print the posterior as JSON.

    labrig fit-psf --profile FILE.csv --model dipole --n 1.4 [--seed S] [--beam-waist-mm W]

The CSV has a header row naming ``r_mm``, ``intensity`` and ``sigma`` (other columns ignored), then one row
per radial bin; '#' lines are metadata (as written by ``RadialProfile.to_csv``). The JSON printed is
``{"model", "settings", "params": {name: {"median", "ci68", "ci95"}}, "diagnostics": {"converged",
"acceptance_fraction", "tau", "ess", "steps", "seconds"}, "criteria", "amplitude_mode", ...}``.

``labrig fit-psf SESSION.h5`` (archive mode) fits every PSF capture of a session; see
:func:`run_session`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from labrig.argtypes import int_in
from labrig.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit-psf", help="fit a PSF model (emcee) to a radial profile CSV or a session's PSF captures",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", nargs="?", help="a session archive (SESSION.h5): fit every PSF capture in it")
    p.add_argument("--profile", help="radial profile CSV (r_mm, intensity, sigma)")
    p.add_argument("--model", default="dipole",
                   help="dipole | multipole | sog | normalized_diffusion | exponential [dipole]")
    p.add_argument("--n", type=float, default=1.4, help="sample refractive index, ambient 1 [1.4]")
    p.add_argument("--beam-waist-mm", type=float, default=0.0, help="1/e^2 radius of the laser beam, mm [0]")
    p.add_argument("--thickness-mm", type=float, default=None, help="slab thickness for --model multipole (mm)")
    p.add_argument("--channel", default=None, help="R, G or B: the d'Eon table column for --model sog")
    p.add_argument("--amplitude", choices=("free", "fixed"), default="free",
                   help="free: fit a scale factor (default); fixed: the profile is R(r) in 1/mm^2")
    p.add_argument("--seed", type=int_in(0, 2**63 - 1, "a non-negative seed"), default=0,
                   help="random seed of the sampler [0]")
    p.add_argument("--max-steps", type=int_in(100, 10**8, "MCMC steps, at least one convergence check"),
                   default=20000, help="cap on MCMC steps [20000]")
    p.add_argument("--nwalkers", type=int_in(8, 10**5, "walkers, at least twice the parameters"), default=64,
                   help="ensemble size [64]")
    p.add_argument("--lsq", action="store_true", help="also report the least-squares fit and its covariance")
    p.add_argument("--indent", type=int, default=2, help="JSON indent [2]")
    g = p.add_argument_group("session mode")
    g.add_argument("--bins", type=int, default=40, help="log-spaced radial bins per profile [40]")
    g.add_argument("--gain-e-per-count", type=float, default=None,
                   help="camera conversion gain at unit gain (else the session's 'camera' calibration; without "
                        "either, per-bin errors come from the pixel scatter alone)")
    g.add_argument("--read-noise-e", type=float, default=None, help="camera read noise, electrons RMS")
    g.add_argument("--refit", action="store_true", help="fit again even where a fit for the same inputs exists")
    g.add_argument("--flat-capture", default=None, metavar="NAME",
                   help="capture of a uniformly lit diffuser: divide out vignetting and pixel response")
    p.set_defaults(func=run)


def model_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Settings for :func:`get_model` from the command line (only those the model takes)."""
    s: dict[str, Any] = {"beam_waist_mm": args.beam_waist_mm}
    if args.model in ("dipole", "multipole"):
        s["n"] = args.n
    if args.model == "multipole":
        if args.thickness_mm is None:
            raise ConfigError("--model multipole needs --thickness-mm (slab thickness in mm)", source="--thickness-mm")
        s["thickness_mm"] = args.thickness_mm
    elif args.thickness_mm is not None:
        raise ConfigError(f"--thickness-mm applies to --model multipole, not {args.model}", source="--thickness-mm")
    if args.model == "sog":
        s["channel"] = args.channel or "R"
    elif args.channel is not None:
        raise ConfigError(f"--channel applies to --model sog, not {args.model}", source="--channel")
    return s


def run(args: argparse.Namespace) -> int:
    if (args.profile is None) == (args.session is None):
        raise ConfigError("give either --profile FILE.csv or a SESSION.h5, not both or neither",
                          source="fit-psf")
    if args.session is not None:
        return run_session(args)
    import warnings

    from labrig._toml import read_text
    from labrig.analysis.psf_fit import fit_psf, fit_psf_lsq
    from labrig.analysis.psf_models import get_model
    from labrig.analysis.psf_profile import RadialProfile
    from labrig.errors import ConvergenceWarning

    path = Path(args.profile)
    text = read_text(path, "profile CSV")
    profile = RadialProfile.from_csv(text)
    model = get_model(args.model, **model_settings(args))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        fit = fit_psf(profile, model, amplitude=args.amplitude, seed=args.seed, max_steps=args.max_steps,
                      nwalkers=args.nwalkers)
    out = fit.to_dict()
    out["profile"] = {"path": str(path), "bins": int(profile.r_mm.size), "channel": profile.channel,
                      "units": profile.units}
    out["warnings"] = [str(w.message) for w in caught if issubclass(w.category, ConvergenceWarning)]
    for w in out["warnings"]:
        print(f"labrig fit-psf: warning: {w}", file=sys.stderr)
    if args.lsq:
        lsq = fit_psf_lsq(profile, model, amplitude=args.amplitude)
        out["least_squares"] = {
            "params": {n: {"best": float(b), "ci68": list(c68), "ci95": list(c95)}
                       for n, b, c68, c95 in zip(lsq.param_names, lsq.best, lsq.ci68, lsq.ci95, strict=True)},
            "chi2": lsq.chi2, "dof": lsq.dof, "seconds": lsq.seconds}
    print(json.dumps(out, indent=args.indent if args.indent > 0 else None))
    return 0


def run_session(args: argparse.Namespace) -> int:
    """Fit every PSF capture of a session and write the results under /analysis/psf/..."""
    summary = fit_session(args.session, model=args.model, settings=model_settings(args), seed=args.seed,
                          amplitude=args.amplitude, max_steps=args.max_steps, nwalkers=args.nwalkers,
                          gain_e_per_count=args.gain_e_per_count, read_noise_e=args.read_noise_e,
                          n_bins=args.bins, refit=args.refit, flat_capture=args.flat_capture)
    print(json.dumps(summary, indent=args.indent if args.indent > 0 else None))
    return 0


def _noise_params(session: Any, gain: float | None, read: float | None) -> tuple[float, float] | None:
    """(electrons per count, read noise in electrons) from the command line or a "camera" calibration."""
    if gain is not None and read is not None:
        return float(gain), float(read)
    cal = session.calibration("camera") or {}
    g = gain if gain is not None else cal.get("gain_e_per_count", cal.get("e_per_count"))
    r = read if read is not None else cal.get("read_noise_e")
    if g is None or r is None:
        return None
    return float(g), float(r)


def capture_rate(session: Any, cap: Any, noise: tuple[float, float] | None) -> tuple[Any, Any, Any, Any, list]:
    """HDR-merge one PSF capture: (rate counts/s, variance or None, valid, saturated, dark capture names)."""
    import numpy as np

    from labrig.analysis.raw import merge_exposures
    from labrig.errors import ArchiveError

    pf = cap.per_frame
    frames = cap.frames
    pattern = cap.attrs.get("bayer") or None
    dark_names = [str(d) for d in pf["dark"]] if "dark" in pf else []
    darks = None
    if dark_names:
        cache: dict[str, Any] = {}
        for d in dark_names:
            if d not in cache:
                try:
                    cache[d] = session.capture(d).frames.astype(np.float64).mean(axis=0)
                except ArchiveError as err:
                    raise ArchiveError(f"PSF capture {cap.name} names dark {d!r}, which is missing: {err}",
                                       path=str(session.path)) from None
        darks = [cache[d] for d in dark_names]
    black = float(pf["black_level"][0])
    white = float(pf["white_level"][0])
    if noise is None:
        # no camera noise model: merge with unit conversion gain and read noise from the darks' scatter;
        # the merged variance is then not trusted and the profile uses the pixel scatter only
        read = float(np.std(darks[0] - black)) if darks else 1.0
        g, rn = 1.0, max(read, 1e-3)
    else:
        g, rn = noise
    gains = np.asarray(pf["gain"], dtype=float)
    merged = merge_exposures(frames, list(pf["exposure_s"]), black, white, gain_e_per_count=g / float(gains[0]),
                             read_noise_e=rn, darks=darks, pattern=pattern)
    var = merged.variance if noise is not None else None
    return merged.rate, var, merged.valid, merged.saturated, sorted(set(dark_names))


def flat_field(session: Any, name: str, shape: tuple[int, ...], pattern: str) -> Any:
    """Relative response (H, W) from a flat capture: mean frame minus black, each Bayer channel divided by
    its median (so it corrects vignetting and pixel response, not the channels' colour balance)."""
    import numpy as np

    from labrig.analysis.bayer import channel_map
    from labrig.errors import ArchiveError

    try:
        cap = session.capture(name)
    except ArchiveError:
        raise ArchiveError(f"no flat capture {name!r}; name one of {[c.name for c in session.captures()]}",
                           path=str(session.path)) from None
    frames = cap.frames.astype(np.float64)
    if frames.shape[1:] != tuple(shape):
        raise ArchiveError(f"flat capture {name} has frames {frames.shape[1:]}, the PSF capture {tuple(shape)}",
                           path=str(session.path))
    flat = frames.mean(axis=0) - float(cap.per_frame["black_level"][0])
    cmap = channel_map(pattern, flat.shape)
    out = np.empty_like(flat)
    for c in range(3):
        sel = cmap == c
        med = float(np.median(flat[sel]))
        if not med > 0:
            raise ArchiveError(f"flat capture {name} has no signal in channel {'RGB'[c]}", path=str(session.path))
        out[sel] = flat[sel] / med
    if not (np.all(np.isfinite(out)) and np.all(out > 0.05)):
        raise ArchiveError(f"flat capture {name} has pixels at < 5 % of the median (dark or dead); it cannot "
                           "correct them", path=str(session.path))
    return out


def fit_session(path: str, *, model: str, settings: dict[str, Any], seed: int = 0, amplitude: str = "free",
                max_steps: int = 20000, nwalkers: int = 64, gain_e_per_count: float | None = None,
                read_noise_e: float | None = None, n_bins: int = 40, refit: bool = False,
                flat_capture: str | None = None) -> dict[str, Any]:
    """Fit every PSF capture of a session, one fit per channel the capture's laser line lights.

    Results go to ``/analysis/psf/<capture>/<channel>/<model>`` (arrays: the profile ``r_mm``, ``value``,
    ``sigma``, ``n_pixels``, ``r_sd_mm`` (radius spread per bin, which the fit averages the model over),
    the thinned ``chain`` and the ``correlation``; attrs: medians, intervals, diagnostics, settings),
    with the capture and its darks as sources. The fingerprint digests the capture's frame checksum, the
    model, its settings, the fit options and the labrig version: a re-run skips fits already present for
    the same inputs (``refit=True`` fits again). ``flat_capture`` names a capture of a uniformly lit diffuser
    whose relative response (vignetting, pixel response) divides the PSF's rate before the profile is
    taken; without it the rate is used as is (vignetting then steepens the tail: on the simulated bench,
    5 % corner vignetting biases mua by +1.5 to +3 %).

    Returns
    -------
    dict: {"session", "fitted": [...], "skipped": [...]} with one entry per (capture, channel).
    """
    import hashlib
    import warnings

    import numpy as np

    from labrig import __version__
    from labrig.analysis.psf_fit import fit_psf
    from labrig.analysis.psf_models import get_model
    from labrig.analysis.psf_profile import radial_profile, spot_centre
    from labrig.errors import ArchiveError, ConvergenceWarning
    from labrig.session import open_session

    get_model(model, **settings)  # validate before opening the archive for writing
    out: dict[str, Any] = {"session": str(path), "fitted": [], "skipped": []}
    with open_session(path, "a") as session:
        caps = session.captures(kind="psf")
        if not caps:
            raise ArchiveError("the session holds no PSF captures (kind 'psf')", path=str(path))
        noise = _noise_params(session, gain_e_per_count, read_noise_e)
        if flat_capture is not None and flat_capture not in {c.name for c in session.captures()}:
            raise ArchiveError(f"no flat capture {flat_capture!r}; the session's captures are "
                               f"{[c.name for c in session.captures()]}", path=str(path))
        for cap in caps:
            attrs = cap.attrs
            pattern = attrs.get("bayer") or ""
            if not pattern:
                raise ArchiveError(f"PSF capture {cap.name} is not a Bayer mosaic (no 'bayer' attribute)",
                                   path=str(path))
            pixel_mm = float(attrs["pixel_mm"])
            channels = [str(c).upper() for c in (attrs.get("channels") or ["R", "G", "B"])]
            merged = None
            for ch in channels:
                ch_settings = dict(settings)
                if model == "sog":
                    ch_settings["channel"] = ch
                key = {"capture_checksum": cap.checksum, "capture": cap.name, "channel": ch, "model": model,
                       "settings": ch_settings, "amplitude": amplitude, "seed": seed, "max_steps": max_steps,
                       "nwalkers": nwalkers, "n_bins": n_bins, "noise": noise, "labrig": __version__,
                       "flat": None if flat_capture is None else session.capture(flat_capture).checksum}
                fp = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()
                where = f"psf/{cap.name}/{ch}/{model}"
                if not refit and session.find_analysis(fp) is not None:
                    out["skipped"].append({"capture": cap.name, "channel": ch, "analysis": where})
                    continue
                if merged is None:
                    merged = capture_rate(session, cap, noise)
                    if flat_capture is not None:
                        fl = flat_field(session, flat_capture, merged[0].shape, pattern)
                        merged = (merged[0] / fl, None if merged[1] is None else merged[1] / fl**2, *merged[2:])
                rate, var, valid, saturated, dark_names = merged
                sources = [cap.name, *dark_names] + ([flat_capture] if flat_capture is not None else [])
                centre = spot_centre(rate, valid, pattern=pattern, channel=ch, saturated=saturated & ~valid)
                prof = radial_profile(rate, var, valid, pattern, ch, centre, pixel_mm, n_bins=n_bins)
                m = get_model(model, **ch_settings)
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", ConvergenceWarning)
                    fit = fit_psf(prof, m, amplitude=amplitude, seed=seed, max_steps=max_steps,
                                  nwalkers=nwalkers)
                fa: dict[str, Any] = {
                    "model": model, "channel": ch, "settings_json": json.dumps(fit.settings, sort_keys=True),
                    "param_names": list(fit.param_names), "amplitude_mode": amplitude,
                    "converged": bool(fit.converged), "acceptance_fraction": fit.acceptance_fraction,
                    "tau": list(fit.tau), "ess": list(fit.ess), "steps": fit.steps, "seconds": fit.seconds,
                    "waic": fit.waic, "bic": fit.bic, "log_likelihood_max": fit.log_likelihood_max,
                    "centre_px": list(centre), "pixel_mm": pixel_mm,
                    "excluded_radius_mm": prof.excluded_radius_mm,
                    "sigma_source": "max(scatter, noise model)" if var is not None else "pixel scatter",
                    "seed": seed, "warnings": [str(w.message) for w in caught],
                    "flat_capture": flat_capture or "",
                }
                for n, p in fit.params.items():
                    fa[f"{n}_median"] = p["median"]
                    fa[f"{n}_ci68"] = p["ci68"]
                    fa[f"{n}_ci95"] = p["ci95"]
                arrays = {"r_mm": prof.r_mm, "value": prof.value, "sigma": prof.sigma,
                          "n_pixels": prof.n_pixels.astype(np.int64), "chain": fit.chain,
                          "r_sd_mm": prof.r_sd_mm if prof.r_sd_mm is not None else np.zeros_like(prof.r_mm),
                          "correlation": fit.correlation}
                session.write_analysis(where, arrays, fa, sources=sources, fingerprint=fp)
                out["fitted"].append({"capture": cap.name, "channel": ch, "analysis": where,
                                      "params": fit.params, "converged": bool(fit.converged)})
    return out
