"""Cube building end to end from simulated DNGs: streaming and parallel
runs agree, the colour step is the identity for the simulator, and
resampling onto Bonn 81 keeps the values."""

import numpy as np

from btfkit.geometry import bonn81
from btfkit.processing.options import ProcessingOptions
from btfkit.store.cube import MASK_UNSAMPLED



def test_parallel_streaming_build_equals_the_serial_one(dot_cube, build_dot_cube, tmp_path):
    """Two workers, results out of order, a staging block of one tile: the
    cube is bit for bit the serial one, and progress reaches its total."""
    dome, serial = dot_cube
    seen = []
    opt = ProcessingOptions(memory_bytes=1, tile=8)
    cube = build_dot_cube(dome, serial.attrs["source"], tmp_path / "p.zarr", config=opt, workers=2,
                     progress=lambda d, t: seen.append((d, t)))
    np.testing.assert_array_equal(cube.data[...], serial.data[...])
    np.testing.assert_array_equal(cube.mask[...], serial.mask[...])
    np.testing.assert_array_equal(cube.view_dirs, serial.view_dirs)
    assert cube.tile == 8 and seen[-1][0] == seen[-1][1] and len(seen) > 10
    assert all("DNG ColorMatrix" in v for v in cube.attrs["colour"]["matrix_source"].values())


def test_acescg_cube_is_the_srgb_cube_times_the_matrix(dot_cube, build_dot_cube, tmp_path):
    import colour

    dome, srgb = dot_cube
    cube = build_dot_cube(dome, srgb.attrs["source"], tmp_path / "a.zarr", config=ProcessingOptions(working_space="ACEScg"), workers=1)
    M = colour.RGB_to_RGB(np.eye(3), "sRGB", "ACEScg", chromatic_adaptation_transform="Bradford").T
    np.testing.assert_allclose(cube.data[...], np.asarray(srgb.data[...]) @ M.T.astype(np.float32), rtol=2e-4, atol=1e-7)
    assert cube.attrs["working_space"] == "ACEScg"


def test_resampled_onto_bonn81(dot_cube, build_dot_cube, tmp_path):
    """Nearest within 10°: the Bonn 81 directions near a camera and a light
    take its values (the dark diffuse material is view-independent, so
    they equal ρ_d·cos θ_i of the measured light within the noise); all
    others are masked unsampled."""
    dome, measured = dot_cube
    opt = ProcessingOptions(resample_to="bonn81", resample_interpolation="nearest", resample_max_angle_deg=10.0)
    cube = build_dot_cube(dome, measured.attrs["source"], tmp_path / "b.zarr", config=opt, workers=1)
    assert cube.shape[:2] == (81, 81)
    t = bonn81().vectors
    cams = np.array([c.camera.centre / np.linalg.norm(c.camera.centre) for c in dome.true_calibration().cameras])
    lts = np.array([np.asarray(dome.lights[l].position) / np.linalg.norm(dome.lights[l].position) for l in ("L00", "L07")])
    near_v = (t @ cams.T).max(axis=1) >= np.cos(np.deg2rad(10))
    near_l = (t @ lts.T).max(axis=1) >= np.cos(np.deg2rad(10))
    mask = np.asarray(cube.mask[...])
    unsampled = (mask & MASK_UNSAMPLED) > 0
    expect = ~(near_v[:, None] & near_l[None, :])
    assert np.array_equal(unsampled.all(axis=(2, 3)), expect) and not unsampled[~expect].any()
    data = np.asarray(cube.data[...])
    src = np.asarray(measured.data[...])
    for i in np.flatnonzero(near_v):
        for j in np.flatnonzero(near_l):
            a = int(np.argmax(cams @ t[i]))
            b = int(np.argmax(lts @ t[j]))
            np.testing.assert_array_equal(data[i, j], src[a, b])
    np.testing.assert_allclose(cube.view_dirs[:, 0, 0], t.astype(np.float32))
    assert cube.attrs["resampled"]["interpolation"] == "nearest"


def test_grid_with_more_texels_than_cv2_remap_takes(dot_session):
    """cv2.remap refuses maps of 32767 pixels or more a side; a 182² grid
    (33124 texels, as a 256² one) is sampled in bands and gives, texel for
    texel, what the 180² grid (32400, one call) of the same pitch gives: its
    centres are the inner ones of the larger grid."""
    import dataclasses

    from btfkit.geometry import SampleGrid
    from btfkit.processing.build import PairJob, process_pair
    from btfkit.store.dataset import open_dataset

    dome, session = dot_session
    ds = open_dataset(session)
    cal = dome.true_calibration()
    sc = dome.sensor_cfg
    cam = cal.cameras[0].id
    frames = ds.frames_for(cam, "L00")
    pitch = cal.grid.width / 182

    def pair(n):
        c = dataclasses.replace(cal, grid=SampleGrid(n, n, pitch))
        return process_pair(PairJob(0, 0, [str(ds.frame_path(f)) for f in frames], [f.exposure_s for f in frames], c,
                                    cam, "L00", sc.gain_e_per_dn, sc.read_noise_e / sc.gain_e_per_dn))

    big, small = pair(182), pair(180)
    assert big.values.shape == (182, 182, 3)
    np.testing.assert_array_equal(big.values[1:-1, 1:-1], small.values)
    # texels of a pixel or so hold no whole photosite of some colour: the small grid's outer ring has no
    # neighbour outside to tell a step by, so it may be masked unresolved where the large grid's is not
    from btfkit.store.cube import MASK_UNRESOLVED

    ring = np.ones(small.mask.shape, bool)
    ring[1:-1, 1:-1] = False
    keep = np.where(ring, np.uint8(~MASK_UNRESOLVED & 0xFF), np.uint8(0xFF))
    np.testing.assert_array_equal(big.mask[1:-1, 1:-1] & keep, small.mask & keep)
    assert (small.mask == 0).mean() > 0.5  # the comparison is over measured texels
