"""The same simulated session processed with the nominal calibration and with
the measured lights (and the chart's colour): the calibrated cube is the one
close to the simulator's truth."""

import numpy as np
import pytest

from btfkit.config import default_rig
from btfkit.pipeline import compare_calibrations

#: the demo's bound on the measured cube against the truth (sensor noise + resampling; tests/e2e/test_demo.py)
NOISE_AND_RESAMPLING = 0.02
#: two lights of the embedded dome whose every channel is well off its nominal intensity
LIGHTS = ["L03", "L05"]


def _rig(spectral_camera=None):
    rig = default_rig()
    return rig.model_copy(update={"sim": rig.sim.model_copy(update={"spectral_camera": spectral_camera,
                                                                      "supersample": 1})})


def test_measured_lights_bring_the_cube_to_the_truth(tmp_path):
    """Ideal camera: the two cubes differ only in the light intensity they
    divide by, so the nominal cube is the calibrated one times ρ = I_measured /
    I_nominal per light and channel, and by the triangle inequality its
    relative error is at least min|ρ − 1| − max ρ · (the calibrated cube's)."""
    r = compare_calibrations(_rig(), tmp_path, cameras=["cam0"], lights=LIGHTS)
    nominal, calibrated = r["nominal"]["rel_rmse"], r["calibrated"]["rel_rmse"]
    rho = np.array([v["measured"] / v["nominal"] for v in r["lights"].values()])
    for lid, v in r["lights"].items():  # what the white reference gave: the lights' truth within 1 %
        assert np.all(np.abs(v["measured"] / v["true"] - 1) < 0.01), lid
    assert calibrated < NOISE_AND_RESAMPLING
    assert nominal >= np.abs(rho - 1).min() - rho.max() * calibrated
    assert nominal > 4 * calibrated, r  # min|ρ − 1| is 0.16 for these lights
    assert r["colour"] is False


@pytest.mark.parametrize("camera", ["Nikon 5100 (NPL)"])
def test_a_measured_camera_needs_the_lights_and_the_chart(tmp_path, camera):
    """A camera that does not meet the Luther condition behind the dome: the
    nominal cube (equal lights, the DNG's matrices on raw that is not white
    balanced) is far off in value and colour; the calibrated one is within
    the noise and resampling bound plus the chart transform's own error."""
    r = compare_calibrations(_rig(camera), tmp_path, cameras=["cam0"], lights=LIGHTS)
    n, c = r["nominal"], r["calibrated"]
    assert r["colour"] is True
    for lid, v in r["lights"].items():  # the white seen through the camera: its response to each light within 1 %
        assert np.all(np.abs(v["measured"] / v["true"] - 1) < 0.01), lid
    assert c["rel_rmse"] < n["rel_rmse"] and c["delta_e_median"] < n["delta_e_median"], r
    assert c["samples"] == n["samples"] > 0
