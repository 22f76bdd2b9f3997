"""A mirror sphere on the holder, seen by a simulated camera under one light.

The light is a small emitting disc-like ball of radius ``light_radius``
(an LED behind a diffuser) of radiance 1; the sphere is a perfect mirror
(Fresnel and the sphere's own tint ignored) that reflects a dark dome of
radiance ``dome_radiance`` elsewhere; rays that miss the sphere see 0.
Each pixel is the mean of S×S stratified sub-pixel rays (as in
:mod:`.optics`), traced only in the box of pixels that holds the sphere; the image is then blurred by a Gaussian PSF and given
Gaussian noise.  Ground truth: the pixel where the camera model projects the
exact specular point of the light's centre
(:func:`btfkit.geometry.mirror.specular_point`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...geometry import PinholeCamera
from .board import _subpixel_rays

__all__ = ["MirrorSphereView", "render_mirror_sphere"]

_BLOCK_ROWS = 32


@dataclass
class MirrorSphereView:
    image: np.ndarray  # (H, W) float32 linear
    highlight: np.ndarray  # (2,) true pixel of the light's specular point
    specular_point: np.ndarray  # (3,)


def _sphere_box(camera: PinholeCamera, centre, radius: float, margin: float) -> tuple[int, int, int, int]:
    """Pixel columns x0..x1 and rows y0..y1 (end exclusive) that hold the
    sphere's image: the projected corners of a cube around it, grown so that
    it holds the silhouette cone (half-angle asin(r/d) > r/d), plus
    ``margin`` pixels for blur and the lens's bending of the cube's edges.
    Rays outside it miss the sphere and see 0.  The whole image when the
    camera is inside the cube."""
    w, h = int(camera.width), int(camera.height)
    d = float(np.linalg.norm(camera.centre - centre))
    grow = 1.05 * d / np.sqrt(max(d * d - radius * radius, 1e-300))
    corners = centre + radius * grow * np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    if d <= 2 * radius or np.any(camera.to_camera(corners)[:, 2] <= 0):
        return 0, w, 0, h
    q = camera.project(corners)
    x0, y0 = np.floor(q.min(axis=0) - margin).astype(int)
    x1, y1 = np.ceil(q.max(axis=0) + margin).astype(int) + 1
    x0, x1, y0, y1 = max(0, x0), min(w, x1), max(0, y0), min(h, y1)
    return (x0, max(x0, x1), y0, max(y0, y1))


def render_mirror_sphere(
    camera: PinholeCamera,
    centre,
    radius: float,
    light_position,
    *,
    light_radius: float = 0.02,
    dome_radiance: float = 0.02,
    supersample: int = 4,
    blur_sigma_px: float = 1.0,
    noise: float = 1e-4,
    seed: int = 0,
) -> MirrorSphereView:
    """Render the mirror sphere (``centre``, ``radius``, metres) lit by a
    light at ``light_position`` through ``camera``."""
    from ...geometry.mirror import specular_point

    o = np.asarray(centre, np.float64)
    L = np.asarray(light_position, np.float64)
    c = camera.centre
    w, h, s = int(camera.width), int(camera.height), int(supersample)
    img = np.zeros((h, w))
    bx0, bx1, by0, by1 = _sphere_box(camera, o, radius, margin=3.0 * float(blur_sigma_px) + 3.0)
    for y0 in range(by0, by1, _BLOCK_ROWS):
        y1 = min(by1, y0 + _BLOCK_ROWS)
        d = _subpixel_rays(camera, y0, y1, s, bx0, bx1)
        oc = c - o
        b = d @ oc
        disc = b**2 - (oc @ oc - radius**2)
        hit = disc > 0
        tt = -b - np.sqrt(np.where(hit, disc, 0.0))
        hit &= tt > 0
        p = c + tt[:, None] * d
        n = (p - o) / radius
        r = d - 2 * np.sum(d * n, axis=1, keepdims=True) * n
        v = L - p
        along = np.sum(v * r, axis=1)
        miss = np.linalg.norm(v - along[:, None] * r, axis=1)
        lit = hit & (along > 0) & (miss < light_radius)
        val = np.where(hit, dome_radiance, 0.0)
        val[lit] = 1.0
        img[y0:y1, bx0:bx1] = val.reshape(y1 - y0, bx1 - bx0, s * s).mean(axis=-1)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma_px))
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    sp = specular_point(o, radius, c, L)
    return MirrorSphereView(img.astype(np.float32), camera.project(sp), sp)
