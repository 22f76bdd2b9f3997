"""The residual term s(x)·H(ω_i, ω_r) between measured directions, as the
viewer draws it.

The interpolation between measured directions (equal-area triangulation,
lookup grid, walk, bilinear over light × view triangles) lives in
:mod:`btfkit.geometry.interpolation`, shared with the fitting's held-out
evaluation and ``btfkit reconstruct``; this module re-exports it for the
shaders' CPU reference.
"""

from __future__ import annotations

import numpy as np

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

__all__ = [
    "LOOKUP_SIZE",
    "WALK_STEPS",
    "WALK_TOLERANCE",
    "MAX_RESIDUAL_RANK",
    "DirectionLookup",
    "equal_area",
    "build_lookup",
    "interpolation_weights",
    "interpolate_basis",
    "residual_value",
]

#: Most residual basis functions the shaders evaluate (4 per RGBA layer).
MAX_RESIDUAL_RANK = 16


def residual_value(s, h, lights: DirectionLookup, views: DirectionLookup, wi, wr) -> np.ndarray:
    """Σ_k s_k(x)·H_k(ω_i, ω_r), (..., C) for s (..., C, k) and texel
    directions (..., 3): the CPU reference of the shaders' residual."""
    basis = interpolate_basis(h, lights, views, wi, wr)
    return np.einsum("...ck,...k->...c", np.asarray(s, dtype=np.float64), basis)
