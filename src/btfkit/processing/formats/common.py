"""What the Bonn importers share besides the cube writer
(:func:`btfkit.store.cube.create_cube`, which both stream through)."""

from __future__ import annotations

import numpy as np

from ...geometry import vector_to_spherical

__all__ = ["nominal_theta_phi_deg", "DEFAULT_PITCH_M"]

#: Texel pitch recorded when a source does not state one (0.1 mm).
DEFAULT_PITCH_M = 1.0e-4


def nominal_theta_phi_deg(vectors) -> list[list[float]]:
    """[[θ, φ], …] in degrees (φ in [0, 360)) of unit vectors (n, 3)."""
    th, ph = vector_to_spherical(np.asarray(vectors, dtype=np.float64))
    return np.rad2deg(np.stack([th, ph], -1)).round(6).tolist()
