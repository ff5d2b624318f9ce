"""Device-family interfaces shared by every driver (real bench or simulated behind a transport).

Units at the API: angles in degrees, power in mW, current in mA, time in seconds,
lengths in mm, wavelengths in nm. Frames are raw sensor data (uint16 Bayer mosaic or uint16 RGB), never
gamma-encoded; colour order RGB.
"""

from __future__ import annotations

import abc
import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class DeviceIdentity:
    """Who a device says it is. Archived with every session."""

    driver: str  # e.g. "elliptec"
    model: str  # e.g. "ELL14"
    serial: str
    firmware: str
    port: str  # URL, device path or USB address the device was opened at
    extra: dict[str, Any] = field(default_factory=dict)  # anything else the identify reply carried


class Device(abc.ABC):
    """Common lifecycle: open in __init__ (or ``open``), ``close`` idempotent, usable as a context manager."""

    name: str

    @abc.abstractmethod
    def identity(self) -> DeviceIdentity: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def state(self) -> dict[str, Any]:
        """A snapshot of the device's state for ``labrig devices`` and the archive."""
        return {}

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Rotator(Device):
    """A rotation mount carrying a polarizer (the analyzer). Angles in degrees."""

    @abc.abstractmethod
    def home(self) -> float:
        """Home the mount; return the position after homing in degrees."""

    @abc.abstractmethod
    def move_to(self, deg: float) -> float:
        """Absolute move; return the position reached (degrees)."""

    @abc.abstractmethod
    def move_by(self, deg: float) -> float:
        """Relative move; return the position reached (degrees)."""

    @abc.abstractmethod
    def position(self) -> float:
        """Current position in degrees."""


class LaserSource(Device):
    """One laser line (one wavelength). A controller with several lines exposes one LaserSource per line.

    Drivers implement the raw device operations; the power cap and the laser-off guarantee are enforced by
    :class:`labrig.drivers.LaserGuard`, which wraps every LaserSource the rig opens.
    """

    wavelength_nm: float

    @abc.abstractmethod
    def set_power_mw(self, mw: float) -> None:
        """Set the output power setpoint (mW). Does not switch the emission on."""

    @abc.abstractmethod
    def power_mw(self) -> float:
        """Measured (or read-back) output power in mW."""

    @abc.abstractmethod
    def on(self) -> None:
        """Start emission."""

    @abc.abstractmethod
    def off(self) -> None:
        """Stop emission. Must be safe to call at any time, more than once, and after errors."""

    @abc.abstractmethod
    def is_on(self) -> bool: ...

    def faults(self) -> list[str]:
        """Active interlock / fault conditions, as readable strings; empty when ready."""
        return []


@dataclass(frozen=True)
class Frame:
    """One raw camera frame with everything needed to redo the analysis.

    ``data`` is uint16: an H×W Bayer mosaic (``bayer`` names the 2×2 pattern, e.g. "RGGB") or H×W×3 RGB
    (``bayer`` is None). ``black_level`` and ``white_level`` are in the same counts as ``data``.
    """

    data: np.ndarray
    exposure_s: float
    gain: float
    black_level: float
    white_level: float
    bit_depth: int
    bayer: str | None
    timestamp: float  # seconds since the epoch (UTC), from the rig's clock
    meta: dict[str, Any] = field(default_factory=dict)


class Camera(Device):
    """A camera delivering raw frames. Exposure in seconds, gain as the camera's analog gain factor."""

    @abc.abstractmethod
    def set_exposure(self, seconds: float) -> float:
        """Set the exposure time; return the value the camera actually applied."""

    @abc.abstractmethod
    def set_gain(self, gain: float) -> float:
        """Set the gain; return the value applied."""

    @abc.abstractmethod
    def capture(self) -> Frame:
        """Capture one frame at the current settings."""

    def burst(self, n: int) -> list[Frame]:
        """Capture ``n`` frames at the current settings."""
        return [self.capture() for _ in range(n)]

    @property
    @abc.abstractmethod
    def exposure_range(self) -> tuple[float, float]:
        """Shortest and longest exposure in seconds."""


# -- retries a driver makes on its own ---------------------------------------------------------------------
#: Observers of the retries drivers make inside one call (a lost or garbled reply asked again, a busy
#: device polled again): each is called with (device, what was retried, the error) before the retry.
#: ``labrig.protocols`` records them in the session's fault log; with no observer nothing happens.
_RETRY_OBSERVERS: list[Callable[[str, str, BaseException], None]] = []


def note_retry(device: str | None, what: str, err: BaseException) -> None:
    """Tell the observers that ``device`` retries ``what`` after ``err`` (drivers call this)."""
    for observer in tuple(_RETRY_OBSERVERS):
        observer(device or "?", what, err)


@contextlib.contextmanager
def observe_retries(observer: Callable[[str, str, BaseException], None]) -> Iterator[None]:
    """Call ``observer(device, what, error)`` for every driver-internal retry inside the ``with`` block."""
    _RETRY_OBSERVERS.append(observer)
    try:
        yield
    finally:
        _RETRY_OBSERVERS.remove(observer)
