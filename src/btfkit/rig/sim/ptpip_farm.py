"""Simulated PTP/IP cameras in worker processes, a process per shared link.

:class:`CameraFarm` starts one process for each group of cameras that share
a link (a USB bus or a network uplink): in it each camera is a
:class:`~.ptp_responder.PTPResponder` behind its own
:class:`~.ptpip_server.PTPIPServer` on loopback, and the group's data
phases take turns on one :class:`~.timing.USBBus` of the timing model's
bandwidth.  The host reaches the cameras only through their URLs, with the
same PTP/IP transport as a network camera, so none of the cameras' work
(rendering, timing, serving) runs in the host's process or holds its
interpreter lock.

The processes are started with ``spawn`` (a fresh interpreter: no threads
or locks of the host are inherited) and end when :meth:`CameraFarm.stop`
asks them to, or when the host goes away (their end of the pipe closes).
"""

from __future__ import annotations

import math
import multiprocessing as mp
from dataclasses import dataclass
from typing import Callable, Sequence

from ...errors import DeviceError
from .ptp_responder import PTPResponder
from .ptpip_server import PTPIPServer
from .timing import TimingModel, USBBus

__all__ = ["CameraFarm", "StaticFrames"]

START_TIMEOUT_S = 120.0  # a loaded machine may take a while to start the interpreters


@dataclass(frozen=True)
class StaticFrames:
    """A frame source for every camera: each capture gives ``blob`` (picklable, for the workers)."""

    blob: bytes

    def __call__(self, serial: str) -> Callable[[float, int], bytes]:
        blob = self.blob
        return lambda exposure_s, iso: blob


def _serve_group(conn, group: int, serials: Sequence[str], timing: TimingModel, frames) -> None:
    """Worker: serve ``serials`` over PTP/IP, sharing one link, until told to stop or orphaned."""
    link = USBBus(group, timing.bus_bandwidth_Bps)
    servers = []
    try:
        for serial in serials:
            responder = PTPResponder(frames(serial), serial=serial, timing=timing)
            servers.append(PTPIPServer(responder, name=f"btfkit-sim {serial}", link=link).start())
        conn.send([(s.responder.serial, s.url) for s in servers])
        try:
            conn.recv()  # anything (or EOF, the host is gone): stop
        except EOFError:
            pass
    finally:
        for server in servers:
            server.stop()
        conn.close()


class CameraFarm:
    """Cameras ``serials``, ``per_link`` to a worker process (see module doc)."""

    def __init__(self, serials: Sequence[str], frames: Callable[[str], Callable[[float, int], bytes]], *,
                 timing: TimingModel | None = None, per_link: int = 8):
        if per_link < 1:
            raise DeviceError(f"CameraFarm: per_link must be >= 1, not {per_link}")
        self.serials = list(serials)
        self.frames = frames
        self.timing = TimingModel() if timing is None else timing
        self.per_link = per_link
        self.urls: dict[str, str] = {}  # serial → ptpip:// URL
        self._workers: list[tuple[mp.Process, object]] = []

    @property
    def groups(self) -> list[list[str]]:
        n = math.ceil(len(self.serials) / self.per_link)
        return [self.serials[g * self.per_link:(g + 1) * self.per_link] for g in range(n)]

    def start(self) -> "CameraFarm":
        ctx = mp.get_context("spawn")
        try:
            for g, serials in enumerate(self.groups, start=1):
                host_end, worker_end = ctx.Pipe()
                proc = ctx.Process(target=_serve_group, args=(worker_end, g, serials, self.timing, self.frames),
                                   name=f"btfkit-sim-link{g}", daemon=True)
                proc.start()
                worker_end.close()
                self._workers.append((proc, host_end))
            for (proc, conn), serials in zip(self._workers, self.groups):
                if not conn.poll(START_TIMEOUT_S):
                    raise DeviceError(f"simulated cameras {serials[0]}…: their process did not start "
                                      f"within {START_TIMEOUT_S:g} s")
                try:
                    self.urls.update(conn.recv())
                except EOFError:
                    raise DeviceError(f"simulated cameras {serials[0]}…: their process ended at start "
                                      f"(exit code {proc.exitcode})") from None
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for proc, conn in self._workers:
            try:
                conn.send("stop")
            except (OSError, ValueError):
                pass
        for proc, conn in self._workers:
            proc.join(10.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)
            conn.close()
        self._workers.clear()

    @property
    def pids(self) -> list[int]:
        return [proc.pid for proc, _ in self._workers]

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
