"""PTPCamera against the simulated camera over real loopback TCP (PTP/IP)."""

import io
import random
import socket
import struct
import threading

import pytest

from btfkit.errors import ConfigError, DeviceError
from btfkit.rig.ptp.client import PTPCamera, exposure_from_ptp, exposure_to_ptp, fnumber_from_ptp, fnumber_to_ptp
from btfkit.rig.ptp.codes import DataType, DevicePropCode, EventCode, OperationCode, PropForm, ResponseCode
from btfkit.rig.ptp.errors import (DeviceBusyError, InvalidPropValueError, PTPConnectionError, PTPTimeoutError,
                                   SessionNotOpenError, StoreFullError)
from btfkit.rig.ptp.ptpip import PacketType, PTPIPTransport, encode_name, pack_packet
from btfkit.rig.ptp.transport import open_transport, parse_ptpip_url
from btfkit.rig.sim.ptp_responder import STORAGE_ID, PTPResponder
from btfkit.rig.sim.ptpip_server import PTPIPServer

TIMEOUT = 2.0  # generous for loopback on a loaded 2-core machine, short enough to fail fast
OBJECT_SIZE = 5 * 1024 * 1024


class Renderer:
    """Deterministic stand-in for the optics: seeded bytes, records what it was asked."""

    def __init__(self, size=4096, seed=1):
        self.size, self.seed, self.calls = size, seed, []

    def __call__(self, exposure_s, iso):
        self.calls.append((exposure_s, iso))
        return random.Random(self.seed + len(self.calls)).randbytes(self.size)


@pytest.fixture(params=["shared-port", "separate-event-port"])
def rig(request):
    render = Renderer()
    responder = PTPResponder(render, seed=3)
    server = PTPIPServer(responder, event_port=None if request.param == "shared-port" else 0).start()
    cams = []

    def connect(**kw):
        cam = PTPCamera(open_transport(server.url, timeout=TIMEOUT), timeout=TIMEOUT, busy_backoff_s=0.001, **kw)
        cams.append(cam)
        return cam

    yield responder, server, connect, render
    for cam in cams:
        cam.transport.close()
    server.stop()


def test_url_forms():
    assert parse_ptpip_url("ptpip://10.0.0.2:1234?event_port=1235") == ("10.0.0.2", 1234, 1235)
    assert parse_ptpip_url("ptpip://cam.local") == ("cam.local", 15740, None)
    assert parse_ptpip_url("ptpip:192.0.2.10:15740") == ("192.0.2.10", 15740, None)
    assert parse_ptpip_url("ptpip:127.0.0.1:5:6") == ("127.0.0.1", 5, 6)
    for bad in ("ptpip:", "ptpip:h:x", "ptpip://h:99999999"):
        with pytest.raises(ConfigError, match="camera address"):
            parse_ptpip_url(bad)
    with pytest.raises(ConfigError, match="unknown transport 'serial'"):
        open_transport("serial:/dev/ttyS0")


def test_unit_conversions():
    # 0.1 ms units: a round trip is exact to half a unit
    for seconds in (1e-4, 1 / 8000, 1 / 3, 0.0125, 30.0):
        assert abs(exposure_from_ptp(exposure_to_ptp(seconds)) - seconds) <= 0.5e-4
    assert exposure_to_ptp(0.0125) == 125 and exposure_to_ptp(30) == 300_000
    assert fnumber_to_ptp(5.6) == 560 and fnumber_from_ptp(280) == 2.8
    for bad in (0.0, -1.0, float("nan"), float("inf"), 4e-5, 1e6):
        with pytest.raises(DeviceError, match="ExposureTime"):
            exposure_to_ptp(bad)
    for bad in (0.0, float("nan"), 1000.0):
        with pytest.raises(DeviceError, match="FNumber"):
            fnumber_to_ptp(bad)


def test_session_and_every_operation(rig):
    responder, server, connect, render = rig
    cam = connect()
    info = cam.get_device_info()
    assert info.vendor_extension_id == 0 and info.manufacturer == "btfkit" and info.serial_number == "SIM00001"
    assert OperationCode.INITIATE_CAPTURE in info.operations_supported
    with pytest.raises(SessionNotOpenError, match="GET_STORAGE_IDS.*SESSION_NOT_OPEN"):
        cam.get_storage_ids()
    cam.open_session()
    cam.open_session()  # SessionAlreadyOpened counts as success
    assert cam.get_storage_ids() == [STORAGE_ID]
    storage = cam.get_storage_info(STORAGE_ID)
    assert storage.max_capacity == responder.capacity_bytes == storage.free_space_bytes
    assert cam.get_object_handles() == []

    handle, obj = cam.capture(timeout=TIMEOUT)
    assert obj.compressed_size == render.size and obj.filename.endswith(".DNG")
    assert cam.get_object_handles() == [handle]
    assert cam.get_storage_info(STORAGE_ID).free_space_bytes == responder.capacity_bytes - render.size
    assert cam.get_object(handle) == responder.rendered[0]
    cam.delete_object(handle)
    assert cam.get_object_handles() == []
    cam.close_session()

    # transaction ids: OpenSession with 0, then 1, 2, … without gaps
    log = responder.operations_log
    opens = [i for i, (code, _, _) in enumerate(log) if code == OperationCode.OPEN_SESSION]
    assert log[opens[0]][1] == 0 and log[opens[0]][2] == (1,)
    tids = [tid for _, tid, _ in log[opens[1] + 1 :]]
    assert tids == list(range(1, len(tids) + 1))


def test_large_object_is_streamed_to_a_file(rig):
    responder, server, connect, render = rig
    render.size = OBJECT_SIZE
    cam = connect()
    cam.open_session()
    handle, info = cam.capture(timeout=TIMEOUT)

    class Recorder(io.BytesIO):
        sizes = []

        def write(self, b):
            self.sizes.append(len(b))
            return super().write(b)

    out = Recorder()
    assert cam.download(handle, info, out) == OBJECT_SIZE
    assert out.getvalue() == responder.rendered[0]
    # streamed: many bounded pieces, never the whole object at once
    assert len(out.sizes) > 1 and max(out.sizes) <= 1 << 20
    assert handle not in responder.objects  # download deletes by default


def test_properties_with_units(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    desc = cam.get_device_prop_desc(DevicePropCode.EXPOSURE_TIME)
    assert (desc.data_type, desc.form, desc.range) == (DataType.UINT32, PropForm.RANGE, (1, 300_000, 1))
    iso = cam.get_device_prop_desc(DevicePropCode.EXPOSURE_INDEX)
    assert iso.form == PropForm.ENUMERATION and 400 in iso.values
    assert cam.get_device_prop_desc(DevicePropCode.FNUMBER).data_type == DataType.UINT16

    cam.set_exposure_time(1 / 80)
    cam.set_iso(400)
    cam.set_fnumber(5.6)
    assert responder.prop_value(DevicePropCode.EXPOSURE_TIME) == 125
    assert responder.prop_value(DevicePropCode.EXPOSURE_INDEX) == 400
    assert responder.prop_value(DevicePropCode.FNUMBER) == 560
    assert cam.get_exposure_time() == pytest.approx(0.0125, abs=0.5e-4)
    assert (cam.get_iso(), cam.get_fnumber()) == (400, 5.6)
    cam.capture(timeout=TIMEOUT)
    assert render.calls[-1] == (pytest.approx(0.0125, abs=0.5e-4), 400)  # the frame used the settings

    with pytest.raises(InvalidPropValueError, match="INVALID_DEVICE_PROP_VALUE"):
        cam.set_iso(500)  # not in the enumeration
    with pytest.raises(InvalidPropValueError):
        cam.set_exposure_time(31.0)  # above the range
    assert responder.prop_value(DevicePropCode.EXPOSURE_INDEX) == 400


def test_busy_is_retried_then_succeeds(rig):
    responder, server, connect, render = rig
    cam = connect(busy_retries=4)
    cam.open_session()
    responder.faults.busy_next = 4
    assert cam.get_storage_ids() == [STORAGE_ID]
    busy_ops = [c for c, _, _ in responder.operations_log if c == OperationCode.GET_STORAGE_IDS]
    assert len(busy_ops) == 5


def test_busy_beyond_the_limit_fails_clearly(rig):
    responder, server, connect, render = rig
    cam = connect(busy_retries=2)
    cam.open_session()
    responder.faults.busy_next = 10
    with pytest.raises(DeviceBusyError, match="DEVICE_BUSY.*still busy after 2 retries") as exc:
        cam.get_storage_ids()
    assert exc.value.retryable and exc.value.code == ResponseCode.DEVICE_BUSY
    responder.faults.busy_next = 0
    assert cam.get_storage_ids() == [STORAGE_ID]  # the session survives


def test_capture_without_object_times_out(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    responder.faults.capture_without_object = True
    with pytest.raises(PTPTimeoutError, match="no ObjectAdded within 0.3 s"):
        cam.capture(timeout=0.3)
    responder.faults.capture_without_object = False
    handle, _ = cam.capture(timeout=TIMEOUT)  # the camera works again on the same session
    assert handle in responder.objects


def test_truncated_object_is_an_error(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    handle, info = cam.capture(timeout=TIMEOUT)
    responder.faults.truncate_next_object = True
    sink = io.BytesIO()
    with pytest.raises(PTPConnectionError, match=f"ended after {render.size // 2} of {render.size} announced bytes"):
        cam.download(handle, info, sink)
    assert handle in responder.objects  # not deleted: it can be fetched again after reconnecting
    cam2 = connect()
    cam2.open_session()
    assert cam2.download(handle) == responder.rendered[0]


def test_corrupted_object_is_delivered_as_served(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    handle, info = cam.capture(timeout=TIMEOUT)
    responder.faults.corrupt_next_object = True
    got = cam.download(handle, info)
    # PTP has no checksum: the length is right, the bytes are the seeded corruption
    assert len(got) == info.compressed_size and got == responder.corrupted(responder.rendered[0], handle)
    assert sum(a != b for a, b in zip(got, responder.rendered[0])) == 16


def test_store_full(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    responder.faults.store_full = True
    assert cam.get_storage_info(STORAGE_ID).free_space_bytes == 0
    with pytest.raises(StoreFullError, match="INITIATE_CAPTURE.*STORE_FULL"):
        cam.capture(timeout=TIMEOUT)
    responder.faults.store_full = False
    responder.queue_event(EventCode.STORE_FULL)
    responder.faults.capture_without_object = True
    with pytest.raises(StoreFullError, match="card full"):  # StoreFull as an event during capture
        cam.capture(timeout=TIMEOUT)


def test_dropped_connection_then_reconnect(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    handle, _ = cam.capture(timeout=TIMEOUT)
    responder.faults.drop_next = True
    with pytest.raises(PTPConnectionError, match="peer closed"):
        cam.get_object_handles()
    with pytest.raises(PTPConnectionError, match="transport is closed"):
        cam.get_object_handles()
    cam2 = connect()  # reconnect: a new transport and a new session; the card kept its objects
    cam2.open_session()
    assert cam2.get_object_handles() == [handle]


def test_wait_event_times_out_and_filters(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    with pytest.raises(PTPTimeoutError, match="no event"):
        cam.wait_event([EventCode.OBJECT_ADDED], timeout=0.2)
    responder.queue_event(EventCode.DEVICE_RESET, 7)
    responder.queue_event(EventCode.OBJECT_ADDED, 8, (42,))
    event = cam.wait_event([EventCode.OBJECT_ADDED], timeout=TIMEOUT)
    assert (event.code, event.transaction_id, event.params) == (EventCode.OBJECT_ADDED, 8, (42,))


def test_server_stop_fails_a_waiting_client(rig):
    responder, server, connect, render = rig
    cam = connect()
    cam.open_session()
    server.stop()
    with pytest.raises(PTPConnectionError):
        cam.get_storage_ids()


# -- the PTP/IP framing against a hand-written peer -----------------------------


def read_packet(conn):
    def exact(n):
        out = b""
        while len(out) < n:
            chunk = conn.recv(n - len(out))
            assert chunk, "initiator closed"
            out += chunk
        return out

    length, ptype = struct.unpack("<II", exact(8))
    return ptype, exact(length - 8)


def byte_by_byte(conn, data):
    for i in range(len(data)):
        conn.sendall(data[i : i + 1])


def scripted_peer(script, dribble=False, init_reply=None):
    """A hand-written PTP/IP camera: the handshake, then ``script(command_conn)``; returns its port.

    ``dribble`` sends the acks one byte at a time; ``init_reply`` replaces
    the InitCommandAck (to test refusals and garbage).
    """
    listener = socket.create_server(("127.0.0.1", 0))

    def run():
        conns = []
        try:
            cmd, _ = listener.accept()
            conns.append(cmd)
            send = (lambda d: byte_by_byte(cmd, d)) if dribble else cmd.sendall
            ptype, body = read_packet(cmd)
            assert ptype == PacketType.INIT_COMMAND_REQUEST and len(body) >= 16
            if init_reply is not None:
                cmd.sendall(init_reply)
                return
            send(pack_packet(PacketType.INIT_COMMAND_ACK, struct.pack("<I", 1) + bytes(16) + encode_name("peer")))
            evt, _ = listener.accept()
            conns.append(evt)
            ptype, body = read_packet(evt)
            assert ptype == PacketType.INIT_EVENT_REQUEST and body == struct.pack("<I", 1)
            ack = pack_packet(PacketType.INIT_EVENT_ACK)
            byte_by_byte(evt, ack) if dribble else evt.sendall(ack)
            script(cmd)
        finally:
            for c in conns:
                c.close()
            listener.close()

    threading.Thread(target=run, daemon=True).start()
    return listener.getsockname()[1]


def test_partial_reads_are_accumulated():
    payload = bytes(range(256)) * 3

    def script(conn):
        ptype, body = read_packet(conn)
        phase, code, tid = struct.unpack_from("<IHI", body)
        byte_by_byte(conn, pack_packet(PacketType.START_DATA, struct.pack("<IQ", tid, len(payload)))
                     + pack_packet(PacketType.DATA, struct.pack("<I", tid) + payload[:100])
                     + pack_packet(PacketType.END_DATA, struct.pack("<I", tid) + payload[100:])
                     + pack_packet(PacketType.OPERATION_RESPONSE, struct.pack("<HI", 0x2001, tid)))

    port = scripted_peer(script, dribble=True)
    t = PTPIPTransport("127.0.0.1", port, timeout=TIMEOUT)
    assert t.camera_name == "peer"
    parts = []
    response = t.transact(0x1009, 5, (1,), data_in=parts.append, timeout=TIMEOUT)
    assert (response.code, response.transaction_id) == (0x2001, 5) and b"".join(parts) == payload
    t.close()


def test_peer_closing_mid_packet_is_a_device_error():
    def script(conn):
        read_packet(conn)
        conn.sendall(pack_packet(PacketType.OPERATION_RESPONSE, struct.pack("<HI", 0x2001, 1))[:7])

    t = PTPIPTransport("127.0.0.1", scripted_peer(script), timeout=TIMEOUT)
    with pytest.raises(DeviceError, match="peer closed the connection mid-packet"):
        t.transact(0x1004, 1, timeout=TIMEOUT)


def test_silent_peer_times_out():
    done = threading.Event()

    def script(conn):
        done.wait(5)

    t = PTPIPTransport("127.0.0.1", scripted_peer(script), timeout=TIMEOUT)
    with pytest.raises(PTPTimeoutError, match="timed out"):
        t.transact(0x1004, 1, timeout=0.2)
    assert t.closed  # a timed-out transaction gives the wire up: later bytes would be out of step
    done.set()


def test_init_fail_and_garbage():
    refuse = pack_packet(PacketType.INIT_FAIL, struct.pack("<I", 2))
    with pytest.raises(PTPConnectionError, match="InitFail, reason 2"):
        PTPIPTransport("127.0.0.1", scripted_peer(None, init_reply=refuse), timeout=TIMEOUT)
    garbage = struct.pack("<II", 3, 2)  # a length shorter than the header
    with pytest.raises(PTPConnectionError, match="header says length 3"):
        PTPIPTransport("127.0.0.1", scripted_peer(None, init_reply=garbage), timeout=TIMEOUT)


def test_connection_refused_is_a_device_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(PTPConnectionError, match=f"127.0.0.1:{port}"):
        open_transport(f"ptpip://127.0.0.1:{port}", timeout=TIMEOUT)
