"""Model selection: how many lobes, isotropic or not, what residual rank.

Candidates form a ladder of nested models — 0 lobes; 1 lobe isotropic
(C_x = C_y), 1 anisotropic; 2 …; 3 … — and each texel climbs it while the
criterion improves:

* ``"bic"``: Schwarz's Bayesian information criterion for Gaussian errors
  with the variance profiled out (Schwarz, "Estimating the dimension of a
  model", Ann. Stat. 6, 1978):

      BIC = N·ln(RSS/N) + p·ln N,

  N the texel's valid values (samples × channels), RSS the weighted
  residual sum of squares (weights relative, scale-free), p the model's
  free parameters (:func:`problem.n_parameters`).  RSS/N is floored
  at (``REL_FLOOR``·rms y)²: below that a cube stored in float32 (relative
  rounding 6·10⁻⁸) and a solver at its tolerance cannot tell two models
  apart, so noise-free data selects the simplest exact model.
* ``"tolerance"``: the first model on the ladder whose relative RMSE is at
  most the user's tolerance (else the one of least error).

A texel stops climbing at the first level where no candidate improves on
its best (BIC), or once a model meets the tolerance.

The residual rank k is chosen the same way over the whole cube (H is
shared): BIC with N all values and p = k·(D + rows of the residual matrix),
or the smallest k meeting the tolerance.
"""

from __future__ import annotations

import numpy as np

from . import problem as pr
from .options import FitOptions

__all__ = ["REL_FLOOR", "ladder", "bic", "texel_criterion", "choose_residual_rank"]

#: relative rms error below which models count as exact (see module doc)
REL_FLOOR = 1e-6


def ladder(options: FitOptions) -> list[list[tuple[int, bool]]]:
    """Levels of (n_lobes, isotropic) candidates, simplest first.

    Without ``options.select`` a single level with the fixed structure.
    """
    if options.select is None:
        return [[(options.n_lobes, not options.aniso)]]
    isos = {True: [True], False: [False], None: [True, False]}[options.isotropic]
    levels = [[(0, True)]]
    for k in range(1, options.n_lobes + 1):
        levels.append([(k, iso) for iso in isos])
    return levels


def bic(cost, n_obs, n_params):
    """N·ln(max(RSS/N, REL_FLOOR²)) + p·ln N (costs are in units where the
    texel's values have weighted rms 1, so the floor is relative)."""
    n_obs = np.maximum(np.asarray(n_obs, dtype=np.float64), 1.0)
    ms = np.maximum(np.asarray(cost, dtype=np.float64) / n_obs, REL_FLOOR**2)
    return n_obs * np.log(ms) + n_params * np.log(n_obs)


def texel_criterion(options: FitOptions, cost, n_obs, rel_rmse, n_lobes, isotropic, n_channels):
    """The value the ladder minimises, per texel (lower is better).

    "tolerance" ranks a model meeting the tolerance by its place on the
    ladder (it is taken as soon as met); others by their error.
    """
    if options.select == "tolerance":
        return np.where(rel_rmse <= options.tolerance, -1.0, rel_rmse)
    return bic(cost, n_obs, pr.n_parameters(n_lobes, n_channels, isotropic))


def choose_residual_rank(options: FitOptions, singular_values, rss0, n_values, n_rows, n_directions,
                         rms_values) -> int:
    """Residual rank from the singular values of the residual matrix.

    RSS_k = RSS_0 − Σ_{i≤k} σ_i² (Eckart–Young); BIC over all values with
    p = k·(n_directions + n_rows), or the smallest k with
    √(RSS_k/N)/rms ≤ tolerance.  A fixed ``options.residual_rank`` wins.
    """
    if options.residual_rank is not None:
        return int(min(options.residual_rank, len(singular_values)))
    kmax = int(min(options.residual_max_rank, len(singular_values)))
    rss = rss0 - np.concatenate([[0.0], np.cumsum(np.asarray(singular_values[:kmax]) ** 2)])
    rss = np.maximum(rss, 0.0)
    n = max(float(n_values), 1.0)
    if options.select == "tolerance":
        rel = np.sqrt(rss / n) / max(rms_values, 1e-300)
        ok = np.flatnonzero(rel <= options.tolerance)
        return int(ok[0]) if ok.size else kmax
    floor = (REL_FLOOR * rms_values) ** 2
    crit = n * np.log(np.maximum(rss / n, floor) + 1e-300) + np.arange(kmax + 1) * (n_directions + n_rows) * np.log(n)
    return int(np.argmin(crit))
