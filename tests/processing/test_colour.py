"""Camera RGB → working space: the simulator's identity, published
transforms, DNG matrix interpolation, and files without a matrix."""

from pathlib import Path

import colour
import numpy as np
import pytest

from btfkit.errors import ConfigError, DataError
from btfkit.processing.colour import (apply_colour_matrix, camera_to_working_matrix, colour_transform_for,
                                      interpolate_colour_matrix, read_dng_colour, scene_white_xy)
from btfkit.processing.raw import decode_raw
from btfkit.rig.sim.dng import rec709_xyz_to_rgb, write_dng
from btfkit.rig.sim.sensor import SensorModel, expose

KODAK = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "raw" / "kodak_dc50.kdc"


def _sim_raw(tmp_path, sensor=None, **kw):
    s = sensor or SensorModel(width=32, height=24)
    frame = expose(np.full((s.height, s.width, 3), 0.1), 0.01, s, np.random.default_rng(0))
    return decode_raw(write_dng(tmp_path / "f.dng", frame, s, exposure_s=0.01, iso=100, **kw))


def test_simulator_is_the_identity_in_srgb(tmp_path):
    """The sim's DNG declares camera RGB = linear Rec.709: T = I to the
    DNG's 1e-6 rationals, for equal and for unequal channel sensitivities
    (the radiometric calibration does the white balance)."""
    for sens in [(4e6, 4e6, 4e6), (4e6, 3e6, 1.5e6)]:
        raw = _sim_raw(tmp_path, SensorModel(width=32, height=24, sensitivity=sens))
        T, how = colour_transform_for(raw, "sRGB")
        assert "DNG ColorMatrix" in how
        np.testing.assert_allclose(T, np.eye(3), atol=1e-5)


def test_acescg_matches_colour_science_bradford(tmp_path):
    """Rec.709 → ACEScg with Bradford equals colour-science's RGB_to_RGB
    (which implements the same chain) to 1e-5."""
    raw = _sim_raw(tmp_path)
    for cat in ("Bradford", "CAT02"):
        T, _ = colour_transform_for(raw, "ACEScg", adaptation=cat)
        ref = colour.RGB_to_RGB(np.eye(3), "sRGB", "ACEScg", chromatic_adaptation_transform=cat).T
        np.testing.assert_allclose(T, ref, atol=2e-4)  # the sRGB matrices are IEC's 4-digit rounding
        np.testing.assert_allclose(T @ np.ones(3), np.ones(3), atol=1e-12)  # white stays white
    rgb = np.random.default_rng(0).uniform(0, 1, (5, 4, 3)).astype(np.float32)
    np.testing.assert_allclose(apply_colour_matrix(rgb, T), rgb @ T.T.astype(np.float32), rtol=1e-6)


def test_two_matrices_interpolate_in_mired(tmp_path):
    """ColorMatrix1 under illuminant A, ColorMatrix2 under D65: a D65-white
    neutral recovers CM2 and D65's xy; an illuminant-A white recovers CM1;
    half-way in mired lies half-way between.  The xy → CCT step (Hernandez
    1999) is good to about ±10 K here, which moves the mired weight by at
    most 1.2e-3: the tolerance on the matrices."""
    M = rec709_xyz_to_rgb()
    cm1 = np.diag([0.6, 1.0, 1.6]) @ M  # some other camera response
    mats = [(17, cm1), (21, M)]
    d65 = colour.xy_to_XYZ(colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"])
    tol = 1.2e-3 * np.abs(cm1 - M).max()
    xy, cm = scene_white_xy(mats, M @ d65)
    np.testing.assert_allclose(cm, M, atol=tol)
    np.testing.assert_allclose(xy, [0.3127, 0.3290], atol=1e-4)
    A = colour.xy_to_XYZ(colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["A"])
    _, cm = scene_white_xy(mats, cm1 @ A)
    np.testing.assert_allclose(cm, cm1, atol=tol)
    mid = 1 / (0.5 / 2856 + 0.5 / 6504)
    np.testing.assert_allclose(interpolate_colour_matrix(mats, mid), 0.5 * (cm1 + M), atol=1e-12)
    # the tags as written to a DNG come back
    s = SensorModel(width=32, height=24)
    frame = expose(np.full((24, 32, 3), 0.1), 0.01, s, np.random.default_rng(0))
    p = write_dng(tmp_path / "c.dng", frame, s, exposure_s=0.01, iso=100, colour_matrix=cm1)
    tags = read_dng_colour(p)
    np.testing.assert_allclose(tags.matrices[0][1], cm1, atol=1e-6)
    assert tags.matrices[0][0] == 21 and np.allclose(tags.as_shot_neutral, 1)


def test_neutral_maps_to_white_for_any_camera():
    """T·(1, 1, 1) = (1, 1, 1) (neutrals keep their value) whatever the
    camera matrix and neutral."""
    rng = np.random.default_rng(4)
    for _ in range(5):
        cm = rec709_xyz_to_rgb() @ (np.eye(3) + 0.1 * rng.normal(size=(3, 3)))
        n = rng.uniform(0.3, 1.0, 3)
        for ws in ("sRGB", "ACEScg"):
            np.testing.assert_allclose(camera_to_working_matrix(cm, n, ws) @ np.ones(3), 1.0, atol=1e-10)


def test_kodak_without_matrix_needs_an_explicit_choice():
    if not KODAK.exists():
        pytest.skip(f"shared test data not found at {KODAK}")
    raw = decode_raw(KODAK)
    with pytest.raises(DataError) as e:
        colour_transform_for(raw, "sRGB")
    msg = str(e.value)
    assert str(KODAK) in msg and "no colour matrix" in msg and 'colour_matrix = "identity"' in msg
    T, how = colour_transform_for(raw, "sRGB", "identity")
    assert np.array_equal(T, np.eye(3)) and "identity" in how
    given = [[1.2, -0.1, -0.1], [-0.05, 1.1, -0.05], [0.0, -0.2, 1.2]]
    T, how = colour_transform_for(raw, "ACEScg", given)
    assert np.array_equal(T, given) and "configuration" in how


def test_bad_choices_are_config_errors(tmp_path):
    raw = _sim_raw(tmp_path)
    with pytest.raises(ConfigError, match="colour_matrix"):
        colour_transform_for(raw, "sRGB", "auto")
    with pytest.raises(ConfigError, match="colour_matrix"):
        colour_transform_for(raw, "sRGB", [[1, 0], [0, 1]])
    with pytest.raises(ConfigError, match="working_space"):
        colour_transform_for(raw, "AdobeRGB")
