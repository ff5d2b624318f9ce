"""Rig configuration (TOML) and the opened rig.

A rig file names every device with its kind (rotator, laser, camera), its driver and how to reach it::

    [rig]
    name = "bench 2"

    [devices.analyzer]
    kind = "rotator"
    driver = "elliptec"
    port = "/dev/ttyUSB0"      # or sim://elliptec?... on the simulated rig
    address = 0

    [devices.laser_red]
    kind = "laser"
    driver = "obis"
    port = "/dev/ttyACM0"
    line = "red"               # the PSF line this source provides
    wavelength_nm = 637
    channels = ["R"]           # camera channels the line serves
    max_mw_phantom = 5.0       # power caps; subject sessions use the lower one
    max_mw_subject = 1.0

A rig with a ``[simulation]`` table is simulated: opening it loads :mod:`labrig.sim` (through
importlib, by name: runtime code never imports the simulator statically), which registers the ``sim://``
serial URLs, the fake USB backend and the simulated world the devices act on.

Drivers are found through :data:`DRIVERS`, a table of dotted names loaded on demand, so ``import labrig``
never loads OpenCV, rawpy or pyusb. Every driver module provides ``from_config(name, cfg) -> Device``.
"""

from __future__ import annotations

import importlib
import math
import re
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labrig._toml import Lines, loads, read_named, schema_version, shipped_names, unknown_key
from labrig.errors import ConfigError, DeviceError, LabrigError, RigOpenError

#: driver name -> "module:function" returning an opened device for a config table.
DRIVERS: dict[str, str] = {
    "elliptec": "labrig.drivers.elliptec:from_config",
    "obis": "labrig.drivers.obis:from_config",
    "cld101x": "labrig.drivers.cld101x:from_config",
    "opencv": "labrig.drivers.camera_opencv:from_config",
    "rawfolder": "labrig.drivers.camera_rawfolder:from_config",
    "sim-camera": "labrig.sim.camera:from_config",
}

#: the keys each driver's ``from_config`` reads from its device table (tests/rig/test_device_keys.py reads
#: every driver's source and checks that it reads no other); sim-camera's own check is in labrig/sim/camera.py
DRIVER_KEYS: dict[str, frozenset[str]] = {
    "elliptec": frozenset({"port", "address", "timeout_s", "retries", "move_timeout_s"}),
    "obis": frozenset({"port", "line", "wavelength_nm", "baudrate", "timeout_s", "retries"}),
    "cld101x": frozenset({"vid", "pid", "serial", "backend", "line", "wavelength_nm", "slope_mw_per_ma",
                          "threshold_ma", "current_limit_ma", "timeout_s"}),
    "opencv": frozenset({"index", "source", "backend", "raw16", "buffer_frames", "exposure_range_s", "timeout_s"}),
    "rawfolder": frozenset({"folder", "pattern", "timeout_s", "trigger_cmd", "exposure_range_s", "model", "serial"}),
    "sim-camera": frozenset({"world", "serial", "dng_folder", "dropped_frames", "faults", "readout_s", "port"}),
}
#: the keys of a device table the rig and the protocols read, by kind (beside kind and driver)
KIND_KEYS: dict[str, frozenset[str]] = {
    # extinction_ratio: the polarization split; parallel_deg: the analyzer's rough parallel position;
    # candidate_ports: where to look for a rotator that moved port (protocols/_context.py)
    "rotator": frozenset({"extinction_ratio", "parallel_deg", "candidate_ports"}),
    # beam_waist_mm: the spot's 1/e^2 radius, recorded with the rig for the PSF fit
    "laser": frozenset({"line", "wavelength_nm", "channels", "max_mw_phantom", "max_mw_subject", "beam_waist_mm"}),
    # resolution: [width, height] in pixels, for the free-disk check before a run (labrig/ui/commands/_disk.py);
    # noise: the sensor's noise calibration ([devices.CAMERA.noise], CameraNoise), recorded in every session
    "camera": frozenset({"pixel_mm", "exposure_range_s", "resolution", "noise"}),
}

#: the keys of a camera's ``[devices.CAMERA.noise]`` table, and where a noise calibration may come from
NOISE_KEYS = ("e_per_count", "read_noise_e", "source", "at_gain", "reference")
NOISE_SOURCES = ("datasheet", "EMVA 1288 report", "photon transfer", "simulator")

#: the rig file schema this labrig writes and reads (``schema = N`` at the top of the file; absent: 1)
RIG_SCHEMA = 1

KINDS = ("rotator", "laser", "camera")
SESSION_KINDS = ("phantom", "subject")
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]{0,31}$")
_SIM_SETUP = "labrig.sim.setup"  # loaded by name only for rigs with a [simulation] table


@dataclass(frozen=True)
class DeviceConfig:
    name: str
    kind: str
    driver: str
    options: Mapping[str, Any]  # the whole table, as written

    @property
    def port(self) -> str | None:
        p = self.options.get("port")
        return None if p is None else str(p)


@dataclass(frozen=True)
class LaserLine:
    """What the rig file says about one laser line."""

    line: str
    device: str
    wavelength_nm: float
    channels: tuple[str, ...]
    max_mw_phantom: float
    max_mw_subject: float

    def cap_mw(self, session_kind: str) -> float:
        return self.max_mw_subject if session_kind == "subject" else self.max_mw_phantom


@dataclass(frozen=True)
class CameraNoise:
    """The camera's noise calibration as its rig file states it (``[devices.CAMERA.noise]``).

    The sensor model is EMVA 1288 (release 4.0, sec. 2.2): a pixel of mean ``mu_e`` electrons reads
    ``y = (n_e + read noise) / K + black`` counts with K electrons per count at the gain used, so
    ``var y = (y - black) / K + (sigma_r / K)^2`` (+ 1/12 of quantization). ``e_per_count`` is K at ``at_gain``
    as the datasheet or report states it; sessions record K at unit gain (K(g) = K(1) / g), as the sessions'
    "camera" calibration and :func:`labrig.pipeline.camera_noise` read it.
    """

    e_per_count: float  # electrons per count at ``at_gain``, as stated
    read_noise_e: float  # read noise, electrons r.m.s. (input-referred, the same at every gain)
    source: str  # one of NOISE_SOURCES
    at_gain: float = 1.0  # the analogue gain (factor) ``e_per_count`` was stated at
    reference: str = ""  # the report, datasheet revision or date, in words

    @property
    def e_per_count_unit_gain(self) -> float:
        return self.e_per_count * self.at_gain

    def calibration(self, camera: str) -> dict[str, Any]:
        """The session's "camera" calibration: K at unit gain, the read noise, and where they came from."""
        return {"e_per_count": self.e_per_count_unit_gain, "read_noise_e": self.read_noise_e,
                "source": self.source, "stated_e_per_count": self.e_per_count, "stated_at_gain": self.at_gain,
                "reference": self.reference or None, "stated_in": f"rig file [devices.{camera}.noise]"}


def _camera_noise(table: Any, camera: str, source: str, where: Lines) -> CameraNoise:
    """Validate a camera's ``noise`` table; every error names the key, its line and the fix."""
    head = f"[devices.{camera}.noise]"
    line = where.table(f"devices.{camera}.noise") or where.table(f"devices.{camera}")

    def bad(msg: str, key: str | None = None) -> ConfigError:
        at = where.key_after(line, key) if key is not None else line
        return ConfigError(f"{head} {msg}" if not msg.startswith(head) else msg, source=source, line=at)

    if not isinstance(table, dict):
        raise bad(f"must be a table: e_per_count = K (electrons per count), read_noise_e = sigma (electrons), "
                  f"source = one of {list(NOISE_SOURCES)}")
    if (msg := unknown_key(table, NOISE_KEYS, head)) is not None:
        raise bad(f"{msg}; fix or remove it", sorted(set(table) - set(NOISE_KEYS))[0])
    for key in ("e_per_count", "read_noise_e", "source"):
        if key not in table:
            raise bad(f"needs {key} (e_per_count: the conversion gain, electrons per count, at at_gain (default "
                      f"1); read_noise_e: the read noise in electrons r.m.s.; source: one of {list(NOISE_SOURCES)})")

    def number(key: str, lo: float, hi: float, *, lo_open: bool, what: str) -> float:
        v = table[key]
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and (
            (v > lo) if lo_open else (v >= lo)) and v <= hi
        if not ok:
            raise bad(f"{key} = {v!r}; give {what}", key)
        return float(v)

    k = number("e_per_count", 0.0, 1e5, lo_open=True, what="the conversion gain in electrons per count, a number "
               "> 0 (e.g. 5.0; a datasheet's 0.2 counts/e- is 5.0 e-/count)")
    r = number("read_noise_e", 0.0, 1e4, lo_open=False, what="the read noise in electrons r.m.s., a number >= 0 "
               "(e.g. 2.5)")
    g = number("at_gain", 0.0, 1e4, lo_open=True, what="the analogue gain factor e_per_count was stated at, "
               "> 0 (1 = unit gain; 6 dB is 2.0)") if "at_gain" in table else 1.0
    src = table["source"]
    canon = {s.lower(): s for s in NOISE_SOURCES}
    if not isinstance(src, str) or src.strip().lower() not in canon:
        raise bad(f"source = {src!r}; say where the values came from: one of {list(NOISE_SOURCES)}", "source")
    ref = table.get("reference", "")
    if not isinstance(ref, str):
        raise bad(f"reference = {ref!r} must be a string (the report or datasheet, e.g. \"EMVA 1288 report "
                  "2026-03, s/n 1234\")", "reference")
    return CameraNoise(e_per_count=k, read_noise_e=r, source=canon[src.strip().lower()], at_gain=g,
                       reference=ref)


@dataclass(frozen=True)
class RigConfig:
    name: str
    devices: Mapping[str, DeviceConfig]
    lines: Mapping[str, LaserLine]
    camera: str
    rotator: str
    pixel_mm: float
    simulation: Mapping[str, Any] | None
    text: str
    source: str
    #: the camera's noise calibration as the rig states it, or None
    camera_noise: CameraNoise | None = None

    @property
    def simulated(self) -> bool:
        return self.simulation is not None


def _line_of(text: str, needle: str) -> int | None:
    for i, line in enumerate(text.splitlines(), 1):
        if needle in line:
            return i
    return None


def shipped_rigs() -> list[str]:
    return shipped_names("labrig", "rigs")


def rig_text(spec: str | Path) -> tuple[str, str]:
    """Return (TOML text, source name) for a shipped rig name or a path."""
    return read_named(spec, package="labrig", folder="rigs", what="rig", option="--rig")


def parse_rig(text: str, source: str = "<rig>", *, stored: bool = False) -> RigConfig:
    """Validate a rig file; every problem names the line and the fix.

    ``stored``: the rig a session recorded when it was created (resume reads it back). A key of a device table
    that no driver reads is an error in a rig file, but not in a stored one: the labrig that wrote the session
    accepted it, and the session must still resume.
    """
    doc = loads(text, source)
    where = Lines(text)

    def fail(msg: str, needle: str | None = None, key: str | None = None) -> ConfigError:
        line = _line_of(text, needle) if needle else None
        if key is not None:
            line = where.key_after(line, key)
        return ConfigError(msg, source=source, line=line)

    schema_version(doc, current=RIG_SCHEMA, what="rig file", source=source, line=where.nth(r"^\s*schema\s*="))
    unknown = set(doc) - {"rig", "devices", "simulation", "schema"}
    if unknown:
        k = sorted(unknown)[0]
        raise fail(f"unknown table [{k}]; allowed: [rig], [devices.NAME], [simulation]", f"[{k}")
    rig = doc.get("rig", {})
    if not isinstance(rig, dict):
        raise fail("[rig] must be a table", "[rig]")
    if (msg := unknown_key(rig, ("name", "analyzer"), "[rig]")) is not None:
        raise fail(msg, "[rig]", sorted(set(rig) - {"name", "analyzer"})[0])
    sim_doc = doc.get("simulation")
    if isinstance(sim_doc, dict):
        sim_keys = {"world": str, "seed": int, "instant": bool, "world_config": str}
        if (msg := unknown_key(sim_doc, sim_keys, "[simulation]")) is not None:
            raise fail(msg, "[simulation]", sorted(set(sim_doc) - set(sim_keys))[0])
        for key, typ in sim_keys.items():
            if key in sim_doc and (not isinstance(sim_doc[key], typ) or (typ is int and isinstance(sim_doc[key], bool))):
                raise fail(f"[simulation] {key} = {sim_doc[key]!r} must be a {typ.__name__}", "[simulation]", key)
    devices_doc = doc.get("devices")
    if not isinstance(devices_doc, dict) or not devices_doc:
        raise fail("no devices: add [devices.NAME] tables with kind, driver and port")
    devices: dict[str, DeviceConfig] = {}
    lines: dict[str, LaserLine] = {}
    for name, table in devices_doc.items():
        head = f"[devices.{name}]"
        if not _NAME.match(name):
            raise fail(f"device name {name!r} must start with a letter and hold only letters, digits, - and _",
                       head)
        if not isinstance(table, dict):
            raise fail(f"devices.{name} must be a table", head)
        kind = table.get("kind")
        if kind not in KINDS:
            raise fail(f"devices.{name}: kind = {kind!r}; use one of {list(KINDS)}", head, "kind")
        driver = table.get("driver")
        if driver not in DRIVERS:
            raise fail(f"devices.{name}: driver = {driver!r}; known drivers: {sorted(DRIVERS)}", head, "driver")
        allowed = {"kind", "driver"} | KIND_KEYS[kind] | DRIVER_KEYS[driver]
        if not stored and (msg := unknown_key(table, allowed, f"{head} ({driver} {kind})")) is not None:
            raise fail(f"{msg}; fix or remove it", head, sorted(set(table) - allowed)[0])
        devices[name] = DeviceConfig(name, kind, driver, dict(table))
        if kind == "laser":
            line = str(table.get("line", name))
            try:
                wl = float(table["wavelength_nm"])
                cap_p = float(table["max_mw_phantom"])
                cap_s = float(table.get("max_mw_subject", cap_p))
            except KeyError as err:
                raise fail(f"devices.{name}: missing {err.args[0]} (laser lines need wavelength_nm and "
                           "max_mw_phantom; max_mw_subject defaults to the phantom cap)", head) from err
            except (TypeError, ValueError) as err:
                raise fail(f"devices.{name}: wavelength and caps must be numbers ({err})", head) from err
            if not (200 <= wl <= 2000):
                raise fail(f"devices.{name}: wavelength_nm = {wl} is outside 200..2000 nm", head, "wavelength_nm")
            if not (math.isfinite(cap_p) and math.isfinite(cap_s)) or cap_p < 0 or cap_s < 0 or cap_s > cap_p:
                raise fail(f"devices.{name}: caps must be >= 0 and max_mw_subject <= max_mw_phantom", head,
                           "max_mw_subject")
            chans = tuple(str(c) for c in table.get("channels", ()))
            if not chans or any(c not in ("R", "G", "B") for c in chans):
                raise fail(f"devices.{name}: channels = {list(chans)}; list the camera channels the line "
                           "serves, from R, G, B", head, "channels")
            if line in lines:
                raise fail(f"devices.{name}: line {line!r} is already provided by {lines[line].device}", head)
            lines[line] = LaserLine(line, name, wl, chans, cap_p, cap_s)
    cams = [n for n, d in devices.items() if d.kind == "camera"]
    rots = [n for n, d in devices.items() if d.kind == "rotator"]
    if len(cams) != 1:
        raise fail(f"a rig needs exactly one camera; found {cams or 'none'}")
    analyzer = str(rig.get("analyzer", rots[0] if len(rots) == 1 else "analyzer"))
    if analyzer not in rots:
        raise fail(f"no rotator named {analyzer!r} carries the analyzer; add one or set [rig] analyzer = NAME",
                   "[rig]")
    pixel_mm = devices[cams[0]].options.get("pixel_mm")
    if not isinstance(pixel_mm, int | float) or not (0 < pixel_mm < 10):
        raise fail(f"devices.{cams[0]}: pixel_mm = {pixel_mm!r}; give the pixel scale on the sample in mm "
                   "(e.g. 0.02)", f"[devices.{cams[0]}]", "pixel_mm")
    res = devices[cams[0]].options.get("resolution")
    if res is not None and not (isinstance(res, list) and len(res) == 2 and all(
            isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 100_000 for v in res)):
        raise fail(f"devices.{cams[0]}: resolution = {res!r}; give the frame's [width, height] in pixels "
                   "(e.g. [6000, 4000])", f"[devices.{cams[0]}]", "resolution")
    noise_table = devices[cams[0]].options.get("noise")
    noise = None if noise_table is None else _camera_noise(noise_table, cams[0], source, where)
    sim = doc.get("simulation")
    if sim is not None and not isinstance(sim, dict):
        raise fail("[simulation] must be a table", "[simulation]")
    return RigConfig(name=str(rig.get("name", source)), devices=devices, lines=lines, camera=cams[0],
                     rotator=analyzer, pixel_mm=float(pixel_mm), simulation=sim, text=text, source=source,
                     camera_noise=noise)


def frame_size(config: RigConfig, world_config: Any = None) -> tuple[int, int] | None:
    """(width, height) of the camera's frames as the rig states them without opening anything: the camera
    table's ``resolution``, else on a simulated rig its world's sensor (``world_config``, as a session stored
    it, wins over the rig's); None when neither says."""
    res = config.devices[config.camera].options.get("resolution")
    if res is not None:
        return int(res[0]), int(res[1])
    if config.simulation is None:
        return None
    if world_config is None:
        world_config_cls: Any = _load(f"{_SIM_SETUP}:WorldConfig")
        path = config.simulation.get("world_config")
        if path is None:
            world_config = world_config_cls()
        else:
            from labrig._toml import read_text

            world_config = world_config_cls.from_toml(read_text(path, "world configuration"))
    return int(world_config.sensor.width), int(world_config.sensor.height)


def load_rig(spec: str | Path) -> RigConfig:
    """Load a shipped rig by name (``"sim"``) or a rig file by path."""
    text, source = rig_text(spec)
    return parse_rig(text, source)


def _load(dotted: str) -> Callable[..., Any]:
    mod, _, attr = dotted.partition(":")
    return getattr(importlib.import_module(mod), attr)


@dataclass
class Rig:
    """The opened devices of a rig. Close it (or use it as a context manager): lasers go off first."""

    config: RigConfig
    session_kind: str
    devices: dict[str, Any]
    lasers: dict[str, Any] = field(default_factory=dict)  # line -> LaserGuard
    world: Any = None  # the simulated world, for simulated rigs
    _closed: bool = False

    @property
    def camera(self) -> Any:
        return self.devices[self.config.camera]

    @property
    def analyzer(self) -> Any:
        return self.devices[self.config.rotator]

    def identities(self) -> dict[str, Any]:
        return {name: dev.identity() for name, dev in self.devices.items()}

    def lasers_off(self) -> list[str]:
        """Switch every laser off; returns the lines that could not be confirmed off."""
        failed = []
        for line, guard in self.lasers.items():
            try:
                guard.off()
            except Exception:  # every line must get its chance to go off
                failed.append(line)
        return failed

    def reopen(self, name: str) -> Any:
        """Close and reopen one device from its configuration (after a disconnect)."""
        old = self.devices.get(name)
        if old is not None:
            try:
                old.close()
            except Exception:  # every line must get its chance to go off
                pass
        dev = open_device(self.config.devices[name], self.config)
        self.devices[name] = dev
        for line, ll in self.config.lines.items():
            if ll.device == name:
                replaced = self.lasers.get(line)
                self.lasers[line] = _guard(dev, ll, self.session_kind)
                if replaced is not None:
                    replaced.retire()  # its driver was closed above; it must not stay in the exit paths
        return dev

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.lasers_off()
        for guard in self.lasers.values():
            try:
                guard.close()  # leaves the exit-path registry (the laser is already off)
            except Exception:  # every line must get its chance to go off
                pass
        for dev in self.devices.values():
            try:
                dev.close()
            except Exception:  # every line must get its chance to go off
                pass

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_device(dc: DeviceConfig, config: RigConfig) -> Any:
    cfg = dict(dc.options)
    if config.simulation is not None:
        cfg.setdefault("world", config.simulation.get("world", "default"))
    if cfg.get("backend") == "sim":
        cfg["backend"] = _load(f"{_SIM_SETUP}:usb_backend")(cfg.get("world", "default"), dc.driver, cfg)
    return _load(DRIVERS[dc.driver])(dc.name, cfg)


def _guard(dev: Any, ll: LaserLine, session_kind: str) -> Any:
    from labrig.drivers.laser_guard import LaserGuard

    return LaserGuard(dev, line=ll.line, cap_mw=ll.cap_mw(session_kind), channels=ll.channels)


def open_rig(config: RigConfig | str | Path, *, session_kind: str = "phantom",
             world_config: Any = None) -> Rig:
    """Open every device of a rig; on failure close what opened and raise one RigOpenError naming them all."""
    if not isinstance(config, RigConfig):
        config = load_rig(config)
    if session_kind not in SESSION_KINDS:
        raise ConfigError(f"session kind {session_kind!r}; use one of {list(SESSION_KINDS)}")
    world = None
    if config.simulation is not None:
        world = _load(f"{_SIM_SETUP}:prepare")(dict(config.simulation), pixel_mm=config.pixel_mm,
                                                world_config=world_config)
    opened: dict[str, Any] = {}
    failures: dict[str, Exception] = {}
    rig = Rig(config=config, session_kind=session_kind, devices=opened, world=world)
    try:
        for name, dc in config.devices.items():
            try:
                opened[name] = open_device(dc, config)
            except (DeviceError, ConfigError, OSError, LabrigError) as err:
                if isinstance(err, DeviceError) and err.port is None:
                    err.port = dc.port
                failures[name] = err
            except ImportError as err:
                failures[name] = DeviceError(f"driver {dc.driver!r} cannot load ({err}); install labrig[rig]",
                                             device=name, port=dc.port)
        if failures:
            raise RigOpenError(failures)
        for line, ll in config.lines.items():
            rig.lasers[line] = _guard(opened[ll.device], ll, session_kind)
    except BaseException:  # a failure, or Ctrl-C while the rig opens: close what opened, lasers first
        rig.close()
        raise
    return rig


@contextmanager
def opened_rig(config: RigConfig | str | Path, **kw: Any) -> Iterator[Rig]:
    rig = open_rig(config, **kw)
    try:
        yield rig
    finally:
        rig.close()
