"""Queued capture sessions: ``btfkit schedule add|list|remove|retry|run``.

A queue is a folder (``--queue``, else ``$BTFKIT_QUEUE``, else
``$XDG_DATA_HOME/btfkit/queue``) with one JSON file per entry, rewritten
atomically.  Adding an entry validates the plan and rig and copies them
into the queue, so a later edit of the originals does not change what
runs.  An entry moves ``pending`` → ``running`` → ``complete`` |
``incomplete`` | ``held`` | ``failed``; ``retry`` puts a held, failed or
incomplete one back to ``pending`` (resuming its dataset if it has one).
While it runs, the entry names its ``stage`` (``check``, ``capture``,
``run``) and ``list`` shows the pairs done, of how many, and an ETA from the
dataset's journal.

A runner (``schedule run``: a long-running loop, or ``--once`` for cron and
systemd timers) takes the entries that are due, oldest first.  One runner
at a time holds the queue (``flock``).  Before each session the
pre-session check runs (the caller's ``precheck``, e.g.
:func:`btfkit.pipeline.pre_session_check`: it may hold the session, saying
why; its report goes into ``SESSION/checks/``).  An entry a killed runner
left ``running`` is resumed (``btfkit capture resume``) by the next runner.
After a capture that completed, a plan's ``[post] run = true`` has the
caller's ``post`` (e.g. :func:`btfkit.pipeline.post_session_run`) run on
the dataset.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import re
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from ..config import RigConfig, SessionPlan, default_rig, load_toml
from ..config.models import SIM_TRUTH_CALIBRATION
from ..errors import BtfkitError, ConfigError, DataError
from ..progress import log
from ..store.atomic import atomic_write_json, atomic_write_text

__all__ = ["Entry", "Queue", "QueueHeld", "Verdict", "default_queue_dir", "parse_when", "parse_when_ahead", "run_entry", "run_due",
           "format_entries", "session_progress", "STATES", "RETRYABLE"]

STATES = ("pending", "running", "complete", "incomplete", "held", "failed")
RETRYABLE = ("held", "failed", "incomplete")


class QueueHeld(ConfigError):
    """Another runner holds the queue."""


def default_queue_dir() -> Path:
    if os.environ.get("BTFKIT_QUEUE"):
        return Path(os.environ["BTFKIT_QUEUE"])
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "btfkit" / "queue"


def _now() -> _dt.datetime:
    return _dt.datetime.now().astimezone()


def parse_when(text: str, now: _dt.datetime | None = None) -> _dt.datetime:
    """``now``, ``+90s`` / ``+30m`` / ``+2h`` / ``+1d``, or an ISO 8601 time (local time if no zone is given)."""
    now = now or _now()
    t = text.strip()
    if t == "now":
        return now
    m = re.fullmatch(r"\+(\d+(?:\.\d+)?)\s*([smhd])", t)
    if m:
        seconds = float(m.group(1)) * {"s": 1, "m": 60, "h": 3600, "d": 86400}[m.group(2)]
        return now + _dt.timedelta(seconds=seconds)
    try:
        when = _dt.datetime.fromisoformat(t)
    except ValueError:
        raise ConfigError(f"--at {text!r}: not a time (use e.g. 2026-12-15T07:00, 'now' or +30m)") from None
    return when if when.tzinfo else when.astimezone()


PAST_GRACE_S = 60.0  # an --at within the current minute is "now", not the past


def parse_when_ahead(text: str, now: _dt.datetime | None = None) -> _dt.datetime:
    """:func:`parse_when`, refusing a time already past (by more than :data:`PAST_GRACE_S`): a session
    queued for then would otherwise run at once, unlike what was asked."""
    now = now or _now()
    when = parse_when(text, now)
    if (now - when).total_seconds() > PAST_GRACE_S:
        raise ConfigError(f"--at {text!r}: {when.isoformat(timespec='minutes')} is in the past "
                          f"(now {now.isoformat(timespec='minutes')}); give a later time, or 'now'")
    return when


@dataclass
class Entry:
    id: str
    at: str  # ISO 8601 with offset
    plan_file: str  # the queue's copy
    rig_file: str | None
    out: str
    sample_id: str
    status: str = "pending"
    resume: bool = False
    created: str = ""
    started: str = ""
    finished: str = ""
    message: str = ""
    history: list = field(default_factory=list)
    stage: str = ""  # while running: check | capture | run
    rig_dir: str | None = None  # the original rig file's folder: its relative paths are taken from there
    plan_dir: str | None = None  # the original plan's folder, likewise
    check_report: str | None = None  # the last pre-session check's report

    @property
    def when(self) -> _dt.datetime:
        return _dt.datetime.fromisoformat(self.at)


class Queue:
    """The queue folder."""

    def __init__(self, path=None):
        self.path = Path(path) if path is not None else default_queue_dir()

    def _file(self, entry_id: str) -> Path:
        return self.path / f"{entry_id}.json"

    def entries(self) -> list[Entry]:
        out = []
        if not self.path.is_dir():
            return out
        names = set(Entry.__dataclass_fields__)
        for p in sorted(self.path.glob("*.json")):
            try:
                d = json.loads(p.read_text(encoding="utf-8"))
                out.append(Entry(**{k: v for k, v in d.items() if k in names}))
            except (json.JSONDecodeError, TypeError, UnicodeDecodeError) as exc:
                raise DataError(f"{p}: not a queue entry ({exc.__class__.__name__}); move it out of the queue") from None
        return sorted(out, key=lambda e: (e.when, e.created))

    def get(self, entry_id: str) -> Entry:
        for e in self.entries():
            if e.id == entry_id or e.id.startswith(entry_id) and len(entry_id) >= 4:
                return e
        raise ConfigError(f"{self.path}: no queued session {entry_id!r}")

    def save(self, entry: Entry) -> None:
        atomic_write_json(self._file(entry.id), asdict(entry))

    def add(self, plan_path, *, at: str = "now", rig_path=None, out=None) -> Entry:
        """Queue a validated copy of ``plan_path`` (and ``rig_path``) to run at ``at``."""
        plan = load_toml(plan_path, SessionPlan)
        if rig_path is not None:
            rig = load_toml(rig_path, RigConfig).with_base(Path(rig_path).parent)
            if rig.calibration and rig.calibration != SIM_TRUTH_CALIBRATION and not Path(rig.calibration).is_file():
                raise ConfigError(f"{rig_path}: calibration: {rig.calibration}: no such file")
        out = out or plan.output
        if not out:
            raise ConfigError(f"{plan_path}: no output folder: give --out or set 'output' in the plan")
        out = str(Path(out).resolve())
        if (Path(out) / "manifest.json").exists():
            raise ConfigError(f"{out}: a dataset already exists there; choose another output folder")
        for e in self.entries():
            if e.out == out and e.status in ("pending", "running", "held"):
                raise ConfigError(f"{out}: already the output of queued session {e.id}")
        when = parse_when_ahead(at)
        entry_id = f"{when.strftime('%Y%m%dT%H%M')}-{uuid.uuid4().hex[:6]}"
        self.path.mkdir(parents=True, exist_ok=True)
        plan_copy = self.path / f"{entry_id}.plan.toml"
        atomic_write_text(plan_copy, Path(plan_path).read_text(encoding="utf-8"))
        rig_copy = None
        if rig_path is not None:
            rig_copy = self.path / f"{entry_id}.rig.toml"
            atomic_write_text(rig_copy, Path(rig_path).read_text(encoding="utf-8"))
        entry = Entry(id=entry_id, at=when.isoformat(timespec="seconds"), plan_file=str(plan_copy),
                      rig_file=str(rig_copy) if rig_copy else None, out=out, sample_id=plan.sample_id,
                      created=_now().isoformat(timespec="seconds"),
                      rig_dir=str(Path(rig_path).resolve().parent) if rig_path is not None else None,
                      plan_dir=str(Path(plan_path).resolve().parent))
        self.save(entry)
        return entry

    def retry(self, entry_id: str, *, at: str = "now") -> Entry:
        """Put a held, failed or incomplete session back in the queue (it resumes its dataset, if any)."""
        entry = self.get(entry_id)
        if entry.status not in RETRYABLE:
            raise ConfigError(f"queued session {entry.id} is {entry.status}; only a "
                              f"{', '.join(RETRYABLE[:-1])} or {RETRYABLE[-1]} one can be retried")
        entry.at = parse_when_ahead(at).isoformat(timespec="seconds")
        entry.resume = (Path(entry.out) / "manifest.json").exists()
        entry.stage = ""
        _note(entry, "pending", f"requeued after {entry.status}" + ("; it will be resumed" if entry.resume else ""))
        self.save(entry)
        return entry

    def remove(self, entry_id: str) -> Entry:
        entry = self.get(entry_id)
        if entry.status == "running":
            raise ConfigError(f"queued session {entry.id} is running; stop its runner first")
        for p in (self._file(entry.id), Path(entry.plan_file), Path(entry.rig_file) if entry.rig_file else None):
            if p is not None and p.exists() and p.parent == self.path:
                p.unlink()
        return entry

    def lock(self):
        """Hold the queue for one runner (released when the returned file closes)."""
        self.path.mkdir(parents=True, exist_ok=True)
        f = open(self.path / ".runner.lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip()
            f.close()
            raise QueueHeld(f"{self.path}: another `btfkit schedule run` holds this queue"
                            + (f" (pid {holder})" if holder.isdigit() else "")) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        return f


@dataclass(frozen=True)
class Verdict:
    """What a pre-session check says: proceed, or hold (with the reason)."""

    proceed: bool
    reason: str = ""
    report: str | None = None  # e.g. the calibration check's HTML report


def _note(entry: Entry, status: str, message: str) -> None:
    entry.status = status
    entry.message = message
    entry.history.append({"t": _now().isoformat(timespec="seconds"), "status": status, "message": message})


def _stage(queue: Queue, entry: Entry, stage: str) -> None:
    entry.stage = stage
    queue.save(entry)


def _post_options(entry: Entry, plan: SessionPlan) -> dict:
    """The plan's ``[post]`` options with its relative paths taken from the plan's folder."""
    base = Path(entry.plan_dir) if entry.plan_dir else Path.cwd()
    post = plan.post
    out = Path(post.out) if post.out else Path(entry.out).with_name(Path(entry.out).name + "-run")
    return {"out_dir": str(out if out.is_absolute() else base / out),
            "config": (post.config if Path(post.config).is_absolute() else str(base / post.config)) if post.config else None,
            "scheduler": post.scheduler}


def _set_aside_earlier_check(checks: Path) -> None:
    """Move the report of an earlier check of this session (held, then retried)
    to ``checks/earlier/TIME/``, so ``checks/`` holds the latest and none is lost."""
    if not (checks / "index.html").is_file():
        return
    stamp = _dt.datetime.fromtimestamp((checks / "index.html").stat().st_mtime).strftime("%Y%m%dT%H%M%S")
    dest = checks / "earlier" / stamp
    dest.mkdir(parents=True, exist_ok=True)
    for p in checks.iterdir():
        if p.name != "earlier":
            p.rename(dest / p.name)


def run_entry(queue: Queue, entry: Entry, precheck: Callable, capture: Callable, post: Callable | None = None) -> Entry:
    """Run one due entry: ``precheck(rig, plan, report_dir=SESSION/checks) -> Verdict``, then
    ``capture(rig, plan, out)`` or ``capture(None, None, out, resume=True)``
    (which return a :class:`~btfkit.rig.session.SessionReport`), then, if
    the capture completed and the plan asks for ``[post] run``,
    ``post(out, out_dir=…, config=…, scheduler=…)``."""
    rig = load_toml(entry.rig_file, RigConfig).with_base(entry.rig_dir or Path(entry.rig_file).parent) \
        if entry.rig_file else default_rig()
    plan = load_toml(entry.plan_file, SessionPlan)
    entry.started = _now().isoformat(timespec="seconds")
    _stage(queue, entry, "check")
    checks = Path(entry.out) / "checks"
    _set_aside_earlier_check(checks)
    verdict = precheck(rig, plan, report_dir=checks)
    entry.check_report = verdict.report or entry.check_report
    if not verdict.proceed:
        entry.stage = ""
        _note(entry, "held", f"pre-session check: {verdict.reason}" + (f" (report: {verdict.report})"
                                                                       if verdict.report and verdict.report not in verdict.reason else ""))
        entry.finished = _now().isoformat(timespec="seconds")
        queue.save(entry)
        return entry
    resume = entry.resume or (Path(entry.out) / "manifest.json").exists()
    entry.stage = "capture"
    _note(entry, "running", ("resuming; " if resume else "") + (verdict.reason or "pre-session check passed"))
    queue.save(entry)
    try:
        if resume:
            report = capture(None, None, entry.out, resume=True)
        else:
            report = capture(rig, plan, entry.out)
        summary = f"{report.pairs_done} of {report.pairs_total} pairs" + (f"; {report.stop_reason}" if report.stop_reason else "")
        if report.complete and plan.post.run and post is not None:
            entry.message = summary + "; running `btfkit run`"
            _stage(queue, entry, "run")
            options = _post_options(entry, plan)
            try:
                post(entry.out, **options)
            except BtfkitError as exc:
                _note(entry, "failed", f"{summary}; `btfkit run` failed: {exc}")
            else:
                _note(entry, "complete", f"{summary}; run → {options['out_dir']}")
        else:
            _note(entry, "complete" if report.complete else "incomplete", summary)
    except BtfkitError as exc:
        _note(entry, "failed", str(exc))
    except BaseException as exc:  # Ctrl-C / SIGTERM: the next runner resumes it
        entry.resume = True
        _note(entry, "running", f"runner stopped ({type(exc).__name__}); the next runner resumes it")
        queue.save(entry)
        raise
    entry.stage = ""
    entry.finished = _now().isoformat(timespec="seconds")
    queue.save(entry)
    return entry


def run_due(queue: Queue, precheck: Callable, capture: Callable, *, once: bool = True, poll_s: float = 30.0,
            stop: Callable[[], bool] | None = None, post: Callable | None = None) -> list[Entry]:
    """Run every due entry (then, unless ``once``, keep polling); returns the entries run.

    ``precheck``, ``capture`` and ``post`` as for :func:`run_entry` (the CLI
    passes :func:`btfkit.pipeline.pre_session_check`,
    :func:`btfkit.pipeline.capture_session` and
    :func:`btfkit.pipeline.post_session_run`).  Raises :class:`QueueHeld`
    when another runner holds the queue."""
    ran: list[Entry] = []
    with queue.lock():
        for e in queue.entries():
            if e.status == "running":  # its runner died: resume it
                e.resume = True
                e.stage = ""
                _note(e, "pending", "the runner that ran it stopped; it will be resumed")
                queue.save(e)
        while True:
            due = [e for e in queue.entries() if e.status == "pending" and e.when <= _now()]
            for e in due:
                log(f"schedule: starting {e.id} ({e.sample_id}) → {e.out}")
                ran.append(run_entry(queue, e, precheck=precheck, capture=capture, post=post))
                log(f"schedule: {e.id}: {e.status}: {e.message}")
            if once or (stop is not None and stop()):
                return ran
            time.sleep(poll_s)


def session_progress(out, now: float | None = None) -> dict | None:
    """How far the session writing the dataset ``out`` is, from its journal:
    ``{done, total, eta_s}`` (pairs; ``eta_s`` None until this run has
    finished a pair), or None when there is no dataset yet."""
    out = Path(out)
    jpath, mpath = out / "journal.jsonl", out / "manifest.json"
    if not (jpath.is_file() and mpath.is_file()):
        return None
    from ..store.dataset import open_dataset

    try:
        total = len(open_dataset(out).planned_pairs())
    except BtfkitError:
        return None
    done: set = set()
    t_run, done_at_run = None, 0
    t_last = None
    for line in jpath.read_bytes().splitlines():
        try:
            e = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue  # a torn last line
        kind = e.get("event")
        if kind in ("session_start", "session_resume"):
            t_run, done_at_run = _dt.datetime.fromisoformat(e["t"]).timestamp(), len(done)
        elif kind == "pair_done":
            done.add((e.get("camera"), e.get("light")))
            t_last = e["t"]
        elif kind == "pair_reset":
            done.discard((e.get("camera"), e.get("light")))
    n = len(done)
    eta = None
    now = time.time() if now is None else now
    if t_run is not None and n > done_at_run and t_last is not None:
        rate = (n - done_at_run) / max(_dt.datetime.fromisoformat(t_last).timestamp() - t_run, 1e-6)
        eta = max(total - n, 0) / rate
        eta = max(eta - (now - _dt.datetime.fromisoformat(t_last).timestamp()), 0.0)
    return {"done": n, "total": total, "eta_s": eta}


def _progress_cell(e: Entry) -> str:
    if e.status not in ("running", "complete", "incomplete", "failed") and not e.resume:
        return "-"
    p = session_progress(e.out)
    if p is None:
        return "-"
    cell = f"{p['done']}/{p['total']}"
    if e.status == "running" and e.stage == "capture" and p["eta_s"] is not None:
        finish = _now() + _dt.timedelta(seconds=p["eta_s"])
        cell += f" ETA {finish.strftime('%H:%M')} ({p['eta_s'] / 60:.0f} min)"
    return cell


def format_entries(entries: list[Entry]) -> str:
    rows = [("id", "at", "status", "stage", "pairs", "sample", "output", "message")]
    rows += [(e.id, e.at, e.status, e.stage or "-", _progress_cell(e), e.sample_id, e.out, e.message) for e in entries]
    n = len(rows[0]) - 1
    widths = [max(len(r[i]) for r in rows) for i in range(n)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r[:n], widths)) + "  " + r[n] for r in rows).rstrip()
