"""The simulated instrument's parts of :class:`labrig.sim.config.WorldConfig`: sensor, optics, light, analyzer, laser lines.

Units as in :mod:`labrig.sim.config`: lengths in mm, angles in degrees, time in seconds, photon flux in photons
per second; colour order RGB.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from labrig.errors import ConfigError
from labrig.sim.config_values import RGB, check_finite, check_rgb

#: The analyzer's key on the simulated rotator bus (``World.set_rotator("analyzer", deg)``).
ANALYZER_KEY = "analyzer"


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
        check_rgb("sensor.qe", self.qe, lo=0.0, hi=1.0, lo_open=True)
        for nm in ("full_well_e", "e_per_count", "exposure_min_s", "exposure_step_s", "gain_min",
                   "gain_step_db"):
            check_finite(f"sensor.{nm}", getattr(self, nm), lo=0.0, lo_open=True)
        for nm in ("read_noise_e", "dark_current_e_per_s", "vignetting", "prnu", "dsnu", "hot_pixel_factor"):
            check_finite(f"sensor.{nm}", getattr(self, nm), lo=0.0)
        if isinstance(self.black_level, bool) or not isinstance(self.black_level, int) \
                or not 0 <= self.black_level < self.white_level // 2:
            raise ConfigError(f"sensor.black_level must be an integer in [0, {self.white_level // 2}), "
                              f"got {self.black_level!r}")
        check_finite("sensor.hot_pixel_fraction", self.hot_pixel_fraction, lo=0.0, hi=1.0)
        check_finite("sensor.prnu", self.prnu, lo=0.0, hi=0.5)
        if not self.exposure_max_s > self.exposure_min_s:
            raise ConfigError("sensor.exposure_max_s must exceed sensor.exposure_min_s")
        check_finite("sensor.gain_max", self.gain_max, lo=self.gain_min)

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
        check_finite("optics.pixel_mm", self.pixel_mm, lo=0.0, lo_open=True)
        check_finite("optics.sensor_pixel_um", self.sensor_pixel_um, lo=0.0, lo_open=True)
        check_finite("optics.f_number", self.f_number, lo=0.5)
        check_finite("optics.transmission", self.transmission, lo=0.0, hi=1.0, lo_open=True)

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
        check_finite("light.incidence_deg", self.incidence_deg, lo=0.0, hi=80.0)
        check_finite("light.azimuth_deg", self.azimuth_deg, lo=-360.0, hi=360.0)
        if self.polarization != "P":
            raise ConfigError(f"light.polarization {self.polarization!r} is not modelled; use 'P'")
        check_finite("light.photon_irradiance", self.photon_irradiance, lo=0.0)
        check_rgb("light.spectral_weights", self.spectral_weights, lo=0.0)
        if sum(self.spectral_weights) <= 0:
            raise ConfigError("light.spectral_weights must not all be zero")
        check_finite("light.nominal_exposure_s", self.nominal_exposure_s, lo=0.0, lo_open=True)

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
        check_finite("analyzer.extinction_ratio", self.extinction_ratio, lo=0.0, hi=0.5)
        check_finite("analyzer.offset_deg", self.offset_deg, lo=-360.0, hi=360.0)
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
        check_finite(f"lasers[{self.name}].wavelength_nm", self.wavelength_nm, lo=200.0, hi=2000.0)
        check_finite(f"lasers[{self.name}].waist_mm", self.waist_mm, lo=0.0)
        check_rgb(f"lasers[{self.name}].channel_qe", self.channel_qe, lo=0.0, hi=1.0)
        if self.psf_channel not in (0, 1, 2):
            raise ConfigError(f"lasers[{self.name}].psf_channel must be 0, 1 or 2, got {self.psf_channel!r}")
        if not isinstance(self.spot_mm, tuple) or len(self.spot_mm) != 2:
            raise ConfigError(f"lasers[{self.name}].spot_mm must be (x, y) in mm, got {self.spot_mm!r}")
        for v in self.spot_mm:
            check_finite(f"lasers[{self.name}].spot_mm", v)
        check_finite(f"lasers[{self.name}].incidence_deg", self.incidence_deg, lo=0.0, hi=80.0)
        check_finite(f"lasers[{self.name}].azimuth_deg", self.azimuth_deg, lo=-360.0, hi=360.0)

    def photons_per_mw_s(self) -> float:
        """Photons per second in 1 mW: 1e-3 W * lambda / (h c)."""
        h, c = 6.62607015e-34, 299792458.0  # SI 2019 exact values
        return 1e-3 * self.wavelength_nm * 1e-9 / (h * c)
