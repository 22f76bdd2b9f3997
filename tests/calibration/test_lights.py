"""Light positions from mirror-sphere highlights against simulator truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from btfkit.calibration.lights import highlight_centroid, locate_light, specular_point
from btfkit.errors import DataError
from btfkit.rig.sim.mirror_sphere import render_mirror_sphere

from .conftest import make_camera


def _pos(theta, phi, r):
    th, ph = np.deg2rad(theta), np.deg2rad(phi)
    return r * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def test_specular_point_obeys_reflection():
    """Normal bisects the directions to eye and light, including a grazing
    geometry (light 85° from the eye as seen from the sphere)."""
    o, r = np.array([0.0, 0.0, 0.01]), 0.01
    for eye, light in [(_pos(0, 0, 0.6), _pos(20, 45, 0.8)), (_pos(45, 0, 0.6), _pos(80, 180, 0.8))]:
        p = specular_point(o, r, eye, light)
        n = (p - o) / r
        a, b = eye - p, light - p
        assert np.linalg.norm(p - o) == pytest.approx(r, rel=1e-12)
        assert np.dot(n, a) / np.linalg.norm(a) == pytest.approx(np.dot(n, b) / np.linalg.norm(b), abs=1e-10)
        assert np.linalg.det(np.stack([n, a, b])) == pytest.approx(0, abs=1e-12)  # coplanar


def test_lights_refined_from_highlights():
    """Truth = nominal + 6 mm offsets.  With three cameras, the position
    across the sphere→light ray is fixed by the highlights to ~1 mm (centroid
    error ~0.1 px ≈ 1 mrad of reflected ray at 0.8 m); the error is inside the
    99.9 % ellipsoid of the reported covariance."""
    cams = [make_camera(_pos(0, 0, 0.6)), make_camera(_pos(30, 0, 0.6)), make_camera(_pos(45, 120, 0.6))]
    o, r = np.array([0.0, 0.0, 0.012]), 0.012
    rng = np.random.default_rng(3)
    for k, (th, ph) in enumerate([(25, 45), (60, 300)]):
        nominal = _pos(th, ph, 0.8)
        true = nominal + 0.006 * rng.normal(size=3) / np.sqrt(3)
        obs = []
        for i, cam in enumerate(cams):
            v = render_mirror_sphere(cam, o, r, true, supersample=3, seed=10 * k + i)
            q = highlight_centroid(v.image)
            assert np.linalg.norm(q - v.highlight) < 0.3
            obs.append((cam, q, o, r))
        res = locate_light(obs, nominal, prior_sigma_m=0.01, pixel_sigma=0.1)
        e = res.position - true
        u = (true - o) / np.linalg.norm(true - o)
        lateral = np.linalg.norm(e - np.dot(e, u) * u)
        lateral_nominal = np.linalg.norm((nominal - true) - np.dot(nominal - true, u) * u)
        assert lateral < 1.5e-3 and lateral < lateral_nominal
        assert e @ np.linalg.solve(res.covariance, e) < chi2.ppf(0.999, 3)


def test_no_highlight_is_a_clear_error():
    with pytest.raises(DataError, match="no highlight"):
        highlight_centroid(np.zeros((20, 20)))
