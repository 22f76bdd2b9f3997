"""The capture-session runner.

For each light: switch it on, then on every camera at once (one thread
per camera, at most ``max_parallel``) take the exposures the plan asks for (``auto``: a preview at the base exposure, then shorter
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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Protocol

from ..config import RigConfig, SessionPlan
from ..store.dataset import Dataset, create_dataset
from .camera_link import Shot
from .exposure import next_brackets
from .frame_check import check_raw_frame

__all__ = ["CameraLink", "LightLink", "SessionReport", "run_session"]


class CameraLink(Protocol):
    id: str
    serial: str

    def capture(self, exposure_s: float, iso: int) -> Shot:  # pragma: no cover - protocol
        """Take one frame at (about) these settings; the Shot says what the camera used."""


class LightLink(Protocol):
    def set_light(self, light_id: str | None) -> None:  # pragma: no cover - protocol
        """Switch exactly this light on (None: all off)."""


@dataclass
class SessionReport:
    dataset: Dataset
    frames: int = 0
    brackets_per_light: dict = field(default_factory=dict)
    seconds: float = 0.0
    link_stats: dict = field(default_factory=dict)  # camera id → LinkStats, where the links keep them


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
    max_parallel: int = 32,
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
    def shoot(cid: str, lid: str) -> int:
        """The exposures camera ``cid`` needs under light ``lid``; returns how many."""
        cam = cameras[cid]
        taken: list[float] = []
        for t in times:
            shot = cam.capture(t, exp.iso)
            if taken and shot.exposure_s >= taken[-1]:
                break  # the camera cannot go shorter: this frame adds nothing
            ds.add_frame(shot.data, camera=cid, serial=cam.serial, light=lid, exposure_s=shot.exposure_s,
                         iso=shot.iso, bracket=len(taken))
            taken.append(shot.exposure_s)
            # auto: stop once a frame has no saturated pixel
            saturated = shot.check.saturated_fraction if shot.check is not None else None
            if saturated is None and exp.mode == "auto":
                saturated = check_raw_frame(shot.data, source=f"camera {cid}").saturated_fraction
            if exp.mode == "auto" and saturated == 0.0:
                break
        return len(taken)

    status = "interrupted"
    # Cameras shoot in parallel under each light, as a dome's do: one thread
    # per camera, each with its own wire.
    pool = ThreadPoolExecutor(max_workers=max(1, min(len(cam_ids), max_parallel)), thread_name_prefix="camera")
    try:
        for li, lid in enumerate(light_ids):
            lights.set_light(lid)
            ds.journal("light_on", light=lid)
            futures = {cid: pool.submit(shoot, cid, lid) for cid in cam_ids}
            errors = []
            for cid, fut in futures.items():
                try:
                    n = fut.result()
                except BaseException as exc:  # every camera finishes before the light goes off
                    errors.append(exc)
                    continue
                report.brackets_per_light.setdefault(lid, {})[cid] = n
                report.frames += n
            if errors:
                raise errors[0]
            lights.set_light(None)
            ds.journal("light_off", light=lid)
            ds.commit()
            if progress:
                progress(li + 1, len(light_ids), lid)
        status = "complete"
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        try:
            lights.set_light(None)
        finally:
            ds.commit(status=status)
            ds.journal("session_end", status=status)
    report.seconds = time.perf_counter() - t0
    return report
