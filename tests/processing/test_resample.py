"""Resampling onto a canonical direction set, on synthetic direction sets."""

import numpy as np
import pytest

from btfkit.errors import DataError
from btfkit.geometry import bonn81, dome_rings
from btfkit.processing.resample import barycentric_weights, resample_block, stereographic
from btfkit.store.cube import MASK_SATURATED, MASK_UNSAMPLED


def _dome():
    return dome_rings("m", ((0.0, 1), (20.0, 8), (40.0, 12), (60.0, 16), (80.0, 20))).vectors


def test_stereographic_maps_the_hemisphere_into_the_unit_disc():
    d = bonn81().vectors
    p = stereographic(d)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), np.tan(np.arccos(d[:, 2]) / 2), atol=1e-12)


def test_weights_reproduce_measured_directions_and_constants():
    """A target on a measured direction gets weight 1 there; every weight
    set sums to 1 and reproduces the target as a point on the triangle's
    plane (Σ w_k ω_k ∥ ω')."""
    m = _dome()
    targets = np.concatenate([m[[0, 5, 30]], bonn81().vectors])
    w = barycentric_weights(m, m[:, None, :], targets)
    assert not w.outside.any()  # Bonn 81 reaches 75°, the dome 80°
    np.testing.assert_allclose(w.weights.sum(axis=1), 1.0, atol=1e-12)
    for j, k in enumerate([0, 5, 30]):
        np.testing.assert_allclose(w.weights[j, list(w.index[j]).index(k)], 1.0, atol=1e-9)
    p = np.einsum("mk,mkx->mx", w.weights[:, :, 0], m[w.index])
    np.testing.assert_allclose(np.cross(p, targets), 0.0, atol=1e-12)
    assert np.all(w.weights > -1e-12)  # nominal directions: inside their triangle


def test_smooth_btf_is_interpolated_to_second_order():
    """f = cos θ_i · (1 + ω_r·a), linear in each direction vector: the
    interpolant evaluates f at the point p = ω'/Σw on the triangle's plane,
    |p| ≥ cos ρ with ρ the largest angle from the target to a vertex of its
    triangle, so the relative error of the two interpolations together is
    at most 1 − cos²ρ (≈ 3 % for these 20° rings)."""
    m = _dome()
    a = np.array([0.2, -0.1, 0.3])
    V = L = len(m)
    f = (m[None, :, 2] * (1 + m[:, None] @ a))[:, :, None, None, None]  # (V, L, 1, 1, 1)
    vd = m[:, None, None, :]
    out, mask = resample_block(f, np.zeros((V, L, 1, 1), np.uint8), vd, vd, bonn81().vectors, bonn81().vectors)
    t = bonn81().vectors
    truth = t[None, :, 2] * (1 + t[:, None] @ a)
    rel = np.abs(out[..., 0, 0, 0] - truth) / truth
    w = barycentric_weights(m, m[:, None, :], t)
    rho = np.arccos(np.min(np.einsum("mx,mkx->mk", t, m[w.index])))
    assert 0.01 < rel.max() < 1 - np.cos(rho) ** 2
    assert not mask.any()


def test_outside_targets_and_masks_propagate():
    """Targets beyond the measured cap are unsampled; a saturated measured
    sample taints exactly the targets it contributes to."""
    m = dome_rings("cap", ((0.0, 1), (20.0, 6), (40.0, 10))).vectors
    V = len(m)
    vals = np.ones((V, V, 2, 2, 3), np.float32)
    mask = np.zeros((V, V, 2, 2), np.uint8)
    mask[0, 0, 1, 1] = MASK_SATURATED  # view 0, light 0, one texel
    dirs = np.broadcast_to(m[:, None, None, :], (V, 2, 2, 3))
    t = bonn81().vectors
    out, om = resample_block(vals, mask, dirs, dirs, t, t)
    beyond = np.arccos(t[:, 2]) > np.deg2rad(40.0 + 1e-6)
    assert np.all(om[beyond] & MASK_UNSAMPLED) and np.all(om[:, beyond] & MASK_UNSAMPLED)
    inside = ~beyond
    assert np.all(out[np.ix_(inside, inside)] == pytest.approx(1.0, abs=1e-6))
    sat = (om[..., 1, 1] & MASK_SATURATED) > 0
    assert sat[0, 0] and not (om[..., 0, 0] & MASK_SATURATED).any()
    assert sat[np.ix_(inside, inside)].sum() < inside.sum() ** 2 / 4  # only near direction 0


def test_nearest_and_degenerate_sets():
    m = np.array([[0, 0, 1.0], [np.sin(0.5), 0, np.cos(0.5)]])  # two directions: no triangle
    vals = np.arange(4, dtype=np.float32).reshape(2, 2, 1, 1, 1)
    dirs = m[:, None, None, :]
    with pytest.raises(DataError, match="nearest"):
        resample_block(vals, np.zeros((2, 2, 1, 1), np.uint8), dirs, dirs, m, m)
    t = np.array([[0, 0, 1.0], [np.sin(0.45), 0, np.cos(0.45)], [0, 1.0, 0]])
    out, om = resample_block(vals, np.zeros((2, 2, 1, 1), np.uint8), dirs, dirs, t, t, method="nearest", max_angle_deg=5)
    np.testing.assert_array_equal(out[:2, :2, 0, 0, 0], vals[:, :, 0, 0, 0])
    assert np.all(om[2] & MASK_UNSAMPLED) and np.all(om[:, 2] & MASK_UNSAMPLED) and not om[:2, :2].any()
