"""What is connected, and does it work: ``btfkit rig list`` and ``btfkit rig selftest``.

:func:`list_rig` opens every device a rig file names (simulated ones
started on their wires) and reads back model, serial number and state:
for a camera its DeviceInfo, storage and exposure settings; for the light
controller its identity and channel levels.  :func:`scan_usb` lists the
PTP cameras on the host's USB buses, whatever the rig file says.

:func:`selftest` checks each device does its job: every light switches on
alone and off again as the controller's own state query confirms; every
camera takes a frame with all lights off and one with a light on, each
frame decodes as a Bayer raw of the size the rig file states, and the lit
frame is brighter than the dark one by more than the dark frame's noise.
Without a light controller that last comparison cannot run: the camera's
check reads SKIP with the reason, and the selftest does not pass.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import RigConfig
from ..errors import BtfkitError, DeviceError
from .connect import connect_rig

__all__ = ["DeviceRow", "list_rig", "scan_usb", "SelftestResult", "selftest", "format_rows"]


@dataclass
class DeviceRow:
    kind: str  # "camera" | "lights"
    id: str
    model: str
    serial: str
    address: str
    state: str
    ok: bool = True


def format_rows(rows: list[DeviceRow]) -> str:
    head = ("kind", "id", "model", "serial", "address", "state")
    table = [head] + [(r.kind, r.id, r.model, r.serial, r.address, r.state) for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in table)


def _camera_row(cid: str, link) -> DeviceRow:
    cam = link.camera
    info = link.info
    free = []
    for sid in cam.get_storage_ids():
        st = cam.get_storage_info(sid)
        free.append(f"{st.free_space_bytes / 1e9:.2f} GB free")
    state = f"session open; exposure {link.exposure_s_now * 1e3:.1f} ms, ISO {cam.get_iso()}, f/{cam.get_fnumber():g}; " + ", ".join(free)
    return DeviceRow("camera", cid, f"{info.manufacturer} {info.model}", info.serial_number, link.url, state)


def list_rig(rig: RigConfig, *, wire: str | None = None, simulator=None) -> list[DeviceRow]:
    """One row per device of ``rig``; devices that do not answer get ``ok=False`` and the reason.
    ``simulator``: starts simulated devices (:func:`btfkit.rig.connect.connect_rig`)."""
    rows: list[DeviceRow] = []
    with connect_rig(rig, wire=wire, strict=False, simulator=simulator) as links:
        ctl = links.controller
        if ctl is not None:
            ident = ctl.identity
            on = ctl.state()
            state = "all off" if not any(on.values()) else "on: " + ", ".join(f"ch{c}={v}" for c, v in sorted(on.items()) if v)
            rows.append(DeviceRow("lights", "controller", f"{ident.model} fw {ident.firmware}", ident.serial,
                                  ctl.port, f"{ident.channels} channels, watchdog {ident.watchdog_s:g} s; {state}"))
        for cfg in rig.cameras:
            link = links.cameras.get(cfg.id)
            if link is not None:
                rows.append(_camera_row(cfg.id, link))
        for problem in links.problems:
            kind = "lights" if problem.startswith("light") else "camera"
            rows.append(DeviceRow(kind, problem.split(":")[0].split()[-1], "?", "?", "?", problem, ok=False))
    return rows


def scan_usb(backend=None) -> list[DeviceRow]:
    """PTP cameras (interface class 6/1/1) on the host's USB buses."""
    from .ptp.usb import list_usb_cameras

    return [DeviceRow("camera", "-", f"{c.manufacturer} {c.product}", c.serial, f"usb:{c.serial}",
                      f"bus {c.bus} address {c.address}") for c in list_usb_cameras(backend=backend)]


@dataclass
class SelftestResult:
    """The checks' outcomes.  A check that could not run (``skipped``) is not passed: it reads SKIP
    with its reason, and the selftest as a whole does not pass."""

    lines: list[tuple[str, bool, str]] = field(default_factory=list)  # (device, passed, detail)
    skipped: list[int] = field(default_factory=list)  # indices into ``lines`` of the checks that could not run

    @property
    def passed(self) -> bool:
        return bool(self.lines) and all(ok for _, ok, _ in self.lines)

    def add(self, device: str, ok: bool, detail: str) -> None:
        self.lines.append((device, ok, detail))

    def skip(self, device: str, reason: str) -> None:
        """A check that could not run, with why."""
        self.skipped.append(len(self.lines))
        self.lines.append((device, False, reason))

    def status(self, i: int) -> str:
        """PASS, FAIL or SKIP for check ``i``."""
        return "SKIP" if i in self.skipped else ("PASS" if self.lines[i][1] else "FAIL")

    def format(self) -> str:
        out = [f"{self.status(i)}  {device:<22} {detail}" for i, (device, _ok, detail) in enumerate(self.lines)]
        n_skip = len(self.skipped)
        n_fail = sum(not ok for _, ok, _ in self.lines) - n_skip
        if self.passed:
            out.append("selftest passed")
        elif n_fail:
            out.append(f"selftest FAILED: {n_fail} of {len(self.lines)} checks"
                       + (f" ({n_skip} more could not run)" if n_skip else ""))
        else:
            out.append(f"selftest not passed: {n_skip} of {len(self.lines)} checks could not run")
        return "\n".join(out)


def _frame_stats(data: bytes, folder: Path, name: str):
    """(width, height, mean raw level above black) of a frame, which is kept in ``folder``."""
    import io

    import rawpy

    from .frame_check import CorruptFrameError

    (folder / f"{name}.dng").write_bytes(data)
    try:
        with rawpy.imread(io.BytesIO(data)) as r:
            raw = r.raw_image_visible.astype(np.float64)
            black = float(np.mean(r.black_level_per_channel))
            if r.raw_type != rawpy.RawType.Flat or r.num_colors < 3:
                raise DeviceError(f"{name}: not a Bayer (CFA) raw")
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise CorruptFrameError(f"{name}: LibRaw cannot read the frame ({exc.__class__.__name__})") from None
    return raw.shape[1], raw.shape[0], raw - black


def selftest(rig: RigConfig, *, wire: str | None = None, exposure_s: float = 1 / 60, iso: int = 100,
             out: str | Path | None = None, progress=None, simulator=None) -> SelftestResult:
    """Toggle every light and take a dark and a lit frame on every camera (see module doc);
    ``simulator`` as :func:`list_rig`'s."""
    result = SelftestResult()
    with tempfile.TemporaryDirectory(prefix="btfkit-selftest-") as tmp:
        folder = Path(out) if out is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        with connect_rig(rig, wire=wire, strict=False, simulator=simulator) as links:
            for problem in links.problems:
                result.add(problem.split(":")[0], False, problem.split(":", 1)[1].strip())
            lights = links.lights
            if lights is not None:
                for i, light in enumerate(rig.lights):
                    try:
                        t0 = time.perf_counter()
                        lights.set_light(light.id)  # set_only: verified with STATE?
                        lights.set_light(None)
                        result.add(f"light {light.id}", True, f"channel {light.channel} on alone and off, confirmed by the controller "
                                   f"({(time.perf_counter() - t0) * 1e3:.0f} ms)")
                    except BtfkitError as exc:
                        result.add(f"light {light.id}", False, str(exc))
                    if progress:
                        progress(i + 1, len(rig.lights) + len(links.cameras))
            test_light = rig.lights[0].id
            for j, (cid, link) in enumerate(links.cameras.items()):
                cfg = rig.camera(cid)
                try:
                    if lights is not None:
                        lights.set_light(None)
                    t0 = time.perf_counter()
                    dark = link.capture(exposure_s, iso)
                    t_dark = time.perf_counter() - t0
                    if lights is not None:
                        lights.set_light(test_light)
                    lit = link.capture(exposure_s, iso)
                    if lights is not None:
                        lights.set_light(None)
                    w, h, dark_rgb = _frame_stats(dark.data, folder, f"{cid}_dark")
                    _, _, lit_rgb = _frame_stats(lit.data, folder, f"{cid}_lit_{test_light}")
                    want = (cfg.intrinsics.width, cfg.intrinsics.height)
                    if (w, h) != want:
                        raise DeviceError(f"frame is {w}×{h}, the rig file says {want[0]}×{want[1]}")
                    # the mean of n pixels has standard error σ/√n; 6 of those is no accident
                    gain = float(lit_rgb.mean() - dark_rgb.mean())
                    noise = float(dark_rgb.std()) / np.sqrt(dark_rgb.size)
                    frames = f"{w}×{h} raw, {len(lit.data) / 1e6:.2f} MB, {t_dark:.2f} s per frame"
                    if lights is None:  # both frames were dark: nothing says the camera sees light
                        result.skip(f"camera {cid}", f"{frames}; lit − dark not measured: no light controller "
                                    "to switch a light on")
                    elif not gain > 6 * max(noise, 1e-6):
                        raise DeviceError(f"frame under light {test_light} is no brighter than with all lights off "
                                          f"(+{gain:.2f} DN, noise of the mean {noise:.3f} DN)")
                    else:
                        result.add(f"camera {cid}", True, f"{frames}; lit − dark = {gain:.1f} DN")
                except BtfkitError as exc:
                    result.add(f"camera {cid}", False, str(exc))
                if progress:
                    progress(len(rig.lights) + j + 1, len(rig.lights) + len(links.cameras))
    return result
