"""The spectral chart simulation against its physics."""

from __future__ import annotations

import colour
import numpy as np
import pytest

from btfkit.geometry.colour_chart import ColourChartLayout
from btfkit.pipeline import load_rig
from btfkit.processing.colour import read_dng_colour
from btfkit.rig.sim import spectral as sp
from btfkit.rig.sim.dome import SimDome


@pytest.fixture(scope="module")
def dome():
    return SimDome(load_rig(None))


def test_an_untinted_light_has_the_base_spectrum_at_unit_luminance():
    light = sp.light_spectrum((2.0, 2.0, 2.0))
    shape = sp.SPECTRAL_SHAPE
    base = colour.SDS_ILLUMINANTS[sp.LIGHT_SPECTRUM].copy().align(shape).values
    ybar = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape).values[:, 1]
    # the Mallett–Yuksel basis adds up to 1 to 1e-5 at every wavelength
    np.testing.assert_allclose(light, 2.0 * base / (base @ ybar * shape.interval), rtol=2e-5)
    assert abs(light @ ybar * shape.interval - 2.0) < 1e-4
    red = sp.light_spectrum((1.2, 1.0, 0.8))
    i450, i650 = (np.searchsorted(shape.wavelengths, w) for w in (450, 650))
    assert red[i650] / red[i450] > 1.3 * light[i650] / light[i450]  # more red, less blue


def test_green_sees_white_as_the_rgb_simulator_does():
    cam = sp.SpectralCamera()
    white = cam.response(sp.light_spectrum((1, 1, 1)))
    assert abs(white[1] - 1.0) < 1e-12
    assert white[0] < 1 and white[2] < 1  # the measured camera's raw white is not neutral


def test_a_patch_pixel_is_the_reflection_equation(dome):
    """Noise-free radiance at the centre pixel of each patch (cam0 looks
    straight down) = the patch's spectral response · cos θ_i / (π d²)."""
    cam = dome.cameras["cam0"]
    lay = ColourChartLayout()
    scene = sp.ChartScene(lay, sp.SIM_CHART_PITCH_M, dome.markers)
    spec = sp.SpectralCamera()
    light = sp.light_spectrum((1, 1, 1))
    lp = np.array(dome.lights["L00"].position, float)
    rad = sp.render_chart(scene, cam, spec, lp, light, supersample=1)
    centres = np.c_[lay.patch_centres() * sp.SIM_CHART_PITCH_M, np.zeros(24)]
    px = cam.project(centres)
    truth = sp.patch_responses(spec, light)
    for k, (x, y) in enumerate(px):
        i, j = int(round(y)), int(round(x))
        # the pixel's own centre, not the patch centre: the irradiance there
        p, _ = cam.intersect_plane_z0(np.array([[j, i]], float))
        v = lp - p[0]
        d = np.linalg.norm(v)
        expect = truth[k] * (v[2] / d) / (np.pi * d**2)
        np.testing.assert_allclose(rad[i, j], expect, rtol=1e-5)  # float32 radiance


def test_the_dng_carries_the_cameras_white_and_a_spectral_matrix(dome):
    shot = sp.chart_shots(dome, "L00", ["cam0"], supersample=1)["cam0"]
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "c.dng"
        p.write_bytes(shot.dng)
        tags = read_dng_colour(p)
    spec = sp.SpectralCamera()
    white = spec.response(sp.light_spectrum(dome.light_intensity["L00"]))
    np.testing.assert_allclose(tags.as_shot_neutral, white / white.max(), atol=1e-6)  # 6-digit rationals
    cm = tags.matrices[0][1]
    assert not np.allclose(cm, np.eye(3), atol=0.05)


@pytest.mark.parametrize("tint", [(1.0, 1.0, 1.0), (1.15, 1.0, 0.8)])
def test_the_dome_and_the_chart_see_through_the_same_camera(tint):
    """A white surface seen through the RGB scene's tensor and through the
    spectra directly gives the same camera response (the Mallett–Yuksel
    basis adds up to 1, so white upsamples to a flat reflectance)."""
    cam = sp.SpectralCamera()
    via_rgb = sp.camera_radiance(np.ones(3), tint, sp.rgb_camera_tensor(cam))
    direct = cam.response(sp.light_spectrum(tint))
    np.testing.assert_allclose(via_rgb, direct, rtol=5e-5)


def test_a_spectral_dome_writes_the_cameras_raw_colour(tmp_path):
    rig = load_rig(None)
    rig = rig.model_copy(update={"sim": rig.sim.model_copy(update={"spectral_camera": "Nikon 5100 (NPL)",
                                                                   "supersample": 1})})
    dome = SimDome(rig)
    dome.light_on = "L00"
    p = tmp_path / "f.dng"
    p.write_bytes(dome.capture_dng("cam0", 0.002))
    cm, neutral = sp.dng_colour(dome.spectral)
    tags = read_dng_colour(p)
    np.testing.assert_allclose(tags.as_shot_neutral, neutral, atol=1e-6)
    np.testing.assert_allclose(tags.matrices[0][1], cm, atol=1e-6)
