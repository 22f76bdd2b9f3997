"""The Levenberg–Marquardt core of the batched solver: the scaled problem
of a set of texels on a set of directions (:class:`Batch`: cost, gradient,
normal equations) and the projected LM iteration over it (:func:`lm`).
"""

from __future__ import annotations

import math

import numpy as np

from ..problem import Layout, lobe_terms, nnls2_batched

__all__ = ["Batch", "expand_lobes", "lm", "n_obs", "normalise", "predicted_decrease", "reduce_lobes"]

_LAMBDA0 = 1e-3
_LAMBDA_MAX = 1e12
_TWO_PI = 2.0 * math.pi
#: the working set of an LM pass is compacted when fewer texels than this
#: fraction of it are still iterating (a copy costs about one evaluation)
_COMPACT = 0.6
#: below this fraction of Σ w y² the cost is summed from the residual
#: (cancellation in the normal-equation form loses ~1e−16 of Σ w y²)
_EXACT_COST = 1e-6
#: an accepted step whose cost decrease is below this fraction of the noise
#: variance (cost / values) ends a texel's iterations
_CHI2_STOP = 1e-3
#: values (texels × shapes × lobes × directions) per block of Batch.costs
_SHAPES_BLOCK = 1 << 18


class Batch:
    """The scaled problem of a set of texels on a set of directions.

    Held in √w-weighted form, channel axis before the direction axis:
    yt = √w·y (T, C, D), at = √w·a (T, Cw, D) with Cw = 1 when the weights
    are shared by the channels, pt = p transposed (T, 3, D).  The cost is
    then Σ (yt − at·(ρ_d + α·S))², unweighted.
    """

    def __init__(self, yt, at, pt, albedo_max, n_lobes: int, layout: Layout, sums=None):
        """yt (T, C, D), at (T, Cw, D), pt (T, 3, D) as above; albedo_max
        (T,) the bound of α; the lobes' count and :class:`Layout`; ``sums``:
        (stat, s_aa, s_ay, s_yy, n_obs) when already formed.  ``unit`` (the
        cost of values at rms 1, for the round-off test) and ``offset`` (the
        cost's part no parameter changes) start at 1 and 0; a caller whose
        values stand for others (a weighted subset, pseudo-samples) sets
        them and ``n_obs``."""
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
            self.n_obs = n_obs(at, yt.shape[1])
        self._rows = None  # the buffer of step_system's rows (formed when first needed)
        self.unit = np.ones(len(yt))  # the cost of values at rms 1 (round-off test)
        self.offset = np.zeros(len(yt))  # the cost's part no parameter changes (grouped batches)

    @property
    def n_texels(self) -> int:
        """T, the texels of the batch."""
        return self.yt.shape[0]

    def subset(self, idx) -> "Batch":
        """The batch of texels ``idx`` (its arrays indexed, its sums kept)."""
        sums = tuple(None if q is None else q[idx] for q in (self.stat, self.s_aa, self.s_ay, self.s_yy, self.n_obs))
        b = Batch(self.yt[idx], self.at[idx], self.pt[idx], self.albedo_max[idx], self.n_lobes, self.layout, sums)
        b.unit, b.offset = self.unit[idx], self.offset[idx]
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
        v, logb, bm = lobe_terms(c, n, self.pt)
        return v, logb, bm, c, n

    def column(self, v, n):
        """S (T, D) = g(n₁)·Σ_j v_j with g(n) = (n + 2)/(2π)."""
        s = v[:, 0] if v.shape[1] == 1 else v.sum(axis=1)
        return s * ((n[:, 0] + 2.0) / _TWO_PI)[:, None]

    def albedos(self, s, stats=False):
        """Bounded (ρ_d, α) (T, C) for the lobe column S (T, D); with
        ``stats`` also (Σ at²S, Σ at²S², Σ at·yt·S)."""
        cw = self.at.shape[1]
        if self.stat is not None:  # one product with [S, S²]: Σ at²S, Σ at·yt·S and Σ at²S²
            m = self.stat @ np.stack([s, s * s], axis=2)  # (T, Cw + C, 2)
            s_as, s_sy, s_ss = m[:, :cw, 0], m[:, cw:, 0], m[:, :cw, 1]
        else:  # with u = at·S: Σ at u, Σ u², Σ yt u
            u = self.at * s[:, None, :]
            s_as, s_ss = np.einsum("tcd,tcd->tc", self.at, u), np.einsum("tcd,tcd->tc", u, u)
            s_sy = (self.yt @ u[:, 0, :, None])[..., 0] if cw == 1 else np.einsum("tcd,tcd->tc", self.yt, u)
        rd, al = nnls2_batched(self.s_aa, s_as, s_ss, self.s_ay, s_sy, self.albedo_max[:, None])
        return (rd, al, (s_as, s_ss, s_sy)) if stats else (rd, al)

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

    def costs(self, xs):
        """Projected costs (T, S) of S lobe shapes per texel, xs (T, S, K, 4),
        from the normal equations (for ranking: a near-exact fit loses
        digits to cancellation, not its order), a block of shapes at a time
        so that the temporaries stay cache-sized."""
        t, ns = xs.shape[:2]
        cw = self.at.shape[1]
        out = np.empty((t, ns))
        per = max(1, _SHAPES_BLOCK // max(t * self.yt.shape[2] * self.n_lobes, 1))
        pt = self.pt[:, None]
        s_aa, s_ay, s_yy = self.s_aa[..., None], self.s_ay[..., None], self.s_yy[..., None]
        stat = self.stat if self.stat is not None else np.concatenate([self.at * self.at, self.at * self.yt], axis=1)
        for s0 in range(0, ns, per):
            x = xs[:, s0 : s0 + per]
            c = x[..., :3].copy()
            c[..., 0, :] /= np.maximum(np.max(np.abs(c[..., 0, :]), axis=-1), 1e-12)[..., None]
            n = np.exp(x[..., 3])
            v = lobe_terms(c, n, pt)[0]  # (T, S', K, D)
            col = (v[:, :, 0] if v.shape[2] == 1 else v.sum(axis=2)) * ((n[..., 0] + 2.0) / _TWO_PI)[..., None]
            m = stat @ np.swapaxes(col, 1, 2)  # (T, Cw + C, S')
            s_ss = stat[:, :cw] @ np.swapaxes(col * col, 1, 2)
            s_as, s_sy = m[:, :cw], m[:, cw:]
            rd, al = nnls2_batched(s_aa, s_as, s_ss, s_ay, s_sy, self.albedo_max[:, None, None])
            with np.errstate(over="ignore", invalid="ignore"):
                f = s_yy - 2.0 * (rd * s_ay + al * s_sy) + rd * rd * s_aa + 2.0 * rd * al * s_as + al * al * s_ss
                f = f.sum(axis=1) + self.offset[:, None]
            out[:, s0 : s0 + per] = np.where(np.isfinite(f), f, np.inf)
        return out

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
        g[:, 0, 3] += n[:, 0] / _TWO_PI * np.einsum("td,td->t", v[:, 0] if k == 1 else v.sum(axis=1), h)
        jz = self.gauge(c)
        return -(np.swapaxes(jz, 1, 2) @ g.reshape(t, 4 * k, 1))[..., 0]

    def step_system(self, x, terms=None):
        """(JᵀJ, Jᵀr) (T, P, P), (T, P) in the solver's variables z;
        ``terms``: the lobe terms at x, when a cost evaluation kept them,
        optionally followed by its albedos (ρ_d, α)."""
        if terms is None:
            v, logb, bm, c, n = self.terms(x)
        else:
            (v, logb, bm), (c, n) = terms[:3], self.lobes(x)
        s = self.column(v, n)
        rho_d, al = self.albedos(s) if terms is None or len(terms) < 5 else terms[3:5]
        if self.at.shape[1] == 1:
            a_gg, b_gq, e_qq, g_r, h_r = self._products_shared(v, logb, bm, n, s, rho_d, al)
        else:
            a_gg, b_gq, e_qq, g_r, h_r = self._products_per_channel(v, logb, bm, n, s, rho_d, al)
        nx = 4 * v.shape[1]
        # Kaufman: project off the free linear columns of each channel
        free = np.stack([rho_d > 0, (al > 0) & (al < self.albedo_max[:, None])], axis=-1)  # (T, C, 2)
        b_f = b_gq * free[:, :, None, :]
        e_f = e_qq * (free[..., :, None] & free[..., None, :]) + np.eye(2) * (~free)[..., None]
        rhs = np.concatenate([np.swapaxes(b_f, 2, 3), (h_r * free)[..., None]], axis=3)  # (T, C, 2, nx + 1)
        sol = _solve2(e_f, rhs)
        a2 = (al * al)[..., None, None]
        jtj = np.sum(a2 * (a_gg - b_f @ sol[..., :nx]), axis=1)
        jtr = -np.sum(al[..., None] * (g_r - (b_f @ sol[..., nx:])[..., 0]), axis=1)
        jz = self.gauge(c)
        jtj = np.swapaxes(jz, 1, 2) @ jtj @ jz
        jtr = (np.swapaxes(jz, 1, 2) @ jtr[..., None])[..., 0]
        return jtj, jtr

    def _lobe_rows(self, rows, v, logb, bm, n, s, a_c):
        """Fill rows (T, nx + 2, D) with [G (nx), √w a, √w a S] of weight
        channel ``a_c`` (T, D): dS/dC_jk = g₁ n_j v_j p_k / b_j,
        dS/dlog n_j = g₁ n_j v_j log b_j (+ n₁ L/2π for j = 1)."""
        k = v.shape[1]
        nx = 4 * k
        g1 = ((n[:, 0] + 2.0) / _TWO_PI)[:, None]
        for j in range(k):
            nv = v[:, j] * (g1 * n[:, j, None])
            u = np.divide(nv, bm[:, j])
            u *= a_c
            np.multiply(u[:, None, :], self.pt, out=rows[:, 4 * j : 4 * j + 3])
            np.multiply(nv * logb[:, j], a_c, out=rows[:, 4 * j + 3])
        rows[:, 3] += (n[:, 0] / _TWO_PI)[:, None] * (v[:, 0] if k == 1 else v.sum(axis=1)) * a_c
        rows[:, nx] = a_c
        np.multiply(a_c, s, out=rows[:, nx + 1])

    def _products_shared(self, v, logb, bm, n, s, rho_d, al):
        """GᵀG, GᵀQ, QᵀQ (T, C, ·, ·) and Gᵀr, Qᵀr (T, C, ·) with one weight
        row for every channel: one product of the rows [G Q] with [G Q yt]
        (the values kept in the rows' buffer), and Gᵀr_c, Qᵀr_c formed from
        it as [G Q]ᵀyt_c − ρ_c [G Q]ᵀa − α_c [G Q]ᵀ(a S), without the
        residual."""
        t, k, d = v.shape
        nx, n_ch = 4 * k, self.yt.shape[1]
        ext = self._rows_buffer()
        self._lobe_rows(ext[:, : nx + 2], v, logb, bm, n, s, self.at[:, 0])
        m = ext[:, : nx + 2] @ np.swapaxes(ext, 1, 2)  # (T, nx + 2, nx + 2 + C)
        gram = m[:, :, : nx + 2]
        rr = m[:, :, nx + 2 :] - gram[:, :, nx : nx + 1] * rho_d[:, None, :] - gram[:, :, nx + 1 : nx + 2] * al[:, None, :]
        a_gg, b_gq, e_qq = (np.broadcast_to(q[:, None], (t, n_ch) + q.shape[1:])
                            for q in (gram[:, :nx, :nx], gram[:, :nx, nx:], gram[:, nx:, nx:]))
        return a_gg, b_gq, e_qq, np.swapaxes(rr[:, :nx], 1, 2), np.swapaxes(rr[:, nx:], 1, 2)

    def _rows_buffer(self):
        """(T, nx + 2 + C, D): rows for the lobe derivatives and linear
        columns, then the values yt (copied in once per batch)."""
        if self._rows is None:
            nx, (t, n_ch, d) = 4 * self.n_lobes, self.yt.shape
            self._rows = np.empty((t, nx + 2 + n_ch, d))
            self._rows[:, nx + 2 :] = self.yt
        return self._rows

    def _products_per_channel(self, v, logb, bm, n, s, rho_d, al):
        """As :meth:`_products_shared` for weights per channel: per weight
        channel the product of the rows [G Q] with [G Q r_c]."""
        t, k, d = v.shape
        r = self.residual(s, rho_d, al)  # (T, C, D)
        nx = 4 * k
        m_all = []
        for ci in range(self.at.shape[1]):
            rows = np.empty((t, nx + 2, d))
            self._lobe_rows(rows, v, logb, bm, n, s, self.at[:, ci])
            rr = r[:, ci : ci + 1]
            m_all.append(np.concatenate([rows @ np.swapaxes(rows, 1, 2), rows @ np.swapaxes(rr, 1, 2)], axis=2))
        m = np.stack(m_all, axis=1)  # (T, C, nx + 2, nx + 3)
        g_r = np.swapaxes(m[:, :, :nx, nx + 2 :], 2, 3)[:, :, 0]  # (T, C, nx)
        h_r = np.swapaxes(m[:, :, nx : nx + 2, nx + 2 :], 2, 3)[:, :, 0]  # (T, C, 2)
        return m[:, :, :nx, :nx], m[:, :, :nx, nx : nx + 2], m[:, :, nx : nx + 2, nx : nx + 2], g_r, h_r


def _solve2(e, rhs):
    """e⁻¹ rhs for symmetric 2×2 matrices e (…, 2, 2) by the explicit
    inverse; 0 where e is singular or the result is not finite."""
    e00, e01, e11 = e[..., 0, 0], e[..., 0, 1], e[..., 1, 1]
    with np.errstate(all="ignore"):
        inv_det = 1.0 / (e00 * e11 - e01 * e01)
        r0, r1 = rhs[..., 0, :], rhs[..., 1, :]
        sol = np.stack([(e11[..., None] * r0 - e01[..., None] * r1) * inv_det[..., None],
                        (e00[..., None] * r1 - e01[..., None] * r0) * inv_det[..., None]], axis=-2)
    return np.where(np.isfinite(sol), sol, 0.0)


def n_obs(at, n_ch):
    """Valid values per texel: nonzero at (T, Cw, D) times the channels per weight."""
    return np.count_nonzero(at, axis=(1, 2)) * (n_ch // at.shape[1])


def normalise(x):
    """First lobe to max|C| = 1 (the cost depends on it only through C/max|C|)."""
    x = x.copy()
    m = np.max(np.abs(x[:, 0, :3]), axis=-1)
    x[:, 0, :3] /= np.maximum(m, 1e-12)[:, None]
    return x


def reduce_lobes(layout: Layout, x):
    """Solver variables z (T, P) of lobe variables x (T, K, 4)."""
    if not layout.isotropic:
        return x.reshape(len(x), -1).copy()
    return np.concatenate([(x[..., 0:1] + x[..., 1:2]) / 2, x[..., 2:4]], axis=-1).reshape(len(x), -1)


def expand_lobes(layout: Layout, z, k):
    """Lobe variables x (T, K, 4) of solver variables z (T, P)."""
    return (z @ layout.expand_matrix.T).reshape(len(z), k, 4)


def lm(batch: Batch, x, iterations, xtol):
    """Run LM from x (T, K, 4) for at most ``iterations`` steps per texel;
    returns (x, cost, evals, converged).

    Each trial point's cost evaluation keeps its lobe terms and albedos,
    and the normal equations of the accepted points that iterate on are
    formed from them right away (a refused step reuses its own)."""
    layout = batch.layout
    lo, hi = layout.bounds()
    k, t = batch.n_lobes, x.shape[0]
    if t == 0:
        return x, np.zeros(0), np.zeros(0, np.int32), np.zeros(0, bool)
    x = normalise(x)
    z = reduce_lobes(layout, x)
    f, rd, al, _, terms = batch.cost(x, keep=True)
    jtj, jtr = batch.step_system(x, terms + (rd, al))
    lam = np.full(t, _LAMBDA0)
    evals = np.ones(t, np.int32)
    done = np.zeros(t, bool)
    work, widx = batch, np.arange(t)  # the working set: a compacted copy of the batch
    for it in range(iterations):
        live = ~done[widx]
        if not live.any():
            break
        if np.count_nonzero(live) < _COMPACT * widx.size:
            work, widx = work.subset(np.flatnonzero(live)), widx[live]
        idx = widx  # every texel of the working set takes a trial step (done ones are not updated)
        z_new = np.clip(z[idx] + _damped_step(jtj[idx], jtr[idx], lam[idx]), lo, hi)
        x_new = normalise(expand_lobes(layout, z_new, k))
        z_new = reduce_lobes(layout, x_new)
        f_new, rd_new, al_new, _, terms_new = work.cost(x_new, keep=True)
        upd = ~done[idx]
        evals[idx[upd]] += 1
        f_old = f[idx]
        better = (f_new < f_old) & upd
        step = np.max(np.abs(z_new - z[idx]) / (np.abs(z[idx]) + 1.0), axis=1)
        rel = (f_old - f_new) / np.maximum(f_old, 1e-300)
        # converged: an accepted step that changed little, a cost decrease far
        # below the noise (f/N estimates σ²; a decrease of _CHI2_STOP·σ² is a
        # change of about √_CHI2_STOP standard errors; on noise-free data f
        # falls by a large factor per step and this never stops the run), or
        # a cost at round-off
        small = better & ((step < xtol) | (rel < xtol**2) | ((f_old - f_new) * work.n_obs < _CHI2_STOP * f_old))
        tiny = f_old <= 1e-28 * work.yt.shape[2] * work.unit
        z[idx[better]] = z_new[better]
        f[idx[better]] = f_new[better]
        lam[idx] = np.where(better, lam[idx] / 3.0, np.where(upd, lam[idx] * 4.0, lam[idx]))
        done[idx] |= upd & (small | tiny | (lam[idx] > _LAMBDA_MAX))
        go = better & ~done[idx]  # accepted and iterating on: the normal equations at the new point
        if it + 1 < iterations and go.any():
            _refresh_system(work, x_new, terms_new + (rd_new, al_new), go, (jtj, jtr), idx)
    return normalise(expand_lobes(layout, z, k)), f, evals, done


#: the normal equations of accepted points are formed on the whole working
#: set (and the others' dropped) when at least this fraction was accepted,
#: else on a copy of the accepted texels' rows
_SYSTEM_ALL = 0.5


def _damped_step(jtj, jtr, lam):
    """The LM step −(JᵀJ + λ·diag(JᵀJ))⁻¹Jᵀr (T, P), 0 where not finite."""
    p = jtj.shape[1]
    diag = np.einsum("tpp->tp", jtj)
    floor = 1e-12 * np.max(diag, axis=1, keepdims=True) + 1e-300
    a = jtj + (lam[:, None] * np.maximum(diag, floor))[..., None] * np.eye(p)
    with np.errstate(all="ignore"):
        try:
            delta = -np.linalg.solve(a, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            delta = -np.stack([np.linalg.lstsq(ai, gi, rcond=None)[0] for ai, gi in zip(a, jtr)])
    return np.where(np.isfinite(delta), delta, 0.0)


def _refresh_system(work: Batch, x_new, terms, go, system, idx):
    """(JᵀJ, Jᵀr) = ``system`` of texels ``idx[go]`` set to those at their
    points of x_new (rows of ``work``), from that evaluation's ``terms``."""
    jtj, jtr = system
    g = np.flatnonzero(go)
    if g.size >= _SYSTEM_ALL * go.size:
        a, b = work.step_system(x_new, terms)
        jtj[idx[g]], jtr[idx[g]] = a[g], b[g]
    else:
        jtj[idx[g]], jtr[idx[g]] = work.subset(g).step_system(x_new[g], tuple(q[g] for q in terms))


def predicted_decrease(batch: Batch, x, rho_d, al, s, terms, jtj):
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
