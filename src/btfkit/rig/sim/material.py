"""The simulator's ground-truth material: three regions of Lafortune lobes.

The sample is split into three vertical bands of columns (each a third of the
area), left to right:

* 0 "matte": terracotta diffuse ρ_d, a faint broad lobe (n = 2);
* 1 "glossy": dark blue lacquer, a narrow standard reflection lobe
  C = (−1, −1, 1), n = 300, whose peak saturates an exposure that puts the
  matte band mid-range;
* 2 "anisotropic": brushed brass, C = (−1, −0.3, 1) (wider across y than
  along x), n = 30.

Lobe albedos follow the normalisation of a Phong-like lobe, whose
cosine-weighted hemispherical integral is ≈ 2π/(n + 2) (Lafortune & Willems,
"Using the modified Phong reflectance model for physically based rendering",
KU Leuven CW 197, 1994): ρ_s = a·(n + 2)/(2π) reflects a fraction ≈ a of the
light at normal incidence.  Within each band ρ_d is modulated by a smooth
seeded field (a sum of plane waves with periods of 10–30 texels), so the
texture is visible but neighbouring texels are alike.  All values are BRDF
values in sr⁻¹, channels linear Rec.709 RGB, one lobe (K = 1) whose C has
max |C_k| = 1 as :mod:`btfkit.reflectance` requires.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from btfkit.geometry import SampleGrid
from btfkit.reflectance import LafortuneParams

__all__ = ["REGIONS", "region_map", "default_material", "material_region_interior"]

REGIONS = {0: "matte", 1: "glossy", 2: "anisotropic"}

# Per region: diffuse albedo (ρ_d·π), lobe albedo a (ρ_s = a·(n+2)/2π), C, n.
_REGION_PARAMS = {
    0: dict(albedo=(0.45, 0.32, 0.22), lobe=(0.02, 0.02, 0.02), c=(-1.0, -1.0, 1.0), n=2.0),
    1: dict(albedo=(0.04, 0.06, 0.12), lobe=(0.9, 0.9, 0.9), c=(-1.0, -1.0, 1.0), n=300.0),
    2: dict(albedo=(0.20, 0.15, 0.08), lobe=(0.5, 0.4, 0.25), c=(-1.0, -0.3, 1.0), n=30.0),
}

_MIN_PERIOD_TEXELS = 10.0
_MAX_PERIOD_TEXELS = 30.0
_LUMINANCE_DEPTH = 0.2  # relative ρ_d modulation shared by the channels
_CHROMA_DEPTH = 0.05  # relative ρ_d modulation per channel


def region_map(grid: SampleGrid) -> np.ndarray:
    """Region index per texel (rows, cols): three vertical bands of columns."""
    if grid.cols < 3:
        raise ValueError(f"the material needs at least 3 texel columns, got {grid.cols}")
    band = (3 * np.arange(grid.cols)) // grid.cols
    return np.broadcast_to(band, (grid.rows, grid.cols)).astype(np.int32)


def _smooth_field(shape, rng: np.random.Generator, n_waves: int = 4) -> np.ndarray:
    """Sum of ``n_waves`` plane waves of random direction, phase and period in
    [10, 30] texels, divided by ``n_waves`` so it lies in [−1, 1]."""
    rows, cols = shape
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    field = np.zeros(shape)
    for _ in range(n_waves):
        period = rng.uniform(_MIN_PERIOD_TEXELS, _MAX_PERIOD_TEXELS)
        angle = rng.uniform(0.0, 2.0 * np.pi)
        phase = rng.uniform(0.0, 2.0 * np.pi)
        field += np.cos(2.0 * np.pi * (np.cos(angle) * c + np.sin(angle) * r) / period + phase)
    return field / n_waves


def default_material(grid: SampleGrid, seed: int = 0) -> tuple[LafortuneParams, np.ndarray]:
    """Ground-truth parameters (texel shape (rows, cols), 3 channels, K = 1)
    and the region map (rows, cols) int32 with values in :data:`REGIONS`."""
    regions = region_map(grid)
    rng = np.random.default_rng(seed)
    shape = (grid.rows, grid.cols)
    luminance = _smooth_field(shape, rng)
    chroma = np.stack([_smooth_field(shape, rng) for _ in range(3)], axis=-1)
    modulation = 1.0 + _LUMINANCE_DEPTH * luminance[..., None] + _CHROMA_DEPTH * chroma

    rho_d = np.empty(shape + (3,))
    rho_s = np.empty(shape + (3,))
    lobe_c = np.empty(shape + (1, 3))
    lobe_n = np.empty(shape + (1,))
    for index, p in _REGION_PARAMS.items():
        inside = regions == index
        rho_d[inside] = np.asarray(p["albedo"]) / np.pi
        rho_s[inside] = np.asarray(p["lobe"]) * (p["n"] + 2.0) / (2.0 * np.pi)
        lobe_c[inside] = np.asarray(p["c"])
        lobe_n[inside] = p["n"]
    rho_d *= modulation
    return LafortuneParams(rho_d, rho_s, lobe_c, lobe_n), regions


def material_region_interior(regions, margin: int = 1) -> np.ndarray:
    """Texels whose (2·margin + 1)² neighbourhood lies inside the sample and
    inside one region (bool, same shape as ``regions``)."""
    regions = np.asarray(regions)
    if margin < 0:
        raise ValueError("margin must be ≥ 0")
    if margin == 0:
        return np.ones(regions.shape, dtype=bool)
    size = 2 * margin + 1
    # Outside the grid counts as region −1, so border texels never qualify.
    lo = ndimage.minimum_filter(regions, size=size, mode="constant", cval=-1)
    hi = ndimage.maximum_filter(regions, size=size, mode="constant", cval=-1)
    return (lo == hi) & (lo == regions)
