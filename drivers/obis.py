"""Coherent OBIS laser over its virtual COM port (SCPI-like text), as a :class:`LaserSource`.

Wire protocol (``docs/devices.md`` §2.4): 115200 8N1; commands end with CR LF; with
``SYSTem:COMMunicate:HANDshaking ON`` (the driver turns it on when it opens the port) every command is
acknowledged with ``OK`` and a query answers a value line followed by ``OK``. An error answers ``ERR<code>``
instead, the code being the manual's signed error number (``ERR-100``: unrecognized command); the parser also
accepts a code without its sign.

Units: mW at the API, W on the wire (``SOUR:POW:LEV:IMM:AMPL <W>``, 5 decimals as python-microscope sends).

Read-backs beyond the :class:`LaserSource` contract: :meth:`ObisLaser.diode_current_a` (``SOUR:POW:CURR?``,
A), :meth:`~ObisLaser.current_limits_a` (threshold and maximum diode current), :meth:`~ObisLaser.nominal_power_mw`,
the base plate, diode and internal temperatures (``SOUR:TEMP:BAS?`` etc., replies such as ``28.4C``; degrees C),
:meth:`~ObisLaser.operating_hours` and :meth:`~ObisLaser.diode_hours` (h), and
:meth:`~ObisLaser.operating_mode` (``SOUR:AM:SOUR?``). Each reply is parsed strictly: anything else is a
:class:`~labrig.errors.ReplyError` (and retried like any garbled query).

Opening: handshaking on, identify (``*IDN?``, model, serial, firmware, wavelength, power limits), then
emission off and constant-power mode (``SOUR:AM:INT CWP``), so a freshly opened laser is dark and its
setpoint means power.

Errors and retries:

- ``ERR-<n>`` becomes an :class:`ObisError` (a :class:`~labrig.errors.DeviceFault` with ``code`` and
  ``meaning``); ``ERR-241`` (device unavailable) an :class:`ObisBusy` (:class:`~labrig.errors.DeviceBusy`).
- queries and idempotent settings (power setpoint, emission *off*, handshake, mode) are retried after a
  timeout or a garbled reply, after draining the input (``retries`` times);
- emission *on* is never re-sent blindly: after a lost or garbled reply the driver asks ``SOUR:AM:STAT?``
  and accepts ``ON``, otherwise raises;
- switching on with the interlock open raises :class:`~labrig.errors.LaserSafetyError` (no light);
- a vanished port raises :class:`~labrig.errors.DeviceDisconnected` at once.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from typing import Any

from labrig.drivers._base import DeviceIdentity, LaserSource, note_retry
from labrig.drivers._serial import SerialTransport, config_number
from labrig.errors import (
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    LaserSafetyError,
    ReplyError,
)

#: ``ERR<code>`` meanings (the manual's error table, codes -400 ... -100 shown here without their sign).
ERROR_MEANINGS = {0: "no error", 100: "unrecognized command/query", 102: "syntax error",
                  109: "missing parameter", 200: "execution error", 203: "command protected",
                  220: "invalid parameter", 221: "settings conflict", 241: "device unavailable",
                  256: "file does not exist", 257: "file to open not named",
                  310: "unexpected hardware or software fault", 321: "out of memory", 350: "queue overflow",
                  400: "query unavailable (queries cannot be broadcast)", 500: "CCB fault", 510: "I2C bus fault",
                  520: "controller time out", 900: "CCB message timed out"}
#: SYST:FAUL? bits (the manual's fault table as public OBIS drivers transcribe it).
FAULT_BITS = {0x1: "base plate temperature out of range", 0x2: "diode temperature out of range",
              0x4: "internal temperature out of range", 0x8: "no electrical power to laser diode",
              0x10: "I2C bus error", 0x20: "diode over current", 0x40: "EEPROM checksum error",
              0x80: "EEPROM restored to default settings", 0x100: "bus message buffer overflow",
              0x200: "warm-up time limit exceeded", 0x400: "TE controller driver failure",
              0x800: "CCB (RS-485) bus error", 0x1000: "diode temperature off set point by > 5 C",
              0x2000: "failed to emit at set power level", 0x4000: "negative photodiode readout",
              0x8000: "irrecoverable system failure", 0x10000: "firmware start-up errors",
              0x20000: "watchdog timer reset", 0x40000: "field calibration error",
              0x100000: "output power above limit"}
#: ``SOUR:AM:SOUR?`` replies: constant power / current, external digital, analog, mixed modulation (and the
#: power-feedback variants some heads offer).
OPERATING_MODES = ("CWP", "CWC", "DIGITAL", "ANALOG", "MIXED", "DIGSO", "MIXSO")


class ObisError(DeviceFault):
    """The laser answered ``ERR-<n>``; ``code`` is n, ``meaning`` its text."""


class ObisBusy(ObisError, DeviceBusy):
    """The laser answered ``ERR-241`` (device unavailable)."""


def decode_line(raw: bytes, *, device: str | None = None, port: str | None = None) -> str:
    """One reply line (terminator stripped) as text; ReplyError if it is not printable ASCII."""
    try:
        text = bytes(raw).decode("ascii")
    except UnicodeDecodeError:
        raise ReplyError("reply is not ASCII", reply=bytes(raw), device=device, port=port) from None
    if not text.isprintable():
        raise ReplyError("reply holds control characters", reply=bytes(raw), device=device, port=port)
    return text.strip()


def error_code(line: str) -> int | None:
    """``ERR-100`` (or ``ERR100``) -> 100; None for a line that is not an error reply."""
    if not line.upper().startswith("ERR"):
        return None
    digits = line[3:].lstrip("-").strip()
    return int(digits) if digits.isdigit() and len(digits) <= 6 else -1


#: A reply number: ASCII decimal, optional sign, fraction and exponent (Python's float() also takes digit
#: separators "1_0", non-ASCII digits and "inf", none of which a laser sends).
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def parse_float(line: str, what: str, *, device: str | None = None, port: str | None = None) -> float:
    """A finite number from a reply line, else ReplyError."""
    v = float(line) if _NUMBER.fullmatch(line) else math.nan
    if not math.isfinite(v):
        raise ReplyError(f"{what} reply is not a finite number", reply=line.encode("ascii", "replace"),
                         device=device, port=port)
    return v


def parse_onoff(line: str, what: str, *, device: str | None = None, port: str | None = None) -> bool:
    v = line.upper()
    if v in ("ON", "1"):
        return True
    if v in ("OFF", "0"):
        return False
    raise ReplyError(f"{what} reply is neither ON nor OFF", reply=line.encode("ascii", "replace"),
                     device=device, port=port)


def parse_temperature(line: str, what: str, *, device: str | None = None, port: str | None = None) -> float:
    """A temperature reply in degrees C: ``28.4C`` or a bare number; ``82.5F`` is converted. Else ReplyError."""
    unit = line[-1:].upper() if line[-1:].upper() in ("C", "F") else ""
    value = parse_float(line[:-1] if unit else line, what, device=device, port=port)
    return (value - 32.0) * 5.0 / 9.0 if unit == "F" else value


def parse_hex_word(line: str, what: str, *, device: str | None = None, port: str | None = None) -> int:
    """An OBIS status/fault word (hex digits, optional ``0x``); ReplyError otherwise."""
    s = line[2:] if line.lower().startswith("0x") else line
    if not s or len(s) > 8 or any(c not in "0123456789abcdefABCDEF" for c in s):
        raise ReplyError(f"{what} reply is not a hex word", reply=line.encode("ascii", "replace"),
                         device=device, port=port)
    return int(s, 16)


class ObisLaser(LaserSource):
    """One OBIS head on a serial port.

    Parameters
    ----------
    transport : the open port (115200 8N1, CR LF).
    name : the device's name in the rig.
    line : the rig's name for this laser line (e.g. ``"red"``).
    retries : retries after a timeout or garbled reply (see the module docstring for which commands).
    """

    def __init__(self, transport: SerialTransport, *, name: str = "laser", line: str = "laser",
                 retries: int = 2) -> None:
        if not isinstance(retries, int) or retries < 0:
            raise ConfigError(f"{name}: retries must be an integer >= 0, got {retries!r}")
        self.transport = transport
        self.name = name
        self.line = line
        self.retries = retries
        self._closed = False
        self.command("SYST:COMM:HAND ON")
        self.idn = self.query("*IDN?")
        self.model = self.query("SYST:INF:MOD?")
        self.serial = self.query("SYST:INF:SNUM?")
        self.firmware = self.query("SYST:INF:FVER?")
        self.wavelength_nm = self.query("SYST:INF:WAV?", lambda v: parse_float(
            v.removesuffix("nm"), "SYST:INF:WAV?", device=name, port=transport.url))
        self.max_mw = 1000.0 * self._float("SOUR:POW:LIM:HIGH?")
        self.min_mw = 1000.0 * self._float("SOUR:POW:LIM:LOW?")
        self.off()
        self.command("SOUR:AM:INT CWP")

    # -- exchanges -------------------------------------------------------------------------------------
    def _fail(self, line: str, cmd: str) -> ObisError:
        code = error_code(line)
        meaning = ERROR_MEANINGS.get(code if code is not None else -1, "unknown error")
        cls = ObisBusy if code == 241 else ObisError
        return cls(f"{cmd!r} answered {line} ({meaning})", code=code, meaning=meaning, device=self.name,
                   port=self.transport.url)

    def _read(self) -> str:
        return decode_line(self.transport.read_until(b"\r\n"), device=self.name, port=self.transport.url)

    def _exchange(self, cmd: str, *, query: bool) -> str | None:
        if self._closed:
            raise DeviceDisconnected("the laser is closed; reopen it", device=self.name, port=self.transport.url)
        with self.transport.lock:
            self.transport.write(cmd.encode("ascii") + b"\r\n")
            value = None
            line = self._read()
            if error_code(line) is not None:
                raise self._fail(line, cmd)
            if query:
                value, line = line, self._read()
                if error_code(line) is not None:
                    raise self._fail(line, cmd)
            if line != "OK":
                raise ReplyError(f"{cmd!r}: expected OK", reply=line.encode("ascii"), device=self.name,
                                 port=self.transport.url)
            return value

    def _retrying(self, cmd: str, *, query: bool, parse: Callable[[str], Any] | None = None) -> Any:
        last: DeviceError | None = None
        for _ in range(self.retries + 1):
            if last is not None:
                note_retry(self.name, repr(cmd), last)
            try:
                value = self._exchange(cmd, query=query)
                return value if parse is None or value is None else parse(value)
            except (DeviceTimeout, ReplyError, ObisBusy) as err:
                last = err
                self.transport.drain()
        assert last is not None
        if isinstance(last, ObisBusy):
            raise last
        raise type(last)(f"{cmd!r} failed {self.retries + 1} times; last: {last.reason}", device=self.name,
                         port=self.transport.url)

    def query(self, cmd: str, parse: Callable[[str], Any] | None = None) -> Any:
        """Send a query (``...?``) and return its value line, or ``parse(line)``.

        Retried after timeouts, garbled replies and values ``parse`` rejects (ReplyError).
        """
        value = self._retrying(cmd, query=True, parse=parse)
        assert value is not None
        return value

    def command(self, cmd: str) -> None:
        """Send an idempotent setting and wait for ``OK``; retried after timeouts and garbled replies."""
        self._retrying(cmd, query=False)

    def _float(self, cmd: str) -> float:
        return self.query(cmd, lambda v: parse_float(v, cmd, device=self.name, port=self.transport.url))

    # -- LaserSource -----------------------------------------------------------------------------------
    def identity(self) -> DeviceIdentity:
        return DeviceIdentity(driver="obis", model=self.model, serial=self.serial, firmware=self.firmware,
                              port=self.transport.url,
                              extra={"idn": self.idn, "wavelength_nm": self.wavelength_nm, "max_mw": self.max_mw,
                                     "min_mw": self.min_mw, "line": self.line})

    def set_power_mw(self, mw: float) -> None:
        """Set the power setpoint (mW, within the head's limits). Does not switch emission on."""
        try:
            v = float(mw)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v) or not (self.min_mw <= v <= self.max_mw):
            raise LaserSafetyError(f"{self.name}: power {mw!r} mW is outside this head's range "
                                   f"[{self.min_mw:g}, {self.max_mw:g}] mW; request a power within it",
                                   line=self.line, requested=v if math.isfinite(v) else None, cap=self.max_mw)
        self.command(f"SOUR:POW:LEV:IMM:AMPL {v / 1000.0:.5f}")

    def setpoint_mw(self) -> float:
        """The power setpoint (mW)."""
        return 1000.0 * self._float("SOUR:POW:LEV:IMM:AMPL?")

    def power_mw(self) -> float:
        """The measured output power (mW); 0 while emission is off."""
        return 1000.0 * self._float("SOUR:POW:LEV?")

    def is_on(self) -> bool:
        return self.query("SOUR:AM:STAT?", lambda v: parse_onoff(v, "SOUR:AM:STAT?", device=self.name,
                                                                 port=self.transport.url))

    def diode_current_a(self) -> float:
        """The laser diode current (A, ``SOUR:POW:CURR?``); 0 while emission is off."""
        return self._nonnegative("SOUR:POW:CURR?")

    def current_limits_a(self) -> tuple[float, float]:
        """(threshold, maximum) diode current in A (``SOUR:CURR:LIM:LOW?`` / ``SOUR:CURR:LIM:HIGH?``)."""
        return self._nonnegative("SOUR:CURR:LIM:LOW?"), self._nonnegative("SOUR:CURR:LIM:HIGH?")

    def nominal_power_mw(self) -> float:
        """The head's nominal CW output power (mW, ``SOUR:POW:NOM?``)."""
        return 1000.0 * self._nonnegative("SOUR:POW:NOM?")

    def baseplate_temperature_c(self) -> float:
        """Base plate temperature (degrees C, ``SOUR:TEMP:BAS?``)."""
        return self._temperature("SOUR:TEMP:BAS?")

    def diode_temperature_c(self) -> float:
        """Laser diode temperature (degrees C, ``SOUR:TEMP:DIOD?``; OBIS LX)."""
        return self._temperature("SOUR:TEMP:DIOD?")

    def internal_temperature_c(self) -> float:
        """Internal (electronics) temperature (degrees C, ``SOUR:TEMP:INT?``; OBIS LX)."""
        return self._temperature("SOUR:TEMP:INT?")

    def operating_hours(self) -> float:
        """Hours the head has been powered (``SYST:HOUR?``)."""
        return self._nonnegative("SYST:HOUR?")

    def diode_hours(self) -> float:
        """Hours the laser diode has been emitting (``SYST:DIOD:HOUR?``)."""
        return self._nonnegative("SYST:DIOD:HOUR?")

    def operating_mode(self) -> str:
        """The operating mode (``SOUR:AM:SOUR?``): one of :data:`OPERATING_MODES`."""
        def parse(v: str) -> str:
            if v.upper() not in OPERATING_MODES:
                raise ReplyError("SOUR:AM:SOUR? reply is not an operating mode", reply=v.encode("ascii", "replace"),
                                 device=self.name, port=self.transport.url)
            return v.upper()
        return self.query("SOUR:AM:SOUR?", parse)

    def _nonnegative(self, cmd: str) -> float:
        def parse(v: str) -> float:
            x = parse_float(v, cmd, device=self.name, port=self.transport.url)
            if x < 0:
                raise ReplyError(f"{cmd} reply is negative", reply=v.encode("ascii", "replace"), device=self.name,
                                 port=self.transport.url)
            return x
        return self.query(cmd, parse)

    def _temperature(self, cmd: str) -> float:
        return self.query(cmd, lambda v: parse_temperature(v, cmd, device=self.name, port=self.transport.url))

    def interlock_closed(self) -> bool:
        """Whether the remote interlock is closed (``SYST:LOCK?`` = ON; meaning **unconfirmed**)."""
        return self.query("SYST:LOCK?", lambda v: parse_onoff(v, "SYST:LOCK?", device=self.name,
                                                              port=self.transport.url))

    def on(self) -> None:
        """Start emission. Refused (LaserSafetyError) with the interlock open; never re-sent blindly."""
        try:
            self._exchange("SOUR:AM:STAT ON", query=False)
            return
        except ObisError as err:
            if not self.interlock_closed():
                raise LaserSafetyError(f"{self.name}: emission refused: the interlock is open ({err.reason}); "
                                       "close the interlock first", line=self.line) from None
            raise
        except (DeviceTimeout, ReplyError) as err:
            self.transport.drain()
            lost = err
        if not self.is_on():
            raise type(lost)(f"'SOUR:AM:STAT ON' got no valid reply ({lost.reason}) and the laser reports "
                             "emission OFF; it was not re-sent", device=self.name, port=self.transport.url)

    def off(self) -> None:
        """Stop emission (``SOUR:AM:STAT OFF``, re-sent until acknowledged; safe at any time)."""
        self.command("SOUR:AM:STAT OFF")

    def status_word(self) -> int:
        return self.query("SYST:STAT?", lambda v: parse_hex_word(v, "SYST:STAT?", device=self.name,
                                                                 port=self.transport.url))

    def fault_word(self) -> int:
        return self.query("SYST:FAUL?", lambda v: parse_hex_word(v, "SYST:FAUL?", device=self.name,
                                                                 port=self.transport.url))

    def faults(self) -> list[str]:
        """Active interlock and fault conditions as readable strings; empty when ready."""
        out = [] if self.interlock_closed() else ["interlock open"]
        word = self.fault_word()
        out += [text for bit, text in FAULT_BITS.items() if word & bit]
        known = sum(FAULT_BITS)
        if word & ~known:
            out.append(f"fault bits 0x{word & ~known:X}")
        return out

    def state(self) -> dict[str, Any]:
        return {"on": self.is_on(), "setpoint_mw": self.setpoint_mw(), "power_mw": self.power_mw(),
                "faults": self.faults()}

    def close(self) -> None:
        """Switch emission off (best effort) and close the port. Idempotent."""
        if self._closed:
            return
        try:
            self.off()
        except DeviceError:
            pass
        finally:
            self._closed = True
            self.transport.close()


def from_config(name: str, cfg: Mapping[str, Any]) -> ObisLaser:
    """Open the OBIS laser a rig configuration describes.

    ``cfg`` keys: ``port`` (required), ``line`` (default: the device name), ``wavelength_nm`` (optional:
    checked against the head's own report, 1 nm tolerance), ``baudrate`` (115200), ``timeout_s`` (1.0),
    ``retries`` (2). Other keys (``kind``, ``channels``, power caps, ``world``, ...) belong to the rig.
    """
    port = cfg.get("port")
    if not isinstance(port, str) or not port:
        raise ConfigError(f"device {name!r}: 'port' is missing; set it to /dev/ttyACM0, COM4 or a sim:// URL")
    baud = config_number(cfg, "baudrate", 115200, device=name, integer=True, lo=1)
    timeout = config_number(cfg, "timeout_s", 1.0, device=name)
    retries = config_number(cfg, "retries", 2, device=name, integer=True, lo=0)
    want = None if cfg.get("wavelength_nm") is None else config_number(cfg, "wavelength_nm", 0, device=name)
    transport = SerialTransport(port, device=name, baudrate=baud, timeout_s=timeout, terminator=b"\r\n")
    try:
        laser = ObisLaser(transport, name=name, line=str(cfg.get("line", name)), retries=retries)
        if want is not None and abs(want - laser.wavelength_nm) > 1.0:
            laser.close()
            raise ConfigError(f"device {name!r}: the rig says wavelength_nm = {want}, but the head at {port} "
                              f"reports {laser.wavelength_nm:g} nm; fix the rig file or the port")
        return laser
    except BaseException:
        transport.close()
        raise
