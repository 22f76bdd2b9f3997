"""Rectification against the simulator: a known texel lands where it belongs."""

import numpy as np

from btfkit.processing.rectify import cfa_channel_offsets, sample_channels_at

BRIGHT = (20, 29)  # the bright texel of conftest's dot dome


def _centroid(img, centre, half=3):
    r0, c0 = centre
    win = img[r0 - half : r0 + half + 1, c0 - half : c0 + half + 1]
    bg = np.median(img)
    w = np.clip(win - bg, 0, None)
    rr, cc = np.mgrid[-half : half + 1, -half : half + 1]
    return r0 + (w * rr).sum() / w.sum(), c0 + (w * cc).sum() / w.sum()


def test_bright_texel_lands_on_its_texel_in_every_view(dot_cube):
    """The centroid of the bright texel's rectified image is at its index.

    The imaging chain (3×3 supersampled box pixel, 2×2 CFA binning, bilinear
    resampling at ≈ 2 binned pixels per texel) is symmetric about the texel,
    so the centroid is unbiased; perspective across one texel (0.5 mm at
    0.6 m) moves it by ≪ 0.01 texel.  The bound 0.1 texel is what the
    background noise allows: σ_bg·√(Σ r²)/S over the 7×7 window is
    < 0.02 texel at this exposure.  A camera pose off by one texel would
    move the centroid by ≈ 1 texel."""
    dome, cube = dot_cube
    data = np.asarray(cube.data[...])
    for v in range(cube.n_views):
        for l in range(cube.n_lights):
            img = data[v, l, :, :, 1]
            r, c = _centroid(img, BRIGHT)
            assert abs(r - BRIGHT[0]) < 0.1 and abs(c - BRIGHT[1]) < 0.1, (cube.attrs["view_ids"][v], r, c)


def test_rectified_values_match_truth(dot_cube):
    """Away from the bright texel the rectified BTF value equals ρ_d·cos θ_i
    (the dark material) within the shot + read noise of one sample
    (≈ 625 e⁻ per photosite at 10 ms: ≈ 4 % per raw pixel, less after binning)."""
    dome, cube = dot_cube
    data = np.asarray(cube.data[...])
    cos_i = cube.light_dirs[..., 2]
    truth = 0.01 * cos_i[None, :, :, :, None]
    far = np.zeros((cube.rows, cube.cols), bool)
    far[1:-1, 1:-1] = True  # the outer texels blend with the (brighter) holder
    far[BRIGHT[0] - 3 : BRIGHT[0] + 4, BRIGHT[1] - 3 : BRIGHT[1] + 4] = False
    rel = (data - truth)[:, :, far] / truth[:, :, far]
    mask = np.asarray(cube.mask[...])
    # valid, but for outer texels seen 2.3 pixels tall (the cameras at 55°) that hold no whole photosite of
    # a colour beside the brighter holder and no neighbour to take it from: unresolved
    from btfkit.store.cube import MASK_UNRESOLVED

    assert np.all(mask[:, :, 1:-1, 1:-1] == 0) and set(np.unique(mask)) <= {0, MASK_UNRESOLVED}
    # per-photosite relative noise of the dark material (shot + read); binning
    # and bilinear resampling only average it, so it bounds the spread
    sc = dome.sensor_cfg
    dimmest = min(float(dome.light_intensity[lid].min()) for lid in ("L00", "L07"))  # the lights are unequal
    electrons = 0.01 * cos_i.min() * dimmest * np.linalg.norm(dome.lights["L00"].position) ** -2 * sc.sensitivity[1] * 0.01
    sigma = np.sqrt(electrons + sc.read_noise_e**2) / electrons
    assert rel.std() < sigma
    # no bias beyond 4 standard errors of the mean
    assert abs(rel.mean()) < 4 * sigma / np.sqrt(rel.size)


def test_per_channel_cfa_sites():
    """Each channel is sampled at its own CFA site: a linear ramp in x
    rectifies to the same value in R, G and B."""
    pattern = np.array([[0, 1], [1, 2]])
    off = cfa_channel_offsets(pattern)
    np.testing.assert_allclose(off, [[0, 0], [0.5, 0.5], [1, 1]])
    h, w = 20, 30
    yy, xx = np.mgrid[0:h, 0:w]
    # binned pixel (i, j): channel c measured at full-res x = 2j + off_x
    img = np.stack([2 * xx + off[c, 0] + 3 * (2 * yy + off[c, 1]) for c in range(3)], axis=-1).astype(np.float32)
    px = np.array([[[17.3, 11.7]]])
    vals = sample_channels_at(img, px, off)
    np.testing.assert_allclose(vals[0, 0], 17.3 + 3 * 11.7, rtol=1e-5)
