"""The pre-session hook ``check_rig``: on the simulated dome (the scheduler's
``pre_session_check`` end to end) and on a real rig's links (raw frames)."""

from __future__ import annotations

import numpy as np
import pytest

from btfkit.calibration.board import board_to_sample_reference, rotation_about
from btfkit.calibration.check import check_rig
from btfkit.calibration.extrinsics import texel_grid_points
from btfkit.config import CalibrationCheckConfig, SessionPlan, default_rig
from btfkit.geometry import PinholeCamera
from btfkit.rig.camera_link import Shot
from btfkit.rig.connect import RigLinks
from btfkit.rig.sim.board import board_raw_frame
from btfkit.rig.sim.dome import SimDome
from btfkit.store.calibration import write_calibration


@pytest.fixture(scope="module")
def sim_rig():
    return default_rig()


@pytest.fixture(scope="module")
def truth_file(sim_rig, tmp_path_factory):
    """The simulated dome's ground truth as the reference calibration."""
    path = tmp_path_factory.mktemp("ref") / "CAL.json"
    write_calibration(path, SimDome(sim_rig).true_calibration())
    return path


def _moved(cam: PinholeCamera, angle_deg: float, shift_m) -> PinholeCamera:
    R = rotation_about((1, 0, 0), np.deg2rad(angle_deg)) @ cam.R
    return PinholeCamera(cam.K, cam.dist, R, -R @ (cam.centre + np.asarray(shift_m)), cam.width, cam.height, cam.name)


def test_hook_passes_the_unmoved_dome(sim_rig, truth_file, tmp_path):
    """The scheduler's hook on the simulated rig: proceeds, report written.
    Unmoved, the texel grid is displaced only by the detector's bias at the
    board's 48 px squares seen up to 55° off axis (measured ≤ 0.16 px)."""
    from btfkit.pipeline import pre_session_check

    plan = SessionPlan(sample_id="s", reference_calibration=str(truth_file))
    verdict = pre_session_check(sim_rig, plan, report_dir=tmp_path / "checks")
    assert verdict.proceed, verdict.reason
    assert verdict.report and "PASSED" in (tmp_path / "checks" / "index.html").read_text()


def test_hook_fails_a_camera_moved_by_a_known_amount(sim_rig, truth_file, tmp_path):
    """cam1 turned 0.01° and shifted 0.2 mm: the texel grid moves by what the
    two camera models predict (≈ 2.2 px), measured to within the detector's
    bias (0.2 px); the other cameras pass.  The limits are the rig's
    ``[check]``: raised above the displacement, the same camera passes."""
    dome = SimDome(sim_rig)
    true = dome.cameras["cam1"]
    dome.cameras["cam1"] = _moved(true, 0.01, (0.0002, 0.0, 0.0))
    pts = texel_grid_points(dome.grid)
    expected = np.linalg.norm(dome.cameras["cam1"].project(pts) - true.project(pts), axis=1).max()
    res = check_rig(sim_rig, truth_file, dome=dome, out_dir=tmp_path / "report")
    by = {c.id: c for c in res.cameras}
    assert not res.passed and not by["cam1"].passed
    assert by["cam1"].texel_max_px == pytest.approx(expected, abs=0.2) and expected > 1.5
    assert all(by[c].passed for c in by if c != "cam1"), res.lines()
    assert "FAILED" in (tmp_path / "report" / "index.html").read_text()

    loose = sim_rig.model_copy(update={"check": CalibrationCheckConfig(max_texel_displacement_px=3.0, max_corner_rms_px=3.0)})
    assert check_rig(loose, truth_file, dome=dome).passed


class _Lights:
    def __init__(self):
        self.calls = []

    def set_light(self, light_id):
        self.calls.append(light_id)


class _BoardCamera:
    """A camera link of a real rig as the check sees it: ``capture`` returns a
    raw file, here the simulator's DNG of the board on the holder, dimly lit
    so that the first frame is too dark."""

    def __init__(self, camera, board, sensor, seed):
        self.camera, self.board, self.sensor, self.seed = camera, board, sensor, seed
        self.exposures = []

    def capture(self, exposure_s, iso):
        self.exposures.append(exposure_s)
        R, t = board_to_sample_reference(self.board)
        data = board_raw_frame(self.camera, self.board, R, t, self.sensor, exposure_s=exposure_s, iso=iso,
                               radiance=0.01, seed=self.seed + len(self.exposures))
        return Shot(data, exposure_s, iso)


def test_real_rig_through_links(sim_rig, truth_file, tmp_path):
    """Two cameras on PTP (not simulated): the board is captured as DNG,
    demosaicked and detected at full resolution; the unmoved cameras pass
    with corner residuals below 0.3 px (the detector's bias on the rendered
    board, as for the rendered images: 0.01 px at 0°, 0.16 px at 30°; a
    half-pixel error in the pixel convention would show as ≥ 0.5 px).  The dark first frame is retaken with a longer exposure,
    under one light, switched off afterwards."""
    cams = [c.model_copy(update={"transport": "usb"}) for c in sim_rig.cameras[:2]]
    rig = sim_rig.model_copy(update={"cameras": cams})
    dome = SimDome(sim_rig)
    links = RigLinks(rig, {c.id: _BoardCamera(dome.cameras[c.id], rig.board, dome.sensor(c.id), seed=i)
                           for i, c in enumerate(cams)}, None, _Lights())
    res = check_rig(rig, truth_file, links=links, out_dir=tmp_path / "rep")
    by = {c.id: c for c in res.cameras}
    assert by["cam0"].passed and by["cam1"].passed, res.lines()
    assert by["cam0"].corner_rms_px < 0.3 and by["cam1"].corner_rms_px < 0.3
    assert not by["cam2"].passed and by["cam2"].n_corners == 0  # in the reference, not in the rig
    ex = links.cameras["cam0"].exposures
    assert len(ex) == 2 and ex[1] > 5 * ex[0]
    assert links.lights.calls[0] is not None and links.lights.calls[-1] is None
    assert (tmp_path / "rep" / "board_cam0.dng").stat().st_size > 0
