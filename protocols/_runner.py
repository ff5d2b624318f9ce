"""Run a protocol over a rig into a session: plan, dry run, progress with ETA, pause on Ctrl-C, resume.

The session records every step as it starts and ends, so a run killed at any moment resumes at the first
unfinished step, inside it: each capture's journal record also commits the decisions the step made up to it
(:meth:`Context.once`, :meth:`Context.take`), so the resume keeps the step's captures, takes those decisions
from the record and goes on at the next capture; the resumed session equals, capture for capture and name
for name, one that was never interrupted (on the simulated rig the world's frame counter is restored at
each recorded decision, so even the noise is the same). A step whose attempt left no usable record (a
session of an older labrig, a salvaged one) runs again from its start; the archive keeps the superseded
captures of that attempt in the file, hidden from ``captures()``.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from labrig.drivers._base import observe_retries
from labrig.errors import DeviceError, LabrigError, LaserSafetyError
from labrig.protocols._context import Context, Pause, attempt_log
from labrig.protocols._operator import Operator
from labrig.protocols._spec import ProtocolSpec

if TYPE_CHECKING:
    from labrig.rig import Rig
    from labrig.session import Session


def dry_run(spec: ProtocolSpec) -> tuple[list[str], int, float]:
    """Lines describing each step, the total frame count (upper bound) and the expected duration (s)."""
    lines, frames, seconds = [], 0, 0.0
    for i, st in enumerate(spec.steps, 1):
        n, s = st.step.estimate()
        frames += n
        seconds += s
        detail = ", ".join(f"{k}={v}" for k, v in st.params.items() if k != "sample")
        lines.append(f"{i:3d}. {st.id:<34} {st.type:<22} <= {n:3d} frames  ~{s:6.1f} s  {detail}")
    return lines, frames, seconds


class Interrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C (a second one), SIGTERM or SIGHUP (a dropped remote shell). Raised after the
    lasers were switched off, the step marked failed and the session marked aborted; carries what the user is
    told: the signal, the session file and how many captures it keeps."""

    def __init__(self, why: str, signum: int, session_path: str | None = None, n_captures: int = 0, *,
                 complete: bool = False) -> None:
        super().__init__(why)
        self.why, self.signum, self.session_path, self.n_captures = why, signum, session_path, n_captures
        self.complete = complete  # the signal came as the run completed: the session is whole

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum)  # the shell's convention for death by a signal

    def advice(self) -> str:
        cause = self.__cause__
        failed = "" if cause is None else f"; the record being written then failed ({type(cause).__name__}: {cause})"
        if self.session_path is None:
            return f"interrupted ({self.why}); lasers are off{failed}"
        if self.complete:
            return (f"interrupted ({self.why}) as the run completed; lasers are off; {self.session_path} is complete "
                    f"with its {self.n_captures} capture(s){failed}")
        return (f"interrupted ({self.why}); lasers are off{failed}; {self.session_path} keeps the {self.n_captures} "
                f"capture(s) completed; continue with `labrig resume {self.session_path}`")


_TERM_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


class Progress:
    """A one-line progress bar with an ETA on stderr (a line per step when not a terminal)."""

    def __init__(self, total_frames: int, total_s: float, stream: TextIO | None = None) -> None:
        self.total = max(total_frames, 1)
        self.done = 0
        self.total_s = total_s
        self.t0 = time.monotonic()
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.last_step = ""

    def advance(self, frames: int, step: str) -> None:
        self.done = min(self.total, self.done + frames)
        elapsed = time.monotonic() - self.t0
        frac = self.done / self.total
        eta = elapsed / frac * (1 - frac) if frac > 0 else self.total_s
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        msg = f"[{bar}] {self.done}/{self.total} frames  {step:<30.30}  ETA {eta:5.0f} s"
        if self.tty:
            print("\r" + msg, end="", file=self.stream, flush=True)
        elif step != self.last_step:
            print(msg, file=self.stream, flush=True)
        self.last_step = step

    def close(self) -> None:
        elapsed = time.monotonic() - self.t0
        msg = f"{self.done} frames archived (at most {self.total} were planned) in {elapsed:.0f} s"
        print(("\r" if self.tty else "") + f"[{'#' * 30}] {msg}", file=self.stream, flush=True)


class Runner:
    """Runs the steps of a protocol that are not yet done in the session."""

    def __init__(self, spec: ProtocolSpec, rig: Rig, session: Session, operator: Operator, *,
                 progress: Progress | None = None, handle_sigint: bool = True) -> None:
        self.spec = spec
        self.rig = rig
        self.session = session
        self.operator = operator
        self.progress = progress
        self.handle_sigint = handle_sigint
        self._pause_requested = False
        self._defer = False  # inside the runner's own archive writes: a SIGTERM/SIGHUP waits for them (_deferred)
        self._pending: tuple[str, int] | None = None
        self.ctx = Context(rig, session, operator, session_kind=spec.session_kind, budget_mj=spec.budget_mj,
                           progress=progress, pause_check=self._safe_point)
        used = session.calibration("laser_energy")
        if used:
            self.ctx.stats.laser_energy_mj = float(used.get("mj", 0.0))

    # -- pause ---------------------------------------------------------------------------------------
    def _on_sigint(self, signum: int, frame: Any) -> None:
        if self._pause_requested:  # a second Ctrl-C: stop now (the laser guard switches lasers off)
            if self._defer:  # once the runner's own record is written (_deferred)
                self.rig.lasers_off()
                self._pending = ("Ctrl-C", signal.SIGINT)
                return
            raise KeyboardInterrupt
        self._pause_requested = True
        print("\npause requested: stopping at the next safe point (Ctrl-C again to stop now)",
              file=sys.stderr, flush=True)

    def request_pause(self) -> None:
        self._pause_requested = True

    def _safe_point(self) -> None:
        if not self._pause_requested:
            return
        self.rig.lasers_off()
        self._pause_requested = False
        if not self.operator.ask_resume("operator request"):
            raise Pause("aborted by the operator during a pause")

    # -- run -----------------------------------------------------------------------------------------
    def _world_state(self) -> dict[str, Any] | None:
        """The simulated world's state, with what the step finds in place where it is known: the analyzer's
        angle, the sample in view, the illumination (a dark step moves none of them, and records them with
        its frames)."""
        state: dict[str, Any] | None = self.ctx.world_state()
        if state is None:
            return None
        if not np.isnan(self.ctx.analyzer_deg):
            state["analyzer_deg"] = self.ctx.analyzer_deg
        if self.ctx.current_sample is not None:
            state["sample"] = self.ctx.current_sample
        if self.ctx.illumination_on is not None:
            state["illumination"] = bool(self.ctx.illumination_on)
        return state

    def _restore(self, state: dict[str, Any] | None) -> None:
        """Resuming: the simulated world as it was (the clock, the sample in view, the illumination, the
        analyzer moved back where it was)."""
        self.ctx.set_world_state(state)
        if not state:
            return
        if "sample" in state:
            self.ctx.ensure_sample(str(state["sample"]))
        if "illumination" in state:
            self.ctx.ensure_illumination(bool(state["illumination"]))
        if "analyzer_deg" in state:  # after the clock: the move takes its time
            self.ctx.set_analyzer(float(state["analyzer_deg"]))

    def _on_term(self, signum: int, frame: Any) -> None:
        from labrig.drivers.laser_guard import all_lasers_off

        all_lasers_off()  # first, whatever the process was doing
        if self._defer:  # the runner is writing the step's record: raise once that write is whole
            self._pending = (signal.Signals(signum).name, signum)
            return
        raise Interrupted(signal.Signals(signum).name, signum)

    @contextmanager
    def _deferred(self) -> Iterator[None]:
        """The runner's own records between a step's body (begin, state, stats, finish): a SIGTERM or SIGHUP
        there switches the lasers off at once and is raised when the block ends, so the step's record is whole
        and the interrupt is handled as one inside the step (the session aborted, the resume command said).
        The step's body is not deferred: its captures commit atomically and a signal stops it at once. A write
        that fails after the signal came raises the Interrupted (the error its cause), so the signal's exit code
        and the resume advice are not lost to the error."""
        self._defer = True
        try:
            yield
        except Exception as err:  # the write failed after a signal came: the signal still stops the run
            self._defer = False
            if self._pending is None:
                raise
            why, signum = self._pending
            self._pending = None
            raise Interrupted(why, signum) from err
        finally:
            self._defer = False
        if self._pending is not None:
            why, signum = self._pending
            self._pending = None
            raise Interrupted(why, signum)

    def _interrupted(self, step_id: str | None, err: KeyboardInterrupt) -> Interrupted:
        """A Ctrl-C, SIGTERM or SIGHUP: lasers off, the running step failed, the session aborted; the
        Interrupted to raise, with the session and what it keeps."""
        why = err.why if isinstance(err, Interrupted) else "Ctrl-C"
        self.rig.lasers_off()
        if step_id is not None and self.session.step(step_id).status == "running":
            self.session.finish_step(step_id, status="failed", reason=f"interrupted ({why})")
        self._abort(f"interrupted ({why})")
        path = None if self.session.path is None else str(self.session.path)
        return Interrupted(why, err.signum if isinstance(err, Interrupted) else signal.SIGINT, path,
                           len(self.session.captures()))

    def run(self) -> str:
        """Run to completion; returns the session status ("complete" or "aborted")."""
        old: dict[int, Any] = {}
        if self.handle_sigint:
            try:
                old[signal.SIGINT] = signal.signal(signal.SIGINT, self._on_sigint)
                for sig in _TERM_SIGNALS:
                    old[sig] = signal.signal(sig, self._on_term)
            except ValueError:  # not the main thread
                pass
        try:
            with observe_retries(self.ctx.driver_retry):
                return self._run()
        finally:
            self.rig.lasers_off()
            for sig, handler in old.items():
                signal.signal(sig, handler)
            if self.progress is not None:
                self.progress.close()

    def _run(self) -> str:
        records = {r.id: r for r in self.session.steps}
        first = True
        for st in self.spec.steps:
            rec = records.get(st.id)
            if rec is not None and rec.status in ("done", "skipped"):
                continue
            replay = None
            try:
                with self._deferred():
                    if first:
                        # Resuming. Inside a step whose attempt committed its decisions with its captures: that
                        # attempt continues, its captures stay, and the step runs again from its start taking
                        # every decision the attempt committed from the record (Context.once), so that it goes
                        # on at the next capture. Otherwise begin_step supersedes the unfinished attempt's
                        # captures and the step is taken again. Either way the simulated world continues from
                        # where that step (or the last finished one) started, and from each recorded decision's
                        # state, so frames replay exactly.
                        first = False
                        replay = attempt_log(self.session, st.id)
                        self._restore(self.session.calibration(f"sim_state/{st.id}")
                                      or self.session.calibration("sim_state/_last"))
                    self.ctx.step_id = st.id
                    if replay is not None:
                        self.session.begin_step(st.id, continue_attempt=True)
                    else:
                        self.session.begin_step(st.id)
                        state = self._world_state()
                        if state is not None:
                            self.session.set_calibration(f"sim_state/{st.id}", state)
                    self.ctx.begin_attempt(st.id, self.session.step(st.id).attempts, replay)
                st.step.run(self.ctx)
            except Pause as err:
                self.session.finish_step(st.id, status="failed", reason=str(err))
                self._abort(str(err))
                return "aborted"
            except LaserSafetyError as err:
                # A step that cannot run safely says so; the archive records the gap, the run goes on.
                self.rig.lasers_off()
                self.session.finish_step(st.id, status="skipped", reason=f"laser safety: {err}")
                self._save_stats()
                continue
            except KeyboardInterrupt as err:
                raise self._interrupted(st.id, err) from err.__cause__
            except (DeviceError, LabrigError) as err:
                self.session.finish_step(st.id, status="failed", reason=f"{type(err).__name__}: {err}")
                self._abort(f"{type(err).__name__}: {err}")
                raise
            try:
                with self._deferred():
                    state = self._world_state()
                    if state is not None:  # before finish_step: a kill in between reruns this step from its state
                        self.session.set_calibration("sim_state/_last", state)
                    self._save_stats()
                    self.session.finish_step(st.id, status="done")
            except KeyboardInterrupt as err:  # a signal that waited for the step's record (the step is done)
                raise self._interrupted(st.id, err) from err.__cause__
        try:
            with self._deferred():
                self.session.set_status("complete")
        except Interrupted as err:  # the signal came as the run completed: the session is whole, the process stops
            if self.session.status != "complete":  # the write failed after the signal: stopped as any interrupt
                raise self._interrupted(None, err) from err.__cause__
            path = None if self.session.path is None else str(self.session.path)
            raise Interrupted(err.why, err.signum, path, len(self.session.captures()), complete=True) from err.__cause__
        return "complete"

    def _save_stats(self) -> None:
        s = self.ctx.stats
        self.session.set_calibration("laser_energy", {"mj": s.laser_energy_mj})
        d = asdict(s)
        faults = d.pop("faults")
        self.session.set_calibration("run_stats", {k: v for k, v in d.items()} | {"n_faults": len(faults)})
        if faults:
            self.session.set_calibration("fault_log", {f"{i:04d}": f"{f['step']} {f['device']} {f['error']} "
                                                       f"{f['action']}: {f['message']}"
                                                       for i, f in enumerate(faults)})

    def _abort(self, reason: str) -> None:
        self.rig.lasers_off()
        self._save_stats()
        self.session.set_status("aborted", reason=reason)
