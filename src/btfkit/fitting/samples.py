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

import math
import threading
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import FitError

__all__ = ["TileSamples", "tile_samples", "cube_tile_samples", "stratified_directions", "grid_groups",
           "direction_groups", "cube_direction_groups", "WorkerDirectionGroups"]


@dataclass
class TileSamples:
    """y (T, D, C) float64, 0 where invalid; w (T, D, 1) or (T, D, C)
    float64, 0 where invalid; a (T, D); p (T, D, 3); shape (rows, cols) of
    the tile (T = rows·cols, texels row-major).

    order (D,): the cube's direction index of each sample column, when the
    columns are not in the cube's order (None: they are); groups (D,): the
    direction group of each column (:func:`direction_groups`), when known,
    non-decreasing when the columns were sorted by it; mean_p (D, 3): the
    mean p of each column over the texels where it is valid, when the
    reader had it at hand (None: :func:`stratified_directions` forms it).
    """

    y: np.ndarray
    w: np.ndarray
    a: np.ndarray
    p: np.ndarray
    shape: tuple[int, int]
    order: np.ndarray | None = None
    groups: np.ndarray | None = None
    mean_p: np.ndarray | None = None

    @property
    def n_texels(self) -> int:
        return self.y.shape[0]

    @property
    def n_directions(self) -> int:
        return self.y.shape[1]

    @property
    def n_channels(self) -> int:
        return self.y.shape[2]

    @cached_property
    def valid(self) -> np.ndarray:
        """(T, D) bool: the sample counts (in every channel); formed once
        (the arrays are not modified after construction)."""
        if self.w.shape[2] == 1:
            return self.w[..., 0] > 0
        return np.all(self.w > 0, axis=2)

    @cached_property
    def has_data(self) -> np.ndarray:
        """(T,) bool: the texel has a valid sample."""
        return np.any(self.valid, axis=1)

    @cached_property
    def live(self) -> np.ndarray:
        """(T,) bool: the texel has a positive valid value (it is fitted;
        the others are black or empty)."""
        return np.any((self.y > 0) & (self.w > 0), axis=(1, 2))

    @cached_property
    def rms(self) -> np.ndarray:
        """(T,) root mean square of the valid values (0 where none)."""
        valid = self.valid
        n = np.count_nonzero(valid, axis=1) * self.n_channels
        peak = np.max(np.abs(self.y), axis=(1, 2))
        safe = np.where((peak > 1e-150) & (peak < 1e150), 1.0, np.where(peak > 0, peak, 1.0))
        ys = self.y if np.all(safe == 1.0) else self.y / safe[:, None, None]
        yv = ys if self.w.shape[2] == 1 and np.all(self.y[~valid] == 0) else ys * valid[..., None]
        return safe * np.sqrt(np.einsum("tdc,tdc->t", yv, ys) / np.maximum(n, 1))

    @cached_property
    def weighted(self):
        """The arrays the batched solvers read, formed once per tile:
        (yt, at, pt, scale, uniform) with yt = √w·y (T, C, D),
        at = √w·a (T, Cw, D), pt = p transposed (T, 3, D); w the weights of
        each texel divided by their mean over its valid values, scale (T,)
        its weighted rms of y (1 where it has none; the unit of the costs
        the solvers report), and uniform: every
        valid weight is 1 after that division (then √w is the validity and
        the weighted residual is the plain one on valid samples)."""
        t, d, n_ch = self.y.shape
        w = self.w
        valid = self.valid
        nval = np.maximum(np.count_nonzero(valid, axis=1) * n_ch, 1)
        uniform = w.shape[2] == 1 and bool(np.all(w[..., 0][valid] == 1.0))
        if uniform:
            # y is 0 at invalid samples: the weighted rms is the rms of y
            yy = self.y
        else:
            wmax = np.max(w, axis=(1, 2))
            w = w / np.where(wmax > 0, wmax, 1.0)[:, None, None]
            per = n_ch // w.shape[2]
            mean = np.sum(w, axis=(1, 2)) * per / nval
            w = w / np.where(mean > 0, mean, 1.0)[:, None, None]
            yy = np.sqrt(w) * self.y
        peak = np.max(np.abs(yy), axis=(1, 2))
        # squares of values beyond ~1e150 would overflow: divide by the peak first there
        safe = np.where((peak > 1e-150) & (peak < 1e150), 1.0, np.where(peak > 0, peak, 1.0))
        ys = yy if np.all(safe == 1.0) else yy / safe[:, None, None]
        scale = safe * np.sqrt(np.einsum("tdc,tdc->t", ys, ys) / nval)
        scale = np.where(scale > 0, scale, 1.0)
        # y and a are 0 at invalid samples, so with uniform weights √w is not needed
        yt = np.ascontiguousarray(np.swapaxes(yy, 1, 2))
        aw = self.a[..., None] if uniform else np.sqrt(w) * self.a[..., None]
        at = np.ascontiguousarray(np.swapaxes(aw, 1, 2))
        pt = np.ascontiguousarray(np.swapaxes(self.p, 1, 2))
        return yt, at, pt, scale, uniform

    @cached_property
    def weighted_sq(self) -> np.ndarray:
        """(T, C) Σ yt² over every direction per channel (yt of :attr:`weighted`)."""
        yt = self.weighted[0]
        return np.einsum("tcd,tcd->tc", yt, yt)

    def take(self, texels=None, directions=None) -> "TileSamples":
        """The samples of some texels and/or directions (copies)."""
        t = slice(None) if texels is None else np.asarray(texels)
        d = slice(None) if directions is None else np.asarray(directions)
        shape = self.shape if texels is None else (1, len(np.atleast_1d(t)))
        order, groups = (None if q is None else q[d] for q in (self.order, self.groups))
        if directions is not None and groups is not None and np.any(np.diff(groups) < 0):
            groups = None  # no longer sorted: recomputed when needed
        return TileSamples(self.y[t][:, d], self.w[t][:, d], self.a[t][:, d], self.p[t][:, d], shape, order, groups)

    def texel(self, i: int):
        """(y, w, a, p) of texel i's valid samples, as ``problem.prepare_samples`` gives."""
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


def cube_tile_samples(values, mask, wi, wr, *, cos_included=True, n_groups: int | None = None) -> TileSamples:
    """:class:`TileSamples` of one tile as the cube stores it: values
    (V, L, tr, tc, C), mask (V, L, tr, tc) (0 = valid), light directions
    (L, tr, tc, 3), view directions (V, tr, tc, 3).  Texels row-major,
    directions view-major (d = v·L + l).  The same samples as
    :func:`tile_samples` of the rearranged arrays, built with one pass per
    output array: the products p = ω_i ⊙ ω_r and the factor a are formed
    straight from the per-view and per-light tables.

    ``n_groups``: sort the sample columns by direction group
    (:func:`cube_direction_groups`; ``order`` and ``groups`` are set), so
    that each group's samples are contiguous; the sort is done on the
    cube's layout, where a direction's values are one contiguous block."""
    V, L, tr, tc, n_ch = values.shape
    t, d = tr * tc, V * L
    order = groups = mean_p = None
    if n_groups is not None and d > n_groups:
        labels = cube_direction_groups(wi, wr, n_groups)
        order = np.argsort(labels, kind="stable")
        groups = labels[order]
    if order is None:
        wi_t = np.moveaxis(np.asarray(wi, np.float64), 0, 2)  # (tr, tc, L, 3)
        wr_t = np.moveaxis(np.asarray(wr, np.float64), 0, 2)  # (tr, tc, V, 3)
        fin_i, fin_r = np.all(np.isfinite(wi_t), axis=-1), np.all(np.isfinite(wr_t), axis=-1)
        ok = np.moveaxis((mask == 0) & np.all(np.isfinite(values), axis=-1), (2, 3), (0, 1))  # (tr, tc, V, L)
        ok &= fin_i[:, :, None, :] & fin_r[:, :, :, None]
        # channel-first storage (the solvers' layout); y and p are views of it
        yt = np.empty((tr, tc, n_ch, V, L))
        yt[...] = np.moveaxis(values, (2, 3, 4), (0, 1, 2))
        pt = np.empty((tr, tc, 3, V, L))
        with np.errstate(invalid="ignore", over="ignore"):
            np.multiply(np.moveaxis(wr_t, 3, 2)[..., None], np.moveaxis(wi_t, 3, 2)[..., None, :], out=pt)
        if cos_included:
            a = np.empty((tr, tc, V, L))
            a[...] = np.maximum(np.nan_to_num(wi_t[..., 2]), 0.0)[:, :, None, :]
    else:
        yt, pt, a, ok = _sorted_columns(values, mask, wi, wr, order)
        if ok.all():  # every sample valid: the mean p of each direction is the tables' (kept per worker)
            mean_p = _WORKER_GROUPS.mean_products(wi, wr, n_groups)[order]
    if not cos_included:
        a = ok.astype(np.float64)
    yt, pt, a, ok = yt.reshape(t, n_ch, d), pt.reshape(t, 3, d), a.reshape(t, d), ok.reshape(t, d)
    if not ok.all():
        keep = ok[:, None, :]
        yt, pt, a = np.where(keep, yt, 0.0), np.where(keep, pt, 0.0), np.where(ok, a, 0.0)
    w = ok.astype(np.float64)[..., None]
    samples = TileSamples(np.swapaxes(yt, 1, 2), w, a, np.swapaxes(pt, 1, 2), (tr, tc), order, groups, mean_p)
    nval = np.count_nonzero(ok, axis=1) * n_ch
    sq = np.einsum("tcd,tcd->tc", yt, yt)
    rms = np.sqrt(sq.sum(axis=1) / np.maximum(nval, 1))
    # the cached properties, from the arrays just built (weights are 0 or 1;
    # y is 0 where invalid, so a positive value is a positive valid value)
    live = np.any(yt.reshape(t, -1) > 0, axis=1)
    samples.__dict__.update(valid=ok, rms=rms, live=live, has_data=np.any(ok, axis=1), weighted_sq=sq,
                            weighted=(yt, a[:, None, :], pt, np.where(rms > 0, rms, 1.0), True))
    return samples


#: directions per block of the sorted copy (a block's temporaries stay in cache)
_COLUMN_BLOCK = 256


def _sorted_columns(values, mask, wi, wr, order):
    """yt (tr, tc, C, D), pt (tr, tc, 3, D), a = max(0, ω_i,z) (tr, tc, D)
    and the validity (tr, tc, D) with sample column j holding the cube's
    direction ``order[j]`` (view-major), built a block of directions at a
    time: each block of values is gathered from the cube's layout, where a
    direction's values are contiguous, and transposed in cache; p and a
    are gathered from the per-view and per-light tables."""
    V, L, tr, tc, n_ch = values.shape
    d = V * L
    vflat = np.reshape(values, (d, tr, tc, n_ch))
    wi_t = np.moveaxis(np.asarray(wi, np.float64), 0, -1)  # (tr, tc, 3, L)
    wr_t = np.moveaxis(np.asarray(wr, np.float64), 0, -1)  # (tr, tc, 3, V)
    fin_i, fin_r = np.all(np.isfinite(wi_t), axis=2), np.all(np.isfinite(wr_t), axis=2)  # (tr, tc, L | V)
    vi, li = order // L, order % L
    yt = np.empty((tr, tc, n_ch, d))
    pt = np.empty((tr, tc, 3, d))
    for b0 in range(0, d, _COLUMN_BLOCK):
        sl = slice(b0, b0 + _COLUMN_BLOCK)
        yt[..., sl] = np.moveaxis(vflat[order[sl]], 0, -1)
        with np.errstate(invalid="ignore", over="ignore"):
            np.multiply(np.take(wr_t, vi[sl], axis=3), np.take(wi_t, li[sl], axis=3), out=pt[..., sl])
    a = np.take(np.maximum(np.nan_to_num(wi_t[:, :, 2]), 0.0), li, axis=2)
    if np.all(mask == 0) and fin_i.all() and fin_r.all() and np.isfinite(values).all():
        ok = np.ones((tr, tc, d), bool)
    else:
        ok = np.take(np.moveaxis(np.reshape(mask, (d, tr, tc)) == 0, 0, -1), order, axis=2)
        ok &= np.isfinite(yt).all(axis=2) & np.take(fin_i, li, axis=2) & np.take(fin_r, vi, axis=2)
    return yt, pt, a, ok


def stratified_directions(samples: TileSamples, n_keep: int, seed: int, n_bins: int = 24):
    """A seeded subset of about ``n_keep`` directions, stratified by the
    mirror angle, or None when there are no more than ``n_keep``.

    The mirror angle θ_m = arccos(ω_i · (−ω_r,x, −ω_r,y, ω_r,z)) is the
    angle between the light and the view mirrored about the normal: 0 at
    the peak of a standard (specular) lobe, which a uniform subset of a
    dome's pairs would rarely hit (the density of pairs grows like sin θ_m).
    [0, π] is cut into ``n_bins`` equal bins; each bin gets an equal share
    of the subset (all of a bin smaller than its share, the rest shared by
    the others), drawn at random within the bin.  Directions are taken from
    the tile's mean p = ω_i ⊙ ω_r over valid samples.

    Returns (chosen (M,) sorted direction indices, bins (D,) the bin of
    every direction); :func:`batched._strata_weights` turns them into the
    per-texel weights of a stratified estimate of a sum over directions.
    """
    d = samples.n_directions
    if d <= n_keep:
        return None
    pm = samples.mean_p
    if pm is None:
        valid = samples.valid
        count = np.count_nonzero(valid, axis=0)
        pm = np.einsum("tdk,td->dk", samples.p, valid.astype(np.float64)) / np.maximum(count, 1)[:, None]
    cos_m = np.clip(pm[:, 2] - pm[:, 0] - pm[:, 1], -1.0, 1.0)
    bins = np.minimum((np.arccos(cos_m) / math.pi * n_bins).astype(np.intp), n_bins - 1)
    pop = np.bincount(bins, minlength=n_bins)
    # water filling: bins smaller than the share take all, the rest split what is left
    quota = np.zeros(n_bins, np.intp)
    left, open_bins = n_keep, pop > 0
    while left > 0 and open_bins.any():
        share = max(left // int(np.count_nonzero(open_bins)), 1)
        take = np.minimum(pop - quota, share) * open_bins
        # fewer left than open bins: one more each for the first ones
        take[np.cumsum(take) > left] = 0
        quota += take
        left -= int(take.sum())
        open_bins &= quota < pop
    rng = np.random.default_rng([seed, d, n_keep])
    chosen = [rng.choice(np.flatnonzero(bins == b), quota[b], replace=False) for b in range(n_bins) if quota[b]]
    return np.sort(np.concatenate(chosen)), bins


def grid_groups(pm: np.ndarray, n_groups: int) -> np.ndarray:
    """Labels (D,) in 0..G−1 of points pm (D, 3) grouped by the cells of a
    cubic grid, its spacing set (by bisection) so that about ``n_groups``
    cells are occupied; labels follow the cells' lexicographic order."""
    pm = np.nan_to_num(np.asarray(pm, np.float64))
    lo, hi = 1e-4, 4.0
    best, best_g = None, -1
    for _ in range(40):
        h = math.sqrt(lo * hi)
        cell = np.floor(pm / h).astype(np.int64)
        cell -= cell.min(axis=0)
        span = cell.max(axis=0) + 1
        _, lab = np.unique((cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2], return_inverse=True)
        g = int(lab.max()) + 1
        if best is None or abs(g - n_groups) < abs(best_g - n_groups):
            best, best_g = lab.ravel(), g
        if g == n_groups or hi / lo < 1.01:
            break
        lo, hi = (h, hi) if g > n_groups else (lo, h)
    return best


def direction_groups(samples: TileSamples, n_groups: int):
    """The sample columns grouped by p = ω_i ⊙ ω_r (:func:`grid_groups` of
    the tile's mean p over valid samples): labels (D,), or None when there
    are no more than ``n_groups`` directions.  A lobe's value depends on
    the direction only through p, so over a small group it is nearly
    constant.  ``samples.groups`` when the samples carry them (the
    reader's, formed for the options it read the tile for)."""
    if samples.n_directions <= n_groups:
        return None
    if samples.groups is not None:
        return samples.groups
    valid = samples.valid
    count = np.count_nonzero(valid, axis=0)
    pm = np.einsum("tdk,td->dk", samples.p, valid.astype(np.float64)) / np.maximum(count, 1)[:, None]
    return grid_groups(pm, n_groups)


class WorkerDirectionGroups:
    """The direction groups of the last direction tables one worker process
    asked for: a worker reads many tiles of one cube, and tiles of a cube
    often share their tables.  One entry (n_groups, wi, wr, labels), replaced
    whole under a lock, so that a thread reads one entry, never parts of
    two; the labels are computed outside it (threads with other tables do
    not wait) and handed out read-only."""

    def __init__(self):
        self._last: tuple | None = None
        self._lock = threading.Lock()

    def get(self, wi, wr, n_groups: int) -> np.ndarray:
        """:func:`cube_direction_groups` of these tables, computed once while
        they are the last ones asked for."""
        return self._entry(wi, wr, n_groups)[3]

    def mean_products(self, wi, wr, n_groups: int) -> np.ndarray:
        """(V·L, 3) the mean p = ω_r ⊙ ω_i of each direction over the texels
        with finite directions (what the groups of these tables are formed
        from), read-only."""
        return self._entry(wi, wr, n_groups)[4]

    def _entry(self, wi, wr, n_groups: int) -> tuple:
        wi, wr = np.asarray(wi, np.float64), np.asarray(wr, np.float64)
        with self._lock:
            last = self._last
        if last is not None and last[0] == n_groups and last[1].shape == wi.shape and last[2].shape == wr.shape \
                and np.array_equal(last[1], wi, equal_nan=True) and np.array_equal(last[2], wr, equal_nan=True):
            return last
        pm = _table_mean_products(wi, wr)
        labels = grid_groups(pm, n_groups)
        for q in (labels, pm):
            q.setflags(write=False)  # shared by every caller with these tables
        entry = (n_groups, wi.copy(), wr.copy(), labels, pm)
        with self._lock:
            self._last = entry
        return entry

    def forget(self) -> None:
        """Drop the entry held."""
        with self._lock:
            self._last = None


#: this process's direction groups, as a worker (each worker process has its own)
_WORKER_GROUPS = WorkerDirectionGroups()


def cube_direction_groups(wi, wr, n_groups: int) -> np.ndarray:
    """:func:`grid_groups` labels (V·L,) of a tile's directions, view-major,
    from its light (L, tr, tc, 3) and view (V, tr, tc, 3) tables: p is
    ω_r ⊙ ω_i averaged over the tile's texels with finite directions.
    The result (read-only, computed once per worker process for the tables
    it last saw: :class:`WorkerDirectionGroups`) depends on the tables
    only, not on what other threads ask for at the same time."""
    return _WORKER_GROUPS.get(wi, wr, n_groups)


def _table_mean_products(wi, wr):
    """(V·L, 3) mean over the texels with finite directions of ω_r ⊙ ω_i."""
    fi = np.all(np.isfinite(wi), axis=-1)
    fr = np.all(np.isfinite(wr), axis=-1)
    wi0 = np.where(fi[..., None], wi, 0.0).reshape(wi.shape[0], -1, 3)
    wr0 = np.where(fr[..., None], wr, 0.0).reshape(wr.shape[0], -1, 3)
    s = np.einsum("vtk,ltk->vlk", wr0, wi0)
    n = np.einsum("vt,lt->vl", fr.reshape(fr.shape[0], -1).astype(np.float64), fi.reshape(fi.shape[0], -1).astype(np.float64))
    return (s / np.maximum(n, 1.0)[..., None]).reshape(-1, 3)


def _table_groups(wi, wr, n_groups):
    return grid_groups(_table_mean_products(wi, wr), n_groups)
