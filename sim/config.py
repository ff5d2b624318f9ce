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
  M * :meth:`OpticsConfig.exitance_to_pixel_mm2` (the camera equation).
* The sensor turns the photon rate into electrons (quantum efficiency per band), adds noise and
  digitizes (:mod:`labrig.sim.sensor`).

The parts live in :mod:`labrig.sim.config_instrument` (sensor, optics, light, analyzer, laser lines) and
:mod:`labrig.sim.config_sample` (samples), the value checks and TOML conversion in
:mod:`labrig.sim.config_values`; this module holds the whole and re-exports the parts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import tomllib
from dataclasses import dataclass, field
from typing import Any

from labrig.errors import ConfigError
from labrig.sim.config_instrument import (
    ANALYZER_KEY,
    AnalyzerConfig,
    LaserLineConfig,
    LightConfig,
    OpticsConfig,
    SensorConfig,
)
from labrig.sim.config_sample import SAMPLE_KINDS, GrooveConfig, SampleConfig, SkinConfig, SurfaceConfig
from labrig.sim.config_values import RGB, check_finite, emit_toml_table, from_plain, to_plain

__all__ = [
    "ANALYZER_KEY", "RGB", "SAMPLE_KINDS", "AnalyzerConfig", "GrooveConfig", "LaserLineConfig", "LightConfig",
    "OpticsConfig", "RenderConfig", "SampleConfig", "SensorConfig", "SkinConfig", "SurfaceConfig", "WorldConfig",
]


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
    transport : {"exact", "dipole"}
        Subsurface transport of the laser spot and the face's blur: "exact" from labrig's Monte Carlo tables
        (the 'mc' model, labrig.analysis.psf_mc), or the diffusion dipole the fits used to see exactly.
    """

    skip_floor_sigma: float = 0.01
    cache_mb: float = 1024.0
    transport: str = "exact"

    def __post_init__(self) -> None:
        check_finite("render.skip_floor_sigma", self.skip_floor_sigma, lo=0.0)
        check_finite("render.cache_mb", self.cache_mb, lo=0.0)
        if self.transport not in ("exact", "dipole"):
            raise ConfigError(f"render.transport must be 'exact' or 'dipole', got {self.transport!r}")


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
        return to_plain(self)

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
        return from_plain(cls, data, "world")

    def to_toml(self) -> str:
        """TOML text of :meth:`to_dict` (keys with value None are left out: they take their defaults)."""
        lines: list[str] = ["# labrig simulated world configuration (labrig.sim.config.WorldConfig)"]
        emit_toml_table(self.to_dict(), "", lines)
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
