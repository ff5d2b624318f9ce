"""Thorlabs Elliptec ELL14 rotation mount / ELL18 rotation stage over serial (ELLx protocol).

Wire protocol (``docs/devices.md`` §1, from the ELLx protocol manual, Issue 10): 9600 8N1, no
handshake; the host sends ``ADDRESS + command + data`` (1 hex address char, 2 lowercase chars, fixed-length
uppercase hex data, no terminator), the module answers ``ADDRESS + COMMAND + data + CR LF``.

Units: degrees at the API, encoder pulses on the wire. The pulses per degree come from the module's own
``in`` reply (pulses over the travel), never from a table: real ELL14 units report 143360 pulses per turn
although the manual lists 262144. Conversion rounds half to even to the nearest pulse.

Angles are modular. :meth:`ElliptecRotator.move_to` takes any finite angle, reduces it to [0, 360) and moves
there; :meth:`~ElliptecRotator.position` and every move return the mechanical angle in [0, 360), so the
result never depends on how a module reports positions outside one turn (which is unconfirmed).
:meth:`~ElliptecRotator.move_by` sends the signed distance unchanged (a relative move of -10 deg turns the
mount backwards by 10 deg).

Errors and retries:

- a ``GS`` status code other than 0 becomes an :class:`ElliptecFault` (``code``, ``meaning``); busy (09) is
  an :class:`ElliptecBusy` (a :class:`~labrig.errors.DeviceBusy`), a mechanical timeout (02) an
  :class:`ElliptecMechanicalTimeout`. After a fault the driver reads ``gs`` once, which clears the stored
  code in the module (otherwise it comes back as the next status).
- unsolicited ``BS``/``BO`` frames (front-panel buttons) are skipped wherever they arrive.
- a query (``in``, ``gp``, ``gv``, ...) that times out or answers garbage is retried (``retries`` times) after
  a bare CR (which resets the module's parser) and draining the input; a busy answer is retried likewise.
- a move is never re-sent blindly: when its reply is lost or garbled the driver resets the parser, reads the
  position, and returns it if the mount reached the target (within one pulse); otherwise it raises, saying
  where the mount is. A move answered busy (``GS09``) is waited for until the move timeout (interim busy),
  then handled the same way.
- a vanished port raises :class:`~labrig.errors.DeviceDisconnected` at once (no retry); the rig finds the
  module again with :func:`find_port` (it scans candidate ports for the module's serial number).

Several modules on one port share one :class:`ElliptecBus` (one transport, one lock): :func:`from_config`
hands out the same bus for the same port and closes it when its last rotator closes.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from labrig.drivers._base import DeviceIdentity, Rotator, note_retry
from labrig.drivers._serial import SerialTransport, config_number
from labrig.errors import (
    ConfigError,
    DeviceBusy,
    DeviceError,
    DeviceFault,
    DeviceNotFound,
    DeviceTimeout,
    ReplyError,
)

STATUS_MEANINGS: dict[int, str] = {  # [docs/devices.md §1.5; MAN §STATUS]
    0x00: "OK, no error",
    0x01: "communication time out",
    0x02: "mechanical time out",
    0x03: "command error or not supported",
    0x04: "value out of range",
    0x05: "module isolated",
    0x06: "module out of isolation",
    0x07: "initializing error",
    0x08: "thermal error",
    0x09: "busy",
    0x0A: "sensor error",
    0x0B: "motor error",
    0x0C: "out of range",
    0x0D: "over current",
}
# reply data lengths [docs/devices.md §1.4, PLL-E _default_data_lengths]
REPLY_DATA_LENGTH: dict[str, int] = {"IN": 30, "GS": 2, "I1": 22, "I2": 22, "PO": 8, "HO": 8, "GJ": 8,
                                     "GV": 2, "BS": 2, "BO": 8}
UNSOLICITED = ("BS", "BO")
_HEX = frozenset("0123456789ABCDEF")
_MAX_SKIPPED = 32  # unsolicited frames skipped while waiting for one reply before giving up


class ElliptecFault(DeviceFault):
    """The module answered a ``GS`` status code other than 0. ``code`` (int) and ``meaning`` from §1.5."""


class ElliptecBusy(ElliptecFault, DeviceBusy):
    """The module answered busy (``GS09``)."""


class ElliptecMechanicalTimeout(ElliptecFault):
    """The motor stalled (``GS02``); ``position_deg`` is where the mount stopped, if it could be read."""

    position_pulses: int | None = None
    position_deg: float | None = None


@dataclass(frozen=True)
class ElliptecFrame:
    """One reply frame: address (hex char), command (2 uppercase chars) and data (text)."""

    address: str
    command: str
    data: str


@dataclass(frozen=True)
class ElliptecInfo:
    """The ``in`` reply, decoded [docs/devices.md §1.4].

    ``pulses`` is the pulse count over ``travel`` (degrees for rotary stages); ``pulses_per_deg`` follows.
    """

    type_code: int
    model: str
    serial: str
    year: int
    firmware: str
    hardware_release: int
    imperial: bool
    travel: int
    pulses: int

    @property
    def pulses_per_deg(self) -> float:
        return self.pulses / self.travel


def parse_frame(raw: bytes, *, device: str | None = None, port: str | None = None) -> ElliptecFrame:
    """Parse one reply (terminator already stripped) into an :class:`ElliptecFrame`.

    Raises :class:`~labrig.errors.ReplyError` for anything that is not a well-formed frame: not ASCII, too
    short, address not a hex digit, command not two uppercase characters, data of the wrong length for a
    known reply, or data that is not uppercase hex.
    """
    try:
        text = bytes(raw).decode("ascii")
    except UnicodeDecodeError:
        raise ReplyError("reply is not ASCII", reply=bytes(raw), device=device, port=port) from None
    if len(text) < 3:
        raise ReplyError("reply shorter than a 3-character header", reply=bytes(raw), device=device, port=port)
    addr, cmd, data = text[0], text[1:3], text[3:]
    if addr not in _HEX:
        raise ReplyError("reply address is not a hex digit 0-F", reply=bytes(raw), device=device, port=port)
    if not (cmd.isascii() and cmd[0].isupper() and (cmd[1].isupper() or cmd[1].isdigit())):
        raise ReplyError("reply command is not 2 uppercase characters", reply=bytes(raw), device=device,
                         port=port)
    want = REPLY_DATA_LENGTH.get(cmd)
    if want is not None and len(data) != want:
        raise ReplyError(f"{cmd} reply carries {len(data)} data characters, expected {want}",
                         reply=bytes(raw), device=device, port=port)
    if not set(data) <= _HEX:
        raise ReplyError(f"{cmd} reply data is not uppercase hex", reply=bytes(raw), device=device, port=port)
    return ElliptecFrame(addr, cmd, data)


def decode_s32(h: str) -> int:
    """8 hex characters, two's complement signed 32-bit [docs/devices.md §1.2]."""
    v = int(h, 16)
    return v - (1 << 32) if v & 0x80000000 else v


def encode_s32(v: int) -> str:
    """Signed 32-bit integer as 8 uppercase hex characters [docs/devices.md §1.2]."""
    if not -(1 << 31) <= v < (1 << 31):
        raise ConfigError(f"position {v} pulses does not fit a signed 32-bit long; use a smaller angle")
    return format(v & 0xFFFFFFFF, "08X")


def parse_info(data: str, *, device: str | None = None, port: str | None = None) -> ElliptecInfo:
    """Decode the 30 data characters of an ``IN`` reply [docs/devices.md §1.4, MAN §INFORMATION]."""
    raw = data.encode("ascii", "replace")
    if len(data) != 30 or not set(data) <= _HEX:
        raise ReplyError("IN data must be 30 hex characters", reply=raw, device=device, port=port)
    type_code = int(data[0:2], 16)
    serial, year_s, fw, hw = data[2:10], data[10:14], data[14:16], int(data[16:18], 16)
    travel, pulses = int(data[18:22], 16), int(data[22:30], 16)
    if not year_s.isdigit():
        raise ReplyError("IN year field is not 4 decimal digits", reply=raw, device=device, port=port)
    if travel == 0 or pulses == 0:
        raise ReplyError(f"IN reports travel {travel} and {pulses} pulses; both must be > 0",
                         reply=raw, device=device, port=port)
    return ElliptecInfo(type_code=type_code, model=f"ELL{type_code}", serial=serial, year=int(year_s),
                        firmware=fw, hardware_release=hw & 0x7F, imperial=bool(hw & 0x80), travel=travel,
                        pulses=pulses)


def deg_to_pulses(deg: float, pulses_per_deg: float) -> int:
    """Degrees to the nearest encoder pulse, ties to even (Python's ``round``)."""
    if not math.isfinite(deg):
        raise ConfigError(f"angle {deg!r} deg is not finite; give a finite angle in degrees")
    return int(round(deg * pulses_per_deg))


def pulses_to_deg(pulses: int, pulses_per_deg: float) -> float:
    """Encoder pulses to degrees."""
    return pulses / pulses_per_deg


def _status_error(code: int, *, device: str, port: str, what: str) -> ElliptecFault:
    meaning = STATUS_MEANINGS.get(code, "reserved code")
    msg = f"{what} answered status {code:02X} ({meaning})"
    if code == 0x09:
        return ElliptecBusy(msg + "; wait until the module is idle and retry", code=code, meaning=meaning,
                            device=device, port=port)
    if code == 0x02:
        return ElliptecMechanicalTimeout(msg + "; check that nothing blocks the mount, then home it",
                                         code=code, meaning=meaning, device=device, port=port)
    hint = {0x03: "; the module does not support this command", 0x04: "; use a value in range",
            0x0C: "; move within the travel range"}.get(code, "; see the ELLx manual, power-cycle if it persists")
    return ElliptecFault(msg + hint, code=code, meaning=meaning, device=device, port=port)


class ElliptecBus:
    """One serial port carrying up to 16 Elliptec modules, shared by their drivers.

    Parameters
    ----------
    transport : the open port (9600 8N1, CR LF reply terminator).
    retries : how many times a query is retried after a timeout, garbled reply or busy answer.
    timeout_s : reply timeout for queries, s.
    move_timeout_s : reply timeout for moves and homing, s (PLL-E and TAP use 30 s).
    """

    def __init__(self, transport: SerialTransport, *, retries: int = 2, timeout_s: float = 2.0,
                 move_timeout_s: float = 30.0) -> None:
        if not isinstance(retries, int) or retries < 0:
            raise ConfigError(f"{transport.device}: retries must be an integer >= 0, got {retries!r}")
        self.transport = transport
        self.retries = retries
        self.timeout_s = float(timeout_s)
        self.move_timeout_s = float(move_timeout_s)
        self.lock = threading.RLock()
        self.unsolicited: list[ElliptecFrame] = []  # BS/BO frames seen (front-panel buttons)
        self.users = 0

    @property
    def port(self) -> str:
        return self.transport.url

    def close(self) -> None:
        self.transport.close()

    # -- one exchange ----------------------------------------------------------------------------------
    def _read_reply(self, address: str, timeout_s: float, device: str) -> ElliptecFrame:
        for _ in range(_MAX_SKIPPED):
            raw = self.transport.read_until(b"\r\n", timeout_s=timeout_s)
            frame = parse_frame(raw, device=device, port=self.port)
            if frame.command in UNSOLICITED:
                self.unsolicited.append(frame)
                continue
            if frame.address != address:
                raise ReplyError(f"reply from address {frame.address}, expected {address}", reply=raw,
                                 device=device, port=self.port)
            return frame
        raise ReplyError(f"more than {_MAX_SKIPPED} unsolicited frames without a reply", device=device,
                         port=self.port)

    def _resync(self) -> None:
        # MAN §3: a CR clears the module's receiving state machine; then drop whatever arrived.
        self.transport.write(b"\r")
        self.transport.drain()

    def _clear_status(self, address: str, device: str) -> None:
        """Read ``gs`` once so the module forgets a stored error code (PLL-E does the same)."""
        try:
            self.transport.write(f"{address}gs".encode("ascii"))
            self._read_reply(address, self.timeout_s, device)
        except (DeviceTimeout, ReplyError):
            self._resync()

    def query(self, address: str, command: str, data: str = "", *, expect: str, device: str) -> ElliptecFrame:
        """Send a query and return its reply, retrying lost/garbled replies and busy answers.

        ``expect`` is the reply command (``"PO"`` for ``gp``); a ``GS`` reply with a non-zero code to any
        other query raises the matching :class:`ElliptecFault` (after clearing it with ``gs``). For
        ``expect="GS"`` (setters such as ``sv``) the code must be 0.
        """
        msg = f"{address}{command}{data}".encode("ascii")
        last: DeviceError | None = None
        with self.lock:
            for _ in range(self.retries + 1):
                if last is not None:
                    note_retry(device, repr(command), last)
                try:
                    self.transport.write(msg)
                    frame = self._read_reply(address, self.timeout_s, device)
                except (DeviceTimeout, ReplyError) as err:
                    last = err
                    self._resync()
                    continue
                if frame.command == "GS" and (expect != "GS" or frame.data != "00") and command != "gs":
                    code = int(frame.data, 16)
                    fault = _status_error(code, device=device, port=self.port, what=f"{command!r}")
                    if code == 0x09:
                        last = fault
                        continue
                    self._clear_status(address, device)
                    raise fault
                if frame.command != expect:
                    last = ReplyError(f"{command!r} answered {frame.command}, expected {expect}",
                                      reply=msg, device=device, port=self.port)
                    self._resync()
                    continue
                return frame
        assert last is not None
        if isinstance(last, ElliptecBusy):
            raise last
        raise type(last)(f"{command!r} failed {self.retries + 1} times; last: {last.reason}", device=device,
                         port=self.port)

    def move(self, address: str, command: str, data: str, *, target: int | None, pulses_per_turn: int,
             device: str) -> int:
        """Send a motion command; return the final position in pulses (never re-sends the command).

        ``target`` (pulses, or None when unknown) lets a lost reply be recovered by reading the position.
        """
        msg = f"{address}{command}{data}".encode("ascii")
        with self.lock:
            self.transport.write(msg)
            lost: DeviceError
            saw_busy = False
            try:
                frame = self._read_reply(address, self.move_timeout_s, device)
                while frame.command == "GS" and frame.data == "09":
                    saw_busy = True
                    frame = self._read_reply(address, self.move_timeout_s, device)  # interim busy [TAP]
            except (DeviceTimeout, ReplyError) as err:
                lost = err
            else:
                if frame.command == "PO":
                    return decode_s32(frame.data)
                if frame.command == "GS" and frame.data != "00":
                    code = int(frame.data, 16)
                    fault = _status_error(code, device=device, port=self.port, what=f"move {msg.decode()!r}")
                    self._clear_status(address, device)
                    if isinstance(fault, ElliptecMechanicalTimeout):
                        try:
                            where = self.query(address, "gp", expect="PO", device=device)
                            fault.position_pulses = decode_s32(where.data)
                        except DeviceError:
                            fault.position_pulses = None
                    raise fault
                lost = ReplyError(f"move answered {frame.command}{frame.data}, expected PO", reply=msg,
                                  device=device, port=self.port)
            # The reply is lost or unreadable: find out where the mount is instead of moving again.
            self._resync()
            pos = decode_s32(self.query(address, "gp", expect="PO", device=device).data)
            if target is not None and _same_position(pos, target, pulses_per_turn):
                return pos
            if saw_busy:
                raise ElliptecBusy(f"move {msg.decode()!r} was answered busy and never completed; the mount is "
                                   f"at {pos} pulses; the move was not re-sent: retry when the module is idle",
                                   code=0x09, meaning=STATUS_MEANINGS[0x09], device=device, port=self.port)
            raise type(lost)(f"move {msg.decode()!r} got no valid reply ({lost.reason}); the mount is at "
                             f"{pos} pulses{'' if target is None else f', target {target}'}; the move was "
                             "not re-sent", device=device, port=self.port)


def _same_position(a: int, b: int, turn: int) -> bool:
    d = (a - b) % turn
    return min(d, turn - d) <= 1


class ElliptecRotator(Rotator):
    """One ELL14/ELL18 on an :class:`ElliptecBus`.

    Parameters
    ----------
    bus : the shared bus of the port.
    address : module address 0-15 (int) or one hex character.
    name : the device's name in the rig (used in errors).

    The module is identified at construction (``in``); pulses per degree come from that reply.
    """

    def __init__(self, bus: ElliptecBus, address: int | str = 0, *, name: str = "rotator") -> None:
        self.name = name
        self.bus = bus
        self.address = _address(address, name)
        self._closed = False
        self._last: int | None = None
        frame = bus.query(self.address, "in", expect="IN", device=name)
        self.info = parse_info(frame.data, device=name, port=bus.port)
        if self.info.travel != 360:
            raise DeviceFault(f"{self.info.model} reports a travel of {self.info.travel}, not 360 deg: it is not "
                              "a rotation mount; use a rotator (ELL14/ELL18) for the analyzer", device=name,
                              port=bus.port)
        self.pulses_per_deg = self.info.pulses_per_deg
        bus.users += 1

    # -- conversions -----------------------------------------------------------------------------------
    @property
    def pulses_per_turn(self) -> int:
        return self.info.pulses

    def _deg(self, pulses: int) -> float:
        return pulses_to_deg(pulses % self.pulses_per_turn, self.pulses_per_deg)

    def _move(self, command: str, data: str, target: int | None) -> float:
        try:
            pos = self.bus.move(self.address, command, data, target=target,
                                pulses_per_turn=self.pulses_per_turn, device=self.name)
        except ElliptecMechanicalTimeout as err:
            if err.position_pulses is not None:
                self._last = err.position_pulses
                err.position_deg = self._deg(err.position_pulses)
            raise
        self._last = pos
        return self._deg(pos)

    # -- Rotator ---------------------------------------------------------------------------------------
    def identity(self) -> DeviceIdentity:
        i = self.info
        return DeviceIdentity(driver="elliptec", model=i.model, serial=i.serial, firmware=i.firmware,
                              port=self.bus.port,
                              extra={"address": self.address, "year": i.year, "hardware_release":
                                     i.hardware_release, "imperial": i.imperial, "travel": i.travel,
                                     "pulses": i.pulses})

    def _check(self) -> None:
        if self._closed:
            raise DeviceError("the rotator is closed; reopen it", device=self.name, port=self.bus.port)

    def home(self, direction: str = "cw") -> float:
        """Home the mount (``ho0`` clockwise, ``ho1`` counter-clockwise); return the angle (deg)."""
        self._check()
        if direction not in ("cw", "ccw"):
            raise ConfigError(f"{self.name}: home direction {direction!r}; use 'cw' or 'ccw'")
        return self._move("ho", "0" if direction == "cw" else "1", 0)

    def move_to(self, deg: float) -> float:
        """Move to ``deg`` modulo 360 (absolute, ``ma``); return the angle reached in [0, 360)."""
        self._check()
        target = deg_to_pulses(float(deg) % 360.0, self.pulses_per_deg) % self.pulses_per_turn
        return self._move("ma", encode_s32(target), target)

    def move_by(self, deg: float) -> float:
        """Relative move by ``deg`` (signed, ``mr``); return the angle reached in [0, 360)."""
        self._check()
        dist = deg_to_pulses(float(deg), self.pulses_per_deg)
        target = None if self._last is None else self._last + dist
        return self._move("mr", encode_s32(dist), target)

    def position(self) -> float:
        """Current angle (``gp``) in [0, 360) deg."""
        self._check()
        pos = decode_s32(self.bus.query(self.address, "gp", expect="PO", device=self.name).data)
        self._last = pos
        return self._deg(pos)

    def velocity(self) -> int:
        """Velocity setting in percent of maximum (``gv``)."""
        self._check()
        return int(self.bus.query(self.address, "gv", expect="GV", device=self.name).data, 16)

    def set_velocity(self, percent: int) -> None:
        """Set the velocity (``sv``), 0-100 % (the manual warns of stalls below about 25-45 %)."""
        self._check()
        if isinstance(percent, bool) or not isinstance(percent, int) or not 0 <= percent <= 100:
            raise ConfigError(f"{self.name}: velocity {percent!r} %; give an integer 0-100")
        self.bus.query(self.address, "sv", f"{percent:02X}", expect="GS", device=self.name)

    def stop(self) -> None:
        """Stop continuous motion (``st``; ELL14 only, other models raise ElliptecFault code 03)."""
        self._check()
        self.bus.query(self.address, "st", expect="GS", device=self.name)

    def status(self) -> int:
        """Read (and thereby clear) the module's status code (``gs``)."""
        self._check()
        return int(self.bus.query(self.address, "gs", expect="GS", device=self.name).data, 16)

    def state(self) -> dict[str, Any]:
        return {"position_deg": self.position(), "velocity_pct": self.velocity(), "address": self.address}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        _release_bus(self.bus)


def _address(address: int | str, name: str) -> str:
    if isinstance(address, bool):
        raise ConfigError(f"{name}: address {address!r}; give 0-15 or one hex digit 0-F")
    if isinstance(address, int):
        if 0 <= address <= 15:
            return format(address, "X")
    elif isinstance(address, str) and len(address) == 1 and address.upper() in _HEX:
        return address.upper()
    raise ConfigError(f"{name}: Elliptec address {address!r}; give 0-15 or one hex digit 0-F")


# -- shared buses by port ------------------------------------------------------------------------------
_BUSES: dict[str, ElliptecBus] = {}
_BUSES_LOCK = threading.Lock()


def open_bus(port: str, *, device: str = "elliptec", timeout_s: float = 2.0, retries: int = 2,
             move_timeout_s: float = 30.0) -> ElliptecBus:
    """The shared bus for ``port`` (opened on first use with 9600 8N1; later callers share it)."""
    with _BUSES_LOCK:
        bus = _BUSES.get(port)
        if bus is not None and bus.transport.is_open:
            return bus
        transport = SerialTransport(port, device=device, baudrate=9600, timeout_s=timeout_s,
                                    terminator=b"\r\n")
        bus = ElliptecBus(transport, retries=retries, timeout_s=timeout_s, move_timeout_s=move_timeout_s)
        _BUSES[port] = bus
        return bus


def _release_bus(bus: ElliptecBus) -> None:
    with _BUSES_LOCK:
        bus.users -= 1
        if bus.users <= 0:
            bus.close()
            if _BUSES.get(bus.port) is bus:
                del _BUSES[bus.port]


def from_config(name: str, cfg: Mapping[str, Any]) -> ElliptecRotator:
    """Open the rotator a rig configuration describes.

    ``cfg`` keys: ``port`` (required: path or URL), ``address`` (0-15, default 0), ``timeout_s`` (query
    reply timeout, default 2.0), ``move_timeout_s`` (default 30.0), ``retries`` (default 2). Other keys
    (``kind``, ``driver``, ``world``, ...) belong to the rig and are ignored. Rotators on the same port share
    one bus; its settings are those of the first one opened.
    """
    port = cfg.get("port")
    if not isinstance(port, str) or not port:
        raise ConfigError(f"device {name!r}: 'port' is missing; set it to /dev/ttyUSB0, COM3 or a sim:// URL")
    bus = open_bus(port, device=name, timeout_s=config_number(cfg, "timeout_s", 2.0, device=name),
                   retries=config_number(cfg, "retries", 2, device=name, integer=True, lo=0),
                   move_timeout_s=config_number(cfg, "move_timeout_s", 30.0, device=name))
    try:
        return ElliptecRotator(bus, cfg.get("address", 0), name=name)
    except BaseException:
        bus.users += 1  # balance the release below for a rotator that never registered
        _release_bus(bus)
        raise


def find_port(serial: str, candidate_urls: Iterable[str], *, addresses: Iterable[int] | None = None,
              timeout_s: float = 0.5) -> tuple[str, str]:
    """Find the port and address where the module with serial number ``serial`` answers.

    Opens each candidate port in turn (9600 8N1), asks each address (default: all 16) for ``in`` and
    returns ``(url, address)`` of the first match. Use it after a :class:`~labrig.errors.DeviceDisconnected`
    when a USB adapter came back under another name, then reopen with :func:`from_config`.

    Raises :class:`~labrig.errors.DeviceNotFound` naming every port tried.
    """
    tried: list[str] = []
    addrs = [format(a, "X") for a in (range(16) if addresses is None else addresses)]
    for url in candidate_urls:
        try:
            transport = SerialTransport(url, device=f"elliptec {serial}", baudrate=9600, timeout_s=timeout_s)
        except (DeviceNotFound, ConfigError) as err:
            tried.append(f"{url} ({err})")
            continue
        try:
            for a in addrs:
                try:
                    transport.write(f"{a}in".encode("ascii"))
                    frame = parse_frame(transport.read_until(b"\r\n"))
                    if frame.command == "IN" and parse_info(frame.data).serial == serial:
                        return url, a
                except (DeviceTimeout, ReplyError):
                    transport.drain()
                    continue
            tried.append(f"{url} (no module with serial {serial})")
        except DeviceError as err:
            tried.append(f"{url} ({err})")
        finally:
            transport.close()
    raise DeviceNotFound(f"no Elliptec module with serial {serial} on any candidate port: {'; '.join(tried)}",
                         device=f"elliptec {serial}")
