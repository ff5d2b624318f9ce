"""What every step works with: the rig, the session, the operator, and the shared capture mechanics.

One capture mechanism serves every step: set the analyzer and laser, take frames, append them to the
session with their per-frame metadata. Device faults are handled here once: transient ones are retried
within limits and recorded, a device that went away is reopened, re-identified and checked, anything else
propagates (and the runner marks the session aborted, lasers off, captures kept).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, cast

import numpy as np

from labrig.drivers import Camera, Frame, LaserGuard, Rotator
from labrig.errors import DeviceDisconnected, DeviceError, LabrigError, LaserSafetyError
from labrig.protocols._operator import Operator

if TYPE_CHECKING:
    from collections.abc import Mapping

    from labrig.rig import LaserLine, Rig
    from labrig.session import Session

T = TypeVar("T")


@dataclass
class Stats:
    frames_archived: int = 0
    frames_metering: int = 0  # test frames taken to choose an exposure, not archived
    darks_reused: int = 0
    darks_taken: int = 0
    bracket_frames: int = 0
    bracket_frames_max: int = 0  # what a fixed bracket of max_frames would have taken
    retries: int = 0
    driver_retries: int = 0  # retries a driver made inside one call (note_retry), also in the fault log
    reconnects: int = 0
    laser_energy_mj: float = 0.0
    faults: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class Shot:
    """What :meth:`Context.take` archives: the capture's kind, frames, per-frame extras and attributes."""

    kind: str
    frames: list[Frame]
    extra: dict[str, list[Any]]
    attrs: dict[str, Any]


RESUME_LOG = "resume"  # calibration resume/<step id>: the decisions of the step's current attempt


class Pause(Exception):
    """Raised at a safe point when the operator asked to pause and then chose to abort."""


class ProgressSink(Protocol):
    def advance(self, frames: int, step: str) -> None: ...


class Context:
    """Shared state of one protocol run: what a step may use (the public methods and attributes below).

    Devices are reached through the rig by name on every call (a reconnect replaces them): the camera
    (:class:`~labrig.drivers.Camera`), the analyzer (:class:`~labrig.drivers.Rotator`) and the laser lines
    (:class:`~labrig.drivers.LaserGuard`, never the raw laser).
    """

    max_retries = 3
    retry_pause_s = 0.02  # wall seconds before retry k is k times this

    def __init__(self, rig: Rig, session: Session, operator: Operator, *, session_kind: str = "phantom",
                 budget_mj: float | None = None, progress: ProgressSink | None = None,
                 pause_check: Callable[[], None] | None = None) -> None:
        self.rig = rig
        self.session = session
        self.operator = operator
        self.session_kind = session_kind
        self.budget_mj = budget_mj
        self.progress = progress
        self.pause_check = pause_check or (lambda: None)
        self.stats = Stats()
        self.current_sample: str | None = None
        self.illumination_on: bool | None = None
        self.step_id = ""
        self._analyzer_deg: float | None = None
        # Decisions of the running step attempt, in order (see :meth:`once`), and those being replayed.
        self._attempt = 0
        self._log: list[dict[str, Any]] = []
        self._replay: list[dict[str, Any]] = []
        self._pos = 0
        self._path: list[str] = []

    # -- the rig, as the driver interfaces -------------------------------------------------------------
    @property
    def camera(self) -> Camera:
        return cast(Camera, self.rig.devices[self.rig.config.camera])

    @property
    def analyzer(self) -> Rotator:
        return cast(Rotator, self.rig.devices[self.rig.config.rotator])

    @property
    def laser_lines(self) -> Mapping[str, LaserLine]:
        """The rig file's laser lines (wavelength, channels, device, caps) by name."""
        return self.rig.config.lines

    @property
    def analyzer_extinction(self) -> float:
        """The analyzer's rated extinction ratio from the rig file (0 when not given)."""
        return float(self.rig.config.devices[self.rig.config.rotator].options.get("extinction_ratio", 0.0))

    @property
    def analyzer_deg(self) -> float:
        """The analyzer's mechanical angle as last reached (degrees); NaN when unknown (not moved since the
        run started or since the rotator was reconnected and homed)."""
        return float("nan") if self._analyzer_deg is None else self._analyzer_deg

    # -- decisions: what a resume inside a step restores -----------------------------------------------
    def begin_attempt(self, step_id: str, attempt: int, replay: list[dict[str, Any]] | None = None) -> None:
        """Start recording the decisions of an attempt of a step; ``replay``: those an interrupted run of the
        same attempt committed (:func:`attempt_log`), to be taken again from the record, not from the rig."""
        self.step_id = step_id
        self._attempt = int(attempt)
        self._log = []
        self._replay = list(replay or [])
        self._pos = 0
        self._path = []

    @property
    def replaying(self) -> bool:
        """True while decisions recorded before an interruption are being taken from the record."""
        return self._pos < len(self._replay)

    def once(self, key: str, decide: Callable[[], T]) -> T:
        """A decision of the running step (an exposure metered, a dark reused or taken, a bracket): made by
        ``decide()``, recorded with its value and the simulated world's state after it, and committed with
        the step's next capture. A resume inside the step takes a decision the interrupted run committed
        from the record instead (nothing moves, the world continues from its recorded state), and steps
        into a decision it was inside when it stopped. ``key`` names the decision within its parent; the
        value must survive JSON (numbers, strings, lists, None)."""
        path = " / ".join([*self._path, key])
        done = self._recorded(path)
        if done is not None:
            return cast(T, done["v"])
        mark = len(self._log)
        self._path.append(key)
        try:
            value = decide()
        finally:
            self._path.pop()
        self._log.append({"k": path, "v": value, "w": self.world_state(), "a": self._analyzer_deg,
                          "caps": self._fold(mark)})
        return value

    def _fold(self, mark: int) -> list[str]:
        """A decision is complete: its inner entries (from ``mark`` on) are no longer needed, since a resume
        skips a completed decision whole; returns the captures they made, which its entry names instead.
        So the log holds one entry per completed decision of each open level, and stays small."""
        caps = [c for e in self._log[mark:] for c in e.get("caps", ())]
        del self._log[mark:]
        return caps

    def take(self, key: str, shoot: Callable[[], Shot]) -> str:
        """A capture as a decision (:meth:`once`): ``shoot()`` takes the frames (and may make decisions of
        its own), the capture is archived with the attempt's decisions so far in its own journal record,
        and its name is returned. A resume returns the name of the capture the interrupted run committed."""
        path = " / ".join([*self._path, key])
        done = self._recorded(path)
        if done is not None:
            return str(done["v"])
        mark = len(self._log)
        self._path.append(key)
        try:
            shot = shoot()
        finally:
            self._path.pop()
        # The entry goes into the capture's own record: its name is the one the archive gives next.
        seq = 1 + max((c.seq for c in self.session.captures(superseded=True)), default=0)
        name = f"{seq:04d}_{shot.kind}"
        self._log.append({"k": path, "v": name, "w": self.world_state(), "a": self._analyzer_deg,
                          "caps": [*self._fold(mark), name]})
        got = self.archive(shot.kind, shot.frames, sample=self.current_sample, extra=shot.extra, attrs=shot.attrs)
        if got != name:
            raise RuntimeError(f"the archive named the capture {got}, not {name}")  # a bug, not an input
        return got

    def _recorded(self, path: str) -> dict[str, Any] | None:
        """The recorded entry of the decision ``path`` when the interrupted run completed it (its inner
        entries are skipped); None when it must be made now (replay over, or it was interrupted inside it:
        its inner decisions are then replayed as they come)."""
        if not self.replaying:
            return None
        inner = path + " / "
        i = self._pos
        while i < len(self._replay) and self._replay[i]["k"].startswith(inner):
            i += 1
        if i < len(self._replay) and self._replay[i]["k"] == path:
            last = self._replay[i]
            self._log.append(last)  # its inner entries, if any, fold into it
            self._pos = i + 1
            self.set_world_state(last.get("w"))
            if not self.replaying and last.get("a") is not None:
                # The last recorded decision: the analyzer goes back where the interrupted run had it (after
                # the clock is set: the move takes its time, a clock set back would find the mount busy).
                self.set_analyzer(float(last["a"]))
            return last
        if i == len(self._replay) and i > self._pos:
            return None  # stopped inside this decision: its own decisions replay as they come
        # The run goes another way than the record (on a real rig, other frames can lead to other
        # decisions): from here on every decision is made anew. The recorded captures stay.
        self._replay = self._replay[:self._pos]
        return None

    def world_state(self) -> dict[str, float] | None:
        """The simulated world's frame counter and clock (None on a real rig)."""
        world = getattr(self.rig, "world", None)
        if world is None:
            return None
        return {"frames_rendered": int(world.frames_rendered), "clock_s": float(world.clock.now())}

    def set_world_state(self, state: Mapping[str, Any] | None) -> None:
        """Put the simulated world back to a recorded state: its next frame is the one that followed (frame i
        is seeded from the world's seed and i), and an instant clock goes forward to the recorded time. Never
        back: a device busy until some time (a mount moving) would then stay busy; the frames do not depend
        on the clock, only timestamps and ages do. Nothing on a real rig."""
        world = getattr(self.rig, "world", None)
        if world is None or not state:
            return
        world.frames_rendered = int(state["frames_rendered"])
        if getattr(world.clock, "instant", False) and float(state["clock_s"]) > float(world.clock.now()):
            world.clock.set(float(state["clock_s"]))

    def _resume_record(self) -> tuple[str, dict[str, Any]] | None:
        if not self._attempt:
            return None
        return (f"{RESUME_LOG}/{self.step_id}", {"attempt": self._attempt, "log": json.dumps(self._log)})

    # -- time ---------------------------------------------------------------------------------------
    def now(self) -> float:
        world = getattr(self.rig, "world", None)
        if world is not None:
            return float(world.clock.now())
        return time.time()

    # -- faults ---------------------------------------------------------------------------------------
    def call(self, device: str, fn: Callable[..., T], *args: Any, **kw: Any) -> T:
        """Call a device operation; retry transient faults, reopen a device that went away.

        A retryable :class:`~labrig.errors.DeviceError` (busy, timeout, unreadable reply, dropped frame) is
        retried up to :attr:`max_retries` times, after a short wall-clock pause that grows with each
        attempt. A :class:`~labrig.errors.DeviceDisconnected` reopens the device (:meth:`_reopen`:
        re-identified, its state checked) and repeats the call on it. Every fault goes into the run's
        fault log with what was done about it; one that cannot be recovered is logged and raised.
        """
        attempt = 0
        while True:
            try:
                return fn(*args, **kw)
            except DeviceDisconnected as err:
                attempt += 1
                if attempt > self.max_retries:
                    self._record(device, err, "gave up", f"still disconnected after {self.max_retries} "
                                 f"reconnects{self._secure_lasers(device)}")
                    raise
                try:
                    fn, note = self._reopen(device, fn)
                except (DeviceError, LabrigError, OSError) as again:
                    self._record(device, err, "reconnect failed", f"{type(again).__name__}: {again}")
                    raise again from err
                self._record(device, err, "reconnect", note)
            except DeviceError as err:
                attempt += 1
                if not err.retryable:
                    self._record(device, err, "unrecoverable")
                    raise
                if attempt > self.max_retries:
                    self._record(device, err, "gave up", f"still failing after {self.max_retries} retries")
                    raise
                self._record(device, err, "retry")
                self.stats.retries += 1
                time.sleep(self.retry_pause_s * attempt)

    def driver_retry(self, device: str, what: str, err: BaseException) -> None:
        """A retry a driver made on its own inside one call (see labrig.drivers._base.note_retry): logged
        like the retries made here, with the action "driver retry" and what was asked again."""
        self._record(device, err, "driver retry", what)
        self.stats.driver_retries += 1

    def _record(self, device: str, err: BaseException, action: str, detail: str = "") -> None:
        message = str(err) + (f" [{detail}]" if detail else "")
        self.stats.faults.append({"step": self.step_id, "device": device, "error": type(err).__name__,
                                  "message": message, "action": action, "t": self.now()})

    def _secure_lasers(self, device: str) -> str:
        """After giving up on a laser controller whose link died (it may have been emitting): open it once
        more only to switch its lines off and read them back off. Returns a note for the fault log."""
        if not any(ll.device == device for ll in self.rig.config.lines.values()):
            return ""
        try:
            self._reopen(device, lambda: None, restore=False)
        except (DeviceError, LabrigError, OSError) as err:
            return (f"; its laser could not be confirmed off ({type(err).__name__}: {err}): switch it off at "
                    "the controller")
        return "; reopened once more to switch its laser off: confirmed off"

    def _reopen(self, device: str, fn: Callable[..., T], *, restore: bool = True) -> tuple[Callable[..., T], str]:
        """Reopen a device that went away, re-identify it and check its state; return ``fn`` rebound to it.

        The device is opened again at its configured port; if nothing answers there, an Elliptec rotator is
        looked for by serial number on the rig table's ``candidate_ports`` (default: the serial ports
        pyserial lists) with :func:`labrig.drivers.elliptec.find_port`, as when a USB adapter comes back
        under another name. The device must report the same model and serial number. State checks: a
        rotator is homed (its position is not trusted after a reconnect); a laser line is switched off and
        read back off, and the power set before the fault is set again through the line's guard (the guard
        the steps hold adopts the reopened driver, so the cap still applies). Returns the call to repeat
        and a note for the fault log (``restore=False``: the laser's power is not set again).
        """
        rig = self.rig
        old = rig.devices[device]
        before = old.identity()
        guards = {ln: rig.lasers[ln] for ln, ll in rig.config.lines.items()
                  if ll.device == device and ln in rig.lasers}
        setpoints = {ln: g.setpoint_mw for ln, g in guards.items()}
        dev, where = self._open_again(device, before)
        after = dev.identity()
        if (after.model, after.serial) != (before.model, before.serial):
            try:
                dev.close()
            finally:
                raise DeviceError(f"the device that came back is {after.model} s/n {after.serial}, not "
                                  f"{before.model} s/n {before.serial}; reconnect the right one and resume",
                                  device=device, port=after.port)
        self.stats.reconnects += 1
        notes = [f"re-identified {after.model} s/n {after.serial} {where}"]
        if device == rig.config.rotator:
            # Position is not trusted after a reconnect: home, then the next move re-establishes it.
            notes.append(f"homed to {float(dev.home()):.3f} deg")
            self._analyzer_deg = None
        for ln, guard in guards.items():
            rig.lasers[ln].retire()  # rig.reopen made a new guard; the one the steps hold drives the new driver
            rig.lasers[ln] = guard
            guard.adopt(dev)
            guard.off()
            if guard.is_on():
                raise LaserSafetyError(f"laser line {ln} still reads on after reconnecting and switching off; "
                                       "switch it off at the controller", line=ln)
            guard.unsafe = None  # off confirmed on the re-identified device (as LaserGuard.reconnect does)
            again = restore and setpoints[ln] is not None
            if again:
                guard.set_power_mw(setpoints[ln])
            notes.append(f"line {ln} confirmed off" + (f", {setpoints[ln]:g} mW set again" if again else ""))
        owner = getattr(fn, "__self__", None)
        name = getattr(fn, "__name__", None)
        if owner is old and name and hasattr(dev, name):
            fn = getattr(dev, name)
        return fn, "; ".join(notes)

    def _open_again(self, device: str, before: Any) -> tuple[Any, str]:
        """Open ``device`` again: at its configured port, else (Elliptec) wherever its serial number answers."""
        rig = self.rig
        dc = rig.config.devices[device]
        try:
            return rig.reopen(device), f"at {dc.port}"
        except (DeviceError, LabrigError, OSError) as err:
            first = err
        if dc.driver != "elliptec":
            raise first
        from labrig.drivers.elliptec import find_port
        from labrig.rig import DeviceConfig, open_device

        candidates = dc.options.get("candidate_ports")
        if candidates is None:
            from serial.tools import list_ports

            candidates = [p.device for p in list_ports.comports()]
        candidates = [str(c) for c in candidates if str(c) != dc.port]
        try:
            url, address = find_port(str(before.serial), candidates)
        except DeviceError as err:
            raise DeviceError(f"it does not answer at {dc.port} ({first}) and {err.reason}; reconnect it and "
                              "resume", device=device, port=dc.port) from first
        moved = DeviceConfig(dc.name, dc.kind, dc.driver, {**dc.options, "port": url, "address": int(address, 16)})
        dev = open_device(moved, rig.config)
        rig.devices[device] = dev
        return dev, f"at {url} (it no longer answers at {dc.port})"

    # -- sample, illumination, analyzer -------------------------------------------------------------
    def ensure_sample(self, sample: str | None, prompt: str = "") -> None:
        if sample is None or sample == self.current_sample:
            return
        self.rig.lasers_off()
        self.operator.change_sample(sample, prompt)
        self.current_sample = sample

    def ensure_illumination(self, on: bool) -> None:
        if self.illumination_on is not on:
            self.operator.illumination(on)
            self.illumination_on = on

    def analyzer_angle(self, which: str | float) -> float:
        """Mechanical rotator angle for "parallel", "crossed" or a number of degrees from parallel."""
        cal = self.session.calibration("polarizer")
        parallel = float(cal["parallel_deg"]) if cal else float(self.rig.config.devices[
            self.rig.config.rotator].options.get("parallel_deg", 0.0))
        if which == "parallel":
            return parallel
        if which == "crossed":
            return float(cal["crossed_deg"]) if cal else parallel + 90.0
        return parallel + float(which)

    def set_analyzer(self, mech_deg: float) -> float:
        if self._analyzer_deg is None or abs(self._analyzer_deg - mech_deg) > 1e-6:
            self._analyzer_deg = float(self.call(self.rig.config.rotator, self.analyzer.move_to, mech_deg))
        return self._analyzer_deg

    # -- frames ---------------------------------------------------------------------------------------
    def grab(self, exposure_s: float, gain: float, n: int = 1) -> list[Frame]:
        cam_name = self.rig.config.camera
        cam = self.camera
        self.call(cam_name, cam.set_exposure, exposure_s)
        self.call(cam_name, cam.set_gain, gain)
        return [self.call(cam_name, self.camera.capture) for _ in range(n)]

    def archive(self, kind: str, frames: list[Frame], *, sample: str | None, extra: dict[str, list[Any]],
                attrs: dict[str, Any]) -> str:
        """Append frames as one capture with per-frame metadata; returns the capture name."""
        per_frame: dict[str, list[Any]] = {
            "exposure_s": [f.exposure_s for f in frames], "gain": [f.gain for f in frames],
            "black_level": [f.black_level for f in frames], "white_level": [f.white_level for f in frames],
            "timestamp": [f.timestamp for f in frames],
        }
        for key, vals in extra.items():
            if len(vals) != len(frames):
                raise ValueError(f"per-frame {key} has {len(vals)} values for {len(frames)} frames")
            per_frame[key] = list(vals)
        f0 = frames[0]
        attrs = {"bayer": f0.bayer or "", "bit_depth": f0.bit_depth, "pixel_mm": self.rig.config.pixel_mm,
                 "camera": self.rig.config.camera, **attrs}
        name = self.session.add_capture(kind, np.stack([f.data for f in frames]), per_frame,
                                        sample=sample, step=self.step_id, attrs=attrs,
                                        calibration=self._resume_record())
        self.stats.frames_archived += len(frames)
        if self.progress is not None:
            self.progress.advance(len(frames), self.step_id)
        self.pause_check()
        return name

    def polarization_meta(self, n: int, mech_deg: float) -> dict[str, list[Any]]:
        return {"polarizer_deg": [mech_deg] * n, "laser_on": [False] * n, "laser_line": [""] * n,
                "laser_mw": [0.0] * n}

    # -- laser --------------------------------------------------------------------------------------
    def laser_frames(self, line: str, power_mw: float, exposure_s: float, gain: float, n: int = 1) -> list[Frame]:
        """Frames with one laser line emitting; the laser is on only while they are taken."""
        guard: LaserGuard | None = self.rig.lasers.get(line)
        if guard is None:
            raise LaserSafetyError(f"the rig has no laser line {line!r}; its lines are {sorted(self.rig.lasers)}",
                                   line=line)
        planned = power_mw * exposure_s * n  # mW * s = mJ
        if self.budget_mj is not None and self.stats.laser_energy_mj + planned > self.budget_mj + 1e-12:
            raise LaserSafetyError(
                f"the session's laser energy budget of {self.budget_mj:g} mJ would be exceeded "
                f"({self.stats.laser_energy_mj:.3g} mJ used, {planned:.3g} mJ planned); raise budget_mj in the "
                "protocol's [subject] table only if the safety assessment allows it", line=line,
                requested=planned, cap=self.budget_mj)
        dev_name = self.rig.config.lines[line].device
        self.call(dev_name, guard.set_power_mw, power_mw)
        # Write-ahead: the energy is charged and committed before the laser fires, so that the recorded total
        # is never below what was delivered, whatever moment the run is killed at (a resume restores it).
        self.stats.laser_energy_mj += planned
        self.session.set_calibration("laser_energy", {"mj": self.stats.laser_energy_mj})
        try:
            self.call(dev_name, guard.on)
            frames = self.grab(exposure_s, gain, n)
        except BaseException as err:
            # Off on the way out, without hiding the error that got us here behind a second one.
            try:
                guard.off()
            except Exception as off_err:
                self._record(dev_name, off_err, "off failed after error", detail=f"{type(err).__name__}: {err}")
            raise
        guard.off()
        return frames


def attempt_log(session: Session, step_id: str) -> list[dict[str, Any]] | None:
    """The decisions the unfinished attempt of ``step_id`` committed (see :meth:`Context.once`), when a
    resume can continue inside it: the step was interrupted or failed, and every capture of that attempt
    is one the record names, in order. None otherwise (the step then runs again from its start)."""
    rec = session.step(step_id)
    if rec.status not in ("running", "failed") or rec.attempts < 1:
        return None
    cal = session.calibration(f"{RESUME_LOG}/{step_id}")
    if not cal or int(cal.get("attempt", -1)) != rec.attempts:
        return None
    try:
        log = json.loads(str(cal["log"]))
    except (KeyError, ValueError):
        return None
    if not isinstance(log, list) or not all(isinstance(e, dict) and isinstance(e.get("k"), str) for e in log):
        return None
    caps = [c.name for c in session.captures(step=step_id) if c.attempt == rec.attempts]
    if [c for e in log for c in e.get("caps", ())] != caps:
        return None
    return log
