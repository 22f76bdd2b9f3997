"""The simulator's ground-truth material: three regions of Lafortune lobes.

The definition lives in :mod:`btfkit.reflectance.materials` (one source of
truth for the simulator and the fitting benchmark); this module re-exports
it under the names the simulator has always used.
"""

from __future__ import annotations

from btfkit.reflectance.materials import (  # noqa: F401  (re-exports, private ones for the tests)
    _CHROMA_DEPTH,
    _LUMINANCE_DEPTH,
    _MAX_PERIOD_TEXELS,
    _MIN_PERIOD_TEXELS,
    _REGION_PARAMS,
    _smooth_field,
    REGIONS,
    default_material,
    material_region_interior,
    region_map,
)

__all__ = ["REGIONS", "region_map", "default_material", "material_region_interior"]
