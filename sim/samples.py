"""The simulated samples: the paper's phantom series, a skin patch, a white reference and a dark scene.

Also the sample geometry and texture generators the renderer uses: surface height maps with wrinkle-like
cuts (:func:`height_map`) and the skin's melanin and hemoglobin maps (:func:`pigment_maps`).

Phantom coefficients (an assumption, documented here)
-----------------------------------------------------
The paper's phantoms are silicone loaded with 0.5, 0.2, 0.15, 0.1 and 0.05 % cosmetic foundation, whose
scatterers are mostly TiO2 with iron-oxide pigments. For PDMS loaded with TiO2 powder the reduced
scattering coefficient grows linearly with the powder concentration and falls with wavelength as a power
law, and absorption grows linearly with the absorber concentration (Goldfain et al., J. Biomed. Opt. 27(7)
074706, 2021; Saager et al., J. Biomed. Opt. 21(6) 067001, 2016). We model, per band c::

    musp_c(C) = 0.05 * s_c + 5.0 * s_c * C        [1/mm, C in % foundation]
    mua_c(C)  = a0_c + 0.12 * t_c * C              [1/mm]

with s = (lambda_c / 540 nm)^-1 for the band centres (610, 540, 465) nm, i.e. s = (0.885, 1, 1.161),
a0 = (0.010, 0.012, 0.015) (clear silicone with a trace of pigment) and t = (0.25, 0.42, 0.83) (iron
oxides absorb most in the blue). The magnitudes (5 /mm per % of foundation, an absorbing tint) are our
assumptions, chosen so that the series spans skin-like (0.5 %: musp_G = 2.55 /mm) to very translucent
(0.05 %: musp_G = 0.30 /mm, diffusion length 1/sigma_tr about 8 mm); they are not measurements.

Skin
----
Dermis coefficients per band are Jensen et al. 2001's "Skin1" (as tabulated in pbrt, docs/physics.md §5), n = 1.4.
The pigments follow the density model d = c_M b_M + c_H b_H + c_S (1, 1, 1): melanin in the epidermis
(applied after the subsurface blur), hemoglobin in the dermis (applied before it).
"""

from __future__ import annotations

import zlib

import numpy as np
import scipy.fft

from labrig.errors import ConfigError
from labrig.sim.config import GrooveConfig, SampleConfig, SkinConfig, SurfaceConfig

#: Foundation loadings (percent) of the paper's phantom series, most to least scattering.
PHANTOM_CONCENTRATIONS: tuple[float, ...] = (0.5, 0.2, 0.15, 0.1, 0.05)

_BAND_NM = (610.0, 540.0, 465.0)  # nominal centres of the R, G, B camera bands
_SCAT_SPECTRUM = tuple((lam / 540.0) ** -1.0 for lam in _BAND_NM)  # power law b = 1 (Goldfain 2021)
_MUA_BASE = (0.010, 0.012, 0.015)
_MUA_TINT = (0.25, 0.42, 0.83)
_MUSP_BASE = 0.05  # 1/mm, clear silicone (residual scattering)
_MUSP_PER_PCT = 5.0  # 1/mm per % foundation (assumption)
_MUA_PER_PCT = 0.12  # 1/mm per % foundation at tint 1 (assumption)

#: Jensen et al. 2001 "Skin1" (pbrt table), 1/mm, RGB.
SKIN1_MUSP = (0.74, 0.88, 1.01)
SKIN1_MUA = (0.032, 0.17, 0.48)


def phantom_coefficients(concentration_pct: float) -> tuple[tuple[float, float, float],
                                                              tuple[float, float, float]]:
    """Absorption and reduced scattering of a foundation-loaded silicone phantom (module docstring model).

    Parameters
    ----------
    concentration_pct : float
        Foundation loading, percent (>= 0).

    Returns
    -------
    mua, musp : (3,) tuples of float, 1/mm, RGB.
    """
    c = float(concentration_pct)
    if not np.isfinite(c) or c < 0:
        raise ConfigError(f"concentration_pct must be a finite number >= 0, got {concentration_pct!r}")
    musp = tuple(s * (_MUSP_BASE + _MUSP_PER_PCT * c) for s in _SCAT_SPECTRUM)
    mua = tuple(a0 + _MUA_PER_PCT * t * c for a0, t in zip(_MUA_BASE, _MUA_TINT, strict=True))
    return (mua[0], mua[1], mua[2]), (musp[0], musp[1], musp[2])


def wrinkle_cuts() -> SurfaceConfig:
    """The cut pattern shared by every phantom: five grooves 0.15-0.4 mm deep, roughly across the light.

    The light comes from +x, so grooves running near the y axis cast shadows on their far wall.
    """
    grooves = (
        GrooveConfig(x_mm=-8.0, y_mm=0.0, angle_deg=95.0, length_mm=18.0, width_mm=0.6, depth_mm=0.40,
                     bend_mm=1.0),
        GrooveConfig(x_mm=-2.5, y_mm=-1.0, angle_deg=80.0, length_mm=16.0, width_mm=0.45, depth_mm=0.30,
                     bend_mm=-0.8),
        GrooveConfig(x_mm=3.0, y_mm=1.5, angle_deg=100.0, length_mm=14.0, width_mm=0.35, depth_mm=0.22),
        GrooveConfig(x_mm=8.0, y_mm=-0.5, angle_deg=88.0, length_mm=12.0, width_mm=0.25, depth_mm=0.15,
                     bend_mm=0.5),
        GrooveConfig(x_mm=1.0, y_mm=7.0, angle_deg=15.0, length_mm=14.0, width_mm=0.4, depth_mm=0.25,
                     bend_mm=0.6),
    )
    return SurfaceConfig(grooves=grooves, roughness=0.2)


def phantom(concentration_pct: float, *, sample_id: str | None = None) -> SampleConfig:
    """One phantom of the series (silicone, n = 1.41, g = 0.6 for TiO2-like scatterers, wrinkle cuts)."""
    mua, musp = phantom_coefficients(concentration_pct)
    sid = sample_id or f"phantom_{concentration_pct:g}"
    return SampleConfig(
        id=sid, kind="phantom", mua=mua, musp=musp, g=0.6, n=1.41, concentration_pct=float(concentration_pct),
        surface=wrinkle_cuts(),
        description=f"silicone phantom, {concentration_pct:g} % foundation, wrinkle-like cuts",
    )


def phantom_series() -> tuple[SampleConfig, ...]:
    """The paper's five phantoms, most scattering (0.5 %) first."""
    return tuple(phantom(c) for c in PHANTOM_CONCENTRATIONS)


def skin_sample(sample_id: str = "skin") -> SampleConfig:
    """A cheek-like skin patch: Skin1 dermis, melanin spots, log-normal hemoglobin, a few fine wrinkles."""
    surface = SurfaceConfig(
        dome_mm=(30.0, 40.0, 12.0), undulation_mm=0.15, undulation_period_mm=9.0, roughness=0.35,
        grooves=(
            GrooveConfig(x_mm=-5.0, y_mm=4.0, angle_deg=100.0, length_mm=10.0, width_mm=0.25, depth_mm=0.08,
                         bend_mm=0.6),
            GrooveConfig(x_mm=4.0, y_mm=-3.0, angle_deg=75.0, length_mm=8.0, width_mm=0.2, depth_mm=0.06),
        ),
    )
    return SampleConfig(
        id=sample_id, kind="skin", mua=SKIN1_MUA, musp=SKIN1_MUSP, g=0.8, n=1.4, surface=surface,
        skin=SkinConfig(), description="skin patch: Jensen Skin1 dermis, melanin and hemoglobin maps",
    )


def white_reference(sample_id: str = "white") -> SampleConfig:
    """A Spectralon-like diffuse white (Lambertian, reflectance 0.99, no subsurface blur, matte)."""
    return SampleConfig(id=sample_id, kind="white", reflectance=(0.99, 0.99, 0.99), specular=False,
                        description="diffuse white reference, Lambertian, reflectance 0.99")


def dark_scene(sample_id: str = "dark") -> SampleConfig:
    """The lens-cap scene: no light reaches the sensor (dark frames)."""
    return SampleConfig(id=sample_id, kind="dark", specular=False, description="lens cap on: no light")


def default_samples() -> tuple[SampleConfig, ...]:
    """Phantom series, skin, white and dark: the samples of the default world."""
    return phantom_series() + (skin_sample(), white_reference(), dark_scene())


# ----------------------------------------------------------------------------------------------------------
# geometry and textures
# ----------------------------------------------------------------------------------------------------------
def pixel_grid(shape: tuple[int, int], pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample-plane coordinates of the pixel centres, mm from the optical axis.

    Returns
    -------
    x : (1, W) float64, along columns; y : (H, 1) float64, along rows.
    """
    h, w = shape
    x = (np.arange(w) - (w - 1) / 2.0) * pixel_mm
    y = (np.arange(h) - (h - 1) / 2.0) * pixel_mm
    return x[None, :], y[:, None]


def height_map(surface: SurfaceConfig, shape: tuple[int, int], pixel_mm: float) -> tuple[np.ndarray,
                                                                                          np.ndarray]:
    """The surface height (mm, +z towards the camera) split into a smooth base and the cuts.

    Parameters
    ----------
    surface : SurfaceConfig
    shape : (H, W) pixels
    pixel_mm : float

    Returns
    -------
    base : (H, W) float32
        Ellipsoidal cap plus undulation (smooth; convex enough to cast no shadows on itself).
    cuts : (H, W) float32, <= 0
        The grooves: depth profile -depth * (1 - (2 d / width)^2) across each groove (parabolic), tapered
        linearly over one width at the ends; overlapping grooves take the deepest.
    """
    x, y = pixel_grid(shape, pixel_mm)
    ax, ay, c = surface.dome_mm
    base = np.zeros(shape, dtype=np.float32)
    if c > 0:
        q = np.subtract(1.0 - (x / ax) ** 2, (y / ay) ** 2)  # in place below: no frame-sized temporaries
        np.clip(q, 0.0, None, out=q)
        np.sqrt(q, out=q)
        q *= c
        q -= c
        base = q.astype(np.float32)
    if surface.undulation_mm > 0:
        k = 2 * np.pi / surface.undulation_period_mm
        base = base + (surface.undulation_mm * np.cos(k * x) * np.cos(0.7 * k * y + 0.5)).astype(np.float32)
    cuts = np.zeros(shape, dtype=np.float32)
    h, w = shape
    for gr in surface.grooves:
        a = np.radians(gr.angle_deg)
        half = gr.length_mm / 2.0
        # bounding box of the groove (axis end points, widened by half the width and the bend)
        ex, ey = half * abs(np.cos(a)), half * abs(np.sin(a))
        m = gr.width_mm / 2.0 + abs(gr.bend_mm) + pixel_mm
        j0 = max(int(np.floor((gr.x_mm - ex - m) / pixel_mm + (w - 1) / 2)), 0)
        j1 = min(int(np.ceil((gr.x_mm + ex + m) / pixel_mm + (w - 1) / 2)) + 1, w)
        i0 = max(int(np.floor((gr.y_mm - ey - m) / pixel_mm + (h - 1) / 2)), 0)
        i1 = min(int(np.ceil((gr.y_mm + ey + m) / pixel_mm + (h - 1) / 2)) + 1, h)
        if j1 <= j0 or i1 <= i0:
            continue
        xs, ys = x[:, j0:j1], y[i0:i1, :]
        u = (xs - gr.x_mm) * np.cos(a) + (ys - gr.y_mm) * np.sin(a)  # along the axis
        v = -(xs - gr.x_mm) * np.sin(a) + (ys - gr.y_mm) * np.cos(a)  # across
        if gr.bend_mm:
            v = v - gr.bend_mm * (1.0 - (np.clip(u, -half, half) / half) ** 2)  # parabolic arc, sagitta bend
        hw = gr.width_mm / 2.0
        across = np.clip(1.0 - (v / hw) ** 2, 0.0, None)
        taper = np.clip((half - np.abs(u)) / gr.width_mm, 0.0, 1.0)
        np.minimum(cuts[i0:i1, j0:j1], (-gr.depth_mm * across * taper).astype(np.float32),
                   out=cuts[i0:i1, j0:j1])
    return base, cuts


def sample_rng(seed: int, sample_id: str, stream: int) -> np.random.Generator:
    """The seeded generator of one texture stream of one sample (stable across runs and platforms)."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(sample_id.encode()), stream]))


def _gaussian_blur_fft(a: np.ndarray, sigma_px: float) -> np.ndarray:
    """Periodic Gaussian blur by FFT; transfer exp(-2 pi^2 sigma^2 f^2) (Fourier pair of the Gaussian)."""
    fy = np.fft.fftfreq(a.shape[0]).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(a.shape[1]).astype(np.float32)[None, :]
    k = np.float32(-2.0 * np.pi**2 * sigma_px**2)
    tr = np.exp(k * fx**2) * np.exp(k * fy**2)  # separable: one exp per axis
    spec = scipy.fft.rfft2(np.asarray(a, dtype=np.float32), workers=2)
    spec *= tr
    return scipy.fft.irfft2(spec, s=a.shape, workers=2, overwrite_x=True)


def pigment_maps(skin: SkinConfig, shape: tuple[int, int], pixel_mm: float, *, seed: int,
                 sample_id: str) -> tuple[np.ndarray, np.ndarray]:
    """Melanin and hemoglobin density maps of a skin sample (independent, textured, non-Gaussian).

    Parameters
    ----------
    skin : SkinConfig
    shape : (H, W)
    pixel_mm : float
    seed, sample_id : select the sample's seeded streams (1: melanin, 2: hemoglobin).

    Returns
    -------
    c_m, c_h : (H, W) float32, >= 0, density units (multiply b_M, b_H).
    """
    h, w = shape
    area = h * w * pixel_mm**2
    # melanin: Poisson spots with exponential peak densities, Gaussian profile of sigma r
    rng_m = sample_rng(seed, sample_id, 1)
    n_spots = int(rng_m.poisson(skin.melanin_spot_density_per_mm2 * area))
    imp = np.zeros(shape, dtype=np.float32)
    if n_spots:
        rows = rng_m.integers(0, h, n_spots)
        cols = rng_m.integers(0, w, n_spots)
        amp = rng_m.exponential(skin.melanin_spot_amplitude, n_spots)
        np.add.at(imp, (rows, cols), amp)
    sig = skin.melanin_spot_radius_mm / pixel_mm
    # a unit impulse blurred by a 2-D Gaussian has peak 1 / (2 pi sigma^2); rescale to peak = amplitude
    c_m = _gaussian_blur_fft(imp, sig)
    c_m *= np.float32(2 * np.pi * sig**2)
    c_m += np.float32(skin.melanin_base)
    # hemoglobin: log-normal of a unit-variance smooth Gaussian field
    rng_h = sample_rng(seed, sample_id, 2)
    z = _gaussian_blur_fft(rng_h.standard_normal(shape, dtype=np.float32), skin.hemoglobin_scale_mm / pixel_mm)
    sd = float(z.std())
    # a frame much smaller than the correlation length holds (almost) one value: uniform hemoglobin there
    if sd > 1e-6:
        z /= sd
    else:
        z = np.zeros_like(z)
    s = skin.hemoglobin_sigma
    z *= np.float32(s)  # c_h = base * exp(s z - s^2 / 2), in place
    z -= np.float32(0.5 * s * s)
    np.exp(z, out=z)
    z *= np.float32(skin.hemoglobin_base)
    np.clip(c_m, 0.0, None, out=c_m)
    return c_m.astype(np.float32, copy=False), z.astype(np.float32, copy=False)
