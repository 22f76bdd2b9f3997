"""Synthetic materials of several reflectance families, for the simulator and
the fitting benchmark.

Every material has a ``name``, a texel grid ``rows`` × ``cols`` and one method

    values(views, lights, rows=slice(None)) -> (V, L, r, cols, 3) float64

giving the BTF value — f_r·cos θ_i in sr⁻¹, cos θ_i included — of the texel
rows ``rows`` seen from ``views`` (V, 3) under ``lights`` (L, 3), unit vectors
in the sample frame pointing away from the surface, channels linear RGB.  A
light or a view below (or on) the horizon gives 0.  The work is done in
blocks of directions, so memory beyond the output stays in the tens of MB.

The families:

* :class:`LafortuneMaterial` — Lafortune lobes (:mod:`btfkit.reflectance.
  lafortune`); :func:`default_material` is the simulator's ground truth and
  :func:`lafortune_material` wraps it.
* :class:`MicrofacetMaterial` — a GGX microfacet BRDF with Smith masking and
  Schlick's Fresnel, spatially varying roughness, albedo and metalness.
* :class:`HeightFieldMaterial` — a periodic woven height field shaded at its
  local normal, with self-shadowing and masking/parallax: effects no
  per-texel BRDF of the reference plane expresses.

The simulator's default material
--------------------------------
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
from btfkit.reflectance.lafortune import LafortuneParams, btf_value

__all__ = [
    "REGIONS",
    "region_map",
    "default_material",
    "material_region_interior",
    "LafortuneMaterial",
    "lafortune_material",
    "ALPHA_MIN",
    "DIELECTRIC_F0",
    "ggx_distribution",
    "smith_g2",
    "schlick_fresnel",
    "microfacet_brdf",
    "MICROFACET_REGIONS",
    "MicrofacetMaterial",
    "HeightFieldMaterial",
]

# Elements of one intermediate (directions × texels) array in a block: ~8 MB.
_BLOCK_ELEMENTS = 1 << 20


def _dot(a, b):
    """a·b over the last axis (explicit, several times faster than np.sum)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _directions(d, what: str) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"{what} must be an (N, 3) array of unit vectors, got shape {d.shape}")
    return d


def _view_blocks(n_views: int, per_view: int):
    """(v0, v1) blocks of views whose intermediates hold ≤ _BLOCK_ELEMENTS."""
    step = max(1, _BLOCK_ELEMENTS // max(per_view, 1))
    for v0 in range(0, n_views, step):
        yield v0, min(v0 + step, n_views)


# ---------------------------------------------------------------------------
# The simulator's default material (Lafortune lobes)
# ---------------------------------------------------------------------------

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


def _smooth_field(shape, rng: np.random.Generator, n_waves: int = 4, *,
                  min_period: float = _MIN_PERIOD_TEXELS, max_period: float = _MAX_PERIOD_TEXELS) -> np.ndarray:
    """Sum of ``n_waves`` plane waves of random direction, phase and period in
    [min_period, max_period] texels, divided by ``n_waves`` so it lies in [−1, 1]."""
    rows, cols = shape
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    field = np.zeros(shape)
    for _ in range(n_waves):
        period = rng.uniform(min_period, max_period)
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


class LafortuneMaterial:
    """Per-texel Lafortune lobes ``params`` (texel shape (rows, cols)): the
    value is :func:`btfkit.reflectance.btf_value` with cos θ_i included
    (views below the horizon give 0)."""

    def __init__(self, params: LafortuneParams, name: str = "lafortune"):
        shape = np.shape(params.rho_d)
        if len(shape) != 3 or shape[2] != 3:
            raise ValueError(f"params must have texel shape (rows, cols) and 3 channels, got rho_d {shape}")
        self.params = params
        self.name = name
        self.rows, self.cols = int(shape[0]), int(shape[1])

    def values(self, views, lights, rows=slice(None)) -> np.ndarray:
        """BTF values (V, L, r, cols, 3) of texel rows ``rows``; see the module docstring."""
        views, lights = _directions(views, "views"), _directions(lights, "lights")
        p = self.params[rows]
        r, c = np.shape(p.rho_d)[:2]
        p = p[(slice(None), slice(None), None, None)]  # (r, c, 1, 1)
        out = np.empty((len(views), len(lights), r, c, 3))
        for v0, v1 in _view_blocks(len(views), len(lights) * r * c):
            v = btf_value(p, lights[None, :, :], views[v0:v1, None, :], cos_included=True)  # (r, c, vb, L, 3)
            out[v0:v1] = np.moveaxis(v, (0, 1), (2, 3))
        out[views[:, 2] <= 0] = 0.0
        return out


def lafortune_material(rows: int, cols: int, seed: int = 0) -> LafortuneMaterial:
    """The simulator's :func:`default_material` on a rows × cols grid."""
    params, _ = default_material(SampleGrid(rows, cols, 1e-4), seed)
    return LafortuneMaterial(params, name="lafortune")


# ---------------------------------------------------------------------------
# Microfacet BRDF
# ---------------------------------------------------------------------------

#: Roughness below this is clamped (α = 0 is a mirror: a delta, not a function).
ALPHA_MIN = 1e-4
#: Normal-incidence Fresnel reflectance of a dielectric of index ≈ 1.5.
DIELECTRIC_F0 = 0.04


def _alpha(alpha) -> np.ndarray:
    return np.maximum(np.asarray(alpha, dtype=np.float64), ALPHA_MIN)


def ggx_distribution(cos_h, alpha) -> np.ndarray:
    """GGX / Trowbridge–Reitz normal distribution D(ω_h) in sr⁻¹:

        D = χ⁺(cos θ_h) · α² / (π (cos²θ_h (α² − 1) + 1)²)

    (Walter, Marschner, Li, Torrance, "Microfacet models for refraction
    through rough surfaces", EGSR 2007, eq. 33; Trowbridge & Reitz, JOSA 65(5)
    1975).  Normalised so that ∫ D cos θ_h dω_h = 1.  The denominator is
    formed as sin²θ_h + α² cos²θ_h, which stays ≥ min(α², 1)·… > 0; α is
    clamped to ≥ :data:`ALPHA_MIN`.  Broadcasts ``cos_h`` against ``alpha``.
    """
    c = np.clip(np.asarray(cos_h, dtype=np.float64), 0.0, 1.0)
    a2 = _alpha(alpha) ** 2
    t = (1.0 - c) * (1.0 + c) + a2 * (c * c)
    return np.where(c > 0.0, a2 / (np.pi * t * t), 0.0)


def _smith_lambda_root(c, a2):
    """√(cos²θ + α² sin²θ) = cos θ·√(1 + α² tan²θ), finite at grazing."""
    return np.sqrt(c * c + a2 * ((1.0 - c) * (1.0 + c)))


def _smith_visibility(cos_i, cos_r, alpha):
    """G2 / (4 cos θ_i cos θ_r) for the height-correlated Smith G2 of GGX,

        V = 1 / (2 (cos θ_r √(cos²θ_i + α² sin²θ_i) + cos θ_i √(cos²θ_r + α² sin²θ_r)))

    (Heitz 2014, eq. 99 with Λ of eq. 72, multiplied out), finite as either
    cosine goes to 0; cosines must be clipped to [0, 1] by the caller."""
    a2 = _alpha(alpha) ** 2
    denom = cos_r * _smith_lambda_root(cos_i, a2) + cos_i * _smith_lambda_root(cos_r, a2)
    return 0.5 / np.maximum(denom, 1e-300)


def smith_g2(cos_i, cos_r, alpha) -> np.ndarray:
    """Height-correlated Smith masking-shadowing G2 for GGX:

        G2 = χ⁺ χ⁺ / (1 + Λ(ω_i) + Λ(ω_r)),   Λ(ω) = (−1 + √(1 + α² tan²θ)) / 2

    (Heitz, "Understanding the masking-shadowing function in microfacet-based
    BRDFs", JCGT 3(2) 2014, eqs. 72 and 99).  Written as
    2 c_i c_r / (c_r √(c_i² + α² s_i²) + c_i √(c_r² + α² s_r²)), which is
    in [0, 1], exactly 1 when both cosines are 1, and 0 (not NaN) when
    either cosine is ≤ 0.  With cos_r = 1 it is Smith's G1(ω_i).
    """
    ci = np.clip(np.asarray(cos_i, dtype=np.float64), 0.0, 1.0)
    cr = np.clip(np.asarray(cos_r, dtype=np.float64), 0.0, 1.0)
    g = 4.0 * ci * cr * _smith_visibility(ci, cr, alpha)
    return np.minimum(g, 1.0)


def schlick_fresnel(cos_d, f0) -> np.ndarray:
    """Schlick's approximation of the Fresnel reflectance,

        F = F0 + (1 − F0)(1 − cos θ_d)⁵

    (Schlick, "An inexpensive BRDF model for physically-based rendering",
    Computer Graphics Forum 13(3) 1994, eq. 15), θ_d the angle between the
    light and the half vector.  Evaluated as F0·(1 − s) + s, s = (1 − cos)⁵,
    so F(1) = F0 and F(0) = 1 exactly; cos θ_d is clipped to [0, 1].
    ``cos_d`` (...) broadcasts against ``f0`` (..., C) after a channel axis
    is appended to it.
    """
    c = np.clip(np.asarray(cos_d, dtype=np.float64), 0.0, 1.0)
    s = ((1.0 - c) ** 5)[..., None]
    f0 = np.asarray(f0, dtype=np.float64)
    return f0 * (1.0 - s) + s


def _f0(albedo, metalness):
    """F0 = lerp(0.04, albedo, metalness) per channel (the metalness
    parametrisation of Burley, "Physically based shading at Disney",
    SIGGRAPH 2012 course notes)."""
    m = np.asarray(metalness, dtype=np.float64)[..., None]
    return DIELECTRIC_F0 + (np.asarray(albedo, dtype=np.float64) - DIELECTRIC_F0) * m


def microfacet_brdf(wi, wr, albedo, alpha, metalness, normal=(0.0, 0.0, 1.0)) -> np.ndarray:
    """f_r (..., 3) in sr⁻¹ of a GGX microfacet surface with a diffuse base:

        f_r = (1 − m)·albedo/π + D(ω_h)·G2(ω_i, ω_r)·F(ω_i·ω_h) / (4 cos θ_i cos θ_r)

    with D :func:`ggx_distribution` (Walter et al. 2007), G2
    :func:`smith_g2` (Heitz 2014), F :func:`schlick_fresnel` (Schlick 1994)
    of F0 = lerp(0.04, albedo, m) per channel, ω_h = (ω_i + ω_r)/|ω_i + ω_r|
    (Walter et al. 2007, eqs. 13 and 20), cosines taken against ``normal``.
    G2/(4 cos θ_i cos θ_r) is evaluated in the form of
    :func:`_smith_visibility`, so f_r stays finite at grazing; it is 0 where
    either direction is on or below the surface (cos ≤ 0).

    ``wi``, ``wr``, ``normal`` (..., 3) unit vectors, ``albedo`` (..., 3),
    ``alpha`` and ``metalness`` (...), all broadcasting.
    """
    wi, wr = np.asarray(wi, dtype=np.float64), np.asarray(wr, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    albedo = np.asarray(albedo, dtype=np.float64)
    m = np.asarray(metalness, dtype=np.float64)
    ci, cr = _dot(n, wi), _dot(n, wr)
    hv = wi + wr
    h = hv / np.maximum(np.sqrt(_dot(hv, hv)), 1e-300)[..., None]
    ch, cd = _dot(n, h), _dot(wi, h)
    above = (ci > 0.0) & (cr > 0.0)
    ci, cr = np.clip(ci, 0.0, 1.0), np.clip(cr, 0.0, 1.0)
    spec = ggx_distribution(ch, alpha) * _smith_visibility(ci, cr, alpha)
    f = (1.0 - m)[..., None] * albedo / np.pi + spec[..., None] * schlick_fresnel(cd, _f0(albedo, m))
    return np.where(above[..., None], f, 0.0)


MICROFACET_REGIONS = {0: "paint", 1: "rough metal", 2: "polished gold", 3: "black plastic"}

# Per region: base albedo (linear RGB; the F0 of metals), metalness, α range.
_MICROFACET_PARAMS = {
    0: dict(albedo=(0.55, 0.12, 0.08), metalness=0.0, alpha=(0.25, 0.45)),
    1: dict(albedo=(0.56, 0.57, 0.58), metalness=1.0, alpha=(0.40, 0.60)),
    2: dict(albedo=(1.00, 0.71, 0.29), metalness=1.0, alpha=(0.08, 0.16)),
    3: dict(albedo=(0.03, 0.03, 0.035), metalness=0.0, alpha=(0.10, 0.20)),
}
_REGION_PERIODS = (25.0, 70.0)  # texels: regions are blobs of ~10–35 texels


class MicrofacetMaterial:
    """Spatially varying GGX microfacet material (:func:`microfacet_brdf`).

    Regions (:data:`MICROFACET_REGIONS`) are the argmax of four smooth seeded
    fields (periods 25–70 texels): a red dielectric paint, a rough steel, a
    polished gold and a glossy black plastic.  Inside each, smooth fields
    (periods 10–30 texels) modulate the albedo (±20 % luminance, ±5 % per
    channel, clipped to [0, 1]) and move α across the region's range, so
    that α spans ≈ 0.08–0.6 over the sample.  Attributes: ``regions``
    (rows, cols) int32, ``albedo`` (rows, cols, 3), ``alpha`` and
    ``metalness`` (rows, cols).
    """

    name = "microfacet"

    def __init__(self, rows: int, cols: int, seed: int = 0):
        self.rows, self.cols = int(rows), int(cols)
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"the material needs at least one texel, got {rows}×{cols}")
        shape = (self.rows, self.cols)
        rng = np.random.default_rng([seed, 0x6611])
        lo, hi = _REGION_PERIODS
        self.regions = np.argmax(
            np.stack([_smooth_field(shape, rng, min_period=lo, max_period=hi) for _ in _MICROFACET_PARAMS]), axis=0
        ).astype(np.int32)
        luminance = _smooth_field(shape, rng)
        chroma = np.stack([_smooth_field(shape, rng) for _ in range(3)], axis=-1)
        rough = 0.5 + 0.5 * _smooth_field(shape, rng)
        self.albedo = np.empty(shape + (3,))
        self.alpha = np.empty(shape)
        self.metalness = np.empty(shape)
        for index, p in _MICROFACET_PARAMS.items():
            inside = self.regions == index
            self.albedo[inside] = p["albedo"]
            self.metalness[inside] = p["metalness"]
            a0, a1 = p["alpha"]
            self.alpha[inside] = a0 + (a1 - a0) * rough[inside]
        modulation = 1.0 + _LUMINANCE_DEPTH * luminance[..., None] + _CHROMA_DEPTH * chroma
        self.albedo = np.clip(self.albedo * modulation, 0.0, 1.0)

    def values(self, views, lights, rows=slice(None)) -> np.ndarray:
        """BTF values (V, L, r, cols, 3) of texel rows ``rows``; see the module docstring."""
        views, lights = _directions(views, "views"), _directions(lights, "lights")
        alpha, albedo, m = self.alpha[rows], self.albedo[rows], self.metalness[rows]
        r, c = alpha.shape
        V, L = len(views), len(lights)
        # Everything that depends on the direction pair only, (V, L).
        ci = np.broadcast_to(lights[None, :, 2], (V, L))
        cr = np.broadcast_to(views[:, None, 2], (V, L))
        valid = (ci > 0.0) & (cr > 0.0)
        ci_eff = np.where(valid, np.clip(ci, 0.0, 1.0), 0.0)  # cos θ_i, 0 for invalid pairs
        cr = np.clip(cr, 0.0, 1.0)
        hv = lights[None, :, :] + views[:, None, :]
        h = hv / np.maximum(np.linalg.norm(hv, axis=-1, keepdims=True), 1e-300)
        cd = _dot(lights[None, :, :], h)
        s = np.clip(1.0 - cd, 0.0, 1.0) ** 5  # Schlick weight, F = F0 (1 − s) + s
        f0 = _f0(albedo, m)  # (r, c, 3)
        diffuse = (1.0 - m)[..., None] * albedo / np.pi
        out = np.empty((V, L, r, c, 3))
        x = (slice(None), slice(None), None, None)  # pair axes → broadcast over texels
        for v0, v1 in _view_blocks(V, L * r * c):
            b = slice(v0, v1)
            # D · G2/(4 c_i c_r) · c_i: the specular BTF value before Fresnel.
            spec = ggx_distribution(h[b, :, 2][x], alpha) * _smith_visibility(ci_eff[b][x], cr[b][x], alpha)
            spec *= ci_eff[b][x]
            fresnel = f0 * (1.0 - s[b][x + (None,)]) + s[b][x + (None,)]
            np.multiply(spec[..., None], fresnel, out=out[b])
            out[b] += diffuse * ci_eff[b][x + (None,)]
        return out


# ---------------------------------------------------------------------------
# Height field with self-shadowing and masking
# ---------------------------------------------------------------------------

_WEAVE_COLOURS = ((0.60, 0.48, 0.30), (0.12, 0.22, 0.50))  # warp (along y), weft (along x)
_WEAVE_ALPHA = (0.35, 0.5)


def _fine_coords(rows, cols, s):
    """(y, x) in texel units of the nodes of a grid s times finer than the
    texels; node (s·i, s·j) is the centre of texel (i, j)."""
    return np.meshgrid(np.arange(rows * s) / s, np.arange(cols * s) / s, indexing="ij")


def _periodic_field(rows, cols, s, rng, n_waves, min_period, max_period):
    """Like :func:`_smooth_field` but with integer wave numbers over the
    rows × cols tile, so it wraps; on the s-times finer grid, in [−1, 1]."""
    y, x = _fine_coords(rows, cols, s)
    field = np.zeros(y.shape)
    for _ in range(n_waves):
        period = rng.uniform(min_period, max_period)
        angle = rng.uniform(0.0, 2.0 * np.pi)
        phase = rng.uniform(0.0, 2.0 * np.pi)
        kx, ky = round(cols * np.cos(angle) / period), round(rows * np.sin(angle) / period)
        if kx == 0 and ky == 0:
            kx = 1
        field += np.cos(2.0 * np.pi * (kx * x / cols + ky * y / rows) + phase)
    return field / n_waves


def _plain_weave(rows, cols, s, rng):
    """A plain weave on the s-times finer grid: heights (texels), albedo,
    α.  Warp threads run along y, weft threads along x, each a rounded
    profile |cos|^½ that goes over and under the crossing threads in turn;
    an even number of threads of each kind fits the tile, so it wraps."""
    period = rng.uniform(8.0, 14.0)
    amplitude = rng.uniform(2.0, 3.5)
    n_warp = max(2, 2 * round(cols / (2 * period)))
    n_weft = max(2, 2 * round(rows / (2 * period)))
    y, x = _fine_coords(rows, cols, s)
    u, v = x * (n_warp / cols), y * (n_weft / rows)  # thread coordinates: centres at integers
    j, i = np.round(u).astype(int), np.round(v).astype(int)
    sign_w, sign_f = 1 - 2 * (j % 2), 1 - 2 * (i % 2)
    warp = np.sqrt(np.abs(np.cos(np.pi * u))) * (0.6 + 0.4 * np.cos(np.pi * v) * sign_w)
    weft = np.sqrt(np.abs(np.cos(np.pi * v))) * (0.6 - 0.4 * np.cos(np.pi * u) * sign_f)
    fibres = _periodic_field(rows, cols, s, rng, 6, 3.0, 6.0)
    height = amplitude * np.maximum(warp, weft) + 0.1 * fibres
    on_top = warp >= weft
    jitter_w = rng.uniform(0.85, 1.15, n_warp)[j % n_warp]
    jitter_f = rng.uniform(0.85, 1.15, n_weft)[i % n_weft]
    shade = 1.0 + 0.15 * _periodic_field(rows, cols, s, rng, 4, 10.0, 30.0)
    albedo = np.where(on_top[..., None], np.asarray(_WEAVE_COLOURS[0]) * jitter_w[..., None],
                      np.asarray(_WEAVE_COLOURS[1]) * jitter_f[..., None])
    albedo = np.clip(albedo * shade[..., None], 0.0, 1.0)
    alpha = np.where(on_top, _WEAVE_ALPHA[0], _WEAVE_ALPHA[1])
    return height, albedo, alpha


def _bilinear(shape, s, y, x):
    """Flat indices (4, N) and weights (4, N) of periodic bilinear
    interpolation on a grid of ``shape`` s times finer than the texels at
    texel coordinates (y, x) (any shape, flattened)."""
    R, C = shape
    gy, gx = np.ravel(y) * s, np.ravel(x) * s
    i0, j0 = np.floor(gy), np.floor(gx)
    fy, fx = gy - i0, gx - j0
    i0, j0 = i0.astype(np.intp) % R, j0.astype(np.intp) % C
    i1, j1 = (i0 + 1) % R, (j0 + 1) % C
    idx = np.stack([i0 * C + j0, i0 * C + j1, i1 * C + j0, i1 * C + j1])
    w = np.stack([(1.0 - fy) * (1.0 - fx), (1.0 - fy) * fx, fy * (1.0 - fx), fy * fx])
    return idx, w


def _gather(flat, idx, w):
    """Σ_k w_k · flat[idx_k]; flat (R·C,) or (R·C, K)."""
    if flat.ndim == 1:
        return sum(flat[idx[k]] * w[k] for k in range(4))
    return sum(flat[idx[k]] * w[k][:, None] for k in range(4))


def _sample_periodic(grid, s, y, x):
    """``grid`` (R, C) bilinearly interpolated at texel coordinates (y, x)."""
    idx, w = _bilinear(grid.shape, s, y, x)
    return _gather(grid.ravel(), idx, w).reshape(np.shape(y))


class HeightFieldMaterial:
    """A periodic height field shaded at its local normal, with
    self-shadowing and masking/parallax.

    Geometry.  h(x, y) in texel-pitch units is given on a grid
    ``oversample`` times finer than the texels (node (s·i, s·j) at the centre
    of texel (i, j)), interpolated bilinearly and wrapped, so the sample
    tiles; it is shifted to zero mean, so the reference plane z = 0 (the
    plane the texels are on, the one a rectification would map) is the mean
    surface.  Local normals n = (−∂h/∂x, −∂h/∂y, 1)/‖·‖ come from periodic
    central differences.  The default is a seeded plain weave
    (:func:`_plain_weave`, thread pitch 8–14 texels, height 2–3.5 texels)
    with fine fibre bumps; ``height`` (and ``albedo``, ``alpha``) override it.

    Masking / parallax.  Texel (x, y) is the point (x, y, 0) of the
    reference plane; it shows the first surface point that the view ray
    through it hits, found by marching from the top of the relief along −ω_r
    in horizontal steps of ≤ ½ texel, refined by a secant step.  At normal
    view that is the point below (or above) the texel; at oblique views
    points above the mean shift toward the camera, points below away from
    it, and crests hide valleys.  A march is cut after max(rows, cols)
    texels of horizontal travel (only at near-grazing views); the point
    where it stops is shown.

    Self-shadowing.  A surface point is lit if the ray toward ω_i clears the
    height field.  :meth:`shadow_maps` tests this at the texel centres (one
    map per light, computed once for a set of lights and kept for the next
    call with the same lights, as a stripe-by-stripe render makes); the map
    is interpolated bilinearly at the visible point.  No ambient light:
    shadowed is 0.

    Shading.  The local BRDF is :func:`microfacet_brdf` with metalness 0 —
    Lambert of a spatially varying albedo plus a mild GGX lobe with F0 =
    0.04 — at the local normal.  The BTF value is reflected radiance over
    the irradiance the light gives at normal incidence of the *reference
    plane*, so the value is

        f_r(ω_i, ω_r; n) · max(0, n·ω_i) · lit

    (radiance is constant along the view ray, so no further factor enters);
    for a flat field it is f_r·cos θ_i.  Views or lights below the reference
    plane's horizon give 0.
    """

    name = "heightfield"

    def __init__(self, rows: int, cols: int, seed: int = 0, *, height=None, albedo=None, alpha=None,
                 oversample: int = 2):
        self.rows, self.cols = int(rows), int(cols)
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"the material needs at least one texel, got {rows}×{cols}")
        if height is None:
            s = int(oversample)
            if s < 1:
                raise ValueError(f"oversample must be ≥ 1, got {oversample}")
            h, a, al = _plain_weave(self.rows, self.cols, s, np.random.default_rng([seed, 0x4EF1]))
        else:
            h = np.asarray(height, dtype=np.float64)
            s = h.shape[0] // self.rows if h.ndim == 2 else 0
            if h.ndim != 2 or s < 1 or h.shape != (self.rows * s, self.cols * s):
                raise ValueError(f"height must be (k·{rows}, k·{cols}) for an integer k ≥ 1, got {h.shape}")
            if not np.all(np.isfinite(h)):
                raise ValueError("height must be finite")
            a, al = np.full(h.shape + (3,), 0.5), np.full(h.shape, 0.3)
        shape = h.shape
        if albedo is not None:
            a = np.broadcast_to(np.asarray(albedo, dtype=np.float64), shape + (3,))
        if alpha is not None:
            al = np.broadcast_to(np.asarray(alpha, dtype=np.float64), shape)
        self.oversample = s
        self.height = h - h.mean()  # the reference plane z = 0 is the mean height
        self.albedo = np.ascontiguousarray(a, dtype=np.float64)
        self.alpha = np.ascontiguousarray(al, dtype=np.float64)
        spacing = 2.0 / s  # central differences over two nodes
        hx = (np.roll(self.height, -1, axis=1) - np.roll(self.height, 1, axis=1)) / spacing
        hy = (np.roll(self.height, -1, axis=0) - np.roll(self.height, 1, axis=0)) / spacing
        n = np.stack([-hx, -hy, np.ones(shape)], axis=-1)
        self.normal = n / np.linalg.norm(n, axis=-1, keepdims=True)
        self._top = float(self.height.max())
        self._relief = self._top - float(self.height.min())
        self._step = min(0.5, 1.0 / s)  # march step, texels
        self._reach = float(max(self.rows, self.cols))  # longest march, texels
        self._shadow_memo: tuple[bytes, np.ndarray] | None = None

    # -- geometry ------------------------------------------------------------
    def _h(self, y, x):
        return _sample_periodic(self.height, self.oversample, y, x)

    def visible_points(self, views, rows=slice(None)) -> np.ndarray:
        """(y, x) in texel units (unwrapped) of the surface point each texel of
        ``rows`` shows from each view: (V, r, cols, 2)."""
        views = _directions(views, "views")
        row_idx = np.arange(self.rows)[rows]
        y0, x0 = np.meshgrid(row_idx.astype(np.float64), np.arange(self.cols, dtype=np.float64), indexing="ij")
        out = np.empty((len(views), len(row_idx), self.cols, 2))
        out[..., 0], out[..., 1] = y0, x0
        top = self._top
        for v, w in enumerate(views):
            sin, cz = float(np.hypot(w[0], w[1])), float(w[2])
            if cz <= 0.0 or sin == 0.0 or self._relief == 0.0:
                continue  # vertical ray (or unseen, or flat at z = 0): the point below the texel
            travel = min(self._relief * sin / cz, self._reach)
            n = int(np.ceil(travel / self._step))
            depth_end = travel * cz / sin
            gy, gx = w[1] / cz, w[0] / cz  # horizontal offset from the texel per unit height
            step = depth_end / n
            # The ray through (x, y, 0) at height z is at (x, y) + z·(g_x, g_y);
            # march z down from the top, f = z − h(x, y) > 0 while above the surface.
            f_prev = top - self._h(y0 + top * gy, x0 + top * gx)
            found = f_prev <= 0.0
            depth = np.where(found, 0.0, depth_end)
            for k in range(1, n + 1):
                z = top - k * step
                f = z - self._h(y0 + z * gy, x0 + z * gx)
                new = (f <= 0.0) & ~found
                if new.any():
                    t = f_prev[new] / (f_prev[new] - f[new])  # secant between steps k − 1 and k
                    depth[new] = (k - 1 + t) * step
                    found |= new
                    if found.all():
                        break
                f_prev = f
            z = top - depth
            out[v, ..., 0] = y0 + z * gy
            out[v, ..., 1] = x0 + z * gx
        return out

    def shadow_maps(self, lights) -> np.ndarray:
        """Lit (1) or shadowed (0) at every texel centre's surface point, per
        light: (L, rows, cols) float64.  Light below the horizon: 0."""
        lights = _directions(lights, "lights")
        key = lights.tobytes()
        if self._shadow_memo is not None and self._shadow_memo[0] == key:
            return self._shadow_memo[1]
        s = self.oversample
        h0 = self.height[::s, ::s]
        y0, x0 = np.meshgrid(np.arange(self.rows, dtype=np.float64), np.arange(self.cols, dtype=np.float64),
                             indexing="ij")
        y0, x0, h0 = y0.ravel(), x0.ravel(), h0.ravel()
        top = self._top
        eps = 1e-9 * max(1.0, self._relief)
        maps = np.zeros((len(lights), self.rows * self.cols))
        for l, w in enumerate(lights):
            sin, cz = float(np.hypot(w[0], w[1])), float(w[2])
            if cz <= 0.0:
                continue
            lit = np.ones(h0.shape, bool)
            if sin > 0.0 and self._relief > 0.0:
                cot, uy, ux = cz / sin, w[1] / sin, w[0] / sin
                n = int(np.ceil(min(self._relief / cot, self._reach) / self._step))
                live = np.arange(h0.size)  # not yet blocked, ray still below the top
                for k in range(1, n + 1):
                    d = k * self._step
                    z = h0[live] + d * cot
                    below = z < top
                    live, z = live[below], z[below]
                    if live.size == 0:
                        break
                    blocked = self._h(y0[live] + d * uy, x0[live] + d * ux) > z + eps
                    lit[live[blocked]] = False
                    live = live[~blocked]
            maps[l] = lit
        maps = maps.reshape(len(lights), self.rows, self.cols)
        maps.flags.writeable = False  # shared with the memo
        self._shadow_memo = (key, maps)
        return maps

    def __getstate__(self):  # the memo is not worth sending to a worker process
        state = dict(self.__dict__)
        state["_shadow_memo"] = None
        return state

    # -- values --------------------------------------------------------------
    def values(self, views, lights, rows=slice(None)) -> np.ndarray:
        """BTF values (V, L, r, cols, 3) of texel rows ``rows``; see the module docstring."""
        views, lights = _directions(views, "views"), _directions(lights, "lights")
        pts = self.visible_points(views, rows)  # (V, r, c, 2)
        V, r, c = pts.shape[:3]
        maps = self.shadow_maps(lights).reshape(len(lights), -1)
        s = self.oversample
        idx, w = _bilinear(self.height.shape, s, pts[..., 0], pts[..., 1])
        shape = (V, r, c)
        normal = _gather(self.normal.reshape(-1, 3), idx, w)
        normal = (normal / np.linalg.norm(normal, axis=-1, keepdims=True)).reshape(shape + (3,))
        albedo = _gather(self.albedo.reshape(-1, 3), idx, w).reshape(shape + (3,))
        alpha = _gather(self.alpha.ravel(), idx, w).reshape(shape)
        idx_t, w_t = _bilinear((self.rows, self.cols), 1, pts[..., 0], pts[..., 1])
        # The local BRDF of microfacet_brdf with metalness 0, its pieces
        # hoisted out of the loop over lights: F0 = 0.04 for every channel,
        # so Fresnel depends on the direction pair only.
        diffuse = albedo / np.pi
        cr = _dot(normal, views[:, None, None, :])  # (V, r, c)
        facing = cr > 0.0
        cr = np.clip(cr, 0.0, 1.0)
        out = np.zeros((V, len(lights), r, c, 3))
        seen = views[:, 2] > 0.0
        for l, wi in enumerate(lights):
            if wi[2] <= 0.0:
                continue
            lit = _gather(maps[l], idx_t, w_t).reshape(shape)
            ci = _dot(normal, wi)
            irradiance = np.where(facing & (ci > 0.0), ci, 0.0) * lit  # max(0, n·ω_i)·lit, 0 if n·ω_r ≤ 0
            hv = wi[None, :] + views
            h = hv / np.maximum(np.sqrt(_dot(hv, hv)), 1e-300)[:, None]  # (V, 3)
            fresnel = schlick_fresnel(_dot(wi[None, :], h), DIELECTRIC_F0)[:, 0]  # (V,)
            ch = _dot(normal, h[:, None, None, :])
            spec = ggx_distribution(ch, alpha) * _smith_visibility(np.clip(ci, 0.0, 1.0), cr, alpha)
            spec *= fresnel[:, None, None] * irradiance
            np.multiply(diffuse, irradiance[..., None], out=out[:, l])
            out[:, l] += spec[..., None]
        out[~seen] = 0.0
        return out
