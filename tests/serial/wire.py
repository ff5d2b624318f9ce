"""Ordered, byte-exact protocol tests: the script is the wire specification.

A script is a list of ``(sent, answered)`` pairs: the bytes the driver must write next (exactly, in order)
and the bytes the device answers once it has. ``sent=None`` means the device sends ``answered`` on its own
(unsolicited) right after the previous exchange; ``answered=b""`` means the device stays silent (the driver
will see a timeout: the fake never waits, an empty read returns at once).

At the end the fake checks that every exchange happened, nothing extra was written, and every answered
byte was read (nothing left unread)::

    with expected_protocol([(b"0gp", b"0PO00004600\\r\\n")]) as transport:
        ...  # drive the code under test over ``transport``
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from serial.serialutil import PortNotOpenError, SerialBase

from labrig.drivers._serial import SerialTransport

Script = Sequence[tuple[bytes | None, bytes]]


class ProtocolMismatch(AssertionError):
    """The driver wrote bytes the script does not expect (or left exchanges/bytes over)."""


class ScriptedSerial(SerialBase):
    """A pyserial port that plays a script (see the module docstring)."""

    def __init__(self, script: Script, *, strict: bool = True) -> None:
        self.strict = strict  # False: writes after the script ended are accepted and get no answer
        self.script = [(None if s is None else bytes(s), bytes(a)) for s, a in script]
        self.step = 0
        self.written = bytearray()  # bytes of the current exchange written so far
        self.rx = bytearray()
        self.transcript: list[tuple[str, bytes]] = []
        super().__init__(None)
        self.is_open = True
        self._advance_unsolicited()

    def _advance_unsolicited(self) -> None:
        while self.step < len(self.script) and self.script[self.step][0] is None:
            self.rx += self.script[self.step][1]
            self.step += 1

    def open(self) -> None:  # already open
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def _reconfigure_port(self) -> None:
        pass

    def write(self, data) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        data = bytes(data)
        self.transcript.append(("sent", data))
        self.written += data
        while self.written:
            if self.step >= len(self.script):
                if not self.strict:
                    self.written.clear()
                    break
                raise ProtocolMismatch(f"driver wrote {bytes(self.written)!r} after the script ended")
            expected, answer = self.script[self.step]
            assert expected is not None
            if not expected.startswith(bytes(self.written[: len(expected)])):
                raise ProtocolMismatch(f"exchange {self.step}: driver wrote {bytes(self.written)!r}, "
                                       f"script expects {expected!r}")
            if len(self.written) < len(expected):
                break
            del self.written[: len(expected)]
            self.rx += answer
            self.step += 1
            self._advance_unsolicited()
        return len(data)

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        out = bytes(self.rx[:size])
        del self.rx[:size]
        if out:
            self.transcript.append(("answered", out))
        return out

    @property
    def in_waiting(self) -> int:
        return len(self.rx)

    def reset_input_buffer(self) -> None:
        self.rx.clear()

    def reset_output_buffer(self) -> None:
        pass

    def assert_done(self) -> None:
        problems = []
        if self.step < len(self.script):
            problems.append(f"exchanges {self.step}..{len(self.script) - 1} never happened "
                            f"(next expected {self.script[self.step][0]!r})")
        if self.written:
            problems.append(f"partial write {bytes(self.written)!r} left over")
        if self.rx:
            problems.append(f"bytes left unread: {bytes(self.rx)!r}")
        if problems:
            raise ProtocolMismatch("; ".join(problems))


@contextmanager
def expected_protocol(script: Script, *, device: str = "dut", url: str = "script://",
                      timeout_s: float = 0.05) -> Iterator[SerialTransport]:
    """A :class:`SerialTransport` over a :class:`ScriptedSerial`; checks the script is complete on exit.

    The check runs only when the block raised nothing (an expected error is asserted inside the block
    with ``pytest.raises``).
    """
    ser = ScriptedSerial(script)
    transport = SerialTransport.from_serial(ser, url=url, device=device, timeout_s=timeout_s)
    try:
        yield transport
    finally:
        transport.close()
    ser.assert_done()
