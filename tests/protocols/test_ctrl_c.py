"""Ctrl-C during `labrig run` pauses at the next safe point; the scripted operator of the simulated rig
answers "abort", so the session ends aborted with every completed capture kept and readable."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labrig.session import open_session


def signal_a_run(out: Path, sig: int) -> tuple[int, str, str]:
    """``labrig run phantom-series`` into ``out``, sent ``sig`` once it has captured for a while: (exit code,
    stdout, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "labrig", "run", "phantom-series", "--rig", "sim", "-o", str(out),
                             "--no-progress"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # signal once the journal holds a committed capture (a fixed delay let a loaded machine's run be signalled
        # before its first capture, so there was nothing to keep), then a little more so one may be in flight
        journal = out.with_name(out.name + ".wal") / "journal.jsonl"
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if journal.is_file() and '"op":"capture"' in journal.read_text(errors="replace"):
                break
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, stdout, stderr


@pytest.mark.slow
def test_sigint_pauses_then_aborts_keeping_captures(tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    code, stdout, stderr = signal_a_run(out, signal.SIGINT)
    assert code == 1, stderr
    assert "pause requested" in stderr
    with open_session(out) as s:
        assert s.status == "aborted", s.status
        assert "aborted by the operator" in (s.status_reason or "")
        assert len(s.captures()) >= 1
        assert s.verify() == []
    assert "aborted" in stdout


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_sigterm_and_sighup_say_what_was_kept_and_how_to_resume(tmp_path: Path, sig: int, code: int) -> None:
    out = tmp_path / "s.h5"
    rc, _, stderr = signal_a_run(out, sig)
    assert rc == code, stderr
    name = signal.Signals(sig).name
    assert f"interrupted ({name}); lasers are off" in stderr and f"labrig resume {out}" in stderr, stderr
    assert "Traceback" not in stderr
    with open_session(out) as s:
        assert s.status == "aborted" and name in (s.status_reason or "")
        assert s.verify() == [] and len(s.captures()) >= 1


def _term_inside(tmp_path: Path, monkeypatch, method: str, when, fail: Exception | None = None):
    """``labrig run phantom-series`` on the simulated rig in this process, SIGTERM sent inside the runner's call of
    ``Session.<method>`` for which ``when(n, args)`` holds (n counts the calls from 1), that call then raising
    ``fail`` where given (a write that fails, a full disk say) or completing: (the Interrupted raised, the
    session's path)."""
    import os

    from labrig.archive.core import Session
    from labrig.protocols import load_protocol, run_protocol
    from labrig.protocols._runner import Interrupted
    from labrig.rig import load_rig

    real = getattr(Session, method)
    calls = {"n": 0}

    def hooked(self, *args, **kwargs):  # the signal arrives inside the runner's record write
        calls["n"] += 1
        if when(calls["n"], args):
            os.kill(os.getpid(), signal.SIGTERM)
            if fail is not None:
                raise fail
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Session, method, hooked)
    out = tmp_path / "s.h5"
    with pytest.raises(Interrupted) as e:
        run_protocol(load_protocol("phantom-series"), load_rig("sim"), out, progress=False)
    monkeypatch.setattr(Session, method, real)
    return e.value, out


def _disk_full() -> OSError:
    return OSError(28, "No space left on device")


@pytest.mark.parametrize("where", ["finish_step", "begin_step", "set_calibration"])
def test_a_term_signal_between_steps_is_handled_as_one_inside_a_step(tmp_path: Path, monkeypatch, where: str) -> None:
    """SIGTERM while the runner writes a step's own record (begin, world state, stats, finish), not inside the
    step's body: the write completes, then the run stops as for a signal inside a step (the session aborted with
    the signal named, the running step failed, the captures kept, the resume command said). Before, the
    Interrupted left with no session path (the message lacked `labrig resume ...`) and the step's record could be
    cut; a loaded machine met it in about one run in five."""
    err, out = _term_inside(tmp_path, monkeypatch, where, lambda n, args: n == 3)
    assert err.why == "SIGTERM" and err.exit_code == 143 and err.session_path == str(out)
    assert f"labrig resume {out}" in err.advice()
    with open_session(out) as s:
        assert s.status == "aborted" and "SIGTERM" in (s.status_reason or "")
        assert s.verify() == []
        assert s.current_step is None  # no step left running: the one that was is failed or done
        assert len(s.captures()) == err.n_captures
        assert all(r.status in ("done", "failed", "pending") for r in s.steps)


def test_a_term_signal_as_the_run_completes_stops_the_process_with_the_session_whole(tmp_path: Path,
                                                                                     monkeypatch) -> None:
    """SIGTERM inside the last write (the session's status 'complete'): the write completes and the signal still
    stops the process (exit 143; `labrig demo` must not carry on), saying the session is complete."""
    err, out = _term_inside(tmp_path, monkeypatch, "set_status", lambda n, args: args[0] == "complete")
    assert err.complete and err.exit_code == 143 and "is complete" in err.advice()
    with open_session(out) as s:
        assert s.status == "complete" and s.verify() == [] and len(s.captures()) == err.n_captures > 0


def test_a_term_signal_then_a_failing_record_write_still_stops_as_the_signal(tmp_path: Path, monkeypatch) -> None:
    """SIGTERM arrives inside the runner's record write and that write then fails (a full disk, say): the run
    stops as for the signal (exit 143, the resume command said), with the write's error as its cause. Before,
    the pending signal was dropped and the process left with the write's error instead."""
    # the second step's finish: the signal, then the write fails
    err, out = _term_inside(tmp_path, monkeypatch, "finish_step", lambda n, args: n == 2, _disk_full())
    assert err.why == "SIGTERM" and err.exit_code == 143 and err.session_path == str(out)
    assert isinstance(err.__cause__, OSError) and err.__cause__.errno == 28
    assert "No space left on device" in err.advice() and f"labrig resume {out}" in err.advice()
    with open_session(out) as s:
        assert s.status == "aborted" and "SIGTERM" in (s.status_reason or "")
        assert s.verify() == [] and len(s.captures()) == err.n_captures > 0


def test_a_term_signal_then_a_failing_complete_write_is_not_told_complete(tmp_path: Path, monkeypatch) -> None:
    """SIGTERM inside the last write (the session's status 'complete') and that write then fails (a full disk):
    the session was not marked complete, so the run stops as an interrupt (the session aborted with the signal
    named, the resume command said, the write's error its cause), not as a complete run. Before, the Interrupted
    said 'is complete' of a session whose status was still 'running'."""
    err, out = _term_inside(tmp_path, monkeypatch, "set_status", lambda n, args: args[0] == "complete",
                            _disk_full())
    assert not err.complete and err.exit_code == 143 and err.session_path == str(out)
    assert isinstance(err.__cause__, OSError) and err.__cause__.errno == 28
    assert "is complete" not in err.advice() and f"labrig resume {out}" in err.advice()
    assert "No space left on device" in err.advice()
    with open_session(out) as s:
        assert s.status == "aborted" and "SIGTERM" in (s.status_reason or "")
        assert s.verify() == [] and s.current_step is None and len(s.captures()) == err.n_captures > 0
        assert all(r.status == "done" for r in s.steps)
