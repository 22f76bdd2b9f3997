"""A simulated PTP camera: the responder (device) side, independent of the wire.

:meth:`PTPResponder.handle` takes one operation (code, transaction id,
params, optional host → camera data) and returns a :class:`Reply` (response
code, params, optional camera → host data); :meth:`PTPResponder.next_event`
hands out queued events.  A wire simulator (the PTP/IP server, the pyusb
backend) only moves these over its framing.

Behaviour follows ISO 15740: operations other than GetDeviceInfo and
OpenSession need an open session; InitiateCapture answers OK at once and a
worker calls ``render(exposure_s, iso) -> bytes``, stores the object and
queues ObjectAdded(handle) then CaptureComplete, both carrying the
InitiateCapture's transaction id.  With a :class:`~.timing.TimingModel` the
worker first waits the exposure plus the readout time.  :meth:`device_reset`
is what a camera does on the USB class request Device Reset: the session
ends, undelivered events are dropped, and a DeviceReset event is queued.

:class:`Faults` switches make it misbehave the ways cameras do; see
docs/ptp.md for what the client does about each.
"""

from __future__ import annotations

import datetime
import logging
import queue
import random
import threading
from dataclasses import dataclass
from typing import Callable, Sequence

from ..ptp.codes import DataType, DevicePropCode, EventCode, ObjectFormat, OperationCode as Op, PropForm, ResponseCode as RC
from ..ptp.container import DatasetReader, DatasetWriter, DeviceInfo, DevicePropDesc, ObjectInfo, StorageInfo, decode_value, encode_value
from ..ptp.transport import Event
from ...errors import DeviceError
from .timing import TimingModel

_log = logging.getLogger(__name__)

__all__ = ["PTPResponder", "Reply", "Faults", "ConnectionDropped", "STORAGE_ID"]

STORAGE_ID = 0x00010001
ALL = 0xFFFFFFFF
_EPOCH = datetime.datetime(2024, 1, 1)  # capture dates count from here: deterministic


class ConnectionDropped(Exception):
    """Raised by :meth:`PTPResponder.handle` when the ``drop`` fault fires: close the wire."""


@dataclass
class Reply:
    code: int
    params: tuple[int, ...] = ()
    data: bytes | None = None
    declared_length: int | None = None  # announced data length, when the fault lies about it


@dataclass
class Faults:
    """Fault-injection switches (all off by default).

    busy_next: the next N operations answer DeviceBusy.
    capture_without_object: InitiateCapture answers OK but no event ever follows.
    truncate_next_object: the next GetObject announces the full length and stops halfway.
    corrupt_next_object: the next GetObject serves the full length with bytes flipped (seeded).
    store_full: InitiateCapture answers StoreFull; StorageInfo shows no free space.
    drop_next: the next operation closes the connection(s) without an answer.
    """

    busy_next: int = 0
    capture_without_object: bool = False
    truncate_next_object: bool = False
    corrupt_next_object: bool = False
    store_full: bool = False
    drop_next: bool = False


def _default_props() -> dict[int, DevicePropDesc]:
    return {
        DevicePropCode.EXPOSURE_TIME: DevicePropDesc(
            DevicePropCode.EXPOSURE_TIME, DataType.UINT32, 1, 100, 100, PropForm.RANGE, range=(1, 300_000, 1)),
        DevicePropCode.EXPOSURE_INDEX: DevicePropDesc(
            DevicePropCode.EXPOSURE_INDEX, DataType.UINT16, 1, 100, 100, PropForm.ENUMERATION,
            values=[100, 200, 400, 800, 1600, 3200, 6400]),
        DevicePropCode.FNUMBER: DevicePropDesc(
            DevicePropCode.FNUMBER, DataType.UINT16, 1, 800, 800, PropForm.ENUMERATION,
            values=[280, 400, 560, 800, 1100, 1600, 2200]),
    }


class PTPResponder:
    """The device side of a simulated camera (thread-safe)."""

    OPERATIONS = (Op.GET_DEVICE_INFO, Op.OPEN_SESSION, Op.CLOSE_SESSION, Op.GET_STORAGE_IDS, Op.GET_STORAGE_INFO,
                  Op.GET_OBJECT_HANDLES, Op.GET_OBJECT_INFO, Op.GET_OBJECT, Op.DELETE_OBJECT, Op.INITIATE_CAPTURE,
                  Op.GET_DEVICE_PROP_DESC, Op.GET_DEVICE_PROP_VALUE, Op.SET_DEVICE_PROP_VALUE, Op.GET_PARTIAL_OBJECT)

    def __init__(self, render: Callable[[float, int], bytes], *, serial: str = "SIM00001",
                 manufacturer: str = "btfkit", model: str = "btfkit simulated dome camera",
                 capacity_bytes: int = 1 << 30, seed: int = 0, event_delay_s: float = 0.0,
                 timing: TimingModel | None = None):
        for vendor in ("canon", "nikon", "fuji", "leica"):
            # libgphoto2 switches to vendor code paths on these names
            if vendor in manufacturer.lower() or vendor in model.lower():
                raise DeviceError(f"simulated camera: manufacturer/model must not name a vendor ({vendor!r})")
        self.render = render
        self.serial = serial
        self.manufacturer = manufacturer
        self.model = model
        self.capacity_bytes = capacity_bytes
        self.seed = seed
        self.event_delay_s = event_delay_s
        self.timing = timing
        self.faults = Faults()
        self.props = _default_props()
        self.objects: dict[int, tuple[ObjectInfo, bytes]] = {}
        self.session_id: int | None = None
        self.operations_log: list[tuple[int, int, tuple[int, ...]]] = []  # (code, tid, params) as received
        self.rendered: list[bytes] = []  # every object render() produced, in order
        self.render_errors: list[BaseException] = []
        self._events: queue.Queue[Event] = queue.Queue()
        self._lock = threading.RLock()
        self._next_handle = 1
        self._workers: list[threading.Thread] = []

    # -- public surface for wires and tests ----------------------------------

    def device_info(self) -> DeviceInfo:
        return DeviceInfo(
            standard_version=100, vendor_extension_id=0, vendor_extension_version=0, vendor_extension_desc="",
            functional_mode=0, operations_supported=[int(o) for o in self.OPERATIONS],
            events_supported=[EventCode.OBJECT_ADDED, EventCode.STORE_FULL, EventCode.DEVICE_RESET,
                              EventCode.CAPTURE_COMPLETE],
            device_properties_supported=[int(c) for c in self.props], capture_formats=[ObjectFormat.TIFF_EP],
            image_formats=[ObjectFormat.TIFF_EP], manufacturer=self.manufacturer, model=self.model,
            device_version="1.0", serial_number=self.serial)

    def next_event(self, timeout: float) -> Event | None:
        try:
            return self._events.get(timeout=timeout)
        except queue.Empty:
            return None

    def queue_event(self, code: int, tid: int = 0, params: Sequence[int] = ()) -> None:
        self._events.put(Event(int(code), tid, tuple(params)))

    def requeue_event(self, event: Event) -> None:
        """Put back, first in line, an event a wire took but could not deliver (its connection died)."""
        with self._events.mutex:
            self._events.queue.appendleft(event)
            self._events.unfinished_tasks += 1
            self._events.not_empty.notify()

    def reset_session(self) -> None:
        """The wire went away: the session ends and undelivered events are dropped."""
        with self._lock:
            self.session_id = None
            while not self._events.empty():
                self._events.get_nowait()

    def device_reset(self) -> None:
        """USB Device Reset (class request 0x66): end the session, then queue DeviceReset 0x400B.

        The card keeps its objects, as a camera's does.
        """
        with self._lock:
            self.reset_session()
            self.queue_event(EventCode.DEVICE_RESET)

    def wait_idle(self, timeout: float = 5.0) -> None:
        """Wait for pending capture workers (tests)."""
        for worker in list(self._workers):
            worker.join(timeout)

    def prop_value(self, code: int):
        return self.props[code].current

    # -- operations ------------------------------------------------------------

    def handle(self, code: int, tid: int, params: Sequence[int], data_out: bytes | None = None) -> Reply:
        with self._lock:
            self.operations_log.append((code, tid, tuple(params)))
            if self.faults.drop_next:
                self.faults.drop_next = False
                self.session_id = None
                raise ConnectionDropped()
            if self.faults.busy_next > 0:
                self.faults.busy_next -= 1
                return Reply(RC.DEVICE_BUSY)
            method = self._HANDLERS.get(code)
            if method is None:
                return Reply(RC.OPERATION_NOT_SUPPORTED)
            if code not in (Op.GET_DEVICE_INFO, Op.OPEN_SESSION) and self.session_id is None:
                return Reply(RC.SESSION_NOT_OPEN)
            p = tuple(params) + (0,) * (5 - len(params))
            return method(self, tid, p, data_out)

    def _get_device_info(self, tid, p, data):
        return Reply(RC.OK, data=self.device_info().encode())

    def _open_session(self, tid, p, data):
        if p[0] == 0:
            return Reply(RC.INVALID_PARAMETER)
        if self.session_id is not None:
            return Reply(RC.SESSION_ALREADY_OPEN, (self.session_id,))
        self.session_id = p[0]
        return Reply(RC.OK)

    def _close_session(self, tid, p, data):
        self.session_id = None
        return Reply(RC.OK)

    def _get_storage_ids(self, tid, p, data):
        return Reply(RC.OK, data=DatasetWriter().array("I", [STORAGE_ID]).bytes())

    def _get_storage_info(self, tid, p, data):
        if p[0] != STORAGE_ID:
            return Reply(RC.INVALID_STORAGE_ID)
        used = sum(len(blob) for _, blob in self.objects.values())
        free = 0 if self.faults.store_full else max(self.capacity_bytes - used, 0)
        info = StorageInfo(max_capacity=self.capacity_bytes, free_space_bytes=free,
                           free_space_images=0 if self.faults.store_full else 0xFFFFFFFF,
                           storage_description="simulated card", volume_label=self.serial)
        return Reply(RC.OK, data=info.encode())

    def _get_object_handles(self, tid, p, data):
        if p[0] not in (ALL, STORAGE_ID):
            return Reply(RC.INVALID_STORAGE_ID)
        handles = [h for h, (info, _) in sorted(self.objects.items()) if p[1] in (0, info.object_format)]
        return Reply(RC.OK, data=DatasetWriter().array("I", handles).bytes())

    def _get_object_info(self, tid, p, data):
        if p[0] not in self.objects:
            return Reply(RC.INVALID_OBJECT_HANDLE)
        return Reply(RC.OK, data=self.objects[p[0]][0].encode())

    def _get_object(self, tid, p, data):
        if p[0] not in self.objects:
            return Reply(RC.INVALID_OBJECT_HANDLE)
        blob = self.objects[p[0]][1]
        if self.faults.truncate_next_object:
            self.faults.truncate_next_object = False
            return Reply(RC.OK, data=blob[: len(blob) // 2], declared_length=len(blob))
        if self.faults.corrupt_next_object:
            self.faults.corrupt_next_object = False
            return Reply(RC.OK, data=self.corrupted(blob, p[0]))
        return Reply(RC.OK, data=blob)

    def corrupted(self, blob: bytes, handle: int) -> bytes:
        """``blob`` with 16 seeded byte positions inverted (what corrupt_next_object serves)."""
        rng = random.Random(self.seed * 1_000_003 + handle)
        out = bytearray(blob)
        for pos in rng.sample(range(len(out)), min(16, len(out))):
            out[pos] ^= 0xFF
        return bytes(out)

    def _get_partial_object(self, tid, p, data):
        if p[0] not in self.objects:
            return Reply(RC.INVALID_OBJECT_HANDLE)
        piece = self.objects[p[0]][1][p[1] : p[1] + p[2]]
        return Reply(RC.OK, (len(piece),), data=piece)

    def _delete_object(self, tid, p, data):
        if p[0] == ALL:
            self.objects.clear()
        elif self.objects.pop(p[0], None) is None:
            return Reply(RC.INVALID_OBJECT_HANDLE)
        return Reply(RC.OK)

    def _get_device_prop_desc(self, tid, p, data):
        desc = self.props.get(p[0])
        if desc is None:
            return Reply(RC.DEVICE_PROP_NOT_SUPPORTED)
        return Reply(RC.OK, data=desc.encode())

    def _get_device_prop_value(self, tid, p, data):
        desc = self.props.get(p[0])
        if desc is None:
            return Reply(RC.DEVICE_PROP_NOT_SUPPORTED)
        w = DatasetWriter()
        encode_value(w, desc.data_type, desc.current)
        return Reply(RC.OK, data=w.bytes())

    def _set_device_prop_value(self, tid, p, data):
        desc = self.props.get(p[0])
        if desc is None:
            return Reply(RC.DEVICE_PROP_NOT_SUPPORTED)
        if data is None:
            return Reply(RC.INVALID_PARAMETER)
        try:
            value = decode_value(DatasetReader(data, "DevicePropValue"), desc.data_type, "value")
        except DeviceError:
            return Reply(RC.INVALID_DEVICE_PROP_FORMAT)
        if not desc.allows(value):
            return Reply(RC.INVALID_DEVICE_PROP_VALUE)
        desc.current = value
        return Reply(RC.OK)

    def _initiate_capture(self, tid, p, data):
        if self.faults.store_full:
            return Reply(RC.STORE_FULL)
        if self.faults.capture_without_object:
            return Reply(RC.OK)
        exposure_s = self.props[DevicePropCode.EXPOSURE_TIME].current * 1e-4
        iso = self.props[DevicePropCode.EXPOSURE_INDEX].current
        worker = threading.Thread(target=self._capture, args=(tid, exposure_s, iso), daemon=True,
                                  name=f"ptp-sim-capture-{self.serial}")
        self._workers = [w for w in self._workers if w.is_alive()] + [worker]
        worker.start()
        return Reply(RC.OK)

    def _capture(self, tid: int, exposure_s: float, iso: int) -> None:
        # Runs after the OK went out, as a camera exposes and writes the file.
        delay = self.event_delay_s + (self.timing.capture_delay(exposure_s) if self.timing is not None else 0.0)
        if delay > 0:
            threading.Event().wait(delay)
        try:
            blob = bytes(self.render(exposure_s, iso))
        except BaseException as exc:  # a broken render must not kill the wire
            # ...but it is said, as a camera whose write failed ends the capture with no object
            self.render_errors.append(exc)
            _log.error("simulated camera %s: rendering the frame failed (%s: %s); the capture made no object",
                       self.serial, type(exc).__name__, exc)
            self.queue_event(EventCode.CAPTURE_COMPLETE, tid)
            return
        with self._lock:
            handle = self._next_handle
            self._next_handle += 1
            stamp = (_EPOCH + datetime.timedelta(seconds=handle)).strftime("%Y%m%dT%H%M%S")
            info = ObjectInfo(storage_id=STORAGE_ID, object_format=ObjectFormat.TIFF_EP,
                              compressed_size=min(len(blob), ALL), parent_object=0, sequence_number=0,
                              filename=f"BTF{handle:05d}.DNG", capture_date=stamp, modification_date=stamp)
            self.objects[handle] = (info, blob)
            self.rendered.append(blob)
        self.queue_event(EventCode.OBJECT_ADDED, tid, (handle,))
        self.queue_event(EventCode.CAPTURE_COMPLETE, tid)

    _HANDLERS = {
        Op.GET_DEVICE_INFO: _get_device_info,
        Op.OPEN_SESSION: _open_session,
        Op.CLOSE_SESSION: _close_session,
        Op.GET_STORAGE_IDS: _get_storage_ids,
        Op.GET_STORAGE_INFO: _get_storage_info,
        Op.GET_OBJECT_HANDLES: _get_object_handles,
        Op.GET_OBJECT_INFO: _get_object_info,
        Op.GET_OBJECT: _get_object,
        Op.GET_PARTIAL_OBJECT: _get_partial_object,
        Op.DELETE_OBJECT: _delete_object,
        Op.GET_DEVICE_PROP_DESC: _get_device_prop_desc,
        Op.GET_DEVICE_PROP_VALUE: _get_device_prop_value,
        Op.SET_DEVICE_PROP_VALUE: _set_device_prop_value,
        Op.INITIATE_CAPTURE: _initiate_capture,
    }
