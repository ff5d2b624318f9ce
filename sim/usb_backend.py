"""A fake pyusb backend hosting simulated USB instruments, and the USBTMC device side they share.

pyusb reaches devices only through a backend object (``usb.core.find(backend=...)``; docs/devices.md §4.1), so a
simulated instrument is plugged in here and the real driver code talks to it through unmodified pyusb:
descriptors, string descriptors (serial number), configuration, interface claiming, bulk and interrupt
transfers, control transfers. Timeouts raise ``usb.core.USBTimeoutError`` with errno 110, a vanished device
``usb.core.USBError`` with errno 19 (ENODEV), as libusb does.

Two layers:

* :class:`FakeUSBBackend` (a ``usb.backend.IBackend``) hosts any number of :class:`SimUSBDevice` objects,
  each attached at a bus address. ``unplug``/``replug`` model a cable pulled and the device coming back at
  another address; open handles to the old attachment then fail with ENODEV.
* :class:`SimUSBTMCDevice` is the device side of USBTMC (USBTMC rev 1.0 §3, §4.2.1; USB488 §4.3): it
  reassembles DEV_DEP_MSG_OUT transfers until EOM, answers REQUEST_DEV_DEP_MSG_IN from its output queue
  (split over several requests when the host asks for fewer bytes), and answers the class requests (clear,
  abort bulk-OUT/IN, capabilities, READ_STATUS_BYTE). A subclass implements :meth:`handle_message`.

The two layers share this file (~750 lines): :class:`SimUSBTMCDevice` subclasses :class:`SimUSBDevice` and
raises :class:`SimTimeout`/:class:`SimStall`, and is imported from here (sim/cld101x.py, tests/usb), so moving it
out would need the descriptors and exceptions in a third module to keep the re-export free of an import cycle.

Fault injection (:mod:`labrig.sim.faults`) happens in one place, :meth:`SimUSBTMCDevice._on_message`:

==========  =========================================================================================
kind        effect on the wire
==========  =========================================================================================
no_reply    the device acts on the message; its reply is dropped (bulk-IN times out)
late_reply  the reply becomes ready ``delay_s`` later on the device clock (a timeout if that is longer
            than the host waits; an abort then discards it)
garble      the reply's data bytes are corrupted (terminator kept), header intact
truncate    the transfer stops part-way: the header announces N bytes, fewer arrive
busy        the device NAKs the bulk-OUT transfer: the host's write times out, nothing is executed
disconnect  the device takes the message and drops off the bus before acting on it
reappear    as disconnect, and the device comes back at a new address ``delay_s`` later (device clock)
==========  =========================================================================================

Timing: every timeout is measured on the device's clock (``world.clock``): on an instant clock a 2 s
timeout advances virtual time by 2 s and returns at once, so fault tests cost nothing.
"""

from __future__ import annotations

import array
import struct
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import usb.backend
import usb.core

from labrig.errors import ConfigError
from labrig.sim.clock import SimClock
from labrig.sim.faults import FaultPlan, FaultRule, garble_bytes, truncate_bytes

ETIMEDOUT = 110
ENODEV = 19
EPIPE = 32

# USBTMC constants (USBTMC rev 1.0 Tables 2, 15, 16; USB488 Table 9)
_DEV_DEP_MSG_OUT = 1
_REQUEST_DEV_DEP_MSG_IN = 2
_DEV_DEP_MSG_IN = 2
_HEADER = 12
_SUCCESS, _PENDING, _FAILED, _NOT_IN_PROGRESS = 0x01, 0x02, 0x80, 0x81


class SimTimeout(Exception):
    """Raised by a simulated device when a transfer would time out; the backend turns it into pyusb's."""


class SimStall(Exception):
    """Raised by a simulated device for a request it does not support (a STALL on the control pipe)."""


# --- descriptors -------------------------------------------------------------------------------------------
def _Desc(fields: dict[str, Any]) -> SimpleNamespace:
    """A descriptor: plain attributes, as pyusb reads them with getattr."""
    return SimpleNamespace(**fields)


@dataclass(frozen=True)
class EndpointSpec:
    """One endpoint: address (bit 7 = IN), type (2 bulk, 3 interrupt), max packet size, interval."""

    address: int
    attributes: int
    max_packet: int
    interval: int = 0


class SimUSBDevice:
    """What :class:`FakeUSBBackend` needs of a hosted device: descriptors, strings and transfer handlers.

    Parameters
    ----------
    vid, pid : idVendor, idProduct.
    serial, manufacturer, product : string descriptors 3, 1, 2 (UTF-16LE on the wire, LANGID 0x0409).
    interface_class, interface_subclass, interface_protocol : of interface 0.
    endpoints : the endpoints of interface 0.
    bcd_device : bcdDevice (device release number).
    clock : the device's clock (timeouts and delays).
    """

    def __init__(self, *, vid: int, pid: int, serial: str, manufacturer: str, product: str,
                 interface_class: int, interface_subclass: int, interface_protocol: int,
                 endpoints: Iterable[EndpointSpec], bcd_device: int = 0x0100, speed: int = 2,
                 clock: SimClock | None = None) -> None:
        self.vid, self.pid, self.serial = vid, pid, serial
        self.manufacturer, self.product = manufacturer, product
        self.interface = (interface_class, interface_subclass, interface_protocol)
        self.endpoints = tuple(endpoints)
        self.bcd_device = bcd_device
        self.speed = speed  # pyusb speed code: 1 low, 2 full, 3 high
        self.clock = clock or SimClock(instant=True)
        self.host: FakeUSBBackend | None = None
        self.configuration = 0
        self.claimed: set[int] = set()
        self.halted: set[int] = set()
        self.lock = threading.RLock()

    # -- strings -------------------------------------------------------------------------------------------
    def string(self, index: int) -> str | None:
        return {1: self.manufacturer, 2: self.product, 3: self.serial}.get(index)

    # -- transfer handlers (overridden by device classes) ---------------------------------------------
    def bulk_out(self, ep: int, data: bytes, timeout_s: float) -> int:
        raise SimStall(f"endpoint 0x{ep:02X} takes no data")

    def bulk_in(self, ep: int, size: int, timeout_s: float) -> bytes:
        self.clock.sleep(timeout_s)
        raise SimTimeout(f"nothing to send on endpoint 0x{ep:02X}")

    def intr_in(self, ep: int, size: int, timeout_s: float) -> bytes:
        self.clock.sleep(timeout_s)
        raise SimTimeout(f"no interrupt on endpoint 0x{ep:02X}")

    def class_request(self, request_type: int, request: int, value: int, index: int,
                      data: bytes | int) -> bytes | int:
        raise SimStall(f"class request {request} unsupported")

    def on_unplug(self) -> None:
        """Called when the device is unplugged (its host-side state is lost)."""
        self.claimed.clear()
        self.configuration = 0

    def unplug(self) -> None:
        """Pull the cable: the device leaves its backend; open handles fail with ENODEV."""
        if self.host is not None:
            self.host.unplug(self)


# --- the backend -------------------------------------------------------------------------------------------
@dataclass
class _Attachment:
    device: SimUSBDevice
    bus: int
    address: int
    port: int


@dataclass
class _Handle:
    attachment: _Attachment
    closed: bool = False


@dataclass
class _Replug:
    device: SimUSBDevice
    due: float


class FakeUSBBackend(usb.backend.IBackend):
    """A pyusb backend whose devices are simulated. Pass it to ``usb.core.find(backend=...)``.

    Parameters
    ----------
    bus : the bus number devices appear on.

    Attributes
    ----------
    log : every bulk/control transfer as ``(kind, endpoint_or_request, bytes)``; tests read it for byte-exact
        protocol checks. ``kind`` is "out", "in", "ctrl", "intr".
    """

    def __init__(self, *, bus: int = 1) -> None:
        super().__init__()
        self.bus = bus
        self._attached: list[_Attachment] = []
        self._replugs: list[_Replug] = []
        self._next_address = 1
        self._lock = threading.RLock()
        self.log: list[tuple[str, int, bytes]] = []
        self.open_handles = 0

    # -- hosting -------------------------------------------------------------------------------------------
    def attach(self, device: SimUSBDevice) -> SimUSBDevice:
        """Plug ``device`` in at the next free address; return it."""
        with self._lock:
            if any(a.device is device for a in self._attached):
                raise ConfigError(f"simulated device {device.serial!r} is already attached to this backend")
            if device.host is not None and device.host is not self:
                raise ConfigError(f"simulated device {device.serial!r} is attached to another backend")
            address = self._next_address
            self._next_address = self._next_address % 127 + 1
            self._attached.append(_Attachment(device, self.bus, address, port=len(self._attached) + 1))
            device.host = self
            return device

    def unplug(self, device: SimUSBDevice, *, reappear_after_s: float | None = None) -> None:
        """Remove ``device`` from the bus.

        With ``reappear_after_s`` it comes back (at a new address) that much later on its clock, at the first
        enumeration after that.
        """
        with self._lock:
            self._attached = [a for a in self._attached if a.device is not device]
            device.on_unplug()
            if reappear_after_s is not None:
                self._replugs.append(_Replug(device, device.clock.now() + reappear_after_s))

    def replug(self, device: SimUSBDevice) -> SimUSBDevice:
        """Plug an unplugged device back in (at a new address)."""
        with self._lock:
            self._replugs = [r for r in self._replugs if r.device is not device]
            return self.attach(device)

    def devices(self) -> list[SimUSBDevice]:
        """The devices attached now."""
        with self._lock:
            self._do_replugs()
            return [a.device for a in self._attached]

    def address_of(self, device: SimUSBDevice) -> int | None:
        with self._lock:
            for a in self._attached:
                if a.device is device:
                    return a.address
        return None

    def _do_replugs(self) -> None:
        due = [r for r in self._replugs if r.device.clock.now() >= r.due]
        for r in due:
            self._replugs.remove(r)
            if all(a.device is not r.device for a in self._attached):
                self.attach(r.device)

    # -- IBackend: enumeration and descriptors --------------------------------------------------------------
    def enumerate_devices(self) -> list[_Attachment]:
        with self._lock:
            self._do_replugs()
            return list(self._attached)

    def get_parent(self, dev: _Attachment) -> None:
        return None

    def get_device_descriptor(self, dev: _Attachment) -> SimpleNamespace:
        d = dev.device
        return _Desc(dict(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=d.vid, idProduct=d.pid, bcdDevice=d.bcd_device, iManufacturer=1,
            iProduct=2, iSerialNumber=3, bNumConfigurations=1, address=dev.address, bus=dev.bus,
            port_number=dev.port, port_numbers=(dev.port,), speed=d.speed,
        ))

    def get_configuration_descriptor(self, dev: _Attachment, config: int) -> SimpleNamespace:
        if config != 0:
            raise usb.core.USBError("Invalid configuration index", -2, 22)
        n_ep = len(dev.device.endpoints)
        return _Desc(dict(
            bLength=9, bDescriptorType=2, wTotalLength=9 + 9 + 7 * n_ep, bNumInterfaces=1,
            bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80, bMaxPower=50, extra_descriptors=[],
        ))

    def get_interface_descriptor(self, dev: _Attachment, intf: int, alt: int, config: int) -> SimpleNamespace:
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError(f"no interface {intf} alt {alt} in configuration {config}")
        cls, sub, proto = dev.device.interface
        return _Desc(dict(
            bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
            bNumEndpoints=len(dev.device.endpoints), bInterfaceClass=cls, bInterfaceSubClass=sub,
            bInterfaceProtocol=proto, iInterface=0, extra_descriptors=[],
        ))

    def get_endpoint_descriptor(self, dev: _Attachment, ep: int, intf: int, alt: int,
                                config: int) -> SimpleNamespace:
        if (intf, alt, config) != (0, 0, 0) or not 0 <= ep < len(dev.device.endpoints):
            raise IndexError(f"no endpoint {ep} in interface {intf}")
        e = dev.device.endpoints[ep]
        return _Desc(dict(
            bLength=7, bDescriptorType=5, bEndpointAddress=e.address, bmAttributes=e.attributes,
            wMaxPacketSize=e.max_packet, bInterval=e.interval, bRefresh=0, bSynchAddress=0,
            extra_descriptors=[],
        ))

    # -- IBackend: handles, configuration, interfaces -----------------------------------------------------
    def _live(self, handle: _Handle) -> SimUSBDevice:
        with self._lock:
            if handle.closed:
                raise usb.core.USBError("Invalid handle (closed)", -2, 9)
            if handle.attachment not in self._attached:
                raise usb.core.USBError("No such device (it may have been disconnected)", -4, ENODEV)
            return handle.attachment.device

    def open_device(self, dev: _Attachment) -> _Handle:
        with self._lock:
            if dev not in self._attached:
                raise usb.core.USBError("No such device (it may have been disconnected)", -4, ENODEV)
            self.open_handles += 1
            return _Handle(dev)

    def close_device(self, dev_handle: _Handle) -> None:
        with self._lock:
            if not dev_handle.closed:
                dev_handle.closed = True
                self.open_handles -= 1
                dev_handle.attachment.device.claimed.clear()

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        d = self._live(dev_handle)
        if config_value not in (0, 1):
            raise usb.core.USBError("Invalid configuration value", -2, 22)
        d.configuration = config_value

    def get_configuration(self, dev_handle: _Handle) -> int:
        return self._live(dev_handle).configuration

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        self._live(dev_handle)
        if (intf, altsetting) != (0, 0):
            raise usb.core.USBError("Invalid interface or alternate setting", -2, 22)

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        d = self._live(dev_handle)
        if intf != 0:
            raise usb.core.USBError(f"Entity not found (interface {intf})", -5, 2)
        d.claimed.add(intf)

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        d = self._live(dev_handle)
        d.claimed.discard(intf)

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        self._live(dev_handle)
        return False

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        self._live(dev_handle)

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        self._live(dev_handle)

    def reset_device(self, dev_handle: _Handle) -> None:
        self._live(dev_handle).on_unplug()

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        d = self._live(dev_handle)
        self.log.append(("clear_halt", ep, b""))
        d.halted.discard(ep)

    # -- IBackend: transfers --------------------------------------------------------------------------------
    @staticmethod
    def _sim_call(fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except SimTimeout as err:
            raise usb.core.USBTimeoutError(f"Operation timed out ({err})", -7, ETIMEDOUT) from None
        except SimStall as err:
            raise usb.core.USBError(f"Pipe error ({err})", -9, EPIPE) from None

    def _ready(self, dev_handle: _Handle, intf: int) -> SimUSBDevice:
        d = self._live(dev_handle)
        if d.configuration == 0:
            raise usb.core.USBError("Device not configured", -9, EPIPE)
        if intf not in d.claimed:
            raise usb.core.USBError(f"Interface {intf} not claimed", -6, 16)
        return d

    def bulk_write(self, dev_handle: _Handle, ep: int, intf: int, data: array.array, timeout: int) -> int:
        d = self._ready(dev_handle, intf)
        payload = bytes(data)
        self.log.append(("out", ep, payload))
        with d.lock:
            n = self._sim_call(d.bulk_out, ep, payload, timeout / 1000.0)
        self._live(dev_handle)  # a device that unplugged itself while taking the data
        return int(n)

    def bulk_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array, timeout: int) -> int:
        d = self._ready(dev_handle, intf)
        with d.lock:
            self._live(dev_handle)
            chunk = self._sim_call(d.bulk_in, ep, len(buff), timeout / 1000.0)
        chunk = bytes(chunk)[: len(buff)]
        self.log.append(("in", ep, chunk))
        buff[: len(chunk)] = array.array("B", chunk)
        return len(chunk)

    def intr_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array, timeout: int) -> int:
        d = self._ready(dev_handle, intf)
        with d.lock:
            chunk = bytes(self._sim_call(d.intr_in, ep, len(buff), timeout / 1000.0))[: len(buff)]
        self.log.append(("intr", ep, chunk))
        buff[: len(chunk)] = array.array("B", chunk)
        return len(chunk)

    def ctrl_transfer(self, dev_handle: _Handle, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
                      data: array.array, timeout: int) -> int:
        d = self._live(dev_handle)
        is_in = bool(bmRequestType & 0x80)
        rtype = (bmRequestType >> 5) & 0x3
        self.log.append(("ctrl", bRequest, struct.pack("<BBHHH", bmRequestType, bRequest, wValue, wIndex,
                                                       len(data))))
        if rtype == 0 and is_in and bRequest == 6:  # standard GET_DESCRIPTOR
            reply = self._get_descriptor(dev_handle.attachment, wValue, wIndex)
        elif rtype == 1:  # class request (USBTMC)
            with d.lock:
                reply = self._sim_call(d.class_request, bmRequestType, bRequest, wValue, wIndex,
                                       len(data) if is_in else bytes(data))
        else:
            raise usb.core.USBError(f"Pipe error (request 0x{bmRequestType:02X}/{bRequest} unsupported)", -9,
                                    EPIPE)
        if not is_in:
            return len(data)
        reply = bytes(reply)[: len(data)]
        data[: len(reply)] = array.array("B", reply)
        return len(reply)

    def _get_descriptor(self, dev: _Attachment, wValue: int, wIndex: int) -> bytes:
        kind, index = wValue >> 8, wValue & 0xFF
        d = dev.device
        if kind == 1:  # DEVICE (USB 2.0 Table 9-8)
            return struct.pack("<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0, 0, 0, 64, d.vid, d.pid, d.bcd_device,
                               1, 2, 3, 1)
        if kind == 2 and index == 0:  # CONFIGURATION + INTERFACE + ENDPOINTs (Tables 9-10, 9-12, 9-13)
            cls, sub, proto = d.interface
            body = struct.pack("<BBBBBBBBB", 9, 4, 0, 0, len(d.endpoints), cls, sub, proto, 0)
            for e in d.endpoints:
                body += struct.pack("<BBBBHB", 7, 5, e.address, e.attributes, e.max_packet, e.interval)
            return struct.pack("<BBHBBBBB", 9, 2, 9 + len(body), 1, 1, 0, 0x80, 50) + body
        if kind == 3:  # STRING (Table 9-15/9-16)
            if index == 0:
                return bytes([4, 3, 0x09, 0x04])  # LANGID table: en-US
            if wIndex != 0x0409:
                raise usb.core.USBError("Pipe error (unsupported LANGID)", -9, EPIPE)
            text = d.string(index)
            if text is None:
                raise usb.core.USBError(f"Pipe error (no string {index})", -9, EPIPE)
            enc = text.encode("utf-16-le")
            return bytes([2 + len(enc), 3]) + enc
        raise usb.core.USBError(f"Pipe error (descriptor type {kind} unsupported)", -9, EPIPE)


# --- USBTMC device side ------------------------------------------------------------------------------------
@dataclass
class _PendingRequest:
    btag: int
    max_size: int


@dataclass
class _OutTransfer:
    """A DEV_DEP_MSG_IN transfer staged on bulk-IN (header + data + pad), sent in pieces of the read size."""

    data: bytes
    ready_at: float
    btag: int
    sent: int = 0


@dataclass
class _Output:
    """Bytes of a response waiting in the output queue, ready at ``ready_at`` on the device clock."""

    data: bytes
    ready_at: float
    truncate: bool = False


@dataclass
class USBTMCStats:
    """Counters a test can assert on."""

    messages: int = 0
    aborts_in: int = 0
    aborts_out: int = 0
    clears: int = 0
    discarded: list[bytes] = field(default_factory=list)


class SimUSBTMCDevice(SimUSBDevice):
    """The device side of USBTMC/USB488 (bulk framing, class requests, fault hooks) over a message handler.

    Parameters
    ----------
    faults : a :class:`~labrig.sim.faults.FaultPlan` (commands are matched as received, terminator stripped).
    reply_latency_s : time from a message to its reply being ready (device clock).
    honour_abort : when False, INITIATE_ABORT_BULK_IN reports success but keeps the late reply queued (a
        misbehaving device; the host then sees a stale bTag).
    max_packet : wMaxPacketSize of the bulk endpoints (64: full speed).
    **kw : passed to :class:`SimUSBDevice`.

    Subclasses implement :meth:`handle_message` and call :meth:`respond` to queue reply bytes.
    """

    EP_OUT, EP_IN, EP_INTR = 0x01, 0x82, 0x83

    def __init__(self, *, faults: FaultPlan | None = None, reply_latency_s: float = 0.001,
                 honour_abort: bool = True, max_packet: int = 64, **kw: Any) -> None:
        super().__init__(interface_class=0xFE, interface_subclass=0x03, interface_protocol=0x01,
                         endpoints=(EndpointSpec(self.EP_OUT, 0x02, max_packet),
                                    EndpointSpec(self.EP_IN, 0x02, max_packet),
                                    EndpointSpec(self.EP_INTR, 0x03, 2, interval=1)), **kw)
        self.faults = faults if faults is not None else FaultPlan()
        self.reply_latency_s = float(reply_latency_s)
        self.honour_abort = honour_abort
        self.stats = USBTMCStats()
        self._rx = bytearray()  # message being reassembled from DEV_DEP_MSG_OUT transfers
        self._rx_btag = 0
        self._last_out_btag = 0
        self._output: list[_Output] = []
        self._pending: _PendingRequest | None = None
        self._staged: _OutTransfer | None = None
        self._busy_until = -1.0
        self._intr: list[bytes] = []
        self._garble_next = False
        self.status_byte = 0
        self.last_message = b""

    # -- subclass interface --------------------------------------------------------------------------
    def handle_message(self, message: bytes) -> None:
        """Act on one complete device-dependent message (e.g. an SCPI program message)."""
        raise NotImplementedError

    def respond(self, data: bytes, *, delay_s: float = 0.0) -> None:
        """Queue response bytes; they become readable ``reply_latency_s + delay_s`` from now."""
        self._output.append(_Output(bytes(data), self.clock.now() + self.reply_latency_s + delay_s))

    def on_query_without_reply(self) -> None:
        """A REQUEST_DEV_DEP_MSG_IN found nothing to send (USB488: the device NAKs; SCPI queues -420)."""

    def pending_input(self) -> bytes:
        """Bytes still waiting to be read on bulk-IN (staged transfer plus output queue); tests check b""."""
        staged = self._staged.data[self._staged.sent:] if self._staged else b""
        return staged + b"".join(o.data for o in self._output)

    # -- fault hook: the one place faults are consulted -------------------------------------------------
    def _fault(self, kinds: Iterable[str], command: str) -> FaultRule | None:
        return self.faults.check(tuple(kinds), command)

    def _on_message(self, message: bytes) -> None:
        """A complete message arrived (EOM): apply faults, then hand it to :meth:`handle_message`."""
        self.stats.messages += 1
        self.last_message = message
        command = message.decode("ascii", "replace").rstrip("\r\n")
        rule = self._fault(("disconnect", "reappear"), command)
        if rule is not None:
            self.host_unplug(reappear_after_s=rule.delay_s if rule.kind == "reappear" else None)
            return
        before = len(self._output)
        self.handle_message(message)
        new = self._output[before:]
        if not new:
            return
        rule = self._fault(("no_reply", "late_reply", "garble", "truncate"), command)
        if rule is None:
            return
        if rule.kind == "no_reply":
            del self._output[before:]
        elif rule.kind == "late_reply":
            for o in new:
                o.ready_at += rule.delay_s
        elif rule.kind == "garble":
            for o in new:
                o.data = garble_bytes(o.data, self.faults.rng, keep_tail=1)
        elif rule.kind == "truncate":
            new[-1].truncate = True

    def host_unplug(self, *, reappear_after_s: float | None = None) -> None:
        if self.host is not None:
            self.host.unplug(self, reappear_after_s=reappear_after_s)

    def on_unplug(self) -> None:
        super().on_unplug()
        self._reset_io()

    def _reset_io(self) -> None:
        self._rx.clear()
        self._pending = None
        self._staged = None
        self._output.clear()

    # -- bulk-OUT -----------------------------------------------------------------------------------------
    def bulk_out(self, ep: int, data: bytes, timeout_s: float) -> int:
        if ep != self.EP_OUT:
            raise SimStall(f"endpoint 0x{ep:02X} is not bulk-OUT")
        if ep in self.halted:
            raise SimStall("bulk-OUT is halted; clear the halt first")
        if len(data) < _HEADER:
            self.halted.add(ep)  # USBTMC §3.2.2.3: a short header halts the endpoint
            raise SimStall("bulk-OUT transfer shorter than the 12-byte header")
        msg_id, btag, inv, reserved, size, attrs, tc = struct.unpack_from("<BBBBIBB", data)
        if inv != (~btag & 0xFF) or reserved != 0 or btag == 0:
            self.halted.add(ep)
            raise SimStall(f"bad bulk-OUT header (bTag {btag}, inverse {inv})")
        if msg_id == _DEV_DEP_MSG_OUT:
            command = data[_HEADER:_HEADER + size].decode("ascii", "replace").rstrip("\r\n")
            if self.clock.now() < self._busy_until or self._fault(("busy",), command) is not None:
                self._busy_until = max(self._busy_until, self.clock.now() + timeout_s)
                self.clock.sleep(timeout_s)  # the device NAKs until the host gives up
                raise SimTimeout("device busy: bulk-OUT NAKed")
            if len(data) < _HEADER + size:
                self.halted.add(ep)
                raise SimStall(f"DEV_DEP_MSG_OUT announces {size} bytes, carries {len(data) - _HEADER}")
            self._last_out_btag = btag
            self._rx += data[_HEADER:_HEADER + size]
            if attrs & 0x01:
                message, self._rx = bytes(self._rx), bytearray()
                self._on_message(message)
            return len(data)
        if msg_id == _REQUEST_DEV_DEP_MSG_IN:
            if size == 0:
                self.halted.add(ep)
                raise SimStall("REQUEST_DEV_DEP_MSG_IN with TransferSize 0")
            self._last_out_btag = btag
            self._pending = _PendingRequest(btag, size)
            return len(data)
        self.halted.add(ep)
        raise SimStall(f"MsgID {msg_id} unsupported on bulk-OUT")

    # -- bulk-IN ------------------------------------------------------------------------------------------
    def bulk_in(self, ep: int, size: int, timeout_s: float) -> bytes:
        if ep != self.EP_IN:
            raise SimStall(f"endpoint 0x{ep:02X} is not bulk-IN")
        if self._staged is None:
            if self._pending is None:
                self.clock.sleep(timeout_s)
                raise SimTimeout("no REQUEST_DEV_DEP_MSG_IN pending")
            if not self._output:
                self.on_query_without_reply()
                self.clock.sleep(timeout_s)
                raise SimTimeout("no reply queued")
            self._stage()
        staged = self._staged
        assert staged is not None
        now = self.clock.now()
        if staged.ready_at > now + timeout_s:
            self.clock.sleep(timeout_s)
            raise SimTimeout("reply not ready within the timeout")
        self.clock.sleep(staged.ready_at - now)
        piece = staged.data[staged.sent:staged.sent + size]
        staged.sent += len(piece)
        if staged.sent >= len(staged.data):
            self._staged = None
        return piece

    def _stage(self) -> None:
        """Build the DEV_DEP_MSG_IN transfer answering the pending request, tagged with its bTag."""
        req = self._pending
        assert req is not None
        head = self._output[0]
        take = head.data[: req.max_size]
        rest = head.data[req.max_size:]
        eom = not rest and len(self._output) == 1
        truncate = head.truncate and not rest
        if rest:
            head.data = rest
        else:
            self._output.pop(0)
        header = struct.pack("<BBBBIBBBB", _DEV_DEP_MSG_IN, req.btag, ~req.btag & 0xFF, 0, len(take),
                             1 if eom else 0, 0, 0, 0)
        body = header + take + b"\x00" * ((-len(take)) % 4)
        if truncate:  # the transfer stops part-way through the data: fewer bytes than TransferSize
            body = header + truncate_bytes(take, self.faults.rng, keep_tail=0)
        self._pending = None
        self._staged = _OutTransfer(body, ready_at=head.ready_at, btag=req.btag)

    # -- interrupt-IN -------------------------------------------------------------------------------------
    def intr_in(self, ep: int, size: int, timeout_s: float) -> bytes:
        if ep != self.EP_INTR or not self._intr:
            self.clock.sleep(timeout_s)
            raise SimTimeout("no interrupt notification queued")
        return self._intr.pop(0)

    # -- class requests -----------------------------------------------------------------------------------
    def class_request(self, request_type: int, request: int, value: int, index: int,
                      data: bytes | int) -> bytes | int:
        if request == 1:  # INITIATE_ABORT_BULK_OUT (§4.2.1.2): wValue = bTag of the transfer to abort
            self.stats.aborts_out += 1
            if value != self._last_out_btag:
                return bytes([_NOT_IN_PROGRESS, self._last_out_btag])
            self._rx.clear()
            return bytes([_SUCCESS, value])
        if request == 2:  # CHECK_ABORT_BULK_OUT_STATUS (§4.2.1.3)
            self.halted.add(self.EP_OUT)  # the host clears it with CLEAR_FEATURE(ENDPOINT_HALT)
            return bytes([_SUCCESS, 0, 0, 0]) + struct.pack("<I", 0)
        if request == 3:  # INITIATE_ABORT_BULK_IN (§4.2.1.4)
            self.stats.aborts_in += 1
            if self._pending is None and self._staged is None and not self._output:
                return bytes([_NOT_IN_PROGRESS, value])
            if self.honour_abort:
                self.stats.discarded += [o.data for o in self._output]
                if self._staged is not None:
                    self.stats.discarded.append(self._staged.data)
                self._reset_io()
            return bytes([_SUCCESS, value])
        if request == 4:  # CHECK_ABORT_BULK_IN_STATUS (§4.2.1.5): no data left in the FIFO
            return bytes([_SUCCESS, 0, 0, 0]) + struct.pack("<I", 0)
        if request == 5:  # INITIATE_CLEAR (§4.2.1.6)
            self.stats.clears += 1
            self._reset_io()
            return bytes([_SUCCESS])
        if request == 6:  # CHECK_CLEAR_STATUS (§4.2.1.7)
            return bytes([_SUCCESS, 0])
        if request == 7:  # GET_CAPABILITIES (§4.2.1.8; USB488 §4.2.2): 24 bytes
            caps = bytearray(24)
            caps[0] = _SUCCESS
            caps[2:4] = struct.pack("<H", 0x0100)  # bcdUSBTMC 1.00
            caps[4] = 0x00  # no indicator pulse, not talk-only, not listen-only
            caps[5] = 0x00  # no TermChar
            caps[12:14] = struct.pack("<H", 0x0100)  # bcdUSB488 1.00
            caps[14] = 0x04  # USB488.2 interface
            caps[15] = 0x08  # SCPI device (USB488 Table 8, D3; bit meaning unconfirmed, docs/devices.md §2.2)
            return bytes(caps)
        if request == 128:  # USB488 READ_STATUS_BYTE (§4.3.1): reply via interrupt-IN
            self._intr.append(bytes([0x80 | (value & 0x7F), self.status_byte]))
            return bytes([_SUCCESS, value & 0xFF, 0])
        if request == 64:  # INDICATOR_PULSE, not supported (caps byte 4 bit 2 is 0)
            return bytes([_FAILED])
        raise SimStall(f"USBTMC class request {request} unsupported")


# --- the rig's backend registry ---------------------------------------------------------------------------
_BACKENDS: dict[str, FakeUSBBackend] = {}
_BACKENDS_LOCK = threading.Lock()


def get_backend(world: str = "default") -> FakeUSBBackend:
    """The fake pyusb backend of simulated world ``world`` (created empty on first use).

    A rig configuration with ``backend = "sim"`` resolves to this object; simulators attach themselves to
    it (e.g. :func:`labrig.sim.cld101x.ensure_cld101x`).
    """
    if not isinstance(world, str) or not world:
        raise ConfigError(f"world {world!r} must be a non-empty name (e.g. \"default\")")
    with _BACKENDS_LOCK:
        if world not in _BACKENDS:
            _BACKENDS[world] = FakeUSBBackend()
        return _BACKENDS[world]


def drop_backend(world: str) -> None:
    """Forget the backend of ``world`` (tests)."""
    with _BACKENDS_LOCK:
        _BACKENDS.pop(world, None)
