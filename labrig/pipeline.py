"""From archived captures to the arrays the analysis works on (the only place that reads both).

Analysis functions take arrays; this module turns a session's raw captures into those arrays with the
calibrations the session recorded: dark frames subtracted, saturation masked, Bayer tiles binned to RGB
(no demosaicing: each 2x2 tile is one RGB pixel, so the pixel scale doubles; with ``centre=True`` its R
and B are moved a quarter superpixel to the tile centre, where the greens' mean is, so that channels
compare at one point: :func:`labrig.analysis.bayer.centre_binned`), counts turned into rates
by the exposure, the polarization pair split with the analyzer's measured extinction, and the diffuse
image normalized to the white reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.analysis.bayer import Filter1D, bin2x2, bin_mask, centre_binned, centring_filters
from labrig.analysis.polarization import split_pair
from labrig.analysis.raw import linearize
from labrig.errors import ArchiveError


@dataclass(frozen=True)
class PairImages:
    """Diffuse and specular images of one polarization pair (RGB, half the sensor resolution).

    ``diffuse`` and ``specular`` are relative to the white reference's diffuse level (1 = white) when a white
    reference was archived, else rates in counts per second; ``valid`` is False where any input saturated.
    ``noise_filters`` are the per-channel filters that centred the Bayer superpixels (None when not
    centred): pass them to :func:`labrig.analysis.separation.separate` so that its noise estimate knows
    that the noise of neighbouring R (B) pixels is correlated.
    """

    diffuse: np.ndarray  # (H, W, 3)
    specular: np.ndarray  # (H, W, 3)
    valid: np.ndarray  # (H, W) bool
    pixel_mm: float
    capture: str
    sample: str | None
    white_normalized: bool
    extinction: float
    noise_filters: tuple[tuple[Filter1D, Filter1D], ...] | None = None


def _capture(session: Any, name: str) -> Any:
    for c in session.captures():
        if c.name == name:
            return c
    raise ArchiveError(f"no capture {name!r} in the session; `labrig inspect` lists them", path=str(session.path))


def _mean_dark(session: Any, name: str | None) -> np.ndarray | None:
    if not name:
        return None
    return np.mean(_capture(session, name).frames.astype(np.float64), axis=0)


def _rgb_rate(frame: np.ndarray, black: float, white: float, exposure_s: float, bayer: str | None,
              dark: np.ndarray | None, centre: bool = False) -> tuple[np.ndarray, np.ndarray]:
    lin, valid = linearize(frame, black, white, dark=dark, pattern=bayer)
    if bayer and centre:
        rgb, ok = centre_binned(bin2x2(lin, bayer), bayer, bin_mask(valid, bayer))
        assert ok is not None
        return rgb / exposure_s, np.all(ok, axis=-1)
    if bayer:
        return bin2x2(lin, bayer) / exposure_s, np.all(bin_mask(valid, bayer), axis=-1)
    return lin / exposure_s, valid if valid.ndim == 2 else np.all(valid, axis=-1)


def _frame_rate(cap: Any, i: int, dark: np.ndarray | None, centre: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i`` of a capture as an RGB rate (counts/s) and its validity (H, W)."""
    pf = cap.per_frame
    return _rgb_rate(cap.frames[i], float(pf["black_level"][i]), float(pf["white_level"][i]),
                     float(pf["exposure_s"][i]), cap.attrs.get("bayer") or None, dark, centre)


def _extinction(session: Any) -> float:
    cal = session.calibration("polarizer")
    return float(np.clip(cal.get("extinction", 0.0), 0.0, 0.5)) if cal else 0.0


def white_diffuse(session: Any, *, centre: bool = False) -> np.ndarray | None:
    """Diffuse rate image (RGB) of the latest white reference, or None if none was archived (``centre``:
    as :func:`pair_images`)."""
    found = _white(session, centre)
    return None if found is None else found[0]


def _white(session: Any, centre: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`white_diffuse` and where all its frames were valid (H, W), or None."""
    caps = session.captures(kind="white")
    if not caps:
        return None
    cap = caps[-1]
    analyzer = list(cap.attrs.get("analyzer", []))
    pf = cap.per_frame
    exp = float(pf["exposure_s"][0])
    darks = [c for c in session.captures(kind="dark") if np.allclose(c.per_frame["exposure_s"], exp)
             and np.allclose(c.per_frame["gain"], pf["gain"][0])]
    dark = np.mean(darks[-1].frames.astype(np.float64), axis=0) if darks else None
    pars = [i for i, a in enumerate(analyzer) if a == "parallel"]
    crs = [i for i, a in enumerate(analyzer) if a == "crossed"]
    if not pars or not crs:
        raise ArchiveError(f"white capture {cap.name} lacks parallel and crossed frames", path=str(session.path))
    rates = {i: _frame_rate(cap, i, dark, centre) for i in pars + crs}
    pp = np.mean([rates[i][0] for i in pars], axis=0)
    ps = np.mean([rates[i][0] for i in crs], axis=0)
    ok = np.logical_and.reduce([rates[i][1] for i in pars + crs])
    d, _ = split_pair(pp, ps, extinction=_extinction(session))
    return d, ok


def pair_images(session: Any, capture: str | Any | list[Any], *, white: np.ndarray | None | bool = True,
                centre: bool = False) -> PairImages:
    """Diffuse and specular images from an archived polarization pair (capture kind "pair").

    ``capture`` may be a list of repeats (same sample and exposure): their PP and PS rates are averaged before
    the split. ``white=True`` normalizes by the session's latest white reference (if there is one; pixels
    where it saturated are marked invalid), ``False`` leaves rates, an array uses that white diffuse image
    (made with the same ``centre``).

    ``centre=True`` moves each Bayer superpixel's R and B to the tile centre
    (:func:`labrig.analysis.bayer.centre_binned`): right for analysis that compares channels pixel by
    pixel (densities, pigment separation), where the half-pixel offsets otherwise turn gradients into
    colour. The resampling correlates the noise of neighbouring R (B) pixels, which estimators that assume
    white pixel noise (the Wiener deconvolution's and the phantom validation's noise levels) misread, so
    it is off by default.
    """
    given = capture if isinstance(capture, list) else [capture]
    caps: list[Any] = [_capture(session, c) if isinstance(c, str) else c for c in given]
    if not caps:
        raise ArchiveError("no polarization pair given", path=str(session.path))
    pps, pss, valid = [], [], None
    for cap in caps:
        if cap.kind != "pair":
            raise ArchiveError(f"capture {cap.name} is a {cap.kind!r} capture, not a polarization pair",
                               path=str(session.path))
        dark = _mean_dark(session, cap.attrs.get("dark"))
        (pp, v0), (ps, v1) = _frame_rate(cap, 0, dark, centre), _frame_rate(cap, 1, dark, centre)
        pps.append(pp)
        pss.append(ps)
        valid = v0 & v1 if valid is None else valid & v0 & v1
    assert valid is not None
    eps = _extinction(session)
    d, s = split_pair(np.mean(pps, axis=0), np.mean(pss, axis=0), extinction=eps)
    w_ok: np.ndarray | bool = True
    if white is True:
        found = _white(session, centre)
        w, w_ok = (None, True) if found is None else found
    else:
        w = None if white is False else white
    normalized = False
    if w is not None:
        w = np.asarray(w, dtype=np.float64)
        ok = np.all(w > 0, axis=-1) & w_ok  # a saturated white pixel normalizes nothing
        safe = np.where(w > 0, w, 1.0)
        d, s = d / safe, s / safe
        valid = valid & ok
        normalized = True
    cap = caps[0]
    bayer = cap.attrs.get("bayer") or None
    pixel = float(cap.attrs.get("pixel_mm", np.nan)) * (2.0 if bayer else 1.0)
    return PairImages(diffuse=d, specular=s, valid=valid, pixel_mm=pixel, capture=",".join(c.name for c in caps),
                      sample=cap.sample, white_normalized=normalized, extinction=eps,
                      noise_filters=centring_filters(bayer) if bayer and centre else None)
