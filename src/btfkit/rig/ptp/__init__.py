"""btfkit.rig.ptp: PTP (ISO 15740) cameras, one client over many wires.

``open_transport(url)`` gives a :class:`Transport` (``usb:SERIAL`` through
pyusb, ``ptpip://HOST:PORT`` over TCP), and :class:`PTPCamera` runs a
session over it::

    with PTPCamera(open_transport("usb:0123456789")) as cam:
        cam.open_session()
        cam.set_exposure_time(1 / 60)
        handle, info = cam.capture(timeout=100)
        raw = cam.download(handle, info)
"""

from .client import PTPCamera, exposure_from_ptp, exposure_to_ptp, fnumber_from_ptp, fnumber_to_ptp
from .codes import DataType, DevicePropCode, EventCode, ObjectFormat, OperationCode, PropForm, ResponseCode
from .container import DeviceInfo, DevicePropDesc, ObjectInfo, StorageInfo
from .errors import (CameraNotFoundError, DeviceBusyError, NoCaptureError, ObjectSizeError, PTPConnectionError,
                     PTPError, PTPResponseError, PTPTimeoutError, StoreFullError)
from .transport import Event, Response, Transport, open_transport, register_scheme

__all__ = [
    "PTPCamera", "open_transport", "register_scheme", "Transport", "Event", "Response",
    "DeviceInfo", "DevicePropDesc", "ObjectInfo", "StorageInfo",
    "OperationCode", "ResponseCode", "EventCode", "DevicePropCode", "DataType", "ObjectFormat", "PropForm",
    "PTPError", "PTPTimeoutError", "PTPConnectionError", "PTPResponseError", "DeviceBusyError", "StoreFullError",
    "CameraNotFoundError", "NoCaptureError", "ObjectSizeError",
    "exposure_to_ptp", "exposure_from_ptp", "fnumber_to_ptp", "fnumber_from_ptp",
]
