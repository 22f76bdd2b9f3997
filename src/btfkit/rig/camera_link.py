"""``PTPCameraLink``: the session runner's camera on a PTP wire.

One link owns one camera, named by its serial number: it opens the wire
(``open_transport(url)``: ``usb:SERIAL`` or ``ptpip://…``), checks that the
device that answered is the camera the rig file names, opens a session,
sets exposure time and ISO only when they change, triggers, waits for the
new object, downloads it (checked against ObjectInfo's size, then by
``check``: LibRaw must read it and its raw digest must match, see
:mod:`.frame_check`) and only then deletes it from the card.

Faults are handled where they are understood:

* DeviceBusy: retried with backoff inside :class:`~btfkit.rig.ptp.client.PTPCamera`;
* a trigger with no ObjectAdded (the camera did not shoot): the capture is
  triggered again, up to ``capture_retries`` times;
* a lost wire (unplugged, reset, I/O error, timeout mid-transfer) or an
  object cut short: the link reopens ``url``, which finds the camera again
  by serial number (a bus address changes after a reset), and downloads the
  frame again from the card (or, if it is gone, takes it again);
* a frame that fails the check: downloaded again from the card, up to
  ``corrupt_retries`` times;
* StoreFull and a camera with the wrong serial number: not retried, a
  :class:`~btfkit.errors.DeviceError` that says what to do.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from ..errors import DeviceError
from .frame_check import CorruptFrameError, FrameCheck, check_raw_frame
from .ptp.client import PTPCamera, exposure_from_ptp, exposure_to_ptp
from .ptp.codes import DevicePropCode
from .ptp.container import DeviceInfo
from .ptp.errors import InvalidObjectHandleError, NoCaptureError, ObjectSizeError, PTPConnectionError, PTPTimeoutError, StoreFullError
from .ptp.transport import open_transport

__all__ = ["Shot", "PTPCameraLink", "LinkStats"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Shot:
    """One frame as the camera took it: the raw file and the settings it used."""

    data: bytes
    exposure_s: float
    iso: int
    check: FrameCheck | None = None  # what the frame check found (None: not checked)


@dataclass
class LinkStats:
    """What a link did, for session reports and benchmarks."""

    captures: int = 0
    retriggers: int = 0  # triggers that produced no object and were repeated
    corrupt: int = 0  # downloads that failed the frame check and were fetched again
    reconnects: int = 0
    bytes_downloaded: int = 0
    download_s: float = 0.0
    events: list[str] = field(default_factory=list)
    # CPU time of the capturing thread (time.thread_time) by phase: "trigger"
    # (settings, InitiateCapture, waiting for its events), "transfer"
    # (GetObject), "check" (the frame check), "delete" (DeleteObject)
    cpu_s: dict[str, float] = field(default_factory=dict)

    def add_cpu(self, phase: str, seconds: float) -> None:
        self.cpu_s[phase] = self.cpu_s.get(phase, 0.0) + seconds


class PTPCameraLink:
    """A camera of the rig, reached over ``url`` and identified by ``serial``."""

    def __init__(self, camera_id: str, serial: str, url: str, *, transport_options: dict | None = None,
                 timeout_s: float = 20.0, capture_timeout_s: float = 100.0, connect_timeout_s: float = 8.0,
                 capture_retries: int = 2, reconnect_retries: int = 3, reconnect_backoff_s: float = 0.5,
                 corrupt_retries: int = 2, check: Callable[..., FrameCheck] | None = check_raw_frame):
        self.id = camera_id
        self.serial = serial
        self.url = url
        self.transport_options = dict(transport_options or {})
        self.timeout_s = timeout_s
        self.capture_timeout_s = capture_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.capture_retries = capture_retries
        self.reconnect_retries = reconnect_retries
        self.reconnect_backoff_s = reconnect_backoff_s
        self.corrupt_retries = corrupt_retries
        self.check = check
        self.stats = LinkStats()
        self.info: DeviceInfo | None = None
        self._camera: PTPCamera | None = None
        self._exposure_units: int | None = None  # what the camera is set to, as read back
        self._iso: int | None = None
        self._exposure_range: tuple[int, int] | None = None
        self._cancel = threading.Event()  # set by cancel(): waits on the camera give up

    @property
    def name(self) -> str:
        return f"camera {self.id} (serial {self.serial}, {self.url})"

    @property
    def camera(self) -> PTPCamera:
        """The open PTP session (opened on first use)."""
        if self._camera is None:
            self.open()
        return self._camera

    @property
    def exposure_s_now(self) -> float:
        """The exposure time the camera is set to, as it last reported."""
        return exposure_from_ptp(self._exposure_units)

    # -- life cycle ------------------------------------------------------------
    def open(self) -> "PTPCameraLink":
        """Connect, check the serial number, open a session, read the exposure range.

        A wire that fails during this (the camera dropped off, a timeout) is
        tried again up to ``reconnect_retries`` times with backoff; a camera
        with the wrong serial number or one that refuses is not.
        """
        for attempt in range(self.reconnect_retries + 1):
            try:
                return self._open_once()
            except (PTPConnectionError, PTPTimeoutError) as exc:
                if attempt == self.reconnect_retries:
                    raise DeviceError(f"{self.name}: cannot open a session: {exc}") from None
                time.sleep(self.reconnect_backoff_s * 2**attempt)
        raise AssertionError("unreachable")

    def _open_once(self) -> "PTPCameraLink":
        try:
            transport = open_transport(self.url, timeout=self.connect_timeout_s, **self.transport_options)
        except (PTPConnectionError, PTPTimeoutError) as exc:
            raise type(exc)(f"cannot connect: {exc}") from None
        camera = PTPCamera(transport, timeout=self.timeout_s, cancel=self._cancel)
        try:
            info = camera.get_device_info()
            if info.serial_number != self.serial:
                raise DeviceError(f"{self.name}: the device there has serial number {info.serial_number!r}; "
                                  "check the rig file's camera serials")
            camera.open_session()
            desc = camera.get_device_prop_desc(DevicePropCode.EXPOSURE_TIME)
        except BaseException:
            camera.close()
            raise
        self._camera, self.info = camera, info
        self._exposure_range = (desc.range[0], desc.range[1]) if desc.range else None
        self._exposure_units = int(desc.current)
        self._iso = None
        return self

    def cancel(self) -> None:
        """Give up a capture in progress (from another thread): the process is stopping."""
        self._cancel.set()

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None

    def __enter__(self):
        return self.open() if self._camera is None else self

    def __exit__(self, *exc):
        self.close()

    def _reconnect(self, why: Exception) -> None:
        self.close()
        last: Exception = why
        for attempt in range(self.reconnect_retries):
            time.sleep(self.reconnect_backoff_s * 2**attempt)
            try:
                self.open()
                self.stats.reconnects += 1
                self.stats.events.append(f"reconnected after: {why}")
                log.warning("%s: reconnected after %s", self.name, why)
                return
            except DeviceError as exc:
                last = exc
        raise DeviceError(f"{self.name}: lost and not found again after {self.reconnect_retries} tries: {last}")

    # -- capture ---------------------------------------------------------------
    def exposure_units(self, exposure_s: float) -> int:
        """The ExposureTime value the camera will use for ``exposure_s`` (nearest, clamped to its range)."""
        if not (exposure_s > 0 and math.isfinite(exposure_s)):
            raise DeviceError(f"{self.name}: exposure {exposure_s!r} s is not a positive finite time")
        lo, hi = self._exposure_range or (1, 0xFFFFFFFF)
        return exposure_to_ptp(min(max(exposure_s, exposure_from_ptp(lo)), exposure_from_ptp(hi)))

    def _settle(self, exposure_s: float, iso: int) -> None:
        camera = self._camera
        units = self.exposure_units(exposure_s)
        if units != self._exposure_units:
            camera.set_device_prop_value(DevicePropCode.EXPOSURE_TIME, units)
            self._exposure_units = camera.get_device_prop_value(DevicePropCode.EXPOSURE_TIME)
        if iso != self._iso:
            camera.set_iso(iso)
            self._iso = camera.get_iso()

    def capture(self, exposure_s: float, iso: int) -> Shot:
        """One frame at (about) ``exposure_s`` and ``iso``; the Shot says what the camera used."""
        if self._camera is None:
            self.open()
        retriggers = reconnects = corrupt = 0
        pending = None  # (handle, info, exposure, iso) of a frame taken but not yet downloaded
        while True:
            try:
                stats = self.stats
                if pending is None:
                    c0 = time.thread_time()
                    self._settle(exposure_s, iso)
                    handle, info = self._camera.capture(timeout=self.capture_timeout_s)
                    pending = handle, info, exposure_from_ptp(self._exposure_units), int(self._iso)
                    stats.add_cpu("trigger", time.thread_time() - c0)
                handle, info, used_exposure_s, used_iso = pending
                t0, c0 = time.perf_counter(), time.thread_time()
                data = self._camera.download(handle, info, delete=False)
                c1 = time.thread_time()
                stats.download_s += time.perf_counter() - t0
                stats.bytes_downloaded += len(data)
                stats.add_cpu("transfer", c1 - c0)
                check = self.check(data, source=self.name) if self.check is not None else None
                c2 = time.thread_time()
                stats.add_cpu("check", c2 - c1)
                self._camera.delete_object(handle)  # only once the frame is known to be whole
                stats.add_cpu("delete", time.thread_time() - c2)
                stats.captures += 1
                return Shot(data, used_exposure_s, used_iso, check)
            except CorruptFrameError as exc:
                if corrupt >= self.corrupt_retries:
                    raise DeviceError(f"{exc}; {corrupt + 1} downloads of the frame failed the check") from None
                corrupt += 1
                self.stats.corrupt += 1
                self.stats.events.append(f"corrupt download, fetched again: {exc}")
                log.warning("%s; downloading it again", exc)
            except InvalidObjectHandleError:
                if pending is None:
                    raise
                pending = None  # the frame is gone from the card (the camera reset): shoot again
            except StoreFullError:
                raise DeviceError(f"{self.name}: the card is full; free it or let the camera store to the host") from None
            except NoCaptureError as exc:
                if retriggers >= self.capture_retries:
                    raise DeviceError(f"{self.name}: {exc}, {retriggers + 1} times") from None
                retriggers += 1
                self.stats.retriggers += 1
                self.stats.events.append(f"no object after trigger, retriggered: {exc}")
                log.warning("%s: %s; triggering again", self.name, exc)
            except (PTPTimeoutError, PTPConnectionError, ObjectSizeError) as exc:
                # a wire that timed out or was lost, or an object cut short: the
                # wire may be out of step, so start again from a fresh connection
                if reconnects >= self.reconnect_retries:
                    raise DeviceError(f"{self.name}: {exc}") from None
                reconnects += 1
                self._reconnect(exc)
