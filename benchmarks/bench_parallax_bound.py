"""How much a height field's parallax costs a factorization: a bound.

The woven height field of ``btfkit bench fit`` (self-shadowing, masking,
parallax) is the material on which no representation btfkit offers gets
20 % below a truncated SVD of the same size.  This benchmark asks whether
a representation that knows the relief could: it is given the material's
*true* height at every texel centre and its exact visible points (an
oracle no fit has), and factorizes the cube in the surface's own
coordinates, where a thread stays at one place whatever the view.

For each view the noisy cube is resampled at the texel where each surface
point (a texel centre q at height h(q)) is seen, q − h(q)·(ω_x, ω_y)/ω_z
(bilinear, the sample tiles), factorized by a truncated SVD (rows texel ×
channel, as the baseline), and the reconstruction is mapped back to every
texel at the surface point it shows (the material's own ray march),
bilinearly.  Errors are relative RMSE against the noise-free cube on the
fitted directions (the hold-out split of the representations benchmark);
sizes count the shared basis per texel and one float of height for the
parallax model.

    python benchmarks/bench_parallax_bound.py [--smoke | --full] [--seed S]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from scipy.ndimage import map_coordinates

from btfkit.fitting.bench_representations import SIZES
from btfkit.fitting.factorize import holdout_split
from btfkit.fitting.synthetic import material_rms
from btfkit.geometry import bonn81
from btfkit.reflectance.materials import HeightFieldMaterial


def _resample(images: np.ndarray, yx: np.ndarray) -> np.ndarray:
    """``images`` (L, R, C, 3) sampled bilinearly (wrapped) at texel
    coordinates ``yx`` (2, R, C)."""
    out = np.empty_like(images)
    for li in range(images.shape[0]):
        for ch in range(3):
            out[li, ..., ch] = map_coordinates(images[li, ..., ch], yx, order=1, mode="grid-wrap")
    return out


def _rows(a: np.ndarray, train: np.ndarray) -> np.ndarray:
    """(V, L, R, C, 3) → (texel·channel, fitted pairs) float64."""
    d = a[train]
    return np.moveaxis(d.reshape(d.shape[0], -1, 3), 0, -1).reshape(-1, d.shape[0]).astype(np.float64)


def _basis(m: np.ndarray, k_max: int) -> np.ndarray:
    """The leading right singular vectors of ``m`` (k_max, pairs)."""
    _, vecs = np.linalg.eigh(m.T @ m)
    return vecs[:, ::-1][:, :k_max].T


def run(rows: int, step: int, holdout: float, budgets, seed: int = 0, noise: float = 0.003,
        say=lambda m: None) -> dict:
    mat = HeightFieldMaterial(rows, rows, seed)
    dirs = np.asarray(bonn81().vectors[::step], np.float64)
    say(f"rendering {rows}x{rows} texels x {len(dirs)}x{len(dirs)} directions")
    clean = mat.values(dirs, dirs).astype(np.float32)  # (V, L, R, C, 3)
    sigma = noise * material_rms(mat, dirs, dirs)
    noisy = clean + np.random.default_rng([seed, 7]).normal(0.0, sigma, clean.shape).astype(np.float32)
    train = holdout_split(len(dirs), len(dirs), holdout, seed).train_pairs()
    vi = np.nonzero(train)[0]
    texels, pairs = rows * rows, int(train.sum())
    per = 3 + pairs / texels  # floats per basis function per texel
    ranks = sorted({k for b in budgets for k in (int(b // per), int((b - 1) // per)) if k >= 1} or {1})
    k_max = max(ranks)

    say("plain truncated SVD")
    m, t = _rows(noisy, train), _rows(clean, train)
    tn = float(np.sum(t**2))
    h = _basis(m, k_max)
    s = m @ h.T
    plain = {k: math.sqrt(float(np.sum((s[:, :k] @ h[:k] - t) ** 2)) / tn) for k in ranks}
    del m, s

    say("the cube in surface coordinates (true heights), its SVD")
    height = mat.height[:: mat.oversample, :: mat.oversample]
    y0, x0 = np.meshgrid(np.arange(rows, dtype=np.float64), np.arange(rows, dtype=np.float64), indexing="ij")
    surf = np.empty_like(noisy)
    surf_t = np.empty_like(clean)
    for v, w in enumerate(dirs):
        seen_at = np.stack([y0 - height * w[1] / w[2], x0 - height * w[0] / w[2]])
        surf[v], surf_t[v] = _resample(noisy[v], seen_at), _resample(clean[v], seen_at)
    ms, mts = _rows(surf, train), _rows(surf_t, train)
    del surf, surf_t
    hs = _basis(ms, k_max)
    ss = ms @ hs.T
    in_surface = {k: math.sqrt(float(np.sum((ss[:, :k] @ hs[:k] - mts) ** 2)) / float(np.sum(mts**2))) for k in ranks}
    del ms, mts

    say("mapped back to the texels at the surface points they show")
    seen = mat.visible_points(dirs)  # (V, R, C, 2)
    back = {}
    for k in ranks:
        rec = (ss[:, :k] @ hs[:k]).reshape(rows, rows, 3, pairs)
        err = 0.0
        for d, v in enumerate(vi):
            yx = np.moveaxis(seen[v], -1, 0)
            for ch in range(3):
                got = map_coordinates(rec[..., ch, d], yx, order=1, mode="grid-wrap")
                err += float(np.sum((got - t.reshape(rows, rows, 3, pairs)[..., ch, d]) ** 2))
        back[k] = math.sqrt(err / tn)
    return {"rows": rows, "directions": len(dirs), "pairs": pairs, "per": per, "ranks": ranks, "plain": plain,
            "surface": in_surface, "back": back}


def budgets_table(r: dict, budgets) -> list[str]:
    """At equal floats per texel: the parallax model has one float of height fewer for its basis."""
    lines = [f"{'budget':>6} {'SVD rank':>8} {'SVD err':>9} {'parallax rank':>13} {'parallax err':>12} {'ratio':>6}",
             "-" * 60]
    for b in budgets:
        k, kp = int(b // r["per"]), int((b - 1) // r["per"])
        if k in r["plain"] and kp in r["back"] and kp >= 1:
            lines.append(f"{b:>6} {k:>8} {r['plain'][k]:>9.4f} {kp:>13} {r['back'][kp]:>12.4f} "
                         f"{r['back'][kp] / r['plain'][k]:>6.3f}")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--smoke", action="store_true", help="16x16 texels, every 8th direction (seconds)")
    size.add_argument("--full", action="store_true", help="64x64 texels x 81x81 directions (minutes)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    name = "smoke" if a.smoke else "full" if a.full else "default"
    cfg = SIZES[name]
    rows = 16 if a.smoke else cfg["rows"]
    t0 = time.perf_counter()
    say = lambda m: print(f"[{time.perf_counter() - t0:5.0f} s] {m}", file=sys.stderr, flush=True)  # noqa: E731
    r = run(rows, cfg["step"], cfg["holdout"], cfg["budgets"], seed=a.seed, say=say)
    ranks = r["ranks"]
    print(f"height field {rows}x{rows} texels, {r['directions']}x{r['directions']} directions, {r['pairs']} fitted "
          f"pairs; relative RMSE against the truth on the fitted pairs")
    print(f"{'rank':>4} {'SVD':>8} {'surface coords (true heights)':>30} {'back on the texels':>19} {'back / SVD':>10}")
    print("-" * 76)
    for k in ranks:
        print(f"{k:>4} {r['plain'][k]:>8.4f} {r['surface'][k]:>30.4f} {r['back'][k]:>19.4f} "
              f"{r['back'][k] / r['plain'][k]:>10.3f}")
    print()
    print("\n".join(budgets_table(r, cfg["budgets"])))


if __name__ == "__main__":
    main()
