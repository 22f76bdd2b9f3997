"""Simulated PTP cameras on simulated USB buses, as a pyusb backend.

``usb.core.find(backend=SimUSBBackend(...))`` enumerates a root hub per bus
and every plugged camera; each camera is a :class:`PTPResponder` behind the
USB Still Image Capture Device framing (USB-IF, "Still Image Capture Device
Definition" 1.0, sections 4-7), so :mod:`btfkit.rig.ptp.usb` runs against it
exactly as against a camera on a real cable.

What a camera shows pyusb:

* device, configuration, interface and endpoint descriptors shaped like those
  of pyusb's libusb1 backend (USB 2.0 specification, 9.6), high speed, VID
  0x1209 / PID 0x0001 (the pid.codes test pair); string descriptors
  (LANGID 0x0409) over GET_DESCRIPTOR for manufacturer, product and serial;
* one still-image interface (class 6, subclass 1, protocol 1) with bulk-IN
  0x81 and bulk-OUT 0x02 (wMaxPacketSize 512) and interrupt-IN 0x83 (64);
* bulk containers in both directions, host data phases reassembled from
  any split into transfers; camera data phases cut into transfers as a
  device does: a read returns at most what was asked, a transfer ends at a
  short packet, and a container that is an exact multiple of 512 bytes is
  followed by a zero-length packet (ZLP);
* the class requests Cancel 0x64, Device Reset 0x66 and Get Device Status
  0x67 on endpoint 0; anything else stalls, as devices do;
* libusb's errors: a read with nothing to deliver waits out its timeout and
  raises ``USBTimeoutError``; a transfer cut short by the bus bandwidth
  (:class:`~.timing.USBBus`) returns the whole packets that made it, as
  pyusb's libusb1 backend does on a timeout; a vanished device raises
  ``USBError`` with errno ENODEV, a halted endpoint EPIPE.

USB-level faults live in :class:`USBFaults` (``camera.usb_faults``); the
responder's :class:`~.ptp_responder.Faults` work as over PTP/IP, with
``drop_next`` meaning the camera falls off the bus and re-enumerates at a
new address (a firmware crash and reboot: :meth:`SimCamera.replug`).

Thread-safety: each device has its own lock and condition and each bus its
own slot book; a transfer sleeps out its bus time holding neither, so one
camera's slow download never blocks another camera (except through the
shared bus time it models).
"""

from __future__ import annotations

import errno
import itertools
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Sequence

import usb.backend
from usb.core import USBError, USBTimeoutError

from ...errors import ConfigError
from ..ptp.codes import ContainerType, OperationCode as Op, ResponseCode as RC
from ..ptp.container import CONTAINER_HEADER, pack_container
from .ptp_responder import ConnectionDropped, PTPResponder
from .timing import PACKET_SIZE, TimingModel, USBBus

__all__ = ["SimUSBBackend", "SimCamera", "USBFaults", "VENDOR_ID", "PRODUCT_ID", "BULK_IN", "BULK_OUT", "INTERRUPT_IN"]

VENDOR_ID, PRODUCT_ID = 0x1209, 0x0001  # pid.codes: VID for open hardware, PID reserved for tests
HUB_VENDOR_ID, HUB_PRODUCT_ID = 0x1D6B, 0x0002  # a USB 2.0 root hub as Linux presents it
BULK_IN, BULK_OUT, INTERRUPT_IN = 0x81, 0x02, 0x83
INTERRUPT_PACKET = 64
SPEED_HIGH = 3  # usb.util.SPEED_HIGH
POLL_S = 0.05  # longest a blocked read goes without looking at unplug / fault flags
DATA_OUT_OPERATIONS = {Op.SET_DEVICE_PROP_VALUE, 0x100C, 0x100D}  # + SendObjectInfo, SendObject

# libusb error codes (libusb.h) and the errno pyusb's libusb1 backend attaches to them
_LIBUSB = {
    "io": (-1, errno.EIO, "Input/output error"),
    "invalid": (-2, errno.EINVAL, "Invalid parameter"),
    "no_device": (-4, errno.ENODEV, "No such device (it may have been disconnected)"),
    "not_found": (-5, errno.ENOENT, "Entity not found"),
    "busy": (-6, errno.EBUSY, "Resource busy"),
    "timeout": (-7, errno.ETIMEDOUT, "Operation timed out"),
    "overflow": (-8, errno.EOVERFLOW, "Overflow"),
    "pipe": (-9, errno.EPIPE, "Pipe error"),
}


def usb_error(kind: str) -> USBError:
    """The exception pyusb's libusb1 backend raises for libusb error ``kind``."""
    code, err, text = _LIBUSB[kind]
    return (USBTimeoutError if kind == "timeout" else USBError)(text, code, err)


def _deadline(timeout_ms: int) -> float:
    # libusb: a timeout of 0 means wait forever
    return math.inf if not timeout_ms else time.monotonic() + timeout_ms / 1000.0


@dataclass
class USBFaults:
    """USB-level fault switches of one camera (all off by default).

    stall_endpoint: the next bulk transfer on this endpoint (BULK_IN or
        BULK_OUT) stalls it; it stays halted (every transfer on it raises
        EPIPE) until the host clears the halt.
    silent: the camera stops answering: OUT transfers are accepted and
        ignored, IN and interrupt transfers time out.
    unplug_after_bytes: once this many more bulk-IN bytes were delivered, the
        read that would go beyond unplugs the camera (ENODEV mid-download).
    stray_zlp_next: a zero-length packet precedes the next response container.
    omit_zlp: the camera never sends the ZLP after a container that ends on a
        packet boundary (a firmware bug seen in the field), so that container
        and the next one arrive run together in one transfer.
    """

    stall_endpoint: int | None = None
    silent: bool = False
    unplug_after_bytes: int | None = None
    stray_zlp_next: bool = False
    omit_zlp: bool = False


@dataclass
class _Unit:
    """One IN transfer's worth of bytes: a container, or an empty ZLP."""

    data: bytes
    tid: int = 0
    kind: str = "zlp"  # "data", "response" or "zlp"


def _ns(**fields) -> SimpleNamespace:
    return SimpleNamespace(extra_descriptors=[], **fields)


def _endpoint(address: int, attributes: int, max_packet: int, interval: int) -> SimpleNamespace:
    return _ns(bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=attributes,
               wMaxPacketSize=max_packet, bInterval=interval, bRefresh=0, bSynchAddress=0)


def _interface(number: int, cls: int, sub: int, proto: int, endpoints: list) -> SimpleNamespace:
    return _ns(bLength=9, bDescriptorType=4, bInterfaceNumber=number, bAlternateSetting=0,
               bNumEndpoints=len(endpoints), bInterfaceClass=cls, bInterfaceSubClass=sub,
               bInterfaceProtocol=proto, iInterface=0, endpoints=endpoints)


class _SimDevice:
    """One enumeration of a device (a hub, or a camera between plug and unplug): pyusb's device id."""

    def __init__(self, bus: USBBus, address: int, camera: "SimCamera | None", port: int):
        self.bus, self.address, self.camera, self.port = bus, address, camera, port
        self.alive = True
        self.gone = threading.Event()  # set on unplug: wakes transfers sleeping out their bus time
        self.cond = threading.Condition(threading.RLock())
        self.configuration = 1 if camera is None or camera.configured else 0
        self.kernel_driver: set[int] = set()
        self.claimed: dict[int, object] = {}  # interface number -> handle
        self.halted: set[int] = set()
        self.out_buf = bytearray()
        self.awaiting: tuple[int, int, tuple[int, ...]] | None = None  # command waiting for its data phase
        self.units: deque[_Unit] = deque()
        self.unit_offset = 0
        if camera is None:
            self.interfaces = [_interface(0, 9, 0, 0, [_endpoint(0x81, 3, 4, 12)])]
            self.vendor, self.product = HUB_VENDOR_ID, HUB_PRODUCT_ID
            self.strings = {1: "Linux Foundation", 2: "EHCI Host Controller", 3: f"0000:00:{bus.number:02x}.0"}
        else:
            ptp = _interface(camera.interface_number, 6, 1, 1, [
                _endpoint(BULK_IN, 2, PACKET_SIZE, 0), _endpoint(BULK_OUT, 2, PACKET_SIZE, 0),
                _endpoint(INTERRUPT_IN, 3, INTERRUPT_PACKET, 8)])
            vendor = [_interface(n, 0xFF, 0xFF, 0xFF, []) for n in range(camera.interface_number)]
            self.interfaces = vendor + [ptp]
            if camera.kernel_driver:
                self.kernel_driver.add(camera.interface_number)
            self.vendor, self.product = VENDOR_ID, PRODUCT_ID
            r = camera.responder
            self.strings = {1: r.manufacturer, 2: r.model, 3: r.serial}

    # -- descriptors -----------------------------------------------------------

    def device_descriptor(self) -> SimpleNamespace:
        hub = self.camera is None
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=9 if hub else 0, bDeviceSubClass=0,
            bDeviceProtocol=1 if hub else 0, bMaxPacketSize0=64, idVendor=self.vendor, idProduct=self.product,
            bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
            bus=self.bus.number, address=self.address, port_number=None if hub else self.port,
            port_numbers=None if hub else (self.port,), speed=SPEED_HIGH)

    def raw_device_descriptor(self) -> bytes:
        d = self.device_descriptor()
        return struct.pack("<BBHBBBBHHHBBBB", d.bLength, d.bDescriptorType, d.bcdUSB, d.bDeviceClass,
                           d.bDeviceSubClass, d.bDeviceProtocol, d.bMaxPacketSize0, d.idVendor, d.idProduct,
                           d.bcdDevice, d.iManufacturer, d.iProduct, d.iSerialNumber, d.bNumConfigurations)

    def config_descriptor(self) -> SimpleNamespace:
        total = 9 + sum(9 + 7 * len(i.endpoints) for i in self.interfaces)
        return _ns(bLength=9, bDescriptorType=2, wTotalLength=total, bNumInterfaces=len(self.interfaces),
                   bConfigurationValue=1, iConfiguration=0, bmAttributes=0xC0, bMaxPower=1)

    # -- pipes (called with self.cond held) --------------------------------------

    def clear_pipes(self) -> None:
        self.out_buf.clear()
        self.awaiting = None
        self.units.clear()
        self.unit_offset = 0
        self.halted.clear()

    def push(self, unit: _Unit) -> None:
        last = self.units[-1] if self.units else None
        if self.camera.usb_faults.omit_zlp:
            if last is not None and last.kind != "zlp" and len(last.data) % PACKET_SIZE == 0:
                last.data += unit.data  # no short packet ended the transfer: it runs on
            else:
                self.units.append(unit)
            return
        self.units.append(unit)
        if unit.data and len(unit.data) % PACKET_SIZE == 0:
            self.units.append(_Unit(b"", unit.tid))  # a multiple of wMaxPacketSize ends with a ZLP


class _SimHandle:
    def __init__(self, dev: _SimDevice):
        self.dev = dev
        self.closed = False


@dataclass(eq=False)
class SimCamera:
    """A simulated camera as seen from the bus: plug state, faults, and what the host did to it."""

    responder: PTPResponder
    bus: USBBus
    port: int
    interface_number: int = 0  # >0: vendor interfaces come first, as on some cameras
    configured: bool = True  # False: enumerates unconfigured, the host must set configuration 1
    kernel_driver: bool = False  # True: a kernel driver holds the interface until detached
    usb_faults: USBFaults = field(default_factory=USBFaults)
    halts_cleared: list[int] = field(default_factory=list)
    zlps_received: int = 0
    zlps_sent: int = 0
    data_out_log: list[bytes] = field(default_factory=list)
    cancels: list[int] = field(default_factory=list)
    resets: int = 0
    kernel_driver_detached: int = 0
    timeouts_ms: list[int] = field(default_factory=list)  # every bulk / interrupt transfer's timeout
    device: _SimDevice | None = None
    backend: "SimUSBBackend | None" = None

    @property
    def serial(self) -> str:
        return self.responder.serial

    @property
    def address(self) -> int | None:
        return self.device.address if self.device is not None else None

    @property
    def plugged(self) -> bool:
        return self.device is not None

    def unplug(self) -> None:
        self.backend.unplug(self)

    def replug(self) -> None:
        self.backend.replug(self)


class SimUSBBackend(usb.backend.IBackend):
    """A pyusb backend serving simulated cameras (see module doc).

    ``responders`` are plugged in order, ``cameras_per_bus`` to a bus (bus
    1, 2, …), unless :meth:`add_camera` names a bus.  ``timing`` gives the
    buses' bandwidth and, for responders without a timing model of their
    own, the exposure and readout delays.
    """

    def __init__(self, responders: Sequence[PTPResponder] = (), *, cameras_per_bus: int = 4,
                 timing: TimingModel | None = None):
        super().__init__()
        if cameras_per_bus < 1:
            raise ConfigError(f"SimUSBBackend: cameras_per_bus must be >= 1, not {cameras_per_bus}")
        self.timing = TimingModel() if timing is None else timing
        self.cameras_per_bus = cameras_per_bus
        self.cameras: list[SimCamera] = []
        self.buses: dict[int, USBBus] = {}
        self._hubs: dict[int, _SimDevice] = {}
        self._next_address: dict[int, itertools.count] = {}
        self._ports: dict[int, int] = {}
        self._lock = threading.Lock()
        for responder in responders:
            self.add_camera(responder)

    # -- the simulated world -----------------------------------------------------

    def _bus(self, number: int) -> USBBus:
        if number not in self.buses:
            self.buses[number] = bus = USBBus(number, self.timing.bus_bandwidth_Bps)
            self._next_address[number] = itertools.count(2)  # address 1 is the root hub
            self._hubs[number] = _SimDevice(bus, 1, None, 0)
            self._ports[number] = 0
        return self.buses[number]

    def add_camera(self, responder: PTPResponder, bus: int | None = None, **options) -> SimCamera:
        """Plug ``responder`` into ``bus`` (default: the next bus with room); options as :class:`SimCamera`."""
        with self._lock:
            if bus is None:
                bus = len(self.cameras) // self.cameras_per_bus + 1
            if responder.timing is None:
                responder.timing = self.timing
            b = self._bus(bus)
            self._ports[bus] += 1
            camera = SimCamera(responder, b, self._ports[bus], backend=self, **options)
            self.cameras.append(camera)
            self._plug(camera)
            return camera

    def camera(self, serial: str) -> SimCamera:
        for camera in self.cameras:
            if camera.serial == serial:
                return camera
        raise KeyError(serial)

    def _plug(self, camera: SimCamera) -> None:
        address = next(self._next_address[camera.bus.number])
        camera.device = _SimDevice(camera.bus, (address - 2) % 126 + 2, camera, camera.port)

    def unplug(self, camera: SimCamera) -> None:
        """The cable is pulled: the device leaves enumeration, open handles raise ENODEV."""
        with self._lock:
            dev, camera.device = camera.device, None
        if dev is None:
            return
        with dev.cond:
            dev.alive = False
            dev.gone.set()
            dev.cond.notify_all()
        camera.responder.reset_session()  # power lost: the session is over

    def replug(self, camera: SimCamera) -> None:
        """Plugged back in: same serial, a new address on the same bus, no session."""
        self.unplug(camera)
        with self._lock:
            self._plug(camera)

    def close(self) -> None:
        """Unplug every camera: blocked transfers end with ENODEV, nothing enumerates."""
        for camera in list(self.cameras):
            self.unplug(camera)

    # -- enumeration and descriptors --------------------------------------------------

    def enumerate_devices(self):
        with self._lock:
            devices = list(self._hubs.values()) + [c.device for c in self.cameras if c.device is not None]
        return sorted(devices, key=lambda d: (d.bus.number, d.address))

    def get_parent(self, dev):
        return None if dev.camera is None else self._hubs[dev.bus.number]

    def get_device_descriptor(self, dev):
        return dev.device_descriptor()

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise usb_error("not_found")
        return dev.config_descriptor()

    def get_interface_descriptor(self, dev, intf, alt, config):
        if config != 0 or intf >= len(dev.interfaces):
            raise IndexError(f"Invalid interface index {intf}")
        if alt != 0:
            raise IndexError(f"Invalid alternate setting index {alt}")
        return dev.interfaces[intf]

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        endpoints = self.get_interface_descriptor(dev, intf, alt, config).endpoints
        if ep >= len(endpoints):
            raise IndexError(f"Invalid endpoint index {ep}")
        return endpoints[ep]

    # -- handles, configuration, interfaces ---------------------------------------------

    @staticmethod
    def _live(handle: _SimHandle) -> _SimDevice:
        if handle.closed:
            raise usb_error("invalid")
        if not handle.dev.alive:
            raise usb_error("no_device")
        return handle.dev

    def open_device(self, dev):
        if not dev.alive:
            raise usb_error("no_device")
        return _SimHandle(dev)

    def close_device(self, dev_handle):
        dev = dev_handle.dev
        with dev.cond:
            for number, holder in list(dev.claimed.items()):
                if holder is dev_handle:
                    del dev.claimed[number]
        dev_handle.closed = True

    def set_configuration(self, dev_handle, config_value):
        dev = self._live(dev_handle)
        with dev.cond:
            if config_value not in (0, 1):
                raise usb_error("not_found")
            if dev.claimed:
                raise usb_error("busy")
            dev.configuration = config_value

    def get_configuration(self, dev_handle):
        return self._live(dev_handle).configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        self._live(dev_handle)
        if altsetting != 0:
            raise usb_error("not_found")

    def claim_interface(self, dev_handle, intf):
        dev = self._live(dev_handle)
        with dev.cond:
            if dev.configuration == 0 or intf >= len(dev.interfaces):
                raise usb_error("not_found")
            holder = dev.claimed.get(intf)
            if intf in dev.kernel_driver or (holder is not None and holder is not dev_handle):
                raise usb_error("busy")
            dev.claimed[intf] = dev_handle

    def release_interface(self, dev_handle, intf):
        dev = self._live(dev_handle)
        with dev.cond:
            if dev.claimed.get(intf) is not dev_handle:
                raise usb_error("not_found")
            del dev.claimed[intf]

    def is_kernel_driver_active(self, dev_handle, intf):
        return intf in self._live(dev_handle).kernel_driver

    def detach_kernel_driver(self, dev_handle, intf):
        dev = self._live(dev_handle)
        if intf not in dev.kernel_driver:
            raise usb_error("not_found")
        dev.kernel_driver.discard(intf)
        dev.camera.kernel_driver_detached += 1

    def attach_kernel_driver(self, dev_handle, intf):
        dev = self._live(dev_handle)
        if intf in dev.claimed:
            raise usb_error("busy")
        dev.kernel_driver.add(intf)

    def clear_halt(self, dev_handle, ep):
        dev = self._live(dev_handle)
        with dev.cond:
            dev.halted.discard(ep)
            if dev.camera is not None:
                dev.camera.halts_cleared.append(ep)

    def reset_device(self, dev_handle):
        dev = self._live(dev_handle)
        with dev.cond:
            dev.clear_pipes()
            dev.cond.notify_all()
        if dev.camera is not None:
            dev.camera.responder.reset_session()

    # -- bulk and interrupt transfers -------------------------------------------------

    def _camera_endpoint(self, dev: _SimDevice, ep: int, wanted: int) -> "SimCamera":
        if dev.camera is None or ep != wanted:
            raise usb_error("not_found")
        if ep in dev.halted:
            raise usb_error("pipe")
        if dev.camera.usb_faults.stall_endpoint == ep:
            dev.camera.usb_faults.stall_endpoint = None
            dev.halted.add(ep)
            raise usb_error("pipe")
        return dev.camera

    @staticmethod
    def _sleep_until(dev: _SimDevice, end: float) -> None:
        remaining = end - time.monotonic()
        if remaining > 0 and dev.gone.wait(remaining):
            raise usb_error("no_device")

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        dev = self._live(dev_handle)
        payload = bytes(data)
        deadline = _deadline(timeout)
        with dev.cond:
            camera = self._camera_endpoint(dev, ep, BULK_OUT)
            camera.timeouts_ms.append(timeout)
            silent = camera.usb_faults.silent
            booked, end = dev.bus.reserve(len(payload), deadline)
        self._sleep_until(dev, end)
        if not silent:
            self._accept(dev, payload[:booked])
        if booked == 0 and payload:
            raise usb_error("timeout")
        return booked  # a partial count on timeout, as libusb1's backend returns

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        dev = self._live(dev_handle)
        size = len(buff) * buff.itemsize
        deadline = _deadline(timeout)
        unplug = False
        with dev.cond:
            camera = self._camera_endpoint(dev, ep, BULK_IN)
            camera.timeouts_ms.append(timeout)
            while not dev.units or camera.usb_faults.silent:
                if not dev.alive:
                    raise usb_error("no_device")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise usb_error("timeout")
                dev.cond.wait(min(remaining, POLL_S))
            unit = dev.units[0]
            left = len(unit.data) - dev.unit_offset
            if left == 0:  # a zero-length packet: a transfer of its own
                dev.units.popleft()
                camera.zlps_sent += 1
                return 0
            if left > size and size % PACKET_SIZE:
                # the device's next full packet does not fit the buffer: libusb reports overflow
                dev.unit_offset += min(left, -(-size // PACKET_SIZE) * PACKET_SIZE)
                raise usb_error("overflow")
            n = min(left, size)
            budget = camera.usb_faults.unplug_after_bytes
            if budget is not None and n > budget:
                camera.usb_faults.unplug_after_bytes = None  # fires once
                unplug = True
            else:
                if budget is not None:
                    camera.usb_faults.unplug_after_bytes = budget - n
                booked, end = dev.bus.reserve(n, deadline)
                start = dev.unit_offset
                memoryview(buff).cast("B")[:booked] = unit.data[start : start + booked]
                dev.unit_offset += booked
                if dev.unit_offset == len(unit.data):
                    dev.units.popleft()
                    dev.unit_offset = 0
                    if booked < size and dev.units and dev.units[0].kind == "zlp" and len(unit.data) % PACKET_SIZE == 0:
                        dev.units.popleft()  # the ZLP ended this very transfer
                        camera.zlps_sent += 1
        if unplug:
            self.unplug(camera)
            raise usb_error("no_device")
        self._sleep_until(dev, end)
        if booked == 0:
            raise usb_error("timeout")
        return booked

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        dev = self._live(dev_handle)
        deadline = _deadline(timeout)
        with dev.cond:
            camera = self._camera_endpoint(dev, ep, INTERRUPT_IN)
            camera.timeouts_ms.append(timeout)
        while True:
            if not dev.alive:
                raise usb_error("no_device")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise usb_error("timeout")
            if camera.usb_faults.silent:
                if dev.gone.wait(min(remaining, POLL_S)):
                    raise usb_error("no_device")
                continue
            event = camera.responder.next_event(min(remaining, POLL_S))
            if event is None:
                continue
            data = pack_container(ContainerType.EVENT, event.code, event.transaction_id, event.params)
            size = len(buff) * buff.itemsize
            if len(data) > size:
                raise usb_error("overflow")
            memoryview(buff).cast("B")[: len(data)] = data
            return len(data)

    # -- the device side of the bulk pipes ------------------------------------------------

    def _accept(self, dev: _SimDevice, data: bytes) -> None:
        """Host → camera bytes: reassemble containers and run the operations they carry."""
        drop = False
        with dev.cond:
            if not data:
                dev.camera.zlps_received += 1
                return
            dev.out_buf += data
            while len(dev.out_buf) >= CONTAINER_HEADER.size and not drop:
                length, ctype, code, tid = CONTAINER_HEADER.unpack_from(dev.out_buf)
                if length < CONTAINER_HEADER.size:
                    self._protocol_error(dev)
                    return
                if len(dev.out_buf) < length:
                    return
                body = bytes(dev.out_buf[CONTAINER_HEADER.size : length])
                del dev.out_buf[:length]
                if ctype == ContainerType.COMMAND and len(body) % 4 == 0 and len(body) <= 20:
                    params = struct.unpack(f"<{len(body) // 4}I", body)
                    if code in DATA_OUT_OPERATIONS:
                        dev.awaiting = (code, tid, params)
                    else:
                        drop = self._run(dev, code, tid, params, None)
                elif ctype == ContainerType.DATA and dev.awaiting is not None and dev.awaiting[1] == tid:
                    (op, _, params), dev.awaiting = dev.awaiting, None
                    dev.camera.data_out_log.append(body)
                    drop = self._run(dev, op, tid, params, body)
                else:
                    self._protocol_error(dev)
                    return
        if drop:
            self.replug(dev.camera)

    @staticmethod
    def _protocol_error(dev: _SimDevice) -> None:
        # A container that does not parse: the device halts its OUT pipe (as cameras do).
        dev.out_buf.clear()
        dev.awaiting = None
        dev.halted.add(BULK_OUT)

    @staticmethod
    def _run(dev: _SimDevice, code: int, tid: int, params, data_out) -> bool:
        """Run one operation on the responder and queue its IN transfers; True: the camera reboots."""
        camera = dev.camera
        try:
            reply = camera.responder.handle(code, tid, params, data_out)
        except ConnectionDropped:
            return True
        if reply.data is not None:
            announced = len(reply.data) if reply.declared_length is None else reply.declared_length
            total = CONTAINER_HEADER.size + announced
            dev.push(_Unit(CONTAINER_HEADER.pack(total, ContainerType.DATA, code, tid) + reply.data, tid, "data"))
        if camera.usb_faults.stray_zlp_next:
            camera.usb_faults.stray_zlp_next = False
            dev.units.append(_Unit(b"", tid))
        dev.push(_Unit(pack_container(ContainerType.RESPONSE, reply.code, tid, reply.params), tid, "response"))
        dev.cond.notify_all()
        return False

    def _cancel(self, dev: _SimDevice, tid: int) -> None:
        """Cancel Request: stop the transaction's data phase and answer TransactionCancelled."""
        with dev.cond:
            if dev.awaiting is not None and dev.awaiting[1] == tid:
                dev.awaiting = None
                dev.out_buf.clear()
                dev.push(_Unit(pack_container(ContainerType.RESPONSE, RC.TRANSACTION_CANCELLED, tid), tid, "response"))
            kept: deque[_Unit] = deque()
            head_sent = bool(dev.units) and dev.units[0].tid == tid and dev.unit_offset > 0
            for i, unit in enumerate(dev.units):
                if unit.tid != tid:
                    kept.append(unit)
                elif i == 0 and head_sent:
                    # part of the data is on the wire: the transfer ends where it stands
                    if dev.unit_offset % PACKET_SIZE == 0:
                        kept.append(_Unit(b"", tid))
                elif unit.kind == "response":
                    kept.append(_Unit(pack_container(ContainerType.RESPONSE, RC.TRANSACTION_CANCELLED, tid), tid,
                                      "response"))
                # the rest of the transaction's data (and its ZLP) is never sent
            if dev.units and dev.units[0].tid == tid:
                dev.unit_offset = 0
            dev.units = kept
            dev.cond.notify_all()

    # -- endpoint 0 -------------------------------------------------------------------

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        dev = self._live(dev_handle)
        kind, recipient = bmRequestType & 0x60, bmRequestType & 0x1F
        if kind == 0x00 and bRequest == 0x06 and bmRequestType & 0x80:  # GET_DESCRIPTOR
            return self._reply(data, self._descriptor(dev, wValue >> 8, wValue & 0xFF))
        camera = dev.camera
        if kind != 0x20 or recipient != 1 or camera is None or (wIndex & 0xFF) != camera.interface_number:
            raise usb_error("pipe")
        if bRequest == 0x66 and bmRequestType == 0x21:  # Device Reset
            with dev.cond:
                dev.clear_pipes()
                dev.cond.notify_all()
            camera.resets += 1
            camera.responder.device_reset()
            return 0
        if bRequest == 0x67 and bmRequestType == 0xA1:  # Get Device Status
            with dev.cond:
                halted = sorted(dev.halted)
            status = struct.pack(f"<HH{len(halted)}I", 4 + 4 * len(halted), RC.OK, *halted)
            return self._reply(data, status)
        if bRequest == 0x64 and bmRequestType == 0x21:  # Cancel
            payload = bytes(data)
            if len(payload) != 6 or struct.unpack_from("<H", payload)[0] != 0x4001:
                raise usb_error("pipe")
            tid = struct.unpack_from("<I", payload, 2)[0]
            camera.cancels.append(tid)
            self._cancel(dev, tid)
            return 6
        raise usb_error("pipe")  # 0x65 Get Extended Event Data and the rest: not supported

    @staticmethod
    def _descriptor(dev: _SimDevice, dtype: int, index: int) -> bytes:
        if dtype == 1 and index == 0:
            return dev.raw_device_descriptor()
        if dtype == 3:
            if index == 0:
                return bytes([4, 3]) + struct.pack("<H", 0x0409)
            if index in dev.strings:
                text = dev.strings[index].encode("utf-16-le")[:252]
                return bytes([2 + len(text), 3]) + text
        raise usb_error("pipe")

    @staticmethod
    def _reply(buff, payload: bytes) -> int:
        n = min(len(payload), len(buff) * buff.itemsize)
        memoryview(buff).cast("B")[:n] = payload[:n]
        return n
