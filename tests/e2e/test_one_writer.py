"""One writer per session: a second ``capture resume`` of a session being
captured is refused at once, with the holder named, and the first finishes
with every pair taken once."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from btfkit.config import ExposureConfig, SessionPlan
from btfkit.config.loading import dump_toml
from btfkit.rig.sim.campaign import CampaignRun, _audit, campaign_rig
from btfkit.store.atomic import lock_path

pytestmark = pytest.mark.slow


def _btfkit(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "btfkit", "--quiet", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _wait(cond, proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _holder_pid(path):
    try:
        return json.loads(lock_path(path).read_text())["pid"]
    except (OSError, ValueError, KeyError):
        return None


def test_two_capture_resumes_at_once_the_second_is_refused_and_nothing_is_taken_twice(tmp_path):
    rig = campaign_rig(3, 8)
    # readout time: the session lasts seconds, long enough to overlap a second start (on a loaded machine too)
    rig = rig.model_copy(update={"sim": rig.sim.model_copy(update={
        "timing": rig.sim.timing.model_copy(update={"readout_s": 0.15})})})
    (tmp_path / "rig.toml").write_text(dump_toml(rig))
    (tmp_path / "plan.toml").write_text(dump_toml(SessionPlan(sample_id="w", exposure=ExposureConfig(
        mode="fixed", brackets_s=[1 / 60]))))
    out = tmp_path / "S"
    first = _btfkit("capture", "start", str(tmp_path / "plan.toml"), "--out", str(out), "--rig", str(tmp_path / "rig.toml"))
    journal = out / "journal.jsonl"
    _wait(lambda: journal.exists() and journal.read_bytes().count(b'"pair_done"') >= 3, first)
    os.kill(first.pid, signal.SIGKILL)  # an interrupted session, as a power cut leaves it
    first.communicate()

    a = _btfkit("capture", "resume", str(out))
    _wait(lambda: _holder_pid(out) == a.pid, a)
    b = _btfkit("capture", "resume", str(out))
    _, err_b = b.communicate(timeout=60)
    still_running = a.poll() is None
    _, err_a = a.communicate(timeout=120)
    assert still_running, "the first resume ended before the second was refused: the session is too short"
    assert b.returncode != 0
    lines = err_b.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("btfkit: error: ") and f"pid {a.pid}" in lines[0], lines
    assert "capture session" in lines[0]
    assert a.returncode == 0, err_a
    row = CampaignRun(0)
    _audit(out, row)
    assert row.status == "complete" and row.pairs == 3 * 8
    assert (row.lost, row.duplicated, row.corrupt) == (0, 0, 0)
    # each pair's frames were taken by one run: the refused run took none
    events = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines() if line.strip()]
    assert sum(e.get("event") == "session_resume" for e in events) == 1


_HOLDER = """
import sys
from btfkit.store.atomic import exclusive_lock
with exclusive_lock(sys.argv[1], "cube"):
    print("held", flush=True)
    sys.stdin.read()
"""


def _small_cube(path, value):
    import numpy as np

    from btfkit.store.cube import write_cube

    V, L, R, C = 2, 2, 4, 4
    dirs = np.tile(np.float32([0, 0, 1]), (V, R, C, 1))
    return write_cube(path, np.full((V, L, R, C, 3), value, np.float32), np.zeros((V, L, R, C), np.uint8), dirs,
                      dirs.copy(), {"working_space": "sRGB", "cos_included": True}, tile=2)


def test_a_second_cube_writer_is_refused_and_the_cube_is_untouched(tmp_path):
    import numpy as np

    from btfkit.store.atomic import LockedError
    from btfkit.store.cube import open_cube

    path = tmp_path / "cube.zarr"
    first = _small_cube(path, 1.0)
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline() == b"held\n"
        with pytest.raises(LockedError, match=rf"cube.zarr: is being written by pid {holder.pid} on .*\(cube, "):
            _small_cube(path, 2.0)
    finally:
        holder.stdin.close()
        holder.wait(10)
    again = open_cube(path)
    assert again.attrs["creation_id"] == first.attrs["creation_id"]
    np.testing.assert_array_equal(np.asarray(again.data[...]), 1.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cube.zarr"]


def test_temporaries_of_a_killed_build_are_removed_by_the_next_and_said(tmp_path, capsys):
    path = tmp_path / "cube.zarr"
    (tmp_path / ".cube.zarr.k1ll3d.tmp" / ".staging").mkdir(parents=True)  # what a SIGKILLed build leaves
    (tmp_path / ".cube.zarr.k1ll3d.tmp" / ".staging" / "values.f32").write_bytes(b"\0" * 4096)
    (tmp_path / ".other.zarr.x.tmp").mkdir()  # another output's: not ours to remove
    _small_cube(path, 1.0)
    err = capsys.readouterr().err
    assert "removed 1 unfinished temporary item(s) of" in err and ".cube.zarr.k1ll3d.tmp" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.zarr.x.tmp", "cube.zarr"]
