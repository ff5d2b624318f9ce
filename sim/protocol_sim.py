"""pyserial URL handler for the ``sim://`` scheme (imported by ``serial.serial_for_url``).

``import labrig.sim`` appends ``"labrig.sim"`` to ``serial.protocol_handler_packages``; pyserial then imports
this module for any ``sim://...`` URL and builds :class:`Serial`. The URL forms and their query keys are
documented in :mod:`labrig.sim._serial_host`, :mod:`labrig.sim.elliptec` and :mod:`labrig.sim.obis`.

Serial settings (baud rate, parity, flow control) are accepted and ignored, like on a pty. The open port
exposes the simulator for tests: ``ser.sim_host`` (the :class:`~labrig.sim._serial_host.SerialHost`, with
``faults`` and ``log``) and ``ser.sim_device`` (the device model).
"""

from __future__ import annotations

import numbers

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from labrig.errors import ConfigError
from labrig.sim._serial_host import PortGone, SerialHost, open_url


class Serial(SerialBase):
    """A pyserial port whose far end is a simulated device."""

    def __init__(self, *args, **kwargs) -> None:  # pyserial's signature
        self.sim_host: SerialHost | None = None
        super().__init__(*args, **kwargs)

    # -- life cycle ------------------------------------------------------------------------------------
    is_open: bool

    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        try:
            self.sim_host = open_url(str(self._port))
        except ConfigError as err:
            raise ValueError(str(err)) from None
        except PortGone as err:
            raise SerialException(f"could not open port {self._port!r}: {err}") from None
        self._reconfigure_port()
        self.is_open = True

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            if self.sim_host is not None:
                self.sim_host.close()
        super().close()

    def _reconfigure_port(self) -> None:
        baud = self._baudrate
        if not isinstance(baud, numbers.Integral) or not 0 < int(baud) < 2**32:
            raise ValueError(f"invalid baudrate: {baud!r}")

    @property
    def sim_device(self):  # the device model
        return None if self.sim_host is None else self.sim_host.model

    def _host(self) -> SerialHost:
        if not self.is_open or self.sim_host is None:
            raise PortNotOpenError()
        return self.sim_host

    # -- data ------------------------------------------------------------------------------------------
    @property
    def in_waiting(self) -> int:
        try:
            return self._host().in_waiting()
        except PortGone as err:
            raise SerialException(f"device reports readiness to read but returned no data ({err})") from None

    def read(self, size: int = 1) -> bytes:
        host = self._host()
        try:
            return host.read(size, self._timeout)
        except PortGone as err:
            raise SerialException(f"read failed: {err}") from None

    def write(self, data) -> int:  # bytes-like, as pyserial accepts
        host = self._host()
        try:
            return host.write(to_bytes(data))
        except PortGone as err:
            raise SerialException(f"write failed: {err}") from None

    def reset_input_buffer(self) -> None:
        self._host().reset_input()

    def reset_output_buffer(self) -> None:
        self._host()

    @property
    def out_waiting(self) -> int:
        self._host()
        return 0

    def cancel_read(self) -> None:
        if self.sim_host is not None:
            self.sim_host.close()

    # -- modem lines (no effect; the simulated devices use no flow control) -----------------------------
    def _update_break_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        self._host()
        return True

    @property
    def dsr(self) -> bool:
        self._host()
        return True

    @property
    def ri(self) -> bool:
        self._host()
        return False

    @property
    def cd(self) -> bool:
        self._host()
        return True
