"""The basis term s(x)·H_c(x)(ω_i, ω_r) between measured directions, as the
viewer draws it (the residual of a Lafortune fit, the basis of a hybrid,
the whole BTF of a factorized or local fit; c(x) the texel's cluster), the
lobes at the table directions that a guided fit's value subtracts, and the
texel footprint the shaders filter clustered materials with.

The interpolation between measured directions (equal-area triangulation,
lookup grid, walk, bilinear over light × view triangles) lives in
:mod:`btfkit.geometry.interpolation`, shared with the fitting's held-out
evaluation and ``btfkit reconstruct``; this module re-exports it for the
shaders' CPU reference.
"""

from __future__ import annotations

import numpy as np

from ..errors import DataError
from ..geometry.interpolation import (
    LOOKUP_SIZE,
    WALK_STEPS,
    WALK_TOLERANCE,
    DirectionLookup,
    build_lookup,
    equal_area,
    interpolate_basis,
    interpolation_weights,
)
from ..reflectance import LafortuneParams, btf_value
from ..reflectance.basis import MAX_RANK

__all__ = [
    "LOOKUP_SIZE",
    "CELL_TABLE_SIZE",
    "direction_cells",
    "triangle_table",
    "MAX_TABLE_DIRECTIONS",
    "WALK_STEPS",
    "WALK_TOLERANCE",
    "MAX_RESIDUAL_RANK",
    "DirectionLookup",
    "equal_area",
    "build_lookup",
    "interpolation_weights",
    "interpolate_basis",
    "residual_value",
    "guide_table_value",
    "filter_taps",
]

#: Most basis functions the shaders evaluate in RGB form (K = Σ_g k_g of
#: :meth:`btfkit.reflectance.basis.BasisTerm.rgb_form`; 4 per RGBA layer):
#: the representations' own limit (``reflectance.basis.MAX_RANK``), so that
#: every fit can be drawn.  Per fragment and light the basis costs
#: 9·⌈K/4⌉ float32 fetches (3 light × 3 view vertices per group of four),
#: 72 at K = 32.
MAX_RESIDUAL_RANK = MAX_RANK


#: cells a side of the viewer's direction cell table (see :func:`direction_cells`)
CELL_TABLE_SIZE = 256


#: most directions a triangle table packs (two indices per float32, exactly)
MAX_TABLE_DIRECTIONS = 4096


def triangle_table(lookup: DirectionLookup) -> np.ndarray:
    """(2, 2S, 4) float32 texture of the lookup's S triangles as the shaders
    read them: row 0, column 2t: T row-major; column 2t + 1: (r_x, r_y,
    i_0 + 4096 i_1, i_2), r the origin and i the vertex direction indices;
    row 1, column 2t: the neighbours opposite each vertex (−1 on the hull).

    A direction inside a cell of the cell table takes its triangle's
    weights and directions from the two texels of row 0; only the walk
    reads row 1.  Two indices below 4096 share a float32 exactly (their
    packed value is below 2²⁴).
    """
    n_dirs = int(lookup.triangles.max()) + 1 if len(lookup.triangles) else 0
    if n_dirs > MAX_TABLE_DIRECTIONS:
        raise DataError(f"direction table: {n_dirs} directions, at most {MAX_TABLE_DIRECTIONS} can be drawn")
    s = len(lookup.triangles)
    out = np.zeros((2, s, 2, 4), dtype=np.float32)
    out[0, :, 0] = lookup.transform.reshape(s, 4)
    out[0, :, 1, :2] = lookup.origin
    tri = lookup.triangles.astype(np.int64)
    out[0, :, 1, 2] = tri[:, 0] + MAX_TABLE_DIRECTIONS * tri[:, 1]
    out[0, :, 1, 3] = tri[:, 2]
    out[1, :, 0, :3] = lookup.neighbours
    return out.reshape(2, 2 * s, 4)


def direction_cells(lookup: DirectionLookup, size: int = CELL_TABLE_SIZE) -> np.ndarray:
    """(size, size) float32 over the lookup's square [−√2, √2]² of the
    equal-area plane (row = q_y): t where the cell lies inside triangle t
    (its four corners have barycentric coordinates ≥ 0 in t: triangles are
    convex), else −1 − s with s a triangle holding the cell's first corner
    (one step or two from the one holding the direction), or the lookup
    grid's starting triangle where no triangle holds it (``LOOKUP_SIZE``
    divides ``size``).

    The shaders' interpolation weights read one cell: inside a triangle
    they take it at once (no walk, 4 texel fetches instead of ~7 — the walk
    was most of the basis term's cost); elsewhere they walk, as
    :func:`interpolation_weights` does, from a nearby start.  Inside a
    triangle the walk ends there as well, so the weights are the CPU
    reference's (on an edge the two triangles' weights agree).
    """
    if size % LOOKUP_SIZE:
        raise DataError(f"cell table size {size}: must be a multiple of {LOOKUP_SIZE}")
    sqrt2 = np.sqrt(2.0)
    step = 2 * sqrt2 / size
    corners = np.linspace(-sqrt2, sqrt2, size + 1)
    # vertices in q: b = T(q − r) is (1, 0), (0, 1) at the first two and 0 at r
    inv = np.linalg.inv(lookup.transform)
    verts = np.stack([lookup.origin + inv[:, :, 0], lookup.origin + inv[:, :, 1], lookup.origin], axis=1)
    pure = np.full((size, size), -1, np.int64)
    owner = np.full((size + 1, size + 1), -1, np.int64)  # a triangle holding each corner
    for t in range(len(verts)):
        lo = np.clip(np.floor((verts[t].min(0) + sqrt2) / step).astype(int), 0, size)
        hi = np.clip(np.ceil((verts[t].max(0) + sqrt2) / step).astype(int), 0, size)
        cx, cy = np.meshgrid(corners[lo[0]:hi[0] + 1], corners[lo[1]:hi[1] + 1])
        b01 = np.einsum("ij,...j->...i", lookup.transform[t], np.stack([cx, cy], -1) - lookup.origin[t])
        inside = (b01.min(-1) >= 0) & (1 - b01.sum(-1) >= 0)
        whole = inside[:-1, :-1] & inside[1:, :-1] & inside[:-1, 1:] & inside[1:, 1:]
        pure[lo[1]:hi[1], lo[0]:hi[0]][whole] = t
        owner[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1][inside] = t
    coarse = np.arange(size) * LOOKUP_SIZE // size
    start = np.where(owner[:-1, :-1] >= 0, owner[:-1, :-1], lookup.grid[coarse[:, None], coarse[None, :]])
    return np.where(pure >= 0, pure, -1 - start).astype(np.float32)


def residual_value(s, h, lights: DirectionLookup, views: DirectionLookup, wi, wr, cluster=None) -> np.ndarray:
    """Σ_k s_k(x)·H_{c(x),k}(ω_i, ω_r), (..., C) for s (..., C, k) and texel
    directions (..., 3): the CPU reference of the shaders' residual.

    ``h`` (k, V, L) is one basis for every texel; (clusters, k, V, L) a basis
    per cluster, with ``cluster`` (...) the texel's cluster index.
    """
    s = np.asarray(s, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    if h.ndim == 3:
        basis = interpolate_basis(h, lights, views, wi, wr)
        return np.einsum("...ck,...k->...c", s, basis)
    if cluster is None:
        if h.shape[0] != 1:
            raise DataError(f"residual_value: {h.shape[0]} clusters need a cluster map")
        cluster = 0
    li, lw = interpolation_weights(lights, wi)
    vi, vw = interpolation_weights(views, wr)
    cl = np.broadcast_to(np.asarray(cluster, dtype=np.int64), np.shape(wi)[:-1])[..., None]
    k = np.arange(h.shape[1])
    basis = np.zeros(np.shape(wi)[:-1] + (h.shape[1],))
    for a in range(3):
        for b in range(3):
            basis += (lw[..., a] * vw[..., b])[..., None] * h[cl, k, vi[..., b, None], li[..., a, None]]
    return np.einsum("...ck,...k->...c", s, basis)


def guide_table_value(params: LafortuneParams, lights: DirectionLookup, views: DirectionLookup, wi, wr, *,
                      cos_included: bool = True, light_dirs=None, view_dirs=None) -> np.ndarray:
    """Σ_a Σ_b w_a(ω_i)·w_b(ω_r)·g(L_a, V_b), (..., 3): the texel's lobes
    g = btf_value(params) at the 9 (light vertex, view vertex) table pairs
    of its directions, weighted as the basis is interpolated — what the
    value of a guided fit, g(ω) + s·H − this (docs/viewer.md), subtracts.
    ``params`` texel shape (...) as ``wi``/``wr`` (..., 3); ``light_dirs``
    (L, 3), ``view_dirs`` (V, 3): the table directions as the shader gets
    them (the fit's own, default the lookups').  The CPU reference of the
    shaders' ``guide_at_table``."""
    ld = lights.directions if light_dirs is None else np.asarray(light_dirs, np.float64)
    vd = views.directions if view_dirs is None else np.asarray(view_dirs, np.float64)
    li, lw = interpolation_weights(lights, wi)
    vi, vw = interpolation_weights(views, wr)
    out = np.zeros(np.shape(wi)[:-1] + (3,))
    for a in range(3):
        for b in range(3):
            g = btf_value(params, ld[li[..., a]], vd[vi[..., b]], cos_included=cos_included)
            out += (lw[..., a] * vw[..., b])[..., None] * g
    return out


def filter_taps(uv, shape, *, linear: bool, repeat: bool):
    """(rows (..., 4), cols (..., 4), weights (..., 4)) of the texels a
    sampler of a ``shape`` = (rows, cols) map reads at texture coordinates
    ``uv`` (..., 2) (u along columns): GL's LINEAR footprint — p = uv·size − ½,
    taps ⌊p⌋ + {0, 1}, weights from the fraction of p — or NEAREST (⌊uv·size⌋,
    weight 1 on the first tap), wrapped (REPEAT, uv reduced to [0, 1) first)
    or clamped to the edge (OpenGL 4.6 §8.14.2).  The CPU reference of the
    shaders' own footprint for clustered materials."""
    uv = np.asarray(uv, dtype=np.float64)
    size = np.array([shape[1], shape[0]], dtype=np.float64)
    if repeat:
        uv = uv - np.floor(uv)
    if linear:
        p = uv * size - 0.5
        f = np.floor(p)
        a = p - f
        i0 = f.astype(np.int64)
        cols = np.stack([i0[..., 0], i0[..., 0] + 1, i0[..., 0], i0[..., 0] + 1], -1)
        rows = np.stack([i0[..., 1], i0[..., 1], i0[..., 1] + 1, i0[..., 1] + 1], -1)
        ax, ay = a[..., 0], a[..., 1]
        w = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], -1)
    else:
        i = np.floor(uv * size).astype(np.int64)
        cols = np.repeat(i[..., 0:1], 4, -1)
        rows = np.repeat(i[..., 1:2], 4, -1)
        w = np.zeros(uv.shape[:-1] + (4,))
        w[..., 0] = 1.0
    if repeat:
        cols, rows = cols % shape[1], rows % shape[0]
    else:
        cols, rows = np.clip(cols, 0, shape[1] - 1), np.clip(rows, 0, shape[0] - 1)
    return rows, cols, w
