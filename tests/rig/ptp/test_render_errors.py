"""A simulated camera whose render fails says so (one log line naming the
camera and the error), ends the capture with no object, and keeps serving."""

import logging

import pytest

from btfkit.rig.ptp.client import PTPCamera
from btfkit.rig.ptp.errors import PTPTimeoutError
from btfkit.rig.ptp.transport import open_transport
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.ptpip_server import PTPIPServer


def test_a_failing_render_is_reported_and_the_camera_keeps_serving(caplog):
    calls = []

    def render(exposure_s, iso):
        calls.append(exposure_s)
        if len(calls) == 1:
            raise ValueError("exposure out of the sensor model's range")
        return b"\0" * 1024

    responder = PTPResponder(render, serial="SIMR0001", seed=1)
    server = PTPIPServer(responder).start()
    cam = PTPCamera(open_transport(server.url, timeout=2.0), timeout=2.0)
    try:
        cam.open_session()
        with caplog.at_level(logging.ERROR, logger="btfkit.rig.sim.ptp_responder"):
            with pytest.raises(PTPTimeoutError, match="no ObjectAdded"):
                cam.capture(timeout=0.5)
        assert [type(e) for e in responder.render_errors] == [ValueError]
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 1 and "SIMR0001" in lines[0] and "ValueError: exposure out of" in lines[0], lines
        handle, info = cam.capture(timeout=2.0)  # the next frame is served
        assert info.compressed_size == 1024 and handle in responder.objects
    finally:
        cam.transport.close()
        server.stop()
