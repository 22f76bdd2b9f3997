"""Batched Levenberg–Marquardt over all texels of a tile at once (numpy).

The same separable problem as :mod:`btfkit.fitting.lafortune_fit`: for a
lobe shape x the albedos (ρ_d, α) of each channel are the exact bounded
least-squares solution, and only x is iterated.  Every texel of a tile moves
at once: the lobe values, Jacobians and normal equations are stacked arrays
and one ``np.linalg.solve`` call takes every texel's step.

Step (Levenberg 1944, Marquardt 1963): (JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr, taken
when it lowers the texel's cost (λ /= 3) and refused otherwise (λ *= 4; the
normal equations of a refused step are reused).  J is Kaufman's
approximation of the Jacobian of the variable-projection residual, the lobe
derivative projected off the span of the free linear columns (Kaufman, "A
variable projection method for solving separable nonlinear least squares
problems", BIT 15, 1975); it keeps the step from fighting the re-solved
albedos.  With G = √w·a·∂S/∂x and Q = √w·[a, a·S] the free columns,
JᵀJ = Σ_c α_c² (GᵀG − GᵀQ (QᵀQ)⁻¹ QᵀG) and Jᵀr = −Σ_c α_c (Gᵀr_c −
GᵀQ (QᵀQ)⁻¹ Qᵀr_c): one product [G Q]ᵀ[G Q r] per texel gives every term,
so the long direction axis is reduced once per step.  Steps are clipped to
the bounds of ``lafortune_fit`` (a projected LM) and the first lobe is
renormalised to max|C| = 1 after every step, which does not change the cost.

Reduced problems (when the tile has more directions than
``fast_directions`` + ``fast_highlight_directions``):

1. the starts are screened and a first LM pass runs on a stratified subset
   of exact samples (:func:`samples.stratified_directions`, weighted so
   that its cost estimates the cost over all directions; the near-mirror
   bins are taken whole, so a narrow lobe's peak is seen as it is);
2. a second pass refines each texel on the ``fast_highlight_directions``
   directions where its fitted lobes are largest, one by one, plus one
   pseudo-sample per direction group for all the others
   (:class:`_GroupSums`).  A group is a cell of p = ω_i ⊙ ω_r, through
   which alone a lobe depends on the direction; its pseudo-sample has
   at = √Σat², yt = Σat·yt/at and p the at²-weighted mean, so its cost is
   the group's cost exactly where the lobe column is constant over the
   group, and every value counts (a subset would leave out most of them:
   a broad lobe, determined by all samples alike, then lands several
   standard errors off);
3. the exact gradient Jᵀr on every direction (one pass, no normal matrix)
   and the second pass's JᵀJ predict the cost decrease of a Gauss–Newton
   step; only texels where it exceeds one noise variance (the step would
   move them by more than about one standard error: a lobe that varies
   over a group by more than the noise) take up to
   ``fast_refine_iterations`` LM steps on every direction.

ρ, the rmse and the cost are then computed on all directions.  The cube
reader sorts a tile's sample columns by group (``samples.cube_tile_samples``)
so that each group's sums are contiguous segments.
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
from .samples import TileSamples, direction_groups, stratified_directions

__all__ = ["BatchedFit", "solve_albedos", "fit_lobes_batched", "nnls2_batched", "n_direction_groups", "polish"]

#: texels per block of the all-direction evaluations (cache-sized temporaries)
_BLOCK = 32
_LAMBDA0 = 1e-3
_LAMBDA_MAX = 1e12
_TWO_PI = 2.0 * math.pi
#: the working set of an LM pass is compacted when fewer texels than this
#: fraction of it are still iterating (a copy costs about one evaluation)
_COMPACT = 0.6
#: LM iterations of the first pass when a second follows (it need only find the basin)
_FIRST_PASS_ITERATIONS = 10
#: texels from which the starts are screened on a probe subset first (see _screen)
_PROBE_MIN = 64
#: loose relative tolerance of the first pass when a refinement pass follows
_SCREEN_PASS_XTOL = 1e-4
#: below this fraction of Σ w y² the cost is summed from the residual
#: (cancellation in the normal-equation form loses ~1e−16 of Σ w y²)
_EXACT_COST = 1e-6
#: a texel takes the all-direction steps when one would lower its cost by more
#: than this many noise variances (see solve_albedos)
_STEP_CHI2 = 1.0
#: an accepted step whose cost decrease is below this fraction of the noise
#: variance (cost / values) ends a texel's iterations
_CHI2_STOP = 1e-3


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
    s_aa, s_as, s_ss, s_ay, s_sy = np.broadcast_arrays(s_aa, s_as, s_ss, s_ay, s_sy)
    det = s_aa * s_ss - s_as * s_as
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok = det > lf._COLLINEAR * s_aa * s_ss
        inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        rd = np.where(ok, (s_ss * s_ay - s_as * s_sy) * inv_det, -1.0)
        rs = np.where(ok, (s_aa * s_sy - s_as * s_ay) * inv_det, -1.0)
        inv_aa = np.where(s_aa > 0, 1.0 / np.where(s_aa > 0, s_aa, 1.0), 0.0)
        inv_ss = np.where(s_ss > 0, 1.0 / np.where(s_ss > 0, s_ss, 1.0), 0.0)
    s_max = np.broadcast_to(s_max, np.shape(rd))
    feasible = ok & (rd >= 0.0) & (rs >= 0.0) & (rs <= s_max)
    if feasible.all():
        return rd, rs
    finite_max = np.where(np.isfinite(s_max), s_max, 0.0)
    zero = np.zeros_like(rd)
    with np.errstate(invalid="ignore", over="ignore"):  # an infinite lobe column (n·log b overflowed): NaN, never taken
        cands = [
            (np.maximum(s_ay, 0.0) * inv_aa, zero),
            (zero, np.minimum(np.maximum(s_sy, 0.0) * inv_ss, s_max)),
            (np.maximum(s_ay - finite_max * s_as, 0.0) * inv_aa, finite_max),
        ]
    best_d, best_s = np.zeros_like(rd), np.zeros_like(rd)
    best_q = np.zeros_like(rd)
    for d, s in cands:
        with np.errstate(invalid="ignore", over="ignore"):
            q = d * (d * s_aa + 2.0 * s * s_as - 2.0 * s_ay) + s * (s * s_ss - 2.0 * s_sy)
        better = q < best_q  # False where q is NaN: such a candidate is never taken
        best_d, best_s, best_q = np.where(better, d, best_d), np.where(better, s, best_s), np.where(better, q, best_q)
    return np.where(feasible, rd, best_d), np.where(feasible, rs, best_s)


class _Batch:
    """The scaled problem of a set of texels on a set of directions.

    Held in √w-weighted form, channel axis before the direction axis:
    yt = √w·y (T, C, D), at = √w·a (T, Cw, D) with Cw = 1 when the weights
    are shared by the channels, pt = p transposed (T, 3, D).  The cost is
    then Σ (yt − at·(ρ_d + α·S))², unweighted.
    """

    def __init__(self, y, w, a, p, albedo_max, n_lobes, layout):
        """From y (T, D, C), w (T, D, 1 or C), a (T, D), p (T, D, 3)."""
        sw = np.sqrt(w)
        at = np.swapaxes(sw * a[..., None], 1, 2)
        yt = np.swapaxes(sw * y, 1, 2)
        pt = np.swapaxes(p, 1, 2)
        self._init(np.ascontiguousarray(yt), np.ascontiguousarray(at), np.ascontiguousarray(pt),
                   albedo_max, n_lobes, layout)

    @classmethod
    def from_transposed(cls, yt, at, pt, albedo_max, n_lobes, layout, sums=None) -> "_Batch":
        """``sums``: (stat, s_aa, s_ay, s_yy, n_obs) when already formed."""
        b = object.__new__(cls)
        b._init(yt, at, pt, albedo_max, n_lobes, layout, sums)
        return b

    def _init(self, yt, at, pt, albedo_max, n_lobes, layout, sums=None):
        self.yt, self.at, self.pt = yt, at, pt
        self.albedo_max = albedo_max  # (T,)
        self.n_lobes, self.layout = n_lobes, layout
        if sums is not None:
            self.stat, self.s_aa, self.s_ay, self.s_yy, self.n_obs = sums
        else:
            at2 = at * at
            # one product with S gives Σ at² S and Σ at yt S for every channel
            self.stat = np.concatenate([at2, at * yt], axis=1)  # (T, Cw + C, D)
            self.s_aa = at2.sum(axis=2)  # (T, Cw)
            self.s_ay = np.einsum("tcd,tcd->tc", np.broadcast_to(at, yt.shape), yt)
            self.s_yy = np.einsum("tcd,tcd->tc", yt, yt)
            # values per texel (the cost's noise scale is cost / n_obs)
            self.n_obs = _n_obs(at, yt.shape[1])
        self.unit = np.ones(len(yt))  # the cost of values at rms 1 (round-off test)
        self.offset = np.zeros(len(yt))  # the cost's part no parameter changes (grouped batches)

    @property
    def n_texels(self) -> int:
        return self.yt.shape[0]

    def subset(self, idx) -> "_Batch":
        b = object.__new__(_Batch)
        for name in ("yt", "at", "pt", "albedo_max", "stat", "s_aa", "s_ay", "s_yy", "n_obs", "unit", "offset"):
            setattr(b, name, getattr(self, name)[idx])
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
        """Lobe values v (T, K, D), log b, max(b, BASE_MIN), C, n."""
        c, n = self.lobes(x)
        v, logb, bm = lf.lobe_terms(c, n, self.pt)
        return v, logb, bm, c, n

    def column(self, v, n):
        """S (T, D) = g(n₁)·Σ_j v_j with g(n) = (n + 2)/(2π)."""
        s = v[:, 0] if v.shape[1] == 1 else v.sum(axis=1)
        return s * ((n[:, 0] + 2.0) / _TWO_PI)[:, None]

    def albedos(self, s, stats=False):
        """Bounded (ρ_d, α) (T, C) for the lobe column S (T, D); with
        ``stats`` also (Σ at²S, Σ at²S², Σ at·yt·S)."""
        cw = self.at.shape[1]
        m = (self.stat @ s[..., None])[..., 0]  # (T, Cw + C)
        s_ss = ((self.stat[:, :cw] @ (s * s)[..., None]))[..., 0]
        rd, al = nnls2_batched(self.s_aa, m[:, :cw], s_ss, self.s_ay, m[:, cw:], self.albedo_max[:, None])
        return (rd, al, (m[:, :cw], s_ss, m[:, cw:])) if stats else (rd, al)

    def residual(self, s, rho_d, al):
        """yt − at·(ρ_d + α·S) (T, C, D)."""
        ats = self.at * s[:, None, :]
        r = self.at * rho_d[..., None]
        r += ats * al[..., None]
        np.subtract(self.yt, r, out=r)
        return r

    def cost(self, x, keep=False):
        """Projected cost Σ w r² (T,) and (ρ_d, α, S).

        From the normal equations, Σ_c [Σyt² − 2ρ_d Σat·yt − 2α Σat·yt·S +
        ρ_d² Σat² + 2ρ_d α Σat²S + α² Σat²S²], which needs no pass over the
        residual; where that is below ``_EXACT_COST`` of Σyt² (a near-exact
        fit, whose digits it would lose to cancellation) from the residual.
        ``keep`` also returns the lobe terms (v, log b, max(b, BASE_MIN)).
        """
        v, logb, bm, _, n = self.terms(x)
        s = self.column(v, n)
        rho_d, al, (s_as, s_ss, s_sy) = self.albedos(s, stats=True)
        with np.errstate(over="ignore", invalid="ignore"):
            f = self.s_yy - 2.0 * (rho_d * self.s_ay + al * s_sy) + rho_d * rho_d * self.s_aa \
                + 2.0 * rho_d * al * s_as + al * al * s_ss
            f = f.sum(axis=1)
            near = ~(f > _EXACT_COST * self.s_yy.sum(axis=1))
        if near.any():
            i = np.flatnonzero(near)
            r = self.subset(i).residual(s[i], rho_d[i], al[i])
            f[i] = np.einsum("tcd,tcd->t", r, r)
        f += self.offset
        out = np.where(np.isfinite(f), f, np.inf), rho_d, al, s
        return out + ((v, logb, bm),) if keep else out

    def gauge(self, c):
        """dx/dz (T, 4K, P): the lobe variables x of the solver's z, the
        first lobe C₁ = u/m at m = max|u| = 1 (x is kept normalised), so
        dC/du = I − C e_kᵀ sgn u_k."""
        t, k = c.shape[:2]
        nx = 4 * k
        kmax = np.argmax(np.abs(c[:, 0]), axis=-1)
        sgn = np.sign(c[np.arange(t), 0, kmax])
        jac = np.broadcast_to(np.eye(nx), (t, nx, nx)).copy()
        jac[np.arange(t), :3, kmax] -= c[:, 0, :] * sgn[:, None]
        return jac @ self.layout.expand_matrix

    def gradient(self, x, rho_d, al, s, terms):
        """Jᵀr (T, P) in the solver's variables at x whose albedos (ρ_d, α)
        solve the linear part exactly (then Qᵀr = 0 for the free linear
        columns, and Kaufman's projection drops out): −Σ_d ∂S_d/∂x h_d with
        h = Σ_c α_c·at_c·r_c, a pass over the directions without the normal
        matrix."""
        v, logb, bm = terms
        c, n = self.lobes(x)
        t, k, _ = v.shape
        at = self.at
        if at.shape[1] > 1:
            h = np.einsum("tc,tcd->td", al, self.residual(s, rho_d, al) * at)
        else:  # Σ_c α_c r_c = Σ_c α_c yt_c − at·(Σ_c α_c ρ_c + Σ_c α_c² S)
            a0 = at[:, 0]
            h = (al[:, None, :] @ self.yt)[:, 0]
            h -= a0 * (np.sum(al * rho_d, axis=1)[:, None] + np.sum(al * al, axis=1)[:, None] * s)
            h *= a0
        g1 = (n[:, 0] + 2.0) / _TWO_PI
        g = np.empty((t, k, 4))
        for j in range(k):
            nv = v[:, j] * (g1 * n[:, j])[:, None] * h
            g[:, j, :3] = (self.pt @ (nv / bm[:, j])[..., None])[..., 0]
            g[:, j, 3] = np.einsum("td,td->t", nv, logb[:, j])
        g[:, 0, 3] += n[:, 0] / _TWO_PI * np.einsum("td,td->t", v.sum(axis=1), h)
        jz = self.gauge(c)
        return -(np.swapaxes(jz, 1, 2) @ g.reshape(t, 4 * k, 1))[..., 0]

    def step_system(self, x, terms=None):
        """(JᵀJ, Jᵀr) (T, P, P), (T, P) in the solver's variables z;
        ``terms``: the lobe terms at x, when a cost evaluation kept them."""
        if terms is None:
            v, logb, bm, c, n = self.terms(x)
        else:
            (v, logb, bm), (c, n) = terms, self.lobes(x)
        t, k, d = v.shape
        g1 = ((n[:, 0] + 2.0) / _TWO_PI)[:, None]
        s = self.column(v, n)
        rho_d, al = self.albedos(s)
        r = self.residual(s, rho_d, al)  # (T, C, D)
        at = self.at
        cw, n_ch, nx = at.shape[1], r.shape[1], 4 * k
        # per weight channel the rows [G (nx), √w a, √w a S] with
        # dS/dC_jk = g₁ n_j v_j p_k / b_j, dS/dlog n_j = g₁ n_j v_j log b_j (+ n₁L/2π for j = 1)
        m_all = []
        for ci in range(cw):
            a_c = at[:, ci]
            rows = np.empty((t, nx + 2, d))
            for j in range(k):
                nv = v[:, j] * (g1 * n[:, j, None])
                np.multiply((nv / bm[:, j] * a_c)[:, None, :], self.pt, out=rows[:, 4 * j : 4 * j + 3])
                np.multiply(nv * logb[:, j], a_c, out=rows[:, 4 * j + 3])
            rows[:, 3] += (n[:, 0] / _TWO_PI)[:, None] * (v[:, 0] if k == 1 else v.sum(axis=1)) * a_c
            rows[:, nx] = a_c
            np.multiply(a_c, s, out=rows[:, nx + 1])
            rr = r if cw == 1 else r[:, ci : ci + 1]
            m_all.append(np.concatenate([rows @ np.swapaxes(rows, 1, 2), rows @ np.swapaxes(rr, 1, 2)], axis=2))
        m = np.stack(m_all, axis=1)  # (T, Cw, nx + 2, nx + 2 + Cr)
        a_gg = m[:, :, :nx, :nx]
        b_gq = m[:, :, :nx, nx : nx + 2]
        e_qq = m[:, :, nx : nx + 2, nx : nx + 2]
        g_r = np.swapaxes(m[:, :, :nx, nx + 2 :], 2, 3)  # (T, Cw, Cr, nx)
        h_r = np.swapaxes(m[:, :, nx : nx + 2, nx + 2 :], 2, 3)  # (T, Cw, Cr, 2)
        if cw == 1:  # shared weights: one block for every channel
            a_gg, b_gq, e_qq = (np.broadcast_to(q, (t, n_ch) + q.shape[2:]) for q in (a_gg, b_gq, e_qq))
            g_r, h_r = g_r[:, 0], h_r[:, 0]
        else:
            g_r, h_r = g_r[:, :, 0], h_r[:, :, 0]
        # Kaufman: project off the free linear columns of each channel
        free = np.stack([rho_d > 0, (al > 0) & (al < self.albedo_max[:, None])], axis=-1)  # (T, C, 2)
        b_f = b_gq * free[:, :, None, :]
        e_f = e_qq * (free[..., :, None] & free[..., None, :]) + np.eye(2) * (~free)[..., None]
        rhs = np.concatenate([np.swapaxes(b_f, 2, 3), (h_r * free)[..., None]], axis=3)  # (T, C, 2, nx + 1)
        with np.errstate(all="ignore"):
            sol = np.linalg.solve(e_f, rhs)
        sol = np.where(np.isfinite(sol), sol, 0.0)
        a2 = (al * al)[..., None, None]
        jtj = np.sum(a2 * (a_gg - b_f @ sol[..., :nx]), axis=1)
        jtr = -np.sum(al[..., None] * (g_r - (b_f @ sol[..., nx:])[..., 0]), axis=1)
        jz = self.gauge(c)
        jtj = np.swapaxes(jz, 1, 2) @ jtj @ jz
        jtr = (np.swapaxes(jz, 1, 2) @ jtr[..., None])[..., 0]
        return jtj, jtr


def _n_obs(at, n_ch):
    """Valid values per texel: nonzero at (T, Cw, D) times the channels per weight."""
    return np.count_nonzero(at, axis=(1, 2)) * (n_ch // at.shape[1])


def _normalise(x):
    """First lobe to max|C| = 1 (the cost depends on it only through C/max|C|)."""
    x = x.copy()
    m = np.max(np.abs(x[:, 0, :3]), axis=-1)
    x[:, 0, :3] /= np.maximum(m, 1e-12)[:, None]
    return x


def _reduce(layout: lf._Layout, x):
    """Solver variables z (T, P) of lobe variables x (T, K, 4)."""
    if not layout.isotropic:
        return x.reshape(len(x), -1).copy()
    return np.concatenate([(x[..., 0:1] + x[..., 1:2]) / 2, x[..., 2:4]], axis=-1).reshape(len(x), -1)


def _expand(layout: lf._Layout, z, k):
    return (z @ layout.expand_matrix.T).reshape(len(z), k, 4)


def _lm(batch: _Batch, x, iterations, xtol):
    """Run LM from x (T, K, 4) for at most ``iterations`` steps per texel;
    returns (x, cost, evals, converged)."""
    layout = batch.layout
    lo, hi = layout.bounds()
    k = batch.n_lobes
    t = x.shape[0]
    if t == 0:
        return x, np.zeros(0), np.zeros(0, np.int32), np.zeros(0, bool)
    x = _normalise(x)
    z = _reduce(layout, x)
    f = batch.cost(x)[0]
    p = z.shape[1]
    lam = np.full(t, _LAMBDA0)
    evals = np.ones(t, np.int32)
    done = np.zeros(t, bool)
    stale = np.ones(t, bool)  # normal equations to (re)compute at z
    jtj, jtr = np.zeros((t, p, p)), np.zeros((t, p))
    # lobe terms at z from the accepted trial step (saves their recomputation)
    kept, have = None, np.zeros(t, bool)
    work, widx = batch, np.arange(t)  # the working set: a compacted copy of the batch
    for _ in range(iterations):
        live = ~done[widx]
        if not live.any():
            break
        if np.count_nonzero(live) < _COMPACT * widx.size:
            work, widx = work.subset(np.flatnonzero(live)), widx[live]
            live = np.ones(widx.size, bool)
        need = live & stale[widx]
        if need.any():
            loc = np.flatnonzero(need)
            g = widx[loc]
            sub = work if loc.size == widx.size else work.subset(loc)
            pre = tuple(q[g] for q in kept) if kept is not None and have[g].all() else None
            jtj[g], jtr[g] = sub.step_system(_expand(layout, z[g], k), pre)
            stale[g] = False
        idx = widx  # every texel of the working set takes a trial step (done ones are not updated)
        a = jtj[idx]
        diag = np.einsum("tpp->tp", a)
        floor = 1e-12 * np.max(diag, axis=1, keepdims=True) + 1e-300
        damp = lam[idx, None] * np.maximum(diag, floor)
        a = a + damp[..., None] * np.eye(p)
        with np.errstate(all="ignore"):
            try:
                delta = -np.linalg.solve(a, jtr[idx][..., None])[..., 0]
            except np.linalg.LinAlgError:
                delta = -np.stack([np.linalg.lstsq(ai, gi, rcond=None)[0] for ai, gi in zip(a, jtr[idx])])
        delta = np.where(np.isfinite(delta), delta, 0.0)
        z_new = np.clip(z[idx] + delta, lo, hi)
        x_new = _normalise(_expand(layout, z_new, k))
        z_new = _reduce(layout, x_new)
        f_new, _, _, _, terms_new = work.cost(x_new, keep=True)
        upd = ~done[idx]
        evals[idx[upd]] += 1
        better = (f_new < f[idx]) & upd
        step = np.max(np.abs(z_new - z[idx]) / (np.abs(z[idx]) + 1.0), axis=1)
        rel = (f[idx] - f_new) / np.maximum(f[idx], 1e-300)
        # converged: an accepted step that changed little, a cost decrease far
        # below the noise (f/N estimates σ²; a decrease of _CHI2_STOP·σ² is a
        # change of about √_CHI2_STOP standard errors; on noise-free data f
        # falls by a large factor per step and this never stops the run), or
        # a cost at round-off
        small = better & ((step < xtol) | (rel < xtol**2) | ((f[idx] - f_new) * work.n_obs < _CHI2_STOP * f[idx]))
        tiny = f[idx] <= 1e-28 * work.yt.shape[2] * work.unit
        z[idx[better]] = z_new[better]
        f[idx[better]] = f_new[better]
        stale[idx[better]] = True
        if kept is None:
            kept = tuple(np.empty((t,) + q.shape[1:]) for q in terms_new)
        for q, qn in zip(kept, terms_new):
            q[idx[better]] = qn[better]
        have[idx[better]] = True
        lam[idx] = np.where(better, lam[idx] / 3.0, np.where(upd, lam[idx] * 4.0, lam[idx]))
        done[idx] |= upd & (small | tiny | (lam[idx] > _LAMBDA_MAX))
    return _normalise(_expand(layout, z, k)), f, evals, done


def _candidates(options: FitOptions, n_lobes, extra=None):
    """(S, K, 4) start vectors: the options' starts, the grid (single lobe
    only: for more lobes the grid's combinations are too many), ``extra``."""
    base = np.array([s.reshape(n_lobes, 4) for s in lf.screening_starts(options, n_lobes)])
    if extra is not None:
        base = np.concatenate([np.asarray(extra).reshape(-1, n_lobes, 4), base])
    return base


def _screen(batch: _Batch, cands, probe=None):
    """Per texel the candidate of least cost: cands (S, K, 4) or (T, S, K, 4).

    ``probe`` (indices of some texels) with shared candidates: the probe
    texels screen them all, and every texel screens only the candidates
    some probe texel chose (a tile's materials are piecewise smooth, so a
    probe every other row and column meets each of them)."""
    t = batch.n_texels
    if probe is not None and cands.ndim == 3 and 0 < len(probe) < t:
        pb = batch.subset(probe)
        cands = cands[np.unique(_screen(pb, cands)[2])]
    if cands.ndim == 3:
        cands = np.broadcast_to(cands, (t,) + cands.shape)
    best_f = np.full(t, np.inf)
    best = cands[:, 0].copy()
    best_j = np.zeros(t, np.intp)
    layout = batch.layout
    lo, hi = (b.reshape(-1, 4) for b in lf._bounds(batch.n_lobes))
    for s in range(cands.shape[1]):
        xs = cands[:, s]
        if layout.isotropic:
            xs = xs.copy()
            xs[..., 0] = xs[..., 1] = (xs[..., 0] + xs[..., 1]) / 2
        xs = _normalise(np.clip(xs, lo, hi))
        f = batch.cost(xs)[0]
        better = f < best_f
        best[better], best_f[better], best_j[better] = xs[better], f[better], s
    return best, best_f, best_j


def _neighbour_candidates(x, shape):
    """(T, 5, K, 4): each texel's own x and its 4 neighbours' (edge-replicated)."""
    rows, cols = shape
    g = x.reshape(rows, cols, *x.shape[1:])
    pad = np.pad(g, ((1, 1), (1, 1)) + ((0, 0),) * (g.ndim - 2), mode="edge")
    out = [g, pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]]
    return np.stack([o.reshape(rows * cols, *x.shape[1:]) for o in out], axis=1)


def _texel_scale(y, w, valid_count):
    """Weighted rms of y (T, D, C) with weights w (T, D, 1 or C), formed on
    y/max|y| so that squares cannot overflow."""
    peak = np.max(np.abs(y), axis=(1, 2))
    safe = np.where(peak > 0, peak, 1.0)
    yn = y / safe[:, None, None]
    ms = np.einsum("tdc,tdc->t", np.broadcast_to(w, y.shape), yn * yn) / valid_count
    return peak * np.sqrt(ms)


def _weights(samples: TileSamples, idx):
    """Weights of texels ``idx`` scaled to mean 1 over their valid values,
    (T, D, Cw), and the count of valid values (T,)."""
    w = samples.w[idx]
    per = samples.n_channels // w.shape[2]  # values per weight
    wmax = np.max(w, axis=(1, 2))
    w = w / np.where(wmax > 0, wmax, 1.0)[:, None, None]
    nval = np.maximum(np.count_nonzero(w, axis=(1, 2)) * per, 1)
    mean = np.sum(w, axis=(1, 2)) * per / nval
    return w / np.where(mean > 0, mean, 1.0)[:, None, None], nval


def _scaled(samples: TileSamples, options: FitOptions, idx):
    """Scaled arrays of texels ``idx``: y/scale (T, D, C), w/mean(w) over
    valid samples (T, D, Cw), a, p, the scale (T,) and the bound of α in
    scaled units (T,)."""
    y = samples.y[idx]
    w, nval = _weights(samples, idx)
    scale = _texel_scale(y, w, nval)
    return y / scale[:, None, None], w, samples.a[idx], samples.p[idx], scale, _albedo_bound(options, scale)


def _albedo_bound(options: FitOptions, scale):
    """Bound of α (T,) for values divided by ``scale`` (T,), or in their
    own units when ``scale`` is a texel count."""
    n = scale if np.ndim(scale) == 0 else len(scale)
    bound = np.full(n, np.inf if options.max_lobe_albedo is None else float(options.max_lobe_albedo))
    return bound if np.ndim(scale) == 0 else bound / scale


def _rows(arr, idx):
    """arr[idx] along the first axis; a view when idx is a contiguous range."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return arr[idx[0] : idx[-1] + 1]
    return arr[idx]


def _gathered_batch(samples: TileSamples, options: FitOptions, idx, dirs, n_lobes, layout, dir_weight=None):
    """The batch of texels ``idx`` on directions ``dirs`` (T, M) per texel,
    (M,) shared or None (all), the weights times ``dir_weight`` (T, M); in
    the values' units (``TileSamples.weighted``)."""
    yt, at, pt, scale, _ = samples.weighted
    scale = _rows(scale, idx)
    yt, at, pt = _rows(yt, idx), _rows(at, idx), _rows(pt, idx)
    if dirs is not None and dirs.ndim == 1:
        yt, at, pt = yt[:, :, dirs], at[:, :, dirs], pt[:, :, dirs]
    elif dirs is not None:
        yt, at, pt = (np.take_along_axis(q, dirs[:, None, :], axis=2) for q in (yt, at, pt))
    bound = _albedo_bound(options, len(scale))
    if dir_weight is None:
        batch = _Batch.from_transposed(yt, at, pt, bound, n_lobes, layout)
    else:
        sq = np.sqrt(dir_weight)[:, None, :]
        batch = _Batch.from_transposed(yt * sq, at * sq, pt, bound, n_lobes, layout)
        # the weighted subset stands for the values of every direction
        batch.n_obs = np.sum(dir_weight * (at[:, 0] != 0), axis=1) * samples.n_channels
    batch.unit = scale * scale
    return batch


def _highlight_directions(samples: TileSamples, idx, x, n_keep):
    """Per texel the ``n_keep`` directions (T, n_keep) where its lobes at x
    (T, K, 4) are largest, among the valid ones with a > 0.

    For one lobe b^n grows with the base b, so the base ranks the
    directions; several lobes are ranked by the largest n_j·log b_j.
    """
    out = np.empty((len(idx), n_keep), np.intp)
    c, n = _Batch.lobes(x)
    pt, valid = samples.weighted[2], samples.valid
    for b0 in range(0, len(idx), _BLOCK):
        sl = slice(b0, b0 + _BLOCK)
        i = idx[sl]
        base = c[sl] @ _rows(pt, i)  # (tb, K, D)
        if base.shape[1] == 1:
            key = base[:, 0]
        else:
            key = np.max(n[sl, :, None] * np.log(np.maximum(base, BASE_MIN)), axis=1)
        key = np.where(_rows(valid, i) & (_rows(samples.a, i) > 0), key, -np.inf)
        out[sl] = np.argpartition(-key, n_keep - 1, axis=1)[:, :n_keep]
    return out


def _strata_weights(valid, bins, chosen_dirs, n_bins):
    """Per texel (T, n_bins) weights of the chosen directions of each bin:
    the bin's valid directions over its valid chosen ones, so that the
    weighted sum over the chosen directions estimates the sum over the bin
    (stratified sampling)."""
    onehot = (bins[:, None] == np.arange(n_bins)).astype(np.float64)  # (D, nb)
    pop = valid.astype(np.float64) @ onehot
    chosen = valid[:, chosen_dirs].astype(np.float64) @ onehot[chosen_dirs]
    return np.where(chosen > 0, pop / np.where(chosen > 0, chosen, 1.0), 0.0)


class _GroupSums:
    """Per texel and direction group (``labels`` (D,), G groups) the sums
    over the group's directions of at² (Cw rows), at·yt (C rows) and
    w·p (3 rows) with w = Σ_Cw at², formed in one pass over the tile's
    values (a block of texels at a time; contiguous segments when the
    columns are sorted by group, as the cube reader leaves them); the
    totals of a group less some of its directions give the pseudo-samples
    of :meth:`batch`."""

    def __init__(self, samples: TileSamples, idx, labels):
        yt, at, pt, scale, _ = samples.weighted
        yt, at, pt = _rows(yt, idx), _rows(at, idx), _rows(pt, idx)
        self.idx, self.labels, self.scale = idx, labels, _rows(scale, idx)
        self.n_groups = g = int(labels.max()) + 1
        t, self.n_ch, d = yt.shape
        self.cw = cw = at.shape[1]
        self.s_yy_c = np.einsum("tcd,tcd->tc", yt, yt)  # Σ yt² over every direction, per channel
        self.s_yy = self.s_yy_c.sum(axis=1)
        self.n_obs = _n_obs(at, self.n_ch)
        order = None if np.all(np.diff(labels) >= 0) else np.argsort(labels, kind="stable")
        starts = np.searchsorted(labels if order is None else labels[order], np.arange(g))
        nq = cw + self.n_ch
        # at² and at·yt of every direction are kept: the final all-direction solve's products
        self.stat = np.empty((t, nq, d))
        self.sums = np.empty((t, nq + 3, g))
        q = np.empty((min(t, _BLOCK), nq + 3, d))
        for b0 in range(0, t, _BLOCK):
            sl = slice(b0, b0 + _BLOCK)
            qb = self.products(yt[sl], at[sl], pt[sl], out=q[: len(yt[sl])])
            self.stat[sl] = qb[:, :nq]
            self.sums[sl] = np.add.reduceat(qb if order is None else np.take(qb, order, axis=2), starts, axis=2)

    def full_sums(self, pos):
        """(stat, s_aa, s_ay, s_yy, n_obs) of texels ``self.idx[pos]`` on
        every direction, as ``_Batch`` forms them, from the kept products."""
        cw, n_ch = self.cw, self.n_ch
        tot = self.sums[pos, : cw + n_ch].sum(axis=2)
        return self.stat[pos], tot[:, :cw], tot[:, cw:], self.s_yy_c[pos], self.n_obs[pos]

    def products(self, yt, at, pt, out=None):
        """(T, Q, M) rows at², at·yt, w·p."""
        cw, n_ch = self.cw, self.n_ch
        q = np.empty((yt.shape[0], cw + n_ch + 3, yt.shape[2])) if out is None else out
        np.multiply(at, at, out=q[:, :cw])
        np.multiply(at if cw == n_ch else np.broadcast_to(at, yt.shape), yt, out=q[:, cw : cw + n_ch])
        w = q[:, 0] if cw == 1 else q[:, :cw].sum(axis=1)
        np.multiply(w[:, None], pt, out=q[:, cw + n_ch :])
        return q

    def batch(self, samples: TileSamples, options: FitOptions, n_lobes, layout, high=None) -> "_Batch":
        """The pseudo-samples of every group, less the directions ``high``
        (T, M) of each texel, which join the batch one by one."""
        t, g, cw, n_ch = len(self.idx), self.n_groups, self.cw, self.n_ch
        sums = self.sums
        parts = []
        if high is not None and high.shape[1]:
            yt, at, pt, _, _ = samples.weighted
            yt, at, pt = _rows(yt, self.idx), _rows(at, self.idx), _rows(pt, self.idx)
            parts = [np.take_along_axis(q, high[:, None, :], axis=2) for q in (yt, at, pt)]
            hq = self.products(*parts)  # (T, Q, M)
            flat = (np.arange(t)[:, None] * g + self.labels[high]).ravel()
            sums = sums.copy()
            for j in range(sums.shape[1]):
                sums[:, j] -= np.bincount(flat, weights=hq[:, j].ravel(), minlength=t * g).reshape(t, g)
        a2 = sums[:, :cw]
        wg = a2[:, 0] if cw == 1 else a2.sum(axis=1)
        wtot = np.sum(self.sums[:, :cw], axis=(1, 2))
        # a group whose directions were all taken one by one keeps round-off only
        empty = ~(wg > 1e-9 * wtot[:, None] / g)
        a_g = np.where(empty[:, None], 0.0, np.sqrt(np.maximum(a2, 0.0)))
        live = a_g > 0
        y_g = np.where(live if cw == n_ch else np.broadcast_to(live, (t, n_ch, g)),
                       sums[:, cw : cw + n_ch] / np.where(live, a_g, 1.0), 0.0)
        p_g = np.where(empty[:, None], 0.0, sums[:, cw + n_ch :] / np.where(empty, 1.0, wg)[:, None])
        if parts:
            y_g, a_g, p_g = (np.concatenate([h, q], axis=2) for h, q in zip(parts, (y_g, a_g, p_g)))
        batch = _Batch.from_transposed(np.ascontiguousarray(y_g), np.ascontiguousarray(a_g), np.ascontiguousarray(p_g),
                                       _albedo_bound(options, t), n_lobes, layout)
        # Σ yt² of the values a pseudo-sample stands for exceeds its own yt²:
        # the difference is the same for every parameter, kept as an offset
        batch.offset = np.maximum(self.s_yy - batch.s_yy.sum(axis=1), 0.0)
        batch.n_obs = self.n_obs
        batch.unit = self.scale * self.scale
        return batch


def _refine_on_highlights(samples, options, idx, x, grouped: _GroupSums, layout):
    """Second LM pass of texels ``idx`` from x on their highlight directions
    one by one plus the pseudo-samples of the other directions; returns
    (x, cost, evals, converged, the batch)."""
    k = x.shape[1]
    n_high = min(options.fast_highlight_directions, samples.n_directions)
    high = _highlight_directions(samples, idx, x, n_high)
    batch = grouped.batch(samples, options, k, layout, high)
    return _lm(batch, x, options.fast_iterations, options.xtol_rel) + (batch,)


def _texel_batch(samples: TileSamples, options: FitOptions, i, n_lobes, layout, grouped=None):
    """The batch of texels ``i`` on every direction, in the values' units;
    returns (batch, scale (T,), uniform) (see ``TileSamples.weighted``).
    ``grouped``: a :class:`_GroupSums` whose kept products serve, when it
    holds these texels."""
    yt, at, pt, scale, uniform = samples.weighted
    scale = _rows(scale, i)
    sums = None
    if grouped is not None and len(i):
        pos = np.minimum(np.searchsorted(grouped.idx, i), len(grouped.idx) - 1)
        if np.array_equal(grouped.idx[pos], i):
            sums = grouped.full_sums(pos)
    batch = _Batch.from_transposed(_rows(yt, i), _rows(at, i), _rows(pt, i), _albedo_bound(options, len(i)),
                                   n_lobes, layout, sums)
    batch.unit = scale * scale
    return batch, scale, uniform


def solve_albedos(samples: TileSamples, x, options: FitOptions, *, isotropic=False, iterations=0, texels=None,
                  only=None, normal=None, grouped=None):
    """ρ_d, ρ_s (T, C), rmse (T,), cost (T,) for lobe variables x (T, K, 4),
    after at most ``iterations`` LM steps on every direction (then x is
    updated in place, and the LM evaluations and convergence are returned
    too: (ρ_d, ρ_s, rmse, cost, evals, converged)).

    The exact bounded least squares of :mod:`lafortune_fit`, on every valid
    sample; texels without a positive valid value get ρ = 0.  ``texels``
    (bool (T,)) restricts the LM steps to some texels, ``only`` (bool (T,))
    the whole computation (the others are left 0).  Texels are taken in
    blocks of ``_BLOCK``, each block's arrays formed once, so that the
    iterations of a block run on cache-sized arrays.

    ``normal`` (T, P, P): each texel's JᵀJ at x of an approximation of
    its problem (the grouped passes').  Then only the texels whose
    Gauss–Newton step on every direction, δ = −(JᵀJ)⁻¹Jᵀr with the exact
    gradient, would lower the cost by more than ``_STEP_CHI2`` times the
    noise variance (cost / values) take the LM steps: for the others x is
    already within a fraction of a standard error of the exact minimum.
    """
    t, _, n_ch = samples.y.shape
    k = x.shape[1]
    rho_d, rho_s = np.zeros((t, n_ch)), np.zeros((t, n_ch))
    rmse, cost = np.zeros(t), np.zeros(t)
    evals, conv = np.zeros(t, np.int32), np.ones(t, bool)
    live = _live(samples)
    if only is not None:
        live = live & only
    idx = np.flatnonzero(live)
    layout = lf._Layout(k, isotropic)
    if k:
        x[:] = _normalise(x)
    steer = np.ones(t, bool) if texels is None else np.asarray(texels, bool)
    for b0 in range(0, idx.size, _BLOCK):
        i = idx[b0 : b0 + _BLOCK]
        batch, scale, uniform = _texel_batch(samples, options, i, k, layout, grouped)
        if k == 0:
            s = np.zeros((len(i), batch.yt.shape[2]))
            rd, al = nnls2_batched(batch.s_aa, 0.0, 0.0, batch.s_ay, 0.0, 0.0)
            f0 = None
        else:
            f0, rd, al, s, terms = batch.cost(x[i], keep=True)
            m = steer[i] if iterations else np.zeros(len(i), bool)
            if normal is not None and m.any():
                m &= _predicted_decrease(batch, x[i], rd, al, s, terms, normal[i]) > _STEP_CHI2 * f0 / np.maximum(
                    batch.n_obs, 1)
            m = np.flatnonzero(m)
            if m.size:
                sub = batch if m.size == i.size else batch.subset(m)
                xm, _, ev, cv = _lm(sub, x[i[m]], iterations, options.xtol_rel)
                x[i[m]], evals[i[m]], conv[i[m]] = xm, ev, cv
                f0[m], rd[m], al[m], s[m] = sub.cost(xm)
        n1 = np.exp(x[i, 0, 3]) if k else np.zeros(len(i))
        if f0 is not None and uniform and np.all(np.isfinite(f0)):
            ss = f0  # Σ r² from the normal equations (exact where cancellation would cost digits)
        else:
            r = batch.residual(s, rd, al)  # weighted by √w, in the values' units
            ss = np.einsum("tcd,tcd->t", r, r)
        cost[i] = ss / (scale * scale)  # values at weighted rms 1, as PreparedFit.cost
        rho_d[i] = rd
        rho_s[i] = al * ((n1 + 2.0) / _TWO_PI)[:, None]
        # rmse: unweighted, over the valid samples (r is 0 at invalid ones)
        nval = np.count_nonzero(samples.valid[i], axis=1) * n_ch
        if not uniform:
            r = batch.residual(s, rd, al)
            wt = np.swapaxes(np.broadcast_to(_weights(samples, i)[0], samples.y[i].shape), 1, 2)
            r = np.where(wt > 0, r / np.sqrt(np.where(wt > 0, wt, 1.0)), 0.0)
            ss = np.einsum("tcd,tcd->t", r, r)
        rmse[i] = np.sqrt(ss / nval)
    # black texels: the model is 0; rmse of the values, cost as in PreparedFit
    black = _has_data(samples) & ~_live(samples)
    if only is not None:
        black &= only
    for i in np.flatnonzero(black):
        yv = samples.texel(i)[0]
        rmse[i] = lf._rms(yv)
        cost[i] = float(yv.size) if np.any(yv < 0) else 0.0
    if iterations:
        return rho_d, rho_s, rmse, cost, evals, conv
    return rho_d, rho_s, rmse, cost


def _predicted_decrease(batch: _Batch, x, rho_d, al, s, terms, jtj):
    """gᵀ(JᵀJ)⁻¹g (T,): the cost decrease a Gauss–Newton step with the
    exact gradient g = Jᵀr and the normal matrix ``jtj`` predicts."""
    g = batch.gradient(x, rho_d, al, s, terms)
    p = g.shape[1]
    ridge = 1e-12 * np.einsum("tpp->t", jtj)[:, None, None] * np.eye(p) + 1e-300 * np.eye(p)
    with np.errstate(all="ignore"):
        try:
            d = np.linalg.solve(jtj + ridge, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            d = np.stack([np.linalg.lstsq(a, b, rcond=None)[0] for a, b in zip(jtj, g)])
        dec = np.einsum("tp,tp->t", g, d)
    return np.where(np.isfinite(dec), dec, np.inf)


#: Levenberg–Marquardt iterations (at most) that polish an nlopt result
POLISH_ITERATIONS = 10


def polish(samples: TileSamples, x, options: FitOptions, mask, isotropic=False):
    """Up to ``POLISH_ITERATIONS`` LM steps on every direction from x
    (T, K, 4) for the texels of ``mask`` (x is updated in place); returns
    (ρ_d, ρ_s, rmse, cost, evals) as :func:`solve_albedos`.

    nlopt's SLSQP starts its quasi-Newton model from an identity Hessian,
    so where the gradient is small its first step is too and it can stop
    next to its start; these steps use the Gauss–Newton curvature and take
    only decreases."""
    return solve_albedos(samples, x, options, isotropic=isotropic, iterations=POLISH_ITERATIONS, texels=mask,
                         only=mask)[:5]


def _has_data(samples: TileSamples):
    return samples.has_data


def _live(samples: TileSamples):
    """Texels with a positive valid value (fitted; others are black or empty)."""
    return samples.live


def eligible(samples: TileSamples, n_lobes: int, isotropic: bool):
    """Texels with enough valid samples for a lobe fit (as ``fit_texel``)."""
    nval = np.count_nonzero(samples.valid, axis=1)
    return _live(samples) & (nval >= 2 + lf._lobe_dof(n_lobes, isotropic))


def n_direction_groups(options: FitOptions, n_directions: int) -> int | None:
    """The direction groups the batched passes of ``options`` use on a tile
    of ``n_directions``, or None when they take every direction."""
    if options.mode not in ("fast", "balanced") or (options.mode == "fast" and options.clusters > 0):
        return None
    return options.fast_directions if n_directions > options.fast_directions + options.fast_highlight_directions \
        else None


def fit_setup(samples: TileSamples, options: FitOptions, n_lobes, isotropic, texels):
    """What a tile solver starts from: (K, isotropic, the placeholder lobe
    variables (K, 4), x (T, K, 4) set to them, the mask (T,) of texels to
    fit: eligible and in ``texels``)."""
    k = options.n_lobes if n_lobes is None else n_lobes
    iso = (not options.aniso) if isotropic is None else bool(isotropic)
    t = samples.n_texels
    c_none, n_none = lf._placeholder_lobes(options, k)
    x_none = np.column_stack([c_none, np.log(n_none)]) if k else np.zeros((0, 4))
    x = np.broadcast_to(x_none, (t, k, 4)).copy()
    mask = eligible(samples, k, iso) if k else np.zeros(t, bool)
    if texels is not None:
        mask &= np.asarray(texels, bool)
    return k, iso, x_none, x, mask


def fit_lobes_batched(samples: TileSamples, options: FitOptions, *, n_lobes=None, isotropic=None,
                      texels=None, init=None, directions="auto", neighbours=True, solve=None) -> BatchedFit:
    """Fit ``n_lobes`` lobes to every texel of a tile with batched LM.

    texels: bool mask (T,) of the texels to fit (default all; the others
    keep the placeholder lobes); init: (T, S, K, 4) or (S, K, 4) extra
    start candidates (e.g. a simpler model's solution with a lobe added),
    screened with the options' starts; directions: "auto" — the options'
    stratified subset and highlight pass (see the module doc) when the
    tile has more directions than they hold, else all; None — all
    directions (ρ, rmse and cost are always computed on all); neighbours:
    run the neighbour pass (needs ``samples.shape`` to be the tile's);
    solve: bool mask (T,) of the texels whose ρ, rmse and cost are computed
    (default all; the others are left 0, for a caller that fits them).
    Texels that are black, have no data or too few samples for the lobes
    get the diffuse-only fit and the status :func:`lafortune_fit.fit_texel`
    gives them.
    """
    k, iso, x_none, x, fit_mask = fit_setup(samples, options, n_lobes, isotropic, texels)
    t = samples.n_texels
    status = np.full(t, FitStatus.CONVERGED, np.int8)
    evals = np.zeros(t, np.int32)
    idx = np.flatnonzero(fit_mask)
    grouped = None
    if idx.size:
        layout = lf._Layout(k, iso)
        if directions == "auto" and samples.n_directions > options.fast_directions + options.fast_highlight_directions:
            grouped = _GroupSums(samples, idx, direction_groups(samples, options.fast_directions))
        if grouped is not None:
            # exact samples stratified by mirror angle: the near-mirror bins
            # are taken whole, so a narrow lobe's peak is seen as it is (over
            # a group it would be smeared, and mislead the first pass)
            chosen, bins = stratified_directions(samples, options.fast_directions, options.seed)
            wbin = _strata_weights(samples.valid[idx], bins, chosen, int(bins.max()) + 1)
            batch = _gathered_batch(samples, options, idx, chosen, k, layout, wbin[:, bins[chosen]])
            xtol1 = max(options.xtol_rel, _SCREEN_PASS_XTOL)
        else:
            dirs = directions if isinstance(directions, np.ndarray) else None
            batch = _gathered_batch(samples, options, idx, dirs, k, layout)
            xtol1 = options.xtol_rel
        cands = _candidates(options, k)
        if init is not None:
            init = np.asarray(init, dtype=np.float64)
            init = init[idx] if init.ndim == 4 else np.broadcast_to(init, (idx.size,) + init.shape)
            cands = np.concatenate([init, np.broadcast_to(cands, (idx.size,) + cands.shape)], axis=1)
        probe = None
        if samples.shape[0] * samples.shape[1] == t and idx.size >= _PROBE_MIN:
            rows, cols = np.divmod(idx, samples.shape[1])
            probe = np.flatnonzero((rows % 2 == 0) & (cols % 2 == 0))
        xt = _screen(batch, cands, probe)[0]
        it1 = options.fast_iterations if grouped is None else min(options.fast_iterations, _FIRST_PASS_ITERATIONS)
        xt, f, ev, conv = _lm(batch, xt, it1, xtol1)
        evals[idx] += ev + cands.shape[-3]
        if neighbours and samples.shape[0] * samples.shape[1] == t and t > 1:
            full = np.broadcast_to(x_none, (t, k, 4)).copy()
            full[idx] = xt
            nb = _neighbour_candidates(full, samples.shape)[idx]
            # a neighbour outside the fitted set offers the placeholder; harmless
            x2 = _screen(batch, nb)[0]
            moved = np.any(x2 != xt, axis=(1, 2))
            if np.any(moved):
                m = np.flatnonzero(moved)
                xm, fm, evm, convm = _lm(batch.subset(m), x2[m], it1, xtol1)
                keep = fm < f[m]
                xt[m[keep]], conv[m[keep]] = xm[keep], convm[keep]
                evals[idx[m]] += evm + 5
        final = batch
        if grouped is not None:
            xt, f, ev2, conv, final = _refine_on_highlights(samples, options, idx, xt, grouped, layout)
            evals[idx] += ev2
        x[idx] = xt
        status[idx] = np.where(conv, FitStatus.CONVERGED, FitStatus.MAX_EVALS)
    has = _has_data(samples)
    live = _live(samples)
    status[~fit_mask & live] = FitStatus.DIFFUSE_ONLY
    status[has & ~live] = FitStatus.BLACK
    status[~has] = FitStatus.NO_DATA
    refine = options.fast_refine_iterations if (k and idx.size and grouped is not None) else 0
    normal = None
    if refine:
        # the normal matrices of the grouped problem at x tell which texels the steps would move
        jtj = final.step_system(x[idx])[0]
        normal = np.zeros((t,) + jtj.shape[1:])
        normal[idx] = jtj
    out = solve_albedos(samples, x, options, isotropic=iso, iterations=refine, texels=fit_mask, only=solve,
                        normal=normal, grouped=grouped)
    rho_d, rho_s, rmse, cost = out[:4]
    if refine:
        evals += out[4]
        # a texel whose subset passes converged but whose refinement on all
        # directions used its steps is reported as such
        status[fit_mask & ~out[5] & (status == FitStatus.CONVERGED)] = FitStatus.MAX_EVALS
    if k:
        rho_s[~fit_mask] = 0.0
        # diffuse-only texels: ρ_d alone (the column is dropped, not zeroed by NNLS)
        dif = np.flatnonzero(~fit_mask & live & (True if solve is None else solve))
        if dif.size:
            rd0, _, rm0, co0 = solve_albedos(samples.take(texels=dif), np.zeros((dif.size, 0, 4)), options)
            rho_d[dif], rmse[dif], cost[dif] = rd0, rm0, co0
    c, n = _Batch.lobes(x) if k else (np.zeros((t, 0, 3)), np.zeros((t, 0)))
    return BatchedFit(rho_d, rho_s, c, n, x, rmse, cost, evals, status)
