"""The session runner: resume after a crash, full disks, failing devices, Ctrl-C.

These run on the simulator without wires (SimCamera/SimLights) wrapped in
small fault-making links; the wired fault campaign is in
test_session_campaign.py.
"""

import errno
import json

import pytest

from btfkit.config import ExposureConfig, FaultPolicy, SessionPlan, default_rig
from btfkit.errors import DeviceError
from btfkit.rig.session import DiskFullError, FailureKind, run_session
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.store.dataset import open_dataset


def small_rig(cams=2, lights=3):
    rig = default_rig()
    return rig.model_copy(update={"cameras": rig.cameras[:cams], "lights": rig.lights[:lights]})


def fixed_plan(**faults):
    return SessionPlan(sample_id="s", exposure=ExposureConfig(mode="fixed", brackets_s=[1 / 60, 1 / 500]),
                       faults=FaultPolicy(**faults))


class Flaky:
    """A camera link that raises ``exc`` on chosen capture numbers (0-based, over its life)."""

    def __init__(self, link, fail_on=(), exc=lambda: DeviceError("camera fell off the bus")):
        self.link, self.fail_on, self.exc, self.n = link, set(fail_on), exc, 0
        self.id, self.serial = link.id, link.serial

    def capture(self, exposure_s, iso):
        k, self.n = self.n, self.n + 1
        if k in self.fail_on:
            raise self.exc()
        return self.link.capture(exposure_s, iso)


def links(rig, dome=None):
    dome = dome or SimDome(rig)
    return dome, {c.id: SimCamera(dome, c.id) for c in rig.cameras}, SimLights(dome)


def assert_complete(path, rig, n_brackets=2):
    ds = open_dataset(path)
    assert ds.verify() == []
    assert set(ds.pairs_done) == {(c.id, l.id) for c in rig.cameras for l in rig.lights}
    assert len(ds.frames) == len(rig.cameras) * len(rig.lights) * n_brackets
    files = sorted(p.relative_to(path).as_posix() for p in (path / "raw").rglob("*") if p.is_file())
    assert files == sorted(f.file for f in ds.frames)  # no stray or duplicate file
    return ds


def test_interrupted_session_resumes_with_nothing_lost_or_doubled(tmp_path):
    rig = small_rig()
    dome, cams, lights = links(rig)
    cams["cam1"] = Flaky(cams["cam1"], fail_on={3}, exc=KeyboardInterrupt)  # Ctrl-C mid-session
    with pytest.raises(KeyboardInterrupt):
        run_session(rig, fixed_plan(), tmp_path / "s", cams, lights)
    assert dome.light_on is None  # lights off however it ends
    ds = open_dataset(tmp_path / "s")
    assert ds.manifest["status"] == "interrupted"
    last = json.loads((tmp_path / "s" / "journal.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "session_end" and last["status"] == "interrupted"
    assert 0 < len(ds.pairs_done) < 6
    _, cams2, lights2 = links(rig)
    report = run_session(rig, fixed_plan(), tmp_path / "s", cams2, lights2, resume=True)
    assert report.complete and report.resumed
    assert report.frames == 2 * (6 - len(ds.pairs_done))  # only the unfinished pairs were taken
    assert_complete(tmp_path / "s", rig)


def test_resume_repairs_what_a_kill_leaves_behind(tmp_path):
    """Torn journal line, an unfinished temp file, a frame written but not journaled, a damaged frame."""
    rig = small_rig()
    _, cams, lights = links(rig)
    run_session(rig, fixed_plan(), tmp_path / "s", cams, lights)
    s = tmp_path / "s"
    ds = open_dataset(s)
    # a kill -9 right after the first light: the manifest knows only that light ...
    manifest = json.loads((s / "manifest.json").read_text())
    first = rig.lights[0].id
    manifest["frames"] = [f for f in manifest["frames"] if f["light"] == first]
    manifest["pairs_done"] = [p for p in manifest["pairs_done"] if p[1] == first]
    (s / "manifest.json").write_text(json.dumps(manifest))
    # ... the journal ends in a torn line, a write was cut short, and one frame is damaged
    lines = (s / "journal.jsonl").read_bytes().splitlines(keepends=True)
    (s / "journal.jsonl").write_bytes(b"".join(lines[:-3]) + lines[-3][:17])
    (s / "raw" / "cam0" / f".{rig.lights[2].id}_b0.dng.x1.dng.tmp").write_bytes(b"partial")
    damaged = ds.frames_for("cam1", rig.lights[1].id)[1]
    data = bytearray(ds.frame_path(damaged).read_bytes())
    data[5000] ^= 0xFF
    ds.frame_path(damaged).write_bytes(bytes(data))
    _, cams2, lights2 = links(rig)
    report = run_session(rig, fixed_plan(), s, cams2, lights2, resume=True)
    assert report.complete
    assert any("torn last line" in r for r in report.recovered)
    assert any(damaged.file in r for r in report.recovered)
    assert any(".tmp" in r for r in report.recovered)
    assert_complete(s, rig)


def test_full_disk_stops_before_the_light_and_says_how_much(tmp_path):
    rig = small_rig()
    _, cams, lights = links(rig)
    free = {"bytes": 10**12}

    def progress(done, total, light):
        free["bytes"] = 1_000_000  # the disk fills up after the first light

    with pytest.raises(DiskFullError, match=r"1 MB free, the next light needs about \d+ MB.*capture resume"):
        run_session(rig, fixed_plan(), tmp_path / "s", cams, lights, progress=progress, free_bytes=lambda p: free["bytes"])
    ds = open_dataset(tmp_path / "s")
    assert ds.manifest["status"] == "stopped"
    assert ds.verify() and all("not captured" in p for p in ds.verify())  # nothing damaged, only missing
    assert len(ds.pairs_done) == 2
    _, cams2, lights2 = links(rig)
    assert run_session(rig, fixed_plan(), tmp_path / "s", cams2, lights2, resume=True).complete
    assert_complete(tmp_path / "s", rig)


def test_write_that_hits_a_full_disk_leaves_no_partial_file(tmp_path, monkeypatch):
    rig = small_rig()
    _, cams, lights = links(rig)
    from btfkit.store import dataset as dataset_mod

    real = dataset_mod.atomic_write_bytes
    calls = {"n": 0}

    def filling(path, data):
        calls["n"] += 1
        if calls["n"] == 5:
            # what a write into a full file system does: part of the temp file, then ENOSPC
            from btfkit.store.atomic import atomic_path

            with atomic_path(path) as tmp:
                tmp.write_bytes(data[: len(data) // 3])
                raise OSError(errno.ENOSPC, "No space left on device")
        real(path, data)

    monkeypatch.setattr(dataset_mod, "atomic_write_bytes", filling)
    with pytest.raises(DiskFullError, match="disk full"):
        run_session(rig, fixed_plan(), tmp_path / "s", cams, lights)
    assert not list((tmp_path / "s").rglob("*.tmp"))
    ds = open_dataset(tmp_path / "s")
    assert [p for p in ds.verify() if "not captured" not in p] == []
    monkeypatch.setattr(dataset_mod, "atomic_write_bytes", real)
    _, cams2, lights2 = links(rig)
    assert run_session(rig, fixed_plan(), tmp_path / "s", cams2, lights2, resume=True).complete
    assert_complete(tmp_path / "s", rig)


def test_failing_pair_is_retried_after_the_others_then_skipped_and_listed(tmp_path):
    rig = small_rig()
    _, cams, lights = links(rig)
    # cam0 fails its 3rd capture (light 2, bracket 0): retried at the end, succeeds
    # cam1 is dead from its 5th capture on: its pairs under lights 3.. fail twice and are skipped
    cams["cam0"] = Flaky(cams["cam0"], fail_on={2})
    cams["cam1"] = Flaky(cams["cam1"], fail_on=set(range(4, 100)))
    report = run_session(rig, fixed_plan(pair_retries=1), tmp_path / "s", cams, lights)
    assert report.status == "incomplete"
    assert [(f.camera, f.light) for f in report.failures] == [("cam1", rig.lights[2].id)]
    assert ("cam0", rig.lights[1].id) in [(f.camera, f.light) for f in report.retried]
    ds = open_dataset(tmp_path / "s")
    assert ds.verify() == [f"camera cam1 under light {rig.lights[2].id}: not captured"]
    assert ds.manifest["failures"][0]["reason"] == "camera fell off the bus"


def test_lights_that_do_not_switch_stop_the_session(tmp_path):
    rig = small_rig(lights=5)
    dome, cams, lights = links(rig)

    class DeadAfterTwo:
        def __init__(self):
            self.on = 0

        def set_light(self, lid):
            if lid is not None:
                self.on += 1
                if self.on > 2:
                    raise DeviceError("light controller SIM: no reply after 3 tries")
            lights.set_light(lid)

    report = run_session(rig, fixed_plan(max_light_failures=3), tmp_path / "s", cams, DeadAfterTwo())
    assert report.status == "stopped"
    assert "3 lights in a row did not switch on" in report.stop_reason
    assert len(report.failures) == 3 * 2  # three lights × two cameras
    assert {f.kind for f in report.failures} == {FailureKind.LIGHT_SWITCH}
    assert dome.light_on is None


def test_camera_failures_that_mention_a_light_do_not_stop_the_session(tmp_path):
    # the stop rule counts lights that did not switch (a failure kind), not reasons that read like one
    rig = small_rig(cams=1, lights=4)
    dome, cams, lights = links(rig)
    light_ids = [l.id for l in rig.lights]
    cams["cam0"] = Flaky(cams["cam0"], fail_on=set(range(100)),  # the text names the light that is on
                         exc=lambda: DeviceError(f"light {dome.light_on} did not switch the trigger line"))
    report = run_session(rig, fixed_plan(max_light_failures=2, pair_retries=0), tmp_path / "s", cams, lights)
    assert report.status == "incomplete"  # not "stopped": every light switched
    assert [f.light for f in report.failures] == light_ids  # all four tried, none stopped the run
    assert report.failures[0].reason == f"light {light_ids[0]} did not switch the trigger line"
    assert {f.kind for f in report.failures} == {FailureKind.CAPTURE}
    assert open_dataset(tmp_path / "s").manifest["failures"][0]["kind"] == "capture"


def test_cli_exit_code_says_incomplete(tmp_path):
    import subprocess
    import sys

    plan = tmp_path / "plan.toml"
    plan.write_text('sample_id = "x"\ncameras = ["cam0"]\nlights = ["L00", "L01"]\n[exposure]\nmode = "fixed"\n'
                    'brackets_s = [0.01]\n')
    p = subprocess.run([sys.executable, "-m", "btfkit", "--quiet", "capture", str(plan), "--out", str(tmp_path / "s")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "complete: 2 of 2" in p.stdout
    report = json.loads((tmp_path / "s" / "report.json").read_text())
    assert report["status"] == "complete" and report["links"]["cam0"]["captures"] == 2
    assert (tmp_path / "s" / "contact_sheet.png").stat().st_size > 1000
    p = subprocess.run([sys.executable, "-m", "btfkit", "--quiet", "capture", "resume", str(tmp_path / "s")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "complete: 2 of 2" in p.stdout  # nothing left to do


class Gathering:
    """A camera link whose first capture waits until ``barrier``'s other cameras are capturing too."""

    def __init__(self, link, barrier):
        self.link, self.barrier, self.first = link, barrier, True
        self.id, self.serial = link.id, link.serial

    def capture(self, exposure_s, iso):
        if self.first:
            self.first = False
            self.barrier.wait()  # BrokenBarrierError after its timeout: a camera never got a thread
        return self.link.capture(exposure_s, iso)


def test_every_camera_captures_at_once_by_default(tmp_path):
    """No camera waits for another's frames to get its thread: a camera left waiting would keep its bus
    idle while the others download (with 151 cameras and a cap of 128 threads, a light took 1.7x as long)."""
    import contextlib
    import threading

    import numpy as np

    from btfkit.rig.camera_link import PTPCameraLink
    from btfkit.rig.sim.dng import dng_bytes
    from btfkit.rig.sim.ptp_responder import PTPResponder
    from btfkit.rig.sim.ptpip_server import PTPIPServer
    from btfkit.rig.sim.sensor import SensorModel

    rig = small_rig(cams=3, lights=1)
    plan = SessionPlan(sample_id="s", exposure=ExposureConfig(mode="fixed", brackets_s=[1 / 500]))
    sensor = SensorModel(width=32, height=32)
    blob = dng_bytes(np.full((32, 32), 1000, np.uint16), sensor, exposure_s=1 / 500, iso=100)
    _, _, lights = links(rig)
    with contextlib.ExitStack() as stack:
        servers = {c.id: stack.enter_context(PTPIPServer(PTPResponder(lambda t, iso: blob, serial=c.serial)))
                   for c in rig.cameras}

        def wired():
            out = {c.id: stack.enter_context(PTPCameraLink(c.id, c.serial, servers[c.id].url, timeout_s=5,
                                                           capture_timeout_s=5)) for c in rig.cameras}
            return out

        barrier = threading.Barrier(len(rig.cameras), timeout=20)
        report = run_session(rig, plan, tmp_path / "s", {k: Gathering(v, barrier) for k, v in wired().items()},
                             lights)
        assert report.complete and not barrier.broken
        # a cap below the cameras still takes every pair, in turns
        report = run_session(rig, plan, tmp_path / "t", wired(), lights, max_parallel=1)
        assert report.complete and report.frames == 3
        assert set(report.cpu_s) >= {"write", "pair"}  # the runner's own CPU by phase
