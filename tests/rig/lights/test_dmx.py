"""The ENTTEC DMX USB Pro driver against a simulated widget on a pty; and a session on DMX lights."""

import struct

import pytest

from btfkit.errors import DeviceError
from btfkit.rig.lights.dmx import (EOM, LABEL_SEND_DMX, SOM, EnttecDMXPro, MessageReader, bcd_serial, level_to_dmx,
                                   pack_message)
from btfkit.rig.lights.link import DomeLights
from btfkit.rig.sim.dmx_widget import SimDMXWidget


def test_message_framing_and_resync():
    msg = pack_message(LABEL_SEND_DMX, b"\0" + bytes(range(24)))
    assert msg[0] == SOM and msg[-1] == EOM and struct.unpack_from("<H", msg, 2)[0] == 25
    r = MessageReader()
    # garbage, a message whose end delimiter is wrong, then two good ones split across reads
    stream = b"\x01\x02" + msg[:-1] + b"\x00" + msg + pack_message(10)
    out = []
    for i in range(0, len(stream), 7):
        out += r.feed(stream[i : i + 7])
    assert out == [(LABEL_SEND_DMX, msg[4:-1]), (10, b"")]
    assert r.skipped > 0
    assert bcd_serial(bytes([0x45, 0x23, 0x01, 0x00])) == "00012345"
    with pytest.raises(DeviceError, match="not BCD"):
        bcd_serial(bytes([0xFA, 0, 0, 0]))
    assert [level_to_dmx(v) for v in (0, 1, 2, 500, 1000)] == [0, 0, 1, 128, 255]


@pytest.fixture
def widget(tmp_path):
    with SimDMXWidget("00012345", link_dir=tmp_path) as w:
        yield w


def test_driver_switches_exactly_one_light(widget, tmp_path):
    with EnttecDMXPro(widget.port, serial_number="00012345", timeout_s=0.5, guard=False) as dmx:
        assert dmx.identity.serial == "00012345" and dmx.identity.firmware == "1.44"
        lights = DomeLights(dmx, {"L0": 0, "L7": 7, "L511": 511}, level=1000)
        lights.set_light("L7")
        assert widget.levels == {7: 1000} and dmx.state() == {7: 1000}
        lights.set_light("L511")
        assert widget.levels == {511: 1000}
        dmx.set_level(3, 500)
        assert widget.levels == {3: round(128 * 1000 / 255), 511: 1000}
        lights.set_light(None)
        assert widget.levels == {}
        dmx.set_level(2, 1000)
    assert widget.levels == {}  # off on close


def test_wrong_widget_is_refused(widget):
    with pytest.raises(DeviceError, match=r"DMX widget 99999999: not found \(ports tried: "):
        EnttecDMXPro(widget.port, serial_number="99999999", timeout_s=0.3, guard=False, retries=0).open()


def test_unplugged_widget_is_found_again_by_serial(widget, tmp_path):
    with EnttecDMXPro(widget.port, serial_number="00012345", timeout_s=0.3, candidates=str(tmp_path / "ttyDMX*"),
                      reconnect_timeout_s=5, guard=False) as dmx:
        dmx.set_only(4, 1000)
        first = widget.port
        widget.unplug()
        widget.replug()
        assert widget.port != first
        dmx.set_only(5, 1000)  # the send fails, the widget is searched and found under its new name
        assert widget.levels == {5: 1000}
        assert dmx.reconnects == 1 and dmx.port == widget.port


def test_session_on_dmx_lights(tmp_path):
    """The simulated dome with its lights on a DMX widget: the frames see the light the widget switched."""
    from btfkit.config import ExposureConfig, SessionPlan, default_rig
    from btfkit.rig.connect import connect_rig
    from btfkit.rig.sim.devices import start_simulator
    from btfkit.rig.session import run_session

    rig = default_rig()
    rig = rig.model_copy(update={
        "cameras": rig.cameras[:1], "lights": rig.lights[:2],
        "light_controller": rig.light_controller.model_copy(update={"protocol": "enttec-dmx-pro"}),
    })
    plan = SessionPlan(sample_id="dmx", exposure=ExposureConfig(mode="fixed", brackets_s=[1 / 60]))
    with connect_rig(rig, wire="ptpip", simulator=start_simulator) as links:
        assert links.controller.identity.model == "ENTTEC DMX USB Pro"
        report = run_session(rig, plan, tmp_path / "s", links.cameras, links.lights)
        assert links.sim.controller.levels == {}
    assert report.complete and len(report.dataset.frames) == 2
