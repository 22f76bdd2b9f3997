"""PTP/IP: PTP over TCP (CIPA DC-005, as implemented by libgphoto2's ptpip.c).

Two TCP connections to the camera: the command/data connection, opened
with InitCommandRequest → InitCommandAck, and the event connection, opened
with InitEventRequest (carrying the connection number the ack gave) →
InitEventAck.  Every packet starts with u32 length (whole packet) and u32
type.  A transaction is OperationRequest, optionally StartData + Data… +
EndData in either direction, then OperationResponse.

:class:`PacketStream` keeps whatever a socket returned in a buffer and hands
out a packet only once it is complete, so partial reads add up and a
timeout while waiting for a packet leaves the stream in step.
"""

from __future__ import annotations

import socket
import struct
import time
import uuid
from enum import IntEnum
from typing import Iterator, Sequence

from .errors import DataPhaseTooLargeError, PTPConnectionError, PTPError, PTPTimeoutError
from .transport import DEFAULT_TIMEOUT_S, DataSink, Event, Response, Transport, as_sink, parse_ptpip_url, register_scheme

__all__ = [
    "PacketType",
    "DataPhase",
    "PacketStream",
    "PTPIPTransport",
    "pack_packet",
    "encode_name",
    "decode_name",
    "PROTOCOL_VERSION",
    "DATA_CHUNK",
]

PROTOCOL_VERSION = 0x00010000  # major 1, minor 0 (u16 minor first on the wire)
DATA_CHUNK = 1 << 16  # payload bytes per Data packet we send
READ_CHUNK = 1 << 20  # most bytes handed to a data sink at once
MAX_CONTROL_PACKET = 1 << 16  # non-Data packets are small; bigger means garbage
HEADER = struct.Struct("<II")


class PacketType(IntEnum):
    INIT_COMMAND_REQUEST = 1
    INIT_COMMAND_ACK = 2
    INIT_EVENT_REQUEST = 3
    INIT_EVENT_ACK = 4
    INIT_FAIL = 5
    OPERATION_REQUEST = 6
    OPERATION_RESPONSE = 7
    EVENT = 8
    START_DATA = 9
    DATA = 10
    CANCEL = 11
    END_DATA = 12
    PING = 13
    PONG = 14


class DataPhase(IntEnum):
    """DataPhaseInfo of an OperationRequest."""

    NONE_OR_IN = 1
    OUT = 2


def pack_packet(ptype: int, body: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(body), ptype) + body


def encode_name(name: str) -> bytes:
    """A friendly name: UTF-16LE, NUL-terminated (no count prefix in PTP/IP)."""
    return name.encode("utf-16-le") + b"\0\0"


def decode_name(body: bytes, offset: int, what: str) -> tuple[str, int]:
    """(name, offset after its NUL) of a NUL-terminated UTF-16LE name at ``offset``."""
    for end in range(offset, len(body) - 1, 2):
        if body[end : end + 2] == b"\0\0":
            try:
                return body[offset:end].decode("utf-16-le"), end + 2
            except UnicodeDecodeError:
                break
    raise PTPConnectionError(f"PTP/IP {what}: friendly name at byte offset {8 + offset} is not NUL-terminated UTF-16LE")


class PacketStream:
    """Framed PTP/IP packets over one socket, with deadlines on every read."""

    def __init__(self, sock: socket.socket, what: str):
        self.sock = sock
        self.what = what
        self.buf = bytearray()

    def _fill(self, n: int, deadline: float) -> None:
        while len(self.buf) < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PTPTimeoutError(f"PTP/IP {self.what}: timed out waiting for data ({len(self.buf)} of {n} bytes)")
            try:
                self.sock.settimeout(remaining)
                chunk = self.sock.recv(max(READ_CHUNK, n - len(self.buf)))
            except socket.timeout:
                continue
            except OSError as exc:
                raise PTPConnectionError(f"PTP/IP {self.what}: {exc}") from None
            if not chunk:
                where = "mid-packet" if self.buf else "between packets"
                raise PTPConnectionError(f"PTP/IP {self.what}: peer closed the connection {where}")
            self.buf += chunk

    def _take(self, n: int) -> bytes:
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out

    def read_packet(self, deadline: float) -> tuple[int, bytes]:
        """(type, body) of the next non-Data packet, whole or not at all."""
        self._fill(HEADER.size, deadline)
        length, ptype = HEADER.unpack_from(self.buf)
        # Data packets are read by read_header and read_chunks; one here is out of
        # step, and it must not be buffered whole first (its length is 32 bits)
        if length < HEADER.size or length > MAX_CONTROL_PACKET:
            raise PTPConnectionError(f"PTP/IP {self.what}: packet header says length {length} (type {ptype})")
        self._fill(length, deadline)
        self._take(HEADER.size)
        return ptype, self._take(length - HEADER.size)

    def read_header(self, deadline: float) -> tuple[int, int]:
        """(type, body length) of the next packet; its body is left to read."""
        self._fill(HEADER.size, deadline)
        length, ptype = HEADER.unpack_from(self.buf)
        if length < HEADER.size:
            raise PTPConnectionError(f"PTP/IP {self.what}: packet header says length {length} (type {ptype})")
        self._take(HEADER.size)
        return ptype, length - HEADER.size

    def read_exact(self, n: int, deadline: float) -> bytes:
        self._fill(n, deadline)
        return self._take(n)

    def read_chunks(self, n: int, deadline: float) -> Iterator[bytes]:
        """Yield the next ``n`` bytes in pieces of at most READ_CHUNK."""
        while n > 0:
            if not self.buf:
                self._fill(1, deadline)
            piece = self._take(min(n, len(self.buf), READ_CHUNK))
            n -= len(piece)
            yield piece

    def send(self, data: bytes, deadline: float) -> None:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise PTPTimeoutError(f"PTP/IP {self.what}: timed out before sending")
        try:
            self.sock.settimeout(remaining)
            self.sock.sendall(data)
        except socket.timeout:
            raise PTPTimeoutError(f"PTP/IP {self.what}: timed out sending {len(data)} bytes") from None
        except OSError as exc:
            raise PTPConnectionError(f"PTP/IP {self.what}: {exc}") from None


def send_data_phase(stream: PacketStream, tid: int, data: bytes, deadline: float) -> None:
    """StartData (total length), Data packets, EndData carrying the last piece."""
    stream.send(pack_packet(PacketType.START_DATA, struct.pack("<IQ", tid, len(data))), deadline)
    view = memoryview(data)
    while len(view) > DATA_CHUNK:
        stream.send(pack_packet(PacketType.DATA, struct.pack("<I", tid) + bytes(view[:DATA_CHUNK])), deadline)
        view = view[DATA_CHUNK:]
    stream.send(pack_packet(PacketType.END_DATA, struct.pack("<I", tid) + bytes(view)), deadline)


def receive_data_phase(stream: PacketStream, start_body: bytes, deadline: float, sink, limit: int | None = None) -> int:
    """Read Data… EndData after a StartData body; feed payload to ``sink``; return the count.

    The total announced by StartData must equal the bytes that arrive: a
    short or long data phase raises :class:`PTPConnectionError`; one that
    announces more than ``limit`` bytes, :class:`DataPhaseTooLargeError`
    before any is read.
    """
    if len(start_body) < 12:
        raise PTPConnectionError(f"PTP/IP StartData: {len(start_body) + 8} bytes, needs 20")
    tid, total = struct.unpack_from("<IQ", start_body)
    if limit is not None and total > limit and total != 0xFFFFFFFFFFFFFFFF:
        raise DataPhaseTooLargeError(f"PTP/IP data phase of transaction {tid}: announces {total} bytes, "
                                     f"more than the {limit} this operation may bring")
    got = 0
    while True:
        ptype, n = stream.read_header(deadline)
        if ptype not in (PacketType.DATA, PacketType.END_DATA) or n < 4:
            raise PTPConnectionError(f"PTP/IP data phase of transaction {tid}: unexpected packet type {ptype} after {got} of {total} bytes")
        (ptid,) = struct.unpack("<I", stream.read_exact(4, deadline))
        if ptid != tid:
            raise PTPConnectionError(f"PTP/IP data phase: packet for transaction {ptid} inside transaction {tid}")
        for piece in stream.read_chunks(n - 4, deadline):
            got += len(piece)
            if got > total:
                raise PTPConnectionError(f"PTP/IP data phase of transaction {tid}: more than the announced {total} bytes")
            if limit is not None and got > limit:  # StartData said "unknown length" (all ones)
                raise DataPhaseTooLargeError(f"PTP/IP data phase of transaction {tid}: more than the {limit} bytes "
                                             "this operation may bring")
            if sink is not None:
                sink(piece)
        if ptype == PacketType.END_DATA:
            if got != total:
                raise PTPConnectionError(f"PTP/IP data phase of transaction {tid}: ended after {got} of {total} announced bytes")
            return got


def receive_data_out(stream: PacketStream, deadline: float) -> bytes:
    """Server side: a whole host → camera data phase (small: property values, infos)."""
    ptype, body = stream.read_packet(deadline)
    if ptype != PacketType.START_DATA:
        raise PTPConnectionError(f"PTP/IP: expected StartData, got packet type {ptype}")
    parts: list[bytes] = []
    receive_data_phase(stream, body, deadline, parts.append)
    return b"".join(parts)


class PTPIPTransport(Transport):
    """The initiator (host) side of PTP/IP."""

    def __init__(self, host: str, port: int = 15740, event_port: int | None = None, *, timeout: float = 8.0,
                 guid: bytes | None = None, name: str = "btfkit"):
        self.guid = guid if guid is not None else uuid.uuid4().bytes
        if len(self.guid) != 16:
            raise PTPError(f"PTP/IP GUID must be 16 bytes, not {len(self.guid)}")
        self.closed = False
        self._cmd = self._evt = None
        deadline = time.monotonic() + timeout
        try:
            self._cmd = PacketStream(self._connect(host, port, timeout), "command connection")
            body = self.guid + encode_name(name) + struct.pack("<I", PROTOCOL_VERSION)
            self._cmd.send(pack_packet(PacketType.INIT_COMMAND_REQUEST, body), deadline)
            ptype, body = self._cmd.read_packet(deadline)
            self._check_init(ptype, body, PacketType.INIT_COMMAND_ACK, "InitCommandRequest")
            if len(body) < 20:
                raise PTPConnectionError(f"PTP/IP InitCommandAck: {len(body) + 8} bytes, needs at least 30")
            (self.connection_number,) = struct.unpack_from("<I", body)
            self.camera_guid = body[4:20]
            self.camera_name, _ = decode_name(body, 20, "InitCommandAck")
            self._evt = PacketStream(self._connect(host, event_port or port, timeout), "event connection")
            self._evt.send(pack_packet(PacketType.INIT_EVENT_REQUEST, struct.pack("<I", self.connection_number)), deadline)
            ptype, body = self._evt.read_packet(deadline)
            self._check_init(ptype, body, PacketType.INIT_EVENT_ACK, "InitEventRequest")
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _connect(host: str, port: int, timeout: float) -> socket.socket:
        try:
            sock = socket.create_connection((host, port), timeout=timeout)
        except socket.timeout:
            raise PTPTimeoutError(f"PTP/IP {host}:{port}: connect timed out after {timeout:g} s") from None
        except OSError as exc:
            raise PTPConnectionError(f"PTP/IP {host}:{port}: {exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return sock

    @staticmethod
    def _check_init(ptype: int, body: bytes, wanted: int, what: str) -> None:
        if ptype == PacketType.INIT_FAIL:
            reason = struct.unpack_from("<I", body)[0] if len(body) >= 4 else None
            raise PTPConnectionError(f"PTP/IP {what} refused by the camera (InitFail, reason {reason})")
        if ptype != wanted:
            raise PTPConnectionError(f"PTP/IP {what}: expected packet type {wanted}, got {ptype}")

    def _require_open(self):
        if self.closed:
            raise PTPConnectionError("PTP/IP transport is closed (after close() or an earlier wire error)")

    def transact(self, code: int, transaction_id: int, params: Sequence[int] = (), *, data_out: bytes | None = None,
                 data_in: DataSink = None, timeout: float = DEFAULT_TIMEOUT_S, data_limit: int | None = None) -> Response:
        self._require_open()
        if len(params) > 5:
            raise PTPError(f"PTP operation 0x{code:04x}: {len(params)} params, at most 5")
        sink = as_sink(data_in)
        deadline = time.monotonic() + timeout
        phase = DataPhase.OUT if data_out is not None else DataPhase.NONE_OR_IN
        body = struct.pack(f"<IHI{len(params)}I", phase, code, transaction_id, *params)
        try:
            self._cmd.send(pack_packet(PacketType.OPERATION_REQUEST, body), deadline)
            if data_out is not None:
                send_data_phase(self._cmd, transaction_id, data_out, deadline)
            while True:
                ptype, body = self._cmd.read_packet(deadline)
                if ptype == PacketType.START_DATA:
                    receive_data_phase(self._cmd, body, deadline, sink, data_limit)
                elif ptype == PacketType.OPERATION_RESPONSE:
                    return self._response(body, transaction_id)
                elif ptype == PacketType.PING:
                    self._cmd.send(pack_packet(PacketType.PONG), deadline)
                else:
                    raise PTPConnectionError(f"PTP/IP: unexpected packet type {ptype} during transaction {transaction_id}")
        except BaseException:
            # A failed wire, a timeout or a failing sink leaves the stream mid-packet:
            # whatever the camera sends later would be out of step with the next
            # transaction, so the wire is given up; the caller reconnects.
            self.close()
            raise

    @staticmethod
    def _response(body: bytes, tid: int) -> Response:
        if len(body) < 6 or (len(body) - 6) % 4 or len(body) > 26:
            raise PTPConnectionError(f"PTP/IP OperationResponse: body of {len(body)} bytes is not 6 + 4·N (N ≤ 5)")
        code, rtid = struct.unpack_from("<HI", body)
        if rtid != tid:
            raise PTPConnectionError(f"PTP/IP OperationResponse for transaction {rtid}, expected {tid}")
        n = (len(body) - 6) // 4
        return Response(code, rtid, struct.unpack_from(f"<{n}I", body, 6))

    def read_event(self, timeout: float) -> Event | None:
        self._require_open()
        deadline = time.monotonic() + timeout
        while True:
            try:
                ptype, body = self._evt.read_packet(deadline)
            except PTPTimeoutError:
                return None  # read_packet consumed nothing: the stream stays in step
            except PTPConnectionError:
                self.close()
                raise
            if ptype == PacketType.PING:
                self._evt.send(pack_packet(PacketType.PONG), deadline)
                continue
            if ptype != PacketType.EVENT or len(body) < 6 or (len(body) - 6) % 4 or len(body) > 18:
                self.close()
                raise PTPConnectionError(f"PTP/IP event connection: bad packet (type {ptype}, {len(body) + 8} bytes)")
            code, tid = struct.unpack_from("<HI", body)
            return Event(code, tid, struct.unpack_from(f"<{(len(body) - 6) // 4}I", body, 6))

    def close(self) -> None:
        self.closed = True
        for stream in (self._cmd, self._evt):
            if stream is not None:
                try:
                    stream.sock.close()
                except OSError:
                    pass


def open_ptpip(url: str, timeout: float = 8.0, **options) -> PTPIPTransport:
    host, port, event_port = parse_ptpip_url(url)
    return PTPIPTransport(host, port, event_port, timeout=timeout, **options)


register_scheme("ptpip", open_ptpip)
