"""The one simulated world every simulated device acts on.

Rotator simulators set the analyzer angle, laser simulators switch lines and set power, the sample
changer puts a sample in view; the simulated camera renders what the sample looks like in that state
(:mod:`labrig.sim.render`). Worlds are registered by name so that a simulated device opened from a URL
(``sim://elliptec?world=default``) finds the world it belongs to.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from labrig.sim.clock import SimClock

if TYPE_CHECKING:
    from labrig.sim.config import WorldConfig


@dataclass
class LaserState:
    """State of one laser line in the world."""

    on: bool = False
    power_mw: float = 0.0
    spot_mm: tuple[float, float] = (0.0, 0.0)  # spot centre on the sample plane, mm from the optical axis


@dataclass
class WorldState:
    rotators: dict[str, float] = field(default_factory=dict)  # rotator key -> mechanical angle, degrees
    lasers: dict[str, LaserState] = field(default_factory=dict)  # laser line name -> state
    sample: str = "white"  # id of the sample in view (see WorldConfig.samples)
    lens_cap: bool = False  # True for dark frames taken with the cap on: the camera sees no light at all
    illumination: bool = True  # the 45-degree polarized lamp; off for laser-spot (PSF) frames and their darks
    # Pressure blanching (the hemoglobin-reference protocol); the defaults leave every frame as before.
    blood_volume: float = 1.0  # multiplier on a skin sample's hemoglobin density (a pressed slide: < 1)
    glass: bool = False  # a glass slide lies on the sample: a uniform neutral attenuation (config_sample)
    shift_px: tuple[int, int] = (0, 0)  # the subject's move (rows, columns), sensor pixels, whole Bayer tiles


class World:
    """Shared mutable state of the simulated rig, over a frozen, seeded :class:`WorldConfig`."""

    def __init__(self, config: WorldConfig | None = None, *, clock: SimClock | None = None) -> None:
        if config is None:
            from labrig.sim.config import WorldConfig

            config = WorldConfig()
        self.config = config
        self.clock = clock or SimClock(instant=True)
        self.state = WorldState()
        self.lock = threading.RLock()
        self.frames_rendered = 0
        self.cache: dict[Any, Any] = {}  # render caches (irradiance, kernels), keyed by what they depend on

    # -- actions of the simulated devices -------------------------------------------------------------
    def set_rotator(self, key: str, deg: float) -> None:
        with self.lock:
            self.state.rotators[key] = float(deg)

    def rotator(self, key: str) -> float:
        with self.lock:
            return self.state.rotators.get(key, 0.0)

    def _laser_state(self, line: str) -> LaserState:
        """The state of ``line``, created (off, 0 mW, at the configured default spot) on first use."""
        st = self.state.lasers.get(line)
        if st is None:
            spot = (0.0, 0.0)
            if line in self.config.laser_names():
                spot = self.config.laser(line).spot_mm
            st = self.state.lasers[line] = LaserState(spot_mm=spot)
        return st

    def laser(self, line: str) -> LaserState:
        with self.lock:
            return self._laser_state(line)

    def set_laser(self, line: str, *, on: bool | None = None, power_mw: float | None = None,
                  spot_mm: tuple[float, float] | None = None) -> None:
        with self.lock:
            st = self._laser_state(line)
            if on is not None:
                st.on = bool(on)
            if power_mw is not None:
                st.power_mw = float(power_mw)
            if spot_mm is not None:
                st.spot_mm = (float(spot_mm[0]), float(spot_mm[1]))

    def set_illumination(self, on: bool) -> None:
        """Switch the polarized 45-degree illumination (render_frame leaves it out when off)."""
        with self.lock:
            self.state.illumination = bool(on)

    def set_lens_cap(self, on: bool) -> None:
        """Put the lens cap on (render_frame: no light reaches the sensor, only dark current and noise)."""
        with self.lock:
            self.state.lens_cap = bool(on)

    def set_blood_volume(self, volume: float) -> None:
        """The skin's blood volume as a multiplier on its hemoglobin density (1: as configured; a glass slide
        pressed on the skin: about 0.3). Validated by :func:`labrig.sim.config_sample.check_blood_volume`."""
        from labrig.sim.config_sample import check_blood_volume

        v = check_blood_volume(volume)
        with self.lock:
            self.state.blood_volume = v

    def set_glass(self, on: bool) -> None:
        """Lay a glass slide on the sample (render: every light path through it is attenuated by
        :data:`labrig.sim.config_sample.GLASS_TRANSMISSION`, the same in every band)."""
        with self.lock:
            self.state.glass = bool(on)

    def set_subject_shift(self, rows: int, cols: int) -> None:
        """Move the subject by (rows, cols) sensor pixels (even: whole Bayer tiles, so colours stay on their
        sites); the render shifts the scene, wrapping at the edges."""
        from labrig.sim.config_sample import check_shift

        r, c = check_shift(rows, cols, self.config.sensor.shape)
        with self.lock:
            self.state.shift_px = (r, c)

    def press_glass(self, on: bool) -> None:
        """The simulated operator's pressure blanching (:class:`labrig.protocols.WorldOperator`): a clear slide
        pressed on the sample empties most of the skin's superficial blood (blood volume
        :data:`~labrig.sim.config_sample.PRESSED_BLOOD_VOLUME`) and attenuates the light, and the subject moves
        by :data:`~labrig.sim.config_sample.PRESS_SHIFT_PX`; lifting it brings the blood back (volume 1) and the
        subject stays where it moved."""
        from labrig.sim.config_sample import PRESS_SHIFT_PX, PRESSED_BLOOD_VOLUME

        with self.lock:
            self.set_glass(on)
            self.set_blood_volume(PRESSED_BLOOD_VOLUME if on else 1.0)
            if on:
                self.set_subject_shift(*PRESS_SHIFT_PX)

    def set_sample(self, sample_id: str) -> None:
        with self.lock:
            if sample_id not in self.config.sample_ids():
                from labrig.errors import ConfigError

                raise ConfigError(
                    f"unknown simulated sample {sample_id!r}; the world has {sorted(self.config.sample_ids())}"
                )
            self.state.sample = sample_id

    def next_frame_index(self) -> int:
        """Claim the next frame index (the frame's noise stream, see :func:`labrig.sim.render.frame_rng`)."""
        with self.lock:
            i = self.frames_rendered
            self.frames_rendered += 1
            return i


_WORLDS: dict[str, World] = {}
_WORLDS_LOCK = threading.Lock()


def register_world(name: str, world: World) -> World:
    with _WORLDS_LOCK:
        _WORLDS[name] = world
    return world


def get_world(name: str = "default") -> World:
    """The world registered under ``name``; ``"default"`` is created on first use."""
    with _WORLDS_LOCK:
        if name not in _WORLDS:
            if name != "default":
                from labrig.errors import ConfigError

                raise ConfigError(f"no simulated world named {name!r}; registered: {sorted(_WORLDS)}")
            _WORLDS[name] = World()
        return _WORLDS[name]


def drop_world(name: str) -> None:
    with _WORLDS_LOCK:
        _WORLDS.pop(name, None)
