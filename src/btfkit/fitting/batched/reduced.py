"""The batches of a tile the batched passes iterate on: every direction
(:func:`texel_batch`), a stratified subset (:func:`gathered_batch` with
:func:`strata_weights`), and each texel's highlight directions plus one
pseudo-sample per direction group (:class:`GroupSums`, :func:`refine_on_highlights`).
"""

from __future__ import annotations

import numpy as np

from ...reflectance import BASE_MIN
from ..options import FitOptions
from ..samples import TileSamples
from .lm import Batch, lm, n_obs

#: texels per block of the all-direction evaluations (cache-sized temporaries)
BLOCK = 32
#: texels per block of the group sums formed from a tile's arrays
_SUMS_BLOCK = 4


def texel_weights(samples: TileSamples, idx):
    """Weights of texels ``idx`` scaled to mean 1 over their valid values,
    (T, D, Cw), and the count of valid values (T,)."""
    w = samples.w[idx]
    per = samples.n_channels // w.shape[2]  # values per weight
    wmax = np.max(w, axis=(1, 2))
    w = w / np.where(wmax > 0, wmax, 1.0)[:, None, None]
    nval = np.maximum(np.count_nonzero(w, axis=(1, 2)) * per, 1)
    mean = np.sum(w, axis=(1, 2)) * per / nval
    return w / np.where(mean > 0, mean, 1.0)[:, None, None], nval


def albedo_bound(options: FitOptions, scale):
    """Bound of α (T,) for values divided by ``scale`` (T,), or in their
    own units when ``scale`` is a texel count."""
    n = scale if np.ndim(scale) == 0 else len(scale)
    bound = np.full(n, np.inf if options.max_lobe_albedo is None else float(options.max_lobe_albedo))
    return bound if np.ndim(scale) == 0 else bound / scale


def take_rows(arr, idx):
    """arr[idx] along the first axis; a view when idx is a contiguous range."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return arr[idx[0] : idx[-1] + 1]
    return arr[idx]


def take_columns(arr, cols):
    """arr (T, R, D) at columns ``cols`` (T, M) per texel: (T, R, M), as
    ``np.take_along_axis``; one gather of flat indices where arr is
    contiguous (several times faster)."""
    if not arr.flags.c_contiguous:
        return np.take_along_axis(arr, cols[:, None, :], axis=2)
    t, r, d = arr.shape
    base = (np.arange(t)[:, None, None] * r + np.arange(r)[None, :, None]) * d
    return np.take(arr.reshape(-1), base + cols[:, None, :])


def gathered_batch(samples: TileSamples, options: FitOptions, idx, dirs, n_lobes, layout, dir_weight=None):
    """The batch of texels ``idx`` on directions ``dirs`` (T, M) per texel,
    (M,) shared or None (all), the weights times ``dir_weight`` (T, M); in
    the values' units (``TileSamples.weighted``)."""
    yt, at, pt, scale, _ = samples.weighted
    scale = take_rows(scale, idx)
    yt, at, pt = take_rows(yt, idx), take_rows(at, idx), take_rows(pt, idx)
    if dirs is not None and dirs.ndim == 1:
        yt, at, pt = yt[:, :, dirs], at[:, :, dirs], pt[:, :, dirs]
    elif dirs is not None:
        yt, at, pt = (take_columns(q, dirs) for q in (yt, at, pt))
    bound = albedo_bound(options, len(scale))
    if dir_weight is None:
        batch = Batch(yt, at, pt, bound, n_lobes, layout)
    else:
        sq = np.sqrt(dir_weight)[:, None, :]
        batch = Batch(yt * sq, at * sq, pt, bound, n_lobes, layout)
        # the weighted subset stands for the values of every direction
        batch.n_obs = np.sum(dir_weight * (at[:, 0] != 0), axis=1) * samples.n_channels
    batch.unit = scale * scale
    return batch


def highlight_directions(samples: TileSamples, idx, x, n_keep):
    """Per texel the ``n_keep`` directions (T, n_keep) where its lobes at x
    (T, K, 4) are largest, among the valid ones with a > 0.

    For one lobe b^n grows with the base b, so the base ranks the
    directions; several lobes are ranked by the largest n_j·log b_j.
    """
    out = np.empty((len(idx), n_keep), np.intp)
    c, n = Batch.lobes(x)
    pt, valid = samples.weighted[2], samples.valid
    for b0 in range(0, len(idx), BLOCK):
        sl = slice(b0, b0 + BLOCK)
        i = idx[sl]
        base = c[sl] @ take_rows(pt, i)  # (tb, K, D)
        if base.shape[1] == 1:
            key = base[:, 0]
        else:
            key = np.max(n[sl, :, None] * np.log(np.maximum(base, BASE_MIN)), axis=1)
        ok = take_rows(valid, i) & (take_rows(samples.a, i) > 0)
        if not ok.all():
            key = np.where(ok, key, -np.inf)
        out[sl] = np.argpartition(-key, n_keep - 1, axis=1)[:, :n_keep]
    return out


def strata_weights(valid, bins, chosen_dirs, n_bins):
    """Per texel (T, n_bins) weights of the chosen directions of each bin:
    the bin's valid directions over its valid chosen ones, so that the
    weighted sum over the chosen directions estimates the sum over the bin
    (stratified sampling)."""
    if valid.all():  # the same counts for every texel
        pop = np.bincount(bins, minlength=n_bins).astype(np.float64)
        chosen = np.bincount(bins[chosen_dirs], minlength=n_bins).astype(np.float64)
        w = np.where(chosen > 0, pop / np.where(chosen > 0, chosen, 1.0), 0.0)
        return np.broadcast_to(w, (len(valid), n_bins)).copy()
    onehot = (bins[:, None] == np.arange(n_bins)).astype(np.float64)  # (D, nb)
    pop = valid.astype(np.float64) @ onehot
    chosen = valid[:, chosen_dirs].astype(np.float64) @ onehot[chosen_dirs]
    return np.where(chosen > 0, pop / np.where(chosen > 0, chosen, 1.0), 0.0)


class GroupSums:
    """Per texel and direction group (``labels`` (D,), G groups) the sums
    over the group's directions of at² (Cw rows), at·yt (C rows) and
    w·p (3 rows) with w = Σ_Cw at², formed in one pass over the tile's
    values (a few texels at a time, so that their products stay in cache;
    contiguous segments when the columns are sorted by group, as the cube
    reader leaves them); the totals of a group less some of its directions
    give the pseudo-samples of :meth:`batch`."""

    def __init__(self, samples: TileSamples, idx, labels):
        yt, at, pt, scale, _ = samples.weighted
        self.idx, self.labels, self.scale = idx, labels, take_rows(scale, idx)
        self.n_groups = g = int(labels.max()) + 1
        self.n_ch, self.cw = yt.shape[1], at.shape[1]
        self.s_yy_c = take_rows(samples.weighted_sq, idx)  # Σ yt² over every direction, per channel
        self.s_yy = self.s_yy_c.sum(axis=1)
        self._form_sums(take_rows(yt, idx), take_rows(at, idx), take_rows(pt, idx), g)

    def _form_sums(self, yt, at, pt, g):
        """The group sums and the values per texel of these arrays."""
        labels = self.labels
        t, _, d = yt.shape
        self.n_obs = n_obs(at, self.n_ch)
        order = None if np.all(np.diff(labels) >= 0) else np.argsort(labels, kind="stable")
        starts = np.searchsorted(labels if order is None else labels[order], np.arange(g))
        nq = self.cw + self.n_ch
        self.sums = np.empty((t, nq + 3, g))
        q = np.empty((min(t, _SUMS_BLOCK), nq + 3, d))
        for b0 in range(0, t, _SUMS_BLOCK):
            sl = slice(b0, b0 + _SUMS_BLOCK)
            qb = q[: len(yt[sl])]
            self.products(yt[sl], at[sl], pt[sl], out=(qb[:, :nq], qb[:, nq:]))
            self.sums[sl] = np.add.reduceat(qb if order is None else np.take(qb, order, axis=2), starts, axis=2)

    def full_sums(self, pos):
        """(stat, s_aa, s_ay, s_yy, n_obs) of texels ``self.idx[pos]`` on
        every direction, as ``Batch`` forms them; stat None (the batch
        forms its products with the lobe column when it needs them)."""
        cw, n_ch = self.cw, self.n_ch
        pos = np.asarray(pos)
        tot = take_rows(self.sums, pos)[:, : cw + n_ch].sum(axis=2)
        return None, tot[:, :cw], tot[:, cw:], take_rows(self.s_yy_c, pos), take_rows(self.n_obs, pos)

    def products(self, yt, at, pt, out=None):
        """(T, Q, M) rows at², at·yt, w·p; with ``out`` = (an array for
        the rows at², at·yt, one for w·p) those two arrays."""
        cw, n_ch = self.cw, self.n_ch
        if out is None:
            q = np.empty((yt.shape[0], cw + n_ch + 3, yt.shape[2]))
            stat, wp = q[:, : cw + n_ch], q[:, cw + n_ch :]
        else:
            stat, wp = out
        np.multiply(at, at, out=stat[:, :cw])
        np.multiply(at if cw == n_ch else np.broadcast_to(at, yt.shape), yt, out=stat[:, cw : cw + n_ch])
        w = stat[:, 0] if cw == 1 else stat[:, :cw].sum(axis=1)
        np.multiply(w[:, None], pt, out=wp)
        return q if out is None else out

    def batch(self, samples: TileSamples, options: FitOptions, n_lobes, layout, high=None) -> "Batch":
        """The pseudo-samples of every group, less the directions ``high``
        (T, M) of each texel, which join the batch one by one."""
        t, g, cw, n_ch = len(self.idx), self.n_groups, self.cw, self.n_ch
        sums = self.sums
        parts = []
        if high is not None and high.shape[1]:
            yt, at, pt, _, _ = samples.weighted
            yt, at, pt = take_rows(yt, self.idx), take_rows(at, self.idx), take_rows(pt, self.idx)
            parts = [take_columns(q, high) for q in (yt, at, pt)]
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
        batch = Batch(np.ascontiguousarray(y_g), np.ascontiguousarray(a_g), np.ascontiguousarray(p_g),
                                       albedo_bound(options, t), n_lobes, layout)
        # Σ yt² of the values a pseudo-sample stands for exceeds its own yt²:
        # the difference is the same for every parameter, kept as an offset
        batch.offset = np.maximum(self.s_yy - batch.s_yy.sum(axis=1), 0.0)
        batch.n_obs = self.n_obs
        batch.unit = self.scale * self.scale
        return batch


def refine_on_highlights(samples, options, idx, x, grouped: GroupSums, layout):
    """Second LM pass of texels ``idx`` from x on their highlight directions
    one by one plus the pseudo-samples of the other directions; returns
    (x, cost, evals, converged, the batch)."""
    k = x.shape[1]
    n_high = min(options.fast_highlight_directions, samples.n_directions)
    high = highlight_directions(samples, idx, x, n_high)
    batch = grouped.batch(samples, options, k, layout, high)
    return lm(batch, x, options.fast_iterations, options.xtol_rel) + (batch,)


def texel_batch(samples: TileSamples, options: FitOptions, i, n_lobes, layout, grouped=None):
    """The batch of texels ``i`` on every direction, in the values' units;
    returns (batch, scale (T,), uniform) (see ``TileSamples.weighted``).
    ``grouped``: a :class:`GroupSums` whose kept products serve, when it
    holds these texels."""
    yt, at, pt, scale, uniform = samples.weighted
    scale = take_rows(scale, i)
    sums = None
    if grouped is not None and len(i):
        pos = np.minimum(np.searchsorted(grouped.idx, i), len(grouped.idx) - 1)
        if np.array_equal(grouped.idx[pos], i):
            sums = grouped.full_sums(pos)
    batch = Batch(take_rows(yt, i), take_rows(at, i), take_rows(pt, i), albedo_bound(options, len(i)),
                                   n_lobes, layout, sums)
    batch.unit = scale * scale
    return batch, scale, uniform
