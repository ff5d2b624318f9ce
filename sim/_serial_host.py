"""Hosting a simulated serial device: behind pyserial's ``sim://`` URL handler, or behind a pty.

A device model (:class:`SerialDeviceModel`: the Elliptec bus in :mod:`labrig.sim.elliptec`, the OBIS laser in
:mod:`labrig.sim.obis`) turns received bytes into commands and commands into :class:`Reply` objects. A
:class:`SerialHost` sits between the model and a port: it applies the device's fault plan
(:mod:`labrig.sim.faults`) to each command, schedules each reply at the time the real device would send it,
and hands bytes to readers through a condition variable (no polling).

Timing: a reply's ``delay_s`` is simulated time (a motor move). On an instant clock the host advances the
clock by that much and the reply is ready at once; on a real-time clock the reply becomes readable
``delay_s`` wall seconds later. A ``late_reply`` fault adds wall seconds in both cases, because transport
timeouts are wall time.

URLs (parsed by :func:`open_url`; every query key is documented by the device module):

- ``sim://elliptec?...`` and ``sim://obis?...``: a new simulated device per open.
- ``sim://moved/<label>``: a device that disconnected with a ``reappear`` fault and came back under
  ``<label>``; it keeps its state (position, serial number). Opening an unknown label fails like a missing
  port (``SerialException``).
"""

from __future__ import annotations

import abc
import importlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import parse_qsl, urlsplit

from labrig.errors import ConfigError
from labrig.sim.clock import SimClock
from labrig.sim.faults import FaultPlan, FaultRule, garble_bytes, get_plan, truncate_bytes

SERIAL_FAULT_KINDS = ("no_reply", "late_reply", "garble", "truncate", "busy", "stall", "disconnect",
                      "reappear")

#: URL netloc -> "module:function" building a model from the URL's query dict.
DEVICE_FACTORIES: dict[str, str] = {
    "elliptec": "labrig.sim.elliptec:model_from_query",
    "obis": "labrig.sim.obis:model_from_query",
}


class PortGone(OSError):
    """Raised by a host whose device disconnected (the URL handler turns it into ``SerialException``)."""


@dataclass
class Reply:
    """Bytes a device sends, ``delay_s`` simulated seconds after the command, and what happens then.

    ``action`` runs when the reply is due (e.g. the world learns the rotator's new angle).
    """

    data: bytes
    delay_s: float = 0.0
    action: Callable[[], None] | None = None


class SerialDeviceModel(abc.ABC):
    """A simulated device's protocol logic. Subclasses parse bytes into commands and answer them."""

    #: terminator of the device's replies (a garble/truncate fault keeps/drops it).
    reply_terminator: bytes = b"\r\n"
    #: serial number, used to name the URL a ``reappear`` fault brings the device back at.
    serial_number: str = "0"

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock

    @abc.abstractmethod
    def feed(self, data: bytes, wall_time: float) -> list[str]:
        """Take received bytes; return the commands they complete (as text, terminators stripped)."""

    @abc.abstractmethod
    def execute(self, command: str) -> list[Reply]:
        """Act on one complete command; return the replies."""

    @abc.abstractmethod
    def busy_reply(self, command: str) -> list[Reply]:
        """What the device answers when it refuses ``command`` as busy (without acting)."""

    def stall(self, command: str) -> list[Reply] | None:
        """Motion stalls part-way: the replies, or None when ``command`` is not a motion command."""
        return None


@dataclass
class _Pending:
    wall_due: float
    data: bytes
    action: Callable[[], None] | None


_MOVED: dict[str, SerialDeviceModel] = {}
_MOVED_LOCK = threading.Lock()


def moved_labels() -> list[str]:
    """Labels of devices that reappeared (``sim://moved/<label>``)."""
    with _MOVED_LOCK:
        return sorted(_MOVED)


def forget_moved(label: str | None = None) -> None:
    """Forget one reappeared device (or all of them)."""
    with _MOVED_LOCK:
        if label is None:
            _MOVED.clear()
        else:
            _MOVED.pop(label, None)


class SerialHost:
    """One open port onto a simulated device: fault plan, reply scheduling, and the receive buffer.

    Parameters
    ----------
    model : the device.
    faults : the fault plan (a live copy: it counts commands); None for no faults.
    url : the URL the port was opened with (for messages).
    """

    def __init__(self, model: SerialDeviceModel, *, faults: FaultPlan | None = None, url: str = "") -> None:
        self.model = model
        self.faults = faults if faults is not None else FaultPlan()
        self.url = url
        self.clock = model.clock
        self._cond = threading.Condition()
        self._pending: list[_Pending] = []
        self._rx = bytearray()
        self._gone: str | None = None
        self.closed = False
        self.reappeared_at: str | None = None
        self.log: list[tuple[str, bytes]] = []  # ("rx"|"tx", bytes) as the device saw them

    # -- port side -------------------------------------------------------------------------------------
    def write(self, data: bytes) -> int:
        """Bytes from the host to the device. Raises :class:`PortGone` once the device disconnected."""
        with self._cond:
            if self._gone:
                raise PortGone(self._gone)
            self.log.append(("rx", bytes(data)))
            for command in self.model.feed(bytes(data), time.monotonic()):
                self._handle(command)
                if self._gone:
                    break
            self._cond.notify_all()
        return len(data)

    def read(self, size: int, timeout: float | None) -> bytes:
        """Up to ``size`` bytes; waits up to ``timeout`` s (None: forever, 0: do not wait) for the first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                self._pump()
                if self._rx:
                    out = bytes(self._rx[:size])
                    del self._rx[:size]
                    return out
                if self._gone:
                    raise PortGone(self._gone)
                if self.closed:
                    return b""
                now = time.monotonic()
                waits = [p.wall_due - now for p in self._pending]
                if deadline is not None:
                    waits.append(deadline - now)
                wait = min(waits) if waits else None
                if wait is not None and wait <= 0:
                    if deadline is not None and now >= deadline:
                        return b""
                    continue
                self._cond.wait(wait)

    def in_waiting(self) -> int:
        with self._cond:
            self._pump()
            if self._gone and not self._rx:
                raise PortGone(self._gone)
            return len(self._rx)

    def next_due(self) -> float | None:
        """Wall time (``time.monotonic``) at which the next scheduled reply becomes readable, or None."""
        with self._cond:
            return min((p.wall_due for p in self._pending), default=None)

    def reset_input(self) -> None:
        with self._cond:
            self._pump()
            self._rx.clear()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    @property
    def gone(self) -> bool:
        return self._gone is not None

    def push_unsolicited(self, data: bytes) -> None:
        """Queue bytes the device sends on its own (Elliptec ``BS``/``BO`` after a button press)."""
        with self._cond:
            self._pending.append(_Pending(time.monotonic(), bytes(data), None))
            self._cond.notify_all()

    # -- device side -----------------------------------------------------------------------------------
    def _pump(self) -> None:
        now = time.monotonic()
        due = [p for p in self._pending if p.wall_due <= now]
        if not due:
            return
        self._pending = [p for p in self._pending if p.wall_due > now]
        for p in sorted(due, key=lambda p: p.wall_due):
            if p.action is not None:
                p.action()
            if p.data:
                self._rx += p.data
                self.log.append(("tx", p.data))

    def _handle(self, command: str) -> None:
        rule: FaultRule | None = None
        if self.faults.rules:
            rule = self.faults.check(SERIAL_FAULT_KINDS, command)
        kind = rule.kind if rule is not None else None
        if kind == "busy":
            replies = self.model.busy_reply(command)
        elif kind == "stall":
            stalled = self.model.stall(command)
            replies = stalled if stalled is not None else self.model.execute(command)
        else:
            replies = self.model.execute(command)
        term = self.model.reply_terminator
        rng = self.faults.rng
        extra = rule.delay_s if kind == "late_reply" and rule is not None else 0.0
        base = time.monotonic()
        for i, rep in enumerate(replies):
            data = rep.data
            if kind in ("no_reply", "disconnect", "reappear"):
                data = b""
            elif kind == "garble" and i == 0:
                data = garble_bytes(data, rng, keep_tail=len(term) if data.endswith(term) else 0)
            elif kind == "truncate":
                keep = len(term) if data.endswith(term) else 0
                data = truncate_bytes(data, rng, keep_tail=keep) if i == 0 else b""
            if self.clock.instant:
                self.clock.sleep(rep.delay_s)
                if rep.action is not None:
                    rep.action()
                due = base + extra
                self._pending.append(_Pending(due, data, None))
            else:
                base += rep.delay_s
                self._pending.append(_Pending(base + extra, data, rep.action))
        if kind in ("disconnect", "reappear"):
            self._pump_actions_only()
            self._gone = f"simulated device {self.url or self.model.serial_number} disconnected"
            self._pending.clear()
            self._rx.clear()
            if kind == "reappear" and rule is not None:
                label = rule.target or f"{self.model.serial_number}-1"
                with _MOVED_LOCK:
                    _MOVED[label] = self.model
                self.reappeared_at = f"sim://moved/{label}"

    def _pump_actions_only(self) -> None:
        for p in self._pending:
            if p.action is not None:
                p.action()
                p.action = None


def parse_url(url: str) -> tuple[str, str, dict[str, str]]:
    """Split ``sim://<kind>[/<path>]?k=v&...`` into kind, path and a dict of query keys (last one wins)."""
    parts = urlsplit(url)
    if parts.scheme.lower() != "sim":
        raise ConfigError(f"simulated port URL {url!r} must start with sim://")
    kind = parts.netloc.lower()
    query: dict[str, str] = {}
    for k, v in parse_qsl(parts.query, keep_blank_values=True, strict_parsing=False):
        query[k] = v
    return kind, parts.path.strip("/"), query


def open_url(url: str) -> SerialHost:
    """Build the host for a ``sim://`` URL (a new device, or a reappeared one for ``sim://moved/<label>``).

    Raises
    ------
    ConfigError : unknown device kind or bad query values (the message names the key and the fix).
    PortGone : ``sim://moved/<label>`` with no device under that label (like a missing port).
    """
    kind, path, query = parse_url(url)
    if kind == "moved":
        with _MOVED_LOCK:
            model = _MOVED.get(path)
        if model is None:
            raise PortGone(f"no simulated device at {url!r} (reappeared devices: {moved_labels()})")
        return SerialHost(model, faults=get_plan(query.get("faults")), url=url)
    target = DEVICE_FACTORIES.get(kind)
    if target is None:
        raise ConfigError(f"sim:// URL {url!r} names an unknown device {kind!r}; use one of "
                          f"{sorted(DEVICE_FACTORIES)} or sim://moved/<label>")
    mod, attr = target.split(":")
    model = getattr(importlib.import_module(mod), attr)(dict(query))
    return SerialHost(model, faults=get_plan(query.get("faults")), url=url)


def query_float(query: dict[str, str], key: str, default: float, *, lo: float | None = None,
                hi: float | None = None) -> float:
    """A float query value, checked to be finite and within [lo, hi]."""
    raw = query.get(key)
    if raw is None or raw == "":
        return default
    try:
        v = float(raw)
    except ValueError:
        raise ConfigError(f"sim:// URL key {key}={raw!r} is not a number") from None
    bad_range = (lo is not None and v < lo) or (hi is not None and v > hi)
    if v != v or v in (float("inf"), float("-inf")) or bad_range:
        raise ConfigError(f"sim:// URL key {key}={raw!r} must be a finite number within [{lo}, {hi}]")
    return v


def query_bool(query: dict[str, str], key: str, default: bool) -> bool:
    raw = query.get(key)
    if raw is None or raw == "":
        return default
    low = raw.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"sim:// URL key {key}={raw!r} must be true or false")


def world_for(query: dict[str, str]):  # a labrig.sim.world.World
    """The simulated world a URL names (``world=NAME``, default ``default``)."""
    from labrig.sim.world import get_world

    return get_world(query.get("world") or "default")


class PtyServer:
    """Serve a :class:`SerialHost` on a pseudo-terminal, so any program can open the device by path.

    The slave side is put in raw mode (no echo, no CR/LF translation) before any traffic; the server keeps
    the slave open itself, so clients may open and close the path repeatedly. POSIX only.

    Attributes
    ----------
    path : the slave device path (``/dev/pts/N``) clients open.
    """

    def __init__(self, host: SerialHost) -> None:
        import os
        import tty

        self.host = host
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self._closed = False

    def serve(self, should_stop: Callable[[], bool], *, poll_s: float = 0.2) -> str:
        """Relay bytes until ``should_stop()`` is true (checked at least every ``poll_s`` s).

        Returns why it stopped: ``"stopped"``, or ``"disconnected"`` after a disconnect/reappear fault.
        """
        import os
        import select

        while not should_stop():
            due = self.host.next_due()
            wait = poll_s if due is None else max(0.0, min(poll_s, due - time.monotonic()))
            readable, _, _ = select.select([self.master], [], [], wait)
            try:
                if readable:
                    data = os.read(self.master, 4096)
                    if data:
                        self.host.write(data)
                out = self.host.read(4096, 0)
                while out:
                    os.write(self.master, out)
                    out = self.host.read(4096, 0)
            except PortGone:
                return "disconnected"
            except OSError as err:  # EIO: the slave side went away
                if getattr(err, "errno", None) == 5:
                    continue
                raise
        return "stopped"

    def close(self) -> None:
        import os

        if self._closed:
            return
        self._closed = True
        self.host.close()
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
