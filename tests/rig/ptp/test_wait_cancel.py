"""A stopping process gives up a capture in progress instead of waiting out
the exposure (SIGTERM during a long exposure)."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from btfkit.rig.ptp.client import PTPCamera
from btfkit.rig.ptp.errors import WaitCancelledError
from btfkit.rig.ptp.transport import open_transport
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.ptpip_server import PTPIPServer


def test_cancel_ends_a_capture_wait():
    # the camera answers the trigger but sends its events only after 60 s (a long exposure)
    responder = PTPResponder(lambda exposure_s, iso: b"x" * 100, event_delay_s=60.0)
    server = PTPIPServer(responder).start()
    cam = PTPCamera(open_transport(server.url, timeout=5.0), timeout=5.0)
    try:
        cam.open_session()
        outcome = []

        def shoot():
            try:
                outcome.append(cam.capture(timeout=120.0))
            except BaseException as exc:
                outcome.append(exc)

        worker = threading.Thread(target=shoot, daemon=True)
        worker.start()
        time.sleep(0.3)
        cam.cancel.set()
        worker.join(timeout=30.0)  # far below the event delay: a wait that ignores cancel is still running
        assert not worker.is_alive()
        assert len(outcome) == 1 and isinstance(outcome[0], WaitCancelledError)
    finally:
        cam.transport.close()
        server.stop()


@pytest.mark.slow
def test_sigterm_during_a_long_exposure_stops_the_session(tmp_path):
    plan = tmp_path / "plan.toml"
    # 3000 s: the simulated camera clamps it to its longest, 30 s; the second bracket must never be shot
    plan.write_text('sample_id = "long"\n[exposure]\nmode = "fixed"\nbrackets_s = [3000.0, 1.0]\n')
    out = tmp_path / "session"
    proc = subprocess.Popen([sys.executable, "-m", "btfkit", "--quiet", "capture", str(plan), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        journal = out / "journal.jsonl"
        for _ in range(600):  # the first light is on: every camera is exposing
            if journal.is_file() and '"light_on"' in journal.read_text():
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode != 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted"
    assert manifest["frames"] == []  # the 30 s exposures in progress were given up, not waited out and written
