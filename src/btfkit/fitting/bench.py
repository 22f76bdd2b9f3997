"""Speed vs accuracy of the fitting modes on a cube with known ground truth.

The cube is the simulator's material (:func:`btfkit.reflectance.materials.
default_material`) rendered straight into a cube (no cameras,
:mod:`synthetic`) on every ``step``-th Bonn 81 direction as view and light,
with seeded Gaussian noise of ``noise`` times the clean cube's rms.  Each
run fits it with :func:`driver.fit_cube` and is scored against the
noise-free truth: relative RMSE ‖m − t‖/‖t‖ and PSNR 20·log₁₀(max|t| /
rmse) over every value of the texels scored.

Baselines side by side: a per-texel ``scipy.optimize.least_squares(method=
"lm")`` fit of the same model (all ten parameters, one start, finite-
difference Jacobian) on a seeded texel subset, reported per texel, and a
truncated PCA of the cube (texels × values) keeping as many floats per
texel as one lobe stores (ρ_d, ρ_s, C, n: 10), by a randomised SVD (Halko,
Martinsson & Tropp, SIAM Review 53, 2011, with two power iterations).

``size="full"`` is the target case, 256×256 texels × 81×81 directions;
the per-texel modes (accurate, balanced) and the baselines then run on a
stripe of its first rows (the same values: the noise is drawn per stripe of
tiles), and every error is scored on that stripe so that the ratios
compare the same texels.  The fast runs' time is that of the whole cube.

A ``read pass`` row times one read of the whole cube as a fit reads it
(every tile's values, mask and directions, decompressed, by ``workers``
threads), right before the fast runs, in the same run and on the same
files; the ``s/read`` column is each run's time per texel over that of the
read pass: how far a mode is from being limited by reading its input.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import SampleGrid, bonn81
from ..reflectance import LafortuneParams, btf_value
from .driver import fit_cube
from .options import FitOptions
from .synthetic import cube_rms, render_cube_tiled, render_values

__all__ = ["SIZES", "BenchRow", "default_runs", "run_bench", "format_table", "pareto_plot"]

#: (rows, direction step, rows of the stripe for per-texel runs, scipy texels, tile)
SIZES = {
    "smoke": dict(rows=6, step=6, stripe=6, scipy_texels=3, tile=6),
    "default": dict(rows=32, step=2, stripe=32, scipy_texels=16, tile=16),
    "full": dict(rows=256, step=1, stripe=16, scipy_texels=32, tile=16),
}


@dataclass
class BenchRow:
    """One run: texels fitted, seconds (wall clock), texels/s, relative RMSE
    and PSNR on the scored texels, and the accurate mode's error on the same
    texels."""

    method: str
    knobs: dict = field(default_factory=dict)
    texels: int = 0
    seconds: float = 0.0
    texels_per_s: float = 0.0
    rel_rmse: float = 0.0
    psnr: float = 0.0
    rel_rmse_accurate: float = float("nan")


def default_runs(size: str) -> list[tuple[str, dict]]:
    """(mode, knobs) of each run: each mode at its defaults and its main
    knobs one at a time (fewer at the full size, where a fast run takes
    minutes)."""
    if size == "smoke":
        return [("accurate", {}), ("balanced", {}), ("fast", {}), ("fast", {"clusters": 3})]
    if size == "full":
        return [("accurate", {}), ("balanced", {}), ("fast", {}), ("fast", {"fast_refine_iterations": 0}),
                ("fast", {"clusters": 4})]
    return [
        ("accurate", {}),
        ("accurate", {"n_refine": 1}),
        ("balanced", {}),
        ("fast", {}),
        ("fast", {"fast_refine_iterations": 0}),
        ("fast", {"fast_refine_iterations": 1}),
        ("fast", {"fast_directions": 128}),
        ("fast", {"fast_directions": 512}),
        ("fast", {"fast_highlight_directions": 0}),
        ("fast", {"fast_iterations": 10}),
        ("fast", {"clusters": 4}),
    ]


def _scores(model, truth):
    """(Σ (m − t)², Σ t², max|t|, count)."""
    d = model - truth
    return np.array([np.sum(d * d), np.sum(truth * truth), np.max(np.abs(truth)), truth.size])


def _rel_psnr(s):
    rmse = np.sqrt(s[0] / s[3])
    return float(np.sqrt(s[0] / s[1])), float(20 * np.log10(s[2] / rmse)) if rmse > 0 else float("inf")


def _score_params(params: LafortuneParams, truth: LafortuneParams, dirs, rows, block=8):
    """Scores of fitted params against the truth over texel rows ``rows``."""
    total = np.zeros(4)
    for r0 in range(0, rows, block):
        sl = (slice(r0, min(r0 + block, rows)),)
        s = _scores(render_values(params[sl], dirs, dirs), render_values(truth[sl], dirs, dirs))
        total[:3] += [s[0], s[1], 0.0]
        total[2] = max(total[2], s[2])
        total[3] += s[3]
    return total


def scipy_lm_texels(args):
    """Per-texel LM on all parameters (ρ_d, ρ_s, C, log n), one start:
    args = (values (V, L, N, 3) of N texels, directions (V = L, 3)).
    Returns the parameter vectors (N, 10)."""
    from scipy import optimize

    values, dirs = args
    wi = np.repeat(dirs[None], len(dirs), 0).reshape(-1, 3)  # light index fastest
    wr = np.repeat(dirs[:, None], len(dirs), 1).reshape(-1, 3)
    out = []
    for i in range(values.shape[2]):
        y = np.asarray(values[:, :, i], np.float64).reshape(-1, 3)

        def resid(t):
            p = LafortuneParams(t[:3], t[3:6], t[6:9][None], np.exp(t[9:10]))
            with np.errstate(over="ignore", invalid="ignore"):  # LM may try huge n
                res = (btf_value(p, wi, wr) - y).ravel()
            return np.where(np.isfinite(res), res, 1e10)

        t0 = np.array([0.1, 0.1, 0.1, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, np.log(30.0)])
        out.append(optimize.least_squares(resid, t0, method="lm", max_nfev=2000).x)
    return np.array(out).reshape(-1, 10)


def _scipy_lm(values, dirs, workers):
    """scipy_lm_texels over ``workers`` local processes, timed once the
    processes are up; returns (LafortuneParams (N, 1), seconds)."""
    from concurrent.futures import ProcessPoolExecutor

    from .driver import fit_worker_context

    chunks = [c for c in np.array_split(np.arange(values.shape[2]), max(workers, 1)) if c.size]
    jobs = [(np.ascontiguousarray(values[:, :, c]), dirs) for c in chunks]
    if len(jobs) > 1:
        with fit_worker_context() as ctx, ProcessPoolExecutor(len(jobs), mp_context=ctx) as pool:
            list(pool.map(scipy_lm_texels, [(values[:, :, :0], dirs)] * len(jobs)))  # start the workers
            t0 = time.perf_counter()
            parts = list(pool.map(scipy_lm_texels, jobs))
            dt = time.perf_counter() - t0
    else:
        t0 = time.perf_counter()
        parts = [scipy_lm_texels(j) for j in jobs]
        dt = time.perf_counter() - t0
    s = np.concatenate(parts)
    return LafortuneParams(s[:, None, :3], s[:, None, 3:6], s[:, None, None, 6:9], np.exp(s[:, None, 9:10])), dt


def truncated_pca(mat, k, seed=0, power=2):
    """Rank-k approximation mean + U_k Σ_k V_kᵀ of mat (N, M) by a randomised
    SVD (range finder with ``power`` power iterations, then an exact SVD of
    the k + 10 dimensional projection)."""
    mean = mat.mean(axis=0)
    a = mat - mean
    rng = np.random.default_rng(seed)
    q = np.linalg.qr(a @ rng.standard_normal((a.shape[1], min(k + 10, min(a.shape)))))[0]
    for _ in range(power):
        q = np.linalg.qr(a @ (a.T @ q))[0]
    u, s, vt = np.linalg.svd(q.T @ a, full_matrices=False)
    return (q @ (u[:, :k] * s[:k])) @ vt[:k] + mean


def _scipy_row(part, truth, dirs, n_sp: int, stripe: int, n_rows: int, seed: int, workers: int,
               accurate=None) -> BenchRow:
    """The scipy baseline on ``n_sp`` random texels of the stripe; with ``accurate`` (the accurate mode's
    parameters on the stripe), that mode's error on the same texels."""
    rng = np.random.default_rng(seed)
    pr, pc = rng.integers(0, [stripe, n_rows], size=(n_sp, 2)).T
    values = np.stack([np.asarray(part.data[:, :, r, c]) for r, c in zip(pr, pc)], axis=2)
    sp, dt = _scipy_lm(values, dirs, workers)
    ref = render_values(truth[pr, pc][:, None], dirs, dirs)
    rel, psnr = _rel_psnr(_scores(render_values(sp, dirs, dirs), ref))
    row = BenchRow("scipy lm", {"texels": n_sp}, n_sp, dt, n_sp / dt, rel, psnr)
    if accurate is not None:
        a = accurate[pr, pc][:, None]
        row.rel_rmse_accurate = _rel_psnr(_scores(render_values(a, dirs, dirs), ref))[0]
    return row


def _pca_row(part, truth, dirs, stripe: int, n_rows: int, seed: int) -> BenchRow:
    """The truncated-PCA baseline (10 floats per texel) on the stripe."""
    t0 = time.perf_counter()
    v = np.asarray(part.data[...], np.float64)
    mat = np.moveaxis(v, (2, 3), (0, 1)).reshape(stripe * n_rows, -1)
    approx = truncated_pca(mat, 10, seed)
    dt = time.perf_counter() - t0
    approx = np.moveaxis(approx.reshape(stripe, n_rows, *v.shape[:2], 3), (0, 1), (2, 3))
    rel, psnr = _rel_psnr(_scores(approx, render_values(truth[:stripe], dirs, dirs)))
    return BenchRow("pca", {"floats_per_texel": 10}, mat.shape[0], dt, mat.shape[0] / dt, rel, psnr)


def read_pass(cube, workers: int, tile: int) -> BenchRow:
    """One read of every tile of ``cube`` (as :func:`driver.fit_cube`'s workers read them) by ``workers`` threads."""
    from concurrent.futures import ThreadPoolExecutor

    tiles = [(r0, min(r0 + tile, cube.rows), c0, min(c0 + tile, cube.cols))
             for r0 in range(0, cube.rows, tile) for c0 in range(0, cube.cols, tile)]

    def read(t):
        values, mask, wi, wr = cube.read_tile(*t)
        return values.nbytes + mask.nbytes

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        nbytes = sum(pool.map(read, tiles))
    dt = time.perf_counter() - t0
    texels = cube.rows * cube.cols
    return BenchRow("read pass", {"threads": workers, "GB": round(nbytes / 1e9, 2)}, texels, dt, texels / dt,
                    float("nan"), float("nan"))


def run_bench(size: str = "default", *, workers: int = 2, noise: float = 0.01, seed: int = 0, runs=None,
              workdir=None, cache_dir=None, rows: int | None = None, step: int | None = None,
              progress=None) -> dict:
    """Run every (mode, knobs) of ``runs`` (default :func:`default_runs`) and
    the two baselines; returns {"setup": …, "rows": [BenchRow, …]}.

    ``rows``/``step`` override the size's texel rows and direction step;
    fits go to a temporary folder in ``workdir``; ``cache_dir`` keeps the
    rendered cubes for the next run (the full cube takes minutes to
    render); ``progress(message)`` is called before each run."""
    cfg = dict(SIZES[size])
    if rows is not None:
        cfg["rows"] = cfg["stripe"] = rows
    if step is not None:
        cfg["step"] = step
    n_rows, tile = cfg["rows"], min(cfg["tile"], cfg["rows"])
    stripe = min(cfg["stripe"], n_rows)
    runs = default_runs(size) if runs is None else runs
    say = progress or (lambda msg: None)
    truth, _ = _material(n_rows)
    # the directions as the cube stores them (float32): the fits read those,
    # and the scipy baseline and the scoring must see the same geometry (a
    # narrow lobe, n ~ 10³, moves by n·10⁻⁷ of its value with a rounding)
    dirs = np.asarray(bonn81().vectors[:: cfg["step"]], np.float32).astype(np.float64)
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        say("rendering the cube")
        cubes = Path(cache_dir) if cache_dir is not None else Path(d)
        name = f"bench_r{n_rows}_s{cfg['step']}_n{noise:g}_seed{seed}_t{tile}_f32"
        memo = {}

        def sigma():  # the noise's σ, the same for the stripe: rendered once, only if a cube is missing
            if "s" not in memo:
                memo["s"] = noise * cube_rms(truth, dirs, dirs)
            return memo["s"]

        cube = _cached_cube(cubes / f"{name}.zarr", truth, dirs, sigma, seed, tile)
        part = cube if stripe == n_rows else _cached_cube(cubes / f"{name}_stripe{stripe}.zarr", truth[:stripe], dirs,
                                                          sigma, seed, tile)
        out, fitted = [], {}
        read_row = None
        for i, (mode, knobs) in enumerate(runs):
            on_stripe = mode != "fast"
            target = part if on_stripe else cube
            if not on_stripe and read_row is None:
                say("one read pass of the cube")
                read_row = read_pass(cube, workers, tile)
            say(f"{mode} {knobs}")
            opts = FitOptions(mode=mode, cos_included=True, seed=seed, **knobs)
            t0 = time.perf_counter()
            res = fit_cube(target, Path(d) / f"fit{i}", opts, workers=workers, report=False)
            dt = time.perf_counter() - t0
            texels = target.rows * target.cols
            rel, psnr = _rel_psnr(_score_params(res.params[:stripe], truth[:stripe], dirs, stripe))
            out.append(BenchRow(mode, dict(knobs), texels, dt, texels / dt, rel, psnr))
            fitted[i] = res.params[:stripe]
        acc = next((i for i, (m, k) in enumerate(runs) if m == "accurate" and not k), None)
        say("scipy least_squares(method='lm') per texel")
        out.append(_scipy_row(part, truth, dirs, cfg["scipy_texels"], stripe, n_rows, seed, workers,
                              fitted[acc] if acc is not None else None))
        say("truncated PCA")
        out.append(_pca_row(part, truth, dirs, stripe, n_rows, seed))
        if read_row is None:
            say("one read pass of the cube")
            read_row = read_pass(cube, workers, tile)
    if acc is not None:
        for r in out:
            if r.method != "scipy lm":
                r.rel_rmse_accurate = out[acc].rel_rmse
    setup = {"size": size, "rows": n_rows, "cols": n_rows, "views": len(dirs), "lights": len(dirs),
             "noise": noise, "workers": workers, "stripe_rows": stripe, "seed": seed,
             "accurate_texels_per_s": out[acc].texels_per_s if acc is not None else None,
             "read_texels_per_s": read_row.texels_per_s}
    return {"setup": setup, "rows": out, "read": read_row}


def _cached_cube(path, truth, dirs, sigma, seed, tile):
    """The benchmark cube at ``path``, rendered with noise σ = ``sigma()``
    unless a complete one is there (the cube store renames a finished cube
    into place)."""
    from ..errors import FormatError
    from ..store.cube import open_cube

    if path.exists():
        try:
            return open_cube(path)
        except FormatError:
            pass
    path.parent.mkdir(parents=True, exist_ok=True)
    return render_cube_tiled(path, truth, dirs, dirs, noise_sigma=sigma(), seed=seed + 1, tile=tile)


def _material(rows):
    from ..reflectance.materials import default_material

    return default_material(SampleGrid(rows, rows, 1e-4), seed=0)


def _label(r: BenchRow) -> str:
    knobs = ",".join(f"{k}={v}" for k, v in r.knobs.items())
    return f"{r.method} {knobs}".strip()


def format_table(result: dict) -> str:
    """The benchmark as a text table, ratios against the accurate mode."""
    s = result["setup"]
    acc_speed = s.get("accurate_texels_per_s") or float("nan")
    read_speed = s.get("read_texels_per_s") or float("nan")
    lines = [f"fit modes on a {s['rows']}x{s['cols']} texel x {s['views']}x{s['lights']} direction cube, "
             f"noise {s['noise']:g}, {s['workers']} workers; errors on the first {s['stripe_rows']} rows "
             f"(scipy: on its texels, against accurate on the same texels)",
             f"{'method':<38} {'texels':>7} {'s':>8} {'texels/s':>9} {'rel RMSE':>9} {'PSNR dB':>8} "
             f"{'speed/acc':>9} {'err/acc':>8} {'s/read':>7}",
             "-" * 112]
    for r in result["rows"]:
        lines.append(f"{_label(r):<38} {r.texels:>7d} {r.seconds:>8.2f} {r.texels_per_s:>9.1f} {r.rel_rmse:>9.6f} "
                     f"{r.psnr:>8.2f} {r.texels_per_s / acc_speed:>9.2f} {r.rel_rmse / r.rel_rmse_accurate:>8.3f} "
                     f"{read_speed / r.texels_per_s:>7.2f}")
    r = result.get("read")
    if r is not None:  # one read of the whole cube: no error, the unit of the s/read column
        lines.append(f"{_label(r):<38} {r.texels:>7d} {r.seconds:>8.2f} {r.texels_per_s:>9.1f} {'-':>9} {'-':>8} "
                     f"{r.texels_per_s / acc_speed:>9.2f} {'-':>8} {1.0:>7.2f}")
    return "\n".join(lines)


def to_json(result: dict) -> str:
    read = result.get("read")
    return json.dumps({"setup": result["setup"], "rows": [asdict(r) for r in result["rows"]],
                       "read": None if read is None else asdict(read)})


def pareto_plot(result: dict, path) -> None:
    """Seconds per texel against relative RMSE, one point per run, the
    Pareto front (no run both faster and more accurate) joined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    t = np.array([1.0 / r.texels_per_s for r in rows])
    e = np.array([r.rel_rmse for r in rows])
    fig, ax = plt.subplots(figsize=(7, 5))
    colours = {"accurate": "C0", "balanced": "C1", "fast": "C2", "scipy lm": "C3", "pca": "C4"}
    for r, ti, ei in zip(rows, t, e):
        ax.scatter(ti, ei, color=colours.get(r.method, "k"), zorder=3)
        ax.annotate(_label(r), (ti, ei), fontsize=7, xytext=(3, 3), textcoords="offset points")
    front = [i for i in range(len(rows)) if not np.any((t < t[i]) & (e <= e[i]) | (t <= t[i]) & (e < e[i]))]
    front.sort(key=lambda i: t[i])
    ax.plot(t[front], e[front], "k--", lw=0.8, marker="o", ms=12, mfc="none", label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds per texel (wall clock, all workers)")
    ax.set_ylabel("relative RMSE against the noise-free truth")
    s = result["setup"]
    ax.set_title(f"{s['rows']}x{s['cols']} texels, {s['views']}x{s['lights']} directions, noise {s['noise']:g}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
