"""The capture-session runner: plan → dataset, losing nothing.

For each light of the plan: check there is room on disk for it, switch it
on (the controller confirms), then on every camera at once (one thread per
camera) take the exposures the plan asks for — ``auto``: a preview at the
base exposure, then shorter brackets while more than the plan's
``max_saturated_fraction`` of the camera's sample region is saturated,
down to the camera's shortest exposure (see :mod:`.exposure`) —
write every frame atomically into the dataset and journal it, journal the
(camera, light) pair as done (with what stayed saturated), switch the light
off, rewrite the manifest.

Calibration: at the start the rig's current calibration (``calibration``
in the rig file) is copied into the dataset as ``calibration.json`` and
recorded in the manifest (source path, its date, sha256); see
:func:`install_calibration`.

Faults (see docs/sessions.md): the camera links retry, re-trigger and
reconnect by serial number on their own; a (camera, light) pair that still
fails is listed and tried again after the other pairs (``pair_retries``
passes); what fails then is skipped, listed in the report, and the session
ends ``incomplete``.  A light that does not switch fails its pairs; several
in a row stop the session.  A disk that is about to fill stops the session
before the next light, with the room needed; a write that hits a full disk
leaves no partial file.  Ctrl-C and SIGTERM stop after the frames in
flight, with the lights off and the journal consistent.

Resume (``resume=True``): the dataset recovers from the journal (see
:meth:`Dataset.recover`), the pairs already done are kept, the unfinished
ones are taken again from their first bracket, so no frame is missing and
none is duplicated.

Cameras and lights are reached through small interfaces (``CameraLink``,
``LightLink``) so the same runner drives the simulated dome and real
hardware.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Callable, Protocol

from ..config import RigConfig, SessionPlan
from ..config.models import SIM_TRUTH_CALIBRATION
from ..errors import ConfigError, DataError, DeviceError
from ..store.atomic import atomic_write_bytes
from ..store.calibration import SESSION_CALIBRATION, read_calibration
from ..store.dataset import Dataset, create_dataset, open_dataset, sha256_file
from .camera_link import Shot
from .frame_check import CorruptFrameError
from .exposure import (SHORTEST_EXPOSURE_S, STOP_CAP, STOP_FIXED, STOP_SHORTEST, STOP_TARGET, PairExposure,
                       estimated_brackets, region_saturated_fraction, sample_region)

__all__ = ["CameraLink", "LightLink", "SessionReport", "Failure", "FailureKind", "DiskFullError", "run_session", "plan_of_dataset",
           "install_calibration", "SIM_TRUTH_DIR"]

SIM_TRUTH_DIR = "sim-truth"  # SESSION/sim-truth/calibration.json: the simulator's exact calibration, for scoring


class CameraLink(Protocol):
    id: str
    serial: str

    def capture(self, exposure_s: float, iso: int) -> Shot:  # pragma: no cover - protocol
        """Take one frame at (about) these settings; the Shot says what the camera used."""


class LightLink(Protocol):
    def set_light(self, light_id: str | None) -> None:  # pragma: no cover - protocol
        """Switch exactly this light on (None: all off)."""


COMMIT_INTERVAL_S = 10.0  # the manifest is rewritten at most this often during a session (the journal always)


class DiskFullError(DataError):
    """The dataset's disk has no room for the next frames."""


class FailureKind(str, Enum):
    """Why a (camera, light) pair failed."""

    CAPTURE = "capture"  # the camera (or its link) failed the pair
    LIGHT_SWITCH = "light_switch"  # the light did not switch on, so no camera could take the pair


@dataclass(frozen=True)
class Failure:
    camera: str
    light: str
    reason: str
    kind: FailureKind = FailureKind.CAPTURE


@dataclass
class SessionReport:
    dataset: Dataset
    status: str = "running"  # complete | incomplete | interrupted | stopped
    stop_reason: str = ""
    frames: int = 0  # frames taken by this run
    brackets_per_light: dict = field(default_factory=dict)  # light → camera → brackets
    seconds: float = 0.0
    light_seconds: dict = field(default_factory=dict)  # light → wall time of its pass(es)
    failures: list[Failure] = field(default_factory=list)  # pairs that still failed at the end
    retried: list[Failure] = field(default_factory=list)  # pairs that failed once and were tried again
    recovered: list[str] = field(default_factory=list)  # what resume repaired
    resumed: bool = False
    pairs_total: int = 0
    pairs_done: int = 0
    link_stats: dict = field(default_factory=dict)  # camera id → LinkStats, where the links keep them
    exposure: dict = field(default_factory=dict)  # (camera, light) → PairExposure, for the pairs this run took
    max_saturated_fraction: float = 0.0  # the plan's target
    # CPU time of the capturing threads (time.thread_time) spent by the runner itself, by phase:
    # "write" (frame file written, fsynced, renamed, journaled), "saturation" (measured on the
    # sample region), "pair" (the pair journaled as done); the links keep their own (LinkStats.cpu_s)
    cpu_s: dict = field(default_factory=dict)
    _cpu_lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add_cpu(self, phase: str, seconds: float) -> None:
        with self._cpu_lock:
            self.cpu_s[phase] = self.cpu_s.get(phase, 0.0) + seconds

    @property
    def saturated(self) -> dict:
        """(camera, light) → PairExposure of the pairs left above the plan's saturated fraction."""
        return {k: v for k, v in self.exposure.items() if v.saturated_fraction > self.max_saturated_fraction}

    @property
    def complete(self) -> bool:
        return self.status == "complete"


def _select(ids, wanted, what):
    if wanted == "all":
        return list(ids)
    unknown = [w for w in wanted if w not in ids]
    if unknown:
        raise ConfigError(f"session plan: {what}: unknown id(s) {', '.join(unknown)}")
    return list(wanted)


def plan_of_dataset(ds: Dataset) -> tuple[RigConfig, SessionPlan]:
    """The rig and plan a dataset was started with (for resume)."""
    try:
        return RigConfig.model_validate(ds.rig), SessionPlan.model_validate(ds.manifest.get("plan") or {})
    except Exception as exc:  # pydantic's ValidationError, with its first line
        raise DataError(f"{ds.path / 'manifest.json'}: rig or plan not usable: {str(exc).splitlines()[0]}") from None


def _resolve_calibration(rig: RigConfig) -> Path | None:
    """The rig's current calibration file, checked (None: none named, or the simulator's)."""
    if rig.calibration == SIM_TRUTH_CALIBRATION and any(c.transport != "sim" for c in rig.cameras):
        raise ConfigError(f"rig file: calibration = {SIM_TRUTH_CALIBRATION!r} is the simulator's exact calibration, "
                          "and this rig has real cameras: name a calibration file (`btfkit calibrate dome`)")
    if rig.calibration is None or rig.calibration == SIM_TRUTH_CALIBRATION:
        return None
    path = Path(rig.calibration)
    if not path.is_file():
        raise ConfigError(f"rig file: calibration: {path}: no such file (run `btfkit calibrate dome`, "
                          "or name an existing calibration)")
    read_calibration(path)  # a broken one stops the session before the first frame, not the processing after it
    return path


def install_calibration(ds: Dataset, rig: RigConfig, write_sim_truth: Callable[[Path], None] | None = None) -> dict:
    """Copy the rig's current calibration into ``ds`` as ``calibration.json``;
    record where it came from in the manifest (``calibration``) and return that record.

    ``write_sim_truth(path)``: on a simulated dome, writes the simulator's
    exact calibration; it goes to ``sim-truth/calibration.json`` (for
    scoring).  It also becomes the session's calibration when the rig names
    ``"sim-truth"``, or names none on a simulated dome — the record says so.
    A real rig that names none gets no calibration.json: processing then
    needs ``--calibration``.
    """
    truth = None
    if write_sim_truth is not None:
        truth = ds.path / SIM_TRUTH_DIR / SESSION_CALIBRATION
        truth.parent.mkdir(exist_ok=True)
        write_sim_truth(truth)
    source = _resolve_calibration(rig)
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    if source is not None:
        origin = "the rig's calibration"
    elif truth is not None:
        source = truth
        origin = ("simulator ground truth: the rig names 'sim-truth'" if rig.calibration == SIM_TRUTH_CALIBRATION
                  else "simulator ground truth: the rig names no calibration")
    else:
        why = ("the rig names 'sim-truth' and no simulator gave its truth" if rig.calibration == SIM_TRUTH_CALIBRATION
               else "the rig names no calibration")
        record = {"file": None, "origin": f"none: {why} (process needs --calibration)", "installed": now}
        ds.commit(calibration=record)
        return record
    data = source.read_bytes()
    atomic_write_bytes(ds.path / SESSION_CALIBRATION, data)
    try:
        created = json.loads(data).get("created")
    except (ValueError, AttributeError):
        created = None
    record = {
        "file": SESSION_CALIBRATION,
        "origin": origin,
        "source_path": str(source.resolve()),
        "source_created": created,
        "source_modified": _dt.datetime.fromtimestamp(source.stat().st_mtime, _dt.timezone.utc).isoformat(timespec="seconds"),
        "sha256": sha256_file(ds.path / SESSION_CALIBRATION),
        "installed": now,
        **({"sim_truth": f"{SIM_TRUTH_DIR}/{SESSION_CALIBRATION}"} if truth is not None else {}),
    }
    ds.commit(calibration=record)
    ds.journal("calibration", **record)
    return record


def _frame_bytes_estimate(rig: RigConfig, ds: Dataset) -> int:
    if ds.max_frame_size:
        return ds.max_frame_size
    # a 16-bit raw of the largest sensor plus headers
    return max(c.intrinsics.width * c.intrinsics.height * 2 for c in rig.cameras) + (64 << 10)


class _Stop(Exception):
    """The fault policy ended the session (status and reason are in the report)."""


def _open_session(rig: RigConfig, plan: SessionPlan, out_path, resume: bool, session_id: str | None,
                  write_sim_truth) -> tuple[Dataset, list[str]]:
    """The dataset to run into (recovered on resume, created otherwise) and what recovery repaired."""
    if resume:
        ds = open_dataset(out_path)
        recovered = ds.recover()
        if "calibration" not in ds.manifest:  # the start was cut short before the copy
            install_calibration(ds, rig, write_sim_truth)
        return ds, recovered
    _resolve_calibration(rig)  # a calibration named but missing stops here, before the dataset exists
    session_id = session_id or f"{plan.sample_id}-{time.strftime('%Y%m%dT%H%M%S')}"
    ds = create_dataset(out_path, session_id=session_id, sample_id=plan.sample_id,
                        rig=rig.model_dump(mode="json"), plan=plan.model_dump(mode="json"), notes=plan.notes)
    install_calibration(ds, rig, write_sim_truth)
    return ds, []


class _SessionRun:
    """One run of :func:`run_session`: the dataset, the links and the report they fill, as named steps."""

    def __init__(self, rig: RigConfig, plan: SessionPlan, ds: Dataset, cameras: dict[str, CameraLink],
                 lights: LightLink, cam_ids: list[str], light_ids: list[str], report: SessionReport, *,
                 resume: bool, free_bytes: Callable[[Path], int]):
        self.rig, self.plan, self.ds, self.cameras, self.lights = rig, plan, ds, cameras, lights
        self.cam_ids, self.light_ids, self.report = cam_ids, light_ids, report
        self.resume, self.free_bytes = resume, free_bytes
        self.policy = plan.faults
        self.exp = exp = plan.exposure
        if exp.mode == "fixed":
            self.n_times = len(exp.brackets_s)
        else:
            self.n_times = estimated_brackets(exp.brackets_s[0], exp.step_stops, exp.max_brackets)
        self.regions = {c.id: sample_region(c, rig.sample) for c in rig.cameras if c.id in cam_ids}
        self.stopping = threading.Event()

    # -- one (camera, light) pair -------------------------------------------------------------------
    def saturated_fraction(self, cid: str, shot: Shot) -> float:
        if shot.check is not None and shot.check.saturated_fraction == 0.0:
            return 0.0  # nothing saturated anywhere in the frame
        if shot.check is None and self.exp.mode == "fixed":
            # a link without a frame check: the caller vouches for the payload, which need not be a raw
            # file LibRaw reads; its saturation is then not measured (NaN), not a failure of the pair
            try:
                return region_saturated_fraction(shot.data, self.regions[cid], source=f"camera {cid}")
            except CorruptFrameError:
                return float("nan")
        return region_saturated_fraction(shot.data, self.regions[cid], source=f"camera {cid}")

    def exposures(self):
        """The exposure times to ask for, longest first (auto: without end, down to the floor)."""
        exp = self.exp
        if exp.mode == "fixed":
            yield from exp.brackets_s
            return
        t = exp.brackets_s[0]
        while True:
            yield max(t, SHORTEST_EXPOSURE_S)
            t = t / 2.0 ** exp.step_stops

    def disk_full_message(self, need: int, free: int) -> str:
        return (f"{self.ds.path}: disk full: {free / 1e6:.0f} MB free, the next light needs about "
                f"{need / 1e6:.0f} MB; free at least {(need - free) / 1e6:.0f} MB and run "
                f"`btfkit capture resume {self.ds.path}`")

    def write_frame(self, cam: CameraLink, cid: str, lid: str, shot: Shot, bracket: int) -> None:
        try:
            self.ds.add_frame(shot.data, camera=cid, serial=cam.serial, light=lid, exposure_s=shot.exposure_s,
                              iso=shot.iso, bracket=bracket)
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                need = len(shot.data) * len(self.cam_ids) * self.n_times
                raise DiskFullError(self.disk_full_message(need, self.free_bytes(self.ds.path))) from None
            raise DataError(f"{self.ds.path}: cannot write a frame of camera {cid}: {exc.strerror}") from None

    def shoot(self, cid: str, lid: str) -> int:
        """Every exposure camera ``cid`` needs under light ``lid``; returns how many."""
        cam, exp, ds = self.cameras[cid], self.exp, self.ds
        if ds.frames_for(cid, lid) or (self.resume and any((ds.path / "raw" / cid).glob(f"{lid}_b*"))):
            ds.drop_pair(cid, lid)  # an unfinished earlier attempt: start the pair again
        taken: list[float] = []
        stop, frac = STOP_FIXED, 0.0
        for t in self.exposures():
            if self.stopping.is_set():
                raise DeviceError(f"camera {cid}: the session is stopping")
            shot = cam.capture(t, exp.iso)
            if taken and shot.exposure_s >= taken[-1]:
                stop = STOP_SHORTEST if exp.mode == "auto" else stop
                break  # the camera cannot go shorter: this frame adds nothing
            c0 = time.thread_time()
            self.write_frame(cam, cid, lid, shot, len(taken))
            self.report.add_cpu("write", time.thread_time() - c0)
            taken.append(shot.exposure_s)
            if exp.mode == "fixed":
                if shot.exposure_s <= min(taken):
                    shortest = shot
                continue
            c0 = time.thread_time()
            frac = self.saturated_fraction(cid, shot)
            self.report.add_cpu("saturation", time.thread_time() - c0)
            if frac <= exp.max_saturated_fraction:
                stop = STOP_TARGET  # this light needs no shorter exposure on this camera
                break
            if t <= SHORTEST_EXPOSURE_S:  # no PTP camera goes shorter (one that stops earlier is caught above)
                stop = STOP_SHORTEST
                break
            if exp.max_brackets is not None and len(taken) >= exp.max_brackets:
                stop = STOP_CAP
                break
        c0 = time.thread_time()
        if exp.mode == "fixed":
            frac = self.saturated_fraction(cid, shortest)
        c1 = time.thread_time()
        pe = PairExposure(len(taken), min(taken), frac, stop)
        self.report.exposure[(cid, lid)] = pe
        left = {"fraction": frac, "shortest_s": pe.shortest_s, "stop": stop} \
            if frac > exp.max_saturated_fraction else None
        ds.mark_pair_done(cid, lid, len(taken), saturated=left)
        self.report.add_cpu("saturation", c1 - c0)
        self.report.add_cpu("pair", time.thread_time() - c1)
        return len(taken)

    # -- one light ----------------------------------------------------------------------------------
    def stop_cameras(self) -> None:
        """SIGTERM or Ctrl-C: no further exposures, and captures in progress are given up."""
        self.stopping.set()
        for cam in self.cameras.values():
            getattr(cam, "cancel", lambda: None)()

    def run_light(self, lid: str, cids: list[str], pool) -> list[Failure]:
        ds, report = self.ds, self.report
        need = int(_frame_bytes_estimate(self.rig, ds) * len(cids) * self.n_times * self.policy.disk_margin)
        free = self.free_bytes(ds.path)
        if free < need:
            raise DiskFullError(self.disk_full_message(need, free))
        t_light = time.perf_counter()
        try:
            self.lights.set_light(lid)
        except DeviceError as exc:
            return [Failure(cid, lid, f"light {lid} did not switch on: {exc}", FailureKind.LIGHT_SWITCH)
                    for cid in cids]
        ds.journal("light_on", light=lid)
        futures = {cid: pool.submit(self.shoot, cid, lid) for cid in cids}
        # the manifest catches up with the journal while the cameras work (off the critical path)
        ds.commit(min_interval_s=COMMIT_INTERVAL_S)
        failures, fatal = [], None
        for cid, fut in futures.items():
            try:
                n = fut.result()  # every camera finishes before the light goes off
            except DeviceError as exc:
                failures.append(Failure(cid, lid, str(exc)))
                continue
            except BaseException as exc:  # a full disk, Ctrl-C, a bug: stop after the others
                fatal = fatal or exc
                if not isinstance(exc, Exception):
                    self.stop_cameras()
                continue
            report.brackets_per_light.setdefault(lid, {})[cid] = n
            report.frames += n
            report.pairs_done += 1
        self.lights.set_light(None)  # if the lights cannot be switched off, the session must stop
        ds.journal("light_off", light=lid)
        report.light_seconds[lid] = report.light_seconds.get(lid, 0.0) + time.perf_counter() - t_light
        if fatal is not None:
            raise fatal
        return failures

    # -- the passes ---------------------------------------------------------------------------------
    def run_pass(self, todo, pool, progress) -> list[Failure]:
        """One pass over ``todo`` (light, cameras); stops the session after too many lights in a row fail."""
        report = self.report
        failures: list[Failure] = []
        switch_failures_in_a_row = 0
        for lid, cids in todo:
            failed = self.run_light(lid, cids, pool)
            failures += failed
            switch_failed = bool(failed) and all(f.kind is FailureKind.LIGHT_SWITCH for f in failed)
            switch_failures_in_a_row = switch_failures_in_a_row + 1 if switch_failed else 0
            if switch_failures_in_a_row >= self.policy.max_light_failures:
                report.failures = failures
                report.status = "stopped"
                report.stop_reason = f"{switch_failures_in_a_row} lights in a row did not switch on: {failed[0].reason}"
                raise _Stop()
            if progress:
                progress(report.pairs_done, report.pairs_total, lid)
        return failures

    def run_passes(self, todo, pool, progress) -> None:
        """The first pass, then up to ``pair_retries`` passes over the pairs that failed."""
        report = self.report
        for attempt in range(self.policy.pair_retries + 1):
            failures = self.run_pass(todo, pool, progress)
            report.failures = failures
            if not failures or attempt == self.policy.pair_retries:
                break
            report.retried += failures
            by_light: dict[str, list[str]] = {}
            for f in failures:
                by_light.setdefault(f.light, []).append(f.camera)
            todo = [(lid, by_light[lid]) for lid in self.light_ids if lid in by_light]
            self.ds.journal("retry_pass", pairs=[[f.camera, f.light] for f in failures])
        report.status = "complete" if not report.failures else "incomplete"

    def todo(self) -> list[tuple[str, list[str]]]:
        """(light, cameras not yet done under it), for the lights with any; counts the pairs in the report."""
        done = self.ds.pairs_done
        todo = [(lid, [cid for cid in self.cam_ids if (cid, lid) not in done]) for lid in self.light_ids]
        todo = [(lid, cids) for lid, cids in todo if cids]
        self.report.pairs_total = len(self.cam_ids) * len(self.light_ids)
        self.report.pairs_done = self.report.pairs_total - sum(len(c) for _, c in todo)
        return todo

    def finish(self, t0: float, on_end) -> None:
        """Lights off, the manifest final, the journal closed, ``on_end`` told — however the run ended."""
        report, ds = self.report, self.ds
        report.seconds = time.perf_counter() - t0
        try:
            self.lights.set_light(None)
        finally:
            ds.commit(status=report.status, failures=[vars(f) for f in report.failures],
                      stop_reason=report.stop_reason)
            ds.journal("session_end", status=report.status, frames=report.frames,
                       failures=[[f.camera, f.light] for f in report.failures], reason=report.stop_reason)
            ds.close()
            if on_end is not None:
                on_end(report)


def run_session(
    rig: RigConfig,
    plan: SessionPlan,
    out_path,
    cameras: dict[str, CameraLink],
    lights: LightLink,
    *,
    resume: bool = False,
    session_id: str | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    max_parallel: int | None = None,
    free_bytes: Callable[[Path], int] | None = None,
    on_end: Callable[[SessionReport], None] | None = None,
    write_sim_truth: Callable[[Path], None] | None = None,
) -> SessionReport:
    """Run ``plan`` on the given links into the dataset at ``out_path`` (see module doc).

    ``progress(done_pairs, total_pairs, light)`` after each light;
    ``free_bytes(path)`` the free space on the dataset's disk (default
    :func:`shutil.disk_usage`); ``on_end(report)`` however the run ends,
    after the manifest is final (e.g. to write the session report);
    ``write_sim_truth``: see :func:`install_calibration`;
    ``max_parallel``: the most cameras capturing at once (None: all of
    them).  Each camera has a thread while it captures; a camera left
    waiting for a thread starts its frames late and keeps its bus idle
    meanwhile, so a cap below the number of cameras lengthens every light.
    """
    t0 = time.perf_counter()
    cam_ids = _select([c.id for c in rig.cameras], plan.cameras, "cameras")
    light_ids = _select([l.id for l in rig.lights], plan.lights, "lights")
    missing = [cid for cid in cam_ids if cid not in cameras]
    if missing:
        raise DeviceError(f"session: no link to camera(s) {', '.join(missing)}")
    ds, recovered = _open_session(rig, plan, out_path, resume, session_id, write_sim_truth)
    report = SessionReport(ds, recovered=recovered, resumed=resume,
                           max_saturated_fraction=plan.exposure.max_saturated_fraction)
    run = _SessionRun(rig, plan, ds, cameras, lights, cam_ids, light_ids, report, resume=resume,
                      free_bytes=free_bytes or (lambda p: shutil.disk_usage(p).free))
    todo = run.todo()
    ds.journal("session_resume" if resume else "session_start", pairs_todo=report.pairs_total - report.pairs_done,
               repaired=recovered)
    workers = len(cam_ids) if max_parallel is None else min(len(cam_ids), max_parallel)
    pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="camera")
    try:
        run.run_passes(todo, pool, progress)
    except _Stop:
        pass
    except DiskFullError as exc:
        report.status, report.stop_reason = "stopped", str(exc)
        raise
    except BaseException as exc:
        report.status = "interrupted"
        report.stop_reason = type(exc).__name__ if not str(exc) else f"{type(exc).__name__}: {exc}"
        run.stop_cameras()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        run.finish(t0, on_end)
    return report
