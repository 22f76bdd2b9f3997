"""Mirror geometry: where a curved mirror shows a point's reflection."""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

__all__ = ["specular_point"]


def specular_point(centre, radius: float, eye, light) -> np.ndarray:
    """The point of a mirror sphere where ``eye`` sees the image of a point at ``light``.

    Parameters
    ----------
    centre : array_like, shape (3,)
    radius : float
    eye, light : array_like, shape (3,)
        Both outside the sphere.

    Returns
    -------
    ndarray, shape (3,)
        On the sphere, where the surface normal bisects the directions to ``eye`` and ``light``.
    """
    o = np.asarray(centre, np.float64)
    c = np.asarray(eye, np.float64) - o
    l = np.asarray(light, np.float64) - o
    uc = c / np.linalg.norm(c)
    w = l - uc * np.dot(l, uc)
    if np.linalg.norm(w) < 1e-12 * np.linalg.norm(l):  # light behind or at the eye: normal towards the eye
        return o + radius * uc
    uw = w / np.linalg.norm(w)
    end = np.arctan2(np.dot(l, uw), np.dot(l, uc))  # angle of the light direction from uc

    def mismatch(a):
        n = np.cos(a) * uc + np.sin(a) * uw
        p = radius * n
        to_c, to_l = c - p, l - p
        return np.dot(n, to_c) / np.linalg.norm(to_c) - np.dot(n, to_l) / np.linalg.norm(to_l)

    a = brentq(mismatch, 0.0, end, xtol=1e-14)
    return o + radius * (np.cos(a) * uc + np.sin(a) * uw)
