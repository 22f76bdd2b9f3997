"""Fit a tile in the chosen mode, with model selection.

For each candidate structure (number of lobes, isotropic or not; see
:mod:`selection`) the mode's solver fits the texels still climbing the
ladder:

* ``fast``: :func:`batched.fit_lobes_batched` (direction subsets, then
  steps on every direction), or :func:`clustered.fit_lobes_clustered`
  when ``clusters`` > 0;
* ``balanced``: the fast solver's result (without its steps on every
  direction, which nlopt takes next), then one nlopt run per texel from
  the best of it and the warm starts;
* ``accurate``: nlopt per texel, ``n_refine`` runs from the best of the
  screened starts (the options' and the warm starts).

Warm starts climb the ladder with the texel: a model with k lobes starts
from the chosen (k − 1)-lobe shape with one lobe added, and an
anisotropic model from the isotropic one of the same order, so a richer
model starts where a simpler one ended and its error is never worse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..reflectance import LafortuneParams
from . import problem as pr
from .batched import Batch, BatchedFit, fit_lobes_batched, polish
from .clustered import fit_lobes_clustered
from .options import GRID_STARTS, FitOptions, FitStatus
from .samples import TileSamples, stratified_directions
from .selection import ladder, texel_criterion

__all__ = ["TileFit", "fit_tile_samples"]

#: relative amplitudes |C_j|^n_j tried for a lobe added to a simpler model
_NEW_LOBE_AMPLITUDES = (0.5, 0.1)


@dataclass
class TileFit:
    """Per-texel results of one tile, texel axis first (T,).

    params: K = options.n_lobes lobes (unused lobes of a texel that chose
    fewer have C = 0, which contributes exactly 0, and n = 1); n_lobes,
    isotropic: the chosen structure; rmse (values' units) and rel_rmse
    (rmse / rms of the valid values) over the valid samples; criterion:
    the chosen model's BIC or relative error (``select``), else NaN;
    status (:class:`FitStatus`), n_evals, n_valid.
    """

    params: LafortuneParams
    n_lobes: np.ndarray
    isotropic: np.ndarray
    rmse: np.ndarray
    rel_rmse: np.ndarray
    criterion: np.ndarray
    status: np.ndarray
    n_evals: np.ndarray
    n_valid: np.ndarray


def _grow(x_prev, options: FitOptions):
    """(T, S, k, 4) candidates: the previous k − 1 lobes plus one new lobe
    per start (the options' and ``GRID_STARTS``), scaled so its relative
    amplitude |C|ⁿ is each of ``_NEW_LOBE_AMPLITUDES``."""
    t, km1 = x_prev.shape[:2]
    new = []
    for c, n in tuple(options.starts) + GRID_STARTS:
        for amp in _NEW_LOBE_AMPLITUDES:
            c1 = np.asarray(c, dtype=np.float64)
            c1 = c1 / np.max(np.abs(c1)) * amp ** (1.0 / n)
            new.append([*c1, math.log(n)])
    new = np.array(new)  # (S, 4)
    out = np.empty((t, len(new), km1 + 1, 4))
    out[:, :, :km1] = x_prev[:, None]
    out[:, :, km1] = new[None]
    return out


def _fit_nlopt(samples: TileSamples, options: FitOptions, k, iso, mask, init, first: BatchedFit | None) -> BatchedFit:
    """nlopt per texel of ``mask``; starts: ``first``'s x (balanced, one
    run) or the options' starts (accurate), with ``init`` screened too."""
    eligible = mask & samples.live if k else np.zeros_like(mask)
    eligible &= np.count_nonzero(samples.valid, axis=1) >= 2 + pr.lobe_dof(k, iso)
    # the container, with the diffuse-only fit of the texels nlopt does not fit
    out = fit_lobes_batched(samples, options, n_lobes=k, isotropic=iso, texels=np.zeros(samples.n_texels, bool),
                            solve=~eligible)
    default = pr.screening_starts(options, k) if k else []
    n_ch = samples.n_channels
    for i in np.flatnonzero(eligible):
        y, w, a, p = samples.texel(i)
        starts = [] if init is None else [s.ravel() for s in init[i]]
        if first is not None:
            starts = [first.x[i].ravel()] + starts
            n_refine = 1
        else:
            starts = starts + default
            n_refine = options.n_refine
        f = pr.fit_prepared(y, w, a, p, n_ch, options, n_lobes=k, isotropic=iso, x_starts=starts, n_refine=n_refine)
        out.rho_d[i], out.rho_s[i], out.lobe_c[i], out.lobe_n[i] = f.rho_d, f.rho_s, f.lobe_c, f.lobe_n
        out.x[i] = f.x.reshape(k, 4)
        out.rmse[i], out.cost[i], out.status[i] = f.rmse, f.cost, f.status
        out.n_evals[i] = f.n_evals + (0 if first is None else first.n_evals[i])
    if eligible.any():
        x = out.x.copy()
        p = polish(samples, x, options, eligible, iso)
        e = eligible
        c, n = Batch.lobes(x)
        out.x[e], out.lobe_c[e], out.lobe_n[e] = x[e], c[e], n[e]
        out.rho_d[e], out.rho_s[e], out.rmse[e], out.cost[e] = p.rho_d[e], p.rho_s[e], p.rmse[e], p.cost[e]
        out.n_evals[e] += p.evals[e]
    return out


def _fit_structure(samples: TileSamples, options: FitOptions, k, iso, mask, init) -> BatchedFit:
    if k == 0:
        return fit_lobes_batched(samples, options, n_lobes=0)
    if options.mode == "fast" and options.clusters > 0:
        keep = options.fast_directions + options.fast_highlight_directions
        strata = stratified_directions(samples, keep, options.seed)
        subset = None if strata is None else strata[0]
        return fit_lobes_clustered(samples, options, n_lobes=k, isotropic=iso, texels=mask, init=init,
                                   directions=subset)
    if options.mode in ("fast", "balanced"):
        if options.mode == "fast":
            return fit_lobes_batched(samples, options, n_lobes=k, isotropic=iso, texels=mask, init=init)
        # balanced: nlopt refines on every direction next, so the fast
        # solver's own all-direction steps would be spent twice
        fast = fit_lobes_batched(samples, options.replace(fast_refine_iterations=0), n_lobes=k, isotropic=iso,
                                 texels=mask, init=init)
        return _fit_nlopt(samples, options, k, iso, mask, init, fast)
    return _fit_nlopt(samples, options, k, iso, mask, init, None)


def _rms_valid(samples: TileSamples):
    return samples.rms, np.count_nonzero(samples.valid, axis=1) * samples.n_channels


def fit_tile_samples(samples: TileSamples, options: FitOptions) -> TileFit:
    """Fit every texel of a tile: the mode's solver over the selection ladder."""
    t, _, n_ch = samples.y.shape
    kout = options.n_lobes
    rms_y, n_obs = _rms_valid(samples)
    dt = np.dtype(options.dtype)
    rho_d, rho_s = np.zeros((t, n_ch)), np.zeros((t, n_ch))
    lobe_c, lobe_n = np.zeros((t, kout, 3)), np.ones((t, kout))
    x_best = np.zeros((t, kout, 4))
    n_lobes = np.zeros(t, np.int8)
    isotropic = np.zeros(t, bool)
    rmse, crit_best = np.zeros(t), np.full(t, np.inf)
    status = np.zeros(t, np.int8)
    evals = np.zeros(t, np.int64)
    active = np.ones(t, bool)
    select = options.select is not None
    for level in ladder(options):
        improved = np.zeros(t, bool)
        fitted: dict[bool, BatchedFit] = {}
        for k, iso in level:
            init = None
            if select and k > 1:
                init = _grow(x_best[:, : k - 1], options)
            if select and k and not iso and True in fitted:
                warm = fitted[True].x[:, None]
                init = warm if init is None else np.concatenate([warm, init], axis=1)
            fit = _fit_structure(samples, options, k, iso, active, init)
            fitted[iso] = fit
            evals[active] += fit.n_evals[active]
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = np.where(rms_y > 0, fit.rmse / np.where(rms_y > 0, rms_y, 1.0), 0.0)
            crit = texel_criterion(options, fit.cost, n_obs, rel, k, iso, n_ch) if select else np.zeros(t)
            take = active & (crit < crit_best)
            improved |= take
            crit_best[take] = crit[take]
            rho_d[take], rho_s[take] = fit.rho_d[take], fit.rho_s[take]
            lobe_c[take], lobe_n[take] = 0.0, 1.0
            lobe_c[take, :k], lobe_n[take, :k] = fit.lobe_c[take], fit.lobe_n[take]
            x_best[take, :k] = fit.x[take]
            n_lobes[take], isotropic[take] = k, iso
            rmse[take], status[take] = fit.rmse[take], fit.status[take]
        active &= improved
        if options.select == "tolerance":
            active &= crit_best > -1.0
        if not active.any():
            break
    if not select:
        crit_best[:] = np.nan
        # texels not fitted with lobes report the placeholder shape, as fit_texel does
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_rmse = np.where(rms_y > 0, rmse / np.where(rms_y > 0, rms_y, 1.0), 0.0)
    params = LafortuneParams(rho_d, rho_s, lobe_c, lobe_n).astype(dt)
    n_valid = np.count_nonzero(samples.valid, axis=1).astype(np.int32)
    return TileFit(params, n_lobes, isotropic, rmse.astype(dt), rel_rmse.astype(dt), crit_best, status,
                   evals.astype(np.int32), n_valid)
