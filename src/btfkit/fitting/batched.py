"""Batched Levenberg–Marquardt over all texels of a tile at once (numpy).

The same separable problem as :mod:`btfkit.fitting.lafortune_fit`: for a
lobe shape x the albedos (ρ_d, α) of each channel are the exact bounded
least-squares solution, and only x is iterated.  Every texel of a tile moves
at once: the lobe values, Jacobians and normal equations are stacked arrays
and one ``np.linalg.solve`` call takes every texel's step.

Step (Levenberg 1944, Marquardt 1963): (JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr, taken
when it lowers the texel's cost (λ /= 3) and refused otherwise (λ *= 4).
J is Kaufman's approximation of the Jacobian of the variable-projection
residual, the lobe derivative projected off the span of the free linear
columns (Kaufman, "A variable projection method for solving separable
nonlinear least squares problems", BIT 15, 1975); it keeps the step from
fighting the re-solved albedos.  Steps are clipped to the bounds of
``lafortune_fit`` (a projected LM) and the first lobe is renormalised to
max|C| = 1 after every step, which does not change the cost.

Warm starts: every texel begins at the best, by cost, of the options'
starts (or of given candidates); a second pass then offers each texel its
four neighbours' solutions, so a texel stuck in a poor basin takes the
shape its neighbours found (materials are piecewise smooth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..reflectance import BASE_MIN
from . import lafortune_fit as lf
from .options import FitOptions, FitStatus
from .samples import TileSamples

__all__ = ["BatchedFit", "solve_albedos", "fit_lobes_batched", "nnls2_batched"]

#: texels per block of the Jacobian arrays (T·D·C·P floats each)
_BLOCK = 128
_LAMBDA0 = 1e-3
_LAMBDA_MAX = 1e12
_TWO_PI = 2.0 * math.pi


@dataclass
class BatchedFit:
    """Per-texel results (float64): ρ_d, ρ_s (T, C), lobe_c (T, K, 3),
    lobe_n (T, K), x (T, K, 4) lobe variables, rmse (T,), cost (T,) (as
    ``PreparedFit.cost``), n_evals (T,), status (T,) int8."""

    rho_d: np.ndarray
    rho_s: np.ndarray
    lobe_c: np.ndarray
    lobe_n: np.ndarray
    x: np.ndarray
    rmse: np.ndarray
    cost: np.ndarray
    n_evals: np.ndarray
    status: np.ndarray


def nnls2_batched(s_aa, s_as, s_ss, s_ay, s_sy, s_max):
    """Vectorised ``lafortune_fit._nnls2``: argmin over d ≥ 0, 0 ≤ s ≤ s_max
    of the convex quadratic with normal matrix [[s_aa, s_as], [s_as, s_ss]]
    and right side (s_ay, s_sy); all arguments broadcast (s_max may be inf).
    The minimum of a convex quadratic on a box is the unconstrained one when
    feasible, else the best of the clipped one-variable minima on the edges."""
    det = s_aa * s_ss - s_as * s_as
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok = det > lf._COLLINEAR * s_aa * s_ss
        rd = np.where(ok, (s_ss * s_ay - s_as * s_sy) / np.where(ok, det, 1.0), -1.0)
        rs = np.where(ok, (s_aa * s_sy - s_as * s_ay) / np.where(ok, det, 1.0), -1.0)
        inv_aa = np.where(s_aa > 0, 1.0 / np.where(s_aa > 0, s_aa, 1.0), 0.0)
        inv_ss = np.where(s_ss > 0, 1.0 / np.where(s_ss > 0, s_ss, 1.0), 0.0)
    s_max = np.broadcast_to(s_max, np.shape(rd))
    cands = [
        (np.maximum(s_ay, 0.0) * inv_aa, np.zeros_like(rd)),
        (np.zeros_like(rd), np.minimum(np.maximum(s_sy, 0.0) * inv_ss, s_max)),
        (np.maximum(s_ay - np.where(np.isfinite(s_max), s_max, 0.0) * s_as, 0.0) * inv_aa,
         np.where(np.isfinite(s_max), s_max, 0.0)),
    ]
    best_d, best_s = np.zeros_like(rd), np.zeros_like(rd)
    best_q = np.zeros_like(rd)
    for d, s in cands:
        with np.errstate(invalid="ignore", over="ignore"):
            q = d * (d * s_aa + 2.0 * s * s_as - 2.0 * s_ay) + s * (s * s_ss - 2.0 * s_sy)
        better = q < best_q  # False where q is NaN: such a candidate is never taken
        best_d, best_s, best_q = np.where(better, d, best_d), np.where(better, s, best_s), np.where(better, q, best_q)
    feasible = ok & (rd >= 0.0) & (rs >= 0.0) & (rs <= s_max)
    return np.where(feasible, rd, best_d), np.where(feasible, rs, best_s)


class _Batch:
    """The scaled problem of a set of texels: y/scale, w/mean(w)."""

    def __init__(self, y, w, a, p, albedo_max, n_lobes, layout):
        self.y, self.w, self.a, self.p = y, w, a, p
        self.albedo_max = albedo_max  # (T,)
        self.n_lobes = n_lobes
        self.layout = layout
        self.wa2 = w * (a * a)[..., None]  # (T, D, C)
        self.way = w * a[..., None] * y
        self.s_aa = self.wa2.sum(axis=1)
        self.s_ay = self.way.sum(axis=1)

    def subset(self, idx) -> "_Batch":
        b = object.__new__(_Batch)
        for name in ("y", "w", "a", "p", "albedo_max", "wa2", "way", "s_aa", "s_ay"):
            setattr(b, name, getattr(self, name)[idx])
        b._pt = None if getattr(self, "_pt", None) is None else self._pt[idx]
        b.n_lobes, b.layout = self.n_lobes, self.layout
        return b

    @staticmethod
    def lobes(x):
        """C (T, K, 3) with the first lobe normalised, n (T, K), from x (T, K, 4)."""
        c = x[..., :3].copy()
        m = np.max(np.abs(c[:, 0]), axis=-1)
        c[:, 0] /= np.maximum(m, 1e-12)[:, None]
        return c, np.exp(x[..., 3])

    def terms(self, x):
        """Lobe values v (T, K, D), log b, max(b, BASE_MIN), C, n; the rules
        of ``reflectance.lafortune.lobe_value`` (zero where b ≤ BASE_MIN)."""
        c, n = self.lobes(x)
        b = c @ self.pt  # (T, K, D)
        bm = np.maximum(b, BASE_MIN)
        logb = np.log(bm)
        v = np.exp(n[..., None] * logb)
        v *= b > BASE_MIN
        return v, logb, bm, c, n

    @property
    def pt(self):
        """p transposed (T, 3, D), formed once."""
        if getattr(self, "_pt", None) is None:
            self._pt = np.ascontiguousarray(np.swapaxes(self.p, 1, 2))
        return self._pt

    def column(self, v, n):
        """S (T, D) = g(n₁)·Σ_j v_j with g(n) = (n + 2)/(2π)."""
        return v.sum(axis=1) * ((n[:, 0] + 2.0) / _TWO_PI)[:, None]

    def albedos(self, s):
        """Bounded (ρ_d, α) (T, C) for the lobe column S (T, D)."""
        ss = np.stack([s, s * s], axis=1)  # (T, 2, D)
        m = ss @ self.wa2  # (T, 2, C): Σ w a² S, Σ w a² S²
        s_sy = (s[:, None, :] @ self.way)[:, 0]
        return nnls2_batched(self.s_aa, m[:, 0], m[:, 1], self.s_ay, s_sy, self.albedo_max[:, None])

    def residual(self, s, rho_d, al):
        return self.y - self.a[..., None] * (rho_d[:, None, :] + s[..., None] * al[:, None, :])

    def cost(self, x):
        """Projected cost Σ w r² (T,) and (ρ_d, α, S)."""
        v, _, _, _, n = self.terms(x)
        s = self.column(v, n)
        rho_d, al = self.albedos(s)
        r = self.residual(s, rho_d, al)
        f = np.sum(self.w * r * r, axis=(1, 2))
        return np.where(np.isfinite(f), f, np.inf), rho_d, al, s

    def step_system(self, x):
        """(JᵀJ, Jᵀr) (T, P, P), (T, P) in the solver's variables z."""
        v, logb, bm, c, n = self.terms(x)
        g1 = (n[:, 0] + 2.0) / _TWO_PI
        s = self.column(v, n)
        rho_d, al = self.albedos(s)
        # dS/dC_jk = g₁ n_j v_j p_k / b_j; dS/dlog n_j = g₁ n_j v_j log b_j (+ n₁L/2π for j = 1)
        dv_db = v * (n[..., None] / bm)  # (T, K, D)
        t, k, d = v.shape
        js = np.empty((t, d, k, 4))
        js[..., :3] = g1[:, None, None, None] * (dv_db[:, :, :, None] * self.p[:, None, :, :]).swapaxes(1, 2)
        js[..., 3] = g1[:, None, None] * np.swapaxes(v * logb * n[..., None], 1, 2)
        js[:, :, 0, 3] += (n[:, 0] / _TWO_PI)[:, None] * v.sum(axis=1)
        # first lobe: C₁ = u/m at m = 1 (x is kept normalised): dC/du = I − C e_kᵀ sgn u_k
        kmax = np.argmax(np.abs(c[:, 0]), axis=-1)
        radial = (js[:, :, 0, :3] @ c[:, 0, :, None])[..., 0]  # (T, D)
        sgn = np.sign(c[np.arange(t), 0, kmax])
        js[np.arange(t)[:, None], np.arange(d)[None, :], 0, kmax[:, None]] -= radial * sgn[:, None]
        jz = js.reshape(t, d, 4 * k) @ self.layout.expand_matrix  # (T, D, P)
        sw = np.sqrt(self.w)
        r = np.swapaxes(sw * self.residual(s, rho_d, al), 1, 2)  # (T, C, D) weighted residual
        # residual Jacobian: −√w a α_c dS/dz, then Kaufman: minus its projection
        # on the free linear columns √w a and √w a S of each channel
        swa = np.swapaxes(sw * self.a[..., None], 1, 2)  # (T, C, D)
        jr = (-swa * al[..., None])[..., None] * jz[:, None]  # (T, C, D, P)
        cols = np.stack([swa, swa * s[:, None, :]], axis=-1)  # (T, C, D, 2)
        free = np.stack([rho_d > 0, (al > 0) & (al < self.albedo_max[:, None])], axis=-1)  # (T, C, 2)
        cols = cols * free[:, :, None, :]
        colt = np.swapaxes(cols, -1, -2)
        gram = colt @ cols + np.eye(2) * (~free)[..., None]  # 1 on the diagonal of fixed columns
        coef = np.linalg.solve(gram, colt @ jr)  # (T, C, 2, P)
        jr -= cols @ coef
        jr = jr.reshape(t, -1, jr.shape[-1])
        jrt = np.swapaxes(jr, 1, 2)
        return jrt @ jr, (jrt @ r.reshape(t, -1, 1))[..., 0]


def _normalise(x):
    """First lobe to max|C| = 1 (the cost depends on it only through C/max|C|)."""
    x = x.copy()
    m = np.max(np.abs(x[:, 0, :3]), axis=-1)
    x[:, 0, :3] /= np.maximum(m, 1e-12)[:, None]
    return x


def _lm(batch: _Batch, x, iterations, xtol):
    """Run LM from x (T, K, 4) for at most ``iterations`` steps per texel;
    returns (x, cost, evals, converged)."""
    layout = batch.layout
    lo, hi = layout.bounds()
    t = x.shape[0]
    z = np.array([layout.reduce(xi.ravel()) for xi in x]) if t else np.zeros((0, lo.size))
    f, _, _, _ = batch.cost(x)
    lam = np.full(t, _LAMBDA0)
    evals = np.ones(t, np.int32)
    done = np.zeros(t, bool)
    expand = layout.expand_matrix
    k = batch.n_lobes
    for _ in range(iterations):
        act = np.flatnonzero(~done)
        if act.size == 0:
            break
        for b0 in range(0, act.size, _BLOCK):
            idx = act[b0 : b0 + _BLOCK]
            sub = batch.subset(idx)
            xs = (z[idx] @ expand.T).reshape(-1, k, 4)
            jtj, jtr = sub.step_system(xs)
            diag = np.einsum("tpp->tp", jtj)
            floor = 1e-12 * np.max(diag, axis=1, keepdims=True) + 1e-300
            damp = lam[idx, None] * np.maximum(diag, floor)
            a = jtj + damp[..., None] * np.eye(diag.shape[1])
            with np.errstate(all="ignore"):
                try:
                    delta = -np.linalg.solve(a, jtr[..., None])[..., 0]
                except np.linalg.LinAlgError:
                    delta = -np.stack([np.linalg.lstsq(ai, gi, rcond=None)[0] for ai, gi in zip(a, jtr)])
            delta = np.where(np.isfinite(delta), delta, 0.0)
            z_new = np.clip(z[idx] + delta, lo, hi)
            x_new = _normalise((z_new @ expand.T).reshape(-1, k, 4))
            z_new = np.array([layout.reduce(xi.ravel()) for xi in x_new])
            f_new, _, _, _ = sub.cost(x_new)
            evals[idx] += 1
            better = f_new < f[idx]
            step = np.max(np.abs(z_new - z[idx]) / (np.abs(z[idx]) + 1.0), axis=1)
            rel = (f[idx] - f_new) / np.maximum(f[idx], 1e-300)
            z[idx] = np.where(better[:, None], z_new, z[idx])
            # converged: an accepted step that changed little, or a cost at round-off
            small = better & ((step < xtol) | (rel < xtol**2))
            tiny = f[idx] <= 1e-28 * batch.y[idx].shape[1]
            f[idx] = np.where(better, f_new, f[idx])
            lam[idx] = np.where(better, lam[idx] / 3.0, lam[idx] * 4.0)
            done[idx] |= small | tiny | (lam[idx] > _LAMBDA_MAX)
    x = (z @ expand.T).reshape(-1, k, 4) if t else x
    return _normalise(x) if t else x, f, evals, done


def _candidates(options: FitOptions, n_lobes, extra=None):
    """(S, K, 4) start vectors: the options' starts, the grid (single lobe
    only: for more lobes the grid's combinations are too many), ``extra``."""
    base = np.array([s.reshape(n_lobes, 4) for s in lf.screening_starts(options, n_lobes)])
    if extra is not None:
        base = np.concatenate([np.asarray(extra).reshape(-1, n_lobes, 4), base])
    return base


def _screen(batch: _Batch, cands):
    """Per texel the candidate of least cost: cands (S, K, 4) or (T, S, K, 4)."""
    t = batch.y.shape[0]
    if cands.ndim == 3:
        cands = np.broadcast_to(cands, (t,) + cands.shape)
    best_f = np.full(t, np.inf)
    best = cands[:, 0].copy()
    layout = batch.layout
    for s in range(cands.shape[1]):
        xs = cands[:, s]
        if layout.isotropic:
            xs = xs.copy()
            xs[..., 0] = xs[..., 1] = (xs[..., 0] + xs[..., 1]) / 2
        xs = _normalise(np.clip(xs, *[b.reshape(-1, 4) for b in lf._bounds(batch.n_lobes)]))
        f, _, _, _ = batch.cost(xs)
        better = f < best_f
        best[better], best_f[better] = xs[better], f[better]
    return best


def _neighbour_candidates(x, shape):
    """(T, 5, K, 4): each texel's own x and its 4 neighbours' (edge-replicated)."""
    rows, cols = shape
    g = x.reshape(rows, cols, *x.shape[1:])
    pad = np.pad(g, ((1, 1), (1, 1)) + ((0, 0),) * (g.ndim - 2), mode="edge")
    out = [g, pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]]
    return np.stack([o.reshape(rows * cols, *x.shape[1:]) for o in out], axis=1)


def _scaled(samples: TileSamples, options: FitOptions, idx):
    """Scaled arrays of texels ``idx``: y/scale, w/mean(w) over valid samples."""
    y = samples.y[idx]
    w = np.broadcast_to(samples.w[idx], y.shape).astype(np.float64)
    wmax = np.max(w, axis=(1, 2))
    w = w / wmax[:, None, None]
    nval = np.count_nonzero(w, axis=(1, 2))
    w = w / (np.sum(w, axis=(1, 2)) / nval)[:, None, None]
    peak = np.max(np.abs(y), axis=(1, 2))
    scale = peak * np.sqrt(np.sum(w * (y / peak[:, None, None]) ** 2, axis=(1, 2)) / nval)
    albedo_max = np.full(len(idx), np.inf) if options.max_lobe_albedo is None else options.max_lobe_albedo / scale
    return y / scale[:, None, None], w, samples.a[idx], samples.p[idx], scale, albedo_max


def solve_albedos(samples: TileSamples, x, options: FitOptions, *, isotropic=False):
    """ρ_d, ρ_s (T, C), rmse (T,), cost (T,) for fixed lobe variables x (T, K, 4).

    The exact bounded least squares of :mod:`lafortune_fit`, on every valid
    sample; texels without a positive valid value get ρ = 0.
    """
    t, _, n_ch = samples.y.shape
    k = x.shape[1]
    rho_d, rho_s = np.zeros((t, n_ch)), np.zeros((t, n_ch))
    rmse, cost = np.zeros(t), np.zeros(t)
    live = _live(samples)
    idx = np.flatnonzero(live)
    for b0 in range(0, idx.size, _BLOCK):
        i = idx[b0 : b0 + _BLOCK]
        y, w, a, p, scale, amax = _scaled(samples, options, i)
        batch = _Batch(y, w, a, p, amax, k, lf._Layout(k, isotropic))
        if k == 0:
            s = np.zeros(y.shape[:2])
            rd, al = nnls2_batched(batch.s_aa, 0.0, 0.0, batch.s_ay, 0.0, 0.0)
            n1 = np.zeros(len(i))
        else:
            v, _, _, _, n = batch.terms(_normalise(x[i]))
            s = batch.column(v, n)
            rd, al = batch.albedos(s)
            n1 = n[:, 0]
        r = batch.residual(s, rd, al)
        cost[i] = np.einsum("tdc,tdc->t", w * r, r)
        rho_d[i] = rd * scale[:, None]
        rho_s[i] = al * ((n1 + 2.0) / _TWO_PI)[:, None] * scale[:, None]
        valid = np.all(samples.w[i] > 0, axis=2)
        nval = np.count_nonzero(valid, axis=1) * n_ch
        rmse[i] = scale * np.sqrt(np.einsum("tdc,tdc->t", r * valid[..., None], r) / nval)
    # black texels: the model is 0; rmse of the values, cost as in PreparedFit
    black = _has_data(samples) & ~live
    for i in np.flatnonzero(black):
        yv = samples.texel(i)[0]
        rmse[i] = lf._rms(yv)
        cost[i] = float(yv.size) if np.any(yv < 0) else 0.0
    return rho_d, rho_s, rmse, cost


def _has_data(samples: TileSamples):
    return np.any(samples.valid, axis=1)


def _live(samples: TileSamples):
    """Texels with a positive valid value (fitted; others are black or empty)."""
    return np.any((samples.y > 0) & (samples.w > 0), axis=(1, 2))


def eligible(samples: TileSamples, n_lobes: int, isotropic: bool):
    """Texels with enough valid samples for a lobe fit (as ``fit_texel``)."""
    nval = np.count_nonzero(samples.valid, axis=1)
    return _live(samples) & (nval >= 2 + lf._lobe_dof(n_lobes, isotropic))


def fit_lobes_batched(samples: TileSamples, options: FitOptions, *, n_lobes=None, isotropic=None,
                      texels=None, init=None, directions=None, neighbours=True) -> BatchedFit:
    """Fit ``n_lobes`` lobes to every texel of a tile with batched LM.

    texels: bool mask (T,) of the texels to fit (default all; the others
    keep the placeholder lobes); init: (T, S, K, 4) or (S, K, 4) extra start candidates (e.g. a simpler
    model's solution with a lobe added), screened with the options' starts;
    directions: indices of the directions the iterations use (ρ, rmse and
    cost are then computed on all); neighbours: run the neighbour pass
    (needs ``samples.shape`` to be the tile's).  Texels that are black, have
    no data or too few samples for the lobes get the diffuse-only fit and
    the status :func:`lafortune_fit.fit_texel` gives them.
    """
    k = options.n_lobes if n_lobes is None else n_lobes
    iso = (not options.aniso) if isotropic is None else bool(isotropic)
    t = samples.n_texels
    status = np.full(t, FitStatus.CONVERGED, np.int8)
    evals = np.zeros(t, np.int32)
    c_none, n_none = lf._placeholder_lobes(options, k)
    x_none = np.column_stack([c_none, np.log(n_none)]) if k else np.zeros((0, 4))
    x = np.broadcast_to(x_none, (t, k, 4)).copy()
    fit_mask = eligible(samples, k, iso) if k else np.zeros(t, bool)
    if texels is not None:
        fit_mask &= np.asarray(texels, bool)
    idx = np.flatnonzero(fit_mask)
    if idx.size:
        sub = samples if directions is None else samples.take(directions=directions)
        y, w, a, p, _, amax = _scaled(sub, options, idx)
        layout = lf._Layout(k, iso)
        batch = _Batch(y, w, a, p, amax, k, layout)
        cands = _candidates(options, k)
        if init is not None:
            init = np.asarray(init, dtype=np.float64)
            init = init[idx] if init.ndim == 4 else np.broadcast_to(init, (idx.size,) + init.shape)
            cands = np.concatenate([init, np.broadcast_to(cands, (idx.size,) + cands.shape)], axis=1)
        xt = _screen(batch, cands)
        xt, f, ev, conv = _lm(batch, xt, options.fast_iterations, options.xtol_rel)
        evals[idx] += ev + cands.shape[-3]
        if neighbours and samples.shape[0] * samples.shape[1] == t and t > 1:
            full = np.broadcast_to(x_none, (t, k, 4)).copy()
            full[idx] = xt
            nb = _neighbour_candidates(full, samples.shape)[idx]
            # a neighbour outside the fitted set offers the placeholder; harmless
            x2 = _screen(batch, nb)
            moved = np.any(x2 != xt, axis=(1, 2))
            if np.any(moved):
                m = np.flatnonzero(moved)
                xm, fm, evm, convm = _lm(batch.subset(m), x2[m], options.fast_iterations, options.xtol_rel)
                keep = fm < f[m]
                xt[m[keep]], conv[m[keep]] = xm[keep], convm[keep]
                evals[idx[m]] += evm + 5
        x[idx] = xt
        status[idx] = np.where(conv, FitStatus.CONVERGED, FitStatus.MAX_EVALS)
    has = _has_data(samples)
    live = _live(samples)
    status[~fit_mask & live] = FitStatus.DIFFUSE_ONLY
    status[has & ~live] = FitStatus.BLACK
    status[~has] = FitStatus.NO_DATA
    rho_d, rho_s, rmse, cost = solve_albedos(samples, np.where(fit_mask[:, None, None], x, x_none) if k else x,
                                             options, isotropic=iso)
    if k:
        rho_s[~fit_mask] = 0.0
        # diffuse-only texels: ρ_d alone (the column is dropped, not zeroed by NNLS)
        dif = np.flatnonzero(~fit_mask & live)
        if dif.size:
            rd0, _, rm0, co0 = solve_albedos(samples.take(texels=dif), np.zeros((dif.size, 0, 4)), options)
            rho_d[dif], rmse[dif], cost[dif] = rd0, rm0, co0
    c, n = _Batch.lobes(x) if k else (np.zeros((t, 0, 3)), np.zeros((t, 0)))
    return BatchedFit(rho_d, rho_s, c, n, x, rmse, cost, evals, status)
