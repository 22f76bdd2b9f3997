"""The PTP transport interface and ``open_transport(url)``.

A transport moves one PTP transaction at a time (ISO 15740, 4.4: command,
optional data phase, response) and delivers events; it knows nothing of
sessions or datasets, so one :class:`~btfkit.rig.ptp.client.PTPCamera` runs
on any wire, as pyserial's ``serial_for_url`` gives one port API over many.

URL forms::

    ptpip://HOST:PORT[?event_port=P]   PTP/IP (TCP); PORT defaults to 15740
    ptpip:HOST[:PORT[:EVENT_PORT]]     the same, in gphoto2's --port spelling
    usb:SERIAL                         USB still-image class, camera picked by serial number
                                       (``btfkit.rig.ptp.usb``; ``usb:`` = the only camera)

New schemes register an opener with :func:`register_scheme`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import BinaryIO, Callable, Sequence, Union
from urllib.parse import parse_qs, urlsplit

from ...errors import ConfigError

__all__ = [
    "Response",
    "Event",
    "DataSink",
    "Transport",
    "as_sink",
    "open_transport",
    "register_scheme",
    "parse_ptpip_url",
    "DEFAULT_TIMEOUT_S",
]

DEFAULT_TIMEOUT_S = 20.0  # libgphoto2's normal PTP timeout
DataSink = Union[Callable[[bytes], object], BinaryIO, None]


@dataclass(frozen=True)
class Response:
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()


@dataclass(frozen=True)
class Event:
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()


def as_sink(sink: DataSink) -> Callable[[bytes], object] | None:
    """A chunk callback for ``sink``: a callable, a writable file object, or None."""
    if sink is None or callable(sink):
        return sink
    if hasattr(sink, "write"):
        return sink.write
    raise TypeError(f"data sink must be a callable or have .write(), not {type(sink).__name__}")


class Transport(ABC):
    """One wire to one camera."""

    @abstractmethod
    def transact(
        self,
        code: int,
        transaction_id: int,
        params: Sequence[int] = (),
        *,
        data_out: bytes | None = None,
        data_in: DataSink = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        data_limit: int | None = None,
    ) -> Response:
        """Run one transaction and return the camera's response.

        ``data_out`` is sent as the data phase (host → camera).  A data phase
        from the camera is passed, chunk by chunk, to ``data_in``; without a
        sink it is read and dropped.  The whole transaction must complete
        within ``timeout`` seconds, else :class:`PTPTimeoutError`; a failed
        wire raises :class:`PTPConnectionError` and the transport is closed.
        A data phase from the camera that announces more than ``data_limit``
        bytes raises :class:`DataPhaseTooLargeError` before any of it is read
        (and closes the transport).
        """

    @abstractmethod
    def read_event(self, timeout: float) -> Event | None:
        """The next event, or None if none arrives within ``timeout`` seconds."""

    @abstractmethod
    def close(self) -> None:
        """Release the wire; safe to call twice."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_OPENERS: dict[str, Callable[..., Transport]] = {}


def register_scheme(scheme: str, opener: Callable[..., Transport]) -> None:
    """Make ``open_transport`` hand URLs of ``scheme`` to ``opener(url, timeout=…)``."""
    _OPENERS[scheme] = opener


def parse_ptpip_url(url: str) -> tuple[str, int, int | None]:
    """(host, command port, event port or None = same as command) from a ptpip URL."""
    if url.startswith("ptpip://"):
        parts = urlsplit(url)
        try:
            port = parts.port or 15740
            query = parse_qs(parts.query)
            event_port = int(query["event_port"][0]) if "event_port" in query else None
        except ValueError as exc:
            raise ConfigError(f"camera address {url!r}: {exc}") from None
        if not parts.hostname:
            raise ConfigError(f"camera address {url!r}: no host")
        return parts.hostname, port, event_port
    fields = url.split(":")[1:]
    if not fields or not fields[0] or len(fields) > 3:
        raise ConfigError(f"camera address {url!r}: expected ptpip:HOST[:PORT[:EVENT_PORT]]")
    try:
        port = int(fields[1]) if len(fields) > 1 else 15740
        event_port = int(fields[2]) if len(fields) > 2 else None
    except ValueError:
        raise ConfigError(f"camera address {url!r}: port is not a number") from None
    return fields[0], port, event_port


def open_transport(url: str, timeout: float = 8.0, **options) -> Transport:
    """Open the transport named by ``url`` (see module doc); ``timeout`` bounds connecting."""
    scheme = url.split(":", 1)[0].lower()
    if scheme == "ptpip" and scheme not in _OPENERS:
        from . import ptpip  # noqa: F401  (registers itself)
    if scheme == "usb" and scheme not in _OPENERS:
        from . import usb  # noqa: F401  (registers itself)
    opener = _OPENERS.get(scheme)
    if opener is None:
        known = ", ".join(sorted(set(_OPENERS) | {"ptpip", "usb"}))
        raise ConfigError(f"camera address {url!r}: unknown transport {scheme!r} (known: {known})")
    return opener(url, timeout=timeout, **options)
