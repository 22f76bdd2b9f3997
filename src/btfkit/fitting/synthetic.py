"""Cubes rendered straight from model parameters, for tests and benchmarks.

No cameras, no raw files: every texel sees the same distant lights and
views, and the cube's value is ``reflectance.btf_value`` of the given
parameters, optionally with seeded Gaussian noise.  The ground truth of a
fit is then known exactly.
"""

from __future__ import annotations

import numpy as np

from ..reflectance import LafortuneParams, btf_value
from ..store.cube import BtfCube, write_cube

__all__ = ["render_values", "render_cube", "render_cube_tiled", "cube_rms"]


def render_values(params: LafortuneParams, views, lights, *, cos_included: bool = True) -> np.ndarray:
    """Values (V, L, rows, cols, C) float64 of texel params (rows, cols) seen
    from ``views`` (V, 3) under ``lights`` (L, 3)."""
    views, lights = np.asarray(views, np.float64), np.asarray(lights, np.float64)
    rows, cols = np.shape(params.rho_d)[:2]
    p = params[(slice(None), slice(None), None, None)]  # (rows, cols, 1, 1)
    v = btf_value(p, lights[None, :, :], views[:, None, :], cos_included=cos_included)  # (rows, cols, V, L, C)
    return np.moveaxis(v, (0, 1), (2, 3))


def render_cube(path, params: LafortuneParams, views, lights, *, noise_rel: float = 0.0, seed: int = 0,
                tile: int = 8, cos_included: bool = True, pitch_m: float = 1e-4) -> BtfCube:
    """Write a cube of ``render_values`` plus N(0, (noise_rel·rms)²) noise,
    rms over the whole cube; returns the opened cube."""
    values = render_values(params, views, lights, cos_included=cos_included)
    if noise_rel:
        rng = np.random.default_rng(seed)
        values = values + rng.normal(0.0, noise_rel * np.sqrt(np.mean(values**2)), values.shape)
    V, L, R, C, _ = values.shape
    mask = np.zeros((V, L, R, C), np.uint8)
    view_dirs = np.broadcast_to(np.asarray(views, np.float32)[:, None, None], (V, R, C, 3))
    light_dirs = np.broadcast_to(np.asarray(lights, np.float32)[:, None, None], (L, R, C, 3))
    attrs = {"working_space": "sRGB", "cos_included": cos_included, "pitch_m": pitch_m, "source": "synthetic"}
    return write_cube(path, values.astype(np.float32), mask, np.ascontiguousarray(view_dirs),
                      np.ascontiguousarray(light_dirs), attrs, tile=tile)


def render_cube_tiled(path, params: LafortuneParams, views, lights, *, noise_sigma: float = 0.0, seed: int = 0,
                      tile: int = 16, cos_included: bool = True, pitch_m: float = 1e-4) -> BtfCube:
    """Write the cube of ``render_values`` plus N(0, noise_sigma²) noise one
    stripe of tile rows at a time (memory: one stripe), for cubes too large
    to hold.  The noise of stripe i is drawn from ``default_rng([seed, i])``,
    so the first rows of a cube match a smaller cube of those rows."""
    from ..store.cube import create_cube

    views, lights = np.asarray(views, np.float64), np.asarray(lights, np.float64)
    rows, cols = np.shape(params.rho_d)[:2]
    V, L = len(views), len(lights)
    attrs = {"working_space": "sRGB", "cos_included": cos_included, "pitch_m": pitch_m, "source": "synthetic"}
    with create_cube(path, (V, L, rows, cols, 3), tile=tile, attrs=attrs) as w:
        t = w.tile
        for i, r0 in enumerate(range(0, rows, t)):
            r1 = min(r0 + t, rows)
            values = render_values(params[r0:r1], views, lights, cos_included=cos_included)
            if noise_sigma:
                values += np.random.default_rng([seed, i]).normal(0.0, noise_sigma, values.shape)
            w.write_tile(r0, 0, values.astype(np.float32), np.zeros(values.shape[:4], np.uint8))
        w.write_directions(views, lights)
    from ..store.cube import open_cube

    return open_cube(path)


def cube_rms(params: LafortuneParams, views, lights, *, cos_included: bool = True, rows_per_block: int = 16) -> float:
    """Root mean square of ``render_values`` over the whole cube, a block of
    rows at a time."""
    rows = np.shape(params.rho_d)[0]
    total, count = 0.0, 0
    for r0 in range(0, rows, rows_per_block):
        v = render_values(params[r0 : r0 + rows_per_block], views, lights, cos_included=cos_included)
        total += float(np.sum(v * v))
        count += v.size
    return float(np.sqrt(total / max(count, 1)))


def _material_view_blocks(n_views: int, per_view_values: int, block_bytes: int = 128 << 20):
    step = max(1, block_bytes // max(8 * per_view_values, 1))
    for v0 in range(0, n_views, step):
        yield v0, min(v0 + step, n_views)


def render_material_cube(path, material, views, lights, *, noise_sigma: float = 0.0, seed: int = 0,
                         tile: int = 16, pitch_m: float = 1e-4) -> BtfCube:
    """Write the cube of ``material.values`` (any material of
    :mod:`btfkit.reflectance.materials`; cos θ_i included) plus
    N(0, noise_sigma²) noise, one stripe of tile rows at a time, as
    :func:`render_cube_tiled` does: the noise of stripe i is drawn from
    ``default_rng([seed, i])`` in C order over the stripe's (V, L, r, cols,
    3) values.  Within a stripe the material is asked for blocks of views
    (≤ 128 MB of float64 each) so memory stays one float32 stripe plus a
    block; the noise stream is the same as for one draw over the stripe."""
    from ..store.cube import create_cube, open_cube

    views, lights = np.asarray(views, np.float64), np.asarray(lights, np.float64)
    rows, cols = int(material.rows), int(material.cols)
    V, L = len(views), len(lights)
    attrs = {"working_space": "sRGB", "cos_included": True, "pitch_m": pitch_m,
             "source": f"synthetic:{material.name}"}
    with create_cube(path, (V, L, rows, cols, 3), tile=tile, attrs=attrs) as w:
        t = w.tile
        for i, r0 in enumerate(range(0, rows, t)):
            r1 = min(r0 + t, rows)
            stripe = np.empty((V, L, r1 - r0, cols, 3), np.float32)
            rng = np.random.default_rng([seed, i]) if noise_sigma else None
            for v0, v1 in _material_view_blocks(V, L * (r1 - r0) * cols * 3):
                values = material.values(views[v0:v1], lights, rows=slice(r0, r1))
                if rng is not None:
                    values += rng.normal(0.0, noise_sigma, values.shape)
                stripe[v0:v1] = values
            w.write_tile(r0, 0, stripe, np.zeros(stripe.shape[:4], np.uint8))
        w.write_directions(views, lights)
    return open_cube(path)


def material_rms(material, views, lights, rows_per_block: int = 16) -> float:
    """Root mean square of ``material.values`` over the whole cube, a block
    of rows at a time."""
    total, count = 0.0, 0
    for r0 in range(0, int(material.rows), rows_per_block):
        v = material.values(views, lights, rows=slice(r0, min(r0 + rows_per_block, material.rows)))
        total += float(np.vdot(v, v))  # no squared copy of a stripe
        count += v.size
    return float(np.sqrt(total / max(count, 1)))


__all__ += ["render_material_cube", "material_rms"]
