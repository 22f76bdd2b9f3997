"""Open a rig: its cameras and light controller, real or simulated, on their wires.

``connect_rig(rig)`` reads the rig file's addresses: a camera with
``transport = "usb"`` is ``usb:SERIAL`` on the host's libusb, ``"ptpip"``
is its ``address``, ``"sim"`` is a simulated camera that the caller's
simulator started (:func:`btfkit.rig.sim.devices.start_simulator`: over
the simulated USB bus or PTP/IP on loopback); a light controller on
``port = "sim"`` is the simulated one on a pty.  Whatever the wire, the session gets the same
:class:`~btfkit.rig.camera_link.PTPCameraLink` and
:class:`~btfkit.rig.lights.link.DomeLights`.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Iterator

from ..config import RigConfig
from ..errors import ConfigError, DeviceError
from .camera_link import PTPCameraLink
from .lights.client import LightController
from .lights.link import DomeLights, channels_of_rig

__all__ = ["RigLinks", "connect_rig", "needs_sim", "camera_address"]


@dataclass
class RigLinks:
    """The open links of a rig; ``sim`` holds the simulated devices, if any."""

    rig: RigConfig
    cameras: dict[str, PTPCameraLink]
    controller: LightController | None
    lights: DomeLights | None
    sim: object | None = None
    injector: object | None = None  # the FaultInjector of a rehearsal, if any
    problems: list[str] = field(default_factory=list)  # devices that did not open (with ``strict=False``)

    def close(self) -> None:
        errors = []
        try:
            if self.controller is not None:
                self.controller.close()  # all off first
        except DeviceError as exc:
            errors.append(exc)
        for link in self.cameras.values():
            try:
                link.close()
            except DeviceError as exc:
                errors.append(exc)
        if self.sim is not None:
            self.sim.stop()
        if errors:
            raise errors[0]


def needs_sim(rig: RigConfig) -> bool:
    return rig.light_controller.port == "sim" or any(c.transport == "sim" for c in rig.cameras)


def camera_address(cfg, sim) -> tuple[str, dict]:
    """(URL, transport options) of a rig file's camera entry."""
    if cfg.transport == "sim":
        return sim.camera_address(cfg.id)
    if cfg.transport == "usb":
        return cfg.address or f"usb:{cfg.serial}", {}
    if not cfg.address:
        raise ConfigError(f"rig: camera {cfg.id!r}: transport 'ptpip' needs an address (ptpip:HOST[:PORT])")
    return cfg.address, {}


def _light_controller(rig: RigConfig, sim):
    """The light-controller client of the rig file: btfkit's protocol or an ENTTEC DMX USB Pro."""
    lc = rig.light_controller
    if lc.port == "sim":
        port, candidates, serial = sim.light_port, sim.light_candidates, sim.light_serial
    else:
        port, candidates, serial = lc.port, lc.candidates, lc.serial_number
    if lc.protocol == "enttec-dmx-pro":
        from .lights.dmx import EnttecDMXPro

        return EnttecDMXPro(port, timeout_s=lc.timeout_s, retries=lc.retries, serial_number=serial,
                            candidates=candidates)
    return LightController(port, baudrate=lc.baudrate, timeout_s=lc.timeout_s, retries=lc.retries,
                           serial_number=serial, candidates=candidates, watchdog_s=lc.watchdog_s)


@contextlib.contextmanager
def connect_rig(rig: RigConfig, *, wire: str | None = None, seed: int | None = None, dome=None,
                cameras: bool = True, lights: bool = True, strict: bool = True,
                link_options: dict | None = None, sim_faults: dict | None = None,
                simulator=None) -> Iterator[RigLinks]:
    """Open every camera and the light controller of ``rig``.

    ``strict=False`` keeps going when a device does not open and lists it in
    ``problems`` (for ``rig list`` / ``rig selftest``); otherwise the first
    failure raises.  A rig that names simulated devices (transport or port
    ``"sim"``) needs ``simulator``, which starts them: a callable
    ``(rig, *, wire, seed, dome, faults) -> (devices, fault injector or
    None)``, :func:`btfkit.rig.sim.devices.start_simulator` — the simulator
    is hardware, handed in by the command line, the demo and tests, never
    reached from here.  ``sim_faults``: arguments of its fault injector (a
    rehearsal of a bad day).  On leaving, the lights go all off and
    everything closes.
    """
    sim = injector = None
    if needs_sim(rig):
        if simulator is None:
            names = [c.id for c in rig.cameras if c.transport == "sim"] or ["light controller"]
            raise ConfigError(f"rig: {names[0]} is simulated (transport/port 'sim'): it needs the simulator "
                              "(run it from the btfkit command line, or pass simulator=start_simulator)")
        sim, injector = simulator(rig, wire=wire, seed=seed, dome=dome, faults=sim_faults)
    elif sim_faults:
        raise ConfigError("fault injection needs simulated devices (transport/port 'sim' in the rig file)")
    links = RigLinks(rig, {}, None, None, sim, injector)
    try:
        if lights:
            try:
                links.controller = _light_controller(rig, sim).open()
                links.lights = DomeLights(links.controller, channels_of_rig(rig), level=rig.light_controller.level)
            except DeviceError as exc:
                if strict:
                    raise
                links.problems.append(f"light controller: {exc}")
        if cameras:
            for cfg in rig.cameras:
                url, options = camera_address(cfg, sim)
                link = PTPCameraLink(cfg.id, cfg.serial, url, transport_options=options, **(link_options or {}))
                try:
                    links.cameras[cfg.id] = link.open()
                except DeviceError as exc:
                    if strict:
                        raise
                    links.problems.append(f"camera {cfg.id}: {exc}")
        yield links
    finally:
        try:
            links.close()
        finally:
            if injector is not None:
                injector.close()
