"""Shared fixtures: one GL context, and one real fit of a small synthetic cube."""

from __future__ import annotations

import numpy as np
import pytest

from btfkit.geometry import bonn81
from btfkit.reflectance import LafortuneParams
from btfkit.viewer.gl import create_context


@pytest.fixture(scope="session")
def gl_ctx():
    context = create_context()
    yield context
    context.release()


@pytest.fixture(scope="session")
def fitted(tmp_path_factory):
    """(cube, fit folder): 12 × 12 texels, 12 views × 12 lights (every 7th
    Bonn 81 direction), two lobes, 1 % noise, fitted with one lobe and a
    rank-2 residual in fast mode.  V·L = rows·cols because the fit's EXR writer
    needs the residual basis image and the maps to share one size."""
    from btfkit.fitting import FitOptions, fit_cube
    from btfkit.fitting.synthetic import render_cube

    rng = np.random.default_rng(1)
    n = 12
    # Two lobes fitted with one: the retro-reflective second lobe is what
    # the residual has to carry.
    lobes = np.broadcast_to(np.array([[-1.0, -0.8, 1.0], [0.8, 0.8, 0.8]]), (n, n, 2, 3)).copy()
    exponents = np.stack([rng.uniform(10, 40, (n, n)), np.full((n, n), 3.0)], axis=-1)
    params = LafortuneParams(rng.uniform(0.05, 0.3, (n, n, 3)), rng.uniform(0.2, 1.0, (n, n, 3)), lobes, exponents)
    dirs = bonn81().vectors[::7]
    root = tmp_path_factory.mktemp("fitted")
    cube = render_cube(root / "cube.zarr", params, dirs, dirs, noise_rel=0.01, seed=3, pitch_m=1e-3)
    fit_cube(cube, root / "fit", FitOptions(n_lobes=1, mode="fast", residual_rank=2, cos_included=True), workers=1)
    return cube, root / "fit"
