"""Colour from a chart: the simulated chart is rendered from spectra
(reflectance × LED spectrum × measured camera sensitivities, photon and read
noise); the calibration must find it, sample it, and fit a transform to
colour-science's reference values of the same chart."""

from __future__ import annotations

import json

import colour
import numpy as np
import pytest

from btfkit.calibration import colour as cc
from btfkit.errors import ConfigError, DataError
from btfkit.geometry.colour_chart import ColourChartLayout
from btfkit.pipeline import load_rig
from btfkit.processing.colour import chart_transform_of
from btfkit.processing.raw import decode_raw
from btfkit.rig.sim import spectral as sp
from btfkit.rig.sim.dome import SimDome
from btfkit.store.calibration import read_calibration, write_calibration

LAYOUT = ColourChartLayout()


@pytest.fixture(scope="module")
def dome():
    return SimDome(load_rig(None))


def _shot(dome, tmp_path, name="chart.dng", **kw):
    shot = sp.chart_shots(dome, "L00", ["cam0"], supersample=1, **kw)["cam0"]
    p = tmp_path / name
    p.write_bytes(shot.dng)
    return p, shot


@pytest.fixture(scope="module")
def sampled(dome, tmp_path_factory):
    p, shot = _shot(dome, tmp_path_factory.mktemp("chart"))
    raw = decode_raw(p, saturation_fraction=0.98)
    H, how = cc.locate_chart(raw.rgb, LAYOUT, source="cam0")
    s = cc.sample_patches(raw.rgb, raw.saturated, raw.white_dn, raw.exposure_s, H, LAYOUT, cc.patch_names())
    return s, shot, raw, p


def _sample(path):
    raw = decode_raw(path, saturation_fraction=0.98)
    H, _ = cc.locate_chart(raw.rgb, LAYOUT, source=str(path))
    return cc.sample_patches(raw.rgb, raw.saturated, raw.white_dn, raw.exposure_s, H, LAYOUT, source=str(path))


def test_the_simulated_chart_is_the_reference_chart():
    """colour-science's reference values (xyY, D50) are the colorimetry of
    the reflectances the simulator renders: integrated under D50 with the
    CIE 1931 observer they agree to a small fraction of the 1.5 target."""
    shape = sp.SPECTRAL_SHAPE
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    d50 = colour.SDS_ILLUMINANTS["D50"].copy().align(shape)
    xyz = np.array([colour.sd_to_XYZ(colour.SpectralDistribution(r, shape.wavelengths), cmfs, d50, method="Integration") / 100
                    for r in sp.chart_reflectances()])
    chart = colour.CCS_COLOURCHECKERS[cc.DEFAULT_REFERENCE]
    ref = colour.xyY_to_XYZ(np.array(list(chart.data.values())))
    de = colour.delta_E(colour.XYZ_to_Lab(xyz, chart.illuminant), colour.XYZ_to_Lab(ref, chart.illuminant),
                        method="CIE 2000")
    assert de.max() < 0.3


def test_patch_samples_match_the_spectral_ground_truth(sampled, dome):
    """The sampled patch means, normalised by the true calibration, are the
    noise-free spectral responses (ground truth) to within 4 σ of the mean."""
    s, shot, raw, _ = sampled
    cal = dome.true_calibration()
    cam, lc = cal.camera("cam0"), cal.light("L00")
    got = cc.normalise_samples(s, cam.camera, cam.radiometric, lc.position, lc.intensity)
    scale = got / s.rgb  # the same per-patch normalisation applies to the noise
    truth = shot.patch_truth / lc.intensity
    np.testing.assert_array_less(np.abs(got - truth), 4 * s.sd * scale + 1e-12)
    assert s.pixels.min() > 100


def test_fit_on_the_simulator_meets_the_target(sampled, dome):
    s, _, _, _ = sampled
    cal = dome.true_calibration()
    cam, lc = cal.camera("cam0"), cal.light("L00")
    fit = cc.fit_colour(cc.normalise_samples(s, cam.camera, cam.radiometric, lc.position, lc.intensity))
    assert [x.candidate for x in fit.scores] == list(cc.METHODS)
    assert np.median(fit.chosen.held_out) <= 1.5
    assert fit.chosen.candidate.scale_invariant
    invariant = [x for x in fit.scores if x.candidate.scale_invariant]
    assert fit.chosen.held_out.mean() == min(x.held_out.mean() for x in invariant)
    # a neutral keeps its value: the white-balanced (1, 1, 1) has Y = 1 after the scaled ccm
    t = chart_transform_of(_with_record(cal, fit), "cam0", "sRGB")
    white = colour.RGB_to_XYZ(t(np.ones(3) / fit.chosen.white_balance), colour.RGB_COLOURSPACES["sRGB"],
                              colour.RGB_COLOURSPACES["sRGB"].whitepoint, chromatic_adaptation_transform=None)
    assert abs(white[1] - 1) < 1e-6


def test_held_out_patches_of_a_subset_fit(sampled, dome):
    """All but one patch kept: the held-out error is the leave-one-out score;
    a Luther camera is predicted exactly from 8 patches; a subset without a
    neutral, or keeping every patch, is refused."""
    s, _, _, _ = sampled
    cal = dome.true_calibration()
    cam = cc.normalise_samples(s, cal.camera("cam0").camera, cal.camera("cam0").radiometric)
    fit = cc.fit_colour(cam)
    for k in (0, 5, 20):
        keep = np.arange(24) != k
        got = cc.held_out_errors(cam, keep, fit.chosen.candidate)
        assert got.shape == (1,) and got[0] == pytest.approx(fit.chosen.held_out[k], rel=1e-9, abs=1e-12)
    ref = cc.reference_colours()
    luther = 5.0 * ref @ np.array([[0.6, 0.3, 0.1], [0.2, 0.7, 0.1], [0.1, 0.2, 0.7]]).T
    keep = np.isin(np.arange(24), [0, 2, 5, 9, 13, 18, 20, 23])
    assert cc.held_out_errors(luther, keep, cc.METHODS[0]).max() < 1e-6
    with pytest.raises(DataError, match="neutral"):
        cc.held_out_errors(cam, np.arange(24) < 18, cc.METHODS[0])
    with pytest.raises(DataError, match="leave at least one"):
        cc.held_out_errors(cam, np.ones(24, bool), cc.METHODS[0])


def _with_record(cal, fit):
    cal.colour = {"cameras": {"cam0": cc.colour_record(fit, light="L00")}}
    return cal


def test_a_camera_that_meets_the_luther_condition_is_recovered_exactly():
    """Camera RGB that is a linear map B of the reference (channels that
    mix, at some exposure) is undone exactly by the 3×3 fit, held out too."""
    ref = cc.reference_colours()
    B = np.array([[0.6, 0.3, 0.1], [0.2, 0.7, 0.1], [0.1, 0.2, 0.7]]) * [[1.4], [1.0], [0.6]]
    cam = 37.0 * ref @ B.T
    fit = cc.fit_colour(cam, method="3×3 (Cheung 2004, 3 terms)")
    assert fit.chosen.held_out.max() < 1e-6
    np.testing.assert_allclose(fit.corrected(), ref, atol=1e-10)


def test_processing_applies_the_record_as_fitted_and_commutes_with_exposure(sampled, dome):
    s, _, _, _ = sampled
    cal = dome.true_calibration()
    fit = cc.fit_colour(s.rgb)
    t = chart_transform_of(_with_record(cal, fit), "cam0", "sRGB")
    np.testing.assert_allclose(t(s.rgb), fit.corrected() / fit.chart_scale, rtol=1e-5)
    np.testing.assert_allclose(t(1e-3 * s.rgb), 1e-3 * t(s.rgb), rtol=1e-5)


def test_corners_given_sample_like_the_markers(sampled, dome):
    s, _, raw, _ = sampled
    H, _ = cc.locate_chart(raw.rgb, LAYOUT, source="cam0")
    import cv2

    corners = cv2.perspectiveTransform(LAYOUT.area_corners().reshape(-1, 1, 2), H).reshape(4, 2)
    H2, how = cc.locate_chart(raw.rgb, LAYOUT, corners)
    s2 = cc.sample_patches(raw.rgb, raw.saturated, raw.white_dn, raw.exposure_s, H2, LAYOUT)
    assert "corners" in how
    np.testing.assert_allclose(s2.rgb, s.rgb, rtol=1e-9)


def test_a_chart_partly_out_of_frame_is_refused(dome, tmp_path):
    p, _ = _shot(dome, tmp_path, centre=(0.03, 0.0))
    with pytest.raises(DataError, match=r"outside the frame|markers"):
        _sample(p)


def test_a_saturated_patch_is_refused(dome, tmp_path, sampled):
    _, shot, _, _ = sampled
    p, _ = _shot(dome, tmp_path, exposure_s=2.5 * shot.exposure_s)
    with pytest.raises(DataError, match=r"patch 19 \(white 9.5 .*\) is saturated.*lower the exposure"):
        _sample(p)


def test_a_dark_patch_is_refused(dome, tmp_path, sampled):
    _, shot, _, _ = sampled
    p, _ = _shot(dome, tmp_path, exposure_s=0.05 * shot.exposure_s)
    with pytest.raises(DataError, match=r"patch 1 \(dark skin\) is too dark .*0\.5 %\): raise the exposure"):
        _sample(p)


def test_processing_refuses_a_missing_or_unusable_record(sampled, dome):
    cal = dome.true_calibration()
    with pytest.raises(ConfigError, match="no colour record for camera 'cam0'.*calibrate colour"):
        chart_transform_of(cal, "cam0", "sRGB")
    fit = cc.fit_colour(sampled[0].rgb, method="auto")
    rec = cc.colour_record(fit)
    cal.colour = {"cameras": {"cam0": rec}}
    with pytest.raises(ConfigError, match="fitted for sRGB, processing.working_space is ACEScg"):
        chart_transform_of(cal, "cam0", "ACEScg")
    poly = next(x for x in fit.scores if x.candidate.label == "Vandermonde 2")
    cal.colour["cameras"]["cam0"] = {**rec, "method": "Vandermonde", "settings": {"degree": 2}, "label": "Vandermonde 2",
                                     "ccm": poly.ccm.tolist()}
    with pytest.raises(ConfigError, match="does not commute with exposure"):
        chart_transform_of(cal, "cam0", "sRGB")


def test_the_colour_section_round_trips_and_is_checked(tmp_path, dome, sampled):
    cal = dome.true_calibration()
    cal.colour = {"cameras": {"cam0": cc.colour_record(cc.fit_colour(sampled[0].rgb))}}
    p = tmp_path / "cal.json"
    write_calibration(p, cal)
    back = read_calibration(p)
    assert back.colour == json.loads(json.dumps(cal.colour))
    d = json.loads(p.read_text())
    d["colour"]["cameras"]["cam0"]["white_balance"] = [1.0, 0.0, 1.0]
    p.write_text(json.dumps(d))
    with pytest.raises(DataError, match=r"colour.cameras.cam0.white_balance: every entry must be > 0"):
        read_calibration(p)


def test_cli_sim_prints_every_method_and_writes_the_section(tmp_path, capsys):
    from btfkit.cli.main import main

    out = tmp_path / "cal.json"
    rc = main(["--quiet", "calibrate", "colour", "--sim", "--cameras", "cam0", "--out", str(out), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    rec = doc["cameras"]["cam0"]
    assert len(rec["methods"]) == len(cc.METHODS)
    assert rec["delta_e_2000"]["median"] <= 1.5
    assert read_calibration(out).colour["cameras"]["cam0"]["label"] == rec["label"]
    assert (tmp_path / "cal.colour-cam0.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_refuses_a_saturated_chart_in_one_line(tmp_path, dome, sampled, capsys):
    from btfkit.cli.main import main

    _, shot, _, _ = sampled
    p, _ = _shot(dome, tmp_path, exposure_s=2.5 * shot.exposure_s)
    cal = tmp_path / "in.json"
    write_calibration(cal, dome.true_calibration())
    out = tmp_path / "out.json"
    rc = main(["--quiet", "calibrate", "colour", str(p), "--camera", "cam0", "--calibration", str(cal), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and not out.exists()
    assert len(err.splitlines()) == 1 and "saturated" in err and str(p) in err
