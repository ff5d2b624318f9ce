"""Serial simulators for tests that talk to them as other programs do: ``labrig sim serve`` on a pty, and
the byte script of an OBIS driver opening and closing its laser."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

#: ``labrig sim serve ARGS`` in a child process (what the CLI runs, without the CLI's start-up).
SERVE = ("import argparse, sys; from labrig.sim import serve; p = argparse.ArgumentParser(); "
         "serve.add_arguments(p); sys.exit(serve.run(p.parse_args(sys.argv[1:])))")


@contextmanager
def served(*argv: str) -> Iterator[tuple[str, subprocess.Popen]]:
    """Serve a simulated device on a pty; yields (device path, the serving process), stops it after."""
    with subprocess.Popen([sys.executable, "-c", SERVE, *argv], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True) as proc:
        try:
            assert proc.stdout is not None and proc.stderr is not None
            path = proc.stdout.readline().strip()  # the FIRST line is the device path
            assert path.startswith("/dev/"), (path, proc.stderr.read() if proc.poll() is not None else "")
            yield path, proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


OK = b"OK\r\n"


def obis_open_script(*, idn: bytes, firmware: bytes) -> list[tuple[bytes, bytes]]:
    """What ``labrig.drivers.obis`` sends when it opens a 637 nm, 100 mW head, and the head's answers."""
    return [
        (b"SYST:COMM:HAND ON\r\n", OK),
        (b"*IDN?\r\n", idn + b"\r\nOK\r\n"),
        (b"SYST:INF:MOD?\r\n", b"OBIS 637nm LX 100mW\r\nOK\r\n"),
        (b"SYST:INF:SNUM?\r\n", b"12345\r\nOK\r\n"),
        (b"SYST:INF:FVER?\r\n", firmware + b"\r\nOK\r\n"),
        (b"SYST:INF:WAV?\r\n", b"637\r\nOK\r\n"),
        (b"SOUR:POW:LIM:HIGH?\r\n", b"0.10000\r\nOK\r\n"),
        (b"SOUR:POW:LIM:LOW?\r\n", b"0.00000\r\nOK\r\n"),
        (b"SOUR:AM:STAT OFF\r\n", OK),
        (b"SOUR:AM:INT CWP\r\n", OK),
    ]


#: What it sends when it closes: the laser off.
OBIS_CLOSE = [(b"SOUR:AM:STAT OFF\r\n", OK)]
