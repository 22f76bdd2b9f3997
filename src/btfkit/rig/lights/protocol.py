"""Frames of the dome light-controller protocol (see ``docs/light-protocol.md``).

A frame is one ASCII line::

    request:  >SS CMD ARG ...*CC\\n
    reply:    <SS OK DATA ...*CC\\n     or     <SS ERR CODE DATA ...*CC\\n

``SS`` is the sequence number as two upper-case hex digits (``--`` in a reply
to a request whose number could not be read), tokens are separated by one
space, and ``CC`` is the CRC-8 of the frame body (the start marker up to, not
including, ``*``) as two upper-case hex digits.  These are pure functions:
they build and parse bytes and keep no state.  Anything that is not a valid
frame raises :class:`FrameError`, a :class:`btfkit.errors.DeviceError` that
says what was wrong and shows the bytes (abbreviated).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ...errors import DeviceError

__all__ = [
    "N_CHANNELS", "LEVEL_MAX", "MAX_LINE", "ERROR_CODES", "WATCHDOG_MS_RANGE",
    "FrameError", "Request", "Reply", "Identity",
    "crc8", "abbreviate", "valid_token",
    "encode_request", "decode_request", "encode_reply", "decode_reply",
    "format_state", "parse_state", "format_identity", "parse_identity",
]

N_CHANNELS = 512
LEVEL_MAX = 1000  # per mille of full output
MAX_LINE = 8192  # bytes, newline included; a full STATE? reply needs < 5 kB
WATCHDOG_MS_RANGE = (100, 600_000)
ERROR_CODES = {
    "CHK": "bad checksum: the frame was not acted on",
    "FRM": "malformed frame: no start marker, bad sequence number, no checksum or bad characters",
    "LEN": "line longer than MAX_LINE bytes",
    "CMD": "unknown command",
    "ARG": "wrong number or format of arguments",
    "RNG": "channel, level or watchdog time out of range",
}
_FORBIDDEN = frozenset(b" *<>")


class FrameError(DeviceError):
    """A line that is not a valid frame.

    ``code`` is the protocol error code a device answers with (``CHK``,
    ``FRM`` or ``LEN``); ``seq`` the sequence number if it could be read.
    """

    def __init__(self, message: str, code: str = "FRM", seq: int | None = None):
        super().__init__(message)
        self.code = code
        self.seq = seq


@dataclass(frozen=True)
class Request:
    seq: int
    command: str
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class Reply:
    seq: int | None  # None: the device could not read the request's number
    ok: bool
    code: str | None = None  # error code when not ok
    data: tuple[str, ...] = ()


@dataclass(frozen=True)
class Identity:
    model: str
    serial: str
    firmware: str
    channels: int = N_CHANNELS
    watchdog_s: float = 10.0
    extra: dict = field(default_factory=dict)


def crc8(data: bytes) -> int:
    """CRC-8 with polynomial x⁸+x²+x+1 (0x07), initial value 0, no reflection,
    no final xor: the "CRC-8/SMBUS" of the SMBus 2.0 specification (packet
    error code), catalogued by Greg Cook, *Catalogue of parametrised CRC
    algorithms* (check value 0xF4 for ``b"123456789"``).  Detects every
    single- and double-bit error and every burst of up to 8 bits in a line."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def abbreviate(line: bytes, limit: int = 48) -> str:
    """``repr`` of ``line``, cut in the middle when longer than ``limit`` bytes."""
    if len(line) <= limit:
        return repr(bytes(line))
    half = limit // 2
    return f"{bytes(line[:half])!r}...{bytes(line[-half:])!r} ({len(line)} bytes)"


def valid_token(token: str) -> bool:
    """True if ``token`` can travel as one argument: printable ASCII, no
    space, ``*``, ``<`` or ``>``, not empty."""
    if not token or not token.isascii():
        return False
    return all(0x21 <= b <= 0x7E and b not in _FORBIDDEN for b in token.encode("ascii"))


def _encode(marker: bytes, seq: str, tokens) -> bytes:
    for t in tokens:
        if not valid_token(t):
            raise DeviceError(f"light protocol: token {t!r} cannot be sent (printable ASCII without space, '*', '<', '>')")
    body = marker + " ".join([seq, *tokens]).encode("ascii")
    line = body + b"*%02X\n" % crc8(body)
    if len(line) > MAX_LINE:
        raise DeviceError(f"light protocol: frame of {len(line)} bytes exceeds {MAX_LINE}")
    return line


def _seq_text(seq: int | None) -> str:
    if seq is None:
        return "--"
    if not 0 <= seq <= 0xFF:
        raise DeviceError(f"light protocol: sequence number {seq} is not in 0..255")
    return f"{seq:02X}"


def encode_request(req: Request) -> bytes:
    """The line for ``req``: ``>SS CMD ARG ...*CC\\n``."""
    return _encode(b">", _seq_text(req.seq), [req.command, *req.args])


def encode_reply(rep: Reply) -> bytes:
    """The line for ``rep``: ``<SS OK ...*CC\\n`` or ``<SS ERR CODE ...*CC\\n``."""
    head = ["OK"] if rep.ok else ["ERR", rep.code or "FRM"]
    return _encode(b"<", _seq_text(rep.seq), [*head, *rep.data])


def _split(line: bytes, marker: bytes, what: str) -> tuple[int | None, list[str]]:
    """Check the frame around the tokens; return (seq, tokens after seq)."""
    shown = abbreviate(line)
    if len(line) > MAX_LINE:
        raise FrameError(f"light {what}: line of {len(line)} bytes exceeds {MAX_LINE}: {shown}", "LEN")
    if not line.endswith(b"\n"):
        raise FrameError(f"light {what}: partial line (no newline): {shown}")
    text = line[:-1]
    if text.endswith(b"\r"):
        text = text[:-1]
    if not text.startswith(marker):
        raise FrameError(f"light {what}: does not start with {marker.decode()!r}: {shown}")
    star = text.rfind(b"*")
    seq = _read_seq(text[1:3])
    if star < 0 or len(text) - star != 3:
        raise FrameError(f"light {what}: no '*CC' checksum at the end: {shown}", seq=seq)
    body, check = text[:star], text[star + 1:]
    try:
        sent = int(check.decode("ascii"), 16)
    except ValueError:
        raise FrameError(f"light {what}: checksum {check!r} is not two hex digits: {shown}", "CHK", seq) from None
    got = crc8(body)
    if sent != got:
        raise FrameError(f"light {what}: bad checksum {sent:02X}, computed {got:02X}: {shown}", "CHK", seq)
    if any(b < 0x20 or b > 0x7E for b in body):
        raise FrameError(f"light {what}: non-printable byte in frame: {shown}", seq=seq)
    tokens = body[1:].decode("ascii").split(" ")
    if any(not t for t in tokens) or any(c in t for t in tokens for c in "*<>"):
        raise FrameError(f"light {what}: empty token or stray '*<>' in frame: {shown}", seq=seq)
    if len(tokens[0]) != 2 or (seq is None and tokens[0] != "--"):
        raise FrameError(f"light {what}: bad sequence number {tokens[0]!r}: {shown}")
    return seq, tokens[1:]


def _read_seq(two: bytes) -> int | None:
    if len(two) == 2 and all(c in b"0123456789ABCDEF" for c in two):
        return int(two, 16)
    return None


def decode_request(line: bytes) -> Request:
    """Parse one request line (newline included)."""
    seq, tokens = _split(line, b">", "request")
    if seq is None:
        raise FrameError(f"light request: sequence number '--' is for replies only: {abbreviate(line)}")
    if not tokens:
        raise FrameError(f"light request: no command: {abbreviate(line)}", seq=seq)
    return Request(seq, tokens[0], tuple(tokens[1:]))


def decode_reply(line: bytes) -> Reply:
    """Parse one reply line (newline included)."""
    seq, tokens = _split(line, b"<", "reply")
    if tokens[:1] == ["OK"]:
        return Reply(seq, True, None, tuple(tokens[1:]))
    if tokens[:1] == ["ERR"] and len(tokens) >= 2:
        return Reply(seq, False, tokens[1], tuple(tokens[2:]))
    raise FrameError(f"light reply: neither 'OK' nor 'ERR CODE' after the sequence number: {abbreviate(line)}", seq=seq)


def format_state(levels: dict[int, int]) -> tuple[str, ...]:
    """``STATE?`` reply data: ``ch:level`` for every channel that is on, by channel."""
    return tuple(f"{ch}:{lv}" for ch, lv in sorted(levels.items()) if lv)


def parse_state(data, source: str = "light controller") -> dict[int, int]:
    """Inverse of :func:`format_state`; checks channel and level ranges."""
    levels: dict[int, int] = {}
    for tok in data:
        ch_s, sep, lv_s = tok.partition(":")
        if not (sep and ch_s.isdigit() and lv_s.isdigit()):
            raise DeviceError(f"{source}: STATE? item {tok!r} is not 'channel:level'")
        ch, lv = int(ch_s), int(lv_s)
        if not (0 <= ch < N_CHANNELS and 0 < lv <= LEVEL_MAX) or ch in levels:
            raise DeviceError(f"{source}: STATE? item {tok!r} out of range or repeated")
        levels[ch] = lv
    return levels


def format_identity(ident: Identity) -> tuple[str, ...]:
    """``ID?`` reply data: ``KEY=value`` tokens."""
    return (f"MODEL={ident.model}", f"SERIAL={ident.serial}", f"FW={ident.firmware}",
            f"CHANNELS={ident.channels}", f"WDT={round(ident.watchdog_s * 1000)}",
            *(f"{k}={v}" for k, v in ident.extra.items()))


def parse_identity(data, source: str = "light controller") -> Identity:
    """Inverse of :func:`format_identity`; MODEL, SERIAL and FW are required,
    unknown keys are kept in ``extra``."""
    fields = {}
    for tok in data:
        key, sep, value = tok.partition("=")
        if not sep or not key:
            raise DeviceError(f"{source}: ID? item {tok!r} is not 'KEY=value'")
        fields[key] = value
    missing = [k for k in ("MODEL", "SERIAL", "FW") if k not in fields]
    if missing:
        raise DeviceError(f"{source}: ID? reply lacks {', '.join(missing)}")
    try:
        channels = int(fields.pop("CHANNELS", N_CHANNELS))
        watchdog_s = int(fields.pop("WDT", 10_000)) / 1000.0
    except ValueError:
        raise DeviceError(f"{source}: ID? CHANNELS or WDT is not an integer") from None
    return Identity(fields.pop("MODEL"), fields.pop("SERIAL"), fields.pop("FW"), channels, watchdog_s, fields)
