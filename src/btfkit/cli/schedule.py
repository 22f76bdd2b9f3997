"""``btfkit schedule add|list|remove|retry|run``: queued capture sessions."""

from __future__ import annotations

import argparse
import sys

from .output import add_json, emit

__all__ = ["register"]


def register(sub) -> None:
    s = sub.add_parser("schedule", help="queue capture sessions for a time and run them unattended")
    s.add_argument("--queue", default=None, help="queue folder (default: $BTFKIT_QUEUE or ~/.local/share/btfkit/queue)")
    ss = s.add_subparsers(dest="schedule_command", required=True, metavar="ACTION")

    a = ss.add_parser("add", help="queue a session plan")
    a.add_argument("plan", help="session plan TOML (a copy is queued)")
    a.add_argument("--at", default="now", help="when: ISO time (2026-12-15T07:00), 'now', or +30m / +2h / +1d")
    a.add_argument("--rig", default=None, help="rig TOML (a copy is queued; default: the embedded simulated dome)")
    a.add_argument("--out", default=None, help="dataset folder (default: the plan's output)")
    a.set_defaults(run=_cmd_add)

    ls = ss.add_parser("list", help="show the queue: status, stage, pairs done of the total, ETA of a running session")
    ls.set_defaults(run=_cmd_list)

    rm = ss.add_parser("remove", help="take a session off the queue")
    rm.add_argument("id", help="queue entry id (see schedule list)")
    rm.set_defaults(run=_cmd_remove)

    rt = ss.add_parser("retry", help="queue a held, failed or incomplete session again (its dataset is resumed)")
    rt.add_argument("id", help="queue entry id (see schedule list)")
    rt.add_argument("--at", default="now", help="when (as for add; default now)")
    rt.set_defaults(run=_cmd_retry)

    r = ss.add_parser("run", help="run due sessions: keep running (default) or --once (for cron / systemd timers)")
    r.add_argument("--once", action="store_true", help="run what is due now, then exit")
    r.add_argument("--poll", type=float, default=30.0, help="seconds between looks at the queue (default 30)")
    r.set_defaults(run=_cmd_run)
    for action in (a, ls, rm, rt, r):  # --queue before or after the action, --json on each
        action.add_argument("--queue", default=argparse.SUPPRESS, help="queue folder (as before the action)")
        add_json(action, "the queue entries concerned")


def _queue(a):
    from ..rig.schedule import Queue

    return Queue(a.queue)


def _cmd_add(a) -> int:
    e = _queue(a).add(a.plan, at=a.at, rig_path=a.rig, out=a.out)
    emit(a, e, f"queued {e.id}: {e.sample_id} at {e.at} → {e.out}")
    return 0


def _cmd_list(a) -> int:
    from ..rig.schedule import format_entries

    q = _queue(a)
    entries = q.entries()
    emit(a, {"queue": q.path, "entries": entries}, format_entries(entries) if entries else f"{q.path}: no queued sessions")
    return 0


def _cmd_remove(a) -> int:
    e = _queue(a).remove(a.id)
    emit(a, e, f"removed {e.id} ({e.sample_id}, {e.status})")
    return 0


def _cmd_retry(a) -> int:
    e = _queue(a).retry(a.id, at=a.at)
    emit(a, e, f"requeued {e.id}: {e.sample_id} at {e.at} → {e.out}" + (" (resumes its dataset)" if e.resume else ""))
    return 0


def _cmd_run(a) -> int:
    from ..pipeline import capture_session, post_session_run, pre_session_check
    from ..rig.schedule import QueueHeld, run_due

    try:
        ran = run_due(_queue(a), pre_session_check, capture_session, once=a.once, poll_s=a.poll, post=post_session_run)
    except QueueHeld as exc:
        if not a.once:
            raise
        # a timer tick during a long session: not a failure, nothing to do
        emit(a, {"held": str(exc), "ran": []}, f"{exc}: nothing run this time")
        return 0
    emit(a, {"held": None, "ran": ran}, "\n".join(f"{e.id}: {e.status}: {e.message}" for e in ran) or None)
    bad = [e for e in ran if e.status != "complete"]
    if bad:
        print(f"btfkit: {len(bad)} of {len(ran)} session(s) did not complete", file=sys.stderr)
        return 3
    return 0
