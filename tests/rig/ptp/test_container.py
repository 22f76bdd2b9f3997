"""PTP containers and datasets: round trips and checked decoding of bad bytes."""

import struct

import pytest
from hypothesis import given, settings, strategies as st

from btfkit.errors import DeviceError
from btfkit.rig.ptp.codes import ContainerType, DataType, PropForm
from btfkit.rig.ptp.container import (DatasetReader, DatasetWriter, DeviceInfo, DevicePropDesc, ObjectInfo,
                                      StorageInfo, pack_container, unpack_container)

u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
u64 = st.integers(0, 2**64 - 1)
# PTP strings hold at most 254 UTF-16 units plus the NUL; surrogates excluded
# because a lone surrogate is not encodable UTF-16.
ptp_text = st.text(st.characters(exclude_categories=("Cs",)), max_size=40).filter(
    lambda s: len(s.encode("utf-16-le")) // 2 <= 254)


@given(st.sampled_from([ContainerType.COMMAND, ContainerType.RESPONSE]), u16, u32, st.lists(u32, max_size=5))
def test_command_container_round_trip(ctype, code, tid, params):
    raw = pack_container(ctype, code, tid, params)
    assert len(raw) == 12 + 4 * len(params)
    c = unpack_container(raw)
    assert (c.type, c.code, c.transaction_id, c.params) == (ctype, code, tid, tuple(params))


@given(u16, u32, st.lists(u32, max_size=3))
def test_event_container_round_trip(code, tid, params):
    c = unpack_container(pack_container(ContainerType.EVENT, code, tid, params))
    assert (c.code, c.transaction_id, c.params) == (code, tid, tuple(params))


@given(u16, u32, st.binary(max_size=300))
def test_data_container_round_trip(code, tid, payload):
    c = unpack_container(pack_container(ContainerType.DATA, code, tid, payload=payload))
    assert (c.type, c.payload) == (ContainerType.DATA, payload)


def test_container_parameter_limits():
    with pytest.raises(DeviceError, match="at most 5"):
        pack_container(ContainerType.COMMAND, 0x1001, 1, [0] * 6)
    with pytest.raises(DeviceError, match="at most 3"):
        pack_container(ContainerType.EVENT, 0x4002, 1, [0] * 4)


def test_container_bad_bytes_name_field_and_offset():
    raw = pack_container(ContainerType.COMMAND, 0x1002, 0, [1])
    with pytest.raises(DeviceError, match=r"'length' at byte offset 0: says 16 bytes, container has 15"):
        unpack_container(raw[:-1])
    with pytest.raises(DeviceError, match=r"'transaction id' at byte offset 8: truncated"):
        unpack_container(raw[:10])
    bad_type = raw[:4] + struct.pack("<H", 9) + raw[6:]
    with pytest.raises(DeviceError, match=r"'type' at byte offset 4"):
        unpack_container(bad_type)
    odd = struct.pack("<IHHI", 14, 3, 0x2001, 5) + b"\1\2"
    with pytest.raises(DeviceError, match=r"'params' at byte offset 12"):
        unpack_container(odd)


@given(ptp_text)
def test_string_round_trip_and_count(text):
    raw = DatasetWriter().string(text).bytes()
    units = len(text.encode("utf-16-le")) // 2
    # count includes the terminating NUL; the empty string is a single 0 byte
    assert raw[0] == (units + 1 if text else 0)
    assert len(raw) == (1 + 2 * (units + 1) if text else 1)
    assert DatasetReader(raw, "t").string("s") == text


def test_string_too_long_and_unterminated():
    with pytest.raises(DeviceError, match="at most 255"):
        DatasetWriter().string("x" * 255)
    DatasetWriter().string("x" * 254)  # 254 units + NUL = 255: the longest allowed
    with pytest.raises(DeviceError, match=r"'Name' at byte offset 3: string lacks its terminating NUL"):
        r = DatasetReader(b"\0\0\0" + b"\x02a\0b\0", "X")
        r.take(3, "pad")
        r.string("Name")


device_infos = st.builds(
    DeviceInfo, standard_version=u16, vendor_extension_id=u32, vendor_extension_version=u16,
    vendor_extension_desc=ptp_text, functional_mode=u16, operations_supported=st.lists(u16, max_size=20),
    events_supported=st.lists(u16, max_size=5), device_properties_supported=st.lists(u16, max_size=5),
    capture_formats=st.lists(u16, max_size=3), image_formats=st.lists(u16, max_size=3), manufacturer=ptp_text,
    model=ptp_text, device_version=ptp_text, serial_number=ptp_text)
storage_infos = st.builds(StorageInfo, storage_type=u16, filesystem_type=u16, access_capability=u16,
                          max_capacity=u64, free_space_bytes=u64, free_space_images=u32,
                          storage_description=ptp_text, volume_label=ptp_text)
object_infos = st.builds(
    ObjectInfo, storage_id=u32, object_format=u16, protection_status=u16, compressed_size=u32, thumb_format=u16,
    thumb_compressed_size=u32, thumb_pix_width=u32, thumb_pix_height=u32, image_pix_width=u32,
    image_pix_height=u32, image_bit_depth=u32, parent_object=u32, association_type=u16, association_desc=u32,
    sequence_number=u32, filename=ptp_text, capture_date=ptp_text, modification_date=ptp_text, keywords=ptp_text)


@settings(max_examples=60)
@given(st.one_of(device_infos, storage_infos, object_infos))
def test_dataset_round_trip(info):
    assert type(info).decode(info.encode()) == info


@settings(max_examples=60)
@given(st.one_of(device_infos, storage_infos, object_infos), st.data())
def test_truncated_dataset_raises_naming_offset(info, data):
    raw = info.encode()
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(DeviceError, match=rf"^{type(info).__name__}: field '\w+(\[\d+\])?' at byte offset \d+: "):
        type(info).decode(raw[:cut])


def test_truncated_offset_is_the_field_start():
    raw = StorageInfo(max_capacity=5).encode()
    # MaxCapacity (u64) starts after three u16 fields, at byte 6
    with pytest.raises(DeviceError, match=r"'MaxCapacity' at byte offset 6: truncated \(needs 8 bytes, 3 left\)"):
        StorageInfo.decode(raw[:9])


def test_garbage_array_count_is_rejected_before_allocating():
    raw = bytearray(DeviceInfo().encode())
    # OperationsSupported count sits after u16 u32 u16, empty string (1 byte), u16: offset 11
    raw[11:15] = struct.pack("<I", 0xFFFFFFF0)
    with pytest.raises(DeviceError, match=r"DeviceInfo: field 'OperationsSupported' at byte offset 15: array of 4294967280"):
        DeviceInfo.decode(bytes(raw))


int_types = {DataType.UINT8: (0, 0xFF), DataType.INT8: (-128, 127), DataType.UINT16: (0, 0xFFFF),
             DataType.INT16: (-(2**15), 2**15 - 1), DataType.UINT32: (0, 2**32 - 1),
             DataType.INT32: (-(2**31), 2**31 - 1), DataType.UINT64: (0, 2**64 - 1), DataType.INT64: (-(2**63), 2**63 - 1)}


@st.composite
def prop_descs(draw):
    dtype = draw(st.sampled_from(sorted(int_types)))
    value = st.integers(*int_types[dtype])
    form = draw(st.sampled_from(list(PropForm)))
    desc = DevicePropDesc(draw(u16), dtype, draw(st.integers(0, 1)), draw(value), draw(value), form)
    if form == PropForm.RANGE:
        desc.range = (draw(value), draw(value), draw(value))
    elif form == PropForm.ENUMERATION:
        desc.values = draw(st.lists(value, max_size=12))
    return desc


@given(prop_descs())
def test_prop_desc_round_trip(desc):
    assert DevicePropDesc.decode(desc.encode()) == desc


def test_prop_desc_string_type_and_errors():
    desc = DevicePropDesc(0xD001, DataType.STR, 1, "", "abc", PropForm.ENUMERATION, values=["", "abc", "é"])
    assert DevicePropDesc.decode(desc.encode()) == desc
    raw = bytearray(DevicePropDesc(0x500F, DataType.UINT16, 1, 100, 100, PropForm.NONE).encode())
    raw[9] = 7  # FormFlag after u16 u16 u8 u16 u16
    with pytest.raises(DeviceError, match=r"'FormFlag' at byte offset 9: unknown form 7"):
        DevicePropDesc.decode(bytes(raw))
    enum = DevicePropDesc(0x500F, DataType.UINT16, 1, 100, 100, PropForm.ENUMERATION, values=[100, 200, 400]).encode()
    with pytest.raises(DeviceError, match=r"'SupportedValue\[2\]' at byte offset 16"):
        DevicePropDesc.decode(enum[:-1])


def test_prop_desc_allows():
    rng = DevicePropDesc(0x500D, DataType.UINT32, 1, 1, 1, PropForm.RANGE, range=(10, 100, 5))
    assert [rng.allows(v) for v in (9, 10, 12, 15, 100, 101)] == [False, True, False, True, True, False]
