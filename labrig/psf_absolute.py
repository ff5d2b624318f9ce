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
"""

from __future__ import annotations

import dataclasses
from typing import Any

from labrig.errors import ArchiveError

__all__ = ["fresnel_t_in", "white_psf_capture", "incident_rate", "absolute_profile"]


def fresnel_t_in(n: float) -> float:
    """Fraction of a normally incident beam transmitted into a medium of index n from air."""
    # Fresnel reflectance at normal incidence R = ((n - 1)/(n + 1))^2 (Born & Wolf, Principles of Optics, sec. 1.5)
    return 1.0 - ((n - 1.0) / (n + 1.0)) ** 2


def _power_mw(cap: Any) -> float:
    pf = cap.per_frame
    if "laser_mw" not in pf:
        raise ArchiveError(f"PSF capture {cap.name} records no laser power (per-frame 'laser_mw')")
    import numpy as np

    p = np.asarray(pf["laser_mw"], dtype=float)
    if not (p.size and np.all(p > 0) and np.ptp(p) <= 1e-9 * p.max()):
        raise ArchiveError(f"PSF capture {cap.name} has laser powers {p.tolist()} mW: one power > 0 expected")
    return float(p[0])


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
