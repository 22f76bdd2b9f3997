"""The simulated controller as the protocol document specifies it, spoken to
with raw pyserial: bad frames get ERR with a code and are never acted on."""

import time

import pytest
import serial

from btfkit.rig.lights import protocol as P


@pytest.fixture
def port(sim):
    with serial.serial_for_url(sim.port, timeout=1.0) as p:
        yield p


def ask(port, line):
    port.write(line)
    return P.decode_reply(port.read_until(b"\n"))


def req(seq, cmd, *args):
    return P.encode_request(P.Request(seq, cmd, args))


def test_commands(sim, port):
    assert ask(port, req(1, "PING")) == P.Reply(1, True)
    ident = P.parse_identity(ask(port, req(2, "ID?")).data)
    assert (ident.serial, ident.channels, ident.watchdog_s) == ("SIM-0001", 512, 10.0)
    assert ask(port, req(3, "SET", "511", "1000")).ok and ask(port, req(4, "SET", "0", "1")).ok
    assert P.parse_state(ask(port, req(5, "STATE?")).data) == {0: 1, 511: 1000} == sim.levels
    assert ask(port, req(6, "SET", "0", "0")).ok and sim.levels == {511: 1000}
    assert ask(port, req(7, "OFF")).ok and sim.levels == {} and ask(port, req(8, "STATE?")).data == ()


def test_bad_checksum_is_answered_and_not_acted_on(sim, port):
    good = req(0x11, "SET", "3", "700")
    bad = good[:-3] + b"%02X\n" % (int(good[-3:-1], 16) ^ 0x01)
    rep = ask(port, bad)
    assert (rep.seq, rep.ok, rep.code) == (0x11, False, "CHK") and sim.levels == {}
    rep = ask(port, b">12 SET 3 7OO*" + good[-3:])  # a damaged digit under the old checksum
    assert rep.code == "CHK" and sim.levels == {}


@pytest.mark.parametrize("line, code", [
    (b"garbage\n", "FRM"), (b"\x00\x01\x02\n", "FRM"),
    (req(9, "DANCE"), "CMD"), (req(9, "SET", "3"), "ARG"), (req(9, "SET", "x", "3"), "ARG"),
    (req(9, "SET", "512", "3"), "RNG"), (req(9, "SET", "3", "1001"), "RNG"), (req(9, "WDT", "99"), "RNG"),
])
def test_errors_carry_their_code(sim, port, line, code):
    rep = ask(port, line)
    assert not rep.ok and rep.code == code and sim.levels == {}


def test_unreadable_sequence_number_is_answered_with_dashes(port):
    assert ask(port, b"hello\n").seq is None


def test_over_long_line_is_refused_and_the_next_one_served(sim, port):
    port.write(b">01 SET " + b"9" * P.MAX_LINE)
    assert P.decode_reply(port.read_until(b"\n")).code == "LEN"
    port.write(b"999\n")  # the rest of the long line is dropped
    assert ask(port, req(2, "SET", "1", "5")).ok and sim.levels == {1: 5}


def test_unfinished_line_is_dropped_after_inter_byte_timeout(tmp_path):
    from btfkit.rig.sim.light_controller import SimLightController

    with SimLightController(inter_byte_timeout_s=0.05) as sim, serial.serial_for_url(sim.port, timeout=1.0) as port:
        port.write(req(1, "SET", "2", "9")[:-5])
        time.sleep(0.3)  # six inter-byte timeouts
        assert ask(port, req(2, "PING")) == P.Reply(2, True) and sim.levels == {}


def test_watchdog_time_can_be_set(sim, port):
    assert ask(port, req(1, "WDT", "250")).ok
    assert P.parse_identity(ask(port, req(2, "ID?")).data).watchdog_s == 0.25
