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


def test_a_measured_camera_cube_is_closer_to_the_truth_with_the_chart(tmp_path):
    """The dome behind the D5100's spectral sensitivities, a sample of 36
    diffuse colours, the nominal calibration: the cube processed with the
    chart's transform (fitted on the spectrally rendered chart) is closer
    to the material's colours than with the DNG's matrices, which take the
    camera's unbalanced raw as white-balanced."""
    from btfkit.calibration.colour import delta_e_2000, locate_chart, normalise_samples, sample_patches
    from btfkit.config import ExposureConfig, SessionPlan, default_rig
    from btfkit.geometry.colour_chart import ColourChartLayout
    from btfkit.processing.raw import decode_raw
    from btfkit.reflectance import LafortuneParams
    from btfkit.rig.session import run_session
    from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
    from btfkit.rig.sim.optics import SimScene
    from btfkit.rig.sim.spectral import chart_shots

    rig = default_rig()
    rig = rig.model_copy(update={"sim": rig.sim.model_copy(update={"spectral_camera": "Nikon 5100 (NPL)", "supersample": 1})})
    dome = SimDome(rig, seed=3)
    g = dome.grid
    rho = np.repeat(np.repeat(np.random.default_rng(1).uniform(0.03, 0.8, (6, 6, 3)), 8, 0), 8, 1)
    dome.material = LafortuneParams(rho, np.zeros_like(rho), np.tile([-1.0, -1.0, 1.0], (g.rows, g.cols, 1, 1)),
                                    np.ones((g.rows, g.cols, 1)))
    dome.scene = SimScene(g, dome.material, dome.markers)
    plan = SessionPlan(sample_id="colours", cameras=["cam0"], lights=["L00", "L05"],
                       exposure=ExposureConfig(mode="fixed", brackets_s=[0.003]))
    run_session(rig, plan, tmp_path / "s", {"cam0": SimCamera(dome, "cam0")}, SimLights(dome))
    cal = dome.true_calibration()
    shot = chart_shots(dome, "L00", ["cam0"])["cam0"]
    (tmp_path / "chart.dng").write_bytes(shot.dng)
    raw = decode_raw(tmp_path / "chart.dng", saturation_fraction=0.98)
    lay = ColourChartLayout()
    s = sample_patches(raw.rgb, raw.saturated, raw.white_dn, raw.exposure_s, locate_chart(raw.rgb, lay)[0], lay)
    cam, light = cal.camera("cam0"), cal.light("L00")
    cal.colour = {"cameras": {"cam0": colour_record(fit_colour(
        normalise_samples(s, cam.camera, cam.radiometric, light.position, light.intensity)))}}
    inner = np.zeros((g.rows, g.cols), bool)
    for a in range(6):
        inner[a * 8 + 2:a * 8 + 6] |= np.tile(np.r_[np.zeros(2), np.ones(4), np.zeros(2)], 6).astype(bool)[None]
    median = {}
    for choice in ("dng", "calibration"):
        cube = _build(dome, tmp_path / "s", tmp_path / f"{choice}.zarr", cal, ProcessingOptions(colour_matrix=choice))
        data, mask = np.asarray(cube.data[...], np.float64), np.asarray(cube.mask[...])
        errs = []
        for li, lid in enumerate(plan.lights):
            cos = g.directions_to(cal.light(lid).position)[0][..., 2:3]
            sel = inner & (mask[0, li] == 0)
            errs.append(delta_e_2000(data[0, li][sel] / cos[sel], rho[sel]))  # f_r = ρ_d (sr⁻¹)
        median[choice] = float(np.median(np.concatenate(errs)))
    assert median["calibration"] < median["dng"], median
