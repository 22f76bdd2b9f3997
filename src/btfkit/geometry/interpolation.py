"""Interpolation of tables over measured (light, view) direction pairs.

A tabulated basis H (k, V, L) is known only at the V view and L light
directions it was measured at.  To evaluate it anywhere, each direction set is triangulated in
the Lambert azimuthal equal-area projection of the hemisphere,

    q(ω) = (ω_x, ω_y)·√(2 / (1 + ω_z))

(Snyder, *Map Projections — A Working Manual*, USGS 1395, 1987, §24), which
maps the upper hemisphere onto the disc |q| ≤ √2 without trigonometry.  A
direction's weights are its barycentric coordinates in the Delaunay
triangle that contains q(ω); H is interpolated bilinearly over the (light
triangle) × (view triangle) pair:

    H(ω_i, ω_r) = Σ_a Σ_b w_a(ω_i) w_b(ω_r) H[view_b, light_a].

At a measured direction the weights are (1, 0, 0), so the render reproduces
H exactly; in between it is piecewise linear and continuous.  The rim
beyond the outermost measured ring is covered by virtual vertices on the
horizon that copy their nearest measured direction (constant
extrapolation).  Below the horizon q uses ω_z = 0.

The triangle containing q is found in two steps, on the CPU and in the
shader alike: a lookup grid over the square [−√2, √2]² (``LOOKUP_SIZE``²
cells) gives a triangle at or next to the right one, then a walk crosses
the edge opposite the most negative barycentric coordinate (neighbours
from the triangulation) until none is below ``−WALK_TOLERANCE`` (at most
``WALK_STEPS`` steps).  Weights are finally clamped to ≥ 0 and
renormalised, which changes nothing inside a triangle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay

from ..errors import DataError

__all__ = [
    "LOOKUP_SIZE",
    "WALK_STEPS",
    "WALK_TOLERANCE",
    "DirectionLookup",
    "equal_area",
    "build_lookup",
    "interpolation_weights",
    "interpolate_basis",
    "pair_weights",
]

LOOKUP_SIZE = 64
WALK_STEPS = 8
WALK_TOLERANCE = 1e-6
_HORIZON_VERTICES = 36
_SQRT2 = np.sqrt(2.0)


def equal_area(w) -> np.ndarray:
    """The equal-area projection of the upper hemisphere onto the plane.

    q(ω) = (ω_x, ω_y)·√(2/(1 + max(ω_z, 0))).

    Parameters
    ----------
    w : array_like, shape (..., 3)
        Unit directions.

    Returns
    -------
    ndarray, shape (..., 2)

    Examples
    --------
    >>> equal_area([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]).round(12).tolist()  # the pole, a horizon point
    [[0.0, 0.0], [1.414213562373, 0.0]]
    """
    w = np.asarray(w, dtype=np.float64)
    return w[..., :2] * np.sqrt(2.0 / (1.0 + np.maximum(w[..., 2], 0.0)))[..., None]


@dataclass
class DirectionLookup:
    """A triangulated direction set as the shaders receive it.

    ``directions`` (N, 3) the measured unit vectors; ``triangles`` (S, 3)
    direction index of each triangle vertex (virtual horizon vertices
    already replaced by their nearest measured direction); ``neighbours``
    (S, 3) the triangle opposite each vertex, −1 on the hull;
    ``transform`` (S, 2, 2) and ``origin`` (S, 2) give the first two
    barycentric coordinates as T·(q − r); ``grid`` (LOOKUP_SIZE,
    LOOKUP_SIZE) the starting triangle of each cell, row = q_y.
    """

    directions: np.ndarray
    triangles: np.ndarray
    neighbours: np.ndarray
    transform: np.ndarray
    origin: np.ndarray
    grid: np.ndarray

    def table(self) -> np.ndarray:
        """(2, 2S, 4) float32 texture: triangle t's vertex direction indices
        at (row 0, column 2t), neighbours at (0, 2t + 1), T row-major at
        (1, 2t), origin at (1, 2t + 1)."""
        s = len(self.triangles)
        out = np.zeros((2, s, 2, 4), dtype=np.float32)
        out[0, :, 0, :3] = self.triangles
        out[0, :, 1, :3] = self.neighbours
        out[1, :, 0] = self.transform.reshape(s, 4)
        out[1, :, 1, :2] = self.origin
        return out.reshape(2, 2 * s, 4)


def build_lookup(directions, *, name: str = "directions") -> DirectionLookup:
    """Triangulate ``directions`` above the horizon (see the module doc).

    Parameters
    ----------
    directions : array_like, shape (N, 3)
        Unit directions.
    name : str
        What they are, in error messages.

    Returns
    -------
    DirectionLookup
    """
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3 or len(d) < 1:
        raise DataError(f"{name}: shape {d.shape}, expected (N ≥ 1, 3)")
    if not np.isfinite(d).all():
        raise DataError(f"{name}[{int(np.argwhere(~np.isfinite(d))[0, 0])}] is not finite")
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    q = equal_area(d)
    phi = 2 * np.pi * np.arange(_HORIZON_VERTICES) / _HORIZON_VERTICES
    rim = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    nearest = np.argmax(rim @ d.T, axis=1)
    far = np.min(np.linalg.norm(equal_area(rim)[:, None] - q[None], axis=-1), axis=1) > 0.05
    points = np.concatenate([q, equal_area(rim[far])])
    vertex_dir = np.concatenate([np.arange(len(d)), nearest[far]])
    try:
        tri = Delaunay(points)
    except Exception as exc:  # qhull: coincident or too few points
        raise DataError(f"{name}: cannot triangulate {len(d)} directions ({exc})") from None
    # b0, b1 = T·(q − r) with r the third vertex and T = [a − r, b − r]⁻¹
    # (scipy's Delaunay.transform, computed here in closed form).
    a, b, origin = (points[tri.simplices[:, i]] for i in range(3))
    m = np.stack([a - origin, b - origin], axis=-1)  # columns a − r, b − r
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    transform = np.stack([np.stack([m[:, 1, 1], -m[:, 0, 1]], -1),
                          np.stack([-m[:, 1, 0], m[:, 0, 0]], -1)], axis=1) / det[:, None, None]
    centres = (np.arange(LOOKUP_SIZE) + 0.5) / LOOKUP_SIZE * 2 * _SQRT2 - _SQRT2
    cx, cy = np.meshgrid(centres, centres)  # row index = q_y cell
    cells = np.stack([cx.ravel(), cy.ravel()], axis=1)
    # The containing triangle (all barycentrics ≥ 0), else the closest one:
    # the triangle whose smallest barycentric coordinate is largest.
    b01 = np.einsum("sij,csj->csi", transform, cells[:, None, :] - origin[None])
    low = np.minimum(b01.min(-1), 1 - b01.sum(-1))
    grid = np.argmax(low, axis=1).reshape(LOOKUP_SIZE, LOOKUP_SIZE)
    return DirectionLookup(d, vertex_dir[tri.simplices], tri.neighbors.copy(), transform, origin, grid)


def _barycentric(lookup: DirectionLookup, t, q):
    b01 = np.einsum("...ij,...j->...i", lookup.transform[t], q - lookup.origin[t])
    return np.concatenate([b01, 1 - b01.sum(-1, keepdims=True)], axis=-1)


def interpolation_weights(lookup: DirectionLookup, w):
    """Interpolation weights of directions ``w`` in ``lookup``: the walk and clamping of the module doc, in float64.

    Parameters
    ----------
    lookup : DirectionLookup
    w : array_like, shape (..., 3)

    Returns
    -------
    indices : ndarray of int, shape (..., 3)
        The directions of the triangle each of ``w`` falls in.
    weights : ndarray, shape (..., 3)
        Their barycentric weights (non-negative, summing to 1).
    """
    q = equal_area(w)
    cell = np.clip(np.floor((q / _SQRT2 + 1.0) * LOOKUP_SIZE / 2.0).astype(np.int64), 0, LOOKUP_SIZE - 1)
    t = lookup.grid[cell[..., 1], cell[..., 0]]
    for _ in range(WALK_STEPS):
        bary = _barycentric(lookup, t, q)
        j = np.argmin(bary, axis=-1)
        nb = np.take_along_axis(lookup.neighbours[t], j[..., None], -1)[..., 0]
        move = (np.min(bary, axis=-1) < -WALK_TOLERANCE) & (nb >= 0)
        if not move.any():
            break
        t = np.where(move, nb, t)
    bary = np.maximum(_barycentric(lookup, t, q), 0.0)
    return lookup.triangles[t], bary / bary.sum(-1, keepdims=True)


def interpolate_basis(h, lights: DirectionLookup, views: DirectionLookup, wi, wr) -> np.ndarray:
    """H_k(ω_i, ω_r) from a table ``h`` over (view, light) directions.

    Parameters
    ----------
    h : array_like, shape (k, V, L)
    lights, views : DirectionLookup
        The lookups of the table's L light and V view directions.
    wi, wr : array_like, shape (..., 3)
        Light and view directions.

    Returns
    -------
    ndarray, shape (..., k)
    """
    h = np.asarray(h, dtype=np.float64)
    li, lw = interpolation_weights(lights, wi)
    vi, vw = interpolation_weights(views, wr)
    out = np.zeros(np.shape(wi)[:-1] + (h.shape[0],))
    for a in range(3):
        for b in range(3):
            out += (lw[..., a] * vw[..., b])[..., None] * np.moveaxis(h[:, vi[..., b], li[..., a]], 0, -1)
    return out


def pair_weights(lights: DirectionLookup, views: DirectionLookup, wi, wr):
    """The interpolation of a (view, light) table at N direction pairs, as a sparse matrix.

    Column v·L + l weighs table entry [v, l].  :func:`interpolate_basis` is
    ``W @ h.reshape(k, V·L).T``; any other table over the same directions (a
    per-texel lobe evaluated there, say) interpolates the same way.

    Parameters
    ----------
    lights, views : DirectionLookup
    wi, wr : array_like, shape (N, 3)

    Returns
    -------
    scipy.sparse.csr_matrix, shape (N, V·L)
        9 weights a row.
    """
    from scipy import sparse

    li, lw = interpolation_weights(lights, np.reshape(wi, (-1, 3)))
    vi, vw = interpolation_weights(views, np.reshape(wr, (-1, 3)))
    n_l = len(lights.directions)
    rows = np.repeat(np.arange(len(li)), 9)
    cols = (vi[:, None, :] * n_l + li[:, :, None]).reshape(-1)  # [pair, a (light), b (view)]
    vals = (lw[:, :, None] * vw[:, None, :]).reshape(-1)
    return sparse.csr_matrix((vals, (rows, cols)), shape=(len(li), len(views.directions) * n_l))
