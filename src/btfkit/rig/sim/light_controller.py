"""A simulated dome light controller on a pseudo-terminal.

The simulator opens a pty (``os.openpty``) and serves the protocol of
``docs/light-protocol.md`` on the master side from a thread; a client opens
the slave's device name (``port``) exactly like a real serial port.  It keeps
the true channel levels (``levels``, for tests to read), runs the watchdog,
and injects faults on demand: a lost request or reply, a garbled reply, a
reply with a bad checksum, a partial line, a late reply, a request garbled
on its way in, an ``OK`` for a command not carried out, and unplugging (the
pty is closed; ``replug`` opens a new one under a *new* name).  With
``link_dir`` each plug-in also gets a symlink ``ttyLC<n>`` there (n counting
up), like ``/dev/ttyUSB<n>`` of a real adapter, so a client can find it
again through a glob.
"""

from __future__ import annotations

import os
import random
import select
import threading
import time
import tty
from collections import deque
from pathlib import Path

from ..lights import protocol as P

__all__ = ["SimLightController", "FAULTS"]

FAULTS = ("drop_request", "no_reply", "garbled", "bad_checksum", "partial", "late", "corrupt_request", "ack_only")


class SimLightController:
    """The device side of the light protocol, served on a pty by a thread.

    ``watchdog_s``: all channels go off when no frame with a good checksum
    arrived for that long.  ``inter_byte_timeout_s``: an unfinished request
    line is discarded after that long without a byte.  ``seed`` drives the
    choice of garbled bytes.
    """

    def __init__(self, serial_number: str = "SIM-0001", *, model: str = "BTF-DLC512", firmware: str = "1.0.0",
                 channels: int = P.N_CHANNELS, watchdog_s: float = 10.0, inter_byte_timeout_s: float = 0.5,
                 link_dir=None, seed: int = 0):
        self.identity = P.Identity(model, serial_number, firmware, channels, watchdog_s)
        self.watchdog_s = watchdog_s
        self.inter_byte_timeout_s = inter_byte_timeout_s
        self.link_dir = Path(link_dir) if link_dir is not None else None
        self.watchdog_trips = 0
        self.requests = 0  # requests with a good checksum that reached the command handler
        self._rng = random.Random(seed)
        self._levels: dict[int, int] = {}
        self._state_lock = threading.Lock()
        self._faults: deque = deque()
        self._pending: list[tuple[float, bytes]] = []  # (due time, bytes) for late replies
        self._calls: deque = deque()
        self._wake_r, self._wake_w = os.pipe()
        self._master = self._slave = None
        self._port: str | None = None
        self._plugs = 0
        self._rx = bytearray()
        self._rx_time = 0.0
        self._discarding = False
        self._last_valid = time.monotonic()
        self._running = False
        self._thread: threading.Thread | None = None

    # -- life cycle -----------------------------------------------------
    def start(self) -> "SimLightController":
        self._plug()
        self._running = True
        self._thread = threading.Thread(target=self._serve, name="sim-light-controller", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is not None:
            self._running = False
            os.write(self._wake_w, b"x")
            self._thread.join(30)  # it looks every 10 ms; a loaded machine may take a while to schedule it
            self._thread = None
        self._unplug()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- what tests read and do ------------------------------------------
    @property
    def port(self) -> str | None:
        """The device name a client opens now (None while unplugged)."""
        return self._port

    @property
    def levels(self) -> dict[int, int]:
        """The true levels of the channels that are on."""
        with self._state_lock:
            return dict(self._levels)

    def inject(self, fault: str, count: int = 1, delay_s: float = 0.0) -> None:
        """Apply ``fault`` to the next ``count`` requests with a good checksum
        (``late``: the reply is sent ``delay_s`` after the request;
        ``ack_only``: to the next ``SET``, ``OFF`` or ``WDT``)."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; one of {', '.join(FAULTS)}")
        for _ in range(count):
            self._faults.append((fault, delay_s))

    def unplug(self, power_loss: bool = True) -> None:
        """Close the pty, as pulling the USB cable does; ``power_loss``: the
        controller loses power and comes back with every channel off."""
        self._in_loop(self._unplug)
        if power_loss:
            with self._state_lock:
                self._levels.clear()

    def replug(self) -> str:
        """Open a new pty under a name that differs from the last one."""
        self._in_loop(self._plug)
        return self._port

    # -- pty ---------------------------------------------------------------
    def _plug(self) -> None:
        previous = self._port_device
        spare = []
        master, slave = os.openpty()
        while os.ttyname(slave) == previous:  # a fresh name, as a re-enumerated adapter gets
            spare.append((master, slave))
            master, slave = os.openpty()
        for fds in spare:
            for fd in fds:
                os.close(fd)
        tty.setraw(slave)  # no echo, no line discipline: bytes pass as on a serial wire
        self._master, self._slave = master, slave
        self._port_device = os.ttyname(slave)
        self._plugs += 1
        self._port = self._port_device
        if self.link_dir is not None:
            link = self.link_dir / f"ttyLC{self._plugs - 1}"
            link.symlink_to(self._port_device)
            self._port = str(link)
        self._rx.clear()
        self._pending.clear()
        self._last_valid = time.monotonic()

    _port_device: str | None = None

    def _unplug(self) -> None:
        if self._master is None:
            return
        for fd in (self._master, self._slave):
            os.close(fd)
        self._master = self._slave = None
        if self.link_dir is not None and self._port:
            Path(self._port).unlink(missing_ok=True)
        self._port = None

    def _in_loop(self, fn) -> None:
        """Run ``fn`` on the serving thread (which owns the fds) and wait."""
        if self._thread is None:
            fn()
            return
        done = threading.Event()
        self._calls.append((fn, done))
        os.write(self._wake_w, b"x")
        if not done.wait(5):
            raise RuntimeError("simulated light controller thread did not answer")

    # -- serving -----------------------------------------------------------
    def _serve(self) -> None:
        while self._running:
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            try:
                ready, _, _ = select.select(fds, [], [], 0.01)
                if self._wake_r in ready:
                    os.read(self._wake_r, 64)
            except (OSError, ValueError):
                if not self._running:
                    return  # stop() closed the descriptors while this thread was between two looks
                raise
            while self._calls:
                fn, done = self._calls.popleft()
                fn()
                done.set()
            if self._master is not None and self._master in ready:
                try:
                    data = os.read(self._master, 65536)
                except OSError:
                    data = b""
                self._receive(data)
            self._tick()

    def _tick(self) -> None:
        now = time.monotonic()
        for item in [p for p in self._pending if p[0] <= now]:
            self._pending.remove(item)
            self._write(item[1])
        if self._rx and now - self._rx_time > self.inter_byte_timeout_s:
            self._rx.clear()  # an unfinished line is dropped, never acted on
        with self._state_lock:
            if self._levels and now - self._last_valid > self.watchdog_s:
                self._levels.clear()
                self.watchdog_trips += 1

    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        view = memoryview(data)
        while view:
            n = os.write(self._master, view)
            view = view[n:]

    def _receive(self, data: bytes) -> None:
        self._rx_time = time.monotonic()
        for byte in data:
            self._rx.append(byte)
            if byte == 0x0A:
                line, self._discarding = bytes(self._rx), False
                self._rx.clear()
                if line != b"\n":
                    self._handle_line(line)
            elif len(self._rx) >= P.MAX_LINE and not self._discarding:
                self._rx.clear()
                self._discarding = True
                self._write(P.encode_reply(P.Reply(None, False, "LEN", ("line", "too", "long"))))
            elif self._discarding:
                self._rx.clear()

    def _handle_line(self, line: bytes) -> None:
        fault, delay_s = (None, 0.0)
        try:
            req = P.decode_request(line)
        except P.FrameError as e:
            words = P.ERROR_CODES[e.code].split(":")[0].split()
            self._write(P.encode_reply(P.Reply(e.seq, False, e.code, tuple(words))))
            return
        if self._faults:
            fault, delay_s = self._faults.popleft()
            if fault == "ack_only" and req.command not in ("SET", "OFF", "WDT"):
                self._faults.appendleft((fault, delay_s))  # saved for the next command that acts
                fault = None
        if fault == "drop_request":
            return
        if fault == "corrupt_request":  # as if a byte flipped on the wire: the checksum fails
            self._write(P.encode_reply(P.Reply(req.seq, False, "CHK", ("bad", "checksum"))))
            return
        self._last_valid = time.monotonic()
        self.requests += 1
        reply = P.Reply(req.seq, True) if fault == "ack_only" else self._execute(req)
        out = P.encode_reply(reply)
        if fault == "no_reply":
            return
        if fault == "garbled":  # one byte replaced by a control or high byte; CRC-8 catches any one-byte error
            i = self._rng.randrange(1, len(out) - 1)
            bad = self._rng.choice([b for b in range(256) if b not in (0x0A, 0x0D) and not 0x20 <= b <= 0x7E])
            out = out[:i] + bytes([bad]) + out[i + 1:]
        elif fault == "bad_checksum":
            star = out.rindex(b"*")
            out = out[:star + 1] + b"%02X\n" % ((int(out[star + 1:star + 3], 16) + 1) & 0xFF)
        elif fault == "partial":
            out = out[: len(out) // 2]
        if fault == "late":
            self._pending.append((time.monotonic() + delay_s, out))
        else:
            self._write(out)

    def _execute(self, req: P.Request) -> P.Reply:
        def err(code, *words):
            return P.Reply(req.seq, False, code, tuple(" ".join(words).split()))

        cmd, args = req.command, req.args
        arity = {"PING": 0, "ID?": 0, "OFF": 0, "STATE?": 0, "SET": 2, "WDT": 1}
        if cmd not in arity:
            return err("CMD", "unknown", "command")
        if len(args) != arity[cmd] or not all(a.isdigit() for a in args):
            return err("ARG", cmd, "takes", str(arity[cmd]), "integer", "arguments")
        values = [int(a) for a in args]
        with self._state_lock:
            if cmd == "SET":
                ch, level = values
                if not 0 <= ch < self.identity.channels:
                    return err("RNG", "channel", str(ch), f"not in 0..{self.identity.channels - 1}")
                if not 0 <= level <= P.LEVEL_MAX:
                    return err("RNG", "level", str(level), f"not in 0..{P.LEVEL_MAX}")
                if level:
                    self._levels[ch] = level
                else:
                    self._levels.pop(ch, None)
            elif cmd == "OFF":
                self._levels.clear()
            elif cmd == "WDT":
                lo, hi = P.WATCHDOG_MS_RANGE
                if not lo <= values[0] <= hi:
                    return err("RNG", "watchdog", str(values[0]), f"ms not in {lo}..{hi}")
                self.watchdog_s = values[0] / 1000.0
            elif cmd == "STATE?":
                return P.Reply(req.seq, True, None, P.format_state(self._levels))
            elif cmd == "ID?":
                ident = P.Identity(self.identity.model, self.identity.serial, self.identity.firmware,
                                   self.identity.channels, self.watchdog_s)
                return P.Reply(req.seq, True, None, P.format_identity(ident))
        return P.Reply(req.seq, True)
