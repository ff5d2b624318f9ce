"""USBTMC (USB Test & Measurement Class) transport over pyusb, for any pyusb backend.

The transport speaks the bulk-endpoint framing of the USBTMC specification (USB-IF, *USBTMC* rev. 1.0,
§3.2) and the class control requests (§4.2.1) itself, on top of :mod:`usb.core`. It takes any pyusb
backend: ``None`` lets pyusb pick libusb for a real bench; :mod:`labrig.sim.usb_backend` provides a fake
backend hosting simulated instruments, so the code under test is the code that runs on the bench.
It stays one module (~630 lines, about the ~600 aimed at): the framing functions and the transport are one
wire protocol, read against the table below, and the framing is already a pure layer at the top, tested on its own
(tests/usb/test_usbtmc_framing.py).

Wire format (docs/devices.md §2.2; python-usbtmc ``pack_*``; pyvisa-py ``BulkOutMessage``): every bulk transfer
starts with a 12-byte header and is zero-padded to a multiple of 4 bytes.

======  =================================  =====================================  ==================
offset  DEV_DEP_MSG_OUT (MsgID 1)          REQUEST_DEV_DEP_MSG_IN (MsgID 2)       DEV_DEP_MSG_IN (2)
======  =================================  =====================================  ==================
0       MsgID                              MsgID                                  MsgID
1       bTag (1..255)                      bTag                                   bTag (echoed)
2       ~bTag & 0xFF                       ~bTag & 0xFF                           ~bTag & 0xFF
3       0                                  0                                      0
4..7    TransferSize, uint32 LE            most bytes the host accepts            data bytes
8       bit 0 = EOM                        bit 1 = TermChar enabled               bit 0 = EOM
9..11   0                                  TermChar, 0, 0                         0
======  =================================  =====================================  ==================

Error mapping: a pyusb timeout (``USBTimeoutError``, errno 110) on bulk-IN becomes
:class:`~labrig.errors.DeviceTimeout` after the abort sequence has run; on bulk-OUT (the device NAKs the
command) :class:`~labrig.errors.DeviceBusy`, after aborting the bulk-OUT transfer; a vanished device (errno 19, ENODEV) becomes
:class:`~labrig.errors.DeviceDisconnected`; a reply that does not parse becomes
:class:`~labrig.errors.ReplyError`; no device matching VID/PID/serial is
:class:`~labrig.errors.DeviceNotFound`.
"""

from __future__ import annotations

import errno as _errno
import struct
import threading
from dataclasses import dataclass
from typing import Any

from labrig.errors import (
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    DeviceTimeout,
    ReplyError,
)

# --- protocol constants (USBTMC rev 1.0 Table 2, Table 15; USB488 rev 1.0 Table 9) -----------------------
DEV_DEP_MSG_OUT = 1
REQUEST_DEV_DEP_MSG_IN = 2
DEV_DEP_MSG_IN = 2
VENDOR_SPECIFIC_OUT = 126
REQUEST_VENDOR_SPECIFIC_IN = 127
HEADER_SIZE = 12

USBTMC_CLASS = 0xFE
USBTMC_SUBCLASS = 0x03
USB488_PROTOCOL = 0x01

# class requests (bRequest)
INITIATE_ABORT_BULK_OUT = 1
CHECK_ABORT_BULK_OUT_STATUS = 2
INITIATE_ABORT_BULK_IN = 3
CHECK_ABORT_BULK_IN_STATUS = 4
INITIATE_CLEAR = 5
CHECK_CLEAR_STATUS = 6
GET_CAPABILITIES = 7
INDICATOR_PULSE = 64
READ_STATUS_BYTE = 128

# status byte values of class-request replies
STATUS_SUCCESS = 0x01
STATUS_PENDING = 0x02
STATUS_FAILED = 0x80
STATUS_TRANSFER_NOT_IN_PROGRESS = 0x81

# bmRequestType values: IN | class | interface, IN | class | endpoint
REQTYPE_CLASS_INTERFACE_IN = 0xA1
REQTYPE_CLASS_ENDPOINT_IN = 0xA2

ETIMEDOUT = 110
ENODEV = _errno.ENODEV  # 19 on Linux; libusb's LIBUSB_ERROR_NO_DEVICE maps onto it in pyusb

_MAX_MESSAGE = 16 * 1024 * 1024  # refuse replies that would grow beyond this (a garbled TransferSize)


# --- pure framing functions ------------------------------------------------------------------------------
def next_btag(btag: int) -> int:
    """The bTag after ``btag``: 1, 2, ..., 255, 1, ... (never 0; USBTMC §3.2 Table 1, python-usbtmc)."""
    if not 0 <= btag <= 255:
        raise ConfigError(f"bTag {btag} is outside 0..255; pass the last bTag used (0 before the first)")
    return (btag % 255) + 1


def _pad4(n: int) -> int:
    """Number of zero bytes that bring ``n`` up to a multiple of 4 (USBTMC §3.2: transfers are 4-aligned)."""
    return (-n) % 4


def _check_btag(btag: int) -> None:
    if not 1 <= btag <= 255:
        raise ConfigError(f"bTag {btag} is outside 1..255; bTag 0 is reserved by USBTMC")


def pack_dev_dep_msg_out(btag: int, message: bytes, *, eom: bool = True) -> bytes:
    """One DEV_DEP_MSG_OUT bulk-OUT transfer: 12-byte header, ``message``, zero padding to 4 bytes.

    Parameters
    ----------
    btag : transfer tag, 1..255.
    message : the device-dependent bytes (e.g. ``b"*IDN?\\n"``), at most 2**32 - 1 of them.
    eom : set the End-Of-Message bit (bit 0 of byte 8): this transfer ends the message.

    Returns
    -------
    bytes of length ``12 + len(message) + pad``, a multiple of 4.
    """
    _check_btag(btag)
    message = bytes(message)
    header = struct.pack("<BBBBIBBBB", DEV_DEP_MSG_OUT, btag, ~btag & 0xFF, 0, len(message),
                         1 if eom else 0, 0, 0, 0)
    return header + message + b"\x00" * _pad4(len(message))


def pack_request_dev_dep_msg_in(btag: int, max_size: int, *, term_char: int | None = None) -> bytes:
    """One REQUEST_DEV_DEP_MSG_IN bulk-OUT transfer (12 bytes): ask the device for up to ``max_size`` bytes.

    ``term_char`` (0..255), when given, sets bit 1 of bmTransferAttributes and byte 9 to the character; the
    device must then support TermChar (GET_CAPABILITIES byte 5 bit 0).
    """
    _check_btag(btag)
    if not 1 <= max_size <= 0xFFFFFFFF:
        raise ConfigError(f"max_size {max_size} must be 1..2**32-1 bytes")
    attrs, tc = 0, 0
    if term_char is not None:
        if not 0 <= term_char <= 255:
            raise ConfigError(f"term_char {term_char} must be one byte (0..255)")
        attrs, tc = 0x02, term_char
    return struct.pack("<BBBBIBBBB", REQUEST_DEV_DEP_MSG_IN, btag, ~btag & 0xFF, 0, max_size, attrs, tc, 0, 0)


@dataclass(frozen=True)
class BulkInHeader:
    """The parsed 12-byte header of a DEV_DEP_MSG_IN transfer."""

    msg_id: int
    btag: int
    transfer_size: int
    eom: bool


def parse_bulk_in_header(raw: bytes | bytearray, *, expected_btag: int | None = None,
                         max_size: int | None = None,
                         device: str | None = None, port: str | None = None) -> BulkInHeader:
    """Parse and check the header of a DEV_DEP_MSG_IN transfer.

    Checks: at least 12 bytes, MsgID 2, bTagInverse = ~bTag, reserved byte 3 zero, bTag equal to
    ``expected_btag`` (the request's), TransferSize not above ``max_size`` (the size requested).
    Every failure is a :class:`~labrig.errors.ReplyError` carrying the raw bytes.
    """
    raw = bytes(raw)
    if len(raw) < HEADER_SIZE:
        raise ReplyError(f"USBTMC reply shorter than its {HEADER_SIZE}-byte header", reply=raw,
                         device=device, port=port)
    msg_id, btag, btag_inv, reserved, size, attrs = struct.unpack_from("<BBBBIB", raw)
    if msg_id != DEV_DEP_MSG_IN:
        raise ReplyError(f"USBTMC reply has MsgID {msg_id}, expected DEV_DEP_MSG_IN ({DEV_DEP_MSG_IN})",
                         reply=raw[:HEADER_SIZE], device=device, port=port)
    if btag_inv != (~btag & 0xFF) or reserved != 0:
        raise ReplyError(f"USBTMC reply header is corrupt (bTag {btag}, inverse {btag_inv}, "
                         f"reserved {reserved})",
                         reply=raw[:HEADER_SIZE], device=device, port=port)
    if expected_btag is not None and btag != expected_btag:
        raise ReplyError(f"USBTMC reply carries bTag {btag} but the request had bTag {expected_btag} "
                         "(a stale reply from an earlier request)", reply=raw[:HEADER_SIZE], device=device,
                         port=port)
    if max_size is not None and size > max_size:
        raise ReplyError(f"USBTMC reply announces {size} bytes, more than the {max_size} requested",
                         reply=raw[:HEADER_SIZE], device=device, port=port)
    return BulkInHeader(msg_id=msg_id, btag=btag, transfer_size=size, eom=bool(attrs & 0x01))


# --- the transport -----------------------------------------------------------------------------------------
def _usb_modules() -> tuple[Any, Any]:
    import usb.core
    import usb.util

    return usb.core, usb.util


class USBTMCTransport:
    """A USBTMC instrument found by VID/PID (and serial) through pyusb, with write/read/query.

    Parameters
    ----------
    vid, pid : USB vendor and product id (e.g. 0x1313, 0x804F for a Thorlabs CLD101x).
    serial : the device's serial-number string descriptor; ``None`` takes the first VID/PID match.
    backend : a pyusb backend object (``usb.backend.IBackend`` or duck-typed); ``None`` lets pyusb choose
        libusb1/openusb/libusb0.
    timeout_s : per-transfer timeout, seconds (> 0).
    max_read : TransferSize requested per REQUEST_DEV_DEP_MSG_IN, bytes.
    max_write : most message bytes per DEV_DEP_MSG_OUT transfer; longer messages are split, EOM on the last.
    name : the device's rig name, used in error messages.
    clear_on_open : run INITIATE_CLEAR / CHECK_CLEAR_STATUS at open (as python-usbtmc does).

    Notes
    -----
    The transport is not re-entrant across threads: a lock serialises every exchange.
    """

    def __init__(self, *, vid: int, pid: int, serial: str | None = None, backend: Any = None,
                 timeout_s: float = 2.0, max_read: int = 1024, max_write: int = 1024 * 1024,
                 name: str | None = None, clear_on_open: bool = True) -> None:
        for label, value in (("vid", vid), ("pid", pid)):
            if not isinstance(value, int) or not 0 <= value <= 0xFFFF:
                raise ConfigError(f"{label}={value!r} must be a 16-bit integer (e.g. 0x1313)")
        if not (timeout_s > 0 and timeout_s < 3600):
            raise ConfigError(f"timeout_s={timeout_s!r} must be a positive number of seconds below 3600")
        if not 1 <= max_read <= 0xFFFFFFFF or not 1 <= max_write <= 0xFFFFFFFF:
            raise ConfigError("max_read and max_write must be 1..2**32-1 bytes")
        self.vid, self.pid, self.serial = vid, pid, serial
        self.backend = backend
        self.timeout_s = float(timeout_s)
        self.max_read = int(max_read)
        self.max_write = int(max_write)
        self.name = name
        self.clear_on_open = clear_on_open
        self._lock = threading.RLock()
        self._btag = 0
        self._dev: Any = None
        self._intf_num = 0
        self._ep_out = self._ep_in = self._ep_intr = 0
        self._packet_in = 64
        self._stb_tag = 1
        self.capabilities: bytes = b""
        self.open()

    # -- identity --------------------------------------------------------------------------------------------
    @property
    def port(self) -> str:
        """A VISA-style address of the device (``USB0::0x1313::0x804F::<serial>::INSTR``)."""
        return f"USB0::0x{self.vid:04X}::0x{self.pid:04X}::{self.serial or '*'}::INSTR"

    @property
    def address(self) -> tuple[int | None, int | None]:
        """(bus, address) of the open device on the USB, or (None, None) when closed."""
        if self._dev is None:
            return (None, None)
        return (self._dev.bus, self._dev.address)

    @property
    def is_open(self) -> bool:
        return self._dev is not None

    @property
    def last_btag(self) -> int:
        """The bTag of the last bulk-OUT transfer (0 before the first)."""
        return self._btag

    # -- open / close ----------------------------------------------------------------------------------------
    def open(self) -> None:
        """Find the device, select its configuration, claim the USBTMC interface, find its endpoints."""
        core, util = _usb_modules()
        with self._lock:
            if self._dev is not None:
                return
            want = self.serial

            def match(d: Any) -> bool:
                if want is None:
                    return True
                try:
                    return d.serial_number == want
                except (core.USBError, ValueError, NotImplementedError):
                    return False

            try:
                dev = core.find(backend=self.backend, idVendor=self.vid, idProduct=self.pid,
                                custom_match=match)
            except core.NoBackendError as err:
                raise DeviceNotFound("no pyusb backend is available (install libusb-1.0, or give the rig "
                                     "backend = \"sim\")", device=self.name, port=self.port) from err
            if dev is None:
                raise DeviceNotFound(
                    f"no USB device with VID 0x{self.vid:04X}, PID 0x{self.pid:04X}"
                    + (f" and serial {want!r}" if want else "")
                    + "; check the cable, the serial in the rig configuration and the udev permissions",
                    device=self.name, port=self.port)
            try:
                self._setup(dev, core, util)
            except core.USBError as err:
                util.dispose_resources(dev)
                raise self._usb_error(err, "opening the device") from err
            except Exception:
                util.dispose_resources(dev)
                raise
        try:
            if self.clear_on_open:
                self.clear()
            self.capabilities = self.get_capabilities()
        except BaseException:
            self.close()  # a device that fails the opening handshake is not left claimed
            raise

    def _setup(self, dev: Any, core: Any, util: Any) -> None:
        try:
            cfg = dev.get_active_configuration()
        except core.USBError:
            dev.set_configuration()
            cfg = dev.get_active_configuration()
        intf = util.find_descriptor(cfg, bInterfaceClass=USBTMC_CLASS, bInterfaceSubClass=USBTMC_SUBCLASS)
        if intf is None:
            raise DeviceNotFound(f"USB device 0x{self.vid:04X}:0x{self.pid:04X} has no USBTMC interface "
                                 "(class 0xFE, subclass 0x03); it is not a USBTMC instrument",
                                 device=self.name, port=self.port)
        self._intf_num = intf.bInterfaceNumber
        try:
            if dev.is_kernel_driver_active(self._intf_num):
                dev.detach_kernel_driver(self._intf_num)
        except (NotImplementedError, core.USBError):
            pass  # backends without kernel-driver support (Windows, macOS, fakes)
        util.claim_interface(dev, self._intf_num)
        ep_out = ep_in = ep_intr = None
        for ep in intf:
            kind = util.endpoint_type(ep.bmAttributes)
            direction = util.endpoint_direction(ep.bEndpointAddress)
            if kind == util.ENDPOINT_TYPE_BULK and direction == util.ENDPOINT_OUT:
                ep_out = ep
            elif kind == util.ENDPOINT_TYPE_BULK and direction == util.ENDPOINT_IN:
                ep_in = ep
            elif kind == util.ENDPOINT_TYPE_INTR and direction == util.ENDPOINT_IN:
                ep_intr = ep
        if ep_out is None or ep_in is None:
            util.release_interface(dev, self._intf_num)
            raise DeviceNotFound("the USBTMC interface lacks a bulk-IN or bulk-OUT endpoint",
                                 device=self.name, port=self.port)
        self._ep_out = ep_out.bEndpointAddress
        self._ep_in = ep_in.bEndpointAddress
        self._packet_in = int(ep_in.wMaxPacketSize) or 64
        self._ep_intr = ep_intr.bEndpointAddress if ep_intr is not None else 0
        self._dev = dev
        if self.serial is None:
            try:
                self.serial = dev.serial_number
            except (core.USBError, ValueError, NotImplementedError):
                self.serial = None

    def close(self) -> None:
        """Release the interface and dispose of pyusb's resources. Idempotent; never raises on a lost link."""
        core, util = _usb_modules()
        with self._lock:
            dev, self._dev = self._dev, None
            if dev is None:
                return
            try:
                util.release_interface(dev, self._intf_num)
            except (core.USBError, ValueError):
                pass  # a vanished device cannot be released; disposing still frees the handle
            try:
                util.dispose_resources(dev)
            except core.USBError:
                pass

    def reopen(self) -> None:
        """Close and find the device again by VID/PID/serial (it may come back at another address)."""
        self.close()
        self.open()

    def __enter__(self) -> USBTMCTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- low-level transfers ---------------------------------------------------------------------------------
    def _require_open(self) -> Any:
        if self._dev is None:
            raise DeviceDisconnected("the USBTMC transport is closed; open it (or reconnect) first",
                                     device=self.name, port=self.port)
        return self._dev

    def _usb_error(self, err: Any, what: str) -> DeviceError:
        if getattr(err, "errno", None) == ETIMEDOUT:
            return DeviceTimeout(f"timed out after {self.timeout_s:g} s {what}", device=self.name,
                                 port=self.port)
        if getattr(err, "errno", None) in (ENODEV, _errno.ENOENT, _errno.EIO):
            return DeviceDisconnected(f"the device went away {what} ({err}); reconnect it",
                                      device=self.name, port=self.port)
        return DeviceError(f"USB error {what}: {err}", device=self.name, port=self.port)

    @property
    def _timeout_ms(self) -> int:
        return max(1, int(round(self.timeout_s * 1000)))

    def _bulk_out(self, data: bytes) -> int:
        dev = self._require_open()
        return int(dev.write(self._ep_out, data, self._timeout_ms))

    def _bulk_in(self, size: int) -> bytes:
        dev = self._require_open()
        return bytes(dev.read(self._ep_in, size, self._timeout_ms))

    def _ctrl_in(self, request_type: int, request: int, value: int, index: int, length: int) -> bytes:
        dev = self._require_open()
        return bytes(dev.ctrl_transfer(request_type, request, value, index, length, self._timeout_ms))

    def _take_btag(self) -> int:
        self._btag = next_btag(self._btag)
        return self._btag

    # -- messages --------------------------------------------------------------------------------------------
    def write_raw(self, message: bytes) -> None:
        """Send ``message`` as one USBTMC message (split over transfers of at most ``max_write`` bytes)."""
        core, _ = _usb_modules()
        message = bytes(message)
        with self._lock:
            chunks = [message[i:i + self.max_write] for i in range(0, len(message), self.max_write)] or [b""]
            for i, chunk in enumerate(chunks):
                tag = self._take_btag()
                frame = pack_dev_dep_msg_out(tag, chunk, eom=(i == len(chunks) - 1))
                try:
                    self._bulk_out(frame)
                except core.USBError as err:
                    mapped = self._usb_error(err, "sending a command")
                    if isinstance(mapped, DeviceTimeout):
                        self._abort_bulk_out(tag)
                        mapped = DeviceBusy(f"the device did not take the command within {self.timeout_s:g} s "
                                            "(bulk-OUT NAKed: busy); nothing was sent, it may be sent again",
                                            device=self.name, port=self.port)
                    raise mapped from err

    def read_raw(self) -> bytes:
        """Read one whole message: REQUEST_DEV_DEP_MSG_IN + bulk-IN until a transfer carries EOM."""
        core, _ = _usb_modules()
        out = bytearray()
        with self._lock:
            while True:
                tag = self._take_btag()
                try:
                    self._bulk_out(pack_request_dev_dep_msg_in(tag, self.max_read))
                except core.USBError as err:
                    mapped = self._usb_error(err, "requesting a reply")
                    if isinstance(mapped, DeviceTimeout):
                        self._abort_bulk_out(tag)
                        mapped = DeviceBusy(f"the device did not take REQUEST_DEV_DEP_MSG_IN within "
                                            f"{self.timeout_s:g} s (busy)", device=self.name, port=self.port)
                    raise mapped from err
                data, eom = self._read_transfer(tag)
                out += data
                if eom:
                    return bytes(out)
                if len(out) > _MAX_MESSAGE:
                    raise ReplyError(f"reply grew beyond {_MAX_MESSAGE} bytes without EOM",
                                     reply=bytes(out[:64]),
                                     device=self.name, port=self.port)

    def _read_transfer(self, tag: int) -> tuple[bytes, bool]:
        core, _ = _usb_modules()
        size = HEADER_SIZE + self.max_read + 3
        size += (-size) % self._packet_in  # whole packets, so a full-length reply never overflows the buffer
        try:
            raw = bytearray(self._bulk_in(size))
        except core.USBError as err:
            mapped = self._usb_error(err, "waiting for a reply")
            if isinstance(mapped, DeviceTimeout):
                self._abort_bulk_in(tag)
            raise mapped from err
        while 0 < len(raw) < HEADER_SIZE:  # a header split over reads (short packets from the backend)
            try:
                more = self._bulk_in(size)
            except core.USBError as err:
                if getattr(err, "errno", None) != ETIMEDOUT:
                    raise self._usb_error(err, "reading a reply header") from err
                break  # parsed below as a truncated header
            if not more:
                break
            raw += more
        try:
            header = parse_bulk_in_header(raw, expected_btag=tag, max_size=self.max_read, device=self.name,
                                          port=self.port)
        except ReplyError:
            # A corrupt or stale transfer (wrong bTag: a reply the device kept after an abort): abort the
            # transfer, then clear the device's bulk queues, so the next exchange starts in step.
            self._abort_bulk_in(tag)
            try:
                self.clear()
            except DeviceError:
                pass
            raise
        want = HEADER_SIZE + header.transfer_size
        while len(raw) < want:  # the transfer spans several bulk reads (short reads from the backend)
            try:
                more = self._bulk_in(size)
            except core.USBError as err:
                mapped = self._usb_error(err, "reading the rest of a reply")
                if isinstance(mapped, DeviceTimeout):
                    self._abort_bulk_in(tag)
                    raise ReplyError(f"truncated USBTMC reply: header announced {header.transfer_size} "
                                     f"bytes, {len(raw) - HEADER_SIZE} arrived", reply=bytes(raw),
                                     device=self.name, port=self.port) from err
                raise mapped from err
            if not more:
                break
            raw += more
        return bytes(raw[HEADER_SIZE:want]), header.eom

    def write(self, text: str, *, termination: str = "\n") -> None:
        """Send ``text`` + ``termination`` as one message (ASCII)."""
        try:
            payload = (text + termination).encode("ascii")
        except UnicodeEncodeError as err:
            raise ConfigError(f"command {text!r} is not ASCII; SCPI commands are ASCII") from err
        self.write_raw(payload)

    def read(self, *, termination: str = "\n") -> str:
        """Read one message as ASCII text with ``termination`` stripped from its end."""
        raw = self.read_raw()
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError as err:
            raise ReplyError("reply is not ASCII text", reply=raw, device=self.name, port=self.port) from err
        if termination and text.endswith(termination):
            text = text[: -len(termination)]
        return text

    def query(self, text: str, *, termination: str = "\n") -> str:
        """``write(text)`` then ``read()``, under one lock."""
        with self._lock:
            self.write(text, termination=termination)
            return self.read(termination=termination)

    # -- class requests --------------------------------------------------------------------------------------
    def _class_request(self, request_type: int, request: int, value: int, index: int, length: int,
                       what: str) -> bytes:
        core, _ = _usb_modules()
        try:
            reply = self._ctrl_in(request_type, request, value, index, length)
        except core.USBError as err:
            raise self._usb_error(err, what) from err
        if len(reply) < 1:
            raise ReplyError(f"empty reply to {what}", reply=reply, device=self.name, port=self.port)
        return reply

    def get_capabilities(self) -> bytes:
        """The 24-byte GET_CAPABILITIES reply (USBTMC §4.2.1.8); raises DeviceFault-like errors on failure."""
        reply = self._class_request(REQTYPE_CLASS_INTERFACE_IN, GET_CAPABILITIES, 0, self._intf_num, 0x18,
                                    "GET_CAPABILITIES")
        if reply[0] != STATUS_SUCCESS or len(reply) < 0x18:
            raise ReplyError("GET_CAPABILITIES failed", reply=reply, device=self.name, port=self.port)
        return reply

    def clear(self, *, max_polls: int = 50) -> None:
        """INITIATE_CLEAR, poll CHECK_CLEAR_STATUS while PENDING, clear the bulk-OUT halt (§4.2.1.6-7)."""
        core, _ = _usb_modules()
        with self._lock:
            st = self._class_request(REQTYPE_CLASS_INTERFACE_IN, INITIATE_CLEAR, 0, self._intf_num, 1,
                                     "INITIATE_CLEAR")
            if st[0] != STATUS_SUCCESS:
                raise ReplyError("INITIATE_CLEAR was refused", reply=st, device=self.name, port=self.port)
            for _ in range(max_polls):
                st = self._class_request(REQTYPE_CLASS_INTERFACE_IN, CHECK_CLEAR_STATUS, 0, self._intf_num, 2,
                                         "CHECK_CLEAR_STATUS")
                if st[0] != STATUS_PENDING:
                    break
            else:
                raise DeviceTimeout(f"device clear still pending after {max_polls} polls", device=self.name,
                                    port=self.port)
            try:
                self._require_open().clear_halt(self._ep_out)
            except core.USBError as err:
                raise self._usb_error(err, "clearing the bulk-OUT halt") from err

    def read_stb(self) -> int:
        """USB488 READ_STATUS_BYTE (USB488 §4.3.1): the IEEE 488.2 status byte (via interrupt-IN if any)."""
        core, _ = _usb_modules()
        with self._lock:
            self._stb_tag = 2 if self._stb_tag >= 127 else self._stb_tag + 1  # tags 2..127 (pyvisa-py)
            tag = self._stb_tag
            reply = self._class_request(REQTYPE_CLASS_INTERFACE_IN, READ_STATUS_BYTE, tag, self._intf_num, 3,
                                        "READ_STATUS_BYTE")
            if reply[0] != STATUS_SUCCESS or len(reply) < 3:
                raise ReplyError("READ_STATUS_BYTE failed", reply=reply, device=self.name, port=self.port)
            if not self._ep_intr:
                return reply[2]
            try:
                notify = bytes(self._require_open().read(self._ep_intr, 2, self._timeout_ms))
            except core.USBError as err:
                raise self._usb_error(err, "reading the status byte from interrupt-IN") from err
            if len(notify) != 2 or notify[0] != (0x80 | tag):
                raise ReplyError(f"interrupt-IN notification does not match READ_STATUS_BYTE tag {tag}",
                                 reply=notify, device=self.name, port=self.port)
            return notify[1]

    def _abort_bulk_out(self, tag: int) -> None:
        """INITIATE_ABORT_BULK_OUT, CHECK_ABORT_BULK_OUT_STATUS, clear halt (USBTMC §4.2.1.2-3)."""
        core, _ = _usb_modules()
        try:
            st = self._ctrl_in(REQTYPE_CLASS_ENDPOINT_IN, INITIATE_ABORT_BULK_OUT, tag, self._ep_out, 2)
            if st and st[0] == STATUS_SUCCESS:
                for _ in range(20):
                    st = self._ctrl_in(REQTYPE_CLASS_ENDPOINT_IN, CHECK_ABORT_BULK_OUT_STATUS, 0,
                                       self._ep_out, 8)
                    if not st or st[0] != STATUS_PENDING:
                        break
            self._require_open().clear_halt(self._ep_out)
        except (core.USBError, DeviceError):
            pass  # the caller raises the original timeout; a failed abort leaves a clear() for the next open

    def _abort_bulk_in(self, tag: int) -> None:
        """INITIATE_ABORT_BULK_IN + CHECK_ABORT_BULK_IN_STATUS, draining bulk-IN while asked (§4.2.1.4-5)."""
        core, _ = _usb_modules()
        try:
            st = self._ctrl_in(REQTYPE_CLASS_ENDPOINT_IN, INITIATE_ABORT_BULK_IN, tag, self._ep_in, 2)
            if not st or st[0] != STATUS_SUCCESS:
                return  # FAILED / TRANSFER_NOT_IN_PROGRESS: nothing queued to abort
            for _ in range(20):
                st = self._ctrl_in(REQTYPE_CLASS_ENDPOINT_IN, CHECK_ABORT_BULK_IN_STATUS, 0, self._ep_in, 8)
                if not st or st[0] != STATUS_PENDING:
                    break
                if len(st) > 1 and st[1] & 0x01:  # bmAbortBulkIn.D0: data still queued, read it away
                    self._bulk_in(self._packet_in)
        except (core.USBError, DeviceError):
            pass

