"""LightController against the simulated controller on a pty: commands,
every injected fault, reconnect under a new port name, the watchdog, and the
session runner's LightLink."""

import threading
import time

import pytest

from btfkit.config import default_rig
from btfkit.errors import ConfigError, DeviceError
from btfkit.rig.lights.client import LightController
from btfkit.rig.lights.link import DomeLights, channels_of_rig
from btfkit.rig.sim.light_controller import SimLightController

from .conftest import TIMEOUT_S


def wait_for(predicate, limit_s=3.0):
    """Poll until ``predicate()``; the limit only stops a broken test from hanging."""
    end = time.monotonic() + limit_s
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def test_commands(sim, lc):
    ident = lc.identify()
    assert (ident.model, ident.serial, ident.channels) == ("BTF-DLC512", "SIM-0001", 512)
    lc.set_level(3, 500)
    lc.set_level(511, 1000)
    assert lc.state() == sim.levels == {3: 500, 511: 1000}
    lc.set_only(7, 1)
    assert lc.state() == sim.levels == {7: 1}
    lc.set_only(7, 0)
    assert sim.levels == {}
    lc.set_level(1, 2)
    lc.all_off()
    assert sim.levels == {}


@pytest.mark.parametrize("channel, level", [(-1, 5), (512, 5), (3, -1), (3, 1001), (3, 0.5)])
def test_out_of_range_is_refused_before_sending(sim, lc, channel, level):
    before = sim.requests
    with pytest.raises(DeviceError, match="not in"):
        lc.set_level(channel, level)
    assert sim.requests == before


@pytest.mark.parametrize("fault", ["drop_request", "no_reply", "garbled", "bad_checksum", "partial", "corrupt_request"])
def test_one_fault_is_retried(sim, lc, fault):
    sim.inject(fault)
    lc.set_level(9, 250)
    assert sim.levels == {9: 250}
    assert lc.state() == {9: 250}  # nothing of the faulty reply is left in the buffer


@pytest.mark.parametrize("fault", ["no_reply", "garbled", "partial", "corrupt_request"])
def test_persistent_fault_gives_a_clear_error(sim, lc, fault):
    sim.inject(fault, count=lc.retries + 1)
    with pytest.raises(DeviceError, match=r"SIM-0001 .*SET 9 250: no valid reply after 4 tries; last: "):
        lc.set_level(9, 250)
    lc.set_level(9, 300)  # the faults are used up: the next command goes through
    assert sim.levels == {9: 300}


def test_late_reply_to_an_earlier_try_is_skipped(sim, lc):
    sim.inject("late", delay_s=TIMEOUT_S * 1.5)  # arrives while the second try waits
    lc.set_level(4, 40)
    lc.set_level(5, 50)
    assert lc.state() == sim.levels == {4: 40, 5: 50}


def test_set_only_verifies_and_switches_again(sim, lc):
    lc.set_level(2, 20)
    sim.inject("ack_only")  # OFF is acknowledged but not done: channel 2 stays on
    lc.set_only(6, 600)
    assert sim.levels == {6: 600}
    sim.inject("ack_only", count=2 * (lc.retries + 1))  # OFF and SET of every try
    with pytest.raises(DeviceError, match=r"after switching only channel 8 to 800 the state is \{6: 600\}"):
        lc.set_only(8, 800)


def test_all_off_verifies_and_switches_off_again(sim, lc):
    lc.set_level(2, 20)
    sim.inject("ack_only")  # one OFF acknowledged but not done: the second one is
    lc.all_off()
    assert sim.levels == {}
    lc.set_level(2, 20)
    sim.inject("ack_only", count=lc.retries + 1)
    with pytest.raises(DeviceError, match=r"state \{2: 20\} after all-off"):
        lc.all_off()


def test_wrong_serial_number_is_refused(sim):
    with pytest.raises(DeviceError, match=r"light controller SIM-9999: not found \(ports tried: "):
        LightController(sim.port, serial_number="SIM-9999", timeout_s=TIMEOUT_S, keepalive=False, guard=False).open()


def test_missing_port_is_a_clear_error(tmp_path):
    with pytest.raises(DeviceError, match="not found"):
        LightController(str(tmp_path / "ttyNone"), timeout_s=TIMEOUT_S, keepalive=False, guard=False).open()


def test_reconnect_under_a_new_name_by_serial_number(tmp_path):
    """Unplug, come back under the next name; a second controller with another
    serial number sorts first among the candidates and must not be taken."""
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    with SimLightController("SIM-0001", link_dir=tmp_path / "b") as sim, \
            SimLightController("SIM-0002", link_dir=tmp_path / "a") as decoy:
        cands = lambda: sorted(str(p) for p in tmp_path.glob("*/ttyLC*"))
        with LightController(sim.port, timeout_s=TIMEOUT_S, candidates=cands, reconnect_timeout_s=3.0,
                             keepalive=False, guard=False) as lc:
            old = lc.port
            lc.set_level(3, 400)
            sim.unplug()  # power lost with the cable: the device comes back all off
            threading.Timer(0.2, sim.replug).start()
            lc.set_level(5, 600)
            assert lc.port != old and lc.port == sim.port == str(tmp_path / "b" / "ttyLC1")
            assert lc.reconnects == 1
            assert sim.levels == {3: 400, 5: 600}  # levels set before the unplug were put back
            assert decoy.levels == {} and decoy.requests >= 1  # it was asked who it is, nothing more


def test_reconnect_found_by_glob(tmp_path):
    with SimLightController("SIM-0003", link_dir=tmp_path) as sim:
        with LightController(sim.port, timeout_s=TIMEOUT_S, candidates=str(tmp_path / "ttyLC*"),
                             keepalive=False, guard=False) as lc:
            sim.unplug(power_loss=False)
            sim.replug()
            assert lc.state() == {} and lc.port.endswith("ttyLC1")


def test_device_that_never_returns(tmp_path):
    with SimLightController("SIM-0004", link_dir=tmp_path) as sim:
        lc = LightController(sim.port, timeout_s=TIMEOUT_S, candidates=str(tmp_path / "ttyLC*"),
                             reconnect_timeout_s=0.3, keepalive=False, guard=False).open()
        sim.unplug()
        with pytest.raises(DeviceError, match=r"light controller SIM-0004: not found within 0.3 s"):
            lc.set_level(1, 1)


def test_watchdog_switches_off_a_silent_host(tmp_path):
    with SimLightController(watchdog_s=0.2) as sim:
        lc = LightController(sim.port, timeout_s=TIMEOUT_S, keepalive=False, guard=False).open()
        lc.set_level(1, 1000)
        assert sim.levels == {1: 1000}
        assert wait_for(lambda: sim.levels == {})  # the host went silent
        assert sim.watchdog_trips == 1
        assert lc.state() == {}


def test_keepalive_holds_the_lights_past_the_watchdog(tmp_path):
    with SimLightController() as sim:
        with LightController(sim.port, timeout_s=TIMEOUT_S, watchdog_s=0.4, guard=False) as lc:
            assert lc.identity.watchdog_s == 0.4  # pings every 0.1 s
            lc.set_level(1, 1000)
            time.sleep(1.2)  # three watchdog periods without a command from the host
            assert sim.levels == {1: 1000} and sim.watchdog_trips == 0


def test_all_off_when_leaving_the_block(sim):
    with LightController(sim.port, timeout_s=TIMEOUT_S, keepalive=False, guard=False) as lc:
        lc.set_level(3, 3)
    assert sim.levels == {}
    with pytest.raises(ZeroDivisionError):
        with LightController(sim.port, timeout_s=TIMEOUT_S, keepalive=False, guard=False) as lc:
            lc.set_level(3, 3)
            1 / 0
    assert sim.levels == {}


def test_dome_lights_is_the_session_light_link(sim, lc):
    rig = default_rig()
    channels = channels_of_rig(rig)
    link = DomeLights(lc, channels, level=900)
    first, last = rig.lights[0], rig.lights[-1]
    link.set_light(first.id)
    assert sim.levels == {first.channel: 900}
    link.set_light(last.id)
    assert sim.levels == {last.channel: 900}
    link.set_light(None)
    assert sim.levels == {}
    with pytest.raises(ConfigError, match="no channel for light 'nope'"):
        link.set_light("nope")
    with pytest.raises(ConfigError, match="channel 512"):
        DomeLights(lc, {"x": 512})
