"""Interop: the stock gphoto2 client against the simulated PTP/IP camera.

gphoto2 is an independent PTP/IP initiator, so this checks the server's
framing and behaviour against a real peer rather than against our own client.
"""

import os
import random
import shutil
import subprocess

import pytest

from btfkit.rig.ptp.codes import DevicePropCode, OperationCode
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.ptpip_server import PTPIPServer

GPHOTO2 = shutil.which("gphoto2")
pytestmark = pytest.mark.skipif(GPHOTO2 is None, reason="gphoto2 not installed (Debian package gphoto2; CI installs it)")


@pytest.fixture
def camera(tmp_path):
    blob = random.Random(11).randbytes(700_000)
    responder = PTPResponder(lambda exposure_s, iso: blob)
    # gphoto2 needs the event port spelt out: ptpip:IP:PORT:EVTPORT
    with PTPIPServer(responder, event_port=0) as server:
        home = tmp_path / "home"
        home.mkdir()  # gphoto2 stores ptp2_ip GUID settings under $HOME/.gphoto

        def gphoto2(*args):
            result = subprocess.run([GPHOTO2, "--port", server.gphoto2_port, *args], cwd=tmp_path,
                                    env=dict(os.environ, HOME=str(home), LANG="C"),
                                    capture_output=True, text=True, timeout=60)
            assert result.returncode == 0, result.stderr[-2000:]
            return result

        yield responder, gphoto2, tmp_path, blob


def test_capture_image_and_download(camera):
    responder, gphoto2, tmp_path, blob = camera
    gphoto2("--capture-image-and-download", "--filename", str(tmp_path / "frame.dng"))
    assert (tmp_path / "frame.dng").read_bytes() == blob
    codes = [code for code, _, _ in responder.operations_log]
    assert codes[0] == OperationCode.OPEN_SESSION and responder.operations_log[0][1] == 0
    assert OperationCode.INITIATE_CAPTURE in codes and OperationCode.GET_OBJECT in codes
    assert responder.objects == {}  # gphoto2 deleted it after download


def test_set_config_reaches_the_responder(camera):
    responder, gphoto2, tmp_path, blob = camera
    gphoto2("--set-config-value", "/main/other/500f=400")
    assert responder.prop_value(DevicePropCode.EXPOSURE_INDEX) == 400
    gphoto2("--set-config-value", "/main/other/500d=250")  # 250 × 0.1 ms = 1/40 s
    assert responder.prop_value(DevicePropCode.EXPOSURE_TIME) == 250
    gphoto2("--set-config-value", "/main/other/5007=560")
    assert responder.prop_value(DevicePropCode.FNUMBER) == 560
