"""Choose a representation per material by measured error and size.

Candidates (each a family computed once at its largest size, every
smaller size scored in the same final pass):

* ``lafortune``: per-texel lobes (:func:`driver.fit_cube`), 4 + 3 + 3·K…
  floats per texel (ρ_d, ρ_s, C, n per lobe);
* ``factorized``: Σ_k s_k(x)·H_k(ω_i, ω_r), per channel (``rgb``: one basis
  shared by R, G, B) or after colour decorrelation (``luma-chroma``: a
  basis for luminance and a smaller one for the two colour differences);
* ``local``: texels clustered, one basis per cluster;
* ``hybrid``: lobes, then a luma-chroma basis of what they leave.

Size is counted in floats per texel with the shared bases counted per
texel: coefficients (+ 1 cluster index) + lobe parameters + (floats of
every table H) / texels.  Error is the relative RMSE over the whole
material, ‖model − y‖ / ‖y‖ over valid values, on the fitted directions
and, with a hold-out, on the held-out ones (interpolated as the viewer
does).  The choice: with a ``budget`` the least error (held-out when there
is a hold-out, else fitted) among candidates within it; with a
``tolerance`` the fewest floats among candidates meeting it (on the same
error); with both, the fewest floats meeting the tolerance within the
budget.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..reflectance import LafortuneParams
from ..store.cube import BtfCube, open_cube
from ..store.fit import FitResult, write_fit
from .factorize import FactorResult, factorize_cube, holdout_split, job_runner, mean_directions
from .options import FitOptions

__all__ = ["REPRESENTATIONS", "Candidate", "candidate_ladder", "lobe_floats", "choose", "fit_representation"]

REPRESENTATIONS = ("lafortune", "factorized", "local", "hybrid", "auto")


def lobe_floats(n_lobes: int, channels: int = 3) -> int:
    """ρ_d and ρ_s per channel, C (3) and n per lobe; ρ_d alone without lobes."""
    return channels + (channels + 4 * n_lobes if n_lobes else 0)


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
    #: errors against a noise-free truth (benchmarks only)
    truth_fit: float = math.nan
    truth_hold: float = math.nan

    @property
    def label(self) -> str:
        parts = [self.family]
        if self.lobes:
            parts.append(f"{self.lobes} lobe{'s' if self.lobes > 1 else ''}")
        if self.ranks:
            parts.append(f"{self.colour} rank {'+'.join(map(str, self.ranks))}")
        if self.clusters > 1:
            parts.append(f"{self.clusters} clusters")
        return " ".join(parts)

    def score(self) -> float:
        """The error the choice uses: held-out when measured, else fitted."""
        return self.rel_hold if np.isfinite(self.rel_hold) else self.rel_fit

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ranks"] = list(self.ranks)
        d["label"] = self.label
        return d


def candidate_ladder(colour: str, max_floats: float, texels: int, directions: int, *, lobes: int = 0,
                     clusters: int = 1) -> list[tuple]:
    """Rank tuples whose size reaches up to ``max_floats`` per texel, small
    to large: rgb k = 1, 2, …; luma-chroma (k_Y, k_C) with k_C ≈ k_Y / 4
    (colour differences vary less with direction), hybrids likewise."""
    per_comp = directions * clusters / texels
    base = lobe_floats(lobes) + (1 if clusters > 1 else 0)
    out = []
    for k in range(1, directions + 1):
        if colour == "rgb":
            ranks = (k,)
            floats = base + 3 * k + k * per_comp
        else:
            kc = max(1, int(round(k / 4)))
            ranks = (k, kc)
            floats = base + k + 2 * kc + (k + kc) * per_comp
        if floats > max_floats and out:
            break
        out.append(ranks)
        if floats > max_floats:
            break
    return out


def _floats(colour, ranks, clusters, lobes, texels, directions) -> tuple[float, int]:
    groups = ((0, 1, 2),) if colour == "rgb" else ((0,), (1, 2))
    tf = lobe_floats(lobes) + sum(len(g) * k for g, k in zip(groups, ranks)) + (1 if clusters > 1 else 0)
    bf = int(sum(ranks) * clusters * directions)
    return float(tf), bf


def _scored(fr: FactorResult, family, lobes, seconds) -> list[Candidate]:
    texels = fr.cluster.size
    D = len(fr.view_dirs) * len(fr.light_dirs)
    out = []
    ss_fit, ss_hold = float(fr.ss_fit.sum()), float(fr.ss_hold.sum())
    n_cl = int(fr.cluster.max()) + 1
    for i, ranks in enumerate(fr.candidates):
        if family == "lafortune":
            tf, bf = float(lobe_floats(lobes)), 0
            ranks = ()
        else:
            tf, bf = _floats(fr.colour, ranks, n_cl, lobes, texels, D)
        c = Candidate(family, fr.colour if ranks else "", tuple(ranks), n_cl, lobes, tf, bf, tf + bf / texels,
                      math.sqrt(float(fr.err_fit[i].sum()) / ss_fit) if ss_fit > 0 else 0.0,
                      math.sqrt(float(fr.err_hold[i].sum()) / ss_hold) if ss_hold > 0 else math.nan, seconds)
        if fr.truth:
            tf_ss, th_ss = float(fr.truth["ss_fit"].sum()), float(fr.truth["ss_hold"].sum())
            c.truth_fit = math.sqrt(float(fr.truth["err_fit"][i].sum()) / tf_ss) if tf_ss > 0 else 0.0
            c.truth_hold = math.sqrt(float(fr.truth["err_hold"][i].sum()) / th_ss) if th_ss > 0 else math.nan
        out.append(c)
    return out


def choose(candidates: list[Candidate], *, tolerance: float | None = None, budget: float | None = None) -> Candidate:
    """The candidate picked by the rule of the module doc (ties: fewer floats)."""
    pool = [c for c in candidates if budget is None or c.floats_per_texel <= budget + 1e-9]
    if not pool:
        smallest = min(candidates, key=lambda c: c.floats_per_texel)
        raise ConfigError(f"no representation fits in {budget:g} floats per texel "
                          f"(the smallest, {smallest.label}, needs {smallest.floats_per_texel:.1f})")
    if tolerance is not None:
        ok = [c for c in pool if c.score() <= tolerance]
        if ok:
            return min(ok, key=lambda c: (c.floats_per_texel, c.score()))
    return min(pool, key=lambda c: (c.score(), c.floats_per_texel))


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
                       scheduler=None, progress=None, report: bool = True, families=None) -> FitResult:
    """Fit ``cube`` with one representation or choose among them.

    representation: one of :data:`REPRESENTATIONS` ("auto": every family);
    ranks: a fixed rank tuple (one per colour group) instead of a ladder;
    clusters: texel clusters of ``local``; lobes: of ``lafortune`` and
    ``hybrid``; tolerance / budget: the choice (module doc; without either,
    a budget of 60 floats per texel bounds the ladders); holdout: fraction of
    views and lights held out; mode: of the lobe fits.  Writes the chosen
    representation to ``out_path`` with ``report.md`` listing every
    candidate; ``progress(stage, done, total)``.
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
    out = Path(out_path)
    split = holdout_split(cube.n_views, cube.n_lights, holdout, seed)
    texels = cube.rows * cube.cols
    D = len(split.train_views) * len(split.train_lights)
    cap = budget if budget is not None else 60.0
    say = progress or (lambda *a: None)
    with job_runner(workers, scheduler) as run:
        common = dict(split=split, seed=seed, progress=progress, run=run)
        return _fit_families(cube, out, representation, wanted_families=families, lobes=lobes, colour=colour,
                             ranks=ranks, clusters=clusters, tolerance=tolerance, budget=budget, holdout=holdout,
                             seed=seed, mode=mode, workers=workers, scheduler=scheduler, report=report,
                             split=split, texels=texels, D=D, cap=cap, say=say, common=common, t_start=t_start)


def _fit_families(cube, out, representation, *, wanted_families, lobes, colour, ranks, clusters, tolerance, budget,
                  holdout, seed, mode, workers, scheduler, report, split, texels, D, cap, say, common, t_start):
    families = wanted_families
    wanted = families or {"auto": ("lafortune", "factorized", "factorized-rgb", "local", "hybrid")}.get(
        representation, (representation,))
    if colour is not None and colour not in ("rgb", "luma-chroma"):
        raise ConfigError(f"--colour {colour!r} is not rgb or luma-chroma")

    def ladder(col, n_cl=1, n_lobes=0):
        if ranks is not None:
            r = tuple(int(k) for k in ranks)
            need = 1 if col == "rgb" else 2
            if len(r) != need:
                raise ConfigError(f"--rank {','.join(map(str, r))}: colour {col} needs {need} rank(s)")
            return [r]
        return candidate_ladder(col, cap, texels, D, lobes=n_lobes, clusters=n_cl)

    fams: list[_Family] = []
    lobe_fit = None
    if {"lafortune", "hybrid"} & set(wanted):
        say("lafortune lobes", 0, 1)
        t0 = time.perf_counter()
        opts = FitOptions(n_lobes=lobes, cos_included=cube.cos_included, mode=mode, holdout=holdout,
                          holdout_seed=seed, seed=seed)
        from .driver import fit_cube

        lobe_fit = fit_cube(cube, out / "lobes", opts, workers=workers, scheduler=scheduler, report=False,
                            progress=lambda done, total: say("lafortune lobes", done, total))
        dt = time.perf_counter() - t0
        fr = factorize_cube(cube, colour="rgb", candidates=[(0,)], params=lobe_fit.params, **common)
        fams.append(_Family("lafortune", fr, lobe_fit.params, lobe_fit, _scored(fr, "lafortune", lobes, dt)))
    for name in wanted:
        t0 = time.perf_counter()
        if name in ("factorized", "factorized-rgb"):
            col = colour or ("rgb" if name == "factorized-rgb" else "luma-chroma")
            if name == "factorized-rgb" and colour is not None:
                continue
            fr = factorize_cube(cube, colour=col, candidates=ladder(col), **common)
            fams.append(_Family("factorized", fr, None, None))
        elif name == "local":
            col = colour or "luma-chroma"
            fr = factorize_cube(cube, colour=col, candidates=ladder(col, clusters), clusters=clusters, **common)
            fams.append(_Family("local", fr, None, None))
        elif name == "hybrid":
            col = colour or "luma-chroma"
            fr = factorize_cube(cube, colour=col, candidates=ladder(col, 1, lobes), params=lobe_fit.params, **common)
            fams.append(_Family("hybrid", fr, lobe_fit.params, lobe_fit))
        else:
            continue
        fams[-1].candidates = _scored(fr, fams[-1].name, lobes if name == "hybrid" else 0, time.perf_counter() - t0)
    everything = [c for f in fams for c in f.candidates]
    best = choose(everything, tolerance=tolerance, budget=budget)
    best.chosen = True
    fam = next(f for f in fams if best in f.candidates)
    result = _write(cube, out, fam, best, everything, split, dict(representation=representation, tolerance=tolerance,
                                                                   budget=budget, holdout=holdout, seed=seed,
                                                                   mode=mode, lobes=lobes, clusters=clusters),
                    common, time.perf_counter() - t_start)
    if report:
        from .report import write_representation_report

        write_representation_report(out, result)
    return result


def _write(cube, out, fam: _Family, best: Candidate, everything, split, choice, common, elapsed) -> FitResult:
    R, C = cube.rows, cube.cols
    fr = fam.fr
    if best.ranks:
        if tuple(best.ranks) != tuple(fr.candidates[-1]):  # the chosen size's own coefficients
            fr = _refit(cube, fr, best, fam, common)
        term = fr.term(best.ranks)
    else:
        term = None
    i = fr.candidates.index(tuple(best.ranks)) if best.ranks else 0
    err = fr.err_fit[i]
    n = np.maximum(fr.n_fit, 1)
    rmse = np.sqrt(err / n)
    rel = np.where(fr.ss_fit > 0, np.sqrt(err / np.where(fr.ss_fit > 0, fr.ss_fit, 1.0)), 0.0)
    if fam.params is not None:
        params = fam.params
        maps = dict(fam.lobe_fit.maps)
    else:
        params = LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), np.zeros((R, C, 0, 3)), np.zeros((R, C, 0)))
        maps = {"n_lobes": np.zeros((R, C), np.int8)}
    model = {"lafortune": "lafortune", "factorized": "factorized", "local": "local", "hybrid": "hybrid"}[best.family]
    hold_rel = None
    if split.n_holdout_pairs:
        e = fr.err_hold[i]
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
    if (out / "lobes").exists():  # the lobe fit's own folder: its maps are in the result now
        import shutil

        shutil.rmtree(out / "lobes", ignore_errors=True)
    return result


def _refit(cube, fr: FactorResult, best: Candidate, fam: _Family, common) -> FactorResult:
    """The coefficients of a smaller size than the family's largest: one
    more pass on the same bases (least squares on masked texels)."""
    from .driver import _OPENED
    from .factorize import TilePlan, _final, _holdout_bases

    tiles = [tuple(int(v) for v in t) for t in cube.tiles()]
    split = fr.split

    def plan_of(t):
        r0, r1, c0, c1 = t
        return TilePlan(fr.transform, fr.groups, split, cube.cos_included,
                        fr.cluster[r0:r1, c0:c1] if best.clusters > 1 else None,
                        None if fam.params is None else fam.params[r0:r1, c0:c1])

    bases = [[b[:k] for b in bg] for bg, k in zip(fr.bases, best.ranks)]
    hold = _holdout_bases(bases, split, cube, fr.view_dirs, fr.light_dirs) if split.n_holdout_pairs else None
    res = _final(cube, tiles, plan_of, bases, hold, [tuple(best.ranks)], common["run"], common.get("progress"),
                 "coefficients")
    _OPENED.clear()
    return FactorResult(fr.colour, fr.transform, fr.groups, split, bases, fr.singular_values, fr.cluster,
                        [tuple(best.ranks)], res["err_fit"], res["err_hold"], res["ss_fit"], res["ss_hold"],
                        res["n_fit"], res["n_hold"], res["s"], fr.view_dirs, fr.light_dirs, fr.seconds)


def table_directions(cube) -> tuple[np.ndarray, np.ndarray]:
    """(views (V, 3), lights (L, 3)) as a basis tabulates them."""
    return mean_directions(cube.view_dirs), mean_directions(cube.light_dirs)
