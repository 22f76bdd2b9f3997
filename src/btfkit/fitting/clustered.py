"""Clustered fit: k-means texels into materials, one lobe shape per material.

A tile's texels are grouped by the shape of their specular reflectance:
over a direction subset, the luminance minus a·ρ̂_d with ρ̂_d = min_d y_d/a_d
(the minimum over valid values, the diffuse estimate of McAllister et al.
2002, biased low by noise but good enough to separate materials), divided
by its rms so that a bright and a dark texel of one material fall
together; k-means++ (Arthur & Vassilvitskii 2007) via
``scipy.cluster.vq.kmeans2``, seeded.  Each cluster's lobe shape
(C, n per lobe) is fitted by nlopt to the summed projected cost of up to
``_POOL`` of its texels — every texel keeps its own ρ_d, ρ_s in that cost,
so the gradient is the sum of the per-texel gradients of
:class:`problem.TexelProblem` (Danskin's theorem, texel by texel) —
and then only the linear parameters ρ_d, ρ_s are solved per texel.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.cluster.vq import kmeans2

from . import problem as pr
from .batched import BatchedFit, fit_setup, solve_albedos
from .options import FitOptions, FitStatus
from .samples import TileSamples

__all__ = ["cluster_texels", "fit_lobes_clustered"]

#: texels of a cluster whose summed cost fits the cluster's lobes
_POOL = 16


def cluster_texels(samples: TileSamples, n_clusters: int, seed: int, directions=None) -> np.ndarray:
    """Cluster label (T,) per texel, by k-means on rms-normalised values."""
    sub = samples if directions is None else samples.take(directions=directions)
    valid = sub.valid & (sub.a > 0)
    lum = np.where(valid, sub.y.mean(axis=2), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(valid, lum / np.where(valid, sub.a, 1.0), np.inf)
    diffuse = np.min(ratio, axis=1)
    diffuse = np.where(np.isfinite(diffuse), np.maximum(diffuse, 0.0), 0.0)
    spec = np.where(valid, lum - sub.a * diffuse[:, None], 0.0)
    nval = np.maximum(np.count_nonzero(valid, axis=1), 1)
    rms = np.sqrt(np.sum(spec * spec, axis=1) / nval)
    feats = spec / np.where(rms > 0, rms, 1.0)[:, None]
    # a masked sample takes the mean of the texels that have it, so masking
    # alone does not set a texel apart
    count = np.count_nonzero(valid, axis=0)
    mean = np.sum(feats, axis=0) / np.maximum(count, 1)
    feats = np.where(valid, feats, mean[None, :])
    k = int(min(n_clusters, len(feats)))
    if k <= 1:
        return np.zeros(len(feats), np.int32)
    rng = np.random.default_rng([seed, 7])
    _, labels = kmeans2(feats, k, minit="++", seed=rng)
    return labels.astype(np.int32)


class _PooledProblem:
    """Σ over texels of the projected cost, one shared lobe shape."""

    def __init__(self, problems, n_lobes):
        self.problems, self.n_lobes = problems, n_lobes
        self.n_evals = 0
        self.best_f, self.best_x = math.inf, None

    def objective(self, x, grad):
        self.n_evals += 1
        total = 0.0
        g = np.zeros(x.size) if grad.size else grad
        part = np.zeros(x.size) if grad.size else grad
        for p in self.problems:
            total += p.objective(x, part)
            if grad.size:
                g += part
        if grad.size:
            grad[:] = g
        if total < self.best_f:
            self.best_f, self.best_x = total, x.copy()
        return total


def fit_lobes_clustered(samples: TileSamples, options: FitOptions, *, n_lobes=None, isotropic=None,
                        texels=None, init=None, directions=None) -> BatchedFit:
    """One lobe shape per k-means cluster, ρ_d and ρ_s per texel.

    texels: bool mask (T,) of the texels to fit (default all); init (T, S,
    K, 4): extra start candidates per texel (the cluster screens those of
    its pooled texels).  Returns per-texel results like
    :func:`batched.fit_lobes_batched`.
    """
    k, iso, _, x, mask = fit_setup(samples, options, n_lobes, isotropic, texels)
    t = samples.n_texels
    idx = np.flatnonzero(mask)
    status = np.full(t, FitStatus.CONVERGED, np.int8)
    evals = np.zeros(t, np.int32)
    if idx.size:
        labels = cluster_texels(samples.take(texels=idx), options.clusters, options.seed, directions)
        rng = np.random.default_rng([options.seed, 11])
        layout = pr.Layout(k, iso)
        sub = samples if directions is None else samples.take(directions=directions)
        for lab in np.unique(labels):
            members = idx[labels == lab]
            pool = members if members.size <= _POOL else np.sort(rng.choice(members, _POOL, replace=False))
            problems = []
            for i in pool:
                y, w, a, p = sub.texel(i)
                w = w / np.max(w)
                w = w / np.mean(w)
                scale = pr.rms(y * np.sqrt(w))
                amax = math.inf if options.max_lobe_albedo is None else options.max_lobe_albedo / scale
                problems.append(pr.TexelProblem(y / scale, w, a, p, k, amax))
            pooled = _PooledProblem(problems, k)
            starts = pr.screening_starts(options, k)
            if init is not None:
                starts = [s.ravel() for i in pool for s in np.asarray(init)[i]] + starts
            starts = [layout.expand(layout.reduce(s)) for s in starts]
            empty = np.zeros(0)
            screened = sorted(starts, key=lambda s: pooled.objective(s, empty))
            best_f, code = math.inf, 0
            for s in screened[: options.n_refine]:
                c_run = pr.run_local(pooled, s, options, layout)
                if pooled.best_f < best_f:  # the status of the run that found the best point
                    best_f, code = pooled.best_f, c_run
            xc = pooled.best_x.reshape(k, 4).copy()
            m = np.max(np.abs(xc[0, :3]))
            xc[0, :3] /= max(m, 1e-12)
            x[members] = xc
            status[members] = pr.status_of(code)
            evals[members] = pooled.n_evals // max(len(members), 1)
    sol = solve_albedos(samples, x, options, isotropic=iso)
    rho_d, rho_s, rmse, cost = sol.rho_d, sol.rho_s, sol.rmse, sol.cost
    live = np.any((samples.y > 0) & (samples.w > 0), axis=(1, 2))
    has = np.any(samples.valid, axis=1)
    dif = np.flatnonzero(~mask & live)
    if k and dif.size:
        d0 = solve_albedos(samples.take(texels=dif), np.zeros((dif.size, 0, 4)), options)
        rho_d[dif], rho_s[dif], rmse[dif], cost[dif] = d0.rho_d, 0.0, d0.rmse, d0.cost
    status[~mask & live] = FitStatus.DIFFUSE_ONLY
    status[has & ~live] = FitStatus.BLACK
    status[~has] = FitStatus.NO_DATA
    c = x[..., :3].copy()
    if k:
        c[:, 0] /= np.maximum(np.max(np.abs(c[:, 0]), axis=-1), 1e-12)[:, None]
    return BatchedFit(rho_d, rho_s, c, np.exp(x[..., 3]), x, rmse, cost, evals, status)
