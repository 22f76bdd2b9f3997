"""A neutral sample with bright and dark squares side by side: every texel
keeps its own value, and so its grey, up to the sensor's noise.

Sharp radiance steps at texel boundaries are where a rectification that
reaches past the texel shows: interpolating between pixels picks up the
neighbour, by a different amount in each channel (R, G and B sit on
different CFA lattices), and a dark texel beside a bright one turns cyan or
magenta."""

import numpy as np
import pytest

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.processing.rectify import texel_site_means
from btfkit.reflectance import LafortuneParams
from btfkit.rig.session import run_session
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.rig.sim.optics import SimScene
from btfkit.store.cube import MASK_UNRESOLVED

DARK, BRIGHT = 0.005, 0.5  # neutral ρ_d (sr⁻¹): a 100:1 step, the bright side below saturation at 10 ms
SQUARE = 8  # texels per side of a square
EXPOSURE_S = 0.01
LIGHTS = ("L00", "L07")


def _albedo(rows, cols):
    r, c = np.mgrid[0:rows, 0:cols]
    return np.where(((r // SQUARE) + (c // SQUARE)) % 2 == 0, DARK, BRIGHT)


@pytest.fixture(scope="module")
def checker(tmp_path_factory, build_dot_cube):
    dome = SimDome(default_rig(), seed=5)
    g = dome.grid
    rho_d = np.repeat(_albedo(g.rows, g.cols)[..., None], 3, axis=-1)
    dome.material = LafortuneParams(rho_d, np.zeros_like(rho_d), np.tile([-1.0, -1.0, 1.0], (g.rows, g.cols, 1, 1)),
                                    np.ones((g.rows, g.cols, 1)))
    dome.scene = SimScene(g, dome.material, dome.markers)
    tmp = tmp_path_factory.mktemp("checker")
    plan = SessionPlan(sample_id="checker", lights=list(LIGHTS),
                       exposure=ExposureConfig(mode="fixed", brackets_s=[EXPOSURE_S]))
    run_session(dome.rig, plan, tmp / "s", {c.id: SimCamera(dome, c.id) for c in dome.rig.cameras}, SimLights(dome))
    return dome, build_dot_cube(dome, tmp / "s", tmp / "c.zarr", workers=1)


def _relative_sigma(dome, cube, rho):
    """Upper bound (L, rows, cols, 3) on one photosite's relative noise: shot noise of the electrons the
    texel's radiance gives at the farthest texel–light distance, read noise, 1-DN quantisation.  A
    texel's value is a mean of photosites (or a bilinear blend of binned ones), so its noise is at most
    this."""
    sc = dome.sensor_cfg
    cos_i = np.asarray(cube.light_dirs)[..., 2]  # (L, rows, cols)
    out = []
    for k, lid in enumerate(cube.attrs["light_ids"]):
        pos = np.asarray(dome.lights[lid].position)
        d_max = np.linalg.norm(dome.grid.centres() - pos, axis=-1).max()
        radiance = rho[..., None] * cos_i[k][..., None] * np.asarray(dome.light_intensity[lid]) / d_max**2
        electrons = radiance * np.asarray(sc.sensitivity) * EXPOSURE_S
        out.append(np.sqrt(electrons + sc.read_noise_e**2 + sc.gain_e_per_dn**2 / 12) / electrons)
    return np.stack(out)


def test_every_texel_keeps_its_grey_beside_a_bright_one(checker):
    """Each channel of every valid texel, the squares' edges included, is ρ_d·cos θ_i within 5 standard
    deviations of its noise (a 100:1 step leaking a tenth of a photosite into a dark texel would be
    several times that), or the texel is masked; the three channels therefore agree as well.
    Nothing here saturates; the two cameras at 55° see a texel 2.3 pixels tall, where some texels hold no
    whole photosite of a colour: beside a step that colour comes from neighbours on the same square, and
    only a texel with none (a square's corner, the sample's edge) is masked unresolved."""
    dome, cube = checker
    data = np.asarray(cube.data[...])
    mask = np.asarray(cube.mask[...])
    rho = _albedo(cube.rows, cube.cols)
    truth = np.broadcast_to(rho[None, None, :, :, None] * np.asarray(cube.light_dirs)[None, :, :, :, 2:3], data.shape)
    sigma = _relative_sigma(dome, cube, rho)[None]
    valid = mask == 0
    # masked only as unresolved (a colour with no whole photosite in a small texel, beside a step, and no
    # neighbour to take it from), and only next to a step: never a texel whose 3 × 3 neighbourhood lies
    # inside one square and the sample
    assert set(np.unique(mask)) <= {0, MASK_UNRESOLVED}
    padded = np.pad(rho, 1, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (3, 3))
    flat = np.all(windows == rho[..., None, None], axis=(-1, -2))
    assert not (mask[:, :, flat] != 0).any()
    assert valid.mean() > 0.8
    rel = (data - truth) / truth
    # a value is a mean of photosites, or (a colour taken from a neighbour) the texel's green times the
    # neighbour's ratio of that colour to green: three such means, noise at most √3 σ
    sigma = np.sqrt(3) * sigma
    worst = np.abs(rel / sigma)[valid]
    v, l, r, c, ch = np.unravel_index(np.argmax(np.where(valid[..., None], np.abs(rel / sigma), 0)), rel.shape)
    assert worst.max() < 5, (f"view {cube.attrs['view_ids'][v]} light {cube.attrs['light_ids'][l]} texel ({r}, {c}): "
                             f"{data[v, l, r, c]} against {truth[v, l, r, c, 0]:.4g}, {worst.max():.3g} σ")
    # chroma: the channels of a texel agree as their noise allows (the grey stays grey)
    spread = (data.max(-1) - data.min(-1)) / truth[..., 0]
    assert np.all(spread[valid] < 5 * np.sqrt(2) * np.broadcast_to(sigma.max(-1), spread.shape)[valid])


def test_site_means_take_only_photosites_wholly_inside():
    """Two texels side by side, a step between them that falls inside a column of pixels: that column's
    photosites belong to neither texel, so each texel's channels read its own side only; a texel with
    no whole photosite of a channel reports a count of 0 (and NaN)."""
    pattern = np.array([[0, 1], [1, 2]])  # RGGB
    h, w = 4, 8  # binned: full resolution 8 × 16
    full = np.where(np.arange(2 * w) < 7, 1.0, 100.0)[None, :].repeat(2 * h, 0)  # pixel 7 straddles: 1 | 100
    full[:, 7] = 50.0
    planes = np.stack([full[a::2, b::2] for a in range(2) for b in range(2)], axis=-1)
    texel = np.full((2 * h, 2 * w), -1)
    texel[:, :7] = 0  # texel 0: pixels 0..6
    texel[:, 8:] = 1  # texel 1: pixels 8..15; pixel 7 crosses the boundary
    texel[:, 15] = -1
    values, counts, (flag,) = texel_site_means(planes, pattern, texel, (1, 2), [np.zeros((h, w), bool)])
    np.testing.assert_array_equal(values[0, 0], [1, 1, 1])
    np.testing.assert_array_equal(values[0, 1], [100, 100, 100])
    # R at even columns, B at odd ones, G at both (per row parity)
    # texel 0 (columns 0..6, 8 rows): R at even rows and columns 4 × 4, G 4 × 3 + 4 × 4, B 4 × 3;
    # texel 1 (columns 8..14) the same
    np.testing.assert_array_equal(counts[0, 0], [16, 28, 12])
    np.testing.assert_array_equal(counts[0, 1], [16, 28, 12])
    assert not flag.any()
    lone = np.full((2 * h, 2 * w), -1)
    lone[0, 0] = 0  # a texel holding one R photosite only
    values, counts, _ = texel_site_means(planes, pattern, lone, (1, 1))
    assert counts[0, 0].tolist() == [1, 0, 0] and values[0, 0, 0] == 1 and np.isnan(values[0, 0, 1:]).all()
