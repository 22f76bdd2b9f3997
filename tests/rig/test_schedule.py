"""Queued sessions: add, list (progress, ETA), run when due, hold on a failed pre-session check (its
report in the dataset), retry, resume after a dead runner, a held queue under a timer, [post] run."""

import datetime as dt
import subprocess
import sys

import pytest

from btfkit.errors import ConfigError
from btfkit.pipeline import capture_session, pre_session_check
from btfkit.rig.schedule import Queue, QueueHeld, Verdict, format_entries, parse_when, parse_when_ahead, run_due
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
        run_due(q, lambda rig, plan, **_: Verdict(True), interrupted)
    assert q.get(e.id).status == "running"
    assert len(open_dataset(tmp_path / "r").pairs_done) == 1
    ran = run_due(q, lambda rig, plan, **_: Verdict(True), interrupted)
    assert calls == [False, True]
    assert ran[0].status == "complete"
    assert open_dataset(tmp_path / "r").verify() == []
    assert "resuming" in " ".join(h["message"] for h in q.get(e.id).history)


def test_a_time_in_the_past_is_refused_within_a_minute_it_is_now(tmp_path):
    now = dt.datetime(2026, 12, 15, 7, 0, 30, tzinfo=dt.timezone.utc)
    assert parse_when_ahead("2026-12-15T07:00+00:00", now) == now.replace(second=0)  # this minute
    assert parse_when_ahead("+0s", now) == now
    with pytest.raises(ConfigError, match=r"--at '2026-12-15T06:59\+00:00': 2026-12-15T06:59\+00:00 is in the past"):
        parse_when_ahead("2026-12-15T06:59+00:00", now)
    q = Queue(tmp_path / "q")
    with pytest.raises(ConfigError, match="in the past"):
        q.add(plan_file(tmp_path), at="2020-01-01T00:00", out=tmp_path / "s")
    assert q.entries() == [] and not (tmp_path / "q").exists()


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
    p = btfkit("add", str(plan_file(tmp_path, "y")), "--at", "2020-01-01T07:00", "--out", str(tmp_path / "y"))
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.startswith("btfkit: error: --at '2020-01-01T07:00': 2020-01-01T07:00") and "in the past" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert [e.out for e in Queue(tmp_path / "q").entries()] == [str((tmp_path / "s").resolve())]  # nothing queued


def btfkit_schedule(tmp_path, *args):
    return subprocess.run([sys.executable, "-m", "btfkit", "--quiet", "schedule", "--queue", str(tmp_path / "q"), *args],
                          capture_output=True, text=True, timeout=300)


def test_once_on_a_held_queue_exits_0_and_says_so(tmp_path):
    """Under a systemd timer a tick during a long session must not mark the unit failed."""
    q = Queue(tmp_path / "q")
    e = q.add(plan_file(tmp_path), at="now", out=tmp_path / "s")
    with q.lock():
        p = btfkit_schedule(tmp_path, "run", "--once")
        assert p.returncode == 0, p.stderr
        assert "another `btfkit schedule run` holds this queue" in p.stdout and "nothing run" in p.stdout
        assert f"(pid {__import__('os').getpid()})" in p.stdout
        with pytest.raises(QueueHeld):
            run_due(q, pre_session_check, capture_session)
    assert q.get(e.id).status == "pending"  # untouched


def test_list_shows_pairs_done_stage_and_eta_while_running(tmp_path):
    q = Queue(tmp_path / "q")
    e = q.add(plan_file(tmp_path, "p"), at="now", out=tmp_path / "p")
    seen = []

    def capture(rig, plan, out, resume=False):
        looks = []

        def free_bytes(path):  # asked before each light: look at the queue before the second
            looks.append(path)
            if len(looks) == 2:
                seen.append(format_entries(q.entries()))
            return 10**12

        return capture_session(rig, plan, out, free_bytes=free_bytes)

    run_due(q, lambda rig, plan, **_: Verdict(True), capture)
    header, row = seen[0].splitlines()
    assert header.split()[:5] == ["id", "at", "status", "stage", "pairs"]
    assert row.split()[2:5] == ["running", "capture", "1/2"]
    assert " ETA " in row and " min)" in row
    header, row = format_entries(q.entries()).splitlines()
    assert row.split()[2:5] == ["complete", "-", "2/2"] and "ETA" not in row
    assert q.get(e.id).stage == ""


def test_retry_requeues_a_held_session_and_refuses_others(tmp_path):
    q = Queue(tmp_path / "q")
    e = q.add(plan_file(tmp_path, "h", extra=f'reference_calibration = "{tmp_path / "later.json"}"'), at="now",
              out=tmp_path / "h")
    run_due(q, pre_session_check, capture_session)
    assert q.get(e.id).status == "held"
    p = btfkit_schedule(tmp_path, "retry", e.id[-6:] + "x")
    assert p.returncode == 2 and "no queued session" in p.stderr
    p = btfkit_schedule(tmp_path, "retry", e.id)
    assert p.returncode == 0 and p.stdout.startswith(f"requeued {e.id}")
    assert q.get(e.id).status == "pending" and "requeued after held" in q.get(e.id).message
    ran = run_due(q, lambda rig, plan, **_: Verdict(True), capture_session)  # the reference is back
    assert [r.status for r in ran] == ["complete"]
    p = btfkit_schedule(tmp_path, "retry", e.id)
    assert p.returncode == 2 and "is complete; only a held, failed or incomplete one can be retried" in p.stderr


def test_a_failed_session_retried_resumes_its_dataset(tmp_path):
    q = Queue(tmp_path / "q")
    e = q.add(plan_file(tmp_path, "f"), at="now", out=tmp_path / "f")
    from btfkit.errors import DeviceError

    def failing(rig, plan, out, resume=False):
        looks = []

        def free_bytes(path):
            looks.append(path)
            if len(looks) == 2:
                raise DeviceError("the light controller stopped answering")
            return 10**12

        return capture_session(rig, plan, out, free_bytes=free_bytes)

    run_due(q, lambda rig, plan, **_: Verdict(True), failing)
    assert q.get(e.id).status == "failed"
    assert q.retry(e.id).resume
    ran = run_due(q, lambda rig, plan, **_: Verdict(True), capture_session)
    assert ran[0].status == "complete" and "resuming" in ran[0].history[-2]["message"]
    assert open_dataset(tmp_path / "f").verify() == []


def test_the_pre_session_check_report_goes_into_the_dataset(tmp_path):
    """Self-contained (figures as data: URIs), naming the reference (path,
    date, sha256) and the limits."""
    import base64
    import json
    import re

    from btfkit.config import default_rig
    from btfkit.config.loading import dump_toml
    from btfkit.rig.sim.dome import SimDome
    from btfkit.store.calibration import write_calibration
    from btfkit.store.dataset import sha256_file

    rig = default_rig()
    rig = rig.model_copy(update={"cameras": rig.cameras[:2], "lights": rig.lights[:2]})
    (tmp_path / "rig.toml").write_text(dump_toml(rig))
    ref = tmp_path / "reference.json"
    write_calibration(ref, SimDome(rig).true_calibration())
    q = Queue(tmp_path / "q")
    e = q.add(plan_file(tmp_path, "c", extra=f'reference_calibration = "{ref}"'), at="now", out=tmp_path / "c",
              rig_path=tmp_path / "rig.toml")
    ran = run_due(q, pre_session_check, capture_session)
    assert ran[0].status == "complete", ran[0].message
    checks = tmp_path / "c" / "checks"
    assert sorted(p.name for p in checks.iterdir()) == ["check.json", "index.html"]
    assert q.get(e.id).check_report == str(checks / "index.html")
    page = (checks / "index.html").read_text()
    assert "PASSED" in page and str(ref.resolve()) in page and sha256_file(ref) in page
    assert json.loads(ref.read_text())["created"] in page
    assert "Limits" in page and "0.5 px" in page  # the rig's [check] limits
    srcs = re.findall(r'src="([^"]*)"', page)
    assert len(srcs) == 1 + len(rig.cameras) and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert all(base64.b64decode(s.split(",", 1)[1])[:4] == b"\x89PNG" for s in srcs)
    facts = json.loads((checks / "check.json").read_text())
    assert facts["passed"] and facts["reference"]["sha256"] == sha256_file(ref)
    assert facts["limits"]["max_texel_displacement_px"] == 0.5
    assert open_dataset(tmp_path / "c").verify() == []


def test_post_run_options_parse_and_resolve_from_the_plans_folder(tmp_path):
    from btfkit.rig.schedule import _post_options

    (tmp_path / "plans").mkdir()
    p = plan_file(tmp_path / "plans", "o", extra='[post]\nrun = true\nout = "results/o-run"\nconfig = "run.toml"\n'
                                              'scheduler = "tcp://127.0.0.1:8786"')
    q = Queue(tmp_path / "q")
    e = q.add(p, out=tmp_path / "o")
    from btfkit.config import SessionPlan, load_toml

    plan = load_toml(e.plan_file, SessionPlan)  # the queue's copy, which lives elsewhere
    assert plan.post.run and plan.post.scheduler == "tcp://127.0.0.1:8786"
    assert _post_options(e, plan) == {"out_dir": str(tmp_path / "plans" / "results" / "o-run"),
                                      "config": str(tmp_path / "plans" / "run.toml"),
                                      "scheduler": "tcp://127.0.0.1:8786"}
    plain = load_toml(plan_file(tmp_path, "d", extra="[post]\nrun = true"), SessionPlan)
    assert _post_options(e, plain)["out_dir"] == str(tmp_path / "o-run")  # beside the session


@pytest.mark.slow
def test_post_run_after_a_complete_capture(tmp_path):
    """[post] run = true: the scheduler runs `btfkit run` on the session it captured."""
    run = pytest.importorskip("btfkit.run", reason="btfkit.run (the `btfkit run` pipeline) is not available")
    import json

    from btfkit.pipeline import post_session_run

    p = tmp_path / "plan.toml"
    p.write_text('sample_id = "p"\ncameras = ["cam0", "cam1"]\nlights = ["L00", "L01", "L02", "L03"]\n'
                 '[exposure]\nmode = "fixed"\nbrackets_s = [0.01]\n[post]\nrun = true\nout = "results/p-run"\n')
    q = Queue(tmp_path / "q")
    e = q.add(p, out=tmp_path / "s")
    ran = run_due(q, pre_session_check, capture_session, post=post_session_run)
    out = tmp_path / "results" / "p-run"
    assert ran[0].status == "complete" and ran[0].message == f"8 of 8 pairs; run → {out}"
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "report.html").is_file() and summary
    assert [h["status"] for h in q.get(e.id).history][-2:] == ["running", "complete"]
    stages = json.loads((out / "stages.json").read_text())
    assert set(run.STAGES) <= set(stages.get("stages", stages))  # every stage of `btfkit run` ran
