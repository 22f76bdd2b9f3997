"""colour_matrix = "calibration": the cube takes each camera's chart fit."""

import numpy as np
import pytest

from btfkit.calibration.colour import colour_record, fit_colour, reference_colours
from btfkit.errors import ConfigError
from btfkit.processing.build import build_cube
from btfkit.processing.colour import chart_transform_of
from btfkit.processing.options import ProcessingOptions
from btfkit.store.dataset import open_dataset


def _record():
    """A root-polynomial fit of a camera that mixes its channels non-linearly."""
    ref = reference_colours()
    B = np.array([[0.6, 0.3, 0.1], [0.2, 0.7, 0.1], [0.1, 0.2, 0.7]])
    cam = np.abs(ref @ B.T) ** 1.05
    return colour_record(fit_colour(cam, method="root-polynomial 2 (Finlayson 2015)"))


def _build(dome, session, out, cal, opt):
    sc = dome.sensor_cfg
    return build_cube(open_dataset(session), cal, out, config=opt, workers=1,
                      gain_e_per_dn=sc.gain_e_per_dn, read_noise_dn=sc.read_noise_e / sc.gain_e_per_dn)


def test_the_cube_is_the_dng_cube_through_the_chart_transform(dot_cube, tmp_path):
    """The simulator's DNG transform is the identity, so the calibrated cube
    is the plain cube through each camera's chart transform."""
    dome, plain = dot_cube
    cal = dome.true_calibration()
    cal.colour = {"cameras": {c.id: _record() for c in cal.cameras}}
    cube = _build(dome, plain.attrs["source"], tmp_path / "c.zarr", cal, ProcessingOptions(colour_matrix="calibration"))
    t = chart_transform_of(cal, cal.cameras[0].id, "sRGB")
    np.testing.assert_allclose(cube.data[...], t(np.asarray(plain.data[...], np.float64)), rtol=2e-4, atol=1e-7)
    assert all("colour chart fit" in v for v in cube.attrs["colour"]["matrix_source"].values())


def test_a_camera_without_a_record_fails_before_any_work(dot_cube, tmp_path):
    dome, plain = dot_cube
    cal = dome.true_calibration()
    cal.colour = {"cameras": {cal.cameras[0].id: _record()}}
    with pytest.raises(ConfigError, match=f"no colour record for camera '{cal.cameras[1].id}'"):
        _build(dome, plain.attrs["source"], tmp_path / "c.zarr", cal, ProcessingOptions(colour_matrix="calibration"))
    assert not (tmp_path / "c.zarr").exists()
