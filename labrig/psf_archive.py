"""PSF fits in the session archive: where they live, how they are fitted from captures, how they are read.

One place for the layout ``/analysis/psf/<capture>/<channel>/<model>`` (:func:`fit_path`), the fit settings
as stored (``settings_json``, read back by :func:`fit_settings`), fitting a session's PSF captures
(:func:`fit_session`, used by ``labrig fit-psf SESSION.h5`` and the demo) and reading the fitted PSF of a
sample back as a :class:`labrig.analysis.translucency.PSFSpec` (:func:`fitted_spec`, used by
``labrig translucency --source-psf SESSION.h5:SAMPLE`` and the demo). It stays one module (~830 lines): the
fits' layout, fingerprints and records are written by plan -> run -> write here and read back here, so the
two sides cannot drift; the absolute calibration's archive side (its private helpers) belongs to that path.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

from labrig.errors import ArchiveError

#: Settings that describe the measurement, not the sample's PSF (the laser beam): dropped from a PSFSpec.
MEASUREMENT_SETTINGS = frozenset({"beam_waist_mm", "channel"})
#: What a fit that estimates the texture takes, in its fingerprint beside ``texture``: the texture's own
#: autocovariance (analysis/psf_texture.py debias_autocovariance) and its covariance scaled by the model
#: (fit_psf texture_scale "model"), both 2026-12-25. Fits stored with the residuals' autocovariance scaled by the
#: data gave other intervals (docs/physics.md section 15): they refit rather than stand as this likelihood's.
TEXTURE_LIKELIHOOD = "own autocovariance, model-scaled"


def _mc_table_key(settings: dict[str, Any]) -> dict[str, Any]:
    """What of the mc model's table enters a fit's fingerprint: its kind and smoothing bandwidth in ln r* (the
    default's, :func:`labrig.analysis.psf_mc_tables.default_smoothing`, when the settings name none) and, where it
    smooths, the smoothed bins' variance bound (:data:`labrig.analysis.psf_mc_tables.SMOOTH_VARIANCE`: fits stored
    under another bound refit; a raw table's fingerprint is as it was)."""
    from labrig.analysis.psf_mc_tables import SMOOTH_VARIANCE, default_smoothing

    kind = str(settings.get("table", "fit"))
    smooth = settings.get("smooth")
    bandwidth = float(default_smoothing(kind) if smooth is None else smooth)
    key: dict[str, Any] = {"table": kind, "smooth": bandwidth}
    if bandwidth > 0.0:
        key["smooth_variance"] = SMOOTH_VARIANCE
    return key


def fit_path(capture: str, channel: str, model: str) -> str:
    """The analysis path of one fit: ``psf/<capture>/<channel>/<model>``."""
    return f"psf/{capture}/{channel}/{model}"


def fit_settings(attrs: dict[str, Any]) -> dict[str, Any]:
    """The model settings a fit was made with (its ``settings_json`` attribute)."""
    return dict(json.loads(attrs.get("settings_json") or "{}"))


#: The fit checks recorded per fit (labrig.analysis.psf_fit.FitChecks); a check not made is not stored.
CHECK_ATTRS = ("informative", "adequate", "identifiable", "checks_ok")


def fit_rows(session: Any, *, model: str = "dipole") -> list[dict[str, Any]]:
    """One row per fitted (PSF capture, channel), in capture order: sample, line, channel, medians, intervals,
    diagnostics, settings, the fit checks (``converged``, ``informative``, ``adequate``, ``identifiable``,
    ``checks_ok``, ``warnings``; None where not recorded), mueff where derived, and ``summary``: each parameter
    as "median (95 % interval) unit" (:func:`labrig.numfmt.format_estimate`)."""
    from labrig.analysis.psf_fit import param_unit
    from labrig.numfmt import format_estimate

    rows = []
    for cap in session.captures(kind="psf"):
        channels = [str(c).upper() for c in (cap.attrs.get("channels") or ["R", "G", "B"])]
        for ch in channels:
            found = session.analysis(fit_path(cap.name, ch, model))
            if found is None:
                continue
            _arrays, attrs = found
            rows.append({"capture": cap.name, "sample": cap.sample, "line": cap.attrs.get("line"), "channel": ch,
                         **{k: attrs.get(k) for k in ("mua_median", "mua_ci95", "musp_median", "musp_ci95",
                                                      "mueff_median", "mueff_ci95", "converged", "seconds", "ess",
                                                      "acceptance_fraction", *CHECK_ATTRS)},
                         "warnings": [str(w) for w in (attrs.get("warnings") or [])],
                         "param_names": list(attrs.get("param_names") or []),
                         "medians": {n: attrs.get(f"{n}_median") for n in (attrs.get("param_names") or [])},
                         "summary": {n: format_estimate(attrs[f"{n}_median"], *attrs[f"{n}_ci95"], unit=param_unit(n))
                                     for n in [*(attrs.get("param_names") or []), "mueff"]
                                     if n != "amplitude" and attrs.get(f"{n}_median") is not None
                                     and attrs.get(f"{n}_ci95") is not None},
                         "settings": fit_settings(attrs)})
    return rows


def _spec_of(rows: list[dict[str, Any]], model: str, where: str) -> Any:
    """A PSFSpec from the rows of one sample: per channel the last capture that fitted it."""
    from labrig.analysis.translucency import PSFSpec

    per: dict[str, dict[str, Any]] = {r["channel"]: r for r in rows}
    missing = [c for c in "RGB" if c not in per]
    if missing:
        raise ArchiveError(f"no {model} fit for channel(s) {', '.join(missing)} of {where}; run labrig fit-psf")
    from labrig.analysis.psf_models import get_model

    theta = []
    settings = None
    for ch in "RGB":
        r = per[ch]
        # the model's own parameters: a fit also reports its amplitude and jitter, which are not the PSF's
        names = get_model(model, **r["settings"]).param_names
        if any(r["medians"].get(n) is None for n in names):
            why = f" ({'; '.join(r['warnings'])})" if r.get("warnings") else ""
            raise ArchiveError(f"the {model} fit of {r['capture']} channel {ch} has no posterior medians of "
                               f"{', '.join(names)}{why}")
        theta.append(tuple(float(r["medians"][n]) for n in names))
        st = {k: v for k, v in r["settings"].items() if k not in MEASUREMENT_SETTINGS}
        if settings is not None and st != settings:
            raise ArchiveError(f"the {model} fits of {where} differ in settings between channels ({settings} "
                               f"against {st}); refit them with the same settings")
        settings = st
    return PSFSpec(model, tuple(theta), tuple(sorted((settings or {}).items())))


#: the model fitted_spec(model=None) reads when a sample holds several models' fits: the session mode's default of
#: ``labrig fit-psf`` first (mc since issue 15), then the dipole (the default before it)
MODEL_PREFERENCE = ("mc", "dipole")


def fitted_spec(session: Any, sample: str, model: str | None = None) -> tuple[Any, str, list[str]]:
    """The fitted PSF of ``sample`` as a PSFSpec of posterior medians: (spec, model, the captures used).

    Per channel, the sample's last PSF capture that has a fit for that channel (a rig whose lines each light
    one channel fits R, G and B from three captures). ``model`` None: the fit ``labrig fit-psf SESSION.h5`` makes
    by default (MODEL_PREFERENCE: "mc", then "dipole"), else the first fitted in name order.
    Raises ArchiveError when the sample has no PSF capture or a channel has no fit."""
    caps = session.captures(kind="psf", sample=sample)
    if not caps:
        raise ArchiveError(f"no PSF capture of sample {sample!r} (samples: {', '.join(session.samples())})")
    names = {c.name for c in caps}
    fitted = sorted({a.split("/")[3] for a in session.analyses()
                     if a.startswith("psf/") and a.count("/") == 3 and a.split("/")[1] in names})
    if not fitted:
        raise ArchiveError(f"the PSF captures of sample {sample!r} have no fit; run labrig fit-psf "
                           f"{session.path}")
    if model is None:
        model = next((m for m in MODEL_PREFERENCE if m in fitted), fitted[0])
    if model not in fitted:
        raise ArchiveError(f"no {model!r} fit for sample {sample!r}; fitted models: {', '.join(fitted)}")
    rows = [r for r in fit_rows(session, model=model) if r["sample"] == sample]
    spec = _spec_of(rows, model, f"sample {sample!r}")
    return spec, model, sorted({r["capture"] for r in rows})


def fitted_specs(session: Any, *, model: str | None = None) -> dict[str, Any]:
    """Every sample whose three channels are fitted with ``model``: sample -> PSFSpec (see fitted_spec).
    ``model`` None: per sample, the first of MODEL_PREFERENCE fitted on all three channels (as fitted_spec
    prefers), else the first such model in name order."""
    if model is not None:
        candidates: tuple[str, ...] = (model,)
    else:
        fitted = sorted({a.split("/")[3] for a in session.analyses() if a.startswith("psf/") and a.count("/") == 3})
        candidates = (*[m for m in MODEL_PREFERENCE if m in fitted], *[m for m in fitted if m not in MODEL_PREFERENCE])
    out: dict[str, Any] = {}
    for m in candidates:
        rows = fit_rows(session, model=m)
        for sample in dict.fromkeys(r["sample"] for r in rows if r["sample"] is not None):
            mine = [r for r in rows if r["sample"] == sample]
            if sample not in out and {r["channel"] for r in mine} >= {"R", "G", "B"}:
                out[sample] = _spec_of(mine, m, f"sample {sample!r}")
    return out


def posterior_covariances(session: Any, sample: str, model: str) -> list[Any]:
    """Per channel R, G, B, the covariance of the log PSF parameters of the fit that :func:`fitted_spec` reads for
    ``sample`` (from its emcee chain), for the edit's uncertainty (labrig.analysis.edit_uncertainty)."""
    from labrig.analysis.edit_uncertainty import log_covariance
    from labrig.analysis.psf_models import get_model
    from labrig.errors import InputError

    per = {r["channel"]: r for r in fit_rows(session, model=model) if r["sample"] == sample}
    covs = []
    for ch in "RGB":
        if ch not in per:
            raise ArchiveError(f"no {model} fit for channel {ch} of sample {sample!r}; run labrig fit-psf")
        r = per[ch]
        found = session.analysis(fit_path(r["capture"], ch, model))
        arrays: dict[str, Any] = found[0] if found is not None else {}
        attrs: dict[str, Any] = found[1] if found is not None else {}
        if "chain" not in arrays:
            raise ArchiveError(f"the {model} fit of {r['capture']} channel {ch} holds no posterior chain (an emcee "
                               "fit is needed for an uncertainty)")
        names = list(attrs.get("param_names") or r["param_names"])
        try:
            covs.append(log_covariance(arrays["chain"], names, get_model(model, **r["settings"]).param_names))
        except InputError as err:
            raise ArchiveError(f"fit of {r['capture']} channel {ch}: {err}") from None
    return covs


def _noise_params(session: Any, gain: float | None, read: float | None) -> tuple[float, float] | None:
    """(electrons per count, read noise in electrons) from the command line or a "camera" calibration."""
    if gain is not None and read is not None:
        return float(gain), float(read)
    from labrig.pipeline import camera_noise

    cam = camera_noise(session)  # the one reader of the calibration, with its checks (a 0 or NaN gain refused)
    g = gain if gain is not None else (cam[0] if cam else None)
    r = read if read is not None else (cam[1] if cam else None)
    if g is None or r is None:
        return None
    return float(g), float(r)


def capture_rate(session: Any, cap: Any, noise: tuple[float, float] | None) -> tuple[Any, Any, Any, Any, list]:
    """HDR-merge one PSF capture: (rate counts/s, variance or None, valid, saturated, dark capture names)."""
    return merge_capture(read_capture(session, cap, noise))


@dataclass(frozen=True)
class CaptureFrames:
    """One PSF capture's frames and darks as read from its session (:func:`read_capture`), the input of its HDR
    merge (:func:`merge_capture`): what a batch ships to a worker so that the merge and the profile, most of a
    capture's cost before its fit, run there and not in the client that reads the sessions."""

    name: str
    frames: Any  # (n, H, W) raw counts as stored
    exposure_s: list[float]
    black: float
    white: float
    gain0: float  # the first frame's analogue gain
    dark_names: list[str]  # per frame ([] without darks)
    dark_frames: dict[str, Any]  # dark capture name -> its frames as stored
    pattern: str | None
    noise: tuple[float, float] | None
    flat: Any = None  # the flat capture's relative response (flat_field), or None


def read_capture(session: Any, cap: Any, noise: tuple[float, float] | None,
                 flat_capture: str | None = None, darks_read: dict[str, Any] | None = None) -> CaptureFrames:
    """A PSF capture's frames, darks and levels (and the flat's relative response, where named), read.

    ``darks_read``: dark frames already read from this session (name -> frames), taken from there and filled with
    the ones read here: a session's PSF captures share most of their darks (the rig's bracket of each laser line
    takes a dark per exposure, mostly the same exposures: 9 dark captures for the 20 frames of its three)."""
    from labrig.errors import ArchiveError

    pf = cap.per_frame
    frames = cap.frames
    dark_names = [str(d) for d in pf["dark"]] if "dark" in pf else []
    dark_frames: dict[str, Any] = {}
    known = {} if darks_read is None else darks_read
    for d in dark_names:
        if d not in dark_frames:
            if d not in known:
                try:
                    known[d] = session.capture(d).frames
                except ArchiveError as err:
                    raise ArchiveError(f"PSF capture {cap.name} names dark {d!r}, which is missing: {err}",
                                       path=str(session.path)) from None
            dark_frames[d] = known[d]
    pattern = cap.attrs.get("bayer") or None
    flat = None
    if flat_capture is not None:
        flat = flat_field(session, flat_capture, frames.shape[1:], str(pattern or ""))
    return CaptureFrames(cap.name, frames, list(pf["exposure_s"]), float(pf["black_level"][0]),
                         float(pf["white_level"][0]), float(pf["gain"][0]), dark_names, dark_frames, pattern, noise,
                         flat)


def merge_capture(cf: CaptureFrames) -> tuple[Any, Any, Any, Any, list]:
    """:func:`capture_rate` of a capture read by :func:`read_capture` (no file is read: runs in any process),
    divided by the flat's response where it has one."""
    import numpy as np

    from labrig.analysis.raw import merge_exposures

    darks = None
    if cf.dark_names:
        means = {d: f.astype(np.float64).mean(axis=0) for d, f in cf.dark_frames.items()}
        darks = [means[d] for d in cf.dark_names]
    if cf.noise is None:
        # no camera noise model: merge with unit conversion gain and read noise from the darks' scatter;
        # the merged variance is then not trusted and the profile uses the pixel scatter only
        read = float(np.std(darks[0] - cf.black)) if darks else 1.0
        g, rn = 1.0, max(read, 1e-3)
    else:
        g, rn = cf.noise
    merged = merge_exposures(cf.frames, cf.exposure_s, cf.black, cf.white, gain_e_per_count=g / cf.gain0,
                             read_noise_e=rn, darks=darks, pattern=cf.pattern)
    var = merged.variance if cf.noise is not None else None
    out = (merged.rate, var, merged.valid, merged.saturated, sorted(set(cf.dark_names)))
    if cf.flat is not None:
        fl = cf.flat
        out = (out[0] / fl, None if out[1] is None else out[1] / fl**2, *out[2:])
    return out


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


@dataclass(frozen=True)
class FitJob:
    """One (PSF capture, channel) fit as :func:`plan_fits` makes it: what a fit needs (the profile, not the
    file, so it can be shipped to another process) and what :func:`write_fit` records with the result."""

    capture: str
    channel: str
    where: str  # the analysis path (fit_path)
    fingerprint: str
    model: str
    settings: dict[str, Any]  # the channel's model settings
    amplitude: str
    seed: int
    max_steps: int
    nwalkers: int
    profile: Any  # labrig.analysis.psf_profile.RadialProfile
    profile_arrays: dict[str, Any]
    sources: list[str]
    centre: tuple[float, ...]
    pixel_mm: float
    has_variance: bool  # the merged rate came with a noise-model variance
    flat_capture: str | None
    notes: tuple[str, ...] = ()  # warnings the plan makes (a skin sample's fixed absolute amplitude), recorded
    covariance: str = "auto"  # the fit's likelihood covariance (fit_psf's covariance; from fit_session's texture)
    #: plan_fits(defer=True): the capture as read, whose profile run_fit makes before the fit (profile,
    #: profile_arrays, centre and has_variance are then placeholders, filled from the outcome by write_fit)
    work: ProfileWork | None = None
    #: the settings of the fit stored at ``where`` that this one replaces (other optics), None where it replaces none
    replaces: dict[str, Any] | None = None


@dataclass(frozen=True)
class ProfileWork:
    """What makes one job's profile where it is fitted (:func:`make_profile`): the capture read, the channel."""

    frames: CaptureFrames
    channel: str
    pixel_mm: float
    n_bins: int
    texture: str  # the capture's texture mode ("auto", "on", "off")


#: the FitJob fields a deferred job's profile fills (make_profile's keys)
MADE_FIELDS = ("profile", "profile_arrays", "centre", "has_variance")


def _channel_profile(merged: tuple[Any, ...], pattern: str, ch: str, pixel_mm: float, n_bins: int,
                     cap_texture: str) -> tuple[Any, tuple[float, ...]]:
    """(radial profile, spot centre) of one channel of a merged capture."""
    from labrig.analysis.psf_profile import radial_profile, spot_centre
    from labrig.analysis.psf_texture import TEXTURE_MIN_SHARE, texture_share

    rate, var, valid, saturated, _dark_names = merged
    centre = spot_centre(rate, valid, pattern=pattern, channel=ch, saturated=saturated & ~valid)
    prof = radial_profile(rate, var, valid, pattern, ch, centre, pixel_mm, n_bins=n_bins,
                          texture=cap_texture != "off")
    if (cap_texture == "auto"
            and texture_share(prof.value, prof.sigma, prof.texture_rel_cov) < TEXTURE_MIN_SHARE):
        prof = replace(prof, texture_rel_cov=None)  # none found: the independent-bin likelihood
    return prof, tuple(centre)


def _profile_arrays(prof: Any) -> dict[str, Any]:
    import numpy as np

    arrays = {"r_mm": prof.r_mm, "value": prof.value, "sigma": prof.sigma, "n_pixels": prof.n_pixels.astype(np.int64),
              "r_sd_mm": prof.r_sd_mm if prof.r_sd_mm is not None else np.zeros_like(prof.r_mm)}
    if prof.texture_rel_cov is not None:  # what the fit's full covariance took (docs/physics.md section 15)
        arrays["texture_rel_cov"] = np.asarray(prof.texture_rel_cov, dtype=float)
    return arrays


def make_profile(work: ProfileWork) -> dict[str, Any]:
    """A deferred job's profile (the HDR merge, the spot centre, the radial profile, as plan_fits makes them in
    the session's process): its :data:`MADE_FIELDS`. No file is read: runs in any process."""
    merged = merge_capture(work.frames)
    prof, centre = _channel_profile(merged, str(work.frames.pattern or ""), work.channel, work.pixel_mm,
                                    work.n_bins, work.texture)
    return {"profile": prof, "profile_arrays": _profile_arrays(prof), "centre": centre,
            "has_variance": merged[1] is not None}


@dataclass(frozen=True)
class FitOutcome:
    """What :func:`run_fit` returns: the fit, or the checks of a profile without signal (``fit`` None)."""

    fit: Any  # labrig.analysis.psf_fit.PSFFit or None
    checks: Any  # FitChecks of a profile without signal, else None
    model_settings: dict[str, Any]
    warnings: list[str]  # what the fit said (its own warnings and the ConvergenceWarnings caught)
    amplitude_check: dict[str, Any] | None = None  # under an amplitude prior: the shape's own amplitude against it
    made: dict[str, Any] | None = None  # a deferred job's profile fields (make_profile), which write_fit records


def plan_fits(session: Any, *, model: str, settings: dict[str, Any], seed: int = 0, amplitude: str = "free",
              max_steps: int = 20000, nwalkers: int = 64, gain_e_per_count: float | None = None,
              read_noise_e: float | None = None, n_bins: int = 40, refit: bool = False,
              flat_capture: str | None = None, samples: Any = None,
              white_reflectance: float | None = None,
              white_reflectance_sd: float | None = None, texture: str = "auto",
              defer: bool = False, kind_optics: bool = False) -> Iterator[FitJob | dict[str, Any]]:
    """The fits of a session's PSF captures, in order, as :func:`fit_session` makes them (lazily: a capture is
    HDR-merged when its first channel needs a fit): a :class:`FitJob` per fit to make, and the entry of
    ``fit_session``'s "skipped" list (a dict) where a fit with the same fingerprint is stored already.

    ``defer``: a job carries its capture as read (:class:`ProfileWork`) and :func:`run_fit` makes the profile
    (the same code on the same arrays: the same profile), so the merge and the profile, which on a 640 x 480
    capture cost more than a default fit, run where the fit runs (``labrig batch fit-psf``). Absolute profiles
    (``white_reflectance``) read the white standard's capture and are made here as without it.

    ``kind_optics`` (model "mc"): each capture's g and n are its sample's kind's (:func:`sample_optics`), a g or
    n in ``settings`` replacing them for every sample. A fit stored at the same path (``psf/<capture>/<channel>/
    <model>``, one per model) with other settings is replaced: the job's ``replaces`` holds the stored one's
    settings, and fit_session's entry says so."""
    import hashlib

    from labrig import __version__

    path = str(session.path)
    texture = _check_texture(texture)
    caps = session.captures(kind="psf")
    if samples is not None:  # only these samples' captures (a model setting such as g differs per sample)
        wanted = set(samples)
        caps = [c for c in caps if c.sample in wanted]
    if not caps:
        raise ArchiveError("the session holds no PSF captures (kind 'psf')"
                           + (f" of samples {sorted(samples)}" if samples is not None else ""), path=path)
    absolute = _absolute_mode(amplitude, white_reflectance, white_reflectance_sd)
    if absolute is not None:  # the white standard's own spot calibrates, it is not fitted
        caps = [c for c in caps if c.sample != "white"]
        skin_note = _check_absolute(session, caps, refuse_skin=absolute == "prior")
    noise = _noise_params(session, gain_e_per_count, read_noise_e)
    calibrations: dict[tuple[str, str], Any] = {}  # (line, channel) -> WhiteCalibration (prior mode)
    if absolute is None:
        skin_note = {}
    sample_info = session.samples()
    if kind_optics and model == "mc":
        _check_kind_optics(caps, sample_info, settings)
    if flat_capture is not None and flat_capture not in {c.name for c in session.captures()}:
        raise ArchiveError(f"no flat capture {flat_capture!r}; the session's captures are "
                           f"{[c.name for c in session.captures()]}", path=path)
    darks_read: dict[str, Any] = {}  # each dark capture read once for all the captures that name it
    for cap in caps:
        attrs = cap.attrs
        pattern = attrs.get("bayer") or ""
        if not pattern:
            raise ArchiveError(f"PSF capture {cap.name} is not a Bayer mosaic (no 'bayer' attribute)", path=path)
        pixel_mm = float(attrs["pixel_mm"])
        channels = [str(c).upper() for c in (attrs.get("channels") or ["R", "G", "B"])]
        merged: tuple[Any, ...] | None = None
        read: CaptureFrames | None = None
        # "auto" estimates the texture on skin only (melanin multiplies the spot; a phantom has none to find, and
        # the estimate costs 1.5 s a profile at 1280 x 960): phantoms fit, and keep their fingerprints, as "off"
        cap_texture = "off" if texture == "auto" and not is_skin(sample_info, cap.sample) else texture
        for ch in channels:
            ch_settings = dict(settings)
            if kind_optics and model == "mc":
                ch_settings.update(sample_optics(sample_info, cap.sample, settings))
            if model == "sog":
                ch_settings["channel"] = ch
            key = {"capture_checksum": cap.checksum, "capture": cap.name, "channel": ch, "model": model,
                   "settings": ch_settings, "amplitude": amplitude, "seed": seed, "max_steps": max_steps,
                   "nwalkers": nwalkers, "n_bins": n_bins, "noise": noise, "labrig": __version__,
                   "flat": None if flat_capture is None else session.capture(flat_capture).checksum}
            prior = None
            if white_reflectance is not None:  # (absent otherwise: older fits keep their fingerprints)
                key["white_reflectance"] = float(white_reflectance)
            if cap_texture != "off":  # the likelihood's covariance follows the texture estimate (absent: as before)
                key["texture"] = cap_texture
                key["texture_likelihood"] = TEXTURE_LIKELIHOOD
            if model == "mc":  # the table as the model reads it: a fit on the raw table is not one on the smoothed
                key["mc_table"] = _mc_table_key(ch_settings)
            if absolute == "prior":  # the calibration's error: the prior and what it came from (a new white
                # capture, reflectance or its sd refits; the fixed mode's fingerprint is as it was)
                prior, cal_key = _prior_for(session, cap, ch, calibrations, float(white_reflectance or 0.0),
                                            float(white_reflectance_sd or 0.0), flat_capture, noise)
                key.update(amplitude="prior", white_reflectance_sd=float(white_reflectance_sd or 0.0),
                           amplitude_prior=prior.key(), calibration=cal_key)
            fp = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()
            where = fit_path(cap.name, ch, model)
            if not refit and session.find_analysis(fp) is not None:
                found = session.analysis(where)
                prev = found[1] if found is not None else {}
                yield {"capture": cap.name, "channel": ch, "analysis": where, "checks_ok": prev.get("checks_ok"),
                       "warnings": [str(w) for w in (prev.get("warnings") or [])]}
                continue
            job_notes = (skin_note[cap.sample],) if cap.sample in skin_note else ()
            replaces = _replaced_settings(session, where, ch_settings)
            if defer and absolute is None:
                if read is None:
                    read = read_capture(session, cap, noise, flat_capture, darks_read)
                flat_src = [flat_capture] if flat_capture is not None else []
                sources = [cap.name, *sorted(set(read.dark_names)), *flat_src]
                yield FitJob(capture=cap.name, channel=ch, where=where, fingerprint=fp, model=model,
                             settings=ch_settings, amplitude=amplitude, seed=seed, max_steps=max_steps,
                             nwalkers=nwalkers, profile=None, profile_arrays={}, sources=sources, centre=(),
                             pixel_mm=pixel_mm, has_variance=False, flat_capture=flat_capture, notes=job_notes,
                             covariance=TEXTURE_COVARIANCE[cap_texture],
                             work=ProfileWork(read, ch, pixel_mm, n_bins, cap_texture), replaces=replaces)
                continue
            if merged is None:
                merged = merge_capture(read_capture(session, cap, noise, flat_capture, darks_read))
            sources = [cap.name, *merged[4]] + ([flat_capture] if flat_capture is not None else [])
            prof, centre = _channel_profile(merged, pattern, ch, pixel_mm, n_bins, cap_texture)
            job_amplitude: str = amplitude
            if absolute is not None:  # absolute R(r) from the line's spot on the white standard
                prof, white_name = _absolute(session, cap, prof, ch, ch_settings, pixel_mm, float(white_reflectance or 0),
                                             flat_capture, noise)
                sources.append(white_name)
                job_amplitude = "fixed" if prior is None else prior
            yield FitJob(capture=cap.name, channel=ch, where=where, fingerprint=fp, model=model,
                         settings=ch_settings, amplitude=job_amplitude, seed=seed, max_steps=max_steps,
                         nwalkers=nwalkers, profile=prof, profile_arrays=_profile_arrays(prof), sources=sources,
                         centre=centre, pixel_mm=pixel_mm, has_variance=merged[1] is not None,
                         flat_capture=flat_capture, notes=job_notes, covariance=TEXTURE_COVARIANCE[cap_texture],
                         replaces=replaces)


def _replaced_settings(session: Any, where: str, settings: dict[str, Any]) -> dict[str, Any] | None:
    """The settings of the fit stored at ``where`` where it differs from ``settings`` in one they both state (an
    mc fit at another g or n, a dipole at another n): the new fit replaces it (one fit per capture, channel and
    model); None where none is stored or it differs only in its fingerprint (a new labrig, a seed, the noise)."""
    stored = session.analysis(where)
    if stored is None:
        return None
    before = fit_settings(stored[1])
    return before if any(k in before and before[k] != v for k, v in settings.items()) else None


#: sample kind of a person (labrig.archive.checks.SAMPLE_KINDS): the epidermis attenuates the spot
SKIN_KIND = "subject"
#: fit_session's texture modes: "auto" estimates a multiplicative texture (skin's melanin) per skin profile and gives
#: the fit its covariance where it matters (labrig.analysis.psf_texture.TEXTURE_MIN_SHARE); "on" every profile,
#: always; "off" never
TEXTURE_MODES = ("auto", "on", "off")
#: the fit's covariance per texture mode: "on" takes the full covariance even where no texture is found (then the
#: mc model's exact tridiagonal Monte Carlo covariance), "off" the independent bins
TEXTURE_COVARIANCE = {"auto": "auto", "on": "full", "off": "diagonal"}


def is_skin(sample_info: dict[str, Any], sample: Any) -> bool:
    """A person (sample kind "subject") or a sample named as skin (the simulated rig's "skin" is recorded as a
    phantom): the epidermis attenuates the spot (absolute profiles) and its melanin textures it (texture "auto")."""
    return (sample_info.get(sample) or {}).get("kind") == SKIN_KIND or str(sample or "").lower().startswith("skin")


#: What the lab assumes of its samples' optics for the exact-transport fits (the 'mc' model scales one Monte
#: Carlo run per (g, n)), per kind of sample: the silicone phantoms' recipe, and skin's usual anisotropy and index
#: (docs/physics.md section 5). ``labrig fit-psf SESSION.h5`` (its default model, mc) and the demo take each
#: sample's from here (:func:`sample_optics`) unless g or n are given, which then apply to every sample.
SAMPLE_OPTICS: dict[str, dict[str, float]] = {"phantom": {"g": 0.6, "n": 1.41}, "skin": {"g": 0.8, "n": 1.4}}


def optics_kind(sample_info: dict[str, Any], sample: Any) -> str:
    """The :data:`SAMPLE_OPTICS` kind of a sample: "skin" where :func:`is_skin`, else "phantom" (the white
    standard and the phantoms)."""
    return "skin" if is_skin(sample_info, sample) else "phantom"


def sample_optics(sample_info: dict[str, Any], sample: Any, given: dict[str, Any] | None = None) -> dict[str, Any]:
    """The mc model's g and n for a sample: its kind's (:data:`SAMPLE_OPTICS`), each replaced by ``given``'s
    where that holds it (a g or n stated for every sample)."""
    out: dict[str, Any] = dict(SAMPLE_OPTICS[optics_kind(sample_info, sample)])
    out.update({k: v for k, v in (given or {}).items() if k in ("g", "n") and v is not None})
    return out


def _check_kind_optics(caps: list[Any], sample_info: dict[str, Any], settings: dict[str, Any]) -> None:
    """Every sample's mc model at its own g and n (:func:`sample_optics`) exists, checked before any fit is made:
    a g given for all samples (``--g 0.9``) with a kind's default n that has no table refused up front, naming the
    sample and where each value came from, instead of after the other samples' fits were written."""
    from labrig.analysis.psf_mc_tables import load_table
    from labrig.errors import InputError, LabrigError

    seen: set[tuple[Any, Any]] = set()
    for cap in caps:
        optics = sample_optics(sample_info, cap.sample, settings)
        key = (optics.get("g"), optics.get("n"))
        if key in seen:
            continue
        seen.add(key)
        try:  # the raw table (a file read, cached): the smoothing the model does on load is paid where it fits
            load_table(float(optics["g"]), float(optics["n"]), str(settings.get("table", "fit")), 0.0)
        except LabrigError as err:
            kind = optics_kind(sample_info, cap.sample)
            default = f"the {kind}s' default"
            said = ", ".join(f"{k} {optics.get(k)} ({'given' if settings.get(k) is not None else default})"
                             for k in ("g", "n"))
            raise InputError(f"sample {cap.sample!r} ({kind}) would be fitted with the mc model at {said}, and "
                             f"{err}; nothing was fitted. Give both --g and --n of a shipped table, or fit the "
                             "samples apart (--samples)") from None


def _check_texture(texture: str) -> str:
    from labrig.errors import InputError

    if texture not in TEXTURE_MODES:
        raise InputError(f"texture must be one of {', '.join(TEXTURE_MODES)}, got {texture!r}", name="texture")
    return texture


def _absolute_mode(amplitude: str, white_reflectance: Any, white_reflectance_sd: Any) -> str | None:
    """None (a relative profile), "fixed" or "prior" (an absolute profile), from fit_session's arguments, checked."""
    from labrig.errors import InputError
    from labrig.psf_absolute import check_reflectance

    if amplitude not in ("free", "fixed", "prior"):
        raise InputError(f"amplitude must be 'free', 'fixed' or 'prior', got {amplitude!r}", name="amplitude")
    if white_reflectance is None:
        if amplitude == "prior" or white_reflectance_sd is not None:
            raise InputError("an amplitude prior comes from the white standard's calibration: give its reflectance "
                             "(white_reflectance=R, --white-reflectance R[+-sd])", name="white_reflectance")
        return None
    _r, sd = check_reflectance(white_reflectance, white_reflectance_sd)
    # white_reflectance alone fixes the amplitude (this function's behaviour before the prior: the same fits and
    # fingerprints); a stated sd or amplitude "prior" gives the prior
    return "prior" if (amplitude == "prior" or sd is not None) else "fixed"


def _check_absolute(session: Any, caps: list[Any], *, refuse_skin: bool) -> dict[str, str]:
    """Before any fit: every capture's line has a PSF capture on the white standard; a person's skin (the epidermis
    attenuates the spot: docs/physics.md section 15, a free amplitude of 0.73) is refused (``refuse_skin``: the
    prior) or warned of (the fixed amplitude, as before the prior): {skin sample: the warning}."""
    from labrig.psf_absolute import white_psf_capture

    info = session.samples()
    # a person (kind "subject"), or a sample named as skin (the simulated rig's "skin" is recorded as a phantom)
    skin = sorted({str(c.sample) for c in caps if is_skin(info, c.sample)})
    why = ("the white standard's calibration does not hold on skin: the epidermis (melanin, hemoglobin) attenuates "
           "the spot by a factor no PSF model here holds (a free amplitude came out 0.73 on the simulated skin, and "
           "with it fixed mu_a came out +14 % off with 1 % intervals)")
    if skin and refuse_skin:
        raise ArchiveError(f"sample(s) {', '.join(skin)} are skin: {why}; fit skin without "
                           "--white-reflectance, and the phantoms apart with --samples", path=str(session.path))
    notes = {s: f"absolute profile of skin ({s}) with the amplitude fixed: {why}; its intervals exclude that error"
             for s in skin}
    missing = sorted({str(c.attrs.get("line")) for c in caps if white_psf_capture(session, c.attrs.get("line")) is None})
    if missing:
        raise ArchiveError(f"no PSF capture of line(s) {', '.join(missing)} on the white standard (sample 'white'): "
                           "--white-reflectance makes each profile absolute from its line's spot on the standard; add "
                           "a psf step on the white sample to the protocol, or fit without --white-reflectance",
                           path=str(session.path))
    return notes


def _prior_for(session: Any, cap: Any, ch: str, cache: dict[tuple[str, str], Any], reflectance: float,
               reflectance_sd: float, flat_capture: str | None, noise: Any) -> tuple[Any, dict[str, Any]]:
    """(the amplitude prior of one capture's channel, what it came from for the fingerprint)."""
    from labrig.psf_absolute import amplitude_prior, white_calibration, white_psf_capture

    line = str(cap.attrs.get("line"))
    if (line, ch) not in cache:
        white = white_psf_capture(session, line)
        cache[line, ch] = white_calibration(session, white, ch, reflectance=reflectance, reflectance_sd=reflectance_sd,
                                            flat_capture=flat_capture, noise=noise)
    cal = cache[line, ch]
    return amplitude_prior(cal, cap), {"white_capture": cal.capture,
                                       "white_checksum": session.capture(cal.capture).checksum,
                                       "noise_source": cal.noise_source}


def _absolute(session: Any, cap: Any, prof: Any, ch: str, settings: dict[str, Any], pixel_mm: float,
              reflectance: float, flat_capture: str | None, noise: Any) -> tuple[Any, str]:
    """(the profile as absolute R(r), the white standard's PSF capture) (labrig.psf_absolute)."""
    from labrig.psf_absolute import absolute_profile, incident_rate, white_psf_capture

    line = cap.attrs.get("line")
    white = white_psf_capture(session, line)
    if white is None:
        raise ArchiveError(f"no PSF capture of line {line!r} on the white standard (sample 'white') to make "
                           f"{cap.name} absolute; add a psf step on the white sample", path=str(session.path))
    if "n" not in settings:
        raise ArchiveError("an absolute profile needs the sample's index n in the model settings (Fresnel "
                           "transmission at its surface)", path=str(session.path))
    inc = incident_rate(session, white, ch, reflectance=reflectance, flat_capture=flat_capture, noise=noise)
    return absolute_profile(prof, cap, inc, pixel_mm=pixel_mm, n=float(settings["n"])), white.name


def run_fit(job: FitJob) -> FitOutcome:
    """Fit one job's profile (no file is read or written: this runs in any process)."""
    import warnings

    from labrig.analysis.psf_fit import NoSignalError, fit_psf
    from labrig.analysis.psf_models import get_model
    from labrig.errors import ConvergenceWarning

    made = None
    if job.work is not None:  # plan_fits(defer=True): the profile first
        made = make_profile(job.work)
        job = replace(job, work=None, **made)
    m = get_model(job.model, **job.settings)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            fit = fit_psf(job.profile, m, amplitude=job.amplitude, seed=job.seed, max_steps=job.max_steps,
                          nwalkers=job.nwalkers, covariance=job.covariance)
    except NoSignalError as err:  # recorded, not fitted: the session's other fits go on
        return FitOutcome(None, err.checks, dict(m.settings), list(err.checks.warnings), made=made)
    said = list(fit.warnings)
    said += [str(w.message) for w in caught if str(w.message) not in said]
    check = _amplitude_check(job, m, fit)
    if check is not None and abs(check["z"]) > AMPLITUDE_CONFLICT_Z:
        said.append(f"calibration conflict: the profile's shape alone asks for amplitude {check['free']:.4g} "
                    f"(+-{100 * check['free_sd_ln']:.2g} %), the white standard's calibration gives "
                    f"{check['prior_median']:g} +- {100 * check['prior_sd_ln']:.2g} % (z = {check['z']:.2g}); the "
                    "calibration, or the model's assumed optics (g, n) or its table, is off, and the intervals "
                    "under the prior lean on it")
    return FitOutcome(fit, None, dict(m.settings), said, check, made)


#: |z| of the free least-squares amplitude against the prior above which a fit says "calibration conflict"
AMPLITUDE_CONFLICT_Z = 3.0


def _amplitude_check(job: FitJob, model: Any, fit: Any = None) -> dict[str, Any] | None:
    """Under an amplitude prior: the shape's own amplitude, by weighted least squares of the same profile with the
    amplitude free and the model's own Monte Carlo variance in the weights (started at ``fit``'s medians), its sd
    of ln a (from the Jacobian, inflated by sqrt(chi^2/dof) where above 1, as fit_psf_lsq does), and
    z = ln(a_free / a_m) / sqrt(sd_free^2 + sd_prior^2); None otherwise or where the least-squares fit fails."""
    import math

    import numpy as np
    from scipy import optimize

    from labrig.analysis.psf_fit_problem import Problem, profile_arrays
    from labrig.errors import InputError

    prior: Any = job.amplitude
    if not hasattr(prior, "sd_ln"):
        return None
    try:
        r, y, s, rsd = profile_arrays(job.profile)
        prob = Problem(model, r, y, s, "free", rsd)
    except InputError:
        return None
    q = len(prob.names)
    med = {} if fit is None else {n: p["median"] for n, p in fit.params.items()}
    x0 = np.array([math.log(med.get(n, math.exp(0.5 * (lo + hi)))) for n, lo, hi in
                   zip(prob.names, prob.lo, prob.hi, strict=True)] + [math.log(med.get("amplitude", prior.median))])
    lo = np.concatenate([prob.lo, [x0[q] - 3.0]])
    hi = np.concatenate([prob.hi, [x0[q] + 3.0]])

    def resid(x: np.ndarray) -> np.ndarray:
        m, mv = prob.shape_var(x[None, :q])
        a = math.exp(x[q])
        v = prob.var0 + (0.0 if mv is None else a * a * mv[0])
        return (y - a * m[0]) / np.sqrt(v)

    try:
        sol = optimize.least_squares(resid, np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), method="trf",
                                     x_scale="jac", max_nfev=400)
        cov = np.linalg.pinv(sol.jac.T @ sol.jac) * max(1.0, float(np.sum(sol.fun**2)) / max(1, y.size - q - 1))
    except (ValueError, np.linalg.LinAlgError):
        return None
    a, sd = math.exp(float(sol.x[q])), math.sqrt(max(float(cov[q, q]), 0.0))
    if not (math.isfinite(a) and math.isfinite(sd)):
        return None
    z = math.log(a / prior.median) / math.sqrt(sd * sd + prior.sd_ln**2)
    return {"free": a, "free_sd_ln": sd, "prior_median": float(prior.median), "prior_sd_ln": float(prior.sd_ln),
            "z": z}


def write_fit(session: Any, job: FitJob, outcome: FitOutcome) -> dict[str, Any]:
    """Record one fit in a session open for writing; returns its entry of ``fit_session``'s "fitted" list."""
    if outcome.made is not None:  # a deferred job: its profile as run_fit made it
        job = replace(job, work=None, **outcome.made)
    where, ch = job.where, job.channel
    if outcome.fit is None:
        ck = outcome.checks
        session.write_analysis(where, job.profile_arrays, {
            "model": job.model, "channel": ch, "settings_json": json.dumps(outcome.model_settings, sort_keys=True),
            "param_names": [], "amplitude_mode": str(job.amplitude), **_prior_attrs(job), "converged": False,
            "informative": False,
            "checks_ok": False, "warnings": list(ck.warnings), "checks_json": json.dumps(ck.to_dict()),
            "centre_px": list(job.centre), "pixel_mm": job.pixel_mm, "seed": job.seed,
            "flat_capture": job.flat_capture or ""}, sources=job.sources, fingerprint=job.fingerprint)
        return {"capture": job.capture, "channel": ch, "analysis": where, "params": {}, "converged": False,
                "checks_ok": False, "warnings": list(ck.warnings), "amplitude": _amplitude_entry(job),
                **_replaces_entry(job)}
    fit = outcome.fit
    ck = fit.checks
    said = list(outcome.warnings) + [n for n in job.notes if n not in outcome.warnings]
    fa: dict[str, Any] = {
        "model": job.model, "channel": ch, "settings_json": json.dumps(fit.settings, sort_keys=True),
        "param_names": list(fit.param_names), "amplitude_mode": str(job.amplitude), **_prior_attrs(job),
        "converged": bool(fit.converged), "acceptance_fraction": fit.acceptance_fraction,
        "tau": list(fit.tau), "ess": list(fit.ess), "steps": fit.steps, "seconds": fit.seconds,
        "waic": fit.waic, "bic": fit.bic, "log_likelihood_max": fit.log_likelihood_max,
        "centre_px": list(job.centre), "pixel_mm": job.pixel_mm,
        "excluded_radius_mm": job.profile.excluded_radius_mm,
        "sigma_source": "max(scatter, noise model)" if job.has_variance else "pixel scatter",
        "seed": job.seed, "warnings": said, "flat_capture": job.flat_capture or "",
        "covariance": str(fit.extra.get("covariance", "diagonal")),
    }
    if outcome.amplitude_check is not None:
        fa["amplitude_check_json"] = json.dumps(outcome.amplitude_check, sort_keys=True)
    if ck is not None:
        fa.update({"informative": bool(ck.informative), "adequate": ck.adequate,
                   "identifiable": ck.identifiable, "checks_ok": bool(ck.ok),
                   "checks_json": json.dumps(ck.to_dict())})
    for n, p in [*fit.params.items(), *fit.derived.items()]:
        fa[f"{n}_median"] = p["median"]
        fa[f"{n}_ci68"] = p["ci68"]
        fa[f"{n}_ci95"] = p["ci95"]
    arrays = {**job.profile_arrays, "chain": fit.chain, "correlation": fit.correlation}
    session.write_analysis(where, arrays, fa, sources=job.sources, fingerprint=job.fingerprint)
    return {"capture": job.capture, "channel": ch, "analysis": where, "params": fit.params, "derived": fit.derived,
            "converged": bool(fit.converged), "checks_ok": None if ck is None else bool(ck.ok), "warnings": said,
            "amplitude": _amplitude_entry(job, outcome), **_replaces_entry(job)}


def _replaces_entry(job: FitJob) -> dict[str, Any]:
    """fit_session's entry of a fit that replaced a stored one at other settings: ``replaces`` (its settings)."""
    return {} if job.replaces is None else {"replaces": dict(job.replaces)}


def _amplitude_entry(job: FitJob, outcome: FitOutcome | None = None) -> dict[str, Any]:
    """The amplitude mode of a fit, its prior where it had one, and the shape's own amplitude against the prior
    ("check", :func:`_amplitude_check`) (fit_session's entries)."""
    to_dict = getattr(job.amplitude, "to_dict", None)
    out = to_dict() if to_dict is not None else {"mode": str(job.amplitude)}
    if outcome is not None and outcome.amplitude_check is not None:
        out["check"] = dict(outcome.amplitude_check)
    return out


def _prior_attrs(job: FitJob) -> dict[str, Any]:
    """The archive's record of an amplitude prior (attr ``amplitude_prior_json``), none without one."""
    to_json = getattr(job.amplitude, "to_json", None)
    return {} if to_json is None else {"amplitude_prior_json": to_json()}


def fit_session(path: str, *, model: str, settings: dict[str, Any], seed: int = 0, amplitude: str = "free",
                max_steps: int = 20000, nwalkers: int = 64, gain_e_per_count: float | None = None,
                read_noise_e: float | None = None, n_bins: int = 40, refit: bool = False,
                flat_capture: str | None = None, samples: Any = None,
                white_reflectance: float | None = None, white_reflectance_sd: float | None = None,
                texture: str = "auto", kind_optics: bool = False) -> dict[str, Any]:
    """Fit every PSF capture of a session (or of the ``samples`` named), one fit per channel the capture's laser
    line lights.

    Results go to ``/analysis/psf/<capture>/<channel>/<model>`` (arrays: the profile ``r_mm``, ``value``,
    ``sigma``, ``n_pixels``, ``r_sd_mm`` (radius spread per bin, which the fit averages the model over),
    the thinned ``chain`` and the ``correlation``; attrs: medians, intervals, diagnostics, settings),
    with the capture and its darks as sources. The fingerprint digests the capture's frame checksum, the
    model, its settings, the fit options and the labrig version: a re-run skips fits already present for
    the same inputs (``refit=True`` fits again). ``flat_capture`` names a capture of a uniformly lit diffuser
    whose relative response (vignetting, pixel response) divides the PSF's rate before the profile is
    taken; without it the rate is used as is (vignetting then steepens the tail: on the simulated bench,
    5 % corner vignetting biases mua by +1.5 to +3 %). ``white_reflectance`` (the white standard's reflectance)
    makes each profile absolute from its line's PSF capture on the white sample (:mod:`labrig.psf_absolute`).
    Alone it fits with the amplitude fixed at 1 (the calibration taken as exact); with ``white_reflectance_sd``
    (the reflectance's stated standard deviation, 0 allowed) or ``amplitude="prior"`` the amplitude has a
    log-normal prior of the calibration's own error (the white capture's noise, the flat's, the power readings'
    scatter, that sd; docs/physics.md "The amplitude prior"), recorded in attr ``amplitude_prior_json`` and in
    each entry's ``amplitude``, and digested in the fingerprint with the white capture's checksum. Not for skin
    (sample kind "subject", or a name starting "skin"): its epidermis attenuates the spot by a factor no model here
    holds; refused with the prior, warned of (each fit's warnings) with the amplitude fixed.

    ``texture`` ("auto", the default; "on"; "off"): each profile's multiplicative texture (skin's melanin, which
    multiplies the spot pixel by pixel) estimated from the capture itself (``radial_profile(texture=True)``):
    with "auto" on skin samples only (kind "subject", or a name starting "skin"), and where it adds at least
    :data:`labrig.analysis.psf_texture.TEXTURE_MIN_SHARE` of some bin's variance the fit's likelihood takes the profile's full covariance, the texture's correlation across bins
    and the mc model's exact Monte Carlo covariance included (``fit_psf(covariance="full")``; docs/physics.md
    section 15); the profile's ``texture_rel_cov`` is recorded with the fit (attr ``covariance`` says which
    likelihood). "on" fits every profile so, with whatever texture was found (none: the mc model's tridiagonal
    covariance alone). Phantoms under "auto" fit as "off" does (the independent-bin likelihood, the fingerprints
    of fits made before the option); on the simulated phantoms the estimate finds no texture anyway (0.1 mm
    pixels: nothing past lag 0), or a short-range pixel correlation of a few % (0.05 mm pixels, green).

    Each fit records its checks (:class:`labrig.analysis.psf_fit.FitChecks`): attrs ``converged``,
    ``informative``, ``adequate``, ``identifiable`` (where made), ``checks_ok``, ``warnings`` (what failed, in
    words), ``checks_json`` (the numbers) and ``mueff_*`` where derived. A profile with no signal is recorded
    with its profile arrays, no chain and no medians (``informative`` False), and the session's other fits go
    on.

    The work is three steps, which ``labrig batch fit-psf`` (:mod:`labrig.batch`) runs in other processes:
    :func:`plan_fits` (read the captures, make the profiles), :func:`run_fit` (fit one profile) and
    :func:`write_fit` (record it).

    ``kind_optics`` (model "mc"): each sample's g and n from its kind (:func:`sample_optics`: the phantoms' and
    skin's, :data:`SAMPLE_OPTICS`), a g or n in ``settings`` replacing them for every sample; the result's
    ``optics`` says what each sample got. A fit that replaces one stored at other settings (the same capture,
    channel and model: another g or n) says so in its entry's ``replaces`` (the stored one's settings).

    Returns
    -------
    dict: {"session", "fitted": [...], "skipped": [...]} with one entry per (capture, channel), each with
    ``checks_ok`` and ``warnings``; for model "mc" also "optics": {sample: {"kind", "g", "n", "from"}}.
    """
    from labrig.analysis.psf_models import get_model
    from labrig.session import open_session

    get_model(model, **settings)  # validate before opening the archive for writing
    out: dict[str, Any] = {"session": str(path), "fitted": [], "skipped": []}
    with open_session(path, "a") as session:
        if model == "mc":
            out["optics"] = optics_summary(session, settings, kind_optics=kind_optics, samples=samples)
        for job in plan_fits(session, model=model, settings=settings, seed=seed, amplitude=amplitude,
                             max_steps=max_steps, nwalkers=nwalkers, gain_e_per_count=gain_e_per_count,
                             read_noise_e=read_noise_e, n_bins=n_bins, refit=refit, flat_capture=flat_capture,
                             samples=samples, white_reflectance=white_reflectance,
                             white_reflectance_sd=white_reflectance_sd, texture=texture, kind_optics=kind_optics):
            if isinstance(job, FitJob):
                out["fitted"].append(write_fit(session, job, run_fit(job)))
            else:
                out["skipped"].append(job)
    return out


def optics_summary(session: Any, settings: dict[str, Any], *, kind_optics: bool,
                   samples: Any = None) -> dict[str, dict[str, Any]]:
    """The mc model's g and n for each sample with a PSF capture (of ``samples``, where given), as
    :func:`plan_fits` gives them: {sample: {"kind", "g", "n", "from"}}, "from" naming where each came from."""
    info = session.samples()
    out: dict[str, dict[str, Any]] = {}
    for cap in session.captures(kind="psf"):
        name = cap.sample
        if (samples is not None and name not in set(samples)) or str(name) in out:
            continue
        kind = optics_kind(info, name)
        if kind_optics:
            got = sample_optics(info, name, settings)
            said = {k: ("given" if settings.get(k) is not None else f"the {kind}s' default") for k in ("g", "n")}
            src = said["g"] if said["g"] == said["n"] else f"g {said['g']}, n {said['n']}"
        else:
            got = {k: settings.get(k) for k in ("g", "n")}
            src = "given"
        out[str(name)] = {"kind": kind, "g": got.get("g"), "n": got.get("n"), "from": src}
    return out
