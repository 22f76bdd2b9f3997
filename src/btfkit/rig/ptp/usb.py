"""PTP over USB: the still-image class (USB-IF "Still Image Capture Device Definition" 1.0) through pyusb.

A camera shows an interface of class 6, subclass 1, protocol 1 with a bulk-IN,
a bulk-OUT and an interrupt-IN endpoint.  A transaction is a command
container on bulk-OUT, optionally one data container (either way), then a
response container on bulk-IN; events arrive as event containers on the
interrupt endpoint (layouts in :mod:`.container`).  Class requests on
endpoint 0 (wIndex = the interface): Cancel 0x64, Device Reset 0x66, Get
Device Status 0x67.

Framing rules followed (from the class definition and libgphoto2's
``camlibs/ptp2/usb.c``):

* a bulk transfer ends at a short packet; a container whose length is an
  exact multiple of wMaxPacketSize is ended by a zero-length packet (ZLP),
  which the sender adds and the receiver consumes; a stray ZLP left over
  before a container is skipped;
* data from the camera is read in 512 KiB transfers (libgphoto2's chunk)
  and handed to the sink as it arrives; the first container header gives
  the total;
* a stalled endpoint (EPIPE) has its halt cleared and the transfer is
  retried once;
* pyusb's libusb1 backend returns the bytes moved so far when a transfer
  times out instead of raising: a read that comes back short by whole
  packets once the deadline has passed is a timeout, and writes add up what
  was written.

Cameras are picked by serial number, never by bus/address: both change when
a camera is re-plugged or reset.
"""

from __future__ import annotations

import errno
import logging
import math
import struct
import threading
import time
from array import array
from dataclasses import dataclass
from typing import Sequence

import usb.core
import usb.util

from ...errors import DeviceError
from .codes import ContainerType
from .container import CONTAINER_HEADER, pack_container, unpack_container
from .errors import CameraNotFoundError, DataPhaseTooLargeError, PTPConnectionError, PTPError, PTPTimeoutError
from .transport import DEFAULT_TIMEOUT_S, DataSink, Event, Response, Transport, as_sink, register_scheme

__all__ = [
    "USBTransport",
    "USBCameraInfo",
    "DeviceStatus",
    "list_usb_cameras",
    "open_usb",
    "STILL_IMAGE_CLASS",
    "READ_CHUNK",
]

log = logging.getLogger(__name__)

STILL_IMAGE_CLASS = (6, 1, 1)  # bInterfaceClass, bInterfaceSubClass, bInterfaceProtocol
READ_CHUNK = 512 * 1024  # libgphoto2's bulk read size
WRITE_CHUNK = 512 * 1024
EVENT_READ = 64
CANCEL_REQUEST, DEVICE_RESET_REQUEST, GET_DEVICE_STATUS_REQUEST = 0x64, 0x66, 0x67
CLASS_OUT, CLASS_IN = 0x21, 0xA1  # class request to the interface, host→device / device→host
CANCEL_CODE = 0x4001  # the Cancel request's data: u16 0x4001, u32 transaction id
_GONE = {errno.ENODEV, errno.EIO, errno.ENOENT, errno.ESHUTDOWN}  # errno values of a device that went away


@dataclass(frozen=True)
class USBCameraInfo:
    """One still-image device on the bus, for ``btfkit rig list``."""

    serial: str
    manufacturer: str
    product: str
    bus: int | None
    address: int | None

    @property
    def url(self) -> str:
        return f"usb:{self.serial}"


@dataclass(frozen=True)
class DeviceStatus:
    """Get Device Status answer: a PTP response code and the endpoints the camera halted."""

    code: int
    params: tuple[int, ...] = ()


def _round_up(n: int, step: int) -> int:
    return -(-n // step) * step


def _still_image_interface(dev):
    """(configuration, interface) of the first still-image interface in any configuration, or None."""
    for cfg in dev:
        for intf in cfg:
            if (intf.bInterfaceClass, intf.bInterfaceSubClass, intf.bInterfaceProtocol) == STILL_IMAGE_CLASS:
                return cfg, intf
    return None


def _string(dev, index: int) -> str:
    try:
        return usb.util.get_string(dev, index) or ""
    except (usb.core.USBError, ValueError, NotImplementedError):
        return ""


def _find_cameras(backend) -> list[tuple[object, str]]:
    """(device, serial) of every still-image device the backend enumerates."""
    try:
        devices = list(usb.core.find(find_all=True, backend=backend))
    except usb.core.NoBackendError:
        raise DeviceError("USB: no libusb backend found (install libusb-1.0, Debian package libusb-1.0-0)") from None
    found = []
    for dev in devices:
        try:
            if _still_image_interface(dev) is None:
                continue
        except (usb.core.USBError, IndexError):
            continue  # unreadable descriptors: not a camera we can talk to
        found.append((dev, _string(dev, dev.iSerialNumber)))
        usb.util.dispose_resources(dev)  # reading strings opened it; do not keep it open
    return found


def list_usb_cameras(backend=None) -> list[USBCameraInfo]:
    """Every still-image (PTP) camera on the USB buses ``backend`` sees (default: libusb)."""
    out = []
    for dev, serial in _find_cameras(backend):
        out.append(USBCameraInfo(serial, _string(dev, dev.iManufacturer), _string(dev, dev.iProduct), dev.bus,
                                 dev.address))
        usb.util.dispose_resources(dev)
    return out


class USBTransport(Transport):
    """The host side of PTP on one USB camera (a ``usb.core.Device``).

    ``timeout`` bounds the control requests of :meth:`reset`,
    :meth:`device_status` and :meth:`cancel`.
    """

    def __init__(self, device, *, timeout: float = 8.0, read_chunk: int = READ_CHUNK):
        self.device = device
        self.timeout = timeout
        self.closed = False
        self._claimed = self._detached = False
        self._pending = b""  # the start of the next IN transfer, read early
        self._cancelled_tid: int | None = None
        self._lock = threading.Lock()  # one transaction at a time
        self._event_lock = threading.Lock()
        self.serial = _string(device, device.iSerialNumber)
        self.bus, self.address = device.bus, device.address
        where = f"USB camera {self.serial or '?'} (bus {self.bus} address {self.address})"
        self.what = where
        try:
            found = _still_image_interface(device)
            if found is None:
                raise PTPConnectionError(f"{where}: no still-image interface (class 6/1/1)")
            cfg, intf = found
            self.interface_number = intf.bInterfaceNumber
            self._bulk_in = self._bulk_out = self._intr_in = None
            for ep in intf:
                kind = usb.util.endpoint_type(ep.bmAttributes)
                inward = usb.util.endpoint_direction(ep.bEndpointAddress) == usb.util.ENDPOINT_IN
                if kind == usb.util.ENDPOINT_TYPE_BULK:
                    if inward:
                        self._bulk_in = ep
                    else:
                        self._bulk_out = ep
                elif kind == usb.util.ENDPOINT_TYPE_INTR and inward:
                    self._intr_in = ep
            if None in (self._bulk_in, self._bulk_out, self._intr_in):
                raise PTPConnectionError(f"{where}: still-image interface lacks a bulk-IN, bulk-OUT or "
                                         "interrupt-IN endpoint")
            self.packet_size = self._bulk_in.wMaxPacketSize
            self.read_chunk = max(_round_up(read_chunk, self.packet_size), self.packet_size)
            self._claim(cfg, intf)
        except usb.core.USBError as exc:
            self.close()
            raise PTPConnectionError(f"{where}: cannot claim the still-image interface: {exc}") from None
        except BaseException:
            self.close()
            raise

    def _claim(self, cfg, intf) -> None:
        dev, number = self.device, self.interface_number
        try:
            if dev.is_kernel_driver_active(number):
                dev.detach_kernel_driver(number)
                self._detached = True
        except NotImplementedError:
            pass  # backends without kernel drivers (other OSes, simulators)
        try:
            active = dev.get_active_configuration().bConfigurationValue
        except usb.core.USBError:
            active = None  # unconfigured
        if active != cfg.bConfigurationValue:
            dev.set_configuration(cfg.bConfigurationValue)
        usb.util.claim_interface(dev, number)
        self._claimed = True
        if intf.bAlternateSetting:
            dev.set_interface_altsetting(number, intf.bAlternateSetting)

    # -- errors and deadlines ----------------------------------------------------------

    def _require_open(self) -> None:
        if self.closed:
            raise PTPConnectionError(f"{self.what}: transport is closed (after close() or an earlier wire error)")

    def _ms(self, deadline: float, doing: str) -> int:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise PTPTimeoutError(f"{self.what}: timed out {doing}")
        return max(1, math.ceil(remaining * 1000))  # 0 would mean "forever" to libusb

    def _wire_error(self, exc: Exception, doing: str) -> PTPConnectionError:
        gone = getattr(exc, "errno", None) in _GONE
        reason = "device gone" if gone else "I/O error"
        return PTPConnectionError(f"{self.what}: {reason} {doing}: {exc}")

    def _transfer(self, ep, call, deadline: float, doing: str):
        """``call(timeout_ms)`` on ``ep``; a stall is cleared and retried once (libgphoto2 does so)."""
        for attempt in range(2):
            ms = self._ms(deadline, doing)
            try:
                return call(ms)
            except usb.core.USBTimeoutError:
                raise PTPTimeoutError(f"{self.what}: timed out {doing}") from None
            except usb.core.USBError as exc:
                if exc.errno != errno.EPIPE or attempt:
                    raise self._wire_error(exc, doing) from None
                log.info("%s: endpoint 0x%02x stalled %s; clearing the halt and retrying once", self.what,
                         ep.bEndpointAddress, doing)
                try:
                    self.device.clear_halt(ep.bEndpointAddress)
                except usb.core.USBError as exc2:
                    raise self._wire_error(exc2, "clearing a halt") from None

    def _read(self, size: int, deadline: float, doing: str) -> bytes:
        buf = usb.util.create_buffer(size)
        n = self._transfer(self._bulk_in, lambda ms: self._bulk_in.read(buf, ms), deadline, doing)
        if 0 < n < size and n % self.packet_size == 0 and time.monotonic() >= deadline:
            # libusb1's partial count on timeout (whole packets, buffer not full, time up)
            raise PTPTimeoutError(f"{self.what}: timed out {doing} ({n} bytes of the transfer arrived)")
        return buf[:n].tobytes()

    def _write(self, data: bytes, deadline: float, doing: str) -> None:
        view = memoryview(data)
        sent = 0
        while True:
            piece = array("B", view[sent : sent + WRITE_CHUNK])
            n = self._transfer(self._bulk_out, lambda ms: self._bulk_out.write(piece, ms), deadline, doing)
            sent += n  # a timed-out write reports what went out: add it up and go on
            if sent >= len(data):
                return

    # -- transactions ----------------------------------------------------------------

    def transact(self, code: int, transaction_id: int, params: Sequence[int] = (), *, data_out: bytes | None = None,
                 data_in: DataSink = None, timeout: float = DEFAULT_TIMEOUT_S, data_limit: int | None = None) -> Response:
        self._require_open()
        if len(params) > 5:
            raise PTPError(f"PTP operation 0x{code:04x}: {len(params)} params, at most 5")
        sink = as_sink(data_in)
        with self._lock:
            deadline = time.monotonic() + timeout
            try:
                self._write(pack_container(ContainerType.COMMAND, code, transaction_id, params), deadline,
                            f"sending operation 0x{code:04x}")
                if data_out is not None:
                    self._send_data(code, transaction_id, bytes(data_out), deadline)
                return self._receive(code, transaction_id, sink, deadline, data_limit)
            except BaseException:
                # A failed wire, a timeout or a failing sink leaves the pipes mid-container:
                # whatever arrives later is out of step, so the transport is given up.
                self._give_up()
                raise
            finally:
                self._cancelled_tid = None

    def _send_data(self, code: int, tid: int, payload: bytes, deadline: float) -> None:
        total = CONTAINER_HEADER.size + len(payload)
        doing = f"sending the data phase of 0x{code:04x}"
        self._write(CONTAINER_HEADER.pack(total, ContainerType.DATA, code, tid) + payload, deadline, doing)
        if total % self._bulk_out.wMaxPacketSize == 0:
            self._write(b"", deadline, doing + " (zero-length packet)")

    def _next_transfer(self, deadline: float, doing: str) -> bytes:
        if self._pending:
            out, self._pending = self._pending, b""
            return out
        while True:
            chunk = self._read(self.read_chunk, deadline, doing)
            if chunk:
                return chunk
            log.debug("%s: skipped a leftover zero-length packet", self.what)

    def _receive(self, code: int, tid: int, sink, deadline: float, limit: int | None = None) -> Response:
        doing = f"waiting for the answer to 0x{code:04x} (transaction {tid})"
        while True:
            first = self._next_transfer(deadline, doing)
            if len(first) < CONTAINER_HEADER.size:
                raise PTPConnectionError(f"{self.what}: {len(first)}-byte transfer is shorter than a container "
                                         f"header ({doing})")
            length, ctype, ccode, ctid = CONTAINER_HEADER.unpack_from(first)
            if ctype == ContainerType.DATA:
                self._receive_data(first, length, ccode, ctid, code, tid, sink, deadline, limit)
            elif ctype == ContainerType.RESPONSE:
                return self._response(first, tid)
            else:
                raise PTPConnectionError(f"{self.what}: container type {ctype} (code 0x{ccode:04x}) {doing}")

    def _receive_data(self, first: bytes, length: int, ccode: int, ctid: int, code: int, tid: int, sink,
                      deadline: float, limit: int | None = None) -> None:
        if ctid != tid or ccode != code:
            raise PTPConnectionError(f"{self.what}: data container for 0x{ccode:04x} transaction {ctid}, "
                                     f"expected 0x{code:04x} transaction {tid}")
        if length < CONTAINER_HEADER.size:
            raise PTPConnectionError(f"{self.what}: data container header says length {length}")
        total = length - CONTAINER_HEADER.size
        if limit is not None and total > limit and length != 0xFFFFFFFF:
            raise DataPhaseTooLargeError(f"{self.what}: data phase of transaction {tid} announces {total} bytes, "
                                         f"more than the {limit} this operation may bring")
        body = first[CONTAINER_HEADER.size : length]
        self._pending = first[length:]  # only if the camera ran containers together
        got = len(body)
        if body and sink is not None:
            sink(body)
        last, asked = len(first), self.read_chunk
        doing = f"reading the data phase of transaction {tid}"
        while got < total:
            if last < asked:  # a short packet or ZLP ended the transfer early
                if self._cancelled_tid == tid:
                    return  # cancelled: the camera stopped sending; the response follows
                raise PTPConnectionError(f"{self.what}: data phase of transaction {tid} ended after {got} of {total} "
                                         "announced bytes")
            asked = min(self.read_chunk, _round_up(total - got, self.packet_size))
            piece = self._read(asked, deadline, doing)
            last = len(piece)
            use = piece[: total - got]
            if len(piece) > len(use):
                self._pending = piece[len(use):]
            got += len(use)
            if limit is not None and got > limit:  # a length of all ones: "4 GiB or more"
                raise DataPhaseTooLargeError(f"{self.what}: data phase of transaction {tid}: more than the {limit} "
                                             "bytes this operation may bring")
            if use and sink is not None:
                sink(use)
        if length % self.packet_size == 0 and last == asked and not self._pending:
            # The transfer filled its buffer exactly, so the camera's ZLP is still to come;
            # should it not send one, this read picks up the next container instead.
            self._pending = self._read(self.read_chunk, deadline, doing + " (zero-length packet)")

    def _response(self, chunk: bytes, tid: int) -> Response:
        try:
            c = unpack_container(chunk)
        except DeviceError as exc:
            raise PTPConnectionError(f"{self.what}: bad response container: {exc}") from None
        if c.transaction_id != tid:
            raise PTPConnectionError(f"{self.what}: response for transaction {c.transaction_id}, expected {tid}")
        return Response(c.code, c.transaction_id, c.params)

    # -- events ------------------------------------------------------------------------

    def read_event(self, timeout: float) -> Event | None:
        self._require_open()
        deadline = time.monotonic() + timeout
        size = _round_up(EVENT_READ, self._intr_in.wMaxPacketSize)
        with self._event_lock:
            data = b""
            while True:
                buf = usb.util.create_buffer(size)
                try:
                    n = self._transfer(self._intr_in, lambda ms: self._intr_in.read(buf, ms), deadline,
                                       "waiting for an event")
                except PTPTimeoutError:
                    return None  # nothing consumed: the wire stays usable
                except PTPConnectionError:
                    self.close()
                    raise
                data += buf[:n].tobytes()
                if len(data) >= CONTAINER_HEADER.size and len(data) >= CONTAINER_HEADER.unpack_from(data)[0]:
                    break
                if n % self._intr_in.wMaxPacketSize:
                    break  # short packet: the container is as long as it will get
            try:
                c = unpack_container(data)
                if c.type != ContainerType.EVENT:
                    raise DeviceError(f"container type {int(c.type)} on the interrupt endpoint")
            except DeviceError as exc:
                self.close()
                raise PTPConnectionError(f"{self.what}: bad event: {exc}") from None
            return Event(c.code, c.transaction_id, c.params)

    # -- class requests on endpoint 0 -----------------------------------------------------

    def _control(self, request_type: int, request: int, data_or_length, doing: str):
        self._require_open()
        try:
            return self.device.ctrl_transfer(request_type, request, 0, self.interface_number, data_or_length,
                                             max(1, math.ceil(self.timeout * 1000)))
        except usb.core.USBTimeoutError:
            raise PTPTimeoutError(f"{self.what}: timed out on {doing}") from None
        except usb.core.USBError as exc:
            if exc.errno == errno.EPIPE:
                raise PTPError(f"{self.what}: camera refused {doing} (stall)") from None
            self.close()
            raise self._wire_error(exc, doing) from None

    def reset(self) -> None:
        """Device Reset (class request 0x66): the camera ends its session and clears its pipes."""
        self._control(CLASS_OUT, DEVICE_RESET_REQUEST, None, "Device Reset")
        self._pending = b""

    def device_status(self) -> DeviceStatus:
        """Get Device Status (class request 0x67): response code and halted endpoints."""
        data = self._control(CLASS_IN, GET_DEVICE_STATUS_REQUEST, 64, "Get Device Status").tobytes()
        if len(data) < 4:
            raise PTPConnectionError(f"{self.what}: Get Device Status answered {len(data)} bytes, needs 4")
        length, code = struct.unpack_from("<HH", data)
        n = (min(length, len(data)) - 4) // 4
        return DeviceStatus(code, struct.unpack_from(f"<{n}I", data, 4) if n > 0 else ())

    def cancel(self, transaction_id: int) -> None:
        """Cancel Request (0x64) for ``transaction_id``; may be called from a data sink or another thread.

        The running :meth:`transact` then returns the camera's response
        (TransactionCancelled) instead of failing on the shortened data phase.
        """
        self._cancelled_tid = transaction_id
        self._control(CLASS_OUT, CANCEL_REQUEST, struct.pack("<HI", CANCEL_CODE, transaction_id), "Cancel")

    def _give_up(self) -> None:
        """Close after a failed transaction, first resetting the camera (best effort).

        Device Reset empties the camera's pipes and ends its session, so the
        next transport on this camera starts in step, as a new PTP/IP
        connection would; on a vanished device it simply fails.
        """
        if not self.closed:
            try:
                self.device.ctrl_transfer(CLASS_OUT, DEVICE_RESET_REQUEST, 0, self.interface_number, None,
                                          max(1, math.ceil(min(self.timeout, 1.0) * 1000)))
            except (usb.core.USBError, NotImplementedError, ValueError):
                pass
        self.close()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        dev = self.device
        try:
            if self._claimed:
                usb.util.release_interface(dev, self.interface_number)
            if self._detached:
                dev.attach_kernel_driver(self.interface_number)
        except (usb.core.USBError, NotImplementedError):
            pass  # a vanished device cannot be released: nothing to undo
        finally:
            try:
                usb.util.dispose_resources(dev)
            except usb.core.USBError:
                pass


def open_usb(url: str, timeout: float = 8.0, backend=None, **options) -> USBTransport:
    """``usb:SERIAL`` (or ``usb:`` for the only camera) on ``backend`` (default: pyusb's libusb lookup)."""
    serial = url.split(":", 1)[1] if ":" in url else ""
    serial = serial[2:] if serial.startswith("//") else serial
    cameras = _find_cameras(backend)
    serials = ", ".join(s or "(none)" for _, s in cameras) or "none"
    if serial:
        matches = [dev for dev, s in cameras if s == serial]
        if not matches:
            raise CameraNotFoundError(f"camera address {url!r}: no USB camera with serial number {serial!r} "
                                      f"(found: {serials})")
        if len(matches) > 1:
            raise DeviceError(f"camera address {url!r}: {len(matches)} USB cameras have serial number {serial!r}")
    else:
        matches = [dev for dev, _ in cameras]
        if len(matches) != 1:
            raise DeviceError(f"camera address {url!r}: {len(matches)} USB cameras found ({serials}); "
                              "name one as usb:SERIAL")
    return USBTransport(matches[0], timeout=timeout, **options)


register_scheme("usb", open_usb)
