"""Absolute PSF profiles from a session: the laser spot on the white standard calibrates the camera's response.

A fit with a free amplitude learns mu_a and mu_s' from the profile's shape alone, and there they are weakly
separated (the tail pins mu_eff; only the near-source shape splits it). An absolute profile, R(r) in 1/mm^2
per unit incident power, pins the amplitude: with ``amplitude="fixed"`` the model's own absolute R(r) must
match it, so the total diffuse reflectance enters the fit too.

What the rig records gives it, when the protocol takes a PSF capture of the same laser line on the white
standard (a ``psf`` step on the white sample): the plane integral of that spot's count rate divided by the
standard's reflectance is the count rate of the incident beam (:func:`labrig.analysis.psf_profile.
incident_from_white`); the laser power each capture read back (per-frame ``laser_mw``) scales it to the
sample's capture; the pixel pitch turns counts/s per pixel into 1/mm^2 (:func:`labrig.analysis.psf_profile.
to_reflectance`). Both captures go through the same HDR merge and flat field, at the same spot, through the
same crossed analyzer (a diffuse standard depolarizes, so the analyzer's 1/2 cancels).

What it does not calibrate: the sample's surface. The light that enters is t_in = 1 - ((n - 1)/(n + 1))^2 of
the incident (the Fresnel equations at normal incidence: Born & Wolf, Principles of Optics, section 1.5),
and for skin the epidermis's melanin and hemoglobin attenuate the spot by a factor the PSF model does not
hold. :func:`absolute_profile` divides t_in out; for skin a fixed amplitude is therefore biased (use a free
one, or a model with the epidermis).

The calibration's own error (:func:`white_calibration`, :class:`AmplitudePrior`). With the amplitude fixed at 1
that error enters as if exact, and intervals that ignore it are too narrow (docs/physics.md section 15: 40 %
coverage of mu_a's 95 % intervals over 20 seeds). Its terms, each a relative standard deviation of the scale
(an sd of ln A): the white capture's noise, summed over the frame as the plane integral sums it (shot and read
noise of the few pixels that hold the spot, at the shortest unsaturated exposure); the flat field's noise at
those pixels (the same flat divides the sample's profile, where it averages out over many pixels); the laser
power readings' scatter within each capture (the standard error of their mean); and the standard's reflectance
as stated by the user. They add in quadrature into the width of a log-normal prior on the amplitude,
ln A ~ N(0, sd_ln^2) (docs/physics.md, "The amplitude prior").

The pixel noise comes from a camera noise model (the session's "camera" calibration or the command line's
gain and read noise); without one, from the photon transfer of the session's own repeated frames
(:func:`labrig.photon_transfer.photon_transfer`, EMVA 1288 sec. 6.3: the white reference's repeats, a pair's
repeats and the darks; ``labrig calibrate-camera`` prints the same numbers).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from labrig.errors import ArchiveError, InputError

__all__ = ["fresnel_t_in", "white_psf_capture", "incident_rate", "absolute_profile", "power_reading",
           "WhiteCalibration", "white_calibration", "AmplitudePrior", "amplitude_prior",
           "check_reflectance", "parse_reflectance", "POWER_SPREAD_MAX"]

#: the most relative spread (max - min) / mean of one capture's per-frame laser power readings taken as readback
#: scatter about one power; a capture whose readings spread more was taken at several powers
POWER_SPREAD_MAX = 0.05


def fresnel_t_in(n: float) -> float:
    """Fraction of a normally incident beam transmitted into a medium of index n from air."""
    # Fresnel reflectance at normal incidence R = ((n - 1)/(n + 1))^2 (Born & Wolf, Principles of Optics, sec. 1.5)
    return 1.0 - ((n - 1.0) / (n + 1.0)) ** 2


def power_reading(cap: Any) -> tuple[float, float]:
    """(mean laser power of a capture's frames, mW; the relative standard error of that mean from the readings'
    scatter, 0 for identical readings). Readings spreading more than :data:`POWER_SPREAD_MAX` are refused."""
    pf = cap.per_frame
    if "laser_mw" not in pf:
        raise ArchiveError(f"PSF capture {cap.name} records no laser power (per-frame 'laser_mw')")
    import numpy as np

    p = np.asarray(pf["laser_mw"], dtype=float)
    if not (p.size and np.all(np.isfinite(p)) and np.all(p > 0)):
        raise ArchiveError(f"PSF capture {cap.name} has laser powers {p.tolist()} mW: one power > 0 expected")
    mean = float(p.mean())
    if np.ptp(p) <= 1e-9 * p.max():
        return float(p[0]), 0.0
    if np.ptp(p) > POWER_SPREAD_MAX * mean:
        raise ArchiveError(f"PSF capture {cap.name} has laser powers {p.tolist()} mW: one power > 0 expected (its "
                           f"readings spread by more than {100 * POWER_SPREAD_MAX:g} %, more than readback scatter)")
    return mean, float(p.std(ddof=1) / math.sqrt(p.size) / mean)


def _power_mw(cap: Any) -> float:
    return power_reading(cap)[0]


def white_psf_capture(session: Any, line: str, *, white_sample: str = "white") -> Any:
    """The last PSF capture of ``line`` on the white standard, or None."""
    found = [c for c in session.captures(kind="psf") if c.sample == white_sample and c.attrs.get("line") == line]
    return found[-1] if found else None


def incident_rate(session: Any, white_cap: Any, channel: str, *, reflectance: float,
                  flat_capture: str | None = None, noise: tuple[float, float] | None = None) -> tuple[float, float]:
    """(count rate of the incident beam in ``channel`` on a perfect diffuse reflector, counts/s; the laser power
    it was taken at, mW) from a PSF capture on the white standard of the given reflectance."""
    from labrig.analysis.psf_profile import incident_from_white
    from labrig.psf_archive import capture_rate, flat_field

    rate, _var, valid, _sat, _darks = capture_rate(session, white_cap, noise)
    pattern = white_cap.attrs.get("bayer") or ""
    if flat_capture is not None:
        rate = rate / flat_field(session, flat_capture, rate.shape, pattern)
    return incident_from_white(rate, valid, pattern, channel, reflectance=reflectance), _power_mw(white_cap)


def absolute_profile(profile: Any, cap: Any, incident: tuple[float, float], *, pixel_mm: float,
                     n: float) -> Any:
    """A capture's radial profile (counts/s per pixel) as the model's absolute R(r) (1/mm^2 per unit power
    entering the sample): divided by the incident rate scaled to the capture's laser power, the pixel area and
    the surface's Fresnel transmission (module notes)."""
    from labrig.analysis.psf_profile import to_reflectance

    inc, p_white = incident
    inc_here = inc * _power_mw(cap) / p_white  # the incident rate is proportional to the laser power
    prof = to_reflectance(dataclasses.replace(profile, pixel_mm=pixel_mm, units="counts/s"), inc_here)
    t = fresnel_t_in(n)
    return dataclasses.replace(prof, value=prof.value / t, sigma=prof.sigma / t,
                               sigma_scatter=None if prof.sigma_scatter is None else prof.sigma_scatter / t,
                               sigma_noise=None if prof.sigma_noise is None else prof.sigma_noise / t)


# ------------------------------------------------------------------------------------------------------------
# the calibration's own error


def check_reflectance(value: Any, sd: Any = None) -> tuple[float, float | None]:
    """The white standard's reflectance R in (0, 1] and its stated standard deviation (>= 0, or None), checked."""
    try:
        r = float(value)
    except (TypeError, ValueError):
        raise InputError(f"the white standard's reflectance must be a number in (0, 1], got {value!r}",
                         name="white_reflectance") from None
    if not (math.isfinite(r) and 0.0 < r <= 1.0):
        raise InputError(f"the white standard's reflectance must be in (0, 1] (a fraction, e.g. 0.99 for 99 %), got "
                         f"{value!r}", name="white_reflectance")
    if sd is None:
        return r, None
    try:
        s = float(sd)
    except (TypeError, ValueError):
        raise InputError(f"the reflectance's standard deviation must be a number >= 0, got {sd!r}",
                         name="white_reflectance_sd") from None
    if not (math.isfinite(s) and s >= 0.0):
        raise InputError(f"the reflectance's standard deviation must be >= 0 (e.g. 0.01 for 99 % +- 1 %), got {sd!r}",
                         name="white_reflectance_sd")
    if s >= r:
        raise InputError(f"the reflectance's standard deviation {s:g} is not below the reflectance {r:g}; state the "
                         "standard's certified uncertainty (a few percent at most)", name="white_reflectance_sd")
    return r, s


def parse_reflectance(text: str) -> tuple[float, float | None]:
    """``"0.99"``, ``"0.99+-0.01"``, ``"0.99±0.01"`` or ``"0.99+/-0.01"``: (R, sd or None), checked."""
    s = str(text).strip()
    for sep in ("±", "+/-", "+-"):
        if sep in s:
            a, b = s.split(sep, 1)
            return check_reflectance(a.strip(), b.strip())
    return check_reflectance(s)


@dataclasses.dataclass(frozen=True)
class WhiteCalibration:
    """The absolute scale from a line's spot on the white standard, and its error terms (module notes).

    incident : count rate of the incident beam on a perfect diffuse reflector (counts/s) at power ``p_white``.
    p_white : the white capture's mean laser power (mW).
    terms : relative standard deviation of ``incident`` per source: "white_noise", "flat_noise", "power_white",
        "reflectance" (each an sd of ln incident).
    noise_source : where the pixel noise came from ("camera noise model" or "photon transfer of <captures>").
    capture : the white standard's PSF capture; reflectance, reflectance_sd : as given.
    """

    incident: float
    p_white: float
    terms: dict[str, float]
    noise_source: str
    capture: str
    reflectance: float
    reflectance_sd: float


def _flat_relvar(session: Any, flat_capture: str, pattern: str, shape: tuple[int, ...]) -> Any:
    """Per pixel, the relative variance of the flat field (the mean of its frames, as flat_field takes it): the
    frames' pooled within-analyzer scatter about each pixel's mean, relative to its level, over the frame count,
    averaged per Bayer channel (one value per channel: a few frames make a per-pixel value too noisy)."""
    import numpy as np

    from labrig.analysis.bayer import channel_map

    cap = session.capture(flat_capture)
    frames = np.asarray(cap.frames, dtype=np.float64) - float(cap.per_frame["black_level"][0])
    groups = list(cap.attrs.get("analyzer") or ["all"] * frames.shape[0])
    cmap = channel_map(pattern, shape)
    out = np.zeros(shape)
    n = frames.shape[0]
    for c in range(3):
        sel = cmap == c
        ss, dof = 0.0, 0
        for g in dict.fromkeys(groups):
            idx = [i for i, x in enumerate(groups) if x == g]
            if len(idx) < 2:
                continue
            v = frames[idx][:, sel]
            lev = v.mean(axis=1, keepdims=True)
            v = v * (lev.mean() / np.where(lev > 0, lev, 1.0))
            m = v.mean(axis=0)
            good = m > 0
            ss += float(np.sum(np.var(v[:, good], axis=0, ddof=1) / m[good] ** 2))
            dof += int(good.sum())
        out[sel] = ss / dof / n if dof else 0.0
    return out


def white_calibration(session: Any, white_cap: Any, channel: str, *, reflectance: float,
                      reflectance_sd: float = 0.0, flat_capture: str | None = None,
                      noise: tuple[float, float] | None = None) -> WhiteCalibration:
    """:func:`incident_rate` (the same value) with its error terms (module notes).

    The pixel variance of the white capture comes from ``noise`` (electrons per count at unit gain, read noise in
    electrons) or, without it, from the photon transfer of the session's repeated frames
    (:func:`labrig.photon_transfer.photon_transfer`); the capture is merged again with that noise model for the
    variance only, so the incident rate equals :func:`incident_rate`'s. Raises ArchiveError when neither gives a
    noise model."""
    import numpy as np

    from labrig.analysis.bayer import channel_map
    from labrig.psf_archive import capture_rate, flat_field

    r, sd = check_reflectance(reflectance, reflectance_sd)
    sd = sd or 0.0
    inc, p_white = incident_rate(session, white_cap, channel, reflectance=r, flat_capture=flat_capture, noise=noise)
    _p, p_rel = power_reading(white_cap)
    if noise is not None:
        noise_v, source = noise, "camera noise model"
    else:
        from labrig.photon_transfer import photon_transfer

        try:
            pt = photon_transfer(session)
        except ArchiveError as e:
            why = str(e).removeprefix(f"{e.path}: ") if e.path else str(e)
            raise ArchiveError(f"no camera noise model to weigh the white standard's capture by, and the session's "
                               f"own frames give none ({why}): give --gain-e-per-count and --read-noise-e, "
                               "record a 'camera' calibration (labrig calibrate-camera --record, or the rig file's "
                               "[devices.CAMERA.noise]), or take a white reference (its repeated frames give the "
                               "noise by photon transfer)", path=str(session.path)) from None
        noise_v = (pt.e_per_count, pt.read_noise_e)
        source = f"photon transfer of {', '.join(sorted({p.capture for p in pt.pairs}))}"
    rate, var, valid, _sat, _d = capture_rate(session, white_cap, noise_v)
    pattern = white_cap.attrs.get("bayer") or ""
    use = channel_map(pattern, rate.shape) == "RGB".index(str(channel).upper())
    flat = np.ones(rate.shape)
    terms = {"white_noise": 0.0, "flat_noise": 0.0, "power_white": p_rel, "reflectance": sd / r}
    if flat_capture is not None:
        flat = flat_field(session, flat_capture, rate.shape, pattern)
    s = rate[use] / flat[use]
    total = float(np.sum(s))
    if not total > 0:
        raise ArchiveError(f"the white standard's capture {white_cap.name} has no signal in channel {channel}",
                           path=str(session.path))
    assert var is not None
    terms["white_noise"] = math.sqrt(float(np.sum(var[use] / flat[use] ** 2))) / total
    if flat_capture is not None:
        relvar = _flat_relvar(session, flat_capture, pattern, rate.shape)
        terms["flat_noise"] = math.sqrt(float(np.sum(s * s * relvar[use]))) / total
    return WhiteCalibration(incident=inc, p_white=p_white, terms=terms, noise_source=source, capture=white_cap.name,
                            reflectance=r, reflectance_sd=sd)


class AmplitudePrior(str):
    """A log-normal prior on a fit's amplitude, ln A ~ N(ln median, sd_ln^2), passed to
    :func:`labrig.analysis.psf_fit.fit_psf` as its ``amplitude`` (the string "prior": the fit records that mode;
    :class:`labrig.analysis.psf_fit_problem.Problem` reads the prior from it). ``terms`` says what its width is
    made of (relative sds, added in quadrature)."""

    median: float
    sd_ln: float
    terms: dict[str, float]

    def __new__(cls, median: float = 1.0, sd_ln: float = 0.0, terms: dict[str, float] | None = None):
        m, s = float(median), float(sd_ln)
        if not (math.isfinite(m) and m > 0):
            raise InputError(f"the amplitude prior's median must be > 0, got {median!r}", name="amplitude")
        if not (math.isfinite(s) and s > 0):
            raise InputError(f"the amplitude prior's sd of ln A must be > 0, got {sd_ln!r}; an exact calibration is "
                             "amplitude 'fixed'", name="amplitude")
        obj = super().__new__(cls, "prior")
        obj.median, obj.sd_ln = m, s
        obj.terms = {str(k): float(v) for k, v in (terms or {}).items()}
        return obj

    def __reduce__(self):  # pickled by value (fits run in other processes)
        return (AmplitudePrior, (self.median, self.sd_ln, dict(self.terms)))

    def to_dict(self) -> dict[str, Any]:
        return {"mode": "prior", "distribution": "lognormal", "median": self.median, "sd_ln": self.sd_ln,
                "terms": dict(self.terms)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def key(self) -> dict[str, Any]:
        """The prior as it enters a fingerprint (rounded to 6 significant digits: noise in the last bits of a
        re-merge does not refit)."""
        return {"median": float(f"{self.median:.6g}"), "sd_ln": float(f"{self.sd_ln:.6g}")}


def amplitude_prior(cal: WhiteCalibration, sample_cap: Any) -> AmplitudePrior:
    """The prior on the amplitude of ``sample_cap``'s absolute profile (made with ``cal``): median 1, sd of ln A the
    quadrature sum of the calibration's terms and the sample capture's own power-reading term."""
    _p, p_rel = power_reading(sample_cap)
    terms = {**cal.terms, "power_sample": p_rel}
    sd = math.sqrt(sum(v * v for v in terms.values()))
    if not sd > 0:
        raise ArchiveError(f"the calibration of {sample_cap.name} by {cal.capture} has no stated error at all; fix the "
                           "amplitude instead (amplitude 'fixed')")
    return AmplitudePrior(1.0, sd, terms)
