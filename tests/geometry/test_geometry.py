import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from btfkit.geometry import PinholeCamera, SampleGrid, bonn81, look_at, spherical_to_vector, vector_to_spherical


def test_bonn81_matches_design():
    d = bonn81()
    assert len(d) == 81
    theta = np.rad2deg(d.theta).round(9)
    rings = [(0, 1), (15, 6), (30, 12), (45, 18), (60, 20), (75, 24)]
    i = 0
    for t, n in rings:
        assert np.all(theta[i : i + n] == t)
        np.testing.assert_allclose(np.rad2deg(d.phi[i : i + n]), 360.0 * np.arange(n) / n, atol=1e-9)
        i += n


@given(st.floats(0, np.pi), st.floats(0, 2 * np.pi, exclude_max=True))
def test_spherical_round_trip(theta, phi):
    v = spherical_to_vector(theta, phi)
    assert abs(np.linalg.norm(v) - 1) < 1e-12
    t2, p2 = vector_to_spherical(v)
    assert abs(t2 - theta) < 1e-9
    if 1e-6 < theta < np.pi - 1e-6:
        dphi = abs((p2 - phi + np.pi) % (2 * np.pi) - np.pi)
        assert dphi < 1e-6
    assert 0 <= p2 < 2 * np.pi


def test_sample_grid_round_trip_and_orientation():
    g = SampleGrid(4, 6, 0.001)
    x, y = g.texel_to_xy(0, 0)
    assert x < 0 and y < 0  # first texel at −x, −y corner
    x, y = g.texel_to_xy(0, 5)
    assert x > 0  # columns run along +x
    r, c = g.xy_to_texel(*g.texel_to_xy(2.25, 3.75))
    assert abs(r - 2.25) < 1e-12 and abs(c - 3.75) < 1e-12
    assert g.centres().shape == (4, 6, 3)


def test_camera_rays_invert_projection_with_distortion():
    R, t = look_at([0.2, -0.1, 0.5], [0, 0, 0], up=(0, 0, 1))
    K = np.array([[900.0, 0, 320], [0, 905.0, 238], [0, 0, 1]])
    cam = PinholeCamera(K, [-0.2, 0.08, 0.001, -0.0005, 0.0], R, t, 640, 480)
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-0.05, 0.05, (50, 2)), np.zeros(50)]
    px = cam.project(pts)
    back, ok = cam.intersect_plane_z0(px)
    assert ok.all()
    np.testing.assert_allclose(back, pts, atol=1e-9)
    # the camera looks at the target: it projects to the principal point
    np.testing.assert_allclose(cam.project(np.zeros(3)), K[:2, 2], atol=1e-9)
