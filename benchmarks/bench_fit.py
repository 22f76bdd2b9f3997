"""Speed vs accuracy of the fitting modes on one cube with known ground truth.

The cube is the simulator's material rendered straight into a cube (no
cameras) with seeded noise.  For each mode: texels per second and the
relative RMSE of the fitted model against the noise-free truth (and its
PSNR), each also as a ratio to the accurate mode measured in the same run.
Baselines side by side: a per-texel ``scipy.optimize.least_squares(method=
"lm")`` fit of the same model (on a texel subset, reported per texel), and
a truncated PCA of the cube storing the same number of floats per texel.

    python benchmarks/bench_fit.py [--smoke] [--rows R] [--step S] [--workers W]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
from scipy import optimize

from btfkit.fitting import FitOptions, fit_cube
from btfkit.fitting.synthetic import render_cube, render_values
from btfkit.geometry import SampleGrid, bonn81
from btfkit.reflectance import LafortuneParams, btf_value
from btfkit.rig.sim.material import default_material


def rel_rmse(model, truth):
    return float(np.sqrt(np.mean((model - truth) ** 2)) / np.sqrt(np.mean(truth**2)))


def psnr(model, truth):
    return float(20 * np.log10(np.max(np.abs(truth)) / np.sqrt(np.mean((model - truth) ** 2))))


def model_cube(params, dirs):
    return render_values(params, dirs, dirs)


def scipy_lm(values, dirs, texels):
    """Per-texel LM on all parameters (ρ_d, ρ_s, C, log n), one start."""
    wi = np.repeat(dirs[None], len(dirs), 0).reshape(-1, 3)  # light index fastest
    wr = np.repeat(dirs[:, None], len(dirs), 1).reshape(-1, 3)
    out = []
    for r, c in texels:
        y = values[:, :, r, c].reshape(-1, 3)

        def resid(t):
            p = LafortuneParams(t[:3], t[3:6], t[6:9][None], np.exp(t[9:10]))
            with np.errstate(over="ignore", invalid="ignore"):  # LM may try huge n
                r = (btf_value(p, wi, wr) - y).ravel()
            return np.where(np.isfinite(r), r, 1e10)

        t0 = np.array([0.1, 0.1, 0.1, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, np.log(30.0)])
        out.append(optimize.least_squares(resid, t0, method="lm", max_nfev=2000).x)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true", help="a tiny cube (CI)")
    ap.add_argument("--rows", type=int, default=32)
    ap.add_argument("--step", type=int, default=2, help="use every step-th Bonn direction")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.01)
    a = ap.parse_args(argv)
    rows, step, baseline_texels = (6, 6, 3) if a.smoke else (a.rows, a.step, 16)
    grid = SampleGrid(rows, rows, 1e-4)
    truth, _ = default_material(grid, seed=0)
    dirs = bonn81().vectors[::step]
    clean = model_cube(truth, dirs)
    runs = [("accurate", {}), ("balanced", {}), ("fast", {}), ("fast clusters=4", {"clusters": 4})]
    rows_out = []
    with tempfile.TemporaryDirectory() as d:
        cube = render_cube(f"{d}/cube.zarr", truth, dirs, dirs, noise_rel=a.noise, seed=1, tile=min(16, rows))
        noisy = np.asarray(cube.data[...], dtype=np.float64)
        n_tex = rows * rows
        for name, kw in runs:
            opts = FitOptions(mode=name.split()[0], cos_included=True, **kw)
            t = time.perf_counter()
            res = fit_cube(cube, f"{d}/{name.replace(' ', '_')}", opts, workers=a.workers, report=False)
            dt = time.perf_counter() - t
            m = model_cube(res.params, dirs)
            rows_out.append((name, n_tex / dt, rel_rmse(m, clean), psnr(m, clean)))
        # scipy LM baseline on a texel subset
        rng = np.random.default_rng(0)
        picks = [tuple(x) for x in rng.choice(rows, (baseline_texels, 2))]
        t = time.perf_counter()
        sol = scipy_lm(noisy, dirs, picks)
        dt = time.perf_counter() - t
        fitted = np.stack([model_cube(LafortuneParams(s[:3][None, None], s[3:6][None, None], s[6:9][None, None, None],
                                                      np.exp(s[9:10])[None, None]), dirs)[:, :, 0, 0] for s in sol], 2)
        ref = np.stack([clean[:, :, r, c] for r, c in picks], 2)
        rows_out.append(("scipy lm (subset)", len(picks) / dt, rel_rmse(fitted, ref), psnr(fitted, ref)))
        # truncated PCA, 10 floats per texel (what one lobe stores: ρ_d, ρ_s, C, n)
        t = time.perf_counter()
        mat = np.moveaxis(noisy, (2, 3), (0, 1)).reshape(n_tex, -1)
        mean = mat.mean(axis=0)
        u, s, vt = np.linalg.svd(mat - mean, full_matrices=False)
        k = min(10, len(s))
        approx = (u[:, :k] * s[:k]) @ vt[:k] + mean
        dt = time.perf_counter() - t
        approx = np.moveaxis(approx.reshape(rows, rows, *noisy.shape[:2], 3), (0, 1), (2, 3))
        rows_out.append(("pca 10 floats/texel", n_tex / dt, rel_rmse(approx, clean), psnr(approx, clean)))
    acc_speed, acc_err = rows_out[0][1], rows_out[0][2]
    print(f"fit modes on a {rows}x{rows} texel x {len(dirs)}x{len(dirs)} direction cube, noise {a.noise:g}, "
          f"{a.workers} workers")
    print(f"{'method':<22} {'texels/s':>10} {'rel RMSE':>10} {'PSNR dB':>8} {'speed/acc':>10} {'err/acc':>8}")
    print("-" * 73)
    for name, speed, err, p in rows_out:
        print(f"{name:<22} {speed:>10.1f} {err:>10.5f} {p:>8.2f} {speed / acc_speed:>10.2f} {err / acc_err:>8.3f}")


if __name__ == "__main__":
    main()
