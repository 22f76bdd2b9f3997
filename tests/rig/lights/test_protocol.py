"""Frames of the light protocol: round trips, the published CRC check value,
and every kind of bad line raising a DeviceError that says what was wrong."""

import pytest
from hypothesis import given, strategies as st

from btfkit.errors import DeviceError
from btfkit.rig.lights import protocol as P

token = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E, exclude_characters="*<>"), min_size=1, max_size=12)
seq = st.integers(0, 255)


def test_crc8_published_check_value():
    # CRC-8/SMBUS check value from the Catalogue of parametrised CRC algorithms
    assert P.crc8(b"123456789") == 0xF4
    assert P.crc8(b"") == 0


@given(seq, token, st.lists(token, max_size=6))
def test_request_round_trip(s, cmd, args):
    req = P.Request(s, cmd, tuple(args))
    line = P.encode_request(req)
    assert line.startswith(b">") and line.endswith(b"\n") and line.count(b"\n") == 1
    assert P.decode_request(line) == req


@given(st.one_of(st.none(), seq), st.booleans(), token, st.lists(token, max_size=6))
def test_reply_round_trip(s, ok, code, data):
    rep = P.Reply(s, ok, None if ok else code, tuple(data))
    assert P.decode_reply(P.encode_reply(rep)) == rep


@given(st.dictionaries(st.integers(0, P.N_CHANNELS - 1), st.integers(1, P.LEVEL_MAX), max_size=40))
def test_state_round_trip(levels):
    assert P.parse_state(P.format_state(levels)) == levels


def test_full_state_fits_one_line():
    levels = {ch: P.LEVEL_MAX for ch in range(P.N_CHANNELS)}
    line = P.encode_reply(P.Reply(0xAB, True, None, P.format_state(levels)))
    assert len(line) <= P.MAX_LINE
    assert P.parse_state(P.decode_reply(line).data) == levels


def test_identity_round_trip():
    ident = P.Identity("BTF-DLC512", "SN-0042", "2.1.0", 256, 2.5, {"HW": "B"})
    assert P.parse_identity(P.format_identity(ident)) == ident


@given(seq, token, st.lists(token, max_size=4), st.data())
def test_any_one_byte_change_is_caught(s, cmd, args, data):
    """CRC-8 catches every error burst of up to 8 bits; damage to the frame
    around the body (marker, '*', newline) is caught by the framing."""
    line = P.encode_request(P.Request(s, cmd, tuple(args)))
    i = data.draw(st.integers(0, len(line) - 1))
    b = data.draw(st.integers(0, 255).filter(lambda b: b != line[i]))
    bad = line[:i] + bytes([b]) + line[i + 1:]
    if b == 0x0A:  # a newline earlier in the line: the first part is the line
        bad = bad[: i + 1]
    with pytest.raises(P.FrameError):
        P.decode_request(bad)


@pytest.mark.parametrize("line, code, words", [
    (b">01 PING*", "FRM", "partial line"),
    (b"", "FRM", "partial line"),
    (b"hello\n", "FRM", "does not start with '>'"),
    (b"\x00\xff\x13garbage\n", "FRM", "does not start"),
    (b">01 PING\n", "FRM", "no '*CC' checksum"),
    (b">01 PING*ZZ\n", "CHK", "not two hex digits"),
    (b">01 PING*00\n", "CHK", "bad checksum 00, computed"),
    (b">1 PING*%02X\n" % P.crc8(b">1 PING"), "FRM", "bad sequence number"),
    (b">0g PING*%02X\n" % P.crc8(b">0g PING"), "FRM", "bad sequence number"),
    (b">01  PING*%02X\n" % P.crc8(b">01  PING"), "FRM", "empty token"),
    (b">01*%02X\n" % P.crc8(b">01"), "FRM", "no command"),
    (b">" + b"A" * P.MAX_LINE + b"\n", "LEN", "exceeds"),
])
def test_bad_request_lines(line, code, words):
    with pytest.raises(P.FrameError) as e:
        P.decode_request(line)
    assert e.value.code == code and words in str(e.value)
    assert isinstance(e.value, DeviceError)


def test_bad_checksum_keeps_sequence_number_and_shows_bytes():
    with pytest.raises(P.FrameError) as e:
        P.decode_request(b">2A SET 3 500*00\n")
    assert e.value.seq == 0x2A and "b'>2A SET 3 500*00\\n'" in str(e.value)


def test_long_garbage_is_abbreviated_in_message():
    with pytest.raises(P.FrameError) as e:
        P.decode_reply(b"\xff" * 5000 + b"\n")
    assert "5001 bytes" in str(e.value) and len(str(e.value)) < 300


def test_reply_must_say_ok_or_err_code():
    body = b"<01 MAYBE"
    with pytest.raises(P.FrameError, match="neither 'OK' nor 'ERR CODE'"):
        P.decode_reply(body + b"*%02X\n" % P.crc8(body))
    with pytest.raises(P.FrameError, match="'--' is for replies only"):
        P.decode_request(b">-- PING*%02X\n" % P.crc8(b">-- PING"))


def test_crlf_is_accepted():
    line = P.encode_reply(P.Reply(7, True, None, ("x",)))
    assert P.decode_reply(line[:-1] + b"\r\n") == P.Reply(7, True, None, ("x",))


@pytest.mark.parametrize("bad", ["", "a b", "x*y", "<", "é", "tab\t"])
def test_unsendable_tokens_are_refused(bad):
    with pytest.raises(DeviceError, match="cannot be sent"):
        P.encode_request(P.Request(1, "SET", (bad,)))


@pytest.mark.parametrize("data, words", [
    (("3-500",), "not 'channel:level'"), (("512:1",), "out of range"), (("3:0",), "out of range"),
    (("3:1001",), "out of range"), (("3:5", "3:6"), "repeated"),
])
def test_bad_state_items(data, words):
    with pytest.raises(DeviceError, match=words):
        P.parse_state(data)


def test_identity_needs_model_serial_firmware():
    with pytest.raises(DeviceError, match="lacks SERIAL"):
        P.parse_identity(("MODEL=x", "FW=1"))
    with pytest.raises(DeviceError, match="not 'KEY=value'"):
        P.parse_identity(("MODEL",))


def test_documented_example_frames():
    # the examples in docs/light-protocol.md
    assert P.encode_request(P.Request(1, "PING")) == b">01 PING*2E\n"
    assert P.encode_reply(P.Reply(1, True)) == b"<01 OK*8A\n"
