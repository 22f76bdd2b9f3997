"""Synthetic Bonn datasets for the importer tests (written with the published layouts)."""

import numpy as np
import pytest

from btfkit.geometry import bonn81, dome_rings
from btfkit.processing.formats.ubo2003 import write_ubo2003


def degrees(dirs):
    return np.rad2deg(np.stack([dirs.theta, dirs.phi], -1))


@pytest.fixture(scope="session")
def bonn81_codes():
    """sRGB codes (81 views, 81 lights, 8×8 texels, RGB) in [1, 250]: no
    saturated pixels, so every value is compared."""
    rng = np.random.default_rng(2003)
    return rng.integers(1, 251, size=(81, 81, 8, 8, 3), dtype=np.uint8)


@pytest.fixture(scope="session")
def ubo2003_zip(tmp_path_factory, bonn81_codes):
    d = degrees(bonn81())
    return write_ubo2003(tmp_path_factory.mktemp("u3") / "Wool.zip", bonn81_codes, d, d, quality=100, as_zip=True)


@pytest.fixture
def small_set():
    """Seven directions (θ = 0 and the 15° ring): 49 images, for the error cases."""
    dirs = dome_rings("small", ((0.0, 1), (15.0, 6)))
    return degrees(dirs)

