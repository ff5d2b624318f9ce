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
        deadline = time.monotonic() + 60
        while not (out.with_name(out.name + ".wal") / "parts").is_dir() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.5)  # let it capture something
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
