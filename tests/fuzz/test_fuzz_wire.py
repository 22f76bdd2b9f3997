"""Fuzzing the readers of bytes from devices: PTP containers and datasets,
PTP/IP packets, the light protocol's frames, ENTTEC DMX messages."""

import socket
import struct

from hypothesis import given
from hypothesis import strategies as st

from btfkit.rig.lights.dmx import MessageReader, pack_message
from btfkit.rig.lights.protocol import (Identity, Reply, Request, decode_reply, decode_request, encode_reply,
                                        encode_request, format_identity, format_state, parse_identity, parse_state)
from btfkit.rig.ptp.codes import DataType, DevicePropCode, ObjectFormat, PropForm
from btfkit.rig.ptp.container import (DeviceInfo, DevicePropDesc, ObjectInfo, StorageInfo, pack_container,
                                      unpack_container)
from btfkit.rig.ptp.ptpip import PacketStream, PacketType, PTPIPTransport, pack_packet
from btfkit.rig.sim.ptp_responder import PTPResponder

from .conftest import fuzz_settings, mutated, run_case

# ---------------------------------------------------------------- PTP containers and datasets

_RESPONDER = PTPResponder(lambda exposure_s, iso: b"", serial="FUZZ0001")
_DATASETS = {
    "DeviceInfo": (DeviceInfo, _RESPONDER.device_info().encode()),
    "StorageInfo": (StorageInfo, StorageInfo(max_capacity=1 << 30, free_space_bytes=1 << 29,
                                             free_space_images=0xFFFFFFFF).encode()),
    "ObjectInfo": (ObjectInfo, ObjectInfo(storage_id=0x10001, object_format=ObjectFormat.TIFF_EP, compressed_size=12345,
                                          parent_object=0, sequence_number=0, filename="BTF00001.DNG",
                                          capture_date="20250101T000000", modification_date="20250101T000000").encode()),
    "DevicePropDesc": (DevicePropDesc, DevicePropDesc(DevicePropCode.EXPOSURE_TIME, DataType.UINT32, 1, 100, 100,
                                                      PropForm.RANGE, range=(1, 300_000, 1)).encode()),
    "DevicePropDesc enum": (DevicePropDesc, DevicePropDesc(DevicePropCode.EXPOSURE_INDEX, DataType.UINT16, 1, 100, 100,
                                                           PropForm.ENUMERATION, values=[100, 200, 400]).encode()),
}
_CONTAINERS = [pack_container(1, 0x1001, 7, (1, 2, 3)), pack_container(3, 0x2001, 7, (5,)),
               pack_container(2, 0x1009, 9, payload=bytes(range(40))), pack_container(4, 0x4002, 0, (17,))]


@fuzz_settings(400)
@given(st.sampled_from(sorted(_DATASETS)).flatmap(lambda k: st.tuples(st.just(k), mutated(_DATASETS[k][1], focus=64))))
def test_ptp_datasets(case):
    name, data = case
    run_case("PTP datasets", _DATASETS[name][0].decode, data)


@fuzz_settings(300)
@given(st.sampled_from(_CONTAINERS).flatmap(lambda seed: mutated(seed, focus=16)) | st.binary(max_size=40))
def test_ptp_containers(data):
    run_case("PTP containers", unpack_container, data)


# ---------------------------------------------------------------- PTP/IP packets


def _transaction_bytes(payload: bytes, tid: int = 1) -> bytes:
    return (pack_packet(PacketType.START_DATA, struct.pack("<IQ", tid, len(payload)))
            + pack_packet(PacketType.DATA, struct.pack("<I", tid) + payload[:50])
            + pack_packet(PacketType.END_DATA, struct.pack("<I", tid) + payload[50:])
            + pack_packet(PacketType.OPERATION_RESPONSE, struct.pack("<HII", 0x2001, tid, 42)))


_COMMAND_SEEDS = [_transaction_bytes(bytes(range(200))),
                  pack_packet(PacketType.PING) + pack_packet(PacketType.OPERATION_RESPONSE, struct.pack("<HI", 0x2001, 1)),
                  pack_packet(PacketType.OPERATION_RESPONSE, struct.pack("<HI", 0x2019, 1))]
_EVENT_SEEDS = [pack_packet(PacketType.EVENT, struct.pack("<HII", 0x4002, 1, 0x10)),
                pack_packet(PacketType.PING) + pack_packet(PacketType.EVENT, struct.pack("<HI", 0x400D, 1))]


def _transport_over(data: bytes) -> tuple[PTPIPTransport, socket.socket]:
    """The real PTP/IP transport; both of its connections read ``data`` from a peer that then hangs up."""
    t = PTPIPTransport.__new__(PTPIPTransport)
    t.closed = False
    ours, theirs = socket.socketpair()
    theirs.sendall(data)
    theirs.shutdown(socket.SHUT_WR)
    t._cmd = PacketStream(ours, "command connection")
    t._evt = PacketStream(ours, "event connection")
    return t, theirs


def _ptpip_transaction(data: bytes):
    t, peer = _transport_over(data)
    try:
        got = []
        return t.transact(0x1009, 1, (1,), data_in=got.append, timeout=5.0, data_limit=1 << 20), b"".join(got)
    finally:
        t.close()
        peer.close()


def _ptpip_event(data: bytes):
    t, peer = _transport_over(data)
    try:
        return t.read_event(5.0)
    finally:
        t.close()
        peer.close()


@fuzz_settings(300)
@given(st.sampled_from(_COMMAND_SEEDS).flatmap(lambda s: mutated(s, focus=40)))
def test_ptpip_transactions(data):
    run_case("PTP/IP transactions", _ptpip_transaction, data)


@fuzz_settings(200)
@given(st.sampled_from(_EVENT_SEEDS).flatmap(lambda s: mutated(s, max_ops=3)))
def test_ptpip_events(data):
    run_case("PTP/IP events", _ptpip_event, data)


# ---------------------------------------------------------------- light controller

_LINES = [encode_reply(Reply(5, True, None, format_state({0: 1000, 7: 20}))),
          encode_reply(Reply(9, False, "CHK")),
          encode_reply(Reply(None, False, "FRM")),
          encode_reply(Reply(1, True, None, format_identity(Identity("btfkit-led", "L123", "1.2", 64, 10.0)))),
          encode_request(Request(3, "SET", ("4", "1000")))]


def _light_line(line: bytes):
    if line.startswith(b">"):
        return decode_request(line)
    reply = decode_reply(line)
    if reply.ok and reply.data and ":" in reply.data[0]:
        return parse_state(reply.data)
    if reply.ok and reply.data:
        return parse_identity(reply.data)
    return reply


@fuzz_settings(400)
@given(st.sampled_from(_LINES).flatmap(lambda s: mutated(s, max_ops=3)) | st.binary(max_size=80))
def test_light_protocol_frames(line):
    run_case("light protocol frames", _light_line, line)


_DMX = pack_message(6, bytes(range(1, 30))) + pack_message(10, b"\x01\x02\x03\x04") + pack_message(3, b"\x00" * 5)


def _dmx_stream(data: bytes):
    reader = MessageReader()
    out = []
    for i in range(0, len(data), 7):  # as a serial port hands it over, in pieces
        out += reader.feed(data[i:i + 7])
    return out, reader.skipped


@fuzz_settings(200)
@given(mutated(_DMX, max_ops=8))
def test_dmx_messages(data):
    run_case("ENTTEC DMX messages", _dmx_stream, data)
