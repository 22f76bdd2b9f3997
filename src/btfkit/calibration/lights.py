"""Light positions: the dome's nominal geometry refined from highlights on
a mirror sphere of known radius and position.

A point light L seen in a mirror sphere (centre O, radius r) by a camera at
C appears at the sphere point P whose normal n = (P − O)/r bisects the
directions to C and to L (law of reflection).  P lies on the great circle
through the directions of C and L seen from O; :func:`specular_point` finds
its angle there by bracketing (Brent's method).

One camera fixes only the reflected ray; the rays of several cameras (and
spheres) meet at L but, leaving a sphere a few centimetres wide, are nearly
parallel, so their crossing is poorly determined along the ray.  The
estimate therefore combines the highlights with the dome geometry as a
Gaussian prior: it minimises

    Σ_k |π_k(P_k(L)) − q_k|² / σ_q²  +  |L − L_nominal|² / σ_prior²

over L (3 unknowns, ``scipy.optimize.least_squares``), q_k the highlight
centroid in camera k, π_k its projection; the covariance of L is (JᵀJ)⁻¹ of
the whitened problem.  The highlights fix L across the rays; the prior
carries it along them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ..errors import DataError, FitError
from ..geometry import PinholeCamera
from ..geometry.mirror import specular_point  # noqa: F401  (part of this module's API)

__all__ = ["specular_point", "highlight_centroid", "LightResult", "locate_light"]


def highlight_centroid(image, window: int = 7, threshold: float = 0.5) -> np.ndarray:
    """Sub-pixel position (x, y) of the brightest blob: the intensity-weighted
    centroid, above ``threshold`` × (peak − background), of the
    (2·window+1)² neighbourhood of the maximum.  Raises DataError on an
    image without a highlight."""
    img = np.asarray(image, np.float64)
    if img.ndim == 3:
        img = img.mean(axis=2)
    img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    y, x = np.unravel_index(np.argmax(img), img.shape)
    y0, y1, x0, x1 = max(0, y - window), min(img.shape[0], y + window + 1), max(0, x - window), min(img.shape[1], x + window + 1)
    patch = img[y0:y1, x0:x1]
    bg = float(np.median(img))
    peak = float(patch.max())
    if not peak > bg or peak - bg < 1e-6 * max(abs(peak), 1e-30):
        raise DataError("no highlight found (flat image)")
    w = np.clip(patch - (bg + threshold * (peak - bg)), 0.0, None)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    return np.array([np.sum(w * xx) / np.sum(w), np.sum(w * yy) / np.sum(w)])


@dataclass
class LightResult:
    position: np.ndarray
    covariance: np.ndarray
    rms_px: float
    n_observations: int

    @property
    def sigma_mm(self) -> float:
        """RMS-over-axes 1-σ of the position, millimetres."""
        return float(1000 * np.sqrt(np.trace(self.covariance) / 3))


def locate_light(
    observations: list[tuple[PinholeCamera, np.ndarray, np.ndarray, float]],
    nominal,
    *,
    prior_sigma_m: float = 0.01,
    pixel_sigma: float = 0.1,
    name: str = "light",
) -> LightResult:
    """Light position from highlights on mirror spheres.

    Parameters
    ----------
    observations : list of tuple
        (camera, highlight pixel (2,), sphere centre (3,), sphere radius) for
        every camera × sphere that saw the light.
    nominal : array_like, shape (3,)
        The dome geometry's position: the prior.
    prior_sigma_m : float
        The prior's σ per axis (metres).
    pixel_sigma : float
        The highlight pixels' σ.
    name : str
        The light's name in messages.

    Returns
    -------
    LightResult
        The position, its covariance and residuals.
    """
    if len(observations) < 1:
        raise FitError(f"{name}: no highlight observations")
    L0 = np.asarray(nominal, np.float64)

    def residuals(L):
        out = []
        for cam, q, o, r in observations:
            p = specular_point(o, r, cam.centre, L)
            out.append((cam.project(p) - np.asarray(q, np.float64)) / pixel_sigma)
        out.append((L - L0) / prior_sigma_m)
        return np.concatenate(out)

    sol = least_squares(residuals, L0, x_scale=prior_sigma_m, diff_step=1e-7, xtol=1e-12, ftol=1e-12)
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        raise FitError(f"{name}: position not determined") from None
    res_px = sol.fun[:-3] * pixel_sigma
    return LightResult(sol.x, cov, float(np.sqrt(np.mean(res_px.reshape(-1, 2) ** 2) * 2)), len(observations))
