"""The residual term s(x)·H(ω_i, ω_r) by truncated SVD of the residual matrix.

The residual matrix R has one row per (texel, channel) and one column per
entry d of the cube's direction table (d = view·L + light, the order of
:func:`btfkit.fitting.driver.tile_samples`): R = BTF − model in the cube's
units (cos θ_i included when the cube includes it), 0 where a sample is
invalid.  Its best rank-k approximation in the least-squares sense is the
truncated SVD R ≈ U_k Σ_k V_kᵀ (Eckart & Young, Psychometrika 1, 1936):
H = V_kᵀ (k, D) is shared by all texels and s = U_k Σ_k per row.

The cube is not held in memory: each tile contributes the sketch Σ_t V_tᵀ
of its own SVD truncated to ``sketch_rank`` rows, and H is the top right
singular vectors of the stacked sketches.  Stacking is exact (the stack
has the same RᵀR as R) when every tile's residual has rank ≤ sketch_rank
and otherwise drops only each tile's smallest singular directions.  With H
fixed, each texel's s is the least-squares fit of its valid residuals
(masked samples are skipped, not taken as zero).
"""

from __future__ import annotations

import numpy as np

from ..reflectance import LafortuneParams, lobe_value
from .samples import TileSamples

__all__ = [
    "model_values",
    "residual_matrix",
    "tile_sketch",
    "merge_sketches",
    "residual_coefficients",
    "residual_values",
]


def model_values(params: LafortuneParams, samples: TileSamples) -> np.ndarray:
    """The model's cube values (T, D, C) at the tile's samples, float64.

    Uses ``reflectance.lobe_value`` with the products p = ω_i ⊙ ω_r (its
    base Σ C_k ω_i,k ω_r,k is C·p) and the tile's factor a (cos θ_i or 1).
    """
    rho_d = np.asarray(params.rho_d, np.float64)
    rho_s = np.asarray(params.rho_s, np.float64)
    c = np.asarray(params.lobe_c, np.float64)
    n = np.asarray(params.lobe_n, np.float64)
    lobes = np.zeros(samples.y.shape[:2])
    ones = np.ones(3)
    for j in range(c.shape[1]):
        lobes += lobe_value(c[:, None, j, :], n[:, None, j], samples.p, ones)
    return samples.a[..., None] * (rho_d[:, None, :] + rho_s[:, None, :] * lobes[..., None])


def residual_matrix(params: LafortuneParams, samples: TileSamples) -> np.ndarray:
    """R (T·C, D): value − model per (texel, channel) row, 0 where invalid;
    columns in the cube's direction order (``samples.order``)."""
    r = (samples.y - model_values(params, samples)) * samples.valid[..., None]
    r = np.moveaxis(r, 2, 1).reshape(-1, r.shape[1])
    if samples.order is None:
        return np.ascontiguousarray(r)
    out = np.empty_like(r)
    out[:, samples.order] = r
    return out


def tile_sketch(r: np.ndarray, sketch_rank: int) -> np.ndarray:
    """Σ Vᵀ of R's SVD, the top ``sketch_rank`` rows (fewer if R is smaller)."""
    if r.size == 0:
        return np.zeros((0, r.shape[1]))
    _, s, vt = np.linalg.svd(r, full_matrices=False)
    k = min(sketch_rank, len(s))
    return s[:k, None] * vt[:k]


def merge_sketches(sketches, rank: int):
    """(singular values (≤ rank,), H (≤ rank, D)) of the stacked sketches.

    Signs are fixed (the largest |H_kd| of each row positive) so that equal
    inputs give equal outputs on any machine's LAPACK.
    """
    stack = np.concatenate([np.asarray(s) for s in sketches if len(s)], axis=0)
    _, s, vt = np.linalg.svd(stack, full_matrices=False)
    k = min(rank, len(s))
    h = vt[:k].copy()
    lead = np.argmax(np.abs(h), axis=1)
    h *= np.sign(h[np.arange(k), lead])[:, None]
    return s[:k], h


def residual_coefficients(r: np.ndarray, valid: np.ndarray, h: np.ndarray, n_channels: int) -> np.ndarray:
    """s (T, C, k): per row the least squares of its valid residuals on H.

    r (T·C, D) from :func:`residual_matrix`, valid (T, D), h (k, D).  Rows
    whose valid part of H is rank-deficient use the minimum-norm solution.
    """
    k = h.shape[0]
    t = valid.shape[0]
    if k == 0:
        return np.zeros((t, n_channels, 0))
    rt = r.reshape(t, n_channels, -1)
    hv = h[None, :, :] * valid[:, None, :]  # (T, k, D)
    gram = np.einsum("tkd,tjd->tkj", hv, hv)
    rhs = np.einsum("tcd,tkd->tck", rt, hv)
    out = np.empty((t, n_channels, k))
    for i in range(t):
        out[i] = np.linalg.lstsq(gram[i], rhs[i].T, rcond=1e-12)[0].T
    return out


def residual_values(s: np.ndarray, h: np.ndarray) -> np.ndarray:
    """s(x)·H: (…, C, k) × (k, D) → (…, D, C)."""
    return np.moveaxis(np.einsum("...ck,kd->...cd", s, h), -1, -2)
