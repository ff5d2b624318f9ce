"""Laser safety: the power cap and the laser-off guarantee, for every laser line the rig opens.

A :class:`LaserGuard` wraps a :class:`~labrig.drivers._base.LaserSource` (any driver) and is itself a
LaserSource, so protocols use it in place of the driver. It enforces:

* **The cap, before any light.** ``set_power_mw`` above the line's cap (or NaN, Inf, negative) raises
  :class:`~labrig.errors.LaserSafetyError` and sends nothing to the device. ``on()`` is refused while no power
  was set through the guard, while the power set exceeds the cap, and while the line is marked unsafe.
* **Off on every exit path.**

  - an exception or Ctrl-C (KeyboardInterrupt) inside ``with guard:`` or ``with emitting(guard, mw):``;
  - a lost connection: a :class:`~labrig.errors.DeviceDisconnected` while the laser may be on marks the line
    *unsafe* (the controller may still be emitting with nobody to tell it otherwise); :meth:`LaserGuard.reconnect`
    (and :func:`all_lasers_off`) find the device again and switch it off before the line is usable again;
  - interpreter exit (``atexit``), SIGTERM and SIGINT: handlers installed once, by the first guard created in
    the main thread, switch every registered guard off and then hand the signal on to the handler that was
    there before (SIGINT: Python's KeyboardInterrupt; SIGTERM: the default action, death by the signal).

  :func:`all_lasers_off` switches every open guard off; it returns the lines it could not confirm off.

The cap comes from the rig configuration: ``max_mw_phantom`` and ``max_mw_subject`` per line; a subject
session takes the lower of the two (:func:`cap_for_session`).
"""

from __future__ import annotations

import atexit
import math
import os
import signal
import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any, TypeVar

from labrig.drivers._base import DeviceIdentity, LaserSource
from labrig.errors import ConfigError, DeviceDisconnected, DeviceError, LaserSafetyError

T = TypeVar("T")
CHANNELS = ("R", "G", "B")
SESSION_KINDS = ("phantom", "subject")

_REGISTRY: list[LaserGuard] = []
_REGISTRY_LOCK = threading.RLock()
_PREVIOUS: dict[int, Any] = {}
_HANDLED_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_atexit_installed = False


def cap_for_session(max_mw_phantom: float, max_mw_subject: float | None, session_kind: str) -> float:
    """The power cap (mW) of a line for a session: phantom cap, or the lower of the two caps for a subject.

    Raises ConfigError for a negative or non-finite cap or an unknown ``session_kind``.
    """
    if session_kind not in SESSION_KINDS:
        raise ConfigError(f"session kind {session_kind!r} is unknown; use one of {list(SESSION_KINDS)}")
    caps = []
    for label, v in (("max_mw_phantom", max_mw_phantom), ("max_mw_subject", max_mw_subject)):
        if v is None:
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{label} = {v!r} must be a number of mW") from None
        if not (math.isfinite(f) and f >= 0):
            raise ConfigError(f"{label} = {v!r} must be a finite number of mW >= 0")
        caps.append(f)
    if max_mw_phantom is None:
        raise ConfigError("max_mw_phantom is missing; every laser line needs a power cap in the rig file")
    if session_kind == "phantom":
        return caps[0]
    return min(caps)


class LaserGuard(LaserSource):
    """The safety layer around one laser line.

    Parameters
    ----------
    source : the driver of the line (any LaserSource).
    line : the line's name in the rig configuration.
    cap_mw : the highest power the guard lets through, mW (finite, >= 0).
    channels : the camera channels the line serves, from "R", "G", "B".
    """

    def __init__(self, source: LaserSource, *, line: str, cap_mw: float, channels: tuple[str, ...]) -> None:
        if not isinstance(source, LaserSource):
            raise ConfigError(f"LaserGuard needs a LaserSource driver, got {type(source).__name__}")
        if not isinstance(line, str) or not line:
            raise ConfigError(f"line = {line!r} must be the line's non-empty name")
        try:
            cap = float(cap_mw)
        except (TypeError, ValueError):
            raise ConfigError(f"cap_mw = {cap_mw!r} for line {line!r} must be a number of mW") from None
        if not (math.isfinite(cap) and cap >= 0):
            raise ConfigError(f"cap_mw = {cap_mw!r} for line {line!r} must be a finite number of mW >= 0")
        chans = tuple(channels)
        if not chans or any(c not in CHANNELS for c in chans) or len(set(chans)) != len(chans):
            raise ConfigError(f"channels = {list(chans)} for line {line!r}: list the camera channels the line "
                              "serves, each once, from R, G, B")
        self.source = source
        self.line = line
        self.cap_mw = cap
        self.channels = chans
        self.name = getattr(source, "name", line)
        self.wavelength_nm = float(getattr(source, "wavelength_nm", 0.0))
        self.unsafe: str | None = None  # why the line is unsafe (lost while possibly on), or None
        self._setpoint_mw: float | None = None
        self._maybe_on = False  # True from the moment "on" is sent until "off" is confirmed
        self._closed = False
        self._lock = threading.RLock()
        _register(self)

    @classmethod
    def from_config(cls, source: LaserSource, line_cfg: Mapping[str, Any], *, session_kind: str) -> LaserGuard:
        """Build a guard from a line's rig-configuration table (line, channels, max_mw_phantom, max_mw_subject)."""
        line = str(line_cfg.get("line", getattr(source, "name", "laser")))
        cap = cap_for_session(line_cfg.get("max_mw_phantom"),  # type: ignore[arg-type]
                              line_cfg.get("max_mw_subject"), session_kind)
        return cls(source, line=line, cap_mw=cap, channels=tuple(line_cfg.get("channels", ())))

    # -- state -----------------------------------------------------------------------------------------------
    @property
    def setpoint_mw(self) -> float | None:
        """The power last set through the guard (mW), or None."""
        return self._setpoint_mw

    @property
    def maybe_on(self) -> bool:
        """Whether the laser may be emitting (on was sent and off not yet confirmed)."""
        return self._maybe_on

    @property
    def closed(self) -> bool:
        return self._closed

    def identity(self) -> DeviceIdentity:
        return self.source.identity()

    def state(self) -> dict[str, Any]:
        st = dict(self.source.state())
        st.update(line=self.line, cap_mw=self.cap_mw, channels=list(self.channels), unsafe=self.unsafe)
        return st

    def faults(self) -> list[str]:
        """The driver's fault conditions, led by the line's unsafe mark; an unreachable device is a fault."""
        out = [] if self.unsafe is None else [f"line {self.line} unsafe: {self.unsafe}"]
        try:
            out += list(self._call(self.source.faults))
        except DeviceError as err:
            out.append(f"device unreachable: {err.reason}")
        return out

    # -- guarded calls ---------------------------------------------------------------------------------------
    def _call(self, fn: Callable[..., T], *args: Any) -> T:
        try:
            return fn(*args)
        except DeviceDisconnected as err:
            if self._maybe_on:
                self._mark_unsafe(f"connection lost while the laser may be on ({err.reason})")
            raise

    def _mark_unsafe(self, why: str) -> None:
        self.unsafe = why

    def _refuse(self, why: str, requested: float | None = None) -> LaserSafetyError:
        return LaserSafetyError(f"laser line {self.line}: {why}", line=self.line, requested=requested,
                                cap=self.cap_mw)

    def set_power_mw(self, mw: float) -> None:
        """Set the power (mW). Above the cap: LaserSafetyError, and nothing is sent to the device."""
        try:
            value = float(mw)
        except (TypeError, ValueError):
            raise self._refuse(f"power {mw!r} is not a number of mW") from None
        if not math.isfinite(value) or value < 0:
            raise self._refuse(f"power {mw!r} mW must be a finite number >= 0", requested=None)
        if value > self.cap_mw:
            raise self._refuse(f"{value:g} mW exceeds the cap of {self.cap_mw:g} mW for this session; "
                               "lower the power (the cap is max_mw_phantom / max_mw_subject in the rig file)",
                               requested=value)
        with self._lock:
            if self._closed:
                raise self._refuse("the guard is closed")
            if self.unsafe is not None:
                raise self._refuse(f"the line is unsafe ({self.unsafe}); reconnect() it first", requested=value)
            self._setpoint_mw = None  # unknown until the device took the new value
            self._call(self.source.set_power_mw, value)
            self._setpoint_mw = value

    def power_mw(self) -> float:
        with self._lock:
            return self._call(self.source.power_mw)

    def is_on(self) -> bool:
        with self._lock:
            return self._call(self.source.is_on)

    def on(self) -> None:
        """Start emission at the power set; refused (LaserSafetyError) without a power within the cap."""
        with self._lock:
            if self._closed:
                raise self._refuse("the guard is closed")
            if self.unsafe is not None:
                raise self._refuse(f"the line is unsafe ({self.unsafe}); reconnect() it first")
            if self._setpoint_mw is None:
                raise self._refuse("no power was set; call set_power_mw first")
            if self._setpoint_mw > self.cap_mw:
                raise self._refuse(f"the power set ({self._setpoint_mw:g} mW) exceeds the cap", self._setpoint_mw)
            self._maybe_on = True
            try:
                self._call(self.source.on)
            except BaseException as exc:
                err = self._off_quietly()
                if err is not None:
                    exc.add_note(f"laser line {self.line} could not be confirmed off: {err}")
                raise

    def off(self) -> None:
        """Stop emission and confirm it. Raises when that cannot be confirmed (the line is then unsafe)."""
        with self._lock:
            self._call(self.source.off)
            self._maybe_on = False

    def _off_quietly(self) -> BaseException | None:
        """Switch off; return the error instead of raising it (exit paths must not hide the first error)."""
        try:
            self.off()
        except Exception as err:  # reported to the caller, who attaches it to the exit cause
            return err
        return None

    def reconnect(self) -> None:
        """Find the device again (it may be at another address), switch it off, confirm, clear ``unsafe``."""
        with self._lock:
            reconnect = getattr(self.source, "reconnect", None)
            if reconnect is None:
                raise self._refuse(f"{type(self.source).__name__} cannot reconnect; close and reopen the rig")
            reconnect()
            self.source.off()
            if self.source.is_on():
                raise self._refuse("the laser still reads on after reconnecting and switching off")
            self._maybe_on = False
            self.unsafe = None

    def adopt(self, source: LaserSource) -> None:
        """Drive ``source`` from now on (the same device, reopened after a disconnect): the guard the steps hold
        keeps its cap and state and stays in the exit-path registry."""
        with self._lock:
            self.source = source
            self._closed = False  # rig.reopen retired it with the driver it had
            _unregister(self)
            _register(self)

    def retire(self) -> None:
        """Leave the exit-path registry without touching the driver (it was closed, or another guard now
        drives it): for a guard replaced after a reconnect."""
        with self._lock:
            self._closed = True
            _unregister(self)

    def shutdown(self) -> bool:
        """Best-effort off for exit paths: reconnect first if the line is unsafe. True when confirmed off."""
        with self._lock:
            try:
                if self.unsafe is not None:
                    self.reconnect()
                else:
                    self.off()
                return True
            except (DeviceError, LaserSafetyError, OSError):
                return False

    def close(self) -> None:
        """Switch off (best effort), forget the guard, close the driver. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self.shutdown()
            finally:
                _unregister(self)
                self.source.close()

    def __enter__(self) -> LaserGuard:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        """Leaving ``with guard:`` switches the laser off on every path, then closes the device."""
        err = self._off_quietly()
        try:
            self.close()
        finally:
            if err is not None:
                if exc is not None:
                    exc.add_note(f"laser line {self.line} could not be confirmed off: {err}")
                else:
                    raise err


@contextmanager
def emitting(guard: LaserGuard, mw: float) -> Iterator[LaserGuard]:
    """Emit ``mw`` on ``guard``'s line for the duration of the block; off on every way out of it.

    The cap check happens before anything is sent. When leaving through an exception (or Ctrl-C) and the
    laser cannot be confirmed off, the original exception propagates with a note saying so.
    """
    guard.set_power_mw(mw)
    try:
        guard.on()
        yield guard
    except BaseException as exc:
        err = guard._off_quietly()
        if err is not None:
            exc.add_note(f"laser line {guard.line} could not be confirmed off: {err}")
        raise
    guard.off()


# --- the registry and the process-wide exit paths -------------------------------------------------------------
def _register(guard: LaserGuard) -> None:
    global _atexit_installed
    with _REGISTRY_LOCK:
        _REGISTRY.append(guard)
        if not _atexit_installed:
            atexit.register(all_lasers_off)
            _atexit_installed = True
    install_signal_handlers()


def _unregister(guard: LaserGuard) -> None:
    with _REGISTRY_LOCK:
        if guard in _REGISTRY:
            _REGISTRY.remove(guard)


def open_guards() -> list[LaserGuard]:
    """The guards registered now (not yet closed)."""
    with _REGISTRY_LOCK:
        return list(_REGISTRY)


def all_lasers_off() -> list[str]:
    """Switch every registered laser off; return the lines that could not be confirmed off."""
    failed = []
    for guard in open_guards():
        if not guard.shutdown():
            failed.append(guard.line)
    return failed


def _on_signal(signum: int, frame: Any) -> None:
    all_lasers_off()
    previous = _PREVIOUS.get(signum, signal.SIG_DFL)
    if callable(previous):
        previous(signum, frame)  # SIGINT: Python's default handler raises KeyboardInterrupt
        return
    if previous == signal.SIG_IGN:
        return
    signal.signal(signum, signal.SIG_DFL)  # die by the signal, as the process would have without us
    os.kill(os.getpid(), signum)


def install_signal_handlers() -> bool:
    """Install the SIGTERM/SIGINT handlers once (main thread only); True when they are installed."""
    if threading.current_thread() is not threading.main_thread():
        return False
    with _REGISTRY_LOCK:
        for sig in _HANDLED_SIGNALS:
            current = signal.getsignal(sig)
            if current is _on_signal:
                continue
            _PREVIOUS[sig] = current
            signal.signal(sig, _on_signal)
    return True
