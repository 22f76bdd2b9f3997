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

__all__ = ["render_values", "render_cube"]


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
