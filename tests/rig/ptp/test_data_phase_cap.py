"""A data phase is capped before it is read: at the object's size from
ObjectInfo for GetObject, at a dataset maximum otherwise (PTP/IP and USB)."""

import dataclasses
import random
import resource
import socket
import struct
import threading

import pytest

from btfkit.rig.ptp.client import MAX_DATASET_BYTES, PTPCamera
from btfkit.rig.ptp.errors import DataPhaseTooLargeError
from btfkit.rig.ptp.ptpip import PacketType, PTPIPTransport, encode_name, pack_packet
from btfkit.rig.ptp.transport import open_transport
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.timing import TimingModel
from btfkit.rig.sim.usb_backend import SimUSBBackend

from .test_client_server import read_packet, scripted_peer

TIMEOUT = 5.0


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def test_ptpip_start_data_announcing_2_to_the_40_is_refused_unread():
    sent = []

    def script(conn):
        _, body = read_packet(conn)
        _, _, tid = struct.unpack_from("<IHI", body)
        conn.sendall(pack_packet(PacketType.START_DATA, struct.pack("<IQ", tid, 1 << 40)))
        chunk = pack_packet(PacketType.DATA, struct.pack("<I", tid) + bytes(1 << 20))
        try:
            for _ in range(400):  # 400 MB if the client kept reading
                conn.sendall(chunk)
                sent.append(len(chunk))
        except OSError:
            pass  # the client gave the wire up

    t = PTPIPTransport("127.0.0.1", scripted_peer(script), timeout=TIMEOUT)
    before = _rss_mb()
    parts = []
    with pytest.raises(DataPhaseTooLargeError, match=r"announces 1099511627776 bytes, more than the 16777216"):
        t.transact(0x1008, 1, (1,), data_in=parts.append, timeout=TIMEOUT, data_limit=MAX_DATASET_BYTES)
    assert parts == [] and t.closed
    assert _rss_mb() - before < 64  # nothing of the announced phase was buffered


def test_ptpip_unknown_length_data_phase_stops_at_the_limit():
    def script(conn):
        _, body = read_packet(conn)
        _, _, tid = struct.unpack_from("<IHI", body)
        conn.sendall(pack_packet(PacketType.START_DATA, struct.pack("<IQ", tid, (1 << 64) - 1)))
        try:
            for _ in range(64):
                conn.sendall(pack_packet(PacketType.DATA, struct.pack("<I", tid) + bytes(1 << 16)))
        except OSError:
            pass

    t = PTPIPTransport("127.0.0.1", scripted_peer(script), timeout=TIMEOUT)
    got = []
    with pytest.raises(DataPhaseTooLargeError, match="more than the 100000 bytes"):
        t.transact(0x1009, 1, (1,), data_in=got.append, timeout=TIMEOUT, data_limit=100_000)
    assert sum(map(len, got)) <= 100_000


class _Renderer:
    def __init__(self, size):
        self.size = size

    def __call__(self, exposure_s, iso):
        return random.Random(1).randbytes(self.size)


@pytest.mark.parametrize("wire", ["usb", "ptpip"])
def test_object_larger_than_its_object_info_is_refused_before_download(wire):
    responder = PTPResponder(_Renderer(3 << 20), serial="CAP1", seed=1)
    if wire == "usb":
        backend = SimUSBBackend([responder], timing=TimingModel.instant())
        transport = open_transport("usb:CAP1", timeout=TIMEOUT, backend=backend)
        server = None
    else:
        from btfkit.rig.sim.ptpip_server import PTPIPServer

        server = PTPIPServer(responder).start()
        transport = open_transport(server.url, timeout=TIMEOUT)
    cam = PTPCamera(transport, timeout=TIMEOUT)
    try:
        cam.open_session()
        handle, info = cam.capture(timeout=TIMEOUT)
        # a camera whose ObjectInfo says 1000 bytes and whose GetObject sends 3 MB
        small = dataclasses.replace(info, compressed_size=1000)
        received = []
        with pytest.raises(DataPhaseTooLargeError, match="more than the 1000"):
            cam.get_object(handle, received.append, expected_size=small.compressed_size)
        assert sum(map(len, received)) == 0
        # an object ObjectInfo says is over the configured maximum is not asked for
        cam2 = PTPCamera(open_transport(f"usb:CAP1", timeout=TIMEOUT, backend=backend) if wire == "usb"
                         else open_transport(server.url, timeout=TIMEOUT), timeout=TIMEOUT, max_object_bytes=1 << 20)
        with pytest.raises(DataPhaseTooLargeError, match="more than the 1048576-byte limit"):
            cam2.get_object(handle, expected_size=3 << 20)
        cam2.transport.close()
    finally:
        cam.transport.close()
        if server is not None:
            server.stop()
