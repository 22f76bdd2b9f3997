"""The capture-session runner.

For each light: switch it on, then for each camera take the exposures the
plan asks for (``auto``: a preview at the base exposure, then shorter
brackets while the frame has saturated pixels), write every frame
atomically into the dataset, journal it, switch the light off.  The
manifest is rewritten after each light, so an interrupted session leaves a
consistent dataset.  The lights go all-off however the run ends.

Cameras and lights are reached through small interfaces (``CameraLink``,
``LightLink``) so the same runner drives the simulated dome and real
hardware.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

from ..config import RigConfig, SessionPlan
from ..store.dataset import Dataset, create_dataset
from .exposure import next_brackets, saturated_fraction

__all__ = ["CameraLink", "LightLink", "SessionReport", "run_session"]


class CameraLink(Protocol):
    id: str
    serial: str

    def capture(self, exposure_s: float, iso: int) -> bytes:  # pragma: no cover - protocol
        """Take one frame and return the raw file's bytes."""


class LightLink(Protocol):
    def set_light(self, light_id: str | None) -> None:  # pragma: no cover - protocol
        """Switch exactly this light on (None: all off)."""


@dataclass
class SessionReport:
    dataset: Dataset
    frames: int = 0
    brackets_per_light: dict = field(default_factory=dict)
    seconds: float = 0.0


def _select(ids, wanted, what):
    if wanted == "all":
        return list(ids)
    unknown = [w for w in wanted if w not in ids]
    if unknown:
        from ..errors import ConfigError

        raise ConfigError(f"session plan: {what}: unknown id(s) {', '.join(unknown)}")
    return list(wanted)


def run_session(
    rig: RigConfig,
    plan: SessionPlan,
    out_path,
    cameras: dict[str, CameraLink],
    lights: LightLink,
    *,
    session_id: str | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> SessionReport:
    """Run ``plan`` on the given links; write the dataset at ``out_path``."""
    t0 = time.perf_counter()
    cam_ids = _select([c.id for c in rig.cameras], plan.cameras, "cameras")
    light_ids = _select([l.id for l in rig.lights], plan.lights, "lights")
    session_id = session_id or f"{plan.sample_id}-{time.strftime('%Y%m%dT%H%M%S')}"
    ds = create_dataset(
        out_path,
        session_id=session_id,
        sample_id=plan.sample_id,
        rig=rig.model_dump(mode="json"),
        plan=plan.model_dump(mode="json"),
        notes=plan.notes,
    )
    report = SessionReport(ds)
    exp = plan.exposure
    if exp.mode == "fixed":
        times = list(exp.brackets_s)
    else:
        times = next_brackets(exp.brackets_s[0], exp.step_stops, exp.max_brackets)
    status = "interrupted"
    try:
        for li, lid in enumerate(light_ids):
            lights.set_light(lid)
            ds.journal("light_on", light=lid)
            for cid in cam_ids:
                cam = cameras[cid]
                for b, t in enumerate(times):
                    data = cam.capture(t, exp.iso)
                    ds.add_frame(data, camera=cid, serial=cam.serial, light=lid, exposure_s=t, iso=exp.iso, bracket=b)
                    report.frames += 1
                    # auto: stop once a frame has no saturated pixel
                    if exp.mode == "auto" and saturated_fraction(data, source=f"camera {cid}") == 0.0:
                        break
                report.brackets_per_light.setdefault(lid, {})[cid] = b + 1
            lights.set_light(None)
            ds.journal("light_off", light=lid)
            ds.commit()
            if progress:
                progress(li + 1, len(light_ids), lid)
        status = "complete"
    finally:
        try:
            lights.set_light(None)
        finally:
            ds.commit(status=status)
            ds.journal("session_end", status=status)
    report.seconds = time.perf_counter() - t0
    return report
