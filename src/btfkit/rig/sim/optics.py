"""What a simulated camera sees: the sample and its holder under a point light.

Radiometry (Pharr, Jakob & Humphreys, "Physically Based Rendering", 4th ed.:
the reflection equation, §4.3; point lights, §12.1): a point light of intensity I at
position x_l gives a surface point x the irradiance I/d² at normal
incidence, d = |x_l − x|, and the radiance reflected towards the camera is

    L(x → camera) = I/d² · f_r(ω_i, ω_r) · max(0, cos θ_i)
                  = I/d² · btf_value(params(x), ω_i, ω_r, cos_included=True),

ω_i = (x_l − x)/d and ω_r = (c − x)/|c − x| from the *exact* surface point x
to the light and to the camera centre c.  A pixel's value is the mean of L
over S×S sub-pixel rays on a regular stratified grid (offsets (k + ½)/S − ½
pixel, pixel centres at integer coordinates), each ray intersected with the
plane z = 0.  The sample's material is constant over each texel (nearest
texel), the holder is Lambertian (BRDF = albedo/π, see :mod:`.markers`), and
rays that miss the holder, or a camera below the plane, give 0.  Nothing
shadows or occludes anything: the scene is flat.

A :class:`CameraFootprint` holds everything that depends only on the camera
(where each sub-sample lands, which texel or holder albedo it sees, ω_r), so
every further light costs only the shading in :func:`render_radiance`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from btfkit.geometry import PinholeCamera, SampleGrid
from btfkit.reflectance import LafortuneParams, btf_value

from .markers import MarkerLayout, marker_albedo

__all__ = [
    "SimScene",
    "SampleHits",
    "CameraFootprint",
    "camera_footprint",
    "render_radiance",
    "texel_directions",
    "texel_irradiance_normal",
]

# Shading works through the sub-samples this many at a time to bound memory:
# a float32 (n, 3) temporary is 3 MB at 2¹⁸ and about ten are alive at once.
_SHADE_BLOCK = 1 << 18
# Smallest squared light distance (m²): keeps a light placed exactly on the
# plane finite (cos θ_i = 0 there, so the radiance is 0).
_MIN_D2 = 1e-18


@dataclass
class SimScene:
    """The sample grid, its per-texel material (texel shape (rows, cols)) and
    the markers on the holder."""

    grid: SampleGrid
    material: LafortuneParams
    markers: MarkerLayout

    def __post_init__(self):
        shape = (self.grid.rows, self.grid.cols)
        if np.shape(self.material.rho_d) != shape + (3,):
            raise ValueError(f"material must have texel shape {shape} and 3 channels")


@dataclass
class SampleHits:
    """Sub-samples of one kind (texel or holder), in pixel order.

    pixel (n,) int32 flat index y·W + x; point (n, 3) float32 where the ray
    meets z = 0; view (n, 3) float32 unit ω_r; index (n,) int32 flat texel
    index row·cols + col (texel hits) or −1 (holder hits); albedo (n,)
    float32 holder albedo (holder hits) or 0 (texel hits).
    """

    pixel: np.ndarray
    point: np.ndarray
    view: np.ndarray
    index: np.ndarray
    albedo: np.ndarray

    def __len__(self) -> int:
        return int(self.pixel.size)


@dataclass
class CameraFootprint:
    """Per-camera precomputation for :func:`render_radiance`."""

    width: int
    height: int
    supersample: int
    camera_centre: np.ndarray
    texels: SampleHits
    holder: SampleHits

    @property
    def nbytes(self) -> int:
        return sum(
            a.nbytes for h in (self.texels, self.holder) for a in (h.pixel, h.point, h.view, h.index, h.albedo)
        )


def _subpixel_rays(y0: int, y1: int, width: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel positions (n, 2) of pixel rows y0..y1−1 on an S×S stratified
    grid, in pixel-major order, and the flat pixel index (n,) of each."""
    off = (np.arange(s) + 0.5) / s - 0.5
    py = np.arange(y0, y1)[:, None, None, None] + off[None, None, :, None]
    px = np.arange(width)[None, :, None, None] + off[None, None, None, :]
    py, px = np.broadcast_arrays(py, px)
    pixel = (np.arange(y0, y1)[:, None] * width + np.arange(width)[None, :])[:, :, None, None]
    return np.stack([px.ravel(), py.ravel()], axis=-1), np.broadcast_to(pixel, px.shape).ravel()


def _hits(pixel, point, view, index, albedo) -> SampleHits:
    return SampleHits(
        pixel.astype(np.int32), point.astype(np.float32), view.astype(np.float32),
        index.astype(np.int32), albedo.astype(np.float32),
    )


def _concat(parts: list[SampleHits]) -> SampleHits:
    if not parts:
        return _hits(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    return SampleHits(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(SampleHits)))


def _trace_rows(scene: SimScene, camera: PinholeCamera, y0: int, y1: int, s: int):
    """Texel and holder hits of the sub-pixel rays of rows y0..y1−1."""
    grid = scene.grid
    hx, hy = scene.markers.holder_half_extent
    rays, pixel = _subpixel_rays(y0, y1, int(camera.width), s)
    pts, ok = camera.intersect_plane_z0(rays)
    ok &= (np.abs(pts[:, 0]) <= hx) & (np.abs(pts[:, 1]) <= hy)
    pts, pixel = pts[ok], pixel[ok]
    pts[:, 2] = 0.0  # on the plane by construction; rounding left ±1e-17
    view = camera.centre - pts
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    on = (np.abs(pts[:, 0]) < grid.width / 2) & (np.abs(pts[:, 1]) < grid.height / 2)
    row, col = grid.xy_to_texel(pts[on, 0], pts[on, 1])  # integer = texel centre: round
    row = np.clip(np.rint(row), 0, grid.rows - 1)
    col = np.clip(np.rint(col), 0, grid.cols - 1)
    texels = _hits(pixel[on], pts[on], view[on], row * grid.cols + col, np.zeros(int(on.sum())))
    off = ~on
    albedo = marker_albedo(scene.markers, pts[off, 0], pts[off, 1])
    holder = _hits(pixel[off], pts[off], view[off], np.full(int(off.sum()), -1), albedo)
    return texels, holder


def camera_footprint(
    scene: SimScene, camera: PinholeCamera, supersample: int = 3, block_rows: int = 32
) -> CameraFootprint:
    """Trace ``supersample``² rays per pixel of ``camera`` to the plane z = 0
    and record which texel or holder point each one sees (``block_rows``
    pixel rows at a time, to bound memory)."""
    s = int(supersample)
    if s < 1:
        raise ValueError("supersample must be ≥ 1")
    w, h = int(camera.width), int(camera.height)
    texels, holder = [], []
    if camera.centre[2] > 0:  # the plane is one-sided: seen only from above
        for y0 in range(0, h, block_rows):
            t, o = _trace_rows(scene, camera, y0, min(h, y0 + block_rows), s)
            texels.append(t)
            holder.append(o)
    return CameraFootprint(w, h, s, camera.centre, _concat(texels), _concat(holder))


def _light_vectors(point, light_position):
    v = light_position.astype(np.float32) - point
    d2 = np.maximum(np.einsum("ij,ij->i", v, v), np.float32(_MIN_D2))
    return v / np.sqrt(d2)[:, None], d2


def render_radiance(
    scene: SimScene, footprint: CameraFootprint, light_position, light_intensity
) -> np.ndarray:
    """Linear radiance (H, W, 3) float32 that reaches each pixel (formula in
    the module docstring) from a point light at ``light_position`` (3,) with
    RGB intensity ``light_intensity`` (3,)."""
    lp = np.asarray(light_position, dtype=np.float64).reshape(3)
    li = np.asarray(light_intensity, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(lp)) and np.all(np.isfinite(li)) and np.all(li >= 0)):
        raise ValueError("light position must be finite and intensity finite and ≥ 0")
    n_pix = footprint.width * footprint.height
    acc = np.zeros((3, n_pix))
    m = scene.material
    k = m.n_lobes
    flat = LafortuneParams(
        np.asarray(m.rho_d, np.float32).reshape(-1, 3),
        np.asarray(m.rho_s, np.float32).reshape(-1, 3),
        np.asarray(m.lobe_c, np.float32).reshape(-1, k, 3),
        np.asarray(m.lobe_n, np.float32).reshape(-1, k),
    )
    li32 = li.astype(np.float32)

    def accumulate(pixel, radiance):
        for c in range(3):
            acc[c] += np.bincount(pixel, weights=radiance[:, c], minlength=n_pix)

    hits = footprint.texels
    for a in range(0, len(hits), _SHADE_BLOCK):
        sl = slice(a, a + _SHADE_BLOCK)
        wi, d2 = _light_vectors(hits.point[sl], lp)
        f = btf_value(flat[hits.index[sl]], wi, hits.view[sl], cos_included=True)
        accumulate(hits.pixel[sl], f * (li32 / d2[:, None]))

    hits = footprint.holder
    for a in range(0, len(hits), _SHADE_BLOCK):
        sl = slice(a, a + _SHADE_BLOCK)
        wi, d2 = _light_vectors(hits.point[sl], lp)
        f = hits.albedo[sl] / np.float32(np.pi) * np.maximum(wi[:, 2], 0.0)
        accumulate(hits.pixel[sl], (f / d2)[:, None] * li32)

    acc /= footprint.supersample**2
    return acc.T.reshape(footprint.height, footprint.width, 3).astype(np.float32)


def texel_directions(grid: SampleGrid, point) -> np.ndarray:
    """Unit vectors (rows, cols, 3) from each texel centre to ``point`` (3,)."""
    return grid.directions_to(point)[0]


def texel_irradiance_normal(grid: SampleGrid, light_position, intensity) -> np.ndarray:
    """I/d² (rows, cols, 3): the irradiance a point light of RGB intensity
    ``intensity`` gives at normal incidence at each texel centre."""
    d = grid.directions_to(light_position)[1]
    return np.asarray(intensity, dtype=np.float64).reshape(3) / (d**2)[..., None]
