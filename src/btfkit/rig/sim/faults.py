"""Random fault injection over the simulated dome's devices (seeded).

:class:`FaultInjector` hooks every simulated camera's operation handler and
the light controller: before an operation it may, with probability
``rate``, arm one of the faults real domes show —

* ``busy``: a burst of 1-3 DeviceBusy answers;
* ``drop``: the camera falls off the wire (USB: re-enumerates at a new
  address; PTP/IP: both connections close);
* ``miss``: this InitiateCapture is accepted but no object follows;
* ``corrupt``: this GetObject serves the object with bytes flipped;
* ``truncate``: this GetObject stops halfway;
* a light-controller glitch before a light switches: a lost, garbled,
  partial or late reply, a request garbled on its way in, or an ``OK``
  for a command not carried out.

Every fault is one the rig clients must ride out (retry, re-trigger,
reconnect by serial number, download again); ``counts`` says how many of
each were injected, and ``log`` (a file, line-buffered) records them as
they happen, so a run killed with SIGKILL still leaves its count.
"""

from __future__ import annotations

import random
import threading
from collections import Counter

from ..ptp.codes import OperationCode as Op

__all__ = ["FaultInjector", "CAMERA_FAULTS", "LIGHT_FAULTS"]

CAMERA_FAULTS = ("busy", "drop", "miss", "corrupt", "truncate")
LIGHT_FAULTS = ("no_reply", "garbled", "bad_checksum", "partial", "late", "corrupt_request", "ack_only")


class FaultInjector:
    """Arm random faults on ``devices`` (a started :class:`~.devices.SimDevices`)."""

    def __init__(self, devices, rate: float = 0.05, seed: int = 0, light_rate: float | None = None, log_path=None,
                 camera_faults=CAMERA_FAULTS, light_faults=LIGHT_FAULTS, late_s: float = 0.3):
        self.devices = devices
        self.rate = rate
        self.light_rate = rate if light_rate is None else light_rate
        self.rng = random.Random(seed)
        self.camera_faults = tuple(camera_faults)
        self.light_faults = tuple(light_faults)
        self.late_s = late_s
        self.counts: Counter = Counter()
        self._lock = threading.Lock()
        self._log = open(log_path, "a", buffering=1, encoding="utf-8") if log_path else None
        for responder in devices.responders.values():
            responder.handle = self._hook(responder, responder.handle)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def _note(self, what: str, where: str) -> None:
        self.counts[what] += 1
        if self._log is not None:
            self._log.write(f"{what} {where}\n")

    def _pick(self, code: int) -> str | None:
        with self._lock:
            if self.rng.random() >= self.rate:
                return None
            fault = self.rng.choice(self.camera_faults)
            # faults that only mean something on their own operation
            if fault == "miss" and code != Op.INITIATE_CAPTURE or fault in ("corrupt", "truncate") and code != Op.GET_OBJECT:
                return None
            return fault

    def _light_glitch(self) -> None:
        controller = self.devices.controller
        with self._lock:
            if not hasattr(controller, "inject") or self.rng.random() >= self.light_rate:
                return
            fault = self.rng.choice(self.light_faults)
        controller.inject(fault, delay_s=self.late_s)
        self._note(f"light:{fault}", "controller")

    def _hook(self, responder, handle):
        def hooked(code, tid, params, data_out=None):
            fault = self._pick(code)
            f = responder.faults
            if fault == "busy":
                f.busy_next = self.rng.randint(1, 3)
            elif fault == "drop":
                f.drop_next = True
            elif fault == "corrupt":
                f.corrupt_next_object = True
            elif fault == "truncate":
                f.truncate_next_object = True
            if fault is not None:
                self._note(fault, responder.serial)
            if code == Op.INITIATE_CAPTURE:
                self._light_glitch()  # the next light switch meets a glitch
            if fault == "miss":
                f.capture_without_object = True
                try:
                    return handle(code, tid, params, data_out)
                finally:
                    f.capture_without_object = False
            return handle(code, tid, params, data_out)

        return hooked
