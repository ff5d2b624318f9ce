"""The simulated camera: a :class:`labrig.drivers.Camera` that renders the simulated world.

Exposure and gain behave as on a machine-vision camera: limits from the sensor configuration, exposure
rounded to the line-time quantum, gain rounded to the gain register's dB step; the value applied is
returned. An exposure takes ``exposure_s`` plus the read-out time on the world's clock. Frames can be
dropped on purpose (``dropped_frames`` or a fault plan with ``drop_frame`` rules): that capture raises
:class:`labrig.errors.DeviceTimeout` naming the camera, and the next capture succeeds. With a
``dng_folder`` every delivered frame is also written there as a DNG file (for the tethered-RAW driver).
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from labrig.drivers._base import Camera, DeviceIdentity, Frame
from labrig.errors import ConfigError, DeviceError, DeviceTimeout
from labrig.sim.dng import write_dng
from labrig.sim.faults import FaultPlan, get_plan
from labrig.sim.render import render_frame
from labrig.sim.world import World, get_world

FIRMWARE = "labrig-sim 1.0"
DRIVER = "sim-camera"


class SimCamera(Camera):
    """A camera over a simulated :class:`~labrig.sim.world.World`.

    Parameters
    ----------
    world : World
    name : str
        Device name in the rig (errors name it).
    serial : str
        Serial number reported by :meth:`identity` and written into DNGs.
    dng_folder : path, optional
        Also write each delivered frame as ``<serial>_<frame_index:06d>.dng`` there.
    dropped_frames : iterable of int
        Capture attempts (0-based, counted by this camera) that are lost.
    faults : FaultPlan, optional
        A plan whose ``drop_frame`` rules are checked once per capture (command ``"capture"``).
    readout_s : float
        Read-out time added to each exposure on the world clock.
    world_name : str
        Name of the world (for the port string).
    """

    def __init__(self, world: World, *, name: str = "camera", serial: str = "SIMCAM-0001",
                 dng_folder: str | os.PathLike[str] | None = None, dropped_frames: Iterable[int] = (),
                 faults: FaultPlan | None = None, readout_s: float = 0.02, world_name: str = "default") -> None:
        self.name = name
        self.world = world
        self.serial = str(serial)
        self.port = f"sim://camera?world={world_name}"
        self.dng_folder = None if dng_folder is None else Path(dng_folder)
        if self.dng_folder is not None and not self.dng_folder.is_dir():
            raise ConfigError(f"dng_folder {str(self.dng_folder)!r} is not a folder; create it first")
        drops = []
        for d in dropped_frames:
            if isinstance(d, bool) or not isinstance(d, int) or d < 0:
                raise ConfigError(f"dropped_frames must hold capture indices >= 0, got {d!r}")
            drops.append(d)
        self._drops = set(drops)
        self.faults = faults if faults is not None else FaultPlan()
        if not (math.isfinite(readout_s) and readout_s >= 0):
            raise ConfigError(f"readout_s must be >= 0 s, got {readout_s!r}")
        self.readout_s = float(readout_s)
        s = world.config.sensor
        self._exposure = self._quantize_exposure(world.config.light.nominal_exposure_s)
        self._gain = s.gain_min
        self._attempts = 0
        self._closed = False
        self._lock = threading.Lock()
        self.frames_delivered = 0

    # -- settings ---------------------------------------------------------------------------------------
    @property
    def exposure_range(self) -> tuple[float, float]:
        s = self.world.config.sensor
        return (s.exposure_min_s, s.exposure_max_s)

    @property
    def gain_range(self) -> tuple[float, float]:
        s = self.world.config.sensor
        return (s.gain_min, s.gain_max)

    def _quantize_exposure(self, seconds: float) -> float:
        s = self.world.config.sensor
        q = round(seconds / s.exposure_step_s) * s.exposure_step_s
        return float(min(max(q, s.exposure_min_s), s.exposure_max_s))

    def set_exposure(self, seconds: float) -> float:
        """Set the exposure (s); returns the applied value (rounded to the line-time quantum).

        Raises
        ------
        ConfigError
            If ``seconds`` is not finite or lies outside :attr:`exposure_range`.
        """
        lo, hi = self.exposure_range
        t = float(seconds)
        if not math.isfinite(t) or not (lo <= t <= hi):
            raise ConfigError(f"{self.name}: exposure {seconds!r} s is outside the camera's range "
                              f"[{lo:g}, {hi:g}] s; choose a value within it")
        self._check_open()
        self._exposure = self._quantize_exposure(t)
        return self._exposure

    def set_gain(self, gain: float) -> float:
        """Set the analog gain (factor); returns the applied value (rounded to the dB step).

        Raises
        ------
        ConfigError
            If ``gain`` is not finite or lies outside :attr:`gain_range`.
        """
        s = self.world.config.sensor
        g = float(gain)
        if not math.isfinite(g) or not (s.gain_min <= g <= s.gain_max):
            raise ConfigError(f"{self.name}: gain {gain!r} is outside the camera's range "
                              f"[{s.gain_min:g}, {s.gain_max:g}]; choose a value within it")
        self._check_open()
        db = round(20.0 * math.log10(g) / s.gain_step_db) * s.gain_step_db
        self._gain = float(min(max(10.0 ** (db / 20.0), s.gain_min), s.gain_max))
        return self._gain

    @property
    def exposure_s(self) -> float:
        return self._exposure

    @property
    def gain(self) -> float:
        return self._gain

    # -- fault scripting --------------------------------------------------------------------------------
    def drop_next(self, count: int = 1) -> None:
        """Lose the next ``count`` captures (each raises DeviceTimeout)."""
        if count < 0:
            raise ConfigError(f"count must be >= 0, got {count!r}")
        with self._lock:
            self._drops.update(range(self._attempts, self._attempts + count))

    # -- capture ----------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise DeviceError("the camera is closed; open it again", device=self.name, port=self.port)

    def capture(self) -> Frame:
        """Expose and read out one frame at the current settings.

        Raises
        ------
        DeviceTimeout
            When this capture is scripted to be dropped (the exposure time still passes).
        """
        self._check_open()
        with self._lock:
            attempt = self._attempts
            self._attempts += 1
            dropped = attempt in self._drops
            self._drops.discard(attempt)
        if not dropped and self.faults.check("drop_frame", "capture") is not None:
            dropped = True
        t, g = self._exposure, self._gain
        clock = self.world.clock
        start = clock.now()
        clock.sleep(t + self.readout_s)
        if dropped:
            raise DeviceTimeout(f"frame {attempt} was not delivered within {t + self.readout_s + 1.0:.3f} s "
                                "(dropped frame); capture again", device=self.name, port=self.port)
        mosaic, meta = render_frame(self.world, t, g)
        cfg = self.world.config.sensor
        meta.update({"camera": self.name, "serial": self.serial, "capture_attempt": attempt})
        if self.dng_folder is not None:
            path = self.dng_folder / f"{self.serial}_{meta['frame_index']:06d}.dng"
            write_dng(path, mosaic, bayer=cfg.bayer, black_level=cfg.black_level, white_level=cfg.white_level,
                      make="labrig", model=cfg.model, serial=self.serial, exposure_s=t, iso=round(100 * g))
            meta["dng_path"] = str(path)
        self.frames_delivered += 1
        return Frame(data=mosaic, exposure_s=t, gain=g, black_level=float(cfg.black_level),
                     white_level=float(cfg.white_level), bit_depth=cfg.bit_depth, bayer=cfg.bayer,
                     timestamp=float(start), meta=meta)

    # -- device -----------------------------------------------------------------------------------------
    def identity(self) -> DeviceIdentity:
        cfg = self.world.config
        return DeviceIdentity(driver=DRIVER, model=cfg.sensor.model, serial=self.serial, firmware=FIRMWARE,
                              port=self.port,
                              extra={"width": cfg.sensor.width, "height": cfg.sensor.height,
                                     "bit_depth": cfg.sensor.bit_depth, "bayer": cfg.sensor.bayer,
                                     "pixel_mm": cfg.optics.pixel_mm, "world_digest": cfg.digest()})

    def state(self) -> dict[str, Any]:
        return {"exposure_s": self._exposure, "gain": self._gain, "frames_delivered": self.frames_delivered,
                "open": not self._closed}

    def close(self) -> None:
        self._closed = True


_KNOWN_KEYS = {"world", "serial", "dng_folder", "dropped_frames", "faults", "readout_s",
               # keys of the rig's device table that are not the camera's own settings
               "kind", "driver", "pixel_mm", "port",
               # the noise calibration the rig states (labrig.rig.CameraNoise), recorded in the session only
               "noise"}


def from_config(name: str, cfg: dict[str, Any]) -> SimCamera:
    """Open a simulated camera from a rig device table.

    Keys: ``world`` (name, default "default"), ``serial``, ``dng_folder``, ``dropped_frames`` (list of
    capture indices to drop), ``faults`` (name of a registered fault plan), ``readout_s``. ``pixel_mm``, if
    given, must match the world's ``optics.pixel_mm``.
    """
    unknown = sorted(set(cfg) - _KNOWN_KEYS)
    if unknown:
        raise ConfigError(f"devices.{name}: unknown key(s) {unknown} for the simulated camera; known: "
                          f"{sorted(_KNOWN_KEYS)}")
    world_name = str(cfg.get("world", "default"))
    world = get_world(world_name)
    if "pixel_mm" in cfg:
        px = float(cfg["pixel_mm"])
        if not math.isclose(px, world.config.optics.pixel_mm, rel_tol=1e-9):
            raise ConfigError(f"devices.{name}: pixel_mm = {px} but the simulated world's optics have "
                              f"{world.config.optics.pixel_mm} mm; make them agree")
    noise = cfg.get("noise")
    if isinstance(noise, dict) and str(noise.get("source", "")).strip().lower() == "simulator":
        # a rig that says its noise calibration is the simulator's must state this world's sensor (a
        # [simulation] world_config with another sensor needs its own values)
        sensor = world.config.sensor
        try:
            k1 = float(noise["e_per_count"]) * float(noise.get("at_gain", 1.0))
            read = float(noise["read_noise_e"])
        except (KeyError, TypeError, ValueError):
            k1, read = math.nan, math.nan  # the rig's own check names the key
        if not (math.isclose(k1, sensor.e_per_count, rel_tol=1e-9)
                and math.isclose(read, sensor.read_noise_e, rel_tol=1e-9, abs_tol=1e-12)):
            raise ConfigError(f"devices.{name}.noise: e_per_count = {k1:g} (at unit gain), read_noise_e = {read:g} "
                              f"with source \"simulator\", but the simulated world's sensor has "
                              f"{sensor.e_per_count:g} e-/count and {sensor.read_noise_e:g} e-; make them agree")
    drops = cfg.get("dropped_frames", [])
    if not isinstance(drops, (list, tuple)):
        raise ConfigError(f"devices.{name}: dropped_frames must be a list of capture indices")
    return SimCamera(world, name=name, serial=str(cfg.get("serial", "SIMCAM-0001")),
                     dng_folder=cfg.get("dng_folder"), dropped_frames=drops,
                     faults=get_plan(cfg.get("faults")) if cfg.get("faults") else None,
                     readout_s=float(cfg.get("readout_s", 0.02)), world_name=world_name)
