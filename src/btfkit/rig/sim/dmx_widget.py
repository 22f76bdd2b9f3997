"""A simulated ENTTEC DMX USB Pro widget on a pseudo-terminal.

It answers Get Widget Parameters (label 3) and Get Widget Serial Number
(label 10) and keeps the last Output Only Send DMX Packet (label 6) as the
levels on its DMX line (``levels``: {channel: per mille}, channel = DMX
slot − 1).  A packet with a start code other than 0 is ignored, as DMX
dimmers ignore it.  ``unplug`` closes the pty (the DMX line goes dark, as
dimmers do without a signal); ``replug`` opens a new one under a new name
(with ``link_dir``: a symlink ``ttyDMX<n>`` there, like /dev/ttyUSB<n>).
"""

from __future__ import annotations

import os
import select
import struct
import threading
import tty
from pathlib import Path

from ..lights.dmx import LABEL_GET_PARAMS, LABEL_GET_SERIAL, LABEL_SEND_DMX, MessageReader, pack_message

__all__ = ["SimDMXWidget"]


def _bcd(serial: str) -> bytes:
    digits = serial.rjust(8, "0")[-8:]
    return bytes(int(digits[i]) << 4 | int(digits[i + 1]) for i in (6, 4, 2, 0))


class SimDMXWidget:
    def __init__(self, serial_number: str = "00012345", *, firmware: tuple[int, int] = (1, 44), refresh_hz: int = 40,
                 link_dir=None):
        if not (serial_number.isdigit() and len(serial_number) <= 8):
            raise ValueError("a DMX USB Pro serial number is up to 8 decimal digits")
        self.serial_number = serial_number
        self.firmware = firmware
        self.refresh_hz = refresh_hz
        self.link_dir = Path(link_dir) if link_dir is not None else None
        self.packets = 0
        self._universe = bytearray(512)
        self._lock = threading.Lock()
        self._master = self._slave = None
        self._port: str | None = None
        self._plugs = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reader = MessageReader()

    @property
    def port(self) -> str | None:
        return self._port

    @property
    def levels(self) -> dict[int, int]:
        with self._lock:
            return {ch: round(v * 1000 / 255) for ch, v in enumerate(self._universe) if v}

    def start(self) -> "SimDMXWidget":
        self._plug()
        self._thread = threading.Thread(target=self._serve, name="sim-dmx-widget", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self._unplug()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def unplug(self) -> None:
        with self._lock:
            self._universe[:] = bytes(512)
        self._unplug()

    def replug(self) -> str:
        self._plug()
        return self._port

    def _plug(self) -> None:
        previous = os.ttyname(self._slave) if self._slave is not None else getattr(self, "_last_name", None)
        master, slave = os.openpty()
        while os.ttyname(slave) == previous:
            master2, slave2 = os.openpty()
            os.close(master), os.close(slave)
            master, slave = master2, slave2
        tty.setraw(slave)
        self._last_name = os.ttyname(slave)
        self._port = self._last_name
        if self.link_dir is not None:
            link = self.link_dir / f"ttyDMX{self._plugs}"
            link.symlink_to(self._last_name)
            self._port = str(link)
        self._plugs += 1
        self._reader = MessageReader()
        self._master, self._slave = master, slave

    def _unplug(self) -> None:
        master, slave, self._master, self._slave = self._master, self._slave, None, None
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)
        if self.link_dir is not None and self._port and self._port.startswith(str(self.link_dir)):
            Path(self._port).unlink(missing_ok=True)
        self._port = None

    def _serve(self) -> None:
        while not self._stop.is_set():
            master = self._master
            if master is None:
                self._stop.wait(0.02)
                continue
            try:
                ready, _, _ = select.select([master], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(master, 4096)
            except (OSError, ValueError):  # unplugged under us
                self._stop.wait(0.02)
                continue
            for label, payload in self._reader.feed(data):
                self._handle(master, label, payload)

    def _handle(self, fd: int, label: int, payload: bytes) -> None:
        if label == LABEL_SEND_DMX:
            if payload[:1] == b"\0" and 25 <= len(payload) <= 513:
                with self._lock:
                    self._universe[:] = bytes(512)
                    self._universe[: len(payload) - 1] = payload[1:]
                    self.packets += 1
            return
        if label == LABEL_GET_SERIAL:
            reply = pack_message(LABEL_GET_SERIAL, _bcd(self.serial_number))
        elif label == LABEL_GET_PARAMS:
            fw = self.firmware[0] << 8 | self.firmware[1]
            reply = pack_message(LABEL_GET_PARAMS, struct.pack("<HBBB", fw, 9, 1, self.refresh_hz))
        else:
            return  # the widget ignores what it does not support
        try:
            os.write(fd, reply)
        except OSError:
            pass
