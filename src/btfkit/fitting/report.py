"""A fit's report: what was fitted, what the selection chose, how well.

``FIT/report.md`` with PNG figures beside it: the histogram of chosen
models; maps of the parameters (diffuse and specular albedo, the first
lobe's exponent and anisotropy), the relative error, and the codes (lobes
per texel, isotropic, status) with categorical legends; and the residual's
singular values.  Plain markdown so it reads in a
terminal, a browser or a repository viewer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..store.atomic import atomic_path, atomic_write_text
from ..store.fit import FitResult
from .options import FitStatus

__all__ = ["write_report", "write_parameter_maps", "parameter_maps_figure", "lobe_anisotropy"]


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)


def _map_figure(panels, path: Path, size) -> None:
    """One row of per-texel maps, (title, image, colormap) each, nearest
    sampled with a colour bar."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(size[0] * len(panels), size[1]))
    for ax, (title, img, cmap) in zip(np.atleast_1d(axes), panels):
        im = ax.imshow(np.asarray(img, dtype=float), cmap=cmap, interpolation="nearest")
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _categorical_panel(fig, ax, title: str, codes, labels: dict) -> None:
    """A map of integer codes in distinct colours, with a legend naming each code present (and how
    many texels have it) instead of a colour bar."""
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch

    codes = np.asarray(codes, dtype=np.int64)
    present = sorted(int(v) for v in np.unique(codes))
    palette = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c",
               "#ccb974", "#64b5cd"]
    colours = [palette[i % len(palette)] for i in range(len(present))]
    index = np.searchsorted(present, codes)  # each texel's position among the codes present
    ax.imshow(index, cmap=ListedColormap(colours), norm=BoundaryNorm(np.arange(len(present) + 1) - 0.5,
                                                                      len(present)), interpolation="nearest")
    handles = [Patch(facecolor=c, edgecolor="0.3", label=f"{labels.get(v, v)}: {int(np.sum(codes == v))}")
               for v, c in zip(present, colours)]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.03), fontsize=9, frameon=False,
              ncol=min(len(present), 3), handlelength=1.0, columnspacing=0.8)
    ax.set_title(title, fontsize=11)


def _continuous_panel(fig, ax, title: str, img, cmap: str, *, log: bool = False, symmetric: bool = False,
                      bad: str = "0.85") -> None:
    """A map with a colour bar over its finite values' full range (nothing clipped); NaN texels in
    colour ``bad``."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    img = np.asarray(img, dtype=float)
    finite = img[np.isfinite(img) & ((img > 0) if log else True)]
    cm = plt.get_cmap(cmap).with_extremes(bad=bad)
    if finite.size == 0:
        ax.imshow(np.full(img.shape, np.nan), cmap=cm, interpolation="nearest")
        ax.set_title(f"{title}\n(no values)", fontsize=11)
        return
    lo, hi = float(finite.min()), float(finite.max())
    if symmetric:
        m = max(abs(lo), abs(hi), 1e-12)
        norm = Normalize(-m, m)
    elif log and hi > lo:
        norm = LogNorm(lo, hi)
    else:
        norm = Normalize(lo, hi if hi > lo else lo + max(abs(lo), 1.0) * 1e-6)
    shown = np.where(np.isfinite(img) & ((img > 0) if log else True), img, np.nan)
    im = ax.imshow(shown, cmap=cm, norm=norm, interpolation="nearest")
    if hi == lo:
        title += f"\n(constant {lo:.3g})"
    ax.set_title(title, fontsize=11)
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    bar.ax.tick_params(labelsize=9)


def _rgb_panel(ax, title: str, rgb) -> None:
    """An RGB map scaled so that its largest value is white (nothing clipped); the scale in the title."""
    rgb = np.nan_to_num(np.asarray(rgb, dtype=float)[..., :3], nan=0.0).clip(min=0.0)
    top = float(rgb.max())
    ax.imshow(rgb / top if top > 0 else rgb, interpolation="nearest")
    ax.set_title(f"{title}\n(RGB, white = {top:.3g})", fontsize=11)


def lobe_anisotropy(lobe_c) -> np.ndarray:
    """(|C_x| − |C_y|) / (|C_x| + |C_y|) of Lafortune lobes ``lobe_c`` (..., 3): 0 for an isotropic
    lobe, towards ±1 the more it stretches along x or y; NaN where C_x = C_y = 0."""
    cx, cy = np.abs(np.asarray(lobe_c[..., 0], float)), np.abs(np.asarray(lobe_c[..., 1], float))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cx + cy > 0, (cx - cy) / (cx + cy), np.nan)


def write_parameter_maps(result: FitResult, path: Path) -> Path:
    """``maps.png`` (see :func:`parameter_maps_figure`)."""
    import matplotlib.pyplot as plt

    fig = parameter_maps_figure(result)
    _save(fig, path)
    plt.close(fig)
    return path


def parameter_maps_figure(result: FitResult):
    """Diffuse and specular albedo, the first lobe's exponent and anisotropy, the relative error
    (colour bars over the full range, grey or black: no lobe), and the codes — lobes per texel,
    lobe shape, status — as categorical maps with a legend of the codes present."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p, maps = result.params, result.maps
    n_lobes = maps.get("n_lobes")
    has_lobe = (np.asarray(n_lobes) >= 1) if n_lobes is not None else np.ones(p.rho_d.shape[:2], bool)
    has_lobe = has_lobe & np.any(np.asarray(p.rho_s) > 0, axis=-1) if p.n_lobes else np.zeros_like(has_lobe)
    rows, cols = p.rho_d.shape[:2]
    w = 3.4 * max(1.0, min(cols / rows, 2.0))
    fig, axes = plt.subplots(2, 4, figsize=(4 * w, 2 * 3.6), squeeze=False)
    _rgb_panel(axes[0, 0], "diffuse ρd", p.rho_d)
    _continuous_panel(fig, axes[0, 1], "specular ρs, mean of channels\n(log; grey: no lobe)",
                      np.where(has_lobe, np.mean(p.rho_s, axis=-1), np.nan), "viridis", log=True)
    if p.n_lobes:
        _continuous_panel(fig, axes[0, 2], "exponent n, lobe 1" + (f" of {p.n_lobes}" if p.n_lobes > 1 else "")
                          + "\n(log; grey: no lobe)", np.where(has_lobe, p.lobe_n[..., 0], np.nan), "cividis",
                          log=True)
        _continuous_panel(fig, axes[0, 3], "anisotropy of lobe 1, (|Cx|−|Cy|)/(|Cx|+|Cy|)\n"
                          "(0: isotropic; black: no lobe)",
                          np.where(has_lobe, lobe_anisotropy(p.lobe_c[..., 0, :]), np.nan), "coolwarm",
                          symmetric=True, bad="black")
    else:
        for ax, what in ((axes[0, 2], "exponent n"), (axes[0, 3], "anisotropy")):
            _continuous_panel(fig, ax, what, np.full((rows, cols), np.nan), "cividis")
    _continuous_panel(fig, axes[1, 0], "relative RMSE", result.rel_rmse, "magma")
    if n_lobes is not None:
        _categorical_panel(fig, axes[1, 1], "lobes per texel", n_lobes, {0: "0 (diffuse)", 1: "1 lobe"}
                           | {k: f"{k} lobes" for k in range(2, 10)})
    if maps.get("isotropic") is not None:
        iso = np.where(has_lobe, np.asarray(maps["isotropic"], np.int64), -1)
        _categorical_panel(fig, axes[1, 2], "lobe shape", iso, {-1: "no lobe", 0: "anisotropic", 1: "isotropic"})
    if maps.get("status") is not None:
        _categorical_panel(fig, axes[1, 3], "fit status", maps["status"],
                           {int(m.value): m.name.lower().replace("_", " ") for m in FitStatus})
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
        if not ax.images:
            ax.set_visible(False)
    fig.tight_layout(h_pad=3.0)
    return fig


def write_report(folder, result: FitResult) -> Path:
    """Write ``report.md`` and its figures into the fit folder; return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    s = result.attrs.get("summary", {})
    chosen = s.get("chosen_models", {})
    figs = []

    fig, ax = plt.subplots(figsize=(5, 3))
    labels = list(chosen)
    ax.bar(range(len(labels)), [chosen[k] for k in labels])
    ax.set_xticks(range(len(labels)), labels)
    ax.set_xlabel("lobes (i: isotropic, a: anisotropic)")
    ax.set_ylabel("texels")
    ax.set_title("chosen models")
    fig.tight_layout()
    _save(fig, folder / "chosen_models.png")
    plt.close(fig)
    figs.append(("Chosen models", "chosen_models.png"))

    write_parameter_maps(result, folder / "maps.png")
    figs.append(("Maps", "maps.png"))

    sing = s.get("residual_singular_values", [])
    if sing:
        fig, ax = plt.subplots(figsize=(5, 3))
        ax.semilogy(range(1, len(sing) + 1), sing, "o-")
        ax.axvline(result.residual_rank + 0.5, color="r", lw=0.8)
        ax.set_xlabel("rank")
        ax.set_ylabel("singular value")
        ax.set_title(f"residual (rank {result.residual_rank} kept)")
        fig.tight_layout()
        _save(fig, folder / "residual.png")
        plt.close(fig)
        figs.append(("Residual", "residual.png"))

    lines = [
        "# Fit report",
        "",
        f"Source: `{result.attrs.get('source', '?')}`  ",
        f"Mode: {result.attrs.get('mode', '?')} ({result.attrs.get('solver', '?')}), "
        f"criterion: {result.attrs.get('criterion', '?')}, residual rank {result.residual_rank}",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| texels | {s.get('texels', '?')} ({s.get('texels_no_data', 0)} without valid samples) |",
        f"| median relative RMSE | {s.get('median_rel_rmse', float('nan')):.4g} |",
        f"| mean relative RMSE | {s.get('mean_rel_rmse', float('nan')):.4g} |",
        f"| max relative RMSE | {s.get('max_rel_rmse', float('nan')):.4g} |",
        f"| median relative RMSE, lobes only | {s.get('median_rel_rmse_lobes', float('nan')):.4g} |",
        f"| tiles (resumed) | {s.get('tiles', '?')} ({s.get('tiles_resumed', 0)}) |",
        f"| time | {s.get('seconds', float('nan')):.1f} s |",
        "",
        "Chosen models (texels): " + ", ".join(f"{k}: {v}" for k, v in chosen.items()),
        "",
        "Status (texels): " + ", ".join(f"{k}: {v}" for k, v in s.get("status", {}).items()),
        f" (codes: {', '.join(f'{m.value} {m.name.lower()}' for m in FitStatus)})",
        "",
    ]
    for title, name in figs:
        lines += [f"## {title}", "", f"![{title}]({name})", ""]
    path = folder / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def write_representation_report(folder, result: FitResult) -> Path:
    """``report.md`` of a representation choice: every candidate tried
    (floats per texel, basis floats, error on fitted and held-out
    directions, time), which was chosen and why, with a size/error plot
    and the error map (PNG)."""
    folder = Path(folder)
    s = result.attrs.get("summary", {})
    cands = s.get("candidates", [])
    choice = result.attrs.get("choice", {})
    hold = any(np.isfinite(c["rel_hold"]) for c in cands if c["rel_hold"] is not None)
    _candidates_figure(folder / "candidates.png", cands, hold)
    panels = [("relative RMSE (fitted)", result.rel_rmse, "magma")]
    if result.basis is not None and result.basis.n_clusters > 1:
        panels.append(("cluster", result.basis.cluster, "tab20"))
    _map_figure(panels, folder / "maps.png", (3.6, 3.2))
    chosen = [c for c in cands if c.get("chosen")]
    lines = _choice_lines(result, s, choice, chosen, hold) + _candidate_tables(cands)
    path = folder / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def _candidates_figure(path: Path, cands: list, hold: bool) -> None:
    """Error against size per family (the envelope the choice sees), the chosen circled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    fams = sorted({(c["family"], c["colour"], c.get("guide", "")) for c in cands})

    def front(pts, key):  # the best of each size or smaller: the envelope the choice sees
        out, best = [], float("inf")
        for c in pts:
            v = c[key]
            if v is not None and np.isfinite(v) and v < best:
                out.append(c)
                best = v
        return out

    for i, (fam, col, guide) in enumerate(fams):
        pts = sorted((c for c in cands if (c["family"], c["colour"], c.get("guide", "")) == (fam, col, guide)),
                     key=lambda c: c["floats_per_texel"])
        f = front(pts, "rel_fit")
        ax.plot([c["floats_per_texel"] for c in f], [c["rel_fit"] for c in f], "o-", color=f"C{i % 10}",
                label=" ".join(x for x in (fam, guide, col) if x), ms=4)
        if hold:
            f = front(pts, "rel_hold")
            ax.plot([c["floats_per_texel"] for c in f], [c["rel_hold"] for c in f], "s--", color=f"C{i % 10}", ms=3,
                    mfc="none")
    chosen = [c for c in cands if c.get("chosen")]
    for c in chosen:
        ax.scatter([c["floats_per_texel"]], [c["rel_hold"] if hold else c["rel_fit"]], s=160, facecolors="none",
                   edgecolors="k", zorder=5, label="chosen")
    ax.set_xlabel("floats per texel (shared bases counted per texel)")
    ax.set_ylabel("relative RMSE" + (" (solid: fitted, dashed: held-out)" if hold else ""))
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title("representations tried")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)



def _choice_lines(result: FitResult, s: dict, choice: dict, chosen: list, hold: bool) -> list:
    """The report's head: what was chosen, by which rule, and the hold-out."""
    if choice.get("tolerance") is not None and choice.get("budget") is not None:
        why = (f"the fewest floats per texel whose error is ≤ {choice['tolerance']:g} within "
               f"{choice['budget']:g} floats per texel")
    elif choice.get("tolerance") is not None:
        why = f"the fewest floats per texel whose error is ≤ {choice['tolerance']:g}"
    else:
        within = (f"within {choice['budget']:g} floats per texel" if choice.get("budget") is not None
                  else "(no tolerance or budget given)")
        why = (f"{within}, of the candidates at least as close to the measured directions as the plain "
               "truncated SVD (Mallows' C_p), those whose score is within 1 % of the least, the one of least "
               "error on the fitted directions with C_p's charge for its floats")
    basis = ("score: the error over the fitted and held-out directions together, each held-out value predicted "
             "without it" if hold else "score: the error on the fitted directions")
    met = [c for c in chosen if choice.get("tolerance") is not None and
           (c["rel_hold"] if hold else c["rel_fit"]) > choice["tolerance"]]
    lines = [
        "# Fit report",
        "",
        f"Source: `{result.attrs.get('source', '?')}`  ",
        f"Chosen: **{s.get('chosen', '?')}** ({result.attrs.get('model')}), {s.get('floats_per_texel', 0):.1f} "
        f"floats per texel: {why} ({basis}).",
    ]
    if met:
        lines += ["", f"No candidate met the tolerance {choice['tolerance']:g}: the one of least error was taken."]
    lines += _passed_over(s.get("candidates", []), choice, chosen)
    for c in chosen:
        if c.get("cluster_ranks") and result.basis is not None:
            counts = np.bincount(np.asarray(result.basis.cluster).ravel(), minlength=len(c["cluster_ranks"]))
            lines += ["", "Ranks per cluster (texels): " + ", ".join(
                f"{i}: {'+'.join(map(str, r))} ({n})" for i, (r, n) in enumerate(zip(c["cluster_ranks"], counts)))]
        if "ranks per texel" in c.get("label", "") and result.basis is not None:
            lines += ["", "Ranks per texel (share of the texels): " + "; ".join(_texel_rank_shares(result.basis))]
    if hold:
        lines += ["", f"Held out: views {s.get('holdout_views')}, lights {s.get('holdout_lights')} "
                      "(every pair with a held-out view or light), predicted by interpolating between the "
                      "fitted directions as the viewer does."]
    return lines


def _passed_over(cands: list, choice: dict, chosen: list) -> list:
    """A line naming the candidates of a better score than the chosen one's
    that the choice passed over because they represent the measured
    directions worse than the plain truncated SVD within the budget."""
    from .represent import Candidate, factorization_floor, fit_criterion, svd_floor

    if not chosen or not cands or choice.get("tolerance") is not None:
        return []
    all_c = [Candidate.from_dict(d) for d in cands]
    budget = choice.get("budget")
    pool = [c for c in all_c if budget is None or c.floats_per_texel <= budget + 1e-9]
    fits = [c.rel_fit for c in all_c if np.isfinite(c.rel_fit)]
    if not pool or not fits:
        return []
    noise = min(fits) ** 2
    kept = {id(c) for c in factorization_floor(pool, noise)}
    score = Candidate.from_dict(chosen[0]).score()
    out = sorted((c for c in pool if id(c) not in kept and c.score() < score), key=lambda c: c.score())
    if not out:
        return []
    floor = svd_floor(pool, noise)
    b = out[0]
    return ["", f"Passed over: {len(out)} candidate{'s' if len(out) > 1 else ''} of a lower score that represent "
                f"the measured directions worse than the plain truncated SVD (C_p {floor:.3g}); the best of them "
                f"{b.label}: score {b.score():.5f}, fitted {b.rel_fit:.5f}, C_p {fit_criterion(b, noise):.3g}."]


def _texel_rank_shares(basis) -> list:
    """Per colour group of a fit with ranks per texel, the share of texels
    at each rank (the functions whose coefficients are not all zero)."""
    names = {1: ["RGB"], 2: ["luminance", "colour"]}.get(len(basis.s), [f"group {g}" for g in range(len(basis.s))])
    out = []
    for name, s in zip(names, basis.s):
        s = np.asarray(s)
        k = np.where(np.any(s != 0, axis=-2), np.arange(1, s.shape[-1] + 1), 0).max(axis=-1).ravel()
        ranks, counts = np.unique(k, return_counts=True)
        out.append(f"{name} " + ", ".join(f"{r}: {100 * n / k.size:.0f} %" for r, n in zip(ranks, counts)))
    return out


def _candidate_tables(cands: list) -> list:
    """The candidates no smaller one of their family beats, then every one tried."""
    lines = [
        "",
        "| candidate | floats/texel | per-texel floats | basis floats | rel. RMSE fitted | rel. RMSE held-out "
        "| s | chosen |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def front(c):  # no candidate of its family at most as large with a lower score
        same = [d for d in cands if (d["family"], d["colour"], d["clusters"]) == (c["family"], c["colour"], c["clusters"])]
        key = "rel_all" if c.get("rel_all") is not None and np.isfinite(c["rel_all"]) else "rel_fit"
        return not any(d["floats_per_texel"] <= c["floats_per_texel"] and d[key] < c[key] for d in same if d is not c)

    shown = [c for c in cands if c.get("chosen") or front(c)]
    lines[-2] = lines[-2].replace("| chosen |", "| score | chosen |")
    lines[-1] = lines[-1] + "---|"
    for c in sorted(shown, key=lambda c: (c["family"], c["colour"], c["floats_per_texel"])):
        h = f"{c['rel_hold']:.5f}" if c["rel_hold"] is not None and np.isfinite(c["rel_hold"]) else "–"
        sc = c.get("rel_all")
        sc = f"{sc:.5f}" if sc is not None and np.isfinite(sc) else f"{c['rel_fit']:.5f}"
        lines.append(f"| {c['label']} | {c['floats_per_texel']:.1f} | {c['texel_floats']:.0f} | {c['basis_floats']} "
                     f"| {c['rel_fit']:.5f} | {h} | {c['seconds']:.1f} | {sc} | {'**yes**' if c.get('chosen') else ''} |")
    lines += ["", f"{len(shown)} of {len(cands)} candidates shown: those no smaller candidate of the same family "
              "beats; every candidate tried is listed at the end (and in params.zarr attrs.summary.candidates). "
              "Times are per family (every size of a family is scored in the same passes).", "",
              "## Candidates", "", "![candidates](candidates.png)", "", "## Maps", "", "![maps](maps.png)", "",
              "## Every candidate tried", "", "| candidate | floats/texel | rel. RMSE fitted | rel. RMSE held-out |",
              "|---|---|---|---|"]
    for c in sorted(cands, key=lambda c: (c["family"], c["colour"], c.get("guide", ""), c["floats_per_texel"])):
        h = f"{c['rel_hold']:.5f}" if c["rel_hold"] is not None and np.isfinite(c["rel_hold"]) else "–"
        lines.append(f"| {c['label']} | {c['floats_per_texel']:.1f} | {c['rel_fit']:.5f} | {h} |")
    lines.append("")
    return lines
