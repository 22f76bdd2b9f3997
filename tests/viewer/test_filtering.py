"""Filtering across material boundaries: the lobes are blended by value
where interpolating their parameters would not be faithful (a fringe)."""

from __future__ import annotations

import numpy as np
import pytest

from btfkit.reflectance import LafortuneParams
from btfkit.viewer.material import Material
from btfkit.viewer.mesh import plane_mesh
from btfkit.viewer.render import BLEND_TOLERANCE, lobe_blend_map, parameter_maps
from btfkit.viewer.scene import Light, render_mesh

ROWS, COLS, PITCH = 8, 8, 1e-3
# (ρ_d, ρ_s, C, n): terracotta with a faint broad lobe, dark lacquer with a
# narrow bright one, and a side with no lobe at all (ρ_s = 0, C = 0)
MATTE = ((0.14, 0.10, 0.07), (0.013, 0.013, 0.013), (-1.0, -1.0, 1.0), 2.0)
GLOSSY = ((0.013, 0.019, 0.038), (43.0, 43.0, 43.0), (-1.0, -1.0, 1.0), 300.0)
BARE = ((0.06, 0.05, 0.03), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)


def banded(left, right) -> LafortuneParams:
    """Columns < COLS/2 of ``left``, the others ``right`` (one lobe)."""
    side = np.arange(COLS) >= COLS // 2
    pick = lambda i, shape: np.where(side[None, :, None], np.broadcast_to(right[i], shape),  # noqa: E731
                                     np.broadcast_to(left[i], shape))
    rho_d, rho_s = pick(0, (ROWS, COLS, 3)), pick(1, (ROWS, COLS, 3))
    c = pick(2, (ROWS, COLS, 3))[:, :, None, :]
    n = np.where(side[None, :], right[3], left[3]) * np.ones((ROWS, 1))
    return LafortuneParams(rho_d, rho_s, c, n[..., None]).astype(np.float16).astype(np.float64)


def uniform(side) -> LafortuneParams:
    return banded(side, side)


def test_blend_map_marks_boundaries_only():
    maps = parameter_maps(banded(MATTE, GLOSSY))
    blend = maps["lobe_blend"].astype(bool)
    # a footprint's first tap in column c covers columns c and c + 1 (the
    # map wraps): the boundary between COLS/2 − 1 and COLS/2 and the wrap
    expected = np.zeros(COLS, bool)
    expected[[COLS // 2 - 1, COLS - 1]] = True
    assert (blend == expected[None, :]).all()
    assert not parameter_maps(uniform(GLOSSY))["lobe_blend"].any()


def test_blend_map_at_its_tolerance():
    """Exponents differing by Δ = 2·δ·n̄ give Δg = 8 ln 2·δ: blended just
    past ½Δg² = tolerance, not just below it; a lobe that is a small share
    of the value (a bright diffuse term) needs a larger difference."""
    n0 = 100.0
    delta = np.sqrt(2 * BLEND_TOLERANCE) / (8 * np.log(2))
    for factor, blended in ((0.99, False), (1.01, True)):
        d = factor * delta
        lobes = np.zeros((1, 2, 2, 4))
        lobes[0, ..., :3] = (-1.0, -1.0, 1.0)
        lobes[0, :, 0, 3], lobes[0, :, 1, 3] = n0 * (1 - d), n0 * (1 + d)
        rho = np.ones((2, 2, 3))  # no diffuse term: the lobe is the whole value
        assert lobe_blend_map(0 * rho, rho, lobes).astype(bool).all() == blended
        # ρ_d = 9 ρ_s: the lobe is at most a tenth of the value
        assert not lobe_blend_map(9 * rho, rho, lobes).any()


@pytest.mark.parametrize("left,right", [(MATTE, GLOSSY), (GLOSSY, BARE)], ids=["matte-glossy", "glossy-bare"])
def test_no_colour_outside_the_two_sides(left, right, gl_ctx):
    """Rendered across the boundary (the highlight on it, magnified so a
    texel spans many pixels), every pixel lies on the segment between the
    colours the two sides give at that pixel: blending values is a convex
    combination of them.  Bound: the sampler filters ρ_d with 8-bit
    sub-texel weights (2⁻⁸ of the two sides' ρ_d difference times cos θ_i)
    while the shader weighs the lobes in float32 (1e-5 relative)."""
    light = (np.deg2rad(30.0), np.pi)
    kw = dict(view_theta=np.deg2rad(30.0), view_phi=0.0, size=(192, 192), ctx=gl_ctx)
    mesh = plane_mesh(COLS * PITCH, ROWS * PITCH)
    images = [render_mesh(Material(p, PITCH), mesh, [Light.distant(*light)], **kw)
              for p in (banded(left, right), uniform(left), uniform(right))]
    mixed, a, b = (im.astype(np.float64) for im in images)
    inside = (a.sum(-1) > 0) & (b.sum(-1) > 0)
    assert inside.mean() > 0.3
    ab = b - a
    t = np.clip(np.sum((mixed - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-30), 0.0, 1.0)
    off = np.linalg.norm(mixed - (a + t[..., None] * ab), axis=-1)
    cos_i = np.cos(light[0])
    bound = 2.0**-8 * cos_i * np.linalg.norm(np.subtract(right[0], left[0])) + 1e-5 * np.maximum(
        np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1))
    assert (off[inside] <= bound[inside]).all(), f"max off-segment {off[inside].max():.3g}"
    # the highlight does cross the boundary: both sides are seen in it
    assert (t[inside] > 0.1).any() and (t[inside] < 0.9).any()


@pytest.mark.parametrize("n_lights", [0, 1, 3])
def test_both_loop_forms_draw_the_same(n_lights, gl_ctx, monkeypatch):
    """The loops over the lights and over a blended footprint's taps, tested
    at their end (the desktop's programs) or at their start (the exported
    page's, render.viewer_defines), draw the same image across the matte /
    glossy boundary under no light (ambient only), one and several.  Both
    forms do the same float32 operations in the same order, so the images
    agree to float32 rounding (a compiler may still contract a·b + c
    differently in the two: 1e-6 of the brightest pixel)."""
    from btfkit.viewer import render
    from btfkit.viewer.mesh import sphere_mesh

    mat = Material(banded(MATTE, GLOSSY), PITCH)
    assert parameter_maps(mat.params)["lobe_blend"].any()  # the blended taps are drawn
    mesh = sphere_mesh(COLS * PITCH / (2 * np.pi), 24)
    lights = [Light.distant(np.deg2rad(20.0 + 15 * i), 2.0 * i) for i in range(n_lights)]
    source = render.shader_source
    images = []
    for end_tested in (True, False):
        monkeypatch.setattr(render, "shader_source",
                            lambda name, _e=end_tested, **kw: source(name, **{**kw, "end_tested_loops": _e}))
        images.append(render_mesh(mat, mesh, lights, view_theta=0.6, view_phi=0.3, size=(96, 96), ambient=0.05,
                                  ctx=gl_ctx))
    assert images[0].max() > 0
    np.testing.assert_allclose(images[1], images[0], rtol=0, atol=1e-6 * images[0].max())
