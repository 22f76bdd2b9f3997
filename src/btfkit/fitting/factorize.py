"""Factorized representations of a whole cube, computed out of core.

For each colour group g (:data:`btfkit.reflectance.basis.COLOUR_SPACES`)
the cube is a matrix Y_g with one row per (texel, decorrelated channel of
g) and one column per measured (view, light) pair; its best rank-k
approximation in the least-squares sense is the truncated SVD
Y ≈ U_k Σ_k V_kᵀ (Eckart & Young, Psychometrika 1, 1936), stored as the
shared basis H = V_kᵀ and per-texel coefficients s = U_k Σ_k.

The matrix is never held: it is read tile by tile (one chunk per tile,
local processes or a Dask cluster, as the Lafortune fit) and each pass
sums the tiles' contributions in tile order, so the result does not
depend on where tiles run.  H comes from randomized subspace iteration on
YᵀY (Halko, Martinsson & Tropp, "Finding structure with randomness",
SIAM Review 53, 2011, Algorithms 4.4 and 5.1):

    Z₀ = orth(Ω), Ω (D × l) Gaussian, l = k + oversample;
    pass p:  W_p = Σ_t Y_tᵀ (Y_t Z_{p−1}),  Z_p = orth(W_p);
    last pass: Rayleigh–Ritz, Z_{P−1}ᵀ YᵀY Z_{P−1} = Z_{P−1}ᵀ W_P = U Λ Uᵀ,
               H = (Z_{P−1} U)ᵀ (top k), σ² = Λ.

Memory: one tile and the D × l subspace per worker.  Each pass reads the
cube once; a final pass computes the coefficients (least squares on each
texel's valid samples when some are masked, the orthogonal projection
otherwise: the same, since H has orthonormal rows) and the errors of every
candidate rank, on the fitted directions and on held-out ones.

Local bases (Müller, Meseth & Klein, "Compression and real-time rendering
of measured BTFs using local PCA", VMV 2003): texels are clustered by
k-means on their global coefficients (``scipy.cluster.vq.kmeans2``,
seeded), and each cluster gets its own basis by the same passes over its
rows.  Hybrids subtract a Lafortune fit first, so the basis represents
what the lobes leave.

Held-out directions (:func:`holdout_split`): a seeded subset of views and
of lights is left out; every pair with a held-out view or light is
predicted by interpolating the basis between the fitted directions with
:mod:`btfkit.geometry.interpolation`, as the viewer does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..geometry import mean_directions
from ..geometry.interpolation import build_lookup, interpolate_basis
from ..reflectance import LafortuneParams, btf_value
from ..reflectance.basis import COLOUR_SPACES, BasisTerm
from ..store.cube import BtfCube, open_cube

__all__ = [
    "Split",
    "holdout_split",
    "TilePlan",
    "FactorResult",
    "factorize_cube",
    "rescore",
    "job_runner",
]


# --- directions ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Split:
    """Which view and light indices are fitted; pairs with a held-out view
    or light are held out."""

    n_views: int
    n_lights: int
    train_views: tuple
    train_lights: tuple

    @property
    def views(self) -> np.ndarray:
        return np.asarray(self.train_views, dtype=np.int64)

    @property
    def lights(self) -> np.ndarray:
        return np.asarray(self.train_lights, dtype=np.int64)

    def train_pairs(self) -> np.ndarray:
        """(V, L) bool: the fitted pairs."""
        m = np.zeros((self.n_views, self.n_lights), bool)
        m[np.ix_(self.views, self.lights)] = True
        return m

    @property
    def n_holdout_pairs(self) -> int:
        return self.n_views * self.n_lights - len(self.train_views) * len(self.train_lights)


def holdout_split(n_views: int, n_lights: int, fraction: float = 0.0, seed: int = 0) -> Split:
    """Hold out round(fraction·V) views and round(fraction·L) lights,
    chosen by ``seed`` (at least 3 of each stay fitted, so they triangulate).

    A pair whose view and light were both measured is held out only when
    one of them is: a table-based basis interpolates between *directions*,
    so a pair of measured directions left out would not test interpolation
    (the table has no value there to interpolate from).
    """
    if not 0.0 <= fraction < 1.0:
        raise ConfigError(f"holdout fraction {fraction} not in [0, 1)")
    rng = np.random.default_rng([seed, 7919])

    def pick(n):
        k = min(int(round(fraction * n)), max(n - 3, 0))
        out = np.sort(rng.choice(n, size=k, replace=False)) if k else np.zeros(0, np.int64)
        return tuple(int(i) for i in np.setdiff1d(np.arange(n), out))

    return Split(int(n_views), int(n_lights), pick(n_views), pick(n_lights))


# --- one tile -------------------------------------------------------------------------------


@dataclass
class TilePlan:
    """What a tile job needs besides the cube: colour transform and groups,
    the split, the cluster of each texel of the tile (None: one basis) and
    the Lafortune part to subtract (None: nothing)."""

    transform: np.ndarray
    groups: tuple
    split: Split
    cos_included: bool = True
    cluster: np.ndarray | None = None  # (tr, tc) int
    params: LafortuneParams | None = None  # texel shape (tr, tc)
    truth: str | None = None  # a cube of the same shape whose values the errors are also taken against
    #: lobe shapes guiding the interpolation (model "guided"), by name: texel shape (tr, tc) (their ρ are
    #: not used: a guide's amplitudes are derived from the table, :func:`_guide_change`); and the held-out
    #: pairs' interpolation weights over the fitted pairs (sparse (D_hold, D_train))
    guides: dict | None = None
    hold_weights: object = None
    #: per group, the rank of each texel of the tile (tr, tc): the coefficients are kept at it (those of
    #: texels with masked samples solved at it), zero above
    texel_ranks: list | None = None


def _tile_dirs(wi, wr):
    """A tile's directions shaped to broadcast against texel params (tr,
    tc, 1, 1): ω_i (tr, tc, 1, L, 3), ω_r (tr, tc, V, 1, 3), float64."""
    wi_t = np.moveaxis(np.asarray(wi, np.float64), 0, 2)[:, :, None]
    wr_t = np.moveaxis(np.asarray(wr, np.float64), 0, 2)[:, :, :, None]
    return wi_t, wr_t


def _read_tile(cube: BtfCube, tile):
    """(y (T, V, L, 3) float64, 0 where invalid; valid (T, V, L); ω_i (tr,
    tc, 1, L, 3); ω_r (tr, tc, V, 1, 3)) of one tile."""
    r0, r1, c0, c1 = tile
    values, mask, wi, wr = cube.read_tile(r0, r1, c0, c1)
    V, L, tr, tc, C = values.shape
    y = np.moveaxis(values, (2, 3), (0, 1)).reshape(tr * tc, V, L, C).astype(np.float64)
    valid = np.moveaxis(mask == 0, (2, 3), (0, 1)).reshape(tr * tc, V, L)
    valid &= np.isfinite(y).all(-1)
    y = np.where(valid[..., None], y, 0.0)
    return (y, valid) + _tile_dirs(wi, wr)


def _lobe_values(params: LafortuneParams, wi_t, wr_t, cos_included) -> np.ndarray:
    """btf_value of texel params (tr, tc) at the tile's pairs: (T, V, L, 3)."""
    p = params[(slice(None), slice(None), None, None)]
    v = btf_value(p, wi_t, wr_t, cos_included=cos_included)
    return v.reshape(-1, *v.shape[2:])


def _lobes_as_stored(params: LafortuneParams, wi, wr, cos_included, shape) -> np.ndarray:
    """:func:`_lobe_values` in the cube's layout (V, L, tr, tc, C), float32."""
    V, L, tr, tc, C = shape
    v = _lobe_values(params, *_tile_dirs(wi, wr), cos_included).reshape(tr, tc, V, L, C)
    return np.moveaxis(v, (0, 1), (2, 3)).astype(np.float32)


def guide_shapes(lobes: LafortuneParams, wi_t, wr_t, cos_included) -> np.ndarray:
    """The two functions a guide's amplitudes multiply, per texel: the
    diffuse term (ρ_d = 1) and the lobes (ρ_s = 1) at the tile's pairs,
    (T, 2, V, L) (grey: the amplitudes carry the colour)."""
    T = lobes.rho_d.shape[0] * lobes.rho_d.shape[1]
    shape = np.shape(lobes.rho_d)
    one, zero = np.ones(shape), np.zeros(shape)
    d = _lobe_values(LafortuneParams(one, zero, lobes.lobe_c, lobes.lobe_n), wi_t, wr_t, cos_included)[..., 0]
    g = _lobe_values(LafortuneParams(zero, one, lobes.lobe_c, lobes.lobe_n), wi_t, wr_t, cos_included)[..., 0]
    return np.stack([d.reshape(T, *d.shape[1:]), g.reshape(T, *g.shape[1:])], axis=1)


def _tile_matrices(data, plan: TilePlan, guides=None):
    """(train, hold, guided) of a tile read by :func:`_read_tile`: per part
    (Y per group (T, n_g, D) float32, valid (T, D) bool, rgb values (T, D,
    3) float64 after any Lafortune part is subtracted, Σ y² per texel of the
    values as measured); hold is None without held-out pairs.

    guided: per name of ``guides`` (lobe shapes, texel shape (tr, tc)) the
    guide's functions b (:func:`guide_shapes`) at the fitted pairs (T, 2,
    D_train) and their correction at the held-out ones, b(ω) − Σ w·b(table)
    (T, 2, D_hold), zero at invalid samples (model "guided": value = s·H
    interpolated + ρ·that correction, :func:`_guide_change`)."""
    y, valid, wi_t, wr_t = data
    T, V, L, C = y.shape
    y_orig = y
    if plan.params is not None:
        y = np.where(valid[..., None], y - _lobe_values(plan.params, wi_t, wr_t, plan.cos_included), 0.0)
    train = plan.split.train_pairs()

    def part(sel, correction=None):
        ys = y[:, sel]  # (T, D, 3) in (view, light) row-major order of sel
        vs = valid[:, sel]
        if correction is not None:
            ys = np.where(vs[..., None], ys - correction, 0.0)
        d = ys @ plan.transform.T  # decorrelated (T, D, 3)
        mats = [np.ascontiguousarray(np.moveaxis(d[..., list(g)], -1, 1), dtype=np.float32) for g in plan.groups]
        yo = y_orig[:, sel]
        return mats, vs, ys, np.einsum("tdc,tdc->t", yo, yo)

    hold = part(~train) if (~train).any() else None
    guided = {}
    for name, lobes in (guides or {}).items():
        if hold is None:
            break
        b = guide_shapes(lobes, wi_t, wr_t, plan.cos_included)  # (T, 2, V, L)
        bt, bh = b[:, :, train], b[:, :, ~train]  # (T, 2, D_train), (T, 2, D_hold)
        w = plan.hold_weights  # sparse (D_hold, D_train), 9 weights a row
        interp = np.asarray(w @ bt.reshape(-1, bt.shape[-1]).T).T.reshape(bh.shape)
        guided[name] = (bt, (bh - interp) * hold[1][:, None, :])
    return part(train), hold, guided


def _impute(m, valid, z) -> np.ndarray:
    """Rows m (T, n, D) with each texel's masked columns filled from the
    subspace z (D, l): the least-squares fit of its valid columns,
    evaluated at the masked ones (one EM step for a low-rank fit with
    missing data: Srebro & Jaakkola, "Weighted low-rank approximations",
    ICML 2003).  Texels with too few valid columns keep zeros."""
    partial = np.flatnonzero(~valid.all(axis=1))
    if not partial.size:
        return m
    m = m.copy()
    for t in partial:
        ok = valid[t]
        if ok.sum() < z.shape[1]:
            continue
        s = np.linalg.lstsq(z[ok], m[t][:, ok].T, rcond=None)[0]  # (l, n)
        m[t][:, ~ok] = (z[~ok] @ s).T
    return m


def _train_mats(cube: BtfCube, tile, plan: TilePlan):
    """The fitted part of a tile as the passes need it, in float32 with one
    copy per group: (Y per group (T, n_g, D_train), valid (T, D_train), Σ y²
    per texel and group).  The same columns, in the same order, as
    :func:`_tile_matrices`."""
    r0, r1, c0, c1 = tile
    values, mask, wi, wr = cube.read_tile(r0, r1, c0, c1)
    V, L, tr, tc, C = values.shape
    valid = (mask == 0) & np.isfinite(values).all(axis=-1)
    y = np.where(valid[..., None], values, np.float32(0.0))
    if plan.params is not None:
        model = _lobes_as_stored(plan.params, wi, wr, plan.cos_included, values.shape)
        y = np.where(valid[..., None], y - model, np.float32(0.0))
    if plan.split.n_holdout_pairs:
        sel = np.ix_(plan.split.views, plan.split.lights)
        y, valid = y[sel], valid[sel]
    Vt, Lt = y.shape[:2]
    if not np.array_equal(plan.transform, np.eye(3)):
        y = y @ plan.transform.T.astype(np.float32)
    mats = [np.ascontiguousarray(np.transpose(y[..., list(g)], (2, 3, 4, 0, 1))).reshape(tr * tc, len(g), Vt * Lt)
            for g in plan.groups]
    valid_t = np.ascontiguousarray(np.transpose(valid, (2, 3, 0, 1))).reshape(tr * tc, Vt * Lt)
    yy = [np.einsum("tnd,tnd->t", m, m, dtype=np.float64) for m in mats]
    return mats, valid_t, yy


def _dir_major(cube: BtfCube, tile, plan: TilePlan):
    """The fitted part of a tile whose samples are all valid, without
    reordering it: per group A_g = Yᵀ (D_train, T·n_g) float32, direction
    major as the cube stores it (so Y Z = A_gᵀ Z and Yᵀ(Y Z) = A_g (Y Z)
    need no transposed copy); None when a sample is masked or not finite."""
    r0, r1, c0, c1 = tile
    values, mask, wi, wr = cube.read_tile(r0, r1, c0, c1)
    if mask.any() or not np.isfinite(values.sum(dtype=np.float64)):
        return None
    V, L, tr, tc, C = values.shape
    y = values
    if plan.params is not None:
        y = y - _lobes_as_stored(plan.params, wi, wr, plan.cos_included, values.shape)
    if plan.split.n_holdout_pairs:
        y = y[np.ix_(plan.split.views, plan.split.lights)]
    D = y.shape[0] * y.shape[1]
    m = plan.transform.astype(np.float32)
    out = []
    for g in plan.groups:
        a = y if list(g) == [0, 1, 2] and np.array_equal(plan.transform, np.eye(3)) else y @ m[list(g)].T
        out.append(np.ascontiguousarray(a, dtype=np.float32).reshape(D, -1))
    return out


def _power_dir_major(tile, mats, z, keep) -> list:
    """:func:`_power_job` of a tile from :func:`_dir_major`."""
    T = (tile[1] - tile[0]) * (tile[3] - tile[2])
    out, kept, yy = [], [], []
    for g, a in enumerate(mats):
        n = a.shape[1] // T  # the group's channels; columns are (texel, channel), channel fastest
        yz = a.T @ z[g][0].astype(np.float32)  # (T·n, l)
        out.append({0: ((a @ yz).astype(np.float64), (yz.T @ yz).astype(np.float64))})
        if keep:  # in float64: the errors are ‖y‖² less what s captures, a difference of near equals
            kept.append((a.T.astype(np.float64) @ z[g][0]).reshape(T, n, -1))
            yy.append(np.einsum("dr,dr->r", a, a, dtype=np.float64).reshape(T, n).sum(axis=1))
    return [tuple(tile), out, 0, (kept, yy) if keep else None]


def _power_job(args) -> list:
    """Σ over the tile's rows of Yᵀ(Y Z) and (YZ)ᵀ(YZ), per group and cluster
    (masked samples imputed from ``fill``, the previous pass's leading Ritz
    vectors, after the first pass); with ``keep``, also Y Z per texel and
    Σ y² (the last pass of a cube without masks or held-out pairs: the
    coefficients and every rank's error follow without another read)."""
    from .driver import worker_cube

    path, tile, plan, z, fill, keep = args
    cube = worker_cube(path)
    if plan.cluster is None:
        fast = _dir_major(cube, tile, plan)
        if fast is not None:
            return _power_dir_major(tile, fast, z, keep)
    mats, valid, yy = _train_mats(cube, tile, plan)
    cl = np.zeros(mats[0].shape[0], np.int64) if plan.cluster is None else np.asarray(plan.cluster).ravel()
    out = []
    kept = []
    for g, m in enumerate(mats):
        per = {}
        yz_g = np.zeros((m.shape[0], m.shape[1], z[g][0].shape[1])) if keep else None
        for c in np.unique(cl):
            rows = cl == c
            zc = z[g][c].astype(np.float32)
            mc = m[rows] if fill is None else _impute(m[rows], valid[rows], fill[g][c].astype(np.float32))
            rows_m = mc.reshape(-1, m.shape[-1])
            yz = rows_m @ zc
            per[int(c)] = ((rows_m.T @ yz).astype(np.float64), (yz.T @ yz).astype(np.float64))
            if keep:  # in float64: the errors are ‖y‖² less what s captures, a difference of near equals
                yz_g[rows] = (mc.astype(np.float64).reshape(-1, m.shape[-1]) @ z[g][c]).reshape(
                    int(rows.sum()), m.shape[1], -1)
        out.append(per)
        kept.append(yz_g)
    return [tuple(tile), out, int(np.count_nonzero(~valid.all(axis=1))), (kept, yy) if keep else None]


def _coefficients(m, valid, h):
    """s (T, n, k) of rows m (T, n, D) on orthonormal-row basis h (k, D),
    least squares over each texel's valid columns."""
    s = np.einsum("tnd,kd->tnk", m, h, optimize=True)
    partial = ~valid.all(axis=1)
    for t in np.flatnonzero(partial):
        hv = h[:, valid[t]]
        gram = hv @ hv.T
        rhs = m[t][:, valid[t]] @ hv.T  # (n, k)
        s[t] = np.linalg.lstsq(gram, rhs.T, rcond=1e-10)[0].T if hv.size else 0.0
    return s


def _errors_by_rank(y, valid, s, h, explicit, s_of_k):
    """Squared error per texel of Σ_{i≤k} s_i·h_i against y on its valid
    columns, for every k = 0..K: (K + 1, T).

    y (T, n, D) (0 where invalid), valid (T, D), s (T, n, K) nested
    coefficients, h (K, D).  Texels flagged ``explicit`` (masked samples:
    their least-squares coefficients are not nested) are evaluated rank by
    rank with ``s_of_k(texels, k)``; the others by the quadratic form
    ‖y‖² − 2 Σ_{i≤k} s_i·(y h_iᵀ) + Σ_{i,j≤k} s_i G_ij s_j, G = h hᵀ.
    """
    T = y.shape[0]
    K = h.shape[0]
    out = np.zeros((K + 1, T))
    yy = np.einsum("tnd,tnd->t", y, y)
    out[:] = yy
    if K == 0 or T == 0:
        return out
    fast = ~explicit & valid.all(axis=1)
    if fast.any():
        sf = s[fast]
        a = np.einsum("tnd,kd->tnk", y[fast], h, optimize=True)
        g = h @ h.T
        cross = np.einsum("tnj,kj->tnk", sf, np.tril(g, -1))
        inc = np.einsum("tnk,tnk->tk", sf, 2.0 * cross + np.diag(g) * sf) - 2.0 * np.einsum("tnk,tnk->tk", sf, a)
        # (cancellation leaves at most ~1e-16·‖y‖² of rounding: an error below it is 0)
        out[1:, fast] = np.maximum(yy[fast] + np.cumsum(inc, axis=1).T, 0.0)
    slow = np.flatnonzero(~fast)
    if slow.size:
        for k in range(1, K + 1):
            pred = np.einsum("tnk,kd->tnd", s_of_k(slow, k), h[:k], optimize=True)
            e = (y[slow] - pred) * valid[slow][:, None, :]
            out[k, slow] = np.einsum("tnd,tnd->t", e, e)
    return out


#: singular values of a guide's 2 × 2 Gram matrix below this fraction of
#: the largest are dropped (a texel without lobes: only ρ_d is derived)
GUIDE_RCOND = 1e-10


def guide_projection(h, bt):
    """What a guide's amplitudes need of one basis: the Gram inverse of
    the guide's functions at the table, (T, 2, 2), and each basis
    function's projection on them, (T, K, 2)."""
    ainv = np.linalg.pinv(np.einsum("tmd,tqd->tmq", bt, bt), rcond=GUIDE_RCOND, hermitian=True)
    return ainv, np.einsum("kd,tmd->tkm", h, bt)


def guide_amplitudes(ainv, proj, s) -> np.ndarray:
    """The amplitudes (ρ_d, ρ_s) of a guide per row of coefficients s (T,
    n, k): the least-squares fit of the guide's two functions to the
    texel's table Σ s·H over every fitted pair, (T, n, 2)."""
    k = s.shape[-1]
    return np.einsum("tmq,tnq->tnm", ainv, np.einsum("tnk,tkm->tnm", s, proj[:, :k]))


def _guide_change(y, s, hb, guide, proj, explicit, s_of_k):
    """(K + 1, T): what a guide adds to each rank's held-out squared error.

    The guided value at a held-out pair is Σ s·(interpolated H) + ρ·Δ, Δ
    the guide's functions less their interpolation from the table
    (:func:`_tile_matrices`), ρ the amplitudes the table itself gives
    (:func:`guide_amplitudes`, nothing stored per texel): so the error
    ‖r − ρΔ‖² = ‖r‖² − 2ρ·⟨r, Δ⟩ + ρᵀ(ΔΔᵀ)ρ, with r the unguided
    residual, and every term nests over the rank like
    :func:`_errors_by_rank`.  y (T, n, D_hold) zero where invalid; s (T,
    n, K); hb (K, D_hold); guide (b at the table, Δ); proj
    (:func:`guide_projection`); ``explicit`` texels (non-nested
    coefficients) rank by rank with ``s_of_k``."""
    _, dl = guide
    ainv, p = proj
    T, n, K = s.shape
    out = np.zeros((K + 1, T))
    if K == 0 or T == 0:
        return out
    q = np.einsum("tmd,tqd->tmq", dl, dl)
    yb = np.einsum("tnd,tmd->tnm", y, dl)
    r = np.einsum("kd,tmd->tkm", hb, dl)

    def change(rho, b, qq):
        return np.einsum("t...m,t...m->t...", rho, np.einsum("tmq,t...q->t...m", qq, rho) - 2.0 * b)

    fast = np.flatnonzero(~explicit)
    if fast.size:
        sf = s[fast][..., None]  # (t, n, K, 1)
        c = np.cumsum(sf * p[fast][:, None], axis=2)  # (t, n, K, 2): Σ_{i≤k} s_i p_i
        rho = np.einsum("tmq,tnkq->tnkm", ainv[fast], c)
        b = yb[fast][:, :, None] - np.cumsum(sf * r[fast][:, None], axis=2)
        out[1:, fast] = change(rho, b, q[fast]).sum(axis=1).T
    slow = np.flatnonzero(explicit)
    for k in range(1, K + 1) if slow.size else ():
        sk = s_of_k(slow, k)
        rho = guide_amplitudes(ainv[slow], p[slow], sk)
        b = yb[slow] - np.einsum("tnk,tkm->tnm", sk, r[slow, :k])
        out[k, slow] = change(rho, b, q[slow]).sum(axis=1)
    return out


def _at_texel_ranks(s, m, valid, partial, cl, bases, kr) -> np.ndarray:
    """Coefficients s (T, n, K) kept at each texel's rank kr (T,), zero
    above; a texel with masked samples solved again at its rank (its
    least-squares coefficients are not nested)."""
    s = s * (np.arange(s.shape[-1]) < kr[:, None])[:, None, :]
    for t in np.flatnonzero(partial & (kr > 0)):
        k = int(kr[t])
        s[t, :, :k] = _coefficients(m[t:t + 1], valid[t:t + 1], bases[cl[t]][:k])[0]
    return s


def _final_job(args) -> dict:
    """Coefficients at the largest ranks and, per colour group and rank
    k = 0..k_max, the squared errors per texel on fitted and held-out pairs,
    against the cube's values and, when the plan names one, a truth cube's.
    The colour transform is orthonormal, so the errors of the groups add."""
    from .driver import worker_cube

    path, tile, plan, bases, hold_bases, kmax = args
    cube = worker_cube(path)
    train, hold, guided = _tile_matrices(_read_tile(cube, tile), plan, plan.guides)
    refs = {"": (train, hold)}
    if plan.truth is not None:  # the same parts of the noise-free cube, read once too
        t_train, t_hold, _ = _tile_matrices(_read_tile(open_cube(plan.truth), tile), plan)
        refs["truth_"] = (t_train, t_hold)
    T = train[1].shape[0]
    cl = np.zeros(T, np.int64) if plan.cluster is None else np.asarray(plan.cluster).ravel()
    partial = ~train[1].all(axis=1)  # texels with masked fitted samples
    out = {"tile": np.array(tile), "s": []}
    for key in refs:
        for which in ("fit", "hold"):
            out[f"{key}err_{which}"] = [np.zeros((k + 1, T)) for k in kmax]
        for name in guided:
            out[f"{key}guided[{name}]_err_hold"] = [np.zeros((k + 1, T)) for k in kmax]
    for name, (bt, _) in guided.items():
        out[f"guided[{name}]_ainv"] = np.zeros((T, 2, 2))
        out[f"guided[{name}]_proj"] = [np.zeros((2 * k, T)) for k in kmax]
    for g, m in enumerate(train[0]):
        m = m.astype(np.float64)
        s = np.zeros((T, m.shape[1], kmax[g]))
        for c in np.unique(cl):
            rows = np.flatnonzero(cl == c)
            h = bases[g][c][:kmax[g]]
            s[rows] = _coefficients(m[rows], train[1][rows], h)

            def s_of_k(texels, k, rows=rows, h=h):  # least squares at rank k (texels index ``rows``)
                idx = rows[texels]
                if not partial[idx].any():
                    return s[idx][..., :k]
                return _coefficients(m[idx], train[1][idx], h[:k])

            for key, (rt, rh) in refs.items():
                for which, part, hb in (("fit", rt, bases), ("hold", rh, hold_bases)):
                    if part is None or hb is None:
                        continue
                    y = part[0][g][rows].astype(np.float64)
                    out[f"{key}err_{which}"][g][:, rows] = _errors_by_rank(
                        y, part[1][rows], s[rows], hb[g][c][:kmax[g]], partial[rows], s_of_k)
            for name, (bt, dl) in guided.items():  # the guided model: amplitudes derived from the table
                proj = guide_projection(h, bt[rows])
                out[f"guided[{name}]_ainv"][rows] = proj[0]
                out[f"guided[{name}]_proj"][g][:, rows] = proj[1].reshape(len(rows), -1).T
                for key, (_, rh) in refs.items():
                    y = rh[0][g][rows].astype(np.float64)
                    out[f"{key}guided[{name}]_err_hold"][g][:, rows] = out[f"{key}err_hold"][g][:, rows] + \
                        _guide_change(y, s[rows], hold_bases[g][c][:kmax[g]], (bt[rows], dl[rows]), proj,
                                      partial[rows], s_of_k)
        if plan.texel_ranks is not None:
            s = _at_texel_ranks(s, m, train[1], partial, cl, bases[g], np.asarray(plan.texel_ranks[g]).ravel())
        out["s"].append(s.astype(np.float32))
    for key, (rt, rh) in refs.items():
        out[key + "ss_fit"] = rt[3]
        out[key + "n_fit"] = np.count_nonzero(rt[1], axis=1) * 3
        out[key + "ss_hold"] = np.zeros(T) if rh is None else rh[3]
        out[key + "n_hold"] = np.zeros(T, np.int64) if rh is None else np.count_nonzero(rh[1], axis=1) * 3
    return out


# --- the cube --------------------------------------------------------------------------------


@dataclass
class FactorResult:
    """Bases per group and cluster (k_max, D_train), their singular values,
    the cluster map, coefficients at the largest ranks, and per group and
    rank the squared errors per texel on fitted and held-out pairs; any
    ranks up to ``ranks`` are scored by :meth:`error` (the groups' errors
    add: the colour transform is orthonormal)."""

    colour: str
    transform: np.ndarray
    groups: tuple
    split: Split
    bases: list  # [group][cluster] (≥ k_max, D_train) float64
    singular_values: list  # [group][cluster]
    cluster: np.ndarray  # (rows, cols) int32
    ranks: tuple  # k_max per group
    err_fit: list  # [group] (k_max + 1, rows, cols)
    err_hold: list
    ss_fit: np.ndarray  # (rows, cols) Σ y² of the valid measured values at the fitted pairs
    ss_hold: np.ndarray
    n_fit: np.ndarray
    n_hold: np.ndarray
    s: list  # [group] (rows, cols, n_g, k_max_g)
    view_dirs: np.ndarray  # (V_train, 3) table directions
    light_dirs: np.ndarray
    seconds: dict = field(default_factory=dict)
    #: with a truth cube: "err_fit", "err_hold", "ss_fit", "ss_hold", "n_fit", "n_hold" against it
    truth: dict = field(default_factory=dict)
    #: texels with masked fitted samples (their coefficients at lower ranks need their own solve)
    partial: bool = False
    #: per guide name: the same factorization scored as the guided model (held-out errors differ)
    guided: dict = field(default_factory=dict)
    #: a guided model's: the guide's Gram inverse (rows, cols, 2, 2) and, per group, every basis
    #: function's projection on its functions (rows, cols, k_max, 2) (:meth:`guide_amplitudes`)
    guide_ainv: np.ndarray | None = None
    guide_proj: list | None = None

    def guide_amplitudes(self, ranks) -> tuple:
        """A guided model's amplitudes (ρ_d, ρ_s) in RGB (rows, cols, 3) at
        ``ranks``: the least-squares fit of the guide's functions to each
        texel's table (:func:`guide_amplitudes`), derived, not stored."""
        R, C = self.cluster.shape
        dec = np.zeros((R * C, 3, 2))
        for g, (grp, k) in enumerate(zip(self.groups, self.texel_ranks(ranks))):
            s = self.s[g].astype(np.float64)
            s = s * (np.arange(s.shape[-1]) < np.asarray(k)[..., None, None])  # a rank per texel, or one for all
            s = s.reshape(R * C, len(grp), s.shape[-1])
            dec[:, list(grp)] = guide_amplitudes(self.guide_ainv.reshape(R * C, 2, 2),
                                                 self.guide_proj[g].reshape(R * C, -1, 2), s)
        rgb = np.einsum("ij,tjm->tim", np.linalg.inv(self.transform), dec).reshape(R, C, 3, 2)
        return rgb[..., 0], rgb[..., 1]

    def texel_ranks(self, ranks) -> list:
        """Per colour group, the rank of every texel: ``ranks`` is one rank
        per group (all clusters alike: ints), one row per cluster
        (n_clusters, n_groups), or one rank map per group (n_groups, rows,
        cols) (rank maps (rows, cols))."""
        r = np.asarray(ranks, np.int64)
        if r.ndim == 1:
            return [int(k) for k in r]
        if r.ndim == 3:
            if r.shape != (len(self.groups),) + self.cluster.shape:
                raise ValueError(f"rank maps of shape {r.shape}, expected ({len(self.groups)}, "
                                 f"{self.cluster.shape[0]}, {self.cluster.shape[1]})")
            return list(r)
        if r.shape != (self.n_clusters, len(self.groups)):
            raise ValueError(f"cluster ranks of shape {r.shape}, expected ({self.n_clusters}, {len(self.groups)})")
        return [r[self.cluster, g] for g in range(len(self.groups))]

    @property
    def n_clusters(self) -> int:
        return len(self.bases[0]) if self.bases else 1

    def error(self, ranks, which: str = "fit", truth: bool = False) -> np.ndarray:
        """Squared error per texel (rows, cols) at ``ranks`` (one per group,
        or one row per cluster: :meth:`texel_ranks`); which: "fit" or
        "hold"; truth: against the truth cube."""
        errs = (self.truth if truth else {"err_fit": self.err_fit, "err_hold": self.err_hold})[f"err_{which}"]
        total = 0.0
        for e, k in zip(errs, self.texel_ranks(ranks)):
            total = total + (e[k] if np.ndim(k) == 0 else np.take_along_axis(e, k[None], axis=0)[0])
        return total

    def cluster_errors(self, which: str = "fit") -> list:
        """Per group, the squared error summed over each cluster's texels at
        every rank: (n_clusters, k_max + 1)."""
        errs = {"fit": self.err_fit, "hold": self.err_hold}[which]
        cl = self.cluster.ravel()
        out = []
        for e in errs:
            flat = e.reshape(e.shape[0], -1)
            out.append(np.stack([np.bincount(cl, weights=row, minlength=self.n_clusters) for row in flat], axis=1))
        return out

    def rel_error(self, ranks, which: str = "fit", truth: bool = False) -> float:
        """‖model − y‖ / ‖y‖ over the material (NaN without such pairs)."""
        ss = float((self.truth["ss_" + which] if truth else getattr(self, "ss_" + which)).sum())
        return math.sqrt(float(self.error(ranks, which, truth).sum()) / ss) if ss > 0 else math.nan

    def term(self, ranks=None) -> BasisTerm:
        """The basis term at ``ranks`` (default the largest; or one row per
        cluster, the functions above a cluster's ranks zero), coefficients
        truncated (exact where no sample is masked: the bases are
        orthonormal)."""
        V, L = len(self.view_dirs), len(self.light_dirs)
        if ranks is not None and np.ndim(ranks) == 3:  # a rank per texel: coefficients above each texel's zero
            maps = self.texel_ranks(ranks)
            h, s = [], []
            for g, m in enumerate(maps):
                k = int(m.max())
                h.append(np.stack([b[:k].reshape(k, V, L) for b in self.bases[g]]))
                s.append(self.s[g][..., :k] * (np.arange(k) < m[..., None])[:, :, None, :])
            return BasisTerm(self.transform, self.groups, h, s, self.cluster, self.view_dirs, self.light_dirs)
        if ranks is not None and np.ndim(ranks) == 2:  # a rank per cluster: zero functions above each cluster's
            r = np.asarray(ranks, np.int64)
            h, s = [], []
            for g in range(len(self.groups)):
                k = int(r[:, g].max())
                hg = np.stack([b[:k].reshape(k, V, L) for b in self.bases[g]]).copy()
                for c in range(self.n_clusters):
                    hg[c, r[c, g]:] = 0.0
                sg = self.s[g][..., :k].copy()
                sg *= (np.arange(k) < r[self.cluster, g][..., None])[:, :, None, :]
                h.append(hg)
                s.append(sg)
            return BasisTerm(self.transform, self.groups, h, s, self.cluster, self.view_dirs, self.light_dirs)
        ranks = tuple(ranks or self.ranks)
        h = []
        for g, k in enumerate(ranks):
            h.append(np.stack([b[:k].reshape(k, V, L) for b in self.bases[g]]))
        s = [si[..., :k] for si, k in zip(self.s, ranks)]
        return BasisTerm(self.transform, self.groups, h, s, self.cluster, self.view_dirs, self.light_dirs)


def _orth(a) -> np.ndarray:
    q, _ = np.linalg.qr(a)
    return q


#: passes of the subspace iteration when some samples are masked (each one
#: EM step filling them; measured on a rank-2 cube with 10 % of its samples
#: masked: the error at them falls from 9 % of the peak after 3 passes to
#: 0.3 % after 6 and 0.02 % after 10)
MASKED_PASSES = 6


def _ritz(z, gram, with_u=False):
    """Rayleigh–Ritz on the subspace z (D, l) with zᵀ YᵀY z = gram: (Ritz
    vectors as rows (l, D), largest first, signs fixed so that equal inputs
    give equal outputs on any LAPACK; singular values; with ``with_u`` the
    rotation u (l, l), signs included, with rows = (z u)ᵀ)."""
    lam, u = np.linalg.eigh((gram + gram.T) / 2)
    order = np.argsort(lam)[::-1]
    u = u[:, order]
    h = (z @ u).T
    lead = np.argmax(np.abs(h), axis=1)
    sign = np.sign(h[np.arange(len(h)), lead])
    h *= sign[:, None]
    out = (h, np.sqrt(np.maximum(lam[order], 0.0)))
    return out + (u * sign[None, :],) if with_u else out


def _subspace(cube, tiles, plan_of, z0, ks, passes, run, progress, label, keep_last=False):
    """Subspace iteration: ``passes`` passes from z0 [group][cluster] (D, l);
    returns (bases [group][cluster] (l, D) by Rayleigh–Ritz, σ, kept).  From
    the second pass on, masked samples are imputed from the previous pass's
    k leading Ritz vectors (``ks`` per group): an EM step per pass.  With
    ``keep_last`` and no masked sample, kept = {tile: (Y Z per group, Σ y²)}
    of the last pass (whose Z the bases rotate), else None."""
    z = [[_orth(zc) for zc in zg] for zg in z0]
    fill = None
    p = 0
    masked = False
    while p < passes:
        last = p == passes - 1
        jobs = [(str(cube.path), t, plan_of(t), z, fill, keep_last and last and not masked) for t in tiles]
        acc_w = [[np.zeros_like(zc) for zc in zg] for zg in z]
        acc_g = [[np.zeros((zc.shape[1],) * 2) for zc in zg] for zg in z]
        results = {}
        kept = {}
        partial = 0
        for tile, out, n_partial, extra in run(_power_job, jobs):
            results[tuple(tile)] = out
            partial += n_partial
            if extra is not None:
                kept[tuple(tile)] = extra
            if progress:
                progress(f"{label}: pass {p + 1}/{passes}", len(results), len(tiles))
        if p == 0 and partial:  # masked samples: EM needs more passes to fill them (linear convergence)
            masked = True
            passes = max(passes, MASKED_PASSES)
        for t in tiles:  # a fixed order: the same sums wherever tiles ran
            for g, per in enumerate(results[tuple(t)]):
                for c, (w, gram) in per.items():
                    acc_w[g][c] += w
                    acc_g[g][c] += gram
        if p < passes - 1:
            fill = [[_ritz(zc, gc)[0][:max(k, 1)].T for zc, gc in zip(zg, gg)] for zg, gg, k in zip(z, acc_g, ks)]
            z = [[_orth(w) for w in wg] for wg in acc_w]
        p += 1
    bases, sing, rotations = [], [], []
    for zg, gg in zip(z, acc_g):
        pairs = [_ritz(zc, gc, with_u=True) for zc, gc in zip(zg, gg)]
        bases.append([h for h, _, _ in pairs])
        sing.append([s for _, s, _ in pairs])
        rotations.append([u for _, _, u in pairs])
    return bases, sing, ((kept, rotations) if kept and len(kept) == len(tiles) else None)


@contextlib.contextmanager
def job_runner(workers: int | None = None, scheduler=None):
    """A ``run(func, jobs)`` that yields results in job order: on a Dask
    scheduler, in this process (one worker), or on one pool of local
    processes kept for every pass (starting processes costs more than a
    pass over a small cube)."""
    from concurrent.futures import ProcessPoolExecutor

    from .driver import fit_worker_context, run_jobs

    if scheduler is not None:
        yield lambda func, jobs: run_jobs(func, jobs, None, scheduler)
        return
    workers = workers or os.cpu_count() or 1
    if workers <= 1:
        yield lambda func, jobs: map(func, jobs)
        return
    with fit_worker_context() as ctx, ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        yield lambda func, jobs: pool.map(func, jobs)


def factorize_cube(cube, *, colour: str = "rgb", ranks=(8,), clusters: int = 1, split: Split | None = None,
                   params: LafortuneParams | None = None, passes: int = 3, oversample: int = 10,
                   cluster_rank: int | None = None, seed: int = 0, workers: int | None = None, scheduler=None,
                   progress=None, run=None, truth=None, guides: dict | None = None) -> FactorResult:
    """Factorize ``cube`` (path or BtfCube) in colour space ``colour``.

    ranks: the largest rank per colour group; every smaller one is scored
    in the same passes (:meth:`FactorResult.error`).  clusters > 1: local
    bases (texels clustered on their global coefficients at
    ``cluster_rank``, default max(4, twice the largest rank)).  split: held-out
    directions (default none).  params: a Lafortune fit (texel shape (rows,
    cols)) to subtract first (hybrids).  passes: subspace iterations (each
    one read of the cube).  truth: a cube path whose values the errors are
    also taken against (benchmarks: the noise-free material).  guides:
    name → lobes (texel shape (rows, cols)) whose guided held-out errors
    are scored too (model "guided", :attr:`FactorResult.guided`).
    ``progress(stage, done, total)``; ``run``: a :func:`job_runner` to
    share (default: one for this call).
    """
    if run is None:
        with job_runner(workers, scheduler) as own:
            return factorize_cube(cube, colour=colour, ranks=ranks, clusters=clusters, split=split,
                                  params=params, passes=passes, oversample=oversample, cluster_rank=cluster_rank,
                                  seed=seed, progress=progress, run=own, truth=truth, guides=guides)
    from .driver import forget_opened_cubes

    t_start = time.perf_counter()
    job = _Job.checked(cube, colour, ranks, split, params=params, passes=passes, oversample=oversample, seed=seed,
                       run=run, progress=progress, truth=truth, guides=guides)
    seconds = {}
    cluster_map = None
    if clusters > 1:
        t0 = time.perf_counter()
        cluster_map = job.cluster_texels(clusters, cluster_rank, seed)
        seconds["clustering"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bases, sing, fused = job.bases(cluster_map)
    seconds["basis"] = time.perf_counter() - t0
    split, cube = job.split, job.cube
    view_dirs = mean_directions(cube.view_dirs)[split.views]
    light_dirs = mean_directions(cube.light_dirs)[split.lights]
    hold_bases = _holdout_bases(bases, split, cube, view_dirs, light_dirs) if split.n_holdout_pairs else None
    t0 = time.perf_counter()
    if fused is not None:
        res = _fused_final(cube, job.tiles, fused, job.kmax, job.groups)
    else:
        res = _final(cube, job.tiles, job.plan_for(cluster_map), bases, hold_bases, job.kmax, run, progress,
                     "coefficients")
    seconds["coefficients"] = time.perf_counter() - t0
    forget_opened_cubes()
    seconds["total"] = time.perf_counter() - t_start
    return job.result(colour, res, bases, sing, cluster_map, view_dirs, light_dirs, seconds)


@dataclass
class _Job:
    """One factorization's reading of the cube: its colour groups and
    ranks, the split, the tiles and what each tile's plan carries (a lobe
    fit to subtract, a truth cube, guides)."""

    cube: BtfCube
    transform: np.ndarray
    groups: tuple
    kmax: list
    split: Split
    tiles: list
    params: LafortuneParams | None
    truth: object
    guides: dict | None
    hold_weights: object
    passes: int
    oversample: int
    run: object
    progress: object
    rng: np.random.Generator

    @classmethod
    def checked(cls, cube, colour, ranks, split, *, params, passes, oversample, seed, run, progress, truth,
                guides) -> "_Job":
        """The job for these arguments, each checked (one-line ConfigError)."""
        if not isinstance(cube, BtfCube):
            cube = open_cube(cube)
        if colour not in COLOUR_SPACES:
            raise ConfigError(f"colour space {colour!r} is not one of {', '.join(COLOUR_SPACES)}")
        if cube.data.shape[-1] != 3:
            raise ConfigError(f"{cube.path}: factorized representations need 3 channels, "
                              f"the cube has {cube.data.shape[-1]}")
        transform, groups = COLOUR_SPACES[colour]
        kmax = [int(k) for k in ranks]
        if len(kmax) != len(groups) or min(kmax) < 0:
            raise ConfigError(f"ranks {tuple(kmax)}: colour space {colour!r} needs {len(groups)} non-negative ranks")
        split = split or holdout_split(cube.n_views, cube.n_lights, 0.0)
        D = len(split.train_views) * len(split.train_lights)
        if max(kmax) > D:
            raise ConfigError(f"rank {max(kmax)} exceeds the {D} fitted directions")
        tiles = [tuple(int(v) for v in t) for t in cube.tiles()]
        hold_weights = _hold_weights(cube, split) if guides and split.n_holdout_pairs else None
        return cls(cube, transform, groups, kmax, split, tiles, params, truth, guides, hold_weights, passes,
                   oversample, run, progress, np.random.default_rng([seed, 104729]))

    @property
    def D(self) -> int:
        return len(self.split.train_views) * len(self.split.train_lights)

    def plan_for(self, cluster_map, with_truth: bool = True):
        """plan_of(tile) → :class:`TilePlan` (without the truth and guides
        when not ``with_truth``: a pass that only needs coefficients)."""
        def plan_of(t):
            r0, r1, c0, c1 = t
            return TilePlan(self.transform, self.groups, self.split, self.cube.cos_included,
                            None if cluster_map is None else cluster_map[r0:r1, c0:c1],
                            None if self.params is None else self.params[r0:r1, c0:c1],
                            None if self.truth is None or not with_truth else str(self.truth),
                            None if not self.guides or not with_truth else
                            {k: g[r0:r1, c0:c1] for k, g in self.guides.items()},
                            self.hold_weights if with_truth else None)
        return plan_of

    def start(self, n_clusters: int, ks) -> list:
        """Gaussian starting subspaces [group][cluster] (D, k + oversample)."""
        D = self.D
        return [[self.rng.standard_normal((D, min(D, k + self.oversample))) for _ in range(n_clusters)] for k in ks]

    def cluster_texels(self, clusters: int, cluster_rank: int | None, seed: int) -> np.ndarray:
        """The texels' clusters (rows, cols): k-means on their coefficients in
        a global basis richer than each cluster keeps."""
        k_c = cluster_rank or max(4, 2 * max(self.kmax))
        ranks_c = [min(k_c, self.D)] * len(self.groups)
        bases, _, _ = _subspace(self.cube, self.tiles, self.plan_for(None), self.start(1, ranks_c), ranks_c,
                                self.passes, self.run, self.progress, "global basis")
        res = _final(self.cube, self.tiles, self.plan_for(None, False), bases, None, ranks_c, self.run,
                     self.progress, "global coefficients")
        feats = np.concatenate([s.reshape(self.cube.rows * self.cube.cols, -1) for s in res["s"]], axis=1)
        return _kmeans(feats, clusters, seed).reshape(self.cube.rows, self.cube.cols)

    def bases(self, cluster_map):
        """(bases [group][cluster], singular values, the fused last pass or None)."""
        if max(self.kmax) == 0:  # only the Lafortune part's errors are wanted
            return [[np.zeros((0, self.D))] for _ in self.groups], [[np.zeros(0)] for _ in self.groups], None
        n_cl = 1 if cluster_map is None else int(cluster_map.max()) + 1
        # without held-out pairs, a truth, guides or clusters, the last pass's Y Z are the coefficients
        can_fuse = not self.split.n_holdout_pairs and self.truth is None and not self.guides and cluster_map is None
        return _subspace(self.cube, self.tiles, self.plan_for(cluster_map), self.start(n_cl, self.kmax), self.kmax,
                         self.passes, self.run, self.progress, "basis", keep_last=can_fuse)

    def result(self, colour, res, bases, sing, cluster_map, view_dirs, light_dirs, seconds) -> FactorResult:
        """The :class:`FactorResult` of the final pass ``res``, with one
        per guide (their held-out errors differ)."""
        cube = self.cube
        cmap = np.zeros((cube.rows, cube.cols), np.int32) if cluster_map is None else cluster_map.astype(np.int32)
        out = FactorResult(colour, self.transform, self.groups, self.split, bases, sing, cmap, tuple(self.kmax),
                           res["err_fit"], res["err_hold"], res["ss_fit"], res["ss_hold"], res["n_fit"], res["n_hold"],
                           res["s"], view_dirs, light_dirs, seconds,
                           {k[len("truth_"):]: v for k, v in res.items() if k.startswith("truth_") and "guided" not in k},
                           bool(np.any(res["n_fit"] < 3 * self.D)))
        out.guided = {name: _guided_result(out, res, f"guided[{name}]_") for name in self.guides or {}}
        return out


def _guided_result(fr: FactorResult, res: dict, tag: str) -> FactorResult:
    """``fr`` scored as the guided model of the guide ``tag`` of a final pass
    ``res`` (its held-out errors; the guide's projections)."""
    if tag + "ainv" not in res:  # no held-out pairs: the guided model is the factorization
        return dataclasses.replace(fr, guided={})
    R, C = fr.cluster.shape
    proj = [p.reshape(-1, 2, R, C).transpose(2, 3, 0, 1) for p in res[tag + "proj"]]
    return dataclasses.replace(
        fr, err_hold=res[tag + "err_hold"], guided={}, guide_ainv=res[tag + "ainv"], guide_proj=proj,
        truth={**fr.truth, **{k[len("truth_" + tag):]: v for k, v in res.items() if k.startswith("truth_" + tag)}})


def _hold_weights(cube, split: Split):
    """Interpolation weights (sparse (D_hold, D_train)) of the held-out
    pairs over the fitted pairs, in the order of both parts."""
    from ..geometry.interpolation import pair_weights

    vd, ld = mean_directions(cube.view_dirs), mean_directions(cube.light_dirs)
    lights = build_lookup(ld[split.lights], name="fitted light directions")
    views = build_lookup(vd[split.views], name="fitted view directions")
    vi, li = np.nonzero(~split.train_pairs())
    return pair_weights(lights, views, ld[li], vd[vi])


def _holdout_bases(bases, split: Split, cube, view_dirs, light_dirs):
    """Each basis interpolated at the held-out pairs, (k, D_hold), in the
    (view, light) row-major order of the held-out pairs."""
    lights = build_lookup(light_dirs, name="fitted light directions")
    views = build_lookup(view_dirs, name="fitted view directions")
    all_v = mean_directions(cube.view_dirs)
    all_l = mean_directions(cube.light_dirs)
    hold = ~split.train_pairs()
    vi, li = np.nonzero(hold)
    V, L = len(view_dirs), len(light_dirs)
    out = []
    for bg in bases:
        og = []
        for b in bg:
            h = b.reshape(len(b), V, L)
            og.append(np.moveaxis(interpolate_basis(h, lights, views, all_l[li], all_v[vi]), -1, 0))
        out.append(og)
    return out


def rescore(cube: BtfCube, fr: FactorResult, ranks, *, cluster_ranks=None, lobes: LafortuneParams | None = None,
            guided: bool = False, run, progress=None, texel_ranks=None) -> FactorResult:
    """``fr`` at smaller ``ranks`` (one per group; ``cluster_ranks``: one row
    per cluster, the functions above a cluster's ranks zero), its
    coefficients and errors from one more pass on the same bases: what a
    texel with masked samples needs, whose least-squares coefficients at a
    lower rank are not the truncation of those at the largest.  ``lobes``:
    the lafortune part subtracted first (hybrids) or, with ``guided``, the
    guide of a guided model; ``run``: a :func:`job_runner`;
    ``texel_ranks``: one rank map per group (rows, cols), the coefficients
    kept at each texel's rank (``ranks`` then the largest)."""
    from .driver import forget_opened_cubes

    tiles = [tuple(int(v) for v in t) for t in cube.tiles()]
    split = fr.split
    weights = _hold_weights(cube, split) if guided and split.n_holdout_pairs else None
    clustered = fr.n_clusters > 1

    def plan_of(t):
        r0, r1, c0, c1 = t
        part = None if lobes is None else lobes[r0:r1, c0:c1]
        return TilePlan(fr.transform, fr.groups, split, cube.cos_included,
                        fr.cluster[r0:r1, c0:c1] if clustered else None,
                        None if guided else part, None, {"g": part} if guided else None, weights,
                        None if texel_ranks is None else [m[r0:r1, c0:c1] for m in texel_ranks])

    ranks = tuple(int(k) for k in ranks)
    bases = [[b[:k] for b in bg] for bg, k in zip(fr.bases, ranks)]
    if cluster_ranks is not None:  # the functions above a cluster's ranks are zero (their coefficients come out zero)
        cr = np.asarray(cluster_ranks)
        bases = [[np.concatenate([b[:cr[c, g]], np.zeros_like(b[cr[c, g]:])]) for c, b in enumerate(bg)]
                 for g, bg in enumerate(bases)]
    hold = _holdout_bases(bases, split, cube, fr.view_dirs, fr.light_dirs) if split.n_holdout_pairs else None
    res = _final(cube, tiles, plan_of, bases, hold, ranks, run, progress, "coefficients")
    forget_opened_cubes()
    out = FactorResult(fr.colour, fr.transform, fr.groups, split, bases, fr.singular_values, fr.cluster, ranks,
                       res["err_fit"], res["err_hold"], res["ss_fit"], res["ss_hold"], res["n_fit"], res["n_hold"],
                       res["s"], fr.view_dirs, fr.light_dirs, fr.seconds, partial=fr.partial)
    return _guided_result(out, res, "guided[g]_") if guided else out


def _final(cube, tiles, plan_of, bases, hold_bases, kmax, run, progress, label) -> dict:
    """Every tile's :func:`_final_job`, assembled: "s" [group] (R, C, n_g,
    k_g); "[truth_]err_fit" / "err_hold" [group] (k_g + 1, R, C); sums of
    squares and counts (R, C)."""
    R, C = cube.rows, cube.cols
    kmax = [int(k) for k in kmax]
    jobs = [(str(cube.path), t, plan_of(t), bases, hold_bases, kmax) for t in tiles]
    groups_n = plan_of(tiles[0]).groups
    out = {"s": [np.zeros((R, C, len(g), k), np.float32) for g, k in zip(groups_n, kmax)]}
    done = 0
    for data in run(_final_job, jobs):
        r0, r1, c0, c1 = (int(v) for v in data["tile"])
        tr, tc = r1 - r0, c1 - c0
        for key, a in data.items():
            if key == "tile":
                continue
            if key == "s":
                for g, s in enumerate(a):
                    out["s"][g][r0:r1, c0:c1] = s.reshape(tr, tc, *s.shape[1:])
            elif isinstance(a, list):
                if key not in out:
                    out[key] = [np.zeros((x.shape[0], R, C)) for x in a]
                for g, x in enumerate(a):
                    out[key][g][:, r0:r1, c0:c1] = x.reshape(x.shape[0], tr, tc)
            else:
                if key not in out:
                    out[key] = np.zeros((R, C) + a.shape[1:], a.dtype)
                out[key][r0:r1, c0:c1] = a.reshape(tr, tc, *a.shape[1:])
        done += 1
        if progress:
            progress(label, done, len(tiles))
    for key in ("err_fit", "err_hold"):  # a cube with no held-out pairs still has (zero) held-out errors
        out.setdefault(key, [np.zeros((k + 1, R, C)) for k in kmax])
    return out


def _fused_final(cube, tiles, fused, kmax, groups) -> dict:
    """What :func:`_final` computes, from the last pass's Y Z of a cube with
    every sample valid: s = (Y Z)·U (the Ritz rotation), and the error at
    rank k, ‖y‖² − Σ_{i≤k} ‖s_i‖² (the bases are orthonormal)."""
    kept, rotations = fused
    R, C = cube.rows, cube.cols
    out = {"s": [np.zeros((R, C, len(g), k), np.float32) for g, k in zip(groups, kmax)],
           "err_fit": [np.zeros((k + 1, R, C)) for k in kmax], "err_hold": [np.zeros((k + 1, R, C)) for k in kmax],
           "ss_fit": np.zeros((R, C)), "ss_hold": np.zeros((R, C)), "n_fit": np.zeros((R, C), np.int64),
           "n_hold": np.zeros((R, C), np.int64)}
    D = cube.n_views * cube.n_lights
    for t in tiles:
        r0, r1, c0, c1 = t
        tr, tc = r1 - r0, c1 - c0
        yz, yy = kept[tuple(t)]
        out["ss_fit"][r0:r1, c0:c1] = sum(yy).reshape(tr, tc)
        out["n_fit"][r0:r1, c0:c1] = 3 * D
        for g, k in enumerate(kmax):
            s = yz[g] @ rotations[g][0][:, :k]  # (T, n, k)
            out["s"][g][r0:r1, c0:c1] = s.reshape(tr, tc, *s.shape[1:])
            captured = np.concatenate([np.zeros((s.shape[0], 1)), np.cumsum(np.einsum("tnk,tnk->tk", s, s), 1)], 1)
            err = np.maximum(yy[g][:, None] - captured, 0.0)  # below ~1e-16·‖y‖² it is rounding: 0
            out["err_fit"][g][:, r0:r1, c0:c1] = err.T.reshape(k + 1, tr, tc)
    return out


def _kmeans(feats, k, seed) -> np.ndarray:
    """Cluster labels 0..k'−1 (empty clusters dropped, relabelled by size)."""
    from scipy.cluster.vq import kmeans2

    feats = np.asarray(feats, np.float64)
    k = min(int(k), len(feats))
    if k <= 1:
        return np.zeros(len(feats), np.int32)
    _, labels = kmeans2(feats, k, minit="++", seed=np.random.default_rng([seed, 15485863]), iter=30)
    used, counts = np.unique(labels, return_counts=True)
    order = used[np.argsort(-counts, kind="stable")]
    remap = np.zeros(labels.max() + 1, np.int32)
    remap[order] = np.arange(len(order))
    return remap[labels]
