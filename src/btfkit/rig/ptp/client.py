"""``PTPCamera``: a PTP session client (ISO 15740 sections 9-10) on any transport.

It numbers transactions (OpenSession with id 0 as libgphoto2 does, then
1, 2, … within the session; 0 again outside one), turns response codes
into exceptions (:mod:`.errors`), retries DeviceBusy with exponential
backoff up to a limit, decodes datasets, and converts the three exposure
properties between PTP units and SI:

* ExposureTime 0x500D: u32 in units of 0.1 ms (ISO 15740, 13.5.9)
* ExposureIndex 0x500F: u16 ISO speed (13.5.11)
* FNumber 0x5007: u16, f-number × 100 (13.5.7)
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Iterable, Sequence

from ...errors import DeviceError
from .codes import DataType, DevicePropCode, EventCode, ObjectFormat, OperationCode as Op, ResponseCode
from .container import DatasetReader, DatasetWriter, DeviceInfo, DevicePropDesc, ObjectInfo, StorageInfo, decode_value, encode_value
from .errors import (DeviceBusyError, NoCaptureError, ObjectSizeError, PTPConnectionError, PTPTimeoutError, SessionAlreadyOpenError,
                     StoreFullError, WaitCancelledError, DataPhaseTooLargeError, error_for_response)
from .transport import DEFAULT_TIMEOUT_S, DataSink, Event, Response, Transport, as_sink

__all__ = [
    "PTPCamera",
    "exposure_to_ptp",
    "exposure_from_ptp",
    "fnumber_to_ptp",
    "fnumber_from_ptp",
    "PROP_TYPES",
]

log = logging.getLogger(__name__)

EXPOSURE_UNIT_S = 1e-4
PROP_TYPES = {
    DevicePropCode.EXPOSURE_TIME: DataType.UINT32,
    DevicePropCode.EXPOSURE_INDEX: DataType.UINT16,
    DevicePropCode.FNUMBER: DataType.UINT16,
}
ALL_STORAGES = 0xFFFFFFFF
#: Datasets (DeviceInfo, ObjectInfo, property descriptions, handle lists) are small:
#: a data phase announcing more is refused before it is read.
MAX_DATASET_BYTES = 16 << 20
#: The largest object GetObject brings when ObjectInfo cannot say (all ones: 4 GiB or more).
MAX_OBJECT_BYTES = 2 << 30
CANCEL_POLL_S = 0.2  # how often an event wait looks at ``PTPCamera.cancel`` (a timed-out event read consumes nothing)


def exposure_to_ptp(seconds: float) -> int:
    """ExposureTime value (0.1 ms units, nearest) for ``seconds``; DeviceError if not representable."""
    if not math.isfinite(seconds) or seconds <= 0:
        raise DeviceError(f"ExposureTime: {seconds!r} s is not a positive finite time")
    units = round(seconds / EXPOSURE_UNIT_S)
    if not 1 <= units <= 0xFFFFFFFF:
        raise DeviceError(f"ExposureTime: {seconds:g} s is outside 0.1 ms … {0xFFFFFFFF * EXPOSURE_UNIT_S:g} s")
    return units


def exposure_from_ptp(value: int) -> float:
    return value * EXPOSURE_UNIT_S


def fnumber_to_ptp(f: float) -> int:
    """FNumber value (f × 100, nearest) for f-number ``f``."""
    if not math.isfinite(f) or f <= 0:
        raise DeviceError(f"FNumber: f/{f!r} is not a positive finite f-number")
    value = round(f * 100)
    if not 1 <= value <= 0xFFFF:
        raise DeviceError(f"FNumber: f/{f:g} is outside f/0.01 … f/655.35")
    return value


def fnumber_from_ptp(value: int) -> float:
    return value / 100.0


class PTPCamera:
    """A PTP session with one camera over ``transport``.

    ``busy_retries`` DeviceBusy answers are retried per operation, the k-th
    after ``busy_backoff_s · 2**k`` seconds (capped at ``busy_backoff_max_s``).
    ``cancel``: once set, a wait for an event (a capture: up to the exposure
    plus ``capture``'s timeout) gives up within :data:`CANCEL_POLL_S` with
    :class:`~.errors.WaitCancelledError`, so that a stopping process does
    not wait out a long exposure.  A data phase is capped before it is read:
    at ``max_dataset_bytes`` for datasets, at the object's size from
    ObjectInfo (or ``max_object_bytes``) for GetObject
    (:class:`~.errors.DataPhaseTooLargeError`).
    """

    def __init__(self, transport: Transport, *, timeout: float = DEFAULT_TIMEOUT_S, busy_retries: int = 8,
                 busy_backoff_s: float = 0.05, busy_backoff_max_s: float = 2.0,
                 cancel: threading.Event | None = None, max_object_bytes: int = MAX_OBJECT_BYTES,
                 max_dataset_bytes: int = MAX_DATASET_BYTES):
        self.cancel = cancel if cancel is not None else threading.Event()
        self.max_object_bytes = max_object_bytes
        self.max_dataset_bytes = max_dataset_bytes
        self.transport = transport
        self.timeout = timeout
        self.busy_retries = busy_retries
        self.busy_backoff_s = busy_backoff_s
        self.busy_backoff_max_s = busy_backoff_max_s
        self.session_id: int | None = None
        self._next_tid = 0

    # -- transactions --------------------------------------------------------

    def _tid(self) -> int:
        if self.session_id is None:
            return 0
        tid = self._next_tid
        self._next_tid = tid + 1 if tid < 0xFFFFFFFE else 1
        return tid

    def _once(self, code: int, params: Sequence[int], data_out, data_in, timeout, tid=None, data_limit=None) -> Response:
        tid = self._tid() if tid is None else tid
        response = self.transport.transact(code, tid, params, data_out=data_out, data_in=data_in, timeout=timeout,
                                           data_limit=self.max_dataset_bytes if data_limit is None else data_limit)
        if response.code != ResponseCode.OK:
            raise error_for_response(response.code, code)
        return response

    def transact(self, code: int, params: Sequence[int] = (), *, data_out: bytes | None = None,
                 data_in: DataSink = None, timeout: float | None = None, data_limit: int | None = None) -> Response:
        """Run one operation, retrying DeviceBusy; raise on any response but OK.
        ``data_limit``: the most bytes its data phase may bring (default: ``max_dataset_bytes``)."""
        timeout = self.timeout if timeout is None else timeout
        for attempt in range(self.busy_retries + 1):
            try:
                return self._once(code, params, data_out, data_in, timeout, data_limit=data_limit)
            except DeviceBusyError as exc:
                if attempt == self.busy_retries:
                    raise DeviceBusyError(f"{exc} (still busy after {self.busy_retries} retries)", exc.code, code) from None
                delay = min(self.busy_backoff_s * 2**attempt, self.busy_backoff_max_s)
                log.info("camera busy on 0x%04x, retry %d in %.3f s", code, attempt + 1, delay)
                time.sleep(delay)

    def _data(self, code: int, params: Sequence[int] = (), timeout: float | None = None) -> bytes:
        parts: list[bytes] = []
        self.transact(code, params, data_in=parts.append, timeout=timeout)
        return b"".join(parts)

    # -- session -------------------------------------------------------------

    def get_device_info(self) -> DeviceInfo:
        return DeviceInfo.decode(self._data(Op.GET_DEVICE_INFO))

    def open_session(self, session_id: int = 1) -> None:
        """OpenSession with transaction id 0; SessionAlreadyOpened counts as success."""
        if session_id == 0:
            raise DeviceError("PTP session id 0 is reserved")
        for attempt in range(self.busy_retries + 1):
            try:
                self._once(Op.OPEN_SESSION, (session_id,), None, None, self.timeout, tid=0)
                break
            except SessionAlreadyOpenError:
                break
            except DeviceBusyError:
                if attempt == self.busy_retries:
                    raise
                time.sleep(min(self.busy_backoff_s * 2**attempt, self.busy_backoff_max_s))
        self.session_id = session_id
        self._next_tid = 1

    def close_session(self) -> None:
        if self.session_id is None:
            return
        try:
            self.transact(Op.CLOSE_SESSION)
        finally:
            self.session_id = None
            self._next_tid = 0

    def close(self) -> None:
        """Close the session if one is open (best effort), then the transport."""
        try:
            if self.session_id is not None and not getattr(self.transport, "closed", False):
                self.close_session()
        except DeviceError:
            pass
        finally:
            self.session_id = None
            self.transport.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- storage and objects -------------------------------------------------

    def get_storage_ids(self) -> list[int]:
        return DatasetReader(self._data(Op.GET_STORAGE_IDS), "StorageIDs").array("I", "StorageIDs")

    def get_storage_info(self, storage_id: int) -> StorageInfo:
        return StorageInfo.decode(self._data(Op.GET_STORAGE_INFO, (storage_id,)))

    def get_object_handles(self, storage_id: int = ALL_STORAGES, object_format: int = 0, parent: int = 0) -> list[int]:
        data = self._data(Op.GET_OBJECT_HANDLES, (storage_id, object_format, parent))
        return DatasetReader(data, "ObjectHandles").array("I", "ObjectHandles")

    def get_object_info(self, handle: int) -> ObjectInfo:
        return ObjectInfo.decode(self._data(Op.GET_OBJECT_INFO, (handle,)))

    def get_object(self, handle: int, sink: DataSink = None, *, expected_size: int | None = None,
                   timeout: float | None = None) -> bytes | int:
        """The object's bytes; with ``sink`` (callable or file object) stream them there and return the count.

        ``expected_size`` (ObjectInfo's compressed size) is checked against
        the bytes received: a short object raises :class:`ObjectSizeError`.
        """
        parts: list[bytes] = []
        count = 0
        write = as_sink(sink) if sink is not None else parts.append

        def counted(piece: bytes):
            nonlocal count
            count += len(piece)
            write(piece)

        limit = self.max_object_bytes if expected_size is None else expected_size
        if limit > self.max_object_bytes:
            raise DataPhaseTooLargeError(f"GetObject 0x{handle:08x}: ObjectInfo says {expected_size} bytes, more than "
                                         f"the {self.max_object_bytes}-byte limit")
        self.transact(Op.GET_OBJECT, (handle,), data_in=counted, timeout=timeout, data_limit=limit)
        if expected_size is not None and count != expected_size:
            raise ObjectSizeError(f"GetObject 0x{handle:08x}: received {count} bytes, ObjectInfo says {expected_size}")
        return count if sink is not None else b"".join(parts)

    def delete_object(self, handle: int) -> None:
        self.transact(Op.DELETE_OBJECT, (handle, 0))

    # -- device properties ---------------------------------------------------

    def get_device_prop_desc(self, code: int) -> DevicePropDesc:
        return DevicePropDesc.decode(self._data(Op.GET_DEVICE_PROP_DESC, (code,)))

    def get_device_prop_value(self, code: int, data_type: int | None = None):
        data_type = PROP_TYPES.get(code) if data_type is None else data_type
        if data_type is None:
            raise DeviceError(f"property 0x{code:04x}: datatype unknown; pass data_type")
        reader = DatasetReader(self._data(Op.GET_DEVICE_PROP_VALUE, (code,)), f"DevicePropValue 0x{code:04x}")
        return decode_value(reader, data_type, "value")

    def set_device_prop_value(self, code: int, value, data_type: int | None = None) -> None:
        data_type = PROP_TYPES.get(code) if data_type is None else data_type
        if data_type is None:
            raise DeviceError(f"property 0x{code:04x}: datatype unknown; pass data_type")
        w = DatasetWriter()
        encode_value(w, data_type, value)
        self.transact(Op.SET_DEVICE_PROP_VALUE, (code,), data_out=w.bytes())

    def get_exposure_time(self) -> float:
        return exposure_from_ptp(self.get_device_prop_value(DevicePropCode.EXPOSURE_TIME))

    def set_exposure_time(self, seconds: float) -> None:
        self.set_device_prop_value(DevicePropCode.EXPOSURE_TIME, exposure_to_ptp(seconds))

    def get_iso(self) -> int:
        return self.get_device_prop_value(DevicePropCode.EXPOSURE_INDEX)

    def set_iso(self, iso: int) -> None:
        if not 1 <= int(iso) <= 0xFFFF or int(iso) != iso:
            raise DeviceError(f"ExposureIndex: ISO {iso!r} is not an integer in 1 … 65535")
        self.set_device_prop_value(DevicePropCode.EXPOSURE_INDEX, int(iso))

    def get_fnumber(self) -> float:
        return fnumber_from_ptp(self.get_device_prop_value(DevicePropCode.FNUMBER))

    def set_fnumber(self, f: float) -> None:
        self.set_device_prop_value(DevicePropCode.FNUMBER, fnumber_to_ptp(f))

    # -- events and capture --------------------------------------------------

    def wait_event(self, codes: Iterable[int] | None = None, timeout: float | None = None) -> Event:
        """The next event whose code is in ``codes`` (any if None); others are logged and dropped.

        Raises :class:`PTPTimeoutError` if none arrives within ``timeout`` s.
        """
        wanted = None if codes is None else {int(c) for c in codes}
        timeout = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            if self.cancel.is_set():
                raise WaitCancelledError("PTP: wait for an event cancelled (stopping)")
            remaining = deadline - time.monotonic()
            event = self.transport.read_event(min(remaining, CANCEL_POLL_S)) if remaining > 0 else None
            if event is None and time.monotonic() < deadline:
                continue
            if event is None:
                names = "any" if wanted is None else ", ".join(f"0x{c:04x}" for c in sorted(wanted))
                raise PTPTimeoutError(f"PTP: no event ({names}) within {timeout:g} s")
            if wanted is None or event.code in wanted:
                return event
            log.debug("ignoring event 0x%04x %s", event.code, event.params)

    def initiate_capture(self, storage_id: int = 0, object_format: int = 0) -> int:
        """InitiateCapture; returns the transaction id the capture's events refer to."""
        # the id of the attempt that succeeded (DeviceBusy retries use new ids)
        return self.transact(Op.INITIATE_CAPTURE, (storage_id, object_format)).transaction_id

    def capture(self, timeout: float = 100.0) -> tuple[int, ObjectInfo]:
        """Trigger one frame: InitiateCapture, then wait for ObjectAdded and CaptureComplete.

        Returns (handle, ObjectInfo) of the new (non-folder) object.  Events
        carrying another transaction's id (late events of an earlier trigger)
        are ignored; id 0 or 0xFFFFFFFF (cameras that do not fill it in) counts
        as this capture's.  No ObjectAdded within ``timeout`` s (a camera that
        silently failed to shoot) raises :class:`NoCaptureError` (a
        :class:`PTPTimeoutError`); StoreFull as response or event raises
        :class:`StoreFullError`; a DeviceReset event (the camera reset and
        its session ended) raises :class:`PTPConnectionError`.
        """
        tid = self.initiate_capture()
        deadline = time.monotonic() + timeout
        handle = info = None
        complete = False
        wanted = (EventCode.OBJECT_ADDED, EventCode.CAPTURE_COMPLETE, EventCode.STORE_FULL, EventCode.DEVICE_RESET)
        while handle is None or not complete:
            remaining = deadline - time.monotonic()
            try:
                event = self.wait_event(wanted, timeout=remaining) if remaining > 0 else None
            except PTPTimeoutError:
                event = None
            if event is None:
                missing = "ObjectAdded" if handle is None else "CaptureComplete"
                raise NoCaptureError(f"PTP capture: no {missing} within {timeout:g} s (the camera may not have shot)")
            if event.transaction_id not in (tid, 0, 0xFFFFFFFF):
                # ISO 15740 gives capture events the InitiateCapture's transaction id;
                # another id is a late event of an earlier trigger: not this frame
                log.info("ignoring event 0x%04x of transaction %d (waiting for %d)", event.code, event.transaction_id, tid)
                continue
            if event.code == EventCode.DEVICE_RESET:
                # the camera reset itself: the session is gone, and with it this capture
                self.session_id = None
                raise PTPConnectionError("PTP capture: the camera sent DeviceReset (its session ended)")
            if event.code == EventCode.STORE_FULL:
                raise StoreFullError("PTP capture: camera reported StoreFull (card full)", ResponseCode.STORE_FULL,
                                     Op.INITIATE_CAPTURE)
            if event.code == EventCode.CAPTURE_COMPLETE:
                complete = True
            elif event.params and handle is None:
                candidate = self.get_object_info(event.params[0])
                if candidate.object_format != ObjectFormat.ASSOCIATION:  # folders are not frames
                    handle, info = event.params[0], candidate
        return handle, info

    def download(self, handle: int, info: ObjectInfo | None = None, sink: DataSink = None, *, delete: bool = True):
        """GetObject checked against ObjectInfo's size, then (by default) DeleteObject."""
        info = self.get_object_info(handle) if info is None else info
        # ObjectCompressedSize is a u32: 0xFFFFFFFF means "4 GiB or more", not a size.
        expected = info.compressed_size if info.compressed_size != 0xFFFFFFFF else None
        out = self.get_object(handle, sink, expected_size=expected)
        if delete:
            self.delete_object(handle)
        return out
