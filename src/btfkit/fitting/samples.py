"""The samples of a tile of texels, as the solvers use them.

Every solver (per-texel nlopt, batched Levenberg–Marquardt, clustered) reads
the same arrays: values y and weights w with invalid samples at weight 0, the
factor a = max(0, cos θ_i) (or 1 when the cube excludes cos θ_i), and the
products p = ω_i ⊙ ω_r that every lobe base b = C·p needs.  The sample rules
are those of :func:`btfkit.fitting.lafortune_fit.fit_texel`: a sample counts
when its mask says valid and its values, directions and weights are finite,
with weight > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FitError

__all__ = ["TileSamples", "tile_samples", "direction_subset"]


@dataclass
class TileSamples:
    """y (T, D, C) float64, 0 where invalid; w (T, D, 1) or (T, D, C)
    float64, 0 where invalid; a (T, D); p (T, D, 3); shape (rows, cols) of
    the tile (T = rows·cols, texels row-major)."""

    y: np.ndarray
    w: np.ndarray
    a: np.ndarray
    p: np.ndarray
    shape: tuple[int, int]

    @property
    def n_texels(self) -> int:
        return self.y.shape[0]

    @property
    def n_directions(self) -> int:
        return self.y.shape[1]

    @property
    def n_channels(self) -> int:
        return self.y.shape[2]

    @property
    def valid(self) -> np.ndarray:
        """(T, D) bool: the sample counts (in every channel)."""
        return np.all(self.w > 0, axis=2)

    def take(self, texels=None, directions=None) -> "TileSamples":
        """The samples of some texels and/or directions (copies)."""
        t = slice(None) if texels is None else np.asarray(texels)
        d = slice(None) if directions is None else np.asarray(directions)
        shape = self.shape if texels is None else (1, len(np.atleast_1d(t)))
        return TileSamples(self.y[t][:, d], self.w[t][:, d], self.a[t][:, d], self.p[t][:, d], shape)

    def texel(self, i: int):
        """(y, w, a, p) of texel i's valid samples, as ``lafortune_fit._prepare`` gives."""
        ok = np.all(self.w[i] > 0, axis=1)
        w = np.broadcast_to(self.w[i], self.y[i].shape)
        return self.y[i][ok], w[ok], self.a[i][ok], self.p[i][ok]


def tile_samples(values, wi, wr, valid=None, weights=None, *, cos_included=True, shape=None) -> TileSamples:
    """Build :class:`TileSamples` from values (T, D, C) (any float dtype),
    directions (T, D, 3) or (D, 3), valid (T, D) or None, weights (T, D) or
    (T, D, C) or None; ``shape`` (rows, cols) of the tile, default (1, T)."""
    values = np.asarray(values)
    if values.ndim != 3:
        raise FitError(f"values: expected shape (T, D, C), got {values.shape}")
    t, d, n_ch = values.shape
    y = values.astype(np.float64)
    dirs = []
    for name, arr in (("wi", wi), ("wr", wr)):
        arr = np.asarray(arr, dtype=np.float64)
        if arr.shape not in ((d, 3), (t, d, 3)):
            raise FitError(f"{name}: expected shape ({d}, 3) or ({t}, {d}, 3), got {arr.shape}")
        dirs.append(np.broadcast_to(arr, (t, d, 3)))
    wi, wr = dirs
    ok = np.all(np.isfinite(y), axis=2) & np.all(np.isfinite(wi), axis=2) & np.all(np.isfinite(wr), axis=2)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != (t, d):
            raise FitError(f"valid: expected shape ({t}, {d}), got {valid.shape}")
        ok &= valid.astype(bool)
    if weights is None:
        w = np.ones((t, d, 1))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape == (t, d):
            w = w[..., None]
        if w.shape not in ((t, d, 1), (t, d, n_ch)):
            raise FitError(f"weights: expected shape ({t}, {d}) or ({t}, {d}, {n_ch}), got {w.shape}")
        ok &= np.all(np.isfinite(w) & (w > 0), axis=2)
        w = w.copy()
    w = np.where(ok[..., None], w, 0.0)
    y = np.where(ok[..., None], y, 0.0)
    wi = np.where(ok[..., None], wi, 0.0)
    wr = np.where(ok[..., None], wr, 0.0)
    a = np.maximum(wi[..., 2], 0.0) if cos_included else ok.astype(np.float64)
    shape = tuple(shape) if shape is not None else (1, t)
    if shape[0] * shape[1] != t:
        raise FitError(f"shape: {shape} does not hold {t} texels")
    return TileSamples(y, w, a, wi * wr, shape)


def direction_subset(n_directions: int, n_keep: int, seed: int) -> np.ndarray | None:
    """Sorted indices of a seeded random subset of ``n_keep`` directions, or
    None (all) when there are no more than that.  It depends only on the
    direction count and the seed, so every tile uses the same subset."""
    if n_directions <= n_keep:
        return None
    rng = np.random.default_rng([seed, n_directions, n_keep])
    return np.sort(rng.choice(n_directions, n_keep, replace=False))
