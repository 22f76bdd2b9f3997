"""The simulated dome's devices on their wires.

:class:`SimDevices` starts, for a rig config, one simulated PTP camera per
camera entry (a :class:`~.ptp_responder.PTPResponder` rendering the
dome's frames) served either over the simulated USB bus (a pyusb backend)
or over PTP/IP on loopback, and a simulated light controller on a pty (the protocol of
docs/light-protocol.md, or an ENTTEC DMX USB Pro widget).
The dome renders under whatever the light controller's channels say is on,
so a capture through these devices exercises exactly the code that drives
a real dome: PTP framing, the light protocol, serial ports, timeouts.
"""

from __future__ import annotations

import tempfile
import time
from functools import partial
from pathlib import Path

from ...config import RigConfig
from ...errors import ConfigError
from ..lights import protocol as LP
from .dome import SimDome
from .light_controller import SimLightController
from .ptp_responder import PTPResponder

__all__ = ["SimDevices", "start_simulator", "WIRES", "LIGHT_CONTROLLER_SERIAL", "DMX_WIDGET_SERIAL"]

WIRES = ("usb", "ptpip")
LIGHT_CONTROLLER_SERIAL = "SIM-LC-0001"
DMX_WIDGET_SERIAL = "00012345"


class SimDevices:
    """Simulated cameras and light controller for ``rig``, started with :meth:`start`.

    ``wire``: ``usb`` (the simulated pyusb backend, in this process) or
    ``ptpip`` (TCP servers on 127.0.0.1, reachable by other programs, e.g.
    gphoto2).  ``timing``: a :class:`~.timing.TimingModel` (exposure,
    readout and shared-bus transfer times; default: the rig's ``sim.timing``).
    """

    def __init__(self, rig: RigConfig, *, wire: str | None = None, seed: int | None = None,
                 dome: SimDome | None = None, timing=None, link_dir=None):
        sim = rig.sim
        self.wire = wire or (sim.camera_wire if sim is not None else "usb")
        if self.wire not in WIRES:
            raise ConfigError(f"simulated camera wire {self.wire!r}: one of {', '.join(WIRES)}")
        self.rig = rig
        self.dome = dome or SimDome(rig, seed=seed)
        self.timing = timing
        self._link_dir_arg = link_dir
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.responders: dict[str, PTPResponder] = {}
        self.servers: dict = {}
        self.backend = None
        self.controller: SimLightController | None = None
        self._light_of_channel = {light.id: light.channel for light in rig.lights}

    # -- life cycle -------------------------------------------------------
    def start(self) -> "SimDevices":
        try:
            self._start_lights()
            self._start_cameras()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for server in self.servers.values():
            server.stop()
        self.servers.clear()
        if self.backend is not None and hasattr(self.backend, "close"):
            self.backend.close()
        deadline = time.monotonic() + 1.0  # one second for all cameras' exposures in progress, not one each
        for responder in self.responders.values():
            responder.wait_idle(max(0.0, deadline - time.monotonic()))
        if self.controller is not None:
            self.controller.stop()
            self.controller = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _start_lights(self) -> None:
        link_dir = self._link_dir_arg
        if link_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="btfkit-sim-tty-")
            link_dir = self._tmp.name
        self.link_dir = Path(link_dir)
        if self.rig.light_controller.protocol == "enttec-dmx-pro":
            from .dmx_widget import SimDMXWidget

            self.light_serial = DMX_WIDGET_SERIAL
            self.controller = SimDMXWidget(DMX_WIDGET_SERIAL, link_dir=self.link_dir).start()
            self.light_glob = str(self.link_dir / "ttyDMX*")
        else:
            self.light_serial = LIGHT_CONTROLLER_SERIAL
            self.controller = SimLightController(LIGHT_CONTROLLER_SERIAL, link_dir=self.link_dir, seed=self.dome.seed).start()
            self.light_glob = str(self.link_dir / "ttyLC*")
        by_channel = {ch: lid for lid, ch in self._light_of_channel.items()}
        controller = self.controller

        def light_state() -> dict[str, float]:
            return {by_channel[ch]: level / LP.LEVEL_MAX for ch, level in controller.levels.items() if ch in by_channel}

        self.dome.light_state = light_state

    def _start_cameras(self) -> None:
        timing = self.timing if self.timing is not None else timing_from_rig(self.rig)
        self.timing = timing
        for index, cam in enumerate(self.rig.cameras):
            self.responders[cam.id] = PTPResponder(
                partial(self.dome.capture_dng, cam.id), serial=cam.serial, seed=self.dome.seed * 1009 + index,
                timing=timing)
        if self.wire == "ptpip":
            from .ptpip_server import PTPIPServer

            for cid, responder in self.responders.items():
                self.servers[cid] = PTPIPServer(responder, name=f"btfkit-sim-{cid}").start()
        else:
            from .usb_backend import SimUSBBackend

            per_bus = self.rig.sim.timing.cameras_per_bus if self.rig.sim is not None else 4
            self.backend = SimUSBBackend(list(self.responders.values()), timing=timing, cameras_per_bus=per_bus)

    # -- addresses ----------------------------------------------------------
    def camera_address(self, camera_id: str) -> tuple[str, dict]:
        """(URL, transport options) to reach camera ``camera_id``."""
        if camera_id not in self.responders:
            raise ConfigError(f"simulated dome has no camera {camera_id!r}")
        if self.wire == "ptpip":
            return self.servers[camera_id].url, {}
        serial = self.responders[camera_id].serial
        return f"usb:{serial}", {"backend": self.backend}

    @property
    def light_port(self) -> str:
        return self.controller.port

    @property
    def light_candidates(self) -> str:
        """A glob that finds the controller again after it re-enumerates (like /dev/ttyUSB*)."""
        return self.light_glob


def start_simulator(rig: RigConfig, *, wire: str | None = None, seed: int | None = None, dome=None,
                    faults: dict | None = None):
    """The simulated devices of ``rig`` started on their wires, and a
    :class:`~.faults.FaultInjector` with ``faults`` (its keyword arguments)
    or None: the ``simulator`` that :func:`btfkit.rig.connect.connect_rig`
    takes."""
    sim = SimDevices(rig, wire=wire, seed=seed, dome=dome).start()
    if not faults:
        return sim, None
    from .faults import FaultInjector

    try:
        return sim, FaultInjector(sim, **faults)
    except BaseException:
        sim.stop()
        raise


def timing_from_rig(rig: RigConfig):
    """The timing model the rig's ``[sim.timing]`` describes."""
    from .timing import TimingModel

    t = rig.sim.timing if rig.sim is not None else None
    if t is None:
        return TimingModel()
    return TimingModel(readout_s=t.readout_s, bus_bandwidth_Bps=t.usb_bus_MBps * 1e6)
