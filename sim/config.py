"""The frozen, seeded configuration of the simulated world: sample, light, analyzer, laser lines and sensor.

Everything the renderer (:mod:`labrig.sim.render`) needs lives in one :class:`WorldConfig`. It is a tree
of frozen dataclasses holding only numbers, strings and tuples, so it is hashable (render caches key on
its parts), and it serializes to a plain dict (:meth:`WorldConfig.to_dict`) and to TOML text
(:meth:`WorldConfig.to_toml`) that the session archive stores. With the configuration, the world state and
the frame index recorded in a frame's metadata, any frame is regenerated bit for bit
(:func:`labrig.sim.render.regenerate`).

Units: lengths in mm, optical coefficients in 1/mm, angles in degrees, time in seconds, photon flux in
photons per second; colour order RGB.

Radiometric chain (what the numbers mean)
-----------------------------------------
* :attr:`LightConfig.photon_irradiance` is the photon flux density of the illuminator on a plane
  perpendicular to its beam (photons s^-1 mm^-2), split over the R, G, B camera bands by
  :attr:`LightConfig.spectral_weights`.
* A sample turns irradiance into radiant exitance (photons s^-1 mm^-2) by reflection and subsurface
  scattering. The camera sees a Lambertian exitance M with a pixel photon rate
  M * :meth:`OpticsConfig.exitance_to_pixel_mm2` (the camera equation, below).
* The sensor turns the photon rate into electrons (quantum efficiency per band), adds noise and
  digitizes (:mod:`labrig.sim.sensor`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN_RGB, DEFAULT_MELANIN_RGB
from labrig.errors import ConfigError

RGB = tuple[float, float, float]

#: The analyzer's key on the simulated rotator bus (``World.set_rotator("analyzer", deg)``).
ANALYZER_KEY = "analyzer"


def _finite(name: str, value: float, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> None:
    """Raise ConfigError unless ``value`` is a finite number within [lo, hi] (``lo_open``: (lo, hi])."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{name} must be <= {hi}, got {value!r}")


def _rgb(name: str, value: tuple[float, ...], *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> None:
    if not isinstance(value, tuple) or len(value) != 3:
        raise ConfigError(f"{name} must be three numbers (R, G, B), got {value!r}")
    for c, v in zip("RGB", value, strict=True):
        _finite(f"{name}[{c}]", v, lo=lo, hi=hi, lo_open=lo_open)


# ----------------------------------------------------------------------------------------------------------
# Sensor and optics
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorConfig:
    """The camera sensor (a CMOS Bayer sensor of the IMX264 class; numbers are typical, not a datasheet).

    Parameters
    ----------
    width, height : int
        Frame size in pixels (even). 640 x 480 keeps tests fast; the bench uses 2048 x 1536.
    bayer : str
        2x2 colour-filter tile, "RGGB", "BGGR", "GRBG" or "GBRG".
    bit_depth : int
        ADC bits, 12, 14 or 16; ``white_level = 2**bit_depth - 1``.
    qe : (3,) float
        Band-averaged quantum efficiency of the R, G, B pixels (electrons per photon of that band).
    full_well_e : float
        Electrons a pixel holds; the signal saturates there before the ADC.
    e_per_count : float
        Electrons per count at unit gain; at gain ``g`` the system gain is ``e_per_count / g``.
    read_noise_e : float
        Gaussian read noise, electrons r.m.s. (input-referred).
    dark_current_e_per_s : float
        Mean dark current, electrons per pixel per second (Poisson).
    black_level : int
        Offset added before quantization, counts.
    vignetting : float
        Strength s of the cos^4 fall-off, v(r) = (1 + s (r / r_corner)^2)^-2 (cos^4 law with
        tan^2 = s (r/r_corner)^2); 0 turns it off.
    prnu : float
        Photo-response non-uniformity: r.m.s. relative spread of the pixels' response (fixed pattern,
        Gaussian; EMVA 1288 PRNU); 0 = off.
    dsnu : float
        Dark-signal non-uniformity: r.m.s. relative spread of the pixels' dark current (fixed, Gaussian,
        clipped at 0); 0 = off.
    hot_pixel_fraction : float
        Fraction of pixels whose dark current is ``hot_pixel_factor`` times the mean; 0 = none.
    hot_pixel_factor : float
        Dark-current multiple of a hot pixel.
    exposure_min_s, exposure_max_s, exposure_step_s : float
        Exposure limits and the quantum an exposure is rounded to (one line time).
    gain_min, gain_max : float
        Analog gain limits (factor).
    gain_step_db : float
        Gain quantum in dB (the gain register's step).
    model : str
        Camera model string reported by the simulated camera and written into DNGs.
    """

    width: int = 640
    height: int = 480
    bayer: str = "RGGB"
    bit_depth: int = 12
    qe: RGB = (0.45, 0.60, 0.50)
    full_well_e: float = 20000.0
    e_per_count: float = 5.0
    read_noise_e: float = 2.5
    dark_current_e_per_s: float = 5.0
    black_level: int = 240
    vignetting: float = 0.05
    prnu: float = 0.0
    dsnu: float = 0.0
    hot_pixel_fraction: float = 0.0
    hot_pixel_factor: float = 50.0
    exposure_min_s: float = 1e-5
    exposure_max_s: float = 10.0
    exposure_step_s: float = 1e-6
    gain_min: float = 1.0
    gain_max: float = 16.0
    gain_step_db: float = 0.1
    model: str = "SIM-IMX264"

    def __post_init__(self) -> None:
        for nm in ("width", "height"):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, int) or v < 2 or v % 2:
                raise ConfigError(f"sensor.{nm} must be an even integer >= 2, got {v!r}")
        if self.bayer not in ("RGGB", "BGGR", "GRBG", "GBRG"):
            raise ConfigError(f"sensor.bayer {self.bayer!r} is unknown; use RGGB, BGGR, GRBG or GBRG")
        if self.bit_depth not in (12, 14, 16):
            raise ConfigError(f"sensor.bit_depth must be 12, 14 or 16, got {self.bit_depth!r}")
        _rgb("sensor.qe", self.qe, lo=0.0, hi=1.0, lo_open=True)
        for nm in ("full_well_e", "e_per_count", "exposure_min_s", "exposure_step_s", "gain_min",
                   "gain_step_db"):
            _finite(f"sensor.{nm}", getattr(self, nm), lo=0.0, lo_open=True)
        for nm in ("read_noise_e", "dark_current_e_per_s", "vignetting", "prnu", "dsnu", "hot_pixel_factor"):
            _finite(f"sensor.{nm}", getattr(self, nm), lo=0.0)
        if isinstance(self.black_level, bool) or not isinstance(self.black_level, int) \
                or not 0 <= self.black_level < self.white_level // 2:
            raise ConfigError(f"sensor.black_level must be an integer in [0, {self.white_level // 2}), "
                              f"got {self.black_level!r}")
        _finite("sensor.hot_pixel_fraction", self.hot_pixel_fraction, lo=0.0, hi=1.0)
        _finite("sensor.prnu", self.prnu, lo=0.0, hi=0.5)
        if not self.exposure_max_s > self.exposure_min_s:
            raise ConfigError("sensor.exposure_max_s must exceed sensor.exposure_min_s")
        _finite("sensor.gain_max", self.gain_max, lo=self.gain_min)

    @property
    def white_level(self) -> int:
        """Largest count the ADC delivers, 2**bit_depth - 1."""
        return (1 << self.bit_depth) - 1

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of a frame."""
        return (self.height, self.width)


@dataclass(frozen=True)
class OpticsConfig:
    """Imaging optics: pixel scale on the sample plane and the lens' light collection.

    Parameters
    ----------
    pixel_mm : float
        Side of one pixel's footprint on the sample plane, mm.
    sensor_pixel_um : float
        Pixel pitch on the sensor, micrometres (sets the magnification m = pitch / footprint).
    f_number : float
        Working aperture N of the lens.
    transmission : float
        Lens transmission tau (the analyzer's transmission is in the Malus law, not here).
    """

    pixel_mm: float = 0.05
    sensor_pixel_um: float = 3.45
    f_number: float = 8.0
    transmission: float = 0.9

    def __post_init__(self) -> None:
        _finite("optics.pixel_mm", self.pixel_mm, lo=0.0, lo_open=True)
        _finite("optics.sensor_pixel_um", self.sensor_pixel_um, lo=0.0, lo_open=True)
        _finite("optics.f_number", self.f_number, lo=0.5)
        _finite("optics.transmission", self.transmission, lo=0.0, hi=1.0, lo_open=True)

    @property
    def magnification(self) -> float:
        """Lateral magnification m (sensor pitch over sample-plane footprint)."""
        return self.sensor_pixel_um * 1e-3 / self.pixel_mm

    def exitance_to_pixel_mm2(self) -> float:
        """Photon rate at one pixel per unit Lambertian exitance of the sample, in mm^2.

        Camera equation (e.g. Jähne, *Digital Image Processing*, 6th ed., §6.4): sensor irradiance
        E_s = pi L tau / (4 N^2 (1 + m)^2) for scene radiance L; a Lambertian exitance M has L = M / pi,
        so the pixel (area a_s) receives M * a_s * tau / (4 N^2 (1 + m)^2).
        """
        a_s = (self.sensor_pixel_um * 1e-3) ** 2
        return a_s * self.transmission / (4.0 * self.f_number**2 * (1.0 + self.magnification) ** 2)


# ----------------------------------------------------------------------------------------------------------
# Light, analyzer, laser lines
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LightConfig:
    """The broadband illuminator: direction, polarization, flux.

    Parameters
    ----------
    incidence_deg : float
        Angle of the illumination from the sample normal (the paper's 45 degrees).
    azimuth_deg : float
        Azimuth of the direction towards the lamp, from the image +x axis (columns) towards +y (rows).
    polarization : str
        Only "P" (linear, in the plane of incidence) is modelled.
    photon_irradiance : float
        Photons s^-1 mm^-2 on a plane perpendicular to the beam, summed over the bands.
        The default makes a white reference (reflectance 0.99) through a parallel analyzer reach about 60 %
        of full scale in the G channel at ``nominal_exposure_s`` with the default optics and sensor:
        0.6 * (4095 - 240) * 5 e- = 11565 e- = E_G * cos45 * 0.99 * 1/2 * 3.662e-8 mm^2 * 0.60 * 0.01 s
        -> E_G = 1.50e14, and E = E_G * 2.7 / 1.0 = 4.05e14 over the three bands (weights below; about
        0.15 mW/mm^2 of visible light).
    spectral_weights : (3,) float
        Relative flux in the R, G, B bands (band photon irradiance = weight * photon_irradiance / sum).
        Stated as weights, G = 1, for a neutral-white LED: (0.9, 1.0, 0.8).
    nominal_exposure_s : float
        The exposure the flux was chosen for (documentation and tests; not used by the renderer).
    off_while_laser : bool
        If True the lamp is interlocked off while any laser line emits; by default the lamp follows
        ``World.set_illumination`` alone (the operator switches it off for spot frames).
    """

    incidence_deg: float = 45.0
    azimuth_deg: float = 0.0
    polarization: str = "P"
    photon_irradiance: float = 4.05e14
    spectral_weights: RGB = (0.9, 1.0, 0.8)
    nominal_exposure_s: float = 0.01
    off_while_laser: bool = False

    def __post_init__(self) -> None:
        _finite("light.incidence_deg", self.incidence_deg, lo=0.0, hi=80.0)
        _finite("light.azimuth_deg", self.azimuth_deg, lo=-360.0, hi=360.0)
        if self.polarization != "P":
            raise ConfigError(f"light.polarization {self.polarization!r} is not modelled; use 'P'")
        _finite("light.photon_irradiance", self.photon_irradiance, lo=0.0)
        _rgb("light.spectral_weights", self.spectral_weights, lo=0.0)
        if sum(self.spectral_weights) <= 0:
            raise ConfigError("light.spectral_weights must not all be zero")
        _finite("light.nominal_exposure_s", self.nominal_exposure_s, lo=0.0, lo_open=True)

    def band_irradiance(self) -> RGB:
        """Photon irradiance per band (R, G, B), photons s^-1 mm^-2 perpendicular to the beam."""
        s = sum(self.spectral_weights)
        r, g, b = (self.photon_irradiance * w / s for w in self.spectral_weights)
        return (r, g, b)

    def direction(self) -> tuple[float, float, float]:
        """Unit vector from the sample towards the lamp, (x, y, z) with z towards the camera."""
        t, p = math.radians(self.incidence_deg), math.radians(self.azimuth_deg)
        return (math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t))


@dataclass(frozen=True)
class AnalyzerConfig:
    """The analyzer (linear polarizer) in front of the camera, on the rotator ``rotator_key``.

    Parameters
    ----------
    extinction_ratio : float
        eps: the fraction of the polarized (specular) light passed when crossed, in [0, 1).
    offset_deg : float
        True mechanical rotator angle of the parallel position (what a polarizer calibration must find).
    rotator_key : str
        Key of the rotator in ``World.state.rotators``.
    """

    extinction_ratio: float = 1e-3
    offset_deg: float = 12.3
    rotator_key: str = ANALYZER_KEY

    def __post_init__(self) -> None:
        _finite("analyzer.extinction_ratio", self.extinction_ratio, lo=0.0, hi=0.5)
        _finite("analyzer.offset_deg", self.offset_deg, lo=-360.0, hi=360.0)
        if not self.rotator_key:
            raise ConfigError("analyzer.rotator_key must be a non-empty string")


@dataclass(frozen=True)
class LaserLineConfig:
    """One laser line (wavelength) that makes the PSF spot.

    Parameters
    ----------
    name : str
        Line name, as used by ``World.set_laser(name, ...)``.
    wavelength_nm : float
        Wavelength; sets the photon energy (photons per mW).
    waist_mm : float
        1/e^2 intensity radius of the Gaussian beam on the sample.
    channel_qe : (3,) float
        Quantum efficiency of the R, G, B pixels at this wavelength (electrons per photon), read off
        typical CMOS colour-sensor QE curves (an assumption, not a datasheet): e.g. 635 nm excites mostly R.
    psf_channel : int
        The camera channel (0 = R, 1 = G, 2 = B) whose optical coefficients describe the sample's PSF at
        this wavelength.
    spot_mm : (2,) float
        Default spot centre on the sample plane, mm from the optical axis (x along columns, y along rows).
    incidence_deg, azimuth_deg : float
        Direction the beam comes from (for its specular glint).
    """

    name: str
    wavelength_nm: float
    waist_mm: float = 0.05
    channel_qe: RGB = (0.45, 0.05, 0.02)
    psf_channel: int = 0
    spot_mm: tuple[float, float] = (0.0, 0.0)
    incidence_deg: float = 20.0
    azimuth_deg: float = 180.0

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("laser line name must be a non-empty string")
        _finite(f"lasers[{self.name}].wavelength_nm", self.wavelength_nm, lo=200.0, hi=2000.0)
        _finite(f"lasers[{self.name}].waist_mm", self.waist_mm, lo=0.0)
        _rgb(f"lasers[{self.name}].channel_qe", self.channel_qe, lo=0.0, hi=1.0)
        if self.psf_channel not in (0, 1, 2):
            raise ConfigError(f"lasers[{self.name}].psf_channel must be 0, 1 or 2, got {self.psf_channel!r}")
        if not isinstance(self.spot_mm, tuple) or len(self.spot_mm) != 2:
            raise ConfigError(f"lasers[{self.name}].spot_mm must be (x, y) in mm, got {self.spot_mm!r}")
        for v in self.spot_mm:
            _finite(f"lasers[{self.name}].spot_mm", v)
        _finite(f"lasers[{self.name}].incidence_deg", self.incidence_deg, lo=0.0, hi=80.0)
        _finite(f"lasers[{self.name}].azimuth_deg", self.azimuth_deg, lo=-360.0, hi=360.0)

    def photons_per_mw_s(self) -> float:
        """Photons per second in 1 mW: 1e-3 W * lambda / (h c)."""
        h, c = 6.62607015e-34, 299792458.0  # SI 2019 exact values
        return 1e-3 * self.wavelength_nm * 1e-9 / (h * c)


# ----------------------------------------------------------------------------------------------------------
# Samples
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GrooveConfig:
    """One wrinkle-like cut in a surface: a groove of parabolic cross-section along a gently bent line.

    Parameters
    ----------
    x_mm, y_mm : float
        Centre of the groove on the sample plane.
    angle_deg : float
        Direction of the groove's axis from +x.
    length_mm : float
        Length along the axis (the depth tapers to zero over the last width at each end).
    width_mm : float
        Full width at the surface.
    depth_mm : float
        Depth at the axis (positive = into the sample).
    bend_mm : float
        Sagitta of the arc the axis follows (0 = straight).
    """

    x_mm: float
    y_mm: float
    angle_deg: float
    length_mm: float
    width_mm: float
    depth_mm: float
    bend_mm: float = 0.0

    def __post_init__(self) -> None:
        for nm in ("x_mm", "y_mm", "angle_deg", "bend_mm"):
            _finite(f"groove.{nm}", getattr(self, nm))
        for nm in ("length_mm", "width_mm"):
            _finite(f"groove.{nm}", getattr(self, nm), lo=0.0, lo_open=True)
        _finite("groove.depth_mm", self.depth_mm, lo=0.0)


@dataclass(frozen=True)
class SurfaceConfig:
    """A sample's surface: a smooth base shape plus wrinkle-like cuts.

    Parameters
    ----------
    dome_mm : (3,) float
        Semi-axes (a_x, a_y, c) of an ellipsoidal cap z = c sqrt(1 - x^2/a_x^2 - y^2/a_y^2) - c, a
        face-like (cheek) surface; c = 0: flat.
    undulation_mm : float
        Amplitude of a gentle cosine undulation on top of the dome (0: none).
    undulation_period_mm : float
        Its period.
    grooves : tuple of GrooveConfig
        The cuts.
    roughness : float
        Beckmann r.m.s. slope m of the microfacets (specular lobe width).
    """

    dome_mm: RGB = (0.0, 0.0, 0.0)
    undulation_mm: float = 0.0
    undulation_period_mm: float = 10.0
    grooves: tuple[GrooveConfig, ...] = ()
    roughness: float = 0.3

    def __post_init__(self) -> None:
        _rgb("surface.dome_mm", self.dome_mm, lo=0.0)
        if self.dome_mm[2] > 0 and (self.dome_mm[0] <= 0 or self.dome_mm[1] <= 0):
            raise ConfigError("surface.dome_mm: the semi-axes a_x, a_y must be > 0 when the height c > 0")
        _finite("surface.undulation_mm", self.undulation_mm, lo=0.0)
        _finite("surface.undulation_period_mm", self.undulation_period_mm, lo=0.0, lo_open=True)
        _finite("surface.roughness", self.roughness, lo=0.01, hi=1.0)
        for g in self.grooves:
            if not isinstance(g, GrooveConfig):
                raise ConfigError(f"surface.grooves must hold GrooveConfig objects, got {g!r}")


@dataclass(frozen=True)
class SkinConfig:
    """Pigment maps of a skin sample, in the density units of the model d = c_M b_M + c_H b_H + c_S 1.

    Melanin (epidermis) is a base level plus sparse pigmented spots (freckle-like Gaussian blobs at Poisson
    positions with exponential amplitudes): a skewed, non-Gaussian map. Hemoglobin (dermis) is log-normal:
    a base level times exp(sigma z - sigma^2/2) for a smooth Gaussian random field z of correlation length
    ``hemoglobin_scale_mm``. The two maps are drawn from independent seeded streams.

    Parameters
    ----------
    b_melanin, b_hemoglobin : (3,) float
        Unit density vectors (RGB); defaults are the Chiba group's public defaults (docs/physics.md §2).
    melanin_base : float
        Melanin density everywhere.
    melanin_spot_density_per_mm2 : float
        Spots per mm^2.
    melanin_spot_radius_mm : float
        Gaussian sigma of one spot.
    melanin_spot_amplitude : float
        Mean peak density of a spot (exponentially distributed).
    hemoglobin_base : float
        Median hemoglobin density.
    hemoglobin_sigma : float
        Log-normal sigma of the hemoglobin map.
    hemoglobin_scale_mm : float
        Correlation length of the hemoglobin field.
    """

    b_melanin: RGB = DEFAULT_MELANIN_RGB
    b_hemoglobin: RGB = DEFAULT_HEMOGLOBIN_RGB
    melanin_base: float = 0.25
    melanin_spot_density_per_mm2: float = 0.4
    melanin_spot_radius_mm: float = 0.35
    melanin_spot_amplitude: float = 0.3
    hemoglobin_base: float = 0.2
    hemoglobin_sigma: float = 0.6
    hemoglobin_scale_mm: float = 1.2

    def __post_init__(self) -> None:
        for nm in ("b_melanin", "b_hemoglobin"):
            v = getattr(self, nm)
            _rgb(f"skin.{nm}", v, lo=0.0)
            norm = math.sqrt(sum(x * x for x in v))
            if abs(norm - 1.0) > 1e-3:
                raise ConfigError(f"skin.{nm} must be a unit vector (norm {norm:.4f}); normalize it")
        for nm in ("melanin_base", "melanin_spot_density_per_mm2", "melanin_spot_amplitude",
                   "hemoglobin_base", "hemoglobin_sigma"):
            _finite(f"skin.{nm}", getattr(self, nm), lo=0.0)
        for nm in ("melanin_spot_radius_mm", "hemoglobin_scale_mm"):
            _finite(f"skin.{nm}", getattr(self, nm), lo=0.0, lo_open=True)


SAMPLE_KINDS = ("phantom", "skin", "white", "dark")


@dataclass(frozen=True)
class SampleConfig:
    """One sample that can be put in view.

    Parameters
    ----------
    id : str
        Sample id (``World.set_sample(id)``).
    kind : str
        "phantom" (homogeneous turbid slab), "skin", "white" (Lambertian reference, no subsurface blur) or
        "dark" (lens cap / light trap: no light reaches the sensor).
    mua, musp : (3,) float
        Absorption and reduced scattering coefficients per band, 1/mm (phantom and skin dermis).
    g : float
        Scattering anisotropy (recorded for Monte Carlo ground truth; the diffusion models use musp only).
    n : float
        Refractive index of the sample (ambient 1).
    reflectance : (3,) float
        Lambertian reflectance of a "white" sample.
    specular : bool
        Whether the surface has a Fresnel specular lobe (False for a matte reference).
    polarized_fraction : float
        Fraction of the subsurface light that leaves through short, shallow paths and keeps the
        illumination's polarization (docs/physics.md §1: light scattered just below the surface keeps part of its
        polarization, so PP - PS holds some of it). Rendered in the short-path limit: unblurred, polarized.
        0 (default): the subsurface light is fully depolarized.
    concentration_pct : float or None
        Foundation loading of a phantom, percent by weight.
    psf_model : str
        Name of the :mod:`labrig.analysis.psf_models` model that renders the subsurface PSF.
    psf_theta : tuple of (R, G, B) parameter tuples, or None
        That model's parameters per band; None: (mua, musp) per band for the "dipole" model.
    surface : SurfaceConfig
    skin : SkinConfig or None
        Pigment maps (kind "skin" only).
    description : str
    """

    id: str
    kind: str
    mua: RGB = (0.01, 0.01, 0.01)
    musp: RGB = (1.0, 1.0, 1.0)
    g: float = 0.8
    n: float = 1.4
    reflectance: RGB = (0.99, 0.99, 0.99)
    specular: bool = True
    polarized_fraction: float = 0.0
    concentration_pct: float | None = None
    psf_model: str = "dipole"
    psf_theta: tuple[tuple[float, ...], ...] | None = None
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    skin: SkinConfig | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if not self.id:
            raise ConfigError("sample id must be a non-empty string")
        if self.kind not in SAMPLE_KINDS:
            raise ConfigError(f"samples[{self.id}].kind {self.kind!r} is unknown; use one of {SAMPLE_KINDS}")
        _rgb(f"samples[{self.id}].mua", self.mua, lo=0.0)
        _rgb(f"samples[{self.id}].musp", self.musp, lo=0.0, lo_open=True)
        _rgb(f"samples[{self.id}].reflectance", self.reflectance, lo=0.0, hi=1.0)
        _finite(f"samples[{self.id}].g", self.g, lo=-1.0, hi=1.0)
        _finite(f"samples[{self.id}].n", self.n, lo=1.0, hi=3.0)
        _finite(f"samples[{self.id}].polarized_fraction", self.polarized_fraction, lo=0.0, hi=0.99)
        if self.concentration_pct is not None:
            _finite(f"samples[{self.id}].concentration_pct", self.concentration_pct, lo=0.0, hi=100.0)
        if self.psf_theta is not None:
            if len(self.psf_theta) != 3:
                raise ConfigError(f"samples[{self.id}].psf_theta must hold one parameter tuple per band (3)")
            for t in self.psf_theta:
                for v in t:
                    _finite(f"samples[{self.id}].psf_theta", v)
        elif self.psf_model != "dipole" and self.kind in ("phantom", "skin"):
            raise ConfigError(f"samples[{self.id}]: psf_model {self.psf_model!r} needs psf_theta "
                              "(only 'dipole' derives its parameters from mua and musp)")
        if self.kind == "skin" and self.skin is None:
            raise ConfigError(f"samples[{self.id}]: kind 'skin' needs a SkinConfig in .skin")

    def theta(self) -> tuple[tuple[float, ...], ...]:
        """The PSF model parameters per band (R, G, B)."""
        if self.psf_theta is not None:
            return self.psf_theta
        return tuple((float(a), float(s)) for a, s in zip(self.mua, self.musp, strict=True))

    @property
    def subsurface(self) -> bool:
        """Whether this sample scatters light below its surface (phantom, skin)."""
        return self.kind in ("phantom", "skin")


@dataclass(frozen=True)
class RenderConfig:
    """What the renderer may skip, as fractions of the per-pixel noise floor.

    Parameters
    ----------
    skip_floor_sigma : float
        A term whose largest per-pixel contribution is below this many sigma of the noise floor
        sqrt(read_noise^2 + dark electrons) is skipped (crossed-analyzer specular), and the laser spot is
        rendered only where it exceeds this many sigma.
    cache_mb : float
        Memory the render cache (irradiance, transfers, diffuse and specular images) may hold, MiB; least
        recently used entries are dropped beyond it (a 2048 x 1536 sample holds about 100 MiB).
    """

    skip_floor_sigma: float = 0.01
    cache_mb: float = 1024.0

    def __post_init__(self) -> None:
        _finite("render.skip_floor_sigma", self.skip_floor_sigma, lo=0.0)
        _finite("render.cache_mb", self.cache_mb, lo=0.0)


def _default_lasers() -> tuple[LaserLineConfig, ...]:
    return (
        LaserLineConfig("red", 635.0, channel_qe=(0.45, 0.05, 0.02), psf_channel=0),
        LaserLineConfig("green", 532.0, channel_qe=(0.04, 0.62, 0.10), psf_channel=1),
        LaserLineConfig("blue", 450.0, channel_qe=(0.02, 0.08, 0.52), psf_channel=2),
    )


def _default_samples() -> tuple[SampleConfig, ...]:
    from labrig.sim.samples import default_samples

    return default_samples()


@dataclass(frozen=True)
class WorldConfig:
    """Every parameter of the simulated world, frozen and seeded.

    Parameters
    ----------
    seed : int
        Root seed: frame ``i`` draws its noise from ``SeedSequence([seed, i])``; sample textures from
        ``SeedSequence([seed, crc32(sample id), stream])``.
    sensor, optics, light, analyzer, render : the parts.
    lasers : tuple of LaserLineConfig
    samples : tuple of SampleConfig
    """

    seed: int = 20261213
    sensor: SensorConfig = field(default_factory=SensorConfig)
    optics: OpticsConfig = field(default_factory=OpticsConfig)
    light: LightConfig = field(default_factory=LightConfig)
    analyzer: AnalyzerConfig = field(default_factory=AnalyzerConfig)
    lasers: tuple[LaserLineConfig, ...] = field(default_factory=_default_lasers)
    samples: tuple[SampleConfig, ...] = field(default_factory=_default_samples)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be an integer >= 0, got {self.seed!r}")
        for nm, items, key in (("samples", self.samples, "id"), ("lasers", self.lasers, "name")):
            ids = [getattr(s, key) for s in items]
            dup = {i for i in ids if ids.count(i) > 1}
            if dup:
                raise ConfigError(f"{nm}: duplicate {key}s {sorted(dup)}; give each a unique {key}")

    # -- lookups ----------------------------------------------------------------------------------------
    def sample_ids(self) -> tuple[str, ...]:
        """Ids of the samples that can be put in view."""
        return tuple(s.id for s in self.samples)

    def sample(self, sample_id: str) -> SampleConfig:
        """The sample with ``sample_id``."""
        for s in self.samples:
            if s.id == sample_id:
                return s
        raise ConfigError(f"unknown simulated sample {sample_id!r}; the world has {list(self.sample_ids())}")

    def laser_names(self) -> tuple[str, ...]:
        return tuple(line.name for line in self.lasers)

    def laser(self, name: str) -> LaserLineConfig:
        """The laser line called ``name``."""
        for line in self.lasers:
            if line.name == name:
                return line
        raise ConfigError(f"unknown laser line {name!r}; the world has {list(self.laser_names())}")

    def replace(self, **changes: Any) -> WorldConfig:
        """A copy with some top-level parts replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    # -- serialization ----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A plain, JSON/TOML-able dict (tuples become lists); :meth:`from_dict` inverts it."""
        return _to_plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldConfig:
        """Build a config from :meth:`to_dict` output; missing keys take their defaults.

        Raises
        ------
        ConfigError
            For an unknown key, a value of the wrong type, or a value out of range.
        """
        if not isinstance(data, dict):
            raise ConfigError(f"WorldConfig.from_dict needs a dict, got {type(data).__name__}")
        return _build(cls, data, "world")

    def to_toml(self) -> str:
        """TOML text of :meth:`to_dict` (keys with value None are left out: they take their defaults)."""
        lines: list[str] = ["# labrig simulated world configuration (labrig.sim.config.WorldConfig)"]
        _emit_table(self.to_dict(), "", lines)
        return "\n".join(lines) + "\n"

    @classmethod
    def from_toml(cls, text: str) -> WorldConfig:
        """Parse :meth:`to_toml` text."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"world configuration is not valid TOML: {err}", source="world TOML") from None
        return cls.from_dict(data)

    def digest(self) -> str:
        """SHA-256 (hex) of :meth:`to_toml`: names this exact configuration in frame metadata."""
        return hashlib.sha256(self.to_toml().encode()).hexdigest()


# ----------------------------------------------------------------------------------------------------------
# plain-dict and TOML helpers
# ----------------------------------------------------------------------------------------------------------
def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_to_plain(v) for v in obj]
    return obj


def _convert(value: Any, hint: Any, path: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(value, inner, path)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{path} must be a table, got {value!r}")
        return _build(hint, value, path)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path} must have {len(args)} elements, got {len(value)}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: cannot convert {value!r} to {hint!r}")  # pragma: no cover


def _build(cls: Any, data: dict[str, Any], path: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}; known keys are {sorted(names)}")
    kwargs = {k: _convert(v, hints[k], f"{path}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ConfigError(f"{path}: {err}") from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ConfigError(f"cannot write the non-finite number {v!r} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {v!r} to TOML")  # pragma: no cover


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def _emit_table(d: dict[str, Any], prefix: str, lines: list[str]) -> None:
    for k, v in d.items():
        if v is None or isinstance(v, dict) or _is_table_array(v):
            continue
        lines.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"\n[{prefix}{k}]")
            _emit_table(v, f"{prefix}{k}.", lines)
    for k, v in d.items():
        if _is_table_array(v):
            for item in v:
                lines.append(f"\n[[{prefix}{k}]]")
                _emit_table(item, f"{prefix}{k}.", lines)
