"""The sequence of passes of the batched solver over a tile: screening the
starts, the first LM pass, the neighbour pass, the highlight pass, and the
albedos, rmse and cost on every direction with the all-direction steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import problem as pr
from ..options import FitOptions, FitStatus
from ..samples import TileSamples, direction_groups, stratified_directions
from ..problem import nnls2_batched
from .lm import Batch, lm, normalise, predicted_decrease
from .reduced import BLOCK, GroupSums, gathered_batch, refine_on_highlights, strata_weights, texel_batch, texel_weights

#: LM iterations of the first pass when a second follows (it need only find the basin)
_FIRST_PASS_ITERATIONS = 10
#: texels from which the starts are screened on a probe subset first (see screen)
_PROBE_MIN = 64
_TWO_PI = 2.0 * math.pi
#: loose relative tolerance of the first pass when a refinement pass follows
_SCREEN_PASS_XTOL = 1e-4
#: a texel takes the all-direction steps when one would lower its cost by more
#: than this many noise variances (see solve_albedos)
_STEP_CHI2 = 1.0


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


def candidates(options: FitOptions, n_lobes, extra=None):
    """(S, K, 4) start vectors: the options' starts, the grid (single lobe
    only: for more lobes the grid's combinations are too many), ``extra``."""
    base = np.array([s.reshape(n_lobes, 4) for s in pr.screening_starts(options, n_lobes)])
    if extra is not None:
        base = np.concatenate([np.asarray(extra).reshape(-1, n_lobes, 4), base])
    return base


def screen(batch: Batch, cands, probe=None):
    """Per texel the candidate of least cost: cands (S, K, 4) or (T, S, K, 4).

    ``probe`` (indices of some texels) with shared candidates: the probe
    texels screen them all, and every texel screens only the candidates
    some probe texel chose (a tile's materials are piecewise smooth, so a
    probe every other row and column meets each of them)."""
    t = batch.n_texels
    if probe is not None and cands.ndim == 3 and 0 < len(probe) < t:
        pb = batch.subset(probe)
        cands = cands[np.unique(screen(pb, cands)[2])]
    if cands.ndim == 3:
        cands = np.broadcast_to(cands, (t,) + cands.shape)
    lo, hi = (b.reshape(-1, 4) for b in pr.bounds(batch.n_lobes))
    xs = cands
    if batch.layout.isotropic:
        xs = xs.copy()
        xs[..., 0] = xs[..., 1] = (xs[..., 0] + xs[..., 1]) / 2
    ns, k = xs.shape[1], xs.shape[2]
    xs = normalise(np.clip(xs, lo, hi).reshape(t * ns, k, 4)).reshape(t, ns, k, 4)
    f = batch.costs(xs)
    best_j = np.argmin(f, axis=1)  # the first of equal costs
    rows = np.arange(t)
    return xs[rows, best_j], f[rows, best_j], best_j


def neighbour_candidates(x, shape):
    """(T, 5, K, 4): each texel's own x and its 4 neighbours' (edge-replicated)."""
    rows, cols = shape
    g = x.reshape(rows, cols, *x.shape[1:])
    pad = np.pad(g, ((1, 1), (1, 1)) + ((0, 0),) * (g.ndim - 2), mode="edge")
    out = [g, pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]]
    return np.stack([o.reshape(rows * cols, *x.shape[1:]) for o in out], axis=1)


@dataclass
class AlbedoSolution:
    """What :func:`solve_albedos` gives per texel: ρ_d, ρ_s (T, C), rmse
    (T,), cost (T,) (as ``PreparedFit.cost``), and of the LM steps on every
    direction the evaluations (T,) and whether they converged (T,) (0 and
    True where a texel took none)."""

    rho_d: np.ndarray
    rho_s: np.ndarray
    rmse: np.ndarray
    cost: np.ndarray
    evals: np.ndarray
    converged: np.ndarray

    @classmethod
    def zeros(cls, n_texels: int, n_channels: int) -> "AlbedoSolution":
        """ρ = 0, rmse = cost = 0, no steps, for every texel."""
        t, c = n_texels, n_channels
        return cls(np.zeros((t, c)), np.zeros((t, c)), np.zeros(t), np.zeros(t), np.zeros(t, np.int32),
                   np.ones(t, bool))


def solve_albedos(samples: TileSamples, x, options: FitOptions, *, isotropic=False, iterations=0, texels=None,
                  only=None, normal=None, grouped=None) -> AlbedoSolution:
    """ρ_d, ρ_s, rmse and cost (an :class:`AlbedoSolution`) for lobe
    variables x (T, K, 4), after at most ``iterations`` LM steps on every
    direction (then x is updated in place).

    The exact bounded least squares of :mod:`problem`, on every valid
    sample; texels without a positive valid value get ρ = 0.  ``texels``
    (bool (T,)) restricts the LM steps to some texels, ``only`` (bool (T,))
    the whole computation (the others are left 0).  Texels are taken in
    blocks of ``BLOCK``, each block's arrays formed once, so that the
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
    out = AlbedoSolution.zeros(t, n_ch)
    live = samples.live
    if only is not None:
        live = live & only
    idx = np.flatnonzero(live)
    layout = pr.Layout(k, isotropic)
    if k:
        x[:] = normalise(x)
    steer = np.ones(t, bool) if texels is None else np.asarray(texels, bool)
    for b0 in range(0, idx.size, BLOCK):
        i = idx[b0 : b0 + BLOCK]
        batch, scale, uniform = texel_batch(samples, options, i, k, layout, grouped)
        if k == 0:
            s = np.zeros((len(i), batch.yt.shape[2]))
            rd, al = nnls2_batched(batch.s_aa, 0.0, 0.0, batch.s_ay, 0.0, 0.0)
            f0 = None
        else:
            m = steer[i] if iterations else np.zeros(len(i), bool)
            f0, rd, al, s = _steps_on_every_direction(batch, x, i, m, iterations, normal, options.xtol_rel, out)
        _block_results(samples, batch, i, x, (f0, rd, al, s), scale, uniform, out)
    # black texels: the model is 0; rmse of the values, cost as in PreparedFit
    black = samples.has_data & ~samples.live
    if only is not None:
        black &= only
    for i in np.flatnonzero(black):
        yv = samples.texel(i)[0]
        out.rmse[i] = pr.rms(yv)
        out.cost[i] = float(yv.size) if np.any(yv < 0) else 0.0
    return out


def _steps_on_every_direction(batch: Batch, x, i, m, iterations, normal, xtol, out: AlbedoSolution):
    """The cost, ρ_d, α and lobe column of block ``i`` (its ``batch``) at x,
    after LM steps for the texels of ``m`` (bool, per texel of the block)
    that ``normal`` (see :func:`solve_albedos`) lets through; x and the
    steps' evaluations and convergence in ``out`` are updated."""
    f0, rd, al, s, terms = batch.cost(x[i], keep=True)
    if normal is not None and m.any():
        m &= predicted_decrease(batch, x[i], rd, al, s, terms, normal[i]) > _STEP_CHI2 * f0 / np.maximum(
            batch.n_obs, 1)
    m = np.flatnonzero(m)
    if m.size:
        sub = batch if m.size == i.size else batch.subset(m)
        xm, _, ev, cv = lm(sub, x[i[m]], iterations, xtol)
        x[i[m]], out.evals[i[m]], out.converged[i[m]] = xm, ev, cv
        f0[m], rd[m], al[m], s[m] = sub.cost(xm)
    return f0, rd, al, s


def _block_results(samples: TileSamples, batch: Batch, i, x, solved, scale, uniform, out: AlbedoSolution):
    """ρ_d, ρ_s, cost and rmse of block ``i`` into ``out`` from its solution
    ``solved`` = (cost or None, ρ_d, α, lobe column) in the values' units."""
    f0, rd, al, s = solved
    n_ch = samples.n_channels
    k = x.shape[1]
    n1 = np.exp(x[i, 0, 3]) if k else np.zeros(len(i))
    if f0 is not None and uniform and np.all(np.isfinite(f0)):
        ss = f0  # Σ r² from the normal equations (exact where cancellation would cost digits)
    else:
        r = batch.residual(s, rd, al)  # weighted by √w, in the values' units
        ss = np.einsum("tcd,tcd->t", r, r)
    out.cost[i] = ss / (scale * scale)  # values at weighted rms 1, as PreparedFit.cost
    out.rho_d[i] = rd
    out.rho_s[i] = al * ((n1 + 2.0) / _TWO_PI)[:, None]
    # rmse: unweighted, over the valid samples (r is 0 at invalid ones)
    nval = np.count_nonzero(samples.valid[i], axis=1) * n_ch
    if not uniform:
        r = batch.residual(s, rd, al)
        wt = np.swapaxes(np.broadcast_to(texel_weights(samples, i)[0], samples.y[i].shape), 1, 2)
        r = np.where(wt > 0, r / np.sqrt(np.where(wt > 0, wt, 1.0)), 0.0)
        ss = np.einsum("tcd,tcd->t", r, r)
    out.rmse[i] = np.sqrt(ss / nval)


#: Levenberg–Marquardt iterations (at most) that polish an nlopt result
POLISH_ITERATIONS = 10


def polish(samples: TileSamples, x, options: FitOptions, mask, isotropic=False) -> AlbedoSolution:
    """Up to ``POLISH_ITERATIONS`` LM steps on every direction from x
    (T, K, 4) for the texels of ``mask`` (x is updated in place); returns
    the :class:`AlbedoSolution` of :func:`solve_albedos`.

    nlopt's SLSQP starts its quasi-Newton model from an identity Hessian,
    so where the gradient is small its first step is too and it can stop
    next to its start; these steps use the Gauss–Newton curvature and take
    only decreases."""
    return solve_albedos(samples, x, options, isotropic=isotropic, iterations=POLISH_ITERATIONS, texels=mask,
                         only=mask)


def eligible(samples: TileSamples, n_lobes: int, isotropic: bool):
    """Texels with enough valid samples for a lobe fit (as ``fit_texel``)."""
    nval = np.count_nonzero(samples.valid, axis=1)
    return samples.live & (nval >= 2 + pr.lobe_dof(n_lobes, isotropic))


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
    c_none, n_none = pr.placeholder_lobes(options, k)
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
    stratified subset and highlight pass (see the package doc) when the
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
    evals = np.zeros(t, np.int32)
    idx = np.flatnonzero(fit_mask)
    passes = None
    if idx.size:
        passes = _lobe_passes(samples, options, idx, k, iso, x_none, init, directions, neighbours)
        x[idx] = passes.x
        evals[idx] += passes.evals
    status = _statuses(samples, fit_mask, idx, None if passes is None else passes.converged)
    out = _all_direction_solution(samples, options, x, iso, fit_mask, passes, solve, status, evals)
    c, n = Batch.lobes(x) if k else (np.zeros((t, 0, 3)), np.zeros((t, 0)))
    return BatchedFit(out.rho_d, out.rho_s, c, n, x, out.rmse, out.cost, evals, status)


@dataclass
class _PassResult:
    """The lobe passes' outcome for the fitted texels (N of them): x
    (N, K, 4), converged (N,), evals (N,); the group sums of the highlight
    pass (or None) and the batch of the last pass."""

    x: np.ndarray
    converged: np.ndarray
    evals: np.ndarray
    grouped: GroupSums | None
    final: Batch


def _lobe_passes(samples: TileSamples, options: FitOptions, idx, k, iso, x_none, init, directions,
                 neighbours) -> _PassResult:
    """Screening, the first LM pass, the neighbour pass and the highlight
    pass of texels ``idx`` (see the package doc)."""
    t = samples.n_texels
    layout = pr.Layout(k, iso)
    batch, xtol1, grouped = _first_batch(samples, options, idx, k, layout, directions)
    cands, probe = _start_candidates(samples, options, idx, k, init)
    xt = screen(batch, cands, probe)[0]
    it1 = options.fast_iterations if grouped is None else min(options.fast_iterations, _FIRST_PASS_ITERATIONS)
    xt, f, ev, conv = lm(batch, xt, it1, xtol1)
    evals = ev + cands.shape[-3]
    if neighbours and samples.shape[0] * samples.shape[1] == t and t > 1:
        _neighbour_pass(samples, batch, idx, x_none, (xt, f, conv, evals), it1, xtol1)
    final = batch
    if grouped is not None:
        xt, f, ev2, conv, final = refine_on_highlights(samples, options, idx, xt, grouped, layout)
        evals = evals + ev2
    return _PassResult(xt, conv, evals, grouped, final)


def _first_batch(samples: TileSamples, options: FitOptions, idx, k, layout, directions):
    """The batch of the first pass of texels ``idx``, its tolerance, and the
    group sums of the highlight pass (None when every pass takes the given
    directions)."""
    grouped = None
    if directions == "auto" and samples.n_directions > options.fast_directions + options.fast_highlight_directions:
        grouped = GroupSums(samples, idx, direction_groups(samples, options.fast_directions))
    if grouped is None:
        dirs = directions if isinstance(directions, np.ndarray) else None
        return gathered_batch(samples, options, idx, dirs, k, layout), options.xtol_rel, None
    # exact samples stratified by mirror angle: the near-mirror bins are taken
    # whole, so a narrow lobe's peak is seen as it is (over a group it would
    # be smeared, and mislead the first pass)
    chosen, bins = stratified_directions(samples, options.fast_directions, options.seed)
    wbin = strata_weights(samples.valid[idx], bins, chosen, int(bins.max()) + 1)
    batch = gathered_batch(samples, options, idx, chosen, k, layout, wbin[:, bins[chosen]])
    return batch, max(options.xtol_rel, _SCREEN_PASS_XTOL), grouped


def _start_candidates(samples: TileSamples, options: FitOptions, idx, k, init):
    """The start candidates of texels ``idx`` ((S, K, 4) shared, or
    (N, S, K, 4) with ``init`` first) and the probe texels that screen
    shared ones first (None: every texel screens every candidate)."""
    cands = candidates(options, k)
    if init is not None:
        init = np.asarray(init, dtype=np.float64)
        init = init[idx] if init.ndim == 4 else np.broadcast_to(init, (idx.size,) + init.shape)
        cands = np.concatenate([init, np.broadcast_to(cands, (idx.size,) + cands.shape)], axis=1)
    probe = None
    if samples.shape[0] * samples.shape[1] == samples.n_texels and idx.size >= _PROBE_MIN:
        rows, cols = np.divmod(idx, samples.shape[1])
        probe = np.flatnonzero((rows % 2 == 0) & (cols % 2 == 0))
    return cands, probe


def _neighbour_pass(samples: TileSamples, batch: Batch, idx, x_none, state, iterations, xtol):
    """Offer each texel of ``idx`` its four neighbours' solutions; a texel
    that moves to one takes LM steps from it and keeps them where they
    lower its cost.  ``state`` = (x, cost, converged, evals) of the texels,
    updated in place (the cost is that of the first pass)."""
    xt, f, conv, evals = state
    t, k = samples.n_texels, xt.shape[1]
    full = np.broadcast_to(x_none, (t, k, 4)).copy()
    full[idx] = xt
    nb = neighbour_candidates(full, samples.shape)[idx, 1:]
    # a neighbour outside the fitted set offers the placeholder; harmless
    x2, f2, _ = screen(batch, nb)
    moved = (f2 < f) & np.any(x2 != xt, axis=(1, 2))  # the texel's own cost is the first pass's
    if np.any(moved):
        m = np.flatnonzero(moved)
        xm, fm, evm, convm = lm(batch.subset(m), x2[m], iterations, xtol)
        keep = fm < f[m]
        xt[m[keep]], conv[m[keep]] = xm[keep], convm[keep]
        evals[m] += evm + nb.shape[1]


def _statuses(samples: TileSamples, fit_mask, idx, converged):
    """Per texel the :class:`FitStatus` of the lobe passes (``converged``
    for texels ``idx``) or of the data (diffuse-only, black, no data)."""
    status = np.full(samples.n_texels, FitStatus.CONVERGED, np.int8)
    if idx.size:
        status[idx] = np.where(converged, FitStatus.CONVERGED, FitStatus.MAX_EVALS)
    has, live = samples.has_data, samples.live
    status[~fit_mask & live] = FitStatus.DIFFUSE_ONLY
    status[has & ~live] = FitStatus.BLACK
    status[~has] = FitStatus.NO_DATA
    return status


def _all_direction_solution(samples: TileSamples, options: FitOptions, x, iso, fit_mask, passes, solve, status,
                            evals) -> AlbedoSolution:
    """ρ, rmse and cost on every direction, after the all-direction steps
    where the grouped passes ran (``status`` and ``evals`` updated); the
    texels not fitted with lobes get ρ_d alone."""
    t, k = samples.n_texels, x.shape[1]
    grouped = None if passes is None else passes.grouped
    refine = options.fast_refine_iterations if (k and grouped is not None) else 0
    normal = None
    if refine:
        # the normal matrices of the grouped problem at x tell which texels the steps would move
        idx = np.flatnonzero(fit_mask)
        jtj = passes.final.step_system(x[idx])[0]
        normal = np.zeros((t,) + jtj.shape[1:])
        normal[idx] = jtj
    out = solve_albedos(samples, x, options, isotropic=iso, iterations=refine, texels=fit_mask, only=solve,
                        normal=normal, grouped=grouped)
    if refine:
        evals += out.evals
        # a texel whose subset passes converged but whose refinement on all
        # directions used its steps is reported as such
        status[fit_mask & ~out.converged & (status == FitStatus.CONVERGED)] = FitStatus.MAX_EVALS
    if k:
        out.rho_s[~fit_mask] = 0.0
        # diffuse-only texels: ρ_d alone (the column is dropped, not zeroed by NNLS)
        dif = np.flatnonzero(~fit_mask & samples.live & (True if solve is None else solve))
        if dif.size:
            d0 = solve_albedos(samples.take(texels=dif), np.zeros((dif.size, 0, 4)), options)
            out.rho_d[dif], out.rmse[dif], out.cost[dif] = d0.rho_d, d0.rmse, d0.cost
    return out
