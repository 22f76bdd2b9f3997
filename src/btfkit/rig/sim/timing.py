"""How long simulated cameras take: exposure, sensor readout and USB transfers.

A :class:`TimingModel` holds the numbers every simulated camera shares; a
:class:`USBBus` is one host controller whose bulk bandwidth the cameras
plugged into it share.  The bus hands out time slots in request order: a
transfer of N bytes occupies it for N / bandwidth seconds starting when the
previous slot ends, so N cameras downloading at once each see 1/N of the
bandwidth, and cameras on separate buses do not slow each other down (the
field reports of libgphoto2 #202 and gphoto2 #568: parallel captures
slowing from 4 s to 60 s on one shared bus).

Defaults are those of a high-speed (USB 2.0) camera: 480 Mbit/s signalling
gives about 35 MB/s of effective bulk throughput once packet and protocol
overhead are paid (USB 2.0 specification, section 5.8.4: at most 13 bulk
packets of 512 bytes per 125 µs microframe, i.e. 53 MB/s raw, of which hosts
reach 30-40 MB/s in practice), and about 0.1 s of sensor readout and file
writing after the exposure ends.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

from ...errors import ConfigError

__all__ = ["TimingModel", "USBBus", "HIGH_SPEED_BULK_BPS", "PACKET_SIZE", "INTERLEAVE_BYTES"]

HIGH_SPEED_BULK_BPS = 35e6  # bytes per second, effective, one USB 2.0 bus
PACKET_SIZE = 512  # wMaxPacketSize of a high-speed bulk endpoint
INTERLEAVE_BYTES = 4 * PACKET_SIZE  # transfers this short interleave with others' bulk data


@dataclass(frozen=True)
class TimingModel:
    """Delays of a simulated camera.

    ``exposure_scale`` multiplies the exposure time the camera waits before
    readout (1: real time, 0: do not wait for the shutter);
    ``readout_s`` is added after it; ``bus_bandwidth_Bps`` is the bulk
    throughput one bus gives all its cameras together (``inf``: transfers
    take no time).
    """

    exposure_scale: float = 1.0
    readout_s: float = 0.1
    bus_bandwidth_Bps: float = HIGH_SPEED_BULK_BPS

    def __post_init__(self):
        if not (self.exposure_scale >= 0 and math.isfinite(self.exposure_scale)):
            raise ConfigError(f"TimingModel.exposure_scale must be finite and >= 0, not {self.exposure_scale!r}")
        if not (self.readout_s >= 0 and math.isfinite(self.readout_s)):
            raise ConfigError(f"TimingModel.readout_s must be finite and >= 0, not {self.readout_s!r}")
        if not self.bus_bandwidth_Bps > 0:
            raise ConfigError(f"TimingModel.bus_bandwidth_Bps must be > 0, not {self.bus_bandwidth_Bps!r}")

    @classmethod
    def instant(cls) -> "TimingModel":
        """No exposure wait, no readout, transfers of unlimited speed (fast tests)."""
        return cls(exposure_scale=0.0, readout_s=0.0, bus_bandwidth_Bps=math.inf)

    def capture_delay(self, exposure_s: float) -> float:
        """Seconds from InitiateCapture to the object being on the card: exposure + readout."""
        return max(exposure_s, 0.0) * self.exposure_scale + self.readout_s

    def transfer_time(self, nbytes: int) -> float:
        """Seconds ``nbytes`` occupy a bus on their own."""
        return nbytes / self.bus_bandwidth_Bps


class USBBus:
    """One USB bus: a FIFO of time slots at ``bandwidth_Bps`` (thread-safe).

    Short transfers (commands, responses, events: at most
    ``interleave_bytes``) do not queue behind other cameras' bulk data: a
    host controller schedules every device's transactions within each
    125 µs microframe (USB 2.0, 5.11), so they take their own time at once
    and push the queued bulk slots back by as much.

    ``reserve`` only does arithmetic under a short lock; the caller sleeps
    until its slot ends without holding anything, so a camera waiting for
    the bus never blocks a camera on another bus.
    """

    def __init__(self, number: int, bandwidth_Bps: float = HIGH_SPEED_BULK_BPS, *,
                 clock: Callable[[], float] = time.monotonic, interleave_bytes: int = INTERLEAVE_BYTES):
        self.number = number
        self.interleave_bytes = interleave_bytes
        self.bandwidth_Bps = bandwidth_Bps
        self.clock = clock
        self._free_at = -math.inf
        self._lock = threading.Lock()
        self.bytes_moved = 0

    def reserve(self, nbytes: int, deadline: float = math.inf, packet: int = PACKET_SIZE) -> tuple[int, float]:
        """Book the bus for up to ``nbytes``; returns (bytes booked, time the slot ends).

        The slot starts when the bus is next free (or now).  If the whole
        transfer would end after ``deadline``, only the whole packets that
        fit before it are booked, as a host controller that stops a timed-out
        transfer after its last completed packet.
        """
        with self._lock:
            now = self.clock()
            if 0 < nbytes <= self.interleave_bytes and not math.isinf(self.bandwidth_Bps):
                # a short transfer goes out in the next microframes beside the
                # queued bulk data, and delays that data by its own time
                took = nbytes / self.bandwidth_Bps
                if self._free_at > now:
                    self._free_at += took
                self.bytes_moved += nbytes
                return nbytes, now + took
            start = max(now, self._free_at)
            if math.isinf(self.bandwidth_Bps):
                booked, end = nbytes, start
            else:
                end = start + nbytes / self.bandwidth_Bps
                booked = nbytes
                if end > deadline:
                    fit = max(deadline - start, 0.0) * self.bandwidth_Bps
                    # the epsilon keeps 899.9999… bytes of float arithmetic from losing a packet
                    booked = min(nbytes, math.floor(fit / packet + 1e-9) * packet)
                    end = start + booked / self.bandwidth_Bps
                self._free_at = end
            self.bytes_moved += booked
            return booked, end
