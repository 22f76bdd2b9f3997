"""A threaded PTP/IP server on loopback in front of a :class:`PTPResponder`.

It is the camera end of :mod:`btfkit.rig.ptp.ptpip`: it accepts
InitCommandRequest with any GUID, gives out a connection number, accepts
the InitEventRequest carrying it, then serves operations on the command
connection and pumps the responder's events onto the event connection.
The command and event connections share one port, or use two when
``event_port`` is given (0: an ephemeral one), as gphoto2's
``ptpip:IP:PORT:EVTPORT`` spelling expects.

One initiator at a time, as a camera: a new InitCommandRequest replaces the
previous connection pair.  The ``drop`` fault (and :meth:`drop`) closes
both connections and ends the session.

With a :class:`~.timing.USBBus` (``link``), a data phase to the host takes
its turn on that shared link first: the camera waits until the link has
carried the object at its bandwidth, as cameras sharing one bus or one
network uplink do, then sends it.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
import uuid

from ..ptp.errors import PTPConnectionError, PTPTimeoutError
from ..ptp.ptpip import (DATA_CHUNK, PROTOCOL_VERSION, DataPhase, PacketStream, PacketType, decode_name, encode_name,
                         pack_packet, receive_data_out)
from .ptp_responder import ConnectionDropped, PTPResponder
from .timing import USBBus

__all__ = ["PTPIPServer"]

POLL_S = 0.1  # how often idle threads look at the stop flag
PEER_TIMEOUT_S = 5.0  # a started packet or data phase must complete within this


class _Link:
    """One initiator's command + event connection pair."""

    def __init__(self, number: int, cmd: PacketStream):
        self.number = number
        self.cmd = cmd
        self.evt: PacketStream | None = None
        self.alive = True

    def close(self) -> None:
        self.alive = False
        for stream in (self.cmd, self.evt):
            if stream is not None:
                try:
                    stream.sock.shutdown(socket.SHUT_RDWR)  # wakes a peer blocked in recv at once
                except OSError:
                    pass
                stream.sock.close()


class PTPIPServer:
    """Serve ``responder`` over PTP/IP on ``host:port`` (0: ephemeral)."""

    def __init__(self, responder: PTPResponder, host: str = "127.0.0.1", port: int = 0,
                 event_port: int | None = None, *, name: str = "btfkit-sim", guid: bytes | None = None,
                 link: USBBus | None = None):
        self.responder = responder
        self.link = link
        self.host = host
        self.name = name
        self.guid = guid if guid is not None else uuid.UUID(int=0xB7F0 << 112 | 1).bytes
        self._requested = (port, event_port)
        self._listeners: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._link: _Link | None = None
        self._numbers = 0
        self.port = self.event_port = None
        self.guids_seen: list[bytes] = []

    # -- lifecycle -------------------------------------------------------------

    def _listen(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, port))
        sock.listen(4)
        sock.settimeout(POLL_S)
        self._listeners.append(sock)
        return sock

    def start(self) -> "PTPIPServer":
        port, event_port = self._requested
        self.port = self._listen(port).getsockname()[1]
        self.event_port = self.port if event_port is None else self._listen(event_port).getsockname()[1]
        for sock in self._listeners:
            self._spawn(self._accept_loop, sock)
        return self

    def stop(self) -> None:
        self._stop.set()
        self.drop()
        for sock in self._listeners:
            sock.close()
        for thread in self._threads:
            thread.join(2.0)
        self._listeners.clear()
        self._threads.clear()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def url(self) -> str:
        """The btfkit transport URL of this server."""
        return f"ptpip://{self.host}:{self.port}?event_port={self.event_port}"

    @property
    def gphoto2_port(self) -> str:
        """The port string for ``gphoto2 --port``."""
        return f"ptpip:{self.host}:{self.port}:{self.event_port}"

    def drop(self) -> None:
        """Close the current connections (as a camera that lost power or Wi-Fi)."""
        with self._lock:
            link, self._link = self._link, None
        if link is not None:
            link.close()
            self.responder.reset_session()

    def _spawn(self, target, *args) -> None:
        thread = threading.Thread(target=target, args=args, daemon=True, name=f"ptpip-sim-{target.__name__}")
        self._threads = [t for t in self._threads if t.is_alive()] + [thread]
        thread.start()

    # -- connections -----------------------------------------------------------

    def _accept_loop(self, listener: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                sock, _ = listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._spawn(self._serve_connection, sock)

    def _serve_connection(self, sock: socket.socket) -> None:
        stream = PacketStream(sock, "simulated camera")
        try:
            ptype, body = stream.read_packet(time.monotonic() + PEER_TIMEOUT_S)
            if ptype == PacketType.INIT_COMMAND_REQUEST:
                self._command_connection(stream, body)
            elif ptype == PacketType.INIT_EVENT_REQUEST:
                self._event_connection(stream, body)
        except (PTPConnectionError, PTPTimeoutError):
            pass
        finally:
            sock.close()

    def _init_fail(self, stream: PacketStream, reason: int = 1) -> None:
        stream.send(pack_packet(PacketType.INIT_FAIL, struct.pack("<I", reason)), time.monotonic() + PEER_TIMEOUT_S)

    def _command_connection(self, stream: PacketStream, body: bytes) -> None:
        if len(body) < 16:
            return self._init_fail(stream)
        self.guids_seen.append(body[:16])  # any GUID is accepted
        decode_name(body, 16, "InitCommandRequest")
        self.drop()  # one initiator at a time: the newcomer wins
        with self._lock:
            self._numbers += 1
            link = self._link = _Link(self._numbers, stream)
        ack = struct.pack("<I", link.number) + self.guid + encode_name(self.name) + struct.pack("<I", PROTOCOL_VERSION)
        stream.send(pack_packet(PacketType.INIT_COMMAND_ACK, ack), time.monotonic() + PEER_TIMEOUT_S)
        while link.alive and not self._stop.is_set():
            try:
                ptype, body = stream.read_packet(time.monotonic() + POLL_S)
            except PTPTimeoutError:
                continue  # nothing consumed: keep waiting for the next request
            deadline = time.monotonic() + PEER_TIMEOUT_S
            if ptype == PacketType.OPERATION_REQUEST:
                if not self._operation(link, body, deadline):
                    return
            elif ptype == PacketType.PING:
                stream.send(pack_packet(PacketType.PONG), deadline)
            else:
                break
        if self._link is link:
            self.drop()

    def _operation(self, link: _Link, body: bytes, deadline: float) -> bool:
        if len(body) < 10 or (len(body) - 10) % 4:
            raise PTPConnectionError(f"OperationRequest body of {len(body)} bytes")
        phase, code, tid = struct.unpack_from("<IHI", body)
        params = struct.unpack_from(f"<{(len(body) - 10) // 4}I", body, 10)
        data_out = receive_data_out(link.cmd, deadline) if phase == DataPhase.OUT else None
        try:
            reply = self.responder.handle(code, tid, params, data_out)
        except ConnectionDropped:
            self.drop()
            return False
        if reply.data is not None:
            self._send_data(link.cmd, tid, reply.data, reply.declared_length, deadline)
        response = struct.pack(f"<HI{len(reply.params)}I", reply.code, tid, *reply.params)
        link.cmd.send(pack_packet(PacketType.OPERATION_RESPONSE, response), deadline)
        return True

    def _send_data(self, stream: PacketStream, tid: int, data: bytes, declared: int | None, deadline: float) -> None:
        # Like ptpip.send_data_phase, but the announced total may differ from the
        # bytes sent: that is how the truncated-object fault reaches the wire.
        total = len(data) if declared is None else declared
        if self.link is not None:
            _, end = self.link.reserve(len(data))
            wait = end - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        stream.send(pack_packet(PacketType.START_DATA, struct.pack("<IQ", tid, total)), deadline)
        view = memoryview(data)
        while len(view) > DATA_CHUNK:
            stream.send(pack_packet(PacketType.DATA, struct.pack("<I", tid) + bytes(view[:DATA_CHUNK])), deadline)
            view = view[DATA_CHUNK:]
        stream.send(pack_packet(PacketType.END_DATA, struct.pack("<I", tid) + bytes(view)), deadline)

    def _event_connection(self, stream: PacketStream, body: bytes) -> None:
        number = struct.unpack_from("<I", body)[0] if len(body) >= 4 else None
        with self._lock:
            link = self._link
            ok = link is not None and link.number == number and link.evt is None
            if ok:
                link.evt = stream
        if not ok:
            return self._init_fail(stream)
        stream.send(pack_packet(PacketType.INIT_EVENT_ACK), time.monotonic() + PEER_TIMEOUT_S)
        while link.alive and not self._stop.is_set():
            event = self.responder.next_event(POLL_S)
            if event is None:
                continue
            if not link.alive:
                # this connection was replaced while we waited: the event is the new one's
                self.responder.requeue_event(event)
                break
            body = struct.pack(f"<HI{len(event.params)}I", event.code, event.transaction_id, *event.params)
            try:
                stream.send(pack_packet(PacketType.EVENT, body), time.monotonic() + PEER_TIMEOUT_S)
            except (PTPConnectionError, PTPTimeoutError):
                self.responder.requeue_event(event)
                break
