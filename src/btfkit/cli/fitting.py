"""``btfkit fit``: per-texel Lafortune fits of a cube."""

from __future__ import annotations

from .. import progress as _progress

__all__ = ["register"]


def register(sub) -> None:
    f = sub.add_parser("fit", help="fit per-texel Lafortune lobes to a cube")
    f.add_argument("cube", help="cube folder")
    f.add_argument("--out", required=True, help="fit folder")
    f.add_argument("--lobes", type=int, default=1, choices=[0, 1], help="number of lobes")
    f.add_argument("--workers", type=int, default=None)
    f.set_defaults(run=_cmd_fit)


def _cmd_fit(a) -> int:
    from ..fitting.driver import fit_cube
    from ..fitting.lafortune_fit import FitOptions
    from ..store.cube import open_cube

    cube = open_cube(a.cube)
    opts = FitOptions(n_lobes=a.lobes, cos_included=cube.cos_included)
    with _progress.progress("fit", None) as up:
        res = fit_cube(cube, a.out, opts, workers=a.workers, progress=up)
    print(f"fit {a.out}: median relative RMSE {res.attrs['summary']['median_rel_rmse']:.4f}")
    return 0
