"""The renderer: geometry against PinholeCamera.project, radiometry against
I/d²·btf_value, and the extremes."""

import cv2
import numpy as np
import pytest
from scipy import ndimage

from btfkit.geometry import PinholeCamera, SampleGrid, look_at, spherical_to_vector
from btfkit.reflectance import LafortuneParams, btf_value
from btfkit.rig.sim.markers import MARKER_WHITE, default_marker_layout, marker_albedo
from btfkit.rig.sim.material import default_material, material_region_interior
from btfkit.rig.sim.optics import (
    SimScene,
    camera_footprint,
    render_radiance,
    texel_directions,
    texel_irradiance_normal,
)

GRID = SampleGrid(48, 48, 0.5e-3)
WHITE = np.ones(3)


def camera_at(theta_deg, phi_deg, distance=0.6, width=320, height=240, focal=2400.0, dist=(-0.04, 0.02, 5e-4, -3e-4, 0)):
    eye = distance * spherical_to_vector(np.deg2rad(theta_deg), np.deg2rad(phi_deg))
    up = (0.0, 1.0, 0.0) if theta_deg == 0 else (0.0, 0.0, 1.0)
    R, t = look_at(eye, (0.0, 0.0, 0.0), up)
    K = [[focal, 0, (width - 1) / 2 + 0.7], [0, focal, (height - 1) / 2 - 0.4], [0, 0, 1]]
    return PinholeCamera(K, dist, R, t, width, height)


def light_at(theta_deg, phi_deg, distance=0.8):
    return distance * spherical_to_vector(np.deg2rad(theta_deg), np.deg2rad(phi_deg))


@pytest.fixture(scope="module")
def scene():
    material, _ = default_material(GRID, seed=0)
    return SimScene(GRID, material, default_marker_layout(GRID))


@pytest.fixture(scope="module")
def uniform_scene():
    """A white Lambertian sample: a clean edge against the grey holder."""
    shape = (GRID.rows, GRID.cols)
    material = LafortuneParams(
        np.full(shape + (3,), 0.8 / np.pi), np.zeros(shape + (3,)),
        np.tile([-1.0, -1.0, 1.0], shape + (1, 1)), np.ones(shape + (1,)),
    )
    return SimScene(GRID, material, default_marker_layout(GRID))


# ---------------------------------------------------------------- geometry


def test_aruco_finds_every_marker_where_project_puts_it(scene):
    """ArUco with sub-pixel refinement finds all ids, upright and in corner
    order, at the pixel where ``project`` puts each corner (< 1 px; a wrong
    corner order or a mirrored print is off by a marker side, ~40 px here).
    cornerSubPix on an anti-aliased, perspective-skewed corner is biased by
    up to ~½ px for 40 px markers, independently of the supersampling (the
    gradients near the apex are normal to neither edge), so the geometry
    itself is held to the rendering's resolution by the edge tests below.
    The bias averages out over the 32 corners: their mean offset stays under
    0.1 px, which a half-pixel convention error would break."""
    cam = camera_at(30, 20, width=480, height=360, focal=3600.0)
    fp = camera_footprint(scene, cam)
    g = render_radiance(scene, fp, light_at(20, 45), WHITE).mean(axis=-1)
    white = np.percentile(g[g > 0], 99.0)
    img = np.clip(g / white * 220, 0, 255).astype(np.uint8)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and sorted(ids.ravel().tolist()) == list(range(8))
    lay = scene.markers
    err = np.array([c.reshape(4, 2) - cam.project(lay.corners[int(i)]) for c, i in zip(corners, ids.ravel())])
    assert np.abs(err).max() < 1.0
    assert np.all(np.abs(err.reshape(-1, 2).mean(axis=0)) < 0.1)


def edge_offsets(img, cam, a, b, fractions, half_width):
    """Signed distance (pixels, along the image normal) from the projected
    edge a→b to where the image crosses the mean of its levels on either side,
    at the given fractions along the edge."""
    pa, pb = cam.project(a), cam.project(b)
    d = (pb - pa) / np.linalg.norm(pb - pa)
    normal = np.array([-d[1], d[0]])
    s = np.arange(-half_width, half_width + 1e-9, 0.02)
    out = []
    for p in cam.project(a[None] + fractions[:, None] * (b - a)[None]):
        q = p[None] + s[:, None] * normal[None]
        profile = ndimage.map_coordinates(img, [q[:, 1], q[:, 0]], order=1)
        level = 0.5 * (profile[0] + profile[-1])
        k = np.nonzero(np.diff(np.sign(profile - level)))[0]
        assert k.size, "no edge near the projected one"
        k = k[np.argmin(np.abs(s[k]))]
        out.append(s[k] + (level - profile[k]) / (profile[k + 1] - profile[k]) * (s[k + 1] - s[k]))
    return np.array(out)


# With S×S sub-pixel samples a pixel's coverage of an edge is quantised, which
# moves a mid-level crossing by up to 1/(2S) pixel; bilinear interpolation of
# an exactly box-filtered step moves it by at most 0.086 px over all edge
# angles and offsets (computed for this test: 64×64 sub-samples per pixel).
def edge_tolerance(supersample):
    return 1.0 / (2 * supersample) + 0.09


@pytest.mark.parametrize("theta, phi", [(0, 0), (40, 120), (60, 250)])
def test_sample_and_marker_edges_where_project_puts_them(uniform_scene, theta, phi):
    cam = camera_at(theta, phi)
    fp = camera_footprint(uniform_scene, cam)
    img = render_radiance(uniform_scene, fp, light_at(10, 30), WHITE).mean(axis=-1).astype(np.float64)
    w, h = GRID.width / 2, GRID.height / 2
    sample = np.array([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]])
    f = np.linspace(0.1, 0.9, 9)
    for i in range(4):
        off = edge_offsets(img, cam, sample[i], sample[(i + 1) % 4], f, half_width=2.0)
        assert np.abs(off).max() < edge_tolerance(3)
    for c in uniform_scene.markers.corners:  # black border against the white quiet zone
        for i in range(4):
            off = edge_offsets(img, cam, c[i], c[(i + 1) % 4], np.linspace(0.1, 0.9, 5), half_width=1.0)
            assert np.abs(off).max() < edge_tolerance(3)


def test_sample_corners_where_project_puts_them(uniform_scene):
    """Lines fitted to the edge crossings near each corner meet at the
    projected corner: each line is within the edge tolerance e, so their
    intersection is within e·√2 / sin(α) for edges meeting at angle α."""
    cam = camera_at(35, 70)
    fp = camera_footprint(uniform_scene, cam)
    img = render_radiance(uniform_scene, fp, light_at(10, 30), WHITE).mean(axis=-1).astype(np.float64)
    w, h = GRID.width / 2, GRID.height / 2
    corners = np.array([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]])
    near = np.linspace(0.05, 0.3, 8)  # fractions of the edge next to the corner

    def fitted_line(a, b):
        pa, pb = cam.project(a), cam.project(b)
        d = (pb - pa) / np.linalg.norm(pb - pa)
        normal = np.array([-d[1], d[0]])
        pts = cam.project(a[None] + near[:, None] * (b - a)[None])
        pts += edge_offsets(img, cam, a, b, near, 2.0)[:, None] * normal[None]
        centre = pts.mean(axis=0)
        direction = np.linalg.svd(pts - centre)[2][0]
        return centre, direction

    for k in range(4):
        corner = corners[k]
        c1, d1 = fitted_line(corner, corners[(k + 1) % 4])
        c2, d2 = fitted_line(corner, corners[(k - 1) % 4])
        st = np.linalg.solve(np.stack([d1, -d2], axis=1), c2 - c1)
        meet = c1 + st[0] * d1
        sin_a = abs(d1[0] * d2[1] - d1[1] * d2[0])
        assert np.linalg.norm(meet - cam.project(corner)) < edge_tolerance(3) * np.sqrt(2) / sin_a


# ---------------------------------------------------------------- radiometry


def analytic_radiance(scene, points, cam_centre, light, intensity):
    """I/d²·btf_value at surface points from first principles: nearest texel
    by flooring, holder Lambertian, exact directions from each point."""
    g = scene.grid
    x, y = points[:, 0], points[:, 1]
    on = (np.abs(x) < g.width / 2) & (np.abs(y) < g.height / 2)
    col = np.clip(np.floor((x + g.width / 2) / g.pitch).astype(int), 0, g.cols - 1)
    row = np.clip(np.floor((y + g.height / 2) / g.pitch).astype(int), 0, g.rows - 1)
    wi = light - points
    d2 = np.sum(wi**2, axis=-1)
    wi /= np.sqrt(d2)[:, None]
    wr = cam_centre - points
    wr /= np.linalg.norm(wr, axis=-1, keepdims=True)
    f = btf_value(scene.material[row, col], wi, wr)
    holder = marker_albedo(scene.markers, x, y) / np.pi * np.maximum(wi[:, 2], 0)
    f = np.where(on[:, None], f, holder[:, None])
    return np.asarray(intensity) * f / d2[:, None]


def test_one_ray_per_pixel_gives_the_exact_radiance(scene):
    """With S = 1 each pixel is one ray through its centre: the radiance must
    equal the analytic value at that ray's surface point (float32 shading:
    rtol 1e-4), glossy highlight included."""
    cam = camera_at(30, 0)
    light = light_at(30, 180)  # mirror of the camera: the glossy highlight is in view
    fp = camera_footprint(scene, cam, supersample=1)
    img = render_radiance(scene, fp, light, [1.0, 0.8, 0.6])
    yy, xx = np.mgrid[0:240, 0:320]
    pix = np.stack([xx.ravel(), yy.ravel()], axis=-1).astype(float)
    pts, ok = cam.intersect_plane_z0(pix)
    hx, hy = scene.markers.holder_half_extent
    ok &= (np.abs(pts[:, 0]) <= hx) & (np.abs(pts[:, 1]) <= hy)
    want = np.zeros((pix.shape[0], 3))
    want[ok] = analytic_radiance(scene, pts[ok], cam.centre, light, [1.0, 0.8, 0.6])
    got = img.reshape(-1, 3)
    assert np.all(got[~ok] == 0)
    assert np.allclose(got, want, rtol=1e-4, atol=1e-6 * want.max())
    # the highlight is there and the exact ω_r matters: the direction from the
    # texel centres instead of each ray's point changes the glossy values
    assert want.max() > 50 * np.median(want[ok])
    g = scene.grid
    col = np.clip(np.floor((pts[ok, 0] + g.width / 2) / g.pitch).astype(int), 0, g.cols - 1)
    row = np.clip(np.floor((pts[ok, 1] + g.height / 2) / g.pitch).astype(int), 0, g.rows - 1)
    wr_centre = texel_directions(g, cam.centre)[row, col]
    wi = light - pts[ok]
    d2 = np.sum(wi**2, axis=-1)
    wi /= np.sqrt(d2)[:, None]
    on = (np.abs(pts[ok, 0]) < g.width / 2) & (np.abs(pts[ok, 1]) < g.height / 2)
    approx = np.asarray([1.0, 0.8, 0.6]) * btf_value(scene.material[row, col], wi, wr_centre) / d2[:, None]
    assert not np.allclose(approx[on], want[ok][on], rtol=1e-3)


def test_pixel_at_a_texel_centre_matches_the_texel_within_its_footprint(scene):
    """With 3×3 samples a pixel is a mean over its footprint on the plane: for
    pixels whose whole footprint lies in one interior texel, the value lies
    between the extremes of I/d²·btf_value over the footprint (13×13 points,
    which include the 9 sample positions), and so within that spread of the
    value at the texel centre."""
    cam = camera_at(45, 30, width=480, height=360, focal=4800.0)
    light = light_at(40, 200)
    fp = camera_footprint(scene, cam)
    img = render_radiance(scene, fp, light, WHITE)
    _, regions = default_material(GRID, seed=0)
    interior = material_region_interior(regions, margin=1)
    centres = GRID.centres()
    px = cam.project(centres)
    checked = 0
    offsets = np.arange(13) / 12 - 0.5
    for r, c in zip(*np.nonzero(interior)):
        i, j = int(round(px[r, c, 1])), int(round(px[r, c, 0]))
        sub = np.stack(np.meshgrid(j + offsets, i + offsets), axis=-1).reshape(-1, 2)
        pts, _ = cam.intersect_plane_z0(sub)
        rr, cc = GRID.xy_to_texel(pts[:, 0], pts[:, 1])
        if np.any(np.rint(rr) != r) or np.any(np.rint(cc) != c):
            continue  # the footprint straddles a texel edge
        f = analytic_radiance(scene, pts, cam.centre, light, WHITE)
        f0 = analytic_radiance(scene, centres[r, c][None], cam.centre, light, WHITE)[0]
        lo, hi = f.min(axis=0), f.max(axis=0)
        slack = 1e-5 * hi
        v = img[i, j]
        assert np.all(v >= lo - slack) and np.all(v <= hi + slack)
        assert np.all(np.abs(v - f0) <= hi - lo + slack)
        checked += 1
    assert checked > 500


def test_radiance_is_linear_in_the_light_intensity(scene):
    cam = camera_at(20, 0, width=160, height=120, focal=1200.0)
    fp = camera_footprint(scene, cam)
    a = render_radiance(scene, fp, light_at(30, 60), WHITE)
    b = render_radiance(scene, fp, light_at(30, 60), [0.5, 2.0, 0.0])
    assert np.allclose(b, a * np.array([0.5, 2.0, 0.0], np.float32), rtol=1e-6, atol=0)


# ---------------------------------------------------------------- extremes


def test_grazing_light_and_steep_camera_stay_finite_and_non_negative(scene):
    cam = camera_at(75, 140)
    fp = camera_footprint(scene, cam)
    assert len(fp.texels) > 0
    for theta in (89.0, 89.99):
        img = render_radiance(scene, fp, light_at(theta, 10), WHITE)
        assert np.all(np.isfinite(img)) and np.all(img >= 0) and img.max() > 0
    on_plane = render_radiance(scene, fp, [0.8, 0.1, 0.0], WHITE)  # cos θ_i = 0 everywhere
    below = render_radiance(scene, fp, [0.1, 0.2, -0.5], WHITE)
    assert np.all(on_plane == 0) and np.all(below == 0)
    # a light exactly on a surface point: zero, not NaN
    assert np.all(render_radiance(scene, fp, [0.0, 0.0, 0.0], WHITE) == 0)


def test_camera_below_the_plane_sees_nothing(scene):
    cam = camera_at(120, 0, width=64, height=48, focal=400.0)
    fp = camera_footprint(scene, cam)
    assert len(fp.texels) == 0 and len(fp.holder) == 0
    assert np.all(render_radiance(scene, fp, light_at(0, 0), WHITE) == 0)


def test_bad_light_is_refused(scene):
    fp = camera_footprint(scene, camera_at(0, 0, width=32, height=24, focal=200.0))
    with pytest.raises(ValueError):
        render_radiance(scene, fp, [np.nan, 0, 1], WHITE)
    with pytest.raises(ValueError):
        render_radiance(scene, fp, [0, 0, 1], [-1, 1, 1])


# ---------------------------------------------------------------- texel helpers


def test_texel_directions_and_normal_irradiance():
    point = np.array([0.1, -0.05, 0.4])
    d = texel_directions(GRID, point)
    assert d.shape == (48, 48, 3) and np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    x, y = GRID.texel_to_xy(7, 30)
    v = point - [x, y, 0.0]
    assert np.allclose(d[7, 30], v / np.linalg.norm(v))
    e = texel_irradiance_normal(GRID, point, [1.0, 2.0, 4.0])
    assert np.allclose(e[7, 30], np.array([1.0, 2.0, 4.0]) / np.dot(v, v))
    # a light 0.5 m straight above a texel centre: I/0.25 there
    x, y = GRID.texel_to_xy(0, 0)
    assert np.allclose(texel_irradiance_normal(GRID, [x, y, 0.5], WHITE)[0, 0], 4.0)


def test_footprint_sorts_samples_by_what_they_hit(scene):
    cam = camera_at(0, 0)
    fp = camera_footprint(scene, cam)
    assert len(fp.texels) + len(fp.holder) <= 320 * 240 * 9
    assert np.all(fp.texels.index >= 0) and np.all(fp.texels.index < GRID.rows * GRID.cols)
    assert np.all(fp.holder.albedo > 0) and np.any(fp.holder.albedo == MARKER_WHITE)
    assert np.allclose(np.linalg.norm(fp.texels.view, axis=-1), 1.0, atol=1e-6)
    assert fp.nbytes == 36 * (len(fp.texels) + len(fp.holder))
