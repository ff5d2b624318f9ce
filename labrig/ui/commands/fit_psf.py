"""``labrig fit-psf``: fit a PSF model to a radial profile (CSV) and print the posterior as JSON.

    labrig fit-psf --profile FILE.csv [--model dipole] [--n 1.4] [--seed S] [--beam-waist-mm W]
    labrig fit-psf SESSION.h5 [--model mc] [--g G] [--n N] [--beam-waist-mm W] ...

The default model: in session mode ``mc`` (exact transport: one Monte Carlo run per (g, n), scaled), each
sample at its kind's optics (phantoms g 0.6, n 1.41; skin g 0.8, n 1.4: labrig.psf_archive.SAMPLE_OPTICS) unless
--g or --n is given, which then applies to every sample; the output's "optics" (and a line on stderr) says what
each sample got. With --profile the default is ``dipole`` at n 1.4: a CSV names no sample, so there are no
optics to take, and mc's answer moves with the g assumed (give --model mc --g G --n N, default g 0.8, n 1.4:
skin's). One fit per capture, channel and model is stored (psf/<capture>/<channel>/<model>): a fit at other
settings (another g or n) replaces the stored one, and its entry's "replaces" (and a note) says so.

The CSV has a header row naming ``r_mm``, ``intensity`` and ``sigma`` (other columns ignored), then one row
per radial bin; '#' lines are metadata (as written by ``RadialProfile.to_csv``). The JSON printed is
``{"model", "settings", "params": {name: {"median", "ci68", "ci95"}}, "diagnostics": {"converged",
"acceptance_fraction", "tau", "ess", "steps", "seconds"}, "criteria", "amplitude_mode", "checks":
{"converged", "informative", "adequate", "identifiable", "warnings", "numbers"}, "derived": {"mueff"},
"summary": {name: "median (95 % interval) unit"}, "warnings", ...}``; the summary also goes to stderr.

Checks (the same for every model): converged (the sampler's stop); informative (signal above the noise, a
profile that falls with radius, no parameter piled at a prior bound); adequate (chi^2/dof with the stated
sigma, no structure in the normalized residuals, no fitted jitter far above the stated noise); identifiable
(mua and musp separately, not only mueff = sqrt(3 mua (mua + musp)), which is then reported).

Exit status: 0 the fit passed its checks (or --accept-warnings); 3 a fit is not informative, not adequate
or (mua, musp) not identifiable: the JSON is printed and "warnings" says what failed (a profile without
signal is not fitted and exits 3 even with --accept-warnings); 1 an error; 2 a usage error. A chain that
did not converge warns but does not change the status.

``labrig fit-psf SESSION.h5`` (archive mode) fits every PSF capture of a session; see
:func:`run_session`.

Absolute profiles (session mode, phantoms only): ``--white-reflectance R`` makes each profile absolute from its
laser line's PSF capture on the white standard (reflectance R), the laser power each capture recorded and the
pixel pitch; the amplitude then has a log-normal prior whose width is the calibration's own error (the white
capture's noise, the flat's, the power readings' scatter and the reflectance's stated sd:
``--white-reflectance 0.99+-0.01`` or ``--white-reflectance-sd 0.01``); ``--amplitude fixed`` takes the
calibration as exact instead (narrower intervals that leave its error out). Not for skin (a sample of kind
"subject"): the epidermis attenuates the spot by a factor no model here holds, so such a session is refused
with a prior; fit the phantoms apart with ``--samples``.

Texture (session mode): skin's melanin multiplies the spot pixel by pixel, so neighbouring bins share its error
(correlation 0.9 and more near the centre). ``--texture auto`` (the default) estimates it on skin samples from
the capture itself and, where it matters, fits with the profile's full covariance (the texture's and the mc
model's own Monte Carlo covariance across bins: docs/physics.md section 15); ``--texture on`` does so for every
profile, ``--texture off`` takes the bins as independent (the likelihood before). A profile CSV carries no
texture estimate: it is fitted with independent bins.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from labrig.argtypes import int_in
from labrig.errors import ConfigError

#: exit status of a fit that is not informative, not adequate or not identifiable (without --accept-warnings)
EXIT_CHECKS = 3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit-psf", help="fit a PSF model (MCMC) to a radial profile CSV or a session's PSF captures",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", nargs="?", help="a session archive (SESSION.h5): fit every PSF capture in it")
    p.add_argument("--profile", help="radial profile CSV (r_mm, intensity, sigma)")
    p.add_argument("--model", default=None,
                   help="dipole | multipole | sog | normalized_diffusion | exponential | kienle_patterson | mc "
                        "[mc for a SESSION.h5, each sample at its kind's g and n; dipole with --profile]")
    p.add_argument("--g", type=float, default=None,
                   help="anisotropy g for --model mc (a shipped table's), for every sample [session: each sample's "
                        "kind's, phantom 0.6, skin 0.8; --profile: 0.8]")
    p.add_argument("--detection", choices=("camera", "flux"), default="camera",
                   help="--model mc: camera (crossed analyzer, normal view) or flux (hemispherical) [camera]")
    p.add_argument("--n", type=float, default=None,
                   help="sample refractive index, ambient 1, for every sample [session mc: each sample's kind's, "
                        "phantom 1.41, skin 1.4; otherwise 1.4]")
    p.add_argument("--beam-waist-mm", type=float, default=0.0, help="1/e^2 radius of the laser beam, mm [0]")
    p.add_argument("--thickness-mm", type=float, default=None, help="slab thickness for --model multipole (mm)")
    p.add_argument("--channel", default=None, help="R, G or B: the d'Eon table column for --model sog")
    p.add_argument("--amplitude", choices=("free", "fixed", "prior"), default=None,
                   help="free: fit a scale factor (default without --white-reflectance); fixed: the profile is R(r) "
                        "in 1/mm^2 (with --white-reflectance: the calibration taken as exact); prior: a log-normal "
                        "prior of the calibration's error (the default with --white-reflectance)")
    p.add_argument("--seed", type=int_in(0, 2**63 - 1, "a non-negative seed"), default=0,
                   help="random seed of the sampler [0]")
    p.add_argument("--max-steps", type=int_in(100, 10**8, "MCMC steps, at least one convergence check"),
                   default=20000, help="cap on MCMC steps [20000]")
    p.add_argument("--nwalkers", type=int_in(8, 10**5, "walkers, at least twice the parameters"), default=64,
                   help="ensemble size [64]")
    p.add_argument("--lsq", action="store_true", help="also report the least-squares fit and its covariance")
    p.add_argument("--accept-warnings", action="store_true",
                   help=f"exit 0 even when a fit is not informative, not adequate or not identifiable (else exit "
                        f"{EXIT_CHECKS}); the warnings are still printed and recorded")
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
    g.add_argument("--samples", default=None, metavar="A,B",
                   help="fit only these samples' PSF captures (comma-separated) [all]")
    g.add_argument("--white-reflectance", default=None, metavar="R[+-SD]",
                   help="the white standard's reflectance (0 < R <= 1, optionally +-its sd, e.g. 0.99+-0.01): absolute "
                        "profiles from each line's spot on the standard, amplitude prior of the calibration's error "
                        "(phantoms; not for skin)")
    g.add_argument("--white-reflectance-sd", type=float, default=None, metavar="SD",
                   help="the standard's reflectance's standard deviation (>= 0) [0, or the +-SD given]")
    g.add_argument("--texture", choices=("auto", "on", "off"), default=None,
                   help="estimate each profile's multiplicative texture (skin's melanin) from the capture and fit "
                        "with the profile's full covariance where it matters (auto), always (on) or never: "
                        "independent bins (off) [auto]")
    p.set_defaults(func=run)


#: --g and --n where no sample's kind gives them (a profile CSV, a model other than mc): skin's
DEFAULT_G, DEFAULT_N = 0.8, 1.4


def model_of(args: argparse.Namespace) -> str:
    """The model to fit: --model, else mc for a session (each sample at its kind's optics) and dipole for a
    profile CSV (which names no sample to take optics from)."""
    if args.model is not None:
        return str(args.model)
    return "dipole" if getattr(args, "profile", None) is not None else "mc"


def kind_optics(args: argparse.Namespace) -> bool:
    """Whether each sample takes its kind's g and n (session mode, model mc; a --g or --n given applies to all)."""
    return getattr(args, "profile", None) is None and model_of(args) == "mc"


def model_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Settings for :func:`get_model` from the command line (only those the model takes). In session mode with
    model mc, g and n are there only where given (each sample's kind's otherwise: :func:`kind_optics`)."""
    model = model_of(args)
    s: dict[str, Any] = {"beam_waist_mm": args.beam_waist_mm}
    per_kind = kind_optics(args)
    if model in ("dipole", "multipole", "kienle_patterson", "mc"):
        if not (per_kind and args.n is None):
            s["n"] = DEFAULT_N if args.n is None else args.n
    if model == "mc":
        if not (per_kind and args.g is None):
            s["g"] = DEFAULT_G if args.g is None else args.g
        s["detection"] = args.detection
    elif args.g is not None:
        raise ConfigError(f"--g applies to --model mc, not {model}", source="--g")
    if model == "multipole":
        if args.thickness_mm is None:
            raise ConfigError("--model multipole needs --thickness-mm (slab thickness in mm)", source="--thickness-mm")
        s["thickness_mm"] = args.thickness_mm
    elif args.thickness_mm is not None:
        raise ConfigError(f"--thickness-mm applies to --model multipole, not {model}", source="--thickness-mm")
    if model == "sog":
        s["channel"] = args.channel or "R"
    elif args.channel is not None:
        raise ConfigError(f"--channel applies to --model sog, not {model}", source="--channel")
    return s


def run(args: argparse.Namespace) -> int:
    if (args.profile is None) == (args.session is None):
        raise ConfigError("give either --profile FILE.csv or a SESSION.h5, not both or neither",
                          source="fit-psf")
    if args.session is not None:
        return run_session(args)
    import warnings

    from labrig._toml import read_text
    from labrig.analysis.psf_fit import NoSignalError, fit_psf, fit_psf_lsq
    from labrig.analysis.psf_models import get_model
    from labrig.analysis.psf_profile import RadialProfile
    from labrig.errors import ConvergenceWarning, InputError

    path = Path(args.profile)
    text = read_text(path, "profile CSV")
    try:
        profile = RadialProfile.from_csv(text)
    except InputError as err:
        raise ConfigError(f"not a usable profile: {err}", source=str(path)) from None
    if args.white_reflectance is not None or args.white_reflectance_sd is not None or args.samples is not None:
        raise ConfigError("--white-reflectance, --white-reflectance-sd and --samples are for a session (SESSION.h5): "
                          "the white standard's capture is in it; a profile CSV is fitted as it is",
                          source="fit-psf")
    if args.texture is not None:
        raise ConfigError("--texture is for a session (SESSION.h5): the texture is estimated from the capture's "
                          "pixels, which a profile CSV does not hold; it is fitted with independent bins",
                          source="--texture")
    if args.amplitude == "prior":
        raise ConfigError("--amplitude prior comes from the white standard's calibration in a session: fit "
                          "SESSION.h5 --white-reflectance R[+-SD]", source="--amplitude")
    amplitude = args.amplitude or "free"
    model = get_model(model_of(args), **model_settings(args))
    about = {"path": str(path), "bins": int(profile.r_mm.size), "channel": profile.channel, "units": profile.units}
    try:
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always", ConvergenceWarning)  # recorded in fit.warnings, said below
            fit = fit_psf(profile, model, amplitude=amplitude, seed=args.seed, max_steps=args.max_steps,
                          nwalkers=args.nwalkers)
    except NoSignalError as err:  # not fitted: the same flags, no posterior
        nothing = {"model": model.name, "settings": dict(model.settings), "params": {}, "profile": about,
                   "checks": err.checks.to_dict(), "warnings": list(err.checks.warnings)}
        print(f"labrig fit-psf: {path}: not fitted: {err.checks.warnings[0]}", file=sys.stderr)
        print(json.dumps(nothing, indent=args.indent if args.indent > 0 else None))
        return EXIT_CHECKS
    out = fit.to_dict()
    out["profile"] = about
    out["summary"] = summary_of(fit)
    out["warnings"] = list(fit.warnings)
    said = ", ".join(f"{n} {v}" for n, v in out["summary"].items())
    print(f"labrig fit-psf: {model.name} on {path} ({about['bins']} bins): {said} (median, 95 % interval); "
          f"{fit.checks.line() if fit.checks is not None else 'not checked'}", file=sys.stderr)
    for w in out["warnings"]:
        print(f"labrig fit-psf: warning: {w}", file=sys.stderr)
    if args.lsq:
        lsq = fit_psf_lsq(profile, model, amplitude=amplitude)
        out["least_squares"] = {
            "params": {n: {"best": float(b), "ci68": list(c68), "ci95": list(c95)}
                       for n, b, c68, c95 in zip(lsq.param_names, lsq.best, lsq.ci68, lsq.ci95, strict=True)},
            "chi2": lsq.chi2, "dof": lsq.dof, "seconds": lsq.seconds}
    print(json.dumps(out, indent=args.indent if args.indent > 0 else None))
    if fit.checks is not None and not fit.checks.ok and not args.accept_warnings:
        print(f"labrig fit-psf: exit {EXIT_CHECKS}: the fit did not pass its checks (see the warnings); pass "
              "--accept-warnings to accept it", file=sys.stderr)
        return EXIT_CHECKS
    return 0


def summary_of(fit: Any) -> dict[str, str]:
    """Each reported parameter (amplitude left out) and mueff where derived, as "median (95 % interval) unit"."""
    from labrig.analysis.psf_fit import param_unit
    from labrig.numfmt import format_estimate

    out = {n: format_estimate(p["median"], *p["ci95"], unit=param_unit(n))
           for n, p in fit.params.items() if n != "amplitude"}
    for n, p in fit.derived.items():
        out[n] = format_estimate(p["median"], *p["ci95"], unit=param_unit(n))
    return out


def absolute_options(args: argparse.Namespace) -> dict[str, Any]:
    """fit_session's amplitude, white_reflectance and white_reflectance_sd from the command line, checked: the
    amplitude "free" unless --white-reflectance, then "prior" unless --amplitude fixed."""
    from labrig.errors import InputError
    from labrig.psf_absolute import check_reflectance, parse_reflectance

    given = getattr(args, "white_reflectance", None)
    sd_opt = getattr(args, "white_reflectance_sd", None)
    amp = args.amplitude
    if given is None:
        if sd_opt is not None:
            raise ConfigError("--white-reflectance-sd is the standard's reflectance's sd: give --white-reflectance R "
                              "too", source="--white-reflectance-sd")
        if amp == "prior":
            raise ConfigError("--amplitude prior comes from the white standard's calibration: give "
                              "--white-reflectance R[+-SD] (a session with a PSF capture on the white sample)",
                              source="--amplitude")
        return {"amplitude": amp or "free", "white_reflectance": None, "white_reflectance_sd": None}
    try:
        r, sd = parse_reflectance(given)
        if sd_opt is not None:
            if sd is not None:
                raise InputError(f"the sd is given twice ({given!r} and --white-reflectance-sd {sd_opt:g}); give it "
                                 "once", name="white_reflectance_sd")
            r, sd = check_reflectance(r, sd_opt)
    except InputError as err:
        src = "--white-reflectance-sd" if err.name == "white_reflectance_sd" else "--white-reflectance"
        raise ConfigError(f"{err}", source=src) from None
    if amp == "free":
        raise ConfigError("--amplitude free fits a scale factor, which --white-reflectance exists to pin: drop one "
                          "(--amplitude prior, the default with it, or fixed)", source="--amplitude")
    if amp == "fixed":
        if sd:
            raise ConfigError("--amplitude fixed takes the calibration as exact, so a reflectance sd has no effect: "
                              "drop the sd, or use --amplitude prior", source="--amplitude")
        return {"amplitude": "fixed", "white_reflectance": r, "white_reflectance_sd": None}
    return {"amplitude": "prior", "white_reflectance": r, "white_reflectance_sd": 0.0 if sd is None else sd}


def samples_of(args: argparse.Namespace) -> list[str] | None:
    text = getattr(args, "samples", None)
    if text is None:
        return None
    names = [s.strip() for s in str(text).split(",") if s.strip()]
    if not names:
        raise ConfigError("--samples needs at least one sample name (comma-separated)", source="--samples")
    return names


def run_session(args: argparse.Namespace) -> int:
    """Fit every PSF capture of a session and write the results under /analysis/psf/..."""
    from labrig.psf_archive import fit_session

    model = model_of(args)
    settings = model_settings(args)
    summary = fit_session(args.session, model=model, settings=settings, seed=args.seed,
                          max_steps=args.max_steps, nwalkers=args.nwalkers,
                          gain_e_per_count=args.gain_e_per_count, read_noise_e=args.read_noise_e,
                          n_bins=args.bins, refit=args.refit, flat_capture=args.flat_capture,
                          samples=samples_of(args), texture=args.texture or "auto",
                          kind_optics=kind_optics(args), **absolute_options(args))
    print(json.dumps(summary, indent=args.indent if args.indent > 0 else None))
    if summary.get("optics"):
        print("labrig fit-psf: mc optics: " + "; ".join(f"{name} ({o['kind']}) g {o['g']:g}, n {o['n']:g} ({o['from']})"
                                                      for name, o in summary["optics"].items()), file=sys.stderr)
    for e in summary["fitted"]:
        if e.get("replaces") is not None:
            before = ", ".join(f"{k} {e['replaces'][k]:g}" for k in ("g", "n", "thickness_mm", "beam_waist_mm")
                               if isinstance(e["replaces"].get(k), (int, float))) or json.dumps(e["replaces"])
            print(f"labrig fit-psf: note: {e['analysis']} replaces the fit stored there at other settings ({before}): "
                  "one fit per capture, channel and model is kept", file=sys.stderr)
    failed = [e for e in summary["fitted"] + summary["skipped"] if e.get("checks_ok") is False]
    for e in summary["fitted"]:  # a calibration the profile contradicts is said even where the checks passed
        said = [w for w in e.get("warnings") or [] if w.startswith("calibration conflict")]
        if said and e.get("checks_ok") is not False:
            print(f"labrig fit-psf: warning: {e['capture']} {e['channel']}: " + "; ".join(said), file=sys.stderr)
    for e in failed:
        print(f"labrig fit-psf: warning: {e['capture']} {e['channel']}: " + "; ".join(e.get("warnings") or []),
              file=sys.stderr)
    hint = simulated_transport_hint(args.session, model, settings, failed, summary.get("optics"))
    if hint:
        print(f"labrig fit-psf: note: {hint}", file=sys.stderr)
    if failed and not args.accept_warnings:
        print(f"labrig fit-psf: exit {EXIT_CHECKS}: {len(failed)} fit(s) did not pass their checks; pass "
              "--accept-warnings to accept them", file=sys.stderr)
        return EXIT_CHECKS
    return 0


def simulated_transport_hint(session_path: str, model: str, settings: dict[str, Any],
                             failed: list[dict[str, Any]],
                             optics: dict[str, dict[str, Any]] | None = None) -> str | None:
    """On a simulated session, the model that is the world's own for the fits that were not adequate: the world
    renders each sample's spot by exact transport (the ``mc`` model of the sample's g and n on its own Monte
    Carlo tables, sim/render_parts.py ``sample_model``), so the dipole, or ``mc`` at another (g, n), is a
    different model there and the adequacy checks are right to flag it (docs/physics.md section 15, "Adequacy
    on the simulated rig's own spot"). None where the session is not simulated, every fit was adequate, or
    the fits already used the world's model. ``optics``: the g and n each sample was fitted at (fit_session's
    "optics"), where they were not the same for all (``settings``)."""
    inadequate = [e for e in failed if any(str(w).startswith("not adequate") for w in e.get("warnings") or [])]
    if not inadequate:
        return None
    from labrig.session import open_session

    with open_session(session_path) as s:
        if not s.sim_config:
            return None
        from labrig.sim.config import WorldConfig

        world = WorldConfig.from_toml(s.sim_config)
        caps = {c.name: c for c in s.captures(kind="psf")}
    if (getattr(world.render, "transport", "exact") or "exact") != "exact":
        return None
    waist = {line.name: line.waist_mm for line in world.lasers}
    wanted: dict[tuple[str, float, float, float | None], list[str]] = {}
    fitted_at: dict[str, dict[str, Any]] = {}
    for e in inadequate:
        cap = caps.get(e["capture"])
        if cap is None or cap.sample is None:
            continue
        if cap.sample not in world.sample_ids():  # a sample the world does not hold: nothing to suggest
            continue
        smp = world.sample(cap.sample)
        if smp.psf_model != "dipole" or smp.psf_theta is not None:  # an explicit shape model: not exact transport
            continue
        w = waist.get(str(cap.attrs.get("line")))
        used = (optics or {}).get(str(cap.sample)) or settings
        if model == "mc" and math.isclose(used.get("g", -1.0), smp.g) and math.isclose(used.get("n", -1.0), smp.n):
            continue  # the world's own model already: the misfit is elsewhere
        fitted_at[smp.id] = used
        wanted.setdefault((smp.id, smp.g, smp.n, w), []).append(f"{e['capture']} {e['channel']}")
    if not wanted:
        return None
    parts = []
    for (sid, g, n, w), fits in wanted.items():
        opt = f"--model mc --g {g:g} --n {n:g}" + ("" if w is None else f" --beam-waist-mm {w:g}")
        parts.append(f"{sid} ({', '.join(fits)}): {opt}")
    what = "the dipole (diffusion)" if model == "dipole" else f"{model}"
    if model == "mc":
        what = "mc at " + "; ".join(sorted({f"g {o.get('g'):g}, n {o.get('n'):g}" for o in fitted_at.values()}))
    return (f"this session is simulated: its world renders each sample's spot by exact transport (Monte Carlo) at "
            f"the sample's own g and n, which {what} is not, so these adequacy warnings are expected; the world's "
            "own model is " + "; ".join(parts))
