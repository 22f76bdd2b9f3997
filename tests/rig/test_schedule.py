"""Queued sessions: add, list, run when due, hold on a failed pre-session check, resume after a dead runner."""

import datetime as dt
import subprocess
import sys

import pytest

from btfkit.errors import ConfigError
from btfkit.pipeline import capture_session, pre_session_check
from btfkit.rig.schedule import Queue, Verdict, parse_when, run_due
from btfkit.store.dataset import open_dataset

PLAN = 'sample_id = "{sid}"\ncameras = ["cam0"]\nlights = ["L00", "L01"]\n{extra}\n[exposure]\nmode = "fixed"\nbrackets_s = [0.01]\n'


def plan_file(tmp_path, sid="q1", extra=""):
    p = tmp_path / f"{sid}.toml"
    p.write_text(PLAN.format(sid=sid, extra=extra))
    return p


def test_when():
    now = dt.datetime(2026, 12, 14, 9, 0, tzinfo=dt.timezone.utc)
    assert parse_when("now", now) == now
    assert parse_when("+30m", now) == now + dt.timedelta(minutes=30)
    assert parse_when("+1.5h", now) == now + dt.timedelta(minutes=90)
    assert parse_when("2026-12-15T07:00+01:00", now).utcoffset() == dt.timedelta(hours=1)
    assert parse_when("2026-12-15 07:00", now).tzinfo is not None  # local time
    for bad in ("tomorrow", "+3w", "2026-13-01"):
        with pytest.raises(ConfigError, match="--at"):
            parse_when(bad, now)


def test_add_validates_and_freezes_the_plan(tmp_path):
    q = Queue(tmp_path / "q")
    bad = tmp_path / "bad.toml"
    bad.write_text('sample_id = "x"\nexposure = { mode = "sometimes" }\n')
    with pytest.raises(ConfigError, match="bad.toml: exposure.mode"):
        q.add(bad, out=tmp_path / "o")
    assert q.entries() == []
    p = plan_file(tmp_path)
    e = q.add(p, at="+1h", out=tmp_path / "out1")
    p.write_text("garbage")  # the queued copy is what runs
    assert "q1" in (tmp_path / "q" / f"{e.id}.plan.toml").read_text()
    with pytest.raises(ConfigError, match="already the output of queued session"):
        q.add(plan_file(tmp_path, "q2"), out=tmp_path / "out1")
    with pytest.raises(ConfigError, match="no output folder"):
        q.add(plan_file(tmp_path, "q3"))


def test_runner_runs_what_is_due_holds_what_fails_its_check(tmp_path):
    q = Queue(tmp_path / "q")
    later = q.add(plan_file(tmp_path, "later"), at="+2h", out=tmp_path / "later")
    held = q.add(plan_file(tmp_path, "held", extra=f'reference_calibration = "{tmp_path / "none.json"}"'),
                 at="now", out=tmp_path / "held")
    due = q.add(plan_file(tmp_path, "due"), at="now", out=tmp_path / "due")
    ran = run_due(q, pre_session_check, capture_session, once=True)
    by_id = {e.id: e for e in q.entries()}
    assert {e.id for e in ran} == {held.id, due.id}
    assert by_id[due.id].status == "complete" and by_id[due.id].message == "2 of 2 pairs"
    assert by_id[held.id].status == "held" and "none.json not found" in by_id[held.id].message
    assert not (tmp_path / "held").exists()  # a held session takes nothing
    assert by_id[later.id].status == "pending"
    assert open_dataset(tmp_path / "due").verify() == []


def test_one_runner_at_a_time(tmp_path):
    q = Queue(tmp_path / "q")
    with q.lock():
        with pytest.raises(ConfigError, match="another `btfkit schedule run` holds this queue"):
            run_due(q, pre_session_check, capture_session)


def test_a_dead_runner_s_session_is_resumed(tmp_path):
    q = Queue(tmp_path / "q")
    e = q.add(plan_file(tmp_path, "r"), at="now", out=tmp_path / "r")
    calls = []

    def interrupted(rig, plan, out, resume=False):
        calls.append(resume)
        if resume:
            return capture_session(rig, plan, out, resume=True)
        looks = []

        def free_bytes(path):  # asked before each light: Ctrl-C lands before the second
            looks.append(path)
            if len(looks) > 1:
                raise KeyboardInterrupt
            return 10**12

        return capture_session(rig, plan, out, free_bytes=free_bytes)

    with pytest.raises(KeyboardInterrupt):
        run_due(q, lambda rig, plan: Verdict(True), interrupted)
    assert q.get(e.id).status == "running"
    assert len(open_dataset(tmp_path / "r").pairs_done) == 1
    ran = run_due(q, lambda rig, plan: Verdict(True), interrupted)
    assert calls == [False, True]
    assert ran[0].status == "complete"
    assert open_dataset(tmp_path / "r").verify() == []
    assert "resuming" in " ".join(h["message"] for h in q.get(e.id).history)


def test_cli_add_list_run_once(tmp_path):
    def btfkit(*args):
        return subprocess.run([sys.executable, "-m", "btfkit", "--quiet", "schedule", "--queue", str(tmp_path / "q"), *args],
                              capture_output=True, text=True, timeout=300)

    p = btfkit("add", str(plan_file(tmp_path)), "--at", "now", "--out", str(tmp_path / "s"))
    assert p.returncode == 0 and p.stdout.startswith("queued ")
    assert "pending" in btfkit("list").stdout
    p = btfkit("run", "--once")
    assert p.returncode == 0, p.stderr
    assert ": complete: 2 of 2 pairs" in p.stdout
    assert "complete" in btfkit("list").stdout
    p = btfkit("add", str(plan_file(tmp_path, "x")), "--at", "yesterday-ish", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and p.stderr.startswith("btfkit: error: --at 'yesterday-ish'")
