"""``EnttecDMXPro``: lights on DMX512 dimmers through an ENTTEC DMX USB Pro widget.

The widget is an FTDI virtual serial port (opened with pyserial's
``serial_for_url``; the baud rate is a dummy).  Messages, from ENTTEC's
"DMX USB Pro Widget API Specification" 1.44::

    0x7E  label  length LSB  length MSB  data[length]  0xE7

Labels used: 3 Get Widget Parameters (request: u16 user-config size;
reply: firmware u16, break time, mark-after-break time, refresh rate,
user config), 6 Output Only Send DMX Packet (data: start code 0, then
the channel levels; the widget repeats the last packet on the DMX line at
its refresh rate), 10 Get Widget Serial Number (reply: u32, BCD).

The class offers what :class:`~btfkit.rig.lights.client.LightController`
offers (``open``, ``close``, ``identify``, ``set_level``, ``set_only``,
``all_off``, ``state``), so :class:`~btfkit.rig.lights.link.DomeLights`
drives either.  Light channel c is DMX slot c + 1; levels in per mille
map to 8 bits (1000 → 255).  DMX is output only: ``state()`` returns what
the host last sent, which the widget cannot confirm; every change is
instead followed by a parameters request, whose reply says the widget
took the packet (it handles messages in order) and is still there, so an
unplugged widget is noticed at once.  A widget that
is unplugged is searched again, by serial number, among the candidate
ports; the lights go all-off on close, at exit and on SIGTERM/SIGINT.
"""

from __future__ import annotations

import logging
import struct
import time
from typing import Callable, Iterable

import serial

from ...errors import DeviceError
from . import protocol as P
from .client import SerialDevice

__all__ = ["EnttecDMXPro", "WrongDeviceError", "pack_message", "MessageReader", "SOM", "EOM",
           "LABEL_GET_PARAMS", "LABEL_SEND_DMX", "LABEL_GET_SERIAL", "bcd_serial", "level_to_dmx"]

log = logging.getLogger(__name__)

SOM, EOM = 0x7E, 0xE7
LABEL_GET_PARAMS, LABEL_SEND_DMX, LABEL_GET_SERIAL = 3, 6, 10
MAX_DATA = 600  # the API's largest message
UNIVERSE = 512
_READ_SLICE_S = 0.02


class WrongDeviceError(DeviceError):
    """The widget on the port has another serial number than the one asked for (not retried)."""


def pack_message(label: int, data: bytes = b"") -> bytes:
    if len(data) > MAX_DATA:
        raise ValueError(f"DMX USB Pro message of {len(data)} bytes (at most {MAX_DATA})")
    return struct.pack("<BBH", SOM, label, len(data)) + bytes(data) + bytes([EOM])


class MessageReader:
    """Whole messages out of a byte stream; bytes before a start delimiter and
    messages without their end delimiter are skipped (resynchronisation)."""

    def __init__(self):
        self.buf = bytearray()
        self.skipped = 0

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self.buf += data
        out = []
        while True:
            start = self.buf.find(bytes([SOM]))
            if start < 0:
                self.skipped += len(self.buf)
                self.buf.clear()
                return out
            if start:
                self.skipped += start
                del self.buf[:start]
            if len(self.buf) < 4:
                return out
            label, length = self.buf[1], struct.unpack_from("<H", self.buf, 2)[0]
            if length > MAX_DATA:
                self.skipped += 1
                del self.buf[:1]
                continue
            if len(self.buf) < 5 + length:
                return out
            if self.buf[4 + length] != EOM:
                self.skipped += 1
                del self.buf[:1]  # not a message start after all
                continue
            out.append((label, bytes(self.buf[4 : 4 + length])))
            del self.buf[: 5 + length]


def bcd_serial(data: bytes) -> str:
    """The widget's serial number: 4 bytes, BCD, least significant byte first."""
    if len(data) != 4:
        raise DeviceError(f"DMX USB Pro: serial number reply of {len(data)} bytes, expected 4")
    nibbles = [n for b in reversed(data) for n in (b >> 4, b & 0xF)]
    if any(n > 9 for n in nibbles):
        raise DeviceError(f"DMX USB Pro: serial number {data.hex()} is not BCD")
    return "".join(map(str, nibbles))


def level_to_dmx(level: int) -> int:
    """Per mille → 8-bit DMX level (nearest)."""
    return (level * 255 + 500) // 1000


class EnttecDMXPro(SerialDevice):
    """A DMX USB Pro widget on ``port`` (see module doc)."""

    model = "ENTTEC DMX USB Pro"
    kind = "DMX widget"
    _port_errors = (serial.SerialException, OSError)

    def __init__(self, port: str, *, timeout_s: float = 1.0, retries: int = 3, serial_number: str | None = None,
                 candidates: str | Callable[[], Iterable[str]] | None = None, reconnect_timeout_s: float = 10.0,
                 channels: int = UNIVERSE, guard: bool = True):
        if not 24 <= channels <= UNIVERSE:
            raise DeviceError(f"DMX USB Pro: {channels} channels; a packet carries 24 to 512")
        super().__init__(port, timeout_s=timeout_s, retries=retries, serial_number=serial_number,
                         candidates=candidates, reconnect_timeout_s=reconnect_timeout_s, guard=guard)
        self.channels = channels
        self._universe = bytearray(channels)
        self._reader = MessageReader()

    @property
    def name(self) -> str:
        return f"DMX widget {self.serial_number or '?'} on {self.port}"

    # -- life cycle ---------------------------------------------------------
    def open(self) -> "EnttecDMXPro":
        with self._lock:
            if not self._find():
                raise DeviceError(self._not_found(0.0))
            self._send_universe()
        if self._guard:
            self._guard.install()
        return self

    def close(self) -> None:
        try:
            if self._serial is not None:
                self.all_off()
        finally:
            self._release()

    def __exit__(self, *exc):
        self.close()

    # -- the LightController surface -----------------------------------------
    def identify(self) -> P.Identity:
        with self._lock:
            self._transact(lambda: self._identify_once())
        return self.identity

    def set_level(self, channel: int, level: int) -> None:
        self._check(channel, level)
        with self._lock:
            self._universe[channel] = level_to_dmx(level)
            self._transact(self._send_and_confirm)

    def set_only(self, channel: int, level: int) -> None:
        """Exactly this channel on; the widget must still answer afterwards."""
        self._check(channel, level)
        with self._lock:
            self._universe[:] = bytes(self.channels)
            self._universe[channel] = level_to_dmx(level)
            self._transact(self._send_and_confirm)

    def all_off(self, verify: bool = True) -> None:
        with self._lock:
            self._universe[:] = bytes(self.channels)
            self._transact(self._send_and_confirm if verify else self._send_universe)

    def state(self) -> dict[int, int]:
        """{channel: level per mille} the host last sent (DMX cannot be read back)."""
        return {ch: round(v * 1000 / 255) for ch, v in enumerate(self._universe) if v}

    def _check(self, channel: int, level: int) -> None:
        if not (isinstance(channel, int) and 0 <= channel < self.channels):
            raise DeviceError(f"{self.name}: channel {channel!r} not in 0..{self.channels - 1}")
        if not (isinstance(level, int) and 0 <= level <= P.LEVEL_MAX):
            raise DeviceError(f"{self.name}: level {level!r} not in 0..{P.LEVEL_MAX} (per mille)")

    # -- the wire -------------------------------------------------------------
    def _write(self, label: int, data: bytes = b"") -> None:
        if self._serial is None:
            raise serial.SerialException("port is closed")
        self._serial.write(pack_message(label, data))

    def _request(self, label: int, data: bytes = b"") -> bytes:
        """Send a request and wait for the reply with the same label."""
        self._serial.reset_input_buffer()
        self._reader = MessageReader()
        self._write(label, data)
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            for got, payload in self._reader.feed(self._serial.read(max(1, self._serial.in_waiting))):
                if got == label:
                    return payload
        raise TimeoutError(f"no reply to label {label} in {self.timeout_s:g} s")

    def _identify_once(self) -> None:
        serial_no = bcd_serial(self._request(LABEL_GET_SERIAL))
        if self.serial_number is not None and serial_no != self.serial_number:
            raise WrongDeviceError(f"{self.name}: the widget there has serial number {serial_no}")
        params = self._request(LABEL_GET_PARAMS, struct.pack("<H", 0))
        if len(params) < 5:
            raise DeviceError(f"{self.name}: parameters reply of {len(params)} bytes, expected at least 5")
        firmware, _break, _mab, rate = struct.unpack_from("<HBBB", params)
        self.serial_number = serial_no
        self.identity = P.Identity(self.model, serial_no, f"{firmware >> 8}.{firmware & 0xFF}", self.channels, 0.0,
                                   {"refresh_hz": rate})

    def _send_universe(self) -> None:
        self._write(LABEL_SEND_DMX, b"\0" + bytes(self._universe))  # start code 0, then the slots

    def _send_and_confirm(self) -> None:
        self._send_universe()
        self._request(LABEL_GET_PARAMS, struct.pack("<H", 0))

    def _transact(self, action) -> None:
        why = ""
        for attempt in range(self.retries + 1):
            try:
                if self._serial is None:
                    self._reconnect()
                action()
                return
            except (serial.SerialException, OSError) as exc:
                why = f"port failed: {exc}"
                self._drop_port()
            except WrongDeviceError:
                raise
            except (TimeoutError, DeviceError) as exc:
                why = str(exc)
            log.info("%s: try %d failed: %s", self.name, attempt + 1, why)
        raise DeviceError(f"{self.name}: no answer after {self.retries + 1} tries; last: {why}")

    def _connect(self, port: str) -> None:
        self._serial = serial.serial_for_url(port, baudrate=57600, timeout=_READ_SLICE_S, write_timeout=self.timeout_s)

    def _probe(self, port: str) -> bool:
        try:
            self._connect(port)
            self._identify_once()
        except (serial.SerialException, OSError, ValueError, TimeoutError, DeviceError) as exc:
            log.info("DMX widget: probing %s: %s", port, exc)
            self._drop_port()
            return False
        self.port = port
        return True
