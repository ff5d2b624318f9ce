"""The capture steps, each declared once (see :mod:`labrig.protocols._step`): fields, checks, cost, run.

Each step says what it will cost before it runs (``estimate``: frames and seconds), for dry runs and the
ETA. Steps skip what the scene does not need: darks and white references are reused while they match
exposure, gain and age; metering frames are not archived; the PSF bracket stops once its range is covered.
The shared mechanics (metering, dark reuse, the bracket's noise radius) are module functions, so that a
benchmark can switch reuse and the early stop off by replacing them here. The declarations stay in this one
module (~630 lines): every step type a protocol can name is read in one place, with the mechanics they share.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from labrig.analysis.bayer import split
from labrig.drivers import Frame
from labrig.errors import InputError
from labrig.protocols._context import Context, Shot
from labrig.protocols._step import STEP_TYPES, Invalid, Step, register

if TYPE_CHECKING:
    from labrig.protocols._limits import DeviceLimits
    from labrig.rig import RigConfig

__all__ = ["STEP_TYPES", "ChangeSample", "Dark", "Pair", "PolarizerCalibration", "PressedPair", "Psf", "White",
           "channel_plane", "get_dark", "meter"]

MOVE_S = 1.5  # typical analyzer move (ELL14, 90 degrees), for estimates
FRAME_OVERHEAD_S = 0.05  # readout and transfer per frame, for estimates
SNR_FLOOR = 5.0  # per-pixel signal-to-noise that counts as "above the noise floor" for the PSF bracket
# Bounds beyond which a value is a typing mistake (and the estimate's arithmetic would overflow):
MAX_SWEEP_ANGLES = 3600  # angles of one polarizer sweep (0.1 degree steps over a full turn)
MAX_BRACKET_FRAMES = 64  # frames of one PSF bracket
MAX_BRACKET_FACTOR = 100.0  # exposure ratio between a bracket's frames


# -- helpers -----------------------------------------------------------------------------------------
def channel_plane(mosaic: np.ndarray, bayer: str | None, channel: str) -> np.ndarray:
    """One colour's samples of a raw frame (half resolution, greens averaged); RGB frames: that plane."""
    if bayer is None:
        return np.asarray(mosaic[..., "RGB".index(channel)], dtype=np.float64)
    planes = split(np.asarray(mosaic), bayer)
    if channel == "G":
        return 0.5 * (planes.g1.astype(np.float64) + planes.g2)
    return np.asarray(planes.r if channel == "R" else planes.b, dtype=np.float64)


def _signal(frame: Frame, dark: Frame | None = None) -> np.ndarray:
    data = frame.data.astype(np.float64)
    return data - (dark.data.astype(np.float64) if dark is not None else float(frame.black_level))


def _saturated_fraction(frame: Frame, roi: tuple[slice, slice] | None = None) -> float:
    d = frame.data if roi is None else frame.data[roi]
    return float(np.mean(d >= frame.white_level))


def _roi(frame: Frame, roi: list[int] | None) -> tuple[slice, slice]:
    h, w = frame.data.shape[:2]
    if roi:
        x0, y0, x1, y1 = roi
        if x1 > w or y1 > h:
            raise InputError(f"roi {roi} lies outside the {w}x{h} frame; fix the step's roi", name="roi")
        return slice(y0, y1), slice(x0, x1)
    return slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4)


def meter(ctx: Context, exposure_s: float, gain: float, target: float, roi: list[int] | None,
          grab: Callable[[float], Frame] | None = None) -> float:
    """Choose an exposure putting the ROI's 99.9th percentile at ``target`` of the range, unsaturated.

    Metering frames are not archived. Converges in a few frames because the sensor is linear.
    """
    cam = ctx.camera
    lo, hi = cam.exposure_range
    t = float(np.clip(exposure_s, lo, hi))
    grab = grab or (lambda e: ctx.grab(e, gain)[0])
    for _ in range(8):
        f = grab(t)
        ctx.stats.frames_metering += 1
        r = _roi(f, roi)
        span = f.white_level - f.black_level
        if _saturated_fraction(f, r) > 1e-4:
            t = max(lo, t / 4)
            continue
        p = float(np.percentile(_signal(f)[r], 99.9))
        if p <= 0.01 * span:
            t = min(hi, t * 8)
            continue
        new = float(np.clip(t * target * span / p, lo, hi))
        if abs(new / t - 1) < 0.15:
            return new
        t = new
    return t


def get_dark(ctx: Context, exposure_s: float, gain: float, n: int, max_age_s: float, *, mode: str) -> str:
    """A dark capture matching exposure and gain, reused while younger than ``max_age_s``; else taken now.

    Both are decisions of the step (:meth:`Context.once`): a resume reuses or names the dark the
    interrupted run chose, whatever the library holds and however old it has grown since."""
    return ctx.once(f"dark {exposure_s!r} {gain!r} {n}", lambda: _get_dark(ctx, exposure_s, gain, n, max_age_s,
                                                                            mode=mode))


def _get_dark(ctx: Context, exposure_s: float, gain: float, n: int, max_age_s: float, *, mode: str) -> str:
    reused = ctx.once("reuse", lambda: _find_dark(ctx, exposure_s, gain, max_age_s))
    if reused is not None:
        ctx.stats.darks_reused += 1
        return reused

    def shoot() -> Shot:
        ctx.rig.lasers_off()
        if mode == "lens_cap":
            ctx.operator.lens_cap(True)
        try:
            frames = ctx.grab(exposure_s, gain, n)
        finally:
            if mode == "lens_cap":
                ctx.operator.lens_cap(False)
        ctx.stats.darks_taken += 1
        return Shot("dark", frames, ctx.polarization_meta(n, ctx.analyzer_deg), {"mode": mode})

    return ctx.take("take", shoot)


def _find_dark(ctx: Context, exposure_s: float, gain: float, max_age_s: float) -> str | None:
    now = ctx.now()
    for cap in reversed(ctx.session.captures(kind="dark")):
        pf = cap.per_frame
        if (np.allclose(pf["exposure_s"], exposure_s, rtol=1e-6) and np.allclose(pf["gain"], gain, rtol=1e-6)
                and now - float(np.max(pf["timestamp"])) <= max_age_s):
            return str(cap.name)
    return None


def _dark_frame(ctx: Context, name: str) -> Frame:
    cap = next(c for c in ctx.session.captures(kind="dark") if c.name == name)
    pf = cap.per_frame
    data = np.mean(cap.frames.astype(np.float64), axis=0)
    return Frame(data=data, exposure_s=float(pf["exposure_s"][0]), gain=float(pf["gain"][0]),
                 black_level=float(pf["black_level"][0]), white_level=float(pf["white_level"][0]),
                 bit_depth=int(cap.attrs.get("bit_depth", 16)), bayer=cap.attrs.get("bayer") or None,
                 timestamp=float(pf["timestamp"][0]))


def _archived_frames(ctx: Context, name: str) -> list[Frame]:
    """The frames of an archived capture, as the camera gave them (the raw counts are stored exactly)."""
    cap = ctx.session.capture(name)
    pf = cap.per_frame
    data = cap.frames
    return [Frame(data=data[i], exposure_s=float(pf["exposure_s"][i]), gain=float(pf["gain"][i]),
                  black_level=float(pf["black_level"][i]), white_level=float(pf["white_level"][i]),
                  bit_depth=int(cap.attrs.get("bit_depth", 16)), bayer=cap.attrs.get("bayer") or None,
                  timestamp=float(pf["timestamp"][i])) for i in range(cap.n_frames)]


def _noise_radius(sig: np.ndarray, sigma_px: float, centre: tuple[float, float]) -> tuple[float, float]:
    """Radius (pixels of the channel plane) out to which the annulus mean stays above the pixel noise floor.

    The floor is SNR_FLOOR standard deviations of a single pixel's noise: beyond
    it a longer exposure would still add signal, so the bracket goes on until this radius stops growing.

    Returns (radius, largest radius the plane holds around the centre).
    """
    h, w = sig.shape
    yy, xx = np.indices(sig.shape)
    r = np.hypot(xx - centre[0], yy - centre[1])
    r_edge = float(min(centre[0], centre[1], w - 1 - centre[0], h - 1 - centre[1]))
    edges = np.geomspace(1.0, max(r_edge, 2.0), 24)
    idx = np.digitize(r.ravel(), edges)
    sums = np.bincount(idx, weights=sig.ravel(), minlength=len(edges) + 1)
    counts = np.bincount(idx, minlength=len(edges) + 1)
    radius = 0.0
    for k in range(1, len(edges)):
        if counts[k] == 0:
            continue
        if sums[k] / counts[k] > SNR_FLOOR * sigma_px:
            radius = float(edges[k])
        else:
            break
    return radius, r_edge


# -- steps -------------------------------------------------------------------------------------------
@register
@dataclass(frozen=True, kw_only=True)
class ChangeSample(Step):
    """Put a sample in view (the operator, or the simulated changer), even if it already shows it."""

    type_name: ClassVar[str] = "change_sample"
    sample: str
    prompt: str = ""

    def estimate(self) -> tuple[int, float]:
        return 0, 10.0

    def run(self, ctx: Context) -> None:
        ctx.current_sample = None  # force the change even if the world already shows it
        ctx.ensure_sample(self.sample, self.prompt)


@register
@dataclass(frozen=True, kw_only=True)
class PolarizerCalibration(Step):
    """Sweep the analyzer, fit Malus's law to the mean signal, store the parallel and crossed angles."""

    type_name: ClassVar[str] = "polarizer_calibration"
    sample: str = "white"
    start_deg: float = 0.0
    stop_deg: float = 180.0
    step_deg: float = 10.0
    exposure_s: float = 0.02
    gain: float = 1.0

    def check(self) -> None:
        self.positive("gain", "exposure_s", "step_deg")
        span = self.stop_deg - self.start_deg
        if span < 90 or span / self.step_deg < 6:
            raise Invalid("the sweep must span at least 90 degrees in at least 6 steps to fit Malus's law",
                          "stop_deg")
        if span > 360:
            raise Invalid(f"the sweep spans {span:g} degrees: at most 360 (one turn of the mount; Malus's law repeats "
                          "every 180)", "stop_deg")
        if span / self.step_deg > MAX_SWEEP_ANGLES:
            raise Invalid(f"step_deg = {self.step_deg:g} makes more than {MAX_SWEEP_ANGLES} angles; use steps of at "
                          f"least {span / MAX_SWEEP_ANGLES:g} degrees", "step_deg")

    def check_devices(self, limits: DeviceLimits) -> None:
        self.within("exposure_s", self.exposure_s, limits.exposure_s, "the camera", " s")
        self.within("gain", self.gain, limits.gain, "the camera")

    def estimate(self) -> tuple[int, float]:
        n = int(np.floor((self.stop_deg - self.start_deg) / self.step_deg)) + 1
        return n, n * (self.exposure_s + FRAME_OVERHEAD_S + 0.3)

    def run(self, ctx: Context) -> None:
        from labrig.analysis.polarization import fit_malus

        ctx.ensure_sample(self.sample)
        ctx.ensure_illumination(True)
        angles = np.arange(self.start_deg, self.stop_deg + 1e-9, self.step_deg)

        def shoot() -> Shot:
            exposure = float(self.exposure_s)
            for _attempt in range(6):
                frames = []
                for a in angles:
                    ctx.set_analyzer(float(a))
                    frames.append(ctx.grab(exposure, self.gain)[0])
                if max(_saturated_fraction(f, _roi(f, None)) for f in frames) <= 1e-4:
                    break
                ctx.stats.frames_metering += len(frames)
                exposure /= 4
            return Shot("polarizer_sweep", frames,
                        ctx.polarization_meta(len(frames), 0.0) | {"polarizer_deg": [float(a) for a in angles]},
                        {"exposure_s": exposure})

        # The fit reads the sweep as archived, so that a resume after the capture fits the same frames.
        frames = _archived_frames(ctx, ctx.take("sweep", shoot))
        means = np.array([np.mean(_signal(f)[_roi(f, None)]) for f in frames])
        npx = frames[0].data[_roi(frames[0], None)].size
        sigma = np.array([np.std(_signal(f)[_roi(f, None)]) for f in frames]) / np.sqrt(npx)
        fit = fit_malus(angles, means, sigma)
        if not (fit.amplitude > 5 * fit.amplitude_sigma) or fit.parallel_sigma_deg > 2.0:
            raise InputError(f"the analyzer sweep over {self.sample!r} shows no polarized light (modulation "
                             f"{fit.amplitude:.3g} +- {fit.amplitude_sigma:.2g} counts): calibrate on a sample with "
                             "a specular reflection (a phantom, skin, or a glossy black plate), not a diffuse white",
                             name="sample")
        ctx.session.set_calibration("polarizer", {
            "parallel_deg": float(fit.parallel_deg) % 180.0, "parallel_sigma_deg": float(fit.parallel_sigma_deg),
            "crossed_deg": float(fit.crossed_deg) % 180.0, "crossed_sigma_deg": float(fit.crossed_sigma_deg),
            # i_min/i_max of this sample's mixed light, not the analyzer's extinction ratio (that needs fully
            # polarized light); the split uses the analyzer's rated ratio from the rig file.
            "modulation_min_over_max": float(fit.extinction),
            "extinction": ctx.analyzer_extinction,
            "step": ctx.step_id,
        })


@register
@dataclass(frozen=True, kw_only=True)
class Dark(Step):
    """Dark captures (lens cap on) at each exposure, reused while they match exposure, gain and age."""

    type_name: ClassVar[str] = "dark"
    exposure_s: tuple[float, ...]
    gain: float = 1.0
    frames: int = 2
    max_age_s: float = 1800.0

    def check(self) -> None:
        self.at_least_one("frames")
        self.positive("gain")
        if not self.exposure_s or not all(isinstance(e, int | float) and e > 0 for e in self.exposure_s):
            raise Invalid("exposure_s must be a list of positive exposure times in seconds", "exposure_s")

    def check_devices(self, limits: DeviceLimits) -> None:
        for t in self.exposure_s:
            self.within("exposure_s", t, limits.exposure_s, "the camera", " s")
        self.within("gain", self.gain, limits.gain, "the camera")

    def estimate(self) -> tuple[int, float]:
        return len(self.exposure_s) * self.frames, sum(self.exposure_s) * self.frames + 2

    def run(self, ctx: Context) -> None:
        for t in self.exposure_s:
            get_dark(ctx, float(t), self.gain, self.frames, self.max_age_s, mode="lens_cap")


@register
@dataclass(frozen=True, kw_only=True)
class White(Step):
    """White reference at the parallel and crossed analyzer, reused while it matches gain and age."""

    type_name: ClassVar[str] = "white"
    sample: str = "white"
    frames: int = 2
    gain: float = 1.0
    max_age_s: float = 3600.0
    target_fraction: float = 0.6

    def check(self) -> None:
        self.at_least_one("frames")
        self.positive("gain")
        _check_target(self.target_fraction)

    def check_devices(self, limits: DeviceLimits) -> None:
        self.within("gain", self.gain, limits.gain, "the camera")

    def estimate(self) -> tuple[int, float]:
        return 2 * self.frames + 1, 4 * 0.05 + 2 * MOVE_S

    def run(self, ctx: Context) -> None:
        if ctx.once("reuse", lambda: self._fresh(ctx)):
            return
        ctx.ensure_sample(self.sample)
        ctx.ensure_illumination(True)
        par, crs = ctx.analyzer_angle("parallel"), ctx.analyzer_angle("crossed")
        ctx.set_analyzer(par)
        t = float(ctx.once("exposure", lambda: meter(ctx, 0.01, self.gain, self.target_fraction, None)))

        def shoot() -> Shot:
            frames, pol = [], []
            for mech in (par, crs):
                ctx.set_analyzer(mech)
                frames += ctx.grab(t, self.gain, self.frames)
                pol += [mech] * self.frames
            return Shot("white", frames, ctx.polarization_meta(len(frames), 0.0) | {"polarizer_deg": pol},
                        {"analyzer": ["parallel"] * self.frames + ["crossed"] * self.frames})

        ctx.take("white", shoot)
        get_dark(ctx, t, self.gain, 1, 1800.0, mode="lens_cap")

    def _fresh(self, ctx: Context) -> bool:
        """A white reference of this gain younger than max_age_s is in the session."""
        now = ctx.now()
        return any(np.allclose(cap.per_frame["gain"], self.gain)
                   and now - float(np.max(cap.per_frame["timestamp"])) <= self.max_age_s
                   for cap in ctx.session.captures(kind="white"))


@register
@dataclass(frozen=True, kw_only=True)
class Pair(Step):
    """PP and PS frames at an exposure that keeps the sample region unsaturated, with repeats."""

    type_name: ClassVar[str] = "pair"
    sample: str
    repeats: int = 1
    gain: float = 1.0
    target_fraction: float = 0.7
    start_exposure_s: float = 0.01
    roi: tuple[int, ...] = ()

    def check(self) -> None:
        self.at_least_one("repeats")
        self.positive("gain", "start_exposure_s")
        _check_target(self.target_fraction)
        roi = self.roi
        if roi and (len(roi) != 4 or not all(isinstance(v, int) and v >= 0 for v in roi) or roi[2] <= roi[0]
                    or roi[3] <= roi[1]):
            raise Invalid("roi must be [x0, y0, x1, y1] in pixels with x1 > x0 and y1 > y0", "roi")

    def check_devices(self, limits: DeviceLimits) -> None:
        self.within("gain", self.gain, limits.gain, "the camera")

    def estimate(self) -> tuple[int, float]:
        return 2 * self.repeats + 2, self.repeats * (2 * MOVE_S + 0.1) + 1

    def run(self, ctx: Context) -> None:
        ctx.ensure_sample(self.sample)
        ctx.ensure_illumination(True)
        par, crs = ctx.analyzer_angle("parallel"), ctx.analyzer_angle("crossed")
        ctx.set_analyzer(par)
        t = float(ctx.once("exposure", lambda: meter(ctx, self.start_exposure_s, self.gain, self.target_fraction,
                                                     list(self.roi) or None)))
        dark_name = get_dark(ctx, t, self.gain, 2, 1800.0, mode="lens_cap")
        ctx.ensure_illumination(True)
        for rep in range(self.repeats):
            def shoot(rep: int = rep) -> Shot:
                frames = []
                for mech in (par, crs):
                    ctx.set_analyzer(mech)
                    frames += ctx.grab(t, self.gain)
                return Shot("pair", frames, ctx.polarization_meta(2, 0.0) | {"polarizer_deg": [par, crs]},
                            {"analyzer": ["parallel", "crossed"], "repeat": rep, "dark": dark_name})

            ctx.take(f"pair {rep}", shoot)


@register
@dataclass(frozen=True, kw_only=True)
class Psf(Step):
    """Per line and spot position: an exposure bracket from an unsaturated centre to the noise floor."""

    type_name: ClassVar[str] = "psf"
    sample: str
    lines: tuple[str, ...]
    power_mw: float = 2.0
    gain: float = 1.0
    start_exposure_s: float = 1e-3
    factor: float = 4.0
    max_exposure_s: float = 2.0
    max_frames: int = 8
    repeats: int = 1
    positions_mm: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    dark_max_age_s: float = 1800.0

    def check(self) -> None:
        self.at_least_one("repeats", "max_frames")
        self.positive("gain", "power_mw", "factor", "start_exposure_s", "max_exposure_s")
        if self.max_frames > MAX_BRACKET_FRAMES:
            raise Invalid(f"max_frames = {self.max_frames} must be at most {MAX_BRACKET_FRAMES} (frames of one "
                          "bracket)", "max_frames")
        if self.factor <= 1.5:
            raise Invalid(f"factor = {self.factor} must exceed 1.5 (the bracket ratio)", "factor")
        if self.factor > MAX_BRACKET_FACTOR:
            raise Invalid(f"factor = {self.factor} must be at most {MAX_BRACKET_FACTOR:g} (the bracket ratio: "
                          f"{MAX_BRACKET_FACTOR:g} is two decades of exposure per frame)", "factor")
        if self.max_exposure_s < self.start_exposure_s:
            raise Invalid("max_exposure_s is below start_exposure_s", "max_exposure_s")
        if not self.lines or not all(isinstance(x, str) for x in self.lines):
            raise Invalid("lines must list laser line names (as in the rig file)", "lines")
        pos = self.positions_mm
        if not pos or not all(isinstance(p, tuple) and len(p) == 2 and all(isinstance(c, int | float) for c in p)
                              for p in pos):
            raise Invalid("positions_mm must be a list of [x, y] spot positions in mm", "positions_mm")

    def check_rig(self, rig: RigConfig, session_kind: str) -> None:
        """Laser lines the rig has, the power within each line's cap for the session kind."""
        for line in self.lines:
            ll = rig.lines.get(line)
            if ll is None:
                raise Invalid(f"the rig has no laser line {line!r} (it has {sorted(rig.lines)}); edit the step's "
                              "lines", "lines")
            cap = ll.cap_mw(session_kind)
            if self.power_mw > cap:
                raise Invalid(f"power_mw = {self.power_mw:g} exceeds the {session_kind} cap of line {line} "
                              f"({cap:g} mW in {rig.source}); lower power_mw, or raise max_mw_{session_kind} in "
                              "the rig file only if your safety assessment allows it", "power_mw")

    def check_devices(self, limits: DeviceLimits) -> None:
        self.within("gain", self.gain, limits.gain, "the camera")
        for line in self.lines:
            self.within("power_mw", self.power_mw, limits.power_mw.get(line), f"the laser of line {line}", " mW")

    def estimate(self) -> tuple[int, float]:
        n = len(self.lines) * len(self.positions_mm) * self.repeats
        per = sum(self.start_exposure_s * self.factor ** k for k in range(self.max_frames))
        return n * self.max_frames, n * (2 * per + self.max_frames * 2 * FRAME_OVERHEAD_S)

    def run(self, ctx: Context) -> None:
        ctx.ensure_sample(self.sample)
        ctx.ensure_illumination(False)
        # Crossed analyzer: the surface glint at the spot's centre is extinguished, the subsurface PSF is not.
        ctx.set_analyzer(ctx.analyzer_angle("crossed"))
        lo, hi = ctx.camera.exposure_range
        lines = ctx.laser_lines
        for line in self.lines:
            if line not in lines:
                raise InputError(f"no laser line {line!r} in the rig; its lines are {sorted(lines)}", name="lines")
            channel = lines[line].channels[0]
            for pos in self.positions_mm:
                ctx.operator.spot_position(line, (float(pos[0]), float(pos[1])))
                for rep in range(self.repeats):
                    # A bracket is one decision: a resume inside it takes its darks from the record, and the
                    # laser frames it had taken but not archived again.
                    p = (float(pos[0]), float(pos[1]))
                    ctx.take(f"psf {line} {p[0]!r} {p[1]!r} {rep}",
                             lambda line=line, channel=channel, p=p, rep=rep: self._bracket(ctx, line, channel, p,
                                                                                            rep, lo, hi))

    def _bracket(self, ctx: Context, line: str, channel: str, pos: tuple[float, float], rep: int,
                 lo: float, hi: float) -> Shot:
        t = float(np.clip(self.start_exposure_s, lo, min(hi, self.max_exposure_s)))
        frames: list[Frame] = []
        darks: list[str] = []
        centre = None
        last_radius = 0.0
        have_unsaturated_core = False
        while len(frames) < self.max_frames:
            dname = get_dark(ctx, t, self.gain, 1, self.dark_max_age_s, mode="laser_off")
            f = ctx.laser_frames(line, self.power_mw, t, self.gain)[0]
            frames.append(f)
            darks.append(dname)
            d = _dark_frame(ctx, dname)
            sig = channel_plane(_signal(f, d), f.bayer, channel)
            raw_plane = channel_plane(f.data, f.bayer, channel)
            saturated = bool(np.any(raw_plane >= f.white_level))
            if centre is None:
                from scipy.ndimage import uniform_filter

                sm = uniform_filter(sig, size=5)
                cy, cx = np.unravel_index(int(np.argmax(sm)), sm.shape)
                centre = (float(cx), float(cy))
            if not saturated:
                have_unsaturated_core = True
            if saturated and not have_unsaturated_core and t / self.factor >= lo:
                t /= self.factor  # the centre must be measured unsaturated once: go shorter first
                continue
            dark_plane = channel_plane(d.data - float(d.black_level), f.bayer, channel)
            sigma_px = float(np.sqrt(max(np.var(dark_plane), 1.0)))
            radius, r_edge = _noise_radius(sig, sigma_px, centre)
            covered = (radius >= 0.95 * r_edge) or (last_radius > 0 and radius < 1.1 * last_radius)
            last_radius = max(last_radius, radius)
            longer = max(fr.exposure_s for fr in frames) * self.factor
            if covered or longer > min(hi, self.max_exposure_s):
                break
            t = longer
        order = np.argsort([fr.exposure_s for fr in frames])
        frames = [frames[i] for i in order]
        darks = [darks[i] for i in order]
        ctx.stats.bracket_frames += len(frames)
        ctx.stats.bracket_frames_max += self.max_frames
        n = len(frames)
        ll = ctx.laser_lines[line]
        return Shot("psf", frames,
                    {"polarizer_deg": [ctx.analyzer_deg] * n, "laser_on": [True] * n, "laser_line": [line] * n,
                     "laser_mw": [float(self.power_mw)] * n, "dark": darks},
                    {"line": line, "wavelength_nm": ll.wavelength_nm, "channels": list(ll.channels),
                     "spot_mm": list(pos), "repeat": rep, "centre_px_estimate": list(centre or (0, 0)),
                     "range_covered": bool(frames)})


def _check_target(fraction: float) -> None:
    if not 0.05 <= fraction <= 0.95:
        raise Invalid("target_fraction must be within 0.05..0.95", "target_fraction")


#: What the operator is told before a pressed pair (``{sample}`` and ``{hold_s}`` are filled in).
PRESS_PROMPT = (
    "pressure blanching of {sample!r}: have the subject (or an assistant) press a clean, clear glass microscope "
    "slide or a diascope flat on the marked site, firmly enough that the skin under the glass turns pale, and keep "
    "it still; keep the glass inside the camera's view of the site, fingers off the part that is imaged. Wait "
    "about {hold_s:g} s for the blanching to settle, then press Enter; keep pressing until told to lift it (the "
    "captures take a few seconds). Do not use a cuff: an occlusion traps the blood and deoxygenates it, which "
    "changes hemoglobin's colour instead of only its amount")
#: What the operator is told after a pressed pair.
RELEASE_PROMPT = "lift the glass slide off {sample!r} (the blood returns within seconds), then press Enter"
MAX_HOLD_S = 120.0  # longer pressure is uncomfortable and lets the tissue under the glass change


@register
@dataclass(frozen=True, kw_only=True)
class PressedPair(Step):
    """A PP/PS pair while a glass slide is pressed on the sample (pressure blanching), as a ``pair`` step takes it.

    The operator is asked to press (:data:`PRESS_PROMPT`, or ``prompt``), the pair is taken with its own exposure
    and dark (the glass and the paler skin change the level), and the operator is asked to lift the slide
    (:data:`RELEASE_PROMPT`, or ``release_prompt``), also when the step fails. Pressing and capturing are one
    step so that a resume inside it asks for the pressure again before it captures: a separate prompt step,
    once done, would let a resume capture unpressed skin as the blanched one. On the white reference (with
    its own prompt) the same step measures the glass's own density (the hemoglobin-reference protocol)."""

    type_name: ClassVar[str] = "pressed_pair"
    sample: str
    prompt: str = ""
    release_prompt: str = ""
    hold_s: float = 10.0
    repeats: int = 1
    gain: float = 1.0
    target_fraction: float = 0.7
    start_exposure_s: float = 0.01
    roi: tuple[int, ...] = ()

    def _pair(self) -> Pair:
        return Pair(sample=self.sample, repeats=self.repeats, gain=self.gain, target_fraction=self.target_fraction,
                    start_exposure_s=self.start_exposure_s, roi=self.roi)

    def check(self) -> None:
        self._pair().check()
        if not 0 <= self.hold_s <= MAX_HOLD_S:
            raise Invalid(f"hold_s = {self.hold_s:g} must be within 0..{MAX_HOLD_S:g} s (blanching settles in a few "
                          "seconds; longer pressure is uncomfortable)", "hold_s")
        for name in ("prompt", "release_prompt"):
            text = getattr(self, name)
            try:
                text.format(sample=self.sample, hold_s=self.hold_s)
            except (KeyError, IndexError, ValueError) as err:
                raise Invalid(f"{name} may name only {{sample}} and {{hold_s}} in braces ({err}); write other "
                              "braces twice", name) from None

    def check_devices(self, limits: DeviceLimits) -> None:
        self._pair().check_devices(limits)

    def estimate(self) -> tuple[int, float]:
        frames, seconds = self._pair().estimate()
        return frames, seconds + self.hold_s + 20.0  # the operator pressing and lifting

    def _say(self, text: str, default: str) -> str:
        return (text or default).format(sample=self.sample, hold_s=self.hold_s)

    def run(self, ctx: Context) -> None:
        ctx.ensure_sample(self.sample)
        ctx.ensure_illumination(True)
        ctx.operator.pressure(self.sample, True, self._say(self.prompt, PRESS_PROMPT))
        try:
            self._pair().run(ctx)
        except BaseException:
            # The subject must not stay pressed; the error that got us here is the one raised.
            with contextlib.suppress(Exception):
                ctx.operator.pressure(self.sample, False, self._say(self.release_prompt, RELEASE_PROMPT))
            raise
        ctx.operator.pressure(self.sample, False, self._say(self.release_prompt, RELEASE_PROMPT))
