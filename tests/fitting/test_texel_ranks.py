"""Ranks per texel: the allocation is on the lower convex hull of error
against floats (checked against every assignment of a small problem), a
cube whose regions need different ranks is represented with fewer floats
than any single rank, and the fit written reproduces the errors the choice
reported, masked samples included."""

import itertools

import numpy as np

from btfkit.fitting.evaluate import directions_named, evaluate
from btfkit.fitting.factorize import factorize_cube
from btfkit.fitting.represent import fit_representation
from btfkit.fitting.texel_ranks import allocate_texel_ranks, ranks_at
from btfkit.geometry import bonn81
from btfkit.store.cube import write_cube
from btfkit.store.fit import read_fit

DIRS = bonn81().vectors[::4]


def _cube(path, values, mask=None, tile=4):
    V, L, R, C = values.shape[:4]
    vd = np.broadcast_to(np.asarray(DIRS, np.float32)[:, None, None], (V, R, C, 3))
    ld = np.broadcast_to(np.asarray(DIRS, np.float32)[:, None, None], (L, R, C, 3))
    attrs = {"working_space": "sRGB", "cos_included": True, "pitch_m": 1e-4, "source": "test"}
    m = np.zeros(values.shape[:4], np.uint8) if mask is None else mask
    return write_cube(path, values.astype(np.float32), m, np.ascontiguousarray(vd), np.ascontiguousarray(ld),
                      attrs, tile=tile)


def _two_regions(rng, R, C):
    """Left half: one basis function h0; right half: h0 and two more (each
    exact).  h1, h2 are orthogonal to h0 and the right half's coefficients
    on them come in ± pairs, so h0 is the leading singular function and a
    left texel needs one coefficient on the factorization's basis too."""
    V = L = len(DIRS)
    x = np.linspace(0.0, 1.0, V * L)
    h0 = 1.0 + 0.1 * rng.random(V * L)
    h = np.stack([h0, np.cos(2 * np.pi * 3 * x), np.cos(2 * np.pi * 7 * x + 1.0)])
    h[1:] -= np.outer(h[1:] @ h0 / (h0 @ h0), h0)  # orthogonal to h0
    h *= np.linalg.norm(h0) / np.linalg.norm(h, axis=1, keepdims=True)
    s = np.zeros((R, C, 3, 3))
    s[..., 0] = rng.uniform(0.5, 1.0, (R, C, 3))
    right = rng.uniform(0.05, 0.15, (R, C - C // 2, 3, 2)) * rng.choice([-1.0, 1.0], (R, C - C // 2, 3, 2))
    right[1::2] = -right[0::2]  # ± pairs: no correlation with h0's coefficients
    s[:, : C - C // 2, :, 0][1::2] = s[:, : C - C // 2, :, 0][0::2]
    s[:, C // 2:, :, 1:] = right
    s[:, C // 2:, :, 0] = s[:, : C - C // 2, :, 0]
    return np.einsum("rcnk,kd->rcnd", s, h).reshape(R, C, 3, V, L).transpose(3, 4, 0, 1, 2)


def test_the_allocation_is_on_the_lower_hull_of_every_assignment(tmp_path):
    """2 × 2 texels, ranks 1–3 each: of all 81 assignments (with the tables
    of the largest rank kept), none has fewer or as many floats and less
    error than the allocation at any multiplier."""
    rng = np.random.default_rng(3)
    values = _two_regions(rng, 2, 2) + 0.01 * rng.normal(size=(len(DIRS), len(DIRS), 2, 2, 3))
    fr = factorize_cube(_cube(tmp_path / "c.zarr", values, tile=2), colour="rgb", ranks=(3,), workers=1)
    e = (fr.err_fit[0] + fr.err_hold[0]).reshape(4, -1)  # (K + 1, T)
    D = len(fr.view_dirs) * len(fr.light_dirs)
    every = []
    for ks in itertools.product(range(1, 4), repeat=4):
        floats = 3 * np.mean(ks) + 1 + max(ks) * D / 4
        every.append((floats, float(sum(e[k, t] for t, k in enumerate(ks)))))
    ss = float(fr.ss_fit.sum())
    seen = set()
    for lam in np.geomspace(ss * 1e-12, ss, 60):
        a = ranks_at(fr, lam)
        seen.add(tuple(np.concatenate([m.ravel() for m in a.maps])))
        assert not any(f <= a.floats + 1e-9 and err < a.error * (1 - 1e-9) for f, err in every)
    assert len(seen) > 2  # the multiplier really moves along the hull


def test_regions_of_different_rank_cost_fewer_floats_than_any_single_rank(tmp_path):
    """Half the texels need one function, half three: --tolerance keeps one
    basis with a rank per texel, fewer floats than the best single rank or
    local bases, and the fit written reproduces the cube."""
    rng = np.random.default_rng(5)
    R, C = 16, 16
    values = _two_regions(rng, R, C)
    cube = _cube(tmp_path / "c.zarr", values)
    res = fit_representation(cube, tmp_path / "fit", representation="auto", tolerance=1e-4, workers=1,
                             clusters=2, colour="rgb", lobes=0)
    s = res.attrs["summary"]
    assert "ranks per texel" in s["chosen"] and res.model == "factorized", s["chosen"]
    fixed = [c for c in s["candidates"] if c["rel_fit"] <= 1e-4 and "ranks per texel" not in c["label"]]
    assert fixed and s["floats_per_texel"] < min(c["floats_per_texel"] for c in fixed)
    fit = read_fit(tmp_path / "fit")
    assert fit.basis.ranks == (3,)
    coeff = fit.basis.s[0]
    assert not np.any(coeff[:, : C // 2, :, 1:])  # the left half keeps one function
    views, lights = directions_named(fit, str(cube.path))
    got = evaluate(fit, views, lights)
    rel = np.sqrt(np.sum((got - values) ** 2) / np.sum(values ** 2))
    assert rel <= 1e-4 and np.isclose(rel, s["rel_rmse"], rtol=1e-3, atol=1e-7)


def test_masked_texels_are_solved_at_their_own_rank(tmp_path):
    """With masked samples a texel's coefficients at a lower rank are not the
    truncation of those at the largest: the fit written holds each masked
    texel's own least squares at its rank, and evaluating it gives the
    error the choice saw."""
    rng = np.random.default_rng(6)
    R, C = 16, 16
    values = _two_regions(rng, R, C) * (1 + 0.01 * rng.normal(size=(len(DIRS), len(DIRS), R, C, 3)))
    mask = (rng.random(values.shape[:4]) < 0.2).astype(np.uint8)
    cube = _cube(tmp_path / "c.zarr", values, mask)
    fr = factorize_cube(cube, colour="rgb", ranks=(3,), workers=1)
    assert fr.partial and allocate_texel_ranks(fr, tolerance=0.02).varies
    res = fit_representation(cube, tmp_path / "fit", representation="factorized", colour="rgb", tolerance=0.02,
                             workers=1)
    chosen = next(c for c in res.attrs["summary"]["candidates"] if c["chosen"])
    assert "ranks per texel" in chosen["label"], chosen["label"]
    fit = read_fit(tmp_path / "fit")
    h = fit.basis.h[0][0].reshape(fit.basis.ranks[0], -1).astype(np.float64)
    coeff = fit.basis.s[0].astype(np.float64)
    lower = 0
    for r in range(R):
        for c in range(C):
            k = int(np.count_nonzero(coeff[r, c, 0]))
            ok = mask[:, :, r, c].ravel() == 0
            want = np.linalg.lstsq(h[:k, ok].T, values[:, :, r, c].reshape(-1, 3)[ok], rcond=None)[0].T
            np.testing.assert_allclose(coeff[r, c, :, :k], want, rtol=1e-4, atol=1e-6)
            lower += k < fit.basis.ranks[0]
    assert lower  # texels below the largest rank were solved at their own
    views, lights = directions_named(fit, str(cube.path))
    got = evaluate(fit, views, lights)
    ok = mask == 0
    rel = np.sqrt(np.sum(((got - values) ** 2)[ok]) / np.sum((values ** 2)[ok]))
    np.testing.assert_allclose(rel, chosen["rel_fit"], rtol=1e-3)


def test_the_report_lists_the_share_of_texels_per_rank(tmp_path):
    rng = np.random.default_rng(5)
    values = _two_regions(rng, 16, 16)
    fit_representation(_cube(tmp_path / "c.zarr", values), tmp_path / "fit", representation="factorized",
                       tolerance=1e-4, workers=1, colour="rgb")
    report = (tmp_path / "fit" / "report.md").read_text()
    assert "Ranks per texel (share of the texels): RGB 1: 50 %, 3: 50 %" in report
