"""Ranks per texel: one basis, each texel as many of its functions as it needs.

A factorization's final pass knows every texel's squared error at every
rank of every colour group (:attr:`FactorResult.err_fit`, ``err_hold``),
so how many coefficients each texel keeps is chosen without another read
of the cube.  A texel of black plastic needs fewer functions than one of
polished gold; a material keeps one basis and spends its floats where they
lower the error most.

The allocation is the Lagrangian one of rate–distortion theory (Everett,
"Generalized Lagrange multiplier method", Operations Research 11, 1963;
Shoham & Gersho, IEEE Trans. ASSP 36, 1988): for a multiplier λ every
texel t of group g keeps the rank k minimising e_g(k, t) + λ·n_g·k (n_g
coefficients per function), and the group keeps the number of basis
functions K_g minimising Σ_t min_{k≤K_g}(e_g(k, t) + λ·n_g·k) + λ·D·K_g
(each function is D floats of table).  The groups are independent for a
given λ (the colour transform is orthonormal: their errors add), and the
error falls and the size grows as λ falls, so the λ that meets a
tolerance (total error ≤ T²·Σy²) or a budget (floats per texel ≤ F) is
found by bisection.  Every solution is on the lower convex hull of error
against floats, so none of the same size has less error.

Size: each texel's own coefficients, one index of its ranks (as a local
fit's cluster index), and the tables of the functions kept, counted per
texel.  The errors are those of the choice's score: fitted and held-out
pairs together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .factorize import FactorResult

__all__ = ["TexelRanks", "allocate_texel_ranks", "ranks_at"]

#: bisection steps on log λ (10⁻¹⁶ to 1 of Σy²: a step of 10⁻¹³ in log λ, far finer than a float per texel)
BISECTION_STEPS = 48


@dataclass
class TexelRanks:
    """The ranks of every texel at one λ."""

    lam: float
    #: per group, the rank of every texel (rows, cols)
    maps: list
    #: per group, the basis functions kept
    caps: tuple
    #: floats per texel: own coefficients + 1 index + the kept tables per texel
    floats: float
    #: own floats per texel (coefficients + the index) and the tables' floats
    texel_floats: float
    basis_floats: int
    #: squared error summed over the material (fitted and held-out pairs)
    error: float

    @property
    def varies(self) -> bool:
        """Whether the texels' ranks differ (else it is a plain rank)."""
        return any(int(m.min()) != int(m.max()) for m in self.maps)


def _errors(fr: FactorResult) -> list:
    """Per group (K + 1, T): fitted plus held-out squared errors."""
    return [(a + b).reshape(a.shape[0], -1) for a, b in zip(fr.err_fit, fr.err_hold)]


def ranks_at(fr: FactorResult, lam: float) -> TexelRanks:
    """The allocation of multiplier ``lam`` (module doc).  The first group
    (RGB or luminance) keeps at least one function per texel."""
    errs = _errors(fr)
    R, C = fr.cluster.shape
    T = R * C
    D = len(fr.view_dirs) * len(fr.light_dirs)
    maps, caps, coef, error = [], [], 0.0, 0.0
    for g, (e, grp) in enumerate(zip(errs, fr.groups)):
        n = len(grp)
        K = e.shape[0] - 1
        lo = 1 if g == 0 else 0
        vals = e + lam * n * np.arange(K + 1)[:, None]
        vals[:lo] = np.inf
        best = np.minimum.accumulate(vals, axis=0)  # (K + 1, T): the least with at most K' functions
        obj = best.sum(axis=1) + lam * D * np.arange(K + 1)
        obj[:lo] = np.inf
        cap = int(np.argmin(obj))
        k = np.argmin(vals[:cap + 1], axis=0)
        maps.append(k.reshape(R, C).astype(np.int64))
        caps.append(cap)
        coef += n * float(k.sum())
        error += float(e[k, np.arange(T)].sum())
    texel_floats = coef / T + 1.0
    basis_floats = int(sum(caps) * D)
    return TexelRanks(float(lam), maps, tuple(caps), texel_floats + basis_floats / T, texel_floats, basis_floats,
                      error)


def allocate_texel_ranks(fr: FactorResult, *, budget: float | None = None,
                         tolerance: float | None = None) -> TexelRanks | None:
    """The texels' ranks of the largest λ meeting ``tolerance`` (relative
    RMSE over fitted and held-out pairs) within ``budget`` floats per
    texel, or of the smallest λ within ``budget`` alone; None when even
    the largest ranks miss the tolerance or the smallest exceed the
    budget."""
    ss = float(fr.ss_fit.sum() + fr.ss_hold.sum())
    if ss <= 0 or (budget is None and tolerance is None):
        return None
    lo, hi = math.log(ss * 1e-16), math.log(ss)

    def ok(r: TexelRanks) -> bool:
        return (budget is None or r.floats <= budget + 1e-9) and \
            (tolerance is None or r.error <= tolerance ** 2 * ss)

    if tolerance is not None:  # the error grows with λ: the largest λ meeting it is the smallest model
        if not ok(ranks_at(fr, math.exp(lo))):
            return None
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(ranks_at(fr, math.exp(mid))) else (lo, mid)
        return ranks_at(fr, math.exp(lo))
    if not ok(ranks_at(fr, math.exp(hi))):  # the size falls with λ: the smallest λ within the budget
        return None
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(ranks_at(fr, math.exp(mid))) else (mid, hi)
    return ranks_at(fr, math.exp(hi))
