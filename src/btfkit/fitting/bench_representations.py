"""Representations judged on materials that are not drawn from a fitted model.

For each material — the simulator's Lafortune material and two foreign
families from :mod:`btfkit.reflectance.materials` (microfacet GGX with
Smith shadowing and Schlick Fresnel; a height field with self-shadowing
and masking) — a cube is rendered at every ``step``-th Bonn 81 direction
as view and light, with seeded Gaussian noise of ``noise`` times the clean
cube's rms, beside its noise-free twin.  A seeded ``holdout`` fraction of
the views and of the lights is left out of every fit.

Every representation family × size is fitted on the noisy cube
(:mod:`represent`), and scored twice: against the noisy data (what a user
has, and what the choice by budget or tolerance uses) and against the
noise-free truth (what the tables print), on the fitted directions and on
the held-out ones (interpolated between fitted directions as the viewer
does).  Size is floats per texel with the shared bases counted per texel.

The baseline is a truncated SVD of the same noisy matrix (rows texel ×
channel, columns the fitted (view, light) pairs) by ``numpy.linalg.svd``
in the same run, one basis shared by R, G and B, interpolated to the
held-out pairs the same way; at each budget it keeps the largest rank that
fits.  Per budget the tables show the choice and the baseline side by
side; ``--tolerance`` shows what a 1 % target costs against every single
family.

``size="full"`` also factorizes a 256×256-texel × 81×81-direction cube
(the microfacet material) and prints its time and the peak RSS of the
process tree, and repeats a factorization on a Dask cluster to show that
the results are identical.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import bonn81, mean_directions
from ..geometry.interpolation import build_lookup, interpolate_basis
from ..reflectance.materials import HeightFieldMaterial, MicrofacetMaterial, lafortune_material
from ..store.cube import open_cube
from .factorize import factorize_cube, holdout_split
from .represent import Candidate, choose, fit_representation
from .synthetic import material_rms, render_material_cube

__all__ = ["SIZES", "MATERIALS", "run_bench", "format_tables", "pareto_plots", "to_json", "peak_rss"]

SIZES = {
    "smoke": dict(rows=8, step=8, budgets=(10, 20, 30), clusters=2, holdout=0.15, big=0),
    "default": dict(rows=32, step=2, budgets=(10, 20, 30, 40, 50, 60), clusters=4, holdout=0.1, big=0),
    "full": dict(rows=64, step=1, budgets=(10, 15, 20, 25, 30, 35, 40, 45, 50, 55, 60), clusters=8, holdout=0.1,
                 big=256),
}

MATERIALS = {
    "lafortune": lambda rows, seed: lafortune_material(rows, rows, seed),
    "microfacet": lambda rows, seed: MicrofacetMaterial(rows, rows, seed),
    "heightfield": lambda rows, seed: HeightFieldMaterial(rows, rows, seed),
}


class peak_rss:
    """Context manager sampling the resident memory of this process and all
    its descendants (``/proc``, every 20 ms); ``.peak`` bytes afterwards."""

    def __init__(self, interval: float = 0.02):
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()

    @staticmethod
    def _tree(pid: int) -> list[int]:
        out, todo = [], [pid]
        while todo:
            p = todo.pop()
            out.append(p)
            try:
                for task in os.listdir(f"/proc/{p}/task"):
                    with open(f"/proc/{p}/task/{task}/children") as f:
                        todo += [int(c) for c in f.read().split()]
            except OSError:
                pass
        return out

    @staticmethod
    def _rss(pid: int) -> int:
        try:
            with open(f"/proc/{pid}/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            return 0

    def sample(self) -> None:
        self.peak = max(self.peak, sum(self._rss(p) for p in self._tree(os.getpid())))

    def _loop(self):
        while not self._stop.wait(self.interval):
            self.sample()

    def __enter__(self):
        self.sample()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.sample()
        return False


@dataclass
class MaterialRun:
    name: str
    texels: int
    directions: int
    candidates: list = field(default_factory=list)  # Candidate, with truth errors
    family_rows: list = field(default_factory=list)  # (family, seconds, texels/s, peak bytes)
    baseline: list = field(default_factory=list)  # per budget dict
    choices: list = field(default_factory=list)  # per budget dict
    tolerance: dict = field(default_factory=dict)


def _baseline_svd(noisy, clean, split, budgets, texels):
    """Plain numpy truncated SVD of the noisy fitted-pair matrix; per budget
    the largest rank that fits and its errors against the truth."""
    t0 = time.perf_counter()
    V, L = noisy.n_views, noisy.n_lights
    train = split.train_pairs()
    y = np.asarray(noisy.data[...], np.float64)  # (V, L, R, C, 3)
    t = np.asarray(clean.data[...], np.float64)
    R, C = y.shape[2:4]

    def rows(a, sel):  # (texel·channel, pairs)
        return np.moveaxis(a[sel], 0, -1).reshape(R * C * 3, -1)

    m = rows(y, train)
    _, sv, vt = np.linalg.svd(m, full_matrices=False)
    seconds = time.perf_counter() - t0
    D = m.shape[1]
    tm, th = rows(t, train), rows(t, ~train)
    vd = mean_directions(noisy.view_dirs)
    ld = mean_directions(noisy.light_dirs)
    lights = build_lookup(ld[split.lights])
    views = build_lookup(vd[split.views])
    vi, li = np.nonzero(~train)
    out = []
    for budget in budgets:
        k = int(budget // (3 + D / texels))
        if k < 1:
            out.append({"budget": budget, "rank": 0, "floats": 0.0, "truth_fit": math.nan, "truth_hold": math.nan})
            continue
        h = vt[:k]
        s = m @ h.T
        e_fit = float(np.sum((s @ h - tm) ** 2) / np.sum(tm**2))
        row = {"budget": budget, "rank": k, "floats": 3 * k + k * D / texels, "truth_fit": math.sqrt(e_fit),
               "truth_hold": math.nan, "seconds": seconds}
        if len(vi):
            hh = interpolate_basis(h.reshape(k, len(split.views), len(split.lights)), lights, views, ld[li], vd[vi])
            e_h = float(np.sum((s @ hh.T - th) ** 2) / np.sum(th**2))
            row["truth_hold"] = math.sqrt(e_h)
        out.append(row)
    return out, seconds, sv


def _cube_pair(folder: Path, material, dirs, noise, seed, tile):
    """(noisy, clean) cubes of ``material``, cached in ``folder``."""
    from ..errors import FormatError

    def cached(path, sigma):
        if path.exists():
            try:
                return open_cube(path)
            except FormatError:
                pass
        return render_material_cube(path, material, dirs, dirs, noise_sigma=sigma, seed=seed + 1, tile=tile)

    tag = f"{material.name}_r{material.rows}_d{len(dirs)}_seed{seed}_t{tile}"
    clean = cached(folder / f"{tag}_clean.zarr", 0.0)
    sigma = noise * material_rms(material, dirs, dirs)
    noisy = cached(folder / f"{tag}_n{noise:g}.zarr", sigma)
    return noisy, clean


def run_material(name, cfg, *, noise, seed, workers, folder, tolerance, progress=None) -> MaterialRun:
    """Every representation of ``btfkit fit --representation auto`` on one
    material, scored against its truth, and the baseline."""
    import shutil

    say = progress or (lambda m: None)
    rows = cfg["rows"]
    material = MATERIALS[name](rows, seed)
    dirs = np.asarray(bonn81().vectors[:: cfg["step"]], np.float32).astype(np.float64)
    say(f"{name}: rendering {rows}x{rows} texels x {len(dirs)}x{len(dirs)} directions")
    tile = min(16, rows)
    noisy, clean = _cube_pair(folder, material, dirs, noise, seed, tile)
    split = holdout_split(noisy.n_views, noisy.n_lights, cfg["holdout"], seed)
    texels = rows * rows
    run = MaterialRun(name, texels, noisy.n_views * noisy.n_lights)
    out = folder / f"fit_{name}"
    shutil.rmtree(out, ignore_errors=True)  # timed from scratch, nothing resumed
    stage = {"last": None}

    def progress_stage(stage_name, done, total):
        if stage_name != stage["last"]:
            stage["last"] = stage_name
            say(f"{name}: {stage_name}")

    res = fit_representation(noisy, out, representation="auto", holdout=cfg["holdout"], seed=seed,
                             workers=workers, clusters=cfg["clusters"], cap=max(cfg["budgets"]), truth=clean.path,
                             monitor=peak_rss, progress=progress_stage)
    run.candidates = [Candidate.from_dict(d) for d in res.attrs["summary"]["candidates"]]
    seen = {}
    for c in run.candidates:
        key = c.family + (f" {c.colour}" if c.colour else "") + (f" {c.clusters} clusters" if c.clusters > 1 else "") \
            + (f" {c.guide} lobe" if c.guide else " +1 lobe" if c.lobes and c.family != "lafortune" else "")
        seen.setdefault(key, (c.seconds, c.peak_rss))
    run.family_rows = [(k, s, texels / s if s else math.nan, m) for k, (s, m) in seen.items()]
    say(f"{name}: numpy SVD baseline")
    with peak_rss() as mem:
        run.baseline, base_s, _ = _baseline_svd(noisy, clean, split, cfg["budgets"], texels)
    run.family_rows.append(("baseline numpy.linalg.svd", base_s, texels / base_s, mem.peak))
    run.choices = budget_choices(run.candidates, run.baseline)
    # the tolerance as `btfkit fit --representation auto --tolerance T` runs it: no hold-out, so a
    # candidate's score is its error on the fitted directions
    fitted_only = [dataclasses.replace(c, rel_all=math.nan) for c in run.candidates]
    c = choose(fitted_only, tolerance=tolerance, budget=None)
    per_family = {}
    for cand in fitted_only:
        key = f"{cand.family} {cand.colour}".strip() + (f" {cand.clusters} clusters" if cand.clusters > 1 else "") \
            + (f" {cand.guide}" if cand.guide else "")
        if cand.score() <= tolerance:
            per_family[key] = min(per_family.get(key, math.inf), cand.floats_per_texel)
        else:
            per_family.setdefault(key, math.inf)
    run.tolerance = {"tolerance": tolerance, "label": c.label, "floats": c.floats_per_texel, "score": c.score(),
                     "truth_fit": c.truth_fit, "truth_hold": c.truth_hold, "met": c.score() <= tolerance,
                     "per_family": per_family}
    shutil.rmtree(out, ignore_errors=True)
    return run


def budget_choices(candidates: list[Candidate], baseline: list[dict]) -> list[dict]:
    """Per budget of ``baseline``: the choice, and whether any candidate within
    the budget meets both targets against the baseline (the truth known)."""
    out = []
    for b in baseline:
        try:
            c = choose(candidates, budget=b["budget"])
        except Exception:
            out.append({"budget": b["budget"], "label": "-", "floats": math.nan, "truth_fit": math.nan,
                        "truth_hold": math.nan})
            continue
        both = [d for d in candidates if d.floats_per_texel <= b["budget"] + 1e-9 and b["rank"]
                and d.truth_fit <= b["truth_fit"] and d.truth_hold <= 0.8 * b["truth_hold"]]
        best_both = min(both, key=lambda d: d.truth_fit) if both else None
        out.append({"budget": b["budget"], "label": c.label, "floats": c.floats_per_texel,
                    "truth_fit": c.truth_fit, "truth_hold": c.truth_hold,
                    "both": None if best_both is None else best_both.label})
    return out


def _big_run(cfg, *, seed, workers, folder, progress=None) -> dict:
    """Factorize a big cube: time, peak RSS of the process tree; then on a
    local Dask cluster, compared bit for bit."""
    say = progress or (lambda m: None)
    rows = cfg["big"]
    material = MicrofacetMaterial(rows, rows, seed)
    dirs = np.asarray(bonn81().vectors, np.float32).astype(np.float64)
    say(f"big: rendering {rows}x{rows} texels x 81x81 directions (cached)")
    path = folder / f"big_{material.name}_r{rows}_seed{seed}.zarr"
    if not path.exists():
        render_material_cube(path, material, dirs, dirs, noise_sigma=0.0, seed=seed, tile=16)
    cube = open_cube(path)
    k = 14
    say(f"big: factorize rgb rank {k} on {workers} local workers")
    with peak_rss() as mem:
        t0 = time.perf_counter()
        local = factorize_cube(cube, colour="rgb", ranks=(k,), workers=workers, seed=seed)
        seconds = time.perf_counter() - t0
    out = {"texels": rows * rows, "directions": 81 * 81, "rank": k, "seconds": seconds, "peak_rss": mem.peak,
           "rel_rmse": local.rel_error((k,)),
           "passes": local.seconds, "_local": local}
    return out


def dask_identity(cube_path, *, seed=0, workers=2, ranks=(6, 2), colour="luma-chroma", local=None) -> dict:
    """The same factorization on local processes (or ``local``, its result
    already computed) and on a local Dask cluster: max |difference| of bases
    and coefficients (0 = identical)."""
    from distributed import Client, LocalCluster

    a = local or factorize_cube(cube_path, colour=colour, ranks=ranks, workers=workers, seed=seed)
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as lc, \
            Client(lc) as client:
        t0 = time.perf_counter()
        b = factorize_cube(cube_path, colour=colour, ranks=ranks, scheduler=client, seed=seed)
        dt = time.perf_counter() - t0
    diff_h = max(float(np.max(np.abs(x - y))) for gx, gy in zip(a.bases, b.bases) for x, y in zip(gx, gy))
    diff_s = max(float(np.max(np.abs(x - y))) for x, y in zip(a.s, b.s))
    return {"max_abs_diff_bases": diff_h, "max_abs_diff_coefficients": diff_s, "dask_seconds": dt,
            "identical": diff_h == 0.0 and diff_s == 0.0}


def run_bench(size: str = "default", *, workers: int = 2, noise: float = 0.003, seed: int = 0, materials=None,
              tolerance: float = 0.01, cache_dir=None, progress=None, dask: bool = True) -> dict:
    """Every material of ``materials`` (default all); returns a dict for
    :func:`format_tables` / :func:`to_json`."""
    cfg = dict(SIZES[size])
    say = progress or (lambda m: None)
    names = list(materials or MATERIALS)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(cache_dir) if cache_dir is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        extra = {}
        if cfg["big"]:  # first, while this process holds nothing else (its memory counts in the peak)
            extra["big"] = _big_run(cfg, seed=seed, workers=workers, folder=folder, progress=say)
            local = extra["big"].pop("_local")
            if dask:
                say("dask: the big factorization on a local Dask cluster")
                extra["big_dask"] = dask_identity(next(folder.glob("big_*.zarr")), seed=seed, workers=workers,
                                                  ranks=(14,), colour="rgb", local=local)
            del local
        runs = [run_material(n, cfg, noise=noise, seed=seed, workers=workers, folder=folder, tolerance=tolerance,
                             progress=say) for n in names]
        if dask and size != "smoke":
            say("dask: the same factorization on a local Dask cluster")
            tag = f"{names[-1]}_r{cfg['rows']}"
            path = next(folder.glob(f"{tag}_*_n{noise:g}.zarr"))
            extra["dask"] = dask_identity(path, seed=seed, workers=workers)
    setup = {"size": size, "rows": cfg["rows"], "step": cfg["step"], "holdout": cfg["holdout"], "noise": noise,
             "workers": workers, "seed": seed, "tolerance": tolerance}
    return {"setup": setup, "materials": runs, **extra}


def _f(x, fmt="{:.5f}"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def format_tables(result: dict) -> str:
    s = result["setup"]
    lines = [f"representations on {s['rows']}x{s['rows']} texels, every {s['step']}. Bonn direction, noise "
             f"{s['noise']:g} of rms, hold-out {s['holdout']:g} of views and lights, {s['workers']} workers; "
             "errors: relative RMSE against the noise-free truth"]
    for run in result["materials"]:
        lines += ["", f"== {run.name}: {run.texels} texels x {run.directions} directions",
                  f"{'candidate':<46} {'floats':>7} {'basis fl.':>9} {'fitted':>9} {'held-out':>9} "
                  f"{'data fit':>9} {'data held':>9}", "-" * 104]
        for c in sorted(run.candidates, key=lambda c: (c.family, c.colour, c.clusters, c.floats_per_texel)):
            lines.append(f"{c.label:<46} {c.floats_per_texel:>7.1f} {c.basis_floats:>9d} {_f(c.truth_fit):>9} "
                         f"{_f(c.truth_hold):>9} {_f(c.rel_fit):>9} {_f(c.rel_hold):>9}")
        lines += ["", f"{'family (every size of it in the same passes)':<52} {'s':>8} {'texels/s':>10} "
                      f"{'peak RSS MiB':>13}", "-" * 86]
        for label, sec, tps, peak in run.family_rows:
            lines.append(f"{label:<52} {sec:>8.2f} {tps:>10.1f} {_f(peak / 2**20 if peak else math.nan, '{:.0f}'):>13}")
        lines += ["", f"{'budget':>6} {'chosen (by data, held-out)':<46} {'floats':>7} {'fitted':>9} {'held-out':>9} "
                      f"{'SVD rank':>8} {'SVD fit':>9} {'SVD held':>9} {'fit/SVD':>8} {'held/SVD':>9}  "
                      "a candidate with fit ≤ SVD and held-out ≤ 0.8 SVD (truth)", "-" * 160]
        for ch, b in zip(run.choices, run.baseline):
            rf = ch["truth_fit"] / b["truth_fit"] if b["rank"] else math.nan
            rh = ch["truth_hold"] / b["truth_hold"] if b["rank"] else math.nan
            lines.append(f"{b['budget']:>6g} {ch['label']:<46} {_f(ch['floats'], '{:.1f}'):>7} {_f(ch['truth_fit']):>9} "
                         f"{_f(ch['truth_hold']):>9} {b['rank']:>8d} {_f(b['truth_fit']):>9} {_f(b['truth_hold']):>9} "
                         f"{_f(rf, '{:.3f}'):>8} {_f(rh, '{:.3f}'):>9}  {ch.get('both') or '-'}")
        t = run.tolerance
        fams = ", ".join(f"{k} {_f(v, '{:.1f}')}" for k, v in sorted(t["per_family"].items()))
        lines += ["", f"--tolerance {t['tolerance']:g} (no hold-out: the fitted error decides): {t['label']} with "
                      f"{t['floats']:.1f} floats per texel ({'met' if t['met'] else 'NOT met'}: data {t['score']:.5f}; "
                      f"truth fitted {_f(t['truth_fit'])}); fewest floats meeting it per family: {fams}"]
    runs = result["materials"]
    if runs:
        tol = runs[0].tolerance["tolerance"]
        fams = sorted({k for r in runs for k in r.tolerance["per_family"]})
        lines += ["", f"--tolerance {tol:g}, floats per texel to reach it (no hold-out; '-': not within the sizes "
                      "tried): the choice per material against each family fixed", f"{'family':<40} " +
                  " ".join(f"{r.name:>12}" for r in runs) + f" {'worst':>8}"]
        for k in fams:
            vals = [r.tolerance["per_family"].get(k, math.inf) for r in runs]
            lines.append(f"{k:<40} " + " ".join(f"{_f(v, '{:.1f}'):>12}" for v in vals) + f" {_f(max(vals), '{:.1f}'):>8}")
        vals = [r.tolerance["floats"] if r.tolerance["met"] else math.inf for r in runs]
        lines.append(f"{'chosen per material':<40} " + " ".join(f"{_f(v, '{:.1f}'):>12}" for v in vals))
    if "dask" in result:
        d = result["dask"]
        lines += ["", f"dask: local processes vs a local Dask cluster: bases max |diff| {d['max_abs_diff_bases']:g}, "
                      f"coefficients {d['max_abs_diff_coefficients']:g} ({'identical' if d['identical'] else 'DIFFER'})"]
    if "big" in result:
        b = result["big"]
        lines += [f"big: {b['texels']} texels x {b['directions']} directions, rgb rank {b['rank']}: "
                  f"{b['seconds']:.1f} s, peak RSS {b['peak_rss'] / 2**30:.2f} GiB (process tree), relative RMSE "
                  f"{b['rel_rmse']:.2e}; passes {', '.join(f'{k} {v:.1f} s' for k, v in b['passes'].items())}"]
    if "big_dask" in result:
        d = result["big_dask"]
        lines += [f"big on dask: {d['dask_seconds']:.1f} s, bases max |diff| {d['max_abs_diff_bases']:g}, "
                  f"coefficients {d['max_abs_diff_coefficients']:g} ({'identical' if d['identical'] else 'DIFFER'})"]
    return "\n".join(lines)


def to_json(result: dict) -> str:
    def conv(run: MaterialRun):
        return {"name": run.name, "texels": run.texels, "directions": run.directions,
                "candidates": [c.to_dict() for c in run.candidates],
                "families": [dict(zip(("family", "seconds", "texels_per_s", "peak_rss"), r)) for r in run.family_rows],
                "baseline": run.baseline, "choices": run.choices, "tolerance": run.tolerance}

    out = {k: v for k, v in result.items() if k != "materials"}
    out["materials"] = [conv(r) for r in result["materials"]]
    return json.dumps(out, default=lambda x: None if isinstance(x, float) and not math.isfinite(x) else str(x))


def _front(points, attr):
    """The lower envelope: points (sorted by size) better than every smaller one."""
    out, best = [], math.inf
    for c in points:
        v = getattr(c, attr)
        if math.isfinite(v) and v < best:
            out.append(c)
            best = v
    return out


def pareto_plots(result: dict, folder) -> list[Path]:
    """One PNG per material: floats per texel against the error against the
    truth, per family the best size up to each size (solid: fitted
    directions, dashed: held-out), the numpy SVD baseline in black, the
    choice per budget circled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for run in result["materials"]:
        fig, ax = plt.subplots(figsize=(7, 4.6))
        keys = sorted({(c.family, c.colour, c.clusters, c.guide) for c in run.candidates})
        for i, key in enumerate(keys):
            pts = sorted((c for c in run.candidates if (c.family, c.colour, c.clusters, c.guide) == key),
                         key=lambda c: c.floats_per_texel)
            label = " ".join(str(k) for k in (key[0], key[3], key[1]) if k) + (f" {key[2]} clusters" if key[2] > 1 else "")
            for attr, style, kw in (("truth_fit", "o-", {"label": label}), ("truth_hold", "s--", {"mfc": "none"})):
                front = _front(pts, attr)
                ax.plot([c.floats_per_texel for c in front], [getattr(c, attr) for c in front], style,
                        color=f"C{i % 10}", ms=4 if attr == "truth_fit" else 3, **kw)
        b = [r for r in run.baseline if r["rank"]]
        ax.plot([r["floats"] for r in b], [r["truth_fit"] for r in b], "k^-", ms=5, label="numpy SVD baseline")
        ax.plot([r["floats"] for r in b], [r["truth_hold"] for r in b], "k^--", ms=4, mfc="none")
        ch = [c for c in run.choices if math.isfinite(c["floats"])]
        ax.scatter([c["floats"] for c in ch], [c["truth_hold"] for c in ch], s=150, facecolors="none",
                   edgecolors="r", zorder=5, label="chosen per budget (held-out)")
        ax.set_xlim(0, max(max(r["budget"] for r in run.baseline) * 1.1, 12))
        ax.set_yscale("log")
        ax.set_xlabel("floats per texel (shared bases counted per texel)")
        ax.set_ylabel("relative RMSE vs truth (solid fitted, dashed held-out)")
        ax.set_title(f"{run.name}: {int(math.sqrt(run.texels))}² texels, {run.directions} direction pairs")
        ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        path = folder / f"pareto_{run.name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
