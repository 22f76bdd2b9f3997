"""Queued capture sessions: ``btfkit schedule add|list|remove|run``.

A queue is a folder (``--queue``, else ``$BTFKIT_QUEUE``, else
``$XDG_DATA_HOME/btfkit/queue``) with one JSON file per entry, rewritten
atomically.  Adding an entry validates the plan and rig and copies them
into the queue, so a later edit of the originals does not change what
runs.  An entry moves ``pending`` → ``running`` → ``complete`` |
``incomplete`` | ``held`` | ``failed``.

A runner (``schedule run``: a long-running loop, or ``--once`` for cron and
systemd timers) takes the entries that are due, oldest first.  One runner
at a time holds the queue (``flock``).  Before each session the
pre-session check runs (the caller's ``precheck``, e.g.
:func:`btfkit.pipeline.pre_session_check`: it may hold the session, saying
why).  An entry a killed runner left ``running`` is resumed
(``btfkit capture resume``) by the next runner.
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
from ..errors import BtfkitError, ConfigError, DataError
from ..progress import log
from ..store.atomic import atomic_write_json, atomic_write_text

__all__ = ["Entry", "Queue", "Verdict", "default_queue_dir", "parse_when", "run_entry", "run_due", "format_entries", "STATES"]

STATES = ("pending", "running", "complete", "incomplete", "held", "failed")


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
        for p in sorted(self.path.glob("*.json")):
            try:
                out.append(Entry(**json.loads(p.read_text(encoding="utf-8"))))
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
            load_toml(rig_path, RigConfig)
        out = out or plan.output
        if not out:
            raise ConfigError(f"{plan_path}: no output folder: give --out or set 'output' in the plan")
        out = str(Path(out).resolve())
        if (Path(out) / "manifest.json").exists():
            raise ConfigError(f"{out}: a dataset already exists there; choose another output folder")
        for e in self.entries():
            if e.out == out and e.status in ("pending", "running", "held"):
                raise ConfigError(f"{out}: already the output of queued session {e.id}")
        when = parse_when(at)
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
                      created=_now().isoformat(timespec="seconds"))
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
            f.close()
            raise ConfigError(f"{self.path}: another `btfkit schedule run` holds this queue") from None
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


def run_entry(queue: Queue, entry: Entry, precheck: Callable, capture: Callable) -> Entry:
    """Run one due entry: ``precheck(rig, plan) -> Verdict``, then
    ``capture(rig, plan, out)`` or ``capture(None, None, out, resume=True)``
    (which return a :class:`~btfkit.rig.session.SessionReport`)."""
    rig = load_toml(entry.rig_file, RigConfig) if entry.rig_file else default_rig()
    plan = load_toml(entry.plan_file, SessionPlan)
    entry.started = _now().isoformat(timespec="seconds")
    verdict = precheck(rig, plan)
    if not verdict.proceed:
        _note(entry, "held", f"pre-session check: {verdict.reason}")
        entry.finished = _now().isoformat(timespec="seconds")
        queue.save(entry)
        return entry
    resume = entry.resume or (Path(entry.out) / "manifest.json").exists()
    _note(entry, "running", ("resuming; " if resume else "") + (verdict.reason or "pre-session check passed"))
    queue.save(entry)
    try:
        if resume:
            report = capture(None, None, entry.out, resume=True)
        else:
            report = capture(rig, plan, entry.out)
        _note(entry, "complete" if report.complete else "incomplete",
              f"{report.pairs_done} of {report.pairs_total} pairs" + (f"; {report.stop_reason}" if report.stop_reason else ""))
    except BtfkitError as exc:
        _note(entry, "failed", str(exc))
    except BaseException as exc:  # Ctrl-C / SIGTERM: the next runner resumes it
        entry.resume = True
        _note(entry, "running", f"runner stopped ({type(exc).__name__}); the next runner resumes it")
        queue.save(entry)
        raise
    entry.finished = _now().isoformat(timespec="seconds")
    queue.save(entry)
    return entry


def run_due(queue: Queue, precheck: Callable, capture: Callable, *, once: bool = True, poll_s: float = 30.0,
            stop: Callable[[], bool] | None = None) -> list[Entry]:
    """Run every due entry (then, unless ``once``, keep polling); returns the entries run.

    ``precheck`` and ``capture`` as for :func:`run_entry` (the CLI passes
    :func:`btfkit.pipeline.pre_session_check` and
    :func:`btfkit.pipeline.capture_session`)."""
    ran: list[Entry] = []
    with queue.lock():
        for e in queue.entries():
            if e.status == "running":  # its runner died: resume it
                e.resume = True
                _note(e, "pending", "the runner that ran it stopped; it will be resumed")
                queue.save(e)
        while True:
            due = [e for e in queue.entries() if e.status == "pending" and e.when <= _now()]
            for e in due:
                log(f"schedule: starting {e.id} ({e.sample_id}) → {e.out}")
                ran.append(run_entry(queue, e, precheck=precheck, capture=capture))
                log(f"schedule: {e.id}: {e.status}: {e.message}")
            if once or (stop is not None and stop()):
                return ran
            time.sleep(poll_s)


def format_entries(entries: list[Entry]) -> str:
    rows = [("id", "at", "status", "sample", "output", "message")]
    rows += [(e.id, e.at, e.status, e.sample_id, e.out, e.message) for e in entries]
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r[:5], widths)) + "  " + r[5] for r in rows).rstrip()
