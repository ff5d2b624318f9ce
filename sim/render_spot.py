"""The laser spot on the simulated sample (step 5 of :mod:`labrig.sim.render`): the sample's absolute PSF of the line
tabulated radially, averaged over pixels, seen through the line's channel QE, plus the beam's polarized glint."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import special

from labrig.analysis.bayer import tile as bayer_tile
from labrig.sim.config import LaserLineConfig, SampleConfig
from labrig.sim.render_optics import beckmann, fresnel_rp, normalize
from labrig.sim.render_parts import cached, has_polarized, pigments, sample_model, transport_key
from labrig.sim.samples import pixel_grid

if TYPE_CHECKING:
    from labrig.sim.world import World


class RadialTable:
    """A radial profile R(r) tabulated on a linear grid (to ``r0 = 12`` pixels, step r0/192) joined to a
    geometric one (1500 steps to ``r_lim``); lookups interpolate log R linearly, with the table index
    computed arithmetically (no search)."""

    N_LIN = 192
    N_GEO = 1500

    def __init__(self, pixel_mm: float, r_lim_mm: float, profile: Any) -> None:
        self.r0 = 12.0 * pixel_mm
        self.dr = self.r0 / self.N_LIN
        r_lim = max(r_lim_mm, 1.1 * self.r0)
        self.log_q = math.log(r_lim / self.r0) / self.N_GEO
        self.r = np.concatenate([np.arange(self.N_LIN) * self.dr,
                                 self.r0 * np.exp(self.log_q * np.arange(self.N_GEO + 1))])
        self.R = np.asarray(profile(self.r), dtype=np.float64)
        self.logR = np.log(np.maximum(self.R, 1e-300)).astype(np.float32)
        self.slope = np.diff(self.logR, append=self.logR[-1:])

    def __call__(self, r: np.ndarray) -> np.ndarray:
        r = np.asarray(r, dtype=np.float32)
        u = np.log(np.maximum(r, np.float32(self.r0)) * np.float32(1.0 / self.r0))
        u *= np.float32(1.0 / self.log_q)
        u += np.float32(self.N_LIN)
        lin = r < self.r0
        u[lin] = r[lin] * np.float32(1.0 / self.dr)
        np.clip(u, 0.0, np.float32(self.r.size - 1.001), out=u)
        i = u.astype(np.intp)
        val = np.take(self.logR, i)
        val += np.take(self.slope, i) * (u - i)
        return np.exp(val)


def spot_table(world: World, sample: SampleConfig, line: LaserLineConfig, r_lim_mm: float) -> RadialTable:
    """The exitance per incident photon R(r) (1/mm^2) of the line's spot on the sample, tabulated."""
    p = world.config.optics.pixel_mm
    key = ("spot_table", sample.kind, transport_key(world, sample), sample.n, sample.theta(), sample.reflectance,
           line.waist_mm, line.psf_channel, line.incidence_deg, p, round(r_lim_mm, 6))

    def make() -> RadialTable:
        if sample.kind == "white":
            w = max(line.waist_mm, 1e-6)
            rho = sample.reflectance[line.psf_channel]
            return RadialTable(p, r_lim_mm,
                                lambda r: rho * 2.0 / (np.pi * w * w) * np.exp(-2 * r * r / (w * w)))
        model = sample_model(world, sample, line.waist_mm)
        t_in = 1.0 - float(fresnel_rp(math.cos(math.radians(line.incidence_deg)), sample.n))
        th = np.asarray(sample.theta()[line.psf_channel])
        return RadialTable(p, r_lim_mm, lambda r: t_in * model.profile(r, th))

    return cached(world, key, make)


def pixel_profile(table: RadialTable, dx: np.ndarray, dy: np.ndarray, pixel_mm: float) -> np.ndarray:
    """Pixel-averaged R around the spot: k x k midpoint subsamples near the centre, centre value far out.

    dx, dy are offsets (mm) of the pixel centres from the spot centre, broadcastable to (h, w).
    """
    r = np.hypot(dx, dy).astype(np.float32)
    out = table(r)
    for r_in, k in ((16 * pixel_mm, 3), (4 * pixel_mm, 7)):
        sel = r < r_in
        if not np.any(sel):
            continue
        off = ((np.arange(k) + 0.5) / k - 0.5) * pixel_mm
        ddx = np.broadcast_to(dx, r.shape)[sel][:, None, None] + off[None, :, None]
        ddy = np.broadcast_to(dy, r.shape)[sel][:, None, None] + off[None, None, :]
        out[sel] = table(np.hypot(ddx, ddy)).mean(axis=(1, 2))
    return out


def gauss_pixel(dx: np.ndarray, dy: np.ndarray, waist_mm: float, pixel_mm: float) -> np.ndarray:
    """Pixel integral / pixel area of a unit-power Gaussian beam 2/(pi w^2) exp(-2 r^2/w^2), 1/mm^2.

    Separable: per axis the 1-D Gaussian of sigma w/2 integrates to (erf(b) - erf(a))/2 over the pixel.
    """
    s = max(waist_mm, 1e-6) / 2.0 * math.sqrt(2.0)
    h = pixel_mm / 2.0
    fx = 0.5 * (special.erf((dx + h) / s) - special.erf((dx - h) / s))
    fy = 0.5 * (special.erf((dy + h) / s) - special.erf((dy - h) / s))
    return fx * fy / (pixel_mm * pixel_mm)


def band_map(world: World, line: LaserLineConfig) -> np.ndarray:
    """Band-equivalent photons per photon of ``line`` at each pixel: channel_qe / qe of its channel."""
    cfg = world.config

    def make() -> np.ndarray:
        band_eq = np.asarray(line.channel_qe, dtype=np.float64) / np.asarray(cfg.sensor.qe, dtype=np.float64)
        tl = bayer_tile(cfg.sensor.bayer)
        out = np.empty(cfg.sensor.shape, dtype=np.float32)
        for dy in (0, 1):
            for dx in (0, 1):
                out[dy::2, dx::2] = band_eq[tl[dy, dx]]
        return out

    return cached(world, ("band_map", line.channel_qe, cfg.sensor), make)


def add_spot(world: World, rate: np.ndarray, sample: SampleConfig, line: LaserLineConfig, power_mw: float,
              spot_mm: tuple[float, float], analyzer: float, exposure_s: float,
              floor_e: float) -> dict[str, Any]:
    """Add the laser spot's photon rate to ``rate`` (in place) inside its window; return a summary."""
    cfg = world.config
    p = cfg.optics.pixel_mm
    h, w = cfg.sensor.shape
    photons = power_mw * line.photons_per_mw_s()
    kappa = cfg.optics.exitance_to_pixel_mm2()
    x, y = pixel_grid((h, w), p)
    cx, cy = spot_mm
    # the table reaches the farthest image corner; it is sized in whole frame diagonals so that moving the
    # spot inside the frame reuses it
    far = math.hypot(max(abs(cx - x[0, 0]), abs(cx - x[0, -1])), max(abs(cy - y[0, 0]), abs(cy - y[-1, 0])))
    diag = math.hypot(x[0, -1] - x[0, 0], y[-1, 0] - y[0, 0]) + 2 * p
    table = spot_table(world, sample, line, diag * max(1, math.ceil(far / diag)))
    skin_hb = 1.0
    if sample.kind == "skin":
        assert sample.skin is not None
        c_m, c_h = pigments(world, sample)
        ci = int(np.clip(round(cy / p + (h - 1) / 2), 0, h - 1))
        cj = int(np.clip(round(cx / p + (w - 1) / 2), 0, w - 1))
        skin_hb = float(np.exp(-c_h[ci, cj] * sample.skin.b_hemoglobin[line.psf_channel]))
    # window: where the diffuse spot (depolarized: half passes the analyzer) exceeds the floor
    peak_gain = photons * kappa * float(np.max(line.channel_qe)) * exposure_s * 0.5 * skin_hb
    above = np.nonzero(table.R * peak_gain > floor_e)[0]
    summary: dict[str, Any] = {"power_mw": power_mw, "spot_mm": (cx, cy), "window_mm": 0.0}
    if sample.kind != "dark" and above.size:
        r_win = float(table.r[min(above[-1] + 1, table.r.size - 1)])
        summary["window_mm"] = r_win
        j0 = max(int(math.floor((cx - r_win) / p + (w - 1) / 2)), 0)
        j1 = min(int(math.ceil((cx + r_win) / p + (w - 1) / 2)) + 1, w)
        i0 = max(int(math.floor((cy - r_win) / p + (h - 1) / 2)), 0)
        i1 = min(int(math.ceil((cy + r_win) / p + (h - 1) / 2)) + 1, h)
        if j1 > j0 and i1 > i0:
            dx = x[:, j0:j1] - cx
            dy = y[i0:i1, :] - cy
            f_pol = sample.polarized_fraction if sample.subsurface else 0.0
            prof = pixel_profile(table, dx, dy, p)  # float32
            # half the depolarized light passes the analyzer; f_pol leaves polarized (below)
            prof *= np.float32(photons * skin_hb * kappa * 0.5 * (1.0 - f_pol))
            prof *= band_map(world, line)[i0:i1, j0:j1]
            if sample.kind == "skin":
                assert sample.skin is not None
                bm = float(sample.skin.b_melanin[line.psf_channel])
                prof *= np.exp(-c_m[i0:i1, j0:j1] * np.float32(bm))
            rate[i0:i1, j0:j1] += prof
            # polarized light of the beam, within 4 waists: the specular glint (microfacet lobe at a flat
            # normal) and the shallow subsurface light f_pol T_in Rd (short-path limit: the beam's profile)
            if has_polarized(sample):
                t_i = math.radians(line.incidence_deg)
                a_i = math.radians(line.azimuth_deg)
                lv = np.array([math.sin(t_i) * math.cos(a_i), math.sin(t_i) * math.sin(a_i), math.cos(t_i)])
                glint_per_irr = shallow_per_irr = 0.0
                if sample.specular:
                    hv = normalize((lv[0], lv[1], lv[2] + 1.0))
                    f_p = float(fresnel_rp(float(lv @ hv), sample.n))
                    d = float(beckmann(np.array(hv[2]), sample.surface.roughness))
                    # Cook-Torrance G with n = +z: min(1, 2 (n.h)(n.v)/(v.h), 2 (n.h)(n.l)/(v.h)), v.h = n.h
                    g = min(1.0, 2.0, 2.0 * lv[2])
                    # pi L = pi f_r E_surface, f_r = F D G / (4 (n.l)(n.v)); the beam's surface irradiance is
                    # P G(r) (every photon lands; the footprint's 1/cos elongation is neglected)
                    glint_per_irr = math.pi * f_p * d * g / (4.0 * lv[2])
                if f_pol > 0:
                    model = sample_model(world, sample, 0.0)
                    rd = float(model.total(np.asarray(sample.theta()[line.psf_channel])))
                    t_in = 1.0 - float(fresnel_rp(math.cos(t_i), sample.n))
                    shallow_per_irr = f_pol * t_in * rd * skin_hb
                r_g = 4.0 * max(line.waist_mm, p) + 2 * p  # the beam is < exp(-32) of its peak beyond
                gj0 = max(int(math.floor((cx - r_g) / p + (w - 1) / 2)), j0)
                gj1 = min(int(math.ceil((cx + r_g) / p + (w - 1) / 2)) + 1, j1)
                gi0 = max(int(math.floor((cy - r_g) / p + (h - 1) / 2)), i0)
                gi1 = min(int(math.ceil((cy + r_g) / p + (h - 1) / 2)) + 1, i1)
                if gj1 > gj0 and gi1 > gi0:
                    gauss = gauss_pixel(x[:, gj0:gj1] - cx, y[gi0:gi1, :] - cy, line.waist_mm, p)
                    beam = (photons * kappa) * gauss * band_map(world, line)[gi0:gi1, gj0:gj1]
                    shallow = beam * shallow_per_irr
                    if sample.kind == "skin" and f_pol > 0:  # shallow light crosses the epidermis
                        assert sample.skin is not None
                        bm = float(sample.skin.b_melanin[line.psf_channel])
                        shallow = shallow * np.exp(-c_m[gi0:gi1, gj0:gj1] * np.float32(bm))
                    glint = beam * glint_per_irr + shallow
                    rate[gi0:gi1, gj0:gj1] += (analyzer * glint).astype(np.float32)
                    summary["glint_peak_rate"] = float(glint.max())
            summary["window_px"] = (i0, i1, j0, j1)
    return summary
