"""PTP containers and datasets: byte layouts, packing and checked unpacking.

Layouts follow ISO 15740:2013 section 5 (datasets, strings, arrays) and the
USB Still Image Capture Device class, section 7.1 (bulk containers).  All
integers are little-endian.  A PTP string is a u8 count of UTF-16LE code
units *including* the terminating NUL (0 for the empty string), then the
units; an array is a u32 element count, then the elements.

Every decoder reads through :class:`DatasetReader`, which checks each field
against the bytes left and raises :class:`~btfkit.errors.DeviceError`
naming the field and its byte offset, so a camera answering garbage never
yields a half-filled dataset.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Sequence

from ...errors import DeviceError
from .codes import ContainerType, DataType, PropForm

__all__ = [
    "Container",
    "pack_container",
    "unpack_container",
    "CONTAINER_HEADER",
    "DatasetReader",
    "DatasetWriter",
    "DeviceInfo",
    "StorageInfo",
    "ObjectInfo",
    "DevicePropDesc",
    "encode_value",
    "decode_value",
]

CONTAINER_HEADER = struct.Struct("<IHHI")  # length, type, code, transaction id
MAX_COMMAND_PARAMS = 5
MAX_EVENT_PARAMS = 3

_SCALARS = {
    DataType.INT8: "b",
    DataType.UINT8: "B",
    DataType.INT16: "h",
    DataType.UINT16: "H",
    DataType.INT32: "i",
    DataType.UINT32: "I",
    DataType.INT64: "q",
    DataType.UINT64: "Q",
}


class DatasetReader:
    """Sequential little-endian reader that names the field on every failure."""

    def __init__(self, data: bytes, what: str, base_offset: int = 0):
        self.data = memoryview(bytes(data))
        self.pos = 0
        self.what = what
        self.base = base_offset

    def _fail(self, name: str, reason: str):
        raise DeviceError(f"{self.what}: field {name!r} at byte offset {self.base + self.pos}: {reason}")

    def take(self, n: int, name: str) -> bytes:
        left = len(self.data) - self.pos
        if n > left:
            self._fail(name, f"truncated (needs {n} bytes, {left} left)")
        out = bytes(self.data[self.pos : self.pos + n])
        self.pos += n
        return out

    def scalar(self, fmt: str, name: str) -> int:
        size = struct.calcsize("<" + fmt)
        return struct.unpack("<" + fmt, self.take(size, name))[0]

    def u8(self, name: str) -> int:
        return self.scalar("B", name)

    def u16(self, name: str) -> int:
        return self.scalar("H", name)

    def u32(self, name: str) -> int:
        return self.scalar("I", name)

    def u64(self, name: str) -> int:
        return self.scalar("Q", name)

    def string(self, name: str) -> str:
        start = self.pos
        count = self.u8(name)
        if count == 0:
            return ""
        raw = self.take(2 * count, name)
        if raw[-2:] != b"\0\0":
            self.pos = start
            self._fail(name, "string lacks its terminating NUL")
        try:
            return raw[:-2].decode("utf-16-le")
        except UnicodeDecodeError:
            self.pos = start
            self._fail(name, "string is not valid UTF-16")

    def array(self, fmt: str, name: str) -> list[int]:
        count = self.u32(name)
        size = struct.calcsize("<" + fmt)
        left = len(self.data) - self.pos
        if count * size > left:
            self._fail(name, f"array of {count} elements truncated ({left} bytes left)")
        return [self.scalar(fmt, name) for _ in range(count)]

    def end(self) -> None:
        """Datasets may carry vendor bytes after the standard fields: allowed."""


class DatasetWriter:
    """Sequential little-endian writer; mirrors :class:`DatasetReader`."""

    def __init__(self):
        self.parts: list[bytes] = []

    def scalar(self, fmt: str, value: int) -> "DatasetWriter":
        try:
            self.parts.append(struct.pack("<" + fmt, value))
        except struct.error as exc:
            raise DeviceError(f"cannot encode {value!r} as {fmt}: {exc}") from None
        return self

    def u8(self, v):
        return self.scalar("B", v)

    def u16(self, v):
        return self.scalar("H", v)

    def u32(self, v):
        return self.scalar("I", v)

    def u64(self, v):
        return self.scalar("Q", v)

    def string(self, text: str) -> "DatasetWriter":
        if not text:
            return self.u8(0)
        units = text.encode("utf-16-le") + b"\0\0"
        count = len(units) // 2
        if count > 255:
            raise DeviceError(f"PTP string too long ({count} UTF-16 units incl. NUL, at most 255): {text[:20]!r}...")
        self.u8(count)
        self.parts.append(units)
        return self

    def array(self, fmt: str, values: Sequence[int]) -> "DatasetWriter":
        self.u32(len(values))
        for v in values:
            self.scalar(fmt, v)
        return self

    def raw(self, data: bytes) -> "DatasetWriter":
        self.parts.append(bytes(data))
        return self

    def bytes(self) -> bytes:
        return b"".join(self.parts)


# -- bulk containers ---------------------------------------------------------


@dataclass(frozen=True)
class Container:
    """One USB bulk container: command, data, response or event."""

    type: ContainerType
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()
    payload: bytes = b""


def pack_container(ctype: int, code: int, transaction_id: int, params: Sequence[int] = (), payload: bytes = b"") -> bytes:
    """Pack a bulk container; commands/responses carry ≤ 5, events ≤ 3 params."""
    ctype = ContainerType(ctype)
    limit = MAX_EVENT_PARAMS if ctype == ContainerType.EVENT else MAX_COMMAND_PARAMS
    if ctype == ContainerType.DATA:
        if params:
            raise DeviceError("a data container carries a payload, not parameters")
        body = bytes(payload)
    else:
        if len(params) > limit:
            raise DeviceError(f"{ctype.name.lower()} container: {len(params)} params, at most {limit}")
        if payload:
            raise DeviceError(f"{ctype.name.lower()} container carries parameters, not a payload")
        body = struct.pack(f"<{len(params)}I", *params)
    return CONTAINER_HEADER.pack(CONTAINER_HEADER.size + len(body), ctype, code, transaction_id) + body


def unpack_container(data: bytes) -> Container:
    """Unpack one complete bulk container; its length field must match."""
    r = DatasetReader(data, "bulk container")
    length = r.u32("length")
    ctype = r.u16("type")
    code = r.u16("code")
    tid = r.u32("transaction id")
    if length != len(data):
        r.pos = 0
        r._fail("length", f"says {length} bytes, container has {len(data)}")
    try:
        ctype = ContainerType(ctype)
    except ValueError:
        r.pos = 4
        r._fail("type", f"unknown container type {ctype}")
    body = r.take(length - CONTAINER_HEADER.size, "payload")
    if ctype == ContainerType.DATA:
        return Container(ctype, code, tid, (), body)
    limit = MAX_EVENT_PARAMS if ctype == ContainerType.EVENT else MAX_COMMAND_PARAMS
    if len(body) % 4 or len(body) // 4 > limit:
        r.pos = CONTAINER_HEADER.size
        r._fail("params", f"{len(body)} bytes is not 0..{limit} u32 parameters")
    return Container(ctype, code, tid, struct.unpack(f"<{len(body) // 4}I", body))


# -- typed values (device properties) ------------------------------------------


def encode_value(w: DatasetWriter, dtype: int, value) -> None:
    """Append one value of PTP datatype ``dtype`` (integers, arrays, strings)."""
    if dtype == DataType.STR:
        w.string(value)
    elif dtype in _SCALARS:
        w.scalar(_SCALARS[dtype], value)
    elif (dtype & 0xBFFF) in _SCALARS and dtype & 0x4000:
        w.array(_SCALARS[dtype & 0xBFFF], value)
    else:
        raise DeviceError(f"datatype 0x{dtype:04x} is not supported")


def decode_value(r: DatasetReader, dtype: int, name: str):
    """Read one value of PTP datatype ``dtype``; see :func:`encode_value`."""
    if dtype == DataType.STR:
        return r.string(name)
    if dtype in _SCALARS:
        return r.scalar(_SCALARS[dtype], name)
    if (dtype & 0xBFFF) in _SCALARS and dtype & 0x4000:
        return r.array(_SCALARS[dtype & 0xBFFF], name)
    r._fail("datatype", f"datatype 0x{dtype:04x} is not supported")


# -- datasets ----------------------------------------------------------------


@dataclass
class DeviceInfo:
    """DeviceInfo dataset (ISO 15740, 5.5.1)."""

    standard_version: int = 100
    vendor_extension_id: int = 0
    vendor_extension_version: int = 0
    vendor_extension_desc: str = ""
    functional_mode: int = 0
    operations_supported: list[int] = field(default_factory=list)
    events_supported: list[int] = field(default_factory=list)
    device_properties_supported: list[int] = field(default_factory=list)
    capture_formats: list[int] = field(default_factory=list)
    image_formats: list[int] = field(default_factory=list)
    manufacturer: str = ""
    model: str = ""
    device_version: str = ""
    serial_number: str = ""

    def encode(self) -> bytes:
        w = DatasetWriter()
        w.u16(self.standard_version).u32(self.vendor_extension_id).u16(self.vendor_extension_version)
        w.string(self.vendor_extension_desc).u16(self.functional_mode)
        for values in (self.operations_supported, self.events_supported, self.device_properties_supported,
                       self.capture_formats, self.image_formats):
            w.array("H", values)
        for text in (self.manufacturer, self.model, self.device_version, self.serial_number):
            w.string(text)
        return w.bytes()

    @classmethod
    def decode(cls, data: bytes) -> "DeviceInfo":
        r = DatasetReader(data, "DeviceInfo")
        return cls(
            standard_version=r.u16("StandardVersion"),
            vendor_extension_id=r.u32("VendorExtensionID"),
            vendor_extension_version=r.u16("VendorExtensionVersion"),
            vendor_extension_desc=r.string("VendorExtensionDesc"),
            functional_mode=r.u16("FunctionalMode"),
            operations_supported=r.array("H", "OperationsSupported"),
            events_supported=r.array("H", "EventsSupported"),
            device_properties_supported=r.array("H", "DevicePropertiesSupported"),
            capture_formats=r.array("H", "CaptureFormats"),
            image_formats=r.array("H", "ImageFormats"),
            manufacturer=r.string("Manufacturer"),
            model=r.string("Model"),
            device_version=r.string("DeviceVersion"),
            serial_number=r.string("SerialNumber"),
        )


@dataclass
class StorageInfo:
    """StorageInfo dataset (ISO 15740, 5.5.2)."""

    storage_type: int = 4  # removable RAM
    filesystem_type: int = 2  # generic hierarchical
    access_capability: int = 0  # read-write
    max_capacity: int = 0
    free_space_bytes: int = 0
    free_space_images: int = 0xFFFFFFFF
    storage_description: str = ""
    volume_label: str = ""

    def encode(self) -> bytes:
        w = DatasetWriter()
        w.u16(self.storage_type).u16(self.filesystem_type).u16(self.access_capability)
        w.u64(self.max_capacity).u64(self.free_space_bytes).u32(self.free_space_images)
        return w.string(self.storage_description).string(self.volume_label).bytes()

    @classmethod
    def decode(cls, data: bytes) -> "StorageInfo":
        r = DatasetReader(data, "StorageInfo")
        return cls(
            storage_type=r.u16("StorageType"),
            filesystem_type=r.u16("FilesystemType"),
            access_capability=r.u16("AccessCapability"),
            max_capacity=r.u64("MaxCapacity"),
            free_space_bytes=r.u64("FreeSpaceInBytes"),
            free_space_images=r.u32("FreeSpaceInImages"),
            storage_description=r.string("StorageDescription"),
            volume_label=r.string("VolumeLabel"),
        )


_OBJECT_INFO_INTS = (
    ("storage_id", "I", "StorageID"),
    ("object_format", "H", "ObjectFormat"),
    ("protection_status", "H", "ProtectionStatus"),
    ("compressed_size", "I", "ObjectCompressedSize"),
    ("thumb_format", "H", "ThumbFormat"),
    ("thumb_compressed_size", "I", "ThumbCompressedSize"),
    ("thumb_pix_width", "I", "ThumbPixWidth"),
    ("thumb_pix_height", "I", "ThumbPixHeight"),
    ("image_pix_width", "I", "ImagePixWidth"),
    ("image_pix_height", "I", "ImagePixHeight"),
    ("image_bit_depth", "I", "ImageBitDepth"),
    ("parent_object", "I", "ParentObject"),
    ("association_type", "H", "AssociationType"),
    ("association_desc", "I", "AssociationDesc"),
    ("sequence_number", "I", "SequenceNumber"),
)
_OBJECT_INFO_STRINGS = (
    ("filename", "Filename"),
    ("capture_date", "CaptureDate"),
    ("modification_date", "ModificationDate"),
    ("keywords", "Keywords"),
)


@dataclass
class ObjectInfo:
    """ObjectInfo dataset (ISO 15740, 5.5.3); dates are ``YYYYMMDDThhmmss`` strings."""

    storage_id: int = 0
    object_format: int = 0x3000
    protection_status: int = 0
    compressed_size: int = 0
    thumb_format: int = 0
    thumb_compressed_size: int = 0
    thumb_pix_width: int = 0
    thumb_pix_height: int = 0
    image_pix_width: int = 0
    image_pix_height: int = 0
    image_bit_depth: int = 0
    parent_object: int = 0
    association_type: int = 0
    association_desc: int = 0
    sequence_number: int = 0
    filename: str = ""
    capture_date: str = ""
    modification_date: str = ""
    keywords: str = ""

    def encode(self) -> bytes:
        w = DatasetWriter()
        for attr, fmt, _ in _OBJECT_INFO_INTS:
            w.scalar(fmt, getattr(self, attr))
        for attr, _ in _OBJECT_INFO_STRINGS:
            w.string(getattr(self, attr))
        return w.bytes()

    @classmethod
    def decode(cls, data: bytes) -> "ObjectInfo":
        r = DatasetReader(data, "ObjectInfo")
        values = {attr: r.scalar(fmt, name) for attr, fmt, name in _OBJECT_INFO_INTS}
        values.update({attr: r.string(name) for attr, name in _OBJECT_INFO_STRINGS})
        return cls(**values)


@dataclass
class DevicePropDesc:
    """DevicePropDesc dataset (ISO 15740, 5.5.3) with its range or enumeration form.

    ``form`` is :class:`PropForm`; for RANGE ``range`` holds (min, max, step),
    for ENUMERATION ``values`` holds the allowed values (a u16 count on the wire).
    """

    prop_code: int
    data_type: int
    get_set: int  # 0 read-only, 1 read-write
    factory_default: object
    current: object
    form: PropForm = PropForm.NONE
    range: tuple | None = None
    values: list = field(default_factory=list)

    def allows(self, value) -> bool:
        """Whether ``value`` is one the form permits."""
        if self.form == PropForm.RANGE:
            lo, hi, step = self.range
            return lo <= value <= hi and (step == 0 or (value - lo) % step == 0)
        if self.form == PropForm.ENUMERATION:
            return value in self.values
        return True

    def encode(self) -> bytes:
        w = DatasetWriter()
        w.u16(self.prop_code).u16(self.data_type).u8(self.get_set)
        encode_value(w, self.data_type, self.factory_default)
        encode_value(w, self.data_type, self.current)
        w.u8(self.form)
        if self.form == PropForm.RANGE:
            for v in self.range:
                encode_value(w, self.data_type, v)
        elif self.form == PropForm.ENUMERATION:
            w.u16(len(self.values))
            for v in self.values:
                encode_value(w, self.data_type, v)
        return w.bytes()

    @classmethod
    def decode(cls, data: bytes) -> "DevicePropDesc":
        r = DatasetReader(data, "DevicePropDesc")
        code = r.u16("DevicePropertyCode")
        dtype = r.u16("DataType")
        get_set = r.u8("GetSet")
        default = decode_value(r, dtype, "FactoryDefaultValue")
        current = decode_value(r, dtype, "CurrentValue")
        form_pos = r.pos
        form = r.u8("FormFlag")
        try:
            form = PropForm(form)
        except ValueError:
            r.pos = form_pos
            r._fail("FormFlag", f"unknown form {form}")
        desc = cls(code, dtype, get_set, default, current, form)
        if form == PropForm.RANGE:
            desc.range = tuple(decode_value(r, dtype, name) for name in ("MinimumValue", "MaximumValue", "StepSize"))
        elif form == PropForm.ENUMERATION:
            count = r.u16("NumberOfValues")
            desc.values = [decode_value(r, dtype, f"SupportedValue[{i}]") for i in range(count)]
        return desc
