"""Pinhole camera with OpenCV's distortion model.

World points X map to camera coordinates X_c = R·X + t (R, t: world → camera,
OpenCV convention: x right, y down, z forward), then to pixels with the
intrinsic matrix K and distortion coefficients (k1, k2, p1, p2[, k3, ...]) as
``cv2.projectPoints`` defines them.  Pixel centres are at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["PinholeCamera", "look_at"]


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World → camera rotation and translation for a camera at ``eye`` looking at ``target``.

    The image's "up" (−y) points as close to ``up`` as possible; when the
    view is parallel to ``up`` the world +y axis is used.

    Parameters
    ----------
    eye, target : array_like, shape (3,)
        The camera centre and the point it looks at (world frame, metres).
    up : array_like, shape (3,)
        The world direction the image's up should follow.

    Returns
    -------
    R : ndarray, shape (3, 3)
        World → camera rotation (camera z along the view, OpenCV's convention).
    t : ndarray, shape (3,)
        Translation: ``x_cam = R @ x_world + t``.

    Examples
    --------
    >>> R, t = look_at([0, 0, 1], [0, 0, 0], up=(0, 1, 0))
    >>> (R @ [0, 0, 0] + t).round(12).tolist()  # the target lies on the optical axis, 1 m ahead
    [0.0, 0.0, 1.0]
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    t = -R @ eye
    return R, t


@dataclass
class PinholeCamera:
    """A calibrated camera: intrinsics K (3×3), distortion, pose R, t, image size."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = field(default="camera")

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates, −Rᵀt."""
        return -self.R.T @ self.t

    def to_camera(self, points) -> np.ndarray:
        """World points (..., 3) to camera coordinates."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def project(self, points) -> np.ndarray:
        """Pixel coordinates (..., 2) of world points (..., 3), with distortion."""
        pts = np.asarray(points, dtype=np.float64)
        shape = pts.shape[:-1]
        rvec, _ = cv2.Rodrigues(self.R)
        px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, self.t, self.K, self.dist)
        return px.reshape(*shape, 2)

    def undistort_normalized(self, pixels) -> np.ndarray:
        """Ideal normalised coordinates (x/z, y/z) of pixels (..., 2)."""
        px = np.asarray(pixels, dtype=np.float64)
        shape = px.shape[:-1]
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
        und = cv2.undistortPoints(
            px.reshape(-1, 1, 2), self.K, self.dist, None, None, None, criteria
        )
        return und.reshape(*shape, 2)

    def pixel_rays(self, pixels) -> np.ndarray:
        """Unit ray directions in world coordinates through pixels (..., 2)."""
        xy = self.undistort_normalized(pixels)
        d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d @ self.R  # camera → world: Rᵀ·d, written for row vectors

    def intersect_plane_z0(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """World points where pixel rays meet the plane z = 0, and a mask of
        rays that meet it in front of the camera."""
        d = self.pixel_rays(pixels)
        c = self.centre
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -c[2] / d[..., 2]
        ok = np.isfinite(s) & (s > 0)
        s = np.where(ok, s, 0.0)
        return c + s[..., None] * d, ok
