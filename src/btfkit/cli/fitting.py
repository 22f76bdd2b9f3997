"""``btfkit fit``: a representation of a cube (Lafortune lobes by default);
``btfkit bench fit``: the speed/accuracy benchmark of the fit modes
(:mod:`btfkit.fitting.bench`) and of the representations
(:mod:`btfkit.fitting.bench_representations`)."""

from __future__ import annotations

import json

from .. import progress as _progress

__all__ = ["register"]


def register(sub) -> None:
    f = sub.add_parser("fit", help="fit a representation of a cube: Lafortune lobes (default), bases, hybrids",
                       description="btfkit fit CUBE --out FIT [options]  (the benchmark: btfkit bench fit)")
    f.add_argument("cube", help="cube folder")
    f.add_argument("--out", default=None, help="fit folder (a rerun resumes the tiles already done); required")
    f.add_argument("--mode", choices=["fast", "balanced", "accurate"], default="balanced",
                   help="speed/accuracy trade (docs/fitting.md)")
    f.add_argument("--lobes", type=int, default=1, choices=[0, 1, 2, 3],
                   help="number of lobes; with --select the most tried")
    f.add_argument("--lobe-type", choices=["aniso", "iso", "auto"], default="aniso",
                   help="anisotropic lobes, isotropic (C_x = C_y), or chosen per texel (needs --select)")
    f.add_argument("--select", choices=["bic", "tolerance"], default=None,
                   help="choose lobes per texel by BIC or by --tolerance")
    f.add_argument("--tolerance", type=float, default=None,
                   help="relative RMSE target: of each texel's lobes with the lafortune representation "
                        "(implies --select tolerance), of the whole material with another representation")
    f.add_argument("--residual-rank", default="0",
                   help="rank of the residual s·H: an integer, or 'auto' (chosen by the criterion)")
    f.add_argument("--clusters", type=int, default=0, help="fast mode: k-means materials per tile (0: off)")
    r = f.add_argument_group("representation", "what represents the BTF (docs/fitting.md, Representations)")
    r.add_argument("--representation", choices=["lafortune", "factorized", "local", "hybrid", "guided", "auto"],
                   default=None,
                   help="lafortune lobes (default), a factorized basis, local bases per texel cluster, lobes + a "
                        "basis of what they leave, a basis whose interpolation lobes guide, or auto: every one "
                        "tried and the smallest meeting --tolerance / best within --budget chosen (the default "
                        "when --budget is given)")
    r.add_argument("--budget", type=float, default=None,
                   help="floats per texel (shared bases counted per texel) the representation may use")
    r.add_argument("--holdout", type=float, default=0.0,
                   help="fraction of views and of lights held out of the fit; the error there is reported "
                        "(and counts in the choice of a representation)")
    r.add_argument("--rank", default=None,
                   help="fixed basis rank: K (rgb) or KY,KC (luma-chroma) instead of a ladder of sizes")
    r.add_argument("--colour", choices=["rgb", "luma-chroma"], default=None,
                   help="bases per RGB channel or for luminance and colour differences (default: both tried "
                        "by auto; luma-chroma otherwise)")
    r.add_argument("--basis-clusters", type=int, default=8, help="texel clusters of the local representation")
    f.add_argument("--seed", type=int, default=0, help="seed of the starts, clusters and hold-out (default 0)")
    f.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    f.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    f.add_argument("--json", action="store_true", help="print the summary as JSON")
    f.set_defaults(run=_cmd_fit)

    bench = sub.add_parser("bench", help="benchmarks that print tables (speed against accuracy, measured)")
    bs = bench.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    b = bs.add_parser("fit", help="the fit modes' speed/accuracy trade and the representations on foreign "
                                  "materials (docs/fitting.md, Speed and accuracy; Representations)",
                      description="btfkit bench fit [--suite all|modes|representations] [--smoke | --full]")
    size = b.add_mutually_exclusive_group()
    size.add_argument("--smoke", action="store_true", help="a tiny cube (seconds)")
    size.add_argument("--full", action="store_true", help="modes: 256x256 texels x 81x81 directions; "
                      "representations: 64x64 per material and a 256x256 factorization (many minutes)")
    b.add_argument("--rows", type=int, default=None, help="texel rows = columns of the benchmark cube")
    b.add_argument("--step", type=int, default=None, help="every step-th Bonn 81 direction as view and light")
    b.add_argument("--noise", type=float, default=0.01, help="noise of the modes suite, relative to the clean "
                                                          "cube's rms (the representations suite uses 0.003)")
    b.add_argument("--plot", default=None, help="write the Pareto plot (PNG) here (representations: one per "
                                                "material beside it, NAME_<material>.png)")
    b.add_argument("--suite", choices=["all", "modes", "representations"], default="all",
                   help="the Lafortune fit modes, the representations on foreign materials, or both")
    b.add_argument("--seed", type=int, default=0, help="seed of the materials, noise and fits (default 0)")
    b.add_argument("--workers", type=int, default=None, help="local processes (default 2)")
    b.add_argument("--json", action="store_true", help="print the rows as JSON")
    b.set_defaults(run=_cmd_bench)


def _options(a, cube):
    from ..errors import ConfigError
    from ..fitting.options import FitOptions

    select = a.select or ("tolerance" if a.tolerance is not None else None)
    iso = {"aniso": False, "iso": True, "auto": None}[a.lobe_type]
    if iso is None and select is None:
        raise ConfigError("--lobe-type auto: needs --select (or --tolerance)")
    if a.residual_rank == "auto":
        rank = None
    else:
        try:
            rank = int(a.residual_rank)
        except ValueError:
            raise ConfigError(f"--residual-rank: {a.residual_rank!r} is not an integer or 'auto'") from None
    return FitOptions(n_lobes=a.lobes, isotropic=iso, cos_included=cube.cos_included, mode=a.mode,
                      select=select, tolerance=a.tolerance, residual_rank=rank, clusters=a.clusters, seed=a.seed)


def _cmd_bench(a) -> int:
    import sys

    from ..fitting.bench import format_table, pareto_plot, run_bench, to_json

    size = "smoke" if a.smoke else "full" if a.full else "default"
    say = None if a.json else (lambda m: print(f"... {m}", file=sys.stderr, flush=True))
    out = {}
    if a.suite in ("all", "modes"):
        result = run_bench(size, workers=a.workers or 2, noise=a.noise, rows=a.rows, step=a.step, seed=a.seed,
                           progress=say)
        if a.json:
            out["modes"] = json.loads(to_json(result))
        else:
            print(format_table(result), flush=True)
        if a.plot:
            pareto_plot(result, a.plot)
    if a.suite in ("all", "representations"):
        from pathlib import Path

        from ..fitting import bench_representations as br

        result = br.run_bench(size, workers=a.workers or 2, seed=a.seed, progress=say)
        if a.json:
            out["representations"] = json.loads(br.to_json(result))
        else:
            print(("\n" if a.suite == "all" else "") + br.format_tables(result))
        if a.plot:
            plot = Path(a.plot)
            for p in br.pareto_plots(result, plot.parent):
                p.rename(plot.parent / f"{plot.stem}_{p.stem.removeprefix('pareto_')}.png")
    if a.json:
        print(json.dumps(out))
    return 0


def _cmd_fit(a) -> int:
    from pathlib import Path

    from ..errors import ConfigError
    from ..fitting.driver import fit_cube
    from ..store.cube import open_cube

    if a.cube == "bench" and not Path(a.cube).exists():
        raise ConfigError("btfkit fit bench: the benchmark is `btfkit bench fit` (see btfkit bench fit --help)")
    if a.out is None:
        raise ConfigError("btfkit fit: --out FIT is required")

    cube = open_cube(a.cube)
    rep = a.representation or ("auto" if a.budget is not None else "lafortune")
    if rep != "lafortune" or a.holdout:
        return _cmd_represent(a, cube, rep)
    opts = _options(a, cube)
    with _progress.progress("fit (tiles)", None) as up:
        res = fit_cube(cube, a.out, opts, workers=a.workers, scheduler=a.scheduler, progress=up)
    s = res.attrs["summary"]
    if a.json:
        print(json.dumps({"out": str(a.out), **s}))
    else:
        chosen = ", ".join(f"{k}: {v}" for k, v in s["chosen_models"].items())
        print(f"fit {a.out}: median relative RMSE {s['median_rel_rmse']:.4f} "
              f"(mode {opts.mode}, models {chosen}, residual rank {s['residual_rank']})")
    return 0


def _cmd_represent(a, cube, rep) -> int:
    from ..errors import ConfigError
    from ..fitting.represent import fit_representation

    ranks = None
    if a.rank is not None:
        try:
            ranks = tuple(int(k) for k in str(a.rank).split(","))
        except ValueError:
            raise ConfigError(f"--rank: {a.rank!r} is not K or KY,KC") from None
    if a.select is not None:
        raise ConfigError(f"--select {a.select}: per-texel lobe selection applies to --representation lafortune")
    import contextlib

    with contextlib.ExitStack() as stack:
        state = {"stage": None, "up": None}

        def progress(stage, done, total):  # one bar (or log) per stage: lobes, each basis pass, coefficients
            if stage != state["stage"]:
                stack.close()
                state["stage"], state["up"] = stage, stack.enter_context(_progress.progress(stage, total))
            state["up"](done, total)

        res = fit_representation(cube, a.out, representation=rep, lobes=max(a.lobes, 0), colour=a.colour, ranks=ranks,
                                 clusters=a.basis_clusters, tolerance=a.tolerance, budget=a.budget,
                                 holdout=a.holdout, seed=a.seed, mode=a.mode, workers=a.workers,
                                 scheduler=a.scheduler, progress=progress)
    s = res.attrs["summary"]
    if a.json:
        print(json.dumps({"out": str(a.out), **s}))
    else:
        hold = f", held-out {s['rel_rmse_holdout']:.4f}" if s["rel_rmse_holdout"] == s["rel_rmse_holdout"] else ""
        print(f"fit {a.out}: {s['chosen']} ({s['floats_per_texel']:.1f} floats per texel), relative RMSE "
              f"{s['rel_rmse']:.4f}{hold}; every candidate tried is in {a.out}/report.md")
    return 0
