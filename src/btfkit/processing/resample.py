"""Resampling a cube onto a canonical direction set (e.g. Bonn 81).

The measured directions (per texel: near cameras and lights) are a product
set, views × lights, so the 4-D interpolation is done as two 2-D ones on the
hemisphere, lights first, then views:

    f(ω_r', ω_i') = Σ_a Σ_b  w_a(ω_r') · w_b(ω_i') · f(ω_r,a, ω_i,b).

``barycentric``: the measured directions (nominal, at the sample centre) are
triangulated once by the Delaunay triangulation of their stereographic
projection from −z, which is the spherical Delaunay triangulation (the
projection maps circles on the sphere to circles; Brown, "Voronoi diagrams
from convex hulls", IPL 9, 1979).  Each target takes the triangle that holds
it, and per texel the weights solve [ω_a ω_b ω_c]·w = ω' normalised to
Σw = 1 (the point where the ray to ω' crosses the triangle's plane: exact
for functions linear on that plane).  With per-texel directions a target
near an edge may get slightly negative weights (linear extrapolation by a
fraction of a degree).  A target outside every triangle is ``unsampled``.

``nearest``: the nearest measured direction, if within ``max_angle_deg``
(else ``unsampled``).

A resampled value is masked with the union of the reasons of every measured
sample that contributes to it with a non-zero weight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, QhullError

from ..errors import DataError
from ..store.cube import MASK_UNSAMPLED

__all__ = ["DirectionWeights", "stereographic", "barycentric_weights", "nearest_weights", "resample_block"]


def stereographic(d) -> np.ndarray:
    """(x, y)/(1 + z) of unit vectors (..., 3): projection from the −z pole."""
    d = np.asarray(d, dtype=np.float64)
    return d[..., :2] / (1.0 + d[..., 2:3])


@dataclass
class DirectionWeights:
    """For m targets: index (m, k) of the contributing measured directions,
    weights (m, k, T) per texel (T = texels of the block, or 1), and
    outside (m,) targets with no measured neighbourhood."""

    index: np.ndarray
    weights: np.ndarray
    outside: np.ndarray


def barycentric_weights(nominal, per_texel, targets, what: str = "directions") -> DirectionWeights:
    """Barycentric weights (module docstring) of ``targets`` (m, 3) over the
    measured directions: nominal (n, 3) for the triangulation, per_texel
    (n, T, 3) for the weights."""
    nominal = np.asarray(nominal, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    try:
        tri = Delaunay(stereographic(nominal))
    except (QhullError, ValueError):
        raise DataError(
            f"cannot triangulate the {len(nominal)} measured {what} (fewer than 3, or all on one great circle): "
            "use resample_interpolation = \"nearest\""
        ) from None
    simplex = tri.find_simplex(stereographic(targets))
    outside = simplex < 0
    index = tri.simplices[np.where(outside, 0, simplex)]  # (m, 3)
    verts = np.asarray(per_texel, dtype=np.float64)[index]  # (m, 3, T, 3)
    A = np.moveaxis(verts, 1, -1)  # (m, T, 3 xyz, 3 vertices)
    b = np.broadcast_to(targets[:, None, :], A.shape[:-1])
    w = np.linalg.solve(A, b[..., None])[..., 0]  # (m, T, 3)
    w /= w.sum(axis=-1, keepdims=True)
    w = np.moveaxis(w, -1, 1)  # (m, 3, T)
    w[outside] = 0.0
    return DirectionWeights(index, w, outside)


def nearest_weights(nominal, targets, max_angle_deg: float) -> DirectionWeights:
    """The nearest measured direction of each target, within ``max_angle_deg``."""
    nominal = np.asarray(nominal, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    cos = targets @ nominal.T
    j = np.argmax(cos, axis=1)
    outside = cos[np.arange(len(targets)), j] < np.cos(np.deg2rad(max_angle_deg))
    w = np.where(outside, 0.0, 1.0)[:, None, None]
    return DirectionWeights(j[:, None], w, outside)


def _apply(values, mask, wts: DirectionWeights, axis: int):
    """Interpolate along ``axis`` (0 views, 1 lights) of values (V, L, T, CH)
    and mask (V, L, T)."""
    m, k = wts.index.shape
    shape = list(values.shape)
    shape[axis] = m
    out = np.zeros(shape, dtype=np.float64)
    out_mask = np.zeros(shape[:-1], dtype=np.uint8)
    for c in range(k):
        idx = wts.index[:, c]
        w = wts.weights[:, c]  # (m, T)
        v = np.take(values, idx, axis=axis)
        mk = np.take(mask, idx, axis=axis)
        wb = w[None] if axis == 1 else w[:, None]  # (1|m, m|1, T)
        out += wb[..., None] * v
        out_mask |= np.where(wb != 0, mk, 0).astype(np.uint8)
    sel = [slice(None)] * 3
    sel[axis] = wts.outside
    out_mask[tuple(sel)] |= MASK_UNSAMPLED
    out[tuple(sel)] = 0.0
    return out, out_mask


def resample_block(values, mask, view_dirs, light_dirs, view_targets, light_targets, *, method: str = "barycentric",
                   max_angle_deg: float = 10.0, nominal_views=None, nominal_lights=None):
    """Resample a block of texels onto target directions.

    values (V, L, tr, tc, CH), mask (V, L, tr, tc), view_dirs (V, tr, tc, 3),
    light_dirs (L, tr, tc, 3); targets (V', 3), (L', 3); nominal directions
    (V, 3), (L, 3) for the triangulation (default: the block's mean).
    Returns values (V', L', tr, tc, CH) float32 and mask (V', L', tr, tc).
    """
    V, L, tr, tc, CH = values.shape
    T = tr * tc
    vd = np.asarray(view_dirs, dtype=np.float64).reshape(V, T, 3)
    ld = np.asarray(light_dirs, dtype=np.float64).reshape(L, T, 3)

    def unit(x):
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    nv = unit(np.asarray(nominal_views if nominal_views is not None else vd.mean(axis=1), dtype=np.float64))
    nl = unit(np.asarray(nominal_lights if nominal_lights is not None else ld.mean(axis=1), dtype=np.float64))
    if method == "barycentric":
        wl = barycentric_weights(nl, ld, light_targets, "light directions")
        wv = barycentric_weights(nv, vd, view_targets, "view directions")
    elif method == "nearest":
        wl = nearest_weights(nl, light_targets, max_angle_deg)
        wv = nearest_weights(nv, view_targets, max_angle_deg)
    else:
        raise ValueError(f"resampling method {method!r} is not 'barycentric' or 'nearest'")
    x = np.asarray(values, dtype=np.float64).reshape(V, L, T, CH)
    m = np.asarray(mask, dtype=np.uint8).reshape(V, L, T)
    x, m = _apply(x, m, wl, axis=1)
    x, m = _apply(x, m, wv, axis=0)
    Vt, Lt = x.shape[:2]
    return x.reshape(Vt, Lt, tr, tc, CH).astype(np.float32), m.reshape(Vt, Lt, tr, tc)
