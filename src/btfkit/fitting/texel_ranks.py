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

__all__ = ["TexelRanks", "TexelPath", "allocate_texel_ranks", "ranks_at"]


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


class TexelPath:
    """The allocations of one factorization along λ: its error curves held
    once (per group (K + 1, T), fitted plus held-out), the path sampled on
    a geometric grid of λ, and each target found by bisection between the
    two grid points around it."""

    #: grid points of λ over 10⁻¹⁶ … 1 of Σy² (a factor 2.2 apart), and bisection steps between two of them
    GRID = 48
    REFINE = 14

    def __init__(self, fr: FactorResult):
        self.errs = [np.ascontiguousarray((a + b).reshape(a.shape[0], -1)) for a, b in zip(fr.err_fit, fr.err_hold)]
        self.sizes = [len(g) for g in fr.groups]
        self.shape = fr.cluster.shape
        self.D = len(fr.view_dirs) * len(fr.light_dirs)
        self.ss = float(fr.ss_fit.sum() + fr.ss_hold.sum())
        self._grid: list | None = None
        self._buf = [np.empty_like(e) for e in self.errs]

    def at(self, lam: float) -> TexelRanks:
        """The allocation of multiplier ``lam`` (module doc).  The first group
        (RGB or luminance) keeps at least one function per texel."""
        R, C = self.shape
        T = R * C
        maps, caps, coef, error = [], [], 0.0, 0.0
        for g, (e, n) in enumerate(zip(self.errs, self.sizes)):
            K = e.shape[0] - 1
            lo = 1 if g == 0 else 0
            vals = np.add(e, (lam * n) * np.arange(K + 1)[:, None], out=self._buf[g])
            vals[:lo] = np.inf
            # the least with at most K' functions, per K' and summed over the texels
            obj = np.minimum.accumulate(vals, axis=0).sum(axis=1) + lam * self.D * np.arange(K + 1)
            obj[:lo] = np.inf
            cap = int(np.argmin(obj))
            k = np.argmin(vals[:cap + 1], axis=0)
            maps.append(k.reshape(R, C).astype(np.int64))
            caps.append(cap)
            coef += n * float(k.sum())
            error += float(np.take_along_axis(e, k[None], axis=0).sum())
        texel_floats = coef / T + 1.0
        basis_floats = int(sum(caps) * self.D)
        return TexelRanks(float(lam), maps, tuple(caps), texel_floats + basis_floats / T, texel_floats,
                          basis_floats, error)

    def grid(self) -> list:
        """(log λ, allocation) at the grid points, λ rising (size falling)."""
        if self._grid is None:
            logs = np.linspace(math.log(self.ss * 1e-16), math.log(self.ss), self.GRID)
            self._grid = [(float(x), self.at(math.exp(x))) for x in logs]
        return self._grid

    def _edge(self, ok, largest: bool) -> TexelRanks | None:
        """The allocation at the edge of the λ over which ``ok`` holds: the
        largest λ when ok holds below some λ and fails above it
        (``largest``), else the smallest, ok failing below and holding
        above; None when it holds nowhere on the grid."""
        pts = self.grid()
        inside = [j for j, (_, a) in enumerate(pts) if ok(a)]
        if not inside:
            return None
        i = max(inside) if largest else min(inside)
        j = i + 1 if largest else i - 1
        if not 0 <= j < len(pts):
            return pts[i][1]
        ok_x, out_x, best = pts[i][0], pts[j][0], pts[i][1]
        for _ in range(self.REFINE):
            mid = 0.5 * (ok_x + out_x)
            a = self.at(math.exp(mid))
            if ok(a):
                ok_x, best = mid, a
            else:
                out_x = mid
        return best

    def allocate(self, *, budget: float | None = None, tolerance: float | None = None) -> TexelRanks | None:
        """See :func:`allocate_texel_ranks`."""
        if self.ss <= 0 or (budget is None and tolerance is None):
            return None
        within = (lambda a: budget is None or a.floats <= budget + 1e-9)
        if tolerance is not None:  # the error grows with λ: the largest λ meeting it is the smallest model
            return self._edge(lambda a: within(a) and a.error <= tolerance ** 2 * self.ss, largest=True)
        return self._edge(within, largest=False)  # the size falls with λ: the smallest λ within the budget


def ranks_at(fr: FactorResult, lam: float) -> TexelRanks:
    """The allocation of multiplier ``lam`` (:meth:`TexelPath.at`)."""
    return TexelPath(fr).at(lam)


def allocate_texel_ranks(fr: FactorResult | TexelPath, *, budget: float | None = None,
                         tolerance: float | None = None) -> TexelRanks | None:
    """The texels' ranks of the largest λ meeting ``tolerance`` (relative
    RMSE over fitted and held-out pairs) within ``budget`` floats per
    texel, or of the smallest λ within ``budget`` alone; None when even
    the largest ranks miss the tolerance or the smallest exceed the
    budget.  ``fr``: a factorization, or its :class:`TexelPath` to share
    the path between several targets."""
    path = fr if isinstance(fr, TexelPath) else TexelPath(fr)
    return path.allocate(budget=budget, tolerance=tolerance)
