"""PTPCameraLink (the session's camera) against simulated cameras on both wires."""

import random
import threading
import time

import pytest

from btfkit.errors import DeviceError
from btfkit.rig.camera_link import PTPCameraLink
from btfkit.rig.ptp.client import exposure_from_ptp, exposure_to_ptp
from btfkit.rig.ptp.codes import DevicePropCode, OperationCode
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.timing import TimingModel

WIRES = ["usb", "ptpip"]
FAST = dict(timeout_s=2.0, capture_timeout_s=1.0, connect_timeout_s=2.0, reconnect_backoff_s=0.01)


class Renderer:
    """Seeded bytes standing in for a DNG; records the settings it was asked for."""

    def __init__(self, size=3000):
        self.size, self.calls = size, []

    def __call__(self, exposure_s, iso):
        self.calls.append((exposure_s, iso))
        return random.Random(len(self.calls)).randbytes(self.size)


@pytest.fixture(params=WIRES)
def camera(request):
    """(responder, link factory, wire) for one simulated camera on ``wire``."""
    render = Renderer()
    responder = PTPResponder(render, serial="CAM-7", timing=TimingModel.instant())
    stop = []
    if request.param == "usb":
        from btfkit.rig.sim.usb_backend import SimUSBBackend

        backend = SimUSBBackend([responder], timing=TimingModel.instant())
        url, options = "usb:CAM-7", {"backend": backend}
    else:
        from btfkit.rig.sim.ptpip_server import PTPIPServer

        server = PTPIPServer(responder).start()
        stop.append(server.stop)
        url, options = server.url, {}
    links = []

    def make(serial="CAM-7", **kw):
        # the renderer serves random bytes, not raw files: no frame check here
        link = PTPCameraLink("c0", serial, url, transport_options=options, **{**FAST, "check": None, **kw})
        links.append(link)
        return link

    responder.render_calls = render.calls
    yield responder, make, request.param
    for link in links:
        link.close()
    for fn in stop:
        fn()


def _when(responder, op, action, count=1):
    """Run ``action`` once ``count`` operations ``op`` have reached the responder (a watcher thread)."""

    def watch():
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if sum(1 for code, _, _ in responder.operations_log if code == op) >= count:
                action()
                return
            time.sleep(0.002)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


def test_capture_reports_the_settings_the_camera_used(camera):
    responder, make, _ = camera
    with make() as link:
        shot = link.capture(1 / 960, 400)
        # ExposureTime is in 0.1 ms units: 1/960 s = 10.42 units → 10 → 1.0 ms
        assert shot.exposure_s == pytest.approx(exposure_from_ptp(exposure_to_ptp(1 / 960)))
        assert shot.exposure_s == pytest.approx(1e-3)
        assert shot.iso == 400
        assert responder.render_calls[-1] == (pytest.approx(1e-3), 400)
        assert shot.data == responder.rendered[-1]
        assert not responder.objects  # downloaded frames are deleted from the card
        # unchanged settings are not sent again
        n_set = sum(code == OperationCode.SET_DEVICE_PROP_VALUE for code, _, _ in responder.operations_log)
        link.capture(1 / 960, 400)
        assert sum(code == OperationCode.SET_DEVICE_PROP_VALUE for code, _, _ in responder.operations_log) == n_set


def test_exposure_clamped_to_the_camera_range(camera):
    responder, make, _ = camera
    with make() as link:
        lo, hi, _ = responder.props[DevicePropCode.EXPOSURE_TIME].range
        assert link.capture(1e-6, 100).exposure_s == pytest.approx(exposure_from_ptp(lo))
        assert link.capture(1e6, 100).exposure_s == pytest.approx(exposure_from_ptp(hi))


def test_wrong_serial_is_refused(camera):
    responder, make, wire = camera
    if wire == "usb":
        # on USB the serial picks the device: another serial finds none
        with pytest.raises(DeviceError, match="CAM-7"):
            make(serial="CAM-8").open()
    else:
        with pytest.raises(DeviceError, match="serial number 'CAM-7'"):
            make(serial="CAM-8").open()


def test_silent_miss_is_retriggered(camera):
    responder, make, _ = camera
    with make(capture_timeout_s=0.3) as link:
        responder.faults.capture_without_object = True
        _when(responder, OperationCode.INITIATE_CAPTURE, lambda: setattr(responder.faults, "capture_without_object", False))
        shot = link.capture(0.01, 100)
        assert link.stats.retriggers == 1
        assert shot.data == responder.rendered[-1]
        assert len(responder.rendered) == 1  # one frame taken, not two


def test_camera_that_never_shoots_fails_clearly(camera):
    responder, make, _ = camera
    with make(capture_timeout_s=0.2, capture_retries=2) as link:
        responder.faults.capture_without_object = True
        with pytest.raises(DeviceError, match="may not have shot.*3 times"):
            link.capture(0.01, 100)


def test_lost_connection_reconnects_and_repeats(camera):
    responder, make, _ = camera
    with make() as link:
        link.capture(0.01, 100)
        responder.faults.drop_next = True
        shot = link.capture(0.01, 100)
        assert link.stats.reconnects == 1
        assert shot.data == responder.rendered[-1]


def test_short_object_is_fetched_again(camera):
    responder, make, _ = camera
    with make() as link:
        responder.faults.truncate_next_object = True
        shot = link.capture(0.01, 100)
        assert shot.data == responder.rendered[-1]
        assert link.stats.reconnects == 1
        assert len(responder.rendered) == 1  # downloaded again from the card, not shot again
        assert not responder.objects


def test_store_full_is_not_retried(camera):
    responder, make, _ = camera
    with make() as link:
        responder.faults.store_full = True
        with pytest.raises(DeviceError, match="card is full"):
            link.capture(0.01, 100)
        assert link.stats.reconnects == 0


def test_busy_bursts_are_ridden_out(camera):
    responder, make, _ = camera
    with make() as link:
        responder.faults.busy_next = 3
        assert link.capture(0.01, 100).data == responder.rendered[-1]


def test_camera_reset_during_capture_reconnects_and_shoots_again(camera):
    responder, make, _ = camera
    with make(capture_timeout_s=5.0) as link:
        handle = responder.handle

        def resets_after_first_trigger(code, tid, params, data=None):
            if code != OperationCode.INITIATE_CAPTURE or responder.rendered or getattr(responder, "was_reset", False):
                return handle(code, tid, params, data)
            responder.faults.capture_without_object = True
            try:
                reply = handle(code, tid, params, data)  # accepted, but no frame comes
            finally:
                responder.faults.capture_without_object = False
            responder.was_reset = True
            threading.Timer(0.05, responder.device_reset).start()  # session gone, DeviceReset queued
            return reply

        responder.handle = resets_after_first_trigger
        shot = link.capture(0.01, 100)
        assert link.stats.reconnects == 1 and link.stats.retriggers == 0
        assert shot.data == responder.rendered[-1]
