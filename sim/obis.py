"""Simulated Coherent OBIS laser: SCPI-like text over a virtual COM port, byte for byte.

Wire behaviour (``docs/devices.md`` §2.4, from python-microscope's OBIS driver and an open-source
C++ OBIS driver): commands end with CR LF (a lone CR or LF is accepted too), replies end with CR LF. With
``SYSTem:COMMunicate:HANDshaking ON`` every command is acknowledged with ``OK``; a query answers its value
line and then ``OK``. An error answers ``ERR-<n>`` instead (no ``OK``). SCPI short and long forms are
interchangeable and case-insensitive (``SOUR:AM:STAT ON`` = ``source:am:state on``).

**Unconfirmed points, made parameters here:** the ``ERR-<n>`` format and numbers (100 unrecognized command,
102 syntax error, 109 missing parameter, 220 invalid parameter, 221 settings conflict, 241 device
unavailable, as that C++ driver lists them), the handshake default, number formats (``%.5f`` W), the
``*IDN?`` and model strings, the 8-hex-digit ``SYST:STAT?``/``SYST:FAUL?`` words, ``SYST:LOCK?`` answering
``ON`` for a closed (safe) interlock, and that switching on with an open interlock is refused with
``ERR-221``.

URL (``sim://obis?...``), every key optional:

============  ========================================================================================
key           meaning (default)
============  ========================================================================================
world         simulated world (``default``)
line          laser line name in the world (``red``)
wavelength    nm (``637``)
max_mw        ``SOUR:POW:LIM:HIGH`` in mW (``100``)
min_mw        ``SOUR:POW:LIM:LOW`` in mW (``0``)
serial        serial number (``OBIS-SIM-0001``)
firmware      firmware version (``1.0.5``)
handshake     initial handshaking state (``on``)
interlock     ``closed`` or ``open`` (``closed``)
cdrh          CDRH 5 s emission delay (``off``)
faults        name of a registered fault plan
============  ========================================================================================
"""

from __future__ import annotations

import re
from collections.abc import Callable

from labrig.errors import ConfigError
from labrig.sim._serial_host import Reply, SerialDeviceModel, query_bool, query_float, world_for
from labrig.sim.clock import SimClock

# SYST:STAT? bits and SYST:FAUL? bits (open-source C++ OBIS driver's enums; **unconfirmed**)
STATUS_BITS = {"fault": 0x1, "emission": 0x2, "ready": 0x4, "standby": 0x8, "cdrh_delay": 0x10,
               "error_queued": 0x40, "warmed_up": 0x100}
FAULT_BITS = {0x1: "base plate temperature out of range", 0x2: "diode temperature out of range",
              0x4: "internal temperature out of range", 0x8: "no electrical power to laser diode",
              0x20: "diode over current", 0x2000: "failed to emit at set power level",
              0x100000: "output power above limit"}
ERRORS = {100: "unrecognized command/query", 102: "syntax error", 109: "missing parameter",
          220: "invalid parameter", 221: "settings conflict", 241: "device unavailable"}


def _nodes(pattern: str) -> list[tuple[str, str, bool]]:
    """``"SOURce:POWer:LEVel[:IMMediate]:AMPLitude"`` -> [(short, long, optional), ...]."""
    out = []
    for optional, plain in re.findall(r"\[:?([^\]]+)\]|([^:\[\]]+)", pattern):
        word = optional or plain
        short = "".join(c for c in word if c.isupper() or c in "*?")
        out.append((short or word.upper(), word.upper(), bool(optional)))
    return out


def _match(nodes: list[tuple[str, str, bool]], tokens: list[str]) -> bool:
    if not nodes:
        return not tokens
    short, long_, opt = nodes[0]
    if tokens:
        tok = tokens[0].rstrip("0123456789") if tokens[0][-1:] == "1" else tokens[0]
        if tok in (short, long_) and _match(nodes[1:], tokens[1:]):
            return True
    return opt and _match(nodes[1:], tokens)


class ObisModel(SerialDeviceModel):
    """One OBIS laser head.

    Parameters
    ----------
    clock : simulated clock.
    world : world whose laser ``line`` it switches (None: no world).
    line : the laser line's name in the world.
    wavelength_nm, max_mw, min_mw : head data.
    serial, firmware : identity.
    handshake : initial handshaking state.
    interlock_closed : the remote interlock (tests may change it on the live model).
    cdrh : CDRH 5 s delay before emission.
    """

    def __init__(self, *, clock: SimClock, world=None, line: str = "red",  # noqa: ANN001
                 wavelength_nm: float = 637.0, max_mw: float = 100.0, min_mw: float = 0.0,
                 serial: str = "OBIS-SIM-0001", firmware: str = "1.0.5", handshake: bool = True,
                 interlock_closed: bool = True, cdrh: bool = False) -> None:
        super().__init__(clock)
        if not (0 <= min_mw < max_mw):
            raise ConfigError(f"sim://obis: need 0 <= min_mw < max_mw, got {min_mw}, {max_mw}")
        self.world, self.line = world, line
        self.wavelength_nm, self.max_mw, self.min_mw = float(wavelength_nm), float(max_mw), float(min_mw)
        self.serial_number, self.firmware = serial, firmware
        self.handshake, self.interlock_closed, self.cdrh = handshake, interlock_closed, cdrh
        self.autostart = False
        self.emission = False  # SOUR:AM:STAT
        self.emission_from = 0.0  # clock time emission actually starts (CDRH delay)
        self.setpoint_w = 0.0
        self.mode = "CWP"
        self.sleep_off = True  # SOUR:TEMP:APR (ON = out of sleep)
        self.fault_word = 0
        self.error_count = 0
        self.hours = 12.5
        self._buf = b""
        self._table: list[tuple[list[tuple[str, str, bool]], bool, Callable[[str], str | None]]] = []
        for pattern, handler in self._commands().items():
            query = pattern.endswith("?")
            self._table.append((_nodes(pattern.rstrip("?")), query, handler))
        self._publish()

    # -- state -----------------------------------------------------------------------------------------
    def emitting(self) -> bool:
        return self.emission and self.interlock_closed and self.clock.now() >= self.emission_from

    def _publish(self) -> None:
        if self.world is not None:
            self.world.set_laser(self.line, on=self.emitting(), power_mw=self.setpoint_w * 1000.0)

    def set_interlock(self, closed: bool) -> None:
        """Open or close the remote interlock; opening it stops emission (as a real interlock does)."""
        self.interlock_closed = bool(closed)
        if not closed:
            self.emission = False
        self._publish()

    # -- framing ---------------------------------------------------------------------------------------
    def feed(self, data: bytes, wall_time: float) -> list[str]:
        self._buf += data
        out = []
        while True:
            cut = [i for i in (self._buf.find(b"\r"), self._buf.find(b"\n")) if i >= 0]
            if not cut:
                break
            i = min(cut)
            line, self._buf = self._buf[:i], self._buf[i + 1:]
            text = line.decode("latin-1").strip()
            if text:
                out.append(text)
        return out

    def _line(self, text: str) -> Reply:
        return Reply(text.encode("latin-1") + b"\r\n")

    def _err(self, code: int) -> list[Reply]:
        self.error_count += 1
        return [self._line(f"ERR-{code}")]

    def busy_reply(self, command: str) -> list[Reply]:
        return self._err(241)

    def execute(self, command: str) -> list[Reply]:
        header, _, arg = command.strip().partition(" ")
        arg = arg.strip()
        query = header.endswith("?")
        tokens = [t for t in header.rstrip("?").upper().lstrip(":").split(":")]
        if not all(tokens):
            return self._err(102)
        for nodes, is_query, handler in self._table:
            if is_query == query and _match(nodes, tokens):
                try:
                    value = handler(arg)
                except _ScpiError as err:
                    return self._err(err.code)
                self._publish()
                replies = [] if value is None else [self._line(value)]
                if self.handshake:
                    replies.append(self._line("OK"))
                return replies
        return self._err(100)

    # -- commands --------------------------------------------------------------------------------------
    def _commands(self) -> dict[str, Callable[[str], str | None]]:
        w = lambda v: f"{v:.5f}"  # noqa: E731 - W with 5 decimals (python-microscope writes %.5f)
        return {
            "*IDN?": lambda a: f"Coherent, Inc - OBIS {self.wavelength_nm:g}nm {self.max_mw:g}mW - "
                               f"{self.firmware}",
            "*RST": self._reset,
            "SYSTem:INFormation:MODel?": lambda a: f"OBIS {self.wavelength_nm:g}nm LX {self.max_mw:g}mW",
            "SYSTem:INFormation:SNUMber?": lambda a: self.serial_number,
            "SYSTem:INFormation:FVERsion?": lambda a: self.firmware,
            "SYSTem:INFormation:WAVelength?": lambda a: f"{self.wavelength_nm:g}",
            "SYSTem:INFormation:POWer?": lambda a: w(self.max_mw / 1000),
            "SOURce:POWer:NOMinal?": lambda a: w(self.max_mw / 1000),
            "SOURce:POWer:LIMit:HIGH?": lambda a: w(self.max_mw / 1000),
            "SOURce:POWer:LIMit:LOW?": lambda a: w(self.min_mw / 1000),
            "SOURce:AM:STATe": self._set_state,
            "SOURce:AM:STATe?": lambda a: "ON" if self.emission else "OFF",
            "SOURce:AM:INTernal": lambda a: self._set_mode(a, ("CWP", "CWC")),
            "SOURce:AM:EXTernal": lambda a: self._set_mode(a, ("DIGITAL", "ANALOG", "MIXED")),
            "SOURce:AM:SOURce?": lambda a: self.mode,
            "SOURce:POWer:LEVel[:IMMediate]:AMPLitude": self._set_power,
            "SOURce:POWer:LEVel[:IMMediate]:AMPLitude?": lambda a: w(self.setpoint_w),
            "SOURce:POWer:LEVel?": lambda a: w(self.setpoint_w if self.emitting() else 0.0),
            "SYSTem:STATus?": lambda a: f"{self._status_word():08X}",
            "SYSTem:FAULt?": lambda a: f"{self.fault_word:08X}",
            "SYSTem:LOCK?": lambda a: "ON" if self.interlock_closed else "OFF",
            "SYSTem:COMMunicate:HANDshaking": lambda a: self._set_flag("handshake", a),
            "SYSTem:COMMunicate:HANDshaking?": lambda a: "ON" if self.handshake else "OFF",
            "SYSTem:AUTostart": lambda a: self._set_flag("autostart", a),
            "SYSTem:AUTostart?": lambda a: "ON" if self.autostart else "OFF",
            "SYSTem:CDRH": lambda a: self._set_flag("cdrh", a),
            "SYSTem:CDRH?": lambda a: "ON" if self.cdrh else "OFF",
            "SOURce:TEMPerature:APRobe": lambda a: self._set_flag("sleep_off", a),
            "SOURce:TEMPerature:APRobe?": lambda a: "ON" if self.sleep_off else "OFF",
            "SYSTem:ERRor:CLEar": self._clear_errors,
            "SYSTem:ERRor:COUNt?": lambda a: str(self.error_count),
            "SYSTem:HOURs?": lambda a: f"{self.hours:.2f}",
        }

    def _status_word(self) -> int:
        s = STATUS_BITS["warmed_up"]
        if self.fault_word:
            s |= STATUS_BITS["fault"]
        if self.emitting():
            s |= STATUS_BITS["emission"]
        if self.interlock_closed and not self.fault_word:
            s |= STATUS_BITS["ready"]
        if not self.emission:
            s |= STATUS_BITS["standby"]
        if self.emission and self.clock.now() < self.emission_from:
            s |= STATUS_BITS["cdrh_delay"]
        if self.error_count:
            s |= STATUS_BITS["error_queued"]
        return s

    @staticmethod
    def _onoff(a: str) -> bool:
        v = a.upper()
        if v in ("ON", "1"):
            return True
        if v in ("OFF", "0"):
            return False
        raise _ScpiError(109 if not v else 220)

    def _set_flag(self, attr: str, a: str) -> None:
        setattr(self, attr, self._onoff(a))

    def _set_state(self, a: str) -> None:
        on = self._onoff(a)
        if on and not self.interlock_closed:
            raise _ScpiError(221)
        if on and not self.emission:
            self.emission_from = self.clock.now() + (5.0 if self.cdrh else 0.0)
        self.emission = on

    def _set_mode(self, a: str, allowed: tuple[str, ...]) -> None:
        v = a.upper()
        for m in allowed:
            if v and (m.startswith(v) and len(v) >= 3):
                self.mode = m
                return
        raise _ScpiError(109 if not v else 220)

    def _set_power(self, a: str) -> None:
        if not a:
            raise _ScpiError(109)
        try:
            v = float(a)
        except ValueError:
            raise _ScpiError(220) from None
        if not (self.min_mw / 1000 <= v <= self.max_mw / 1000):
            raise _ScpiError(220)
        self.setpoint_w = v

    def _reset(self, a: str) -> None:
        self.emission, self.setpoint_w, self.mode = False, 0.0, "CWP"

    def _clear_errors(self, a: str) -> None:
        self.error_count = 0


class _ScpiError(Exception):
    def __init__(self, code: int) -> None:
        self.code = code
        super().__init__(code)


def model_from_query(query: dict[str, str]) -> ObisModel:
    """Build the laser for a ``sim://obis?...`` URL (keys in the module docstring)."""
    known = {"world", "line", "wavelength", "max_mw", "min_mw", "serial", "firmware", "handshake",
             "interlock", "cdrh", "faults"}
    unknown = set(query) - known
    if unknown:
        raise ConfigError(f"sim://obis: unknown URL key(s) {sorted(unknown)}; known: {sorted(known)}")
    interlock = (query.get("interlock") or "closed").lower()
    if interlock not in ("closed", "open"):
        raise ConfigError(f"sim://obis interlock={interlock!r}; use closed or open")
    world = world_for(query)
    return ObisModel(clock=world.clock, world=world, line=query.get("line") or "red",
                     wavelength_nm=query_float(query, "wavelength", 637.0, lo=100, hi=3000),
                     max_mw=query_float(query, "max_mw", 100.0, lo=1e-6, hi=1e6),
                     min_mw=query_float(query, "min_mw", 0.0, lo=0.0, hi=1e6),
                     serial=query.get("serial") or "OBIS-SIM-0001", firmware=query.get("firmware") or "1.0.5",
                     handshake=query_bool(query, "handshake", True), interlock_closed=interlock == "closed",
                     cdrh=query_bool(query, "cdrh", False))
