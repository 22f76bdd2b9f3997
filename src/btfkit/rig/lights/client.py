"""``LightController``: the host side of the light protocol over pyserial.

The port is opened with ``serial.serial_for_url``, so a device name
(``/dev/ttyUSB0``), ``socket://host:port`` and ``loop://`` all work.  Each
command is one request/reply exchange with a fresh sequence number; a reply
that does not arrive in ``timeout_s``, arrives garbled or reports that the
request arrived garbled is retried up to ``retries`` times (every command is
idempotent, so resending is safe).  Replies with another sequence number are
late answers to an earlier try and are skipped.  When the port itself fails
(the adapter was unplugged) the client looks for the device again, by its
serial number, among the candidate ports (a glob or a callable) for up to
``reconnect_timeout_s``, and puts back the levels it had set.  While open, a
keep-alive ping every quarter of the device's watchdog time keeps the lights
on during long exposures; the lights go all-off on ``close``, on leaving the
``with`` block, at interpreter exit and on SIGTERM/SIGINT (see ``safety``).
"""

from __future__ import annotations

import glob
import logging
import threading
import time
from typing import Callable, Iterable

import serial

try:
    import termios
except ImportError:  # not POSIX
    termios = None

from ...errors import DeviceError
from . import protocol as P
from .safety import ExitGuard

__all__ = ["LightController", "SerialDevice", "candidate_ports"]

log = logging.getLogger(__name__)
# what a port whose device went away raises: pyserial wraps most of it, but
# not termios.tcflush's EIO on a hung-up tty
_PORT_ERRORS = (serial.SerialException, OSError) + ((termios.error,) if termios else ())
_READ_SLICE_S = 0.02  # pyserial read timeout; the reply deadline is checked between slices


class _Retry(Exception):
    """A failed exchange worth another try; the message says why."""


class _PortLost(_Retry):
    """The port failed: the device is probably unplugged."""


def candidate_ports(candidates, current: str | None = None) -> list[str]:
    """Port names to search: ``current`` first, then the glob's matches (sorted)
    or what the callable returns."""
    if candidates is None:
        found: Iterable[str] = []
    elif isinstance(candidates, str):
        found = sorted(glob.glob(candidates))
    else:
        found = candidates()
    names = [current] if current else []
    return names + [n for n in found if n != current]


class SerialDevice:
    """What the light clients share: a device on a serial port, found (again)
    by its serial number among candidate ports.

    Subclasses set ``kind`` (for messages), ``port``, ``serial_number``,
    ``candidates``, ``reconnect_timeout_s`` and ``_serial`` (the open port or
    None), and implement ``_probe(port) -> bool`` (open ``port`` and check
    the device there is the one wanted), ``_restore()`` (put back what
    the host had set, after a reconnect), ``open()`` and ``close()`` (which
    ends with :meth:`_release`).  ``guard``: switch everything off when the
    process exits or is signalled while the device is open.
    """

    kind = "device"
    _port_errors: tuple = _PORT_ERRORS

    def __init__(self, port: str, *, timeout_s: float, retries: int, serial_number: str | None,
                 candidates, reconnect_timeout_s: float, guard: bool = True):
        self.port = port
        self.timeout_s = timeout_s
        self.retries = retries
        self.serial_number = serial_number
        self.candidates = candidates
        self.reconnect_timeout_s = reconnect_timeout_s
        self.identity: P.Identity | None = None
        self.reconnects = 0
        self._serial = None
        self._tried: list[str] = []
        self._lock = threading.RLock()
        self._guard = ExitGuard(self._off_at_exit) if guard else None

    def __enter__(self):
        if self._serial is None:
            self.open()
        return self

    def _off_at_exit(self) -> None:
        if self.identity is not None:
            self.close()

    def _release(self) -> None:
        """The end of ``close``: the exit guard off, the port closed."""
        if self._guard:
            self._guard.uninstall()
        with self._lock:
            self._drop_port()
            self.identity = None

    def _drop_port(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except self._port_errors:
                pass
        self._serial = None

    def _find(self) -> bool:
        self._tried = candidate_ports(self.candidates, self.port)
        return any(self._probe(port) for port in self._tried)

    def _not_found(self, waited_s: float) -> str:
        who = f"{self.kind} {self.serial_number}" if self.serial_number else self.kind
        after = f" within {waited_s:g} s" if waited_s else ""
        return f"{who}: not found{after} (ports tried: {', '.join(self._tried) or 'none'})"

    def _reconnect(self) -> None:
        """Find the device again by serial number among the candidate ports,
        then :meth:`_restore`."""
        deadline = time.monotonic() + self.reconnect_timeout_s
        while not self._find():
            if time.monotonic() > deadline:
                raise DeviceError(self._not_found(self.reconnect_timeout_s))
            time.sleep(0.05)
        self.reconnects += 1
        log.warning("%s: reconnected", self.name)
        self._restore()

    def _restore(self) -> None:
        pass


class LightController(SerialDevice):
    """A dome light controller (``docs/light-protocol.md``) on a serial port.

    ``serial_number``: the device to talk to; when given, a device on ``port``
    with another number is refused; when not, it is learnt from ``ID?`` at
    open.  ``candidates``: a glob (``"/dev/ttyUSB*"``) or a callable returning
    port names, searched when the device has to be found again.
    ``keepalive``: ping while idle so that the device watchdog does not fire.
    ``watchdog_s``: set the device watchdog at open (None: keep the device's).
    """

    kind = "light controller"

    def __init__(self, port: str, *, baudrate: int = 115200, timeout_s: float = 1.0, retries: int = 3,
                 serial_number: str | None = None,
                 candidates: str | Callable[[], Iterable[str]] | None = None,
                 reconnect_timeout_s: float = 10.0, keepalive: bool = True,
                 watchdog_s: float | None = None, guard: bool = True):
        super().__init__(port, timeout_s=timeout_s, retries=retries, serial_number=serial_number,
                         candidates=candidates, reconnect_timeout_s=reconnect_timeout_s, guard=guard)
        self.baudrate = baudrate
        self.keepalive = keepalive
        self.watchdog_s = watchdog_s
        self._rx = bytearray()
        self._seq = 0
        self._expected: dict[int, int] = {}  # what the host last set, re-applied after a reconnect
        self._last_tx = 0.0
        self._stop = threading.Event()
        self._pinger: threading.Thread | None = None

    # -- life cycle -------------------------------------------------------
    @property
    def name(self) -> str:
        sn = self.serial_number or "?"
        return f"light controller {sn} on {self.port}"

    def open(self) -> "LightController":
        """Open the port, identify the device, set its watchdog, start the
        keep-alive and install the exit guard."""
        with self._lock:
            # one pass over the configured port and the candidates: a missing
            # device at start-up is an error, not something to wait for
            if not self._find():
                raise DeviceError(self._not_found(0.0))
            if self.watchdog_s is not None:
                self.identify()
        if self._guard:
            self._guard.install()
        if self.keepalive:
            self._stop.clear()
            self._pinger = threading.Thread(target=self._keep_alive, name="light-keepalive", daemon=True)
            self._pinger.start()
        return self

    def close(self) -> None:
        """All off (verified), then release the port and the exit guard."""
        try:
            if self._serial is not None or self.identity is not None:
                self.all_off()
        finally:
            self._stop.set()
            if self._pinger is not None and self._pinger is not threading.current_thread():
                self._pinger.join(self.timeout_s * (self.retries + 2))
            self._pinger = None
            self._release()

    def __exit__(self, exc_type, exc, tb):
        try:
            self.close()
        except DeviceError as e:
            if exc is None:
                raise
            log.error("%s: all-off on leaving after %s failed: %s", self.name, exc_type.__name__, e)

    # -- commands -----------------------------------------------------------
    def identify(self) -> P.Identity:
        """``ID?``: model, serial number, firmware, channels, watchdog."""
        self._check_identity(self._transact("ID?"))
        return self.identity

    def ping(self) -> None:
        self._transact("PING")

    def set_level(self, channel: int, level: int) -> None:
        """``SET``: one channel to ``level`` per mille (0 = off); others keep theirs."""
        self._check_channel(channel, level)
        self._transact("SET", str(channel), str(level))
        if level:
            self._expected[channel] = level
        else:
            self._expected.pop(channel, None)

    def all_off(self, verify: bool = True) -> None:
        """``OFF``, then (``verify``) check with ``STATE?`` that nothing is on
        (``OFF`` again if something still is, up to ``retries`` more times)."""
        with self._lock:
            for attempt in range(self._verify_attempts):
                self._transact("OFF")
                self._expected.clear()
                if not verify:
                    return
                got = self.state()
                if not got:
                    return
                log.warning("%s: state %s after all-off; switching off again", self.name, got)
        raise DeviceError(f"{self.name}: state {got} after all-off, expected {{}}")

    def state(self) -> dict[int, int]:
        """``STATE?``: {channel: level} of the channels that are on."""
        return P.parse_state(self._transact("STATE?").data, self.name)

    def set_only(self, channel: int, level: int) -> None:
        """Exactly this channel on at ``level``, every other off, verified by
        ``STATE?`` (the whole switch again if the state is wrong, up to
        ``retries`` more times)."""
        self._check_channel(channel, level)
        want = {channel: level} if level else {}
        with self._lock:
            for attempt in range(self._verify_attempts):
                self._transact("OFF")
                self._expected.clear()
                if level:
                    self.set_level(channel, level)
                got = self.state()
                if got == want:
                    return
                log.warning("%s: state %s after switching channel %d to %d; switching again", self.name, got,
                            channel, level)
        raise DeviceError(f"{self.name}: after switching only channel {channel} to {level} the state is {got}")

    @property
    def _verify_attempts(self) -> int:
        """Tries of a switch whose ``STATE?`` disagrees (a command acknowledged but not done)."""
        return max(2, self.retries + 1)

    # -- checks -----------------------------------------------------------------
    def _check_channel(self, channel: int, level: int) -> None:
        n = self.identity.channels if self.identity else P.N_CHANNELS
        if not (isinstance(channel, int) and 0 <= channel < n):
            raise DeviceError(f"{self.name}: channel {channel!r} not in 0..{n - 1}")
        if not (isinstance(level, int) and 0 <= level <= P.LEVEL_MAX):
            raise DeviceError(f"{self.name}: level {level!r} not in 0..{P.LEVEL_MAX} (per mille)")

    def _verify(self, want: dict[int, int], when: str) -> None:
        got = self.state()
        if got != want:
            raise DeviceError(f"{self.name}: state {got} {when}, expected {want}")

    def _check_identity(self, reply: P.Reply) -> None:
        ident = P.parse_identity(reply.data, self.name)
        if self.serial_number is not None and ident.serial != self.serial_number:
            raise DeviceError(f"{self.name}: device answers with serial number {ident.serial}")
        self.serial_number = ident.serial
        self.identity = ident

    # -- the wire -----------------------------------------------------------
    def _connect(self, port: str) -> None:
        try:
            self._serial = serial.serial_for_url(port, baudrate=self.baudrate, timeout=_READ_SLICE_S,
                                                 write_timeout=self.timeout_s)
            self._serial.reset_input_buffer()
        except (*_PORT_ERRORS, ValueError) as e:
            self._drop_port()
            raise DeviceError(f"light controller on {port}: cannot open: {e}") from None
        self._rx.clear()

    def _exchange(self, command: str, *args: str) -> P.Reply:
        """One try: send the request, wait for its reply.  Raises ``_Retry``
        for what another try may fix, ``DeviceError`` for what it will not."""
        if self._serial is None:
            raise _PortLost("port is closed")
        self._seq = (self._seq + 1) & 0xFF
        seq = self._seq
        frame = P.encode_request(P.Request(seq, command, tuple(args)))
        try:
            self._serial.reset_input_buffer()
            self._rx.clear()
            self._serial.write(frame)
            reply = self._read_reply(seq)
        except _PORT_ERRORS as e:
            raise _PortLost(f"port failed: {e}") from None
        self._last_tx = time.monotonic()
        if reply.ok:
            return reply
        text = f"ERR {reply.code} {' '.join(reply.data)}".strip()
        if reply.code in ("CHK", "FRM", "LEN"):  # our request arrived damaged
            raise _Retry(f"device answered {text}")
        raise DeviceError(f"{self.name}: {' '.join([command, *args])}: device answered {text}")

    def _read_reply(self, seq: int) -> P.Reply:
        deadline = time.monotonic() + self.timeout_s
        while True:
            nl = self._rx.find(b"\n")
            if nl >= 0:
                line = bytes(self._rx[: nl + 1])
                del self._rx[: nl + 1]
                try:
                    reply = P.decode_reply(line)
                except P.FrameError as e:
                    raise _Retry(str(e)) from None
                if reply.seq is None or reply.seq == seq:
                    return reply
                continue  # a late reply to an earlier try
            if len(self._rx) > P.MAX_LINE:
                raise _Retry(f"light reply: no newline in {P.abbreviate(bytes(self._rx))}")
            if time.monotonic() > deadline:
                partial = f"; partial line {P.abbreviate(bytes(self._rx))}" if self._rx else ""
                raise _Retry(f"no reply in {self.timeout_s:g} s{partial}")
            self._rx += self._serial.read(max(1, self._serial.in_waiting))

    def _transact(self, command: str, *args: str) -> P.Reply:
        """``_exchange`` with retries and, when the port failed, a reconnect."""
        with self._lock:
            why = ""
            for attempt in range(self.retries + 1):
                try:
                    if self._serial is None:
                        self._reconnect()
                    return self._exchange(command, *args)
                except _PortLost as e:
                    why = str(e)
                    self._drop_port()
                except _Retry as e:
                    why = str(e)
                log.info("%s: %s: try %d failed: %s", self.name, command, attempt + 1, why)
            raise DeviceError(f"{self.name}: {' '.join([command, *args])}: no valid reply after "
                              f"{self.retries + 1} tries; last: {why}")

    def _probe(self, port: str) -> bool:
        try:
            self._connect(port)
            self._check_identity(self._exchange("ID?"))
            if self.watchdog_s is not None:
                self._exchange("WDT", str(round(self.watchdog_s * 1000)))
        except (_Retry, DeviceError) as e:
            log.info("light controller: probing %s: %s", port, e)
            self._drop_port()
            return False
        self.port = port
        return True

    def _restore(self) -> None:
        if not self._expected:
            return
        try:
            self._exchange("OFF")
            for ch, lv in sorted(self._expected.items()):
                self._exchange("SET", str(ch), str(lv))
        except _Retry as e:
            log.warning("%s: restoring levels after reconnect failed: %s", self.name, e)

    def _keep_alive(self) -> None:
        while not self._stop.is_set():
            ident = self.identity
            period = (ident.watchdog_s if ident else 10.0) / 4.0
            if self._stop.wait(max(0.01, period - (time.monotonic() - self._last_tx))):
                return
            if time.monotonic() - self._last_tx >= period:
                try:
                    self.ping()
                except DeviceError as e:
                    log.error("%s: keep-alive ping failed: %s", self.name, e)
