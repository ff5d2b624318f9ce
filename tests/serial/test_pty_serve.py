"""``labrig sim serve``: a program that is not labrig drives the simulated ELL14 over the pty.

The client below uses nothing but ``os``/``termios``/``select`` and the ELL14 protocol as Thorlabs documents
it (ELLx protocol manual: 9600 8N1, ``<addr><cmd><data>``, replies end CR LF).
"""

from __future__ import annotations

import os
import select
import signal
import termios
import time
import tty
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from _labrig_testing.serial_sims import served

from labrig.drivers import elliptec, obis

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="pty needs POSIX")

def read_line(fd: int, timeout: float = 5.0) -> bytes:
    buf = b""
    deadline = time.monotonic() + timeout
    while not buf.endswith(b"\r\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            break
        r, _, _ = select.select([fd], [], [], left)
        if r:
            buf += os.read(fd, 64)
    return buf


@contextmanager
def raw_port(path: str) -> Iterator[int]:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        attrs[4] = attrs[5] = termios.B9600  # 9600 baud, 8N1 as the manual fixes it
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        yield fd
    finally:
        os.close(fd)


def test_a_foreign_program_homes_moves_and_reads_the_simulated_ell14():
    with served("elliptec", "--serial", "11400517") as (path, proc):
        with raw_port(path) as fd:
            exchanges = [(b"0in", b"0IN0E1140051720231701016800023000\r\n"),
                         (b"0ho0", b"0PO00000000\r\n"),
                         (b"0ma00004600", b"0PO00004600\r\n"),  # 45 deg at 143360 pulses/turn
                         (b"0gp", b"0PO00004600\r\n"),
                         (b"0mr00004600", b"0PO00008C00\r\n"),
                         (b"0gs", b"0GS00\r\n")]
            for command, reply in exchanges:
                os.write(fd, command)
                assert read_line(fd) == reply, command
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0


def test_the_labrig_driver_works_over_the_pty_by_path():
    with served("elliptec", "--bus", "0:ELL14,1:ELL18", "--pulses", "262144") as (path, proc):
        a = elliptec.from_config("a", {"port": path, "address": 0, "timeout_s": 2.0})
        b = elliptec.from_config("b", {"port": path, "address": 1, "timeout_s": 2.0})
        try:
            assert a.bus is b.bus and a.pulses_per_deg == pytest.approx(262144 / 360)
            assert a.move_to(30) == pytest.approx(30, abs=0.01)
            assert b.move_by(-10) == pytest.approx(350, abs=0.01)
            assert a.position() == pytest.approx(30, abs=0.01)
        finally:
            a.close()
            b.close()


def test_interrupt_stops_the_server_cleanly():
    with served("obis", "--wavelength", "520", "--max-mw", "40") as (path, proc):
        las = obis.from_config("green", {"port": path, "wavelength_nm": 520, "timeout_s": 2.0})
        try:
            las.set_power_mw(4.0)
            las.on()
            assert las.is_on() and las.power_mw() == pytest.approx(4.0)
        finally:
            las.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
