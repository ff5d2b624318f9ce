"""Simulated Coherent OBIS LX laser head on its virtual COM port: the host command set, byte for byte.

The command set is the one public OBIS clients send and cite from the command index ("Host Interface"
chapter) of Coherent's *OBIS LX/LS Operator's Manual*: the PyPI packages ``obis-laser-controller`` and
``obis-laser``, python-microscope's ``microscope/lights/obis.py``, Micro-Manager's ``CoherentOBIS`` adapter,
and other open-source OBIS drivers (wire basics in ``docs/devices.md`` §2.4). Where those sources disagree
or say nothing, the choice made here is marked **unconfirmed**.

Wire behaviour:

- A command ends with CR, LF or CR LF (clients send all three); a reply line ends with CR LF.
- ``SYSTem:COMMunicate:HANDshaking ON`` (the default here): a setting is acknowledged with ``OK``; a query
  answers its value line and then ``OK``. With handshaking off a setting gets no reply and a query only its
  value (turning it off is itself not acknowledged: **unconfirmed**, the manual is silent).
- An error answers ``ERR<code>`` *instead* of the value and ``OK``, the code being the manual's signed error
  number: ``ERR-100`` for an unrecognized command or query, ``ERR-109`` for a missing parameter, ``ERR-220``
  for an invalid one, ``ERR-221`` for a settings conflict, ``ERR-241`` for "device unavailable", ... (see
  :data:`ERRORS`). Every error is also queued for ``SYSTem:ERRor:COUNt?`` / ``SYSTem:ERRor:NEXT?``.
- SCPI headers: each node is accepted in its short form (the capitals of the manual's spelling,
  ``SOUR``) or its long form (``SOURCE``), in any case; nothing in between (``SOURC`` is ``ERR-100``).
  ``[...]`` nodes may be left out (``SOUR:POW:LEV:AMPL?`` = ``SOUR:POW:LEV:IMM:AMPL?``). A leading ``:`` is
  allowed.
- Device selection: a numeric suffix on the first node picks the device on the bus (``SYST`` = ``SYST0``).
  This head models a laser connected directly, device 0; a command for any other device (``SOUR1:...``, as
  Micro-Manager's adapter sends by default) answers ``ERR-241`` (the code is **unconfirmed**: a directly
  connected laser is reported to answer such commands with errors).
- ``SYSTem:COMMunicate:PROMpt ON`` adds a ``> `` prompt after each response (off by default; the exact
  bytes are **unconfirmed**).

Reply formats: powers are watts and currents amperes with 5 decimals (``0.02500``); temperatures are degrees
Celsius with one decimal and a ``C`` suffix (``28.4C``; ``F`` with the optional ``F`` unit argument);
status and fault words are 8 upper-case hex digits; flags are ``ON``/``OFF``; dates are ``YYYYMMDD``;
``SYST:INF:WAV?`` is whole nm (``637``). Powers, the base plate temperature, the status word and unknown
commands (``ERR-100``) have been seen in this form on a real OBIS behind an OBIS Remote; the current and the
other temperatures follow the same number formats (**unconfirmed**), and so do the dates and the identity
strings (``*IDN?`` as the manual describes it, ``Coherent, Inc - OBIS 637nm LX 100mW Laser - <serial> -
<firmware> - <date>``; ``SYST:INF:MOD?``, part number and protocol version: **unconfirmed** shapes).

Physics: the setpoint (``SOUR:POW:LEV:IMM:AMPL``) is what the head emits once emission is on (the CDRH delay
run out, the interlock closed); the diode current is the threshold current plus power over slope efficiency
while emitting and 0 A otherwise. The base plate warms a little with output power; the TEC holds the diode
at its set point while ``SOURce:TEMPerature:APRobe`` is ON (OFF = sleep: the diode floats at base plate
temperature). Hours count simulated time: power-on hours from the model's creation, diode hours while
emitting.

URL (``sim://obis?...``), every key optional:

==============  ======================================================================================
key             meaning (default)
==============  ======================================================================================
world           simulated world (``default``)
line            laser line name in the world (``red``)
wavelength      nm (``637``)
max_mw          ``SOUR:POW:LIM:HIGH`` and nominal power in mW (``100``)
min_mw          ``SOUR:POW:LIM:LOW`` in mW (``0``)
serial          serial number (``OBIS-SIM-0001``)
firmware        firmware version (``V1.0.5``)
handshake       initial handshaking state (``on``)
interlock       ``closed`` or ``open`` (``closed``)
cdrh            CDRH 5 s emission delay (``off``)
threshold_ma    diode threshold current, mA (``40``)
slope_w_per_a   diode slope efficiency, W/A (``0.8``)
baseplate_c     base plate temperature while dark, degrees C (``28.4``)
faults          name of a registered fault plan
==============  ======================================================================================
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable

from labrig.errors import ConfigError
from labrig.sim._serial_host import Reply, SerialDeviceModel, query_bool, query_float, world_for
from labrig.sim.clock import SimClock

#: ``SYSTem:STATus?`` bits (the manual's status table as public drivers transcribe it).
STATUS_BITS = {"fault": 0x1, "emission": 0x2, "ready": 0x4, "standby": 0x8, "cdrh_delay": 0x10,
               "hardware_fault": 0x20, "error_queued": 0x40, "power_calibration": 0x80, "warming_up": 0x100,
               "noise": 0x200, "external_mode": 0x400, "field_calibration": 0x800, "power_voltage": 0x1000}
#: ``SYSTem:FAULt?`` bits.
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
#: Error codes (``ERR<code>``) and the manual's meanings.
ERRORS = {-400: "query unavailable (queries cannot be broadcast)", -350: "queue overflow",
          -321: "out of memory", -310: "system error", -257: "file to open not named",
          -256: "file does not exist", -241: "device unavailable", -221: "settings conflict",
          -220: "invalid parameter", -203: "command protected", -200: "execution error",
          -109: "parameter missing", -102: "syntax error", -100: "unrecognized command/query", 0: "no error",
          500: "CCB fault", 510: "I2C bus fault", 520: "controller time out", 900: "CCB message timed out"}

#: Operating modes: (short, long) argument forms; ``SOUR:AM:SOUR?`` answers the long form.
INTERNAL_MODES = (("CWP", "CWP"), ("CWC", "CWC"))
EXTERNAL_MODES = (("DIG", "DIGITAL"), ("ANAL", "ANALOG"), ("ANA", "ANALOG"), ("MIX", "MIXED"),
                  ("DIGSO", "DIGSO"), ("MIXSO", "MIXSO"))  # ANAL / ANA: sources spell it ANALog and ANAlog
ERROR_QUEUE_MAX = 32
CDRH_DELAY_S = 5.0

_Node = tuple[str, str, bool]  # (short form, long form, optional)
_Handler = Callable[[str], "str | None"]


def _nodes(pattern: str) -> list[_Node]:
    """``"SOURce:POWer:LEVel[:IMMediate]:AMPLitude"`` -> [(short, long, optional), ...]."""
    out = []
    for optional, plain in re.findall(r"\[:?([^\]]+)\]|([^:\[\]]+)", pattern):
        word = optional or plain
        short = "".join(c for c in word if c.isupper() or c in "*")
        out.append((short or word.upper(), word.upper(), bool(optional)))
    return out


def _match(nodes: list[_Node], tokens: list[str]) -> bool:
    if not nodes:
        return not tokens
    short, long_, optional = nodes[0]
    if tokens and tokens[0] in (short, long_) and _match(nodes[1:], tokens[1:]):
        return True
    return optional and _match(nodes[1:], tokens)


def _split_suffix(token: str) -> tuple[str, int | None]:
    """``"SOUR1"`` -> ("SOUR", 1); ``"SOUR"`` -> ("SOUR", None)."""
    m = re.fullmatch(r"(.*?[^0-9])([0-9]{1,3})", token)
    return (m.group(1), int(m.group(2))) if m else (token, None)


class _ScpiError(Exception):
    def __init__(self, code: int) -> None:
        self.code = code
        super().__init__(code)


def _number(a: str) -> float:
    """An NRf argument, else ERR-109 (missing) / ERR-220 (not a number)."""
    if not a:
        raise _ScpiError(-109)
    try:
        return float(a)
    except ValueError:
        raise _ScpiError(-220) from None


class ObisModel(SerialDeviceModel):
    """One OBIS LX head, connected directly (device 0).

    Parameters
    ----------
    clock : simulated clock.
    world : world whose laser ``line`` it switches (None: no world).
    line : the laser line's name in the world.
    wavelength_nm, max_mw, min_mw : head data (``max_mw`` is also the nominal power and power rating).
    serial, firmware : identity.
    handshake : initial handshaking state.
    interlock_closed : the remote interlock (tests may change it with :meth:`set_interlock`).
    cdrh : CDRH 5 s delay before emission.
    threshold_a, slope_w_per_a : diode threshold current (A) and slope efficiency (W/A).
    baseplate_c : base plate temperature while dark (degrees C).
    """

    def __init__(self, *, clock: SimClock, world=None, line: str = "red",
                 wavelength_nm: float = 637.0, max_mw: float = 100.0, min_mw: float = 0.0,
                 serial: str = "OBIS-SIM-0001", firmware: str = "V1.0.5", handshake: bool = True,
                 interlock_closed: bool = True, cdrh: bool = False, threshold_a: float = 0.040,
                 slope_w_per_a: float = 0.8, baseplate_c: float = 28.4) -> None:
        super().__init__(clock)
        if not (0 <= min_mw < max_mw):
            raise ConfigError(f"sim://obis: need 0 <= min_mw < max_mw, got {min_mw}, {max_mw}")
        if not (threshold_a >= 0 and slope_w_per_a > 0):
            raise ConfigError(f"sim://obis: need threshold >= 0 and slope > 0, got {threshold_a}, {slope_w_per_a}")
        self.world, self.line = world, line
        self.wavelength_nm, self.max_mw, self.min_mw = float(wavelength_nm), float(max_mw), float(min_mw)
        self.serial_number, self.firmware = serial, firmware
        self.part_number, self.protocol_version = "1234567", "1.0"
        self.manufacture_date, self.calibration_date = "20240110", "20240112"
        self.threshold_a, self.slope_w_per_a = float(threshold_a), float(slope_w_per_a)
        self.baseplate_c, self.diode_setpoint_c = float(baseplate_c), 25.0
        self.handshake, self.interlock_closed, self.cdrh = handshake, interlock_closed, cdrh
        self.prompt = False
        self.autostart = False
        self.indicator = True  # SYST:IND:LAS
        self.diode_warmup = True  # SYST:DIOD:WARM
        self.blanking = False  # SOUR:AM:BLAN
        self.analog_impedance = 1  # SYST:INF:AMOD:TYP (1 = 50 ohm, the factory default)
        self.user_info = ["", "", "", ""]
        self.field_calibration_date = ""
        self.emission = False  # SOUR:AM:STAT
        self.emission_from = 0.0  # clock time emission actually starts (CDRH delay)
        self.setpoint_w = 0.0
        self.mode = "CWP"
        self.sleep_off = True  # SOUR:TEMP:APR (ON = TEC on, out of sleep)
        self.fault_word = 0
        self.errors: list[int] = []
        self.hours = 12.5  # power-on hours when the model was made
        self.diode_hours = 8.25  # emission hours when the model was made
        self.power_cycles = 17
        self._t0 = clock.now()
        self._emitted_s = 0.0
        self._buf = b""
        self._table: list[tuple[list[_Node], bool, _Handler]] = []
        for pattern, handler in self._commands().items():
            self._table.append((_nodes(pattern.rstrip("?")), pattern.endswith("?"), handler))
        self._publish()

    # -- state -----------------------------------------------------------------------------------------
    def emitting(self) -> bool:
        return self.emission and self.interlock_closed and self.clock.now() >= self.emission_from

    @property
    def error_count(self) -> int:
        return len(self.errors)

    def output_w(self) -> float:
        """The output power now (W): the setpoint while emitting, else 0."""
        return self.setpoint_w if self.emitting() else 0.0

    def diode_current_a(self) -> float:
        """The diode current now (A): threshold + power / slope while emitting, else 0."""
        return self.threshold_a + self.setpoint_w / self.slope_w_per_a if self.emitting() else 0.0

    def baseplate_temp_c(self) -> float:
        return self.baseplate_c + 2.5 * self.output_w() / (self.max_mw / 1000.0)

    def diode_temp_c(self) -> float:
        return self.diode_setpoint_c if self.sleep_off else self.baseplate_temp_c()

    def internal_temp_c(self) -> float:
        return self.baseplate_temp_c() + 6.0

    def _emitted_now_s(self) -> float:
        return max(0.0, self.clock.now() - self.emission_from) if self.emission and self.interlock_closed else 0.0

    def _set_emission(self, on: bool) -> None:
        if on and not self.emission:
            self.emission_from = self.clock.now() + (CDRH_DELAY_S if self.cdrh else 0.0)
        elif not on:
            self._emitted_s += self._emitted_now_s()
        self.emission = on

    def _publish(self) -> None:
        if self.world is not None:
            self.world.set_laser(self.line, on=self.emitting(), power_mw=self.setpoint_w * 1000.0)

    def set_interlock(self, closed: bool) -> None:
        """Open or close the remote interlock; opening it stops emission (as a real interlock does)."""
        if not closed:
            self._set_emission(False)
        self.interlock_closed = bool(closed)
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

    def _queue_error(self, code: int) -> None:
        if len(self.errors) >= ERROR_QUEUE_MAX:
            self.errors[-1] = -350
        else:
            self.errors.append(code)

    def _err(self, code: int) -> list[Reply]:
        self._queue_error(code)
        return self._finish([self._line(f"ERR{code}")])

    def _finish(self, replies: list[Reply]) -> list[Reply]:
        if self.prompt:
            replies.append(Reply(b"> "))
        return replies

    def busy_reply(self, command: str) -> list[Reply]:
        return self._err(-241)

    def execute(self, command: str) -> list[Reply]:
        header, _, arg = command.strip().partition(" ")
        arg = arg.strip()
        query = header.endswith("?")
        tokens = header[:-1].upper().split(":") if query else header.upper().split(":")
        if tokens and tokens[0] == "" and len(tokens) > 1:
            tokens = tokens[1:]  # a leading colon
        if not all(tokens) or any(c.isspace() for c in header):
            return self._err(-102)
        tokens[0], device = _split_suffix(tokens[0])
        for nodes, is_query, handler in self._table:
            if is_query == query and _match(nodes, tokens):
                if device not in (None, 0):
                    return self._err(-241)
                try:
                    value = handler(arg)
                except _ScpiError as err:
                    return self._err(err.code)
                self._publish()
                replies = [] if value is None else [self._line(value)]
                if self.handshake:
                    replies.append(self._line("OK"))
                return self._finish(replies)
        return self._err(-100)

    # -- commands --------------------------------------------------------------------------------------
    def _commands(self) -> dict[str, _Handler]:
        w = lambda v: f"{v:.5f}"  # noqa: E731 - W and A with 5 decimals
        onoff = lambda flag: "ON" if flag else "OFF"  # noqa: E731
        mw = self.max_mw / 1000.0

        table: dict[str, _Handler] = {
            # IEEE 488.2
            "*IDN?": lambda a: f"Coherent, Inc - OBIS {self.wavelength_nm:g}nm LX {self.max_mw:g}mW Laser - "
                               f"{self.serial_number} - {self.firmware} - {self.manufacture_date}",
            "*RST": self._reset,
            "*TST?": lambda a: f"{self.fault_word:08X}",
            # session control
            "SYSTem:STATus?": lambda a: f"{self._status_word():08X}",
            "SYSTem:FAULt?": lambda a: f"{self.fault_word:08X}",
            "SYSTem:ERRor:COUNt?": lambda a: str(len(self.errors)),
            "SYSTem:ERRor:NEXT?": self._next_error,
            "SYSTem:ERRor:CLEar": self._clear_errors,
            "SYSTem:INFormation:AMODulation:TYPe": self._set_impedance,
            "SYSTem:INFormation:AMODulation:TYPe?": lambda a: str(self.analog_impedance),
            # system information
            "SYSTem:INFormation:MODel?": lambda a: f"OBIS {self.wavelength_nm:g}nm LX {self.max_mw:g}mW",
            "SYSTem:INFormation:MDATe?": lambda a: self.manufacture_date,
            "SYSTem:INFormation:CDATe?": lambda a: self.calibration_date,
            "SYSTem:INFormation:SNUMber?": lambda a: self.serial_number,
            "SYSTem:INFormation:PNUMber?": lambda a: self.part_number,
            "SYSTem:INFormation:FVERsion?": lambda a: self.firmware,
            "SYSTem:INFormation:PVERsion?": lambda a: self.protocol_version,
            "SYSTem:INFormation:WAVelength?": lambda a: f"{self.wavelength_nm:g}",
            "SYSTem:INFormation:POWer?": lambda a: w(mw),
            "SYSTem:INFormation:TYPe?": lambda a: "DDL",  # OBIS LX: direct diode laser
            "SYSTem:INFormation:USER": self._set_user,
            "SYSTem:INFormation:USER?": lambda a: self.user_info[self._user_index(a)],
            "SYSTem:INFormation:FCDate": self._set_fcd,
            "SYSTem:INFormation:FCDate?": lambda a: self.field_calibration_date,
            "SOURce:POWer:NOMinal?": lambda a: w(mw),
            "SOURce:POWer:LIMit:HIGH?": lambda a: w(mw),
            "SOURce:POWer:LIMit:LOW?": lambda a: w(self.min_mw / 1000),
            # system state
            "SYSTem:CYCLes?": lambda a: str(self.power_cycles),
            "SYSTem:HOURs?": lambda a: f"{self.hours + (self.clock.now() - self._t0) / 3600.0:.2f}",
            "SYSTem:DIODe:HOURs?": lambda a: f"{self.diode_hours + (self._emitted_s + self._emitted_now_s()) / 3600.0:.2f}",
            "SOURce:POWer:LEVel?": lambda a: w(self.output_w()),
            "SOURce:POWer:CURRent?": lambda a: w(self.diode_current_a()),
            "SYSTem:LOCK?": lambda a: onoff(self.interlock_closed),
            "SYSTem:NOISe?": lambda a: "2" if self.emitting() else "0",
            "SOURce:CURRent:LIMit:LOW?": lambda a: w(self.threshold_a),
            "SOURce:CURRent:LIMit:HIGH?": lambda a: w(self.threshold_a + 1.1 * mw / self.slope_w_per_a),
            "SOURce:TEMPerature:BASeplate?": lambda a: self._temp(self.baseplate_temp_c(), a),
            "SOURce:TEMPerature:DIODe?": lambda a: self._temp(self.diode_temp_c(), a),
            "SOURce:TEMPerature:DSETpoint?": lambda a: self._temp(self.diode_setpoint_c, a),
            "SOURce:TEMPerature:DIODe:DSETpoint?": lambda a: self._temp(self.diode_setpoint_c, a),
            "SOURce:TEMPerature:INTernal?": lambda a: self._temp(self.internal_temp_c(), a),
            "SOURce:TEMPerature:PROTection:BASeplate:LOW?": lambda a: self._temp(10.0, a),
            "SOURce:TEMPerature:PROTection:BASeplate:HIGH?": lambda a: self._temp(50.0, a),
            "SOURce:TEMPerature:PROTection:DIODe:LOW?": lambda a: self._temp(15.0, a),
            "SOURce:TEMPerature:PROTection:DIODe:HIGH?": lambda a: self._temp(35.0, a),
            "SOURce:TEMPerature:PROTection:INTernal:LOW?": lambda a: self._temp(0.0, a),
            "SOURce:TEMPerature:PROTection:INTernal:HIGH?": lambda a: self._temp(70.0, a),
            # operation
            "SOURce:AModulation:SOURce?": lambda a: self.mode,
            "SOURce:AModulation:INTernal": lambda a: self._set_mode(a, INTERNAL_MODES),
            "SOURce:AModulation:EXTernal": lambda a: self._set_mode(a, EXTERNAL_MODES),
            "SOURce:POWer:LEVel[:IMMediate]:AMPLitude": self._set_power,
            "SOURce:POWer:LEVel[:IMMediate]:AMPLitude?": lambda a: w(self.setpoint_w),
            "SOURce:AModulation:STATe": self._set_state,
            "SOURce:AModulation:STATe?": lambda a: onoff(self.emission),
        }
        # ON/OFF settings and their queries
        for pattern, attr in (("SYSTem:COMMunicate:HANDshaking", "handshake"),
                              ("SYSTem:COMMunicate:PROMpt", "prompt"), ("SYSTem:AUTostart", "autostart"),
                              ("SYSTem:CDRH", "cdrh"), ("SYSTem:INDicator:LASer", "indicator"),
                              ("SYSTem:DIODe:WARMup", "diode_warmup"),
                              ("SOURce:AModulation:BLANKing", "blanking"),
                              ("SOURce:AModulation:BLANking", "blanking"),  # sources send BLANK and BLAN
                              ("SOURce:TEMPerature:APRobe", "sleep_off")):
            table[pattern] = functools.partial(self._set_flag, attr)
            table[pattern + "?"] = functools.partial(self._flag, attr)
        return table

    def _status_word(self) -> int:
        s = 0
        if self.fault_word:
            s |= STATUS_BITS["fault"]
        if self.emitting():
            s |= STATUS_BITS["emission"]
        if self.interlock_closed and not self.fault_word:
            s |= STATUS_BITS["ready"]
        if not self.emission:
            s |= STATUS_BITS["standby"]
        if self.emission and self.interlock_closed and self.clock.now() < self.emission_from:
            s |= STATUS_BITS["cdrh_delay"]
        if self.errors:
            s |= STATUS_BITS["error_queued"]
        if self.interlock_closed:
            s |= STATUS_BITS["power_voltage"]  # diode supply present (clears with the key out / interlock open)
        if any(self.mode == long_ for _, long_ in EXTERNAL_MODES):
            s |= STATUS_BITS["external_mode"]
        return s

    @staticmethod
    def _onoff(a: str) -> bool:
        v = a.upper()
        if v in ("ON", "1"):
            return True
        if v in ("OFF", "0"):
            return False
        raise _ScpiError(-109 if not v else -220)

    @staticmethod
    def _temp(celsius: float, unit: str) -> str:
        u = unit.upper() or "C"
        if u == "C":
            return f"{celsius:.1f}C"
        if u == "F":
            return f"{celsius * 9.0 / 5.0 + 32.0:.1f}F"
        raise _ScpiError(-220)

    def _set_flag(self, attr: str, a: str) -> None:
        setattr(self, attr, self._onoff(a))

    def _flag(self, attr: str, a: str) -> str:
        return "ON" if getattr(self, attr) else "OFF"

    def _set_state(self, a: str) -> None:
        on = self._onoff(a)
        if on and not self.interlock_closed:
            raise _ScpiError(-221)
        self._set_emission(on)

    def _set_mode(self, a: str, allowed: tuple[tuple[str, str], ...]) -> None:
        v = a.upper()
        for short, long_ in allowed:
            if v in (short, long_):
                self.mode = long_
                return
        raise _ScpiError(-109 if not v else -220)

    def _set_power(self, a: str) -> None:
        v = _number(a)
        if not (math.isfinite(v) and self.min_mw / 1000 <= v <= self.max_mw / 1000):
            raise _ScpiError(-220)
        self.setpoint_w = v

    def _set_impedance(self, a: str) -> None:
        v = _number(a)
        if v not in (1.0, 2.0):
            raise _ScpiError(-220)
        self.analog_impedance = int(v)

    @staticmethod
    def _user_index(a: str) -> int:
        if not a:
            raise _ScpiError(-109)
        if a not in ("0", "1", "2", "3"):
            raise _ScpiError(-220)
        return int(a)

    def _set_user(self, a: str) -> None:
        index, comma, text = a.partition(",")
        if not comma:
            raise _ScpiError(-109)
        i = self._user_index(index.strip())
        text = text.strip()
        if len(text) > 31:
            raise _ScpiError(-220)
        self.user_info[i] = text

    def _set_fcd(self, a: str) -> None:
        if not a:
            raise _ScpiError(-109)
        if len(a) > 31:
            raise _ScpiError(-220)
        self.field_calibration_date = a

    def _next_error(self, a: str) -> str:
        code = self.errors.pop(0) if self.errors else 0
        return f'{code},"{ERRORS.get(code, "unknown error")}"'

    def _reset(self, a: str) -> None:
        """Warm boot: faults and the error queue cleared, emission as after power-up (``SYST:AUT``).

        Setpoint, operating mode and the persistent settings are kept (the LX stores them).
        """
        self._set_emission(False)
        self.fault_word = 0
        self.errors.clear()
        if self.autostart and self.interlock_closed:
            self._set_emission(True)

    def _clear_errors(self, a: str) -> None:
        self.errors.clear()


def model_from_query(query: dict[str, str]) -> ObisModel:
    """Build the laser for a ``sim://obis?...`` URL (keys in the module docstring)."""
    known = {"world", "line", "wavelength", "max_mw", "min_mw", "serial", "firmware", "handshake",
             "interlock", "cdrh", "threshold_ma", "slope_w_per_a", "baseplate_c", "faults"}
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
                     serial=query.get("serial") or "OBIS-SIM-0001", firmware=query.get("firmware") or "V1.0.5",
                     handshake=query_bool(query, "handshake", True), interlock_closed=interlock == "closed",
                     cdrh=query_bool(query, "cdrh", False),
                     threshold_a=query_float(query, "threshold_ma", 40.0, lo=0.0, hi=1e5) / 1000.0,
                     slope_w_per_a=query_float(query, "slope_w_per_a", 0.8, lo=1e-3, hi=100.0),
                     baseplate_c=query_float(query, "baseplate_c", 28.4, lo=-40.0, hi=100.0))
