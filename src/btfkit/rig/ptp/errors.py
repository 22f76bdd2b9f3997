"""Exception types for PTP: one per response code the client acts on.

All are :class:`~btfkit.errors.DeviceError` subclasses.  ``retryable`` says
whether repeating the same operation later may succeed (DeviceBusy, ISO
15740 table 11: "the device is busy and cannot process the request now").
"""

from __future__ import annotations

from ...errors import DeviceError
from .codes import OperationCode, ResponseCode

__all__ = [
    "PTPError",
    "PTPTimeoutError",
    "PTPConnectionError",
    "WaitCancelledError",
    "DataPhaseTooLargeError",
    "NoCaptureError",
    "CameraNotFoundError",
    "ObjectSizeError",
    "PTPResponseError",
    "DeviceBusyError",
    "SessionNotOpenError",
    "SessionAlreadyOpenError",
    "InvalidTransactionIDError",
    "OperationNotSupportedError",
    "StoreFullError",
    "InvalidObjectHandleError",
    "InvalidPropValueError",
    "error_for_response",
]


class PTPError(DeviceError):
    """Any failure talking PTP to a camera."""

    retryable = False


class PTPTimeoutError(PTPError):
    """A wait (response, data, event) ran past its timeout."""


class PTPConnectionError(PTPError):
    """The wire failed: peer closed, reset, or framed garbage."""


class DataPhaseTooLargeError(PTPConnectionError):
    """A data phase announced more bytes than the operation may bring (ObjectInfo's size or a configured
    maximum): refused before it is read, and the wire is given up (it cannot be brought back in step)."""


class WaitCancelledError(PTPError):
    """A wait for the camera was given up because the caller is stopping (SIGTERM, Ctrl-C)."""


class CameraNotFoundError(PTPConnectionError):
    """No camera with the asked-for serial number is on the wire (now: it may be re-enumerating)."""


class NoCaptureError(PTPTimeoutError):
    """InitiateCapture was accepted but no new object followed: the camera did not shoot.

    The wire is still in step (only an event did not come), so triggering
    again on the same session is safe.
    """

    retryable = True


class ObjectSizeError(PTPError):
    """An object arrived with another size than its ObjectInfo states (cut short or padded)."""

    retryable = True


class PTPResponseError(PTPError):
    """The camera answered an operation with a response code other than OK."""

    def __init__(self, message: str, code: int, operation: int):
        super().__init__(message)
        self.code = code
        self.operation = operation


class DeviceBusyError(PTPResponseError):
    retryable = True


class SessionNotOpenError(PTPResponseError):
    pass


class SessionAlreadyOpenError(PTPResponseError):
    pass


class InvalidTransactionIDError(PTPResponseError):
    pass


class OperationNotSupportedError(PTPResponseError):
    pass


class StoreFullError(PTPResponseError):
    pass


class InvalidObjectHandleError(PTPResponseError):
    pass


class InvalidPropValueError(PTPResponseError):
    pass


_BY_CODE = {
    ResponseCode.DEVICE_BUSY: DeviceBusyError,
    ResponseCode.SESSION_NOT_OPEN: SessionNotOpenError,
    ResponseCode.SESSION_ALREADY_OPEN: SessionAlreadyOpenError,
    ResponseCode.INVALID_TRANSACTION_ID: InvalidTransactionIDError,
    ResponseCode.OPERATION_NOT_SUPPORTED: OperationNotSupportedError,
    ResponseCode.STORE_FULL: StoreFullError,
    ResponseCode.INVALID_OBJECT_HANDLE: InvalidObjectHandleError,
    ResponseCode.INVALID_DEVICE_PROP_VALUE: InvalidPropValueError,
}


def _name(enum, code: int) -> str:
    try:
        return enum(code).name
    except ValueError:
        return f"0x{code:04x}"


def error_for_response(code: int, operation: int, detail: str = "") -> PTPResponseError:
    """The exception for response ``code`` to ``operation`` (not raised here)."""
    cls = _BY_CODE.get(code, PTPResponseError)
    message = f"PTP {_name(OperationCode, operation)} (0x{operation:04x}) answered {_name(ResponseCode, code)} (0x{code:04x})"
    if detail:
        message += f": {detail}"
    return cls(message, code, operation)
