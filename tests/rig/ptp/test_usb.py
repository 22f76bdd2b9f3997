"""PTPCamera over USB: the pyusb transport against simulated cameras behind a pyusb backend.

The transport is driven through pyusb's own ``usb.core`` with
:class:`SimUSBBackend` in place of libusb, so descriptors, string requests,
interface claiming, bulk/interrupt transfers and class requests all go the
way they go on a cable.
"""

import errno
import hashlib
import random
import threading

import pytest
import usb.control
import usb.core
import usb.util

from btfkit.errors import DeviceError
from btfkit.rig.ptp.client import PTPCamera
from btfkit.rig.ptp.codes import DevicePropCode, EventCode, OperationCode as Op, ResponseCode
from btfkit.rig.ptp.errors import (DeviceBusyError, InvalidPropValueError, PTPConnectionError, PTPResponseError,
                                   PTPTimeoutError, SessionNotOpenError, StoreFullError)
from btfkit.rig.ptp.transport import open_transport
from btfkit.rig.ptp.usb import READ_CHUNK, WRITE_CHUNK, USBTransport, list_usb_cameras
from btfkit.rig.sim.ptp_responder import STORAGE_ID, PTPResponder
from btfkit.rig.sim.timing import PACKET_SIZE, TimingModel
from btfkit.rig.sim.usb_backend import BULK_IN, BULK_OUT, INTERRUPT_IN, PRODUCT_ID, VENDOR_ID, SimUSBBackend

TIMEOUT = 2.0  # generous for a loaded 2-core machine; the simulator answers in about a millisecond
SERIAL = "SIM00001"


class Renderer:
    """Deterministic stand-in for the optics: seeded bytes of a settable size."""

    def __init__(self, size=4096, seed=1):
        self.size, self.seed, self.calls = size, seed, []

    def __call__(self, exposure_s, iso):
        self.calls.append((exposure_s, iso))
        return random.Random(self.seed + len(self.calls)).randbytes(self.size)


class Rig:
    def __init__(self, backend, serial=SERIAL):
        self.backend = backend
        self.camera = backend.camera(serial)
        self.responder = self.camera.responder
        self.render = self.responder.render
        self.serial = serial
        self.cams = []

    def connect(self, **kw):
        transport = open_transport(f"usb:{self.serial}", timeout=TIMEOUT, backend=self.backend)
        cam = PTPCamera(transport, timeout=TIMEOUT, busy_backoff_s=0.001, **kw)
        self.cams.append(cam)
        return cam

    def close(self):
        for cam in self.cams:
            cam.transport.close()


@pytest.fixture
def rig():
    backend = SimUSBBackend([PTPResponder(Renderer(), serial=SERIAL, seed=3)], timing=TimingModel.instant())
    r = Rig(backend)
    yield r
    r.close()


def capture_object(rig, cam, size):
    rig.render.size = size
    return cam.capture(timeout=TIMEOUT)


# -- enumeration, descriptors, opening ------------------------------------------------


def test_descriptors_as_pyusb_sees_them():
    responders = [PTPResponder(Renderer(), serial=f"CAM{i}") for i in range(3)]
    backend = SimUSBBackend(responders, cameras_per_bus=2, timing=TimingModel.instant())
    devices = list(usb.core.find(find_all=True, backend=backend))
    hubs = [d for d in devices if d.bDeviceClass == 9]
    cams = [d for d in devices if d.idVendor == VENDOR_ID]
    assert len(hubs) == 2 and len(cams) == 3  # a root hub per bus, 2 + 1 cameras
    dev = cams[0]
    assert (dev.idProduct, dev.bcdUSB, dev.bNumConfigurations) == (PRODUCT_ID, 0x0200, 1)
    assert dev.speed == usb.util.SPEED_HIGH
    assert dev.langids == (0x0409,)
    assert (dev.serial_number, dev.manufacturer, dev.product) == ("CAM0", "btfkit", "btfkit simulated dome camera")
    assert dev.parent.bDeviceClass == 9 and dev.parent.bus == dev.bus
    intf = dev[0][(0, 0)]
    assert (intf.bInterfaceClass, intf.bInterfaceSubClass, intf.bInterfaceProtocol) == (6, 1, 1)
    eps = {e.bEndpointAddress: (usb.util.endpoint_type(e.bmAttributes), e.wMaxPacketSize) for e in intf}
    assert eps == {BULK_IN: (usb.util.ENDPOINT_TYPE_BULK, 512), BULK_OUT: (usb.util.ENDPOINT_TYPE_BULK, 512),
                   INTERRUPT_IN: (usb.util.ENDPOINT_TYPE_INTR, 64)}
    assert dev[0].wTotalLength == 9 + 9 + 3 * 7
    raw = usb.control.get_descriptor(dev, 18, usb.util.DESC_TYPE_DEVICE, 0)
    assert bytes(raw[8:12]) == bytes([0x09, 0x12, 0x01, 0x00])  # idVendor, idProduct little-endian
    usb.util.dispose_resources(dev)

    infos = list_usb_cameras(backend)
    assert [(i.serial, i.bus) for i in infos] == [("CAM0", 1), ("CAM1", 1), ("CAM2", 2)]
    assert infos[0].manufacturer == "btfkit" and infos[0].url == "usb:CAM0"
    assert len({(i.bus, i.address) for i in infos}) == 3


def test_opening_by_serial_and_its_errors():
    responders = [PTPResponder(Renderer(), serial=s) for s in ("A1", "B2")]
    backend = SimUSBBackend(responders, timing=TimingModel.instant())
    with pytest.raises(DeviceError, match=r"no USB camera with serial number 'ZZ' \(found: A1, B2\)"):
        open_transport("usb:ZZ", backend=backend)
    with pytest.raises(DeviceError, match=r"2 USB cameras found \(A1, B2\); name one as usb:SERIAL"):
        open_transport("usb:", backend=backend)
    with open_transport("usb:B2", backend=backend) as t:
        assert isinstance(t, USBTransport) and t.serial == "B2"
        assert PTPCamera(t, timeout=TIMEOUT).get_device_info().serial_number == "B2"
    backend.camera("A1").unplug()
    with open_transport("usb:", backend=backend) as t:  # the only camera left
        assert t.serial == "B2"


def test_real_libusb_backend_reports_missing_camera():
    # pyusb's default backend lookup (libusb-1.0 from the Debian package): no simulated camera there
    with pytest.raises(DeviceError, match="no USB camera with serial number 'NO-SUCH-CAMERA'"):
        open_transport("usb:NO-SUCH-CAMERA")


def test_second_opener_cannot_claim_the_interface(rig):
    rig.connect()
    with pytest.raises(PTPConnectionError, match="cannot claim the still-image interface.*Resource busy"):
        rig.connect()


def test_kernel_driver_unconfigured_and_interface_not_first():
    backend = SimUSBBackend(timing=TimingModel.instant())
    camera = backend.add_camera(PTPResponder(Renderer(), serial="K1"), interface_number=1, configured=False,
                                kernel_driver=True)
    t = open_transport("usb:K1", backend=backend, timeout=TIMEOUT)
    assert camera.kernel_driver_detached == 1 and camera.device.configuration == 1
    assert t.interface_number == 1
    assert t.device_status().code == ResponseCode.OK  # class requests carry wIndex = 1 (else: stall)
    cam = PTPCamera(t, timeout=TIMEOUT)
    cam.open_session()
    assert cam.get_storage_ids() == [STORAGE_ID]
    cam.close()
    assert 1 in camera.device.kernel_driver  # handed back to the kernel driver


# -- every operation, as over PTP/IP ----------------------------------------------------


def test_session_and_every_operation(rig):
    responder, cam = rig.responder, rig.connect()
    info = cam.get_device_info()
    assert info.vendor_extension_id == 0 and info.manufacturer == "btfkit" and info.serial_number == SERIAL
    with pytest.raises(SessionNotOpenError, match="GET_STORAGE_IDS.*SESSION_NOT_OPEN"):
        cam.get_storage_ids()
    cam.open_session()
    cam.open_session()  # SessionAlreadyOpened counts as success
    assert cam.get_storage_ids() == [STORAGE_ID]
    storage = cam.get_storage_info(STORAGE_ID)
    assert storage.max_capacity == responder.capacity_bytes == storage.free_space_bytes
    assert cam.get_object_handles() == []

    handle, obj = cam.capture(timeout=TIMEOUT)
    assert obj.compressed_size == rig.render.size and obj.filename.endswith(".DNG")
    assert cam.get_object_handles() == [handle]
    assert cam.get_storage_info(STORAGE_ID).free_space_bytes == responder.capacity_bytes - rig.render.size
    assert cam.get_object(handle) == responder.rendered[0]
    cam.delete_object(handle)
    assert cam.get_object_handles() == []
    cam.close_session()

    log = responder.operations_log
    opens = [i for i, (code, _, _) in enumerate(log) if code == Op.OPEN_SESSION]
    assert log[opens[0]][1] == 0 and log[opens[0]][2] == (1,)
    tids = [tid for _, tid, _ in log[opens[1] + 1 :]]
    assert tids == list(range(1, len(tids) + 1))


def test_large_object_is_streamed_to_a_file(rig, tmp_path):
    cam = rig.connect()
    cam.open_session()
    size = 3 * READ_CHUNK + 7
    handle, info = capture_object(rig, cam, size)
    sizes = []
    path = tmp_path / "frame.dng"
    with open(path, "wb") as f:
        def write(piece):
            sizes.append(len(piece))
            f.write(piece)
        assert cam.download(handle, info, write) == size
    assert hashlib.sha256(path.read_bytes()).digest() == hashlib.sha256(rig.responder.rendered[0]).digest()
    assert len(sizes) >= 4 and max(sizes) <= READ_CHUNK  # streamed in transfer-sized pieces
    assert handle not in rig.responder.objects


def test_partial_object(rig):
    cam = rig.connect()
    cam.open_session()
    handle, _ = capture_object(rig, cam, 10_000)
    blob = rig.responder.rendered[0]
    for offset, count in ((0, 100), (1234, 5000), (9_990, 100), (20_000, 10)):
        parts = []
        response = cam.transact(Op.GET_PARTIAL_OBJECT, (handle, offset, count), data_in=parts.append)
        expected = blob[offset : offset + count]
        assert b"".join(parts) == expected and response.params == (len(expected),)


def test_properties_with_units(rig):
    cam = rig.connect()
    cam.open_session()
    desc = cam.get_device_prop_desc(DevicePropCode.EXPOSURE_TIME)
    assert desc.range == (1, 300_000, 1)
    assert 400 in cam.get_device_prop_desc(DevicePropCode.EXPOSURE_INDEX).values
    cam.set_exposure_time(1 / 80)
    cam.set_iso(400)
    cam.set_fnumber(5.6)
    assert [rig.responder.prop_value(c) for c in (DevicePropCode.EXPOSURE_TIME, DevicePropCode.EXPOSURE_INDEX,
                                                  DevicePropCode.FNUMBER)] == [125, 400, 560]
    assert cam.get_exposure_time() == pytest.approx(0.0125, abs=0.5e-4)
    assert (cam.get_iso(), cam.get_fnumber()) == (400, 5.6)
    cam.capture(timeout=TIMEOUT)
    assert rig.render.calls[-1] == (pytest.approx(0.0125, abs=0.5e-4), 400)
    with pytest.raises(InvalidPropValueError, match="INVALID_DEVICE_PROP_VALUE"):
        cam.set_iso(500)
    assert rig.responder.prop_value(DevicePropCode.EXPOSURE_INDEX) == 400
    assert rig.camera.data_out_log[-1] == (500).to_bytes(2, "little")  # the data phase as the camera got it


def test_busy_is_retried_then_succeeds(rig):
    cam = rig.connect(busy_retries=4)
    cam.open_session()
    rig.responder.faults.busy_next = 4
    assert cam.get_storage_ids() == [STORAGE_ID]
    assert sum(c == Op.GET_STORAGE_IDS for c, _, _ in rig.responder.operations_log) == 5


def test_busy_beyond_the_limit_fails_clearly(rig):
    cam = rig.connect(busy_retries=2)
    cam.open_session()
    rig.responder.faults.busy_next = 10
    with pytest.raises(DeviceBusyError, match="still busy after 2 retries"):
        cam.get_storage_ids()
    rig.responder.faults.busy_next = 0
    assert cam.get_storage_ids() == [STORAGE_ID]


def test_capture_without_object_times_out(rig):
    cam = rig.connect()
    cam.open_session()
    rig.responder.faults.capture_without_object = True
    with pytest.raises(PTPTimeoutError, match="no ObjectAdded within 0.3 s"):
        cam.capture(timeout=0.3)
    rig.responder.faults.capture_without_object = False
    handle, _ = cam.capture(timeout=TIMEOUT)
    assert handle in rig.responder.objects


def test_store_full(rig):
    cam = rig.connect()
    cam.open_session()
    rig.responder.faults.store_full = True
    assert cam.get_storage_info(STORAGE_ID).free_space_bytes == 0
    with pytest.raises(StoreFullError, match="INITIATE_CAPTURE.*STORE_FULL"):
        cam.capture(timeout=TIMEOUT)
    rig.responder.faults.store_full = False
    rig.responder.queue_event(EventCode.STORE_FULL)
    rig.responder.faults.capture_without_object = True
    with pytest.raises(StoreFullError, match="card full"):
        cam.capture(timeout=TIMEOUT)


def test_wait_event_times_out_and_filters(rig):
    cam = rig.connect()
    cam.open_session()
    with pytest.raises(PTPTimeoutError, match="no event"):
        cam.wait_event([EventCode.OBJECT_ADDED], timeout=0.2)
    rig.responder.queue_event(EventCode.DEVICE_RESET, 7)
    rig.responder.queue_event(EventCode.OBJECT_ADDED, 8, (42, 43, 44))
    event = cam.wait_event([EventCode.OBJECT_ADDED], timeout=TIMEOUT)
    assert (event.code, event.transaction_id, event.params) == (EventCode.OBJECT_ADDED, 8, (42, 43, 44))


# -- zero-length packets ------------------------------------------------------------------

# payload sizes around container lengths (12-byte header + payload) that are exact multiples of 512,
# including containers of exactly one and two 512 KiB read chunks
ZLP_SIZES = [500, 499, 501, 512, 1012, 2 * 512 * 7 - 12, READ_CHUNK - 12, READ_CHUNK - 11, 2 * READ_CHUNK - 12]


@pytest.mark.parametrize("size", ZLP_SIZES)
def test_objects_round_trip_at_packet_boundaries(rig, size):
    cam = rig.connect()
    cam.open_session()
    handle, info = capture_object(rig, cam, size)
    before = rig.camera.zlps_sent
    assert cam.get_object(handle) == rig.responder.rendered[0]
    assert rig.camera.zlps_sent - before == ((12 + size) % PACKET_SIZE == 0)  # sent exactly when due, and consumed
    assert cam.get_object_handles() == [handle]  # the next container is read in step


@pytest.mark.parametrize("size", [500, READ_CHUNK - 12, 2 * READ_CHUNK - 12])
def test_camera_that_omits_the_zlp(rig, size):
    # the data container and the response then arrive run together (or the response lands in
    # the read meant for the ZLP): both are split off and kept for the next container
    cam = rig.connect()
    cam.open_session()
    handle, info = capture_object(rig, cam, size)
    rig.camera.usb_faults.omit_zlp = True
    before = rig.camera.zlps_sent
    assert cam.get_object(handle) == rig.responder.rendered[0]
    assert cam.get_object_handles() == [handle]
    assert rig.camera.zlps_sent == before


@pytest.mark.parametrize("size", [500, 499, 501, 1012, WRITE_CHUNK + 100, 2 * WRITE_CHUNK - 12])
def test_data_out_is_one_container_with_its_zlp(rig, size):
    cam = rig.connect()
    cam.open_session()
    payload = random.Random(size).randbytes(size)
    before = rig.camera.zlps_received
    response = cam.transport.transact(Op.SET_DEVICE_PROP_VALUE, 99, (DevicePropCode.EXPOSURE_TIME,),
                                      data_out=payload, timeout=TIMEOUT)
    assert response.transaction_id == 99  # answered (the value itself is out of range)
    assert rig.camera.data_out_log[-1] == payload
    assert rig.camera.zlps_received - before == ((12 + size) % PACKET_SIZE == 0)


def test_stray_zlp_before_a_response_is_skipped(rig):
    cam = rig.connect()
    cam.open_session()
    before = rig.camera.zlps_sent
    rig.camera.usb_faults.stray_zlp_next = True
    assert cam.get_storage_ids() == [STORAGE_ID]
    assert rig.camera.zlps_sent == before + 1
    assert cam.get_storage_info(STORAGE_ID).storage_description == "simulated card"


# -- faults -----------------------------------------------------------------------------


def run_with_guard(fn, limit_s=10.0):
    """Run ``fn`` in a thread; fail (instead of hanging the suite) if it is not done within ``limit_s``."""
    out = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as exc:  # handed to the test
            out["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(limit_s)
    assert not thread.is_alive(), f"still blocked after {limit_s} s"
    return out


def test_unplug_mid_download_then_replug_with_a_new_address(rig):
    cam = rig.connect()
    cam.open_session()
    handle, info = capture_object(rig, cam, 2 * READ_CHUNK)
    old_address = rig.camera.address
    rig.camera.usb_faults.unplug_after_bytes = READ_CHUNK  # the camera vanishes after the first chunk
    got = []
    result = run_with_guard(lambda: cam.download(handle, info, got.append))
    assert isinstance(result.get("error"), PTPConnectionError)
    assert "device gone" in str(result["error"]) and sum(map(len, got)) < info.compressed_size
    assert cam.transport.closed
    assert list_usb_cameras(rig.backend) == []
    with pytest.raises(DeviceError, match=f"no USB camera with serial number '{SERIAL}' \\(found: none\\)"):
        rig.connect()

    rig.camera.replug()
    assert rig.camera.address != old_address
    assert [(i.serial, i.address) for i in list_usb_cameras(rig.backend)] == [(SERIAL, rig.camera.address)]
    cam2 = rig.connect()  # found again by serial; a new session; the card kept the object
    cam2.open_session()
    assert cam2.download(handle) == rig.responder.rendered[0]


def test_unplug_wakes_a_blocked_event_wait(rig):
    cam = rig.connect()
    cam.open_session()
    started = threading.Event()

    def wait():
        started.set()
        return cam.wait_event([EventCode.OBJECT_ADDED], timeout=30)

    out = {}
    thread = threading.Thread(target=lambda: out.update(run_with_guard(wait)), daemon=True)
    thread.start()
    started.wait(TIMEOUT)
    rig.camera.unplug()
    thread.join(15)
    assert isinstance(out.get("error"), PTPConnectionError) and "device gone" in str(out["error"])


def test_dropped_camera_reboots_at_a_new_address(rig):
    cam = rig.connect()
    cam.open_session()
    handle, _ = cam.capture(timeout=TIMEOUT)
    old_address = rig.camera.address
    rig.responder.faults.drop_next = True
    with pytest.raises(PTPConnectionError, match="device gone"):
        cam.get_object_handles()
    with pytest.raises(PTPConnectionError, match="transport is closed"):
        cam.get_object_handles()
    assert rig.camera.plugged and rig.camera.address != old_address
    cam2 = rig.connect()
    cam2.open_session()
    assert cam2.get_object_handles() == [handle]


@pytest.mark.parametrize("endpoint", [BULK_OUT, BULK_IN])
def test_stall_is_cleared_and_retried_once(rig, endpoint):
    cam = rig.connect()
    cam.open_session()
    rig.camera.usb_faults.stall_endpoint = endpoint
    assert cam.get_storage_ids() == [STORAGE_ID]
    assert rig.camera.halts_cleared == [endpoint]
    assert sum(c == Op.GET_STORAGE_IDS for c, _, _ in rig.responder.operations_log) == 1  # not run twice


def test_halted_endpoint_shows_in_device_status(rig):
    cam = rig.connect()
    dev = cam.transport.device
    rig.camera.usb_faults.stall_endpoint = BULK_OUT
    with pytest.raises(usb.core.USBError) as exc:
        dev.write(BULK_OUT, b"\0" * 12, 100)
    assert exc.value.errno == errno.EPIPE
    assert cam.transport.device_status().params == (BULK_OUT,)
    dev.clear_halt(BULK_OUT)
    assert cam.transport.device_status().params == ()
    assert cam.get_device_info().serial_number == SERIAL


def test_silent_camera_times_out_within_the_timeout(rig):
    cam = rig.connect()
    cam.open_session()
    rig.camera.usb_faults.silent = True
    rig.camera.timeouts_ms.clear()
    result = run_with_guard(lambda: cam.transport.transact(Op.GET_STORAGE_IDS, 5, timeout=0.3))
    assert isinstance(result.get("error"), PTPTimeoutError)
    # no transfer was given more time than the transaction had left
    assert rig.camera.timeouts_ms and max(rig.camera.timeouts_ms) <= 300
    assert cam.transport.closed
    rig.camera.usb_faults.silent = False
    cam2 = rig.connect()  # the camera answers again; the closing Device Reset left its pipes empty
    cam2.open_session()
    assert cam2.get_storage_ids() == [STORAGE_ID]


def test_partial_count_on_timeout_is_a_timeout():
    # 100 kB/s: a 64 KiB object needs 0.66 s of bus time, the transaction gets 0.2 s
    timing = TimingModel(exposure_scale=0.0, readout_s=0.0, bus_bandwidth_Bps=1e5)
    backend = SimUSBBackend([PTPResponder(Renderer(size=64 * 1024), serial="SLOW")], timing=timing)
    cam = PTPCamera(open_transport("usb:SLOW", backend=backend), timeout=TIMEOUT)
    cam.open_session()
    handle, info = cam.capture(timeout=TIMEOUT)
    with pytest.raises(PTPTimeoutError, match=r"\(\d+ bytes of the transfer arrived\)"):
        cam.get_object(handle, timeout=0.2)


def test_truncated_object_is_detected(rig):
    cam = rig.connect()
    cam.open_session()
    handle, info = cam.capture(timeout=TIMEOUT)
    rig.responder.faults.truncate_next_object = True
    size = rig.render.size
    with pytest.raises(PTPConnectionError, match=f"ended after {size // 2} of {size} announced bytes"):
        cam.download(handle, info, lambda piece: None)
    assert handle in rig.responder.objects
    cam2 = rig.connect()
    cam2.open_session()
    assert cam2.download(handle) == rig.responder.rendered[0]


def test_short_file_is_caught_by_the_size_check(rig):
    cam = rig.connect()
    cam.open_session()
    handle, info = cam.capture(timeout=TIMEOUT)
    stored_info, blob = rig.responder.objects[handle]
    rig.responder.objects[handle] = (stored_info, blob[:-100])  # the file shrank under the ObjectInfo
    with pytest.raises(DeviceError, match=f"received {len(blob) - 100} bytes, ObjectInfo says {len(blob)}"):
        cam.download(handle, info)
    assert cam.get_object_handles() == [handle]  # a well-framed answer: the session goes on


def test_corrupted_object_fails_the_callers_checksum(rig):
    cam = rig.connect()
    cam.open_session()
    handle, info = cam.capture(timeout=TIMEOUT)
    rig.responder.faults.corrupt_next_object = True
    got = cam.download(handle, info, delete=False)
    original = rig.responder.rendered[0]
    assert len(got) == info.compressed_size
    assert hashlib.sha256(got).digest() != hashlib.sha256(original).digest()
    assert got == rig.responder.corrupted(original, handle)
    assert cam.download(handle, info) == original  # fetched again, intact


def test_device_reset_ends_the_session(rig):
    cam = rig.connect()
    cam.open_session()
    cam.transport.reset()
    assert rig.camera.resets == 1 and rig.responder.session_id is None
    with pytest.raises(SessionNotOpenError):
        cam.get_storage_ids()
    assert cam.wait_event([EventCode.DEVICE_RESET], timeout=TIMEOUT).code == EventCode.DEVICE_RESET
    cam.open_session()
    assert cam.get_storage_ids() == [STORAGE_ID]


def test_cancel_stops_a_download_and_keeps_the_wire(rig):
    cam = rig.connect()
    cam.open_session()
    handle, info = capture_object(rig, cam, 4 * READ_CHUNK)
    tid = cam._next_tid
    got = []

    def sink(piece):
        if not got:
            cam.transport.cancel(tid)
        got.append(piece)

    with pytest.raises(PTPResponseError, match="TRANSACTION_CANCELLED") as exc:
        cam.get_object(handle, sink)
    assert exc.value.code == ResponseCode.TRANSACTION_CANCELLED and rig.camera.cancels == [tid]
    assert 0 < sum(map(len, got)) < info.compressed_size
    assert cam.transport.device_status().code == ResponseCode.OK
    assert cam.get_object_handles() == [handle]  # in step: the next transaction works
    assert cam.download(handle, info) == rig.responder.rendered[0]


def test_many_cameras_from_many_threads():
    responders = [PTPResponder(Renderer(size=100_000, seed=i), serial=f"T{i}") for i in range(6)]
    backend = SimUSBBackend(responders, cameras_per_bus=3, timing=TimingModel.instant())
    results = {}

    def work(serial):
        with PTPCamera(open_transport(f"usb:{serial}", backend=backend), timeout=TIMEOUT) as cam:
            cam.open_session()
            frames = []
            for _ in range(3):
                handle, info = cam.capture(timeout=TIMEOUT)
                frames.append(cam.download(handle, info))
            results[serial] = frames

    threads = [threading.Thread(target=work, args=(r.serial,)) for r in responders]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    for r in responders:
        assert results[r.serial] == r.rendered  # every camera got its own frames, none mixed up
