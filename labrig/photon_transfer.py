"""A camera's noise calibration from a session's own frames: the photon transfer method of EMVA 1288.

A session from ``labrig run`` holds frames taken twice with every setting the same: the white reference's
repeats at each analyzer angle, a pair's repeats (captures of their own, of one step and sample), and dark
captures of two or more frames. A subject that moves between a pair's repeats adds its motion to the
difference (the 6-sigma clip below takes only the worst of it): a white reference is the safer source. Two such frames A, B
give per pixel the temporal variance without the fixed pattern, ``var y = ((A - B) - (mu_A - mu_B))^2 / 2``
(EMVA 1288 Release 4.0, sec. 6.3, eq. 62), and their mean ``mu_y = (A + B) / 2``. The sensor model (sec. 2.2,
eq. 9) is linear in the mean above the dark:

    var y - var y.dark = (mu_y - mu_y.dark) / K_e        K_e: electrons per count at the gain used

so the slope of variance against mean (the photon transfer curve, sec. 6.3) is 1 / K_e, and the dark variance
gives the read noise, ``sigma_r = K_e sqrt(var y.dark - 1/12)`` (sec. 6.4, eq. 67; 1/12 counts^2 is the
quantization's). EMVA 1288 steps the exposure over a uniform field; a session has a few exposures of a field that
is not uniform (vignetting, the white's illumination, the colour channels' quantum efficiencies), so each pair's
pixels are binned by level, per colour-filter site, and each bin is a point of the curve. The sum and the
difference of two frames of equal variance are uncorrelated, so binning by the mean does not bias the variance
of the difference. The line is fitted by least squares weighted by each point's sampling variance, 2 var^2 / n
for n pixels, with var the line's own value, reweighted three times: weighted by the measured variance instead,
a point read low weighs more and the slope comes out low by about 4 / n (1 % with bins of 400 pixels; for
chi-square X of k degrees of freedom E[1/X] / E[1/X^2] = k - 4). Pixels above 70 % of the range above black are
left out (sec. 6.3 fits up to 70 % of saturation), and pixels whose difference is a 6-sigma outlier of its level
bin (a defect or a hot pixel).

A session without a dark capture of two frames at a gain (a white reference and PSF brackets: one dark frame per
exposure) pairs its two shortest dark frames of that gain instead. Their difference cancels the offset's fixed
pattern but not the dark signal's change between the two exposures (dark current and its non-uniformity, times
the exposures' difference), which the shortest keep small: 0.015 e- mean on the simulated sensor at 1 and 4 ms,
against 6.25 e-^2 of read noise variance. Without any, the dark variance is the fit's intercept.

:func:`photon_transfer` does it; ``labrig calibrate-camera SESSION.h5`` prints it, compares it with the
calibration the session recorded, and with ``--record`` stores it as the session's "camera" calibration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.errors import ArchiveError

#: capture kinds whose repeated frames are lit by the rig's lamp (no laser spot: its frames are a bracket)
BRIGHT_KINDS = ("white", "pair", "pressed_pair")
#: EMVA 1288 sec. 6.3: the photon transfer fit takes the range up to 70 % of saturation
MAX_FRACTION = 0.70
LEVEL_BINS = 12  # level bins per colour-filter site and frame pair
MIN_BIN_PIXELS = 200
QUANTIZATION_VAR = 1.0 / 12.0  # counts^2 (EMVA 1288 sec. 2.2, sigma_q^2)
FIT_ITERATIONS = 3  # reweightings of the photon transfer line by its own variance (module notes)


@dataclass(frozen=True)
class PairStat:
    """Two frames with the same settings: where they came from and what they give."""

    capture: str
    frames: tuple[int, int]
    exposure_s: float
    gain: float
    dark: bool
    mean: np.ndarray  # per point: the mean above black (counts); one point for a dark pair
    var: np.ndarray  # per point: the temporal variance (counts^2)
    n: np.ndarray  # per point: pixels


@dataclass(frozen=True)
class PhotonTransfer:
    """The result: electrons per count at unit gain, the read noise, their standard errors, and the points."""

    e_per_count: float  # at unit gain (K(g) = K(1) / g)
    e_per_count_se: float
    read_noise_e: float
    read_noise_se: float
    gain: float  # the analogue gain of the frames used
    dark_var: float  # counts^2, the dark pairs' temporal variance
    pairs: list[PairStat] = field(default_factory=list)
    level_range: tuple[float, float] = (0.0, 0.0)  # counts above the dark, of the points fitted
    linearity: float = 0.0  # the largest |residual| / variance of a point, of the fit
    notes: tuple[str, ...] = ()

    def describe(self) -> list[str]:
        bright = [p for p in self.pairs if not p.dark]
        dark = [p for p in self.pairs if p.dark]
        n_pts = sum(len(p.mean) for p in bright)
        lines = [f"photon transfer (EMVA 1288 sec. 6.3) from {len(bright)} lit frame pair(s) "
                 f"({', '.join(sorted({p.capture for p in bright}))}) in {n_pts} level bins, "
                 f"{self.level_range[0]:.0f}-{self.level_range[1]:.0f} counts above the dark, and {len(dark)} "
                 f"dark pair(s) ({', '.join(sorted({p.capture for p in dark}))}), at gain {self.gain:g}",
                 f"conversion gain: {self.e_per_count:.4g} +- {self.e_per_count_se:.2g} e-/count at unit gain",
                 f"read noise: {self.read_noise_e:.4g} +- {self.read_noise_se:.2g} e- r.m.s. (dark temporal "
                 f"variance {self.dark_var:.4g} counts^2, less 1/12 of quantization)",
                 f"linearity: the largest point off the line by {100 * self.linearity:.2g} % of its variance"]
        return lines + [f"note: {n}" for n in self.notes]

    def calibration(self) -> dict[str, Any]:
        """The session's "camera" calibration, as a rig file's noise table would record it."""
        return {"e_per_count": self.e_per_count, "read_noise_e": self.read_noise_e, "source": "photon transfer",
                "e_per_count_se": self.e_per_count_se, "read_noise_se": self.read_noise_se,
                "stated_in": "labrig calibrate-camera (EMVA 1288 sec. 6.3, the session's repeated frames)"}


def _key(cap: Any, i: int) -> tuple:
    pf = cap.per_frame
    pol = pf["polarizer_deg"][i] if "polarizer_deg" in pf else 0.0
    return (round(float(pf["exposure_s"][i]), 9), round(float(pf["gain"][i]), 6), float(pf["black_level"][i]),
            round(float(pol), 3))


def _groups(caps: list[Any]) -> list[tuple[Any, int, Any, int]]:
    """Pairs of frames (capture, index, capture, index) with the same exposure, gain, black level and analyzer
    angle, consecutive in ``caps`` (one capture's frames, or a step's repeated captures of one sample)."""
    by: dict[tuple, list[tuple[Any, int]]] = {}
    for c in caps:
        for i in range(c.n_frames):
            by.setdefault(_key(c, i), []).append((c, i))
    out = []
    for refs in by.values():
        out += [(*refs[j], *refs[j + 1]) for j in range(0, len(refs) - 1, 2)]
    return out


def _site_planes(frame: np.ndarray) -> list[np.ndarray]:
    """The four colour-filter sites of a 2x2 mosaic (each one colour, whatever the pattern)."""
    return [frame[r::2, c::2] for r in (0, 1) for c in (0, 1)]


def _robust(d: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """``keep`` without the differences more than 6 sigma from their mean (defects, hot pixels)."""
    sel = d[keep]
    if sel.size < 2:
        return keep
    s = np.sqrt(max(float(np.var(sel)), QUANTIZATION_VAR))
    return keep & (np.abs(d - float(np.mean(sel))) <= 6.0 * s)


def _pair_stat(ca: Any, i: int, cb: Any, j: int, dark: bool, dark_mean: np.ndarray | None) -> PairStat | None:
    pf = ca.per_frame
    black, white = float(pf["black_level"][i]), float(pf["white_level"][i])
    top = black + MAX_FRACTION * (white - black)
    fa, fb = ca.frames[i].astype(np.float64), cb.frames[j].astype(np.float64)
    means, vars_, ns = [], [], []
    for s, (a, b) in enumerate(zip(_site_planes(fa), _site_planes(fb), strict=True)):
        d = a - b
        m = 0.5 * (a + b)
        off = black if dark_mean is None else float(dark_mean[s])
        if dark:
            keep = _robust(d, np.ones(d.shape, bool))
            n = int(keep.sum())
            if n < MIN_BIN_PIXELS:
                continue
            dd = d[keep]
            means.append(float(np.mean(m[keep])) - black)
            vars_.append(0.5 * float(np.var(dd, ddof=1)))  # EMVA 1288 eq. 62 (unbiased: over n - 1)
            ns.append(n)
            continue
        # lit: the 6-sigma clip within each level bin, against that bin's own spread (the variance grows with the
        # level: one clip over the whole frame, mostly dark, cut the bright bins' noise, K read 16 % high)
        keep = np.maximum(a, b) < top
        mk, dk = m[keep], d[keep]
        if mk.size < MIN_BIN_PIXELS * 2:
            continue
        edges = np.quantile(mk, np.linspace(0.0, 1.0, LEVEL_BINS + 1))
        which = np.clip(np.searchsorted(edges, mk, side="right") - 1, 0, LEVEL_BINS - 1)
        for k in range(LEVEL_BINS):
            sel = which == k
            sel[sel] = _robust(dk[sel], np.ones(int(sel.sum()), bool))
            n = int(sel.sum())
            if n < MIN_BIN_PIXELS:
                continue
            db = dk[sel]
            means.append(float(np.mean(mk[sel])) - off)
            vars_.append(0.5 * float(np.var(db, ddof=1)))
            ns.append(n)
    if not means:
        return None
    name = ca.name if ca.name == cb.name else f"{ca.name}+{cb.name}"
    return PairStat(name, (i, j), float(pf["exposure_s"][i]), float(pf["gain"][i]), dark,
                    np.asarray(means), np.asarray(vars_), np.asarray(ns))


def _cross_darks(caps: list[Any], paired_gains: set[float]) -> list[PairStat]:
    """Where a gain has no dark capture of two frames: one pair of its two shortest single dark frames (two
    captures, same gain and black level, different exposures; module notes). Their difference holds the dark
    signal's change between the two exposures, dark current times the exposures' difference, as if it were
    temporal noise: the shortest are taken, where it is least (5 e-/s over 3 ms on the simulated sensor)."""
    by: dict[tuple[float, float], list[tuple[float, Any, int]]] = {}
    for c in caps:
        if c.kind != "dark":
            continue
        pf = c.per_frame
        for i in range(c.n_frames):
            g = round(float(pf["gain"][i]), 6)
            if g not in paired_gains:
                by.setdefault((g, float(pf["black_level"][i])), []).append((float(pf["exposure_s"][i]), c, i))
    out = []
    for frames in by.values():
        if len(frames) < 2:
            continue
        (_ta, a, i), (_tb, b, j) = sorted(frames, key=lambda f: (f[0], f[1].name, f[2]))[:2]
        st = _pair_stat(a, i, b, j, True, None)
        if st is not None:
            out.append(st)
    return out


def photon_transfer(session: Any) -> PhotonTransfer:
    """EMVA 1288 photon transfer from the session's repeated frames (module notes). Raises ArchiveError naming
    what is missing: two lit frames with the same settings, or a dark pair."""
    path = str(getattr(session, "path", ""))
    caps = session.captures()
    darks: list[PairStat] = []
    dark_mean_by: dict[tuple[float, float], np.ndarray] = {}  # (exposure, gain) -> per-site mean of a dark
    for c in caps:
        if c.kind != "dark":
            continue
        pf = c.per_frame
        fr = c.frames
        key = (round(float(pf["exposure_s"][0]), 9), round(float(pf["gain"][0]), 6))
        dark_mean_by.setdefault(key, np.array([float(np.mean(p)) for p in _site_planes(
            np.mean(fr.astype(np.float64), axis=0))]))
        for a, i, b, j in _groups([c]):
            st = _pair_stat(a, i, b, j, True, None)
            if st is not None:
                darks.append(st)
    darks += _cross_darks(caps, {round(p.gain, 6) for p in darks})
    bright: list[PairStat] = []
    # a step's lit captures of one sample: its repeats are captures of their own (a pair's repeats = 2)
    steps: dict[tuple, list[Any]] = {}
    for c in caps:
        if c.kind in BRIGHT_KINDS:
            steps.setdefault((c.kind, c.sample, c.step), []).append(c)
    for group in steps.values():
        for a, i, b, j in _groups(group):
            pf = a.per_frame
            key = (round(float(pf["exposure_s"][i]), 9), round(float(pf["gain"][i]), 6))
            dm = dark_mean_by.get(key)
            if dm is None:  # the nearest dark of the same gain: the offset is the black level plus a little dark
                same = [k for k in dark_mean_by if k[1] == key[1]]
                dm = dark_mean_by[min(same, key=lambda k: abs(k[0] - key[0]))] if same else None
            st = _pair_stat(a, i, b, j, False, dm)
            if st is not None:
                bright.append(st)
    if not bright:
        raise ArchiveError("no two lit frames with the same exposure, gain and analyzer angle (a white reference "
                           "or a pair taken with repeats >= 2) to measure the photon transfer from; run a protocol "
                           "with a white step, or a pair with repeats = 2", path=path)
    gains = sorted({p.gain for p in bright})
    gain = gains[0] if len(gains) == 1 else max(gains, key=lambda g: sum(len(p.mean) for p in bright
                                                                       if p.gain == g))
    notes = []
    if len(gains) > 1:
        notes.append(f"frames at gains {gains}: only gain {gain:g}'s are used")
    bright = [p for p in bright if p.gain == gain]
    darks_g = [p for p in darks if p.gain == gain]
    notes += [f"no dark capture of two frames: the dark pair is {p.capture}'s shortest frames, of two exposures "
              "(the dark current's change between them is read as noise)" for p in darks_g if "+" in p.capture]
    mu = np.concatenate([p.mean for p in bright])
    v = np.concatenate([p.var for p in bright])
    n = np.concatenate([p.n for p in bright]).astype(np.float64)
    if darks_g:
        wd = np.concatenate([p.n for p in darks_g]).astype(np.float64)
        v0 = float(np.sum(wd * np.concatenate([p.var for p in darks_g])) / np.sum(wd))
        v0_se = v0 * np.sqrt(2.0 / np.sum(wd))  # a variance of N normal values: sd = var sqrt(2 / N)
        # var_i - v0 = s mu_i, weighted by var(v_i) = 2 var_i^2 / n_i, var_i the line's (module notes)
        s = float(np.sum(mu * (v - v0)) / np.sum(mu**2))
        for _ in range(FIT_ITERATIONS):
            w = n / (2.0 * np.maximum(v0 + s * mu, QUANTIZATION_VAR) ** 2)
            s = float(np.sum(w * mu * (v - v0)) / np.sum(w * mu**2))
        resid = v - v0 - s * mu
        dof = max(len(mu) - 1, 1)
        s_se = float(np.sqrt(max(float(np.sum(w * resid**2)) / dof, 1.0) / np.sum(w * mu**2)))
        # v0's own error moves the slope as -v0_se * sum(w mu) / sum(w mu^2)
        s_se = float(np.hypot(s_se, v0_se * np.sum(w * mu) / np.sum(w * mu**2)))
        fit = v0 + s * mu
    else:
        notes.append("no dark pair (a dark capture of >= 2 frames): the dark variance is the fit's intercept, "
                     "known only as well as the lit levels spread")
        a = np.stack([np.ones_like(mu), mu], -1)
        v0, s = np.linalg.lstsq(a, v, rcond=None)[0].tolist()
        for _ in range(FIT_ITERATIONS):
            w = n / (2.0 * np.maximum(v0 + s * mu, QUANTIZATION_VAR) ** 2)
            cov = np.linalg.inv(a.T @ (w[:, None] * a))
            v0, s = (cov @ (a.T @ (w * v))).tolist()
        resid = v - v0 - s * mu
        scale = max(float(np.sum(w * resid**2)) / max(len(mu) - 2, 1), 1.0)
        v0_se, s_se = float(np.sqrt(cov[0, 0] * scale)), float(np.sqrt(cov[1, 1] * scale))
        fit = v0 + s * mu
    if not (s > 0 and np.isfinite(s)):
        raise ArchiveError(f"the variance does not grow with the level (slope {s:.3g} counts^2 per count over "
                           f"{mu.min():.0f}-{mu.max():.0f} counts): no photon transfer to read; is the lamp steady "
                           "between repeats?", path=path)
    k_g = 1.0 / s  # electrons per count at this gain
    k1 = k_g * gain  # K(g) = K(1) / g
    k1_se = k1 * s_se / s
    rv = v0 - QUANTIZATION_VAR
    if rv <= 0:
        notes.append(f"the dark variance {v0:.3g} counts^2 is below the quantization's 1/12: read noise 0")
    read = k_g * float(np.sqrt(max(rv, 0.0)))  # EMVA 1288 eq. 67
    # sigma_r = K sqrt(v0 - 1/12): relative error of K plus half the relative error of (v0 - 1/12)
    read_se = read * float(np.hypot(k1_se / k1, 0.5 * v0_se / rv)) if rv > 0 else float(k_g * np.sqrt(v0_se))
    return PhotonTransfer(e_per_count=float(k1), e_per_count_se=float(k1_se), read_noise_e=read,
                          read_noise_se=read_se, gain=float(gain), dark_var=float(v0), pairs=bright + darks_g,
                          level_range=(float(mu.min()), float(mu.max())),
                          linearity=float(np.max(np.abs(v - fit) / v)), notes=tuple(notes))
