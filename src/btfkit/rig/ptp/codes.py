"""PTP (ISO 15740) code tables: operations, responses, events, properties.

The values are those of ISO 15740:2013 (Picture Transfer Protocol), tables
of section 10 (operations), 11 (responses), 12 (events) and 13 (device
properties), as also listed in libgphoto2's ``camlibs/ptp2/ptp.h``.
Only the codes btfkit speaks or checks for are named here.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "ContainerType",
    "OperationCode",
    "ResponseCode",
    "EventCode",
    "DevicePropCode",
    "DataType",
    "ObjectFormat",
    "PropForm",
]


class ContainerType(IntEnum):
    """Type field of a USB bulk container (PTP USB Still Image class, 7.1)."""

    COMMAND = 1
    DATA = 2
    RESPONSE = 3
    EVENT = 4


class OperationCode(IntEnum):
    GET_DEVICE_INFO = 0x1001
    OPEN_SESSION = 0x1002
    CLOSE_SESSION = 0x1003
    GET_STORAGE_IDS = 0x1004
    GET_STORAGE_INFO = 0x1005
    GET_NUM_OBJECTS = 0x1006
    GET_OBJECT_HANDLES = 0x1007
    GET_OBJECT_INFO = 0x1008
    GET_OBJECT = 0x1009
    GET_THUMB = 0x100A
    DELETE_OBJECT = 0x100B
    INITIATE_CAPTURE = 0x100E
    GET_DEVICE_PROP_DESC = 0x1014
    GET_DEVICE_PROP_VALUE = 0x1015
    SET_DEVICE_PROP_VALUE = 0x1016
    GET_PARTIAL_OBJECT = 0x101B


class ResponseCode(IntEnum):
    OK = 0x2001
    GENERAL_ERROR = 0x2002
    SESSION_NOT_OPEN = 0x2003
    INVALID_TRANSACTION_ID = 0x2004
    OPERATION_NOT_SUPPORTED = 0x2005
    PARAMETER_NOT_SUPPORTED = 0x2006
    INCOMPLETE_TRANSFER = 0x2007
    INVALID_STORAGE_ID = 0x2008
    INVALID_OBJECT_HANDLE = 0x2009
    DEVICE_PROP_NOT_SUPPORTED = 0x200A
    INVALID_OBJECT_FORMAT_CODE = 0x200B
    STORE_FULL = 0x200C
    OBJECT_WRITE_PROTECTED = 0x200D
    STORE_READ_ONLY = 0x200E
    ACCESS_DENIED = 0x200F
    NO_THUMBNAIL_PRESENT = 0x2010
    STORE_NOT_AVAILABLE = 0x2013
    DEVICE_BUSY = 0x2019
    INVALID_PARENT_OBJECT = 0x201A
    INVALID_DEVICE_PROP_FORMAT = 0x201B
    INVALID_DEVICE_PROP_VALUE = 0x201C
    INVALID_PARAMETER = 0x201D
    SESSION_ALREADY_OPEN = 0x201E
    TRANSACTION_CANCELLED = 0x201F


class EventCode(IntEnum):
    CANCEL_TRANSACTION = 0x4001
    OBJECT_ADDED = 0x4002
    OBJECT_REMOVED = 0x4003
    STORE_ADDED = 0x4004
    STORE_REMOVED = 0x4005
    DEVICE_PROP_CHANGED = 0x4006
    OBJECT_INFO_CHANGED = 0x4007
    DEVICE_INFO_CHANGED = 0x4008
    REQUEST_OBJECT_TRANSFER = 0x4009
    STORE_FULL = 0x400A
    DEVICE_RESET = 0x400B
    STORAGE_INFO_CHANGED = 0x400C
    CAPTURE_COMPLETE = 0x400D


class DevicePropCode(IntEnum):
    BATTERY_LEVEL = 0x5001
    FNUMBER = 0x5007  # u16, f-number times 100
    EXPOSURE_TIME = 0x500D  # u32, units of 0.1 ms
    EXPOSURE_INDEX = 0x500F  # u16, ISO speed


class DataType(IntEnum):
    """Datatype codes of ISO 15740 table 3 (arrays are 0x4000 | element)."""

    UNDEF = 0x0000
    INT8 = 0x0001
    UINT8 = 0x0002
    INT16 = 0x0003
    UINT16 = 0x0004
    INT32 = 0x0005
    UINT32 = 0x0006
    INT64 = 0x0007
    UINT64 = 0x0008
    INT128 = 0x0009
    UINT128 = 0x000A
    AINT8 = 0x4001
    AUINT8 = 0x4002
    AINT16 = 0x4003
    AUINT16 = 0x4004
    AINT32 = 0x4005
    AUINT32 = 0x4006
    AINT64 = 0x4007
    AUINT64 = 0x4008
    STR = 0xFFFF


class ObjectFormat(IntEnum):
    UNDEFINED = 0x3000
    ASSOCIATION = 0x3001  # a folder
    EXIF_JPEG = 0x3801
    TIFF_EP = 0x3802  # DNG is a TIFF/EP profile


class PropForm(IntEnum):
    """FormFlag of a DevicePropDesc dataset (ISO 15740, 5.5.3)."""

    NONE = 0
    RANGE = 1
    ENUMERATION = 2
