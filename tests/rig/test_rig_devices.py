"""The simulated dome on its wires: cameras over PTP (USB or PTP/IP), lights over a pty.

A session run through the rig links must give exactly the frames the
simulator renders for the same settings, with the lights the controller
really switched; ``rig list`` and ``rig selftest`` report what is there.
"""

import io

import numpy as np
import pytest
import rawpy

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.rig.connect import connect_rig
from btfkit.rig.sim.devices import start_simulator
from btfkit.rig.inventory import list_rig, selftest
from btfkit.rig.ptp.client import exposure_from_ptp, exposure_to_ptp
from btfkit.rig.session import run_session
from btfkit.rig.sim.dome import SimDome
from btfkit.rig.sim.timing import TimingModel
from btfkit.store.dataset import open_dataset

WIRES = ["usb", "ptpip"]


def small_rig():
    rig = default_rig()
    sim = rig.sim.model_copy(update={"timing": rig.sim.timing.model_copy(update={"readout_s": 0.0})})
    return rig.model_copy(update={"cameras": rig.cameras[:2], "lights": rig.lights[:3], "sim": sim})


def raw_pixels(data: bytes) -> np.ndarray:
    with rawpy.imread(io.BytesIO(data)) as r:
        return r.raw_image_visible.copy()


@pytest.mark.parametrize("wire", WIRES)
def test_session_through_the_wires_gives_the_simulator_frames(tmp_path, wire):
    rig = small_rig()
    plan = SessionPlan(sample_id="wired", exposure=ExposureConfig(mode="fixed", brackets_s=[1 / 60, 1 / 250]))
    with connect_rig(rig, wire=wire, simulator=start_simulator) as links:
        report = run_session(rig, plan, tmp_path / "s", links.cameras, links.lights)
        assert links.sim.controller.levels == {}  # all off after the session
    assert report.frames == 2 * 3 * 2
    ds = open_dataset(tmp_path / "s")
    assert ds.verify() == []
    # the same frames straight from a fresh simulator with the same seed
    reference = SimDome(rig)
    for frame in ds.frames:
        want_s = exposure_from_ptp(exposure_to_ptp(plan.exposure.brackets_s[frame.bracket]))
        assert frame.exposure_s == pytest.approx(want_s)  # the dataset records what the camera used
        reference.light_on = frame.light
        expected = reference.capture_dng(frame.camera, frame.exposure_s, frame.iso)
        np.testing.assert_array_equal(raw_pixels(ds.frame_path(frame).read_bytes()), raw_pixels(expected))


def test_lights_of_the_controller_light_the_scene():
    rig = small_rig()
    with connect_rig(rig, wire="ptpip", simulator=start_simulator) as links:
        cam = links.cameras[rig.cameras[0].id]
        links.lights.set_light(None)
        dark = raw_pixels(cam.capture(1 / 60, 100).data).astype(float)
        links.lights.set_light(rig.lights[0].id)
        assert links.sim.controller.levels == {rig.lights[0].channel: 1000}
        lit = raw_pixels(cam.capture(1 / 60, 100).data).astype(float)
        # half power gives half the signal above black (radiance is linear in the source)
        links.controller.set_only(rig.lights[0].channel, 500)
        half = raw_pixels(cam.capture(1 / 60, 100).data).astype(float)
    black = rig.sim.sensor.black_level
    signal = lit - black
    bright = (signal > 2000) & (lit < 0.9 * rig.sim.sensor.white_level)
    assert bright.sum() > 1000
    assert np.all(dark < black + 60)  # read noise only: 3 e⁻ / 1.5 e⁻/DN ≈ 2 DN, far below 60
    ratio = np.median((half[bright] - black) / signal[bright])
    assert ratio == pytest.approx(0.5, abs=0.01)  # shot noise of ≥ 1000 DN signals is < 1 % per pixel


@pytest.mark.parametrize("wire", WIRES)
def test_rig_list_reports_every_device(wire):
    rig = small_rig()
    rows = list_rig(rig, wire=wire, simulator=start_simulator)
    assert [r.kind for r in rows] == ["lights", "camera", "camera"]
    assert all(r.ok for r in rows)
    assert [r.serial for r in rows[1:]] == [c.serial for c in rig.cameras]
    assert rows[0].serial == "SIM-LC-0001" and "all off" in rows[0].state
    assert ("usb:" if wire == "usb" else "ptpip://") in rows[1].address


def test_selftest_passes_on_the_simulated_dome(tmp_path):
    rig = small_rig()
    result = selftest(rig, out=tmp_path, simulator=start_simulator)
    assert result.passed, result.format()
    assert len(result.lines) == len(rig.lights) + len(rig.cameras)
    assert sorted(p.name for p in tmp_path.iterdir())[:2] == [f"{rig.cameras[0].id}_dark.dng", f"{rig.cameras[0].id}_lit_{rig.lights[0].id}.dng"]


def test_selftest_fails_a_dead_light(tmp_path, monkeypatch):
    """A light whose channel does nothing: the camera sees no difference and the check says so."""
    rig = small_rig()
    from btfkit.rig.sim import devices

    original = devices.SimDevices._start_lights

    def broken_lights(self):
        original(self)
        self.dome.light_state = lambda: {}  # the controller switches, the LEDs stay dark

    monkeypatch.setattr(devices.SimDevices, "_start_lights", broken_lights)
    result = selftest(rig, simulator=start_simulator)
    assert not result.passed
    failed = [d for d, ok, _ in result.lines if not ok]
    assert failed == [f"camera {c.id}" for c in rig.cameras]
    assert "no brighter" in result.format()


def test_selftest_without_a_light_controller_skips_the_brightness_check(tmp_path):
    """No light controller on its port: the cameras' frames are all dark, so lit − dark could not be
    measured; that is not a pass (no 'PASS … lit − dark = 0.0 DN'), and the selftest does not pass."""
    rig = small_rig()
    lc = rig.light_controller.model_copy(update={"port": str(tmp_path / "no-such-tty"), "candidates": None,
                                                 "timeout_s": 0.2, "retries": 0})
    rig = rig.model_copy(update={"light_controller": lc})
    result = selftest(rig, simulator=start_simulator)
    assert not result.passed
    text = result.format()
    assert "lit − dark =" not in text
    cams = [f"camera {c.id}" for c in rig.cameras]
    assert [result.status(i) for i, (d, _, _) in enumerate(result.lines) if d in cams] == ["SKIP"] * len(cams)
    assert text.count("SKIP  camera") == len(cams) and "no light controller" in text
    assert [result.status(i) for i in range(len(result.lines))].count("FAIL") == 1  # the controller itself
    assert text.splitlines()[-1] == f"selftest FAILED: 1 of {len(result.lines)} checks ({len(cams)} more could not run)"
