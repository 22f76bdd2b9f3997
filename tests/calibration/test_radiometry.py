"""Light intensities and colours from a white reference, against the simulated lights' truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfkit.calibration.radiometry import (calibration_with_radiometry, light_colour_difference, light_drift,
                                           light_radiometry)
from btfkit.cli.radiometric import sim_calibration, write_white_frames, white_frames_from_folder
from btfkit.config import CameraConfig, IntrinsicsPrior, PosePrior, default_rig
from btfkit.errors import DataError
from btfkit.rig.sim.dome import SimDome
from btfkit.rig.sim.radiometric_scenes import WHITE_REFERENCE_ALBEDO, white_reference_frames
from btfkit.store.calibration import read_calibration, write_calibration

LIGHTS = ["L00", "L07", "L15"]  # θ 0°, a mid ring and a low one


@pytest.fixture(scope="module")
def rig():
    """Two 320×240 cameras (θ 0° and 30°) and three lights whose true
    intensities differ from the nominal ones by 10 % in brightness and 5 %
    in colour (seeded)."""
    r = default_rig()
    cams = [
        CameraConfig(id="a", serial="S1", pose=PosePrior(position=(0.0, 0.0, 0.6), up=(0.0, 1.0, 0.0)),
                     intrinsics=IntrinsicsPrior(width=320, height=240, focal_px=2400.0)),
        CameraConfig(id="b", serial="S2", pose=PosePrior(position=(0.3, 0.0, 0.519615), up=(0.0, 0.0, 1.0)),
                     intrinsics=IntrinsicsPrior(width=320, height=240, focal_px=2400.0)),
    ]
    sim = r.sim.model_copy(update={"light_intensity_spread": 0.1, "light_colour_spread": 0.05})
    return r.model_copy(update={"cameras": cams, "lights": [l for l in r.lights if l.id in LIGHTS], "sim": sim})


@pytest.fixture(scope="module")
def dome(rig):
    return SimDome(rig)


def _frames(dome, folder, **kw):
    write_white_frames(white_reference_frames(dome, **kw), folder)
    return white_frames_from_folder(folder, list(dome.cameras))


@pytest.fixture(scope="module")
def measured(dome, rig, tmp_path_factory):
    cal = sim_calibration(dome, rig)
    frames = _frames(dome, tmp_path_factory.mktemp("white"), seed=2)
    return cal, light_radiometry(frames, cal, WHITE_REFERENCE_ALBEDO)


def test_the_simulated_lights_are_unequal_and_seeded(dome, rig):
    nominal = np.array([l.intensity for l in rig.lights])
    true = np.array([dome.light_intensity[l.id] for l in rig.lights])
    assert np.all(np.abs(true / nominal - 1).max(axis=1) > 0.01)  # every light differs from nominal
    again = SimDome(rig)
    assert all(np.array_equal(again.light_intensity[k], v) for k, v in dome.light_intensity.items())
    equal = rig.model_copy(update={"sim": rig.sim.model_copy(update={"light_intensity_spread": 0.0,
                                                                      "light_colour_spread": 0.0})})
    plain = SimDome(equal)
    assert all(np.array_equal(plain.light_intensity[l.id], l.intensity) for l in equal.lights)


def test_the_embedded_domes_lights_are_unequal():
    """The default rig's lights differ from their nominal intensity, so a
    cube divided by the nominal ones is off: by about the 10 % spread."""
    rig = default_rig()
    dome = SimDome(rig)
    ratio = np.array([dome.light_intensity[l.id] / np.asarray(l.intensity) for l in rig.lights])
    assert rig.sim.light_intensity_spread == 0.1 and rig.sim.light_colour_spread == 0.05
    assert np.all(np.abs(ratio - 1).max(axis=1) > 0.005)
    # the brightness factors: N(1, 0.1²) over 20 lights, their sample 1σ within a χ² 99.9 % band
    assert 0.05 < np.std(ratio.mean(axis=1), ddof=1) < 0.16
    true = {c.id: c.intensity for c in dome.true_calibration().lights}
    assert all(np.array_equal(true[lid], v) for lid, v in dome.light_intensity.items())  # "sim-truth" holds them


def test_intensities_and_colours_are_the_lights(dome, measured):
    """Within 1 % and CIEDE2000 0.5 (what the calibration promises), and
    within 5 of their own 1σ plus 0.1 % (the irradiance change over half a
    pixel, where a texel centre is sampled: ≤ 0.06 % here)."""
    cal, res = measured
    assert set(res) == set(LIGHTS)
    true = {lid: dome.light_intensity[lid] for lid in LIGHTS}
    for lid, r in res.items():
        err = r.intensity / true[lid] - 1
        assert np.all(np.abs(err) < 0.01), lid
        assert np.all(np.abs(err) <= 5 * r.sigma / true[lid] + 1e-3), lid
        assert light_colour_difference(r.intensity, true[lid]) < 0.5, lid
        assert r.n_cameras == 2
    levels = np.array([true[l].mean() for l in LIGHTS])
    assert np.allclose([res[l].relative for l in LIGHTS], levels / levels.mean(), rtol=0.01)
    assert np.allclose(res["L07"].rgb, true["L07"] / true["L07"].mean(), rtol=0.01)


def test_colour_difference_is_chromatic_only():
    """Scaling a light does not change its colour; a clearly tinted one is far."""
    assert light_colour_difference([1.0, 0.9, 0.8], [2.0, 1.8, 1.6]) == pytest.approx(0.0, abs=1e-9)
    assert light_colour_difference([1.0, 1.0, 1.0], [1.0, 1.0, 0.8]) > 3.0


def test_the_calibration_carries_the_measured_intensities(dome, measured, tmp_path):
    cal, res = measured
    new = calibration_with_radiometry(cal, res, WHITE_REFERENCE_ALBEDO, source="test")
    path = tmp_path / "cal.json"
    write_calibration(path, new)
    back = read_calibration(path)
    for lid in LIGHTS:
        assert np.allclose(back.light(lid).intensity, res[lid].intensity)  # what processing divides by
        rec = back.lights_radiometry["lights"][lid]
        assert np.allclose(rec["nominal_intensity"], cal.light(lid).intensity)
        assert rec["n_cameras"] == 2
    d = json.loads(path.read_text())
    d["lights_radiometry"]["lights"]["L99"] = d["lights_radiometry"]["lights"]["L00"]
    path.write_text(json.dumps(d))
    with pytest.raises(DataError, match=r"lights_radiometry\.lights\.L99: no such light"):
        read_calibration(path)


def test_a_light_that_does_not_switch(dome, tmp_path):
    with pytest.raises(DataError, match="light L07: no signal on the white reference .* does not switch on"):
        cal = sim_calibration(dome, dome.rig)
        light_radiometry(_frames(dome, tmp_path / "dead", dead=["L07"]), cal, WHITE_REFERENCE_ALBEDO)
    with pytest.raises(DataError, match="camera a: with every light off the white reference reads .* does not switch off"):
        _frames(dome, tmp_path / "stuck", stuck=["L15"])


def test_the_check_flags_a_drifted_light(dome, measured, tmp_path):
    """3 % less output from one light fails a 2 % limit; the others pass."""
    cal, res = measured
    ref = calibration_with_radiometry(cal, res, WHITE_REFERENCE_ALBEDO, source="test")
    now = light_radiometry(_frames(dome, tmp_path / "now", seed=5, drift={"L15": 0.97}), ref, WHITE_REFERENCE_ALBEDO)
    verdict = {d.id: d for d in light_drift(ref, now, 2.0)}
    assert not verdict["L15"].passed and np.allclose(verdict["L15"].drift_percent, -3.0, atol=0.2)
    assert verdict["L00"].passed and verdict["L07"].passed
    assert "L15: FAIL" in verdict["L15"].line()


def test_bad_white_reference_input(dome, measured, tmp_path):
    cal, _ = measured
    with pytest.raises(DataError, match="no such folder"):
        white_frames_from_folder(tmp_path / "nothing", ["a"])
    (tmp_path / "empty" / "L00").mkdir(parents=True)
    with pytest.raises(DataError, match="no frame with every light off"):
        white_frames_from_folder(tmp_path / "empty", ["a"])
    with pytest.raises(DataError, match="albedo"):
        light_radiometry({}, cal, (1.5, 1.0, 1.0))


def test_the_light_positions_uncertainty_counts(dome, measured, tmp_path):
    """A 10 mm 1σ position at 0.8 m makes the intensity uncertain by 2·10/800 = 2.5 %."""
    cal, res = measured
    import copy

    loose = copy.deepcopy(cal)
    for lc in loose.lights:
        lc.covariance = np.eye(3) * 0.01**2
    frames = _frames(dome, tmp_path / "loose", seed=2)
    out = light_radiometry(frames, loose, WHITE_REFERENCE_ALBEDO)
    for lid, r in out.items():
        d = np.linalg.norm(cal.light(lid).position)
        assert np.allclose(r.sigma / r.intensity, np.hypot(res[lid].sigma / res[lid].intensity, 2 * 0.01 / d), rtol=1e-6)
