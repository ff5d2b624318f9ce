"""Thorlabs CLD101x laser-diode controller (CLD1010LP, CLD1011LP, CLD1015): SCPI over USBTMC.

One controller drives one laser diode, which is one laser line of the rig. The driver speaks SCPI
(docs/devices.md §2.3: sources CLD-A, CLD-B, ITC-A..D; the official programmer's reference was not retrieved, so
the command subset is the one those sources agree on) through :class:`labrig.drivers._usbtmc.USBTMCTransport`.

Units: the API is in mA and mW, the wire in A (``SOUR:CURR 0.045000`` sets 45 mA).

Power. The controller sets a current, not a power. The API's mW come from the diode's light-current curve
above threshold, ``P = slope · (I − I_th)`` (Coldren, Corzine & Mashanovitch, *Diode Lasers and Photonic
Integrated Circuits*, 2nd ed., eq. 2.40: P = η_d (hν/q)(I − I_th); the slope η_d hν/q in mW/mA), with
``slope_mw_per_ma`` and ``threshold_ma`` measured with a power meter and written in the rig configuration.
``set_power_mw(P)`` sets I = I_th + P/slope (and I = 0 for P = 0, so a laser set to zero also emits no
spontaneous light); ``power_mw()`` converts the *measured* LD current (``SENS3:CURR:DATA?``, 0 while off).

Safety. ``on()`` refuses, with a :class:`~labrig.errors.DeviceFault` naming the condition, while the TEC is
off, the interlock is open or the keylock is off, and checks that the output really is on. Setpoints above
the configured current limit are refused before anything is sent (:class:`~labrig.errors.LaserSafetyError`);
the limit is also written to the controller (``SOUR:CURR:LIM``) at open. Every command is followed by
``SYST:ERR?`` until the queue is empty; an error entry raises DeviceFault with the SCPI code.

Faults and what the driver does (tests in ``tests/usb/test_cld101x_faults.py``):

* no reply / late reply beyond the timeout / garbled or truncated reply to a query: the transport aborts the
  transfer; the driver clears the device's error queue and retries the query once, then raises
  DeviceTimeout or ReplyError. ``SYST:ERR?`` is never retried (reading it pops the queue).
* a garbled reply is caught where the reply has a form to check (numbers, 0/1, ``<code>,"<text>"``,
  four ``*IDN?`` fields); corruption inside free text (a model name) cannot be detected at this level.
* busy (the device NAKs the command): nothing was executed, so the command is sent once more, then
  :class:`~labrig.errors.DeviceBusy` is raised.
* disconnect: :class:`~labrig.errors.DeviceDisconnected`, never retried (the laser may still be on; the
  LaserGuard marks the line unsafe). :meth:`CLD101x.reconnect` finds the controller again by serial, at
  whatever address it came back.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from labrig.drivers._base import DeviceIdentity, LaserSource, note_retry
from labrig.drivers._usbtmc import USBTMCTransport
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

T = TypeVar("T")
THORLABS_VID = 0x1313
CLD101X_PID = 0x804F  # docs/devices.md §2.1 [CLD-B]
_ERR = re.compile(r"""^\s*([+-]?\d+)\s*,\s*(["'])(.*)\2\s*$""")
_NUM = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")  # NR1/NR2/NR3, ASCII only
_SCPI_SPACE = " \t\r\n"  # what a reply may carry around a number (str.strip() would take \x1c-\x1f too)


def parse_error_reply(text: str) -> tuple[int, str]:
    """Parse a ``SYST:ERR?`` reply ``<code>,"<text>"`` (either quote style) into (code, text).

    Raises :class:`~labrig.errors.ReplyError` for anything else.
    """
    m = _ERR.match(text)
    if m is None:
        raise ReplyError('SYST:ERR? reply is not <code>,"<text>"', reply=text.encode("ascii", "replace"))
    return int(m.group(1)), m.group(3)


def parse_number(text: str, *, what: str = "reply") -> float:
    """Parse an SCPI NR1/NR2/NR3 number; raise ReplyError for anything else, NaN or Inf included."""
    t = text.strip(_SCPI_SPACE)
    if _NUM.fullmatch(t) is None:
        raise ReplyError(f"{what} is not a number", reply=text.encode("ascii", "replace"))
    value = float(t)
    if not math.isfinite(value):
        raise ReplyError(f"{what} is not a finite number", reply=text.encode("ascii", "replace"))
    return value


def parse_bool(text: str, *, what: str = "reply") -> bool:
    """Parse an SCPI boolean reply ``0``/``1``."""
    t = text.strip()
    if t == "1":
        return True
    if t == "0":
        return False
    raise ReplyError(f"{what} is not 0 or 1", reply=text.encode("ascii", "replace"))


def parse_idn(text: str) -> tuple[str, str, str, str]:
    """Split an ``*IDN?`` reply into (maker, model, serial, firmware); ReplyError unless 4 non-empty fields."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 4 or not all(parts):
        raise ReplyError("*IDN? reply is not maker,model,serial,firmware", reply=text.encode("ascii", "replace"))
    return parts[0], parts[1], parts[2], parts[3]


def _positive(label: str, value: Any, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{label} = {value!r} must be a number") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{label} = {value!r} must be a finite number {'>=' if allow_zero else '>'} 0")
    return v


class CLD101x(LaserSource):
    """A CLD101x controller driving one laser line.

    Parameters
    ----------
    transport : an open USBTMC transport to the controller.
    name : the device's name in the rig configuration.
    line : the laser line (e.g. "green").
    wavelength_nm : the diode's wavelength, nm.
    slope_mw_per_ma : slope efficiency above threshold, mW/mA (> 0).
    threshold_ma : threshold current, mA (>= 0).
    current_limit_ma : the highest current the driver will set, mA; written to the controller at open.
        ``None``: read the controller's own limit.
    retries : extra attempts for a failed query (timeout, garbled) or a busy command.
    """

    def __init__(self, transport: USBTMCTransport, *, name: str = "cld101x", line: str = "laser",
                 wavelength_nm: float = 0.0, slope_mw_per_ma: float = 1.0, threshold_ma: float = 0.0,
                 current_limit_ma: float | None = None, retries: int = 1) -> None:
        self.transport = transport
        self.name = name
        self.line = line
        self.wavelength_nm = _positive("wavelength_nm", wavelength_nm, allow_zero=True)
        self.slope_mw_per_ma = _positive("slope_mw_per_ma", slope_mw_per_ma)
        self.threshold_ma = _positive("threshold_ma", threshold_ma, allow_zero=True)
        if not isinstance(retries, int) or retries < 0:
            raise ConfigError(f"retries = {retries!r} must be an integer >= 0")
        self.retries = retries
        self.stale_errors: list[tuple[int, str]] = []
        maker, model, serial, firmware = self._query("*IDN?", parse_idn)
        self._identity = DeviceIdentity(driver="cld101x", model=model, serial=serial, firmware=firmware,
                                        port=transport.port, extra={"maker": maker, "line": line,
                                                                    "wavelength_nm": self.wavelength_nm})
        self.stale_errors = self.errors()  # entries left from before we opened it
        if current_limit_ma is not None:
            self.set_current_limit_ma(current_limit_ma)
        else:
            self._limit_ma = self.current_limit_ma()

    # -- construction ------------------------------------------------------------------------------------
    @classmethod
    def open(cls, *, vid: int = THORLABS_VID, pid: int = CLD101X_PID, serial: str | None = None,
             backend: Any = None, timeout_s: float = 2.0, name: str = "cld101x", **kw: Any) -> CLD101x:
        """Find the controller on the USB and open it (see :class:`CLD101x` for ``kw``)."""
        transport = USBTMCTransport(vid=vid, pid=pid, serial=serial, backend=backend, timeout_s=timeout_s,
                                    name=name)
        try:
            return cls(transport, name=name, **kw)
        except BaseException:
            transport.close()
            raise

    # -- low level -------------------------------------------------------------------------------------------
    def _err(self, exc: DeviceError) -> DeviceError:
        if exc.device is None:
            exc.device = self.name
        return exc

    def _query(self, command: str, parse: Callable[[str], T] | None = None) -> Any:
        """Query and parse (``parse`` raises ReplyError for a bad reply); retried as documented above."""
        error_query = command.upper().startswith(("SYST:ERR", "SYSTEM:ERROR"))
        attempts = 1 if error_query else 1 + self.retries
        for i in range(attempts):
            try:
                reply = self.transport.query(command)
                return reply if parse is None else parse(reply)
            except (DeviceTimeout, ReplyError, DeviceBusy) as err:
                if not error_query:
                    self._drain_quietly()  # the failed exchange's -420/-410 entries are not the next command's
                if i + 1 >= attempts:
                    raise self._err(err) from None
                note_retry(self.name, repr(command), err)
        raise AssertionError("unreachable")

    def _write(self, command: str) -> None:
        for i in range(1 + self.retries):
            try:
                self.transport.write(command)
                return
            except DeviceBusy as err:
                if i >= self.retries:
                    raise self._err(err) from None
                note_retry(self.name, repr(command), err)

    def _drain_quietly(self) -> None:
        try:
            self.errors()
        except (DeviceTimeout, ReplyError, DeviceBusy):
            pass

    def errors(self, *, limit: int = 64) -> list[tuple[int, str]]:
        """Drain the error queue with ``SYST:ERR?`` until ``0``; return the entries, oldest first."""
        out: list[tuple[int, str]] = []
        for _ in range(limit):
            code, text = self._query("SYST:ERR?", parse_error_reply)
            if code == 0:
                return out
            out.append((code, text))
        raise ReplyError(f"SYST:ERR? still reports errors after {limit} reads", device=self.name,
                         port=self.transport.port)

    def command(self, command: str) -> None:
        """Send one SCPI command, then drain the error queue; an entry raises DeviceFault with its code."""
        self._write(command)
        errs = self.errors()
        if errs:
            code, text = errs[0]
            raise DeviceFault(f"{command!r} was refused: {code},{text!r}"
                              + (f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""),
                              code=code, meaning=text, device=self.name, port=self.transport.port)

    def query_number(self, command: str) -> float:
        return float(self._query(command, lambda r: parse_number(r, what=f"reply to {command}")))

    def query_bool(self, command: str) -> bool:
        return bool(self._query(command, lambda r: parse_bool(r, what=f"reply to {command}")))

    # -- identity / state ----------------------------------------------------------------------------------
    def identity(self) -> DeviceIdentity:
        return self._identity

    def state(self) -> dict[str, Any]:
        return {"on": self.is_on(), "current_ma": self.current_ma(), "current_limit_ma": self._limit_ma,
                "power_mw": self.power_mw(), "tec_on": self.tec_on(), "faults": self.faults()}

    # -- current ---------------------------------------------------------------------------------------------
    def current_limit_ma(self) -> float:
        """The controller's LD current limit (``SOUR:CURR:LIM?``), mA."""
        self._limit_ma = self.query_number("SOUR:CURR:LIM?") * 1000.0
        return self._limit_ma

    def set_current_limit_ma(self, ma: float) -> None:
        """Set the LD current limit (mA); the driver refuses setpoints above it."""
        ma = _positive("current_limit_ma", ma, allow_zero=True)
        self.command(f"SOUR:CURR:LIM {ma / 1000.0:.6f}")
        self._limit_ma = ma

    def set_current_ma(self, ma: float) -> None:
        """Set the LD current setpoint (mA). Above the limit: LaserSafetyError, nothing sent."""
        try:
            ma = float(ma)
        except (TypeError, ValueError):
            raise LaserSafetyError(f"current {ma!r} mA is not a number", line=self.line) from None
        if not math.isfinite(ma) or ma < 0:
            raise LaserSafetyError(f"current {ma!r} mA must be a finite number >= 0", line=self.line)
        if ma > self._limit_ma + 1e-9:
            raise LaserSafetyError(f"current {ma:g} mA exceeds the {self._limit_ma:g} mA limit of {self.name}; "
                                   "lower the power or raise current_limit_ma in the rig configuration",
                                   line=self.line, requested=ma, cap=self._limit_ma)
        self.command(f"SOUR:CURR {ma / 1000.0:.6f}")

    def current_ma(self) -> float:
        """The LD current setpoint (``SOUR:CURR?``), mA."""
        return self.query_number("SOUR:CURR?") * 1000.0

    def measured_current_ma(self) -> float:
        """The measured LD current (``SENS3:CURR:DATA?``), mA; 0 while the output is off."""
        return self.query_number("SENS3:CURR:DATA?") * 1000.0

    # -- power (LaserSource) ---------------------------------------------------------------------------------
    def current_for_power_ma(self, mw: float) -> float:
        """I = I_th + P/slope for P > 0, 0 for P = 0 (Coldren et al. eq. 2.40 inverted), mA."""
        if not (math.isfinite(mw) and mw >= 0):
            raise LaserSafetyError(f"power {mw!r} mW must be a finite number >= 0", line=self.line)
        return 0.0 if mw == 0 else self.threshold_ma + mw / self.slope_mw_per_ma

    def power_for_current_mw(self, ma: float) -> float:
        """P = slope·(I − I_th) above threshold, 0 below (Coldren et al. eq. 2.40), mW."""
        return self.slope_mw_per_ma * max(ma - self.threshold_ma, 0.0)

    def set_power_mw(self, mw: float) -> None:
        self.set_current_ma(self.current_for_power_ma(float(mw)))

    def power_mw(self) -> float:
        return self.power_for_current_mw(self.measured_current_ma())

    # -- output and protections ------------------------------------------------------------------------------
    def tec_on(self) -> bool:
        return self.query_bool("OUTP2?")

    def set_tec(self, on: bool) -> None:
        """Switch the TEC output (``OUTP2``); switching it off also switches the LD off on the controller."""
        self.command(f"OUTP2 {'ON' if on else 'OFF'}")

    def interlock_open(self) -> bool:
        return self.query_bool("OUTP:PROT:INTL:TRIP?")

    def keylock_tripped(self) -> bool:
        return self.query_bool("OUTP:PROT:KEYL:TRIP?")

    def faults(self) -> list[str]:
        """Conditions that keep the LD from switching on: "TEC off", "interlock open", "keylock off"."""
        out = []
        if not self.tec_on():
            out.append("TEC off")
        if self.interlock_open():
            out.append("interlock open")
        if self.keylock_tripped():
            out.append("keylock off")
        return out

    def is_on(self) -> bool:
        return self.query_bool("OUTP?")

    def on(self) -> None:
        """Switch the LD output on; DeviceFault naming the condition when the controller is not ready."""
        blocking = self.faults()
        if blocking:
            raise DeviceFault(f"{self.name} cannot switch on: {', '.join(blocking)}; "
                              + {"TEC off": "switch the TEC on first (OUTP2 ON)",
                                 "interlock open": "close the interlock",
                                 "keylock off": "turn the key switch on"}[blocking[0]],
                              code=blocking[0], meaning=", ".join(blocking), device=self.name,
                              port=self.transport.port)
        self.command("OUTP ON")
        if not self.is_on():
            raise DeviceFault(f"{self.name}: OUTP ON was accepted but the output reads off", device=self.name,
                              port=self.transport.port)

    def off(self) -> None:
        """Switch the LD output off and confirm it. Retries once on a failed exchange; never on a lost link."""
        last: DeviceError | None = None
        for _ in range(2):
            try:
                self.command("OUTP OFF")
                if not self.is_on():
                    return
                last = DeviceFault(f"{self.name}: OUTP OFF was accepted but the output still reads on",
                                   device=self.name, port=self.transport.port)
            except DeviceDisconnected:
                raise
            except DeviceError as err:
                last = err
        assert last is not None
        raise last

    # -- lifecycle ---------------------------------------------------------------------------------------------
    def reconnect(self) -> None:
        """Find the controller again by VID/PID/serial (after a disconnect; the address may differ)."""
        self.transport.reopen()
        self._drain_quietly()

    def close(self) -> None:
        """Switch the output off (best effort) and release the USB interface. Idempotent."""
        if self.transport.is_open:
            try:
                self.off()
            except DeviceError:
                pass  # closing must not fail; a LaserGuard reports a laser it could not confirm off
        self.transport.close()


def from_config(name: str, cfg: Mapping[str, Any]) -> CLD101x:
    """Open a CLD101x from its rig-configuration table.

    Keys: ``vid`` (default 0x1313), ``pid`` (default 0x804F), ``serial``, ``backend`` (a pyusb backend
    object already resolved by the rig, or None for libusb), ``line``, ``wavelength_nm``,
    ``slope_mw_per_ma``, ``threshold_ma``, ``current_limit_ma``, optional ``timeout_s``. Other keys of the
    table (kind, driver, channels, caps, ...) belong to the rig and are ignored here.
    """
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"devices.{name}: the configuration must be a table")
    missing = [k for k in ("slope_mw_per_ma", "threshold_ma", "current_limit_ma") if k not in cfg]
    if missing:
        raise ConfigError(f"devices.{name}: missing {', '.join(missing)} (a CLD101x needs the diode's slope and "
                          "threshold, measured with a power meter, and a current limit in mA)")
    backend = cfg.get("backend")
    if isinstance(backend, str):
        raise ConfigError(f"devices.{name}: backend = {backend!r} must be resolved to a pyusb backend object "
                          "by the rig (\"sim\"), or left out for libusb")
    vid, pid = cfg.get("vid", THORLABS_VID), cfg.get("pid", CLD101X_PID)
    for label, v in (("vid", vid), ("pid", pid)):
        if not isinstance(v, int) or isinstance(v, bool):
            raise ConfigError(f"devices.{name}: {label} = {v!r} must be an integer such as 0x1313")
    serial = cfg.get("serial")
    return CLD101x.open(vid=vid, pid=pid, serial=None if serial is None else str(serial), backend=backend,
                        timeout_s=_positive(f"devices.{name}.timeout_s", cfg.get("timeout_s", 2.0)), name=name,
                        line=str(cfg.get("line", name)), wavelength_nm=cfg.get("wavelength_nm", 0.0),
                        slope_mw_per_ma=cfg["slope_mw_per_ma"], threshold_ma=cfg["threshold_ma"],
                        current_limit_ma=cfg["current_limit_ma"])
