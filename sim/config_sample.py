"""The samples of :class:`labrig.sim.config.WorldConfig`: surface shape and cuts, skin pigment maps, optical coefficients."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from labrig.errors import ConfigError
from labrig.sim.config_values import RGB, check_finite, check_rgb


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
            check_finite(f"groove.{nm}", getattr(self, nm))
        for nm in ("length_mm", "width_mm"):
            check_finite(f"groove.{nm}", getattr(self, nm), lo=0.0, lo_open=True)
        check_finite("groove.depth_mm", self.depth_mm, lo=0.0)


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
        check_rgb("surface.dome_mm", self.dome_mm, lo=0.0)
        if self.dome_mm[2] > 0 and (self.dome_mm[0] <= 0 or self.dome_mm[1] <= 0):
            raise ConfigError("surface.dome_mm: the semi-axes a_x, a_y must be > 0 when the height c > 0")
        check_finite("surface.undulation_mm", self.undulation_mm, lo=0.0)
        check_finite("surface.undulation_period_mm", self.undulation_period_mm, lo=0.0, lo_open=True)
        check_finite("surface.roughness", self.roughness, lo=0.01, hi=1.0)
        for g in self.grooves:
            if not isinstance(g, GrooveConfig):
                raise ConfigError(f"surface.grooves must hold GrooveConfig objects, got {g!r}")


#: The simulated skin's pigment vectors (unit, RGB): the published defaults turned by 6 degrees, melanin
#: within the skin plane away from hemoglobin, hemoglobin out of that plane (so 28.3 degrees apart instead of
#: 22.3). A real camera's vectors differ from the published ones by its spectral sensitivities.
WORLD_MELANIN_RGB = (0.4353, 0.2577, 0.8626)
WORLD_HEMOGLOBIN_RGB = (0.2049, 0.6730, 0.7107)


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
        Unit density vectors (RGB). The world's own (:data:`WORLD_MELANIN_RGB`, :data:`WORLD_HEMOGLOBIN_RGB`)
        are 6 degrees from the published defaults the method falls back to (docs/physics.md §2), so that a
        separation that falls back shows as an error instead of matching the truth by construction.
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

    b_melanin: RGB = WORLD_MELANIN_RGB
    b_hemoglobin: RGB = WORLD_HEMOGLOBIN_RGB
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
            check_rgb(f"skin.{nm}", v, lo=0.0)
            norm = math.sqrt(sum(x * x for x in v))
            if abs(norm - 1.0) > 1e-3:
                raise ConfigError(f"skin.{nm} must be a unit vector (norm {norm:.4f}); normalize it")
        for nm in ("melanin_base", "melanin_spot_density_per_mm2", "melanin_spot_amplitude",
                   "hemoglobin_base", "hemoglobin_sigma"):
            check_finite(f"skin.{nm}", getattr(self, nm), lo=0.0)
        for nm in ("melanin_spot_radius_mm", "hemoglobin_scale_mm"):
            check_finite(f"skin.{nm}", getattr(self, nm), lo=0.0, lo_open=True)


SAMPLE_KINDS = ("phantom", "skin", "white", "dark")

#: The simulated blood volume (a multiplier on the skin's hemoglobin density) accepts 0 (all blood pressed out)
#: to this (a congested site holds at most a few times its resting blood).
MAX_BLOOD_VOLUME = 5.0
#: Blood volume left under a glass slide pressed firmly on the skin (pressure blanching empties most of the
#: superficial plexus; the rest stays in deeper vessels the pressure does not close).
PRESSED_BLOOD_VOLUME = 0.3
#: Transmission of a clear glass slide lying on the sample, for the light in and out together, the same in every
#: band: a flat density -ln(0.92) = 0.083 on all channels. The lamp's mirror reflection from the flat glass
#: leaves at 45 degrees and misses the camera (normal view), so the glass adds no light of its own.
GLASS_TRANSMISSION = 0.92
#: The subject's move between two captures of the simulated rig (hemoglobin-reference protocol), sensor pixels.
PRESS_SHIFT_PX = (4, -6)


def check_blood_volume(volume: float) -> float:
    """A simulated blood volume: a finite number in 0..MAX_BLOOD_VOLUME (1: as configured)."""
    check_finite("blood_volume (1: as configured)", volume, lo=0.0, hi=MAX_BLOOD_VOLUME)
    return float(volume)


def check_shift(rows: int, cols: int, shape: tuple[int, int]) -> tuple[int, int]:
    """A subject's move in sensor pixels: even integers (whole Bayer tiles), each under a quarter of the frame."""
    for name, v, n in (("rows", rows, shape[0]), ("cols", cols, shape[1])):
        if isinstance(v, bool) or not isinstance(v, int) or v % 2 or abs(v) >= n // 4:
            raise ConfigError(f"subject shift {name} = {v!r} must be an even integer (whole Bayer tiles) of "
                              f"magnitude under {n // 4} px (a quarter of the frame)")
    return int(rows), int(cols)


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
        check_rgb(f"samples[{self.id}].mua", self.mua, lo=0.0)
        check_rgb(f"samples[{self.id}].musp", self.musp, lo=0.0, lo_open=True)
        check_rgb(f"samples[{self.id}].reflectance", self.reflectance, lo=0.0, hi=1.0)
        check_finite(f"samples[{self.id}].g", self.g, lo=-1.0, hi=1.0)
        check_finite(f"samples[{self.id}].n", self.n, lo=1.0, hi=3.0)
        check_finite(f"samples[{self.id}].polarized_fraction", self.polarized_fraction, lo=0.0, hi=0.99)
        if self.concentration_pct is not None:
            check_finite(f"samples[{self.id}].concentration_pct", self.concentration_pct, lo=0.0, hi=100.0)
        if self.psf_theta is not None:
            if len(self.psf_theta) != 3:
                raise ConfigError(f"samples[{self.id}].psf_theta must hold one parameter tuple per band (3)")
            for t in self.psf_theta:
                for v in t:
                    check_finite(f"samples[{self.id}].psf_theta", v)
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
