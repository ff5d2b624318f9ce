"""Simulated Thorlabs Elliptec bus (ELL14 rotation mounts, ELL18 rotation stages), byte for byte.

Wire behaviour follows the ELLx protocol manual as summarised in ``docs/devices.md`` §1:
``ADDRESS + command (2 lowercase chars) + fixed-length hex data`` in, ``ADDRESS + COMMAND (uppercase) + data
+ CR LF`` out; a CR or LF resets the parser; a partial command is dropped after 2 s without bytes; frames
for an address not on the bus get no answer; errors are stored and returned (and cleared) by ``gs``; moves
answer ``PO`` + position when the motion ends, after the time a motor needs.

URL (``sim://elliptec?...``), every key optional:

==============  ==================================================================================================
key             meaning (default)
==============  ==================================================================================================
world           name of the simulated world the mounts act on (``default``)
bus             comma list of ``ADDRESS:MODEL`` (``0:ELL14``); addresses 0-F, models ELL14 or ELL18
serial          comma list of 8-character serial numbers, in bus order (``11400517``, then +1 per device)
pulses          comma list of pulses per 360 deg reported in ``in`` (``143360``, the value real ELL14 units
                report; the manual says 262144; the driver must use the reply)
key             comma list of world rotator keys, in bus order (``analyzer``, then ``rotator<ADDR>``)
speed           deg/s at 100 % velocity (``430``; **unconfirmed**, a parameter)
settle          extra seconds per move and per home (``0.05``; **unconfirmed**)
range           ``wrap`` (positions taken modulo one turn) or ``reject`` (a target outside [0, 360) deg
                answers ``GS0C``); the real behaviour is **unconfirmed** (``wrap``)
interim_busy    true: a move first answers ``GS09`` and then ``PO`` when done (``false``; **unconfirmed**)
year, firmware, hardware   ``in`` fields (``2023``, ``17``, ``01``)
faults          name of a registered fault plan (:mod:`labrig.sim.faults`)
==============  ==================================================================================================

Not simulated (answer ``GS03``): ``c1``/``c2`` current curves. ``s1``/``s2``, ``om``, ``cm`` answer ``GS00``
after a fixed simulated time without changing anything.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from labrig.errors import ConfigError
from labrig.sim._serial_host import Reply, SerialDeviceModel, query_bool, query_float, world_for
from labrig.sim.clock import SimClock

# host -> device data length per command [docs/devices.md §1.4, MAN]; unknown commands carry no data.
COMMAND_DATA_LENGTH: dict[str, int] = {
    "in": 0, "gs": 0, "us": 0, "ca": 1, "i1": 0, "i2": 0, "f1": 4, "f2": 4, "b1": 4, "b2": 4, "s1": 0,
    "s2": 0, "c1": 0, "c2": 0, "is": 2, "ho": 1, "ma": 8, "mr": 8, "gp": 0, "go": 0, "so": 8, "gj": 0,
    "sj": 8, "fw": 0, "bw": 0, "gv": 0, "sv": 2, "st": 0, "sk": 0, "om": 0, "cm": 0,
}
MODEL_CODES = {"ELL14": 0x0E, "ELL18": 0x12}
HEX = set("0123456789ABCDEFabcdef")
INTERBYTE_TIMEOUT_S = 2.0  # MAN §3: a partial packet is dropped after 2 s without bytes


def _s32(h: str) -> int:
    # signed 32-bit two's complement from 8 hex chars [docs/devices.md §1.2]
    v = int(h, 16)
    return v - (1 << 32) if v & 0x80000000 else v


def _h32(v: int) -> str:
    return format(v & 0xFFFFFFFF, "08X")


@dataclass
class ElliptecUnit:
    """State of one simulated module on the bus (position in encoder pulses)."""

    address: str
    model: str
    serial: str
    pulses: int
    key: str
    year: int = 2023
    firmware: str = "17"
    hardware: str = "01"
    travel: int = 360
    position: int = 0
    home_offset: int = 0
    jog: int = 0
    velocity: int = 100
    status: int = 0
    homed: bool = False
    busy_until: float = 0.0
    isolated_until: float = 0.0
    periods: dict[str, int] = field(default_factory=lambda: {"f1": 0x00BD, "b1": 0x008B, "f2": 0x00BD,
                                                              "b2": 0x008B})

    def degrees(self) -> float:
        return (self.position % self.pulses) * 360.0 / self.pulses


class ElliptecBusModel(SerialDeviceModel):
    """One serial port with one or more Elliptec modules on it.

    Parameters
    ----------
    units : the modules (distinct addresses).
    clock : simulated clock (moves take simulated time on it).
    world : the world whose rotator keys the modules set (None: no world).
    speed_deg_s : speed at 100 % velocity, deg/s.
    settle_s : extra time per move, s.
    range_mode : ``"wrap"`` or ``"reject"`` (see the module docstring).
    interim_busy : emit ``GS09`` before the final ``PO`` of a move.
    """

    def __init__(self, units: list[ElliptecUnit], *, clock: SimClock, world=None,
                 speed_deg_s: float = 430.0, settle_s: float = 0.05, range_mode: str = "wrap",
                 interim_busy: bool = False) -> None:
        super().__init__(clock)
        if not units:
            raise ConfigError("a simulated Elliptec bus needs at least one module (bus=0:ELL14)")
        self.units: dict[str, ElliptecUnit] = {}
        for u in units:
            if u.address in self.units:
                raise ConfigError(f"simulated Elliptec bus: address {u.address} used twice; give each module "
                                  "its own address 0-F")
            self.units[u.address] = u
        if range_mode not in ("wrap", "reject"):
            raise ConfigError(f"sim://elliptec range={range_mode!r}; use wrap or reject")
        if not speed_deg_s > 0:
            raise ConfigError(f"sim://elliptec speed={speed_deg_s!r} must be > 0 deg/s")
        self.world = world
        self.speed_deg_s = float(speed_deg_s)
        self.settle_s = float(settle_s)
        self.range_mode = range_mode
        self.interim_busy = bool(interim_busy)
        self.serial_number = units[0].serial
        self._buf = ""
        self._last_byte = 0.0
        for u in units:
            self._publish(u)

    # -- parsing ---------------------------------------------------------------------------------------
    def feed(self, data: bytes, wall_time: float) -> list[str]:
        if self._buf and wall_time - self._last_byte > INTERBYTE_TIMEOUT_S:
            self._buf = ""
        self._last_byte = wall_time
        out: list[str] = []
        for ch in data.decode("latin-1"):
            if ch in "\r\n":
                self._buf = ""  # MAN §3: CR clears the receiving state machine
                continue
            if not self._buf and ch not in HEX:
                continue  # not an address: ignore the byte
            self._buf += ch
            if len(self._buf) >= 3:
                need = 3 + COMMAND_DATA_LENGTH.get(self._buf[1:3], 0)
                if len(self._buf) >= need:
                    out.append(self._buf)
                    self._buf = ""
        return out

    # -- replies ---------------------------------------------------------------------------------------
    @staticmethod
    def _frame(addr: str, cmd: str, data: str = "", delay_s: float = 0.0, action=None) -> Reply:
        return Reply(f"{addr}{cmd}{data}\r\n".encode("ascii"), delay_s, action)

    def _gs(self, unit: ElliptecUnit, code: int, delay_s: float = 0.0) -> Reply:
        if code not in (0, 9):
            unit.status = code  # stored until read by gs [MAN §STATUS]
        return self._frame(unit.address, "GS", f"{code:02X}", delay_s)

    def _publish(self, unit: ElliptecUnit) -> None:
        if self.world is not None:
            self.world.set_rotator(unit.key, unit.degrees())

    def busy_reply(self, command: str) -> list[Reply]:
        unit = self.units.get(command[:1].upper())
        return [] if unit is None else [self._frame(unit.address, "GS", "09")]

    def _move_time(self, unit: ElliptecUnit, pulses: int) -> float:
        deg = abs(pulses) * 360.0 / unit.pulses
        return deg / (self.speed_deg_s * max(unit.velocity, 1) / 100.0) + self.settle_s

    def _move(self, unit: ElliptecUnit, target: int, *, fraction: float = 1.0) -> list[Reply]:
        if self.range_mode == "wrap":
            target %= unit.pulses
        elif not 0 <= target < unit.pulses:
            return [self._gs(unit, 0x0C)]
        start = unit.position
        end = start + int((target - start) * fraction)
        delay = self._move_time(unit, end - start)
        unit.position = end
        unit.busy_until = self.clock.now() + delay

        def done() -> None:
            self._publish(unit)

        replies: list[Reply] = []
        if self.interim_busy:
            replies.append(self._frame(unit.address, "GS", "09"))
        if fraction < 1.0:
            replies.append(self._gs(unit, 0x02, delay))
            replies[-1].action = done
        else:
            replies.append(self._frame(unit.address, "PO", _h32(end), delay, done))
        return replies

    def stall(self, command: str) -> list[Reply] | None:
        unit = self.units.get(command[:1].upper())
        cmd = command[1:3]
        if unit is None or cmd not in ("ma", "mr", "ho", "fw", "bw"):
            return None
        return self._move(unit, self._target(unit, cmd, command[3:]), fraction=0.5)

    def _target(self, unit: ElliptecUnit, cmd: str, data: str) -> int:
        if cmd == "ma":
            return _s32(data)
        if cmd == "mr":
            return unit.position + _s32(data)
        if cmd == "fw":
            return unit.position + unit.jog
        if cmd == "bw":
            return unit.position - unit.jog
        return 0  # ho: home is position 0

    def press_button(self, address: str, button: str) -> bytes:
        """A physical FWD/BWD button press: jog the module; return the unsolicited ``BS``/``BO`` bytes.

        Hand them to the host with ``host.push_unsolicited(...)`` to have them arrive on the wire.
        """
        unit = self.units[address.upper()]
        step = unit.jog if unit.jog else unit.pulses // 8
        unit.position = (unit.position + (step if button == "fw" else -step)) % unit.pulses
        self._publish(unit)
        return (f"{unit.address}BS09\r\n{unit.address}BO{_h32(unit.position)}\r\n").encode("ascii")

    def execute(self, command: str) -> list[Reply]:
        addr, cmd, data = command[:1].upper(), command[1:3], command[3:]
        unit = self.units.get(addr)
        if unit is None:
            return []  # another module's frame: stay silent
        now = self.clock.now()
        if now < unit.isolated_until:
            return []
        if now < unit.busy_until:
            return [self._frame(addr, "GS", "09")]
        if cmd not in COMMAND_DATA_LENGTH:
            return [self._gs(unit, 0x03)]
        if data and not set(data) <= HEX:
            return [self._gs(unit, 0x03)]
        handler = getattr(self, f"_cmd_{cmd}", None)
        if handler is None:
            return [self._gs(unit, 0x03)]
        return handler(unit, data)

    # -- commands (one method per command; see the table in docs/devices.md §1.4) ----------------------------
    def _cmd_in(self, u: ElliptecUnit, data: str) -> list[Reply]:
        body = (f"{MODEL_CODES[u.model]:02X}{u.serial}{u.year:04d}{u.firmware}{u.hardware}"
                f"{u.travel:04X}{u.pulses:08X}")
        return [self._frame(u.address, "IN", body)]

    def _cmd_gs(self, u: ElliptecUnit, data: str) -> list[Reply]:
        code, u.status = u.status, 0  # reading the status clears it [MAN §STATUS]
        return [self._frame(u.address, "GS", f"{code:02X}")]

    def _cmd_us(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return [self._gs(u, 0)]

    def _cmd_ca(self, u: ElliptecUnit, data: str) -> list[Reply]:
        new = data.upper()
        if new != u.address and new in self.units:
            return [self._gs(u, 0x04)]
        del self.units[u.address]
        u.address = new
        self.units[new] = u
        return [self._gs(u, 0)]  # acknowledged from the new address [MAN §CHANGEADDRESS]

    def _cmd_i1(self, u: ElliptecUnit, data: str, n: str = "1") -> list[Reply]:
        # loop, motor, current, ramp up, ramp down, forward period, backward period [MAN §MOTOR1INFO]
        body = f"10{0x0428:04X}FFFFFFFF{u.periods['f' + n]:04X}{u.periods['b' + n]:04X}"
        return [self._frame(u.address, "I" + n, body)]

    def _cmd_i2(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._cmd_i1(u, data, "2")

    def _set_period(self, u: ElliptecUnit, key: str, data: str) -> list[Reply]:
        v = int(data, 16)
        if not v & 0x8000:
            return [self._gs(u, 0x04)]
        u.periods[key] = {"f": 0x00BD, "b": 0x008B}[key[0]] if v == 0x8FFF else v & 0x7FFF
        return [self._gs(u, 0)]

    def _cmd_f1(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._set_period(u, "f1", data)

    def _cmd_f2(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._set_period(u, "f2", data)

    def _cmd_b1(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._set_period(u, "b1", data)

    def _cmd_b2(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._set_period(u, "b2", data)

    def _cmd_s1(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return [self._gs(u, 0, delay_s=1.0)]

    _cmd_s2 = _cmd_s1

    def _cmd_is(self, u: ElliptecUnit, data: str) -> list[Reply]:
        u.isolated_until = self.clock.now() + 60.0 * int(data, 16)
        return []

    def _cmd_ho(self, u: ElliptecUnit, data: str) -> list[Reply]:
        if data not in ("0", "1"):
            return [self._gs(u, 0x04)]
        u.homed = True
        return self._move(u, 0)

    def _cmd_ma(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._move(u, _s32(data))

    def _cmd_mr(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._move(u, u.position + _s32(data))

    def _cmd_fw(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._move(u, u.position + u.jog)

    def _cmd_bw(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return self._move(u, u.position - u.jog)

    def _cmd_gp(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return [self._frame(u.address, "PO", _h32(u.position))]

    def _cmd_go(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return [self._frame(u.address, "HO", _h32(u.home_offset))]

    def _cmd_so(self, u: ElliptecUnit, data: str) -> list[Reply]:
        u.home_offset = _s32(data)
        return [self._gs(u, 0)]

    def _cmd_gj(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return [self._frame(u.address, "GJ", _h32(u.jog))]

    def _cmd_sj(self, u: ElliptecUnit, data: str) -> list[Reply]:
        u.jog = _s32(data)
        return [self._gs(u, 0)]

    def _cmd_gv(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return [self._frame(u.address, "GV", f"{u.velocity:02X}")]

    def _cmd_sv(self, u: ElliptecUnit, data: str) -> list[Reply]:
        v = int(data, 16)
        if v > 100:
            return [self._gs(u, 0x04)]  # percent 0-100 [MAN §VELOCITY]; refusal code **unconfirmed**
        u.velocity = v
        return [self._gs(u, 0)]

    def _cmd_st(self, u: ElliptecUnit, data: str) -> list[Reply]:
        # only the ELL14 supports st (continuous motion); others answer "command error" [MAN §MOTIONSTOP]
        return [self._gs(u, 0 if u.model == "ELL14" else 0x03)]

    def _cmd_sk(self, u: ElliptecUnit, data: str) -> list[Reply]:
        return [self._gs(u, 0)]

    def _cmd_om(self, u: ElliptecUnit, data: str) -> list[Reply]:
        u.busy_until = self.clock.now() + 120.0
        return [self._gs(u, 0, delay_s=120.0)]

    _cmd_cm = _cmd_om


def _split(query: dict[str, str], key: str) -> list[str]:
    raw = query.get(key, "")
    return [p.strip() for p in raw.split(",") if p.strip()] if raw else []


def model_from_query(query: dict[str, str]) -> ElliptecBusModel:
    """Build the bus for a ``sim://elliptec?...`` URL (keys in the module docstring)."""
    known = {"world", "bus", "serial", "pulses", "key", "speed", "settle", "range", "interim_busy", "year",
             "firmware", "hardware", "faults"}
    unknown = set(query) - known
    if unknown:
        raise ConfigError(f"sim://elliptec: unknown URL key(s) {sorted(unknown)}; known: {sorted(known)}")
    bus = _split(query, "bus") or ["0:ELL14"]
    serials = _split(query, "serial")
    pulses = _split(query, "pulses")
    keys = _split(query, "key")
    units: list[ElliptecUnit] = []
    for i, item in enumerate(bus):
        addr, _, model = item.partition(":")
        addr, model = addr.strip().upper(), (model.strip().upper() or "ELL14")
        if len(addr) != 1 or addr not in HEX:
            raise ConfigError(f"sim://elliptec bus entry {item!r}: the address must be one hex digit 0-F")
        if model not in MODEL_CODES:
            raise ConfigError(f"sim://elliptec bus entry {item!r}: model must be one of {sorted(MODEL_CODES)}")
        serial = serials[i] if i < len(serials) else f"{int(serials[0] if serials else '11400517') + i:08d}"
        if len(serial) != 8 or not serial.isdigit():
            raise ConfigError(f"sim://elliptec serial {serial!r} must be 8 digits")
        try:
            p = int(pulses[i] if i < len(pulses) else (pulses[0] if pulses else 143360))
        except ValueError:
            raise ConfigError(f"sim://elliptec pulses={query.get('pulses')!r} must be integers") from None
        if not 0 < p < 2**31:
            raise ConfigError(f"sim://elliptec pulses={p} must be a positive 32-bit count per 360 deg")
        key = keys[i] if i < len(keys) else ("analyzer" if i == 0 else f"rotator{addr}")
        fw = query.get("firmware", "17")
        hw = query.get("hardware", "01")
        if len(fw) != 2 or len(hw) != 2 or not set(hw) <= HEX:
            raise ConfigError("sim://elliptec firmware and hardware must be 2 characters (hardware hex)")
        units.append(ElliptecUnit(addr, model, serial, p, key,
                                  year=int(query_float(query, "year", 2023, lo=1970, hi=9999)),
                                  firmware=fw, hardware=hw.upper()))
    world = world_for(query)
    rng_mode = query.get("range", "wrap") or "wrap"
    return ElliptecBusModel(units, clock=world.clock, world=world,
                            speed_deg_s=query_float(query, "speed", 430.0, lo=1e-6),
                            settle_s=query_float(query, "settle", 0.05, lo=0.0),
                            range_mode=rng_mode, interim_busy=query_bool(query, "interim_busy", False))
