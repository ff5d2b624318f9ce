"""Serial transport: one pyserial port opened by URL, owning timeouts, terminators and framing.

The port is opened with :func:`serial.serial_for_url`, so the same driver code talks to a real device
(``/dev/ttyUSB0``, ``COM3``, ``/dev/serial/by-id/...``), to any pyserial URL (``loop://``, ``socket://``,
``spy://``) or to a simulated device (``sim://...``, a handler that :mod:`labrig.sim` registers when it is
imported; drivers never import it themselves).

Waiting for bytes is pyserial's blocking read with a timeout, never a sleep loop. Every error names the
device and the port: a port that cannot be opened raises :class:`~labrig.errors.DeviceNotFound`, a reply
that does not arrive in time :class:`~labrig.errors.DeviceTimeout`, and a port that fails or vanishes while
in use :class:`~labrig.errors.DeviceDisconnected`.
"""

from __future__ import annotations

import threading
from typing import Any

from labrig.errors import ConfigError, DeviceDisconnected, DeviceNotFound, DeviceTimeout


def _serial_module() -> Any:
    try:
        import serial
    except ImportError as err:  # pragma: no cover - pyserial is a dependency of labrig[rig]
        raise ConfigError(f"pyserial is not installed ({err}); install labrig[rig]") from None
    return serial


class SerialTransport:
    """A framed byte link over one pyserial port.

    Parameters
    ----------
    url : port path or pyserial URL (``/dev/ttyUSB0``, ``COM3``, ``sim://elliptec?...``).
    device : the device's name, used in every error message.
    baudrate, bytesize, parity, stopbits, xonxoff, rtscts, dsrdtr : serial settings, passed to pyserial.
    timeout_s : default read timeout in seconds (per :meth:`read_until` call, whole reply).
    write_timeout_s : write timeout in seconds (None: block until written).
    terminator : reply terminator :meth:`read_until` waits for, e.g. ``b"\\r\\n"``.

    Attributes
    ----------
    serial : the open pyserial object (for a ``sim://`` URL it carries ``sim_host``, the simulator).
    lock : re-entrant lock; drivers sharing a port hold it for a whole command/reply exchange.
    """

    def __init__(self, url: str, *, device: str = "device", baudrate: int = 9600, bytesize: int = 8,
                 parity: str = "N", stopbits: float = 1, xonxoff: bool = False, rtscts: bool = False,
                 dsrdtr: bool = False, timeout_s: float = 2.0, write_timeout_s: float | None = 2.0,
                 terminator: bytes = b"\r\n") -> None:
        if not isinstance(url, str) or not url.strip():
            raise ConfigError(f"{device}: serial port {url!r} is empty; set 'port' to a device path or URL "
                              "(e.g. /dev/ttyUSB0, COM3, sim://elliptec)")
        _check_timeout(timeout_s, "timeout_s", device)
        if not terminator:
            raise ConfigError(f"{device}: the reply terminator must not be empty")
        self.url = url
        self.device = device
        self.terminator = bytes(terminator)
        self.timeout_s = float(timeout_s)
        self.lock = threading.RLock()
        self._closed = False
        serial = _serial_module()
        try:
            self.serial = serial.serial_for_url(
                url, baudrate=baudrate, bytesize=bytesize, parity=parity, stopbits=stopbits,
                xonxoff=xonxoff, rtscts=rtscts, dsrdtr=dsrdtr, timeout=self.timeout_s,
                write_timeout=write_timeout_s,
            )
        except ValueError as err:
            raise ConfigError(f"{device}: serial port {url!r} or its settings are invalid ({err}); check the "
                              "URL, baud rate and framing options") from None
        except (serial.SerialException, OSError) as err:
            raise DeviceNotFound(f"cannot open the port ({err}); check the cable, the port name and that no "
                                 "other program holds it", device=device, port=url) from None

    @classmethod
    def from_serial(cls, ser: Any, *, url: str, device: str = "device", timeout_s: float = 2.0,
                    terminator: bytes = b"\r\n") -> SerialTransport:
        """Wrap an already open pyserial-like object (a test double, a port opened elsewhere)."""
        self = cls.__new__(cls)
        self.url = url
        self.device = device
        self.terminator = bytes(terminator)
        self.timeout_s = _check_timeout(timeout_s, "timeout_s", device)
        self.lock = threading.RLock()
        self._closed = False
        self.serial = ser
        return self

    # -- life cycle ------------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return not self._closed and bool(getattr(self.serial, "is_open", False))

    def close(self) -> None:
        """Close the port. Idempotent; never raises for a port that already failed."""
        if self._closed:
            return
        self._closed = True
        try:
            self.serial.close()
        except Exception:  # a vanished port may fail to close; it is closed either way
            pass

    def __enter__(self) -> SerialTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- bytes -----------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise DeviceDisconnected("the port is closed; reopen the device", device=self.device,
                                     port=self.url)

    def _lost(self, err: BaseException, doing: str) -> DeviceDisconnected:
        return DeviceDisconnected(f"the port failed while {doing} ({err}); check the cable and power, then "
                                  "reopen the device (it may have come back on another port)",
                                  device=self.device, port=self.url)

    def write(self, data: bytes) -> None:
        """Write ``data`` (all of it) to the port."""
        self._check_open()
        serial = _serial_module()
        try:
            n = self.serial.write(bytes(data))
            if n is not None and n != len(data):
                raise serial.SerialException(f"wrote {n} of {len(data)} bytes")
        except serial.SerialTimeoutException as err:
            raise DeviceTimeout(f"write of {bytes(data)!r} timed out ({err}); the device is not accepting "
                                "data (flow control, or a hung device)", device=self.device,
                                port=self.url) from None
        except (serial.SerialException, OSError) as err:
            raise self._lost(err, f"writing {bytes(data)!r}") from None

    def read_until(self, terminator: bytes | None = None, *, timeout_s: float | None = None) -> bytes:
        """Read one frame up to and including ``terminator``; return it without the terminator.

        Raises :class:`~labrig.errors.DeviceTimeout` (with the partial bytes in the message) when the
        terminator does not arrive within ``timeout_s`` (default: the transport's ``timeout_s``).
        """
        self._check_open()
        term = self.terminator if terminator is None else bytes(terminator)
        timeout = self.timeout_s if timeout_s is None else _check_timeout(timeout_s, "timeout_s", self.device)
        serial = _serial_module()
        try:
            if self.serial.timeout != timeout:
                self.serial.timeout = timeout
            data = self.serial.read_until(term)
        except (serial.SerialException, OSError) as err:
            raise self._lost(err, "reading a reply") from None
        if not data.endswith(term):
            got = f"; received only {bytes(data)!r}" if data else ""
            raise DeviceTimeout(f"no complete reply within {timeout:g} s{got}; check power, cable and "
                                "address", device=self.device, port=self.url)
        return bytes(data[: len(data) - len(term)])

    def query(self, data: bytes, *, terminator: bytes | None = None, timeout_s: float | None = None) -> bytes:
        """Write ``data`` and read one reply frame (terminator stripped), holding the lock for both."""
        with self.lock:
            self.write(data)
            return self.read_until(terminator, timeout_s=timeout_s)

    def drain(self) -> bytes:
        """Discard (and return) whatever is waiting in the input buffer, without waiting for more."""
        self._check_open()
        serial = _serial_module()
        out = bytearray()
        try:
            while True:
                n = self.serial.in_waiting
                if not n:
                    break
                self.serial.timeout = 0
                chunk = self.serial.read(n)
                if not chunk:
                    break
                out += chunk
        except (serial.SerialException, OSError) as err:
            raise self._lost(err, "draining the input") from None
        finally:
            if not self._closed:
                try:
                    self.serial.timeout = self.timeout_s
                except Exception:  # the port died; the next call reports it
                    pass
        return bytes(out)

    def __repr__(self) -> str:
        return f"SerialTransport({self.url!r}, device={self.device!r}, open={self.is_open})"


def config_number(cfg: Any, key: str, default: float, *, device: str, integer: bool = False,
                  lo: float | None = None) -> Any:
    """``cfg[key]`` (or ``default``) as a float (or int), else a ConfigError naming the key and the fix."""
    raw = cfg.get(key, default)
    try:
        if isinstance(raw, bool):
            raise TypeError
        v = int(raw) if integer else float(raw)
        if integer and float(raw) != v:
            raise ValueError
    except (TypeError, ValueError):
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"device {device!r}: {key} = {raw!r} must be {kind}") from None
    if v != v or v in (float("inf"), float("-inf")) or (lo is not None and v < lo):
        raise ConfigError(f"device {device!r}: {key} = {raw!r} must be finite" + (f" and >= {lo}" if lo is not None
                                                                                 else ""))
    return v


def _check_timeout(value: float, name: str, device: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{device}: {name} must be a number of seconds, got {value!r}") from None
    if not (v > 0 and v < 1e6):
        raise ConfigError(f"{device}: {name} must be > 0 s (and finite), got {value!r}")
    return v
