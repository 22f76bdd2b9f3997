"""Fit a whole cube tile by tile, in parallel on local cores.

Each chunk-aligned tile of texels (all directions) is read from the cube and
fitted independently by :func:`btfkit.fitting.lafortune_fit.fit_texels`; the
results are assembled into parameter maps and written with
:func:`btfkit.store.fit.write_fit`.
"""

from __future__ import annotations

import os
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ..reflectance import LafortuneParams
from ..store.cube import BtfCube, open_cube
from ..store.fit import FitResult, write_fit
from .lafortune_fit import FitOptions, fit_texels

__all__ = ["tile_samples", "fit_tile", "fit_cube"]


def tile_samples(values, mask, wi, wr):
    """Rearrange one tile into per-texel sample lists.

    values (V, L, tr, tc, C), mask (V, L, tr, tc), wi (L, tr, tc, 3),
    wr (V, tr, tc, 3) → values (T, D, C), wi (T, D, 3), wr (T, D, 3),
    valid (T, D) with T = tr·tc and D = V·L (view-major).
    """
    V, L, tr, tc, C = values.shape
    T, D = tr * tc, V * L
    vals = np.moveaxis(values, (2, 3), (0, 1)).reshape(T, D, C)
    valid = np.moveaxis(mask == 0, (2, 3), (0, 1)).reshape(T, D)
    wi_full = np.broadcast_to(wi[None], (V, L, tr, tc, 3))
    wr_full = np.broadcast_to(wr[:, None], (V, L, tr, tc, 3))
    wi_t = np.moveaxis(wi_full, (2, 3), (0, 1)).reshape(T, D, 3)
    wr_t = np.moveaxis(wr_full, (2, 3), (0, 1)).reshape(T, D, 3)
    return vals, wi_t.astype(np.float64), wr_t.astype(np.float64), valid


def fit_tile(args):
    path, (r0, r1, c0, c1), options = args
    cube = open_cube(path)
    values, mask, wi, wr = cube.read_tile(r0, r1, c0, c1)
    vals, wi_t, wr_t, valid = tile_samples(values, mask, wi, wr)
    params, rmse, _info = fit_texels(vals, wi_t, wr_t, valid, options)
    scale = np.sqrt(np.array([np.mean(np.square(v[m])) if m.any() else 0.0 for v, m in zip(vals, valid)]))
    rel = np.where(scale > 0, rmse / np.where(scale > 0, scale, 1.0), 0.0)
    return (r0, r1, c0, c1), params, rmse, rel


def fit_cube(cube: BtfCube | str, out_path, options: FitOptions | None = None, *, workers: int | None = None,
             mode: str = "balanced", progress=None) -> FitResult:
    """Fit every texel of ``cube``; write and return the result.

    ``progress(done_tiles, total_tiles)`` is called after each tile.
    """
    if not isinstance(cube, BtfCube):
        cube = open_cube(cube)
    options = options or FitOptions(cos_included=cube.cos_included)
    R, C = cube.rows, cube.cols
    K = options.n_lobes
    ch = cube.data.shape[-1]
    rho_d = np.zeros((R, C, ch))
    rho_s = np.zeros((R, C, ch))
    lobe_c = np.zeros((R, C, K, 3))
    lobe_n = np.ones((R, C, K))
    rmse = np.zeros((R, C))
    rel = np.zeros((R, C))
    tiles = list(cube.tiles())
    jobs = [(str(cube.path), t, options) for t in tiles]
    workers = workers or os.cpu_count() or 1
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver")) if workers > 1 and len(jobs) > 1 else None
    results = pool.map(fit_tile, jobs) if pool else map(fit_tile, jobs)
    try:
        for done, ((r0, r1, c0, c1), p, e, re) in enumerate(results, 1):
            tr, tc = r1 - r0, c1 - c0
            rho_d[r0:r1, c0:c1] = p.rho_d.reshape(tr, tc, ch)
            rho_s[r0:r1, c0:c1] = p.rho_s.reshape(tr, tc, ch)
            lobe_c[r0:r1, c0:c1] = p.lobe_c.reshape(tr, tc, K, 3)
            lobe_n[r0:r1, c0:c1] = p.lobe_n.reshape(tr, tc, K)
            rmse[r0:r1, c0:c1] = e.reshape(tr, tc)
            rel[r0:r1, c0:c1] = re.reshape(tr, tc)
            if progress:
                progress(done, len(jobs))
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    result = FitResult(
        LafortuneParams(rho_d, rho_s, lobe_c, lobe_n),
        rmse,
        rel,
        {
            "cos_included": cube.cos_included,
            "pitch_m": float(cube.attrs.get("pitch_m", 0.0)),
            "working_space": cube.attrs.get("working_space", "sRGB"),
            "mode": mode,
            "solver": options.algorithm,
            "source": str(cube.path),
            "summary": {
                "median_rel_rmse": float(np.median(rel)),
                "mean_rel_rmse": float(np.mean(rel)),
                "max_rel_rmse": float(np.max(rel)),
            },
        },
    )
    write_fit(out_path, result)
    return result
