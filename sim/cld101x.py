"""A simulated Thorlabs CLD101x laser-diode controller: SCPI over USBTMC, behind the fake pyusb backend.

The model answers byte for byte through :class:`labrig.sim.usb_backend.SimUSBTMCDevice` (bulk framing,
class requests, faults) and implements the SCPI subset of docs/devices.md §2.3 (sources CLD-A, CLD-B, ITC-A..D):

========================================================  ===============================================
command (long form; short form = upper-case letters)      behaviour
========================================================  ===============================================
``*IDN?``                                                 ``Thorlabs,<model>,<serial>,<firmware>``
``*RST`` / ``*CLS`` / ``*OPC?``                            LD off, setpoint 0 / clear error queue / ``1``
``SYSTem:ERRor[:NEXT]?``                                   ``<code>,"<text>"``, oldest first; ``+0,"No error"``
``OUTPut[1][:STATe] ON|OFF|1|0`` and ``?``                 LD output; ON refused (-221) while the TEC is
                                                          off, the interlock is open or the keylock tripped
``OUTPut2[:STATe] ON|OFF|1|0`` and ``?``                   TEC output; TEC off switches the LD off
``[SOURce[1]]:CURRent[:LEVel[:IMMediate[:AMPLitude]]]``    LD current setpoint in A; above the limit: -222
``... <A>|MIN|MAX``, query ``? [MIN|MAX]``                 (or clamped, ``over_limit="clamp"``)
``[SOURce[1]]:CURRent:LIMit[:AMPLitude] <A>`` and ``?``    current limit in A (0..max_current)
``[SOURce[1]]:CURRent:LIMit:TRIPped?``                     1 while the setpoint was clamped by the limit
``OUTPut:PROTection:INTLock:TRIPped?``                     1 while the interlock is open
``OUTPut:PROTection:KEYLock:TRIPped?``                     1 while the keylock is off
``SENSe3:CURRent[:DC]:DATA?``, ``MEASure:CURRent?``        measured LD current in A (0 when off)
``SENSe2:TEMPerature:DATA?``, ``MEASure:TEMPerature?``     TEC temperature in degrees C
``SOURce2:TEMPerature[:SPOint] <C>`` and ``?``             TEC setpoint
========================================================  ===============================================

Errors queued (SCPI-99 Vol. 2 §21.8 standard codes; which ones a real CLD101x uses is **unconfirmed**, so
they are parameters of this model): -102 syntax error, -104 data type error, -108 parameter not allowed,
-109 missing parameter, -113 undefined header, -221 settings conflict, -222 data out of range, -224 illegal
parameter value, -350 queue overflow, -410 query interrupted, -420 query unterminated.

Program messages may hold several commands separated by ``;``; each is taken as a full path (the SCPI
rule that a header after ``;`` is relative to the previous one is not modelled).

The laser line's state goes into the shared world (``world.set_laser(line, on=..., power_mw=...)``), with
the emitted power from the diode's L-I curve P = slope·(I − I_th) above threshold (Coldren, Corzine &
Mashanovitch, *Diode Lasers and Photonic Integrated Circuits*, 2nd ed., eq. 2.40, P = η_d (hν/q)(I − I_th)).

For tests that watch a laser from another process, ``transcript`` (or the environment variable
``LABRIG_SIM_TRANSCRIPT``) names a file to which every received command (``> OUTP ON``) and every change of
the LD output (``= OUTP 1``) is appended, one line each, flushed and closed at once.
"""

from __future__ import annotations

import math
import os
import re
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from labrig.errors import ConfigError
from labrig.sim.clock import SimClock
from labrig.sim.faults import FaultPlan
from labrig.sim.usb_backend import FakeUSBBackend, SimUSBTMCDevice, get_backend
from labrig.sim.world import World, get_world

THORLABS_VID = 0x1313
CLD101X_PID = 0x804F  # docs/devices.md §2.1 [CLD-B]; other CLD variants' PIDs are unconfirmed
TRANSCRIPT_ENV = "LABRIG_SIM_TRANSCRIPT"

ERRORS = {
    0: "No error",
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -221: "Settings conflict",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
    -410: "Query INTERRUPTED",
    -420: "Query UNTERMINATED",
}


class _ScpiError(Exception):
    def __init__(self, code: int, detail: str = "") -> None:
        self.code, self.detail = code, detail
        super().__init__(code, detail)


# --- SCPI header patterns: only the short or the long form of a mnemonic is accepted (SCPI-99 Vol. 1 §6.2.1)
def _mn(long: str, suffix: str = "") -> str:
    """Regex for one mnemonic written ``SOURce`` (upper case = short form).

    ``suffix`` is the numeric-suffix rule: "" none, "1?" an optional 1, "2" a required 2.
    """
    short = "".join(c for c in long if c.isupper() or c.isdigit())
    return f"(?:{long.upper()}|{short}){suffix}"


def _opt(*parts: str) -> str:
    return "(?:" + "".join(":" + p for p in parts) + ")?"


_SOUR1 = "(?:" + _mn("SOURce", "1?") + ":)?"
_CURR = _mn("CURRent")
_LEVEL = "(?::" + _mn("LEVel") + "(?::" + _mn("IMMediate") + "(?::" + _mn("AMPLitude") + ")?)?)?"
_OUTP1 = _mn("OUTPut", "1?")
_OUTP2 = _mn("OUTPut", "2")
_STATE = _opt(_mn("STATe"))


class SimCLD101x(SimUSBTMCDevice):
    """A simulated CLD101x on a fake USB bus.

    Parameters
    ----------
    serial : serial number (USB string descriptor 3 and ``*IDN?`` field 3).
    line : the laser line this controller drives in the world (a key of ``world.state.lasers``).
    world : the simulated world (object or registered name).
    model, firmware : ``*IDN?`` fields 2 and 4.
    slope_mw_per_ma, threshold_ma : the simulated diode's L-I curve, mW/mA and mA.
    max_current_ma : the controller's hardware maximum (CLD1015: 1500 mA).
    current_limit_ma : the limit at power-up (mA).
    tec_on, interlock_closed, keylock_on : initial protection state (settable later for tests).
    require_tec : refuse LD on while the TEC is off (CLD-A behaviour).
    over_limit : "error" (-222, setpoint unchanged) or "clamp" (setpoint = limit, LIM:TRIP? = 1).
    error_queue_size : entries before -350 queue overflow replaces the newest.
    temperature_c : reported TEC temperature.
    transcript : path of a wire transcript file (see module notes); default from ``LABRIG_SIM_TRANSCRIPT``.
    faults : a :class:`~labrig.sim.faults.FaultPlan`.
    clock : the device clock; default the world's.
    **kw : passed to :class:`~labrig.sim.usb_backend.SimUSBTMCDevice` (reply_latency_s, honour_abort, ...).
    """

    def __init__(self, *, serial: str = "M00000001", line: str = "laser", world: World | str = "default",
                 model: str = "CLD1015", firmware: str = "1.3.0", slope_mw_per_ma: float = 0.5,
                 threshold_ma: float = 10.0, max_current_ma: float = 1500.0, current_limit_ma: float = 100.0,
                 tec_on: bool = True, interlock_closed: bool = True, keylock_on: bool = True,
                 require_tec: bool = True, over_limit: str = "error", error_queue_size: int = 30,
                 temperature_c: float = 25.0, transcript: str | os.PathLike[str] | None = None,
                 faults: FaultPlan | None = None, clock: SimClock | None = None, **kw: Any) -> None:
        self.world = get_world(world) if isinstance(world, str) else world
        for label, v in (("slope_mw_per_ma", slope_mw_per_ma), ("max_current_ma", max_current_ma)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{label}={v!r} must be a positive finite number")
        if not (math.isfinite(threshold_ma) and threshold_ma >= 0):
            raise ConfigError(f"threshold_ma={threshold_ma!r} must be a finite number >= 0")
        if not (math.isfinite(current_limit_ma) and 0 <= current_limit_ma <= max_current_ma):
            raise ConfigError(f"current_limit_ma={current_limit_ma!r} must be within 0..max_current_ma")
        if over_limit not in ("error", "clamp"):
            raise ConfigError(f"over_limit={over_limit!r} must be \"error\" or \"clamp\"")
        super().__init__(vid=THORLABS_VID, pid=CLD101X_PID, serial=serial, manufacturer="Thorlabs",
                         product=model, faults=faults, clock=clock or self.world.clock, **kw)
        self.line, self.model, self.firmware = line, model, firmware
        self.slope_mw_per_ma, self.threshold_ma = float(slope_mw_per_ma), float(threshold_ma)
        self.max_current_a = max_current_ma / 1000.0
        self.limit_a = current_limit_ma / 1000.0
        self.setpoint_a = 0.0
        self.output = False
        self.limit_tripped = False
        self.tec_on, self.interlock_closed, self.keylock_on = tec_on, interlock_closed, keylock_on
        self.require_tec, self.over_limit = require_tec, over_limit
        self.temperature_c = self.tec_setpoint_c = float(temperature_c)
        self.errors: deque[tuple[int, str]] = deque()
        self.error_queue_size = int(error_queue_size)
        env = os.environ.get(TRANSCRIPT_ENV)
        self.transcript = Path(transcript) if transcript is not None else (Path(env) if env else None)
        self.received: list[str] = []
        self._asked_unterminated = False
        self._commands: list[tuple[re.Pattern[str], Callable[[str], str | None]]] = self._command_table()
        self._publish()

    # -- state setters for tests ------------------------------------------------------------------------
    def set_interlock(self, closed: bool) -> None:
        """Close or open the interlock; opening it switches the LD off (hardware protection)."""
        self.interlock_closed = bool(closed)
        if not closed:
            self._set_output(False)

    def set_keylock(self, on: bool) -> None:
        """Turn the key switch; off switches the LD off."""
        self.keylock_on = bool(on)
        if not on:
            self._set_output(False)

    def set_tec(self, on: bool) -> None:
        """Switch the TEC from the front panel; TEC off switches the LD off when ``require_tec``."""
        self._tec(on)

    @property
    def emitted_mw(self) -> float:
        """Optical power leaving the diode now (mW): slope·(I − I_th) above threshold, 0 when off."""
        if not self.output:
            return 0.0
        return self._power_mw(self.setpoint_a)

    def _power_mw(self, current_a: float) -> float:
        # Coldren et al. 2012, eq. 2.40: P = eta_d (h nu / q) (I - I_th) for I > I_th; slope = eta_d h nu / q
        return self.slope_mw_per_ma * max(current_a * 1000.0 - self.threshold_ma, 0.0)

    # -- world and transcript -----------------------------------------------------------------------------
    def _publish(self) -> None:
        self.world.set_laser(self.line, on=self.output, power_mw=self._power_mw(self.setpoint_a))

    def _note(self, text: str) -> None:
        if self.transcript is None:
            return
        with open(self.transcript, "a", encoding="ascii", errors="replace") as fh:
            fh.write(f"{text}\n")
            fh.flush()
            os.fsync(fh.fileno())

    def _set_output(self, on: bool) -> None:
        changed = self.output != on
        self.output = on
        self._publish()
        if changed:
            self._note(f"= OUTP {int(on)}")

    def _tec(self, on: bool) -> None:
        self.tec_on = bool(on)
        if not on and self.require_tec:
            self._set_output(False)

    # -- error queue ------------------------------------------------------------------------------------------
    def push_error(self, code: int, detail: str = "") -> None:
        text = ERRORS.get(code, "Device-specific error") + (f";{detail}" if detail else "")
        if len(self.errors) >= self.error_queue_size:
            self.errors[-1] = (-350, ERRORS[-350])  # SCPI-99 Vol. 2 §21.8.10: newest replaced on overflow
            return
        self.errors.append((code, text))

    # -- USBTMC message handling ------------------------------------------------------------------------
    def on_query_without_reply(self) -> None:
        if not self._asked_unterminated:
            self._asked_unterminated = True
            self.push_error(-420)

    def handle_message(self, message: bytes) -> None:
        self._asked_unterminated = False
        if self._output:  # IEEE 488.2 §6.3.2.3: a new message discards an unread response
            self._output.clear()
            self.push_error(-410)
        try:
            text = message.decode("ascii")
        except UnicodeDecodeError:
            self.received.append(message.decode("ascii", "replace"))
            self.push_error(-102, "non-ASCII byte")
            return
        text = text.rstrip("\r\n")
        self.received.append(text)
        self._note(f"> {text}")
        replies: list[str] = []
        for unit in text.split(";"):
            unit = unit.strip()
            if not unit:
                continue
            try:
                reply = self._execute(unit)
            except _ScpiError as err:
                self.push_error(err.code, err.detail)
                continue
            if reply is not None:
                replies.append(reply)
        if replies:
            self.respond((";".join(replies) + "\n").encode("ascii"))

    def _execute(self, unit: str) -> str | None:
        head, _, params = unit.partition(" ")
        head, params = head.strip().upper(), params.strip()
        for pattern, fn in self._commands:
            if pattern.match(head):
                return fn(params)
        raise _ScpiError(-113, head)

    # -- parameter parsing ----------------------------------------------------------------------------------
    @staticmethod
    def _no_params(params: str) -> None:
        if params:
            raise _ScpiError(-108, params)

    @staticmethod
    def _bool(params: str) -> bool:
        p = params.upper()
        if not p:
            raise _ScpiError(-109)
        if p in ("ON", "1"):
            return True
        if p in ("OFF", "0"):
            return False
        raise _ScpiError(-224, params)

    @staticmethod
    def _amps(params: str) -> float:
        """A current in A; suffixes A, MA, UA accepted (SCPI-99 Vol. 1 §7.7.3 units)."""
        p = params.upper().replace(" ", "")
        if not p:
            raise _ScpiError(-109)
        scale = 1.0
        for unit, factor in (("MA", 1e-3), ("UA", 1e-6), ("A", 1.0)):
            if p.endswith(unit):
                p, scale = p[: -len(unit)], factor
                break
        if not re.fullmatch(r"[+-]?(\d+\.?\d*|\.\d+)(E[+-]?\d+)?", p):
            raise _ScpiError(-104, params)
        value = float(p) * scale
        if not math.isfinite(value):
            raise _ScpiError(-104, params)
        return value

    @staticmethod
    def _nr3(value: float) -> str:
        return f"{value:.6E}"

    # -- command table ------------------------------------------------------------------------------------------
    def _command_table(self) -> list[tuple[re.Pattern[str], Callable[[str], str | None]]]:
        def rx(body: str, query: bool = False) -> re.Pattern[str]:
            return re.compile("^:?" + body + (r"\?" if query else "") + "$")

        t: list[tuple[re.Pattern[str], Callable[[str], str | None]]] = [
            (rx(r"\*IDN", True), self._q_idn),
            (rx(r"\*RST"), self._c_rst),
            (rx(r"\*CLS"), self._c_cls),
            (rx(r"\*OPC", True), lambda p: (self._no_params(p), "1")[1]),
            (rx(_mn("SYSTem") + ":" + _mn("ERRor") + _opt(_mn("NEXT")), True), self._q_err),
            (rx(_OUTP1 + ":" + _mn("PROTection") + ":" + _mn("INTLock") + ":" + _mn("TRIPped"), True),
             lambda p: (self._no_params(p), str(int(not self.interlock_closed)))[1]),
            (rx(_OUTP1 + ":" + _mn("PROTection") + ":" + _mn("KEYLock") + ":" + _mn("TRIPped"), True),
             lambda p: (self._no_params(p), str(int(not self.keylock_on)))[1]),
            (rx(_OUTP1 + _STATE), self._c_outp),
            (rx(_OUTP1 + _STATE, True), lambda p: (self._no_params(p), str(int(self.output)))[1]),
            (rx(_OUTP2 + _STATE), lambda p: self._tec(self._bool(p))),
            (rx(_OUTP2 + _STATE, True), lambda p: (self._no_params(p), str(int(self.tec_on)))[1]),
            (rx(_SOUR1 + _CURR + ":" + _mn("LIMit") + ":" + _mn("TRIPped"), True),
             lambda p: (self._no_params(p), str(int(self.limit_tripped)))[1]),
            (rx(_SOUR1 + _CURR + ":" + _mn("LIMit") + _opt(_mn("AMPLitude"))), self._c_limit),
            (rx(_SOUR1 + _CURR + ":" + _mn("LIMit") + _opt(_mn("AMPLitude")), True),
             lambda p: (self._no_params(p), self._nr3(self.limit_a))[1]),
            (rx(_SOUR1 + _CURR + _LEVEL), self._c_curr),
            (rx(_SOUR1 + _CURR + _LEVEL, True), self._q_curr),
            (rx(_mn("SENSe", "3") + ":" + _CURR + _opt(_mn("DC")) + ":" + _mn("DATA"), True), self._q_meas_curr),
            (rx(_mn("MEASure") + _opt(_mn("SCALar")) + ":" + _CURR + _opt(_mn("DC")), True), self._q_meas_curr),
            (rx(_mn("SENSe", "2") + ":" + _mn("TEMPerature") + ":" + _mn("DATA"), True),
             lambda p: (self._no_params(p), self._nr3(self.temperature_c))[1]),
            (rx(_mn("MEASure") + _opt(_mn("SCALar")) + ":" + _mn("TEMPerature"), True),
             lambda p: (self._no_params(p), self._nr3(self.temperature_c))[1]),
            (rx(_mn("SOURce", "2") + ":" + _mn("TEMPerature") + _opt(_mn("SPOint"))), self._c_tec_sp),
            (rx(_mn("SOURce", "2") + ":" + _mn("TEMPerature") + _opt(_mn("SPOint")), True),
             lambda p: (self._no_params(p), self._nr3(self.tec_setpoint_c))[1]),
        ]
        return t

    # -- command handlers ---------------------------------------------------------------------------------------
    def _q_idn(self, params: str) -> str:
        self._no_params(params)
        return f"Thorlabs,{self.model},{self.serial},{self.firmware}"

    def _c_rst(self, params: str) -> None:
        self._no_params(params)
        self.setpoint_a = 0.0
        self.limit_tripped = False
        self._set_output(False)

    def _c_cls(self, params: str) -> None:
        self._no_params(params)
        self.errors.clear()

    def _q_err(self, params: str) -> str:
        self._no_params(params)
        code, text = self.errors.popleft() if self.errors else (0, ERRORS[0])
        return f'{code:+d},"{text}"'

    def _c_outp(self, params: str) -> None:
        on = self._bool(params)
        if on:
            if not self.interlock_closed:
                raise _ScpiError(-221, "interlock open")
            if not self.keylock_on:
                raise _ScpiError(-221, "keylock off")
            if self.require_tec and not self.tec_on:
                raise _ScpiError(-221, "TEC off")
        self._set_output(on)

    def _c_limit(self, params: str) -> None:
        value = self._amps(params)
        if not 0.0 <= value <= self.max_current_a:
            raise _ScpiError(-222, params)
        self.limit_a = value
        if self.setpoint_a > value:
            self.setpoint_a = value
            self.limit_tripped = True
            self._publish()

    def _c_curr(self, params: str) -> None:
        p = params.upper()
        if p in ("MIN", "MINIMUM"):
            value = 0.0
        elif p in ("MAX", "MAXIMUM"):
            value = self.limit_a
        else:
            value = self._amps(params)
        if value < 0.0:
            raise _ScpiError(-222, params)
        if value > self.limit_a:
            if self.over_limit == "error":
                raise _ScpiError(-222, params)
            value = self.limit_a
            self.limit_tripped = True
        else:
            self.limit_tripped = False
        self.setpoint_a = value
        self._publish()

    def _q_curr(self, params: str) -> str:
        p = params.upper()
        if p in ("MIN", "MINIMUM"):
            return self._nr3(0.0)
        if p in ("MAX", "MAXIMUM"):
            return self._nr3(self.limit_a)
        self._no_params(params)
        return self._nr3(self.setpoint_a)

    def _q_meas_curr(self, params: str) -> str:
        self._no_params(params)
        return self._nr3(self.setpoint_a if self.output else 0.0)

    def _c_tec_sp(self, params: str) -> None:
        p = params.upper()
        if p.endswith("C"):
            p = p[:-1]
        try:
            value = float(p)
        except ValueError:
            raise _ScpiError(-104, params) from None
        if not (math.isfinite(value) and -40.0 <= value <= 150.0):
            raise _ScpiError(-222, params)
        self.tec_setpoint_c = value


def ensure_cld101x(world: str = "default", *, serial: str, line: str,
                   backend: FakeUSBBackend | None = None, **kw: Any) -> SimCLD101x:
    """The simulated CLD101x with ``serial`` on the world's fake USB bus, created and plugged in if absent.

    Parameters
    ----------
    world : name of the simulated world (its backend is :func:`labrig.sim.usb_backend.get_backend`).
    serial, line : see :class:`SimCLD101x`.
    backend : a backend to use instead of the world's.
    **kw : further :class:`SimCLD101x` parameters (used only when the device is created).
    """
    bus = backend if backend is not None else get_backend(world)
    current = get_world(world)
    for dev in bus.devices():
        if isinstance(dev, SimCLD101x) and dev.serial == serial:
            if dev.world is current:
                return dev
            bus.unplug(dev)  # bound to a world that has since been replaced (a rig opened again)
    return bus.attach(SimCLD101x(serial=serial, line=line, world=current, **kw))  # type: ignore[return-value]
