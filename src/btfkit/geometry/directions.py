"""Direction sets on the upper hemisphere and (θ, φ) conversions.

Conventions (DESIGN.md): directions are unit vectors pointing away from the
surface, θ measured from +z, φ from +x towards +y, radians in code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "DirectionSet",
    "spherical_to_vector",
    "vector_to_spherical",
    "dome_rings",
    "bonn81",
    "BONN81_RINGS",
    "mean_directions",
]


def spherical_to_vector(theta, phi) -> np.ndarray:
    """Unit vector (x, y, z) for inclination ``theta`` and azimuth ``phi``.

    x = sin θ cos φ, y = sin θ sin φ, z = cos θ.

    Parameters
    ----------
    theta, phi : array_like
        Radians; they broadcast against each other.

    Returns
    -------
    ndarray, shape (..., 3)
        The last axis is xyz.

    Examples
    --------
    >>> import numpy as np
    >>> spherical_to_vector(np.pi / 2, np.pi / 2).round(12).tolist()
    [0.0, 1.0, 0.0]
    """
    theta, phi = np.broadcast_arrays(np.asarray(theta, dtype=np.float64), np.asarray(phi, dtype=np.float64))
    s = np.sin(theta)
    return np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=-1)


def vector_to_spherical(v) -> tuple[np.ndarray, np.ndarray]:
    """(θ, φ) of vectors ``v``; they need not be unit length.

    φ is 0 at the poles (where it is undefined); a zero vector gives θ = 0.

    Parameters
    ----------
    v : array_like, shape (..., 3)

    Returns
    -------
    theta : ndarray, shape (...)
        In [0, π].
    phi : ndarray, shape (...)
        In [0, 2π).

    Examples
    --------
    >>> import numpy as np
    >>> th, ph = vector_to_spherical([0.0, -2.0, 0.0])
    >>> float(np.degrees(th)), float(np.degrees(ph))
    (90.0, 270.0)
    """
    v = np.asarray(v, dtype=np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    rho = np.hypot(x, y)
    theta = np.arctan2(rho, z)
    phi = np.mod(np.arctan2(y, x), 2.0 * np.pi)
    phi = np.where(rho > 0, phi, 0.0)
    # mod can return exactly 2π for tiny negative angles
    phi = np.where(phi >= 2.0 * np.pi, 0.0, phi)
    return theta, phi


@dataclass(frozen=True)
class DirectionSet:
    """An ordered set of directions on the hemisphere (θ, φ in radians)."""

    name: str
    theta: np.ndarray
    phi: np.ndarray

    def __post_init__(self):
        theta = np.asarray(self.theta, dtype=np.float64).reshape(-1)
        phi = np.asarray(self.phi, dtype=np.float64).reshape(-1)
        if theta.shape != phi.shape:
            raise ValueError("theta and phi must have the same length")
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "phi", phi)

    def __len__(self) -> int:
        return self.theta.size

    @property
    def vectors(self) -> np.ndarray:
        """Unit vectors, shape (n, 3)."""
        return spherical_to_vector(self.theta, self.phi)

    @classmethod
    def from_vectors(cls, name: str, vectors) -> "DirectionSet":
        theta, phi = vector_to_spherical(vectors)
        return cls(name, theta, phi)

    def nearest(self, v) -> np.ndarray:
        """Index of the direction nearest (largest dot product) to each of ``v``."""
        v = np.asarray(v, dtype=np.float64)
        v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        return np.argmax(v @ self.vectors.T, axis=-1)


def dome_rings(name: str, rings) -> DirectionSet:
    """Directions on rings of constant θ.

    Within a ring φ = offset + 360°·k/n, k = 0..n-1, ring by ring in the
    given order, φ ascending.

    Parameters
    ----------
    name : str
        The set's name.
    rings : sequence of tuple
        ``(theta_deg, count)`` or ``(theta_deg, count, phi_offset_deg)``.

    Returns
    -------
    DirectionSet
    """
    thetas, phis = [], []
    for ring in rings:
        theta_deg, count = ring[0], int(ring[1])
        offset = ring[2] if len(ring) > 2 else 0.0
        k = np.arange(count)
        thetas.append(np.full(count, np.deg2rad(theta_deg)))
        phis.append(np.deg2rad(offset + 360.0 * k / count))
    return DirectionSet(name, np.concatenate(thetas), np.concatenate(phis))


#: The Bonn 81 sampling (UBO2003): rings θ = 0..75° in 15° steps.
BONN81_RINGS = ((0.0, 1), (15.0, 6), (30.0, 12), (45.0, 18), (60.0, 20), (75.0, 24))


def bonn81() -> DirectionSet:
    """The 81-direction Bonn sampling used by the UBO2003 database.

    Rings θ = 0, 15, 30, 45, 60, 75° with 1, 6, 12, 18, 20, 24 directions.

    Returns
    -------
    DirectionSet

    Examples
    --------
    >>> d = bonn81()
    >>> d.vectors.shape
    (81, 3)
    """
    return dome_rings("bonn81", BONN81_RINGS)


def mean_directions(dirs) -> np.ndarray:
    """Each direction of a per-texel table seen from the sample as a whole.

    Parameters
    ----------
    dirs : array_like, shape (N, rows, cols, 3)
        Per-texel unit vectors, as a cube stores them.

    Returns
    -------
    ndarray, shape (N, 3)
        The normalised mean over texels.
    """
    d = np.asarray(dirs, dtype=np.float64)
    m = d.reshape(d.shape[0], -1, 3).mean(axis=1)
    return m / np.linalg.norm(m, axis=1, keepdims=True)
