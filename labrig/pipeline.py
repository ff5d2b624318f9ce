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
    #: the diffuse's noise variance per pixel and channel (its units squared) from the session's "camera"
    #: calibration (``pair_images(variance=True)``; None without a calibration or with ``centre``)
    diffuse_var: np.ndarray | None = None
    #: the calibration the variance came from, in words
    noise_source: str | None = None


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


def _white_dark(session: Any, cap: Any) -> Any:
    """The dark capture a white reference is corrected with: the latest of its exposure and gain, or None."""
    pf = cap.per_frame
    exp = float(pf["exposure_s"][0])
    darks = [c for c in session.captures(kind="dark") if np.allclose(c.per_frame["exposure_s"], exp)
             and np.allclose(c.per_frame["gain"], pf["gain"][0])]
    return darks[-1] if darks else None


def _white(session: Any, centre: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`white_diffuse` and where all its frames were valid (H, W), or None."""
    caps = session.captures(kind="white")
    if not caps:
        return None
    cap = caps[-1]
    analyzer = list(cap.attrs.get("analyzer", []))
    dk = _white_dark(session, cap)
    dark = np.mean(dk.frames.astype(np.float64), axis=0) if dk is not None else None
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
                centre: bool = False, variance: bool = False) -> PairImages:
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

    ``variance=True``: with the session's "camera" calibration (``e_per_count``, ``read_noise_e``) and without
    ``centre``, the diffuse's noise variance per pixel (``_diffuse_var``) in ``diffuse_var``.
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
    var_d: np.ndarray | None = None
    var_w: np.ndarray | float = 0.0
    source = None
    if variance and not centre:
        cam = camera_noise(session)
        if cam is not None:
            var_d, source = _diffuse_var(session, caps, eps, cam), cam[2]
            if white is True and w is not None:
                found_w = _white_var(session, eps, cam)
                var_w = 0.0 if found_w is None else found_w
    if w is not None:
        w = np.asarray(w, dtype=np.float64)
        ok = np.all(w > 0, axis=-1) & w_ok  # a saturated white pixel normalizes nothing
        safe = np.where(w > 0, w, 1.0)
        if var_d is not None:
            # y = D / W, D and W independent: var y = (var D + y^2 var W) / W^2 (first order, the delta method)
            var_d = (var_d + (d / safe) ** 2 * var_w) / safe**2
        d, s = d / safe, s / safe
        valid = valid & ok
        normalized = True
    cap = caps[0]
    bayer = cap.attrs.get("bayer") or None
    pixel = float(cap.attrs.get("pixel_mm", np.nan)) * (2.0 if bayer else 1.0)
    return PairImages(diffuse=d, specular=s, valid=valid, pixel_mm=pixel, capture=",".join(c.name for c in caps),
                      sample=cap.sample, white_normalized=normalized, extinction=eps,
                      noise_filters=centring_filters(bayer) if bayer and centre else None,
                      diffuse_var=var_d, noise_source=source)


# ------------------------------------------------------------------------------------------------------------
# The diffuse's noise from the camera's calibration (issue 16, item 4)
# ------------------------------------------------------------------------------------------------------------
#
# A raw count y above black holds var(y) = (y - black) / K + (sigma_r / K)^2 + 1/12 counts^2: Poisson-Gaussian
# shot and read noise and the ADC's rounding (EMVA 1288 Release 4.0, section 2.2; labrig.sim.sensor), K =
# e_per_count / gain electrons per count, sigma_r the read noise in electrons; the pixel's own count stands for its
# mean (unbiased: the variance is linear in it). A pair is one exposure per analyzer (no bracket), so
# diffuse = 2 (PS - eps PP) / (1 - eps) (analysis.polarization eq. 2) of rates (y - dark) / t, averaged over the
# repeats, binned 2x2 (R, the greens' mean, B): each frame enters with its coefficient, a dark frame's mean (shared
# by the frames it corrects) with the sum of theirs and its own variance over its frame count. The white
# reference's diffuse is made the same way, and pair_images divides by it (delta method above). The white's and
# the pair's darks, where they are one capture, correlate the two; that term is left out (a dark averages >= 2
# frames of read noise only: under 1 % of a lit pixel's variance on the simulated rig).


def camera_noise(session: Any) -> tuple[float, float, str] | None:
    """(electrons per count at unit gain, read noise in electrons, in words) from the session's "camera"
    calibration, or None where it has none."""
    cal = session.calibration("camera") or {}
    g, r = cal.get("gain_e_per_count", cal.get("e_per_count")), cal.get("read_noise_e")
    if g is None or r is None:
        return None
    g, r = float(g), float(r)
    if not (np.isfinite(g) and g > 0 and np.isfinite(r) and r >= 0):
        raise ArchiveError(f"the session's camera calibration has e_per_count {g!r} and read_noise_e {r!r}; both "
                           "must be finite, e_per_count > 0", path=str(session.path))
    src = cal.get("source")  # where the rig file's values came from (labrig.rig.NOISE_SOURCES), if recorded
    src_words = f"; source: {src}" if src else ""
    return g, r, f"the session's camera calibration ({g:g} e-/count at unit gain, read noise {r:g} e-{src_words})"


def _count_var(frame: np.ndarray, black: float, gain: float, cam: tuple[float, float, str]) -> np.ndarray:
    """A raw frame's variance in counts^2 per pixel: (y - black) / K + (sigma_r / K)^2 + 1/12 (notes above)."""
    k = cam[0] / gain
    return np.maximum(frame.astype(np.float64) - black, 0.0) / k + (cam[1] / k) ** 2 + 1.0 / 12.0


def _dark_var(session: Any, name: Any, cam: tuple[float, float, str]) -> tuple[Any, np.ndarray] | None:
    """(the dark capture (``name``: its name or the capture), the variance of its frames' mean) or None."""
    if not name:
        return None
    dk = _capture(session, name) if isinstance(name, str) else name
    pf = dk.per_frame
    fr = dk.frames
    v = _count_var(np.mean(fr.astype(np.float64), axis=0), float(pf["black_level"][0]), float(pf["gain"][0]), cam)
    return dk, v / fr.shape[0]


def _combine(terms: list[tuple[Any, int, float]], dark: tuple[Any, np.ndarray] | None,
             cam: tuple[float, float, str]) -> np.ndarray:
    """The variance of sum_i c_i (y_i - dark) on the sensor grid, for frames (capture, index, c_i)."""
    out = None
    for cap, i, c in terms:
        pf = cap.per_frame
        v = c**2 * _count_var(cap.frames[i], float(pf["black_level"][i]), float(pf["gain"][i]), cam)
        out = v if out is None else out + v
    assert out is not None
    if dark is not None:
        out = out + sum(c for _, _, c in terms) ** 2 * dark[1]
    return out


def _binned_var(v: np.ndarray, bayer: str | None) -> np.ndarray:
    """The variance of :func:`labrig.analysis.bayer.bin2x2`'s output: R's, the two greens' mean's, B's."""
    if not bayer:
        return v if v.ndim == 3 else np.repeat(v[..., None], 3, axis=-1)
    from labrig.analysis.bayer import split

    p = split(v, bayer)
    return np.stack([p.r, (p.g1 + p.g2) / 4.0, p.b], axis=-1)


def _diffuse_var(session: Any, caps: list[Any], eps: float, cam: tuple[float, float, str]) -> np.ndarray | None:
    """The variance of pair_images' diffuse before the white's division (rates^2), the notes above."""
    n = len(caps)
    by_dark: dict[str, list[tuple[Any, int, float]]] = {}
    for cap in caps:
        pf = cap.per_frame
        # diffuse = 2 (PS - eps PP) / (1 - eps), PP frame 0, PS frame 1, each (y - dark) / t, the repeats' mean
        by_dark.setdefault(str(cap.attrs.get("dark") or ""), []).extend([
            (cap, 1, 2.0 / ((1.0 - eps) * n * float(pf["exposure_s"][1]))),
            (cap, 0, -2.0 * eps / ((1.0 - eps) * n * float(pf["exposure_s"][0])))])
    total = sum(_combine(t, _dark_var(session, d or None, cam), cam) for d, t in by_dark.items())
    return _binned_var(np.asarray(total), caps[0].attrs.get("bayer") or None)


def _white_var(session: Any, eps: float, cam: tuple[float, float, str]) -> np.ndarray | None:
    """The variance of the white reference's diffuse (:func:`white_diffuse`, not centred), or None."""
    caps = session.captures(kind="white")
    if not caps:
        return None
    cap = caps[-1]
    analyzer = list(cap.attrs.get("analyzer", []))
    pars = [i for i, a in enumerate(analyzer) if a == "parallel"]
    crs = [i for i, a in enumerate(analyzer) if a == "crossed"]
    t = cap.per_frame["exposure_s"]
    terms = [(cap, i, 2.0 / ((1.0 - eps) * len(crs) * float(t[i]))) for i in crs]
    terms += [(cap, i, -2.0 * eps / ((1.0 - eps) * len(pars) * float(t[i]))) for i in pars]
    dk = _white_dark(session, cap)
    return _binned_var(_combine(terms, None if dk is None else _dark_var(session, dk, cam), cam),
                       cap.attrs.get("bayer") or None)
