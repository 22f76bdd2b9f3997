"""Choose a representation per material by measured error and size.

Candidates (each a family computed once at its largest size, every
smaller size scored in the same final pass):

* ``lafortune``: per-texel lobes (:func:`driver.fit_cube`), 4 + 3 + 3·K…
  floats per texel (ρ_d, ρ_s, C, n per lobe);
* ``factorized``: Σ_k s_k(x)·H_k(ω_i, ω_r), per channel (``rgb``: one basis
  shared by R, G, B) or after colour decorrelation (``luma-chroma``: a
  basis for luminance and a smaller one for the two colour differences);
* ``local``: texels clustered, one basis per cluster;
* ``hybrid``: lobes, then a luma-chroma basis of what they leave;
* ``guided``: a factorization of the data whose interpolation between
  directions is guided by lobes: value(ω) = g(ω) + Σ w·(s·H − g)(table),
  with g = ρ_d·D + ρ_s·G the texel's diffuse term and lobe shape and w
  the viewer's interpolation weights.  Only the shape (C, n) is stored:
  the amplitudes are the least-squares fit of D and G to the texel's own
  table s·H, so a guide costs its shape's floats (4 per lobe, 3
  isotropic, or about 1 when the shapes are shared per material).  At a
  measured direction it is exactly s·H (the factorization's error); in
  between, the analytic lobe carries the highlight that bilinear
  interpolation of a table cannot place (a mirror peak lies between the
  measured views of a held-out light).

Size is counted in floats per texel with the shared bases counted per
texel: coefficients (+ 1 cluster index) + lobe parameters + (floats of
every table H) / texels.  Error is the relative RMSE over the whole
material, ‖model − y‖ / ‖y‖ over valid values, on the fitted directions
and, with a hold-out, on the held-out ones (interpolated as the viewer
does).  The choice scores a candidate by its error over *every* measured
pair, fitted and held-out together (each held-out value predicted by a
representation that never saw it): the error a render at any measured
direction would show.  With a ``budget`` the least score among candidates
within it that represent the measured directions at least as well as the
plain truncated SVD within it (by Mallows' C_p, :func:`factorization_floor`;
scores within 1 % count as equal, and among them the least fitted error
with C_p's charge for the floats decides); with a
``tolerance`` the fewest floats among candidates whose score meets it;
with both, the fewest floats meeting the tolerance within the budget.

Each family is factorized once at its largest ranks; every rank below
(and, for the two colour groups of ``luma-chroma``, every split between
them) is scored in the same pass, so the choice sees the whole grid.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..reflectance import LafortuneParams
from ..reflectance.basis import MAX_RANK
from ..store.atomic import exclusive_lock
from ..store.cube import BtfCube, open_cube
from ..store.fit import FitResult, write_fit
from .factorize import FactorResult, factorize_cube, holdout_split, job_runner
from .options import FitOptions

__all__ = ["REPRESENTATIONS", "Candidate", "max_ranks", "rank_grid", "lobe_floats", "hybrid_lobe_floats", "hybrid_lobes", "guide_floats", "guide_lobes", "choose", "factorization_floor", "svd_floor", "allocate_cluster_ranks", "fit_representation", "choice_of",
           "other_representation"]

REPRESENTATIONS = ("lafortune", "factorized", "local", "hybrid", "guided", "auto")


def lobe_floats(n_lobes: int, channels: int = 3) -> int:
    """ρ_d and ρ_s per channel, C (3) and n per lobe; ρ_d alone without lobes."""
    return channels + (channels + 4 * n_lobes if n_lobes else 0)


def hybrid_lobe_floats(n_lobes: int) -> int:
    """A hybrid's lobes: one grey ρ_s, C (3) and n per lobe (the diffuse
    term and the colour are the basis's)."""
    return 1 + 4 * n_lobes if n_lobes else 0


#: guide variants of the guided family: name → (isotropic lobes, lobe shapes
#: shared by the texels of a material: the fast mode's k-means clusters per
#: tile, ``SHARED_GUIDE_CLUSTERS`` of them).  A guide stores only its lobe
#: shapes; its amplitudes (ρ_d, ρ_s per channel) are derived from the
#: texel's own table (:meth:`FactorResult.guide_amplitudes`)
GUIDES = {"per-texel": (False, False), "isotropic": (True, False), "shared": (False, True)}
SHARED_GUIDE_CLUSTERS = 4


def guide_floats(n_lobes: int, variant: str = "per-texel", *, shapes: int = 0, texels: int = 1) -> float:
    """A guided representation's lobe shapes per texel: C (3; 2 when
    isotropic, C_x = C_y) and n per lobe, or, shared, a shape index per
    texel and the ``shapes`` distinct (C, n) counted per texel.  The
    amplitudes cost nothing: they are derived from the table."""
    iso, shared = GUIDES[variant]
    if not n_lobes:
        return 0
    if shared:
        return 1 + shapes * 4 * n_lobes / max(texels, 1)
    return (3 if iso else 4) * n_lobes


def distinct_shapes(params: LafortuneParams) -> int:
    """How many distinct lobe shapes (C, n of every lobe) the texels use."""
    if params.n_lobes == 0:
        return 0
    c = np.asarray(params.lobe_c, np.float64)
    n = np.asarray(params.lobe_n, np.float64)
    rows = np.concatenate([c.reshape(c.shape[0], c.shape[1], -1), n], axis=-1).reshape(-1, c.shape[-2] * 4)
    return int(len(np.unique(rows, axis=0)))


def guide_lobes(params: LafortuneParams) -> LafortuneParams:
    """The lobe shapes that guide a factorization between directions (a
    lobe fit's C and n; the amplitudes are the table's)."""
    zero = np.zeros_like(np.asarray(params.rho_d, np.float64))
    return LafortuneParams(zero, zero.copy(), params.lobe_c, params.lobe_n)


def hybrid_lobes(params: LafortuneParams) -> LafortuneParams:
    """The lobes a hybrid keeps of a Lafortune fit: ρ_d = 0 and ρ_s grey
    (the mean of the channels).  The basis then represents the diffuse
    term, the colour and whatever the lobes miss, so the texel pays 1 + 4
    floats per lobe instead of 6 + 4."""
    grey = np.mean(np.asarray(params.rho_s, np.float64), axis=-1, keepdims=True)
    return LafortuneParams(np.zeros_like(params.rho_d), np.broadcast_to(grey, np.shape(params.rho_s)).copy(),
                           params.lobe_c, params.lobe_n)


@dataclass
class Candidate:
    """One representation and size, scored."""

    family: str
    colour: str = ""
    ranks: tuple = ()
    clusters: int = 1
    lobes: int = 0
    texel_floats: float = 0.0
    basis_floats: int = 0
    floats_per_texel: float = 0.0
    rel_fit: float = math.nan
    rel_hold: float = math.nan
    seconds: float = 0.0
    chosen: bool = False
    #: the score of the choice: error over fitted and held-out pairs together
    rel_all: float = math.nan
    #: errors against a noise-free truth (benchmarks only)
    truth_fit: float = math.nan
    truth_hold: float = math.nan
    #: the ranks of the factorization the candidate uses ((0, …) for lobes alone)
    grid_ranks: tuple = ()
    #: the guide variant of a guided candidate (:data:`GUIDES`)
    guide: str = ""
    #: peak resident memory of the process tree while its family ran (benchmarks)
    peak_rss: int = 0
    #: hybrids: how often lobes and basis were refitted to what the other leaves
    alternations: int = 0
    #: local bases with a size per cluster: one rank tuple per cluster (else empty)
    cluster_ranks: tuple = ()
    #: values per texel the candidate was fitted to (3 × fitted pairs; 0: unknown)
    values_per_texel: int = 0
    #: ranks per texel: the multiplier of the allocation (:func:`texel_ranks.ranks_at`; NaN: one rank)
    texel_lambda: float = math.nan

    @classmethod
    def from_dict(cls, d: dict) -> "Candidate":
        names = {f.name for f in dataclasses.fields(cls)}
        c = cls(**{k: v for k, v in d.items() if k in names})
        c.ranks, c.grid_ranks = tuple(c.ranks), tuple(c.grid_ranks)
        c.cluster_ranks = tuple(tuple(int(k) for k in r) for r in c.cluster_ranks)
        for k in ("rel_fit", "rel_hold", "rel_all", "truth_fit", "truth_hold", "texel_lambda"):
            if getattr(c, k) is None:
                setattr(c, k, math.nan)
        return c

    @property
    def label(self) -> str:
        parts = [self.family]
        if self.lobes:
            parts.append(f"{self.lobes} {self.guide + ' ' if self.guide else ''}lobe{'s' if self.lobes > 1 else ''}")
        if self.ranks:
            upto = "≤" if self.cluster_ranks or self.per_texel else ""
            parts.append(f"{self.colour} rank {upto}{'+'.join(map(str, self.ranks))}")
        if self.clusters > 1:
            parts.append(f"{self.clusters} clusters")
        if self.cluster_ranks:
            parts.append("ranks per cluster")
        if self.per_texel:
            parts.append("ranks per texel")
        if self.alternations:
            parts.append("alternated")
        return " ".join(parts)

    @property
    def per_texel(self) -> bool:
        """Whether each texel has its own ranks (:mod:`texel_ranks`)."""
        return bool(np.isfinite(self.texel_lambda))

    @property
    def rank_spec(self):
        """The ranks :class:`~btfkit.fitting.factorize.FactorResult` takes:
        one per group, or one row per cluster."""
        return np.asarray(self.cluster_ranks, np.int64) if self.cluster_ranks else tuple(self.grid_ranks)

    def score(self) -> float:
        """The error the choice uses: over fitted and held-out pairs together."""
        return self.rel_all if np.isfinite(self.rel_all) else self.rel_fit

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ranks"] = list(self.ranks)
        d["grid_ranks"] = list(self.grid_ranks)
        d["label"] = self.label
        return d


def max_ranks(colour: str, max_floats: float, texels: int, directions: int, *, lobe_fl: int = 0,
              clusters: int = 1) -> tuple:
    """The largest ranks per colour group worth computing for a size of
    ``max_floats`` per texel (the colour differences at most half of it),
    at most :data:`~btfkit.reflectance.basis.MAX_RANK` in all."""
    per = directions * clusters / texels
    room = max_floats - lobe_fl - (1 if clusters > 1 else 0)
    if colour == "rgb":
        return (min(MAX_RANK, max(1, int(room // (3 + per)))),)
    kc = min(MAX_RANK // 4, max(1, int((room / 2) // (2 + per))))  # the viewer draws k_Y + k_C ≤ MAX_RANK
    return (min(MAX_RANK - kc, max(1, int(room // (1 + per)))), kc)


def rank_grid(ranks: tuple) -> list[tuple]:
    """Every rank tuple up to ``ranks`` (each group from 1; the colour
    differences also from 0)."""
    if len(ranks) == 1:
        return [(k,) for k in range(1, ranks[0] + 1)]
    return [(ky, kc) for ky in range(1, ranks[0] + 1) for kc in range(0, ranks[1] + 1)]


def _floats(colour, ranks, clusters, lobe_fl, texels, directions) -> tuple[float, int]:
    groups = ((0, 1, 2),) if colour == "rgb" else ((0,), (1, 2))
    tf = lobe_fl + sum(len(g) * k for g, k in zip(groups, ranks)) + (1 if clusters > 1 else 0)
    bf = int(sum(ranks) * clusters * directions)
    return float(tf), bf


def _scored(fr: FactorResult, family, lobes, seconds, grid=None, guide: str = "", cap: float = math.inf,
            guide_fl: float | None = None) -> list[Candidate]:
    """Candidates of one factorization: every rank tuple of ``grid``
    (default :func:`rank_grid` of its ranks; the Lafortune family: rank 0)
    of at most ``cap`` floats per texel."""
    texels = fr.cluster.size
    D = len(fr.view_dirs) * len(fr.light_dirs)
    n_cl = int(fr.cluster.max()) + 1
    if family == "lafortune":
        grid = [tuple(0 for _ in fr.ranks)]
    out = []
    for ranks in grid or rank_grid(fr.ranks):
        if family == "lafortune":
            tf, bf, label_ranks, colour = float(lobe_floats(lobes)), 0, (), ""
        else:
            lobe_fl = guide_fl if guide_fl is not None else guide_floats(lobes, guide) if family == "guided" \
                else hybrid_lobe_floats(lobes)
            tf, bf = _floats(fr.colour, ranks, n_cl, lobe_fl, texels, D)
            label_ranks, colour = tuple(ranks), fr.colour
        c = Candidate(family, colour, label_ranks, n_cl, lobes, tf, bf, tf + bf / texels,
                      fr.rel_error(ranks, "fit"), fr.rel_error(ranks, "hold"), seconds, values_per_texel=3 * D)
        c.rel_all = _combined(fr, ranks)
        if fr.truth:
            c.truth_fit = fr.rel_error(ranks, "fit", True)
            c.truth_hold = fr.rel_error(ranks, "hold", True)
        c.grid_ranks = tuple(ranks)
        c.guide = guide
        if c.floats_per_texel <= cap + 1e-9 or family == "lafortune":
            out.append(c)
    return out


def allocate_cluster_ranks(fr: FactorResult, *, budget: float | None = None, tolerance: float | None = None,
                           lobe_fl: float = 0.0) -> np.ndarray | None:
    """Ranks per cluster (n_clusters, n_groups) of a local factorization.

    Each cluster's error at every rank is known from the final pass
    (:meth:`FactorResult.cluster_errors`), on fitted and held-out pairs, so
    the sizes are chosen from it without another read of the cube.
    ``tolerance``: every cluster the fewest floats whose relative error
    (fitted and held-out together) meets it, else its least error — then
    the material meets it too (the squared errors and norms add).
    ``budget`` (floats per texel): greedily, the rank step (one or two
    functions of one group of one cluster) of the largest error decrease
    per float, while the size stays within the budget; None when even the
    smallest sizes exceed it.  The first group (RGB or luminance) keeps at
    least one function per cluster.
    """
    n_cl, G = fr.n_clusters, len(fr.groups)
    sizes = [len(g) for g in fr.groups]
    kmax = [int(k) for k in fr.ranks]
    counts = np.bincount(fr.cluster.ravel(), minlength=n_cl).astype(np.float64)
    T = float(counts.sum())
    D = len(fr.view_dirs) * len(fr.light_dirs)
    err = [a + b for a, b in zip(fr.cluster_errors("fit"), fr.cluster_errors("hold"))]
    cost = np.array([[(counts[c] * sizes[g] + D) / T for g in range(G)] for c in range(n_cl)])
    lo = np.array([1] + [0] * (G - 1), np.int64)
    r = np.tile(lo, (n_cl, 1))
    if tolerance is not None:
        import itertools

        ss = np.bincount(fr.cluster.ravel(), weights=(fr.ss_fit + fr.ss_hold).ravel(), minlength=n_cl)
        grid = np.array(list(itertools.product(*[range(lo[g], kmax[g] + 1) for g in range(G)])), np.int64)
        for c in range(n_cl):
            e = sum(err[g][c, grid[:, g]] for g in range(G))
            fl = grid @ cost[c]
            ok = np.flatnonzero(e <= tolerance ** 2 * ss[c])
            pick = ok[np.lexsort((e[ok], fl[ok]))[0]] if ok.size else int(np.argmin(e))
            r[c] = grid[pick]
        return r
    floats = lobe_fl + (1.0 if n_cl > 1 else 0.0) + float((r * cost).sum())
    if budget is None or floats > budget + 1e-9:
        return None
    while True:
        best = None
        for c in range(n_cl):
            for g in range(G):
                for step in (1, 2):  # two at once: past a step that alone gains nothing
                    k = r[c, g] + step
                    dc = step * cost[c, g]
                    if k > kmax[g] or floats + dc > budget + 1e-9:
                        break
                    gain = (err[g][c, r[c, g]] - err[g][c, k]) / dc
                    if gain > 0 and (best is None or gain > best[0]):
                        best = (gain, c, g, step, dc)
        if best is None:
            return r
        _, c, g, step, dc = best
        r[c, g] += step
        floats += dc


#: the floats-per-texel ladder of sizes per cluster offered without a budget
CLUSTER_LADDER_STEP = 2.5


def _per_cluster(fr: FactorResult, seconds: float, cap: float, budget, tolerance) -> list[Candidate]:
    """Local candidates with a size per cluster: at the budget (without one,
    a ladder of sizes up to ``cap``) and, with a tolerance, the fewest
    floats per cluster meeting it."""
    if fr.n_clusters < 2:
        return []
    specs = []
    for b in ([budget] if budget is not None else
              list(np.arange(CLUSTER_LADDER_STEP, cap + 1e-9, CLUSTER_LADDER_STEP)) + [cap]):
        r = allocate_cluster_ranks(fr, budget=float(b))
        if r is not None:
            specs.append(r)
    if tolerance is not None:
        specs.append(allocate_cluster_ranks(fr, tolerance=tolerance))
    texels = fr.cluster.size
    D = len(fr.view_dirs) * len(fr.light_dirs)
    counts = np.bincount(fr.cluster.ravel(), minlength=fr.n_clusters)
    sizes = np.array([len(g) for g in fr.groups])
    out, seen = [], set()
    for r in specs:
        key = r.tobytes()
        if key in seen or len({tuple(row) for row in r}) == 1:  # the same size everywhere is a grid candidate
            continue
        seen.add(key)
        tf = 1.0 + float(counts @ (r @ sizes)) / texels
        bf = int(r.sum() * D)
        c = Candidate("local", fr.colour, tuple(int(k) for k in r.max(axis=0)), fr.n_clusters, 0, tf, bf,
                      tf + bf / texels, fr.rel_error(r, "fit"), fr.rel_error(r, "hold"), seconds,
                      values_per_texel=3 * D)
        c.rel_all = _combined(fr, r)
        if fr.truth:
            c.truth_fit = fr.rel_error(r, "fit", True)
            c.truth_hold = fr.rel_error(r, "hold", True)
        c.grid_ranks = c.ranks
        c.cluster_ranks = tuple(tuple(int(k) for k in row) for row in r)
        if c.floats_per_texel <= cap + 1e-9:
            out.append(c)
    return out


def _per_texel(fr: FactorResult, family: str, seconds: float, cap: float, budget, tolerance, *, lobes: int = 0,
               guide: str = "", guide_fl: float = 0.0) -> list[Candidate]:
    """Candidates of one basis with a rank per texel (:mod:`texel_ranks`):
    at the budget (without one, the ladder of sizes of the local
    candidates up to ``cap``) and, with a tolerance, the fewest floats
    meeting it;
    ``guide_fl`` floats per texel of a guide on top."""
    from .texel_ranks import TexelPath, allocate_texel_ranks

    if fr.n_clusters > 1:
        return []
    path = TexelPath(fr)  # the error curves read once, the λ path shared by every target
    room = (lambda b: None if b is None else b - guide_fl)
    specs = [path.allocate(budget=room(float(b))) for b in ([budget] if budget is not None else
             list(np.arange(CLUSTER_LADDER_STEP, cap + 1e-9, CLUSTER_LADDER_STEP)) + [cap])]
    if tolerance is not None:
        specs.append(allocate_texel_ranks(path, tolerance=tolerance, budget=room(budget)))
    texels = fr.cluster.size
    D = len(fr.view_dirs) * len(fr.light_dirs)
    out, seen = [], set()
    for a in specs:
        if a is None or not a.varies or (a.floats, a.error) in seen:  # one rank everywhere: a grid candidate
            continue
        seen.add((a.floats, a.error))
        maps = np.stack(a.maps)
        tf = a.texel_floats + guide_fl
        c = Candidate(family, fr.colour, a.caps, 1, lobes, tf, a.basis_floats, tf + a.basis_floats / texels,
                      fr.rel_error(maps, "fit"), fr.rel_error(maps, "hold"), seconds, values_per_texel=3 * D,
                      texel_lambda=a.lam)
        c.rel_all = _combined(fr, maps)
        if fr.truth:
            c.truth_fit = fr.rel_error(maps, "fit", True)
            c.truth_hold = fr.rel_error(maps, "hold", True)
        c.grid_ranks = a.caps
        c.guide = guide
        if c.floats_per_texel <= cap + 1e-9:
            out.append(c)
    return out


def _combined(fr: FactorResult, ranks) -> float:
    """Relative error over fitted and held-out pairs together."""
    ss = float(fr.ss_fit.sum() + fr.ss_hold.sum())
    e = float(fr.error(ranks, "fit").sum()) + (float(fr.error(ranks, "hold").sum()) if fr.split.n_holdout_pairs else 0)
    return math.sqrt(e / ss) if ss > 0 else 0.0


#: scores within this relative margin of the best count as equal: a hold-out
#: of a few directions does not resolve smaller differences
SCORE_MARGIN = 0.01


def fit_criterion(c: Candidate, noise: float) -> float:
    """Mallows' C_p of a candidate in relative terms (Mallows 1973,
    "Some comments on C_p", Technometrics 15): its squared error on the
    fitted directions plus 2·σ²·p/N, p the floats per texel (each texel's
    own and its share of the bases: every one fitted to the data), N the
    values per texel, σ² the relative noise variance.  A bigger model
    lowers the fitted error by about σ²·Δp/N by fitting the noise; C_p
    charges twice that, so it wins only where it fits the signal better.
    Without N (0), the fitted error alone."""
    if not c.values_per_texel:
        return c.rel_fit ** 2
    return c.rel_fit ** 2 + 2.0 * noise * c.floats_per_texel / c.values_per_texel


def choose(candidates: list[Candidate], *, tolerance: float | None = None, budget: float | None = None) -> Candidate:
    """The candidate picked by the rule of the module doc.

    Budget (or no target): among the candidates within the budget that
    pass :func:`factorization_floor` and whose score is within
    :data:`SCORE_MARGIN` of the least, the one of least
    :func:`fit_criterion` (the noise variance estimated by the least
    squared fitted error of all candidates: the largest models reach the
    noise), then the fewest floats.  Tolerance: the fewest floats whose
    score meets it (then the lower score); when none does, as without a
    target.
    """
    pool = [c for c in candidates if budget is None or c.floats_per_texel <= budget + 1e-9]
    if not pool:
        smallest = min(candidates, key=lambda c: c.floats_per_texel)
        raise ConfigError(f"no representation fits in {budget:g} floats per texel "
                          f"(the smallest, {smallest.label}, needs {smallest.floats_per_texel:.1f})")
    if tolerance is not None:
        ok = [c for c in pool if c.score() <= tolerance]
        if ok:
            return min(ok, key=lambda c: (c.floats_per_texel, c.score()))
    noise = min(c.rel_fit for c in candidates if np.isfinite(c.rel_fit)) ** 2
    pool = factorization_floor(pool, noise)
    best = min(c.score() for c in pool)
    near = [c for c in pool if c.score() <= best * (1 + SCORE_MARGIN) + 1e-300]
    return min(near, key=lambda c: (fit_criterion(c, noise), c.floats_per_texel))


def factorization_floor(pool: list[Candidate], noise: float) -> list[Candidate]:
    """The candidates of ``pool`` that represent the measured directions at
    least as well as the plain truncated SVD in it (family ``factorized``,
    one basis shared by R, G and B, one rank for all texels: what a lab
    stores a BTF as without further thought), by :func:`fit_criterion`:
    C_p estimates each one's error against the noise-free values, so a
    bigger model does not pass by fitting the noise.  Lobes, guides and
    clusters have to do at least that well on what was measured before
    their interpolation between directions may decide.  Without such a
    candidate in the pool, the pool."""
    floor = svd_floor(pool, noise)
    return pool if floor is None else [c for c in pool if fit_criterion(c, noise) <= floor]


def svd_floor(pool: list[Candidate], noise: float) -> float | None:
    """The least :func:`fit_criterion` of the plain truncated SVDs in
    ``pool`` (:func:`factorization_floor`); None without one."""
    plain = [fit_criterion(c, noise) for c in pool if c.family == "factorized" and c.colour == "rgb"
             and c.clusters <= 1 and not c.per_texel and np.isfinite(c.rel_fit)]
    return min(plain) if plain else None


@dataclass
class _Family:
    name: str
    fr: FactorResult
    params: LafortuneParams | None
    lobe_fit: FitResult | None
    candidates: list = field(default_factory=list)


def fit_representation(cube, out_path, *, representation: str = "auto", lobes: int = 1, colour: str | None = None,
                       ranks=None, clusters: int = 8, tolerance: float | None = None, budget: float | None = None,
                       holdout: float = 0.0, seed: int = 0, mode: str = "fast", workers: int | None = None,
                       scheduler=None, progress=None, report: bool = True, families=None, cap: float | None = None,
                       truth=None, monitor=None, alternate: bool = True) -> FitResult:
    """Fit ``cube`` with one representation or choose among them.

    Parameters
    ----------
    cube : BtfCube or path
        The BTF cube.
    out_path : path
        The fit folder written: the chosen representation, ``report.md``
        listing every candidate, ``candidates.png`` and ``maps.png``.
    representation : str
        One of :data:`REPRESENTATIONS` ("auto": every family).
    lobes : int
        Lobes of the ``lafortune`` fits, of hybrids and guides (0: none).
    colour : str, optional
        "rgb" or "luma-chroma" for the bases (default: both tried).
    ranks : tuple of int, optional
        A fixed rank per colour group instead of every size.
    clusters : int
        Texel clusters of ``local``.
    tolerance, budget : float, optional
        The choice: the fewest floats per texel whose relative RMSE meets
        ``tolerance``, or the best within ``budget`` floats per texel
        (module doc; without either, sizes up to 60 floats per texel).
    holdout : float
        Fraction of the views and of the lights held out of every fit.
    seed : int
        Seed of the hold-out, the clusterings and the subspaces.
    mode : str
        Mode of the lobe fits ("fast", "balanced", "accurate").
    workers : int, optional
        Local processes; ``scheduler`` a Dask client instead.
    progress : callable, optional
        ``progress(stage, done, total)``.
    report : bool
        Write ``report.md`` and its figures.
    families, cap, truth, monitor, alternate
        Benchmarks: the families tried; the largest size tried (default
        the budget, else 60); a noise-free cube the candidates are also
        scored against; ``monitor()`` a context manager with ``.peak``
        (bytes) around each family; hybrids alternate once.

    Returns
    -------
    FitResult
        The chosen representation as written; ``attrs["summary"]`` holds
        every candidate's sizes and errors.
    """
    t_start = time.perf_counter()
    if representation not in REPRESENTATIONS:
        raise ConfigError(f"representation {representation!r} is not one of {', '.join(REPRESENTATIONS)}")
    if not isinstance(cube, BtfCube):
        cube = open_cube(cube)
    if budget is not None and not budget > 0:
        raise ConfigError(f"--budget {budget}: must be a positive number of floats per texel")
    if tolerance is not None and not tolerance > 0:
        raise ConfigError(f"--tolerance {tolerance}: must be a positive relative RMSE")
    if representation in ("local", "auto") and int(clusters) < 2:
        raise ConfigError(f"--basis-clusters {clusters}: local bases need at least 2 texel clusters")
    out = Path(out_path)
    split = holdout_split(cube.n_views, cube.n_lights, holdout, seed)
    texels = cube.rows * cube.cols
    D = len(split.train_views) * len(split.train_lights)
    cap = cap if cap is not None else budget if budget is not None else 60.0
    say = progress or (lambda *a: None)
    with exclusive_lock(out, "fit"), job_runner(workers, scheduler) as run:  # one writer per fit folder
        common = dict(split=split, seed=seed, progress=progress, run=run, truth=None if truth is None else str(truth))
        return _fit_families(cube, out, representation, wanted_families=families, lobes=lobes, colour=colour,
                             ranks=ranks, clusters=clusters, tolerance=tolerance, budget=budget, holdout=holdout,
                             seed=seed, mode=mode, workers=workers, scheduler=scheduler, report=report,
                             split=split, texels=texels, D=D, cap=cap, say=say, common=common, t_start=t_start,
                             monitor=monitor, alternate=alternate)


def _fit_families(cube, out, representation, *, wanted_families, lobes, colour, ranks, clusters, tolerance, budget,
                  holdout, seed, mode, workers, scheduler, report, split, texels, D, cap, say, common, t_start,
                  monitor=None, alternate=True):
    if colour is not None and colour not in ("rgb", "luma-chroma"):
        raise ConfigError(f"--colour {colour!r} is not rgb or luma-chroma")
    wanted = _wanted_families(representation, wanted_families, split)
    fit = _Families(cube, out, lobes=lobes, colour=colour, ranks=ranks, clusters=clusters, tolerance=tolerance,
                    budget=budget, holdout=holdout, seed=seed, mode=mode, workers=workers, scheduler=scheduler,
                    texels=texels, D=D, cap=cap, say=say, common=common, alternate=alternate)
    fams = fit.run(wanted, monitor)
    everything = [c for f in fams for c in f.candidates]
    best = choose(everything, tolerance=tolerance, budget=budget)
    best.chosen = True
    fam = next(f for f in fams if best in f.candidates)
    result = _write(cube, out, fam, best, everything, split,
                    choice_of(representation, tolerance=tolerance, budget=budget, holdout=holdout, seed=seed,
                              mode=mode, lobes=lobes, clusters=clusters, colour=colour, ranks=ranks),
                    common, time.perf_counter() - t_start)
    if report:
        from .report import write_representation_report

        write_representation_report(out, result)
    return result


def choice_of(representation, *, tolerance, budget, holdout, seed, mode, lobes, clusters, colour, ranks) -> dict:
    """What a representation fit was asked for, as its folder records it (attrs ``choice``)."""
    return dict(representation=representation, tolerance=tolerance, budget=budget, holdout=holdout, seed=seed,
                mode=mode, lobes=lobes, clusters=clusters, colour=colour,
                ranks=None if ranks is None else [int(k) for k in ranks])


def other_representation(out, cube: BtfCube, choice: dict) -> str | None:
    """Why the fit at ``out`` is not this representation fit of ``cube``
    (another cube, other choices), or None when there is none or it is the
    same."""
    out = Path(out)
    if not (out / "params.zarr").exists():
        return None
    from ..errors import BtfkitError
    from ..store.fit import read_fit

    try:
        attrs = read_fit(out).attrs
    except BtfkitError:
        return "it is not a readable fit"
    if attrs.get("source") != str(cube.path):
        return f"made from another cube ({attrs.get('source')})"
    old = attrs.get("choice") or {}
    changed = [f"{k} {old.get(k)!r} → {v!r}" for k, v in choice.items() if old.get(k) != v]
    return ("made with other options (" + ", ".join(changed[:4]) + ")") if changed else None


def _wanted_families(representation, families, split) -> tuple:
    """The families a representation asks for (``families``: the
    benchmarks' own list)."""
    wanted = families or {"auto": ("lafortune", "factorized", "factorized-rgb", "local", "hybrid", "guided")}.get(
        representation, (representation,))
    if representation == "auto" and not split.n_holdout_pairs:
        # at the fitted directions a guided fit is its factorization, at a cost: without held-out
        # directions there is nothing to judge its guide by
        wanted = tuple(w for w in wanted if w != "guided")
    return tuple(wanted)


@dataclass
class _Families:
    """Every family of candidates one ``fit_representation`` call computes,
    each at its largest size (every smaller one scored in the same passes)."""

    cube: BtfCube
    out: Path
    lobes: int
    colour: str | None
    ranks: tuple | None
    clusters: int
    tolerance: float | None
    budget: float | None
    holdout: float
    seed: int
    mode: str
    workers: int | None
    scheduler: object
    texels: int
    D: int
    cap: float
    say: object
    common: dict
    alternate: bool = True
    lobe_fits: dict = field(default_factory=dict)  # (isotropic, shared) → (FitResult, seconds)
    guides: dict = field(default_factory=dict)  # variant → (lobes, FitResult, seconds, floats)

    def top(self, col, n_cl=1, lobe_fl=0):
        """(ranks to factorize at, grid of candidates or None for all)."""
        if self.ranks is not None:
            r = tuple(int(k) for k in self.ranks)
            need = 1 if col == "rgb" else 2
            if len(r) != need:
                raise ConfigError(f"--rank {','.join(map(str, r))}: colour {col} needs {need} rank(s)")
            return r, [r]
        return max_ranks(col, self.cap, self.texels, self.D, lobe_fl=lobe_fl, clusters=n_cl), None

    def run(self, wanted, monitor=None) -> list:
        fams: list[_Family] = []
        if {"lafortune", "hybrid", "guided"} & set(wanted):
            fams.append(self.lafortune("guided" in wanted, shared="hybrid" in wanted))
        if "guided" in wanted:
            self.make_guides()
        for name in wanted:
            mon = monitor() if monitor is not None else None
            if mon is not None:
                mon.__enter__()
            try:
                got = self.family(name, wanted)
            finally:
                if mon is not None:
                    mon.__exit__(None, None, None)
            for f in got:
                for c in f.candidates:
                    c.peak_rss = mon.peak if mon is not None else c.peak_rss
            fams += got
        return fams

    def lafortune(self, with_guides: bool, shared: bool = False) -> _Family:
        """The lobe fits (plain; with guides also isotropic and shared per
        material; ``shared``: the shapes shared per material, which hybrids
        use too) and the lafortune family."""
        from .driver import fit_cube

        cube, say = self.cube, self.say
        kinds = {(False, False)} | (set(GUIDES.values()) if with_guides else set())
        if shared and self.lobes:
            kinds.add((False, True))
        for iso, shared in sorted(kinds):
            tag = "lobes shared per material" if shared else "isotropic lobes" if iso else "lafortune lobes"
            say(tag, 0, 1)
            t0 = time.perf_counter()
            opts = FitOptions(n_lobes=self.lobes, cos_included=cube.cos_included, mode="fast" if shared else self.mode,
                              holdout=self.holdout, holdout_seed=self.seed, seed=self.seed, isotropic=iso,
                              clusters=SHARED_GUIDE_CLUSTERS if shared else 0)
            folder = self.out / ("lobes-shared" if shared else "lobes-iso" if iso else "lobes")
            fitted = fit_cube(cube, folder, opts, workers=self.workers, scheduler=self.scheduler, report=False,
                              progress=lambda done, total, tag=tag: say(tag, done, total))
            self.lobe_fits[(iso, shared)] = (fitted, time.perf_counter() - t0)
        lobe_fit, dt = self.lobe_fits[(False, False)]
        fr = factorize_cube(cube, colour="rgb", ranks=(0,), params=lobe_fit.params, **self.common)
        return _Family("lafortune", fr, lobe_fit.params, lobe_fit, _scored(fr, "lafortune", self.lobes, dt))

    def make_guides(self) -> None:
        for v, (iso, shared) in GUIDES.items():
            fitted, dt = self.lobe_fits[(iso, shared)]
            g = guide_lobes(fitted.params)
            fl = guide_floats(self.lobes, v, shapes=distinct_shapes(g) if shared else 0, texels=self.texels)
            self.guides[v] = (g, fitted, dt, fl)

    def family(self, name, wanted) -> list:
        """The families of ``name``: factorized (and the guided ones that share
        its factorization), local, hybrid (and its alternation)."""
        t0 = time.perf_counter()
        if name in ("factorized", "factorized-rgb", "guided"):
            if (name == "guided" and "factorized" in wanted) or (name == "factorized-rgb" and self.colour is not None):
                return []  # guided: scored with the factorized family's factorization
            return self.factorized(name, t0)
        if name == "local":
            col = self.colour or "luma-chroma"
            top_ranks, grid = self.top(col, self.clusters)
            fr = factorize_cube(self.cube, colour=col, ranks=top_ranks, clusters=self.clusters, **self.common)
            fam = _Family("local", fr, None, None, _scored(fr, "local", 0, time.perf_counter() - t0, grid, cap=self.cap))
            if self.ranks is None:
                fam.candidates += _per_cluster(fr, time.perf_counter() - t0, self.cap, self.budget, self.tolerance)
            return [fam]
        if name == "hybrid":
            return self.hybrid(t0)
        return []

    def factorized(self, name, t0) -> list:
        col = self.colour or ("rgb" if name == "factorized-rgb" else "luma-chroma")
        top_ranks, grid = self.top(col)
        use = {v: g for v, (g, *_rest) in self.guides.items()} if name != "factorized-rgb" else {}
        fr = factorize_cube(self.cube, colour=col, ranks=top_ranks, guides=use, **self.common)
        dt = time.perf_counter() - t0
        fams = []
        free = self.ranks is None  # sizes are chosen (not fixed by --rank): ranks per texel too
        if name != "guided":
            fam = _Family("factorized", fr, None, None, _scored(fr, "factorized", 0, dt, grid, cap=self.cap))
            if free:
                fam.candidates += _per_texel(fr, "factorized", dt, self.cap, self.budget, self.tolerance)
            fams.append(fam)
        for v, g in use.items():  # the same factorization, its interpolation guided by lobes
            _, fitted, guide_dt, fl = self.guides[v]
            top_g = self.top(col, 1, fl)[0] if self.ranks is None else top_ranks
            grid_g = grid or [r for r in rank_grid(top_ranks) if all(a <= b for a, b in zip(r, top_g))]
            fam = _Family("guided", fr.guided[v], g, fitted,
                          _scored(fr.guided[v], "guided", self.lobes, dt + guide_dt, grid_g, guide=v,
                                  cap=self.cap, guide_fl=fl))
            if free:
                fam.candidates += _per_texel(fr.guided[v], "guided", dt + guide_dt, self.cap, self.budget,
                                             self.tolerance, lobes=self.lobes, guide=v, guide_fl=fl)
            fams.append(fam)
        return fams

    def hybrid(self, t0) -> list:
        col = self.colour or "luma-chroma"
        top_ranks, grid = self.top(col, 1, hybrid_lobe_floats(self.lobes))
        lobe_fit = self.lobe_fits[(False, False)][0]
        kept = hybrid_lobes(lobe_fit.params)
        fr = factorize_cube(self.cube, colour=col, ranks=top_ranks, params=kept, **self.common)
        fams = [_Family("hybrid", fr, kept, lobe_fit,
                        _scored(fr, "hybrid", self.lobes, time.perf_counter() - t0, grid, cap=self.cap))]
        if (False, True) in self.lobe_fits:
            # the lobe shapes shared by the texels of a material, one grey ρ_s per texel: a lobe per
            # material region costs ~2 floats per texel, and the basis holds what the shapes miss
            t1 = time.perf_counter()
            shared_fit, shared_dt = self.lobe_fits[(False, True)]
            kept_s = hybrid_lobes(shared_fit.params)
            fl = 1 + guide_floats(self.lobes, "shared", shapes=distinct_shapes(kept_s), texels=self.texels)
            top_s, grid_s = self.top(col, 1, fl)
            fr_s = factorize_cube(self.cube, colour=col, ranks=top_s, params=kept_s, **self.common)
            fams.append(_Family("hybrid", fr_s, kept_s, shared_fit,
                                _scored(fr_s, "hybrid", self.lobes, time.perf_counter() - t1 + shared_dt, grid_s,
                                        guide="shared", cap=self.cap, guide_fl=fl)))
        if self.lobes and self.alternate:
            # alternate once: the lobes refitted to what the basis leaves, the basis to what they leave
            self.say("hybrid: lobes refitted to what the basis leaves", 0, 1)
            lf2, kept2, fr2 = _alternate(self.cube, self.out, fr, top_ranks, col, self.lobes, self.mode, self.holdout,
                                         self.seed, self.workers, self.scheduler, self.common, self.say)
            fam = _Family("hybrid", fr2, kept2, lf2)
            for c in _scored(fr2, "hybrid", self.lobes, time.perf_counter() - t0, grid, cap=self.cap):
                c.alternations = 1
                fam.candidates.append(c)
            fams.append(fam)
        return fams


def _alternate(cube, out, fr, top_ranks, col, lobes, mode, holdout, seed, workers, scheduler, common, say):
    """One alternation of a hybrid: lobes refitted to the data less the
    basis (at its largest ranks), then the basis refitted to the data less
    those lobes.  Returns (lobe fit, the lobes kept, factorization)."""
    from .driver import fit_cube

    R, C = cube.rows, cube.cols
    zero = LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), np.zeros((R, C, 0, 3)), np.zeros((R, C, 0)))
    tmp = out / "hybrid-basis"
    write_fit(tmp, FitResult(zero, np.zeros((R, C)), np.zeros((R, C)),
                             {"cos_included": cube.cos_included, "pitch_m": 0.0, "model": "factorized"},
                             basis=fr.term(top_ranks)))
    opts = FitOptions(n_lobes=lobes, cos_included=cube.cos_included, mode=mode, holdout=holdout, holdout_seed=seed,
                      seed=seed, subtract_basis=str(tmp))
    lf2 = fit_cube(cube, out / "lobes-alt", opts, workers=workers, scheduler=scheduler, report=False,
                   progress=lambda done, total: say("hybrid: lobes refitted to what the basis leaves", done, total))
    kept2 = hybrid_lobes(lf2.params)
    fr2 = factorize_cube(cube, colour=col, ranks=top_ranks, params=kept2, **common)
    return lf2, kept2, fr2


def _write(cube, out, fam: _Family, best: Candidate, everything, split, choice, common, elapsed) -> FitResult:
    R, C = cube.rows, cube.cols
    fr = fam.fr
    ranks = best.rank_spec
    if best.per_texel:
        from .texel_ranks import ranks_at

        ranks = np.stack(ranks_at(fr, best.texel_lambda).maps)
    term = None
    if best.ranks:
        if fr.partial and (best.cluster_ranks or best.per_texel or tuple(ranks) != tuple(fr.ranks)):
            fr = _refit(cube, fr, best, fam, common, ranks)  # masked texels: their own least squares at these ranks
        term = fr.term(ranks)
    err = fr.error(ranks, "fit")
    n = np.maximum(fr.n_fit, 1)
    rmse = np.sqrt(err / n)
    rel = np.where(fr.ss_fit > 0, np.sqrt(err / np.where(fr.ss_fit > 0, fr.ss_fit, 1.0)), 0.0)
    if fam.params is not None:
        params = fam.params
        if fam.name == "guided" and fr.guide_ainv is not None:  # the amplitudes the table gives, for the viewer
            params = LafortuneParams(*fr.guide_amplitudes(ranks), params.lobe_c, params.lobe_n)
        maps = dict(fam.lobe_fit.maps)
    else:
        params = LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), np.zeros((R, C, 0, 3)), np.zeros((R, C, 0)))
        maps = {"n_lobes": np.zeros((R, C), np.int8)}
    model = best.family
    hold_rel = None
    if split.n_holdout_pairs:
        e = fr.error(ranks, "hold")
        hold_rel = np.where(fr.ss_hold > 0, np.sqrt(e / np.where(fr.ss_hold > 0, fr.ss_hold, 1.0)), 0.0)
    summary = {
        "median_rel_rmse": float(np.median(rel)),
        "mean_rel_rmse": float(np.mean(rel)),
        "max_rel_rmse": float(np.max(rel)),
        "rel_rmse": best.rel_fit,
        "rel_rmse_holdout": best.rel_hold,
        "median_rel_rmse_holdout": float(np.median(hold_rel)) if hold_rel is not None else math.nan,
        "floats_per_texel": best.floats_per_texel,
        "texels": int(R * C),
        "chosen": best.label,
        "candidates": [c.to_dict() for c in everything],
        "holdout_views": [int(v) for v in np.setdiff1d(np.arange(cube.n_views), split.views)],
        "holdout_lights": [int(v) for v in np.setdiff1d(np.arange(cube.n_lights), split.lights)],
        "residual_rank": 0 if term is None else term.rank,
        "chosen_models": {},
        "seconds": float(elapsed),
    }
    attrs = {
        "cos_included": cube.cos_included,
        "pitch_m": float(cube.attrs.get("pitch_m", 0.0)),
        "working_space": cube.attrs.get("working_space", "sRGB"),
        "model": model,
        "representation": best.label,
        "guide": best.guide,
        "mode": choice["mode"] if fam.params is not None else "svd",
        "solver": "randomized-subspace-svd" if term is not None else "lafortune",
        "criterion": (f"tolerance {choice['tolerance']:g}" if choice["tolerance"] is not None else
                      f"budget {choice['budget']:g}" if choice["budget"] is not None else "fixed"),
        "choice": choice,
        "source": str(cube.path),
        "summary": summary,
    }
    extra = {k: v for k, v in maps.items() if k in ("n_lobes", "isotropic", "status", "criterion", "n_valid")}
    result = FitResult(params, rmse, rel, attrs, extra, basis=term)
    write_fit(out, result)
    import shutil

    for name in ("lobes", "lobes-iso", "lobes-shared", "lobes-alt", "hybrid-basis"):  # kept in the result now
        shutil.rmtree(out / name, ignore_errors=True)
    return result


def _refit(cube, fr: FactorResult, best: Candidate, fam: _Family, common, ranks=None) -> FactorResult:
    """The coefficients of a smaller size than the family's largest: one
    more pass on the same bases (least squares on masked texels)."""
    from .factorize import rescore

    return rescore(cube, fr, best.grid_ranks, cluster_ranks=best.cluster_ranks or None, lobes=fam.params,
                   guided=fam.name == "guided", run=common["run"], progress=common.get("progress"),
                   texel_ranks=list(ranks) if best.per_texel else None)
