"""``btfkit fit``: a representation of a cube (Lafortune lobes by default);
``btfkit bench fit``: the speed/accuracy benchmark of the fit modes
(:mod:`btfkit.fitting.bench`) and of the representations
(:mod:`btfkit.fitting.bench_representations`)."""

from __future__ import annotations

import json

from .. import progress as _progress
from ..config.models import FittingConfig

__all__ = ["register", "fit_config"]

#: The fit options' defaults: those of the fit stage's configuration model.
_D = {k: v.default for k, v in FittingConfig.model_fields.items()}


def register(sub) -> None:
    f = sub.add_parser("fit", help="fit a representation of a cube: Lafortune lobes (default), bases, hybrids",
                       description="btfkit fit CUBE --out FIT [options]  (the benchmark: btfkit bench fit)")
    f.add_argument("cube", help="cube folder")
    f.add_argument("--out", default=None, help="fit folder (a rerun resumes the tiles already done); required")
    f.add_argument("--config", default=None,
                   help="fit TOML (the keys of docs/configuration.md, Fit); an option given here wins over the file")
    f.add_argument("--mode", choices=["fast", "balanced", "accurate"], default=None,
                   help=f"speed/accuracy trade (docs/fitting.md; default {_D['mode']})")
    f.add_argument("--lobes", type=int, default=None, choices=[0, 1, 2, 3],
                   help=f"number of lobes; with --select the most tried (default {_D['lobes']})")
    f.add_argument("--lobe-type", choices=["aniso", "iso", "auto"], default=None,
                   help="anisotropic lobes, isotropic (C_x = C_y), or chosen per texel (needs --select; "
                        f"default {_D['lobe_type']})")
    f.add_argument("--select", choices=["bic", "tolerance"], default=None,
                   help="choose lobes per texel by BIC or by --tolerance")
    f.add_argument("--tolerance", type=float, default=None,
                   help="relative RMSE target: of each texel's lobes with the lafortune representation "
                        "(implies --select tolerance), of the whole material with another representation")
    f.add_argument("--residual-rank", default=None,
                   help=f"rank of the residual s·H: an integer, or 'auto' (chosen by the criterion; "
                        f"default {_D['residual_rank']})")
    f.add_argument("--clusters", type=int, default=None,
                   help=f"fast mode: k-means materials per tile (0: off; default {_D['clusters']})")
    r = f.add_argument_group("representation", "what represents the BTF (docs/fitting.md, Representations)")
    r.add_argument("--representation", choices=["lafortune", "factorized", "local", "hybrid", "guided", "auto"],
                   default=None,
                   help="lafortune lobes (default), a factorized basis, local bases per texel cluster, lobes + a "
                        "basis of what they leave, a basis whose interpolation lobes guide, or auto: every one "
                        "tried and the smallest meeting --tolerance / best within --budget chosen (the default "
                        "when --budget is given)")
    r.add_argument("--budget", type=float, default=None,
                   help="floats per texel (shared bases counted per texel) the representation may use")
    r.add_argument("--holdout", type=float, default=None,
                   help="fraction of views and of lights held out of the fit; the error there is reported "
                        f"(and counts in the choice of a representation; default {_D['holdout']})")
    r.add_argument("--rank", default=None,
                   help="fixed basis rank: K (rgb) or KY,KC (luma-chroma) instead of a ladder of sizes")
    r.add_argument("--colour", choices=["rgb", "luma-chroma"], default=None,
                   help="bases per RGB channel or for luminance and colour differences (default: both tried "
                        "by auto; luma-chroma otherwise)")
    r.add_argument("--basis-clusters", type=int, default=None,
                   help=f"texel clusters of the local representation (default {_D['basis_clusters']})")
    f.add_argument("--seed", type=int, default=None,
                   help=f"seed of the starts, clusters and hold-out (default {_D['seed']})")
    f.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    f.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    f.add_argument("--json", action="store_true", help="print the summary as JSON")
    f.add_argument("--force", action="store_true",
                   help="replace a finished fit at --out made from another cube or with other options "
                        "(the same fit again resumes it)")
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
    b.add_argument("--force", action="store_true",
                   help="replace --plot files that are there (a measurement is never the same twice: without "
                        "--force an existing plot is refused before the benchmark runs)")
    b.add_argument("--suite", choices=["all", "modes", "representations"], default="all",
                   help="the Lafortune fit modes, the representations on foreign materials, or both")
    b.add_argument("--seed", type=int, default=0, help="seed of the materials, noise and fits (default 0)")
    b.add_argument("--workers", type=int, default=None, help="local processes (default 2)")
    b.add_argument("--json", action="store_true", help="print the rows as JSON")
    b.set_defaults(run=_cmd_bench)


def fit_config(a) -> FittingConfig:
    """The fit stage's configuration of a ``btfkit fit`` command line: the
    ``--config`` file's values (the model's defaults where it has none), then
    every option given on the command line (the command line wins)."""
    from pydantic import ValidationError

    from ..config import load_toml
    from ..config.loading import format_validation_error
    from ..errors import ConfigError

    base = load_toml(a.config, FittingConfig) if a.config else FittingConfig()
    given = {k: getattr(a, k) for k in FittingConfig.model_fields if getattr(a, k, None) is not None}
    if "residual_rank" in given and given["residual_rank"] != "auto":
        try:
            given["residual_rank"] = int(given["residual_rank"])
        except ValueError:
            raise ConfigError(f"--residual-rank: {a.residual_rank!r} is not an integer or 'auto'") from None
    if "rank" in given:
        try:
            given["rank"] = tuple(int(k) for k in str(a.rank).split(","))
        except ValueError:
            raise ConfigError(f"--rank: {a.rank!r} is not K or KY,KC") from None
    values = {**dict(base), **given}

    def named(key):  # an option as typed, or the file's key
        return f"--{key.replace('_', '-')} {values[key]}" if key in given else f"{a.config}: {key} {values[key]!r}"

    if values["lobe_type"] == "auto" and values["select"] is None and values["tolerance"] is None:
        raise ConfigError(f"{named('lobe_type')}: needs --select (or --tolerance)")
    if values["select"] is not None and (values["representation"] or ("auto" if values["budget"] is not None
                                                                      else "lafortune")) != "lafortune":
        raise ConfigError(f"{named('select')}: per-texel lobe selection applies to --representation lafortune")
    try:
        return FittingConfig(**values)
    except ValidationError as e:
        loc = e.errors()[0]["loc"]
        key = str(loc[0]) if loc else ""
        if key in given:  # a bad option: named as typed
            rest = format_validation_error("btfkit fit", e).removeprefix(f"btfkit fit: {key}:")
            raise ConfigError(f"--{key.replace('_', '-')}:{rest}") from None
        raise ConfigError(format_validation_error(a.config or "btfkit fit", e)) from None


def _cmd_bench(a) -> int:
    import sys

    from ..fitting.bench import format_table, pareto_plot, run_bench, to_json

    size = "smoke" if a.smoke else "full" if a.full else "default"
    if a.plot and not a.force:
        _refuse_plots(a)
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


def _refuse_plots(a) -> None:
    """The Pareto plots of an earlier benchmark at --plot are not replaced without --force."""
    from pathlib import Path

    from .overwrite import refusal

    plot = Path(a.plot)
    there = [plot] if a.suite in ("all", "modes") and plot.exists() else []
    if a.suite in ("all", "representations"):
        there += sorted(plot.parent.glob(f"{plot.stem}_*.png"))
    if there:
        raise refusal(there[0], "holds the plot of an earlier benchmark")


def _refuse_other_fit(a, why: str | None) -> None:
    """A finished fit of other inputs at --out is not replaced without --force."""
    from ..errors import ConfigError

    if why and not a.force:
        raise ConfigError(f"{a.out}: holds a finished fit that is not this one ({why}): --force replaces it")


def _cmd_fit(a) -> int:
    from pathlib import Path

    from ..errors import ConfigError
    from ..fitting.driver import fit_cube
    from ..fitting.options import FitOptions
    from ..store.cube import open_cube

    if a.cube == "bench" and not Path(a.cube).exists():
        raise ConfigError("btfkit fit bench: the benchmark is `btfkit bench fit` (see btfkit bench fit --help)")
    if a.out is None:
        raise ConfigError("btfkit fit: --out FIT is required")

    cfg = fit_config(a)
    cube = open_cube(a.cube)
    rep = cfg.chosen_representation
    if rep != "lafortune" or cfg.holdout:
        if cfg.select is not None:
            raise ConfigError(f"--select {cfg.select}: per-texel lobe selection applies to the lobes without "
                              f"--holdout")
        return _cmd_represent(a, cfg, cube, rep)
    opts = FitOptions.from_config(cfg, cos_included=cube.cos_included)
    from ..fitting.driver import other_fit

    _refuse_other_fit(a, other_fit(a.out, cube, opts))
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


def _cmd_represent(a, cfg: FittingConfig, cube, rep) -> int:
    from ..fitting.represent import choice_of, fit_representation, other_representation

    _refuse_other_fit(a, other_representation(a.out, cube, choice_of(
        rep, tolerance=cfg.tolerance, budget=cfg.budget, holdout=cfg.holdout, seed=cfg.seed, mode=cfg.mode,
        lobes=cfg.lobes, clusters=cfg.basis_clusters, colour=cfg.colour, ranks=cfg.rank)))

    import contextlib

    with contextlib.ExitStack() as stack:
        state = {"stage": None, "up": None}

        def progress(stage, done, total):  # one bar (or log) per stage: lobes, each basis pass, coefficients
            if stage != state["stage"]:
                stack.close()
                state["stage"], state["up"] = stage, stack.enter_context(_progress.progress(stage, total))
            state["up"](done, total)

        res = fit_representation(cube, a.out, representation=rep, lobes=cfg.lobes, colour=cfg.colour, ranks=cfg.rank,
                                 clusters=cfg.basis_clusters, tolerance=cfg.tolerance, budget=cfg.budget,
                                 holdout=cfg.holdout, seed=cfg.seed, mode=cfg.mode, workers=a.workers,
                                 scheduler=a.scheduler, progress=progress)
    s = res.attrs["summary"]
    if a.json:
        print(json.dumps({"out": str(a.out), **s}))
    else:
        hold = f", held-out {s['rel_rmse_holdout']:.4f}" if s["rel_rmse_holdout"] == s["rel_rmse_holdout"] else ""
        print(f"fit {a.out}: {s['chosen']} ({s['floats_per_texel']:.1f} floats per texel), relative RMSE "
              f"{s['rel_rmse']:.4f}{hold}; every candidate tried is in {a.out}/report.md")
    return 0
