"""Directions, frames and camera models.  Imports nothing else of btfkit."""

from .directions import (
    DirectionSet,
    bonn81,
    dome_rings,
    mean_directions,
    spherical_to_vector,
    vector_to_spherical,
)
from .camera import PinholeCamera, look_at
from .frames import SampleGrid

__all__ = [
    "DirectionSet",
    "bonn81",
    "dome_rings",
    "mean_directions",
    "spherical_to_vector",
    "vector_to_spherical",
    "PinholeCamera",
    "look_at",
    "SampleGrid",
]
